"""The record job: the sensor drivers against the virtual chips over a scripted truth, with
everything that crosses the HAL written to a cqlog (``corequad-sim record``).

One tick, as the runner will do it::

    clock.set(t); rig.step(t); drivers.update(t)

The rig's I2C bus and its GNSS host UART are wrapped in the recorder
(``sim_bridge.logs.recording.RecordingI2cBus`` / ``RecordingUart``), so the log holds every
transaction and every non-empty read and write with the tick's time. The header keeps what a
rerun needs to build the same firmware and drive it through the same ticks: ``params`` (every
parameter value) and ``info`` (``scenario``, ``seconds``, ``seed``, ``noise``, ``tick_us``,
``start_us``). The ticks are ``start_us + k · tick_us`` for ``k = 0 .. ticks − 1``; the end
marker gets the last tick's time.

:func:`record` is also the function the tests and ``bench/drivers.py`` call: it can observe
the drivers after every tick and keep the snapshot of every change
(``SensorDrivers.snapshot()``), the reference a rerun is compared with.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import IO, Any

from firmware_ref.drivers.suite import SensorDrivers, SensorHal
from firmware_ref.params import Params
from sim_bridge.devices.rig import SensorRig
from sim_bridge.logs.cqlog import LogWriter
from sim_bridge.logs.digest import SnapshotTrace
from sim_bridge.logs.recording import RecordingI2cBus, RecordingUart
from sim_bridge.world.clock import SimClock
from sim_bridge.world.truth import ScriptedTruth

__all__ = [
    "DEFAULT_SECONDS",
    "SCENARIOS",
    "RecordResult",
    "record",
    "record_report",
    "scenario_truth",
]

SCENARIOS = ("survey", "hover")
#: Default length of each scenario: the whole survey flight; half a minute of hover.
DEFAULT_SECONDS = {"survey": 70.0, "hover": 30.0}
HOVER_DOWN_M = -2.0  # the hover scenario holds 2 m above home


def scenario_truth(name: str, seconds: float | None = None) -> ScriptedTruth:
    """The truth of a named scenario: ``survey`` (``ScriptedTruth.survey()``, the thesis'
    10 m square) or ``hover`` (still at 2 m for ``seconds``)."""
    if name == "survey":
        return ScriptedTruth.survey()
    if name == "hover":
        return ScriptedTruth.hover(seconds or DEFAULT_SECONDS["hover"], down=HOVER_DOWN_M)
    raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")


@dataclass
class RecordResult:
    """What :func:`record` did: the ticks run, the log's size, the drivers (their outputs,
    stats and health after the last tick) and the trace of their snapshots."""

    scenario: str
    seconds: float
    ticks: int
    start_us: int
    tick_us: int
    end_us: int
    events: int
    drivers: SensorDrivers
    rig: SensorRig
    trace: SnapshotTrace
    header: dict[str, Any] = field(default_factory=dict)


Observer = Callable[[int, SensorDrivers], None]


def record(
    out: str | os.PathLike | IO[str],
    *,
    scenario: str = "survey",
    seconds: float | None = None,
    seed: int = 0,
    noise: bool = True,
    params: Mapping[str, Any] | Params | None = None,
    tick_us: int | None = None,
    start_us: int = 0,
    observe: Observer | None = None,
    keep_snapshots: bool = False,
    truth: ScriptedTruth | None = None,
    before_tick: Callable[[int, SensorRig], None] | None = None,
) -> RecordResult:
    """Run the drivers against the virtual chips over ``scenario`` for ``seconds`` (default
    :data:`DEFAULT_SECONDS`) and write the cqlog to ``out`` (a path or a text stream).

    ``params``: parameter overrides (or a :class:`Params`); ``tick_us`` defaults to the
    scheduler's tick (``sched.tick_hz``). ``observe(t, drivers)`` is called after every
    tick, ``before_tick(t, rig)`` before the chips act (fault injection: ``rig.i2c.nack_next``,
    ``rig.receiver.drop_out``, ...). ``truth`` replaces the scenario's trajectory (the
    scenario name is still logged).
    Raises ValueError for a bad scenario, length or parameter, OSError if ``out`` cannot be
    written.
    """
    p = params if isinstance(params, Params) else Params(params)
    if truth is None:
        truth = scenario_truth(scenario, seconds)
    elif scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS)}")
    if seconds is None:
        seconds = DEFAULT_SECONDS[scenario]
    if not seconds > 0:
        raise ValueError(f"recording length {seconds!r} s must be positive")
    if tick_us is None:
        tick_us = 1_000_000 // p["sched.tick_hz"]
    if tick_us < 1 or start_us < 0:
        raise ValueError(f"tick {tick_us!r} µs and start {start_us!r} µs: need tick ≥ 1, start ≥ 0")
    ticks = max(1, round(seconds * 1e6 / tick_us))
    info = {
        "scenario": scenario,
        "seconds": seconds,
        "seed": seed,
        "noise": noise,
        "tick_us": tick_us,
        "start_us": start_us,
    }
    clock = SimClock(start_us)
    rig = SensorRig(truth, clock, seed=seed, noise=noise)
    trace = SnapshotTrace(keep_snapshots)
    log = LogWriter(out, source="sim", params=dict(p), info=info)
    try:
        hal = SensorHal(
            i2c=RecordingI2cBus(rig.i2c, log, clock, 0),
            gps=RecordingUart(rig.gps_link.host, log, clock, "gps"),
        )
        drivers = SensorDrivers(hal, p)
        t = start_us
        for k in range(ticks):
            t = start_us + k * tick_us
            clock.set(t)
            if before_tick is not None:
                before_tick(t, rig)
            rig.step(t)
            drivers.update(t)
            trace.add(t, drivers.snapshot())
            if observe is not None:
                observe(t, drivers)
    except BaseException:
        log.abort()
        raise
    log.close(end_us=t)
    return RecordResult(
        scenario,
        float(seconds),
        ticks,
        start_us,
        tick_us,
        t,
        log.events_written,
        drivers,
        rig,
        trace,
        log.header,
    )


def record_report(result: RecordResult, out: str, seed: int, noise: bool) -> list[str]:
    """What ``corequad-sim record`` prints: the run, the log's size and the drivers' state."""
    try:
        size = f", {os.path.getsize(out)} bytes"
    except OSError:
        size = ""
    d = result.drivers
    return [
        f"recorded {result.scenario}, {result.seconds:g} s ({result.ticks} ticks of "
        f"{result.tick_us} µs, seed {seed}, noise {'on' if noise else 'off'}) "
        f"to {out}: {result.events} events{size}",
        f"  drivers: baro {d.baro.seq} pressures {d.baro.health.name}, compass "
        f"{d.compass.seq} samples {d.compass.health.name}, gnss seq {d.gnss.seq} "
        f"{d.gnss.health.name} ({d.gnss.state})",
        f"  snapshots: {result.trace.count} changes, digest {result.trace.digest}",
    ]
