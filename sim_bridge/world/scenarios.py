"""The SIL's scenarios: what the operator commands when, what obstacles stand where, and
which metrics judge the flight.

| scenario   | what happens                                                        | thesis |
|------------|---------------------------------------------------------------------|--------|
| `hover`    | take off from the ground to 2 m, hold                                | §4.2.6 |
| `square`   | climb to 2 m, the 10 m × 10 m square, climb to 4 m at (10, 10)        | §4.2.6 |
| `wall`     | take off, a settled level run-up, into the wall at X = 10 m at       | §4.2.8 |
|            | `--speed`, rebound, back to X = 8 m                                  |        |
| `freefall` | hover at 3 m, cut the motors (appendix B's disarm), hit the ground   | app. B |
| `abort`    | hover at 3 m, ABORT: down at `cmd.abort_rate`, motors cut near ground |        |
| `demo`     | take off, a 4 m square, the wall at 2 m/s, recovery, land (default)  |        |

A scenario is data: its duration, its obstacles, parameter overrides, a list of timed
operator commands, and the name of its metrics (computed by ``sim_bridge.runs.sil``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["SCENARIOS", "Scenario", "build_scenario"]

WALL_X_M = 10.0  # the thesis's wall (§4.2.7)
CRUISE_ALT_M = 2.0


@dataclass
class Scenario:
    """One flight: commands are ``(t_s, name, args)`` handed to the commander (``arm``,
    ``takeoff``, ``goto``, ``start_mission``, ``land``, ``abort``) or to the runner itself
    (``cut_motors``); ``walls`` are X positions of walls (planes x = X facing −X)."""

    name: str
    duration_s: float
    commands: list[tuple[float, str, tuple[Any, ...]]]
    metrics: tuple[str, ...]
    walls: tuple[float, ...] = ()
    params: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    settle_s: float = 0.0  # metrics of tracking start this long after the path starts
    on_contact_end: tuple[str, tuple[Any, ...]] | None = None  # the command after the impact


def hover(duration_s: float | None = None, **_: Any) -> Scenario:
    return Scenario(
        "hover",
        duration_s or 30.0,
        [(0.5, "arm", ()), (1.0, "takeoff", (CRUISE_ALT_M,))],
        ("hover",),
        description="take off to 2 m and hold",
        settle_s=12.0,
    )


def square(duration_s: float | None = None, **_: Any) -> Scenario:
    return Scenario(
        "square",
        duration_s or 125.0,
        [(0.5, "arm", ()), (1.0, "takeoff", (CRUISE_ALT_M,)), (15.0, "start_mission", ("square",))],
        ("tracking",),
        description="the thesis's 10 m × 10 m square at −2 m, −4 m from (10, 10)",
        settle_s=5.0,
    )


#: The wall run-up (``wall``). The setpoint's speed is raised in steps of
#: ``RUNUP_ACCEL_MPS2``·``RUNUP_STEP_S`` (a goto per step, each from the current setpoint):
#: a speed step would kick the position loop's slow mode. At the commanded speed the setpoint
#: runs for ``RUNUP_HOLD_S`` before the drone reaches the wall: table 4.5's loop approaches its
#: steady lag with the time constant kd/kp = 4.1 s, so 15 s leave under 1 % of the speed
#: deficit. ``RUNUP_LAG_S``·speed is added for the lag itself (c/(m·g·kp) = 3.3 s for a drag
#: of 0.1 N/(m/s), the largest this scenario is flown with), and the target lies that far
#: and ``RUNUP_PAST_M`` + speed·1 s beyond the wall, so the setpoint is still moving at the
#: commanded speed when the bumpers touch.
RUNUP_ACCEL_MPS2 = 0.5
RUNUP_STEP_S = 0.25
RUNUP_HOLD_S = 15.0
RUNUP_LAG_S = 3.5
RUNUP_PAST_M = 5.0
FLY_BACK_MPS = 3.0  # to the start of the run-up, ramped the same way
FLY_BACK_SETTLE_S = 8.0  # hold at the start before the run-up


def _ramp(
    t0: float, target_x: float, speed: float
) -> tuple[list[tuple[float, str, tuple[Any, ...]]], float]:
    """Gotos from ``t0`` that raise the setpoint's speed towards ``target_x`` to ``speed``
    in steps (``RUNUP_ACCEL_MPS2``); the commands and the time the last one is given."""
    cmds: list[tuple[float, str, tuple[Any, ...]]] = []
    dv = RUNUP_ACCEL_MPS2 * RUNUP_STEP_S
    n = max(1, math.ceil(speed / dv - 1e-9))
    for i in range(n):
        v = min(speed, (i + 1) * dv)
        cmds.append((t0 + i * RUNUP_STEP_S, "goto", (target_x, 0.0, -CRUISE_ALT_M, None, v)))
    return cmds, t0 + (n - 1) * RUNUP_STEP_S


def wall(duration_s: float | None = None, speed: float = 2.0, **_: Any) -> Scenario:
    """Take off, fly back to the start of a run-up, then at ``speed`` m/s level into the
    wall at X = 10 m (thesis §4.2.8: "approaches a vertical wall ... with a constant linear
    velocity"); after the first contact the drone is called back to X = 8 m.

    The run-up (``RUNUP_*``): the setpoint's speed is ramped up at 0.5 m/s², held at
    ``speed`` for 15 s, and the setpoint runs on past the wall, so the drone reaches the
    wall settled at the commanded speed, not still accelerating or swinging. The
    position loop keeps table 4.5's gains; with its velocity feed-forward the drone then
    trails the setpoint by c·v/(m·g·kp) (the tilt that balances drag c), and flies level
    but for that tilt: 4.2° at 5 m/s with c = 0.0278 N/(m/s) (thesis: about −4°).
    """
    if not 0.1 <= speed <= 12.0:
        raise ValueError(f"wall speed {speed!r} m/s is outside 0.1..12")
    ramp_m = speed * speed / (2.0 * RUNUP_ACCEL_MPS2)
    lag_m = RUNUP_LAG_S * speed
    start_x = WALL_X_M - 0.2 - (ramp_m + speed * RUNUP_HOLD_S + lag_m)
    target_x = WALL_X_M + lag_m + RUNUP_PAST_M + speed
    back, t = _ramp(6.0, start_x, FLY_BACK_MPS)
    back_m = abs(start_x)
    v_back = min(FLY_BACK_MPS, math.sqrt(back_m * RUNUP_ACCEL_MPS2))  # short fly-backs
    t_approach = t + back_m / max(v_back, 0.1) + FLY_BACK_SETTLE_S
    approach, t = _ramp(t_approach, target_x, speed)
    run_s = (WALL_X_M - start_x + lag_m) / speed + speed / (2.0 * RUNUP_ACCEL_MPS2)
    return Scenario(
        f"wall@{speed:g}",
        duration_s or t + run_s + 12.0,
        [(0.5, "arm", ()), (1.0, "takeoff", (CRUISE_ALT_M,)), *back, *approach],
        ("impact",),
        walls=(WALL_X_M,),
        # The thesis's wall runs reach −36° of pitch at 9 m/s: the ±5° limit of the
        # linearised controller is lifted so the commanded speed can be flown at all.
        # The run-up starts up to 250 m out (9 m/s): the horizontal geofence is widened to it.
        params={
            "limits.tilt_max": math.radians(45.0),
            "cmd.max_radius": max(100.0, math.ceil(max(-start_x, target_x)) + 10.0),
        },
        description=f"fly into the wall at X = 10 m at {speed:g} m/s",
        on_contact_end=("goto", (8.0, 0.0, -CRUISE_ALT_M)),
    )


def freefall(duration_s: float | None = None, height: float = 3.0, **_: Any) -> Scenario:
    return Scenario(
        "freefall",
        duration_s or 16.0,
        [(0.5, "arm", ()), (1.0, "takeoff", (height,)), (12.0, "cut_motors", ())],
        ("freefall",),
        description=f"motors cut at {height:g} m",
    )


def abort(duration_s: float | None = None, height: float = 3.0, **_: Any) -> Scenario:
    return Scenario(
        "abort",
        duration_s or 20.0,
        [(0.5, "arm", ()), (1.0, "takeoff", (height,)), (12.0, "abort", ())],
        (),
        description=f"ABORT at {height:g} m: down at cmd.abort_rate, motors cut near the ground",
    )


def demo(duration_s: float | None = None, **_: Any) -> Scenario:
    path = [
        (0.0, 0.0, -2.0),
        (4.0, 0.0, -2.0),
        (4.0, 4.0, -2.0),
        (0.0, 4.0, -2.0),
        (0.0, 0.0, -2.0),
    ]
    return Scenario(
        "demo",
        duration_s or 104.0,
        [
            (0.5, "arm", ()),
            (1.0, "takeoff", (CRUISE_ALT_M,)),
            # the square takes about 47 s with table 4.5's P-only position loop (the drone
            # creeps the last 0.5 m to each corner's 0.3 m radius): the run-up waits for it
            (8.0, "start_mission", (path,)),
            (66.0, "goto", (-4.0, 0.0, -CRUISE_ALT_M, None, 3.0)),
            (74.0, "goto", (WALL_X_M + 10.0, 0.0, -CRUISE_ALT_M, None, 2.0)),
            (90.0, "land", ()),
        ],
        ("tracking", "impact"),
        walls=(WALL_X_M,),
        params={"limits.tilt_max": math.radians(20.0)},
        description="take off, a 4 m square, the wall at 2 m/s, recovery, landing",
        settle_s=3.0,
        on_contact_end=("goto", (7.0, 0.0, -CRUISE_ALT_M)),
    )


SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "demo": demo,
    "hover": hover,
    "square": square,
    "wall": wall,
    "freefall": freefall,
    "abort": abort,
}


def build_scenario(name: str, **options: Any) -> Scenario:
    """The scenario ``name`` with its options (duration_s, speed, ...)."""
    try:
        make = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}") from None
    return make(**options)
