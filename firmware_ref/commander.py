"""The commander: flight modes, operator commands, failsafes, and the moving setpoint.

The commander sits between the fleet radio (operator commands) and the outer loops of
``firmware_ref.control`` (altitude PID on z, X/Y position PIDs). Commands are method calls
that answer a :class:`Result` at once; :meth:`Commander.update` runs every 10 Hz/50 Hz tick
with a :class:`State` (the estimate, battery, health, link and GNSS) and fills a
:class:`Setpoint` for the controllers. Everything is plain int arithmetic through
``firmware_ref.fixed``: Q16 for metres, m/s, rad, volts and PWM ratios; times in integer
microseconds (``int64_t`` in C). Command arguments arrive as SI floats (the radio endpoint
converts the fleet packet's millimetres) and are converted to Q16 once, when the command
is taken.

Modes (the codes are the fleet TELEMETRY/HEARTBEAT codes, ``protocol.fleet.MODE_NAMES``)
---------------------------------------------------------------------------------
| code | mode     | on the ground | what the setpoint does                                     |
|------|----------|---------------|------------------------------------------------------------|
| 0    | DISARMED | yes           | frozen; motors disarmed                                    |
| 1    | ARMED    | yes           | frozen; motors armed, throttle at its minimum (cut); idle  |
| 2    | TAKEOFF  | no            | z ramps from the ground to the target at climb_rate        |
| 3    | HOLD     | no            | still                                                      |
| 4    | GOTO     | no            | moves along the segment to the target, then stays there    |
| 5    | LANDING  | no            | z ramps down at land_rate until landed                     |
| 6    | ABORT    | no            | z ramps down at abort_rate; motors cut below motor_cut_alt |
| 7    | FAILSAFE | no            | per cause, below                                           |
| 8    | MISSION  | no            | moves along each waypoint segment, then HOLD at the last   |
| 9    | LANDED   | yes           | frozen; motors armed and cut, as ARMED                     |

Automatic transitions: TAKEOFF → HOLD when the ramp has reached the target and the estimate
is within ``cmd.waypoint_radius`` of it vertically; MISSION → HOLD after the last waypoint;
LANDING/FAILSAFE descending → LANDED on landed detection; ABORT → DISARMED when the
estimated altitude is below ``cmd.motor_cut_alt`` (motors cut) or on landed detection;
ARMED/LANDED → DISARMED after ``cmd.auto_disarm_ms`` on the ground. HOLD, GOTO, MISSION and
a holding FAILSAFE → LANDED when the drone is stuck on the ground (after a drop or a crash:
no vertical speed, below half ``cmd.min_alt``, the setpoint above, thrust not low, for
``cmd.landed_time_ms``), so it stops commanding throttle into the ground.

Results and the fleet ACK codes (``int(result)`` *is* the ACK result code)
------------------------------------------------------------------------
| Result           | fleet ACK code         | when                                         |
|------------------|------------------------|----------------------------------------------|
| ACCEPTED         | 0 ACCEPTED             | executing                                    |
| ALREADY_IN_MODE  | 1 ALREADY_IN_MODE      | nothing to do (a success: retries are safe)  |
| NOT_ARMED        | 2 NOT_ARMED            | TAKEOFF, GOTO, mission while DISARMED        |
| BATTERY_LOW      | 3 LOW_BATTERY          | ARM/TAKEOFF below battery_low_v, or GOTO/    |
|                  |                        | mission with the low-battery latch set       |
| NO_GNSS_FIX      | 4 NO_GNSS_FIX          | TAKEOFF, GOTO, mission without a fix         |
| BUSY             | 5 BUSY                 | TAKEOFF, LAND, GOTO, mission during ABORT    |
| INVALID_ARGUMENT | 6 INVALID_ARGUMENT     | not a finite number, altitude outside        |
|                  |                        | [min_alt, max_alt], beyond max_radius, yaw   |
|                  |                        | outside [−π, π], speed outside the range of  |
|                  |                        | cmd.mission_speed, unknown mission, bad list |
| ALREADY_FLYING   | 8 IN_FLIGHT            | ARM, DISARM, TAKEOFF while airborne          |
| NOT_FLYING       | 9 NOT_FLYING           | LAND, ABORT, GOTO, mission on the ground     |
| IN_FAILSAFE      | 10 FAILSAFE_ACTIVE     | GOTO/mission in FAILSAFE while its cause     |
|                  |                        | (battery, sensor, GNSS) is still present     |
| BUSY             | 5 BUSY                 | ARM/TAKEOFF before the first battery reading |
| SENSOR_UNHEALTHY | 11 PREARM_FAILED       | ARM/TAKEOFF with a pre-arm fault, GOTO/      |
|                  |                        | mission with an in-flight fault; no estimate |
|                  |                        | yet (before the first update)                |

The mapping is one-to-one (``FLEET_RESULT``); the fleet codes 7 UNSUPPORTED and
12 STALE_COMMAND belong to the radio endpoint (unknown command codes, stale echoes). After
each command, :attr:`Commander.detail` holds the ACK ``detail``: battery mV for BATTERY_LOW,
the offending health bits for SENSOR_UNHEALTHY, health bits for IN_FAILSAFE, else 0.

Command table (the first row that applies answers; a dash means "not reached")
---------------------------------------------------------------------------
- ``arm()``: DISARMED → checks (no estimate yet or a pre-arm fault: SENSOR_UNHEALTHY;
  battery: BATTERY_LOW) → ARMED. ARMED, LANDED: ALREADY_IN_MODE. Airborne: ALREADY_FLYING.
- ``disarm()``: DISARMED: ALREADY_IN_MODE. ARMED, LANDED → DISARMED. Airborne:
  ALREADY_FLYING (the only way to stop the motors in the air is ABORT, which cuts them near
  the ground).
- ``takeoff(alt)``: DISARMED: NOT_ARMED. ABORT: BUSY. HOLD, GOTO, MISSION, LANDING,
  FAILSAFE: ALREADY_FLYING. TAKEOFF: argument → same target ALREADY_IN_MODE, else a new
  target (ACCEPTED). ARMED, LANDED: argument, SENSOR_UNHEALTHY, BATTERY_LOW, NO_GNSS_FIX →
  TAKEOFF.
- ``land()``: ground: NOT_FLYING. ABORT: BUSY. LANDING: ALREADY_IN_MODE. TAKEOFF, HOLD,
  GOTO, MISSION, FAILSAFE → LANDING (never refused for health).
- ``abort()``: ground: NOT_FLYING. ABORT: ALREADY_IN_MODE. Every other (airborne) mode →
  ABORT: never refused while airborne.
- ``goto(n, e, d)``, ``start_mission(m)``: DISARMED: NOT_ARMED. ARMED, LANDED: NOT_FLYING.
  ABORT: BUSY. Airborne: argument → the same target/mission in GOTO/MISSION:
  ALREADY_IN_MODE → FAILSAFE with a cause present: IN_FAILSAFE → in-flight sensor fault:
  SENSOR_UNHEALTHY → battery latch: BATTERY_LOW → no GNSS fix: NO_GNSS_FIX → GOTO/MISSION.
- ``upload_mission(wps, speed, land)`` (the fleet's MISSION_UPLOAD: stored, not flown; in
  any mode on the ground too): ABORT, MISSION: BUSY (hold first). Argument → the same
  mission stored already: ALREADY_IN_MODE → stored (none clears it), resume point 0.
- ``start_uploaded(first)`` (MISSION_START): as ``goto`` for the mode; no mission stored or
  ``first`` beyond it: INVALID_ARGUMENT; flying it already from that waypoint (or resumed):
  ALREADY_IN_MODE → the checks of ``goto`` → MISSION from waypoint ``first``
  (``MISSION_RESUME``: where it stopped, from the start once it finished). It ends as
  uploaded: HOLD, or LANDING at the last waypoint. :attr:`Commander.mission_progress` is the
  waypoint it flies to (or resumes at); its length once finished.

Failsafes
---------
Causes, lowest to highest priority: LINK_LOSS < GNSS_LOSS < SENSOR < BATTERY_LOW <
BATTERY_CRITICAL. A cause puts TAKEOFF, HOLD, GOTO and MISSION into FAILSAFE, and a FAILSAFE
of a lower cause escalates to it (the setpoint continues from where it is). LANDING and
ABORT are already ending the flight and are not interrupted.

- LINK_LOSS: no fresh ground packet (``State.link_rx_us``) and no accepted command for
  ``cmd.link_timeout_ms`` → hold; ``cmd.link_loss_land_ms`` after the link timed out
  (last packet + timeout, not the tick that noticed) → descend at ``cmd.land_rate``.
  **Link back**: the drone stays in its failsafe (hold, then landing) until the operator
  commands again: an accepted command takes the drone back (the command itself is the
  evidence of the link; LAND, ABORT, GOTO and missions are taken; an accepted command
  counts as a ground packet for the link timer).
- GNSS_LOSS: no fix (``State.gnss_ok`` = 0 or GNSS_FAULT) for ``cmd.gnss_timeout_ms`` →
  altitude stays under baro control and the z setpoint descends slowly at
  ``cmd.gnss_loss_rate``; the horizontal loops are switched off (``xy_control`` = 0:
  level attitude) as long as GNSS is lost, in every mode. A fix back clears the cause
  (the operator may then command again).
- Battery readings (``State.battery_v``): 0 = none yet (ARM and TAKEOFF answer BUSY: the
  drone is still starting), :data:`BATTERY_UNMONITORED` (-1) = no sensor (an FC reporting
  exactly 0 V, SITL's and a real F411's without a divider; or ``batt.source`` 0): arming is
  allowed, the battery failsafes cannot act and BATTERY_UNMONITORED is set in the health
  flags so the operator sees it; above 0: the voltage, checked as below.
- BATTERY_LOW: battery below ``cmd.battery_low_v`` continuously for
  ``cmd.battery_debounce_ms`` (a sample above restarts the debounce: sag under load is
  short) → land at ``cmd.land_rate``. BATTERY_CRITICAL: one sample below
  ``cmd.battery_critical_v`` → land immediately (no debounce, pre-empts every other
  failsafe). Both are latched until :meth:`Commander.reset` (the ESP32 runs from the flight
  battery, so a battery change restarts it).
- SENSOR: a health flag of ``State.health`` (the bits of ``protocol.fleet.HEALTH_BITS``):

  | flag            | ARM / TAKEOFF         | in flight                                  |
  |-----------------|-----------------------|--------------------------------------------|
  | BARO_FAULT      | SENSOR_UNHEALTHY      | FAILSAFE SENSOR: land at land_rate          |
  |                 |                       | (altitude would drift on the accelerometer) |
  | MAG_FAULT       | SENSOR_UNHEALTHY      | no action: the heading continues on the     |
  |                 |                       | gyro and drifts slowly                      |
  | GNSS_FAULT      | SENSOR_UNHEALTHY      | as no fix: GNSS_LOSS after gnss_timeout_ms  |
  | FC_LINK_LOST    | SENSOR_UNHEALTHY      | FAILSAFE SENSOR: land (commands must be     |
  |                 |                       | landing when the link to the F411 returns)  |
  | ESTIMATOR_FAULT | SENSOR_UNHEALTHY      | FAILSAFE SENSOR: land, horizontal loops off |

  The cause clears when the flag clears; the drone still stays in FAILSAFE until commanded.

Landed detection (LANDING, FAILSAFE descending, ABORT): |v_n|, |v_e|, |v_d| below
``cmd.landed_speed`` and (collective ``State.thrust`` below ``cmd.landed_thrust`` × hover
throttle, or altitude below ``cmd.motor_cut_alt``), continuously for ``cmd.landed_time_ms``.
The descending z setpoint pushes the altitude loop's thrust down once the ground stops the
drone, which is what the thrust test sees (it also works on ground above home).

The setpoint
------------
Position setpoints never jump away from the drone: the setpoint is a point that moves, at most
at ``cmd.mission_speed`` horizontally (or the GOTO speed) and ``cmd.climb_rate`` /
``cmd.land_rate`` vertically, along the straight segment from where it is to the target; a
new command starts a new segment from the current setpoint. A waypoint is passed when the
moving setpoint has reached it and the estimate is within ``cmd.waypoint_radius``, so the
setpoint waits at a corner for a lagging drone (a segment ends on a tick; the next one starts
on that tick, so each waypoint costs at most one tick). Descents (LANDING, ABORT, failsafes)
start from the lower of the setpoint and the estimate (a drone that sagged below its
setpoint does not climb first), and move z only. ``vel_n/e/d`` is the
setpoint's own velocity (a feed-forward the controllers may use). With the thesis X/Y gains
a setpoint moving at 1 m/s asks for a tilt of about 1° (a 10 m step would ask 9°, beyond
the ±5° of §4.2.8): ``tests/firmware/test_commander.py`` checks it.

Fixed-point bounds: segment components are clamped to ±2^30 (16384 m) before squaring, so
dn² + de² + dd² < 3·2^60 fits int64; the geofence keeps commanded targets within ±1000 m and
500 m; the time step of one update is clamped to [0, 1 s], so rate·dt fits int32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import IntEnum
from types import MappingProxyType
from typing import Any

from firmware_ref import fixed as fx
from firmware_ref import units
from firmware_ref.params import PARAMS, Params
from protocol import fleet

__all__ = [
    "BATTERY_UNMONITORED",
    "FLEET_RESULT",
    "FLIGHT_FAULTS",
    "FLYING_MODES",
    "GROUND_MODES",
    "LINK_NEVER",
    "MAX_WAYPOINTS",
    "MISSIONS",
    "MISSION_RESUME",
    "PREARM_FAULTS",
    "UPLOAD_MAX_WAYPOINTS",
    "Commander",
    "Failsafe",
    "Mode",
    "Result",
    "Setpoint",
    "State",
    "si_angle",
    "si_length",
]


class Mode(IntEnum):
    """Flight modes; the codes are the fleet telemetry mode codes."""

    DISARMED = 0
    ARMED = 1
    TAKEOFF = 2
    HOLD = 3
    GOTO = 4
    LANDING = 5
    ABORT = 6
    FAILSAFE = 7
    MISSION = 8
    LANDED = 9


GROUND_MODES = frozenset({Mode.DISARMED, Mode.ARMED, Mode.LANDED})
FLYING_MODES = frozenset(set(Mode) - GROUND_MODES)
_FAILSAFE_ELIGIBLE = frozenset({Mode.TAKEOFF, Mode.HOLD, Mode.GOTO, Mode.MISSION})
# modes whose setpoint is in the air: stuck on the ground there is a landing (_grounded)
_GROUNDABLE = frozenset({Mode.HOLD, Mode.GOTO, Mode.MISSION, Mode.FAILSAFE})


class Result(IntEnum):
    """The answer to a command; the value is the fleet ACK result code."""

    ACCEPTED = fleet.ACCEPTED
    ALREADY_IN_MODE = fleet.ALREADY_IN_MODE
    NOT_ARMED = fleet.NOT_ARMED
    BATTERY_LOW = fleet.LOW_BATTERY
    NO_GNSS_FIX = fleet.NO_GNSS_FIX
    BUSY = fleet.BUSY
    INVALID_ARGUMENT = fleet.INVALID_ARGUMENT
    ALREADY_FLYING = fleet.IN_FLIGHT
    NOT_FLYING = fleet.NOT_FLYING
    IN_FAILSAFE = fleet.FAILSAFE_ACTIVE
    SENSOR_UNHEALTHY = fleet.PREARM_FAILED

    @property
    def ok(self) -> bool:
        """True for ACCEPTED and ALREADY_IN_MODE: the drone does what was asked."""
        return self is Result.ACCEPTED or self is Result.ALREADY_IN_MODE


# Result → fleet ACK result code, by name, one to one.
FLEET_RESULT: dict[Result, int] = {
    Result.ACCEPTED: fleet.ACCEPTED,
    Result.ALREADY_IN_MODE: fleet.ALREADY_IN_MODE,
    Result.NOT_ARMED: fleet.NOT_ARMED,
    Result.BATTERY_LOW: fleet.LOW_BATTERY,
    Result.NO_GNSS_FIX: fleet.NO_GNSS_FIX,
    Result.BUSY: fleet.BUSY,
    Result.INVALID_ARGUMENT: fleet.INVALID_ARGUMENT,
    Result.ALREADY_FLYING: fleet.IN_FLIGHT,
    Result.NOT_FLYING: fleet.NOT_FLYING,
    Result.IN_FAILSAFE: fleet.FAILSAFE_ACTIVE,
    Result.SENSOR_UNHEALTHY: fleet.PREARM_FAILED,
}


class Failsafe(IntEnum):
    """Failsafe causes, in increasing priority."""

    NONE = 0
    LINK_LOSS = 1
    GNSS_LOSS = 2
    SENSOR = 3
    BATTERY_LOW = 4
    BATTERY_CRITICAL = 5


_H = fleet.HEALTH_BITS
BARO_FAULT = _H["BARO_FAULT"]
MAG_FAULT = _H["MAG_FAULT"]
GNSS_FAULT = _H["GNSS_FAULT"]
FC_LINK_LOST = _H["FC_LINK_LOST"]
ESTIMATOR_FAULT = _H["ESTIMATOR_FAULT"]
FC_IMU_SCALE = _H["FC_IMU_SCALE"]
PREARM_FAULTS = BARO_FAULT | MAG_FAULT | GNSS_FAULT | FC_LINK_LOST | ESTIMATOR_FAULT | FC_IMU_SCALE
FLIGHT_FAULTS = BARO_FAULT | FC_LINK_LOST | ESTIMATOR_FAULT
_GROUND_LINK_LOST = _H["GROUND_LINK_LOST"]
_BATTERY_LOW = _H["BATTERY_LOW"]
_BATTERY_CRITICAL = _H["BATTERY_CRITICAL"]
_BATTERY_UNMONITORED = _H["BATTERY_UNMONITORED"]
BATTERY_UNMONITORED = -1  # State.battery_v: no voltage sensor (not a voltage: below zero)

LINK_NEVER = -(1 << 62)  # State.link_rx_us before the first ground packet
MAX_WAYPOINTS = 32  # a mission fits a static array in C
UPLOAD_MAX_WAYPOINTS = fleet.MISSION_MAX_ITEMS  # an uploaded mission: one fleet packet
MISSION_RESUME = fleet.MISSION_RESUME  # start_uploaded(first): where the mission stopped

# Built-in missions, NED metres from home. "square": thesis §4.2.6 — take off to −2 m, the
# 10 m × 10 m square (north first), climbing to −4 m at (X, Y) = (10, 10).
MISSIONS: Mapping[str, tuple[tuple[float, float, float], ...]] = MappingProxyType(
    {
        "square": (
            (0.0, 0.0, -2.0),
            (10.0, 0.0, -2.0),
            (10.0, 10.0, -2.0),
            (10.0, 10.0, -4.0),
            (0.0, 10.0, -4.0),
            (0.0, 0.0, -4.0),
        ),
    }
)
_MISSIONS_Q16 = {
    name: tuple(tuple(fx.from_float(c) for c in wp) for wp in wps) for name, wps in MISSIONS.items()
}

_US_PER_S = 1_000_000
_MAX_DT_US = 1_000_000
_DIFF_LIMIT = 1 << 30
_STILL, _SEGMENT, _DESCEND = 0, 1, 2


class State:
    """The inputs of one update; every field a plain int.

    pos_n/e/d (Q16 m, NED from home), vel_n/e/d (Q16 m/s), yaw (Q16 rad), battery_v (Q16
    V), health (fault bits of ``protocol.fleet.HEALTH_BITS``), gnss_ok (1 = a usable 3D
    fix), link_rx_us (time of the last fresh ground-station packet, ``LINK_NEVER`` if none),
    thrust (Q16 collective PWM ratio the altitude loop last commanded: landed detection).
    """

    __slots__ = (
        "battery_v",
        "gnss_ok",
        "health",
        "link_rx_us",
        "pos_d",
        "pos_e",
        "pos_n",
        "thrust",
        "vel_d",
        "vel_e",
        "vel_n",
        "yaw",
    )

    def __init__(
        self,
        pos_n: int = 0,
        pos_e: int = 0,
        pos_d: int = 0,
        vel_n: int = 0,
        vel_e: int = 0,
        vel_d: int = 0,
        yaw: int = 0,
        battery_v: int = 0,
        health: int = 0,
        gnss_ok: int = 0,
        link_rx_us: int = LINK_NEVER,
        thrust: int = 0,
    ) -> None:
        self.pos_n = pos_n
        self.pos_e = pos_e
        self.pos_d = pos_d
        self.vel_n = vel_n
        self.vel_e = vel_e
        self.vel_d = vel_d
        self.yaw = yaw
        self.battery_v = battery_v
        self.health = health
        self.gnss_ok = gnss_ok
        self.link_rx_us = link_rx_us
        self.thrust = thrust

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


class Setpoint:
    """The outputs of one update, for the outer loops and the FC link; every field an int.

    mode (Mode), failsafe (Failsafe cause while in FAILSAFE, else 0), pos_n/e/d (Q16 m,
    NED), vel_n/e/d (Q16 m/s: how the setpoint moves; vel_d > 0 descends), yaw (Q16 rad),
    xy_control (1: the X/Y loops track pos_n/e; 0: hold the attitude level, no position
    loop), motors_armed (1: the FC is armed), motors_cut (1: throttle forced to its minimum,
    controllers held in reset: on the ground, or ABORT near the ground).
    """

    FIELDS = (
        "mode",
        "failsafe",
        "pos_n",
        "pos_e",
        "pos_d",
        "vel_n",
        "vel_e",
        "vel_d",
        "yaw",
        "xy_control",
        "motors_armed",
        "motors_cut",
    )
    __slots__ = FIELDS

    def __init__(self) -> None:
        for name in self.FIELDS:
            setattr(self, name, 0)
        self.motors_cut = 1

    def as_tuple(self) -> tuple[int, ...]:
        return tuple(getattr(self, name) for name in self.FIELDS)

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.FIELDS}


_BAD = -(1 << 40)  # an SI argument that is not a finite number (outside every Q16 range)


def si_length(x: Any) -> int:
    """An SI length or speed as Q16 through whole millimetres (the radio's unit), so a
    script's command and a ground station's give the same value; for anything but a
    finite number a value outside every Q16 range, which every command refuses."""
    mm = units.si_to_mm(x)
    return _BAD if mm is None else units.mm_to_q16(mm)


def si_angle(x: Any) -> int:
    """An SI angle as Q16 through whole centidegrees (the radio's unit); out of range as
    :func:`si_length` for anything but a finite number."""
    cdeg = units.si_to_cdeg(x)
    return _BAD if cdeg is None else units.cdeg_to_q16(cdeg)


def _is_q16(x: Any) -> bool:
    return type(x) is int and fx.INT32_MIN <= x <= fx.INT32_MAX


def _clamp_diff(x: int) -> int:
    return _DIFF_LIMIT if x > _DIFF_LIMIT else -_DIFF_LIMIT if x < -_DIFF_LIMIT else x


def _ms(params: Params, name: str) -> int:
    return int(params[name]) * 1000


class Commander:
    """Modes, commands and failsafes of one drone (see the module doc)."""

    __slots__ = (
        "_abort_rate",
        "_auto_disarm_us",
        "_batt_crit",
        "_batt_low",
        "_batt_low_since",
        "_batt_source",
        "_batt_v",
        "_climb_rate",
        "_cmd_link_us",
        "_crit_v",
        "_cut_alt",
        "_debounce_us",
        "_end_land",
        "_est_d",
        "_est_e",
        "_est_n",
        "_est_vd",
        "_est_ve",
        "_est_vn",
        "_est_yaw",
        "_fs",
        "_fs_land_us",
        "_gnss_bad_since",
        "_gnss_lost",
        "_gnss_ok",
        "_gnss_rate",
        "_gnss_timeout_us",
        "_goto_speed_max",
        "_goto_speed_min",
        "_grounded_since",
        "_have_state",
        "_health",
        "_land_rate",
        "_landed_since",
        "_landed_speed",
        "_landed_thrust",
        "_landed_time_us",
        "_link_land_us",
        "_link_lost",
        "_link_ref",
        "_link_timeout_us",
        "_low_v",
        "_max_alt",
        "_max_radius",
        "_min_alt",
        "_mission_speed",
        "_mode",
        "_mode_since",
        "_motion",
        "_now",
        "_on_uploaded",
        "_radius",
        "_rate",
        "_rate_rem",
        "_seg_acc",
        "_seg_d0",
        "_seg_e0",
        "_seg_end",
        "_seg_hspeed",
        "_seg_len",
        "_seg_n0",
        "_seg_speed",
        "_seg_ud",
        "_seg_ue",
        "_seg_un",
        "_sp",
        "_sp_d",
        "_sp_e",
        "_sp_n",
        "_sp_yaw",
        "_started",
        "_takeoff_alt",
        "_tgt_d",
        "_tgt_e",
        "_tgt_n",
        "_thrust",
        "_up_land",
        "_up_next",
        "_up_speed",
        "_up_wps",
        "_wp_i",
        "_wp_speed",
        "_wps",
        "detail",
    )

    def __init__(self, params: Params | None = None) -> None:
        p = params if params is not None else Params()
        q = fx.from_float
        self._climb_rate = q(p["cmd.climb_rate"])
        self._land_rate = q(p["cmd.land_rate"])
        self._abort_rate = q(p["cmd.abort_rate"])
        self._gnss_rate = q(p["cmd.gnss_loss_rate"])
        self._cut_alt = q(p["cmd.motor_cut_alt"])
        self._landed_speed = q(p["cmd.landed_speed"])
        self._landed_thrust = q(p["cmd.landed_thrust"] * p.hover_throttle)
        self._radius = q(p["cmd.waypoint_radius"])
        self._mission_speed = q(p["cmd.mission_speed"])
        speed = PARAMS["cmd.mission_speed"]
        self._goto_speed_min = q(speed.lo)
        self._goto_speed_max = q(speed.hi)
        self._min_alt = q(p["cmd.min_alt"])
        self._max_alt = q(p["cmd.max_alt"])
        self._max_radius = q(p["cmd.max_radius"])
        self._takeoff_alt = q(p["cmd.takeoff_alt"])
        self._low_v = q(p["cmd.battery_low_v"])
        self._batt_source = p["batt.source"]
        self._crit_v = q(p["cmd.battery_critical_v"])
        self._link_timeout_us = _ms(p, "cmd.link_timeout_ms")
        self._link_land_us = _ms(p, "cmd.link_loss_land_ms")
        self._gnss_timeout_us = _ms(p, "cmd.gnss_timeout_ms")
        self._debounce_us = _ms(p, "cmd.battery_debounce_ms")
        self._landed_time_us = _ms(p, "cmd.landed_time_ms")
        self._auto_disarm_us = _ms(p, "cmd.auto_disarm_ms")
        if not p["cmd.min_alt"] <= p["cmd.takeoff_alt"] <= p["cmd.max_alt"]:
            raise ValueError(
                f"parameter cmd.takeoff_alt: {p['cmd.takeoff_alt']!r} m is outside "
                f"[cmd.min_alt, cmd.max_alt] = [{p['cmd.min_alt']}, {p['cmd.max_alt']}] m"
            )
        if p["cmd.min_alt"] > p["cmd.max_alt"]:
            raise ValueError("parameter cmd.min_alt is above cmd.max_alt")
        self._sp = Setpoint()
        self.reset()

    def reset(self) -> None:
        """Back to the boot state: DISARMED, no estimate yet, every latch cleared."""
        self._mode = Mode.DISARMED
        self._mode_since = 0
        self._fs = Failsafe.NONE
        self._fs_land_us = 0
        self._now = 0
        self._started = False
        self._have_state = False
        self._est_n = self._est_e = self._est_d = 0
        self._est_vn = self._est_ve = self._est_vd = 0
        self._est_yaw = 0
        self._health = 0
        self._batt_v = 0
        self._gnss_ok = 0
        self._thrust = 0
        self._batt_low = False
        self._batt_crit = False
        self._batt_low_since: int | None = None
        self._gnss_bad_since: int | None = None
        self._gnss_lost = False
        self._link_ref = LINK_NEVER
        self._link_lost = False
        self._cmd_link_us = LINK_NEVER
        self._landed_since: int | None = None
        self._grounded_since: int | None = None
        self._sp_n = self._sp_e = self._sp_d = self._sp_yaw = 0
        self._motion = _STILL
        self._rate = 0
        self._rate_rem = 0
        self._tgt_n = self._tgt_e = self._tgt_d = 0
        self._seg_n0 = self._seg_e0 = self._seg_d0 = 0
        self._seg_un = self._seg_ue = self._seg_ud = 0
        self._seg_len = self._seg_acc = self._seg_end = 0
        self._seg_speed = self._seg_hspeed = 0
        self._wps: tuple[tuple[int, int, int], ...] = ()
        self._wp_i = 0
        self._wp_speed = self._mission_speed
        self._end_land = False  # the mission flown ends LANDING (else HOLD)
        # the uploaded mission (MISSION_UPLOAD), kept in RAM: a restart forgets it
        self._up_wps: tuple[tuple[int, int, int], ...] = ()
        self._up_speed = self._mission_speed
        self._up_land = False
        self._up_next = 0  # the waypoint it flies to, or resumes at
        self._on_uploaded = False  # the mission flown is the uploaded one
        self.detail = 0
        sp = self._sp
        for name in Setpoint.FIELDS:
            setattr(sp, name, 0)
        sp.motors_cut = 1

    # -- introspection ---------------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def failsafe(self) -> Failsafe:
        """The cause of the current FAILSAFE (NONE in other modes)."""
        return self._fs if self._mode is Mode.FAILSAFE else Failsafe.NONE

    @property
    def setpoint(self) -> Setpoint:
        """The last output (the object :meth:`update` fills in place)."""
        return self._sp

    @property
    def mission_index(self) -> int:
        """Index of the waypoint the mission is flying to (its length once finished)."""
        return self._wp_i

    @property
    def mission_progress(self) -> int:
        """The uploaded mission's waypoint the drone flies to (or resumes at); its length
        once finished."""
        return self._up_next

    @property
    def mission_count(self) -> int:
        """The uploaded mission's waypoints (0: none)."""
        return len(self._up_wps)

    @property
    def faults(self) -> int:
        """The health bits the commander owns (GROUND_LINK_LOST, BATTERY_LOW/CRITICAL,
        BATTERY_UNMONITORED)."""
        bits = _GROUND_LINK_LOST if self._link_lost else 0
        if self._batt_v == BATTERY_UNMONITORED:
            bits |= _BATTERY_UNMONITORED
        if self._batt_low:
            bits |= _BATTERY_LOW
        if self._batt_crit:
            bits |= _BATTERY_CRITICAL
        return bits

    # -- commands ----------------------------------------------------------------------------

    def arm(self) -> Result:
        """Arm on the ground (pre-arm checks)."""
        m = self._mode
        if m in FLYING_MODES:
            return self._answer(Result.ALREADY_FLYING)
        if m is not Mode.DISARMED:
            return self._answer(Result.ALREADY_IN_MODE)
        refusal = self._prearm()
        if refusal is not None:
            return refusal
        self._set_mode(Mode.ARMED)
        return self._accept()

    def disarm(self) -> Result:
        """Disarm on the ground; refused while airborne."""
        m = self._mode
        if m in FLYING_MODES:
            return self._answer(Result.ALREADY_FLYING)
        if m is Mode.DISARMED:
            return self._answer(Result.ALREADY_IN_MODE)
        self._set_mode(Mode.DISARMED)
        return self._accept()

    def takeoff(self, alt: float | None = None) -> Result:
        """Climb to ``alt`` metres above home (default ``cmd.takeoff_alt``), then HOLD."""
        return self.takeoff_q16(None if alt is None else si_length(alt))

    def takeoff_q16(self, alt: int | None = None) -> Result:
        """:meth:`takeoff` with ``alt`` in Q16 metres (the radio's path: integer only)."""
        m = self._mode
        if m is Mode.DISARMED:
            return self._answer(Result.NOT_ARMED)
        if m is Mode.ABORT:
            return self._answer(Result.BUSY)
        if m in FLYING_MODES and m is not Mode.TAKEOFF:
            return self._answer(Result.ALREADY_FLYING)
        a = self._takeoff_alt if alt is None else alt
        if not _is_q16(a) or not self._min_alt <= a <= self._max_alt:
            return self._answer(Result.INVALID_ARGUMENT)
        target_d = -a
        if m is Mode.TAKEOFF:
            if target_d == self._tgt_d:
                return self._answer(Result.ALREADY_IN_MODE)
            self._start_segment(self._sp_n, self._sp_e, target_d, self._mission_speed)
            return self._accept()
        refusal = self._prearm()
        if refusal is not None:
            return refusal
        if not self._gnss_ok:
            return self._answer(Result.NO_GNSS_FIX)
        self._sp_n, self._sp_e, self._sp_d = self._est_n, self._est_e, self._est_d
        self._sp_yaw = self._est_yaw
        self._set_mode(Mode.TAKEOFF)
        self._start_segment(self._sp_n, self._sp_e, target_d, self._mission_speed)
        return self._accept()

    def land(self) -> Result:
        """Land where the drone is, at ``cmd.land_rate``."""
        m = self._mode
        if m in GROUND_MODES:
            return self._answer(Result.NOT_FLYING)
        if m is Mode.ABORT:
            return self._answer(Result.BUSY)
        if m is Mode.LANDING:
            return self._answer(Result.ALREADY_IN_MODE)
        self._set_mode(Mode.LANDING)
        self._descend(self._land_rate)
        return self._accept()

    def abort(self) -> Result:
        """Emergency landing: descend at ``cmd.abort_rate``, cut the motors near the ground."""
        m = self._mode
        if m in GROUND_MODES:
            return self._answer(Result.NOT_FLYING)
        if m is Mode.ABORT:
            return self._answer(Result.ALREADY_IN_MODE)
        self._set_mode(Mode.ABORT)
        self._descend(self._abort_rate)
        return self._accept()

    def goto(
        self,
        n: float,
        e: float,
        d: float,
        yaw: float | None = None,
        speed: float | None = None,
    ) -> Result:
        """Fly to the NED point (n, e, d) metres from home (d negative above home) at
        ``speed`` m/s horizontally (default ``cmd.mission_speed``), heading ``yaw`` rad
        (default: keep)."""
        return self.goto_q16(
            si_length(n), si_length(e), si_length(d),
            None if yaw is None else si_angle(yaw),
            None if speed is None else si_length(speed),
        )  # fmt: skip

    def goto_q16(
        self, n: int, e: int, d: int, yaw: int | None = None, speed: int | None = None
    ) -> Result:
        """:meth:`goto` in Q16 metres, radians and m/s (the radio's path: integer only)."""
        refusal = self._flight_command_mode()
        if refusal is not None:
            return refusal
        target = self._inside_q16(n, e, d)
        yaw_q = self._sp_yaw if yaw is None else yaw
        speed_q = self._mission_speed if speed is None else speed
        if (
            target is None
            or not _is_q16(yaw_q)
            or not -fx.PI <= yaw_q <= fx.PI
            or not _is_q16(speed_q)
            or not self._goto_speed_min <= speed_q <= self._goto_speed_max
        ):
            return self._answer(Result.INVALID_ARGUMENT)
        if (
            self._mode is Mode.GOTO
            and target == (self._tgt_n, self._tgt_e, self._tgt_d)
            and yaw_q == self._sp_yaw
            and speed_q == self._seg_hspeed
        ):
            return self._answer(Result.ALREADY_IN_MODE)
        refusal = self._flight_checks()
        if refusal is not None:
            return refusal
        self._set_mode(Mode.GOTO)
        self._sp_yaw = yaw_q
        self._wps = (target,)
        self._wp_i = 0
        self._on_uploaded = False
        self._start_segment(*target, speed_q)
        return self._accept()

    def start_mission(self, mission: str | Sequence[Sequence[float]]) -> Result:
        """Fly a mission: a name of ``MISSIONS`` or a list of 1..``MAX_WAYPOINTS`` NED
        waypoints (metres from home), at ``cmd.mission_speed``; HOLD at the last one."""
        refusal = self._flight_command_mode()
        if refusal is not None:
            return refusal
        wps = self._parse_mission(mission)
        if wps is None:
            return self._answer(Result.INVALID_ARGUMENT)
        if self._mode is Mode.MISSION and wps == self._wps:
            return self._answer(Result.ALREADY_IN_MODE)
        refusal = self._flight_checks()
        if refusal is not None:
            return refusal
        self._fly(wps, 0, self._mission_speed, False)
        self._on_uploaded = False
        return self._accept()

    def upload_mission(
        self,
        mission: Sequence[Sequence[float]],
        speed: float | None = None,
        land: bool = False,
    ) -> Result:
        """Store a mission of 0..``UPLOAD_MAX_WAYPOINTS`` NED waypoints (metres from home;
        none clears it) for :meth:`start_uploaded`, flown at ``speed`` m/s (default
        ``cmd.mission_speed``) and ending in HOLD, or LANDING at the last one if ``land``."""
        try:
            wps = [tuple(si_length(c) for c in wp) for wp in mission]
        except TypeError:
            wps = None  # type: ignore[assignment]
        return self.upload_mission_q16(wps, None if speed is None else si_length(speed), land)

    def upload_mission_q16(
        self,
        mission: Sequence[Sequence[int]] | None,
        speed: int | None = None,
        land: bool = False,
    ) -> Result:
        """:meth:`upload_mission` with Q16 waypoints and speed (the radio's path)."""
        if self._mode is Mode.ABORT or self._mode is Mode.MISSION:
            return self._answer(Result.BUSY)
        if mission is None:
            return self._answer(Result.INVALID_ARGUMENT)
        count = len(mission)
        if count == 0:
            wps: tuple[tuple[int, int, int], ...] | None = ()
        elif count > UPLOAD_MAX_WAYPOINTS:
            wps = None
        else:
            wps = self._checked(mission)
        speed_q = self._mission_speed if speed is None else speed
        if (
            wps is None
            or not _is_q16(speed_q)
            or not self._goto_speed_min <= speed_q <= self._goto_speed_max
        ):
            return self._answer(Result.INVALID_ARGUMENT)
        land = bool(land)
        if (wps, speed_q, land) == (self._up_wps, self._up_speed, self._up_land):
            return self._answer(Result.ALREADY_IN_MODE)
        self._up_wps, self._up_speed, self._up_land = wps, speed_q, land
        self._up_next = 0
        return self._accept()

    def start_uploaded(self, first: int = MISSION_RESUME) -> Result:
        """Fly the uploaded mission from waypoint ``first`` (0-based), or from where it
        stopped (``MISSION_RESUME``; from the start once it finished)."""
        refusal = self._flight_command_mode()
        if refusal is not None:
            return refusal
        count = len(self._up_wps)
        if first == MISSION_RESUME:
            first = self._up_next if self._up_next < count else 0
            resumed = True
        else:
            resumed = False
        if isinstance(first, bool) or not isinstance(first, int) or not 0 <= first < count:
            return self._answer(Result.INVALID_ARGUMENT)
        if self._mode is Mode.MISSION and self._on_uploaded and (resumed or first == self._wp_i):
            return self._answer(Result.ALREADY_IN_MODE)
        refusal = self._flight_checks()
        if refusal is not None:
            return refusal
        self._fly(self._up_wps, first, self._up_speed, self._up_land)
        self._on_uploaded = True
        self._up_next = first
        return self._accept()

    # -- command helpers -------------------------------------------------------------------

    def _answer(self, result: Result, detail: int = 0) -> Result:
        self.detail = detail
        return result

    def _accept(self) -> Result:
        # An accepted command came over the ground link: it counts as a fresh packet.
        self._cmd_link_us = self._now
        self._link_lost = False
        return self._answer(Result.ACCEPTED)

    def _battery_mv(self) -> int:
        mv = fx.muldiv(self._batt_v, 1000, fx.ONE)
        return mv if mv > 0 else 0

    def _prearm(self) -> Result | None:
        if not self._have_state:
            return self._answer(Result.SENSOR_UNHEALTHY, ESTIMATOR_FAULT)
        bad = self._health & PREARM_FAULTS
        if bad:
            return self._answer(Result.SENSOR_UNHEALTHY, bad)
        v = self._batt_v
        if v == 0:
            return self._answer(Result.BUSY)  # no battery reading yet: still starting
        if v != BATTERY_UNMONITORED and (self._batt_low or v < self._low_v):
            return self._answer(Result.BATTERY_LOW, self._battery_mv())
        return None

    def _flight_command_mode(self) -> Result | None:
        m = self._mode
        if m is Mode.DISARMED:
            return self._answer(Result.NOT_ARMED)
        if m in GROUND_MODES:
            return self._answer(Result.NOT_FLYING)
        if m is Mode.ABORT:
            return self._answer(Result.BUSY)
        return None

    def _flight_checks(self) -> Result | None:
        bad = self._health & FLIGHT_FAULTS
        if self._mode is Mode.FAILSAFE and (bad or self._batt_low or not self._gnss_ok):
            return self._answer(Result.IN_FAILSAFE, self._health | self.faults)
        if bad:
            return self._answer(Result.SENSOR_UNHEALTHY, bad)
        if self._batt_low:
            return self._answer(Result.BATTERY_LOW, self._battery_mv())
        if not self._gnss_ok:
            return self._answer(Result.NO_GNSS_FIX)
        return None

    def _inside_q16(self, n: Any, e: Any, d: Any) -> tuple[int, int, int] | None:
        """A Q16 NED waypoint if it is one and inside the geofence, else None."""
        if not (_is_q16(n) and _is_q16(e) and _is_q16(d)):
            return None
        return self._inside(n, e, d)

    def _checked(self, mission: Sequence[Any]) -> tuple[tuple[int, int, int], ...] | None:
        """Q16 waypoints, each a 3-sequence inside the geofence, or None."""
        out = []
        for wp in mission:
            try:
                if len(wp) != 3:
                    return None
            except TypeError:
                return None
            checked = self._inside_q16(*wp)
            if checked is None:
                return None
            out.append(checked)
        return tuple(out)

    def _inside(self, n: int, e: int, d: int) -> tuple[int, int, int] | None:
        if not -self._max_alt <= d <= -self._min_alt:
            return None
        r = self._max_radius
        if not (-r <= n <= r and -r <= e <= r) or n * n + e * e > r * r:
            return None
        return (n, e, d)

    def _parse_mission(self, mission: Any) -> tuple[tuple[int, int, int], ...] | None:
        if isinstance(mission, str):
            wps = _MISSIONS_Q16.get(mission)
            if wps is None:
                return None
            return self._checked(wps)
        try:
            count = len(mission)
        except TypeError:
            return None
        if not 1 <= count <= MAX_WAYPOINTS:
            return None
        try:
            return self._checked([tuple(si_length(c) for c in wp) for wp in mission])
        except TypeError:
            return None

    # -- motion ------------------------------------------------------------------------------

    def _fly(self, wps: tuple[tuple[int, int, int], ...], first: int, speed: int,
             land: bool) -> None:  # fmt: skip
        """MISSION along ``wps`` from waypoint ``first``."""
        self._set_mode(Mode.MISSION)
        self._wps = wps
        self._wp_i = first
        self._wp_speed = speed
        self._end_land = land
        self._start_segment(*wps[first], speed)

    def _set_mode(self, mode: Mode) -> None:
        self._mode = mode
        self._mode_since = self._now
        self._landed_since = None
        self._grounded_since = None
        if mode is not Mode.FAILSAFE:
            self._fs = Failsafe.NONE
        if mode in GROUND_MODES:
            self._motion = _STILL

    def _start_segment(self, tn: int, te: int, td: int, v_h: int) -> None:
        """Move the setpoint from where it is to (tn, te, td): at most v_h horizontally,
        climb_rate up, land_rate down."""
        n0, e0, d0 = self._sp_n, self._sp_e, self._sp_d
        self._tgt_n, self._tgt_e, self._tgt_d = tn, te, td
        self._seg_hspeed = v_h
        dn = _clamp_diff(fx.sub(tn, n0))
        de = _clamp_diff(fx.sub(te, e0))
        dd = _clamp_diff(fx.sub(td, d0))
        h2 = dn * dn + de * de  # < 2^61
        length = fx.isqrt(h2 + dd * dd)
        if length == 0:
            self._motion = _STILL
            self._sp_n, self._sp_e, self._sp_d = tn, te, td
            return
        horizontal = fx.isqrt(h2)
        speed = fx.INT32_MAX
        if horizontal > 0:
            speed = min(speed, fx.muldiv(v_h, length, horizontal))
        if dd != 0:
            v_z = self._climb_rate if dd < 0 else self._land_rate
            speed = min(speed, fx.muldiv(v_z, length, dd if dd > 0 else -dd))
        self._seg_n0, self._seg_e0, self._seg_d0 = n0, e0, d0
        self._seg_un = fx.div(dn, length)
        self._seg_ue = fx.div(de, length)
        self._seg_ud = fx.div(dd, length)
        self._seg_len = length
        self._seg_acc = 0
        self._seg_end = length * _US_PER_S
        self._seg_speed = speed
        self._motion = _SEGMENT

    def _descend(self, rate: int) -> None:
        """Move z down at ``rate`` from the lower of the setpoint and the estimate."""
        if self._est_d > self._sp_d:
            self._sp_d = self._est_d
        self._rate = rate
        self._rate_rem = 0
        self._motion = _DESCEND

    def _hold(self) -> None:
        self._motion = _STILL

    def _advance(self, dt: int) -> None:
        sp = self._sp
        motion = self._motion
        if motion == _SEGMENT:
            # Progress in Q16·µs (int64, < 2^31·2^20 per step, < 2^52 in all): one
            # truncation per position, none accumulated over the segment.
            acc = self._seg_acc + self._seg_speed * dt
            if acc >= self._seg_end:
                self._sp_n, self._sp_e, self._sp_d = self._tgt_n, self._tgt_e, self._tgt_d
                self._motion = _STILL
                sp.vel_n = sp.vel_e = sp.vel_d = 0
                return
            self._seg_acc = acc
            s = acc // _US_PER_S  # acc >= 0: floor is C's truncation
            self._sp_n = fx.add(self._seg_n0, fx.mul(self._seg_un, s))
            self._sp_e = fx.add(self._seg_e0, fx.mul(self._seg_ue, s))
            self._sp_d = fx.add(self._seg_d0, fx.mul(self._seg_ud, s))
            v = self._seg_speed
            sp.vel_n = fx.mul(self._seg_un, v)
            sp.vel_e = fx.mul(self._seg_ue, v)
            sp.vel_d = fx.mul(self._seg_ud, v)
        elif motion == _DESCEND:
            # The remainder carries the sub-LSB part, so the mean rate is exact.
            step, self._rate_rem = divmod(self._rate_rem + self._rate * dt, _US_PER_S)
            self._sp_d = fx.add(self._sp_d, step)
            sp.vel_n = sp.vel_e = 0
            sp.vel_d = self._rate
        else:
            sp.vel_n = sp.vel_e = sp.vel_d = 0

    def _near(self, n: int, e: int, d: int) -> bool:
        """Is the estimate within waypoint_radius of (n, e, d)?"""
        r = self._radius
        dn = fx.sub(self._est_n, n)
        de = fx.sub(self._est_e, e)
        dd = fx.sub(self._est_d, d)
        if not (-r <= dn <= r and -r <= de <= r and -r <= dd <= r):
            return False
        return dn * dn + de * de + dd * dd <= r * r

    def _landed(self, now: int) -> bool:
        """Landed detection, with its hold time."""
        s = self._landed_speed
        still = -s < self._est_vn < s and -s < self._est_ve < s and -s < self._est_vd < s
        low = self._thrust < self._landed_thrust or self._est_d > -self._cut_alt
        if not (still and low):
            self._landed_since = None
            return False
        if self._landed_since is None:
            self._landed_since = now
        return now - self._landed_since >= self._landed_time_us

    def _grounded(self, now: int) -> bool:
        """Stuck on the ground in a mode that should be flying (a drop, a crash, motors
        that do not lift): no vertical speed, below half ``cmd.min_alt``, the setpoint more
        than ``cmd.waypoint_radius`` above, and the thrust not low (the landing's own
        detection), for ``cmd.landed_time_ms``. The horizontal speed is not asked: after a
        crash the FC's attitude, and with it the horizontal estimate, can take seconds to
        settle while the drone lies still."""
        s = self._landed_speed
        still = -s < self._est_vd < s
        low = self._est_d > -(self._min_alt >> 1)
        wants_up = self._sp_d < self._est_d - self._radius
        if not (still and low and wants_up and self._thrust >= self._landed_thrust):
            self._grounded_since = None
            return False
        if self._grounded_since is None:
            self._grounded_since = now
        return now - self._grounded_since >= self._landed_time_us

    def _enter_failsafe(self, cause: Failsafe) -> None:
        escalation = self._mode is Mode.FAILSAFE
        self._mode = Mode.FAILSAFE
        self._fs = cause
        if not escalation:
            self._mode_since = self._now
        self._landed_since = None
        if cause is Failsafe.LINK_LOSS:
            self._fs_land_us = self._link_ref + self._link_timeout_us + self._link_land_us
            self._hold()
        elif cause is Failsafe.GNSS_LOSS:
            self._descend(self._gnss_rate)
        else:
            self._descend(self._land_rate)

    # -- the tick ------------------------------------------------------------------------------

    def update(self, now_us: int, state: State) -> Setpoint:
        """One tick: read ``state``, run monitors, modes and failsafes; return the setpoint
        (the same object every call, filled in place)."""
        dt = now_us - self._now if self._started else 0
        dt = 0 if dt < 0 else _MAX_DT_US if dt > _MAX_DT_US else dt
        self._now = now = now_us
        self._started = True
        self._have_state = True
        self._est_n, self._est_e, self._est_d = state.pos_n, state.pos_e, state.pos_d
        self._est_vn, self._est_ve, self._est_vd = state.vel_n, state.vel_e, state.vel_d
        self._est_yaw = state.yaw
        self._thrust = state.thrust
        health = self._health = state.health
        v = state.battery_v if self._batt_source else BATTERY_UNMONITORED
        self._batt_v = v

        # Monitors (0: no reading yet, before the FC link's first MSP_ANALOG, and
        # BATTERY_UNMONITORED: nothing to act on; pre-arm tells them apart)
        if v <= 0:
            pass
        elif v < self._crit_v:
            self._batt_crit = True
            self._batt_low = True
        if 0 < v < self._low_v:
            if self._batt_low_since is None:
                self._batt_low_since = now
            if now - self._batt_low_since >= self._debounce_us:
                self._batt_low = True
        else:
            self._batt_low_since = None
        gnss_ok = 1 if state.gnss_ok and not health & GNSS_FAULT else 0
        self._gnss_ok = gnss_ok
        if gnss_ok:
            self._gnss_bad_since = None
            self._gnss_lost = False
        else:
            if self._gnss_bad_since is None:
                self._gnss_bad_since = now
            if now - self._gnss_bad_since >= self._gnss_timeout_us:
                self._gnss_lost = True
        link_ref = state.link_rx_us
        if self._cmd_link_us > link_ref:
            link_ref = self._cmd_link_us
        self._link_ref = link_ref
        self._link_lost = now - link_ref >= self._link_timeout_us

        # Modes
        self._advance(dt)
        m = self._mode
        if m is Mode.TAKEOFF:
            if self._motion == _STILL:
                err = fx.sub(self._est_d, self._tgt_d)
                if -self._radius <= err <= self._radius:
                    self._set_mode(Mode.HOLD)
        elif m is Mode.MISSION:
            if self._motion == _STILL and self._near(self._tgt_n, self._tgt_e, self._tgt_d):
                self._wp_i += 1
                if self._on_uploaded:
                    self._up_next = self._wp_i
                if self._wp_i < len(self._wps):
                    self._start_segment(*self._wps[self._wp_i], self._wp_speed)
                elif self._end_land:
                    self._set_mode(Mode.LANDING)
                    self._descend(self._land_rate)
                else:
                    self._set_mode(Mode.HOLD)
        elif m is Mode.ABORT:
            if self._est_d > -self._cut_alt or self._landed(now):
                self._set_mode(Mode.DISARMED)
        elif m is Mode.LANDING:
            if self._landed(now):
                self._set_mode(Mode.LANDED)
        elif m is Mode.FAILSAFE:
            if self._motion == _DESCEND:
                if self._landed(now):
                    self._set_mode(Mode.LANDED)
            elif self._fs is Failsafe.LINK_LOSS and now >= self._fs_land_us:
                self._descend(self._land_rate)
                self._sp.vel_d = self._land_rate
        elif (m is Mode.ARMED or m is Mode.LANDED) and (
            now - self._mode_since >= self._auto_disarm_us
        ):
            self._set_mode(Mode.DISARMED)
        if self._mode in _GROUNDABLE and self._motion != _DESCEND and self._grounded(now):
            self._set_mode(Mode.LANDED)  # motors cut; DISARMED after cmd.auto_disarm_ms

        # Failsafes
        m = self._mode
        if m in _FAILSAFE_ELIGIBLE or m is Mode.FAILSAFE:
            if self._batt_crit:
                cause = Failsafe.BATTERY_CRITICAL
            elif self._batt_low:
                cause = Failsafe.BATTERY_LOW
            elif health & FLIGHT_FAULTS:
                cause = Failsafe.SENSOR
            elif self._gnss_lost:
                cause = Failsafe.GNSS_LOSS
            elif self._link_lost:
                cause = Failsafe.LINK_LOSS
            else:
                cause = Failsafe.NONE
            if cause and (m is not Mode.FAILSAFE or cause > self._fs):
                self._enter_failsafe(cause)
                if self._motion == _DESCEND:
                    self._sp.vel_d = self._rate
                else:
                    self._sp.vel_n = self._sp.vel_e = self._sp.vel_d = 0

        # Output
        sp = self._sp
        m = self._mode
        sp.mode = int(m)
        if m in GROUND_MODES:
            sp.failsafe = 0
            sp.vel_n = sp.vel_e = sp.vel_d = 0
            sp.xy_control = 0
            sp.motors_armed = 0 if m is Mode.DISARMED else 1
            sp.motors_cut = 1
            return sp
        sp.failsafe = int(self._fs) if m is Mode.FAILSAFE else 0
        sp.pos_n, sp.pos_e, sp.pos_d = self._sp_n, self._sp_e, self._sp_d
        sp.yaw = self._sp_yaw
        sp.xy_control = 0 if self._gnss_lost or health & ESTIMATOR_FAULT else 1
        sp.motors_armed = 1
        sp.motors_cut = 0
        return sp
