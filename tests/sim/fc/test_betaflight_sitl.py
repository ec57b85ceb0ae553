"""The Betaflight SITL bridge against a fake SITL peer on 127.0.0.1.

The expected values come from the shared protocol reference (protocols.md §1 and §9): packet
layouts and sizes, SITL's own conversions of the FDM fields (re-implemented here from their
description, as the fake peer's "FC view"), the QUADX motor order and mixer, the pacing rule.
"""

from __future__ import annotations

import itertools
import math
import socket
import struct
import threading
import time

import pytest

from protocol import msp
from sim_bridge.fc.betaflight_sitl import (
    FDM_FORMAT,
    FDM_PORT,
    FDM_SIZE,
    MSP_RTC,
    MSP_SET_RTC,
    RC_FORMAT,
    RC_PORT,
    RC_SIZE,
    SERVO_FORMAT,
    SERVO_PORT,
    SERVO_RAW_PORT,
    SERVO_RAW_SIZE,
    SERVO_SIZE,
    TCP_BASE_PORT,
    BetaflightSitl,
    FcClockProbe,
    fdm_packet,
    generation_for,
    parse_servo_packet,
    parse_servo_packet_raw,
    rc_packet,
)
from sim_bridge.fc.motor_order import betaflight_to_thesis, thesis_to_betaflight
from sim_bridge.world.environment import World, rotation_body_to_ned
from sim_bridge.world.plant import Plant

G0 = 9.80665
LOOPBACK = "127.0.0.1"
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value; Python lacks the name
DEG = math.radians


# -- what SITL's Gazebo build makes of an FDM packet (§1.3) ---------------------------------------


class FcView:
    """The FC side of one FDM packet: raw IMU counts, the attitude an accelerometer-corrected
    estimator settles to, the attitude quaternion, GPS and baro, as §1.3 describes them."""

    def __init__(self, data: bytes) -> None:
        assert len(data) == FDM_SIZE
        v = struct.unpack(FDM_FORMAT, data)
        self.t = v[0]
        gyro, accel, quat = v[1:4], v[4:7], v[7:11]
        self.vel_enu, self.pos, self.pressure = v[11:14], v[14:17], v[17]
        # acc = −pkt · 256/9.80665 (int16, C truncation); gyro roll +, pitch −, yaw + (Gazebo)
        self.acc_lsb = tuple(int(-a * 256 / G0) for a in accel)
        self.acc = tuple(-a for a in accel)  # specific force, FC body frame (FLU)
        self.gyro = (gyro[0], -gyro[1], gyro[2])  # rad/s, FC body frame
        self.gyro_lsb = tuple(int(g * 16.4 * 180 / math.pi) for g in self.gyro)
        # quaternion: q' = (w, x, −y, −z), then Rz(+90°) pre-multiplied → body FLU → world NWU
        w, x, y, z = quat[0], quat[1], -quat[2], -quat[3]
        k = math.sqrt(0.5)
        self.q = (k * (w - z), k * (x - y), k * (y + x), k * (z + w))

    def accel_attitude_deg(self) -> tuple[float, float]:
        """(roll right-wing-down +, pitch nose-down +) from the accelerometer alone."""
        ax, ay, az = self.acc
        return (math.degrees(math.atan2(ay, az)),
                math.degrees(math.atan2(-ax, math.hypot(ay, az))))  # fmt: skip

    def quat_attitude_deg(self) -> tuple[float, float, float]:
        """(roll, pitch nose-down +, heading clockwise from north) of the FLU→NWU quaternion."""
        w, x, y, z = self.q
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw_nwu = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return math.degrees(roll), math.degrees(pitch), (-math.degrees(yaw_nwu)) % 360.0

    def baro_pa(self) -> float:
        """The Gazebo build's barometer, from the altitude field."""
        return 101325.0 * (1 - 2.25577e-5 * self.pos[2]) ** 5.25588


def still(roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0, g: float = G0):
    """(rates, specific force FRD, attitude) of a drone held still at an attitude."""
    r = rotation_body_to_ned(roll, pitch, yaw)
    f = tuple(-g * r[2][i] for i in range(3))  # Rᵀ·(0, 0, −g)
    return (0.0, 0.0, 0.0), f, (roll, pitch, yaw)


def packet_of(att=(0.0, 0.0, 0.0), rates=None, vel=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0),
              world=None, **kw) -> FcView:  # fmt: skip
    r0, f, a = still(*att)
    return FcView(fdm_packet(1.5, rates or r0, f, a, vel, pos, world or World(), **kw))


# -- layouts, ports -------------------------------------------------------------------------------


def test_layouts_and_ports_are_betaflights():
    assert (struct.calcsize(FDM_FORMAT), struct.calcsize(RC_FORMAT)) == (144, 40)
    assert (FDM_SIZE, RC_SIZE, SERVO_SIZE, SERVO_RAW_SIZE) == (144, 40, 16, 68)
    assert (SERVO_RAW_PORT, SERVO_PORT, FDM_PORT, RC_PORT) == (9001, 9002, 9003, 9004)
    with BetaflightSitl(servo_port=0) as sitl:
        assert (
            sitl.msp_url == f"socket://127.0.0.1:{TCP_BASE_PORT + 1}" == "socket://127.0.0.1:5761"
        )
        assert sitl.fdm_address == (LOOPBACK, 9003) and sitl.rc_address == (LOOPBACK, 9004)
        assert sitl.servo_address[0] == LOOPBACK


def test_level_and_still_reads_one_g_up():
    data = fdm_packet(0.0, *still(), (0, 0, 0), (0, 0, 0), World())
    assert len(data) == 144
    assert struct.unpack(FDM_FORMAT, data)[4:7] == (0.0, 0.0, -G0)  # §1.3: (0, 0, −9.80665)
    fc = packet_of()
    assert fc.t == 1.5
    assert fc.acc_lsb == (0, 0, 256)  # verified MSP_RAW_IMU 0, 0, 256
    assert fc.gyro == (0.0, 0.0, 0.0)
    assert fc.q == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)
    assert fc.quat_attitude_deg() == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("roll_deg", [20.0, -35.0])
def test_roll_right_wing_down_reads_positive(roll_deg):
    fc = packet_of(att=(DEG(roll_deg), 0.0, 0.0))
    roll, pitch = fc.accel_attitude_deg()
    assert (roll, pitch) == pytest.approx((roll_deg, 0.0), abs=1e-9)
    assert fc.quat_attitude_deg()[:2] == pytest.approx((roll_deg, 0.0), abs=1e-9)


def test_nose_down_pitch_reads_positive_pitch():
    # thesis/FRD: nose down is θ < 0; Betaflight: pitch positive nose-down (§7, §9)
    fc = packet_of(att=(0.0, DEG(-20.0), 0.0))
    assert fc.accel_attitude_deg() == pytest.approx((0.0, 20.0), abs=1e-9)
    assert fc.quat_attitude_deg() == pytest.approx((0.0, 20.0, 0.0), abs=1e-9)
    assert fc.acc_lsb[0] < 0  # nose down: the FC's forward axis sees −g·sin 20°


def test_combined_attitude_and_heading_through_the_quaternion():
    fc = packet_of(att=(DEG(10.0), DEG(15.0), DEG(-100.0)))
    # FRD θ = +15° is nose up: Betaflight's pitch −15°; ψ = −100° is heading 260°
    assert fc.quat_attitude_deg() == pytest.approx((10.0, -15.0, 260.0), abs=1e-9)
    assert fc.accel_attitude_deg() == pytest.approx((10.0, -15.0), abs=1e-9)


def test_yaw_sets_the_compass_heading_and_velocity_the_course():
    # heading = (360 − plant NWU yaw) mod 360 = the NED yaw ψ (§9)
    v = (3.0, 4.0, -1.0)  # NED: north 3, east 4, climbing 1 m/s
    fc = packet_of(att=(0.0, 0.0, DEG(30.0)), vel=v)
    assert fc.quat_attitude_deg() == pytest.approx((0.0, 0.0, 30.0), abs=1e-9)
    assert fc.vel_enu == (4.0, 3.0, 1.0)
    course = math.degrees(math.atan2(fc.vel_enu[0], fc.vel_enu[1]))  # SITL: atan2(E, N)
    assert course == pytest.approx(math.degrees(math.atan2(4.0, 3.0)))


def test_gyro_signs_match_betaflights_axes():
    # FRD rates: p right-wing-down, q nose-up, r clockwise from above (all positive)
    fc = packet_of(rates=(0.1, 0.2, 0.3))
    raw = struct.unpack(FDM_FORMAT, fdm_packet(0.0, (0.1, 0.2, 0.3), *still()[1:], (0, 0, 0),
                                               (0, 0, 0), World()))  # fmt: skip
    assert raw[1:4] == (0.1, 0.2, -0.3)  # = §9's (p, −q, r) in its nose-down/CCW rates
    # Betaflight: roll right +, pitch nose-down +, yaw counter-clockwise +
    assert fc.gyro == pytest.approx((0.1, -0.2, -0.3))
    assert packet_of(rates=(1.0, 0.0, 0.0)).gyro_lsb == (939, 0, 0)  # §1.3, verified


def test_position_is_lon_lat_alt_and_pressure_the_worlds():
    w = World()
    fc = packet_of(pos=(100.0, -50.0, -20.0), world=w)
    lon, lat, alt = fc.pos
    assert (lat, lon, alt) == w.geodetic(100.0, -50.0, -20.0)
    assert alt == w.home_alt_msl_m + 20.0
    # 100 m north is about 0.0009° of latitude, 50 m west about −0.00059° of longitude
    assert (lat - w.home_lat_deg) * 111_000 == pytest.approx(100.0, rel=0.01)
    assert (lon - w.home_lon_deg) * 111_320 * math.cos(DEG(w.home_lat_deg)) == pytest.approx(
        -50.0, rel=0.01
    )
    assert fc.pressure == pytest.approx(w.pressure_pa(alt))
    # the Gazebo build's baro from the altitude field agrees with the plant's atmosphere
    assert fc.baro_pa() == pytest.approx(fc.pressure, abs=5.0)
    assert packet_of(pressure_pa=90000.0).pressure == 90000.0


def test_mirror_about_undoes_sitls_mirroring():
    w = World()
    origin = (w.home_lat_deg, w.home_lon_deg)
    fc = packet_of(pos=(200.0, 30.0, 0.0), world=w, mirror_about=origin)
    lat_true, lon_true, _ = w.geodetic(200.0, 30.0, 0.0)
    # SITL mirrors about its first packet's position (here: home, mirrored onto itself)
    assert 2 * origin[0] - fc.pos[1] == pytest.approx(lat_true, abs=1e-12)
    assert 2 * origin[1] - fc.pos[0] == pytest.approx(lon_true, abs=1e-12)


def test_bad_fdm_inputs_raise_one_clear_error():
    _, f, a = still()
    with pytest.raises(ValueError, match="non-finite"):
        fdm_packet(0.0, (math.nan, 0, 0), f, a, (0, 0, 0), (0, 0, 0), World())
    with pytest.raises(ValueError, match="expected"):
        fdm_packet(0.0, (0, 0), f, a, (0, 0, 0), (0, 0, 0), World())


# -- servo and RC packets -------------------------------------------------------------------------


def test_servo_packet_parses_and_rejects_wrong_sizes():
    assert parse_servo_packet(struct.pack(SERVO_FORMAT, 0.0, 0.25, 0.5, 1.0)) == (
        0.0,
        0.25,
        0.5,
        1.0,
    )
    good = struct.pack(SERVO_FORMAT, 0.303, 0.303, 0.303, 0.303)
    for bad in (b"", good[:15], good + b"\0", bytes(68), bytes(144), bytes(24)):
        assert parse_servo_packet(bad) is None
    assert parse_servo_packet(struct.pack(SERVO_FORMAT, 0.1, math.nan, 0.1, 0.1)) is None


def test_servo_packet_raw_has_two_padding_bytes():
    # observed 9001 packet: 04 00 | 00 00 | 00 00 7a 44 ×4 | 0… (motorCount 4, 1000.0 µs)
    data = bytes([4, 0, 0, 0]) + bytes.fromhex("00007a44") * 4 + bytes(48)
    assert len(data) == 68
    count, raw = parse_servo_packet_raw(data)
    assert count == 4 and raw[:4] == (1000.0,) * 4 and raw[4:] == (0.0,) * 12
    assert parse_servo_packet_raw(data[:66]) is None and parse_servo_packet_raw(b"") is None


def test_rc_packet_layout():
    data = rc_packet(2.5, [1500, 1500, 1000, 1500, 2000, 1000])
    assert len(data) == 40
    t, *ch = struct.unpack(RC_FORMAT, data)
    assert t == 2.5 and ch == [1500, 1500, 1000, 1500, 2000, 1000] + [0] * 10
    with pytest.raises(ValueError, match="channels"):
        rc_packet(0.0, [1500] * 17)
    with pytest.raises(ValueError, match="70000"):
        rc_packet(0.0, [70000])


# -- motor order ----------------------------------------------------------------------------------

# positions (x forward, y right) of each motor: Betaflight QUADX (§9) and thesis eq. 3.11
BF_POSITIONS = ((-1, 1), (1, 1), (-1, -1), (1, -1))  # M1 RR, M2 FR, M3 RL, M4 FL
THESIS_POSITIONS = ((1, -1), (1, 1), (-1, 1), (-1, -1))  # m1 FL, m2 FR, m3 RR, m4 RL


def test_motor_maps_follow_the_positions():
    bf = (0.11, 0.22, 0.33, 0.44)
    th = betaflight_to_thesis(bf)
    assert th == (0.44, 0.22, 0.11, 0.33)
    assert thesis_to_betaflight(th) == bf
    for i, value in enumerate(bf):
        assert BF_POSITIONS[i] == THESIS_POSITIONS[th.index(value)]


# Betaflight's QUADX mixer (src/main/flight/mixer.c: throttle, roll, pitch, yaw per motor
# M1..M4) and its yaw sign: the yaw PID sum is negated unless yaw_motors_reversed is ON.
BF_QUADX = ((1, -1, 1, -1), (1, -1, -1, 1), (1, 1, 1, 1), (1, 1, -1, -1))


def _closed_loop_sign(axis: int, yaw_motors_reversed: bool) -> float:
    """Sign of what the FC's gyro sees on ``axis`` after a positive PID output on it, through
    the mixer, the motor map, the plant's eq. 3.9 and fdm_packet (> 0: negative feedback)."""
    pid = [0.0, 0.0, 0.0]
    pid[axis] = 1.0
    if not yaw_motors_reversed:
        pid[2] = -pid[2]
    bf = [0.5 + sum(row[1 + a] * pid[a] for a in range(3)) * 0.1 for row in BF_QUADX]
    m1, m2, m3, m4 = betaflight_to_thesis(bf)
    u2, u3, u4 = m1 - m2 - m3 + m4, m1 + m2 - m3 - m4, m1 - m2 + m3 - m4  # eq. 3.9 / kT, kD
    rates = (u2, u3, u4)  # the body rates' initial direction (b1, b2, b3 > 0)
    fc = FcView(fdm_packet(0.0, rates, *still()[1:], (0, 0, 0), (0, 0, 0), World()))
    return fc.gyro[axis]


def test_mixer_plant_and_gyro_close_the_loop_with_negative_feedback():
    assert _closed_loop_sign(0, True) > 0  # roll
    assert _closed_loop_sign(1, True) > 0  # pitch
    assert _closed_loop_sign(2, True) > 0  # yaw: needs yaw_motors_reversed = ON
    assert _closed_loop_sign(2, False) < 0  # ... with the default the yaw loop would diverge


# -- the fake SITL peer ---------------------------------------------------------------------------


def bf_motors(k: int) -> tuple[float, float, float, float]:
    """The motor values (Betaflight order) the fake peer answers FDM packet k with; exactly
    representable as float32."""
    base = (k % 64) / 128
    return (base + 1 / 256, base + 2 / 256, base + 3 / 256, base + 4 / 256)


class FakeSitl:
    """A fake Betaflight SITL on 127.0.0.1: receives FDM packets on an ephemeral port with
    kernel receive timestamps and answers them with servo packets from its own socket, as
    SITL's motor link does. ``answer(k)`` → how many FDM packets to hold before answering
    (0: at once) or None to drop the reply; held replies go out in arrival order."""

    def __init__(self, answer=lambda k: 0) -> None:
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.bind((LOOPBACK, 0))
        self.rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.rx.settimeout(0.02)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port = self.rx.getsockname()[1]
        self.answer = answer
        self.packets: list[tuple[float, bytes]] = []  # (kernel receive time, datagram)
        self.replied: list[int] = []  # FDM packet index of each reply, in sending order
        self._held: list[tuple[int, int]] = []  # (release after packet index, k)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.servo_address: tuple[str, int] | None = None

    def start(self, servo_address: tuple[str, int]) -> FakeSitl:
        self.servo_address = servo_address
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.rx.close()
        self.tx.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, anc, _, _ = self.rx.recvmsg(4096, socket.CMSG_SPACE(16))
            except TimeoutError:
                continue
            except OSError:
                return
            stamp = time.time()
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                    sec, ns = struct.unpack("qq", payload[:16])
                    stamp = sec + ns * 1e-9
            k = len(self.packets)
            self.packets.append((stamp, data))
            if len(data) != FDM_SIZE:
                continue
            hold = self.answer(k)
            if hold is not None:
                self._held.append((k + hold, k))
            due = [h for h in self._held if h[0] <= k]
            self._held = [h for h in self._held if h[0] > k]
            for _, j in due:
                self.tx.sendto(struct.pack(SERVO_FORMAT, *bf_motors(j)), self.servo_address)
                self.replied.append(j)


@pytest.fixture
def peer_factory():
    peers = []

    def make(answer=lambda k: 0):
        p = FakeSitl(answer)
        peers.append(p)
        return p

    yield make
    for p in peers:
        p.stop()


def wait_for(predicate, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_send_state_of_a_real_plant(peer_factory):
    world = World()
    plant = Plant()  # resting level on its gear: specific force ≈ (0, 0, −g)
    peer = peer_factory()
    with BetaflightSitl(fdm_port=peer.port, servo_port=0) as sitl:
        peer.start(sitl.servo_address)
        assert sitl.send_state(0.25, plant, world)
        wait_for(lambda: len(peer.packets) == 1)
    _, data = peer.packets[0]
    pos, vel, att, rates, f_body, _ = plant.sensor_truth()
    assert data == fdm_packet(0.25, rates, f_body, att, vel, pos, world)
    fc = FcView(data)
    assert fc.acc == pytest.approx((0.0, 0.0, plant.params.gravity), abs=1e-3)
    assert fc.acc_lsb == (0, 0, 256)
    assert fc.pos[2] == pytest.approx(world.home_alt_msl_m - pos[2])


def test_paced_exchange_at_1khz_maps_and_applies_the_newest(peer_factory):
    """250 ticks at 1 kHz, an FDM packet every tick, replies at once (the SITL case)."""
    world, plant = World(), Plant()
    peer = peer_factory()
    n = 250
    applied = []
    with BetaflightSitl(fdm_port=peer.port, servo_port=0) as sitl:
        peer.start(sitl.servo_address)
        pwm = sitl.motors
        assert pwm == (0.0, 0.0, 0.0, 0.0)
        for k in range(n):
            assert sitl.send_state(k * 1e-3, plant, world)
            got = sitl.poll_motors()
            if got is not None:
                pwm = got
                applied.append(got)
            plant.step(pwm, 1e-3)
        wait_for(lambda: len(peer.replied) == n)
        wait_for(lambda: sitl.poll_motors() is not None or sitl.counters.replies == n)
        stats = sitl.stats()
        final = sitl.motors
    # every datagram is an FDM packet with increasing timestamps, one per tick
    assert len(peer.packets) == n and all(len(d) == FDM_SIZE for _, d in peer.packets)
    stamps = [struct.unpack(FDM_FORMAT, d)[0] for _, d in peer.packets]
    assert stamps == [k * 1e-3 for k in range(n)]
    # The schedule against the wall clock (intervals, the Δsim/Δwall ratio SITL sets its clock
    # rate from) is pinned with a fake clock below and measured on real sockets by
    # bench/sitl_pacing.py: a busy host stretches real intervals, so no test asserts them.
    # replies mapped to thesis order; the last applied is the last answered packet's
    expected = {betaflight_to_thesis(bf_motors(k)) for k in range(n)}
    assert applied and set(applied) <= expected
    assert final == betaflight_to_thesis(bf_motors(n - 1))
    assert stats["fdm_sent"] == n and stats["replies"] == n and stats["bad"] == 0
    assert stats["latency_median_s"] is not None and stats["latency_median_s"] > 0.0


def test_lagging_and_lost_replies_never_block(peer_factory):
    """Replies held back 3 packets, every 4th lost: polls return at once, apply the newest
    waiting, and count the superseded and the unanswered."""
    world, plant = World(), Plant()
    peer = peer_factory(answer=lambda k: None if k % 4 == 3 else 3)
    n = 120
    possible = {betaflight_to_thesis(bf_motors(j)) for j in range(n) if j % 4 != 3}
    with BetaflightSitl(fdm_port=peer.port, servo_port=0) as sitl:
        peer.start(sitl.servo_address)
        for k in range(n):
            sitl.send_state(k * 2e-3, plant, world)  # FDM at 500 Hz
            got = sitl.poll_motors()  # never waits: nothing waiting is None at once
            assert got is None or got in possible
        wait_for(lambda: len(peer.packets) == n)
        time.sleep(0.01)
        sitl.poll_motors()
        stats = sitl.stats()
        final = sitl.motors
    assert all(j % 4 != 3 for j in peer.replied)
    assert final == betaflight_to_thesis(bf_motors(peer.replied[-1]))
    answered = [j for j in range(n) if j % 4 != 3 and j + 3 < n]  # the last three still held
    assert peer.replied == answered
    assert stats["replies"] == len(answered) == 88
    assert stats["unanswered"] == n - 88
    assert stats["stale"] == 0 or stats["stale"] < stats["replies"]


def test_superseded_and_malformed_datagrams_are_counted():
    with BetaflightSitl(servo_port=0) as sitl:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for j in range(5):
                tx.sendto(struct.pack(SERVO_FORMAT, *bf_motors(j)), sitl.servo_address)
            for junk in (b"", b"\x01", bytes(15), bytes(17), bytes(68), bytes(144),
                         struct.pack(SERVO_FORMAT, math.inf, 0, 0, 0)):  # fmt: skip
                tx.sendto(junk, sitl.servo_address)
            time.sleep(0.02)  # all twelve queued: one poll reads them all
            assert sitl.poll_motors() == betaflight_to_thesis(bf_motors(4))
            c = sitl.counters
            assert (c.bad, c.replies, c.stale) == (7, 5, 4)  # the four older replies superseded
            assert sitl.motors == betaflight_to_thesis(bf_motors(4))
            # 3D-mode or out-of-range values are clamped to the plant's [0, 1]
            tx.sendto(struct.pack(SERVO_FORMAT, -0.5, 1.5, 0.25, 0.0), sitl.servo_address)
            wait_for(lambda: sitl.poll_motors() is not None)
            assert sitl.motors == (0.0, 1.0, 0.0, 0.25)
            assert sitl.poll_motors() is None  # nothing waiting: None, held motors unchanged
            assert sitl.motors == (0.0, 1.0, 0.0, 0.25)
        finally:
            tx.close()


def test_a_burst_is_refused_or_spread(peer_factory):
    world, plant = World(), Plant()
    peer = peer_factory(answer=lambda k: None)
    with BetaflightSitl(fdm_port=peer.port, servo_port=0, pacing="skip") as sitl:
        peer.start(sitl.servo_address)
        sent = sum(sitl.send_state(k * 1e-3, plant, world) for k in range(100))
        assert sent >= 1 and sent == sitl.counters.fdm_sent
        assert sitl.counters.skipped == 100 - sent  # refused, never queued
        wait_for(lambda: len(peer.packets) == sent)
    # how many a burst gets through depends on the host's speed: the rule itself is pinned
    # with a fake clock in test_skip_pacing_refuses_early_packets


# -- pacing with a fake clock ---------------------------------------------------------------------


class FakeTime:
    def __init__(self) -> None:
        self.now = 10.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


@pytest.fixture
def sink():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    yield s
    s.close()


PKT = fdm_packet(0.0, *still(), (0, 0, 0), (0, 0, 0), World())


def fake_link(sink, pacing="wait", **kw):
    ft = FakeTime()
    link = BetaflightSitl(fdm_port=sink.getsockname()[1], servo_port=0, pacing=pacing,
                          spin_s=0.0, clock=ft.clock, sleep=ft.sleep, **kw)  # fmt: skip
    return link, ft


def test_wait_pacing_sleeps_until_the_schedule(sink):
    link, ft = fake_link(sink, min_interval_s=0.0008, trail_s=0.001)
    with link:
        assert link.send_fdm(0.0, PKT)
        assert link.send_fdm(0.001, PKT)  # due at first + 1 ms + trail
        assert ft.now == pytest.approx(10.002)
        ft.now += 0.0005  # the caller was slow; the next is due at 10.003
        assert link.send_fdm(0.002, PKT)
        assert ft.now == pytest.approx(10.003)
        ft.now += 0.0012  # overshoot: 10.0042; the next is kept 0.9 × Δsim away: 10.0051
        assert link.send_fdm(0.003, PKT) and ft.now == pytest.approx(10.0042)
        assert link.send_fdm(0.004, PKT) and ft.now == pytest.approx(10.0051)
        assert link.counters.fdm_sent == 5 and link.counters.skipped == 0


def test_a_late_packet_is_not_followed_by_a_bunch(sink):
    """Every pair of packets leaves at least min_gap_ratio × its Δsim apart: after a late one
    the schedule is caught up at most at 1/0.9 of real time, never in a burst."""
    link, ft = fake_link(sink, min_interval_s=0.0, trail_s=0.0, max_lag_s=0.02)
    with link:
        link.send_fdm(0.0, PKT)
        ft.now += 0.010  # 10 ms late for the 2 ms packet (under max_lag: no re-anchor)
        walls = []
        for k in range(1, 70):  # 0.2 ms caught up per packet: 50 packets for the 10 ms
            link.send_fdm(k * 0.002, PKT)
            walls.append(ft.now)
        gaps = [b - a for a, b in itertools.pairwise(walls)]
        assert min(gaps) == pytest.approx(0.0018)  # 0.9 × 2 ms while catching up
        assert gaps[-1] == pytest.approx(0.002)  # back on the schedule
        assert link.stats()["send_ratio_p99"] == pytest.approx(1 / 0.9)


def test_skip_pacing_refuses_early_packets(sink):
    link, ft = fake_link(sink, pacing="skip", min_interval_s=0.0008, trail_s=0.0)
    with link:
        assert link.send_fdm(0.0, PKT)
        assert not link.send_fdm(0.001, PKT) and ft.sleeps == []
        ft.now += 0.001
        assert link.send_fdm(0.001, PKT)
        assert link.counters.skipped == 1 and link.counters.fdm_sent == 2


def test_a_stall_is_not_followed_by_a_burst(sink):
    link, ft = fake_link(sink, min_interval_s=0.0008, trail_s=0.001, max_lag_s=0.02)
    with link:
        link.send_fdm(0.0, PKT)
        ft.now += 1.0  # the runner stalled a second
        assert link.send_fdm(0.001, PKT) and ft.sleeps == []
        assert link.counters.reanchored == 1
        before = ft.now
        for k in range(2, 12):  # catching up: paced at real time from the stall on
            link.send_fdm(k * 1e-3, PKT)
        assert ft.now - before == pytest.approx(0.010)
        assert link.counters.long_steps == 0


def test_timestamps_must_increase(sink):
    link, _ = fake_link(sink)
    with link:
        link.send_fdm(1.0, PKT)
        for t in (1.0, 0.5, math.nan):
            with pytest.raises(ValueError, match="timestamp"):
                link.send_fdm(t, PKT)
        with pytest.raises(ValueError, match="144"):
            link.send_fdm(2.0, PKT[:100])


def test_reply_latency_is_timed_from_the_newest_packet_before_it(sink):
    link, ft = fake_link(sink)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with link:
            link.send_fdm(0.0, PKT)
            time.sleep(0.003)
            tx.sendto(struct.pack(SERVO_FORMAT, *bf_motors(0)), link.servo_address)
            time.sleep(0.005)  # polled late: the kernel's arrival stamp still times it
            wait_for(lambda: link.poll_motors() is not None)
            s = link.stats()
            assert s["latency_median_s"] >= 0.003  # the reply left 3 ms after the packet
            assert (s["replies"], s["unanswered"], s["reply_fraction"]) == (1, 0, 1.0)
            assert link.reply_age_s() == 0.0  # the fake clock has not moved since the poll
            for k in (1, 2, 3):
                ft.now += 0.002
                link.send_fdm(k * 0.002, PKT)
            assert link.stats()["unanswered"] == 3
    finally:
        tx.close()


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="pacing"):
        BetaflightSitl(servo_port=0, pacing="burst")
    with pytest.raises(ValueError, match="min_interval_s"):
        BetaflightSitl(servo_port=0, min_interval_s=-1.0)
    with pytest.raises(ValueError, match="fdm_port"):
        BetaflightSitl(servo_port=0, fdm_port=70000)
    with BetaflightSitl(servo_port=0) as a, pytest.raises(OSError, match="servo packets"):
        BetaflightSitl(servo_port=a.servo_address[1])


# -- SITL's own clock, read over MSP ----------------------------------------------------------


def test_the_clock_probe_reads_the_fcs_rate_against_sim_time():
    """A scripted FC whose clock runs 1.2× sim time: the probe sets its RTC, asks MSP_RTC
    every 0.25 s of sim time and reports 1.2; replies answered within the same sim instant,
    so nothing here depends on the wall clock."""
    server = socket.create_server(("127.0.0.1", 0))
    probe = FcClockProbe("127.0.0.1", server.getsockname()[1], every_s=0.25, window_s=2.0)
    conn, _ = server.accept()
    conn.settimeout(5)
    parser = msp.MspParser.for_flight_controller()
    offset_ms = None
    try:
        t = 0.0
        for _ in range(48):  # 12 s of sim time
            probe.poll(t)  # sends MSP_RTC when due
            fc_ms = round(1.2 * t * 1000)
            for f in parser.feed(conn.recv(4096)):
                if f.cmd == MSP_SET_RTC:
                    secs, millis = struct.unpack("<IH", bytes(f.payload))
                    offset_ms = secs * 1000 + millis - fc_ms
                elif f.cmd == MSP_RTC:
                    stamp = time.gmtime((offset_ms + fc_ms) // 1000)
                    payload = struct.pack("<HBBBBBH", stamp.tm_year, stamp.tm_mon, stamp.tm_mday,
                                          stamp.tm_hour, stamp.tm_min, stamp.tm_sec,
                                          (offset_ms + fc_ms) % 1000)  # fmt: skip
                    conn.sendall(msp.encode_response(MSP_RTC, payload))
            wait_for(lambda t=t: (probe.samples and probe.samples[-1][0] == t) or probe.poll(t))
            t += 0.25
        stats = probe.stats()
    finally:
        probe.close()
        conn.close()
        server.close()
    assert offset_ms is not None and len(probe.samples) == 48
    assert stats["fc_clock_ratio_p50"] == pytest.approx(1.2, abs=1e-3)
    assert stats["fc_clock_ratio_p1"] == pytest.approx(1.2, abs=1e-3)
    assert stats["fc_clock_ratio_p99"] == pytest.approx(1.2, abs=1e-3)
    assert stats["fc_clock_ratio_run"] == pytest.approx(1.2, abs=1e-3)


def test_the_clock_probe_says_why_it_measured_nothing():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    probe = FcClockProbe("127.0.0.1", port)
    probe.poll(0.0)
    assert probe.error.startswith(f"no MSP port at 127.0.0.1:{port}")
    assert probe.stats()["fc_clock_ratio_p50"] is None


# -- 4.5's sitl.c (src/main/target/SITL/sitl.c at 4.5.5) ---------------------------------------


def _quat_to_bf_euler_deg(q):
    """Betaflight 4.5's imuSetAttitudeQuat + imuUpdateEulerAngles as measured on 4.5.5 SITL:
    MSP_ATTITUDE roll, pitch (nose down +), heading, of the packet quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return math.degrees(roll), -math.degrees(pitch), math.degrees(yaw) % 360


@pytest.mark.parametrize(
    ("att_deg", "msp_deg"),
    [((10, 0, 0), (10, 0, 0)), ((0, 10, 0), (0, -10, 0)), ((0, 0, 30), (0, 0, 30))],
)
def test_a_4_5_packet_carries_the_attitude_4_5_reads_back(att_deg, msp_deg):
    """4.5.5 SITL, fed a still attitude, answered MSP_ATTITUDE roll 100, pitch −100 (nose
    up 10°), heading 30 (docs/betaflight-sitl.md §9): the quaternion is body FRD → NED."""
    att = tuple(DEG(a) for a in att_deg)
    raw = struct.unpack(FDM_FORMAT, fdm_packet(0.0, (0, 0, 0), (0, 0, -9.80665), att, (0, 0, 0),
                                               (0, 0, 0), World(), generation="4.5"))  # fmt: skip
    got = _quat_to_bf_euler_deg(raw[7:11])
    assert got[:2] == pytest.approx(msp_deg[:2], abs=1e-9)
    assert got[2] == pytest.approx(msp_deg[2] % 360, abs=1e-9)


def test_4_5_reads_the_yaw_rate_with_the_other_sign():
    rates = (0.1, 0.2, 0.3)
    master = struct.unpack(FDM_FORMAT, fdm_packet(0.0, rates, *still()[1:], (0, 0, 0), (0, 0, 0),
                                                  World()))  # fmt: skip
    v45 = struct.unpack(FDM_FORMAT, fdm_packet(0.0, rates, *still()[1:], (0, 0, 0), (0, 0, 0),
                                               World(), generation="4.5"))  # fmt: skip
    # 4.5: x = +pkt[0], y = −pkt[1], z = −pkt[2]; master: z = +pkt[2]; both want CCW +
    assert master[1:4] == (0.1, 0.2, -0.3) and v45[1:4] == (0.1, 0.2, 0.3)
    assert master[4:7] == v45[4:7]  # the accelerometer is read alike
    with pytest.raises(ValueError, match="generation"):
        fdm_packet(0.0, rates, *still()[1:], (0, 0, 0), (0, 0, 0), World(), generation="4.4")


def test_4_5_motors_come_in_the_gazebo_plugins_order(peer_factory):
    """4.5's pwmCompleteMotorUpdate sends M2, M3, M4, M1; the bridge puts them back."""
    world, plant = World(), Plant()
    peer = peer_factory()
    with BetaflightSitl(fdm_port=peer.port, servo_port=0, generation="4.5") as sitl:
        peer.start(sitl.servo_address)
        assert sitl.send_state(0.0, plant, world)
        wait_for(lambda: sitl.poll_motors() is not None)
        got = sitl.motors
    m = bf_motors(0)  # what the peer sent, as packet slots 0..3
    assert got == betaflight_to_thesis((m[3], m[0], m[1], m[2]))


def test_the_generation_follows_the_msp_api_version():
    assert generation_for((1, 46)) == "4.5"  # 4.5.5
    assert generation_for((1, 45)) == "4.5"
    assert generation_for((1, 47)) == "master"  # 2025.12: src/platform/SIMULATOR
    assert generation_for((1, 49)) == "master"  # master 301d01a
