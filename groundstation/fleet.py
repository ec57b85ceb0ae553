"""The ground station's fleet model and command tracker (docs/fleet-protocol.md §5–§7.2).

Pure logic with an injectable clock and no threads: whoever owns the serial link (the
:class:`groundstation.link.GroundStation`, a test, the console) feeds every frame the relay
sends to :meth:`Fleet.handle_frame` and sends what :meth:`Fleet.poll` returns.

What a :class:`Fleet` keeps:

- the ground station's :class:`protocol.fleet.SequenceCounter` (epoch chosen by
  :func:`choose_epoch`: ``max(stored + 1, UNIX seconds)``, persisted by
  :func:`reserve_epoch` in a small state file, or given);
- a :class:`protocol.fleet.ReplayWindow` and so the latest ``seq`` (the echo) per drone;
- the drone table (:attr:`Fleet.drones`, :class:`DroneState`): last telemetry and
  heartbeat, mode, the MAC and RSSI of its latest accepted packet, link quality as the
  ground station hears it, last-heard time, epoch and reboots;
- rejection counters (:attr:`Fleet.rejects`, keyed by ``protocol.fleet.REJECT_REASONS``);
- the command tracker: :meth:`Fleet.command` returns a :class:`CommandHandle` whose
  per-drone :class:`DroneResult` ends ACKED (with the drone's result code), NO_ANSWER
  (deadline passed), SUPERSEDED or CANCELLED;
- a queue of :class:`FleetEvent` (log lines, warnings) drained by :meth:`Fleet.drain_events`.

Tracker rules (§7.2): every attempt is a new packet (new ``seq``, current echo); an ACK
naming the ``seq`` of any attempt ends the drone's entry; retries follow a
:class:`RetryPolicy` back-off until the deadline, ABORT's policy being the fastest; a
TX_STATUS failure of a scheduled attempt allows one immediate retry; STALE_COMMAND is
retried at once (the ACK carried the drone's current ``seq``). TAKEOFF, GOTO, ARM, DISARM to
"all" go as one unicast per known drone; ABORT and LAND to "all" go first as one broadcast
(counted as every drone's first attempt), then per-drone unicasts until each drone ACKs;
such a handle also adopts drones first heard before its deadline. A new command to a drone
supersedes that drone's pending commands (retries of an old GOTO must not re-target it),
except that only a new ABORT supersedes a pending ABORT, and PING neither supersedes nor is
superseded. A drone not heard yet has no echo: commands that need a fresh echo wait for its
first packet; LAND, ABORT and PING go at once (to the broadcast MAC when its MAC is unknown).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from firmware_ref.params import PARAMS
from groundstation.geodesy import geodetic_to_ned
from protocol import fleet as fp
from protocol import serial_link as sl
from protocol.espnow import BROADCAST_MAC, format_mac

__all__ = [
    "ABORT_RETRY",
    "ACKED",
    "AIRBORNE_MODES",
    "BROADCAST_TO_ALL",
    "CANCELLED",
    "DEFAULT_RETRY",
    "DEFAULT_TIMEOUT_S",
    "HEARTBEAT_INTERVAL_S",
    "LINK_LOSS_LAND_S",
    "LINK_QUALITY_WINDOW_S",
    "LINK_TIMEOUT_S",
    "MAX_STALE_RETRIES",
    "MODE_DISARMED",
    "NOMINAL_DRONE_RATE_HZ",
    "NOT_SENT",
    "NO_ANSWER",
    "OK_RESULTS",
    "PENDING",
    "SILENT_AFTER_S",
    "SUPERSEDED",
    "CommandHandle",
    "DroneResult",
    "DroneState",
    "Fleet",
    "FleetEvent",
    "RetryPolicy",
    "choose_epoch",
    "describe_detail",
    "home_offset_ned",
    "mode_label",
    "read_epoch_state",
    "reserve_epoch",
    "result_name",
]

DEFAULT_TIMEOUT_S = 5.0  # a command's deadline unless the caller gives one
HEARTBEAT_INTERVAL_S = 1.0  # §4.5: 1 Hz
SILENT_AFTER_S = 3.0  # a drone not heard for this long is reported silent
LINK_QUALITY_WINDOW_S = 5.0  # §4.4/§4.5: link quality over the last 5 s
NOMINAL_DRONE_RATE_HZ = 11.0  # §7.1: 10 Hz TELEMETRY + 1 Hz HEARTBEAT
MAX_STALE_RETRIES = 3  # STALE_COMMAND answers retried at once before giving up
# ACKs of a finished command are still recognised (as late) for this long
_SENT_MEMORY_S = 60.0
# After the port (re)opens, nothing is sent until the relay has answered (its BOOT status, or
# the reply to the link's STATUS_REQUEST): bytes written while an ESP32 resets are lost, and a
# command re-sent on the BOOT that follows would reach the drones twice. A relay that never
# answers is written to anyway after this long.
RELAY_READY_TIMEOUT_S = 2.0
_TX_MEMORY = 1024  # RADIO_TX handles remembered for their TX_STATUS

# Per-drone result states
PENDING = "pending"
ACKED = "acked"
NO_ANSWER = "no_answer"
NOT_SENT = "not_sent"  # the deadline passed and no attempt ever left the port
SUPERSEDED = "superseded"
CANCELLED = "cancelled"

OK_RESULTS = frozenset({fp.ACCEPTED, fp.ALREADY_IN_MODE})  # ACK results that are a success
BROADCAST_TO_ALL = frozenset({fp.ABORT, fp.LAND})  # "to all": one broadcast first (§7.2)
AIRBORNE_MODES = frozenset({2, 3, 4, 5, 6, 7, 8})  # TAKEOFF … MISSION: a reboot is an incident
MODE_DISARMED = 0  # protocol.fleet.MODE_NAMES
# the drones' ground-link failsafe (firmware_ref.commander): hold this long after the last
# fresh ground-station packet, then land this long later
LINK_TIMEOUT_S = PARAMS["cmd.link_timeout_ms"].default / 1000
LINK_LOSS_LAND_S = PARAMS["cmd.link_loss_land_ms"].default / 1000
_PRIORITY = {fp.ABORT: 0, fp.LAND: 1}  # poll order: ABORT first, then LAND, then the rest


@dataclass(frozen=True)
class RetryPolicy:
    """Back-off of a command's retries: after attempt *n* (1-based) wait
    ``min(max_s, first_s · factor^(n−1))`` seconds for its ACK before the next attempt."""

    first_s: float
    factor: float
    max_s: float

    def __post_init__(self) -> None:
        for name in ("first_s", "factor", "max_s"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: must be a positive number, got {value!r}")
        if self.factor < 1:
            raise ValueError(f"factor: must be >= 1, got {self.factor!r}")
        if self.max_s < self.first_s:
            raise ValueError(f"max_s: {self.max_s!r} is below first_s {self.first_s!r}")

    def wait_after(self, attempt: int) -> float:
        """Seconds to wait for an ACK after attempt number ``attempt`` (1-based)."""
        return min(self.max_s, self.first_s * self.factor ** (attempt - 1))


# Well above ESP-NOW's 5–100 ms latency (§2, §7.2); ABORT: 4× faster at first, capped at 4 Hz.
DEFAULT_RETRY = RetryPolicy(first_s=0.25, factor=1.5, max_s=1.0)
ABORT_RETRY = RetryPolicy(first_s=0.1, factor=1.25, max_s=0.25)


def result_name(code: int | None) -> str | None:
    """The name of an ACK result code (``RESULT_n`` for codes this version does not define)."""
    if code is None:
        return None
    return fp.RESULT_NAMES.get(code, f"RESULT_{code}")


def _health_names(flags: int) -> list[str]:
    return [name for name, bit in fp.HEALTH_BITS.items() if flags & bit]


def describe_detail(result: int, detail: int) -> str:
    """A human reading of an ACK's ``detail`` (§4.3), '' when it carries nothing."""
    if result == fp.LOW_BATTERY:
        return f"battery {detail} mV"
    if result == fp.NO_GNSS_FIX:
        return f"fix {fp.GNSS_FIX_NAMES.get(detail, detail)}"
    if result == fp.FAILSAFE_ACTIVE:
        return "health " + ("|".join(_health_names(detail)) or f"0x{detail:x}")
    if result == fp.PREARM_FAILED:
        return f"flags 0x{detail:x}"
    if result == fp.STALE_COMMAND:
        names = {v: k for k, v in fp.STALE_DETAIL.items()}
        return f"echo {names.get(detail, detail)}"
    return f"detail {detail}" if detail else ""


# -- epochs ---------------------------------------------------------------------------------


def choose_epoch(stored: int | None, unix_s: float) -> int:
    """The ground station's epoch (§6.3): ``max(stored + 1, UNIX seconds)``, at least 1.

    Monotonic across runs as long as the stored epoch is kept, and even on a fresh install
    as long as the clock is right."""
    if stored is not None and (isinstance(stored, bool) or not isinstance(stored, int)):
        raise ValueError(f"stored: expected an epoch (int) or None, got {stored!r}")
    if not isinstance(unix_s, (int, float)) or not math.isfinite(unix_s):
        raise ValueError(f"unix_s: expected a time in seconds, got {unix_s!r}")
    epoch = max((stored or 0) + 1, int(unix_s), 1)
    if epoch > 0xFFFFFFFF:
        raise ValueError(f"epoch: {epoch} exceeds the 32-bit epoch")
    return epoch


def read_epoch_state(path: str | os.PathLike[str]) -> int | None:
    """The epoch stored in the state file at ``path`` (``None`` if there is no file).
    ``ValueError`` if the file is not an epoch state; ``OSError`` if it cannot be read."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        return None
    try:
        state = json.loads(text)
        epoch = state["epoch"]
    except (ValueError, TypeError, KeyError):
        raise ValueError(f"epoch state {os.fspath(path)}: not an epoch state file") from None
    if isinstance(epoch, bool) or not isinstance(epoch, int) or not 1 <= epoch <= 0xFFFFFFFF:
        raise ValueError(f"epoch state {os.fspath(path)}: epoch {epoch!r} is out of range")
    return epoch


def reserve_epoch(path: str | os.PathLike[str], unix_s: float) -> int:
    """Choose the next epoch from the state file at ``path`` and the clock, and commit it
    there (atomically, fsynced) before it is used: a crash after this call can never make
    the next run reuse it. ``OSError``/``ValueError`` if the file cannot be read or written."""
    epoch = choose_epoch(read_epoch_state(path), unix_s)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".epoch-", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"epoch": epoch, "note": "corequad ground station epoch (§6.3)"}, f)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return epoch


# -- events ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class FleetEvent:
    """Something worth a log line or the operator's attention.

    ``kind``: drone_new, drone_reboot (a higher epoch), drone_restart (a lower sequence
    with a fresh echo: re-acquired), drone_silent, drone_back, telemetry, heartbeat,
    command, command_sent, ack, stale_retry, command_result, late_ack, unmatched_ack,
    tx_failed, relay_status, relay_boot, relay_log, link_down, epoch. ``level``: debug, info,
    warning, error. ``data`` holds JSON-ready values."""

    time: float
    kind: str
    drone: int | None = None
    level: str = "info"
    message: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"event": self.kind, "level": self.level}
        if self.drone is not None:
            out["drone"] = self.drone
        if self.message:
            out["message"] = self.message
        out.update(self.data)
        return out


# -- drones ---------------------------------------------------------------------------------


class DroneState:
    """What the ground station knows of one drone. Read it; :class:`Fleet` updates it.

    ``mac``/``rssi_dbm``: of the latest accepted packet (replies go to that MAC, §5);
    ``last_heard``/``first_heard``: clock times; ``epoch``: of its latest packet;
    ``telemetry``/``heartbeat``: the latest payloads (``protocol.fleet`` objects) and the
    times they came; ``mode``: from whichever of the two came last."""

    __slots__ = (
        "_history",
        "epoch",
        "first_heard",
        "heartbeat",
        "heartbeat_at",
        "id",
        "last_heard",
        "mac",
        "mode",
        "packets",
        "reboots",
        "rssi_dbm",
        "silent",
        "telemetry",
        "telemetry_at",
        "tx_failures",
    )

    def __init__(self, drone_id: int, now: float) -> None:
        self.id = drone_id
        self.mac: bytes | None = None
        self.rssi_dbm: int | None = None
        self.epoch: int | None = None
        self.reboots = 0
        self.first_heard = now
        self.last_heard = now
        self.telemetry: fp.Telemetry | None = None
        self.telemetry_at: float | None = None
        self.heartbeat: fp.Heartbeat | None = None
        self.heartbeat_at: float | None = None
        self.mode: int | None = None
        self.packets = 0  # accepted packets
        self.tx_failures = 0  # our sends to it that the relay reported failed
        self.silent = False
        self._history: deque[tuple[float, int]] = deque()  # (time, counter) in the window

    def _heard(self, now: float, counter: int) -> None:
        self.last_heard = now
        self.packets += 1
        self._history.append((now, counter))
        self._trim(now)

    def _trim(self, now: float) -> None:
        history = self._history
        while history and history[0][0] < now - LINK_QUALITY_WINDOW_S:
            history.popleft()

    def _restarted(self, now: float) -> None:
        """A new life of the drone (a reboot, a restart): its counter and history begin again."""
        self.reboots += 1
        self._history.clear()
        self.first_heard = now

    def age(self, now: float) -> float:
        """Seconds since its latest accepted packet."""
        return max(0.0, now - self.last_heard)

    def link_quality(self, now: float) -> int:
        """% of its packets the ground station received over the last 5 s.

        Its sequence counter numbers every packet it sends (all go to the ground station),
        so gaps are losses; a drone heard less than its nominal 11 packets/s over the part
        of the window since it was first heard also loses quality (a silent drone drops to
        0 without any packet telling so)."""
        self._trim(now)
        history = self._history
        if not history:
            return 0
        counters = [c for _, c in history]
        span = max(counters) - min(counters) + 1
        covered = min(LINK_QUALITY_WINDOW_S, max(0.0, now - self.first_heard))
        expected = max(span, covered * NOMINAL_DRONE_RATE_HZ)
        return max(0, min(100, round(100 * len(history) / expected)))

    @property
    def mode_name(self) -> str | None:
        if self.mode is None:
            return None
        return fp.MODE_NAMES.get(self.mode, f"MODE_{self.mode}")

    @property
    def position_ned_m(self) -> tuple[float, float, float] | None:
        t = self.telemetry
        if t is None:
            return None
        return (t.north_mm / 1000, t.east_mm / 1000, t.down_mm / 1000)

    @property
    def altitude_m(self) -> float | None:
        """Height above home (−down)."""
        t = self.telemetry
        return None if t is None else -t.down_mm / 1000

    @property
    def velocity_ned_m_s(self) -> tuple[float, float, float] | None:
        t = self.telemetry
        if t is None:
            return None
        return (t.vn_mm_s / 1000, t.ve_mm_s / 1000, t.vd_mm_s / 1000)

    @property
    def attitude_deg(self) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) in degrees."""
        t = self.telemetry
        if t is None:
            return None
        return (t.roll_cdeg / 100, t.pitch_cdeg / 100, t.yaw_cdeg / 100)

    @property
    def battery_v(self) -> float | None:
        t = self.telemetry
        return None if t is None else t.battery_mv / 1000

    @property
    def battery_percent(self) -> int | None:
        t = self.telemetry
        return None if t is None or t.battery_percent == 255 else t.battery_percent

    @property
    def mission(self) -> tuple[int, int] | None:
        """The uploaded mission's progress: (waypoint flown to or resumed at, waypoints);
        the first equals the second once it finished. None without telemetry or with no
        mission on the drone."""
        t = self.telemetry
        if t is None or t.mission_count == 0:
            return None
        return (t.mission_item, t.mission_count)

    @property
    def gnss_fix(self) -> int | None:
        t = self.telemetry
        return None if t is None else t.gnss_fix

    @property
    def satellites(self) -> int | None:
        t = self.telemetry
        return None if t is None else t.satellites

    @property
    def health(self) -> int | None:
        """Fault flags of the latest telemetry or heartbeat."""
        latest = self._latest()
        return None if latest is None else latest.health

    @property
    def health_flags(self) -> list[str]:
        health = self.health
        return [] if health is None else _health_names(health)

    @property
    def drone_link_quality(self) -> int | None:
        """How the drone hears the ground station (% over 5 s, from its telemetry)."""
        t = self.telemetry
        return None if t is None or t.link_quality == 255 else t.link_quality

    @property
    def firmware(self) -> tuple[int, int, int] | None:
        h = self.heartbeat
        return None if h is None else (h.fw_major, h.fw_minor, h.fw_patch)

    @property
    def home(self) -> tuple[float, float, float] | None:
        """Geodetic home (lat °, lon °, height above MSL m) from its heartbeat, if set."""
        h = self.heartbeat
        if h is None or fp.HOME_UNKNOWN in (h.home_lat_e7, h.home_lon_e7, h.home_alt_mm):
            return None
        return (h.home_lat_e7 / 1e7, h.home_lon_e7 / 1e7, h.home_alt_mm / 1000)

    def _latest(self) -> fp.Telemetry | fp.Heartbeat | None:
        if self.telemetry_at is None:
            return self.heartbeat
        if self.heartbeat_at is None or self.telemetry_at >= self.heartbeat_at:
            return self.telemetry
        return self.heartbeat

    def as_dict(self, now: float) -> dict[str, Any]:
        """A JSON-ready row of the fleet table."""
        return {
            "id": self.id,
            "mode": self.mode_name,
            "altitude_m": self.altitude_m,
            "position_ned_m": _listed(self.position_ned_m),
            "velocity_ned_m_s": _listed(self.velocity_ned_m_s),
            "attitude_deg": _listed(self.attitude_deg),
            "battery_v": self.battery_v,
            "battery_percent": self.battery_percent,
            "gnss_fix": self.gnss_fix,
            "satellites": self.satellites,
            "health": self.health_flags,
            "link_quality": self.link_quality(now),
            "drone_link_quality": self.drone_link_quality,
            "rssi_dbm": self.rssi_dbm,
            "last_heard_s": round(self.age(now), 3),
            "silent": self.silent,
            "mac": None if self.mac is None else format_mac(self.mac),
            "epoch": self.epoch,
            "reboots": self.reboots,
            "firmware": None if self.firmware is None else ".".join(map(str, self.firmware)),
            "home": _listed(self.home),
            "mission": _listed(self.mission),
        }

    def __repr__(self) -> str:
        return f"DroneState(id={self.id}, mode={self.mode_name}, packets={self.packets})"


def mode_label(row: dict[str, Any]) -> str | None:
    """A table row's mode as the tables show it: with a mission's progress in MISSION
    ("MISSION 2/3": flying to the second waypoint of three)."""
    mode, mission = row.get("mode"), row.get("mission")
    if mode == "MISSION" and mission is not None:
        item, count = mission
        return f"{mode} {min(item + 1, count)}/{count}"
    return mode


def _listed(value: tuple[float, ...] | None) -> list[float] | None:
    return None if value is None else list(value)


def home_offset_ned(
    origin: tuple[float, float, float], home: tuple[float, float, float]
) -> tuple[float, float, float]:
    """NED metres of ``home`` (lat °, lon °, height m) from ``origin``, on the tangent plane
    at the origin (:func:`groundstation.geodesy.geodetic_to_ned`; millimetres over a field's
    few hundred metres; the drones' homes are metres apart)."""
    return geodetic_to_ned(origin, *home)


# -- commands ---------------------------------------------------------------------------------


class DroneResult:
    """One drone's outcome of a command.

    ``status``: PENDING, ACKED (``result`` = the ACK's code, ``result_name``, ``detail``),
    NO_ANSWER (deadline passed without an ACK), NOT_SENT (deadline passed and no attempt
    left the port: ``reason`` says why, "link down", "relay not ready" or "drone not heard"),
    SUPERSEDED (a newer command to the drone replaced it) or CANCELLED. ``attempts``:
    packets written to the relay that could have reached it (a broadcast counts);
    ``rtt_s``: from the answered attempt to its ACK."""

    __slots__ = ("attempts", "detail", "drone", "finished_at", "reason", "result", "rtt_s",
                 "status")  # fmt: skip

    def __init__(self, drone: int) -> None:
        self.drone = drone
        self.status = PENDING
        self.result: int | None = None
        self.detail = 0
        self.attempts = 0
        self.rtt_s: float | None = None
        self.finished_at: float | None = None
        self.reason = ""  # why NOT_SENT

    @property
    def result_name(self) -> str | None:
        return result_name(self.result)

    @property
    def final(self) -> bool:
        return self.status != PENDING

    @property
    def ok(self) -> bool:
        """ACKed with ACCEPTED or ALREADY_IN_MODE."""
        return self.status == ACKED and self.result in OK_RESULTS

    @property
    def refused(self) -> bool:
        """ACKed with any other result."""
        return self.status == ACKED and self.result not in OK_RESULTS

    def describe(self) -> str:
        """One line: ``ACCEPTED (1 attempt, 12 ms)``, ``refused: LOW_BATTERY (battery
        3300 mV)``, ``no answer (7 attempts)``…"""
        plural = "s" if self.attempts != 1 else ""
        if self.status == ACKED:
            if self.ok:
                rtt = "" if self.rtt_s is None else f", {self.rtt_s * 1000:.0f} ms"
                return f"{self.result_name} ({self.attempts} attempt{plural}{rtt})"
            assert self.result is not None
            detail = describe_detail(self.result, self.detail)
            return f"refused: {self.result_name}" + (f" ({detail})" if detail else "")
        if self.status == NO_ANSWER:
            return f"no answer ({self.attempts} attempt{plural})"
        if self.status == NOT_SENT:
            return f"not sent ({self.reason or 'link down'})"
        if self.status == SUPERSEDED:
            return "superseded by a newer command"
        return self.status

    def as_dict(self) -> dict[str, Any]:
        return {
            "drone": self.drone,
            "status": self.status,
            "ok": self.ok,
            "result": self.result_name,
            "detail": self.detail,
            "attempts": self.attempts,
            "rtt_s": None if self.rtt_s is None else round(self.rtt_s, 4),
            **({"reason": self.reason} if self.status == NOT_SENT else {}),
            "text": self.describe(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DroneResult:
        """The result :meth:`as_dict` wrote (as the service sends it to its clients)."""
        out = cls(int(data["drone"]))
        out.status = str(data["status"])
        name = data.get("result")
        if name is not None:
            codes = {v: k for k, v in fp.RESULT_NAMES.items()}
            out.result = codes.get(name)
            if out.result is None and str(name).startswith("RESULT_"):
                out.result = int(str(name)[len("RESULT_") :])
        out.detail = int(data.get("detail") or 0)
        out.attempts = int(data.get("attempts") or 0)
        out.rtt_s = data.get("rtt_s")
        out.reason = str(data.get("reason") or "")
        return out

    def __repr__(self) -> str:
        return f"DroneResult(drone={self.drone}, {self.describe()})"


class _Target:
    """Tracker state of one drone within one command."""

    __slots__ = ("first_seq", "last_immediate", "last_seq", "next_at", "result", "retry_now",
                 "stale", "step")  # fmt: skip

    def __init__(self, drone: int, next_at: float) -> None:
        self.result = DroneResult(drone)
        self.next_at = next_at
        self.first_seq = 0  # the seq of the first attempt the drone may have heard
        self.last_seq = 0
        self.step = 0  # scheduled attempts so far: the back-off position
        self.retry_now = False  # the next attempt is an immediate retry (after a TX failure)
        self.last_immediate = False  # the latest attempt was such an immediate retry
        self.stale = 0  # STALE_COMMAND answers retried


class CommandHandle:
    """A command being tracked. ``results[drone]`` is each drone's :class:`DroneResult`.

    ``all_drones``: sent to "all"; ``broadcast``: ABORT/LAND to all (a broadcast went
    first); ``targets``: the drones tracked so far (an all-drones broadcast adopts drones
    first heard before ``deadline``). ``done``: every tracked drone has a final result."""

    def __init__(
        self,
        handle_id: int,
        command: fp.Command,
        targets: list[int],
        *,
        all_drones: bool,
        broadcast: bool,
        created: float,
        deadline: float,
        retry: RetryPolicy,
    ) -> None:
        self.id = handle_id
        self.command = command
        self.all_drones = all_drones
        self.broadcast = broadcast
        self.created = created
        self.deadline = deadline
        self.retry = retry
        self.broadcast_seq: int | None = None
        self._targets: dict[int, _Target] = {d: _Target(d, created) for d in targets}
        self._broadcast_due = broadcast
        self._closed = False  # cancelled: adopts no more drones

    @property
    def name(self) -> str:
        return self.command.command_name

    @property
    def targets(self) -> list[int]:
        return sorted(self._targets)

    @property
    def results(self) -> dict[int, DroneResult]:
        return {d: self._targets[d].result for d in sorted(self._targets)}

    @property
    def done(self) -> bool:
        return all(t.result.final for t in self._targets.values())

    @property
    def ok(self) -> bool:
        """Done, at least one drone, and every drone ACCEPTED or ALREADY_IN_MODE."""
        return bool(self._targets) and all(t.result.ok for t in self._targets.values())

    def pending(self) -> list[int]:
        return [d for d, t in sorted(self._targets.items()) if not t.result.final]

    def refused(self) -> list[int]:
        return [d for d, t in sorted(self._targets.items()) if t.result.refused]

    def unanswered(self) -> list[int]:
        """Drones that were sent the command and did not answer."""
        return [d for d, t in sorted(self._targets.items()) if t.result.status == NO_ANSWER]

    def unsent(self) -> list[int]:
        """Drones the command never reached the port for (link down, relay not ready)."""
        return [d for d, t in sorted(self._targets.items()) if t.result.status == NOT_SENT]

    def cancel(self, now: float | None = None) -> None:
        """Stop retrying: every pending drone ends CANCELLED (and no drone is adopted)."""
        for target in self._targets.values():
            if not target.result.final:
                target.result.status = CANCELLED
                target.result.finished_at = now
        self._broadcast_due = False
        self._closed = True

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "command": self.name,
            "args": dict(self.command.params),
            "all": self.all_drones,
            "broadcast": self.broadcast,
            "results": [r.as_dict() for r in self.results.values()],
        }

    def __repr__(self) -> str:
        states = ", ".join(f"{d}: {r.describe()}" for d, r in self.results.items())
        return f"CommandHandle(#{self.id} {self.name} {{{states}}})"


def _check_drone_id(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 254:
        raise ValueError(f"drone: a drone id is 1..254, got {value!r}")
    return value


def _as_key(key: Any) -> fp.FleetKey:
    if isinstance(key, fp.FleetKey):
        return key
    if isinstance(key, (bytes, bytearray)):
        return fp.FleetKey(bytes(key))
    raise ValueError(f"key: expected a FleetKey or 32 bytes, got {type(key).__name__}")


# -- the fleet ------------------------------------------------------------------------------


class Fleet:
    """The ground station's side of the fleet protocol (see the module doc).

    ``key``: the fleet key (:class:`protocol.fleet.FleetKey` or its 32 bytes). ``epoch``: the
    ground station's epoch; if ``None`` it is reserved in ``state_file`` (if given) or taken
    from ``unix_time()`` (:func:`choose_epoch`). ``clock``: monotonic seconds, used for every
    timestamp (``poll(now)`` may pass its own ``now``, from the same clock).
    ``firmware``: the version sent in the ground station's heartbeats.
    """

    def __init__(
        self,
        key: fp.FleetKey | bytes,
        *,
        clock: Callable[[], float] = time.monotonic,
        epoch: int | None = None,
        state_file: str | os.PathLike[str] | None = None,
        unix_time: Callable[[], float] = time.time,
        retry: RetryPolicy = DEFAULT_RETRY,
        abort_retry: RetryPolicy = ABORT_RETRY,
        default_timeout: float = DEFAULT_TIMEOUT_S,
        heartbeat_interval: float = HEARTBEAT_INTERVAL_S,
        silent_after: float = SILENT_AFTER_S,
        firmware: tuple[int, int, int] = (0, 0, 0),
        max_events: int = 10_000,
    ) -> None:
        self.key = _as_key(key)
        if not callable(clock):
            raise ValueError(f"clock: expected a callable, got {clock!r}")
        self.clock = clock
        for name, value in (
            ("default_timeout", default_timeout),
            ("heartbeat_interval", heartbeat_interval),
            ("silent_after", silent_after),
        ):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: must be a positive number of seconds, got {value!r}")
        for name, policy in (("retry", retry), ("abort_retry", abort_retry)):
            if not isinstance(policy, RetryPolicy):
                raise ValueError(f"{name}: expected a RetryPolicy, got {policy!r}")
        if (
            not isinstance(firmware, tuple)
            or len(firmware) != 3
            or not all(isinstance(v, int) and 0 <= v <= 255 for v in firmware)
        ):
            raise ValueError(
                f"firmware: expected (major, minor, patch) of 0..255, got {firmware!r}"
            )
        self.retry = retry
        self.abort_retry = abort_retry
        self.default_timeout = float(default_timeout)
        self.heartbeat_interval = float(heartbeat_interval)
        self.silent_after = float(silent_after)
        self.firmware = firmware
        self.state_file = state_file
        self._unix_time = unix_time
        if epoch is None:
            epoch = (
                reserve_epoch(state_file, unix_time())
                if state_file is not None
                else choose_epoch(None, unix_time())
            )
        self.seq = fp.SequenceCounter(epoch)
        self.window = fp.ReplayWindow(64)
        self.drones: dict[int, DroneState] = {}
        self.rejects: dict[str, int] = dict.fromkeys(fp.REJECT_REASONS, 0)
        self.foreign_fleets: dict[int, int] = {}  # fleet id -> packets (WRONG_FLEET)
        self._abandoned: dict[int, int] = {}  # drone -> highest epoch left by a restart
        self.tx_failures: dict[str, int] = {}
        self.accepted = 0
        self.ignored = 0  # authentic packets that mean nothing here (a COMMAND from a drone)
        self.relay: sl.RelayStatus | None = None
        self.events: deque[FleetEvent] = deque(maxlen=max_events)
        self._start = clock()
        self._next_heartbeat: float | None = None
        self._tx_handle = 0
        self._tx: OrderedDict[int, tuple[int, int | None]] = OrderedDict()  # handle -> seq, dst
        self._sent: OrderedDict[int, tuple[CommandHandle, int | None, float]] = OrderedDict()
        self._active: list[CommandHandle] = []
        self._handle_ids = 0
        self._relay_ready_by: float | None = None  # set while waiting for the relay to answer
        self.link_up = True  # the port to the relay is open (the owner of the link says)
        self._emit("epoch", message=f"ground station epoch {epoch}", data={"epoch": epoch})

    # -- small helpers ----------------------------------------------------------------

    @property
    def epoch(self) -> int:
        return self.seq.epoch

    def _now(self, now: float | None) -> float:
        return self.clock() if now is None else now

    def _emit(
        self,
        kind: str,
        drone: int | None = None,
        level: str = "info",
        message: str = "",
        data: dict[str, Any] | None = None,
        now: float | None = None,
    ) -> None:
        self.events.append(FleetEvent(self._now(now), kind, drone, level, message, data or {}))

    def drain_events(self) -> list[FleetEvent]:
        """The events since the last call, oldest first (the queue keeps ``max_events``)."""
        out = list(self.events)
        self.events.clear()
        return out

    def _next_seq(self, now: float) -> int:
        try:
            return self.seq.next()
        except OverflowError:  # 2³² packets in one epoch: start the next, as after a reboot
            epoch = self.seq.epoch + 1
            if self.state_file is not None:
                epoch = max(epoch, reserve_epoch(self.state_file, self._unix_time()))
            self.seq = fp.SequenceCounter(epoch)
            self._emit(
                "epoch",
                level="warning",
                message=f"new epoch {epoch}",
                now=now,
                data={"epoch": epoch},
            )
            return self.seq.next()

    def echo(self, drone: int) -> int:
        """The echo for packets to ``drone``: the highest ``seq`` accepted from it (0: none)."""
        return self.window.highest(drone)

    def known(self) -> list[int]:
        """The drones heard so far, in id order."""
        return sorted(self.drones)

    def forget(self, drone: int) -> None:
        """Drop a drone's state and replay window: only on the operator's explicit request
        (e.g. a drone re-provisioned with a fresh NVS, §7.2)."""
        _check_drone_id(drone)
        self.drones.pop(drone, None)
        self.window.forget(drone)

    def _packet(
        self, payload: fp.Command | fp.Heartbeat, dst: int, now: float
    ) -> tuple[sl.RadioTx, int]:
        seq = self._next_seq(now)
        echo = 0 if dst == fp.BROADCAST_ID else self.echo(dst)
        data = fp.encode_packet(
            self.key, payload, src=fp.GROUND_STATION_ID, dst=dst, seq=seq, echo=echo
        )
        state = self.drones.get(dst)
        mac = state.mac if state is not None and state.mac is not None else BROADCAST_MAC
        self._tx_handle = (self._tx_handle + 1) & 0xFFFF
        handle = self._tx_handle
        self._tx[handle] = (seq, None if dst == fp.BROADCAST_ID else dst)
        while len(self._tx) > _TX_MEMORY:
            self._tx.popitem(last=False)
        return sl.RadioTx(handle=handle, dest_mac=mac, data=data), seq

    # -- receiving --------------------------------------------------------------------

    def handle_frame(self, frame: Any, now: float | None = None) -> fp.FleetPacket | None:
        """Take one frame from the relay: RADIO_RX (the §5 pipeline), TX_STATUS, RELAY_STATUS
        or LOG. Returns the accepted fleet packet of a RADIO_RX, else ``None``. Never raises
        for a frame the parser produced; anything else is ignored."""
        now = self._now(now)
        if isinstance(frame, sl.RadioRx):
            return self._receive(frame, now)
        if isinstance(frame, sl.TxStatus):
            self._tx_status(frame, now)
        elif isinstance(frame, sl.RelayStatus):
            self._relay_status(frame, now)
        elif isinstance(frame, sl.Log):
            level = {sl.LOG_ERROR: "error", sl.LOG_WARNING: "warning", sl.LOG_INFO: "info"}
            self._emit(
                "relay_log", level=level.get(frame.level, "debug"), message=frame.text, now=now
            )
        else:
            self.ignored += 1
        return None

    def _count_foreign(self, data: bytes) -> None:
        try:
            foreign = fp.decode_unverified(data).fleet_id
        except fp.FleetFormatError:
            return  # another fleet's id on a broken packet: counted as WRONG_FLEET only
        if foreign in self.foreign_fleets or len(self.foreign_fleets) < 64:
            self.foreign_fleets[foreign] = self.foreign_fleets.get(foreign, 0) + 1

    def _reject(self, reason: str | None) -> None:
        self.rejects[reason or fp.MALFORMED] = self.rejects.get(reason or fp.MALFORMED, 0) + 1

    def _receive(self, frame: sl.RadioRx, now: float) -> fp.FleetPacket | None:
        verdict = fp.verify(frame.data, self.key)
        if not verdict.ok:
            self._reject(verdict.reason)
            if verdict.reason == fp.WRONG_FLEET:
                self._count_foreign(frame.data)
            return None
        p = verdict.packet
        assert p is not None
        # The window is checked before the echo and updated only after both pass, so a
        # packet rejected for its echo (a replay from before our restart) moves nothing.
        reason = fp.check_addressing(p, fp.GROUND_STATION_ID)
        restarted = False
        if reason is None:
            reason = self.window.check(p.src, p.seq)
            fresh = fp.check_echo(p.echo, self.seq.last) is None
            if reason == fp.TOO_OLD and fresh:
                # Below the drone's window, yet its echo names one of our last packets: no
                # replay can carry that, so the drone restarted without its epoch (NVS
                # erased, a simulator restarted) and counts from a lower seq.
                reason, restarted = None, True
            elif reason is None and not fresh and p.epoch <= self._abandoned.get(p.src, 0):
                reason = fp.TOO_OLD  # an epoch the drone left when it restarted: a replay
        if reason is None:
            reason = fp.check_epoch(p.echo, self.seq.last)
        if reason is not None:
            self._reject(reason)
            return None
        if restarted:
            self._reacquire(p, now)
        self.window.accept(p.src, p.seq)
        self.accepted += 1
        drone = self._update_drone(p, frame, now)
        payload = p.payload
        if isinstance(payload, fp.Telemetry):
            drone.telemetry, drone.telemetry_at, drone.mode = payload, now, payload.mode
            self._emit("telemetry", p.src, "debug", data={**payload.fields, "seq": p.seq}, now=now)
        elif isinstance(payload, fp.Heartbeat):
            drone.heartbeat, drone.heartbeat_at, drone.mode = payload, now, payload.mode
            self._emit("heartbeat", p.src, "debug", data={**payload.fields, "seq": p.seq}, now=now)
        elif isinstance(payload, fp.Ack):
            self._ack(p.src, payload, now)
        else:
            self.ignored += 1
        return p

    def _reacquire(self, p: fp.FleetPacket, now: float) -> None:
        self.window.forget(p.src)
        drone = self.drones[p.src]
        old, drone.epoch = drone.epoch, p.epoch
        # packets of the epochs it left are accepted again only with a fresh echo
        self._abandoned[p.src] = max(self._abandoned.get(p.src, 0), old or 0)
        drone._restarted(now)
        airborne = drone.mode in AIRBORNE_MODES
        self._emit(
            "drone_restart",
            p.src,
            "error" if airborne else "warning",
            f"drone {p.src} restarted with a lower sequence (epoch {old} -> {p.epoch}): "
            "re-acquired" + (f"; it was {drone.mode_name}" if airborne else ""),
            {"old_epoch": old, "epoch": p.epoch, "mode": drone.mode_name},
            now,
        )

    def _update_drone(self, p: fp.FleetPacket, frame: sl.RadioRx, now: float) -> DroneState:
        drone = self.drones.get(p.src)
        if drone is None:
            drone = self.drones[p.src] = DroneState(p.src, now)
            self._emit(
                "drone_new",
                p.src,
                message=f"drone {p.src} heard",
                data={"mac": format_mac(frame.src_mac), "epoch": p.epoch},
                now=now,
            )
            self._adopt(p.src, now)
        elif drone.epoch is not None and p.epoch > drone.epoch:
            airborne = drone.mode in AIRBORNE_MODES
            self._emit(
                "drone_reboot",
                p.src,
                "error" if airborne else "warning",
                f"drone {p.src} rebooted (epoch {drone.epoch} -> {p.epoch})"
                + (f" while {drone.mode_name}" if airborne else ""),
                {"old_epoch": drone.epoch, "epoch": p.epoch, "mode": drone.mode_name},
                now,
            )
            drone._restarted(now)
        if drone.silent:
            drone.silent = False
            self._emit("drone_back", p.src, message=f"drone {p.src} heard again", now=now)
        drone.epoch = p.epoch if drone.epoch is None else max(drone.epoch, p.epoch)
        drone.mac = frame.src_mac
        drone.rssi_dbm = frame.rssi_dbm
        drone._heard(now, p.counter)
        return drone

    def _adopt(self, drone: int, now: float) -> _Target | None:
        """Add a newly heard drone to the active ABORT/LAND-to-all commands; returns the
        target of the most recent one."""
        adopted = None
        for handle in self._active:
            if (
                handle.broadcast
                and not handle._closed
                and drone not in handle._targets
                and now < handle.deadline
            ):
                target = _Target(drone, now)
                if handle.broadcast_seq is not None:
                    target.result.attempts = target.step = 1  # it may have heard the broadcast
                    target.first_seq = handle.broadcast_seq
                handle._targets[drone] = target
                adopted = target
        return adopted

    def _ack(self, drone: int, ack: fp.Ack, now: float) -> None:
        entry = self._sent.get(ack.command_seq)
        data = {
            "command": fp.COMMAND_NAMES.get(ack.command, ack.command),
            "command_seq": ack.command_seq,
            "result": result_name(ack.result),
            "detail": ack.detail,
        }
        if entry is None:
            self._emit(
                "unmatched_ack", drone, "warning", "ACK of a command not sent this run", data, now
            )
            return
        handle, dst, sent_at = entry
        if (dst is not None and dst != drone) or ack.command != handle.command.command:
            self._emit(
                "unmatched_ack", drone, "warning", "ACK does not match its command", data, now
            )
            return
        data["handle"] = handle.id
        target = handle._targets.get(drone)
        if target is None and dst is None and handle.all_drones and not handle._closed:
            target = _Target(drone, now)
            target.result.attempts = target.step = 1
            target.first_seq = handle.broadcast_seq or 0
            handle._targets[drone] = target
        if target is None or target.result.final:
            self._emit("late_ack", drone, "debug", data=data, now=now)
            return
        if ack.result == fp.STALE_COMMAND and target.stale < MAX_STALE_RETRIES:
            target.stale += 1
            target.next_at = now  # the ACK gave us its current seq: retry at once
            target.retry_now = True
            self._emit("stale_retry", drone, "info", data=data, now=now)
            return
        result = target.result
        result.status = ACKED
        result.result = ack.result
        result.detail = ack.detail
        result.rtt_s = max(0.0, now - sent_at)
        result.finished_at = now
        data.update(rtt_s=round(result.rtt_s, 4), attempts=result.attempts)
        self._emit("ack", drone, "info", data=data, now=now)
        self._emit_result(handle, result, now)

    def _emit_result(self, handle: CommandHandle, result: DroneResult, now: float) -> None:
        level = "info" if result.ok or result.status == SUPERSEDED else "warning"
        self._emit(
            "command_result",
            result.drone,
            level,
            f"drone {result.drone} {handle.name}: {result.describe()}",
            {"handle": handle.id, "command": handle.name, **result.as_dict()},
            now,
        )

    def _tx_status(self, frame: sl.TxStatus, now: float) -> None:
        info = self._tx.pop(frame.handle, None)
        if info is None or frame.status == sl.TX_SUCCESS:
            return
        seq, dst = info
        name = sl.TX_STATUS_NAMES.get(frame.status, f"TX_STATUS_{frame.status}")
        self.tx_failures[name] = self.tx_failures.get(name, 0) + 1
        if dst is not None and dst in self.drones:
            self.drones[dst].tx_failures += 1
        self._emit(
            "tx_failed",
            dst,
            "warning",
            data={"status": name, "esp_err": frame.esp_err, "seq": seq},
            now=now,
        )
        entry = self._sent.get(seq)
        if entry is None or entry[1] is None:
            return
        handle, drone, _ = entry
        target = handle._targets.get(drone)
        if target is None or target.result.final or target.last_seq != seq:
            return
        if not target.last_immediate:  # one immediate retry per scheduled attempt
            target.next_at = now
            target.retry_now = True

    def _relay_status(self, frame: sl.RelayStatus, now: float) -> None:
        boot = bool(frame.flags & sl.RELAY_STATUS_BOOT)
        previous, self.relay = self.relay, frame
        info = {"mac": format_mac(frame.mac), "channel": frame.channel, "boot": boot,
                "link_version": frame.link_version}  # fmt: skip
        if not self.relay_ready:
            self._relay_ready_by = None  # it answers: what waited goes now, once
            self.resend_pending(now)
        elif boot:
            self.resend_pending(now)  # what was queued in the relay is gone
        if boot and previous is not None:
            self._emit(
                "relay_boot",
                level="warning",
                message="relay rebooted: re-sending what is pending",
                data=info,
                now=now,
            )
        elif previous is None:
            self._emit(
                "relay_status",
                message=f"relay {info['mac']} on channel {frame.channel}",
                data=info,
                now=now,
            )
        if frame.link_version != sl.SERIAL_LINK_VERSION and (
            previous is None or previous.link_version != frame.link_version
        ):
            self._emit(
                "relay_status",
                level="warning",
                message=f"relay speaks serial link version {frame.link_version}, "
                f"this ground station {sl.SERIAL_LINK_VERSION}",
                now=now,
            )

    def link_connected(self, now: float | None = None) -> None:
        """The port to the relay was (re)opened: hold every frame until the relay answers
        (:data:`RELAY_READY_TIMEOUT_S` at most), then send what is pending, once."""
        self.link_up = True
        self._relay_ready_by = self._now(now) + RELAY_READY_TIMEOUT_S

    def link_lost(self, now: float | None = None) -> None:
        """The port to the relay is closed: nothing is sent (or counted as an attempt) until
        :meth:`link_connected`; a command whose deadline passes meanwhile with no attempt
        made ends NOT_SENT."""
        if self.link_up:
            self.link_up = False
            self._emit("link_down", level="warning", message="link to the relay down", now=now)

    @property
    def relay_ready(self) -> bool:
        """Whether frames go out (False between a (re)connect and the relay's answer)."""
        return self._relay_ready_by is None

    def resend_pending(self, now: float | None = None) -> None:
        """Make every pending attempt due now (after the link or the relay came back: what
        was in flight may be lost)."""
        now = self._now(now)
        for handle in self._active:
            for target in handle._targets.values():
                if not target.result.final:
                    target.next_at = min(target.next_at, now)

    # -- commanding -------------------------------------------------------------------

    def command(
        self,
        cmd: fp.Command,
        drones: int | Iterable[int] | str = "all",
        *,
        timeout: float | None = None,
        retry: RetryPolicy | None = None,
    ) -> CommandHandle:
        """Start tracking ``cmd`` to ``drones`` (an id, ids, or ``"all"`` = the drones heard
        so far). Nothing is sent until :meth:`poll`. ``timeout``: seconds until drones
        without an ACK end NO_ANSWER (default ``default_timeout``); ``retry``: the back-off
        (default: ``abort_retry`` for ABORT, else ``retry``)."""
        if not isinstance(cmd, fp.Command):
            raise ValueError(f"cmd: expected a protocol.fleet.Command, got {cmd!r}")
        if timeout is None:
            timeout = self.default_timeout
        if (
            isinstance(timeout, bool)
            or not isinstance(timeout, (int, float))
            or not math.isfinite(timeout)
            or timeout <= 0
        ):
            raise ValueError(f"timeout: must be a positive number of seconds, got {timeout!r}")
        if retry is not None and not isinstance(retry, RetryPolicy):
            raise ValueError(f"retry: expected a RetryPolicy, got {retry!r}")
        if isinstance(drones, str):
            if drones != "all":
                raise ValueError(f"drones: expected a drone id, ids or 'all', got {drones!r}")
            all_drones, targets = True, self.known()
        elif isinstance(drones, int):
            all_drones, targets = False, [_check_drone_id(drones)]
        else:
            try:
                targets = sorted({_check_drone_id(d) for d in drones})
            except TypeError:
                raise ValueError(
                    f"drones: expected a drone id, ids or 'all', got {drones!r}"
                ) from None
            if not targets:
                raise ValueError("drones: no drone given")
            all_drones = False
        now = self.clock()
        code = cmd.command
        if retry is None:
            retry = self.abort_retry if code == fp.ABORT else self.retry
        self._handle_ids += 1
        handle = CommandHandle(
            self._handle_ids,
            cmd,
            targets,
            all_drones=all_drones,
            broadcast=all_drones and code in BROADCAST_TO_ALL,
            created=now,
            deadline=now + timeout,
            retry=retry,
        )
        self._supersede(code, targets, now)
        self._active.append(handle)
        self._emit(
            "command",
            level="info",
            message=f"{handle.name} to {'all' if all_drones else ','.join(map(str, targets))}",
            data={
                "handle": handle.id,
                "command": handle.name,
                "args": dict(cmd.params),
                "targets": targets,
                "all": all_drones,
                "broadcast": handle.broadcast,
                "timeout_s": timeout,
            },
            now=now,
        )
        return handle

    def _supersede(self, code: int, targets: list[int], now: float) -> None:
        if code == fp.PING:
            return
        spared = {fp.PING} if code == fp.ABORT else {fp.PING, fp.ABORT}
        for handle in self._active:
            if handle.command.command in spared:
                continue
            for drone in targets:
                target = handle._targets.get(drone)
                if target is not None and not target.result.final:
                    target.result.status = SUPERSEDED
                    target.result.finished_at = now
                    self._emit_result(handle, target.result, now)

    @property
    def active(self) -> list[CommandHandle]:
        """Commands still being tracked."""
        return list(self._active)

    # -- sending ----------------------------------------------------------------------

    def poll(self, now: float | None = None) -> list[sl.RadioTx]:
        """Advance the tracker and the heartbeat schedule to ``now``; return the RADIO_TX
        frames to send, most urgent first (ABORT, LAND, other commands, heartbeats)."""
        now = self._now(now)
        out: list[sl.RadioTx] = []
        if self._relay_ready_by is not None and now >= self._relay_ready_by:
            self._relay_ready_by = None
            self.resend_pending(now)
        if not self.link_up or self._relay_ready_by is not None:
            # nothing can go out: deadlines still pass (NOT_SENT if nothing went out)
            self._expire(now, "link down" if not self.link_up else "relay not ready")
            self._poll_silence(now)
            return out
        self._poll_commands(now, out)
        self._poll_heartbeats(now, out)
        self._poll_silence(now)
        while self._sent:
            seq, (_, _, sent_at) = next(iter(self._sent.items()))
            if sent_at >= now - _SENT_MEMORY_S:
                break
            del self._sent[seq]
        return out

    def next_due(self, now: float | None = None) -> float:
        """The clock time at which :meth:`poll` next has something to do (≤ the next
        heartbeat), so a loop can sleep until then or until the link has bytes."""
        now = self._now(now)
        if not self.link_up:  # only deadlines can pass; the reconnect wakes the loop
            deadlines = [h.deadline for h in self._active if not h.done]
            return max(now, min(deadlines, default=now + self.heartbeat_interval))
        if self._relay_ready_by is not None:
            return max(now, self._relay_ready_by)  # or sooner: the relay's answer wakes the loop
        due = now if self._next_heartbeat is None else self._next_heartbeat
        for handle in self._active:
            if handle._broadcast_due:
                return now
            due = min(due, handle.deadline)
            waits_for_echo = handle.command.command not in fp.FRESH_ECHO_EXEMPT
            for drone, target in handle._targets.items():
                if target.result.final or (waits_for_echo and self.echo(drone) == 0):
                    continue  # a drone not heard yet: its first packet wakes the loop
                due = min(due, target.next_at)
        return max(now, due)

    def _finish_unanswered(
        self, handle: CommandHandle, result: DroneResult, now: float, why: str
    ) -> None:
        if result.attempts:
            result.status = NO_ANSWER
        else:
            result.status, result.reason = NOT_SENT, why
        result.finished_at = now
        self._emit_result(handle, result, now)

    def _expire(self, now: float, why: str) -> None:
        for handle in self._active:
            if now < handle.deadline:
                continue
            for target in handle._targets.values():
                if not target.result.final:
                    self._finish_unanswered(handle, target.result, now, why)
        self._retire(now)

    def _retire(self, now: float) -> None:
        """Stop tracking what is done (an ABORT/LAND to all adopts drones until its deadline)."""
        self._active = [
            h
            for h in self._active
            if not h.done or (h.broadcast and not h._closed and now < h.deadline)
        ]

    def _poll_commands(self, now: float, out: list[sl.RadioTx]) -> None:
        order = sorted(self._active, key=lambda h: (_PRIORITY.get(h.command.command, 2), h.id))
        for handle in order:
            cmd = handle.command
            if handle._broadcast_due and now < handle.deadline:
                handle._broadcast_due = False
                frame, seq = self._packet(cmd, fp.BROADCAST_ID, now)
                handle.broadcast_seq = seq
                self._sent[seq] = (handle, None, now)
                out.append(frame)
                self._emit(
                    "command_sent",
                    level="debug",
                    data={
                        "handle": handle.id,
                        "command": handle.name,
                        "dst": fp.BROADCAST_ID,
                        "seq": seq,
                        "attempt": 1,
                    },
                    now=now,
                )
                for target in handle._targets.values():
                    if not target.result.final:
                        target.result.attempts += 1
                        target.step += 1
                        target.first_seq = target.first_seq or seq
                        target.last_seq = seq
                        target.next_at = now + handle.retry.wait_after(target.step)
            for drone, target in sorted(handle._targets.items()):
                result = target.result
                if result.final:
                    continue
                if now >= handle.deadline:
                    self._finish_unanswered(handle, result, now, "drone not heard")
                    continue
                if now < target.next_at:
                    continue
                if self.echo(drone) == 0 and cmd.command not in fp.FRESH_ECHO_EXEMPT:
                    continue  # needs a fresh echo: wait until the drone is heard
                # a retransmission names the first attempt: the drone executes it once (§7.1)
                attempt = cmd.retry_of(target.first_seq) if target.first_seq else cmd
                frame, seq = self._packet(attempt, drone, now)
                self._sent[seq] = (handle, drone, now)
                out.append(frame)
                result.attempts += 1
                target.first_seq = target.first_seq or seq
                target.last_seq = seq
                immediate = target.retry_now
                target.retry_now = False
                target.last_immediate = immediate
                if not immediate:  # an immediate retry keeps the back-off where it was
                    target.step += 1
                target.next_at = now + handle.retry.wait_after(max(1, target.step))
                self._emit(
                    "command_sent",
                    drone,
                    "debug",
                    data={
                        "handle": handle.id,
                        "command": handle.name,
                        "dst": drone,
                        "seq": seq,
                        "echo": self.echo(drone),
                        "attempt": result.attempts,
                    },
                    now=now,
                )
        self._retire(now)

    def _poll_heartbeats(self, now: float, out: list[sl.RadioTx]) -> None:
        if self._next_heartbeat is None:
            self._next_heartbeat = now
        if now < self._next_heartbeat:
            return
        self._next_heartbeat += self.heartbeat_interval
        if self._next_heartbeat <= now:  # a late poll: no burst of missed heartbeats
            self._next_heartbeat = now + self.heartbeat_interval
        uptime = int((now - self._start) * 1000) & 0xFFFFFFFF
        for drone_id in self.known():
            drone = self.drones[drone_id]
            rssi = -128 if drone.rssi_dbm is None else max(-128, min(127, drone.rssi_dbm))
            out.append(
                self._packet(self._heartbeat(uptime, rssi, drone.link_quality(now)), drone_id, now)[
                    0
                ]
            )
        out.append(self._packet(self._heartbeat(uptime, -128, 255), fp.BROADCAST_ID, now)[0])

    def _heartbeat(self, uptime: int, rssi: int, quality: int) -> fp.Heartbeat:
        major, minor, patch = self.firmware
        return fp.Heartbeat(
            mode=0,
            fw_major=major,
            fw_minor=minor,
            fw_patch=patch,
            health=0,
            uptime_ms=uptime,
            link_rssi_dbm=rssi,
            link_quality=quality,
            home_lat_e7=fp.HOME_UNKNOWN,
            home_lon_e7=fp.HOME_UNKNOWN,
            home_alt_mm=fp.HOME_UNKNOWN,
        )

    def _poll_silence(self, now: float) -> None:
        for drone in self.drones.values():
            if not drone.silent and drone.age(now) > self.silent_after:
                drone.silent = True
                self._emit(
                    "drone_silent",
                    drone.id,
                    "warning",
                    f"drone {drone.id} not heard for {drone.age(now):.1f} s",
                    now=now,
                )

    # -- reading ----------------------------------------------------------------------

    def table(self, now: float | None = None) -> list[dict[str, Any]]:
        """The fleet table: :meth:`DroneState.as_dict` of every drone, in id order, plus the
        positions in one frame for the whole fleet: ``home_offset_ned_m`` (the drone's home
        from the fleet's origin, the home of the lowest-numbered drone that reports one) and
        ``fleet_position_ned_m`` (offset + its own NED position); None while its home or the
        origin is unknown."""
        now = self._now(now)
        rows = [self.drones[d].as_dict(now) for d in self.known()]
        origin = next((self.drones[d].home for d in self.known() if self.drones[d].home), None)
        for row in rows:
            offset = None
            home = self.drones[row["id"]].home
            if origin is not None and home is not None:
                offset = [round(v, 3) for v in home_offset_ned(origin, home)]
            row["home_offset_ned_m"] = offset
            pos = row["position_ned_m"]
            row["fleet_position_ned_m"] = (
                None
                if offset is None or pos is None
                else [round(o + p, 3) for o, p in zip(offset, pos, strict=True)]
            )
        return rows
