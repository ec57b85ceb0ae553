"""The plant (sim_bridge/world/plant.py): thesis eq. 3.5–3.9 against analytic solutions, the
motors, drag, battery, ground and gear, and the fixed-step RK4 against solve_ivp.

Expected values come from the thesis's table 3.1 (restated here) and closed-form
solutions, never from the plant itself.
"""

import itertools
import math
import random
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.params import Params
from sim_bridge.world.contact import ContactModel, Plane
from sim_bridge.world.environment import rotation_body_to_ned
from sim_bridge.world.plant import Battery, Plant, PlantParams, simulate_reference

# thesis table 3.1, appendix B (mass, g) and appendix E (rotor speed)
M, IXX, IYY, IZZ, JR = 0.1913, 4.190758e-4, 4.523956e-4, 8.304871e-4, 1.4844e-7
ARM, KT, KD, G = 0.08, 1.589, 0.09, 9.81
RAD_S_PER_PWM = 30000 * 2 * math.pi / 60
HOVER = M * G / (4 * KT)  # per motor
DT = 1e-3
AIR = PlantParams(ground=False)


def in_air(params=AIR, z=-2.0, **kw):
    """A plant at rest at height −z, with state entries given by name."""
    names = ("phi", "dphi", "theta", "dtheta", "psi", "dpsi", "x", "vx", "y", "vy", "z", "vz")
    state = dict.fromkeys(names, 0.0)
    state["z"] = z
    state.update(kw)
    return Plant(params, state=[state[n] for n in names])


def rate_derivatives(plant, motor=None):
    """The derivatives of the rate states: body rates (p, q, r) of the rigid model, the
    Euler-angle rates of the thesis's (the same at zero attitude)."""
    d = plant.derivatives(motor=motor)
    return tuple(d[10:13]) if len(d) == 13 else (d[1], d[3], d[5])


MODELS = pytest.mark.parametrize("model", ["rigid", "thesis"])


def run(plant, pwm, seconds, dt=DT):
    for _ in range(round(seconds / dt)):
        plant.step(pwm, dt)


def test_defaults_are_table_3_1_and_come_from_params():
    p = PlantParams()
    assert (p.mass, p.ixx, p.iyy, p.izz, p.jr) == (M, IXX, IYY, IZZ, JR)
    assert (p.arm, p.k_t, p.k_d, p.gravity, p.motor_tau_s) == (ARM, KT, KD, G, 0.0)
    assert p.pwm_to_rad_s == pytest.approx(RAD_S_PER_PWM)
    assert p.hover_pwm == pytest.approx(HOVER)
    assert PlantParams.from_params(Params()) == p
    q = PlantParams.from_params(Params({"vehicle.mass": 0.25}), motor_tau_s=0.02)
    assert q.mass == 0.25 and q.motor_tau_s == 0.02 and q.ixx == IXX
    assert p.replace(drag_n_per_mps=0.0).drag_n_per_mps == 0.0
    with pytest.raises(ValueError, match="bogus"):
        p.replace(bogus=1.0)
    with pytest.raises(ValueError, match="mass"):
        PlantParams(mass=-1.0)
    with pytest.raises(ValueError, match="battery_soc0"):
        PlantParams(battery_soc0=1.5)


def test_step_rejects_bad_inputs():
    plant = Plant()
    for pwm in ((1.2, 0, 0, 0), (0, -0.1, 0, 0), (0, 0, float("nan"), 0)):
        with pytest.raises(ValueError, match="PWM"):
            plant.step(pwm, DT)
    for dt in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="time step"):
            plant.step((0, 0, 0, 0), dt)
    with pytest.raises(ValueError, match="12"):
        Plant(state=[0.0] * 11)


# -- translation ------------------------------------------------------------------------------


def test_free_fall_without_drag_is_the_parabola():
    plant = in_air(AIR.replace(drag_n_per_mps=0.0), z=-100.0, vx=2.0, vz=1.5)
    run(plant, (0, 0, 0, 0), 2.0)
    t = 2.0
    assert plant.t == pytest.approx(t)
    assert plant.x[10] == pytest.approx(-100.0 + 1.5 * t + 0.5 * G * t * t, abs=1e-9)
    assert plant.x[11] == pytest.approx(1.5 + G * t, abs=1e-9)
    assert plant.x[6] == pytest.approx(2.0 * t, abs=1e-12)
    assert plant.acceleration() == pytest.approx((0.0, 0.0, G), abs=1e-12)
    assert plant.specific_force_body() == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_free_fall_with_drag_is_the_exponential():
    c = 0.1
    plant = in_air(AIR.replace(drag_n_per_mps=c), z=-500.0, vz=-3.0)
    run(plant, (0, 0, 0, 0), 5.0)
    t, k = 5.0, c / M
    v_inf = G / k
    vz = v_inf + (-3.0 - v_inf) * math.exp(-k * t)
    z = -500.0 + v_inf * t + (-3.0 - v_inf) / k * (1 - math.exp(-k * t))
    assert plant.x[11] == pytest.approx(vz, rel=1e-10)
    assert plant.x[10] == pytest.approx(z, rel=1e-10)


def test_hover_trim_holds_altitude_with_zero_error_and_drift_for_60_s():
    plant = in_air(z=-2.0)  # drag on (default): no effect at zero velocity
    for second in range(60):
        run(plant, (HOVER,) * 4, 1.0)
        assert abs(plant.x[10] + 2.0) < 1e-9, second
        assert abs(plant.x[11]) < 1e-10, second
    assert plant.t == pytest.approx(60.0)
    assert max(abs(v) for i, v in enumerate(plant.x) if i != 10) < 1e-12


@pytest.mark.parametrize(
    ("pitch", "roll", "yaw", "direction"),
    [(-0.05, 0.0, 0.0, (1, 0)), (0.0, 0.05, 0.0, (0, 1)), (-0.05, 0.0, math.pi / 2, (0, 1))],
)
def test_negative_pitch_accelerates_north_positive_roll_east(pitch, roll, yaw, direction):
    tilt = math.cos(pitch) * math.cos(roll)
    plant = in_air(theta=pitch, phi=roll, psi=yaw)
    pwm = (HOVER / tilt,) * 4  # vertical balance at the tilt
    horizontal = G * math.hypot(math.tan(pitch), math.tan(roll) / math.cos(pitch))
    plant.step(pwm, 1e-9)  # the motors take the command
    ax, ay, az = plant.acceleration()
    assert az == pytest.approx(0.0, abs=1e-6)
    assert (ax, ay) == pytest.approx(
        (direction[0] * horizontal, direction[1] * horizontal), rel=1e-3, abs=1e-6
    )
    run(plant, pwm, 1.0)
    vx, vy = plant.x[7], plant.x[9]
    assert (vx > 0.3, vy > 0.3) == (bool(direction[0]), bool(direction[1]))
    assert abs(vx if not direction[0] else vy) < 1e-6


def test_drag_terminal_velocity_under_a_constant_tilt():
    c, theta = 0.1, -0.1
    thrust = M * G / math.cos(theta)
    plant = in_air(AIR.replace(drag_n_per_mps=c), theta=theta)
    run(plant, (thrust / (4 * KT),) * 4, 30.0)  # 30 s = 15.7 drag time constants m/c
    assert plant.x[2] == theta  # no torque: the tilt holds exactly
    assert plant.x[7] == pytest.approx(thrust * math.sin(-theta) / c, rel=1e-6)
    assert plant.x[11] == pytest.approx(0.0, abs=1e-9)
    # the accelerometer sees the tilt once drag balances thrust: Rᵀ·(0, 0, −g)
    f = plant.specific_force_body()
    assert f == pytest.approx((G * math.sin(theta), 0.0, -G * math.cos(theta)), abs=1e-5)


def test_without_drag_the_accelerometer_cannot_see_the_tilt():
    plant = in_air(AIR.replace(drag_n_per_mps=0.0), theta=-0.1)
    for _ in range(5):
        run(plant, (HOVER / math.cos(0.1),) * 4, 1.0)
        fx, fy, fz = plant.specific_force_body()
        assert abs(fx) < 1e-12 and abs(fy) < 1e-12  # thrust only: along body z
        assert fz == pytest.approx(-G / math.cos(0.1))
    assert plant.x[7] > 4.0  # while the drone accelerates north


def test_drag_acts_on_the_air_relative_velocity():
    plant = in_air(AIR.replace(drag_n_per_mps=0.1))  # m/c = 1.9 s: 30 s settle it
    plant.wind_ned = (2.0, -1.0, 0.0)
    run(plant, (HOVER,) * 4, 30.0)
    assert (plant.x[7], plant.x[9]) == pytest.approx((2.0, -1.0), rel=1e-6)
    assert plant.x[10] == pytest.approx(-2.0, abs=1e-9)


def test_free_flight_read_outs_are_the_full_evaluation_bit_for_bit():
    # After a step whose contact check found nothing touching, the read-outs skip the
    # contact and ground terms; they must give exactly what the full evaluation gives.
    rng = random.Random(7)
    params = PlantParams(motor_tau_s=0.02)
    plant = Plant(params, contact=ContactModel([Plane(1.0, 0.0, 0.0, -10.0)]))
    plant.external_force_ned, plant.external_moment_body = (0.01, -0.02, 0.0), (0.0, 1e-4, 0.0)
    plant.wind_ned = (1.0, 0.5, 0.0)
    fast = 0
    for k in range(3000):
        base = 0.5 if k < 1500 else 0.2  # climb off the ground, then sink back onto it
        plant.step([base + rng.uniform(-0.02, 0.02) for _ in range(4)], DT)
        quick = plant.sensor_truth(), plant.acceleration(), plant.rotation()
        fast += plant._free_key is not None
        plant._free_key = plant._current = None  # force the full evaluation
        assert (plant.sensor_truth(), plant.acceleration(), plant.rotation()) == quick
    assert 500 < fast < 3000  # both paths were exercised


def test_specific_force_at_rest_is_minus_g():
    for plant in (Plant(), in_air()):  # resting on the gear; hovering at trim
        pwm = (HOVER,) * 4 if not plant.params.ground else (0.0,) * 4
        run(plant, pwm, 0.5)
        assert plant.specific_force_body() == pytest.approx((0.0, 0.0, -G), abs=1e-9)
        assert plant.acceleration() == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_external_force_and_moment_inputs():
    plant = in_air()
    plant.external_force_ned = (0.3, 0.0, -M * G)  # carries the weight, pushes north
    plant.external_moment_body = (0.0, 0.0, 1e-4)
    run(plant, (0, 0, 0, 0), 0.2)
    assert plant.x[11] == pytest.approx(0.0, abs=1e-12)
    assert plant.x[5] == pytest.approx(1e-4 / IZZ * 0.2, rel=1e-9)  # ψ̇ = Mz/Izz·t
    drag = plant.params.drag_n_per_mps
    assert plant.acceleration()[0] == pytest.approx((0.3 - drag * plant.x[7]) / M, rel=1e-9)


# -- rotation -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("axis", "pattern", "inertia", "gain"),
    [
        (0, (1, -1, -1, 1), IXX, ARM * KT),  # roll: left motors up, φ̈ = l·U2/Ixx
        (1, (1, 1, -1, -1), IYY, ARM * KT),  # pitch: front motors up, θ̈ = l·U3/Iyy
        (2, (1, -1, 1, -1), IZZ, KD),  # yaw: motors 1 and 3 up, ψ̈ = U4/Izz
    ],
)
def test_a_pwm_differential_gives_the_analytic_angular_acceleration(axis, pattern, inertia, gain):
    delta = 0.01
    plant = in_air()
    pwm = tuple(HOVER + delta * s for s in pattern)
    accel = gain * 4 * delta / inertia
    run(plant, pwm, 0.2)
    t = 0.2
    assert plant.x[2 * axis + 1] == pytest.approx(accel * t, rel=1e-9)
    assert plant.x[2 * axis] == pytest.approx(0.5 * accel * t * t, rel=1e-9)
    for other in {0, 1, 2} - {axis}:
        assert plant.x[2 * other] == 0.0 and plant.x[2 * other + 1] == 0.0


def _euler_equation(rates, torque, h_z):
    """Angular acceleration of a rigid body with internal rotor momentum (0, 0, h_z):
    I·ω̇ = τ − ω × (I·ω + h), at zero attitude where Euler rates are body rates."""
    inertia = np.diag([IXX, IYY, IZZ])
    w = np.array(rates)
    return np.linalg.solve(inertia, np.array(torque) - np.cross(w, inertia @ w + [0, 0, h_z]))


@MODELS
def test_body_gyroscopic_terms_are_eulers_equations(model):
    rates = (1.5, -2.0, 3.0)
    plant = in_air(AIR.replace(model=model), dphi=rates[0], dtheta=rates[1], dpsi=rates[2])
    d = rate_derivatives(plant, motor=(0, 0, 0, 0))
    a1, a3, a5 = (IYY - IZZ) / IXX, (IZZ - IXX) / IYY, (IXX - IYY) / IZZ
    assert d[0] == pytest.approx(a1 * rates[1] * rates[2], rel=1e-12)  # a1·θ̇ψ̇ (a1·q·r)
    assert d[1] == pytest.approx(a3 * rates[0] * rates[2], rel=1e-12)
    assert d[2] == pytest.approx(a5 * rates[0] * rates[1], rel=1e-12)
    assert d == pytest.approx(tuple(_euler_equation(rates, (0, 0, 0), 0.0)))


@MODELS
def test_rotor_gyroscopic_term_has_the_physical_direction(model):
    rates = (2.0, 0.5, 0.0)
    for motors in ((0.3, 0.2, 0.3, 0.2), (0.2, 0.3, 0.2, 0.3)):
        plant = in_air(AIR.replace(model=model), dphi=rates[0], dtheta=rates[1], dpsi=rates[2])
        omega_r = RAD_S_PER_PWM * (motors[0] - motors[1] + motors[2] - motors[3])
        d = rate_derivatives(plant, motor=motors)
        # rotors 1 and 3 spin about −z (eq. 3.9: their reaction yaws the body about +z)
        u4 = KD * (motors[0] - motors[1] + motors[2] - motors[3])
        expected = _euler_equation(rates, (0.0, 0.0, u4), -JR * omega_r)
        assert d == pytest.approx(tuple(expected), rel=1e-9)
        assert d[0] == pytest.approx(JR / IXX * rates[1] * omega_r)  # +a2·θ̇·Ωr
        assert d[1] == pytest.approx(-JR / IYY * rates[0] * omega_r)  # −a4·φ̇·Ωr, flips with Ωr
        plant.step(motors, DT)
        assert plant.omega_r() == pytest.approx(omega_r)  # signed: |·| is eq. 3.8


def test_the_thesis_rotation_conserves_its_energy_and_momentum_with_the_rotor_term():
    # eq. 3.5's form (Euler rates in Euler's equations) keeps its own invariants: a free spin
    # with a rotor imbalance changes ½ΣIω² (ω the Euler rates) only by the yaw torque's work
    # U4·Δψ. (It is not a rigid body away from level; see test_rigid.py.)
    motors = (0.35, 0.25, 0.35, 0.25)
    u4 = KD * 0.2
    thesis = AIR.replace(model="thesis")
    plant = in_air(thesis, z=-1000.0, dphi=3.0, dtheta=-2.0, dpsi=1.0)

    def energy(x):
        return 0.5 * (IXX * x[1] ** 2 + IYY * x[3] ** 2 + IZZ * x[5] ** 2)

    e0, psi0 = energy(plant.x), plant.x[4]
    run(plant, motors, 2.0)
    # (rates reach 44 rad/s: RK4 keeps it to ~1e-8; equal signs of the Jr terms in roll and
    # pitch, as eq. 3.5 prints them, would change it by ~20 %)
    assert energy(plant.x) - u4 * (plant.x[4] - psi0) == pytest.approx(e0, rel=1e-7)
    # and without the imbalance the body terms alone conserve |I·ω|² too
    plant = in_air(thesis, z=-1000.0, dphi=3.0, dtheta=-2.0, dpsi=5.0)

    def momentum(x):
        return (IXX * x[1]) ** 2 + (IYY * x[3]) ** 2 + (IZZ * x[5]) ** 2

    e0, l0 = energy(plant.x), momentum(plant.x)
    run(plant, (0, 0, 0, 0), 2.0)
    assert energy(plant.x) == pytest.approx(e0, rel=1e-9)
    assert momentum(plant.x) == pytest.approx(l0, rel=1e-9)
    assert abs(plant.x[1] - 3.0) > 0.1  # the rates did exchange


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi)
)  # fmt: skip
def test_rotation_matrix_is_orthonormal_and_eq_3_3(roll, pitch, yaw):
    plant = in_air(phi=roll, theta=pitch, psi=yaw)
    r = np.array(plant.rotation())
    assert r == pytest.approx(np.array(rotation_body_to_ned(roll, pitch, yaw)), abs=1e-15)
    assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


def test_rotation_stays_orthonormal_in_a_tumble_and_body_rates_match_it():
    rng = random.Random(5)
    plant = in_air(z=-500.0, dphi=4.0, dtheta=-3.0, dpsi=2.0)
    for _ in range(400):
        plant.step(tuple(rng.uniform(0.0, 1.0) for _ in range(4)), DT)
        r = np.array(plant.rotation())
        assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    # ω× = Rᵀ·Ṙ, Ṙ by central difference along the Euler rates
    x, eps = plant.x, 1e-6
    r_p = np.array(rotation_body_to_ned(x[0] + eps * x[1], x[2] + eps * x[3], x[4] + eps * x[5]))
    r_m = np.array(rotation_body_to_ned(x[0] - eps * x[1], x[2] - eps * x[3], x[4] - eps * x[5]))
    skew = np.array(plant.rotation()).T @ (r_p - r_m) / (2 * eps)
    assert plant.body_rates() == pytest.approx((skew[2, 1], skew[0, 2], skew[1, 0]), rel=1e-6)


def test_attitude_is_wrapped_and_truth_carries_the_state():
    plant = in_air(psi=7.0, phi=0.1, dphi=0.2, vx=1.0)
    assert plant.attitude() == pytest.approx((0.1, 0.0, 7.0 - 2 * math.pi))
    plant.step((HOVER,) * 4, DT)
    s = plant.truth()
    assert s.t_us == 1000
    assert s.pos == plant.position() and s.vel == plant.velocity()
    assert s.attitude == plant.attitude() and s.rates == plant.body_rates()
    assert s.acc == plant.acceleration()
    # TruthSample uses standard gravity 9.80665, the plant the thesis's 9.81
    assert s.specific_force_body() == pytest.approx(plant.specific_force_body(), abs=4e-3)


# -- motors -------------------------------------------------------------------------------------


def test_motor_lag_step_response():
    tau = 0.03
    plant = in_air(AIR.replace(motor_tau_s=tau, drag_n_per_mps=0.0), z=-100.0)
    u = 0.5
    for k in range(1, 151):
        plant.step((u,) * 4, DT)
        t = k * DT
        if k in (30, 60, 150):  # τ, 2τ, 5τ
            frac = 1 - math.exp(-t / tau)
            assert plant.motor_thrusts() == pytest.approx((KT * u * frac,) * 4, rel=1e-12)
            # ż = g·t − (4·kT·u/m)·(t − τ·(1 − e^(−t/τ)))
            vz = G * t - 4 * KT * u / M * (t - tau * frac)
            assert plant.x[11] == pytest.approx(vz, rel=1e-8)  # RK4 on e^(−t/τ): 4th order
    assert plant.rotor_speeds() == pytest.approx((RAD_S_PER_PWM * u,) * 4, rel=1e-2)
    instant = in_air()
    instant.step((u,) * 4, DT)
    assert instant.motor_thrusts() == (KT * u,) * 4  # τ = 0: the thesis


# -- battery ------------------------------------------------------------------------------------


def test_battery_open_circuit_voltage_follows_the_2s_lipo_chart():
    b = Battery()
    assert b.capacity_mah == 1100 and b.cells == 2  # two 550 mAh 2S packs in parallel
    assert b.voltage == pytest.approx(8.40)  # 2 × 4.20 V full
    assert b.open_circuit_voltage(0.5) == pytest.approx(2 * 3.84)
    assert b.open_circuit_voltage(0.0) == pytest.approx(2 * 3.27)
    socs = [i / 100 for i in range(101)]
    ocv = [b.open_circuit_voltage(s) for s in socs]
    assert all(a < c for a, c in itertools.pairwise(ocv))


def test_voltage_sags_under_load():
    light, heavy = Battery(soc=0.6), Battery(soc=0.6)
    ocv = light.open_circuit_voltage()
    light.draw(30.0, 1e-9)
    heavy.draw(150.0, 1e-9)
    assert heavy.voltage < light.voltage < ocv
    for b, power in ((light, 30.0), (heavy, 150.0)):
        assert b.voltage * b.current_a == pytest.approx(power)  # it delivered the power
        assert ocv - b.voltage == pytest.approx(b.current_a * b.r_ohm)
    # in the plant: more throttle, more current, lower voltage
    hover, climb = in_air(), in_air()
    hover.step((HOVER,) * 4, DT)
    climb.step((0.8,) * 4, DT)
    assert climb.battery.current_a > 2 * hover.battery.current_a
    assert climb.battery.voltage < hover.battery.voltage - 0.2


def test_hover_drains_the_pack_in_5_to_10_minutes():
    plant = in_air()
    socs = [plant.battery.soc]
    currents = []
    while plant.battery.soc > 0.0 and plant.t < 900.0:
        plant.step((HOVER,) * 4, 0.01)
        socs.append(plant.battery.soc)
        currents.append(plant.battery.current_a)
    assert 300.0 <= plant.t <= 600.0
    assert all(b < a for a, b in itertools.pairwise(socs[:-1]))  # strictly falling
    assert plant.battery.mah_drawn == pytest.approx(1100.0, rel=1e-3)
    assert currents[-1] > currents[0]  # constant power: more current as the voltage drops
    assert plant.x[10] == pytest.approx(-2.0, abs=1e-9)  # thrust is not voltage-dependent


# -- ground and landing gear --------------------------------------------------------------------


def _drift(a, b):
    return max(abs(u - v) for u, v in zip(a, b, strict=True))


def test_resting_on_the_ground_stays_still_for_10_s():
    plant = Plant()
    start = list(plant.x)
    assert plant.contact_state().on_ground and not plant.contact_state().in_contact
    depth = M * G / (4 * PlantParams().gear_stiffness_n_per_m)
    assert plant.contact_state().ground_penetration[:4] == pytest.approx((depth,) * 4)
    for _ in range(10):
        run(plant, (0, 0, 0, 0), 1.0)
        assert _drift(plant.x, start) < 1e-9
    assert plant.t == pytest.approx(10.0)
    # idle motors with a yaw differential: static friction holds it, no creep
    plant = Plant()
    run(plant, (0.1, 0.05, 0.1, 0.05), 5.0)
    at_5 = list(plant.x)
    run(plant, (0.1, 0.05, 0.1, 0.05), 5.0)
    assert abs(plant.x[4]) < 1e-3  # the gear's tangential springs give a little
    assert _drift(plant.x, at_5) < 1e-9


def test_ground_friction_holds_below_mu_n_and_slides_above():
    mu_n = PlantParams().gear_friction * M * G
    plant = Plant()
    plant.external_force_ned = (0.8 * mu_n, 0.0, 0.0)
    run(plant, (0, 0, 0, 0), 1.0)
    x_1 = plant.x[6]
    run(plant, (0, 0, 0, 0), 2.0)
    assert abs(x_1) < 1e-3 and abs(plant.x[6] - x_1) < 1e-9  # held: no creep
    plant = Plant(PlantParams(drag_n_per_mps=0.0))
    plant.external_force_ned = (1.5 * mu_n, 0.0, 0.0)
    run(plant, (0, 0, 0, 0), 1.0)
    # sliding: a = (F − μ·m·g)/m once the gear has taken the load (a few ms)
    assert plant.x[7] == pytest.approx(0.5 * mu_n / M * 1.0, rel=0.01)
    assert plant.contact_state().ground_force_ned[0] == pytest.approx(-mu_n, rel=1e-9)


def test_a_drop_from_half_a_metre_settles():
    rest = Plant.resting_on_ground(PlantParams())
    start = list(rest)
    start[10] -= 0.5
    plant = Plant(state=start)
    vz, depth = [], []
    for _ in range(3000):
        plant.step((0, 0, 0, 0), DT)
        vz.append(plant.x[11])
        depth.append(max(plant.contact_state().ground_penetration))
    assert all(math.isfinite(v) for v in plant.x)
    assert 0.002 < max(depth) < PlantParams().gear_height_m / 2  # the gear is never bottomed
    moving = [v for v in vz if abs(v) > 1e-3]
    bounces = sum(1 for a, b in itertools.pairwise(moving) if (a > 0) != (b > 0))
    assert 1 <= bounces <= 10
    assert _drift(plant.x, rest) < 1e-6  # back at the resting equilibrium
    impact = math.sqrt(2 * G * 0.5)
    assert max(-v for v in vz) < 0.5 * impact  # the first rebound keeps < 1/4 of the energy


def test_take_off_and_landing():
    p = PlantParams()
    plant = Plant(p)
    run(plant, (0.35,) * 4, 1.0)
    assert not plant.contact_state().on_ground and plant.x[10] < -0.5 and plant.x[11] < 0
    # come down slowly with some sideways speed, cut the motors once on the ground
    plant = Plant(p, state=[0, 0, 0, 0, 0, 0, 0, 0.3, 0, 0, -1.0, 0.5])
    touched = None
    for k in range(6000):
        on = plant.contact_state().on_ground
        if on and touched is None:
            touched = k
        plant.step((0.0,) * 4 if touched is not None else (0.98 * HOVER,) * 4, DT)
    assert touched is not None
    rest = Plant.resting_on_ground(p, x=plant.x[6])
    assert _drift(plant.x, rest) < 1e-6  # stopped by friction, level, at rest
    x_end = plant.x[6]
    run(plant, (0, 0, 0, 0), 2.0)
    assert plant.x[6] == x_end


def test_a_drone_on_its_back_meets_the_ground_with_its_bumpers():
    start = [math.pi, 0, 0, 0, 0, 0, 0, 0, 0, 0, -0.5, 0]
    plant = Plant(state=start)
    run(plant, (0, 0, 0, 0), 3.0)
    rho = PlantParams().bumper_radius_m
    assert plant.x[10] == pytest.approx(-rho, abs=2e-3)  # on the bumper spheres
    assert max(abs(plant.x[i]) for i in (1, 3, 5, 7, 9, 11)) < 1e-6


# -- integration ------------------------------------------------------------------------------


def test_fixed_step_rk4_matches_solve_ivp_on_a_manoeuvre():
    rng = random.Random(3)
    commands = [tuple(HOVER + rng.uniform(-0.06, 0.06) for _ in range(4)) for _ in range(100)]

    def pwm(t):
        return commands[min(round(t / DT) // 10, 99)]

    def factory():
        plant = in_air(AIR.replace(motor_tau_s=0.02), vx=1.0, dpsi=0.5)
        plant.wind_ned = (1.0, 0.5, 0.0)
        return plant

    plant = factory()
    rk4 = []
    for k in range(1000):
        plant.step(pwm(k * DT), DT)
        if (k + 1) % 100 == 0:
            rk4.append(list(plant.x))
    ref = simulate_reference(factory, pwm, 1.0, sample_dt=0.1)
    assert len(ref.t) == 11 and ref.t[-1] == pytest.approx(1.0)
    assert abs(plant.x[2]) > 0.05  # it did manoeuvre
    assert np.array(rk4) == pytest.approx(ref.x[1:], abs=1e-8)


class StubWall:
    """A minimal Hunt–Crossley wall X = x_wall against the four bumper spheres (thesis eq.
    3.10–3.28 restated): N = K·δ^n + D·δ̇ ≥ 0, smoothed Coulomb friction μ·N, moment about
    the CoG returned in the body frame."""

    BUMPERS = ((0.08, -0.08, 0.0), (0.08, 0.08, 0.0), (-0.08, 0.08, 0.0), (-0.08, -0.08, 0.0))

    def __init__(self, x_wall=10.0, K=1.8e4, D=3.0, n=2.0, mu=0.3, rho=0.04):
        self.x_wall, self.K, self.D, self.n, self.mu, self.rho = x_wall, K, D, n, mu, rho
        self.params = SimpleNamespace(K=K, D=D, n=n, bumper_radius=rho)
        self.calls = 0

    def wrench(self, pos, vel, rot, w):
        self.calls += 1
        if pos[0] + 0.12 + self.rho < self.x_wall:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False
        r = np.array(rot)
        omega = r @ np.array(w)
        force, moment, active = np.zeros(3), np.zeros(3), False
        for b in self.BUMPERS:
            arm = r @ np.array(b)
            depth = pos[0] + arm[0] + self.rho - self.x_wall
            if depth <= 0:
                continue
            active = True
            point = arm + np.array([self.rho - depth, 0.0, 0.0])
            v = np.array(vel) + np.cross(omega, point)
            normal = self.K * depth**self.n + self.D * v[0]
            if normal <= 0:
                continue
            tangential = np.array([0.0, v[1], v[2]])
            f = np.array([-normal, 0.0, 0.0]) - self.mu * normal * tangential / math.sqrt(
                tangential @ tangential + 1e-4
            )
            force += f
            moment += np.cross(point, f)
        if not active:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False
        return tuple(force), tuple(r.T @ moment), True


def _wall_depth(x, x_wall=10.0, rho=0.04):
    """Deepest penetration of a bumper sphere beyond the wall X = x_wall."""
    r = rotation_body_to_ned(x[0], x[2], x[4])
    return max(x[6] + r[0][0] * bx + r[0][1] * by + rho - x_wall for bx, by, _ in StubWall.BUMPERS)


def _impact_metrics(t, states):
    """Contact start time, duration (interpolated crossings of the deepest penetration),
    peak penetration (parabola through the top three samples), the X speed at the end and
    the CoG's X at the contact start."""
    depth = np.array([_wall_depth(x) for x in states])
    inside = np.nonzero(depth > 0)[0]
    i0, i1 = inside[0], inside[-1]
    f0 = -depth[i0 - 1] / (depth[i0] - depth[i0 - 1])
    start = t[i0 - 1] + (t[i0] - t[i0 - 1]) * f0
    x_start = states[i0 - 1][6] + (states[i0][6] - states[i0 - 1][6]) * f0
    end = t[i1] + (t[i1 + 1] - t[i1]) * depth[i1] / (depth[i1] - depth[i1 + 1])
    k = int(np.argmax(depth))
    a, b, c = depth[k - 1], depth[k], depth[k + 1]
    peak = b + (a - c) ** 2 / (8 * (2 * b - a - c))
    return start, end - start, peak, states[-1][7], x_start


def _impact(contact_factory, speed, yaw, seconds=0.3):
    def factory():
        return in_air(x=9.7, vx=speed, psi=yaw, params=PlantParams(ground=False))

    def with_contact():
        plant = factory()
        return Plant(plant.params, contact=contact_factory(), state=plant.x)

    plant = with_contact()
    t, states = [0.0], [list(plant.x)]
    for _ in range(round(seconds / DT)):
        plant.step((HOVER,) * 4, DT)
        t.append(plant.t)
        states.append(list(plant.x))
    ref = simulate_reference(with_contact, lambda _t: (HOVER,) * 4, seconds, sample_dt=1e-4)
    return plant, _impact_metrics(np.array(t), states), _impact_metrics(ref.t, ref.x)


@pytest.mark.parametrize(("speed", "yaw"), [(2.0, 0.2), (4.0, 0.0)])
def test_fixed_step_rk4_matches_solve_ivp_on_a_stub_impact(speed, yaw):
    plant, rk4, ref = _impact(StubWall, speed, yaw)
    start, duration, peak, rebound, _ = rk4
    assert start == pytest.approx(ref[0], abs=1e-5)
    assert duration == pytest.approx(ref[1], rel=0.02)
    assert peak == pytest.approx(ref[2], rel=0.02)
    assert rebound == pytest.approx(ref[3], rel=0.02)
    assert rebound < -0.2 * speed and 0.02 < duration < 0.1 and 0.005 < peak < 0.05
    assert plant.substeps_taken > plant.steps  # subdivided while in contact


def test_fixed_step_rk4_matches_solve_ivp_on_the_contact_model():
    def wall():
        return ContactModel([Plane(1.0, 0.0, 0.0, -10.0)], params="calibrated")

    plant, rk4, ref = _impact(wall, 3.0, 0.0)
    # head-on, one onset that the plant locates inside the tick: far better than 2 %
    assert rk4 == pytest.approx(ref, rel=1e-3)
    assert rk4[4] == pytest.approx(9.88, abs=1e-4)  # the thesis's contact start, 10 − 0.08 − 0.04
    assert plant.contact_state().bumpers == ()  # per-bumper details: none after the rebound


def test_substeps_only_while_in_contact():
    plant = Plant(AIR, contact=StubWall(), state=in_air(x=9.7, vx=2.0).x)
    counts = []
    for _ in range(300):
        before = plant.substeps_taken
        plant.step((HOVER,) * 4, DT)
        counts.append(plant.substeps_taken - before)
    assert counts[:80] == [1] * 80  # free flight: one RK4 step per tick
    assert max(counts) >= plant.substeps(DT) >= 2  # in contact
    assert counts[-50:] == [1] * 50  # after the rebound


@MODELS
def test_substeps_cover_the_friction_of_a_sticking_contact(model):
    wall = ContactModel([Plane(1.0, 0.0, 0.0, -10.0)], params="thesis")
    x = 10.0 - ARM - 0.04 + 0.03  # both front bumpers 3 cm into the wall, at rest

    def plant(vz, **changes):
        state = [0.0] * 6 + [x, 0.0, 0.0, 0.0, -2.0, vz]
        return Plant(AIR.replace(model=model, **changes), contact=wall, state=state)

    n = 1.8e4 * 0.03**2  # K·δ² = 16.2 N per bumper
    lever2 = (ARM + 0.01) ** 2 + ARM**2  # P_a: the motor centre moved onto the wall
    rate = 2 * (0.3 * n / 0.01) * (1 / M + lever2 / IXX)  # μ·N/v_slip on 1/m + r²/I_min
    assert rate == pytest.approx(38_715, rel=1e-4)
    assert plant(0.0).substeps(DT) == math.ceil(DT * rate / 1.0) == 39
    assert plant(0.0, friction_lambda_h=2.0).substeps(DT) == 20
    assert plant(0.0, max_substeps=16).substeps(DT) == 16
    # sliding down the wall at 1 m/s the friction's slope is μ·N/|v_t|: the normal force's
    # own rate sets the count (table 4.6 with the housing, λ ≈ 4700/s: 10 substeps)
    assert plant(1.0).substeps(DT) == 10


def test_contact_moment_is_a_torque_and_its_force_drives_translation():
    class Constant:
        def wrench(self, pos, vel, rot, w):
            return (0.2, 0.0, 0.0), (1e-3, 0.0, 0.0), True

    for model in ("rigid", "thesis"):
        plant = Plant(AIR.replace(model=model), contact=Constant(), state=in_air().x)
        d = rate_derivatives(plant, motor=(HOVER,) * 4)
        assert d[0] == pytest.approx(1e-3 / IXX)  # N·m / Ixx, not appendix B's l·mx/Ixx
        assert plant.acceleration()[0] == pytest.approx(0.2 / M)
    cs = plant.contact_state()
    assert cs.in_contact and cs.force_ned == (0.2, 0.0, 0.0) and cs.moment_body == (1e-3, 0, 0)


def test_a_contact_with_memory_is_committed_once_per_accepted_substep():
    class Recording(StubWall):
        variant = "thesis_listing"

        def __init__(self):
            super().__init__()
            self.commits = []

        def commit(self, dt, pos, vel, rot, w):
            self.commits.append((dt, pos[0]))

    wall = Recording()
    plant = Plant(AIR, contact=wall, state=in_air(x=9.7, vx=2.0).x)
    for _ in range(200):
        before = len(wall.commits)
        plant.step((HOVER,) * 4, DT)
        new = wall.commits[before:]
        assert sum(dt for dt, _ in new) == pytest.approx(DT, rel=1e-9)
        assert new[-1][1] == plant.x[6]  # committed at the accepted state
    assert len(wall.commits) > 200  # more than one per tick while in contact


def test_the_thesis_listing_variant_runs_in_the_plant():
    model = ContactModel([Plane(1.0, 0.0, 0.0, -10.0)], params="thesis", variant="thesis_listing")
    plant = Plant(AIR, contact=model, state=in_air(x=9.7, vx=2.0).x)
    run(plant, (HOVER,) * 4, 0.4)
    assert all(math.isfinite(v) for v in plant.x)
    assert plant.x[7] < 0.0  # it bounced back off the wall


def test_contact_state_reports_the_bumpers_in_contact():
    model = ContactModel([Plane(1.0, 0.0, 0.0, -10.0)], params="calibrated")
    plant = Plant(AIR, contact=model, state=in_air(x=9.7, vx=2.0).x)
    while not plant.contact_state().in_contact:
        assert plant.contact_state().bumpers == ()
        plant.step((HOVER,) * 4, DT)
    run(plant, (HOVER,) * 4, 0.005)
    cs = plant.contact_state()
    assert sorted(b.bumper for b in cs.bumpers) == [0, 1]  # the front bumpers, m1 and m2
    for b in cs.bumpers:
        assert b.penetration_m == pytest.approx(_wall_depth(plant.x), rel=1e-9)
    total = [sum(b.force_ned[i] for b in cs.bumpers) for i in range(3)]
    assert cs.force_ned == pytest.approx(total)
    assert cs.force_ned[0] < 0 and not cs.on_ground
