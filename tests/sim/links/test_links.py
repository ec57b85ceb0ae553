"""Link specs and the links they open: in-memory line timing, pyserial URLs, pty, UDP.

Only loopback addresses. Run with ``-W error::ResourceWarning`` to check that every link
closes its OS resources.
"""

from __future__ import annotations

import errno
import gc
import os
import socket
import struct
import termios
import time

import pytest
import serial

from firmware_ref.hal import Uart
from sim_bridge.links import (
    SPEC_HELP,
    Link,
    LinkError,
    LinkSpecError,
    MemoryLink,
    PtyLink,
    SerialLink,
    UdpLink,
    describe_spec,
    link_budget,
    memory_pair,
    open_link,
    parse_spec,
)
from sim_bridge.world.clock import SimClock

PATTERN = bytes(range(256))


def poll_read(link: Link, n: int, timeout_s: float = 10.0) -> bytes:
    """Read from ``link`` until ``n`` bytes came or ``timeout_s`` passed."""
    got = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        chunk = link.read(n - len(got))
        if chunk:
            got += chunk
        else:
            time.sleep(0.001)
    return bytes(got)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- link budget ------------------------------------------------------------------------


def test_link_budget_is_a_tenth_of_the_baud_rate_for_8n1() -> None:
    assert link_budget(115200) == 11520.0
    assert link_budget(9600) == 960.0
    assert link_budget(1_000_000) == 100_000.0
    for bad in (0, -9600, 9600.0, True):
        with pytest.raises(ValueError, match="baud"):
            link_budget(bad)  # type: ignore[arg-type]


# --- in-memory pair ---------------------------------------------------------------------


@pytest.mark.parametrize("baud", [115200, 9600])
def test_memory_line_full_for_one_second_carries_exactly_the_budget(baud: int) -> None:
    clock = SimClock()
    host, device = memory_pair(clock, baud=baud, capacity=64)
    budget = int(link_budget(baud))
    per_ms = budget // 1000 + 2  # more than the line carries in 1 ms: it never runs dry
    received = 0
    for ms in range(1, 1001):
        host.write(bytes(per_ms))
        clock.advance(1000)
        received += len(device.read())
        # never more than the stop bits that have passed
        assert received <= ms * 1000 * baud // 10 // 1_000_000
    assert received == budget
    assert device.overruns == 0


@pytest.mark.parametrize("baud", [115200, 9600])
def test_memory_line_one_burst_delivers_the_budget_in_one_second(baud: int) -> None:
    clock = SimClock()
    host, device = memory_pair(clock, baud=baud, capacity=50_000)
    budget = int(link_budget(baud))
    host.write(bytes(3 * budget))
    clock.set(999_999)
    assert len(device.read(50_000)) < budget
    clock.set(1_000_000)
    assert len(device.read(50_000)) == 1  # the budget's last byte, exactly at 1 s
    assert host.in_flight == 2 * budget
    assert not host.idle()


def test_memory_line_is_ordered_and_reads_do_not_block() -> None:
    clock = SimClock()
    host, device = memory_pair(clock, baud=9600)  # one byte every 1041.67 µs
    assert device.read() == b""
    host.write(b"abc")
    host.write(b"de")
    assert device.read() == b""  # nothing has arrived yet: returns at once, empty
    clock.set(1041)
    assert device.read() == b""
    clock.set(1042)
    assert device.read() == b"a"
    clock.set(3 * 1042)
    assert device.read(1) == b"b"  # at most max_bytes, the rest stays
    assert device.read() == b"c"
    clock.set(10_000)
    assert device.read() == b"de"
    assert host.idle()
    device.write(b"back")
    clock.advance(5 * 1042)
    assert host.read() == b"back"


def test_memory_line_baud_mismatch_garbles_and_matching_again_heals() -> None:
    clock = SimClock()
    host, device = memory_pair(clock, baud=115200)
    device.set_baudrate(57600)
    host.write(PATTERN)
    clock.advance(100_000)
    garbled = device.read()
    assert len(garbled) == len(PATTERN)  # every byte arrives, but wrong
    assert garbled != PATTERN
    assert sum(a == b for a, b in zip(garbled, PATTERN, strict=True)) < 16
    device.set_baudrate(113_000)  # 1.9 % off: within what a UART tolerates
    host.write(PATTERN)
    clock.advance(100_000)
    assert device.read() == PATTERN


def test_memory_line_counts_overruns_of_a_full_receive_buffer() -> None:
    clock = SimClock()
    host, device = memory_pair(clock, baud=115200, capacity=16)
    host.write(bytes(40))
    clock.advance(10_000)
    assert len(device.read()) == 16
    assert device.overruns == 24
    assert "24 bytes overrun" in device.describe()
    assert host.dropped == 0


def test_open_mem_returns_the_chosen_end_with_its_peer() -> None:
    clock = SimClock()
    with open_link("mem", clock=clock, baud=9600) as host:
        assert isinstance(host, MemoryLink) and host.role == "host"
        device = host.peer
        assert device.peer is host and device.role == "device"
        assert host.baudrate == device.baudrate == 9600
        assert host.uart is host.uart_link.host and device.uart is host.uart_link.device
        device.write(b"$M>")
        clock.advance(5000)
        assert host.read() == b"$M>"
        assert host.describe() == "mem host, 9600 baud"
    assert host.closed and not device.closed
    device.close()
    other = open_link("mem", clock=clock, role="device")
    assert other.role == "device" and other.peer.role == "host"  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="clock"):
        open_link("mem")
    with pytest.raises(ValueError, match="role"):
        open_link("mem", clock=clock, role="fc")
    with pytest.raises(ValueError, match="capacity"):
        memory_pair(clock, capacity=0)


# --- pyserial URLs ----------------------------------------------------------------------


def test_loop_url_round_trip_through_pyserial() -> None:
    with open_link("loop://", baud=57600) as link:
        assert isinstance(link, SerialLink)
        assert isinstance(link.port, serial.SerialBase)
        assert link.name == "loop://"
        assert link.read() == b""
        link.write(PATTERN)
        assert link.read() == PATTERN
        link.set_baudrate(115200)
        assert link.baudrate == link.port.baudrate == 115200


def test_loop_url_write_beyond_its_queue_does_not_block_and_drains_in_order() -> None:
    data = PATTERN * 40  # 10240 bytes, pyserial's loop queue holds 4096
    with open_link("loop://") as link:
        link.write(data)  # returns with what pyserial's queue cannot take still pending
        assert link.pending == len(data) - 4096
        got = b"".join(link.read() for _ in range(5))
        assert got == data
        assert link.pending == 0 and link.dropped == 0


def test_a_full_transmit_buffer_drops_and_counts() -> None:
    with SerialLink("loop://", tx_buffer=1000) as link:
        link.write(bytes(10_000))
        assert link.pending == 1000
        assert link.dropped == 10_000 - 4096 - 1000
        assert "4904 bytes dropped" in link.describe()
    assert link.dropped == 10_000 - 4096  # the pending bytes are lost at close


def test_socket_url_against_a_local_tcp_server() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        link = open_link(f"socket://127.0.0.1:{port}")
        conn, _ = server.accept()
        with conn, link:
            assert link.name == f"socket://127.0.0.1:{port}"
            assert link.read() == b""
            link.write(PATTERN)
            conn.settimeout(2)
            got = b""
            while len(got) < len(PATTERN):
                got += conn.recv(4096)
            assert got == PATTERN
            conn.sendall(b"$M<\x00\x64\x64")
            assert poll_read(link, 6) == b"$M<\x00\x64\x64"
            conn.shutdown(socket.SHUT_RDWR)
            with pytest.raises(LinkError, match=f"socket://127.0.0.1:{port}"):
                poll_read(link, 1)


def test_socket_url_reset_by_the_peer_raises_and_still_closes_its_socket() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server:
        spec = f"socket://127.0.0.1:{server.getsockname()[1]}"
        link = open_link(spec)
        conn, _ = server.accept()
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        conn.close()  # linger 0: the peer resets the connection
        with pytest.raises(LinkError, match=spec) as error:
            poll_read(link, 1)
        assert error.value.errno == errno.ECONNRESET
        fd = link.port.fileno()  # type: ignore[attr-defined]
        link.close()
        with pytest.raises(OSError):  # pyserial alone would leave it open
            os.fstat(fd)


def test_socket_url_writes_to_a_stalled_server_never_block() -> None:
    chunk = PATTERN * 256  # 64 KiB
    total = 0
    with socket.create_server(("127.0.0.1", 0)) as server:
        link = open_link(f"socket://127.0.0.1:{server.getsockname()[1]}")
        conn, _ = server.accept()
        with conn:
            with link:
                while link.dropped == 0 and total < 256 * len(chunk):  # the server reads nothing
                    link.write(chunk)  # a blocking write would never come back here
                    total += len(chunk)
                assert link.dropped > 0
            received = bytearray()
            conn.settimeout(2)
            while data := conn.recv(1 << 20):
                received += data
    # what arrived is what was not dropped, from the start and in order
    assert len(received) == total - link.dropped
    assert received == (chunk * (total // len(chunk)))[: len(received)]


def test_socket_url_with_nothing_listening_raises_link_error() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]
    spec = f"socket://127.0.0.1:{port}"
    with pytest.raises(LinkError, match=spec) as caught:
        open_link(spec)
    assert isinstance(caught.value, OSError) and not isinstance(caught.value, ValueError)
    assert "refused" in str(caught.value).lower()


def test_missing_serial_device_raises_link_error_naming_it() -> None:
    with pytest.raises(LinkError, match="/dev/ttyCOREQUAD_NONE") as caught:
        open_link("/dev/ttyCOREQUAD_NONE")
    assert caught.value.errno == 2


# --- pty --------------------------------------------------------------------------------


def test_pty_carries_every_byte_value_both_ways_through_pyserial() -> None:
    with open_link("pty") as link:
        assert isinstance(link, PtyLink)
        assert link.name == f"pty {link.path}"
        assert os.path.exists(link.path) and link.path.startswith("/dev/")
        with serial.Serial(link.path, baudrate=115200, timeout=2) as port:
            link.write(PATTERN)  # includes ^C, CR, LF, XON/XOFF: raw, nothing translated
            assert port.read(len(PATTERN)) == PATTERN
            assert link.read() == b""  # no echo
            port.write(PATTERN[::-1])
            assert poll_read(link, len(PATTERN)) == PATTERN[::-1]


def test_pty_holds_bytes_until_the_other_program_reads() -> None:
    with PtyLink() as link, serial.Serial(link.path, timeout=2) as port:
        for _ in range(3):
            link.write(b"abc")
        assert port.read(9) == b"abc" * 3


def test_device_path_opens_through_pyserial_and_never_blocks_on_a_full_line() -> None:
    with PtyLink() as pty, open_link(pty.path, baud=57600) as device:
        assert isinstance(device, SerialLink) and device.name == pty.path
        assert device.baudrate == 57600
        device.write(PATTERN)
        assert poll_read(pty, len(PATTERN)) == PATTERN
        pty.write(b"\x00\xff")
        assert poll_read(device, 2) == b"\x00\xff"
        total = 0
        while device.dropped == 0 and total < 1 << 24:  # nobody reads the pty now
            device.write(PATTERN * 64)  # a blocking write would never come back here
            total += len(PATTERN) * 64
        assert device.pending == 65536
        # the terminal hands on what it took, from the start, in order
        taken = total - device.dropped - device.pending
        got = poll_read(pty, taken)
        assert got == (PATTERN * (total // len(PATTERN)))[:taken]


def test_pty_records_the_baud_rate_in_the_terminal_settings() -> None:
    with open_link("pty", baud=57600) as link:
        fd = os.open(link.path, os.O_RDWR | os.O_NOCTTY)
        try:
            assert termios.tcgetattr(fd)[4] == termios.B57600
            link.set_baudrate(9600)
            assert link.baudrate == 9600
            assert termios.tcgetattr(fd)[4] == termios.B9600
            link.set_baudrate(123_456)  # no termios constant: only remembered
            assert link.baudrate == 123_456
        finally:
            os.close(fd)


# --- UDP --------------------------------------------------------------------------------


def test_two_udp_links_talk_both_ways() -> None:
    port_a, port_b = free_udp_port(), free_udp_port()
    with (
        open_link(f"udp://127.0.0.1:{port_b}?local={port_a}") as a,
        open_link(f"udp://127.0.0.1:{port_a}?local={port_b}") as b,
    ):
        assert isinstance(a, UdpLink) and a.local_port == port_a
        assert a.name == f"udp://127.0.0.1:{port_b} (local 127.0.0.1:{port_a})"
        assert a.read() == b""
        a.write(b"one")
        a.write(b"two")
        assert poll_read(b, 2) == b"on"  # datagrams are one byte stream, read as asked
        assert poll_read(b, 4) == b"etwo"
        b.write(PATTERN)
        assert poll_read(a, 256) == PATTERN


def test_udp_with_an_ephemeral_local_port() -> None:
    server = open_link("udp-listen://127.0.0.1:0")
    with server, open_link(f"udp://127.0.0.1:{server.local_port}") as client:
        assert client.local_port != 0
        client.write(b"ping")
        assert poll_read(server, 4) == b"ping"
        assert server.peer == ("127.0.0.1", client.local_port)


def test_udp_listen_replies_to_the_last_sender() -> None:
    with open_link("udp-listen://127.0.0.1:0") as server:
        assert server.name == f"udp-listen://127.0.0.1:{server.local_port}"
        server.write(b"nobody")  # no sender yet: dropped, counted
        assert server.dropped == 6
        assert "no peer yet" in server.describe()
        spec = f"udp://127.0.0.1:{server.local_port}"
        with open_link(spec) as one, open_link(spec) as two:
            one.write(b"1")
            assert poll_read(server, 1) == b"1"
            server.write(b"to one")
            assert poll_read(one, 6) == b"to one"
            two.write(b"2")
            assert poll_read(server, 1) == b"2"
            assert server.peer == ("127.0.0.1", two.local_port)
            server.write(b"to two")
            assert poll_read(two, 6) == b"to two"
            assert one.read() == b""


def test_udp_write_larger_than_a_datagram_is_split() -> None:
    server = open_link("udp-listen://127.0.0.1:0")
    with server, UdpLink("127.0.0.1", server.local_port) as client:
        data = PATTERN * 300  # 76800 bytes > 65507
        client.write(data)
        assert poll_read(server, len(data), timeout_s=3) == data


def test_udp_constructor_validates_like_a_spec() -> None:
    with pytest.raises(ValueError, match="out of range"):
        UdpLink("127.0.0.1", 70000)
    with pytest.raises(ValueError, match="local"):
        UdpLink("127.0.0.1", 5000, local_port=-1)


# --- specs ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "ttyUSB0",
        "gopher://127.0.0.1:70",
        "udp://127.0.0.1",
        "udp://127.0.0.1:",
        "udp://127.0.0.1:65536",
        "udp://127.0.0.1:0",
        "udp://127.0.0.1:x5",
        "udp://:5000",
        "udp://127.0.0.1:5000?local=70000",
        "udp://127.0.0.1:5000?remote=1",
        "udp://127.0.0.1:5000/path",
        "udp://::1:5000",
        "udp://300.1.2.3:5000",
        "udp://bad_host!:5000",
        "udp-listen://127.0.0.1:5000?local=1",
        "udp-listen://127.0.0.1",
        "socket://127.0.0.1",
        "socket://127.0.0.1:99999",
        "rfc2217://127.0.0.1",
        " pty",
    ],
)
def test_bad_specs_raise_value_error_naming_the_spec(spec: str) -> None:
    with pytest.raises(ValueError) as caught:
        open_link(spec)
    assert isinstance(caught.value, LinkSpecError) and isinstance(caught.value, LinkError)
    assert repr(spec) in str(caught.value)


def test_parse_spec_names_each_form() -> None:
    assert parse_spec("/dev/ttyUSB0").kind == "serial"
    assert parse_spec("COM3").kind == "serial"
    assert parse_spec("pty").kind == "pty"
    assert parse_spec("mem").kind == "mem"
    s = parse_spec("socket://localhost:5761")
    assert (s.kind, s.target, s.host, s.port) == (
        "serial",
        "socket://localhost:5761",
        "localhost",
        5761,
    )
    u = parse_spec("udp://127.0.0.1:14550?local=14551")
    assert (u.kind, u.host, u.port, u.local_port) == ("udp", "127.0.0.1", 14550, 14551)
    assert parse_spec("udp://[::1]:14550").host == "::1"
    assert parse_spec("udp-listen://0.0.0.0:0").port == 0
    assert parse_spec("spy://loop://").kind == "serial"
    assert describe_spec("udp-listen://127.0.0.1:0").startswith("UDP bound to a free port")
    assert describe_spec("socket://127.0.0.1:5761") == "pyserial URL socket://127.0.0.1:5761"
    for form in (
        "/dev/ttyUSB0",
        "socket://",
        "rfc2217://",
        "loop://",
        "pty",
        "udp://",
        "udp-listen://",
        "mem",
    ):
        assert form in SPEC_HELP


# --- every link -------------------------------------------------------------------------


@pytest.fixture(params=["loop://", "pty", "udp", "udp-listen", "mem", "mem-device"])
def any_link(request: pytest.FixtureRequest) -> Link:
    kind = request.param
    if kind == "udp":
        return open_link(f"udp://127.0.0.1:{free_udp_port()}")
    if kind == "udp-listen":
        return open_link("udp-listen://127.0.0.1:0")
    if kind.startswith("mem"):
        return open_link("mem", clock=SimClock(), role="device" if kind == "mem-device" else "host")
    return open_link(kind)


def test_every_link_is_a_hal_uart_and_closes_cleanly(any_link: Link) -> None:
    link = any_link
    assert isinstance(link, Uart)
    assert link.read() == b"" and link.read(0) == b""
    link.write(b"")
    link.set_baudrate(9600)
    assert link.baudrate == 9600
    with pytest.raises(ValueError, match="baud"):
        link.set_baudrate(0)
    assert link.name in link.describe() and str(link) == link.name
    with link as same:
        assert same is link and not link.closed
    assert link.closed
    link.close()  # again: nothing happens
    assert link.describe().endswith("closed")
    with pytest.raises(LinkError, match="closed"):
        link.read()
    with pytest.raises(LinkError, match="closed"):
        link.write(b"x")


def test_an_unclosed_link_warns_and_frees_its_descriptors() -> None:
    link = PtyLink()
    fd = link.fileno()
    with pytest.warns(ResourceWarning, match="unclosed link pty"):
        del link
        gc.collect()
    with pytest.raises(OSError):
        os.fstat(fd)


def test_tcp_listen_serves_one_pyserial_client_at_a_time():
    server = open_link("tcp-listen://127.0.0.1:0")
    try:
        assert server.read() == b"" and not server.connected
        server.write(b"lost")  # no client yet: dropped and counted
        assert server.dropped == 4
        url = f"socket://127.0.0.1:{server.port}"
        client = serial.serial_for_url(url, timeout=5)
        try:
            deadline = time.monotonic() + 10
            while not server.connected and time.monotonic() < deadline:
                time.sleep(0.01)
            second = socket.create_connection(("127.0.0.1", server.port), timeout=2)
            time.sleep(0.05)
            assert server.connected  # the server's poll accepts the second and closes it
            assert second.recv(10) == b""  # closed at once
            second.close()
            client.write(b"ping")
            got = b""
            while len(got) < 4 and time.monotonic() < deadline:
                got += server.read()
            assert got == b"ping"
            server.write(b"pong")
            assert client.read(4) == b"pong"
        finally:
            client.close()
        deadline = time.monotonic() + 10
        while server.read() == b"" and server.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not server.connected and server.clients == 1  # room for the next client
    finally:
        server.close()
    with pytest.raises(LinkSpecError):
        parse_spec("tcp-listen://127.0.0.1")
