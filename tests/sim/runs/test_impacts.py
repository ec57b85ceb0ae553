"""An estimate that survives impacts (issue 15 §3), flown byte for byte as a user runs
``corequad-sim sil`` (virtual chips, the virtual F411 over MSP): a drop with the motors cut,
an ABORT from 3 m, the demo's landing and a 5 m/s wall impact. One second after the
touchdown (or the impact) the altitude estimate is within 0.3 m of the truth; a drone
stuck on the ground stops commanding throttle; the reset is a health event."""

from __future__ import annotations

import pytest

from firmware_ref.commander import Mode
from sim_bridge.runs.sil import SilConfig, run

BYTE_LEVEL = {"sensors": "chips", "fc": "virtual"}


@pytest.fixture(scope="module")
def flights():
    cases = {
        "freefall": SilConfig(scenario="freefall", **BYTE_LEVEL),
        "abort": SilConfig(scenario="abort", **BYTE_LEVEL),
        "demo": SilConfig(scenario="demo", **BYTE_LEVEL),
        "wall_5": SilConfig(scenario="wall", speed=5.0, **BYTE_LEVEL),
    }
    return {name: run(config) for name, config in cases.items()}


@pytest.mark.parametrize("name", ["freefall", "abort", "demo"])
def test_the_estimate_is_back_on_the_ground_one_second_after_touchdown(flights, name):
    r = flights[name]
    m = r.metrics
    assert m["touchdown_s"] is not None and not m["crashed"]
    assert m["estimate_error_after_touchdown_m"] <= 0.3, m
    # and it stops flying: LANDED or DISARMED, no throttle commanded at the end
    assert r.series["mode"][-1] in (int(Mode.LANDED), int(Mode.DISARMED))
    assert r.series["throttle"][-1] == 0.0


@pytest.mark.parametrize("name", ["freefall", "abort"])
def test_a_hard_touchdown_is_an_impact_and_an_estimator_reset(flights, name):
    events = flights[name].metrics["health_events"]
    td = flights[name].metrics["touchdown_s"]
    times = {e.split()[1]: float(e.split()[0]) for e in events}
    assert {"IMPACT_DETECTED", "ESTIMATOR_RESET"} <= set(times)
    assert all(abs(t - td) < 0.3 for t in times.values())  # at the touchdown (10 Hz health)


def test_the_drop_with_dead_motors_is_detected_as_grounded_within_two_seconds(flights):
    r = flights["freefall"]
    s, td = r.series, r.metrics["touchdown_s"]
    after = s["t"] >= td + 2.0
    assert (s["mode"][after] == int(Mode.LANDED)).all() or (
        s["mode"][after] == int(Mode.DISARMED)
    ).any()
    assert (s["throttle"][after] == 0.0).all()


def test_a_5_mps_wall_impact_keeps_the_estimate_and_the_flight(flights):
    m = flights["wall_5"].metrics
    assert m["impact_speed_mps"] == pytest.approx(5.0, rel=0.05)
    assert m["estimate_error_after_impact_m"] <= 0.3 and m["control_kept"], m
