"""The virtual F411 (sim_bridge/fc/virtual_f411.py): its MSP answers decoded with
protocol.msp, the arming rules and the RX-loss failsafe of the FC-link contract, the
serial task's one-command-per-run model, the motor order, the stick mapping, and a flight
with the real plant.

Expected values come from the contract (/work/notes/issue6-fc-contract.md) and Betaflight's
documented behaviour (protocols.md §1.6, §3, §9), restated here, never from the FC itself.
"""

import cmath
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import msp
from protocol.msp import (
    MspParser,
    active_boxes,
    encode_frame,
    encode_payload,
    encode_request,
    rcmap_from_string,
)
from sim_bridge.devices.mpu6000 import Mpu6000
from sim_bridge.devices.uart import UartLink
from sim_bridge.fc.virtual_f411 import F411_BOXES, F411Config, VirtualF411
from sim_bridge.world.clock import SimClock
from sim_bridge.world.plant import Plant, PlantParams

G = 9.81  # the plant's gravity
LEVEL = (0.0, 0.0, -G)  # specific force, FRD, level and still
IDLE = 0.055
QUIET = {"imu_noise_scale": 0.0}


def collective(us):
    """The contract's per-motor collective for a throttle stick (µs), armed."""
    return IDLE + (1 - IDLE) * min(max((us - 1050) / 950, 0.0), 1.0)


def tilted_force(roll, pitch):
    """Specific force (FRD) of a drone at rest at ZYX roll/pitch: −Rᵀ·(0, 0, g)."""
    return (
        G * math.sin(pitch),
        -G * math.sin(roll) * math.cos(pitch),
        -G * math.cos(roll) * math.cos(pitch),
    )


class Bench:
    """The FC on a 115200-baud simulated UART, a client on the other end, ticks of 1 ms.
    ``rc`` (raw channels, AETR order) is streamed at ``rc_hz`` while it is not None."""

    def __init__(self, config=None, seed=0, plant=None, **cfg):
        if config is None:
            config = F411Config(**{"boot_grace_s": 0.2, **cfg})
        self.clock = SimClock()
        self.link = UartLink(self.clock, host_baud=115200, device_baud=115200)
        self.fc = VirtualF411(self.link.device, config=config, seed=seed)
        self.host = MspParser()
        self.plant = plant
        self.now = 0
        self.rates = (0.0, 0.0, 0.0)
        self.force = LEVEL
        self.battery = (0.0, 0.0, 0.0)
        self.replies = []  # (µs, frame)
        self.rc = None
        self.rc_hz = 50
        self._next_rc = 0
        self.pwm = (0.0, 0.0, 0.0, 0.0)

    def set_rc(self, roll=1500, pitch=1500, throttle=1000, yaw=1500, arm=False, angle=True):
        self.rc = [roll, pitch, throttle, yaw, 2000 if arm else 1000, 2000 if angle else 1000]
        self.rc += [1500, 1500]

    def send(self, data):
        self.clock.set(self.now)
        self.link.host.write(data)

    def tick(self):
        self.clock.set(self.now)
        if self.rc is not None and self.now >= self._next_rc:
            self._next_rc = self.now + round(1e6 / self.rc_hz)
            payload = encode_payload(msp.MSP_SET_RAW_RC, channels=self.rc)
            self.link.host.write(encode_request(msp.MSP_SET_RAW_RC, payload))
        if self.plant is not None:
            _, _, _, self.rates, self.force, _ = self.plant.sensor_truth()
        self.pwm = self.fc.step(self.now, self.rates, self.force, self.battery)
        if self.plant is not None:
            self.plant.step(self.pwm, 1e-3)
        for frame in self.host.feed(self.link.host.read()):
            self.replies.append((self.now, frame))
        self.now += 1000

    def run(self, seconds):
        for _ in range(round(seconds * 1000)):
            self.tick()

    def ask(self, cmd, payload=b"", version=1, **opts):
        """Send one request, tick until its answer arrives, return the answer frame."""
        self.send(encode_frame(msp.DIR_REQUEST, cmd, payload, version, **opts))
        seen = len(self.replies)
        for _ in range(200):
            self.tick()
            for _, frame in self.replies[seen:]:
                if frame.cmd == msp.command_id(cmd):
                    return frame
            seen = len(self.replies)
        raise AssertionError(f"no answer to {cmd}")

    def status(self, cmd=msp.MSP_STATUS):
        return self.ask(cmd).fields

    def stop_rc(self):
        """Stop the RC stream; return when the last frame was processed (µs)."""
        self.rc = None
        self.run(0.03)  # frames on the wire or queued are still processed
        return self.fc.last_rc_us

    def arm(self, angle=True, **sticks):
        """RC flowing long enough to clear RXLOSS, the arm switch up at low throttle, then
        the sticks ``sticks`` (armed)."""
        self.set_rc(angle=angle)
        self.run(0.7)
        self.set_rc(arm=True, angle=angle)
        self.run(0.05)
        assert self.fc.armed, self.fc.arming_disable_flag_names()
        if sticks:
            self.set_rc(arm=True, angle=angle, **sticks)
            self.run(0.03)


# -- identification -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "variant, api, version, count, arm_switch_bit, status_len",
    [
        ("4.5", (0, 1, 46), {"versionMajor": 4, "versionMinor": 5, "versionPatchLevel": 1}, 26,
         25, 24),
        ("master", (0, 1, 49), {"versionMajor": 26, "versionMinor": 12, "versionPatchLevel": 0,
                                "versionString": "2026.12.0-alpha"}, 30, 29, 27),
    ],
)  # fmt: skip
def test_identification_replies_decode_to_the_variant(
    variant, api, version, count, arm_switch_bit, status_len
):
    b = Bench(variant=variant)
    b.run(0.05)
    f = b.ask(msp.MSP_API_VERSION).fields
    assert (f["mspProtocolVersion"], f["apiVersionMajor"], f["apiVersionMinor"]) == api
    assert b.ask(msp.MSP_FC_VARIANT).fields == {"flightControllerIdentifier": "BTFL"}
    assert b.ask(msp.MSP_FC_VERSION).fields == version
    board = b.ask(msp.MSP_BOARD_INFO).fields
    assert board["boardName"] == "GEPRCF411" and board["boardType"] == 2
    assert board["gyroSampleRateHz"] == 1000 and "trailing" not in board
    assert board["mcuTypeId"] == (2 if variant == "4.5" else 254)
    ids = b.ask(msp.MSP_BOXIDS).fields["permanentIds"]
    assert ids[:3] == [0, 1, 2] and 27 in ids and ids == list(F411_BOXES)
    assert ids.index(27) != 27  # the flight-mode bit of FAILSAFE is not its permanent id
    names = b.ask(msp.MSP_BOXNAMES).fields["boxNames"]
    assert names == [msp.BOX_NAMES[i] for i in ids] and names[:2] == ["ARM", "ANGLE"]
    assert b.ask(msp.MSP_BOXIDS, b"\x01").fields["permanentIds"] == []  # page 1 is empty
    ranges = b.ask(msp.MSP_MODE_RANGES).fields["modeRanges"]
    assert len(ranges) == 20
    assert ranges[0] == {"permanentId": 0, "auxChannelIndex": 0, "startStep": 32, "endStep": 48}
    assert ranges[1] == {"permanentId": 1, "auxChannelIndex": 1, "startStep": 32, "endStep": 48}
    assert all(r["startStep"] == r["endStep"] == 0 for r in ranges[2:])
    assert b.ask(msp.MSP_RX_MAP).fields["rcmap"] == [0, 1, 3, 2, 4, 5, 6, 7]
    # at boot: no RC yet and within the boot grace time
    for cmd in (msp.MSP_STATUS, msp.MSP_STATUS_EX):
        frame = b.ask(cmd)
        s = frame.fields
        assert len(frame.payload) == status_len
        assert s["armingDisableFlagsCount"] == count
        assert s["armingDisableFlags"] == (1 << 2) | (1 << 9)  # RXLOSS, BOOTGRACE
        assert s["sensors"] == 0x21 and s["cycleTime"] == 1000 and s["flightModeFlags"] == 0
    assert b.status(msp.MSP_STATUS_EX)["pidProfileCount"] == 4
    # the ARM_SWITCH bit of this variant: the switch up while arming is blocked
    b.set_rc(arm=True)
    b.run(0.1)
    flags = b.status()["armingDisableFlags"]
    assert flags & (1 << arm_switch_bit)
    assert "ARM_SWITCH" in msp.arming_disable_flag_names(flags, count, api_version=api[1:])


def test_v2_requests_get_v2_replies_and_unknown_commands_an_error():
    b = Bench()
    b.run(0.02)
    native = b.ask(msp.MSP_API_VERSION, version=2, flag=0x5A)
    assert (native.version, native.v2_in_v1, native.flag) == (2, False, 0x5A)
    assert native.fields["apiVersionMinor"] == 46
    inner = b.ask(msp.MSP_ATTITUDE, version=2, v2_in_v1=True)
    assert inner.v2_in_v1 and inner.fields == {"roll": 0, "pitch": 0, "yaw": 0}
    for cmd, version in ((msp.MSP_SET_MOTOR, 1), (0x1FFF, 2), (250, 1)):
        err = b.ask(cmd, version=version)
        assert err.is_error and err.payload == b"" and err.version == version
    assert b.fc.errors_sent == 3
    # 19 channels is one more than Betaflight takes: error; 18 is acked empty
    too_many = struct.pack("<19H", *[1500] * 19)
    assert b.ask(msp.MSP_SET_RAW_RC, too_many).is_error
    ack = b.ask(msp.MSP_SET_RAW_RC, struct.pack("<18H", *[1500] * 18))
    assert not ack.is_error and ack.payload == b""
    # a reply sent to the FC is taken (one task run) and answered with nothing
    n, processed = len(b.replies), b.fc.commands_processed
    b.send(msp.encode_response(msp.MSP_ATTITUDE, b"\x00" * 6))
    b.run(0.05)
    assert len(b.replies) == n and b.fc.commands_processed == processed + 1


# -- telemetry ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("variant", "acc_1g", "per_g"),
    [
        ("4.4", 2048, 512),  # MPU6000 in 4.4: accADC / 4 (the MultiWii scale)
        ("4.5", 2048, 2048),  # from 4.5: the raw accADC
        ("master", 2048, 2048),
        ("4.4", 256, 256),  # SITL's sensor: 256 per g in every version
        ("master", 256, 256),
    ],
)
def test_raw_imu_axes_and_units(variant, acc_1g, per_g):
    b = Bench(variant=variant, acc_1g=acc_1g, **QUIET)
    b.rates = (1.0, -0.5, 0.25)  # rad/s FRD
    b.force = (1.0, -1.5, -G)
    b.run(0.2)  # past the 3 ms / 6 ms delays and the 25 Hz accelerometer low-pass
    f = b.ask(msp.MSP_RAW_IMU).fields
    # contract: acc_bf = (f_x, −f_y, −f_z)·per_g/9.80665; gyro (p, −q, −r) in raw LSB (FLU)
    acc = [v * per_g / 9.80665 for v in (1.0, 1.5, G)]
    assert all(abs(a - e) <= 1 for a, e in zip(f["acc"], acc, strict=True)), f["acc"]
    dps = [math.degrees(v) for v in (1.0, 0.5, -0.25)]
    # gyroRateDps() divides by the sensor's scale in every version: 16.4 per °/s
    assert f["gyro"] == [round(v * 16.4) for v in dps]  # 940, 470, −235
    assert f["mag"] == [0, 0, 0]


@pytest.mark.parametrize("hz", [2.0, 25.0, 100.0])
def test_the_accelerometer_low_pass_is_betaflights_pt2_at_25_hz(hz):
    """Betaflight's acc_lpf_hz (25) is two PT1 stages of gain k = ω/(ω + 1), ω = 2π·f·1.5538·dT
    (pt2FilterGain; the factor puts the continuous form's −3 dB point at f). Its frequency
    response at the 1 kHz sample rate, |k / (1 − (1 − k)·e^(−jωT))|², against the amplitude
    of a sine through the virtual F411 (2 Hz: 0.99, 25 Hz: 0.66, 100 Hz: 0.11)."""
    b = Bench(**QUIET)
    n_settle, n = 500, 1000  # 1 kHz ticks: settle, then measure over 1 s (whole periods)
    out = []
    for k in range(n_settle + n):
        b.force = (2.0 * math.sin(2 * math.pi * hz * k * 1e-3), 0.0, -G)
        b.tick()
        if k >= n_settle:
            out.append(b.fc.acc_filtered[0] / Mpu6000.ACC_LSB_PER_G * 9.80665)
    omega = 2 * math.pi * 25.0 * 1.553773974 * 1e-3
    k1 = omega / (omega + 1)
    expected = abs(k1 / (1 - (1 - k1) * cmath.exp(-2j * math.pi * hz * 1e-3))) ** 2
    assert (max(out) - min(out)) / 2 / 2.0 == pytest.approx(expected, abs=0.01)


def test_a_4_5_frame_from_an_mpu6000_decodes_to_si():
    """Betaflight 4.5's MSP_RAW_IMU of an MPU6000 (2048 LSB/g, 16.4 LSB/(°/s)), built by hand
    from msp.c's layout, decoded by protocol.msp into the values an FC link turns into SI."""
    payload = struct.pack("<9h", 205, -410, 2048, 940, -470, 235, 0, 0, 0)
    f = msp.decode_payload(msp.MSP_RAW_IMU, payload, msp.DIR_REPLY)
    acc_si = [v / 2048 * 9.80665 for v in f["acc"]]
    gyro_si = [math.radians(v / 16.384) for v in f["gyro"]]
    assert acc_si == pytest.approx([0.981, -1.963, 9.80665], abs=2e-3)
    assert gyro_si == pytest.approx([1.0013, -0.5007, 0.2503], abs=1e-3)  # FLU rad/s


def test_attitude_reports_the_estimate_in_betaflight_units():
    b = Bench(attitude_tau_s=0.05, **QUIET)
    b.force = tilted_force(math.radians(20), math.radians(10))  # right wing down, nose up
    b.run(1.0)
    assert b.ask(msp.MSP_ATTITUDE).fields == {"roll": 200, "pitch": -100, "yaw": 0}
    b.force = LEVEL
    b.run(1.0)
    b.rates = (0.0, 0.0, 0.5)  # clockwise from above for 1 s: heading 28.6°
    b.run(1.0)
    b.rates = (0.0, 0.0, 0.0)
    b.run(0.01)
    assert b.ask(msp.MSP_ATTITUDE).fields["yaw"] == 28
    b.rates = (0.0, 0.0, -0.5)  # back past north: −28.6° is heading 331
    b.run(2.0)
    b.rates = (0.0, 0.0, 0.0)
    b.run(0.01)
    assert b.ask(msp.MSP_ATTITUDE).fields["yaw"] == 331


def test_analog_rc_and_rx_map():
    rcmap = rcmap_from_string("TAER1234")  # raw ch1 throttle, ch2 roll, ch3 pitch, ch4 yaw
    b = Bench(rcmap=tuple(rcmap))
    b.battery = (7.62, 3.25, 123.4)
    b.run(0.02)
    assert b.ask(msp.MSP_ANALOG).fields == {
        "legacyBatteryVoltage": 76,
        "mAhDrawn": 123,
        "rssi": 0,
        "amperage": 325,
        "batteryVoltage": 762,
    }
    assert b.ask(msp.MSP_RX_MAP).fields["rcmap"] == [1, 2, 3, 0, 4, 5, 6, 7]
    raw = [1100, 1400, 1600, 1700, 2000, 1000, 1234]
    b.ask(msp.MSP_SET_RAW_RC, encode_payload(msp.MSP_SET_RAW_RC, channels=raw))
    rc = b.ask(msp.MSP_RC).fields["rcData"]
    # internal order R, P, Y, T, AUX1..: channels not sent keep Betaflight's mid value
    assert rc == [1400, 1600, 1700, 1100, 2000, 1000, 1234] + [1500] * 11


def test_motor_order_is_betaflight_quadx():
    b = Bench(**QUIET)
    b.run(0.02)
    assert b.ask(msp.MSP_MOTOR).fields["motor"] == [1000] * 4 + [0] * 4  # disarmed
    b.arm(throttle=1500, angle=False)
    b.rates = (0.3, 0.1, 0.0)  # rolling right and pitching up, acro, sticks centred
    b.run(0.05)
    m = b.fc.motors  # thesis order: m1 front-left, m2 front-right, m3 rear-right, m4 rear-left
    assert len(set(m)) == 4
    assert m[1] > m[0] and m[2] > m[3]  # the loop fights the right roll: right side up
    motor = b.ask(msp.MSP_MOTOR).fields["motor"]
    m = b.fc.motors
    # Betaflight M1 rear-right, M2 front-right, M3 rear-left, M4 front-left
    assert motor == [1000 + round(1000 * u) for u in (m[2], m[1], m[3], m[0])] + [0] * 4
    assert motor[1] > motor[3] and motor[0] > motor[2]  # right motors (M2, M1) above left


# -- sticks ---------------------------------------------------------------------------------


def _actual(x):
    """Betaflight's default rate curve (ACTUAL, centre 70 °/s, full stick 670 °/s, no expo)
    written out: 70·x + 600·x·|x| °/s."""
    return 70 * x + 600 * x * abs(x)


@pytest.mark.parametrize("variant", ["4.4", "4.5", "master"])
def test_stick_mapping_to_angle_and_rate_setpoints(variant):
    b = Bench(**QUIET, variant=variant)
    b.arm()
    b.set_rc(roll=1625, pitch=1375, yaw=1600, throttle=1525, arm=True)
    b.run(0.05)
    sp = b.fc.setpoint
    assert sp.angle_mode
    # 4.4: angle_limit · deflection; 4.5 and later: angle_limit · curve(x) / curve(1)
    share = 0.25 if variant == "4.4" else _actual(0.25) / 670  # 15° or 4.93°
    assert sp.roll == pytest.approx(math.radians(60 * share))  # right wing down
    assert sp.pitch == pytest.approx(math.radians(60 * share))  # stick down: nose up, θ > 0
    assert sp.yaw == pytest.approx(math.radians(_actual(0.2)))  # 38 °/s clockwise, any version
    assert sp.throttle == pytest.approx(collective(1525))
    b.set_rc(roll=2100, pitch=2000, yaw=1000, throttle=1525, arm=True)  # beyond full stick
    b.run(0.05)
    sp = b.fc.setpoint
    assert (sp.roll, sp.pitch, sp.yaw) == pytest.approx(
        (math.radians(60), math.radians(-60), math.radians(-670))
    )
    b.set_rc(roll=1750, pitch=1500, yaw=1500, throttle=1525, arm=True, angle=False)
    b.run(0.05)
    sp = b.fc.setpoint
    assert not sp.angle_mode and sp.roll == pytest.approx(math.radians(185))  # acro: the curve
    b.set_rc(throttle=1000, arm=True)
    b.run(0.05)
    assert b.fc.motors == pytest.approx((IDLE,) * 4, abs=1e-4)  # armed, throttle low: idle


def test_the_rate_profile_and_angle_limit_are_reported_as_betaflight_sends_them():
    b = Bench(variant="master")
    # master SITL's MSP_RC_TUNING with its defaults, as the stock binary sent it here
    sitl = bytes.fromhex("07004343430032000000000707000064ce07ce07ce070332")
    assert b.ask(msp.MSP_RC_TUNING).payload == sitl
    assert b.ask(msp.MSP_PID_ADVANCED).fields["levelAngleLimit"] == 60
    assert len(b.ask(msp.MSP_PID_ADVANCED).payload) == 61
    b = Bench(variant="4.5", angle_limit_deg=45)
    assert len(b.ask(msp.MSP_RC_TUNING).payload) == 23  # thrHover8 came with API 1.47
    assert b.ask(msp.MSP_PID_ADVANCED).fields["levelAngleLimit"] == 45


# -- arming ---------------------------------------------------------------------------------


def flags(b):
    return set(b.fc.arming_disable_flag_names())


def test_boot_grace_and_the_arm_switch_latch():
    b = Bench(boot_grace_s=1.0)
    b.set_rc(arm=True)  # the switch up from the start
    b.run(0.8)
    # RC "came back" with the switch up (NOT_DISARMED), and arming was blocked (ARM_SWITCH)
    assert not b.fc.armed and flags(b) == {"BOOT_GRACE_TIME", "NOT_DISARMED", "ARM_SWITCH"}
    b.run(0.4)
    assert not b.fc.armed and flags(b) == {"NOT_DISARMED", "ARM_SWITCH"}  # latched
    b.set_rc(arm=False)
    b.run(0.05)
    assert flags(b) == set() and not b.fc.armed
    b.set_rc(arm=True)
    b.run(0.05)
    assert b.fc.armed and b.fc.flight_modes == ["ARM", "ANGLE"]
    b.set_rc(arm=False)
    b.run(0.05)
    assert not b.fc.armed  # ARM left its range


def test_throttle_and_tilt_block_arming():
    b = Bench(attitude_tau_s=0.05)
    b.set_rc(throttle=1200)
    b.run(0.7)
    assert flags(b) == {"THROTTLE"}
    b.set_rc(throttle=1050)  # at mincheck counts as low (contract: > 1050 blocks)
    b.run(0.05)
    assert flags(b) == set()
    b.force = tilted_force(math.radians(30), 0.0)
    b.run(0.5)
    assert flags(b) == {"ANGLE"}
    b.set_rc(arm=True)
    b.run(0.05)
    assert not b.fc.armed and flags(b) == {"ANGLE", "ARM_SWITCH"}
    b.set_rc(arm=False)
    b.force = tilted_force(math.radians(15), math.radians(15))  # 21° of tilt: upright enough
    b.run(0.5)
    assert flags(b) == set()
    b.set_rc(arm=True)
    b.run(0.05)
    assert b.fc.armed


def test_rx_loss_blocks_arming_and_rc_back_with_the_switch_up_needs_a_cycle():
    b = Bench()
    b.run(0.5)
    assert flags(b) == {"RX_FAILSAFE"}  # no RC yet
    b.set_rc()
    b.run(0.4)
    assert flags(b) == {"RX_FAILSAFE"}  # RC for less than failsafe_recovery_delay
    b.run(0.2)
    assert flags(b) == set()
    last = b.stop_rc()
    while b.now <= last + 150_000:
        b.tick()
        assert "RX_FAILSAFE" not in flags(b)
    b.tick()
    assert flags(b) == {"RX_FAILSAFE"}  # 150 ms without RC
    b.run(0.5)
    b.set_rc(arm=True)  # RC comes back with the switch already up
    b.run(1.0)
    assert not b.fc.armed and flags(b) == {"NOT_DISARMED", "ARM_SWITCH"}
    b.set_rc(arm=False)
    b.run(0.05)
    assert flags(b) == set()
    b.set_rc(arm=True)
    b.run(0.05)
    assert b.fc.armed


# -- failsafe -------------------------------------------------------------------------------


def test_rx_loss_failsafe_timeline():
    b = Bench(failsafe_off_delay_s=2.0, **QUIET)
    b.arm(angle=False)
    b.set_rc(roll=1600, throttle=1400, arm=True, angle=False)
    b.run(0.1)
    assert b.fc.setpoint.roll > 0 and not b.fc.angle_mode
    last = b.stop_rc()
    edges = {}
    while b.fc.armed and b.now < last + 5_000_000:
        b.tick()
        t = b.now - 1000 - last  # the tick just run, after the last RC frame
        edges.setdefault(b.fc.stage, t)
        if b.fc.stage == 1:  # sticks centred, throttle held
            assert b.fc.setpoint.roll == 0.0 and not b.fc.angle_mode
            assert b.fc.setpoint.throttle == pytest.approx(collective(1400))
            assert sum(b.pwm) / 4 == pytest.approx(collective(1400), abs=1e-4)
        if b.fc.stage == 2 and b.fc.armed:  # landing: level in ANGLE, failsafe throttle
            assert b.fc.failsafe_phase == "LANDING"
            assert b.fc.flight_modes == ["ARM", "ANGLE", "FAILSAFE"]
            assert b.fc.setpoint.throttle == pytest.approx(collective(1275))
    assert (edges[1], edges[2]) == (151_000, 1_501_000)  # > 150 ms, > failsafe_delay
    assert b.now - 1000 - last == 3_502_000  # landing for failsafe_off_delay, then disarm
    assert b.fc.failsafe_phase == "RX_LOSS_MONITORING" and b.pwm == (0.0,) * 4
    s = b.status()
    assert active_boxes(s, list(F411_BOXES)) == [1, 27]  # ANGLE, FAILSAFE; ARM gone
    assert s["flightModeFlags"] == 0b10010  # bits by BOXIDS index: FAILSAFE is bit 4
    # RC back, switch still up: blocked until the link has recovered and the switch cycled
    b.set_rc(arm=True, angle=False)
    b.run(0.3)
    assert {"FAILSAFE", "RX_FAILSAFE", "NOT_DISARMED", "ARM_SWITCH"} <= flags(b)
    b.run(1.0)
    assert flags(b) == {"NOT_DISARMED", "ARM_SWITCH"} and b.fc.failsafe_phase == "IDLE"
    assert not b.fc.armed
    b.set_rc(arm=False)
    b.run(0.05)
    b.set_rc(arm=True)
    b.run(0.05)
    assert b.fc.armed


def test_rc_back_in_stage_1_recovers_and_back_in_stage_2_ends_the_landing():
    b = Bench(**QUIET)
    b.arm()
    b.set_rc(throttle=1400, arm=True)
    b.run(0.1)
    b.rc = None
    b.run(0.8)
    assert b.fc.stage == 1 and b.fc.armed
    b.set_rc(roll=1625, throttle=1400, arm=True)
    b.run(0.03)
    assert b.fc.stage == 0
    assert b.fc.setpoint.roll == pytest.approx(math.radians(60 * _actual(0.25) / 670))
    assert "RX_FAILSAFE" in flags(b)  # cleared only after the recovery delay
    b.run(0.6)
    assert flags(b) == set() and not b.fc.failsafe_active and b.fc.armed
    b.rc = None
    b.run(2.0)
    assert b.fc.failsafe_phase == "LANDING"
    b.set_rc(throttle=1400, arm=True)
    b.run(0.3)
    assert b.fc.failsafe_phase == "LANDING"  # the link is up only after the recovery delay
    b.run(0.4)
    assert b.fc.failsafe_phase == "IDLE" and b.fc.armed and not b.fc.failsafe_active
    assert b.fc.setpoint.throttle == pytest.approx(collective(1400))


def test_touchdown_ends_the_landing_and_low_throttle_disarms_at_once():
    b = Bench(**QUIET)
    b.arm()
    b.set_rc(throttle=1400, arm=True)
    b.run(0.1)
    b.rc = None
    b.run(2.0)
    assert b.fc.failsafe_phase == "LANDING" and b.fc.armed
    b.force = (0.0, 0.0, -3 * G)  # the gear hits the ground
    b.run(0.01)
    assert not b.fc.armed and b.fc.failsafe_phase == "RX_LOSS_MONITORING"
    # armed with the throttle low for failsafe_throttle_low_delay: "JustDisarm"
    b = Bench(failsafe_throttle_low_delay_s=1.0)
    b.arm()
    b.run(1.2)
    last = b.stop_rc()
    while b.fc.armed:
        b.tick()
    assert b.now - 1000 - last == 1_501_000 and b.fc.failsafe_phase == "RX_LOSS_MONITORING"


# -- the serial task ------------------------------------------------------------------------


def stream(b, seconds, requests_hz):
    """RC at 50 Hz plus MSP_ATTITUDE requests, ``requests_hz`` frames a second in all.
    Returns the reply delays (µs, request to reply, in order) and the RC lags (µs, RC sent
    to RC processed)."""
    b.rc_hz = 50
    b.set_rc()
    period = 1e6 / (requests_hz - 50)
    next_req, sent, rc_sent = 0.0, [], []
    delays, rc_lags = [], []
    seen, last_rc = len(b.replies), b.fc.last_rc_us
    end = b.now + round(seconds * 1e6)
    while b.now < end:
        if b.now >= b._next_rc:
            rc_sent.append(b.now)
        if b.now >= next_req:
            next_req += period
            b.send(encode_request(msp.MSP_ATTITUDE))
            sent.append(b.now)
        b.tick()
        for t, frame in b.replies[seen:]:
            if frame.cmd == msp.MSP_ATTITUDE:
                delays.append(t - sent[len(delays)])
        seen = len(b.replies)
        if b.fc.last_rc_us != last_rc:
            last_rc = b.fc.last_rc_us
            rc_lags.append(last_rc - rc_sent[len(rc_lags)])
    return delays, rc_lags


def test_a_client_within_the_serial_rate_keeps_a_short_queue():
    b = Bench()
    delays, rc_lags = stream(b, 2.0, 80)
    assert b.fc.max_queue_depth <= 2 and b.fc.rx_overruns == 0
    assert len(delays) >= 59 and max(delays) < 25_000  # ≤ a task period + wire time
    assert len(rc_lags) >= 99 and max(rc_lags) < 25_000


def test_a_client_above_the_serial_rate_drifts_then_overruns():
    b = Bench()
    delays, rc_lags = stream(b, 0.4, 150)
    # 150 frames/s into 100 commands/s: every second of sending adds half a second of delay
    assert delays[-1] - delays[0] > 100_000 and rc_lags[-1] - rc_lags[0] > 100_000
    n = len(delays) // 2
    assert min(delays[n:]) > max(delays[: n // 2])  # grows steadily
    assert b.fc.rx_overruns == 0 and b.fc.queue_depth > 10
    stream(b, 1.6, 150)
    # the 256-byte buffer is full: bytes lost, frames broken, the queue bounded by the buffer
    assert b.fc.rx_overruns > 0 and b.fc.bad_frames > 0
    assert b.fc.rx_buffered <= 256 and b.fc.max_queue_depth <= 256 // 6
    sent = b.link.to_device.sent
    assert b.fc.rx_overruns + b.fc.parser.stats.bytes_in == sent  # every byte accounted for
    # the same client against serial_update_rate_hz = 500
    fast = Bench(msp_rate_hz=500)
    delays, rc_lags = stream(fast, 1.0, 150)
    assert fast.fc.max_queue_depth <= 2 and max(delays) < 10_000 and max(rc_lags) < 10_000


# -- flying ---------------------------------------------------------------------------------


def test_flies_the_plant_in_angle_mode():
    plant = Plant(PlantParams())
    b = Bench(plant=plant, boot_grace_s=0.5, seed=2, variant="4.4")  # 4.4: a linear angle
    assert PlantParams().hover_pwm == pytest.approx(0.295, abs=1e-3)
    b.arm()
    b.set_rc(throttle=1330, arm=True)  # collective 0.334, above hover
    b.run(1.0)
    assert plant.position()[2] < -0.3  # lifted off the gear (CoG −0.05 m on the ground)
    b.set_rc(roll=1625, throttle=1330, arm=True)  # +0.25 of full stick: 15° right
    while b.fc.setpoint.roll == 0.0:
        b.tick()
    t0 = b.fc.last_rc_us
    assert b.fc.setpoint.roll == pytest.approx(math.radians(15))
    while b.now < t0 + 450_000:
        b.tick()
    b.send(encode_request(msp.MSP_ATTITUDE))
    seen = len(b.replies)
    rolls = {}
    while b.now < t0 + 600_000:
        rolls[b.now] = math.degrees(plant.attitude()[0])
        b.tick()
    assert min(rolls.values()) > 13.0 and max(rolls.values()) < 18.0
    (t, answer), *_ = [(t, f) for t, f in b.replies[seen:] if f.cmd == msp.MSP_ATTITUDE]
    assert abs(answer.fields["roll"] / 10 - rolls[t]) < 1.5  # the plant as the reply arrives
    assert abs(answer.fields["pitch"]) < 15  # level in pitch, 0.1° units


# -- robustness -----------------------------------------------------------------------------


class ChunkUart:
    """Any object with read/write: hands the FC one queued chunk per read."""

    def __init__(self, chunks):
        self.chunks = list(chunks)
        self.out = bytearray()

    def read(self, max_bytes=4096):
        return self.chunks.pop(0)[:max_bytes] if self.chunks else b""

    def write(self, data):
        self.out += data


@settings(max_examples=60, deadline=None)
@given(st.lists(st.binary(max_size=600), max_size=12), st.sampled_from(["4.5", "master"]))
def test_random_bytes_never_raise(chunks, variant):
    uart = ChunkUart(chunks)
    fc = VirtualF411(uart, config=F411Config(variant=variant, msp_rate_hz=1000))
    for k in range(len(chunks) + 5):
        fc.step(k * 1000, (0.0, 0.0, 0.0), LEVEL)
    for frame in MspParser().parse_all(bytes(uart.out)):
        assert frame.direction in "!>"


@st.composite
def requests(draw):
    version = draw(st.sampled_from([1, 2, "v2_in_v1"]))
    cmd = draw(st.integers(0, 254) if version == 1 else st.integers(0, 0xFFFF))
    payload = draw(st.binary(max_size=60))
    if version == "v2_in_v1":
        return encode_frame(msp.DIR_REQUEST, cmd, payload, 2, v2_in_v1=True), cmd
    return encode_frame(msp.DIR_REQUEST, cmd, payload, version), cmd


@settings(max_examples=40, deadline=None)
@given(st.lists(requests(), min_size=1, max_size=8))
def test_every_request_gets_one_answer_in_its_framing(reqs):
    uart = ChunkUart([b"".join(raw for raw, _ in reqs)])
    fc = VirtualF411(uart)
    for k in range(10 * len(reqs) + 2):
        fc.step(k * 1000, (0.0, 0.0, 0.0), LEVEL)
    answers = MspParser().parse_all(bytes(uart.out))
    sent = [msp.decode_frame(raw, strict=False) for raw, _ in reqs]
    assert [a.cmd for a in answers] == [cmd for _, cmd in reqs]
    for q, a in zip(sent, answers, strict=True):
        assert (a.version, a.v2_in_v1) == (q.version, q.v2_in_v1)


def test_config_errors_name_the_value():
    for bad, word in (
        ({"variant": "4.3"}, "variant"),
        ({"acc_1g": 300}, "acc_1g"),
        ({"msp_rate_hz": 0}, "msp_rate_hz"),
        ({"rcmap": (0, 1, 2, 3, 4, 5, 6, 6)}, "rcmap"),
        ({"mode_ranges": ((0, 0, 1700, 1710),)}, "mode_ranges"),
        ({"boxes": (1, 2)}, "boxes"),
        ({"protocol": "crsf"}, "protocol"),
        ({"mav_system_id": 0}, "mav_system_id"),
        ({"mav_gcs_system_id": 256}, "mav_gcs_system_id"),
        ({"mav_imu_hz": 0.0}, "mav_imu_hz"),
    ):
        with pytest.raises(ValueError, match=word):
            F411Config(**bad)
    with pytest.raises(ValueError, match="tick_us"):
        VirtualF411(ChunkUart([]), tick_us=0)


# -- the per-tick path: unchanged outputs ---------------------------------------------------

# blake2b-128 of every tick's PWM and every byte the FC sent in the flight of
# test_a_20_s_closed_loop_flight_is_bit_identical, recorded with the straightforward
# (pre-optimisation) implementation of VirtualF411.step. The plant, firmware_ref's PIDs,
# estimator and mixer, and protocol.msp feed into it too: when one of them changes on
# purpose, check the flight still passes the other tests here, then record the new value.
# 4.5: acc LPF, angle via the curve; issue 14: the rigid-body plant and 0.0278 N/(m/s) drag,
# then the contact substeps' onset cuts (239b18a: the flight's touchdown on the ground)
CLOSED_LOOP_DIGEST = "065181a5d2c1efdaec6d567a1e5045a4"


def closed_loop_digest():
    """A 20 s flight of the plant through the FC, in angle mode and acro, with MSP polls, an
    RC drop into stage 1 and back, a landing and a disarm; returns (digest, bench, the
    (armed, stage, angle mode) states seen)."""
    import hashlib

    plant = Plant(PlantParams())
    b = Bench(plant=plant, boot_grace_s=0.5, seed=3)
    h = hashlib.blake2b(digest_size=16)
    pack = struct.Struct("<4d").pack
    polls = (msp.MSP_ATTITUDE, msp.MSP_RAW_IMU, msp.MSP_STATUS, msp.MSP_ANALOG, msp.MSP_MOTOR,
             msp.MSP_RC)  # fmt: skip
    script = {
        0.0: dict(),
        0.7: dict(arm=True),
        0.8: dict(arm=True, throttle=1330),
        3.0: dict(arm=True, throttle=1300, roll=1600),
        5.0: dict(arm=True, throttle=1300, pitch=1400, yaw=1560),
        7.0: dict(arm=True, throttle=1295),
        9.0: None,  # RC lost for 0.6 s: stage 1, then back
        9.6: dict(arm=True, throttle=1295),
        11.0: dict(arm=True, throttle=1295, roll=1530, angle=False),  # acro, briefly
        11.3: dict(arm=True, throttle=1295),
        13.0: dict(arm=True, throttle=1200),  # down to the ground
        18.0: dict(arm=True, throttle=1000),
        19.0: dict(),  # disarmed
    }
    b.battery = (7.8, 2.5, 10.0)
    states = set()
    for k in range(20_000):
        t = k / 1000
        if t in script:
            sticks = script[t]
            if sticks is None:
                b.rc = None
            else:
                b.set_rc(**sticks)
        if k % 33 == 0:
            b.send(encode_request(polls[k // 33 % len(polls)]))
        seen = len(b.replies)
        b.tick()
        h.update(pack(*b.pwm))
        for _, frame in b.replies[seen:]:
            h.update(frame.raw)
        states.add((b.fc.armed, b.fc.stage, b.fc.angle_mode))
    return h.hexdigest(), b, states


def test_imu_noise_is_the_gaussian_stream_of_the_seed_across_blocks():
    """The MPU6000 draws its noise a block at a time; the readings are those of drawing
    GaussianStream(seed).three() for the gyro, then for the accelerometer, every sample
    (σ = amplitude/2 of table 4.1; 10922 samples use up one block of 2^16 draws)."""
    from sim_bridge.devices.mpu6000 import Mpu6000
    from sim_bridge.devices.sensor_models import GaussianStream, NoisySensors

    scale = 400.0  # noise far above one LSB, so the quantised readings show every draw
    imu = Mpu6000(seed=11, noise_scale=scale)
    stream = GaussianStream(11)
    sg = 0.5 * scale * NoisySensors.GYRO_AMPLITUDE
    sa = 0.5 * scale * NoisySensors.ACC_AMPLITUDE
    k_gyro, k_acc = 16.4 * 180 / math.pi, 2048 / 9.80665
    rates, force = (0.2, -0.1, 0.05), (0.5, -0.25, -G)
    mismatches = 0
    for _ in range(11_000):
        imu.sample(rates, force)  # constant truth: the delay lines do not matter
        n = stream.three()
        gyro = [math.floor(s * (v + sg * e) * k_gyro + 0.5)
                for s, v, e in zip((1, -1, -1), rates, n, strict=True)]  # fmt: skip
        n = stream.three()
        acc = [math.floor(s * (v + sa * e) * k_acc + 0.5)
               for s, v, e in zip((1, -1, -1), force, n, strict=True)]  # fmt: skip
        mismatches += imu.gyro != tuple(gyro) or imu.acc != tuple(acc)
    assert mismatches == 0


def test_a_20_s_closed_loop_flight_is_bit_identical():
    digest, b, states = closed_loop_digest()
    # the flight did what the script says (so the digest covers those paths)
    assert {(True, 0, True), (True, 1, True), (True, 0, False), (False, 0, True)} <= states
    assert b.fc.rc_frames > 900 and b.fc.commands_processed > 1500 and not b.fc.armed
    assert b.fc.failsafe_phase == "IDLE" and b.fc.errors_sent == 0
    assert digest == CLOSED_LOOP_DIGEST
