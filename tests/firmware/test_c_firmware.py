"""The C twin of the whole 1 kHz tick (firmware_ref/c/firmware.c) against Firmware.tick, tick
by tick: the FC command and the state the commander sees, on flights that reach the Madgwick
estimator, the barometer's GNSS fallback and an impact's estimator reset."""

from __future__ import annotations

import random

import pytest

from firmware_ref import fixed as fx
from firmware_ref.firmware import BARO_FAULT, Firmware
from firmware_ref.impact import ESTIMATOR_RESET, IMPACT_DETECTED
from firmware_ref.params import Params
from sim_bridge.studies import ctwin

Q = fx.from_float
OUTPUTS = ("armed", "mode", "throttle", "roll", "pitch", "yaw")
STATE = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "yaw", "health", "thrust")
COMMANDS = {  # tick: (the Python call, the vectors' text the C twin replays)
    200: (lambda c: c.arm(), "arm()"),
    300: (lambda c: c.takeoff(2.0), "takeoff(2.0)"),
    5000: (lambda c: c.goto(5.0, 0.0, -2.0), "goto(5.0, 0.0, -2.0)"),
}


def fly(c_twin, params=None, n=8000, health_from=None, spike=None, seed=7):
    """The `tick` vectors' flight (take-off, GOTO), in Python and C side by side; returns
    (first difference as (tick, output, python, c) or None, the rows of Python's outputs
    and states)."""
    ffi, lib = c_twin.ffi, c_twin.lib
    fw = Firmware(Params(params or {}))
    c = ctwin.new_firmware(c_twin, fw)
    s, m, out = fw.sensors, ffi.new("cq_sensors_t *"), ffi.new("cq_fc_command_t *")
    m.az, m.mag, m.link_rx_us = s.az, list(s.mag), s.link_rx_us
    rnd, g = random.Random(seed), fw.params["vehicle.gravity"]
    rows = []
    for k in range(n):
        t = k / 1000
        z = -2.0 * min(1.0, max(0.0, t - 0.5) / 4)
        north = 0.0 if t < 5 else 1.0 * (t - 5)
        if k in COMMANDS:
            call, text = COMMANDS[k]
            want = call(fw.commander)
            assert ctwin.command_q16(c_twin, ffi.addressof(c, "commander"), text) == int(want)
        imu = [Q(rnd.gauss(0, 2.5e-3)) for _ in range(3)]
        imu += [Q(rnd.gauss(0, 0.05)), Q(rnd.gauss(0, 0.05)), Q(-g + rnd.gauss(0, 0.05))]
        if spike is not None and spike <= k < spike + 12:  # a wall strike: 60 g for 12 ms
            imu[3], imu[5] = Q(-60 * g), Q(-20 * g)
        s.p, s.q, s.r, s.ax, s.ay, s.az = imu
        m.p, m.q, m.r, m.ax, m.ay, m.az = imu
        if k % 10 == 0:
            s.mag = mag = (Q(20.0 + rnd.gauss(0, 0.2)), Q(rnd.gauss(0, 0.2)), Q(45.0))
            m.mag, s.mag_new, m.mag_new = list(mag), True, True
        if k % 20 == 0:
            s.baro_z = m.baro_z = Q(z + rnd.gauss(0, 0.15))
            s.baro_new = m.baro_new = True
        if k % 100 == 0:
            gnss = (Q(north + rnd.gauss(0, 0.15)), Q(rnd.gauss(0, 0.15)), Q(z),
                    Q(1.0 if t >= 5 else 0.0), 0, 0, 1)  # fmt: skip
            (s.gnss_n, s.gnss_e, s.gnss_d, s.gnss_vn, s.gnss_ve, s.gnss_vd, s.gnss_ok) = gnss
            (m.gnss_n, m.gnss_e, m.gnss_d, m.gnss_vn, m.gnss_ve, m.gnss_vd, m.gnss_ok) = gnss
            s.gnss_new = m.gnss_new = True
        s.battery_v = m.battery_v = Q(8.0)
        s.link_rx_us = m.link_rx_us = k * 1000
        s.health = m.health = BARO_FAULT if health_from is not None and k >= health_from else 0
        py = fw.tick(k * 1000).as_tuple()
        lib.cq_firmware_tick(c, k * 1000, m, out)
        st = [getattr(fw.state, name) for name in STATE]
        mine = [getattr(out, name) for name in OUTPUTS] + [getattr(c.state, n) for n in STATE]
        rows.append((py, st))
        for name, want, have in zip(OUTPUTS + STATE, [*py, *st], mine, strict=True):
            if want != have:
                return (k, name, want, have), rows
    return None, rows


def test_madgwick_flight_c_equals_python_tick_by_tick(c_twin):
    diff, rows = fly(c_twin, {"est.attitude_filter": 1})
    assert diff is None, f"first difference at tick {diff[0]}, output {diff[1]}: {diff[2:]}"
    modes = {py[1] for py, _ in rows}
    assert {2, 3, 4} <= modes  # take-off, hold, GOTO
    assert max(py[2] for py, _ in rows) > Q(0.3)  # it flew: throttle above 30 %
    assert max(abs(py[4]) for py, _ in rows) > 0  # the GOTO tilted it


def test_baro_fault_mid_flight_c_equals_python_tick_by_tick(c_twin):
    diff, rows = fly(c_twin, health_from=3000)
    assert diff is None, f"first difference at tick {diff[0]}, output {diff[1]}: {diff[2:]}"
    assert rows[2999][1][7] == 0 and rows[3200][1][7] & BARO_FAULT
    assert 7 in {py[1] for py, _ in rows[3000:]}  # the sensor failsafe


def test_impact_flight_c_equals_python_tick_by_tick(c_twin):
    diff, rows = fly(c_twin, spike=4000)
    assert diff is None, f"first difference at tick {diff[0]}, output {diff[1]}: {diff[2:]}"
    health = [st[7] for _, st in rows]
    assert not any(h & (IMPACT_DETECTED | ESTIMATOR_RESET) for h in health[:4000])
    assert any(h & IMPACT_DETECTED for h in health[4000:])
    assert any(h & ESTIMATOR_RESET for h in health[4000:])


def test_a_wrong_c_config_is_named_by_its_first_tick_and_output(c_twin, monkeypatch):
    real = ctwin._firmware_fields

    def wrong(fw):
        fields = real(fw)
        fields["alt_ctl"]["hover"] += 1
        return fields

    monkeypatch.setattr(ctwin, "_firmware_fields", wrong)
    diff, _ = fly(c_twin, n=2000)
    assert diff is not None
    tick, name, want, have = diff
    assert (name, have) == ("throttle", want + 1)
    assert 300 <= tick < 400  # the first link tick after the take-off's first control


@pytest.mark.parametrize("kind", [2, -1])
def test_an_unknown_attitude_estimator_is_refused(c_twin, kind):
    fw = Firmware()
    fw.params._values["est.attitude_filter"] = kind  # past the parameter check
    with pytest.raises(ValueError, match=r"est\.attitude_filter"):
        ctwin.new_firmware(c_twin, fw)
