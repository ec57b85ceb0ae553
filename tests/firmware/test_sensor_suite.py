"""The firmware on its buses: drivers, virtual chips and the estimators together."""

import math

from firmware_ref import fixed as fx
from firmware_ref.commander import Result
from firmware_ref.drivers.base import Health
from firmware_ref.firmware import Firmware
from firmware_ref.params import Params
from protocol.fleet import HEALTH_BITS
from sim_bridge.devices.rig import SensorRig
from sim_bridge.world.clock import SimClock
from sim_bridge.world.truth import ScriptedTruth

Q, F = fx.from_float, fx.to_float


def run(seconds, truth=None, params=None, rig_hook=None, seed=1):
    truth = truth or ScriptedTruth.survey()
    clock = SimClock()
    rig = SensorRig(truth, clock, seed=seed)
    if rig_hook:
        rig_hook(rig)
    decl = math.radians(truth.world.declination_deg)
    fw = Firmware(params or Params({"est.mag_declination": decl}), hal=rig.hal())
    trace = []
    for k in range(int(seconds * 1000)):
        now = k * 1000
        clock.set(now)
        rig.step(now)
        s = truth.sample(now)
        m = fw.sensors
        m.p, m.q, m.r = (Q(v) for v in s.rates)  # the IMU arrives over the FC link later
        m.ax, m.ay, m.az = (Q(v) for v in s.specific_force_body())
        m.battery_v, m.link_rx_us = Q(8.0), now
        fw.tick(now)
        if k % 100 == 0:
            trace.append((s, F(fw.state.pos_d), F(fw.state.pos_n), F(fw.attitude.yaw)))
    return fw, trace


def test_estimates_follow_the_truth_through_the_chips():
    fw, trace = run(20.0)
    d = fw.drivers
    assert (d.baro.health, d.compass.health, d.gnss.health) == (Health.OK,) * 3
    settled = [t for t in trace if t[0].t_us > 3_000_000]
    assert max(abs(z - s.pos[2]) for s, z, _, _ in settled) < 0.35
    assert (
        max(abs(math.remainder(yaw - s.attitude[2], 2 * math.pi)) for s, _, _, yaw in settled)
        < 0.05
    )
    # Horizontal position: within a metre even through the accelerations of the legs (the
    # scripted truth has no drag, so the accelerometer shows no tilt: GNSS carries it).
    assert max(abs(n - s.pos[0]) for s, _, n, _ in settled) < 1.0
    still = [t for t in settled if 5e6 < t[0].t_us < 6e6]
    assert all(abs(n - s.pos[0]) < 0.2 for s, _, n, _ in still)


def test_arming_waits_for_the_drivers():
    fw, _ = run(0.2)
    assert fw.drivers.faults() != 0
    fw.decide(200_000)
    assert fw.commander.arm() == Result.SENSOR_UNHEALTHY
    fw, _ = run(4.0)
    fw.decide(4_000_000)
    assert fw.drivers.faults() == 0 and fw.commander.arm().ok


def test_a_wrong_compass_is_a_mag_fault():
    def wrong_chip(rig):
        rig.compass.who_am_i = 0x11

    fw, _ = run(3.0, rig_hook=wrong_chip)
    assert fw.drivers.compass.health == Health.FAILED
    assert fw.state.health & HEALTH_BITS["MAG_FAULT"]
    assert not fw.state.health & HEALTH_BITS["BARO_FAULT"]
    assert fw.commander.arm() == Result.SENSOR_UNHEALTHY


def test_same_seed_same_driver_outputs():
    a, _ = run(3.0, seed=5)
    b, _ = run(3.0, seed=5)
    c, _ = run(3.0, seed=6)
    assert a.drivers.snapshot() == b.drivers.snapshot()
    assert a.drivers.snapshot() != c.drivers.snapshot()


def test_the_rig_delays_are_thesis_table_4_1_and_the_filter_expects_them():
    rig = SensorRig(ScriptedTruth.hover(1.0), SimClock())
    assert rig.receiver.delay_us == 100_000 == Params()["est.gnss_delay_ms"] * 1000
    assert rig.baro.delay_us == 10_000
