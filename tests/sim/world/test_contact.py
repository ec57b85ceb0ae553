"""Soft-impact contact model (thesis §3.3, appendix F): geometry, force law, variants, cost.

Dynamic checks use a small rigid-body integrator written here (RK4 on position, velocity,
a unit quaternion and the body rates with Euler's equations), not the plant, so the contact
model is tested on its own.
"""

from __future__ import annotations

import itertools
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from sim_bridge.world.contact import (
    BUMPERS_BODY,
    CONTACT_SETS,
    GROUND_PARAMS,
    HOUSING_PARAMS,
    Box,
    ContactModel,
    ContactParams,
    Ground,
    Plane,
)
from sim_bridge.world.environment import rotation_body_to_ned

MASS = 0.1913  # kg, appendix B
INERTIA = (4.190758e-4, 4.523956e-4, 8.304871e-4)  # table 3.1
RHO = 0.04
ELASTIC = ContactParams(D=0.0, mu_d=0.0)
LEVEL = rotation_body_to_ned(0.0, 0.0, 0.0)
WALL = Plane(1.0, 0.0, 0.0, -10.0)  # X = 10 m


# ---------------------------------------------------------------- test-side rigid body


def _quat_from_euler(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


def _rows(q):
    w, x, y, z = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _euler(rows):
    return (
        math.atan2(rows[2][1], rows[2][2]),
        -math.asin(max(-1.0, min(1.0, rows[2][0]))),
        math.atan2(rows[1][0], rows[0][0]),
    )


class Body:
    """A free rigid body (the drone's mass and inertia) pushed only by the contact model."""

    def __init__(self, model, pos, vel, att=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), g=0.0):
        self.model, self.g = model, g
        self.s = [*pos, *vel, *_quat_from_euler(*att), *omega]

    def deriv(self, s):
        pos, vel, q, w = s[0:3], s[3:6], s[6:10], s[10:13]
        n = math.sqrt(sum(c * c for c in q))
        q = [c / n for c in q]
        f, m, _ = self.model.wrench(pos, vel, _rows(q), w)
        ix, iy, iz = INERTIA
        p, qq, r = w
        qw, qx, qy, qz = q
        return [
            *vel,
            f[0] / MASS,
            f[1] / MASS,
            f[2] / MASS + self.g,
            0.5 * (-qx * p - qy * qq - qz * r),
            0.5 * (qw * p + qy * r - qz * qq),
            0.5 * (qw * qq + qz * p - qx * r),
            0.5 * (qw * r + qx * qq - qy * p),
            (m[0] - (iz - iy) * qq * r) / ix,
            (m[1] - (ix - iz) * r * p) / iy,
            (m[2] - (iy - ix) * p * qq) / iz,
        ]

    def step(self, h):
        s = self.s
        k1 = self.deriv(s)
        k2 = self.deriv([a + 0.5 * h * b for a, b in zip(s, k1, strict=True)])
        k3 = self.deriv([a + 0.5 * h * b for a, b in zip(s, k2, strict=True)])
        k4 = self.deriv([a + h * b for a, b in zip(s, k3, strict=True)])
        s = [
            a + h / 6 * (b + 2 * c + 2 * d + e)
            for a, b, c, d, e in zip(s, k1, k2, k3, k4, strict=True)
        ]
        n = math.sqrt(sum(c * c for c in s[6:10]))
        s[6:10] = [c / n for c in s[6:10]]
        self.s = s
        self.model.commit(h, self.pos, self.vel, self.rows, self.omega)

    pos = property(lambda self: tuple(self.s[0:3]))
    vel = property(lambda self: tuple(self.s[3:6]))
    rows = property(lambda self: _rows(self.s[6:10]))
    omega = property(lambda self: tuple(self.s[10:13]))
    attitude = property(lambda self: _euler(self.rows))

    def kinetic_energy(self):
        ix, iy, iz = INERTIA
        p, q, r = self.omega
        v2 = sum(c * c for c in self.vel)
        return 0.5 * MASS * v2 + 0.5 * (ix * p * p + iy * q * q + iz * r * r)

    def active(self):
        return self.model.wrench(self.pos, self.vel, self.rows, self.omega)[2]


def impact(model, speed, att=(0.0, 0.0, 0.0), h=2e-5, on_step=None):
    """Fly +X at ``speed`` into the wall at X = 10 from just out of reach; run until the
    drone has left contact. Returns the body and the contact duration."""
    body = Body(model, (0.0, 0.0, -2.0), (speed, 0.0, 0.0), att)
    # start with the leading bumper 0.1 mm short of the wall
    lead = max(sum(body.rows[0][k] * b[k] for k in range(3)) for b in BUMPERS_BODY)
    body.s[0] = 10.0 - lead - RHO - 1e-4
    t = t_in = 0.0
    touched = False
    while t < 1.0:
        body.step(h)
        t += h
        if on_step is not None:
            on_step(body)
        if body.active():
            if not touched:
                touched, t_in = True, t
        elif touched:
            return body, t - t_in
    raise AssertionError("the drone never left the wall")


def cor_1dof(speed, k, d, n=2.0, bumpers=2):
    """Independent reference: m·ẍ = −bumpers·max(K·δ^n + D·δ̇, 0), δ = x ≥ 0."""

    def rhs(_t, y):
        x, xd = y
        if x <= 0.0:
            return [xd, 0.0]
        return [xd, -bumpers * max(k * x**n + d * xd, 0.0) / MASS]

    def leave(_t, y):
        return y[0] + 1e-12

    leave.terminal, leave.direction = True, -1
    sol = solve_ivp(
        rhs, (0, 1), [1e-12, speed], events=leave, rtol=1e-10, atol=1e-13, max_step=1e-4
    )
    return -sol.y[1, -1] / speed


def _flat(items):
    """Nested tuples of numbers (a wrench, a list of points) as one flat list."""
    out = []
    for item in items:
        out.extend(_flat(item) if isinstance(item, (tuple, list)) else [float(item)])
    return out


# ---------------------------------------------------------------- parameters, construction


def test_test_integrator_uses_the_plant_rotation():
    rng = random.Random(1)
    for _ in range(50):
        att = tuple(rng.uniform(-1.5, 1.5) for _ in range(3))
        rows = _rows(_quat_from_euler(*att))
        assert _flat(rows) == pytest.approx(_flat(rotation_body_to_ned(*att)), abs=1e-12)
        assert _euler(rows) == pytest.approx(att, abs=1e-9)


def test_parameter_sets():
    t = CONTACT_SETS["thesis"]
    assert (t.K, t.D, t.n, t.mu_d, t.bumper_radius) == (1.8e4, 8.0, 2.0, 0.3, 0.04)  # table 4.6
    c = CONTACT_SETS["calibrated"]
    assert (c.K, c.n, c.mu_d) == (t.K, t.n, t.mu_d) and 0 < c.D < t.D
    assert ContactModel([WALL], "calibrated").params is c
    assert t.replace(D=3.0) == ContactParams(D=3.0)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ContactParams(K=-1.0),
        lambda: ContactParams(n=0.0),
        lambda: ContactParams(D=math.nan),
        lambda: ContactParams(mu_d="0.3"),
        lambda: Plane(0, 0, 0, 1),
        lambda: Box((0, 0, 0), (1, 0, 1)),
        lambda: ContactModel([WALL], "nonsense"),
        lambda: ContactModel([WALL], variant="matlab"),
        lambda: ContactModel(["wall"]),
    ],
)
def test_bad_input_raises_value_error(make):
    with pytest.raises(ValueError):
        make()


# ---------------------------------------------------------------- geometry


def test_contact_begins_at_9_88_m():
    model = ContactModel([WALL])
    assert not model.wrench((9.8799, 0.0, -2.0), (1.0, 0, 0), LEVEL, (0, 0, 0))[2]
    force, moment, active = model.wrench((9.8801, 0.0, -2.0), (0.0, 0, 0), LEVEL, (0, 0, 0))
    assert active
    # two front bumpers, δ = 1e-4 m each, no rate: N = 2·K·δ²
    assert force[0] == pytest.approx(-2 * 1.8e4 * 1e-8, rel=1e-6)
    assert moment == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
    # flying into it: the first step in contact starts at X = 9.88 within one step
    h, speed = 1e-4, 2.0
    body = Body(ContactModel([WALL]), (9.85, 0.0, -2.0), (speed, 0, 0))
    while not body.active():
        body.step(h)
    assert 9.88 <= body.pos[0] <= 9.88 + speed * h + 1e-12


def _rot_z_pi_about(point):
    """The half turn about the vertical through ``point``: X = x0 onto itself, sides swapped."""
    x0, y0, _ = point

    def pos(p):
        return (2 * x0 - p[0], 2 * y0 - p[1], p[2])

    def vec(v):
        return (-v[0], -v[1], v[2])

    def rows(r):
        return tuple(tuple(-c for c in r[i]) if i < 2 else tuple(r[i]) for i in range(3))

    return pos, vec, rows


@settings(max_examples=150, deadline=None)
@given(
    st.floats(0.0, 0.1),
    st.tuples(*[st.floats(-0.6, 0.6)] * 3),
    st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    st.tuples(*[st.floats(-5.0, 5.0)] * 3),
)
def test_plane_either_side(gap, att, vel, omega):
    """A drone at the wall and its image under a half turn that swaps the sides of the wall
    feel mirrored forces and the same body moment."""
    rows = rotation_body_to_ned(*att)
    pos = (10.0 - 0.05 - gap, 0.3, -2.0)
    tpos, tvec, trows = _rot_z_pi_about((10.0, 0.0, 0.0))
    for plane in (WALL, Plane(-2.0, 0.0, 0.0, 20.0)):  # the same wall, normal either way
        model = ContactModel([plane])
        f1, m1, a1 = model.wrench(pos, vel, rows, omega)
        f2, m2, a2 = model.wrench(tpos(pos), tvec(vel), trows(rows), omega)
        assert a1 == a2
        assert f2 == pytest.approx(tvec(f1), abs=1e-9)
        assert m2 == pytest.approx(m1, abs=1e-9)
        assert f1[0] <= 0 <= f2[0]  # each pushed back towards its own side


def _thesis_cases(plane, pos, rows, rho=RHO):
    """Eq. 3.14–3.21 transcribed: penetration vectors p_i and points P_ai of contacting bumpers
    (δ_CMi as the CoG's distance to the plane through the motor centre, as appendix F)."""
    n = (plane.nx, plane.ny, plane.nz)
    out = {}
    d_cp = abs(sum(n[j] * pos[j] for j in range(3)) + plane.d0)
    for i, b in enumerate(BUMPERS_BODY):
        arm = [sum(rows[j][k] * b[k] for k in range(3)) for j in range(3)]
        m = [pos[j] + arm[j] for j in range(3)]
        d_i = abs(sum(n[j] * m[j] for j in range(3)) + plane.d0)
        if d_i > rho:
            continue
        d_cm = abs(sum(n[j] * arm[j] for j in range(3)))
        gamma = math.acos(sum(n[j] * arm[j] for j in range(3)) / math.hypot(*arm))
        if d_cp > d_cm and gamma <= math.pi / 2:  # 3.18
            pa, pb = d_i, rho
        elif d_cp <= d_cm and gamma <= math.pi / 2:  # 3.19
            pa, pb = -d_i, rho
        elif d_cp <= d_cm:  # 3.20
            pa, pb = d_i, -rho
        else:  # 3.21
            pa, pb = -d_i, -rho
        out[i] = (
            tuple((pb - pa) * n[j] for j in range(3)),
            tuple(m[j] + pa * n[j] for j in range(3)),
        )
    return out


def test_four_cases_of_eq_3_18_to_3_21_are_the_penetration_on_the_cog_side():
    rng = random.Random(5)
    plane = Plane(1.0, 2.0, -2.0, 4.0)
    n = (plane.nx, plane.ny, plane.nz)
    counts = {"crossed": 0, "not crossed": 0, "+side": 0, "-side": 0, "deeper than 2ρ": 0}
    for _ in range(3000):
        side = rng.choice((-1.0, 1.0))
        s_c = side * rng.uniform(RHO + 1e-3, 0.15)  # CoG farther than ρ from the plane
        t = [rng.uniform(-1, 1) for _ in range(3)]
        tn = sum(t[j] * n[j] for j in range(3))
        # a point of the plane (−d0·n), off along the normal by s_c, slid along the plane
        pos = tuple((s_c - plane.d0) * n[j] + t[j] - tn * n[j] for j in range(3))
        assert plane.signed_distance(*pos) == pytest.approx(s_c, abs=1e-12)
        rows = rotation_body_to_ned(*(rng.uniform(-math.pi, math.pi) for _ in range(3)))
        cases = _thesis_cases(plane, pos, rows)
        found = ContactModel([plane]).contacts(pos, (0, 0, 0), rows, (0, 0, 0))
        found = {c.bumper: c for c in found}
        # eq. 3.14 detects |δ_i| ≤ ρ, so it loses a bumper whose centre is more than ρ beyond
        # the plane (deeper than 2ρ); the CoG-side penetration keeps pushing it out
        assert set(cases) <= set(found)
        assert all(found[i].penetration_m > 2 * RHO for i in set(found) - set(cases))
        counts["deeper than 2ρ"] += len(set(found) - set(cases))
        for i, (pen, point) in cases.items():
            c = found[i]
            depth = math.sqrt(sum(v * v for v in pen))
            assert c.penetration_m == pytest.approx(depth, abs=1e-12)
            assert c.point_ned == pytest.approx(point, abs=1e-12)
            # the penetration points into the plane, the normal out of it
            assert c.normal_ned == pytest.approx(tuple(-v / depth for v in pen), abs=1e-9)
            counts["crossed" if depth > RHO else "not crossed"] += 1
            counts["+side" if side > 0 else "-side"] += 1
    assert min(counts.values()) > 20, counts  # every case was exercised


def test_plane_scaling_and_sign_do_not_matter():
    state = ((9.9, 0.1, -2.0), (1.0, 0.5, 0.2), rotation_body_to_ned(0.2, -0.3, 0.4), (1, 2, 3))
    base = ContactModel([WALL]).wrench(*state)
    for plane in (Plane(3.0, 0, 0, -30.0), Plane(-0.5, 0, 0, 5.0)):
        assert _flat(ContactModel([plane]).wrench(*state)) == pytest.approx(_flat(base), abs=1e-12)


# ---------------------------------------------------------------- force law


def test_no_adhesive_pull():
    model = ContactModel([WALL])
    # slightly in, leaving fast: K·δ² + D·δ̇ < 0, clamped to no force but still in contact
    force, moment, active = model.wrench((9.8805, 0.0, -2.0), (-2.0, 0, 0), LEVEL, (0, 0, 0))
    assert active and force == (0.0, 0.0, 0.0) and moment == (0.0, 0.0, 0.0)
    worst = []

    def watch(body):
        for c in model.contacts(body.pos, body.vel, body.rows, body.omega):
            worst.append((c.normal_force_n, c.force_ned[0]))

    impact(model, 3.0, h=5e-5, on_step=watch)
    assert worst and min(n for n, _ in worst) >= 0.0 and max(fx for _, fx in worst) <= 0.0


def test_friction_direction_and_magnitude():
    model = ContactModel([WALL])
    pos = (9.89, 0.0, -2.0)  # both front bumpers 1 cm in
    n_total = 2 * 1.8e4 * 0.01**2  # K·δ² per bumper, no normal rate
    for vt in ((0.0, 1.0, 0.0), (0.0, 0.6, -0.8), (0.0, -3.0, 4.0)):
        speed = math.hypot(*vt)
        force, _, _ = model.wrench(pos, vt, LEVEL, (0, 0, 0))
        assert force[0] == pytest.approx(-n_total, rel=1e-12)
        mag = 0.3 * n_total * speed / math.sqrt(speed**2 + 0.01**2)
        assert (force[1], force[2]) == pytest.approx(
            (-mag * vt[1] / speed, -mag * vt[2] / speed), rel=1e-12
        )
        assert mag == pytest.approx(0.3 * n_total, rel=1e-4)
    # smooth through zero tangential speed: no force at rest, half-way to μN/√2 at v_slip
    assert model.wrench(pos, (0, 0, 0), LEVEL, (0, 0, 0))[0][1] == 0.0
    at_slip = model.wrench(pos, (0, 0.01, 0), LEVEL, (0, 0, 0))[0][1]
    assert at_slip == pytest.approx(-0.3 * n_total / math.sqrt(2), rel=1e-12)
    ys = [
        model.wrench(pos, (0, v, 0), LEVEL, (0, 0, 0))[0][1] for v in (-0.02, -0.005, 0.005, 0.02)
    ]
    assert ys[0] > ys[1] > 0 > ys[2] > ys[3]
    # sliding +Y along the wall, the friction at the front turns the nose left (negative yaw)
    _, moment, _ = model.wrench(pos, (0, 1.0, 0), LEVEL, (0, 0, 0))
    assert moment[2] == pytest.approx(0.11 * (-0.3 * n_total / math.sqrt(1 + 1e-4)), rel=1e-9)
    # the contact point's velocity includes ω × r: a yaw rate alone is opposed
    _, moment, _ = model.wrench(pos, (0, 0, 0), LEVEL, (0, 0, 2.0))
    assert moment[2] < 0.0


def test_damping_opposes_the_penetration_rate():
    model = ContactModel([WALL])
    pos = (9.89, 0.0, -2.0)
    spring = -2 * 1.8e4 * 0.01**2
    assert model.wrench(pos, (1.5, 0, 0), LEVEL, (0, 0, 0))[0][0] == pytest.approx(
        spring - 2 * 8 * 1.5
    )
    assert model.wrench(pos, (-0.1, 0, 0), LEVEL, (0, 0, 0))[0][0] == pytest.approx(
        spring + 2 * 8 * 0.1
    )
    # the rate comes from the bumper's velocity v + ω × r: a yaw rate r = 1 rad/s moves the
    # contact points (arms (0.11, ±0.08, 0)) at ω × arm = (∓0.08, 0.11, 0): m2 (+Y) leaves the
    # wall at 0.08 m/s, m1 (−Y) drives in at 0.08 m/s, both slide +Y at 0.11 m/s
    force, moment, _ = model.wrench(pos, (0, 0, 0), LEVEL, (0, 0, 1.0))
    n2 = 1.8e4 * 0.01**2 - 8 * 0.08
    n1 = 1.8e4 * 0.01**2 + 8 * 0.08
    slide = 0.3 * 0.11 / math.hypot(0.11, 0.01)
    assert force == pytest.approx((-(n1 + n2), -slide * (n1 + n2), 0.0), rel=1e-12)
    # M_z = Σ (x_i·F_y,i − y_i·F_x,i)
    assert moment[2] == pytest.approx(0.08 * (n2 - n1) - 0.11 * slide * (n1 + n2), rel=1e-12)


# ---------------------------------------------------------------- moments


def test_off_centre_hit_yaws_the_drone_square_to_the_wall():
    """Yawed 30°, only m1 (front-left) reaches the wall; pushed back on the left, the nose
    swings left: a negative yaw moment, yaw falls towards 0."""
    model = ContactModel([WALL], ContactParams(D=3.0, mu_d=0.0))
    yaw = math.radians(30)
    rows = rotation_body_to_ned(0.0, 0.0, yaw)
    arm = [sum(rows[j][k] * BUMPERS_BODY[0][k] for k in range(3)) for j in range(3)]
    pos = (10.0 - arm[0] - RHO + 0.005, 0.0, -2.0)
    found = model.contacts(pos, (0, 0, 0), rows, (0, 0, 0))
    assert [c.bumper for c in found] == [0]
    force, moment, _ = model.wrench(pos, (0, 0, 0), rows, (0, 0, 0))
    fx = -1.8e4 * 0.005**2
    assert force == pytest.approx((fx, 0.0, 0.0), rel=1e-9)
    # r × F about the CoG with r = (10 − X, arm_y, 0): M_z = −arm_y·F_x (NED = body here: level)
    assert moment == pytest.approx((0.0, 0.0, -arm[1] * fx), abs=1e-12)
    assert moment[2] < 0
    body, _ = impact(model, 2.0, att=(0.0, 0.0, yaw), h=5e-5)
    assert body.omega[2] < -1.0 and body.attitude[2] < yaw
    assert body.vel[0] < 0  # bounced


def test_single_bumper_on_the_ground_rolls_and_pitches_the_drone_level():
    """Rolled right and pitched up by 20°, only m3 (rear-right) touches the ground; pushed up,
    the drone rolls left and pitches down (both moments negative)."""
    model = ContactModel([Ground()])
    att = (math.radians(20), math.radians(20), 0.0)
    rows = rotation_body_to_ned(*att)
    lowest = max(sum(rows[2][k] * b[k] for k in range(3)) for b in BUMPERS_BODY)
    pos = (0.0, 0.0, -(lowest + RHO) + 0.002)
    assert [c.bumper for c in model.contacts(pos, (0, 0, 0), rows, (0, 0, 0))] == [2]
    force, moment, _ = model.wrench(pos, (0, 0, 0), rows, (0, 0, 0))
    k, n = GROUND_PARAMS.K, GROUND_PARAMS.n
    assert force == pytest.approx((0.0, 0.0, -k * 0.002**n), rel=1e-9)
    # the moment in the body frame: Rᵀ·(r × F) with r to the contact point on the ground
    arm = [sum(rows[j][k] * BUMPERS_BODY[2][k] for k in range(3)) for j in range(3)]
    r = (arm[0], arm[1], -pos[2])
    m_ned = (r[1] * force[2], -r[0] * force[2], 0.0)
    m_body = tuple(sum(rows[i][j] * m_ned[i] for i in range(3)) for j in range(3))
    assert moment == pytest.approx(m_body, abs=1e-12)
    assert moment[0] < 0 and moment[1] < 0
    body = Body(model, pos, (0, 0, 0.2), att, g=9.81)
    for _ in range(100):
        body.step(1e-4)
    p, q, _ = body.omega
    assert p < 0 and q < 0


# ---------------------------------------------------------------- boxes


def _probe(obstacle, centre, params=None):
    """A single sphere at the CoG, so the box geometry shows directly (the bumper's law
    alone: no housing contact past ρ)."""
    model = ContactModel(
        [obstacle], params or ContactParams(D=0.0, mu_d=0.0), bumpers=[(0, 0, 0)], housing=None
    )
    return model.contacts(centre, (0, 0, 0), LEVEL, (0, 0, 0))


def test_box_faces_edges_and_corners():
    column = Box((10.0, -1.0, -10.0), (11.0, 1.0, 0.0))
    a = 0.02
    cases = {
        "face -x": ((10.0 - a, 0.0, -5.0), (-1, 0, 0), RHO - a, (10.0, 0.0, -5.0)),
        "face +y": ((10.5, 1.0 + a, -5.0), (0, 1, 0), RHO - a, (10.5, 1.0, -5.0)),
        "face top": ((10.5, 0.0, -10.0 - a), (0, 0, -1), RHO - a, (10.5, 0.0, -10.0)),
        "edge": ((10.0 - a, 1.0 + a, -5.0), (-1, 1, 0), RHO - a * math.sqrt(2), (10.0, 1.0, -5.0)),
        "corner": (
            (10.0 - a, 1.0 + a, -10.0 - a),
            (-1, 1, -1),
            RHO - a * math.sqrt(3),
            (10.0, 1.0, -10.0),
        ),
        "inside": ((10.01, 0.0, -5.0), (-1, 0, 0), RHO + 0.01, (10.0, 0.0, -5.0)),
    }
    for name, (centre, normal, depth, point) in cases.items():
        (c,) = _probe(column, centre)
        unit = tuple(v / math.sqrt(sum(w * w for w in normal)) for v in normal)
        assert c.penetration_m == pytest.approx(depth, abs=1e-12), name
        assert c.normal_ned == pytest.approx(unit, abs=1e-12), name
        assert c.point_ned == pytest.approx(point, abs=1e-12), name
        assert c.force_ned == pytest.approx(tuple(1.8e4 * depth**2 * u for u in unit), rel=1e-9)
    # just out of reach of the edge
    assert _probe(column, (10.0 - 0.0283, 1.0 + 0.0283, -5.0)) == []
    # a face of a box is the plane: the same wrench for the whole drone
    state = ((9.9, 0.0, -5.0), (1.0, 0.3, 0.0), rotation_body_to_ned(0.1, -0.1, 0.2), (1, 0, 2))
    box = ContactModel([column]).wrench(*state)
    assert _flat(box) == pytest.approx(_flat(ContactModel([WALL]).wrench(*state)), abs=1e-12)


def test_drone_glancing_off_a_column_edge():
    column = Box((10.0, 0.0, -10.0), (11.0, 1.0, 0.0))
    model = ContactModel([column], ELASTIC)
    # m2 (front-right, y + 0.08) passes 2 cm outside the vertical edge at (10, 0): it first
    # touches the edge where the sphere meets it, normal (−cos 30°, −sin 30°, 0)
    body = Body(model, (9.85, -0.1, -5.0), (2.0, 0.0, 0.0))
    e0 = body.kinetic_energy()
    seen = []
    for _ in range(4000):
        body.step(5e-5)
        seen += [
            (c.bumper, c.normal_ned)
            for c in model.contacts(body.pos, body.vel, body.rows, body.omega)
        ]
    assert seen[0][0] == 1
    assert seen[0][1] == pytest.approx((-math.sqrt(3) / 2, -0.5, 0.0), abs=2e-3)
    # pushed off to −Y and yawed right-side-first, m3 then slides along the −Y face
    assert (2, (0.0, -1.0, 0.0)) in seen
    assert not body.active() and body.vel[1] < -0.1 and body.omega[2] < 0
    assert body.kinetic_energy() == pytest.approx(e0, rel=1e-2)


# ---------------------------------------------------------------- ground


def test_ground_contact_at_rest():
    model = ContactModel([Ground()])
    k, n = GROUND_PARAMS.K, GROUND_PARAMS.n
    rest = (MASS * 9.81 / (4 * k)) ** (1 / n)
    force, moment, active = model.wrench((0.0, 0.0, rest - RHO), (0, 0, 0), LEVEL, (0, 0, 0))
    assert active
    assert force == pytest.approx((0.0, 0.0, -MASS * 9.81), rel=1e-12, abs=1e-12)
    assert moment == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # one-sided: even a CoG below the surface is pushed up, unlike a Plane
    assert model.wrench((0.0, 0.0, 0.01), (0, 0, 0), LEVEL, (0, 0, 0))[0][2] < 0
    # dropped from 2 cm it settles on the rest penetration and stays
    body = Body(model, (0.0, 0.0, -RHO - 0.02), (0.0, 0.0, 0.0), g=9.81)
    for _ in range(1500):
        body.step(1e-3)
    assert body.pos[2] == pytest.approx(rest - RHO, abs=0.01 * rest)
    assert max(abs(v) for v in body.vel) < 1e-4
    # a yaw spin on the ground is braked by friction
    body = Body(model, (0.0, 0.0, rest - RHO), (0, 0, 0), omega=(0.0, 0.0, 3.0), g=9.81)
    for _ in range(200):
        body.step(1e-3)
    assert abs(body.omega[2]) < 0.1


# ---------------------------------------------------------------- impacts, CoR, energy


def test_elastic_impact_returns_and_conserves_energy():
    # the bumper law alone: at 3 m/s δ reaches 41.6 mm, past ρ, where the housing would act
    model = ContactModel([WALL], ELASTIC, housing=None)
    energy = []

    def watch(body):
        stored = sum(
            1.8e4 * c.penetration_m**3 / 3
            for c in model.contacts(body.pos, body.vel, body.rows, body.omega)
        )
        energy.append(body.kinetic_energy() + stored)

    body, duration = impact(model, 3.0, on_step=watch)
    assert -body.vel[0] / 3.0 == pytest.approx(1.0, abs=0.01)
    e0 = 0.5 * MASS * 9.0
    assert max(abs(e - e0) for e in energy) < 0.01 * e0
    assert 0.01 < duration < 0.2
    # off-centre (one bumper, the drone spins): energy still conserved, CoR in X below 1
    body, _ = impact(model, 3.0, att=(0.0, 0.0, math.radians(30)), h=5e-5)
    assert body.kinetic_energy() == pytest.approx(e0, rel=0.01)
    assert abs(body.omega[2]) > 1.0 and -body.vel[0] < 3.0


def test_cor_falls_monotonically_with_damping():
    cors = []
    for d in (0.0, 1.0, 2.0, 4.0, 8.0, 16.0):
        body, _ = impact(ContactModel([WALL], ContactParams(D=d), housing=None), 3.0, h=5e-5)
        cors.append(-body.vel[0] / 3.0)
    assert cors[0] == pytest.approx(1.0, abs=0.01)
    assert all(a > b for a, b in itertools.pairwise(cors)), cors
    assert cors[-1] > 0.0


@pytest.mark.parametrize(("d", "lo", "hi"), [(8.0, 0.17, 0.28), (3.0, 0.48, 0.60)])
def test_one_dof_cor_of_eq_3_22(d, lo, hi):
    """The issue's one-degree-of-freedom check: two bumpers head-on, 0.1913 kg, table 4.6
    (D = 8): CoR about 0.2–0.27 over 2–5 m/s; D ≈ 3: about 0.5–0.59. Measured 0.180, 0.218,
    0.246, 0.269 and 0.492, 0.535, 0.565, 0.587 at 2, 3, 4, 5 m/s. The bumper law alone, as
    eq. 3.22 (no housing contact past ρ)."""
    params = ContactParams(D=d)
    cors = []
    for v in (2.0, 3.0, 4.0, 5.0):
        body, _ = impact(ContactModel([WALL], params, housing=None), v, h=5e-5)
        cor = -body.vel[0] / v
        assert cor == pytest.approx(cor_1dof(v, 1.8e4, d), rel=0.01)
        assert body.omega == pytest.approx((0, 0, 0), abs=1e-9)
        cors.append(cor)
    assert lo < cors[0] < cors[-1] < hi
    assert cors == sorted(cors)  # the linear damper matters less at higher speed


# ---------------------------------------------------------------- housing contact past ρ


def _head_on(depth, speed=0.0, model=None):
    """Both front bumpers of a level drone ``depth`` into the wall X = 10, moving +X."""
    model = model or ContactModel([WALL], "thesis")
    pos = (10.0 - 0.08 - RHO + depth, 0.0, -2.0)
    return model, model.contacts(pos, (speed, 0.0, 0.0), LEVEL, (0.0, 0.0, 0.0))


def test_housing_contact_engages_past_the_bumper_radius_and_not_before():
    k_h, d_h = HOUSING_PARAMS.K, HOUSING_PARAMS.D
    assert (k_h, d_h, HOUSING_PARAMS.n) == (1.0e5, 20.0, 1.0)
    # 0.1 mm short of full compression: the bumper's law alone, K·δ² = 28.44 N per bumper
    model, cs = _head_on(RHO - 1e-4)
    assert [c.bumper for c in cs] == [0, 1]
    for c in cs:
        assert c.housing_force_n == 0.0
        assert c.normal_force_n == pytest.approx(1.8e4 * 0.0399**2, rel=1e-12)  # 28.656 N
    # 1 mm past it: the arm tip is 1 mm into the wall, K_h·1 mm = 100 N more per bumper
    _, cs = _head_on(RHO + 1e-3)
    for c in cs:
        assert c.housing_force_n == pytest.approx(100.0, rel=1e-9)
        assert c.normal_force_n == pytest.approx(1.8e4 * 0.041**2 + 100.0, rel=1e-9)
    force, moment, active = model.wrench(
        (10.0 - 0.08 - RHO + RHO + 1e-3, 0.0, -2.0), (0.0, 0.0, 0.0), LEVEL, (0.0, 0.0, 0.0)
    )
    assert active and force[0] == pytest.approx(-2 * (1.8e4 * 0.041**2 + 100.0), rel=1e-9)
    assert moment == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    # moving in at 2 m/s: both dampers act (D = 8 and D_h = 20), 1.8e4·δ² + 16 + 100 + 40
    _, cs = _head_on(RHO + 1e-3, speed=2.0)
    assert cs[0].housing_force_n == pytest.approx(100.0 + 2.0 * d_h, rel=1e-9)
    assert cs[0].normal_force_n == pytest.approx(1.8e4 * 0.041**2 + 16.0 + 140.0, rel=1e-9)
    # leaving fast: the housing's damper outweighs its spring and is clamped, never pulls
    _, cs = _head_on(RHO + 1e-3, speed=-6.0)
    assert cs[0].housing_force_n == 0.0
    # without a housing law the bumper's spring just keeps growing past ρ
    _, cs = _head_on(RHO + 1e-3, model=ContactModel([WALL], "thesis", housing=None))
    assert cs[0].housing_force_n == 0.0
    assert cs[0].normal_force_n == pytest.approx(1.8e4 * 0.041**2, rel=1e-12)
    with pytest.raises(ValueError, match="housing"):
        ContactModel([WALL], housing=3.0)


def test_touch_key_names_each_bumper_and_its_housing():
    # bit 2·(k·4 + i) for bumper i on obstacle k, the next bit for its housing contact
    model, _ = _head_on(0.01)
    pos = (10.0 - 0.08 - RHO + 0.01, 0.0, -2.0)
    assert model.touch_key(pos, LEVEL) == 0b0101  # m1 and m2, the front pair
    past = (pos[0] - 0.01 + RHO + 1e-3, 0.0, -2.0)
    assert model.touch_key(past, LEVEL) == 0b1111  # both past ρ: the housing touches too
    no_housing = ContactModel([WALL], "thesis", housing=None)
    assert no_housing.touch_key(past, LEVEL) == 0b0101
    # yawed 10° to the right, m1 (front-left) leads: only it touches 1 mm in
    yawed = rotation_body_to_ned(0.0, 0.0, math.radians(10.0))
    lead = 0.08 * (math.cos(math.radians(10.0)) + math.sin(math.radians(10.0))) + RHO
    assert model.touch_key((10.0 - lead + 1e-3, 0.0, -2.0), yawed) == 0b0001
    assert model.touch_key((9.0, 0.0, -2.0), LEVEL) == 0  # nothing within reach
    # a second obstacle, the ground at z = 0, touched by all four bumpers: bits 8, 10, 12, 14
    two = ContactModel([WALL, Ground(0.0)], "thesis")
    assert two.touch_key((5.0, 0.0, -RHO + 1e-3), LEVEL) == 0b0101_0101 << 8


def test_friction_slope_is_mu_n_over_the_slip_speed_while_sticking():
    _, cs = _head_on(0.01)
    n = 1.8e4 * 0.01**2  # K·δ² = 1.8 N per bumper
    for c in cs:
        assert c.normal_force_n == pytest.approx(n, rel=1e-12)
        assert c.friction_slope_n_s_per_m == pytest.approx(0.3 * n / 0.01, rel=1e-12)  # 54
    model = ContactModel([WALL], "thesis")
    pos = (10.0 - 0.08 - RHO + 0.01, 0.0, -2.0)
    sliding = model.contacts(pos, (0.0, 0.0, 1.0), LEVEL, (0.0, 0.0, 0.0))
    for c in sliding:  # sliding down the wall at 1 m/s: μ·N/√(1 + v_slip²)
        assert c.friction_slope_n_s_per_m == pytest.approx(0.3 * n / math.sqrt(1 + 1e-4))
    leaving = model.contacts(pos, (-6.0, 0.0, 0.0), LEVEL, (0.0, 0.0, 0.0))
    assert [c.friction_slope_n_s_per_m for c in leaving] == [0.0, 0.0]  # clamped: no force


def test_housing_stops_a_fast_impact_and_a_slow_one_never_reaches_it():
    """Elastic bumpers (D = 0), head-on: at 2 m/s they take 31.7 mm of their 40 mm and
    return the drone at full speed; at 5 m/s alone they would take 58.4 mm (eq. 3.22's
    energy balance: 2·K·δ³/3 = m·v²/2), with the housing the drone stops 3.2 mm past ρ and
    its damper takes 28 % of the energy (CoR 0.848)."""
    results = {}
    for v, housing in ((2.0, HOUSING_PARAMS), (5.0, HOUSING_PARAMS), (5.0, None)):
        model = ContactModel([WALL], ELASTIC, housing=housing)
        seen = [0.0, 0.0]

        def watch(body, model=model, seen=seen):
            for c in model.contacts(body.pos, body.vel, body.rows, body.omega):
                seen[0] = max(seen[0], c.penetration_m)
                seen[1] = max(seen[1], c.housing_force_n)

        body, _ = impact(model, v, h=1e-5, on_step=watch)
        results[v, housing is not None] = (*seen, -body.vel[0] / v)
    depth, housing_n, cor = results[2.0, True]
    assert depth == pytest.approx((3 * MASS * 4.0 / 4 / 1.8e4) ** (1 / 3), rel=1e-3)  # 31.7 mm
    assert housing_n == 0.0 and cor == pytest.approx(1.0, abs=1e-6)
    depth, housing_n, cor = results[5.0, False]
    assert depth == pytest.approx((3 * MASS * 25.0 / 4 / 1.8e4) ** (1 / 3), rel=1e-3)  # 58.4 mm
    assert housing_n == 0.0 and cor == pytest.approx(1.0, abs=1e-6)
    depth, housing_n, cor = results[5.0, True]
    assert depth == pytest.approx(0.0432, abs=2e-4)
    assert housing_n == pytest.approx(329.4, rel=0.01)
    assert cor == pytest.approx(0.848, abs=0.005)


# ---------------------------------------------------------------- thesis_listing variant


def _listing(**kw):
    return ContactModel([WALL], "thesis", variant="thesis_listing", **kw)


def test_listing_reproduces_a_hand_computed_step():
    model = _listing()
    dt = 1e-3
    vel = (1.0, 0.5, 0.0)  # |v_cog| = 1.118 m/s
    # step A: 5 mm in. Rate (0.005 − 0)/dt = 5 m/s > |v| → the previous rate (0); P_a jumps
    # from the zero vector (10 m > |v|) → no friction direction. Spring only: −K·δ² per bumper
    model.commit(dt, (9.885, 0.3, -2.0), vel, LEVEL)
    force, moment, active = model.wrench((9.885, 0.3, -2.0), vel, LEVEL, (0, 0, 0))
    assert active
    assert force == pytest.approx((-2 * 1.8e4 * 0.005**2, 0.0, 0.0), rel=1e-9, abs=1e-12)
    assert moment == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # step B: 6 mm in, moved 0.5 mm along Y. Rate 1 m/s (kept), friction along −Y of size
    # μd·|pen| = 0.3·0.006 per bumper, at P_a = (10, 0.3005 ± 0.08, −2), arm (0.114, ±0.08, 0)
    model.commit(dt, (9.886, 0.3005, -2.0), vel, LEVEL)
    force, moment, _ = model.wrench((9.886, 0.3005, -2.0), vel, LEVEL, (0, 0, 0))
    per_bumper = -(1.8e4 * 0.006**2 + 8.0 * 1.0)  # = −8.648 N
    friction = -0.3 * 0.006  # = −1.8 mN
    assert force == pytest.approx((2 * per_bumper, 2 * friction, 0.0), rel=1e-6)
    assert moment == pytest.approx((0.0, 0.0, 2 * 0.114 * friction), rel=1e-6, abs=1e-12)
    # the equations give the same normal force here (the finite difference equals the
    # velocity) but friction μd·N instead of μd·|pen|
    eq = ContactModel([WALL]).wrench((9.886, 0.3005, -2.0), vel, LEVEL, (0, 0, 0))[0]
    assert eq[0] == pytest.approx(2 * per_bumper, rel=1e-9)
    assert eq[1] == pytest.approx(-0.3 * 2 * -per_bumper * 0.5 / math.hypot(0.5, 0.01), rel=1e-9)


def test_listing_pulls_when_leaving_and_a_step_after():
    model = _listing()
    dt, vel = 1e-3, (-1.2, 0.0, 0.0)
    model.commit(dt, (9.8815, 0.3, -2.0), vel, LEVEL)  # 1.5 mm in (rate capped: 1.5 > 1.2)
    model.commit(dt, (9.8805, 0.3, -2.0), vel, LEVEL)  # 0.5 mm in, rate −1 m/s
    force = model.wrench((9.8805, 0.3, -2.0), vel, LEVEL, (0, 0, 0))[0]
    pull = 2 * (-1.8e4 * 0.0005**2 + 8.0 * 1.0)
    assert force[0] == pytest.approx(pull) and pull > 0  # towards the wall: no clamp
    assert ContactModel([WALL]).wrench((9.8805, 0.3, -2.0), vel, LEVEL, (0, 0, 0))[0][0] == 0.0
    model.commit(dt, (9.8795, 0.3, -2.0), vel, LEVEL)  # out: rate (0 − 0.0005)/dt = −0.5
    force, _, active = model.wrench((9.8795, 0.3, -2.0), vel, LEVEL, (0, 0, 0))
    assert active and force[0] == pytest.approx(2 * 8.0 * 0.5)
    model.commit(dt, (9.8783, 0.3, -2.0), vel, LEVEL)  # memory empties
    assert model.wrench((9.8783, 0.3, -2.0), vel, LEVEL, (0, 0, 0)) == (
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        False,
    )


def test_listing_damping_has_the_wrong_sign_from_the_other_side():
    """Approached from X > 10 (arms against the normal, γ > π/2) the listing flips the rate's
    sign: while the bumpers compress, the damper pushes the drone into the wall."""
    model = _listing()
    dt, vel = 1e-3, (-1.0, 0.0, 0.0)
    model.commit(dt, (10.115, 0.3, -2.0), vel, LEVEL)
    model.commit(dt, (10.114, 0.3, -2.0), vel, LEVEL)
    force = model.wrench((10.114, 0.3, -2.0), vel, LEVEL, (0, 0, 0))[0]
    assert force[0] == pytest.approx(2 * (1.8e4 * 0.006**2 - 8.0 * 1.0))
    assert force[0] < 0  # into the wall
    eq = ContactModel([WALL]).wrench((10.114, 0.3, -2.0), vel, LEVEL, (0, 0, 0))[0]
    assert eq[0] == pytest.approx(2 * (1.8e4 * 0.006**2 + 8.0 * 1.0))
    # a free drone hitting it at 2 m/s is thrown back far faster than it came
    model = _listing()
    body = Body(model, (10.12 + 1e-4, 0.0, -2.0), (-2.0, 0.0, 0.0))
    touched = False
    while not touched or body.active():
        body.step(1e-4)
        touched |= body.active()
    assert body.vel[0] > 2 * 2.0


def test_listing_rotation_mirrors_the_attitude():
    yaw = math.radians(30)
    rows_p, rows_m = rotation_body_to_ned(0, 0, yaw), rotation_body_to_ned(0, 0, -yaw)
    pos = (9.9, 0.3, -2.0)
    model = ContactModel([WALL])

    def points(m, rows):
        return _flat(c.point_ned for c in m.contacts(pos, (0, 0, 0), rows, (0, 0, 0)))

    assert points(_listing(), rows_p) == pytest.approx(points(model, rows_m), abs=1e-12)
    assert points(_listing(), rows_p) != pytest.approx(points(model, rows_p), abs=1e-3)
    plain = _listing(listing_rotation=False)
    assert points(plain, rows_p) == pytest.approx(points(model, rows_p), abs=1e-12)


def test_listing_arm_dropped_when_a_contact_coordinate_is_zero():
    """MATLAB's ``if p_a ~= [0;0;0]`` needs every component non-zero: at Y_CoG = 0.08 one
    contact point has Y = 0 and its moment is left out."""
    model = _listing()
    model.commit(1e-3, (9.89, 0.08, -2.0), (0, 0, 0), LEVEL)
    _, moment, _ = model.wrench((9.89, 0.08, -2.0), (0, 0, 0), LEVEL, (0, 0, 0))
    f = -1.8e4 * 0.01**2  # each bumper; only m2's (Y = 0.16) moment counts: −y·F_x
    assert moment == pytest.approx((0.0, 0.0, -0.08 * f), rel=1e-9)


def test_listing_catches_a_free_drone_and_ground_uses_the_equations():
    """Unclamped, the listing's damper pulls the bumpers back as they leave: a free drone at
    2 m/s rebounds at most 0.45 m/s and is then held against the wall (the equations' clamped
    model lets it go with CoR 0.18)."""
    model = _listing()
    body = Body(model, (9.88 - 1e-4, 0.0, -2.0), (2.0, 0.0, 0.0))
    fastest = 0.0
    for _ in range(3000):  # 0.3 s
        body.step(1e-4)
        fastest = max(fastest, -body.vel[0])
    assert body.active() and abs(body.vel[0]) < 0.1
    assert 0.1 < fastest / 2.0 < 0.3
    # the ground follows the equations' force law in both variants
    state = ((0.0, 0.0, -RHO + 0.002), (0.3, 0.0, 0.1), LEVEL, (0.0, 0.0, 0.0))
    a = ContactModel([Ground()], variant="thesis_listing").wrench(*state)
    assert a == ContactModel([Ground()]).wrench(*state)


# ---------------------------------------------------------------- broad phase, consistency, cost


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(9.0, 11.5), st.floats(-1.5, 1.5), st.floats(-0.3, 0.05)),
        min_size=1,
        max_size=30,
    ),
    st.tuples(*[st.floats(-1.0, 1.0)] * 3),
)
def test_broad_phase_cache_never_changes_the_result(path, att):
    obstacles = [WALL, Box((10.3, 0.5, -3.0), (10.6, 0.8, 0.0)), Ground()]
    cached = ContactModel(obstacles)
    rows = rotation_body_to_ned(*att)
    for pos in path:
        fresh = ContactModel(obstacles)
        state = (pos, (1.0, -0.5, 0.2), rows, (0.5, -1.0, 2.0))
        assert cached.wrench(*state) == fresh.wrench(*state)
        contacts = fresh.contacts(*state)
        force = [sum(c.force_ned[j] for c in contacts) for j in range(3)]
        assert fresh.wrench(*state)[0] == pytest.approx(force, abs=1e-9)
        assert all(c.normal_force_n >= 0.0 for c in contacts)


# The cost of a wrench far from and in contact with obstacles: bench/contact_wrench.py.
