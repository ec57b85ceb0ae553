"""The MAVLink HIL bridge against a pymavlink peer playing the flight controller.

Every exchange runs over real UDP sockets on 127.0.0.1 (ephemeral ports); the peer is a plain
``pymavlink.mavutil`` connection, so each frame the bridge sends is decoded by pymavlink's own
parser, not ours. Independent references:

- the ICAO standard atmosphere's published table (1000 m: 898.746 hPa, 8.50 °C; 2000 m:
  794.952 hPa) and its formula written out here;
- ``scipy.spatial.transform.Rotation`` for the quaternion, the body-frame field and the
  specific force of a tilted drone;
- the ZYX rate kinematics written out here for the gyro;
- a spherical-Earth distance for the GNSS offset;
- the plant's own equations (thrust left/right/front/rear) for which way PX4's motors turn it.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common
from scipy.spatial.transform import Rotation

from protocol import mavlink as mv
from sim_bridge import cli
from sim_bridge.fc import hil
from sim_bridge.fc.hil import (
    NO_NOISE,
    HilBridge,
    HilNoise,
    LockstepTimeout,
    open_connection,
    parse_url,
    pressure_altitude_m,
    px4_controls_to_thesis,
    quaternion_from_euler,
)
from sim_bridge.world.environment import World, rotation_body_to_ned
from sim_bridge.world.plant import Plant, PlantParams

ARMED_MODE = 1 | 128  # PX4: custom mode | armed
G = 9.81


class FakeClock:
    """Wall time the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make_peer():
    """A pymavlink peer (the FC, system 1 component 1) listening on an ephemeral port."""
    peer = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    return peer, peer.port.getsockname()[1]


def make_pair(plant=None, world=None, **kw):
    """(bridge, peer): the bridge sends to the peer (udpout), the peer answers to the
    address it learnt from the bridge's first datagram."""
    peer, port = make_peer()
    kw.setdefault("noise", None)
    bridge = HilBridge(
        open_connection(f"udpout:127.0.0.1:{port}"),
        plant if plant is not None else Plant(),
        world if world is not None else World(),
        **kw,
    )
    return bridge, peer


@pytest.fixture
def closing():
    opened = []
    yield opened.append
    for thing in opened:
        thing.close()


def drain(peer, wait: float = 0.0) -> list:
    """Every message waiting at the peer (optionally waiting ``wait`` s for the first)."""
    out = []
    if wait:
        m = peer.recv_match(blocking=True, timeout=wait)
        if m is None:
            return out
        out.append(m)
    while True:
        m = peer.recv_match(blocking=False)
        if m is None:
            return out
        out.append(m)


def first(messages, name):
    return next(m for m in messages if m.get_type() == name)


def free_plant(state=None) -> Plant:
    """A plant without a ground, at the given state (default: at home, still)."""
    return Plant(PlantParams(ground=False), state=state if state is not None else [0.0] * 12)


def state_of(roll=0.0, droll=0.0, pitch=0.0, dpitch=0.0, yaw=0.0, dyaw=0.0, pos=(0, 0, 0),
             vel=(0, 0, 0)) -> list[float]:  # fmt: skip
    return [roll, droll, pitch, dpitch, yaw, dyaw, pos[0], vel[0], pos[1], vel[1], pos[2], vel[2]]


def isa_pressure_hpa(alt_m: float) -> float:
    return 1013.25 * (1 - 0.0065 * alt_m / 288.15) ** (9.80665 / (287.05287 * 0.0065))


def send_armed(peer, controls, mode=ARMED_MODE) -> None:
    peer.mav.send(mv.hil_actuator_controls(0, controls, mode=mode))


def settle() -> None:
    time.sleep(0.01)  # loopback delivery is immediate; this only yields to the kernel


# -- pure helpers ----------------------------------------------------------------------------


def test_quaternion_matches_scipy_and_the_thesis_rotation():
    rng = np.random.default_rng(7)
    for _ in range(200):
        roll, pitch, yaw = (
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-1.5, 1.5),
            rng.uniform(-math.pi, math.pi),
        )
        w, x, y, z = quaternion_from_euler(roll, pitch, yaw)
        ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()  # x, y, z, w
        sign = 1.0 if ref[3] >= 0 else -1.0
        assert np.allclose([x, y, z, w], sign * ref, atol=1e-12)
        assert w >= 0
        matrix = Rotation.from_quat([x, y, z, w]).as_matrix()
        assert np.allclose(matrix, rotation_body_to_ned(roll, pitch, yaw), atol=1e-12)


def test_pressure_altitude_against_the_isa_table():
    assert pressure_altitude_m(101325.0) == pytest.approx(0.0, abs=1e-9)
    assert pressure_altitude_m(89874.6) == pytest.approx(1000.0, abs=0.05)
    assert pressure_altitude_m(79495.2) == pytest.approx(2000.0, abs=0.05)
    world = World()
    for alt in (-200.0, 0.0, 123.4, 1000.0, 4500.0):
        assert pressure_altitude_m(world.pressure_pa(alt)) == pytest.approx(alt, abs=1e-6)
    with pytest.raises(ValueError, match="pressure"):
        pressure_altitude_m(0.0)


def test_px4_quad_x_order_maps_to_the_thesis_order_by_position():
    # PX4 quad X: motor 1 front-right, 2 rear-left, 3 front-left, 4 rear-right
    fr, rl, fl, rr = 0.11, 0.22, 0.33, 0.44
    # thesis: m1 front-left, m2 front-right, m3 rear-right, m4 rear-left
    assert px4_controls_to_thesis([fr, rl, fl, rr] + [0.9] * 12) == (fl, fr, rr, rl)
    assert px4_controls_to_thesis([1.5, -0.2, float("nan"), 1.0]) == (0.0, 1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="four"):
        px4_controls_to_thesis([0.1, 0.2])


def test_noise_validation_and_scaling():
    assert HilNoise().scaled(2).accel_mps2 == pytest.approx(0.05)
    assert HilNoise().scaled(0) == NO_NOISE
    with pytest.raises(ValueError, match="gyro_rad_s"):
        HilNoise(gyro_rad_s=-1.0)
    with pytest.raises(ValueError, match="noise scale"):
        HilNoise().scaled(-1)


# -- what the bridge sends --------------------------------------------------------------------


def test_level_and_still_hil_sensor(closing):
    world = World()
    bridge, peer = make_pair(free_plant(), world)
    closing(bridge)
    closing(peer)
    bridge.step()
    sensor = first(drain(peer, wait=1.0), "HIL_SENSOR")
    # free fall from rest: nothing but gravity, so the accelerometer reads 0; the resting
    # plant below reads −g. Here the field and the baro at exactly the home altitude.
    assert sensor.time_usec == 0
    assert sensor.id == 0
    assert sensor.fields_updated == 0x1BFF  # accel, gyro, mag, baro; no diff pressure
    assert sensor.fields_updated & 0b111 == 0b111
    assert sensor.fields_updated & 0b111000 == 0b111000
    assert sensor.fields_updated & 0b111000000 == 0b111000000
    assert sensor.fields_updated & 0b1101000000000 == 0b1101000000000
    assert sensor.fields_updated & common.HIL_SENSOR_UPDATED_DIFF_PRESSURE == 0
    assert sensor.abs_pressure == pytest.approx(898.746, abs=0.01)  # ISA table, 1000 m
    assert sensor.abs_pressure == pytest.approx(isa_pressure_hpa(1000.0), rel=1e-6)
    assert sensor.pressure_alt == pytest.approx(1000.0, abs=1e-3)
    assert sensor.temperature == pytest.approx(8.5, abs=1e-4)
    north, east, down = world.magnetic_field_ned()
    assert (sensor.xmag, sensor.ymag, sensor.zmag) == pytest.approx(
        (north / 100, east / 100, down / 100), rel=1e-6
    )
    assert math.hypot(sensor.xmag, sensor.ymag, sensor.zmag) == pytest.approx(0.49, rel=1e-6)


def test_resting_on_the_ground_reads_minus_g(closing):
    plant = Plant()  # resting level on its gear
    bridge, peer = make_pair(plant)
    closing(bridge)
    closing(peer)
    bridge.step()
    sensor = first(drain(peer, wait=1.0), "HIL_SENSOR")
    assert (sensor.xacc, sensor.yacc) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert sensor.zacc == pytest.approx(-G, abs=1e-5)
    assert (sensor.xgyro, sensor.ygyro, sensor.zgyro) == pytest.approx((0, 0, 0), abs=1e-9)
    alt = 1000.0 - plant.position()[2]
    assert sensor.abs_pressure == pytest.approx(isa_pressure_hpa(alt), rel=1e-6)
    assert sensor.pressure_alt == pytest.approx(alt, abs=1e-3)


def test_tilted_spinning_moving_drone(closing):
    roll, pitch, yaw = 0.3, -0.2, 2.0
    droll, dpitch, dyaw = 0.5, 0.1, -0.3
    vel = (3.0, -1.0, 0.5)
    plant = free_plant(state_of(roll, droll, pitch, dpitch, yaw, dyaw, (5, 6, -7), vel))
    world = World()
    bridge, peer = make_pair(plant, world)
    closing(bridge)
    closing(peer)
    bridge.step()
    got = drain(peer, wait=1.0)
    sensor, state = first(got, "HIL_SENSOR"), first(got, "HIL_STATE_QUATERNION")

    rot = Rotation.from_euler("ZYX", [yaw, pitch, roll])  # body → NED
    m = plant.params
    drag_ned = -m.drag_n_per_mps * np.array(vel)  # the only force besides gravity
    accel_body = rot.inv().apply(drag_ned / m.mass)  # specific force: (a − g)·… = F/m
    assert (sensor.xacc, sensor.yacc, sensor.zacc) == pytest.approx(accel_body, abs=1e-6)
    # ZYX kinematics: (p, q, r) from the Euler rates
    p = droll - math.sin(pitch) * dyaw
    q = math.cos(roll) * dpitch + math.sin(roll) * math.cos(pitch) * dyaw
    r = -math.sin(roll) * dpitch + math.cos(roll) * math.cos(pitch) * dyaw
    assert (sensor.xgyro, sensor.ygyro, sensor.zgyro) == pytest.approx((p, q, r), abs=1e-6)
    mag_body = rot.inv().apply(world.magnetic_field_ned()) / 100
    assert (sensor.xmag, sensor.ymag, sensor.zmag) == pytest.approx(mag_body, abs=1e-7)
    assert sensor.pressure_alt == pytest.approx(1007.0, abs=1e-3)

    qw, qx, qy, qz = state.attitude_quaternion
    ref = rot.as_quat()
    ref = ref if ref[3] >= 0 else -ref
    assert (qx, qy, qz, qw) == pytest.approx(tuple(ref), abs=1e-7)
    assert (state.rollspeed, state.pitchspeed, state.yawspeed) == pytest.approx((p, q, r), abs=1e-6)
    assert (state.vx, state.vy, state.vz) == (300, -100, 50)
    assert state.alt == 1_007_000
    lat, lon, _ = world.geodetic(5, 6, -7)
    assert (state.lat, state.lon) == (round(lat * 1e7), round(lon * 1e7))
    # NED kinematic acceleration in mG: gravity plus drag over mass
    acc_ned = np.array([0.0, 0.0, m.gravity]) + drag_ned / m.mass
    assert (state.xacc, state.yacc, state.zacc) == tuple(round(a / 9.80665 * 1000) for a in acc_ned)


def test_hil_gps_at_home_and_at_an_offset(closing):
    world = World()
    bridge, peer = make_pair(Plant(), world)
    closing(bridge)
    closing(peer)
    bridge.step()
    gps = first(drain(peer, wait=1.0), "HIL_GPS")
    assert (gps.lat, gps.lon) == (398_700_000, 327_500_000)  # the world's origin
    assert gps.fix_type == 3 and gps.satellites_visible == 10
    assert (gps.eph, gps.epv) == (100, 150)
    assert (gps.vn, gps.ve, gps.vd, gps.vel) == (0, 0, 0, 0)
    assert gps.cog == 65535  # standing still: course unknown

    plant = free_plant(state_of(pos=(100.0, -50.0, -20.0), vel=(3.0, 4.0, -1.0)))
    bridge, peer = make_pair(plant, world)
    closing(bridge)
    closing(peer)
    bridge.step()
    gps = first(drain(peer, wait=1.0), "HIL_GPS")
    lat, lon, _ = world.geodetic(100.0, -50.0, -20.0)
    assert (gps.lat, gps.lon, gps.alt) == (round(lat * 1e7), round(lon * 1e7), 1_020_000)
    # independent: a spherical Earth of mean radius puts the fix 111.8 m from home
    r = 6_371_000.0
    phi0 = math.radians(39.87)
    dn = math.radians(gps.lat / 1e7 - 39.87) * r
    de = math.radians(gps.lon / 1e7 - 32.75) * r * math.cos(phi0)
    assert dn == pytest.approx(100.0, rel=0.01) and de == pytest.approx(-50.0, rel=0.01)
    assert (gps.vn, gps.ve, gps.vd, gps.vel) == (300, 400, -100, 500)
    assert gps.cog == round(math.degrees(math.atan2(4, 3)) * 100)


def test_rates_per_simulated_second(closing):
    bridge, peer = make_pair(Plant())
    closing(bridge)
    closing(peer)
    got = []
    for k in range(1000):
        bridge.step(0.001)
        if k % 20 == 19:
            got += drain(peer)
    got += drain(peer, wait=0.05)
    names = [m.get_type() for m in got]
    assert names.count("HIL_SENSOR") == 250
    assert names.count("HIL_GPS") == 10
    assert names.count("HIL_STATE_QUATERNION") == 50
    assert names.count("HEARTBEAT") == 1
    sensor_t = [m.time_usec for m in got if m.get_type() == "HIL_SENSOR"]
    assert sensor_t == list(range(0, 1_000_000, 4000))
    gps_t = [m.time_usec for m in got if m.get_type() == "HIL_GPS"]
    assert gps_t == list(range(0, 1_000_000, 100_000))
    assert bridge.stats.sent["HIL_SENSOR"] == 250
    assert bridge.plant.t == pytest.approx(1.0)
    hb = first(got, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (common.MAV_TYPE_GENERIC, common.MAV_AUTOPILOT_INVALID)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 200)


def test_slower_mag_and_baro_set_their_bits_only_when_carried(closing):
    bridge, peer = make_pair(Plant(), sensor_hz=500, mag_hz=100, baro_hz=50)
    closing(bridge)
    closing(peer)
    got = []
    for k in range(1000):
        bridge.step(0.001)
        if k % 20 == 19:
            got += drain(peer)
    got += drain(peer, wait=0.05)
    sensors = [m for m in got if m.get_type() == "HIL_SENSOR"]
    assert len(sensors) == 500
    assert all(m.fields_updated & 0b111111 == 0b111111 for m in sensors)
    assert sum(m.fields_updated & 0b111000000 == 0b111000000 for m in sensors) == 100
    assert sum(m.fields_updated & 0b1101000000000 == 0b1101000000000 for m in sensors) == 50
    assert all(m.fields_updated & 0b111000000 in (0, 0b111000000) for m in sensors)


def test_noise_is_seeded_and_has_the_table_4_1_sigma():
    class Sink:
        def __init__(self):
            self.data = bytearray()

        def write(self, b):
            self.data += b

        def recv(self, n=None):
            return b""

        def select(self, timeout):
            return False

    def zacc(seed):
        sink = Sink()
        bridge = HilBridge(sink, Plant(), World(), seed=seed, gps_hz=1, state_hz=1)
        for _ in range(2000):
            bridge.step(0.004)
        parser = common.MAVLink(None)  # pymavlink's own decoder
        msgs = parser.parse_buffer(bytes(sink.data))
        return np.array([m.zacc for m in msgs if m.get_type() == "HIL_SENSOR"])

    a, b, c = zacc(1), zacc(1), zacc(2)
    assert len(a) == 2000
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.mean() == pytest.approx(-G, abs=0.004)
    assert a.std() == pytest.approx(0.025, rel=0.1)


# -- what the bridge receives ---------------------------------------------------------------


def test_armed_actuators_drive_the_motors_in_thesis_order(closing):
    plant = free_plant(state_of(pos=(0, 0, -10)))
    bridge, peer = make_pair(plant)
    closing(bridge)
    closing(peer)
    bridge.step()
    drain(peer, wait=1.0)  # the peer now knows the bridge's address
    send_armed(peer, [0.11, 0.22, 0.33, 0.44])  # PX4 motors 1 FR, 2 RL, 3 FL, 4 RR
    settle()
    bridge.step()
    want = (0.33, 0.11, 0.44, 0.22)  # thesis m1 FL, m2 FR, m3 RR, m4 RL
    assert plant.motor_pwm() == pytest.approx(want, abs=1e-7)
    assert bridge.motor_pwm == pytest.approx(want, abs=1e-7)
    assert bridge.fc_armed
    assert bridge.stats.received["HIL_ACTUATOR_CONTROLS"] == 1
    assert bridge.stats.latency_count == 1

    send_armed(peer, [0.5, 0.5, 0.5, 0.5], mode=1)  # custom mode, not armed
    settle()
    bridge.step()
    assert plant.motor_pwm() == (0.0, 0.0, 0.0, 0.0)
    assert not bridge.fc_armed


def test_px4_torques_act_on_the_thesis_plant_as_px4_means_them(closing):
    """Roll and pitch commands in PX4's motor order turn the thesis plant the right way;
    yaw is reversed with PX4's stock spin directions (see the module doc)."""

    def response(controls):
        plant = free_plant(state_of(pos=(0, 0, -10)))
        bridge, peer = make_pair(plant)
        closing(bridge)
        closing(peer)
        bridge.step()
        drain(peer, wait=1.0)
        send_armed(peer, controls)
        settle()
        for _ in range(20):
            bridge.step()
        return plant.body_rates()

    base = 0.3
    hi, lo = base + 0.02, base - 0.02
    # PX4 motors: 1 FR, 2 RL, 3 FL, 4 RR
    p, _, _ = response([lo, hi, hi, lo])  # left motors harder: roll right (+p)
    assert p > 0.05
    _, q, _ = response([hi, lo, hi, lo])  # front motors harder: pitch up (+q)
    assert q > 0.05
    # PX4 yaw right (+r) speeds up its CCW motors 1 and 2; the thesis plant's CCW pair is
    # front-left/rear-right, so the drone yaws left instead
    _, _, r = response([hi, hi, lo, lo])
    assert r < -0.01


def test_set_message_interval_for_the_ground_truth(closing):
    bridge, peer = make_pair(Plant())
    closing(bridge)
    closing(peer)
    bridge.step()
    drain(peer, wait=1.0)
    peer.mav.send(
        mv.command_long(1, 200, common.MAV_CMD_SET_MESSAGE_INTERVAL, [115, 5000])  # 200 Hz
    )
    peer.mav.send(mv.command_long(1, 200, common.MAV_CMD_SET_MESSAGE_INTERVAL, [107, 1000]))
    settle()
    got = []
    for k in range(100):
        bridge.step(0.001)
        if k % 20 == 19:
            got += drain(peer)
    got += drain(peer, wait=0.05)
    acks = [m for m in got if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [common.MAV_RESULT_ACCEPTED, common.MAV_RESULT_DENIED]
    assert bridge.state_hz == pytest.approx(200.0)
    assert 19 <= sum(m.get_type() == "HIL_STATE_QUATERNION" for m in got) <= 21


def test_bridge_listening_udpin_answers_the_fc(closing):
    conn = open_connection("udpin:127.0.0.1:0")
    port = conn.port.getsockname()[1]
    bridge = HilBridge(conn, Plant(), World(), noise=None)
    closing(bridge)
    peer = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=1, source_component=1
    )
    closing(peer)
    bridge.step()  # nobody to send to yet
    peer.mav.send(mv.heartbeat(autopilot=common.MAV_AUTOPILOT_PX4, base_mode=128))
    settle()
    for _ in range(4):
        bridge.step()
    assert bridge.link_up and bridge.fc_system == (1, 1) and bridge.fc_armed_heartbeat
    got = drain(peer, wait=1.0)
    assert "HIL_SENSOR" in {m.get_type() for m in got}


# -- lockstep ---------------------------------------------------------------------------------


def test_lockstep_waits_for_the_actuator_message(closing):
    plant = Plant()
    bridge, peer = make_pair(plant, lockstep=True, lockstep_timeout_s=5.0)
    closing(bridge)
    closing(peer)
    for _ in range(8):  # not engaged before the FC's first actuator message: no waiting
        bridge.step(0.004)
    assert not bridge.lockstep_engaged
    drain(peer, wait=1.0)
    send_armed(peer, [0.1] * 4)
    settle()
    t0 = plant.t
    worker = threading.Thread(target=bridge.step, args=(0.004,))
    worker.start()
    sensor = first(drain(peer, wait=1.0), "HIL_SENSOR")
    time.sleep(0.25)
    assert worker.is_alive() and plant.t == t0  # held until the answer
    send_armed(peer, [0.2, 0.2, 0.2, 0.2])
    worker.join(timeout=2.0)
    assert not worker.is_alive()
    assert plant.t == pytest.approx(t0 + 0.004)
    assert plant.motor_pwm() == pytest.approx((0.2,) * 4, abs=1e-7)
    assert sensor.time_usec == round(t0 * 1e6)
    assert bridge.stats.lockstep_timeouts == 0


def test_lockstep_timeout_is_reported_and_the_plant_not_stepped(closing):
    plant = Plant()
    bridge, peer = make_pair(plant, lockstep=True, lockstep_timeout_s=0.15)
    closing(bridge)
    closing(peer)
    bridge.step(0.004)
    drain(peer, wait=1.0)
    send_armed(peer, [0.1] * 4)
    settle()
    t0 = plant.t
    with pytest.raises(LockstepTimeout, match="HIL_ACTUATOR_CONTROLS"):
        bridge.step(0.004)
    assert plant.t == t0
    assert bridge.lockstep_timed_out and bridge.stats.lockstep_timeouts == 1


def test_lockstep_each_step_flies_the_answer_to_its_own_sensor_message(closing):
    plant = free_plant(state_of(pos=(0, 0, -10)))
    bridge, peer = make_pair(plant, lockstep=True, lockstep_timeout_s=2.0)
    closing(bridge)
    closing(peer)
    bridge.step(0.004)  # introduces the bridge to the peer
    drain(peer, wait=1.0)
    send_armed(peer, [0.0] * 4)
    settle()
    bridge.poll()
    assert bridge.lockstep_engaged

    def throttle(time_usec):
        return 0.2 + (time_usec // 4000 % 37) * 0.01

    stop = threading.Event()

    def fc():
        while not stop.is_set():
            m = peer.recv_match(type="HIL_SENSOR", blocking=True, timeout=0.05)
            if m is not None:
                u = throttle(m.time_usec)
                send_armed(peer, [u, u + 0.001, u + 0.002, u + 0.003])

    worker = threading.Thread(target=fc)
    worker.start()
    try:
        for _ in range(60):
            t_us = round(plant.t * 1e6)
            bridge.step(0.004)
            u = throttle(t_us)
            assert plant.motor_pwm() == pytest.approx(
                (u + 0.002, u, u + 0.003, u + 0.001), abs=1e-6
            )
    finally:
        stop.set()
        worker.join()
    assert bridge.stats.lockstep_timeouts == 0
    assert bridge.stats.latency_count >= 60


# -- link loss ---------------------------------------------------------------------------------


def test_heartbeat_loss_cuts_the_motors_and_recovery(closing):
    clock = FakeClock()
    bridge, peer = make_pair(Plant(), link_timeout_s=1.0, clock=clock)
    closing(bridge)
    closing(peer)
    bridge.step()
    drain(peer, wait=1.0)
    assert bridge.link_state == "waiting"
    clock.t += 10.0
    bridge.step()
    assert bridge.link_state == "waiting" and bridge.stats.link_losses == 0  # never up
    peer.mav.send(mv.heartbeat(autopilot=common.MAV_AUTOPILOT_PX4))
    send_armed(peer, [0.4] * 4)
    settle()
    bridge.step()
    assert bridge.link_up and bridge.plant.motor_pwm() == pytest.approx((0.4,) * 4, abs=1e-7)
    clock.t += 0.9
    bridge.step()
    assert bridge.link_up
    clock.t += 0.2  # 1.1 s since the last word from the FC
    bridge.step()
    assert bridge.link_lost and bridge.stats.link_losses == 1
    assert bridge.motor_pwm == (0.0,) * 4 and bridge.plant.motor_pwm() == (0.0,) * 4
    clock.t += 5.0
    bridge.step()
    assert bridge.stats.link_losses == 1  # lost once, counted once
    peer.mav.send(mv.heartbeat(autopilot=common.MAV_AUTOPILOT_PX4))
    settle()
    bridge.step()
    assert bridge.link_up and bridge.plant.motor_pwm() == (0.0,) * 4  # old controls dropped
    send_armed(peer, [0.3] * 4)
    settle()
    bridge.step()
    assert bridge.plant.motor_pwm() == pytest.approx((0.3,) * 4, abs=1e-7)


def test_heartbeat_only_evidence_ignores_actuators_while_lost(closing):
    clock = FakeClock()
    bridge, peer = make_pair(Plant(), link_timeout_s=1.0, link_evidence="heartbeat", clock=clock)
    closing(bridge)
    closing(peer)
    bridge.step()
    drain(peer, wait=1.0)
    peer.mav.send(mv.heartbeat(autopilot=common.MAV_AUTOPILOT_PX4))
    send_armed(peer, [0.4] * 4)
    settle()
    bridge.step()
    assert bridge.link_up
    for _ in range(3):  # actuators keep coming, heartbeats do not
        clock.t += 0.6
        send_armed(peer, [0.4] * 4)
        settle()
        bridge.step()
    assert bridge.link_lost and bridge.stats.link_losses == 1
    assert bridge.plant.motor_pwm() == (0.0,) * 4
    assert bridge.stats.actuators_ignored >= 1


def test_own_and_gcs_heartbeats_are_not_the_fc(closing):
    bridge, peer = make_pair(Plant())
    closing(bridge)
    closing(peer)
    bridge.step()
    drain(peer, wait=1.0)
    peer.mav.send(mv.heartbeat(type=common.MAV_TYPE_GCS, autopilot=common.MAV_AUTOPILOT_INVALID))
    settle()
    bridge.step()
    assert bridge.link_state == "waiting" and bridge.fc_system is None


# -- a peer that flies ------------------------------------------------------------------------


def test_a_pd_controlled_peer_holds_the_hover(closing):
    z0 = -2.0
    plant = Plant(state=state_of(pos=(0, 0, z0)))
    bridge, peer = make_pair(plant, state_hz=50)
    closing(bridge)
    closing(peer)
    hover = plant.params.hover_pwm
    home = World().home_alt_msl_m
    alts = []
    for _ in range(4000):
        bridge.step(0.001)
        for m in drain(peer):
            if m.get_type() == "HIL_STATE_QUATERNION":
                alt = m.alt / 1000.0 - home
                vz = m.vz / 100.0
                u = hover + 0.1 * (-z0 - alt) + 0.08 * vz
                send_armed(peer, [min(max(u, 0.0), 1.0)] * 4)
        alts.append(-plant.position()[2])
    assert bridge.stats.received["HIL_ACTUATOR_CONTROLS"] >= 190
    assert max(abs(a + z0) for a in alts) < 0.03
    assert alts[-1] == pytest.approx(-z0, abs=0.05)


# -- URLs and the command line ------------------------------------------------------------------


@pytest.mark.parametrize(
    "url, fragment",
    [
        ("", "empty"),
        ("udpin:127.0.0.1", "HOST:PORT"),
        ("udpout:127.0.0.1:abc", "not a number"),
        ("tcp:127.0.0.1:70000", "outside"),
        ("127.0.0.1:14550", "unknown scheme"),
        ("serial:/dev/ttyACM0", "unknown scheme"),
        ("ttyACM0", "serial"),
        ("/dev/ttyACM0,fast", "baud rate"),
        ("/dev/ttyACM0,3", "plausible"),
    ],
)
def test_bad_urls_are_one_clear_error(url, fragment):
    with pytest.raises(ValueError, match=fragment):
        parse_url(url)


def test_good_urls_parse():
    assert parse_url("udpin:0.0.0.0:14560") == ("udpin:0.0.0.0:14560", hil.DEFAULT_BAUD)
    assert parse_url("tcpin:127.0.0.1:4560")[0] == "tcpin:127.0.0.1:4560"
    assert parse_url("/dev/ttyACM0,57600") == ("/dev/ttyACM0", 57600)
    assert parse_url("/dev/ttyUSB1", baud=115200) == ("/dev/ttyUSB1", 115200)
    assert parse_url("COM4") == ("COM4", hil.DEFAULT_BAUD)


def test_cli_bad_url_exits_2_with_one_line(capsys):
    assert cli.main(["bridge", "hil", "--mavlink", "bogus:1:2", "--duration", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("corequad-sim bridge hil: error:")
    assert "bogus" in err[0]


def test_cli_unopenable_links_exit_1_with_one_line(capsys):
    argv = ["bridge", "hil", "--mavlink", "/dev/corequad-no-such-port", "--duration", "0.01"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open MAVLink connection" in err[0]
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["bridge", "hil", "--mavlink", f"tcp:127.0.0.1:{port}", "--duration", "0.01"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open MAVLink connection" in err[0]


def test_cli_runs_and_summarises(closing, capsys):
    peer, port = make_peer()
    closing(peer)
    argv = ["--mavlink", f"udpout:127.0.0.1:{port}", "--duration", "0.2", "--no-realtime",
            "--noise-scale", "0", "--json"]  # fmt: skip
    assert cli.main(["bridge", "hil", *argv]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sent"] == {
        "HEARTBEAT": 1,
        "HIL_GPS": 2,
        "HIL_SENSOR": 50,
        "HIL_STATE_QUATERNION": 10,
    }
    assert summary["steps"] == 200 and summary["link_losses"] == 0
    got = drain(peer, wait=1.0)
    assert sum(m.get_type() == "HIL_SENSOR" for m in got) == 50
    assert cli.main(["bridge", "hil", *argv[:-1]]) == 0
    out = capsys.readouterr().out
    assert "HIL_SENSOR 50" in out and "actuator latency" in out and "link losses 0" in out


def test_bad_constructor_values_raise_naming_them():
    sink = type("S", (), {"write": lambda s, b: None, "recv": lambda s, n=None: b""})()
    with pytest.raises(ValueError, match="sensor_hz"):
        HilBridge(sink, Plant(), sensor_hz=0)
    with pytest.raises(ValueError, match="link_evidence"):
        HilBridge(sink, Plant(), link_evidence="rumour")
    with pytest.raises(ValueError, match="dt"):
        HilBridge(sink, Plant()).step(0.0)
