"""cqlog recording and replay (sim_bridge/logs/cqlog.py, docs/cqlog.md).

A small fake firmware talks to a fake register chip on the virtual I2C bus and to a fake
line-oriented peer over the simulated UART; it is recorded, then rerun against the log.
"""

from __future__ import annotations

import io
import json
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.hal import HalError, I2cBus, I2cBusStuck, I2cError, I2cNack, Uart
from sim_bridge.devices.bus import VirtualI2cBus
from sim_bridge.devices.uart import UartLink
from sim_bridge.logs.cqlog import (
    BaudEvent,
    CommandEvent,
    CqlogError,
    EndEvent,
    I2cEvent,
    LogReader,
    LogWriter,
    UartEvent,
    decode_event,
    encode_event,
    group_by_device,
    read_log,
    route,
)
from sim_bridge.logs.recording import RecordingI2cBus, RecordingUart
from sim_bridge.logs.replay import EndOfLog, Replay, ReplayDivergence
from sim_bridge.world.clock import SimClock

CHIP = 0x50
ABSENT = 0x51
TICK_US = 1000
FAST_BAUD = 38400


class RegisterChip:
    """A fake I2C chip: a register pointer set by the first byte written, further bytes
    written from there, reads auto-increment; 0x00 = 0xA5 (id), 0x10 = config, 0x20..0x21 a
    big-endian measurement that changes every millisecond."""

    address = CHIP

    def __init__(self) -> None:
        self.regs = bytearray(0x30)
        self.regs[0x00] = 0xA5
        self.ptr = 0

    def i2c_transfer(self, write: bytes, read_len: int, now_us: int) -> bytes:
        if write:
            self.ptr = write[0]
            for k, b in enumerate(write[1:]):
                self.regs[self.ptr + k] = b
        value = (now_us // 1000 * 7 + self.regs[0x10]) & 0xFFFF
        self.regs[0x20:0x22] = value.to_bytes(2, "big")
        out = bytes(self.regs[self.ptr : self.ptr + read_len])
        self.ptr += read_len
        return out


class LinePeer:
    """A fake UART peer: emits ``$D,<n>,<n*n>\\n`` every 20 ms; answers ``BAUD\\n`` with ``ACK\\n``
    and then switches to FAST_BAUD once its ACK has left the line."""

    def __init__(self, end) -> None:
        self.end = end
        self.n = 0
        self.inbox = b""
        self.switch = False

    def step(self, now_us: int) -> None:
        self.inbox += self.end.read()
        if b"BAUD\n" in self.inbox:
            self.inbox = self.inbox.replace(b"BAUD\n", b"")
            self.end.write(b"ACK\n")
            self.switch = True
        if self.switch and self.end.idle():
            self.end.set_baudrate(FAST_BAUD)
            self.switch = False
        if now_us % 20_000 == 0:
            self.end.write(b"$D,%d,%d\n" % (self.n, self.n * self.n))
            self.n += 1


class FakeFirmware:
    """Drives one chip and one UART as a driver would; ``variant`` changes one behaviour for
    the divergence tests. Everything it observed is in ``reads``, ``values``, ``errors``."""

    def __init__(self, i2c: I2cBus, uart: Uart, variant: str | None = None) -> None:
        self.i2c = i2c
        self.uart = uart
        self.variant = variant
        self.tick_no = 0
        self.reads: list[tuple[int, bytes]] = []  # every UART read, empty ones included
        self.values: list[tuple[int, str, object]] = []
        self.errors: list[tuple[int, type, str]] = []
        self.start_baud = uart.baudrate

    def _i2c(self, now: int, addr: int, write: bytes, read_len: int) -> bytes | None:
        try:
            return self.i2c.transfer(addr, write, read_len)
        except HalError as exc:
            self.errors.append((now, type(exc), str(exc)))
            return None

    def tick(self, now: int) -> None:
        k, v = self.tick_no, self.variant
        self.tick_no += 1
        if v == "stop" and k > 150:
            return
        if k == 0:
            self.values.append((now, "id", self._i2c(now, CHIP, b"\x00", 1)))
        if k == 2:
            self._i2c(now, ABSENT, b"\x00", 1)  # no such chip: a NACK
        if k == 3:
            self._i2c(now, CHIP, b"\x10" + (b"\x08" if v == "config" else b"\x07"), 0)
        if k % 5 == 0 and not (v == "skip" and k == 25):
            addr = ABSENT if v == "address" and k == 25 else CHIP
            n = 3 if v == "read_len" and k == 25 else 2
            self.values.append((now, "m", self._i2c(now, addr, b"\x20", n)))
        if v == "extra" and k == 26:
            self._i2c(now, CHIP, b"\x00", 1)
        if k == 10:
            self.uart.write(b"BAUX\n" if v == "uart_write" else b"BAUD\n")
        if k == 45:
            self.uart.set_baudrate(57600 if v == "baud" else FAST_BAUD)
        if v == "deaf" and 60 <= k < 80:
            return
        while True:
            data = self.uart.read(2)
            self.reads.append((now, data))
            if not data:
                break


def run_live(ticks: int, log: LogWriter | None, *, stuck_at: int = 70, close: bool = True):
    clock = SimClock()
    bus = VirtualI2cBus(clock)
    bus.attach(RegisterChip())
    link = UartLink(clock, 9600, 9600)
    peer = LinePeer(link.device)
    i2c, uart = bus, link.host
    if log is not None:
        i2c = RecordingI2cBus(bus, log, clock, bus_id=0)
        uart = RecordingUart(link.host, log, clock, port="gps")
    fw = FakeFirmware(i2c, uart)
    for k in range(ticks):
        now = k * TICK_US
        clock.set(now)
        if k == stuck_at:
            bus.stick(now + 3 * TICK_US)
        peer.step(now)
        fw.tick(now)
    if log is not None and close:
        log.close(end_us=(ticks - 1) * TICK_US)
    return fw, bus


def run_replay(source, variant: str | None = None, max_ticks: int = 300):
    reader = LogReader(source)
    replay = Replay(reader)
    fw = FakeFirmware(replay.i2c_bus(0), replay.uart("gps"), variant)
    raised = None
    t = 0
    try:
        while not replay.done and t < max_ticks * TICK_US:
            replay.clock.set(t)
            fw.tick(t)
            t += TICK_US
    except EndOfLog:
        pass
    except ReplayDivergence as exc:
        raised = exc
    return fw, replay.finish(), raised, reader


def record(ticks: int = 200) -> tuple[str, FakeFirmware, VirtualI2cBus]:
    buf = io.StringIO()
    log = LogWriter(buf, source="test", params={"tick_hz": 1000}, info={"case": "fake"})
    fw, bus = run_live(ticks, log)
    return buf.getvalue(), fw, bus


def as_bytes(text: str) -> io.BytesIO:
    return io.BytesIO(text.encode())


@pytest.fixture(scope="module")
def recorded():
    return record()


# -- the format ------------------------------------------------------------------------------


def test_lines_are_the_issue_examples():
    assert (
        encode_event(I2cEvent(12000, 0, 119, b"\x48", b""))
        == '{"t": 12000, "kind": "i2c", "bus": 0, "addr": 119, "wr": "48", "rd": ""}'
    )
    line = '{"t": 12500, "kind": "uart", "port": "gps", "dir": "rx", "data": "b56201"}'
    assert encode_event(UartEvent(12500, "gps", "rx", b"\xb5\x62\x01")) == line
    assert decode_event(json.loads(line)) == UartEvent(12500, "gps", "rx", bytes.fromhex("b56201"))
    baud = '{"t": 7, "kind": "baud", "port": "gps", "baud": 115200}'
    assert decode_event(json.loads(baud)) == BaudEvent(7, "gps", 115200)
    nack = json.loads(
        '{"t": 1, "kind": "i2c", "bus": 0, "addr": 14, "wr": "00", "rd": "", "err": "nack", '
        '"rd_len": 1}'
    )
    event = decode_event(nack)
    assert (event.err, event.read_len, event.rd) == ("nack", 1, b"")


def test_header_and_end_marker(recorded):
    text, fw, _ = recorded
    lines = text.splitlines()
    assert json.loads(lines[0]) == {
        "cqlog": 1,
        "source": "test",
        "params": {"tick_hz": 1000},
        "info": {"case": "fake"},
    }
    end = json.loads(lines[-1])
    assert end == {"t": 199_000, "kind": "end", "events": len(lines) - 2}
    reader = LogReader(as_bytes(text))
    events = list(reader)
    assert reader.complete and not reader.truncated and reader.events_read == len(lines) - 2
    assert events[-1] == EndEvent(199_000, len(lines) - 2)
    # only non-empty reads are logged, each once, with its position within the tick's reads
    rx = [e for e in events if isinstance(e, UartEvent) and e.dir == "rx"]
    live = [(t, d) for t, d in fw.reads if d]
    assert [(e.t, e.data) for e in rx] == live
    assert any(e.i > 0 for e in rx)
    assert events[0] == BaudEvent(0, "gps", 9600, initial=True)


END = b'{"t": 0, "kind": "end", "events": 0}\n'


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "empty file"),
        (b"hello\n" + END, "not JSON"),
        (b'{"cqlog": 1, "sou', "cut off"),
        (b"[1, 2]\n" + END, 'no "cqlog" key'),
        (END, 'no "cqlog" key'),
        (b'{"cqlog": "1"}\n' + END, "not an integer"),
        (b'{"cqlog": true}\n' + END, "not an integer"),
        (b'{"cqlog": 2}\n' + END, "version 2 is not supported"),
    ],
)
def test_bad_header_is_one_clear_error(data, message):
    with pytest.raises(CqlogError, match=message):
        LogReader(io.BytesIO(data))


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (b"garbage", "not JSON"),
        (b'{"t": -1, "kind": "i2c", "bus": 0, "addr": 1, "wr": "", "rd": ""}', "'t'"),
        (b'{"t": 5, "kind": "i2c", "bus": 0, "addr": 200, "wr": "", "rd": ""}', "'addr'"),
        (b'{"t": 5, "kind": "i2c", "bus": 0, "addr": 1, "wr": "4", "rd": ""}', "hex"),
        (
            b'{"t": 5, "kind": "i2c", "bus": 0, "addr": 1, "wr": "", "rd": "00", "err": "nack"}',
            "read nothing",
        ),
        (b'{"t": 5, "kind": "uart", "port": "gps", "dir": "up", "data": "00"}', "'dir'"),
        (b'{"t": 5, "kind": "uart", "port": "gps", "dir": "rx", "data": ""}', "empty"),
        (b'{"t": 0, "kind": "uart", "port": "gps", "dir": "rx", "data": "00"}', "goes back"),
        (b'{"t": 5}', "'kind'"),
    ],
)
def test_corrupt_line_inside_the_log_names_the_line(line, message):
    good = b'{"t": 1, "kind": "baud", "port": "gps", "baud": 9600}\n'
    data = b'{"cqlog": 1}\n' + good + line + b"\n" + good.replace(b'"t": 1', b'"t": 9')
    with pytest.raises(CqlogError, match=f"line 3.*{message}"):
        list(LogReader(io.BytesIO(data)))


def test_unknown_kinds_and_keys_are_skipped():
    data = (
        b'{"cqlog": 1, "future": [1]}\n'
        b'{"t": 1, "kind": "spi", "what": 1}\n'
        b'{"t": 2, "kind": "baud", "port": "fc", "baud": 115200, "new_key": 3}\n'
    )
    reader = LogReader(io.BytesIO(data))
    assert list(reader) == [BaudEvent(2, "fc", 115200)]
    assert reader.skipped == 1 and reader.header["future"] == [1] and not reader.complete


def test_operator_commands_round_trip_and_replay_at_their_ticks():
    out = io.StringIO()
    log = LogWriter(out, source="sim")
    log.command(500_000, "arm")
    log.uart(600_000, "gps", "rx", b"\xb5b")
    log.command(1_000_000, "takeoff", [2.0])
    log.command(1_000_000, "goto", [10.0, 0.0, -2.0])
    log.close(end_us=1_000_000)
    lines = out.getvalue().splitlines()
    assert json.loads(lines[3]) == {"t": 1000000, "kind": "cmd", "name": "takeoff", "args": [2.0]}
    events = list(LogReader(as_bytes(out.getvalue())))
    assert events[0] == CommandEvent(500_000, "arm") and events[2].args == (2.0,)
    replay = Replay(events)
    gps = replay.uart("gps")
    replay.clock.set(0)
    assert replay.commands_due(0) == [] and not replay.done
    replay.clock.set(500_000)
    assert [c.name for c in replay.commands_due(500_000)] == ["arm"]
    replay.clock.set(600_000)
    assert gps.read() == b"\xb5b"
    replay.clock.set(1_000_000)
    assert [c.name for c in replay.commands_due(1_000_000)] == ["takeoff", "goto"]
    assert replay.done
    for bad in (
        '{"t": 1, "kind": "cmd", "name": "__init__"}',
        '{"t": 1, "kind": "cmd", "name": "a", "args": 3}',
    ):
        with pytest.raises(CqlogError):
            decode_event(json.loads(bad))


def test_end_marker_must_match_and_close_the_log(recorded):
    text = recorded[0]
    lines = text.splitlines(keepends=True)
    dropped = "".join(lines[:5] + lines[6:])
    with pytest.raises(CqlogError, match="end marker counts"):
        list(LogReader(as_bytes(dropped)))
    after = text + lines[3]
    with pytest.raises(CqlogError, match="after the end marker"):
        list(LogReader(as_bytes(after)))


def test_writer_streams_line_by_line_to_disk(tmp_path):
    path = tmp_path / "run.cqlog"
    log = LogWriter(path, source="sim")
    log.i2c(10, 0, 0x77, b"\x1e", b"")
    # not closed, as after a crash: both lines are on disk, complete
    on_disk = path.read_bytes()
    assert on_disk.count(b"\n") == 2 and on_disk.endswith(b'"rd": ""}\n')
    cut = read_log(path)
    assert cut.events == [I2cEvent(10, 0, 0x77, b"\x1e", b"")] and cut.end is None
    assert not cut.truncated
    log.close()
    assert read_log(path).end == EndEvent(10, 1)
    replay = Replay.open(path)
    assert replay.header == {"cqlog": 1, "source": "sim"}
    bus = replay.i2c_bus(0)
    replay.clock.set(10)
    assert bus.transfer(0x77, b"\x1e", 0) == b""
    assert replay.done and replay.reader.complete
    summary = replay.finish()
    assert summary.ok and json.loads(json.dumps(summary.to_dict()))["i2c_transactions"] == 1


def test_writer_context_ends_with_a_marker_only_on_a_clean_exit(tmp_path):
    with LogWriter(tmp_path / "ok.cqlog") as log:
        log.baud(3, "gps", 9600, initial=True)
    assert read_log(tmp_path / "ok.cqlog").end == EndEvent(3, 1)
    with pytest.raises(ZeroDivisionError), LogWriter(tmp_path / "crash.cqlog") as log:
        log.baud(3, "gps", 9600, initial=True)
        1 / 0  # noqa: B018
    crashed = read_log(tmp_path / "crash.cqlog")
    assert crashed.end is None and crashed.events == [BaudEvent(3, "gps", 9600, True)]


def test_writer_refuses_bad_input():
    with pytest.raises(ValueError, match="not plain JSON"):
        LogWriter(io.StringIO(), info={"x": float("nan")})
    with pytest.raises(ValueError, match="not plain JSON"):
        LogWriter(io.StringIO(), params={"x": object()})
    log = LogWriter(io.StringIO())
    log.baud(100, "gps", 9600)
    with pytest.raises(ValueError, match="goes back"):
        log.baud(99, "gps", 9600)
    with pytest.raises(ValueError, match="non-negative integer"):
        log.baud(100.0, "gps", 9600)
    log.close()
    with pytest.raises(ValueError, match="closed"):
        log.baud(200, "gps", 9600)


hexbytes = st.binary(max_size=40)
ports = st.text(min_size=1, max_size=8)
i2c_ok = st.builds(
    I2cEvent,
    t=st.just(0),
    bus=st.integers(0, 3),
    addr=st.integers(0, 127),
    wr=hexbytes,
    rd=hexbytes,
)
i2c_err = st.builds(
    I2cEvent,
    t=st.just(0),
    bus=st.integers(0, 3),
    addr=st.integers(0, 127),
    wr=hexbytes,
    rd=st.just(b""),
    err=st.sampled_from(["nack", "stuck", "error"]),
    read_len=st.integers(0, 300),
    msg=st.none() | st.text(max_size=20),
)
uart_rx = st.builds(
    UartEvent,
    t=st.just(0),
    port=ports,
    dir=st.just("rx"),
    data=st.binary(min_size=1, max_size=60),
    i=st.integers(0, 5),
)
uart_tx = st.builds(
    UartEvent, t=st.just(0), port=ports, dir=st.just("tx"), data=st.binary(min_size=1)
)
bauds = st.builds(
    BaudEvent, t=st.just(0), port=ports, baud=st.integers(1, 4_000_000), initial=st.booleans()
)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=10,
)


@settings(max_examples=200, deadline=None)
@given(
    events=st.lists(
        st.tuples(st.integers(0, 10**12), st.one_of(i2c_ok, i2c_err, uart_rx, uart_tx, bauds)),
        max_size=20,
    ),
    info=st.dictionaries(st.text(max_size=8), json_values, max_size=4),
)
def test_events_round_trip_through_writer_and_reader(events, info):
    import dataclasses

    timed = [dataclasses.replace(e, t=t) for t, e in sorted(events, key=lambda p: p[0])]
    buf = io.StringIO()
    log = LogWriter(buf, source="hypothesis", info=info)
    for event in timed:
        log.write(event)
    log.close()
    text = buf.getvalue()
    for line in text.splitlines():
        assert line == json.dumps(json.loads(line))  # the writer's lines are plain json.dumps
    reader = LogReader(as_bytes(text))
    back = list(reader)
    assert back[:-1] == timed
    assert back[-1] == EndEvent(timed[-1].t if timed else 0, len(timed))
    assert reader.header == {"cqlog": 1, "source": "hypothesis", "info": info}


# -- recording ------------------------------------------------------------------------------


def test_recorder_changes_nothing_the_firmware_sees(recorded):
    _, fw_recorded, _ = recorded
    fw_plain, _ = run_live(200, None)
    assert fw_recorded.reads == fw_plain.reads
    assert fw_recorded.values == fw_plain.values
    assert fw_recorded.errors == fw_plain.errors


def test_recorders_implement_the_hal_and_reraise_the_same_error():
    clock = SimClock()
    bus = VirtualI2cBus(clock)
    buf = io.StringIO()
    log = LogWriter(buf)
    rbus = RecordingI2cBus(bus, log, clock, bus_id=2)
    ruart = RecordingUart(UartLink(clock).host, log, clock, port="fc")
    assert isinstance(rbus, I2cBus) and isinstance(ruart, Uart)
    caught = []

    class Raiser:
        def transfer(self, addr, write, read_len):
            caught.append(I2cBusStuck("SDA low"))
            raise caught[-1]

    with pytest.raises(I2cBusStuck) as exc:
        RecordingI2cBus(Raiser(), log, clock, bus_id=2).transfer(0x0E, b"\x00", 1)
    assert exc.value is caught[0]
    clock.set(5)
    with pytest.raises(I2cNack, match="no device at 0x0E"):
        rbus.transfer(0x0E, bytearray(b"\x0a"), 2)
    with pytest.raises(ValueError, match="128"):
        rbus.transfer(128, b"", 0)
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    assert lines[1] == {"t": 0, "kind": "baud", "port": "fc", "baud": 9600, "initial": True}
    assert lines[2]["err"] == "stuck" and lines[2]["msg"] == "SDA low"
    assert lines[3] == {
        "t": 5,
        "kind": "i2c",
        "bus": 2,
        "addr": 14,
        "wr": "0a",
        "rd": "",
        "err": "nack",
        "rd_len": 2,
        "msg": "no device at 0x0E",
    }


# -- replay ------------------------------------------------------------------------------------


def test_rerun_gives_identical_reads_and_no_divergence(recorded):
    text, live, bus = recorded
    fw, summary, raised, reader = run_replay(as_bytes(text))
    assert raised is None and summary.ok and summary.remaining == 0
    assert summary.end_of_log_us is None  # stopped by `done`, at the end marker
    assert fw.reads == live.reads  # empty reads included
    assert fw.values == live.values
    assert fw.errors == live.errors
    assert fw.start_baud == 9600
    assert summary.i2c_transactions == bus.transactions
    assert summary.uart_rx_bytes == sum(len(d) for _, d in live.reads)
    assert summary.uart_tx_bytes == len(b"BAUD\n") and summary.baud_changes == 1
    assert summary.events_replayed == reader.events_read - 1  # all but the initial baud


def test_recorded_errors_replay_as_the_same_exceptions(recorded):
    text, live, _ = recorded
    kinds = Counter(cls for _, cls, _ in live.errors)
    assert kinds == {I2cNack: 1, I2cBusStuck: 1}  # the probe of 0x51, the stuck tick 70
    fw, summary, _, _ = run_replay(as_bytes(text))
    assert [(t, cls) for t, cls, _ in fw.errors] == [(2000, I2cNack), (70_000, I2cBusStuck)]
    assert fw.errors == live.errors  # messages too
    assert summary.errors == {"nack": 1, "stuck": 1} and summary.i2c_errors == 2


def test_a_read_that_was_empty_stays_empty_within_a_tick():
    """Bytes arriving between two reads of one tick (real hardware): the replay must give
    the first read nothing and the second the bytes, as recorded."""

    class LateBytes:
        baudrate = 115200

        def __init__(self, clock):
            self.clock, self.calls = clock, Counter()

        def read(self, max_bytes=4096):
            now = self.clock.now_us()
            self.calls[now] += 1
            return b"xy" if now == 3000 and self.calls[now] == 2 else b""

        def write(self, data):
            pass

        def set_baudrate(self, baud):
            pass

    def firmware_tick(uart, now, seen):
        seen.append((now, uart.read(), uart.read()))

    clock = SimClock()
    buf = io.StringIO()
    log = LogWriter(buf)
    uart = RecordingUart(LateBytes(clock), log, clock, port="gps")
    live = []
    for k in range(6):
        clock.set(k * TICK_US)
        firmware_tick(uart, k * TICK_US, live)
    log.close(end_us=5 * TICK_US)
    assert live[3] == (3000, b"", b"xy")
    replay = Replay(LogReader(as_bytes(buf.getvalue())))
    ruart = replay.uart("gps")
    again = []
    for k in range(6):
        replay.clock.set(k * TICK_US)
        firmware_tick(ruart, k * TICK_US, again)
    assert again == live and replay.done and replay.finish().ok


def _first_live_read(reads, lo, hi):
    return next((t, d) for t, d in reads if lo <= t < hi and d)


@pytest.mark.parametrize(
    ("variant", "kind", "t", "device", "expected", "actual"),
    [
        ("config", "write", 3000, "i2c0:0x50", b"\x10\x07", b"\x10\x08"),
        ("address", "address", 25_000, "i2c0:0x50", b"\x20", b"\x20"),
        ("read_len", "read length", 25_000, "i2c0:0x50", b"\x20", b"\x20"),
        ("extra", "extra", 26_000, "i2c0:0x50", None, b"\x00"),
        ("skip", "missing", 25_000, "i2c0:0x50", b"\x20", None),
        ("uart_write", "write", 10_000, "uart:gps", b"BAUD\n", b"BAUX\n"),
        ("baud", "baud", 45_000, "uart:gps", None, None),
    ],
)
def test_a_changed_firmware_is_reported_at_the_first_divergence(
    recorded, variant, kind, t, device, expected, actual
):
    text, live, _ = recorded
    fw, summary, raised, _ = run_replay(as_bytes(text), variant)
    divergence = summary.divergence
    assert divergence is not None and not summary.ok
    assert (divergence.kind, divergence.t_us, divergence.device) == (kind, t, device)
    assert (divergence.expected, divergence.actual) == (expected, actual)
    assert raised is not None and raised.divergence is divergence
    assert str(t) in str(raised) and device in str(raised)
    # up to the divergence the firmware saw exactly what it saw live
    assert fw.reads == live.reads[: len(fw.reads)]
    assert all(r[0] <= max(t, divergence.detected_us) for r in fw.reads)


def test_a_skipped_uart_read_is_reported_with_the_bytes_it_missed(recorded):
    text, live, _ = recorded
    _, summary, raised, _ = run_replay(as_bytes(text), "deaf")
    t, data = _first_live_read(live.reads, 60_000, 80_000)
    d = summary.divergence
    assert raised is not None and (d.kind, d.t_us, d.device) == ("missing", t, "uart:gps")
    assert d.expected == data and d.actual is None


def test_a_firmware_that_stops_early_is_reported_by_finish(recorded):
    text, live, _ = recorded
    fw, summary, raised, _ = run_replay(as_bytes(text), "stop")
    assert raised is None  # no call after tick 150 could notice; finish() does
    rx_t, rx = _first_live_read(live.reads, 151_000, 10**9)
    d = summary.divergence
    assert d.kind == "missing" and d.actual is None
    if rx_t < 155_000:  # the next recorded call: a UART read, or the measurement at tick 155
        assert (d.t_us, d.device, d.expected) == (rx_t, "uart:gps", rx)
    else:
        assert (d.t_us, d.device, d.expected) == (155_000, "i2c0:0x50", b"\x20")
    assert fw.reads == live.reads[: len(fw.reads)] and fw.reads[-1][0] == 150_000


def test_a_divergence_is_not_a_hal_error_and_sticks(recorded):
    assert not issubclass(ReplayDivergence, HalError)
    replay = Replay(LogReader(as_bytes(recorded[0])))
    bus = replay.i2c_bus(0)
    replay.uart("gps")
    replay.clock.set(0)
    with pytest.raises(ReplayDivergence, match="different bytes"):
        bus.transfer(CHIP, b"\x01", 1)
    with pytest.raises(ReplayDivergence) as again:
        bus.transfer(CHIP, b"\x00", 1)  # the recorded call, but too late
    assert again.value.divergence is replay.divergence
    assert replay.done and replay.finish().divergence.kind == "write"


def test_unopened_ports_are_ignored_and_a_missing_initial_baud_is_clear(recorded):
    replay = Replay(LogReader(as_bytes(recorded[0])))
    fw_bus = replay.i2c_bus(0)
    fw_uart = replay.uart("fc")  # the log has no "fc" port
    with pytest.raises(CqlogError, match="no initial baud rate for port 'fc'"):
        _ = fw_uart.baudrate
    assert Replay([]).uart("fc", baud=115200).baudrate == 115200
    replay.clock.set(0)
    assert fw_bus.transfer(CHIP, b"\x00", 1) == b"\xa5"
    assert fw_bus.transfer(CHIP, b"\x20", 2) == b"\x00\x00"  # 7/ms since 0, config 0
    assert fw_uart.read() == b""
    summary = replay.finish(until_us=0)
    assert summary.ok and summary.ignored >= 1


def test_a_log_cut_at_every_byte_of_its_last_line_replays_to_its_last_complete_event():
    buf = io.StringIO()
    run_live(57, LogWriter(buf), close=False)  # a crash: no end marker
    text = buf.getvalue()
    start = text.rstrip("\n").rfind("\n") + 1
    n_all = text.count("\n") - 1  # events, header excluded
    last_t = json.loads(text[start:])["t"]
    live, _ = run_live(57, None)
    for cut in range(start, len(text) + 1):
        reader = LogReader(as_bytes(text[:cut]))
        events = list(reader)
        whole_last = cut >= len(text) - 1  # at most the newline lost
        assert len(events) == reader.events_read == (n_all if whole_last else n_all - 1)
        assert reader.truncated == (start < cut < len(text) - 1)
        assert not reader.complete
        end_t = events[-1].t
        assert end_t == last_t or not whole_last

        fw, summary, raised, reader = run_replay(as_bytes(text[:cut]))
        assert raised is None and summary.ok, (cut, summary.divergence)
        initial = sum(isinstance(e, BaudEvent) and e.initial for e in events)
        assert summary.events_replayed == len(events) - initial and summary.remaining == 0
        assert [r for r in fw.reads if r[0] < end_t] == [r for r in live.reads if r[0] < end_t]
        assert [v for v in fw.values if v[0] < end_t] == [v for v in live.values if v[0] < end_t]


def test_replay_past_the_end_marker_raises_end_of_log(recorded):
    replay = Replay(LogReader(as_bytes(recorded[0])))
    bus = replay.i2c_bus(0)
    replay.uart("gps")
    replay.finish(until_us=-1)  # nothing checked yet
    replay.clock.set(10**9)
    with pytest.raises(ReplayDivergence, match="missing"):
        bus.transfer(CHIP, b"\x00", 1)  # the whole log was skipped
    empty = Replay(LogReader(io.BytesIO(b'{"cqlog": 1}\n{"t": 5, "kind": "end", "events": 0}\n')))
    ebus = empty.i2c_bus(0)
    empty.clock.set(5)
    with pytest.raises(ReplayDivergence, match="extra"):
        ebus.transfer(CHIP, b"", 0)
    past = Replay(LogReader(io.BytesIO(b'{"cqlog": 1}\n{"t": 5, "kind": "end", "events": 0}\n')))
    pbus = past.i2c_bus(0)
    past.clock.set(6)
    with pytest.raises(EndOfLog):
        pbus.transfer(CHIP, b"", 0)
    assert past.done and past.finish().end_of_log_us == 6


# -- the decoder's view -----------------------------------------------------------------------


def test_events_grouped_by_chip_carry_the_measurements(recorded):
    text, live, _ = recorded
    events = [e for e in LogReader(as_bytes(text)) if not isinstance(e, EndEvent)]
    groups = group_by_device(events)
    assert set(groups) == {("i2c", 0, CHIP), ("i2c", 0, ABSENT), ("uart", "gps")}
    reads = [(e.t, e.rd) for e in groups[("i2c", 0, CHIP)] if e.wr == b"\x20" and e.err is None]
    assert reads == [(t, v) for t, name, v in live.values if name == "m" and v is not None]

    def chip_decoder(event):
        if event.wr == b"\x20" and event.rd:
            yield ("m", event.t, int.from_bytes(event.rd, "big"))

    unrouted = Counter()
    out = list(route(events, {("i2c", 0, CHIP): chip_decoder}, unrouted))
    expected = [(t, int.from_bytes(v, "big")) for t, v in reads]
    assert [(t, v) for _, t, v in out] == expected
    # the chip's formula, independently: 7 per ms plus the config register (7)
    assert all(v == (t // 1000 * 7 + 7) & 0xFFFF for t, v in expected if t > 3000)
    assert unrouted[("uart", "gps")] == len(groups[("uart", "gps")])
    assert unrouted[("i2c", 0, ABSENT)] == 1


def test_replay_reads_large_logs_lazily(recorded):
    text = recorded[0]
    pulled = []

    def source():
        for event in LogReader(as_bytes(text)):
            pulled.append(event.t)
            yield event

    replay = Replay(source())
    bus = replay.i2c_bus(0)
    replay.uart("gps")
    replay.clock.set(0)
    assert bus.transfer(CHIP, b"\x00", 1) == b"\xa5"
    # the events at t=0 and the one after them, not the rest of the log
    assert pulled[-1] > 0 and pulled[:-1] == [0] * (len(pulled) - 1)


def test_i2c_error_codes_map_to_the_hal_classes():
    for code, cls in (("nack", I2cNack), ("stuck", I2cBusStuck), ("error", I2cError)):
        replay = Replay([I2cEvent(0, 0, 9, b"", b"", code, 4, "boom")])
        bus = replay.i2c_bus(0)
        with pytest.raises(cls, match="boom") as exc:
            bus.transfer(9, b"", 4)
        assert type(exc.value) is cls


# -- the documentation --------------------------------------------------------------------------


def test_the_documented_examples_are_valid_cqlog():
    import re
    from pathlib import Path

    import pyubx2

    doc = (Path(__file__).resolve().parents[3] / "docs" / "cqlog.md").read_text()
    example = doc.split("## Example")[1].split("```text\n")[1].split("```")[0]
    log = read_log(as_bytes(example))
    assert log.end == EndEvent(20_000, 9) and len(log.events) == 9 and not log.truncated
    prom = [e for e in log.events if isinstance(e, I2cEvent) and e.wr == b"\xa2"]
    assert int.from_bytes(prom[0].rd, "big") == 40127  # C1 of the MS5611 datasheet example
    tx = next(e for e in log.events if isinstance(e, UartEvent) and e.dir == "tx")
    parsed = pyubx2.UBXReader.parse(tx.data)
    assert parsed.identity == "CFG-PRT" and parsed.portID == 1
    rx = [e.data for e in log.events if isinstance(e, UartEvent) and e.dir == "rx"]
    assert b"".join(rx) == b"$GN"
    # every line of the JSON blocks is a header or a valid event
    for block in re.findall(r"```json\n(.*?)```", doc, re.S):
        for line in block.splitlines():
            obj = json.loads(line)
            assert obj.get("cqlog") == 1 or decode_event(obj) is not None, line
