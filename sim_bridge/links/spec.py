"""Link specs: the strings that name where a UART goes (:data:`SPEC_HELP`), parsed and
checked without opening anything; the errors every link raises; the line's byte budget."""

from __future__ import annotations

import importlib.util
import ipaddress
import re
import socket
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal
from urllib.parse import parse_qs

import serial

from sim_bridge.devices.uart import BITS_PER_BYTE

if TYPE_CHECKING:
    pass

__all__ = [
    "DEFAULT_BAUD",
    "MAX_DATAGRAM",
    "MEM_CAPACITY",
    "SPEC_HELP",
    "TX_BUFFER",
    "WRITE_TIMEOUT_S",
    "LinkError",
    "LinkSpec",
    "LinkSpecError",
    "describe_spec",
    "link_budget",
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


def _netloc(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
