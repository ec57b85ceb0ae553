"""The ESP32's FC link over MSP, against a scripted Betaflight peer built from the MSP codecs:
identification, the sticks it sends, the budget, the arming handshake, timeouts and faults."""

import math

import pytest

from firmware_ref import fixed as fx
from firmware_ref.fc_link import FC_ARMING_BLOCKED, FC_LINK_LOST, MspFcLink
from firmware_ref.firmware import FcCommand, Sensors
from firmware_ref.params import Params
from protocol import msp
from sim_bridge.devices.uart import UartLink
from sim_bridge.world.clock import SimClock

# Betaflight 4.5-like answers (protocols.md §3): ARM on AUX1 1700–2100, ANGLE on AUX2 1300–1700
BOXIDS = [0, 1, 2, 5, 3, 6, 27, 11]
RANGES = [
    {"permanentId": 0, "auxChannelIndex": 0, "startStep": 32, "endStep": 48},
    {"permanentId": 1, "auxChannelIndex": 1, "startStep": 16, "endStep": 32},
] + [{"permanentId": 0, "auxChannelIndex": 0, "startStep": 0, "endStep": 0}] * 18


class ScriptedFc:
    """Answers every request at once (no processing-rate model: that is the virtual F411's)."""

    def __init__(self, uart, rcmap=(0, 1, 3, 2, 4, 5, 6, 7), silent=()):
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
        self.acc = (0, 0, 512)

    def status(self):
        modes = (1 << BOXIDS.index(0) if self.armed else 0) | 1 << BOXIDS.index(1)
        return msp.encode_payload(
            "MSP_STATUS", cycleTime=1000, i2cErrorCount=0, sensors=0x21, flightModeFlags=modes,
            pidProfileIndex=0, averageSystemLoadPercent=5, gyroCycleTime=0,
            extraFlightModeFlags=b"", armingDisableFlagsCount=self.count,
            armingDisableFlags=self.flags, configStateFlags=0, cpuTemp=40,
        )  # fmt: skip

    def serve(self):
        for f in self.parser.feed(self.uart.read()):
            self.requests.append(f.cmd)
            if f.cmd in self.silent:
                continue
            payload = {
                msp.MSP_API_VERSION: lambda: msp.encode_payload(
                    "MSP_API_VERSION", mspProtocolVersion=0, apiVersionMajor=1, apiVersionMinor=46
                ),
                msp.MSP_FC_VARIANT: lambda: b"BTFL",
                msp.MSP_BOXIDS: lambda: bytes(BOXIDS),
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
                    legacyBatteryVoltage=78,
                    mAhDrawn=12,
                    rssi=0,
                    amperage=150,
                    batteryVoltage=784,
                ),
            }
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
    assert fc.requests[:7] == [1, 2, 119, 34, 64, 101, 110]  # one at a time, in order
    assert link.identified and link.api_version == (1, 46) and link.variant == "BTFL"
    assert link.box_ids == BOXIDS and link.rcmap == [0, 1, 3, 2, 4, 5, 6, 7]
    assert link.angle_mode and not link.armed
    # disarmed: sticks centred, throttle low, ARM off, ANGLE in its range's middle (1500)
    assert fc.rc == [1500, 1500, 1500, 1000, 1000, 1500, 1000, 1000]
    assert link.faults(300_000) == 0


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
    fc.acc = (0, 0, 512)
    cmd = FcCommand()
    fly(clock, link, fc, m, cmd, 1.0)
    assert fx.to_float(link.attitude.roll) == pytest.approx(math.radians(20.0), abs=1e-4)
    assert fx.to_float(link.attitude.pitch) == pytest.approx(math.radians(15.0), abs=1e-4)
    assert (m.ax, m.ay) == (0, 0) and fx.to_float(m.az) == pytest.approx(-9.81, abs=1e-3)
    assert fx.to_float(m.battery_v) == pytest.approx(7.84, abs=1e-4)


def test_arming_waits_for_the_fc_and_cycles_the_switch_latch():
    _p, clock, link, fc, m = make()
    cmd = FcCommand()
    cmd.armed = 1
    fc.flags = 1 << 9  # BOOTGRACE
    t = fly(clock, link, fc, m, cmd, 0.5)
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
    t = fly(clock, link, fc, m, FcCommand(), 0.3)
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
    n = len(fc.requests) - 7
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
