"""Opening a link from its spec string (:func:`open_link`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from firmware_ref.hal import Clock

if TYPE_CHECKING:
    pass

from sim_bridge.links.base import Link
from sim_bridge.links.memory import memory_pair
from sim_bridge.links.ports import PtyLink, SerialLink
from sim_bridge.links.sockets import TcpServerLink, UdpLink
from sim_bridge.links.spec import (
    _ROLES,
    DEFAULT_BAUD,
    LinkSpecError,
    _check_baud,
    parse_spec,
)

__all__ = ["open_link"]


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
