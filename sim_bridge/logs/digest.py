"""Digests that tell whether two runs did the same thing, bit for bit, without keeping them.

:class:`OutputDigest` follows the firmware's output (every tick's ``FcCommand``): a SIL run
writes it into its cqlog's end marker, and ``replay --rerun`` compares it. :class:`SnapshotTrace`
follows the sensor drivers' outputs (``SensorDrivers.snapshot()``) of a ``record`` run and its
rerun.
"""

from __future__ import annotations

import hashlib
import struct

from firmware_ref.firmware import FcCommand

__all__ = ["OutputDigest", "SnapshotTrace"]


class OutputDigest:
    """A running digest of the firmware's output (every tick's ``FcCommand``): two runs with
    the same digest commanded the flight controller identically, bit for bit."""

    def __init__(self) -> None:
        self._h = hashlib.blake2b(digest_size=16)
        self._last: tuple[int, ...] | None = None
        self._pack = struct.Struct("<6q").pack

    def add(self, cmd: FcCommand) -> None:
        t = cmd.as_tuple()
        if t != self._last:
            self._last = t
            self._h.update(self._pack(*t))
        else:
            self._h.update(b".")

    def hexdigest(self) -> str:
        return self._h.hexdigest()


class SnapshotTrace:
    """The drivers' snapshot at every tick where it changed, and a digest of that sequence.

    ``add(t, snapshot)`` after each tick; ``changes`` (kept when ``keep``) lists
    ``(t, snapshot)``; ``digest`` is the SHA-256 of every change (time and values), so two
    runs can be compared without keeping their traces.
    """

    def __init__(self, keep: bool = False) -> None:
        self.keep = keep
        self.changes: list[tuple[int, tuple[int, ...]]] = []
        self.count = 0
        self.last: tuple[int, ...] | None = None
        self._hash = hashlib.sha256()

    def add(self, t: int, snapshot: tuple[int, ...]) -> None:
        if snapshot == self.last:
            return
        self.last = snapshot
        self.count += 1
        self._hash.update(repr((t, snapshot)).encode())
        if self.keep:
            self.changes.append((t, snapshot))

    @property
    def digest(self) -> str:
        return self._hash.hexdigest()
