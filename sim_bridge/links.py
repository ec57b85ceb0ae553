"""Where a UART goes: one spec string names the other end, for every CLI of the simulator.

The accepted forms are listed in :data:`SPEC_HELP` (for a CLI's ``--help``);
:func:`open_link` opens one and returns a :class:`Link`. Every link is a
``firmware_ref.hal.Uart`` (non-blocking ``read``, ``write`` that returns at once, ``baudrate``,
``set_baudrate``) and also has ``close()``, a context manager, ``name`` and ``describe()`` for
messages, and ``dropped``: bytes that were written but never left.

Behaviour shared by the OS-backed links (a pyserial port, a pty, UDP):

- **Writes never block.** Bytes the OS does not take at once wait in the link's transmit
  buffer (``tx_buffer`` bytes, like the UART driver's ring buffer on the ESP32) and go out on
  the next ``read``, ``write`` or :meth:`Link.pump`. Bytes that do not fit that buffer are
  dropped and counted in ``dropped``, as a full UART transmit buffer drops them: no write
  raises because the other end is slow. UDP keeps no buffer: a datagram the socket refuses
  is dropped and counted.
- **Failures raise** :class:`LinkError` naming the link: a spec that cannot be opened (no
  such device, connection refused), a link that breaks while in use (device unplugged, TCP
  peer gone), any call on a closed link. A malformed spec raises :class:`LinkSpecError`,
  which is both a ``LinkError`` and a ``ValueError``.
- **Baud rate and byte timing are modelled only by** ``mem``: on a serial device the rate is
  set on the port; a pty records it in the terminal's settings; ``socket://`` and UDP only
  remember it. Links are not thread-safe: one caller owns each.

The in-memory line (:func:`memory_pair`, spec ``mem``) is the simulation's own
:class:`sim_bridge.devices.uart.UartLink`: bytes arrive one byte time (10 bit times, 8N1)
after the line is free, a receiver at another baud rate gets garbage, a full receive buffer
loses bytes (``overruns``). At 115200 baud it carries at most :func:`link_budget` (11,520)
bytes per simulated second.
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import os
import re
import select
import socket
import termios
import tty
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal
from urllib.parse import parse_qs

import serial
from serial.urlhandler import protocol_loop

from firmware_ref.hal import Clock
from sim_bridge.devices.uart import BITS_PER_BYTE, DeviceUart, HostUart, UartLink

if TYPE_CHECKING:
    from sim_bridge.devices.uart import _Wire

__all__ = [
    "DEFAULT_BAUD",
    "MAX_DATAGRAM",
    "MEM_CAPACITY",
    "SPEC_HELP",
    "TX_BUFFER",
    "WRITE_TIMEOUT_S",
    "Link",
    "LinkError",
    "LinkSpec",
    "LinkSpecError",
    "MemoryLink",
    "PtyLink",
    "SerialLink",
    "TcpServerLink",
    "UdpLink",
    "describe_spec",
    "link_budget",
    "memory_pair",
    "open_link",
    "parse_spec",
]

DEFAULT_BAUD = 115200
TX_BUFFER = 65536  # bytes an OS-backed link holds while the OS cannot take them
MEM_CAPACITY = 1024  # receive buffer of each end of a memory line (as UartLink's default)
MAX_DATAGRAM = 65507  # largest UDP payload over IPv4; longer writes are split
WRITE_TIMEOUT_S = 0.5  # longest a write may wait, for pyserial ports that cannot poll
_UDP_RECV = 65535

SPEC_HELP = """\
Link specs (where a UART goes):
  /dev/ttyUSB0, COM3             a serial device (pyserial), at --baud
  socket://HOST:PORT             a TCP stream, e.g. Betaflight SITL UART1 at socket://127.0.0.1:5761
  rfc2217://HOST:PORT            a remote serial port (RFC 2217 server)
  loop://                        pyserial's loopback: what is written is read back
                                 (other pyserial URLs work too: spy://, alt://, hwgrep://)
  pty                            a new pseudo-terminal; another program opens the path shown
  udp://HOST:PORT[?local=LPORT]  each write a datagram to HOST:PORT; reads what arrives at
                                 local port LPORT (default: a free one)
  udp-listen://HOST:PORT         bind HOST:PORT, reply to whoever sent last
  tcp-listen://HOST:PORT         a TCP server on HOST:PORT (0: a free port) holding one client
                                 at a time, for pyserial's socket://HOST:PORT
  mem                            an in-memory line inside the simulation, timed at the baud rate
"""

LinkKind = Literal["serial", "pty", "udp", "udp-listen", "tcp-listen", "mem"]
_ROLES = ("host", "device")
_HOST_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?")
_NEEDS_HOST_PORT = ("socket", "rfc2217")


class LinkError(OSError):
    """A link could not be opened, broke while in use, or was used after ``close()``.

    The message names the spec or the link.
    """


class LinkSpecError(LinkError, ValueError):
    """A link spec that is not one of the accepted forms (see :data:`SPEC_HELP`)."""


def link_budget(baud: int) -> float:
    """Bytes per second a UART line carries at ``baud`` with 8N1 framing (10 bits a byte)."""
    _check_baud(baud)
    return baud / BITS_PER_BYTE


# ---------------------------------------------------------------------------------------
# Specs


@dataclass(frozen=True)
class LinkSpec:
    """A parsed link spec: what :func:`open_link` would open.

    ``target`` is what the OS is handed: the pyserial URL or device path for ``serial``,
    ``None`` otherwise. ``host``/``port`` are the peer for ``udp`` and the bind address for
    ``udp-listen`` (and, for ``socket://`` and ``rfc2217://``, the server). ``local_port``
    is ``udp``'s local port (0: any free one).
    """

    spec: str
    kind: LinkKind
    target: str | None = None
    host: str | None = None
    port: int | None = None
    local_port: int | None = None


def parse_spec(spec: str) -> LinkSpec:
    """Parse ``spec`` without opening anything (no name look-up either).

    Raises :class:`LinkSpecError` naming ``spec`` for an unknown scheme, a missing or
    out-of-range port, a malformed host, an unknown option. Usable as an argparse ``type``.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise LinkSpecError(f"empty link spec {spec!r}; accepted forms:\n{SPEC_HELP}")
    if spec != spec.strip():
        raise LinkSpecError(f"link spec {spec!r} has surrounding whitespace")
    if spec == "pty":
        return LinkSpec(spec, "pty")
    if spec == "mem":
        return LinkSpec(spec, "mem")
    scheme, sep, rest = spec.partition("://")
    if not sep:
        if "/" in spec or re.fullmatch(r"COM\d+", spec, re.IGNORECASE):
            return LinkSpec(spec, "serial", target=spec)
        raise LinkSpecError(
            f"link spec {spec!r} is neither a device path nor a URL; accepted forms:\n{SPEC_HELP}"
        )
    scheme = scheme.lower()
    if scheme in ("udp", "udp-listen"):
        return _parse_udp(spec, scheme, rest)
    if scheme == "tcp-listen":
        host, port = _split_host_port(rest, spec, port_min=0)
        return LinkSpec(spec, "tcp-listen", host=host, port=port)
    if not _pyserial_knows(scheme):
        raise LinkSpecError(
            f"unknown link scheme {scheme!r} in {spec!r}; accepted forms:\n{SPEC_HELP}"
        )
    if scheme in _NEEDS_HOST_PORT:
        netloc = rest.split("?", 1)[0].split("/", 1)[0]
        host, port = _split_host_port(netloc, spec, port_min=1)
        return LinkSpec(spec, "serial", target=spec, host=host, port=port)
    return LinkSpec(spec, "serial", target=spec)


def describe_spec(spec: str) -> str:
    """One line saying what ``spec`` would open (for a CLI's messages); raises like
    :func:`parse_spec`."""
    p = parse_spec(spec)
    if p.kind == "pty":
        return "a new pseudo-terminal (its path is shown once it is open)"
    if p.kind == "mem":
        return "an in-memory line inside the simulation, timed at the baud rate"
    if p.kind == "udp":
        local = f"local port {p.local_port}" if p.local_port else "a free local port"
        return f"UDP datagrams to {_netloc(p.host or '', p.port or 0)}, received on {local}"
    if p.kind == "udp-listen":
        where = _netloc(p.host or "", p.port) if p.port else f"a free port on {p.host}"
        return f"UDP bound to {where}, replying to whoever sent last"
    if p.kind == "tcp-listen":
        return f"a TCP server on {_netloc(p.host or '', p.port or 0)} for one client"
    if p.target and "://" in p.target:
        return f"pyserial URL {p.target}"
    return f"serial device {p.target}"


def _parse_udp(spec: str, scheme: str, rest: str) -> LinkSpec:
    netloc, _, query = rest.partition("?")
    if "/" in netloc:
        raise LinkSpecError(f"{spec!r}: a UDP spec has no path, only {scheme}://HOST:PORT")
    listen = scheme == "udp-listen"
    host, port = _split_host_port(netloc, spec, port_min=0 if listen else 1)
    try:
        options = parse_qs(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as exc:
        raise LinkSpecError(f"{spec!r}: malformed options {query!r}") from exc
    allowed = () if listen else ("local",)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        what = f"only {', '.join(allowed)}" if allowed else "none"
        raise LinkSpecError(f"{spec!r}: unknown option {unknown[0]!r} ({what} accepted)")
    local_port = None
    if not listen:
        local_port = 0
        if "local" in options:
            values = options["local"]
            if len(values) != 1:
                raise LinkSpecError(f"{spec!r}: option 'local' given {len(values)} times")
            local_port = _port_number(values[0], spec, port_min=0)
    return LinkSpec(spec, scheme, host=host, port=port, local_port=local_port)  # type: ignore[arg-type]


def _split_host_port(netloc: str, spec: str, *, port_min: int) -> tuple[str, int]:
    if "@" in netloc:
        raise LinkSpecError(f"{spec!r}: user names are not part of a link spec")
    if netloc.startswith("["):
        host, bracket, rest = netloc[1:].partition("]")
        if not bracket or (rest and not rest.startswith(":")):
            raise LinkSpecError(f"{spec!r}: malformed [IPv6]:PORT {netloc!r}")
        port_text = rest[1:] if rest else None
    else:
        host, colon, port_text = netloc.rpartition(":")
        if not colon:
            host, port_text = netloc, None
        elif ":" in host:
            raise LinkSpecError(f"{spec!r}: an IPv6 address needs brackets, as [::1]:PORT")
    if not host:
        raise LinkSpecError(f"{spec!r}: missing host (expected HOST:PORT)")
    _check_host_syntax(host, spec)
    if port_text is None or port_text == "":
        raise LinkSpecError(f"{spec!r}: missing port (expected HOST:PORT)")
    return host, _port_number(port_text, spec, port_min=port_min)


def _port_number(text: str, spec: str, *, port_min: int) -> int:
    if not text.isdigit() or not text.isascii():
        raise LinkSpecError(f"{spec!r}: port {text!r} is not a number")
    port = int(text)
    if not port_min <= port <= 65535:
        raise LinkSpecError(f"{spec!r}: port {port} out of range {port_min}..65535")
    return port


def _check_host_syntax(host: str, spec: str) -> None:
    try:
        ipaddress.ip_address(host)
        return
    except ValueError:
        pass
    labels = host.rstrip(".").split(".")
    if (
        len(host) > 253
        or not all(_HOST_LABEL.fullmatch(label) for label in labels)
        or all(label.isdigit() for label in labels)  # looks numeric but is no IP address
    ):
        raise LinkSpecError(f"{spec!r}: {host!r} is neither an IP address nor a host name")


def _pyserial_knows(scheme: str) -> bool:
    if not re.fullmatch(r"[a-z][a-z0-9_]*", scheme):
        return False
    for package in serial.protocol_handler_packages:
        try:
            if importlib.util.find_spec(f"{package}.protocol_{scheme}") is not None:
                return True
        except ImportError:
            continue
    return False


def _resolve(host: str, port: int, spec: str) -> tuple[int, tuple]:
    """(address family, socket address) of ``host``, IPv4 preferred."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise LinkSpecError(f"{spec!r}: cannot resolve host {host!r} ({exc})") from exc
    infos.sort(key=lambda info: info[0] != socket.AF_INET)
    family, _, _, _, address = infos[0]
    return family, address


def _io_error(name: str, op: str, exc: BaseException) -> LinkError:
    reason = str(exc)
    if not reason.startswith(f"{op} failed"):
        reason = f"{op} failed: {reason}"
    error = LinkError(f"link {name}: {reason}")
    error.errno = _errno_of(exc)
    return error


def _errno_of(exc: BaseException) -> int | None:
    # pyserial's exceptions often keep the OS error only as their context
    return getattr(exc, "errno", None) or getattr(exc.__context__, "errno", None)


def _check_baud(baud: int) -> None:
    if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
        raise ValueError(f"baud rate {baud!r} must be a positive integer")


def _check_tx_buffer(size: int) -> None:
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        raise ValueError(f"tx_buffer {size!r} must be a non-negative integer")


def _check_max_bytes(max_bytes: int) -> None:
    if max_bytes < 0:
        raise ValueError(f"max_bytes {max_bytes!r} must not be negative")


# ---------------------------------------------------------------------------------------
# Links


class Link:
    """One end of a UART line: a ``firmware_ref.hal.Uart`` that can be closed.

    Subclasses implement ``read``, ``write``, ``baudrate``, ``set_baudrate`` and
    ``_release``. ``name`` says where the line goes ("pty /dev/pts/5",
    "socket://127.0.0.1:5761", ...); ``describe()`` adds its state.
    """

    name: str
    dropped: int
    _closed: bool

    def read(self, max_bytes: int = 4096) -> bytes:
        """The bytes received since the last read, at most ``max_bytes``; ``b""`` if none."""
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        """Queue ``data`` for transmission; returns at once (see the module doc)."""
        raise NotImplementedError

    @property
    def baudrate(self) -> int:
        """The current baud rate."""
        raise NotImplementedError

    def set_baudrate(self, baud: int) -> None:
        """Change the baud rate; raises ``ValueError`` for a rate that is not positive."""
        raise NotImplementedError

    def pump(self) -> int:
        """Hand what waits in the transmit buffer to the OS, without blocking; returns the
        bytes still waiting (``read`` and ``write`` do this too)."""
        return 0

    @property
    def pending(self) -> int:
        """Bytes written but not yet taken by the OS."""
        return 0

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Release the link (idempotent). Bytes still pending are lost and counted."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def _release(self) -> None:
        """Free what the link holds (called once, by ``close``)."""

    def describe(self) -> str:
        """``name`` with the link's state, for messages."""
        parts = [self.name, *self._details()]
        if self.dropped:
            parts.append(f"{self.dropped} bytes dropped")
        if self._closed:
            parts.append("closed")
        return ", ".join(parts)

    def _details(self) -> list[str]:
        return []

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError(f"link {self.name} is closed")

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe()}>"

    def __str__(self) -> str:
        return self.name


class _OsLink(Link):
    """A link holding an OS resource: warns (``ResourceWarning``) if never closed."""

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(f"unclosed link {self.name}", ResourceWarning, stacklevel=2, source=self)
            with contextlib.suppress(Exception):  # nothing to report to during finalisation
                self.close()


class _StreamLink(_OsLink):
    """A byte stream with a bounded transmit buffer in front of a non-blocking OS write."""

    def __init__(self, name: str, tx_buffer: int) -> None:
        _check_tx_buffer(tx_buffer)
        self.name = name
        self.dropped = 0
        self._closed = False
        self._tx_buffer = tx_buffer
        self._pending = bytearray()

    def _send_some(self, data: bytes | bytearray) -> int:
        """Hand ``data`` to the OS without blocking; the count taken (0 if none)."""
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        self._check_open()
        data = bytes(data)
        if not data:
            return
        if not self._pending:
            data = data[self._send(data) :]
            if not data:
                return
        self.pump()
        room = max(0, self._tx_buffer - len(self._pending))
        self._pending += data[:room]
        self.dropped += max(0, len(data) - room)

    def pump(self) -> int:
        self._check_open()
        while self._pending:
            n = self._send(self._pending)
            if n <= 0:
                break
            del self._pending[:n]
        return len(self._pending)

    @property
    def pending(self) -> int:
        return len(self._pending)

    def _send(self, data: bytes | bytearray) -> int:
        try:
            return self._send_some(data)
        except (serial.SerialTimeoutException, BlockingIOError, InterruptedError):
            return 0
        except (serial.SerialException, OSError) as exc:
            raise _io_error(self.name, "write", exc) from exc

    def close(self) -> None:
        if self._closed:
            return
        with contextlib.suppress(LinkError):
            self.pump()
        self.dropped += len(self._pending)
        self._pending.clear()
        super().close()

    def _details(self) -> list[str]:
        return [f"{len(self._pending)} bytes pending"] if self._pending else []


class SerialLink(_StreamLink):
    """A pyserial port: a device path or a pyserial URL (``socket://``, ``loop://``,
    ``rfc2217://``, ...), opened with ``serial.serial_for_url`` with non-blocking reads.

    Writes do not block: ports with a file descriptor (devices, ``socket://``) are polled for
    room; ``loop://`` is given no more than its queue holds; any other port is given
    ``write_timeout`` seconds and what it refuses is dropped (``rfc2217://`` may still wait
    up to its socket timeout). ``port`` is the pyserial object.
    """

    def __init__(
        self,
        spec: str,
        baud: int = DEFAULT_BAUD,
        *,
        tx_buffer: int = TX_BUFFER,
        write_timeout: float = WRITE_TIMEOUT_S,
    ) -> None:
        _check_baud(baud)
        parsed = parse_spec(spec)
        if parsed.kind != "serial" or parsed.target is None:
            raise LinkSpecError(f"{spec!r} is not a serial device or pyserial URL")
        super().__init__(spec, tx_buffer)
        self._closed = True  # until the port is open
        if parsed.host is not None and parsed.port is not None:
            _resolve(parsed.host, parsed.port, spec)
        try:
            port = serial.serial_for_url(parsed.target, baudrate=baud, timeout=0, write_timeout=0)
        except ValueError as exc:
            raise LinkSpecError(f"cannot open link {spec!r}: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            error = LinkError(f"cannot open link {spec!r}: {exc}")
            error.errno = _errno_of(exc)
            raise error from exc
        self.port = port
        self._closed = False
        self._fd: int | None = None
        try:
            fd = port.fileno()
            self._fd = fd if isinstance(fd, int) else None
        except (OSError, AttributeError, NotImplementedError):  # io.UnsupportedOperation
            self._fd = None
        if self._fd is None:
            if isinstance(port, protocol_loop.Serial):
                port.write_timeout = None  # never waits: _send_some gives it what it holds
            else:
                port.write_timeout = write_timeout

    def _send_some(self, data: bytes | bytearray) -> int:
        port = self.port
        if self._fd is not None:
            _, writable, _ = select.select([], [self._fd], [], 0)
            if not writable:
                return 0
            return port.write(data)  # write_timeout 0: returns what the OS took
        if isinstance(port, protocol_loop.Serial):
            room = port.buffer_size - port.out_waiting
            if room <= 0:
                return 0
            return port.write(bytes(data[:room]))
        try:
            n = port.write(bytes(data))
            return len(data) if n is None else n
        except serial.SerialTimeoutException:
            self.dropped += len(data)  # how much went out before the timeout is unknown
            return len(data)

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self.pump()
        if max_bytes == 0:
            return b""
        try:
            return bytes(self.port.read(max_bytes))
        except (serial.SerialException, OSError) as exc:
            raise _io_error(self.name, "read", exc) from exc

    @property
    def baudrate(self) -> int:
        return int(self.port.baudrate)

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        try:
            self.port.baudrate = baud
        except ValueError as exc:
            raise ValueError(f"link {self.name}: baud rate {baud!r} refused: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"link {self.name}: cannot set baud rate {baud}: {exc}") from exc

    def _release(self) -> None:
        # pyserial's socket:// skips closing its socket when shutdown() fails (the peer
        # reset the connection): close it here so no descriptor leaks
        sock = getattr(self.port, "_socket", None)
        try:
            self.port.close()
        finally:
            if isinstance(sock, socket.socket):
                sock.close()

    def _details(self) -> list[str]:
        return [f"{self.baudrate} baud", *super()._details()]


class PtyLink(_StreamLink):
    """A new pseudo-terminal pair: this link is the master end, ``path`` the slave device
    that another program opens (the firmware, an MSP tool, ``serial.Serial(path)``).

    The slave is put in raw mode and held open by the link, so bytes written before the
    other program opens it wait in the terminal (though pyserial flushes its input when it
    opens a port) and its closing does not end the link. The baud rate is recorded in the
    terminal's settings where termios has a constant for it; a pty does not pace bytes.
    """

    def __init__(self, baud: int = DEFAULT_BAUD, *, tx_buffer: int = TX_BUFFER) -> None:
        _check_baud(baud)
        _check_tx_buffer(tx_buffer)
        self._closed = True  # until both ends are open
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise LinkError(f"cannot open link 'pty': {exc}") from exc
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            path = os.ttyname(slave)
        except OSError as exc:
            os.close(master)
            os.close(slave)
            raise LinkError(f"cannot open link 'pty': {exc}") from exc
        super().__init__(f"pty {path}", tx_buffer)
        self.path = path
        self._master = master
        self._slave = slave
        self._baud = baud
        self._apply_speed()

    def fileno(self) -> int:
        """The master's file descriptor (for ``select``)."""
        return self._master

    def _send_some(self, data: bytes | bytearray) -> int:
        return os.write(self._master, data)

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self.pump()
        if max_bytes == 0:
            return b""
        try:
            return os.read(self._master, max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            raise _io_error(self.name, "read", exc) from exc

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        self._baud = baud
        self._apply_speed()

    def _apply_speed(self) -> None:
        speed = getattr(termios, f"B{self._baud}", None)
        if speed is None:
            return
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)

    def _release(self) -> None:
        os.close(self._master)
        os.close(self._slave)

    def _details(self) -> list[str]:
        return [f"{self._baud} baud", *super()._details()]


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
        self._client: socket.socket | None = None
        self._baud = baud
        self.clients = 0  # connections served so far

    @property
    def connected(self) -> bool:
        self._accept()
        return self._client is not None

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._client is None:
                conn.setblocking(False)
                self._client = conn
                self.clients += 1
            else:
                conn.close()

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None
            self._pending.clear()

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self._accept()
        if self._client is None:
            return b""
        self.pump()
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


def _netloc(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class MemoryLink(Link):
    """One end of an in-memory serial line inside the simulation (see :func:`memory_pair`).

    ``role`` is "host" (the firmware's end) or "device" (the chip's or flight controller's
    end); ``peer`` is the other end; ``uart`` the underlying ``HostUart``/``DeviceUart``;
    ``uart_link`` the ``UartLink``. ``overruns`` counts bytes lost because this end's
    receive buffer was full. Writes are never dropped (``dropped`` stays 0): they queue on
    the line and leave at this end's baud rate.
    """

    def __init__(self, uart: HostUart | DeviceUart, rx: _Wire, tx: _Wire, role: str) -> None:
        self.uart = uart
        self.role = role
        self.name = f"mem {role}"
        self.dropped = 0
        self._closed = False
        self._rx = rx
        self._tx = tx
        self.peer: MemoryLink
        self.uart_link: UartLink

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        return self.uart.read(max_bytes)

    def write(self, data: bytes) -> None:
        self._check_open()
        self.uart.write(bytes(data))

    @property
    def baudrate(self) -> int:
        return self.uart.baudrate

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        self.uart.set_baudrate(baud)

    @property
    def overruns(self) -> int:
        """Bytes that arrived into this end's full receive buffer and were lost."""
        return self._rx.overruns

    @property
    def in_flight(self) -> int:
        """Bytes this end wrote that have not yet reached the other end's buffer (as of the
        other end's last read)."""
        return self._tx.sent - self._tx.received

    def idle(self) -> bool:
        """Whether everything this end wrote has left the line."""
        return self._tx.line_free_us <= self._tx.clock.now_us()

    def _details(self) -> list[str]:
        details = [f"{self.baudrate} baud"]
        if self.overruns:
            details.append(f"{self.overruns} bytes overrun")
        return details


def memory_pair(
    clock: Clock, baud: int = DEFAULT_BAUD, capacity: int = MEM_CAPACITY
) -> tuple[MemoryLink, MemoryLink]:
    """An in-memory serial line on the simulation's ``clock``: ``(host_end, device_end)``.

    Both ends start at ``baud``; each receive buffer holds ``capacity`` bytes. Bytes arrive
    as the clock passes their stop bits (at most :func:`link_budget` bytes a second); an end
    whose baud rate differs from the sender's by more than 3 % receives garbage. Each end is
    the other's ``peer``; closing one leaves the other open.
    """
    _check_baud(baud)
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity <= 0:
        raise ValueError(f"capacity {capacity!r} must be a positive integer")
    if not isinstance(clock, Clock):
        raise ValueError(f"clock {clock!r} has no now_us(): a memory line needs the sim clock")
    line = UartLink(clock, baud, baud, host_buffer=capacity, device_buffer=capacity)  # type: ignore[arg-type]
    host = MemoryLink(line.host, line.to_host, line.to_device, "host")
    device = MemoryLink(line.device, line.to_device, line.to_host, "device")
    host.peer, device.peer = device, host
    host.uart_link = device.uart_link = line
    return host, device


def open_link(
    spec: str, *, baud: int = DEFAULT_BAUD, clock: Clock | None = None, role: str = "host"
) -> Link:
    """Open the link ``spec`` names (the forms of :data:`SPEC_HELP`) at ``baud``.

    ``clock`` is needed by ``mem`` only (the simulation's clock). ``role`` ("host" or
    "device") picks which end of a ``mem`` line is returned; the other end is its ``peer``.
    The other forms have one end and ignore ``role``.

    Raises :class:`LinkSpecError` (a ``ValueError``) for a malformed spec, an unresolvable
    host, a bad ``baud`` or ``role``, ``mem`` without a clock; :class:`LinkError` (an
    ``OSError``) when the OS cannot open it. Prints nothing.
    """
    if role not in _ROLES:
        raise ValueError(f"role {role!r} must be one of {', '.join(_ROLES)}")
    _check_baud(baud)
    parsed = parse_spec(spec)
    if parsed.kind == "mem":
        if clock is None:
            raise LinkSpecError(f"link {spec!r} needs the simulation clock (clock=...)")
        host, device = memory_pair(clock, baud)
        return host if role == "host" else device
    if parsed.kind == "pty":
        return PtyLink(baud)
    if parsed.kind == "tcp-listen":
        assert parsed.host is not None and parsed.port is not None
        return TcpServerLink(parsed.host, parsed.port, baud=baud)
    if parsed.kind in ("udp", "udp-listen"):
        assert parsed.host is not None and parsed.port is not None
        return UdpLink(
            parsed.host,
            parsed.port,
            local_port=parsed.local_port or 0,
            listen=parsed.kind == "udp-listen",
            baud=baud,
            spec=spec,
        )
    return SerialLink(spec, baud)
