"""``corequad-sim sil --firmware c``: the C twin's tick (firmware_ref/c/firmware.c) flies the
SIL with the Python drivers, FC link and radio around it, and its ``firmware_digest`` (every
tick's FC command) equals the Python run's on the same scenario; a wrong C twin is named by
its first differing tick and output."""

from __future__ import annotations

import pytest

from sim_bridge.logs import digest
from sim_bridge.runs import sil
from sim_bridge.twin import ctwin
from sim_bridge.twin.cfirmware import CFirmware

OUTPUTS = ("armed", "mode", "throttle", "roll", "pitch", "yaw")


def _run(monkeypatch, firmware, **options):
    """A SIL run (the CLI's defaults: chips, the virtual F411 over MSP); (metrics, the FC
    command of every tick)."""
    rows = []
    add = digest.OutputDigest.add

    def record(self, cmd):
        rows.append(cmd.as_tuple())
        return add(self, cmd)

    with monkeypatch.context() as m:
        m.setattr(digest.OutputDigest, "add", record)
        result = sil.run(sil.SilConfig(sensors="chips", fc="virtual", firmware=firmware, **options))
    return result.metrics, rows


def first_difference(a, b):
    """(tick, output, python, c) of the first differing FC command, or None."""
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        for name, u, v in zip(OUTPUTS, x, y, strict=True):
            if u != v:
                return k, name, u, v
    return None


@pytest.mark.parametrize(
    ("scenario", "duration", "options"),
    [
        ("hover", 8.0, {}),
        ("square", 21.0, {}),  # the mission starts at 15 s
        ("demo", 14.0, {}),  # the mission starts at 8 s
        ("wall", None, {"speed": 6.0}),  # the whole run: the run-up, the impact, the recall
    ],
)
def test_c_firmware_digest_equals_python(c_twin, monkeypatch, scenario, duration, options):
    py, py_rows = _run(monkeypatch, "python", scenario=scenario, duration_s=duration, **options)
    c, c_rows = _run(monkeypatch, "c", scenario=scenario, duration_s=duration, **options)
    assert first_difference(py_rows, c_rows) is None
    assert c["firmware_digest"] == py["firmware_digest"]
    assert py["airborne"] and c["airborne"]
    assert max(r[2] for r in c_rows) > 0
    if scenario == "wall":
        assert c["contacts"] == py["contacts"] >= 1


def test_a_wrong_c_twin_is_named_by_its_first_tick_and_output(c_twin, monkeypatch):
    py, py_rows = _run(monkeypatch, "python", scenario="hover", duration_s=3.0)
    real = ctwin._firmware_fields

    def wrong(fw):
        fields = real(fw)
        fields["alt_ctl"]["hover"] += 1  # one Q16 step of hover throttle
        return fields

    monkeypatch.setattr(ctwin, "_firmware_fields", wrong)
    c, c_rows = _run(monkeypatch, "c", scenario="hover", duration_s=3.0)
    assert c["firmware_digest"] != py["firmware_digest"]
    tick, output, want, got = first_difference(py_rows, c_rows)
    assert (output, got) == ("throttle", want + 1)
    assert 1000 < tick < 3000  # the first link tick with the motors on, after the take-off


def test_c_firmware_has_the_interface_the_sil_and_radio_use(c_twin):
    from firmware_ref.firmware import Firmware

    fws = [Firmware(), CFirmware(twin=c_twin)]
    answers = [[], []]
    for k in range(3000):
        for fw, out in zip(fws, answers, strict=True):
            c = fw.commander
            if k == 100:
                out += [c.takeoff(2.0), c.arm()]
            if k == 200:
                out += [c.arm(), c.takeoff(2.0), c.start_mission("square"), c.land()]
            if k == 2500:
                out += [c.upload_mission([(1.0, 0.0, -2.0), (1.0, 1.0, -2.0)], 0.5), c.goto(
                    0.0, 1.0, -2.0, 0.5, 1.0)]  # fmt: skip
            m = fw.sensors
            m.link_rx_us, m.battery_v, m.gnss_ok = k * 1000, 8 << 16, 1
            m.gnss_new = m.gnss_new or k % 100 == 0
            fw.tick(k * 1000)
    py, cf = fws
    assert answers[0] == answers[1]
    # NOT_ARMED, ACCEPTED, ALREADY_IN_MODE, take-off, mission, land, upload: ACCEPTED;
    # the GOTO while landing: NOT_FLYING
    assert [int(a) for a in answers[1]] == [2, 0, 1, 0, 0, 0, 0, 9]
    assert cf.scheduler.ticks == 3000
    assert cf.command.as_tuple() == py.command.as_tuple()
    assert cf.commander.mode == py.commander.mode
    for name in ("faults", "detail", "mission_count", "mission_index", "mission_progress"):
        assert getattr(cf.commander, name) == getattr(py.commander, name), name
    assert cf.commander.mission_count == 2
    for name in ("pos_n", "pos_d", "vel_d", "health", "thrust"):
        assert getattr(cf.state, name) == getattr(py.state, name), name
    assert (cf.attitude.roll, cf.attitude.yaw) == (py.attitude.roll, py.attitude.yaw)
    assert cf.setpoint.pos_d == py.setpoint.pos_d
