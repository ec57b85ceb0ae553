"""Rerunning our firmware on a cqlog: ``corequad-sim replay --rerun``.

Two kinds of log, told apart by their header (:func:`is_sil_log`):

Sensor recordings (``corequad-sim record``)
-------------------------------------------
:func:`rerun` builds ``SensorDrivers`` with the log's parameters on the replay HAL and
drives them through the recorded ticks (``info.start_us``, ``info.tick_us``; else the first
event's time and the scheduler's tick), until the log is done, its end (a log cut off by a
crash), or the first divergence, which is reported with its time, device and bytes. The
replay's exceptions are not HAL errors, so no driver catches them.

SIL flights (``corequad-sim sil --record``)
-------------------------------------------
The whole firmware runs again — drivers, FC link, estimators, commander, controllers — on
the replay HAL: the I2C bus and the GNSS UART give back the recorded bytes, the FC UART the
flight controller's recorded replies, and every byte the firmware writes (I2C commands,
UBX configuration, each MSP frame with its sticks) is checked against the recording. The
operator commands come from the log's ``cmd`` events at their ticks. A firmware that
behaves as recorded reproduces the run's output digest (``firmware_digest``) bit for bit;
the first byte it writes differently is reported as a divergence (kind, time, device,
expected and actual bytes).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import IO, Any

from firmware_ref.drivers.suite import SensorDrivers, SensorHal
from firmware_ref.firmware import Firmware
from firmware_ref.params import Params
from sim_bridge.logs.cqlog import CqlogError, EndEvent, LogReader, decode_event
from sim_bridge.logs.decode import GPS_PORT
from sim_bridge.logs.digest import OutputDigest, SnapshotTrace
from sim_bridge.logs.replay import EndOfLog, Replay, ReplayDivergence, ReplaySummary

__all__ = [
    "RerunResult",
    "SilRerunResult",
    "drivers_state",
    "is_sil_log",
    "rerun",
    "rerun_report",
    "rerun_sil",
    "sil_rerun_report",
]


# -- the drivers on a sensor recording --------------------------------------------------------


@dataclass
class RerunResult:
    """What :func:`rerun` found. ``ended``: "complete" (every event replayed to the log's
    end), "end of log" (the drivers ran past a log without an end marker: a crash), or
    "divergence" (see ``summary.divergence``)."""

    summary: ReplaySummary
    ended: str
    ticks: int
    first_t: int
    last_t: int | None  # the last tick that completed
    truncated: bool
    complete: bool
    drivers: SensorDrivers
    trace: SnapshotTrace

    @property
    def ok(self) -> bool:
        return self.summary.ok

    @property
    def divergence(self):
        return self.summary.divergence

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "ended": self.ended,
            "ticks": self.ticks,
            "first_t": self.first_t,
            "last_t": self.last_t,
            "log_truncated": self.truncated,
            "log_complete": self.complete,
            "summary": self.summary.to_dict(),
            "drivers": drivers_state(self.drivers),
            "snapshot_changes": self.trace.count,
            "snapshot_digest": self.trace.digest,
        }


def rerun_report(result: RerunResult, name: str) -> list[str]:
    """The human-readable report of a rerun (``corequad-sim replay --rerun``)."""
    s = result.summary
    span = "no tick" if result.last_t is None else f"t={result.first_t}..{result.last_t} µs"
    if result.ok:
        head = f"rerun of {name}: ok ({result.ended}), no divergence"
    else:
        head = f"rerun of {name}: DIVERGED after {result.ticks} ticks"
    if result.complete:
        log_state = "complete"
    elif result.truncated:
        log_state = "cut off mid-line"
    else:
        log_state = "without an end marker"
    lines = [
        head,
        f"  {s.events_replayed} events replayed in {result.ticks} ticks ({span}); log {log_state}",
        f"  i2c: {s.i2c_transactions} transactions ({s.i2c_errors} errors replayed); "
        f"uart: {s.uart_reads} reads ({s.uart_rx_bytes} bytes), {s.uart_writes} writes "
        f"({s.uart_tx_bytes} bytes), {s.baud_changes} baud changes",
    ]
    if s.remaining or s.ignored:
        lines.append(f"  events not replayed: {s.remaining}; of other buses or ports: {s.ignored}")
    state = drivers_state(result.drivers)
    lines.append(
        "  drivers: " + ", ".join(f"{k} seq {v['seq']} {v['health']}" for k, v in state.items())
    )
    lines.append(f"  snapshots: {result.trace.count} changes, digest {result.trace.digest}")
    if s.divergence is not None:
        lines.append(f"  {s.divergence}")
    return lines


def drivers_state(drivers: SensorDrivers) -> dict[str, Any]:
    """Each driver's measurement count and health (for reports)."""
    return {
        "baro": {"seq": drivers.baro.seq, "health": drivers.baro.health.name},
        "compass": {"seq": drivers.compass.seq, "health": drivers.compass.health.name},
        "gnss": {"seq": drivers.gnss.seq, "health": drivers.gnss.health.name},
    }


def _first_event_t(source: str | os.PathLike | IO[bytes]) -> int:
    """The time of a log file's first event (0 for a stream, or a log without events)."""
    if not isinstance(source, (str, os.PathLike)):
        return 0
    reader = LogReader(source)
    try:
        for event in reader:
            return event.t
    finally:
        reader.close()
    return 0


def rerun(
    source: str | os.PathLike | IO[bytes],
    *,
    params: Mapping[str, Any] | None = None,
    tick_us: int | None = None,
    start_us: int | None = None,
    observe: Callable[[int, SensorDrivers], None] | None = None,
    keep_snapshots: bool = False,
) -> RerunResult:
    """Rerun our drivers on a cqlog: ``SensorDrivers`` with the header's parameters (plus
    ``params`` overrides) on the replay HAL (I2C bus 0, UART ``gps``), ticked from the
    header's ``info.start_us`` every ``info.tick_us`` (or the given values; without them,
    from the first event's time every ``sched.tick_hz`` tick) until the replay is done, the
    log ends, or the drivers diverge from it.

    ``observe(t, drivers)`` runs after every tick that completed; ``keep_snapshots`` keeps
    the trace of ``drivers.snapshot()`` changes (its digest is always computed, comparable
    with the recording's). Raises ``CqlogError`` (ValueError) for a bad log, ValueError for
    bad parameters, OSError if the file cannot be read.
    """
    replay = Replay.open(source)
    header = replay.header or {}
    info = header.get("info") if isinstance(header.get("info"), Mapping) else {}
    logged = header.get("params")
    p = Params(logged if isinstance(logged, Mapping) else None)
    if params:
        p.update(params)
    if tick_us is None:
        tick_us = info.get("tick_us") or 1_000_000 // p["sched.tick_hz"]
    if start_us is None:
        start_us = info.get("start_us")
        if start_us is None:  # a log from elsewhere: tick from its first event
            start_us = _first_event_t(source)
    if type(tick_us) is not int or tick_us < 1 or type(start_us) is not int or start_us < 0:
        raise ValueError(f"tick {tick_us!r} µs and start {start_us!r} µs: need integers ≥ 1, ≥ 0")
    drivers = SensorDrivers(SensorHal(replay.i2c_bus(0), replay.uart(GPS_PORT)), p)
    trace = SnapshotTrace(keep_snapshots)
    clock = replay.clock
    ended = "complete"
    ticks = 0
    last_t = None
    t = start_us
    while not replay.done:
        clock.set(t)  # type: ignore[attr-defined]
        try:
            drivers.update(t)
        except EndOfLog:
            break
        except ReplayDivergence:
            break
        ticks += 1
        last_t = t
        trace.add(t, drivers.snapshot())
        if observe is not None:
            observe(t, drivers)
        t += tick_us
    summary = replay.finish()
    reader = replay.reader
    if summary.divergence is not None:
        ended = "divergence"
    elif not (reader and reader.complete):
        ended = "end of log"
    return RerunResult(
        summary,
        ended,
        ticks,
        start_us,
        last_t,
        bool(reader and reader.truncated),
        bool(reader and reader.complete),
        drivers,
        trace,
    )


# -- the whole firmware on a SIL flight -------------------------------------------------------


@dataclass
class SilRerunResult:
    """What :func:`rerun_sil` found: ``ended`` is "complete", "end of log" (a log without
    an end marker) or "divergence"; ``digest`` the rerun's output digest and ``recorded``
    the run's configuration from the header."""

    summary: ReplaySummary
    ended: str
    ticks: int
    last_t: int | None
    digest: str
    recorded: dict[str, Any]
    commands: int
    recorded_digest: str | None = None

    @property
    def ok(self) -> bool:
        return self.summary.ok and self.ended == "complete"

    @property
    def diverged(self) -> bool:
        return self.ended in ("divergence", "outputs differ")

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "ended": self.ended,
            "ticks": self.ticks,
            "last_t_us": self.last_t,
            "firmware_digest": self.digest,
            "recorded_digest": self.recorded_digest,
            "commands": self.commands,
            "recorded": self.recorded,
            "replay": self.summary.to_dict(),
        }


def is_sil_log(source: str | os.PathLike) -> bool:
    """Whether a cqlog was written by a SIL run (its header carries ``info.sil``)."""
    reader = LogReader(source)
    try:
        info = (reader.header or {}).get("info")
        return isinstance(info, Mapping) and isinstance(info.get("sil"), Mapping)
    finally:
        reader.close()


def rerun_sil(
    source: str | os.PathLike | IO[bytes], params: Mapping[str, Any] | None = None
) -> SilRerunResult:
    """Run the firmware on a SIL recording until the log is done or the firmware diverges.
    ``params`` override the recorded parameters (a changed firmware to test against the
    recorded flight). Raises ``CqlogError`` for a log that is not a SIL recording."""
    replay = Replay.open(source)
    header = replay.header or {}
    info = header.get("info") if isinstance(header.get("info"), Mapping) else {}
    recorded = info.get("sil")
    if not isinstance(recorded, Mapping):
        raise CqlogError("not a SIL recording: the header has no info.sil (see sil --record)")
    tick_us = info.get("tick_us", 1000)
    if type(tick_us) is not int or tick_us < 1:
        raise CqlogError(f"info.tick_us is {tick_us!r}, expected a positive integer")
    logged = header.get("params")
    p = Params(logged if isinstance(logged, Mapping) else None)
    if params:
        p.update(params)
    fc = replay.uart("fc", p["fc.baud"])
    hal = None
    if recorded.get("sensors") == "chips":
        hal = SensorHal(replay.i2c_bus(0), replay.uart("gps"))
    fw = Firmware(p, hal=hal, fc=fc)
    m, commander = fw.sensors, fw.commander
    clock = replay.clock
    digest = OutputDigest()
    ticks = commands = 0
    last_t = None
    t = info.get("start_us", 0)
    while not replay.done:
        clock.set(t)  # type: ignore[attr-defined]
        try:
            for c in replay.commands_due(t):
                commands += 1
                if c.name != "cut_motors":  # the runner's, not the firmware's
                    getattr(commander, c.name)(*c.args)
            m.link_rx_us = t
            digest.add(fw.tick(t))
        except (EndOfLog, ReplayDivergence):
            break
        ticks += 1
        last_t = t
        t += tick_us
    summary = replay.finish()
    reader = replay.reader
    ended = "complete"
    end = replay.end or (_end_marker(source) if isinstance(source, (str, os.PathLike)) else None)
    recorded_digest = end.digest if end is not None else None
    if summary.divergence is not None:
        ended = "divergence"
    elif not (reader and reader.complete) and end is None:
        ended = "end of log"
    elif recorded_digest is not None and recorded_digest != digest.hexdigest():
        # every byte written matched, yet the commands differ: outputs the HAL did not carry
        ended = "outputs differ"
    return SilRerunResult(summary, ended, ticks, last_t, digest.hexdigest(), dict(recorded),
                          commands, recorded_digest)  # fmt: skip


def _end_marker(path: str | os.PathLike) -> EndEvent | None:
    """The end marker of a log file, read from its last line (without reading the log)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - 512))
        tail = f.read().rstrip(b"\n").rsplit(b"\n", 1)[-1]
    try:
        event = decode_event(json.loads(tail))
    except (ValueError, CqlogError):
        return None
    return event if isinstance(event, EndEvent) else None


def sil_rerun_report(result: SilRerunResult, name: str) -> list[str]:
    """The human-readable report of a SIL rerun."""
    r = result.recorded
    head = (
        f"rerun of {name}: ok, the firmware reproduced the recorded flight"
        if result.ok
        else f"rerun of {name}: {'DIVERGED: ' if result.diverged else ''}{result.ended}"
    )
    s = result.summary
    lines = [
        head,
        f"  recorded: sil {r.get('scenario')} --sensors {r.get('sensors')} --fc {r.get('fc')} "
        f"--seed {r.get('seed')}",
        f"  {result.ticks} ticks (to t={result.last_t} µs), {result.commands} operator commands, "
        f"{s.events_replayed} events replayed",
        f"  i2c: {s.i2c_transactions} transactions; uart: {s.uart_reads} reads "
        f"({s.uart_rx_bytes} bytes), {s.uart_writes} writes ({s.uart_tx_bytes} bytes)",
        f"  firmware_digest {result.digest} "
        f"(recorded {result.recorded_digest or 'not in the log'})",
    ]
    if s.divergence is not None:
        lines.append(f"  {s.divergence}")
    return lines
