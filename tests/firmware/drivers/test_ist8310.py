"""IST8310: the driver (firmware_ref) against the virtual chip (sim_bridge) and known vectors.

Known vectors: the register map of sensors.md §2.2, Betaflight's IST8310 unit-test bytes
(``compass_ist8310_unittest.cc``: 00 01 00 02 00 03 -> 256, 512, 768 counts, ×3 mG with Y
negated -> 768, −1536, 2304 mG; FE FF 00 80 00 FF -> −2, −32768, −256), the datasheet scale
(0.3 µT/LSB) and PX4's 16-bit scale (1320 LSB/G). Expected fields are worked out here from
the World's strength, inclination and declination, not through the code under test.
``python tests/firmware/drivers/test_ist8310.py`` prints the driver's update cost per tick.
"""

from __future__ import annotations

import itertools
import math
import random
import statistics
import time
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref.drivers import ist8310 as drv_mod
from firmware_ref.drivers.base import Health
from firmware_ref.drivers.ist8310 import (
    Ist8310,
    body_from_chip,
    counts_to_q16,
    counts_to_ut,
    is_saturated,
    saturation_limits,
    unpack_xyz,
)
from firmware_ref.estimation import mag_heading
from firmware_ref.hal import HalError, I2cBusStuck, I2cNack
from firmware_ref.params import Params
from sim_bridge.devices.bus import VirtualI2cBus
from sim_bridge.devices.ist8310 import Ist8310Chip, mounting_matrix
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World
from sim_bridge.world.truth import ScriptedTruth, TruthSample

WORLD = World()
SIGMA = 0.3  # µT: the chip's default noise amplitude 0.6 µT is 2σ
LSB = 0.3  # µT, 14-bit
Q16 = 65536


def field_ned() -> tuple[float, float, float]:
    """North, east, down components of the default site's field, from its parameters."""
    inc, dec = math.radians(WORLD.inclination_deg), math.radians(WORLD.declination_deg)
    return (
        WORLD.field_ut * math.cos(inc) * math.cos(dec),
        WORLD.field_ut * math.cos(inc) * math.sin(dec),
        WORLD.field_ut * math.sin(inc),
    )


def q16_exact(x: Fraction) -> int:
    """Round half up to Q16, exactly."""
    return math.floor(x * Q16 + Fraction(1, 2))


def ut(v) -> tuple[float, float, float]:
    return tuple(fx.to_float(c) for c in v)


class Still:
    """A truth source holding one attitude."""

    def __init__(self, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> None:
        self.attitude = (roll, pitch, yaw)

    def sample(self, t_us: int) -> TruthSample:
        return TruthSample(t_us, attitude=self.attitude, world=WORLD)


class LogBus:
    """Passes transactions through and logs (time, addr, written, read_len, result)."""

    def __init__(self, bus: VirtualI2cBus, clock: SimClock) -> None:
        self.bus, self.clock, self.log = bus, clock, []

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        t = self.clock.now_us()
        try:
            data = self.bus.transfer(addr, write, read_len)
        except HalError as exc:
            self.log.append((t, addr, bytes(write), read_len, type(exc).__name__))
            raise
        self.log.append((t, addr, bytes(write), read_len, data))
        return data


class Rig:
    """Driver + virtual chip on a virtual bus, ticked at 1 kHz."""

    def __init__(self, truth=None, params=None, address=0x0E, *, log=False, **chip_kw):
        self.clock = SimClock()
        self.bus = VirtualI2cBus(self.clock)
        self.chip = Ist8310Chip(truth or Still(), address=address, **chip_kw)
        self.bus.attach(self.chip)
        self.logbus = LogBus(self.bus, self.clock) if log else None
        self.drv = Ist8310(self.logbus or self.bus, Params(params or {}), address)

    @property
    def now(self) -> int:
        return self.clock.now_us()

    def run(self, ms: int, each=None) -> None:
        drv = self.drv
        for _ in range(ms):
            t = self.clock.now_us()
            seq = drv.seq
            drv.update(t)
            if each is not None:
                each(t, drv.seq != seq)
            self.clock.advance(1000)

    def run_until(self, cond, limit_ms: int = 5000) -> int:
        """Tick until ``cond()``; returns the ms it took (fails the test past the limit)."""
        for k in range(limit_ms):
            if cond():
                return k
            self.run(1)
        raise AssertionError(f"condition not reached in {limit_ms} ms; stats {self.drv.stats}")


class ScriptBus:
    """A bare register file for the driver alone (no timing, no physics): writes store,
    reads return consecutive registers; SRST reads back as done at once."""

    def __init__(self, data: bytes = bytes(6), stat1: int = 0x01, wai: int = 0x10) -> None:
        self.regs = bytearray(512)
        self.regs[0x00], self.regs[0x02] = wai, stat1
        self.regs[0x03:0x09] = data
        self.count = 0
        self.last = (b"", 0)

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        self.count += 1
        self.last = (bytes(write), read_len)
        reg = write[0]
        for i, v in enumerate(write[1:]):
            self.regs[reg + i] = v & 0xFE if reg + i == 0x0B else v
        return bytes(self.regs[reg : reg + read_len])


def run_script(bus: ScriptBus, params=None, ms: int = 40) -> Ist8310:
    d = Ist8310(bus, Params(params or {}))
    for k in range(ms):
        d.update(k * 1000)
    return d


# -- register map, byte order, scale --------------------------------------------------------


def test_register_map_is_the_datasheet_map():
    m = drv_mod
    assert (m.WAI, m.STAT1, m.DATAXL, m.DATAZH, m.STAT2) == (0x00, 0x02, 0x03, 0x08, 0x09)
    assert (m.CNTL1, m.CNTL2, m.STR, m.CNTL3) == (0x0A, 0x0B, 0x0C, 0x0D)
    assert (m.TEMPL, m.TEMPH, m.AVGCNTL, m.PDCNTL) == (0x1C, 0x1D, 0x41, 0x42)
    assert m.DEVICE_ID == 0x10 and m.I2C_ADDRESS_DEFAULT == 0x0E
    assert (m.STAT1_DRDY, m.STAT1_DOR, m.CNTL1_SINGLE, m.CNTL2_SRST) == (1, 2, 1, 1)
    assert (m.AVGCNTL_AVG16, m.PDCNTL_NORMAL, m.CNTL3_16BIT) == (0x24, 0xC0, 0x70)
    # 0x24: 0b100 (×16) in bits 5..3 (Y) and in bits 2..0 (X/Z)
    assert (m.AVGCNTL_AVG16 >> 3) & 7 == 0b100 and m.AVGCNTL_AVG16 & 7 == 0b100


def test_byte_order_and_scale_betaflight_vectors():
    raw = unpack_xyz(bytes([0x00, 0x01, 0x00, 0x02, 0x00, 0x03]))
    assert raw == (256, 512, 768)
    chip = counts_to_ut(raw)
    assert chip == pytest.approx((76.8, 153.6, 230.4), abs=1e-12)
    # Betaflight's axes (x, −y, z) ×3 mG give its test's 768, −1536, 2304 mG
    bf = body_from_chip(raw, (1, -2, 3))
    assert tuple(3 * c for c in bf) == (768, -1536, 2304)
    # PX4 / ArduPilot (and our default): (x, y, −z)
    assert body_from_chip(raw, (1, 2, -3)) == (256, 512, -768)
    assert unpack_xyz(bytes([0xFE, 0xFF, 0x00, 0x80, 0x00, 0xFF])) == (-2, -32768, -256)
    # 16-bit output: 1320 LSB/G
    assert counts_to_ut((1320, -1320, 660), res16=True) == pytest.approx((100.0, -100.0, 50.0))
    assert counts_to_q16((1320, -1320, 0), res16=True) == (100 * Q16, -100 * Q16, 0)


def test_counts_to_q16_is_the_exact_rounding_of_counts_to_ut():
    for c in range(-8192, 8192):
        assert counts_to_q16((c, -c, c))[0] == q16_exact(Fraction(3, 10) * c)
    for c in range(-32768, 32768, 7):
        assert counts_to_q16((c, 0, 0), res16=True)[0] == q16_exact(Fraction(100, 1320) * c)
    for c in (-32768, -1, 1, 32767):
        assert counts_to_q16((0, c, 0), res16=True)[1] == q16_exact(Fraction(100, 1320) * c)
        assert counts_to_ut((c, c, c))[2] == float(Fraction(3, 10) * c)


def test_saturation_limits():
    # ArduPilot's limits are 1600 / 0.3 + 1 and 2500 / 0.3 + 1 (as int16: 5334, 8334);
    # the 14-bit code range ends at 8191, so Z saturates on its code limit first
    assert saturation_limits() == (5333, 5333, 8191)
    assert saturation_limits(res16=True) == (21120, 21120, 32767)
    assert not is_saturated((5332, -5332, -8190))
    assert is_saturated((5333, 0, 0)) and is_saturated((0, -5333, 0))
    assert is_saturated((0, 0, -8192)) and is_saturated((0, 0, 8191))
    assert is_saturated((0, 0, -32768), res16=True)  # PX4 maps this z to INT16_MAX
    assert not is_saturated((21119, 0, 32766), res16=True)


def test_known_raw_triple_through_the_driver():
    d = run_script(ScriptBus(bytes([0x00, 0x01, 0x00, 0x02, 0x00, 0x03])))
    assert d.health is Health.OK and d.seq >= 1 and d.raw == (256, 512, 768)
    # body = (x, y, −z) of (76.8, 153.6, 230.4) µT, Q16 rounded half up
    want = [q16_exact(Fraction(v)) for v in ("76.8", "153.6", "-230.4")]
    assert list(d.mag) == want == [5033165, 10066330, -15099494]
    d16 = run_script(ScriptBus(bytes([0x28, 0x05, 0xD8, 0xFA, 0x14, 0x05])), {"mag.res16": True})
    assert d16.raw == (1320, -1320, 1300)
    assert list(d16.mag) == [100 * Q16, -100 * Q16, q16_exact(Fraction(-1300 * 100, 1320))]


# -- the virtual chip on its own ------------------------------------------------------------


def chip_bus(**kw):
    clock = SimClock()
    bus = VirtualI2cBus(clock)
    chip = Ist8310Chip(Still(), noise_ut=0.0, **kw)
    bus.attach(chip)
    return clock, bus, chip


def test_chip_register_file_and_soft_reset():
    clock, bus, chip = chip_bus(reset_time_us=7000)
    a = 0x0E
    assert bus.transfer(a, b"\x00", 1) == b"\x10"
    bus.transfer(a, b"\x41\x24", 0)
    bus.transfer(a, b"\x42\xc0", 0)
    assert bus.transfer(a, b"\x41", 2) == b"\x24\xc0"  # auto-increment
    assert bus.transfer(a, b"", 1) == b"\x00"  # the pointer moved on to 0x43
    bus.transfer(a, b"\x00\x55", 0)  # WAI is read-only
    bus.transfer(a, b"\x03\x12\x34", 0)  # so is the data
    assert bus.transfer(a, b"\x00", 9) == b"\x10" + bytes(8)
    bus.transfer(a, b"\x0b\x01", 0)  # SRST
    assert bus.transfer(a, b"\x0b", 1) == b"\x01"
    bus.transfer(a, b"\x41\x24", 0)  # ignored while the reset runs
    clock.advance(6999)
    assert bus.transfer(a, b"\x0b", 1) == b"\x01"
    clock.advance(1)
    assert bus.transfer(a, b"\x0b", 1) == b"\x00"
    assert bus.transfer(a, b"\x41", 2) == b"\x00\x00"  # configuration back to power-on
    assert bus.transfer(a, b"\x00", 1) == b"\x10"
    chip.who_am_i = 0x11
    assert bus.transfer(a, b"\x00", 1) == b"\x11"


def test_chip_measurement_timing_drdy_and_dor():
    clock, bus, chip = chip_bus()
    a = 0x0E
    bus.transfer(a, b"\x41\x24", 0)
    bus.transfer(a, b"\x0a\x01", 0)  # single measurement at t = 0
    assert chip.measurement_time_us() == 6000
    clock.advance(5999)
    assert bus.transfer(a, b"\x02", 7) == bytes(7)  # not ready, no data yet
    assert bus.transfer(a, b"\x0a", 1) == b"\x01"  # still measuring
    clock.advance(1)
    first = bus.transfer(a, b"\x02", 7)
    assert first[0] == 0x01 and first[1:] != bytes(6)
    assert bus.transfer(a, b"\x02", 1) == b"\x00"  # the data read cleared DRDY
    assert bus.transfer(a, b"\x0a", 1) == b"\x00"  # back to stand-by
    # two measurements without reading in between: overrun
    bus.transfer(a, b"\x0a\x01", 0)
    clock.advance(6000)
    bus.transfer(a, b"\x0a\x01", 0)
    clock.advance(6000)
    assert bus.transfer(a, b"\x02", 1) == b"\x03"
    bus.transfer(a, b"\x03", 6)
    assert bus.transfer(a, b"\x02", 1) == b"\x00"
    # fewer averages, shorter measurement (2·N_xz + N_y conversions of 125 µs)
    bus.transfer(a, b"\x41\x00", 0)
    assert chip.measurement_time_us() == 375
    bus.transfer(a, b"\x41\x12", 0)  # ×4
    assert chip.measurement_time_us() == 1500


def test_chip_frame_is_left_handed_z_up():
    """Level, facing north, no noise: the chip reads (B_N, B_E, −B_D) in 0.3 µT counts."""
    clock, bus, _ = chip_bus()
    bus.transfer(0x0E, b"\x41\x24", 0)
    bus.transfer(0x0E, b"\x0a\x01", 0)
    clock.advance(6000)
    raw = unpack_xyz(bus.transfer(0x0E, b"\x03", 6))
    n, e, d = field_ned()
    assert raw == (round(n / LSB), round(e / LSB), round(-d / LSB))
    assert raw[2] < 0  # the field points down, the chip's z up
    # CNTL3 16-bit on X only: X in 1320 LSB/G, Y and Z still 14-bit
    bus.transfer(0x0E, b"\x0d\x10", 0)
    bus.transfer(0x0E, b"\x0a\x01", 0)
    clock.advance(6000)
    raw16 = unpack_xyz(bus.transfer(0x0E, b"\x03", 6))
    assert raw16 == (round(n * 13.2), raw[1], raw[2])


def test_chip_noise_matches_its_amplitude_and_is_seeded():
    def samples(seed):
        clock = SimClock()
        bus = VirtualI2cBus(clock)
        bus.attach(Ist8310Chip(Still(), seed=seed, noise_ut=6.0))  # σ = 3 µT: quantisation-free
        bus.transfer(0x0E, b"\x41\x24", 0)
        out = []
        for _ in range(2000):
            bus.transfer(0x0E, b"\x0a\x01", 0)
            clock.advance(6000)
            out.append(unpack_xyz(bus.transfer(0x0E, b"\x03", 6))[0] * LSB)
        return out

    a = samples(1)
    assert a == samples(1) and a != samples(2)
    assert statistics.fmean(a) == pytest.approx(field_ned()[0], abs=0.25)
    assert statistics.stdev(a) == pytest.approx(3.0, rel=0.06)


# -- the driver against the chip: init, frames, calibration, flight --------------------------


@pytest.mark.parametrize("res16", [False, True])
def test_init_sequence_and_steady_traffic(res16):
    rig = Rig(params={"mag.res16": res16}, log=True, noise_ut=0.0)
    rig.run_until(lambda: rig.drv.seq == 1)
    cntl3 = 0x70 if res16 else 0x00
    seq = [(addr, wr, n) for _, addr, wr, n, _ in rig.logbus.log]
    assert seq == [
        (0x0E, b"\x00", 1),  # WHO_AM_I
        (0x0E, b"\x0b\x01", 0),  # CNTL2 = SRST
        (0x0E, b"\x0b", 1),  # SRST cleared?
        (0x0E, b"\x41\x24", 0),  # AVGCNTL ×16
        (0x0E, b"\x42\xc0", 0),  # PDCNTL normal
        (0x0E, bytes((0x0D, cntl3)), 0),  # CNTL3
        (0x0E, b"\x41", 2),  # read back AVGCNTL, PDCNTL
        (0x0E, b"\x0d", 1),  # read back CNTL3
        (0x0E, b"\x0a\x01", 0),  # single measurement
        (0x0E, b"\x02", 7),  # STAT1 + data
    ]
    times = [t for t, *_ in rig.logbus.log]
    assert times[2] - times[1] >= 10_000  # the reset is given 10 ms
    assert times[9] - times[8] >= 6_000  # the measurement its 6 ms
    assert [rig.chip.peek(r) for r in (0x41, 0x42, 0x0D)] == [0x24, 0xC0, cntl3]
    assert rig.drv.health is Health.OK and rig.drv.res16 is res16
    # steady state, one second: a trigger and a read per sample, a config check per 100 ms,
    # nothing on the other ticks
    rig.logbus.log.clear()
    rig.run(1000)
    kinds = [(wr, n) for _, _, wr, n, _ in rig.logbus.log]
    assert kinds.count((b"\x0a\x01", 0)) == 100
    assert kinds.count((b"\x02", 7)) == 100
    checks = [k for k in kinds if k[1] == 1]
    assert len(checks) == 10 and {c[0] for c in checks} == {b"\x41", b"\x42", b"\x0d"}
    assert len(kinds) == 210 and rig.drv.seq == 101
    assert not (set(rig.drv.stats) - {"reset"})


def test_slow_soft_reset_is_polled_and_a_stuck_one_retried():
    rig = Rig(log=True, reset_time_us=23_000)
    rig.run_until(lambda: rig.drv.seq == 1)
    polls = [t for t, _, wr, n, data in rig.logbus.log if wr == b"\x0b" and n == 1]
    assert [t - polls[0] for t in polls] == [0, 5000, 10000, 15000]
    never = Rig(reset_time_us=10**12)
    never.run(1200)
    assert never.drv.stats["reset_timeout"] >= 10 and never.drv.stats["reset"] >= 11
    assert never.drv.health is Health.FAILED and never.drv.seq == 0


def test_rate_parameter():
    rig = Rig(params={"mag.rate_hz": 50})
    rig.run(100)
    s0 = rig.drv.seq
    rig.run(1000)
    assert rig.drv.seq - s0 == 50


def run_still(truth, params=None, ms=60, **chip_kw):
    rig = Rig(truth, params, noise_ut=0.0, **chip_kw)
    rig.run(ms)
    assert rig.drv.health is Health.OK and rig.drv.seq >= 2
    return rig.drv


HEADING_CASES = [
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 90.0),
    (180.0, 0.0, 0.0),
    (180.0, 0.0, 30.0),
    (10.0, -5.0, -120.0),
    (-25.0, 15.0, 170.0),
]


@pytest.mark.parametrize(("roll", "pitch", "yaw"), HEADING_CASES)
def test_body_field_and_heading_follow_the_attitude(roll, pitch, yaw):
    truth = Still(math.radians(roll), math.radians(pitch), math.radians(yaw))
    d = run_still(truth)
    want = truth.sample(0).field_body()
    assert ut(d.mag) == pytest.approx(want, abs=LSB / 2 + 1e-4)
    h = mag_heading(
        *d.mag,
        fx.from_float(truth.attitude[0]),
        fx.from_float(truth.attitude[1]),
        fx.from_float(math.radians(WORLD.declination_deg)),
    )
    err = math.remainder(fx.to_float(h) - truth.attitude[2], 2 * math.pi)
    assert abs(err) < math.radians(0.5)


def test_yaw_90_and_roll_180_by_hand():
    n, e, dn = field_ned()
    east = run_still(Still(yaw=math.pi / 2))  # body x east, y south, z down
    assert ut(east.mag) == pytest.approx((e, -n, dn), abs=LSB / 2 + 1e-4)
    flipped = run_still(Still(roll=math.pi))  # body x north, y west, z up
    assert ut(flipped.mag) == pytest.approx((n, -e, -dn), abs=LSB / 2 + 1e-4)
    # the chip's own reading of the flipped case: its z (up) now points down
    assert flipped.raw == (round(n / LSB), round(-e / LSB), round(dn / LSB))


def rotations_90():
    seen = {}
    for r, p, y in itertools.product((0, 90, 180, 270), repeat=3):
        m = mounting_matrix(r, p, y)
        seen.setdefault(m, (r, p, y))
    return list(seen.items())


@pytest.mark.parametrize(
    ("mounting", "angles"), rotations_90(), ids=[f"rpy{a}" for _, a in rotations_90()]
)
def test_every_90_degree_mounting_is_a_parameter_away(mounting, angles):
    # chip = M·b, M a signed permutation: b_i = Σ_j M[j][i]·chip_j
    axes = []
    for i in range(3):
        j = next(j for j in range(3) if mounting[j][i] != 0)
        axes.append(int(mounting[j][i]) * (j + 1))
    params = {"mag.axis_x": axes[0], "mag.axis_y": axes[1], "mag.axis_z": axes[2]}
    truth = Still(0.1, -0.2, 0.7)
    d = run_still(truth, params, mounting=mounting)
    assert ut(d.mag) == pytest.approx(truth.sample(0).field_body(), abs=LSB / 2 + 1e-4)


def test_known_mountings_and_a_wrong_one():
    assert len(rotations_90()) == 24
    truth = Still(yaw=math.radians(40))
    want = truth.sample(0).field_body()
    betaflight = {"mag.axis_x": 1, "mag.axis_y": -2, "mag.axis_z": 3}
    d = run_still(truth, betaflight, mounting=mounting_matrix(roll_deg=180))
    assert ut(d.mag) == pytest.approx(want, abs=LSB / 2 + 1e-4)
    turned = {"mag.axis_x": -2, "mag.axis_y": 1, "mag.axis_z": -3}
    d = run_still(truth, turned, mounting=mounting_matrix(yaw_deg=90))
    assert ut(d.mag) == pytest.approx(want, abs=LSB / 2 + 1e-4)
    # the same chip read with the default mapping: the heading is 90° off
    wrong = run_still(truth, mounting=mounting_matrix(yaw_deg=90))
    h = fx.to_float(mag_heading(*wrong.mag, 0, 0))
    true_magnetic = math.radians(40 - WORLD.declination_deg)
    assert math.remainder(h - true_magnetic, 2 * math.pi) == pytest.approx(math.pi / 2, abs=0.01)


def test_bad_axis_map_and_address_are_rejected():
    bus = ScriptBus()
    with pytest.raises(ValueError, match=r"mag.axis_x/y/z: \(1, 1, -3\)"):
        Ist8310(bus, Params({"mag.axis_y": 1}))
    with pytest.raises(ValueError, match="permutation"):
        Ist8310(bus, Params({"mag.axis_z": 0}))
    with pytest.raises(ValueError, match="0x1E"):
        Ist8310(bus, Params(), 0x1E)


HARD = (18.0, -27.0, 9.5)
SOFT = ((1.12, 0.05, -0.03), (0.05, 0.91, 0.04), (-0.03, 0.04, 1.04))


def cal_params():
    m = np.linalg.inv(np.array(SOFT))
    p = {f"mag.off_{c}": HARD[i] for i, c in enumerate("xyz")}
    for i, r in enumerate("xyz"):
        for j, c in enumerate("xyz"):
            p[f"mag.m_{r}{c}"] = float(m[i][j])
    return p


@pytest.mark.parametrize("res16", [False, True])
def test_calibration_removes_hard_and_soft_iron(res16):
    rng = random.Random(4)
    worst_raw = worst_cal = 0.0
    for _ in range(8):
        truth = Still(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3))
        want = np.array(truth.sample(0).field_body())
        kw = {"hard_iron_ut": HARD, "soft_iron": SOFT}
        raw = run_still(truth, {"mag.res16": res16}, **kw)
        cal = run_still(truth, {"mag.res16": res16, **cal_params()}, **kw)
        worst_raw = max(worst_raw, float(np.max(np.abs(np.array(ut(raw.mag)) - want))))
        worst_cal = max(worst_cal, float(np.max(np.abs(np.array(ut(cal.mag)) - want))))
        h = mag_heading(
            *cal.mag,
            fx.from_float(truth.attitude[0]),
            fx.from_float(truth.attitude[1]),
            fx.from_float(math.radians(WORLD.declination_deg)),
        )
        assert abs(math.remainder(fx.to_float(h) - truth.attitude[2], 2 * math.pi)) < 0.01
    assert worst_raw > 15.0  # the distortion is there...
    assert worst_cal < (0.25 if not res16 else 0.08)  # ...and gone, to the quantisation


@settings(max_examples=150, deadline=None)
@given(
    raw=st.tuples(*[st.integers(-5332, 5332)] * 2, st.integers(-8190, 8190)),
    off=st.tuples(*[st.floats(-200, 200)] * 3),
    m=st.lists(st.floats(-2, 2), min_size=9, max_size=9),
    axes=st.permutations([1, 2, 3]),
    signs=st.tuples(*[st.sampled_from([1, -1])] * 3),
)
def test_fixed_point_calibration_is_exact(raw, off, m, axes, signs):
    """The per-sample path equals the exact rational computation with the parameters'
    Q16 values: round_half_up(M_q·(body(raw·0.3) − o_q)) with one rounding per step."""
    ax = [a * s for a, s in zip(axes, signs, strict=True)]
    params = {"mag.axis_x": ax[0], "mag.axis_y": ax[1], "mag.axis_z": ax[2]}
    params.update({f"mag.off_{c}": off[i] for i, c in enumerate("xyz")})
    names = [f"mag.m_{r}{c}" for r in "xyz" for c in "xyz"]
    params.update(dict(zip(names, m, strict=True)))
    data = b"".join(v.to_bytes(2, "little", signed=True) for v in raw)
    d = run_script(ScriptBus(data), params, ms=30)
    chip_q = [q16_exact(Fraction(3, 10) * c) for c in raw]
    body_q = [chip_q[abs(a) - 1] * (1 if a > 0 else -1) for a in ax]
    v = [body_q[i] - fx.from_float(off[i]) for i in range(3)]
    mq = [fx.from_float(x) for x in m]
    want = [
        math.floor(Fraction(sum(mq[3 * i + j] * v[j] for j in range(3)), Q16) + Fraction(1, 2))
        for i in range(3)
    ]
    assert list(d.mag) == [fx.sat(w) for w in want]


def test_survey_flight_matches_the_truth_within_the_noise():
    truth = ScriptedTruth.survey()
    rig = Rig(truth)
    errs, heading_errs, health = [], [], set()
    decl = fx.from_float(math.radians(WORLD.declination_deg))

    def each(t, new):
        health.add(rig.drv.health)
        if not new:
            return
        s = truth.sample(t)
        errs.append(np.array(ut(rig.drv.mag)) - np.array(s.field_body()))
        roll, pitch, yaw = s.attitude
        h = mag_heading(*rig.drv.mag, fx.from_float(roll), fx.from_float(pitch), decl)
        heading_errs.append(math.remainder(fx.to_float(h) - yaw, 2 * math.pi))

    rig.run(int(truth.duration_s * 1000) + 1, each)
    e = np.array(errs)
    sigma = math.sqrt(SIGMA**2 + LSB**2 / 12)  # noise and 14-bit quantisation
    assert 6990 <= len(e) <= 7001  # 100 Hz for 70 s, less the ~25 ms start-up
    assert np.all(np.abs(e.mean(axis=0)) < 0.03)
    assert np.all(np.abs(e.std(axis=0) / sigma - 1) < 0.08)
    assert np.max(np.abs(e)) < 5.5 * sigma
    assert max(abs(h) for h in heading_errs) < math.radians(3.5)
    assert math.sqrt(statistics.fmean(h * h for h in heading_errs)) < math.radians(1.0)
    assert health == {Health.INIT, Health.OK} and rig.drv.health is Health.OK
    assert not (set(rig.drv.stats) - {"reset"})


# -- timing: early reads, DRDY timeout -----------------------------------------------------


def test_early_read_is_polled_until_data_ready():
    rig = Rig(noise_ut=0.0)
    rig.run_until(lambda: rig.drv.seq == 1)
    rig.chip.extra_meas_us = 2500  # ready 8.5 ms after the trigger: reads at 7, 8 too early
    rig.run(20)
    s0, nr0 = rig.drv.seq, rig.drv.stats["not_ready"]
    rig.run(1000)
    assert rig.drv.seq - s0 == 100  # the rate holds
    assert rig.drv.stats["not_ready"] - nr0 == 200
    assert rig.drv.health is Health.OK and rig.drv.stats["drdy_timeout"] == 0
    assert ut(rig.drv.mag) == pytest.approx(Still().sample(0).field_body(), abs=LSB / 2 + 1e-4)


def test_lost_trigger_times_out_and_is_retriggered():
    rig = Rig(log=True)
    rig.run_until(lambda: rig.drv.seq == 1)
    rig.chip.ignore_triggers = 1  # the next trigger is lost
    rig.run_until(lambda: rig.logbus.log[-1][2] == b"\x0a\x01")
    t_lost = rig.logbus.log[-1][0]
    s0 = rig.drv.seq
    rig.run_until(lambda: rig.drv.seq > s0)
    assert rig.drv.stats["drdy_timeout"] == 1 and rig.chip.triggers == 3
    triggers = [t for t, _, wr, *_ in rig.logbus.log if wr == b"\x0a\x01" and t > t_lost]
    # the timeout (mag.drdy_timeout_ms) is seen at 20 ms; the re-trigger goes on the next tick
    assert triggers[0] - t_lost == 21_000
    assert rig.drv.t_us - triggers[0] == 7_000
    assert rig.drv.stats["not_ready"] == 14  # polled at 7..20 ms
    assert rig.drv.health is Health.OK


def test_chip_that_never_measures_degrades_fails_and_recovers():
    rig = Rig()
    rig.run_until(lambda: rig.drv.seq == 1)
    rig.chip.ignore_triggers = 10**9
    rig.run(70)
    assert rig.drv.health is Health.DEGRADED and rig.drv.stats["drdy_timeout"] == 3
    rig.run(1000)
    assert rig.drv.health is Health.FAILED
    assert rig.drv.stats["reinit_errors"] >= 2  # re-initialised after > 10 timeouts
    rig.chip.ignore_triggers = 0
    s0 = rig.drv.seq
    rig.run_until(lambda: rig.drv.seq > s0, 300)
    assert rig.drv.health is Health.OK


# -- overflow and overrun ------------------------------------------------------------------


@pytest.mark.parametrize("res16", [False, True])
@pytest.mark.parametrize("magnet", [(0.0, 0.0, 3000.0), (-2000.0, 0.0, 0.0), (0.0, 1700.0, 0.0)])
def test_saturated_samples_are_flagged_and_not_used(res16, magnet):
    rig = Rig(params={"mag.res16": res16}, noise_ut=0.0)
    rig.run(100)
    good, s0 = rig.drv.mag, rig.drv.seq
    rig.chip.magnet_ut = magnet
    rig.run(100)
    assert rig.drv.seq == s0 and rig.drv.mag == good  # nothing published
    assert rig.drv.overflow and rig.drv.stats["overflow"] == 10
    assert is_saturated(rig.drv.raw, res16=res16)
    assert rig.drv.health is Health.DEGRADED
    rig.chip.magnet_ut = (0.0, 0.0, 0.0)
    rig.run(20)
    assert rig.drv.seq > s0 and not rig.drv.overflow and rig.drv.health is Health.OK


def test_strong_field_inside_the_range_is_measured():
    rig = Rig(noise_ut=0.0)
    rig.chip.magnet_ut = (1500.0, -1500.0, 2300.0)  # chip frame, within the rated range
    rig.run(60)
    n, e, d = field_ned()
    assert ut(rig.drv.mag) == pytest.approx((n + 1500, e - 1500, d - 2300), abs=LSB / 2 + 1e-3)
    assert rig.drv.stats["overflow"] == 0


def test_overrun_sample_is_not_used():
    bus = ScriptBus(bytes([0x00, 0x01, 0x00, 0x02, 0x00, 0x03]), stat1=0x03)
    d = run_script(bus, ms=60)
    assert d.seq == 0 and d.stats["overrun"] >= 3 and d.health is Health.INIT
    bus.regs[0x02] = 0x01
    for k in range(60, 80):
        d.update(k * 1000)
    assert d.seq >= 1 and d.health is Health.OK and d.raw == (256, 512, 768)


# -- bus faults, identity, corruption --------------------------------------------------------


def test_wrong_who_am_i_fails_for_good():
    rig = Rig(who_am_i=0x11)
    rig.run(100)
    assert rig.drv.health is Health.FAILED and rig.drv.stats["bad_id"] == 3
    n = rig.bus.transactions
    rig.run(2000)
    assert rig.bus.transactions == n == 3 and rig.drv.seq == 0  # no traffic to a wrong chip
    assert rig.drv.stopped
    rig.chip.who_am_i = 0x10
    rig.drv.restart()
    rig.run(60)
    assert rig.drv.health is Health.OK and rig.drv.seq >= 1


def test_wrong_id_once_is_retried():
    rig = Rig(log=True)
    rig.chip.who_am_i = 0x00
    rig.run(1)
    rig.chip.who_am_i = 0x10
    rig.run(60)
    assert rig.drv.stats["bad_id"] == 1 and rig.drv.health is Health.OK


def test_absent_chip_fails_and_is_found_later():
    clock = SimClock()
    bus = VirtualI2cBus(clock)
    d = Ist8310(bus, Params(), 0x0C)
    for _ in range(1200):
        d.update(clock.now_us())
        clock.advance(1000)
    assert d.health is Health.FAILED and d.stats["nack"] >= 8
    bus.attach(Ist8310Chip(Still(), address=0x0C))
    for _ in range(150):
        d.update(clock.now_us())
        clock.advance(1000)
    assert d.health is Health.OK and d.seq >= 1


def test_nacks_and_stuck_bus_degrade_then_recover():
    rig = Rig(noise_ut=0.0)
    rig.run(100)
    s0 = rig.drv.seq
    rig.bus.nack_next(2)  # two lost transactions: retried, still OK
    seen = set()
    rig.run(50, lambda t, new: seen.add(rig.drv.health))
    assert seen == {Health.OK} and rig.drv.stats["nack"] == 2 and rig.drv.seq > s0
    rig.bus.stick(rig.now + 50_000)
    rig.run(50)
    assert rig.drv.health is Health.DEGRADED and rig.drv.stats["bus_stuck"] >= 3
    s1 = rig.drv.seq
    took = rig.run_until(lambda: rig.drv.health is Health.OK, 200)
    assert rig.drv.seq > s1 and took < 40
    assert ut(rig.drv.mag) == pytest.approx(Still().sample(0).field_body(), abs=LSB / 2 + 1e-4)
    # three seconds stuck: FAILED, re-initialised, and back after the bus is released
    rig.bus.stick(rig.now + 3_000_000)
    rig.run(2900)
    assert rig.drv.health is Health.FAILED and rig.drv.stats["reinit_errors"] == 1
    took = rig.run_until(lambda: rig.drv.health is Health.OK, 1000)
    # 100 ms still stuck, at most 100 ms to the next retry (the longest back-off), ~25 ms init
    assert took < 230 and rig.drv.stats["reset"] == 2


@pytest.mark.parametrize(
    ("res16", "reg", "value"),
    [(False, 0x41, 0x00), (False, 0x42, 0x00), (True, 0x0D, 0x00), (False, 0x0D, 0x70)],
)
def test_corrupted_configuration_is_found_and_repaired(res16, reg, value):
    rig = Rig(params={"mag.res16": res16}, noise_ut=0.0)
    rig.run(100)
    rig.chip.poke(reg, value)
    seen = set()
    rig.run(350, lambda t, new: seen.add(rig.drv.health))
    assert rig.drv.stats["config_corrupt"] == 1 and rig.drv.stats["reinit"] == 1
    assert Health.DEGRADED in seen and rig.drv.health is Health.OK
    want = {0x41: 0x24, 0x42: 0xC0, 0x0D: 0x70 if res16 else 0x00}
    assert rig.chip.peek(reg) == want[reg]
    rig.run(20)
    assert ut(rig.drv.mag) == pytest.approx(Still().sample(0).field_body(), abs=LSB / 2 + 1e-4)


def test_brownout_is_repaired():
    rig = Rig(noise_ut=0.0)
    rig.run(100)
    rig.chip.brownout(rig.now)
    rig.run(300)
    assert rig.drv.stats["reinit"] == 1 and rig.drv.health is Health.OK
    assert rig.chip.peek(0x41) == 0x24 and rig.chip.peek(0x42) == 0xC0


# -- never an exception -------------------------------------------------------------------


class FuzzBus:
    """Random answers: errors, wrong lengths, garbage, and often the plausible reply."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        r = self.rng.random()
        if r < 0.05:
            raise I2cNack("fuzz")
        if r < 0.08:
            raise I2cBusStuck("fuzz")
        if r < 0.09:
            raise HalError("fuzz")
        if r < 0.10:
            return bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(9)))
        if r < 0.25 or not read_len:
            return bytes(self.rng.randrange(256) for _ in range(read_len))
        reg = write[0]
        plausible = {0x00: b"\x10", 0x0B: b"\x00", 0x41: b"\x24\xc0", 0x0D: b"\x00", 0x42: b"\xc0"}
        if reg in plausible and len(plausible[reg]) == read_len:
            return plausible[reg]
        if reg == 0x02 and read_len == 7:
            stat = self.rng.choice((0, 1, 1, 1, 3))
            return bytes([stat]) + bytes(self.rng.randrange(256) for _ in range(6))
        return bytes(self.rng.randrange(256) for _ in range(read_len))


def test_100000_random_bus_answers_never_raise():
    rng = random.Random(8310)
    d = Ist8310(FuzzBus(rng), Params())
    now, last_seq, reached = 0, 0, set()
    for _ in range(100_000):
        now += rng.choice((1000, 1000, 1000, 0, 1, 50_000))
        d.update(now)
        if d.stopped:  # three wrong WHO_AM_I in a row: final until restarted
            assert d.health is Health.FAILED
            d.restart()
        assert isinstance(d.health, Health) and d.seq >= last_seq
        assert all(fx.INT32_MIN <= v <= fx.INT32_MAX for v in d.mag)
        last_seq = d.seq
        reached.add(d.health)
    assert d.seq > 20 and {Health.OK, Health.DEGRADED} <= reached
    for key in ("nack", "bus_stuck", "bus_error", "overflow", "overrun", "config_corrupt"):
        assert d.stats[key] > 0, key


def test_random_fault_sequences_against_the_chip_never_raise():
    rng = random.Random(4)
    rig = Rig(ScriptedTruth.hover(50), seed=3)
    writable = (0x0A, 0x0B, 0x0C, 0x0D, 0x40, 0x41, 0x42)
    for _ in range(400):  # 40 s, a fault every 100 ms on average
        r = rng.random()
        now = rig.now
        if r < 0.2:
            rig.bus.nack_next(rng.randint(1, 3))
        elif r < 0.3:
            rig.bus.stick(now + rng.randint(1_000, 1_500_000))
        elif r < 0.45:
            rig.chip.poke(rng.choice(writable), rng.randrange(256))
        elif r < 0.5:
            rig.chip.brownout(now)
        elif r < 0.6:
            rig.chip.magnet_ut = rng.choice(((0.0, 0.0, 0.0), (0.0, 0.0, 4000.0)))
        elif r < 0.7:
            rig.chip.ignore_triggers = rng.randint(0, 3)
        elif r < 0.8:
            rig.chip.extra_meas_us = rng.choice((0, 0, 3000, 30_000))
        elif r < 0.82:
            rig.chip.who_am_i = rng.choice((0x10, 0x10, 0x90))
        rig.run(rng.randint(1, 200))
        if rig.drv.stopped and rig.chip.who_am_i == 0x10:
            rig.drv.restart()
    assert rig.drv.stats["reinit"] > 5 and rig.drv.stats["nack"] > 50
    # faults cleared: the driver ends measuring the truth again
    rig.chip.magnet_ut, rig.chip.ignore_triggers, rig.chip.extra_meas_us = (0.0,) * 3, 0, 0
    rig.chip.who_am_i = 0x10
    if rig.drv.stopped:
        rig.drv.restart()
    rig.run_until(lambda: rig.drv.health is Health.OK, 1000)
    rig.run(400)  # a full round of configuration checks
    assert rig.drv.health is Health.OK
    want = rig.chip.truth.sample(rig.now).field_body()
    assert ut(rig.drv.mag) == pytest.approx(want, abs=5 * SIGMA)


# -- cost -------------------------------------------------------------------------------------


def _costs(ticks: int = 20_000) -> dict[str, tuple[float, int]]:
    """(median µs, number) of updates per kind of tick: idle, trigger, read, config check;
    the driver alone on a register-file stub, in steady state."""
    bus = ScriptBus(bytes([0x10, 0x01, 0x20, 0xFF, 0x30, 0xFE]))
    d = Ist8310(bus, Params(cal_params()))
    for k in range(100):
        d.update(k * 1000)
    kinds: dict[str, list[float]] = {"idle": [], "trigger": [], "read": [], "check": []}
    names = {(b"\x0a\x01", 0): "trigger", (b"\x02", 7): "read"}
    clock = time.perf_counter_ns
    for k in range(100, 100 + ticks):
        n = bus.count
        t0 = clock()
        d.update(k * 1000)
        dt = (clock() - t0) / 1000
        kinds["idle" if bus.count == n else names.get(bus.last, "check")].append(dt)
    return {k: (statistics.median(v), len(v)) for k, v in kinds.items()}


def test_tick_kinds_in_steady_state():
    counts = {k: n for k, (_, n) in _costs(2000).items()}
    assert counts == {"idle": 1580, "trigger": 200, "read": 200, "check": 20}


if __name__ == "__main__":
    for name, (us, n) in _costs().items():
        print(f"IST8310 update, {name:8s} {us:6.2f} µs (median of {n})")
