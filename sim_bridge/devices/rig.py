"""The drone's sensor hardware, simulated: the three virtual chips on their buses.

``SensorRig`` puts a virtual MS5611 and IST8310 on one I2C bus and a virtual NEO-M8 on a
UART, all measuring one truth source, and hands the firmware their buses as a
``firmware_ref.drivers.suite.SensorHal``. The runner calls ``step(now_us)`` once per tick
before the firmware's tick, so the chips that act on their own (the GNSS receiver sends its
solutions on time) do so.
"""

from __future__ import annotations

from firmware_ref.drivers.suite import SensorHal
from sim_bridge.devices.bus import VirtualI2cBus
from sim_bridge.devices.ist8310 import Ist8310Chip
from sim_bridge.devices.ms5611 import Ms5611Chip
from sim_bridge.devices.neo_m8 import NeoM8Device
from sim_bridge.devices.uart import UartLink
from sim_bridge.world.clock import SimClock
from sim_bridge.world.truth import Truth

__all__ = ["SensorRig"]


class SensorRig:
    """Virtual MS5611 (0x77) and IST8310 (0x0E) on ``i2c``, a NEO-M8 on ``gps`` (9600 baud
    at power-on). ``seed`` seeds every chip's noise (each its own stream); ``noise=False``
    turns all noise off."""

    def __init__(self, truth: Truth, clock: SimClock, seed: int = 0, noise: bool = True) -> None:
        self.clock = clock
        self.i2c = VirtualI2cBus(clock)
        scale = 1.0 if noise else 0.0
        self.baro = Ms5611Chip(truth, seed=seed * 3 + 1, noise_m=0.15 * scale)
        self.compass = Ist8310Chip(truth, seed=seed * 3 + 2, noise_ut=0.6 * scale)
        self.i2c.attach(self.baro)
        self.i2c.attach(self.compass)
        self.gps_link = UartLink(clock, host_baud=9600, device_baud=9600)
        self.receiver = NeoM8Device(
            truth,
            self.gps_link.device,
            clock,
            seed=seed * 3 + 3,
            noise_m=0.15 * scale,
            vel_noise_mps=0.1 * scale,
        )

    def hal(self) -> SensorHal:
        """The buses as the firmware sees them."""
        return SensorHal(i2c=self.i2c, gps=self.gps_link.host)

    def step(self, now_us: int) -> None:
        """Let the chips that act on their own act (before the firmware's tick)."""
        self.receiver.update(now_us)
