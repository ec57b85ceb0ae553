"""Fault injection: the spec vocabulary, each fault's effect where it acts, determinism, and
the firmware's reaction in SIL runs (health flags, failsafes, landing)."""

import random

import pytest

from firmware_ref.hal import I2cBusStuck, I2cNack
from sim_bridge.devices.uart import UartLink
from sim_bridge.runs.faults import FaultPlan, FaultyI2cBus, FaultyUart, parse_fault
from sim_bridge.runs.sil import SilConfig, run
from sim_bridge.world.clock import SimClock


@pytest.mark.parametrize(
    ("spec", "target", "mode", "value", "start", "end"),
    [
        ("gps:off@30", "gps", "off", None, 30_000_000, None),
        ("baro:glitch=+5m@20", "baro", "glitch", 5.0, 20_000_000, None),
        ("mag:glitch=-30deg@2-4.5", "mag", "glitch", -30.0, 2_000_000, 4_500_000),
        ("imu:noise=0.05@1", "imu", "noise", 0.05, 1_000_000, None),
        ("i2c:nack@12-12.5", "i2c", "nack", None, 12_000_000, 12_500_000),
        ("uart:gps:garbage=0.01@0", "uart:gps", "garbage", 0.01, 0, None),
        ("fc:silent@40", "fc", "silent", None, 40_000_000, None),
        ("motor3:out@25", "motor3", "out", None, 25_000_000, None),
    ],
)
def test_specs_parse(spec, target, mode, value, start, end):
    f = parse_fault(spec)
    assert (f.target, f.mode, f.value, f.start_us, f.end_us) == (target, mode, value, start, end)


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("gps", "expected TARGET:MODE"),
        ("lidar:off@3", "unknown target"),
        ("imu:off@3", "no mode 'off'"),
        ("baro:glitch@3", "needs a value"),
        ("gps:off=3@3", "takes no value"),
        ("baro:glitch=+5deg@3", "values are in m"),
        ("uart:gps:garbage=1.5", r"\[0, 1\]"),
        ("gps:off@30-20", "not after the start"),
        ("motor5:out@1", "unknown target"),
        ("gps:off", "@START"),  # a fault that says when it starts
        ("baro:stuck@", "@START"),
    ],
)
def test_bad_specs_are_refused_naming_them(spec, why):
    with pytest.raises(ValueError, match=why) as exc:
        parse_fault(spec)
    assert repr(spec) in str(exc.value)


class _Chip:
    def __init__(self):
        self.n = 0

    def transfer(self, addr, write, read_len):
        self.n += 1
        return bytes([self.n & 0xFF] * read_len)


def test_i2c_faults_nack_hold_the_bus_or_freeze_one_chip():
    clock = SimClock()
    chip = _Chip()
    bus = FaultyI2cBus(
        chip, clock,
        [(parse_fault("i2c:nack@1-2"), None), (parse_fault("i2c:stuck@3-4"), None),
         (parse_fault("baro:stuck@5"), 0x77), (parse_fault("mag:off@5"), 0x0E)],
    )  # fmt: skip
    assert bus.transfer(0x77, b"\x00", 3) == b"\x01\x01\x01"
    clock.set(1_500_000)
    with pytest.raises(I2cNack):
        bus.transfer(0x77, b"\x00", 3)
    clock.set(3_000_000)
    with pytest.raises(I2cBusStuck):
        bus.transfer(0x0E, b"\x00", 1)
    clock.set(5_000_000)
    bus.transfer(0x77, b"\x48", 0)  # convert D1
    first = bus.transfer(0x77, b"\x00", 3)
    bus.transfer(0x77, b"\x58", 0)  # convert D2: a different previous command
    other = bus.transfer(0x77, b"\x00", 3)
    for _ in range(3):  # the same request after the same command: the same bytes, frozen
        bus.transfer(0x77, b"\x48", 0)
        assert bus.transfer(0x77, b"\x00", 3) == first
    assert other != first
    with pytest.raises(I2cNack):
        bus.transfer(0x0E, b"\x00", 1)


def test_uart_garbage_corrupts_at_its_rate_and_silence_cuts_both_ways():
    clock = SimClock()
    line = UartLink(clock, host_baud=115200, device_baud=115200, host_buffer=1 << 20)
    uart = FaultyUart(line.host, clock, [parse_fault("uart:gps:garbage=0.1@0"),
                                         parse_fault("fc:silent@2")], random.Random(1))  # fmt: skip
    data = bytes(range(256)) * 40
    line.device.write(data)
    clock.set(1_000_000)
    got = uart.read(1 << 20)
    assert len(got) == len(data)
    bad = sum(a != b for a, b in zip(got, data, strict=True))
    assert 0.08 < bad / len(data) < 0.12
    clock.set(2_000_000)
    line.device.write(b"hello")
    uart.write(b"dropped")
    clock.set(2_100_000)
    assert uart.read() == b"" and line.device.read() == b""


def test_motor_and_imu_faults():
    plan = FaultPlan(["motor3:out@1", "imu:glitch=+0.1@2", "imu:stuck@3"], seed=0)
    assert plan.motors(500_000, (0.3, 0.3, 0.3, 0.3)) == (0.3, 0.3, 0.3, 0.3)
    assert plan.motors(1_000_000, (0.3, 0.3, 0.3, 0.3)) == (0.3, 0.3, 0.0, 0.3)
    assert plan.imu(2_000_000, (0.0, 0.0, 0.0), (0, 0, -9.8))[0] == (0.1, 0.1, 0.1)
    frozen = plan.imu(3_000_000, (1.0, 2.0, 3.0), (0, 0, -9.8))
    assert plan.imu(3_500_000, (5.0, 5.0, 5.0), (1, 1, 1)) == frozen


def test_sensor_faults_need_the_chips():
    with pytest.raises(ValueError, match="--sensors chips"):
        run(SilConfig(scenario="hover", sensors="noisy", duration_s=1, faults=["baro:off@0.5"]))


def _hover(faults, seconds=45, seed=1):
    return run(SilConfig(scenario="hover", sensors="chips", fc="inline", seed=seed,
                         duration_s=seconds, faults=faults))  # fmt: skip


def test_gnss_off_at_30_s_holds_altitude_then_lands_without_crashing():
    r = _hover(["gps:off@30"], seconds=60)
    m, modes = r.metrics, [name for _, name in r.mode_changes]
    assert not m["crashed"]
    assert modes[-3:] == ["FAILSAFE", "LANDED", "DISARMED"]
    t_fs = next(t for t, name in r.mode_changes if name == "FAILSAFE")
    assert 30.0 < t_fs < 32.0  # cmd.gnss_timeout_ms after the last fix
    s = r.series
    before_land = (s["t"] > 30) & (s["t"] < t_fs)
    assert abs(s["z"][before_land] + 2.0).max() < 0.3  # the altitude held
    assert s["z"][-1] > -0.06  # on the ground


def test_a_stuck_barometer_is_detected_flagged_and_the_drone_lands_on_gnss_altitude():
    r = _hover(["baro:stuck@12"])
    assert "14.00 BARO_FAULT" in r.metrics["health_events"]  # baro.stuck_ms after 12 s
    assert [name for _, name in r.mode_changes][-3:] == ["FAILSAFE", "LANDED", "DISARMED"]
    assert not r.metrics["crashed"] and r.series["z"][-1] > -0.06


def test_same_seed_and_faults_same_run():
    a = _hover(["uart:gps:garbage=0.005@8", "imu:noise=0.02@10"], seconds=14)
    b = _hover(["uart:gps:garbage=0.005@8", "imu:noise=0.02@10"], seconds=14)
    c = _hover(["uart:gps:garbage=0.005@8", "imu:noise=0.02@10"], seconds=14, seed=2)
    assert a.metrics["firmware_digest"] == b.metrics["firmware_digest"]
    assert a.metrics["firmware_digest"] != c.metrics["firmware_digest"]
