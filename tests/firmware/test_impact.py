"""firmware_ref.impact: which samples are impacts, the windows the estimators follow, the
health bits; and the altitude filter's part (velocity stopped, the barometer's gains
raised)."""

from __future__ import annotations

import pytest

from firmware_ref import fixed as fx
from firmware_ref.estimation import AltitudeFilter
from firmware_ref.firmware import Firmware
from firmware_ref.impact import ESTIMATOR_RESET, IMPACT_DETECTED, ImpactMonitor
from firmware_ref.params import Params

Q = fx.from_float
G = Q(9.81)
P = Params()
MS = 1000


def test_thrust_is_not_an_impact_and_4_g_is():
    m = ImpactMonitor(P)
    assert not m.sample(0, 0, 0, -3 * G)  # full thrust, 3.3 g at most
    assert not m.sample(1000, Q(20.0), Q(20.0), -Q(25.0))  # |f| = 37.7 m/s²
    assert m.sample(2000, Q(20.0), Q(20.0), -Q(28.0))  # |f| = 39.8 m/s²
    assert m.impacts == 1 and m.began() and not m.began()


def test_a_clipped_axis_is_an_impact_once_the_range_is_known():
    m = ImpactMonitor(P)
    full = fx.muldiv(32767, G, 2048)  # ±16 g: an MPU6000 at 2048 LSB/g
    m = ImpactMonitor(Params({"est.impact_acc": 400.0}))
    assert not m.sample(0, 0, 0, -full)  # range unknown: only the magnitude counts
    m.set_range(full)
    assert m.sample(1000, 0, 0, -full) and m.sample(2000, full, 0, 0)
    assert not m.sample(3000, 0, 0, -full + 1)


def test_windows_and_health_bits():
    m = ImpactMonitor(P)
    hold, reconverge = P["est.impact_hold_ms"] * MS, P["est.impact_reconverge_ms"] * MS
    assert m.faults(0) == 0 and not m.reconverging(0)
    t0 = 10_000_000
    for k in range(30):  # a 30 ms impact: one impact, the windows from its last sample
        m.sample(t0 + k * MS, 0, 0, -50 * G)
    last = t0 + 29 * MS
    assert m.impacts == 1
    assert m.faults(last + hold) == IMPACT_DETECTED | ESTIMATOR_RESET
    assert m.faults(last + hold + 1) == ESTIMATOR_RESET and m.reconverging(last + reconverge)
    assert m.faults(last + reconverge + 1) == 0 and not m.reconverging(last + reconverge + 1)
    m.sample(last + hold + 1, 0, 0, -50 * G)  # after the hold: a second impact
    assert m.impacts == 2


def test_the_altitude_filter_stops_and_follows_the_barometer_faster():
    dt = 10 * MS
    fast, slow = AltitudeFilter(P, dt), AltitudeFilter(P, dt)
    for f in (fast, slow):
        f.update(0, 0)  # initialised on the ground
        for _ in range(50):
            f.update(Q(5.0))  # a wrong acceleration: 2.5 m/s down, 0.6 m below
        f.stop()
        assert f.vz == 0
    # the barometer says 0 from now on (50 Hz), the accelerometer says nothing (0)
    for k in range(100):  # 1 s
        fast.update(0, 0 if k % 2 == 0 else None, boost=True)
        slow.update(0, 0 if k % 2 == 0 else None)
    assert abs(fast.z) * 10 < abs(slow.z) and abs(fast.z) < Q(0.01)


def test_the_firmware_zeroes_the_climb_rate_at_an_impact_and_ignores_the_spike():
    fw = Firmware(P)
    fw.sensors.battery_v = Q(8.0)
    m = fw.sensors
    for k in range(2000):  # at rest, 2 s: the baro sets z
        m.baro_z, m.baro_new = 0, k % 20 == 0
        fw.tick(k * MS)
    fw.altitude._v32 = Q(7.0) << 16  # falling at 7 m/s, as far as the filter knows
    m.az = -60 * G  # the impact: 60 g for 20 ms
    for k in range(2000, 2020):
        fw.tick(k * MS)
    m.az = -G
    for k in range(2020, 2100):
        fw.tick(k * MS)
    assert fw.impact.impacts == 1 and abs(fw.state.vel_d) < Q(0.05)
    assert fw.state.health & ESTIMATOR_RESET
    assert abs(fw.state.pos_d) < Q(0.1)


@pytest.mark.parametrize("az", [-G, -2 * G, 0])
def test_ordinary_flight_is_not_an_impact(az):
    fw = Firmware(P)
    fw.sensors.az = az
    for k in range(500):
        fw.tick(k * MS)
    assert fw.impact.impacts == 0
