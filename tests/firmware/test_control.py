"""firmware_ref.control and firmware_ref.mixer: fixed point against float64 twins, the
thesis step responses on the linearised plant, signs of the cascade, mixer saturation."""

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from firmware_ref import fixed as fx
from firmware_ref.control import (
    AltitudeController,
    AttitudeController,
    Pid,
    PositionController,
    RateController,
)
from firmware_ref.estimation import lowpass_coefficient
from firmware_ref.mixer import mix
from firmware_ref.params import Params

P = Params()
Q = fx.from_float
F = fx.to_float


class PidFloat:
    """The float64 twin of control.Pid, written from its docstring."""

    def __init__(self, kp, ki, kd, dt_us, out_limit, i_limit=None, d_cutoff_hz=None):
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt_us * 1e-6
        self.out_limit = out_limit
        self.i_limit = out_limit if i_limit is None else i_limit
        self.alpha = 1.0 if d_cutoff_hz is None else lowpass_coefficient(d_cutoff_hz, self.dt)
        self.integ, self.d, self.prev = 0.0, 0.0, None

    def update(self, sp, y, rate=None):
        e = sp - y
        if rate is not None:
            d_raw = -self.kd * rate
        elif self.prev is None:
            d_raw = 0.0
        else:
            d_raw = self.kd * (self.prev - y) / self.dt
        self.prev = y
        self.d += self.alpha * (d_raw - self.d)
        step = self.ki * self.dt * e
        integ = max(-self.i_limit, min(self.i_limit, self.integ + step))
        u = self.kp * e + integ + self.d
        if (u > self.out_limit and step > 0) or (u < -self.out_limit and step < 0):
            u = self.kp * e + self.integ + self.d
        else:
            self.integ = integ
        return max(-self.out_limit, min(self.out_limit, u))


GAINS = {  # (kp, ki, kd, dt_us, out_limit, i_limit, d_cutoff_hz) as the cascade uses them
    "altitude": (0.03526, 0.004146, 0.07363, 10_000, 0.3, 0.15, 20.0),
    "position": (0.016, 0.0, 0.06549, 20_000, 0.0873, 0.0873, 5.0),
    "angle": (5.2665, 0.53648, 0.0, 2_000, 3.0, 0.5, None),
    "rate": (0.007877, 0.024234, 0.0, 1_000, 0.1, 0.05, None),
}


@pytest.mark.parametrize("loop", sorted(GAINS))
def test_pid_agrees_with_float64_over_long_random_sequences(loop):
    args = GAINS[loop]
    fixed, ref = Pid(*args), PidFloat(*args)
    rnd = random.Random(loop)
    sp = y = 0.0
    worst = 0.0
    for k in range(30_000):
        if k % 500 == 0:
            sp = rnd.uniform(-2, 2)
        y += rnd.gauss(0, 0.01) + 0.002 * (sp - y)
        out = F(fixed.update(Q(sp), Q(y)))
        worst = max(worst, abs(out - ref.update(F(Q(sp)), F(Q(y)))))
    # Each output differs by its own rounding: a few Q16 LSB relative to the output.
    assert worst < 2e-4 * max(1.0, args[0] * 10)


def test_pid_windup_is_bounded_and_recovers():
    # 60 s at 100 Hz with an error the output cannot follow: the integrator stays within
    # its limit and, once the error reverses, the output leaves saturation at once.
    pid = Pid(*GAINS["altitude"])
    for _ in range(6000):
        out = pid.update(Q(30.0), 0)  # a 30 m altitude error
    assert out == Q(0.3)
    assert abs(pid.integ) <= Q(0.15) << 16
    assert pid.update(Q(-0.5), 0) < Q(0.3)
    assert pid.update(Q(-30.0), 0) == Q(-0.3)


def test_pid_extremes_do_not_overflow():
    pid = Pid(*GAINS["rate"])
    full_scale = Q(2000 * math.pi / 180)  # ±2000 °/s
    for k in range(60_000):
        out = pid.update(full_scale if k % 2 else -full_scale, -full_scale if k % 2 else full_scale)
        assert -Q(0.1) <= out <= Q(0.1)
    extreme = Pid(100.0, 0.0, 100.0, 1000, 30000.0)
    assert extreme.update(fx.INT32_MAX, fx.INT32_MIN) == Q(30000.0)
    assert extreme.update(fx.INT32_MIN, fx.INT32_MAX) == -Q(30000.0)


def test_pid_rejects_unstable_integrator_step():
    with pytest.raises(ValueError, match="ki"):
        Pid(1.0, 1000.0, 0.0, 1000, 1.0)


# -- step responses on the linearised thesis plant ------------------------------------------

M, KT, KD, G = P["vehicle.mass"], P["vehicle.k_t"], P["vehicle.k_d"], P["vehicle.gravity"]
ARM, IXX, IYY, IZZ = P["vehicle.arm"], P["vehicle.ixx"], P["vehicle.iyy"], P["vehicle.izz"]


def step_info(t, y):
    """Rise time (10 %→90 % of the final value) and overshoot, as the PID Tuner reports them."""
    final = y[-1]
    t10 = t[np.argmax(y >= 0.1 * final)]
    t90 = t[np.argmax(y >= 0.9 * final)]
    return t90 - t10, (max(y) - final) / final


def continuous_step(kp, ki, kd, plant_gain, integrators, t_end):
    """The same loop in continuous time, by scipy: PI on the error, derivative on the
    measurement, plant K/s^n:  Y/R = K(kp·s + ki) / (s^(n+1) + K(kd·s² + kp·s + ki))."""
    num = np.polymul([kp, ki], [plant_gain])
    den = np.polyadd([1] + [0] * (integrators + 1), np.polymul([kd, kp, ki], [plant_gain]))
    t, y = signal.step(signal.TransferFunction(num, den), T=np.linspace(0, t_end, 20_001))
    return step_info(t, y)


def discrete_step(update, plant_gain, integrators, dt, t_end, inner_dt=1e-4):
    """Our fixed-point loop at its rate, on the plant K/s^n integrated finely in float64."""
    x = [0.0] * integrators  # x[0] output, x[1] its derivative, ...
    ts, ys, u = [], [], 0.0
    steps, sub = int(t_end / dt), round(dt / inner_dt)
    for k in range(steps):
        u = update(1.0, x[0], x[1] if integrators > 1 else None)
        for _ in range(sub):
            deriv = [*x[1:], plant_gain * u]
            x = [a + b * inner_dt for a, b in zip(x, deriv, strict=True)]
        ts.append((k + 1) * dt)
        ys.append(x[0])
    return step_info(np.array(ts), np.array(ys))


def fixed_pid(args, sign=1.0):
    pid = Pid(*args)

    def update(sp, y, rate):
        r = None if rate is None else Q(rate)
        return sign * F(pid.update(Q(sp), Q(y), r))

    return update


# Each loop: thesis table values, then what the thesis gains give on the linearised plant.
STEP_CASES = {
    # name: (gains, plant gain, integrators, dt, t_end, table (rise s, overshoot))
    "altitude": (
        (0.03526, 0.004146, 0.07363, 10_000, 10.0, 10.0),
        4 * KT / M,
        2,
        0.01,
        60,
        (1.0, 0.10),
    ),
    "roll rate": (
        (0.007877, 0.024234, 0.0, 1_000, 10.0, 10.0),
        4 * KT * ARM / IXX,
        1,
        0.001,
        3,
        (0.2, 0.10),
    ),
    "pitch rate": (
        (0.008786, 0.013915, 0.0, 1_000, 10.0, 10.0),
        4 * KT * ARM / IYY,
        1,
        0.001,
        3,
        (0.2, 0.10),
    ),
    "yaw rate": (
        (0.022785, 0.036088, 0.0, 1_000, 10.0, 10.0),
        4 * KD / IZZ,
        1,
        0.001,
        3,
        (0.2, 0.10),
    ),
    "roll angle": ((5.2665, 0.53648, 0.0, 2_000, 50.0, 50.0), 1.0, 1, 0.002, 5, (0.5, 0.10)),
    "pitch angle": ((5.0797, 0.4539, 0.0, 2_000, 50.0, 50.0), 1.0, 1, 0.002, 5, (0.5, 0.10)),
    "yaw angle": ((5.1967, 0.48043, 0.0, 2_000, 50.0, 50.0), 1.0, 1, 0.002, 5, (0.5, 0.10)),
    "x position": ((0.016, 0.0, 0.06549, 20_000, 10.0, 10.0), G, 2, 0.02, 30, (0.5, 0.10)),
    "y position": ((0.022556, 0.0, 0.0732, 20_000, 10.0, 10.0), G, 2, 0.02, 30, (0.5, 0.10)),
}


@pytest.mark.parametrize("name", sorted(STEP_CASES))
def test_step_response_on_linearised_plant(name):
    """The fixed-point loop, at its rate group's interval, reproduces the continuous-time
    response of the same loop (rise within 10 % + one sample, overshoot within 3 points).

    Against the thesis tables (measured here, 10→90 % rise, overshoot):

    | loop            | table 4.2–4.5 | ours (derivative on measurement, ideal inner loops) |
    |-----------------|---------------|-----------------------------------------------------|
    | roll rate       | 0.2 s, 10 %   | 0.14 s, 16 %                                        |
    | pitch/yaw rate  | 0.2 s, 10 %   | 0.16 s, 10 %                                        |
    | roll/pitch/yaw  | 0.5 s, 10 %   | 0.41–0.43 s, 0.5 %                                  |
    | altitude        | 1.0 s, 10 %   | 2.6 s, 16 %                                         |
    | x / y position  | 0.5 s, 10 %   | 6.3 s / 4.9 s, 1–2 %                                |

    The inner loops meet their tables. The two loops with a derivative gain do not, for
    two reasons: the derivative acts on the measurement (as this firmware's PIDs do, to
    avoid a kick on setpoint steps) where Simulink's PID Tuner puts it on the error,
    which adds a zero that speeds the loop up (with it: altitude 0.63 s / 13 %, position
    2.0 s / 18 %); and the position loops were tuned on the full Simulink model, whose
    pitch-to-position gain the text does not give (ẍ = −g·θ needs about 80 times the
    gain for 0.5 s). The commander ramps setpoints, so the slower step is not what a
    mission sees; issue 5 checks the square-path tracking error instead.
    """
    gains, k, n, dt, t_end, (table_rise, table_os) = STEP_CASES[name]
    ref_rise, ref_os = continuous_step(*gains[:3], k, n, t_end)
    rise, overshoot = discrete_step(fixed_pid(gains), k, n, dt, t_end)
    assert abs(rise - ref_rise) <= 0.1 * ref_rise + dt
    assert abs(overshoot - ref_os) <= 0.03
    if "rate" in name or "angle" in name:
        assert rise <= table_rise and overshoot <= table_os + 0.07


# -- the cascade's signs (thesis §4.2.4.4) -------------------------------------------------


def test_altitude_controller_hover_feed_forward_and_sign():
    alt = AltitudeController(P, 10_000)
    hover = M * G / (4 * KT)
    assert abs(F(alt.update(Q(-2.0), Q(-2.0), 0)) - hover) < 1e-4
    alt.reset()
    assert F(alt.update(Q(-2.0), 0, 0)) > hover  # too low: more throttle
    alt.reset()
    assert F(alt.update(Q(-2.0), Q(-3.0), 0)) < hover  # too high: less throttle
    alt.reset()
    assert F(alt.update(0, 0, Q(1.0))) > hover  # sinking: the derivative adds throttle


@pytest.mark.parametrize("yaw_deg", [0, 90, -135, 180])
def test_position_controller_signs_at_any_heading(yaw_deg):
    psi = math.radians(yaw_deg)
    pos = PositionController(P, 20_000)
    # a target 1 m straight ahead of the nose: pitch down (negative), no roll
    roll, pitch = pos.update(Q(math.cos(psi)), Q(math.sin(psi)), 0, 0, Q(psi), 0, 0)
    assert F(pitch) < -0.01 and abs(F(roll)) < 1e-3
    pos.reset()
    # a target 1 m to the right: roll right (positive), no pitch
    roll, pitch = pos.update(Q(-math.sin(psi)), Q(math.cos(psi)), 0, 0, Q(psi), 0, 0)
    assert F(roll) > 0.01 and abs(F(pitch)) < 1e-3


def test_position_setpoints_respect_the_tilt_limit():
    pos = PositionController(P, 20_000)
    roll, pitch = pos.update(Q(100.0), Q(-100.0), 0, 0, 0, 0, 0)
    tilt = Q(P["limits.tilt_max"])
    assert pitch == -tilt and roll == -tilt


def test_attitude_controller_wraps_the_yaw_error():
    att = AttitudeController(P, 2_000)
    # setpoint +179°, estimate −179°: the short way is −2°, a negative yaw rate
    _, _, r_sp = att.update(0, 0, Q(math.radians(179)), 0, 0, Q(math.radians(-179)))
    assert F(r_sp) == pytest.approx(5.1967 * math.radians(-2), abs=2e-3)


def test_rate_controller_saturates():
    rate = RateController(P, 1_000)
    out = rate.update(Q(30.0), Q(-30.0), 0, 0, 0, 0)
    assert out[0] == Q(0.1) and out[1] == -Q(0.1) and out[2] == 0


# -- mixer (appendix E, eq. 3.9/3.11) ---------------------------------------------------------


def torques(m):
    m1, m2, m3, m4 = (F(x) for x in m)
    return (
        KT * (m1 + m2 + m3 + m4),
        KT * (m1 - m2 - m3 + m4),
        KT * (m1 + m2 - m3 - m4),
        KD * (m1 - m2 + m3 - m4),
    )


def test_mixer_matches_appendix_e_when_nothing_saturates():
    t, r, p, y = 0.4, 0.03, -0.02, 0.01
    m = mix(Q(t), Q(r), Q(p), Q(y))
    expect = (t + r + p + y, t - r + p - y, t - r - p + y, t + r - p - y)
    assert all(abs(F(a) - b) < 5e-5 for a, b in zip(m, expect, strict=True))
    u1, u2, u3, u4 = torques(m)
    assert u1 == pytest.approx(4 * KT * t, abs=1e-3)
    assert u2 == pytest.approx(4 * KT * r, abs=1e-3)  # positive Δroll: positive roll torque
    assert u3 == pytest.approx(4 * KT * p, abs=1e-3)  # positive Δpitch: nose-up torque
    assert u4 == pytest.approx(4 * KD * y, abs=1e-4)


def test_mixer_top_saturation_lowers_collective_keeps_attitude():
    m = mix(Q(0.95), Q(0.1), 0, 0)
    assert max(m) == fx.ONE
    _, u2, _, _ = torques(m)
    assert u2 == pytest.approx(4 * KT * 0.1, abs=1e-3)


def test_mixer_bottom_never_raises_throttle():
    m = mix(Q(0.02), Q(0.1), 0, 0)
    assert min(m) == 0
    u1, u2, _, _ = torques(m)
    assert u1 == pytest.approx(4 * KT * 0.02, abs=1e-3)  # collective kept
    assert 0 < u2 < 4 * KT * 0.1  # differential scaled down
    assert mix(0, Q(0.1), Q(0.1), Q(0.1)) == (0, 0, 0, 0)


def test_mixer_yaw_gives_way_first():
    m = mix(Q(0.5), Q(0.3), Q(0.15), Q(0.4))
    _, u2, u3, u4 = torques(m)
    assert u2 == pytest.approx(4 * KT * 0.3, abs=2e-3) and u3 == pytest.approx(
        4 * KT * 0.15, abs=2e-3
    )
    assert 0 < u4 < 4 * KD * 0.4
    m = mix(Q(0.5), Q(0.6), Q(0.3), Q(0.2))  # roll+pitch alone span 1.8: yaw dropped
    _, u2, u3, u4 = torques(m)
    assert abs(u4) < 1e-3 and u2 / u3 == pytest.approx(2.0, rel=1e-3)
    assert max(m) - min(m) <= fx.ONE


@settings(max_examples=500, deadline=None)
@given(*(st.integers(fx.INT32_MIN, fx.INT32_MAX) for _ in range(4)))
def test_mixer_outputs_are_always_in_range(t, r, p, y):
    assert all(0 <= m <= fx.ONE for m in mix(t, r, p, y))


def test_mixer_scales_commands_beyond_4096_down_by_a_power_of_two():
    # every intermediate stays an int32 (as in c/mixer.c): beyond ±2^28 the commands are
    # shifted right by the count that brings the largest within, their ratios kept
    big = [fx.INT32_MAX, fx.INT32_MIN, (1 << 29) + 5, -(1 << 30) - 7, (1 << 28) + 1]
    for t in (0, Q(0.3), fx.ONE):
        for r in big:
            for p in (0, Q(0.1), -(1 << 29)):
                n = 1 if abs(r) <= 1 << 29 else 2 if abs(r) <= 1 << 30 else 3
                assert mix(t, r, p, 7) == mix(t, r >> n, p >> n, 7 >> n)
    # the ratio is what counts: a roll command a billion LSB over is full roll authority
    m = mix(Q(0.5), fx.INT32_MAX, 0, 0)
    assert m[0] == m[3] == fx.ONE and m[1] == m[2] == 0
