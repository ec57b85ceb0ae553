"""The ground relay firmware: serial link ↔ ESP-NOW, end to end on the simulated air and a
simulated UART with byte timing (docs/fleet-protocol.md §8.4)."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_ref.ground_relay import (
    DEFAULT_CHANNEL,
    NVS_CHANNEL_KEY,
    STATUS_INTERVAL_US,
    GroundRelay,
    esp_err_code,
)
from firmware_ref.hal import Radio, RadioError, RadioFrame, Uart
from protocol import serial_link as sl
from protocol.espnow import (
    BROADCAST_MAC,
    ESP_ERR_ESPNOW_ARG,
    ESP_ERR_ESPNOW_FULL,
    ESP_ERR_ESPNOW_NOT_FOUND,
    ESP_FAIL,
    ESP_NOW_MAX_TOTAL_PEER_NUM,
    ESP_OK,
)
from sim_bridge.devices.uart import UartLink
from sim_bridge.links.air import Air
from sim_bridge.world.clock import SimClock

GROUND_MAC = bytes.fromhex("246f28000001")
BAUD = 921600


def drone_mac(i: int) -> bytes:
    return bytes.fromhex("246f2810") + i.to_bytes(2, "big")


class DictNvs:
    def __init__(self, values: dict[str, bytes] | None = None) -> None:
        self.values = dict(values or {})

    def get(self, key: str) -> bytes | None:
        return self.values.get(key)

    def set(self, key: str, value: bytes) -> None:
        self.values[key] = bytes(value)


class Bench:
    """The relay on the air with a laptop on its serial line; time in 1 ms steps."""

    def __init__(self, *, nvs=None, radio=None, air_kwargs=None, **relay_kwargs) -> None:
        self.clock = SimClock()
        kwargs = {"seed": 3, "rssi_noise_db": 0.0}
        kwargs.update(air_kwargs or {})
        self.air = Air(clock=self.clock, **kwargs)
        self.ground = radio if radio is not None else self.air.radio(GROUND_MAC)
        self.line = UartLink(self.clock, BAUD, BAUD, host_buffer=8192, device_buffer=65536)
        self.relay = GroundRelay(self.line.host, self.ground, nvs, **relay_kwargs)
        self.parser = sl.SerialLinkParser()
        self.frames: list = []  # what the laptop received
        self.drones: dict[bytes, object] = {}
        self.heard: dict[bytes, list] = {}  # drone MAC → packets it received

    def drone(self, i: int, position=None, channel: int = DEFAULT_CHANNEL):
        radio = self.air.radio(drone_mac(i), position, channel=channel)
        self.drones[radio.mac] = radio
        self.heard[radio.mac] = []
        return radio

    def laptop_send(self, *frames) -> None:
        self.line.device.write(b"".join(f.to_bytes() for f in frames))

    def run(self, ms: int) -> None:
        for _ in range(ms):
            self.clock.advance(1000)
            self.relay.update(self.clock.now_us())
            for mac, radio in self.drones.items():
                self.heard[mac] += radio.receive()
                radio.sent()
            self.frames += self.parser.feed(self.line.device.read(65536))

    def of(self, cls) -> list:
        return [f for f in self.frames if isinstance(f, cls)]


def test_boot_sends_a_delimiter_then_a_boot_status_then_one_a_second():
    bench = Bench()
    bench.clock.advance(1000)
    bench.relay.update(bench.clock.now_us())
    bench.clock.advance(5000)
    raw = bench.line.device.read(65536)
    assert raw[0] == 0x00  # flushes any partial frame the laptop holds
    bench.frames += bench.parser.feed(raw)
    status = bench.frames[0]
    assert isinstance(status, sl.RelayStatus)
    assert status.flags == sl.RELAY_STATUS_BOOT
    assert status.mac == GROUND_MAC
    assert status.channel == DEFAULT_CHANNEL
    assert status.peer_count == 1  # the broadcast peer
    assert status.link_version == sl.SERIAL_LINK_VERSION
    assert status.uptime_ms == 0
    assert bench.ground.peers == [BROADCAST_MAC]

    bench.run(3095)
    statuses = bench.of(sl.RelayStatus)
    assert [s.flags for s in statuses] == [sl.RELAY_STATUS_BOOT, 0, 0, 0]
    assert [s.uptime_ms for s in statuses] == [0, 1000, 2000, 3000]  # boot at t = 1 ms
    assert STATUS_INTERVAL_US == 1_000_000


def test_boot_takes_the_stored_channel_and_rejects_a_bad_one():
    bench = Bench(nvs=DictNvs({NVS_CHANNEL_KEY: b"\x06"}))
    bench.run(2)
    assert bench.of(sl.RelayStatus)[0].channel == 6
    assert bench.ground.channel == 6

    bad = Bench(nvs=DictNvs({NVS_CHANNEL_KEY: b"\x0f"}))
    bad.run(2)
    assert bad.of(sl.RelayStatus)[0].channel == DEFAULT_CHANNEL
    assert any(f.level == sl.LOG_WARNING and "invalid" in f.text for f in bad.of(sl.Log))


def test_radio_tx_reaches_the_drone_and_is_acknowledged():
    bench = Bench()
    a, b = bench.drone(1), bench.drone(2)
    body = bytes(range(90))
    bench.laptop_send(sl.RadioTx(handle=0xBEEF, dest_mac=a.mac, data=body))
    bench.run(30)
    assert [(f.src, f.data) for f in bench.heard[a.mac]] == [(GROUND_MAC, body)]
    assert bench.heard[b.mac] == []  # a unicast is for its destination only
    assert [(s.handle, s.status, s.esp_err) for s in bench.of(sl.TxStatus)] == [
        (0xBEEF, sl.TX_SUCCESS, ESP_OK)
    ]
    assert a.mac in bench.relay.peers


def test_broadcast_reaches_every_drone():
    bench = Bench()
    drones = [bench.drone(i) for i in range(5)]
    bench.laptop_send(sl.RadioTx(handle=1, dest_mac=BROADCAST_MAC, data=b"abort all"))
    bench.run(30)
    for d in drones:
        assert [f.data for f in bench.heard[d.mac]] == [b"abort all"]
        assert bench.heard[d.mac][0].dst == BROADCAST_MAC
    assert [(s.handle, s.status) for s in bench.of(sl.TxStatus)] == [(1, sl.TX_SUCCESS)]
    assert bench.relay.peers == []  # broadcast needs no unicast peer


def test_drone_packets_go_up_as_radio_rx_with_mac_and_rssi():
    bench = Bench()
    near = bench.drone(1, position=lambda: (0.0, 0.0, 0.0))
    far = bench.drone(2, position=lambda: (30.0, 40.0, 0.0))  # 50 m from the relay
    bench.ground.position_fn = lambda: (0.0, 0.0, 1.0)  # 1 m from `near`
    for d in (near, far):
        d.add_peer(GROUND_MAC)
        d.add_peer(BROADCAST_MAC)
    near.send(GROUND_MAC, b"telemetry near")
    bench.run(20)
    far.send(BROADCAST_MAC, b"hello from far")
    t_far = bench.clock.now_us()
    bench.run(20)
    rx = bench.of(sl.RadioRx)
    assert [(f.src_mac, f.dst_mac, f.data) for f in rx] == [
        (near.mac, GROUND_MAC, b"telemetry near"),
        (far.mac, BROADCAST_MAC, b"hello from far"),
    ]
    assert rx[0].rssi_dbm == -40  # noise off: the model at 1 m
    expected_far = round(bench.air.expected_rssi((30**2 + 40**2 + 1) ** 0.5))
    assert rx[1].rssi_dbm == expected_far
    assert rx[1].rssi_dbm < rx[0].rssi_dbm
    # the receive time is the relay's µs clock when the last bit arrived: after the send
    # plus the stack latency and the frame's air time, before it was polled
    assert t_far + 4000 < rx[1].rx_time_us <= t_far + 20_000
    bench.laptop_send(sl.StatusRequest())
    bench.run(5)
    assert bench.of(sl.RelayStatus)[-1].rx_packets == 2


def test_tx_status_in_order_with_delivery_failures():
    bench = Bench()
    near = bench.drone(1)
    far = bench.drone(2, position=lambda: (1000.0, 0.0, 0.0))  # far below the sensitivity
    bench.ground.position_fn = lambda: (0.0, 0.0, 0.0)
    near.position_fn = lambda: (5.0, 0.0, 0.0)
    ghost = drone_mac(99)  # no such radio on the air
    requests = [
        (1, near.mac),
        (2, far.mac),
        (3, BROADCAST_MAC),
        (4, ghost),
        (5, near.mac),
        (6, far.mac),
    ]
    bench.laptop_send(*(sl.RadioTx(handle=h, dest_mac=m, data=b"x%d" % h) for h, m in requests))
    bench.run(200)
    statuses = bench.of(sl.TxStatus)
    assert [s.handle for s in statuses] == [1, 2, 3, 4, 5, 6]
    assert [s.status for s in statuses] == [
        sl.TX_SUCCESS,
        sl.TX_FAIL,
        sl.TX_SUCCESS,
        sl.TX_FAIL,
        sl.TX_SUCCESS,
        sl.TX_FAIL,
    ]
    assert all(s.esp_err == ESP_OK for s in statuses)
    assert [f.data for f in bench.heard[near.mac]] == [b"x1", b"x3", b"x5"]
    assert bench.heard[far.mac] == []
    bench.laptop_send(sl.StatusRequest())
    bench.run(5)
    status = bench.of(sl.RelayStatus)[-1]
    assert (status.tx_packets, status.tx_failures) == (6, 3)


def test_one_send_in_flight_at_a_time():
    bench = Bench()
    d = bench.drone(1)
    sends = []
    original = bench.ground.send

    def spy(mac, data):
        sends.append((bench.clock.now_us(), bench.ground.pending))
        original(mac, data)

    bench.ground.send = spy
    bench.laptop_send(*(sl.RadioTx(handle=h, dest_mac=d.mac, data=b"p") for h in range(8)))
    bench.run(150)
    assert len(sends) == 8
    assert all(pending == 0 for _, pending in sends)  # the previous callback had come
    assert len(bench.heard[d.mac]) == 8


def test_peer_table_lru_with_25_drones():
    bench = Bench()
    drones = [bench.drone(i) for i in range(25)]
    peak = 0
    for i, d in enumerate(drones):
        bench.laptop_send(sl.RadioTx(handle=i, dest_mac=d.mac, data=b"hb"))
        for _ in range(15):
            bench.run(1)
            peak = max(peak, len(bench.ground.peers), bench.relay.peer_count)
    assert peak == ESP_NOW_MAX_TOTAL_PEER_NUM
    assert all(len(bench.heard[d.mac]) == 1 for d in drones)  # more than 19 drones work
    assert [s.status for s in bench.of(sl.TxStatus)] == [sl.TX_SUCCESS] * 25
    assert bench.relay.stats["peer_evictions"] == 25 - 19
    assert bench.relay.peers == [d.mac for d in drones[6:]]
    assert set(bench.ground.peers) == {BROADCAST_MAC, *bench.relay.peers}

    # use drone 10, then a new one: the least recently used (drone 6) goes, not drone 10
    bench.laptop_send(sl.RadioTx(handle=100, dest_mac=drones[10].mac, data=b"again"))
    bench.run(15)
    bench.laptop_send(sl.RadioTx(handle=101, dest_mac=drones[0].mac, data=b"back"))
    bench.run(15)
    assert drones[10].mac in bench.relay.peers
    assert drones[6].mac not in bench.relay.peers
    assert bench.relay.peers[-2:] == [drones[10].mac, drones[0].mac]
    assert [f.data for f in bench.heard[drones[0].mac]] == [b"hb", b"back"]
    bench.laptop_send(sl.StatusRequest())
    bench.run(3)
    assert bench.of(sl.RelayStatus)[-1].peer_count == ESP_NOW_MAX_TOTAL_PEER_NUM


def test_queue_full_answers_in_order():
    bench = Bench(tx_queue_len=4)
    d = bench.drone(1)
    bench.laptop_send(*(sl.RadioTx(handle=h, dest_mac=d.mac, data=b"q") for h in range(10)))
    bench.clock.advance(5000)  # every byte is in the relay's buffer before it reads
    bench.run(100)
    statuses = bench.of(sl.TxStatus)
    assert [s.handle for s in statuses] == list(range(10))
    assert [s.status for s in statuses] == [sl.TX_SUCCESS] * 4 + [sl.TX_QUEUE_FULL] * 6
    assert len(bench.heard[d.mac]) == 4
    assert bench.relay.stats["queue_full"] == 6
    assert bench.relay.stats["reordered"] == 0


def test_queue_full_past_the_verdict_backlog_answers_at_once():
    bench = Bench(tx_queue_len=4, verdict_backlog=2)
    d = bench.drone(1)
    bench.laptop_send(*(sl.RadioTx(handle=h, dest_mac=d.mac, data=b"q") for h in range(10)))
    bench.clock.advance(5000)
    bench.run(100)
    statuses = bench.of(sl.TxStatus)
    assert [s.handle for s in statuses] == [6, 7, 8, 9, 0, 1, 2, 3, 4, 5]
    assert [s.status for s in statuses[:4]] == [sl.TX_QUEUE_FULL] * 4
    assert bench.relay.stats["reordered"] == 4


def test_status_request_reports_the_counters():
    bench = Bench()
    d = bench.drone(1)
    d.add_peer(GROUND_MAC)
    bench.run(2)
    bench.line.device.write(b"\x55\x66\x77\x00")  # a corrupted frame
    bench.laptop_send(sl.TxStatus(handle=1, status=0, esp_err=0))  # wrong direction
    bench.laptop_send(sl.RadioTx(handle=1, dest_mac=d.mac, data=b"a"))
    bench.laptop_send(sl.RadioTx(handle=2, dest_mac=drone_mac(77), data=b"b"))
    d.send(GROUND_MAC, b"up")
    bench.run(50)
    before = len(bench.of(sl.RelayStatus))
    bench.laptop_send(sl.StatusRequest())
    bench.run(3)
    statuses = bench.of(sl.RelayStatus)
    assert len(statuses) == before + 1
    s = statuses[-1]
    assert s.flags == 0
    assert (s.rx_packets, s.tx_packets, s.tx_failures, s.serial_errors) == (1, 2, 1, 2)
    assert s.peer_count == 3  # broadcast and two unicast
    assert s.uptime_ms == 53 - 1  # booted at 1 ms, the request read at 53 ms
    assert (s.fw_major, s.fw_minor, s.fw_patch) == (1, 0, 0)


def test_set_channel_moves_the_relay_stores_it_and_keeps_the_peers():
    nvs = DictNvs()
    bench = Bench(nvs=nvs)
    d = bench.drone(1, channel=6)
    bench.laptop_send(sl.RadioTx(handle=1, dest_mac=d.mac, data=b"on 1"))
    bench.run(40)
    assert bench.of(sl.TxStatus)[-1].status == sl.TX_FAIL  # the drone is on channel 6
    bench.laptop_send(sl.SetChannel(channel=6))
    bench.run(3)
    status = bench.of(sl.RelayStatus)[-1]
    assert status.channel == 6 and status.peer_count == 2
    assert bench.ground.channel == 6
    assert nvs.values[NVS_CHANNEL_KEY] == b"\x06"
    assert set(bench.ground.peers) == {BROADCAST_MAC, d.mac}
    bench.laptop_send(sl.RadioTx(handle=2, dest_mac=d.mac, data=b"on 6"))
    bench.run(30)
    assert bench.of(sl.TxStatus)[-1].status == sl.TX_SUCCESS
    assert [f.data for f in bench.heard[d.mac]] == [b"on 6"]

    reboot = Bench(nvs=nvs)  # the channel survives a reboot
    reboot.run(2)
    assert reboot.of(sl.RelayStatus)[0].channel == 6


def test_send_errors_and_peer_errors_are_reported():
    bench = Bench()
    d = bench.drone(1)
    bench.laptop_send(sl.RadioTx(handle=1, dest_mac=d.mac, data=bytes(251)))  # v1.0: 250 max
    bench.laptop_send(sl.RadioTx(handle=2, dest_mac=d.mac, data=bytes(250)))
    bench.run(40)
    statuses = bench.of(sl.TxStatus)
    assert [(s.handle, s.status, s.esp_err) for s in statuses] == [
        (1, sl.TX_SEND_ERROR, ESP_ERR_ESPNOW_ARG),
        (2, sl.TX_SUCCESS, ESP_OK),
    ]

    # a radio whose peer table another party filled: adding the destination fails
    crowded = Bench()
    for i in range(ESP_NOW_MAX_TOTAL_PEER_NUM):
        crowded.ground.add_peer(drone_mac(200 + i))
    target = crowded.drone(1)
    crowded.laptop_send(sl.RadioTx(handle=9, dest_mac=target.mac, data=b"x"))
    crowded.run(20)
    assert [(s.handle, s.status, s.esp_err) for s in crowded.of(sl.TxStatus)] == [
        (9, sl.TX_PEER_ERROR, ESP_ERR_ESPNOW_FULL)
    ]
    assert any(f.level == sl.LOG_ERROR and "broadcast" in f.text for f in crowded.of(sl.Log))
    assert esp_err_code("ESP_ERR_ESPNOW_NOT_FOUND") == ESP_ERR_ESPNOW_NOT_FOUND
    assert esp_err_code("NO_SUCH_THING") == ESP_FAIL


# -- fakes for what the air cannot do: a callback that never comes, arbitrary packets ------


class MemUart:
    """A Uart without timing: what the test puts in ``inbox`` is read at once."""

    def __init__(self) -> None:
        self.inbox = bytearray()
        self.outbox = bytearray()

    def read(self, max_bytes: int = 4096) -> bytes:
        out = bytes(self.inbox[:max_bytes])
        del self.inbox[:max_bytes]
        return out

    def write(self, data: bytes) -> None:
        self.outbox += data

    @property
    def baudrate(self) -> int:
        return BAUD

    def set_baudrate(self, baud: int) -> None:
        pass


class ScriptedRadio:
    """A Radio whose received packets and send callbacks the test provides."""

    def __init__(self) -> None:
        self.inbox: list = []
        self.callbacks: list[tuple[bytes, bool]] = []
        self.sends: list[tuple[bytes, bytes]] = []
        self.peer_set: set[bytes] = set()

    @property
    def mac(self) -> bytes:
        return GROUND_MAC

    def add_peer(self, mac: bytes, channel: int = 0) -> None:
        if mac in self.peer_set:
            raise RadioError("ESP_ERR_ESPNOW_EXIST")
        self.peer_set.add(mac)

    def del_peer(self, mac: bytes) -> None:
        self.peer_set.discard(mac)

    def send(self, mac: bytes, data: bytes) -> None:
        self.sends.append((mac, data))

    def receive(self) -> list:
        out, self.inbox = self.inbox, []
        return out

    def sent(self) -> list[tuple[bytes, bool]]:
        out, self.callbacks = self.callbacks, []
        return out


def test_the_fakes_are_hal_implementations():
    assert isinstance(ScriptedRadio(), Radio)
    assert isinstance(MemUart(), Uart)
    bench = Bench()
    assert isinstance(bench.ground, Radio)
    assert isinstance(bench.line.host, Uart)


def test_a_missing_send_callback_times_out_and_a_late_one_is_discarded():
    uart, radio = MemUart(), ScriptedRadio()
    relay = GroundRelay(uart, radio, send_timeout_us=100_000)
    parser = sl.SerialLinkParser()
    uart.inbox += sl.RadioTx(handle=1, dest_mac=drone_mac(1), data=b"a").to_bytes()
    uart.inbox += sl.RadioTx(handle=2, dest_mac=drone_mac(2), data=b"b").to_bytes()
    relay.update(0)
    assert len(radio.sends) == 1
    relay.update(99_999)
    assert len(radio.sends) == 1  # still waiting for the callback
    relay.update(100_000)
    assert [m for m, _ in radio.sends] == [drone_mac(1), drone_mac(2)]
    radio.callbacks = [(drone_mac(1), True)]  # the late one: not for request 2
    relay.update(100_500)
    assert relay.in_flight
    radio.callbacks = [(drone_mac(2), True)]
    relay.update(101_000)
    statuses = [f for f in parser.feed(bytes(uart.outbox)) if isinstance(f, sl.TxStatus)]
    assert [(s.handle, s.status) for s in statuses] == [(1, sl.TX_FAIL), (2, sl.TX_SUCCESS)]
    assert relay.stats["send_timeouts"] == 1
    radio.callbacks = [(drone_mac(3), True)]  # nothing in flight
    relay.update(102_000)
    assert relay.stats["stray_callbacks"] == 1


def test_unparseable_radio_frames_are_counted_not_forwarded():
    uart, radio = MemUart(), ScriptedRadio()
    relay = GroundRelay(uart, radio)
    radio.inbox = [
        RadioFrame(b"\x01\x02", b"short mac", -50),
        RadioFrame(drone_mac(1), bytes(sl.MAX_RADIO_DATA + 1), -50),
        "not a frame",
        RadioFrame(drone_mac(1), b"fine", -300),  # RSSI clamped to the i8 range
    ]
    relay.update(0)
    rx = [f for f in sl.SerialLinkParser().feed(bytes(uart.outbox)) if isinstance(f, sl.RadioRx)]
    assert [(f.data, f.rssi_dbm, f.dst_mac) for f in rx] == [(b"fine", -128, GROUND_MAC)]
    assert relay.stats["rx_dropped"] == 3
    assert relay.stats["rx_packets"] == 4


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chunks=st.lists(st.binary(max_size=400), max_size=8))
def test_random_serial_bytes_never_raise_and_the_link_recovers(chunks):
    uart, radio = MemUart(), ScriptedRadio()
    relay = GroundRelay(uart, radio)
    t = acked = 0
    for chunk in chunks:
        uart.inbox += chunk
        t += 1000
        relay.update(t)
        radio.callbacks = [(m, True) for m, _ in radio.sends[acked:]]
        acked = len(radio.sends)
    for _ in range(3):  # let whatever random RADIO_TX got through finish
        t += 2_000_000
        relay.update(t)
    radio.sends.clear()
    uart.inbox += b"\x00" + sl.RadioTx(handle=4242, dest_mac=drone_mac(5), data=b"ok").to_bytes()
    relay.update(t + 1000)
    assert radio.sends == [(drone_mac(5), b"ok")]
    radio.callbacks = [(drone_mac(5), True)]
    uart.outbox.clear()
    relay.update(t + 2000)
    statuses = [
        f for f in sl.SerialLinkParser().feed(bytes(uart.outbox)) if isinstance(f, sl.TxStatus)
    ]
    assert [(s.handle, s.status) for s in statuses] == [(4242, sl.TX_SUCCESS)]


@settings(max_examples=150, deadline=None)
@given(
    packets=st.lists(
        st.tuples(
            st.binary(min_size=6, max_size=6), st.binary(max_size=300), st.integers(-200, 200)
        ),
        max_size=6,
    )
)
def test_random_radio_packets_never_raise_and_all_go_up(packets):
    uart, radio = MemUart(), ScriptedRadio()
    relay = GroundRelay(uart, radio)
    radio.inbox = [RadioFrame(src, data, rssi) for src, data, rssi in packets]
    relay.update(123)
    parser = sl.SerialLinkParser()
    rx = [f for f in parser.feed(bytes(uart.outbox)) if isinstance(f, sl.RadioRx)]
    assert [(f.src_mac, f.data, f.rssi_dbm) for f in rx] == [
        (src, data, max(-128, min(127, rssi))) for src, data, rssi in packets
    ]
    assert all(f.rx_time_us == 123 for f in rx)
    assert parser.stats.dropped["malformed"] == 0


@settings(max_examples=40, deadline=None)
@given(
    sizes=st.lists(st.integers(0, 300), min_size=1, max_size=5),
    seed=st.integers(0, 2**16),
)
def test_random_packets_over_the_air_reach_the_laptop(sizes, seed):
    bench = Bench(air_kwargs={"seed": seed})
    v2 = bench.air.radio(drone_mac(2), espnow_version=2)  # may send up to 1470 bytes
    v2.add_peer(GROUND_MAC)
    sent = []
    for n in sizes:
        data = bytes((seed + i) & 0xFF for i in range(n))
        try:
            v2.send(GROUND_MAC, data)
        except RadioError:
            continue  # NO_MEM is not expected here, but the relay does not care
        sent.append(data)
        bench.run(4)
    bench.run(30)
    # the ground radio is ESP-NOW v1.0: it drops bodies above 250 bytes, as a real one does
    assert [f.data for f in bench.of(sl.RadioRx)] == [d for d in sent if len(d) <= 250]
