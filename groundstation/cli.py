"""``corequad-gs``: the ground station's command line.

Subcommands:
  keygen   write a new fleet key file
  serve    own the relay's port and hold the link; every other tool is its client
  send     send one command to a drone or to all, and report each drone's answer
  status   print the fleet table

  console  the interactive console (Textual)
  gateway  present every drone to MAVLink ground stations (QGroundControl, MAVProxy)
Errors are one line on stderr: exit 2 for a bad command line, 1 for a failed job (``send``:
also when any drone refused or did not answer; ``status``: when no relay or no drone
answers). ``send`` and ``status`` go through a running ``serve`` (``--service``); without
one they open the port themselves, append to the fleet log (``--log``, default
``corequad-fleet.jsonl``) and hold the link only while they run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from groundstation import commands
from groundstation.client import (
    ServiceConnection,
    ServiceError,
    ServiceUnavailable,
    describe_result,
)
from groundstation.diagnosis import problems
from groundstation.fleet import (
    ACKED,
    BROADCAST_TO_ALL,
    DEFAULT_TIMEOUT_S,
    LINK_LOSS_LAND_S,
    LINK_TIMEOUT_S,
    CommandHandle,
    mode_label,
)
from groundstation.service import FleetService, format_address, state_snapshot
from groundstation.service import ServiceError as ServeError
from groundstation.session import (
    PROG,
    Session,
    SessionError,
    SessionOptions,
    add_service_options,
    add_session_options,
    default_service_address,
    load_key,
    on_sigterm,
    package_version,
    service_address,
)
from protocol import fleet

DEFAULT_TAKEOFF_ALT_M = commands.DEFAULT_TAKEOFF_ALT_M
DEFAULT_LISTEN_S = 1.2  # "--drone all": hear every drone (10 Hz telemetry, 1 Hz heartbeat)
DEFAULT_STATUS_WAIT_S = 1.5
# Defaults of the options that both "send" and its command accept (see _link_options); the
# session's own come from SessionOptions
_DEFAULTS: dict[str, Any] = {
    "drone": "all",
    "timeout": DEFAULT_TIMEOUT_S,
    "listen": DEFAULT_LISTEN_S,
    "json": False,
    "wait": DEFAULT_STATUS_WAIT_S,
    "hold": 0.0,
    "service": None,
    "no_service": False,
}
_NEEDS_LINK = frozenset({"takeoff", "goto"})  # commands after which a drone flies on


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (usage goes to --help)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


# -- argument types ---------------------------------------------------------------------


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{what}: expected a finite number, got {text!r}")
    return value


def _seconds(text: str) -> float:
    value = _number(text, "seconds")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _seconds_or_zero(text: str) -> float:
    value = _number(text, "seconds")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return value


def _drones(text: str) -> str | list[int]:
    if text.strip().lower() == "all":
        return "all"
    ids = []
    for part in text.split(","):
        try:
            value = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a drone id 1..254, ids like 1,3 or 'all', got {text!r}"
            ) from None
        if not 1 <= value <= 254:
            raise argparse.ArgumentTypeError(f"a drone id is 1..254, got {value}")
        ids.append(value)
    return sorted(set(ids))


def _metres(text: str) -> float:
    return _number(text, "metres")


def _waypoint_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= fleet.MISSION_MAX_ITEMS:
        raise argparse.ArgumentTypeError(
            f"expected a waypoint number 1..{fleet.MISSION_MAX_ITEMS}, got {text!r}"
        )
    return value


def _waypoint(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected N,E,D in metres (e.g. 5,0,-2), got {text!r}")
    n, e, d = (_number(part, "metres") for part in parts)
    return (n, e, d)


# -- the parser -------------------------------------------------------------------------


def _link_options(*, with_send: bool, with_status: bool) -> argparse.ArgumentParser:
    """Options shared by send, its commands and status. Defaults are SUPPRESS so that an
    option given before a send command survives the command's parser; _DEFAULTS fills in."""
    common = argparse.ArgumentParser(add_help=False)
    S = argparse.SUPPRESS
    add_session_options(common, suppress=True)
    add_service_options(common, suppress=True)
    common.add_argument("--json", action="store_true", default=S, help="print JSON")
    if with_send:
        common.add_argument(
            "--drone",
            type=_drones,
            default=S,
            metavar="N|all",
            help="a drone id, ids like 1,3, or all (default all: the drones heard first)",
        )
        common.add_argument(
            "--timeout",
            metavar="S",
            type=_seconds,
            default=S,
            help=f"seconds until a drone without an ACK counts as no answer "
            f"(default {DEFAULT_TIMEOUT_S:g})",
        )
        common.add_argument(
            "--listen",
            metavar="S",
            type=_seconds_or_zero,
            default=S,
            help=f"with --drone all: seconds to hear the fleet first (default "
            f"{DEFAULT_LISTEN_S:g}; ABORT and LAND are broadcast at once)",
        )
        common.add_argument(
            "--hold",
            metavar="S",
            type=_seconds_or_zero,
            default=S,
            help="without a service: keep the link S seconds after the answers (the drones "
            f"fail safe {LINK_TIMEOUT_S:g} s after this process stops sending)",
        )
    if with_status:
        common.add_argument(
            "--wait",
            metavar="S",
            type=_seconds,
            default=S,
            help=f"seconds to listen (default {DEFAULT_STATUS_WAIT_S:g})",
        )
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="The corequad fleet ground station.")
    parser.add_argument("--version", action="version", version=f"{PROG} {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    keygen = sub.add_parser(
        "keygen",
        help="write a new fleet key file",
        description=(
            "Write a new random 32-byte fleet key (HMAC-SHA256) to FILE, readable by its "
            "owner only. The drones are given the same key as a firmware parameter; anyone "
            "holding it can command the fleet. An existing file is never overwritten unless "
            "--force is given."
        ),
    )
    keygen.add_argument("--out", required=True, metavar="FILE", help="key file to write")
    keygen.add_argument("--force", action="store_true", help="replace an existing FILE")
    keygen.set_defaults(func=cmd_keygen)

    serve = sub.add_parser(
        "serve",
        help="own the relay's port, hold the link, serve the other tools",
        description=(
            "Open the relay's port, keep the link to the drones alive (heartbeats, retries) "
            "and serve console, gateway, send, status and scripts as clients on a loopback "
            "TCP port (docs/ground-service.md). Runs until Ctrl-C or SIGTERM; then the "
            f"drones fail safe: hold {LINK_TIMEOUT_S:g} s after the last packet, land "
            f"{LINK_LOSS_LAND_S:g} s later."
        ),
    )
    add_session_options(serve)
    serve.add_argument(
        "--listen",
        metavar="HOST:PORT",
        type=service_address,
        default=None,
        help="where clients reach the service (default $CQ_GS_SERVICE, else 127.0.0.1:5781)",
    )
    serve.add_argument(
        "--telemetry-log",
        metavar="S",
        type=_seconds_or_zero,
        default=1.0,
        help="log at most one TELEMETRY per drone per S seconds (default 1; 0: all)",
    )
    serve.set_defaults(func=cmd_serve)

    send_common = _link_options(with_send=True, with_status=False)
    send = sub.add_parser(
        "send",
        parents=[send_common],
        help="send a command and report each drone's answer",
        description=(
            "Send one command through the ground ESP32 and wait for every drone's ACK "
            "(retrying with back-off until --timeout). Prints one line per drone; exits 1 if "
            "any drone refused or did not answer. To all: TAKEOFF, GOTO, ARM, DISARM go to "
            "each drone heard during --listen; ABORT and LAND are broadcast at once and then "
            "tracked per drone."
        ),
    )
    actions = send.add_subparsers(dest="action", metavar="ACTION", required=True)
    takeoff = actions.add_parser(
        "takeoff", parents=[send_common], help="climb to --alt above home, then hold"
    )
    takeoff.add_argument(
        "--alt",
        type=_metres,
        default=DEFAULT_TAKEOFF_ALT_M,
        metavar="M",
        help=f"metres above home (default {DEFAULT_TAKEOFF_ALT_M:g})",
    )
    actions.add_parser("land", parents=[send_common], help="land here, then disarm")
    actions.add_parser("abort", parents=[send_common], help="emergency landing, now")
    goto = actions.add_parser(
        "goto", parents=[send_common], help="fly to a NED point of the drone's home frame"
    )
    goto.add_argument("north", type=_metres, metavar="N", help="metres north of home")
    goto.add_argument("east", type=_metres, metavar="E", help="metres east of home")
    goto.add_argument("down", type=_metres, metavar="D", help="metres down (negative = above)")
    goto.add_argument(
        "--yaw", type=_metres, metavar="DEG", help="heading −180…180° (default: keep)"
    )
    goto.add_argument(
        "--speed", type=_metres, metavar="M/S", help="speed (default: the drone's own)"
    )
    mission = actions.add_parser(
        "mission",
        parents=[send_common],
        help="store a mission (waypoints of the home frame) on the drone; start flies it",
        description=(
            "Upload up to 16 waypoints (each --wp N,E,D, metres from home, down negative "
            "above) to the drone: stored, not flown, on the ground too. 'send start' flies "
            "it; the drone holds at the last waypoint (or lands with --land). No --wp clears "
            "the drone's mission. Refused (BUSY) while the drone flies a mission."
        ),
    )
    mission.add_argument(
        "--wp", type=_waypoint, action="append", default=[], metavar="N,E,D",
        help="a waypoint, metres (repeat in flying order; one starting with a minus sign "
        "as --wp=-5,0,-2)",
    )  # fmt: skip
    mission.add_argument(
        "--speed", type=_metres, metavar="M/S", help="speed (default: the drone's own)"
    )
    mission.add_argument("--land", action="store_true", help="land at the last waypoint")
    start = actions.add_parser(
        "start", parents=[send_common], help="fly the stored mission (the drone must be flying)"
    )
    start.add_argument(
        "--from", dest="first", type=_waypoint_number, metavar="K",
        help="from waypoint K (1 = the first; default: resume where it stopped)",
    )  # fmt: skip
    actions.add_parser("arm", parents=[send_common], help="arm on the ground")
    actions.add_parser("disarm", parents=[send_common], help="disarm (refused in flight)")
    actions.add_parser("ping", parents=[send_common], help="ask for an ACK (round trip)")
    send.set_defaults(func=cmd_send)

    status = sub.add_parser(
        "status",
        parents=[_link_options(with_send=False, with_status=True)],
        help="listen for telemetry and print the fleet table",
        description=(
            "Listen for --wait seconds and print the fleet table once (--json: a list of "
            "objects with id, mode, altitude_m, position_ned_m, battery_v, gnss_fix, "
            "link_quality, last_heard_s and more)."
        ),
    )
    status.set_defaults(func=cmd_status)

    from groundstation import console

    con = sub.add_parser(
        "console",
        help="the interactive console: a live fleet table, a command line, ABORT ALL on F1",
        description=(
            "An interactive console (Textual): the live table of drones, a command line with "
            "history and completion (takeoff 2 --alt 3, land all, abort all, goto 1 10 0 -2, "
            "arm, disarm, status), a log pane of command results; F1 sends ABORT to all."
        ),
    )
    console.add_arguments(con)
    con.set_defaults(func=console.run_from_args)

    from groundstation import gateway

    gw = sub.add_parser(
        "gateway",
        help="present every drone to MAVLink ground stations as its own system",
        description=(
            "Present every drone to MAVLink ground stations (QGroundControl, MAVProxy) as its "
            "own system id: HEARTBEAT, GLOBAL_POSITION_INT, ATTITUDE, SYS_STATUS, GPS_RAW_INT; "
            "COMMAND_LONG take-off, land and arm/disarm are answered with COMMAND_ACK after "
            "the drone's own ACK; everything is written to a .tlog."
        ),
    )
    gateway.add_arguments(gw)
    gw.set_defaults(func=gateway.run_from_args)
    return parser


class JobError(Exception):
    """A job failed for a reason the user can act on; printed as one line, exit 1."""


class UsageError(Exception):
    """A bad command line found after parsing; printed as one line, exit 2."""


def cmd_keygen(args: argparse.Namespace) -> int:
    key = fleet.generate_key(os.urandom(fleet.FLEET_KEY_LEN))
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if args.force else os.O_EXCL)
    try:
        fd = os.open(args.out, flags, 0o600)
    except FileExistsError:
        raise JobError(f"{args.out} exists; pass --force to replace it") from None
    except OSError as exc:
        raise JobError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # O_CREAT's mode applies to a new file only
        f.write(fleet.format_key_file(key))
    print(f"wrote {args.out}: fleet id 0x{key.fleet_id:08x}")
    return 0


# -- send and status ----------------------------------------------------------------------


def _opt(args: argparse.Namespace, name: str) -> Any:
    return getattr(args, name, _DEFAULTS[name])


def _session(args: argparse.Namespace, name: str) -> Session:
    return Session(SessionOptions.from_args(args), name)


def _build_command(args: argparse.Namespace) -> fleet.Command:
    try:
        return commands.build(args.action, **_command_args(args))
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _command_args(args: argparse.Namespace) -> dict[str, Any]:
    if args.action == "takeoff":
        return {"alt_m": args.alt}
    if args.action == "goto":
        return {
            "north_m": args.north,
            "east_m": args.east,
            "down_m": args.down,
            "yaw_deg": args.yaw,
            "speed_m_s": args.speed,
        }
    if args.action == "mission":
        return {"waypoints": args.wp, "speed_m_s": args.speed, "land": args.land}
    if args.action == "start":
        return {"first": None if args.first is None else args.first - 1}
    return {}


# -- serve ------------------------------------------------------------------------------


def cmd_serve(args: argparse.Namespace) -> int:
    address = args.listen or default_service_address()
    session = Session(
        SessionOptions.from_args(args), "serve", telemetry_log_interval=args.telemetry_log
    )
    service = FleetService(
        session.gs,
        address,
        info={"service": f"{PROG} serve", "version": package_version()},
        log=session.log.write,
    )
    code = 1
    stop = False

    def terminate(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    try:
        service.open()
        previous = on_sigterm(terminate)
        session.log.write("service_start", address=format_address(service.address))
        print(
            f"{PROG} serve: fleet 0x{session.key.fleet_id:08x} on {session.port}, clients at "
            f"{format_address(service.address)}. Ctrl-C stops it; the drones then hold "
            f"{LINK_TIMEOUT_S:g} s after the last packet and land {LINK_LOSS_LAND_S:g} s later.",
            file=sys.stderr,
            flush=True,
        )
        try:
            service.run(lambda: stop)
        except KeyboardInterrupt:
            pass
        finally:
            on_sigterm(previous)
        code = 0
        return code
    except ServeError as exc:
        raise JobError(str(exc)) from None
    finally:
        service.close("service stopped")
        session.log.write("service_stop", clients_served=service.served)
        session.close(code)
        if code == 0:
            print(
                f"{PROG} serve: stopped. Drones in the air fail safe: hold "
                f"{LINK_TIMEOUT_S:g} s after the last packet, then land.",
                file=sys.stderr,
            )


# -- send and status ----------------------------------------------------------------------


def _connect_service(args: argparse.Namespace) -> ServiceConnection | None:
    """The running service, or None (none there, or --no-service). A service that holds
    another port or fleet than the options name is an error, not a fallback."""
    if _opt(args, "no_service"):
        return None
    address = _opt(args, "service") or default_service_address()
    try:
        conn = ServiceConnection(address)
    except ServiceUnavailable:
        if _opt(args, "service") is not None:
            raise JobError(
                f"no corequad-gs service at {format_address(address)}; start one with "
                f"'{PROG} serve' or drop --service"
            ) from None
        return None
    hello = conn.hello
    where = f"the service at {format_address(address)}"
    if hasattr(args, "port") and args.port != hello.get("port"):
        conn.close()
        raise JobError(
            f"{where} holds {hello.get('port')}, not {args.port}; use it without --port, "
            "or pass --no-service"
        )
    if getattr(args, "key", None) or getattr(args, "insecure", False):
        key = load_key(SessionOptions.from_args(args))
        if f"0x{key.fleet_id:08x}" != hello.get("fleet_id"):
            conn.close()
            raise JobError(
                f"{where} flies fleet {hello.get('fleet_id')}, the key given is fleet "
                f"0x{key.fleet_id:08x}"
            )
    return conn


def cmd_send(args: argparse.Namespace) -> int:
    cmd = _build_command(args)
    conn = _connect_service(args)
    if conn is not None:
        with conn:
            return _send_via_service(conn, args)
    hold = _opt(args, "hold")
    if args.action in _NEEDS_LINK and hold <= 0:
        print(
            f"{PROG}: warning: no corequad-gs serve running: this process holds the link only "
            f"while it runs; the drones fail safe (hold, then land) {LINK_TIMEOUT_S:g} s "
            f"after it exits. Start '{PROG} serve' first, or pass --hold S.",
            file=sys.stderr,
        )
    drones = _opt(args, "drone")
    timeout, listen = _opt(args, "timeout"), _opt(args, "listen")
    session = _session(args, "send")
    gs, code = session.gs, 1
    try:
        to_all = drones == "all"
        broadcast = to_all and cmd.command in BROADCAST_TO_ALL
        if to_all and not broadcast:
            gs.run_for(listen)  # "all" = every drone heard meanwhile
            if not session.fleet.drones:
                raise JobError(_nobody_heard(session.fleet, gs.link, listen))
        started = gs.clock()
        handle = gs.command(cmd, drones, timeout=timeout)

        def finished() -> bool:
            if broadcast and gs.clock() - started < listen:
                return False  # keep adopting drones that answer the broadcast
            return handle.done

        gs.run_until(finished, timeout + listen + 1.0)
        if not handle.results:
            raise JobError(_nobody_heard(session.fleet, gs.link, listen))
        code = _report(handle, _opt(args, "json"))
        if hold > 0:
            print(f"{PROG}: holding the link {hold:g} s", file=sys.stderr)
            gs.run_for(hold)
        return code
    finally:
        session.close(code)


def _nobody_heard(fleet_: Any, link: Any, seconds: float) -> str:
    why = problems(fleet_, link)
    text = f"no drones heard on {link.port} in {seconds:g} s"
    return text + ("; " + "; ".join(why) if why else "")


def _send_via_service(conn: ServiceConnection, args: argparse.Namespace) -> int:
    drones = _opt(args, "drone")
    try:
        result = conn.command(
            args.action,
            drones,
            timeout=_opt(args, "timeout"),
            **_command_args(args),
        )
    except ServiceError as exc:
        raise JobError(f"the service: {exc}") from None
    except TimeoutError as exc:
        raise JobError(f"the service did not answer: {exc}") from None
    if _opt(args, "json"):
        print(json.dumps(result.command))
    else:
        for r in result.results:
            print(f"drone {r['drone']}: {describe_result(r)}")
    if result.error:
        raise JobError(f"{args.action}: {result.error}")
    if not result.results:
        raise JobError(f"{args.action}: no drone answered")
    if result.ok:
        return 0
    refused = [r["drone"] for r in result.results if r["status"] == ACKED and not r["ok"]]
    silent = [r["drone"] for r in result.results if r["status"] != ACKED]
    print(f"{PROG}: error: {args.action}: {_failure(refused, silent)}", file=sys.stderr)
    return 1


def _failure(refused: list[int], silent: list[int]) -> str:
    parts = []
    if refused:
        parts.append(f"refused by {_ids(refused)}")
    if silent:
        parts.append(f"no answer from {_ids(silent)}")
    return ", ".join(parts)


def _report(handle: CommandHandle, as_json: bool) -> int:
    results = handle.results
    if as_json:
        print(json.dumps(handle.as_dict()))
    else:
        for drone, result in results.items():
            print(f"drone {drone}: {result.describe()}")
    if not results:
        raise JobError(f"{handle.name}: no drone answered")
    if handle.ok:
        return 0
    refused = handle.refused()
    silent = [d for d, r in results.items() if r.status != ACKED]
    print(f"{PROG}: error: {handle.name}: {_failure(refused, silent)}", file=sys.stderr)
    return 1


def _ids(ids: list[int]) -> str:
    return ("drone " if len(ids) == 1 else "drones ") + ", ".join(map(str, ids))


def cmd_status(args: argparse.Namespace) -> int:
    conn = _connect_service(args)
    if conn is not None:
        with conn:
            try:
                state = conn.status()
            except (ServiceError, TimeoutError) as exc:
                raise JobError(f"the service: {exc}") from None
        source = f"via the service at {format_address(conn.address)}"
        return _print_status(state, _opt(args, "json"), source)
    session = _session(args, "status")
    code = 1
    try:
        session.gs.run_for(_opt(args, "wait"))
        state = state_snapshot(session.gs)
        session.log.write("fleet_table", drones=state["drones"])
        code = _print_status(state, _opt(args, "json"), f"in {_opt(args, 'wait'):g} s")
        return code
    finally:
        session.close(code)


def _print_status(state: dict[str, Any], as_json: bool, source: str) -> int:
    """Print the table (or ``--json``: the list of drones); 1 when no relay or no drone
    answered, with the problems found."""
    table = state["drones"]
    if as_json:
        print(json.dumps(table))
    else:
        print(format_table(table))
        relay = state.get("relay")
        if relay is not None:
            print(f"relay {relay['mac']}, channel {relay['channel']}, firmware {relay['firmware']}")
        rejects = state.get("rejects") or {}
        if rejects:
            print("rejected: " + ", ".join(f"{r} {n}" for r, n in rejects.items()))
        dropped = {r: n for r, n in state["link"]["parser"]["dropped_bytes"].items() if n}
        if dropped:
            print("serial bytes dropped: " + ", ".join(f"{r} {n}" for r, n in dropped.items()))
    for problem in state.get("problems") or []:
        print(f"{PROG}: warning: {problem}", file=sys.stderr)
    port = state["link"]["port"]
    if state.get("relay") is None and not table:
        print(f"{PROG}: error: the relay on {port} did not answer {source}", file=sys.stderr)
        return 1
    if not table:
        print(f"{PROG}: error: no drones heard on {port} {source}", file=sys.stderr)
        return 1
    return 0


_COLUMNS = (  # title, key, format; MODE, FIX and HEALTH are left-aligned
    ("ID", "id", "{}"),
    ("MODE", "mode", "{}"),
    ("ALT m", "altitude_m", "{:.2f}"),
    ("N m", "n", "{:.2f}"),
    ("E m", "e", "{:.2f}"),
    ("D m", "d", "{:.2f}"),
    ("HOME N/E m", "home", "{}"),
    ("BATT V", "battery_v", "{:.2f}"),
    ("FIX", "fix", "{}"),
    ("SATS", "satellites", "{}"),
    ("LINK%", "link_quality", "{}"),
    ("RSSI", "rssi_dbm", "{}"),
    ("HEARD s", "last_heard_s", "{:.1f}"),
    ("HEALTH", "health", "{}"),
)
_LEFT = {"mode", "fix", "health"}


def format_table(rows: list[dict[str, Any]]) -> str:
    """The fleet table (rows of :meth:`Fleet.table`) as text, one drone a line; '-' for
    what is not known yet."""
    cells = [[title for title, _, _ in _COLUMNS]]
    for row in rows:
        # one frame for the fleet (from the first drone's home) where the homes are known
        pos = row.get("fleet_position_ned_m") or row.get("position_ned_m") or [None] * 3
        offset = row.get("home_offset_ned_m")
        fix = row.get("gnss_fix")
        health = ",".join(row.get("health") or []) or "ok"
        if row.get("mode") == "FAILSAFE" and health == "ok":
            # the cause (a lost link, GNSS) has cleared; a drone leaves its failsafe only
            # when commanded (LAND, GOTO, ...)
            health = "FAILSAFE, cause cleared: command it"
        values = {
            **row,
            "n": pos[0],
            "e": pos[1],
            "d": pos[2],
            "mode": mode_label(row),
            "home": None if offset is None else f"{offset[0]:.2f}/{offset[1]:.2f}",
            "fix": None if fix is None else fleet.GNSS_FIX_NAMES.get(fix, str(fix)),
            "health": health + (" (silent)" if row.get("silent") else ""),
        }
        cells.append(
            [
                "-" if values.get(key) is None else fmt.format(values[key])
                for _, key, fmt in _COLUMNS
            ]
        )
    widths = [max(len(line[i]) for line in cells) for i in range(len(_COLUMNS))]
    lines = [
        "  ".join(
            text.ljust(width) if key in _LEFT else text.rjust(width)
            for text, width, (_, key, _) in zip(line, widths, _COLUMNS, strict=True)
        ).rstrip()
        for line in cells
    ]
    if not rows:
        lines.append("(no drones heard)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        parser.exit(2, f"{PROG}: error: {exc}\n")
    except SessionError as exc:
        if exc.exit_code == 2:
            parser.exit(2, f"{PROG}: error: {exc}\n")
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except JobError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 1  # unreachable: parser.exit raises


if __name__ == "__main__":
    sys.exit(main())
