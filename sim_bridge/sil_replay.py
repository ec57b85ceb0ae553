"""Rerun the firmware on a recorded SIL flight (``corequad-sim replay --rerun`` of a log that
``corequad-sim sil --record`` wrote).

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
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any

from firmware_ref.drivers.suite import SensorHal
from firmware_ref.firmware import Firmware
from firmware_ref.params import Params
from sim_bridge.recorder import (
    CqlogError,
    EndEvent,
    EndOfLog,
    LogReader,
    Replay,
    ReplayDivergence,
    ReplaySummary,
    decode_event,
)
from sim_bridge.sil import OutputDigest

__all__ = ["SilRerunResult", "is_sil_log", "rerun_sil", "sil_rerun_report"]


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
