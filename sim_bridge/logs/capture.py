"""Decode a raw byte capture (u-center ``.ubx`` log, NMEA text log, MSP serial dump).

The job behind ``corequad-sim decode``: it streams the file through the protocol parsers in
fixed-size blocks, so memory stays flat on captures of any size.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import IO, Any

from protocol.gnss import GnssParser
from protocol.msp import MspParser
from protocol.nmea import NmeaParser
from protocol.stream import DROP_REASONS, ParserStats, StreamParser
from protocol.ubx import UbxParser

PROTOCOLS = ("auto", "ubx", "nmea", "gnss", "msp")
BLOCK_SIZE = 1 << 16

_PARSERS = {"ubx": UbxParser, "nmea": NmeaParser, "gnss": GnssParser, "msp": MspParser}


def sniff_protocol(head: bytes) -> str:
    """Guess the protocol of a capture from its first bytes: ``msp`` when MSP frame starts
    outnumber UBX and NMEA starts, else ``gnss`` (which reads UBX, NMEA and their mix)."""
    msp = head.count(b"$M<") + head.count(b"$M>") + head.count(b"$M!") + head.count(b"$X")
    gnss = head.count(b"\xb5\x62") + head.count(b"$G") + head.count(b"$P")
    return "msp" if msp > gnss else "gnss"


def make_parser(protocol: str, head: bytes = b"") -> StreamParser:
    """Return the stream parser for ``protocol`` (``auto`` sniffs ``head``)."""
    if protocol == "auto":
        protocol = sniff_protocol(head)
    try:
        return _PARSERS[protocol]()
    except KeyError:
        raise ValueError(
            f"unknown protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}"
        ) from None


def read_blocks(stream: IO[bytes], block_size: int = BLOCK_SIZE) -> Iterator[bytes]:
    while block := stream.read(block_size):
        yield block


def decode_stream(stream: IO[bytes], protocol: str = "auto") -> tuple[Iterator[Any], StreamParser]:
    """Return (messages, parser) for a binary stream; the messages are produced lazily and
    ``parser.stats`` is final once they are exhausted."""
    first = stream.read(BLOCK_SIZE)
    parser = make_parser(protocol, first)

    def messages() -> Iterator[Any]:
        yield from parser.feed(first)
        for block in read_blocks(stream):
            yield from parser.feed(block)
        yield from parser.flush()

    return messages(), parser


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def message_record(msg: Any) -> dict[str, Any]:
    """The JSON object of one message: protocol, msg, talker (NMEA only), fields."""
    record: dict[str, Any] = {"protocol": msg.protocol, "msg": msg.name}
    if msg.protocol == "nmea":
        record["talker"] = msg.talker
    record["fields"] = _jsonable(msg.fields)
    if not msg.fields and getattr(msg, "payload", b""):
        record["payload"] = bytes(msg.payload).hex()
    return record


def message_line(msg: Any) -> str:
    """One human-readable line per message."""
    name = f"{msg.talker}{msg.name}" if msg.protocol == "nmea" else msg.name
    if msg.fields:
        body = " ".join(f"{k}={_jsonable(v)}" for k, v in msg.fields.items())
    else:
        body = f"payload={bytes(getattr(msg, 'payload', b'')).hex()}"
    return f"{msg.protocol} {name} {body}"


def format_lines(messages: Iterable[Any], as_json: bool) -> Iterator[str]:
    for msg in messages:
        if as_json:
            yield json.dumps(message_record(msg), separators=(",", ":"))
        else:
            yield message_line(msg)


def summary(counts: Counter[str], stats: ParserStats) -> list[str]:
    """The stderr summary: messages per type, then every drop counter."""
    lines = [f"{sum(counts.values())} messages, {stats.bytes_in} bytes"]
    lines += [f"  {name}: {n}" for name, n in sorted(counts.items())]
    lines.append(f"dropped {stats.total_dropped_bytes} bytes:")
    lines += [
        f"  {reason}: {stats.dropped[reason]} events, {stats.dropped_bytes[reason]} bytes"
        for reason in DROP_REASONS
    ]
    return lines


def message_key(msg: Any) -> str:
    return (
        f"{msg.protocol}:{msg.talker}{msg.name}"
        if msg.protocol == "nmea"
        else f"{msg.protocol}:{msg.name}"
    )


def decode_capture(stream: IO[bytes], protocol: str, out: IO[str], as_json: bool) -> list[str]:
    """Decode a whole capture to ``out``, one line (or JSON object) per message; returns the
    summary (message counts, dropped-byte counters) for stderr."""
    counts: Counter[str] = Counter()
    messages, parser = decode_stream(stream, protocol)

    def counted() -> Iterator[Any]:
        for msg in messages:
            counts[message_key(msg)] += 1
            yield msg

    for line in format_lines(counted(), as_json):
        out.write(line + "\n")
    out.flush()
    return summary(counts, parser.stats)
