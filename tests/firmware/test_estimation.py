"""firmware_ref.estimation against float64 twins written here, and against the truth.

Every fixed-point filter is run side by side with a float64 version of the same algorithm
(the twins below) on the same Q16 inputs, converted exactly to float; the differences are
held to the bounds stated at each test, derived from the Q16 trigonometry errors of
``fixed.py`` (sin/cos 1.2e-5, atan2 2.5e-5 rad) and the Q16 output rounding. Scenario tests
compare with a truth trajectory instead (NED, FRD, ZYX; the accelerometer reads specific
force). ``python tests/firmware/test_estimation.py`` prints the cost of each update.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from firmware_ref import estimation as est
from firmware_ref import fixed as fx
from firmware_ref.params import Params

G = 9.81
DT_US = 1000  # the 1 kHz tick
DT = DT_US * 1e-6
LSB = 1.0 / 65536
INT32 = (-(1 << 31), (1 << 31) - 1)
INT64 = (-(1 << 63), (1 << 63) - 1)
# Kinematic filters vs twin: the Q16 output rounding (½ LSB) and the Q16 rounding of each
# innovation (½ LSB times a gain ≤ 1) leave 3 LSB.
TWIN_KIN = 3 * LSB
# Table 4.1 noise amplitudes, used as standard deviations.
ACC_NOISE = 5e-2
GYRO_NOISE = 2.5e-3
BARO_NOISE = 0.15
GPS_NOISE = 0.15


# eq. 4.3 as the thesis gives it (the firmware default is slower, see params.py)
THESIS = Params({"est.comp_alpha": 0.98})


def q16(x: float) -> int:
    return fx.from_float(x)


def fl(a: int) -> float:
    return a / 65536.0


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def ang_err(a: float, b: float) -> float:
    return abs(wrap(a - b))


def check_ranges(obj) -> None:
    """Every int in the record fits int64, and every public int output fits int32."""
    for name in obj.__slots__:
        value = getattr(obj, name)
        if isinstance(value, bool):
            continue
        if isinstance(value, int):
            lo, hi = INT64 if name.startswith("_") else INT32
            assert lo <= value <= hi, (type(obj).__name__, name, value)
        elif isinstance(value, list):
            assert all(INT64[0] <= v <= INT64[1] for v in value), (name,)


# -- truth kinematics (float64) ---------------------------------------------------------------


def rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Z(ψ)·Y(θ)·X(φ): body → NED."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def specific_force(roll, pitch, yaw=0.0, acc_ned=(0.0, 0.0, 0.0)) -> np.ndarray:
    """What an ideal accelerometer reads: Rᵀ·(a − g), g = (0, 0, 9.81) in NED."""
    a = np.asarray(acc_ned, dtype=float) - np.array([0.0, 0.0, G])
    return rot(roll, pitch, yaw).T @ a


def body_rates(roll, pitch, droll, dpitch, dyaw) -> tuple[float, float, float]:
    """Body rates (p, q, r) that produce the given ZYX Euler rates."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (
        droll - dyaw * sp,
        dpitch * cr + dyaw * sr * cp,
        -dpitch * sr + dyaw * cr * cp,
    )


def earth_field(declination=0.0, horizontal=20.0, down=45.0) -> np.ndarray:
    """A magnetic field in NED (µT), its horizontal part pointing ``declination`` east of N."""
    return np.array([horizontal * math.cos(declination), horizontal * math.sin(declination), down])


def body_field(roll, pitch, yaw, field) -> np.ndarray:
    return rot(roll, pitch, yaw).T @ field


# -- float64 twins ----------------------------------------------------------------------------


class CompTwin:
    def __init__(self, alpha: float, dt: float, small: bool = False) -> None:
        self.k = 1.0 - alpha
        self.dt = dt
        self.small = small
        self.roll = 0.0
        self.pitch = 0.0
        self.yaw_rate = 0.0

    def update(self, p, q, r, ax, ay, az):
        if self.small:
            droll, dpitch, self.yaw_rate = p, q, r
        else:
            sr, cr = math.sin(self.roll), math.cos(self.roll)
            sp, cp = math.sin(self.pitch), max(math.cos(self.pitch), 1 / 16)
            t = q * sr + r * cr
            droll = p + t * sp / cp
            dpitch = q * cr - r * sr
            self.yaw_rate = t / cp
        roll = wrap(self.roll + droll * self.dt)
        pitch = min(max(self.pitch + dpitch * self.dt, -math.pi / 2), math.pi / 2)
        roll = wrap(roll + self.k * wrap(math.atan2(-ay, -az) - roll))
        pitch += self.k * (math.atan2(ax, math.hypot(ay, az)) - pitch)
        self.roll, self.pitch = roll, pitch
        return roll, pitch


def heading_twin(mx, my, mz, roll, pitch, declination=0.0) -> float:
    xh = mx * math.cos(pitch) + (my * math.sin(roll) + mz * math.cos(roll)) * math.sin(pitch)
    yh = my * math.cos(roll) - mz * math.sin(roll)
    return wrap(math.atan2(-yh, xh) + declination)


class HeadingTwin:
    def __init__(self, alpha: float, dt: float, declination: float = 0.0) -> None:
        self.k = 1.0 - alpha
        self.dt = dt
        self.decl = declination
        self.yaw = 0.0
        self.initialised = False

    def update(self, yaw_rate, roll=0.0, pitch=0.0, mag=None):
        y = wrap(self.yaw + yaw_rate * self.dt)
        if mag is not None:
            h = heading_twin(*mag, roll, pitch, self.decl)
            if self.initialised:
                y = wrap(y + self.k * wrap(h - y))
            else:
                y, self.initialised = h, True
        self.yaw = y
        return y


class KinematicTwin:
    """The altitude / one-axis position filter in float64, with an explicit history shift."""

    def __init__(self, k_pos, k_vel, k_vel_meas, dt, delay_steps=0, max_gap=0.5) -> None:
        self.k_pos, self.k_vel, self.k_vm = k_pos, k_vel, k_vel_meas
        self.dt = dt
        self.d = delay_steps
        self.max_steps = max(1, round(max_gap / dt))
        self.p = self.v = 0.0
        self.steps = 0
        self.hist: list[tuple[float, float]] = []
        self.initialised = False

    def update(self, acc, pos=None, vel=None):
        v_new = self.v + acc * self.dt
        p = self.p + 0.5 * (self.v + v_new) * self.dt
        self.steps = min(self.steps + 1, self.max_steps)
        self.hist.append((p, v_new))
        del self.hist[: -(self.d + 1)]
        if pos is not None:
            if self.initialised:
                hp, hv = self.hist[0]  # the state of ``delay`` updates ago
                elapsed = self.steps * self.dt
                e = pos - hp
                dp = min(1.0, self.k_pos * elapsed) * e
                dv = min(1.0, self.k_vel * elapsed) * e
                if vel is not None:
                    dv += min(1.0, self.k_vm * elapsed) * (vel - hv)
                p += dp
                v_new += dv
                self.hist = [(a + dp, b + dv) for a, b in self.hist]
            else:
                p = pos
                v_new = 0.0 if vel is None else vel
                self.hist = [(p, v_new)] * (self.d + 1)
                self.initialised = True
            self.steps = 0
        self.p, self.v = p, v_new
        return p, v_new


class LowPassTwin:
    def __init__(self, cutoff_hz, dt) -> None:
        self.c = 1.0 - math.exp(-2 * math.pi * cutoff_hz * dt)
        self.y = None

    def update(self, x):
        self.y = x if self.y is None else self.y + self.c * (x - self.y)
        return self.y


def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def madgwick_f_j(q, s, m=None, b=None):
    """Objective f and Jacobian J (rows), report eq. 25–26 (gravity) and 29–30 (field)."""
    w, x, y, z = q
    f = [
        2 * (x * z - w * y) - s[0],
        2 * (w * x + y * z) - s[1],
        2 * (0.5 - x * x - y * y) - s[2],
    ]
    j = [
        [-2 * y, 2 * z, -2 * w, 2 * x],
        [2 * x, 2 * w, 2 * z, 2 * y],
        [0.0, -4 * x, -4 * y, 0.0],
    ]
    if m is not None:
        bx, bz = b
        f += [
            2 * bx * (0.5 - y * y - z * z) + 2 * bz * (x * z - w * y) - m[0],
            2 * bx * (x * y - w * z) + 2 * bz * (w * x + y * z) - m[1],
            2 * bx * (w * y + x * z) + 2 * bz * (0.5 - x * x - y * y) - m[2],
        ]
        j += [
            [-2 * bz * y, 2 * bz * z, -4 * bx * y - 2 * bz * w, -4 * bx * z + 2 * bz * x],
            [
                -2 * bx * z + 2 * bz * x,
                2 * bx * y + 2 * bz * w,
                2 * bx * x + 2 * bz * z,
                -2 * bx * w + 2 * bz * y,
            ],
            [2 * bx * y, 2 * bx * z - 4 * bz * x, 2 * bx * w - 4 * bz * y, 2 * bx * x],
        ]
    return f, j


class MadgwickTwin:
    def __init__(self, beta: float, dt: float) -> None:
        self.beta, self.dt = beta, dt
        self.q = (1.0, 0.0, 0.0, 0.0)

    def update(self, gyro, acc, mag=None):
        q = self.q
        qdot = [0.5 * c for c in qmul(q, (0.0, *gyro))]
        n = math.sqrt(sum(a * a for a in acc))
        if n > 0:
            s = [-a / n for a in acc]
            m = b = None
            if mag is not None:
                mn = math.sqrt(sum(c * c for c in mag))
                m = [c / mn for c in mag]
                qc = (q[0], -q[1], -q[2], -q[3])
                h = qmul(qmul(q, (0.0, *m)), qc)
                b = (math.hypot(h[1], h[2]), h[3])
            f, j = madgwick_f_j(q, s, m, b)
            grad = [sum(j[i][c] * f[i] for i in range(len(f))) for c in range(4)]
            gn = math.sqrt(sum(g * g for g in grad))
            if gn > 0:
                qdot = [d - self.beta * g / gn for d, g in zip(qdot, grad, strict=True)]
        q = [c + d * self.dt for c, d in zip(q, qdot, strict=True)]
        n = math.sqrt(sum(c * c for c in q))
        self.q = tuple(c / n for c in q)

    def euler(self):
        w, x, y, z = self.q
        return (
            math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - x * z)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
        )


# -- low-pass -----------------------------------------------------------------------------------


def test_lowpass_step_response_is_the_first_order_lag():
    """c = 1 − exp(−2π f dt): the step response is 1 − exp(−t/τ), τ = 1/(2π f), at every sample."""
    cutoff, dt_us = 2.0, 1000
    lp = est.LowPass(cutoff, dt_us)
    assert lp.update(0) == 0
    tau = 1 / (2 * math.pi * cutoff)
    worst = 0.0
    for n in range(1, 1001):
        y = fl(lp.update(q16(10.0)))
        worst = max(worst, abs(y - 10.0 * (1 - math.exp(-n * dt_us * 1e-6 / tau))))
    assert worst < 3 * LSB
    for _ in range(1000):
        lp.update(q16(10.0))
    assert abs(fl(lp.y) - 10.0) <= LSB  # 25 τ: settled to the innovation's rounding


def test_lowpass_first_sample_sets_output_and_cutoff_validated():
    lp = est.LowPass(5.0, 20_000)
    assert lp.update(q16(-30.0)) == q16(-30.0)
    with pytest.raises(ValueError):
        est.LowPass(0.0, 1000)
    with pytest.raises(ValueError):
        est.LowPass(5.0, 0)


@pytest.mark.parametrize(("cutoff", "dt_us"), [(5.0, 20_000), (2.0, 100_000), (0.5, 1000)])
def test_lowpass_matches_twin_on_random_input(cutoff, dt_us):
    rng = random.Random(1)
    lp, twin = est.LowPass(cutoff, dt_us), LowPassTwin(cutoff, dt_us * 1e-6)
    worst, level = 0.0, 0.0
    for _ in range(20_000):
        level += rng.gauss(0, 0.5)
        x = q16(level + rng.gauss(0, 3.0))
        worst = max(worst, abs(fl(lp.update(x)) - twin.update(fl(x))))
    check_ranges(lp)
    # Innovation rounding (≤ ½ LSB, times c) keeps the Q32 state within ~1 LSB of the twin.
    assert worst <= 1.5 * LSB


# -- complementary attitude ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("roll_deg", "pitch_deg"), [(0, 0), (5, -3), (30, -20), (-60, 45), (150, 10), (-179, 5)]
)
def test_complementary_converges_to_constant_attitude(roll_deg, pitch_deg):
    """Noise-free still vehicle, start at 0: the exact atan2 tilt makes the limit the truth
    (appendix C's roll formula would give asin(sin φ cos θ): 28.0° for 30°/−20°)."""
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    f = [q16(v) for v in specific_force(roll, pitch, 0.7)]
    att = est.ComplementaryAttitude(THESIS, DT_US)
    for _ in range(1000):  # 20 accelerometer time constants
        att.update(0, 0, 0, *f)
    # Limit: the Q16 atan2 of the Q16 force (2.5e-5 rad) plus the input quantisation.
    assert ang_err(fl(att.roll), roll) < 6e-5
    assert abs(fl(att.pitch) - pitch) < 6e-5


def _random_attitude_inputs(rng, n, rate_scale):
    """A random walk of the true attitude with noisy gyro and accelerometer readings."""
    roll = pitch = yaw = 0.0
    droll = dpitch = dyaw = 0.0
    out = []
    for _ in range(n):
        droll = 0.995 * droll + rng.gauss(0, rate_scale * 0.1)
        dpitch = 0.995 * dpitch + rng.gauss(0, rate_scale * 0.1)
        dyaw = 0.995 * dyaw + rng.gauss(0, rate_scale * 0.1)
        pitch = max(-1.2, min(1.2, pitch + dpitch * DT))
        roll, yaw = wrap(roll + droll * DT), wrap(yaw + dyaw * DT)
        p, q, r = body_rates(roll, pitch, droll, dpitch, dyaw)
        acc = (rng.gauss(0, 2), rng.gauss(0, 2), rng.gauss(0, 2))  # maneuvering: biased tilt
        f = specific_force(roll, pitch, yaw, acc)
        g = [q16(v + rng.gauss(0, GYRO_NOISE)) for v in (p, q, r)]
        a = [q16(v + rng.gauss(0, ACC_NOISE)) for v in f]
        out.append((g, a, (roll, pitch, yaw)))
    return out


@pytest.mark.parametrize("small", [False, True])
def test_complementary_matches_twin_on_long_random_sequence(small):
    rng = random.Random(7)
    params = Params({"est.comp_small_angle": small, "est.comp_alpha": 0.98})
    att = est.ComplementaryAttitude(params, DT_US)
    twin = CompTwin(0.98, DT, small)
    worst_r = worst_p = worst_yr = 0.0
    for g, a, _ in _random_attitude_inputs(rng, 60_000, 3.0):
        # ψ̇ from the filter's own previous angles (the twin's differ by up to 1e-4 rad, and
        # ∂ψ̇/∂θ reaches 20 rad/s per rad here, so compare the arithmetic, not the angles)
        r0, p0 = fl(att.roll), fl(att.pitch)
        roll, pitch = att.update(*g, *a)
        troll, tpitch = twin.update(*map(fl, g), *map(fl, a))
        worst_r = max(worst_r, ang_err(fl(roll), troll))
        worst_p = max(worst_p, abs(fl(pitch) - tpitch))
        if small:
            want, bound = fl(g[2]), LSB
        else:
            cp = max(math.cos(p0), 1 / 16)
            want = (fl(g[1]) * math.sin(r0) + fl(g[2]) * math.cos(r0)) / cp
            # sin/cos errors of 1.2e-5 weigh |q| + |r| in t and |ψ̇| in cos θ; Q16 roundings
            bound = (1.2e-5 * (abs(fl(g[1])) + abs(fl(g[2])) + abs(want)) + 3 * LSB) / cp
        worst_yr = max(worst_yr, abs(fl(att.yaw_rate) - want) / bound)
    check_ranges(att)
    # Steady state: the accelerometer term sets the angles; its Q16 atan2 error (2.5e-5) plus
    # the trig error of the kinematics times the time constant; 1e-4 rad = 0.006°.
    assert worst_r < 1e-4
    assert worst_p < 1e-4
    assert worst_yr <= 1.0


def test_complementary_tilted_hover_with_thesis_noise():
    """Hover at roll 5°, pitch −3°, yaw 30° with the table 4.1 noise: error ≪ 0.1°."""
    rng = random.Random(3)
    roll, pitch, yaw = math.radians(5), math.radians(-3), math.radians(30)
    f = specific_force(roll, pitch, yaw)
    att = est.ComplementaryAttitude(THESIS, DT_US)
    twin = CompTwin(0.98, DT)
    errs, diffs = [], []
    for k in range(5000):
        g = [q16(rng.gauss(0, GYRO_NOISE)) for _ in range(3)]
        a = [q16(v + rng.gauss(0, ACC_NOISE)) for v in f]
        r, p = att.update(*g, *a)
        tr, tp = twin.update(*map(fl, g), *map(fl, a))
        diffs.append(max(abs(fl(r) - tr), abs(fl(p) - tp)))
        if k >= 1000:
            errs.append(max(abs(fl(r) - roll), abs(fl(p) - pitch)))
    # accelerometer noise 0.05/9.81 rad per sample, averaged over ~50 samples: σ ≈ 5e-4 rad
    assert max(errs) < math.radians(0.15)
    assert sum(errs) / len(errs) < math.radians(0.05)
    assert max(diffs) < 1e-4


def test_euler_rate_kinematics_hold_attitude_in_a_coordinated_turn():
    """Gyro only (α = 1): constant roll 20°, pitch 10°, yaw rate 1 rad/s. The Euler-rate form
    keeps roll and pitch; integrating body rates directly (small-angle form) drifts away."""
    roll, pitch = math.radians(20), math.radians(10)
    p, q, r = body_rates(roll, pitch, 0.0, 0.0, 1.0)
    g = [q16(v) for v in (p, q, r)]
    a = [q16(v) for v in specific_force(roll, pitch)]
    worst = {}
    for small in (False, True):
        att = est.ComplementaryAttitude(
            Params({"est.comp_alpha": 1.0, "est.comp_small_angle": small}), DT_US
        )
        att.reset(q16(roll), q16(pitch))
        worst[small] = 0.0
        for _ in range(2000):
            att.update(*g, *a)
            worst[small] = max(worst[small], abs(fl(att.roll) - roll), abs(fl(att.pitch) - pitch))
        if not small:
            assert abs(fl(att.yaw_rate) - 1.0) < 1e-3
    assert worst[False] < 1e-3
    assert worst[True] > 0.1


def test_complementary_full_scale_gyro_spin():
    """±2000 °/s (±34.9 rad/s) roll spin at zero pitch for 2 s: the estimate follows the
    truth through 22 turns, wrapping at ±π, and stays in range."""
    rate = math.radians(2000)
    for sign in (1, -1):
        att = est.ComplementaryAttitude(THESIS, DT_US)
        twin = CompTwin(0.98, DT)
        g = [q16(sign * rate), 0, 0]
        worst = worst_twin = 0.0
        for k in range(1, 2001):
            truth = wrap(sign * rate * k * DT)
            a = [q16(v) for v in specific_force(truth, 0.0)]
            att.update(*g, *a)
            twin.update(*map(fl, g), *map(fl, a))
            assert -fx.PI <= att.roll <= fx.PI
            worst = max(worst, ang_err(fl(att.roll), truth))
            worst_twin = max(worst_twin, ang_err(fl(att.roll), twin.roll))
        check_ranges(att)
        assert worst < 2e-4
        assert worst_twin < 1e-4


def test_complementary_survives_random_full_scale_inputs():
    """Full-scale gyro and ±16 g accelerometer, uniformly random: no overflow, angles in range."""
    rng = random.Random(11)
    att = est.ComplementaryAttitude(THESIS, DT_US)
    full_g, full_a = q16(math.radians(2000)), q16(16 * G)
    for _ in range(20_000):
        g = [rng.randint(-full_g, full_g) for _ in range(3)]
        a = [rng.randint(-full_a, full_a) for _ in range(3)]
        roll, pitch = att.update(*g, *a)
        assert -fx.PI <= roll <= fx.PI
        assert -fx.PI // 2 - 1 <= pitch <= fx.PI // 2 + 1
        assert INT32[0] <= att.yaw_rate <= INT32[1]
    check_ranges(att)


def test_euler_rates_function_matches_float():
    rng = random.Random(5)
    for _ in range(2000):
        roll, pitch = rng.uniform(-3.1, 3.1), rng.uniform(-1.4, 1.4)
        rates = [rng.uniform(-35, 35) for _ in range(3)]
        got = est.euler_rates(q16(roll), q16(pitch), *map(q16, rates))
        twin = CompTwin(0.98, DT)
        twin.roll, twin.pitch = fl(q16(roll)), fl(q16(pitch))
        sr, cr = math.sin(twin.roll), math.cos(twin.roll)
        sp, cp = math.sin(twin.pitch), math.cos(twin.pitch)
        p, q, r = (fl(q16(v)) for v in rates)
        t = q * sr + r * cr
        want = (p + t * sp / cp, q * cr - r * sr, t / cp)
        # sin/cos errors of 1.2e-5 scaled by |rates| ≤ 35·√2 and 1/cos θ ≤ 5.9
        for gv, wv in zip(got, want, strict=True):
            assert abs(fl(gv) - wv) < 1e-2 + 1e-4 * abs(wv)


# -- heading ------------------------------------------------------------------------------------


def test_mag_heading_is_the_true_yaw_for_any_tilt():
    rng = random.Random(2)
    decl = 0.12
    field = earth_field(decl)
    for _ in range(3000):
        roll, pitch, yaw = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)
        m = [q16(v) for v in body_field(roll, pitch, yaw, field)]
        h = est.mag_heading(*m, q16(roll), q16(pitch), q16(decl))
        assert -fx.PI <= h <= fx.PI
        # atan2 2.5e-5 + sin/cos 1.2e-5 on the horizontal projection (|B_D/B_H| = 2.25)
        assert ang_err(fl(h), yaw) < 2e-4


def test_heading_matches_twin_on_long_random_sequence():
    rng = random.Random(4)
    params = Params({"est.mag_declination": -0.2})
    hf = est.HeadingFilter(params, DT_US)
    twin = HeadingTwin(0.98, DT, fl(q16(-0.2)))
    field = earth_field(-0.2)
    yaw, worst = 1.0, 0.0
    for k in range(60_000):
        rate = rng.uniform(-6, 6)
        yaw = wrap(yaw + rate * DT)
        roll, pitch = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)
        mag = None
        if k % 10 == 0:
            mag = tuple(q16(v + rng.gauss(0, 0.5)) for v in body_field(roll, pitch, yaw, field))
        r16, p16, y16 = q16(roll), q16(pitch), q16(rate + rng.gauss(0, 0.05))
        out = hf.update(y16, r16, p16, mag)
        tw = twin.update(fl(y16), fl(r16), fl(p16), None if mag is None else map(fl, mag))
        assert -fx.PI <= out <= fx.PI
        worst = max(worst, ang_err(fl(out), tw))
    check_ranges(hf)
    # the magnetic heading's Q16 error (≤ 2e-4 at these tilts) is what the filter averages
    assert worst < 2e-4


def test_heading_flies_through_plus_minus_pi():
    """Yawing at 3 rad/s for 12 s (five crossings of ±π) with a 0.02 rad/s gyro bias and a
    50 Hz magnetometer: the estimate follows the truth through every crossing, with no jump."""
    rng = random.Random(9)
    roll, pitch, rate, bias = math.radians(8), math.radians(-4), 3.0, 0.02
    field = earth_field()
    hf = est.HeadingFilter(Params(), DT_US)
    twin = HeadingTwin(0.98, DT)
    yaw, prev, crossings, worst, worst_twin, biggest_step = 2.5, None, 0, 0.0, 0.0, 0.0
    r16, p16, y16 = q16(roll), q16(pitch), q16(rate + bias)
    for k in range(12_000):
        yaw = wrap(yaw + rate * DT)
        mag = None
        if k % 20 == 0:
            mag = tuple(q16(v + rng.gauss(0, 0.2)) for v in body_field(roll, pitch, yaw, field))
        out = fl(hf.update(y16, r16, p16, mag))
        tw = twin.update(fl(y16), fl(r16), fl(p16), None if mag is None else map(fl, mag))
        if prev is not None:
            if abs(out - prev) > math.pi:
                crossings += 1
            biggest_step = max(biggest_step, ang_err(out, prev))
        prev = out
        if k > 2000:
            worst = max(worst, ang_err(out, yaw))
        worst_twin = max(worst_twin, ang_err(out, tw))
    assert crossings >= 5
    # bias × mag time constant (50 samples at 50 Hz = 1 s) ≈ 0.02 rad, plus the field noise
    assert worst < 0.04
    assert biggest_step < 0.01  # rate·dt = 3e-3 plus one correction; no 2π jump
    assert worst_twin < 2e-4


def test_heading_correction_takes_the_short_way_round():
    hf = est.HeadingFilter(Params(), DT_US)
    hf.reset(q16(3.1))
    target = -3.1  # 0.083 rad away across ±π, 6.2 rad the long way
    m = [q16(v) for v in body_field(0.0, 0.0, target, earth_field())]
    before = ang_err(3.1, target)
    for _ in range(5):
        out = fl(hf.update(0, 0, 0, tuple(m)))
        assert out > 3.1 or out < -3.1  # moved past +π, never back through 0
    assert ang_err(out, target) < before * 0.98**5 + 1e-4


def test_heading_first_sample_initialises():
    hf = est.HeadingFilter(Params(), DT_US)
    assert not hf.initialised
    m = [q16(v) for v in body_field(0.1, -0.2, -2.0, earth_field())]
    out = hf.update(0, q16(0.1), q16(-0.2), tuple(m))
    assert hf.initialised
    assert ang_err(fl(out), -2.0) < 2e-4


# -- altitude -----------------------------------------------------------------------------------


def test_altitude_pure_integration_without_barometer():
    """No samples: the trapezoid integration of a constant acceleration is exact."""
    alt = est.AltitudeFilter(Params(), DT_US)
    a = q16(-1.5)
    for _ in range(2000):
        z, v = alt.update(a)
    assert abs(fl(v) - fl(a) * 2.0) < 2 * LSB
    assert abs(fl(z) - 0.5 * fl(a) * 4.0) < 2 * LSB


def _step_response(t: float) -> float:
    """z/step of ż = v + k1 e, v̇ = k2 e (k1 = 2, k2 = 1): (2s + 1)/(s + 1)² → 1 − e^−t + t e^−t."""
    return 1 - math.exp(-t) + t * math.exp(-t)


def test_altitude_30m_step_follows_the_second_order_response():
    """The barometer jumps by 30 m (NED −30) with no acceleration: the filter answers like its
    continuous-time model (13.5 % overshoot at t = 2 s), agrees with the twin, settles."""
    params = Params()
    alt = est.AltitudeFilter(params, DT_US)
    twin = KinematicTwin(2.0, 1.0, 0.0, DT)
    baro_every = 20  # 50 Hz
    worst_model = worst_twin = 0.0
    peak_z, peak_t = 0.0, 0.0
    alt.update(0, 0)
    twin.update(0.0, 0.0)
    for k in range(1, 20_001):
        zb = q16(-30.0) if k % baro_every == 0 else None
        z, v = alt.update(0, zb)
        tz, tv = twin.update(0.0, None if zb is None else fl(zb))
        worst_twin = max(worst_twin, abs(fl(z) - tz), abs(fl(v) - tv))
        if k * DT >= 0.5:  # the model starts at 60 m/s; the 50 Hz samples lag it at first
            worst_model = max(worst_model, abs(fl(z) + 30.0 * _step_response(k * DT)))
        if -fl(z) > peak_z:
            peak_z, peak_t = -fl(z), k * DT
    check_ranges(alt)
    # the model is continuous; the filter corrects every 20 ms with gains 0.04 / 0.02
    assert worst_model < 0.25
    assert peak_z == pytest.approx(30 * (1 + math.exp(-2)), abs=0.1)
    assert peak_t == pytest.approx(2.0, abs=0.1)
    assert abs(fl(alt.z) + 30.0) < 0.02
    assert abs(fl(alt.vz)) < 0.01
    assert worst_twin < TWIN_KIN


def test_altitude_realistic_climb_with_thesis_noise():
    """A 30 m climb in 10 s (cosine profile), accelerometer and 50 Hz barometer with table 4.1
    noise: altitude within 0.15 m (the baro noise) and climb rate within 0.15 m/s."""
    rng = random.Random(6)
    alt = est.AltitudeFilter(Params(), DT_US)
    twin = KinematicTwin(2.0, 1.0, 0.0, DT)
    errs_z, errs_v, worst_twin = [], [], 0.0
    for k in range(15_000):
        t = k * DT
        if t < 10:
            z = -15 * (1 - math.cos(math.pi * t / 10))
            v = -15 * math.pi / 10 * math.sin(math.pi * t / 10)
            a = -15 * (math.pi / 10) ** 2 * math.cos(math.pi * t / 10)
        else:
            z, v, a = -30.0, 0.0, 0.0
        acc = q16(a + rng.gauss(0, ACC_NOISE))
        zb = q16(z + rng.gauss(0, BARO_NOISE)) if k % 20 == 0 else None
        ez, ev = alt.update(acc, zb)
        tz, tv = twin.update(fl(acc), None if zb is None else fl(zb))
        worst_twin = max(worst_twin, abs(fl(ez) - tz), abs(fl(ev) - tv))
        if t > 2:
            errs_z.append(abs(fl(ez) - z))
            errs_v.append(abs(fl(ev) - v))
    assert max(errs_z) < 0.15
    assert max(errs_v) < 0.15
    assert sum(errs_z) / len(errs_z) < 0.05
    assert worst_twin < TWIN_KIN


def test_altitude_matches_twin_on_long_random_sequence_and_extremes():
    """60 s of ±16 g accelerations and 30 m baro steps at irregular intervals."""
    rng = random.Random(8)
    alt = est.AltitudeFilter(Params(), DT_US)
    twin = KinematicTwin(2.0, 1.0, 0.0, DT)
    worst = 0.0
    level = 0.0
    for k in range(60_000):
        if k % 2000 == 0:
            level = -30.0 if level == 0.0 else 0.0
        acc = q16(rng.uniform(-16 * G, 16 * G))
        zb = q16(level + rng.gauss(0, 0.3)) if rng.random() < 0.03 else None
        z, v = alt.update(acc, zb)
        tz, tv = twin.update(fl(acc), None if zb is None else fl(zb))
        # TWIN_KIN, plus the Q32 rounding of dt (7e-8 relative) on states of tens of metres
        for a, b in ((z, tz), (v, tv)):
            worst = max(worst, abs(fl(a) - b) / (TWIN_KIN + 1e-6 * abs(b)))
        check_ranges(alt)
    assert worst < 1.0


# -- horizontal position ------------------------------------------------------------------------


def _gnss_flight(axis: est.PositionAxis, twin: KinematicTwin | None, seconds=20.0, speed=2.0):
    """Constant 2 m/s northwards; GNSS at 10 Hz reports the position of 100 ms before."""
    steps_per_s = round(1 / (axis_dt := axis_dt_of(axis)))
    errs, worst_twin = [], 0.0
    for k in range(int(seconds * steps_per_s)):
        t = k * axis_dt
        fix = None
        if k % (steps_per_s // 10) == 0:
            fix = q16(speed * (t - 0.1))
        p, v = axis.update(0, fix)
        if twin is not None:
            tp, tv = twin.update(0.0, None if fix is None else fl(fix))
            worst_twin = max(worst_twin, abs(fl(p) - tp), abs(fl(v) - tv))
        if t > seconds / 2:
            errs.append((fl(p) - speed * t, fl(v) - speed))
    return errs, worst_twin


def axis_dt_of(axis: est.PositionAxis) -> float:
    return axis._dt32 / 2**32


@pytest.mark.parametrize("dt_us", [1000, 10_000])
def test_gnss_delay_compensation_removes_the_lag(dt_us):
    params = Params()
    compensated = est.PositionAxis(params, dt_us)
    assert compensated.delay_steps == 100_000 // dt_us
    twin = KinematicTwin(1.5, 0.8, 0.0, dt_us * 1e-6, compensated.delay_steps)
    errs, worst_twin = _gnss_flight(compensated, twin)
    assert max(abs(e) for e, _ in errs) < 0.01
    assert max(abs(v) for _, v in errs) < 0.01
    assert worst_twin < TWIN_KIN
    # the same filter told the fix is current lags by speed × delay = 0.2 m
    naive = est.PositionAxis(params, dt_us, delay_us=0)
    errs, _ = _gnss_flight(naive, None)
    mean_lag = -sum(e for e, _ in errs) / len(errs)
    assert 0.18 < mean_lag < 0.22


def test_gnss_velocity_correction_reduces_the_bias_error():
    """A 0.2 m/s² accelerometer bias leaves a position error b / (k_vel + k_pos·k_gv):
    0.25 m with position only, 0.053 m with the GNSS velocity term (k_gv = 2)."""
    results = {}
    for k_gv in (0.0, 2.0):
        params = Params({"est.pos_k_gnss_vel": k_gv})
        axis = est.PositionAxis(params, 10_000)
        twin = KinematicTwin(1.5, 0.8, k_gv, 0.01, axis.delay_steps)
        errs, worst_twin = [], 0.0
        for k in range(6000):
            t = k * 0.01
            fix = vel = None
            if k % 10 == 0:
                fix, vel = q16(1.0 * (t - 0.1)), q16(1.0)
            p, v = axis.update(q16(0.2), fix, vel)
            tp, tv = twin.update(
                fl(q16(0.2)), None if fix is None else fl(fix), None if vel is None else fl(vel)
            )
            worst_twin = max(worst_twin, abs(fl(p) - tp), abs(fl(v) - tv))
            if t > 40:
                errs.append(fl(p) - t)
        results[k_gv] = sum(errs) / len(errs)
        assert worst_twin < TWIN_KIN
    assert results[0.0] == pytest.approx(0.2 / 0.8, rel=0.15)
    assert results[2.0] == pytest.approx(0.2 / (0.8 + 1.5 * 2.0), rel=0.2)


def test_position_matches_twin_with_history_rebase():
    """100 Hz, 60 s of a 5 m/s² accelerometer bias and noisy fixes: the corrections add up past
    the 256 m rebase threshold; the O(1) offset history equals the explicit shift of the twin."""
    rng = random.Random(12)
    params = Params({"est.pos_k_gnss_vel": 0.5})
    axis = est.PositionAxis(params, 10_000)
    twin = KinematicTwin(1.5, 0.8, 0.5, 0.01, axis.delay_steps)
    worst, rebased = 0.0, False
    for k in range(6000):
        fix = vel = None
        if k % 10 == 3:
            fix = q16(rng.gauss(0, 5.0))
            vel = q16(rng.gauss(0, 1.0))
        if rng.random() < 0.01:
            fix = q16(rng.uniform(-30, 30))  # an out-of-schedule fix
        acc = q16(5.0 + rng.gauss(0, 2.0))
        p, v = axis.update(acc, fix, vel)
        tp, tv = twin.update(
            fl(acc), fl(fix) if fix is not None else None, fl(vel) if vel is not None else None
        )
        worst = max(worst, abs(fl(p) - tp), abs(fl(v) - tv))
        rebased |= axis._off_p == 0 and k > 100
        check_ranges(axis)
    assert rebased
    assert worst < TWIN_KIN


def test_horizontal_filter_runs_both_axes():
    params = Params()
    hf = est.HorizontalFilter(params, 10_000)
    n, e = est.PositionAxis(params, 10_000), est.PositionAxis(params, 10_000)
    rng = random.Random(13)
    for k in range(500):
        an, ae = q16(rng.gauss(0, 1)), q16(rng.gauss(0, 1))
        fix = (q16(rng.gauss(3, 1)), q16(rng.gauss(-4, 1))) if k % 10 == 0 else None
        vel = (q16(0.5), q16(-0.5)) if k % 20 == 0 else None
        out = hf.update(an, ae, fix, vel if fix else None)
        pn, vn = n.update(an, fix[0] if fix else None, vel[0] if fix and vel else None)
        pe, ve = e.update(ae, fix[1] if fix else None, vel[1] if fix and vel else None)
        assert out == (pn, pe, vn, ve)


def test_a_velocity_reset_takes_the_gnss_velocity_of_the_fix_time_whole():
    """After a contact the next fix's velocity replaces the estimate's: the state the GNSS
    delay ago becomes that velocity and the present moves with it (what was integrated since
    stays)."""
    params = Params()
    axis = est.PositionAxis(params, 10_000)  # 100 Hz, est.gnss_delay_ms of history
    axis.update(0, q16(0.0), q16(2.0))  # the first fix sets the state: 2 m/s
    for _ in range(50):
        axis.update(0)
    assert fx.to_float(axis.vel) == pytest.approx(2.0, abs=1e-3)
    for _ in range(axis.delay_steps + 5):  # −3 m/s² since just before the fix's time
        axis.update(q16(-3.0))
    since = axis.delay_steps * 0.01  # the updates after the fix's state, this one included
    v_now = fx.to_float(axis.vel)
    # a normal fix moves the velocity a little toward −1 m/s; a reset takes it whole
    gentle = est.PositionAxis(params, 10_000)
    gentle.update(0, q16(0.0), q16(2.0))
    for _ in range(50):
        gentle.update(0)
    for _ in range(axis.delay_steps + 5):
        gentle.update(q16(-3.0))
    _p, v_gentle = gentle.update(q16(-3.0), q16(1.0), q16(-1.0))
    _p, v_reset = axis.update(q16(-3.0), q16(1.0), q16(-1.0), reset_vel=True)
    assert fx.to_float(v_reset) == pytest.approx(-1.0 - 3.0 * since, abs=2e-3)
    assert fx.to_float(v_gentle) > fx.to_float(v_reset) + 0.5 and v_now > 1.0


def test_accel_ned_rotates_specific_force_and_adds_gravity():
    rng = random.Random(14)
    for _ in range(2000):
        roll, pitch, yaw = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3.1, 3.1)
        acc = [rng.uniform(-5, 5) for _ in range(3)]
        f = [q16(v) for v in specific_force(roll, pitch, yaw, acc)]
        got = est.accel_ned(q16(roll), q16(pitch), q16(yaw), *f, q16(G))
        # |f| ≤ ~19 m/s² times the sin/cos errors (3 rotations) and Q16 roundings
        for gv, wv in zip(got, acc, strict=True):
            assert abs(fl(gv) - wv) < 2e-3


# -- Madgwick -----------------------------------------------------------------------------------

F32 = np.float32


def _madgwick_inputs(rng, n, dt, noisy=True):
    """A smooth random attitude motion (sums of sines) with gyro, accelerometer and field."""
    field = earth_field(0.0)
    freqs = [(rng.uniform(0.05, 0.4), rng.uniform(0, 6), rng.uniform(0.1, 0.6)) for _ in range(3)]
    out = []
    for k in range(n):
        t = k * dt
        ang = [a * math.sin(2 * math.pi * fr * t + ph) for fr, ph, a in freqs]
        rates = [a * 2 * math.pi * fr * math.cos(2 * math.pi * fr * t + ph) for fr, ph, a in freqs]
        roll, pitch, yaw = ang[0], ang[1], ang[2] * 4
        g = body_rates(roll, pitch, rates[0], rates[1], rates[2] * 4)
        f = specific_force(roll, pitch, yaw)
        m = body_field(roll, pitch, yaw, field)
        if noisy:
            g = [v + rng.gauss(0, GYRO_NOISE) for v in g]
            f = [v + rng.gauss(0, ACC_NOISE) for v in f]
            m = [v + rng.gauss(0, 0.3) for v in m]
        out.append((tuple(g), tuple(f), tuple(m), (roll, pitch, yaw)))
    return out


def test_madgwick_jacobians_are_the_derivatives_of_the_objective():
    """The twin's J (report eq. 26, 30) equals the finite-difference Jacobian of its f."""
    rng = random.Random(15)
    for _ in range(50):
        q = [rng.gauss(0, 1) for _ in range(4)]
        s = [rng.gauss(0, 1) for _ in range(3)]
        m = [rng.gauss(0, 1) for _ in range(3)]
        b = (rng.uniform(0.1, 1), rng.uniform(-1, 1))
        _, j = madgwick_f_j(q, s, m, b)
        h = 1e-6
        for c in range(4):
            qp = list(q)
            qp[c] += h
            qm = list(q)
            qm[c] -= h
            fp, _ = madgwick_f_j(qp, s, m, b)
            fm, _ = madgwick_f_j(qm, s, m, b)
            for i in range(6):
                assert abs((fp[i] - fm[i]) / (2 * h) - j[i][c]) < 1e-6


def test_madgwick_arctangents_are_float32_and_accurate():
    """The Euler angles' atan2 and asin are float32 operations written out (not numpy's
    SIMD loops, which no C library reproduces): within 3e-7 rad of the exact functions."""
    rng = random.Random(19)
    plane = [(F32(rng.uniform(-3, 3)), F32(rng.uniform(-3, 3))) for _ in range(20_000)]
    plane += [(F32(y), F32(x)) for y in (-1, 0, 1e-30, 1) for x in (-1, 1e-30, 1) if x or y]
    worst = 0.0
    for y, x in plane:
        v = est._atan2f(y, x)
        assert type(v) is np.float32
        worst = max(worst, ang_err(float(v), math.atan2(float(y), float(x))))
    assert worst < 3e-7
    units = [F32(rng.uniform(-1, 1)) for _ in range(20_000)] + [F32(v) for v in (-1, 0, 1)]
    assert max(abs(float(est._asinf(s)) - math.asin(float(s))) for s in units) < 3e-7
    assert est._atan2f(F32(0), F32(0)) == 0 and est._asinf(F32(1)) == F32(math.pi / 2)


def test_madgwick_is_float32_throughout():
    m = est.Madgwick(Params()["est.madgwick_beta"], DT_US)
    g = (F32(0.1), F32(-0.2), F32(0.3))
    a = (F32(0.5), F32(-0.4), F32(-9.7))
    mag = (F32(20.0), F32(1.0), F32(44.0))
    m.update_imu(*g, *a)
    m.update_marg(*g, *a, *mag)
    for v in (m.q0, m.q1, m.q2, m.q3, *m.euler()):
        assert type(v) is np.float32


def test_madgwick_full_scale_gyro_stays_normalised_and_tracks_the_spin():
    """±2000 °/s about x for 1 s (IMU): q stays a unit float32 quaternion and the roll follows
    the spin, one sample ahead: eq. 42 takes the gradient at q_{t−1} against the measurement
    of t, so the estimate settles where q_{t−1} matches it, ω·Δt = 0.035 rad ahead."""
    zero = F32(0.0)
    for rate in (math.radians(2000), -math.radians(2000)):
        m = est.Madgwick(Params()["est.madgwick_beta"], DT_US)
        for k in range(1, 1001):
            truth = wrap(rate * k * DT)
            f = [F32(v) for v in specific_force(truth, 0.0)]
            m.update_imu(F32(rate), zero, zero, *f)
            n = math.sqrt(sum(float(v) ** 2 for v in (m.q0, m.q1, m.q2, m.q3)))
            assert abs(n - 1.0) < 1e-6
            if k > 200:
                lead = wrap(float(m.euler()[0]) - truth)
                # ± the chatter of the normalised step (2β·Δt = 1.2e-3 rad) and the first-order
                # integration's deficit
                assert lead == pytest.approx(rate * DT, abs=3e-3)


def test_madgwick_step_matches_float64_equations():
    """One step from random states: float32 within a few float32 ulps of the float64 twin."""
    rng = random.Random(16)
    beta = Params()["est.madgwick_beta"]
    for _ in range(500):
        q = np.array([rng.gauss(0, 1) for _ in range(4)])
        q /= np.linalg.norm(q)
        q32 = [F32(v) for v in q]
        g = [F32(rng.uniform(-5, 5)) for _ in range(3)]
        a = [F32(rng.uniform(-15, 15)) for _ in range(3)]
        mg = [F32(rng.uniform(-50, 50)) for _ in range(3)]
        m = est.Madgwick(beta, DT_US)
        m.q0, m.q1, m.q2, m.q3 = q32
        twin = MadgwickTwin(beta, float(F32(DT)))
        twin.q = tuple(float(v) for v in q32)
        use_mag = rng.random() < 0.5
        if use_mag:
            m.update_marg(*g, *a, *mg)
            twin.update([float(v) for v in g], [float(v) for v in a], [float(v) for v in mg])
        else:
            m.update_imu(*g, *a)
            twin.update([float(v) for v in g], [float(v) for v in a])
        got = [float(v) for v in (m.q0, m.q1, m.q2, m.q3)]
        assert max(abs(x - y) for x, y in zip(got, twin.q, strict=True)) < 2e-6


def test_madgwick_float32_stays_close_to_float64_over_a_long_run():
    """20 s of MARG at 500 Hz (IMU-only on 4 of 5 steps), noisy smooth motion."""
    rng = random.Random(17)
    beta, dt_us = Params()["est.madgwick_beta"], 2000
    m = est.Madgwick(beta, dt_us)
    twin = MadgwickTwin(beta, float(F32(dt_us * 1e-6)))
    worst = 0.0
    for k, (g, f, mag, _) in enumerate(_madgwick_inputs(rng, 10_000, dt_us * 1e-6)):
        g32, f32, m32 = [F32(v) for v in g], [F32(v) for v in f], [F32(v) for v in mag]
        if k % 5 == 0:
            m.update_marg(*g32, *f32, *m32)
            twin.update([float(v) for v in g32], [float(v) for v in f32], [float(v) for v in m32])
        else:
            m.update_imu(*g32, *f32)
            twin.update([float(v) for v in g32], [float(v) for v in f32])
        e32, e64 = m.euler(), twin.euler()
        worst = max(worst, *(ang_err(float(a), b) for a, b in zip(e32, e64, strict=True)))
    # float32 rounding (6e-8 per op) feeds a contracting filter: the gap stays ~1e-5 rad
    assert worst < 3e-5


def test_madgwick_converges_in_about_two_seconds_with_the_thesis_beta():
    """Appendix D.2: from the zero initial guess, β = √(3/4)·40 °/s converges in about 2 s.
    The correction turns the estimate at ≤ 2β = 69 °/s, so a 150° heading error takes ~2 s."""
    beta = Params()["est.madgwick_beta"]
    roll, pitch, yaw = math.radians(20), math.radians(-10), math.radians(150)
    f = [F32(v) for v in specific_force(roll, pitch, yaw)]
    mag = [F32(v) for v in body_field(roll, pitch, yaw, earth_field())]
    zero = F32(0.0)
    m = est.Madgwick(beta, DT_US)
    converged_at = None
    for k in range(5000):
        m.update_marg(zero, zero, zero, *f, *mag)
        e = m.euler()
        err = max(
            ang_err(float(e[0]), roll), ang_err(float(e[1]), pitch), ang_err(float(e[2]), yaw)
        )
        if converged_at is None and err < math.radians(1):
            converged_at = (k + 1) * DT
        if k == 999:
            assert err > math.radians(20)  # at 1 s still far: the slew is β-limited
    assert converged_at is not None and 1.5 < converged_at < 3.0
    assert err < math.radians(0.2)  # the normalised step chatters at ~β·dt around the optimum


def test_madgwick_imu_roll_pitch_converge_from_zero():
    beta = Params()["est.madgwick_beta"]
    roll, pitch = math.radians(25), math.radians(15)
    f = [F32(v) for v in specific_force(roll, pitch)]
    zero = F32(0.0)
    m = est.Madgwick(beta, DT_US)
    for _ in range(2000):
        m.update_imu(zero, zero, zero, *f)
    e = m.euler()
    assert ang_err(float(e[0]), roll) < math.radians(0.2)
    assert ang_err(float(e[1]), pitch) < math.radians(0.2)


# -- one interface --------------------------------------------------------------------------------


@pytest.mark.parametrize(("choice", "cls"), [(0, est.ComplementaryAHRS), (1, est.MadgwickAHRS)])
def test_factory_selects_and_both_track_a_tilted_hover(choice, cls):
    rng = random.Random(18)
    decl = 0.05
    # α = 0.998: a 0.5 s time constant at this 1 kHz update, which the 6 s below settle; the
    # default's 40 s (at 500 Hz) is chosen for flight (params.py), not for this check
    params = Params(
        {"est.attitude_filter": choice, "est.mag_declination": decl, "est.comp_alpha": 0.998}
    )
    ahrs = est.make_attitude_estimator(params, DT_US)
    assert type(ahrs) is cls
    roll, pitch, yaw = math.radians(5), math.radians(-3), math.radians(-170)
    f = specific_force(roll, pitch, yaw)
    field = body_field(roll, pitch, yaw, earth_field(decl))
    for k in range(6000):
        g = [q16(rng.gauss(0, GYRO_NOISE)) for _ in range(3)]
        a = [q16(v + rng.gauss(0, ACC_NOISE)) for v in f]
        mag = tuple(q16(v + rng.gauss(0, 0.3)) for v in field) if k % 20 == 0 else None
        out = ahrs.update(*g, *a, mag)
    assert out == (ahrs.roll, ahrs.pitch, ahrs.yaw)
    assert all(isinstance(v, int) for v in out)
    assert ang_err(fl(out[0]), roll) < math.radians(0.3)
    assert ang_err(fl(out[1]), pitch) < math.radians(0.3)
    assert ang_err(fl(out[2]), yaw) < math.radians(1.0)


def test_factory_rejects_unknown_choice_through_params():
    with pytest.raises(ValueError):
        Params({"est.attitude_filter": 2})


def test_bad_update_interval_is_rejected():
    with pytest.raises(ValueError):
        est.ComplementaryAttitude(Params(), 0)
    with pytest.raises(ValueError):
        est.AltitudeFilter(Params(), 300_000)


# -- cost per update (not a test: ``python tests/firmware/test_estimation.py``) -----------


def _costs() -> list[tuple[str, float]]:
    import timeit

    params = Params()
    g = [q16(v) for v in (0.1, -0.05, 0.2)]
    a = [q16(v) for v in (0.5, -0.8, -9.7)]
    mag = (q16(20.0), q16(1.0), q16(44.0))
    comp = est.ComplementaryAttitude(params, DT_US)
    small = est.ComplementaryAttitude(
        Params({"est.comp_small_angle": True, "est.comp_alpha": 0.98}), DT_US
    )
    head = est.HeadingFilter(params, DT_US)
    alt = est.AltitudeFilter(params, DT_US)
    alt.update(0, 0)
    pos = est.PositionAxis(params, DT_US)
    pos.update(0, 0)
    hor = est.HorizontalFilter(params, 10_000)
    hor.update(0, 0, (0, 0))
    lp = est.LowPass(5.0, 20_000)
    mad = est.MadgwickAHRS(Params({"est.attitude_filter": 1}), DT_US)
    cahrs = est.ComplementaryAHRS(params, DT_US)
    cases = {
        "ComplementaryAttitude (Euler-rate kinematics)": lambda: comp.update(*g, *a),
        "ComplementaryAttitude (small-angle)": lambda: small.update(*g, *a),
        "HeadingFilter, gyro only": lambda: head.update(1000, 3000, -2000),
        "HeadingFilter, with magnetometer sample": lambda: head.update(1000, 3000, -2000, mag),
        "AltitudeFilter, predict": lambda: alt.update(1234),
        "AltitudeFilter, with baro sample": lambda: alt.update(1234, -65536),
        "PositionAxis, predict": lambda: pos.update(1234),
        "PositionAxis, with GNSS fix": lambda: pos.update(1234, 65536),
        "HorizontalFilter (N+E), predict": lambda: hor.update(1234, -999),
        "LowPass": lambda: lp.update(12345),
        "accel_ned": lambda: est.accel_ned(3000, -2000, 100_000, *a, q16(G)),
        "ComplementaryAHRS, no mag": lambda: cahrs.update(*g, *a),
        "MadgwickAHRS, IMU": lambda: mad.update(*g, *a),
        "MadgwickAHRS, MARG": lambda: mad.update(*g, *a, mag),
    }
    out = []
    for name, fn in cases.items():
        n = 20_000
        out.append((name, min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6))
    return out


if __name__ == "__main__":
    for name, us in _costs():
        print(f"{name:48s} {us:6.2f} µs")
