"""The real-time pacer on a scripted clock: absolute deadlines (no drift after a late tick),
sleep then spin, lateness and missed ticks counted."""

import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.runs.pacing import Pacer, timer_slack

SLACK = Path("/proc/self/timerslack_ns")  # the main thread's: pytest runs tests there


class FakeTime:
    """A clock that moves by the work done, the sleeps (which overshoot by ``oversleep``) and
    a little per spin poll."""

    def __init__(self, oversleep_ns=200_000, poll_ns=1_000):
        self.t = 10**9
        self.oversleep = oversleep_ns
        self.poll = poll_ns
        self.sleeps = []

    def clock(self):
        self.t += self.poll
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += round(s * 1e9) + self.oversleep

    def work(self, us):
        self.t += us * 1000


def test_ticks_keep_their_absolute_schedule_after_a_late_one():
    ft = FakeTime()
    pacer = Pacer(1000, spin_us=500, clock_ns=ft.clock, sleep=ft.sleep)
    starts = []
    for k in range(1000):
        pacer.wait(k)
        starts.append(ft.t)
        ft.work(3500 if k == 100 else 200)  # one tick overruns by 2.5 periods
    r = pacer.report()
    assert r.ticks == 1000 and r.missed == 2  # ticks 101 and 102 started a period or more late
    assert r.max_us == pytest.approx(2500, abs=10)  # tick 101: 3.5 ms of work in a 1 ms slot
    # no drift: tick 999 starts 999 periods after tick 0, within the spin poll
    assert starts[-1] - starts[0] == pytest.approx(999 * 1_000_000, abs=2_000)
    assert r.p50_us < 2 and r.p99_us < 2000


def test_sleep_stops_short_of_the_deadline_and_spins_the_rest():
    ft = FakeTime(oversleep_ns=300_000)
    pacer = Pacer(1000, spin_us=500, clock_ns=ft.clock, sleep=ft.sleep)
    for k in range(100):
        pacer.wait(k)
        ft.work(100)
    # each sleep ends 500 µs early; the 300 µs oversleep lands inside the spin window
    assert all(s == pytest.approx(0.0004, abs=1e-5) for s in ft.sleeps[1:])
    assert pacer.report().max_us < 2 and pacer.report().missed == 0


def test_bad_periods_are_refused():
    with pytest.raises(ValueError, match="period"):
        Pacer(0)


def test_the_lag_watch_warns_while_behind_and_says_when_caught_up():
    """`sil --fleet 30` once printed "in real time" and missed 39,999 of 40,000 ticks with no
    word while it ran: the watch says so every 5 s of simulated time."""
    from sim_bridge.runs.pacing import LagWatch

    said = []
    watch = LagWatch(said.append, what="30 drones")
    for k in range(1, 20_001):
        late_ns = 0 if k < 5_000 else min(k - 5_000, 10_000) * 400_000  # up to 4 s behind
        if k > 16_000:
            late_ns = 0  # the load went away
        watch.update(k, late_ns)
    assert said[0] == (
        "warning: 30 drones: 2.0 s behind real time after 10 s simulated (this machine cannot "
        "fly them in real time; the ground station sees their clocks run slow)"
    )
    assert [line.split(":")[0] for line in said] == ["warning", "warning", "30 drones"]
    assert "2.0 s behind real time after 10 s simulated" in said[0]
    assert "4.0 s behind real time after 15 s simulated" in said[1]
    assert said[2] == "30 drones: back in real time after 20 s simulated"
    assert watch.warnings == 2 and watch.worst_ns == 4_000_000_000


@pytest.mark.skipif(not SLACK.exists(), reason="Linux's per-thread timer slack only")
def test_timer_slack_is_inherited_by_a_child_and_restored():
    """Betaflight SITL's main loop sleeps 50 µs per turn; with Linux's default 50 µs slack it
    sleeps about twice that and 4.5's scheduler starves (sim_bridge/runs/sitl.py). A child
    started inside ``timer_slack`` runs with the lower slack; the caller's comes back."""
    before = int(SLACK.read_text())
    read = "print(open('/proc/self/timerslack_ns').read())"
    with timer_slack(1000) as previous:
        assert previous == before
        assert int(SLACK.read_text()) == 1000
        child = subprocess.run([sys.executable, "-c", read], capture_output=True, text=True)
    assert int(child.stdout) == 1000
    assert int(SLACK.read_text()) == before
    plain = subprocess.run([sys.executable, "-c", read], capture_output=True, text=True)
    assert int(plain.stdout) == before
