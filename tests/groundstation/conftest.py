"""The fakes the ground station's tests fly against (modelled on the relay's and the
drone's firmware, ``firmware_ref.ground_relay`` and ``firmware_ref.radio``).

corequad-gs send/status end to end, against a fake relay and fake drones in this file.

The fake relay is a thread serving a TCP socket on 127.0.0.1 (an ephemeral port) that speaks
the serial-link frames (docs/fleet-protocol.md §8): RADIO_TX in → TX_STATUS back, the data
handed to every fake drone whose MAC it is for; the drones decode it with protocol.fleet as a
drone would (verify, addressing, replay window, echo freshness) and answer with an ACK;
RADIO_RX out carries their ACKs, 10 Hz telemetry and 1 Hz heartbeats.
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections import Counter

import pytest

from groundstation import cli
from groundstation.service import FleetService, format_address
from groundstation.session import Session, SessionOptions
from protocol import fleet as fp
from protocol import serial_link as sl
from protocol.espnow import BROADCAST_MAC

RELAY_MAC = bytes.fromhex("246f28aa0000")


class FakeDrone:
    """A drone's radio endpoint, reduced to the protocol (§5, §7.1)."""

    def __init__(self, drone_id: int, key: fp.FleetKey, *, refuse=None, epoch: int = 3) -> None:
        self.id = drone_id
        self.key = key
        self.mac = bytes.fromhex(f"246f28{drone_id:06x}")
        self.seq = fp.SequenceCounter(epoch)
        self.window = fp.ReplayWindow(64)
        self.refuse = refuse or {}  # command code -> (result, detail)
        self.mode = 1  # ARMED on the ground
        self.executed: list[fp.Command] = []
        self.answered: dict[int, tuple[int, int]] = {}  # command identity -> first answer
        self.commands: list[tuple[bytes, fp.FleetPacket]] = []  # (dest MAC, packet) heard
        self.ground_epochs: set[int] = set()
        self.rejected: Counter[str] = Counter()

    def _rx(self, payload) -> sl.RadioRx:
        data = fp.encode_packet(
            self.key, payload, src=self.id, dst=0, seq=self.seq.next(), echo=self.window.highest(0)
        )
        return sl.RadioRx(
            src_mac=self.mac, dst_mac=RELAY_MAC, rssi_dbm=-40 - self.id, rx_time_us=0, data=data
        )

    def telemetry(self) -> sl.RadioRx:
        flying = self.mode in (2, 3, 4)
        return self._rx(
            fp.Telemetry(
                mode=self.mode, gnss_fix=3, satellites=9 + self.id, battery_percent=80,
                battery_mv=11_000 + self.id, north_mm=1000 * self.id, east_mm=-500,
                down_mm=-2000 if flying else 0, vn_mm_s=0, ve_mm_s=0, vd_mm_s=0, roll_cdeg=0,
                pitch_cdeg=0, yaw_cdeg=100 * self.id, health=0, rssi_dbm=-50, link_quality=100,
                ground_age_ms=100, uptime_ms=5000,
            )
        )  # fmt: skip

    def heartbeat(self) -> sl.RadioRx:
        return self._rx(
            fp.Heartbeat(
                mode=self.mode, fw_major=1, fw_minor=2, fw_patch=3, health=0, uptime_ms=5000,
                link_rssi_dbm=-50, link_quality=100, home_lat_e7=fp.HOME_UNKNOWN,
                home_lon_e7=fp.HOME_UNKNOWN, home_alt_mm=fp.HOME_UNKNOWN,
            )
        )  # fmt: skip

    def receive(self, dest_mac: bytes, data: bytes) -> list[sl.RadioRx]:
        if dest_mac not in (self.mac, BROADCAST_MAC):
            return []
        verdict = fp.verify(data, self.key)
        if not verdict.ok:
            self.rejected[verdict.reason] += 1
            return []
        p = verdict.packet
        reason = fp.check_addressing(p, self.id) or self.window.accept(0, p.seq)
        if reason is not None:
            self.rejected[reason] += 1
            return []
        self.ground_epochs.add(p.epoch)
        if p.type != fp.COMMAND:
            return []
        self.commands.append((dest_mac, p))
        cmd = p.payload
        fresh = fp.check_echo(p.echo, self.seq.last)
        identity = cmd.original_seq or p.seq  # as firmware_ref.radio: executed once
        if identity in self.answered:
            result, detail = self.answered[identity]  # a retransmission: the first answer
        elif fresh is not None and cmd.command not in fp.FRESH_ECHO_EXEMPT:
            result, detail = fp.STALE_COMMAND, fp.STALE_DETAIL[fresh]
        elif cmd.command in self.refuse:
            result, detail = self.refuse[cmd.command]
        elif cmd.command in (fp.TAKEOFF, fp.GOTO, fp.MISSION_START) and self.mode == 0:
            result, detail = fp.NOT_ARMED, 0  # as the commander: arm first
        elif cmd.command == fp.MISSION_START and self.mode in (1, 9):
            result, detail = fp.NOT_FLYING, 0  # as the commander: a mission starts in the air
        else:
            result, detail = fp.ACCEPTED, 0
            self.executed.append(cmd)
            if cmd.command not in (fp.MISSION_UPLOAD, fp.PING):  # stored / answered only
                self.mode = {fp.TAKEOFF: 3, fp.LAND: 5, fp.ABORT: 6, fp.GOTO: 4,
                             fp.MISSION_START: 8}.get(cmd.command, 1)  # fmt: skip
        if result != fp.STALE_COMMAND:
            self.answered.setdefault(identity, (result, detail))
        ack = fp.Ack(command_seq=p.seq, command=cmd.command, result=result, detail=detail)
        return [self._rx(ack)]


class FakeRelay:
    """The ground ESP32 behind a TCP socket on 127.0.0.1 (one connection at a time)."""

    def __init__(self, drones, *, drop_on_command: int = 0, garbage: bool = False) -> None:
        self.drones = drones
        self.drop_on_command = drop_on_command  # connections to cut when a COMMAND comes
        self.garbage = garbage
        self.rng = random.Random(1)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.url = f"socket://127.0.0.1:{self.server.getsockname()[1]}"
        self.radio_tx: list[tuple[bytes, fp.FleetPacket | None]] = []
        self.connections = 0
        self.conn: socket.socket | None = None
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeRelay:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)
        self.server.close()

    def kick(self) -> None:
        """Drop the current connection (the USB cable pulled)."""
        self._kick.set()

    def _send(self, frame) -> None:
        self._send_bytes(frame.to_bytes())

    def _send_bytes(self, data: bytes) -> None:
        if self.conn is None:
            return
        try:
            self.conn.sendall(data)
        except OSError:
            self._drop()

    def _drop(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def _status(self, flags: int) -> sl.RelayStatus:
        return sl.RelayStatus(
            link_version=1, fw_major=1, fw_minor=0, fw_patch=0, mac=RELAY_MAC, channel=6,
            espnow_version=1, peer_count=1 + len(self.drones), flags=flags, uptime_ms=1000,
            rx_packets=0, tx_packets=len(self.radio_tx), tx_failures=0, serial_errors=0,
        )  # fmt: skip

    def _run(self) -> None:
        parser = sl.SerialLinkParser()
        next_telemetry, tick = 0.0, 0
        while not self._stop.is_set():
            if self._kick.is_set():
                self._kick.clear()
                self._drop()
            socks = [self.server] + ([self.conn] if self.conn else [])
            readable, _, _ = select.select(socks, [], [], 0.01)
            if self.server in readable:
                new, _ = self.server.accept()
                new.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a UART has no Nagle
                self._drop()
                self.conn, parser = new, sl.SerialLinkParser()
                self.connections += 1
                # like an ESP32 reset by the port opening: a moment of boot, then the BOOT
                # status (pyserial flushes what arrives while it opens the port)
                time.sleep(0.05)
                self._send_bytes(b"\x00")
                self._send(self._status(sl.RELAY_STATUS_BOOT))
                next_telemetry, tick = 0.0, 0
            elif self.conn is not None and self.conn in readable:
                try:
                    data = self.conn.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    self._drop()
                    continue
                for frame in parser.feed(data):
                    self._handle(frame)
                    if self.conn is None:
                        break
            now = time.monotonic()
            if self.conn is not None and now >= next_telemetry:
                next_telemetry, tick = now + 0.1, tick + 1
                for drone in self.drones:
                    self._send(drone.telemetry())
                    if tick % 10 == 1:
                        self._send(drone.heartbeat())
                if self.garbage:
                    self._send_garbage()

    def _send_garbage(self) -> None:
        rng = self.rng
        self._send_bytes(bytes(rng.randrange(256) for _ in range(rng.randint(0, 300))))
        self._send_bytes(b"\x00")
        data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 300)))
        self._send(sl.RadioRx(src_mac=b"\x02" * 6, dst_mac=RELAY_MAC, rssi_dbm=-90,
                              rx_time_us=rng.randrange(1 << 32), data=data))  # fmt: skip
        frame = bytearray(self.drones[0].telemetry().to_bytes()) if self.drones else bytearray()
        if frame:
            frame[rng.randrange(len(frame) - 1)] ^= 1 << rng.randrange(8)  # a corrupted frame
            self._send_bytes(bytes(frame))

    def _handle(self, frame) -> None:
        if isinstance(frame, sl.StatusRequest):
            self._send(self._status(0))
            return
        if not isinstance(frame, sl.RadioTx):
            return
        try:
            packet = fp.decode_unverified(frame.data)
        except fp.FleetFormatError:
            packet = None
        if packet is not None and packet.type == fp.COMMAND and self.drop_on_command > 0:
            self.drop_on_command -= 1
            self._drop()  # lost with the connection, never on the air
            return
        self.radio_tx.append((frame.dest_mac, packet))
        self._send(sl.TxStatus(handle=frame.handle, status=sl.TX_SUCCESS, esp_err=0))
        for drone in self.drones:
            for reply in drone.receive(frame.dest_mac, frame.data):
                self._send(reply)

    def commands(self) -> list[tuple[bytes, fp.FleetPacket]]:
        return [(mac, p) for mac, p in self.radio_tx if p is not None and p.type == fp.COMMAND]


@pytest.fixture
def key_file(tmp_path, capsys):
    """A fleet key file written by ``corequad-gs keygen``."""
    path = tmp_path / "fleet.key"
    assert cli.main(["keygen", "--out", str(path)]) == 0
    capsys.readouterr()
    return path


@pytest.fixture(autouse=True)
def no_ground_service(monkeypatch):
    """No test reaches a corequad-gs serve that happens to run on this machine: the tools'
    default service address is a loopback port nobody listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("CQ_GS_SERVICE", f"127.0.0.1:{port}")


@pytest.fixture
def fake_drone() -> type[FakeDrone]:
    """The fake drone: ``fake_drone(drone_id, key, refuse={code: (result, detail)})``."""
    return FakeDrone


@pytest.fixture
def fake_relay() -> type[FakeRelay]:
    """The fake relay on a loopback TCP port: ``with fake_relay(drones) as relay: relay.url``."""
    return FakeRelay


class RunningService:
    """A FleetService on an ephemeral loopback port, its loop in a thread."""

    def __init__(self, relay_url: str, key_file, log_path, **session_kw) -> None:
        options = SessionOptions(port=relay_url, key=str(key_file), log=str(log_path))
        self.session = Session(options, "serve", warn_events=False, **session_kw)
        self.service = FleetService(self.session.gs, ("127.0.0.1", 0), log=self.session.log.write)
        self.service.open()
        self.address = self.service.address
        self.text = format_address(self.address)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.service.run, args=(self._stop.is_set,))

    def __enter__(self) -> RunningService:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)
        self.service.close()
        self.session.close()


@pytest.fixture
def running_service() -> type[RunningService]:
    """``running_service(relay_url, key_file, log_path)``: a `corequad-gs serve` (session and
    FleetService on an ephemeral loopback port) with its loop in a thread, as a context
    manager; ``.address``/``.text`` is where its clients connect."""
    return RunningService
