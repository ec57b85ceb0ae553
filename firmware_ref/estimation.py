"""State estimation of the flight computer (thesis §4.2.3, eq. 4.1–4.3, appendices C and D).

Each estimator is a small state record with an ``update`` method. Inputs and outputs are
plain Q16 ints (or small tuples of them), parameters are converted to fixed point once, when
the record is built, and nothing here reads a clock: the update interval ``dt_us`` is fixed
at construction (the period of the rate group the filter runs in).

- :class:`ComplementaryAttitude` — roll and pitch, eq. 4.3 (α = ``est.comp_alpha``).
- :class:`HeadingFilter` — yaw: tilt-compensated magnetometer heading fused with the gyro.
- :class:`AltitudeFilter` — z (NED, down) and v_z: barometer fused with vertical acceleration.
- :class:`PositionAxis`, :class:`HorizontalFilter` — N/E position and velocity: delayed GNSS
  fused with horizontal acceleration.
- :class:`LowPass` — first-order low-pass (the LPF the thesis puts on baro and GNSS, §4.2.3).
- :class:`Madgwick` — the alternative attitude filter of appendix D, in float32.
- :func:`make_attitude_estimator` — complementary or Madgwick by ``est.attitude_filter``,
  behind one interface (:class:`ComplementaryAHRS`, :class:`MadgwickAHRS`).
- :func:`accel_ned`, :func:`mag_heading`, :func:`euler_rates` — the shared kinematics.

Frames and signs (DESIGN.md): NED world, FRD body, Euler ZYX with R = Z(ψ)·Y(θ)·X(φ)
(eq. 3.2–3.3). The accelerometer input is the specific force f in the body frame (level and
still: f = (0, 0, −g)); the gyro input is the body rate (p, q, r) in rad/s.

Fixed-point formats
-------------------

| what                                   | format | C type  | range, resolution             |
|----------------------------------------|--------|---------|-------------------------------|
| inputs, outputs (m, m/s, m/s², rad …)  | Q16    | int32_t | see ``fixed.py``              |
| filter states (angles, z, v, LPF)      | Q32    | int64_t | ±32768 units, 2.3e-10         |
| coefficients: dt, 1−α, k·dt, LPF gain  | Q32    | int64_t | [0, 1] (dt ≤ 0.25 s), 2.3e-10 |

Q32 states keep the sub-LSB part of small per-tick increments (1 ms · 2.5e-3 rad/s is far
below the Q16 step), so the fixed-point filter does not lose slow rates to rounding. Two
operations touch them, both with the rounding rule of ``fixed.mul`` (add half, arithmetic
shift):

- Q16 × Q32 → Q32: ``(x·c + 2^15) >> 16``. With |x| ≤ 2^31 and |c| ≤ 2^32 the product stays
  within ±2^63 (int64): every coefficient is ≤ 1, and dt ≤ 0.25 s keeps ``dt32`` ≤ 2^30.
- Q32 → Q16: ``(s + 2^15) >> 16``; innovations are saturated to int32 (``fixed.sat``) before
  they are multiplied by a gain.

Input domain: every Q16 input within ±2^30 (16384 rad/s, m/s², µT), far beyond the sensors
(gyro ±2000 °/s = ±34.9 rad/s, accelerometer ±16 g); negations and sums of inputs then stay
in int32 and every intermediate below in int64. Position/altitude states are held to the
Q16 range (±32768 m, ±32768 m/s).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from firmware_ref import fixed as fx
from firmware_ref.params import Params

__all__ = [
    "COS_MIN",
    "AltitudeFilter",
    "AttitudeEstimator",
    "ComplementaryAHRS",
    "ComplementaryAttitude",
    "HeadingFilter",
    "HorizontalFilter",
    "LowPass",
    "Madgwick",
    "MadgwickAHRS",
    "PositionAxis",
    "accel_ned",
    "accel_ned_tilt",
    "euler_rates",
    "lowpass_coefficient",
    "mag_heading",
    "mag_heading_tilt",
    "make_attitude_estimator",
]

_sincos = fx.sincos
_atan2 = fx.atan2
_mul = fx.mul
_muldiv = fx.muldiv
_div = fx.div
_isqrt = fx.isqrt
_math_isqrt = math.isqrt
_I32_MAX = fx.INT32_MAX
_I32_MIN = fx.INT32_MIN
_sat = fx.sat

_PI = fx.PI
_TWO_PI = fx.TWO_PI
_RND = 1 << 15  # rounding bias of a Q16×Q32 → Q32 product and of Q32 → Q16
_PI32 = 13493037705  # round(π · 2^32)
_TWO_PI32 = 2 * _PI32
_HALF_PI32 = _PI32 >> 1
_STATE_MAX = (1 << 47) - 1  # Q32 states held to the Q16 (int32) range
_STATE_MIN = -(1 << 47)
_COEF_MAX = 1 << 32  # 1.0 in Q32: the largest coefficient

COS_MIN = fx.ONE >> 4
"""|cos θ| is held at 1/16 or more in the Euler-rate kinematics (the ZYX singularity at
θ = ±90°): beyond ±86.4° pitch, tan θ and 1/cos θ stop growing at 16."""

MAX_CORRECTION_GAP_US = 500_000
"""A measurement correction weighs the time since the previous sample, up to this much."""

_DT_MAX_US = 250_000


def _coef32(x: float) -> int:
    """A coefficient in [0, 1] as Q32, rounded half up (set-up only)."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"coefficient {x!r} is outside [0, 1]")
    return math.floor(x * 4294967296.0 + 0.5)


def _dt32(dt_us: int) -> int:
    """An interval in integer µs as Q32 seconds, rounded half up (set-up only)."""
    if not isinstance(dt_us, int) or not 0 < dt_us <= _DT_MAX_US:
        raise ValueError(f"update interval {dt_us!r} µs must be an int in (0, {_DT_MAX_US}]")
    return ((dt_us << 32) + 500_000) // 1_000_000


# -- shared kinematics ----------------------------------------------------------------------


def euler_rates(roll: int, pitch: int, p: int, q: int, r: int) -> tuple[int, int, int]:
    """ZYX Euler-angle rates (φ̇, θ̇, ψ̇) from body rates, Q16 in and out.

    φ̇ = p + (q·sin φ + r·cos φ)·tan θ, θ̇ = q·cos φ − r·sin φ, ψ̇ = (q·sin φ + r·cos φ)/cos θ,
    with cos θ held at :data:`COS_MIN` or more (pitch is within ±π/2, so cos θ ≥ 0).
    """
    sr, cr = _sincos(roll)
    sp, cp = _sincos(pitch)
    if cp < COS_MIN:
        cp = COS_MIN
    t = _mul(q, sr) + _mul(r, cr)  # |t| ≤ |q| + |r| < 2^31 in the input domain
    return (
        _sat(p + _muldiv(t, sp, cp)),
        _sat(_mul(q, cr) - _mul(r, sr)),
        _div(t, cp),
    )


def accel_ned(
    roll: int, pitch: int, yaw: int, fx_: int, fy: int, fz: int, gravity: int
) -> tuple[int, int, int]:
    """Kinematic acceleration in NED, R·f + (0, 0, g), from body specific force (Q16).

    Level and still (f = (0, 0, −g)) gives (0, 0, 0); a climb gives a negative down component.
    """
    return accel_ned_tilt(_sincos(roll) + _sincos(pitch), yaw, fx_, fy, fz, gravity)


def accel_ned_tilt(
    tilt: tuple[int, int, int, int], yaw: int, fx_: int, fy: int, fz: int, gravity: int
) -> tuple[int, int, int]:
    """:func:`accel_ned` with the attitude's ``tilt`` = (sin φ, cos φ, sin θ, cos θ) already
    computed (every attitude estimator keeps it: one rotation's trigonometry serves all)."""
    sr, cr, sp, cp = tilt
    sy, cy = _sincos(yaw)
    # R = Z(ψ)·Y(θ)·X(φ), applied right to left. The products are fixed.mul written out:
    # |f| < 2^30 and |sin|, |cos| <= 2^16 keep them (and their sums) within int32.
    r = _RND
    y1 = ((cr * fy + r) >> 16) - ((sr * fz + r) >> 16)
    z1 = ((sr * fy + r) >> 16) + ((cr * fz + r) >> 16)
    x2 = ((cp * fx_ + r) >> 16) + ((sp * z1 + r) >> 16)
    z2 = ((cp * z1 + r) >> 16) - ((sp * fx_ + r) >> 16)
    return (
        _sat(((cy * x2 + r) >> 16) - ((sy * y1 + r) >> 16)),
        _sat(((sy * x2 + r) >> 16) + ((cy * y1 + r) >> 16)),
        _sat(z2 + gravity),
    )


def mag_heading(mx: int, my: int, mz: int, roll: int, pitch: int, declination: int = 0) -> int:
    """Tilt-compensated heading (true yaw ψ, Q16 rad in [−π, π]) from the body-frame field.

    The field is rotated back by roll and pitch, m_h = Y(θ)·X(φ)·m_b = Z(ψ)ᵀ·m_n; with the
    magnetic field m_n = (B_N, 0, B_D) in the magnetic-north frame, m_h = (B_N cos ψ_m,
    −B_N sin ψ_m, ·), so ψ_m = atan2(−m_hy, m_hx) and ψ = ψ_m + declination (east positive).
    Any field unit works (µT, gauss, counts) with components within ±2^29 in Q16.
    """
    return mag_heading_tilt(mx, my, mz, _sincos(roll) + _sincos(pitch), declination)


def mag_heading_tilt(
    mx: int, my: int, mz: int, tilt: tuple[int, int, int, int], declination: int = 0
) -> int:
    """:func:`mag_heading` with the attitude's ``tilt`` = (sin φ, cos φ, sin θ, cos θ)."""
    sr, cr, sp, cp = tilt
    r = _RND  # fixed.mul written out: |m| < 2^29 keeps every product within int32
    xh = ((mx * cp + r) >> 16) + (((((my * sr + r) >> 16) + ((mz * cr + r) >> 16)) * sp + r) >> 16)
    yh = ((my * cr + r) >> 16) - ((mz * sr + r) >> 16)
    h = _atan2(-yh, xh) + declination
    if h > _PI:
        h -= _TWO_PI
    elif h < -_PI:
        h += _TWO_PI
    return h


# -- complementary attitude (eq. 4.3, appendix C / D.1) -------------------------------------


class ComplementaryAttitude:
    """Roll and pitch from the accelerometer blended with the integrated gyro (eq. 4.3).

    Recursive form of eq. 4.3 / D.1: θ_k = α·(θ_{k−1} + θ̇·dt) + (1 − α)·θ_acc, computed as
    θ_pred + (1 − α)·(θ_acc − θ_pred) so the roll error can be wrapped at ±π. α applies per
    update, so the accelerometer time constant is dt·α/(1 − α) (49 ms at 1 kHz, α = 0.98).

    The gyro is integrated through the ZYX Euler-rate kinematics (:func:`euler_rates`, using
    the previous estimate), or as φ̇ = p, θ̇ = q, ψ̇ = r when ``est.comp_small_angle`` is set
    (thesis eq. D.2 and appendix C integrate the body rates directly, which is that form;
    it costs 2.4 µs per update here against 5.7 µs, and is off by default). The ψ̇ of
    the last update is kept in ``yaw_rate`` for the :class:`HeadingFilter`.

    Tilt from the specific force f (exact for ZYX, any attitude with |θ| < 90°):
    roll_acc = atan2(−f_y, −f_z), pitch_acc = atan2(f_x, √(f_y² + f_z²)). Appendix C writes
    them with the apparent acceleration a = −f: its pitch, atan(−a_x / √(a_y² + a_z²)), is the
    same angle; its roll, atan(a_y / √(a_x² + a_z²)) = asin(sin φ·cos θ), equals φ only when
    θ = 0 and saturates at ±90°, while atan2(a_y, a_z) = atan2(−f_y, −f_z) is exact and covers
    the whole circle.

    Outputs ``roll`` in [−π, π] and ``pitch`` in [−π/2, π/2], Q16 rad; the state is Q32.
    """

    __slots__ = (
        "_dt32",
        "_k32",
        "_pitch32",
        "_roll32",
        "_small",
        "pitch",
        "roll",
        "tilt",
        "yaw_rate",
    )

    def __init__(self, params: Params, dt_us: int) -> None:
        self._dt32 = _dt32(dt_us)
        self._k32 = _coef32(1.0 - params["est.comp_alpha"])
        self._small = bool(params["est.comp_small_angle"])
        self.reset()

    def reset(self, roll: int = 0, pitch: int = 0) -> None:
        """Restart from the given angles (Q16; the thesis starts from 0)."""
        self._roll32 = roll << 16
        self._pitch32 = pitch << 16
        self.roll = roll
        self.pitch = pitch
        self.tilt = _sincos(roll) + _sincos(pitch)
        self.yaw_rate = 0

    def update(self, p: int, q: int, r: int, ax: int, ay: int, az: int) -> tuple[int, int]:
        """One step with body rates (p, q, r) and specific force (ax, ay, az); → (roll, pitch)."""
        dt32 = self._dt32
        if self._small:
            roll_rate = p
            pitch_rate = q
            self.yaw_rate = r
        else:
            sr, cr, sp, cp = self.tilt  # of the previous estimate
            if cp < COS_MIN:
                cp = COS_MIN
            # |q|, |r| < 2^30 and |sin|, |cos| <= 2^16: these products cannot saturate, so
            # they are fixed.mul written out (the same bits, without the call).
            t = ((q * sr + _RND) >> 16) + ((r * cr + _RND) >> 16)
            # fixed.muldiv(t, sp, cp) and fixed.div(t, cp) written out: cp > 0, so the
            # quotients truncate toward zero by the sign of the numerator
            n = t * sp
            x = p + (n // cp if n >= 0 else -(-n // cp))
            roll_rate = _I32_MAX if x > _I32_MAX else _I32_MIN if x < _I32_MIN else x
            pitch_rate = ((q * cr + _RND) >> 16) - ((r * sr + _RND) >> 16)
            n = t << 16
            x = n // cp if n >= 0 else -(-n // cp)
            self.yaw_rate = _I32_MAX if x > _I32_MAX else _I32_MIN if x < _I32_MIN else x
        r32 = self._roll32 + ((roll_rate * dt32 + _RND) >> 16)
        p32 = self._pitch32 + ((pitch_rate * dt32 + _RND) >> 16)
        while r32 > _PI32:
            r32 -= _TWO_PI32
        while r32 < -_PI32:
            r32 += _TWO_PI32
        if p32 > _HALF_PI32:
            p32 = _HALF_PI32
        elif p32 < -_HALF_PI32:
            p32 = -_HALF_PI32

        k32 = self._k32
        e = _atan2(-ay, -az) - ((r32 + _RND) >> 16)
        if e > _PI:
            e -= _TWO_PI
        elif e < -_PI:
            e += _TWO_PI
        r32 += (e * k32 + _RND) >> 16
        if r32 > _PI32:
            r32 -= _TWO_PI32
        elif r32 < -_PI32:
            r32 += _TWO_PI32
        e = _atan2(ax, _math_isqrt(ay * ay + az * az)) - ((p32 + _RND) >> 16)
        p32 += (e * k32 + _RND) >> 16

        self._roll32 = r32
        self._pitch32 = p32
        roll = self.roll = (r32 + _RND) >> 16
        pitch = self.pitch = (p32 + _RND) >> 16
        self.tilt = _sincos(roll) + _sincos(pitch)
        return roll, pitch


# -- heading ----------------------------------------------------------------------------------


class HeadingFilter:
    """Yaw: the gyro's ψ̇ integrated, corrected towards the tilt-compensated magnetometer heading.

    ψ_k = wrap(ψ_{k−1} + ψ̇·dt) at every update; when a magnetometer sample comes,
    ψ_k += (1 − α_h)·wrap(ψ_mag − ψ_k) (α_h = ``est.heading_alpha``, per sample), so the
    correction always takes the short way round ±π. The first sample sets ψ directly.
    ``est.mag_declination`` turns the magnetic heading into a true one. Output ``yaw`` is Q16
    rad in [−π, π]; the state is Q32.
    """

    __slots__ = ("_decl", "_dt32", "_k32", "_yaw32", "initialised", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        self._dt32 = _dt32(dt_us)
        self._k32 = _coef32(1.0 - params["est.heading_alpha"])
        self._decl = fx.from_float(params["est.mag_declination"])
        self.reset()

    def reset(self, yaw: int | None = None) -> None:
        """Restart at ``yaw`` (Q16), or wait for the first magnetometer sample (None)."""
        self.initialised = yaw is not None
        self.yaw = 0 if yaw is None else yaw
        self._yaw32 = self.yaw << 16

    def update(
        self,
        yaw_rate: int,
        roll: int = 0,
        pitch: int = 0,
        mag: tuple[int, int, int] | None = None,
        tilt: tuple[int, int, int, int] | None = None,
    ) -> int:
        """One step with ψ̇ (Q16 rad/s) and, when a new sample came, the body field ``mag``
        (tilt-compensated by roll and pitch, or by their ``tilt`` trigonometry if given)."""
        y = self._yaw32 + ((yaw_rate * self._dt32 + _RND) >> 16)
        while y > _PI32:
            y -= _TWO_PI32
        while y < -_PI32:
            y += _TWO_PI32
        if mag is not None:
            if tilt is None:
                tilt = _sincos(roll) + _sincos(pitch)
            h = mag_heading_tilt(mag[0], mag[1], mag[2], tilt, self._decl)
            if self.initialised:
                e = h - ((y + _RND) >> 16)
                if e > _PI:
                    e -= _TWO_PI
                elif e < -_PI:
                    e += _TWO_PI
                y += (e * self._k32 + _RND) >> 16
                if y > _PI32:
                    y -= _TWO_PI32
                elif y < -_PI32:
                    y += _TWO_PI32
            else:
                y = h << 16
                self.initialised = True
        self._yaw32 = y
        yaw = self.yaw = (y + _RND) >> 16
        return yaw


# -- altitude and horizontal position ---------------------------------------------------------


class AltitudeFilter:
    """Second-order complementary filter: barometric altitude fused with vertical acceleration.

    States z (NED, down, m) and v_z (m/s). Every update predicts with the kinematic vertical
    acceleration a_D (:func:`accel_ned`: specific force rotated to NED, plus gravity):
    v ← v + a·dt, z ← z + (v_old + v_new)/2·dt. When a barometer sample comes (``z_baro``,
    NED: minus the barometric altitude), the continuous-time corrections ż += k_pos·e,
    v̇ += k_vel·e (e = z_baro − z; ``est.alt_k_pos`` 1/s, ``est.alt_k_vel`` 1/s²) are applied
    over the time since the previous sample, Δt = n·dt: z += k_pos·Δt·e, v += k_vel·Δt·e,
    with Δt at most :data:`MAX_CORRECTION_GAP_US` and each gain at most 1. The first sample
    sets z (v = 0). Outputs ``z`` and ``vz`` are Q16; the state is Q32.
    """

    __slots__ = (
        "_boost32",
        "_dt32",
        "_kp32",
        "_kv32",
        "_max_steps",
        "_steps",
        "_v32",
        "_z32",
        "initialised",
        "vz",
        "z",
    )

    def __init__(self, params: Params, dt_us: int) -> None:
        self._dt32 = _dt32(dt_us)
        dt = dt_us * 1e-6
        self._kp32 = _coef32(min(1.0, params["est.alt_k_pos"] * dt))
        self._kv32 = _coef32(min(1.0, params["est.alt_k_vel"] * dt))
        # the gains while re-converging after an impact (firmware_ref.impact): the error
        # dynamics s² + k_pos·s + k_vel sped up est.impact_boost times at the same damping
        # (k_pos × b, k_vel × b²; raising both by b would leave a slow, overdamped mode)
        b = params["est.impact_boost"]
        self._boost32 = (
            _coef32(min(1.0, params["est.alt_k_pos"] * b * dt)),
            _coef32(min(1.0, params["est.alt_k_vel"] * b * b * dt)),
        )
        self._max_steps = max(1, MAX_CORRECTION_GAP_US // dt_us)
        self.reset()

    def reset(self) -> None:
        """Forget the state; the next barometer sample sets z."""
        self._z32 = 0
        self._v32 = 0
        self._steps = 0
        self.z = 0
        self.vz = 0
        self.initialised = False

    def stop(self) -> None:
        """Zero the vertical velocity (an impact stopped the vehicle, as far as the filter
        can know; firmware_ref.impact)."""
        self._v32 = 0
        self.vz = 0

    def update(
        self, acc_down: int, z_baro: int | None = None, boost: bool = False
    ) -> tuple[int, int]:
        """One step with a_D (Q16 m/s²) and, when a new sample came, z_baro (Q16 m); → (z, v_z).
        ``boost``: the barometer's correction ``est.impact_boost`` times faster (k_pos × b,
        k_vel × b², the same damping), while re-converging after an impact."""
        dt32 = self._dt32
        v = self._v32
        v_new = v + ((acc_down * dt32 + _RND) >> 16)
        z = self._z32 + ((((v + v_new + (1 << 16)) >> 17) * dt32 + _RND) >> 16)
        n = self._steps
        if n < self._max_steps:
            n += 1
        if z_baro is not None:
            if self.initialised:
                e = _sat((((z_baro << 16) - z) + _RND) >> 16)
                kp, kv = self._boost32 if boost else (self._kp32, self._kv32)
                gp = kp * n
                gv = kv * n
                z += (e * (gp if gp < _COEF_MAX else _COEF_MAX) + _RND) >> 16
                v_new += (e * (gv if gv < _COEF_MAX else _COEF_MAX) + _RND) >> 16
            else:
                z = z_baro << 16
                v_new = 0
                self.initialised = True
            n = 0
        if z > _STATE_MAX:
            z = _STATE_MAX
        elif z < _STATE_MIN:
            z = _STATE_MIN
        if v_new > _STATE_MAX:
            v_new = _STATE_MAX
        elif v_new < _STATE_MIN:
            v_new = _STATE_MIN
        self._steps = n
        self._z32 = z
        self._v32 = v_new
        # saturated: a state at _STATE_MAX would round up to 2^31, beyond int32
        zq = self.z = _sat((z + _RND) >> 16)
        vq = self.vz = _sat((v_new + _RND) >> 16)
        return zq, vq


_REBASE_LIMIT = 1 << 40  # 256 m in Q32: fold the accumulated corrections into the history


class PositionAxis:
    """One horizontal axis (N or E): GNSS position, delayed, fused with acceleration.

    Prediction as :class:`AltitudeFilter`. A fix arriving now describes the vehicle
    ``est.gnss_delay_ms`` ago, so the filter keeps the predicted states of the last
    D = delay/dt updates in a ring buffer and compares the fix with the state of that time;
    the correction (``est.pos_k_pos``, ``est.pos_k_vel`` times the time since the previous
    fix) is applied to the current state. Every correction also shifts the stored history
    (kept as an offset added on lookup, O(1)), so a later fix is compared with the history as
    corrected since. An optional GNSS velocity (same delay) corrects v with
    ``est.pos_k_gnss_vel``. The first fix sets the state. Q16 in and out, Q32 state.
    """

    __slots__ = (
        "_delay",
        "_dt32",
        "_hist_p",
        "_hist_v",
        "_idx",
        "_kp32",
        "_kv32",
        "_kvv32",
        "_max_steps",
        "_off_p",
        "_off_v",
        "_p32",
        "_steps",
        "_v32",
        "initialised",
        "pos",
        "vel",
    )

    def __init__(self, params: Params, dt_us: int, delay_us: int | None = None) -> None:
        self._dt32 = _dt32(dt_us)
        dt = dt_us * 1e-6
        self._kp32 = _coef32(min(1.0, params["est.pos_k_pos"] * dt))
        self._kv32 = _coef32(min(1.0, params["est.pos_k_vel"] * dt))
        self._kvv32 = _coef32(min(1.0, params["est.pos_k_gnss_vel"] * dt))
        self._max_steps = max(1, MAX_CORRECTION_GAP_US // dt_us)
        if delay_us is None:
            delay_us = params["est.gnss_delay_ms"] * 1000
        self._delay = (delay_us + dt_us // 2) // dt_us
        self._hist_p = [0] * (self._delay + 1)
        self._hist_v = [0] * (self._delay + 1)
        self.reset()

    @property
    def delay_steps(self) -> int:
        """The GNSS delay in updates (the history holds this many past states, plus now)."""
        return self._delay

    def reset(self) -> None:
        """Forget the state; the next fix sets it."""
        self._p32 = 0
        self._v32 = 0
        self._off_p = 0
        self._off_v = 0
        self._idx = 0
        self._steps = 0
        for i in range(self._delay + 1):
            self._hist_p[i] = 0
            self._hist_v[i] = 0
        self.pos = 0
        self.vel = 0
        self.initialised = False

    def _rebase(self) -> None:
        op = self._off_p
        ov = self._off_v
        hp = self._hist_p
        hv = self._hist_v
        for i in range(self._delay + 1):
            hp[i] += op
            hv[i] += ov
        self._off_p = 0
        self._off_v = 0

    def update(
        self, acc: int, pos: int | None = None, vel: int | None = None, reset_vel: bool = False
    ) -> tuple[int, int]:
        """One step with the axis acceleration (Q16 m/s²) and, when a fix came, its position
        (Q16 m) and optionally velocity (Q16 m/s), both as of the delay ago; → (pos, vel).
        ``reset_vel``: correct the velocity by the whole of the GNSS velocity's innovation
        (the state the delay ago becomes the fix's velocity, and now shifts with it), as
        after a contact whose impulse the acceleration could not carry."""
        dt32 = self._dt32
        v = self._v32
        v_new = v + ((acc * dt32 + _RND) >> 16)
        p = self._p32 + ((((v + v_new + (1 << 16)) >> 17) * dt32 + _RND) >> 16)
        n = self._steps
        if n < self._max_steps:
            n += 1
        i = self._idx
        hp = self._hist_p
        hv = self._hist_v
        hp[i] = p - self._off_p
        hv[i] = v_new - self._off_v
        if pos is not None:
            if self.initialised:
                j = i - self._delay
                if j < 0:
                    j += self._delay + 1
                e = _sat(((pos << 16) - (hp[j] + self._off_p) + _RND) >> 16)
                g = self._kp32 * n
                dp = (e * (g if g < _COEF_MAX else _COEF_MAX) + _RND) >> 16
                g = self._kv32 * n
                dv = (e * (g if g < _COEF_MAX else _COEF_MAX) + _RND) >> 16
                if vel is not None:
                    ev = _sat(((vel << 16) - (hv[j] + self._off_v) + _RND) >> 16)
                    if reset_vel:
                        dv = ev << 16
                    else:
                        g = self._kvv32 * n
                        dv += (ev * (g if g < _COEF_MAX else _COEF_MAX) + _RND) >> 16
                p += dp
                v_new += dv
                self._off_p += dp
                self._off_v += dv
                if not (-_REBASE_LIMIT < self._off_p < _REBASE_LIMIT) or not (
                    -_REBASE_LIMIT < self._off_v < _REBASE_LIMIT
                ):
                    self._rebase()
            else:
                p = pos << 16
                v_new = 0 if vel is None else vel << 16
                for k in range(self._delay + 1):
                    hp[k] = p
                    hv[k] = v_new
                self._off_p = 0
                self._off_v = 0
                self.initialised = True
            n = 0
        if p > _STATE_MAX:
            p = _STATE_MAX
        elif p < _STATE_MIN:
            p = _STATE_MIN
        if v_new > _STATE_MAX:
            v_new = _STATE_MAX
        elif v_new < _STATE_MIN:
            v_new = _STATE_MIN
        i += 1
        self._idx = 0 if i > self._delay else i
        self._steps = n
        self._p32 = p
        self._v32 = v_new
        pq = self.pos = _sat((p + _RND) >> 16)  # saturated: as AltitudeFilter's
        vq = self.vel = _sat((v_new + _RND) >> 16)
        return pq, vq


class HorizontalFilter:
    """North and east :class:`PositionAxis` filters driven together."""

    __slots__ = ("east", "north")

    def __init__(self, params: Params, dt_us: int, delay_us: int | None = None) -> None:
        self.north = PositionAxis(params, dt_us, delay_us)
        self.east = PositionAxis(params, dt_us, delay_us)

    def update(
        self,
        acc_n: int,
        acc_e: int,
        fix: tuple[int, int] | None = None,
        vel: tuple[int, int] | None = None,
        reset_vel: bool = False,
    ) -> tuple[int, int, int, int]:
        """One step with NED horizontal acceleration and, when a fix came, its (N, E) position
        and optionally velocity (Q16); → (pos_n, pos_e, vel_n, vel_e). ``reset_vel``: take the
        fix's velocity whole (:meth:`PositionAxis.update`)."""
        if fix is None:
            pn, vn = self.north.update(acc_n)
            pe, ve = self.east.update(acc_e)
        elif vel is None:
            pn, vn = self.north.update(acc_n, fix[0])
            pe, ve = self.east.update(acc_e, fix[1])
        else:
            pn, vn = self.north.update(acc_n, fix[0], vel[0], reset_vel)
            pe, ve = self.east.update(acc_e, fix[1], vel[1], reset_vel)
        return pn, pe, vn, ve


# -- low-pass -----------------------------------------------------------------------------------


def lowpass_coefficient(cutoff_hz: float, dt_s: float) -> float:
    """c = 1 − exp(−2π·f_c·dt) of the first-order low-pass y ← y + c·(x − y): the exact
    discretisation of 1/(τs + 1), τ = 1/(2π·f_c), for an input held over each dt."""
    if not cutoff_hz > 0.0:
        raise ValueError(f"low-pass cutoff {cutoff_hz!r} Hz must be positive")
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)


class LowPass:
    """First-order low-pass y ← y + c·(x − y), c = 1 − exp(−2π·f_c·dt) (computed once).

    The exact discretisation of 1/(τs + 1), τ = 1/(2π·f_c), for an input held over each dt:
    the step response reaches 1 − 1/e after τ. The first sample sets y. Q16 in and out.
    """

    __slots__ = ("_k32", "_y32", "initialised", "y")

    def __init__(self, cutoff_hz: float, dt_us: int) -> None:
        _dt32(dt_us)  # validates dt_us
        self._k32 = _coef32(lowpass_coefficient(cutoff_hz, dt_us * 1e-6))
        self.reset()

    @property
    def coefficient(self) -> int:
        """The blend coefficient c in Q32."""
        return self._k32

    def reset(self) -> None:
        """Forget the state; the next sample sets y."""
        self._y32 = 0
        self.y = 0
        self.initialised = False

    def update(self, x: int) -> int:
        """One sample (Q16) in, the filtered value (Q16) out."""
        if self.initialised:
            y = self._y32
            y += (_sat(((x << 16) - y + _RND) >> 16) * self._k32 + _RND) >> 16
        else:
            y = x << 16
            self.initialised = True
        self._y32 = y
        out = self.y = (y + _RND) >> 16
        return out


# -- Madgwick (appendix D.2), float32 ---------------------------------------------------------

_F = np.float32
_F0 = _F(0.0)
_F1 = _F(1.0)
_F2 = _F(2.0)
_F4 = _F(4.0)
_FHALF = _F(0.5)
_FPI = _F(math.pi)
_F2PI = _F(2.0 * math.pi)
_Q16_TO_F = _F(1.0 / 65536.0)
_F_PI_2 = _F(math.pi / 2)
_F_PI_4 = _F(math.pi / 4)
_F_TAN_PI_8 = _F(math.tan(math.pi / 8))
# atan z ≈ z + z³·P(z²) on |z| ≤ tan(π/8): P fitted here (weighted least squares to the
# minimax, rounded to float32); evaluated in float32 the error is below 2.3e-8 rad
_ATAN_C0 = _F(-0.3333275616168976)
_ATAN_C1 = _F(0.19971883296966553)
_ATAN_C2 = _F(-0.1382448524236679)
_ATAN_C3 = _F(0.07902669161558151)


def _atan2f(y: np.float32, x: np.float32) -> np.float32:
    """atan2 in float32 operations written out (error below 3e-7 rad; atan2(0, 0) = 0).

    Not numpy's ``arctan2``: its float32 loops are numpy's own (SIMD, by CPU and version),
    which no C library reproduces; these operations are the same bits in ``c/madgwick.c``
    and on any IEEE-754 single-precision unit.
    """
    ax = abs(x)
    ay = abs(y)
    if ax >= ay:
        if ax == _F0:
            return _F0
        z = ay / ax
    else:
        z = ax / ay
    if z > _F_TAN_PI_8:  # atan z = π/4 + atan((z − 1)/(z + 1))
        a = _F_PI_4
        z = (z - _F1) / (z + _F1)
    else:
        a = _F0
    z2 = z * z
    r = a + (z + z * z2 * (((_ATAN_C3 * z2 + _ATAN_C2) * z2 + _ATAN_C1) * z2 + _ATAN_C0))
    if ax < ay:
        r = _F_PI_2 - r
    if x < _F0:
        r = _FPI - r
    return -r if y < _F0 else r


def _asinf(s: np.float32) -> np.float32:
    """asin of s in [−1, 1], float32: atan2(s, √((1 − s)(1 + s)))."""
    return _atan2f(s, np.sqrt((_F1 - s) * (_F1 + s)))


class Madgwick:
    """Madgwick's gradient-descent orientation filter, IMU and MARG forms, in float32.

    Every operation is on ``numpy.float32`` scalars, in the order written, as the ESP32's
    single-precision FPU would evaluate it (a C port must be built with
    ``-ffp-contract=off`` so the compiler does not fuse a·b + c into ``madd.s``; sqrt and the
    divisions are IEEE correctly rounded, no fast inverse square root).

    Source of the equations: S. O. H. Madgwick, "An efficient orientation filter for
    inertial and inertial/magnetic sensor arrays", report, x-io Technologies / University of
    Bristol, 2010 (thesis ref. [53]); equation numbers of that report:

    - q̇_ω = ½ q ⊗ (0, ω) — orientation from angular rate (§3.1, eq. 11–12);
    - gravity: f_g = q* ⊗ d ⊗ q − s with d = (0, 0, 1) and its Jacobian J_g (eq. 25–26);
    - Earth field: f_b with b = (b_x, 0, b_z), Jacobian J_b (eq. 29–30), stacked with the
      gravity terms for MARG (eq. 31–32);
    - ∇f = Jᵀ f (eq. 34), q̇ = q̇_ω − β·∇f/‖∇f‖ and q ← q + q̇·Δt, normalised (eq. 42–43);
    - magnetic distortion compensation: h = q ⊗ m ⊗ q*, b = (√(h_x² + h_y²), 0, h_z)
      (eq. 45–46);
    - β = √(3/4)·ω̃_β for a gyro error ω̃_β (eq. 50): the thesis's 40 °/s gives 0.6046 rad/s.

    The quaternion q = (w, x, y, z) rotates body vectors into NED (v_n = q ⊗ v_b ⊗ q*), so
    R(q) = Z(ψ)Y(θ)X(φ). With NED's d = (0, 0, 1) pointing down, the measured direction s is
    the gravity direction −f/‖f‖ (the accelerometer input is specific force). The report's
    gyro-bias compensation (eq. 47–49) is not used. The filter starts at q = (1, 0, 0, 0), as
    the thesis says (zero initial guess, convergence in about 2 s with its β).

    Eq. 42 evaluates the gradient at q_{t−1} against the measurement of time t, so under a
    sustained rotation the estimate settles about one sample ahead (ω·Δt: 0.035 rad at
    2000 °/s and 1 kHz); at the normal rates of flight this is negligible.
    """

    __slots__ = ("beta", "dt", "q0", "q1", "q2", "q3")

    def __init__(self, beta: float, dt_us: int) -> None:
        _dt32(dt_us)
        self.beta = _F(beta)
        self.dt = _F(dt_us * 1e-6)
        self.reset()

    def reset(self) -> None:
        """Back to the identity quaternion."""
        self.q0 = _F1
        self.q1 = _F0
        self.q2 = _F0
        self.q3 = _F0

    def update_imu(
        self,
        gx: np.float32,
        gy: np.float32,
        gz: np.float32,
        ax: np.float32,
        ay: np.float32,
        az: np.float32,
    ) -> None:
        """One step with body rates (rad/s) and specific force (any unit), all float32."""
        self._step(gx, gy, gz, ax, ay, az, None)

    def update_marg(
        self,
        gx: np.float32,
        gy: np.float32,
        gz: np.float32,
        ax: np.float32,
        ay: np.float32,
        az: np.float32,
        mx: np.float32,
        my: np.float32,
        mz: np.float32,
    ) -> None:
        """One step with body rates, specific force and body-frame magnetic field (float32)."""
        self._step(gx, gy, gz, ax, ay, az, (mx, my, mz))

    def _step(self, gx, gy, gz, ax, ay, az, mag) -> None:
        w = self.q0
        x = self.q1
        y = self.q2
        z = self.q3
        # eq. 11: the quaternion rate from the gyro
        dw = _FHALF * (-x * gx - y * gy - z * gz)
        dx = _FHALF * (w * gx + y * gz - z * gy)
        dy = _FHALF * (w * gy - x * gz + z * gx)
        dz = _FHALF * (w * gz + x * gy - y * gx)

        n2 = ax * ax + ay * ay + az * az
        if n2 > _F0:
            inv = -_F1 / np.sqrt(n2)  # gravity direction = −(specific force)
            sx = ax * inv
            sy = ay * inv
            sz = az * inv
            # eq. 25: f_g, and eq. 26/34: J_gᵀ f_g
            f1 = _F2 * (x * z - w * y) - sx
            f2 = _F2 * (w * x + y * z) - sy
            f3 = _F1 - _F2 * (x * x + y * y) - sz
            g0 = -_F2 * y * f1 + _F2 * x * f2
            g1 = _F2 * z * f1 + _F2 * w * f2 - _F4 * x * f3
            g2 = -_F2 * w * f1 + _F2 * z * f2 - _F4 * y * f3
            g3 = _F2 * x * f1 + _F2 * y * f2
            if mag is not None:
                mx, my, mz = mag
                m2 = mx * mx + my * my + mz * mz
                if m2 > _F0:
                    inv = _F1 / np.sqrt(m2)
                    mx = mx * inv
                    my = my * inv
                    mz = mz * inv
                    # eq. 45–46: the field in NED, folded onto the N–D plane
                    hx = (
                        mx * (_F1 - _F2 * (y * y + z * z))
                        + _F2 * my * (x * y - w * z)
                        + _F2 * mz * (x * z + w * y)
                    )
                    hy = (
                        _F2 * mx * (x * y + w * z)
                        + my * (_F1 - _F2 * (x * x + z * z))
                        + _F2 * mz * (y * z - w * x)
                    )
                    hz = (
                        _F2 * mx * (x * z - w * y)
                        + _F2 * my * (y * z + w * x)
                        + mz * (_F1 - _F2 * (x * x + y * y))
                    )
                    bx = np.sqrt(hx * hx + hy * hy)
                    bz = hz
                    # eq. 29: f_b, and eq. 30/34: J_bᵀ f_b added to the gradient
                    f4 = _F2 * bx * (_FHALF - y * y - z * z) + _F2 * bz * (x * z - w * y) - mx
                    f5 = _F2 * bx * (x * y - w * z) + _F2 * bz * (w * x + y * z) - my
                    f6 = _F2 * bx * (w * y + x * z) + _F2 * bz * (_FHALF - x * x - y * y) - mz
                    bx2 = _F2 * bx
                    bz2 = _F2 * bz
                    g0 = g0 + (-bz2 * y * f4 + (-bx2 * z + bz2 * x) * f5 + bx2 * y * f6)
                    g1 = g1 + (
                        bz2 * z * f4 + (bx2 * y + bz2 * w) * f5 + (bx2 * z - _F2 * bz2 * x) * f6
                    )
                    g2 = g2 + (
                        (-_F2 * bx2 * y - bz2 * w) * f4
                        + (bx2 * x + bz2 * z) * f5
                        + (bx2 * w - _F2 * bz2 * y) * f6
                    )
                    g3 = g3 + (
                        (-_F2 * bx2 * z + bz2 * x) * f4 + (-bx2 * w + bz2 * y) * f5 + bx2 * x * f6
                    )
            gn2 = g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3
            if gn2 > _F0:
                # eq. 42: remove β along the normalised gradient
                k = self.beta / np.sqrt(gn2)
                dw = dw - k * g0
                dx = dx - k * g1
                dy = dy - k * g2
                dz = dz - k * g3
        # eq. 43: integrate, then normalise
        dt = self.dt
        w = w + dw * dt
        x = x + dx * dt
        y = y + dy * dt
        z = z + dz * dt
        inv = _F1 / np.sqrt(w * w + x * x + y * y + z * z)
        self.q0 = w * inv
        self.q1 = x * inv
        self.q2 = y * inv
        self.q3 = z * inv

    def euler(self) -> tuple[np.float32, np.float32, np.float32]:
        """ZYX Euler angles (roll, pitch, yaw) of q, float32 rad; yaw from magnetic north.

        The arctangents are float32 operations written out (``_atan2f``), so a C port
        computes the same bits."""
        w = self.q0
        x = self.q1
        y = self.q2
        z = self.q3
        roll = _atan2f(_F2 * (w * x + y * z), _F1 - _F2 * (x * x + y * y))
        s = _F2 * (w * y - x * z)
        if s > _F1:
            s = _F1
        elif s < -_F1:
            s = -_F1
        pitch = _asinf(s)
        yaw = _atan2f(_F2 * (w * z + x * y), _F1 - _F2 * (y * y + z * z))
        return roll, pitch, yaw


# -- one interface for either attitude estimator ------------------------------------------------


class AttitudeEstimator(Protocol):
    """What the rest of the firmware needs from an attitude estimator (Q16 in and out)."""

    roll: int
    pitch: int
    yaw: int

    @property
    def tilt(self) -> tuple[int, int, int, int]: ...

    def update(
        self,
        p: int,
        q: int,
        r: int,
        ax: int,
        ay: int,
        az: int,
        mag: tuple[int, int, int] | None = None,
    ) -> tuple[int, int, int]: ...


class ComplementaryAHRS:
    """:class:`ComplementaryAttitude` for roll/pitch and :class:`HeadingFilter` for yaw."""

    __slots__ = ("attitude", "heading", "pitch", "roll", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        self.attitude = ComplementaryAttitude(params, dt_us)
        self.heading = HeadingFilter(params, dt_us)
        self.roll = 0
        self.pitch = 0
        self.yaw = 0

    def update(
        self,
        p: int,
        q: int,
        r: int,
        ax: int,
        ay: int,
        az: int,
        mag: tuple[int, int, int] | None = None,
    ) -> tuple[int, int, int]:
        """One step: body rates, specific force, and the body field when a new one came."""
        att = self.attitude
        roll, pitch = att.update(p, q, r, ax, ay, az)
        yaw = self.yaw = self.heading.update(att.yaw_rate, roll, pitch, mag, att.tilt)
        self.roll = roll
        self.pitch = pitch
        return roll, pitch, yaw

    @property
    def tilt(self) -> tuple[int, int, int, int]:
        """(sin φ, cos φ, sin θ, cos θ) of the current estimate, Q16."""
        return self.attitude.tilt


class MadgwickAHRS:
    """:class:`Madgwick` behind the Q16 interface.

    IMU updates until the first field sample, MARG afterwards with the latest sample: the
    gradient step is a rate (β), so a field used only on the updates it arrives on would slow
    the heading correction by the ratio of the rates. Q16 inputs become float32 as
    ``(float)x * 2^-16``; the Euler angles come back through ``fixed.from_float``, with
    ``est.mag_declination`` added to the yaw.
    """

    __slots__ = ("_decl", "_mag", "filter", "pitch", "roll", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        self.filter = Madgwick(params["est.madgwick_beta"], dt_us)
        self._decl = _F(params["est.mag_declination"])
        self._mag: tuple[np.float32, np.float32, np.float32] | None = None
        self.roll = 0
        self.pitch = 0
        self.yaw = 0

    def update(
        self,
        p: int,
        q: int,
        r: int,
        ax: int,
        ay: int,
        az: int,
        mag: tuple[int, int, int] | None = None,
    ) -> tuple[int, int, int]:
        """One step: body rates, specific force, and the body field when a new one came."""
        s = _Q16_TO_F
        g = (_F(p) * s, _F(q) * s, _F(r) * s)
        a = (_F(ax) * s, _F(ay) * s, _F(az) * s)
        if mag is not None:
            self._mag = (_F(mag[0]) * s, _F(mag[1]) * s, _F(mag[2]) * s)
        f = self.filter
        f._step(*g, *a, self._mag)
        roll, pitch, yaw = f.euler()
        yaw = yaw + self._decl
        if yaw > _FPI:
            yaw = yaw - _F2PI
        elif yaw < -_FPI:
            yaw = yaw + _F2PI
        self.roll = fx.from_float(float(roll))
        self.pitch = fx.from_float(float(pitch))
        self.yaw = fx.from_float(float(yaw))
        return self.roll, self.pitch, self.yaw

    @property
    def tilt(self) -> tuple[int, int, int, int]:
        """(sin φ, cos φ, sin θ, cos θ) of the current estimate, Q16."""
        return _sincos(self.roll) + _sincos(self.pitch)


def make_attitude_estimator(params: Params, dt_us: int) -> ComplementaryAHRS | MadgwickAHRS:
    """The attitude estimator ``est.attitude_filter`` selects: 0 complementary, 1 Madgwick."""
    kind = params["est.attitude_filter"]
    if kind == 0:
        return ComplementaryAHRS(params, dt_us)
    if kind == 1:
        return MadgwickAHRS(params, dt_us)
    raise ValueError(f"parameter est.attitude_filter: unknown estimator {kind!r}")
