"""``corequad-gs``: the ground station's command line.

Subcommands:
  keygen   write a new fleet key file
  send     send one command to a drone or to all, and report each drone's answer
  status   listen for a moment and print the fleet table

  console  the interactive console (Textual)
  gateway  present every drone to MAVLink ground stations (QGroundControl, MAVProxy)
Errors are one line on stderr: exit 2 for a bad command line, 1 for a failed job (``send``:
also when any drone refused or did not answer). ``send`` and ``status`` append to the fleet
log (``--log``, default ``corequad-fleet.jsonl`` in the working directory).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from firmware_ref.params import PARAMS
from groundstation.fleet import ACKED, BROADCAST_TO_ALL, DEFAULT_TIMEOUT_S, CommandHandle
from groundstation.session import (
    PROG,
    Session,
    SessionError,
    SessionOptions,
    add_session_options,
    package_version,
)
from protocol import fleet

DEFAULT_TAKEOFF_ALT_M = PARAMS["cmd.takeoff_alt"].default  # the drone's own default (§4.2.6)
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
}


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


# -- the parser -------------------------------------------------------------------------


def _link_options(*, with_send: bool, with_status: bool) -> argparse.ArgumentParser:
    """Options shared by send, its commands and status. Defaults are SUPPRESS so that an
    option given before a send command survives the command's parser; _DEFAULTS fills in."""
    common = argparse.ArgumentParser(add_help=False)
    S = argparse.SUPPRESS
    add_session_options(common, suppress=True)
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
        if args.action == "takeoff":
            if not args.alt > 0:
                raise ValueError(f"--alt: must be above 0 m, got {args.alt:g}")
            return fleet.Command.takeoff(round(args.alt * 1000))
        if args.action == "goto":
            yaw = fleet.YAW_KEEP if args.yaw is None else round(args.yaw * 100)
            if args.yaw is not None and not -18000 <= yaw <= 18000:
                raise ValueError(f"--yaw: must be -180..180 degrees, got {args.yaw:g}")
            speed = 0 if args.speed is None else round(args.speed * 1000)
            if args.speed is not None and not 0 < speed <= 0xFFFF:
                raise ValueError(
                    f"--speed: must be above 0 and at most 65.5 m/s, got {args.speed:g}"
                )
            return fleet.Command.goto(
                round(args.north * 1000),
                round(args.east * 1000),
                round(args.down * 1000),
                yaw_cdeg=yaw,
                speed_mm_s=speed,
            )
        return {
            "land": fleet.Command.land,
            "abort": fleet.Command.abort,
            "arm": fleet.Command.arm,
            "disarm": fleet.Command.disarm,
            "ping": fleet.Command.ping,
        }[args.action]()
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def cmd_send(args: argparse.Namespace) -> int:
    cmd = _build_command(args)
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
                raise JobError(f"no drones heard on {session.port} in {listen:g} s")
        started = gs.clock()
        handle = gs.command(cmd, drones, timeout=timeout)

        def finished() -> bool:
            if broadcast and gs.clock() - started < listen:
                return False  # keep adopting drones that answer the broadcast
            return handle.done

        gs.run_until(finished, timeout + listen + 1.0)
        code = _report(handle, _opt(args, "json"))
        return code
    finally:
        session.close(code)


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
    parts = []
    if refused:
        parts.append(f"refused by {_ids(refused)}")
    if silent:
        parts.append(f"no answer from {_ids(silent)}")
    print(f"{PROG}: error: {handle.name}: {', '.join(parts)}", file=sys.stderr)
    return 1


def _ids(ids: list[int]) -> str:
    return ("drone " if len(ids) == 1 else "drones ") + ", ".join(map(str, ids))


def cmd_status(args: argparse.Namespace) -> int:
    session = _session(args, "status")
    code = 1
    try:
        session.gs.run_for(_opt(args, "wait"))
        table = session.fleet.table()
        session.log.write("fleet_table", drones=table)
        if _opt(args, "json"):
            print(json.dumps(table))
        else:
            print(format_table(table))
            relay = session.fleet.relay
            if relay is not None:
                mac = ":".join(f"{b:02x}" for b in relay.mac)
                print(
                    f"relay {mac}, channel {relay.channel}, firmware "
                    f"{relay.fw_major}.{relay.fw_minor}.{relay.fw_patch}"
                )
            rejects = {r: n for r, n in session.fleet.rejects.items() if n}
            if rejects:
                print("rejected: " + ", ".join(f"{r} {n}" for r, n in rejects.items()))
        code = 0
        return code
    finally:
        session.close(code)


_COLUMNS = (  # title, key, format; MODE, FIX and HEALTH are left-aligned
    ("ID", "id", "{}"),
    ("MODE", "mode", "{}"),
    ("ALT m", "altitude_m", "{:.2f}"),
    ("N m", "n", "{:.2f}"),
    ("E m", "e", "{:.2f}"),
    ("D m", "d", "{:.2f}"),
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
        pos = row.get("position_ned_m") or [None, None, None]
        fix = row.get("gnss_fix")
        health = ",".join(row.get("health") or []) or "ok"
        values = {
            **row,
            "n": pos[0],
            "e": pos[1],
            "d": pos[2],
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
