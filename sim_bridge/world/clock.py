"""The simulation's clock: the runner advances it, devices and recorders read it."""

from __future__ import annotations

__all__ = ["SimClock"]


class SimClock:
    """A ``firmware_ref.hal.Clock`` whose time only moves when the simulation says so."""

    __slots__ = ("_now",)

    def __init__(self, start_us: int = 0) -> None:
        self._now = start_us

    def now_us(self) -> int:
        return self._now

    def set(self, t_us: int) -> None:
        """Move to ``t_us`` (never backwards)."""
        if t_us < self._now:
            raise ValueError(f"simulation time cannot go back from {self._now} to {t_us} µs")
        self._now = t_us

    def advance(self, dt_us: int) -> int:
        """Move forward by ``dt_us`` and return the new time."""
        self.set(self._now + dt_us)
        return self._now
