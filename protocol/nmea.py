"""NMEA 0183 sentences as u-blox receivers emit them: framing, decoding, building.

Frame (reference: ``/work/shared/reference/sensors.md`` §4)::

    $ <address> [,<field>]* * <h><h> CR LF

The address is a talker (two letters: ``GP`` ``GL`` ``GA`` ``GB`` ``BD`` ``GQ`` ``GN`` …)
and a three-character sentence type (``GGA``), or ``P`` and a manufacturer's code for a
proprietary sentence (``PUBX``; talker ``"P"``, name ``"UBX"``, as pynmeagps splits it). The
checksum is the XOR of every character between ``$`` and ``*``, two hex digits (either case
accepted, uppercase emitted).

Framing rules of :class:`NmeaFramer` (the byte-level decisions; each is made from the bytes
alone, so output does not depend on how the stream is chunked):

- ``$`` not followed by an uppercase letter begins no sentence: it is dropped as
  ``unknown_start`` (one byte), which rejects the ``$`` bytes inside binary UBX data at once.
- The sentence ends at the first LF. **A bare LF (no CR) is accepted**: the checksum covers
  the content, and many logs lose the CR. A CR not followed by LF is not a terminator: it
  makes the sentence ``malformed``.
- At most ``max_length`` bytes as received, ``$`` and terminator included: 82 by NMEA 0183.
  No LF within that many bytes is ``oversized``. Some receivers emit longer sentences (gpsd
  tolerates them, sensors.md §4.1); raise ``max_length`` for those.
- A new ``$`` before the terminator truncates the earlier sentence (``truncated``, rescan).
- Any other byte that is not printable ASCII, a missing ``*hh``, a bad hex digit, a ``*``
  inside the content or an address that is neither ``[A-Z]{2}[A-Z0-9]{3}`` nor
  ``P[A-Z0-9]{3,}`` is ``malformed``. A wrong checksum is ``bad_checksum``.
- A sound sentence of a decoded type with a field count none of its versions has, is
  ``bad_length`` (no rescan); one whose numeric field does not parse is ``malformed``.

Decoded types and their fields (names as pynmeagps names them): GGA, GLL, GNS, GSA, GSV,
RMC, TXT, VTG, ZDA; see ``SENTENCE_FIELDS``. Every type accepts each NMEA version's field
count (e.g. RMC 11 fields for NMEA 2.2, 12 for 2.3–4.0 as the M8 sends it, 13 with the
4.10 ``navStatus``); fields a version does not transmit are absent from ``fields``, so a
sentence re-encodes in the form it came in. GSV's satellite groups are flattened the
pynmeagps way: ``svid_01, elv_01, az_01, cno_01, svid_02, …``. Any other sentence (other
types, proprietary ones) is returned with its fields as ``field_01, field_02, …`` text.

Values are as transmitted: an empty field is ``None``; integer fields are ``int``, decimal
fields ``float`` (converted by ``int()``/``float()``; one they refuse makes the sentence
malformed); characters, codes (``systemId``, ``signalID``, ``ltzh``) and the composite
fields (time ``hhmmss.ss``, date ``ddmmyy``, lat ``ddmm.mmmmm``, lon ``dddmm.mmmmm``) keep
their text. :func:`degrees`, :func:`parse_time`, :func:`time_of_day_us`, :func:`parse_date`
and :func:`knots_to_mps` derive what a driver needs; :func:`format_lat`, :func:`format_lon`,
:func:`format_time` and :func:`format_date` produce the text for :func:`build`.

A parser with no floats (the firmware's: its tick is integer arithmetic) frames with
``NmeaFramer(numbers=False)``: every field keeps its text, and :func:`scaled` and
:func:`angle_e7` read decimals and angles as integers (NMEA 0183's number: an optional sign,
digits with at most one decimal point).
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from collections.abc import Callable
from keyword import iskeyword
from typing import Any

from protocol.crc import xor8
from protocol.stream import (
    BAD_CHECKSUM,
    BAD_LENGTH,
    MALFORMED,
    OVERSIZED,
    TRUNCATED,
    UNKNOWN_START,
    StreamParser,
)

__all__ = [
    "KNOT",
    "LAYOUTS",
    "MAX_LENGTH",
    "SENTENCE_FIELDS",
    "NmeaFramer",
    "NmeaParser",
    "NmeaSentence",
    "angle_e7",
    "build",
    "decode",
    "degrees",
    "format_date",
    "format_lat",
    "format_lon",
    "format_time",
    "kmh_to_mps",
    "knots_to_mps",
    "parse_date",
    "parse_time",
    "scaled",
    "time_of_day_us",
]

MAX_LENGTH = 82  # characters including "$" and CR LF (NMEA 0183)
KNOT = 1852.0 / 3600.0  # m/s per knot (1 international nautical mile = 1852 m)

_DOLLAR, _CR = 0x24, 0x0D

# -- sentence layouts ---------------------------------------------------------------------
# A field is (name, kind, digits): kind "s" text, "i" integer printed with at least
# `digits` digits (zero padded), "f" decimal printed with `digits` decimals, the way the
# u-blox M8 prints it.
_TEXT, _INT, _FLOAT = "s", "i", "f"

Field = tuple[str, str, int]


def _t(name: str) -> Field:
    return (name, _TEXT, 0)


def _i(name: str, width: int) -> Field:
    return (name, _INT, width)


def _f(name: str, decimals: int) -> Field:
    return (name, _FLOAT, decimals)


_POSITION = (_t("lat"), _t("NS"), _t("lon"), _t("EW"))

# Full (newest) layout of each type, and the field counts its versions transmit.
_FULL: dict[str, tuple[tuple[Field, ...], tuple[int, ...]]] = {
    "GGA": (
        (
            _t("time"),
            *_POSITION,
            _i("quality", 1),
            _i("numSV", 2),
            _f("HDOP", 2),
            _f("alt", 1),
            _t("altUnit"),
            _f("sep", 1),
            _t("sepUnit"),
            _f("diffAge", 1),
            _i("diffStation", 4),
        ),
        (14,),
    ),
    "GLL": ((*_POSITION, _t("time"), _t("status"), _t("posMode")), (6, 7)),
    "GNS": (
        (
            _t("time"),
            *_POSITION,
            _t("posMode"),
            _i("numSV", 2),
            _f("HDOP", 2),
            _f("alt", 1),
            _f("sep", 1),
            _f("diffAge", 1),
            _i("diffStation", 4),
            _t("navStatus"),  # NMEA >= 4.10
        ),
        (12, 13),
    ),
    "GSA": (
        (
            _t("opMode"),
            _i("navMode", 1),
            *(_i(f"svid_{n:02d}", 2) for n in range(1, 13)),
            _f("PDOP", 2),
            _f("HDOP", 2),
            _f("VDOP", 2),
            _t("systemId"),  # NMEA >= 4.10
        ),
        (17, 18),
    ),
    "RMC": (
        (
            _t("time"),
            _t("status"),
            *_POSITION,
            _f("spd", 3),
            _f("cog", 2),
            _t("date"),
            _f("mv", 1),
            _t("mvEW"),
            _t("posMode"),  # NMEA >= 2.3
            _t("navStatus"),  # NMEA >= 4.10
        ),
        (11, 12, 13),
    ),
    "TXT": ((_i("numMsg", 2), _i("msgNum", 2), _i("msgType", 2), _t("text")), (4,)),
    "VTG": (
        (
            _f("cogt", 2),
            _t("cogtUnit"),
            _f("cogm", 2),
            _t("cogmUnit"),
            _f("sogn", 3),
            _t("sognUnit"),
            _f("sogk", 3),
            _t("sogkUnit"),
            _t("posMode"),  # NMEA >= 2.3
        ),
        (8, 9),
    ),
    "ZDA": (
        (_t("time"), _i("day", 2), _i("month", 2), _i("year", 4), _t("ltzh"), _t("ltzn")),
        (6,),
    ),
}

GSV_MAX_GROUPS = 4  # satellites per GSV sentence
_GSV_HEADER = (_i("numMsg", 1), _i("msgNum", 1), _i("numSV", 2))


def _gsv_group(n: int) -> tuple[Field, ...]:
    return (
        _i(f"svid_{n:02d}", 2),
        _i(f"elv_{n:02d}", 2),
        _i(f"az_{n:02d}", 3),
        _i(f"cno_{n:02d}", 2),
    )


def _layouts() -> dict[str, dict[int, tuple[Field, ...]]]:
    """Every accepted layout, by type and number of data fields."""
    table: dict[str, dict[int, tuple[Field, ...]]] = {}
    for name, (full, counts) in _FULL.items():
        table[name] = {count: full[:count] for count in counts}
    gsv: dict[int, tuple[Field, ...]] = {}
    for groups in range(GSV_MAX_GROUPS + 1):
        fields = _GSV_HEADER + tuple(f for n in range(1, groups + 1) for f in _gsv_group(n))
        gsv[len(fields)] = fields
        gsv[len(fields) + 1] = (*fields, _t("signalID"))  # NMEA >= 4.10
    table["GSV"] = gsv
    return table


LAYOUTS = _layouts()
"""Every accepted layout: ``LAYOUTS[type][number of data fields]`` is a tuple of
``(field name, kind, digits)``, kind ``"s"`` text, ``"i"`` integer (printed with at least
``digits`` digits) or ``"f"`` decimal (printed with ``digits`` decimals)."""

SENTENCE_FIELDS: dict[str, tuple[str, ...]] = {
    name: tuple(f[0] for f in max(layouts.values(), key=len)) for name, layouts in LAYOUTS.items()
}
"""Field names of each decoded sentence type, longest form (GSV: four satellite groups)."""


class _Ints(dict):
    """``int()`` of a field's text, looked up for the short digit strings fields mostly hold.

    A hit costs a third of ``int(text) if text else None``; ``""`` maps to None and a miss
    falls back to ``int()`` (which raises ValueError for text that is not an integer).
    """

    __slots__ = ()

    def __missing__(self, text: str) -> int:
        return int(text)


_INTS = _Ints({"": None})
_INTS.update((f"{i:0{width}d}", i) for width in (1, 2, 3) for i in range(10**width))


# The per-layout decoders are generated source, compiled once at import. Each one unpacks
# the split sentence into one local per field and returns one dict display, e.g.
#
#     def decode_GLL_7(parts):
#         _, lat, NS, lon, EW, time, status, posMode = parts
#         return {
#             "lat": lat or None,
#             ...
#         }
#
# with ``ints[x]`` for integer fields and ``float(x) if x else None`` for decimals. Why not
# plain code: a dict display with constant keys and inline conversions is the fastest way
# CPython builds a dict, 0.9 µs for an average M8 sentence; the best plain-code decoders
# measured (one loop over (name, kind) pairs with inline conversions, map() over per-field
# converters, grouped itemgetter passes) take 1.75-2.8 µs, which brings the NMEA stream
# under the 10x-pynmeagps target of bench/parsers.py (about 11.5x with these decoders).
# The code sees no builtins but ``float`` and the ``ints`` table; int() and float() raise
# ValueError on a bad number, which the framer turns into ``malformed``. To read the code
# of a layout: ``print(_decoder_source("GGA", 14, LAYOUTS["GGA"][14]))``.


def _decoder_source(name: str, count: int, layout: tuple[Field, ...], numbers: bool = True) -> str:
    """The source of the decoder of ``layout`` (sentence type ``name``, ``count`` fields);
    with ``numbers`` False every field stays text."""
    lines = [
        f"def decode_{name}_{count}(parts):",
        f"    _, {', '.join(f[0] for f in layout)} = parts",
        "    return {",
    ]
    for field, kind, _ in layout:
        if not field.isidentifier() or iskeyword(field) or field in ("_", "parts", "ints", "float"):
            raise AssertionError(f"NMEA field name {field!r} cannot be a local variable")
        if kind == _TEXT or not numbers:
            expr = f"{field} or None"
        elif kind == _INT:
            expr = f"ints[{field}]"
        else:
            expr = f"float({field}) if {field} else None"
        lines.append(f'        "{field}": {expr},')
    lines.append("    }")
    return "\n".join(lines) + "\n"


def _make_decoder(
    name: str, count: int, layout: tuple[Field, ...], numbers: bool = True
) -> Callable[[list[str]], dict[str, Any]]:
    """Compile the decoder of one layout: ``parts`` (address first) -> fields dict."""
    source = _decoder_source(name, count, layout, numbers)
    code = compile(source, f"<protocol.nmea decoder {name} {count}>", "exec")
    namespace: dict[str, Any] = {}
    exec(code, {"__builtins__": {}, "float": float, "ints": _INTS}, namespace)
    return namespace[f"decode_{name}_{count}"]


# decoders by type, keyed by len(parts) = data fields + 1 (the address)
_DECODERS: dict[str, dict[int, Callable[[list[str]], dict[str, Any]]]] = {
    name: {count + 1: _make_decoder(name, count, layout) for count, layout in layouts.items()}
    for name, layouts in LAYOUTS.items()
}
# the same with every field as text (NmeaFramer(numbers=False))
_TEXT_DECODERS: dict[str, dict[int, Callable[[list[str]], dict[str, Any]]]] = {
    name: {
        count + 1: _make_decoder(name, count, layout, numbers=False)
        for count, layout in layouts.items()
    }
    for name, layouts in LAYOUTS.items()
}

_GENERIC_NAMES = tuple(f"field_{i:02d}" for i in range(1, 100))


def _generic_fields(values: list[str]) -> dict[str, Any]:
    if len(values) > len(_GENERIC_NAMES):
        return {f"field_{i:02d}": v or None for i, v in enumerate(values, 1)}
    return {name: v or None for name, v in zip(_GENERIC_NAMES, values, strict=False)}


_STANDARD_ADDRESS = re.compile(r"[A-Z]{2}[A-Z0-9]{3}")
_PROPRIETARY_ADDRESS = re.compile(r"P[A-Z0-9]{3,}")
_ADDRESS_CACHE_SIZE = 4096
_ADDRESSES: dict[str, tuple[str, str, dict | None]] = {}


def _address(address: str) -> tuple[str, str, dict | None] | None:
    """(talker, name, decoders or None) of an address, or None if it is not one."""
    if address[:1] == "P":
        if not _PROPRIETARY_ADDRESS.fullmatch(address):
            return None
        entry = ("P", address[1:], None)
    elif _STANDARD_ADDRESS.fullmatch(address):
        entry = (address[:2], address[2:], _DECODERS.get(address[2:]))
    else:
        return None
    if len(_ADDRESSES) < _ADDRESS_CACHE_SIZE:
        _ADDRESSES[address] = entry
    return entry


# -- messages -----------------------------------------------------------------------------


class NmeaSentence:
    """One NMEA sentence: ``talker`` ("GN", "P"), ``name`` ("GGA", "UBX"), ``fields``, ``raw``."""

    __slots__ = ("fields", "name", "raw", "talker")
    protocol = "nmea"

    def __init__(self, talker: str, name: str, fields: dict[str, Any], raw: bytes = b"") -> None:
        self.talker = talker
        self.name = name
        self.fields = fields
        self.raw = raw

    @property
    def identity(self) -> str:
        """The address: talker and name, e.g. ``"GNGGA"`` or ``"PUBX"``."""
        return self.talker + self.name

    @property
    def latitude(self) -> float | None:
        """Signed decimal degrees from ``lat``/``NS`` (None if absent or empty)."""
        fields = self.fields
        return degrees(fields.get("lat"), fields.get("NS"))

    @property
    def longitude(self) -> float | None:
        """Signed decimal degrees from ``lon``/``EW`` (None if absent or empty)."""
        fields = self.fields
        return degrees(fields.get("lon"), fields.get("EW"))

    def to_bytes(self, max_length: int = MAX_LENGTH) -> bytes:
        """Encode the sentence from its fields (see :func:`build`)."""
        return build(self.talker, self.name, max_length=max_length, **self.fields)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NmeaSentence):
            return NotImplemented
        return (self.talker, self.name, self.fields, self.raw) == (
            other.talker,
            other.name,
            other.fields,
            other.raw,
        )

    __hash__ = None  # type: ignore[assignment]  # mutable

    def __repr__(self) -> str:
        return f"NmeaSentence({self.talker!r}, {self.name!r}, {self.fields!r})"


# -- framing ------------------------------------------------------------------------------

# The first byte that is not printable ASCII, or is "$": where a candidate's fate is decided
# when its content is not clean.
_SPECIAL = re.compile(rb"[^\x20-\x23\x25-\x7e]")
_HEX = {
    f"{hi}{lo}".encode(): int(hi + lo, 16)
    for hi in "0123456789ABCDEFabcdef"
    for lo in "0123456789ABCDEFabcdef"
}


class NmeaFramer:
    """Framer for :class:`protocol.stream.StreamParser`: NMEA sentences, lead ``$``.

    Frames are :class:`NmeaSentence`; the rules are in the module docstring.
    """

    lead = _DOLLAR

    def __init__(self, max_length: int = MAX_LENGTH, numbers: bool = True) -> None:
        """``numbers`` False: integer and decimal fields keep their text (no float made;
        :func:`scaled` reads them)."""
        if not isinstance(max_length, int) or max_length < 11:
            raise ValueError(f"max_length must be an int >= 11, got {max_length!r}")
        self.max_length = max_length
        self.numbers = numbers
        self._decoders = _DECODERS if numbers else _TEXT_DECODERS

    def parse(self, buf: bytes, pos: int) -> tuple[NmeaSentence | None, int, str | None]:
        """Decide the candidate at ``buf[pos]`` (the stream contract of protocol.stream)."""
        try:
            first = buf[pos + 1]
        except IndexError:
            return None, pos, None
        if not 0x41 <= first <= 0x5A:  # not a talker letter: binary data, noise
            return None, pos + 1, UNKNOWN_START
        limit = pos + self.max_length
        lf = buf.find(b"\n", pos + 2, limit)
        if lf < 0:
            return self._undecided(buf, pos, limit)
        end = lf + 1
        stop = lf - 1 if buf[lf - 1] == _CR else lf
        body = buf[pos + 1 : stop]
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError:
            return self._special(buf, pos)
        if not text.isprintable() or "$" in text:
            return self._special(buf, pos)
        star = len(text) - 3
        if star < 1 or text.find("*") != star:  # the one "*", followed by two characters
            return None, end, MALFORMED
        check = _HEX.get(body[star + 1 :])
        if check is None:
            return None, end, MALFORMED
        if xor8(body[:star]) != check:
            return None, end, BAD_CHECKSUM
        parts = text[:star].split(",")
        entry = _ADDRESSES.get(parts[0]) or _address(parts[0])
        if entry is None:
            return None, end, MALFORMED
        talker, name, decoders = entry
        if decoders is not None and not self.numbers:
            decoders = self._decoders.get(name)
        if decoders is None:
            fields = _generic_fields(parts[1:])
        else:
            decoder = decoders.get(len(parts))
            if decoder is None:
                return None, end, BAD_LENGTH
            try:
                fields = decoder(parts)
            except ValueError:
                return None, end, MALFORMED
        return NmeaSentence(talker, name, fields, buf[pos:end]), end, None

    @staticmethod
    def _special(buf: bytes, pos: int) -> tuple[None, int, str]:
        """A complete line holding a byte it may not: decide by the first such byte."""
        k = _SPECIAL.search(buf, pos + 1).start()  # type: ignore[union-attr]
        if buf[k] == _DOLLAR:
            return None, k, TRUNCATED
        return None, k + 1, MALFORMED

    @staticmethod
    def _undecided(buf: bytes, pos: int, limit: int) -> tuple[None, int, str | None]:
        """No LF within reach yet: decide from the bytes there are, else wait."""
        n = len(buf)
        match = _SPECIAL.search(buf, pos + 1, limit)
        if match is not None:
            k = match.start()
            c = buf[k]
            if c == _DOLLAR:
                return None, k, TRUNCATED
            if c != _CR:
                return None, k + 1, MALFORMED
            if k + 1 >= limit:  # a CR in the last allowed byte: no room for the LF
                return None, limit, OVERSIZED
            if k + 1 < n:  # CR followed by something other than LF
                return None, k + 1, MALFORMED
            return None, pos, None
        if n >= limit:
            return None, limit, OVERSIZED
        return None, pos, None


class NmeaParser(StreamParser):
    """Stream parser for a byte stream of NMEA sentences (frames are :class:`NmeaSentence`)."""

    def __init__(self, max_length: int = MAX_LENGTH, numbers: bool = True) -> None:
        super().__init__([NmeaFramer(max_length, numbers)])


def decode(
    data: bytes | bytearray | memoryview, max_length: int = MAX_LENGTH, numbers: bool = True
) -> NmeaSentence:
    """Decode exactly one complete sentence; raise ValueError saying why it is not one.
    ``numbers`` False keeps every field's text (see :class:`NmeaFramer`)."""
    data = bytes(data)
    if data[:1] != b"$":
        raise ValueError(f"not an NMEA sentence (no leading '$'): {data[:20]!r}")
    frame, end, reason = NmeaFramer(max_length, numbers).parse(data, 0)
    if frame is None:
        raise ValueError(f"invalid NMEA sentence ({reason or TRUNCATED}): {data!r}")
    if end != len(data):
        raise ValueError(f"bytes after the NMEA sentence: {data[end:]!r}")
    return frame


# -- building -----------------------------------------------------------------------------

_FORBIDDEN = frozenset(",*$")
_TALKER = re.compile(r"[A-Z]{2}")
_STANDARD_NAME = re.compile(r"[A-Z0-9]{3}")
_PROPRIETARY_NAME = re.compile(r"[A-Z0-9]{3,}")


def _text(name: str, field: str, value: str) -> str:
    if not (value.isascii() and value.isprintable()) or not _FORBIDDEN.isdisjoint(value):
        raise ValueError(
            f"NMEA {name} field {field!r}: {value!r} holds a character a field cannot carry "
            "(',', '*', '$', non-printable or non-ASCII)"
        )
    return value


def _encode(name: str, field: str, kind: str, digits: int, value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        if kind != _TEXT and value:
            try:  # verbatim, but it must read back as the field's number
                int(value) if kind == _INT else float(value)
            except ValueError:
                raise ValueError(
                    f"NMEA {name} field {field!r}: {value!r} is not "
                    + ("an integer" if kind == _INT else "a decimal number")
                ) from None
        return _text(name, field, value)
    if kind == _TEXT:
        raise ValueError(f"NMEA {name} field {field!r} is text: expected str, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"NMEA {name} field {field!r}: expected a number, got {value!r}")
    if kind == _INT:
        if not isinstance(value, int):
            raise ValueError(f"NMEA {name} field {field!r} is an integer, got {value!r}")
        return f"{value:0{digits}d}"
    if not math.isfinite(value):
        raise ValueError(f"NMEA {name} field {field!r}: {value!r} is not finite")
    return f"{value:.{digits}f}"


def _encode_generic(name: str, field: str, value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return _text(name, field, value)
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if isinstance(value, float) and math.isfinite(value):
        text = repr(value)
        if "e" not in text:
            return text
    raise ValueError(f"NMEA {name} field {field!r}: cannot encode {value!r} (str, int or float)")


def _generic_texts(name: str, values: tuple[Any, ...], fields: dict[str, Any]) -> list[str]:
    """Field texts of a sentence without a layout, from ``values`` or ``field_NN`` names."""
    if fields:
        by_number = {}
        for key, value in fields.items():
            number = key[6:] if key.startswith("field_") else ""
            if not (number.isdigit() and int(number) > 0):
                raise ValueError(f"NMEA {name} fields are field_01, field_02, …: {key!r}")
            by_number[int(number)] = value
        values = tuple(by_number.get(i) for i in range(1, max(by_number) + 1))
    return [_encode_generic(name, f"field_{i:02d}", v) for i, v in enumerate(values, 1)]


def _layout_texts(
    name: str,
    layouts: dict[int, tuple[Field, ...]],
    values: tuple[Any, ...],
    fields: dict[str, Any],
) -> list[str]:
    """Field texts of a decoded type: the layout with as many fields as ``values``, or the
    shortest one holding every named field."""
    if values:
        layout = layouts.get(len(values))
        if layout is None:
            raise ValueError(f"NMEA {name} has {sorted(layouts)} fields, got {len(values)} values")
        fields = dict(zip((f[0] for f in layout), values, strict=True))
    else:
        given = set(fields)
        fitting = (lay for _, lay in sorted(layouts.items()) if given <= {f[0] for f in lay})
        layout = next(fitting, None)
        if layout is None:  # the longest layout has every field name: one given is unknown
            unknown = sorted(given - set(SENTENCE_FIELDS[name]))
            raise ValueError(f"NMEA {name} has no field {unknown[0]!r}")
    return [_encode(name, f, kind, digits, fields.get(f)) for f, kind, digits in layout]


def build(
    talker: str, name: str, *values: Any, max_length: int = MAX_LENGTH, **fields: Any
) -> bytes:
    """Encode one sentence ``$<talker><name>,…*hh\\r\\n``.

    Give the fields by name (``build("GN", "GGA", time="092725.00", quality=1, …)``) or as
    positional values in transmission order (``build("P", "UBX", "41", "1", "0023", …)``).
    A missing named field is sent empty; a decoded type is sent in the shortest version
    that has every named field (so ``build(**decoded.fields)`` keeps the version). Integers
    are zero-padded and decimals rounded to the digits the M8 prints (HDOP 2 decimals, alt
    1, speed 3 …); a ``str`` value is sent verbatim (in a numeric field it must parse as
    that number); ``None`` is an empty field. Fields of other sentence types are
    ``field_01, field_02, …`` (str, int or float).

    Raises ValueError naming the field for a value that cannot be encoded (a ``,`` ``*``
    ``$`` or non-printable character, a wrong type, a non-finite number), for an unknown
    field, and for a sentence longer than ``max_length``.
    """
    if talker == "P":
        if not (isinstance(name, str) and _PROPRIETARY_NAME.fullmatch(name)):
            raise ValueError(f"NMEA proprietary name must be [A-Z0-9]{{3,}}, got {name!r}")
        layouts = None
    else:
        if not (isinstance(talker, str) and _TALKER.fullmatch(talker)):
            raise ValueError(f"NMEA talker must be two letters A-Z or 'P', got {talker!r}")
        if not (isinstance(name, str) and _STANDARD_NAME.fullmatch(name)):
            raise ValueError(f"NMEA sentence type must be 3 characters A-Z0-9, got {name!r}")
        layouts = LAYOUTS.get(name)
    if values and fields:
        raise ValueError("give the NMEA fields either by name or as positional values, not both")
    if layouts is None:
        texts = _generic_texts(talker + name, values, fields)
    else:
        texts = _layout_texts(name, layouts, values, fields)
    content = ",".join([talker + name, *texts]).encode("ascii")
    sentence = b"$%s*%02X\r\n" % (content, xor8(content))
    if len(sentence) > max_length:
        raise ValueError(
            f"NMEA {talker}{name} sentence is {len(sentence)} characters, over {max_length}"
        )
    return sentence


# -- derived values -----------------------------------------------------------------------

_ANGLE = re.compile(r"(\d+)(\d\d(?:\.\d*)?)")
_TIME = re.compile(r"(\d\d)(\d\d)(\d\d)(?:\.(\d*))?")
_DATE = re.compile(r"(\d\d)(\d\d)(\d\d)")
_HEMISPHERES = {"N": (1.0, 90), "S": (-1.0, 90), "E": (1.0, 180), "W": (-1.0, 180)}
_NUMBER = re.compile(r"([+-]?)(\d*)(?:\.(\d*))?")
_SIGNS = {"N": 1, "S": -1, "E": 1, "W": -1}


def scaled(text: str | None, places: int) -> int | None:
    """An NMEA decimal field as an integer in units of 10^-``places``, rounded half away from
    zero (``scaled("12.345", 2)`` is 1235); None if empty. Integer arithmetic only.
    ValueError for text that is not an optional sign and digits with at most one decimal
    point (``nan``, ``1e3``, ``1_0``, `` 1``)."""
    if not text:
        return None
    match = _NUMBER.fullmatch(text)
    if match is None or not (match[2] or match[3]):
        raise ValueError(f"not an NMEA number: {text!r}")
    frac = match[3] or ""
    digits = (match[2] or "0") + frac[:places].ljust(places, "0")
    value = int(digits)
    if len(frac) > places and frac[places] >= "5":
        value += 1
    return -value if match[1] == "-" else value


def angle_e7(text: str | None, hemisphere: str | None) -> int | None:
    """Signed 1e-7 degrees from ``ddmm.mmmmm``/``dddmm.mmmmm`` and N/S/E/W, rounded half
    away from zero; None if ``text`` is empty or None. Integer arithmetic only; ValueError
    as :func:`degrees` (malformed, another hemisphere, out of range)."""
    if not text:
        return None
    match = _ANGLE.fullmatch(text)
    sign = _SIGNS.get(hemisphere)  # type: ignore[arg-type]
    if sign is None or match is None:
        raise ValueError(f"not an NMEA angle: {text!r} {hemisphere!r}")
    limit = _HEMISPHERES[hemisphere][1]  # type: ignore[index]
    whole = int(match[1])
    minutes_e7 = scaled(match[2], 7)  # 1e-7 minutes
    if minutes_e7 >= 600_000_000 or whole * 60 * 10**7 + minutes_e7 > limit * 60 * 10**7:
        raise ValueError(f"NMEA angle out of range: {text!r} {hemisphere!r}")
    return sign * (whole * 10**7 + (minutes_e7 + 30) // 60)


def degrees(text: str | None, hemisphere: str | None) -> float | None:
    """Signed decimal degrees from ``ddmm.mmmmm``/``dddmm.mmmmm`` and N/S/E/W.

    None if ``text`` is empty or None; ValueError for malformed text, a hemisphere other
    than N, S, E, W, or an angle out of range (latitude 90, longitude 180, minutes 60).
    """
    if not text:
        return None
    match = _ANGLE.fullmatch(text)
    if hemisphere not in _HEMISPHERES or match is None:
        raise ValueError(f"not an NMEA angle: {text!r} {hemisphere!r}")
    sign, max_degrees = _HEMISPHERES[hemisphere]
    whole, minutes = int(match[1]), float(match[2])
    value = whole + minutes / 60.0
    if minutes >= 60.0 or value > max_degrees:
        raise ValueError(f"NMEA angle out of range: {text!r} {hemisphere!r}")
    return sign * value


def _format_angle(value: float, width: int, limit: int, hemispheres: str, decimals: int):
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not -limit <= value <= limit
    ):
        raise ValueError(f"angle must be a number within ±{limit} degrees, got {value!r}")
    scale = 10**decimals
    units = round(abs(value) * 60 * scale)  # in 10**-decimals minutes, rounded once
    whole, minutes = divmod(units, 60 * scale)
    text = f"{whole:0{width}d}{minutes // scale:02d}"
    if decimals:
        text += f".{minutes % scale:0{decimals}d}"
    return text, hemispheres[value < 0]


def format_lat(value: float, decimals: int = 5) -> tuple[str, str]:
    """(``ddmm.mmmmm``, ``"N"``/``"S"``) for a latitude in degrees (the M8's 5 decimals)."""
    return _format_angle(value, 2, 90, "NS", decimals)


def format_lon(value: float, decimals: int = 5) -> tuple[str, str]:
    """(``dddmm.mmmmm``, ``"E"``/``"W"``) for a longitude in degrees."""
    return _format_angle(value, 3, 180, "EW", decimals)


def _time_parts(text: str) -> tuple[int, int, int, int]:
    match = _TIME.fullmatch(text)
    if match is None:
        raise ValueError(f"not an NMEA time hhmmss.ss: {text!r}")
    hours, minutes, seconds = int(match[1]), int(match[2]), int(match[3])
    micros = int((match[4] or "").ljust(6, "0")[:6])
    if hours > 23 or minutes > 59 or seconds > 60:
        raise ValueError(f"NMEA time out of range: {text!r}")
    return hours, minutes, seconds, micros


def parse_time(text: str | None) -> _dt.time | None:
    """``hhmmss.ss`` as a :class:`datetime.time` (None if empty).

    ValueError for malformed text and for a leap second (60), which ``datetime.time``
    cannot hold; :func:`time_of_day_us` can.
    """
    if not text:
        return None
    hours, minutes, seconds, micros = _time_parts(text)
    if seconds == 60:
        raise ValueError(f"leap second {text!r} does not fit datetime.time; use time_of_day_us")
    return _dt.time(hours, minutes, seconds, micros)


def time_of_day_us(text: str | None) -> int | None:
    """``hhmmss.ss`` as integer microseconds since midnight UTC (None if empty)."""
    if not text:
        return None
    hours, minutes, seconds, micros = _time_parts(text)
    return ((hours * 60 + minutes) * 60 + seconds) * 1_000_000 + micros


def format_time(value: _dt.time | int, decimals: int = 2) -> str:
    """``hhmmss.ss`` for a :class:`datetime.time` or microseconds since midnight.

    Fractions beyond ``decimals`` are cut, not rounded, so 23:59:59.999 stays in its day.
    """
    if isinstance(value, _dt.time):
        hours, minutes, seconds, micros = value.hour, value.minute, value.second, value.microsecond
    elif isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 86_401_000_000:
        seconds_total, micros = divmod(value, 1_000_000)
        leap = int(seconds_total == 86_400)  # 23:59:60
        hours, rest = divmod(seconds_total - leap, 3600)
        minutes, seconds = divmod(rest, 60)
        seconds += leap
    else:
        raise ValueError(f"time must be a datetime.time or microseconds of day, got {value!r}")
    text = f"{hours:02d}{minutes:02d}{seconds:02d}"
    if decimals:
        text += "." + f"{micros:06d}"[:decimals].ljust(decimals, "0")
    return text


def parse_date(text: str | None) -> _dt.date | None:
    """``ddmmyy`` as a :class:`datetime.date` (None if empty); ValueError if malformed.

    Two-digit years are read in the GNSS era 1980–2079 (``80`` → 1980, ``79`` → 2079).
    """
    if not text:
        return None
    match = _DATE.fullmatch(text)
    if match is None:
        raise ValueError(f"not an NMEA date ddmmyy: {text!r}")
    year = int(match[3])
    try:
        return _dt.date(year + (1900 if year >= 80 else 2000), int(match[2]), int(match[1]))
    except ValueError:
        raise ValueError(f"NMEA date out of range: {text!r}") from None


def format_date(value: _dt.date) -> str:
    """``ddmmyy`` for a :class:`datetime.date` in 1980–2079."""
    if not isinstance(value, _dt.date) or not 1980 <= value.year <= 2079:
        raise ValueError(f"date must be a datetime.date in 1980-2079, got {value!r}")
    return f"{value.day:02d}{value.month:02d}{value.year % 100:02d}"


def knots_to_mps(knots: float | None) -> float | None:
    """Speed in knots (RMC ``spd``, VTG ``sogn``) to m/s; None stays None."""
    return None if knots is None else knots * KNOT


def kmh_to_mps(kmh: float | None) -> float | None:
    """Speed in km/h (VTG ``sogk``) to m/s; None stays None."""
    return None if kmh is None else kmh / 3.6
