"""The ``cqlog`` format: everything that crosses the HAL seam, one event a line.

The format is specified in ``docs/cqlog.md``: JSON Lines, a header ``{"cqlog": 1, ...}``, then
one object per I2C transaction, non-empty UART read, UART write and baud change, each with the
firmware time ``t`` in µs, and, when the writer was closed cleanly, an ``end`` marker.

Here: the events, :class:`LogWriter` and :class:`LogReader`. :class:`LogWriter` streams
events to a file, one line each, flushed per line (a crash loses at most the line being
written); :class:`LogReader` yields them back and stops cleanly at a last line cut off
mid-way, reporting how many complete events it read and whether the tail was truncated. A bad
header or an unknown version is one :class:`CqlogError`. The HAL wrappers that write a log are
``sim_bridge.logs.recording``; the HAL that plays one back is ``sim_bridge.logs.replay``.

For passive decoders (``corequad-sim replay --decode``), :func:`device_key`,
:func:`group_by_device` and :func:`route` split a time-ordered event stream by chip.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import IO, Any

from firmware_ref.hal import I2cBusStuck, I2cError, I2cNack

__all__ = [
    "CQLOG_VERSION",
    "I2C_ERRORS",
    "BaudEvent",
    "CommandEvent",
    "CqLog",
    "CqlogError",
    "EndEvent",
    "Event",
    "I2cEvent",
    "LogReader",
    "LogWriter",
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
