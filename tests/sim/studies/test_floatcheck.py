"""No float in the firmware's tick: whole byte-level flights (virtual chips, the virtual F411
over MSP and over MAVLink, the NEO-M8 in UBX and in NMEA fallback, fleet radio commands from
a ground station on the simulated air) with every ``Firmware.tick`` run under
``sim_bridge.studies.floatcheck.FloatTrace``; and the tracer's own check that it sees floats
where they are."""

from __future__ import annotations

import pytest

from firmware_ref import fixed as fx
from firmware_ref.estimation import MadgwickAHRS
from firmware_ref.params import Params
from protocol import fleet as fp
from sim_bridge.runs import scripted
from sim_bridge.studies.floatcheck import FloatTrace

SECONDS = 21


def fly(fc_protocol: str, nmea_only: bool, trace: FloatTrace):
    """One scripted flight with every firmware tick traced; (drone, ground, top altitude)."""
    f = scripted.fly(SECONDS, fc_protocol, nmea_only,
                     wrap_tick=lambda tick: lambda now: trace.run(tick, now))  # fmt: skip
    return f.drone, f.ground, f.top_m


@pytest.mark.parametrize(
    ("fc_protocol", "nmea_only"), [("msp", False), ("mavlink", False), ("msp", True)]
)
def test_a_whole_flight_makes_no_float_in_the_tick(fc_protocol, nmea_only):
    trace = FloatTrace()
    d, gs, top = fly(fc_protocol, nmea_only, trace)
    # the flight went through what the tick has to do
    assert list(gs.acks.values()) == [fp.ACCEPTED] * len(scripted.DEFAULT_SCRIPT)
    assert top > 1.2 and -d.plant.position()[2] < 0.2  # up to 1.5 m, and landed
    fw = d.firmware
    gnss = fw.drivers.gnss
    assert gnss.home is not None and fw.drivers.baro.ground_pa_q8 is not None
    if nmea_only:
        assert gnss.stats["fallback"] == 1 and gnss.stats["nmea_fixes"] > 10
    else:
        assert gnss.stats["nav_pvt"] > 100
    if fc_protocol == "msp":
        assert fw.fc_link.rates is not None  # the stick curves were built from MSP_RC_TUNING
    else:
        assert fw.fc_link.stats["messages"] > 1000 and fw.fc_link.stats["bad_values"] == 0
    assert trace.findings == {}, "\n".join(trace.report())


def test_the_tracer_sees_floats_where_they_are():
    trace = FloatTrace()
    trace.run(fx.from_float, 1.5)  # a float argument, a float constant, math.floor
    report = "\n".join(trace.report())
    assert "firmware_ref/fixed.py" in report and "local x" in report
    assert "float constant 0.5" in report and "call math.floor" in report
    trace = FloatTrace()
    ahrs = MadgwickAHRS(Params(), 2000)  # float32 by design (appendix D.2)
    trace.run(ahrs.update, 0, 0, 0, 0, 0, -fx.ONE * 9)
    assert any("numpy" in what or "float32" in repr(v) for (_, what), (_, v) in
               trace.findings.items())  # fmt: skip
    allowed = FloatTrace(allow=["firmware_ref.fixed:from_float"])
    allowed.run(fx.from_float, 1.5)
    assert allowed.findings == {}
    quiet = FloatTrace()
    assert quiet.run(fx.mul, 3 * fx.ONE, fx.ONE // 2) == 98304 and quiet.findings == {}
