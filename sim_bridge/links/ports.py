"""Links the OS calls serial ports: a pyserial device or URL (:class:`SerialLink`) and a
pseudo-terminal the simulation opens for a program that wants a path (:class:`PtyLink`).
"""

from __future__ import annotations

import os
import select
import socket
import termios
import tty
from typing import TYPE_CHECKING

import serial
from serial.urlhandler import protocol_loop

if TYPE_CHECKING:
    pass

from sim_bridge.links.base import _StreamLink
from sim_bridge.links.spec import (
    DEFAULT_BAUD,
    TX_BUFFER,
    WRITE_TIMEOUT_S,
    LinkError,
    LinkSpecError,
    _check_baud,
    _check_max_bytes,
    _check_tx_buffer,
    _errno_of,
    _io_error,
    _resolve,
    parse_spec,
)

__all__ = ["PtyLink", "SerialLink"]


class SerialLink(_StreamLink):
    """A pyserial port: a device path or a pyserial URL (``socket://``, ``loop://``,
    ``rfc2217://``, ...), opened with ``serial.serial_for_url`` with non-blocking reads.

    Writes do not block: ports with a file descriptor (devices, ``socket://``) are polled for
    room; ``loop://`` is given no more than its queue holds; any other port is given
    ``write_timeout`` seconds and what it refuses is dropped (``rfc2217://`` may still wait
    up to its socket timeout). ``port`` is the pyserial object.
    """

    def __init__(
        self,
        spec: str,
        baud: int = DEFAULT_BAUD,
        *,
        tx_buffer: int = TX_BUFFER,
        write_timeout: float = WRITE_TIMEOUT_S,
    ) -> None:
        _check_baud(baud)
        parsed = parse_spec(spec)
        if parsed.kind != "serial" or parsed.target is None:
            raise LinkSpecError(f"{spec!r} is not a serial device or pyserial URL")
        super().__init__(spec, tx_buffer)
        self._closed = True  # until the port is open
        if parsed.host is not None and parsed.port is not None:
            _resolve(parsed.host, parsed.port, spec)
        try:
            port = serial.serial_for_url(parsed.target, baudrate=baud, timeout=0, write_timeout=0)
        except ValueError as exc:
            raise LinkSpecError(f"cannot open link {spec!r}: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            error = LinkError(f"cannot open link {spec!r}: {exc}")
            error.errno = _errno_of(exc)
            raise error from exc
        self.port = port
        self._closed = False
        self._fd: int | None = None
        try:
            fd = port.fileno()
            self._fd = fd if isinstance(fd, int) else None
        except (OSError, AttributeError, NotImplementedError):  # io.UnsupportedOperation
            self._fd = None
        if self._fd is None:
            if isinstance(port, protocol_loop.Serial):
                port.write_timeout = None  # never waits: _send_some gives it what it holds
            else:
                port.write_timeout = write_timeout

    def _send_some(self, data: bytes | bytearray) -> int:
        port = self.port
        if self._fd is not None:
            _, writable, _ = select.select([], [self._fd], [], 0)
            if not writable:
                return 0
            return port.write(data)  # write_timeout 0: returns what the OS took
        if isinstance(port, protocol_loop.Serial):
            room = port.buffer_size - port.out_waiting
            if room <= 0:
                return 0
            return port.write(bytes(data[:room]))
        try:
            n = port.write(bytes(data))
            return len(data) if n is None else n
        except serial.SerialTimeoutException:
            self.dropped += len(data)  # how much went out before the timeout is unknown
            return len(data)

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self.pump()
        if max_bytes == 0:
            return b""
        try:
            return bytes(self.port.read(max_bytes))
        except (serial.SerialException, OSError) as exc:
            raise _io_error(self.name, "read", exc) from exc

    @property
    def baudrate(self) -> int:
        return int(self.port.baudrate)

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        try:
            self.port.baudrate = baud
        except ValueError as exc:
            raise ValueError(f"link {self.name}: baud rate {baud!r} refused: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"link {self.name}: cannot set baud rate {baud}: {exc}") from exc

    def _release(self) -> None:
        # pyserial's socket:// skips closing its socket when shutdown() fails (the peer
        # reset the connection): close it here so no descriptor leaks
        sock = getattr(self.port, "_socket", None)
        try:
            self.port.close()
        finally:
            if isinstance(sock, socket.socket):
                sock.close()

    def _details(self) -> list[str]:
        return [f"{self.baudrate} baud", *super()._details()]


class PtyLink(_StreamLink):
    """A new pseudo-terminal pair: this link is the master end, ``path`` the slave device
    that another program opens (the firmware, an MSP tool, ``serial.Serial(path)``).

    The slave is put in raw mode and held open by the link, so bytes written before the
    other program opens it wait in the terminal (though pyserial flushes its input when it
    opens a port) and its closing does not end the link. The baud rate is recorded in the
    terminal's settings where termios has a constant for it; a pty does not pace bytes.
    """

    def __init__(self, baud: int = DEFAULT_BAUD, *, tx_buffer: int = TX_BUFFER) -> None:
        _check_baud(baud)
        _check_tx_buffer(tx_buffer)
        self._closed = True  # until both ends are open
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise LinkError(f"cannot open link 'pty': {exc}") from exc
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            path = os.ttyname(slave)
        except OSError as exc:
            os.close(master)
            os.close(slave)
            raise LinkError(f"cannot open link 'pty': {exc}") from exc
        super().__init__(f"pty {path}", tx_buffer)
        self.path = path
        self._master = master
        self._slave = slave
        self._baud = baud
        self._apply_speed()

    def fileno(self) -> int:
        """The master's file descriptor (for ``select``)."""
        return self._master

    def _send_some(self, data: bytes | bytearray) -> int:
        return os.write(self._master, data)

    def read(self, max_bytes: int = 4096) -> bytes:
        self._check_open()
        _check_max_bytes(max_bytes)
        self.pump()
        if max_bytes == 0:
            return b""
        try:
            return os.read(self._master, max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            raise _io_error(self.name, "read", exc) from exc

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        _check_baud(baud)
        self._check_open()
        self._baud = baud
        self._apply_speed()

    def _apply_speed(self) -> None:
        speed = getattr(termios, f"B{self._baud}", None)
        if speed is None:
            return
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)

    def _release(self) -> None:
        os.close(self._master)
        os.close(self._slave)

    def _details(self) -> list[str]:
        return [f"{self._baud} baud", *super()._details()]
