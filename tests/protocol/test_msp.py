"""MSP (Betaflight's MultiWii Serial Protocol): frames, payload codecs, the stream parser.

Known vectors come from ``/work/shared/reference/protocols.md`` §3 (frames observed on a
Betaflight SITL build) and from frames worked out by hand from Betaflight's definitions,
their checksums computed by hand in the comments. Framing is cross-checked two ways:
against yamspy (an independent MSP implementation on PyPI, used only as a black box that
writes and reads frames through a fake serial port) and against a slow reference written
here from the specification text (bit-by-bit CRC-8/DVB-S2, a plain XOR loop, frames built
byte by byte), which also covers what yamspy lacks (v2 flags, v2 over v1).
"""

from __future__ import annotations

import random
import struct

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from protocol import msp
from protocol.msp import (
    BOX_NAMES,
    MspFrame,
    MspParser,
    active_boxes,
    arming_disable_flag_names,
    decode_frame,
    decode_payload,
    encode_error,
    encode_frame,
    encode_payload,
    encode_request,
    encode_response,
)
from protocol.stream import (
    BAD_CHECKSUM,
    BAD_LENGTH,
    MALFORMED,
    OVERSIZED,
    TRUNCATED,
    UNKNOWN_START,
)

# -- an independent reference, written from the specification ---------------------------


def ref_crc8_dvb_s2(data: bytes) -> int:
    """CRC-8/DVB-S2 bit by bit: per byte crc ^= b, then 8 × (shift left, XOR 0xD5 on carry)."""
    crc = 0
    for b in data:
        crc ^= b
        for _ in range(8):
            carry = crc & 0x80
            crc = (crc << 1) & 0xFF
            if carry:
                crc ^= 0xD5
    return crc


def ref_xor(data: bytes) -> int:
    ck = 0
    for b in data:
        ck ^= b
    return ck


def ref_frame(direction: str, cmd: int, payload: bytes, variant: str, flag: int = 0) -> bytes:
    """An MSP frame laid out byte by byte as protocols.md §3.1 describes it."""
    d = direction.encode()
    if variant in ("v2", "v2_in_v1"):
        n = len(payload)
        body = bytes([flag, cmd & 0xFF, cmd >> 8, n & 0xFF, n >> 8]) + payload
        body += bytes([ref_crc8_dvb_s2(body)])
        if variant == "v2":
            return b"$X" + d + body
        cmd, payload = 255, body
    n = len(payload)
    header = bytes([255, cmd, n & 0xFF, n >> 8]) if n >= 255 else bytes([n, cmd])
    return b"$M" + d + header + payload + bytes([ref_xor(header + payload)])


def test_reference_checksums_known_values():
    # CRC-8/DVB-S2 catalogue check value over "123456789" is 0xBC.
    assert ref_crc8_dvb_s2(b"123456789") == 0xBC
    assert ref_xor(bytes([0x03, 0x01, 0x00, 0x01, 0x31])) == 0x32


def parse(data: bytes, **options) -> tuple[list[MspFrame], MspParser]:
    parser = MspParser(**options)
    frames = parser.feed(data) + parser.flush()
    return frames, parser


def parse_one(data: bytes, **options) -> MspFrame:
    frames, parser = parse(data, **options)
    assert len(frames) == 1, (frames, parser.stats)
    assert parser.stats.total_dropped_bytes == 0
    return frames[0]


# -- verified frames (protocols.md §3.1, observed on Betaflight SITL) --------------------

API_REPLY = bytes.fromhex("000131")  # protocol 0, API 1.49
API_FIELDS = {"mspProtocolVersion": 0, "apiVersionMajor": 1, "apiVersionMinor": 49}

VERIFIED = [
    # (hex, encoder call, version, v2_in_v1, direction, cmd, payload)
    ("24 4d 3c 00 01 01", lambda: encode_request(msp.MSP_API_VERSION), 1, False, "<", 1, b""),
    (
        "24 4d 3e 03 01 00 01 31 32",
        lambda: encode_response(msp.MSP_API_VERSION, API_REPLY),
        1,
        False,
        ">",
        1,
        API_REPLY,
    ),
    (
        "24 58 3e 00 01 00 03 00 00 01 31 b3",
        lambda: encode_response(msp.MSP_API_VERSION, API_REPLY, version=2),
        2,
        False,
        ">",
        1,
        API_REPLY,
    ),
    (
        "24 4d 3e 09 ff 00 01 00 03 00 00 01 31 b3 77",
        lambda: encode_response(msp.MSP_API_VERSION, API_REPLY, version=2, v2_in_v1=True),
        2,
        True,
        ">",
        1,
        API_REPLY,
    ),
    ("24 4d 21 00 62 62", lambda: encode_error(98), 1, False, "!", 98, b""),
    (
        "24 58 21 00 ff 1f 00 00 3e",
        lambda: encode_error(0x1FFF, version=2),
        2,
        False,
        "!",
        0x1FFF,
        b"",
    ),
    ("24 4d 3e 00 c8 c8", lambda: encode_response(msp.MSP_SET_RAW_RC), 1, False, ">", 200, b""),
    ("24 4d 21 00 c8 c8", lambda: encode_error(msp.MSP_SET_RAW_RC), 1, False, "!", 200, b""),
]


@pytest.mark.parametrize(
    ("hexbytes", "build", "version", "v2_in_v1", "direction", "cmd", "payload"), VERIFIED
)
def test_verified_frames_both_ways(hexbytes, build, version, v2_in_v1, direction, cmd, payload):
    wire = bytes.fromhex(hexbytes)
    assert build() == wire
    frame = parse_one(wire)
    assert (frame.version, frame.v2_in_v1, frame.direction, frame.cmd, frame.payload) == (
        version,
        v2_in_v1,
        direction,
        cmd,
        payload,
    )
    assert frame.protocol == "msp"
    assert frame.raw == wire
    assert frame.to_bytes() == wire
    assert decode_frame(wire) == frame
    if cmd == 1 and direction == ">":
        assert frame.name == "MSP_API_VERSION"
        assert frame.fields == API_FIELDS
        assert encode_payload("MSP_API_VERSION", **API_FIELDS) == API_REPLY
    else:
        assert frame.fields == {}  # requests of read commands, acks and errors
    if cmd == 0x1FFF:
        assert frame.name == "MSP_0x1FFF"


def test_set_raw_rc_more_than_18_channels():
    # Betaflight answers 19 channels with the error frame 24 4d 21 00 c8 c8 (verified).
    assert len(encode_payload("MSP_SET_RAW_RC", channels=[1500] * 18)) == 36
    with pytest.raises(ValueError, match="channels"):
        encode_payload("MSP_SET_RAW_RC", channels=[1500] * 19)
    request = encode_request(msp.MSP_SET_RAW_RC, struct.pack("<19H", *[1500] * 19))
    with pytest.raises(ValueError, match="19 values"):
        decode_payload(msp.MSP_SET_RAW_RC, request[5:-1], "<")
    # A ground-side parser skips it as bad_length; the FC-side parser keeps it to answer '!'.
    frames, parser = parse(request)
    assert frames == []
    assert parser.stats.dropped[BAD_LENGTH] == 1
    assert parser.stats.dropped_bytes[BAD_LENGTH] == len(request)
    fc = MspParser.for_flight_controller()
    (kept,) = fc.feed(request)
    assert kept.fields == {}
    assert "MSP_SET_RAW_RC" in kept.decode_error
    assert encode_error(kept.cmd) == bytes.fromhex("24 4d 21 00 c8 c8")


# -- MSP_STATUS (§3.3) --------------------------------------------------------------------

STATUS_SITL = bytes.fromhex("c90300002f00000000000000000000001e04000000000000040300")


def test_status_example_decodes():
    assert len(STATUS_SITL) == 27  # master: 27 + N, N = 0
    frame = parse_one(encode_response(msp.MSP_STATUS, STATUS_SITL))
    f = frame.fields
    assert f["cycleTime"] == 969
    assert f["sensors"] == 0x2F  # ACC, BARO, MAG, GPS, GYRO
    assert f["flightModeFlags"] == 0
    assert f["extraFlightModeFlags"] == b""
    assert f["armingDisableFlagsCount"] == 30
    assert f["armingDisableFlags"] == 1 << 2  # bit 2: RX_FAILSAFE, the CLI's RXLOSS
    assert arming_disable_flag_names(f["armingDisableFlags"], f["armingDisableFlagsCount"]) == [
        "RX_FAILSAFE"
    ]
    assert msp.ARMING_DISABLE_FLAG_CLI_NAMES[2] == "RXLOSS"
    assert (f["configStateFlags"], f["cpuTemp"]) == (0, 0)
    assert f["controlRateProfileCount"] == 4
    assert (f["batteryProfileCount"], f["batteryProfileIndex"]) == (3, 0)
    assert "trailing" not in f
    assert encode_payload("MSP_STATUS", **f) == STATUS_SITL


def test_status_variable_lengths():
    # 4.5 sends 24 + N bytes (up to cpuTemp); N extra flight-mode bytes sit before the count.
    head = struct.pack("<HHHIBHH", 1000, 3, 0x23, 0b11, 1, 12, 0)
    body = head + bytes([2, 0x01, 0x80]) + bytes([26]) + struct.pack("<I", 1 << 25)
    v45 = body + bytes([1]) + struct.pack("<H", 41)
    assert len(v45) == 24 + 2
    f = decode_payload(msp.MSP_STATUS, v45)
    assert f["extraFlightModeFlags"] == b"\x01\x80"  # count kept as transmitted
    assert f["armingDisableFlagsCount"] == 26
    assert arming_disable_flag_names(f["armingDisableFlags"], 26) == ["ARM_SWITCH"]
    assert (f["configStateFlags"], f["cpuTemp"]) == (1, 41)
    assert "controlRateProfileCount" not in f
    # flight-mode bits 0, 1, then 32 (extra byte 0 bit 0) and 47 (extra byte 1 bit 7)
    assert msp.flight_mode_flags(f) == 0b11 | 1 << 32 | 1 << 47
    assert encode_payload(msp.MSP_STATUS, **f) == v45
    # Every shorter prefix that ends on a field boundary decodes; mid-field does not.
    assert set(decode_payload(msp.MSP_STATUS, body)) >= {"armingDisableFlags"}
    assert "armingDisableFlagsCount" not in decode_payload(msp.MSP_STATUS, head + b"\x00")
    for cut in (len(body) - 1, len(body) + 2, 15, len(head) + 2):
        with pytest.raises(ValueError, match="MSP_STATUS"):
            decode_payload(msp.MSP_STATUS, v45[:cut])
    # A newer firmware's extra bytes are kept and written back.
    longer = STATUS_SITL + b"\x07\x08"
    assert decode_payload(msp.MSP_STATUS, longer)["trailing"] == b"\x07\x08"
    assert encode_payload(msp.MSP_STATUS, **decode_payload(msp.MSP_STATUS, longer)) == longer


def test_status_ex_profile_bytes():
    payload = bytearray(STATUS_SITL)
    payload[13:15] = bytes([4, 2])  # STATUS_EX: PID profile count 4, rate profile 2
    f = decode_payload(msp.MSP_STATUS_EX, bytes(payload))
    assert (f["pidProfileCount"], f["rateProfileIndex"]) == (4, 2)
    assert "gyroCycleTime" not in f
    assert encode_payload(msp.MSP_STATUS_EX, **f) == bytes(payload)


def test_arming_disable_flag_names_per_version():
    boot = 1 << 2 | 1 << 8 | 1 << 9  # SITL boot: RXLOSS ANGLE BOOTGRACE (§1.6)
    assert arming_disable_flag_names(boot, 30) == ["RX_FAILSAFE", "ANGLE", "BOOT_GRACE_TIME"]
    assert [msp.ARMING_DISABLE_FLAG_CLI_NAMES[b] for b in (2, 8, 9)] == [
        "RXLOSS",
        "ANGLE",
        "BOOTGRACE",
    ]
    # ARM_SWITCH moves 25 -> 28 -> 29 with the count 26 / 29 / 30.
    assert arming_disable_flag_names(1 << 25, 26) == ["ARM_SWITCH"]
    assert arming_disable_flag_names(1 << 25, 29) == ["CRASHFLIP"]
    assert arming_disable_flag_names(1 << 28, 29) == ["ARM_SWITCH"]
    assert arming_disable_flag_names(1 << 28 | 1 << 29, 30) == ["AUTOPILOT", "ARM_SWITCH"]
    # 4.4 and 4.5 both send 26; bits 3 and 20 differ, the API version (4.4 = 1.45) tells.
    assert arming_disable_flag_names(1 << 3 | 1 << 20, 26, api_version=(1, 45)) == [
        "BAD_RX_RECOVERY",
        "RPMFILTER",
    ]
    assert arming_disable_flag_names(1 << 3 | 1 << 20, 26, api_version=(1, 46)) == [
        "NOT_DISARMED",
        "DSHOT_TELEM",
    ]
    # A count this module does not know: shared bits named, top bit ARM_SWITCH, rest BIT<n>.
    assert arming_disable_flag_names(1 << 2 | 1 << 3 | 1 << 27 | 1 << 30, 31) == [
        "RX_FAILSAFE",
        "BIT3",
        "BIT27",
        "ARM_SWITCH",
    ]
    with pytest.raises(ValueError, match="flags"):
        arming_disable_flag_names(-1, 30)  # a negative int has endless set bits
    for count, names in msp.ARMING_DISABLE_FLAG_NAMES.items():
        assert len(names) == count
        assert names[-1] == "ARM_SWITCH"
    assert len(msp.ARMING_DISABLE_FLAG_CLI_NAMES) == 30


# -- other SITL examples ------------------------------------------------------------------


def test_fc_version_sitl_calver():
    payload = bytes.fromhex("1a0c000f") + b"2026.12.0-alpha"
    f = parse_one(encode_response(msp.MSP_FC_VERSION, payload)).fields
    assert f == {
        "versionMajor": 26,  # year - 2000
        "versionMinor": 12,
        "versionPatchLevel": 0,
        "versionString": "2026.12.0-alpha",
    }
    assert encode_payload("MSP_FC_VERSION", **f) == payload
    # The 4.x three-byte form.
    assert decode_payload(msp.MSP_FC_VERSION, bytes([4, 5, 1])) == {
        "versionMajor": 4,
        "versionMinor": 5,
        "versionPatchLevel": 1,
    }
    with pytest.raises(ValueError):  # pstring longer than the payload
        decode_payload(msp.MSP_FC_VERSION, payload[:-1])


BOXIDS_SITL = bytes.fromhex(
    "00 01 02 05 03 06 1b 0b 2e 38 07 0d 13 1a 1e 20 21 22 24 25 2d 31 33 34 35 39"
)


def test_boxids_sitl_and_status_bits():
    f = parse_one(encode_response(msp.MSP_BOXIDS, BOXIDS_SITL)).fields
    ids = f["permanentIds"]
    assert ids[:10] == [0, 1, 2, 5, 3, 6, 27, 11, 46, 56]  # order != numeric
    assert len(ids) == 26
    names = [BOX_NAMES[i] for i in ids]
    assert names[:4] == ["ARM", "ANGLE", "HORIZON", "MAG"]
    assert names[9] == "AUTOPILOT" and names[-1] == "WP CAPTURE"
    assert "MSP OVERRIDE" not in names  # only listed when msp_override_channels_mask != 0
    assert encode_payload(msp.MSP_BOXIDS, **f) == BOXIDS_SITL
    # Status bits index the BOXIDS list: ARM + ANGLE armed in angle mode (§9) ...
    assert active_boxes({"flightModeFlags": 0b11}, ids) == [0, 1]
    # ... bit 3 is the 4th box (MAG, permanent id 5), bit 9 the 10th (AUTOPILOT, 56).
    assert active_boxes({"flightModeFlags": 1 << 3 | 1 << 9}, ids) == [5, 56]
    assert active_boxes({"flightModeFlags": 0}, ids) == []
    assert msp.BOX_IDS["MSP OVERRIDE"] == 50


def test_rx_map_and_channel_orders():
    payload = bytes.fromhex("00 01 03 02 04 05 06 07")
    f = parse_one(encode_response(msp.MSP_RX_MAP, payload)).fields
    assert f == {"rcmap": [0, 1, 3, 2, 4, 5, 6, 7]}
    assert msp.rcmap_to_string(f["rcmap"]) == "AETR1234"
    assert msp.rcmap_from_string("AETR1234") == f["rcmap"]
    assert list(msp.DEFAULT_RCMAP) == f["rcmap"]
    assert msp.rcmap_from_string("TAER1234") == [1, 2, 3, 0, 4, 5, 6, 7]
    # internal order roll, pitch, yaw, throttle, AUX1.. -> raw (wire) order for AETR:
    # roll, pitch, throttle, yaw, AUX1..; channels past the 8th are not mapped.
    internal = [1501, 1502, 1503, 1000, 2000, 1100, 1200, 1300, 1400]
    raw = msp.raw_from_internal(internal, f["rcmap"])
    assert raw == [1501, 1502, 1000, 1503, 2000, 1100, 1200, 1300, 1400]
    assert msp.internal_from_raw(raw, f["rcmap"]) == internal
    with pytest.raises(ValueError):
        msp.rcmap_from_string("AETR123")
    with pytest.raises(ValueError):
        msp.raw_from_internal(internal, [0, 0, 1, 2, 3, 4, 5, 6])
    with pytest.raises(ValueError, match="raw channel 3"):  # AETR reads yaw from raw ch 4
        msp.internal_from_raw([1500, 1500, 1000])
    with pytest.raises(ValueError):
        decode_payload(msp.MSP_RX_MAP, payload[:7])


def test_mode_range_steps():
    # aux 0 0 0 1700 2100 0 0 (ARM on AUX1, §1.6): steps (1700-900)/25 = 32 and 48.
    assert msp.us_to_step(1700) == 32
    assert msp.us_to_step(2100) == 48
    assert msp.us_to_step(2500) == 48 and msp.us_to_step(800) == 0  # constrained
    assert msp.step_to_us(32) == 1700
    assert msp.step_to_us(0) == 900 and msp.step_to_us(48) == 2100
    with pytest.raises(ValueError, match="step"):
        msp.step_to_us(49)
    fields = dict(
        index=0, permanentId=0, auxChannelIndex=0, startStep=32, endStep=48, modeLogic=0, linkedTo=0
    )
    assert encode_payload("MSP_SET_MODE_RANGE", **fields) == bytes([0, 0, 0, 0x20, 0x30, 0, 0])
    ranges = bytes([0, 0, 32, 48, 1, 1, 0, 10]) + bytes(4 * 18)
    f = decode_payload(msp.MSP_MODE_RANGES, ranges)
    assert len(f["modeRanges"]) == 20
    assert f["modeRanges"][0] == {
        "permanentId": 0,
        "auxChannelIndex": 0,
        "startStep": 32,
        "endStep": 48,
    }
    assert f["modeRanges"][1]["endStep"] == 10
    assert encode_payload(msp.MSP_MODE_RANGES, **f) == ranges


def test_board_info_sitl_layout_and_older_forms():
    # Master layout, SITL values (§3.2): 57 bytes.
    payload = (
        b"SITL"
        + struct.pack("<HBB", 0, 0, 0)
        + b"\x04SITL"
        + b"\x00"  # board name
        + b"\x00"  # manufacturer id
        + bytes(32)  # signature
        + bytes([254, 0])  # MCU "provided by name", configuration state
        + struct.pack("<HI", 1000, 0)  # gyro sample rate, configuration problems
        + bytes([0, 0])  # SPI, I2C device counts
    )
    assert len(payload) == 57
    f = parse_one(encode_response(msp.MSP_BOARD_INFO, payload)).fields
    assert f["boardIdentifier"] == "SITL" and f["targetName"] == "SITL"
    assert (f["boardName"], f["manufacturerId"]) == ("", "")
    assert f["signature"] == bytes(32)
    assert (f["mcuTypeId"], f["gyroSampleRateHz"]) == (254, 1000)
    assert f["i2cDeviceCount"] == 0
    assert encode_payload(msp.MSP_BOARD_INFO, **f) == payload
    # Older, shorter layouts: 6 bytes (id + revision), 7, then up to each later field.
    names = [name for name, _, _ in msp.BOARD_INFO_FIELDS]
    cuts = {6: 2, 7: 3, 8: 4, 13: 5, 14: 6, 15: 7, 47: 8, 48: 9, 49: 10, 51: 11, 55: 12}
    for cut, count in cuts.items():
        short = decode_payload(msp.MSP_BOARD_INFO, payload[:cut])
        assert list(short) == names[:count], cut
        assert encode_payload(msp.MSP_BOARD_INFO, **short) == payload[:cut]
    for cut in (5, 10, 30, 50):
        with pytest.raises(ValueError, match="MSP_BOARD_INFO"):
            decode_payload(msp.MSP_BOARD_INFO, payload[:cut])


# -- frames worked out by hand --------------------------------------------------------------


def test_attitude_reply_by_hand():
    # roll -12.3° -> -123 = 0xFF85 -> 85 ff; pitch 4.5° -> 45 -> 2d 00; yaw 270 -> 0e 01.
    # size 06, cmd 0x6c (108). XOR: 06^6c=6a, ^85=ef, ^ff=10, ^2d=3d, ^00=3d, ^0e=33, ^01=32.
    wire = bytes.fromhex("24 4d 3e 06 6c 85 ff 2d 00 0e 01 32")
    fields = {"roll": -123, "pitch": 45, "yaw": 270}
    assert encode_response(msp.MSP_ATTITUDE, encode_payload("MSP_ATTITUDE", **fields)) == wire
    frame = parse_one(wire)
    assert frame.name == "MSP_ATTITUDE" and frame.fields == fields
    assert MspFrame.build(">", "MSP_ATTITUDE", **fields).raw == wire


def test_set_raw_rc_8_channels_by_hand():
    # Raw AETR order: roll 1500, pitch 1500, throttle 1000, yaw 1500, AUX1 2000 (armed), AUX2-4
    # 1000. 1500 = dc 05, 1000 = e8 03, 2000 = d0 07; size 0x10, cmd 0xc8.
    # XOR: 10^c8 = d8. Payload: three pairs dc 05 give dc^05 = d9 (twice cancels, once
    # stays), four pairs e8 03 cancel, d0^07 = d7; d9^d7 = 0e. Total d8^0e = d6.
    wire = bytes.fromhex("24 4d 3c 10 c8 dc 05 dc 05 e8 03 dc 05 d0 07 e8 03 e8 03 e8 03 d6")
    channels = [1500, 1500, 1000, 1500, 2000, 1000, 1000, 1000]
    payload = encode_payload("MSP_SET_RAW_RC", channels=channels)
    assert encode_request(msp.MSP_SET_RAW_RC, payload) == wire
    frame = parse_one(wire)
    assert frame.direction == "<" and frame.fields == {"channels": channels}
    # The same sticks given in internal order (R, P, Y, T, AUX1..) with the default map.
    internal = [1500, 1500, 1500, 1000, 2000, 1000, 1000, 1000]
    assert msp.raw_from_internal(internal) == channels


def test_jumbo_reply_300_bytes_by_hand():
    # Payload i & 0xFF for i in 0..299: XOR of 0..255 is 0, XOR of 0..43 is 0 (43 % 4 == 3),
    # so the payload XORs to 0. Header: ff 47 (MSP_DATAFLASH_READ = 71) 2c 01 (300):
    # ff^47 = b8, ^2c = 94, ^01 = 95.
    payload = bytes(i & 0xFF for i in range(300))
    wire = bytes.fromhex("24 4d 3e ff 47 2c 01") + payload + bytes([0x95])
    assert encode_response(msp.MSP_DATAFLASH_READ, payload) == wire
    frame = parse_one(wire)
    assert frame.jumbo and frame.version == 1 and frame.payload == payload
    assert frame.fields == {}  # no layout for this command here
    assert frame.to_bytes() == wire
    # 254 bytes still fit a plain v1 frame, 255 do not.
    assert encode_response(71, bytes(254))[3] == 254
    assert encode_response(71, bytes(255))[3:7] == bytes([0xFF, 71, 0xFF, 0x00])
    with pytest.raises(ValueError, match="jumbo"):
        encode_frame(">", 71, bytes(255), jumbo=False)


def test_v2_request_16_bit_command_by_hand():
    # MSP2_MCU_INFO 0x300C, flag 0, size 0: CRC-8/DVB-S2 over 00 0c 30 00 00, bit by bit:
    # 00 -> 00; 0c -> 18 30 60 c0 55 aa 81 d7; d7^30 = e7 -> 1b 36 6c d8 65 ca 41 82;
    # 82^00 -> d1 77 ee 09 12 24 48 90; 90^00 -> f5 3f 7e fc 2d 5a b4 bd.  CRC = bd.
    wire = bytes.fromhex("24 58 3c 00 0c 30 00 00 bd")
    assert encode_request(msp.MSP2_MCU_INFO, version=2) == wire
    frame = parse_one(wire)
    assert (frame.version, frame.cmd, frame.name, frame.fields) == (2, 0x300C, "MSP2_MCU_INFO", {})
    with pytest.raises(ValueError, match="version=2"):
        encode_request(0x300C)


# -- encoder errors -----------------------------------------------------------------------


def test_encoder_errors_name_the_field_and_value():
    with pytest.raises(ValueError, match=r"roll.*40000"):
        encode_payload("MSP_ATTITUDE", roll=40000, pitch=0, yaw=0)
    with pytest.raises(ValueError, match="yaw"):
        encode_payload("MSP_ATTITUDE", roll=0, pitch=0)
    with pytest.raises(ValueError, match="speed"):
        encode_payload("MSP_ATTITUDE", roll=0, pitch=0, yaw=0, speed=1)
    with pytest.raises(ValueError, match=r"motor\[2\]"):
        encode_payload("MSP_SET_MOTOR", motor=[1000, 1000, 70000, 1000])
    with pytest.raises(ValueError, match="cpuTemp"):  # a later field without the earlier
        encode_payload(
            "MSP_STATUS",
            **{k: v for k, v in decode_payload(101, STATUS_SITL).items() if k != "cpuTemp"},
        )
    with pytest.raises(ValueError, match="flightControllerIdentifier"):
        encode_payload("MSP_FC_VARIANT", flightControllerIdentifier="BTF")
    with pytest.raises(ValueError, match="no payload layout"):
        encode_payload("MSP_DEBUG", x=1)
    with pytest.raises(ValueError, match="MSP_NOPE"):
        encode_payload("MSP_NOPE")
    with pytest.raises(ValueError, match="direction"):
        encode_frame("?", 1)
    with pytest.raises(ValueError, match="cmd"):
        encode_frame(">", 0x10000, version=2)
    with pytest.raises(ValueError, match="flag"):
        encode_frame(">", 1, flag=1)
    with pytest.raises(ValueError, match="flag"):
        encode_frame(">", 1, version=2, flag=256)
    with pytest.raises(ValueError, match="version"):
        encode_frame(">", 1, version=3)
    with pytest.raises(ValueError, match="jumbo"):
        encode_frame(">", 1, version=2, jumbo=True)
    assert encode_payload("MSP_ATTITUDE", roll=-32768, pitch=32767, yaw=0)  # bounds fit
    assert encode_payload(msp.MSP_DEBUG) == b""
    assert msp.command_id("MSP_0x1FFF") == 0x1FFF
    assert msp.command_name(0x1234) == "MSP_0x1234"


def test_decode_frame_rejects_non_frames():
    good = encode_response(msp.MSP_ATTITUDE, bytes(6))
    for bad in (b"", b"$", good[:-1], good[:-1] + bytes([good[-1] ^ 1]), good + b"\x00", b"xx"):
        with pytest.raises(ValueError):
            decode_frame(bad)
    short = encode_response(msp.MSP_ATTITUDE, bytes(5))
    with pytest.raises(ValueError, match="MSP_ATTITUDE payload of 5 bytes"):
        decode_frame(short)
    frame = decode_frame(short, strict=False)
    assert frame.fields == {} and frame.payload == bytes(5) and frame.decode_error


# -- parser rules ---------------------------------------------------------------------------


def test_stray_dollar_is_not_a_frame():
    good = encode_response(msp.MSP_ATTITUDE, bytes(6))
    frames, parser = parse(b"$GPGGA" + good)
    assert [f.raw for f in frames] == [good]
    assert parser.stats.dropped_bytes[UNKNOWN_START] == 6
    assert parser.stats.dropped_bytes[MALFORMED] == 0
    # '$$M...' : the first '$' is junk, the second starts the frame.
    frames, parser = parse(b"$" + good)
    assert [f.raw for f in frames] == [good]
    assert parser.stats.total_dropped_bytes == 1


def test_bad_checksums_rescan():
    good = encode_response(msp.MSP_ATTITUDE, bytes(6))
    v2 = encode_response(msp.MSP_ATTITUDE, bytes(6), version=2)
    bad_v1 = good[:-1] + bytes([good[-1] ^ 0x40])
    bad_v2 = v2[:-1] + bytes([v2[-1] ^ 0x01])
    frames, parser = parse(bad_v1 + bad_v2 + good)
    assert [f.raw for f in frames] == [good]
    assert parser.stats.dropped[BAD_CHECKSUM] == 2
    assert parser.stats.dropped_bytes[BAD_CHECKSUM] == len(bad_v1) + len(bad_v2)


def test_v2_over_v1_inner_checks():
    good = bytes.fromhex("24 4d 3e 09 ff 00 01 00 03 00 00 01 31 b3 77")

    def reframe(v1_payload: bytes) -> bytes:  # a correct outer XOR around any v1 payload
        header = bytes([len(v1_payload), 0xFF])
        return b"$M>" + header + v1_payload + bytes([ref_xor(header + v1_payload)])

    inner = good[5:-1]
    bad_crc = reframe(inner[:-1] + bytes([inner[-1] ^ 0x10]))
    bad_size = reframe(inner[:3] + bytes([4, 0]) + inner[5:])
    too_short = reframe(bytes([0, 1, 0, 0, 0]))  # v1 size 5 < 6
    for wire, reason in ((bad_crc, BAD_CHECKSUM), (bad_size, MALFORMED), (too_short, MALFORMED)):
        frames, parser = parse(wire + good)
        assert [f.raw for f in frames] == [good], reason
        assert parser.stats.dropped[reason] == 1
        assert parser.stats.dropped_bytes[reason] == len(wire)
    # An outer XOR error in a v2-over-v1 frame is a checksum error too.
    frames, parser = parse(good[:-1] + b"\x00")
    assert frames == [] and parser.stats.dropped[BAD_CHECKSUM] == 1


def test_oversized_decided_from_header():
    parser = MspParser(max_payload=16)
    assert parser.feed(b"$M>\x11\x01") == []  # size 17 > 16: rejected before any payload
    assert parser.stats.dropped[OVERSIZED] == 1
    assert parser.feed(b"$X>\x00\x01\x00\x11\x00") == []
    assert parser.stats.dropped[OVERSIZED] == 2
    assert parser.feed(b"$M>\xff\x01\x20\x00") == []  # jumbo 32 > 16
    assert parser.stats.dropped[OVERSIZED] == 3
    assert parser.pending == 0
    ok = encode_response(msp.MSP_RC, bytes(16))
    assert [f.raw for f in parser.feed(ok)] == [ok]


def test_default_limit_takes_betaflights_largest_reply():
    # msp_serial.h with flash: MSP_PORT_OUTBUF_SIZE = 4096 + 16. A full MSP_DATAFLASH_READ
    # reply (msp.c serializeDataflashReadReply) is u32 address, u16 length, u8 compression,
    # then up to 4096 bytes read: 4103 bytes, sent as a jumbo frame.
    payload = struct.pack("<IHB", 0, 4096, 0) + bytes(4096)
    assert parse_one(encode_response(msp.MSP_DATAFLASH_READ, payload)).payload == payload
    assert msp.DEFAULT_MAX_PAYLOAD == 4112
    frames, parser = parse(encode_response(msp.MSP_DATAFLASH_READ, bytes(4113)))
    assert frames == [] and parser.stats.dropped[OVERSIZED] == 1


def test_flight_controller_side_parser():
    fc = MspParser.for_flight_controller()
    request = encode_request(msp.MSP_ATTITUDE)
    error = encode_error(msp.MSP_ATTITUDE)
    jumbo = encode_response(msp.MSP_DATAFLASH_READ, bytes(300))
    big = encode_request(msp.MSP_SET_MOTOR, bytes(194))  # 97 motors: 194 > 192 bytes
    ok = encode_request(msp.MSP_SET_MOTOR, bytes(192))
    frames = fc.feed(error + jumbo + big + ok + request) + fc.flush()
    assert [f.raw for f in frames] == [ok, request]
    assert fc.stats.dropped[MALFORMED] == 1  # '!' is not accepted inbound
    assert fc.stats.dropped[OVERSIZED] == 2  # no jumbo, and the 192-byte inbound limit
    # The default (ground-side) parser takes all of them.
    frames, _ = parse(error + jumbo + big + ok + request)
    assert len(frames) == 5


def test_truncated_at_end_of_stream():
    good = encode_response(msp.MSP_ATTITUDE, bytes(6))
    parser = MspParser()
    assert parser.feed(good + good[:7]) == [parse_one(good)]
    assert parser.pending == 7
    assert parser.flush() == []
    assert parser.stats.dropped_bytes[TRUNCATED] == 7
    assert parser.pending == 0


def test_direction_specific_layouts():
    # MSP_ATTITUDE's layout is its reply; a request carries none.
    assert decode_payload(msp.MSP_ATTITUDE, b"", "<") == {}
    assert decode_payload(msp.MSP_ATTITUDE, bytes(6), "!") == {}
    assert decode_payload(msp.MSP_SET_RAW_RC, b"", ">") == {}  # the ack
    # A BOXIDS request with a page byte has no layout here: fields {}, frame kept.
    frame = parse_one(encode_request(msp.MSP_BOXIDS, b"\x01"))
    assert frame.fields == {} and frame.payload == b"\x01"
    # A reply that does not fit its layout is bad_length, skipped whole.
    frames, parser = parse(encode_response(msp.MSP_ATTITUDE, bytes(5)))
    assert frames == [] and parser.stats.dropped[BAD_LENGTH] == 1


# -- hypothesis: payload codecs ---------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-0x80000000, 0x7FFFFFFF)
latin1 = st.characters(min_codepoint=0, max_codepoint=255)
pstr = st.text(latin1, max_size=20)
vec3 = st.lists(i16, min_size=3, max_size=3)


@st.composite
def layered(draw, required: dict, optional: list[dict], trailing: bool = False):
    """Required fields, then a prefix of the optional groups, then maybe trailing bytes."""
    fields = {k: draw(v) for k, v in required.items()}
    count = draw(st.integers(0, len(optional)))
    for group in optional[:count]:
        fields.update({k: draw(v) for k, v in group.items()})
    if trailing and count == len(optional) and draw(st.booleans()):
        fields["trailing"] = draw(st.binary(min_size=1, max_size=4))
    return fields


def status(profile: dict):
    head = {
        "cycleTime": u16,
        "i2cErrorCount": u16,
        "sensors": u16,
        "flightModeFlags": u32,
        "pidProfileIndex": u8,
        "averageSystemLoadPercent": u16,
        **profile,
        "extraFlightModeFlags": st.binary(max_size=15),
    }
    tail = [
        {"armingDisableFlagsCount": st.sampled_from([26, 29, 30]), "armingDisableFlags": u32},
        {"configStateFlags": u8},
        {"cpuTemp": u16},
        {"controlRateProfileCount": u8},
        {"batteryProfileCount": u8, "batteryProfileIndex": u8},
    ]
    return layered(head, tail, trailing=True)


board_optional = [
    {"boardType": u8},
    {"targetCapabilities": u8},
    {"targetName": pstr},
    {"boardName": pstr},
    {"manufacturerId": pstr},
    {"signature": st.binary(min_size=32, max_size=32)},
    {"mcuTypeId": u8},
    {"configurationState": u8},
    {"gyroSampleRateHz": u16},
    {"configurationProblems": u32},
    {"spiDeviceCount": u8},
    {"i2cDeviceCount": u8},
]
mode_range = st.fixed_dictionaries(
    {"permanentId": u8, "auxChannelIndex": u8, "startStep": u8, "endStep": u8}
)

FIELD_STRATEGIES = {
    msp.MSP_API_VERSION: layered(
        {"mspProtocolVersion": u8, "apiVersionMajor": u8, "apiVersionMinor": u8}, []
    ),
    msp.MSP_FC_VARIANT: layered(
        {"flightControllerIdentifier": st.text(latin1, min_size=4, max_size=4)}, []
    ),
    msp.MSP_FC_VERSION: layered(
        {"versionMajor": u8, "versionMinor": u8, "versionPatchLevel": u8},
        [{"versionString": pstr}],
    ),
    msp.MSP_BOARD_INFO: layered(
        {"boardIdentifier": st.text(latin1, min_size=4, max_size=4), "hardwareRevision": u16},
        board_optional,
        trailing=True,
    ),
    msp.MSP_NAME: layered({"craftName": st.text(latin1, max_size=16)}, []),
    msp.MSP_MODE_RANGES: layered({"modeRanges": st.lists(mode_range, max_size=20)}, []),
    msp.MSP_SET_MODE_RANGE: layered(
        {"index": u8, "permanentId": u8, "auxChannelIndex": u8, "startStep": u8, "endStep": u8},
        [{"modeLogic": u8, "linkedTo": u8}],
    ),
    msp.MSP_FEATURE_CONFIG: layered({"featureMask": u32}, []),
    msp.MSP_RX_MAP: layered({"rcmap": st.lists(u8, min_size=8, max_size=8)}, []),
    msp.MSP_SET_RX_MAP: layered({"rcmap": st.lists(u8, min_size=8, max_size=8)}, []),
    msp.MSP_SET_ARMING_DISABLED: layered(
        {"armingDisabled": u8}, [{"runawayTakeoffPreventionDisabled": u8}]
    ),
    msp.MSP_STATUS: status({"gyroCycleTime": u16}),
    msp.MSP_STATUS_EX: status({"pidProfileCount": u8, "rateProfileIndex": u8}),
    msp.MSP_RAW_IMU: layered({"acc": vec3, "gyro": vec3, "mag": vec3}, []),
    msp.MSP_MOTOR: layered({"motor": st.lists(u16, max_size=8)}, []),
    msp.MSP_RC: layered({"rcData": st.lists(u16, max_size=18)}, []),
    msp.MSP_ATTITUDE: layered({"roll": i16, "pitch": i16, "yaw": i16}, []),
    msp.MSP_ALTITUDE: layered({"altitude": i32, "vario": i16}, []),
    msp.MSP_ANALOG: layered(
        {"legacyBatteryVoltage": u8, "mAhDrawn": u16, "rssi": u16, "amperage": i16},
        [{"batteryVoltage": u16}],
    ),
    msp.MSP_BOXNAMES: layered(
        {"boxNames": st.lists(st.text(latin1.filter(lambda c: c != ";"), max_size=12), max_size=8)},
        [],
    ),
    msp.MSP_BOXIDS: layered({"permanentIds": st.lists(u8, max_size=40)}, []),
    msp.MSP_RC_TUNING: layered(
        {
            k: u8
            for k in (
                "rcRateRoll",
                "rcExpoRoll",
                "rateRoll",
                "ratePitch",
                "rateYaw",
                "tpaRate",
                "thrMid8",
                "thrExpo8",
            )
        }
        | {"tpaBreakpoint": u16}
        | {k: u8 for k in ("rcExpoYaw", "rcRateYaw", "rcRatePitch", "rcExpoPitch")},
        [
            {"throttleLimitType": u8, "throttleLimitPercent": u8},
            {"rateLimitRoll": u16, "rateLimitPitch": u16, "rateLimitYaw": u16},
            {"ratesType": u8},
            {"thrHover8": u8},
        ],
        trailing=True,
    ),
    msp.MSP_PID_ADVANCED: layered(
        {k: u16 for k in ("reserved0", "reserved1", "yawPLimit")}
        | {
            k: u8
            for k in (
                "reserved2",
                "vbatPidCompensation",
                "feedforwardTransition",
                "dtermSetpointWeightLow",
                "reserved3",
                "reserved4",
                "reserved5",
            )
        }
        | {"rateAccelLimit": u16, "yawRateAccelLimit": u16, "levelAngleLimit": u8},
        [],
        trailing=True,
    ),
    msp.MSP_UID: layered({"uid": st.lists(u32, min_size=3, max_size=3)}, []),
    msp.MSP_SET_RAW_RC: layered({"channels": st.lists(u16, max_size=18)}, []),
    msp.MSP_SET_MOTOR: layered({"motor": st.lists(u16, max_size=8)}, []),
}


def test_every_layout_has_a_strategy():
    assert set(FIELD_STRATEGIES) == set(msp._CODECS)


WRITE_COMMANDS = {
    msp.MSP_SET_MODE_RANGE,
    msp.MSP_SET_RX_MAP,
    msp.MSP_SET_ARMING_DISABLED,
    msp.MSP_SET_RAW_RC,
    msp.MSP_SET_MOTOR,
}


@st.composite
def command_and_fields(draw):
    cmd = draw(st.sampled_from(sorted(FIELD_STRATEGIES)))
    return cmd, draw(FIELD_STRATEGIES[cmd])


@settings(max_examples=400, deadline=None)
@given(command_and_fields(), st.sampled_from(["v1", "v2", "v2_in_v1"]))
def test_payload_codecs_round_trip(cmd_fields, variant):
    cmd, fields = cmd_fields
    payload = encode_payload(cmd, **fields)
    direction = "<" if cmd in WRITE_COMMANDS else ">"
    assert decode_payload(cmd, payload, direction) == fields
    assert encode_payload(cmd, **decode_payload(cmd, payload, direction)) == payload
    version = 1 if variant == "v1" else 2
    wire = encode_frame(direction, cmd, payload, version, v2_in_v1=variant == "v2_in_v1")
    frame = parse_one(wire)
    assert frame.fields == fields and frame.name == msp.command_name(cmd)


# -- hypothesis: framing --------------------------------------------------------------------

VARIANTS = ["v1", "v1_jumbo", "v2", "v2_in_v1"]


@st.composite
def frame_specs(draw):
    variant = draw(st.sampled_from(VARIANTS))
    direction = draw(st.sampled_from("<>!"))
    if variant.startswith("v1"):
        cmd = draw(st.integers(0, 254))
        flag = 0
    else:
        cmd = draw(st.integers(0, 0xFFFF))
        flag = draw(u8)
    data = draw(st.binary(max_size=40) | st.binary(min_size=250, max_size=300))
    return variant, direction, cmd, flag, data


def build(spec) -> bytes:
    variant, direction, cmd, flag, payload = spec
    return encode_frame(
        direction,
        cmd,
        payload,
        1 if variant.startswith("v1") else 2,
        flag=flag,
        v2_in_v1=variant == "v2_in_v1",
        jumbo=True if variant == "v1_jumbo" else None,
    )


@settings(max_examples=300, deadline=None)
@given(frame_specs())
def test_every_frame_variant_round_trips_and_matches_reference(spec):
    variant, direction, cmd, flag, payload = spec
    wire = build(spec)
    if variant != "v1_jumbo":  # the reference lays out Betaflight's automatic choice only
        assert wire == ref_frame(direction, cmd, payload, variant, flag)
    frame = parse_one(wire, keep_undecodable=True)
    assert frame.direction == direction and frame.cmd == cmd and frame.payload == payload
    assert frame.flag == flag
    assert frame.version == (1 if variant.startswith("v1") else 2)
    assert frame.v2_in_v1 == (variant == "v2_in_v1")
    v1_payload = len(payload) + 6 if variant == "v2_in_v1" else len(payload)
    assert frame.jumbo == (variant == "v1_jumbo" or (variant != "v2" and v1_payload >= 255))
    assert frame.raw == wire and frame.to_bytes() == wire
    assert decode_frame(wire, strict=False).raw == wire


noise = st.binary(max_size=12) | st.sampled_from([b"$", b"$M", b"$X<", b"$M>\x05", b"#\r\n"])


@st.composite
def streams(draw):
    parts = draw(st.lists(st.tuples(noise, frame_specs()), max_size=6))
    return b"".join(n + build(spec) for n, spec in parts) + draw(noise)


def run_chunked(data: bytes, cuts: list[int], **options):
    parser = MspParser(**options)
    frames, pos = [], 0
    for cut in sorted(cuts):
        frames += parser.feed(data[pos:cut])
        pos = cut
    frames += parser.feed(data[pos:]) + parser.flush()
    return [(f.raw, f.fields, f.decode_error) for f in frames], parser.stats.as_dict()


@settings(max_examples=200, deadline=None)
@given(streams(), st.data())
def test_chunking_does_not_change_output_or_stats(data, draw):
    cuts = draw.draw(st.lists(st.integers(0, len(data)), max_size=8))
    whole = run_chunked(data, [])
    assert run_chunked(data, cuts) == whole
    assert run_chunked(data, list(range(len(data) + 1))) == whole  # byte by byte
    for options in ({"keep_undecodable": True}, {"directions": "<>", "max_payload": 192}):
        assert run_chunked(data, cuts, **options) == run_chunked(data, [], **options)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(frame_specs(), min_size=1, max_size=8),
    st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete"]),
            st.integers(0, 10**6),
            st.integers(1, 255),
        ),
        min_size=1,
        max_size=4,
    ),
)
def test_corruption_loses_only_the_frames_touched(corruption, specs, edits):
    wires = [build(spec) for spec in specs]
    stream, origin = corruption.corrupt(wires, edits)
    frames, parser = parse(stream, keep_undecodable=True)
    got = [f.raw for f in frames]
    # Set aside: examples where a frame came out that is not a sent frame in one piece. An
    # 8-bit check (v1 XOR, v2 CRC-8) lets a corrupted candidate through once in 256, two
    # flips of one value in a v1 frame cancel out, a frame cut short may find its lost last
    # byte at the start of the next one (which it swallows), and the direction byte is
    # outside both checks ('<' flipped to '>' is a valid frame): the protocol's limits, not
    # the parser's. (An edit that repeats the byte beside it, like a '$' inserted after a
    # frame's '$', is set aside too: that frame comes out whole, partly from other bytes.)
    assume(not corruption.forged(got, wires, stream, origin))
    assert got == corruption.intact_frames(
        wires, origin
    )  # every intact frame, in order, and no other
    assert sum(map(len, got)) + parser.stats.total_dropped_bytes == len(stream)


# -- 100,000 random and mutated inputs --------------------------------------------------


def test_random_and_mutated_inputs_never_raise_and_account_every_byte():
    rng = random.Random(0x5350)
    corpus = [
        encode_request(msp.MSP_ATTITUDE),
        encode_response(msp.MSP_ATTITUDE, encode_payload(108, roll=-123, pitch=45, yaw=270)),
        encode_response(msp.MSP_STATUS, STATUS_SITL),
        encode_response(msp.MSP_STATUS, STATUS_SITL, version=2, flag=3),
        encode_response(msp.MSP_BOXIDS, BOXIDS_SITL, version=2, v2_in_v1=True),
        encode_request(msp.MSP_SET_RAW_RC, struct.pack("<8H", *[1500] * 8)),
        encode_response(msp.MSP_DATAFLASH_READ, bytes(range(256)) + bytes(40)),
        encode_response(msp.MSP_DEBUG, bytes(260), version=2, v2_in_v1=True),
        encode_error(0x1FFF, version=2),
        encode_error(98),
        bytes.fromhex("24 4d 3e 09 ff 00 01 00 03 00 00 01 31 b3 77"),
    ]
    alphabet = b"$MX<>!\x00\xff\x01\x05\x06\x09" + bytes(range(0, 256, 17))
    parsers = (
        lambda: MspParser(),
        lambda: MspParser(keep_undecodable=True),
        MspParser.for_flight_controller,
        lambda: MspParser(max_payload=32),
    )
    frames_seen = 0
    for i in range(100_000):
        kind = i % 3
        if kind == 0:
            data = bytes(rng.choices(alphabet, k=rng.randrange(0, 48)))
        else:
            data = bytearray(b"".join(rng.choices(corpus, k=rng.randrange(1, 4))))
            for _ in range(rng.randrange(1, 4)):
                op = rng.randrange(4)
                j = rng.randrange(len(data) or 1)
                if op == 0 and data:
                    data[j] ^= 1 << rng.randrange(8)
                elif op == 1:
                    data.insert(j, rng.choice(alphabet))
                elif op == 2 and data:
                    del data[j]
                else:
                    data = data[: rng.randrange(len(data) + 1)]
            data = bytes(data)
        parser = parsers[i % 4]()
        if i % 7 == 0 and data:
            cut = rng.randrange(len(data))
            frames = parser.feed(data[:cut])
            frames += parser.feed(data[cut:])
        else:
            frames = parser.feed(data)
        accepted = sum(len(f.raw) for f in frames)
        assert accepted + parser.stats.total_dropped_bytes + parser.pending == len(data)
        frames += parser.flush()
        accepted = sum(len(f.raw) for f in frames)
        assert accepted + parser.stats.total_dropped_bytes == len(data), (data.hex(), parser.stats)
        assert parser.pending == 0 and parser.stats.frames == len(frames)
        for f in frames:
            assert f.to_bytes() == f.raw
        frames_seen += len(frames)
    assert frames_seen > 10_000  # the mutated inputs keep many frames intact


# -- cross-check against yamspy (independent MSP implementation) --------------------------


class FakePort:
    """Stands in for yamspy's pyserial port: reads from a buffer, records writes."""

    def __init__(self, data: bytes = b"") -> None:
        self.data = bytearray(data)
        self.written = bytearray()

    def read(self, size: int = 1) -> bytes:
        chunk = bytes(self.data[:size])
        del self.data[:size]
        return chunk

    def write(self, data) -> int:
        self.written += bytes(data)
        return len(data)


@pytest.fixture(scope="module")
def yamspy_board():
    import yamspy

    board = yamspy.MSPy("unused-port", logfilename=None, loglevel="WARNING")  # never opened
    board.INAV = False  # normally learned from MSP_FC_VARIANT in basic_info()
    return board


def yamspy_read(board, wire: bytes) -> dict:
    board.conn = FakePort(wire)
    handler = board.receive_msg()
    assert not handler["crcError"] and not handler["packet_error"], handler
    return handler


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_yamspy_writes_the_same_request_frames(yamspy_board, data):
    # yamspy picks v1 for commands below 255 and v2 above; it writes no jumbo requests
    # (Betaflight reads none), so v1 payloads stay below 255 bytes.
    cmd = data.draw(st.integers(0, 254) | st.integers(256, 0xFFFF))
    version = 1 if cmd < 255 else 2
    big = st.binary(min_size=200, max_size=254 if version == 1 else 300)
    payload = data.draw(st.binary(max_size=40) | big)
    yamspy_board.conn = FakePort()
    yamspy_board.send_RAW_msg(cmd, list(payload))
    assert bytes(yamspy_board.conn.written) == encode_request(cmd, payload, version)


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from(["v1", "v2"]),
    st.integers(1, 254),
    st.binary(max_size=40) | st.binary(min_size=250, max_size=300),
)
def test_yamspy_reads_our_reply_frames(yamspy_board, variant, cmd, payload):
    # yamspy folds a zero flag into its v2 CRC, so flag stays 0 here; v1 covers jumbo.
    wire = encode_response(cmd, payload, 1 if variant == "v1" else 2)
    handler = yamspy_read(yamspy_board, wire)
    assert handler["code"] == cmd
    assert bytes(handler["dataView"] or b"") == payload
    assert handler["messageIsJumboFrame"] == (variant == "v1" and len(payload) >= 255)


# MSP_PID_ADVANCED after levelAngleLimit, as stock Betaflight SITL (master 301d01a) sent it
SITL_PID_ADVANCED_TAIL = bytes.fromhex(
    "000000500000000000010100050078007d00780000282e00002300000f64000001410f5a0700000141460528"
)

YAMSPY_LAYOUTS = [
    msp.MSP_API_VERSION,
    msp.MSP_FC_VARIANT,
    msp.MSP_FC_VERSION,
    msp.MSP_BOARD_INFO,
    msp.MSP_STATUS_EX,
    msp.MSP_RAW_IMU,
    msp.MSP_MOTOR,
    msp.MSP_RC,
    msp.MSP_ATTITUDE,
    msp.MSP_ALTITUDE,
    msp.MSP_ANALOG,
    msp.MSP_BOXIDS,
    msp.MSP_MODE_RANGES,
    msp.MSP_RX_MAP,
    msp.MSP_RC_TUNING,
    msp.MSP_PID_ADVANCED,
]


@st.composite
def yamspy_cases(draw):
    cmd = draw(st.sampled_from(YAMSPY_LAYOUTS))
    fields = draw(FIELD_STRATEGIES[cmd])
    if cmd == msp.MSP_ANALOG:
        fields.setdefault("batteryVoltage", draw(u16))  # yamspy's Betaflight branch reads it
    if cmd == msp.MSP_STATUS_EX:
        fields.setdefault("armingDisableFlagsCount", 30)
        fields.setdefault("armingDisableFlags", draw(u32))
    if cmd == msp.MSP_RC_TUNING:  # yamspy reads through the rate limits (API 1.42 and up)
        for k in ("throttleLimitType", "throttleLimitPercent"):
            fields.setdefault(k, draw(u8))
        for k in ("rateLimitRoll", "rateLimitPitch", "rateLimitYaw"):
            fields.setdefault(k, draw(u16))
    if cmd == msp.MSP_PID_ADVANCED:  # yamspy reads the tail too: stock SITL's
        fields["trailing"] = SITL_PID_ADVANCED_TAIL
    if cmd == msp.MSP_BOARD_INFO:
        # yamspy reads through targetName, then all of boardName..mcuTypeId or nothing.
        if "mcuTypeId" not in fields:
            fields = {k: fields[k] for k in ("boardIdentifier", "hardwareRevision")}
        fields.setdefault("boardType", draw(u8))
        fields.setdefault("targetCapabilities", draw(u8))
        fields.setdefault("targetName", draw(pstr))
    return cmd, fields


@settings(max_examples=300, deadline=None)
@given(yamspy_cases())
def test_yamspy_decodes_our_payloads_to_the_same_values(yamspy_board, case):
    cmd, f = case
    wire = encode_response(cmd, encode_payload(cmd, **f))
    handler = yamspy_read(yamspy_board, wire)
    assume(handler["dataView"])  # yamspy skips empty payloads (an empty motor, RC or box list)
    assert yamspy_board.process_recv_data(handler) >= 0  # negative: yamspy failed
    b = yamspy_board
    if cmd == msp.MSP_API_VERSION:
        assert b.CONFIG["mspProtocolVersion"] == f["mspProtocolVersion"]
        assert b.CONFIG["apiVersion"] == f"{f['apiVersionMajor']}.{f['apiVersionMinor']}.0"
    elif cmd == msp.MSP_FC_VARIANT:
        assert b.CONFIG["flightControllerIdentifier"] == f["flightControllerIdentifier"]
    elif cmd == msp.MSP_FC_VERSION:
        expected = f"{f['versionMajor']}.{f['versionMinor']}.{f['versionPatchLevel']}"
        assert b.CONFIG["flightControllerVersion"] == expected
    elif cmd == msp.MSP_BOARD_INFO:
        assert b.CONFIG["boardIdentifier"] == f["boardIdentifier"]
        assert b.CONFIG["boardVersion"] == f["hardwareRevision"]
        assert b.CONFIG["boardType"] == f["boardType"]
        assert b.CONFIG["commCapabilities"] == f["targetCapabilities"]
        assert b.CONFIG["targetName"] == f["targetName"]
        if "mcuTypeId" in f:
            assert b.CONFIG["boardName"] == f["boardName"]
            assert b.CONFIG["manufacturerId"] == f["manufacturerId"]
            assert bytes(b.CONFIG["signature"]) == f["signature"]
            assert b.CONFIG["mcuTypeId"] == f["mcuTypeId"]
    elif cmd == msp.MSP_STATUS_EX:
        c = b.CONFIG
        assert (c["cycleTime"], c["i2cError"], c["activeSensors"]) == (
            f["cycleTime"],
            f["i2cErrorCount"],
            f["sensors"],
        )
        assert (c["mode"], c["profile"], c["cpuload"]) == (
            f["flightModeFlags"],
            f["pidProfileIndex"],
            f["averageSystemLoadPercent"],
        )
        assert (c["numProfiles"], c["rateProfile"]) == (f["pidProfileCount"], f["rateProfileIndex"])
        assert bytes(c["flightModeFlags"]) == f["extraFlightModeFlags"]
        assert c["armingDisableCount"] == f["armingDisableFlagsCount"]
        assert c["armingDisableFlags"] == f["armingDisableFlags"]
    elif cmd == msp.MSP_RAW_IMU:
        assert b.SENSOR_DATA["accelerometer"] == f["acc"]
        assert b.SENSOR_DATA["gyroscope"] == f["gyro"]
        assert b.SENSOR_DATA["magnetometer"] == f["mag"]
    elif cmd == msp.MSP_MOTOR:
        assert f["motor"] == b.MOTOR_DATA
    elif cmd == msp.MSP_RC:
        assert b.RC["channels"] == f["rcData"]
    elif cmd == msp.MSP_ATTITUDE:
        assert b.SENSOR_DATA["kinematics"] == [f["roll"] / 10, f["pitch"] / 10, f["yaw"]]
    elif cmd == msp.MSP_ALTITUDE:
        assert b.SENSOR_DATA["altitude"] == round(f["altitude"] / 100, 2)
    elif cmd == msp.MSP_ANALOG:
        a = b.ANALOG
        assert (a["mAhdrawn"], a["rssi"]) == (f["mAhDrawn"], f["rssi"])
        assert a["amperage"] == f["amperage"] / 100
        assert a["voltage"] == f["batteryVoltage"] / 100
    elif cmd == msp.MSP_BOXIDS:
        assert f["permanentIds"] == b.AUX_CONFIG_IDS
    elif cmd == msp.MSP_MODE_RANGES:
        assert [
            (r["id"], r["auxChannelIndex"], r["range"]["start"], r["range"]["end"])
            for r in b.MODE_RANGES
        ] == [
            (
                r["permanentId"],
                r["auxChannelIndex"],
                900 + 25 * r["startStep"],
                900 + 25 * r["endStep"],
            )
            for r in f["modeRanges"]
        ]
    elif cmd == msp.MSP_RX_MAP:
        assert f["rcmap"] == b.RC_MAP
    elif cmd == msp.MSP_RC_TUNING:  # yamspy divides the rates by 100
        t = b.RC_TUNING
        assert (t["RC_RATE"], t["RC_EXPO"]) == (round(f["rcRateRoll"] / 100, 2),
                                                round(f["rcExpoRoll"] / 100, 2))  # fmt: skip
        assert [t["roll_rate"], t["pitch_rate"], t["yaw_rate"]] == [
            round(f[k] / 100, 2) for k in ("rateRoll", "ratePitch", "rateYaw")
        ]
        assert (t["rcYawRate"], t["rcPitchRate"], t["RC_PITCH_EXPO"], t["RC_YAW_EXPO"]) == tuple(
            round(f[k] / 100, 2) for k in ("rcRateYaw", "rcRatePitch", "rcExpoPitch", "rcExpoYaw")
        )
        assert t["dynamic_THR_breakpoint"] == f["tpaBreakpoint"]
        assert t["throttleLimitPercent"] == f["throttleLimitPercent"]
    elif cmd == msp.MSP_PID_ADVANCED:
        a = b.ADVANCED_TUNING
        assert a["levelAngleLimit"] == f["levelAngleLimit"]
        assert (a["pidMaxVelocity"], a["pidMaxVelocityYaw"]) == (
            f["rateAccelLimit"],
            f["yawRateAccelLimit"],
        )
    else:
        raise AssertionError(cmd)
