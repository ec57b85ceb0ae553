"""The in-memory line (spec ``mem``): both ends of the simulation's own UART wire
(``sim_bridge.devices.uart.UartLink``) as links, timed by the simulation clock.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from firmware_ref.hal import Clock
from sim_bridge.devices.uart import DeviceUart, HostUart, UartLink

if TYPE_CHECKING:
    from sim_bridge.devices.uart import _Wire

from sim_bridge.links.base import Link
from sim_bridge.links.spec import (
    DEFAULT_BAUD,
    MEM_CAPACITY,
    _check_baud,
    _check_max_bytes,
)

__all__ = ["MemoryLink", "memory_pair"]


class MemoryLink(Link):
    """One end of an in-memory serial line inside the simulation (see :func:`memory_pair`).

    ``role`` is "host" (the firmware's end) or "device" (the chip's or flight controller's
    end); ``peer`` is the other end; ``uart`` the underlying ``HostUart``/``DeviceUart``;
    ``uart_link`` the ``UartLink``. ``overruns`` counts bytes lost because this end's
    receive buffer was full. Writes are never dropped (``dropped`` stays 0): they queue on
    the line and leave at this end's baud rate.
    """

    def __init__(self, uart: HostUart | DeviceUart, rx: _Wire, tx: _Wire, role: str) -> None:
        self.uart = uart
        self.role = role
        self.name = f"mem {role}"
        self.dropped = 0
        self._closed = False
        self._rx = rx
        self._tx = tx
        self.peer: MemoryLink
        self.uart_link: UartLink

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        return self.uart.read(max_bytes)

    def write(self, data: bytes) -> None:
        self._check_open()
        self.uart.write(bytes(data))

    @property
    def baudrate(self) -> int:
        return self.uart.baudrate

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        self.uart.set_baudrate(baud)

    @property
    def overruns(self) -> int:
        """Bytes that arrived into this end's full receive buffer and were lost."""
        return self._rx.overruns

    @property
    def in_flight(self) -> int:
        """Bytes this end wrote that have not yet reached the other end's buffer (as of the
        other end's last read)."""
        return self._tx.sent - self._tx.received

    def idle(self) -> bool:
        """Whether everything this end wrote has left the line."""
        return self._tx.line_free_us <= self._tx.clock.now_us()

    def _details(self) -> list[str]:
        details = [f"{self.baudrate} baud"]
        if self.overruns:
            details.append(f"{self.overruns} bytes overrun")
        return details


def memory_pair(
    clock: Clock, baud: int = DEFAULT_BAUD, capacity: int = MEM_CAPACITY
) -> tuple[MemoryLink, MemoryLink]:
    """An in-memory serial line on the simulation's ``clock``: ``(host_end, device_end)``.

    Both ends start at ``baud``; each receive buffer holds ``capacity`` bytes. Bytes arrive
    as the clock passes their stop bits (at most :func:`link_budget` bytes a second); an end
    whose baud rate differs from the sender's by more than 3 % receives garbage. Each end is
    the other's ``peer``; closing one leaves the other open.
    """
    _check_baud(baud)
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity <= 0:
        raise ValueError(f"capacity {capacity!r} must be a positive integer")
    if not isinstance(clock, Clock):
        raise ValueError(f"clock {clock!r} has no now_us(): a memory line needs the sim clock")
    line = UartLink(clock, baud, baud, host_buffer=capacity, device_buffer=capacity)  # type: ignore[arg-type]
    host = MemoryLink(line.host, line.to_host, line.to_device, "host")
    device = MemoryLink(line.device, line.to_device, line.to_host, "device")
    host.peer, device.peer = device, host
    host.uart_link = device.uart_link = line
    return host, device
