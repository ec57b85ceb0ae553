"""Real-time pacing of a fixed-rate loop: ``--realtime``.

Tick k is due at ``start + k·period`` (absolute: a late tick does not push the ones after it,
so the loop never drifts). :meth:`Pacer.wait` sleeps until ``spin_us`` before the deadline
(``time.sleep`` wakes up late by tens to hundreds of µs on a loaded Linux box) and spins on
``perf_counter_ns`` for the rest. Each tick's lateness (its start minus its deadline) is kept
for the jitter report; a tick that starts a whole period or more late is a missed tick.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["JitterReport", "LagWatch", "Pacer", "timer_slack"]

_PR_SET_TIMERSLACK = 29  # prctl(2)
_PR_GET_TIMERSLACK = 30


@contextlib.contextmanager
def timer_slack(ns: int) -> Iterator[int | None]:
    """Set the calling thread's timer slack to ``ns`` (how late Linux may end its sleeps;
    50 µs by default; a child started meanwhile inherits it) and restore it afterwards.
    Yields the slack that was in force, or None where prctl is not available (not Linux):
    then nothing changes."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        before = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    except (OSError, AttributeError):
        yield None
        return
    if before < 0 or libc.prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        yield None
        return
    try:
        yield before
    finally:
        libc.prctl(_PR_SET_TIMERSLACK, before, 0, 0, 0)


@dataclass(frozen=True)
class JitterReport:
    """Lateness of tick starts against their absolute deadlines, µs."""

    ticks: int
    p50_us: float
    p99_us: float
    max_us: float
    missed: int  # ticks that started a period or more late
    drift_us: float  # the last tick's lateness: the schedule's drift over the run

    def to_dict(self) -> dict[str, float | int]:
        return {
            "tick_jitter_p50_us": round(self.p50_us, 1),
            "tick_jitter_p99_us": round(self.p99_us, 1),
            "tick_jitter_max_us": round(self.max_us, 1),
            "missed_ticks": self.missed,
            "ticks_paced": self.ticks,
            "schedule_drift_us": round(self.drift_us, 1),
        }


class Pacer:
    """Holds a loop to ``period_us``; call :meth:`wait` with the tick number before each tick."""

    def __init__(self, period_us: int, spin_us: int = 1500, clock_ns=time.perf_counter_ns,
                 sleep=time.sleep) -> None:  # fmt: skip
        if period_us <= 0 or spin_us < 0:
            raise ValueError(f"period {period_us!r} µs and spin {spin_us!r} µs: need > 0 and ≥ 0")
        self._clock = clock_ns
        self._sleep = sleep
        self.period_ns = period_us * 1000
        self.spin_ns = spin_us * 1000
        self.start_ns: int | None = None
        self._late = np.zeros(1 << 16, dtype=np.int64)
        self._n = 0

    def wait(self, k: int) -> int:
        """Return when tick ``k`` is due (at once if it is late); its lateness in ns."""
        clock = self._clock
        now = clock()
        if self.start_ns is None:
            self.start_ns = now - k * self.period_ns
        deadline = self.start_ns + k * self.period_ns
        ahead = deadline - now - self.spin_ns
        if ahead > 0:
            self._sleep(ahead * 1e-9)
        now = clock()
        while now < deadline:
            now = clock()
        late = now - deadline
        if self._n == len(self._late):
            self._late = np.concatenate([self._late, np.zeros_like(self._late)])
        self._late[self._n] = late
        self._n += 1
        return late

    def report(self) -> JitterReport:
        late = self._late[: self._n] / 1000.0
        if not len(late):
            return JitterReport(0, 0.0, 0.0, 0.0, 0, 0.0)
        return JitterReport(
            len(late),
            float(np.percentile(late, 50)),
            float(np.percentile(late, 99)),
            float(late.max()),
            int(np.count_nonzero(late >= self.period_ns / 1000.0)),
            float(late[-1]),
        )


class LagWatch:
    """Says, while it happens, that a real-time loop has fallen behind the wall clock.

    ``update(k, late_ns)`` after each tick ``k`` (its lateness from :meth:`Pacer.wait`):
    every ``every_ticks`` ticks, a lateness above ``threshold_s`` is announced with how far
    behind the loop is, and once it has caught up again, that too. ``what`` names the loop in
    the message (e.g. "12 drones")."""

    def __init__(self, announce: Callable[[str], None], *, what: str,
                 threshold_s: float = 0.1, every_ticks: int = 5000,
                 tick_s: float = 1e-3) -> None:  # fmt: skip
        self.announce = announce
        self.what = what
        self.threshold_ns = round(threshold_s * 1e9)
        self.every_ticks = every_ticks
        self.tick_s = tick_s
        self.behind = False
        self.worst_ns = 0
        self.warnings = 0

    def update(self, k: int, late_ns: int) -> None:
        self.worst_ns = max(self.worst_ns, late_ns)
        if k % self.every_ticks or k == 0:
            return
        sim_s = k * self.tick_s
        if late_ns > self.threshold_ns:
            self.behind = True
            self.warnings += 1
            self.announce(
                f"warning: {self.what}: {late_ns / 1e9:.1f} s behind real time after "
                f"{sim_s:.0f} s simulated (this machine cannot fly them in real time; the "
                "ground station sees their clocks run slow)"
            )
        elif self.behind:
            self.behind = False
            self.announce(f"{self.what}: back in real time after {sim_s:.0f} s simulated")
