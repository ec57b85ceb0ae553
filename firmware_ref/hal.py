"""The hardware abstraction layer: the only ways the firmware touches the world.

Three families implement these interfaces: the simulation (``sim_bridge.devices``: virtual
chips answer from plant truth), replay (``sim_bridge.logs.cqlog``: a recorded log plays the
same bytes back) and real hardware (a Linux I2C adapter, a pyserial port). The firmware
cannot tell which one it runs on.

Each interface is small on purpose; on Linux, for example::

    class LinuxI2c:                      # smbus2
        def transfer(self, addr, write, read_len):
            msgs = [i2c_msg.write(addr, write)] if write else []
            if read_len:
                msgs.append(i2c_msg.read(addr, read_len))
            try:
                self.bus.i2c_rdwr(*msgs)
            except OSError as exc:       # ENXIO/EREMOTEIO: no ACK; ETIMEDOUT: bus held
                raise (I2cNack if exc.errno in (6, 121) else I2cBusStuck)(str(exc)) from exc
            return bytes(msgs[-1]) if read_len else b""

    class SerialUart:                    # pyserial
        def read(self, max_bytes=4096): return self.port.read(min(self.port.in_waiting, max_bytes))
        def write(self, data): self.port.write(data)
        @property
        def baudrate(self): return self.port.baudrate
        def set_baudrate(self, baud): self.port.baudrate = baud

The radio is ESP-NOW (:class:`Radio`, polled: the ESP-IDF callbacks only queue) and
:class:`Nvs` the few values that survive a reboot (the fleet key, the boot epoch).

Time is not read from a clock by the firmware: the scheduler hands every task the tick's
time in integer microseconds. ``Clock`` is what the runner (or a real-time main loop) uses to
produce those ticks, and what a recorder stamps events with.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

__all__ = [
    "Clock",
    "HalError",
    "I2cBus",
    "I2cBusStuck",
    "I2cError",
    "I2cNack",
    "Nvs",
    "Radio",
    "RadioError",
    "RadioFrame",
    "Uart",
]


class HalError(Exception):
    """A failed operation on a HAL interface; drivers catch it, count it and retry."""


class I2cError(HalError):
    """An I2C transaction failed."""


class I2cNack(I2cError):
    """The address or a data byte was not acknowledged: no device, or the device refused."""


class I2cBusStuck(I2cError):
    """The bus did not complete the transaction (SDA or SCL held low, clock stretching
    beyond the timeout): the bus, not one device, is in trouble."""


@runtime_checkable
class I2cBus(Protocol):
    """An I2C master."""

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        """One transaction with the 7-bit address ``addr``: START, write ``write`` (may be
        empty), then if ``read_len`` > 0 a repeated START and read ``read_len`` bytes, STOP.

        Returns the bytes read (``b""`` when ``read_len`` is 0). Raises :class:`I2cNack` or
        :class:`I2cBusStuck`.
        """
        ...


@runtime_checkable
class Uart(Protocol):
    """One UART, 8N1, non-blocking."""

    def read(self, max_bytes: int = 4096) -> bytes:
        """The bytes received since the last read, at most ``max_bytes``; ``b""`` if none."""
        ...

    def write(self, data: bytes) -> None:
        """Queue ``data`` for transmission (returns at once)."""
        ...

    @property
    def baudrate(self) -> int:
        """The current baud rate."""
        ...

    def set_baudrate(self, baud: int) -> None:
        """Change the baud rate (bytes still queued are sent at the new rate)."""
        ...


class RadioError(HalError):
    """An ESP-NOW call failed; ``code`` is the ``esp_now.h`` name (``ESP_ERR_ESPNOW_FULL``,
    ``ESP_ERR_ESPNOW_NOT_FOUND``, ``ESP_ERR_ESPNOW_NO_MEM``, ``ESP_ERR_ESPNOW_ARG``,
    ``ESP_ERR_ESPNOW_EXIST``, ...)."""

    def __init__(self, code: str, message: str = "") -> None:
        super().__init__(f"{code}: {message}" if message else code)
        self.code = code


class RadioFrame(NamedTuple):
    """One received ESP-NOW packet: the sender's MAC, the body (what ``esp_now_recv_cb``
    hands over), and the received signal strength (``rx_ctrl.rssi``, dBm)."""

    src: bytes
    data: bytes
    rssi_dbm: int


@runtime_checkable
class Radio(Protocol):
    """ESP-NOW on the ESP32 (ESP-IDF ``esp_now.h``), polled: what the receive and send
    callbacks delivered since the last call comes back from :meth:`receive` and
    :meth:`sent`, in order (the callbacks run in the Wi-Fi task and only queue)."""

    @property
    def mac(self) -> bytes:
        """This station's MAC (6 bytes)."""
        ...

    def add_peer(self, mac: bytes, channel: int = 0) -> None:
        """``esp_now_add_peer`` (unencrypted). Raises RadioError ``ESP_ERR_ESPNOW_FULL``
        (20 peers, the broadcast one included) or ``ESP_ERR_ESPNOW_EXIST``."""
        ...

    def del_peer(self, mac: bytes) -> None:
        """``esp_now_del_peer``. Raises RadioError ``ESP_ERR_ESPNOW_NOT_FOUND``."""
        ...

    def send(self, mac: bytes, data: bytes) -> None:
        """``esp_now_send`` to a peer (``ff:ff:ff:ff:ff:ff`` broadcasts); returns at once, the
        outcome comes back through :meth:`sent`. Raises RadioError ``ESP_ERR_ESPNOW_NOT_FOUND``
        (not a peer), ``ESP_ERR_ESPNOW_ARG`` (over 250 bytes), ``ESP_ERR_ESPNOW_NO_MEM``."""
        ...

    def receive(self) -> list[RadioFrame]:
        """The packets received since the last call."""
        ...

    def sent(self) -> list[tuple[bytes, bool]]:
        """The send callbacks since the last call: (destination MAC, ``ESP_NOW_SEND_SUCCESS``);
        success means received at the MAC layer (ACKed, for unicast), not delivered to the
        application."""
        ...


@runtime_checkable
class Nvs(Protocol):
    """Non-volatile storage (ESP-IDF NVS): small values that survive a reboot."""

    def get(self, key: str) -> bytes | None:
        """The value stored under ``key``, or None."""
        ...

    def set(self, key: str, value: bytes) -> None:
        """Store and commit ``value`` (``nvs_set_blob`` + ``nvs_commit``)."""
        ...


@runtime_checkable
class Clock(Protocol):
    """A monotonic clock in integer microseconds."""

    def now_us(self) -> int: ...
