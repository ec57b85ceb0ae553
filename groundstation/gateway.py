"""The MAVLink gateway: every drone of the fleet as its own MAVLink system.

``corequad-gs gateway --mavlink udpout:127.0.0.1:14550`` lets MAVLink ground stations
(QGroundControl, MAVProxy, pymavlink scripts) watch and command the fleet. It drives a
:class:`groundstation.link.GroundStation` and speaks MAVLink 2 (common dialect, through
:mod:`protocol.mavlink` and pymavlink) on one or more UDP endpoints.

Identity: drone ``N`` of the fleet is MAVLink system ``N`` (1..254), component
MAV_COMP_ID_AUTOPILOT1, each with its own sequence counter. A drone is presented once its
mode is known (first TELEMETRY or HEARTBEAT) and for as long as it is not silent
(``groundstation.fleet.SILENT_AFTER_S``): a drone the fleet stops hearing stops
heartbeating, so the ground station shows the link lost.

What each system sends (``rate_hz``, default 5 Hz, for all but HEARTBEAT):

- HEARTBEAT at 1 Hz as an ArduCopter (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA), so
  that MAVProxy and QGroundControl name the modes: ``custom_mode`` is ArduCopter's mode
  number for the fleet mode (:data:`COPTER_MODE_FOR`: DISARMED, ARMED, TAKEOFF, GOTO →
  GUIDED; HOLD → LOITER; LAND, ABORT, FAILSAFE, LANDED → LAND; MISSION → AUTO);
  ``base_mode`` = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, plus MAV_MODE_FLAG_SAFETY_ARMED in every
  mode but DISARMED; ``system_status`` STANDBY on the ground (DISARMED, ARMED, LANDED),
  ACTIVE flying (TAKEOFF, HOLD, GOTO, LAND, MISSION), CRITICAL in ABORT and FAILSAFE, UNINIT
  for a mode this version does not know.
- From the latest TELEMETRY, while it is younger than ``TELEMETRY_STALE_S``:
  EXTENDED_SYS_STATE (the landed state of its mode, :data:`LANDED_STATE`),
  ATTITUDE (rad, and the body rates in rad/s), LOCAL_POSITION_NED (the
  drone's home frame, m and m/s), SYS_STATUS (battery mV; remaining % or -1 when unknown;
  current -1; sensor bitmaps from the health flags, :data:`HEALTH_SENSORS`;
  ``drop_rate_comm`` from the link quality the ground station measures), GPS_RAW_INT
  (fix type and satellites; the telemetry carries no raw fix, so lat/lon/alt are the fused
  position, or 0 without a home or a 2D/3D fix; eph/epv unknown) and, once the drone's
  HEARTBEAT has given a geodetic home, GLOBAL_POSITION_INT (home + NED offset, see
  :func:`ned_to_geodetic`; ``relative_alt`` = -down; velocities NED cm/s; heading = yaw).

Commands (COMMAND_LONG to system N, component 0 or MAV_COMP_ID_AUTOPILOT1):

- MAV_CMD_NAV_TAKEOFF → fleet TAKEOFF, param7 = metres above home (the fleet's take-off
  altitude; NaN = the drone's default ``cmd.takeoff_alt``; 0, negative or not finite:
  DENIED at once); params 1–6 ignored.
- MAV_CMD_NAV_LAND → fleet LAND (land where it is: the location params are ignored).
- MAV_CMD_COMPONENT_ARM_DISARM → param1 1: ARM, 0: DISARM, anything else DENIED at once;
  param2 21196 (force) with a disarm is the emergency stop, fleet ABORT; a forced arm is an
  ARM (the drone's own checks always apply). MAV_CMD_DO_FLIGHTTERMINATION param1 1 → ABORT.
- MAV_CMD_DO_SET_MODE (and the SET_MODE message, answered by STATUSTEXT only) with
  ArduCopter's custom modes: LAND → fleet LAND; LOITER, BRAKE, POSHOLD → ACCEPTED at once
  in HOLD (shown as LOITER) or on the ground, else a GOTO to where the drone is; GUIDED → a
  GOTO to where it is from HOLD or MISSION (GOTO is shown as GUIDED), else ACCEPTED at once;
  AUTO → fleet MISSION_START resuming the stored mission where it stopped; any other (RTL,
  STABILIZE…) UNSUPPORTED.
- MAV_CMD_MISSION_START → fleet MISSION_START from item param1 (0 or 1: the first waypoint;
  item 0 is home); param2 (the last item) is ignored.
- The mission protocol (upload, download, clear, progress: MISSION_COUNT, MISSION_ITEM_INT,
  MISSION_REQUEST_LIST, MISSION_CURRENT, MISSION_ITEM_REACHED…) over the fleet's
  MISSION_UPLOAD: :mod:`groundstation.mavlink_mission` says what a mission may hold.
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with a position → fleet GOTO (the
  drone's home frame, as LOCAL_POSITION_NED); it has no COMMAND_ACK: a refusal is a STATUSTEXT.
- A geodetic goto → fleet GOTO to the point's NED offset from the drone's home
  (:func:`geodetic_to_ned`), altitude above home (MAV_FRAME_GLOBAL_RELATIVE_ALT[_INT]) or
  above mean sea level (MAV_FRAME_GLOBAL[_INT]); without a home yet it is refused
  (TEMPORARILY_REJECTED), other frames DENIED. As ArduCopter takes it: COMMAND_INT
  MAV_CMD_DO_REPOSITION (x, y degE7, z m; COMMAND_ACK; in a COMMAND_LONG:
  MAV_RESULT_COMMAND_INT_ONLY), SET_POSITION_TARGET_GLOBAL_INT with a position (no ACK),
  and MISSION_ITEM_INT with ``current`` 2, the "guided-mode waypoint" MAVProxy's ``guided
  LAT LON ALT`` sends (answered with MISSION_ACK, ACCEPTED or ERROR, after the drone's ACK;
  any other MISSION_ITEM_INT belongs to a mission upload).
- MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION (148) or HOME_POSITION (242),
  MAV_CMD_GET_HOME_POSITION, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES → the message, then
  ACCEPTED (HOME_POSITION: TEMPORARILY_REJECTED while the drone has no home).
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ → one read-only PARAM_VALUE, SYSID_THISMAV (the
  fleet protocol reads no drone parameters yet).
- any other command → COMMAND_ACK MAV_RESULT_UNSUPPORTED at once; COMMAND_INT →
  MAV_RESULT_COMMAND_LONG_ONLY for the commands above, else UNSUPPORTED.

The COMMAND_ACK (from system N, to the requester's system and component) comes after the
drone's own ACK (the fleet retries until then, up to ``command_timeout``):
ACCEPTED/ALREADY_IN_MODE → MAV_RESULT_ACCEPTED; BUSY, NO_GNSS_FIX, STALE_COMMAND →
MAV_RESULT_TEMPORARILY_REJECTED; UNSUPPORTED → MAV_RESULT_UNSUPPORTED; every other
refusal → MAV_RESULT_DENIED; no ACK by the deadline → MAV_RESULT_FAILED; superseded by
another command to the drone → MAV_RESULT_FAILED, except when the newer one is the same
MAV_CMD from the same requester (its ACK answers both). ``result_param2`` carries the
fleet ACK result code (``protocol.fleet.RESULT_NAMES``; 0 when there was no ACK). A refusal
or failure is also told in a STATUSTEXT (warning) from that system, with the reason.
A COMMAND_LONG repeated (same command and parameters, any ``confirmation``) while the first
is pending starts nothing new: the pending one answers. ``target_system`` 0 addresses every
drone the fleet knows, each answering as itself. A system id the fleet does not know gets
no answer, as no MAVLink system is there (the ground station times out). Messages that
claim to come from a presented system (our own traffic looped back) are ignored.

Endpoints (``--mavlink``, repeatable; every outgoing frame goes to all of them):
``udpout:HOST:PORT`` sends to HOST:PORT (QGroundControl listens on 14550) and takes
replies from HOST's address only; ``udpin:HOST:PORT`` (alias ``udp:``) binds HOST:PORT
and sends to every peer heard in the last ``PEER_TIMEOUT_S``. One MAVLink frame per
datagram. IPv4 only. MAVLink carries no authentication: anyone who can reach an endpoint
can command the fleet, so keep it on loopback or a trusted network.

The ``.tlog`` (``--tlog``, default ``corequad-gateway.tlog``, appended): every frame sent
and every message received, each preceded by its wall-clock time as an 8-byte big-endian
count of µs since the UNIX epoch with the low two bits cleared (the link id, 0) — the
format ``mavutil`` writes with ``setup_logfile`` (MAVProxy ``--logfile``) and reads back
with ``mavutil.mavlink_connection("file.tlog")``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from firmware_ref.params import PARAMS
from groundstation.diagnosis import problem_kind
from groundstation.fleet import (
    ACKED,
    DEFAULT_TIMEOUT_S,
    NO_ANSWER,
    SUPERSEDED,
    CommandHandle,
    DroneResult,
    DroneState,
    describe_detail,
    result_name,
)
from groundstation.geodesy import geodetic_to_ned, ned_to_geodetic
from groundstation.link import GroundStation
from groundstation.mavlink_mission import MissionServer
from groundstation.service import FleetService, ServiceError, format_address
from groundstation.session import (
    PROG,
    Session,
    SessionError,
    SessionOptions,
    add_service_options,
    add_session_options,
    on_sigterm,
    served_ground_station,
    start_service,
)
from protocol import fleet as fp
from protocol import mavlink as mav

__all__ = [
    "COMPONENT_ID",
    "DEFAULT_MAVLINK_URL",
    "DEFAULT_RATE_HZ",
    "DEFAULT_TLOG_PATH",
    "HEALTH_SENSORS",
    "HEARTBEAT_RATE_HZ",
    "PEER_TIMEOUT_S",
    "TELEMETRY_STALE_S",
    "MavlinkEndpoint",
    "MavlinkGateway",
    "TlogWriter",
    "add_arguments",
    "fleet_command_for",
    "heartbeat_for",
    "mav_result_for",
    "ned_to_geodetic",
    "run_from_args",
    "telemetry_messages",
]

COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
DEFAULT_MAVLINK_URL = "udpout:127.0.0.1:14550"  # QGroundControl's default UDP port
DEFAULT_TLOG_PATH = "corequad-gateway.tlog"  # in the working directory
DEFAULT_RATE_HZ = 5.0  # ATTITUDE, positions, SYS_STATUS, GPS_RAW_INT per drone
HEARTBEAT_RATE_HZ = 1.0  # the MAVLink heartbeat rate
TELEMETRY_STALE_S = 1.0  # older TELEMETRY (10 Hz nominal) is not re-sent as current
PEER_TIMEOUT_S = 30.0  # udpin: a ground station not heard for this long gets nothing
DEFAULT_TAKEOFF_ALT_M = PARAMS["cmd.takeoff_alt"].default
MAX_RATE_HZ = 50.0
_IDLE_WAIT_S = 0.02  # longest wait when the link gives no descriptor to wait on
_MAX_DATAGRAMS = 256  # read per endpoint per step (no starvation of the rest of the loop)
_STATUSTEXT_LEN = 50


_ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_CUSTOM_FLAG = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_GROUND_MODES = frozenset({0, 1, 9})  # DISARMED, ARMED, LANDED
_FLYING_MODES = frozenset({2, 3, 4, 5, 8})  # TAKEOFF, HOLD, GOTO, LAND, MISSION
_CRITICAL_MODES = frozenset({6, 7})  # ABORT, FAILSAFE
_SUPPORTED = frozenset(
    {
        mavlink2.MAV_CMD_NAV_TAKEOFF,
        mavlink2.MAV_CMD_NAV_LAND,
        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink2.MAV_CMD_DO_SET_MODE,
        mavlink2.MAV_CMD_DO_FLIGHTTERMINATION,
        mavlink2.MAV_CMD_REQUEST_MESSAGE,
        mavlink2.MAV_CMD_GET_HOME_POSITION,
        mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mavlink2.MAV_CMD_MISSION_START,
    }
)
_TEMPORARY = frozenset({fp.BUSY, fp.NO_GNSS_FIX, fp.STALE_COMMAND})
PROBLEM_CHECK_S = 2.0  # how often the link's problems are looked for (groundstation.diagnosis)

# ArduCopter's mode numbers (ArduCopter/mode.h; pymavlink mavutil.mode_mapping_acm)
COPTER_AUTO, COPTER_GUIDED, COPTER_LOITER, COPTER_RTL, COPTER_LAND = 3, 4, 5, 6, 9
COPTER_POSHOLD, COPTER_BRAKE = 16, 17
COPTER_MODE_FOR = {  # fleet mode -> the ArduCopter mode a ground station shows
    0: COPTER_GUIDED,  # DISARMED: commanded from the ground, as a GUIDED copter
    1: COPTER_GUIDED,  # ARMED
    2: COPTER_GUIDED,  # TAKEOFF: ArduCopter takes off in GUIDED
    3: COPTER_LOITER,  # HOLD: holds its position
    4: COPTER_GUIDED,  # GOTO
    5: COPTER_LAND,  # LAND
    6: COPTER_LAND,  # ABORT: an emergency landing (system_status CRITICAL)
    7: COPTER_LAND,  # FAILSAFE: hold, then land, as ArduCopter's GCS failsafe set to LAND
    8: COPTER_AUTO,  # MISSION
    9: COPTER_LAND,  # LANDED: ArduCopter stays in LAND until disarmed
}
_HOLD_MODES = frozenset({COPTER_LOITER, COPTER_BRAKE, COPTER_POSHOLD})
_HOLD, _MISSION = 3, 8  # fleet modes (protocol.fleet.MODE_NAMES)
LANDED_STATE = {  # fleet mode -> EXTENDED_SYS_STATE.landed_state
    0: mavlink2.MAV_LANDED_STATE_ON_GROUND,
    1: mavlink2.MAV_LANDED_STATE_ON_GROUND,
    9: mavlink2.MAV_LANDED_STATE_ON_GROUND,
    2: mavlink2.MAV_LANDED_STATE_TAKEOFF,
    3: mavlink2.MAV_LANDED_STATE_IN_AIR,
    4: mavlink2.MAV_LANDED_STATE_IN_AIR,
    8: mavlink2.MAV_LANDED_STATE_IN_AIR,
    7: mavlink2.MAV_LANDED_STATE_IN_AIR,  # FAILSAFE: holding, then landing
    5: mavlink2.MAV_LANDED_STATE_LANDING,
    6: mavlink2.MAV_LANDED_STATE_LANDING,
}
FORCE_DISARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (ArduPilot)
_AIRBORNE = frozenset({2, 3, 4, 8})  # TAKEOFF, HOLD, GOTO, MISSION: can be told to hold

_S = mavlink2
_FC_SENSORS = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
# Fleet health flag -> the SYS_STATUS sensor bits it marks unhealthy (the F411 holds the IMU)
HEALTH_SENSORS = {
    "BARO_FAULT": _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "MAG_FAULT": _S.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "GNSS_FAULT": _S.MAV_SYS_STATUS_SENSOR_GPS,
    "FC_LINK_LOST": _FC_SENSORS,
    "BATTERY_LOW": _S.MAV_SYS_STATUS_SENSOR_BATTERY,
    "BATTERY_CRITICAL": _S.MAV_SYS_STATUS_SENSOR_BATTERY,
    "ESTIMATOR_FAULT": _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL,
    "GEOFENCE_BREACH": _S.MAV_SYS_STATUS_GEOFENCE,
    "FC_ARMING_BLOCKED": _S.MAV_SYS_STATUS_PREARM_CHECK,
}
_SENSORS_PRESENT = 0
for _bits in HEALTH_SENSORS.values():
    _SENSORS_PRESENT |= _bits
# u-blox fixType (protocol.fleet.GNSS_FIX_NAMES) -> GPS_FIX_TYPE
_FIX_TYPE = {
    0: _S.GPS_FIX_TYPE_NO_FIX,
    1: _S.GPS_FIX_TYPE_NO_FIX,  # dead reckoning only
    2: _S.GPS_FIX_TYPE_2D_FIX,
    3: _S.GPS_FIX_TYPE_3D_FIX,
    4: _S.GPS_FIX_TYPE_3D_FIX,  # GNSS + dead reckoning
    5: _S.GPS_FIX_TYPE_NO_FIX,  # time only
}


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink2.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}_{value}"


def _clamp(value: float, lo: int, hi: int) -> int:
    return max(lo, min(hi, round(value)))


def global_goto(
    drone: DroneState | None, frame: int, lat_e7: int, lon_e7: int, alt_m: float
) -> fp.Command | int:
    """The fleet GOTO to a geodetic point in MAVLink ``frame`` (module doc), or the
    MAV_RESULT to answer at once."""
    if frame in _ABOVE_HOME:
        above_home = True
    elif frame in _ABOVE_MSL:
        above_home = False
    else:
        return mavlink2.MAV_RESULT_DENIED
    home = None if drone is None else drone.home
    if home is None:
        return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    if not math.isfinite(alt_m) or not (-900_000_000 <= lat_e7 <= 900_000_000):
        return mavlink2.MAV_RESULT_DENIED
    msl = home[2] + alt_m if above_home else alt_m
    try:
        north, east, down = geodetic_to_ned(home, lat_e7 / 1e7, lon_e7 / 1e7, msl)
    except ValueError:
        return mavlink2.MAV_RESULT_DENIED
    values = [round(v * 1000) for v in (north, east, down)]
    if not all(-0x80000000 <= v <= 0x7FFFFFFF for v in values):
        return mavlink2.MAV_RESULT_DENIED
    return fp.Command.goto(*values)


# -- what each system sends -----------------------------------------------------------------


def copter_mode_for(mode: int | None) -> int:
    """ArduCopter's mode number for a fleet mode (:data:`COPTER_MODE_FOR`; GUIDED when
    unknown), so that MAVProxy and QGroundControl name it (pymavlink's
    ``mavutil.mode_mapping_acm``)."""
    return COPTER_MODE_FOR.get(mode, COPTER_GUIDED) if mode is not None else COPTER_GUIDED


def heartbeat_for(mode: int | None) -> mav.MAVLinkMessage:
    """The HEARTBEAT of a drone in fleet mode ``mode`` (see the module doc)."""
    if mode is None or mode not in fp.MODE_NAMES:
        status, armed = mavlink2.MAV_STATE_UNINIT, False
    elif mode in _GROUND_MODES:
        status, armed = mavlink2.MAV_STATE_STANDBY, mode != 0
    elif mode in _FLYING_MODES:
        status, armed = mavlink2.MAV_STATE_ACTIVE, True
    else:
        assert mode in _CRITICAL_MODES
        status, armed = mavlink2.MAV_STATE_CRITICAL, True
    return mav.heartbeat(
        type=mavlink2.MAV_TYPE_QUADROTOR,
        autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode=_CUSTOM_FLAG | (_ARMED_FLAG if armed else 0),
        custom_mode=copter_mode_for(mode),
        system_status=status,
    )


def telemetry_messages(drone: DroneState, now: float) -> list[mav.MAVLinkMessage]:
    """ATTITUDE, LOCAL_POSITION_NED, SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE and (with a home)
    GLOBAL_POSITION_INT from the drone's latest TELEMETRY; [] without one. ``now``: the
    fleet clock (for the link quality)."""
    t = drone.telemetry
    if t is None:
        return []
    boot_ms = t.uptime_ms
    out = [
        mav.attitude(
            boot_ms,
            math.radians(t.roll_cdeg / 100),
            math.radians(t.pitch_cdeg / 100),
            math.radians(t.yaw_cdeg / 100),
            t.p_mrad_s / 1000,
            t.q_mrad_s / 1000,
            t.r_mrad_s / 1000,
        ),
        mav.make_message(
            "LOCAL_POSITION_NED",
            time_boot_ms=boot_ms,
            x=t.north_mm / 1000,
            y=t.east_mm / 1000,
            z=t.down_mm / 1000,
            vx=t.vn_mm_s / 1000,
            vy=t.ve_mm_s / 1000,
            vz=t.vd_mm_s / 1000,
        ),
    ]
    faulted = 0
    for name in drone.health_flags:
        faulted |= HEALTH_SENSORS.get(name, 0)
    out.append(
        mav.sys_status(
            onboard_control_sensors_present=_SENSORS_PRESENT,
            onboard_control_sensors_enabled=_SENSORS_PRESENT,
            onboard_control_sensors_health=_SENSORS_PRESENT & ~faulted,
            # 0 mV: no reading or no sensor, sent as MAVLink's "unknown" (UINT16_MAX)
            voltage_battery=min(t.battery_mv, mav.UINT16_MAX - 1) or None,
            battery_remaining=drone.battery_percent,
            drop_rate_comm=(100 - drone.link_quality(now)) * 100,
        )
    )
    home = drone.home
    position = None
    if home is not None:
        position = ned_to_geodetic(*home, t.north_mm / 1000, t.east_mm / 1000, t.down_mm / 1000)
    fix = _FIX_TYPE.get(t.gnss_fix, _S.GPS_FIX_TYPE_NO_FIX)
    lat_e7 = lon_e7 = alt_mm = 0
    if position is not None:
        lat_e7 = _clamp(position[0] * 1e7, -900_000_000, 900_000_000)
        lon_e7 = _clamp(position[1] * 1e7, -1_800_000_000, 1_800_000_000)
        alt_mm = _clamp(position[2] * 1000, -(1 << 31), (1 << 31) - 1)
    speed_cm_s = math.hypot(t.vn_mm_s, t.ve_mm_s) / 10
    cog = None
    if speed_cm_s >= 10:  # below 0.1 m/s the course is noise
        cog = round(math.degrees(math.atan2(t.ve_mm_s, t.vn_mm_s)) * 100) % 36000
    has_fix = fix >= _S.GPS_FIX_TYPE_2D_FIX
    out.append(
        mav.gps_raw_int(
            boot_ms * 1000,
            fix,
            lat_e7 if has_fix else 0,
            lon_e7 if has_fix else 0,
            alt_mm if has_fix else 0,
            vel=min(round(speed_cm_s), mav.UINT16_MAX - 1),
            cog=cog,
            satellites_visible=t.satellites,
        )
    )
    out.append(
        mav.make_message(
            "EXTENDED_SYS_STATE",
            vtol_state=mavlink2.MAV_VTOL_STATE_UNDEFINED,
            landed_state=LANDED_STATE.get(t.mode, mavlink2.MAV_LANDED_STATE_UNDEFINED),
        )
    )
    if position is not None:
        out.append(
            mav.global_position_int(
                boot_ms,
                lat=lat_e7,
                lon=lon_e7,
                alt=alt_mm,
                relative_alt=-t.down_mm,
                vx=_clamp(t.vn_mm_s / 10, -32768, 32767),
                vy=_clamp(t.ve_mm_s / 10, -32768, 32767),
                vz=_clamp(t.vd_mm_s / 10, -32768, 32767),
                hdg=t.yaw_cdeg % 36000,
            )
        )
    return out


# -- commands -------------------------------------------------------------------------------


def fleet_command_for(
    command: int, params: Sequence[float], drone: DroneState | None = None
) -> fp.Command | int:
    """The fleet command for a COMMAND_LONG (``command`` a MAV_CMD, ``params`` its seven
    parameters) to ``drone``, or the MAV_RESULT to answer at once (ACCEPTED for a mode the
    drone is in already, UNSUPPORTED, DENIED, TEMPORARILY_REJECTED)."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
        alt = p[6]
        if math.isnan(alt):
            alt = DEFAULT_TAKEOFF_ALT_M
        alt_mm = round(alt * 1000) if math.isfinite(alt) else 0
        if not 1 <= alt_mm <= 0x7FFFFFFF:
            return mavlink2.MAV_RESULT_DENIED
        return fp.Command.takeoff(alt_mm)
    if command == mavlink2.MAV_CMD_NAV_LAND:
        return fp.Command.land()
    if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
        if p[0] == 1.0:
            return fp.Command.arm()  # forced or not: the drone's own checks apply
        if p[0] == 0.0:
            # a forced disarm is the emergency stop: ABORT (cuts the motors near the ground)
            return fp.Command.abort() if p[1] == FORCE_DISARM_MAGIC else fp.Command.disarm()
        return mavlink2.MAV_RESULT_DENIED
    if command == mavlink2.MAV_CMD_DO_FLIGHTTERMINATION:
        return fp.Command.abort() if p[0] >= 0.5 else mavlink2.MAV_RESULT_DENIED
    if command == mavlink2.MAV_CMD_DO_SET_MODE:
        return _set_mode(int(p[0]), int(p[1]), drone)
    if command == mavlink2.MAV_CMD_MISSION_START:
        first = p[0]
        if not math.isfinite(first) or not 0 <= first <= fp.MISSION_MAX_ITEMS:
            return mavlink2.MAV_RESULT_DENIED
        return fp.Command.mission_start(max(int(first), 1) - 1)  # item 0 is home
    return mavlink2.MAV_RESULT_UNSUPPORTED


def _set_mode(base_mode: int, custom_mode: int, drone: DroneState | None) -> fp.Command | int:
    """DO_SET_MODE (and SET_MODE) with an ArduCopter custom mode: LAND lands; LOITER, BRAKE
    and POSHOLD hold where the drone is (accepted at once in HOLD, which is shown as LOITER,
    else a GOTO to its position); GUIDED from a hold or a mission is a GOTO to where it is
    (GOTO is shown as GUIDED), else accepted at once (on the ground, or going somewhere
    already); any other mode is UNSUPPORTED. The fleet protocol has no HOLD command, so
    LOITER asked while the drone moves holds it in GOTO, shown as GUIDED."""
    if not base_mode & _CUSTOM_FLAG:
        return mavlink2.MAV_RESULT_DENIED
    if custom_mode == COPTER_LAND:
        return fp.Command.land()
    if custom_mode == COPTER_AUTO:
        return fp.Command.mission_start()  # resume the stored mission where it stopped
    if custom_mode == COPTER_GUIDED:
        if drone is None or drone.mode not in (_HOLD, _MISSION):
            return mavlink2.MAV_RESULT_ACCEPTED
    elif custom_mode in _HOLD_MODES:
        if drone is None or drone.mode not in _AIRBORNE:
            return mavlink2.MAV_RESULT_ACCEPTED  # on the ground nothing moves
        if drone.mode == _HOLD:
            return mavlink2.MAV_RESULT_ACCEPTED
    else:
        return mavlink2.MAV_RESULT_UNSUPPORTED
    position = drone.position_ned_m
    if position is None:
        return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    n, e, d = (round(v * 1000) for v in position)
    return fp.Command.goto(n, e, d)


def mav_result_for(result: DroneResult) -> int:
    """The MAV_RESULT of a drone's final outcome (see the module doc)."""
    if result.status == ACKED:
        if result.ok:
            return mavlink2.MAV_RESULT_ACCEPTED
        if result.result == fp.UNSUPPORTED:
            return mavlink2.MAV_RESULT_UNSUPPORTED
        if result.result in _TEMPORARY:
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink2.MAV_RESULT_DENIED
    return mavlink2.MAV_RESULT_FAILED  # no answer, superseded, cancelled


@dataclass
class _Request:
    """One COMMAND_LONG waiting for one drone's ACK."""

    requester: tuple[int, int]
    command: int
    params_key: bytes  # the float32 bits of the seven params (NaN-safe equality)
    drone: int
    handle: CommandHandle
    ack: bool = True  # answer with COMMAND_ACK (SET_MODE, SET_POSITION_TARGET_*: none)
    mission_ack: bool = False  # answer with MISSION_ACK (a guided-mode MISSION_ITEM_INT)


_HANDLED = frozenset({"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST",
                      "PARAM_REQUEST_READ", "SET_POSITION_TARGET_LOCAL_NED",
                      "SET_POSITION_TARGET_GLOBAL_INT"}) | MissionServer.HANDLED  # fmt: skip
_ABOVE_HOME = frozenset({mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                         mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})  # fmt: skip
_ABOVE_MSL = frozenset({mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT})
GUIDED_WAYPOINT = 2  # MISSION_ITEM_INT.current: ArduPilot's "fly here now" (GUIDED)
_REQUESTS = frozenset({mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAV_CMD_GET_HOME_POSITION,
                       mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})  # fmt: skip
# SET_POSITION_TARGET_LOCAL_NED type_mask: ignore x, y, z (bits 0-2) / everything else
_POSITION_IGNORED = 0b111
PARAMS_PRESENTED = ("SYSID_THISMAV",)  # read-only: the fleet protocol reads no parameters


def _param_value(drone: int) -> mav.MAVLinkMessage:
    """The one parameter a system presents: its MAVLink system id (read-only)."""
    return mav.make_message(
        "PARAM_VALUE",
        param_id="SYSID_THISMAV",
        param_value=float(drone),
        param_type=mavlink2.MAV_PARAM_TYPE_INT32,
        param_count=len(PARAMS_PRESENTED),
        param_index=0,
    )


def autopilot_version(drone: int) -> mav.MAVLinkMessage:
    """AUTOPILOT_VERSION: the fleet firmware's version, capabilities of what the gateway
    maps (MAVLink 2, COMMAND_INT refused, SET_POSITION_TARGET_LOCAL_NED)."""
    caps = (
        mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    )
    return mav.make_message(
        "AUTOPILOT_VERSION",
        capabilities=caps,
        flight_sw_version=0,
        middleware_sw_version=0,
        os_sw_version=0,
        board_version=0,
        flight_custom_version=b"corequad",
        middleware_custom_version=b"\0" * 8,
        os_custom_version=b"\0" * 8,
        vendor_id=0,
        product_id=0,
        uid=drone,
    )


def home_position(drone: DroneState) -> mav.MAVLinkMessage | None:
    """HOME_POSITION from the drone's heartbeat home (None while it has none)."""
    home = drone.home
    if home is None:
        return None
    lat, lon, alt = home
    return mav.make_message(
        "HOME_POSITION",
        latitude=round(lat * 1e7),
        longitude=round(lon * 1e7),
        altitude=round(alt * 1000),
        x=0.0,
        y=0.0,
        z=0.0,
        q=[1.0, 0.0, 0.0, 0.0],
        approach_x=0.0,
        approach_y=0.0,
        approach_z=0.0,
    )


# -- transport and log ---------------------------------------------------------------------


class MavlinkEndpoint:
    """One UDP endpoint: ``udpout:HOST:PORT`` or ``udpin:HOST:PORT`` (``udp:`` = udpin).

    The constructor only parses (``ValueError`` naming the URL); :meth:`open` makes the
    socket (``OSError`` if it cannot bind or resolve). Sending and receiving never raise:
    failures are counted in ``send_errors``."""

    def __init__(self, url: str) -> None:
        if not isinstance(url, str):
            raise ValueError(f"MAVLink endpoint: expected a URL string, got {url!r}")
        kind, _, rest = url.partition(":")
        host, _, port_text = rest.rpartition(":")
        kind = {"udp": "udpin"}.get(kind, kind)
        try:
            port = int(port_text)
        except ValueError:
            port = -1
        lowest = 0 if kind == "udpin" else 1  # udpin port 0: any free port
        if kind not in ("udpin", "udpout") or not host or not lowest <= port <= 65535:
            raise ValueError(
                f"MAVLink endpoint: expected udpout:HOST:PORT or udpin:HOST:PORT, got {url!r}"
            )
        self.url = url
        self.kind = kind
        self.host = host
        self.port = port
        self.sock: socket.socket | None = None
        self._target: tuple[str, int] | None = None
        self.peers: dict[tuple[str, int], float] = {}  # udpin: address -> last heard
        self.sent_datagrams = 0
        self.received_datagrams = 0
        self.foreign_datagrams = 0  # udpout: from an address other than the target's
        self.send_errors = 0

    def open(self) -> None:
        """Create (and for udpin bind) the socket; ``OSError`` says why it cannot."""
        if self.sock is not None:
            return
        try:
            infos = socket.getaddrinfo(self.host, self.port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise OSError(f"{self.url}: cannot resolve {self.host!r}: {exc}") from None
        address = infos[0][4]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.kind == "udpin":
                sock.bind(address)
            else:
                sock.bind(("127.0.0.1" if address[0].startswith("127.") else "0.0.0.0", 0))
                self._target = (address[0], address[1])
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise OSError(f"{self.url}: {exc.strerror or exc}") from None
        self.sock = sock

    @property
    def address(self) -> tuple[str, int] | None:
        """The local (bound) address, once open."""
        return None if self.sock is None else self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return -1 if self.sock is None else self.sock.fileno()

    def destinations(self, now: float) -> list[tuple[str, int]]:
        if self._target is not None:
            return [self._target]
        for peer, heard in list(self.peers.items()):
            if now - heard > PEER_TIMEOUT_S:
                del self.peers[peer]
        return list(self.peers)

    def send(self, frame: bytes, now: float) -> int:
        """Send one frame to every destination; returns how many took it."""
        if self.sock is None:
            return 0
        sent = 0
        for destination in self.destinations(now):
            try:
                self.sock.sendto(frame, destination)
            except OSError:  # buffer full, unreachable: UDP promises nothing anyway
                self.send_errors += 1
                continue
            sent += 1
        self.sent_datagrams += sent
        return sent

    def receive(self, now: float) -> list[bytes]:
        """The datagrams waiting (never blocks)."""
        out: list[bytes] = []
        if self.sock is None:
            return out
        for _ in range(_MAX_DATAGRAMS):
            try:
                data, peer = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error reported on the socket: nothing to read
                continue
            peer = peer[:2]
            if self._target is not None and peer[0] != self._target[0]:
                self.foreign_datagrams += 1
                continue
            if self._target is None:
                self.peers[peer] = now
            self.received_datagrams += 1
            out.append(data)
        return out

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __repr__(self) -> str:
        return f"MavlinkEndpoint({self.url!r}, {'open' if self.sock else 'closed'})"


class TlogWriter:
    """Appends MAVLink frames to a ``.tlog`` (module doc: 8-byte big-endian UNIX µs with
    the low two bits cleared, then the frame). ``OSError`` if the file cannot be opened; a
    failing write later is counted in ``write_errors`` and never raised."""

    def __init__(self, path: str | os.PathLike[str] = DEFAULT_TLOG_PATH) -> None:
        self.path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(directory, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "ab")  # noqa: SIM115
        self.frames = 0
        self.write_errors = 0

    def write(self, frame: bytes, unix_s: float) -> None:
        if self._file is None:
            raise ValueError(f"tlog {self.path} is closed")
        usec = max(0, int(unix_s * 1e6)) & ~3
        try:
            self._file.write(struct.pack(">Q", usec) + bytes(frame))
        except OSError:
            self.write_errors += 1
            return
        self.frames += 1

    def flush(self) -> None:
        if self._file is not None:
            try:
                self._file.flush()
            except OSError:
                self.write_errors += 1

    def close(self) -> None:
        if self._file is not None:
            self.flush()
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None

    def __repr__(self) -> str:
        return f"TlogWriter({self.path!r}, frames={self.frames})"


def _link_fileno(link: Any) -> int | None:
    """The relay link's descriptor to wait on, if it has one."""
    fileno = getattr(link, "fileno", None)
    if callable(fileno):
        with contextlib.suppress(Exception):
            fd = fileno()
            return fd if isinstance(fd, int) and fd >= 0 else None
    return None


# -- the gateway ----------------------------------------------------------------------------


class _System:
    """Schedule of one presented drone."""

    __slots__ = ("next_heartbeat", "next_stream")

    def __init__(self, now: float) -> None:
        self.next_heartbeat = now
        self.next_stream = now


class MavlinkGateway:
    """Presents the drones of ``gs.fleet`` as MAVLink systems on ``endpoints`` (module doc).

    Drive it with :meth:`step` (which also steps the ground station) or :meth:`run`; not
    thread-safe. ``tlog``: where every frame goes (``None``: no tlog). ``rate_hz``: the
    telemetry streams' rate per drone; ``command_timeout``: seconds for a drone's ACK;
    ``wall_clock``: UNIX seconds for the tlog; ``report``: called with one-line notices
    (a new system, a refused command). Records ``mavlink_system`` and ``mavlink_command``
    lines in the ground station's fleet log, if it has one."""

    def __init__(
        self,
        gs: GroundStation,
        endpoints: Iterable[MavlinkEndpoint],
        *,
        tlog: TlogWriter | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
        command_timeout: float = DEFAULT_TIMEOUT_S,
        wall_clock: Callable[[], float] = time.time,
        report: Callable[[str], None] | None = None,
        service: FleetService | None = None,
    ) -> None:
        self.endpoints = list(endpoints)
        if not self.endpoints:
            raise ValueError("endpoints: at least one MAVLink endpoint is needed")
        if (
            isinstance(rate_hz, bool)
            or not isinstance(rate_hz, (int, float))
            or not (0 < rate_hz <= MAX_RATE_HZ)
        ):
            raise ValueError(
                f"rate_hz: must be above 0 and at most {MAX_RATE_HZ:g}, got {rate_hz!r}"
            )
        if (
            isinstance(command_timeout, bool)
            or not isinstance(command_timeout, (int, float))
            or not math.isfinite(command_timeout)
            or command_timeout <= 0
        ):
            raise ValueError(f"command_timeout: must be a positive number, got {command_timeout!r}")
        self.gs = gs
        self.fleet = gs.fleet
        self.service = service  # serves send/status/scripts while the gateway runs
        self.tlog = tlog
        self.rate_hz = float(rate_hz)
        self.command_timeout = float(command_timeout)
        self.wall_clock = wall_clock
        self.report = report
        # The codecs' own identity is never sent: every frame goes out through encode_as,
        # as the drone it speaks for, with that system's own sequence counter.
        self.codec = mav.MavlinkCodec(255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
        self._decoders = {
            id(ep): mav.MavlinkCodec(255, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
            for ep in self.endpoints
        }
        self.systems: dict[int, _System] = {}
        self.pending: list[_Request] = []
        self.sent: dict[str, int] = {}  # message type -> frames sent
        self.received: dict[str, int] = {}  # message type -> messages received
        self.ignored = 0  # received messages from a presented system id (a loop)
        self.unknown_target = 0  # commands to a system id the fleet does not know
        self.duplicates = 0  # repeated COMMAND_LONGs joined to the pending one
        self._problems_at = 0.0
        self._problems_told: set[str] = set()
        self.missions = MissionServer(self._send, self._mission_command, self._statustext)

    # -- running

    def open(self) -> None:
        """Open every endpoint (``OSError`` names the one that cannot)."""
        for endpoint in self.endpoints:
            endpoint.open()

    def step(self, timeout: float = 0.0) -> None:
        """Wait up to ``timeout`` s for the relay link or an endpoint (or until something is
        due), then: step the ground station, take MAVLink input, answer finished commands,
        send what is due."""
        now = self.gs.clock()
        if timeout > 0:
            self._wait(now, timeout)
        self.gs.step()
        if self.service is not None:
            self.service.pump()
        now = self.gs.clock()
        if now >= self._problems_at:
            self._problems_at = now + PROBLEM_CHECK_S
            self._tell_problems()
        self._receive(now)
        self._resolve(now)
        self.missions.step(now)
        self._stream(now)
        if self.tlog is not None:
            self.tlog.flush()

    def run(
        self, duration: float | None = None, should_stop: Callable[[], bool] | None = None
    ) -> None:
        """Step until ``duration`` seconds passed (``None``: for ever) or ``should_stop()``."""
        end = None if duration is None else self.gs.clock() + duration
        while should_stop is None or not should_stop():
            now = self.gs.clock()
            if end is not None and now >= end:
                break
            self.step(0.1 if end is None else max(0.0, min(0.1, end - now)))

    def close(self) -> None:
        """Close the endpoints and the tlog (not the ground station: its owner does)."""
        for endpoint in self.endpoints:
            endpoint.close()
        if self.tlog is not None:
            self.tlog.close()

    def _wait(self, now: float, timeout: float) -> None:
        due = min(now + timeout, self.fleet.next_due(now))
        for system in self.systems.values():
            due = min(due, system.next_heartbeat, system.next_stream)
        for drone in self.fleet.drones.values():
            if drone.id not in self.systems and self._presentable(drone):
                due = now
        wait = max(0.0, due - now)
        if wait <= 0:
            return
        fds: list[Any] = [ep.fileno() for ep in self.endpoints if ep.fileno() >= 0]
        if self.service is not None:
            fds += self.service.sockets()
        link_fd = _link_fileno(self.gs.link)
        if link_fd is None:
            wait = min(wait, _IDLE_WAIT_S)
        else:
            fds.append(link_fd)
        try:
            select.select(fds, [], [], wait)
        except (OSError, ValueError):
            time.sleep(min(wait, _IDLE_WAIT_S))

    # -- sending

    def _send(self, system: int, msg: mav.MAVLinkMessage, now: float) -> None:
        frame = self.codec.encode_as(system, COMPONENT_ID, msg)
        for endpoint in self.endpoints:
            endpoint.send(frame, now)
        if self.tlog is not None:
            self.tlog.write(frame, self.wall_clock())
        name = msg.get_type()
        self.sent[name] = self.sent.get(name, 0) + 1

    def _presentable(self, drone: DroneState) -> bool:
        return drone.mode is not None and not drone.silent and 1 <= drone.id <= 254

    def _stream(self, now: float) -> None:
        period = 1.0 / self.rate_hz
        for drone_id in self.fleet.known():
            drone = self.fleet.drones[drone_id]
            system = self.systems.get(drone_id)
            if not self._presentable(drone):
                if system is not None:
                    del self.systems[drone_id]  # heartbeats stop: the GCS sees it lost
                continue
            if system is None:
                system = self.systems[drone_id] = _System(now)
                message = f"drone {drone_id}: MAVLink system {drone_id}"
                self._note(message, "mavlink_system", drone=drone_id)
            if now >= system.next_heartbeat:
                self._send(drone_id, heartbeat_for(drone.mode), now)
                system.next_heartbeat = _next(system.next_heartbeat, 1.0 / HEARTBEAT_RATE_HZ, now)
            if now >= system.next_stream:
                at = drone.telemetry_at
                if at is not None and now - at <= TELEMETRY_STALE_S:
                    for msg in telemetry_messages(drone, now):
                        self._send(drone_id, msg, now)
                    self.missions.progress(drone, now)
                system.next_stream = _next(system.next_stream, period, now)

    def _tell_problems(self) -> None:
        """What is wrong with the link (a wrong key, garbage, a closed port), in the log and
        on the report, once per kind while it lasts."""
        now_kinds = set()
        for problem in self.gs.problems():
            kind = problem_kind(problem)
            now_kinds.add(kind)
            if kind not in self._problems_told:
                self._note(f"warning: {problem}", "link_problem", problem=problem)
        self._problems_told = now_kinds

    def _note(self, message: str, event: str, *, quiet: bool = False, **fields: Any) -> None:
        if self.gs.log is not None:
            self.gs.log.write(event, message=message, **fields)
        if self.report is not None and not quiet:
            self.report(message)

    # -- receiving

    def _receive(self, now: float) -> None:
        for endpoint in self.endpoints:
            decoder = self._decoders[id(endpoint)]
            for datagram in endpoint.receive(now):
                for msg in decoder.parse_all(datagram):
                    if self.tlog is not None:
                        self.tlog.write(msg.get_msgbuf(), self.wall_clock())
                    name = msg.get_type()
                    self.received[name] = self.received.get(name, 0) + 1
                    self._handle(msg, now)

    def _handle(self, msg: mav.MAVLinkMessage, now: float) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src[0] in self.systems:
            self.ignored += 1  # our own traffic come back (or a GCS with a drone's id)
            return
        name = msg.get_type()
        if name not in _HANDLED:
            return
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return  # a component these systems do not have
        if msg.target_system == 0:
            drones = self.fleet.known()
        elif msg.target_system in self.fleet.drones:
            drones = [msg.target_system]
        else:
            self.unknown_target += 1
            return  # no such system here: nobody answers
        if not drones:
            return
        if name in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"):
            for drone in drones:
                self._send(drone, _param_value(drone), now)
            return
        if name == "SET_MODE":  # the older message; pymavlink and MAVProxy send DO_SET_MODE
            params = [msg.base_mode, msg.custom_mode, 0, 0, 0, 0, 0]
            self._start(drones, src, mavlink2.MAV_CMD_DO_SET_MODE, params, now, ack=False)
            return
        if name == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(msg, drones, src, now)
            return
        guided = name == "MISSION_ITEM_INT" and msg.current == GUIDED_WAYPOINT
        if name == "SET_POSITION_TARGET_GLOBAL_INT" or guided:
            self._global_target(msg, drones, src, now)
            return
        if name in MissionServer.HANDLED:
            if msg.target_system == 0:
                return  # a mission is one vehicle's: not for every system at once
            self.missions.handle(msg, self.fleet.drones[drones[0]], src, now)
            return
        command = msg.command
        if name == "COMMAND_INT" and command == mavlink2.MAV_CMD_DO_REPOSITION:
            for drone in drones:
                cmd = global_goto(self.fleet.drones.get(drone), msg.frame, msg.x, msg.y, msg.z)
                self._goto_or_refuse(drone, src, command, cmd, msg, now)
            return
        if name == "COMMAND_LONG" and command == mavlink2.MAV_CMD_DO_REPOSITION:
            for drone in drones:
                self._ack(drone, src, command, mavlink2.MAV_RESULT_COMMAND_INT_ONLY, 0, now)
            return
        if name == "COMMAND_INT":
            result = (
                mavlink2.MAV_RESULT_COMMAND_LONG_ONLY
                if command in _SUPPORTED
                else mavlink2.MAV_RESULT_UNSUPPORTED
            )
            for drone in drones:
                self._ack(drone, src, command, result, 0, now)
            return
        params = [getattr(msg, f"param{i}") for i in range(1, 8)]
        if command in _REQUESTS:
            for drone in drones:
                self._ack(drone, src, command, self._answer_request(drone, command, params, now),
                          0, now)  # fmt: skip
            return
        self._start(drones, src, command, params, now)

    def _start(
        self,
        drones: list[int],
        src: tuple[int, int],
        command: int,
        params: Sequence[float],
        now: float,
        *,
        ack: bool = True,
    ) -> None:
        """Start the fleet command of a MAV_CMD to each drone (answered later by
        :meth:`_resolve`), or answer it at once; drones given the same fleet command share
        one tracked command. ``ack``: answer with COMMAND_ACK (not for SET_MODE and
        SET_POSITION_TARGET_*, which have none: a refusal is a STATUSTEXT)."""
        params_key = struct.pack("<7f", *[float(p) for p in params])
        groups: dict[tuple[Any, ...], tuple[fp.Command, list[int]]] = {}
        for drone in drones:
            cmd = fleet_command_for(command, params, self.fleet.drones.get(drone))
            if isinstance(cmd, int):
                if ack:
                    self._ack(drone, src, command, cmd, 0, now)
                if cmd == mavlink2.MAV_RESULT_DENIED:
                    self._statustext(drone, f"{_cmd_name(command)}: invalid parameters", now)
                elif cmd == mavlink2.MAV_RESULT_UNSUPPORTED and not ack:
                    self._statustext(drone, f"{_cmd_name(command)}: not supported", now)
                continue
            key = (cmd.command, tuple(sorted(cmd.params.items())))
            groups.setdefault(key, (cmd, []))[1].append(drone)
        for cmd, group in groups.values():
            self._track(cmd, group, src, command, params_key, now, ack=ack)

    def _track(
        self,
        cmd: fp.Command,
        drones: list[int],
        src: tuple[int, int],
        command: int,
        params_key: bytes,
        now: float,
        *,
        ack: bool = True,
    ) -> None:
        fresh = []
        for drone in drones:
            if any(
                r.drone == drone
                and r.command == command
                and r.requester == src
                and r.params_key == params_key
                for r in self.pending
            ):
                self.duplicates += 1  # a retransmission: the pending one will answer
            else:
                fresh.append(drone)
        if not fresh:
            return
        handle = self.gs.command(cmd, fresh, timeout=self.command_timeout)
        for drone in fresh:
            self.pending.append(_Request(src, command, params_key, drone, handle, ack))
        self._note(
            f"MAVLink {_cmd_name(command)} from {src[0]}:{src[1]} to {_ids(fresh)}",
            "mavlink_command",
            quiet=True,
            command=_cmd_name(command),
            requester=list(src),
            drones=fresh,
            fleet_command=cmd.command_name,
            handle=handle.id,
        )

    # -- answering

    def _resolve(self, now: float) -> None:
        if not self.pending:
            return
        still: list[_Request] = []
        finished: list[tuple[_Request, DroneResult]] = []
        for request in self.pending:
            result = request.handle.results.get(request.drone)
            if result is None or not result.final:
                still.append(request)
            else:
                finished.append((request, result))
        self.pending = still
        for request, result in finished:
            if result.status == SUPERSEDED and any(
                r.drone == request.drone
                and r.command == request.command
                and r.requester == request.requester
                for r in self.pending
            ):
                continue  # the newer request for the same MAV_CMD will answer
            code = mav_result_for(result)
            fleet_code = result.result if result.status == ACKED else 0
            if request.ack:
                self._ack(request.drone, request.requester, request.command, code, fleet_code, now)
            if request.mission_ack:
                ok = code == mavlink2.MAV_RESULT_ACCEPTED
                kind = mavlink2.MAV_MISSION_ACCEPTED if ok else mavlink2.MAV_MISSION_ERROR
                self._mission_ack(request.drone, request.requester, kind, now)
            name = _cmd_name(request.command)
            if code != mavlink2.MAV_RESULT_ACCEPTED:
                self._statustext(request.drone, f"{name} {_why(result)}", now)
            self._note(
                f"drone {request.drone} {name}: {result.describe()}",
                "mavlink_ack",
                quiet=code == mavlink2.MAV_RESULT_ACCEPTED,
                drone=request.drone,
                command=name,
                requester=list(request.requester),
                mav_result=_enum_name("MAV_RESULT", code),
                status=result.status,
                result=result.result_name,
            )

    def _answer_request(self, drone: int, command: int, params: Sequence[float], now: float) -> int:
        """REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION), GET_HOME_POSITION and
        REQUEST_AUTOPILOT_CAPABILITIES: the message, then the MAV_RESULT to acknowledge."""
        wanted = int(params[0]) if command == mavlink2.MAV_CMD_REQUEST_MESSAGE else None
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or wanted == 148:
            self._send(drone, autopilot_version(drone), now)
            return mavlink2.MAV_RESULT_ACCEPTED
        if command == mavlink2.MAV_CMD_GET_HOME_POSITION or wanted == 242:
            msg = home_position(self.fleet.drones[drone])
            if msg is None:
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # no home yet
            self._send(drone, msg, now)
            return mavlink2.MAV_RESULT_ACCEPTED
        return mavlink2.MAV_RESULT_UNSUPPORTED

    def _position_target(
        self, msg: mav.MAVLinkMessage, drones: list[int], src: tuple[int, int], now: float
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with a position: GOTO (the
        drone's home frame, which is LOCAL_POSITION_NED's). No COMMAND_ACK exists for it;
        a refusal comes as a STATUSTEXT."""
        local = msg.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED
        if not local or msg.type_mask & _POSITION_IGNORED:
            for drone in drones:
                text = "SET_POSITION_TARGET_LOCAL_NED: only a LOCAL_NED position is supported"
                self._statustext(drone, text, now)
            return
        values = (msg.x, msg.y, msg.z)
        if not all(math.isfinite(v) and abs(v) < 1e6 for v in values):
            return
        cmd = fp.Command.goto(*(round(v * 1000) for v in values))
        key = struct.pack("<3f", *values) + b"\0" * 16
        self._track(cmd, drones, src, mavlink2.MAV_CMD_NAV_WAYPOINT, key, now, ack=False)

    def _global_target(
        self, msg: mav.MAVLinkMessage, drones: list[int], src: tuple[int, int], now: float
    ) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT with a position (no ACK), or a guided-mode
        MISSION_ITEM_INT (MISSION_ACK): a geodetic GOTO (module doc)."""
        name = msg.get_type()
        mission = name == "MISSION_ITEM_INT"
        if mission:
            if msg.command != mavlink2.MAV_CMD_NAV_WAYPOINT:
                for drone in drones:
                    self._mission_ack(drone, src, mavlink2.MAV_MISSION_UNSUPPORTED, now)
                return
            lat, lon, alt = msg.x, msg.y, msg.z
        else:
            if msg.type_mask & _POSITION_IGNORED:
                for drone in drones:
                    self._statustext(drone, f"{name}: only a position is supported", now)
                return
            lat, lon, alt = msg.lat_int, msg.lon_int, msg.alt
        for drone in drones:
            cmd = global_goto(self.fleet.drones.get(drone), msg.coordinate_frame if not mission
                              else msg.frame, lat, lon, alt)  # fmt: skip
            self._goto_or_refuse(drone, src, mavlink2.MAV_CMD_NAV_WAYPOINT, cmd, msg, now,
                                 ack=False, mission_ack=mission)  # fmt: skip

    def _goto_or_refuse(
        self,
        drone: int,
        src: tuple[int, int],
        command: int,
        cmd: fp.Command | int,
        msg: mav.MAVLinkMessage,
        now: float,
        *,
        ack: bool = True,
        mission_ack: bool = False,
    ) -> None:
        """Track a geodetic GOTO for one drone (each drone has its own home), or answer its
        refusal at once as the message wants (COMMAND_ACK, MISSION_ACK or STATUSTEXT)."""
        name = msg.get_type()
        if isinstance(cmd, int):
            if ack:
                self._ack(drone, src, command, cmd, 0, now)
            elif mission_ack:
                self._mission_ack(drone, src, mavlink2.MAV_MISSION_ERROR, now)
            why = "no home yet" if cmd == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED else (
                "unsupported frame or point")  # fmt: skip
            self._statustext(drone, f"{name}: {why}", now)
            return
        key = cmd.args  # the same target again joins the pending request
        before = len(self.pending)
        self._track(cmd, [drone], src, command, key, now, ack=ack)
        if mission_ack:
            for request in self.pending[before:]:
                request.mission_ack = True

    def _mission_command(self, cmd: fp.Command, drone: int) -> CommandHandle:
        """Send a mission's fleet command (for :class:`MissionServer`)."""
        handle = self.gs.command(cmd, [drone], timeout=self.command_timeout)
        self._note(f"MAVLink mission: {cmd.command_name} to system {drone}", "mavlink_command",
                   quiet=True, command=cmd.command_name, drones=[drone],
                   fleet_command=cmd.command_name, handle=handle.id)  # fmt: skip
        return handle

    def _mission_ack(self, drone: int, requester: tuple[int, int], result: int, now: float) -> None:
        self._send(
            drone,
            mav.make_message(
                "MISSION_ACK",
                target_system=requester[0],
                target_component=requester[1],
                type=result,
                mission_type=mavlink2.MAV_MISSION_TYPE_MISSION,
            ),
            now,
        )

    def _ack(
        self,
        drone: int,
        requester: tuple[int, int],
        command: int,
        result: int,
        fleet_code: int,
        now: float,
    ) -> None:
        ack = mav.command_ack(
            command,
            result,
            result_param2=fleet_code,
            target_system=requester[0],
            target_component=requester[1],
        )
        self._send(drone, ack, now)

    def _statustext(self, drone: int, text: str, now: float) -> None:
        msg = mav.make_message(
            "STATUSTEXT",
            severity=mavlink2.MAV_SEVERITY_WARNING,
            text=text.encode("ascii", "replace")[:_STATUSTEXT_LEN],
        )
        self._send(drone, msg, now)


def _next(previous: float, period: float, now: float) -> float:
    due = previous + period
    return due if due > now else now + period  # late: no burst of missed sends


def _cmd_name(command: int) -> str:
    name = _enum_name("MAV_CMD", command)
    return name.removeprefix("MAV_CMD_")


def _ids(ids: list[int]) -> str:
    return ("system " if len(ids) == 1 else "systems ") + ",".join(map(str, ids))


def _why(result: DroneResult) -> str:
    if result.status == ACKED:
        detail = describe_detail(result.result or 0, result.detail)
        return f"refused: {result_name(result.result)}" + (f" ({detail})" if detail else "")
    if result.status == NO_ANSWER:
        return "failed: no answer from the drone"
    return f"failed: {result.status}"


# -- command line ---------------------------------------------------------------------------


def _endpoint(text: str) -> MavlinkEndpoint:
    try:
        return MavlinkEndpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str, what: str, limit: float = math.inf) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (0 < value <= limit) or not math.isfinite(value):
        bound = "" if limit == math.inf else f" and at most {limit:g}"
        raise argparse.ArgumentTypeError(f"{what}: expected a number above 0{bound}, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser, *, link_options: bool = True) -> None:
    """Add the gateway's options to ``parser`` (the ``corequad-gs gateway`` subparser).

    With ``link_options`` (default) also the session's: ``--port``, ``--baud``,
    ``--key``/``--insecure``, ``--state``, ``--log``, with the defaults of
    ``corequad-gs send``; pass ``False`` when the parser already has them (a parent)."""

    parser.add_argument(
        "--mavlink",
        metavar="URL",
        action="append",
        type=_endpoint,
        help=f"udpout:HOST:PORT or udpin:HOST:PORT; repeat for several ground stations "
        f"(default {DEFAULT_MAVLINK_URL}, QGroundControl's port)",
    )
    parser.add_argument(
        "--tlog",
        metavar="FILE",
        default=DEFAULT_TLOG_PATH,
        help=f"telemetry log of everything sent and received, appended "
        f"(default {DEFAULT_TLOG_PATH})",
    )
    parser.add_argument(
        "--rate",
        metavar="HZ",
        type=lambda t: _positive(t, "--rate", MAX_RATE_HZ),
        default=DEFAULT_RATE_HZ,
        help=f"per drone: ATTITUDE, positions, SYS_STATUS, GPS_RAW_INT rate "
        f"(default {DEFAULT_RATE_HZ:g}; HEARTBEAT is 1 Hz)",
    )
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=lambda t: _positive(t, "--timeout"),
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds to wait for a drone's ACK before COMMAND_ACK FAILED "
        f"(default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=lambda t: _positive(t, "--duration"),
        default=None,
        help="stop after S seconds (default: run until Ctrl-C)",
    )
    if not link_options:
        return
    add_session_options(parser)
    add_service_options(parser)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _connect_or_open(args: argparse.Namespace, prog: str) -> tuple[Any, Session | None]:
    """The ground station the gateway drives: a running service's, as its client
    (:class:`groundstation.remote.RemoteGroundStation`), or a session of its own
    (``--no-service``, or no service runs). :class:`SessionError` if neither can be had."""
    remote = served_ground_station(args, "gateway")
    if remote is not None:
        hello = remote.hello
        print(
            f"{prog}: a client of the corequad-gs service at {format_address(remote.address)} "
            f"(port {hello.get('port')}, fleet {hello.get('fleet_id')}); the service keeps "
            "the link when the gateway stops",
            flush=True,
        )
        return remote, None
    session = Session(SessionOptions.from_args(args), "gateway")
    return session.gs, session


def run_from_args(args: argparse.Namespace) -> int:
    """Run the gateway for parsed ``args`` (:func:`add_arguments`) until ``--duration``
    passed or Ctrl-C (exit 0). With a ``corequad-gs serve`` running (``--service``) the
    gateway is its client; otherwise it opens the relay's port and serves other tools
    itself while it runs (``--no-service``: neither). Errors are one line on stderr: 2 for a
    bad command line found late (no key), 1 for a failed job (port, endpoint or tlog cannot
    be opened, the service went away)."""
    prog = f"{PROG} gateway"
    endpoints = list(args.mavlink or [MavlinkEndpoint(DEFAULT_MAVLINK_URL)])
    try:
        gs, session = _connect_or_open(args, prog)
    except SessionError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    remote = gs if session is None else None
    code = 1
    gateway: MavlinkGateway | None = None
    service: FleetService | None = None
    previous_sigterm = on_sigterm(_interrupt)  # SIGTERM ends it as Ctrl-C does
    try:
        if session is not None:
            try:
                service = start_service(session, args, "gateway")
            except ServiceError as exc:
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return code
        try:
            tlog = TlogWriter(args.tlog)
        except OSError as exc:
            why = exc.strerror or exc
            print(f"{prog}: error: cannot open tlog {args.tlog}: {why}", file=sys.stderr)
            return code
        gateway = MavlinkGateway(
            gs,
            endpoints,
            tlog=tlog,
            rate_hz=args.rate,
            command_timeout=args.timeout,
            report=lambda line: print(line, flush=True),
            service=service,
        )
        try:
            gateway.open()
        except OSError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return code
        where = ", ".join(
            ep.url + (f" (bound {ep.address[0]}:{ep.address[1]})" if ep.kind == "udpin" else "")
            for ep in endpoints
            if ep.address is not None
        )
        gs.log.write("gateway_start", mavlink=[ep.url for ep in endpoints], tlog=tlog.path)
        print(f"gateway: MAVLink on {where}; tlog {tlog.path}", flush=True)
        stop = None if remote is None else (lambda: remote.lost is not None)
        with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C is how a gateway stops
            gateway.run(args.duration, stop)
        if remote is not None and remote.lost is not None:
            print(f"{prog}: error: {remote.problems()[0]}", file=sys.stderr)
            return code
        code = 0
        return code
    finally:
        if gateway is not None:
            gs.log.write(
                "gateway_end",
                systems=sorted(gateway.systems),
                sent=gateway.sent,
                received=gateway.received,
                unknown_target=gateway.unknown_target,
                tlog_frames=gateway.tlog.frames if gateway.tlog else 0,
            )
            gateway.close()
        if service is not None:
            service.close("the gateway stopped")
        on_sigterm(previous_sigterm)
        if session is not None:
            session.close(code)
        else:
            gs.close()
