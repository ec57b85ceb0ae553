"""``corequad-gs console``: the operator's interactive console (Textual).

One screen: a status line (port, link, relay, epoch, fleet id), a live table of the drones
(id, mode, position, altitude, battery, GNSS, link quality, last heard, health; a drone not
heard for ``--stale`` seconds is shown STALE), a log pane of command results and fleet
warnings, and a command line with history (up/down) and completion (tab). F1 sends ABORT to
every drone at once: it cancels whatever else is pending and the fleet sends ABORT before
anything else queued.

Typed commands (``help`` lists them)::

    takeoff 2 --alt 3      land all        abort [all]      goto 1 10 0 -2 [--yaw D] [--speed V]
    arm 1,3   disarm all   ping all        status [DRONES]  mission 1 square (not supported)
    clear     help         quit

The :class:`~groundstation.link.GroundStation` is stepped from a Textual timer (every 20 ms,
never blocking); the table refreshes 4 times per second. Everything goes to the fleet log
(:mod:`groundstation.log`: commands, ACKs, results, telemetry, and the operator's typed
lines as ``console_input``), flushed line by line so it survives a crash of the console.

For the CLI: :func:`add_arguments` adds the console's options to a parser and
:func:`run_from_args` runs it (exit 0, 1 for a failed start, 2 for a bad command line).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.css.query import NoMatches
from textual.timer import Timer
from textual.widgets import DataTable, Footer, Input, RichLog, Static

from groundstation import commands
from groundstation.diagnosis import problem_kind
from groundstation.fleet import (
    AIRBORNE_MODES,
    DEFAULT_TIMEOUT_S,
    LINK_LOSS_LAND_S,
    LINK_TIMEOUT_S,
    SILENT_AFTER_S,
    CommandHandle,
    FleetEvent,
    mode_label,
)
from groundstation.link import (
    GroundStation,
    LinkEvent,
)
from groundstation.remote import RemoteGroundStation
from groundstation.service import FleetService, ServiceError, format_address
from groundstation.session import (
    PROG,
    Session,
    SessionError,
    SessionOptions,
    add_service_options,
    add_session_options,
    served_ground_station,
    start_service,
)
from groundstation.takeoff import ArmFirst
from protocol import fleet as fp

__all__ = [
    "ABORT_KEY",
    "COMMAND_NAMES",
    "CommandError",
    "CommandLine",
    "ConsoleApp",
    "ConsoleCommand",
    "ConsoleError",
    "ConsoleSession",
    "add_arguments",
    "complete",
    "open_session",
    "parse_command",
    "run_from_args",
]

ABORT_KEY = "f1"  # an F-key: never typed by accident, not eaten by the Input or by tmux
STEP_INTERVAL_S = 0.02  # GroundStation.step() from a timer
REFRESH_INTERVAL_S = 0.25  # the drone table and the status line
DEFAULT_TAKEOFF_ALT_M = commands.DEFAULT_TAKEOFF_ALT_M  # the drone's own default
QUIT_CONFIRM_S = 5.0  # a second quit within this long quits with drones in the air
MAX_LOG_LINES = 2000  # lines kept in the log pane (the fleet log keeps everything)
MAX_HISTORY = 500

_MISSION_USAGE = "mission DRONES N,E,D [N,E,D …] [--speed M/S] [--land]"


# -- typed commands -------------------------------------------------------------------------


class CommandError(ValueError):
    """A typed command line that cannot be run; the message is the one line to show."""


@dataclass(frozen=True)
class _Spec:
    usage: str
    help: str
    target: str  # "required", "optional" (default all), "filter" (status), "none"
    positionals: tuple[tuple[str, str], ...] = ()  # (name, what) of numbers, in metres
    options: tuple[str, ...] = ()


_SPECS: dict[str, _Spec] = {
    "takeoff": _Spec(
        "takeoff DRONES [--alt M]",
        f"climb to --alt metres above home (default {DEFAULT_TAKEOFF_ALT_M:g}), then hold",
        "required",
        options=("--alt",),
    ),
    "land": _Spec("land DRONES", "land here, then disarm", "required"),
    "abort": _Spec(
        "abort [DRONES]", f"emergency landing, now (default all; key {ABORT_KEY})", "optional"
    ),
    "goto": _Spec(
        "goto DRONES N E D [--yaw DEG] [--speed M/S]",
        "fly to a NED point of the drone's home frame (D negative = above home)",
        "required",
        positionals=(("N", "metres north"), ("E", "metres east"), ("D", "metres down")),
        options=("--yaw", "--speed"),
    ),
    "arm": _Spec("arm DRONES", "arm on the ground", "required"),
    "disarm": _Spec("disarm DRONES", "disarm (refused in flight)", "required"),
    "ping": _Spec("ping DRONES", "ask for an ACK (round trip)", "required"),
    "mission": _Spec(
        _MISSION_USAGE,
        f"store up to {fp.MISSION_MAX_ITEMS} waypoints (metres, home frame) on the drones; "
        "start flies them; no waypoint clears",
        "required",
    ),
    "start": _Spec(
        "start DRONES [--from K]",
        "fly the stored mission from waypoint K (default: resume where it stopped)",
        "required",
        options=("--from",),
    ),
    "status": _Spec("status [DRONES]", "print each drone's state here", "filter"),
    "clear": _Spec("clear", "clear this pane", "none"),
    "help": _Spec("help [COMMAND]", "list the commands", "none"),
    "quit": _Spec(
        "quit",
        "leave the console: drones in the air then fail safe (hold, then land); asks first",
        "none",
    ),
}
COMMAND_NAMES: tuple[str, ...] = tuple(_SPECS)
_ALIASES = {"exit": "quit", "?": "help"}
_FLEET_COMMANDS = {
    "takeoff": fp.TAKEOFF,
    "land": fp.LAND,
    "abort": fp.ABORT,
    "goto": fp.GOTO,
    "arm": fp.ARM,
    "disarm": fp.DISARM,
    "ping": fp.PING,
    "start": fp.MISSION_START,
}


@dataclass(frozen=True)
class ConsoleCommand:
    """A parsed command line. ``fleet_command`` is set for the commands that go to drones;
    ``drones`` is ``"all"`` or drone ids (``None`` for ``status`` without a filter and the
    console's own commands); ``args`` holds the rest (``help``'s topic)."""

    name: str
    fleet_command: fp.Command | None = None
    drones: str | tuple[int, ...] | None = None
    args: tuple[str, ...] = field(default=())


def _parse_drones(name: str, text: str) -> str | tuple[int, ...]:
    if text.lower() == "all":
        return "all"
    ids = []
    for part in text.split(","):
        try:
            value = int(part)
        except ValueError:
            raise CommandError(
                f"{name}: bad drone id {part!r}: give a drone id 1..254, ids like 1,3, or all"
            ) from None
        if not 1 <= value <= 254:
            raise CommandError(f"{name}: bad drone id {value}: a drone id is 1..254")
        ids.append(value)
    return tuple(sorted(set(ids)))


def _parse_number(name: str, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise CommandError(f"{name}: bad number {text!r} for {what}")
    return value


def parse_command(line: str) -> ConsoleCommand | None:
    """Parse one typed line (``None`` if it is blank). :class:`CommandError` names what is
    wrong in one line: an unknown command, a bad drone id, a bad number, a missing or extra
    argument, an unknown option, a value out of range."""
    words = line.split()
    if not words:
        return None
    name = _ALIASES.get(words[0].lower(), words[0].lower())
    spec = _SPECS.get(name)
    if spec is None:
        close = difflib.get_close_matches(name, COMMAND_NAMES, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else "; type help for the commands"
        raise CommandError(f"unknown command {words[0]!r}{hint}")
    rest = words[1:]
    if name == "mission":
        return _parse_mission(rest)
    if name == "help":
        if len(rest) > 1:
            raise CommandError(f"help: unexpected argument {rest[1]!r}")
        return ConsoleCommand("help", args=tuple(rest))
    if spec.target == "none":
        if rest:
            raise CommandError(f"{name}: unexpected argument {rest[0]!r}")
        return ConsoleCommand(name)

    options: dict[str, str] = {}
    positionals: list[str] = []
    i = 0
    while i < len(rest):
        word = rest[i]
        if word.startswith("--"):
            option, eq, value = word.partition("=")
            if option not in spec.options:
                takes = ", ".join(spec.options) if spec.options else "no options"
                raise CommandError(f"{name}: unknown option {option!r} (takes {takes})")
            if not eq:
                i += 1
                if i == len(rest):
                    raise CommandError(f"{name}: {option} needs a value")
                value = rest[i]
            options[option] = value
        else:
            positionals.append(word)
        i += 1

    drones: str | tuple[int, ...] | None
    if positionals:
        drones = _parse_drones(name, positionals.pop(0))
    elif spec.target == "required":
        raise CommandError(
            f"{name}: which drones? give a drone id, ids like 1,3, or all (usage: {spec.usage})"
        )
    else:
        drones = "all" if spec.target == "optional" else None
    if len(positionals) < len(spec.positionals):
        missing = spec.positionals[len(positionals)][0]
        raise CommandError(f"{name}: missing {missing} (usage: {spec.usage})")
    if len(positionals) > len(spec.positionals):
        raise CommandError(f"{name}: unexpected argument {positionals[len(spec.positionals)]!r}")
    if name == "status":
        return ConsoleCommand("status", drones=drones)
    numbers = [
        _parse_number(name, text, f"{label} ({what})")
        for text, (label, what) in zip(positionals, spec.positionals, strict=True)
    ]
    return ConsoleCommand(name, _fleet_command(name, numbers, options), drones)


def _parse_mission(rest: list[str]) -> ConsoleCommand:
    if not rest or rest[0].startswith("--"):
        raise CommandError(f"mission: which drones? (usage: {_MISSION_USAGE})")
    drones = _parse_drones("mission", rest[0])
    waypoints: list[tuple[float, float, float]] = []
    speed = None
    land = False
    i = 1
    while i < len(rest):
        word = rest[i]
        option, eq, value = word.partition("=")
        if option == "--land" and not eq:
            land = True
        elif option == "--speed":
            if not eq:
                i += 1
                if i == len(rest):
                    raise CommandError("mission: --speed needs a value")
                value = rest[i]
            speed = _parse_number("mission", value, "--speed (m/s)")
        elif word.startswith("--"):
            raise CommandError(f"mission: unknown option {option!r} (takes --speed, --land)")
        else:
            parts = word.split(",")
            if len(parts) != 3:
                raise CommandError(f"mission: bad waypoint {word!r}: give N,E,D in metres "
                                   f"(usage: {_MISSION_USAGE})")  # fmt: skip
            n, e, d = (_parse_number("mission", part, f"waypoint {word}") for part in parts)
            waypoints.append((n, e, d))
        i += 1
    try:
        cmd = commands.build("mission", waypoints=waypoints, speed_m_s=speed, land=land)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    return ConsoleCommand("mission", cmd, drones)


def _fleet_command(name: str, numbers: list[float], options: dict[str, str]) -> fp.Command:
    code = _FLEET_COMMANDS[name]
    try:
        if code == fp.MISSION_START:
            if "--from" not in options:
                return fp.Command.mission_start()
            k = _parse_number(name, options["--from"], "--from (waypoint number)")
            if k != int(k) or not 1 <= k <= fp.MISSION_MAX_ITEMS:
                raise CommandError(f"start: --from must be 1..{fp.MISSION_MAX_ITEMS}, got {k:g}")
            return fp.Command.mission_start(int(k) - 1)
        if code == fp.TAKEOFF:
            alt = DEFAULT_TAKEOFF_ALT_M
            if "--alt" in options:
                alt = _parse_number(name, options["--alt"], "--alt (metres)")
            if not alt > 0:
                raise CommandError(f"takeoff: --alt must be above 0 m, got {alt:g}")
            return fp.Command.takeoff(round(alt * 1000))
        if code == fp.GOTO:
            yaw, speed = fp.YAW_KEEP, 0
            if "--yaw" in options:
                deg = _parse_number(name, options["--yaw"], "--yaw (degrees)")
                if not -180 <= deg <= 180:
                    raise CommandError(f"goto: --yaw must be -180..180 degrees, got {deg:g}")
                yaw = round(deg * 100)
            if "--speed" in options:
                v = _parse_number(name, options["--speed"], "--speed (m/s)")
                speed = round(v * 1000)
                if not 0 < speed <= 0xFFFF:
                    raise CommandError(
                        f"goto: --speed must be above 0 and at most 65.5 m/s, got {v:g}"
                    )
            north, east, down = (round(x * 1000) for x in numbers)
            return fp.Command.goto(north, east, down, yaw_cdeg=yaw, speed_mm_s=speed)
        return fp.Command(code)
    except CommandError:
        raise
    except ValueError as exc:  # a value the packet cannot carry (beyond ±2147 km…)
        raise CommandError(f"{name}: {exc}") from None


def complete(line: str, drones: Iterable[int] = ()) -> tuple[str, list[str]]:
    """Tab completion of the last word of ``line``: the new line and the candidates.

    The first word completes to a command name, the second (of a command that takes drones)
    to ``all`` or a known drone id, a word starting with ``--`` to the command's options.
    One candidate: the word is completed and a space added; several: the word is extended
    to their common prefix and the candidates are returned to be shown."""
    words = line.split()
    if not line or line[-1].isspace():
        words.append("")
    head, word = line[: len(line) - len(words[-1])], words[-1]
    if len(words) == 1:
        pool = list(COMMAND_NAMES)
    else:
        spec = _SPECS.get(_ALIASES.get(words[0].lower(), words[0].lower()))
        if spec is None:
            return line, []
        if word.startswith("-"):
            pool = list(spec.options)
        elif len(words) == 2 and spec.target != "none":
            pool = ["all", *map(str, sorted(set(drones)))]
        else:
            return line, []
    matches = [c for c in pool if c.startswith(word.lower())]
    if len(matches) == 1:
        return head + matches[0] + " ", matches
    if not matches:
        return line, []
    prefix = matches[0]
    for other in matches[1:]:
        while not other.startswith(prefix):
            prefix = prefix[:-1]
    return head + (prefix if len(prefix) > len(word) else word), matches


def help_lines(topic: str | None = None) -> list[str]:
    """The lines ``help`` (or ``help COMMAND``) shows."""
    if topic is not None:
        name = _ALIASES.get(topic.lower(), topic.lower())
        spec = _SPECS.get(name)
        if spec is None:
            raise CommandError(f"help: unknown command {topic!r}")
        return [f"{spec.usage}: {spec.help}"]
    width = max(len(s.usage) for s in _SPECS.values())
    lines = [f"{s.usage.ljust(width)}  {s.help}" for s in _SPECS.values()]
    lines.append(f"DRONES: a drone id, ids like 1,3, or all.  {ABORT_KEY.upper()}: ABORT all.")
    return lines


# -- the command line widget ----------------------------------------------------------------


class CommandLine(Input):
    """The console's command line: an :class:`~textual.widgets.Input` with a history (up,
    down) and tab completion (:func:`complete` over the known drones)."""

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("up", "history_previous", "Previous command", show=False),
        Binding("down", "history_next", "Next command", show=False),
        Binding("tab", "complete", "Complete", show=False),
    ]

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.history: list[str] = []
        self._position: int | None = None  # index into history while browsing
        self._draft = ""

    def remember(self, line: str) -> None:
        """Add a submitted line to the history (not a repeat of the last one)."""
        line = line.strip()
        if line and (not self.history or self.history[-1] != line):
            self.history.append(line)
            del self.history[:-MAX_HISTORY]
        self._position = None

    def _show(self, text: str) -> None:
        self.value = text
        self.cursor_position = len(text)

    def action_history_previous(self) -> None:
        if not self.history:
            return
        if self._position is None:
            self._draft, self._position = self.value, len(self.history)
        if self._position > 0:
            self._position -= 1
            self._show(self.history[self._position])

    def action_history_next(self) -> None:
        if self._position is None:
            return
        self._position += 1
        if self._position >= len(self.history):
            self._position = None
            self._show(self._draft)
        else:
            self._show(self.history[self._position])

    def action_complete(self) -> None:
        app = self.app
        known = app.gs.fleet.known() if isinstance(app, ConsoleApp) else []
        text = self.value[: self.cursor_position]
        new, candidates = complete(text, known)
        self.value = new + self.value[self.cursor_position :]
        self.cursor_position = len(new)
        if len(candidates) > 1 and isinstance(app, ConsoleApp):
            app.say("  " + "  ".join(candidates), "hint")


# -- the app --------------------------------------------------------------------------------

_COLUMNS = (  # key, title
    ("id", "ID"),
    ("mode", "MODE"),
    ("position", "N / E / D m"),
    ("altitude", "ALT m"),
    ("battery", "BATTERY"),
    ("gnss", "GNSS"),
    ("link", "LINK"),
    ("heard", "HEARD"),
    ("health", "HEALTH"),
)
_COMPACT_TITLES = {"position": "N/E/D m", "altitude": "ALT", "battery": "BATT"}
COMPACT_BELOW_COLS = 100
"""Narrower than this (an 80×24 terminal) the table is compact: one decimal for positions,
the battery as its percent (its voltage while the percent is unknown), no units in the cells,
so that a row of every column fits 80 columns."""
_STYLES = {
    "error": "bold red",
    "warning": "yellow",
    "info": "",
    "input": "bold cyan",
    "hint": "dim",
    "alert": "bold reverse red",
}
# FleetEvent kinds that never go to the pane (they are in the fleet log): packets, each
# attempt, the ACK before its command_result, TX failures of single attempts
_QUIET_KINDS = frozenset(
    {"telemetry", "heartbeat", "command_sent", "ack", "stale_retry", "late_ack", "tx_failed"}
)


def _ids(ids: Sequence[int]) -> str:
    return ("drone " if len(ids) == 1 else "drones ") + ", ".join(map(str, ids))


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


class ConsoleApp(App[int], inherit_bindings=False):
    """The console over a :class:`~groundstation.link.GroundStation` (opened by the caller,
    closed by the caller). ``command_timeout``: seconds until a drone without an ACK counts
    as no answer; ``stale_after``: seconds of silence after which a drone is shown STALE
    (default: the fleet's ``silent_after``). :attr:`messages` holds every pane line as
    ``(level, text)``."""

    TITLE = "corequad ground station"
    ENABLE_COMMAND_PALETTE = False
    CSS = """
    #status { height: 1; background: $boost; padding: 0 1; }
    #drones { height: auto; max-height: 50%; }
    #log { height: 1fr; border-top: solid $primary; }
    #command { dock: bottom; margin-bottom: 1; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding(ABORT_KEY, "abort_all", "ABORT ALL", key_display=ABORT_KEY.upper(), priority=True),
        Binding("ctrl+l", "clear_log", "Clear log", priority=True),
        Binding("ctrl+q", "quit", "Quit", priority=True),
        Binding("ctrl+c", "help_quit", show=False, system=True),
    ]

    def __init__(
        self,
        gs: GroundStation,
        *,
        command_timeout: float = DEFAULT_TIMEOUT_S,
        stale_after: float | None = None,
        step_interval: float = STEP_INTERVAL_S,
        refresh_interval: float = REFRESH_INTERVAL_S,
        service: FleetService | None = None,
    ) -> None:
        super().__init__()
        for name, value in (
            ("command_timeout", command_timeout),
            ("step_interval", step_interval),
            ("refresh_interval", refresh_interval),
        ):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: must be a positive number of seconds, got {value!r}")
        self.gs = gs
        self.service = service  # serves send/status/scripts while the console runs
        self.command_timeout = float(command_timeout)
        self.stale_after = gs.fleet.silent_after if stale_after is None else float(stale_after)
        self.step_interval = step_interval
        self.refresh_interval = refresh_interval
        self.messages: list[tuple[str, str]] = []
        self._tracked: list[CommandHandle] = []  # for one summary line each when done
        self._quit_asked: float | None = None  # when quit was asked with drones in the air
        self._problems: list[str] = []  # what is wrong with the link (groundstation.diagnosis)
        self._problems_said: set[str] = set()
        self._after_arm: list[ArmFirst] = []  # take-offs waiting for their drones to arm
        self._table_rows: set[int] = set()
        self._compact: bool | None = None  # the table's layout, chosen by the width
        self._console_timers: list[Timer] = []
        self._loop_error_at = -math.inf
        gs.add_listener(self._on_event)

    # -- layout -----------------------------------------------------------------------

    def compose(self) -> ComposeResult:
        yield Static(id="status")
        table: DataTable[Any] = DataTable(id="drones", cursor_type="none", zebra_stripes=True)
        table.can_focus = False
        yield table
        log = RichLog(id="log", max_lines=MAX_LOG_LINES, wrap=True)
        log.can_focus = False
        yield log
        yield CommandLine(
            id="command", placeholder="command (help, tab completes, up/down: history)"
        )
        yield Footer()

    def on_mount(self) -> None:
        self._layout_table()
        self.query_one(CommandLine).focus()
        fleet = self.gs.fleet
        self.say(
            f"port {self.gs.link.port}, fleet 0x{fleet.key.fleet_id:08x}, epoch {fleet.epoch}; "
            f"{ABORT_KEY.upper()} aborts all drones; type help for the commands"
        )
        if isinstance(self.gs, RemoteGroundStation):
            self.say(
                f"a client of the corequad-gs service at {format_address(self.gs.address)}: "
                "it holds the link, and the drones keep it when this console quits",
                "hint",
            )
        if fleet.key.is_insecure:
            self.say(
                "INSECURE: the published all-zero fleet key; anyone can command this fleet",
                "warning",
            )
        self._console_timers = [
            self.set_interval(self.step_interval, self._step),
            self.set_interval(self.refresh_interval, self.refresh_view),
        ]
        self.refresh_view()

    def _narrow(self) -> bool:
        return self.size.width < COMPACT_BELOW_COLS

    def _layout_table(self) -> None:
        """(Re)make the table's columns for the terminal's width (:data:`COMPACT_BELOW_COLS`)."""
        table = self.query_one("#drones", DataTable)
        self._compact = self._narrow()
        table.clear(columns=True)
        self._table_rows.clear()
        for key, title in _COLUMNS:
            table.add_column(_COMPACT_TITLES.get(key, title) if self._compact else title, key=key)

    def on_unmount(self) -> None:
        for timer in self._console_timers:
            timer.stop()
        with contextlib.suppress(ValueError):  # already removed
            self.gs.remove_listener(self._on_event)

    # -- the loop ---------------------------------------------------------------------

    def _step(self) -> None:
        try:
            self.gs.step()
            if self.service is not None:
                self.service.pump()
        except Exception as exc:  # a bug must not take the console down while drones fly
            now = time.monotonic()
            if now - self._loop_error_at >= 1.0:
                self._loop_error_at = now
                self.say(f"ground station loop: {exc!r}", "error")
                self._write_log("console_error", message=f"loop: {exc!r}")
        self._summarise()
        self._take_off_armed()

    def _take_off_armed(self) -> None:
        waiting = []
        for takeoff in self._after_arm:
            if not takeoff.step():
                waiting.append(takeoff)
            elif takeoff.handle is not None:
                self._tracked.append(takeoff.handle)
            else:
                self.say(f"{takeoff.cmd.command_name} not sent: no drone armed", "warning")
        self._after_arm = waiting

    def _on_event(self, event: FleetEvent | LinkEvent) -> None:
        if isinstance(event, LinkEvent):
            level = "info" if event.kind == "link_connected" else "warning"
            self.say(event.message, "error" if event.kind == "link_lost" else level)
            return
        if event.kind in _QUIET_KINDS or event.level == "debug":
            return
        if event.kind == "command":
            targets = event.data.get("targets") or []
            where = "all" if event.data.get("all") else ",".join(map(str, targets))
            known = f" ({_ids(targets)})" if event.data.get("all") and targets else ""
            how = ", broadcast first" if event.data.get("broadcast") else ""
            self.say(f"{event.data.get('command')} to {where}{known}{how}")
            return
        text = event.message or event.kind.replace("_", " ")
        self.say(text, event.level if event.level in _STYLES else "info")

    def _summarise(self) -> None:
        still = []
        for handle in self._tracked:
            if not handle.done:
                still.append(handle)
                continue
            results = handle.results
            if not results:
                self.say(f"{handle.name}: no drone answered", "warning")
            elif handle.ok:
                self.say(f"{handle.name}: accepted by {_ids(list(results))}")
            else:
                parts = []
                if handle.refused():
                    parts.append(f"refused by {_ids(handle.refused())}")
                silent = handle.unanswered()
                if silent:
                    parts.append(f"no answer from {_ids(silent)}")
                if not parts:
                    parts.append("not completed")
                self.say(f"{handle.name}: {'; '.join(parts)}", "warning")
        self._tracked = still

    # -- the pane ---------------------------------------------------------------------

    def say(self, text: str, level: str = "info") -> None:
        """One line in the log pane (``level``: info, warning, error, input, hint, alert)."""
        self.messages.append((level, text))
        del self.messages[:-MAX_LOG_LINES]
        line = Text(time.strftime("%H:%M:%S "), style="dim")
        line.append(text, style=_STYLES.get(level, ""))
        try:
            pane = self.query_one("#log", RichLog)
        except NoMatches:  # not composed yet, or already gone
            return
        pane.write(line)

    def _write_log(self, event: str, **fields: Any) -> None:
        if self.gs.log is not None and not self.gs.log.closed:
            self.gs.log.write(event, **fields)

    # -- commands ---------------------------------------------------------------------

    def on_input_submitted(self, message: Input.Submitted) -> None:
        line = message.value
        command_line = self.query_one(CommandLine)
        command_line.remember(line)
        command_line.value = ""
        self.run_line(line)

    def run_line(self, line: str) -> CommandHandle | None:
        """Run one typed line as the command line would; returns the handle of a command
        sent to drones. Errors become one line in the pane (never raised)."""
        if not line.strip():
            return None
        self.say(f"> {line.strip()}", "input")
        self._write_log("console_input", text=line.strip())
        try:
            parsed = parse_command(line)
            assert parsed is not None
            return self._run(parsed)
        except CommandError as exc:
            self.say(str(exc), "error")
            self._write_log("console_error", text=line.strip(), message=str(exc))
            return None

    def _run(self, parsed: ConsoleCommand) -> CommandHandle | None:
        if parsed.name == "help":
            for text in help_lines(parsed.args[0] if parsed.args else None):
                self.say(text, "hint")
            return None
        if parsed.name == "clear":
            self.action_clear_log()
            return None
        if parsed.name == "quit":
            self.action_quit()
            return None
        if parsed.name == "status":
            self._status(parsed.drones)
            return None
        assert parsed.fleet_command is not None and parsed.drones is not None
        return self.send(parsed.fleet_command, parsed.drones)

    def send(self, cmd: fp.Command, drones: str | Iterable[int] = "all") -> CommandHandle:
        """Send a command to drones (an ABORT to all first cancels everything pending)."""
        fleet = self.gs.fleet
        if not isinstance(drones, str):
            drones = tuple(drones)
            unheard = [d for d in drones if d not in fleet.drones]
            if unheard:
                them = "it" if len(unheard) == 1 else "them"
                waits = "" if cmd.command in fp.FRESH_ECHO_EXEMPT else f": it waits for {them}"
                self.say(f"{_ids(unheard)} not heard yet{waits}", "warning")
        elif cmd.command == fp.ABORT:
            self._cancel_pending()
        elif not fleet.drones:
            self.say(f"{cmd.command_name} to all: no drones heard yet", "warning")
        if cmd.command == fp.TAKEOFF:
            # as QGroundControl's take-off: a disarmed drone is armed first (the fleet
            # protocol itself refuses TAKEOFF with NOT_ARMED)
            takeoff = ArmFirst(self.gs, cmd, drones, self.command_timeout)
            if takeoff.arm is not None:
                self.say(f"arming {_ids(takeoff.disarmed)} first", "hint")
                self._tracked.append(takeoff.arm)
                self._after_arm.append(takeoff)
                return takeoff.arm
            assert takeoff.handle is not None
            self._tracked.append(takeoff.handle)
            return takeoff.handle
        handle = self.gs.command(cmd, drones, timeout=self.command_timeout)
        self._tracked.append(handle)
        return handle

    def _cancel_pending(self) -> None:
        now = self.gs.clock()
        for handle in self.gs.fleet.active:
            if handle.command.command != fp.ABORT and handle.pending():
                pending = handle.pending()
                handle.cancel(now)
                self.say(f"cancelled pending {handle.name} to {_ids(pending)}", "warning")
                self._write_log(
                    "console_cancel", handle=handle.id, command=handle.name, drones=pending
                )

    def action_quit(self) -> None:  # type: ignore[override]
        """Quit (Ctrl+Q, ``quit``); with drones in the air only when asked twice within
        :data:`QUIT_CONFIRM_S`: this console holds their link, and without it they fail
        safe."""
        flying = [
            d for d, state in sorted(self.gs.fleet.drones.items())
            if state.mode in AIRBORNE_MODES and not state.silent
        ]  # fmt: skip
        now = time.monotonic()
        if isinstance(self.gs, RemoteGroundStation):
            flying = []  # the service holds their link: they fly on without the console
        if flying and (self._quit_asked is None or now - self._quit_asked > QUIT_CONFIRM_S):
            self._quit_asked = now
            self.say(
                f"{_ids(flying)} in the air, and this console holds the link: once it quits "
                f"they fail safe (hold {LINK_TIMEOUT_S:g} s after the last packet, then land "
                f"{LINK_LOSS_LAND_S:g} s later). quit again within {QUIT_CONFIRM_S:g} s to quit",
                "warning",
            )
            self._write_log("console_quit_asked", drones=flying)
            return
        self._write_log("console_quit", drones_in_the_air=flying)
        self.exit(0)

    def action_abort_all(self) -> None:
        """The abort key: ABORT to every drone at once, before anything else queued."""
        self._write_log("console_abort_key", key=ABORT_KEY)
        self.say(f"{ABORT_KEY.upper()}: ABORT all", "alert")
        self.send(fp.Command.abort(), "all")

    def action_clear_log(self) -> None:
        self.query_one("#log", RichLog).clear()

    def _status(self, drones: str | tuple[int, ...] | None) -> None:
        now = self.gs.clock()
        rows = self.gs.fleet.table(now)
        if isinstance(drones, tuple):
            missing = [d for d in drones if d not in self.gs.fleet.drones]
            if missing:
                self.say(f"{_ids(missing)} not heard yet", "warning")
            rows = [r for r in rows if r["id"] in drones]
        elif not rows:
            self.say("no drones heard yet", "warning")
        for row in rows:
            cells = self._cells(row)
            stale = self._stale(row)
            self.say(
                f"drone {row['id']}: {cells['mode']}, alt {cells['altitude']} m, "
                f"NED {cells['position']}, battery {cells['battery']}, GNSS {cells['gnss']}, "
                f"link {cells['link']}, heard {cells['heard']} ago"
                f"{' (STALE)' if stale else ''}, health {cells['health']}",
                "warning" if stale or row["health"] else "info",
            )
        relay = self.gs.fleet.relay
        if relay is not None and drones in (None, "all"):
            self.say(
                f"relay {':'.join(f'{b:02x}' for b in relay.mac)}, channel {relay.channel}, "
                f"firmware {relay.fw_major}.{relay.fw_minor}.{relay.fw_patch}"
            )

    # -- the table --------------------------------------------------------------------

    def _stale(self, row: dict[str, Any]) -> bool:
        return bool(row["silent"]) or row["last_heard_s"] > self.stale_after

    @staticmethod
    def _cells(row: dict[str, Any], compact: bool = False) -> dict[str, str]:
        """The table's cells of one drone; ``compact``: the short forms of a narrow
        terminal (percent only, one decimal, no spaces)."""
        # one frame for the fleet (from the first drone's home) where the homes are known
        pos = row.get("fleet_position_ned_m") or row["position_ned_m"]
        volts, percent = row["battery_v"], row["battery_percent"]
        if compact and percent is not None:
            battery = f"{percent}%"
        elif volts is None:
            battery = "-"
        elif compact:
            battery = f"{volts:.2f}V"
        else:
            battery = f"{volts:.2f} V" + ("" if percent is None else f" {percent}%")
        fix = row["gnss_fix"]
        gnss = "-"
        if fix is not None:
            sats = f"{row['satellites']}" if compact else f"{row['satellites']} sats"
            gnss = f"{fp.GNSS_FIX_NAMES.get(fix, str(fix))} {sats}"
        link = f"{row['link_quality']}"
        if row["drone_link_quality"] is not None:
            link += f"/{row['drone_link_quality']}%" if compact else (
                f"% / {row['drone_link_quality']}%")  # fmt: skip
        else:
            link += "%"
        mode = mode_label(row) or "-"
        if pos is None:
            position = "-"
        elif compact:
            position = "/".join(f"{v:.1f}" for v in pos)
        else:
            position = " / ".join(f"{v:.2f}" for v in pos)
        return {
            "id": str(row["id"]),
            "mode": mode,
            "position": position,
            "altitude": _fmt(row["altitude_m"]),
            "battery": battery,
            "gnss": gnss,
            "link": link,
            "heard": f"{row['last_heard_s']:.1f}{'s' if compact else ' s'}",
            "health": ",".join(row["health"]) or "ok",
        }

    def refresh_view(self) -> None:
        """Redraw the drone table and the status line from the fleet (the timer does this
        every ``refresh_interval``)."""
        try:
            table = self.query_one("#drones", DataTable)
            status = self.query_one("#status", Static)
        except NoMatches:  # the app is closing: its widgets went before a timer's last call
            return
        if self._compact is not None and self._compact != self._narrow():
            self._layout_table()  # the terminal was resized across COMPACT_BELOW_COLS
        now = self.gs.clock()
        added = False
        for row in self.gs.fleet.table(now):
            stale = self._stale(row)
            cells: dict[str, Any] = dict(self._cells(row, bool(self._compact)))
            if stale:
                cells["heard"] = "STALE" if self._compact else f"STALE {cells['heard']}"
                cells = {k: Text(v, style="dim") for k, v in cells.items()}
                cells["heard"] = Text(str(cells["heard"]), style="bold red")
            elif row["health"]:
                cells["health"] = Text(cells["health"], style="yellow")
            cells["id"] = row["id"]  # an int: the table sorts by it
            key = str(row["id"])
            if row["id"] not in self._table_rows:
                table.add_row(*(cells[k] for k, _ in _COLUMNS), key=key)
                self._table_rows.add(row["id"])
                added = True
            else:
                for column, _ in _COLUMNS:
                    table.update_cell(key, column, cells[column], update_width=True)
        for gone in self._table_rows - set(self.gs.fleet.drones):  # forgotten by the operator
            table.remove_row(str(gone))
            self._table_rows.discard(gone)
        if added:
            table.sort("id")
        self._problems = self.gs.problems()
        for problem in self._problems:
            if problem_kind(problem) not in self._problems_said:  # once per kind of problem
                self._problems_said.add(problem_kind(problem))
                self.say(problem, "warning")
                self._write_log("console_problem", message=problem)
        status.update(self._status_line())

    def _status_line(self) -> Text:
        link, fleet = self.gs.link, self.gs.fleet
        text = Text(f"{link.port} ")
        if link.connected:
            text.append("connected", style="green")
        else:
            text.append("DOWN (reconnecting)", style="bold red")
        relay = fleet.relay
        if relay is not None:
            text.append(f" | relay {':'.join(f'{b:02x}' for b in relay.mac)} ch {relay.channel}")
        text.append(f" | fleet 0x{fleet.key.fleet_id:08x} epoch {fleet.epoch}")
        text.append(f" | {len(fleet.drones)} drones")
        rejected = sum(fleet.rejects.values())
        if rejected:
            text.append(f" | {rejected} packets rejected", style="yellow")
        if fleet.key.is_insecure:
            text.append(" | INSECURE KEY", style="bold red")
        if self._problems:
            more = f" (+{len(self._problems) - 1})" if len(self._problems) > 1 else ""
            text.append(f" | {self._problems[0][:70]}{more}", style="bold red")
        return text

    def table_text(self) -> dict[int, dict[str, str]]:
        """What the drone table shows: ``{id: {column: text}}`` (for tests and tools)."""
        table = self.query_one("#drones", DataTable)
        out = {}
        for row_key in table.rows:
            cells = table.get_row(row_key)
            values = {key: str(cell) for (key, _), cell in zip(_COLUMNS, cells, strict=True)}
            out[int(values["id"])] = values
        return out


# -- the session and the CLI ----------------------------------------------------------------


class ConsoleError(Exception):
    """The console cannot start: ``message`` is the one line to print, ``code`` the exit
    status (2: a bad command line, 1: a failed start)."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _seconds_or_zero(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the console's options to ``parser`` (a ``corequad-gs console`` subparser):
    ``--port``, ``--baud``, ``--key FILE | --insecure``, ``--state``, ``--log``,
    ``--timeout``, ``--stale``, ``--telemetry-log``, ``--service``, ``--no-service``."""
    add_session_options(parser)
    add_service_options(parser)
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=_positive_seconds,
        default=DEFAULT_TIMEOUT_S,
        help=f"seconds until a drone without an ACK counts as no answer "
        f"(default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--stale",
        metavar="S",
        type=_positive_seconds,
        default=SILENT_AFTER_S,
        help=f"seconds without a packet after which a drone is shown stale "
        f"(default {SILENT_AFTER_S:g})",
    )
    parser.add_argument(
        "--telemetry-log",
        metavar="S",
        type=_seconds_or_zero,
        default=0.0,
        help="log at most one TELEMETRY per drone per S seconds (default 0: every packet)",
    )


class ConsoleSession:
    """What one console run drives (see :func:`open_session`): a session of its own
    (``groundstation.session.Session``: key, epoch, fleet log, link and fleet, and the
    in-process service for other tools), or a running service's ground station as its
    client (``remote``). ``close(code)`` ends it (idempotent)."""

    def __init__(
        self,
        session: Session | None,
        *,
        command_timeout: float,
        stale_after: float,
        service: FleetService | None = None,
        remote: RemoteGroundStation | None = None,
    ) -> None:
        if (session is None) == (remote is None):
            raise ValueError("a console session has either a session or a remote service")
        self.session = session
        self.remote = remote
        self.gs: GroundStation | RemoteGroundStation = session.gs if session else remote  # type: ignore[assignment,union-attr]
        self.log = session.log if session else remote.log  # type: ignore[union-attr]
        self.command_timeout = command_timeout
        self.stale_after = stale_after
        self.service = service

    def app(self, **kwargs: Any) -> ConsoleApp:
        """A :class:`ConsoleApp` over this session's ground station."""
        kwargs.setdefault("command_timeout", self.command_timeout)
        kwargs.setdefault("stale_after", self.stale_after)
        kwargs.setdefault("service", self.service)
        return ConsoleApp(self.gs, **kwargs)  # type: ignore[arg-type]

    def close(self, code: int = 0) -> None:
        if self.service is not None:
            self.service.close("the console quit")
            self.service = None
        if self.session is not None:
            self.session.close(code)
        if self.remote is not None:
            self.remote.close()

    def __enter__(self) -> ConsoleSession:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(0 if exc_type is None else 1)


def open_session(args: argparse.Namespace) -> ConsoleSession:
    """With a ``corequad-gs serve`` running at ``--service``: its client. Otherwise load the
    key (``--key`` or ``--insecure``; neither is refused), reserve the epoch, open the fleet
    log (``session_start``) and the link, and serve other tools while the console runs
    (``--no-service``: open the port even beside a service, serve nothing).
    :class:`ConsoleError` if any of that fails."""
    try:
        remote = served_ground_station(args, "console")
    except SessionError as exc:
        raise ConsoleError(str(exc), exc.exit_code) from None
    if remote is not None:
        return ConsoleSession(
            None, command_timeout=args.timeout, stale_after=args.stale, remote=remote
        )
    try:
        session = Session(
            SessionOptions.from_args(args),
            "console",
            silent_after=args.stale,
            telemetry_log_interval=args.telemetry_log,
            warn_events=False,  # the console's log pane shows them
        )
    except SessionError as exc:
        raise ConsoleError(str(exc), exc.exit_code) from None
    try:
        service = start_service(session, args, "console")
    except ServiceError as exc:
        session.close(1)
        raise ConsoleError(str(exc), 1) from None
    return ConsoleSession(
        session, command_timeout=args.timeout, stale_after=args.stale, service=service
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run the console with options from :func:`add_arguments`; returns the exit status
    (errors before the console starts are one line on stderr)."""
    try:
        session = open_session(args)
    except ConsoleError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.code
    code = 1
    try:
        app = session.app()
        app.run()
        code = app.return_code or 0
        return code
    finally:
        session.close(code)
