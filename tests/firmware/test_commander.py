"""firmware_ref.commander: modes, every transition and refusal, failsafe timing, the square
mission, ABORT, landed detection, and invariants over random command/state sequences."""

from __future__ import annotations

import itertools
import math
import random

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from firmware_ref import fixed as fx
from firmware_ref import units
from firmware_ref.commander import (
    BATTERY_UNMONITORED,
    FLEET_RESULT,
    FLIGHT_FAULTS,
    FLYING_MODES,
    GROUND_MODES,
    LINK_NEVER,
    MAX_WAYPOINTS,
    MISSION_RESUME,
    MISSIONS,
    PREARM_FAULTS,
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

Q = fx.from_float


def QM(x: float) -> int:
    """An SI length or speed as the commander takes it: through whole mm, as the radio."""
    return units.mm_to_q16(units.si_to_mm(x))


def QR(x: float) -> int:
    """An SI angle as the commander takes it: through whole centidegrees."""
    return units.cdeg_to_q16(units.si_to_cdeg(x))


P = Params()
HOVER = Q(P.hover_throttle)
CUT = Q(P["cmd.motor_cut_alt"])
H = fleet.HEALTH_BITS
MS = 1000
S = 1_000_000
INT32 = (fx.INT32_MIN, fx.INT32_MAX)


def m(x: int) -> float:
    return fx.to_float(x)


class Rig:
    """A commander, its input State, and a plant that follows the setpoint.

    The plant is either perfect (the estimate becomes the setpoint) or a first-order lag
    with time constant ``tau_s``; the ground is at d = ``ground`` (NED, Q16); with the motors
    cut the drone drops to the ground. Velocities are differenced; thrust is hover minus a
    little for a setpoint below the drone (what the altitude loop does).
    """

    def __init__(self, params: Params | None = None, dt_us: int = 20 * MS, tau_s=None):
        self.p = params if params is not None else P
        self.c = Commander(self.p)
        self.st = State(battery_v=Q(8.0), gnss_ok=1, link_rx_us=0, thrust=HOVER)
        self.t = 0
        self.dt = dt_us
        self.link = True
        self.plant = True
        self.k = None if tau_s is None else Q(dt_us / S / tau_s)
        self.ground = 0
        self.sp = self.c.setpoint

    def tick(self, n: int = 1) -> Setpoint:
        for _ in range(n):
            self.t += self.dt
            if self.link:
                self.st.link_rx_us = self.t
            self.sp = self.c.update(self.t, self.st)
            if self.plant:
                self._move(self.sp)
        return self.sp

    def until(self, pred, limit_s: float = 200.0) -> Setpoint:
        for _ in range(int(limit_s * S / self.dt)):
            sp = self.tick()
            if pred(sp):
                return sp
        raise AssertionError("condition not reached")

    def _move(self, sp: Setpoint) -> None:
        s = self.st
        if sp.motors_cut:
            if sp.mode != Mode.DISARMED or s.pos_d > -CUT:
                s.pos_d = max(s.pos_d, self.ground)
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
        new[2] = min(new[2], self.ground)
        s.pos_n, s.pos_e, s.pos_d = new
        s.vel_n, s.vel_e, s.vel_d = (
            fx.muldiv(fx.sub(a, b), S, self.dt) for a, b in zip(new, old, strict=True)
        )
        s.thrust = max(0, fx.sub(HOVER, fx.mul(Q(0.05), fx.sub(sp.pos_d, new[2]))))


def rig_in(name: str, **kw) -> Rig:
    """A rig brought to a mode (or failsafe) by the commands and inputs that lead there."""
    r = Rig(**kw)
    r.tick()
    if name == "DISARMED":
        return r
    assert r.c.arm() is Result.ACCEPTED
    r.tick()
    if name == "ARMED":
        return r
    assert r.c.takeoff(2.0) is Result.ACCEPTED
    r.tick(5)
    if name == "TAKEOFF":
        assert r.c.mode is Mode.TAKEOFF
        return r
    r.until(lambda sp: sp.mode == Mode.HOLD)
    if name == "HOLD":
        return r
    if name == "GOTO":
        assert r.c.goto(5.0, 0.0, -2.0) is Result.ACCEPTED
    elif name == "MISSION":
        assert r.c.start_mission("square") is Result.ACCEPTED
    elif name in ("LANDING", "LANDED"):
        assert r.c.land() is Result.ACCEPTED
    elif name == "ABORT":
        assert r.c.abort() is Result.ACCEPTED
    elif name == "FAILSAFE_LINK":
        r.link = False
    elif name == "FAILSAFE_BATTERY":
        r.st.battery_v = Q(6.6)
    elif name == "FAILSAFE_GNSS":
        r.st.gnss_ok = 0
    elif name == "FAILSAFE_SENSOR":
        r.st.health = H["BARO_FAULT"]
    else:
        raise ValueError(name)
    if name.startswith("FAILSAFE"):
        r.until(lambda sp: sp.mode == Mode.FAILSAFE, 20)
    elif name == "LANDED":
        r.until(lambda sp: sp.mode == Mode.LANDED)
    else:
        r.tick(5)
    return r


# -- codes -----------------------------------------------------------------------------------


def test_results_are_the_fleet_ack_result_codes_one_to_one():
    fleet_name = {
        "ACCEPTED": "ACCEPTED",
        "ALREADY_IN_MODE": "ALREADY_IN_MODE",
        "NOT_ARMED": "NOT_ARMED",
        "BATTERY_LOW": "LOW_BATTERY",
        "NO_GNSS_FIX": "NO_GNSS_FIX",
        "BUSY": "BUSY",
        "INVALID_ARGUMENT": "INVALID_ARGUMENT",
        "ALREADY_FLYING": "IN_FLIGHT",
        "NOT_FLYING": "NOT_FLYING",
        "IN_FAILSAFE": "FAILSAFE_ACTIVE",
        "SENSOR_UNHEALTHY": "PREARM_FAILED",
    }
    assert {r.name for r in Result} == set(fleet_name)
    for r in Result:
        assert fleet.RESULT_NAMES[int(r)] == fleet_name[r.name]
        assert FLEET_RESULT[r] == int(r)
    assert len({int(r) for r in Result}) == len(Result)
    # the two codes the commander never answers belong to the radio endpoint
    unused = set(fleet.RESULT_NAMES) - {int(r) for r in Result}
    assert unused == {fleet.UNSUPPORTED, fleet.STALE_COMMAND}
    assert Result.ACCEPTED.ok and Result.ALREADY_IN_MODE.ok and not Result.BUSY.ok


def test_mode_codes_match_the_fleet_telemetry_codes():
    fleet_name = {"LANDING": "LAND"}
    for mode in Mode:
        if int(mode) in fleet.MODE_NAMES:
            assert fleet.MODE_NAMES[int(mode)] == fleet_name.get(mode.name, mode.name)
    assert all(int(md) in fleet.MODE_NAMES for md in Mode)
    assert set(Mode) == GROUND_MODES | FLYING_MODES and not GROUND_MODES & FLYING_MODES


# -- the transition table ------------------------------------------------------------------

COMMANDS = {
    "arm": lambda c: c.arm(),
    "disarm": lambda c: c.disarm(),
    "takeoff": lambda c: c.takeoff(3.0),
    "land": lambda c: c.land(),
    "abort": lambda c: c.abort(),
    "goto": lambda c: c.goto(5.0, 5.0, -3.0),
    "mission": lambda c: c.start_mission("square"),
}
R, MD = Result, Mode
AIRBORNE_COMMON = {
    "arm": (R.ALREADY_FLYING, None),
    "disarm": (R.ALREADY_FLYING, None),
    "takeoff": (R.ALREADY_FLYING, None),
    "land": (R.ACCEPTED, MD.LANDING),
    "abort": (R.ACCEPTED, MD.ABORT),
    "goto": (R.ACCEPTED, MD.GOTO),
    "mission": (R.ACCEPTED, MD.MISSION),
}
ON_GROUND_ARMED = {
    "arm": (R.ALREADY_IN_MODE, None),
    "disarm": (R.ACCEPTED, MD.DISARMED),
    "takeoff": (R.ACCEPTED, MD.TAKEOFF),
    "land": (R.NOT_FLYING, None),
    "abort": (R.NOT_FLYING, None),
    "goto": (R.NOT_FLYING, None),
    "mission": (R.NOT_FLYING, None),
}
FAILSAFE_BLOCKED = {
    **AIRBORNE_COMMON,
    "goto": (R.IN_FAILSAFE, None),
    "mission": (R.IN_FAILSAFE, None),
}
# start → command → (result, mode afterwards; None = unchanged)
TABLE = {
    "DISARMED": {
        "arm": (R.ACCEPTED, MD.ARMED),
        "disarm": (R.ALREADY_IN_MODE, None),
        "takeoff": (R.NOT_ARMED, None),
        "land": (R.NOT_FLYING, None),
        "abort": (R.NOT_FLYING, None),
        "goto": (R.NOT_ARMED, None),
        "mission": (R.NOT_ARMED, None),
    },
    "ARMED": ON_GROUND_ARMED,
    "LANDED": ON_GROUND_ARMED,
    "TAKEOFF": {**AIRBORNE_COMMON, "takeoff": (R.ACCEPTED, None)},  # a new target
    "HOLD": AIRBORNE_COMMON,
    "GOTO": AIRBORNE_COMMON,
    "MISSION": {**AIRBORNE_COMMON, "mission": (R.ALREADY_IN_MODE, None)},
    "LANDING": {**AIRBORNE_COMMON, "land": (R.ALREADY_IN_MODE, None)},
    "ABORT": {
        "arm": (R.ALREADY_FLYING, None),
        "disarm": (R.ALREADY_FLYING, None),
        "takeoff": (R.BUSY, None),
        "land": (R.BUSY, None),
        "abort": (R.ALREADY_IN_MODE, None),
        "goto": (R.BUSY, None),
        "mission": (R.BUSY, None),
    },
    "FAILSAFE_LINK": AIRBORNE_COMMON,  # the command is the link coming back
    "FAILSAFE_BATTERY": FAILSAFE_BLOCKED,
    "FAILSAFE_GNSS": FAILSAFE_BLOCKED,
    "FAILSAFE_SENSOR": FAILSAFE_BLOCKED,
}
START_MODE = {
    "FAILSAFE_LINK": (MD.FAILSAFE, Failsafe.LINK_LOSS),
    "FAILSAFE_BATTERY": (MD.FAILSAFE, Failsafe.BATTERY_LOW),
    "FAILSAFE_GNSS": (MD.FAILSAFE, Failsafe.GNSS_LOSS),
    "FAILSAFE_SENSOR": (MD.FAILSAFE, Failsafe.SENSOR),
}
CASES = [(start, cmd, *TABLE[start][cmd]) for start in TABLE for cmd in COMMANDS]


def start_mode(start: str) -> tuple[Mode, Failsafe]:
    return START_MODE[start] if start in START_MODE else (Mode[start], Failsafe.NONE)


def test_the_table_covers_every_mode_and_command():
    covered = {start_mode(s)[0] for s in TABLE}
    assert covered == set(Mode)
    assert all(set(row) == set(COMMANDS) for row in TABLE.values())


@pytest.mark.parametrize(("start", "cmd", "result", "after"), CASES)
def test_transition_table(start, cmd, result, after):
    r = rig_in(start)
    mode, cause = start_mode(start)
    assert (r.c.mode, r.c.failsafe) == (mode, cause)
    before = r.c.setpoint.as_tuple()
    got = COMMANDS[cmd](r.c)
    expected_mode = mode if after is None else after
    assert (got, r.c.mode) == (result, expected_mode)
    if not got.ok:
        assert r.c.setpoint.as_tuple() == before  # a refusal changes nothing
    r.tick()  # the new mode holds on the next tick (no immediate re-entry into a failsafe)
    if expected_mode is not Mode.ABORT:
        assert r.c.mode is expected_mode
    if start == "FAILSAFE_BATTERY" and got is Result.IN_FAILSAFE:
        assert r.c.detail & H["BATTERY_LOW"]


# -- every refusal reason, with its trigger ----------------------------------------------------


@pytest.mark.parametrize(
    ("call", "why"),
    [
        (lambda c: c.goto(math.nan, 0, -2), "NaN north"),
        (lambda c: c.goto(0, -math.inf, -2), "inf east"),
        (lambda c: c.goto(0, 0, 0.5), "under ground"),
        (lambda c: c.goto(0, 0, -30.5), "above cmd.max_alt"),
        (lambda c: c.goto(100.5, 0, -2), "north beyond cmd.max_radius"),
        (lambda c: c.goto(71, 71, -2), "radius 100.4 m beyond cmd.max_radius"),
        (lambda c: c.goto(1, 1, -2, yaw=3.2), "yaw beyond π"),
        (lambda c: c.goto(1, 1, -2, speed=0.0), "zero speed"),
        (lambda c: c.goto(1, 1, -2, speed=10.5), "speed above the cmd.mission_speed range"),
        (lambda c: c.goto(None, 1, -2), "None"),
        (lambda c: c.start_mission("circle"), "unknown mission"),
        (lambda c: c.start_mission([]), "empty"),
        (lambda c: c.start_mission([(1, 1, -2)] * (MAX_WAYPOINTS + 1)), "too many"),
        (lambda c: c.start_mission([(1, 1)]), "two coordinates"),
        (lambda c: c.start_mission([(1, 1, -2), (1, 2, "x")]), "a string coordinate"),
        (lambda c: c.start_mission([(1, 1, -2), (200, 0, -2)]), "one outside the fence"),
        (lambda c: c.start_mission(5), "not a list"),
        (lambda c: c.start_mission([5, 6, 7]), "not waypoints"),
    ],
)
def test_invalid_arguments(call, why):
    r = rig_in("HOLD")
    assert call(r.c) is Result.INVALID_ARGUMENT, why
    assert r.c.mode is Mode.HOLD


@pytest.mark.parametrize(
    ("alt", "why"),
    [
        (math.nan, "NaN"),
        (math.inf, "inf"),
        (30.5, "above cmd.max_alt"),
        (0.2, "below cmd.min_alt"),
        (-2.0, "negative"),
        ("3", "a string"),
        (True, "a bool"),
        (10**400, "beyond float"),
    ],
)
@pytest.mark.parametrize("start", ["ARMED", "LANDED", "TAKEOFF"])
def test_invalid_takeoff_altitudes(start, alt, why):
    r = rig_in(start)
    assert r.c.takeoff(alt) is Result.INVALID_ARGUMENT, why
    assert r.c.mode is Mode[start]


def test_valid_edges_are_accepted():
    r = rig_in("HOLD")
    assert r.c.goto(100.0, 0.0, -30.0, yaw=-math.pi, speed=10.0) is Result.ACCEPTED
    assert r.c.start_mission([(0, 0, -0.5)] * MAX_WAYPOINTS) is Result.ACCEPTED
    r = rig_in("ARMED")
    assert r.c.takeoff(0.5) is Result.ACCEPTED


def test_arm_before_any_estimate_is_refused():
    c = Commander()
    assert c.arm() is Result.SENSOR_UNHEALTHY
    assert c.detail == H["ESTIMATOR_FAULT"] and c.mode is Mode.DISARMED


@pytest.mark.parametrize(
    "flag", ["BARO_FAULT", "MAG_FAULT", "GNSS_FAULT", "FC_LINK_LOST", "ESTIMATOR_FAULT"]
)
def test_prearm_faults_refuse_arm_and_takeoff(flag):
    r = rig_in("DISARMED")
    r.st.health = H[flag] | H["SCHEDULER_OVERRUN"]  # a bit the commander does not judge
    r.tick()
    assert r.c.arm() is Result.SENSOR_UNHEALTHY and r.c.detail == H[flag]
    r.st.health = 0
    r.tick()
    assert r.c.arm() is Result.ACCEPTED
    r.st.health = H[flag]
    r.tick()
    assert r.c.takeoff() is Result.SENSOR_UNHEALTHY and r.c.mode is Mode.ARMED


def test_unjudged_health_bits_do_not_refuse():
    r = rig_in("DISARMED")
    r.st.health = H["SCHEDULER_OVERRUN"] | H["IMPACT_DETECTED"]
    r.tick()
    assert r.c.arm() is Result.ACCEPTED and r.c.takeoff() is Result.ACCEPTED


def test_a_battery_without_a_sensor_arms_and_says_so_and_none_read_yet_is_busy():
    """0 V from the FC (SITL, an F411 without a divider) is "not monitored", not empty: the
    drone arms, the health flags say BATTERY_UNMONITORED and no battery failsafe fires. No
    reading yet answers BUSY (starting up); a real low voltage still refuses."""
    r = rig_in("DISARMED")
    r.st.battery_v = 0
    r.tick()
    assert r.c.arm() is Result.BUSY and r.c.mode is Mode.DISARMED
    r.st.battery_v = BATTERY_UNMONITORED
    r.tick()
    assert r.c.faults == H["BATTERY_UNMONITORED"]
    assert r.c.arm() is Result.ACCEPTED and r.c.takeoff(2.0) is Result.ACCEPTED
    r.tick(300)
    assert r.c.failsafe is Failsafe.NONE and r.c.mode is not Mode.FAILSAFE
    r = rig_in("DISARMED")
    r.st.battery_v = Q(6.0)  # a 2S pack at 3.0 V a cell
    r.tick()
    assert r.c.arm() is Result.BATTERY_LOW and r.c.detail == 6000
    assert not r.c.faults & H["BATTERY_UNMONITORED"]


def test_batt_source_none_ignores_the_voltage():
    r = Rig(Params({"batt.source": 0}))
    r.st.battery_v = Q(6.0)
    r.tick()
    assert r.c.faults == H["BATTERY_UNMONITORED"] and r.c.arm() is Result.ACCEPTED


def test_battery_low_refuses_arm_and_takeoff_at_once():
    r = rig_in("DISARMED")
    r.st.battery_v = Q(6.7)
    r.tick()
    assert r.c.arm() is Result.BATTERY_LOW and r.c.detail == 6699  # mV, truncated from Q16
    r = rig_in("ARMED")
    r.st.battery_v = Q(6.79)
    r.tick()
    assert r.c.takeoff() is Result.BATTERY_LOW and r.c.mode is Mode.ARMED


def test_no_gnss_fix_refuses_takeoff_and_goto():
    r = rig_in("ARMED")
    r.st.gnss_ok = 0
    r.tick()
    assert r.c.takeoff() is Result.NO_GNSS_FIX and r.c.mode is Mode.ARMED
    r = rig_in("HOLD")
    r.st.gnss_ok = 0
    r.tick()  # lost for 20 ms: not yet the failsafe
    assert r.c.mode is Mode.HOLD
    assert r.c.goto(1, 1, -2) is Result.NO_GNSS_FIX
    assert r.c.start_mission("square") is Result.NO_GNSS_FIX
    assert r.c.mode is Mode.HOLD


def test_sensor_and_battery_refuse_goto_while_landing():
    r = rig_in("LANDING")
    r.st.health = H["BARO_FAULT"]
    r.tick()
    assert r.c.mode is Mode.LANDING  # already landing: not interrupted
    assert r.c.goto(1, 1, -2) is Result.SENSOR_UNHEALTHY and r.c.detail == H["BARO_FAULT"]
    r = rig_in("LANDING")
    r.st.battery_v = Q(6.5)
    r.tick(101)
    assert r.c.mode is Mode.LANDING
    assert r.c.start_mission("square") is Result.BATTERY_LOW and r.c.detail == 6500


def test_mag_fault_is_tolerated_in_flight():
    r = rig_in("HOLD")
    r.st.health = H["MAG_FAULT"]
    r.tick(100)
    assert r.c.mode is Mode.HOLD
    assert r.c.goto(3, 0, -2) is Result.ACCEPTED


def test_idempotent_retries_answer_already_in_mode():
    r = rig_in("TAKEOFF")
    assert r.c.takeoff(2.0) is Result.ALREADY_IN_MODE
    assert r.c.takeoff(2.5) is Result.ACCEPTED
    r = rig_in("HOLD")
    assert r.c.goto(3, 4, -2, yaw=0.5) is Result.ACCEPTED
    assert r.c.goto(3, 4, -2, yaw=0.5) is Result.ALREADY_IN_MODE
    assert r.c.goto(3, 4, -2) is Result.ALREADY_IN_MODE  # yaw kept = the same
    assert r.c.goto(3, 4, -2, speed=2.0) is Result.ACCEPTED
    wps = [(1, 0, -2), (1, 1, -2)]
    assert r.c.start_mission(wps) is Result.ACCEPTED
    assert r.c.start_mission(list(wps)) is Result.ALREADY_IN_MODE
    assert r.c.start_mission(wps[:1]) is Result.ACCEPTED


def test_every_result_is_produced():
    seen = {result for _, _, result, _ in CASES}
    r = rig_in("ARMED")
    seen.add(r.c.takeoff(99.0))
    r.st.gnss_ok = 0
    r.tick()
    seen.add(r.c.takeoff())
    r.st.battery_v = Q(6.0)
    r.tick()
    seen.add(r.c.takeoff())
    r.st.health = H["BARO_FAULT"]
    r.tick()
    seen.add(r.c.takeoff())
    assert seen == set(Result)


def test_abort_is_never_refused_and_disarm_always_refused_airborne():
    for start in ["TAKEOFF", "HOLD", "GOTO", "MISSION", "LANDING", "ABORT", *START_MODE]:
        r = rig_in(start)
        assert r.c.disarm() is Result.ALREADY_FLYING
        assert r.c.abort().ok and r.c.mode is Mode.ABORT


# -- failsafe timing -------------------------------------------------------------------------


def test_link_loss_holds_then_lands_at_the_exact_timeouts():
    r = rig_in("HOLD")
    last = r.t
    r.link = False
    hold_at = r.sp.as_tuple()
    r.tick((1500 * MS) // r.dt - 1)
    assert r.t == last + 1480 * MS and r.c.mode is Mode.HOLD
    assert not r.c.faults & H["GROUND_LINK_LOST"]
    sp = r.tick()
    assert r.t == last + 1500 * MS
    assert (sp.mode, sp.failsafe) == (Mode.FAILSAFE, Failsafe.LINK_LOSS)
    assert r.c.faults & H["GROUND_LINK_LOST"]
    assert (sp.pos_n, sp.pos_e, sp.pos_d, sp.vel_d) == (*hold_at[2:5], 0)
    # the link comes back half-way: the drone stays in its failsafe hold
    r.tick((5000 * MS) // r.dt)
    r.link = True
    r.tick((5000 * MS) // r.dt - 1)
    assert r.t == last + 11_480 * MS
    assert (r.sp.mode, r.sp.vel_d, r.sp.pos_d) == (Mode.FAILSAFE, 0, hold_at[4])
    assert not r.c.faults & H["GROUND_LINK_LOST"]
    sp = r.tick()
    assert r.t == last + 11_500 * MS
    assert (sp.mode, sp.failsafe, sp.vel_d) == (Mode.FAILSAFE, Failsafe.LINK_LOSS, Q(0.4))
    d0 = sp.pos_d
    sp = r.tick(50)
    assert sp.pos_d - d0 == pytest.approx(Q(0.4), abs=1)  # 0.4 m/s for 1 s
    # ... until the operator commands again
    assert r.c.goto(0, 0, -2) is Result.ACCEPTED
    r.tick(10)
    assert r.c.mode is Mode.GOTO


def test_link_loss_landing_is_timed_from_the_last_packet_not_the_noticing_tick():
    p = Params({"cmd.link_loss_land_ms": 10_050})
    r = rig_in("HOLD", params=p, dt_us=100 * MS)
    r.link = False
    last = r.st.link_rx_us = r.t - 60 * MS  # the last packet 60 ms before this tick
    start = r.t
    r.until(lambda sp: sp.mode == Mode.FAILSAFE, 5)
    assert r.t == start + 1500 * MS  # first tick at or after last + 1.44 s
    r.until(lambda sp: sp.vel_d != 0, 20)
    assert r.t - last == 11_560 * MS  # first tick at or after last + 11.55 s
    assert r.t - start == 11_500 * MS  # (from the noticing tick it would be 11.6 s)


def test_an_accepted_command_counts_as_a_ground_packet():
    r = rig_in("HOLD")
    r.link = False
    r.tick(70)  # 1.4 s without packets
    assert r.c.goto(1, 0, -2) is Result.ACCEPTED
    r.tick(74)  # 1.48 s after the command
    assert r.c.mode is Mode.GOTO
    r.tick()
    assert (r.c.mode, r.c.failsafe) == (Mode.FAILSAFE, Failsafe.LINK_LOSS)


def test_link_loss_does_not_interrupt_landing_or_abort():
    for start in ("LANDING", "ABORT"):
        r = rig_in("ARMED")
        assert r.c.takeoff(5.0) is Result.ACCEPTED
        r.until(lambda sp: sp.mode == Mode.HOLD)
        assert (r.c.land() if start == "LANDING" else r.c.abort()) is Result.ACCEPTED
        r.link = False
        r.tick(80)  # 1.6 s: the link is lost; ABORT is still 3 m up
        assert r.c.mode is Mode[start] and r.c.faults == H["GROUND_LINK_LOST"]


def test_gnss_loss_holds_altitude_then_descends_slowly():
    r = rig_in("HOLD")
    r.st.gnss_ok = 0
    lost = r.t + r.dt
    before = r.sp.as_tuple()
    r.tick(50)  # lost for 0.98 s
    assert r.t == lost + 980 * MS
    assert r.sp.mode == Mode.HOLD and r.sp.xy_control == 1 and r.sp.as_tuple() == before
    sp = r.tick()
    assert r.t == lost + 1000 * MS
    assert (sp.mode, sp.failsafe, sp.xy_control) == (Mode.FAILSAFE, Failsafe.GNSS_LOSS, 0)
    assert sp.vel_d == Q(0.2)
    d0 = sp.pos_d
    sp = r.tick(250)
    assert sp.pos_d - d0 == pytest.approx(5 * Q(0.2), abs=1)  # 5 s at 0.2 m/s (Q16: 13107.2)
    assert (sp.pos_n, sp.pos_e) == before[2:4]
    # a fix back: horizontal control returns, the failsafe stays until commanded
    r.st.gnss_ok = 1
    sp = r.tick()
    assert (sp.mode, sp.xy_control) == (Mode.FAILSAFE, 1)
    assert r.c.goto(0, 0, -2) is Result.ACCEPTED


def test_gnss_fault_flag_counts_as_no_fix():
    r = rig_in("HOLD")
    r.st.health = H["GNSS_FAULT"]
    r.tick(51)
    assert (r.c.mode, r.c.failsafe) == (Mode.FAILSAFE, Failsafe.GNSS_LOSS)


def test_gnss_loss_while_landing_switches_the_horizontal_loops_off_only():
    r = rig_in("LANDING")
    r.st.gnss_ok = 0
    sp = r.tick(51)
    assert (sp.mode, sp.xy_control, sp.vel_d) == (Mode.LANDING, 0, Q(0.4))


def test_battery_low_is_debounced_against_sag():
    r = rig_in("HOLD")
    r.st.battery_v = Q(6.7)
    first_low = r.t + r.dt
    r.tick(95)  # 1.88 s below
    r.st.battery_v = Q(6.9)  # one sample above: the debounce restarts
    r.tick()
    r.st.battery_v = Q(6.7)
    restart = r.t + r.dt
    r.tick(100)
    assert r.t == restart + 1980 * MS and r.c.mode is Mode.HOLD and r.c.faults == 0
    sp = r.tick()
    assert r.t == restart + 2000 * MS and r.t > first_low + 2000 * MS
    assert (sp.mode, sp.failsafe, sp.vel_d) == (Mode.FAILSAFE, Failsafe.BATTERY_LOW, Q(0.4))
    assert r.c.faults == H["BATTERY_LOW"]
    r.st.battery_v = Q(8.0)  # recovered under low load: still latched
    r.tick(10)
    assert r.c.failsafe is Failsafe.BATTERY_LOW and r.c.goto(0, 0, -2) is Result.IN_FAILSAFE


def test_periodic_sag_shorter_than_the_debounce_never_triggers():
    r = rig_in("HOLD")
    for _ in range(20):
        r.st.battery_v = Q(6.5)
        r.tick(95)
        r.st.battery_v = Q(7.2)
        r.tick(5)
    assert r.c.mode is Mode.HOLD and r.c.faults == 0


def test_critical_battery_lands_at_once_and_pre_empts_other_failsafes():
    r = rig_in("HOLD")
    r.st.battery_v = Q(6.3)
    sp = r.tick()
    assert (sp.mode, sp.failsafe, sp.vel_d) == (Mode.FAILSAFE, Failsafe.BATTERY_CRITICAL, Q(0.4))
    assert r.c.faults == H["BATTERY_LOW"] | H["BATTERY_CRITICAL"]
    for start in ("FAILSAFE_LINK", "FAILSAFE_GNSS", "FAILSAFE_SENSOR", "FAILSAFE_BATTERY"):
        r = rig_in(start)
        r.st.battery_v = Q(6.3)
        sp = r.tick()
        assert (sp.mode, sp.failsafe, sp.vel_d) == (
            Mode.FAILSAFE,
            Failsafe.BATTERY_CRITICAL,
            Q(0.4),
        )


def test_escalation_keeps_the_setpoint_continuous():
    r = rig_in("FAILSAFE_LINK")
    before = r.sp.as_tuple()
    r.st.gnss_ok = 0
    r.tick(50)
    sp = r.tick()
    assert (sp.failsafe, sp.vel_d) == (Failsafe.GNSS_LOSS, Q(0.2))
    assert (sp.pos_n, sp.pos_e, sp.pos_d) == before[2:5]
    r.st.health = H["BARO_FAULT"]
    sp = r.tick()
    assert (sp.failsafe, sp.vel_d) == (Failsafe.SENSOR, Q(0.4))
    r.st.health = 0
    r.st.gnss_ok = 1
    sp = r.tick(10)
    assert sp.failsafe == Failsafe.SENSOR  # a cause that cleared does not step back


@pytest.mark.parametrize(
    ("flag", "mode", "xy"),
    [
        ("BARO_FAULT", Mode.FAILSAFE, 1),
        ("FC_LINK_LOST", Mode.FAILSAFE, 1),
        ("ESTIMATOR_FAULT", Mode.FAILSAFE, 0),
        ("MAG_FAULT", Mode.HOLD, 1),
    ],
)
def test_sensor_faults_in_flight(flag, mode, xy):
    r = rig_in("HOLD")
    r.st.health = H[flag]
    sp = r.tick()
    assert (sp.mode, sp.xy_control) == (mode, xy)
    if mode is Mode.FAILSAFE:
        assert (sp.failsafe, sp.vel_d) == (Failsafe.SENSOR, Q(0.4))
        assert r.c.goto(0, 0, -2) is Result.IN_FAILSAFE and r.c.detail & H[flag]
        r.st.health = 0
        r.tick()
        assert r.c.goto(0, 0, -2) is Result.ACCEPTED  # cause cleared: the operator takes over
    assert FLIGHT_FAULTS <= PREARM_FAULTS


def test_failsafe_landing_ends_landed_and_disarms():
    r = rig_in("FAILSAFE_BATTERY")
    r.until(lambda sp: sp.mode == Mode.LANDED, 30)
    assert r.sp.motors_cut == 1 and r.sp.motors_armed == 1
    assert r.c.takeoff() is Result.BATTERY_LOW  # the latch outlives the flight
    r.until(lambda sp: sp.mode == Mode.DISARMED, 6)


# -- uploaded missions (MISSION_UPLOAD, MISSION_START) -----------------------------------------

LEG = [(4.0, 0.0, -2.0), (4.0, 4.0, -3.0), (0.0, 4.0, -3.0)]


def test_an_uploaded_mission_is_stored_on_the_ground_and_flown_on_start():
    r = rig_in("DISARMED")
    assert r.c.upload_mission(LEG) is Result.ACCEPTED
    assert r.c.mode is Mode.DISARMED and (r.c.mission_count, r.c.mission_progress) == (3, 0)
    assert r.c.upload_mission(LEG) is Result.ALREADY_IN_MODE  # the same mission again
    assert r.c.start_uploaded() is Result.NOT_ARMED
    assert r.c.arm() is Result.ACCEPTED
    assert r.c.start_uploaded() is Result.NOT_FLYING
    assert r.c.takeoff(2.0) is Result.ACCEPTED
    r.until(lambda sp: sp.mode == Mode.HOLD)
    assert r.c.start_uploaded(3) is Result.INVALID_ARGUMENT  # beyond the mission
    assert r.c.start_uploaded() is Result.ACCEPTED
    assert r.c.mode is Mode.MISSION
    assert r.c.start_uploaded() is Result.ALREADY_IN_MODE
    assert r.c.upload_mission([]) is Result.BUSY  # not while it is flown
    progress = [r.c.mission_progress]
    while r.c.mode is Mode.MISSION:
        r.tick()
        if r.c.mission_progress != progress[-1]:
            progress.append(r.c.mission_progress)
        assert r.t < 100 * S
    assert progress == [0, 1, 2, 3]
    assert r.c.mode is Mode.HOLD
    assert (m(r.sp.pos_n), m(r.sp.pos_e), m(r.sp.pos_d)) == (0.0, 4.0, -3.0)


def test_an_uploaded_mission_resumes_where_it_stopped_and_can_end_landing():
    r = rig_in("HOLD")
    assert r.c.upload_mission(LEG, speed=2.0, land=True) is Result.ACCEPTED
    assert r.c.start_uploaded(0) is Result.ACCEPTED
    r.until(lambda sp: r.c.mission_progress == 1)
    assert r.c.goto(0.0, 0.0, -2.0) is Result.ACCEPTED  # the operator takes over
    assert r.c.mode is Mode.GOTO and r.c.mission_progress == 1
    assert r.c.start_uploaded(MISSION_RESUME) is Result.ACCEPTED
    assert (r.c.mode, r.c.mission_index) == (Mode.MISSION, 1)  # towards waypoint 1 again
    assert r.c.start_uploaded(1) is Result.ALREADY_IN_MODE
    r.until(lambda sp: sp.mode == Mode.LANDING, 60)
    assert r.c.mission_progress == 3
    assert (m(r.sp.pos_n), m(r.sp.pos_e)) == (0.0, 4.0)  # lands at the last waypoint
    r.until(lambda sp: sp.mode == Mode.LANDED, 60)
    assert r.c.start_uploaded() is Result.NOT_FLYING
    assert r.c.takeoff(2.0) is Result.ACCEPTED
    r.until(lambda sp: sp.mode == Mode.HOLD)
    assert r.c.start_uploaded() is Result.ACCEPTED  # finished: resume starts it again
    assert r.c.mission_index == 0


def test_uploaded_mission_arguments_are_checked():
    r = rig_in("HOLD")
    far = P["cmd.max_radius"] + 1.0
    assert r.c.upload_mission([(far, 0.0, -2.0)]) is Result.INVALID_ARGUMENT  # geofence
    assert r.c.upload_mission([(0.0, 0.0, -2.0)] * (UPLOAD_MAX_WAYPOINTS + 1)) is (
        Result.INVALID_ARGUMENT)  # fmt: skip
    assert r.c.upload_mission(LEG, speed=0.0) is Result.INVALID_ARGUMENT
    assert r.c.upload_mission(LEG, speed=math.nan) is Result.INVALID_ARGUMENT
    assert r.c.mission_count == 0  # nothing stored by a refusal
    assert r.c.start_uploaded() is Result.INVALID_ARGUMENT  # no mission
    assert r.c.upload_mission([]) is Result.ALREADY_IN_MODE  # nothing to clear
    assert r.c.upload_mission(LEG) is Result.ACCEPTED
    assert r.c.upload_mission([]) is Result.ACCEPTED and r.c.mission_count == 0
    assert r.c.abort() is Result.ACCEPTED
    assert r.c.upload_mission(LEG) is Result.BUSY


# -- the square mission ------------------------------------------------------------------------

SQUARE = [(0, 0, -2), (10, 0, -2), (10, 10, -2), (10, 10, -4), (0, 10, -4), (0, 0, -4)]


def test_the_square_mission_is_the_thesis_path():
    assert [tuple(w) for w in MISSIONS["square"]] == SQUARE
    with pytest.raises(TypeError):
        MISSIONS["other"] = ()  # type: ignore[index]


def test_square_mission_sequence_and_altitude_change_at_10_10():
    r = rig_in("HOLD", tau_s=0.5)
    assert r.c.start_mission("square") is Result.ACCEPTED
    reached = []
    index = r.c.mission_index
    max_h = max_climb = 0.0
    prev = (m(r.sp.pos_n), m(r.sp.pos_e), m(r.sp.pos_d))
    while r.c.mode is Mode.MISSION:
        sp = r.tick()
        pos = (m(sp.pos_n), m(sp.pos_e), m(sp.pos_d))
        if sp.vel_d != 0 or pos[2] != prev[2]:
            assert (sp.pos_n, sp.pos_e) == (Q(10), Q(10))  # altitude changes only there
        h = math.hypot(pos[0] - prev[0], pos[1] - prev[1]) / (r.dt / S)
        max_h = max(max_h, h)
        max_climb = max(max_climb, (prev[2] - pos[2]) / (r.dt / S))
        if r.c.mission_index != index:
            reached.append(prev if index == len(SQUARE) - 1 else pos)
            index = r.c.mission_index
        prev = pos
        assert r.t < 200 * S
    assert r.c.mode is Mode.HOLD and r.c.mission_index == len(SQUARE)
    assert len(reached) == len(SQUARE)
    # each waypoint was reached by the setpoint in order (the last one is where it holds)
    for got, want in zip(reached, SQUARE, strict=True):
        assert got == pytest.approx(want, abs=1e-4)
    assert (m(r.sp.pos_n), m(r.sp.pos_e), m(r.sp.pos_d)) == (0.0, 0.0, -4.0)
    assert max_h <= 1.0 + 1e-3  # cmd.mission_speed
    assert max_climb <= 0.5 + 1e-3  # cmd.climb_rate
    # and the estimate passed within cmd.waypoint_radius of every corner
    assert abs(m(r.st.pos_n)) < 0.3 and abs(m(r.st.pos_d) + 4) < 0.3


def _square_float(t: float, dt: float) -> tuple[float, float, float]:
    """The float64 twin: the setpoint along the square at t seconds after the first tick of
    the mission, for a drone that tracks it (no waiting at the corners): 1 m/s
    horizontally, 0.5 m/s up. A segment starts on the tick the previous one ended on, so
    each lasts a whole number of ticks."""
    pts = [tuple(map(float, w)) for w in SQUARE]
    for a, b in itertools.pairwise(pts):
        dur = _segment_float(a, b, 1.0, 0.5, 0.4, 0.0)[1]
        if t <= dur:
            return _segment_float(a, b, 1.0, 0.5, 0.4, t)[0]
        t -= math.ceil(dur / dt - 1e-9) * dt
    return pts[-1]


def test_square_setpoint_agrees_with_the_float_twin():
    r = rig_in("HOLD")
    r.st.pos_n = r.st.pos_e = 0
    r.tick()
    assert r.c.start_mission("square") is Result.ACCEPTED
    t0 = r.t + r.dt  # the first tick passes the first waypoint, where the drone is
    worst = 0.0
    for _ in range(60 * S // r.dt):
        sp = r.tick()
        want = _square_float((r.t - t0) / S, r.dt / S)
        got = (m(sp.pos_n), m(sp.pos_e), m(sp.pos_d))
        worst = max(worst, max(abs(a - b) for a, b in zip(got, want, strict=True)))
    assert r.c.mode is Mode.HOLD
    assert worst < 1e-3, worst


def _segment_float(p0, p1, v_h, v_up, v_down, t):
    length = math.dist(p0, p1)
    h = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    dz = p1[2] - p0[2]
    speed = math.inf
    if h:
        speed = v_h * length / h
    if dz:
        speed = min(speed, (v_up if dz < 0 else v_down) * length / abs(dz))
    s = min(length, speed * t)
    return tuple(a + (b - a) * s / length for a, b in zip(p0, p1, strict=True)), length / speed


def test_goto_setpoint_agrees_with_the_float_twin_over_random_segments():
    rnd = random.Random(3)
    worst_ratio = 0.0
    for _ in range(60):
        r = rig_in("HOLD", dt_us=rnd.choice([20 * MS, 100 * MS]))
        r.plant = False
        p0 = (m(r.sp.pos_n), m(r.sp.pos_e), m(r.sp.pos_d))
        p1 = (rnd.uniform(-50, 50), rnd.uniform(-50, 50), rnd.uniform(-12, -0.5))
        speed = rnd.uniform(0.5, 10)
        assert r.c.goto(*p1, speed=speed) is Result.ACCEPTED
        t0 = r.t
        q1 = tuple(m(QM(x)) for x in p1)
        speed = m(QM(speed))  # the speed the commander takes (whole mm/s)
        while True:
            # random tick lengths, as a late scheduler would produce
            r.dt = rnd.choice([10 * MS, 20 * MS, 37 * MS, 100 * MS, 250 * MS])
            sp = r.tick()
            want, dur = _segment_float(p0, q1, speed, 0.5, 0.4, (r.t - t0) / S)
            got = (m(sp.pos_n), m(sp.pos_e), m(sp.pos_d))
            err = max(abs(a - b) for a, b in zip(got, want, strict=True))
            # bound: a few Q16 LSB per metre travelled and per second (direction and speed
            # are truncated once per segment), plus rounding
            bound = 2**-16 * (4 + 2 * math.dist(p0, want) + 2 * (r.t - t0) / S)
            worst_ratio = max(worst_ratio, err / bound)
            if (r.t - t0) / S > dur + 1:
                break
        assert (sp.pos_n, sp.pos_e, sp.pos_d) == tuple(QM(x) for x in p1)  # ends exactly there
    assert worst_ratio <= 1.0, worst_ratio


def test_a_moving_setpoint_keeps_the_tilt_demand_within_5_degrees():
    """The linearised X loop of table 4.5 (derivative on measurement, as control.py) on
    ẍ = g·θ: following the moving setpoint at cmd.mission_speed asks ~1°; a jump of the
    same 10 m would ask 9°, beyond the ±5° of §4.2.8."""
    kp, kd, g = P["pos_x_pid.kp"], P["pos_x_pid.kd"], P["vehicle.gravity"]

    def peak_tilt(setpoints, dt):
        x = vx = peak = 0.0
        for sp in setpoints:
            th = kp * (sp - x) - kd * vx
            peak = max(peak, abs(th))
            vx += g * th * dt
            x += vx * dt
        return math.degrees(peak)

    r = rig_in("HOLD", dt_us=20 * MS)
    r.st.pos_n = r.st.pos_e = 0
    r.tick()
    assert r.c.goto(10.0, 0.0, -2.0) is Result.ACCEPTED
    sps = []
    for _ in range(40 * S // r.dt):
        sps.append(m(r.tick().pos_n))
    assert sps[-1] == 10.0
    assert peak_tilt(sps, 0.02) < 1.5
    assert peak_tilt([10.0] * len(sps), 0.02) > 5.0


# -- ABORT -------------------------------------------------------------------------------------


def test_abort_descends_at_the_abort_rate_and_cuts_only_below_the_cut_altitude():
    r = rig_in("ARMED")
    assert r.c.takeoff(10.0) is Result.ACCEPTED
    r.until(lambda sp: sp.mode == Mode.HOLD)
    assert r.c.abort() is Result.ACCEPTED
    sp = r.tick()
    assert (sp.mode, sp.vel_d, sp.motors_cut, sp.motors_armed) == (Mode.ABORT, Q(1.2), 0, 1)
    d0 = sp.pos_d
    sp = r.tick(50)
    assert sp.pos_d - d0 == pytest.approx(Q(1.2), abs=1)  # 1.2 m/s for 1 s
    while True:
        alt = -r.st.pos_d
        sp = r.tick()
        if alt >= CUT:
            assert (sp.mode, sp.motors_cut) == (Mode.ABORT, 0), m(alt)
        else:
            assert (sp.mode, sp.motors_cut, sp.motors_armed) == (Mode.DISARMED, 1, 0)
            break
    assert r.t < 60 * S


def test_abort_starts_from_the_lower_of_setpoint_and_estimate():
    r = rig_in("HOLD")
    r.plant = False
    r.st.pos_d = Q(-1.0)  # the drone sagged 1 m below its setpoint at −2 m
    r.tick()
    assert r.c.abort() is Result.ACCEPTED
    sp = r.tick()
    assert sp.pos_d == Q(-1.0) + fx.muldiv(Q(1.2), r.dt, S)


def test_abort_near_the_ground_cuts_at_once():
    r = rig_in("ARMED")
    assert r.c.takeoff() is Result.ACCEPTED
    r.tick(3)  # 3 cm up
    assert r.c.abort() is Result.ACCEPTED
    sp = r.tick()
    assert (sp.mode, sp.motors_cut, sp.motors_armed) == (Mode.DISARMED, 1, 0)


def test_abort_onto_ground_above_home_ends_by_landed_detection():
    r = rig_in("HOLD")
    r.ground = Q(-1.0)  # a table 1 m above home
    assert r.c.abort() is Result.ACCEPTED
    r.until(lambda sp: r.st.pos_d == r.ground, 5)
    r.st.thrust = Q(0.1)
    sp = r.until(lambda sp: sp.mode != Mode.ABORT, 5)
    assert (sp.mode, sp.motors_cut) == (Mode.DISARMED, 1)


# -- landed detection -----------------------------------------------------------------------


def test_landing_is_detected_after_the_landed_time():
    r = rig_in("LANDING")
    touch = None
    while r.c.mode is Mode.LANDING:
        s = r.st
        still = all(-Q(0.1) < v < Q(0.1) for v in (s.vel_n, s.vel_e, s.vel_d))
        if touch is None and still and s.pos_d > -CUT:
            touch = r.t + r.dt  # the next update sees the drone on the ground
        sp = r.tick()
        assert sp.motors_cut == 0 or sp.mode == Mode.LANDED
        assert r.t < 30 * S
    assert r.c.mode is Mode.LANDED and r.t == touch + 1000 * MS
    assert (r.sp.motors_cut, r.sp.motors_armed, r.sp.vel_d) == (1, 1, 0)
    since = r.t
    r.until(lambda sp: sp.mode == Mode.DISARMED, 6)
    assert r.t == since + 5000 * MS  # cmd.auto_disarm_ms


def test_no_landing_detected_while_hovering_still_at_hover_thrust():
    r = rig_in("LANDING")
    r.plant = False
    r.st.vel_n = r.st.vel_e = r.st.vel_d = 0
    r.st.pos_d = Q(-1.5)
    r.st.thrust = HOVER
    r.tick(500)
    assert r.c.mode is Mode.LANDING
    r.st.thrust = Q(0.8 * P.hover_throttle) - 1  # the ground takes the weight
    r.tick(49)
    assert r.c.mode is Mode.LANDING
    r.st.vel_d = Q(0.15)  # a bounce restarts the timer
    r.tick()
    r.st.vel_d = 0
    r.tick(50)
    assert r.c.mode is Mode.LANDING
    r.tick()
    assert r.c.mode is Mode.LANDED


def test_takeoff_again_from_landed():
    r = rig_in("LANDED")
    assert r.c.takeoff(1.0) is Result.ACCEPTED
    r.until(lambda sp: sp.mode == Mode.HOLD, 10)
    assert r.sp.pos_d == Q(-1.0)


def test_armed_idle_auto_disarms():
    r = rig_in("ARMED")  # armed one tick ago
    r.tick(248)
    assert r.c.mode is Mode.ARMED
    r.tick()
    assert r.c.mode is Mode.DISARMED


# -- setpoint shape ------------------------------------------------------------------------------


def test_takeoff_ramps_at_the_climb_rate_then_holds():
    r = rig_in("ARMED")
    r.st.yaw = Q(0.7)
    r.st.pos_n, r.st.pos_e = Q(1.5), Q(-2.5)
    r.tick()
    assert r.c.takeoff(2.0) is Result.ACCEPTED
    ds = []
    while r.c.mode is Mode.TAKEOFF:
        sp = r.tick()
        ds.append(sp.pos_d)
        assert (sp.pos_n, sp.pos_e, sp.yaw) == (Q(1.5), Q(-2.5), Q(0.7))
        assert sp.vel_d in (-Q(0.5), 0)
    steps = {b - a for a, b in itertools.pairwise(ds) if b != a}
    assert max(abs(x) for x in steps) <= fx.muldiv(Q(0.5), r.dt, S) + 1
    assert len(ds) == pytest.approx(4.0 / 0.02, abs=2)  # 2 m at 0.5 m/s
    assert r.c.mode is Mode.HOLD and r.sp.pos_d == Q(-2.0)


def test_goto_yaw_and_speed():
    r = rig_in("HOLD")
    assert r.c.goto(4.0, 3.0, -2.0, yaw=-1.0, speed=2.5) is Result.ACCEPTED
    sp = r.tick()
    assert sp.yaw == QR(-1.0) == units.cdeg_to_q16(-5730)  # −57.30°
    assert math.hypot(m(sp.vel_n), m(sp.vel_e)) == pytest.approx(2.5, abs=1e-4)
    assert (m(sp.vel_n), m(sp.vel_e)) == pytest.approx((2.0, 1.5), abs=1e-4)
    r.until(lambda sp: sp.vel_n == 0, 5)
    assert (sp.pos_n, sp.pos_e, sp.mode) == (Q(4.0), Q(3.0), Mode.GOTO)


def test_vertical_segment_speed_is_limited_by_the_climb_and_land_rates():
    r = rig_in("HOLD")
    assert r.c.goto(0.5, 0.0, -12.0, speed=10.0) is Result.ACCEPTED  # steep: 10 m up
    sp = r.tick()
    assert -m(sp.vel_d) == pytest.approx(0.5, abs=1e-4)
    assert m(sp.vel_n) == pytest.approx(0.025, abs=1e-4)
    assert r.c.goto(0.0, 0.0, -1.0) is Result.ACCEPTED  # straight down
    sp = r.tick()
    assert m(sp.vel_d) == pytest.approx(0.4, abs=1e-4)


# -- extremes, random sequences, invariants -------------------------------------------------


def _check_output(c: Commander, sp: Setpoint, st_: State, prev: tuple | None, prev_mode):
    assert sp.mode in {int(md) for md in Mode}
    assert Mode(sp.mode) is c.mode
    for name, v in sp.as_dict().items():
        assert type(v) is int and INT32[0] <= v <= INT32[1], name
    assert sp.motors_armed == (0 if sp.mode == Mode.DISARMED else 1)
    assert sp.motors_cut == (1 if sp.mode in GROUND_MODES else 0)
    if sp.motors_cut and -st_.pos_d > CUT:
        # above the cut altitude the motors stop only on the ground: a ground mode reached
        # by a command on the ground or by landed detection
        assert sp.mode in GROUND_MODES
        if prev_mode in FLYING_MODES:
            ls = Q(P["cmd.landed_speed"])
            assert all(-ls < v < ls for v in (st_.vel_n, st_.vel_e, st_.vel_d))
            assert st_.thrust < Q(P["cmd.landed_thrust"] * P.hover_throttle)
    if prev is not None and prev[0] == Mode.DISARMED and sp.mode == Mode.DISARMED:
        assert sp.as_tuple()[2:] == prev[2:]  # DISARMED never moves setpoints
    if sp.mode == Mode.FAILSAFE:
        assert sp.failsafe in {int(f) for f in Failsafe} - {0}
    else:
        assert sp.failsafe == 0


def _random_arg(rnd: random.Random):
    return rnd.choice(
        [
            rnd.uniform(-40, 40),
            rnd.uniform(-1e6, 1e6),
            math.nan,
            math.inf,
            -math.inf,
            None,
            "x",
            True,
            rnd.randint(-50, 50),
            10**30,
        ]
    )


def _random_command(c: Commander, rnd: random.Random) -> None:
    before = c.mode
    k = rnd.randrange(8)
    if k == 0:
        res = c.arm()
    elif k == 1:
        res = c.disarm()
        if before in FLYING_MODES:
            assert res is Result.ALREADY_FLYING and c.mode is before
    elif k == 2:
        res = c.takeoff(rnd.choice([None, rnd.uniform(0, 35), _random_arg(rnd)]))
    elif k == 3:
        res = c.land()
    elif k == 4:
        res = c.abort()
        if before in FLYING_MODES:
            assert res.ok and c.mode is Mode.ABORT
    elif k == 5:
        args = [rnd.uniform(-20, 20), rnd.uniform(-20, 20), rnd.uniform(-10, 0)]
        if rnd.random() < 0.3:
            args[rnd.randrange(3)] = _random_arg(rnd)
        res = c.goto(*args, yaw=rnd.choice([None, rnd.uniform(-4, 4)]))
    elif k == 6:
        res = c.start_mission(
            rnd.choice(["square", "nope", [(1, 1, -2), (2, 2, -3)], [], [(_random_arg(rnd),) * 3]])
        )
    else:
        res = Result.ACCEPTED
    assert isinstance(res, Result)
    if not res.ok:
        assert c.mode is before


def _random_state(st_: State, rnd: random.Random) -> None:
    k = rnd.random()
    if k < 0.05:
        for name in ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "yaw", "thrust"):
            setattr(st_, name, rnd.choice([fx.INT32_MIN, fx.INT32_MAX, rnd.randint(*INT32), 0]))
    elif k < 0.5:
        st_.pos_d = rnd.choice([0, Q(-0.1), Q(-0.2), Q(-2), Q(-29), Q(0.3)])
        st_.vel_n = st_.vel_e = st_.vel_d = rnd.choice([0, 0, Q(0.05), Q(-0.5), Q(3)])
        st_.thrust = rnd.choice([0, HOVER, Q(0.1)])
    if rnd.random() < 0.1:
        st_.battery_v = rnd.choice([Q(8.0), Q(8.0), Q(6.7), Q(6.3), 0, BATTERY_UNMONITORED])
    if rnd.random() < 0.1:
        st_.gnss_ok = rnd.choice([0, 1, 1])
    if rnd.random() < 0.1:
        st_.health = rnd.choice(
            [0, 0, H["BARO_FAULT"], H["MAG_FAULT"], 0xFFFFFFFF, H["GNSS_FAULT"]]
        )


def test_random_sequences_never_raise_and_keep_the_invariants():
    rnd = random.Random(20240611)
    for run in range(40):
        r = Rig(dt_us=rnd.choice([20 * MS, 100 * MS]))
        r.t = rnd.choice([0, 1 << 40])
        r.plant = run % 2 == 0
        prev = None
        for _ in range(2500):
            if rnd.random() < 0.15:
                _random_command(r.c, rnd)
            if not r.plant or rnd.random() < 0.3:
                _random_state(r.st, rnd)
            r.link = rnd.random() < 0.8
            r.dt = rnd.choice([r.dt, r.dt, 0, -5000, 1_500_000, 3 * 10**9])
            mode_before = r.c.mode
            sp = r.tick()
            r.dt = 20 * MS
            _check_output(r.c, sp, r.st, prev, mode_before)
            prev = sp.as_tuple()


def test_extremes_do_not_overflow():
    """30 m steps, minutes of descent into the ground, full-scale estimates, huge times."""
    r = rig_in("ARMED")
    assert r.c.takeoff(30.0) is Result.ACCEPTED
    r.until(lambda sp: sp.mode == Mode.HOLD, 100)
    assert r.c.goto(-100.0, 0.0, -0.5, speed=10.0) is Result.ACCEPTED
    r.tick(100)
    assert r.c.land() is Result.ACCEPTED
    r.plant = False
    r.st.thrust = HOVER  # stuck in the air: the setpoint keeps descending
    d0 = r.tick().pos_d
    for _ in range(600):
        sp = r.tick(10)
        _check_output(r.c, sp, r.st, None, None)
    assert sp.mode == Mode.LANDING
    assert sp.pos_d - d0 == pytest.approx(120 * Q(0.4), abs=1)  # 2 minutes at 0.4 m/s
    r.st.pos_n = r.st.pos_e = fx.INT32_MAX
    r.st.pos_d = fx.INT32_MIN
    assert r.c.goto(0, 0, -2) is Result.ACCEPTED  # from a wild estimate, far away
    for _ in range(200):
        sp = r.tick()
        _check_output(r.c, sp, r.st, None, None)
    big = Rig()
    big.t = (1 << 62) - 10 * S
    big.tick()
    assert big.c.arm() is Result.ACCEPTED and big.c.takeoff() is Result.ACCEPTED
    _check_output(big.c, big.tick(100), big.st, None, None)


def test_reset_clears_every_latch():
    r = rig_in("FAILSAFE_BATTERY")
    r.c.reset()
    assert r.c.mode is Mode.DISARMED and r.c.faults == 0
    r.st.battery_v = Q(8.0)
    r.tick()
    assert r.c.arm() is Result.ACCEPTED


def test_parameters_are_checked_at_construction():
    with pytest.raises(ValueError, match=r"cmd\.takeoff_alt"):
        Commander(Params({"cmd.takeoff_alt": 40.0}))
    with pytest.raises(ValueError, match=r"cmd\.takeoff_alt"):
        Commander(Params({"cmd.min_alt": 3.0}))


def test_state_defaults_mean_no_link():
    assert State().link_rx_us == LINK_NEVER
    c = Commander()
    c.update(0, State(battery_v=Q(8.0), gnss_ok=1))
    assert c.faults == H["GROUND_LINK_LOST"]


class CommanderMachine(RuleBasedStateMachine):
    """Hypothesis: any interleaving of commands and state updates keeps the invariants."""

    def __init__(self) -> None:
        super().__init__()
        self.r = Rig()
        self.r.tick()
        self.prev = self.r.sp.as_tuple()
        self.prev_mode = self.r.c.mode

    @rule()
    def arm(self):
        self.r.c.arm()

    @rule()
    def disarm(self):
        before = self.r.c.mode
        res = self.r.c.disarm()
        if before in FLYING_MODES:
            assert res is Result.ALREADY_FLYING

    @rule(alt=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)))
    def takeoff(self, alt):
        self.r.c.takeoff(alt)

    @rule()
    def land(self):
        self.r.c.land()

    @rule()
    def abort(self):
        before = self.r.c.mode
        res = self.r.c.abort()
        if before in FLYING_MODES:
            assert res.ok and self.r.c.mode is Mode.ABORT
        else:
            assert res is Result.NOT_FLYING

    @rule(
        n=st.floats(-150, 150),
        e=st.floats(-150, 150),
        d=st.floats(-40, 5),
        yaw=st.one_of(st.none(), st.floats(-4, 4)),
    )
    def goto(self, n, e, d, yaw):
        self.r.c.goto(n, e, d, yaw=yaw)

    @rule(name=st.sampled_from(["square", "x"]))
    def mission(self, name):
        self.r.c.start_mission(name)

    @rule(
        wps=st.lists(st.tuples(st.floats(-150, 150), st.floats(-150, 150), st.floats(-40, 5)),
                     max_size=UPLOAD_MAX_WAYPOINTS + 1),
        land=st.booleans(),
    )  # fmt: skip
    def upload(self, wps, land):
        c = self.r.c
        before = (c.mode, c.setpoint.as_tuple())
        c.upload_mission(wps, land=land)
        assert (c.mode, c.setpoint.as_tuple()) == before  # stored, not flown
        assert 0 <= c.mission_progress <= c.mission_count <= UPLOAD_MAX_WAYPOINTS

    @rule(first=st.integers(0, UPLOAD_MAX_WAYPOINTS) | st.just(MISSION_RESUME))
    def start_uploaded(self, first):
        c = self.r.c
        res = c.start_uploaded(first)
        if res is Result.ACCEPTED:
            assert c.mode is Mode.MISSION

    @rule(
        n=st.integers(1, 200),
        dt=st.sampled_from([0, 20 * MS, 100 * MS, 2 * S]),
        battery=st.sampled_from([8.0, 6.7, 6.3]),
        gnss=st.booleans(),
        link=st.booleans(),
        health=st.sampled_from([0, H["BARO_FAULT"], H["MAG_FAULT"], H["ESTIMATOR_FAULT"]]),
        plant=st.booleans(),
        d=st.integers(fx.INT32_MIN, fx.INT32_MAX),
    )
    def run(self, n, dt, battery, gnss, link, health, plant, d):
        r = self.r
        r.dt, r.link, r.plant = dt, link, plant
        r.st.battery_v, r.st.gnss_ok, r.st.health = Q(battery), int(gnss), health
        if not plant:
            r.st.pos_d = d
        for _ in range(n):
            mode_before = r.c.mode
            sp = r.tick()
            _check_output(r.c, sp, r.st, self.prev, mode_before)
            self.prev = sp.as_tuple()

    @invariant()
    def mode_is_valid(self):
        c = self.r.c
        assert isinstance(c.mode, Mode) and isinstance(c.failsafe, Failsafe)
        assert (c.failsafe is Failsafe.NONE) == (c.mode is not Mode.FAILSAFE)

    @precondition(lambda self: self.r.c.mode is Mode.DISARMED)
    @rule()
    def disarmed_commands_other_than_arm_change_nothing(self):
        c = self.r.c
        before = c.setpoint.as_tuple()
        for call in (c.disarm, c.land, c.abort, lambda: c.takeoff(2), lambda: c.goto(1, 1, -2)):
            assert call() is not Result.ACCEPTED
        assert c.mode is Mode.DISARMED and c.setpoint.as_tuple() == before


TestCommanderMachine = CommanderMachine.TestCase
TestCommanderMachine.settings = settings(
    max_examples=60,
    stateful_step_count=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


# -- stuck on the ground ----------------------------------------------------------------------


def test_a_drone_stuck_on_the_ground_in_hold_lands_and_cuts_its_motors():
    """A drop (motors dead, the estimate back on the ground) in HOLD: still, low, the
    setpoint 2 m above, thrust at hover and more: LANDED after cmd.landed_time_ms, then
    DISARMED after cmd.auto_disarm_ms."""
    r = rig_in("HOLD")
    r.plant = False
    s = r.st
    s.pos_d, s.vel_n, s.vel_e, s.vel_d, s.thrust = Q(-0.05), 0, 0, 0, HOVER * 2
    t0 = r.t
    sp = r.until(lambda sp: sp.mode == Mode.LANDED, 5)
    held = (r.t - t0) / MS
    assert P["cmd.landed_time_ms"] <= held <= P["cmd.landed_time_ms"] + 100
    assert sp.motors_cut
    r.until(lambda sp: sp.mode == Mode.DISARMED, P["cmd.auto_disarm_ms"] / 1000 + 1)


@pytest.mark.parametrize(
    ("what", "pos_d", "vel_d", "thrust"),
    [
        ("hovering at its setpoint", -2.0, 0.0, 1.0),
        ("still falling", -0.05, 1.0, 1.0),
        ("above half min_alt", -0.3, 0.0, 1.0),
        ("thrust low: the landing detector's case", -0.05, 0.0, 0.5),
    ],
)
def test_not_stuck_on_the_ground(what, pos_d, vel_d, thrust):
    r = rig_in("HOLD")
    r.plant = False
    s = r.st
    s.pos_d, s.vel_d, s.thrust = Q(pos_d), Q(vel_d), fx.mul(HOVER, Q(thrust))
    r.tick(int(3 * S / r.dt))
    assert r.sp.mode == Mode.HOLD, what


def test_a_takeoff_from_the_ground_is_not_stuck():
    r = rig_in("TAKEOFF")
    r.plant = False  # the drone has not lifted yet: on the ground, thrust up
    r.st.pos_d, r.st.thrust = 0, HOVER * 2
    r.tick(int(3 * S / r.dt))
    assert r.sp.mode == Mode.TAKEOFF
