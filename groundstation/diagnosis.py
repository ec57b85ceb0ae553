"""What is wrong with the link to the fleet, one line each, from the counters behind it.

A ground station that hears nothing must say why: the port closed, bytes that never make a
frame (a wrong baud rate, or not a corequad relay on the port), a relay that never
reports, drones of another fleet (another key, or ``--insecure`` on one side only), packets
of our fleet that fail authentication. ``status``, ``send``, the console's header, the
gateway's log and the service's state all print :func:`problems`.
"""

from __future__ import annotations

import re
from typing import Any

from protocol import fleet as fp

__all__ = ["INSECURE_FLEET_ID", "problem_kind", "problems"]

INSECURE_FLEET_ID = fp.FleetKey.insecure().fleet_id
_GARBAGE_MIN_BYTES = 64  # fewer dropped bytes are a resync, not a problem
_GARBAGE_SHARE = 0.05


def problems(fleet: Any, link: Any) -> list[str]:
    """The problems of ``fleet`` (a :class:`groundstation.fleet.Fleet`) heard over ``link``
    (a :class:`groundstation.link.RelayLink`), worst first; empty when nothing is wrong."""
    out: list[str] = []
    stats = link.parser.stats
    if not link.connected:
        out.append(f"port {link.port} is closed (reopening it)")
    dropped = stats.total_dropped_bytes
    if stats.bytes_in >= _GARBAGE_MIN_BYTES and stats.frames == 0:
        out.append(
            f"{stats.bytes_in} bytes read from {link.port} and not one valid frame: a wrong baud "
            f"rate (this side {link.baudrate}), or no corequad relay on the port"
        )
    elif dropped >= _GARBAGE_MIN_BYTES and dropped > _GARBAGE_SHARE * stats.bytes_in:
        reasons = ", ".join(f"{r} {n}" for r, n in stats.dropped_bytes.items() if n)
        out.append(f"garbage on the line: {dropped} of {stats.bytes_in} bytes dropped ({reasons})")
    if link.connected and stats.frames and fleet.relay is None:
        out.append("the relay has sent frames but no RELAY_STATUS (old relay firmware?)")
    ours = f"0x{fleet.key.fleet_id:08x}"
    for foreign, n in sorted(fleet.foreign_fleets.items(), key=lambda kv: -kv[1]):
        if foreign == INSECURE_FLEET_ID:
            why = "drones running --insecure (the published key); give them the fleet key"
        elif fleet.key.is_insecure:
            why = "drones with a fleet key, and this ground station runs --insecure"
        else:
            why = "drones with another key (check --key)"
        out.append(f"{_packets(n)} of fleet 0x{foreign:08x}, not ours ({ours}): {why}")
    bad_tag = fleet.rejects.get(fp.BAD_TAG, 0)
    if bad_tag:
        out.append(
            f"{_packets(bad_tag)} of our fleet id failed authentication (bad_tag): altered, or "
            "made with another key of the same fleet id"
        )
    wrong_epoch = fleet.rejects.get(fp.WRONG_EPOCH, 0)
    if wrong_epoch and not fleet.accepted:
        out.append(
            f"{_packets(wrong_epoch)} echo an earlier epoch of ours: another ground station "
            "with this key, or replays"
        )
    return out


def _packets(n: int) -> str:
    return f"{n} packet" if n == 1 else f"{n} packets"


def problem_kind(problem: str) -> str:
    """The same problem with other counts is the same kind: a tool that tells each kind once
    compares these (the problem's first clause, its numbers blanked)."""
    return re.sub(r"\d+", "#", re.sub(r"packets?", "packets", problem.split(":")[0]))
