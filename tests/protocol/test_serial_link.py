"""USB serial link framing: COBS, CRC-16, frame round trips, and the stream parser."""

from __future__ import annotations

import random

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import serial_link as sl
from protocol.crc import crc16_ccitt
from protocol.espnow import BROADCAST_MAC, ESP_ERR_ESPNOW_NOT_FOUND
from protocol.serial_link import (
    Log,
    RadioRx,
    RadioTx,
    RelayStatus,
    SerialFrameError,
    SerialLinkParser,
    SetChannel,
    StatusRequest,
    TxStatus,
    decode_frame,
)
from protocol.stream import BAD_CHECKSUM, MALFORMED, OVERSIZED, TRUNCATED, UNKNOWN_START

MAC_A = bytes.fromhex("246f28010203")
MAC_B = bytes.fromhex("246f28aabbcc")


# Examples from Cheshire & Baker's COBS paper as tabulated on Wikipedia ("Consistent Overhead
# Byte Stuffing", Encoding examples); the trailing 0x00 delimiter is not part of them.
COBS_VECTORS = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("plain", "encoded"), COBS_VECTORS)
def test_cobs_known_vectors(plain, encoded):
    assert cobs.encode(plain) == encoded
    assert cobs.decode(encoded) == plain


def test_frame_bytes_written_out():
    """TX_STATUS handle 1, TX_SEND_ERROR, ESP_ERR_ESPNOW_NOT_FOUND (0x3069), by hand."""
    content = bytes([0x82, 0x01, 0x00, 0x02, 0x69, 0x30, 0x00, 0x00])
    crc = crc16_ccitt(content)
    crc_bytes = crc.to_bytes(2, "big")
    assert 0 not in crc_bytes  # the COBS groups below assume it
    # groups between zeros: [82 01] [02 69 30] [] [crc crc]
    expected = bytes([0x03, 0x82, 0x01, 0x04, 0x02, 0x69, 0x30, 0x01, 0x03]) + crc_bytes + b"\x00"
    frame = TxStatus(handle=1, status=sl.TX_SEND_ERROR, esp_err=ESP_ERR_ESPNOW_NOT_FOUND)
    assert frame.body() == content + crc_bytes
    assert frame.to_bytes() == expected
    assert decode_frame(expected) == frame
    assert SerialLinkParser().feed(expected) == [frame]
    # the big-endian CRC makes the CRC of the whole decoded frame zero
    assert crc16_ccitt(content + crc_bytes) == 0


def test_status_request_written_out():
    crc = crc16_ccitt(b"\x02").to_bytes(2, "big")
    assert StatusRequest().to_bytes() == cobs.encode(b"\x02" + crc) + b"\x00"


def _sealed(content: bytes) -> bytes:
    return cobs.encode(content + crc16_ccitt(content).to_bytes(2, "big")) + b"\x00"


def _bad_crc() -> bytes:
    body = bytearray(RadioTx(handle=7, dest_mac=MAC_A, data=b"fleet packet").body())
    body[5] ^= 0x20
    return cobs.encode(bytes(body)) + b"\x00"


@pytest.mark.parametrize(
    ("wire", "reason"),
    [
        (_bad_crc(), BAD_CHECKSUM),
        (b"\x05\x11\x00", MALFORMED),  # COBS: the code byte promises more bytes than there are
        (cobs.encode(b"\x83\x01") + b"\x00", MALFORMED),  # 2 bytes: too short for type + CRC
        (_sealed(b"\x7f"), MALFORMED),  # unknown type
        (_sealed(b"\x02\x00"), MALFORMED),  # STATUS_REQUEST with a content byte
        (_sealed(b"\x03\x0f"), MALFORMED),  # SET_CHANNEL 15
        (_sealed(b"\x01\x00\x00" + BROADCAST_MAC), MALFORMED),  # RADIO_TX without data
        (_sealed(b"\x84\x02\xff\xfe"), MALFORMED),  # LOG text not UTF-8
        (_sealed(b"\x84\x07hi"), MALFORMED),  # LOG level 7
    ],
)
def test_rejected_frames(wire, reason):
    with pytest.raises(SerialFrameError) as info:
        decode_frame(wire)
    assert info.value.reason == reason
    parser = SerialLinkParser()
    assert parser.feed(wire) == []
    assert parser.stats.dropped[reason] == 1 and parser.stats.dropped_bytes[reason] == len(wire)


# -- frames ---------------------------------------------------------------------------------

mac = st.binary(min_size=6, max_size=6)
unicast_or_broadcast = mac.map(lambda m: bytes([m[0] & 0xFE]) + m[1:]) | st.just(BROADCAST_MAC)
u32 = st.integers(0, 2**32 - 1)
frames = st.one_of(
    st.builds(
        RadioTx,
        handle=st.integers(0, 0xFFFF),
        dest_mac=unicast_or_broadcast,
        data=st.binary(min_size=1, max_size=sl.MAX_RADIO_DATA),
    ),
    st.builds(StatusRequest),
    st.builds(SetChannel, channel=st.integers(1, 14)),
    st.builds(
        RadioRx,
        src_mac=mac,
        dst_mac=mac,
        rssi_dbm=st.integers(-128, 127),
        rx_time_us=u32,
        data=st.binary(max_size=sl.MAX_RADIO_DATA),
    ),
    st.builds(
        TxStatus,
        handle=st.integers(0, 0xFFFF),
        status=st.integers(0, 255),
        esp_err=st.integers(-(2**31), 2**31 - 1),
    ),
    st.builds(
        RelayStatus,
        link_version=st.integers(0, 1),
        fw_major=st.integers(0, 255),
        fw_minor=st.integers(0, 255),
        fw_patch=st.integers(0, 255),
        mac=mac,
        channel=st.integers(0, 14),
        espnow_version=st.integers(1, 2),
        peer_count=st.integers(0, 20),
        flags=st.integers(0, 255),
        uptime_ms=u32,
        rx_packets=u32,
        tx_packets=u32,
        tx_failures=u32,
        serial_errors=u32,
    ),
    st.builds(
        Log,
        level=st.integers(0, 3),
        text=st.text(max_size=50).filter(lambda t: len(t.encode()) <= sl.MAX_LOG_TEXT),
    ),
)


@settings(max_examples=300, deadline=None)
@given(frame=frames)
def test_round_trip(frame):
    wire = frame.to_bytes()
    assert wire.endswith(b"\x00") and wire.count(0) == 1
    assert len(wire) - 1 <= sl.MAX_ENCODED_LEN
    body = cobs.decode(wire[:-1])
    assert body[0] == frame.TYPE
    assert int.from_bytes(body[-2:], "big") == crc16_ccitt(body[:-2])
    decoded = decode_frame(wire)
    assert decoded == frame and decoded.fields == frame.fields
    assert decoded.raw == wire
    parsed = SerialLinkParser().parse_all(wire)
    assert parsed == [frame]


def test_radio_rx_layout():
    frame = RadioRx(src_mac=MAC_A, dst_mac=BROADCAST_MAC, rssi_dbm=-67, rx_time_us=0x01020304,
                    data=b"\xaa\xbb")  # fmt: skip
    content = bytes([0x81]) + MAC_A + BROADCAST_MAC + bytes([0xBD, 4, 3, 2, 1, 0xAA, 0xBB])
    assert frame.body() == content + crc16_ccitt(content).to_bytes(2, "big")


def test_relay_status_layout_and_extension():
    fields = dict(
        link_version=1, fw_major=0, fw_minor=2, fw_patch=5, mac=MAC_B, channel=6,
        espnow_version=1, peer_count=4, flags=sl.RELAY_STATUS_BOOT, uptime_ms=1500,
        rx_packets=10, tx_packets=11, tx_failures=1, serial_errors=0,
    )  # fmt: skip
    frame = RelayStatus(**fields)
    content = (
        bytes([0x83, 1, 0, 2, 5]) + MAC_B + bytes([6, 1, 4, 1])
        + (1500).to_bytes(4, "little") + (10).to_bytes(4, "little")
        + (11).to_bytes(4, "little") + (1).to_bytes(4, "little") + bytes(4)
    )  # fmt: skip
    assert frame.body()[:-2] == content
    with pytest.raises(ValueError, match="extension"):
        RelayStatus(**fields, extension=b"\x01")
    newer = RelayStatus(**{**fields, "link_version": 2}, extension=b"\x01\x02")
    assert decode_frame(newer.to_bytes()).extension == b"\x01\x02"
    # a current-version status with extra bytes is malformed
    with pytest.raises(SerialFrameError):
        decode_frame(_sealed(content + b"\x01"))


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (RadioTx, {"handle": 70000, "dest_mac": MAC_A, "data": b"x"}, "handle"),
        (RadioTx, {"handle": 1, "dest_mac": MAC_A[:5], "data": b"x"}, "dest_mac"),
        (RadioTx, {"handle": 1, "dest_mac": bytes.fromhex("01005e000001"), "data": b"x"},
         "dest_mac"),
        (RadioTx, {"handle": 1, "dest_mac": MAC_A, "data": b""}, "data"),
        (RadioTx, {"handle": 1, "dest_mac": MAC_A, "data": bytes(1471)}, "data"),
        (RadioRx, {"src_mac": MAC_A, "dst_mac": MAC_B, "rssi_dbm": -129, "rx_time_us": 0},
         "rssi_dbm"),
        (TxStatus, {"handle": 1, "status": 256, "esp_err": 0}, "status"),
        (SetChannel, {"channel": 0}, "channel"),
        (Log, {"level": 0, "text": "é" * 101}, "text"),
        (Log, {"level": 4, "text": ""}, "level"),
        (StatusRequest, {"handle": 1}, "handle"),
    ],
)  # fmt: skip
def test_constructors_reject_bad_fields(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


# -- the stream parser -------------------------------------------------------------------


def _stream(rng: random.Random, n: int) -> tuple[bytes, list]:
    out = bytearray()
    sent = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            frame = RadioRx(
                src_mac=MAC_A,
                dst_mac=MAC_B,
                rssi_dbm=-rng.randrange(30, 90),
                rx_time_us=rng.randrange(2**32),
                data=rng.randbytes(rng.randrange(90)),
            )
        elif kind == 1:
            frame = TxStatus(handle=i, status=rng.randrange(5), esp_err=0)
        elif kind == 2:
            frame = RadioTx(handle=i, dest_mac=BROADCAST_MAC, data=rng.randbytes(40) + bytes(5))
        else:
            frame = Log(level=2, text=f"frame {i}")
        sent.append(frame)
        out += frame.to_bytes()
    return bytes(out), sent


def _accounted(parser: SerialLinkParser, frames: list) -> bool:
    used = sum(len(f.raw) for f in frames)
    return used + parser.stats.total_dropped_bytes + parser.pending == parser.stats.bytes_in


def test_stream_of_frames():
    data, sent = _stream(random.Random(7), 200)
    parser = SerialLinkParser()
    got = parser.feed(data)
    assert got == sent
    assert parser.stats.frames == 200 and parser.stats.total_dropped_bytes == 0
    assert _accounted(parser, got)
    chunks = (data[i : i + 100] for i in range(0, len(data), 100))
    assert list(SerialLinkParser().iter_chunks(chunks)) == sent


def test_chunking_independence():
    rng = random.Random(8)
    data, _ = _stream(rng, 120)
    noisy = bytearray(data)
    for _ in range(40):  # corrupt some bytes, insert zeros and junk runs
        noisy[rng.randrange(len(noisy))] = rng.randrange(256)
    noisy[500:500] = b"\x00\x00\x00" + rng.randbytes(30)
    noisy[900:900] = rng.randbytes(2000).replace(b"\x00", b"\x01")  # oversized run
    noisy = bytes(noisy) + b"\x41\x42"  # ends inside a frame
    reference = SerialLinkParser()
    expected = reference.parse_all(noisy)
    assert len(expected) > 50
    for trial in range(60):
        parser = SerialLinkParser()
        got = []
        pos = 0
        while pos < len(noisy):
            step = rng.choice([1, 2, 3, 7, 64, 255, 1000, 4000]) if trial else 1
            got += parser.feed(noisy[pos : pos + step])
            pos += step
            assert _accounted(parser, got)
        got += parser.flush()
        assert got == expected
        assert [f.raw for f in got] == [f.raw for f in expected]
        assert parser.stats.as_dict() == reference.stats.as_dict()
        assert _accounted(parser, got)


def test_corruption_recovery():
    a = TxStatus(handle=1, status=0, esp_err=0)
    b = RadioTx(handle=2, dest_mac=MAC_A, data=b"payload")
    c = Log(level=1, text="after")
    wire_b = bytearray(b.to_bytes())
    wire_b[4] ^= 0xFF  # corrupt the middle frame
    parser = SerialLinkParser()
    got = parser.feed(a.to_bytes() + bytes(wire_b) + c.to_bytes())
    assert got == [a, c]
    assert parser.stats.dropped[BAD_CHECKSUM] + parser.stats.dropped[MALFORMED] == 1
    # a zero inside a frame splits it: both halves are dropped, the next frame survives
    wire_b = bytearray(b.to_bytes())
    wire_b[6] = 0
    parser = SerialLinkParser()
    assert parser.feed(a.to_bytes() + bytes(wire_b) + c.to_bytes()) == [a, c]
    assert parser.stats.total_dropped_bytes == len(wire_b)
    # junk before a frame without a delimiter corrupts that frame only
    parser = SerialLinkParser()
    assert parser.feed(b"garbage" + a.to_bytes() + c.to_bytes()) == [c]
    # the remedy: a sender that leads with 0x00 after (re)opening the port
    parser = SerialLinkParser()
    assert parser.feed(b"garbage\x00" + a.to_bytes()) == [a]


def test_oversized_run_is_dropped_and_parser_resyncs():
    frame = TxStatus(handle=9, status=1, esp_err=0)
    junk = b"\x01" * (sl.MAX_ENCODED_LEN + 500)
    parser = SerialLinkParser()
    got = []
    for i in range(0, len(junk), 100):
        got += parser.feed(junk[i : i + 100])
        assert parser.pending <= sl.MAX_ENCODED_LEN
    got += parser.feed(b"\x00" + frame.to_bytes())
    assert got == [frame]
    assert parser.stats.dropped[OVERSIZED] == 1
    assert parser.stats.dropped_bytes[OVERSIZED] == len(junk) + 1
    assert _accounted(parser, got)
    # the longest legal frame is not oversized
    longest = RadioRx(src_mac=MAC_A, dst_mac=MAC_B, rssi_dbm=0, rx_time_us=0,
                      data=b"\x01" * sl.MAX_RADIO_DATA)  # fmt: skip
    assert len(longest.body()) == sl.MAX_FRAME_LEN == 1490
    assert SerialLinkParser().feed(longest.to_bytes()) == [longest]


def test_idle_delimiters_and_truncation():
    frame = StatusRequest()
    parser = SerialLinkParser()
    got = parser.feed(b"\x00\x00" + frame.to_bytes() + b"\x00" + frame.to_bytes()[:2])
    assert got == [frame]
    assert parser.stats.dropped[UNKNOWN_START] == 2  # two runs of idle delimiters
    assert parser.stats.dropped_bytes[UNKNOWN_START] == 3
    assert parser.pending == 2
    assert parser.flush() == []
    assert parser.stats.dropped[TRUNCATED] == 1 and parser.stats.dropped_bytes[TRUNCATED] == 2
    assert parser.pending == 0
    assert _accounted(parser, got)


def test_random_and_mutated_inputs_never_raise_and_every_byte_is_accounted():
    rng = random.Random(9)
    seeds, _ = _stream(rng, 12)
    valid_frames = 0
    for i in range(100_000):
        kind = i % 3
        if kind == 0:
            data = rng.randbytes(rng.randrange(0, 64))
        elif kind == 1:  # a slice of a valid stream with a few bytes changed
            start = rng.randrange(len(seeds))
            data = bytearray(seeds[start : start + rng.randrange(1, 120)])
            for _ in range(rng.randrange(0, 3)):
                data[rng.randrange(len(data))] = rng.choice((0, rng.randrange(256)))
            data = bytes(data)
        else:  # random bytes that COBS-decode: reach the CRC and content checks
            body = rng.randbytes(rng.randrange(0, 40))
            if rng.random() < 0.5 and body:
                body = bytes([rng.choice(list(sl.FRAME_CLASSES))]) + body[1:]
                body += crc16_ccitt(body).to_bytes(2, "big")
            data = cobs.encode(body) + b"\x00"
        parser = SerialLinkParser()
        if i % 2:
            got = parser.feed(data)
        else:
            cut = rng.randrange(len(data) + 1)
            got = parser.feed(data[:cut]) + parser.feed(data[cut:])
        assert _accounted(parser, got)
        got += parser.flush()
        assert _accounted(parser, got) and parser.pending == 0
        valid_frames += len(got)
    assert valid_frames > 1000


def test_decode_frame_rejects_bytes_that_are_not_one_frame():
    two = StatusRequest().to_bytes() * 2
    with pytest.raises(SerialFrameError):
        decode_frame(two)
    with pytest.raises(SerialFrameError):
        decode_frame(b"")
    with pytest.raises(SerialFrameError):
        decode_frame(b"\x01" * (sl.MAX_ENCODED_LEN + 1))
    with pytest.raises(SerialFrameError):
        decode_frame(10**12)  # not a byte string (and not read as a length of zeros)
