"""The SIL's scenarios: what the operator commands when, what obstacles stand where, and
which metrics judge the flight.

| scenario   | what happens                                                        | thesis |
|------------|---------------------------------------------------------------------|--------|
| `hover`    | take off from the ground to 2 m, hold                                | §4.2.6 |
| `square`   | climb to 2 m, the 10 m × 10 m square, climb to 4 m at (10, 10)        | §4.2.6 |
| `wall`     | take off, fly at `--speed` into the wall at X = 10 m, rebound, hold  | §4.2.8 |
| `freefall` | hover at 3 m, cut the motors (appendix B's disarm), hit the ground   | app. B |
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


def wall(duration_s: float | None = None, speed: float = 2.0, **_: Any) -> Scenario:
    if not 0.1 <= speed <= 12.0:
        raise ValueError(f"wall speed {speed!r} m/s is outside 0.1..12")
    # The position loop follows a moving setpoint at its speed but some metres behind it
    # (the drag the thesis's plant did not have needs a tilt, hence an error: about 3.3 s
    # times the speed with table 4.5's gains). So the setpoint runs on beyond the wall, far
    # enough for the drone to reach the wall still at the commanded speed, from a start far
    # enough back to get up to it; once the first contact ends the operator calls the drone
    # back to X = 8 m.
    start_x = WALL_X_M - 4.0 - 5.0 * speed
    target_x = WALL_X_M + 4.0 * speed + 2.0
    approach = 6.0 + (-start_x) / 3.0 + 8.0  # climb, fly back at 3 m/s, settle
    return Scenario(
        f"wall@{speed:g}",
        duration_s or approach + (WALL_X_M - start_x) / speed + 14.0,
        [
            (0.5, "arm", ()),
            (1.0, "takeoff", (CRUISE_ALT_M,)),
            (6.0, "goto", (start_x, 0.0, -CRUISE_ALT_M, None, 3.0)),
            (approach, "goto", (target_x, 0.0, -CRUISE_ALT_M, None, speed)),
        ],
        ("impact",),
        walls=(WALL_X_M,),
        # The thesis's wall runs reach −36° of pitch at 9 m/s: the ±5° limit of the
        # linearised controller is lifted so the commanded speed can be flown at all.
        params={"limits.tilt_max": math.radians(45.0)},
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
        duration_s or 64.0,
        [
            (0.5, "arm", ()),
            (1.0, "takeoff", (CRUISE_ALT_M,)),
            (8.0, "start_mission", (path,)),
            (26.0, "goto", (-4.0, 0.0, -CRUISE_ALT_M, None, 3.0)),
            (34.0, "goto", (WALL_X_M + 10.0, 0.0, -CRUISE_ALT_M, None, 2.0)),
            (50.0, "land", ()),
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
}


def build_scenario(name: str, **options: Any) -> Scenario:
    """The scenario ``name`` with its options (duration_s, speed, ...)."""
    try:
        make = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}") from None
    return make(**options)
