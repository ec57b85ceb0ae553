"""Where a UART goes, and the simulated air: one spec string names the other end of a line,
for every CLI of the simulator.

The accepted forms are listed in :data:`SPEC_HELP` (for a CLI's ``--help``);
:func:`open_link` opens one and returns a :class:`Link`. Every link is a
``firmware_ref.hal.Uart`` (non-blocking ``read``, ``write`` that returns at once, ``baudrate``,
``set_baudrate``) and also has ``close()``, a context manager, ``name`` and ``describe()`` for
messages, and ``dropped``: bytes that were written but never left.

Behaviour shared by the OS-backed links (a pyserial port, a pty, UDP):

- **Writes never block.** Bytes the OS does not take at once wait in the link's transmit
  buffer (``tx_buffer`` bytes, like the UART driver's ring buffer on the ESP32) and go out on
  the next ``read``, ``write`` or :meth:`Link.pump`. Bytes that do not fit that buffer are
  dropped and counted in ``dropped``, as a full UART transmit buffer drops them: no write
  raises because the other end is slow. UDP keeps no buffer: a datagram the socket refuses
  is dropped and counted.
- **Failures raise** :class:`LinkError` naming the link: a spec that cannot be opened (no
  such device, connection refused), a link that breaks while in use (device unplugged, TCP
  peer gone), any call on a closed link. A malformed spec raises :class:`LinkSpecError`,
  which is both a ``LinkError`` and a ``ValueError``.
- **Baud rate and byte timing are modelled only by** ``mem``: on a serial device the rate is
  set on the port; a pty records it in the terminal's settings; ``socket://`` and UDP only
  remember it. Links are not thread-safe: one caller owns each.

The in-memory line (:func:`memory_pair`, spec ``mem``) is the simulation's own
:class:`sim_bridge.devices.uart.UartLink`: bytes arrive one byte time (10 bit times, 8N1)
after the line is free, a receiver at another baud rate gets garbage, a full receive buffer
loses bytes (``overruns``). At 115200 baud it carries at most :func:`link_budget` (11,520)
bytes per simulated second.

Modules: ``spec`` (the spec strings, errors, the line budget), ``base`` (:class:`Link`),
``ports`` (pyserial devices and URLs, ptys), ``sockets`` (UDP, a TCP server), ``memory``
(the in-memory line), ``factory`` (:func:`open_link`), and ``air`` (the simulated ESP-NOW
air between the drones' radios and the ground relay's). The names below are the package's
API: ``from sim_bridge.links import open_link``.
"""

from sim_bridge.links.base import Link
from sim_bridge.links.factory import open_link
from sim_bridge.links.memory import MemoryLink, memory_pair
from sim_bridge.links.ports import PtyLink, SerialLink
from sim_bridge.links.sockets import TcpServerLink, UdpLink
from sim_bridge.links.spec import (
    DEFAULT_BAUD,
    MAX_DATAGRAM,
    MEM_CAPACITY,
    SPEC_HELP,
    TX_BUFFER,
    WRITE_TIMEOUT_S,
    LinkError,
    LinkSpec,
    LinkSpecError,
    describe_spec,
    link_budget,
    parse_spec,
)

__all__ = [
    "DEFAULT_BAUD",
    "MAX_DATAGRAM",
    "MEM_CAPACITY",
    "SPEC_HELP",
    "TX_BUFFER",
    "WRITE_TIMEOUT_S",
    "Link",
    "LinkError",
    "LinkSpec",
    "LinkSpecError",
    "MemoryLink",
    "PtyLink",
    "SerialLink",
    "TcpServerLink",
    "UdpLink",
    "describe_spec",
    "link_budget",
    "memory_pair",
    "open_link",
    "parse_spec",
]
