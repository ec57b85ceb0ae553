"""Fleet packets: layout, round trips, authentication, replay and freshness checks."""

from __future__ import annotations

import hashlib
import hmac
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import fleet
from protocol.espnow import ESP_NOW_MAX_DATA_LEN
from protocol.fleet import (
    BROADCAST_ID,
    GROUND_STATION_ID,
    Ack,
    Command,
    FleetFormatError,
    FleetKey,
    Heartbeat,
    ReplayWindow,
    SequenceCounter,
    Telemetry,
    check_addressing,
    check_echo,
    check_epoch,
    encode_packet,
    make_seq,
    verify,
)

KEY_BYTES = bytes(range(32))
KEY = FleetKey(KEY_BYTES)
GS_EPOCH = 1_700_000_000
DRONE_EPOCH = 7


def hmac_tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:16]


def independent_fleet_id(key: bytes) -> int:
    return int.from_bytes(
        hmac.new(key, b"corequad fleet id v1", hashlib.sha256).digest()[:4], "little"
    )


def telemetry(**overrides) -> Telemetry:
    values = dict(
        mode=3,
        gnss_fix=3,
        satellites=14,
        battery_percent=76,
        battery_mv=7650,
        north_mm=12_345,
        east_mm=-6_789,
        down_mm=-2_000,
        vn_mm_s=250,
        ve_mm_s=-100,
        vd_mm_s=5,
        roll_cdeg=-150,
        pitch_cdeg=320,
        yaw_cdeg=9_000,
        health=0,
        rssi_dbm=-61,
        link_quality=97,
        ground_age_ms=120,
        uptime_ms=81_000,
    )
    values.update(overrides)
    return Telemetry(**values)


def heartbeat(**overrides) -> Heartbeat:
    values = dict(
        mode=0,
        fw_major=0,
        fw_minor=3,
        fw_patch=1,
        health=0x10,
        uptime_ms=5000,
        link_rssi_dbm=-70,
        link_quality=255,
        home_lat_e7=473_977_418,  # 47.3977418° N
        home_lon_e7=85_455_939,  # 8.5455939° E
        home_alt_mm=488_000,
    )
    values.update(overrides)
    return Heartbeat(**values)


# -- layout ----------------------------------------------------------------------------


def test_fleet_id_is_hmac_of_a_label():
    assert KEY.fleet_id == independent_fleet_id(KEY_BYTES)
    assert fleet.derive_fleet_id(KEY_BYTES) == independent_fleet_id(KEY_BYTES)
    assert FleetKey(bytes(32)).fleet_id == independent_fleet_id(bytes(32))


def test_hand_built_takeoff_packet():
    """A TAKEOFF written out from docs/fleet-protocol.md, tag computed here with hmac."""
    seq = 7 << 32 | 9
    echo = 2 << 32 | 100
    body = (
        b"CQ"  # magic
        + bytes([3, 0x01])  # version 3, type COMMAND
        + independent_fleet_id(KEY_BYTES).to_bytes(4, "little")
        + bytes([0, 3])  # src = ground station, dst = drone 3
        + bytes([0x09, 0, 0, 0, 0x07, 0, 0, 0])  # seq: counter 9, epoch 7 (little-endian u64)
        + bytes([0x64, 0, 0, 0, 0x02, 0, 0, 0])  # echo: counter 100, epoch 2
        + bytes([0x01])  # command TAKEOFF
        + bytes(8)  # original_seq 0: a first attempt
        + bytes([0x88, 0x13, 0, 0])  # altitude_mm = 5000, int32 little-endian
    )
    expected = body + hmac_tag(KEY_BYTES, body)
    assert len(expected) == 26 + 13 + 16
    encoded = encode_packet(KEY, Command.takeoff(5000), src=0, dst=3, seq=seq, echo=echo)
    assert encoded == expected
    verdict = verify(expected, KEY)
    assert verdict.ok, verdict
    packet = verdict.packet
    assert (packet.src, packet.dst, packet.seq, packet.echo) == (0, 3, seq, echo)
    assert (packet.epoch, packet.counter) == (7, 9)
    assert packet.payload.command == fleet.TAKEOFF
    assert packet.payload.altitude_mm == 5000
    assert packet.raw == expected


def test_hand_built_telemetry_payload_layout():
    t = telemetry()
    expected = struct.pack(
        "<4BH6i3hIbBHI2B3h",
        3, 3, 14, 76, 7650,
        12_345, -6_789, -2_000, 250, -100, 5,
        -150, 320, 9_000,
        0, -61, 97, 120, 81_000,
        0, 0,  # no mission uploaded
        0, 0, 0,  # not rotating
    )  # fmt: skip
    assert t.to_bytes() == expected
    assert len(expected) == 56
    flying = telemetry(mission_item=2, mission_count=5, p_mrad_s=-1_500, r_mrad_s=32_767)
    assert flying.to_bytes()[48:] == bytes([2, 5]) + struct.pack("<3h", -1_500, 0, 32_767)
    with pytest.raises(ValueError, match="mission_count"):
        telemetry(mission_count=fleet.MISSION_MAX_ITEMS + 1)


def test_hand_built_mission_commands():
    """MISSION_UPLOAD written out from docs/fleet-protocol.md §4.2: speed, end, count, then
    count × (north, east, down) i32."""
    upload = Command.mission_upload([(10_000, 0, -2_000), (10_000, 5_000, -3_000)],
                                    speed_mm_s=1_500, end=fleet.MISSION_END_LAND)  # fmt: skip
    expected = (
        bytes([8]) + bytes(8)  # MISSION_UPLOAD, original_seq 0
        + bytes([0xDC, 0x05, 1, 2])  # speed 1500 mm/s (u16 LE), end LAND, count 2
        + struct.pack("<3i", 10_000, 0, -2_000)
        + struct.pack("<3i", 10_000, 5_000, -3_000)
    )  # fmt: skip
    assert upload.to_bytes() == expected
    back = Command.from_bytes(expected)
    assert back == upload
    assert back.waypoints == ((10_000, 0, -2_000), (10_000, 5_000, -3_000))
    assert (back.speed_mm_s, back.end) == (1_500, fleet.MISSION_END_LAND)
    assert Command.mission_upload([]).to_bytes() == bytes([8]) + bytes(8) + bytes(4)  # clears
    assert Command.mission_start().to_bytes() == bytes([9]) + bytes(8) + b"\xff"  # resume
    assert Command.mission_start(3).to_bytes() == bytes([9]) + bytes(8) + b"\x03"
    with pytest.raises(fleet.FleetFormatError, match="takes 28 argument bytes, got 16"):
        Command.from_bytes(expected[:-12])  # count 2, one waypoint
    with pytest.raises(fleet.FleetFormatError, match="takes 28 argument bytes, got 40"):
        Command.from_bytes(expected + bytes(12))  # a waypoint more than count says
    too_many = bytes([8]) + bytes(8) + bytes([0, 0, 0, 17]) + bytes(17 * 12)
    with pytest.raises(fleet.FleetFormatError, match="at most 16, got 17"):
        Command.from_bytes(too_many)
    with pytest.raises(ValueError, match="at most 16"):
        Command.mission_upload([(0, 0, -1000)] * 17)
    with pytest.raises(ValueError, match="first_item"):
        Command.mission_start(16)
    with pytest.raises(ValueError, match=r"waypoints\[1\]"):
        Command.mission_upload([(0, 0, -1000), (0, 0)])


def test_hand_built_ack_heartbeat_goto_payloads():
    ack = Ack(command_seq=7 << 32 | 9, command=fleet.TAKEOFF, result=fleet.LOW_BATTERY, detail=6900)
    assert ack.to_bytes() == struct.pack("<QBBI", 7 << 32 | 9, 1, 3, 6900)
    assert heartbeat().to_bytes() == struct.pack(
        "<4BIIbB3i", 0, 0, 3, 1, 0x10, 5000, -70, 255, 473_977_418, 85_455_939, 488_000
    )
    no_home = fleet.HOME_UNKNOWN
    assert no_home == -(2**31)
    unknown = heartbeat(home_lat_e7=no_home, home_lon_e7=no_home)
    assert unknown.to_bytes()[14:22] == b"\x00\x00\x00\x80" * 2
    goto = Command.goto(1_000, -2_000, -3_000, yaw_cdeg=-9_000, speed_mm_s=1_500)
    first = bytes([4]) + bytes(8)  # GOTO, original_seq 0
    assert goto.to_bytes() == first + struct.pack("<iiihH", 1000, -2000, -3000, -9000, 1500)
    assert Command.goto(0, 0, 0).yaw_cdeg == fleet.YAW_KEEP
    for command, code in ((Command.land(), 2), (Command.abort(), 3), (Command.arm(), 5)):
        assert command.to_bytes() == bytes([code]) + bytes(8)
    assert Command.disarm().to_bytes() == b"\x06" + bytes(8)
    retry = Command.ping().retry_of(7 << 32 | 9)
    assert retry.to_bytes() == b"\x07" + bytes([9, 0, 0, 0, 7, 0, 0, 0])  # u64 little-endian


def test_largest_packet_fits_espnow_with_margin():
    largest = max(
        [
            encode_packet(KEY, telemetry(), src=1, dst=0, seq=make_seq(1, 1), echo=make_seq(2, 2)),
            encode_packet(KEY, Command.goto(1, 2, 3), src=0, dst=1, seq=make_seq(1, 1)),
            encode_packet(KEY, Command(200, bytes(fleet.MAX_COMMAND_ARGS)), src=0, dst=1,
                          seq=make_seq(1, 1)),
            encode_packet(KEY, Ack(command_seq=make_seq(1, 1), command=1, result=0, detail=0),
                          src=1, dst=0, seq=make_seq(1, 1)),
            encode_packet(KEY, heartbeat(), src=1, dst=0, seq=make_seq(1, 1)),
            encode_packet(KEY, Command.mission_upload([(1, 2, 3)] * fleet.MISSION_MAX_ITEMS),
                          src=0, dst=1, seq=make_seq(1, 1)),
        ],
        key=len,
    )  # fmt: skip
    assert len(largest) == 26 + 9 + 4 + 16 * 12 + 16 == 247  # a full MISSION_UPLOAD
    assert ESP_NOW_MAX_DATA_LEN - len(largest) == 3
    telemetry_packet = encode_packet(KEY, telemetry(), src=1, dst=0, seq=make_seq(1, 1))
    assert len(telemetry_packet) == 26 + 56 + 16 == 98
    assert fleet.MAX_PACKET_LEN == ESP_NOW_MAX_DATA_LEN == 250


# -- round trips ----------------------------------------------------------------------------

i32 = st.integers(-(2**31), 2**31 - 1)
u8 = st.integers(0, 255)
percent = st.integers(0, 100) | st.just(255)
telemetry_st = st.builds(
    Telemetry,
    mode=u8,
    gnss_fix=st.integers(0, 5),
    satellites=u8,
    battery_percent=percent,
    battery_mv=st.integers(0, 0xFFFF),
    north_mm=i32,
    east_mm=i32,
    down_mm=i32,
    vn_mm_s=i32,
    ve_mm_s=i32,
    vd_mm_s=i32,
    roll_cdeg=st.integers(-18000, 18000),
    pitch_cdeg=st.integers(-9000, 9000),
    yaw_cdeg=st.integers(-18000, 18000),
    health=st.integers(0, 2**32 - 1),
    rssi_dbm=st.integers(-128, 127),
    link_quality=percent,
    ground_age_ms=st.integers(0, 0xFFFF),
    uptime_ms=st.integers(0, 2**32 - 1),
    mission_item=u8,
    mission_count=st.integers(0, fleet.MISSION_MAX_ITEMS),
    p_mrad_s=st.integers(-32768, 32767),
    q_mrad_s=st.integers(-32768, 32767),
    r_mrad_s=st.integers(-32768, 32767),
)
heartbeat_st = st.builds(
    Heartbeat,
    mode=u8,
    fw_major=u8,
    fw_minor=u8,
    fw_patch=u8,
    health=st.integers(0, 2**32 - 1),
    uptime_ms=st.integers(0, 2**32 - 1),
    link_rssi_dbm=st.integers(-128, 127),
    link_quality=percent,
    home_lat_e7=st.integers(-900_000_000, 900_000_000) | st.just(-(2**31)),
    home_lon_e7=st.integers(-1_800_000_000, 1_800_000_000) | st.just(-(2**31)),
    home_alt_mm=i32,
)
seq_st = st.integers(2**32, 2**64 - 1)
ack_st = st.builds(Ack, command_seq=seq_st, command=u8, result=u8, detail=st.integers(0, 2**32 - 1))
command_st = st.one_of(
    st.builds(Command.takeoff, st.integers(1, 2**31 - 1)),
    st.builds(Command.land),
    st.builds(Command.abort),
    st.builds(Command.arm),
    st.builds(Command.disarm),
    st.builds(Command.ping),
    st.builds(
        Command.goto,
        i32,
        i32,
        i32,
        st.integers(-18000, 18000) | st.just(fleet.YAW_KEEP),
        st.integers(0, 0xFFFF),
    ),
    st.builds(
        Command.mission_upload,
        st.lists(st.tuples(i32, i32, i32), max_size=fleet.MISSION_MAX_ITEMS),
        st.integers(0, 0xFFFF),
        st.sampled_from((fleet.MISSION_END_HOLD, fleet.MISSION_END_LAND)),
    ),
    st.builds(Command.mission_start, st.integers(0, 15) | st.just(fleet.MISSION_RESUME)),
    st.builds(Command, st.integers(10, 255), st.binary(max_size=32)),  # undefined codes
)


@settings(max_examples=300, deadline=None)
@given(
    payload=st.one_of(telemetry_st, heartbeat_st, ack_st, command_st),
    src=st.integers(0, 254),
    dst=st.integers(0, 255),
    seq=seq_st,
    echo=st.just(0) | seq_st,
)
def test_round_trip_every_message_type(payload, src, dst, seq, echo):
    if src == dst:
        dst = (dst + 1) % 255
    if dst == BROADCAST_ID:
        echo = 0
    data = encode_packet(KEY, payload, src=src, dst=dst, seq=seq, echo=echo)
    assert len(data) <= ESP_NOW_MAX_DATA_LEN
    assert data[-16:] == hmac_tag(KEY_BYTES, data[:-16])
    verdict = verify(data, KEY)
    assert verdict.ok, verdict
    packet = verdict.packet
    assert packet.payload == payload
    assert packet.payload.fields == payload.fields
    assert (packet.src, packet.dst, packet.seq, packet.echo) == (src, dst, seq, echo)
    assert packet.fleet_id == KEY.fleet_id
    assert packet.type == payload.TYPE
    # re-encoding the decoded packet gives the same bytes
    assert encode_packet(KEY, packet.payload, src=src, dst=dst, seq=seq, echo=echo) == data
    assert packet.to_bytes(KEY) == data
    assert fleet.decode_unverified(data) == packet


def test_undefined_command_decodes_for_an_unsupported_ack():
    data = encode_packet(KEY, Command(42, b"\x01\x02"), src=0, dst=1, seq=make_seq(1, 1))
    packet = verify(data, KEY).packet
    assert packet.payload.command == 42 and not packet.payload.defined
    assert packet.payload.args == b"\x01\x02"
    assert packet.payload.command_name == "COMMAND_42"


# -- encoder limits --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gnss_fix", 6),
        ("battery_percent", 101),
        ("battery_mv", 65536),
        ("north_mm", 2**31),
        ("vd_mm_s", -(2**31) - 1),
        ("roll_cdeg", 18001),
        ("pitch_cdeg", -9001),
        ("yaw_cdeg", 18001),
        ("health", -1),
        ("rssi_dbm", -129),
        ("link_quality", 150),
        ("ground_age_ms", 70000),
        ("uptime_ms", 2**32),
        ("mode", 1.0),
        ("satellites", True),
    ],
)
def test_telemetry_rejects_out_of_range(field, value):
    with pytest.raises(ValueError, match=field):
        telemetry(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [("home_lat_e7", 900_000_001), ("home_lon_e7", -1_800_000_001), ("home_alt_mm", 2**31)],
)
def test_heartbeat_rejects_out_of_range(field, value):
    with pytest.raises(ValueError, match=field):
        heartbeat(**{field: value})


def test_command_argument_limits():
    with pytest.raises(ValueError, match="altitude_mm"):
        Command.takeoff(0)
    with pytest.raises(ValueError, match="altitude_mm"):
        Command.takeoff(2**31)
    with pytest.raises(ValueError, match="yaw_cdeg"):
        Command.goto(0, 0, 0, yaw_cdeg=18001)
    with pytest.raises(ValueError, match="speed_mm_s"):
        Command.goto(0, 0, 0, speed_mm_s=-1)
    with pytest.raises(ValueError, match="altitude_mm"):
        Command(fleet.TAKEOFF)
    with pytest.raises(ValueError, match="bogus"):
        Command(fleet.LAND, bogus=1)
    with pytest.raises(ValueError, match="command"):
        Command(0)
    with pytest.raises(ValueError, match="args"):
        Command(99, bytes(33))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"src": 255}, "src"),
        ({"src": -1}, "src"),
        ({"dst": 256}, "dst"),
        ({"src": 4, "dst": 4}, "dst"),
        ({"seq": 2**32 - 1}, "seq"),  # epoch 0 is reserved
        ({"seq": 2**64}, "seq"),
        ({"echo": 5}, "echo"),
        ({"dst": BROADCAST_ID, "echo": make_seq(1, 1)}, "echo"),
    ],
)
def test_header_limits(kwargs, field):
    args = {"src": 0, "dst": 1, "seq": make_seq(1, 1), "echo": 0, **kwargs}
    with pytest.raises(ValueError, match=field):
        encode_packet(KEY, Command.ping(), **args)


# -- authentication: forged, altered, foreign ----------------------------------------------


def _sample_packets(rng: random.Random, n: int, key: FleetKey = KEY) -> list[bytes]:
    out = []
    for i in range(n):
        kind = i % 4
        seq = make_seq(rng.randrange(1, 2**32), rng.randrange(2**32))
        if kind == 0:
            payload = telemetry(north_mm=rng.randrange(-(10**6), 10**6))
        elif kind == 1:
            payload = Command.goto(rng.randrange(-5000, 5000), 0, -2000)
        elif kind == 2:
            payload = Ack(command_seq=seq, command=1, result=rng.randrange(13), detail=0)
        else:
            payload = heartbeat(
                uptime_ms=rng.randrange(2**32),
                home_lat_e7=rng.randrange(-900_000_000, 900_000_001),
                home_lon_e7=fleet.HOME_UNKNOWN,
            )
        src, dst = (0, rng.randrange(1, 255)) if kind == 1 else (rng.randrange(1, 255), 0)
        out.append(encode_packet(key, payload, src=src, dst=dst, seq=seq))
    return out


def test_forged_tags_rejected():
    rng = random.Random(1)
    packets = _sample_packets(rng, 200)
    for i in range(10_000):
        data = packets[i % len(packets)]
        forged = data[:-16] + rng.randbytes(16)
        verdict = verify(forged, KEY)
        assert verdict.reason == fleet.BAD_TAG, verdict


def _expected_reason_for_flip(data: bytes, offset: int, flipped: bytes) -> str:
    if offset < 2:
        return fleet.BAD_MAGIC
    if offset == 2:
        return fleet.BAD_VERSION
    if offset == 3:
        new_type = flipped[3]
        lengths = fleet.PAYLOAD_LENGTHS.get(new_type)
        payload_len = len(data) - 26 - 16
        if lengths is None or not lengths[0] <= payload_len <= lengths[1]:
            return fleet.MALFORMED
        return fleet.BAD_TAG
    if 4 <= offset < 8:
        return fleet.WRONG_FLEET
    return fleet.BAD_TAG


def test_altered_packets_rejected_one_bit_anywhere():
    rng = random.Random(2)
    packets = _sample_packets(rng, 200)
    reasons: dict[str, int] = {}
    for i in range(12_000):
        data = packets[i % len(packets)]
        bit = rng.randrange(len(data) * 8)
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        verdict = verify(bytes(flipped), KEY)
        expected = _expected_reason_for_flip(data, bit // 8, bytes(flipped))
        assert verdict.reason == expected, (bit, verdict)
        reasons[verdict.reason] = reasons.get(verdict.reason, 0) + 1
    assert reasons[fleet.BAD_TAG] > 10_000


def test_every_bit_of_one_packet():
    data = encode_packet(KEY, telemetry(), src=2, dst=0, seq=make_seq(3, 4), echo=make_seq(5, 6))
    for bit in range(len(data) * 8):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        verdict = verify(bytes(flipped), KEY)
        assert verdict.reason == _expected_reason_for_flip(data, bit // 8, bytes(flipped))


def test_foreign_key_packets_rejected():
    rng = random.Random(3)
    foreign_keys = [FleetKey(rng.randbytes(32)) for _ in range(50)]
    for i in range(10_000):
        key = foreign_keys[i % len(foreign_keys)]
        (data,) = _sample_packets(rng, 1, key)
        assert verify(data, KEY).reason == fleet.WRONG_FLEET
        # the same packet with our fleet id copied into it: the tag still gives it away
        spoofed = data[:4] + KEY.fleet_id.to_bytes(4, "little") + data[8:]
        assert verify(spoofed, KEY).reason == fleet.BAD_TAG


def test_packet_to_bytes_needs_its_fleet_key():
    packet = verify(encode_packet(KEY, Command.land(), src=0, dst=2, seq=make_seq(1, 1)), KEY)
    with pytest.raises(ValueError, match="key"):
        packet.packet.to_bytes(FleetKey.insecure())


def test_insecure_key_is_a_different_fleet():
    insecure = FleetKey.insecure()
    assert insecure.is_insecure and not KEY.is_insecure
    data = encode_packet(insecure, Command.abort(), src=0, dst=BROADCAST_ID, seq=make_seq(1, 1))
    assert verify(data, insecure).ok
    assert verify(data, KEY).reason == fleet.WRONG_FLEET


def test_other_rejections():
    good = encode_packet(KEY, Command.ping(), src=0, dst=1, seq=make_seq(1, 1))
    assert verify(b"XY" + good[2:], KEY).reason == fleet.BAD_MAGIC
    assert verify(good[:2] + b"\x01" + good[3:], KEY).reason == fleet.BAD_VERSION
    assert verify(good[:3] + b"\x09" + good[4:], KEY).reason == fleet.MALFORMED
    assert verify(good[:10], KEY).reason == fleet.MALFORMED
    assert verify(good + bytes(300), KEY).reason == fleet.MALFORMED
    # authentic but malformed (a sender bug): caught after the tag
    body = bytearray(good[:-16])
    body[8] = 255  # src = broadcast
    assert verify(bytes(body) + hmac_tag(KEY_BYTES, bytes(body)), KEY).reason == fleet.MALFORMED
    body = bytearray(good[:-16])
    body[26] = 0  # command code 0
    assert verify(bytes(body) + hmac_tag(KEY_BYTES, bytes(body)), KEY).reason == fleet.MALFORMED
    with pytest.raises(FleetFormatError) as info:
        fleet.decode_unverified(b"CQ\x01")
    assert info.value.reason == fleet.MALFORMED
    # anything but a byte string is malformed (and an int is not read as a length)
    for junk in (None, 10**12, "CQ", [1, 2, 3]):
        assert verify(junk, KEY).reason == fleet.MALFORMED
    assert verify(memoryview(good), KEY).ok and verify(bytearray(good), KEY).ok


def test_random_packets_never_raise():
    rng = random.Random(4)
    seeds = _sample_packets(rng, 100)
    counts: dict[str, int] = {}
    for i in range(30_000):
        if i % 2:
            data = rng.randbytes(rng.randrange(0, 301))
            if rng.random() < 0.5 and len(data) >= 8:  # reach the checks behind the header
                data = (
                    b"CQ\x03"
                    + bytes([rng.randrange(1, 5)])
                    + KEY.fleet_id.to_bytes(4, "little")
                    + data[8:]
                )
        else:
            data = bytearray(rng.choice(seeds))
            for _ in range(rng.randrange(1, 5)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            data = bytes(data[: rng.randrange(len(data) + 1)])
        verdict = verify(data, KEY)
        assert verdict.reason in fleet.REJECT_REASONS
        counts[verdict.reason] = counts.get(verdict.reason, 0) + 1
        try:
            fleet.decode_unverified(data)
        except FleetFormatError as exc:
            assert exc.reason in fleet.REJECT_REASONS
    assert {fleet.BAD_MAGIC, fleet.MALFORMED, fleet.BAD_TAG} <= set(counts)


# -- replay -----------------------------------------------------------------------------


def _receive(data: bytes, window: ReplayWindow, local_id: int) -> str | None:
    """The receive pipeline of docs/fleet-protocol.md (without the echo step)."""
    verdict = verify(data, KEY)
    if not verdict.ok:
        return verdict.reason
    packet = verdict.packet
    reason = check_addressing(packet, local_id)
    if reason is None:
        reason = window.accept(packet.src, packet.seq)
    return reason


def test_replayed_packets_rejected():
    rng = random.Random(5)
    window = ReplayWindow(64)
    counter = SequenceCounter(epoch=GS_EPOCH)
    sent = []
    for i in range(10_000):
        payload = Command.goto(i, 0, -1000)
        data = encode_packet(KEY, payload, src=GROUND_STATION_ID, dst=1, seq=counter.next())
        assert _receive(data, window, local_id=1) is None
        sent.append(data)
        old = rng.randrange(len(sent))  # replay any earlier packet, the last one included
        expected = fleet.REPLAYED if len(sent) - 1 - old < 64 else fleet.TOO_OLD
        assert _receive(sent[old], window, local_id=1) == expected
    # a second pass: everything is now either in the window (replayed) or below it
    replayed = sum(_receive(d, window, 1) == fleet.REPLAYED for d in sent)
    too_old = sum(_receive(d, window, 1) == fleet.TOO_OLD for d in sent)
    assert (replayed, too_old) == (64, 10_000 - 64)


def test_out_of_order_within_window_accepted_once_each():
    rng = random.Random(6)
    for trial in range(50):
        window = ReplayWindow(64)
        base = make_seq(DRONE_EPOCH, 1000 * trial + 1)
        window.accept(3, base + 63)  # the newest arrives first
        order = list(range(63))
        rng.shuffle(order)
        for k in order:
            assert window.accept(3, base + k) is None
        for k in range(64):
            assert window.accept(3, base + k) == fleet.REPLAYED
        assert window.accept(3, base - 1) == fleet.TOO_OLD
        assert window.highest(3) == base + 63


def test_window_slides_and_senders_are_independent():
    window = ReplayWindow(8)
    assert window.check(1, make_seq(1, 5)) is None and window.highest(1) == 0
    assert window.accept(1, make_seq(1, 5)) is None
    assert window.accept(2, make_seq(1, 5)) is None  # another sender, same number
    assert window.accept(1, make_seq(1, 20)) is None  # jump beyond the window
    assert window.accept(1, make_seq(1, 12)) == fleet.TOO_OLD  # 20 - 12 = 8 = size
    assert window.accept(1, make_seq(1, 14)) is None
    assert window.accept(1, make_seq(1, 14)) == fleet.REPLAYED
    assert window.accept(1, make_seq(1, 21)) is None
    assert window.accept(1, make_seq(1, 14)) == fleet.REPLAYED  # still inside, bit shifted
    assert window.accept(1, make_seq(1, 13)) == fleet.TOO_OLD  # 21 - 13 = 8: out
    assert window.accept(1, make_seq(1, 15)) is None  # never seen, still inside
    assert window.accept(1, make_seq(2, 0)) is None  # sender rebooted: a higher epoch
    assert window.accept(1, make_seq(1, 21)) == fleet.TOO_OLD  # its old epoch is gone
    window.forget(1)
    assert window.highest(1) == 0 and window.highest(2) == make_seq(1, 5)
    assert sorted(window.senders()) == [2]
    with pytest.raises(ValueError, match="size"):
        ReplayWindow(0)


def test_sender_reboot_makes_old_packets_too_old():
    window = ReplayWindow()
    before = SequenceCounter(epoch=4)
    recorded = [
        encode_packet(KEY, telemetry(), src=2, dst=0, seq=before.next()) for _ in range(100)
    ]
    for data in recorded:
        assert _receive(data, window, local_id=0) is None
    after = SequenceCounter(epoch=5)  # the drone rebooted and persisted epoch 5
    fresh = encode_packet(KEY, telemetry(), src=2, dst=0, seq=after.next())
    assert _receive(fresh, window, local_id=0) is None
    assert all(_receive(d, window, local_id=0) == fleet.TOO_OLD for d in recorded)


def test_receiver_reboot_old_commands_fail_the_echo_check():
    """Drone epoch 7 accepts commands; it reboots (epoch 8, empty window). Every recorded
    command echoes an epoch-7 packet of the drone, so it fails check_echo."""
    drone_before = SequenceCounter(epoch=7)
    gs = SequenceCounter(epoch=GS_EPOCH)
    recorded = []
    for i in range(5_000):
        drone_before.next()
        drone_last = drone_before.last
        data = encode_packet(
            KEY, Command.goto(i, 0, -500), src=0, dst=1, seq=gs.next(), echo=drone_last
        )
        packet = verify(data, KEY).packet
        assert check_echo(packet.echo, drone_before.last) is None
        recorded.append(data)
    drone_after = SequenceCounter(epoch=8)
    drone_after.next()
    window = ReplayWindow()
    for data in recorded:
        assert _receive(data, window, local_id=1) is None  # the new window knows nothing...
        packet = verify(data, KEY).packet
        assert check_echo(packet.echo, drone_after.last) == fleet.WRONG_EPOCH  # ...the echo does


class _Drone:
    """The drone side of the receive pipeline of docs/fleet-protocol.md §5."""

    def __init__(self, epoch: int, local_id: int = 1) -> None:
        self.id = local_id
        self.seq = SequenceCounter(epoch)
        self.window = ReplayWindow()
        self.executed: list[int] = []
        self.link_alive = 0  # fresh ground packets seen

    def transmit(self, n: int = 1) -> int:
        """Send ``n`` packets (telemetry); return the last sequence number."""
        for _ in range(n):
            self.seq.next()
        return self.seq.last

    def receive(self, data: bytes) -> str | None:
        verdict = verify(data, KEY)
        if not verdict.ok:
            return verdict.reason
        p = verdict.packet
        reason = check_addressing(p, self.id) or self.window.accept(p.src, p.seq)
        if reason is not None:
            return reason
        fresh = check_echo(p.echo, self.seq.last)
        self.link_alive += fresh is None
        if p.type == fleet.COMMAND:
            if fresh is not None and p.payload.command not in fleet.FRESH_ECHO_EXEMPT:
                return fresh  # answered STALE_COMMAND, not executed
            self.executed.append(p.payload.command)
        return None


def test_drone_pipeline_freshness_across_a_reboot():
    gs = SequenceCounter(epoch=GS_EPOCH)
    drone = _Drone(epoch=DRONE_EPOCH)

    def command(payload: Command, echo: int, dst: int = 1) -> bytes:
        return encode_packet(KEY, payload, src=0, dst=dst, seq=gs.next(), echo=echo)

    heard = drone.transmit()  # the ground station hears the drone's telemetry...
    recorded = [command(c, heard) for c in (Command.arm(), Command.takeoff(3000))]
    recorded.append(command(Command.land(), 0, dst=BROADCAST_ID))
    assert [drone.receive(d) for d in recorded] == [None, None, None]  # ...and is obeyed
    assert drone.executed == [fleet.ARM, fleet.TAKEOFF, fleet.LAND]
    assert drone.link_alive == 2  # the broadcast (echo 0) proves nothing about the link
    # a TAKEOFF held back by an attacker and released more than 64 drone packets later
    delayed = command(Command.takeoff(9000), drone.seq.last)
    drone.transmit(fleet.ECHO_MAX_AGE + 1)
    assert drone.receive(delayed) == fleet.STALE
    # the drone reboots: an empty window, a new epoch; the recording is replayed
    drone = _Drone(epoch=DRONE_EPOCH + 1)
    drone.transmit()
    assert [drone.receive(d) for d in recorded] == [fleet.WRONG_EPOCH] * 2 + [None]
    assert drone.executed == [fleet.LAND]  # only the safe command runs (a documented limit)
    assert drone.link_alive == 0  # and none of it keeps the ground link "alive"
    # the live ground station, having heard the rebooted drone, is obeyed again
    live = command(Command.arm(), drone.transmit())
    assert drone.receive(live) is None and drone.executed == [fleet.LAND, fleet.ARM]
    assert all(drone.receive(d) == fleet.REPLAYED for d in recorded)  # each seq is spent


def test_check_echo_and_check_epoch():
    last = make_seq(9, 1000)
    assert check_echo(last, last) is None
    assert check_echo(last - fleet.ECHO_MAX_AGE, last) is None
    assert check_echo(last - fleet.ECHO_MAX_AGE - 1, last) == fleet.STALE
    assert check_echo(0, last) == fleet.UNANCHORED
    assert check_echo(make_seq(8, 1000), last) == fleet.WRONG_EPOCH
    assert check_echo(last + 1, last) == fleet.BAD_ECHO
    assert check_echo(last - 10, last, max_age=5) == fleet.STALE
    assert check_epoch(0, last) is None
    assert check_epoch(make_seq(9, 1), last) is None
    assert check_epoch(make_seq(8, 1), last) == fleet.WRONG_EPOCH
    assert check_epoch(last + 1, last) == fleet.BAD_ECHO
    assert {fleet.LAND, fleet.ABORT, fleet.PING} == fleet.FRESH_ECHO_EXEMPT


def test_check_addressing():
    def packet(src: int, dst: int) -> fleet.FleetPacket:
        data = encode_packet(KEY, Command.abort(), src=src, dst=dst, seq=make_seq(1, 1))
        return verify(data, KEY).packet

    to_drone, broadcast = packet(0, 1), packet(0, BROADCAST_ID)
    assert check_addressing(to_drone, 1) is None
    assert check_addressing(to_drone, 2) == fleet.NOT_FOR_ME
    assert check_addressing(to_drone, 0) == fleet.REFLECTED  # the ground station's own packet
    assert check_addressing(broadcast, 2) is None
    assert check_addressing(broadcast, 0) == fleet.REFLECTED
    # drones hear the ground station only, the ground station hears drones only
    assert check_addressing(packet(3, 1), 1) == fleet.NOT_FOR_ME  # drone to drone
    assert check_addressing(packet(3, BROADCAST_ID), 1) == fleet.NOT_FOR_ME
    assert check_addressing(packet(3, 0), 0) is None
    assert check_addressing(packet(3, BROADCAST_ID), 0) == fleet.NOT_FOR_ME
    assert check_addressing(packet(3, 0), 3) == fleet.REFLECTED  # a drone's own packet


def test_sequence_counter():
    counter = SequenceCounter(epoch=3)
    assert counter.last == 3 << 32
    assert counter.next() == 3 << 32 | 1
    assert counter.next() == 3 << 32 | 2
    assert counter.last == 3 << 32 | 2
    assert fleet.split_seq(counter.last) == (3, 2)
    full = SequenceCounter(epoch=3, counter=2**32 - 1)
    with pytest.raises(OverflowError):
        full.next()
    with pytest.raises(ValueError, match="epoch"):
        SequenceCounter(epoch=0)
    with pytest.raises(ValueError, match="epoch"):
        make_seq(2**32, 0)


# -- keys --------------------------------------------------------------------------------


def test_key_file_round_trip():
    key = fleet.generate_key(bytes(range(100, 132)))
    text = fleet.format_key_file(key)
    assert text.splitlines()[1] == f"# fleet id 0x{independent_fleet_id(key.key):08x}"
    assert text.splitlines()[2] == bytes(range(100, 132)).hex()
    assert fleet.parse_key_file(text) == key
    # upper-case hex, extra comments and blank lines, no fleet id comment
    assert fleet.parse_key_file("\n# mine\n\n  " + key.key.hex().upper() + "  \n") == key
    assert "6465" not in repr(key) and f"{key.fleet_id:08x}" in repr(key)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "# only a comment\n",
        "00" * 31 + "\n",
        "00" * 33 + "\n",
        "zz" * 32 + "\n",
        ("ab" * 32 + "\n") * 2,
        "# fleet id 0x00000000\n" + "ab" * 32 + "\n",  # a fleet id that is not this key's
    ],
)
def test_key_file_errors(text):
    with pytest.raises(ValueError, match="key"):
        fleet.parse_key_file(text)


def test_generate_key_checks_its_random_bytes():
    with pytest.raises(ValueError, match="key"):
        fleet.generate_key(bytes(31))
    with pytest.raises(ValueError, match="broken"):
        fleet.generate_key(bytes(32))
    with pytest.raises(ValueError, match="broken"):
        fleet.generate_key(b"\xa5" * 32)
    key = fleet.generate_key(KEY_BYTES)
    assert key == KEY and hash(key) == KEY.fleet_id
    with pytest.raises(ValueError, match="key"):
        FleetKey("00" * 32)


# -- retransmissions: original_seq -----------------------------------------------------------


def test_a_retransmission_names_its_first_attempt_and_equals_it():
    first_seq, retry_seq = make_seq(4, 10), make_seq(4, 13)
    takeoff = Command.takeoff(3000)
    retry = takeoff.retry_of(first_seq)
    assert takeoff.original_seq == 0 and retry.original_seq == first_seq
    assert retry == takeoff and retry.altitude_mm == 3000  # the same command
    assert retry.fields == {"command": fleet.TAKEOFF, "original_seq": first_seq,
                            "altitude_mm": 3000}  # fmt: skip
    data = encode_packet(KEY, retry, src=0, dst=2, seq=retry_seq, echo=make_seq(9, 1))
    got = verify(data, KEY).packet.payload
    assert got.original_seq == first_seq and got == takeoff
    assert "original_seq" in repr(got)


@pytest.mark.parametrize(
    ("original", "why"),
    [
        (make_seq(4, 13), "not an earlier seq"),  # itself
        (make_seq(4, 14), "not an earlier seq"),  # from the future
        (make_seq(3, 12), "not an earlier seq"),  # another epoch
    ],
)
def test_an_original_seq_that_is_not_an_earlier_attempt_is_refused(original, why):
    retry = Command.arm().retry_of(original)
    with pytest.raises(ValueError, match="original_seq"):
        encode_packet(KEY, retry, src=0, dst=2, seq=make_seq(4, 13))
    # the same bytes, forged past the encoder, are MALFORMED at the receiver
    body = bytearray(encode_packet(KEY, Command.arm(), src=0, dst=2, seq=make_seq(4, 13))[:-16])
    body[27:35] = original.to_bytes(8, "little")
    verdict = verify(bytes(body) + KEY.tag(bytes(body)), KEY)
    assert verdict.reason == fleet.MALFORMED and why in verdict.detail


def test_original_seq_values_are_checked():
    for bad in (-1, 1, (1 << 32) - 1, 1 << 64, True, 1.5):
        with pytest.raises(ValueError, match="original_seq"):
            Command(fleet.PING, original_seq=bad)
    with pytest.raises(ValueError, match="original_seq"):
        Command.ping().retry_of(0)
