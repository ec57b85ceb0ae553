"""The commander's C twin (firmware_ref/c/commander.c): bit-exact against commander.py.

Every step of every sequence is run through both, the Python ``Commander`` and the C
``cq_commander_t``, and every output is compared after it (a command's Result and detail;
the mode, failsafe cause, every Setpoint field, faults, mission index, progress and count),
and then the whole C state against the Python attributes of the same names; a mismatch
names the step, what it was and the field. The sequences are hypothesis-driven (random and
adversarial commands and State inputs, from every mode), seeded random runs, and scripted
flights that reach every mode and failsafe cause. A sanitized build runs the edges too.
"""

from __future__ import annotations

import math
import random
import subprocess
import sys
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_ref import commander as cmd
from firmware_ref import fixed as fx
from firmware_ref.commander import (
    BATTERY_UNMONITORED,
    LINK_NEVER,
    MAX_WAYPOINTS,
    MISSION_RESUME,
    MISSIONS,
    UPLOAD_MAX_WAYPOINTS,
    Commander,
    Failsafe,
    Mode,
    Result,
    Setpoint,
    State,
)
from firmware_ref.params import Params
from protocol import fleet
from sim_bridge.studies import ctwin

Q = fx.from_float
H = fleet.HEALTH_BITS
MS = 1000
S = 1_000_000
I32 = (fx.INT32_MIN, fx.INT32_MAX)
T_MIN, T_MAX = LINK_NEVER, (1 << 62) - 1  # the C twin's time domain (commander.h)
NAMES = list(MISSIONS)  # a named mission's C index
SINCE = ("batt_low_since", "gnss_bad_since", "landed_since", "grounded_since")


# -- the C commander behind the Python commander's interface -----------------------------------


class CCommander:
    """``cq_commander_t`` with the Python method names (the Q16 forms)."""

    def __init__(self, twin, py: Commander) -> None:
        self.ffi, self.lib = twin.ffi, twin.lib
        self.cfg = ctwin.config_of(twin, py)
        self.c = self.ffi.new("cq_commander_t *")
        self.lib.cq_commander_init(self.c, self.cfg)
        self.st = self.ffi.new("cq_cmd_state_t *")

    def _wps(self, wps):
        return self.ffi.new("cq_cmd_wp_t[]", [tuple(w) for w in wps]) if wps else self.ffi.NULL

    def reset(self):
        self.lib.cq_commander_reset(self.c)

    def arm(self):
        return self.lib.cq_commander_arm(self.c)

    def disarm(self):
        return self.lib.cq_commander_disarm(self.c)

    def land(self):
        return self.lib.cq_commander_land(self.c)

    def abort(self):
        return self.lib.cq_commander_abort(self.c)

    def takeoff_q16(self, alt=None):
        return self.lib.cq_commander_takeoff_q16(self.c, alt is not None, alt or 0)

    def goto_q16(self, n, e, d, yaw=None, speed=None):
        return self.lib.cq_commander_goto_q16(
            self.c, n, e, d, yaw is not None, yaw or 0, speed is not None, speed or 0
        )

    def start_mission_named(self, index):
        return self.lib.cq_commander_start_mission_named(self.c, index)

    def start_mission_q16(self, wps):
        return self.lib.cq_commander_start_mission_q16(self.c, self._wps(wps), len(wps))

    def upload_mission_q16(self, wps, speed=None, land=False):
        return self.lib.cq_commander_upload_mission_q16(
            self.c, self._wps(wps), len(wps), speed is not None, speed or 0, bool(land)
        )

    def start_uploaded(self, first=MISSION_RESUME):
        return self.lib.cq_commander_start_uploaded(self.c, first)

    def update(self, now: int, s: State):
        cs = self.st
        cs.pos_n, cs.pos_e, cs.pos_d = s.pos_n, s.pos_e, s.pos_d
        cs.vel_n, cs.vel_e, cs.vel_d = s.vel_n, s.vel_e, s.vel_d
        cs.yaw, cs.battery_v, cs.health, cs.gnss_ok = s.yaw, s.battery_v, s.health, s.gnss_ok
        cs.link_rx_us, cs.thrust = s.link_rx_us, s.thrust
        return self.lib.cq_commander_update(self.c, now, cs)


def _coord(x) -> int:
    """A start_mission coordinate as the Python method takes it (metres through mm to Q16);
    one that is not a number (commander._BAD, beyond int32) as INT32_MIN, which is outside
    every geofence as _BAD is: the same INVALID_ARGUMENT."""
    q = cmd.si_length(x)
    return q if fx.INT32_MIN <= q <= fx.INT32_MAX else fx.INT32_MIN


OUTPUTS = (
    "detail", "mode", "failsafe", *(f"setpoint.{name}" for name in Setpoint.FIELDS), "faults",
    "mission_index", "mission_progress", "mission_count",
)  # fmt: skip
_SP = attrgetter(*Setpoint.FIELDS)


def _py_outputs(c: Commander) -> tuple:
    sp = (c.detail, c.mode, c.failsafe, *_SP(c._sp), c.faults)
    return (*sp, c.mission_index, c.mission_progress, c.mission_count)


def _c_outputs(cc: CCommander) -> tuple:
    c, lib = cc.c, cc.lib
    sp = (c.detail, c.mode, lib.cq_commander_failsafe(c), *_SP(c.sp), lib.cq_commander_faults(c))
    return (*sp, c.wp_i, c.up_next, c.n_up)


class _State:
    """The C state's fields against the Python attributes of the same names (a leading _):
    the *_since times as None when their has_* flag is clear, the waypoint tables."""

    SKIP = frozenset({"cfg", "sp", "wps", "up_wps", "detail"})

    def __init__(self, twin) -> None:
        fields = [name for name, _ in twin.ffi.typeof("cq_commander_t").fields]
        self.names = [
            n for n in fields if n not in self.SKIP and not n.startswith("has_") and n not in SINCE
        ]
        self.names = [n for n in self.names if n not in ("n_wps", "n_up")]
        self.py = attrgetter(*("_" + n for n in self.names), *("_" + n for n in SINCE))
        self.c = attrgetter(*self.names, *(f for n in SINCE for f in ("has_" + n, n)))
        self.all = [*self.names, *SINCE, "wps", "up_wps"]

    def of_py(self, c: Commander, tables: bool) -> tuple:
        wps = (tuple(map(tuple, c._wps)), tuple(map(tuple, c._up_wps))) if tables else ()
        return (*self.py(c), *wps)

    def of_c(self, cc: CCommander, tables: bool) -> tuple:
        c = cc.c
        v = self.c(c)
        k = len(self.names)
        since = tuple(v[k + 2 * i + 1] if v[k + 2 * i] else None for i in range(len(SINCE)))
        wps = ()
        if tables:
            wps = (
                tuple((w.n, w.e, w.d) for w in c.wps[0 : c.n_wps]),
                tuple((w.n, w.e, w.d) for w in c.up_wps[0 : c.n_up]),
            )
        return (*v[:k], *since, *wps)


class Pair:
    """The Python commander and its C twin, driven together and compared after each step:
    the outputs, then the whole state (the waypoint tables after commands, which alone
    write them)."""

    def __init__(self, twin, params: Params | None = None) -> None:
        self.py = Commander(params)
        self.c = CCommander(twin, self.py)
        self.state = _State(twin)
        self.step = 0
        self.results: list[Result] = []

    def _check(self, what: str, py_result=None, c_result=None, tables=True) -> None:
        self.step += 1
        if py_result is not None:
            assert int(py_result) == c_result, (
                f"step {self.step} ({what}): Result: Python {py_result!r}, C {c_result}"
            )
            self.results.append(py_result)
        st_ = self.state
        for kind, names, py, c in (
            ("output", OUTPUTS, _py_outputs(self.py), _c_outputs(self.c)),
            ("state", st_.all, st_.of_py(self.py, tables), st_.of_c(self.c, tables)),
        ):
            if py != c:
                bad = [(n, a, b) for n, a, b in zip(names[: len(py)], py, c, strict=True) if a != b]
                n, a, b = bad[0]
                raise AssertionError(
                    f"step {self.step} ({what}): {kind} {n}: Python {a!r}, C {b!r} "
                    f"(all differing: {[x[0] for x in bad]})"
                )

    def command(self, name: str, *args):
        """One command on both (its Python name; Q16 arguments, but start_mission's list in
        metres as the Python method takes it), then compared; the Python Result."""
        py, c = self.py, self.c
        if name == "start_mission":
            (m,) = args
            if isinstance(m, str):
                r_c = c.start_mission_named(NAMES.index(m) if m in MISSIONS else -1)
            else:
                r_c = c.start_mission_q16([tuple(_coord(x) for x in wp) for wp in m])
            r_py = py.start_mission(m)
        elif name == "reset":
            py.reset()
            c.reset()
            self._check("reset")
            return None
        else:
            r_py = getattr(py, name)(*args)
            r_c = getattr(c, name)(*args)
        self._check(f"{name}{args!r}", r_py, r_c)
        return r_py

    def update(self, now: int, state: State) -> Setpoint:
        sp = self.py.update(now, state)
        self.c.update(now, state)
        self._check(f"update({now}, {state.as_dict()})", tables=False)
        return sp


# -- a world: the pair, its State, time, and a plant that follows the setpoint ------------------


class World:
    """As test_commander's Rig: a perfect or lagging plant, the ground at d = 0, motors cut:
    on the ground; velocities differenced, thrust hover minus a little below the setpoint."""

    def __init__(self, twin, params=None, dt_us=20 * MS, tau_s=None, t0=0) -> None:
        self.p = params if params is not None else Params()
        self.pair = Pair(twin, self.p)
        self.hover = Q(self.p.hover_throttle)
        self.cut = self.pair.py._cut_alt
        self.st = State(battery_v=Q(8.0), gnss_ok=1, link_rx_us=0, thrust=self.hover)
        self.t = t0
        self.dt = dt_us
        self.link = True
        self.plant = True
        self.k = None if tau_s is None else Q(dt_us / S / tau_s)
        self.seen: set[tuple[int, int]] = set()

    @property
    def sp(self) -> Setpoint:
        return self.pair.py.setpoint

    def cmd(self, name, *args):
        return self.pair.command(name, *args)

    def tick(self, n: int = 1) -> Setpoint:
        for _ in range(n):
            self.t = min(max(self.t + self.dt, T_MIN), T_MAX)
            if self.link:
                self.st.link_rx_us = self.t
            sp = self.pair.update(self.t, self.st)
            self.seen.add((sp.mode, sp.failsafe))
            if self.plant:
                self._move(sp)
        return self.sp

    def until(self, pred, limit_s: float = 200.0) -> Setpoint:
        for _ in range(int(limit_s * S / self.dt)):
            if pred(self.tick()):
                return self.sp
        raise AssertionError("condition not reached")

    def _move(self, sp: Setpoint) -> None:
        s = self.st
        if sp.motors_cut:
            if sp.mode != Mode.DISARMED or s.pos_d > -self.cut:
                s.pos_d = max(s.pos_d, 0)
            s.vel_n = s.vel_e = s.vel_d = 0
            s.thrust = 0
            return
        old = (s.pos_n, s.pos_e, s.pos_d)
        target = (sp.pos_n, sp.pos_e, sp.pos_d)
        if self.k is None:
            new = list(target)
        else:
            new = [
                fx.add(o, fx.mul(self.k, fx.sub(t, o))) for o, t in zip(old, target, strict=True)
            ]
        new[2] = min(new[2], 0)
        s.pos_n, s.pos_e, s.pos_d = new
        dt = self.dt if self.dt > 0 else 1
        s.vel_n, s.vel_e, s.vel_d = (
            fx.muldiv(fx.sub(a, b), S, dt) for a, b in zip(new, old, strict=True)
        )
        s.thrust = max(0, fx.sub(self.hover, fx.mul(Q(0.05), fx.sub(sp.pos_d, new[2]))))


def bring(w: World, name: str, strict: bool = True) -> World:
    """test_commander's rig_in on a world: the commands and inputs that lead to ``name``
    (``strict``: each must be accepted and the mode reached, else as far as it goes)."""
    A = Result.ACCEPTED

    def ok(got, want=A):
        if strict:
            assert got is want, (name, got)

    w.tick()
    if name == "DISARMED":
        return w
    ok(w.cmd("arm"))
    w.tick()
    if name == "ARMED":
        return w
    ok(w.cmd("takeoff_q16", cmd.si_length(2.0)))
    w.tick(5)
    if name == "TAKEOFF":
        return w
    try:
        w.until(lambda sp: sp.mode == Mode.HOLD, 20)
    except AssertionError:
        if strict:
            raise
        return w
    if name == "HOLD":
        return w
    if name == "GOTO":
        ok(w.cmd("goto_q16", Q(5.0), 0, Q(-2.0)))
    elif name == "MISSION":
        ok(w.cmd("start_mission", "square"))
    elif name == "UPLOADED":
        ok(w.cmd("upload_mission_q16", [(Q(3), 0, Q(-2)), (Q(3), Q(3), Q(-3))], None, True))
        ok(w.cmd("start_uploaded", 0))
    elif name in ("LANDING", "LANDED"):
        ok(w.cmd("land"))
    elif name == "ABORT":
        ok(w.cmd("abort"))
    elif name == "FAILSAFE_LINK":
        w.link = False
    elif name == "FAILSAFE_BATTERY":
        w.st.battery_v = Q(6.6)
    elif name == "FAILSAFE_GNSS":
        w.st.gnss_ok = 0
    elif name == "FAILSAFE_SENSOR":
        w.st.health = H["BARO_FAULT"]
    else:
        raise ValueError(name)
    try:
        if name.startswith("FAILSAFE"):
            w.until(lambda sp: sp.mode == Mode.FAILSAFE, 20)
        elif name == "LANDED":
            w.until(lambda sp: sp.mode == Mode.LANDED, 60)
        else:
            w.tick(5)
    except AssertionError:
        if strict:
            raise
    return w


# -- the constants and the set-up tables ------------------------------------------------------


def test_c_constants_are_the_python_codes(c_twin):
    lib = c_twin.lib
    for m in Mode:
        assert getattr(lib, f"CQ_MODE_{m.name}") == int(m)
    for r in Result:
        assert getattr(lib, f"CQ_RESULT_{r.name}") == int(r)
    for f in Failsafe:
        assert getattr(lib, f"CQ_FAILSAFE_{f.name}") == int(f)
    for name in (
        "BARO_FAULT", "MAG_FAULT", "GNSS_FAULT", "FC_LINK_LOST", "GROUND_LINK_LOST",
        "BATTERY_LOW", "BATTERY_CRITICAL", "ESTIMATOR_FAULT", "BATTERY_UNMONITORED",
        "FC_IMU_SCALE",
    ):  # fmt: skip
        assert getattr(lib, f"CQ_HEALTH_{name}") == H[name]
    assert lib.CQ_CMD_MAX_WAYPOINTS == MAX_WAYPOINTS
    assert lib.CQ_CMD_UPLOAD_MAX_WAYPOINTS == UPLOAD_MAX_WAYPOINTS
    assert lib.CQ_CMD_MISSION_RESUME == MISSION_RESUME


def test_the_config_holds_the_python_set_up_and_the_named_missions(c_twin):
    p = Params({"cmd.max_alt": 12.0, "cmd.link_loss_land_ms": 4321, "batt.source": 0})
    py = Commander(p)
    cfg = ctwin.config_of(c_twin, py)
    assert (cfg.max_alt, cfg.link_land_us, cfg.batt_source) == (Q(12.0), 4_321_000, 0)
    assert (cfg.goto_speed_min, cfg.goto_speed_max) == (Q(0.1), Q(10.0))
    assert cfg.landed_thrust == Q(p["cmd.landed_thrust"] * p.hover_throttle)
    assert cfg.n_missions == len(MISSIONS) == 1
    for i, (name, wps) in enumerate(MISSIONS.items()):
        got = [(w.n, w.e, w.d) for w in cfg.missions[i].wps[0 : cfg.missions[i].count]]
        assert got == [tuple(Q(x) for x in wp) for wp in wps] == list(cmd._MISSIONS_Q16[name])
    assert got[1] == (Q(10.0), 0, Q(-2.0)) == (655360, 0, -131072)
    cc = CCommander(c_twin, py)
    assert (cc.c.mode, cc.c.sp.motors_cut, cc.c.link_ref, cc.c.wp_speed) == (0, 1, LINK_NEVER, Q(1))


# -- scripted flights: every mode and failsafe, step by step ---------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "DISARMED", "ARMED", "TAKEOFF", "HOLD", "GOTO", "MISSION", "UPLOADED", "LANDING",
        "LANDED", "ABORT", "FAILSAFE_LINK", "FAILSAFE_BATTERY", "FAILSAFE_GNSS",
        "FAILSAFE_SENSOR",
    ],
)  # fmt: skip
def test_each_mode_is_reached_and_flown_out_alike(c_twin, name):
    """rig_in's way to each mode, then on until the drone is on the ground and disarmed
    (missions flown to their end, failsafes landed, auto-disarm), compared at every step."""
    w = bring(World(c_twin), name)
    if name == "DISARMED":
        assert w.cmd("arm") is Result.ACCEPTED
    want = {
        "DISARMED": Mode.DISARMED, "ARMED": Mode.ARMED, "TAKEOFF": Mode.TAKEOFF,
        "HOLD": Mode.HOLD, "GOTO": Mode.GOTO, "MISSION": Mode.MISSION,
        "UPLOADED": Mode.MISSION, "LANDING": Mode.LANDING, "LANDED": Mode.LANDED,
        "ABORT": Mode.ABORT,
    }.get(name, Mode.FAILSAFE)  # fmt: skip
    assert w.pair.py.mode is (Mode.ARMED if name == "DISARMED" else want)
    if name.startswith("FAILSAFE"):
        cause = {"LINK": 1, "BATTERY": 4, "GNSS": 2, "SENSOR": 3}[name.split("_")[1]]
        assert w.pair.py.failsafe == cause
    if name == "MISSION":
        w.until(lambda sp: sp.mode == Mode.HOLD, 120)
        assert w.pair.py.mission_index == len(MISSIONS["square"])
        assert w.cmd("land") is Result.ACCEPTED
    elif name in ("GOTO", "HOLD", "TAKEOFF"):
        w.tick(300)
        assert w.cmd("land") is Result.ACCEPTED
    elif name == "UPLOADED":
        w.until(lambda sp: sp.mode == Mode.LANDING, 60)  # it ends LANDING
        assert w.pair.py.mission_progress == w.pair.py.mission_count == 2
    elif name == "FAILSAFE_LINK":
        w.until(lambda sp: sp.vel_d != 0, 20)  # hold, then land at link_loss_land_ms
    w.until(lambda sp: sp.mode == Mode.DISARMED, 120)
    assert w.pair.py.mode is Mode.DISARMED and w.pair.step > 200
    if name not in ("DISARMED", "ARMED", "ABORT"):
        assert (Mode.LANDED, 0) in w.seen


def test_failsafes_escalate_cause_by_cause_alike(c_twin):
    w = bring(World(c_twin), "FAILSAFE_LINK")
    path = [w.pair.py.failsafe]
    w.st.gnss_ok = 0
    w.until(lambda sp: sp.failsafe == Failsafe.GNSS_LOSS, 5)
    w.st.health = H["ESTIMATOR_FAULT"]
    w.tick()
    w.st.battery_v = Q(6.7)
    w.until(lambda sp: sp.failsafe == Failsafe.BATTERY_LOW, 5)
    w.st.battery_v = Q(6.0)
    w.tick()
    path += [Failsafe(f) for f in sorted({f for m, f in w.seen if m == Mode.FAILSAFE})]
    assert w.pair.py.failsafe is Failsafe.BATTERY_CRITICAL
    assert w.cmd("goto_q16", Q(1), 0, Q(-2)) is Result.IN_FAILSAFE
    assert w.pair.py.detail == H["ESTIMATOR_FAULT"] | w.pair.py.faults
    w.st.gnss_ok, w.st.health = 1, 0
    assert w.cmd("start_mission", "square") is Result.IN_FAILSAFE  # the battery latch
    assert w.cmd("land") is Result.ACCEPTED
    w.until(lambda sp: sp.mode == Mode.DISARMED, 60)
    assert set(path) == set(Failsafe) - {Failsafe.NONE}


def test_refusals_and_their_details_alike(c_twin):
    """Every Result from the Python command table, with its detail, in C too."""
    w = World(c_twin)
    assert w.cmd("arm") is Result.SENSOR_UNHEALTHY and w.pair.py.detail == H["ESTIMATOR_FAULT"]
    w.st.battery_v = 0
    w.tick()
    assert w.cmd("arm") is Result.BUSY
    assert w.cmd("takeoff_q16", None) is Result.NOT_ARMED
    w.st.battery_v = Q(6.5)
    w.tick()
    assert w.cmd("arm") is Result.BATTERY_LOW and w.pair.py.detail == 6500
    w.st.battery_v, w.st.health = Q(8.0), H["MAG_FAULT"] | H["FC_IMU_SCALE"]
    w.tick()
    assert w.cmd("arm") is Result.SENSOR_UNHEALTHY
    assert w.pair.py.detail == H["MAG_FAULT"] | H["FC_IMU_SCALE"]
    w.st.health = 0
    w.tick()
    assert w.cmd("disarm") is Result.ALREADY_IN_MODE
    assert w.cmd("land") is Result.NOT_FLYING
    assert w.cmd("arm") is Result.ACCEPTED and w.cmd("arm") is Result.ALREADY_IN_MODE
    assert w.cmd("goto_q16", Q(1), 0, Q(-2)) is Result.NOT_FLYING
    assert w.cmd("takeoff_q16", Q(40.0)) is Result.INVALID_ARGUMENT
    w.st.gnss_ok = 0
    w.tick()
    assert w.cmd("takeoff_q16", None) is Result.NO_GNSS_FIX
    w.st.gnss_ok = 1
    w.tick()
    assert w.cmd("takeoff_q16", None) is Result.ACCEPTED
    assert w.cmd("takeoff_q16", Q(2.0)) is Result.ALREADY_IN_MODE
    assert w.cmd("takeoff_q16", Q(3.0)) is Result.ACCEPTED
    assert w.cmd("arm") is Result.ALREADY_FLYING
    assert w.cmd("disarm") is Result.ALREADY_FLYING
    w.until(lambda sp: sp.mode == Mode.HOLD, 20)
    assert w.cmd("takeoff_q16", None) is Result.ALREADY_FLYING
    assert w.cmd("goto_q16", Q(200), 0, Q(-2)) is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), fx.PI + 1) is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), None, Q(10.0) + 1) is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), -fx.PI, Q(10.0)) is Result.ACCEPTED
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), None, Q(10.0)) is Result.ALREADY_IN_MODE
    assert w.cmd("start_mission", "nope") is Result.INVALID_ARGUMENT
    assert w.cmd("start_mission", []) is Result.INVALID_ARGUMENT
    assert w.cmd("start_mission", [(1, 1, -2)] * 33) is Result.INVALID_ARGUMENT
    assert w.cmd("start_mission", [(1, 1, math.nan)]) is Result.INVALID_ARGUMENT
    assert w.cmd("start_mission", [(1, 1, -2)] * 32) is Result.ACCEPTED
    assert w.cmd("start_mission", [(1.0, 1.0, -2.0)] * 32) is Result.ALREADY_IN_MODE
    assert w.cmd("upload_mission_q16", []) is Result.BUSY
    assert w.cmd("start_uploaded", MISSION_RESUME) is Result.INVALID_ARGUMENT
    w.st.health = H["BARO_FAULT"]
    w.tick()
    assert w.pair.py.failsafe is Failsafe.SENSOR
    assert w.cmd("goto_q16", Q(1), 0, Q(-2)) is Result.IN_FAILSAFE
    w.st.health = 0
    w.tick()
    assert w.cmd("goto_q16", Q(1), 0, Q(-2)) is Result.ACCEPTED
    assert w.cmd("land") is Result.ACCEPTED  # LANDING: no failsafe, the checks refuse
    w.st.health = H["FC_LINK_LOST"]
    w.tick()
    assert w.cmd("goto_q16", Q(2), 0, Q(-2)) is Result.SENSOR_UNHEALTHY
    assert w.pair.py.detail == H["FC_LINK_LOST"]
    w.st.health, w.st.gnss_ok = 0, 0
    w.tick()
    assert w.cmd("goto_q16", Q(2), 0, Q(-2)) is Result.NO_GNSS_FIX
    w.st.gnss_ok, w.st.battery_v = 1, Q(6.7)
    w.tick(101)  # cmd.battery_debounce_ms
    assert w.cmd("goto_q16", Q(2), 0, Q(-2)) is Result.BATTERY_LOW
    assert w.pair.py.detail == 6699 and w.pair.py.mode is Mode.LANDING
    assert w.cmd("abort") is Result.ACCEPTED and w.cmd("abort") is Result.ALREADY_IN_MODE
    for name, args in (("land", ()), ("takeoff_q16", (None,)), ("goto_q16", (0, 0, Q(-2)))):
        assert w.cmd(name, *args) is Result.BUSY
    assert w.cmd("upload_mission_q16", [(0, 0, Q(-1))]) is Result.BUSY
    w.until(lambda sp: sp.mode == Mode.DISARMED, 30)
    assert set(w.pair.results) == set(Result)


def test_an_uploaded_mission_alike(c_twin):
    w = World(c_twin)
    leg = [(Q(2), 0, Q(-2)), (Q(2), Q(2), Q(-2)), (0, Q(2), Q(-3))]
    assert w.cmd("upload_mission_q16", leg) is Result.ACCEPTED  # before any update
    assert w.cmd("upload_mission_q16", leg) is Result.ALREADY_IN_MODE
    assert w.cmd("upload_mission_q16", leg, Q(2)) is Result.ACCEPTED
    assert w.cmd("upload_mission_q16", [*leg] * 6) is Result.INVALID_ARGUMENT
    assert w.cmd("upload_mission_q16", leg, 0) is Result.INVALID_ARGUMENT
    bring(w, "HOLD")
    assert w.cmd("start_uploaded", 3) is Result.INVALID_ARGUMENT
    assert w.cmd("start_uploaded", 1) is Result.ACCEPTED
    assert w.cmd("start_uploaded", 1) is Result.ALREADY_IN_MODE
    w.until(lambda sp: w.pair.py.mission_progress == 2, 30)
    w.st.gnss_ok = 0
    w.until(lambda sp: sp.failsafe == Failsafe.GNSS_LOSS, 5)
    w.st.gnss_ok = 1
    w.tick()
    assert w.cmd("start_uploaded", MISSION_RESUME) is Result.ACCEPTED
    assert w.pair.py.mission_index == 2
    w.until(lambda sp: sp.mode == Mode.HOLD, 30)
    assert w.pair.py.mission_progress == 3
    assert w.cmd("start_uploaded", MISSION_RESUME) is Result.ACCEPTED  # from the start
    assert w.pair.py.mission_index == 0
    assert w.cmd("land") is Result.ACCEPTED
    assert w.cmd("upload_mission_q16", []) is Result.ACCEPTED  # cleared while landing
    w.until(lambda sp: sp.mode == Mode.DISARMED, 60)


def test_the_edges_of_the_comparisons_alike(c_twin):
    """Where a comparison's one LSB decides: the same goto at another speed, a mission that
    is a prefix of the one flown, a waypoint passed at exactly waypoint_radius, TAKEOFF
    done at exactly waypoint_radius below or above the target."""
    A, SAME = Result.ACCEPTED, Result.ALREADY_IN_MODE
    w = bring(World(c_twin), "HOLD")
    r = w.pair.py._radius
    assert w.cmd("goto_q16", Q(1), 0, Q(-2)) is A
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), None, Q(2)) is A  # another speed
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), None, Q(2)) is SAME
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), Q(1.0), Q(2)) is A  # another heading
    assert w.cmd("goto_q16", Q(1), 0, Q(-2), Q(1.0), Q(2)) is SAME
    m = [(1.0, 0.0, -2.0), (1.0, 1.0, -2.0), (2.0, 1.0, -2.0)]
    assert w.cmd("start_mission", m) is A and w.cmd("start_mission", m) is SAME
    assert w.cmd("start_mission", m[:2]) is A and w.cmd("start_mission", m) is A
    w.plant = False
    w.tick(150)  # the setpoint waits at the first waypoint for the estimate
    s = w.st
    s.vel_n = s.vel_e = s.vel_d = 0
    tn, te, td = w.pair.py._tgt_n, w.pair.py._tgt_e, w.pair.py._tgt_d
    for dn, de, dd in ((r + 1, 0, 0), (r, 1, 0), (0, -r, -1), (0, 0, -r - 1)):
        s.pos_n, s.pos_e, s.pos_d = tn + dn, te + de, td + dd
        w.tick(3)
        assert w.pair.py.mission_index == 0, (dn, de, dd)
    s.pos_n, s.pos_e, s.pos_d = tn, te, td - r
    w.tick()
    assert w.pair.py.mission_index == 1
    for sign in (1, -1):
        w = bring(World(c_twin), "ARMED")
        assert w.cmd("takeoff_q16", None) is A
        w.plant = False
        target = w.pair.py._tgt_d
        w.st.pos_d = target + sign * (r + 1)
        w.tick(250)
        assert w.pair.py.mode is Mode.TAKEOFF
        w.st.pos_d = target + sign * r
        w.tick()
        assert w.pair.py.mode is Mode.HOLD


def test_stuck_on_the_ground_alike(c_twin):
    """The _grounded detection in HOLD and in a holding FAILSAFE, and its near misses."""
    for start in ("HOLD", "FAILSAFE_LINK"):
        w = bring(World(c_twin), start)
        w.plant = False
        s = w.st
        s.pos_d, s.vel_n, s.vel_e, s.vel_d, s.thrust = Q(-0.05), Q(0.5), 0, 0, w.hover * 2
        s.vel_d = Q(0.2)  # still falling: not yet
        w.tick(60)
        assert w.pair.py.mode is Mode[start.split("_")[0]]
        s.vel_d = 0
        w.until(lambda sp: sp.mode == Mode.LANDED, 5)
        w.until(lambda sp: sp.mode == Mode.DISARMED, 10)


def test_parameter_variants_alike(c_twin):
    """No battery sensor, a tight geofence (the square outside it), zero hold times."""
    w = bring(World(c_twin, Params({"batt.source": 0})), "HOLD")
    assert w.pair.py.faults & H["BATTERY_UNMONITORED"]
    w.st.battery_v = Q(3.0)  # ignored
    w.tick(200)
    assert w.pair.py.mode is Mode.HOLD
    p = Params({"cmd.max_alt": 3.0, "cmd.max_radius": 5.0, "cmd.landed_time_ms": 0})
    w = bring(World(c_twin, p, dt_us=100 * MS, tau_s=0.4), "HOLD")
    assert w.cmd("start_mission", "square") is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(3.6), Q(3.6), Q(-3.0)) is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(3.0), Q(4.0), -Q(3.0) - 1) is Result.INVALID_ARGUMENT
    assert w.cmd("goto_q16", Q(3.0), Q(4.0), Q(-3.0)) is Result.ACCEPTED  # on the fence
    w.tick(100)
    p = Params({"cmd.battery_debounce_ms": 0, "cmd.link_loss_land_ms": 0})
    w = bring(World(c_twin, p), "HOLD")
    w.link = False
    w.until(lambda sp: sp.vel_d != 0, 5)
    w.st.battery_v = Q(6.7)
    w.tick()
    assert w.pair.py.failsafe is Failsafe.BATTERY_LOW
    w.until(lambda sp: sp.mode == Mode.DISARMED, 60)


# -- random and adversarial sequences -----------------------------------------------------------

P0 = Params()
HOVER = Q(P0.hover_throttle)
_ALT = [Q(P0["cmd.min_alt"]), Q(P0["cmd.max_alt"]), Q(P0["cmd.takeoff_alt"])]
ALT = st.one_of(
    st.none(),
    st.sampled_from([*_ALT, _ALT[0] - 1, _ALT[1] + 1, 0, -1, *I32, Q(3.0)]),
    st.integers(*I32),
    st.integers(Q(-1), Q(40)),
)
_R = Q(P0["cmd.max_radius"])
COORD = st.one_of(
    st.sampled_from([0, _R, -_R, _R + 1, -_R - 1, *I32, Q(70.0), Q(71.0), 1, -1]),
    st.integers(Q(-20), Q(20)),
    st.integers(*I32),
)
DOWN = st.one_of(
    st.sampled_from([-_ALT[0], -_ALT[1], -_ALT[0] + 1, -_ALT[1] - 1, 0, *I32]),
    st.integers(Q(-10), Q(-0.3)),
    st.integers(*I32),
)
YAW = st.one_of(
    st.none(), st.sampled_from([fx.PI, -fx.PI, fx.PI + 1, -fx.PI - 1, 0]), st.integers(*I32)
)
SPEED = st.one_of(
    st.none(),
    st.sampled_from([Q(0.1), Q(10.0), Q(0.1) - 1, Q(10.0) + 1, 0, -1, *I32, Q(2.0)]),
    st.integers(Q(0.05), Q(11)),
)
WP = st.tuples(COORD, COORD, DOWN)
METRES = st.one_of(
    st.floats(-30, 30),
    st.sampled_from([100.0, -100.0, 100.0005, 0.5, -0.5, -30.0, -30.0005, 1e13, 0.0]),
    st.sampled_from([math.nan, math.inf, -math.inf]),
    st.integers(-40, 40),
)
SI_WP = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-10, -0.5)) | st.tuples(
    METRES, METRES, METRES
)
FIRST = st.one_of(
    st.integers(0, UPLOAD_MAX_WAYPOINTS + 1), st.sampled_from([MISSION_RESUME, -1, *I32])
)

COMMAND = st.one_of(
    st.tuples(st.sampled_from(["arm", "disarm", "land", "abort", "reset"])),
    st.tuples(st.just("takeoff_q16"), ALT),
    st.tuples(st.just("goto_q16"), COORD, COORD, DOWN, YAW, SPEED),
    st.tuples(
        st.just("goto_q16"),
        st.integers(Q(-5), Q(5)),
        st.integers(Q(-5), Q(5)),
        st.integers(Q(-4), Q(-1)),
        st.none(),
        st.none(),
    ),
    st.tuples(st.just("start_mission"), st.sampled_from([*MISSIONS, "nope", ""])),
    st.tuples(st.just("start_mission"), st.lists(SI_WP, max_size=MAX_WAYPOINTS + 1)),
    st.tuples(
        st.just("upload_mission_q16"),
        st.lists(WP, max_size=UPLOAD_MAX_WAYPOINTS + 1)
        | st.lists(
            st.tuples(*(st.integers(Q(-4), Q(4)),) * 2, st.integers(Q(-3), Q(-1))),
            min_size=1,
            max_size=4,
        ),
        SPEED,
        st.booleans(),
    ),
    st.tuples(st.just("start_uploaded"), FIRST),
    st.tuples(st.just("again")),  # the last command once more (ALREADY_IN_MODE)
)

STATE_FIELD = st.one_of(
    st.tuples(
        st.sampled_from(["pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "yaw", "thrust"]),
        st.one_of(st.sampled_from([*I32, 0, -1, 1]), st.integers(*I32)),
    ),
    st.tuples(
        st.just("pos_d"),
        st.sampled_from([0, Q(-0.05), Q(-0.2), Q(-0.25), Q(-0.15), Q(-0.15) + 1, Q(-2), Q(0.3)]),
    ),
    st.tuples(
        st.sampled_from(["vel_n", "vel_e", "vel_d"]),
        st.sampled_from([0, Q(0.1), Q(0.1) - 1, -Q(0.1), -Q(0.1) + 1, Q(3)]),
    ),
    st.tuples(
        st.just("thrust"), st.sampled_from([0, HOVER, HOVER * 2, Q(0.8 * P0.hover_throttle)])
    ),
    st.tuples(
        st.just("battery_v"),
        st.sampled_from(
            [Q(8.0), Q(6.8), Q(6.8) - 1, Q(6.4), Q(6.4) - 1, 0, BATTERY_UNMONITORED, -5, *I32]
        ),
    ),
    st.tuples(
        st.just("health"),
        st.one_of(st.sampled_from([0, *H.values(), 0xFFFFFFFF]), st.integers(0, 0xFFFFFFFF)),
    ),
    st.tuples(st.just("gnss_ok"), st.sampled_from([0, 1, 2, -1, *I32])),
    st.tuples(
        st.just("link_rx_us"),
        st.one_of(st.sampled_from([LINK_NEVER, T_MAX]), st.integers(T_MIN, T_MAX)),
    ),
    # the time itself jumps (the next tick is dt after it)
    st.tuples(
        st.just("time"), st.one_of(st.integers(T_MIN, T_MAX), st.sampled_from([T_MIN, T_MAX]))
    ),
)

RUN = st.tuples(
    st.just("run"),
    st.one_of(st.sampled_from([1, 5, 25, 60, 250]), st.integers(1, 80)),
    st.sampled_from([20 * MS, 20 * MS, 100 * MS, 0, -5000, 1_500_000, 3 * 10**9]),
    st.booleans(),  # the plant follows
    st.booleans(),  # fresh ground packets
)

FLY = st.tuples(st.just("fly"), st.integers(0, 1 << 16))  # what an operator would do next
HEAL = st.tuples(st.just("heal"))  # nominal inputs again
STEP = st.one_of(
    RUN,
    FLY,
    st.tuples(st.just("set"), STATE_FIELD),
    st.tuples(st.just("cmd"), COMMAND),  # one branch (one_of would flatten COMMAND's)
    RUN,
    HEAL,
    FLY,
    st.tuples(st.just("set"), STATE_FIELD),
    RUN,
)

STARTS = ["DISARMED", "ARMED", "HOLD", "GOTO", "MISSION", "UPLOADED", "LANDING", "ABORT",
          "FAILSAFE_LINK", "FAILSAFE_GNSS", "FAILSAFE_BATTERY"]  # fmt: skip
PARAMS = [
    {},
    {"batt.source": 0},
    {"cmd.max_alt": 3.0, "cmd.max_radius": 5.0, "cmd.landed_time_ms": 0},
    {"cmd.battery_debounce_ms": 0, "cmd.link_loss_land_ms": 0, "cmd.link_timeout_ms": 100},
    {"cmd.waypoint_radius": 10.0, "cmd.climb_rate": 5.0, "cmd.land_rate": 0.05},
]


@dataclass
class Driver:
    """Runs a sequence of steps on a world: ``again`` repeats the last command; ``fly k``
    is the command an operator would give in the mode (the k-th of a few); ``heal`` gives
    nominal inputs again (the estimate on the setpoint, a good battery, no fault, a fix,
    the link)."""

    w: World
    last: tuple = ("arm",)

    def fly(self, k: int) -> tuple:
        m = self.w.pair.py.mode
        if m is Mode.DISARMED:
            return ("reset",) if self.w.pair.py.faults & H["BATTERY_LOW"] else ("arm",)
        if m in (Mode.ARMED, Mode.LANDED):
            return ("takeoff_q16", None if k % 3 else Q(3.0))
        if m is Mode.TAKEOFF:
            return ("takeoff_q16", Q(2.0) + k % 2)
        if m is Mode.ABORT:
            return ("land",)
        return [
            ("goto_q16", Q(k % 9 - 4), Q(k % 5 - 2), Q(-1.5 - k % 3), None, None),
            ("start_mission", "square"),
            ("upload_mission_q16", [(Q(2), 0, Q(-2)), (Q(2), Q(2), Q(-2.5))], None, k & 8 > 0),
            ("start_uploaded", MISSION_RESUME if k & 16 else k % 3),
            ("land",),
            ("abort",) if k & 32 else ("goto_q16", 0, 0, Q(-2), None, Q(3)),
            ("start_mission", [(1.0, 0.0, -2.0), (1.0, 1.0, -2.5)]),
        ][k % 7]

    def heal(self) -> None:
        w, s, sp = self.w, self.w.st, self.w.sp
        s.pos_n, s.pos_e, s.pos_d = (0, 0, 0) if sp.motors_cut else (sp.pos_n, sp.pos_e, sp.pos_d)
        s.vel_n = s.vel_e = s.vel_d = s.yaw = 0
        s.battery_v, s.health, s.gnss_ok, s.thrust = Q(8.0), 0, 1, w.hover
        w.plant = w.link = True
        w.dt = 20 * MS

    def run(self, step: tuple) -> None:
        kind = step[0]
        w = self.w
        if kind == "heal":
            self.heal()
        elif kind == "run":
            _, n, dt, plant, link = step
            w.dt, w.plant, w.link = dt, plant, link
            w.tick(n)
        elif kind == "set":
            name, value = step[1]
            if name == "time":
                w.t = value
            else:
                setattr(w.st, name, value)
        else:
            if kind == "cmd":
                step = step[1]
            if step[0] == "again":
                step = self.last
            elif kind == "fly":
                step = self.fly(step[1])
            self.last = step
            w.cmd(*step)


@settings(
    max_examples=250,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    start=st.sampled_from(STARTS),
    params=st.sampled_from(range(len(PARAMS))),
    t0=st.sampled_from([0, 1 << 40, -(1 << 40), T_MAX - 600 * S]),
    steps=st.lists(STEP, min_size=10, max_size=50),
)
def test_random_and_adversarial_sequences_c_equals_python(c_twin, start, params, t0, steps):
    w = World(c_twin, Params(PARAMS[params]), t0=t0)
    bring(w, start, strict=False)
    before = w.pair.step
    d = Driver(w)
    for step in steps:
        d.run(step)
    # every tick and every command was compared
    ticks = sum(s[1] for s in steps if s[0] == "run")
    commands = sum(1 for s in steps if s[0] in ("cmd", "fly"))
    assert w.pair.step - before == ticks + commands


def _random_step(rnd: random.Random, w: World) -> tuple:
    k = rnd.random()
    if k < 0.1:
        return _random_command(rnd)
    if k < 0.2:
        return ("fly", rnd.getrandbits(16))
    if k < 0.25:
        return ("heal",)
    if k < 0.37:
        return ("set", _random_field(rnd))
    if k < 0.375:
        return ("set", ("time", rnd.randint(T_MIN, T_MAX)))
    dt = rnd.choice([20 * MS] * 12 + [100 * MS, 0, -5000, 1_500_000, 3 * 10**9])
    return ("run", rnd.randint(1, 30), dt, rnd.random() < 0.8, rnd.random() < 0.85)


def _random_command(rnd: random.Random) -> tuple:
    q = lambda lo, hi: rnd.randint(Q(lo), Q(hi))  # noqa: E731
    edge = lambda: rnd.choice([*I32, 0, -1, _R, -_R, _R + 1, fx.PI, -fx.PI - 1])  # noqa: E731
    k = rnd.randrange(10)
    if k < 3:
        return (rnd.choice(["arm", "disarm", "land", "abort", "arm", "reset" if k else "arm"]),)
    if k == 3:
        return ("takeoff_q16", rnd.choice([None, q(0, 35), edge(), *_ALT]))
    if k == 4:
        yaw = rnd.choice([None, None, q(-4, 4), edge()])
        speed = rnd.choice([None, None, q(0, 11), edge()])
        wp = [q(-20, 20), q(-20, 20), q(-10, 0)]
        if rnd.random() < 0.3:
            wp[rnd.randrange(3)] = edge()
        return ("goto_q16", *wp, yaw, speed)
    if k == 5:
        return ("start_mission", rnd.choice([*MISSIONS, "nope"]))
    if k == 6:
        n = rnd.choice([0, 1, 2, 5, MAX_WAYPOINTS, MAX_WAYPOINTS + 1])
        wps = [(rnd.uniform(-20, 20), rnd.uniform(-20, 20), rnd.uniform(-10, -0.5))
               for _ in range(n)]  # fmt: skip
        if wps and rnd.random() < 0.3:
            wps[rnd.randrange(n)] = (rnd.choice([math.nan, 1e13, 200.0, 0.2]), 0.0, -2.0)
        return ("start_mission", wps)
    if k == 7:
        n = rnd.choice([0, 1, 3, UPLOAD_MAX_WAYPOINTS, UPLOAD_MAX_WAYPOINTS + 1])
        wps = [(q(-10, 10), q(-10, 10), q(-5, -1)) for _ in range(n)]
        if wps and rnd.random() < 0.2:
            wps[0] = (edge(), 0, Q(-2))
        return ("upload_mission_q16", wps, rnd.choice([None, q(0, 11)]), rnd.random() < 0.5)
    if k == 8:
        return ("start_uploaded", rnd.choice([MISSION_RESUME, 0, 1, 2, 16, -1, *I32]))
    return ("again",)


def _random_field(rnd: random.Random) -> tuple:
    name = rnd.choice(
        ["pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "yaw", "thrust",
         "battery_v", "battery_v", "health", "gnss_ok", "link_rx_us"]
    )  # fmt: skip
    if name == "battery_v":
        return name, rnd.choice([Q(8.0), Q(8.0), Q(6.7), Q(6.3), 0, BATTERY_UNMONITORED, -7])
    if name == "health":
        bits = [H["BARO_FAULT"], H["MAG_FAULT"], H["GNSS_FAULT"], H["ESTIMATOR_FAULT"]]
        return name, rnd.choice([0, 0, *bits, 0xFFFFFFFF, rnd.getrandbits(32)])
    if name == "gnss_ok":
        return name, rnd.choice([0, 1, 1, 7])
    if name == "link_rx_us":
        return name, rnd.choice([LINK_NEVER, rnd.randint(T_MIN, T_MAX)])
    return name, rnd.choice([rnd.randint(*I32), 0, Q(-0.05), Q(-2), Q(0.05), *I32])


def test_seeded_random_runs_c_equal_python(c_twin):
    """Longer runs than hypothesis draws: 44 runs of 400 steps from every start mode."""
    rnd = random.Random(15)
    total = 0
    for run in range(44):
        w = World(
            c_twin,
            Params(PARAMS[run % len(PARAMS)]),
            dt_us=rnd.choice([20 * MS, 100 * MS]),
            tau_s=rnd.choice([None, 0.5]),
            t0=rnd.choice([0, 1 << 40, T_MIN + S]),
        )
        bring(w, STARTS[run % len(STARTS)], strict=False)
        d = Driver(w)
        for _ in range(400):
            d.run(_random_step(rnd, w))
        total += w.pair.step
    assert total > 150_000


# -- the 32-bit freestanding build and undefined behaviour -----------------------------------------

UB_SCRIPT = """
import random, sys
sys.path[:0] = [sys.argv[1]]
import test_c_commander as t
from sim_bridge.studies import ctwin
twin = ctwin.build(None, ("-fsanitize=undefined", "-fsanitize-undefined-trap-on-error"))
rnd = random.Random(16)
steps = 0
for run in range(12):
    w = t.World(twin, t.Params(t.PARAMS[run % len(t.PARAMS)]), t0=rnd.choice([t.T_MIN, t.T_MAX]))
    t.bring(w, t.STARTS[run % len(t.STARTS)], strict=False)
    d = t.Driver(w)
    for _ in range(300):
        d.run(t._random_step(rnd, w))
    steps += w.pair.step
print("no trap", steps > 10000)
"""


def test_no_undefined_behaviour_on_the_edges_of_the_domain(c_twin):
    """A -fsanitize=undefined build (trapping) runs random edge sequences from the ends of
    the time domain, compared with Python as everywhere here."""
    here = str(Path(__file__).resolve().parent)
    r = subprocess.run(
        [sys.executable, "-c", UB_SCRIPT, here], capture_output=True, text=True, check=False
    )
    assert (r.returncode, r.stdout.strip()) == (0, "no trap True"), r.stderr[-3000:]
