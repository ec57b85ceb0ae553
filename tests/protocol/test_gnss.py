"""protocol.gnss: the mixed UBX + NMEA stream of a NEO-M8 UART."""

import io
import random
from pathlib import Path

from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pyubx2 import NMEA_PROTOCOL, UBX_PROTOCOL, UBXReader

from protocol import nmea, ubx
from protocol.gnss import GnssParser
from protocol.stream import BAD_CHECKSUM

DATA = Path(__file__).resolve().parents[1] / "data"


def oracle(data: bytes):
    """(protocol, identity, message) in stream order, as pyubx2 (NMEA via pynmeagps) reads it."""
    reader = UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL | NMEA_PROTOCOL, quitonerror=0)
    return [
        ("ubx" if raw[:2] == b"\xb5\x62" else "nmea", msg.identity, msg)
        for raw, msg in reader
        if msg is not None
    ]


def ours(data: bytes):
    return GnssParser().parse_all(data)


def identity(msg):
    return msg.talker + msg.name if msg.protocol == "nmea" else msg.name


def test_mixed_capture_matches_pyubx2_in_order_and_value():
    data = (DATA / "pygpsdata-MIXED3.log").read_bytes()
    theirs, mine = oracle(data), ours(data)
    assert [(p, i) for p, i, _ in theirs] == [(m.protocol, identity(m)) for m in mine]
    assert [i for _, i, _ in theirs] == ["NAV-PVT", "GPGGA", "GPGSA"] * 2 + ["NAV-PVT"]
    for (_, name, ref), msg in zip(theirs, mine, strict=True):
        if name == "NAV-PVT":
            assert msg.fields["numSV"] == ref.numSV == 7
            assert msg.fields["lat"] == round(ref.lat * 1e7)
            assert msg.fields["lon"] == round(ref.lon * 1e7)
            assert msg.fields["hMSL"] == ref.hMSL
        elif name == "GPGGA":
            assert abs(msg.latitude - ref.lat) < 1e-9 and abs(msg.longitude - ref.lon) < 1e-9
            assert msg.fields["alt"] == ref.alt and msg.fields["numSV"] == ref.numSV


def test_corrupted_capture_drops_only_the_bad_frame():
    data = (DATA / "pygpsdata-MIXED3BADCK.log").read_bytes()
    parser = GnssParser()
    mine = parser.parse_all(data)
    assert (
        [(m.protocol, identity(m)) for m in mine]
        == [(p, i) for p, i, _ in oracle(data)]
        == [("ubx", "NAV-PVT"), ("nmea", "GPGGA"), ("nmea", "GPGSA"), ("nmea", "GPGGA")]
    )
    assert parser.stats.dropped[BAD_CHECKSUM] == 1
    assert sum(len(m.raw) for m in mine) + parser.stats.total_dropped_bytes == len(data)


# -- generated mixed streams ------------------------------------------------------------------

SENTENCES = [
    b"$GNGGA,171926.00,4404.14063,N,12118.85478,W,1,12,0.91,1147.2,M,-21.3,M,,*44\r\n",
    b"$GNRMC,171926.00,A,4404.14063,N,12118.85478,W,0.117,,180315,,,A*76\r\n",
    b"$GNVTG,,T,,M,0.117,N,0.216,K,A*3F\r\n",
]


def random_frame(rnd: random.Random) -> bytes:
    kind = rnd.randrange(4)
    if kind == 0:
        return rnd.choice(SENTENCES)
    if kind == 1:
        # A NAV-PVT whose binary payload is full of '$' and '\n' bytes, to tempt the NMEA framer.
        return ubx.encode(
            "NAV-PVT",
            iTOW=rnd.getrandbits(32),
            lat=0x24242424,
            lon=0x0A0D0A24,
            height=rnd.randint(-(2**31), 2**31 - 1),
            numSV=rnd.randrange(40),
        )
    if kind == 2:
        return ubx.cfg_rate(rnd.randint(25, 10_000))
    return nmea.build("GN", "GGA", time="120000.00", numSV=rnd.randrange(13), HDOP=1.25)


@settings(max_examples=150, deadline=None)
@given(st.randoms(use_true_random=False), st.lists(st.integers(1, 64), max_size=40))
def test_interleaved_frames_come_out_in_order_whatever_the_chunking(rnd, cuts):
    frames = [random_frame(rnd) for _ in range(rnd.randint(1, 25))]
    stream = b"".join(frames)
    whole = GnssParser()
    assert [m.raw for m in whole.parse_all(stream)] == frames
    chunked, out, pos = GnssParser(), [], 0
    for n in cuts:
        out += chunked.feed(stream[pos : pos + n])
        pos += n
    out += chunked.feed(stream[pos:]) + chunked.flush()
    assert [m.raw for m in out] == frames
    assert chunked.stats.as_dict() == whole.stats.as_dict()


@settings(max_examples=150, deadline=None)
@given(st.randoms(use_true_random=False))
def test_corruption_loses_only_touched_frames(rnd):
    frames = [random_frame(rnd) for _ in range(rnd.randint(2, 20))]
    starts = [sum(map(len, frames[:k])) for k in range(len(frames) + 1)]
    stream = bytearray(b"".join(frames))
    touched = set()
    for _ in range(rnd.randint(1, 4)):
        i = rnd.randrange(len(stream))
        stream[i] ^= rnd.randint(1, 255)
        touched |= {k for k in range(len(frames)) if starts[k] <= i < starts[k + 1]}
    parser = GnssParser()
    got = [m.raw for m in parser.parse_all(bytes(stream))]
    assume(all(raw in frames for raw in got))  # else a checksum was fooled (NMEA's is 8 bits)
    for k, frame in enumerate(frames):
        if k not in touched:
            assert frame in got
    assert sum(map(len, got)) + parser.stats.total_dropped_bytes == len(stream)


def test_random_and_mutated_inputs_never_raise():
    rnd = random.Random(11)
    seeds = [random_frame(rnd) for _ in range(50)]
    parser = GnssParser()
    fed = accepted = 0
    for _ in range(100_000):
        if rnd.random() < 0.5:
            data = bytearray(rnd.choice(seeds))
            for _ in range(rnd.randint(1, 3)):
                data[rnd.randrange(len(data))] = rnd.getrandbits(8)
            data = bytes(data[: rnd.randint(0, len(data))])
        else:
            data = rnd.randbytes(rnd.randrange(24))
        accepted += sum(len(m.raw) for m in parser.feed(data))
        fed += len(data)
    accepted += sum(len(m.raw) for m in parser.flush())
    assert accepted + parser.stats.total_dropped_bytes == fed
