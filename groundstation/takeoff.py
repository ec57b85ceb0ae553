"""Take-off as QGroundControl's take-off action does it: arm the disarmed drones first.

The fleet protocol refuses TAKEOFF on a disarmed drone (NOT_ARMED); an operator's take-off
button arms first. :class:`ArmFirst` is that sequence for the console and for the service's
``arm`` flag, over any ground station with ``fleet`` and ``command`` (a
:class:`groundstation.link.GroundStation` or its remote twin).
"""

from __future__ import annotations

from typing import Any

from groundstation.fleet import MODE_DISARMED, CommandHandle, DroneResult
from protocol import fleet as fp

__all__ = ["ArmFirst"]


class ArmFirst:
    """``cmd`` to ``drones`` ("all" or ids), ARM first to those of them known disarmed.

    Without a disarmed target the command goes out at once (:attr:`handle`). Otherwise
    :attr:`arm` is the ARM's handle; call :meth:`step` until it returns True: then the
    command has gone to the targets armed already and those whose ARM was accepted
    (:attr:`handle`, None if none was), and :attr:`arm_failed` holds the ARM refusals."""

    def __init__(self, gs: Any, cmd: fp.Command, drones: Any, timeout: float | None) -> None:
        self.gs, self.cmd, self.timeout = gs, cmd, timeout
        fleet = gs.fleet
        targets = fleet.known() if drones == "all" else list(drones)
        disarmed = [
            d for d in targets if d in fleet.drones and fleet.drones[d].mode == MODE_DISARMED
        ]
        self.ready = [d for d in targets if d not in disarmed]  # armed already
        self.armed: list[int] = []
        self.arm_failed: list[DroneResult] = []
        self.arm: CommandHandle | None = None
        self.handle: CommandHandle | None = None
        self.settled = not disarmed  # the command has gone out (or had nobody to go to)
        if disarmed:
            self.arm = gs.command(fp.Command.arm(), disarmed, timeout=timeout)
        else:
            self.handle = gs.command(cmd, drones, timeout=timeout)

    @property
    def disarmed(self) -> list[int]:
        """The drones armed first."""
        return [] if self.arm is None else list(self.arm.targets)

    def step(self) -> bool:
        """Once the ARM is answered, send the command; True from then on."""
        if self.settled:
            return True
        assert self.arm is not None
        if not self.arm.done:
            return False
        self.armed = [d for d, r in self.arm.results.items() if r.ok]
        self.arm_failed = [r for r in self.arm.results.values() if not r.ok]
        go = sorted(set(self.ready) | set(self.armed))
        if go:
            self.handle = self.gs.command(self.cmd, go, timeout=self.timeout)
        self.settled = True
        return True
