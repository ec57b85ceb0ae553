"""ESP-NOW action frame codec: layout from the Espressif docs, limits, robustness."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import espnow
from protocol.crc import crc32_ieee
from protocol.espnow import (
    BROADCAST_MAC,
    ESP_NOW_MAX_DATA_LEN,
    ESP_NOW_MAX_DATA_LEN_V2,
    EspNowFrame,
    EspNowFrameError,
    decode_frame,
    encode_frame,
    format_mac,
    parse_mac,
)

DEST = bytes.fromhex("246f28010203")
SRC = bytes.fromhex("246f28aabbcc")


# A v1.0 frame written out field by field from esp_now.rst "Frame Format".
HAND_BUILT_V1 = bytes(
    [0xD0, 0x00]  # frame control: protocol 0, type 0 (management), subtype 13 (action); flags 0
    + [0x3A, 0x01]  # duration 314 µs, little-endian
    + [0x24, 0x6F, 0x28, 0x01, 0x02, 0x03]  # addr1: destination
    + [0x24, 0x6F, 0x28, 0xAA, 0xBB, 0xCC]  # addr2: source
    + [0xFF] * 6  # addr3: broadcast
    + [0xA0, 0x02]  # sequence control: sequence number 42 << 4 | fragment 0
    + [0x7F]  # category code 127: vendor specific
    + [0x18, 0xFE, 0x34]  # OUI
    + [0xDE, 0xAD, 0xBE, 0xEF]  # random values
    + [0xDD, 0x0A]  # element id 221, length = 3 + 1 + 1 + 5
    + [0x18, 0xFE, 0x34, 0x04, 0x01]  # OUI, type 4 (ESP-NOW), version 1
    + list(b"hello")  # body
)
HAND_BUILT_FIELDS = {
    "random_value": bytes.fromhex("deadbeef"),
    "sequence_number": 42,
    "duration": 314,
}


def test_hand_built_v1_frame_matches_encoder():
    encoded = encode_frame(DEST, SRC, b"hello", **HAND_BUILT_FIELDS)
    assert encoded == HAND_BUILT_V1
    frame = decode_frame(HAND_BUILT_V1)
    assert frame.destination == DEST
    assert frame.source == SRC
    assert frame.body == b"hello"
    assert frame.version == 1
    assert frame.sequence_number == 42
    assert frame.duration == 314
    assert frame.random_value == bytes.fromhex("deadbeef")


def test_fcs_is_802_11_crc32_little_endian():
    with_fcs = encode_frame(DEST, SRC, b"hello", fcs=True, **HAND_BUILT_FIELDS)
    assert with_fcs[:-4] == HAND_BUILT_V1
    assert with_fcs[-4:] == crc32_ieee(HAND_BUILT_V1).to_bytes(4, "little")
    assert decode_frame(with_fcs, fcs=True).body == b"hello"
    damaged = bytearray(with_fcs)
    damaged[40] ^= 0x01
    with pytest.raises(EspNowFrameError) as info:
        decode_frame(bytes(damaged), fcs=True)
    assert info.value.field == "fcs"


def test_hand_built_v2_frame_splits_body_into_250_byte_elements():
    body = bytes(range(256)) * 2 + bytes(88)  # 600 bytes: elements of 250, 250, 100
    expected = (
        bytes([0xD0, 0x00, 0x00, 0x00])
        + BROADCAST_MAC
        + SRC
        + BROADCAST_MAC
        + bytes([0x10, 0x00])  # sequence number 1
        + bytes([0x7F, 0x18, 0xFE, 0x34, 1, 2, 3, 4])
        + bytes([0xDD, 255, 0x18, 0xFE, 0x34, 4, 0x12])  # version 2 | more data (bit 4)
        + body[:250]
        + bytes([0xDD, 255, 0x18, 0xFE, 0x34, 4, 0x12])
        + body[250:500]
        + bytes([0xDD, 105, 0x18, 0xFE, 0x34, 4, 0x02])  # last element: more data clear
        + body[500:]
    )
    encoded = encode_frame(
        BROADCAST_MAC, SRC, body, version=2, random_value=b"\x01\x02\x03\x04", sequence_number=1
    )
    assert encoded == expected
    frame = decode_frame(expected)
    assert frame.version == 2 and frame.body == body
    assert espnow.frame_length(600, version=2, fcs=False) == len(expected)


def test_v1_limit_250_ok_251_rejected():
    frame = decode_frame(encode_frame(DEST, SRC, bytes(range(250))))
    assert frame.body == bytes(range(250))
    assert len(encode_frame(DEST, SRC, bytes(250))) == 24 + 8 + 7 + 250
    with pytest.raises(ValueError, match="body"):
        encode_frame(DEST, SRC, bytes(251))
    assert ESP_NOW_MAX_DATA_LEN == 250


def test_v2_limit_1470():
    body = bytes(i % 251 for i in range(ESP_NOW_MAX_DATA_LEN_V2))
    encoded = encode_frame(DEST, SRC, body, version=2)
    # x = 1470 + 6·7 = 1512 bytes of vendor-specific content (esp_now.rst, IDF >= 5.4.5)
    assert len(encoded) - 32 == 1512
    assert decode_frame(encoded).body == body
    with pytest.raises(ValueError, match="body"):
        encode_frame(DEST, SRC, bytes(1471), version=2)
    assert espnow.ESP_NOW_MAX_DATA_LEN_V2_IDF_5_4 == 1490


def test_empty_body_both_versions():
    for version in (1, 2):
        encoded = encode_frame(DEST, SRC, b"", version=version)
        assert encoded[32:] == bytes([0xDD, 5, 0x18, 0xFE, 0x34, 4, version])
        assert decode_frame(encoded).body == b""


def test_esp_now_h_constants():
    assert espnow.ESP_NOW_ETH_ALEN == 6
    assert espnow.ESP_NOW_KEY_LEN == 16
    assert espnow.ESP_NOW_MAX_TOTAL_PEER_NUM == 20
    assert espnow.ESP_NOW_MAX_ENCRYPT_PEER_NUM == 6
    assert espnow.ESP_NOW_MAX_IE_DATA_LEN == 250
    assert espnow.ESP_NOW_SEND_SUCCESS == 0 and espnow.ESP_NOW_SEND_FAIL == 1
    # ESP_ERR_WIFI_BASE (esp_err.h) + 100 + n
    assert espnow.ESP_ERR_ESPNOW_BASE == 0x3064
    assert espnow.ESP_ERR_ESPNOW_FULL == 0x3068
    assert espnow.ESP_ERR_ESPNOW_CHAN == 0x306D


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"destination": b"\x01" * 5}, "destination"),
        ({"source": "aa:bb:cc:dd:ee:ff"}, "source"),
        ({"version": 3}, "version"),
        ({"random_value": b"\x00" * 3}, "random_value"),
        ({"sequence_number": 4096}, "sequence_number"),
        ({"sequence_number": -1}, "sequence_number"),
        ({"duration": 0x10000}, "duration"),
        ({"flags": 0x40}, "flags"),  # protected: we cannot build CCMP frames
        ({"flags": 0x01}, "flags"),  # ToDS must be 0
        ({"body": "text"}, "body"),
    ],
)
def test_encoder_rejects_bad_fields_naming_them(kwargs, field):
    args = {"destination": DEST, "source": SRC, "body": b"x", **kwargs}
    with pytest.raises(ValueError, match=field):
        encode_frame(**args)


def test_retry_flag_round_trips():
    encoded = encode_frame(DEST, SRC, b"x", flags=0x08)
    assert encoded[1] == 0x08
    assert decode_frame(encoded).flags == 0x08


def _mutate(data: bytes, offset: int, value: int) -> bytes:
    out = bytearray(data)
    out[offset] = value
    return bytes(out)


@pytest.mark.parametrize(
    ("offset", "value", "field"),
    [
        (0, 0x80, "frame_control"),  # a beacon
        (1, 0x40, "frame_control"),  # protected
        (1, 0x02, "frame_control"),  # FromDS
        (16, 0x00, "addr3"),
        (22, 0xA1, "sequence_control"),  # fragment 1
        (24, 126, "category"),
        (25, 0x00, "oui"),
        (32, 0xDC, "element[0]"),
        (33, 4, "element[0]"),  # length shorter than OUI + type + version
        (33, 11, "element[0]"),  # runs past the end
        (33, 9, "length"),  # one stray byte after the element
        (34, 0x19, "element[0]"),
        (37, 5, "element[0]"),  # type
        (38, 3, "element[0]"),  # version 3
        (38, 0x11, "element[0]"),  # v1 with a reserved bit
    ],
)
def test_decoder_names_the_broken_field(offset, value, field):
    with pytest.raises(EspNowFrameError) as info:
        decode_frame(_mutate(HAND_BUILT_V1, offset, value))
    assert info.value.field == field


def test_v2_more_data_without_a_next_element_is_rejected():
    encoded = bytearray(encode_frame(DEST, SRC, b"abc", version=2))
    encoded[38] = 0x12  # claims more data, but the frame ends
    with pytest.raises(EspNowFrameError):
        decode_frame(bytes(encoded))


def test_v2_elements_with_mixed_versions_are_rejected():
    encoded = bytearray(encode_frame(DEST, SRC, bytes(300), version=2))
    second = 32 + 7 + 250
    encoded[second + 6] = 0x01
    with pytest.raises(EspNowFrameError, match="version"):
        decode_frame(bytes(encoded))


@settings(max_examples=200, deadline=None)
@given(
    body=st.binary(max_size=ESP_NOW_MAX_DATA_LEN_V2),
    version=st.sampled_from([1, 2]),
    random_value=st.binary(min_size=4, max_size=4),
    sequence_number=st.integers(0, 4095),
    duration=st.integers(0, 0xFFFF),
    flags=st.sampled_from([0, 0x08, 0x10, 0x20, 0x38]),
    fcs=st.booleans(),
    dest=st.binary(min_size=6, max_size=6),
)
def test_round_trip(body, version, random_value, sequence_number, duration, flags, fcs, dest):
    if version == 1:
        body = body[:ESP_NOW_MAX_DATA_LEN]
    frame = EspNowFrame(
        dest,
        SRC,
        body,
        version=version,
        random_value=random_value,
        sequence_number=sequence_number,
        duration=duration,
        flags=flags,
    )
    encoded = frame.to_bytes(fcs=fcs)
    assert len(encoded) == espnow.frame_length(len(body), version, fcs=fcs)
    decoded = decode_frame(encoded, fcs=fcs)
    assert decoded == frame
    assert decoded.raw == encoded


def test_random_bytes_never_raise_anything_but_the_documented_error():
    rng = random.Random(0xE5B)
    valid = [
        HAND_BUILT_V1,
        encode_frame(DEST, SRC, bytes(300), version=2),
        encode_frame(DEST, SRC, b"abc", fcs=True),
    ]
    decoded = 0
    for i in range(30_000):
        if i % 3 == 0:
            data = rng.randbytes(rng.randrange(0, 400))
        else:  # mutate a valid frame: more of the decoder's paths are reached
            data = bytearray(rng.choice(valid))
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            data = (
                bytes(data[: rng.randrange(len(data) + 1)]) if rng.random() < 0.3 else bytes(data)
            )
        for fcs in (False, True):
            try:
                frame = decode_frame(data, fcs=fcs)
            except EspNowFrameError:
                continue
            decoded += 1
            # what decodes re-encodes to a frame that decodes the same; a v1 frame has one
            # encoding only (v2 could split its body into elements differently)
            assert decode_frame(frame.to_bytes(fcs=fcs), fcs=fcs) == frame
            if frame.version == 1:
                assert frame.to_bytes(fcs=fcs) == data
    assert decoded > 0
    with pytest.raises(EspNowFrameError) as info:
        decode_frame(10**12)  # not a byte string (and not read as a length of zeros)
    assert info.value.field == "data"


def test_mac_helpers():
    assert parse_mac("24:6F:28:aa:bb:cc") == bytes.fromhex("246f28aabbcc")
    assert parse_mac("24-6f-28-aa-bb-cc") == bytes.fromhex("246f28aabbcc")
    assert format_mac(bytes.fromhex("246f28aabbcc")) == "24:6f:28:aa:bb:cc"
    assert parse_mac(format_mac(BROADCAST_MAC)) == BROADCAST_MAC
    assert espnow.is_broadcast(BROADCAST_MAC) and not espnow.is_broadcast(SRC)
    assert espnow.is_multicast(bytes.fromhex("01005e000001")) and not espnow.is_multicast(SRC)
    for bad in ("24:6f:28:aa:bb", "24:6f:28:aa:bb:cc:dd", "24:6f:28:aa:bb:zz", "246f28aabbcc", 5):
        with pytest.raises(ValueError, match="mac"):
            parse_mac(bad)
    with pytest.raises(ValueError, match="mac"):
        format_mac(b"\x00" * 5)


def test_airtime_at_1_mbps():
    # 802.11b long preamble + PLCP header = 192 µs, then 8 µs per byte at 1 Mbps
    length = espnow.frame_length(250, fcs=True)
    assert length == 293
    assert espnow.airtime_us(length) == 192 + 8 * 293
    assert espnow.airtime_us(length, 11) == 192 + 214  # 2344 bits / 11 Mbps = 213.1 µs
    assert espnow.airtime_us(100, 5.5) == 192 + 146  # 800 bits / 5.5 Mbps = 145.5 µs, rounded up
    with pytest.raises(ValueError, match="rate"):
        espnow.airtime_us(100, 6)
