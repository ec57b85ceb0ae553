"""A simulated serial line between the firmware and a chip, with real UART timing.

Each direction is a wire: bytes leave at the sender's baud rate (10 bit times per byte,
8N1) and reach the receiver's buffer when their stop bit has passed. A receiver set to a
different baud rate than the sender (more than 3 % apart, as real UARTs tolerate) gets
garbage: every byte arrives, but wrong, as a mis-clocked UART samples it. The receive
buffer has a capacity (the ESP32's UART driver ring buffer); bytes arriving into a full
buffer are lost and counted.
"""

from __future__ import annotations

from collections import deque

from sim_bridge.world.clock import SimClock

__all__ = ["DeviceUart", "HostUart", "UartLink"]

BITS_PER_BYTE = 10  # start + 8 data + stop


def byte_time_us(baud: int) -> float:
    return BITS_PER_BYTE * 1e6 / baud


def _garble(data: bytes, tx_baud: int, rx_baud: int) -> bytes:
    """What a receiver at ``rx_baud`` makes of bytes sent at ``tx_baud``: a deterministic
    scramble of every byte (repeatable in tests; no frame survives it)."""
    key = (tx_baud * 31 + rx_baud) & 0xFF
    return bytes(((b * 167 + key) & 0xFF) ^ 0x5A for b in data)


class _Wire:
    """One direction of the line."""

    def __init__(self, clock: SimClock, capacity: int) -> None:
        self.clock = clock
        self.capacity = capacity
        self.inflight: deque[tuple[float, float, bytes, int]] = (
            deque()
        )  # start, per byte, data, baud
        self.line_free_us = 0.0
        self.buffer = bytearray()
        self.sent = 0
        self.received = 0
        self.overruns = 0

    def send(self, data: bytes, baud: int) -> None:
        if not data:
            return
        now = self.clock.now_us()
        start = max(float(now), self.line_free_us)
        per = byte_time_us(baud)
        self.inflight.append((start, per, bytes(data), baud))
        self.line_free_us = start + per * len(data)
        self.sent += len(data)

    def receive(self, rx_baud: int, max_bytes: int) -> bytes:
        if not self.inflight and not self.buffer:
            return b""  # the common case of a polled, idle line
        now = self.clock.now_us()
        while self.inflight:
            start, per, data, tx_baud = self.inflight[0]
            # the epsilon: a stop bit ending exactly now has arrived, float rounding or not
            arrived = min(len(data), int((now - start) / per + 1e-6)) if now >= start else 0
            if arrived <= 0:
                break
            whole = arrived == len(data)
            chunk = data if whole else data[:arrived]
            if abs(tx_baud - rx_baud) > 0.03 * tx_baud:
                chunk = _garble(chunk, tx_baud, rx_baud)
            room = self.capacity - len(self.buffer)
            n = len(chunk)
            if n <= room:
                self.buffer += chunk
            else:
                self.buffer += chunk[:room]
                self.overruns += n - room
            self.received += n
            if whole:
                self.inflight.popleft()
            else:
                self.inflight[0] = (start + per * arrived, per, data[arrived:], tx_baud)
                break
        buf = self.buffer
        if not buf:
            return b""  # bytes on the wire, none arrived yet
        if len(buf) <= max_bytes:
            out = bytes(buf)
            buf.clear()
            return out
        out = bytes(buf[:max_bytes])
        del buf[:max_bytes]
        return out


class _End:
    """One end of the line: it sends on one wire and receives on the other."""

    def __init__(self, rx: _Wire, tx: _Wire, baud: int) -> None:
        self._rx = rx
        self._tx = tx
        self._baud = baud

    def read(self, max_bytes: int = 4096) -> bytes:
        rx = self._rx
        if not rx.inflight and not rx.buffer:
            return b""  # _Wire.receive's idle case, without the call (polled every tick)
        return rx.receive(self._baud, max_bytes)

    def write(self, data: bytes) -> None:
        self._tx.send(data, self._baud)

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        if baud <= 0:
            raise ValueError(f"baud rate {baud!r} must be positive")
        self._baud = baud


class HostUart(_End):
    """The firmware's end: a ``firmware_ref.hal.Uart``."""


class DeviceUart(_End):
    """The chip's end, with the same calls."""

    def idle(self) -> bool:
        """Whether everything the chip wrote has left the line (a chip changes its baud
        rate only then, as a u-blox receiver finishes its ACK first)."""
        return self._tx.line_free_us <= self._tx.clock.now_us()


class UartLink:
    """A serial line: ``host`` is the firmware's UART, ``device`` the chip's."""

    def __init__(
        self,
        clock: SimClock,
        host_baud: int = 9600,
        device_baud: int = 9600,
        host_buffer: int = 1024,
        device_buffer: int = 1024,
    ) -> None:
        self.to_host = _Wire(clock, host_buffer)
        self.to_device = _Wire(clock, device_buffer)
        self.host = HostUart(self.to_host, self.to_device, host_baud)
        self.device = DeviceUart(self.to_device, self.to_host, device_baud)
