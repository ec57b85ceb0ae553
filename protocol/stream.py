"""The incremental scanner under every stream parser.

A byte stream from a UART holds frames and noise. ``StreamParser`` finds the frames with
one or more *framers*, each of which recognises the frames that begin with its lead byte
(0xB5 for UBX, ``$`` for NMEA or MSP). The scanner guarantees what every parser of this
package promises:

- ``feed(data)`` returns the complete frames found so far and keeps a partial frame for the
  next call; ``flush()`` ends the stream and counts what is left as truncated.
- It never raises on bad bytes and never waits for more than a framer's size limit.
- Output does not depend on how the input is chunked: a framer decides from the bytes alone,
  and answers "incomplete" whenever the bytes it has cannot decide.
- After a rejected candidate it rescans from the byte after the candidate's lead, so an
  intact frame hidden inside a corrupted one (or starting right after it) is recovered.
- Every dropped byte is counted exactly once, under the reason of the candidate that
  claimed it, or ``unknown_start`` for bytes no framer claimed.

A framer is any object with a ``lead`` byte value and a ``parse(buf, pos)`` method that
looks at ``buf[pos:]`` (``buf[pos] == lead``) and returns one of:

- ``(frame, end, None)``: a valid frame occupying ``buf[pos:end]``;
- ``(None, end, reason)``: the candidate is rejected for ``reason`` and claimed
  ``buf[pos:end]``; for reasons in ``RESCAN_REASONS`` the scanner resumes at ``pos + 1``
  (the candidate's integrity is unknown, so its bytes may hold real frames), otherwise at
  ``end`` (the frame was sound but unusable, e.g. a known message with a wrong length);
- ``(None, pos, None)``: incomplete, more bytes are needed.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, Protocol

__all__ = [
    "BAD_CHECKSUM",
    "BAD_LENGTH",
    "DROP_REASONS",
    "MALFORMED",
    "OVERSIZED",
    "RESCAN_REASONS",
    "TRUNCATED",
    "UNKNOWN_START",
    "Framer",
    "ParserStats",
    "StreamParser",
]

UNKNOWN_START = "unknown_start"  # bytes that begin no frame (noise, comments, idle line)
BAD_CHECKSUM = "bad_checksum"  # a frame whose checksum does not match
OVERSIZED = "oversized"  # a length field (or a line) beyond the format's limit
TRUNCATED = "truncated"  # a frame cut off by the end of the stream or by a new frame
BAD_LENGTH = "bad_length"  # a sound frame of a known message with a length its spec forbids
MALFORMED = "malformed"  # a frame whose header or content breaks the format's rules

DROP_REASONS = (UNKNOWN_START, BAD_CHECKSUM, OVERSIZED, TRUNCATED, BAD_LENGTH, MALFORMED)
RESCAN_REASONS = frozenset({BAD_CHECKSUM, OVERSIZED, TRUNCATED, MALFORMED})


class Framer(Protocol):
    """Recognises the frames of one format that start with ``lead``."""

    lead: int

    def parse(self, buf: bytes, pos: int) -> tuple[Any, int, str | None]: ...


class ParserStats:
    """What a parser accepted and what it dropped, and why.

    ``dropped[reason]`` counts events (rejected candidates, runs of unclaimed bytes);
    ``dropped_bytes[reason]`` counts the bytes each reason cost. Every byte fed is in an
    accepted frame, in ``dropped_bytes``, or still pending in the parser.
    """

    __slots__ = ("bytes_in", "dropped", "dropped_bytes", "frames")

    def __init__(self) -> None:
        self.bytes_in = 0
        self.frames = 0
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.dropped_bytes = dict.fromkeys(DROP_REASONS, 0)

    @property
    def total_dropped_bytes(self) -> int:
        return sum(self.dropped_bytes.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "bytes_in": self.bytes_in,
            "frames": self.frames,
            "dropped": dict(self.dropped),
            "dropped_bytes": dict(self.dropped_bytes),
        }

    def __repr__(self) -> str:
        drops = ", ".join(
            f"{r}={self.dropped[r]}/{self.dropped_bytes[r]}B"
            for r in DROP_REASONS
            if self.dropped_bytes[r] or self.dropped[r]
        )
        return f"ParserStats(frames={self.frames}, bytes_in={self.bytes_in}, {drops or 'no drops'})"


class StreamParser:
    """Scan a byte stream for the frames of one or more framers (see the module doc)."""

    def __init__(self, framers: Sequence[Framer]) -> None:
        if not framers:
            raise ValueError("a StreamParser needs at least one framer")
        self._framers: dict[int, Framer] = {}
        for framer in framers:
            if framer.lead in self._framers:
                raise ValueError(f"two framers share the lead byte 0x{framer.lead:02X}")
            self._framers[framer.lead] = framer
        self._leads = bytes(self._framers)
        self._single = len(self._leads) == 1  # _scan's: one lead byte, found with bytes.find
        self._lead_byte = self._leads[:1]
        self.stats = ParserStats()
        self.reset()

    def reset(self) -> None:
        """Forget pending bytes and the stream position; keep the statistics."""
        self._buf = b""
        self._offset = 0  # stream offset of self._buf[0]
        self._blame = UNKNOWN_START  # reason owning the bytes before self._blame_until
        self._blame_until = 0
        self._junk_end = -1  # stream offset where the last unclaimed run ended

    @property
    def pending(self) -> int:
        """Bytes held for the next ``feed`` (a frame not yet complete)."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Any]:
        """Add ``data`` to the stream; return the frames completed by it, in order."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"feed() takes bytes, not {type(data).__name__}")
        self.stats.bytes_in += len(data)
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        out: list[Any] = []
        pos = self._scan(buf, out, final=False)
        self._buf = buf[pos:]
        self._offset += pos
        return out

    def flush(self) -> list[Any]:
        """End of stream: return what can still be decoded and count the rest as truncated."""
        buf = self._buf
        out: list[Any] = []
        self._scan(buf, out, final=True)
        self._offset += len(buf)
        self._buf = b""
        return out

    def parse_all(self, data: bytes | bytearray | memoryview) -> list[Any]:
        """Decode a complete capture: ``feed(data)`` then ``flush()``."""
        return self.feed(data) + self.flush()

    def iter_chunks(self, chunks: Iterable[bytes]) -> Iterable[Any]:
        """Yield the frames of a stream given as chunks (a file read in blocks, a port)."""
        for chunk in chunks:
            yield from self.feed(chunk)
        yield from self.flush()

    # -- the scan ---------------------------------------------------------------------

    def _scan(self, buf: bytes, out: list[Any], final: bool) -> int:
        n = len(buf)
        pos = 0
        framers = self._framers
        single = self._single
        lead_byte = self._lead_byte
        stats = self.stats
        while pos < n:
            i = buf.find(lead_byte, pos) if single else self._find_lead(buf, pos)
            if i < 0:
                self._drop_run(pos, n)
                return n
            if i > pos:
                self._drop_run(pos, i)
            frame, end, reason = framers[buf[i]].parse(buf, i)
            if frame is not None:
                out.append(frame)
                stats.frames += 1
                pos = end
                continue
            if reason is None:  # incomplete
                if not final:
                    return i
                reason, end = TRUNCATED, n
            pos = self._reject(i, end, reason)
        return pos

    def _find_lead(self, buf: bytes, pos: int) -> int:
        best = -1
        for lead in self._leads:
            i = buf.find(bytes((lead,)), pos)
            if i >= 0 and (best < 0 or i < best):
                best = i
        return best

    def _drop_run(self, start: int, stop: int) -> None:
        """Count buf[start:stop], which no framer claimed."""
        stats = self.stats
        a = self._offset + start
        b = self._offset + stop
        blamed = min(b, self._blame_until) - a
        if blamed > 0:
            stats.dropped_bytes[self._blame] += blamed
            a += blamed
        if b > a:
            if a != self._junk_end:  # a run continued from the previous feed is one event
                stats.dropped[UNKNOWN_START] += 1
            stats.dropped_bytes[UNKNOWN_START] += b - a
            self._junk_end = b

    def _reject(self, i: int, end: int, reason: str) -> int:
        """Count the rejected candidate at buf[i] that claimed buf[i:end]; return the resume
        position."""
        stats = self.stats
        start = self._offset + i
        claimed_end = self._offset + max(end, i + 1)
        if start < self._blame_until:
            # A candidate inside a frame already rejected: its bytes belong to that event.
            reason_for_bytes = self._blame
            self._blame_until = max(self._blame_until, claimed_end)
        else:
            stats.dropped[reason] += 1
            reason_for_bytes = reason
            self._blame, self._blame_until = reason, claimed_end
        if reason in RESCAN_REASONS:
            stats.dropped_bytes[reason_for_bytes] += 1
            return i + 1
        stats.dropped_bytes[reason_for_bytes] += claimed_end - start
        return max(end, i + 1)
