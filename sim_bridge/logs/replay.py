"""The replay HAL: a cqlog (``sim_bridge.logs.cqlog``) played back as the HAL the firmware
reads, its writes checked against the recorded ones.

:class:`Replay` gives HAL objects (:meth:`Replay.i2c_bus`, :meth:`Replay.uart`): recorded
reads are returned, recorded errors raised again as the same HAL exceptions, and every write
of the firmware is checked against the recorded one. The first difference raises
:class:`ReplayDivergence`, which is deliberately not a ``HalError``, so a driver's error
handling cannot swallow it; it is also kept in :attr:`Replay.divergence` and the summary.

Replay is keyed by time. The clock the recorder stamps with must give the firmware time of the
current tick (the runner's ``SimClock``; on hardware, a clock latched once per tick), and the
replay's clock must be driven through the same tick times. A UART read at tick ``t`` then gets
exactly the bytes the read at ``t`` got when recorded; a read that returned nothing is not
logged and returns nothing again, because a read with no recorded event at its time (and at
its position among that tick's reads, the ``i`` key) is known to have been empty.
"""

from __future__ import annotations

import os
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO, Any

from firmware_ref.hal import Clock
from sim_bridge.logs.cqlog import (
    I2C_ERRORS,
    BaudEvent,
    CommandEvent,
    CqlogError,
    EndEvent,
    Event,
    I2cEvent,
    LogReader,
    UartEvent,
)
from sim_bridge.world.clock import SimClock

__all__ = [
    "Divergence",
    "EndOfLog",
    "Replay",
    "ReplayDivergence",
    "ReplayI2cBus",
    "ReplaySummary",
    "ReplayUart",
]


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
