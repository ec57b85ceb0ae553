"""Where the drone truly is: the source every virtual sensor measures.

A truth source is anything with ``sample(t_us) -> TruthSample``: the plant in flight
(:class:`PlantTruth`), or a scripted trajectory: ``ScriptedTruth`` builds smooth trajectories
from a few primitives so the drivers can be exercised against virtual chips without physics
(``corequad-sim record``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from sim_bridge.world.environment import World, rotation_body_to_ned

__all__ = ["PlantTruth", "ScriptedTruth", "Truth", "TruthSample"]

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class TruthSample:
    """The true state at one instant (SI units, NED from home, body FRD)."""

    t_us: int
    pos: Vec3 = (0.0, 0.0, 0.0)
    vel: Vec3 = (0.0, 0.0, 0.0)
    acc: Vec3 = (0.0, 0.0, 0.0)  # kinematic acceleration, NED
    attitude: Vec3 = (0.0, 0.0, 0.0)  # roll, pitch, yaw (rad)
    rates: Vec3 = (0.0, 0.0, 0.0)  # body rates p, q, r (rad/s)
    world: World = field(default_factory=World)

    @property
    def alt_msl_m(self) -> float:
        return self.world.home_alt_msl_m - self.pos[2]

    def specific_force_body(self) -> Vec3:
        """What an ideal accelerometer reads: Rᵀ·(a − g), g = (0, 0, 9.80665) in NED."""
        r = rotation_body_to_ned(*self.attitude)
        f = (self.acc[0], self.acc[1], self.acc[2] - 9.80665)
        return tuple(sum(r[i][j] * f[i] for i in range(3)) for j in range(3))  # type: ignore[return-value]

    def field_body(self) -> Vec3:
        """The Earth's magnetic field in the body frame (µT)."""
        r = rotation_body_to_ned(*self.attitude)
        m = self.world.magnetic_field_ned()
        return tuple(sum(r[i][j] * m[i] for i in range(3)) for j in range(3))  # type: ignore[return-value]


class Truth(Protocol):
    def sample(self, t_us: int) -> TruthSample: ...


@dataclass(frozen=True)
class _Segment:
    t0: float
    t1: float
    p0: Vec3
    p1: Vec3
    yaw0: float
    yaw1: float


def _smooth(u: float) -> tuple[float, float, float]:
    """Quintic smoothstep s(u), s'(u), s''(u) on [0, 1]: zero velocity and acceleration at
    both ends, so a path of segments is twice differentiable."""
    u = min(max(u, 0.0), 1.0)
    s = u**3 * (10 - 15 * u + 6 * u * u)
    ds = 30 * u * u * (1 - u) ** 2
    dds = 60 * u * (1 - u) * (1 - 2 * u)
    return s, ds, dds


class ScriptedTruth:
    """A trajectory through waypoints ``(t_s, north, east, down, yaw)``: each leg is a
    smooth (quintic) move from one waypoint to the next; the drone rests at the first
    before it and at the last after it. Attitude follows the acceleration as a multirotor
    must (tilted by the horizontal acceleration, thrust along body −z), so the truth is
    physically consistent: the accelerometer of a still drone reads −g on z, that of an
    accelerating one the tilt it needs.
    """

    def __init__(self, waypoints: Sequence[Sequence[float]], world: World | None = None) -> None:
        if not waypoints:
            raise ValueError("a scripted trajectory needs at least one waypoint")
        pts = [tuple(float(v) for v in wp) for wp in waypoints]
        for wp in pts:
            if len(wp) != 5:
                raise ValueError(f"waypoint {wp!r}: expected (t_s, north, east, down, yaw)")
        if any(b[0] <= a[0] for a, b in itertools.pairwise(pts)):
            raise ValueError("waypoint times must increase")
        self.world = world or World()
        self._pts = pts
        self._legs = [
            _Segment(a[0], b[0], a[1:4], b[1:4], a[4], b[4]) for a, b in itertools.pairwise(pts)
        ]

    @classmethod
    def hover(cls, seconds: float, down: float = -2.0, world: World | None = None) -> ScriptedTruth:
        """Still at ``down`` (negative: above home) for ``seconds``."""
        return cls([(0.0, 0.0, 0.0, down, 0.0), (seconds, 0.0, 0.0, down, 0.0)], world)

    @classmethod
    def survey(cls, world: World | None = None) -> ScriptedTruth:
        """A 70 s flight: climb to 2 m, a 10 m × 10 m square with a climb to 4 m at (10, 10)
        (thesis §4.2.6), turning to face each leg, then down to the ground."""
        return cls(
            [
                (0, 0, 0, 0, 0),
                (5, 0, 0, -2, 0),
                (15, 10, 0, -2, 0),
                (20, 10, 0, -2, math.pi / 2),
                (30, 10, 10, -2, math.pi / 2),
                (35, 10, 10, -4, math.pi),
                (45, 0, 10, -4, math.pi),
                (50, 0, 10, -4, -math.pi / 2),
                (60, 0, 0, -4, -math.pi / 2),
                (70, 0, 0, 0, -math.pi / 2),
            ],
            world,
        )

    @property
    def duration_s(self) -> float:
        return self._pts[-1][0]

    def sample(self, t_us: int) -> TruthSample:
        t = t_us * 1e-6
        pos, vel, acc, yaw, yaw_rate = self._kinematics(t)
        roll, pitch = _tilt_for(acc, yaw)
        # body rates from the attitude's time derivative, by a central difference
        h = 1e-3
        _, _, a_m, yaw_m, _ = self._kinematics(t - h)
        _, _, a_p, yaw_p, _ = self._kinematics(t + h)
        roll_m, pitch_m = _tilt_for(a_m, yaw_m)
        roll_p, pitch_p = _tilt_for(a_p, yaw_p)
        droll, dpitch = (roll_p - roll_m) / (2 * h), (pitch_p - pitch_m) / (2 * h)
        rates = _body_rates(roll, pitch, droll, dpitch, yaw_rate)
        return TruthSample(t_us, pos, vel, acc, (roll, pitch, yaw), rates, self.world)

    def _kinematics(self, t: float) -> tuple[Vec3, Vec3, Vec3, float, float]:
        first, last = self._pts[0], self._pts[-1]
        if t <= first[0] or not self._legs:
            return first[1:4], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), first[4], 0.0
        if t >= last[0]:
            return last[1:4], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), last[4], 0.0
        leg = next(g for g in self._legs if g.t0 <= t <= g.t1)
        span = leg.t1 - leg.t0
        s, ds, dds = _smooth((t - leg.t0) / span)
        d = tuple(b - a for a, b in zip(leg.p0, leg.p1, strict=True))
        pos = tuple(a + s * di for a, di in zip(leg.p0, d, strict=True))
        vel = tuple(ds / span * di for di in d)
        acc = tuple(dds / span**2 * di for di in d)
        dyaw = math.remainder(leg.yaw1 - leg.yaw0, 2 * math.pi)
        yaw = math.remainder(leg.yaw0 + s * dyaw, 2 * math.pi)
        return pos, vel, acc, yaw, ds / span * dyaw  # type: ignore[return-value]


def _tilt_for(acc: Vec3, yaw: float) -> tuple[float, float]:
    """Roll and pitch that point the thrust (body −z) along a − g, for heading ``yaw``."""
    fx_, fy, fz = acc[0], acc[1], acc[2] - 9.80665  # the force per mass thrust must give
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, right = c * fx_ + s * fy, -s * fx_ + c * fy
    pitch = math.atan2(-fwd, -fz)
    roll = math.atan2(right, math.hypot(fwd, fz))
    return roll, pitch


def _body_rates(roll: float, pitch: float, droll: float, dpitch: float, dyaw: float) -> Vec3:
    """Inverse of the ZYX Euler-rate kinematics."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw)


TruthFunction = Callable[[int], TruthSample]


class PlantTruth:
    """The plant as a truth source for the virtual chips (``sim_bridge.world.truth.Truth``): the
    plant's state now, whatever ``t_us`` a chip asks at (the runner steps the chips in the
    same tick as the plant), built once per plant step."""

    def __init__(self, plant: Any, world: World) -> None:
        self.plant = plant
        self.world = world
        self._key = -1
        self._sample: TruthSample | None = None

    def sample(self, t_us: int) -> TruthSample:
        plant = self.plant
        if plant.steps != self._key or self._sample is None:
            self._key = plant.steps
            self._sample = plant.truth(self.world)
        return self._sample
