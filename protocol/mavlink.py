"""MAVLink 2 helpers over pymavlink (common dialect): build, encode and parse messages.

All packing, CRC_EXTRA and payload decoding is pymavlink's
(``pymavlink.dialects.v20.common``); this module adds what a codec at this project's
boundaries needs and pymavlink does not give:

- **argument checks**: every value is checked against its field's C type before pymavlink
  sees it, so a bad value raises ``ValueError`` naming the message, the field and the value
  (pymavlink would raise a bare ``struct.error`` or, for floats, ``OverflowError``);
- **builders** for the messages the FC link, the PX4 HIL bridge and the ground-station
  gateway use, with units and sentinels spelled out (:func:`heartbeat`, :func:`hil_sensor`…);
  any other common message goes through :func:`make_message` by its spec name;
- **a stream parser** with this package's rules (``protocol.stream``): ``feed`` never raises,
  counts every dropped byte under a reason, and output does not depend on chunking;
- **per-source sequence numbers** for a gateway that speaks as several systems.

Decoded messages are pymavlink ``MAVLink_message`` objects (``msg.get_type()`` is the spec
name, ``msg.get_msgbuf()`` the raw frame, attributes are the spec's field names with the
values as transmitted); :func:`message_to_dict` gives the ``fields`` dict of
``protocol/__init__.py`` and :func:`message_header` the header. Encoding a decoded message's
fields gives the same fields back.

Why the parser does not use pymavlink's ``parse_char``/``parse_buffer`` (pymavlink 2.4.50):
without ``robust_parsing`` it raises on the first byte that is not a start marker, with it
it returns ``MAVLink_bad_data`` objects among the messages; after a bad frame it skips the
whole length the bad header claimed, so a frame cut short swallows the intact frame after
it; and it returns unknown message ids as ``MAVLink_unknown`` although their CRC cannot be
checked (CRC_EXTRA is per message), so noise starting with 0xFD eats the frames it covers.
Instead, :class:`MavlinkFramer` reads the header (start marker, length, incompat flags,
message id) to find a candidate's end and hands the complete candidate to pymavlink's
``MAVLink.decode``, which checks the CRC and unpacks the payload; ``protocol.stream`` does
the resynchronisation. Drop reasons:

==========================  ===================  =============================================
candidate                   reason (rescan)      extra counter in :class:`MavlinkParserStats`
==========================  ===================  =============================================
unknown incompat flag       ``malformed``        ``bad_incompat_flags``
message id not in common    ``malformed``        ``unknown_msgid``
CRC mismatch                ``bad_checksum``
cut off by end of stream    ``truncated``
==========================  ===================  =============================================

Every reason rescans from the byte after the candidate's start marker, so an intact frame
inside or right after a rejected one is recovered. Unknown compat flags are ignored (the
spec's rule). Payloads shorter than the message (MAVLink 2 trailing-zero truncation) are
zero-filled and longer ones (extension fields from a newer dialect) cut, both by pymavlink.
MAVLink 1 frames (0xFE) are decoded too unless ``accept_mavlink1=False``; output is
MAVLink 2 only.

Signing: this codec neither signs nor verifies (none of the links it serves needs it: the
HIL bridge and the gateway run on loopback, the FC link is a UART). A signed frame is
decoded with its signature unverified, as the spec asks of systems that do not sign, and
:func:`message_header` reports ``signed``. Should signing be needed, pymavlink's
``MAVLink.signing`` does it; mind that pymavlink records a stream's timestamp before it
checks the signature (one forged far-future frame locks the sender out).

Sequence numbers: the spec counts ``seq`` per sending component. A codec has one counter per
(system id, component id) it sends as: :meth:`MavlinkCodec.encode` uses the codec's own
identity, :meth:`MavlinkCodec.encode_as` another one (the gateway presenting each drone as
its own system), so one codec serves one link, however many systems speak through it.

(pymavlink's ``MAVLink`` constructor stores ``time.time()`` as a start time it never uses
for encoding or decoding; nothing here reads it.)
"""

from __future__ import annotations

import enum
import inspect
import math
import numbers
import operator
import re
import struct
from collections.abc import Iterable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from protocol.stream import BAD_CHECKSUM, MALFORMED, ParserStats, StreamParser

__all__ = [
    "HIL_SENSOR_GROUPS",
    "MAVLINK_VERSION",
    "PROTOCOL_MARKER_V1",
    "PROTOCOL_MARKER_V2",
    "RC_PULSE_MAX_US",
    "RC_PULSE_MIN_US",
    "UINT8_MAX",
    "UINT16_MAX",
    "MavlinkCodec",
    "MavlinkFramer",
    "MavlinkParserStats",
    "RcOverride",
    "attitude",
    "command_ack",
    "command_long",
    "field_bits",
    "global_position_int",
    "gps_raw_int",
    "heartbeat",
    "hil_actuator_controls",
    "hil_gps",
    "hil_sensor",
    "hil_state_quaternion",
    "make_message",
    "message_header",
    "message_to_dict",
    "rc_channels_override",
    "rc_override_channels",
    "scaled_imu",
    "sys_status",
]

MAVLinkMessage = mavlink2.MAVLink_message

PROTOCOL_MARKER_V1 = mavlink2.PROTOCOL_MARKER_V1  # 0xFE
PROTOCOL_MARKER_V2 = mavlink2.PROTOCOL_MARKER_V2  # 0xFD
MAVLINK_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED  # incompat_flags bit 0
HEADER_LEN_V1 = 6  # STX len seq sysid compid msgid
HEADER_LEN_V2 = 10  # STX len incompat compat seq sysid compid msgid(3)
CHECKSUM_LEN = 2
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN  # link id 1 + timestamp 6 + signature 6

# HEARTBEAT.mavlink_version is "not writable by user": the dialect's <version> (common.xml: 3).
MAVLINK_VERSION = 3
UINT8_MAX = 0xFF
UINT16_MAX = 0xFFFF

# The servo-pulse envelope: RC_CHANNELS_OVERRIDE values outside it are a caller's unit
# mistake (normalised sticks, per-mille), not a pulse any flight controller expects.
RC_PULSE_MIN_US = 500
RC_PULSE_MAX_US = 2500
RC_OVERRIDE_CHANNELS = 18

# HIL_SENSOR.fields_updated groups PX4 consumes only when all bits of a group are set
# (protocols.md §5.2, PX4 SimulatorMavlink.cpp).
HIL_SENSOR_GROUPS = {
    "accel": mavlink2.HIL_SENSOR_UPDATED_XACC
    | mavlink2.HIL_SENSOR_UPDATED_YACC
    | mavlink2.HIL_SENSOR_UPDATED_ZACC,
    "gyro": mavlink2.HIL_SENSOR_UPDATED_XGYRO
    | mavlink2.HIL_SENSOR_UPDATED_YGYRO
    | mavlink2.HIL_SENSOR_UPDATED_ZGYRO,
    "mag": mavlink2.HIL_SENSOR_UPDATED_XMAG
    | mavlink2.HIL_SENSOR_UPDATED_YMAG
    | mavlink2.HIL_SENSOR_UPDATED_ZMAG,
    "baro": mavlink2.HIL_SENSOR_UPDATED_ABS_PRESSURE
    | mavlink2.HIL_SENSOR_UPDATED_PRESSURE_ALT
    | mavlink2.HIL_SENSOR_UPDATED_TEMPERATURE,
    "diff_pressure": mavlink2.HIL_SENSOR_UPDATED_DIFF_PRESSURE,
}

_MESSAGE_CLASSES: dict[str, type[MAVLinkMessage]] = {
    cls.msgname: cls for cls in mavlink2.mavlink_map.values()
}

_INT_RANGES = {
    "uint8_t": (0, 0xFF),
    "int8_t": (-0x80, 0x7F),
    "uint16_t": (0, 0xFFFF),
    "int16_t": (-0x8000, 0x7FFF),
    "uint32_t": (0, 0xFFFF_FFFF),
    "int32_t": (-0x8000_0000, 0x7FFF_FFFF),
    "uint64_t": (0, 0xFFFF_FFFF_FFFF_FFFF),
    "int64_t": (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}
_FLOAT32 = struct.Struct("<f")


# -- field checks -----------------------------------------------------------------------


class _Field:
    """One field of a message: its C type, array length (0 = scalar) and default."""

    __slots__ = ("array", "ctype", "default", "name", "required")

    def __init__(self, name: str, ctype: str, array: int, default: Any, required: bool) -> None:
        self.name = name
        self.ctype = ctype
        self.array = array
        self.default = default
        self.required = required


_FIELDS_CACHE: dict[str, tuple[_Field, ...]] = {}


def _fields_of(cls: type[MAVLinkMessage]) -> tuple[_Field, ...]:
    fields = _FIELDS_CACHE.get(cls.msgname)
    if fields is None:
        arrays = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        params = inspect.signature(cls.__init__).parameters
        built = []
        for name, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            default = params[name].default
            required = default is inspect.Parameter.empty
            built.append(_Field(name, ctype, arrays[name], None if required else default, required))
        fields = _FIELDS_CACHE[cls.msgname] = tuple(built)
    return fields


def _bad(msgname: str, field: str, value: Any, why: str) -> ValueError:
    return ValueError(f"{msgname}.{field} = {value!r}: {why}")


def _check_scalar(msgname: str, field: str, ctype: str, value: Any) -> int | float:
    limits = _INT_RANGES.get(ctype)
    if limits is not None:
        if isinstance(value, (float, str, bytes)):
            raise _bad(msgname, field, value, f"{ctype} needs an integer")
        try:
            number = operator.index(value)
        except TypeError:
            raise _bad(msgname, field, value, f"{ctype} needs an integer") from None
        lo, hi = limits
        if not lo <= number <= hi:
            raise _bad(msgname, field, value, f"out of range for {ctype} [{lo}, {hi}]")
        return number
    # float / double: NaN and infinities are legal values (NaN often means "not set").
    if isinstance(value, (str, bytes)):
        raise _bad(msgname, field, value, f"{ctype} needs a number")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise _bad(msgname, field, value, f"{ctype} needs a number") from None
    if ctype == "float" and math.isfinite(number):
        try:
            _FLOAT32.pack(number)
        except OverflowError:
            raise _bad(msgname, field, value, "beyond the float32 range") from None
    return number


def _check_value(msgname: str, spec: _Field, value: Any) -> Any:
    if spec.ctype == "char":
        if isinstance(value, str):
            try:
                raw = value.encode("ascii")
            except UnicodeEncodeError:
                raise _bad(msgname, spec.name, value, "char[] text must be ASCII") from None
        elif isinstance(value, (bytes, bytearray)):
            raw = bytes(value)
        else:
            raise _bad(msgname, spec.name, value, "char[] needs str or bytes")
        if len(raw) > spec.array:
            raise _bad(msgname, spec.name, value, f"longer than char[{spec.array}]")
        return raw
    if spec.array:
        if isinstance(value, (str, bytes, bytearray)) or not isinstance(value, Sequence):
            try:
                value = list(value)
            except TypeError:
                raise _bad(msgname, spec.name, value, f"needs {spec.array} values") from None
        if len(value) != spec.array:
            raise _bad(msgname, spec.name, value, f"needs exactly {spec.array} values")
        return [
            _check_scalar(msgname, f"{spec.name}[{i}]", spec.ctype, item)
            for i, item in enumerate(value)
        ]
    return _check_scalar(msgname, spec.name, spec.ctype, value)


def _message_class(name: str) -> type[MAVLinkMessage]:
    cls = _MESSAGE_CLASSES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(f"unknown MAVLink message name {name!r} (common dialect, spec spelling)")
    return cls


def make_message(name: str, /, **fields: Any) -> MAVLinkMessage:
    """A checked pymavlink message of the common dialect from its spec name and fields.

    Every field without a default (the non-extension fields) must be given; extension
    fields default as in pymavlink (0). Values are as transmitted (raw integers, floats in
    the units the spec names); char[] fields take ASCII ``str`` or ``bytes``; arrays take a
    sequence of exactly the array's length. Raises ``ValueError`` naming the message, field
    and value for an unknown name, a missing or unknown field, or a value its C type cannot
    hold.
    """
    cls = _message_class(name)
    specs = _fields_of(cls)
    unknown = set(fields) - {spec.name for spec in specs}
    if unknown:
        known = ", ".join(spec.name for spec in specs)
        raise ValueError(f"{name} has no field {sorted(unknown)[0]!r} (fields: {known})")
    args = {}
    for spec in specs:
        if spec.name in fields:
            args[spec.name] = _check_value(name, spec, fields[spec.name])
        elif spec.required:
            raise ValueError(f"{name}.{spec.name} is required")
        else:
            args[spec.name] = spec.default
    try:
        return cls(**args)
    except Exception as exc:  # pymavlink's constructors do no checks; this is a safety net
        raise ValueError(f"{name}: pymavlink rejected the fields: {exc}") from exc


def message_to_dict(msg: MAVLinkMessage) -> dict[str, Any]:
    """Field names (spec order) to values as transmitted; char[] as ``str``, arrays as lists.

    JSON-ready except for NaN/infinite floats, which ``json.dumps`` writes as ``NaN``.
    """
    out: dict[str, Any] = {}
    for name in msg.get_fieldnames():
        value = getattr(msg, name)
        if isinstance(value, (bytes, bytearray)):
            value = bytes(value).split(b"\x00", 1)[0].decode("ascii", errors="replace")
        elif isinstance(value, (list, tuple)):
            value = list(value)
        out[name] = value
    return out


def message_header(msg: MAVLinkMessage) -> dict[str, Any]:
    """The header of a decoded (or encoded) message: ``version`` (1 or 2), ``msgid``,
    ``system_id``, ``component_id``, ``seq``, ``incompat_flags``, ``compat_flags``, ``signed``
    (the frame carries a signature; not verified) and ``link_id`` (from the signature block;
    ``None`` if unsigned)."""
    header = msg.get_header()
    raw = msg.get_msgbuf()
    signed = bool(header.incompat_flags & MAVLINK_IFLAG_SIGNED)
    return {
        "version": 1 if raw[:1] == bytes((PROTOCOL_MARKER_V1,)) else 2,
        "msgid": header.msgId,
        "system_id": header.srcSystem,
        "component_id": header.srcComponent,
        "seq": header.seq,
        "incompat_flags": header.incompat_flags,
        "compat_flags": header.compat_flags,
        "signed": signed,
        "link_id": raw[-SIGNATURE_LEN] if signed else None,
    }


# -- the parser ---------------------------------------------------------------------------


class MavlinkParserStats(ParserStats):
    """:class:`protocol.stream.ParserStats` plus MAVLink's own detail (see the module doc):
    ``unknown_msgid`` and ``bad_incompat_flags`` (each also counted as ``malformed``), and
    among the accepted frames ``mavlink1_frames`` and ``signed_frames`` (signature present,
    not verified)."""

    __slots__ = ("bad_incompat_flags", "mavlink1_frames", "signed_frames", "unknown_msgid")

    def __init__(self) -> None:
        super().__init__()
        self.unknown_msgid = 0
        self.bad_incompat_flags = 0
        self.mavlink1_frames = 0
        self.signed_frames = 0

    def as_dict(self) -> dict[str, Any]:
        out = super().as_dict()
        out["mavlink"] = {name: getattr(self, name) for name in self.__slots__}
        return out

    def __repr__(self) -> str:
        extra = ", ".join(f"{name}={getattr(self, name)}" for name in self.__slots__)
        return f"{super().__repr__()[:-1]}, {extra})"


class MavlinkFramer:
    """The ``protocol.stream`` framer of one MAVLink start marker (0xFD or 0xFE).

    It reads the header only to find the candidate's length and to reject what cannot be
    checked (unknown incompat flags, a message id the common dialect lacks) as soon as the
    header shows it; the complete candidate goes to pymavlink's ``MAVLink.decode``.
    """

    __slots__ = ("_mav", "_stats", "lead")

    def __init__(self, lead: int, mav: mavlink2.MAVLink, stats: MavlinkParserStats) -> None:
        if lead not in (PROTOCOL_MARKER_V1, PROTOCOL_MARKER_V2):
            raise ValueError(f"lead = 0x{lead:02X}: not a MAVLink start marker")
        self.lead = lead
        self._mav = mav
        self._stats = stats

    def parse(self, buf: bytes, pos: int) -> tuple[Any, int, str | None]:
        avail = len(buf) - pos
        stats = self._stats
        if self.lead == PROTOCOL_MARKER_V2:
            if avail < 3:
                return None, pos, None
            flags = buf[pos + 2]
            if flags & ~MAVLINK_IFLAG_SIGNED:
                stats.bad_incompat_flags += 1
                return None, pos + 3, MALFORMED
            if avail < HEADER_LEN_V2:
                return None, pos, None
            msgid = buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
            signed = bool(flags & MAVLINK_IFLAG_SIGNED)
            size = HEADER_LEN_V2 + buf[pos + 1] + CHECKSUM_LEN + (SIGNATURE_LEN if signed else 0)
            header_end = pos + HEADER_LEN_V2
        else:
            if avail < HEADER_LEN_V1:
                return None, pos, None
            msgid = buf[pos + 5]
            signed = False
            size = HEADER_LEN_V1 + buf[pos + 1] + CHECKSUM_LEN
            header_end = pos + HEADER_LEN_V1
        if msgid not in mavlink2.mavlink_map:
            stats.unknown_msgid += 1
            return None, header_end, MALFORMED
        if avail < size:
            return None, pos, None
        end = pos + size
        try:
            msg = self._mav.decode(bytearray(buf[pos:end]))
        except mavlink2.MAVError:  # the CRC (the length is right by construction)
            return None, end, BAD_CHECKSUM
        except Exception:  # pymavlink failing on sound framing: never let it escape feed()
            return None, end, MALFORMED
        if self.lead == PROTOCOL_MARKER_V1:
            stats.mavlink1_frames += 1
        if signed:
            stats.signed_frames += 1
        return msg, end, None


# -- the codec ----------------------------------------------------------------------------


def _check_id(what: str, value: Any) -> int:
    if isinstance(value, (float, str, bytes)):
        raise ValueError(f"{what} = {value!r}: needs an integer 1..255")
    try:
        number = operator.index(value)
    except TypeError:
        raise ValueError(f"{what} = {value!r}: needs an integer 1..255") from None
    if not 1 <= number <= 255:
        raise ValueError(f"{what} = {value!r}: a sender's id is 1..255 (0 is broadcast)")
    return number


class MavlinkCodec:
    """Encoder and incremental decoder of one MAVLink 2 link (no I/O, no clock).

    ``system_id``/``component_id`` (1..255) are the identity :meth:`encode` sends as.
    ``accept_mavlink1=False`` ignores 0xFE frames (counted as ``unknown_start``).
    """

    def __init__(self, system_id: int, component_id: int, *, accept_mavlink1: bool = True) -> None:
        self.system_id = _check_id("system_id", system_id)
        self.component_id = _check_id("component_id", component_id)
        self._mav = mavlink2.MAVLink(None, self.system_id, self.component_id)
        self._seq: dict[tuple[int, int], int] = {}
        self._stats = MavlinkParserStats()
        leads = (
            [PROTOCOL_MARKER_V2, PROTOCOL_MARKER_V1] if accept_mavlink1 else [PROTOCOL_MARKER_V2]
        )
        self._parser = StreamParser([MavlinkFramer(lead, self._mav, self._stats) for lead in leads])
        self._parser.stats = self._stats

    @property
    def stats(self) -> MavlinkParserStats:
        """What the parser accepted and dropped, and why (shared by ``feed``/``flush``)."""
        return self._stats

    # -- encoding

    def encode(self, message: str | MAVLinkMessage, /, **fields: Any) -> bytes:
        """One MAVLink 2 frame from the codec's own identity and sequence counter.

        ``message`` is a spec name with its ``fields`` (as :func:`make_message`) or a
        pymavlink message (from a builder, or decoded elsewhere: its fields are checked and
        re-sent under this codec's header). Raises ``ValueError`` for a bad message or value.
        """
        return self.encode_as(self.system_id, self.component_id, message, **fields)

    def encode_as(
        self, system_id: int, component_id: int, message: str | MAVLinkMessage, /, **fields: Any
    ) -> bytes:
        """As :meth:`encode`, sent as ``system_id``/``component_id`` with that source's own
        sequence counter (a gateway speaking for several systems on one link)."""
        source = (_check_id("system_id", system_id), _check_id("component_id", component_id))
        msg = self._checked(message, fields)
        mav = self._mav
        seq = self._seq.get(source, 0)
        mav.srcSystem, mav.srcComponent = source
        mav.seq = seq
        try:
            frame = msg.pack(mav)
        except (struct.error, OverflowError, TypeError) as exc:  # _checked should prevent it
            raise ValueError(f"{msg.get_type()}: pymavlink could not pack it: {exc}") from exc
        finally:
            mav.srcSystem, mav.srcComponent = self.system_id, self.component_id
        self._seq[source] = (seq + 1) & 0xFF
        return frame

    def next_seq(self, system_id: int | None = None, component_id: int | None = None) -> int:
        """The sequence number the next frame from that source (default: this codec) gets."""
        source = (
            self.system_id if system_id is None else system_id,
            self.component_id if component_id is None else component_id,
        )
        return self._seq.get(source, 0)

    @staticmethod
    def _checked(message: str | MAVLinkMessage, fields: dict[str, Any]) -> MAVLinkMessage:
        if isinstance(message, str):
            return make_message(message, **fields)
        if isinstance(message, MAVLinkMessage):
            if fields:
                raise ValueError("give fields with a message name, not with a message object")
            name = message.get_type()
            if name not in _MESSAGE_CLASSES:
                raise ValueError(f"{name} is not a message of the common dialect")
            values = {}
            for spec in _fields_of(_MESSAGE_CLASSES[name]):
                value = getattr(message, spec.name)
                if spec.ctype == "char":  # pymavlink keeps the bytes as received here
                    value = getattr(message, f"_{spec.name}_raw", value)
                values[spec.name] = value
            return make_message(name, **values)
        raise ValueError(f"message = {message!r}: needs a message name or a pymavlink message")

    # -- decoding

    def feed(self, data: bytes | bytearray | memoryview) -> list[MAVLinkMessage]:
        """Add received bytes; return the messages they completed, in order. Never raises on
        bad bytes (see the module doc for what is dropped and how it is counted)."""
        return self._parser.feed(data)

    def flush(self) -> list[MAVLinkMessage]:
        """End of stream: count what is still pending as truncated."""
        return self._parser.flush()

    def parse_all(self, data: bytes | bytearray | memoryview) -> list[MAVLinkMessage]:
        """Decode a complete capture: ``feed(data)`` then ``flush()``."""
        return self._parser.parse_all(data)

    def reset(self) -> None:
        """Forget pending bytes (a reconnected link); keep statistics and counters."""
        self._parser.reset()

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a frame not yet complete."""
        return self._parser.pending


# -- builders -----------------------------------------------------------------------------


_ENUM_CACHE: dict[str, frozenset[int]] = {}


def _check_enum(msgname: str, field: str, enum_name: str, value: Any) -> None:
    values = _ENUM_CACHE.get(enum_name)
    if values is None:
        entries = mavlink2.enums[enum_name]
        values = frozenset(k for k, e in entries.items() if not e.name.endswith("_ENUM_END"))
        _ENUM_CACHE[enum_name] = values
    try:
        known = value in values and not isinstance(value, (bool, float))
    except TypeError:
        known = False
    if not known:
        raise _bad(msgname, field, value, f"not a {enum_name} value")


def _check_range(msgname: str, field: str, value: Any, lo: float, hi: float, unit: str) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not lo <= value <= hi:
        raise _bad(msgname, field, value, f"needs {lo}..{hi} {unit}".rstrip())


def _check_lat_lon(msgname: str, lat: Any, lon: Any) -> None:
    _check_range(msgname, "lat", lat, -900_000_000, 900_000_000, "degE7")
    _check_range(msgname, "lon", lon, -1_800_000_000, 1_800_000_000, "degE7")


def _triple(msgname: str, what: str, value: Any) -> tuple[Any, Any, Any]:
    try:
        x, y, z = value
    except (TypeError, ValueError):
        raise _bad(msgname, what, value, "needs three values (x, y, z)") from None
    return x, y, z


def _or(value: Any, sentinel: int) -> Any:
    return sentinel if value is None else value


def heartbeat(
    *,
    type: int = mavlink2.MAV_TYPE_QUADROTOR,
    autopilot: int = mavlink2.MAV_AUTOPILOT_GENERIC,
    base_mode: int = 0,
    custom_mode: int = 0,
    system_status: int = mavlink2.MAV_STATE_STANDBY,
) -> MAVLinkMessage:
    """HEARTBEAT (0): ``type`` a MAV_TYPE (a companion computer talking to its FC sends
    MAV_TYPE_ONBOARD_CONTROLLER with MAV_AUTOPILOT_INVALID), ``autopilot`` a MAV_AUTOPILOT,
    ``base_mode`` MAV_MODE_FLAG bits (128 = armed), ``custom_mode`` autopilot-specific,
    ``system_status`` a MAV_STATE. ``mavlink_version`` is always 3."""
    _check_enum("HEARTBEAT", "type", "MAV_TYPE", type)
    _check_enum("HEARTBEAT", "autopilot", "MAV_AUTOPILOT", autopilot)
    _check_enum("HEARTBEAT", "system_status", "MAV_STATE", system_status)
    return make_message(
        "HEARTBEAT",
        type=type,
        autopilot=autopilot,
        base_mode=base_mode,
        custom_mode=custom_mode,
        system_status=system_status,
        mavlink_version=MAVLINK_VERSION,
    )


class RcOverride(enum.Enum):
    """The two non-pulse meanings of an RC_CHANNELS_OVERRIDE channel."""

    IGNORE = "ignore"  # leave the channel as it is (keep any earlier override)
    RELEASE = "release"  # give the channel back to the RC receiver


def rc_channels_override(
    target_system: int,
    target_component: int,
    channels: Sequence[int | RcOverride | None],
) -> MAVLinkMessage:
    """RC_CHANNELS_OVERRIDE (70): up to 18 channels, in µs (RC_PULSE_MIN_US..RC_PULSE_MAX_US;
    1000 µs = 0 %, 2000 µs = 100 %), ``None``/``RcOverride.IGNORE`` to leave a channel alone,
    ``RcOverride.RELEASE`` to hand it back to the radio; channels past the list are ignored.

    The spec's sentinels differ between the first 8 channels and the rest: chan1..8 ignore =
    UINT16_MAX, release = 0; chan9..18 ignore = 0 (or UINT16_MAX), release = UINT16_MAX-1.
    Ignored chan9..18 are sent as 0, which MAVLink 2 truncates off the wire.
    """
    if isinstance(channels, (str, bytes)) or not isinstance(channels, Sequence):
        raise _bad("RC_CHANNELS_OVERRIDE", "channels", channels, "needs a sequence")
    if len(channels) > RC_OVERRIDE_CHANNELS:
        raise _bad("RC_CHANNELS_OVERRIDE", "channels", channels, "at most 18 channels")
    fields: dict[str, int] = {}
    for index in range(RC_OVERRIDE_CHANNELS):
        value = channels[index] if index < len(channels) else None
        first_eight = index < 8
        if value is None or value is RcOverride.IGNORE:
            raw = UINT16_MAX if first_eight else 0
        elif value is RcOverride.RELEASE:
            raw = 0 if first_eight else UINT16_MAX - 1
        else:
            field = f"chan{index + 1}_raw"
            if isinstance(value, (bool, float)) or not isinstance(value, numbers.Integral):
                raise _bad("RC_CHANNELS_OVERRIDE", field, value, "needs an integer pulse in µs")
            _check_range(
                "RC_CHANNELS_OVERRIDE", field, value, RC_PULSE_MIN_US, RC_PULSE_MAX_US, "µs"
            )
            raw = int(value)
        fields[f"chan{index + 1}_raw"] = raw
    return make_message(
        "RC_CHANNELS_OVERRIDE",
        target_system=target_system,
        target_component=target_component,
        **fields,
    )


def rc_override_channels(msg: MAVLinkMessage) -> list[int | RcOverride]:
    """The 18 channels of an RC_CHANNELS_OVERRIDE as µs or :class:`RcOverride` (the inverse
    of :func:`rc_channels_override`'s sentinel rules)."""
    if msg.get_type() != "RC_CHANNELS_OVERRIDE":
        raise ValueError(f"msg = {msg.get_type()}: not an RC_CHANNELS_OVERRIDE")
    out: list[int | RcOverride] = []
    for index in range(RC_OVERRIDE_CHANNELS):
        raw = getattr(msg, f"chan{index + 1}_raw")
        if index < 8:
            meaning = {UINT16_MAX: RcOverride.IGNORE, 0: RcOverride.RELEASE}.get(raw, raw)
        else:
            meaning = {
                0: RcOverride.IGNORE,
                UINT16_MAX: RcOverride.IGNORE,
                UINT16_MAX - 1: RcOverride.RELEASE,
            }.get(raw, raw)
        out.append(meaning)
    return out


def attitude(
    time_boot_ms: int,
    roll: float,
    pitch: float,
    yaw: float,
    rollspeed: float = 0.0,
    pitchspeed: float = 0.0,
    yawspeed: float = 0.0,
) -> MAVLinkMessage:
    """ATTITUDE (30): ``time_boot_ms`` ms since boot; roll, pitch, yaw in rad (-π..π,
    aeronautical frame: right-handed, z down, x front); body rates in rad/s."""
    return make_message(
        "ATTITUDE",
        time_boot_ms=time_boot_ms,
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        rollspeed=rollspeed,
        pitchspeed=pitchspeed,
        yawspeed=yawspeed,
    )


def scaled_imu(
    time_boot_ms: int,
    *,
    xacc: int,
    yacc: int,
    zacc: int,
    xgyro: int,
    ygyro: int,
    zgyro: int,
    xmag: int = 0,
    ymag: int = 0,
    zmag: int = 0,
    temperature: int | None = None,
) -> MAVLinkMessage:
    """SCALED_IMU (26): acceleration in mG, angular rate in mrad/s, magnetic field in mgauss,
    all int16; ``temperature`` in c°C, ``None`` when the IMU has none (sent as 0; a reading
    of exactly 0 °C is sent as 1, as the spec asks)."""
    if temperature is None:
        temperature = 0
    elif temperature == 0:
        temperature = 1
    return make_message(
        "SCALED_IMU",
        time_boot_ms=time_boot_ms,
        xacc=xacc,
        yacc=yacc,
        zacc=zacc,
        xgyro=xgyro,
        ygyro=ygyro,
        zgyro=zgyro,
        xmag=xmag,
        ymag=ymag,
        zmag=zmag,
        temperature=temperature,
    )


def sys_status(
    *,
    onboard_control_sensors_present: int = 0,
    onboard_control_sensors_enabled: int = 0,
    onboard_control_sensors_health: int = 0,
    load: int = 0,
    voltage_battery: int | None = None,
    current_battery: int | None = None,
    battery_remaining: int | None = None,
    drop_rate_comm: int = 0,
    errors_comm: int = 0,
    errors_count: Sequence[int] = (0, 0, 0, 0),
) -> MAVLinkMessage:
    """SYS_STATUS (1): sensor bitmaps (MAV_SYS_STATUS_SENSOR bits), ``load`` in d% (0..1000),
    ``voltage_battery`` in mV (``None`` = UINT16_MAX, not sent), ``current_battery`` in cA
    (``None`` = -1), ``battery_remaining`` in % (0..100, ``None`` = -1), ``drop_rate_comm``
    in c% (0..10000), ``errors_comm`` and the four autopilot-specific ``errors_count``."""
    _check_range("SYS_STATUS", "load", load, 0, 1000, "d%")
    _check_range("SYS_STATUS", "drop_rate_comm", drop_rate_comm, 0, 10000, "c%")
    if battery_remaining is not None:
        _check_range("SYS_STATUS", "battery_remaining", battery_remaining, 0, 100, "%")
    if len(errors_count) != 4:
        raise _bad("SYS_STATUS", "errors_count", errors_count, "needs four values")
    return make_message(
        "SYS_STATUS",
        onboard_control_sensors_present=onboard_control_sensors_present,
        onboard_control_sensors_enabled=onboard_control_sensors_enabled,
        onboard_control_sensors_health=onboard_control_sensors_health,
        load=load,
        voltage_battery=_or(voltage_battery, UINT16_MAX),
        current_battery=_or(current_battery, -1),
        battery_remaining=_or(battery_remaining, -1),
        drop_rate_comm=drop_rate_comm,
        errors_comm=errors_comm,
        errors_count1=errors_count[0],
        errors_count2=errors_count[1],
        errors_count3=errors_count[2],
        errors_count4=errors_count[3],
    )


def global_position_int(
    time_boot_ms: int,
    *,
    lat: int,
    lon: int,
    alt: int,
    relative_alt: int,
    vx: int,
    vy: int,
    vz: int,
    hdg: int | None = None,
) -> MAVLinkMessage:
    """GLOBAL_POSITION_INT (33): the fused position estimate. ``lat``/``lon`` in degE7,
    ``alt`` in mm above MSL, ``relative_alt`` in mm above home, ``vx``/``vy``/``vz`` in cm/s
    (north, east, down), ``hdg`` heading in cdeg 0..35999 (``None`` = UINT16_MAX, unknown)."""
    _check_lat_lon("GLOBAL_POSITION_INT", lat, lon)
    if hdg is not None:
        _check_range("GLOBAL_POSITION_INT", "hdg", hdg, 0, 35999, "cdeg")
    return make_message(
        "GLOBAL_POSITION_INT",
        time_boot_ms=time_boot_ms,
        lat=lat,
        lon=lon,
        alt=alt,
        relative_alt=relative_alt,
        vx=vx,
        vy=vy,
        vz=vz,
        hdg=_or(hdg, UINT16_MAX),
    )


def _gps_fields(
    name: str,
    fix_type: Any,
    lat: Any,
    lon: Any,
    eph: Any,
    epv: Any,
    vel: Any,
    cog: Any,
    satellites_visible: Any,
    yaw: Any,
) -> dict[str, Any]:
    """The fields GPS_RAW_INT and HIL_GPS share, checked, ``None`` replaced by "unknown"."""
    _check_enum(name, "fix_type", "GPS_FIX_TYPE", fix_type)
    _check_lat_lon(name, lat, lon)
    if cog is not None:
        _check_range(name, "cog", cog, 0, 35999, "cdeg")
    _check_range(name, "yaw", yaw, 0, 36000, "cdeg (0 = unknown, 36000 = north)")
    return {
        "fix_type": fix_type,
        "lat": lat,
        "lon": lon,
        "eph": _or(eph, UINT16_MAX),
        "epv": _or(epv, UINT16_MAX),
        "vel": _or(vel, UINT16_MAX),
        "cog": _or(cog, UINT16_MAX),
        "satellites_visible": _or(satellites_visible, UINT8_MAX),
        "yaw": yaw,
    }


def gps_raw_int(
    time_usec: int,
    fix_type: int,
    lat: int,
    lon: int,
    alt: int,
    *,
    eph: int | None = None,
    epv: int | None = None,
    vel: int | None = None,
    cog: int | None = None,
    satellites_visible: int | None = None,
    alt_ellipsoid: int = 0,
    h_acc: int = 0,
    v_acc: int = 0,
    vel_acc: int = 0,
    hdg_acc: int = 0,
    yaw: int = 0,
) -> MAVLinkMessage:
    """GPS_RAW_INT (24): the receiver's raw fix. ``time_usec`` µs, ``fix_type`` a GPS_FIX_TYPE
    (3 = 3D), ``lat``/``lon`` degE7, ``alt`` mm MSL; ``eph``/``epv`` HDOP/VDOP ×100, ``vel``
    ground speed cm/s, ``cog`` course cdeg 0..35999 (each ``None`` = UINT16_MAX, unknown);
    ``satellites_visible`` (``None`` = UINT8_MAX); extensions: ``alt_ellipsoid`` mm,
    ``h_acc``/``v_acc`` mm, ``vel_acc`` mm/s, ``hdg_acc`` degE5, ``yaw`` cdeg (0 = unknown,
    36000 = north)."""
    return make_message(
        "GPS_RAW_INT",
        time_usec=time_usec,
        alt=alt,
        alt_ellipsoid=alt_ellipsoid,
        h_acc=h_acc,
        v_acc=v_acc,
        vel_acc=vel_acc,
        hdg_acc=hdg_acc,
        **_gps_fields(
            "GPS_RAW_INT", fix_type, lat, lon, eph, epv, vel, cog, satellites_visible, yaw
        ),
    )


def command_long(
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float] = (),
    confirmation: int = 0,
) -> MAVLinkMessage:
    """COMMAND_LONG (76): ``command`` a MAV_CMD id, ``params`` up to seven floats (param1..7,
    the rest sent as 0.0; units per command), ``confirmation`` 0 first, +1 per resend."""
    if isinstance(params, (str, bytes)) or not isinstance(params, Sequence) or len(params) > 7:
        raise _bad("COMMAND_LONG", "params", params, "needs at most seven numbers")
    padded = [*params, *([0.0] * (7 - len(params)))]
    return make_message(
        "COMMAND_LONG",
        target_system=target_system,
        target_component=target_component,
        command=command,
        confirmation=confirmation,
        **{f"param{i + 1}": value for i, value in enumerate(padded)},
    )


def command_ack(
    command: int,
    result: int,
    *,
    progress: int = 0,
    result_param2: int = 0,
    target_system: int = 0,
    target_component: int = 0,
) -> MAVLinkMessage:
    """COMMAND_ACK (77): ``command`` the MAV_CMD acknowledged, ``result`` a MAV_RESULT;
    ``progress`` % while MAV_RESULT_IN_PROGRESS (UINT8_MAX = unknown) or a denial reason,
    ``result_param2`` command-specific; ``target_system``/``target_component`` the sender of
    the command."""
    _check_enum("COMMAND_ACK", "result", "MAV_RESULT", result)
    return make_message(
        "COMMAND_ACK",
        command=command,
        result=result,
        progress=progress,
        result_param2=result_param2,
        target_system=target_system,
        target_component=target_component,
    )


def hil_sensor(
    time_usec: int,
    *,
    accel: Sequence[float] | None = None,
    gyro: Sequence[float] | None = None,
    mag: Sequence[float] | None = None,
    abs_pressure: float | None = None,
    pressure_alt: float | None = None,
    temperature: float | None = None,
    diff_pressure: float | None = None,
    reset: bool = False,
    sensor_id: int = 0,
) -> MAVLinkMessage:
    """HIL_SENSOR (107), simulator → PX4, body frame FRD. ``time_usec`` µs (for ``sensor_id``
    0 it drives PX4's lockstep clock); ``accel`` specific force (x, y, z) in m/s² (level and
    still: (0, 0, -9.81)); ``gyro`` rad/s; ``mag`` gauss; ``abs_pressure`` and
    ``diff_pressure`` hPa; ``pressure_alt`` m; ``temperature`` °C.

    ``fields_updated`` is set per group (:data:`HIL_SENSOR_GROUPS`) for what is given; PX4
    uses a group only when all its bits are set, so the barometer (``abs_pressure``,
    ``pressure_alt``, ``temperature``) must be given together. ``reset`` sets
    HIL_SENSOR_UPDATED_RESET. Groups not given are sent as 0.0.
    """
    name = "HIL_SENSOR"
    baro = (abs_pressure, pressure_alt, temperature)
    if any(v is None for v in baro) and any(v is not None for v in baro):
        raise _bad(
            name,
            "abs_pressure/pressure_alt/temperature",
            baro,
            "the barometer group needs all three (PX4 ignores a partial group)",
        )
    updated = 0
    fields: dict[str, Any] = {}
    groups = (("accel", "acc", accel), ("gyro", "gyro", gyro), ("mag", "mag", mag))
    for group, prefix, value in groups:
        x, y, z = (0.0, 0.0, 0.0) if value is None else _triple(name, group, value)
        fields.update({f"x{prefix}": x, f"y{prefix}": y, f"z{prefix}": z})
        if value is not None:
            updated |= HIL_SENSOR_GROUPS[group]
    if abs_pressure is not None:
        updated |= HIL_SENSOR_GROUPS["baro"]
    if diff_pressure is not None:
        updated |= HIL_SENSOR_GROUPS["diff_pressure"]
    if reset:
        updated |= mavlink2.HIL_SENSOR_UPDATED_RESET
    return make_message(
        name,
        time_usec=time_usec,
        abs_pressure=_or(abs_pressure, 0.0),
        diff_pressure=_or(diff_pressure, 0.0),
        pressure_alt=_or(pressure_alt, 0.0),
        temperature=_or(temperature, 0.0),
        fields_updated=updated,
        id=sensor_id,
        **fields,
    )


def hil_gps(
    time_usec: int,
    fix_type: int,
    lat: int,
    lon: int,
    alt: int,
    *,
    eph: int | None = None,
    epv: int | None = None,
    vel: int | None = None,
    vn: int = 0,
    ve: int = 0,
    vd: int = 0,
    cog: int | None = None,
    satellites_visible: int | None = None,
    sensor_id: int = 0,
    yaw: int = 0,
) -> MAVLinkMessage:
    """HIL_GPS (113), simulator → PX4. ``time_usec`` µs, ``fix_type`` (≥ 3 for a 3D fix),
    ``lat``/``lon`` degE7, ``alt`` mm MSL; ``eph``/``epv`` HDOP/VDOP ×100 by the spec (PX4
    reads them as accuracy in cm), ``vel`` ground speed cm/s, ``cog`` course cdeg 0..35999,
    each ``None`` = 65535 (unknown); ``vn``/``ve``/``vd`` NED velocity cm/s;
    ``satellites_visible`` (``None`` = UINT8_MAX); ``sensor_id`` (wire field ``id``);
    ``yaw`` cdeg (0 = not available, 36000 = north)."""
    return make_message(
        "HIL_GPS",
        time_usec=time_usec,
        alt=alt,
        vn=vn,
        ve=ve,
        vd=vd,
        id=sensor_id,
        **_gps_fields("HIL_GPS", fix_type, lat, lon, eph, epv, vel, cog, satellites_visible, yaw),
    )


def hil_state_quaternion(
    time_usec: int,
    *,
    attitude_quaternion: Sequence[float],
    rollspeed: float,
    pitchspeed: float,
    yawspeed: float,
    lat: int,
    lon: int,
    alt: int,
    vx: int,
    vy: int,
    vz: int,
    xacc: int,
    yacc: int,
    zacc: int,
    ind_airspeed: int = 0,
    true_airspeed: int = 0,
) -> MAVLinkMessage:
    """HIL_STATE_QUATERNION (115), simulator → PX4 ground truth. ``attitude_quaternion``
    (w, x, y, z), unit norm (null rotation = (1, 0, 0, 0)); body rates rad/s; ``lat``/``lon``
    degE7, ``alt`` mm; ``vx``/``vy``/``vz`` cm/s (NED); ``ind_airspeed``/``true_airspeed``
    cm/s; ``xacc``/``yacc``/``zacc`` mG."""
    name = "HIL_STATE_QUATERNION"
    try:
        norm = math.sqrt(sum(float(q) * float(q) for q in attitude_quaternion))
    except (TypeError, ValueError):
        raise _bad(name, "attitude_quaternion", attitude_quaternion, "needs four numbers") from None
    if not abs(norm - 1.0) <= 1e-3:
        raise _bad(name, "attitude_quaternion", attitude_quaternion, "needs unit norm (w, x, y, z)")
    _check_lat_lon(name, lat, lon)
    return make_message(
        name,
        time_usec=time_usec,
        attitude_quaternion=attitude_quaternion,
        rollspeed=rollspeed,
        pitchspeed=pitchspeed,
        yawspeed=yawspeed,
        lat=lat,
        lon=lon,
        alt=alt,
        vx=vx,
        vy=vy,
        vz=vz,
        ind_airspeed=ind_airspeed,
        true_airspeed=true_airspeed,
        xacc=xacc,
        yacc=yacc,
        zacc=zacc,
    )


def hil_actuator_controls(
    time_usec: int, controls: Iterable[float], *, mode: int, flags: int = 0
) -> MAVLinkMessage:
    """HIL_ACTUATOR_CONTROLS (93), PX4 → simulator. ``controls`` up to 16 normalised outputs
    (motors 0..1, servos -1..1; the rest sent as 0.0); ``mode`` MAV_MODE_FLAG bits (PX4:
    1 | 128 when armed); ``flags`` HIL_ACTUATOR_CONTROLS_FLAGS (bit 0 = lockstep)."""
    values = list(controls)
    if len(values) > 16:
        raise _bad("HIL_ACTUATOR_CONTROLS", "controls", values, "at most 16 values")
    return make_message(
        "HIL_ACTUATOR_CONTROLS",
        time_usec=time_usec,
        controls=values + [0.0] * (16 - len(values)),
        mode=mode,
        flags=flags,
    )


# -- raw field bits (a reader with no floats) -----------------------------------------------

_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z?])")
_OFFSETS: dict[type, dict[str, int]] = {}


def _offsets(cls: type) -> dict[str, int]:
    """Byte offset of each field of a message class in its (wire-ordered) payload."""
    offsets = _OFFSETS.get(cls)
    if offsets is None:
        items = _FORMAT_ITEM.findall(cls.unpacker.format.lstrip("<"))
        offsets, at = {}, 0
        for name, (count, code) in zip(cls.ordered_fieldnames, items, strict=True):
            offsets[name] = at
            at += struct.calcsize("<" + count + code)
        _OFFSETS[cls] = offsets
    return offsets


def field_bits(msg: Any, name: str) -> int:
    """The 32 bits of a received message's 4-byte field as they came on the wire (little
    endian; a float field's IEEE 754 bits), read from the frame, not from the decoded
    value: a reader that must not touch a float (the firmware's tick) converts them itself
    (``firmware_ref.units.float32_bits_to_q16``). A MAVLink 2 payload whose trailing zeros
    were truncated is read as zero-extended."""
    frame = msg.get_msgbuf()
    header = 10 if frame[0] == PROTOCOL_MARKER_V2 else 6
    start = header + _offsets(type(msg))[name]
    end = header + frame[1]
    raw = bytes(frame[start : min(start + 4, end)]) if start < end else b""
    return int.from_bytes(raw.ljust(4, b"\0"), "little")
