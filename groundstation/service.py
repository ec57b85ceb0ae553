"""``corequad-gs serve``: one process owns the relay's port, holds the link to the drones, and
serves every other tool (console, gateway, ``send``, ``status``, a script) as its client.

A USB serial port opens in one process only, and the drones fail safe 1.5 s after the last
fresh ground-station packet (``cmd.link_timeout_ms``): the link must outlive any one tool.
Like gpsd or mavlink-router, the service keeps it, and clients come and go. It runs the
:class:`groundstation.link.GroundStation` of a :class:`groundstation.session.Session` (key,
epoch, fleet log, link, fleet) in one loop that also waits on the clients' sockets.

The client protocol (docs/ground-service.md): JSON objects, one per line (UTF-8, ``\\n``), over
TCP on loopback (:data:`DEFAULT_ADDRESS`). The service greets each client with ``hello``; a
client sends requests with an ``id`` of its choosing and gets one ``reply`` per request:

- ``{"id": 1, "op": "command", "command": "takeoff", "drones": "all" | 2 | [1, 3],
  "args": {"alt_m": 3}, "timeout_s": 5, "arm": false}``: the reply carries the command's
  ``handle`` and ``targets``; a ``result`` message with the same ``id`` follows when every
  drone has answered (or the deadline passed). ``"all"`` is every drone the service knows;
  when it knows none yet it listens up to ``listen_s`` (1.2 s) first. ``"arm": true`` with
  ``takeoff`` arms the drones first and sends TAKEOFF to those that armed (what
  QGroundControl's take-off action does); the plain protocol refuses TAKEOFF on a disarmed
  drone with NOT_ARMED.
- ``{"id": 2, "op": "status"}``: the reply is the fleet's state (below).
- ``{"id": 3, "op": "subscribe", "state_hz": 2, "events": true, "packets": false}``: from
  then on ``state`` messages at ``state_hz`` and every fleet and link ``event``; with
  ``packets`` also a ``packet`` message for every TELEMETRY and HEARTBEAT accepted from a
  drone (its fields as the fleet protocol names them, the drone's MAC, RSSI, epoch and link
  quality then): what a client that mirrors the fleet needs (:mod:`groundstation.remote`,
  the gateway and console as clients). ``unsubscribe`` stops them.
- ``{"id": 4, "op": "cancel", "handle": 7}``: stop retrying a command.
- ``{"id": 5, "op": "command", "fleet_command": {"command": 3, "params": {...}}, ...}``: a
  command given as the fleet protocol's code and integer arguments instead of a name in SI
  units (a MAVLink gateway translates to those itself).
- ``{"id": 6, "op": "log", "event": "mavlink_command", "fields": {...}}``: a line in the
  service's fleet log, stamped with the client's name (one log for every tool).

The state: ``drones`` (the rows of :meth:`groundstation.fleet.Fleet.table`), ``link``
(port, connected, bytes and frames read, what the parser dropped, frames not sent),
``relay``, ``rejects``, ``problems`` (:func:`groundstation.diagnosis.problems`: a wrong key,
garbage on the line, … in one line each) and ``clients``.

Errors are replies with ``"ok": false`` and an ``error`` line; a line that is not JSON is
answered so and the connection stays. A client whose output backs up past
:data:`MAX_CLIENT_BACKLOG` bytes is dropped (logged), so one stuck reader cannot stall the link.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import json
import re
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from groundstation import commands
from groundstation.diagnosis import problems
from groundstation.fleet import BROADCAST_TO_ALL, CommandHandle, FleetEvent
from groundstation.link import GroundStation, LinkEvent
from groundstation.takeoff import ArmFirst
from protocol import fleet as fp

__all__ = [
    "DEFAULT_ADDRESS",
    "MAX_CLIENT_BACKLOG",
    "PROTOCOL_VERSION",
    "FleetService",
    "ServiceError",
    "format_address",
    "parse_address",
    "state_snapshot",
]

DEFAULT_ADDRESS = ("127.0.0.1", 5781)
PROTOCOL_VERSION = 1
MAX_CLIENT_BACKLOG = 4 << 20  # bytes queued for one client before it is dropped
MAX_REQUEST_LINE = 64 << 10
DEFAULT_LISTEN_S = 1.2  # "all" with no drone known yet: hear the fleet this long first
_ALLOWED_OPS = ("command", "status", "subscribe", "unsubscribe", "cancel", "log")
_PACKET_EVENTS = ("telemetry", "heartbeat")
_LOG_EVENT = re.compile(r"[a-z][a-z0-9_]{0,40}")


class ServiceError(Exception):
    """The service cannot start (its address is taken, not loopback, malformed)."""


def parse_address(text: str, *, allow_remote: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` or ``tcp://HOST:PORT`` (HOST an IP address or ``localhost``) as a
    (host, port) pair. Loopback only unless ``allow_remote``: whoever reaches the service
    commands the fleet, and it has no authentication of its own."""
    raw = text.strip()
    body = raw[len("tcp://") :] if raw.startswith("tcp://") else raw
    host, sep, port_text = body.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(f"service address: expected HOST:PORT, e.g. 127.0.0.1:5781, got {text!r}")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"service address: {host!r} is not an IP address") from None
    if not ip.is_loopback and not allow_remote:
        raise ValueError(
            f"service address: {host} is not a loopback address; the service has no "
            "authentication, so it listens on loopback only"
        )
    return host, int(port_text)


def format_address(address: tuple[str, int]) -> str:
    host, port = address
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def state_snapshot(gs: GroundStation, *, clients: int = 0) -> dict[str, Any]:
    """The fleet's state as the service reports it (module doc)."""
    fleet, link = gs.fleet, gs.link
    now = gs.clock()
    relay = fleet.relay
    return {
        "time": round(now, 3),
        "drones": fleet.table(now),
        "link": {
            "port": link.port,
            "connected": link.connected,
            "relay_ready": fleet.relay_ready,
            "connects": link.connects,
            "not_sent_frames": link.dropped_frames,
            "parser": link.parser.stats.as_dict(),
        },
        "relay": None
        if relay is None
        else {
            "mac": ":".join(f"{b:02x}" for b in relay.mac),
            "channel": relay.channel,
            "firmware": f"{relay.fw_major}.{relay.fw_minor}.{relay.fw_patch}",
            "rx_packets": relay.rx_packets,
            "tx_packets": relay.tx_packets,
            "tx_failures": relay.tx_failures,
            "serial_errors": relay.serial_errors,
        },
        "rejects": {r: n for r, n in fleet.rejects.items() if n},
        "foreign_fleets": {f"0x{k:08x}": n for k, n in fleet.foreign_fleets.items()},
        "problems": problems(fleet, link),
        "fleet_id": f"0x{fleet.key.fleet_id:08x}",
        "insecure": fleet.key.is_insecure,
        "epoch": fleet.epoch,
        "clients": clients,
    }


@dataclass
class _Pending:
    """A command request waiting for its drones, or (``arm`` first) for its ARM."""

    request_id: Any
    name: str
    cmd: fp.Command
    drones: Any
    timeout: float | None
    arm_first: bool = False  # takeoff: arm the disarmed drones first
    listen_until: float = 0.0  # "all" with no drone known: hear the fleet until then
    arming: ArmFirst | None = None  # arm_first, once started
    handle: CommandHandle | None = None

    @property
    def arm_handle(self) -> CommandHandle | None:
        return None if self.arming is None else self.arming.arm


class _Client:
    __slots__ = (
        "address",
        "events",
        "inbuf",
        "name",
        "outbuf",
        "packets",
        "pending",
        "sock",
        "state_at",
        "state_period",
    )

    def __init__(self, sock: socket.socket, address: Any, name: str) -> None:
        self.sock = sock
        self.address = address
        self.name = name
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.events = False
        self.packets = False
        self.state_period: float | None = None
        self.state_at = 0.0
        self.pending: list[_Pending] = []


class FleetService:
    """The service loop around one :class:`GroundStation` (see the module doc).

    ``open()`` binds ``address``; ``step(timeout)`` waits up to ``timeout`` seconds for the
    link, the clients or the fleet's next deadline and handles all of them; ``run(stop)``
    steps until ``stop()`` is true; ``close(reason)`` says goodbye to every client. The
    GroundStation (its link, fleet and log) stays the caller's to close. ``info`` goes into
    every ``hello``; ``log(kind, **fields)`` gets the service's own log lines (client
    connects, drops, bad requests)."""

    def __init__(
        self,
        gs: GroundStation,
        address: tuple[str, int] = DEFAULT_ADDRESS,
        *,
        info: dict[str, Any] | None = None,
        log: Callable[..., None] | None = None,
        listen_s: float = DEFAULT_LISTEN_S,
    ) -> None:
        self.gs = gs
        self.address = address
        self.info = dict(info or {})
        self.listen_s = listen_s
        self._log = log
        self._server: socket.socket | None = None
        self._clients: dict[int, _Client] = {}
        self._names = 0
        self.served = 0  # clients accepted so far
        gs.add_listener(self._on_event)

    # -- life cycle ---------------------------------------------------------------------

    def open(self) -> None:
        """Bind and listen (:class:`ServiceError` if the address is taken or unusable)."""
        host, port = self.address
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        server = socket.socket(family, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((host, port))
        except OSError as exc:
            server.close()
            if exc.errno == errno.EADDRINUSE:
                raise ServiceError(
                    f"{format_address(self.address)} is in use: is another corequad-gs serve "
                    "running? (its clients reach it there)"
                ) from None
            raise ServiceError(f"cannot listen on {format_address(self.address)}: {exc}") from None
        server.listen(16)
        server.setblocking(False)
        self._server = server
        self.address = server.getsockname()[:2]

    @property
    def clients(self) -> int:
        return len(self._clients)

    def close(self, reason: str = "service stopped") -> None:
        """Tell every client ``bye`` with ``reason``, then close their sockets and ours."""
        for client in list(self._clients.values()):
            self._send(client, {"type": "bye", "reason": reason})
            self._flush(client)
            self._drop(client, None)
        if self._server is not None:
            self._server.close()
            self._server = None
        with contextlib.suppress(ValueError):
            self.gs.remove_listener(self._on_event)

    def __enter__(self) -> FleetService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the loop -----------------------------------------------------------------------

    def step(self, timeout: float = 0.0) -> None:
        """Wait up to ``timeout`` s (less when the fleet has something due) for the link or a
        client; then read the link, run the fleet, and :meth:`pump` the clients."""
        gs = self.gs
        now = gs.clock()
        wait = max(0.0, min(timeout, gs.fleet.next_due(now) - now, self._next_state_due(now)))
        readers: list[Any] = self.sockets()
        writers = [c.sock for c in self._clients.values() if c.outbuf]
        link_fd = gs.link.fileno()
        if link_fd is not None:
            readers.append(link_fd)
        elif gs.link.connected:
            wait = min(wait, 0.005)  # a port without a descriptor (loop://) is polled
        try:
            select.select(readers, writers, [], wait)
        except (OSError, ValueError):
            time.sleep(min(wait, 0.005))
        gs.step(0.0)
        self.pump()

    def sockets(self) -> list[socket.socket]:
        """What a loop that embeds the service (the console, the gateway) waits on besides
        its own descriptors, before it calls :meth:`pump`."""
        socks = [c.sock for c in self._clients.values()]
        if self._server is not None:
            socks.append(self._server)
        return socks

    def pump(self) -> None:
        """Accept clients, read and answer their requests, advance their commands, send their
        state and events; never blocks. The ground station is stepped by the caller."""
        try:
            readable, _, _ = select.select(self.sockets(), [], [], 0)
        except (OSError, ValueError):
            readable = []
        if self._server is not None and self._server in readable:
            self._accept()
        for client in list(self._clients.values()):
            if client.sock in readable:
                self._read(client)
        now = self.gs.clock()
        for client in list(self._clients.values()):
            self._advance(client, now)
            if client.state_period is not None and now >= client.state_at:
                client.state_at = max(client.state_at + client.state_period, now)
                self._send(client, {"type": "state", **self.snapshot()})
            self._flush(client)

    def run(self, stop: Callable[[], bool], *, max_step_s: float = 0.05) -> None:
        """Step until ``stop()`` is true."""
        while not stop():
            self.step(max_step_s)

    def snapshot(self) -> dict[str, Any]:
        return state_snapshot(self.gs, clients=len(self._clients))

    def _next_state_due(self, now: float) -> float:
        due = [c.state_at - now for c in self._clients.values() if c.state_period is not None]
        return min(due, default=1.0)

    # -- clients ------------------------------------------------------------------------

    def _accept(self) -> None:
        assert self._server is not None
        while True:
            try:
                sock, address = self._server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # out of descriptors: keep serving who is here
                self._note("client_refused", error=str(exc))
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._names += 1
            self.served += 1
            client = _Client(sock, address, f"client {self._names}")
            self._clients[sock.fileno()] = client
            self._note("client_connected", client=client.name, peer=format_address(address[:2]))
            fleet = self.gs.fleet
            self._send(
                client,
                {
                    "type": "hello",
                    "protocol": PROTOCOL_VERSION,
                    "port": self.gs.link.port,
                    "fleet_id": f"0x{fleet.key.fleet_id:08x}",
                    "insecure": fleet.key.is_insecure,
                    "epoch": fleet.epoch,
                    "link_up": self.gs.link.connected,
                    **self.info,
                },
            )

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(client, f"read failed: {exc}")
            return
        if not data:
            self._drop(client, None)
            return
        client.inbuf += data
        while True:
            end = client.inbuf.find(b"\n")
            if end < 0:
                if len(client.inbuf) > MAX_REQUEST_LINE:
                    self._drop(client, f"a request line longer than {MAX_REQUEST_LINE} bytes")
                return
            line = bytes(client.inbuf[:end]).strip()
            del client.inbuf[: end + 1]
            if line:
                self._request(client, line)
            if client.sock.fileno() not in self._clients:
                return

    def _drop(self, client: _Client, why: str | None) -> None:
        self._clients.pop(client.sock.fileno(), None)
        with contextlib.suppress(OSError):
            client.sock.close()
        self._note(
            "client_disconnected" if why is None else "client_dropped",
            client=client.name,
            **({} if why is None else {"reason": why}),
        )

    def _send(self, client: _Client, message: dict[str, Any]) -> None:
        client.outbuf += json.dumps(message, separators=(",", ":")).encode() + b"\n"
        if len(client.outbuf) > MAX_CLIENT_BACKLOG:
            self._drop(client, f"it read too slowly ({len(client.outbuf)} bytes backed up)")

    def _flush(self, client: _Client) -> None:
        if not client.outbuf or client.sock.fileno() not in self._clients:
            return
        try:
            n = client.sock.send(client.outbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(client, f"write failed: {exc}")
            return
        del client.outbuf[:n]

    def _note(self, kind: str, **fields: Any) -> None:
        if self._log is not None:
            self._log(kind, **fields)

    def _on_event(self, event: FleetEvent | LinkEvent) -> None:
        if isinstance(event, LinkEvent):
            message = {
                "type": "event",
                "event": event.kind,
                "message": event.message,
                "level": "warning" if event.kind != "link_connected" else "info",
            }
        else:
            if event.kind in _PACKET_EVENTS and event.drone is not None:
                self._forward_packet(event)
            if event.level == "debug":
                return  # telemetry, heartbeats, attempts: the state messages carry them
            message = {"type": "event", **event.as_dict()}
        for client in list(self._clients.values()):
            if client.events:
                self._send(client, message)

    def _forward_packet(self, event: FleetEvent) -> None:
        readers = [c for c in self._clients.values() if c.packets]
        if not readers:
            return
        drone = self.gs.fleet.drones.get(event.drone)  # type: ignore[arg-type]
        if drone is None:
            return
        fields = {k: v for k, v in event.data.items() if k != "seq"}
        message = {
            "type": "packet",
            "kind": event.kind,
            "drone": event.drone,
            "time": round(event.time, 4),
            "fields": fields,
            "mac": None if drone.mac is None else drone.mac.hex(":"),
            "rssi_dbm": drone.rssi_dbm,
            "epoch": drone.epoch,
            "link_quality": drone.link_quality(event.time),
        }
        for client in readers:
            self._send(client, message)

    # -- requests -----------------------------------------------------------------------

    def _request(self, client: _Client, line: bytes) -> None:
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self._send(
                client,
                {"type": "reply", "id": None, "ok": False, "error": f"not a JSON line: {exc}"},
            )
            return
        if not isinstance(request, dict):
            self._send(
                client,
                {"type": "reply", "id": None, "ok": False, "error": "a request is a JSON object"},
            )
            return
        rid = request.get("id")
        op = request.get("op")
        try:
            if op == "command":
                reply = self._command(client, rid, request)
            elif op == "status":
                reply = self.snapshot()
            elif op == "subscribe":
                reply = self._subscribe(client, request)
            elif op == "unsubscribe":
                client.events, client.packets, client.state_period = False, False, None
                reply = {}
            elif op == "log":
                reply = self._client_log(client, request)
            elif op == "cancel":
                reply = self._cancel(client, request)
            else:
                raise ValueError(f"op: expected one of {', '.join(_ALLOWED_OPS)}, got {op!r}")
        except ValueError as exc:
            self._note("bad_request", client=client.name, op=op, error=str(exc))
            self._send(client, {"type": "reply", "id": rid, "ok": False, "error": str(exc)})
            return
        if reply is not None:
            self._send(client, {"type": "reply", "id": rid, "ok": True, **reply})

    def _subscribe(self, client: _Client, request: dict[str, Any]) -> dict[str, Any]:
        hz = request.get("state_hz", 2)
        if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not 0 <= hz <= 50:
            raise ValueError(f"state_hz: expected 0..50, got {hz!r}")
        client.events = bool(request.get("events", True))
        client.packets = bool(request.get("packets", False))
        client.state_period = 1.0 / hz if hz else None
        client.state_at = self.gs.clock()
        return {"state_hz": hz, "events": client.events, "packets": client.packets}

    def _client_log(self, client: _Client, request: dict[str, Any]) -> dict[str, Any]:
        event = request.get("event")
        if not isinstance(event, str) or not _LOG_EVENT.fullmatch(event):
            raise ValueError(f"event: expected a lower-case name, got {event!r}")
        fields = request.get("fields") or {}
        if not isinstance(fields, dict) or any(k in ("event", "client", "t") for k in fields):
            raise ValueError("fields: expected an object without event, client or t")
        self._note(event, client=client.name, **fields)
        return {}

    def _cancel(self, client: _Client, request: dict[str, Any]) -> dict[str, Any]:
        handle_id = request.get("handle")
        for pending in client.pending:
            for handle in (pending.arm_handle, pending.handle):
                if handle is not None and handle.id == handle_id:
                    handle.cancel(self.gs.clock())
                    return {"handle": handle_id}
        raise ValueError(f"handle: no command {handle_id!r} of this client is running")

    def _command(self, client: _Client, rid: Any, request: dict[str, Any]) -> dict[str, Any]:
        name = request.get("command")
        raw = request.get("fleet_command")
        if raw is not None:
            cmd = _fleet_command(raw)
            name = cmd.command_name
        else:
            args = request.get("args") or {}
            if not isinstance(args, dict):
                raise ValueError("args: expected an object")
            cmd = commands.build(str(name), **args)
        drones = _parse_drones(request.get("drones", "all"))
        timeout = request.get("timeout_s")
        if timeout is not None and (
            isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or timeout <= 0
        ):
            raise ValueError(f"timeout_s: expected a positive number, got {timeout!r}")
        arm = bool(request.get("arm", False))
        if arm and name != "takeoff":
            raise ValueError("arm: only with takeoff")
        pending = _Pending(rid, str(name), cmd, drones, timeout, arm_first=arm)
        fleet, now = self.gs.fleet, self.gs.clock()
        if drones == "all" and not fleet.drones and cmd.command not in BROADCAST_TO_ALL:
            listen = request.get("listen_s", self.listen_s)
            pending.listen_until = now + float(listen)
            client.pending.append(pending)
            return {"waiting": f"no drone heard yet: listening {float(listen):g} s"}
        self._start(pending)
        client.pending.append(pending)
        return _started(pending)

    def _start(self, pending: _Pending) -> None:
        if pending.arm_first:
            pending.arming = ArmFirst(self.gs, pending.cmd, pending.drones, pending.timeout)
            pending.handle = pending.arming.handle
            return
        pending.handle = self.gs.command(pending.cmd, pending.drones, timeout=pending.timeout)

    def _advance(self, client: _Client, now: float) -> None:
        for pending in list(client.pending):
            if pending.handle is None and pending.arm_handle is None:  # listening for drones
                if not self.gs.fleet.drones and now < pending.listen_until:
                    continue
                if not self.gs.fleet.drones:
                    client.pending.remove(pending)
                    self._send(
                        client,
                        {
                            "type": "result",
                            "id": pending.request_id,
                            "ok": False,
                            "command": {"command": pending.name, "results": []},
                            "error": "no drones heard",
                        },
                    )
                    continue
                self._start(pending)
                self._send(
                    client, {"type": "progress", "id": pending.request_id, **_started(pending)}
                )
                continue
            arming = pending.arming
            if pending.handle is None and arming is not None:  # arming first
                if not arming.step():
                    continue
                pending.handle = arming.handle
                if pending.handle is not None:
                    self._send(
                        client,
                        {
                            "type": "progress",
                            "id": pending.request_id,
                            "handle": pending.handle.id,
                            "armed": arming.armed,
                            "targets": pending.handle.targets,
                        },
                    )
                    continue
            handle = pending.handle
            if handle is not None and not handle.done:
                continue
            client.pending.remove(pending)
            result = handle.as_dict() if handle is not None else {"command": pending.name}
            arm_failed = [] if arming is None else arming.arm_failed
            results = list(result.get("results", []))
            results += [{**r.as_dict(), "stage": "arm"} for r in arm_failed]
            result["results"] = sorted(results, key=lambda r: r["drone"])
            ok = bool(results) and all(r["ok"] for r in results)
            self._send(
                client, {"type": "result", "id": pending.request_id, "ok": ok, "command": result}
            )


def _started(pending: _Pending) -> dict[str, Any]:
    handle = pending.handle or pending.arm_handle
    assert handle is not None
    out: dict[str, Any] = {"handle": handle.id, "targets": handle.targets}
    if pending.arm_handle is not None and pending.handle is None:
        out["arming"] = True
    return out


def _fleet_command(raw: Any) -> fp.Command:
    """``{"command": CODE, "params": {NAME: INT}}`` as a :class:`protocol.fleet.Command`
    (MISSION_UPLOAD's ``waypoints``: a list of [north_mm, east_mm, down_mm])."""
    if not isinstance(raw, dict):
        raise ValueError("fleet_command: expected an object")
    code, params = raw.get("command"), raw.get("params") or {}

    def integer(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    def waypoints(v: Any) -> bool:
        return isinstance(v, list) and all(
            isinstance(wp, list) and all(integer(c) for c in wp) for wp in v
        )

    if not isinstance(params, dict) or not all(
        integer(v) or (k == "waypoints" and waypoints(v)) for k, v in params.items()
    ):
        raise ValueError("fleet_command: params must map names to integers")
    if isinstance(code, bool) or not isinstance(code, int):
        raise ValueError(f"fleet_command: command must be a code, got {code!r}")
    return fp.Command(code, **params)


def _parse_drones(value: Any) -> Any:
    if value == "all":
        return "all"
    if isinstance(value, bool):
        raise ValueError(f"drones: expected 'all', an id or a list of ids, got {value!r}")
    ids = [value] if isinstance(value, int) else value
    if not isinstance(ids, list) or not ids:
        raise ValueError(f"drones: expected 'all', an id or a list of ids, got {value!r}")
    for d in ids:
        if isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= 254:
            raise ValueError(f"drones: a drone id is 1..254, got {d!r}")
    return sorted(set(ids))
