"""The fleet log: one JSON object per line (JSON Lines), appended and flushed line by line.

Every line has ``t`` (UNIX seconds, the wall clock: it is read by people and other tools)
and ``event`` (the :class:`groundstation.fleet.FleetEvent` kinds, or the link's and the CLI's
own: ``link_connected``, ``link_lost``, ``session_start``, ``session_end``, ``rejects``…),
then the event's fields. Bytes are written as hex, tuples as lists, anything else JSON cannot
hold as its ``str``. Each line is flushed to the OS as soon as it is written, so a crash of
the console loses at most the line being written; ``fsync=True`` also forces it to disk.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["DEFAULT_LOG_PATH", "FleetLog", "read_log"]

DEFAULT_LOG_PATH = "corequad-fleet.jsonl"  # in the working directory


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


class FleetLog:
    """Append-only JSON Lines log at ``path`` (created with its directory if missing).

    ``write(event, **fields)`` adds one line; ``clock`` gives ``t`` (default ``time.time``).
    Usable as a context manager; ``close()`` is idempotent. ``OSError`` if the file cannot
    be opened; a failing write later (disk full) is counted in ``write_errors`` and never
    raised, so logging can not stop a ground station commanding a fleet."""

    def __init__(
        self,
        path: str | os.PathLike[str] = DEFAULT_LOG_PATH,
        *,
        clock: Callable[[], float] = time.time,
        fsync: bool = False,
    ) -> None:
        self.path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(directory, exist_ok=True)
        self._file: TextIO | None = open(self.path, "a", encoding="utf-8")  # noqa: SIM115
        self._clock = clock
        self._fsync = fsync
        self.lines = 0
        self.write_errors = 0

    @property
    def closed(self) -> bool:
        return self._file is None

    def write(self, event: str, /, **fields: Any) -> None:
        """Append one line ``{"t": …, "event": event, **fields}`` and flush it."""
        if self._file is None:
            raise ValueError(f"fleet log {self.path} is closed")
        record = {"t": round(self._clock(), 6), "event": str(event)}
        for key, value in fields.items():
            if key not in record:
                record[key] = _jsonable(value)
        line = json.dumps(record, separators=(",", ":"), ensure_ascii=False)
        try:
            self._file.write(line + "\n")
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError:
            self.write_errors += 1
            return
        self.lines += 1

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                self.write_errors += 1
            self._file = None

    def __enter__(self) -> FleetLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FleetLog({self.path!r}, lines={self.lines})"


def read_log(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of a fleet log; a line cut short by a crash (the last one) is skipped."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                out.append(record)
    return out
