"""A session with the ground ESP32: the fleet key, the epoch, the fleet log, the link to the
relay and the fleet model, opened together and closed together.

Every tool of the ground station works inside one: ``corequad-gs send`` and ``status`` for a
moment, the console and the gateway for as long as they run. A session starts by loading
the key (``--key FILE``, or the published bench key with ``--insecure``), reserving the next
epoch in its state file (the key file + ``.epoch``, so a ground station restarted with the
same key is never replayed against), opening the fleet log (``session_start``) and the
relay's port; it ends with ``session_end`` (the exit status and what the fleet rejected).

What can go wrong before a session runs is one :class:`SessionError` naming it, with the
exit status a CLI should give: 2 for a command line that cannot work (no key, a malformed
port), 1 for a failure (a key file that cannot be read, a log that cannot be opened, a port
that does not answer).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import metadata
from typing import Any

from groundstation.fleet import SILENT_AFTER_S, Fleet, FleetEvent, choose_epoch, reserve_epoch
from groundstation.link import (
    DEFAULT_BAUD,
    DEFAULT_PORT,
    GroundStation,
    LinkError,
    LinkEvent,
    RelayLink,
)
from groundstation.log import DEFAULT_LOG_PATH, FleetLog
from groundstation.remote import RemoteGroundStation, ServiceLost
from groundstation.service import DEFAULT_ADDRESS, FleetService, format_address, parse_address
from protocol import fleet as fp

__all__ = [
    "INSECURE_STATE_FILE",
    "PROG",
    "Session",
    "SessionError",
    "SessionOptions",
    "add_service_options",
    "add_session_options",
    "default_service_address",
    "firmware_version",
    "load_key",
    "on_sigterm",
    "package_version",
    "reserve_session_epoch",
    "served_ground_station",
    "service_running",
    "start_service",
    "warn",
]

PROG = "corequad-gs"
INSECURE_STATE_FILE = "corequad-gs-insecure.epoch"  # --insecure without --state: in the cwd
USAGE, FAILURE = 2, 1  # the exit statuses of a SessionError
SERVICE_ENV = "CQ_GS_SERVICE"  # HOST:PORT of the corequad-gs serve the tools use


class SessionError(Exception):
    """A session could not start. ``exit_code``: 2 for a command line that cannot work, 1
    for a failure."""

    def __init__(self, message: str, exit_code: int = FAILURE) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class SessionOptions:
    """Where the relay is and who the ground station is (the session options of every
    ``corequad-gs`` tool, with their defaults)."""

    port: str = DEFAULT_PORT
    baud: int = DEFAULT_BAUD
    key: str | None = None  # the fleet key file
    insecure: bool = False  # the published all-zero key instead
    state: str | None = None  # the epoch's file (default: the key file + .epoch)
    log: str = DEFAULT_LOG_PATH

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SessionOptions:
        """The options ``args`` has; the defaults for those it lacks (an option a parser
        left out with ``argparse.SUPPRESS``)."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})


def package_version() -> str:
    """corequad's version, as installed."""
    try:
        return metadata.version("corequad")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def firmware_version() -> tuple[int, int, int]:
    """The package version as the (major, minor, patch) bytes the fleet protocol carries."""
    parts = package_version().split("+")[0].split(".")
    try:
        numbers = [int(p) for p in parts[:3]]
    except ValueError:
        return (0, 0, 0)
    numbers += [0] * (3 - len(numbers))
    return (numbers[0] & 0xFF, numbers[1] & 0xFF, numbers[2] & 0xFF)


def warn(message: str) -> None:
    """A warning the operator must see now: one line on stderr."""
    print(f"{PROG}: warning: {message}", file=sys.stderr)


def _baud(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive baud rate, got {text!r}")
    return value


def add_session_options(parser: argparse.ArgumentParser, *, suppress: bool = False) -> None:
    """Add ``--port``, ``--baud``, ``--key FILE | --insecure``, ``--state`` and ``--log`` to
    ``parser``. With ``suppress`` an option not given leaves no attribute (so one given
    before a subcommand survives the subcommand's parser); :meth:`SessionOptions.from_args`
    fills in the defaults."""
    d = SessionOptions()

    def default(value: Any) -> Any:
        return argparse.SUPPRESS if suppress else value

    parser.add_argument(
        "--port",
        default=default(d.port),
        help=f"the ground ESP32: a device or pyserial URL such as socket://HOST:PORT "
        f"(default {DEFAULT_PORT})",
    )
    parser.add_argument(
        "--baud", type=_baud, default=default(d.baud), help=f"baud rate (default {DEFAULT_BAUD})"
    )
    keys = parser.add_mutually_exclusive_group()
    keys.add_argument(
        "--key", metavar="FILE", default=default(d.key), help="the fleet key file (keygen)"
    )
    keys.add_argument(
        "--insecure",
        action="store_true",
        default=default(d.insecure),
        help="use the published all-zero key: bench tests only, anyone can command the fleet",
    )
    parser.add_argument(
        "--state",
        metavar="FILE",
        default=default(d.state),
        help="where the ground station's epoch is kept (default: the key file + .epoch; "
        f"with --insecure {INSECURE_STATE_FILE})",
    )
    parser.add_argument(
        "--log",
        metavar="FILE",
        default=default(d.log),
        help=f"fleet log to append to (default {DEFAULT_LOG_PATH})",
    )


def service_address(text: str) -> tuple[str, int]:
    """``--service``'s argparse type: a loopback HOST:PORT."""
    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def default_service_address() -> tuple[str, int]:
    """``$CQ_GS_SERVICE`` if set (HOST:PORT), else 127.0.0.1:5781."""
    text = os.environ.get(SERVICE_ENV)
    if not text:
        return DEFAULT_ADDRESS
    try:
        return parse_address(text)
    except ValueError as exc:
        raise SessionError(f"${SERVICE_ENV}: {exc}", USAGE) from None


def add_service_options(parser: argparse.ArgumentParser, *, suppress: bool = False) -> None:
    """Add ``--service HOST:PORT`` and ``--no-service``."""
    parser.add_argument(
        "--service",
        metavar="HOST:PORT",
        type=service_address,
        default=argparse.SUPPRESS if suppress else None,
        help=f"the corequad-gs serve to use (default ${SERVICE_ENV}, else 127.0.0.1:5781)",
    )
    parser.add_argument(
        "--no-service",
        action="store_true",
        default=argparse.SUPPRESS if suppress else False,
        help="open the relay's port here even if a service runs",
    )


def on_sigterm(handler: Any) -> Any:
    """Install ``handler`` for SIGTERM and return the previous one (``None`` leaves it:
    outside the main thread, where signals cannot be handled, nothing changes)."""
    if handler is None:
        return None
    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        return None


def service_running(address: tuple[str, int]) -> bool:
    """Whether something accepts connections at the service's address."""
    try:
        with socket.create_connection(address, timeout=0.3):
            return True
    except OSError:
        return False


def start_service(session: Session, args: argparse.Namespace, tool: str) -> FleetService | None:
    """The in-process service of a console or a gateway (``--service``, default
    :func:`default_service_address`): while the tool runs, ``send``, ``status`` and scripts
    reach the link through it. None with ``--no-service``. :class:`ServiceError` if the
    address is taken."""
    if getattr(args, "no_service", False):
        return None
    address = getattr(args, "service", None) or default_service_address()
    service = FleetService(
        session.gs,
        address,
        info={"service": f"{PROG} {tool}", "version": package_version()},
        log=session.log.write,
    )
    service.open()
    session.log.write("service_start", address=format_address(service.address), tool=tool)
    return service


def served_ground_station(args: argparse.Namespace, tool: str) -> RemoteGroundStation | None:
    """A running service's ground station for ``tool`` (a console, a gateway) as its client,
    when one answers at ``--service`` (default :func:`default_service_address`) and
    ``--no-service`` is not given; else None. :class:`SessionError` if it answers but cannot
    be used."""
    if getattr(args, "no_service", False):
        return None
    address = getattr(args, "service", None) or default_service_address()
    if not service_running(address):
        return None
    try:
        return RemoteGroundStation(address, tool)
    except ServiceLost as exc:
        raise SessionError(str(exc)) from None


def load_key(options: SessionOptions, warn: Callable[[str], None] = warn) -> fp.FleetKey:
    """The fleet key the options name. :class:`SessionError`: none named (2), both
    ``--key`` and ``--insecure`` (2), a file that cannot be read or parsed (1)."""
    if options.key is not None and options.insecure:
        raise SessionError("--key and --insecure exclude each other", USAGE)
    if options.insecure:
        warn("--insecure: the published all-zero fleet key; anyone can command this fleet")
        return fp.FleetKey.insecure()
    if options.key is None:
        raise SessionError(
            "a fleet key is required: --key FILE (corequad-gs keygen), or --insecure for "
            "the published bench key",
            USAGE,
        )
    try:
        with open(options.key, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise SessionError(f"cannot read key file {options.key}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SessionError(f"key file {options.key}: not a text file") from None
    try:
        return fp.parse_key_file(text)
    except ValueError as exc:
        raise SessionError(f"{options.key}: {exc}") from None


def reserve_session_epoch(options: SessionOptions, warn: Callable[[str], None] = warn) -> int:
    """The next epoch, reserved in the options' state file; the clock's alone (with a
    warning) when that file cannot be used."""
    state = options.state
    if state is None:
        state = f"{options.key}.epoch" if options.key is not None else INSECURE_STATE_FILE
    try:
        return reserve_epoch(state, time.time())
    except (OSError, ValueError) as exc:
        warn(f"epoch state {state}: {exc}; using the clock alone")
        return choose_epoch(None, time.time())


class Session:
    """The key, epoch, fleet log, link and fleet of one tool's run (see the module's
    docstring); open on construction, :meth:`close` ends it (idempotent; also as a context
    manager).

    ``name`` is the tool, written into ``session_start``. ``silent_after``: seconds without
    a packet after which a drone counts as silent; ``telemetry_log_interval``: the fleet
    log keeps at most one TELEMETRY per drone per that many seconds (0: all).
    ``warn_events``: link losses, reboots and the relay's warnings go to ``warn`` as they
    happen (a tool without a screen of its own wants them; the console shows its own)."""

    def __init__(
        self,
        options: SessionOptions,
        name: str,
        *,
        silent_after: float = SILENT_AFTER_S,
        telemetry_log_interval: float = 0.0,
        warn_events: bool = True,
        warn: Callable[[str], None] = warn,
    ) -> None:
        self.options = options
        self.port = options.port
        self._warn = warn
        self._closed = False
        self.key = load_key(options, warn)
        try:
            self.log = FleetLog(options.log)
        except OSError as exc:
            why = exc.strerror or exc
            raise SessionError(f"cannot open fleet log {options.log}: {why}") from None
        self.epoch = reserve_session_epoch(options, warn)
        self.fleet = Fleet(
            self.key, epoch=self.epoch, firmware=firmware_version(), silent_after=silent_after
        )
        try:
            link = RelayLink(options.port, baudrate=options.baud)
        except ValueError as exc:
            self.log.close()
            raise SessionError(str(exc), USAGE) from None
        self.gs = GroundStation(
            link, self.fleet, self.log, telemetry_log_interval=telemetry_log_interval
        )
        if warn_events:
            self.gs.add_listener(self._tell)
        self.log.write(
            "session_start",
            cli=name,
            argv=sys.argv[1:],
            port=options.port,
            epoch=self.epoch,
            fleet_id=f"0x{self.key.fleet_id:08x}",
            insecure=self.key.is_insecure,
            version=package_version(),
        )
        try:
            self.gs.open()
        except LinkError as exc:
            self.close(FAILURE)
            raise SessionError(str(exc)) from None

    def _tell(self, event: FleetEvent | LinkEvent) -> None:
        if isinstance(event, LinkEvent):
            if event.kind in ("link_lost", "link_reconnect_failed"):
                self._warn(event.message)
            return
        if event.kind in ("drone_reboot", "drone_restart", "relay_boot") or (
            event.kind in ("relay_status", "relay_log") and event.level in ("warning", "error")
        ):
            self._warn(event.message)

    def close(self, code: int = 0) -> None:
        """Flush the link, write ``session_end`` with ``code`` and close the link and log."""
        if self._closed:
            return
        self._closed = True
        self.gs.flush()
        self.log.write("session_end", exit=code, rejects=dict(self.fleet.rejects))
        self.gs.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(0 if exc_type is None else 1)
