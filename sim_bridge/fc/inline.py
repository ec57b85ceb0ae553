"""The flight controller's loops run inside the SIL (``--fc inline``), as in the thesis's
Simulink model: angle → rate → differential PWM → mixer (figure 4.1).

It runs the firmware's own controllers (``firmware_ref.control.AttitudeController``,
``RateController``, ``firmware_ref.mixer.mix``) on what the firmware hands a flight
controller (``FcCommand``: armed, collective throttle, roll/pitch/yaw setpoints), with the
firmware's attitude estimate and the gyro. A real drone runs these loops on the F411 with
Betaflight; ``--fc virtual`` (``sim_bridge.fc.virtual_f411``) flies a virtual F411 spoken to
over MSP on a UART instead.

:class:`InlineFc` is this cascade behind the runner's flight-controller interface
(``sim_bridge.fc.interface``).
"""

from __future__ import annotations

from typing import Any

from firmware_ref.control import AttitudeController, RateController
from firmware_ref.firmware import FcCommand
from firmware_ref.mixer import mix
from firmware_ref.params import Params

__all__ = ["InlineFc", "InlineFlightController"]

_F = 1.0 / 65536


class InlineFlightController:
    """Rate loop every tick, angle loop every ``angle_every`` ticks (500 Hz at a 1 kHz tick,
    Betaflight's angle-mode practice of a slower outer loop). Disarmed, or with the
    collective at zero (motors cut), the outputs are zero and the integrators reset."""

    def __init__(self, params: Params, tick_us: int = 1000, angle_every: int = 2) -> None:
        self.attitude = AttitudeController(params, tick_us * angle_every)
        self.rate = RateController(params, tick_us)
        self.angle_every = angle_every
        self.ticks = 0
        self._rate_sp = (0, 0, 0)
        self.motors = (0, 0, 0, 0)  # Q16, as mixed

    def reset(self) -> None:
        self.attitude.reset()
        self.rate.reset()
        self._rate_sp = (0, 0, 0)

    def update(
        self,
        cmd: FcCommand,
        attitude: tuple[int, int, int],
        gyro: tuple[int, int, int],
    ) -> tuple[float, float, float, float]:
        """Motor PWM ratios (m1..m4, floats in [0, 1]) for this tick."""
        k = self.ticks
        self.ticks = k + 1
        if not cmd.armed or cmd.throttle <= 0:
            self.reset()
            self.motors = (0, 0, 0, 0)
            return 0.0, 0.0, 0.0, 0.0
        if k % self.angle_every == 0:
            self._rate_sp = self.attitude.update(cmd.roll, cmd.pitch, cmd.yaw, *attitude)
        d_roll, d_pitch, d_yaw = self.rate.update(*self._rate_sp, *gyro)
        self.motors = m = mix(cmd.throttle, d_roll, d_pitch, d_yaw)
        return m[0] * _F, m[1] * _F, m[2] * _F, m[3] * _F


class InlineFc:
    """``--fc inline``: the attitude cascade inside the loop, on the firmware's own attitude
    estimate and gyro (no UART: the firmware's ``FcCommand`` is handed over directly)."""

    uart = None
    protocol = "msp"  # not used: nothing crosses a link
    measures_imu = False
    realtime = False
    paces = False

    def __init__(self, params: Params, tick_us: int = 1000) -> None:
        self.fc = InlineFlightController(params, tick_us)

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        est, m = fw.attitude, fw.sensors
        return self.fc.update(cmd, (est.roll, est.pitch, est.yaw), (m.p, m.q, m.r))

    def metrics(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass
