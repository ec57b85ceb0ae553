"""The recording HAL: wrappers that pass every call of the firmware to any HAL implementation
(virtual chips, real hardware) unchanged and write it to a cqlog (``sim_bridge.logs.cqlog``)
with the clock's time: :class:`RecordingI2cBus` and :class:`RecordingUart`."""

from __future__ import annotations

from firmware_ref.hal import Clock, I2cBus, I2cError, Uart
from sim_bridge.logs.cqlog import (
    I2C_ERRORS,
    LogWriter,
)

__all__ = ["RecordingI2cBus", "RecordingUart"]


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
