"""The C twin of the tick's remaining parts, bit-exact against the Python reference: the
altitude filter's stop and boosted gains, and the Q16 outputs of saturated states.
Hypothesis compares C and Python on random and edge inputs.
"""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref.estimation import AltitudeFilter, PositionAxis
from firmware_ref.params import Params
from sim_bridge.studies import ctwin

Q = fx.from_float
MS = 1000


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
