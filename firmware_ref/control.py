"""The cascaded PID controllers of thesis figure 4.1, in fixed point.

::

    position (X, Y) ─► roll/pitch setpoints ─► angle PIDs ─► rate setpoints ─► rate PIDs ─► Δpwm
    altitude (Z)    ─► throttle (hover feed-forward + PID)                                   │
                                                                              mixer ◄────────┘

The ESP32 runs the outer loops (altitude, position); the flight controller runs the inner
ones (angle → rate → differential PWM). ``AttitudeController`` and ``RateController`` stand
on their own so the virtual flight controller runs exactly this code.

Every PID runs in a rate group with a fixed interval ``dt``, so ``ki·dt`` and ``kd/dt`` are
computed once. Fixed-point states (see ``firmware_ref.fixed``):

| state             | format      | note                                                    |
|-------------------|-------------|---------------------------------------------------------|
| gains kp, kd      | Q16         |                                                         |
| ki·dt             | Q32 (int64) | integrator step per unit error; ≤ 2^31 (ki·dt < 0.5)     |
| integrator        | Q32 (int64) | in output units, clamped to ±i_limit; ki·dt·e < 2^62     |
| error, P, D terms | Q16 (int64) | formed in int64; the D filter state saturates to int32   |
| outputs           | Q16         | clamped to ±out_limit (so within int32)                  |
"""

from __future__ import annotations

import math

from firmware_ref import fixed as fx
from firmware_ref.estimation import lowpass_coefficient
from firmware_ref.params import Params

__all__ = [
    "AltitudeController",
    "AttitudeController",
    "Pid",
    "PositionController",
    "RateController",
]

_ROUND16 = 1 << 15
_INT32_MAX = fx.INT32_MAX
_INT32_MIN = fx.INT32_MIN


class Pid:
    """A fixed-point PID: derivative on measurement through a low-pass, integrator clamped
    to ±i_limit with conditional integration (no wind-up while the output saturates in the
    error's direction), output saturated to ±out_limit.

    Gains and limits are floats at set-up, in output units per input unit; ``dt_us`` is the
    interval between updates.
    """

    __slots__ = (
        "d",
        "d_alpha",
        "integ",
        "integ_limit",
        "kd",
        "kd_dt",
        "ki_dt",
        "kp",
        "out_limit",
        "prev",
    )

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        dt_us: int,
        out_limit: float,
        i_limit: float | None = None,
        d_cutoff_hz: float | None = None,
    ) -> None:
        if dt_us <= 0:
            raise ValueError(f"PID interval {dt_us!r} µs must be positive")
        dt = dt_us * 1e-6
        if not 0 <= ki * dt < 0.5:
            raise ValueError(f"PID ki·dt = {ki * dt!r} is outside [0, 0.5)")
        self.kp = fx.from_float(kp)
        self.kd = fx.from_float(kd)
        self.kd_dt = fx.from_float(kd / dt)
        self.ki_dt = math.floor(ki * dt * 2**32 + 0.5)
        self.out_limit = fx.from_float(out_limit)
        self.integ_limit = fx.from_float(out_limit if i_limit is None else i_limit) << 16
        self.d_alpha = (
            fx.ONE if d_cutoff_hz is None else fx.from_float(lowpass_coefficient(d_cutoff_hz, dt))
        )
        self.reset()

    def reset(self) -> None:
        """Forget the integrator, the derivative filter and the last measurement."""
        self.integ = 0
        self.d = 0
        self.prev: int | None = None

    def update(
        self, setpoint: int, measurement: int, rate: int | None = None, setpoint_rate: int = 0
    ) -> int:
        """One step: Q16 setpoint and measurement in, Q16 output out.

        ``rate`` is the measurement's time derivative when an estimator provides it (then
        the derivative term is kd·(setpoint_rate − rate)); otherwise it is differenced from
        the last measurement (zero on the first update after a reset). ``setpoint_rate`` is
        how fast the setpoint itself moves when its generator knows it (the commander's
        ramps and paths): a velocity feed-forward, so a moving setpoint is followed without
        the lag kd/kp·v a derivative on the measurement alone leaves, and still without the
        kick a differentiated setpoint step would give.

        The terms are formed in int64 (error, products rounded half up as ``fixed.mul``)
        and only the sum is saturated, as the C port computes them; every term is bounded
        (|e| < 2^32, gains < 2^31), so nothing overflows int64.
        """
        e = setpoint - measurement
        p = (self.kp * e + _ROUND16) >> 16
        if rate is None and self.kd_dt == 0 and self.d == 0:
            # no derivative gain (the attitude loops' tables): d_raw is 0, so the filtered D
            # term stays 0 (the general path below computes the same)
            self.prev = measurement
            d = 0
        else:
            if rate is not None:
                d_raw = (self.kd * (setpoint_rate - rate) + _ROUND16) >> 16
            elif self.prev is None:
                d_raw = 0
            else:
                d_raw = (self.kd_dt * (self.prev - measurement) + _ROUND16) >> 16
            self.prev = measurement
            d = self.d
            d += (self.d_alpha * (d_raw - d) + _ROUND16) >> 16
            d = _INT32_MAX if d > _INT32_MAX else _INT32_MIN if d < _INT32_MIN else d
            self.d = d
        step = (self.ki_dt * e + _ROUND16) >> 16
        integ = self.integ + step
        lim = self.integ_limit
        integ = lim if integ > lim else -lim if integ < -lim else integ
        u = p + ((integ + _ROUND16) >> 16) + d
        out_limit = self.out_limit
        if (u > out_limit and step > 0) or (u < -out_limit and step < 0):
            u = p + ((self.integ + _ROUND16) >> 16) + d  # hold the integrator
        else:
            self.integ = integ
        return out_limit if u > out_limit else -out_limit if u < -out_limit else u


def _pid(params: Params, name: str, dt_us: int, out_limit: float, i_limit: float, d_cut=None):
    return Pid(
        params[f"{name}.kp"],
        params[f"{name}.ki"],
        params[f"{name}.kd"],
        dt_us,
        out_limit,
        i_limit,
        d_cut,
    )


class AltitudeController:
    """Altitude (NED z) → collective throttle: hover feed-forward m·g/(4·kT) plus the PID
    of table 4.2 on the error z − z_sp (positive when too low, so more throttle)."""

    __slots__ = ("hover", "pid", "throttle_max", "throttle_min")

    def __init__(self, params: Params, dt_us: int) -> None:
        self.pid = _pid(
            params,
            "alt_pid",
            dt_us,
            params["alt_pid.out_limit"],
            params["alt_pid.i_limit"],
            params["alt_pid.d_cutoff_hz"],
        )
        self.hover = fx.from_float(params.hover_throttle)
        self.throttle_min = fx.from_float(params["limits.throttle_min"])
        self.throttle_max = fx.from_float(params["limits.throttle_max"])

    def reset(self) -> None:
        self.pid.reset()

    def update(self, z_sp: int, z: int, vz: int | None = None, vz_sp: int = 0) -> int:
        """Throttle (Q16 PWM ratio) for altitude setpoint ``z_sp`` (moving at ``vz_sp``) at
        estimate ``z`` (and climb rate ``vz``, NED, when the estimator gives it)."""
        # The PID sees the error as setpoint − measurement; with (−z) as the measurement
        # the error is z − z_sp and the derivative term opposes a descent (vz > 0).
        correction = self.pid.update(-z_sp, -z, None if vz is None else -vz, -vz_sp)
        t = self.hover + correction
        return self.throttle_min if t < self.throttle_min else min(t, self.throttle_max)


class PositionController:
    """North/East position → roll and pitch setpoints (table 4.5).

    The NED error is rotated into the heading frame, so the loops work at any yaw; a
    forward error needs a negative pitch (nose down accelerates +x), a rightward error a
    positive roll. Setpoints are limited to ±tilt_max (§4.2.8).
    """

    __slots__ = ("pid_x", "pid_y", "tilt_max")

    def __init__(self, params: Params, dt_us: int) -> None:
        tilt = params["limits.tilt_max"]
        d_cut = params["pos_pid.d_cutoff_hz"]
        self.pid_x = _pid(params, "pos_x_pid", dt_us, tilt, tilt, d_cut)
        self.pid_y = _pid(params, "pos_y_pid", dt_us, tilt, tilt, d_cut)
        self.tilt_max = fx.from_float(tilt)

    def reset(self) -> None:
        self.pid_x.reset()
        self.pid_y.reset()

    def update(
        self,
        n_sp: int,
        e_sp: int,
        n: int,
        e: int,
        yaw: int,
        vn: int | None = None,
        ve: int | None = None,
        vn_sp: int = 0,
        ve_sp: int = 0,
    ) -> tuple[int, int]:
        """(roll_sp, pitch_sp), Q16 radians, for a N/E setpoint (moving at vn_sp, ve_sp) at
        position (n, e), heading ``yaw`` and optionally the velocity (vn, ve)."""
        s, c = fx.sincos(yaw)
        # heading frame: x forward = R(ψ)ᵀ·(N, E); int64 sums of Q16 products, as the PIDs
        # take them (their error is formed in int64)
        fwd_sp = (c * n_sp + s * e_sp + _ROUND16) >> 16
        right_sp = (c * e_sp - s * n_sp + _ROUND16) >> 16
        fwd = (c * n + s * e + _ROUND16) >> 16
        right = (c * e - s * n + _ROUND16) >> 16
        if vn is None or ve is None:
            v_fwd = v_right = None
        else:
            v_fwd = (c * vn + s * ve + _ROUND16) >> 16
            v_right = (c * ve - s * vn + _ROUND16) >> 16
        v_fwd_sp = (c * vn_sp + s * ve_sp + _ROUND16) >> 16
        v_right_sp = (c * ve_sp - s * vn_sp + _ROUND16) >> 16
        pitch = -self.pid_x.update(fwd_sp, fwd, v_fwd, v_fwd_sp)
        roll = self.pid_y.update(right_sp, right, v_right, v_right_sp)
        return roll, pitch


class AttitudeController:
    """Angles → body-rate setpoints (table 4.4); the yaw error is wrapped to [−π, π)."""

    __slots__ = ("pitch", "roll", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        limit, i_limit = params["angle_pid.rate_limit"], params["angle_pid.i_limit"]
        self.roll = _pid(params, "angle_roll_pid", dt_us, limit, i_limit)
        self.pitch = _pid(params, "angle_pitch_pid", dt_us, limit, i_limit)
        self.yaw = _pid(params, "angle_yaw_pid", dt_us, limit, i_limit)

    def reset(self) -> None:
        self.roll.reset()
        self.pitch.reset()
        self.yaw.reset()

    def update(
        self, roll_sp: int, pitch_sp: int, yaw_sp: int, roll: int, pitch: int, yaw: int
    ) -> tuple[int, int, int]:
        """(p_sp, q_sp, r_sp) in Q16 rad/s."""
        # The yaw loop sees the wrapped error: setpoint = error, measurement = 0.
        yaw_err = fx.wrap_pi(fx.sub(yaw_sp, yaw))
        return (
            self.roll.update(roll_sp, roll),
            self.pitch.update(pitch_sp, pitch),
            self.yaw.update(yaw_err, 0),
        )


class RateController:
    """Body rates → differential PWM (table 4.3), each saturated to ±rate_pid.out_limit."""

    __slots__ = ("pitch", "roll", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        limit, i_limit = params["rate_pid.out_limit"], params["rate_pid.i_limit"]
        self.roll = _pid(params, "rate_roll_pid", dt_us, limit, i_limit)
        self.pitch = _pid(params, "rate_pitch_pid", dt_us, limit, i_limit)
        self.yaw = _pid(params, "rate_yaw_pid", dt_us, limit, i_limit)

    def reset(self) -> None:
        self.roll.reset()
        self.pitch.reset()
        self.yaw.reset()

    def update(
        self, p_sp: int, q_sp: int, r_sp: int, p: int, q: int, r: int
    ) -> tuple[int, int, int]:
        """(Δroll, Δpitch, Δyaw) PWM ratios in Q16."""
        return self.roll.update(p_sp, p), self.pitch.update(q_sp, q), self.yaw.update(r_sp, r)
