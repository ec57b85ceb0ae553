"""The closed-loop impact against the stiff variable-step solver (issue 14 §4): RK4 at 1 kHz
with substeps agrees with Radau per tick to 1 % in CoR, peak force and contact duration, for
the calibrated set and table 4.6's D = 8, and with the housing touching."""

import pytest

from sim_bridge.studies.stiff import closed_loop_impact


@pytest.mark.parametrize("contact_set", ["calibrated", "thesis"])
@pytest.mark.parametrize("speed", [2.0, 4.5])
def test_rk4_agrees_with_radau_in_the_closed_loop_impact(contact_set, speed):
    rk4 = closed_loop_impact(speed, contact_set, "rk4")
    radau = closed_loop_impact(speed, contact_set, "radau")
    assert rk4.impact_speed_mps == pytest.approx(speed, rel=0.02)  # it flew in level
    assert rk4.cor == pytest.approx(radau.cor, rel=0.01)
    assert rk4.peak_force_n == pytest.approx(radau.peak_force_n, rel=0.01)
    assert rk4.duration_s == pytest.approx(radau.duration_s, rel=0.01)
    assert 0.1 < rk4.cor < 0.8 and 0.02 < rk4.duration_s < 0.1
    if contact_set == "calibrated" and speed > 4:
        assert rk4.max_penetration_m > 0.04  # past the bumper's radius: the housing touched


@pytest.mark.parametrize("contact_set", ["calibrated", "thesis"])
def test_rk4_agrees_with_radau_when_the_contact_points_stick_on_the_wall(contact_set):
    # nose 4° down, as the SIL's approach: the thrust's vertical share holds the bumpers
    # against the wall and the smoothed friction sticks. Counting only the normal force's
    # rate in the substeps put the peak force 3.4 % (thesis set) and 2.8 % (calibrated)
    # above Radau's.
    rk4 = closed_loop_impact(4.5, contact_set, "rk4", pitch_deg=-4.0)
    radau = closed_loop_impact(4.5, contact_set, "radau", pitch_deg=-4.0)
    assert rk4.peak_force_n == pytest.approx(radau.peak_force_n, rel=1e-3)
    assert rk4.cor == pytest.approx(radau.cor, rel=1e-3)
    assert rk4.duration_s == pytest.approx(radau.duration_s, rel=1e-3)


def test_the_integrator_is_checked():
    with pytest.raises(ValueError, match="integrator"):
        closed_loop_impact(2.0, integrator="euler")
