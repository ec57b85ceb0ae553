"""A running ``corequad-gs serve`` seen as the ground station a tool drives.

The gateway and the console were written against :class:`groundstation.link.GroundStation`:
its ``fleet`` of :class:`~groundstation.fleet.DroneState`, ``command()`` returning a handle
whose ``results`` fill in, ``step()``, ``clock()``, ``log``. :class:`RemoteGroundStation`
gives them the same, over the service's client protocol (:mod:`groundstation.service`), so
they run as clients beside ``send``, ``status`` and scripts while the service keeps the
link:

- the fleet is a mirror: the service forwards every TELEMETRY and HEARTBEAT it accepts
  (``subscribe`` with ``packets``) and its fleet table twice a second; each drone is a
  ``DroneState`` whose link quality is the service's;
- ``command(cmd, drones)`` sends the fleet protocol's code and arguments (the service
  retries, tracks and writes the log); the handle's ``results`` are filled from the
  service's ``result``;
- ``log.write(kind, **fields)`` goes to the service's fleet log (one log for every tool);
- ``problems()`` are the service's (a wrong key, garbage, a closed port), and a service that
  goes away is one more: the tool says so and stops (``lost``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import select
import socket
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

from groundstation.client import ServiceConnection, ServiceError, ServiceUnavailable
from groundstation.fleet import NO_ANSWER, NOT_SENT, DroneResult, DroneState, FleetEvent
from groundstation.service import format_address
from protocol import fleet as fp

__all__ = ["RemoteGroundStation", "RemoteHandle", "ServiceLost"]

CONNECT_TIMEOUT_S = 1.0  # then up to 2 s more for the service's hello
STATE_HZ = 2
_PAYLOADS = {"telemetry": fp.Telemetry, "heartbeat": fp.Heartbeat}


class ServiceLost(ConnectionError):
    """The service cannot be reached, or it closed the connection."""


class _MirrorDrone(DroneState):
    """A drone as the service reports it: the link quality is the service's figure."""

    __slots__ = ("quality",)

    def __init__(self, drone_id: int, now: float) -> None:
        super().__init__(drone_id, now)
        self.quality = 0

    def link_quality(self, now: float) -> int:
        return self.quality


class _MirrorFleet:
    """What a tool reads of the fleet: ``drones``, ``known()``, ``next_due()``, the key's
    fleet id, the epoch and the table; updated by :class:`RemoteGroundStation`."""

    def __init__(self, hello: dict[str, Any], clock: Callable[[], float]) -> None:
        self.drones: dict[int, _MirrorDrone] = {}
        self.key = SimpleNamespace(
            fleet_id=int(str(hello.get("fleet_id", "0x0")), 16),
            is_insecure=bool(hello.get("insecure")),
        )
        self.epoch = hello.get("epoch")
        self.rows: list[dict[str, Any]] = []
        self.rejects: dict[str, int] = {}
        self.relay: SimpleNamespace | None = None  # mac, channel, fw_major/minor/patch
        self.active: list[RemoteHandle] = []  # this client's commands not finished
        self._clock = clock

    def known(self) -> list[int]:
        return sorted(self.drones)

    def next_due(self, now: float | None = None) -> float:
        return (self._clock() if now is None else now) + 0.1

    def table(self, now: float | None = None) -> list[dict[str, Any]]:
        return [dict(row) for row in self.rows]

    def _drone(self, drone_id: int, now: float) -> _MirrorDrone:
        drone = self.drones.get(drone_id)
        if drone is None:
            drone = self.drones[drone_id] = _MirrorDrone(drone_id, now)
        return drone


class _RemoteLink:
    """The tool's side of the service connection, where a tool looks for its link."""

    def __init__(self, sock: socket.socket, hello: dict[str, Any], address: tuple[str, int]):
        self._sock = sock
        self.port = str(hello.get("port"))
        self.service = format_address(address)
        self.connected = bool(hello.get("link_up"))

    def fileno(self) -> int | None:
        try:
            return self._sock.fileno()
        except OSError:
            return None


class _RemoteLog:
    """``write(kind, **fields)`` as the service's fleet log line of this client."""

    def __init__(self, station: RemoteGroundStation) -> None:
        self._station = station
        self.path = f"the service's log ({station.link.service})"

    @property
    def closed(self) -> bool:
        return self._station.lost is not None

    def write(self, kind: str, **fields: Any) -> None:
        self._station._send("log", event=kind, fields=_jsonable(fields))


class RemoteHandle:
    """A command the service tracks. ``results[drone]`` is a :class:`DroneResult` once the
    service reported the command finished (all drones answered or the deadline passed);
    ``error`` names a refusal of the request itself."""

    def __init__(self, local_id: int, command: fp.Command, targets: list[int] | str) -> None:
        self.id = local_id  # this client's request id
        self._station: RemoteGroundStation | None = None
        self.service_id: int | None = None  # the service's handle, once it replied
        self.command = command
        self.requested = targets
        self.targets: list[int] = [] if targets == "all" else list(targets)
        self.results: dict[int, DroneResult] = {}
        self.error: str | None = None
        self.finished = False

    @property
    def name(self) -> str:
        return self.command.command_name

    @property
    def done(self) -> bool:
        return self.finished

    @property
    def ok(self) -> bool:
        return self.finished and bool(self.results) and all(r.ok for r in self.results.values())

    def pending(self) -> list[int]:
        return [] if self.finished else list(self.targets)

    def refused(self) -> list[int]:
        return [d for d, r in self.results.items() if r.refused]

    def unanswered(self) -> list[int]:
        return [d for d, r in self.results.items() if r.status == NO_ANSWER]

    def cancel(self, now: float | None = None) -> None:
        """Ask the service to stop retrying (once it named its handle)."""
        if self._station is not None and self.service_id is not None and not self.finished:
            self._station._send("cancel", handle=self.service_id)

    def _fail(self, why: str) -> None:
        self.error, self.finished = why, True
        for drone in self.targets:
            result = DroneResult(drone)
            result.status, result.reason = NOT_SENT, why
            self.results[drone] = result


class RemoteGroundStation:
    """The service at ``address`` as a ground station (module doc). ``name`` is the tool
    (its log lines say so). :class:`ServiceLost` if nothing answers there."""

    def __init__(
        self,
        address: tuple[str, int],
        name: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        connect_timeout: float = CONNECT_TIMEOUT_S,
    ) -> None:
        self.address = address
        self.name = name
        self.clock = clock
        try:
            conn = ServiceConnection(address, connect_timeout=connect_timeout)
        except (ServiceUnavailable, ServiceError, TimeoutError) as exc:
            raise ServiceLost(str(exc)) from None
        self.hello = hello = conn.hello
        self._sock, rest = conn.detach()
        self._buf = bytearray(rest)
        self._out = bytearray()
        self._ids = itertools.count(1)
        self._pending: dict[int, RemoteHandle] = {}
        self._listeners: list[Callable[[FleetEvent], None]] = []
        self._problems: list[str] = []
        self.lost: str | None = None  # why the service is gone
        self.state: dict[str, Any] = {}
        self._sock.setblocking(False)
        self.link = _RemoteLink(self._sock, hello, address)
        self.fleet = _MirrorFleet(hello, clock)
        self.log = _RemoteLog(self)
        self._send("subscribe", state_hz=STATE_HZ, events=True, packets=True)
        self._flush()

    # -- what the tools call ------------------------------------------------------------

    def add_listener(self, fn: Callable[[FleetEvent], None]) -> None:
        self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[FleetEvent], None]) -> None:
        self._listeners.remove(fn)

    def command(
        self, cmd: fp.Command, drones: list[int] | str | int, *, timeout: float | None = None
    ) -> RemoteHandle:
        """Ask the service to send ``cmd`` to ``drones`` ("all", an id or a list)."""
        targets: list[int] | str = [drones] if isinstance(drones, int) else drones
        if targets != "all":
            targets = sorted(int(d) for d in targets)
        rid = next(self._ids)
        handle = RemoteHandle(rid, cmd, targets)
        handle._station = self
        if self.lost is not None:
            handle._fail(f"service gone: {self.lost}")
            return handle
        self._pending[rid] = handle
        self.fleet.active.append(handle)
        fields: dict[str, Any] = {
            "fleet_command": {"command": cmd.command, "params": _json_params(cmd)},
            "drones": targets,
        }
        if timeout is not None:
            fields["timeout_s"] = timeout
        self._send("command", rid=rid, **fields)
        return handle

    def problems(self) -> list[str]:
        """The service's problems (as ``status`` names them), and its loss if it went away."""
        if self.lost is not None:
            return [f"the corequad-gs service at {self.link.service} is gone: {self.lost}"]
        return list(self._problems)

    def step(self, timeout: float = 0.0) -> int:
        """Read what the service sent (waiting up to ``timeout`` s) and apply it; returns
        the number of messages."""
        if self.lost is not None:
            return 0
        if timeout > 0:
            with contextlib.suppress(OSError, ValueError):
                select.select([self._sock], [], [], timeout)
        self._flush()
        count = 0
        while self.lost is None:
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._lose(f"connection failed: {exc}")
                break
            if not data:
                self._lose("it closed the connection")
                break
            self._buf += data
        while True:
            end = self._buf.find(b"\n")
            if end < 0:
                break
            line = bytes(self._buf[:end])
            del self._buf[: end + 1]
            with contextlib.suppress(json.JSONDecodeError):
                message = json.loads(line)
                if isinstance(message, dict):
                    self._apply(message)
                    count += 1
        return count

    def flush(self) -> None:
        self._flush()

    def close(self) -> None:
        self._flush()
        with contextlib.suppress(OSError):
            self._sock.close()
        if self.lost is None:
            self.lost = "closed by this tool"

    # -- the protocol ---------------------------------------------------------------------

    def _send(self, op: str, *, rid: int | None = None, **fields: Any) -> None:
        if self.lost is not None:
            return
        rid = next(self._ids) if rid is None else rid
        self._out += json.dumps({"id": rid, "op": op, **fields}, separators=(",", ":")).encode()
        self._out += b"\n"
        self._flush()

    def _flush(self) -> None:
        while self._out and self.lost is None:
            try:
                n = self._sock.send(self._out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._lose(f"connection failed: {exc}")
                return
            del self._out[:n]

    def _lose(self, why: str) -> None:
        self.lost = why
        self.link.connected = False
        for handle in self._pending.values():
            handle._fail(f"service gone: {why}")
        self._pending.clear()
        self.fleet.active.clear()
        self._tell(FleetEvent(self.clock(), "service_lost", level="error",
                              message=f"the corequad-gs service is gone: {why}"))  # fmt: skip

    def _tell(self, event: FleetEvent) -> None:
        for fn in list(self._listeners):
            fn(event)

    def _apply(self, message: dict[str, Any]) -> None:
        kind = message.get("type")
        now = self.clock()
        if kind == "packet":
            self._packet(message, now)
        elif kind == "state":
            self._state(message, now)
        elif kind == "event":
            self._event(message, now)
        elif kind in ("reply", "progress", "result"):
            self._answer(kind, message)
        elif kind == "bye":
            self._lose(f"it stopped ({message.get('reason', 'no reason given')})")

    def _packet(self, message: dict[str, Any], now: float) -> None:
        payload_type = _PAYLOADS.get(str(message.get("kind")))
        drone_id = message.get("drone")
        if payload_type is None or not isinstance(drone_id, int):
            return
        try:
            payload = payload_type(**message.get("fields", {}))
        except (TypeError, ValueError):
            return
        drone = self.fleet._drone(drone_id, now)
        drone.last_heard = now
        drone.packets += 1
        drone.silent = False
        drone.epoch = message.get("epoch")
        drone.rssi_dbm = message.get("rssi_dbm")
        mac = message.get("mac")
        drone.mac = bytes.fromhex(mac.replace(":", "")) if isinstance(mac, str) else None
        drone.quality = int(message.get("link_quality") or 0)
        drone.mode = payload.mode
        if isinstance(payload, fp.Telemetry):
            drone.telemetry, drone.telemetry_at = payload, now
        else:
            drone.heartbeat, drone.heartbeat_at = payload, now

    def _state(self, message: dict[str, Any], now: float) -> None:
        self.state = message
        self.fleet.rows = list(message.get("drones") or [])
        self.fleet.rejects = dict(message.get("rejects") or {})
        self._problems = [str(p) for p in message.get("problems") or []]
        link = message.get("link") or {}
        self.link.connected = bool(link.get("connected"))
        relay = message.get("relay")
        if isinstance(relay, dict):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                major, minor, patch = (int(x) for x in str(relay["firmware"]).split("."))
                self.fleet.relay = SimpleNamespace(
                    mac=bytes.fromhex(str(relay["mac"]).replace(":", "")),
                    channel=relay["channel"],
                    fw_major=major,
                    fw_minor=minor,
                    fw_patch=patch,
                )
        for row in self.fleet.rows:
            drone = self.fleet.drones.get(row.get("id"))
            if drone is not None and "silent" in row:
                drone.silent = bool(row["silent"])

    def _event(self, message: dict[str, Any], now: float) -> None:
        name = str(message.get("event"))
        drone_id = message.get("drone")
        drone = self.fleet.drones.get(drone_id) if isinstance(drone_id, int) else None
        if drone is not None and name == "drone_silent":
            drone.silent = True
        elif name in ("link_lost", "link_down"):
            self.link.connected = False
        elif name == "link_connected":
            self.link.connected = True
        data = {k: v for k, v in message.items()
                if k not in ("type", "event", "level", "drone", "message")}  # fmt: skip
        self._tell(
            FleetEvent(
                now,
                name,
                drone_id if isinstance(drone_id, int) else None,
                str(message.get("level", "info")),
                str(message.get("message", "")),
                data,
            )
        )

    def _answer(self, kind: str, message: dict[str, Any]) -> None:
        handle = self._pending.get(message.get("id"))  # type: ignore[arg-type]
        if handle is None:
            return
        if kind == "reply" and not message.get("ok"):
            handle._fail(str(message.get("error") or "refused by the service"))
            self._finish(handle)
            return
        if kind in ("reply", "progress"):
            if "handle" in message:
                handle.service_id = message["handle"]
            if isinstance(message.get("targets"), list):
                handle.targets = [int(d) for d in message["targets"]]
            return
        results = (message.get("command") or {}).get("results") or []
        for row in results:
            with contextlib.suppress(KeyError, TypeError, ValueError):
                result = DroneResult.from_dict(row)
                handle.results[result.drone] = result
        if not results and message.get("error"):
            handle.error = str(message["error"])
        handle.targets = sorted(set(handle.targets) | set(handle.results))
        handle.finished = True
        self._finish(handle)

    def _finish(self, handle: RemoteHandle) -> None:
        self._pending.pop(handle.id, None)
        with contextlib.suppress(ValueError):
            self.fleet.active.remove(handle)


def _jsonable(fields: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in fields.items():
        try:
            json.dumps(value)
        except (TypeError, ValueError):
            value = repr(value)
        out[key] = value
    return out


def _json_params(cmd: fp.Command) -> dict[str, Any]:
    """A command's arguments for the service's JSON (waypoints as lists)."""
    params: dict[str, Any] = dict(cmd.params)
    if "waypoints" in params:
        params["waypoints"] = [list(wp) for wp in params["waypoints"]]
    return params
