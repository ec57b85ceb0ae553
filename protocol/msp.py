"""MultiWii Serial Protocol (MSP) as Betaflight speaks it: frames, payload codecs, a parser.

Facts: ``/work/shared/reference/protocols.md`` §1.6, §3 and §9 (Betaflight ``src/main/msp/``
``msp_serial.c``, ``msp.c``, ``msp_protocol.h``, ``msp_box.c``, ``fc/runtime_config.h``).
Everything is little-endian.

Framing (``dir`` is ``<`` request to the FC, ``>`` reply, ``!`` error reply):

=================  ========================================================  ==================
variant            bytes                                                     check
=================  ========================================================  ==================
v1                 ``$ M dir size:u8 cmd:u8 payload ck``                     XOR size..payload
v1 jumbo           ``$ M dir 0xFF cmd size:u16 payload ck``                  XOR 0xFF..payload
v2 native          ``$ X dir flag:u8 cmd:u16 size:u16 payload crc``          CRC-8/DVB-S2
                                                                             of flag..payload
v2 over v1         v1 frame, cmd 255 (``MSP_V2_FRAME_ID``), v1 payload =     inner CRC-8,
                   ``flag cmd:u16 size:u16 payload crc``                     outer XOR
=================  ========================================================  ==================

Neither check covers ``$``, the version byte or the direction byte, so a corrupted direction
(``<`` to ``>``) still makes a valid frame. Betaflight sends a v1 reply as jumbo when its
payload is 255 bytes or more; the encoders here do the same. Its inbound parser takes at
most ``MSP_PORT_INBUF_SIZE`` (192) payload bytes, knows no jumbo and only the ``<`` and
``>`` directions (:meth:`MspParser.for_flight_controller` parses like it). For a
v2-over-v1 frame of 249 or more payload bytes Betaflight's encoder (``mspSerialEncode``)
writes the jumbo length *after* the v2 header, a layout no parser reads; the encoders here
put it where v1 jumbo has it, right after the command byte.

A decoded :class:`MspFrame` has ``fields`` holding the payload's values as transmitted (raw
integers in Betaflight's units, never scaled) when this module knows the payload layout for
that command and direction, else ``{}``. Layouts known, with Betaflight's field names:

========================  =====  ==========================================================
command                   dir    fields (units)
========================  =====  ==========================================================
MSP_API_VERSION 1         >      mspProtocolVersion, apiVersionMajor, apiVersionMinor
MSP_FC_VARIANT 2          >      flightControllerIdentifier (4 chars, "BTFL")
MSP_FC_VERSION 3          >      versionMajor, versionMinor, versionPatchLevel
                                 [, versionString]; CalVer builds: year−2000, month, patch
MSP_BOARD_INFO 4          >      see ``BOARD_INFO_FIELDS``; older, shorter layouts decode to
                                 the fields present
MSP_NAME 10               >      craftName (text, no length byte)
MSP_MODE_RANGES 34        >      modeRanges: list of {permanentId, auxChannelIndex,
                                 startStep, endStep} (µs = 900 + 25·step)
MSP_SET_MODE_RANGE 35     <      index, permanentId, auxChannelIndex, startStep, endStep
                                 [, modeLogic, linkedTo]
MSP_FEATURE_CONFIG 36     >      featureMask
MSP_RX_MAP 64             >      rcmap: 8 raw channel indices, rcmap[internal] = raw
MSP_SET_RX_MAP 65         <      rcmap
MSP_SET_ARMING_DISABLED   <      armingDisabled [, runawayTakeoffPreventionDisabled]
MSP_STATUS 101 / _EX 150  >      see ``STATUS_FIELDS``
MSP_RAW_IMU 102           >      acc, gyro, mag: 3 × i16 each (x, y, z; units below)
MSP_MOTOR 104             >      motor: u16 per motor (1000–2000 "external" µs, 0 = none)
MSP_RC 105                >      rcData: u16 per channel, internal order R, P, Y, T, AUX1…
MSP_ATTITUDE 108          >      roll, pitch (0.1°), yaw (whole degrees 0–359)
MSP_ALTITUDE 109          >      altitude (i32 cm), vario (i16 cm/s)
MSP_ANALOG 110            >      legacyBatteryVoltage (0.1 V), mAhDrawn (mAh), rssi (0–1023),
                                 amperage (i16, 0.01 A) [, batteryVoltage (0.01 V)]
MSP_RC_TUNING 111         >      the rate profile: rcRate/rcExpo/rate Roll, Pitch, Yaw (CLI
                                 units), tpaRate, thrMid8, thrExpo8, tpaBreakpoint
                                 [, throttleLimitType, throttleLimitPercent]
                                 [, rateLimitRoll/Pitch/Yaw (°/s)] [, ratesType]
                                 [, thrHover8]; meaning: ``protocol.betaflight_rates``
MSP_PID_ADVANCED 94       >      the first 18 bytes, up to levelAngleLimit (°); the rest in
                                 ``trailing``
MSP_BOXNAMES 116          >      boxNames: list of str (";"-terminated on the wire)
MSP_BOXIDS 119            >      permanentIds: list of box permanent ids (``BOX_NAMES``)
MSP_UID 160               >      uid: 3 × u32
MSP_SET_RAW_RC 200        <      channels: u16 µs per channel in *raw* RX order, ≤ 18
MSP_SET_MOTOR 214         <      motor: u16 per motor (1000–2000)
========================  =====  ==========================================================

MSP_RAW_IMU units (Betaflight ``src/main/msp/msp.c`` and ``sensors/gyro_init.c`` at tags
4.4.0, 4.5.0 and master): the accelerometer up to 4.4.x is ``accADC / scale`` with the
"MultiWii units" scale 8 if acc_1G > 2048, 4 if > 1024, 2 if >= 512, else 1 (an MPU6000,
acc_1G 2048, sends 512 per g; SITL, acc_1G 256, sends 256); from 4.5.0 (commit 4c86e31d1e,
PR #13026, API 1.46) it is ``accADC`` itself (MPU6000 2048 per g, SITL 256 per g). The gyro
is ``gyroRateDps()`` = ``gyroADCf / scale`` in all three, i.e. raw LSB (16.384 per °/s for
a 2000 °/s sensor, and for SITL, whose virtual gyro has that scale: 939 at 1 rad/s), not °/s
despite the name. mag is magADC, raw. :func:`raw_imu_acc_scales` lists the accelerometer
scales an FC may send by its identification; the scale itself is the FC's sensor's, so a
receiver checks it at rest (1 g).

MSP_BOXIDS and MSP_BOXNAMES take an optional page byte in the request (master
``serializeBoxReply``): page n holds boxes 32·n … 32·n + 31; a page shorter than 32 is the
last (firmware without paging ignores the byte and sends all).

Requests of the read commands carry no layout (an empty request decodes to ``{}``); the
replies of the write commands are empty acks (``{}``); error frames decode to ``{}``.

Stream rules of :class:`MspParser` (see ``protocol.stream``): ``$`` followed by a byte other
than ``M`` or ``X`` is not a frame (one ``unknown_start`` byte, scanning goes on); a
direction byte not accepted is ``malformed``; a size above ``max_payload`` is ``oversized``
(decided from the header); a bad XOR or CRC is ``bad_checksum``; a v2-over-v1 frame whose
inner size disagrees with its outer size is ``malformed``, one whose inner CRC is wrong
``bad_checksum`` (all these rescan from the byte after the ``$``). A sound frame whose payload
does not fit the layout of its command is ``bad_length`` (skipped whole), unless the parser
was built with ``keep_undecodable=True``: then it comes out with ``fields == {}`` and the
reason in ``decode_error`` (a flight controller must see such a request to answer ``!``).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from protocol.crc import crc8_dvb_s2, xor8
from protocol.stream import (
    BAD_CHECKSUM,
    BAD_LENGTH,
    MALFORMED,
    OVERSIZED,
    UNKNOWN_START,
    StreamParser,
)

__all__ = [
    "ARMING_DISABLE_FLAG_CLI_NAMES",
    "ARMING_DISABLE_FLAG_NAMES",
    "ARMING_DISABLE_FLAG_NAMES_BY_VERSION",
    "BOARD_INFO_FIELDS",
    "BOX_IDS",
    "BOX_NAMES",
    "COMMAND_IDS",
    "COMMAND_NAMES",
    "DEFAULT_MAX_PAYLOAD",
    "DEFAULT_RCMAP",
    "DIRECTIONS",
    "DIR_ERROR",
    "DIR_REPLY",
    "DIR_REQUEST",
    "JUMBO_FRAME_SIZE_LIMIT",
    "MAX_MODE_RANGE_STEP",
    "MAX_SUPPORTED_RC_CHANNEL_COUNT",
    "MSP_API_RAW_ACC",
    "MSP_PORT_INBUF_SIZE",
    "MSP_PORT_OUTBUF_SIZE",
    "RX_MAPPABLE_CHANNEL_COUNT",
    "STATUS_FIELDS",
    "MspFrame",
    "MspFramer",
    "MspParser",
    "active_boxes",
    "arming_disable_flag_names",
    "command_id",
    "command_name",
    "decode_frame",
    "decode_payload",
    "encode_error",
    "encode_frame",
    "encode_payload",
    "encode_request",
    "encode_response",
    "flight_mode_flags",
    "internal_from_raw",
    "raw_from_internal",
    "raw_imu_acc_scales",
    "rcmap_from_string",
    "rcmap_to_string",
    "step_to_us",
    "us_to_step",
]

# -- commands (msp_protocol.h) ----------------------------------------------------------

MSP_PROTOCOL_VERSION = 0  # the first byte of the MSP_API_VERSION reply, not a command

MSP_API_VERSION = 1
MSP_FC_VARIANT = 2
MSP_FC_VERSION = 3
MSP_BOARD_INFO = 4
MSP_BUILD_INFO = 5
MSP_NAME = 10
MSP_SET_NAME = 11
MSP_BATTERY_CONFIG = 32
MSP_SET_BATTERY_CONFIG = 33
MSP_MODE_RANGES = 34
MSP_SET_MODE_RANGE = 35
MSP_FEATURE_CONFIG = 36
MSP_SET_FEATURE_CONFIG = 37
MSP_RX_MAP = 64
MSP_SET_RX_MAP = 65
MSP_REBOOT = 68
MSP_DATAFLASH_SUMMARY = 70
MSP_DATAFLASH_READ = 71
MSP_PID_ADVANCED = 94
MSP_CAMERA_CONTROL = 98
MSP_SET_ARMING_DISABLED = 99
MSP_STATUS = 101
MSP_RAW_IMU = 102
MSP_SERVO = 103
MSP_MOTOR = 104
MSP_RC = 105
MSP_RAW_GPS = 106
MSP_COMP_GPS = 107
MSP_ATTITUDE = 108
MSP_ALTITUDE = 109
MSP_ANALOG = 110
MSP_RC_TUNING = 111
MSP_PID = 112
MSP_BOXNAMES = 116
MSP_PIDNAMES = 117
MSP_BOXIDS = 119
MSP_BATTERY_STATE = 130
MSP_MOTOR_CONFIG = 131
MSP_STATUS_EX = 150
MSP_UID = 160
MSP_SET_RAW_RC = 200
MSP_ACC_CALIBRATION = 205
MSP_MAG_CALIBRATION = 206
MSP_SET_MOTOR = 214
MSP_EEPROM_WRITE = 250
MSP_DEBUG = 254
MSP_V2_FRAME = 255  # msp_protocol.h's name
MSP2_MCU_INFO = 0x300C

MSP_V2_FRAME_ID = MSP_V2_FRAME  # msp.h's name (msp_serial.c uses it)

# Every MSP_* / MSP2_* integer defined above is a command but these two; the framing
# constants (MSP_PORT_INBUF_SIZE ...) come below on purpose.
_NOT_COMMANDS = {"MSP_PROTOCOL_VERSION", "MSP_V2_FRAME_ID"}
COMMAND_IDS: dict[str, int] = {
    name: value
    for name, value in list(globals().items())
    if name.startswith(("MSP_", "MSP2_")) and isinstance(value, int) and name not in _NOT_COMMANDS
}
COMMAND_NAMES: dict[int, str] = {value: name for name, value in COMMAND_IDS.items()}

# -- framing constants (msp_serial.c / msp_serial.h / rx.h / rc_modes.h) ----------------

DIR_REQUEST = "<"
DIR_REPLY = ">"
DIR_ERROR = "!"
DIRECTIONS = DIR_REQUEST + DIR_REPLY + DIR_ERROR

JUMBO_FRAME_SIZE_LIMIT = 255  # v1 size byte meaning "jumbo"; payloads >= this go jumbo
MSP_PORT_INBUF_SIZE = 192  # the FC drops inbound payloads larger than this
MSP_PORT_OUTBUF_SIZE = 4096 + 16  # the FC's reply buffer with flash (dataflash block + info)
DEFAULT_MAX_PAYLOAD = MSP_PORT_OUTBUF_SIZE  # the largest reply payload Betaflight can send
MAX_SUPPORTED_RC_CHANNEL_COUNT = 18
RX_MAPPABLE_CHANNEL_COUNT = 8
MAX_MODE_ACTIVATION_CONDITION_COUNT = 20
CHANNEL_RANGE_MIN = 900
CHANNEL_RANGE_MAX = 2100
CHANNEL_RANGE_STEP_WIDTH = 25
MIN_MODE_RANGE_STEP = 0
MAX_MODE_RANGE_STEP = (CHANNEL_RANGE_MAX - CHANNEL_RANGE_MIN) // CHANNEL_RANGE_STEP_WIDTH  # 48

_LEAD = 0x24  # '$'
_V1 = 0x4D  # 'M'
_V2 = 0x58  # 'X'
_V1_HEADER = 5  # $ M dir size cmd
_V1_JUMBO_HEADER = 7  # ... + u16 size
_V2_HEADER = 8  # $ X dir flag cmd:u16 size:u16
_V2_INNER_HEADER = 5  # flag cmd:u16 size:u16

# -- box permanent ids (msp_box.c, master) ----------------------------------------------

BOX_NAMES: dict[int, str] = {
    0: "ARM",
    1: "ANGLE",
    2: "HORIZON",
    3: "ALTHOLD",
    4: "ANTI GRAVITY",
    5: "MAG",
    6: "HEADFREE",
    7: "HEADADJ",
    8: "CAMSTAB",
    11: "POS HOLD",
    12: "PASSTHRU",
    13: "BEEPER",
    15: "LEDLOW",
    17: "CALIB",
    19: "OSD DISABLE",
    20: "TELEMETRY",
    23: "SERVO1",
    24: "SERVO2",
    25: "SERVO3",
    26: "BLACKBOX",
    27: "FAILSAFE",
    28: "AIR MODE",
    29: "3D DISABLE",
    30: "FPV ANGLE MIX",
    31: "BLACKBOX ERASE",
    32: "CAMERA CONTROL 1",
    33: "CAMERA CONTROL 2",
    34: "CAMERA CONTROL 3",
    35: "FLIP OVER AFTER CRASH",
    36: "PREARM",
    37: "GPS BEEP SATELLITE COUNT",
    39: "VTX PIT MODE",
    40: "USER1",
    41: "USER2",
    42: "USER3",
    43: "USER4",
    44: "PID AUDIO",
    45: "PARALYZE",
    46: "GPS RESCUE",
    47: "ACRO TRAINER",
    48: "VTX CONTROL DISABLE",
    49: "LAUNCH CONTROL",
    50: "MSP OVERRIDE",
    51: "STICK COMMANDS DISABLE",
    52: "BEEPER MUTE",
    53: "READY",
    54: "LAP TIMER RESET",  # 4.5 ends here
    55: "CHIRP",
    56: "AUTOPILOT",
    57: "WP CAPTURE",
}
"""Betaflight box (flight mode) names by permanent id, as MSP_BOXIDS / MSP_MODE_RANGES send."""

BOX_IDS: dict[str, int] = {name: box for box, name in BOX_NAMES.items()}

# -- arming-disable flags (fc/runtime_config.h, per version; protocols.md §1.6) --------

_ARMING_COMMON = (
    "NO_GYRO",
    "FAILSAFE",
    "RX_FAILSAFE",
    "NOT_DISARMED",
    "BOXFAILSAFE",
    "RUNAWAY_TAKEOFF",
    "CRASH_DETECTED",
    "THROTTLE",
    "ANGLE",
    "BOOT_GRACE_TIME",
    "NOPREARM",
    "LOAD",
    "CALIBRATING",
    "CLI",
    "CMS_MENU",
    "BST",
    "MSP",
    "PARALYZE",
    "GPS",
    "RESC",
    "DSHOT_TELEM",
    "REBOOT_REQUIRED",
    "DSHOT_BITBANG",
    "ACC_CALIBRATION",
    "MOTOR_PROTOCOL",
)
_ARMING_4_4 = (
    *_ARMING_COMMON[:3],
    "BAD_RX_RECOVERY",
    *_ARMING_COMMON[4:20],
    "RPMFILTER",
    *_ARMING_COMMON[21:],
    "ARM_SWITCH",
)
_ARMING_4_5 = (*_ARMING_COMMON, "ARM_SWITCH")
_ARMING_2025_12 = (*_ARMING_COMMON, "CRASHFLIP", "ALTHOLD", "POSHOLD", "ARM_SWITCH")
_ARMING_2026_12 = (*_ARMING_COMMON, "CRASHFLIP", "ALTHOLD", "POSHOLD", "AUTOPILOT", "ARM_SWITCH")

ARMING_DISABLE_FLAG_NAMES_BY_VERSION: dict[str, tuple[str, ...]] = {
    "4.4": _ARMING_4_4,
    "4.5": _ARMING_4_5,
    "2025.12": _ARMING_2025_12,
    "2026.12": _ARMING_2026_12,
}
"""Names of the arming-disable flag bits (``ARMING_DISABLED_`` prefix dropped) by firmware."""

ARMING_DISABLE_FLAG_NAMES: dict[int, tuple[str, ...]] = {
    26: _ARMING_4_5,  # 4.4 also sends 26; see arming_disable_flag_names(api_version=...)
    29: _ARMING_2025_12,
    30: _ARMING_2026_12,
}
"""Flag names keyed by the count byte MSP_STATUS carries (``armingDisableFlagsCount``)."""

ARMING_DISABLE_FLAG_CLI_NAMES: tuple[str, ...] = (
    "NOGYRO",
    "FAILSAFE",
    "RXLOSS",
    "NOT_DISARMED",
    "BOXFAILSAFE",
    "RUNAWAY",
    "CRASH",
    "THROTTLE",
    "ANGLE",
    "BOOTGRACE",
    "NOPREARM",
    "LOAD",
    "CALIB",
    "CLI",
    "CMS",
    "BST",
    "MSP",
    "PARALYZE",
    "GPS",
    "RESCUE_SW",
    "DSHOT_TELEM",
    "REBOOT_REQD",
    "DSHOT_BBANG",
    "NO_ACC_CAL",
    "MOTOR_PROTO",
    "FLIP_SWITCH",
    "ALT_HOLD_SW",
    "POS_HOLD_SW",
    "AUTOPILOT_SW",
    "ARM_SWITCH",
)
"""The names the master (2026.12) CLI ``status`` prints for the 30 flags."""

_API_4_4 = (1, 45)


def arming_disable_flag_names(
    flags: int, count: int, *, api_version: tuple[int, int] | None = None
) -> list[str]:
    """Names of the set bits of ``armingDisableFlags``, lowest bit first.

    ``count`` is the ``armingDisableFlagsCount`` byte of the same MSP_STATUS reply: it tells
    the firmware generation (26: 4.4/4.5, 29: 2025.12, 30: 2026.12). 4.4 and 4.5 both send 26
    but name bits 3 and 20 differently; pass ``api_version`` (from MSP_API_VERSION) and 1.45
    or older reads as 4.4. For a count not in the table the bits every version shares are
    named, the top bit (``count - 1``) is ARM_SWITCH as in every version, the rest ``BIT<n>``.
    """
    _check_int("flags", flags, 0, 0xFFFFFFFF)
    _check_int("count", count, 0, 0xFF)
    if count == 26 and api_version is not None and tuple(api_version) <= _API_4_4:
        table: Sequence[str | None] = _ARMING_4_4
    elif count in ARMING_DISABLE_FLAG_NAMES:
        table = ARMING_DISABLE_FLAG_NAMES[count]
    else:
        table = [name if name == _ARMING_4_4[i] else None for i, name in enumerate(_ARMING_COMMON)]
        table += [None] * max(0, count - len(table))
        if count > 0:
            table[count - 1] = "ARM_SWITCH"
    return [
        (table[bit] if bit < len(table) else None) or f"BIT{bit}"
        for bit in range(flags.bit_length())
        if flags >> bit & 1
    ]


# -- mode ranges and channel maps -------------------------------------------------------


def step_to_us(step: int) -> int:
    """The channel value (µs) of a mode-range step: ``900 + 25·step``, step 0..48."""
    _check_int("step", step, MIN_MODE_RANGE_STEP, MAX_MODE_RANGE_STEP)
    return CHANNEL_RANGE_MIN + CHANNEL_RANGE_STEP_WIDTH * step


def us_to_step(us: int) -> int:
    """The mode-range step of a channel value (µs), as Betaflight's CHANNEL_VALUE_TO_STEP:
    constrained to 900..2100, then ``(us - 900) // 25``."""
    if not isinstance(us, int) or isinstance(us, bool):
        raise ValueError(f"channel value {us!r} is not an integer (µs)")
    us = min(max(us, CHANNEL_RANGE_MIN), CHANNEL_RANGE_MAX)
    return (us - CHANNEL_RANGE_MIN) // CHANNEL_RANGE_STEP_WIDTH


_RC_CHANNEL_LETTERS = "AERT1234"  # internal order: roll, pitch, yaw, throttle, AUX1..4

DEFAULT_RCMAP = (0, 1, 3, 2, 4, 5, 6, 7)
"""Betaflight's default ``map AETR1234`` as MSP_RX_MAP sends it."""


def rcmap_from_string(text: str) -> list[int]:
    """The rcmap of a Betaflight ``map`` string (``"AETR1234"`` → ``[0, 1, 3, 2, 4, 5, 6, 7]``).

    Position p of the string is raw channel p; the letter there (A roll, E pitch, R yaw,
    T throttle, 1–4 AUX1–4) is the internal channel it feeds; rcmap[internal] = raw.
    """
    if (
        not isinstance(text, str)
        or len(text) != RX_MAPPABLE_CHANNEL_COUNT
        or sorted(text.upper()) != sorted(_RC_CHANNEL_LETTERS)
    ):
        raise ValueError(f"rc map {text!r} is not a permutation of {_RC_CHANNEL_LETTERS!r}")
    rcmap = [0] * RX_MAPPABLE_CHANNEL_COUNT
    for raw, letter in enumerate(text.upper()):
        rcmap[_RC_CHANNEL_LETTERS.index(letter)] = raw
    return rcmap


def _check_rcmap(rcmap: Sequence[int]) -> None:
    if sorted(rcmap) != list(range(RX_MAPPABLE_CHANNEL_COUNT)):
        raise ValueError(f"rcmap {list(rcmap)!r} is not a permutation of 0..7")


def rcmap_to_string(rcmap: Sequence[int]) -> str:
    """The ``map`` string of an rcmap (inverse of :func:`rcmap_from_string`)."""
    _check_rcmap(rcmap)
    letters = [""] * RX_MAPPABLE_CHANNEL_COUNT
    for internal, raw in enumerate(rcmap):
        letters[raw] = _RC_CHANNEL_LETTERS[internal]
    return "".join(letters)


def raw_from_internal(internal: Sequence[int], rcmap: Sequence[int] = DEFAULT_RCMAP) -> list[int]:
    """Reorder channel values from internal order (roll, pitch, yaw, throttle, AUX1…) into the
    raw RX order MSP_SET_RAW_RC takes. Channels from the 9th on are not mapped (as in rx.c)."""
    raw = list(internal)
    for i, r in _mapped_channels(rcmap, len(internal)):
        raw[r] = internal[i]
    return raw


def internal_from_raw(raw: Sequence[int], rcmap: Sequence[int] = DEFAULT_RCMAP) -> list[int]:
    """Reorder raw RX order channel values into internal order (the order MSP_RC reports)."""
    internal = list(raw)
    for i, r in _mapped_channels(rcmap, len(raw)):
        internal[i] = raw[r]
    return internal


def _mapped_channels(rcmap: Sequence[int], n: int) -> list[tuple[int, int]]:
    """(internal, raw) channel pairs the rcmap maps among ``n`` channels (rx.c maps the first
    eight: rcData[internal] = raw[rcmap[internal]])."""
    _check_rcmap(rcmap)
    pairs = list(enumerate(rcmap[: min(n, RX_MAPPABLE_CHANNEL_COUNT)]))
    for internal, raw in pairs:
        if raw >= n:
            raise ValueError(
                f"rcmap maps internal channel {internal} to raw channel {raw}, "
                f"beyond the {n} channels given"
            )
    return pairs


def flight_mode_flags(status_fields: Mapping[str, Any]) -> int:
    """All flight-mode bits of an MSP_STATUS reply as one integer: the first 32 bits plus the
    ``extraFlightModeFlags`` bytes (bits 32 and up). Bit i is the i-th box of MSP_BOXIDS."""
    extra = status_fields.get("extraFlightModeFlags", b"")
    return status_fields["flightModeFlags"] | int.from_bytes(extra, "little") << 32


MSP_API_RAW_ACC = (1, 46)  # MSP_API_VERSION (major, minor) from which MSP_RAW_IMU sends accADC raw
_ACC_1G = (256, 512, 1024, 2048, 4096)  # accelerometer scales of Betaflight's drivers (per g)


def raw_imu_acc_scales(variant: str, api_version: tuple[int, int] | None) -> tuple[int, ...]:
    """The accelerometer scales (LSB per g) an FC identified by ``variant`` (MSP_FC_VARIANT)
    and ``api_version`` (MSP_API_VERSION major, minor) may send in MSP_RAW_IMU, most likely
    first. Betaflight before API 1.46 divides by the MultiWii scale: 512 (acc_1G 1024 and
    up) or 256 (acc_1G 512 and below, SITL); from 1.46 the sensor's own acc_1G. Another
    variant or an unknown version: any of them."""
    if variant == "BTFL" and api_version is not None:
        if tuple(api_version) < MSP_API_RAW_ACC:
            return (512, 256)
        return (2048, 256, 4096, 1024, 512)
    return (512, 2048, 256, 1024, 4096)


def active_boxes(status_fields: Mapping[str, Any], permanent_ids: Sequence[int]) -> list[int]:
    """Permanent ids of the boxes (flight modes) an MSP_STATUS reply reports active.

    ``permanent_ids`` is the MSP_BOXIDS reply of the same FC: the status bits index that list,
    not the permanent ids. ARM is ``0 in active_boxes(...)``.
    """
    bits = flight_mode_flags(status_fields)
    return [box for i, box in enumerate(permanent_ids) if bits >> i & 1]


# -- payload codecs ---------------------------------------------------------------------

_INTS: dict[str, tuple[struct.Struct, int, int]] = {
    "u8": (struct.Struct("<B"), 0, 0xFF),
    "u16": (struct.Struct("<H"), 0, 0xFFFF),
    "u32": (struct.Struct("<I"), 0, 0xFFFFFFFF),
    "i16": (struct.Struct("<h"), -0x8000, 0x7FFF),
    "i32": (struct.Struct("<i"), -0x80000000, 0x7FFFFFFF),
}
_VECTORS: dict[str, tuple[str, int]] = {"i16x3": ("i16", 3), "u32x3": ("u32", 3)}
_SIGNATURE_LENGTH = 32


class _Short(Exception):
    """The payload ends inside a field."""


def _check_int(what: str, value: Any, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{what} = {value!r} is not an integer in {lo}..{hi}")


def _text_bytes(what: str, value: Any) -> bytes:
    if not isinstance(value, str):
        raise ValueError(f"{what} = {value!r} is not a str")
    try:
        return value.encode("latin-1")
    except UnicodeEncodeError:
        raise ValueError(f"{what} = {value!r} has characters outside latin-1") from None


def _read(kind: str, data: bytes, pos: int) -> tuple[Any, int]:
    """Read one field of ``kind`` at ``data[pos]``; return (value, next position)."""
    n = len(data)
    if kind in _INTS:
        st = _INTS[kind][0]
        if pos + st.size > n:
            raise _Short
        return st.unpack_from(data, pos)[0], pos + st.size
    if kind in _VECTORS:
        elem, count = _VECTORS[kind]
        values = []
        for _ in range(count):
            value, pos = _read(elem, data, pos)
            values.append(value)
        return values, pos
    if kind == "char4":
        if pos + 4 > n:
            raise _Short
        return data[pos : pos + 4].decode("latin-1"), pos + 4
    if kind == "pstr":
        if pos >= n or pos + 1 + data[pos] > n:
            raise _Short
        end = pos + 1 + data[pos]
        return data[pos + 1 : end].decode("latin-1"), end
    if kind == "sig32":
        if pos + _SIGNATURE_LENGTH > n:
            raise _Short
        return data[pos : pos + _SIGNATURE_LENGTH], pos + _SIGNATURE_LENGTH
    raise AssertionError(kind)


def _write_plain(kind: str, value: Any, out: bytearray) -> bool:
    """:func:`_write` for an int or int vector field whose values are plain ints in range,
    without the field's name (formatting it costs more than the write); False, having
    written nothing, for anything else (then :func:`_write` writes it or says why not)."""
    ints = _INTS.get(kind)
    if ints is not None:
        if type(value) is int and ints[1] <= value <= ints[2]:
            out += ints[0].pack(value)
            return True
        return False
    vector = _VECTORS.get(kind)
    if vector is None or type(value) not in (list, tuple) or len(value) != vector[1]:
        return False
    st, lo, hi = _INTS[vector[0]]
    for v in value:
        if type(v) is not int or not lo <= v <= hi:
            return False
    for v in value:
        out += st.pack(v)
    return True


def _write(kind: str, what: str, value: Any, out: bytearray) -> None:
    """Append field ``what`` of ``kind``; ValueError naming it when ``value`` does not fit."""
    if kind in _INTS:
        st, lo, hi = _INTS[kind]
        _check_int(what, value, lo, hi)
        out += st.pack(value)
    elif kind in _VECTORS:
        elem, count = _VECTORS[kind]
        if (
            isinstance(value, (str, bytes))
            or not isinstance(value, Sequence)
            or (len(value) != count)
        ):
            raise ValueError(f"{what} = {value!r} is not a sequence of {count} {elem}")
        for i, v in enumerate(value):
            _write(elem, f"{what}[{i}]", v, out)
    elif kind == "char4":
        raw = _text_bytes(what, value)
        if len(raw) != 4:
            raise ValueError(f"{what} = {value!r} is not 4 characters")
        out += raw
    elif kind == "pstr":
        raw = _text_bytes(what, value)
        if len(raw) > 255:
            raise ValueError(f"{what} = {value!r} is longer than 255 characters")
        out.append(len(raw))
        out += raw
    elif kind == "sig32":
        if not isinstance(value, (bytes, bytearray)) or len(value) != _SIGNATURE_LENGTH:
            raise ValueError(f"{what} = {value!r} is not {_SIGNATURE_LENGTH} bytes")
        out += value
    else:
        raise AssertionError(kind)


def _check_names(codec: str, fields: Mapping[str, Any], allowed: Iterable[str]) -> None:
    unknown = set(fields) - set(allowed)
    if unknown:
        raise ValueError(f"{codec} has no field {sorted(unknown)[0]!r}")


class _Codec:
    """The payload layout of one command in one direction."""

    name: str
    direction: str

    def decode(self, payload: bytes) -> dict[str, Any]:
        raise NotImplementedError

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        raise NotImplementedError

    def _bad_length(self, payload: bytes, why: str = "does not fit its layout") -> ValueError:
        return ValueError(f"{self.name} payload of {len(payload)} bytes {why}")


class _Fields(_Codec):
    """Required fields, then optional groups that later firmware appended (each present only
    if all before it are), then optionally unknown ``trailing`` bytes kept for newer layouts."""

    def __init__(
        self,
        name: str,
        direction: str,
        required: Sequence[tuple[str, str]],
        optional: Sequence[Sequence[tuple[str, str]]] = (),
        trailing: bool = False,
    ) -> None:
        self.name = name
        self.direction = direction
        self.required = tuple(required)
        self.optional = tuple(tuple(g) for g in optional)
        self.trailing = trailing
        self.names = [f for f, _ in self.required] + [f for g in self.optional for f, _ in g]
        if trailing:
            self.names.append("trailing")

    def decode(self, payload: bytes) -> dict[str, Any]:
        fields: dict[str, Any] = {}
        n = len(payload)
        try:
            pos = 0
            for field, kind in self.required:
                fields[field], pos = _read(kind, payload, pos)
            for group in self.optional:
                if pos == n:
                    break
                for field, kind in group:
                    fields[field], pos = _read(kind, payload, pos)
        except _Short:
            raise self._bad_length(payload) from None
        if pos < n:
            if not self.trailing or len(fields) < len(self.names) - 1:
                raise self._bad_length(payload, f"has {n - pos} bytes beyond its layout")
            fields["trailing"] = payload[pos:]
        return fields

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, self.names)
        out = bytearray()
        for field, kind in self.required:
            if field not in fields:
                raise ValueError(f"{self.name} needs field {field!r}")
            value = fields[field]
            if not _write_plain(kind, value, out):
                _write(kind, f"{self.name} {field}", value, out)
        missing = None
        for group in self.optional:
            present = [f for f, _ in group if f in fields]
            if not present:
                missing = missing or group[0][0]
                continue
            if len(present) < len(group) or missing:
                lack = missing or next(f for f, _ in group if f not in fields)
                raise ValueError(f"{self.name} field {present[0]!r} needs field {lack!r} too")
            for field, kind in group:
                value = fields[field]
                if not _write_plain(kind, value, out):
                    _write(kind, f"{self.name} {field}", value, out)
        if "trailing" in fields:
            if missing:
                raise ValueError(f"{self.name} trailing bytes need field {missing!r} first")
            if not isinstance(fields["trailing"], (bytes, bytearray)):
                raise ValueError(f"{self.name} trailing = {fields['trailing']!r} is not bytes")
            out += fields["trailing"]
        return bytes(out)


class _Array(_Codec):
    """The whole payload is one list of integers (``count`` exact or up to ``max_count``)."""

    def __init__(
        self,
        name: str,
        direction: str,
        field: str,
        kind: str,
        count: int | None = None,
        max_count: int | None = None,
    ) -> None:
        self.name = name
        self.direction = direction
        self.field = field
        self.kind = kind
        self.count = count
        self.max_count = max_count
        self.struct, self.lo, self.hi = _INTS[kind]

    def _check_count(self, n: int) -> str | None:
        if self.count is not None and n != self.count:
            return f"has {n} values, not {self.count}"
        if self.max_count is not None and n > self.max_count:
            return f"has {n} values, more than {self.max_count}"
        return None

    def decode(self, payload: bytes) -> dict[str, Any]:
        size = self.struct.size
        if len(payload) % size:
            raise self._bad_length(payload, f"is not a whole number of {self.kind}")
        n = len(payload) // size
        why = self._check_count(n)
        if why:
            raise self._bad_length(payload, why)
        fmt = f"<{n}{self.struct.format[-1]}"
        return {self.field: list(struct.unpack(fmt, payload))}

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, (self.field,))
        if self.field not in fields:
            raise ValueError(f"{self.name} needs field {self.field!r}")
        values = fields[self.field]
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
            raise ValueError(f"{self.name} {self.field} = {values!r} is not a sequence")
        why = self._check_count(len(values))
        if why:
            raise ValueError(f"{self.name} {self.field} = {list(values)!r} {why}")
        lo, hi = self.lo, self.hi
        for i, v in enumerate(values):
            if type(v) is not int or not lo <= v <= hi:  # else _check_int passes
                _check_int(f"{self.name} {self.field}[{i}]", v, lo, hi)
        return struct.pack(f"<{len(values)}{self.struct.format[-1]}", *values)


class _Text(_Codec):
    """The whole payload is text without a length byte (MSP_NAME)."""

    def __init__(self, name: str, direction: str, field: str) -> None:
        self.name = name
        self.direction = direction
        self.field = field

    def decode(self, payload: bytes) -> dict[str, Any]:
        return {self.field: payload.decode("latin-1")}

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, (self.field,))
        return _text_bytes(f"{self.name} {self.field}", fields.get(self.field, ""))


class _BoxNames(_Codec):
    """``"ARM;ANGLE;"``: every name followed by ``;``."""

    name = "MSP_BOXNAMES"
    direction = DIR_REPLY
    field = "boxNames"

    def decode(self, payload: bytes) -> dict[str, Any]:
        if not payload:
            return {self.field: []}
        if payload[-1:] != b";":
            raise self._bad_length(payload, "does not end with ';'")
        return {self.field: payload[:-1].decode("latin-1").split(";")}

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, (self.field,))
        names = fields.get(self.field, [])
        if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
            raise ValueError(f"{self.name} {self.field} = {names!r} is not a list of str")
        out = bytearray()
        for i, box in enumerate(names):
            raw = _text_bytes(f"{self.name} {self.field}[{i}]", box)
            if b";" in raw:
                raise ValueError(f"{self.name} {self.field}[{i}] = {box!r} contains ';'")
            out += raw + b";"
        return bytes(out)


_MODE_RANGE_KEYS = ("permanentId", "auxChannelIndex", "startStep", "endStep")


class _ModeRanges(_Codec):
    """MSP_MODE_RANGES: 4 bytes per mode activation condition (Betaflight sends 20)."""

    name = "MSP_MODE_RANGES"
    direction = DIR_REPLY
    field = "modeRanges"

    def decode(self, payload: bytes) -> dict[str, Any]:
        if len(payload) % 4:
            raise self._bad_length(payload, "is not a whole number of 4-byte ranges")
        ranges = [
            dict(zip(_MODE_RANGE_KEYS, payload[i : i + 4], strict=True))
            for i in range(0, len(payload), 4)
        ]
        return {self.field: ranges}

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, (self.field,))
        ranges = fields.get(self.field, [])
        if not isinstance(ranges, Sequence):
            raise ValueError(f"{self.name} {self.field} = {ranges!r} is not a list")
        out = bytearray()
        for i, entry in enumerate(ranges):
            if not isinstance(entry, Mapping) or set(entry) != set(_MODE_RANGE_KEYS):
                raise ValueError(
                    f"{self.name} {self.field}[{i}] = {entry!r} is not a dict of "
                    f"{', '.join(_MODE_RANGE_KEYS)}"
                )
            for key in _MODE_RANGE_KEYS:
                _write("u8", f"{self.name} {self.field}[{i}].{key}", entry[key], out)
        return bytes(out)


STATUS_FIELDS = (
    ("cycleTime", "u16", "PID task delta time, µs"),
    ("i2cErrorCount", "u16", "I2C errors"),
    ("sensors", "u16", "bit0 ACC, 1 BARO, 2 MAG, 3 GPS, 4 RANGEFINDER, 5 GYRO, 6 OPTICALFLOW"),
    ("flightModeFlags", "u32", "flight-mode bits 0..31; bit i = i-th box of MSP_BOXIDS"),
    ("pidProfileIndex", "u8", "current PID profile"),
    ("averageSystemLoadPercent", "u16", "0..100"),
    ("gyroCycleTime", "u16", "MSP_STATUS only: 0"),
    ("pidProfileCount", "u8", "MSP_STATUS_EX only (instead of gyroCycleTime)"),
    ("rateProfileIndex", "u8", "MSP_STATUS_EX only: current control-rate profile"),
    ("extraFlightModeFlags", "bytes", "flight-mode bits 32 and up; a count byte precedes them"),
    ("armingDisableFlagsCount", "u8", "number of arming-disable flags: 26, 29, 30 by version"),
    ("armingDisableFlags", "u32", "bits named by arming_disable_flag_names()"),
    ("configStateFlags", "u8", "bit0 reboot required"),
    ("cpuTemp", "u16", "°C (API 1.46+)"),
    ("controlRateProfileCount", "u8", "(master)"),
    ("batteryProfileCount", "u8", "(API 1.48+)"),
    ("batteryProfileIndex", "u8", "(API 1.48+)"),
    ("trailing", "bytes", "bytes a newer firmware appended, kept so encoding reproduces them"),
)
"""MSP_STATUS / MSP_STATUS_EX fields in wire order: (name, type, meaning).

Fields from ``armingDisableFlagsCount`` on are present as far as the reply reaches (4.5:
up to cpuTemp, master: all); ``extraFlightModeFlags`` keeps the byte count as transmitted.
"""

_STATUS_HEAD = struct.Struct("<HHHIBH")  # cycleTime .. averageSystemLoadPercent, 13 bytes
_STATUS_TAIL: tuple[tuple[tuple[str, str], ...], ...] = (
    (("armingDisableFlagsCount", "u8"), ("armingDisableFlags", "u32")),
    (("configStateFlags", "u8"),),
    (("cpuTemp", "u16"),),
    (("controlRateProfileCount", "u8"),),
    (("batteryProfileCount", "u8"), ("batteryProfileIndex", "u8")),
)


class _Status(_Codec):
    """MSP_STATUS and MSP_STATUS_EX (they differ in bytes 13–14)."""

    direction = DIR_REPLY

    def __init__(self, name: str, profile_fields: tuple[tuple[str, str], ...]) -> None:
        self.name = name
        self.profile = profile_fields
        self.head_names = [name for name, _, _ in STATUS_FIELDS[:6]]
        self.tail = _Fields(name, DIR_REPLY, (), _STATUS_TAIL, trailing=True)
        self.names = [
            *self.head_names,
            *(f for f, _ in profile_fields),
            "extraFlightModeFlags",
            *self.tail.names,
        ]

    def decode(self, payload: bytes) -> dict[str, Any]:
        n = len(payload)
        if n < 16 or n < 16 + payload[15]:
            raise self._bad_length(payload)
        fields = dict(zip(self.head_names, _STATUS_HEAD.unpack_from(payload), strict=True))
        pos = 13
        for field, kind in self.profile:
            fields[field], pos = _read(kind, payload, pos)
        extra = payload[15]
        fields["extraFlightModeFlags"] = payload[16 : 16 + extra]
        try:
            fields.update(self.tail.decode(payload[16 + extra :]))
        except ValueError:
            raise self._bad_length(payload) from None
        return fields

    def encode(self, fields: Mapping[str, Any]) -> bytes:
        _check_names(self.name, fields, self.names)
        out = bytearray()
        for field, kind in (*((f, k) for f, k, _ in STATUS_FIELDS[:6]), *self.profile):
            if field not in fields:
                raise ValueError(f"{self.name} needs field {field!r}")
            _write(kind, f"{self.name} {field}", fields[field], out)
        extra = fields.get("extraFlightModeFlags", b"")
        if not isinstance(extra, (bytes, bytearray)) or len(extra) > 255:
            raise ValueError(f"{self.name} extraFlightModeFlags = {extra!r} is not 0..255 bytes")
        out.append(len(extra))
        out += extra
        tail = {k: v for k, v in fields.items() if k in self.tail.names}
        out += self.tail.encode(tail)
        return bytes(out)


BOARD_INFO_FIELDS = (
    ("boardIdentifier", "char4", '4 upper-case characters ("SITL")'),
    ("hardwareRevision", "u16", ""),
    ("boardType", "u8", "0 FC, 2 FC with MAX7456 OSD"),
    ("targetCapabilities", "u8", "bit0 VCP, 1 soft serial, 3 flash bootloader, 6 RX bind"),
    ("targetName", "pstr", "u8 length + characters"),
    ("boardName", "pstr", ""),
    ("manufacturerId", "pstr", ""),
    ("signature", "sig32", "32 bytes"),
    ("mcuTypeId", "u8", "254 in master: ask MSP2_MCU_INFO"),
    ("configurationState", "u8", "(API 1.42)"),
    ("gyroSampleRateHz", "u16", "(API 1.43)"),
    ("configurationProblems", "u32", "bit0 acc needs calibration, bit1 motor protocol off"),
    ("spiDeviceCount", "u8", "(API 1.44)"),
    ("i2cDeviceCount", "u8", "(API 1.44)"),
    ("trailing", "bytes", "bytes a newer firmware appended"),
)
"""MSP_BOARD_INFO fields in wire order: (name, type, meaning). Older firmware stops earlier;
the fields after ``hardwareRevision`` are present as far as the reply reaches."""


_CODECS: dict[int, _Codec] = {}


def _add(cmd: int, codec: _Codec) -> None:
    _CODECS[cmd] = codec


_add(
    MSP_API_VERSION,
    _Fields(
        "MSP_API_VERSION",
        DIR_REPLY,
        [("mspProtocolVersion", "u8"), ("apiVersionMajor", "u8"), ("apiVersionMinor", "u8")],
    ),
)
_add(
    MSP_FC_VARIANT,
    _Fields("MSP_FC_VARIANT", DIR_REPLY, [("flightControllerIdentifier", "char4")]),
)
_add(
    MSP_FC_VERSION,
    _Fields(
        "MSP_FC_VERSION",
        DIR_REPLY,
        [("versionMajor", "u8"), ("versionMinor", "u8"), ("versionPatchLevel", "u8")],
        [[("versionString", "pstr")]],
    ),
)
_add(
    MSP_BOARD_INFO,
    _Fields(
        "MSP_BOARD_INFO",
        DIR_REPLY,
        [(f, k) for f, k, _ in BOARD_INFO_FIELDS[:2]],
        [[(f, k)] for f, k, _ in BOARD_INFO_FIELDS[2:-1]],
        trailing=True,
    ),
)
_add(MSP_NAME, _Text("MSP_NAME", DIR_REPLY, "craftName"))
_add(MSP_MODE_RANGES, _ModeRanges())
_add(
    MSP_SET_MODE_RANGE,
    _Fields(
        "MSP_SET_MODE_RANGE",
        DIR_REQUEST,
        [(f, "u8") for f in ("index", *_MODE_RANGE_KEYS)],
        [[("modeLogic", "u8"), ("linkedTo", "u8")]],
    ),
)
_add(MSP_FEATURE_CONFIG, _Fields("MSP_FEATURE_CONFIG", DIR_REPLY, [("featureMask", "u32")]))
_add(MSP_RX_MAP, _Array("MSP_RX_MAP", DIR_REPLY, "rcmap", "u8", count=RX_MAPPABLE_CHANNEL_COUNT))
_add(
    MSP_SET_RX_MAP,
    _Array("MSP_SET_RX_MAP", DIR_REQUEST, "rcmap", "u8", count=RX_MAPPABLE_CHANNEL_COUNT),
)
_add(
    MSP_SET_ARMING_DISABLED,
    _Fields(
        "MSP_SET_ARMING_DISABLED",
        DIR_REQUEST,
        [("armingDisabled", "u8")],
        [[("runawayTakeoffPreventionDisabled", "u8")]],
    ),
)
_add(MSP_STATUS, _Status("MSP_STATUS", (("gyroCycleTime", "u16"),)))
_add(
    MSP_STATUS_EX,
    _Status("MSP_STATUS_EX", (("pidProfileCount", "u8"), ("rateProfileIndex", "u8"))),
)
_add(
    MSP_RAW_IMU,
    _Fields("MSP_RAW_IMU", DIR_REPLY, [("acc", "i16x3"), ("gyro", "i16x3"), ("mag", "i16x3")]),
)
_add(MSP_MOTOR, _Array("MSP_MOTOR", DIR_REPLY, "motor", "u16"))
_add(MSP_RC, _Array("MSP_RC", DIR_REPLY, "rcData", "u16"))
_add(
    MSP_ATTITUDE,
    _Fields("MSP_ATTITUDE", DIR_REPLY, [("roll", "i16"), ("pitch", "i16"), ("yaw", "i16")]),
)
_add(MSP_ALTITUDE, _Fields("MSP_ALTITUDE", DIR_REPLY, [("altitude", "i32"), ("vario", "i16")]))
_add(
    MSP_ANALOG,
    _Fields(
        "MSP_ANALOG",
        DIR_REPLY,
        [
            ("legacyBatteryVoltage", "u8"),
            ("mAhDrawn", "u16"),
            ("rssi", "u16"),
            ("amperage", "i16"),
        ],
        [[("batteryVoltage", "u16")]],
    ),
)
_add(
    MSP_RC_TUNING,
    _Fields(
        "MSP_RC_TUNING",
        DIR_REPLY,
        [
            ("rcRateRoll", "u8"),
            ("rcExpoRoll", "u8"),
            ("rateRoll", "u8"),
            ("ratePitch", "u8"),
            ("rateYaw", "u8"),
            ("tpaRate", "u8"),  # 0 since 4.3 (TPA moved to the PID profile)
            ("thrMid8", "u8"),
            ("thrExpo8", "u8"),
            ("tpaBreakpoint", "u16"),  # 0 since 4.3
            ("rcExpoYaw", "u8"),
            ("rcRateYaw", "u8"),
            ("rcRatePitch", "u8"),
            ("rcExpoPitch", "u8"),
        ],
        [
            [("throttleLimitType", "u8"), ("throttleLimitPercent", "u8")],  # API 1.41
            [("rateLimitRoll", "u16"), ("rateLimitPitch", "u16"), ("rateLimitYaw", "u16")],
            [("ratesType", "u8")],  # API 1.43
            [("thrHover8", "u8")],  # API 1.47
        ],
        trailing=True,
    ),
)
_add(
    MSP_PID_ADVANCED,
    _Fields(
        "MSP_PID_ADVANCED",
        DIR_REPLY,
        [
            ("reserved0", "u16"),
            ("reserved1", "u16"),
            ("yawPLimit", "u16"),  # 0: was pidProfile.yaw_p_limit
            ("reserved2", "u8"),
            ("vbatPidCompensation", "u8"),  # 0
            ("feedforwardTransition", "u8"),
            ("dtermSetpointWeightLow", "u8"),  # 0
            ("reserved3", "u8"),
            ("reserved4", "u8"),
            ("reserved5", "u8"),
            ("rateAccelLimit", "u16"),
            ("yawRateAccelLimit", "u16"),
            ("levelAngleLimit", "u8"),  # angle_limit, °
        ],
        trailing=True,
    ),
)
_add(MSP_BOXNAMES, _BoxNames())
_add(MSP_BOXIDS, _Array("MSP_BOXIDS", DIR_REPLY, "permanentIds", "u8"))
_add(MSP_UID, _Fields("MSP_UID", DIR_REPLY, [("uid", "u32x3")]))
_add(
    MSP_SET_RAW_RC,
    _Array(
        "MSP_SET_RAW_RC", DIR_REQUEST, "channels", "u16", max_count=MAX_SUPPORTED_RC_CHANNEL_COUNT
    ),
)
_add(MSP_SET_MOTOR, _Array("MSP_SET_MOTOR", DIR_REQUEST, "motor", "u16"))


def command_id(cmd: int | str) -> int:
    """The command number of ``cmd`` (a number, ``"MSP_ATTITUDE"`` or ``"MSP_0x1FFF"``)."""
    if isinstance(cmd, str):
        if cmd in COMMAND_IDS:
            return COMMAND_IDS[cmd]
        if cmd.startswith("MSP_0x"):
            try:
                value = int(cmd[6:], 16)
            except ValueError:
                value = -1
            if 0 <= value <= 0xFFFF:
                return value
        raise ValueError(f"unknown MSP command name {cmd!r}")
    _check_int("cmd", cmd, 0, 0xFFFF)
    return cmd


def command_name(cmd: int) -> str:
    """Betaflight's name of command ``cmd``, or ``"MSP_0xNNNN"`` when it has none here."""
    name = COMMAND_NAMES.get(cmd)
    return name if name is not None else f"MSP_0x{cmd:04X}"


def encode_payload(name_or_cmd: int | str, /, **fields: Any) -> bytes:
    """The payload of command ``name_or_cmd`` built from ``fields`` (see the module table).

    The layout is the command's reply for read commands, its request for write commands.
    A missing, unknown or out-of-range field raises ``ValueError`` naming it; so does more
    than 18 MSP_SET_RAW_RC channels. Optional trailing fields are written when given.
    """
    cmd = command_id(name_or_cmd)
    codec = _CODECS.get(cmd)
    if codec is None:
        if fields:
            raise ValueError(
                f"{command_name(cmd)} has no payload layout here; pass the payload bytes"
            )
        return b""
    return codec.encode(fields)


def decode_payload(
    cmd: int | str, payload: bytes | bytearray | memoryview, direction: str = DIR_REPLY
) -> dict[str, Any]:
    """The fields of ``payload`` of ``cmd`` sent in ``direction``.

    ``{}`` when no layout is known for that command and direction (requests of read
    commands, acks of write commands, error frames). ``ValueError`` when the payload does
    not fit the layout.
    """
    codec = _lookup_codec(command_id(cmd), direction)
    return {} if codec is None else codec.decode(bytes(payload))


def _lookup_codec(cmd: int, direction: str) -> _Codec | None:
    codec = _CODECS.get(cmd)
    if codec is None or codec.direction != direction:
        return None
    return codec


# -- frames -----------------------------------------------------------------------------


def _v1_frame(direction: str, cmd: int, payload: bytes, jumbo: bool | None) -> bytes:
    n = len(payload)
    if jumbo is None:
        jumbo = n >= JUMBO_FRAME_SIZE_LIMIT
    if n > 0xFFFF:
        raise ValueError(f"MSP v1 payload of {n} bytes exceeds 65535")
    if jumbo:
        header = bytes((JUMBO_FRAME_SIZE_LIMIT, cmd, n & 0xFF, n >> 8))
    elif n >= JUMBO_FRAME_SIZE_LIMIT:
        raise ValueError(f"an MSP v1 payload of {n} bytes needs a jumbo frame")
    else:
        header = bytes((n, cmd))
    return b"$M" + direction.encode() + header + payload + bytes((xor8(header) ^ xor8(payload),))


def encode_frame(
    direction: str,
    cmd: int | str,
    payload: bytes | bytearray | memoryview = b"",
    version: int = 1,
    *,
    flag: int = 0,
    v2_in_v1: bool = False,
    jumbo: bool | None = None,
) -> bytes:
    """A complete MSP frame.

    ``direction`` is ``"<"``, ``">"`` or ``"!"``; ``version`` 1 (``$M``) or 2. A version 2
    frame goes natively (``$X``) or, with ``v2_in_v1``, inside a v1 frame of command 255.
    ``jumbo`` (v1 framing only): None chooses jumbo for payloads of 255 bytes or more, as
    Betaflight does; True forces it. ``flag`` is the v2 flag byte (Betaflight echoes it).
    """
    if not isinstance(direction, str) or len(direction) != 1 or direction not in DIRECTIONS:
        raise ValueError(f"direction = {direction!r} is not one of {DIRECTIONS!r}")
    cmd = command_id(cmd)
    payload = bytes(payload)
    if version == 1:
        if v2_in_v1:
            raise ValueError("v2_in_v1 frames carry an MSP v2 message: use version=2")
        if flag:
            raise ValueError(f"flag = {flag!r}: MSP v1 frames have no flag byte")
        if cmd >= MSP_V2_FRAME_ID:
            raise ValueError(f"cmd = {cmd} does not fit MSP v1 (0..254); use version=2")
        return _v1_frame(direction, cmd, payload, jumbo)
    if version != 2:
        raise ValueError(f"version = {version!r} is not 1 or 2")
    _check_int("flag", flag, 0, 0xFF)
    if len(payload) > 0xFFFF:
        raise ValueError(f"MSP v2 payload of {len(payload)} bytes exceeds 65535")
    body = struct.pack("<BHH", flag, cmd, len(payload)) + payload
    body += bytes((crc8_dvb_s2(body),))
    if v2_in_v1:
        return _v1_frame(direction, MSP_V2_FRAME_ID, body, jumbo)
    if jumbo:
        raise ValueError("jumbo framing exists only in MSP v1 (or v2 inside v1)")
    return b"$X" + direction.encode() + body


def encode_request(
    cmd: int | str,
    payload: bytes | bytearray | memoryview = b"",
    version: int = 1,
    *,
    flag: int = 0,
    v2_in_v1: bool = False,
) -> bytes:
    """A request to the FC (``<``); see :func:`encode_frame`."""
    return encode_frame(DIR_REQUEST, cmd, payload, version, flag=flag, v2_in_v1=v2_in_v1)


def encode_response(
    cmd: int | str,
    payload: bytes | bytearray | memoryview = b"",
    version: int = 1,
    *,
    flag: int = 0,
    v2_in_v1: bool = False,
) -> bytes:
    """A reply from the FC (``>``), jumbo when a v1 payload is 255 bytes or more."""
    return encode_frame(DIR_REPLY, cmd, payload, version, flag=flag, v2_in_v1=v2_in_v1)


def encode_error(
    cmd: int | str, version: int = 1, *, flag: int = 0, v2_in_v1: bool = False
) -> bytes:
    """An error reply (``!``, empty payload): unknown command or MSP_RESULT_ERROR."""
    return encode_frame(DIR_ERROR, cmd, b"", version, flag=flag, v2_in_v1=v2_in_v1)


class MspFrame:
    """One MSP frame: framing variant, direction, command, payload, decoded ``fields``, raw.

    ``version`` is 2 for v2 native and for v2 inside v1 (``v2_in_v1``); ``jumbo`` tells a v1
    (or v2-in-v1) frame sent with the jumbo header. ``fields`` is ``{}`` when no layout is
    known for the command in this direction; ``decode_error`` says why a frame kept by a
    ``keep_undecodable`` parser did not decode (else None).
    """

    __slots__ = (
        "cmd",
        "decode_error",
        "direction",
        "fields",
        "flag",
        "jumbo",
        "name",
        "payload",
        "raw",
        "v2_in_v1",
        "version",
    )

    protocol = "msp"

    def __init__(
        self,
        direction: str,
        cmd: int | str,
        payload: bytes = b"",
        version: int = 1,
        *,
        flag: int = 0,
        jumbo: bool | None = None,
        v2_in_v1: bool = False,
        fields: dict[str, Any] | None = None,
        raw: bytes | None = None,
        decode_error: str | None = None,
    ) -> None:
        cmd = command_id(cmd)
        payload = bytes(payload)
        if raw is None:
            raw = encode_frame(
                direction, cmd, payload, version, flag=flag, v2_in_v1=v2_in_v1, jumbo=jumbo
            )
        if jumbo is None:
            jumbo = raw[3] == JUMBO_FRAME_SIZE_LIMIT and raw[1] == _V1
        if fields is None:
            fields = decode_payload(cmd, payload, direction)
        self.version = version
        self.jumbo = jumbo
        self.v2_in_v1 = v2_in_v1
        self.direction = direction
        self.flag = flag
        self.cmd = cmd
        self.name = command_name(cmd)
        self.payload = payload
        self.fields = fields
        self.raw = raw
        self.decode_error = decode_error

    @classmethod
    def build(
        cls,
        direction: str,
        cmd: int | str,
        version: int = 1,
        *,
        flag: int = 0,
        v2_in_v1: bool = False,
        **fields: Any,
    ) -> MspFrame:
        """The frame of ``cmd`` whose payload is encoded from ``fields``."""
        payload = encode_payload(cmd, **fields) if direction != DIR_ERROR else b""
        return cls(direction, cmd, payload, version, flag=flag, v2_in_v1=v2_in_v1)

    def to_bytes(self) -> bytes:
        """Encode the frame again from its attributes (equals ``raw`` for a parsed frame)."""
        return encode_frame(
            self.direction,
            self.cmd,
            self.payload,
            self.version,
            flag=self.flag,
            v2_in_v1=self.v2_in_v1,
            jumbo=self.jumbo,
        )

    @property
    def is_error(self) -> bool:
        return self.direction == DIR_ERROR

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MspFrame):
            return NotImplemented
        return self.raw == other.raw and self.fields == other.fields

    __hash__ = None  # type: ignore[assignment]  # fields is a mutable dict

    def __repr__(self) -> str:
        variant = f"v{self.version}" + (" in v1" if self.v2_in_v1 else "")
        variant += " jumbo" if self.jumbo else ""
        body = self.fields if self.fields or not self.payload else f"payload={self.payload.hex()}"
        return f"MspFrame({self.direction}{self.name}, {variant}, {body})"


def decode_frame(data: bytes | bytearray | memoryview, *, strict: bool = True) -> MspFrame:
    """Decode exactly one complete frame; ``ValueError`` if ``data`` is anything else.

    A sound frame whose payload does not fit its command's layout raises too, unless
    ``strict`` is False: then it comes back with ``fields == {}`` and ``decode_error`` set.
    """
    data = bytes(data)
    if not data or data[0] != _LEAD:
        raise ValueError(f"not an MSP frame: {data[:8].hex()}")
    frame, end, reason = MspFramer(keep_undecodable=True).parse(data, 0)
    if frame is None:
        raise ValueError(f"not a valid MSP frame ({reason or 'incomplete'}): {data[:8].hex()}")
    if end != len(data):
        raise ValueError(f"{len(data) - end} bytes after the MSP frame")
    if strict and frame.decode_error:
        raise ValueError(frame.decode_error)
    return frame


# -- stream parsing ---------------------------------------------------------------------


class MspFramer:
    """Recognises MSP frames of every variant for :class:`protocol.stream.StreamParser`.

    ``directions``: the direction bytes accepted (others are ``malformed``); ``max_payload``
    bounds the payload (and how long a corrupted size can make the parser wait);
    ``accept_jumbo=False`` treats a v1 size byte of 255 as oversized, as the FC does.
    """

    lead = _LEAD

    def __init__(
        self,
        directions: str = DIRECTIONS,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        *,
        accept_jumbo: bool = True,
        keep_undecodable: bool = False,
    ) -> None:
        if not directions or any(d not in DIRECTIONS for d in directions):
            raise ValueError(f"directions = {directions!r} is not a subset of {DIRECTIONS!r}")
        _check_int("max_payload", max_payload, 0, 0xFFFF)
        self.directions = directions
        self._dirs = frozenset(directions.encode())
        self.max_payload = max_payload
        self.accept_jumbo = accept_jumbo
        self.keep_undecodable = keep_undecodable

    def parse(self, buf: bytes, pos: int) -> tuple[MspFrame | None, int, str | None]:
        """Frame at ``buf[pos]`` (== ``$``), per the ``protocol.stream`` framer contract."""
        avail = len(buf) - pos
        if avail < 2:
            return None, pos, None
        marker = buf[pos + 1]
        if marker != _V1 and marker != _V2:
            return None, pos + 1, UNKNOWN_START
        if avail < 3:
            return None, pos, None
        if buf[pos + 2] not in self._dirs:
            return None, pos + 3, MALFORMED
        if marker == _V1:
            return self._parse_v1(buf, pos, avail)
        return self._parse_v2(buf, pos, avail)

    def _parse_v1(self, buf: bytes, pos: int, avail: int) -> tuple[Any, int, str | None]:
        if avail < _V1_HEADER:
            return None, pos, None
        size = buf[pos + 3]
        header = _V1_HEADER
        jumbo = False
        if size == JUMBO_FRAME_SIZE_LIMIT:
            if not self.accept_jumbo:
                return None, pos + _V1_HEADER, OVERSIZED
            if avail < _V1_JUMBO_HEADER:
                return None, pos, None
            size = buf[pos + 5] | buf[pos + 6] << 8
            header = _V1_JUMBO_HEADER
            jumbo = True
        if size > self.max_payload:
            return None, pos + header, OVERSIZED
        end = pos + header + size + 1
        if end > len(buf):
            return None, pos, None
        if xor8(buf[pos + 3 : end]):  # XOR including the check byte is 0 when it matches
            return None, end, BAD_CHECKSUM
        payload = buf[pos + header : end - 1]
        cmd = buf[pos + 4]
        if cmd != MSP_V2_FRAME_ID:
            return self._frame(buf, pos, end, 1, jumbo, False, 0, cmd, payload)
        # MSPv2 inside MSPv1: the v1 payload is a v2 header, the payload and its CRC-8.
        n = len(payload)
        if n < _V2_INNER_HEADER + 1:
            return None, end, MALFORMED
        inner_size = payload[3] | payload[4] << 8
        if inner_size + _V2_INNER_HEADER + 1 != n:
            return None, end, MALFORMED
        if crc8_dvb_s2(payload[:-1]) != payload[-1]:
            return None, end, BAD_CHECKSUM
        inner_cmd = payload[1] | payload[2] << 8
        inner = payload[_V2_INNER_HEADER:-1]
        return self._frame(buf, pos, end, 2, jumbo, True, payload[0], inner_cmd, inner)

    def _parse_v2(self, buf: bytes, pos: int, avail: int) -> tuple[Any, int, str | None]:
        if avail < _V2_HEADER:
            return None, pos, None
        size = buf[pos + 6] | buf[pos + 7] << 8
        if size > self.max_payload:
            return None, pos + _V2_HEADER, OVERSIZED
        end = pos + _V2_HEADER + size + 1
        if end > len(buf):
            return None, pos, None
        if crc8_dvb_s2(buf[pos + 3 : end - 1]) != buf[end - 1]:
            return None, end, BAD_CHECKSUM
        cmd = buf[pos + 4] | buf[pos + 5] << 8
        payload = buf[pos + _V2_HEADER : end - 1]
        return self._frame(buf, pos, end, 2, False, False, buf[pos + 3], cmd, payload)

    def _frame(
        self,
        buf: bytes,
        pos: int,
        end: int,
        version: int,
        jumbo: bool,
        v2_in_v1: bool,
        flag: int,
        cmd: int,
        payload: bytes,
    ) -> tuple[MspFrame | None, int, str | None]:
        direction = chr(buf[pos + 2])
        codec = _lookup_codec(cmd, direction)
        fields: dict[str, Any] = {}
        error = None
        if codec is not None:
            try:
                fields = codec.decode(payload)
            except ValueError as exc:
                if not self.keep_undecodable:
                    return None, end, BAD_LENGTH
                error = str(exc)
        # MspFrame(direction, cmd, payload, version, flag=flag, jumbo=jumbo,
        # v2_in_v1=v2_in_v1, fields=fields, raw=buf[pos:end], decode_error=error) without
        # its checks, which a parsed frame passes (cmd from the bytes, payload bytes)
        frame = _new_frame(MspFrame)
        frame.version = version
        frame.jumbo = jumbo
        frame.v2_in_v1 = v2_in_v1
        frame.direction = direction
        frame.flag = flag
        frame.cmd = cmd
        name = COMMAND_NAMES.get(cmd)
        frame.name = name if name is not None else f"MSP_0x{cmd:04X}"
        frame.payload = payload if type(payload) is bytes else bytes(payload)
        frame.fields = fields
        frame.raw = buf[pos:end]
        frame.decode_error = error
        return frame, end, None


_new_frame = object.__new__


class MspParser(StreamParser):
    """Incremental parser of an MSP byte stream (``feed``/``flush``/``stats``); never raises.

    ``directions`` accepted (default all three; a flight controller takes ``"<>"``),
    ``max_payload`` (default 4112, Betaflight's largest reply), ``accept_jumbo``,
    ``keep_undecodable`` (see the module docstring).
    """

    def __init__(
        self,
        directions: str = DIRECTIONS,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        *,
        accept_jumbo: bool = True,
        keep_undecodable: bool = False,
    ) -> None:
        self.framer = MspFramer(
            directions,
            max_payload,
            accept_jumbo=accept_jumbo,
            keep_undecodable=keep_undecodable,
        )
        super().__init__([self.framer])

    @classmethod
    def for_flight_controller(cls) -> MspParser:
        """A parser that accepts what Betaflight's serial MSP port accepts: ``<`` and ``>``,
        payloads up to 192 bytes, no jumbo; undecodable requests are kept (the FC answers
        them with ``!``)."""
        return cls(
            DIR_REQUEST + DIR_REPLY,
            MSP_PORT_INBUF_SIZE,
            accept_jumbo=False,
            keep_undecodable=True,
        )
