"""Links over loopback sockets: UDP datagrams (:class:`UdpLink`, ``udp://`` and
``udp-listen://``) and a TCP server for one client (:class:`TcpServerLink`, ``tcp-listen://``).
"""

from __future__ import annotations

import contextlib
import ipaddress
import select
import socket
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass

from sim_bridge.links.base import _OsLink, _StreamLink
from sim_bridge.links.spec import (
    _UDP_RECV,
    DEFAULT_BAUD,
    MAX_DATAGRAM,
    TX_BUFFER,
    LinkError,
    _check_baud,
    _check_max_bytes,
    _io_error,
    _netloc,
    _resolve,
    parse_spec,
)

__all__ = ["TcpServerLink", "UdpLink"]


class UdpLink(_OsLink):
    """A UART carried in UDP datagrams, each write one datagram (split above
    :data:`MAX_DATAGRAM` bytes); reads return the payloads of the datagrams that arrived, in
    order, as one byte stream.

    ``UdpLink(host, port, local_port=0)`` sends to ``host:port`` and receives on
    ``local_port`` (0: a free one), bound to the loopback address when ``host`` is a
    loopback address, else to all addresses. Datagrams from any sender are read.
    ``UdpLink(host, port, listen=True)`` binds ``host:port`` (port 0: a free one) and sends
    to whoever sent the datagram read last (``peer``); until one arrives, writes are dropped
    and counted. ``local_port`` is the port bound. The baud rate is only remembered.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        local_port: int = 0,
        listen: bool = False,
        baud: int = DEFAULT_BAUD,
        spec: str | None = None,
    ) -> None:
        _check_baud(baud)
        self._closed = True  # until the socket is bound
        if spec is None:  # validate the arguments as the spec they make
            spec = f"{'udp-listen' if listen else 'udp'}://{_netloc(host, port)}"
            if not listen:
                spec += f"?local={local_port}"
            parse_spec(spec)
        family, address = _resolve(host, port, spec)
        self.dropped = 0
        self.listen = listen
        self.peer: tuple | None = None if listen else address
        self._baud = baud
        self._rx = bytearray()
        if listen:
            bind = address
        else:
            loopback = ipaddress.ip_address(address[0].split("%")[0]).is_loopback
            any_address = "::" if family == socket.AF_INET6 else "0.0.0.0"
            bind = (address[0] if loopback else any_address, local_port)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind(bind)
        except OSError as exc:
            sock.close()
            error = LinkError(f"cannot open link {spec!r}: cannot bind {_netloc(*bind[:2])}: {exc}")
            error.errno = exc.errno
            raise error from exc
        self._sock = sock
        self.local_port: int = sock.getsockname()[1]
        local = _netloc(sock.getsockname()[0], self.local_port)
        if listen:
            self.name = f"udp-listen://{local}"
        else:
            self.name = f"udp://{_netloc(*address[:2])} (local {local})"
        self._closed = False

    def fileno(self) -> int:
        """The socket's file descriptor (for ``select``)."""
        return self._sock.fileno()

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        while len(self._rx) < max_bytes:
            try:
                payload, sender = self._sock.recvfrom(_UDP_RECV)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError:  # an ICMP error from an earlier datagram: not data
                continue
            except OSError as exc:
                raise _io_error(self.name, "read", exc) from exc
            self._rx += payload
            if self.listen:
                self.peer = sender
        out = bytes(self._rx[:max_bytes])
        del self._rx[:max_bytes]
        return out

    def write(self, data: bytes) -> None:
        self._check_open()
        data = bytes(data)
        if not data:
            return
        if self.peer is None:
            self.dropped += len(data)
            return
        for i in range(0, len(data), MAX_DATAGRAM):
            chunk = data[i : i + MAX_DATAGRAM]
            try:
                self._sock.sendto(chunk, self.peer)
            except (BlockingIOError, InterruptedError, ConnectionError):
                self.dropped += len(chunk)
            except OSError as exc:
                raise _io_error(self.name, "write", exc) from exc

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        self._baud = baud

    def _release(self) -> None:
        self._sock.close()

    def _details(self) -> list[str]:
        if self.listen:
            return [f"peer {_netloc(*self.peer[:2])}" if self.peer else "no peer yet"]
        return []


def _readable(sock: socket.socket) -> Callable[[], bool]:
    """A test without waiting of whether ``sock`` is readable (for a listening socket: a
    connection to accept), or in error (then the call on it raises at once)."""
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        return lambda: bool(poller.poll(0))
    return lambda: bool(select.select([sock], [], [sock], 0) != ([], [], []))


class TcpServerLink(_StreamLink):
    """A TCP server that is one end of a line, as Betaflight SITL's UART ports are: it holds
    one client at a time (a second connection is accepted and closed at once); the client
    reaches it with pyserial's ``socket://HOST:PORT``. Without a client, reads return
    nothing and writes are dropped (counted); a client that goes away makes room for the
    next. ``port`` 0 takes a free port (``.port`` tells which)."""

    def __init__(self, host: str, port: int, *, baud: int = DEFAULT_BAUD,
                 tx_buffer: int = TX_BUFFER) -> None:  # fmt: skip
        _check_baud(baud)
        family, address = _resolve(host, port, f"tcp-listen://{_netloc(host, port)}")
        self._closed = True
        try:
            server = socket.socket(family, socket.SOCK_STREAM)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind(address)
            server.listen(1)
            server.setblocking(False)
        except OSError as exc:
            raise LinkError(f"cannot listen on tcp-listen://{_netloc(host, port)}: {exc}") from exc
        self.host = host
        self.port = server.getsockname()[1]
        super().__init__(f"tcp-listen://{_netloc(host, self.port)}", tx_buffer)
        self._server = server
        self._pending_client = _readable(server)  # a connection waits in the backlog
        self._client: socket.socket | None = None
        self._client_ready: Callable[[], bool] | None = None  # _readable(self._client)
        self._baud = baud
        self.clients = 0  # connections served so far

    @property
    def connected(self) -> bool:
        self._accept()
        return self._client is not None

    def _accept(self) -> None:
        # polled every tick: asking first spares the common case accept()'s exception
        while self._pending_client():
            try:
                conn, _ = self._server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._client is None:
                conn.setblocking(False)
                self._client = conn
                self._client_ready = _readable(conn)
                self.clients += 1
            else:
                conn.close()

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None
            self._client_ready = None
            self._pending.clear()

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self._accept()
        if self._client is None:
            return b""
        self.pump()
        ready = self._client_ready
        if ready is not None and not ready():
            return b""  # what recv()'s BlockingIOError below returns, without raising it
        try:
            data = self._client.recv(max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._drop_client()
            return b""
        if not data:  # the client went away
            self._drop_client()
        return data

    def _send_some(self, data: bytes | bytearray) -> int:
        self._accept()
        if self._client is None:
            self.dropped += len(data)
            return len(data)
        try:
            return self._client.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop_client()
            return len(data)

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._baud = baud

    def _release(self) -> None:
        self._drop_client()
        self._server.close()

    def _details(self) -> list[str]:
        return [*super()._details(), "client connected" if self._client else "no client"]
