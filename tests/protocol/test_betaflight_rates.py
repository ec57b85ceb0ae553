"""Betaflight's stick curves (``fc/rc.c``) against figures Betaflight itself gives, their
MSP_RC_TUNING form against stock SITL's bytes, and the firmware's inverse of them."""

import math
from types import SimpleNamespace

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref.params import Params
from firmware_ref.sticks import POINTS, POINTS_PER_TICK, StickCurve, Sticks, rate_curve_q16
from protocol import msp
from protocol.betaflight_rates import (
    DEFAULT_RATES,
    RATES_SETTING_LIMITS,
    RATES_TYPE_ACTUAL,
    RATES_TYPE_BETAFLIGHT,
    RATES_TYPE_KISS,
    RATES_TYPE_QUICK,
    RATES_TYPE_RACEFLIGHT,
    AxisRates,
    angle_fraction,
    angle_from_setpoint,
    rates_from_rc_tuning,
    rc_tuning_fields,
)

# MSP_RC_TUNING's payload from stock Betaflight SITL (master 301d01a, API 1.49, defaults)
SITL_RC_TUNING = bytes.fromhex("07004343430032000000000707000064ce07ce07ce070332")


def test_stock_sitls_rate_profile_decodes_to_betaflights_defaults_and_back():
    fields = msp.decode_payload(msp.MSP_RC_TUNING, SITL_RC_TUNING, msp.DIR_REPLY)
    assert rates_from_rc_tuning(fields) == (DEFAULT_RATES,) * 3
    assert fields["ratesType"] == RATES_TYPE_ACTUAL and fields["rateLimitYaw"] == 1998
    encoded = msp.encode_payload(msp.MSP_RC_TUNING, **rc_tuning_fields(*(DEFAULT_RATES,) * 3))
    assert encoded == SITL_RC_TUNING


def test_an_older_rc_tuning_without_rates_type_or_limits_means_betaflight_rates():
    fields = msp.decode_payload(msp.MSP_RC_TUNING, SITL_RC_TUNING[:14], msp.DIR_REPLY)
    roll, _pitch, _yaw = rates_from_rc_tuning(fields)
    assert roll.rates_type == RATES_TYPE_BETAFLIGHT and roll.rate_limit == 1998


@pytest.mark.parametrize(
    ("rates", "full_stick_dps"),
    [
        (DEFAULT_RATES, 670.0),  # ACTUAL: the max rate is the setting · 10
        (AxisRates(RATES_TYPE_ACTUAL, 20, 80, 50), 800.0),
        (AxisRates(RATES_TYPE_QUICK, 100, 67, 0), 670.0),  # QUICK too (superfactor by design)
        (AxisRates(RATES_TYPE_QUICK, 100, 67, 40), 670.0),
        (AxisRates(RATES_TYPE_BETAFLIGHT, 100, 70, 0), 200 / 0.3),  # 4.1's 1.00/0.70: 667 °/s
        (AxisRates(RATES_TYPE_BETAFLIGHT, 210, 0, 0), 200 * (2.1 + 14.54 * 0.1)),  # > 2.0
        (AxisRates(RATES_TYPE_RACEFLIGHT, 37, 80, 0), 370 * 1.8),
        (AxisRates(RATES_TYPE_KISS, 100, 70, 0), 2000 * 0.1 / 0.3),
    ],
)
def test_full_stick_rates_are_betaflights(rates, full_stick_dps):
    assert rates.max_rate == pytest.approx(full_stick_dps)
    assert rates.setpoint(1.0) == pytest.approx(full_stick_dps)
    assert rates.setpoint(-1.0) == pytest.approx(-full_stick_dps)


def test_the_default_curve_near_the_centre_is_the_centre_sensitivity():
    assert DEFAULT_RATES.setpoint(0.01) == pytest.approx(70 * 0.01 + 600 * 1e-4)
    assert DEFAULT_RATES.setpoint(0.5) == pytest.approx(35 + 150)


def test_rate_limit_clamps_the_setpoint_but_not_the_full_stick_rate():
    r = AxisRates(RATES_TYPE_ACTUAL, 7, 67, 0, rate_limit=400)
    assert r.setpoint(1.0) == 400 and r.max_rate == pytest.approx(670)
    assert angle_fraction(r, 1.0, True) == pytest.approx(400 / 670)  # angle short of the limit


def test_the_angle_follows_the_curve_from_45():
    assert not angle_from_setpoint((1, 45)) and angle_from_setpoint((1, 46))
    assert not angle_from_setpoint(None)
    assert angle_fraction(DEFAULT_RATES, 0.1, False) == pytest.approx(0.1)
    assert angle_fraction(DEFAULT_RATES, 0.1, True) == pytest.approx(13 / 670)  # 1.9 %


@pytest.mark.parametrize(
    "bad",
    [
        {"rates_type": 5},
        {"rates_type": RATES_TYPE_ACTUAL, "rc_rate": 201},
        {"rates_type": RATES_TYPE_KISS, "rate": 100},
        {"rate_limit": 2000},
        {"rates_type": RATES_TYPE_QUICK, "rc_rate": 0},
    ],
)
def test_settings_betaflight_would_not_take_are_refused(bad):
    with pytest.raises(ValueError):
        AxisRates(**bad)


@st.composite
def axis_rates(draw):
    kind = draw(st.sampled_from([RATES_TYPE_BETAFLIGHT, RATES_TYPE_RACEFLIGHT, RATES_TYPE_KISS,
                                 RATES_TYPE_ACTUAL, RATES_TYPE_QUICK]))  # fmt: skip
    rc_max, rate_max, _expo_max = RATES_SETTING_LIMITS[kind]
    # curves a pilot flies: a super factor of at most 5 at full stick (Betaflight and KISS
    # super rate ≤ 0.80, QUICK max rate ≤ 5 × its centre rate), not the pole Betaflight clamps
    rate_hi = {RATES_TYPE_BETAFLIGHT: 80, RATES_TYPE_KISS: 80}.get(kind, rate_max)
    r = AxisRates(
        kind,
        rc_rate=draw(st.integers(5, rc_max)),
        rate=draw(st.integers(0, rate_hi)),
        expo=draw(st.integers(0, 100 if kind != RATES_TYPE_RACEFLIGHT else 90)),
        rate_limit=draw(st.integers(200, 1998)),
    )
    assume(kind != RATES_TYPE_QUICK or r.rate * 10 <= 5 * 2 * r.rc_rate)
    return r


@given(axis_rates(), st.floats(-1.0, 1.0), st.booleans())
def test_the_firmwares_inverse_gives_back_the_output_asked_for(rates, x, from_setpoint):
    """Ask the inverse for the output at x; the curve at the answer is that output within
    0.3 % of full scale (a few tenths of a µs of stick where the curve is steep)."""
    curve = StickCurve.angle(rates, from_setpoint)
    want = angle_fraction(rates, x, from_setpoint)
    got = curve.invert(fx.from_float(want))
    assert -fx.ONE <= got <= fx.ONE
    assert angle_fraction(rates, got / fx.ONE, from_setpoint) == pytest.approx(want, abs=3e-3)


@given(axis_rates(), st.floats(-1.0, 1.0))
def test_the_yaw_inverse_gives_back_the_rate_asked_for(rates, x):
    curve = StickCurve.rate(rates)
    want = rates.setpoint(x) / rates.max_rate
    got = curve.invert(fx.from_float(want))
    assert rates.setpoint(got / fx.ONE) / rates.max_rate == pytest.approx(want, abs=3e-3)


def test_beyond_the_curves_reach_the_inverse_stops_where_the_curve_does():
    r = AxisRates(RATES_TYPE_ACTUAL, 7, 67, 0, rate_limit=400)
    curve = StickCurve.rate(r)
    x_limit = (-70 + math.sqrt(70**2 + 4 * 600 * 400)) / 1200  # where 70x + 600x² = 400
    x = curve.invert(fx.ONE) / fx.ONE  # full rate asked: only 400 of 670 °/s exist
    assert x == pytest.approx(x_limit, abs=1e-4) and r.setpoint(x) == pytest.approx(400, abs=0.1)
    assert StickCurve.linear().invert(-fx.ONE // 4) == -fx.ONE // 4


@given(axis_rates(), st.integers(-fx.ONE, fx.ONE))
def test_the_firmwares_integer_curve_follows_betaflights_float_one(rates, x):
    """rate_curve_q16 (integer arithmetic, in the tick) against applyRates in floats: within
    0.1 % (+0.02 °/s) anywhere, and the stick table it builds within 5e-4 of full stick."""
    exact = rates.curve(x / fx.ONE)
    assert rate_curve_q16(rates, x) / fx.ONE == pytest.approx(exact, rel=1e-3, abs=0.02)
    full = rates.max_rate
    if full > 0:
        table = StickCurve.rate(rates).table
        i = abs(x) * POINTS // fx.ONE
        running = max(rates.curve(k / POINTS) for k in range(i + 1)) / full
        assert table[i] / fx.ONE == pytest.approx(running, abs=5e-4)


def test_the_default_curve_in_integers():
    r = AxisRates()  # ACTUAL 70 °/s centre, 670 °/s full stick
    assert rate_curve_q16(r, fx.ONE) == 670 << 16
    assert rate_curve_q16(r, fx.ONE // 2) == (35 << 16) + 600 * (fx.ONE // 4)  # 70x + 600x²


def test_the_fcs_curves_are_built_a_few_points_a_tick_and_then_flown():
    """MSP_RC_TUNING arrives in a tick: the 3 × 129 curve points are spread over the next
    ticks (bounded work), the old curves flying until the new ones are whole."""
    sticks = Sticks(Params())
    r = AxisRates(RATES_TYPE_ACTUAL, 7, 67, 0)
    cmd = SimpleNamespace(roll=fx.ONE // 4, pitch=0, yaw=0, throttle=fx.ONE // 2)
    before = sticks.encode(cmd, True, 0)
    sticks.set_fc((r, r, r), angle_from_setpoint=True)
    ticks = 0
    while sticks.building:
        assert sticks.encode(cmd, True, 0) == before  # the old curves until the new are whole
        sticks.step()
        ticks += 1
    assert ticks == -(-3 * (POINTS + 1) // POINTS_PER_TICK)  # 13
    whole = Sticks(Params())
    whole.set_fc((r, r, r), angle_from_setpoint=True)
    whole.settle()
    assert sticks.encode(cmd, True, 0) == whole.encode(cmd, True, 0) != before
    assert sticks._roll.table == StickCurve.rate(r).table
