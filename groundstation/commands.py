"""The operator's commands by name, in SI units, as every ground-station tool takes them.

``build("takeoff", alt_m=3)`` gives the :class:`protocol.fleet.Command` that goes on the air
(millimetres, centidegrees). The CLI's ``send``, the service's clients and the console all
build their commands here, so a command means the same from each of them.
"""

from __future__ import annotations

import math
from typing import Any

from firmware_ref.params import PARAMS
from protocol import fleet as fp

__all__ = ["ARGUMENTS", "COMMANDS", "DEFAULT_TAKEOFF_ALT_M", "build"]

DEFAULT_TAKEOFF_ALT_M = PARAMS["cmd.takeoff_alt"].default  # the drone's own default (§4.2.6)

# name -> (required arguments, optional arguments)
ARGUMENTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "takeoff": ((), ("alt_m",)),
    "land": ((), ()),
    "abort": ((), ()),
    "goto": (("north_m", "east_m", "down_m"), ("yaw_deg", "speed_m_s")),
    "arm": ((), ()),
    "disarm": ((), ()),
    "ping": ((), ()),
    "mission": (("waypoints",), ("speed_m_s", "land")),
    "start": ((), ("first",)),
}
COMMANDS = tuple(ARGUMENTS)


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _mission(given: dict[str, Any]) -> fp.Command:
    wps = given["waypoints"]
    if isinstance(wps, (str, bytes)) or not hasattr(wps, "__len__"):
        raise ValueError(f"mission: waypoints must be a list of [north, east, down], got {wps!r}")
    if len(wps) > fp.MISSION_MAX_ITEMS:
        raise ValueError(f"mission: at most {fp.MISSION_MAX_ITEMS} waypoints, got {len(wps)}")
    out = []
    for i, wp in enumerate(wps):
        if isinstance(wp, (str, bytes)) or not hasattr(wp, "__len__") or len(wp) != 3:
            raise ValueError(f"mission: waypoint {i + 1} must be [north, east, down], got {wp!r}")
        out.append(tuple(round(_number(f"waypoint {i + 1}", c) * 1000) for c in wp))
    speed = given.get("speed_m_s")
    speed_mm_s = 0 if speed is None else round(_number("speed_m_s", speed) * 1000)
    if speed is not None and not 0 < speed_mm_s <= 0xFFFF:
        raise ValueError(f"mission: the speed must be above 0 and at most 65.5 m/s, got {speed:g}")
    land = given.get("land", False)
    if not isinstance(land, bool):
        raise ValueError(f"mission: land must be true or false, got {land!r}")
    try:
        return fp.Command.mission_upload(
            out, speed_mm_s, fp.MISSION_END_LAND if land else fp.MISSION_END_HOLD
        )
    except ValueError as exc:  # a coordinate beyond ±2147 km
        raise ValueError(f"mission: {exc}") from None


def build(name: str, **args: Any) -> fp.Command:
    """The command ``name`` with its arguments (``ValueError`` naming what is wrong).

    takeoff ``alt_m`` (metres above home; default :data:`DEFAULT_TAKEOFF_ALT_M`, the
    firmware's ``cmd.takeoff_alt``);
    goto ``north_m``, ``east_m``, ``down_m`` (the drone's home frame; negative down is up),
    ``yaw_deg`` (−180…180, default keep), ``speed_m_s`` (default the drone's own);
    mission ``waypoints`` (up to ``MISSION_MAX_ITEMS`` [north, east, down] in the home frame;
    none clears the drone's mission), ``speed_m_s``, ``land`` (land at the last one, else
    hold): stored on the drone, not flown; start ``first`` (0-based waypoint; default: resume
    where it stopped) flies it; land, abort, arm, disarm and ping take nothing."""
    if name not in ARGUMENTS:
        raise ValueError(f"unknown command {name!r}; expected one of {', '.join(COMMANDS)}")
    required, optional = ARGUMENTS[name]
    given = {k: v for k, v in args.items() if v is not None}
    unknown = sorted(set(given) - set(required) - set(optional))
    if unknown:
        raise ValueError(f"{name}: unknown argument {', '.join(unknown)}")
    missing = [k for k in required if k not in given]
    if missing:
        raise ValueError(f"{name}: missing {', '.join(missing)}")
    if name == "mission":
        return _mission(given)
    if name == "start":
        first = given.get("first")
        if first is None:
            return fp.Command.mission_start()
        if (
            isinstance(first, bool)
            or not isinstance(first, int)
            or not (0 <= first < fp.MISSION_MAX_ITEMS)
        ):
            raise ValueError(f"start: the first waypoint must be 0..{fp.MISSION_MAX_ITEMS - 1}, "
                             f"got {first!r}")  # fmt: skip
        return fp.Command.mission_start(first)
    values = {k: _number(k, v) for k, v in given.items()}
    if name == "takeoff":
        values.setdefault("alt_m", DEFAULT_TAKEOFF_ALT_M)
        if not values["alt_m"] > 0:
            raise ValueError(f"takeoff: the altitude must be above 0 m, got {values['alt_m']:g}")
        return fp.Command.takeoff(round(values["alt_m"] * 1000))
    if name == "goto":
        yaw = values.get("yaw_deg")
        yaw_cdeg = fp.YAW_KEEP if yaw is None else round(yaw * 100)
        if yaw is not None and not -18000 <= yaw_cdeg <= 18000:
            raise ValueError(f"goto: the heading must be -180..180 degrees, got {yaw:g}")
        speed = values.get("speed_m_s")
        speed_mm_s = 0 if speed is None else round(speed * 1000)
        if speed is not None and not 0 < speed_mm_s <= 0xFFFF:
            raise ValueError(f"goto: the speed must be above 0 and at most 65.5 m/s, got {speed:g}")
        return fp.Command.goto(
            round(values["north_m"] * 1000),
            round(values["east_m"] * 1000),
            round(values["down_m"] * 1000),
            yaw_cdeg=yaw_cdeg,
            speed_mm_s=speed_mm_s,
        )
    return {
        "land": fp.Command.land,
        "abort": fp.Command.abort,
        "arm": fp.Command.arm,
        "disarm": fp.Command.disarm,
        "ping": fp.Command.ping,
    }[name]()
