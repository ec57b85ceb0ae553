"""What the SIL runner asks of a flight controller, whichever one flies the run.

The ESP32 firmware commands a flight controller over a UART (MSP or MAVLink); the flight
controller flies the motors. In the simulation that flight controller is one of
``sim_bridge.fc``'s: the inline cascade (``inline``), the virtual F411 (``virtual_f411``,
over a simulated UART or a pty), Betaflight's SITL build (``betaflight_sitl``) or a board
outside the process (``external``). Each offers the runner the same small surface, once a
tick::

    firmware.tick ─► FcCommand ─► fc.pwm(...) ─► four motor commands ─► plant.step

``uart`` is the firmware's end of the FC link (None when the loops run inline and the
firmware's ``FcCommand`` is handed over directly). ``measures_imu``: the FC measures the IMU
itself (the runner then gives the firmware no IMU model). ``realtime``: the FC lives on the
wall clock, so the run is in real time; ``paces``: its ``pwm`` itself holds the runner's
loop to the wall clock (else the runner paces its ticks). ``protocol`` names what the
firmware speaks on ``uart``. The MAVLink HIL bridge (``sim_bridge.fc.hil``) flies the plant
without the ESP32 in the loop and so has no place behind this interface.
"""

from __future__ import annotations

from typing import Any, Protocol

from firmware_ref.firmware import FcCommand, Firmware
from firmware_ref.hal import Uart

__all__ = ["FlightController", "MotorCommands"]

MotorCommands = tuple[float, float, float, float]  # thesis order m1..m4, 0..1 of full PWM


class FlightController(Protocol):
    """A flight controller the SIL runner flies with (see the module's docstring)."""

    uart: Uart | None
    protocol: str  # "msp" or "mavlink": what the firmware's FC link speaks on ``uart``
    measures_imu: bool
    realtime: bool
    paces: bool

    def pwm(
        self,
        now_us: int,
        cmd: FcCommand,
        fw: Firmware,
        rates: tuple[float, float, float],
        f_body: tuple[float, float, float],
        plant: Any,
    ) -> MotorCommands:
        """The motor commands of this tick, given the firmware's command and the plant's
        body rates (rad/s) and specific force (m/s²) in FRD."""
        ...

    def metrics(self) -> dict[str, Any]:
        """What the flight controller adds to the run's metrics (may be empty)."""
        ...

    def close(self) -> None:
        """Release what it holds (sockets, a pty); idempotent."""
        ...
