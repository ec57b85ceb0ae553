"""The generic scanner's guarantees, shown with a toy framer.

Toy frame: 0x7E, length n (<= 16), n payload bytes, XOR of the payload. Simple enough that
every property of ``StreamParser`` can be checked against a hand-built expectation.
"""

import random

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from protocol.crc import xor8
from protocol.stream import (
    BAD_CHECKSUM,
    OVERSIZED,
    TRUNCATED,
    UNKNOWN_START,
    StreamParser,
)

LEAD = 0x7E
MAX_LEN = 16


class ToyFramer:
    lead = LEAD

    def parse(self, buf, pos):
        if len(buf) - pos < 2:
            return None, pos, None
        n = buf[pos + 1]
        if n > MAX_LEN:
            return None, pos + 2, OVERSIZED
        end = pos + 3 + n
        if len(buf) < end:
            return None, pos, None
        payload = buf[pos + 2 : end - 1]
        if xor8(payload) != buf[end - 1]:
            return None, end, BAD_CHECKSUM
        return bytes(buf[pos:end]), end, None


def toy(payload: bytes) -> bytes:
    return bytes([LEAD, len(payload)]) + payload + bytes([xor8(payload)])


def run(stream, chunks=None):
    parser = StreamParser([ToyFramer()])
    if chunks is None:
        frames = parser.parse_all(stream)
    else:
        frames, pos = [], 0
        for size in chunks:
            frames += parser.feed(stream[pos : pos + size])
            pos += size
        frames += parser.feed(stream[pos:]) + parser.flush()
    return frames, parser.stats


payloads = st.binary(max_size=MAX_LEN).filter(lambda p: LEAD not in p)


def test_frames_noise_and_counters():
    stream = b"noise" + toy(b"abc") + b"\x00\x01" + toy(b"") + toy(b"xyz")[:-2]
    frames, stats = run(stream)
    assert frames == [toy(b"abc"), toy(b"")]
    assert stats.dropped[UNKNOWN_START] == 2 and stats.dropped_bytes[UNKNOWN_START] == 7
    assert stats.dropped[TRUNCATED] == 1 and stats.dropped_bytes[TRUNCATED] == 4
    assert stats.frames == 2 and stats.bytes_in == len(stream)


def test_bad_checksum_rescans_and_recovers_frame_inside():
    inner = toy(b"ok")
    # A corrupted frame whose payload happens to contain an intact frame.
    outer = bytearray(toy(b"ab" + inner + b"cd"))
    outer[-1] ^= 0xFF
    frames, stats = run(bytes(outer) + toy(b"after"))
    assert frames == [inner, toy(b"after")]
    assert stats.dropped[BAD_CHECKSUM] == 1  # one event, although its bytes were rescanned
    assert stats.dropped[UNKNOWN_START] == 0
    assert stats.dropped_bytes[BAD_CHECKSUM] == len(outer) - len(inner)


def test_oversized_length_does_not_stall():
    frames, stats = run(bytes([LEAD, 200]) + toy(b"next"))
    assert frames == [toy(b"next")]
    assert stats.dropped[OVERSIZED] == 1


def test_stream_parser_rejects_ambiguous_framers():
    with pytest.raises(ValueError, match="0x7E"):
        StreamParser([ToyFramer(), ToyFramer()])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.one_of(payloads.map(toy), st.binary(max_size=8)), max_size=20),
    st.lists(st.integers(min_value=0, max_value=12), max_size=30),
)
def test_chunking_changes_nothing(parts, chunks):
    stream = b"".join(parts)
    whole_frames, whole_stats = run(stream)
    frames, stats = run(stream, chunks)
    assert frames == whole_frames
    assert stats.as_dict() == whole_stats.as_dict()


@settings(max_examples=200, deadline=None)
@given(st.lists(payloads, min_size=1, max_size=15), st.randoms(use_true_random=False))
def test_corruption_loses_only_touched_frames(frame_payloads, rnd):
    frames = [toy(p) for p in frame_payloads]
    spans, pos = [], 0
    for f in frames:
        spans.append((pos, pos + len(f)))
        pos += len(f)
    stream = bytearray(b"".join(frames))
    touched = set()
    for _ in range(rnd.randint(1, 3)):
        i = rnd.randrange(len(stream))
        stream[i] = rnd.choice([b for b in range(256) if b != stream[i]])
        touched |= {k for k, (a, b) in enumerate(spans) if a <= i < b}
    out, stats = run(bytes(stream))
    # An 8-bit checksum is fooled once in 256 corruptions: then a forged frame may swallow
    # intact ones, which no scanner can prevent. The guarantee is for detected corruption.
    assume(all(f in frames for f in out))
    for k, f in enumerate(frames):
        if k not in touched:
            assert f in out
    assert sum(map(len, out)) + stats.total_dropped_bytes == len(stream)


def test_random_bytes_never_raise_and_every_byte_is_accounted():
    rnd = random.Random(2)
    parser = StreamParser([ToyFramer()])
    fed = accepted = 0
    for _ in range(20_000):
        data = bytes(rnd.getrandbits(8) for _ in range(rnd.randrange(40)))
        if rnd.random() < 0.5:
            data = bytes([LEAD]) + data
        accepted += sum(map(len, parser.feed(data)))
        fed += len(data)
        assert parser.pending <= 2 + MAX_LEN  # never more than one frame's worth held
        assert accepted + parser.stats.total_dropped_bytes + parser.pending == fed
    accepted += sum(map(len, parser.flush()))
    assert parser.pending == 0
    assert accepted + parser.stats.total_dropped_bytes == fed == parser.stats.bytes_in


def test_feed_takes_bytes_only():
    with pytest.raises(TypeError, match="int"):
        StreamParser([ToyFramer()]).feed(10**12)  # not a terabyte of zeros
