"""The closed-loop stiff-solver reference of a wall impact (issue 14 §4).

A level drone flies into the wall at X = 10 m with a controller in the loop, once with the
plant's fixed-step RK4 at 1 kHz (substeps while touching) and once with every tick solved by
``scipy.integrate.solve_ivp`` with a stiff variable-step method (``plant.integrator``: Radau
or BDF, the analogue of the thesis's ode15s). The controller is evaluated on the plant's
state at the start of each tick and its command held through the tick (zero-order hold):
the attitude loop at 1 kHz (the firmware's tick), the altitude loop at 50 Hz (the
barometer's rate). Both runs sample the same instants, so the CoR, the peak contact force
and the contact duration compare the integrators, not the sampling.

The controller is a small PD loop on the true state, not the firmware: it is there to load
the contact with what a flying drone adds (thrust, attitude torques reacting to the hit);
the SIL's own wall runs with ``--set plant.integrator=radau`` put the firmware in the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge.world.contact import CONTACT_SETS, ContactModel, Plane
from sim_bridge.world.plant import Plant, PlantParams

__all__ = ["ImpactFigures", "closed_loop_impact"]

WALL_X_M = 10.0
TICK_S = 1e-3
ALT_EVERY = 20  # ticks: the altitude loop at 50 Hz
ALT_M = 2.0


@dataclass(frozen=True)
class ImpactFigures:
    """The first contact of a closed-loop impact: ``cor`` = −v_out/v_in of the CoG's X,
    ``peak_force_n`` the largest contact force at a tick's end, ``duration_s`` from the CoG
    crossing the touch position inwards to crossing it outwards (interpolated within the
    tick), ``max_penetration_m`` the deepest bumper penetration at a tick's end."""

    impact_speed_mps: float
    cor: float
    peak_force_n: float
    duration_s: float
    max_penetration_m: float


def _controller(
    plant: Plant, base: float, pitch_sp: float = 0.0, yaw_sp: float = 0.0
) -> tuple[float, float, float, float]:
    """Attitude PD (about 30 rad/s, ζ ≈ 0.8) to level roll and the pitch and yaw set points
    (rad) around ``base`` per motor (eq. 3.11's order: front-left, front-right, rear-right,
    rear-left)."""
    phi, theta, psi = plant.attitude()
    p, q, r = plant.body_rates()
    kp, kd = 0.74, 0.04
    roll = -(kp * phi + kd * p)
    pitch = -(kp * (theta - pitch_sp) + kd * q)
    yaw = -(0.3 * (psi - yaw_sp) + 0.03 * r)
    m = (
        base + roll + pitch + yaw,
        base - roll + pitch - yaw,
        base - roll - pitch + yaw,
        base + roll - pitch - yaw,
    )
    return tuple(min(max(v, 0.0), 1.0) for v in m)  # type: ignore[return-value]


def closed_loop_impact(
    speed: float,
    contact_set: str = "calibrated",
    integrator: str = "rk4",
    model: str = "rigid",
    seconds: float = 0.25,
    pitch_deg: float = 0.0,
    yaw_deg: float = 0.0,
) -> ImpactFigures:
    """Fly a drone at ``speed`` m/s into the wall from 5 cm before the touch and measure its
    first contact (``ImpactFigures``), with ``integrator`` ("rk4", "radau", "bdf") and the
    plant ``model``. Level by default; ``pitch_deg`` and ``yaw_deg`` set the attitude the
    controller holds (the SIL's approach: a few degrees nose down, a small yaw, so one
    bumper touches before the other and the contact points stick on the wall)."""
    params = PlantParams(model=model, integrator=integrator)
    contact = ContactModel([Plane(1.0, 0.0, 0.0, -WALL_X_M)], CONTACT_SETS[contact_set])
    reach = params.arm + contact.params.bumper_radius
    x0 = WALL_X_M - reach - 0.05
    pitch_sp, yaw_sp = math.radians(pitch_deg), math.radians(yaw_deg)
    state = [0.0, 0.0, pitch_sp, 0.0, yaw_sp, 0.0, x0, speed, 0.0, 0.0, -ALT_M, 0.0]
    plant = Plant(params, contact=contact, state=state)
    hover = params.hover_pwm
    base = hover
    touch_x = WALL_X_M - reach
    t_in = t_out = v_in = v_out = None
    peak = deepest = 0.0
    prev_x, prev_v = x0, speed
    for k in range(round(seconds / TICK_S)):
        if k % ALT_EVERY == 0:
            z, vz = plant.position()[2], plant.velocity()[2]
            base = hover + 0.05 * (z + ALT_M) + 0.02 * vz
        plant.step(_controller(plant, base, pitch_sp, yaw_sp), TICK_S)
        x, v = plant.position()[0], plant.velocity()[0]
        t = plant.t
        if t_in is None and x >= touch_x:
            f = (touch_x - prev_x) / (x - prev_x)
            t_in = t - TICK_S + f * TICK_S
            v_in = prev_v + f * (v - prev_v)
        elif t_in is not None and t_out is None and x < touch_x:
            f = (prev_x - touch_x) / (prev_x - x)
            t_out = t - TICK_S + f * TICK_S
            v_out = prev_v + f * (v - prev_v)
            break
        if t_in is not None:
            cs = plant.contact_state()
            peak = max(peak, math.sqrt(sum(c * c for c in cs.force_ned)))
            for b in cs.bumpers:
                deepest = max(deepest, b.penetration_m)
        prev_x, prev_v = x, v
    if t_in is None or t_out is None or v_in is None or v_out is None:
        raise RuntimeError(f"no complete contact within {seconds} s at {speed} m/s")
    return ImpactFigures(v_in, -v_out / v_in, peak, t_out - t_in, deepest)
