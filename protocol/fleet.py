"""The fleet packets the ground station and the drones exchange inside ESP-NOW.

The full specification, with byte tables, units and the reasoning behind each choice, is
``docs/fleet-protocol.md``; this module is its reference implementation. In short:

    header (26 B) | payload (type-specific) | tag (16 B)

- header: magic ``b"CQ"``, version, type, fleet id, source id, destination id, 64-bit
  sequence number (``epoch << 32 | counter``), 64-bit echo (the highest sequence number the
  sender has accepted from the destination; 0 = none);
- payload: COMMAND, ACK, TELEMETRY or HEARTBEAT, fixed-point little-endian integers;
- tag: HMAC-SHA256 over header and payload with the 32-byte fleet key, first 16 bytes.

Receiving is a pipeline (see the doc, "Receiving"): :func:`verify` (stateless: format, fleet,
tag), :func:`check_addressing`, then :class:`ReplayWindow` (per-sender sequence window) and,
for commands that need it, :func:`check_echo` (freshness). Each step answers ``None`` or a
reason from :data:`REJECT_REASONS`, so an endpoint counts rejections in one dict.

Errors: encoders raise ``ValueError`` naming the field and the value. :func:`verify` never
raises for any byte string: it returns a :class:`Verdict`. :func:`decode_unverified` and
:func:`parse_key_file` raise only :class:`FleetFormatError` / ``ValueError``.

Nothing here does I/O, reads a clock or draws random numbers: keys are generated from bytes
the caller supplies, and epochs and counters are kept by the caller (:class:`SequenceCounter`).
"""

from __future__ import annotations

import hashlib
import hmac
import operator
import re
import struct
from collections.abc import Callable, Iterator
from typing import Any, ClassVar

from protocol.espnow import ESP_NOW_MAX_DATA_LEN

__all__ = [
    "ABORT",
    "ACCEPTED",
    "ACK",
    "ALREADY_IN_MODE",
    "ARM",
    "BAD_ECHO",
    "BAD_MAGIC",
    "BAD_TAG",
    "BAD_VERSION",
    "BROADCAST_ID",
    "BUSY",
    "COMMAND",
    "COMMAND_NAMES",
    "DISARM",
    "ECHO_MAX_AGE",
    "FAILSAFE_ACTIVE",
    "FLEET_KEY_LEN",
    "FLEET_MAGIC",
    "FLEET_VERSION",
    "FRESH_ECHO_EXEMPT",
    "GNSS_FIX_NAMES",
    "GOTO",
    "GROUND_STATION_ID",
    "HEADER_LEN",
    "HEALTH_BITS",
    "HEARTBEAT",
    "HOME_UNKNOWN",
    "INSECURE_KEY",
    "INVALID_ARGUMENT",
    "IN_FLIGHT",
    "LAND",
    "LOW_BATTERY",
    "MALFORMED",
    "MAX_COMMAND_ARGS",
    "MAX_PACKET_LEN",
    "MISSION_END_HOLD",
    "MISSION_END_LAND",
    "MISSION_MAX_ITEMS",
    "MISSION_RESUME",
    "MISSION_START",
    "MISSION_UPLOAD",
    "MODE_NAMES",
    "NOT_ARMED",
    "NOT_FLYING",
    "NOT_FOR_ME",
    "NO_GNSS_FIX",
    "PAYLOAD_LENGTHS",
    "PING",
    "PREARM_FAILED",
    "REFLECTED",
    "REJECT_REASONS",
    "REPLAYED",
    "RESULT_NAMES",
    "STALE",
    "STALE_COMMAND",
    "STALE_DETAIL",
    "TAG_LEN",
    "TAKEOFF",
    "TELEMETRY",
    "TOO_OLD",
    "TYPE_NAMES",
    "UNANCHORED",
    "UNSUPPORTED",
    "WRONG_EPOCH",
    "WRONG_FLEET",
    "YAW_KEEP",
    "Ack",
    "Command",
    "FleetFormatError",
    "FleetKey",
    "FleetPacket",
    "Heartbeat",
    "ReplayWindow",
    "SequenceCounter",
    "Telemetry",
    "Verdict",
    "check_addressing",
    "check_echo",
    "check_epoch",
    "decode_unverified",
    "derive_fleet_id",
    "encode_packet",
    "format_key_file",
    "generate_key",
    "make_seq",
    "parse_key_file",
    "split_seq",
    "verify",
]

# -- constants -------------------------------------------------------------------------------

FLEET_MAGIC = b"CQ"
FLEET_VERSION = 3  # 3: MISSION_UPLOAD/MISSION_START; TELEMETRY's mission progress, body rates
# (2: COMMAND carries original_seq, a retransmission names its first attempt)
HEADER_LEN = 26
TAG_LEN = 16
FLEET_KEY_LEN = 32
MAX_PACKET_LEN = ESP_NOW_MAX_DATA_LEN  # every packet must fit one ESP-NOW v1.0 send
MAX_COMMAND_ARGS = 32  # argument bytes of a command this version does not define

GROUND_STATION_ID = 0
BROADCAST_ID = 255  # destination only; drones are 1..254

# Message types
COMMAND = 0x01
ACK = 0x02
TELEMETRY = 0x03
HEARTBEAT = 0x04
TYPE_NAMES = {COMMAND: "COMMAND", ACK: "ACK", TELEMETRY: "TELEMETRY", HEARTBEAT: "HEARTBEAT"}

# Commands (0 is never a command: a zeroed buffer must not fly)
TAKEOFF = 1
LAND = 2
ABORT = 3
GOTO = 4
ARM = 5
DISARM = 6
PING = 7
MISSION_UPLOAD = 8
MISSION_START = 9
COMMAND_NAMES = {
    TAKEOFF: "TAKEOFF",
    LAND: "LAND",
    ABORT: "ABORT",
    GOTO: "GOTO",
    ARM: "ARM",
    DISARM: "DISARM",
    PING: "PING",
    MISSION_UPLOAD: "MISSION_UPLOAD",
    MISSION_START: "MISSION_START",
}
# Commands a drone may execute without a fresh echo: they only make a flight end sooner
# (or do nothing), so a delayed or broadcast copy is never worse than the original.
FRESH_ECHO_EXEMPT = frozenset({LAND, ABORT, PING})
YAW_KEEP = 0x7FFF  # GOTO yaw_cdeg: keep the current heading
HOME_UNKNOWN = -(1 << 31)  # HEARTBEAT home_lat_e7/home_lon_e7/home_alt_mm: no home set
MISSION_MAX_ITEMS = 16  # waypoints of one MISSION_UPLOAD: 9 + 4 + 16 × 12 = 205 payload bytes
MISSION_END_HOLD = 0  # MISSION_UPLOAD end: hold at the last waypoint
MISSION_END_LAND = 1  # ... land there
MISSION_RESUME = 255  # MISSION_START first_item: carry on where the uploaded mission stopped

# ACK result codes
ACCEPTED = 0
ALREADY_IN_MODE = 1
NOT_ARMED = 2
LOW_BATTERY = 3
NO_GNSS_FIX = 4
BUSY = 5
INVALID_ARGUMENT = 6
UNSUPPORTED = 7
IN_FLIGHT = 8
NOT_FLYING = 9
FAILSAFE_ACTIVE = 10
PREARM_FAILED = 11
STALE_COMMAND = 12
RESULT_NAMES = {
    ACCEPTED: "ACCEPTED",
    ALREADY_IN_MODE: "ALREADY_IN_MODE",
    NOT_ARMED: "NOT_ARMED",
    LOW_BATTERY: "LOW_BATTERY",
    NO_GNSS_FIX: "NO_GNSS_FIX",
    BUSY: "BUSY",
    INVALID_ARGUMENT: "INVALID_ARGUMENT",
    UNSUPPORTED: "UNSUPPORTED",
    IN_FLIGHT: "IN_FLIGHT",
    NOT_FLYING: "NOT_FLYING",
    FAILSAFE_ACTIVE: "FAILSAFE_ACTIVE",
    PREARM_FAILED: "PREARM_FAILED",
    STALE_COMMAND: "STALE_COMMAND",
}

# Flight modes (TELEMETRY, HEARTBEAT)
MODE_NAMES = {
    0: "DISARMED",
    1: "ARMED",
    2: "TAKEOFF",
    3: "HOLD",
    4: "GOTO",
    5: "LAND",
    6: "ABORT",
    7: "FAILSAFE",
    8: "MISSION",
    9: "LANDED",
}

# GNSS fix type, as u-blox UBX NAV-PVT fixType
GNSS_FIX_NAMES = {0: "NO_FIX", 1: "DEAD_RECKONING", 2: "2D", 3: "3D", 4: "GNSS_DR", 5: "TIME_ONLY"}

# Health flags (TELEMETRY, HEARTBEAT): a set bit is a fault; unknown bits are ignored.
HEALTH_BITS = {
    "BARO_FAULT": 1 << 0,
    "MAG_FAULT": 1 << 1,
    "GNSS_FAULT": 1 << 2,
    "FC_LINK_LOST": 1 << 3,
    "GROUND_LINK_LOST": 1 << 4,
    "BATTERY_LOW": 1 << 5,
    "BATTERY_CRITICAL": 1 << 6,
    "ESTIMATOR_FAULT": 1 << 7,
    "GEOFENCE_BREACH": 1 << 8,
    "IMPACT_DETECTED": 1 << 9,
    "FC_ARMING_BLOCKED": 1 << 10,
    "SCHEDULER_OVERRUN": 1 << 11,
    "BATTERY_UNMONITORED": 1 << 12,  # no voltage to act on: the low-battery failsafe is off
    "FC_IMU_SCALE": 1 << 13,  # the FC's accelerometer scale is not known (yet), or wrong
    "ESTIMATOR_RESET": 1 << 14,  # an impact reset the position estimate; re-converging
}

# Rejection reasons (verify, check_addressing, ReplayWindow, check_echo/check_epoch)
MALFORMED = "malformed"  # wrong length, unknown type, or a field breaking its rules
BAD_MAGIC = "bad_magic"  # not a corequad packet
BAD_VERSION = "bad_version"  # a corequad packet of another protocol version
WRONG_FLEET = "wrong_fleet"  # a fleet id other than ours (another fleet, or another key)
BAD_TAG = "bad_tag"  # forged or altered
NOT_FOR_ME = "not_for_me"  # addressed to another node
REFLECTED = "reflected"  # claims to come from ourselves
REPLAYED = "replayed"  # a sequence number already accepted from that sender
TOO_OLD = "too_old"  # below the sender's replay window
UNANCHORED = "unanchored"  # echo 0 where a fresh echo is required
WRONG_EPOCH = "wrong_epoch"  # echo names another epoch of ours (before our last restart)
BAD_ECHO = "bad_echo"  # echo names a packet we have not sent
STALE = "stale"  # echo older than the freshness limit
REJECT_REASONS = (
    MALFORMED,
    BAD_MAGIC,
    BAD_VERSION,
    WRONG_FLEET,
    BAD_TAG,
    NOT_FOR_ME,
    REFLECTED,
    REPLAYED,
    TOO_OLD,
    UNANCHORED,
    WRONG_EPOCH,
    BAD_ECHO,
    STALE,
)
# ACK detail for STALE_COMMAND: which freshness check failed
STALE_DETAIL = {UNANCHORED: 1, WRONG_EPOCH: 2, BAD_ECHO: 3, STALE: 4}

ECHO_MAX_AGE = 64  # packets: ~5.8 s of a drone's 11 packets/s (10 Hz TELEMETRY + 1 Hz HEARTBEAT)

_HEADER = struct.Struct("<2sBBIBBQQ")
assert _HEADER.size == HEADER_LEN
_U32 = 0xFFFFFFFF
_MIN_SEQ = 1 << 32  # epoch 1, counter 0
_U64 = (1 << 64) - 1
_INT32_MAX = 0x7FFFFFFF


class FleetFormatError(ValueError):
    """Bytes that are not a well-formed fleet packet; ``reason`` is from ``REJECT_REASONS``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.detail = message


# -- sequence numbers ---------------------------------------------------------------------


def make_seq(epoch: int, counter: int) -> int:
    """The 64-bit sequence number ``epoch << 32 | counter`` (epoch 1..2³²−1)."""
    if not isinstance(epoch, int) or not 1 <= epoch <= _U32:
        raise ValueError(f"epoch: must be 1..{_U32}, got {epoch!r}")
    if not isinstance(counter, int) or not 0 <= counter <= _U32:
        raise ValueError(f"counter: must be 0..{_U32}, got {counter!r}")
    return epoch << 32 | counter


def split_seq(seq: int) -> tuple[int, int]:
    """``(epoch, counter)`` of a sequence number."""
    return seq >> 32, seq & _U32


class SequenceCounter:
    """The sender side of sequence numbers: one per node, all destinations share it.

    ``epoch`` must be larger than every epoch this node used before (a boot counter
    persisted *before* the first transmission, or the ground station's UNIX time); the
    counter restarts at 1 each epoch. ``last`` is the most recent number issued
    (``epoch << 32`` before the first), which is what :func:`check_echo` compares echoes to.
    """

    __slots__ = ("_counter", "epoch")

    def __init__(self, epoch: int, counter: int = 0) -> None:
        make_seq(epoch, counter)  # validates both
        self.epoch = epoch
        self._counter = counter

    @property
    def last(self) -> int:
        return self.epoch << 32 | self._counter

    def next(self) -> int:
        """Issue the next sequence number. ``OverflowError`` once the 2³² counter is spent:
        the node must then start a new epoch (persist epoch + 1), as after a reboot."""
        if self._counter >= _U32:
            raise OverflowError(f"sequence counter of epoch {self.epoch} exhausted")
        self._counter += 1
        return self.epoch << 32 | self._counter


# -- keys ------------------------------------------------------------------------------------

INSECURE_KEY = bytes(FLEET_KEY_LEN)  # the published key of --insecure mode: no security
_FLEET_ID_LABEL = b"corequad fleet id v1"
_KEY_LINE = re.compile(r"[0-9a-fA-F]{64}")
_FLEET_ID_COMMENT = re.compile(r"fleet id\s*(?:=|:)?\s*0x([0-9a-fA-F]{8})\b")


def derive_fleet_id(key: bytes) -> int:
    """The 32-bit fleet id of a fleet key: first 4 bytes (little-endian) of
    HMAC-SHA256(key, "corequad fleet id v1"). Public; reveals nothing about the key."""
    key = _check_key(key)
    digest = hmac.new(key, _FLEET_ID_LABEL, hashlib.sha256).digest()
    return int.from_bytes(digest[:4], "little")


def _check_key(key: Any) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != FLEET_KEY_LEN:
        shown = f"{len(key)} bytes" if isinstance(key, (bytes, bytearray)) else repr(type(key))
        raise ValueError(f"key: a fleet key is {FLEET_KEY_LEN} bytes, got {shown}")
    return bytes(key)


class FleetKey:
    """A 32-byte fleet key with its derived fleet id and a prepared HMAC state.

    ``repr`` shows the fleet id, never the key.
    """

    __slots__ = ("_hmac", "_key", "fleet_id")

    def __init__(self, key: bytes) -> None:
        self._key = _check_key(key)
        self.fleet_id = derive_fleet_id(self._key)
        self._hmac = hmac.new(self._key, digestmod=hashlib.sha256)

    @classmethod
    def insecure(cls) -> FleetKey:
        """The published all-zero key of ``--insecure`` mode (authenticates nothing)."""
        return cls(INSECURE_KEY)

    @property
    def key(self) -> bytes:
        return self._key

    @property
    def is_insecure(self) -> bool:
        return hmac.compare_digest(self._key, INSECURE_KEY)

    def tag(self, data: bytes | bytearray | memoryview) -> bytes:
        """HMAC-SHA256(key, data) truncated to ``TAG_LEN`` bytes."""
        h = self._hmac.copy()
        h.update(data)
        return h.digest()[:TAG_LEN]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FleetKey):
            return NotImplemented
        return hmac.compare_digest(self._key, other._key)

    def __hash__(self) -> int:
        return self.fleet_id

    def __repr__(self) -> str:
        suffix = ", insecure" if self.is_insecure else ""
        return f"FleetKey(fleet_id=0x{self.fleet_id:08x}{suffix})"


def generate_key(random_bytes: bytes) -> FleetKey:
    """A new fleet key from exactly 32 bytes of the caller's CSPRNG (``os.urandom(32)``).

    Rejects input whose bytes are all equal (a zero-filled buffer from a broken generator,
    or the insecure key).
    """
    key = _check_key(random_bytes)
    if key.count(key[0]) == len(key):
        raise ValueError("key: the random bytes are all equal; the random source is broken")
    return FleetKey(key)


def format_key_file(key: FleetKey) -> str:
    """The text of a key file: two comment lines (the second names the fleet id) and the
    key as 64 lower-case hex digits."""
    if not isinstance(key, FleetKey):
        raise ValueError(f"key: expected a FleetKey, got {type(key).__name__}")
    return (
        "# corequad fleet key (HMAC-SHA256, 32 bytes). Secret: it can command the fleet.\n"
        f"# fleet id 0x{key.fleet_id:08x}\n"
        f"{key.key.hex()}\n"
    )


def parse_key_file(text: str) -> FleetKey:
    """Read a key file's text: ``#`` comment lines and blank lines are ignored, exactly one
    line must hold 64 hex digits. A ``fleet id 0x…`` comment, if present, must match the key
    (it catches a mistyped or truncated key). ``ValueError`` says what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"key file: expected text, got {type(text).__name__}")
    key_lines: list[str] = []
    claimed: list[int] = []
    for number, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            match = _FLEET_ID_COMMENT.search(stripped)
            if match:
                claimed.append(int(match.group(1), 16))
            continue
        if not _KEY_LINE.fullmatch(stripped):
            raise ValueError(
                f"key file: line {number} is neither a comment nor 64 hex digits "
                f"({len(stripped)} characters)"
            )
        key_lines.append(stripped)
    if len(key_lines) != 1:
        raise ValueError(f"key file: expected exactly one key line, found {len(key_lines)}")
    key = FleetKey(bytes.fromhex(key_lines[0]))
    for fleet_id in claimed:
        if fleet_id != key.fleet_id:
            raise ValueError(
                f"key file: the comment names fleet id 0x{fleet_id:08x} but the key's fleet id "
                f"is 0x{key.fleet_id:08x} (key line damaged?)"
            )
    return key


# -- payloads --------------------------------------------------------------------------------

# A field: (name, struct code, lowest, highest, extra allowed values)
_Field = tuple[str, str, int, int, tuple[int, ...]]

_INT_RANGE = {
    "b": (-128, 127),
    "B": (0, 0xFF),
    "h": (-32768, 32767),
    "H": (0, 0xFFFF),
    "i": (-(1 << 31), _INT32_MAX),
    "I": (0, _U32),
    "Q": (0, _U64),
}


def _f(name: str, code: str, lo: int | None = None, hi: int | None = None, *extra: int) -> _Field:
    tlo, thi = _INT_RANGE[code]
    return (name, code, tlo if lo is None else lo, thi if hi is None else hi, extra)


def _check_int(field: _Field, value: Any) -> int:
    name, _code, lo, hi, extra = field
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name}: expected an int, got {value!r}")
    if not (lo <= value <= hi or value in extra):
        allowed = f"{lo}..{hi}" + "".join(f" or {x}" for x in extra)
        raise ValueError(f"{name}: {value} is out of range ({allowed})")
    return value


class _StructPayload:
    """A payload that is a fixed struct of integer fields (class attribute ``FIELDS``)."""

    __slots__ = ()
    TYPE: ClassVar[int]
    FIELDS: ClassVar[tuple[_Field, ...]]
    DEFAULTS: ClassVar[dict[str, int]] = {}  # fields that may be left out, and their value
    _STRUCT: ClassVar[struct.Struct]

    _NAMES: ClassVar[frozenset[str]]
    _GET: ClassVar[Callable[[Any], tuple[int, ...]]]
    # the fields narrower than their struct code, as (index, lowest, highest, extra)
    _NARROW: ClassVar[tuple[tuple[int, int, int, tuple[int, ...]], ...]]
    _DIRECT: ClassVar[bool]  # from_bytes may set the fields itself (the constructor is ours)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        fields = cls.FIELDS
        cls._STRUCT = struct.Struct("<" + "".join(f[1] for f in fields))
        cls._NAMES = frozenset(f[0] for f in fields)
        if len(fields) > 1:
            cls._GET = operator.attrgetter(*(f[0] for f in fields))
        else:  # attrgetter of one name gives the value, not a 1-tuple
            cls._GET = staticmethod(lambda obj: tuple(getattr(obj, f[0]) for f in fields))
        cls._NARROW = tuple(
            (i, lo, hi, extra)
            for i, (_name, code, lo, hi, extra) in enumerate(fields)
            if (lo, hi) != _INT_RANGE[code] or extra
        )
        cls._DIRECT = cls.__init__ is _StructPayload.__init__

    def __init__(self, **values: int) -> None:
        if not self._NAMES.issuperset(values):
            unknown = set(values) - self._NAMES
            raise ValueError(f"{sorted(unknown)[0]}: not a field of {type(self).__name__}")
        defaults = self.DEFAULTS
        for field in self.FIELDS:
            name, _code, lo, hi, extra = field
            value = values.get(name, defaults.get(name))
            if value is None:
                raise ValueError(f"{name}: missing")
            if type(value) is not int or not (lo <= value <= hi or value in extra):
                value = _check_int(field, value)  # raises, or passes an int subclass on
            setattr(self, name, value)

    @property
    def name(self) -> str:
        return TYPE_NAMES[self.TYPE]

    @property
    def fields(self) -> dict[str, int]:
        return {f[0]: getattr(self, f[0]) for f in self.FIELDS}

    def to_bytes(self) -> bytes:
        return self._STRUCT.pack(*self._GET(self))

    @classmethod
    def from_bytes(cls, data: bytes) -> _StructPayload:
        """Decode the payload; ``FleetFormatError(MALFORMED)`` if a field breaks its rules."""
        if len(data) != cls._STRUCT.size:
            raise FleetFormatError(
                MALFORMED,
                f"{TYPE_NAMES[cls.TYPE]} payload is {cls._STRUCT.size} bytes, got {len(data)}",
            )
        unpacked = cls._STRUCT.unpack(data)
        if cls._DIRECT:
            # struct gives ints in range of their codes: only the narrower fields need a
            # check, and when they pass, cls(**values) would set each one as it is
            for i, lo, hi, extra in cls._NARROW:
                v = unpacked[i]
                if not (lo <= v <= hi or v in extra):
                    break
            else:
                obj = object.__new__(cls)
                for field, v in zip(cls.FIELDS, unpacked, strict=True):
                    setattr(obj, field[0], v)
                return obj
        values = dict(zip((f[0] for f in cls.FIELDS), unpacked, strict=True))
        try:
            return cls(**values)
        except ValueError as exc:
            raise FleetFormatError(MALFORMED, str(exc)) from None

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self.fields == other.fields  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v}" for k, v in self.fields.items())
        return f"{type(self).__name__}({inner})"


class Telemetry(_StructPayload):
    """TELEMETRY (drone → ground, 10 Hz): mode, NED state, attitude, battery, GNSS, link,
    the uploaded mission's progress (``mission_item`` of ``mission_count``; both 0 by
    default: no mission) and the body rates (mrad/s, FRD; 0 by default)."""

    TYPE = TELEMETRY
    FIELDS = (
        _f("mode", "B"),
        _f("gnss_fix", "B", 0, 5),
        _f("satellites", "B"),
        _f("battery_percent", "B", 0, 100, 255),
        _f("battery_mv", "H"),
        _f("north_mm", "i"),
        _f("east_mm", "i"),
        _f("down_mm", "i"),
        _f("vn_mm_s", "i"),
        _f("ve_mm_s", "i"),
        _f("vd_mm_s", "i"),
        _f("roll_cdeg", "h", -18000, 18000),
        _f("pitch_cdeg", "h", -9000, 9000),
        _f("yaw_cdeg", "h", -18000, 18000),
        _f("health", "I"),
        _f("rssi_dbm", "b"),
        _f("link_quality", "B", 0, 100, 255),
        _f("ground_age_ms", "H"),
        _f("uptime_ms", "I"),
        _f("mission_item", "B"),
        _f("mission_count", "B", 0, MISSION_MAX_ITEMS),
        _f("p_mrad_s", "h"),
        _f("q_mrad_s", "h"),
        _f("r_mrad_s", "h"),
    )
    # may be left out: no mission, not rotating
    DEFAULTS: ClassVar[dict[str, int]] = {
        "mission_item": 0, "mission_count": 0, "p_mrad_s": 0, "q_mrad_s": 0, "r_mrad_s": 0,
    }  # fmt: skip
    __slots__ = tuple(f[0] for f in FIELDS)


class Heartbeat(_StructPayload):
    """HEARTBEAT (both directions, 1 Hz): liveness, identity, how well the sender hears the
    destination, and the geodetic home the sender's NED frame starts at (``HOME_UNKNOWN``
    in all three when it has none, as the ground station)."""

    TYPE = HEARTBEAT
    FIELDS = (
        _f("mode", "B"),
        _f("fw_major", "B"),
        _f("fw_minor", "B"),
        _f("fw_patch", "B"),
        _f("health", "I"),
        _f("uptime_ms", "I"),
        _f("link_rssi_dbm", "b"),
        _f("link_quality", "B", 0, 100, 255),
        _f("home_lat_e7", "i", -900_000_000, 900_000_000, HOME_UNKNOWN),
        _f("home_lon_e7", "i", -1_800_000_000, 1_800_000_000, HOME_UNKNOWN),
        _f("home_alt_mm", "i"),
    )
    __slots__ = tuple(f[0] for f in FIELDS)


class Ack(_StructPayload):
    """ACK (drone → ground): the result of one COMMAND, named by its sequence number."""

    TYPE = ACK
    FIELDS = (
        _f("command_seq", "Q", _MIN_SEQ, _U64),
        _f("command", "B"),
        _f("result", "B"),
        _f("detail", "I"),
    )
    __slots__ = tuple(f[0] for f in FIELDS)


_TAKEOFF_ARGS: tuple[_Field, ...] = (_f("altitude_mm", "i", 1, _INT32_MAX),)
_GOTO_ARGS: tuple[_Field, ...] = (
    _f("north_mm", "i"),
    _f("east_mm", "i"),
    _f("down_mm", "i"),
    _f("yaw_cdeg", "h", -18000, 18000, YAW_KEEP),
    _f("speed_mm_s", "H"),
)
_MISSION_UPLOAD_ARGS: tuple[_Field, ...] = (
    _f("speed_mm_s", "H"),
    _f("end", "B", MISSION_END_HOLD, MISSION_END_LAND),
    _f("count", "B", 0, MISSION_MAX_ITEMS),
)
_COMMAND_ARGS: dict[int, tuple[_Field, ...]] = {
    TAKEOFF: _TAKEOFF_ARGS,
    LAND: (),
    ABORT: (),
    GOTO: _GOTO_ARGS,
    ARM: (),
    DISARM: (),
    PING: (),
    MISSION_UPLOAD: _MISSION_UPLOAD_ARGS,
    MISSION_START: (_f("first_item", "B", 0, MISSION_MAX_ITEMS - 1, MISSION_RESUME),),
}
_COMMAND_HEAD = struct.Struct("<BQ")  # command code, original_seq
_COMMAND_STRUCTS = {
    c: struct.Struct("<" + "".join(f[1] for f in spec)) for c, spec in _COMMAND_ARGS.items()
}
# MISSION_UPLOAD's arguments end in ``count`` repetitions of this group (its ``waypoints``)
_WAYPOINT_FIELDS: tuple[_Field, ...] = (_f("north_mm", "i"), _f("east_mm", "i"), _f("down_mm", "i"))
_WAYPOINT = struct.Struct("<iii")
MAX_DEFINED_ARGS = _COMMAND_STRUCTS[MISSION_UPLOAD].size + MISSION_MAX_ITEMS * _WAYPOINT.size


def _check_waypoints(value: Any) -> tuple[tuple[int, int, int], ...]:
    try:
        wps = tuple(tuple(wp) for wp in value)
    except TypeError:
        raise ValueError(
            f"waypoints: expected (north_mm, east_mm, down_mm) triples, got {value!r}"
        ) from None
    if len(wps) > MISSION_MAX_ITEMS:
        raise ValueError(f"waypoints: at most {MISSION_MAX_ITEMS}, got {len(wps)}")
    out = []
    for i, wp in enumerate(wps):
        if len(wp) != 3:
            raise ValueError(f"waypoints[{i}]: expected (north_mm, east_mm, down_mm), got {wp!r}")
        try:
            out.append(tuple(_check_int(f, v) for f, v in zip(_WAYPOINT_FIELDS, wp, strict=True)))
        except ValueError as exc:
            raise ValueError(f"waypoints[{i}].{exc}") from None
    return tuple(out)  # type: ignore[return-value]


class Command:
    """COMMAND (ground → drone): a command code and its arguments.

    Defined commands take all their arguments by name (``Command(TAKEOFF, altitude_mm=5000)``),
    or come from the constructors (``Command.takeoff(5000)``, ``Command.goto(n, e, d)`` with
    GOTO's defaults: keep the heading, the drone's own speed); a code this version does not
    define carries opaque ``args`` bytes, so a drone can decode it and answer UNSUPPORTED.

    ``original_seq``: 0 on a command's first attempt; on a retransmission (a new packet, with
    its own ``seq``) the ``seq`` of that first attempt, so the drone executes the command
    once and answers every attempt with the first answer (§4.2, §7.1). :meth:`retry_of`
    makes such a retransmission. Two commands are equal when code and arguments are: a
    retransmission equals its first attempt.
    """

    __slots__ = ("args", "command", "original_seq", "params")
    TYPE = COMMAND

    def __init__(
        self, command: int, args: bytes | None = None, *, original_seq: int = 0, **params: int
    ) -> None:
        if isinstance(command, bool) or not isinstance(command, int) or not 1 <= command <= 255:
            raise ValueError(f"command: must be 1..255, got {command!r}")
        if (
            isinstance(original_seq, bool)
            or not isinstance(original_seq, int)
            or not (original_seq == 0 or _MIN_SEQ <= original_seq <= _U64)
        ):
            raise ValueError(f"original_seq: 0 or a sequence number, got {original_seq!r}")
        self.command = command
        self.original_seq = original_seq
        spec = _COMMAND_ARGS.get(command)
        if spec is None:
            if params:
                raise ValueError(f"{sorted(params)[0]}: command {command} takes no named args")
            args = b"" if args is None else args
            if not isinstance(args, (bytes, bytearray)) or len(args) > MAX_COMMAND_ARGS:
                raise ValueError(f"args: up to {MAX_COMMAND_ARGS} bytes, got {args!r}")
            self.args = bytes(args)
            self.params: dict[str, int] = {}
            return
        if args is not None:
            raise ValueError(f"args: {COMMAND_NAMES[command]} takes named arguments, not bytes")
        names = [f[0] for f in spec]
        waypoints: tuple[tuple[int, int, int], ...] | None = None
        if command == MISSION_UPLOAD:
            # ``count`` is the length of ``waypoints``, not an argument of its own
            names.remove("count")
            names.append("waypoints")
            if "waypoints" in params:
                waypoints = _check_waypoints(params["waypoints"])
                params = {**params, "count": len(waypoints)}
                names.append("count")
        unknown = set(params) - set(names)
        if unknown:
            raise ValueError(f"{sorted(unknown)[0]}: not an argument of {COMMAND_NAMES[command]}")
        checked: dict[str, Any] = {}
        for field in spec:
            if field[0] not in params:
                missing = "waypoints" if field[0] == "count" else field[0]
                raise ValueError(f"{missing}: missing for {COMMAND_NAMES[command]}")
            checked[field[0]] = _check_int(field, params[field[0]])
        self.args = _COMMAND_STRUCTS[command].pack(*checked.values())
        if waypoints is not None:
            del checked["count"]
            checked["waypoints"] = waypoints
            self.args += b"".join(_WAYPOINT.pack(*wp) for wp in waypoints)
        self.params = checked

    # Constructors for the defined commands
    @classmethod
    def takeoff(cls, altitude_mm: int) -> Command:
        """Climb to ``altitude_mm`` above the take-off point, then hold."""
        return cls(TAKEOFF, altitude_mm=altitude_mm)

    @classmethod
    def land(cls) -> Command:
        return cls(LAND)

    @classmethod
    def abort(cls) -> Command:
        return cls(ABORT)

    @classmethod
    def goto(
        cls,
        north_mm: int,
        east_mm: int,
        down_mm: int,
        yaw_cdeg: int = YAW_KEEP,
        speed_mm_s: int = 0,
    ) -> Command:
        return cls(
            GOTO,
            north_mm=north_mm,
            east_mm=east_mm,
            down_mm=down_mm,
            yaw_cdeg=yaw_cdeg,
            speed_mm_s=speed_mm_s,
        )

    @classmethod
    def arm(cls) -> Command:
        return cls(ARM)

    @classmethod
    def disarm(cls) -> Command:
        return cls(DISARM)

    @classmethod
    def ping(cls) -> Command:
        return cls(PING)

    @classmethod
    def mission_upload(
        cls,
        waypoints: Any,
        speed_mm_s: int = 0,
        end: int = MISSION_END_HOLD,
    ) -> Command:
        """Store a mission of 0..``MISSION_MAX_ITEMS`` NED waypoints (mm, the drone's home
        frame; none clears it), flown at ``speed_mm_s`` (0: the drone's own) and ending with
        ``end`` (hold or land at the last one)."""
        return cls(MISSION_UPLOAD, speed_mm_s=speed_mm_s, end=end, waypoints=waypoints)

    @classmethod
    def mission_start(cls, first_item: int = MISSION_RESUME) -> Command:
        """Fly the stored mission from waypoint ``first_item`` (0-based), or
        ``MISSION_RESUME``: from where it stopped."""
        return cls(MISSION_START, first_item=first_item)

    def retry_of(self, original_seq: int) -> Command:
        """This command as a retransmission of the attempt sent with ``original_seq``."""
        retry = object.__new__(Command)
        retry.command, retry.args, retry.params = self.command, self.args, self.params
        if not _MIN_SEQ <= original_seq <= _U64 or isinstance(original_seq, bool):
            raise ValueError(f"original_seq: a sequence number, got {original_seq!r}")
        retry.original_seq = original_seq
        return retry

    @property
    def name(self) -> str:
        return TYPE_NAMES[COMMAND]

    @property
    def command_name(self) -> str:
        return COMMAND_NAMES.get(self.command, f"COMMAND_{self.command}")

    @property
    def defined(self) -> bool:
        """True if this protocol version defines the command code."""
        return self.command in _COMMAND_ARGS

    @property
    def fields(self) -> dict[str, Any]:
        out: dict[str, Any] = {"command": self.command}
        if self.original_seq:
            out["original_seq"] = self.original_seq
        if self.defined:
            return {**out, **self.params}
        return {**out, "args": self.args}

    def __getattr__(self, item: str) -> int:
        # Only called when normal lookup fails: expose the arguments as attributes.
        try:
            return object.__getattribute__(self, "params")[item]
        except (KeyError, AttributeError):
            raise AttributeError(item) from None

    def to_bytes(self) -> bytes:
        return _COMMAND_HEAD.pack(self.command, self.original_seq) + self.args

    @classmethod
    def from_bytes(cls, data: bytes) -> Command:
        if len(data) < _COMMAND_HEAD.size:
            raise FleetFormatError(MALFORMED, f"COMMAND payload of {len(data)} bytes")
        command, original_seq = _COMMAND_HEAD.unpack_from(data)
        args = data[_COMMAND_HEAD.size :]
        if command == 0:
            raise FleetFormatError(MALFORMED, "command code 0")
        if original_seq != 0 and original_seq < _MIN_SEQ:
            raise FleetFormatError(MALFORMED, f"original_seq {original_seq} has no epoch")
        packer = _COMMAND_STRUCTS.get(command)
        if packer is None:
            if len(args) > MAX_COMMAND_ARGS:
                raise FleetFormatError(MALFORMED, f"{len(args)} argument bytes")
            return cls(command, args, original_seq=original_seq)
        size = packer.size
        if command == MISSION_UPLOAD and len(args) >= size:
            size += args[size - 1] * _WAYPOINT.size  # count × waypoint
        if len(args) != size:
            raise FleetFormatError(
                MALFORMED,
                f"{COMMAND_NAMES[command]} takes {size} argument bytes, got {len(args)}",
            )
        names = (f[0] for f in _COMMAND_ARGS[command])
        try:
            values: dict[str, Any] = dict(zip(names, packer.unpack_from(args), strict=True))
            if command == MISSION_UPLOAD:
                count = values.pop("count")
                values["waypoints"] = [
                    _WAYPOINT.unpack_from(args, packer.size + i * _WAYPOINT.size)
                    for i in range(count)
                ]
            return cls(command, original_seq=original_seq, **values)
        except ValueError as exc:
            raise FleetFormatError(MALFORMED, str(exc)) from None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Command):
            return NotImplemented
        return self.command == other.command and self.args == other.args

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v}" for k, v in self.params.items())
        if not self.defined:
            inner = f"args={self.args.hex()}"
        if self.original_seq:
            inner += f"{', ' if inner else ''}original_seq={self.original_seq}"
        return f"Command({self.command_name}{', ' if inner else ''}{inner})"


Payload = Command | Ack | Telemetry | Heartbeat
_PAYLOAD_CLASSES: dict[int, Any] = {
    COMMAND: Command,
    ACK: Ack,
    TELEMETRY: Telemetry,
    HEARTBEAT: Heartbeat,
}
# (shortest, longest) payload of each type
PAYLOAD_LENGTHS = {
    COMMAND: (_COMMAND_HEAD.size, _COMMAND_HEAD.size + max(MAX_COMMAND_ARGS, MAX_DEFINED_ARGS)),
    ACK: (Ack._STRUCT.size,) * 2,
    TELEMETRY: (Telemetry._STRUCT.size,) * 2,
    HEARTBEAT: (Heartbeat._STRUCT.size,) * 2,
}


# -- packets -------------------------------------------------------------------------------


class FleetPacket:
    """A fleet packet: header fields and a payload object.

    ``seq`` = ``epoch << 32 | counter``; ``echo`` = the highest sequence number the sender
    had accepted from ``dst`` when it sent this (0: none, and always 0 to ``BROADCAST_ID``).
    ``raw`` holds the received bytes of a decoded packet.
    """

    __slots__ = ("dst", "echo", "fleet_id", "payload", "raw", "seq", "src")
    protocol = "fleet"

    def __init__(
        self,
        fleet_id: int,
        src: int,
        dst: int,
        seq: int,
        echo: int,
        payload: Payload,
        raw: bytes | None = None,
    ) -> None:
        self.fleet_id = fleet_id
        self.src = src
        self.dst = dst
        self.seq = seq
        self.echo = echo
        self.payload = payload
        self.raw = raw

    @property
    def type(self) -> int:
        return self.payload.TYPE

    @property
    def name(self) -> str:
        return TYPE_NAMES[self.payload.TYPE]

    @property
    def epoch(self) -> int:
        return self.seq >> 32

    @property
    def counter(self) -> int:
        return self.seq & _U32

    @property
    def fields(self) -> dict[str, Any]:
        return {
            "type": self.type,
            "fleet_id": self.fleet_id,
            "src": self.src,
            "dst": self.dst,
            "seq": self.seq,
            "echo": self.echo,
            **self.payload.fields,
        }

    def to_bytes(self, key: FleetKey) -> bytes:
        """Encode this packet with ``key`` (whose fleet id must be ``fleet_id``)."""
        if not isinstance(key, FleetKey) or key.fleet_id != self.fleet_id:
            raise ValueError(f"key: not the key of fleet 0x{self.fleet_id:08x}")
        return encode_packet(
            key, self.payload, src=self.src, dst=self.dst, seq=self.seq, echo=self.echo
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FleetPacket):
            return NotImplemented
        return (
            self.fleet_id == other.fleet_id
            and self.src == other.src
            and self.dst == other.dst
            and self.seq == other.seq
            and self.echo == other.echo
            and self.payload == other.payload
        )

    def __repr__(self) -> str:
        e, c = split_seq(self.seq)
        return (
            f"FleetPacket({self.name} {self.src}->{self.dst} seq={e}:{c} "
            f"echo={self.echo >> 32}:{self.echo & _U32} {self.payload!r})"
        )


def _check_header(src: Any, dst: Any, seq: Any, echo: Any) -> None:
    if isinstance(src, bool) or not isinstance(src, int) or not 0 <= src <= 254:
        raise ValueError(f"src: node id must be 0..254, got {src!r}")
    if isinstance(dst, bool) or not isinstance(dst, int) or not 0 <= dst <= 255:
        raise ValueError(f"dst: node id must be 0..255, got {dst!r}")
    if src == dst:
        raise ValueError(f"dst: {dst} is the source itself")
    if isinstance(seq, bool) or not isinstance(seq, int) or not _MIN_SEQ <= seq <= _U64:
        raise ValueError(f"seq: must be epoch << 32 | counter with epoch >= 1, got {seq!r}")
    if (
        isinstance(echo, bool)
        or not isinstance(echo, int)
        or not (echo == 0 or _MIN_SEQ <= echo <= _U64)
    ):
        raise ValueError(f"echo: must be 0 or a sequence number, got {echo!r}")
    if dst == BROADCAST_ID and echo:
        raise ValueError("echo: must be 0 for a broadcast (it names one destination's packet)")


def encode_packet(
    key: FleetKey, payload: Payload, *, src: int, dst: int, seq: int, echo: int = 0
) -> bytes:
    """The bytes of one fleet packet (header, payload, tag). ``ValueError`` names a bad field."""
    if not isinstance(key, FleetKey):
        raise ValueError(f"key: expected a FleetKey, got {type(key).__name__}")
    if type(payload) not in _PAYLOAD_CLASSES.values():
        raise ValueError(f"payload: expected Command/Ack/Telemetry/Heartbeat, got {payload!r}")
    _check_header(src, dst, seq, echo)
    if payload.TYPE == COMMAND and payload.original_seq:
        o = payload.original_seq
        if o >= seq or o >> 32 != seq >> 32:
            raise ValueError(f"original_seq: {o} is not an earlier seq of this epoch (seq {seq})")
    body = (
        _HEADER.pack(FLEET_MAGIC, FLEET_VERSION, payload.TYPE, key.fleet_id, src, dst, seq, echo)
        + payload.to_bytes()
    )
    return body + key.tag(body)


class Verdict:
    """What :func:`verify` decided: ``packet`` if authentic and well-formed, else ``reason``
    (from ``REJECT_REASONS``) and a human-readable ``detail``."""

    __slots__ = ("detail", "packet", "reason")

    def __init__(self, packet: FleetPacket | None, reason: str | None, detail: str = "") -> None:
        self.packet = packet
        self.reason = reason
        self.detail = detail

    @property
    def ok(self) -> bool:
        return self.reason is None

    def __bool__(self) -> bool:
        return self.reason is None

    def __repr__(self) -> str:
        if self.reason is None:
            return f"Verdict(ok, {self.packet!r})"
        return f"Verdict({self.reason}: {self.detail})"


def _parse(data: Any, key: FleetKey | None) -> FleetPacket:
    """Parse and (with a key) authenticate; raise FleetFormatError with the reason."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FleetFormatError(MALFORMED, f"not a byte string: {type(data).__name__}")
    data = bytes(data)
    n = len(data)
    if n < HEADER_LEN + TAG_LEN + 1:
        raise FleetFormatError(MALFORMED, f"{n} bytes is shorter than any packet")
    if n > MAX_PACKET_LEN:
        raise FleetFormatError(MALFORMED, f"{n} bytes exceeds {MAX_PACKET_LEN}")
    magic, version, ptype, fleet_id, src, dst, seq, echo = _HEADER.unpack_from(data)
    if magic != FLEET_MAGIC:
        raise FleetFormatError(BAD_MAGIC, f"magic {magic.hex()} is not {FLEET_MAGIC.hex()}")
    if version != FLEET_VERSION:
        raise FleetFormatError(BAD_VERSION, f"version {version}, this is {FLEET_VERSION}")
    if key is not None and fleet_id != key.fleet_id:
        raise FleetFormatError(WRONG_FLEET, f"fleet id 0x{fleet_id:08x}")
    lengths = PAYLOAD_LENGTHS.get(ptype)
    if lengths is None:
        raise FleetFormatError(MALFORMED, f"unknown type 0x{ptype:02x}")
    payload_len = n - HEADER_LEN - TAG_LEN
    if not lengths[0] <= payload_len <= lengths[1]:
        raise FleetFormatError(MALFORMED, f"{TYPE_NAMES[ptype]} payload of {payload_len} bytes")
    body = data[:-TAG_LEN]
    if key is not None and not hmac.compare_digest(key.tag(body), data[-TAG_LEN:]):
        raise FleetFormatError(BAD_TAG, "tag does not match")
    try:
        _check_header(src, dst, seq, echo)
    except ValueError as exc:
        raise FleetFormatError(MALFORMED, str(exc)) from None
    payload = _PAYLOAD_CLASSES[ptype].from_bytes(body[HEADER_LEN:])
    if ptype == COMMAND and payload.original_seq:
        o = payload.original_seq
        if o >= seq or o >> 32 != seq >> 32:
            raise FleetFormatError(
                MALFORMED, f"original_seq {o} is not an earlier seq of this epoch (seq {seq})"
            )
    return FleetPacket(fleet_id, src, dst, seq, echo, payload, raw=data)


def verify(data: bytes | bytearray | memoryview, key: FleetKey) -> Verdict:
    """Authenticate and decode one received packet. Never raises for any byte string.

    Order (cheapest first, so junk and foreign fleets cost no HMAC): length, magic
    (BAD_MAGIC), version (BAD_VERSION), fleet id (WRONG_FLEET), type and payload length
    (MALFORMED), tag (BAD_TAG), then header and payload field rules (MALFORMED). Replay,
    addressing and freshness need receiver state: see ReplayWindow, check_addressing,
    check_echo.
    """
    if not isinstance(key, FleetKey):
        raise ValueError(f"key: expected a FleetKey, got {type(key).__name__}")
    try:
        return Verdict(_parse(data, key), None)
    except FleetFormatError as exc:
        return Verdict(None, exc.reason, exc.detail)


def decode_unverified(data: bytes | bytearray | memoryview) -> FleetPacket:
    """Decode without a key (for logs and diagnostics; never act on the result).

    Raises only :class:`FleetFormatError`.
    """
    return _parse(data, None)


# -- receiver-side checks ------------------------------------------------------------------


def check_addressing(packet: FleetPacket, local_id: int) -> str | None:
    """Is ``packet`` meant for ``local_id``? Drones and the ground station talk only to each
    other: a drone takes packets from the ground station to itself or to all, the ground
    station takes packets from drones to itself. REFLECTED if the packet claims to come from
    ``local_id`` (a node's own packet played back to it), otherwise NOT_FOR_ME."""
    if packet.src == local_id:
        return REFLECTED
    if local_id == GROUND_STATION_ID:
        return None if packet.dst == GROUND_STATION_ID else NOT_FOR_ME
    if packet.src != GROUND_STATION_ID or packet.dst not in (local_id, BROADCAST_ID):
        return NOT_FOR_ME
    return None


def check_epoch(echo: int, local_last_seq: int) -> str | None:
    """Does ``echo`` name a packet we sent in our current epoch? Echo 0 (the sender has heard
    nothing from us) passes. WRONG_EPOCH: an echo from another epoch of ours (a packet made
    before our last restart); BAD_ECHO: from the future (a packet we have not sent).
    ``local_last_seq`` is the receiver's most recent sequence number
    (:attr:`SequenceCounter.last`). The ground station's check on what drones send."""
    if echo == 0:
        return None
    if echo >> 32 != local_last_seq >> 32:
        return WRONG_EPOCH
    if echo > local_last_seq:
        return BAD_ECHO
    return None


def check_echo(echo: int, local_last_seq: int, max_age: int = ECHO_MAX_AGE) -> str | None:
    """Freshness, the strict form of :func:`check_epoch`: ``echo`` must name one of our own
    last ``max_age`` packets. UNANCHORED (echo 0), WRONG_EPOCH, BAD_ECHO, or STALE (older
    than ``max_age`` of our packets). The drone's check on commands outside
    ``FRESH_ECHO_EXEMPT`` and on ground packets that prove the link alive."""
    if echo == 0:
        return UNANCHORED
    reason = check_epoch(echo, local_last_seq)
    if reason is None and local_last_seq - echo > max_age:
        reason = STALE
    return reason


class ReplayWindow:
    """Anti-replay state: per sender, the highest accepted sequence number and a bitmap of
    which of the ``size`` numbers at and below it were accepted (RFC 4303 §3.4.3 style).

    A number above the highest is accepted and slides the window; one inside the window is
    accepted once; one below it is TOO_OLD. The first number from an unknown sender is
    accepted: that is why packets carry an epoch and commands a fresh echo (doc, "Replay").
    Call :meth:`accept` only for packets that passed :func:`verify`.
    """

    __slots__ = ("_peers", "size")

    def __init__(self, size: int = 64) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= 4096:
            raise ValueError(f"size: must be 1..4096, got {size!r}")
        self.size = size
        self._peers: dict[int, list[int]] = {}  # sender -> [highest, bitmap]

    def check(self, sender: int, seq: int) -> str | None:
        """The reason ``seq`` from ``sender`` would be rejected, or ``None``; changes nothing."""
        state = self._peers.get(sender)
        if state is None or seq > state[0]:
            return None
        offset = state[0] - seq
        if offset >= self.size:
            return TOO_OLD
        if state[1] >> offset & 1:
            return REPLAYED
        return None

    def accept(self, sender: int, seq: int) -> str | None:
        """Check ``seq`` and, if acceptable, record it. Returns the rejection reason or None."""
        reason = self.check(sender, seq)
        if reason is not None:
            return reason
        state = self._peers.get(sender)
        if state is None:
            self._peers[sender] = [seq, 1]
        elif seq > state[0]:
            shift = seq - state[0]
            state[1] = (state[1] << shift | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            state[0] = seq
        else:
            state[1] |= 1 << (state[0] - seq)
        return None

    def highest(self, sender: int) -> int:
        """The highest sequence number accepted from ``sender`` (0 if none): the echo to put in
        packets to that sender."""
        state = self._peers.get(sender)
        return 0 if state is None else state[0]

    def forget(self, sender: int | None = None) -> None:
        """Drop the state of one sender (or all): only on an operator's explicit request."""
        if sender is None:
            self._peers.clear()
        else:
            self._peers.pop(sender, None)

    def senders(self) -> Iterator[int]:
        return iter(self._peers)
