"""Fixtures of the protocol tests: the bookkeeping of the "corruption loses only the frames
it touched" properties (an edited stream of frames, where every byte came from, and intact
frames told from forged ones: a corrupted candidate that still passed its checksum)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest


def corrupt(frames: list[bytes], edits) -> tuple[bytes, list]:
    """The frames sent back to back with ``(op, where, value)`` edits applied (a flip, an
    insertion before, or a deletion of byte ``where``), and the origin of every byte of the
    result: ``(frame index, byte index)`` as sent, or None for a byte inserted or flipped."""
    sent = b"".join(frames)
    origins = [(k, i) for k, frame in enumerate(frames) for i in range(len(frame))]
    by_pos = {where % len(sent): (op, value) for op, where, value in edits}
    out, origin = bytearray(), []
    for p, byte in enumerate(sent):
        op, value = by_pos.get(p, (None, 0))
        if op == "insert":
            out += bytes((value, byte))
            origin += [None, origins[p]]
        elif op == "flip":
            out.append(byte ^ value)
            origin.append(None)
        elif op is None:
            out.append(byte)
            origin.append(origins[p])
    return bytes(out), origin


def whole(frames: list[bytes], origin: list, k: int, at: int) -> bool:
    """Whether the stream holds frame ``k`` unchanged and in one piece at offset ``at``."""
    return origin[at : at + len(frames[k])] == [(k, i) for i in range(len(frames[k]))]


def intact_frames(frames: list[bytes], origin: list) -> list[bytes]:
    """The frames no edit touched (every byte there, unchanged, nothing inserted between)."""
    starts = {o[0]: at for at, o in enumerate(origin) if o is not None and o[1] == 0}
    return [f for k, f in enumerate(frames) if k in starts and whole(frames, origin, k, starts[k])]


def forged(got: list[bytes], frames: list[bytes], stream: bytes, origin: list) -> bool:
    """Whether a frame that came out is not a sent frame in one piece (so a corrupted
    candidate, maybe reaching into the next frame, passed the check). The parser tries every
    offset in order, so each frame lies at the first place after the previous one that holds
    its bytes."""
    pos = 0
    for raw in got:
        at = stream.find(raw, pos)
        k = origin[at][0] if origin[at] is not None else None
        if k is None or frames[k] != raw or not whole(frames, origin, k, at):
            return True
        pos = at + len(raw)
    return False


@pytest.fixture(scope="session")
def corruption() -> SimpleNamespace:
    """``corrupt(frames, edits)``, ``intact_frames(frames, origin)`` and ``forged(got,
    frames, stream, origin)`` (session-scoped, so hypothesis tests may use it)."""
    return SimpleNamespace(corrupt=corrupt, intact_frames=intact_frames, forged=forged)
