"""Clients of ``corequad-gs serve`` (:mod:`groundstation.service`): the tools and scripts that
command the fleet while the service holds the link.

For a script or a test, :class:`FleetClient` (asyncio)::

    async with await FleetClient.connect() as fleet:
        await fleet.arm("all")
        result = await fleet.takeoff(2, alt=3)      # waits for drone 2's ACK
        print(result.ok, result.describe())
        async for state in fleet.states(hz=2):       # the fleet table, twice a second
            ...

For a command line, :class:`ServiceConnection` does the same with blocking calls. Both
raise :class:`ServiceUnavailable` when no service answers at the address.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import socket
import time
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass
from typing import Any

from groundstation.service import DEFAULT_ADDRESS, format_address

__all__ = [
    "CommandResult",
    "FleetClient",
    "ServiceConnection",
    "ServiceError",
    "ServiceUnavailable",
]

CONNECT_TIMEOUT_S = 0.5


class ServiceUnavailable(ConnectionError):
    """Nothing answers at the service's address (no ``corequad-gs serve`` running)."""


class ServiceError(RuntimeError):
    """The service refused a request (the message is its error line) or went away."""


@dataclass(frozen=True)
class CommandResult:
    """A command's outcome through the service: ``ok`` (every drone ACCEPTED or
    ALREADY_IN_MODE), ``results`` (per drone: status, result, attempts, rtt_s…), ``command``
    (the tracker's record) and ``error`` (no drone heard, …)."""

    ok: bool
    command: dict[str, Any]
    error: str | None = None

    @classmethod
    def from_message(cls, message: dict[str, Any]) -> CommandResult:
        """From the service's ``result`` message."""
        return cls(bool(message.get("ok")), message.get("command") or {}, message.get("error"))

    @property
    def results(self) -> list[dict[str, Any]]:
        return list(self.command.get("results", []))

    def by_drone(self) -> dict[int, dict[str, Any]]:
        return {r["drone"]: r for r in self.results}

    def describe(self) -> str:
        if self.error:
            return self.error
        return "; ".join(f"drone {r['drone']}: {describe_result(r)}" for r in self.results)


def describe_result(r: dict[str, Any]) -> str:
    """One drone's result as ``send`` prints it (the service's ``text``, from
    ``DroneResult.describe``; an ARM that failed before a take-off says so)."""
    text = r.get("text") or str(r.get("status"))
    return f"{text} (while arming)" if r.get("stage") == "arm" else text


def _request(op: str, rid: int, **fields: Any) -> bytes:
    return json.dumps({"id": rid, "op": op, **fields}, separators=(",", ":")).encode() + b"\n"


def _command_request(
    name: str, drones: Any, args: dict[str, Any], timeout: float | None, arm: bool
) -> dict[str, Any]:
    if isinstance(drones, Iterable) and not isinstance(drones, str):
        drones = list(drones)
    fields: dict[str, Any] = {"command": name, "drones": drones, "args": args}
    if timeout is not None:
        fields["timeout_s"] = timeout
    if arm:
        fields["arm"] = True
    return fields


class ServiceConnection:
    """A blocking connection to the service (for ``send``, ``status`` and simple scripts).

    ``hello`` is the service's greeting (its port, fleet id, epoch…)."""

    def __init__(
        self,
        address: tuple[str, int] = DEFAULT_ADDRESS,
        *,
        connect_timeout: float = CONNECT_TIMEOUT_S,
    ) -> None:
        self.address = address
        try:
            self._sock = socket.create_connection(address, timeout=connect_timeout)
        except OSError as exc:
            raise ServiceUnavailable(
                f"no corequad-gs service at {format_address(address)} ({exc.strerror or exc})"
            ) from None
        self._buf = bytearray()
        self._ids = itertools.count(1)
        self._backlog: list[dict[str, Any]] = []
        hello = self._next(connect_timeout + 2.0)
        if hello.get("type") != "hello":
            self.close()
            raise ServiceUnavailable(
                f"{format_address(address)} does not speak the corequad-gs service protocol"
            )
        self.hello = hello

    def _next(self, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            end = self._buf.find(b"\n")
            if end >= 0:
                line = bytes(self._buf[:end])
                del self._buf[: end + 1]
                try:
                    message = json.loads(line)
                except json.JSONDecodeError:
                    raise ServiceError(
                        f"the service sent a line that is not JSON: {line[:80]!r}"
                    ) from None
                return message
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no message from the service in {timeout:g} s")
            self._sock.settimeout(left)
            try:
                data = self._sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as exc:
                raise ServiceError(f"the service connection failed: {exc}") from None
            if not data:
                raise ServiceError("the service closed the connection")
            self._buf += data

    def _wait(self, rid: int, types: tuple[str, ...], timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            message = self._next(max(0.0, deadline - time.monotonic()))
            if message.get("type") == "bye":
                raise ServiceError(f"the service stopped: {message.get('reason')}")
            if message.get("id") == rid and message.get("type") in types:
                return message
            self._backlog.append(message)

    def request(self, op: str, timeout: float = 5.0, **fields: Any) -> dict[str, Any]:
        """Send one request and return its reply (:class:`ServiceError` if refused)."""
        rid = next(self._ids)
        self._sock.sendall(_request(op, rid, **fields))
        reply = self._wait(rid, ("reply",), timeout)
        if not reply.get("ok"):
            raise ServiceError(reply.get("error") or f"{op} refused")
        return reply

    def command(
        self,
        name: str,
        drones: Any = "all",
        *,
        timeout: float | None = None,
        arm: bool = False,
        **args: Any,
    ) -> CommandResult:
        """Send a command through the service and wait for every drone's answer."""
        rid = next(self._ids)
        fields = _command_request(name, drones, args, timeout, arm)
        self._sock.sendall(_request("command", rid, **fields))
        reply = self._wait(rid, ("reply",), 5.0)
        if not reply.get("ok"):
            raise ServiceError(reply.get("error") or "command refused")
        budget = 2 * (timeout or 5.0) + 5.0  # ARM first, then the command, then slack
        result = self._wait(rid, ("result",), budget)
        return CommandResult.from_message(result)

    def status(self) -> dict[str, Any]:
        """The fleet's state now (``groundstation.service.state_snapshot``)."""
        reply = self.request("status")
        return {k: v for k, v in reply.items() if k not in ("type", "id", "ok")}

    def detach(self) -> tuple[socket.socket, bytes]:
        """Hand over the socket and what was read past the last message (a client that runs
        its own loop on it, ``groundstation.remote``); this connection is done with it."""
        sock, rest = self._sock, bytes(self._buf)
        self._buf.clear()
        return sock, rest

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()

    def __enter__(self) -> ServiceConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FleetClient:
    """An asyncio client of the service (module doc). Make one with :meth:`connect`.

    The command methods take ``drones`` as ``"all"``, an id or ids, and return a
    :class:`CommandResult` when every drone has answered (or its deadline passed)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._reader = reader
        self._writer = writer
        self._ids = itertools.count(1)
        self._waiters: dict[tuple[int, str], asyncio.Future[dict[str, Any]]] = {}
        self._streams: list[asyncio.Queue[dict[str, Any] | None]] = []
        self.hello: dict[str, Any] = {}
        self._task: asyncio.Task[None] | None = None
        self._closed_why: str | None = None

    @classmethod
    async def connect(
        cls, address: tuple[str, int] = DEFAULT_ADDRESS, *, timeout: float = CONNECT_TIMEOUT_S
    ) -> FleetClient:
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(*address), timeout)
        except (OSError, asyncio.TimeoutError) as exc:
            why = getattr(exc, "strerror", None) or exc.__class__.__name__
            raise ServiceUnavailable(
                f"no corequad-gs service at {format_address(address)} ({why})"
            ) from None
        client = cls(reader, writer)
        line = await asyncio.wait_for(reader.readline(), timeout + 2.0)
        hello = json.loads(line) if line else {}
        if hello.get("type") != "hello":
            writer.close()
            raise ServiceUnavailable(
                f"{format_address(address)} does not speak the corequad-gs service protocol"
            )
        client.hello = hello
        client._task = asyncio.get_running_loop().create_task(client._pump())
        return client

    async def _pump(self) -> None:
        why = "the service closed the connection"
        try:
            while True:
                line = await self._reader.readline()
                if not line:
                    break
                message = json.loads(line)
                kind = message.get("type")
                if kind == "bye":
                    why = f"the service stopped: {message.get('reason')}"
                    break
                if kind in ("state", "event"):
                    for queue in self._streams:
                        queue.put_nowait(message)
                    continue
                waiter = self._waiters.pop((message.get("id"), kind), None)
                if waiter is not None and not waiter.done():
                    waiter.set_result(message)
        except (OSError, json.JSONDecodeError) as exc:
            why = f"the service connection failed: {exc}"
        self._closed_why = why
        for waiter in self._waiters.values():
            if not waiter.done():
                waiter.set_exception(ServiceError(why))
        for queue in self._streams:
            queue.put_nowait(None)

    def _expect(self, rid: int, kind: str) -> asyncio.Future[dict[str, Any]]:
        if self._closed_why is not None:
            raise ServiceError(self._closed_why)
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiters[(rid, kind)] = future
        return future

    async def _send(self, op: str, rid: int, **fields: Any) -> None:
        self._writer.write(_request(op, rid, **fields))
        await self._writer.drain()

    async def request(self, op: str, **fields: Any) -> dict[str, Any]:
        rid = next(self._ids)
        reply = self._expect(rid, "reply")
        await self._send(op, rid, **fields)
        message = await reply
        if not message.get("ok"):
            raise ServiceError(message.get("error") or f"{op} refused")
        return message

    async def command(
        self,
        name: str,
        drones: Any = "all",
        *,
        timeout: float | None = None,
        arm: bool = False,
        **args: Any,
    ) -> CommandResult:
        """Any command by name (``groundstation.commands``), e.g. ``command("goto", 1,
        north_m=5, east_m=0, down_m=-3)``."""
        rid = next(self._ids)
        reply, result = self._expect(rid, "reply"), self._expect(rid, "result")
        await self._send("command", rid, **_command_request(name, drones, args, timeout, arm))
        message = await reply
        if not message.get("ok"):
            self._waiters.pop((rid, "result"), None)
            raise ServiceError(message.get("error") or "command refused")
        done = await result
        return CommandResult.from_message(done)

    async def arm(self, drones: Any = "all", **kw: Any) -> CommandResult:
        return await self.command("arm", drones, **kw)

    async def disarm(self, drones: Any = "all", **kw: Any) -> CommandResult:
        return await self.command("disarm", drones, **kw)

    async def takeoff(
        self, drones: Any = "all", *, alt: float | None = None, arm: bool = False, **kw: Any
    ) -> CommandResult:
        """Climb to ``alt`` metres above home; ``arm=True`` arms disarmed drones first."""
        return await self.command("takeoff", drones, alt_m=alt, arm=arm, **kw)

    async def land(self, drones: Any = "all", **kw: Any) -> CommandResult:
        return await self.command("land", drones, **kw)

    async def abort(self, drones: Any = "all", **kw: Any) -> CommandResult:
        return await self.command("abort", drones, **kw)

    async def goto(
        self, drones: Any, north: float, east: float, down: float, **kw: Any
    ) -> CommandResult:
        return await self.command("goto", drones, north_m=north, east_m=east, down_m=down, **kw)

    async def mission(
        self,
        drones: Any,
        waypoints: Any,
        *,
        speed: float | None = None,
        land: bool = False,
        **kw: Any,
    ) -> CommandResult:
        """Store ``waypoints`` ([north, east, down] metres of each drone's home frame, up to
        ``protocol.fleet.MISSION_MAX_ITEMS``; none clears) on the drones; ``land``: land at
        the last one (else hold). :meth:`start_mission` flies it."""
        wps = [list(wp) for wp in waypoints]
        return await self.command("mission", drones, waypoints=wps, speed_m_s=speed, land=land,
                                  **kw)  # fmt: skip

    async def start_mission(
        self, drones: Any, first: int | None = None, **kw: Any
    ) -> CommandResult:
        """Fly the stored mission from waypoint ``first`` (0-based; None: resume where it
        stopped). The drones must be flying."""
        return await self.command("start", drones, first=first, **kw)

    async def status(self) -> dict[str, Any]:
        reply = await self.request("status")
        return {k: v for k, v in reply.items() if k not in ("type", "id", "ok")}

    async def states(self, hz: float = 2.0, *, events: bool = False) -> AsyncIterator[dict]:
        """The fleet's state ``hz`` times a second (and, with ``events``, every event as it
        comes: messages with ``type`` "state" or "event") until the connection ends."""
        queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue()
        self._streams.append(queue)
        try:
            await self.request("subscribe", state_hz=hz, events=events)
            while True:
                message = await queue.get()
                if message is None:
                    return
                yield message
        finally:
            self._streams.remove(queue)

    async def close(self) -> None:
        self._writer.close()
        with contextlib.suppress(OSError, ConnectionError):
            await self._writer.wait_closed()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    async def __aenter__(self) -> FleetClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
