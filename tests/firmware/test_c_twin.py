"""The C twin of the flight logic (firmware_ref/c): bit-exact against the Python reference.

The golden vectors of ``corequad-sim vectors`` are written and replayed through the cffi
build, every family (``tick`` too: the whole 1 kHz tick of ``firmware.c``); then the C and
Python implementations are compared directly on random and extreme inputs (hypothesis for
the mixer and the fixed-point core), and the sources are compiled for a 32-bit target,
freestanding, and without a float unit where the reference has no float.
"""

from __future__ import annotations

import json
import math
import platform
import random
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref import estimation as est
from firmware_ref import fixed as fx
from firmware_ref.control import (
    AltitudeController,
    AttitudeController,
    PositionController,
    RateController,
)
from firmware_ref.mixer import mix
from firmware_ref.params import Params
from sim_bridge import cli
from sim_bridge.studies import ctwin
from sim_bridge.studies.vectors import ALGORITHMS, write_vectors

I32 = st.integers(fx.INT32_MIN, fx.INT32_MAX)
Q = fx.from_float
F32 = np.float32


@pytest.fixture(scope="module")
def vectors(tmp_path_factory):
    """The golden files as ``corequad-sim vectors`` writes them (default steps and seed)."""
    out = tmp_path_factory.mktemp("vectors")
    write_vectors(out)
    return out


# -- the golden vectors ---------------------------------------------------------------------


def test_every_family_is_replayed_the_tick_too():
    assert set(ctwin.FAMILIES) == set(ALGORITHMS)


@pytest.mark.parametrize("family", sorted(ctwin.FAMILIES))
def test_golden_vectors_replay_bit_exact(c_twin, vectors, family):
    data = json.loads((vectors / f"{family}.json").read_text())
    assert len(data["steps"]) >= 3000
    mismatch = ctwin.replay(family, data, c_twin)
    assert mismatch is None, str(mismatch)


def test_a_differing_row_is_named_with_its_output_and_both_values(c_twin, vectors):
    data = json.loads((vectors / "altitude.json").read_text())
    data["steps"][1234]["out"][1] += 1
    m = ctwin.replay("altitude", data, c_twin)
    assert (m.family, m.row, m.output) == ("altitude", 1234, "vz")
    assert m.got == m.expected - 1
    assert str(m).startswith(f"altitude: row 1234, output 'vz': expected {m.expected}, C gave")
    data = json.loads((vectors / "madgwick.json").read_text())
    data["config"]["beta"] = struct.pack(">f", 0.5).hex()  # a wrong constant shows at once
    m = ctwin.replay("madgwick", data, c_twin)
    assert (m.row, m.output) == (0, "q0")
    with pytest.raises(ValueError, match="no C replay for vector family 'flight'"):
        ctwin.replay("flight", data, c_twin)
    data = json.loads((vectors / "tick.json").read_text())
    data["steps"][6000]["out"][2] += 1  # the throttle in the GOTO
    m = ctwin.replay("tick", data, c_twin)
    assert (m.row, m.output, m.got) == (6000, "throttle", m.expected - 1)
    data["steps"][6000]["out"][2] -= 1
    data["config"]["commands"]["5000"] = "goto(5.0, 1.0, -2.0)"  # another command: seen
    m = ctwin.replay("tick", data, c_twin)
    assert m is not None and m.row > 5000 and m.output in ("roll", "pitch")


def test_replay_dir_covers_a_vectors_directory(c_twin, vectors):
    got = ctwin.replay_dir(vectors, c_twin)
    assert set(got) == set(ctwin.FAMILIES)
    assert all(rows >= 3000 and m is None for rows, m in got.values())


# -- the mixer and the fixed-point core, on any int32 -----------------------------------------


def _c_mix(c_twin, *args):
    out = c_twin.ffi.new("int32_t[4]")
    c_twin.lib.cq_mix(*args, out)
    return tuple(out)


@settings(max_examples=3000, deadline=None)
@given(I32, I32, I32, I32)
def test_mixer_c_equals_python_on_any_int32(c_twin, t, r, p, y):
    assert _c_mix(c_twin, t, r, p, y) == mix(t, r, p, y)


@settings(max_examples=1000, deadline=None)
@given(
    st.integers(-(1 << 17), 1 << 17),
    *(st.one_of(st.integers(-(1 << 18), 1 << 18), I32) for _ in range(3)),
)
def test_mixer_c_equals_python_around_saturation(c_twin, t, r, p, y):
    assert _c_mix(c_twin, t, r, p, y) == mix(t, r, p, y)


def test_mixer_20000_extreme_rows_agree(c_twin):
    # an earlier port with int32 fx_div differed on 8,418 of 20,000 such rows
    rnd = random.Random(20_000)
    edges = [fx.INT32_MIN, fx.INT32_MIN + 1, -(1 << 28) - 1, 1 << 28, (1 << 28) + 1, fx.INT32_MAX]
    rows = [[rnd.randint(fx.INT32_MIN, fx.INT32_MAX) for _ in range(4)] for _ in range(20_000)]
    rows += [[t, r, p, y] for t in (0, fx.ONE) for r in edges for p in edges for y in edges]
    bad = [row for row in rows if _c_mix(c_twin, *row) != mix(*row)]
    assert bad == []


BINARY = ("add", "sub", "mul", "div", "atan2")
UNARY = ("sin", "cos", "asin", "sqrt", "from_int", "wrap_pi")


@settings(max_examples=1500, deadline=None)
@given(I32, I32, I32)
def test_fixed_ops_c_equals_python_on_any_int32(c_twin, a, b, c):
    lib = c_twin.lib
    for name in BINARY:
        assert getattr(lib, "fx_" + name)(a, b) == getattr(fx, name)(a, b), name
    for name in UNARY:
        assert getattr(lib, "fx_" + name)(a) == getattr(fx, name)(a), name
    assert lib.fx_muldiv(a, b, c) == fx.muldiv(a, b, c)
    s, co = c_twin.ffi.new("int32_t *"), c_twin.ffi.new("int32_t *")
    lib.fx_sincos(a, s, co)
    assert (s[0], co[0]) == fx.sincos(a)


@settings(max_examples=1500, deadline=None)
@given(I32, st.one_of(st.integers(-40, 40), st.integers(-(2**31), 2**31 - 1)))
def test_shifts_c_equal_python_for_any_count(c_twin, a, n):
    assert c_twin.lib.fx_shr(a, n) == fx.shr(a, n)
    assert c_twin.lib.fx_shl(a, n) == fx.shl(a, n)


def test_wrap_pi_at_and_around_plus_minus_pi(c_twin):
    near = [k * fx.TWO_PI + s * fx.PI + d for k in (-2, 0, 1) for s in (-1, 1) for d in (-2, 2)]
    near += [k * fx.TWO_PI + s * fx.PI + d for k in (-2, 0, 1) for s in (-1, 1) for d in (-1, 0, 1)]
    for a in near:
        w = c_twin.lib.fx_wrap_pi(a)
        assert w == fx.wrap_pi(a) and -fx.PI <= w < fx.PI, a
    assert c_twin.lib.fx_wrap_pi(fx.PI) == -fx.PI and c_twin.lib.fx_wrap_pi(-fx.PI) == -fx.PI
    assert c_twin.lib.fx_wrap_pi(fx.PI - 1) == fx.PI - 1


# -- what the vectors do not cover: the controllers, the AHRS, the horizontal filter ---------


def _new(c_twin, ctype, obj, init):
    state = c_twin.ffi.new(ctype + " *")
    assert getattr(c_twin.lib, init)(state, ctwin.config_of(c_twin, obj)) in (None, 0)
    return state


def test_controllers_c_equal_python(c_twin):
    ffi, lib = c_twin.ffi, c_twin.lib
    rnd = random.Random(21)
    p = Params()
    alt, pos = AltitudeController(p, 10_000), PositionController(p, 10_000)
    att, rate = AttitudeController(p, 2_000), RateController(p, 1_000)
    c_alt = _new(c_twin, "cq_altitude_ctl_t", alt, "cq_altitude_ctl_init")
    c_pos = _new(c_twin, "cq_position_ctl_t", pos, "cq_position_ctl_init")
    c_att = _new(c_twin, "cq_axes_ctl_t", att, "cq_axes_ctl_init")
    c_rate = _new(c_twin, "cq_axes_ctl_t", rate, "cq_axes_ctl_init")
    out2, out3 = ffi.new("int32_t[2]"), ffi.new("int32_t[3]")
    z = n = e = 0.0
    for k in range(4000):
        if k % 500 == 0:  # setpoint steps, and resets now and then
            z_sp, n_sp, e_sp = rnd.uniform(-5, 0), rnd.uniform(-20, 20), rnd.uniform(-20, 20)
        if k % 1500 == 1499:
            for py in (alt, pos, att, rate):
                py.reset()
            lib.cq_altitude_ctl_reset(c_alt)
            lib.cq_position_ctl_reset(c_pos)
            lib.cq_axes_ctl_reset(c_att)
            lib.cq_axes_ctl_reset(c_rate)
        z += rnd.gauss(0, 0.05)
        n += rnd.gauss(0, 0.1)
        e += rnd.gauss(0, 0.1)
        vz = Q(rnd.gauss(0, 0.5)) if k % 3 else None
        args = (Q(z_sp), Q(z), vz, Q(rnd.gauss(0, 0.2)))
        want = alt.update(*args)
        got = lib.cq_altitude_ctl_update(c_alt, *args[:2], vz is not None, vz or 0, args[3])
        assert got == want, k
        yaw = Q(rnd.uniform(-math.pi, math.pi))
        vel = (Q(rnd.gauss(0, 1)), Q(rnd.gauss(0, 1))) if k % 4 else (None, None)
        sp_vel = (Q(rnd.gauss(0, 0.5)), Q(rnd.gauss(0, 0.5)))
        want = pos.update(Q(n_sp), Q(e_sp), Q(n), Q(e), yaw, *vel, *sp_vel)
        has_vel = vel[0] is not None
        lib.cq_position_ctl_update(
            c_pos, Q(n_sp), Q(e_sp), Q(n), Q(e), yaw, has_vel, *(v or 0 for v in vel), *sp_vel, out2
        )
        assert tuple(out2) == want, k
        # the yaw error crosses ±π: wrap_pi's [−PI, PI) at work
        angles = [Q(rnd.uniform(-0.3, 0.3)) for _ in range(4)] + [
            Q(rnd.uniform(-math.pi, math.pi)) for _ in range(2)
        ]
        if k % 7 == 0:
            angles[2], angles[5] = fx.PI, -fx.PI
        want = att.update(*angles)
        lib.cq_attitude_ctl_update(c_att, *angles, out3)
        assert tuple(out3) == want, k
        rates = [Q(rnd.gauss(0, 2)) for _ in range(6)]
        want = rate.update(*rates)
        lib.cq_rate_ctl_update(c_rate, *rates, out3)
        assert tuple(out3) == want, k
        assert (c_alt.pid.integ, c_alt.pid.d) == (alt.pid.integ, alt.pid.d)
        assert (c_pos.x.integ, c_pos.y.d) == (pos.pid_x.integ, pos.pid_y.d)


def _mag(rnd, yaw):
    return (Q(20 * math.cos(yaw) + rnd.gauss(0, 1)), Q(-20 * math.sin(yaw)), Q(45.0))


@pytest.mark.parametrize("small", [False, True])
def test_complementary_ahrs_c_equals_python(c_twin, small):
    ffi, lib = c_twin.ffi, c_twin.lib
    rnd = random.Random(22)
    p = Params({"est.comp_small_angle": small, "est.mag_declination": 0.1})
    ahrs = est.ComplementaryAHRS(p, 2_000)
    c = _new(c_twin, "cq_comp_ahrs_t", ahrs, "cq_comp_ahrs_init")
    out = ffi.new("int32_t[3]")
    for k in range(4000):
        if k == 2000:
            ahrs.attitude.reset(Q(0.4), Q(-0.3))
            lib.cq_comp_attitude_reset(ffi.addressof(c.attitude), Q(0.4), Q(-0.3))
        tumble = k % 1000 > 900  # large rates and attitudes too, beyond ±π/2 of roll
        g = [Q(rnd.gauss(0, 6.0 if tumble else 0.3)) for _ in range(3)]
        f = [Q(rnd.gauss(0, 5.0 if tumble else 0.3)) for _ in range(2)] + [Q(rnd.gauss(-9.8, 2))]
        mag = _mag(rnd, rnd.uniform(-4, 4)) if k % 5 == 0 else None
        want = ahrs.update(*g, *f, mag)
        lib.cq_comp_ahrs_update(c, *g, *f, ffi.NULL if mag is None else mag, out)
        assert tuple(out) == want, k
        assert tuple(c.attitude.tilt) == ahrs.tilt
        assert c.attitude.yaw_rate == ahrs.attitude.yaw_rate
        assert (c.attitude.roll32, c.heading.yaw32) == (ahrs.attitude._roll32, ahrs.heading._yaw32)


def test_estimators_on_the_edges_of_their_input_domain(c_twin):
    ffi, lib = c_twin.ffi, c_twin.lib
    p = Params()
    att = est.ComplementaryAttitude(p, 1_000)
    c = _new(c_twin, "cq_comp_attitude_t", att, "cq_comp_attitude_init")
    edge = [fx.INT32_MIN, -(1 << 30), -1, 0, 1, 1 << 30, fx.INT32_MAX]
    rnd = random.Random(23)
    for k in range(3000):  # full int32 rates and forces (ay = az = INT32_MIN: f² = 2^63)
        args = [rnd.choice(edge) for _ in range(6)]
        want = att.update(*args)
        lib.cq_comp_attitude_update(c, *args)
        assert (c.roll, c.pitch, c.yaw_rate) == (*want, att.yaw_rate), (k, args)
    out = ffi.new("int32_t[3]")
    dom = [-(1 << 30), -12345, 0, 777, 1 << 30]
    for _ in range(3000):
        roll, pitch, yaw = (rnd.randint(fx.INT32_MIN, fx.INT32_MAX) for _ in range(3))
        f = [rnd.choice(dom) for _ in range(3)]
        g = rnd.choice(dom)
        lib.cq_accel_ned(roll, pitch, yaw, *f, g, out)
        assert tuple(out) == est.accel_ned(roll, pitch, yaw, *f, g)
        m = [rnd.choice([-(1 << 29), -5, 0, 5, 1 << 29]) for _ in range(3)]
        decl = rnd.randint(-fx.PI, fx.PI)
        assert lib.cq_mag_heading(*m, roll, pitch, decl) == est.mag_heading(*m, roll, pitch, decl)


def test_horizontal_filter_c_equals_python(c_twin):
    ffi, lib = c_twin.ffi, c_twin.lib
    rnd = random.Random(24)
    # a short delay and large gains: the delay line wraps, corrections rebase the history
    f = est.HorizontalFilter(Params({"est.pos_k_pos": 40.0, "est.pos_k_vel": 30.0}), 10_000)
    c = _new(c_twin, "cq_horizontal_filter_t", f, "cq_horizontal_filter_init")
    out = ffi.new("int32_t[4]")
    for k in range(5000):
        if k == 2505:
            f.north.reset()
            lib.cq_position_axis_reset(ffi.addressof(c.north))
        acc = (Q(rnd.gauss(0, 2)), Q(rnd.gauss(0, 2)))
        fix = vel = None
        reset_vel = False
        if k % 10 == 0:
            fix = (Q(rnd.uniform(-300, 300)), Q(rnd.uniform(-300, 300)))
            if k % 20 == 0:
                vel = (Q(rnd.gauss(0, 3)), Q(rnd.gauss(0, 3)))
                reset_vel = k % 300 == 0
        want = f.update(*acc, fix, vel, reset_vel)
        c_fix = ffi.NULL if fix is None else fix
        c_vel = ffi.NULL if vel is None else vel
        lib.cq_horizontal_filter_update(c, *acc, c_fix, c_vel, reset_vel, out)
        assert tuple(out) == want, k
        assert (c.north.off_p, c.east.off_v) == (f.north._off_p, f.east._off_v)
    too_long = est.PositionAxis(Params({"est.gnss_delay_ms": 1000}), 1_000)
    cfg = ctwin.config_of(c_twin, too_long)
    assert lib.cq_position_axis_init(ffi.new("cq_position_axis_t *"), cfg) == -1


def test_heading_and_lowpass_resets_c_equal_python(c_twin):
    ffi, lib = c_twin.ffi, c_twin.lib
    rnd = random.Random(25)
    h = est.HeadingFilter(Params({"est.mag_declination": -0.2}), 10_000)
    ch = _new(c_twin, "cq_heading_t", h, "cq_heading_init")
    lp = est.LowPass(2.0, 20_000)
    clp = _new(c_twin, "cq_lowpass_t", lp, "cq_lowpass_init")
    for k in range(3000):
        if k % 700 == 350:
            yaw = Q(rnd.uniform(-3, 3))
            h.reset(yaw)
            lib.cq_heading_reset(ch, True, yaw)
            lp.reset()
            lib.cq_lowpass_reset(clp)
        mag = _mag(rnd, rnd.uniform(-4, 4)) if k % 3 == 0 else None
        rate, roll, pitch = Q(rnd.gauss(0, 20)), Q(rnd.gauss(0, 0.3)), Q(rnd.gauss(0, 0.3))
        want = h.update(rate, roll, pitch, mag)
        c_mag = ffi.NULL if mag is None else mag
        assert lib.cq_heading_update(ch, rate, roll, pitch, c_mag, ffi.NULL) == want, k
        x = rnd.randint(fx.INT32_MIN, fx.INT32_MAX) if k % 50 == 0 else Q(rnd.gauss(0, 30))
        assert lib.cq_lowpass_update(clp, x) == lp.update(x), k


def test_madgwick_ahrs_c_equals_python(c_twin):
    ffi, lib = c_twin.ffi, c_twin.lib
    rnd = random.Random(26)
    p = Params({"est.attitude_filter": 1, "est.mag_declination": 3.0})
    ahrs = est.MadgwickAHRS(p, 2_000)
    c = _new(c_twin, "cq_madgwick_ahrs_t", ahrs, "cq_madgwick_ahrs_init")
    out = ffi.new("int32_t[3]")
    for k in range(3000):
        g = [Q(rnd.gauss(0, 2)) for _ in range(3)]
        f = [Q(rnd.gauss(0, 3)), Q(rnd.gauss(0, 3)), Q(rnd.gauss(-9.8, 3))]
        mag = _mag(rnd, rnd.uniform(-4, 4)) if k > 100 and k % 10 == 0 else None
        want = ahrs.update(*g, *f, mag)
        lib.cq_madgwick_ahrs_update(c, *g, *f, ffi.NULL if mag is None else mag, out)
        assert tuple(out) == want, k
        m = ahrs.filter
        assert (c.filter.q0, c.filter.q3) == (float(m.q0), float(m.q3))
    e = ffi.new("float[3]")
    lib.cq_madgwick_euler(ffi.addressof(c.filter), e)
    assert list(e) == [float(v) for v in ahrs.filter.euler()]
    for _ in range(5000):  # the arctangents alone, over the whole plane
        y, x = F32(rnd.uniform(-2, 2)), F32(rnd.uniform(-2, 2))
        assert lib.cq_atan2f(y, x) == float(est._atan2f(y, x))
        s = F32(rnd.uniform(-1, 1))
        assert lib.cq_asinf(s) == float(est._asinf(s))


# -- the build ----------------------------------------------------------------------------------


def test_a_second_build_is_the_cached_module(c_twin):
    assert ctwin.build() is c_twin
    assert c_twin.__file__.startswith(str(ctwin.default_build_dir()))


def test_cli_build_c_builds_and_replays(c_twin, vectors, capsys, tmp_path):
    out_dir = str(ctwin.default_build_dir())
    assert cli.main(["build-c", "--out", out_dir, "--vectors", str(vectors)]) == 0
    text = capsys.readouterr().out
    assert c_twin.__file__ in text and "mixer.json: 3000 rows bit-exact" in text
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in vectors.glob("*.json"):
        (bad / p.name).write_bytes(p.read_bytes())
    data = json.loads((bad / "pid.json").read_text())
    data["steps"][7]["out"][0] += 3
    (bad / "pid.json").write_text(json.dumps(data))
    assert cli.main(["build-c", "--out", out_dir, "--vectors", str(bad)]) == 1
    captured = capsys.readouterr()
    assert "pid.json: row 7, output 'output'" in captured.out
    assert len(captured.err.strip().splitlines()) == 1 and "pid" in captured.err
    assert cli.main(["build-c", "--out", out_dir, "--vectors", str(tmp_path / "none")]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_cli_build_c_without_a_compiler_is_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert ctwin.compiler() is None
    assert cli.main(["build-c", "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no C compiler" in err


# -- no undefined behaviour on the edges ------------------------------------------------------

UB_SCRIPT = """
import json, random, sys
from pathlib import Path
from firmware_ref import fixed as fx
from firmware_ref.mixer import mix
from sim_bridge.studies import ctwin
twin = ctwin.build(None, ("-fsanitize=undefined", "-fsanitize-undefined-trap-on-error"))
lib, ffi = twin.lib, twin.ffi
edges = [fx.INT32_MIN, fx.INT32_MIN + 1, -(1 << 30), -fx.ONE, -1, 0, 1, fx.ONE, fx.PI,
         1 << 30, fx.INT32_MAX]
for n in [*range(-80, 81), -(2**31), 2**31 - 1]:
    for a in edges:
        assert lib.fx_shr(a, n) == fx.shr(a, n) and lib.fx_shl(a, n) == fx.shl(a, n)
for a in edges:
    for b in edges:
        for op in ("add", "sub", "mul", "div", "atan2"):
            getattr(lib, "fx_" + op)(a, b)
        lib.fx_muldiv(a, b, a)
    for op in ("sin", "cos", "asin", "sqrt", "wrap_pi", "from_int"):
        getattr(lib, "fx_" + op)(a)
rnd = random.Random(1)
out = ffi.new("int32_t[4]")
for _ in range(20000):
    row = [rnd.choice(edges + [rnd.randint(fx.INT32_MIN, fx.INT32_MAX)]) for _ in range(4)]
    lib.cq_mix(*row, out)
    assert tuple(out) == mix(*row)
att = ffi.new("cq_comp_attitude_t *")
cfg = ffi.new("cq_comp_attitude_config_t *", {"dt32": 8589935, "k32": 214748, "small": False})
lib.cq_comp_attitude_init(att, cfg)
tilt, acc = ffi.new("int32_t[4]"), ffi.new("int32_t[3]")
for _ in range(5000):
    lib.cq_comp_attitude_update(att, *(rnd.choice(edges) for _ in range(6)))
    dom = [rnd.choice((-(1 << 30), -3, 0, 3, 1 << 30)) for _ in range(4)]
    lib.cq_tilt(rnd.choice(edges), rnd.choice(edges), tilt)
    lib.cq_accel_ned_tilt(tilt, rnd.choice(edges), *dom, acc)
    lib.cq_mag_heading_tilt(*(d >> 1 for d in dom[:3]), tilt, fx.PI)
for family, (rows, mismatch) in ctwin.replay_dir(Path(sys.argv[1]), twin).items():
    assert mismatch is None, str(mismatch)
print("no trap")
"""


def test_no_undefined_behaviour_on_the_edges(c_twin, vectors):
    """A build with -fsanitize=undefined trapping on the first undefined operation (an
    overflow, a shift by a bad count) runs the edges of every domain and the vectors."""
    r = subprocess.run(
        [sys.executable, "-c", UB_SCRIPT, str(vectors)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert (r.returncode, r.stdout.strip()) == (0, "no trap"), r.stderr[-2000:]


# -- 32-bit, freestanding, no float ---------------------------------------------------------

STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Wpedantic", "-Werror"]
FLOAT_SOURCES = ("madgwick.c",)  # float32 by design; every other source is integer code
INTEGER_SOURCES = tuple(s for s in ctwin.SOURCES if s not in FLOAT_SOURCES)
# the float part on a 32-bit target without the 32-bit C library installed: the three
# declarations madgwick.c and fixed.c take from <math.h>
STUB_MATH = "float sqrtf(float);\nfloat fabsf(float);\ndouble floor(double);\n"


def _cc(c_twin, flags, source, tmp_path):
    cc = ctwin.compiler()
    cmd = [cc, *flags, "-c", str(ctwin.C_DIR / source), "-o", str(tmp_path / "x.o")]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def _need_m32(c_twin, tmp_path):
    probe = tmp_path / "probe.c"
    probe.write_text("#include <stdint.h>\nint32_t f(int64_t x) { return (int32_t)x; }\n")
    cc = ctwin.compiler()
    cmd = [cc, "-m32", "-ffreestanding", "-c", str(probe), "-o", str(tmp_path / "p.o")]
    if subprocess.run(cmd, capture_output=True, check=False).returncode != 0:
        if platform.machine() in ("x86_64", "AMD64"):
            pytest.fail(f"{cc} cannot compile for -m32 on this x86-64 machine")
        pytest.skip(f"{cc} has no -m32 target on {platform.machine()}")


def test_integer_sources_compile_for_32_bit_freestanding_without_float(c_twin, tmp_path):
    _need_m32(c_twin, tmp_path)
    for source in INTEGER_SOURCES:
        for target in (["-m32", "-ffreestanding"], ["-mgeneral-regs-only", "-ffreestanding"]):
            # -mgeneral-regs-only: any float or double operation is a compile error
            r = _cc(c_twin, [*STRICT, *target, "-DFX_NO_FLOAT"], source, tmp_path)
            assert r.returncode == 0, (source, target, r.stderr)
    r = _cc(c_twin, [*STRICT, "-mgeneral-regs-only"], "fixed.c", tmp_path)
    assert r.returncode != 0  # the check bites: fx_from_float is float code


def test_float_sources_compile_for_32_bit_only_with_float_evaluated_in_float(c_twin, tmp_path):
    _need_m32(c_twin, tmp_path)
    (tmp_path / "math.h").write_text(STUB_MATH)
    base = [*STRICT, "-ffp-contract=off", "-m32", "-ffreestanding", f"-I{tmp_path}"]
    for source in ("madgwick.c", "fixed.c"):
        r = _cc(c_twin, [*base, "-msse2", "-mfpmath=sse"], source, tmp_path)
        assert r.returncode == 0, (source, r.stderr)
    r = _cc(c_twin, [*base, "-mfpmath=387"], "madgwick.c", tmp_path)
    assert r.returncode != 0 and "FLT_EVAL_METHOD" in r.stderr  # x87 excess precision refused
