"""protocol.ubx: known frames, pyubx2 as the independent oracle, real captures, properties.

How pyubx2 values are compared with ours (our ``fields`` are the raw integers):

- messages are built and parsed with ``parsebitfield=0``, so a bit-field (``X`` type) is one
  ``bytes`` attribute, compared as ``int.from_bytes(value, "little")``;
- pyubx2 scales some attributes (lon/lat 1e-7, headings 1e-5, DOPs 0.01, ...). The scale
  is read from pyubx2's own payload definitions; its value is turned back into the raw
  integer with ``round(value / scale)``. pyubx2 *builds* scaled attributes with
  ``int(value / scale)`` (truncation), so we hand it ``(raw ± 0.5) · scale``, which
  truncates back to ``raw`` whatever the floating-point rounding;
- a few fields are spelt differently in pyubx2 (``PYUBX2_NAME``); CFG-NAV5's 5 reserved
  bytes are one ``U5`` integer there and ``bytes`` here;
- the documented bits (``split_bits``) are checked against pyubx2's ``parsebitfield=1``
  attributes (``PYUBX2_BIT``);
- forms pyubx2 has no definition for (CFG-MSG 3 B, CFG-CFG 12 B, MON-VER's repeating
  strings) are framed by pyubx2 from a payload the test packs itself, and pyubx2's
  longer layout is read over them (CFG-MSG 3 B: ``rate`` is its ``rateDDC``).
"""

from __future__ import annotations

import io
import json
import math
import random
import struct
from collections import Counter
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pyubx2 import ERR_IGNORE, GET, POLL, SET, UBX_PROTOCOL, UBXMessage, UBXReader
from pyubx2.ubxhelpers import calc_checksum
from pyubx2.ubxtypes_core import UBX_MSGIDS
from pyubx2.ubxtypes_get import UBX_PAYLOADS_GET
from pyubx2.ubxtypes_poll import UBX_PAYLOADS_POLL
from pyubx2.ubxtypes_set import UBX_PAYLOADS_SET

from protocol import ubx
from protocol.stream import (
    BAD_CHECKSUM,
    BAD_LENGTH,
    MALFORMED,
    OVERSIZED,
    TRUNCATED,
    UNKNOWN_START,
)

DATA = Path(__file__).resolve().parents[1] / "data"

# Integer ranges of the UBX types (u-blox protocol specification, "Data Types").
RANGES = {
    "U1": (0, 0xFF),
    "U2": (0, 0xFFFF),
    "U4": (0, 0xFFFFFFFF),
    "X1": (0, 0xFF),
    "X2": (0, 0xFFFF),
    "X4": (0, 0xFFFFFFFF),
    "I1": (-0x80, 0x7F),
    "I2": (-0x8000, 0x7FFF),
    "I4": (-0x80000000, 0x7FFFFFFF),
}


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# -- known vectors (sensors.md §3.5) -----------------------------------------------------

CFG_PRT_115200 = {
    "portID": 1,
    "reserved0": 0,
    "txReady": 0,
    "mode": 0x08D0,
    "baudRate": 115200,
    "inProtoMask": 0x0007,
    "outProtoMask": 0x0001,
    "flags": 0,
    "reserved1": 0,
}
NAV5_DYN7 = {
    "mask": 0x0001,
    "dynModel": 7,
    "fixMode": 0,
    "fixedAlt": 0,
    "fixedAltVar": 0,
    "minElev": 0,
    "drLimit": 0,
    "pDop": 0,
    "tDop": 0,
    "pAcc": 0,
    "tAcc": 0,
    "staticHoldThresh": 0,
    "dgnssTimeout": 0,
    "cnoThreshNumSVs": 0,
    "cnoThresh": 0,
    "reserved0": 0,
    "staticHoldMaxDist": 0,
    "utcStandard": 0,
    "reserved1": bytes(5),
}

VECTORS = [
    (
        "CFG-MSG 3 B, NAV-SOL rate 1 (ArduPilot)",
        lambda: ubx.cfg_msg(ubx.NAV, ubx.NAV_SOL, 1),
        "B5 62 06 01 03 00 01 06 01 12 4F",
        "CFG-MSG",
        {"msgClass": 0x01, "msgID": 0x06, "rate": 1},
    ),
    ("MON-VER poll", lambda: ubx.poll("MON-VER"), "B5 62 0A 04 00 00 0E 34", "MON-VER", {}),
    (
        "NAV-PVT poll",
        lambda: ubx.poll(ubx.NAV, ubx.NAV_PVT),
        "B5 62 01 07 00 00 08 19",
        "NAV-PVT",
        {},
    ),
    (
        "CFG-PRT poll UART1",
        lambda: ubx.poll((ubx.CFG, ubx.CFG_PRT), payload=b"\x01"),
        "B5 62 06 00 01 00 01 08 22",
        "CFG-PRT",
        {"portID": 1},
    ),
    (
        "CFG-PRT UART1 115200 8N1 in 0x0007 out 0x0001",
        lambda: ubx.cfg_prt_uart(port_id=1, baud=115200, in_proto=0x0007, out_proto=0x0001),
        "B5 62 06 00 14 00 01 00 00 00 D0 08 00 00 00 C2 01 00 07 00 01 00 00 00 00 00 BE 72",
        "CFG-PRT",
        CFG_PRT_115200,
    ),
    (
        "CFG-RATE 200 ms",
        lambda: ubx.cfg_rate(200, nav_rate=1, time_ref=1),
        "B5 62 06 08 06 00 C8 00 01 00 01 00 DE 6A",
        "CFG-RATE",
        {"measRate": 200, "navRate": 1, "timeRef": 1},
    ),
    (
        "CFG-RATE 1000 ms",
        lambda: ubx.cfg_rate(1000),
        "B5 62 06 08 06 00 E8 03 01 00 01 00 01 39",
        "CFG-RATE",
        {"measRate": 1000, "navRate": 1, "timeRef": 1},
    ),
    (
        "CFG-MSG 8 B, NAV-PVT on UART1 only",
        lambda: ubx.cfg_msg_ports("NAV-PVT", uart1=1),
        "B5 62 06 01 08 00 01 07 00 01 00 00 00 00 18 E1",
        "CFG-MSG",
        {
            "msgClass": 0x01,
            "msgID": 0x07,
            "rateDDC": 0,
            "rateUART1": 1,
            "rateUART2": 0,
            "rateUSB": 0,
            "rateSPI": 0,
            "reserved": 0,
        },
    ),
    (
        "CFG-MSG 3 B, GxGSV off",
        lambda: ubx.cfg_msg(ubx.NMEA_STD, 0x03, 0),
        "B5 62 06 01 03 00 F0 03 00 FD 15",
        "CFG-MSG",
        {"msgClass": 0xF0, "msgID": 0x03, "rate": 0},
    ),
    (
        "CFG-NAV5 dynModel 7",
        lambda: ubx.cfg_nav5(dyn_model=7),
        "B5 62 06 24 24 00 01 00 07" + " 00" * 33 + " 56 D6",
        "CFG-NAV5",
        NAV5_DYN7,
    ),
    (
        "CFG-CFG save all, deviceMask 0x17",
        lambda: ubx.cfg_cfg(save_mask=0xFFFF, device_mask=0x17),
        "B5 62 06 09 0D 00 00 00 00 00 FF FF 00 00 00 00 00 00 17 31 BF",
        "CFG-CFG",
        {"clearMask": 0, "saveMask": 0xFFFF, "loadMask": 0, "deviceMask": 0x17},
    ),
    (
        "ACK-ACK for CFG-PRT",
        lambda: ubx.encode("ACK-ACK", clsID=0x06, msgID=0x00),
        "B5 62 05 01 02 00 06 00 0E 37",
        "ACK-ACK",
        {"clsID": 0x06, "msgID": 0x00},
    ),
    (
        "ACK-NAK for CFG-MSG",
        lambda: ubx.encode((ubx.ACK, ubx.ACK_NAK), clsID=0x06, msgID=0x01),
        "B5 62 05 00 02 00 06 01 0E 33",
        "ACK-NAK",
        {"clsID": 0x06, "msgID": 0x01},
    ),
]


@pytest.mark.parametrize(("label", "build", "frame_hex", "name", "fields"), VECTORS)
def test_known_vector_built_byte_exact_and_decoded(label, build, frame_hex, name, fields):
    frame = h(frame_hex)
    assert build() == frame, label
    msg = ubx.decode(frame)
    assert (msg.name, msg.fields, msg.raw, msg.protocol) == (name, fields, frame, "ubx")
    assert msg.payload == frame[6:-2]
    assert msg.to_bytes() == frame
    assert ubx.encode(name, **fields) == frame
    assert UBXReader.parse(frame, msgmode=SET if name.startswith("CFG") else GET).identity == name


def test_known_vectors_as_one_stream():
    stream = b"".join(h(v[2]) for v in VECTORS)
    parser = ubx.UbxParser()
    out = parser.parse_all(stream)
    assert [m.name for m in out] == [v[3] for v in VECTORS]
    assert [m.fields for m in out] == [v[4] for v in VECTORS]
    assert parser.stats.frames == len(VECTORS)
    assert parser.stats.total_dropped_bytes == 0


def test_mode_8n1_is_the_documented_bits():
    # sensors.md: charLen 11 = 8 bit, parity 10x = none, nStopBits 00 = 1, bit 4 set.
    assert ubx.join_bits("CFG-PRT", "mode", 0x10, charLen=0b11, parity=0b100, nStopBits=0) == (
        0x000008D0
    )
    assert ubx.split_bits("CFG-PRT", "mode", ubx.MODE_8N1) == {
        "charLen": 3,
        "parity": 4,
        "nStopBits": 0,
    }


def test_px4_nav5_mask():
    # PX4: CFG-NAV5 mask 0x0005 (dyn + posFixMode), dynModel 7, fixMode 2 (3D only).
    msg = ubx.decode(ubx.cfg_nav5(dyn_model=7, fix_mode=2))
    assert (msg.fields["mask"], msg.fields["dynModel"], msg.fields["fixMode"]) == (0x0005, 7, 2)


def test_mon_ver_corpus_example():
    # sensors.md §3.4: the FW3 MON-VER in CORPUS, payload length 160.
    ext = ("FWVER=SPG 3.01", "PROTVER=18.00", "GPS;GLO;GAL;BDS", "SBAS;IMES;QZSS")
    frame = ubx.encode(
        "MON-VER", swVersion="ROM CORE 3.01 (107888)", hwVersion="00080000", extension=ext
    )
    assert frame[4] | frame[5] << 8 == 160
    msg = ubx.UbxParser().parse_all(frame)[0]
    assert msg.fields == {
        "swVersion": "ROM CORE 3.01 (107888)",
        "hwVersion": "00080000",
        "extension": ext,
    }
    parsed = UBXReader.parse(frame)
    assert parsed.swVersion.rstrip(b"\0") == b"ROM CORE 3.01 (107888)"
    assert [getattr(parsed, f"extension_{i:02d}").rstrip(b"\0") for i in (1, 2, 3, 4)] == [
        e.encode() for e in ext
    ]


def test_mon_ver_bytes_after_the_terminator_survive_re_encoding():
    # A receiver may leave bytes after a string's NUL terminator: they stay in the text, so
    # the frame encodes back byte for byte; pyubx2 sees the same 30 + 10 + 30 bytes.
    sw = b"ROM CORE 3.01\0junk".ljust(30, b"\0")
    payload = sw + b"00080000".ljust(10, b"\0") + b"PROTVER=18.00\0\x01".ljust(30, b"\0")
    frame = UBXMessage("MON", "MON-VER", GET, payload=payload).serialize()
    msg = ubx.decode(frame)
    assert msg.fields["swVersion"] == "ROM CORE 3.01\0junk"
    assert msg.fields["extension"] == ("PROTVER=18.00\0\x01",)
    assert msg.to_bytes() == frame
    parsed = UBXReader.parse(frame)
    assert (parsed.swVersion, parsed.extension_01) == (sw, payload[40:])
    with pytest.raises(ValueError, match="NUL"):
        ubx.encode("MON-VER", swVersion="1.0\0")


# -- registry ----------------------------------------------------------------------------


def test_registry_names_match_pyubx2():
    assert len(ubx.MESSAGE_NAMES) > 100
    for (cls, mid), name in ubx.MESSAGE_NAMES.items():
        theirs = UBX_MSGIDS[bytes((cls, mid))]
        if cls == ubx.NMEA_STD:  # pyubx2 names them "GGA", we "NMEA-GGA"
            assert name == f"NMEA-{theirs}"
        elif cls == ubx.PUBX:  # pyubx2 "UBX-00"; u-blox PUBX,00 is POSITION etc.
            assert theirs == f"UBX-{mid:02X}"
        else:
            assert name == theirs, (hex(cls), hex(mid))
    assert ubx.MESSAGE_IDS["NAV-PVT"] == (0x01, 0x07)
    assert ubx.message_key("NAV-TIMEGPS") == (0x01, 0x20)
    for name in ("NAV-SAT", "NAV-SVINFO", "MON-HW", "CFG-GNSS"):
        assert UBX_MSGIDS[bytes(ubx.message_key(name))] == name


def test_unknown_and_undecoded_messages_are_returned_raw():
    unknown = ubx.frame(0x12, 0x34, b"\x01\x02\x03")
    sat = ubx.frame(ubx.NAV, ubx.NAV_SAT, bytes(range(8)))
    out = ubx.UbxParser().parse_all(unknown + sat)
    assert [(m.name, m.fields, m.payload) for m in out] == [
        ("UBX-0x12-0x34", {}, b"\x01\x02\x03"),
        ("NAV-SAT", {}, bytes(range(8))),
    ]
    assert out[0].to_bytes() == unknown and out[1].to_bytes() == sat
    assert ubx.message_key("UBX-0x12-0x34") == (0x12, 0x34)
    assert ubx.encode("UBX-0x12-0x34") == ubx.frame(0x12, 0x34)


# -- pyubx2 cross-check -----------------------------------------------------------------

PYUBX2_NAME = {
    ("NAV-PVT", "sec"): "second",
    ("NAV-TIMEUTC", "valid"): "validflags",
    ("CFG-PRT", "mode"): "UARTmode",
    ("CFG-NAV5", "dgnssTimeout"): "dgnssTimeOut",
}
# Our bit name -> pyubx2's, where they differ.
PYUBX2_BIT = {
    "gnssFixOK": "gnssFixOk",
    "en": "enable",
    "inUbx": "inUBX",
    "inNmea": "inNMEA",
    "inRtcm": "inRTCM",
    "inRtcm3": "inRTCM3",
    "outUbx": "outUBX",
    "outNmea": "outNMEA",
    "outRtcm3": "outRTCM3",
}
PYUBX2_BIT_BY_MSG = {("NAV-SOL", "gpsFixOk"): "gpsfixOK"}
PAYLOADS = {GET: UBX_PAYLOADS_GET, SET: UBX_PAYLOADS_SET, POLL: UBX_PAYLOADS_POLL}

# (our message, payload size, pyubx2 mode, whether pyubx2 can build it from attributes)
CROSS_CASES = [
    ("NAV-PVT", 92, GET, True),
    ("NAV-POSLLH", 28, GET, True),
    ("NAV-VELNED", 36, GET, True),
    ("NAV-STATUS", 16, GET, True),
    ("NAV-SOL", 52, GET, True),
    ("NAV-DOP", 18, GET, True),
    ("NAV-TIMEUTC", 20, GET, True),
    ("ACK-ACK", 2, GET, True),
    ("ACK-NAK", 2, GET, True),
    ("CFG-PRT", 20, GET, True),
    ("CFG-PRT", 1, POLL, True),
    ("CFG-MSG", 2, POLL, True),
    ("CFG-MSG", 3, SET, False),
    ("CFG-MSG", 8, SET, True),
    ("CFG-RATE", 6, GET, True),
    ("CFG-NAV5", 36, GET, True),
    ("CFG-CFG", 12, SET, False),
    ("CFG-CFG", 13, SET, True),
]
N_CROSS = 1000


def pyname(msg: str, field: str, size: int) -> str:
    if (msg, size, field) == ("CFG-MSG", 3, "rate"):
        return "rateDDC"
    return PYUBX2_NAME.get((msg, field), field)


def pyscale(msg: str, attr: str, mode: int) -> float:
    definition = PAYLOADS[mode][msg].get(attr, PAYLOADS[mode][msg].get(attr + "_bit"))
    if isinstance(definition, tuple) and isinstance(definition[1], (int, float)):
        return definition[1]
    return 1


def random_value(rng: random.Random, typ: str):
    if typ[0] == "R":
        return rng.randbytes(int(typ[1:]))
    lo, hi = RANGES[typ]
    pick = rng.random()
    if pick < 0.05:
        return lo
    if pick < 0.10:
        return hi
    if pick < 0.20:
        return rng.randint(max(lo, -3), min(hi, 3))
    return rng.randint(lo, hi)


def random_fields(rng: random.Random, layout) -> dict:
    return {field: random_value(rng, typ) for field, typ in layout}


def to_pyubx2(msg: str, size: int, mode: int, layout, fields: dict) -> dict:
    kwargs = {}
    for field, typ in layout:
        value = fields[field]
        attr = pyname(msg, field, size)
        if typ[0] == "X":
            value = value.to_bytes(int(typ[1]), "little")
        elif typ[0] == "R":
            value = int.from_bytes(value, "little")
        else:
            scale = pyscale(msg, attr, mode)
            if scale != 1 and value:
                value = (value + math.copysign(0.5, value)) * scale
        kwargs[attr] = value
    return kwargs


def from_pyubx2(parsed, msg: str, size: int, mode: int, layout) -> dict:
    out = {}
    for field, typ in layout:
        attr = pyname(msg, field, size)
        value = getattr(parsed, attr)
        if typ[0] == "X":
            value = int.from_bytes(value, "little")
        elif typ[0] == "R":
            value = value.to_bytes(int(typ[1:]), "little")
        else:
            scale = pyscale(msg, attr, mode)
            if scale != 1:
                value = round(value / scale)
        out[field] = value
    return out


def pack(layout, fields: dict) -> bytes:
    """The test's own packing (little-endian, the types' struct codes)."""
    codes = {"U1": "B", "U2": "H", "U4": "I", "X1": "B", "X2": "H", "X4": "I"}
    codes |= {"I1": "b", "I2": "h", "I4": "i"}
    return b"".join(
        fields[f] if t[0] == "R" else struct.pack("<" + codes[t], fields[f]) for f, t in layout
    )


def check_bits(msg: str, ours: ubx.UbxMessage, frame: bytes, mode: int) -> int:
    """Our split_bits against pyubx2's parsebitfield=1 attributes; returns bits compared."""
    fields_with_bits = [
        f for f in ubx.BITFIELDS.get(msg, {}) if f in ours.fields and has_pyubx2_bits(msg, f)
    ]
    if not fields_with_bits:
        return 0
    parsed = UBXReader.parse(frame, msgmode=mode, parsebitfield=1)
    n = 0
    for field in fields_with_bits:
        for bit, value in ours.bits(field).items():
            attr = PYUBX2_BIT_BY_MSG.get((msg, bit), PYUBX2_BIT.get(bit, bit))
            assert getattr(parsed, attr) == value, (msg, field, bit)
            n += 1
    return n


def has_pyubx2_bits(msg: str, field: str) -> bool:
    attr = PYUBX2_NAME.get((msg, field), field)
    return attr + "_bit" in UBX_PAYLOADS_GET.get(msg, {})


@pytest.mark.parametrize(("msg", "size", "mode", "buildable"), CROSS_CASES)
def test_cross_check_with_pyubx2(msg, size, mode, buildable):
    rng = random.Random(f"{msg}/{size}")
    layout = ubx.layouts(msg)[size]
    cls, mid = ubx.message_key(msg)
    bits_checked = 0
    for _ in range(N_CROSS):
        fields = random_fields(rng, layout)
        ours = ubx.encode(msg, **fields)
        # 1. pyubx2 builds the frame from the same values: identical bytes, same fields.
        if buildable:
            theirs = UBXMessage(
                msg.split("-")[0],
                msg,
                mode,
                parsebitfield=0,
                **to_pyubx2(msg, size, mode, layout, fields),
            ).serialize()
        else:
            theirs = UBXMessage(cls, mid, mode, payload=pack(layout, fields)).serialize()
        assert theirs == ours
        decoded = ubx.UbxParser().parse_all(theirs)
        assert len(decoded) == 1 and decoded[0].fields == fields
        # 2. pyubx2 parses our encoding to the same values.
        parsed = UBXReader.parse(ours, msgmode=mode, parsebitfield=0)
        assert parsed.identity == msg
        assert from_pyubx2(parsed, msg, size, mode, layout) == fields
        if bits_checked < 4000:
            bits_checked += check_bits(msg, decoded[0], ours, mode)
    if msg in ("NAV-PVT", "NAV-STATUS", "NAV-SOL", "NAV-TIMEUTC", "CFG-NAV5") or size == 20:
        assert bits_checked > 0


def test_cross_check_cfg_msg_3_and_cfg_cfg_12_tails():
    # pyubx2 reads its longer layouts over the short forms: the missing tail reads as 0/empty.
    parsed = UBXReader.parse(ubx.cfg_msg(ubx.NAV, ubx.NAV_PVT, 5), msgmode=SET)
    assert (parsed.msgClass, parsed.msgID, parsed.rateDDC, parsed.rateUART1) == (1, 7, 5, 0)
    parsed = UBXReader.parse(ubx.cfg_cfg(load_mask=0xFFFF), msgmode=SET, parsebitfield=0)
    assert parsed.loadMask == b"\xff\xff\x00\x00" and parsed.deviceMask == b""


def test_cross_check_mon_ver():
    rng = random.Random("MON-VER")
    alphabet = [chr(c) for c in range(0x20, 0x7F)]

    def text(n):
        return "".join(rng.choice(alphabet) for _ in range(rng.randint(0, n)))

    for _ in range(N_CROSS):
        sw, hw = text(30), text(10)
        ext = tuple(text(30) for _ in range(rng.randint(0, 6)))
        payload = sw.encode().ljust(30, b"\0") + hw.encode().ljust(10, b"\0")
        payload += b"".join(e.encode().ljust(30, b"\0") for e in ext)
        theirs = UBXMessage("MON", "MON-VER", GET, payload=payload).serialize()
        ours = ubx.encode("MON-VER", swVersion=sw, hwVersion=hw, extension=ext)
        assert ours == theirs
        assert ubx.UbxParser().parse_all(theirs)[0].fields == {
            "swVersion": sw,
            "hwVersion": hw,
            "extension": ext,
        }
        parsed = UBXReader.parse(ours)
        assert parsed.swVersion.rstrip(b"\0").decode() == sw
        assert parsed.hwVersion.rstrip(b"\0").decode() == hw
        got = tuple(
            getattr(parsed, f"extension_{i:02d}").rstrip(b"\0").decode()
            for i in range(1, len(ext) + 1)
        )
        assert got == ext


POLLED_EMPTY = [
    "NAV-PVT",
    "NAV-POSLLH",
    "NAV-VELNED",
    "NAV-STATUS",
    "NAV-SOL",
    "NAV-DOP",
    "NAV-TIMEUTC",
    "CFG-RATE",
    "CFG-NAV5",
    "MON-VER",
]


@pytest.mark.parametrize("msg", POLLED_EMPTY)
def test_empty_polls_match_pyubx2(msg):
    assert UBX_PAYLOADS_POLL[msg] == {}  # pyubx2 also polls it with an empty payload
    assert ubx.poll(msg) == UBXMessage(msg.split("-")[0], msg, POLL).serialize()
    assert ubx.decode(ubx.poll(msg)).fields == {}


@pytest.mark.parametrize("msg", sorted(set(ubx.DECODED_MESSAGES) - set(POLLED_EMPTY)))
def test_messages_never_empty_reject_an_empty_payload(msg):
    # ACK-* always carry class/id; CFG-PRT and CFG-MSG are polled with a payload (pyubx2's
    # poll definitions), CFG-CFG is a command.
    assert msg not in UBX_PAYLOADS_POLL or UBX_PAYLOADS_POLL[msg] != {}
    parser = ubx.UbxParser()
    assert parser.parse_all(ubx.frame(*ubx.message_key(msg))) == []
    assert parser.stats.dropped[BAD_LENGTH] == 1


# -- real captures -----------------------------------------------------------------------


def read(name: str) -> bytes:
    return (DATA / name).read_bytes()


def pyubx2_stream(data: bytes):
    reader = UBXReader(
        io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=ERR_IGNORE, parsebitfield=0
    )
    return [parsed for _, parsed in reader]


def test_neo_m8n_capture_counts_and_accounting():
    data = read("ublox-neo-m8n.log")
    parser = ubx.UbxParser()
    out = parser.feed(data)
    tail = parser.pending
    out += parser.flush()
    counts = Counter(m.name for m in out)
    assert counts == Counter(p.identity for p in pyubx2_stream(data))
    assert counts == {"NAV-PVT": 24, "NAV-TIMEGPS": 23, "NAV-SAT": 5}  # captures/README.md
    header = data.index(b"\xb5\x62")  # gpsd's '#' comment lines, then 2 bytes before the sync
    assert data[:header].startswith(b"# Name:u-blox NEO-M8N")
    stats = parser.stats
    assert stats.dropped[UNKNOWN_START] == 1 and stats.dropped_bytes[UNKNOWN_START] == header
    # The last NAV-TIMEGPS is cut off: one truncated candidate, nothing mis-decoded.
    assert data[-tail:].startswith(b"\xb5\x62\x01\x20")
    assert stats.dropped[TRUNCATED] == 1 and stats.dropped_bytes[TRUNCATED] == tail
    assert sum(len(m.raw) for m in out) + header + tail == len(data)
    assert stats.as_dict()["dropped"] == {
        UNKNOWN_START: 1,
        BAD_CHECKSUM: 0,
        OVERSIZED: 0,
        TRUNCATED: 1,
        BAD_LENGTH: 0,
        MALFORMED: 0,
    }
    # Every frame re-encodes byte for byte, non-zero reserved bytes included.
    assert all(m.to_bytes() == m.raw for m in out)
    assert any(m.fields["reserved0"] for m in out if m.name == "NAV-PVT")


def nav_pvt_vs_pyubx2(data: bytes) -> int:
    layout = ubx.layouts("NAV-PVT")[92]
    ours = [m for m in ubx.UbxParser().parse_all(data) if m.name == "NAV-PVT"]
    theirs = [p for p in pyubx2_stream(data) if p.identity == "NAV-PVT"]
    assert len(ours) == len(theirs) > 0
    for mine, parsed in zip(ours, theirs, strict=True):
        assert mine.fields == from_pyubx2(parsed, "NAV-PVT", 92, GET, layout)
    return len(ours)


def test_neo_m8n_nav_pvt_fields_match_pyubx2():
    assert nav_pvt_vs_pyubx2(read("ublox-neo-m8n.log")) == 24


def test_neo_m8n_nav_pvt_matches_gpsd_tpv():
    """gpsd's decoded TPV reports (ublox-neo-m8n.log.chk) as a second oracle."""
    tpvs = {}
    for line in (DATA / "ublox-neo-m8n.log.chk").read_text().splitlines():
        if line.startswith("{") and '"TPV"' in line:
            report = json.loads(line)
            tpvs[report["time"]] = report
    matched = 0
    for msg in ubx.UbxParser().parse_all(read("ublox-neo-m8n.log")):
        if msg.name != "NAV-PVT":
            continue
        f = msg.fields
        assert ubx.split_bits("NAV-PVT", "flags", f["flags"])["gnssFixOK"] == 1
        t = datetime(f["year"], f["month"], f["day"], f["hour"], f["min"], f["sec"])
        t += timedelta(microseconds=round(f["nano"] / 1000))  # nano may be negative
        centis = round((t - datetime(2000, 1, 1)) / timedelta(milliseconds=10))
        t = datetime(2000, 1, 1) + timedelta(milliseconds=10 * centis)  # gpsd prints 10 ms
        key = t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"
        tpv = tpvs.get(key)
        if tpv is None:
            continue
        matched += 1
        assert tpv["mode"] == f["fixType"] == 3
        assert round(f["lat"] * 1e-7, 7) == pytest.approx(tpv["lat"], abs=1e-9)
        assert round(f["lon"] * 1e-7, 7) == pytest.approx(tpv["lon"], abs=1e-9)
        assert f["height"] / 1000 == pytest.approx(tpv["altHAE"], abs=1e-6)
        assert f["hMSL"] / 1000 == pytest.approx(tpv["altMSL"], abs=1e-6)
        assert f["gSpeed"] / 1000 == pytest.approx(tpv["speed"], abs=1e-6)
    assert matched == len(tpvs) == 22


def test_mixed3_nav_pvt_match_pyubx2():
    data = read("pygpsdata-MIXED3.log")
    parser = ubx.UbxParser()
    assert nav_pvt_vs_pyubx2(data) == 3
    out = parser.parse_all(data)
    # The NMEA sentences are junk to a UBX-only parser, and nothing else is lost.
    assert parser.stats.dropped_bytes[UNKNOWN_START] == len(data) - sum(len(m.raw) for m in out)
    assert parser.stats.total_dropped_bytes == parser.stats.dropped_bytes[UNKNOWN_START]


def test_mixed3badck_bad_checksum_counted_good_frame_decoded():
    data = read("pygpsdata-MIXED3BADCK.log")
    parser = ubx.UbxParser()
    out = parser.parse_all(data)
    assert [m.name for m in out] == ["NAV-PVT"]
    assert out[0].raw == read("pygpsdata-MIXED3.log")[:100]
    stats = parser.stats
    assert stats.dropped[BAD_CHECKSUM] == 1 and stats.dropped_bytes[BAD_CHECKSUM] == 100
    bad_at = data.index(b"\xb5\x62", 100)
    bad = data[bad_at : bad_at + 100]
    assert bad[-2:] == b"\x73\x8e" and calc_checksum(bad[2:-2]) == b"\x73\x8d"
    assert sum(len(m.raw) for m in out) + stats.total_dropped_bytes == len(data)
    # pyubx2 agrees: only one valid NAV-PVT in the file.
    assert [p.identity for p in pyubx2_stream(data)] == ["NAV-PVT"]


# -- stream rules ------------------------------------------------------------------------


def test_wrong_length_with_valid_checksum_is_bad_length_and_skipped():
    good = ubx.encode("ACK-ACK", clsID=6, msgID=1)
    for cls, mid, n in [(1, 7, 91), (1, 7, 93), (5, 1, 3), (6, 0, 5), (6, 1, 4), (6, 9, 14),
                        (10, 4, 41), (5, 0, 0), (6, 9, 0)]:  # fmt: skip
        bad = ubx.frame(cls, mid, bytes(range(n)))
        parser = ubx.UbxParser()
        out = parser.parse_all(bad + good)
        assert [m.raw for m in out] == [good], (cls, mid, n)
        assert parser.stats.dropped[BAD_LENGTH] == 1
        assert parser.stats.dropped_bytes[BAD_LENGTH] == len(bad)
        assert parser.stats.total_dropped_bytes == len(bad)
        with pytest.raises(ValueError, match="length"):
            ubx.decode(bad)


def test_wrong_second_sync_byte_is_one_malformed_byte():
    good = ubx.encode("ACK-ACK", clsID=6, msgID=1)
    parser = ubx.UbxParser()
    out = parser.parse_all(b"\xb5\x00" + b"\xb5" + good)
    assert [m.raw for m in out] == [good]
    assert parser.stats.dropped[MALFORMED] == 2 and parser.stats.dropped_bytes[MALFORMED] == 2
    assert parser.stats.dropped_bytes[UNKNOWN_START] == 1  # the 0x00


def test_oversized_length_is_decided_from_the_header():
    parser = ubx.UbxParser(max_payload=100)
    assert parser.feed(b"\xb5\x62\x0a\x04\x65\x00") == []  # length 101 > 100
    assert parser.pending == 0 and parser.stats.dropped[OVERSIZED] == 1
    pvt = ubx.encode("NAV-PVT", iTOW=1)
    assert [m.name for m in parser.feed(pvt)] == ["NAV-PVT"]
    with pytest.raises(ValueError, match="max_payload"):
        ubx.UbxParser(max_payload=70000)


def test_bad_checksum_rescans_and_finds_the_frame_inside():
    inner = ubx.encode("ACK-NAK", clsID=6, msgID=1)
    outer = bytearray(ubx.frame(0x0A, 0x04, b"x" * 5 + inner + b"y" * 35))
    outer[-1] ^= 0xFF
    parser = ubx.UbxParser()
    out = parser.parse_all(bytes(outer))
    assert [m.raw for m in out] == [inner]
    assert parser.stats.dropped[BAD_CHECKSUM] == 1
    assert parser.stats.dropped_bytes[BAD_CHECKSUM] == len(outer) - len(inner)


# -- API: building, validation, bits ----------------------------------------------------


def test_build_modify_and_re_encode():
    msg = ubx.UbxMessage.build("NAV-PVT", iTOW=1000, numSV=12, lat=-349062263)
    assert msg.fields["numSV"] == 12 and msg.fields["lon"] == 0
    msg.fields["lon"] = 1386081197
    again = ubx.decode(msg.to_bytes())
    assert again.fields["lon"] == 1386081197 and again.fields["lat"] == -349062263
    assert UBXReader.parse(msg.to_bytes()).lon == pytest.approx(138.6081197)


@pytest.mark.parametrize(
    ("call", "field", "value"),
    [
        (lambda: ubx.encode("NAV-PVT", numSV=256), "numSV", "256"),
        (lambda: ubx.encode("NAV-PVT", lat=-(2**31) - 1), "lat", "-2147483649"),
        (lambda: ubx.encode("NAV-PVT", lat=1.5), "lat", "1.5"),
        (lambda: ubx.encode("NAV-PVT", latitude=1), "latitude", ""),
        (lambda: ubx.encode("CFG-NAV5", reserved1=b"\0"), "reserved1", ""),
        (lambda: ubx.encode("MON-VER", swVersion="x" * 31), "swVersion", "x" * 31),
        (lambda: ubx.encode("NO-SUCH"), "NO-SUCH", ""),
        (lambda: ubx.cfg_rate(0), "meas_ms", "0"),
        (lambda: ubx.cfg_rate(200, time_ref=7), "time_ref", "7"),
        (lambda: ubx.cfg_prt_uart(port_id=3), "port_id", "3"),
        (lambda: ubx.cfg_prt_uart(baud=-9600), "baud", "-9600"),
        (lambda: ubx.cfg_prt_uart(baud=2**32), "baud", str(2**32)),
        (lambda: ubx.cfg_msg(ubx.NAV, ubx.NAV_PVT, 256), "rate", "256"),
        (lambda: ubx.cfg_msg_ports("NAV-PVT", usb=300), "usb", "300"),
        (lambda: ubx.cfg_nav5(dyn_model=1), "dyn_model", "1"),
        (lambda: ubx.cfg_nav5(fix_mode=4), "fix_mode", "4"),
        (lambda: ubx.cfg_cfg(device_mask=0x100), "device_mask", "256"),
        (lambda: ubx.join_bits("NAV-PVT", "flags", psmState=8), "psmState", "8"),
        (lambda: ubx.frame(0x100, 0), "msg_class", "256"),
    ],
)
def test_bad_values_raise_value_error_naming_field_and_value(call, field, value):
    with pytest.raises(ValueError) as err:
        call()
    assert field in str(err.value) and value in str(err.value)


def test_split_bits_known_values():
    # NAV-PVT flags 0x03 from the capture: gnssFixOK and diffSoln (gpsd TPV status 2 = DGPS).
    assert ubx.split_bits("NAV-PVT", "flags", 0x03) == {
        "gnssFixOK": 1,
        "diffSoln": 1,
        "psmState": 0,
        "headVehValid": 0,
        "carrSoln": 0,
    }
    assert ubx.split_bits("CFG-PRT", "txReady", 0xFFFF)["thres"] == 0x1FF
    assert ubx.split_bits("CFG-CFG", "deviceMask", 0x17) == {
        "devBBR": 1,
        "devFlash": 1,
        "devEEPROM": 1,
        "devSpiFlash": 1,
    }


# -- properties --------------------------------------------------------------------------

FORMS = [(name, size) for name in ubx.DECODED_MESSAGES for size in ubx.layouts(name)]


def value_strategy(typ: str):
    if typ[0] == "R":
        return st.binary(min_size=int(typ[1:]), max_size=int(typ[1:]))
    return st.integers(*RANGES[typ])


@st.composite
def messages(draw):
    """(name, fields) of any decoded message form, MON-VER included."""
    choice = draw(st.sampled_from([*FORMS, ("MON-VER", None)]))
    name, size = choice
    if size is None:
        # any latin-1 text but one ending in NUL (the padding)
        text = st.text(st.characters(max_codepoint=255), max_size=10).filter(
            lambda t: not t.endswith("\0")
        )
        return name, {
            "swVersion": draw(text),
            "hwVersion": draw(text),
            "extension": tuple(draw(st.lists(text, max_size=4))),
        }
    layout = ubx.layouts(name)[size]
    return name, draw(st.fixed_dictionaries({f: value_strategy(t) for f, t in layout}))


@settings(max_examples=400, deadline=None)
@given(messages())
def test_encode_decode_identity(message):
    name, fields = message
    frame = ubx.encode(name, **fields)
    msg = ubx.decode(frame)
    assert (msg.name, msg.fields) == (name, fields)
    assert msg.to_bytes() == frame
    assert ubx.UbxParser().parse_all(frame) == [msg]


POOL = [h(v[2]) for v in VECTORS] + [
    ubx.frame(0x12, 0x34, b"\xb5\x62\x01"),
    read("pygpsdata-MIXED3.log")[:100],
]


@st.composite
def streams(draw):
    """Frames from POOL and noise (with sync bytes and a cut header in it), concatenated."""
    parts = draw(
        st.lists(
            st.one_of(
                st.sampled_from(POOL),
                st.binary(max_size=12),
                st.sampled_from([b"\xb5", b"\xb5\x62", b"\xb5\x62\x01\x07\xff\x00"]),
            ),
            max_size=12,
        )
    )
    return b"".join(parts)


def feed_in_chunks(data: bytes, cuts: list[int]):
    parser = ubx.UbxParser()
    out = []
    last = 0
    for cut in sorted({c % (len(data) + 1) for c in cuts}):
        out += parser.feed(data[last:cut])
        last = cut
    out += parser.feed(data[last:])
    out += parser.flush()
    return [m.raw for m in out], parser.stats.as_dict()


@settings(max_examples=300, deadline=None)
@given(streams(), st.lists(st.integers(0, 10_000), max_size=20))
def test_chunking_does_not_change_frames_or_stats(data, cuts):
    whole = feed_in_chunks(data, [])
    assert feed_in_chunks(data, cuts) == whole
    assert feed_in_chunks(data, list(range(len(data)))) == whole  # byte by byte
    frames, stats = whole
    assert sum(map(len, frames)) + sum(stats["dropped_bytes"].values()) == len(data)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.sampled_from(POOL), min_size=1, max_size=10),
    st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete"]),
            st.integers(0, 10**6),
            st.integers(1, 255),
        ),
        max_size=4,
    ),
)
def test_corruption_loses_only_touched_frames(corruption, frames, edits):
    stream, origin = corruption.corrupt(frames, edits)
    parser = ubx.UbxParser()
    got = [m.raw for m in parser.parse_all(stream)]
    # Set aside: examples where a frame came out that is not a sent frame in one piece. The
    # 16-bit Fletcher check lets a corrupted candidate through once in 65536 (and some pairs
    # of edits cancel out), and the forged frame may swallow bytes of the intact frames
    # after it: the checksum's limit, not the parser's. (An edit that repeats the byte
    # beside it, like 0xB5 inserted after a frame's 0xB5, is set aside too: that frame
    # comes out whole, partly from other bytes.)
    assume(not corruption.forged(got, frames, stream, origin))
    assert got == corruption.intact_frames(
        frames, origin
    )  # every intact frame, in order, and no other
    assert sum(map(len, got)) + parser.stats.total_dropped_bytes == len(stream)


def test_random_and_mutated_inputs_never_raise_and_every_byte_is_accounted():
    rng = random.Random(20240519)
    seeds = [*POOL, ubx.encode("NAV-PVT", iTOW=7), ubx.encode("MON-VER", swVersion="1.0")]
    for _ in range(100_000):
        kind = rng.random()
        if kind < 0.3:
            data = bytearray(rng.randbytes(rng.randint(0, 40)))
            for _ in range(rng.randint(0, 3)):  # plant sync pairs in the noise
                at = rng.randint(0, len(data))
                data[at:at] = b"\xb5\x62"
        else:
            data = bytearray(b"".join(rng.choices(seeds, k=rng.randint(1, 3))))
            for _ in range(rng.randint(1, 4)):
                at = rng.randrange(len(data)) if data else 0
                op = rng.random()
                if op < 0.4 and data:
                    data[at] ^= 1 << rng.randrange(8)
                elif op < 0.7:
                    data[at:at] = rng.randbytes(rng.randint(1, 3))
                elif data:
                    del data[at : at + rng.randint(1, 3)]
            if rng.random() < 0.3:
                data = data[: rng.randint(0, len(data))]
        data = bytes(data)
        parser = ubx.UbxParser(max_payload=rng.choice((64, 256, 8192)))
        cut = rng.randint(0, len(data))
        got = parser.feed(data[:cut])
        fed = sum(len(m.raw) for m in got) + parser.stats.total_dropped_bytes + parser.pending
        assert fed == cut
        got += parser.feed(data[cut:])
        got += parser.flush()
        total = sum(len(m.raw) for m in got) + parser.stats.total_dropped_bytes
        assert total == len(data) == parser.stats.bytes_in and parser.pending == 0
