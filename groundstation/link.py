"""The serial link to the ground ESP32 (the relay), and the loop that joins link, fleet and log.

:class:`RelayLink` opens a pyserial port with ``serial.serial_for_url`` (a device path such
as ``/dev/ttyUSB0``, or a URL: ``socket://127.0.0.1:PORT``, ``loop://``, ``rfc2217://…``),
reads without blocking, frames with :mod:`protocol.serial_link` (COBS, CRC-16), and writes
without blocking (bytes the OS does not take wait in a bounded buffer). When the device goes
away (unplugged, TCP peer closed) it closes the port, reports ``link_lost`` and reopens it
with a back-off (``backoff_min_s`` doubling to ``backoff_max_s``); after reopening it sends
0x00 (flushing any partial frame in the relay) and a STATUS_REQUEST. Frames sent while the
link is down are dropped and counted: the fleet's retries cover commands.

:class:`GroundStation` is the glue a CLI or console drives from one loop: ``step()`` reads
the link, feeds the :class:`groundstation.fleet.Fleet`, sends what it polls, writes the
events to the :class:`groundstation.log.FleetLog` and hands them to listeners;
``run_until(predicate, timeout)`` repeats it. The fleet keeps its state across reconnects:
after the port opens it holds every frame until the relay answers (its BOOT status or the
reply to the STATUS_REQUEST; ``groundstation.fleet.RELAY_READY_TIMEOUT_S`` at most), then
re-sends what is pending once, so a command is not written into a relay that is still
resetting, nor re-sent twice (on the reconnect and again on the BOOT that follows it).
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import serial
from serial.urlhandler import protocol_loop

from groundstation.diagnosis import problems
from groundstation.fleet import CommandHandle, Fleet, FleetEvent, RetryPolicy
from groundstation.log import FleetLog
from protocol import fleet as fp
from protocol import serial_link as sl

__all__ = [
    "DEFAULT_BAUD",
    "DEFAULT_PORT",
    "GroundStation",
    "LinkError",
    "LinkEvent",
    "RelayLink",
]

DEFAULT_BAUD = 921600  # §8.1
DEFAULT_PORT = "/dev/ttyUSB0"  # the DevKitC-32E's CP2102N on Linux
TX_BUFFER = 65536  # bytes held while the OS cannot take them
_READ_CHUNK = 4096
_REJECT_LOG_INTERVAL_S = 5.0


class LinkError(Exception):
    """The serial link cannot be opened (the message names the port and why)."""


@dataclass(frozen=True)
class LinkEvent:
    """``kind``: link_connected, link_lost, link_reconnect_failed (the first failure of a
    series only), link_overflow."""

    time: float
    kind: str
    message: str
    attempt: int = 0


def _close_port(port: Any) -> None:
    # pyserial's socket:// skips closing its socket when shutdown() fails (a reset peer)
    sock = getattr(port, "_socket", None)
    with contextlib.suppress(Exception):  # closing a broken port may fail any way
        port.close()
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.close()


class RelayLink:
    """The laptop end of the serial link (see the module doc). Not thread-safe.

    ``opener(port, baudrate=…, timeout=0, write_timeout=0)`` opens the port (default
    ``serial.serial_for_url``); ``clock``: monotonic seconds for the back-off."""

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = DEFAULT_BAUD,
        clock: Callable[[], float] = time.monotonic,
        backoff_min_s: float = 0.1,
        backoff_max_s: float = 2.0,
        tx_buffer: int = TX_BUFFER,
        opener: Callable[..., Any] = serial.serial_for_url,
    ) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError(f"port: expected a device path or pyserial URL, got {port!r}")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate: must be a positive integer, got {baudrate!r}")
        if not 0 < backoff_min_s <= backoff_max_s:
            raise ValueError(
                f"backoff: need 0 < backoff_min_s <= backoff_max_s, got "
                f"{backoff_min_s!r}, {backoff_max_s!r}"
            )
        self.port = port
        self.baudrate = baudrate
        self.clock = clock
        self.backoff_min_s = backoff_min_s
        self.backoff_max_s = backoff_max_s
        self.tx_buffer = tx_buffer
        self._opener = opener
        self.parser = sl.SerialLinkParser()
        self.events: deque[LinkEvent] = deque(maxlen=1000)
        self.connects = 0  # successful opens
        self.dropped_frames = 0  # frames not sent: link down or buffer full
        self._serial: Any = None
        self._fd: int | None = None
        self._out = bytearray()
        self._backoff = backoff_min_s
        self._retry_at: float | None = None  # while down: when to try again
        self._failures = 0
        self._closed = False

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def _open_port(self) -> None:
        try:
            # A device is opened exclusively (flock): a second process opening the same USB
            # serial port would steal half of every frame. URLs (socket://, loop://) have no lock.
            exclusive = {} if "://" in self.port else {"exclusive": True}
            port = self._opener(
                self.port, baudrate=self.baudrate, timeout=0, write_timeout=0, **exclusive
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.port}: {exc}") from None
        fd: int | None
        try:
            fd = port.fileno()
            fd = fd if isinstance(fd, int) else None
        except (OSError, AttributeError, NotImplementedError, ValueError):
            fd = None
        if fd is None and isinstance(port, protocol_loop.Serial):
            port.write_timeout = None  # loop:// never blocks on its queue
        sock = getattr(port, "_socket", None)
        if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
            # socket://: small frames must not wait for Nagle's algorithm (40 ms per ACK)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._serial, self._fd = port, fd
        self._out.clear()
        self.parser.reset()
        self.connects += 1
        self._backoff = self.backoff_min_s
        self._retry_at = None
        self._failures = 0
        # flush a partial frame in the relay, then ask who it is
        self._out += b"\x00" + sl.StatusRequest().to_bytes()
        self._event("link_connected", f"connected to {self.port}")
        self._pump()

    def open(self) -> None:
        """Open the port now; :class:`LinkError` if it cannot be opened."""
        if self._closed:
            raise LinkError(f"link {self.port} is closed")
        if self._serial is None:
            self._open_port()

    def _event(self, kind: str, message: str, attempt: int = 0) -> None:
        self.events.append(LinkEvent(self.clock(), kind, message, attempt))

    def drain_events(self) -> list[LinkEvent]:
        out = list(self.events)
        self.events.clear()
        return out

    def _lost(self, why: object) -> None:
        port, self._serial, self._fd = self._serial, None, None
        _close_port(port)
        self.parser.flush()
        self._out.clear()
        self._retry_at = self.clock() + self._backoff
        self._event("link_lost", f"lost {self.port}: {why}")

    def _try_reconnect(self, now: float) -> None:
        if self._retry_at is None or now < self._retry_at:
            return
        try:
            self._open_port()
        except LinkError as exc:
            self._failures += 1
            if self._failures == 1:
                self._event("link_reconnect_failed", str(exc), self._failures)
            self._backoff = min(self.backoff_max_s, self._backoff * 2)
            self._retry_at = now + self._backoff

    def _pump(self) -> None:
        """Write what the OS takes now."""
        if self._serial is None or not self._out:
            return
        try:
            if self._fd is not None:
                _, writable, _ = select.select([], [self._fd], [], 0)
                if not writable:
                    return
            n = self._serial.write(bytes(self._out))
            n = len(self._out) if n is None else n
        except serial.SerialTimeoutException:
            return
        except (serial.SerialException, OSError, ValueError) as exc:
            self._lost(exc)
            return
        del self._out[:n]

    def fileno(self) -> int | None:
        """The open port's file descriptor, to wait on with ``select``; None while there is no
        port or it has none (``loop://``)."""
        return self._fd

    def send(self, *frames: Any) -> bool:
        """Queue frames (``protocol.serial_link`` frames) and write what the OS takes, in one
        write. False if the link is down or the buffer is full (those frames are dropped)."""
        if self._serial is None:
            self.dropped_frames += len(frames)
            return False
        ok = True
        for frame in frames:
            data = frame.to_bytes()
            if len(self._out) + len(data) > self.tx_buffer:
                self.dropped_frames += 1
                self._event("link_overflow", f"{self.port}: transmit buffer full, frame dropped")
                ok = False
                continue
            self._out += data
        self._pump()
        return ok and self._serial is not None

    def poll(self, now: float | None = None) -> list[Any]:
        """Reconnect if due, write pending bytes, and return the frames read so far (never
        blocks)."""
        if self._closed:
            return []
        now = self.clock() if now is None else now
        if self._serial is None:
            self._try_reconnect(now)
            if self._serial is None:
                return []
        self._pump()
        frames: list[Any] = []
        while self._serial is not None:
            try:
                data = self._serial.read(_READ_CHUNK)
            except (serial.SerialException, OSError, ValueError) as exc:
                self._lost(exc)
                break
            if not data:
                break
            frames += self.parser.feed(data)
            if len(data) < _READ_CHUNK:
                break
        return frames

    def wait(self, timeout: float) -> None:
        """Block up to ``timeout`` seconds until the port has bytes to read (or room for
        pending bytes); a port without a descriptor is polled every 5 ms."""
        if timeout <= 0:
            return
        if self._serial is not None and self._fd is not None:
            writers = [self._fd] if self._out else []
            try:
                select.select([self._fd], writers, [], timeout)
            except (OSError, ValueError):
                time.sleep(min(timeout, 0.005))
            return
        if self._serial is not None and isinstance(self._serial, protocol_loop.Serial):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not self._serial.in_waiting:
                time.sleep(min(0.005, max(0.0, deadline - time.monotonic())))
            return
        delay = timeout
        if self._serial is None and self._retry_at is not None:
            delay = min(delay, max(0.0, self._retry_at - self.clock()))
        time.sleep(min(delay, 0.05))

    def close(self) -> None:
        """Close the port for good (idempotent)."""
        self._closed = True
        if self._serial is not None:
            self._pump()  # best effort: what the OS takes now
            port, self._serial, self._fd = self._serial, None, None
            if port is not None:
                _close_port(port)
        self._out.clear()

    def __enter__(self) -> RelayLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "connected" if self.connected else "down"
        return f"RelayLink({self.port!r}, {state}, connects={self.connects})"


class GroundStation:
    """Link + fleet + log, driven from one loop (a CLI, the console, the gateway).

    ``step(timeout)`` waits up to ``timeout`` seconds for bytes (or until the fleet has
    something due), then reads, feeds the fleet, sends what it polls and logs the events.
    Listeners (``add_listener(fn)``) get every :class:`~groundstation.fleet.FleetEvent`
    and every :class:`LinkEvent`, after the log. The fleet's clock is the loop's clock.
    ``telemetry_log_interval``: log at most one TELEMETRY per drone per that many seconds
    (0, the default: every packet; listeners always get all). ``close()`` closes the link
    and the log."""

    def __init__(
        self,
        link: RelayLink,
        fleet: Fleet,
        log: FleetLog | None = None,
        *,
        telemetry_log_interval: float = 0.0,
    ) -> None:
        if not telemetry_log_interval >= 0:
            raise ValueError(
                f"telemetry_log_interval: must be >= 0 s, got {telemetry_log_interval!r}"
            )
        self.link = link
        self.fleet = fleet
        self.log = log
        self.telemetry_log_interval = telemetry_log_interval  # 0: log every TELEMETRY
        self._telemetry_logged: dict[int, float] = {}
        self.clock = fleet.clock
        self._listeners: list[Callable[[FleetEvent | LinkEvent], None]] = []
        self._rejects_logged = dict(fleet.rejects)
        self._rejects_at = self.clock()

    def add_listener(self, fn: Callable[[FleetEvent | LinkEvent], None]) -> None:
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[FleetEvent | LinkEvent], None]) -> None:
        self._listeners.remove(fn)

    def problems(self) -> list[str]:
        """What is wrong with the link and the fleet heard over it, one line each
        (:func:`groundstation.diagnosis.problems`)."""
        return problems(self.fleet, self.link)

    def open(self) -> None:
        """Open the link (:class:`LinkError` if it cannot be opened)."""
        self.link.open()
        self._dispatch()

    def step(self, timeout: float = 0.0) -> int:
        """One turn of the loop; returns the number of frames read."""
        now = self.clock()
        if timeout > 0:
            self.link.wait(min(timeout, max(0.0, self.fleet.next_due(now) - now)))
            now = self.clock()
        frames = self.link.poll(now)
        for frame in frames:
            self.fleet.handle_frame(frame, now)
        if not self.link.connected:
            self.fleet.link_lost(now)  # nothing goes out, nothing counts as an attempt
        outgoing = self.fleet.poll(now)
        if outgoing:
            self.link.send(*outgoing)
        self._dispatch(now)
        return len(frames)

    def _dispatch(self, now: float | None = None) -> None:
        for event in self.link.drain_events():
            if event.kind == "link_connected":
                self.fleet.link_connected(now)
            if self.log is not None:
                self.log.write(event.kind, message=event.message, port=self.link.port)
            for fn in self._listeners:
                fn(event)
        for event in self.fleet.drain_events():
            if self.log is not None and self._loggable(event):
                self.log.write(event.kind, **event.as_dict())
            for fn in self._listeners:
                fn(event)
        now = self.clock() if now is None else now
        if now - self._rejects_at >= _REJECT_LOG_INTERVAL_S:
            self._log_rejects(now)

    def _loggable(self, event: FleetEvent) -> bool:
        if event.kind != "telemetry" or self.telemetry_log_interval <= 0 or event.drone is None:
            return True
        last = self._telemetry_logged.get(event.drone)
        if last is not None and event.time - last < self.telemetry_log_interval:
            return False
        self._telemetry_logged[event.drone] = event.time
        return True

    def _log_rejects(self, now: float) -> None:
        self._rejects_at = now
        new = {r: n - self._rejects_logged.get(r, 0) for r, n in self.fleet.rejects.items()}
        new = {r: n for r, n in new.items() if n}
        if new and self.log is not None:
            self.log.write("rejects", new=new, total=dict(self.fleet.rejects))
        self._rejects_logged = dict(self.fleet.rejects)

    def command(
        self,
        cmd: fp.Command,
        drones: int | Iterable[int] | str = "all",
        *,
        timeout: float | None = None,
        retry: RetryPolicy | None = None,
    ) -> CommandHandle:
        """Start a command (:meth:`Fleet.command`) and send its first packets at once."""
        handle = self.fleet.command(cmd, drones, timeout=timeout, retry=retry)
        self.step()
        return handle

    def run_until(
        self, predicate: Callable[[], bool], timeout: float, *, max_step_s: float = 0.05
    ) -> bool:
        """Step until ``predicate()`` is true or ``timeout`` seconds passed (the loop's
        clock); returns the last value of ``predicate()``."""
        deadline = self.clock() + timeout
        while True:
            if predicate():
                return True
            now = self.clock()
            if now >= deadline:
                return bool(predicate())
            self.step(min(max_step_s, deadline - now))

    def run_for(self, seconds: float) -> None:
        """Step for ``seconds``."""
        self.run_until(lambda: False, seconds)

    def flush(self) -> None:
        """Hand out pending events and log the rejection counts now."""
        self._dispatch()
        self._log_rejects(self.clock())

    def close(self) -> None:
        """Flush, then close the link and the log."""
        self.flush()
        self.link.close()
        if self.log is not None:
            self.log.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
