"""MS5611: the driver's arithmetic against published vectors, the virtual chip's protocol and
timing, and the driver against the chip (trajectory, faults, health)."""

import itertools
import math
import random
import statistics

import pytest

from firmware_ref import fixed as fx
from firmware_ref.drivers import ms5611 as ms
from firmware_ref.drivers.base import Health
from firmware_ref.drivers.ms5611 import (
    ALT_TABLE_FIRST_PA,
    ALT_TABLE_LEN,
    ALT_TABLE_SHIFT,
    AltitudeTable,
    Ms5611,
    altitude_exact,
    compensate,
    compensation_terms,
    crc4,
    pressure_to_altitude,
    prom_valid,
)
from firmware_ref.hal import HalError, I2cBusStuck, I2cNack
from firmware_ref.params import Params
from sim_bridge.devices.bus import VirtualI2cBus
from sim_bridge.devices.ms5611 import CONVERSION_TIME_US, Ms5611Chip, prom_crc4
from sim_bridge.world.clock import SimClock
from sim_bridge.world.environment import World
from sim_bridge.world.truth import ScriptedTruth

# C1..C6 of the datasheet's example, as Betaflight's unit tests use them (sensors.md §1.8)
DATASHEET_PROM = (0x0000, 40127, 36924, 23317, 23282, 33464, 28312, 0x0000)
AN520_PROM = (0x3132, 0x3334, 0x3536, 0x3738, 0x3940, 0x4142, 0x4344, 0x4500)
PX4_18790_PROM = (0x0000, 0xB7BD, 0xBA8C, 0x7685, 0x6C88, 0x8876, 0x7340, 0x0008)
Q16 = 65536


# -- CRC-4 (AN520) ----------------------------------------------------------------------------


def test_crc4_an520_vector():
    assert crc4(AN520_PROM) == 0xB
    assert prom_crc4(AN520_PROM) == 0xB  # the chip's own implementation agrees
    assert prom_valid((*AN520_PROM[:7], 0x450B))  # Betaflight's test: 0x450B is valid
    assert not prom_valid(AN520_PROM)  # ... and 0x4500 is not


def test_crc4_px4_18790_real_prom_valid_and_corrupted():
    assert crc4(PX4_18790_PROM) == 8 == PX4_18790_PROM[7] & 0xF
    assert prom_valid(PX4_18790_PROM)
    corrupted = (0x8000, *PX4_18790_PROM[1:])  # word 0 read wrong at a too fast SPI clock
    assert crc4(corrupted) == 0 == prom_crc4(corrupted)
    assert not prom_valid(corrupted)


def test_blank_proms_are_rejected_although_all_zero_has_a_matching_crc():
    zeros, ones = (0,) * 8, (0xFFFF,) * 8
    assert crc4(zeros) == zeros[7] & 0xF  # the CRC alone would accept it
    assert not prom_valid(zeros) and not prom_valid(ones)


def test_crc4_implementations_agree_on_random_proms():
    rng = random.Random(4)
    for _ in range(2000):
        words = [rng.getrandbits(16) for _ in range(8)]
        assert crc4(words) == prom_crc4(words)


# -- compensation (datasheet, Betaflight vectors) -----------------------------------------------


def test_datasheet_worked_example():
    c = compensation_terms(DATASHEET_PROM, 9085466, 8569150)
    assert (c.dt, c.temp, c.off, c.sens, c.p) == (2366, 2007, 2420281617, 1315097036, 100009)
    assert (c.t2, c.off2, c.sens2) == (0, 0, 0)  # 20.07 °C: no second order
    assert compensate(DATASHEET_PROM, 9085466, 8569150) == (100009, 2007)


@pytest.mark.parametrize(
    ("d2", "dt", "temp", "t2", "off", "sens", "p"),
    [
        (8069150, -497634, 205, 115, 2322280304, 1266028020, 96512),  # < 20 °C
        (7369150, -1197634, -2710, 667, 2159084302, 1183744618, 90613),  # < −15 °C
    ],
)
def test_betaflight_vectors_both_temperature_branches(d2, dt, temp, t2, off, sens, p):
    c = compensation_terms(DATASHEET_PROM, 9085466, d2)
    assert (c.dt, c.temp, c.t2, c.off, c.sens, c.p) == (dt, temp, t2, off, sens, p)


def _c_truncating(a, b):
    """C's integer division (truncation toward zero) of two ints."""
    q = abs(a) // abs(b)
    return q if (a < 0) == (b < 0) else -q


def test_shift_and_truncating_division_differ_by_one_count_for_negative_dt():
    # the same formulas with C's '/' instead of '>>': Betaflight's tests would fail with it
    c1, c2, c3, c4, c5, c6 = DATASHEET_PROM[1:7]
    results = {}
    for d2 in (8069150, 7369150):
        dt = d2 - c5 * 256
        temp = 2000 + _c_truncating(dt * c6, 2**23)
        off = c2 * 2**16 + _c_truncating(c4 * dt, 2**7)
        sens = c1 * 2**15 + _c_truncating(c3 * dt, 2**8)
        t2 = dt * dt // 2**31
        off2 = 5 * (temp - 2000) ** 2 // 2
        sens2 = 5 * (temp - 2000) ** 2 // 4
        if temp < -1500:
            off2 += 7 * (temp + 1500) ** 2
            sens2 += 11 * (temp + 1500) ** 2 // 2
        temp, off, sens = temp - t2, off - off2, sens - sens2
        p = _c_truncating(_c_truncating(9085466 * sens, 2**21) - off, 2**15)
        results[d2] = (p, temp)
    assert results == {8069150: (96512, 206), 7369150: (90615, -2709)}  # sensors.md §1.8
    assert compensate(DATASHEET_PROM, 9085466, 8069150) == (96512, 205)
    assert compensate(DATASHEET_PROM, 9085466, 7369150) == (90613, -2710)


def test_second_order_at_minus_20_c_by_hand():
    c1, c2, c3, c4, c5, c6 = DATASHEET_PROM[1:7]
    d1, d2 = 9085466, 7530000
    # dT = D2 − C5·2^8 = 7530000 − 8566784 = −1036784
    dt = d2 - c5 * 2**8
    assert dt == -1036784
    # TEMP = 2000 + dT·C6/2^23 = 2000 + floor(−29353428608 / 8388608) = 2000 + floor(−3499.20)
    #      = 2000 − 3500 = −1500 (exactly −15.00 °C: NOT below −1500, so only the first branch)
    temp = 2000 + math.floor(dt * c6 / 2**23)
    assert dt * c6 == -29353428608 and temp == -1500
    # OFF = C2·2^16 + C4·dT/2^7 = 2419851264 + floor(−24138405088 / 128 = −188581289.75)
    #     = 2419851264 − 188581290 = 2231269974
    off = c2 * 2**16 + math.floor(c4 * dt / 2**7)
    assert off == 2231269974
    # SENS = C1·2^15 + C3·dT/2^8 = 1314881536 + floor(−24174692528 / 256 = −94432392.6875)
    #      = 1314881536 − 94432393 = 1220449143
    sens = c1 * 2**15 + math.floor(c3 * dt / 2**8)
    assert sens == 1220449143
    # TEMP < 2000: T2 = dT²/2^31 = 1074921062656 / 2147483648 = 500.55 → 500
    t2 = (dt * dt) // 2**31
    assert t2 == 500
    # OFF2 = 5·(TEMP − 2000)²/2 = 5·(−3500)²/2 = 5·12250000/2 = 30625000
    # SENS2 = 5·(TEMP − 2000)²/4 = 61250000/4 = 15312500
    off2, sens2 = 5 * (temp - 2000) ** 2 // 2, 5 * (temp - 2000) ** 2 // 4
    assert (off2, sens2) == (30625000, 15312500)
    # TEMP = −1500 − 500 = −2000 (−20.00 °C); OFF = 2231269974 − 30625000 = 2200644974;
    # SENS = 1220449143 − 15312500 = 1205136643
    temp, off, sens = temp - t2, off - off2, sens - sens2
    assert (temp, off, sens) == (-2000, 2200644974, 1205136643)
    # P = (D1·SENS/2^21 − OFF)/2^15 = (floor(10949227995330638 / 2097152) − OFF) / 32768
    #   = (5220998761 − 2200644974) / 32768 = 3020353787 / 32768 = 92173.88 → 92173 Pa
    p = ((d1 * sens) // 2**21 - off) // 2**15
    assert p == 92173
    c = compensation_terms(DATASHEET_PROM, d1, d2)
    assert (c.dt, c.temp, c.off, c.sens, c.t2, c.off2, c.sens2, c.p) == (
        dt,
        -2000,
        2200644974,
        1205136643,
        500,
        30625000,
        15312500,
        92173,
    )


def test_second_order_at_minus_30_c_by_hand():
    c1, c2, c3, c4, c5, c6 = DATASHEET_PROM[1:7]
    d1, d2 = 9085466, 7305000
    # dT = 7305000 − 8566784 = −1261784
    dt = d2 - c5 * 2**8
    assert dt == -1261784
    # TEMP = 2000 + floor(−35723628608 / 2^23 = −4258.59) = 2000 − 4259 = −2259
    temp = 2000 + math.floor(dt * c6 / 2**23)
    assert temp == -2259
    # OFF = 2419851264 + floor(−29376855088 / 128 = −229506680.375) = 2190344583
    off = c2 * 2**16 + math.floor(c4 * dt / 2**7)
    assert off == 2190344583
    # SENS = 1314881536 + floor(−29421017528 / 256 = −114925849.72) = 1199955686
    sens = c1 * 2**15 + math.floor(c3 * dt / 2**8)
    assert sens == 1199955686
    # T2 = 1592098862656 / 2^31 = 741.38 → 741
    t2 = (dt * dt) // 2**31
    assert t2 == 741
    # (TEMP − 2000)² = (−4259)² = 18139081: OFF2 = 5·18139081/2 = 45347702(.5) → 45347702,
    # SENS2 = 5·18139081/4 = 22673851(.25) → 22673851
    off2, sens2 = 5 * (temp - 2000) ** 2 // 2, 5 * (temp - 2000) ** 2 // 4
    assert (off2, sens2) == (45347702, 22673851)
    # TEMP < −1500: (TEMP + 1500)² = (−759)² = 576081: OFF2 += 7·576081 = 4032567 → 49380269;
    # SENS2 += 11·576081/2 = 3168445(.5) → 25842296
    off2 += 7 * (temp + 1500) ** 2
    sens2 += 11 * (temp + 1500) ** 2 // 2
    assert (off2, sens2) == (49380269, 25842296)
    # TEMP = −2259 − 741 = −3000 (−30.00 °C); OFF = 2190344583 − 49380269 = 2140964314;
    # SENS = 1199955686 − 25842296 = 1174113390
    temp, off, sens = temp - t2, off - off2, sens - sens2
    assert (temp, off, sens) == (-3000, 2140964314, 1174113390)
    # P = (floor(10667367284989740 / 2^21) − OFF) / 2^15 = (5086597101 − 2140964314) / 32768
    #   = 2945632787 / 32768 = 89893.58 → 89893 Pa
    p = ((d1 * sens) // 2**21 - off) // 2**15
    assert p == 89893
    assert compensate(DATASHEET_PROM, d1, d2) == (89893, -3000)


def test_compensation_stays_in_int64_and_never_raises_on_any_input():
    rng = random.Random(5)
    limit = 2**63
    for _ in range(20_000):
        prom = [rng.getrandbits(16) for _ in range(8)]
        d1, d2 = rng.getrandbits(24), rng.getrandbits(24)
        c = compensation_terms(prom, d1, d2)
        c1, c3, c4, c6 = prom[1], prom[3], prom[4], prom[6]
        products = (c.dt * c6, c4 * c.dt, c3 * c.dt, c.dt * c.dt, d1 * c.sens, c.off, c.sens)
        assert all(-limit <= v < limit for v in products)
        assert -limit <= c.p < limit and -(2**31) <= c.temp < 2**31
        assert c1 << 15 < limit


# -- altitude ------------------------------------------------------------------------------------


def test_altitude_check_value_and_classic_formula():
    # sensors.md §1.10: p = 100009 Pa above p0 = 101325 Pa is 110.14 m with the exponent
    # 0.190295 (classic, PX4's R = 287.1), 110.12 with ArduPilot's; the ICAO R·L/g = 0.190263
    # used here gives 110.13
    h = altitude_exact(100009, 101325)
    assert h == pytest.approx(110.13, abs=0.01)
    assert h == pytest.approx(44330 * (1 - (100009 / 101325) ** 0.190295), abs=0.05)


@pytest.mark.parametrize("ground_msl", [-300.0, 0.0, 1000.0, 3000.0])
def test_altitude_exact_inverts_the_simulated_atmosphere(ground_msl):
    world = World()
    p0 = world.pressure_pa(ground_msl)
    for h in (-100.0, -1.0, 0.5, 2.0, 10.0, 100.0, 1000.0):
        assert altitude_exact(world.pressure_pa(ground_msl + h), p0) == pytest.approx(h, abs=1e-6)


@pytest.mark.parametrize(
    ("ground_pa", "flight_mm", "table_mm"),
    [
        (50_000, 0.3, 2.0),  # 5.5 km above sea level: p0 − 32768 Pa is 7 km up
        (70_000, 0.2, 0.5),
        (89_874.4375, 0.15, 0.2),  # the simulated field, 1000 m
        (101_325, 0.15, 0.2),
        (110_000, 0.15, 0.2),
    ],
)
def test_altitude_table_error_against_the_exact_formula(ground_pa, flight_mm, table_mm):
    q8 = round(ground_pa * 256)
    ground = q8 / 256
    table = AltitudeTable(q8)
    lo, hi = ground - 32768, ground + 8192  # about +3170..−640 m at sea level
    worst_flight = worst_table = 0.0
    for p in range(max(math.ceil(lo), 1000), math.floor(hi) + 1):
        exact = altitude_exact(p, ground)
        err = abs(table.height_q16(p) / Q16 - exact)
        worst_table = max(worst_table, err)
        if -100 <= exact <= 1000:
            worst_flight = max(worst_flight, err)
    assert worst_flight < flight_mm / 1000  # −100..+1000 m relative
    assert worst_table < table_mm / 1000


def test_the_start_up_table_is_the_icao_atmosphere_over_the_sensor_range():
    # ICAO standard atmosphere (Doc 7488): 0 m at 101325 Pa, 1000 m at 89874.6 Pa, 5000 m at
    # 54019.9 Pa, 11000 m at 22632.1 Pa (the tropopause, where this formula ends)
    top = ALT_TABLE_FIRST_PA + ((ALT_TABLE_LEN - 1) << ALT_TABLE_SHIFT)
    assert ALT_TABLE_FIRST_PA <= 1000 and top >= 120_000
    for pa, metres in ((101_325, 0.0), (89_874.6, 1000.0), (54_019.9, 5000.0), (22_632.1, 11_000)):
        assert ms.isa_height_q16(round(pa * 256)) / Q16 == pytest.approx(metres, abs=0.05)
    # the ground's own pressure is exactly 0 m up, wherever the ground is
    for pa in (1000, 50_000, 89_874, 101_325, 120_000):
        assert AltitudeTable(pa << 8).height_q16(pa) == 0


def test_altitude_table_is_monotonic_and_total_over_the_sensor_range():
    for q8 in (1000 << 8, 60_000 << 8, 101_325 << 8, 120_000 << 8):
        heights = [pressure_to_altitude(p, q8) for p in range(1000, 120_001, 7)]
        assert all(b <= a for a, b in itertools.pairwise(heights))
        assert all(fx.INT32_MIN <= h <= fx.INT32_MAX for h in heights)
    assert pressure_to_altitude(101_325, 101_325 << 8) == 0
    with pytest.raises(ValueError, match="ground pressure"):
        AltitudeTable(500 << 8)


# -- the virtual chip alone ------------------------------------------------------------------------


def hover_chip(alt_msl=1000.0, **kw):
    world = World(home_alt_msl_m=alt_msl)
    kw.setdefault("noise_m", 0.0)
    return Ms5611Chip(ScriptedTruth.hover(100.0, down=0.0, world=world), **kw), world


def read_word(chip, n, now_us):
    return int.from_bytes(chip.i2c_transfer(bytes([0xA0 + 2 * n]), 2, now_us), "big")


def test_chip_address_by_csb_and_bad_options():
    assert hover_chip()[0].address == 0x77
    assert hover_chip(csb=1)[0].address == 0x76
    with pytest.raises(ValueError, match="PROM"):
        hover_chip(prom=(1, 2, 3))
    with pytest.raises(ValueError, match="timing"):
        hover_chip(timing="slow")


def test_chip_refuses_everything_but_reset_until_reset_and_during_the_reload():
    chip, _ = hover_chip()
    with pytest.raises(I2cNack):
        chip.i2c_transfer(b"\xa2", 2, 0)
    chip.i2c_transfer(b"\x1e", 0, 100)
    with pytest.raises(I2cNack):
        chip.i2c_transfer(b"\xa2", 2, 100 + 2799)
    words = [
        int.from_bytes(chip.i2c_transfer(bytes([0xA0 + 2 * n]), 2, 3000), "big") for n in range(8)
    ]
    assert tuple(words[1:7]) == DATASHEET_PROM[1:7]
    assert prom_valid(words)  # the chip's CRC, checked by the driver's
    assert chip.stats["nack_busy"] == 2
    with pytest.raises(I2cNack):
        chip.i2c_transfer(b"\x12", 0, 3000)  # not a command
    with pytest.raises(I2cNack):
        chip.i2c_transfer(b"\x48\x00", 0, 3000)  # commands are one byte


@pytest.mark.parametrize("osr", sorted(CONVERSION_TIME_US))
@pytest.mark.parametrize("timing", ["typ", "max"])
def test_chip_conversion_time_by_osr(osr, timing):
    chip, _ = hover_chip(timing=timing)
    chip.i2c_transfer(b"\x1e", 0, 0)
    osr_bits = {256: 0, 512: 2, 1024: 4, 2048: 6, 4096: 8}[osr]
    duration = CONVERSION_TIME_US[osr][1 if timing == "typ" else 2]
    assert chip.conversion_time_us(osr) == duration
    # read early: 0, counted, and the conversion is spoiled
    chip.i2c_transfer(bytes([0x50 | osr_bits]), 0, 10_000)
    assert chip.i2c_transfer(b"\x00", 3, 10_000 + duration - 1) == b"\x00\x00\x00"
    assert chip.stats["early_read"] == 1
    spoiled = chip.i2c_transfer(b"\x00", 3, 10_000 + duration)
    # on time: a real result, and the same as an undisturbed twin's
    twin, _ = hover_chip(timing=timing)
    twin.i2c_transfer(b"\x1e", 0, 0)
    twin.i2c_transfer(bytes([0x50 | osr_bits]), 0, 10_000)
    clean = twin.i2c_transfer(b"\x00", 3, 10_000 + duration)
    assert clean != b"\x00\x00\x00" and spoiled != clean
    assert twin.stats["early_read"] == 0 and twin.stats["spoiled"] == 0
    # a result is read once; a read without a conversion gives 0
    assert twin.i2c_transfer(b"\x00", 3, 20_000) == b"\x00\x00\x00"
    assert twin.stats["empty_read"] == 1


def test_chip_measures_the_truth_one_delay_before_the_end_of_the_conversion():
    truth = ScriptedTruth([(0, 0, 0, 0, 0), (1, 0, 0, -10, 0)])  # climbs 10 m in 1 s
    chip = Ms5611Chip(truth, noise_m=0.0)
    chip.i2c_transfer(b"\x1e", 0, 0)
    chip.i2c_transfer(b"\x44", 0, 500_000)
    chip.i2c_transfer(b"\x00", 3, 510_000)
    t, pressure, _ = chip.last_conversion["D1"]
    assert t == 500_000 + 2080 - 10_000  # OSR 1024 typical time, table 4.1's 10 ms delay
    assert pressure == World().pressure_pa(1000.0 - truth.sample(t).pos[2])


def test_chip_command_during_a_conversion_spoils_it():
    results = []
    for disturb in (None, b"\xa4", b"\x48"):
        chip, _ = hover_chip()
        chip.i2c_transfer(b"\x1e", 0, 0)
        chip.i2c_transfer(b"\x44", 0, 5000)  # D1, OSR 1024: 2080 µs typical
        if disturb:
            chip.i2c_transfer(disturb, 2 if disturb == b"\xa4" else 0, 6000)
        results.append(chip.i2c_transfer(b"\x00", 3, 8000))
        assert chip.stats["spoiled"] == (1 if disturb else 0)
    assert results[0] != results[1] and results[0] != results[2]
    assert chip.stats["convert_d1"] == 2  # the second command was not started


@pytest.mark.parametrize("temp_c", [-40.0, -30.0, -20.0, -15.01, 0.0, 19.99, 20.0, 25.3, 85.0])
@pytest.mark.parametrize("alt_msl", [-400.0, 0.0, 1000.0, 3000.0, 8000.0])
def test_chip_codes_invert_the_compensation_within_one_lsb(temp_c, alt_msl):
    for prom in (None, PX4_18790_PROM):
        chip, world = hover_chip(alt_msl, temperature_c=temp_c, prom=prom)
        chip.i2c_transfer(b"\x1e", 0, 0)
        words = [
            int.from_bytes(chip.i2c_transfer(bytes([0xA0 + 2 * n]), 2, 3000), "big")
            for n in range(8)
        ]
        chip.i2c_transfer(b"\x58", 0, 4000)
        d2 = int.from_bytes(chip.i2c_transfer(b"\x00", 3, 14_000), "big")
        chip.i2c_transfer(b"\x48", 0, 14_000)
        d1 = int.from_bytes(chip.i2c_transfer(b"\x00", 3, 24_000), "big")
        p, t = compensate(words, d1, d2)
        assert abs(p - world.pressure_pa(alt_msl)) <= 1
        assert abs(t - temp_c * 100) <= 1


# -- the driver against the chip ------------------------------------------------------------------


class Rested:
    """A truth source preceded by ``rest_s`` on the ground (the ground reference is taken
    before take-off)."""

    def __init__(self, truth, rest_s=2.0):
        self.truth = truth
        self.world = truth.world
        self.rest_us = round(rest_s * 1e6)

    def sample(self, t_us):
        return self.truth.sample(t_us - self.rest_us)


class RecordingBus:
    """Wraps a bus; logs (time, bytes written, bytes read or None on an error)."""

    def __init__(self, inner, clock):
        self.inner, self.clock, self.log = inner, clock, []

    def transfer(self, addr, write, read_len):
        try:
            data = self.inner.transfer(addr, write, read_len)
        except HalError:
            self.log.append((self.clock.now_us(), bytes(write), None))
            raise
        self.log.append((self.clock.now_us(), bytes(write), data))
        return data


class Rig:
    def __init__(self, truth=None, params=None, record=False, address=0x77, **chip_kw):
        self.clock = SimClock()
        self.vbus = VirtualI2cBus(self.clock)
        self.truth = truth or Rested(ScriptedTruth.survey())
        self.chip = Ms5611Chip(self.truth, **chip_kw)
        self.vbus.attach(self.chip)
        self.bus = RecordingBus(self.vbus, self.clock) if record else self.vbus
        self.driver = Ms5611(self.bus, Params(params or {}), address)
        self.t = 0

    def run(self, until_us, step_us=1000, each=None):
        seq = self.driver.seq
        while self.t < until_us:
            self.t += step_us
            self.clock.set(self.t)
            self.driver.update(self.t)
            if each is not None:
                each(self, self.driver.seq != seq)
                seq = self.driver.seq


@pytest.fixture(scope="module")
def survey_noisy():
    rig = Rig(seed=11)
    samples, health = [], []

    def each(r, new):
        health.append(r.driver.health)
        if new:
            t_true = r.chip.last_conversion["D1"][0]
            samples.append((r.driver.z / Q16, r.truth.sample(t_true).pos[2]))

    rig.run(72_000_000, each=each)
    return rig, samples, health


def test_driver_recovers_the_survey_altitude_within_the_noise(survey_noisy):
    rig, samples, health = survey_noisy
    errors = [z - down for z, down in samples]
    sigma = 0.15 / 2  # thesis table 4.1, amplitude = 2σ
    assert len(samples) > 72 * 70  # 75 pressures per second
    assert abs(statistics.fmean(errors)) < 0.02  # the ground reference: σ/√50 ≈ 1 cm
    assert sigma * 0.85 < statistics.pstdev(errors) < sigma * 1.25  # + 1 Pa steps (2.4 cm)
    assert max(map(abs, errors)) < 6 * sigma
    # the thesis's amplitude is 2σ: about 95 % of the samples lie within it (§4.2.2)
    assert 0.02 < sum(abs(e) > 2 * sigma for e in errors) / len(errors) < 0.09
    # climbs to 2 and 4 m show up with the right sign (NED: up is negative)
    assert min(z for z, _ in samples) < -3.8
    assert rig.driver.health == Health.OK and sum(rig.driver.stats.values()) == 0
    assert Health.DEGRADED not in health and health[-1] == Health.OK


@pytest.mark.parametrize(("prom", "temp_c"), [(None, 25.0), (PX4_18790_PROM, 5.0)])
def test_driver_recovers_pressure_and_temperature_exactly_without_noise(prom, temp_c):
    # a fixed temperature: with the world's (it falls 0.0065 K/m) the D2 a pressure is
    # compensated with is up to 40 ms old, which a real driver lives with too. Without noise
    # a still drone's D1 repeats exactly, which the driver would rightly take for a frozen
    # chip: its stuck timeout is set beyond the survey's still phases here
    rig = Rig(noise_m=0.0, prom=prom, temperature_c=temp_c, params={"baro.stuck_ms": 60_000})
    errors = []

    def each(r, new):
        if new:
            t_true, p_true, _ = r.chip.last_conversion["D1"]
            _, _, temp_true = r.chip.last_conversion["D2"]
            d = r.driver
            errors.append(
                (
                    d.pressure_pa - p_true,
                    d.temperature_centi_c - temp_true * 100,
                    d.z / Q16 - r.truth.sample(t_true).pos[2],
                )
            )

    rig.run(40_000_000, each=each)
    assert len(errors) > 2900
    assert max(abs(e[0]) for e in errors) <= 1 and max(abs(e[1]) for e in errors) <= 1
    # 1 Pa ≈ 8.5 cm at 1000 m: the rounding of P and of the ground reference, ±4 cm each
    assert max(abs(e[2]) for e in errors) < 0.09


def test_a_chip_that_repeats_its_raw_pressure_is_flagged_frozen_and_recovers():
    rig = Rig(seed=3)
    rig.run(5_000_000)
    assert rig.driver.health == Health.OK
    frozen = {}
    real = rig.vbus.transfer

    def transfer(addr, write, read_len):  # the ADC answers freeze (a hung chip)
        if read_len == 3 and write == b"\x00":
            return frozen.setdefault(rig.driver._reading_d2, real(addr, write, read_len))
        return real(addr, write, read_len)

    rig.driver._bus = type("Bus", (), {"transfer": staticmethod(transfer)})()
    seq = rig.driver.seq
    rig.run(6_900_000)
    assert rig.driver.health == Health.OK  # 1.9 s of repeats: still believed
    rig.run(7_100_000)
    assert rig.driver.health == Health.FAILED and rig.driver.stats["stuck"] > 0
    published = rig.driver.seq
    rig.run(8_000_000)
    assert rig.driver.seq == published > seq  # nothing published while frozen
    rig.driver._bus = rig.vbus
    rig.run(8_200_000)
    assert rig.driver.health == Health.OK and rig.driver.seq > published


@pytest.mark.parametrize("temp_c", [-20.0, -30.0])
def test_driver_second_order_against_the_chip_at_low_temperature(temp_c):
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=0.0), noise_m=0.0, temperature_c=temp_c)
    rig.run(2_000_000)
    d = rig.driver
    assert d.health == Health.OK
    assert abs(d.temperature_centi_c - temp_c * 100) <= 1
    assert abs(d.pressure_pa - World().pressure_pa(1000.0)) <= 1


def test_ground_reference_is_the_average_of_the_first_samples():
    rig = Rig(
        truth=ScriptedTruth.hover(5.0, down=0.0), record=True, params={"baro.ground_samples": 20}
    )
    first = []
    rig.run(1_000_000, each=lambda r, new: first.append(r.t) if new and not first else None)
    # decode the bus log: D2 after 0x54, D1 after 0x44 (OSR 1024), compensated as the driver
    pressures, d1_times, d2, last = [], [], None, None
    for t, wr, rd in rig.bus.log:
        if wr == b"\x00":
            code = int.from_bytes(rd, "big")
            if last == 0x54:
                d2 = code
            else:
                pressures.append(compensate(rig.driver.prom, code, d2)[0])
                d1_times.append(t)
        elif wr[0] in (0x44, 0x54):
            last = wr[0]
    assert rig.driver.ground_pa_q8 == (sum(pressures[:20]) << 8) // 20
    assert first[0] == d1_times[19]  # published from the 20th pressure on, not before
    # noise 2σ = 0.15 m is σ ≈ 0.9 Pa at 1000 m: the mean of 20 is within 4σ/√20
    true_pa = World().pressure_pa(1000.0)
    assert abs(rig.driver.ground_pa_q8 / 256 - true_pa) < 4 * 0.9 / math.sqrt(20)


def test_adc_is_read_only_after_the_maximum_conversion_time():
    for osr in (256, 1024, 4096):
        rig = Rig(
            truth=ScriptedTruth.hover(5.0, down=0.0),
            record=True,
            timing="max",
            params={"baro.osr": osr, "baro.ground_samples": 5},
        )
        rig.run(300_000, step_us=10)  # polled far faster than the 1 kHz tick
        started = None
        waits = []
        for t, wr, _ in rig.bus.log:
            if wr[0] & 0xE0 == 0x40:
                started = t
            elif wr == b"\x00":
                waits.append(t - started)
        assert min(waits) >= CONVERSION_TIME_US[osr][2] == rig.driver.conversion_us
        assert rig.chip.stats["early_read"] == 0 and rig.driver.health == Health.OK


def test_idle_ticks_do_no_bus_transaction():
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=0.0))
    rig.run(1_000_000)
    counts = []
    rig.run(1_100_000, each=lambda r, new: counts.append(r.vbus.transactions))
    steps = [b - a for a, b in itertools.pairwise(counts)]
    # 10 ms per conversion: one tick starts it, one reads it, eight do nothing
    assert steps.count(0) >= 0.75 * len(steps) and max(steps) <= 1


def test_early_reads_are_counted_never_used():
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=0.0), conversion_scale=1.6)  # 3.3 ms
    health = set()
    rig.run(3_000_000, each=lambda r, new: health.add(r.driver.health))
    d = rig.driver
    assert rig.chip.stats["early_read"] > 10 and d.stats["adc_not_ready"] > 10
    assert d.seq == 0 and d.pressure_pa == 0  # nothing was ever published
    assert d.health == Health.FAILED and Health.OK not in health
    assert d.stats["reinit"] >= 1


def test_dropped_conversions_and_stuck_high_reads_degrade_then_recover():
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=-1.0), noise_m=0.0)
    rig.run(1_000_000)
    assert rig.driver.health == Health.OK
    seen = []
    rig.chip.drop_conversions(2)
    rig.chip.stick_high(1)
    rig.run(
        1_500_000, each=lambda r, new: seen.append((r.driver.health, new, r.driver.pressure_pa))
    )
    d = rig.driver
    assert d.stats["adc_not_ready"] == 2 == rig.chip.stats["empty_read"]
    assert d.stats["adc_stuck_high"] == 1
    assert Health.DEGRADED in [h for h, _, _ in seen] and d.health == Health.OK
    good = World().pressure_pa(1001.0)
    assert all(abs(p - good) <= 1 for _, new, p in seen if new)


def test_corrupted_prom_fails_for_good_and_never_reports_pressure():
    rig = Rig(prom=PX4_18790_PROM, record=True)
    rig.chip.corrupt_prom(0, 0x8000)  # for good; the value of PX4#18790
    rig.run(2_000_000)
    d = rig.driver
    assert d.health == Health.FAILED and d.prom is None
    assert d.stats["prom_crc"] == 3 == rig.chip.stats["reset"]  # baro.prom_tries
    assert d.seq == 0 and d.pressure_pa == 0
    assert not any(wr[0] & 0xE0 == 0x40 for _, wr, _ in rig.bus.log)  # never converted
    quiet = rig.vbus.transactions
    rig.run(3_000_000)
    assert rig.vbus.transactions == quiet and d.seq == 0


def test_blank_prom_is_rejected():
    rig = Rig(prom=(0xFFFF,) * 8)
    rig.run(500_000)
    assert rig.driver.health == Health.FAILED and rig.driver.stats["prom_blank"] == 3


def test_a_prom_read_error_is_cured_by_the_re_read():
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=0.0))
    rig.chip.corrupt_prom(3, 0x1234, times=1)  # one bad read of C3, then good again
    rig.run(2_000_000)
    d = rig.driver
    assert d.stats["prom_crc"] == 1 and rig.chip.stats["reset"] == 2
    assert d.health == Health.OK and d.prom[1:7] == DATASHEET_PROM[1:7]


def test_nacks_degrade_then_recover():
    rig = Rig(truth=ScriptedTruth.hover(10.0, down=-2.0), noise_m=0.0)
    rig.run(1_000_000)
    ground = rig.driver.ground_pa_q8
    health = []
    rig.vbus.nack_next(3)
    rig.run(2_000_000, each=lambda r, new: health.append(r.driver.health))
    d = rig.driver
    assert d.stats["nack"] == 3 and Health.DEGRADED in health and d.health == Health.OK
    assert Health.FAILED not in health and d.ground_pa_q8 == ground


def test_stuck_bus_fails_then_recovers_with_the_same_ground_reference():
    rig = Rig(truth=ScriptedTruth.hover(20.0, down=0.0), noise_m=0.0)
    rig.run(1_000_000)
    ground, seq = rig.driver.ground_pa_q8, rig.driver.seq
    health = []
    rig.vbus.stick(until_us=6_000_000)
    rig.run(6_000_000, each=lambda r, new: health.append(r.driver.health))
    d = rig.driver
    assert health[0] == Health.OK and Health.DEGRADED in health and d.health == Health.FAILED
    assert d.stats["bus_stuck"] >= 20 and d.stats["reinit"] >= 2 and d.seq == seq
    rig.run(7_000_000)
    assert d.health == Health.OK and d.seq > seq and d.ground_pa_q8 == ground
    assert abs(d.z) < 0.1 * Q16  # still on the ground
    assert rig.chip.stats["reset"] >= 2  # re-init went through reset + PROM


def test_absent_chip_fails():
    clock = SimClock()
    driver = Ms5611(VirtualI2cBus(clock), Params())
    for t in range(0, 5_000_000, 1000):
        clock.set(t)
        driver.update(t)
    assert driver.health == Health.FAILED and driver.stats["nack"] >= 20


class FaultyBus:
    """Random faults in front of a bus: NACK, stuck, garbage, short reads, late errors."""

    def __init__(self, inner, rng, rate):
        self.inner, self.rng, self.rate = inner, rng, rate

    def transfer(self, addr, write, read_len):
        r = self.rng.random()
        if r >= self.rate:
            return self.inner.transfer(addr, write, read_len)
        kind = self.rng.randrange(6)
        if kind == 0:
            raise I2cNack("injected")
        if kind == 1:
            raise I2cBusStuck("injected")
        if kind == 2:
            return bytes(self.rng.getrandbits(8) for _ in range(read_len))
        if kind == 3:
            return b"\xff" * read_len
        if kind == 4:
            return self.inner.transfer(addr, write, read_len)[: self.rng.randrange(read_len + 1)]
        self.inner.transfer(addr, write, read_len)  # the chip got it, the master saw an error
        raise I2cNack("late")


def test_no_exception_for_any_random_sequence_of_faults():
    rng = random.Random(2024)
    outcomes = set()
    for trial in range(8):
        clock = SimClock()
        vbus = VirtualI2cBus(clock)
        chip = Ms5611Chip(ScriptedTruth.hover(1000.0, down=-1.0), seed=trial)
        vbus.attach(chip)
        bus = FaultyBus(vbus, rng, rate=rng.choice((0.02, 0.1, 0.3)))
        params = {"baro.ground_samples": rng.randrange(1, 60), "baro.osr": rng.choice((256, 4096))}
        driver = Ms5611(bus, Params(params))
        t = 0
        seq = 0
        for _ in range(15_000):
            t += rng.choice((0, 1, 1000, 1000, 1000, 3000, 50_000))
            clock.set(t)
            if rng.random() < 0.002:
                rng.choice((chip.drop_conversions, chip.stick_high))(rng.randrange(1, 5))
            if rng.random() < 0.001:
                vbus.stick(t + rng.randrange(1, 2_000_000))
            driver.update(t)
            assert isinstance(driver.health, Health)
            if driver.seq != seq:
                seq = driver.seq
                assert 1000 <= driver.pressure_pa <= 120_000
                assert -4000 <= driver.temperature_centi_c <= 8500
                assert fx.INT32_MIN <= driver.z <= fx.INT32_MAX
        # faults off: it comes back, unless a PROM read went bad three times (FAILED for good)
        bus.rate = 0.0
        for _ in range(3000):
            t += 1000
            clock.set(t)
            driver.update(t)
        if driver.prom is None:
            assert driver.health == Health.FAILED
            outcomes.add("prom")
        else:
            assert driver.health == Health.OK
            outcomes.add("ok")
    assert "ok" in outcomes


def test_bad_configuration_is_rejected():
    bus = VirtualI2cBus(SimClock())
    with pytest.raises(ValueError, match=r"baro\.osr: 1000"):
        Ms5611(bus, Params({"baro.osr": 1000}))
    with pytest.raises(ValueError, match=r"baro\.retry_min_us"):
        Ms5611(bus, Params({"baro.retry_min_us": 5000, "baro.retry_max_us": 10}))
    with pytest.raises(ValueError, match="0x42"):
        Ms5611(bus, Params(), address=0x42)


def test_address_0x76_and_pressure_ratio_parameter():
    params = {"baro.pressure_per_temp": 1}
    rig = Rig(truth=ScriptedTruth.hover(5.0, down=0.0), csb=1, address=0x76, params=params)
    rig.run(2_000_000)
    assert rig.driver.health == Health.OK
    assert abs(rig.chip.stats["convert_d1"] - rig.chip.stats["convert_d2"]) <= 1
