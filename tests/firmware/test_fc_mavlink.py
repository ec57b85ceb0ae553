"""The FC link over MAVLink (firmware_ref/fc_mavlink.py) against the virtual F411 in its
MAVLink mode (sim_bridge/fc/virtual_f411.py, F411Config(protocol="mavlink")) over a
simulated 115200-baud UART: identification by HEARTBEAT, the sticks and switches of
RC_CHANNELS_OVERRIDE (read back by pymavlink's own parser, not the project's), arming,
ATTITUDE / SCALED_IMU / SYS_STATUS in the firmware's units, link loss on both sides, the
budget, and a hover of the whole SIL through MAVLink.

Expected values are restated from the MAVLink spec (common.xml), ArduPilot's conventions
(SCALED_IMU reads −1000 mG on z when level; overrides only from SYSID_MYGCS 255) and the
FC-link contract's stick encoding, never read from either end under test.
"""

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from firmware_ref import fixed as fx
from firmware_ref.fc_link import FC_ARMING_BLOCKED, FC_LINK_LOST
from firmware_ref.fc_mavlink import (
    COMPONENT_ID,
    FC_STREAMS,
    GCS_SYSTEM_ID,
    MavlinkFcLink,
)
from firmware_ref.firmware import FcCommand, Sensors
from firmware_ref.params import Params
from protocol import mavlink as mav
from sim_bridge.devices.uart import UartLink
from sim_bridge.fc.virtual_f411 import F411Config, VirtualF411
from sim_bridge.runs import sil
from sim_bridge.runs.sil import SilConfig
from sim_bridge.world.clock import SimClock

G = 9.81
LEVEL = (0.0, 0.0, -G)
BAUD = 115200


def tilted_force(roll, pitch):
    """Specific force (FRD) of a drone at rest at ZYX roll/pitch: −Rᵀ·(0, 0, g)."""
    return (
        G * math.sin(pitch),
        -G * math.sin(roll) * math.cos(pitch),
        -G * math.cos(roll) * math.cos(pitch),
    )


def wire_messages(data):
    """Every message in ``data`` as pymavlink's own parser (MAVLink.parse_buffer) reads it."""
    reader = mavlink2.MAVLink(None)
    reader.robust_parsing = True
    msgs = reader.parse_buffer(bytes(data)) or []
    return [m for m in msgs if not isinstance(m, mavlink2.MAVLink_bad_data)]


class TapUart:
    """The firmware's UART with a record of what crossed it each way."""

    def __init__(self, uart):
        self.uart = uart
        self.sent = bytearray()
        self.received = bytearray()

    def read(self, max_bytes=4096):
        data = self.uart.read(max_bytes)
        self.received += data
        return data

    def write(self, data):
        self.sent += data
        self.uart.write(data)


class Rig:
    """The link and the virtual F411 on a 115200-baud line, in the SIL's order at 1 kHz: the
    link reads every tick and sends every 20th (50 Hz), then the FC steps."""

    def __init__(self, params=None, noise=0.0, **cfg):
        self.params = Params(params)
        self.clock = SimClock()
        self.line = UartLink(self.clock, host_baud=BAUD, device_baud=BAUD)
        self.tap = TapUart(self.line.host)
        self.link = MavlinkFcLink(self.tap, self.params)
        config = F411Config(**{"protocol": "mavlink", "boot_grace_s": 0.0,
                               "imu_noise_scale": noise, **cfg})  # fmt: skip
        self.fc = VirtualF411(self.line.device, self.params, config, seed=1)
        self.sensors = Sensors(fx.from_float(G))
        self.cmd = FcCommand()
        self.now = 0
        self.rates = (0.0, 0.0, 0.0)
        self.force = LEVEL
        self.battery = (7.62, 1.5, 20.0)
        self.link_on = True  # the link reads and sends
        self.fc_on = True  # the FC steps (and so streams)

    def tick(self):
        self.clock.set(self.now)
        if self.link_on:
            self.link.receive(self.now, self.sensors)
            if self.now // 1000 % 20 == 0:
                self.link.send(self.now, self.cmd)
        if self.fc_on:
            self.fc.step(self.now, self.rates, self.force, self.battery)
        self.now += 1000

    def run(self, seconds):
        for _ in range(round(seconds * 1000)):
            self.tick()

    def run_until(self, condition, seconds):
        for _ in range(round(seconds * 1000)):
            if condition():
                return
            self.tick()
        raise AssertionError("condition not reached")

    def fly(self, throttle=0.30, roll=0.0, pitch=0.0, yaw=0.0):
        c = self.cmd
        c.armed = 1
        c.throttle = fx.from_float(throttle)
        c.roll, c.pitch, c.yaw = fx.from_float(roll), fx.from_float(pitch), fx.from_float(yaw)


def overrides(data):
    return [m for m in wire_messages(data) if m.get_type() == "RC_CHANNELS_OVERRIDE"]


# -- identification ---------------------------------------------------------------------------


def test_the_fcs_first_heartbeat_identifies_it_and_starts_the_overrides():
    r = Rig()
    r.fc_on = False  # the FC is still booting: our heartbeat goes out, nothing else
    r.run(2.5)
    assert not r.link.identified
    ours = wire_messages(r.tap.sent)
    assert [m.get_type() for m in ours] == ["HEARTBEAT"] * 3  # 1 Hz: at 0, 1 and 2 s
    beat = ours[0]
    assert (beat.get_srcSystem(), beat.get_srcComponent()) == (255, 191)
    assert (GCS_SYSTEM_ID, COMPONENT_ID) == (255, mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert beat.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert beat.autopilot == mavlink2.MAV_AUTOPILOT_INVALID and beat.mavlink_version == 3
    r.fc_on = True
    r.run(0.1)
    assert r.link.identified
    assert (r.link.fc_system_id, r.link.fc_component_id) == (1, 1)
    assert r.link.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    assert r.link.vehicle_type == mavlink2.MAV_TYPE_QUADROTOR
    sent = overrides(r.tap.sent)
    assert len(sent) >= 4 and all((m.target_system, m.target_component) == (1, 1) for m in sent)
    assert r.fc.rc_frames >= 3 and r.fc.gcs_heartbeats == 3
    assert r.link.faults(r.now) == 0


def test_only_an_autopilots_heartbeat_identifies_and_other_systems_are_ignored():
    p = Params()
    clock = SimClock()
    line = UartLink(clock, host_baud=BAUD, device_baud=BAUD)
    link = MavlinkFcLink(line.host, p)
    m = Sensors(fx.from_float(G))
    gcs = mav.MavlinkCodec(250, 190)
    camera = mav.MavlinkCodec(1, 100)
    fc = mav.MavlinkCodec(7, 1)

    def deliver(t, *frames):
        clock.set(t)
        line.device.write(b"".join(frames))
        clock.set(t + 20_000)
        link.receive(t + 20_000, m)

    other = mav.heartbeat(type=mavlink2.MAV_TYPE_GCS, autopilot=mavlink2.MAV_AUTOPILOT_INVALID)
    cam = mav.heartbeat(type=mavlink2.MAV_TYPE_CAMERA, autopilot=mavlink2.MAV_AUTOPILOT_INVALID)
    att = mav.attitude(0, 0.3, 0.1, 0.0)
    deliver(0, gcs.encode(other), camera.encode(cam), fc.encode(att))
    assert not link.identified and link.stats["ignored"] == 3 and not link.attitude.fresh
    beat = mav.heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode=128)
    deliver(100_000, fc.encode(beat), camera.encode(att), fc.encode(att))
    assert link.identified and (link.fc_system_id, link.fc_component_id) == (7, 1)
    assert link.armed and not link.angle_mode
    assert link.stats["ignored"] == 4  # the camera's ATTITUDE
    assert fx.to_float(link.attitude.roll) == pytest.approx(0.3, abs=1e-4)
    nan = mav.attitude(0, math.nan, 0.0, 0.0)
    deliver(200_000, fc.encode(nan))
    assert link.stats["bad_values"] == 1
    assert fx.to_float(link.attitude.roll) == pytest.approx(0.3, abs=1e-4)


# -- sticks and arming ------------------------------------------------------------------------


def test_sticks_and_switches_on_the_wire_and_arming_through_aux1():
    r = Rig()
    r.run(0.3)
    # disarmed: sticks centred, throttle low, AUX1 (arm) off, AUX2 (angle) on, AETR order
    last = overrides(r.tap.sent)[-1]
    assert (last.get_srcSystem(), last.get_srcComponent()) == (255, 191)
    ch = mav.rc_override_channels(last)
    assert ch[:8] == [1500, 1500, 1000, 1500, 1000, 1900, 1000, 1000]
    assert ch[8:] == [mav.RcOverride.IGNORE] * 10
    assert not r.fc.armed and r.fc.angle_mode
    # commanded armed: the switch goes up; the FC arms; its next heartbeat tells the link
    r.run(0.5)  # past the FC's RX recovery (0.5 s of overrides)
    r.cmd.armed = 1
    r.run_until(lambda: r.fc.armed, 0.1)
    assert mav.rc_override_channels(overrides(r.tap.sent)[-1])[4] == 1900
    assert not r.link.armed  # the FC's heartbeat is 1 Hz
    r.run_until(lambda: r.link.armed, 1.1)
    assert r.link.angle_mode and r.link.faults(r.now) == 0
    # flying: the contract's stick encoding
    p = r.params
    limit, idle, ymax = p["fc.angle_limit"], p["fc.motor_idle"], p["fc.yaw_rate_max"]
    r.fly(throttle=0.30, roll=0.5 * limit, pitch=0.25 * limit, yaw=0.1)
    mark = len(r.tap.sent)
    r.run(0.05)
    ch = mav.rc_override_channels(overrides(r.tap.sent[mark:])[-1])
    roll, pitch, thr, yaw, aux1, aux2 = ch[:6]
    assert abs(roll - 1750) <= 1 and abs(pitch - 1375) <= 1  # half right; nose up = stick down
    assert abs(thr - (1050 + 950 * (0.30 - idle) / (1 - idle))) <= 1
    # yaw: 0.1 rad right of the heading (0, no compass here) at fc.yaw_p 2/s = 0.2 rad/s
    assert abs(yaw - (1500 + 500 * 2.0 * 0.1 / ymax)) <= 1
    assert (aux1, aux2) == (1900, 1900)
    # what the FC made of them (F411 angle mode: ±60° at full stick, pitch stick up = down)
    sp = r.fc.setpoint
    assert sp.roll == pytest.approx(math.radians(30), abs=0.01)
    assert sp.pitch == pytest.approx(math.radians(15), abs=0.01)
    # disarm
    r.cmd.armed = 0
    r.run(0.05)
    assert not r.fc.armed


def test_a_switch_raised_while_the_fc_refuses_is_cycled_and_a_refusal_reported():
    r = Rig(attitude_tau_s=0.05)
    r.cmd.armed = 1  # at once: the FC is still in RX recovery and latches ARM_SWITCH
    r.run(0.7)
    assert not r.fc.armed and "ARM_SWITCH" in r.fc.arming_disable_flag_names()
    r.run_until(lambda: r.fc.armed, 1.5)  # the 1 s heartbeat showed it: one low frame
    assert r.link.stats["switch_cycles"] == 1
    lows = [mav.rc_override_channels(m)[4] for m in overrides(r.tap.sent)]
    assert lows.count(1000) >= 1 and lows[-1] == 1900
    r.run_until(lambda: r.link.armed, 1.1)
    # tilted beyond small_angle: the FC cannot arm; after fc.arm_block_ms the link says so
    r.cmd.armed = 0
    r.force = tilted_force(math.radians(40), 0.0)
    r.run(1.5)
    assert not r.fc.armed and not r.link.armed
    r.cmd.armed = 1
    r.run(1.0)
    assert r.link.faults(r.now) & FC_ARMING_BLOCKED == 0  # no heartbeat 1 s after yet
    r.run(1.5)
    assert r.link.faults(r.now) & FC_ARMING_BLOCKED
    assert "ANGLE" in r.fc.arming_disable_flag_names()
    r.force = LEVEL  # upright: the next cycle arms it, the next heartbeat clears the bit
    r.run_until(lambda: r.link.armed, 3.0)
    assert r.link.faults(r.now) == 0


def test_overrides_from_another_system_are_refused_by_the_fc():
    r = Rig()
    r.run(0.8)
    assert r.fc.rc_frames > 0
    stranger = mav.MavlinkCodec(200, 191)  # not SYSID_MYGCS
    frame = stranger.encode(mav.rc_channels_override(1, 1, [1500, 1500, 1500, 1500, 1900]))
    other_fc = GCS_SYSTEM_ID, 1
    to_other = mav.MavlinkCodec(*other_fc).encode(mav.rc_channels_override(9, 1, [1500] * 4))
    before = r.fc.rc_frames
    r.link_on = False
    r.clock.set(r.now)
    r.line.host.write(frame + to_other)
    r.run(0.05)
    assert r.fc.overrides_refused == 2 and r.fc.rc_frames == before


# -- read back --------------------------------------------------------------------------------


def test_attitude_imu_and_battery_come_back_in_the_firmwares_units():
    r = Rig(attitude_tau_s=0.05)
    r.force = tilted_force(math.radians(20), math.radians(-10))  # right wing down, nose down
    r.battery = (7.62, 1.5, 20.0)
    r.run(1.5)
    a = r.link.attitude
    assert fx.to_float(a.roll) == pytest.approx(math.radians(20), abs=0.005)
    assert fx.to_float(a.pitch) == pytest.approx(math.radians(-10), abs=0.005)
    m = r.sensors
    expected = tilted_force(math.radians(20), math.radians(-10))
    got = (fx.to_float(m.ax), fx.to_float(m.ay), fx.to_float(m.az))
    # SCALED_IMU carries mG: the FRD specific force to within a milli-g
    assert got == pytest.approx(expected, abs=0.01)
    assert fx.to_float(m.battery_v) == pytest.approx(7.62, abs=1e-3)
    assert fx.to_float(r.link.battery_v) == pytest.approx(7.62, abs=1e-3)
    # the wire, read by pymavlink: ArduPilot's convention, level reads −1000 mG on z
    r.force = LEVEL
    r.rates = (0.5, -0.25, 0.1)
    mark = len(r.tap.received)
    r.run(0.1)
    imu = [m for m in wire_messages(r.tap.received[mark:]) if m.get_type() == "SCALED_IMU"]
    last = imu[-1]
    assert (last.xacc, last.yacc, last.zacc) == (0, 0, -1000)
    assert (last.xgyro, last.ygyro, last.zgyro) == pytest.approx((500, -250, 100), abs=2)
    status = [m for m in wire_messages(r.tap.received) if m.get_type() == "SYS_STATUS"][-1]
    assert (status.voltage_battery, status.current_battery) == (7620, 150)


def test_the_fc_streams_at_the_rates_the_budget_counts_on():
    r = Rig()
    r.run(10.0)
    counts = {}
    for m in wire_messages(r.tap.received):
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts == {name: round(hz * 10) for name, hz in FC_STREAMS.items()}
    b = r.link.budget()
    assert (b.rc_hz, b.heartbeat_hz) == (50.0, 1.0) and b.line_bytes_per_s == 11520.0
    # the budget counts the longest frames; MAVLink 2 cuts a payload's trailing zeros (a
    # quiet IMU at rest sends many), and every frame keeps its 12 bytes of header and CRC
    assert 12 * sum(counts.values()) <= len(r.tap.received) <= b.rx_bytes_per_s * 10
    sent = wire_messages(r.tap.sent)
    assert 12 * len(sent) <= len(r.tap.sent) <= b.tx_bytes_per_s * 10
    # heartbeats at 1 Hz, overrides at 50 Hz from the second link tick (the first one
    # precedes the FC's first heartbeat)
    assert len(sent) == 10 + 499
    assert b.line_load < 0.5
    with pytest.raises(ValueError, match="bytes/s"):
        MavlinkFcLink(r.tap, Params({"fc.baud": 38400}))


# -- link loss --------------------------------------------------------------------------------


def test_a_silent_fc_raises_fc_link_lost():
    r = Rig()
    r.run(0.3)
    assert r.link.faults(r.now) == 0
    r.fc_on = False
    r.run(0.45)  # ATTITUDE was streaming at 50 Hz; 500 ms of silence are not yet up
    assert r.link.faults(r.now) & FC_LINK_LOST == 0
    r.run(0.1)
    assert r.link.faults(r.now) & FC_LINK_LOST
    r.fc_on = True
    r.run(0.05)
    assert r.link.faults(r.now) == 0


def test_the_fcs_rx_loss_failsafe_when_the_overrides_stop():
    r = Rig(failsafe_off_delay_s=1.0)
    r.run(0.6)
    r.cmd.armed = 1
    r.run_until(lambda: r.link.armed, 2.0)
    r.fly(throttle=0.35)
    r.run(0.2)
    assert r.fc.setpoint.throttle > 0.3
    r.link_on = False  # the ESP32 stops: no more overrides (nor heartbeats)
    r.run(0.03)  # what is on the wire still arrives
    last = r.fc.last_rc_us
    stages = {}
    states = set()
    heard = bytearray()
    while r.fc.armed and r.now < last + 4_000_000:
        r.tick()
        stages.setdefault(r.fc.stage, r.now - 1000 - last)
        heard += r.line.host.read()
    assert (stages[1], stages[2]) == (151_000, 1_501_000)  # > 150 ms, > failsafe_delay
    assert r.fc.failsafe_phase == "RX_LOSS_MONITORING" and not r.fc.armed
    # the heartbeats the FC sent meanwhile: armed and CRITICAL during the landing
    for m in wire_messages(heard):
        if m.get_type() == "HEARTBEAT":
            states.add((bool(m.base_mode & 128), m.system_status))
    assert (True, mavlink2.MAV_STATE_CRITICAL) in states


# -- the whole SIL through MAVLink ------------------------------------------------------------


def test_the_sil_hovers_through_mavlink():
    made = []
    real = sil.make_flight_controller

    def make_fc(*args):  # keep the flight controller for a look after the run
        made.append(real(*args))
        return made[-1]

    sil.make_flight_controller, saved = make_fc, sil.make_flight_controller
    try:
        r = sil.run(
            SilConfig(
                scenario="hover", sensors="chips", fc="virtual-mavlink", seed=1, duration_s=14
            )
        )
    finally:
        sil.make_flight_controller = saved
    m = r.metrics
    assert not m["crashed"] and m["health_events"] == []
    assert [mode for _, mode in r.mode_changes] == ["DISARMED", "ARMED", "TAKEOFF", "HOLD"]
    # the MSP run holds within 0.1 m; here the FC's armed state comes with its 1 Hz
    # HEARTBEAT, so the climb starts up to a second behind the take-off ramp and the
    # altitude loop's integrator carries more of it into the hold
    assert m["altitude_error_rms_m"] < 0.2 and m["altitude_error_max_m"] < 0.3
    fc = made[0].fc
    assert fc.armed and fc.rc_frames > 500 and fc.overrides_refused == 0
