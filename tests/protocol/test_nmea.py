"""protocol.nmea against documentation vectors, pynmeagps, a real NEO-M8N capture and gpsd.

Independent references used here:

- the NMEA examples of the u-blox M8 receiver description (as quoted in many public
  parsers' tests), each checksum recomputed with pynmeagps' ``calc_checksum``;
- real NMEA 4.10 sentences from gpsd's ``test/daemon/ublox-zed-f9p-nmea.log`` (u-blox
  ZED-F9P, BSD-2-Clause, GPSD project), quoted inline;
- pynmeagps 1.1.8 (builds random sentences from its own field tables, parses ours);
- ``tests/data/neo-m8n.log`` and gpsd's decoded ``neo-m8n.log.chk`` (see tests/data/README.md).

How values are compared with pynmeagps: pynmeagps gives ``""`` for an empty field where we
give None; its lat/lon are signed decimal degrees (rounded to 10 decimals) where we keep the
``ddmm.mmmmm`` text, so ours go through ``degrees()`` and compare within 1e-9 deg; its time
and date are ``datetime.time``/``datetime.date`` where we keep ``hhmmss.ss``/``ddmmyy``, so
ours go through ``parse_time()``/``parse_date()``. Everything else must be equal as is.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import json
import math
import random
from collections import Counter
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pynmeagps import GET, NMEAMessage, NMEAReader
from pynmeagps import nmeatypes_core as pyn
from pynmeagps.nmeahelpers import calc_checksum, date2utc, ddd2dmm, dmm2ddd, time2utc
from pynmeagps.nmeatypes_get import NMEA_PAYLOADS_GET

from protocol import nmea
from protocol.nmea import (
    LAYOUTS,
    MAX_LENGTH,
    NmeaFramer,
    NmeaParser,
    NmeaSentence,
    build,
    decode,
    degrees,
    format_date,
    format_lat,
    format_lon,
    format_time,
    kmh_to_mps,
    knots_to_mps,
    parse_date,
    parse_time,
    time_of_day_us,
)
from protocol.stream import (
    BAD_CHECKSUM,
    BAD_LENGTH,
    MALFORMED,
    OVERSIZED,
    TRUNCATED,
    UNKNOWN_START,
)

DATA = Path(__file__).resolve().parents[1] / "data"
CAPTURE = (DATA / "neo-m8n.log").read_bytes()
GPSD_CHK = (DATA / "neo-m8n.log.chk").read_text()
FIRST_SENTENCE = CAPTURE.index(b"$GLGSV,3,1,")  # the receiver's bytes start here
CAPTURE_LINES = [line + b"\r\n" for line in CAPTURE[FIRST_SENTENCE:].split(b"\r\n") if line]
UNIQUE_LINES = list(dict.fromkeys(CAPTURE_LINES))
GENUINE = {line[:-2] for line in UNIQUE_LINES}  # the content, without "\r\n"
TALKERS = ("GP", "GL", "GA", "GB", "GN", "BD", "GQ")


def with_checksum(content: str) -> bytes:
    """A sentence around ``content`` with the checksum pynmeagps computes (not ours)."""
    return f"${content}*{calc_checksum(content)}\r\n".encode()


def checksum_is_right(sentence: bytes) -> bool:
    content, check = sentence.decode().strip("$\r\n").split("*")
    return calc_checksum(content) == check.upper()


def parse_all(data: bytes, **kwargs):
    parser = NmeaParser(**kwargs)
    frames = parser.parse_all(data)
    return frames, parser.stats


def accounted(frames, stats, pending: int = 0) -> bool:
    return sum(len(f.raw) for f in frames) + stats.total_dropped_bytes + pending == stats.bytes_in


# -- documentation vectors ----------------------------------------------------------------

# (sentence, talker, name, every decoded field, written out from the sentence text)
UBLOX_M8_EXAMPLES = [
    (
        b"$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B\r\n",
        "GP",
        "GGA",
        {
            "time": "092725.00",
            "lat": "4717.11399",
            "NS": "N",
            "lon": "00833.91590",
            "EW": "E",
            "quality": 1,
            "numSV": 8,
            "HDOP": 1.01,
            "alt": 499.6,
            "altUnit": "M",
            "sep": 48.0,
            "sepUnit": "M",
            "diffAge": None,
            "diffStation": None,
        },
    ),
    (
        b"$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A*57\r\n",
        "GP",
        "RMC",
        {
            "time": "083559.00",
            "status": "A",
            "lat": "4717.11437",
            "NS": "N",
            "lon": "00833.91522",
            "EW": "E",
            "spd": 0.004,
            "cog": 77.52,
            "date": "091202",
            "mv": None,
            "mvEW": None,
            "posMode": "A",
        },
    ),
    (
        b"$GPGLL,4717.11364,N,00833.91565,E,092321.00,A,A*60\r\n",
        "GP",
        "GLL",
        {
            "lat": "4717.11364",
            "NS": "N",
            "lon": "00833.91565",
            "EW": "E",
            "time": "092321.00",
            "status": "A",
            "posMode": "A",
        },
    ),
    (
        b"$GPGSA,A,3,23,29,07,08,09,18,26,28,,,,,1.94,1.18,1.54*0D\r\n",
        "GP",
        "GSA",
        {
            "opMode": "A",
            "navMode": 3,
            **{f"svid_{i:02d}": v for i, v in enumerate([23, 29, 7, 8, 9, 18, 26, 28], 1)},
            **{f"svid_{i:02d}": None for i in range(9, 13)},
            "PDOP": 1.94,
            "HDOP": 1.18,
            "VDOP": 1.54,
        },
    ),
    (
        b"$GPGSV,3,1,10,23,38,230,44,29,71,156,47,07,29,116,41,08,09,081,36*7F\r\n",
        "GP",
        "GSV",
        {
            "numMsg": 3,
            "msgNum": 1,
            "numSV": 10,
            **{"svid_01": 23, "elv_01": 38, "az_01": 230, "cno_01": 44},
            **{"svid_02": 29, "elv_02": 71, "az_02": 156, "cno_02": 47},
            **{"svid_03": 7, "elv_03": 29, "az_03": 116, "cno_03": 41},
            **{"svid_04": 8, "elv_04": 9, "az_04": 81, "cno_04": 36},
        },
    ),
    (
        b"$GPGSV,3,2,10,10,07,189,,05,05,220,,09,34,274,42,18,25,309,44*72\r\n",
        "GP",
        "GSV",
        {
            "numMsg": 3,
            "msgNum": 2,
            "numSV": 10,
            **{"svid_01": 10, "elv_01": 7, "az_01": 189, "cno_01": None},
            **{"svid_02": 5, "elv_02": 5, "az_02": 220, "cno_02": None},
            **{"svid_03": 9, "elv_03": 34, "az_03": 274, "cno_03": 42},
            **{"svid_04": 18, "elv_04": 25, "az_04": 309, "cno_04": 44},
        },
    ),
    (
        b"$GPGSV,3,3,10,26,82,187,47,28,43,056,46*77\r\n",
        "GP",
        "GSV",
        {
            "numMsg": 3,
            "msgNum": 3,
            "numSV": 10,
            **{"svid_01": 26, "elv_01": 82, "az_01": 187, "cno_01": 47},
            **{"svid_02": 28, "elv_02": 43, "az_02": 56, "cno_02": 46},
        },
    ),
    (
        b"$GPVTG,77.52,T,,M,0.004,N,0.008,K,A*06\r\n",
        "GP",
        "VTG",
        {
            "cogt": 77.52,
            "cogtUnit": "T",
            "cogm": None,
            "cogmUnit": "M",
            "sogn": 0.004,
            "sognUnit": "N",
            "sogk": 0.008,
            "sogkUnit": "K",
            "posMode": "A",
        },
    ),
    (
        b"$GPTXT,01,01,02,u-blox ag - www.u-blox.com*50\r\n",
        "GP",
        "TXT",
        {"numMsg": 1, "msgNum": 1, "msgType": 2, "text": "u-blox ag - www.u-blox.com"},
    ),
    (
        b"$GPZDA,082710.00,16,09,2002,00,00*64\r\n",
        "GP",
        "ZDA",
        {"time": "082710.00", "day": 16, "month": 9, "year": 2002, "ltzh": "00", "ltzn": "00"},
    ),
    (  # sensors.md §3.5: port 1, in UBX+NMEA+RTCM3, out UBX, 115200, no autobauding
        b"$PUBX,41,1,0023,0001,115200,0*1C\r\n",
        "P",
        "UBX",
        {
            "field_01": "41",
            "field_02": "1",
            "field_03": "0023",
            "field_04": "0001",
            "field_05": "115200",
            "field_06": "0",
        },
    ),
]

# Real NMEA 4.10 sentences of a u-blox ZED-F9P (gpsd test/daemon/ublox-zed-f9p-nmea.log).
F9P_EXAMPLES = [
    (
        b"$GNRMC,003956.00,A,4552.65403,S,17030.00668,E,0.025,,120419,,,A,V*07\r\n",
        "GN",
        "RMC",
        {
            "time": "003956.00",
            "status": "A",
            "lat": "4552.65403",
            "NS": "S",
            "lon": "17030.00668",
            "EW": "E",
            "spd": 0.025,
            "cog": None,
            "date": "120419",
            "mv": None,
            "mvEW": None,
            "posMode": "A",
            "navStatus": "V",
        },
    ),
    (
        b"$GNGSA,A,3,82,66,81,,,,,,,,,,1.05,0.64,0.83,2*0C\r\n",
        "GN",
        "GSA",
        {
            "opMode": "A",
            "navMode": 3,
            "svid_01": 82,
            "svid_02": 66,
            "svid_03": 81,
            **{f"svid_{i:02d}": None for i in range(4, 13)},
            "PDOP": 1.05,
            "HDOP": 0.64,
            "VDOP": 0.83,
            "systemId": "2",
        },
    ),
    (
        b"$GAGSV,3,3,09,33,62,034,08,7*41\r\n",
        "GA",
        "GSV",
        {
            "numMsg": 3,
            "msgNum": 3,
            "numSV": 9,
            **{"svid_01": 33, "elv_01": 62, "az_01": 34, "cno_01": 8},
            "signalID": "7",
        },
    ),
    (  # BeiDou: the signalId field present but empty
        b"$GBGSV,3,3,10,21,41,301,,22,82,135,,*4F\r\n",
        "GB",
        "GSV",
        {
            "numMsg": 3,
            "msgNum": 3,
            "numSV": 10,
            **{"svid_01": 21, "elv_01": 41, "az_01": 301, "cno_01": None},
            **{"svid_02": 22, "elv_02": 82, "az_02": 135, "cno_02": None},
            "signalID": None,
        },
    ),
    (
        b"$GNGGA,003956.00,4552.65403,S,17030.00668,E,1,12,0.64,14.2,M,1.8,M,,*56\r\n",
        "GN",
        "GGA",
        {
            "time": "003956.00",
            "lat": "4552.65403",
            "NS": "S",
            "lon": "17030.00668",
            "EW": "E",
            "quality": 1,
            "numSV": 12,
            "HDOP": 0.64,
            "alt": 14.2,
            "altUnit": "M",
            "sep": 1.8,
            "sepUnit": "M",
            "diffAge": None,
            "diffStation": None,
        },
    ),
    (
        b"$GNZDA,003956.00,12,04,2019,00,00*7C\r\n",
        "GN",
        "ZDA",
        {"time": "003956.00", "day": 12, "month": 4, "year": 2019, "ltzh": "00", "ltzn": "00"},
    ),
]

EXAMPLES = UBLOX_M8_EXAMPLES + F9P_EXAMPLES


@pytest.mark.parametrize(("sentence", "talker", "name", "fields"), EXAMPLES)
def test_documented_sentence_decodes_to_its_fields(sentence, talker, name, fields):
    assert checksum_is_right(sentence)  # pynmeagps' checksum, independently of ours
    msg = decode(sentence)
    assert (msg.protocol, msg.talker, msg.name) == ("nmea", talker, name)
    assert msg.fields == fields
    assert [type(v) for v in msg.fields.values()] == [type(v) for v in fields.values()]
    assert msg.raw == sentence
    # the builder prints every field the way the receiver did
    assert msg.to_bytes() == sentence
    assert build(talker, name, **fields) == sentence


@pytest.mark.parametrize(("sentence", "talker", "name", "fields"), EXAMPLES)
def test_documented_sentence_agrees_with_pynmeagps(sentence, talker, name, fields):
    theirs = NMEAReader.parse(sentence)
    assert (theirs.talker, theirs.msgID) == (talker, name)
    if name != "UBX":  # pynmeagps names the PUBX fields itself
        assert_same_as_pynmeagps(decode(sentence).fields, theirs)


def test_older_gga_example_without_zero_padding():
    # a variant of the GGA example (older u-blox documents, quoted in public parsers):
    # numSV without its leading zero and diffStation 0, same checksum
    sentence = b"$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,8,1.01,499.6,M,48.0,M,,0*5B\r\n"
    assert checksum_is_right(sentence)
    fields = decode(sentence).fields
    assert (fields["numSV"], fields["diffStation"], fields["diffAge"]) == (8, 0, None)


@pytest.mark.parametrize(
    ("wrong", "field", "value"),
    [
        (b"$GPGSA,A,3,23,29,07,08,09,18,26,28,,,,,1.94,1.18,1.54,1*0D\r\n", "systemId", "1"),
        (
            b"$GPRMC,083559.00,A,4717.11437,N,00833.91522,E,0.004,77.52,091202,,,A,V*57\r\n",
            "navStatus",
            "V",
        ),
    ],
)
def test_quoted_nmea410_examples_carry_the_40_checksum(wrong, field, value):
    # NMEA 4.10 variants of the u-blox examples, as public parsers quote them, append the
    # new field but keep the 4.0 sentence's checksum: they must be dropped.
    assert not checksum_is_right(wrong)
    frames, stats = parse_all(wrong)
    assert frames == [] and stats.dropped[BAD_CHECKSUM] == 1
    content = wrong.decode().strip("$\r\n").split("*")[0]
    fixed = decode(with_checksum(content))
    assert fixed.fields.pop(field) == value
    nmea40 = next(s for s, *_ in UBLOX_M8_EXAMPLES if wrong.startswith(s[:-5]))
    assert fixed.fields == decode(nmea40).fields  # the rest is the 4.0 example


def test_pubx41_built_from_a_field_list():
    assert build("P", "UBX", "41", "1", "0023", "0001", 115200, 0) == (
        b"$PUBX,41,1,0023,0001,115200,0*1C\r\n"
    )
    msg = decode(b"$PUBX,41,1,0023,0001,115200,0*1C\r\n")
    assert msg.identity == "PUBX"
    # pynmeagps has no PUBX,41 definition and names its fields the same way
    assert public_attributes(NMEAReader.parse(msg.to_bytes())) == msg.fields


def test_m8_example_built_from_named_and_positional_values():
    gga = build(
        "GP",
        "GGA",
        time="092725.00",
        lat="4717.11399",
        NS="N",
        lon="00833.91590",
        EW="E",
        quality=1,
        numSV=8,
        HDOP=1.01,
        alt=499.6,
        altUnit="M",
        sep=48.0,
        sepUnit="M",
    )
    assert gga == b"$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B\r\n"
    gll = build("GP", "GLL", "4717.11364", "N", "00833.91565", "E", "092321.00", "A", "A")
    assert gll == b"$GPGLL,4717.11364,N,00833.91565,E,092321.00,A,A*60\r\n"
    # float decimals as the M8 prints them: speed 3, course 2
    vtg = build("GP", "VTG", 77.52, "T", None, "M", 0.004, "N", 0.008, "K", "A")
    assert vtg == b"$GPVTG,77.52,T,,M,0.004,N,0.008,K,A*06\r\n"


# -- the comparison with pynmeagps --------------------------------------------------------


def pynmeagps_kinds(msg_id: str) -> dict[str, str]:
    """pynmeagps' attribute type of every field name of a sentence type (groups numbered)."""
    kinds = {}
    for name, kind in NMEA_PAYLOADS_GET[msg_id].items():
        if isinstance(kind, tuple):
            repeats, group = kind
            for i in range(1, (repeats if isinstance(repeats, int) else 99) + 1):
                for sub, subkind in group.items():
                    kinds[f"{sub}_{i:02d}"] = subkind
        else:
            kinds[name] = kind
    return kinds


def public_attributes(msg) -> dict:
    return {k: v for k, v in vars(msg).items() if not k.startswith("_")}


def assert_same_as_pynmeagps(fields: dict, theirs) -> None:
    expected = public_attributes(theirs)
    assert set(fields) == set(expected)
    kinds = pynmeagps_kinds(theirs.msgID)
    for name, value in fields.items():
        kind, want = kinds[name], expected[name]
        if kind == pyn.LA:
            got = degrees(value, fields["NS"])
        elif kind == pyn.LN:
            got = degrees(value, fields["EW"])
        elif kind == pyn.TM:
            got = parse_time(value)
        elif kind == pyn.DT:
            got = parse_date(value)
        else:
            got = value
        if got is None:
            assert want == "", name
        elif kind in (pyn.LA, pyn.LN):
            assert math.isclose(got, want, rel_tol=0, abs_tol=1e-9), name
        else:
            assert got == want and type(got) is type(want), name


TEXT_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 -.=/;:()+_#"


def random_value(rng: random.Random, kind: str):
    """A value for a pynmeagps attribute of type ``kind``, as its GET constructor takes it."""
    if rng.random() < 0.15:
        return ""
    if kind == pyn.CH:
        return rng.choice("ADEFMNRSVTKP")
    if kind == pyn.ST:
        return "".join(rng.choice(TEXT_ALPHABET) for _ in range(rng.randint(1, 8)))
    if kind == pyn.HX:
        return rng.choice("0123456789ABCDEF")
    if kind == pyn.DE:
        return round(rng.uniform(-999.0, 999.0), 1)
    if kind == pyn.IN:
        return rng.randint(-9, 999) if rng.random() < 0.9 else rng.randint(1000, 99999)
    if kind == pyn.LA:
        return rng.uniform(-89.99, 89.99)
    if kind == pyn.LN:
        return rng.uniform(-179.99, 179.99)
    if kind == pyn.TM:
        return datetime.time(
            rng.randrange(24), rng.randrange(60), rng.randrange(60), rng.randrange(100) * 10_000
        )
    if kind == pyn.DT:  # years where pynmeagps' %y and our 1980-2079 window agree
        return datetime.date(rng.randint(2000, 2068), rng.randint(1, 12), rng.randint(1, 28))
    raise AssertionError(kind)


def random_pynmeagps_message(rng: random.Random, msg_id: str) -> NMEAMessage:
    kwargs = {}
    for name, kind in NMEA_PAYLOADS_GET[msg_id].items():
        if isinstance(kind, tuple):
            repeats, group = kind
            count = repeats if isinstance(repeats, int) else rng.randint(0, 4)
            for i in range(1, count + 1):
                for sub, subkind in group.items():
                    kwargs[f"{sub}_{i:02d}"] = random_value(rng, subkind)
        elif kind not in (pyn.LAD, pyn.LND):  # pynmeagps derives N/S, E/W from the sign
            kwargs[name] = random_value(rng, kind)
    return NMEAMessage(rng.choice(TALKERS), msg_id, GET, **kwargs)


def older_forms(msg_id: str, payload: list[str]) -> list[list[str]]:
    """The payload as the earlier NMEA versions we accept would send it."""
    if msg_id == "GSV":
        return [payload[:-1]]  # without the 4.10 signalId
    return [payload[:count] for count in sorted(LAYOUTS[msg_id]) if count < len(payload)]


@pytest.mark.parametrize("msg_id", sorted(LAYOUTS))
def test_random_sentences_agree_with_pynmeagps(msg_id):
    rng = random.Random(f"nmea-{msg_id}")
    forms = Counter()
    for _ in range(1000):
        original = random_pynmeagps_message(rng, msg_id)
        variants = [original.serialize()]
        for payload in older_forms(msg_id, original.payload):
            older = NMEAMessage(original.talker, msg_id, GET, payload=payload)
            variants.append(older.serialize())
        for raw in variants:
            theirs = NMEAReader.parse(raw)
            ours = decode(raw, max_length=255)  # random values can be longer than the M8's
            assert (ours.talker, ours.name) == (theirs.talker, msg_id)
            assert_same_as_pynmeagps(ours.fields, theirs)
            # and our encoding of those fields reads back the same in pynmeagps
            encoded = build(ours.talker, ours.name, max_length=255, **ours.fields)
            assert public_attributes(NMEAReader.parse(encoded)) == public_attributes(theirs)
            forms[len(theirs.payload)] += 1
    if msg_id == "GSV":
        assert all(forms[3 + 4 * k] and forms[4 + 4 * k] for k in range(5))  # 0..4 satellites
    else:
        assert set(forms) == set(LAYOUTS[msg_id])  # every version was exercised


# -- the real capture ---------------------------------------------------------------------


def pynmeagps_messages(data: bytes) -> list:
    # pynmeagps yields (raw, None) for the header line it cannot parse
    return [msg for _, msg in NMEAReader(io.BytesIO(data)) if msg is not None]


def test_capture_counts_match_pynmeagps():
    frames, stats = parse_all(CAPTURE)
    theirs = pynmeagps_messages(CAPTURE)
    assert len(theirs) == 293
    assert Counter(f.identity for f in frames) == Counter(m.identity for m in theirs)
    assert stats.frames == 293


def test_capture_values_match_pynmeagps():
    frames, _ = parse_all(CAPTURE)
    theirs = pynmeagps_messages(CAPTURE)
    assert [f.identity for f in frames] == [m.identity for m in theirs]
    for ours, msg in zip(frames, theirs, strict=True):
        assert_same_as_pynmeagps(ours.fields, msg)
    gga = [f for f in frames if f.name == "GGA"]
    assert len(gga) == 23


def test_capture_reencodes_byte_for_byte():
    # The builder's digits and decimals are the M8's: every real sentence comes back exactly.
    frames, _ = parse_all(CAPTURE)
    assert [f.to_bytes() for f in frames] == CAPTURE_LINES


def test_capture_comment_header_is_skipped_and_counted():
    frames, stats = parse_all(CAPTURE)
    header = CAPTURE[:FIRST_SENTENCE]
    assert b"$GLGSV  for GLONASS sats" in header
    assert all(b"for G" not in f.raw for f in frames)
    assert b"".join(f.raw for f in frames) == CAPTURE[FIRST_SENTENCE:]
    assert stats.total_dropped_bytes == len(header)
    assert stats.dropped[UNKNOWN_START] == 1  # the "#" lines up to the first "$"
    # "$GLGSV  for GLONASS sats, and " ends at the next "$"; "$GPGSV for GNSS sats" has no *hh
    assert stats.dropped[TRUNCATED] == 1 and stats.dropped[MALFORMED] == 1
    assert accounted(frames, stats)


def gpsd_reports(cls: str) -> list[dict]:
    return [
        json.loads(line)
        for line in GPSD_CHK.splitlines()
        if line.startswith("{") and json.loads(line)["class"] == cls
    ]


def test_capture_against_gpsd_decoded_output():
    frames, _ = parse_all(CAPTURE)
    gga = {f.fields["time"]: f for f in frames if f.name == "GGA"}
    rmc = {f.fields["time"]: f for f in frames if f.name == "RMC"}
    fixes = [r for r in gpsd_reports("TPV") if "altMSL" in r]
    assert len(fixes) >= 20
    for tpv in fixes:
        clock = tpv["time"][11:19].replace(":", "") + ".00"  # gpsd's date is off; time is not
        fix, course = gga[clock], rmc[clock]
        assert parse_time(clock) == datetime.time.fromisoformat(tpv["time"][11:19])
        assert fix.latitude == pytest.approx(tpv["lat"], abs=1e-9)
        assert fix.longitude == pytest.approx(tpv["lon"], abs=1e-9)
        assert fix.fields["alt"] == tpv["altMSL"]
        assert fix.fields["sep"] == tpv["geoidSep"]
        assert knots_to_mps(course.fields["spd"]) == pytest.approx(tpv["speed"], abs=5e-4)
    dops = [r for r in gpsd_reports("SKY") if "pdop" in r and "gdop" not in r]
    gsa = [f for f in frames if f.name == "GSA"]
    assert {(r["pdop"], r["hdop"], r["vdop"]) for r in dops} == {
        (f.fields["PDOP"], f.fields["HDOP"], f.fields["VDOP"]) for f in gsa
    }


# -- framing rules ------------------------------------------------------------------------

GGA = UBLOX_M8_EXAMPLES[0][0]
RMC = UBLOX_M8_EXAMPLES[1][0]


def txt_of_length(length: int, end: bytes = b"\r\n") -> bytes:
    """A GPTXT sentence of exactly ``length`` bytes, checksummed by pynmeagps."""
    prefix = "GPTXT,01,01,02,"
    text = "x" * (length - len(prefix) - 4 - len(end))
    sentence = with_checksum(prefix + text)[:-2] + end
    assert len(sentence) == length
    return sentence


def test_82_characters_accepted_83_oversized():
    longest = txt_of_length(MAX_LENGTH)
    frames, stats = parse_all(longest)
    assert [f.raw for f in frames] == [longest]
    too_long = txt_of_length(MAX_LENGTH + 1)
    frames, stats = parse_all(too_long + GGA)
    assert [f.raw for f in frames] == [GGA]  # the next sentence is recovered
    assert stats.dropped[OVERSIZED] == 1
    assert accounted(frames, stats)
    # a receiver that sends longer sentences: raise the limit
    frames, stats = parse_all(too_long + GGA, max_length=MAX_LENGTH + 1)
    assert [f.raw for f in frames] == [too_long, GGA]
    fields = decode(too_long, max_length=83).fields
    with pytest.raises(ValueError, match="83 characters"):
        build("GP", "TXT", **fields)
    assert build("GP", "TXT", max_length=83, **fields) == too_long


def test_oversized_is_decided_at_the_limit_not_before():
    framer = NmeaFramer()
    line = txt_of_length(MAX_LENGTH + 10)[: MAX_LENGTH - 1]  # no terminator yet
    assert framer.parse(line, 0) == (None, 0, None)
    assert framer.parse(line + b"x", 0) == (None, MAX_LENGTH, OVERSIZED)


def test_bare_lf_terminator_is_accepted():
    lf_only = GGA[:-2] + b"\n"
    frames, stats = parse_all(lf_only + RMC + lf_only)
    gga, rmc = decode(GGA).fields, decode(RMC).fields
    assert [f.fields for f in frames] == [gga, rmc, gga]
    assert frames[0].raw == lf_only and frames[1].raw == RMC
    assert accounted(frames, stats) and stats.total_dropped_bytes == 0
    # the limit counts the bytes as received: 82 with a bare LF is fine, 83 is not
    assert parse_all(txt_of_length(82, b"\n"))[1].frames == 1
    assert parse_all(txt_of_length(83, b"\n"))[1].dropped[OVERSIZED] == 1


def test_cr_alone_is_not_a_terminator():
    cr_only = GGA[:-1]
    frames, stats = parse_all(cr_only + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[MALFORMED] == 1
    assert accounted(frames, stats)


def test_missing_checksum_is_malformed():
    frames, stats = parse_all(b"$GPGLL,4717.11364,N,00833.91565,E,092321.00,A,A\r\n" + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[MALFORMED] == 1


def test_lowercase_hex_accepted_uppercase_emitted():
    lower = GGA.replace(b"*5B", b"*5b")
    msg = decode(lower)
    assert msg.raw == lower and msg.fields == decode(GGA).fields
    assert msg.to_bytes() == GGA


@pytest.mark.parametrize("bad", [b"*5G", b"*5", b"*+5", b"*5B*5B"])
def test_bad_checksum_field_is_malformed(bad):
    frames, stats = parse_all(GGA.replace(b"*5B", bad) + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[MALFORMED] == 1


def test_wrong_checksum_is_dropped():
    frames, stats = parse_all(GGA.replace(b"*5B", b"*5C") + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[BAD_CHECKSUM] == 1 and stats.dropped_bytes[BAD_CHECKSUM] == len(GGA)


def test_new_dollar_truncates_the_earlier_sentence():
    cut = GGA[:30]
    frames, stats = parse_all(cut + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[TRUNCATED] == 1 and stats.dropped_bytes[TRUNCATED] == len(cut)


@pytest.mark.parametrize("byte", [b"\x00", b"\x07", b"\x7f", b"\xb5", b"\xff"])
def test_non_printable_byte_inside_is_malformed(byte):
    broken = GGA[:20] + byte + GGA[20:]
    frames, stats = parse_all(broken + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[MALFORMED] == 1
    assert accounted(frames, stats)


def test_binary_after_dollar_is_rejected_at_once():
    framer = NmeaFramer()
    assert framer.parse(b"$\xb5\x62\x01\x07", 0) == (None, 1, UNKNOWN_START)
    assert framer.parse(b"$gpgga", 0) == (None, 1, UNKNOWN_START)
    assert framer.parse(b"$GP\x01\x02", 0) == (None, 4, MALFORMED)  # decided without an LF
    assert framer.parse(b"$", 0) == (None, 0, None)


def test_sentences_between_binary_data():
    rng = random.Random(7)
    binary = bytes(rng.randrange(256) for _ in range(300)) + b"$\x00$G\x80"
    stream = binary + GGA + binary + RMC + binary
    frames, stats = parse_all(stream)
    assert [f.raw for f in frames] == [GGA, RMC]
    assert accounted(frames, stats)


def test_wrong_field_count_is_bad_length():
    short_gga = with_checksum("GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M")
    frames, stats = parse_all(short_gga + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[BAD_LENGTH] == 1 and stats.dropped_bytes[BAD_LENGTH] == len(short_gga)
    gsv_with_half_a_group = with_checksum("GPGSV,1,1,01,05,10")
    assert parse_all(gsv_with_half_a_group)[1].dropped[BAD_LENGTH] == 1


@pytest.mark.parametrize(
    "content",
    [
        "GPGGA,092725.00,4717.11399,N,00833.91590,E,X,08,1.01,499.6,M,48.0,M,,",
        "GPGSV,1,1,01,05,1.5,100,20",
        "GPVTG,77.52,T,,M,fast,N,0.008,K,A",
        "GPgga,1",
        "GPGGAX,1",
        "G1GGA,1",
        "P,1",
    ],
)
def test_unreadable_content_is_malformed(content):
    frames, stats = parse_all(with_checksum(content) + RMC)
    assert [f.raw for f in frames] == [RMC]
    assert stats.dropped[MALFORMED] == 1


def test_other_sentences_keep_their_fields_as_text():
    gst = b"$GNGST,003956.00,235111,,,,2.3,3.5,4.0*46\r\n"  # ZED-F9P, gpsd test log
    assert checksum_is_right(gst)
    msg = decode(gst)
    assert (msg.talker, msg.name) == ("GN", "GST")
    assert msg.fields == {
        "field_01": "003956.00",
        "field_02": "235111",
        "field_03": None,
        "field_04": None,
        "field_05": None,
        "field_06": "2.3",
        "field_07": "3.5",
        "field_08": "4.0",
    }
    assert msg.to_bytes() == gst
    query = with_checksum("EIGPQ,RMC")
    assert decode(query).fields == {"field_01": "RMC"}


def test_every_prefix_is_incomplete():
    framer = NmeaFramer()
    for sentence in [GGA, RMC, b"$PUBX,41,1,0023,0001,115200,0*1C\r\n", txt_of_length(82)]:
        for k in range(1, len(sentence)):
            assert framer.parse(sentence[:k], 0) == (None, 0, None), sentence[:k]
        frame, end, reason = framer.parse(sentence + b"$GP", 0)
        assert (end, reason, frame.raw) == (len(sentence), None, sentence)


def test_flush_counts_a_cut_sentence_as_truncated():
    parser = NmeaParser()
    assert parser.feed(GGA + RMC[:40]) == [decode(GGA)]
    assert parser.pending == 40
    assert parser.flush() == []
    assert parser.stats.dropped[TRUNCATED] == 1 and parser.stats.dropped_bytes[TRUNCATED] == 40
    assert accounted([decode(GGA)], parser.stats)


def test_framer_checks_its_limit():
    with pytest.raises(ValueError, match="max_length"):
        NmeaFramer(5)


def test_decode_rejects_what_is_not_one_sentence():
    with pytest.raises(ValueError, match="no leading"):
        decode(b"GPGGA")
    with pytest.raises(ValueError, match="bad_checksum"):
        decode(GGA.replace(b"*5B", b"*00"))
    with pytest.raises(ValueError, match="after"):
        decode(GGA + b"x")
    with pytest.raises(ValueError, match="truncated"):
        decode(GGA[:-2])


# -- the message class and the builder ----------------------------------------------------


def test_sentence_class():
    msg = decode(GGA)
    assert not hasattr(msg, "__dict__")
    assert msg.identity == "GPGGA" and msg.protocol == "nmea"
    theirs = NMEAReader.parse(GGA)
    assert msg.latitude == pytest.approx(theirs.lat, abs=1e-9)
    assert msg.longitude == pytest.approx(theirs.lon, abs=1e-9)
    assert decode(UBLOX_M8_EXAMPLES[7][0]).latitude is None  # VTG has no position
    south = decode(F9P_EXAMPLES[0][0])
    assert south.latitude == pytest.approx(-(45 + 52.65403 / 60), abs=1e-12)
    assert msg == decode(GGA) and msg != decode(RMC)
    assert "GGA" in repr(msg)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"quality": 1.5}, "quality"),
        ({"quality": True}, "quality"),
        ({"HDOP": "1,0"}, "HDOP"),
        ({"HDOP": float("inf")}, "HDOP"),
        ({"HDOP": [1]}, "HDOP"),
        ({"lat": 47.28}, "lat"),
        ({"time": "09*27"}, "time"),
        ({"NS": "$"}, "NS"),
        ({"altUnit": "M\r\n"}, "altUnit"),
        ({"sepUnit": "é"}, "sepUnit"),
        ({"speed": 1.0}, "speed"),
        ({"HDOP": "   "}, "HDOP"),
        ({"numSV": "1.0"}, "numSV"),
    ],
)
def test_build_rejects_a_value_naming_the_field(fields, named):
    with pytest.raises(ValueError, match=named):
        build("GP", "GGA", **fields)


def test_build_rejects_bad_addresses_and_shapes():
    for talker, name in [("gp", "GGA"), ("G", "GGA"), ("GP", "GG"), ("P", "U"), (1, "GGA")]:
        with pytest.raises(ValueError):
            build(talker, name)
    with pytest.raises(ValueError, match="either"):
        build("GP", "GLL", "4717.11364", lat="4717.11364")
    with pytest.raises(ValueError, match="values"):
        build("GP", "GLL", "1", "2")
    with pytest.raises(ValueError, match="field_01"):
        build("P", "UBX", msgId="41")
    with pytest.raises(ValueError, match="field_02"):
        build("P", "UBX", field_01="41", field_02=float("nan"))
    with pytest.raises(ValueError, match="svid_05"):
        build("GP", "GSV", numMsg=1, svid_01=1, svid_05=1)  # no fifth group in a GSV


def test_build_fills_missing_fields_and_picks_the_shortest_version():
    rmc = decode(build("GN", "RMC", time="083559.00", status="V"))
    assert rmc.fields["status"] == "V" and "posMode" not in rmc.fields  # NMEA 2.2 form
    rmc = decode(build("GN", "RMC", time="083559.00", posMode="N"))
    assert rmc.fields["lat"] is None and "navStatus" not in rmc.fields  # the M8's form
    rmc = decode(build("GN", "RMC", navStatus="V"))
    assert len(rmc.fields) == 13
    gsv = decode(build("GP", "GSV", numMsg=1, msgNum=1, numSV=2, svid_02=7, signalID="1"))
    assert gsv.fields["svid_01"] is None and gsv.fields["svid_02"] == 7
    assert gsv.fields["signalID"] == "1"
    pubx = decode(build("P", "UBX", field_01="00", field_03="x"))
    assert pubx.fields == {"field_01": "00", "field_02": None, "field_03": "x"}


# -- helpers ------------------------------------------------------------------------------


def test_degrees_against_pynmeagps():
    rng = random.Random(3)
    for _ in range(1000):
        text = f"{rng.randint(0, 89):02d}{rng.uniform(0, 59.99999):08.5f}"
        assert degrees(text, "N") == pytest.approx(dmm2ddd(text), abs=1e-9)
        assert degrees(text, "S") == pytest.approx(-dmm2ddd(text), abs=1e-9)
    assert degrees("", "N") is None and degrees(None, None) is None
    for text, hemisphere in [("4717.11399", "X"), ("4717.11399", None), ("47x7.1", "N")]:
        with pytest.raises(ValueError):
            degrees(text, hemisphere)
    for text, hemisphere in [("4760.00000", "N"), ("9100.00000", "S"), ("18100.0", "E")]:
        with pytest.raises(ValueError, match="range"):
            degrees(text, hemisphere)


def test_format_lat_lon_against_pynmeagps():
    rng = random.Random(4)
    for _ in range(1000):
        lat, lon = rng.uniform(-89.9, 89.9), rng.uniform(-179.9, 179.9)
        assert format_lat(lat) == (ddd2dmm(lat, pyn.LA), "S" if lat < 0 else "N")
        assert format_lon(lon) == (ddd2dmm(lon, pyn.LN), "W" if lon < 0 else "E")
        text, hemisphere = format_lat(lat)
        assert degrees(text, hemisphere) == pytest.approx(lat, abs=0.5e-5 / 60 + 1e-12)
    # minutes that round up to 60 carry into the degrees
    assert format_lat(47.9999999999) == ("4800.00000", "N")
    assert format_lon(-8.0, decimals=0) == ("00800", "W")
    for bad in (91.0, float("nan"), "47", True):
        with pytest.raises(ValueError):
            format_lat(bad)


def test_time_helpers():
    rng = random.Random(5)
    for _ in range(1000):
        text = f"{rng.randrange(24):02d}{rng.randrange(60):02d}{rng.randrange(60):02d}"
        text += f".{rng.randrange(100):02d}"
        assert parse_time(text) == time2utc(text)
        assert format_time(parse_time(text)) == text
        assert format_time(time_of_day_us(text)) == text
    assert time_of_day_us("092725.00") == (9 * 3600 + 27 * 60 + 25) * 1_000_000
    assert time_of_day_us("092725.5") == (9 * 3600 + 27 * 60 + 25) * 1_000_000 + 500_000
    assert time_of_day_us("092725") == time_of_day_us("092725.00")
    assert time_of_day_us("235960.00") == 86_400_000_000  # a leap second
    assert format_time(86_400_250_000) == "235960.25"
    assert format_time(datetime.time(23, 59, 59, 999_999)) == "235959.99"  # cut, not rounded
    assert format_time(datetime.time(1, 2, 3), decimals=0) == "010203"
    with pytest.raises(ValueError, match="leap"):
        parse_time("235960.00")
    for bad in ("2400.00", "240000.00", "126000", "12:00:00", "1200000.0"):
        with pytest.raises(ValueError):
            time_of_day_us(bad)
    assert parse_time("") is None and time_of_day_us(None) is None
    with pytest.raises(ValueError):
        format_time(-1)


def test_date_helpers():
    rng = random.Random(6)
    for _ in range(500):
        day = datetime.date(2000, 1, 1) + datetime.timedelta(days=rng.randrange(69 * 365))
        text = format_date(day)
        assert parse_date(text) == date2utc(text) == day
    assert parse_date("010180") == datetime.date(1980, 1, 1)
    assert parse_date("311279") == datetime.date(2079, 12, 31)
    assert parse_date(None) is None
    for bad in ("310299", "1802", "18031x"):
        with pytest.raises(ValueError):
            parse_date(bad)
    with pytest.raises(ValueError):
        format_date(datetime.date(1979, 12, 31))


def test_speed_helpers():
    assert knots_to_mps(1.0) == pytest.approx(0.514444, abs=1e-6)
    assert kmh_to_mps(0.216) == pytest.approx(0.06, abs=1e-9)
    assert knots_to_mps(None) is None and kmh_to_mps(None) is None
    # VTG carries the same speed in knots and km/h
    vtg = decode(b"$GNVTG,,T,,M,0.117,N,0.216,K,A*3F\r\n").fields
    assert knots_to_mps(vtg["sogn"]) == pytest.approx(kmh_to_mps(vtg["sogk"]), abs=5e-4)


# -- properties ---------------------------------------------------------------------------

_TEXT = st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters=",*$"),
    min_size=1,
    max_size=6,
)


@st.composite
def sentences(draw):
    name = draw(st.sampled_from(sorted(LAYOUTS)))
    layout = LAYOUTS[name][draw(st.sampled_from(sorted(LAYOUTS[name])))]
    fields = {}
    for field, kind, digits in layout:
        if draw(st.integers(0, 5)) == 0:
            fields[field] = None
        elif kind == "s":
            fields[field] = draw(_TEXT)
        elif kind == "i":
            fields[field] = draw(st.integers(-99, 99_999))
        else:
            fields[field] = draw(st.integers(-(10**7), 10**7)) / 10**digits
    return draw(st.sampled_from(TALKERS)), name, fields


@settings(max_examples=300, deadline=None)
@given(sentences())
def test_encode_decode_identity(sentence):
    talker, name, fields = sentence
    raw = build(talker, name, max_length=255, **fields)
    msg = decode(raw, max_length=255)
    assert (msg.talker, msg.name, msg.fields) == (talker, name, fields)
    assert msg.to_bytes(max_length=255) == raw


JUNK = b"#comment\r\n\xb5\x62\x01\x07$\x00$GPGGA,12*" + txt_of_length(90) + b"$$\r\n"
STREAM = CAPTURE + JUNK + b"".join(CAPTURE_LINES[:20]) + GGA[:-2] + b"\n" + RMC[:33]


def feed_in_chunks(data: bytes, cuts: list[int]):
    parser = NmeaParser()
    frames, last = [], 0
    for cut in sorted(cuts):
        frames += parser.feed(data[last:cut])
        last = cut
    frames += parser.feed(data[last:])
    pending = parser.pending
    frames += parser.flush()
    return frames, parser.stats, pending


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, len(STREAM)), max_size=40))
def test_chunking_changes_nothing(cuts):
    whole, whole_stats = parse_all(STREAM)
    frames, stats, _ = feed_in_chunks(STREAM, cuts)
    assert frames == whole
    assert stats.as_dict() == whole_stats.as_dict()


def test_chunking_byte_by_byte():
    whole, whole_stats = parse_all(STREAM)
    frames, stats, _ = feed_in_chunks(STREAM, list(range(len(STREAM))))
    assert frames == whole and stats.as_dict() == whole_stats.as_dict()
    assert len(whole) == 293 + 20 + 1 and accounted(whole, whole_stats)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, len(UNIQUE_LINES) - 1),
            st.integers(0, 200),
            st.integers(0, 255),
            st.integers(0, 2),
        ),
        min_size=1,
        max_size=8,
    )
)
def test_corruption_loses_only_the_sentences_it_touched(corruptions):
    lines = list(UNIQUE_LINES)
    touched = set()
    for index, offset, value, action in corruptions:
        line = bytearray(lines[index])
        at = offset % len(line)
        if action == 0:
            line[at] = value
        elif action == 1:
            line.insert(at, value)
        else:
            del line[at]
        if bytes(line) != UNIQUE_LINES[index]:
            touched.add(index)
        lines[index] = bytes(line)
    stream = b"".join(lines)
    frames, stats = parse_all(stream)
    # The 8-bit XOR lets a corrupted sentence through when two changes cancel out (or by
    # the 1-in-256 chance of a random one): a forged sentence is the checksum's limit, not
    # the parser's, so examples that produce one are set aside.
    assume(all(f.raw.rstrip(b"\r\n") in GENUINE for f in frames))
    intact = [UNIQUE_LINES[i] for i in range(len(lines)) if i not in touched]
    got = iter(f.raw for f in frames)
    assert all(line in got for line in intact)  # every untouched sentence, in order
    assert len(frames) - len(intact) <= len(touched)
    assert accounted(frames, stats)


def mutate(rng: random.Random, data: bytes) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        at = rng.randrange(len(data) + 1)
        action = rng.randrange(4)
        value = rng.choice(b"$*,\r\n\x00\xb5.0A") if rng.random() < 0.5 else rng.randrange(256)
        if action == 0 and at < len(data):
            data[at] = value
        elif action == 1:
            data.insert(at, value)
        elif action == 2 and at < len(data):
            del data[at]
        else:
            data = data[:at]
    return bytes(data)


def test_100000_random_and_mutated_inputs():
    rng = random.Random(20240614)
    alphabet = b"$GPNAVTXRMC,*.-0123456789ABCDEF\r\n\x00\xb5 "
    parser = NmeaParser()
    frames_total = 0
    raw_total = 0
    for i in range(100_000):
        kind = i % 4
        if kind == 0:
            data = bytes(rng.choice(alphabet) for _ in range(rng.randint(0, 90)))
        elif kind == 1:
            data = mutate(rng, rng.choice([*CAPTURE_LINES, GGA, RMC]))
        elif kind == 2:
            data = b"$" + bytes(rng.randrange(256) for _ in range(rng.randint(0, 40)))
        else:
            data = rng.choice(CAPTURE_LINES) + mutate(rng, rng.choice(CAPTURE_LINES))
        with contextlib.suppress(ValueError):
            decode(data)
        cut = rng.randint(0, len(data))
        out = parser.feed(data[:cut]) + parser.feed(data[cut:])
        frames_total += len(out)
        raw_total += sum(len(f.raw) for f in out)
        if i % 10_000 == 0:
            stats = parser.stats
            assert raw_total + stats.total_dropped_bytes + parser.pending == stats.bytes_in
    out = parser.flush()
    raw_total += sum(len(f.raw) for f in out)
    stats = parser.stats
    assert parser.pending == 0
    assert raw_total + stats.total_dropped_bytes == stats.bytes_in
    assert frames_total > 10_000  # the intact sentences got through


def test_random_builder_inputs_raise_only_valueerror():
    rng = random.Random(99)
    values = [
        None,
        "",
        "A",
        "a,b",
        "x*",
        "$",
        "\x01",
        "é",
        0,
        -1,
        10**12,
        1.5,
        -0.0,
        float("nan"),
        float("inf"),
        True,
        b"A",
        [1],
        {},
        "   ",
        "0" * 90,
    ]
    names = [*sorted(LAYOUTS), "GST", "UBX"]
    built = 0
    for _ in range(5000):
        name = rng.choice(names)
        talker = "P" if name == "UBX" else rng.choice((*TALKERS, "gp", "P1"))
        if name in LAYOUTS and rng.random() < 0.8:
            keys = nmea.SENTENCE_FIELDS[name]
        else:
            keys = [f"field_{i:02d}" for i in range(1, 6)] + ["bogus"]
        chosen = rng.sample(list(keys), rng.randint(0, min(5, len(keys))))
        fields = {k: rng.choice(values) for k in chosen}
        try:
            raw = build(talker, name, **fields)
        except ValueError:
            continue
        assert isinstance(decode(raw), NmeaSentence)  # whatever it builds, it reads back
        built += 1
    assert built > 500


def test_layout_table_matches_pynmeagps_names():
    for name, layouts in LAYOUTS.items():
        kinds = pynmeagps_kinds(name)
        for layout in layouts.values():
            for field, kind, _ in layout:
                theirs = kinds[field]
                expected = {"i": (pyn.IN,), "f": (pyn.DE,)}.get(kind)
                assert expected is None or theirs in expected, (name, field)
                if kind == "s":
                    assert theirs not in (pyn.IN, pyn.DE), (name, field)
    assert set(LAYOUTS) == {"GGA", "GLL", "GNS", "GSA", "GSV", "RMC", "TXT", "VTG", "ZDA"}


# -- integer readings (the firmware's framer: numbers=False) --------------------------------


@settings(max_examples=300, deadline=None)
@given(
    st.integers(-(10**9), 10**9),
    st.integers(0, 9),
    st.integers(0, 9),
)
def test_scaled_reads_a_decimal_as_decimal_rounding_would(mantissa, decimals, places):
    text = f"{Decimal(mantissa).scaleb(-decimals):f}"
    exact = Decimal(text).scaleb(places).quantize(Decimal(1), rounding=ROUND_HALF_UP)
    assert nmea.scaled(text, places) == int(exact)


@pytest.mark.parametrize("text", ["nan", "inf", "1e3", "1_0", " 1", "1 ", "+", ".", "--1", "1.2.3"])
def test_scaled_refuses_what_is_not_an_nmea_number(text):
    with pytest.raises(ValueError, match="not an NMEA number"):
        nmea.scaled(text, 2)
    assert nmea.scaled("", 2) is None and nmea.scaled(None, 2) is None
    assert nmea.scaled("+8", 0) == 8 and nmea.scaled("-.5", 0) == -1 and nmea.scaled("7.", 1) == 70


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 179), st.integers(0, 59_99999), st.sampled_from("NSEW"))
def test_angle_e7_is_degrees_in_integers(whole, minutes_e5, hemisphere):
    if hemisphere in "NS":
        whole %= 90
    width = 2 if hemisphere in "NS" else 3
    text = f"{whole:0{width}d}{minutes_e5 // 100000:02d}.{minutes_e5 % 100000:05d}"
    assert nmea.angle_e7(text, hemisphere) == round(nmea.degrees(text, hemisphere) * 1e7)


def test_the_text_framer_keeps_every_number_as_text():
    data = nmea.build("GN", "GGA", time="092725.00", lat="4717.11399", NS="N",
                      lon="00833.91590", EW="E", quality=1, numSV=8, HDOP=1.01, alt=499.6,
                      sep=48.0)  # fmt: skip
    typed, text = nmea.decode(data), nmea.decode(data, numbers=False)
    assert typed.fields["alt"] == 499.6 and text.fields["alt"] == "499.6"
    assert text.fields["numSV"] == "08" and text.fields["HDOP"] == "1.01"
    assert not any(isinstance(v, float) for v in text.fields.values())
    assert [m.fields for m in nmea.NmeaParser(numbers=False).feed(data)] == [text.fields]
    assert nmea.scaled(text.fields["alt"], 3) == 499_600
