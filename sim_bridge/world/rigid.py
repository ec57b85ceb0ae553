"""The rigid-body plant: Euler's equations for the body rates and a unit quaternion for
the attitude, the default model (``PlantParams.model = "rigid"``).

The thesis's plant (eq. 3.5, ``model="thesis"``, ``sim_bridge.world.plant.Plant``) puts the
Euler-angle rates where Euler's rotational equations have the body rates. Near hover the two
agree; away from it the thesis's form is not a rigid body: it does not conserve the kinetic
energy of a torque-free rotation, an elastic wall impact at a pitched and yawed attitude
gains energy, and at ±90° of pitch its kinematics are singular. This model integrates

    I·ω̇ = τ_motors + M − ω × (I·ω) − ω × h        h = (0, 0, −Jr·Ωr)  (rotor momentum)
    q̇ = ½·q ⊗ (0, ω)                              q body → NED, scalar first
    m·v̇ = m·g·e_z − U1·R(q)·e_z + F                (F: drag, ground, contact, external)

with ω = (p, q, r) the body rates, I = diag(Ixx, Iyy, Izz) and the same motor terms as the
thesis's model (U2–U4 at arm length, eq. 3.9; the signed Ωr of eq. 3.8 in the gyroscopic
term). Component by component the rotational equations are eq. 3.5's with (p, q, r) in place
of (φ̇, θ̇, ψ̇): ṗ = a1·q·r + a2·q·Ωr + b1·U2 + Mx/Ixx, q̇ = a3·p·r − a4·p·Ωr + b2·U3 + My/Iyy,
ṙ = a5·p·q + b3·U4 + Mz/Izz. Moments from outside (contact, ground, external) enter as body
torques directly; no rate kinematics are inverted, so nothing is singular.

The integration state is ``y = [X, Y, Z, vx, vy, vz, qw, qx, qy, qz, p, q, r]``; R is built
from q scaled by 2/|q|², so it is a rotation at every RK4 stage, and q is renormalised after
every accepted (sub)step. ``x`` stays the 12-value view of eq. 3.4 (φ, φ̇, θ, θ̇, ψ, ψ̇, X, Ẋ, Y,
Ẏ, Z, Ż) that readers of either model use: ZYX angles from R (φ, ψ in (−π, π], θ in
[−π/2, π/2]), Euler rates from the body rates (cos θ kept off zero at gimbal lock, where only
this view, never the state, degenerates). Assigning ``x`` sets the state from such a view.
Everything else (motors, battery, drag, ground and its friction anchors, contact models and
their memory, substeps, onset bisection, sleeping on the ground) is the plant's, as
documented in ``sim_bridge.world.plant``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sim_bridge.world.environment import World
from sim_bridge.world.plant import _NO_CONTACT, _SLEEP_EPS, MODEL_CLASSES, Plant, Vec3
from sim_bridge.world.truth import TruthSample

__all__ = ["RigidPlant", "euler_to_quaternion", "quaternion_to_euler"]


def euler_to_quaternion(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """The unit quaternion (w, x, y, z) of ZYX angles: q = qz(ψ)·qy(θ)·qx(φ)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _rows(qw: float, qx: float, qy: float, qz: float) -> tuple[float, ...]:
    """R (body → NED) of a quaternion of any nonzero norm, entries row by row."""
    s = 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
    xx, yy, zz = s * qx * qx, s * qy * qy, s * qz * qz
    xy, xz, yz = s * qx * qy, s * qx * qz, s * qy * qz
    wx, wy, wz = s * qw * qx, s * qw * qy, s * qw * qz
    return (
        1.0 - yy - zz, xy - wz, xz + wy,
        xy + wz, 1.0 - xx - zz, yz - wx,
        xz - wy, yz + wx, 1.0 - xx - yy,
    )  # fmt: skip


def quaternion_to_euler(qw: float, qx: float, qy: float, qz: float) -> Vec3:
    """ZYX angles (φ, θ, ψ) of a quaternion (rad)."""
    r = _rows(qw, qx, qy, qz)
    return _angles(r)


def _angles(r: Sequence[float]) -> Vec3:
    s = -r[6]
    theta = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    return (math.atan2(r[7], r[8]), theta, math.atan2(r[3], r[0]))


class RigidPlant(Plant):
    """The plant with rigid-body rotation (module docstring). Built by ``Plant(params, ...)``
    when ``params.model`` is ``"rigid"``; its interface is the plant's."""

    # -- the state and its Euler view --------------------------------------------------------

    @property
    def x(self) -> list[float]:  # type: ignore[override]
        """The eq. 3.4 view of the state (module docstring); a new list on every change."""
        view = self._view
        if view is None:
            view = self._view = _euler_view(self._y)
        return view

    @x.setter
    def x(self, state: Sequence[float]) -> None:
        ph, dph, th, dth, ps, dps, X, vx, Y, vy, Z, vz = (float(v) for v in state)
        sphi, cphi = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        self._y = [
            X, Y, Z, vx, vy, vz, *euler_to_quaternion(ph, th, ps),
            dph - sth * dps, cphi * dth + sphi * cth * dps, -sphi * dth + cphi * cth * dps,
        ]  # fmt: skip
        self._view = None
        self._current = None

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        """The attitude, body → NED, (w, x, y, z)."""
        y = self._y
        return (y[6], y[7], y[8], y[9])

    @property
    def state(self) -> list[float]:
        """A copy of the integration state [X, Y, Z, vx, vy, vz, qw, qx, qy, qz, p, q, r]."""
        return list(self._y)

    def set_state(self, y: Sequence[float]) -> None:
        """Set the integration state (13 values as ``state``; q is normalised)."""
        if len(y) != 13:
            raise ValueError(f"rigid plant state: expected 13 values, got {len(y)}")
        y = [float(v) for v in y]
        n = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
        if not n > 0.0:
            raise ValueError("rigid plant state: the quaternion is zero")
        y[6:10] = [v / n for v in y[6:10]]
        self._y = y
        self._view = None
        self._current = None
        self._free_key = None

    # -- the equations -----------------------------------------------------------------------

    def _deriv(
        self, s: tuple[float, ...], y: Sequence[float], details: bool = False, free: bool = False
    ):
        """dy/dt at ``y`` with input terms ``s`` (``Plant._u_terms``), every force included
        (``free``: a state known to touch nothing, the external inputs only), and whether
        the contact model and the ground act (the last two entries); with ``details`` also
        (contact force, moment, ground force, moment, penetrations) and R's entries."""
        X, Y, Z, vx, vy, vz, qw, qx, qy, qz, wp, wq, wr = y
        a1, _, a3, _, a5, _, _, _, im, _, g = self._c
        t, kp, kq, kr, g2, g4 = s
        p = self.params
        r = _rows(qw, qx, qy, qz)
        if not free and (self.contact is not None or (p.ground and Z + self._reach > p.ground_z_m)):
            fx, fy, fz, mx, my, mz, obs, gnd, info = self._wrench(
                X, Y, Z, vx, vy, vz, r, wp, wq, wr, details
            )
        else:
            fx, fy, fz = self.external_force_ned
            mx, my, mz = self.external_moment_body
            obs = gnd = False
            info = _NO_CONTACT
        wx, wy, wz = self.wind_ned
        drag = p.drag_n_per_mps
        d = [
            vx,
            vy,
            vz,
            -t * r[2] + (fx - drag * (vx - wx)) * im,
            -t * r[5] + (fy - drag * (vy - wy)) * im,
            g - t * r[8] + (fz - drag * (vz - wz)) * im,
            0.5 * (-qx * wp - qy * wq - qz * wr),
            0.5 * (qw * wp + qy * wr - qz * wq),
            0.5 * (qw * wq - qx * wr + qz * wp),
            0.5 * (qw * wr + qx * wq - qy * wp),
            a1 * wq * wr + g2 * wq + kp + mx / p.ixx,
            a3 * wp * wr - g4 * wp + kq + my / p.iyy,
            a5 * wp * wq + kr + mz / p.izz,
            obs,
            gnd,
        ]
        if details:
            return d, info, r
        return d

    def _rk4(self, f, y: list[float], s1, s2, s4, h: float):
        """One classic RK4 step of ``h`` with derivative ``f(s, y)`` (13 state values; any
        extra entries f returns, the contact flags, are or-ed together); q renormalised."""
        hh = 0.5 * h
        k1 = f(s1, y)
        k2 = f(s2, [a + hh * b for a, b in zip(y, k1[:13], strict=True)])
        k3 = f(s2, [a + hh * b for a, b in zip(y, k2[:13], strict=True)])
        k4 = f(s4, [a + h * b for a, b in zip(y, k3[:13], strict=True)])
        h6 = h / 6.0
        out = [
            a + h6 * (b1 + 2.0 * (b2 + b3) + b4)
            for a, b1, b2, b3, b4 in zip(y, k1[:13], k2[:13], k3[:13], k4[:13], strict=True)
        ]
        qw, qx, qy, qz = out[6:10]
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        out[6], out[7], out[8], out[9] = qw * n, qx * n, qy * n, qz * n
        if len(k1) > 13:
            flags = (
                k1[13] or k2[13] or k3[13] or k4[13],
                k1[14] or k2[14] or k3[14] or k4[14],
            )
            return out, flags
        return out, None

    # -- stepping ----------------------------------------------------------------------------

    def _setup(self) -> None:
        p = self.params
        self._inv_i = (1.0 / p.ixx, 1.0 / p.iyy, 1.0 / p.izz)

    def step(self, pwm: Sequence[float], dt: float) -> None:
        """Advance ``dt`` seconds with the four motor PWM ratios (each in [0, 1]) held."""
        u = self._check_command(pwm, dt)
        if self._asleep:
            if u == self._u and self._sleep_key == [
                self._y, self.wind_ned, self.external_force_ned, self.external_moment_body,
            ]:  # fmt: skip
                self.t += dt
                self.steps += 1
                self.battery.draw(self._power(), dt)
                return
            self._asleep = False
        self._current = None
        self._free_key = None
        self._view = None
        y0 = self._y
        p = self.params
        if p.integrator != "rk4" and self.t >= p.integrator_from_s:
            self._step_ivp(u, dt)
        elif self._active:
            self._advance_contact(u, dt, self.substeps(dt, self._obstacle))
        else:
            y1, m1 = self._free_rk4(y0, self._m, u, dt)
            # _touching's and _accept_free's common case (in the air, no contact model, no
            # memory to commit) without the calls
            if (p.ground and y1[2] + self._reach > p.ground_z_m) or self.contact is not None:
                touching = self._touching(y1)
            else:
                touching = False
            if touching:
                self._enter_contact(u, dt)
            elif self._commit is not None:
                self._accept_free(y1, m1, dt)
                self._free_key = y1  # the state is replaced, never edited in place
            else:
                self._y = y1
                self._m = m1
                self.t += dt
                self._active = False
                self.substeps_taken += 1
                self._free_key = y1
        if self._active and (self._memoryless or not self._obstacle):
            y1 = self._y
            if max(abs(a - b) for a, b in zip(y0, y1, strict=True)) < _SLEEP_EPS:
                self._asleep = True
                self._sleep_key = [
                    list(y1), self.wind_ned, self.external_force_ned, self.external_moment_body,
                ]  # fmt: skip
        self._u = u
        self.steps += 1
        mm = self._m  # _power() written out
        power = p.avionics_power_w + self._p_full * (
            mm[0] ** 1.5 + mm[1] ** 1.5 + mm[2] ** 1.5 + mm[3] ** 1.5
        )
        self.battery.draw(power, dt)

    def _free_rk4(self, y: list[float], m0: list[float], u: tuple[float, ...], h: float):
        """One RK4 step of ``h`` where nothing touches (``_rk4`` on ``_deriv_free`` written
        out: at 1 kHz per drone the calls cost more than the arithmetic): the end state and
        motor state."""
        if self.params.motor_tau_s > 0.0:
            s1, s2, s4, m_end = self._motor_inputs(u, m0, h)
        else:
            s1 = s2 = s4 = self._u_terms(u)
            m_end = list(u)
        c = self._c
        a1, a3, a5, im, cdm, g = c[0], c[2], c[4], c[8], c[9], c[10]
        iix, iiy, iiz = self._inv_i
        fx, fy, fz = self.external_force_ned
        mx, my, mz = self.external_moment_body
        wx, wy, wz = self.wind_ned
        drag = self.params.drag_n_per_mps
        ax0 = (fx + drag * wx) * im
        ay0 = (fy + drag * wy) * im
        az0 = g + (fz + drag * wz) * im
        amx, amy, amz = mx * iix, my * iiy, mz * iiz

        X, Y, Z, vx, vy, vz, qw, qx, qy, qz, wp, wq, wr = y
        hh = 0.5 * h
        # _deriv_free's stages written out (no calls): A at y, B and C at the midpoint, D at
        # the end
        # A
        t, kp, kq, kr, g2, g4 = s1
        tn = t * 2.0 / (qw * qw + qx * qx + qy * qy + qz * qz)
        A0 = ax0 - tn * (qx * qz + qw * qy) - cdm * vx
        A1 = ay0 - tn * (qy * qz - qw * qx) - cdm * vy
        A2 = az0 - t + tn * (qx * qx + qy * qy) - cdm * vz
        A3 = 0.5 * (-qx * wp - qy * wq - qz * wr)
        A4 = 0.5 * (qw * wp + qy * wr - qz * wq)
        A5 = 0.5 * (qw * wq - qx * wr + qz * wp)
        A6 = 0.5 * (qw * wr + qx * wq - qy * wp)
        A7 = a1 * wq * wr + g2 * wq + kp + amx
        A8 = a3 * wp * wr - g4 * wp + kq + amy
        A9 = a5 * wp * wq + kr + amz
        bvx = vx + hh * A0
        bvy = vy + hh * A1
        bvz = vz + hh * A2
        bqw = qw + hh * A3
        bqx = qx + hh * A4
        bqy = qy + hh * A5
        bqz = qz + hh * A6
        bwp = wp + hh * A7
        bwq = wq + hh * A8
        bwr = wr + hh * A9
        # B
        t, kp, kq, kr, g2, g4 = s2
        tn = t * 2.0 / (bqw * bqw + bqx * bqx + bqy * bqy + bqz * bqz)
        B0 = ax0 - tn * (bqx * bqz + bqw * bqy) - cdm * bvx
        B1 = ay0 - tn * (bqy * bqz - bqw * bqx) - cdm * bvy
        B2 = az0 - t + tn * (bqx * bqx + bqy * bqy) - cdm * bvz
        B3 = 0.5 * (-bqx * bwp - bqy * bwq - bqz * bwr)
        B4 = 0.5 * (bqw * bwp + bqy * bwr - bqz * bwq)
        B5 = 0.5 * (bqw * bwq - bqx * bwr + bqz * bwp)
        B6 = 0.5 * (bqw * bwr + bqx * bwq - bqy * bwp)
        B7 = a1 * bwq * bwr + g2 * bwq + kp + amx
        B8 = a3 * bwp * bwr - g4 * bwp + kq + amy
        B9 = a5 * bwp * bwq + kr + amz
        cvx = vx + hh * B0
        cvy = vy + hh * B1
        cvz = vz + hh * B2
        cqw = qw + hh * B3
        cqx = qx + hh * B4
        cqy = qy + hh * B5
        cqz = qz + hh * B6
        cwp = wp + hh * B7
        cwq = wq + hh * B8
        cwr = wr + hh * B9
        # C
        t, kp, kq, kr, g2, g4 = s2
        tn = t * 2.0 / (cqw * cqw + cqx * cqx + cqy * cqy + cqz * cqz)
        C0 = ax0 - tn * (cqx * cqz + cqw * cqy) - cdm * cvx
        C1 = ay0 - tn * (cqy * cqz - cqw * cqx) - cdm * cvy
        C2 = az0 - t + tn * (cqx * cqx + cqy * cqy) - cdm * cvz
        C3 = 0.5 * (-cqx * cwp - cqy * cwq - cqz * cwr)
        C4 = 0.5 * (cqw * cwp + cqy * cwr - cqz * cwq)
        C5 = 0.5 * (cqw * cwq - cqx * cwr + cqz * cwp)
        C6 = 0.5 * (cqw * cwr + cqx * cwq - cqy * cwp)
        C7 = a1 * cwq * cwr + g2 * cwq + kp + amx
        C8 = a3 * cwp * cwr - g4 * cwp + kq + amy
        C9 = a5 * cwp * cwq + kr + amz
        dvx = vx + h * C0
        dvy = vy + h * C1
        dvz = vz + h * C2
        dqw = qw + h * C3
        dqx = qx + h * C4
        dqy = qy + h * C5
        dqz = qz + h * C6
        dwp = wp + h * C7
        dwq = wq + h * C8
        dwr = wr + h * C9
        # D
        t, kp, kq, kr, g2, g4 = s4
        tn = t * 2.0 / (dqw * dqw + dqx * dqx + dqy * dqy + dqz * dqz)
        D0 = ax0 - tn * (dqx * dqz + dqw * dqy) - cdm * dvx
        D1 = ay0 - tn * (dqy * dqz - dqw * dqx) - cdm * dvy
        D2 = az0 - t + tn * (dqx * dqx + dqy * dqy) - cdm * dvz
        D3 = 0.5 * (-dqx * dwp - dqy * dwq - dqz * dwr)
        D4 = 0.5 * (dqw * dwp + dqy * dwr - dqz * dwq)
        D5 = 0.5 * (dqw * dwq - dqx * dwr + dqz * dwp)
        D6 = 0.5 * (dqw * dwr + dqx * dwq - dqy * dwp)
        D7 = a1 * dwq * dwr + g2 * dwq + kp + amx
        D8 = a3 * dwp * dwr - g4 * dwp + kq + amy
        D9 = a5 * dwp * dwq + kr + amz
        h6 = h / 6.0
        qw1 = qw + h6 * (A3 + 2.0 * (B3 + C3) + D3)
        qx1 = qx + h6 * (A4 + 2.0 * (B4 + C4) + D4)
        qy1 = qy + h6 * (A5 + 2.0 * (B5 + C5) + D5)
        qz1 = qz + h6 * (A6 + 2.0 * (B6 + C6) + D6)
        n = 1.0 / math.sqrt(qw1 * qw1 + qx1 * qx1 + qy1 * qy1 + qz1 * qz1)
        y1 = [
            X + h6 * (vx + 2.0 * (bvx + cvx) + dvx),
            Y + h6 * (vy + 2.0 * (bvy + cvy) + dvy),
            Z + h6 * (vz + 2.0 * (bvz + cvz) + dvz),
            vx + h6 * (A0 + 2.0 * (B0 + C0) + D0),
            vy + h6 * (A1 + 2.0 * (B1 + C1) + D1),
            vz + h6 * (A2 + 2.0 * (B2 + C2) + D2),
            qw1 * n,
            qx1 * n,
            qy1 * n,
            qz1 * n,
            wp + h6 * (A7 + 2.0 * (B7 + C7) + D7),
            wq + h6 * (A8 + 2.0 * (B8 + C8) + D8),
            wr + h6 * (A9 + 2.0 * (B9 + C9) + D9),
        ]
        self._end_terms = s4
        return y1, m_end

    def _touching(self, y: Sequence[float]) -> bool:  # type: ignore[override]
        p = self.params
        Z = y[2]
        ground = p.ground and Z + self._reach > p.ground_z_m
        contact = self.contact
        if not ground and contact is None:
            return False
        r = _rows(y[6], y[7], y[8], y[9])
        if ground:
            r20, r21, r22 = r[6], r[7], r[8]
            depth0 = Z - p.ground_z_m
            for bx, by, bz, ez in self._points:
                if depth0 + r20 * bx + r21 * by + r22 * bz + ez > 0.0:
                    return True
        if contact is not None and (self._may_touch is None or self._may_touch(y[0], y[1], Z)):
            rows = (r[0:3], r[3:6], r[6:9])
            w = (y[10], y[11], y[12])
            return contact.wrench((y[0], y[1], Z), (y[3], y[4], y[5]), rows, w)[2]
        return False

    def _accept_free(self, y1: list[float], m1: list[float], dt: float) -> None:  # type: ignore[override]
        if self._commit is not None:
            self._commit_at(y1, dt)
        self._y = y1
        self._m = m1
        self.t += dt
        self._active = False
        self.substeps_taken += 1

    def _commit_at(self, y: Sequence[float], h: float) -> None:
        r = _rows(y[6], y[7], y[8], y[9])
        self._commit(h, (y[0], y[1], y[2]), (y[3], y[4], y[5]), (r[0:3], r[3:6], r[6:9]),
                     (y[10], y[11], y[12]))  # fmt: skip

    def _contact_rk4(self, u: tuple[float, ...], y: list[float], m: list[float], h: float):
        s1, s2, s4, m_end = self._motor_inputs(u, m, h)
        y1, (obs, gnd) = self._rk4(self._deriv, y, s1, s2, s4, h)
        return y1, m_end, obs, gnd

    def _put_state(self, y: list[float]) -> None:
        self._y = y

    def _pose(self, y: Sequence[float]) -> tuple[Vec3, Vec3, Any, Vec3]:
        r = _rows(y[6], y[7], y[8], y[9])
        rows = (r[0:3], r[3:6], r[6:9])
        return (y[0], y[1], y[2]), (y[3], y[4], y[5]), rows, (y[10], y[11], y[12])

    def _after_substep(self, y: Sequence[float], h: float) -> None:  # type: ignore[override]
        p = self.params
        if p.ground and y[2] + self._reach > p.ground_z_m:
            self._update_anchors(y)
        if self._commit is not None:
            self._commit_at(y, h)

    def _update_anchors(self, y: Sequence[float]) -> None:  # type: ignore[override]
        r = _rows(y[6], y[7], y[8], y[9])
        self._move_anchors(y[0], y[1], y[2], y[5], (r[0:3], r[3:6], r[6:9]), (y[10], y[11], y[12]))

    # -- the stiff-solver path ---------------------------------------------------------------

    def _state(self) -> list[float]:
        return self._y

    def _ivp_rhs(self, y: Sequence[float], m: Sequence[float]) -> list[float]:
        return self._deriv(self._u_terms(m), y)[:13]

    def _ivp_accept(self, y: Sequence[float], h: float) -> None:
        y = list(y)
        qw, qx, qy, qz = y[6:10]
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        y[6:10] = [qw * n, qx * n, qy * n, qz * n]
        self._y = y
        self._view = None
        self._after_substep(y, h)

    def _ivp_view(self, y: Sequence[float]) -> list[float]:
        return _euler_view(y)

    # -- read-outs ---------------------------------------------------------------------------

    def _readouts(self) -> tuple[Any, ...]:
        cur = self._current
        if cur is not None:
            return cur
        y = self._y
        if self._free_key is y:
            # the step just checked that nothing touches here: no contact or ground terms
            d, info, r = self._deriv(self._end_terms, y, details=True, free=True)
        else:
            d, info, r = self._deriv(self._u_terms(self._m), y, details=True)
        acc = (d[10], d[11], d[12], d[3], d[4], d[5], d[13], d[14])
        cur = (y, acc, info, (r[0:3], r[3:6], r[6:9]), (y[10], y[11], y[12]), _angles(r))
        self._current = cur
        return cur

    def sensor_truth(self) -> tuple[Vec3, Vec3, Vec3, Vec3, Vec3, bool]:
        """``Plant.sensor_truth`` from this state (the attitude from R, not the Euler view)."""
        y, acc, _, r, rates, att = self._readouts()
        ax, ay, az = acc[3], acc[4], acc[5] - self.params.gravity
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
        return (
            (y[0], y[1], y[2]),
            (y[3], y[4], y[5]),
            att,
            rates,
            (
                r00 * ax + r10 * ay + r20 * az,
                r01 * ax + r11 * ay + r21 * az,
                r02 * ax + r12 * ay + r22 * az,
            ),
            bool(acc[6]),
        )

    def truth(self, world: World | None = None) -> TruthSample:
        """The current state as the virtual sensors consume it."""
        y, acc, _, _, rates, att = self._readouts()
        return TruthSample(
            round(self.t * 1e6),
            (y[0], y[1], y[2]),
            (y[3], y[4], y[5]),
            (acc[3], acc[4], acc[5]),
            att,
            rates,
            world if world is not None else World(),
        )

    def derivatives(self, state: Sequence[float] | None = None,
                    motor: Sequence[float] | None = None) -> list[float]:  # fmt: skip
        """dy/dt of the integration state (13 values, see ``state``) at ``state`` (the
        current one by default) with the motors at ``motor`` PWM ratios."""
        y = self._y if state is None else state
        s = self._u_terms(self._m if motor is None else motor)
        return list(self._deriv(s, y)[:13])

    def position(self) -> Vec3:
        y = self._y
        return (y[0], y[1], y[2])

    def velocity(self) -> Vec3:
        y = self._y
        return (y[3], y[4], y[5])

    def attitude(self) -> Vec3:
        """(roll, pitch, yaw) in rad: roll and yaw in (−π, π], pitch in [−π/2, π/2]."""
        return self._readouts()[5]

    def kinetic_energy(self) -> float:
        """½·m·|v|² + ½·ωᵀ·I·ω (J)."""
        p = self.params
        y = self._y
        return 0.5 * (
            p.mass * (y[3] * y[3] + y[4] * y[4] + y[5] * y[5])
            + p.ixx * y[10] * y[10] + p.iyy * y[11] * y[11] + p.izz * y[12] * y[12]
        )  # fmt: skip


def _euler_view(y: Sequence[float]) -> list[float]:
    """The eq. 3.4 12-value view of a rigid state (module docstring)."""
    r = _rows(y[6], y[7], y[8], y[9])
    ph, th, ps = _angles(r)
    wp, wq, wr = y[10], y[11], y[12]
    sphi, cphi = math.sin(ph), math.cos(ph)
    cth = math.cos(th)
    if -1e-6 < cth < 1e-6:
        cth = 1e-6 if cth >= 0.0 else -1e-6
    e = wq * sphi + wr * cphi
    return [
        ph, wp + e * math.sin(th) / cth, th, wq * cphi - wr * sphi, ps, e / cth,
        y[0], y[3], y[1], y[4], y[2], y[5],
    ]  # fmt: skip


MODEL_CLASSES["rigid"] = RigidPlant
