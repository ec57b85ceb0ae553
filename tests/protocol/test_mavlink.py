"""MAVLink helpers against the MAVLink serialization spec, captured frames and pymavlink.

Independent references used here:

- the MAVLink 2 frame layout and the X.25 checksum (CRC-16/MCRF4XX, the spec's
  ``crc_accumulate``), written out below and checked against the CRC catalogue's check value;
- the published message ids and CRC_EXTRA values (protocols.md §5.3 for the HIL messages);
- wire layouts from protocols.md §5.3 unpacked with ``struct``;
- frames produced by other implementations: MAVLink 1 frames logged from an APM flight
  controller and its GCS (5imx.com forum thread 697159, page 21) and MAVLink 2 frames from
  the tests of stephendade/Rpanion-server (mavlink/mavManager.test.js, JavaScript mavgen);
- a separately constructed ``pymavlink.dialects.v20.common.MAVLink`` for the round trips.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common
from pymavlink.generator import mavcrc

from protocol import mavlink as mv
from protocol.stream import BAD_CHECKSUM, MALFORMED, TRUNCATED, UNKNOWN_START

# -- independent references --------------------------------------------------------------


def x25(data: bytes, crc: int = 0xFFFF) -> int:
    """The MAVLink checksum, as the spec's crc_accumulate writes it."""
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


# name: (message id, CRC_EXTRA) as published in the MAVLink common dialect.
PUBLISHED = {
    "HEARTBEAT": (0, 50),
    "SYS_STATUS": (1, 124),
    "GPS_RAW_INT": (24, 24),
    "SCALED_IMU": (26, 170),
    "ATTITUDE": (30, 39),
    "GLOBAL_POSITION_INT": (33, 104),
    "RC_CHANNELS_OVERRIDE": (70, 124),
    "COMMAND_LONG": (76, 152),
    "COMMAND_ACK": (77, 143),
    "HIL_ACTUATOR_CONTROLS": (93, 47),
    "HIL_SENSOR": (107, 108),
    "HIL_GPS": (113, 124),
    "HIL_STATE_QUATERNION": (115, 4),
}

# protocols.md §5.3 wire layouts (the payload, zero-extended to the full length). Its
# "<QffffiiihhhHHhhh" for HIL_STATE_QUATERNION is pymavlink's native_format, where an array
# is one letter: attitude_quaternion is float[4], so the struct format is "<Q4f3f3i3h2H3h"
# (64 bytes, the wire size the same table gives).
WIRE_LAYOUT = {
    "HIL_SENSOR": "<QfffffffffffffIB",
    "HIL_GPS": "<QiiiHHHhhhHBBBH",
    "HIL_STATE_QUATERNION": "<Q4f3f3i3h2H3h",
    "HIL_ACTUATOR_CONTROLS": "<QQ16fB",
}


def payload_of(frame: bytes) -> bytes:
    assert frame[0] == 0xFD
    signed = frame[2] & 1
    return frame[10 : len(frame) - 2 - (13 if signed else 0)]


def unpack_wire(name: str, frame: bytes) -> tuple:
    layout = struct.Struct(WIRE_LAYOUT[name])
    payload = payload_of(frame)
    return layout.unpack(payload + bytes(layout.size - len(payload)))


def pymavlink_parse(data: bytes) -> list:
    """A parser of pymavlink's own, built here independently of protocol.mavlink."""
    mav = common.MAVLink(None)
    mav.robust_parsing = True
    out = mav.parse_buffer(data) or []
    return [m for m in out if m.get_type() != "BAD_DATA"]


def pymavlink_pack(msg, system_id: int = 7, component_id: int = 3, seq: int = 0) -> bytes:
    mav = common.MAVLink(None, system_id, component_id)
    mav.seq = seq
    return msg.pack(mav)


# -- the checksum and the known frames ----------------------------------------------------


def test_reference_checksum_matches_catalogue_and_pymavlink():
    assert x25(b"123456789") == 0x6F91  # CRC-16/MCRF4XX check value
    assert mavcrc.x25crc(b"123456789").crc == 0x6F91


def test_known_heartbeat_frame_byte_by_byte():
    codec = mv.MavlinkCodec(42, 1)
    msg = mv.heartbeat(
        type=2, autopilot=12, base_mode=0x81, custom_mode=0x0004_0000, system_status=4
    )
    frame = codec.encode(msg)
    payload = struct.pack("<I", 0x0004_0000) + bytes([2, 12, 0x81, 4, 3])
    header = bytes([0xFD, 9, 0x00, 0x00, 0, 42, 1, 0x00, 0x00, 0x00])
    crc = x25(header[1:] + payload + bytes([50]))
    assert frame == header + payload + struct.pack("<H", crc)
    second = codec.encode(msg)
    assert second[4] == 1  # seq
    assert second[:4] + second[5:-2] == frame[:4] + frame[5:-2]
    assert struct.unpack("<H", second[-2:])[0] == x25(second[1:-2] + bytes([50]))


def test_trailing_zero_truncation_and_24_bit_message_id():
    codec = mv.MavlinkCodec(1, 1)
    ack = codec.encode(mv.command_ack(400, 0))  # MAV_CMD_COMPONENT_ARM_DISARM, ACCEPTED
    assert ack[1] == 2 and ack[10:12] == b"\x90\x01"  # only the non-zero prefix is sent
    assert ack[7:10] == bytes([77, 0, 0])
    assert struct.unpack("<H", ack[-2:])[0] == x25(ack[1:-2] + bytes([143]))
    (decoded,) = pymavlink_parse(ack)
    assert (decoded.command, decoded.result, decoded.target_system) == (400, 0, 0)

    drone_id = codec.encode(
        "OPEN_DRONE_ID_BASIC_ID",
        target_system=0,
        target_component=0,
        id_or_mac=bytes(20),
        id_type=1,  # MAV_ODID_ID_TYPE_SERIAL_NUMBER
        ua_type=2,  # MAV_ODID_UA_TYPE_HELICOPTER_OR_MULTIROTOR
        uas_id=b"CQ-0001".ljust(20, b"\x00"),
    )
    assert drone_id[7:10] == bytes([0x64, 0x32, 0x00])  # msgid 12900, 24 bits little-endian
    (decoded,) = pymavlink_parse(drone_id)
    assert decoded.get_type() == "OPEN_DRONE_ID_BASIC_ID"
    assert bytes(decoded.uas_id[:7]) == b"CQ-0001" and decoded.ua_type == 2


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_every_message_frame_carries_published_id_and_crc_extra(name):
    msgid, extra = PUBLISHED[name]
    frame = mv.MavlinkCodec(3, 1).encode(SAMPLES[name]())
    assert frame[0] == 0xFD and len(frame) == 12 + frame[1]
    assert frame[7] | frame[8] << 8 | frame[9] << 16 == msgid
    assert struct.unpack("<H", frame[-2:])[0] == x25(frame[1:-2] + bytes([extra]))


# -- frames from other implementations ----------------------------------------------------

# APM (ArduPilot) and its GCS, MAVLink 1, as logged on the serial link (5imx.com).
APM_V1 = [
    ("FE 09 66 FF BE 00 00000000 06 03 00 00 03 79ED", "HEARTBEAT", (255, 190, 0x66),
     {"custom_mode": 0, "type": 6, "autopilot": 3, "base_mode": 0, "system_status": 0,
      "mavlink_version": 3}),
    ("FE 09 13 01 01 00 10000000 01 03 11 02 03 D596", "HEARTBEAT", (1, 1, 0x13),
     {"custom_mode": 16, "type": 1, "autopilot": 3, "base_mode": 17, "system_status": 2,
      "mavlink_version": 3}),
    ("FE 1F 14 01 01 01 0FFCFFFF 0F000000 0FFCFFFF 0000 6027 FFFF 0000 0000 0000 0000 0000"
     " 0000 FF 925A", "SYS_STATUS", (1, 1, 0x14),
     {"onboard_control_sensors_present": 0xFFFFFC0F, "onboard_control_sensors_enabled": 15,
      "onboard_control_sensors_health": 0xFFFFFC0F, "load": 0, "voltage_battery": 10080,
      "current_battery": -1, "battery_remaining": -1, "drop_rate_comm": 0, "errors_comm": 0}),
]  # fmt: skip

# MAVLink 2 frames from Rpanion-server's tests (JavaScript mavgen output).
NODE_V2 = [
    ("fd 09 00 00 07 2a 96 000000 44000000 05 03 2d 0d 02 7efd", "HEARTBEAT", (42, 150, 7),
     {"type": 5, "autopilot": 3, "base_mode": 0x2D, "custom_mode": 0x44}),
    # compat_flags = 0x01, unknown to the receiver, must be ignored; base_mode armed bit set
    ("fd 09 00 01 07 2a 96 000000 44000000 05 03 8d 0d 02 4c4f", "HEARTBEAT", (42, 150, 7),
     {"type": 5, "base_mode": 0x8D}),
    ("fd 21 00 00 00 00 bf 4c0000 0000803f" + " 00000000" * 6 + " f600 00 00 01 bbe3",
     "COMMAND_LONG", (0, 191, 0),
     {"command": 246, "param1": 1.0, "param2": 0.0, "target_system": 0, "confirmation": 1}),
    ("fd 09 00 00 00 00 bf 4d0000 0000 00 00 00000000 ff c51b", "COMMAND_ACK", (0, 191, 0),
     {"command": 0, "result": 0, "target_system": 255, "target_component": 0}),
]  # fmt: skip


def _check_vector(msg, name, header, fields):
    assert msg.get_type() == name
    info = mv.message_header(msg)
    assert (info["system_id"], info["component_id"], info["seq"]) == header
    values = mv.message_to_dict(msg)
    for key, value in fields.items():
        assert values[key] == value, key


def test_captured_frames_from_other_implementations_decode():
    data = b"".join(bytes.fromhex(hexstr) for hexstr, *_ in APM_V1 + NODE_V2)
    codec = mv.MavlinkCodec(255, 190)
    out = codec.parse_all(data)
    assert len(out) == len(APM_V1) + len(NODE_V2)
    for msg, (hexstr, name, header, fields) in zip(out, APM_V1 + NODE_V2, strict=True):
        _check_vector(msg, name, header, fields)
        assert bytes(msg.get_msgbuf()) == bytes.fromhex(hexstr)
    assert [mv.message_header(m)["version"] for m in out] == [1, 1, 1, 2, 2, 2, 2]
    assert mv.message_header(out[4])["compat_flags"] == 1
    assert codec.stats.mavlink1_frames == 3
    assert codec.stats.total_dropped_bytes == 0


def test_mavlink1_frames_ignored_when_not_accepted():
    v1 = b"".join(bytes.fromhex(h) for h, *_ in APM_V1)
    v2 = bytes.fromhex(NODE_V2[0][0])
    codec = mv.MavlinkCodec(255, 190, accept_mavlink1=False)
    out = codec.parse_all(v1 + v2)
    assert [m.get_type() for m in out] == ["HEARTBEAT"]
    assert codec.stats.dropped_bytes[UNKNOWN_START] == len(v1)


# -- round trips through pymavlink for every message the project uses ---------------------

SAMPLES = {
    "HEARTBEAT": lambda: mv.heartbeat(type=2, autopilot=0, base_mode=0x80, system_status=4),
    "SYS_STATUS": lambda: mv.sys_status(
        onboard_control_sensors_present=0x20_0001,
        onboard_control_sensors_enabled=0x1,
        onboard_control_sensors_health=0x20_0001,
        load=512,
        voltage_battery=7400,
        current_battery=1250,
        battery_remaining=63,
        errors_count=(1, 2, 3, 4),
    ),
    "GPS_RAW_INT": lambda: mv.gps_raw_int(
        1_700_000_000_123_456,
        3,
        473_977_418,
        85_455_939,
        488_123,
        eph=121,
        epv=180,
        vel=152,
        cog=9000,
        satellites_visible=11,
        h_acc=1500,
        yaw=36000,
    ),
    "SCALED_IMU": lambda: mv.scaled_imu(
        123_456,
        xacc=-12,
        yacc=4,
        zacc=-1003,
        xgyro=17,
        ygyro=-9,
        zgyro=2,
        xmag=210,
        temperature=2512,
    ),
    "ATTITUDE": lambda: mv.attitude(98_765, 0.125, -0.25, 3.0, 0.5, -1.5, 0.0078125),
    "GLOBAL_POSITION_INT": lambda: mv.global_position_int(
        98_765,
        lat=-339_000_001,
        lon=1_512_000_002,
        alt=35_000,
        relative_alt=2_500,
        vx=-150,
        vy=20,
        vz=-5,
        hdg=27000,
    ),
    "RC_CHANNELS_OVERRIDE": lambda: mv.rc_channels_override(1, 1, [1500, 1500, 1100, 1500, 2000]),
    "COMMAND_LONG": lambda: mv.command_long(1, 1, 400, [1.0, 21196.0]),
    "COMMAND_ACK": lambda: mv.command_ack(22, 0, target_system=255, target_component=190),
    "HIL_ACTUATOR_CONTROLS": lambda: mv.hil_actuator_controls(
        4_000, [0.5, 0.25, 0.75, 1.0], mode=129, flags=1
    ),
    "HIL_SENSOR": lambda: mv.hil_sensor(
        4_000,
        accel=(0.25, -0.5, -9.8125),
        gyro=(0.015625, 0.0, -0.03125),
        mag=(0.21875, 0.015625, 0.4375),
        abs_pressure=1013.25,
        pressure_alt=12.5,
        temperature=25.0,
    ),
    "HIL_GPS": lambda: mv.hil_gps(
        8_000,
        3,
        473_977_418,
        85_455_939,
        488_123,
        eph=80,
        epv=120,
        vel=300,
        vn=300,
        ve=-4,
        vd=1,
        cog=35999,
        satellites_visible=12,
    ),
    "HIL_STATE_QUATERNION": lambda: mv.hil_state_quaternion(
        8_000,
        attitude_quaternion=(0.5, 0.5, 0.5, 0.5),
        rollspeed=0.25,
        pitchspeed=-0.125,
        yawspeed=1.0,
        lat=473_977_418,
        lon=85_455_939,
        alt=488_123,
        vx=100,
        vy=-200,
        vz=3,
        xacc=0,
        yacc=-1,
        zacc=-1000,
        ind_airspeed=1000,
        true_airspeed=1010,
    ),
}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_builder_round_trip_through_independent_pymavlink(name):
    msg = SAMPLES[name]()
    expected = mv.message_to_dict(msg)
    frame = mv.MavlinkCodec(9, 1).encode(msg)
    (theirs,) = pymavlink_parse(frame)
    assert theirs.get_type() == name
    assert mv.message_to_dict(theirs) == expected
    assert (theirs.get_srcSystem(), theirs.get_srcComponent(), theirs.get_seq()) == (9, 1, 0)
    # and back: pymavlink's bytes into our parser
    ours = mv.MavlinkCodec(200, 1).feed(pymavlink_pack(theirs, seq=77))
    assert len(ours) == 1 and mv.message_to_dict(ours[0]) == expected
    assert mv.message_header(ours[0])["seq"] == 77


INT_LIMITS = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


@st.composite
def message_fields(draw, name):
    """Any valid field values of ``name``, from pymavlink's field tables (floats exact in
    float32, NaN left out only because NaN != NaN)."""
    cls = getattr(common, f"MAVLink_{name.lower()}_message")
    arrays = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    fields = {}
    for fname, ctype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        if ctype in INT_LIMITS:
            scalar = st.integers(*INT_LIMITS[ctype])
        else:
            scalar = st.floats(width=32, allow_nan=False)
        if arrays[fname]:
            n = arrays[fname]
            value = draw(st.lists(scalar, min_size=n, max_size=n))
        else:
            value = draw(scalar)
        fields[fname] = value
    return fields


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_any_valid_fields_round_trip_both_ways(data):
    name = data.draw(st.sampled_from(sorted(PUBLISHED)))
    fields = data.draw(message_fields(name))
    seq_sys = data.draw(st.integers(1, 255))
    frame = mv.MavlinkCodec(seq_sys, 1).encode(name, **fields)
    (theirs,) = pymavlink_parse(frame)
    assert mv.message_to_dict(theirs) == fields
    cls = getattr(common, f"MAVLink_{name.lower()}_message")
    ours = mv.MavlinkCodec(1, 1).feed(pymavlink_pack(cls(**fields)))
    assert mv.message_to_dict(ours[0]) == fields


def test_nan_params_survive():
    frame = mv.MavlinkCodec(1, 1).encode(
        mv.command_long(1, 1, 178, [1.0, math.nan, -1.0])  # MAV_CMD_DO_CHANGE_SPEED
    )
    (theirs,) = pymavlink_parse(frame)
    assert theirs.param1 == 1.0 and math.isnan(theirs.param2) and theirs.param3 == -1.0


def test_encode_accepts_pymavlink_messages_and_decoded_ones():
    codec = mv.MavlinkCodec(5, 1)
    made_by_pymavlink = common.MAVLink_attitude_message(10, 0.5, 0.25, -0.125, 0.0, 1.0, 2.0)
    frame = codec.encode(made_by_pymavlink)
    (decoded,) = mv.MavlinkCodec(6, 1).feed(frame)
    assert mv.message_to_dict(decoded) == mv.message_to_dict(made_by_pymavlink)
    # re-sending a decoded message reproduces its payload under the new header
    again = mv.MavlinkCodec(7, 2).encode(decoded)
    assert payload_of(again) == payload_of(frame) and again[5:7] == bytes([7, 2])
    text = mv.MavlinkCodec(5, 1).encode("STATUSTEXT", severity=4, text=b"EKF ok\x00")
    (status,) = mv.MavlinkCodec(6, 1).feed(text)
    assert status.text == "EKF ok"
    assert payload_of(mv.MavlinkCodec(5, 1).encode(status)) == payload_of(text)


# -- builder semantics --------------------------------------------------------------------


def test_hil_sensor_fields_updated_groups():
    accel_only = mv.hil_sensor(1, accel=(0.0, 0.0, -9.81))
    assert accel_only.fields_updated == 0b111
    full = mv.hil_sensor(
        1,
        accel=(0, 0, -9.81),
        gyro=(0, 0, 0),
        mag=(0.2, 0, 0.4),
        abs_pressure=1013.25,
        pressure_alt=0.0,
        temperature=20.0,
        diff_pressure=0.0,
    )
    assert full.fields_updated == 0b111 | 0b111000 | 0b111000000 | 0b1101000000000 | 1 << 10
    baro_only = mv.hil_sensor(1, abs_pressure=1000.0, pressure_alt=110.0, temperature=15.0)
    assert baro_only.fields_updated == 0b1101000000000
    assert mv.hil_sensor(1, gyro=(1, 2, 3), reset=True).fields_updated == 0x8000_0000 | 0b111000
    with pytest.raises(ValueError, match="barometer group"):
        mv.hil_sensor(1, abs_pressure=1013.25)
    with pytest.raises(ValueError, match=r"HIL_SENSOR\.gyro = \(1, 2\)"):
        mv.hil_sensor(1, gyro=(1, 2))

    frame = mv.MavlinkCodec(1, 1).encode(
        mv.hil_sensor(
            123_456_789,
            accel=(0.5, -0.25, -9.75),
            gyro=(0.125, 0.0, -0.5),
            abs_pressure=1000.5,
            pressure_alt=111.25,
            temperature=21.5,
            sensor_id=1,
        )
    )
    assert frame[1] == 65
    wire = unpack_wire("HIL_SENSOR", frame)
    assert wire == (
        123_456_789, 0.5, -0.25, -9.75, 0.125, 0.0, -0.5, 0.0, 0.0, 0.0,
        1000.5, 0.0, 111.25, 21.5, 0b111 | 0b111000 | 0b1101000000000, 1,
    )  # fmt: skip


def test_hil_gps_unknown_sentinels_on_the_wire():
    frame = mv.MavlinkCodec(1, 1).encode(mv.hil_gps(5_000, 3, 473_977_418, 85_455_939, 488_000))
    wire = unpack_wire("HIL_GPS", frame)
    time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix, sats, sensor_id, yaw = wire
    assert (time_usec, lat, lon, alt, fix) == (5_000, 473_977_418, 85_455_939, 488_000, 3)
    assert (eph, epv, vel, cog) == (65535, 65535, 65535, 65535)
    assert (sats, sensor_id, yaw) == (255, 0, 0)
    assert (vn, ve, vd) == (0, 0, 0)
    with pytest.raises(ValueError, match=r"HIL_GPS\.cog = 36000"):
        mv.hil_gps(0, 3, 0, 0, 0, cog=36000)
    with pytest.raises(ValueError, match=r"HIL_GPS\.lat = 900000001"):
        mv.hil_gps(0, 3, 900_000_001, 0, 0)
    with pytest.raises(ValueError, match=r"HIL_GPS\.fix_type = 9"):
        mv.hil_gps(0, 9, 0, 0, 0)


def test_hil_state_quaternion_and_actuator_controls_wire_layout():
    frame = mv.MavlinkCodec(1, 1).encode(SAMPLES["HIL_STATE_QUATERNION"]())
    wire = unpack_wire("HIL_STATE_QUATERNION", frame)
    assert wire[:5] == (8_000, 0.5, 0.5, 0.5, 0.5)
    assert wire[5:] == (
        0.25, -0.125, 1.0, 473_977_418, 85_455_939, 488_123, 100, -200, 3, 1000, 1010, 0, -1,
        -1000,
    )  # fmt: skip
    with pytest.raises(ValueError, match="unit norm"):
        mv.hil_state_quaternion(
            0, attitude_quaternion=(1, 1, 0, 0), rollspeed=0, pitchspeed=0, yawspeed=0,
            lat=0, lon=0, alt=0, vx=0, vy=0, vz=0, xacc=0, yacc=0, zacc=0,
        )  # fmt: skip

    actuators = mv.MavlinkCodec(1, 1).encode(SAMPLES["HIL_ACTUATOR_CONTROLS"]())
    time_usec, flags, *controls, mode = unpack_wire("HIL_ACTUATOR_CONTROLS", actuators)
    assert (time_usec, flags, mode) == (4_000, 1, 129)
    assert controls == [0.5, 0.25, 0.75, 1.0] + [0.0] * 12
    with pytest.raises(ValueError, match="at most 16"):
        mv.hil_actuator_controls(0, [0.0] * 17, mode=0)


def test_rc_channels_override_sentinels():
    R, IGN = mv.RcOverride.RELEASE, mv.RcOverride.IGNORE
    channels = [1500, 1501, 1000, 2000, None, R, IGN, 1200, 1800, R, None]
    msg = mv.rc_channels_override(1, 0, channels)
    raw = [getattr(msg, f"chan{i}_raw") for i in range(1, 19)]
    assert raw[:8] == [1500, 1501, 1000, 2000, 65535, 0, 65535, 1200]
    assert raw[8:] == [1800, 65534] + [0] * 8
    (decoded,) = mv.MavlinkCodec(1, 1).feed(mv.MavlinkCodec(2, 1).encode(msg))
    assert mv.rc_override_channels(decoded) == [
        1500, 1501, 1000, 2000, IGN, R, IGN, 1200, 1800, R, *[IGN] * 8,
    ]  # fmt: skip
    # ignored extension channels are zeros, truncated off the wire
    eight = mv.MavlinkCodec(1, 1).encode(mv.rc_channels_override(1, 1, [1500] * 8))
    assert eight[1] == 18  # 8 × u16 + target_system + target_component
    for bad, field in ((0, "chan1_raw"), (3000, "chan1_raw"), (1500.0, "chan1_raw")):
        with pytest.raises(ValueError, match=rf"RC_CHANNELS_OVERRIDE\.{field} = {bad!r}"):
            mv.rc_channels_override(1, 1, [bad])
    with pytest.raises(ValueError, match="at most 18"):
        mv.rc_channels_override(1, 1, [1500] * 19)


def test_other_builders_sentinels_and_checks():
    sys = mv.sys_status()
    assert (sys.voltage_battery, sys.current_battery, sys.battery_remaining) == (65535, -1, -1)
    position = mv.global_position_int(0, lat=0, lon=0, alt=0, relative_alt=0, vx=0, vy=0, vz=0)
    assert position.hdg == 65535
    assert mv.gps_raw_int(0, 0, 0, 0, 0).satellites_visible == 255
    assert mv.scaled_imu(0, xacc=0, yacc=0, zacc=0, xgyro=0, ygyro=0, zgyro=0).temperature == 0
    imu_at_zero = mv.scaled_imu(0, xacc=0, yacc=0, zacc=0, xgyro=0, ygyro=0, zgyro=0, temperature=0)
    assert imu_at_zero.temperature == 1  # 0 means "no sensor", so 0.00 °C is sent as 0.01 °C
    hb = mv.heartbeat()
    assert (hb.type, hb.autopilot, hb.system_status, hb.mavlink_version) == (2, 0, 3, 3)
    with pytest.raises(ValueError, match=r"HEARTBEAT\.type = 999"):
        mv.heartbeat(type=999)
    with pytest.raises(ValueError, match=r"COMMAND_ACK\.result = 42"):
        mv.command_ack(400, 42)
    with pytest.raises(ValueError, match=r"SYS_STATUS\.load = 1001"):
        mv.sys_status(load=1001)
    with pytest.raises(ValueError, match=r"GLOBAL_POSITION_INT\.hdg = 36000"):
        mv.global_position_int(0, lat=0, lon=0, alt=0, relative_alt=0, vx=0, vy=0, vz=0, hdg=36000)
    with pytest.raises(ValueError, match=r"SCALED_IMU\.xacc = 40000"):
        mv.scaled_imu(0, xacc=40000, yacc=0, zacc=0, xgyro=0, ygyro=0, zgyro=0)
    with pytest.raises(ValueError, match="seven"):
        mv.command_long(1, 1, 400, [0.0] * 8)


# -- argument checks at the boundary ------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "fields", "pattern"),
    [
        ("NOT_A_MESSAGE", {}, "unknown MAVLink message name 'NOT_A_MESSAGE'"),
        ("heartbeat", {}, "unknown MAVLink message name 'heartbeat'"),
        ("ATTITUDE", {"time_boot_ms": 0}, r"ATTITUDE\.roll is required"),
        ("COMMAND_ACK", {"command": 1, "result": 0, "color": 1}, "has no field 'color'"),
        ("COMMAND_ACK", {"command": 65536, "result": 0}, r"command = 65536: out of range"),
        ("COMMAND_ACK", {"command": -1, "result": 0}, r"command = -1: out of range"),
        ("COMMAND_ACK", {"command": 1.0, "result": 0}, r"command = 1\.0: uint16_t needs an int"),
        ("COMMAND_ACK", {"command": "1", "result": 0}, r"command = '1': uint16_t needs an int"),
        ("COMMAND_ACK", {"command": 1, "result": 0, "result_param2": 2**31}, "int32_t"),
        ("HIL_ACTUATOR_CONTROLS", {"time_usec": 0, "controls": [0.0] * 15, "mode": 0, "flags": 0},
         r"controls = .*exactly 16"),
        ("HIL_ACTUATOR_CONTROLS", {"time_usec": 0, "controls": [0.0] * 15 + ["x"], "mode": 0,
                                   "flags": 0}, r"controls\[15\] = 'x'"),
        ("HIL_SENSOR", {"time_usec": -1}, r"time_usec = -1"),
        ("ATTITUDE", {"time_boot_ms": 0, "roll": 4e38, "pitch": 0, "yaw": 0, "rollspeed": 0,
                      "pitchspeed": 0, "yawspeed": 0}, r"roll = 4e\+38: beyond the float32"),
        ("ATTITUDE", {"time_boot_ms": 0, "roll": "0", "pitch": 0, "yaw": 0, "rollspeed": 0,
                      "pitchspeed": 0, "yawspeed": 0}, r"roll = '0': float needs a number"),
        ("STATUSTEXT", {"severity": 1, "text": "x" * 51}, r"text = 'x+': longer than char\[50\]"),
        ("STATUSTEXT", {"severity": 1, "text": "Höhe"}, "must be ASCII"),
    ],
)  # fmt: skip
def test_bad_values_raise_value_error_naming_field_and_value(name, fields, pattern):
    with pytest.raises(ValueError, match=pattern):
        mv.MavlinkCodec(1, 1).encode(name, **fields)


def test_codec_argument_checks():
    for bad in (0, 256, -1, 1.0, "1"):
        with pytest.raises(ValueError, match="system_id"):
            mv.MavlinkCodec(bad, 1)
        with pytest.raises(ValueError, match="component_id"):
            mv.MavlinkCodec(1, bad)
        with pytest.raises(ValueError, match="system_id"):
            mv.MavlinkCodec(1, 1).encode_as(bad, 1, mv.heartbeat())
    with pytest.raises(ValueError, match="message name or a pymavlink message"):
        mv.MavlinkCodec(1, 1).encode(42)
    with pytest.raises(ValueError, match="not with a message object"):
        mv.MavlinkCodec(1, 1).encode(mv.heartbeat(), type=1)


def test_numpy_numbers_are_accepted():
    frame = mv.MavlinkCodec(1, 1).encode(
        mv.attitude(np.uint32(7), np.float32(0.5), np.float64(-0.25), 0.0, 0.0, 0.0, 0.0)
    )
    (theirs,) = pymavlink_parse(frame)
    assert (theirs.time_boot_ms, theirs.roll, theirs.pitch) == (7, 0.5, -0.25)


# -- sequence numbers per source ------------------------------------------------------------


def test_gateway_sequence_numbers_per_system():
    gateway = mv.MavlinkCodec(250, 1)
    frames = [
        gateway.encode_as(1, 1, mv.heartbeat()),
        gateway.encode_as(2, 1, mv.heartbeat()),
        gateway.encode_as(1, 1, mv.attitude(0, 0, 0, 0)),
        gateway.encode(mv.heartbeat(type=6, autopilot=8)),
        gateway.encode_as(1, 1, mv.command_ack(400, 0)),
        gateway.encode_as(2, 1, mv.heartbeat()),
        gateway.encode_as(1, 191, mv.heartbeat(type=18, autopilot=8)),
    ]
    seen = [(m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) for m in
            pymavlink_parse(b"".join(frames))]  # fmt: skip
    assert seen == [(1, 1, 0), (2, 1, 0), (1, 1, 1), (250, 1, 0), (1, 1, 2), (2, 1, 1), (1, 191, 0)]
    assert gateway.next_seq(1, 1) == 3 and gateway.next_seq() == 1


def test_sequence_wraps_at_256():
    codec = mv.MavlinkCodec(1, 1)
    seqs = [codec.encode(mv.heartbeat())[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]


# -- signed frames -----------------------------------------------------------------------

KEY = bytes(range(100, 132))


def pymavlink_signed(msg, link_id: int = 9, timestamp: int = 123_456_789) -> bytes:
    """A frame signed by pymavlink itself (this module does not sign)."""
    mav = common.MAVLink(None, 4, 1)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    return msg.pack(mav)


def test_signed_frames_pass_unverified():
    frame = pymavlink_signed(common.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    assert frame[2] == 0x01 and len(frame) == 10 + 9 + 2 + 13  # header, payload, CRC, signature
    assert frame[-6:] == hashlib.sha256(KEY + frame[:-6]).digest()[:6]  # the spec's signature
    rx = mv.MavlinkCodec(255, 190)
    (msg,) = rx.feed(frame)
    assert msg.autopilot == 12 and bytes(msg.get_msgbuf()) == frame
    header = mv.message_header(msg)
    assert header["signed"] and header["link_id"] == 9 and header["incompat_flags"] == 1
    assert rx.stats.signed_frames == 1 and rx.stats.total_dropped_bytes == 0
    # the CRC still counts: a signed frame with a damaged payload is dropped
    broken = bytearray(frame)
    broken[12] ^= 0x01
    assert rx.feed(bytes(broken)) == [] and rx.stats.dropped[BAD_CHECKSUM] == 1
    (plain,) = rx.feed(mv.MavlinkCodec(1, 1).encode(mv.heartbeat()))
    assert not mv.message_header(plain)["signed"] and mv.message_header(plain)["link_id"] is None
    assert rx.stats.signed_frames == 1


# -- stream behaviour ---------------------------------------------------------------------


def _stream(rng: random.Random, count: int) -> tuple[bytes, list[bytes]]:
    """Frames of every sample message mixed with noise, truncated and corrupted frames."""
    codec = mv.MavlinkCodec(1, 1)
    names = sorted(SAMPLES)
    parts, good = [], []
    for i in range(count):
        frame = codec.encode(SAMPLES[names[i % len(names)]]())
        kind = rng.random()
        if kind < 0.6:
            parts.append(frame)
            good.append(frame)
        elif kind < 0.75:
            parts.append(frame[: rng.randrange(1, len(frame))])
        elif kind < 0.9:
            broken = bytearray(frame)
            broken[rng.randrange(1, len(frame))] ^= 1 << rng.randrange(8)
            parts.append(bytes(broken))
        else:
            parts.append(
                bytes(rng.choice((0x00, 0xFD, 0xFE, 0x55)) for _ in range(rng.randrange(1, 9)))
            )
    return b"".join(parts), good


def test_truncated_and_corrupted_frames_counted_and_next_frames_recovered():
    codec = mv.MavlinkCodec(1, 1)
    f1 = codec.encode(SAMPLES["HIL_SENSOR"]())
    f2 = codec.encode(SAMPLES["HEARTBEAT"]())
    f3 = codec.encode(SAMPLES["COMMAND_ACK"]())
    f4 = codec.encode(SAMPLES["GPS_RAW_INT"]())
    f5 = bytearray(codec.encode(SAMPLES["ATTITUDE"]()))
    f5[15] ^= 0x40  # a payload bit
    f6 = codec.encode(SAMPLES["HIL_GPS"]())
    noise = b"\x00\x11\x22"
    # f1 is cut short: the length its header claims runs over f2 and f3, which must
    # still be found; f5 lies beyond that claim and is a drop of its own
    data = noise + f1[:30] + f2 + f3 + f4 + bytes(f5) + f6[:20]
    assert len(noise) + len(f1) < len(noise) + 30 + len(f2 + f3 + f4)
    rx = mv.MavlinkCodec(255, 190)
    out = rx.parse_all(data)
    assert [bytes(m.get_msgbuf()) for m in out] == [f2, f3, f4]
    stats = rx.stats
    assert stats.dropped[UNKNOWN_START] == 1 and stats.dropped_bytes[UNKNOWN_START] == 3
    assert stats.dropped[BAD_CHECKSUM] == 2  # f1 and f5
    assert stats.dropped_bytes[BAD_CHECKSUM] == 30 + len(f5)
    assert stats.dropped[TRUNCATED] == 1  # f6 at the end of the stream
    assert stats.dropped_bytes[TRUNCATED] == 20
    assert stats.frames == 3 and rx.pending == 0


def test_unknown_ids_and_incompat_flags_are_rejected_and_skipped():
    good = mv.MavlinkCodec(1, 1).encode(mv.heartbeat())
    unknown = bytearray(good)
    unknown[7:10] = bytes([0xEF, 0xCD, 0xAB])  # message id 0xABCDEF: no CRC_EXTRA to check
    flags = bytearray(good)
    flags[2] = 0x02  # an incompat flag nobody defined
    rx = mv.MavlinkCodec(255, 190)
    out = rx.parse_all(bytes(unknown) + bytes(flags) + good)
    assert [bytes(m.get_msgbuf()) for m in out] == [good]
    assert rx.stats.unknown_msgid == 1 and rx.stats.bad_incompat_flags == 1
    assert rx.stats.dropped[MALFORMED] == 2
    assert rx.stats.total_dropped_bytes == 2 * len(good)
    assert rx.stats.as_dict()["mavlink"]["unknown_msgid"] == 1


def test_frame_hidden_in_a_corrupted_frame_is_recovered():
    inner = mv.MavlinkCodec(1, 1).encode(mv.heartbeat())
    outer = mv.MavlinkCodec(2, 1).encode("STATUSTEXT", severity=1, text=b"x" * 50)
    # overwrite the text with a whole frame, leaving the outer CRC wrong
    broken = outer[:11] + inner + outer[11 + len(inner) :]
    assert len(broken) == len(outer)
    rx = mv.MavlinkCodec(255, 190)
    assert [bytes(m.get_msgbuf()) for m in rx.parse_all(broken)] == [inner]


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cuts=st.lists(st.integers(0, 5000), max_size=40))
def test_output_independent_of_chunking(seed, cuts):
    data, _ = _stream(random.Random(seed), 30)
    whole = mv.MavlinkCodec(255, 190)
    expected = [bytes(m.get_msgbuf()) for m in whole.parse_all(data)]
    chunked = mv.MavlinkCodec(255, 190)
    got = []
    last = 0
    for cut in sorted(c % (len(data) + 1) for c in cuts):
        got += chunked.feed(data[last:cut])
        last = cut
    got += chunked.feed(data[last:]) + chunked.flush()
    assert [bytes(m.get_msgbuf()) for m in got] == expected
    assert chunked.stats.as_dict() == whole.stats.as_dict()


def test_byte_by_byte_equals_whole_and_keeps_every_good_frame():
    data, good = _stream(random.Random(2024), 200)
    whole = mv.MavlinkCodec(255, 190)
    frames = [bytes(m.get_msgbuf()) for m in whole.parse_all(data)]
    by_byte = mv.MavlinkCodec(255, 190)
    single = [m for i in range(len(data)) for m in by_byte.feed(data[i : i + 1])]
    single += by_byte.flush()
    assert [bytes(m.get_msgbuf()) for m in single] == frames
    assert by_byte.stats.as_dict() == whole.stats.as_dict()
    # every intact frame comes out, in order (noise may very rarely forge one more)
    it = iter(frames)
    assert all(any(f == g for g in it) for f in good)


def test_random_and_mutated_inputs_never_raise():
    rng = random.Random(0x4D41564C)  # "MAVL"
    sender = mv.MavlinkCodec(1, 1)
    seeds = [sender.encode(SAMPLES[name]()) for name in sorted(SAMPLES)]
    seeds += [pymavlink_signed(SAMPLES[name]()) for name in sorted(SAMPLES)]
    seeds += [bytes.fromhex(h) for h, *_ in APM_V1 + NODE_V2]
    receivers = [mv.MavlinkCodec(255, 190), mv.MavlinkCodec(255, 190, accept_mavlink1=False)]
    accepted = [0, 0]  # frame bytes decoded per receiver
    for i in range(100_000):
        kind = i % 5
        if kind == 0:  # noise, rich in start markers
            data = bytes(
                rng.choice((0xFD, 0xFE, rng.randrange(256))) for _ in range(rng.randrange(1, 24))
            )
        else:
            data = bytearray(rng.choice(seeds))
            if kind == 4:  # intact
                pass
            elif kind == 1:  # bit flips
                for _ in range(rng.randrange(1, 4)):
                    data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            elif kind == 2:  # cut, or a byte replaced in the header
                if rng.random() < 0.5:
                    data = data[: rng.randrange(len(data))]
                else:
                    data[rng.randrange(min(10, len(data)))] = rng.randrange(256)
            else:  # pieces of two frames spliced
                other = rng.choice(seeds)
                data = data[: rng.randrange(len(data) + 1)] + other[rng.randrange(len(other)) :]
        r = i % 2
        out = receivers[r].feed(bytes(data))
        if i % 5000 == 4999:
            out += receivers[r].flush()
        for msg in out:
            assert isinstance(msg, common.mavlink_map[msg.get_msgId()])
            accepted[r] += len(msg.get_msgbuf())
    for r, receiver in enumerate(receivers):
        accepted[r] += sum(len(msg.get_msgbuf()) for msg in receiver.flush())
        stats = receiver.stats
        # every byte is in a decoded frame or counted as dropped, exactly once
        assert accepted[r] + stats.total_dropped_bytes == stats.bytes_in
        # intact frames are decoded, not merely survived
        assert stats.frames > 8_000


def test_stats_and_dict_helpers():
    codec = mv.MavlinkCodec(1, 1)
    frames = codec.encode(SAMPLES["HIL_ACTUATOR_CONTROLS"]()) + codec.encode(
        "STATUSTEXT", severity=6, text="armed"
    )
    rx = mv.MavlinkCodec(2, 1)
    controls, text = rx.feed(frames)
    as_dict = mv.message_to_dict(controls)
    assert as_dict["controls"][:4] == [0.5, 0.25, 0.75, 1.0] and len(as_dict["controls"]) == 16
    assert json.loads(json.dumps(mv.message_to_dict(text))) == {
        "severity": 6,
        "text": "armed",
        "id": 0,
        "chunk_seq": 0,
    }
    header = mv.message_header(text)
    assert header == {
        "version": 2,
        "msgid": 253,
        "system_id": 1,
        "component_id": 1,
        "seq": 1,
        "incompat_flags": 0,
        "compat_flags": 0,
        "signed": False,
        "link_id": None,
    }
    assert rx.stats.frames == 2 and rx.stats.bytes_in == len(frames)
    assert "frames=2" in repr(rx.stats)
