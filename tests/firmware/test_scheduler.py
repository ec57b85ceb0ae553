"""firmware_ref.scheduler: rate groups, phases, order, counts."""

import pytest

from firmware_ref.params import Params
from firmware_ref.scheduler import Scheduler

GROUPS = [("fast", 1000), ("attitude", 500), ("control", 100), ("link", 50), ("slow", 10)]


def test_rates_phases_and_order():
    s = Scheduler(1000, GROUPS)
    log = []
    for name, _ in GROUPS:
        s.add(name, "a", lambda t, n=name: log.append((t, n, "a")))
    s.add("control", "b", lambda t: log.append((t, "control", "b")))
    for k in range(1000):
        s.tick(k * 1000)
    runs = {n: sum(1 for _, g, task in log if g == n and task == "a") for n, _ in GROUPS}
    assert runs == {"fast": 1000, "attitude": 500, "control": 100, "link": 50, "slow": 10}
    assert s.counts()["control/b"] == 100 and s.counts()["slow/a"] == 10
    # phase offsets: the slower groups start on ticks 1, 2, 3, 4
    first = {n: min(t for t, g, _ in log if g == n) for n, _ in GROUPS}
    assert first == {"fast": 0, "attitude": 1000, "control": 2000, "link": 3000, "slow": 4000}
    # no tick runs every group
    per_tick = {}
    for t, g, _ in log:
        per_tick.setdefault(t, set()).add(g)
    assert max(len(g) for g in per_tick.values()) < len(GROUPS)
    # within a tick, groups in declaration order, tasks in insertion order
    tick_2000 = [(g, task) for t, g, task in log if t == 2000]
    assert tick_2000 == [("fast", "a"), ("control", "a"), ("control", "b")]


def test_runs_matches_actual_runs_at_every_tick():
    s = Scheduler(1000, GROUPS)
    seen = dict.fromkeys(dict(GROUPS), 0)
    for name in seen:
        s.add(name, "t", lambda t, n=name: seen.__setitem__(n, seen[n] + 1))
    for k in range(457):
        s.tick(k)
        assert all(s.runs(n) == seen[n] for n in seen)


def test_dt_and_due():
    s = Scheduler(1000, GROUPS)
    assert s.dt_us("control") == 10_000 and s.dt_us("fast") == 1000
    assert [s.due("attitude", k) for k in range(4)] == [False, True, False, True]


@pytest.mark.parametrize(
    ("tick_hz", "groups", "message"),
    [
        (1000, [("a", 300)], "does not divide"),
        (1000, [("a", 100), ("a", 10)], "declared twice"),
        (0, [], "positive"),
        (3000, [], "whole number"),
    ],
)
def test_bad_configuration(tick_hz, groups, message):
    with pytest.raises(ValueError, match=message):
        Scheduler(tick_hz, groups)


def test_unknown_group():
    with pytest.raises(ValueError, match="unknown rate group 'x'"):
        Scheduler(1000, GROUPS).add("x", "t", print)


def test_groups_come_from_params():
    s = Scheduler.from_params(Params({"sched.control_hz": 200}))
    assert [(g.name, g.rate_hz) for g in s.groups.values()] == [
        ("fast", 1000),
        ("attitude", 500),
        ("control", 200),
        ("link", 50),
        ("slow", 10),
    ]
    with pytest.raises(ValueError, match="does not divide"):
        Scheduler.from_params(Params({"sched.slow_hz": 7}))
