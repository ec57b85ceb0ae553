"""One end of a UART line, whatever carries it: the :class:`Link` every link is, and the
bases of the links an OS resource backs (a bounded transmit buffer in front of a
non-blocking write).
"""

from __future__ import annotations

import contextlib
import warnings
from typing import TYPE_CHECKING

import serial

if TYPE_CHECKING:
    pass

from sim_bridge.links.spec import (
    LinkError,
    _check_tx_buffer,
    _io_error,
)

__all__ = ["Link"]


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
