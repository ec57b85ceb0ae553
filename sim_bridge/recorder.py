"""Recording and replay of everything that crosses the HAL seam, in the ``cqlog`` format.

The format is specified in ``docs/cqlog.md``: JSON Lines, a header ``{"cqlog": 1, ...}``, then
one object per I2C transaction, non-empty UART read, UART write and baud change, each with the
firmware time ``t`` in µs, and, when the writer was closed cleanly, an ``end`` marker.

Three layers:

- :class:`LogWriter` streams events to a file, one line each, flushed per line (a crash loses
  at most the line being written); :class:`LogReader` yields them back and stops cleanly at a
  last line cut off mid-way, reporting how many complete events it read and whether the tail
  was truncated. A bad header or an unknown version is one :class:`CqlogError`.
- :class:`RecordingI2cBus` and :class:`RecordingUart` wrap any HAL implementation (virtual chips,
  real hardware), pass every call through unchanged and log it with the clock's time.
- :class:`Replay` plays a log back as HAL objects (:meth:`Replay.i2c_bus`, :meth:`Replay.uart`):
  recorded reads are returned, recorded errors raised again as the same HAL exceptions, and
  every write of the firmware is checked against the recorded one. The first difference raises
  :class:`ReplayDivergence`, which is deliberately not a ``HalError``, so a driver's error
  handling cannot swallow it; it is also kept in :attr:`Replay.divergence` and the summary.

Replay is keyed by time. The clock the recorder stamps with must give the firmware time of the
current tick (the runner's ``SimClock``; on hardware, a clock latched once per tick), and the
replay's clock must be driven through the same tick times. A UART read at tick ``t`` then gets
exactly the bytes the read at ``t`` got when recorded; a read that returned nothing is not
logged and returns nothing again, because a read with no recorded event at its time (and at
its position among that tick's reads, the ``i`` key) is known to have been empty.

For passive decoders (``corequad-sim replay --decode``), :func:`device_key`,
:func:`group_by_device` and :func:`route` split a time-ordered event stream by chip.
"""

from __future__ import annotations

import json
import os
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import IO, Any

from firmware_ref.hal import Clock, I2cBus, I2cBusStuck, I2cError, I2cNack, Uart
from sim_bridge.clock import SimClock

__all__ = [
    "CQLOG_VERSION",
    "BaudEvent",
    "CommandEvent",
    "CqLog",
    "CqlogError",
    "Divergence",
    "EndEvent",
    "EndOfLog",
    "Event",
    "I2cEvent",
    "LogReader",
    "LogWriter",
    "RecordingI2cBus",
    "RecordingUart",
    "Replay",
    "ReplayDivergence",
    "ReplayI2cBus",
    "ReplaySummary",
    "ReplayUart",
    "UartEvent",
    "decode_event",
    "device_key",
    "encode_event",
    "group_by_device",
    "read_log",
    "route",
]

CQLOG_VERSION = 1

# The "err" key of a failed I2C transaction and the HAL exception it stands for. The order
# matters when classifying: the most specific class first.
I2C_ERRORS: dict[str, type[I2cError]] = {"nack": I2cNack, "stuck": I2cBusStuck, "error": I2cError}


class CqlogError(ValueError):
    """A file that is not a readable cqlog: bad header, unknown version, a corrupt line."""


# ---------------------------------------------------------------------------------------------
# Events


@dataclass(frozen=True, slots=True)
class I2cEvent:
    """One I2C transaction: ``wr`` written to 7-bit ``addr`` on bus ``bus``, then ``rd`` read.

    A failed transaction has ``err`` ("nack", "stuck" or "error"), an empty ``rd``, the
    requested ``read_len`` and optionally the exception's message ``msg``. For a successful
    one ``read_len`` is ``len(rd)`` (filled in when not given).
    """

    t: int
    bus: int
    addr: int
    wr: bytes
    rd: bytes
    err: str | None = None
    read_len: int = -1
    msg: str | None = None

    def __post_init__(self) -> None:
        if self.read_len < 0:
            object.__setattr__(self, "read_len", len(self.rd))

    @property
    def device(self) -> tuple[str, int, int]:
        return ("i2c", self.bus, self.addr)


@dataclass(frozen=True, slots=True)
class UartEvent:
    """Bytes on a UART port: ``dir`` "rx" (a non-empty read by the firmware) or "tx" (a write).

    ``i`` (rx only) is the read's position among the port's read calls at the same ``t``,
    counting empty reads: 0 for the first read of the tick.
    """

    t: int
    port: str
    dir: str
    data: bytes
    i: int = 0

    @property
    def device(self) -> tuple[str, str]:
        return ("uart", self.port)


@dataclass(frozen=True, slots=True)
class BaudEvent:
    """A port's baud rate: set by the firmware, or (``initial``) the rate the port had when
    the recorder was attached."""

    t: int
    port: str
    baud: int
    initial: bool = False

    @property
    def device(self) -> tuple[str, str]:
        return ("uart", self.port)


@dataclass(frozen=True, slots=True)
class EndEvent:
    """The marker a cleanly closed log ends with: recording covered firmware time up to ``t``
    and wrote ``events`` events; ``digest`` (optional) is the recorder's digest of what the
    firmware output over the run (a SIL run's ``firmware_digest``), for a rerun to match."""

    t: int
    events: int
    digest: str | None = None

    @property
    def device(self) -> None:
        return None


@dataclass(frozen=True, slots=True)
class CommandEvent:
    """An operator command handed to the firmware's commander at ``t`` (``name`` is the
    commander method, ``args`` its JSON arguments): what the ground link will carry as
    packets, recorded so a rerun of a SIL flight gets the same commands at the same ticks."""

    t: int
    name: str
    args: tuple = ()

    @property
    def device(self) -> None:
        return None


Event = I2cEvent | UartEvent | BaudEvent | EndEvent | CommandEvent
DeviceKey = tuple  # ("i2c", bus, addr) or ("uart", port)


def encode_event(event: Event) -> str:
    """The cqlog line of ``event`` (without the newline), exactly as ``json.dumps`` would
    write the object (formatted directly: this is on the recorder's hot path)."""
    if isinstance(event, I2cEvent):
        line = (
            f'{{"t": {event.t}, "kind": "i2c", "bus": {event.bus}, "addr": {event.addr}, '
            f'"wr": "{event.wr.hex()}", "rd": "{event.rd.hex()}"'
        )
        if event.err is not None:
            line += f', "err": {json.dumps(event.err)}, "rd_len": {event.read_len}'
            if event.msg is not None:
                line += f', "msg": {json.dumps(event.msg)}'
        return line + "}"
    if isinstance(event, UartEvent):
        line = (
            f'{{"t": {event.t}, "kind": "uart", "port": {json.dumps(event.port)}, '
            f'"dir": {json.dumps(event.dir)}, "data": "{event.data.hex()}"'
        )
        return line + (f', "i": {event.i}}}' if event.i else "}")
    if isinstance(event, BaudEvent):
        line = (
            f'{{"t": {event.t}, "kind": "baud", "port": {json.dumps(event.port)}, '
            f'"baud": {event.baud}'
        )
        return line + (', "initial": true}' if event.initial else "}")
    if isinstance(event, EndEvent):
        line = f'{{"t": {event.t}, "kind": "end", "events": {event.events}'
        return line + (f', "digest": {json.dumps(event.digest)}}}' if event.digest else "}")
    if isinstance(event, CommandEvent):
        return json.dumps(
            {"t": event.t, "kind": "cmd", "name": event.name, "args": list(event.args)}
        )
    raise TypeError(f"not a cqlog event: {event!r}")


def _int(obj: dict, key: str, lo: int, hi: int | None = None) -> int:
    value = obj.get(key)
    if type(value) is not int or value < lo or (hi is not None and value > hi):
        span = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise CqlogError(f"{key!r} is {value!r}, expected an integer {span}")
    return value


def _hex(obj: dict, key: str) -> bytes:
    value = obj.get(key)
    if not isinstance(value, str):
        raise CqlogError(f"{key!r} is {value!r}, expected a hex string")
    try:
        return bytes.fromhex(value)
    except ValueError:
        raise CqlogError(f"{key!r} is {value!r}, not a hex string") from None


def _port(obj: dict) -> str:
    port = obj.get("port")
    if not isinstance(port, str) or not port:
        raise CqlogError(f"'port' is {port!r}, expected a non-empty string")
    return port


def decode_event(obj: Any) -> Event | None:
    """The event of one parsed cqlog line; ``None`` for an event kind this reader does not
    know (skipped, for forward compatibility). Raises :class:`CqlogError` if it is malformed."""
    if not isinstance(obj, dict):
        raise CqlogError(f"an event must be a JSON object, not {obj!r}")
    t = _int(obj, "t", 0)
    kind = obj.get("kind")
    if kind == "i2c":
        err = obj.get("err")
        rd = _hex(obj, "rd")
        msg = obj.get("msg")
        if msg is not None and not isinstance(msg, str):
            raise CqlogError(f"'msg' is {msg!r}, expected a string")
        if err is None:
            read_len = len(rd)
        elif err in I2C_ERRORS:
            if rd:
                raise CqlogError(
                    f"a failed transaction ({err}) read nothing, yet 'rd' is {rd.hex()!r}"
                )
            read_len = _int(obj, "rd_len", 0)
        else:
            raise CqlogError(f"'err' is {err!r}, expected one of {', '.join(I2C_ERRORS)}")
        return I2cEvent(
            t,
            _int(obj, "bus", 0),
            _int(obj, "addr", 0, 127),
            _hex(obj, "wr"),
            rd,
            err,
            read_len,
            msg,
        )
    if kind == "uart":
        port = _port(obj)
        direction = obj.get("dir")
        if direction not in ("rx", "tx"):
            raise CqlogError(f"'dir' is {direction!r}, expected 'rx' or 'tx'")
        data = _hex(obj, "data")
        if not data:
            raise CqlogError("'data' is empty: only non-empty UART reads and writes are logged")
        index = _int(obj, "i", 1) if "i" in obj else 0
        if index and direction == "tx":
            raise CqlogError("'i' belongs to reads ('rx') only")
        return UartEvent(t, port, direction, data, index)
    if kind == "baud":
        initial = obj.get("initial", False)
        if not isinstance(initial, bool):
            raise CqlogError(f"'initial' is {initial!r}, expected true or false")
        return BaudEvent(t, _port(obj), _int(obj, "baud", 1), initial)
    if kind == "end":
        digest = obj.get("digest")
        if digest is not None and not isinstance(digest, str):
            raise CqlogError(f"'digest' is {digest!r}, expected a string")
        return EndEvent(t, _int(obj, "events", 0), digest)
    if kind == "cmd":
        name, args = obj.get("name"), obj.get("args", [])
        if not isinstance(name, str) or not name.isidentifier() or name.startswith("_"):
            raise CqlogError(f"'name' is {name!r}, expected a command name")
        if not isinstance(args, list):
            raise CqlogError(f"'args' is {args!r}, expected a list")
        return CommandEvent(t, name, tuple(args))
    if isinstance(kind, str) and kind:
        return None
    raise CqlogError(f"'kind' is {kind!r}, expected a string")


def device_key(event: Event) -> DeviceKey | None:
    """The chip an event belongs to: ``("i2c", bus, addr)`` or ``("uart", port)``; ``None``
    for the end marker."""
    return event.device


def group_by_device(events: Iterable[Event]) -> dict[DeviceKey, list[Event]]:
    """Every event of each chip, in log (time) order, keyed by :func:`device_key`."""
    groups: dict[DeviceKey, list[Event]] = {}
    for event in events:
        key = event.device
        if key is not None:
            groups.setdefault(key, []).append(event)
    return groups


def route(
    events: Iterable[Event],
    decoders: Mapping[DeviceKey, Callable[[Event], Iterable[Any]]],
    unrouted: Counter | None = None,
) -> Iterator[Any]:
    """Stream ``events`` to per-chip decoders and yield what they produce, in time order.

    ``decoders`` maps a :func:`device_key` to a callable taking one event and returning the
    measurements it completes (often none). Events of chips without a decoder are counted in
    ``unrouted`` (by device key) when given.
    """
    for event in events:
        key = event.device
        decoder = decoders.get(key) if key is not None else None
        if decoder is not None:
            yield from decoder(event)
        elif unrouted is not None and key is not None:
            unrouted[key] += 1


# ---------------------------------------------------------------------------------------------
# Writing


class LogWriter:
    """Streams a cqlog: the header at once, then one line per event, flushed per line.

    ``target`` is a path (created or overwritten) or an open text stream. The header is
    ``{"cqlog": 1}`` plus ``source`` (a short string: "sim", "hardware", ...), ``params``
    (e.g. ``dict(firmware_params)``) and ``info`` (a free dict) when given; all must be JSON.
    Events must come in non-decreasing time. :meth:`close` writes the end marker.
    """

    def __init__(
        self,
        target: str | os.PathLike | IO[str],
        *,
        source: str | None = None,
        params: Mapping[str, Any] | None = None,
        info: Mapping[str, Any] | None = None,
        line_buffered: bool = True,
    ) -> None:
        header: dict[str, Any] = {"cqlog": CQLOG_VERSION}
        if source is not None:
            if not isinstance(source, str):
                raise ValueError(f"cqlog source {source!r} must be a string")
            header["source"] = source
        if params is not None:
            header["params"] = dict(params)
        if info is not None:
            header["info"] = dict(info)
        try:
            line = json.dumps(header, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"cqlog header {header!r} is not plain JSON: {exc}") from None
        self.header = header
        self._owned = isinstance(target, (str, os.PathLike))
        if self._owned:
            self._file: IO[str] = open(  # noqa: SIM115 - closed by close()
                target, "w", encoding="ascii", newline="\n", buffering=1 if line_buffered else -1
            )
        else:
            self._file = target  # type: ignore[assignment]
        self._flush = line_buffered and not self._owned  # an owned file is line-buffered itself
        self.events_written = 0
        self.last_t: int | None = None
        self.closed = False
        self._put(line)

    def _put(self, line: str) -> None:
        self._file.write(line + "\n")
        if self._flush:
            self._file.flush()

    def write(self, event: Event) -> None:
        """Append one event (not the end marker: :meth:`close` writes it)."""
        if self.closed:
            raise ValueError("the cqlog writer is closed")
        if isinstance(event, EndEvent):
            raise ValueError("the end marker is written by close()")
        if type(event.t) is not int or event.t < 0:
            raise ValueError(f"event time {event.t!r} must be a non-negative integer (µs)")
        if self.last_t is not None and event.t < self.last_t:
            raise ValueError(f"event time {event.t} µs goes back from {self.last_t} µs")
        self._put(encode_event(event))
        self.last_t = event.t
        self.events_written += 1

    def i2c(
        self,
        t: int,
        bus: int,
        addr: int,
        wr: bytes,
        rd: bytes,
        err: str | None = None,
        read_len: int = -1,
        msg: str | None = None,
    ) -> None:
        self.write(I2cEvent(t, bus, addr, bytes(wr), bytes(rd), err, read_len, msg))

    def uart(self, t: int, port: str, direction: str, data: bytes, i: int = 0) -> None:
        self.write(UartEvent(t, port, direction, bytes(data), i))

    def command(self, t: int, name: str, args: Iterable[Any] = ()) -> None:
        """An operator command (``cmd`` event)."""
        self.write(CommandEvent(t, name, tuple(args)))

    def baud(self, t: int, port: str, baud: int, initial: bool = False) -> None:
        self.write(BaudEvent(t, port, baud, initial))

    def close(self, end_us: int | None = None, digest: str | None = None) -> None:
        """Write the end marker (recording covered firmware time up to ``end_us``, by default
        the last event's time; ``digest``: see :class:`EndEvent`) and close the file if the
        writer opened it."""
        if self.closed:
            return
        end = end_us if end_us is not None else (self.last_t or 0)
        if self.last_t is not None and end < self.last_t:
            raise ValueError(f"end time {end} µs is before the last event at {self.last_t} µs")
        self._put(encode_event(EndEvent(end, self.events_written, digest)))
        self.closed = True
        if self._owned:
            self._file.close()
        else:
            self._file.flush()

    def abort(self) -> None:
        """Stop without the end marker, as a crash would: the log reads as cut short at its
        last event (the tick being recorded may be incomplete)."""
        if self.closed:
            return
        self.closed = True
        if self._owned:
            self._file.close()
        else:
            self._file.flush()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        """A clean exit writes the end marker; an exception leaves the log without one."""
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ---------------------------------------------------------------------------------------------
# Reading


def _parse_header(line: bytes) -> dict[str, Any]:
    try:
        header = json.loads(line)
    except ValueError:
        if not line.endswith(b"\n"):
            raise CqlogError("the cqlog header line is cut off") from None
        raise CqlogError("the first line is not JSON: not a cqlog file") from None
    if not isinstance(header, dict) or "cqlog" not in header:
        raise CqlogError('not a cqlog file: the first line has no "cqlog" key')
    version = header["cqlog"]
    if type(version) is not int:
        raise CqlogError(f"cqlog version {version!r} is not an integer")
    if version != CQLOG_VERSION:
        raise CqlogError(
            f"cqlog version {version} is not supported (this reader reads version {CQLOG_VERSION})"
        )
    return header


class LogReader:
    """Reads a cqlog: ``header`` at once (:class:`CqlogError` if it is bad), then iterating
    yields the events in order, the end marker (:class:`EndEvent`) included if present.

    A last line without its newline that does not parse is a cut-off tail (a crash): reading
    stops there, ``truncated`` becomes True. A corrupt complete line, events out of time order,
    an event after the end marker or an end marker whose count disagrees raise CqlogError
    naming the line. After iteration: ``events_read`` (complete events, end marker excluded),
    ``truncated``, ``complete`` (an end marker was read), ``skipped`` (events of unknown kind).
    """

    def __init__(self, source: str | os.PathLike | IO[bytes]) -> None:
        self._owned = isinstance(source, (str, os.PathLike))
        self.name = os.fspath(source) if self._owned else getattr(source, "name", "<stream>")
        self._file: IO[bytes] = open(source, "rb") if self._owned else source  # type: ignore[arg-type]  # noqa: SIM115
        self.events_read = 0
        self.skipped = 0
        self.truncated = False
        self.complete = False
        self.end: EndEvent | None = None
        self._started = False
        try:
            first = self._file.readline()
            if not first:
                raise CqlogError("empty file, no cqlog header")
            self.header = _parse_header(first)
        except CqlogError as exc:
            self.close()
            raise CqlogError(f"{self.name}: {exc}") from None

    def __iter__(self) -> Iterator[Event]:
        if self._started:
            raise RuntimeError("a LogReader can be iterated only once")
        self._started = True
        try:
            yield from self._events()
        finally:
            self.close()

    def _events(self) -> Iterator[Event]:
        last_t = 0
        for lineno, line in enumerate(self._file, start=2):
            if not line.endswith(b"\n"):
                try:
                    obj = json.loads(line)
                except ValueError:
                    self.truncated = True
                    return
            elif not line.strip():
                continue
            else:
                try:
                    obj = json.loads(line)
                except ValueError:
                    raise CqlogError(f"{self.name}: line {lineno} is not JSON") from None
            try:
                event = decode_event(obj)
            except CqlogError as exc:
                raise CqlogError(f"{self.name}: line {lineno}: {exc}") from None
            if event is None:
                self.skipped += 1
                continue
            if self.end is not None:
                raise CqlogError(f"{self.name}: line {lineno}: an event after the end marker")
            if event.t < last_t:
                raise CqlogError(
                    f"{self.name}: line {lineno}: time {event.t} µs goes back from {last_t} µs"
                )
            last_t = event.t
            if isinstance(event, EndEvent):
                if event.events != self.events_read:
                    raise CqlogError(
                        f"{self.name}: line {lineno}: the end marker counts {event.events} "
                        f"events, the log holds {self.events_read}"
                    )
                self.end = event
                self.complete = True
            else:
                self.events_read += 1
            yield event

    def close(self) -> None:
        if self._owned:
            self._file.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class CqLog:
    """A whole log in memory (see :func:`read_log`)."""

    header: dict[str, Any]
    events: list[Event]  # the end marker excluded
    end: EndEvent | None
    truncated: bool
    skipped: int


def read_log(source: str | os.PathLike | IO[bytes]) -> CqLog:
    """Read a whole cqlog into memory."""
    reader = LogReader(source)
    events = [e for e in reader if not isinstance(e, EndEvent)]
    return CqLog(reader.header, events, reader.end, reader.truncated, reader.skipped)


# ---------------------------------------------------------------------------------------------
# Recording


def _error_code(exc: I2cError) -> str:
    return next(code for code, cls in I2C_ERRORS.items() if isinstance(exc, cls))


class RecordingI2cBus:
    """An ``I2cBus`` that passes every transaction to ``bus`` and logs it to ``log`` with
    ``clock.now_us()`` (the tick's firmware time). I2C errors are logged and re-raised
    unchanged; other exceptions propagate unlogged."""

    def __init__(self, bus: I2cBus, log: LogWriter, clock: Clock, bus_id: int = 0) -> None:
        self.inner = bus
        self.log = log
        self.clock = clock
        self.bus_id = bus_id

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        if not 0 <= addr <= 0x7F:
            raise ValueError(f"I2C address {addr!r} is not 7-bit")
        if read_len < 0:
            raise ValueError(f"I2C read length {read_len!r} is negative")
        t = self.clock.now_us()
        try:
            data = self.inner.transfer(addr, write, read_len)
        except I2cError as exc:
            self.log.i2c(t, self.bus_id, addr, write, b"", _error_code(exc), read_len, str(exc))
            raise
        self.log.i2c(t, self.bus_id, addr, write, data)
        return data


class RecordingUart:
    """A ``Uart`` that passes every call to ``uart`` and logs non-empty reads, writes and baud
    changes to ``log`` under ``port`` with ``clock.now_us()``. The port's baud rate at
    construction is logged as an initial baud event."""

    def __init__(self, uart: Uart, log: LogWriter, clock: Clock, port: str = "gps") -> None:
        if not isinstance(port, str) or not port:
            raise ValueError(f"UART port name {port!r} must be a non-empty string")
        self.inner = uart
        self.log = log
        self.clock = clock
        self.port = port
        self._read_t: int | None = None
        self._reads_at_t = 0
        log.baud(clock.now_us(), port, uart.baudrate, initial=True)

    def read(self, max_bytes: int = 4096) -> bytes:
        t = self.clock.now_us()
        data = self.inner.read(max_bytes)
        if t != self._read_t:
            self._read_t = t
            self._reads_at_t = 0
        index = self._reads_at_t
        self._reads_at_t += 1
        if data:
            self.log.uart(t, self.port, "rx", data, index)
        return data

    def write(self, data: bytes) -> None:
        t = self.clock.now_us()
        self.inner.write(data)
        if data:
            self.log.uart(t, self.port, "tx", data)

    @property
    def baudrate(self) -> int:
        return self.inner.baudrate

    def set_baudrate(self, baud: int) -> None:
        t = self.clock.now_us()
        self.inner.set_baudrate(baud)
        self.log.baud(t, self.port, baud)


# ---------------------------------------------------------------------------------------------
# Replay


@dataclass(frozen=True)
class Divergence:
    """Where a replayed firmware first did something else than the recorded one.

    ``kind``: "address", "write", "read length", "baud" (a differing call), "extra" (a call
    with nothing recorded at its time), "missing" (a recorded call the firmware did not make
    by ``detected_us``). ``t_us`` is the time of the call concerned (the recorded time for
    "missing"), ``device`` names the bus and chip or the port, ``expected`` / ``actual`` are
    the bytes written (or, for a UART read, the bytes received) as recorded / by the
    firmware, ``None`` where there is none.
    """

    kind: str
    t_us: int
    device: str
    expected: bytes | None
    actual: bytes | None
    detail: str
    detected_us: int
    expected_event: Event | None = None
    actual_event: Event | None = None

    def __str__(self) -> str:
        def show(b: bytes | None) -> str:
            return "-" if b is None else (b.hex() or "(none)")

        return (
            f"divergence ({self.kind}) at t={self.t_us} µs on {self.device}: {self.detail}; "
            f"expected {show(self.expected)}, got {show(self.actual)}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "t": self.t_us,
            "device": self.device,
            "expected": None if self.expected is None else self.expected.hex(),
            "actual": None if self.actual is None else self.actual.hex(),
            "detail": self.detail,
            "detected_t": self.detected_us,
        }


class ReplayDivergence(Exception):
    """Raised by a replay HAL call when the firmware diverges from the log. Not a
    ``HalError``: drivers must not mistake it for a bus fault."""

    def __init__(self, divergence: Divergence) -> None:
        super().__init__(str(divergence))
        self.divergence = divergence


class EndOfLog(Exception):
    """Raised by a replay HAL call made after the log ends (the normal end of a rerun of a
    log cut off by a crash, or a rerun that runs past the end marker)."""


@dataclass
class ReplaySummary:
    """What a replay did. ``ok`` when nothing diverged."""

    events_replayed: int = 0
    i2c_transactions: int = 0
    i2c_errors: int = 0
    uart_reads: int = 0
    uart_rx_bytes: int = 0
    uart_writes: int = 0
    uart_tx_bytes: int = 0
    baud_changes: int = 0
    ignored: int = 0  # events of buses/ports the replay did not open
    remaining: int = 0  # events of opened buses/ports not replayed (so far)
    end_of_log_us: int | None = None  # when a call came after the log's end
    divergence: Divergence | None = None
    errors: Counter = field(default_factory=Counter)  # replayed errors by code

    @property
    def ok(self) -> bool:
        return self.divergence is None

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k not in ("divergence", "errors")}
        out["errors"] = dict(self.errors)
        out["divergence"] = None if self.divergence is None else self.divergence.to_dict()
        out["ok"] = self.ok
        return out


class _I2cChannel:
    __slots__ = ("bus_id", "queue")

    def __init__(self, bus_id: int) -> None:
        self.bus_id = bus_id
        self.queue: deque[I2cEvent] = deque()


class _UartChannel:
    __slots__ = ("baud", "default_baud", "out", "port", "read_t", "reads_at_t", "rx")

    def __init__(self, port: str, baud: int | None) -> None:
        self.port = port
        self.rx: deque[UartEvent] = deque()
        self.out: deque[UartEvent | BaudEvent] = deque()  # the firmware's writes, baud changes
        self.baud: int | None = None
        self.default_baud = baud
        self.read_t: int | None = None
        self.reads_at_t = 0


def _i2c_name(bus: int, addr: int) -> str:
    return f"i2c{bus}:0x{addr:02x}"


class Replay:
    """Plays a cqlog back through HAL objects and checks the firmware against it.

    ``events``: a :class:`LogReader` or any time-ordered iterable of events (read lazily, so
    a long log is not held in memory). ``clock``: the clock whose time is the firmware time
    of the current tick (a fresh :class:`SimClock` by default, as ``replay.clock``); the
    runner sets it before each tick, as when recording.

    Open every bus and port before the first call (:meth:`i2c_bus`, :meth:`uart`); events
    of buses and ports never opened are ignored (counted). Run ticks until :attr:`done`,
    treat :class:`EndOfLog` as the end, catch :class:`ReplayDivergence`, then call
    :meth:`finish` for the summary.
    """

    def __init__(self, events: Iterable[Event], clock: Clock | None = None) -> None:
        self.clock: Clock = clock if clock is not None else SimClock()
        self.reader: LogReader | None = events if isinstance(events, LogReader) else None
        self._source = iter(events)
        self._pending: Event | None = None
        self._exhausted = False
        self._last_t: int | None = None
        self.end: EndEvent | None = None
        self._i2c: dict[int, _I2cChannel] = {}
        self._uart: dict[str, _UartChannel] = {}
        self._now: int | None = None
        self.divergence: Divergence | None = None
        self._summary = ReplaySummary()
        self._commands: deque[CommandEvent] = deque()
        self._fetch()

    @classmethod
    def open(cls, source: str | os.PathLike | IO[bytes], clock: Clock | None = None) -> Replay:
        """The replay of a cqlog file; ``replay.reader`` has its header and, once read,
        whether its tail was truncated."""
        return cls(LogReader(source), clock)

    @property
    def header(self) -> dict[str, Any] | None:
        return self.reader.header if self.reader is not None else None

    # -- opening

    def i2c_bus(self, bus_id: int = 0) -> ReplayI2cBus:
        """The replay ``I2cBus`` of bus ``bus_id``."""
        if bus_id not in self._i2c:
            self._i2c[bus_id] = _I2cChannel(bus_id)
        return ReplayI2cBus(self, bus_id)

    def uart(self, port: str = "gps", baud: int | None = None) -> ReplayUart:
        """The replay ``Uart`` of ``port``. Its baud rate starts at the log's initial baud
        event for the port, else at ``baud``."""
        if port not in self._uart:
            self._uart[port] = _UartChannel(port, baud)
        return ReplayUart(self, port)

    # -- the log, read lazily

    def _fetch(self) -> None:
        while True:
            try:
                event = next(self._source)
            except StopIteration:
                self._pending = None
                self._exhausted = True
                return
            if self._last_t is not None and event.t < self._last_t:
                raise CqlogError(
                    f"replay events go back in time: {event.t} µs after {self._last_t} µs"
                )
            self._last_t = event.t
            if isinstance(event, EndEvent):
                self.end = event
                continue
            self._pending = event
            return

    def _dispatch(self, event: Event) -> None:
        if isinstance(event, CommandEvent):
            self._commands.append(event)
            return
        if isinstance(event, I2cEvent):
            channel = self._i2c.get(event.bus)
            if channel is not None:
                channel.queue.append(event)
                return
        else:
            port = self._uart.get(event.port)  # type: ignore[union-attr]
            if port is not None:
                if isinstance(event, BaudEvent):
                    if event.initial:
                        port.baud = event.baud
                    else:
                        port.out.append(event)
                elif event.dir == "rx":
                    port.rx.append(event)
                else:
                    port.out.append(event)
                return
        self._summary.ignored += 1

    def _pull(self, until_us: float) -> None:
        while self._pending is not None and self._pending.t <= until_us:
            self._dispatch(self._pending)
            self._fetch()

    def commands_due(self, now_us: int) -> list[CommandEvent]:
        """The recorded operator commands up to ``now_us`` not yet handed out, in order."""
        self._pull(now_us)
        out = []
        while self._commands and self._commands[0].t <= now_us:
            out.append(self._commands.popleft())
        return out

    def _opened(self, event: Event) -> bool:
        if isinstance(event, CommandEvent):
            return True
        if isinstance(event, I2cEvent):
            return event.bus in self._i2c
        return event.port in self._uart  # type: ignore[union-attr]

    def _queues(self) -> Iterator[deque]:
        for channel in self._i2c.values():
            yield channel.queue
        for port in self._uart.values():
            yield port.rx
            yield port.out
        yield self._commands

    @property
    def end_us(self) -> int | None:
        """The log's end: the end marker's time, else the last event's; ``None`` until the
        whole log has been read."""
        if not self._exhausted:
            return None
        return self.end.t if self.end is not None else self._last_t

    @property
    def done(self) -> bool:
        """Whether every event of the opened buses and ports has been replayed and the clock
        has reached the log's end (or the replay stopped on a divergence or the end)."""
        if self.divergence is not None or self._summary.end_of_log_us is not None:
            return True
        while self._pending is not None and not self._opened(self._pending):
            self._dispatch(self._pending)
            self._fetch()
        if self._pending is not None or any(self._queues()):
            return False
        end = self.end_us
        return end is None or self.clock.now_us() >= end

    # -- checks

    def _diverge(self, divergence: Divergence) -> None:
        self.divergence = divergence
        self._summary.divergence = divergence
        raise ReplayDivergence(divergence)

    def _missing(self, event: Event, now: int) -> Divergence:
        if isinstance(event, I2cEvent):
            return Divergence(
                "missing",
                event.t,
                _i2c_name(event.bus, event.addr),
                event.wr,
                None,
                f"the recorded transaction (read {event.read_len}) was not made by t={now} µs",
                now,
                event,
            )
        if isinstance(event, BaudEvent):
            return Divergence(
                "missing",
                event.t,
                f"uart:{event.port}",
                None,
                None,
                f"the recorded baud change to {event.baud} was not made by t={now} µs",
                now,
                event,
            )
        what = "read" if event.dir == "rx" else "write"  # type: ignore[union-attr]
        return Divergence(
            "missing",
            event.t,
            f"uart:{event.port}",  # type: ignore[union-attr]
            event.data,  # type: ignore[union-attr]
            None,
            f"the recorded {what} was not made by t={now} µs",
            now,
            event,
        )

    def _earliest_left(self, before_us: float) -> Event | None:
        first = None
        for queue in self._queues():
            if queue and queue[0].t < before_us and (first is None or queue[0].t < first.t):
                first = queue[0]
        return first

    def _sync(self) -> int:
        if self.divergence is not None:
            raise ReplayDivergence(self.divergence)
        if self._summary.end_of_log_us is not None:
            raise EndOfLog(f"the log ended at {self.end_us} µs")
        now = self.clock.now_us()
        if now != self._now:
            if self._now is not None and now < self._now:
                raise ValueError(f"replay clock went back from {self._now} to {now} µs")
            self._now = now
            self._pull(now)
            left = self._earliest_left(now)
            if left is not None:
                self._diverge(self._missing(left, now))
            end = self.end_us
            if self._exhausted and (end is None or now > end):
                self._end_of_log(now)
        return now

    def _end_of_log(self, now: int) -> None:
        self._summary.end_of_log_us = now
        raise EndOfLog(f"the log ended at {self.end_us} µs (call at {now} µs)")

    def _unrecorded(self, now: int, divergence: Divergence) -> None:
        """A call with nothing recorded at its time: past the end of a log cut off by a
        crash (whose last tick may be partial), or an extra call."""
        if self._exhausted and self.end is None and now >= self._last_t:  # type: ignore[operator]
            self._end_of_log(now)
        self._diverge(divergence)

    # -- the HAL calls

    def _transfer(self, bus_id: int, addr: int, write: bytes, read_len: int) -> bytes:
        now = self._sync()
        write = bytes(write)
        queue = self._i2c[bus_id].queue
        if not queue or queue[0].t != now:
            nxt = queue[0] if queue else None
            self._unrecorded(
                now,
                Divergence(
                    "extra",
                    now,
                    _i2c_name(bus_id, addr),
                    None,
                    write,
                    "a transaction with none recorded at this time"
                    + (f" (next recorded at t={nxt.t} µs)" if nxt else ""),
                    now,
                    nxt,
                    I2cEvent(now, bus_id, addr, write, b"", None, read_len),
                ),
            )
        event = queue[0]
        problem = None
        if event.addr != addr:
            problem = ("address", f"recorded address 0x{event.addr:02x}, firmware 0x{addr:02x}")
        elif event.wr != write:
            problem = ("write", "different bytes written")
        elif event.read_len != read_len:
            problem = ("read length", f"recorded read of {event.read_len}, firmware {read_len}")
        if problem is not None:
            self._diverge(
                Divergence(
                    problem[0],
                    now,
                    _i2c_name(bus_id, event.addr),
                    event.wr,
                    write,
                    problem[1],
                    now,
                    event,
                    I2cEvent(now, bus_id, addr, write, b"", None, read_len),
                )
            )
        queue.popleft()
        summary = self._summary
        summary.events_replayed += 1
        summary.i2c_transactions += 1
        if event.err is not None:
            summary.i2c_errors += 1
            summary.errors[event.err] += 1
            raise I2C_ERRORS[event.err](event.msg or f"replayed I2C {event.err}")
        return event.rd

    def _read(self, port: str, max_bytes: int) -> bytes:
        now = self._sync()
        channel = self._uart[port]
        if channel.read_t != now:
            channel.read_t = now
            channel.reads_at_t = 0
        index = channel.reads_at_t
        channel.reads_at_t += 1
        queue = channel.rx
        if queue and queue[0].t == now and queue[0].i <= index:
            event = queue[0]
            if event.i < index:  # its read was skipped
                self._diverge(self._missing(event, now))
            if len(event.data) > max_bytes:
                self._diverge(
                    Divergence(
                        "read length",
                        now,
                        f"uart:{port}",
                        event.data,
                        None,
                        f"recorded read returned {len(event.data)} bytes, firmware asks for "
                        f"at most {max_bytes}",
                        now,
                        event,
                    )
                )
            queue.popleft()
            summary = self._summary
            summary.events_replayed += 1
            summary.uart_reads += 1
            summary.uart_rx_bytes += len(event.data)
            return event.data
        return b""

    def _expect_out(
        self, port: str, now: int, actual: UartEvent | BaudEvent
    ) -> UartEvent | BaudEvent:
        queue = self._uart[port].out
        if not queue or queue[0].t != now:
            nxt = queue[0] if queue else None
            what = "write" if isinstance(actual, UartEvent) else f"baud change to {actual.baud}"
            self._unrecorded(
                now,
                Divergence(
                    "extra",
                    now,
                    f"uart:{port}",
                    None,
                    actual.data if isinstance(actual, UartEvent) else None,
                    f"a {what} with none recorded at this time"
                    + (f" (next recorded at t={nxt.t} µs)" if nxt else ""),
                    now,
                    nxt,
                    actual,
                ),
            )
        return queue.popleft()

    def _write(self, port: str, data: bytes) -> None:
        now = self._sync()
        data = bytes(data)
        if not data:
            return
        actual = UartEvent(now, port, "tx", data)
        event = self._expect_out(port, now, actual)
        if isinstance(event, BaudEvent):
            self._uart[port].out.appendleft(event)
            self._diverge(
                Divergence(
                    "write",
                    now,
                    f"uart:{port}",
                    None,
                    data,
                    f"a write where the recorded firmware set the baud rate to {event.baud}",
                    now,
                    event,
                    actual,
                )
            )
        if event.data != data:
            self._uart[port].out.appendleft(event)
            self._diverge(
                Divergence(
                    "write",
                    now,
                    f"uart:{port}",
                    event.data,
                    data,
                    "different bytes written",
                    now,
                    event,
                    actual,
                )
            )
        summary = self._summary
        summary.events_replayed += 1
        summary.uart_writes += 1
        summary.uart_tx_bytes += len(data)

    def _set_baudrate(self, port: str, baud: int) -> None:
        if baud <= 0:
            raise ValueError(f"baud rate {baud!r} must be positive")
        now = self._sync()
        actual = BaudEvent(now, port, baud)
        event = self._expect_out(port, now, actual)
        if not isinstance(event, BaudEvent) or event.baud != baud:
            self._uart[port].out.appendleft(event)
            recorded = (
                f"set the baud rate to {event.baud}"
                if isinstance(event, BaudEvent)
                else f"wrote {len(event.data)} bytes"
            )
            self._diverge(
                Divergence(
                    "baud",
                    now,
                    f"uart:{port}",
                    None if isinstance(event, BaudEvent) else event.data,
                    None,
                    f"firmware set the baud rate to {baud}, the recorded firmware {recorded}",
                    now,
                    event,
                    actual,
                )
            )
        self._uart[port].baud = baud
        self._summary.events_replayed += 1
        self._summary.baud_changes += 1

    def _baudrate(self, port: str) -> int:
        channel = self._uart[port]
        if channel.baud is None:
            self._pull(self.clock.now_us())  # the initial baud event, if not yet dispatched
        if channel.baud is not None:
            return channel.baud
        if channel.default_baud is not None:
            return channel.default_baud
        raise CqlogError(f"the log gives no initial baud rate for port {port!r}; pass baud=")

    # -- the end

    def summary(self) -> ReplaySummary:
        """The counters so far (``remaining`` counts what has been read from the log)."""
        self._summary.remaining = sum(len(q) for q in self._queues())
        return self._summary

    def finish(self, until_us: int | None = None) -> ReplaySummary:
        """End the replay: unless it already stopped on a divergence or the end of the log,
        a recorded event of an opened bus or port at or before ``until_us`` (default: the
        whole log) that was not replayed becomes a "missing" divergence. Returns the summary;
        never raises a divergence."""
        if self.divergence is None and self._summary.end_of_log_us is None:
            limit = float("inf") if until_us is None else until_us
            self._pull(limit)
            left = self._earliest_left(limit + 1)
            if left is not None:
                now = self.clock.now_us()
                divergence = self._missing(left, now)
                self.divergence = divergence
                self._summary.divergence = divergence
        return self.summary()


class ReplayI2cBus:
    """The ``I2cBus`` of one bus of a :class:`Replay` (from :meth:`Replay.i2c_bus`)."""

    __slots__ = ("_replay", "bus_id")

    def __init__(self, replay: Replay, bus_id: int) -> None:
        self._replay = replay
        self.bus_id = bus_id

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        return self._replay._transfer(self.bus_id, addr, write, read_len)


class ReplayUart:
    """The ``Uart`` of one port of a :class:`Replay` (from :meth:`Replay.uart`)."""

    __slots__ = ("_replay", "port")

    def __init__(self, replay: Replay, port: str) -> None:
        self._replay = replay
        self.port = port

    def read(self, max_bytes: int = 4096) -> bytes:
        return self._replay._read(self.port, max_bytes)

    def write(self, data: bytes) -> None:
        self._replay._write(self.port, data)

    @property
    def baudrate(self) -> int:
        return self._replay._baudrate(self.port)

    def set_baudrate(self, baud: int) -> None:
        self._replay._set_baudrate(self.port, baud)
