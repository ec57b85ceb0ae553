"""A simulated I2C bus: transactions dispatched by address to virtual chips, with faults."""

from __future__ import annotations

from typing import Protocol

from firmware_ref.hal import I2cBusStuck, I2cNack
from sim_bridge.world.clock import SimClock

__all__ = ["I2cDevice", "VirtualI2cBus"]


class I2cDevice(Protocol):
    """The chip side of an I2C transaction."""

    address: int

    def i2c_transfer(self, write: bytes, read_len: int, now_us: int) -> bytes:
        """Handle one transaction (the bytes written, then ``read_len`` bytes to return).
        May raise ``I2cNack`` to refuse it."""
        ...


class VirtualI2cBus:
    """An ``firmware_ref.hal.I2cBus`` whose devices are virtual chips.

    Faults for tests: ``nack_next(n)`` makes the next n transactions fail with a NACK,
    ``stick(until_us)`` holds the bus (every transaction raises ``I2cBusStuck``) until then.
    ``transactions`` counts what went over the wire.
    """

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.devices: dict[int, I2cDevice] = {}
        self.transactions = 0
        self._nack_next = 0
        self._stuck_until = -1

    def attach(self, device: I2cDevice) -> None:
        if not 0x08 <= device.address <= 0x77:
            raise ValueError(f"I2C address 0x{device.address:02X} is reserved or not 7-bit")
        if device.address in self.devices:
            raise ValueError(f"two devices at I2C address 0x{device.address:02X}")
        self.devices[device.address] = device

    def nack_next(self, n: int = 1) -> None:
        self._nack_next += n

    def stick(self, until_us: int) -> None:
        self._stuck_until = until_us

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        now = self.clock.now_us()
        self.transactions += 1
        if now < self._stuck_until:
            raise I2cBusStuck(f"bus held low (until {self._stuck_until} µs)")
        if self._nack_next > 0:
            self._nack_next -= 1
            raise I2cNack(f"no ACK from 0x{addr:02X} (injected)")
        device = self.devices.get(addr)
        if device is None:
            raise I2cNack(f"no device at 0x{addr:02X}")
        data = device.i2c_transfer(bytes(write), read_len, now)
        if len(data) != read_len:
            raise AssertionError(f"device 0x{addr:02X} returned {len(data)} bytes for {read_len}")
        return data
