"""The ESP32's FC link over MSP, against a scripted Betaflight peer built from the MSP codecs:
identification, the sticks it sends, the budget, the arming handshake, timeouts and faults."""

import math

import pytest

from firmware_ref import fixed as fx
from firmware_ref.commander import BATTERY_UNMONITORED
from firmware_ref.fc_link import FC_ARMING_BLOCKED, FC_IMU_SCALE, FC_LINK_LOST, MspFcLink
from firmware_ref.firmware import FcCommand, Sensors
from firmware_ref.params import Params
from protocol import msp
from protocol.betaflight_rates import (
    DEFAULT_RATES,
    RATES_TYPE_BETAFLIGHT,
    AxisRates,
    rc_tuning_fields,
)
from sim_bridge.devices.uart import UartLink
from sim_bridge.world.clock import SimClock

# MSP_PID_ADVANCED's payload as stock Betaflight SITL (master 301d01a, defaults) sent it here
SITL_PID_ADVANCED = bytes.fromhex(
    "00000000000000000000000000000000003c000000500000000000010100050078007d00780000282e0000"
    "2300000f64000001410f5a0700000141460528"
)

# Betaflight 4.5-like answers (protocols.md §3): ARM on AUX1 1700–2100, ANGLE on AUX2 1300–1700
BOXIDS = [0, 1, 2, 5, 3, 6, 27, 11]
RANGES = [
    {"permanentId": 0, "auxChannelIndex": 0, "startStep": 32, "endStep": 48},
    {"permanentId": 1, "auxChannelIndex": 1, "startStep": 16, "endStep": 32},
] + [{"permanentId": 0, "auxChannelIndex": 0, "startStep": 0, "endStep": 0}] * 18


class ScriptedFc:
    """Answers every request at once (no processing-rate model: that is the virtual F411's)."""

    def __init__(self, uart, rcmap=(0, 1, 3, 2, 4, 5, 6, 7), silent=(), api=(1, 46),
                 rates=None, angle_limit=60, variant=b"BTFL"):  # fmt: skip
        self.uart = uart
        self.parser = msp.MspParser.for_flight_controller()
        self.rcmap = list(rcmap)
        self.silent = set(silent)
        self.armed = False
        self.flags = 0
        self.count = 26
        self.rc: list[int] | None = None
        self.requests: list[int] = []
        self.attitude = (0, 0, 0)
        self.acc = (0, 0, 2048)  # 4.5 and later: an MPU6000's raw accADC, 2048 per g
        self.api = api
        self.battery_cv = 784  # 0.01 V
        self.boxids = list(BOXIDS)
        self.rates = rates  # (roll, pitch, yaw) AxisRates; None: MSP_RC_TUNING unknown
        self.angle_limit = angle_limit  # None: MSP_PID_ADVANCED unknown
        self.variant = variant

    def status(self):
        modes = (1 << self.boxids.index(0) if self.armed else 0) | 1 << self.boxids.index(1)
        extra = (modes >> 32).to_bytes(1, "little") if modes >> 32 else b""  # boxes 32 and up
        return msp.encode_payload(
            "MSP_STATUS", cycleTime=1000, i2cErrorCount=0, sensors=0x21,
            flightModeFlags=modes & 0xFFFFFFFF, pidProfileIndex=0, averageSystemLoadPercent=5,
            gyroCycleTime=0, extraFlightModeFlags=extra, armingDisableFlagsCount=self.count,
            armingDisableFlags=self.flags, configStateFlags=0, cpuTemp=40,
        )  # fmt: skip

    def serve(self):
        for f in self.parser.feed(self.uart.read()):
            self.requests.append(f.cmd)
            page = f.payload[0] if f.cmd == msp.MSP_BOXIDS and len(f.payload) else 0
            if f.cmd in self.silent:
                continue
            payload = {
                msp.MSP_API_VERSION: lambda: msp.encode_payload(
                    "MSP_API_VERSION",
                    mspProtocolVersion=0,
                    apiVersionMajor=self.api[0],
                    apiVersionMinor=self.api[1],
                ),
                msp.MSP_FC_VARIANT: lambda: self.variant,
                msp.MSP_BOXIDS: lambda page=page: bytes(self.boxids[32 * page : 32 * page + 32]),
                msp.MSP_MODE_RANGES: lambda: msp.encode_payload(
                    "MSP_MODE_RANGES", modeRanges=RANGES
                ),
                msp.MSP_RX_MAP: lambda: bytes(self.rcmap),
                msp.MSP_STATUS: self.status,
                msp.MSP_ATTITUDE: lambda: msp.encode_payload(
                    "MSP_ATTITUDE",
                    roll=self.attitude[0],
                    pitch=self.attitude[1],
                    yaw=self.attitude[2],
                ),
                msp.MSP_RAW_IMU: lambda: msp.encode_payload(
                    "MSP_RAW_IMU", acc=self.acc, gyro=(0, 0, 0), mag=(0, 0, 0)
                ),
                msp.MSP_ANALOG: lambda: msp.encode_payload(
                    "MSP_ANALOG",
                    legacyBatteryVoltage=self.battery_cv // 10,
                    mAhDrawn=12,
                    rssi=0,
                    amperage=150,
                    batteryVoltage=self.battery_cv,
                ),
            }
            if self.rates is not None:
                payload[msp.MSP_RC_TUNING] = lambda: msp.encode_payload(
                    "MSP_RC_TUNING", **rc_tuning_fields(*self.rates)
                )
            if self.angle_limit is not None:
                payload[msp.MSP_PID_ADVANCED] = lambda: (
                    SITL_PID_ADVANCED[:17] + bytes((self.angle_limit,)) + SITL_PID_ADVANCED[18:]
                )
            if f.cmd == msp.MSP_SET_RAW_RC:
                self.rc = msp.internal_from_raw(f.fields["channels"], self.rcmap)
                self.uart.write(msp.encode_response(msp.MSP_SET_RAW_RC))
            elif f.cmd in payload:
                self.uart.write(msp.encode_response(f.cmd, payload[f.cmd]()))
            else:
                self.uart.write(msp.encode_error(f.cmd))


def make(params=None, **fc_kw):
    p = Params(params)
    clock = SimClock()
    line = UartLink(clock, host_baud=115200, device_baud=115200)
    link = MspFcLink(line.host, p)
    fc = ScriptedFc(line.device, **fc_kw)
    return p, clock, link, fc, Sensors(fx.from_float(9.81))


def fly(clock, link, fc, sensors, cmd, seconds, t0=0):
    """Tick at 1 kHz; the link sends at 50 Hz (every 20th tick), the peer answers each tick."""
    t = t0
    for k in range(round(seconds * 1000)):
        t = t0 + k * 1000
        clock.set(t)
        fc.serve()
        link.receive(t, sensors)
        if k % 20 == 0:
            link.send(t, cmd)
    return t


def test_identification_learns_the_fc_then_sends_rc():
    _p, clock, link, fc, m = make()
    cmd = FcCommand()
    fly(clock, link, fc, m, cmd, 0.3)
    assert fc.requests[:9] == [1, 2, 119, 34, 64, 111, 94, 101, 110]  # one at a time, in order
    assert link.identified and link.api_version == (1, 46) and link.variant == "BTFL"
    assert link.box_ids == BOXIDS and link.rcmap == [0, 1, 3, 2, 4, 5, 6, 7]
    assert link.angle_mode and not link.armed
    # disarmed: sticks centred, throttle low, ARM off, ANGLE in its range's middle (1500)
    assert fc.rc == [1500, 1500, 1500, 1000, 1000, 1500, 1000, 1000]
    assert link.faults(300_000) == FC_IMU_SCALE  # the accelerometer's scale: not yet
    t = fly(clock, link, fc, m, cmd, 1.0, t0=301_000)
    assert link.acc_lsb_per_g == 2048 and link.faults(t) == 0


def test_a_missing_reply_is_resent_and_the_fc_remembered_unsupported():
    _p, clock, link, fc, m = make(silent={msp.MSP_BOXIDS})
    fly(clock, link, fc, m, FcCommand(), 0.5)
    assert not link.identified
    assert fc.requests.count(msp.MSP_BOXIDS) >= 3  # resent every reply timeout (100 ms)
    assert link.stats["timeouts"] >= 3
    assert link.faults(500_000) & FC_LINK_LOST == 0  # the FC answered other requests...
    fc.silent.clear()
    fly(clock, link, fc, m, FcCommand(), 0.2, t0=500_000)
    assert link.identified


def test_sticks_follow_the_setpoints_in_the_fcs_channel_order():
    p, clock, link, fc, m = make(rcmap=(1, 0, 3, 2, 4, 5, 6, 7))  # a swapped map: EATR
    cmd = FcCommand()
    cmd.armed = 1
    t = fly(clock, link, fc, m, cmd, 0.3)
    fc.armed = True
    fly(clock, link, fc, m, cmd, 0.3, t0=t + 1000)
    assert link.armed
    limit, idle = p["fc.angle_limit"], p["fc.motor_idle"]
    cmd.roll = fx.from_float(0.5 * limit)  # half the angle limit: 250 µs of stick
    cmd.pitch = fx.from_float(0.25 * limit)  # nose up: stick down
    cmd.throttle = fx.from_float(0.30)
    cmd.yaw = fx.from_float(0.1)  # 0.1 rad right of the heading (0): yaw rate 0.2 rad/s
    link.send(t + 400_000, cmd)
    clock.set(t + 402_000)
    fc.serve()
    r, pch, yaw, thr, aux1, aux2 = fc.rc[:6]
    assert abs(r - 1750) <= 1 and abs(pch - 1375) <= 1
    assert abs(yaw - (1500 + 500 * 0.2 / p["fc.yaw_rate_max"])) <= 1
    assert abs(thr - (1050 + 950 * (0.30 - idle) / (1 - idle))) <= 1
    assert aux1 == 1900 and aux2 == 1500  # ARM and ANGLE in their ranges' middles


def test_attitude_imu_and_battery_come_back_in_the_firmwares_units():
    _p, clock, link, fc, m = make()
    fc.attitude = (200, -150, 90)  # roll 20.0° right, pitch 15.0° nose up (MSP: + is down)
    cmd = FcCommand()
    fly(clock, link, fc, m, cmd, 1.0)
    assert fx.to_float(link.attitude.roll) == pytest.approx(math.radians(20.0), abs=1e-4)
    assert fx.to_float(link.attitude.pitch) == pytest.approx(math.radians(15.0), abs=1e-4)
    assert (m.ax, m.ay) == (0, 0) and fx.to_float(m.az) == pytest.approx(-9.81, abs=1e-3)
    assert fx.to_float(m.battery_v) == pytest.approx(7.84, abs=1e-4)


def test_arming_waits_for_the_fc_and_cycles_the_switch_latch():
    _p, clock, link, fc, m = make()
    t = fly(clock, link, fc, m, FcCommand(), 1.0)  # identified, the scale learned at rest
    cmd = FcCommand()
    cmd.armed = 1
    fc.flags = 1 << 9  # BOOTGRACE
    t = fly(clock, link, fc, m, cmd, 0.5, t0=t + 1000)
    assert fc.rc[4] == 1000  # held low: the FC would refuse and latch
    assert link.faults(t) & FC_ARMING_BLOCKED == 0
    fc.flags = 1 << 25  # only the ARM_SWITCH latch (4.5: bit 25 of 26)
    t = fly(clock, link, fc, m, cmd, 0.1, t0=t + 1000)
    assert fc.rc[4] == 1000  # cycled low
    fc.flags = 0
    t = fly(clock, link, fc, m, cmd, 0.1, t0=t + 1000)
    assert fc.rc[4] == 1900
    t = fly(clock, link, fc, m, cmd, 1.0, t0=t + 1000)
    assert link.faults(t) & FC_ARMING_BLOCKED  # armed commanded 1.7 s, the FC never armed
    fc.armed = True
    t = fly(clock, link, fc, m, cmd, 0.2, t0=t + 1000)
    assert link.armed and link.faults(t) == 0


def test_a_silent_fc_raises_fc_link_lost():
    _p, clock, link, fc, m = make()
    t = fly(clock, link, fc, m, FcCommand(), 1.0)
    assert link.faults(t) == 0
    fc.silent = set(range(256))
    t = fly(clock, link, fc, m, FcCommand(), 0.6, t0=t + 1000)
    assert link.faults(t) & FC_LINK_LOST


def test_the_default_budget_fits_betaflights_serial_task_and_the_line():
    _p, clock, link, fc, m = make()
    b = link.budget()
    assert b.rc_hz == 50 and b.requests_per_s == pytest.approx(80.0)
    assert b.request_load <= 0.8  # against 100 commands/s (serial_update_rate_hz)
    assert b.line_load < 0.2  # 115200 baud carries 11,520 bytes/s
    # and what the link really sends over 10 s matches the budget
    fly(clock, link, fc, m, FcCommand(), 10.0)
    n = len(fc.requests) - 9
    assert n / 10 == pytest.approx(b.requests_per_s, rel=0.02)


@pytest.mark.parametrize(
    ("overrides", "what"),
    [({"sched.link_hz": 100}, "requests/s"), ({"fc.baud": 9600, "fc.rc_channels": 18}, "bytes/s")],
)
def test_parameters_over_budget_are_refused(overrides, what):
    with pytest.raises(ValueError, match=what):
        make(overrides)


def test_a_faster_fc_serial_task_buys_more_polls_up_to_what_the_line_carries():
    _, _, slow, _, _ = make()
    _, _, fast, _, _ = make({"fc.msp_rate_hz": 500})
    _, _, faster_line, _, _ = make({"fc.msp_rate_hz": 500, "fc.baud": 921600})
    assert slow.budget().polls_per_s == pytest.approx(30.0)
    # 500 commands/s would allow 350 polls/s; half of a 115200 line holds about 300 polls/s
    assert 250 < fast.budget().polls_per_s < 350
    assert fast.budget().line_load == pytest.approx(0.5)
    assert faster_line.budget().polls_per_s == pytest.approx(350.0)


# -- the accelerometer's scale, learned at rest -------------------------------------------------


@pytest.mark.parametrize(
    ("api", "acc_z", "learned"),
    [
        ((1, 45), 512, 512),  # Betaflight 4.4, MPU6000: accADC / 4
        ((1, 46), 2048, 2048),  # 4.5, MPU6000: raw accADC
        ((1, 49), 256, 256),  # master SITL: 256 per g
        ((1, 45), 256, 256),  # 4.4 SITL (acc_1G 256: scale 1)
        ((1, 46), 4096, 4096),  # a sensor at ±8 g
    ],
)
def test_the_scale_is_learned_from_the_version_and_1_g_at_rest(api, acc_z, learned):
    _p, clock, link, fc, m = make(api=api)
    fc.acc = (round(0.02 * acc_z), -round(0.01 * acc_z), acc_z)  # standing a little tilted
    before = fly(clock, link, fc, m, FcCommand(), 0.45)
    assert link.faults(before) & FC_IMU_SCALE
    # before it is known the specific force is passed on as 1 g, whatever the scale
    assert fx.to_float(m.az) == pytest.approx(-9.81, abs=5e-3)
    t = fly(clock, link, fc, m, FcCommand(), 1.0, t0=before + 1000)
    assert link.acc_lsb_per_g == learned and not link.faults(t) & FC_IMU_SCALE
    ax, ay, az = fc.acc  # FLU: the firmware's FRD flips y and z
    assert fx.to_float(m.ax) == pytest.approx(ax / learned * 9.81, abs=1e-4)
    assert fx.to_float(m.ay) == pytest.approx(-ay / learned * 9.81, abs=1e-4)
    assert fx.to_float(m.az) == pytest.approx(-az / learned * 9.81, abs=1e-4)


def test_a_1_g_that_matches_no_scale_is_a_fault_and_moving_readings_do_not_count():
    _p, clock, link, fc, m = make(api=(1, 45))  # 4.4: 512 or 256 per g
    fc.acc = (0, 0, 2048)  # what a 4.5 sends: not a 4.4 scale
    t = fly(clock, link, fc, m, FcCommand(), 2.0)
    assert link.acc_lsb_per_g is None and link.rest_lsb == 2048
    assert link.faults(t) & FC_IMU_SCALE  # a pre-arm fault: the commander refuses to arm
    _p, clock, link, fc, m = make()
    t = 0
    for k in range(40):  # shaken: no two readings alike
        fc.acc = (0, 0, 2048 + (300 if k % 2 else -300))
        t = fly(clock, link, fc, m, FcCommand(), 0.1, t0=t + 1000)
    assert link.acc_lsb_per_g is None and link.rest_lsb is None
    fc.acc = (0, 0, 2048)
    t = fly(clock, link, fc, m, FcCommand(), 1.0, t0=t + 1000)
    assert link.acc_lsb_per_g == 2048


def test_a_fixed_scale_is_still_checked_at_rest():
    _p, clock, link, fc, m = make({"fc.acc_lsb_per_g": 512})
    t = fly(clock, link, fc, m, FcCommand(), 2.0)  # the FC sends 2048 per g
    assert link.acc_lsb_per_g is None and link.faults(t) & FC_IMU_SCALE


def test_0_v_from_the_fc_is_no_sensor_not_an_empty_battery():
    _p, clock, link, fc, m = make()
    fc.battery_cv = 0
    fly(clock, link, fc, m, FcCommand(), 1.0)
    assert m.battery_v == link.battery_v == BATTERY_UNMONITORED


def test_boxids_are_read_page_by_page_from_an_fc_with_more_than_32_boxes():
    _p, clock, link, fc, m = make()
    fc.boxids = [2, *range(3, 36), 0, 1, 27, 40, 41]  # 40 boxes: ARM and ANGLE on page 1
    fly(clock, link, fc, m, FcCommand(), 1.5)
    assert link.identified and link.box_ids == fc.boxids
    assert fc.requests[:4] == [msp.MSP_API_VERSION, msp.MSP_FC_VARIANT, msp.MSP_BOXIDS,
                               msp.MSP_BOXIDS]  # fmt: skip
    assert link.angle_mode  # MSP_STATUS's bit 35 is ANGLE's: found on the second page


# -- the sticks through the FC's curves -----------------------------------------------------


def _armed_link(**fc_kw):
    p, clock, link, fc, m = make(**fc_kw)
    cmd = FcCommand()
    cmd.armed = 1
    t = fly(clock, link, fc, m, cmd, 0.5)
    fc.armed = True
    t = fly(clock, link, fc, m, cmd, 0.3, t0=t + 1000)
    assert link.armed
    cmd.throttle = fx.from_float(0.30)
    return p, clock, link, fc, cmd, t


def _sticks_for(clock, link, fc, cmd, t):
    link.send(t, cmd)
    clock.set(t + 2000)
    fc.serve()
    return fc.rc[:4]


def _actual_inverse(value):
    """The deflection x ≥ 0 where Betaflight's default ACTUAL curve 70·x + 600·x·|x| (°/s)
    reaches ``value``: the positive root of 600x² + 70x − value = 0."""
    return (-70 + math.sqrt(70**2 + 4 * 600 * value)) / 1200


def test_a_45_fc_takes_the_angle_through_its_rate_curve_and_the_sticks_invert_it():
    _p, clock, link, fc, cmd, t = _armed_link(rates=(DEFAULT_RATES,) * 3)  # 4.5, ACTUAL 7/67/0
    assert link.rates == (DEFAULT_RATES,) * 3
    limit = math.radians(60)
    cmd.roll = fx.from_float(0.1 * limit)  # 6°: 10 % of angle_limit = 67 °/s of the curve
    cmd.pitch = fx.from_float(-0.5 * limit)  # 30° nose down: stick up
    cmd.yaw = fx.from_float(0.1)  # 0.1 rad right of the heading: 0.2 rad/s = 11.46 °/s
    r, pch, yaw, _thr = _sticks_for(clock, link, fc, cmd, t + 1000)
    assert abs(r - (1500 + 500 * _actual_inverse(67.0))) <= 1  # 1640 µs, not 1550
    assert abs(pch - (1500 + 500 * _actual_inverse(335.0))) <= 1
    assert abs(yaw - (1500 + 500 * _actual_inverse(math.degrees(0.2)))) <= 1


def test_a_44_fc_takes_the_angle_from_the_stick_but_the_yaw_rate_through_the_curve():
    _p, clock, link, fc, cmd, t = _armed_link(api=(1, 45), rates=(DEFAULT_RATES,) * 3)
    cmd.roll = fx.from_float(0.1 * math.radians(60))
    cmd.yaw = fx.from_float(0.1)
    r, _pch, yaw, _thr = _sticks_for(clock, link, fc, cmd, t + 1000)
    assert abs(r - 1550) <= 1  # pidLevel: angle_limit · deflection
    assert abs(yaw - (1500 + 500 * _actual_inverse(math.degrees(0.2)))) <= 1


def test_the_angle_limit_comes_from_the_fc_and_other_rates_types_are_inverted_too():
    bf = AxisRates(RATES_TYPE_BETAFLIGHT, rc_rate=100, rate=70, expo=0)  # 200x / (1 − 0.7|x|)
    _p, clock, link, fc, cmd, t = _armed_link(rates=(bf,) * 3, angle_limit=45)
    cmd.roll = fx.from_float(math.radians(9))  # 9° of 45°: a fifth of the full-stick rate
    r, _pch, _yaw, _thr = _sticks_for(clock, link, fc, cmd, t + 1000)
    target = 0.2 * 200 / 0.3  # °/s: 200x / (1 − 0.7x) = target  →  x = target / (200 + 0.7 target)
    assert abs(r - (1500 + 500 * target / (200 + 0.7 * target))) <= 1


def test_without_the_fcs_rates_or_from_another_firmware_the_sticks_stay_linear():
    for kw in ({}, {"rates": (DEFAULT_RATES,) * 3, "variant": b"INAV"}):
        p, clock, link, fc, cmd, t = _armed_link(**kw)
        assert link.rates is None
        cmd.roll = fx.from_float(0.1 * p["fc.angle_limit"])
        r, _pch, _yaw, _thr = _sticks_for(clock, link, fc, cmd, t + 1000)
        assert abs(r - 1550) <= 1


def test_a_contacts_force_is_kept_out_and_the_next_fix_asked_for_the_velocity():
    _p, clock, link, fc, m = make()
    t = fly(clock, link, fc, m, FcCommand(), 1.0)  # the scale learned: 2048 per g
    fc.acc = (round(0.3 * 2048), 0, 2048)  # 0.3 g forward: drag-sized, passed on
    t = fly(clock, link, fc, m, FcCommand(), 0.5, t0=t + 1000)
    assert fx.to_float(m.ax) == pytest.approx(0.3 * 9.81, abs=0.01) and not m.acc_contact
    fc.acc = (-round(9.4 * 2048), round(0.5 * 2048), round(2.4 * 2048))  # a wall: 9.4 g back
    t = fly(clock, link, fc, m, FcCommand(), 0.3, t0=t + 1000)
    assert fx.to_float(m.ax) == pytest.approx(0.3 * 9.81, abs=0.01)  # the last free sample
    assert fx.to_float(m.az) == pytest.approx(-9.81, abs=0.01)
    assert m.acc_contact and link.contact.contacts >= 2  # every sample of it
