"""The C twin of the tick's remaining parts, bit-exact against the Python reference: the
impact monitor (firmware_ref/impact.py), the altitude filter's stop and boosted gains, the
MS5611's integer arithmetic and its generated altitude table (firmware_ref/drivers/ms5611.py),
the rate groups as Firmware runs them (scheduler.py, firmware.py) and the unit conversions
(units.py). Hypothesis compares C and Python on random and edge inputs; a build with
-fsanitize=undefined runs the edges of every domain.
"""

from __future__ import annotations

import random
import struct
import subprocess
import sys

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref import units
from firmware_ref.drivers import ms5611
from firmware_ref.estimation import AltitudeFilter, PositionAxis
from firmware_ref.firmware import STAGE_GROUPS, Firmware
from firmware_ref.impact import ESTIMATOR_RESET, IMPACT_DETECTED, ImpactMonitor
from firmware_ref.params import RATE_GROUPS, Params
from firmware_ref.scheduler import Scheduler
from sim_bridge.studies import ctables, ctwin

I32 = st.integers(fx.INT32_MIN, fx.INT32_MAX)
I64 = st.integers(-(2**63), 2**63 - 1)
U32 = st.integers(0, 2**32 - 1)
Q = fx.from_float
MS = 1000


# -- units --------------------------------------------------------------------------------------

INT32_EDGES = [fx.INT32_MIN, fx.INT32_MIN + 1, -(2**20), -125, -1, 0, 1, 124, 125, 2**20]
INT32_EDGES += [fx.INT32_MAX - 1, fx.INT32_MAX]
# where the int64 inputs start to saturate, and the ends of int64
INT64_EDGES = [-(2**63), -(2**45) - 1, -(2**45), -(2**45) + 1, 2**45 - 1, 2**45, 2**63 - 1]


def test_unit_conversions_known_values(c_twin):
    lib, ffi = c_twin.lib, c_twin.ffi
    mm = [lib.cq_mm_to_q16(x) for x in (1000, 1, -1, -16)]
    assert mm == [65536, 65, -65, -1048]  # truncated toward zero: -1048.576 is -1048
    assert lib.cq_mm_to_q16(2**40) == fx.INT32_MAX and lib.cq_mm_to_q16(-(2**40)) == fx.INT32_MIN
    assert lib.cq_cdeg_to_q16(18000) == fx.PI and lib.cq_cdeg_to_q16(-9000) == -102943
    out = ffi.new("int32_t *", 12345)
    for f, q in [(1.5, 98304), (-2.0, -131072), (0.0, 0), (-0.0, 0), (1e30, fx.INT32_MAX)]:
        assert lib.cq_float32_bits_to_q16(struct.unpack(">I", struct.pack(">f", f))[0], out)
        assert out[0] == q, f
    out[0] = 777
    for bits in (0x7F800000, 0xFF800000, 0x7FC00000, 0xFFFFFFFF):  # ±inf, NaN: untouched
        assert not lib.cq_float32_bits_to_q16(bits, out) and out[0] == 777


@settings(max_examples=3000, deadline=None)
@given(st.one_of(I32, I64, st.sampled_from(INT32_EDGES + INT64_EDGES)))
def test_mm_and_cdeg_c_equal_python_on_any_int64(c_twin, x):
    assert c_twin.lib.cq_mm_to_q16(x) == units.mm_to_q16(x)
    assert c_twin.lib.cq_cdeg_to_q16(x) == units.cdeg_to_q16(x)


def _c_float_bits(c_twin, bits):
    out = c_twin.ffi.new("int32_t *")
    return out[0] if c_twin.lib.cq_float32_bits_to_q16(bits, out) else None


@settings(max_examples=3000, deadline=None)
@given(U32)
def test_float32_bits_c_equal_python_on_any_pattern(c_twin, bits):
    assert _c_float_bits(c_twin, bits) == units.float32_bits_to_q16(bits)


def test_float32_bits_every_exponent_and_sign(c_twin):
    """Every exponent, both signs, the mantissa's edges and random mantissas: the rounding
    boundaries (shift -41..-1), the saturation (shift >= 8) and the subnormals."""
    rnd = random.Random(31)
    mantissas = [0, 1, 2, 0x3FFFFF, 0x400000, 0x400001, 0x7FFFFE, 0x7FFFFF]
    n = 0
    for sign in (0, 1):
        for exponent in range(256):
            for m in mantissas + [rnd.getrandbits(23) for _ in range(60)]:
                bits = sign << 31 | exponent << 23 | m
                assert _c_float_bits(c_twin, bits) == units.float32_bits_to_q16(bits), hex(bits)
                n += 1
    assert n == 2 * 256 * 68


# -- the scheduler ----------------------------------------------------------------------------


def _divisors(n, lo, hi):
    return [d for d in range(lo, min(n, hi) + 1) if n % d == 0]


TICKS = _divisors(1_000_000, 100, 10_000)  # the valid sched.tick_hz


@st.composite
def sched_params(draw):
    """Valid sched.* values that Firmware takes: its estimators need the attitude and
    control groups at 4 Hz at least (an update interval of at most 250 ms)."""
    tick = draw(st.sampled_from(TICKS))
    rates = _divisors(tick, 1, 10_000)
    fast = [r for r in rates if r >= 4]
    return {"sched.tick_hz": tick} | {
        f"sched.{g}_hz": draw(st.sampled_from(fast if g in ("attitude", "control") else rates))
        for g in RATE_GROUPS
    }


def _c_sched(c_twin, scheduler):
    s = c_twin.ffi.new("cq_sched_t *")
    assert c_twin.lib.cq_sched_init(s, ctwin.config_of(c_twin, scheduler)) == 0
    return s


def test_the_default_schedule(c_twin):
    assert STAGE_GROUPS == RATE_GROUPS
    fw = Firmware(Params())
    s = _c_sched(c_twin, fw.scheduler)
    assert (list(s.cfg.period), list(s.cfg.phase), s.cfg.cycle) == (
        [1, 2, 10, 20, 100],
        [0, 1, 2, 3, 4],
        100,
    )
    out = c_twin.ffi.new("bool[5]")
    rows = []
    for _ in range(100):
        c_twin.lib.cq_sched_tick(s, out)
        rows.append(tuple(out))
    assert rows == fw._due
    assert rows[0] == (True, False, False, False, False)
    assert rows[1] == (True, True, False, False, False)
    assert rows[2] == (True, False, True, False, False)
    assert rows[3] == (True, True, False, True, False)
    assert rows[4] == (True, False, False, False, True)
    assert [k for k, r in enumerate(rows) if r[4]] == [4]


@settings(max_examples=150, deadline=None)
@given(sched_params(), st.integers(0, 2**64 - 1))
def test_due_tables_c_equal_firmware_for_valid_configs(c_twin, values, far_tick):
    lib, ffi = c_twin.lib, c_twin.ffi
    fw = Firmware(Params(values))
    sched = fw.scheduler
    s = _c_sched(c_twin, sched)
    derived = ffi.new("cq_sched_config_t *")
    rates = [values[f"sched.{g}_hz"] for g in STAGE_GROUPS]
    assert lib.cq_sched_config(values["sched.tick_hz"], rates, derived) == 0
    assert (list(derived.period), list(derived.phase), derived.cycle) == (
        list(s.cfg.period),
        list(s.cfg.phase),
        sched.cycle,
    )
    out = ffi.new("bool[5]")
    for k in range(2 * sched.cycle + 3):  # twice round the cycle: the slot wraps
        lib.cq_sched_tick(s, out)
        assert tuple(out) == fw._due[k % sched.cycle], k
    assert s.slot == (2 * sched.cycle + 3) % sched.cycle
    for tick in (far_tick, far_tick // 7, sched.cycle - 1):
        lib.cq_sched_due(s, tick, out)
        assert tuple(out) == tuple(sched.due(g, tick) for g in STAGE_GROUPS), tick
    lib.cq_sched_reset(s)
    lib.cq_sched_tick(s, out)
    assert s.slot == 1 % sched.cycle and tuple(out) == fw._due[0]


@settings(max_examples=400, deadline=None)
@given(st.integers(-5, 2_000_001), st.lists(st.integers(-3, 12_000), min_size=5, max_size=5))
def test_rate_checks_c_equal_python(c_twin, tick, rates):
    """cq_sched_config refuses exactly what Scheduler refuses (ValueError)."""
    cfg = c_twin.ffi.new("cq_sched_config_t *")
    got = c_twin.lib.cq_sched_config(tick, rates, cfg)
    try:
        s = Scheduler(tick, list(zip(STAGE_GROUPS, rates, strict=True)))
    except ValueError:
        assert got == -1
    else:
        assert got == 0
        groups = [s.groups[g] for g in STAGE_GROUPS]
        assert list(cfg.period) == [g.period for g in groups]
        assert list(cfg.phase) == [g.phase for g in groups] and cfg.cycle == s.cycle


def test_inconsistent_configs_are_refused(c_twin):
    lib, ffi = c_twin.lib, c_twin.ffi
    good = {"period": [1, 2, 10, 20, 100], "phase": [0, 1, 2, 3, 4], "cycle": 100}
    s = ffi.new("cq_sched_t *")
    assert lib.cq_sched_init(s, ffi.new("cq_sched_config_t *", good)) == 0
    for field, index, value in [
        ("period", 2, 0),
        ("phase", 3, 20),
        ("phase", 0, -1),
        ("cycle", None, 0),
        ("cycle", None, 50),  # not a multiple of 100
    ]:
        bad = {k: list(v) if isinstance(v, list) else v for k, v in good.items()}
        if index is None:
            bad[field] = value
        else:
            bad[field][index] = value
        s.slot = 42
        assert lib.cq_sched_init(s, ffi.new("cq_sched_config_t *", bad)) == -1, (field, value)
        assert s.slot == 42 and list(s.cfg.period) == good["period"]
    with pytest.raises(ValueError, match="groups"):
        ctwin.config_of(c_twin, Scheduler(1000, [("fast", 1000), ("slow", 10)]))


# -- the impact monitor -----------------------------------------------------------------------

IMPACT_PARAMS = st.fixed_dictionaries(
    {
        "est.impact_acc": st.floats(5.0, 500.0),
        "est.impact_hold_ms": st.integers(0, 1000),
        "est.impact_reconverge_ms": st.integers(0, 10_000),
    }
)


def _check_impact(c_twin, py, c, now):
    lib = c_twin.lib
    assert lib.cq_impact_reconverging(c, now) == py.reconverging(now)
    assert lib.cq_impact_faults(c, now) == py.faults(now)
    assert (c.impacts, c.last_us, c.started) == (py.impacts, py._last_us, py._started)


@settings(max_examples=120, deadline=None)
@given(IMPACT_PARAMS, st.integers(0, 2**32))
def test_impact_monitor_c_equals_python_on_random_sequences(c_twin, values, seed):
    lib, ffi = c_twin.lib, c_twin.ffi
    rnd = random.Random(seed)
    py = ImpactMonitor(Params(values))
    c = ffi.new("cq_impact_t *")
    lib.cq_impact_init(c, ctwin.config_of(c_twin, py))
    assert (c.cfg.limit2, c.cfg.hold_us) == (py._limit2, values["est.impact_hold_ms"] * MS)
    limit = Q(values["est.impact_acc"])
    full = None
    now = rnd.randint(-(10**9), 10**12)
    for _ in range(300):
        if rnd.random() < 0.03:  # the FC's range learnt, changed or forgotten
            full = rnd.choice([None, rnd.randint(1, fx.INT32_MAX), fx.INT32_MIN, Q(156.9)])
            py.set_range(full)
            lib.cq_impact_set_range(c, full is not None, full or 0)
        # 1 ms ticks, the MSP's 10-100 ms gaps, long quiet spells, time standing still
        now += rnd.choice([0, 1000, 1000, 1000, rnd.randint(1, 120_000), rnd.randint(0, 10**7)])
        kind = rnd.random()
        if kind < 0.4:  # quiet flight
            f = [Q(rnd.gauss(0, 3)), Q(rnd.gauss(0, 3)), Q(rnd.gauss(-9.8, 3))]
        elif kind < 0.7:  # around the limit: one count either side of the squared limit
            f = [0, 0, rnd.choice([limit, -limit, limit + 1, -limit - 1, limit - 1])]
            f = rnd.sample(f, 3)
        elif kind < 0.85 and full is not None and full > fx.INT32_MIN:  # at the range
            f = [rnd.choice([full, -full, full - 1, 1 - full]), 0, Q(-9.8)]
        else:  # anything an int32 holds
            f = [rnd.choice([fx.INT32_MIN, fx.INT32_MAX, rnd.randint(fx.INT32_MIN, fx.INT32_MAX)])]
            f += [rnd.randint(fx.INT32_MIN, fx.INT32_MAX) for _ in range(2)]
        assert lib.cq_impact_sample(c, now, *f) == py.sample(now, *f), f
        if rnd.random() < 0.3:
            assert lib.cq_impact_began(c) == py.began()
        for later in (now, now + rnd.randint(0, 2 * values["est.impact_reconverge_ms"] * MS)):
            _check_impact(c_twin, py, c, later)


def test_impact_windows_and_bits_known_values(c_twin):
    lib, ffi = c_twin.lib, c_twin.ffi
    p = Params()
    c = ffi.new("cq_impact_t *")
    lib.cq_impact_init(c, ctwin.config_of(c_twin, ImpactMonitor(p)))
    g = Q(9.81)
    assert lib.cq_impact_faults(c, 0) == 0 and not lib.cq_impact_reconverging(c, 0)
    assert not lib.cq_impact_sample(c, 0, Q(20.0), Q(20.0), -Q(25.0))  # 37.7 m/s²
    t0 = 10_000_000
    for k in range(30):  # a 30 ms impact: one impact
        assert lib.cq_impact_sample(c, t0 + k * MS, 0, 0, -50 * g)
    last = t0 + 29 * MS
    assert c.impacts == 1 and lib.cq_impact_began(c) and not lib.cq_impact_began(c)
    assert lib.cq_impact_faults(c, last + 100 * MS) == IMPACT_DETECTED | ESTIMATOR_RESET
    assert lib.cq_impact_faults(c, last + 100 * MS + 1) == ESTIMATOR_RESET
    assert lib.cq_impact_reconverging(c, last + 1000 * MS)
    assert lib.cq_impact_faults(c, last + 1000 * MS + 1) == 0
    assert not lib.cq_impact_sample(c, 2 * t0, 0, 0, -Q(20.0))  # 2 g: range unknown
    lib.cq_impact_set_range(c, True, Q(20.0))  # a 2 g range: its clipped axis is an impact
    assert lib.cq_impact_sample(c, 2 * t0 + 1, 0, -Q(20.0), 0) and c.impacts == 2
    assert not lib.cq_impact_sample(c, 2 * t0 + 2, 0, 1 - Q(20.0), 0)
    lib.cq_impact_set_range(c, False, 0)  # forgotten: the magnitude alone again
    assert not lib.cq_impact_sample(c, 2 * t0 + 3, Q(20.0), 0, 0) and c.impacts == 2


# -- the altitude filter's stop and boost -----------------------------------------------------

ALT_PARAMS = st.fixed_dictionaries(
    {
        "est.alt_k_pos": st.floats(0.1, 50.0),
        "est.alt_k_vel": st.floats(0.01, 50.0),
        "est.impact_boost": st.floats(1.0, 20.0),
    }
)


@settings(max_examples=60, deadline=None)
@given(ALT_PARAMS, st.sampled_from([1_000, 2_000, 10_000, 20_000]), st.integers(0, 2**32))
def test_altitude_filter_stop_and_boost_c_equal_python(c_twin, values, dt_us, seed):
    lib, ffi = c_twin.lib, c_twin.ffi
    rnd = random.Random(seed)
    py = AltitudeFilter(Params(values), dt_us)
    c = ffi.new("cq_altitude_filter_t *")
    lib.cq_altitude_filter_init(c, ctwin.config_of(c_twin, py))
    assert tuple(c.cfg.boost32) == py._boost32
    boosted = False
    for k in range(400):
        if rnd.random() < 0.01:
            py.reset()
            lib.cq_altitude_filter_reset(c)
        if rnd.random() < 0.05:
            py.stop()
            lib.cq_altitude_filter_stop(c)
            assert (c.vz, c.v32) == (0, 0)
        if rnd.random() < 0.05:
            boosted = not boosted
        acc = Q(rnd.gauss(0, 20)) if rnd.random() < 0.9 else rnd.randint(-(2**30), 2**30)
        baro = None
        if rnd.random() < rnd.choice([0.02, 0.5, 1.0]):
            baro = (
                Q(rnd.uniform(-100, 10)) if rnd.random() < 0.95 else rnd.choice([-(2**30), 2**30])
            )
        want = py.update(acc, baro, boosted)
        lib.cq_altitude_filter_update(c, acc, baro is not None, baro or 0, boosted)
        assert (c.z, c.vz) == want, k
        assert (c.z32, c.v32, c.steps, c.initialised) == (
            py._z32,
            py._v32,
            py._steps,
            py.initialised,
        )


def test_boost_is_faster_and_stop_zeroes_the_climb_rate(c_twin):
    """test_impact's scenario in C: after a wrong acceleration and a stop, the boosted
    barometer loop pulls z back more than ten times nearer in one second."""
    lib, ffi = c_twin.lib, c_twin.ffi
    py = AltitudeFilter(Params(), 10 * MS)
    filters = []
    for boost in (True, False):
        c = ffi.new("cq_altitude_filter_t *")
        lib.cq_altitude_filter_init(c, ctwin.config_of(c_twin, py))
        lib.cq_altitude_filter_update(c, 0, True, 0, False)
        for _ in range(50):
            lib.cq_altitude_filter_update(c, Q(5.0), False, 0, False)
        assert Q(2.49) < c.vz < Q(2.51) and c.z > Q(0.6)
        lib.cq_altitude_filter_stop(c)
        assert c.vz == 0 and c.z > Q(0.6)
        for k in range(100):
            lib.cq_altitude_filter_update(c, 0, k % 2 == 0, 0, boost)
        filters.append(c)
    fast, slow = filters
    assert abs(fast.z) * 10 < abs(slow.z) and abs(fast.z) < Q(0.01)


def test_saturated_states_give_int32_outputs_in_c_and_python(c_twin):
    """A state held at its Q32 maximum rounds up to 2^31 in Q16: both languages saturate
    the output to INT32_MAX (before, Python gave 2^31 and C wrapped it to INT32_MIN)."""
    lib, ffi = c_twin.lib, c_twin.ffi
    p = Params()
    alt = AltitudeFilter(p, 10 * MS)
    c = ffi.new("cq_altitude_filter_t *")
    lib.cq_altitude_filter_init(c, ctwin.config_of(c_twin, alt))
    axis = PositionAxis(p, 10 * MS)
    a = ffi.new("cq_position_axis_t *")
    assert lib.cq_position_axis_init(a, ctwin.config_of(c_twin, axis)) == 0
    for sign in (1, -1):
        alt.reset()
        axis.reset()
        lib.cq_altitude_filter_reset(c)
        lib.cq_position_axis_reset(a)
        for _ in range(300):  # 2^30 Q16 m/s² for 3 s: both states reach their limits
            acc = sign * (1 << 30)
            want = alt.update(acc)
            lib.cq_altitude_filter_update(c, acc, False, 0, False)
            assert (c.z, c.vz) == want
            want = axis.update(acc)
            lib.cq_position_axis_update(a, acc, False, 0, False, 0, False)
            assert (a.pos, a.vel) == want
        limit = fx.INT32_MAX if sign > 0 else fx.INT32_MIN
        assert (c.z, c.vz, a.pos, a.vel) == (limit,) * 4
        assert alt._z32 == axis._v32 == (2**47 - 1 if sign > 0 else -(2**47))


# -- the MS5611 -------------------------------------------------------------------------------

DATASHEET_PROM = (0x0000, 40127, 36924, 23317, 23282, 33464, 28312, 0x0000)
AN520_PROM = (0x3132, 0x3334, 0x3536, 0x3738, 0x3940, 0x4142, 0x4344, 0x4500)
FIELDS = ms5611.Compensation._fields
D24 = st.integers(0, 2**24 - 1)
WORD = st.integers(0, 0xFFFF)


def _c_terms(c_twin, prom, d1, d2):
    out = c_twin.ffi.new("cq_ms5611_comp_t *")
    c_twin.lib.cq_ms5611_compensation_terms(list(prom), d1, d2, out)
    return ms5611.Compensation(*(getattr(out, f) for f in FIELDS))


def _c_compensate(c_twin, prom, d1, d2):
    p, t = c_twin.ffi.new("int32_t *"), c_twin.ffi.new("int32_t *")
    c_twin.lib.cq_ms5611_compensate(list(prom), d1, d2, p, t)
    return p[0], t[0]


def test_ms5611_datasheet_example_and_both_cold_branches(c_twin):
    c = _c_terms(c_twin, DATASHEET_PROM, 9085466, 8569150)
    assert (c.dt, c.temp, c.off, c.sens, c.p) == (2366, 2007, 2420281617, 1315097036, 100009)
    assert (c.t2, c.off2, c.sens2) == (0, 0, 0)
    assert _c_compensate(c_twin, DATASHEET_PROM, 9085466, 8569150) == (100009, 2007)
    # Betaflight's vectors: below 20 °C, below -15 °C (arithmetic shifts, not C's '/')
    c = _c_terms(c_twin, DATASHEET_PROM, 9085466, 8069150)
    assert (c.dt, c.temp, c.t2, c.off, c.sens, c.p) == (
        -497634,
        205,
        115,
        2322280304,
        1266028020,
        96512,
    )
    c = _c_terms(c_twin, DATASHEET_PROM, 9085466, 7369150)
    assert (c.dt, c.temp, c.t2, c.off, c.sens, c.p) == (
        -1197634,
        -2710,
        667,
        2159084302,
        1183744618,
        90613,
    )
    assert _c_compensate(c_twin, DATASHEET_PROM, 9085466, 7369150) == (90613, -2710)


@settings(max_examples=2000, deadline=None)
@given(st.lists(WORD, min_size=8, max_size=8), D24, D24)
def test_ms5611_compensation_c_equals_python_on_any_prom_and_24_bit_raw(c_twin, prom, d1, d2):
    assert _c_terms(c_twin, prom, d1, d2) == ms5611.compensation_terms(prom, d1, d2)
    assert _c_compensate(c_twin, prom, d1, d2) == ms5611.compensate(prom, d1, d2)


@settings(max_examples=1000, deadline=None)
@given(st.lists(WORD, min_size=8, max_size=8), D24, st.integers(0, 2**24 - 1))
def test_ms5611_compensation_cold_branches(c_twin, prom, d1, below):
    """D2 below C5·2^8 (dT < 0): the < 20 °C and < -15 °C second-order terms."""
    d2 = (prom[5] << 8) - 1 - below % max(1, prom[5] << 8)
    assume(d2 >= 0)
    want = ms5611.compensation_terms(prom, d1, d2)
    assert _c_terms(c_twin, prom, d1, d2) == want


def test_ms5611_every_branch_is_reached_and_the_extremes_agree(c_twin):
    rnd = random.Random(32)
    branches = set()
    extremes = [0, 1, 2**23, 2**24 - 1]
    for k in range(4000):
        if k < 4**4 * 16:  # the corners of the raw values and the PROM words
            prom = [0, *(rnd.choice([0, 0xFFFF, 0x8000, rnd.getrandbits(16)]) for _ in range(6)), 0]
            d1, d2 = extremes[k % 4], extremes[(k >> 2) % 4]
        else:
            prom = [rnd.getrandbits(16) for _ in range(8)]
            d1, d2 = rnd.getrandbits(24), rnd.getrandbits(rnd.choice([8, 16, 20, 24]))
        want = ms5611.compensation_terms(prom, d1, d2)
        assert _c_terms(c_twin, prom, d1, d2) == want, (prom, d1, d2)
        first = 2000 + ((want.dt * prom[6]) >> 23)
        branches.add("warm" if first >= 2000 else "cold" if first >= -1500 else "very cold")
        # the ADC's 24 bits: C ignores the bits above them
        assert _c_terms(c_twin, prom, d1 | (rnd.getrandbits(8) << 24), d2) == want
    assert branches == {"warm", "cold", "very cold"}


def test_crc4_and_prom_validity_c_equal_python(c_twin):
    lib = c_twin.lib
    assert lib.cq_ms5611_crc4(AN520_PROM) == 0xB
    assert lib.cq_ms5611_prom_valid((*AN520_PROM[:7], 0x450B))
    assert not lib.cq_ms5611_prom_valid(AN520_PROM)
    assert not lib.cq_ms5611_prom_valid((0,) * 8) and lib.cq_ms5611_crc4((0,) * 8) == 0
    assert not lib.cq_ms5611_prom_valid((0xFFFF,) * 8)
    rnd = random.Random(33)
    valid = 0
    for k in range(3000):
        words = [rnd.getrandbits(16) for _ in range(8)]
        if k % 2:  # half of them with the right CRC in word 7
            words[7] = (words[7] & ~0xF) | ms5611.crc4(words)
        if k % 97 == 0:
            words = [rnd.choice([0, 0xFFFF])] * 8
            words[rnd.randrange(8)] ^= 1 << rnd.randrange(16)  # one bit from blank
        assert lib.cq_ms5611_crc4(words) == ms5611.crc4(words)
        assert lib.cq_ms5611_prom_valid(words) == ms5611.prom_valid(words), words
        valid += ms5611.prom_valid(words)
    assert 1400 < valid < 1600


def test_the_committed_table_header_is_what_the_reference_generates():
    header = ctwin.C_DIR / "ms5611_table.h"
    assert header.read_text() == ctables.ms5611_table_header(), (
        "firmware_ref/c/ms5611_table.h is stale: run python -m sim_bridge.studies.ctables"
    )
    assert set(ctables.TABLES) == {"ms5611_table.h"}


def test_write_tables_writes_the_generated_headers(tmp_path):
    assert ctables.main([str(tmp_path)]) == 0
    text = (tmp_path / "ms5611_table.h").read_text()
    assert text == ctables.ms5611_table_header()
    assert f"#define CQ_MS5611_TABLE_LEN {ms5611.ALT_TABLE_LEN}\n" in text
    assert f"    {', '.join(map(str, ms5611.ISA_HEIGHT_TABLE[:8]))},\n" in text


def test_the_c_table_is_the_reference_table_entry_for_entry(c_twin):
    lib = c_twin.lib
    first = ms5611.ALT_TABLE_FIRST_PA << 8
    step = 1 << (ms5611.ALT_TABLE_SHIFT + 8)
    got = [lib.cq_ms5611_isa_height_q16(first + k * step) for k in range(ms5611.ALT_TABLE_LEN)]
    assert got == list(ms5611.ISA_HEIGHT_TABLE)
    assert got[0] == 1698639034 and ms5611.ALT_TABLE_LEN == 3720  # h_ISA(1000 Pa) = 25919 m


P_Q8 = st.one_of(
    st.integers(-(2**39), 2**39),
    st.integers(0, 130_000 << 8),
    st.integers(ms5611.ALT_TABLE_FIRST_PA << 8, ms5611.PRESSURE_MAX_PA << 8),
)


@settings(max_examples=3000, deadline=None)
@given(P_Q8)
def test_isa_height_c_equals_python(c_twin, p_q8):
    assert c_twin.lib.cq_ms5611_isa_height_q16(p_q8) == ms5611.isa_height_q16(p_q8)


GROUND = st.integers(ms5611.PRESSURE_MIN_PA << 8, ms5611.PRESSURE_MAX_PA << 8)


@settings(max_examples=1200, deadline=None)
@given(
    st.one_of(GROUND, st.sampled_from([256_000, 30_720_000, 101_325 << 8])),
    st.one_of(I32, st.integers(-1000, 130_000), st.integers(80_000, 110_000)),
)
def test_altitude_table_c_equals_python(c_twin, ground_q8, pressure_pa):
    lib, ffi = c_twin.lib, c_twin.ffi
    a = ffi.new("cq_ms5611_altitude_t *")
    assert lib.cq_ms5611_altitude_init(a, ground_q8) == 0
    table = ms5611.AltitudeTable(ground_q8)
    assert (a.ground_pa_q8, a.h0) == (ground_q8, table._h0)
    want = table.height_q16(pressure_pa)
    assert lib.cq_ms5611_altitude_height_q16(a, pressure_pa) == want
    out = ffi.new("int32_t *")
    assert lib.cq_ms5611_pressure_to_altitude(pressure_pa, ground_q8, out) == 0
    assert out[0] == want == ms5611.pressure_to_altitude(pressure_pa, ground_q8)


@pytest.mark.parametrize("ground_q8", [0, 255_999, 30_720_001, -1, fx.INT32_MAX, fx.INT32_MIN])
def test_a_ground_out_of_range_is_refused(c_twin, ground_q8):
    lib, ffi = c_twin.lib, c_twin.ffi
    with pytest.raises(ValueError, match="out of range"):
        ms5611.AltitudeTable(ground_q8)
    a = ffi.new("cq_ms5611_altitude_t *", {"ground_pa_q8": 7, "h0": 9})
    assert lib.cq_ms5611_altitude_init(a, ground_q8) == -1 and (a.ground_pa_q8, a.h0) == (7, 9)
    out = ffi.new("int32_t *", 5)
    assert lib.cq_ms5611_pressure_to_altitude(100_000, ground_q8, out) == -1 and out[0] == 5


def test_altitude_known_values(c_twin):
    lib, ffi = c_twin.lib, c_twin.ffi
    a = ffi.new("cq_ms5611_altitude_t *")
    assert lib.cq_ms5611_altitude_init(a, 101_325 << 8) == 0
    assert lib.cq_ms5611_altitude_height_q16(a, 101_325) == 0
    # 1 hPa below sea-level pressure is 8.33 m up, 1 kPa 83.58 m, 10 kPa 867.81 m (ISA)
    for pa, metres in [(101_225, 8.33), (100_325, 83.58), (91_325, 867.81)]:
        h = lib.cq_ms5611_altitude_height_q16(a, pa)
        assert abs(h / 65536 - metres) < 0.005
        assert abs(h / 65536 - ms5611.altitude_exact(pa, 101_325)) < 0.0002
    assert lib.cq_ms5611_altitude_height_q16(a, fx.INT32_MIN) == fx.INT32_MAX  # saturated


# -- no undefined behaviour on the edges ------------------------------------------------------

UB_SCRIPT = """
import random
from sim_bridge.studies import ctwin
twin = ctwin.build(None, ("-fsanitize=undefined", "-fsanitize-undefined-trap-on-error"))
lib, ffi = twin.lib, twin.ffi
i32 = [-(2**31), -(2**31) + 1, -65536, -1, 0, 1, 65536, 2**31 - 1]
i64 = [-(2**63), -(2**63) + 1, -(2**45), -1, 0, 1, 2**45, 2**63 - 1]
out = ffi.new("int32_t *")
for x in i32 + i64:
    lib.cq_mm_to_q16(x), lib.cq_cdeg_to_q16(x)
for bits in range(0, 2**32, 65521):
    lib.cq_float32_bits_to_q16(bits, out)
for bits in (0, 0x80000000, 0x7F7FFFFF, 0xFF7FFFFF, 0x00000001, 0x80000001):
    lib.cq_float32_bits_to_q16(bits, out)
rnd = random.Random(2)
comp = ffi.new("cq_ms5611_comp_t *")
for _ in range(20000):
    prom = [rnd.choice([0, 0xFFFF, rnd.getrandbits(16)]) for _ in range(8)]
    d1, d2 = (rnd.choice([0, 2**24 - 1, 2**32 - 1, rnd.getrandbits(32)]) for _ in range(2))
    lib.cq_ms5611_compensation_terms(prom, d1, d2, comp)
    lib.cq_ms5611_crc4(prom), lib.cq_ms5611_prom_valid(prom)
for p in (-(2**39), -(2**39) + 1, -1, 0, 2**39 - 1, 2**39):
    lib.cq_ms5611_isa_height_q16(p)
alt = ffi.new("cq_ms5611_altitude_t *")
for ground in (256000, 30720000):
    lib.cq_ms5611_altitude_init(alt, ground)
    for p in i32:
        lib.cq_ms5611_altitude_height_q16(alt, p)
m = ffi.new("cq_impact_t *")
lib.cq_impact_init(m, ffi.new("cq_impact_config_t *", [2**62, 10**6, 10**7]))
for r in (None, -(2**31), 2**31 - 1, 1):
    lib.cq_impact_set_range(m, r is not None, r or 0)
    for t in (-(2**62), 0, 2**62 - 1):
        for a in i32:
            lib.cq_impact_sample(m, t, a, a, a)
            lib.cq_impact_reconverging(m, t), lib.cq_impact_faults(m, t)
s, cfg = ffi.new("cq_sched_t *"), ffi.new("cq_sched_config_t *")
due = ffi.new("bool[5]")
for tick in (-(2**31), 0, 1, 10000, 2**31 - 1):
    lib.cq_sched_config(tick, [rnd.choice(i32) for _ in range(5)], cfg)
    lib.cq_sched_config(tick, [1, 1, 1, 1, 1], cfg)
assert lib.cq_sched_config(10000, [10000, 5000, 2000, 1, 625], cfg) == 0
assert lib.cq_sched_init(s, cfg) == 0 and s.cfg.cycle == 10000
for _ in range(20001):
    lib.cq_sched_tick(s, due)
lib.cq_sched_due(s, 2**64 - 1, due)
print("no trap")
"""


def test_no_undefined_behaviour_on_the_edges(c_twin):
    """A build with -fsanitize=undefined trapping on the first undefined operation runs the
    edges of every new function's domain (the same build test_c_twin.py's check uses)."""
    r = subprocess.run(
        [sys.executable, "-c", UB_SCRIPT], capture_output=True, text=True, check=False
    )
    assert (r.returncode, r.stdout.strip()) == (0, "no trap"), r.stderr[-2000:]
