"""firmware_ref.radio: the drone's fleet endpoint, driven by a ground station built from
protocol.fleet, over a fake ESP-NOW radio and NVS, with a real Firmware (and a vertical
point-mass plant where the drone has to fly).

Security: ≥ 10,000 each of forged, altered, replayed and foreign-fleet packets are rejected
under the reason the pipeline of docs/fleet-protocol.md §5 gives them, answer nothing and
change nothing; random frames of 0–300 bytes never raise.
"""

from __future__ import annotations

import itertools
import math
import random
from collections import Counter
from functools import lru_cache
from types import SimpleNamespace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref import radio as rd
from firmware_ref import units
from firmware_ref.commander import LINK_NEVER, Failsafe, Mode, Result
from firmware_ref.drivers.base import Health
from firmware_ref.drivers.neo_m8 import GnssFix, make_home
from firmware_ref.firmware import Firmware
from firmware_ref.hal import Nvs, Radio, RadioError, RadioFrame
from firmware_ref.params import Params
from firmware_ref.radio import EPOCH_NVS_KEY, KEY_NVS_KEY, RadioEndpoint
from protocol import fleet
from protocol.espnow import BROADCAST_MAC
from protocol.fleet import (
    ACK,
    BROADCAST_ID,
    GROUND_STATION_ID,
    HEARTBEAT,
    TELEMETRY,
    Command,
    FleetKey,
    Heartbeat,
    ReplayWindow,
    SequenceCounter,
    Telemetry,
    check_addressing,
    check_epoch,
    decode_unverified,
    encode_packet,
    verify,
)

Q, F = fx.from_float, fx.to_float
KEY_BYTES = bytes(range(1, 33))
KEY = FleetKey(KEY_BYTES)
OTHER_KEY = FleetKey(bytes(range(101, 133)))
GS_MAC = bytes.fromhex("240ac4000001")
ATTACKER_MAC = bytes.fromhex("0a0000000bad")
DRONE_MAC = bytes.fromhex("240ac4000101")
GS_EPOCH = 1_700_000_000
DRONE = 1
GS = GROUND_STATION_ID
MS = 1000
S = 1_000_000
H = fleet.HEALTH_BITS


# -- the fakes ---------------------------------------------------------------------------------


class FakeNvs:
    """A dict that logs every commit."""

    def __init__(self, values: dict | None = None) -> None:
        self.values = dict(values or {})
        self.log: list = []

    def get(self, key: str) -> bytes | None:
        return self.values.get(key)

    def set(self, key: str, value: bytes) -> None:
        self.values[key] = bytes(value)
        self.log.append(("nvs", key, bytes(value)))


class FakeRadio:
    """ESP-NOW as esp_now.h describes it: a peer table of 20, sends only to peers, at most
    250 bytes; what is sent lands in ``outbox`` (and its callback in ``sent``)."""

    def __init__(self, log: list, max_peers: int = 20) -> None:
        self.log = log
        self.max_peers = max_peers
        self.peers: list[bytes] = []
        self.inbox: list[RadioFrame] = []
        self.outbox: list[tuple[bytes, bytes]] = []
        self.callbacks: list[tuple[bytes, bool]] = []
        self.send_error: str | None = None
        self.delivered = True  # the MAC-layer outcome reported by the callback

    @property
    def mac(self) -> bytes:
        return DRONE_MAC

    def add_peer(self, mac: bytes, channel: int = 0) -> None:
        if mac in self.peers:
            raise RadioError("ESP_ERR_ESPNOW_EXIST")
        if len(self.peers) >= self.max_peers:
            raise RadioError("ESP_ERR_ESPNOW_FULL")
        self.peers.append(bytes(mac))
        self.log.append(("add_peer", bytes(mac)))

    def del_peer(self, mac: bytes) -> None:
        if mac not in self.peers:
            raise RadioError("ESP_ERR_ESPNOW_NOT_FOUND")
        self.peers.remove(mac)
        self.log.append(("del_peer", bytes(mac)))

    def send(self, mac: bytes, data: bytes) -> None:
        if self.send_error:
            raise RadioError(self.send_error)
        if mac not in self.peers:
            raise RadioError("ESP_ERR_ESPNOW_NOT_FOUND")
        if len(data) > 250:
            raise RadioError("ESP_ERR_ESPNOW_ARG")
        self.outbox.append((bytes(mac), bytes(data)))
        self.callbacks.append((bytes(mac), self.delivered))
        self.log.append(("send", bytes(mac)))

    def receive(self) -> list[RadioFrame]:
        frames, self.inbox = self.inbox, []
        return frames

    def sent(self) -> list[tuple[bytes, bool]]:
        done, self.callbacks = self.callbacks, []
        return done

    def take(self) -> list[tuple[bytes, bytes]]:
        out, self.outbox = self.outbox, []
        return out


def test_the_fakes_implement_the_hal():
    assert isinstance(FakeRadio([]), Radio)
    assert isinstance(FakeNvs(), Nvs)


# -- the ground station ----------------------------------------------------------------------


class Ground:
    """The ground station's side of §5/§7.2, from protocol.fleet: its counter, a window per
    drone, the echo; it checks every drone packet and that each command gets one ACK."""

    def __init__(self, key: FleetKey = KEY, epoch: int = GS_EPOCH) -> None:
        self.key = key
        self.seq = SequenceCounter(epoch)
        self.window = ReplayWindow(64)
        self.acks: dict[int, fleet.Ack] = {}
        self.telemetry: list[tuple[int, fleet.FleetPacket]] = []
        self.heartbeats: list[tuple[int, fleet.FleetPacket]] = []
        self.macs: list[bytes] = []

    def packet(self, payload, dst: int = DRONE, echo: int | None = None, src: int = GS) -> bytes:
        if echo is None:
            echo = 0 if dst == BROADCAST_ID else self.window.highest(dst)
        return encode_packet(self.key, payload, src=src, dst=dst, seq=self.seq.next(), echo=echo)

    def heartbeat(self, dst: int = DRONE) -> bytes:
        hb = Heartbeat(
            mode=0, fw_major=0, fw_minor=1, fw_patch=0, health=0, uptime_ms=0,
            link_rssi_dbm=-128, link_quality=255, home_lat_e7=fleet.HOME_UNKNOWN,
            home_lon_e7=fleet.HOME_UNKNOWN, home_alt_mm=fleet.HOME_UNKNOWN,
        )  # fmt: skip
        return self.packet(hb, dst=dst)

    def hear(self, sent: list[tuple[bytes, bytes]], now_us: int) -> None:
        for mac, data in sent:
            verdict = verify(data, self.key)
            assert verdict.ok, verdict
            p = verdict.packet
            assert check_addressing(p, GS) is None
            assert self.window.accept(p.src, p.seq) is None
            assert check_epoch(p.echo, self.seq.last) is None
            self.macs.append(mac)
            if p.type == ACK:
                assert p.payload.command_seq not in self.acks, "two ACKs for one command"
                self.acks[p.payload.command_seq] = p.payload
            elif p.type == TELEMETRY:
                self.telemetry.append((now_us, p))
            elif p.type == HEARTBEAT:
                self.heartbeats.append((now_us, p))
            else:
                raise AssertionError(f"a drone sent {p!r}")


# -- the drone -------------------------------------------------------------------------------


class VerticalPlant:
    """A point mass that moves only vertically (level attitude), thrust 4·kT·throttle, linear
    drag, a ground at z = 0; noiseless sensors at their rates."""

    def __init__(self, params: Params) -> None:
        self.m = params["vehicle.mass"]
        self.kt = params["vehicle.k_t"]
        self.g = params["vehicle.gravity"]
        self.z = self.vz = 0.0

    def step(self, fw: Firmware, k: int, dt: float = 1e-3) -> None:
        cmd = fw.command
        thrust = 4 * self.kt * F(cmd.throttle) if cmd.armed else 0.0
        a = self.g - thrust / self.m - 0.1 * self.vz / self.m
        self.vz += a * dt
        self.z += self.vz * dt
        if self.z >= 0:
            self.z, self.vz, a = 0.0, min(self.vz, 0.0), 0.0
        s = fw.sensors
        s.ax = s.ay = 0
        s.az = Q(a - self.g)
        if k % 10 == 0:
            s.mag, s.mag_new = (Q(20.0), 0, Q(45.0)), True
        if k % 20 == 0:
            s.baro_z, s.baro_new = Q(self.z), True
        if k % 100 == 0:
            s.gnss_n, s.gnss_e, s.gnss_d = 0, 0, Q(self.z)
            s.gnss_vn, s.gnss_ve, s.gnss_vd = 0, 0, Q(self.vz)
            s.gnss_ok, s.gnss_new = 1, True


class Rig:
    """A Firmware with its RadioEndpoint, a fake radio and NVS, the ground station, and the
    air between them (``uplink``: ground → drone, ``downlink``: drone → ground). Every ms:
    the ground station's 1 Hz heartbeats (unicast and broadcast) when due, the endpoint's
    update, the firmware's tick, the plant, the ground station hears what was sent."""

    def __init__(self, overrides=None, nvs=None, plant=True, ground=None) -> None:
        self.nvs = nvs if nvs is not None else FakeNvs({KEY_NVS_KEY: KEY_BYTES})
        self.log = self.nvs.log
        self.radio = FakeRadio(self.log)
        self.params = Params(overrides or {})
        self.fw = Firmware(self.params)
        self.fw.sensors.battery_v = Q(8.0)
        self.fw.sensors.gnss_ok = 1
        self.plant = VerticalPlant(self.params) if plant else None
        self.ep = RadioEndpoint(self.radio, self.nvs, self.params)
        self.gs = ground if ground is not None else Ground()
        self.ms = 0
        self.uplink = self.downlink = True
        self.gs_heartbeats = True
        self.drop_heartbeat = lambda ms, dst: False
        self.rssi = -61
        self.sent_by_gs: list[bytes] = []  # every packet the ground station put on the air

    @property
    def now(self) -> int:
        return self.ms * MS

    @property
    def mode(self) -> Mode:
        return self.fw.commander.mode

    def deliver(self, data, mac: bytes = GS_MAC, rssi: int | None = None) -> None:
        if self.uplink:
            self.radio.inbox.append(RadioFrame(mac, data, self.rssi if rssi is None else rssi))

    def transmit(self, data: bytes) -> None:
        """The ground station sends (and an attacker may record it)."""
        self.sent_by_gs.append(data)
        self.deliver(data)

    def run(self, ms: int, until=None) -> None:
        for _ in range(ms):
            if self.gs_heartbeats and self.ms % 1000 == 0:
                for dst in (DRONE, BROADCAST_ID):
                    data = self.gs.heartbeat(dst)
                    self.sent_by_gs.append(data)
                    if not self.drop_heartbeat(self.ms, dst):
                        self.deliver(data)
            self.ep.update(self.now, self.fw)
            self.fw.tick(self.now)
            if self.plant is not None:
                self.plant.step(self.fw, self.ms)
            out = self.radio.take()
            if self.downlink:
                self.gs.hear(out, self.now)
            self.ms += 1
            if until is not None and until(self):
                return

    def command(self, cmd: Command, **kw) -> fleet.Ack | None:
        """Send one command (fresh echo unless given), run 1 ms, return its ACK."""
        data = self.gs.packet(cmd, **kw)
        self.transmit(data)
        self.run(1)
        return self.gs.acks.get(decode_unverified(data).seq)

    def fly_to_hold(self, altitude_mm: int = 1000) -> None:
        self.run(300)
        assert self.command(Command.arm()).result == fleet.ACCEPTED
        assert self.command(Command.takeoff(altitude_mm)).result == fleet.ACCEPTED
        self.run(20_000, until=lambda r: r.mode is Mode.HOLD)
        assert self.mode is Mode.HOLD
        assert self.plant is None or self.plant.z == pytest.approx(-altitude_mm / 1000, abs=0.3)


# -- start: key, epoch, peers ------------------------------------------------------------------


def test_epoch_is_incremented_and_committed_before_the_first_transmission():
    rig = Rig(plant=False)
    assert rig.ep.epoch == 1 and rig.nvs.values[EPOCH_NVS_KEY] == (1).to_bytes(4, "little")
    assert not [e for e in rig.log if e[0] == "send"]  # nothing sent while starting
    rig.run(1)
    kinds = [e[0] for e in rig.log]
    assert kinds.index("nvs") < kinds.index("send")
    assert rig.log[kinds.index("nvs")] == ("nvs", EPOCH_NVS_KEY, b"\x01\x00\x00\x00")
    assert {p.epoch for _, p in rig.gs.telemetry + rig.gs.heartbeats} == {1}


def test_a_reboot_uses_a_higher_epoch_and_the_ground_station_accepts_it():
    nvs = FakeNvs({KEY_NVS_KEY: KEY_BYTES, EPOCH_NVS_KEY: (41).to_bytes(4, "little")})
    gs = Ground()
    first = Rig(plant=False, nvs=nvs, ground=gs)
    first.run(1500)
    assert first.ep.epoch == 42
    old_seq = gs.window.highest(DRONE)
    assert old_seq >> 32 == 42
    again = Rig(plant=False, nvs=nvs, ground=gs)  # same NVS: a reboot
    assert again.ep.epoch == 43 and nvs.values[EPOCH_NVS_KEY] == (43).to_bytes(4, "little")
    again.run(1500)  # the ground station's window takes the new epoch's packets
    assert gs.window.highest(DRONE) >> 32 == 43 and gs.window.highest(DRONE) > old_seq


def test_a_spent_counter_starts_a_new_epoch_committed_before_its_first_packet():
    rig = Rig(plant=False)
    rig.run(1)
    rig.ep.sequence = SequenceCounter(rig.ep.epoch, 0xFFFFFFFF)  # 2³² packets later
    rig.log.clear()
    rig.run(100)
    assert rig.ep.epoch == 2 and rig.nvs.values[EPOCH_NVS_KEY] == (2).to_bytes(4, "little")
    assert rig.log[0] == ("nvs", EPOCH_NVS_KEY, (2).to_bytes(4, "little"))
    assert rig.gs.telemetry[-1][1].seq == fleet.make_seq(2, 1)


def test_no_key_refuses_to_start_without_burning_an_epoch():
    nvs = FakeNvs()
    with pytest.raises(ValueError, match=r"fleet\.key"):
        RadioEndpoint(FakeRadio([]), nvs, Params())
    assert nvs.values == {}


@pytest.mark.parametrize(
    "stored, why",
    [
        (bytes(31), "32 bytes"),
        (fleet.INSECURE_KEY, "insecure"),
    ],
)
def test_a_bad_stored_key_refuses_to_start(stored, why):
    with pytest.raises(ValueError, match=why):
        RadioEndpoint(FakeRadio([]), FakeNvs({KEY_NVS_KEY: stored}), Params())


@pytest.mark.parametrize("epoch", [b"\x01\x00", b"\xff\xff\xff\xff"])
def test_a_damaged_or_spent_epoch_refuses_to_start(epoch):
    with pytest.raises(ValueError, match=r"fleet\.epoch"):
        RadioEndpoint(
            FakeRadio([]), FakeNvs({KEY_NVS_KEY: KEY_BYTES, EPOCH_NVS_KEY: epoch}), Params()
        )


def test_insecure_mode_uses_the_published_key_and_a_stored_key_still_wins():
    rig = Rig(overrides={"fleet.insecure": True}, nvs=FakeNvs(), plant=False,
              ground=Ground(FleetKey.insecure()))  # fmt: skip
    assert rig.ep.insecure and rig.ep.key.fleet_id == FleetKey.insecure().fleet_id
    assert rig.command(Command.ping()).result == fleet.ACCEPTED
    provisioned = RadioEndpoint(
        FakeRadio([]), FakeNvs({KEY_NVS_KEY: KEY_BYTES}), Params({"fleet.insecure": True})
    )
    assert not provisioned.insecure and provisioned.key == KEY


def test_peers_broadcast_until_the_ground_station_is_heard_then_unicast():
    rig = Rig(plant=False)
    rig.gs_heartbeats = False
    assert rig.radio.peers == [BROADCAST_MAC] and rig.ep.ground_mac is None
    rig.run(200)
    assert set(rig.gs.macs) == {BROADCAST_MAC}  # the ground station discovers the drone
    rig.command(Command.ping())
    assert rig.ep.ground_mac == GS_MAC and GS_MAC in rig.radio.peers
    assert rig.gs.macs[-1] == GS_MAC  # the ACK already goes unicast
    rig.run(200)
    assert set(rig.gs.macs[-3:]) == {GS_MAC}
    # the ground station's relay is replaced: replies follow the latest accepted packet
    new_mac = bytes.fromhex("240ac4000002")
    rig.deliver(rig.gs.packet(Command.ping()), mac=new_mac)
    rig.run(1)
    assert rig.ep.ground_mac == new_mac and rig.radio.peers == [BROADCAST_MAC, new_mac]
    assert rig.gs.macs[-1] == new_mac
    # a forged packet from elsewhere moves nothing
    forged = bytearray(rig.gs.packet(Command.ping()))
    forged[-1] ^= 1
    rig.deliver(bytes(forged), mac=ATTACKER_MAC)
    rig.run(1)
    assert rig.ep.ground_mac == new_mac and rig.ep.stats["bad_tag"] == 1


def test_radio_errors_are_counted_never_raised():
    rig = Rig(plant=False)
    rig.gs_heartbeats = False
    rig.radio.max_peers = 1  # the ground station's MAC cannot become a peer
    rig.command(Command.ping())
    assert rig.ep.stats[rd.STAT_PEER_ERROR] == 1 and rig.ep.ground_mac == GS_MAC
    assert rig.gs.macs[-1] == BROADCAST_MAC  # the ACK still leaves, by broadcast
    rig.radio.max_peers = 20
    rig.command(Command.ping())  # the next accepted packet retries the peer
    assert rig.gs.macs[-1] == GS_MAC
    rig.radio.send_error = "ESP_ERR_ESPNOW_NO_MEM"
    before = len(rig.gs.telemetry)
    rig.run(500)
    assert rig.ep.stats[rd.STAT_TX_ERROR] >= 5 and len(rig.gs.telemetry) == before
    rig.radio.send_error = None
    rig.radio.delivered = False
    rig.run(500)
    assert rig.ep.stats[rd.STAT_TX_FAIL] >= 5 and rig.ep.stats[rd.STAT_TX_OK] > 0


# -- commands and ACKs -------------------------------------------------------------------------


def test_commands_are_acknowledged_with_the_commanders_result_and_the_command_seq():
    rig = Rig()
    rig.run(300)
    data = rig.gs.packet(Command.ping())
    rig.transmit(data)
    rig.run(1)
    ack = rig.gs.acks[decode_unverified(data).seq]
    assert (ack.command, ack.result, ack.detail) == (fleet.PING, fleet.ACCEPTED, 0)
    expect = [
        (Command.takeoff(1000), fleet.NOT_ARMED, Mode.DISARMED),
        (Command.land(), fleet.NOT_FLYING, Mode.DISARMED),
        (Command.abort(), fleet.NOT_FLYING, Mode.DISARMED),
        (Command.arm(), fleet.ACCEPTED, Mode.ARMED),
        (Command.arm(), fleet.ALREADY_IN_MODE, Mode.ARMED),
        (Command.disarm(), fleet.ACCEPTED, Mode.DISARMED),
        (Command.arm(), fleet.ACCEPTED, Mode.ARMED),
        (Command.goto(0, 0, -1000), fleet.NOT_FLYING, Mode.ARMED),
        (Command.takeoff(1000), fleet.ACCEPTED, Mode.TAKEOFF),
        (Command.takeoff(1000), fleet.ALREADY_IN_MODE, Mode.TAKEOFF),
        (Command.takeoff(50_000_000), fleet.INVALID_ARGUMENT, Mode.TAKEOFF),
        (Command.disarm(), fleet.IN_FLIGHT, Mode.TAKEOFF),
        (Command.arm(), fleet.IN_FLIGHT, Mode.TAKEOFF),
        (Command(0x42, args=b"\x01\x02"), fleet.UNSUPPORTED, Mode.TAKEOFF),
    ]
    for cmd, result, mode in expect:
        ack = rig.command(cmd)
        assert (ack.command, ack.result) == (cmd.command, result), cmd
        assert rig.mode is mode, cmd
    rig.run(20_000, until=lambda r: r.mode is Mode.HOLD)
    assert rig.mode is Mode.HOLD
    assert rig.command(Command.goto(500, 0, -1000, 9000, 500)).result == fleet.ACCEPTED
    assert rig.mode is Mode.GOTO
    assert rig.command(Command.land()).result == fleet.ACCEPTED and rig.mode is Mode.LANDING
    assert rig.command(Command.land()).result == fleet.ALREADY_IN_MODE
    assert rig.command(Command.abort()).result == fleet.ACCEPTED and rig.mode is Mode.ABORT
    assert rig.command(Command.abort()).result == fleet.ALREADY_IN_MODE
    rig.run(10_000, until=lambda r: r.mode is Mode.DISARMED)
    assert rig.mode is Mode.DISARMED
    rig.run(1000)
    assert rig.plant.z == 0.0
    n_commands = 1 + len(expect) + 5
    assert len(rig.gs.acks) == n_commands == rig.ep.stats[rd.STAT_COMMANDS]


def test_refusal_details_come_from_the_commander():
    rig = Rig(plant=False)
    rig.fw.sensors.battery_v = Q(6.0)
    rig.run(300)
    ack = rig.command(Command.arm())
    assert (ack.result, ack.detail) == (fleet.LOW_BATTERY, rig.fw.commander.detail)
    assert ack.detail == fx.muldiv(Q(6.0), 1000, fx.ONE)  # mV
    rig.fw.sensors.battery_v = Q(8.0)
    rig.fw.sensors.health = H["BARO_FAULT"]
    rig.run(200)
    ack = rig.command(Command.arm())
    assert (ack.result, ack.detail) == (fleet.PREARM_FAILED, H["BARO_FAULT"])
    assert rig.mode is Mode.DISARMED


class RecordingCommander:
    def __init__(self) -> None:
        self.calls: list = []
        self.detail = 0
        self.mode = Mode.HOLD
        self.faults = 0
        self.mission_progress = self.mission_count = 0

    def __getattr__(self, name):
        def call(*args):
            self.calls.append((name, *args))
            return Result.ACCEPTED

        return call


def fake_firmware(commander) -> SimpleNamespace:
    fw = Firmware(Params())
    return SimpleNamespace(
        commander=commander, sensors=fw.sensors, state=fw.state, attitude=fw.attitude
    )


def test_fleet_arguments_become_the_commanders_integer_arguments():
    c = RecordingCommander()
    fw = fake_firmware(c)
    radio = FakeRadio([])
    ep = RadioEndpoint(radio, FakeNvs({KEY_NVS_KEY: KEY_BYTES}), Params())
    gs = Ground()
    ep.update(0, fw)
    gs.hear(radio.take(), 0)
    for cmd in (
        Command.takeoff(2500),
        Command.goto(1234, -5678, -3000, 9000, 750),
        Command.goto(-1, 2, -3),  # keep heading, default speed
        Command.goto(0, 0, -1000, -18000, 1),
        Command.arm(),
        Command.disarm(),
        Command.land(),
        Command.abort(),
        Command.ping(),
        Command.mission_upload(
            [(1000, -2000, -3000), (1, 0, -1500)], speed_mm_s=1250, end=fleet.MISSION_END_LAND
        ),
        Command.mission_upload([]),
        Command.mission_start(),
        Command.mission_start(2),
    ):
        radio.inbox.append(RadioFrame(GS_MAC, gs.packet(cmd), -50))
    ep.update(1000, fw)
    gs.hear(radio.take(), 1000)
    mm, cdeg = units.mm_to_q16, units.cdeg_to_q16  # the GNSS path's integer conversions
    expect = [
        ("takeoff_q16", 163_840),  # 2.5 m
        ("goto_q16", mm(1234), mm(-5678), mm(-3000), 102_943, 49_152),  # π/2 rad, 0.75 m/s
        ("goto_q16", -65, 131, -196, None, None),  # 1 mm is 65.536 LSB: truncated toward 0
        ("goto_q16", 0, 0, -65_536, -cdeg(18000), 65),
        ("arm",),
        ("disarm",),
        ("land",),
        ("abort",),
        ("upload_mission_q16", [(65_536, -131_072, -196_608), (65, 0, -98_304)], 81_920, True),
        ("upload_mission_q16", [], None, False),
        ("start_uploaded", fleet.MISSION_RESUME),
        ("start_uploaded", 2),
    ]
    assert cdeg(18000) == fx.PI and mm(1234) == 80_871  # 1234 · 8192 / 125 = 80871.4
    assert c.calls == expect
    assert [a.result for a in gs.acks.values()] == [fleet.ACCEPTED] * 13


def test_commands_that_need_a_fresh_echo_are_refused_stale_and_a_retry_works():
    rig = Rig(plant=False)
    rig.run(8000)  # ~88 packets sent: room for an echo 65 packets old
    last = rig.ep.sequence.last
    epoch = rig.ep.epoch
    cases = [
        (0, fleet.UNANCHORED),
        (fleet.make_seq(epoch - 1 if epoch > 1 else epoch + 1, 5), fleet.WRONG_EPOCH),
        (last + 1000, fleet.BAD_ECHO),
        (last - 65, fleet.STALE),
    ]
    for echo, reason in cases:
        before = rig.ep.stats[reason]
        for cmd in (Command.arm(), Command.takeoff(1000), Command.disarm(), Command(99)):
            ack = rig.command(cmd, echo=echo)
            assert (ack.result, ack.detail) == (fleet.STALE_COMMAND, fleet.STALE_DETAIL[reason])
        assert rig.ep.stats[reason] == before + 4
        assert rig.mode is Mode.DISARMED
    # exempt commands are executed whatever their echo: they only end a flight sooner
    for cmd, result in ((Command.land(), fleet.NOT_FLYING), (Command.ping(), fleet.ACCEPTED)):
        assert rig.command(cmd, echo=0).result == result
    # broadcast: echo 0 by rule, so ARM is stale and ABORT is taken
    assert rig.command(Command.arm(), dst=BROADCAST_ID).detail == 1
    assert rig.command(Command.abort(), dst=BROADCAST_ID).result == fleet.NOT_FLYING
    # the ground station retries with a new packet and the current echo
    assert rig.command(Command.arm()).result == fleet.ACCEPTED and rig.mode is Mode.ARMED


def test_a_retransmission_is_answered_with_the_first_answer_and_not_executed_again():
    """The ACK of TAKEOFF is lost; the ground station retransmits (a new packet naming the
    first): the drone does not take off twice nor answer ALREADY_IN_MODE, but repeats its
    first answer, to the new packet's seq. A broadcast's unicast retries are the same."""
    rig = Rig()
    rig.run(300)
    arm = rig.command(Command.arm())
    assert arm.result == fleet.ACCEPTED
    first = rig.gs.packet(Command.takeoff(1000))
    first_seq = decode_unverified(first).seq
    rig.downlink = False  # the drone's ACK is lost
    rig.transmit(first)
    rig.run(1)
    rig.downlink = True
    assert rig.mode is Mode.TAKEOFF and rig.ep.stats[rd.STAT_REPEATED] == 0
    for _ in range(3):
        retry = rig.command(Command.takeoff(1000).retry_of(first_seq))
        assert (retry.command, retry.result, retry.detail) == (fleet.TAKEOFF, fleet.ACCEPTED, 0)
    assert rig.ep.stats[rd.STAT_REPEATED] == 3
    # a new TAKEOFF (its own first attempt) is a new command: executed, and already flying
    assert rig.command(Command.takeoff(1000)).result == fleet.ALREADY_IN_MODE
    # ABORT broadcast, then the unicast retries of the tracker: one abort
    abort = rig.gs.packet(Command.abort(), dst=BROADCAST_ID)
    rig.transmit(abort)
    rig.run(1)
    assert rig.mode is Mode.ABORT
    retry = rig.command(Command.abort().retry_of(decode_unverified(abort).seq))
    assert retry.result == fleet.ACCEPTED and rig.ep.stats[rd.STAT_REPEATED] == 4


def test_a_retransmission_whose_first_attempt_was_lost_is_executed_once():
    rig = Rig(plant=False)
    rig.run(300)
    lost_seq = decode_unverified(rig.gs.packet(Command.arm())).seq  # never delivered
    assert rig.command(Command.arm().retry_of(lost_seq)).result == fleet.ACCEPTED
    assert rig.command(Command.arm().retry_of(lost_seq)).result == fleet.ACCEPTED
    assert rig.mode is Mode.ARMED and rig.ep.stats[rd.STAT_REPEATED] == 1


def test_a_stale_refusal_is_not_remembered_and_another_command_is_not_a_repeat():
    rig = Rig(plant=False)
    rig.run(300)
    first = rig.gs.packet(Command.arm(), echo=0)  # not fresh: refused, nothing executed
    rig.transmit(first)
    rig.run(1)
    first_seq = decode_unverified(first).seq
    assert rig.gs.acks[first_seq].result == fleet.STALE_COMMAND
    assert rig.command(Command.arm().retry_of(first_seq)).result == fleet.ACCEPTED
    # a different command naming that attempt (a ground station bug) is not taken as it
    assert rig.command(Command.disarm().retry_of(first_seq)).result == fleet.ACCEPTED
    assert rig.mode is Mode.DISARMED and rig.ep.stats[rd.STAT_REPEATED] == 0


def test_the_drone_remembers_the_answers_of_the_last_16_commands():
    rig = Rig(plant=False)
    rig.run(300)
    seqs = []
    for _ in range(rd.ANSWERED_MEMORY + 1):
        data = rig.gs.packet(Command.ping())
        rig.transmit(data)
        rig.run(1)
        seqs.append(decode_unverified(data).seq)
    for seq in seqs[1:]:
        assert rig.command(Command.ping().retry_of(seq)).result == fleet.ACCEPTED
    assert rig.ep.stats[rd.STAT_REPEATED] == rd.ANSWERED_MEMORY
    rig.command(Command.ping().retry_of(seqs[0]))  # forgotten: executed (PING: harmlessly)
    assert rig.ep.stats[rd.STAT_REPEATED] == rd.ANSWERED_MEMORY


def test_addressing_other_drones_reflections_and_ground_telemetry():
    rig = Rig(plant=False)
    rig.run(300)
    for data, reason in (
        (rig.gs.packet(Command.abort(), dst=2), fleet.NOT_FOR_ME),
        (rig.gs.packet(Command.abort(), src=2, dst=DRONE, echo=0), fleet.NOT_FOR_ME),
        (rig.gs.packet(Command.abort(), src=DRONE, dst=BROADCAST_ID), fleet.REFLECTED),
    ):
        before = rig.ep.stats[reason]
        rig.deliver(data)
        rig.run(1)
        assert rig.ep.stats[reason] == before + 1
    assert rig.gs.acks == {}
    telemetry = Telemetry(**{f[0]: f[2] for f in Telemetry.FIELDS})
    rig.deliver(rig.gs.packet(telemetry))
    rig.run(1)
    assert rig.ep.stats[rd.STAT_IGNORED] == 1 and rig.gs.acks == {}


@lru_cache(maxsize=1)
def shared_rig() -> Rig:
    rig = Rig(plant=False)
    rig.gs_heartbeats = False
    rig.run(300)
    return rig


COMMAND_ARGS = {
    fleet.TAKEOFF: st.fixed_dictionaries({"altitude_mm": st.integers(1, 2**31 - 1)}),
    fleet.MISSION_UPLOAD: st.fixed_dictionaries(
        {
            "waypoints": st.lists(
                st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 3), max_size=fleet.MISSION_MAX_ITEMS
            ),
            "speed_mm_s": st.integers(0, 65535),
            "end": st.sampled_from((fleet.MISSION_END_HOLD, fleet.MISSION_END_LAND)),
        }
    ),
    fleet.MISSION_START: st.fixed_dictionaries(
        {"first_item": st.integers(0, 15) | st.just(fleet.MISSION_RESUME)}
    ),
    fleet.GOTO: st.fixed_dictionaries(
        {
            "north_mm": st.integers(-(2**31), 2**31 - 1),
            "east_mm": st.integers(-(2**31), 2**31 - 1),
            "down_mm": st.integers(-(2**31), 2**31 - 1),
            "yaw_cdeg": st.one_of(st.integers(-18000, 18000), st.just(fleet.YAW_KEEP)),
            "speed_mm_s": st.integers(0, 65535),
        }
    ),
}
any_command = st.integers(1, 255).flatmap(
    lambda code: (
        COMMAND_ARGS[code].map(lambda kw: Command(code, **kw))
        if code in COMMAND_ARGS
        else st.just(Command(code))
        if code in fleet.COMMAND_NAMES
        else st.binary(max_size=32).map(lambda a: Command(code, args=a))
    )
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cmd=any_command, fresh=st.booleans())
def test_every_authentic_command_gets_exactly_one_ack(cmd, fresh):
    rig = shared_rig()
    ack = rig.command(cmd, echo=None if fresh else 0)
    assert ack is not None and ack.command == cmd.command
    needs_fresh = cmd.command not in fleet.FRESH_ECHO_EXEMPT
    if not cmd.defined:
        assert ack.result == (fleet.UNSUPPORTED if fresh else fleet.STALE_COMMAND)
    elif needs_fresh and not fresh:
        assert (ack.result, ack.detail) == (fleet.STALE_COMMAND, 1)
    else:
        assert ack.result in set(fleet.RESULT_NAMES) - {fleet.UNSUPPORTED, fleet.STALE_COMMAND}


# -- telemetry and heartbeat -----------------------------------------------------------------


def test_telemetry_at_10_hz_and_heartbeat_at_1_hz_over_10_s():
    rig = Rig(plant=False)
    rig.run(10_000)
    tlm = [t for t, _ in rig.gs.telemetry]
    hb = [t for t, _ in rig.gs.heartbeats]
    assert len(tlm) == 100 and len(hb) == 10
    assert {b - a for a, b in itertools.pairwise(tlm)} == {100 * MS}
    assert {b - a for a, b in itertools.pairwise(hb)} == {S}
    assert (
        rig.ep.stats[rd.STAT_TELEMETRY_SENT] == 100 and rig.ep.stats[rd.STAT_HEARTBEAT_SENT] == 10
    )
    assert rig.ep.stats[rd.STAT_TX_OK] == 110  # no commands: every send is one of those
    # the ground station's unicast heartbeats are fresh once it has heard the drone (not the
    # first, at t = 0); broadcast ones carry echo 0 and never are
    assert (rig.ep.stats[rd.STAT_FRESH], rig.ep.stats[rd.STAT_UNFRESH]) == (9, 11)
    assert rig.fw.sensors.link_rx_us == 9000 * MS
    # the epoch's packets are numbered 1, 2, 3, … in sending order
    seqs = sorted(p.counter for _, p in rig.gs.telemetry + rig.gs.heartbeats)
    assert seqs == list(range(1, 111))


def test_telemetry_and_heartbeat_fields():
    rig = Rig(plant=False)
    rig.run(2500)
    t, tlm = rig.gs.telemetry[-1]
    p = tlm.payload
    assert p.mode == Mode.DISARMED and (p.gnss_fix, p.satellites) == (3, 0)
    assert (p.battery_mv, p.battery_percent) == (8000, 78)  # 4.00 V a cell: 75–80 % (2.5 of 5)
    assert p.uptime_ms == t // 1000 and p.rssi_dbm == -61 and p.link_quality == 100
    assert p.ground_age_ms == (t - 2000 * MS) // 1000  # the heartbeat of t = 2 s
    assert p.health == rig.fw.state.health | rig.fw.commander.faults
    assert tlm.echo == rig.ep.window.highest(GS) and tlm.dst == GS and tlm.src == DRONE
    _, hb = rig.gs.heartbeats[-1]
    h = hb.payload
    assert (h.fw_major, h.fw_minor, h.fw_patch) == rd.FIRMWARE_VERSION
    assert (h.home_lat_e7, h.home_lon_e7, h.home_alt_mm) == (fleet.HOME_UNKNOWN,) * 3
    assert (h.link_rssi_dbm, h.link_quality, h.mode) == (-61, 100, 0)
    assert (p.mission_item, p.mission_count) == (0, 0)  # no mission uploaded


def test_telemetry_carries_the_gyros_body_rates_in_mrad_s_saturated():
    fw = Firmware(Params())
    radio = FakeRadio([])
    ep = RadioEndpoint(radio, FakeNvs({KEY_NVS_KEY: KEY_BYTES}), Params())
    fw.sensors.p, fw.sensors.q, fw.sensors.r = Q(1.2345), Q(-0.0005), Q(40.0)  # 40 rad/s
    ep.update(1_000_000, fw)
    [tlm] = [verify(d, KEY).packet.payload for _, d in radio.take() if d[3] == TELEMETRY]
    p, q = (_round_half_up(F(Q(x)) * 1000) for x in (1.2345, -0.0005))
    assert (tlm.p_mrad_s, tlm.q_mrad_s, tlm.r_mrad_s) == (p, q, 32767)  # 40 rad/s saturates
    assert (p, q) == (1234, -1)  # 1.2345 rad/s is 1.23448 in Q16


def test_an_uploaded_mission_is_flown_and_its_progress_is_in_the_telemetry():
    rig = Rig()
    legs = [(0, 0, -1500), (0, 0, -2000)]  # the rig's plant moves vertically only
    rig.run(300)
    assert rig.command(Command.mission_upload(legs)).result == fleet.ACCEPTED
    assert rig.command(Command.mission_upload(legs)).result == fleet.ALREADY_IN_MODE
    assert rig.command(Command.mission_start()).result == fleet.NOT_ARMED
    rig.fly_to_hold()
    assert rig.command(Command.mission_start(0)).result == fleet.ACCEPTED
    assert rig.mode is Mode.MISSION
    rig.run(60_000, until=lambda r: r.mode is Mode.HOLD)
    assert rig.mode is Mode.HOLD
    rig.run(200)  # the next telemetry
    seen = [(p.mode, p.mission_item, p.mission_count) for _, p in
            ((t, x.payload) for t, x in rig.gs.telemetry)]  # fmt: skip
    progress = [item for mode, item, count in seen if mode == Mode.MISSION and count == 2]
    assert progress[0] == 0 and sorted(set(progress)) == [0, 1]
    assert seen[-1] == (Mode.HOLD, 2, 2)  # finished


def _round_half_up(x: float) -> int:
    return math.floor(x + 0.5)


@pytest.mark.parametrize(
    "state, expect",
    [
        (
            dict(pos_n=Q(12.3456), pos_e=Q(-0.0004), pos_d=Q(-2.5), vel_n=Q(1.5),
                 vel_e=Q(-0.25), vel_d=Q(0.1), roll=Q(0.1), pitch=Q(-0.2), yaw=Q(3.0),
                 battery_v=Q(7.65)),
            dict(battery_mv=7650),
        ),
        (  # saturation and wrapping
            dict(pos_n=fx.INT32_MAX, pos_e=fx.INT32_MIN, pos_d=0, vel_n=fx.INT32_MAX,
                 vel_e=0, vel_d=fx.INT32_MIN, roll=Q(3.5), pitch=Q(1.7), yaw=Q(-7.0),
                 battery_v=Q(100.0)),
            dict(pitch_cdeg=9000, battery_mv=65535),
        ),
        (
            dict(pos_n=0, pos_e=0, pos_d=0, vel_n=0, vel_e=0, vel_d=0, roll=0, pitch=Q(-3.0),
                 yaw=0, battery_v=Q(-1.0)),
            dict(roll_cdeg=0, pitch_cdeg=-9000, yaw_cdeg=0, battery_mv=0),
        ),
    ],
)  # fmt: skip
def test_telemetry_converts_the_q16_state_and_saturates(state, expect):
    fw = Firmware(Params())
    radio = FakeRadio([])
    ep = RadioEndpoint(radio, FakeNvs({KEY_NVS_KEY: KEY_BYTES}), Params())
    for name in ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d"):
        setattr(fw.state, name, state[name])
    fw.attitude.roll, fw.attitude.pitch, fw.attitude.yaw = (
        state["roll"],
        state["pitch"],
        state["yaw"],
    )
    fw.sensors.battery_v = state["battery_v"]
    ep.update(123_456_789, fw)
    [tlm] = [verify(d, KEY).packet.payload for _, d in radio.take() if d[3] == TELEMETRY]
    milli = {"pos_n": "north_mm", "pos_e": "east_mm", "pos_d": "down_mm",
             "vel_n": "vn_mm_s", "vel_e": "ve_mm_s", "vel_d": "vd_mm_s"}  # fmt: skip
    for name, field in milli.items():
        assert getattr(tlm, field) == _round_half_up(F(state[name]) * 1000), field
    for field, value in expect.items():
        assert getattr(tlm, field) == value, field
    for name, field, limit in (("roll", "roll_cdeg", 18000), ("pitch", "pitch_cdeg", 9000),
                               ("yaw", "yaw_cdeg", 18000)):  # fmt: skip
        wrapped = math.remainder(F(state[name]), 2 * math.pi)
        want = max(-limit, min(limit, wrapped * 18000 / math.pi))
        assert getattr(tlm, field) == pytest.approx(want, abs=1), field
    assert tlm.uptime_ms == 123_456 and tlm.ground_age_ms == 65535 and tlm.rssi_dbm == -128
    assert tlm.link_quality == 255


def test_gnss_fix_and_home_come_from_the_gnss_driver():
    fix = GnssFix("ubx", 3, True, 14, 473_977_000, 85_456_000, 408_000, None,
                  0, 0, 0, True, None, None, None, None, None, None)  # fmt: skip
    gnss = SimpleNamespace(fix=None, home=None, health=Health.INIT)
    fw = fake_firmware(RecordingCommander())
    fw.drivers = SimpleNamespace(gnss=gnss)
    radio = FakeRadio([])
    ep = RadioEndpoint(radio, FakeNvs({KEY_NVS_KEY: KEY_BYTES}), Params())

    def sent(now):
        ep.update(now, fw)
        packets = [verify(d, KEY).packet.payload for _, d in radio.take()]
        return {type(p): p for p in packets}

    out = sent(0)
    assert (out[Telemetry].gnss_fix, out[Telemetry].satellites) == (0, 0)
    assert out[Heartbeat].home_lat_e7 == fleet.HOME_UNKNOWN
    gnss.fix, gnss.home, gnss.health = fix, make_home(473_977_000, 85_456_000, 408_000), Health.OK
    out = sent(S)
    assert (out[Telemetry].gnss_fix, out[Telemetry].satellites) == (3, 14)
    h = out[Heartbeat]
    assert (h.home_lat_e7, h.home_lon_e7, h.home_alt_mm) == (473_977_000, 85_456_000, 408_000)
    gnss.health = Health.FAILED  # the receiver went silent: its last fix is no fix
    assert (sent(2 * S)[Telemetry].gnss_fix, sent(3 * S)[Telemetry].satellites) == (0, 14)


def test_link_quality_counts_the_ground_heartbeats_of_the_last_5_s():
    rig = Rig(plant=False)
    rig.gs_heartbeats = False
    rig.run(100)
    assert rig.ep.link_quality == 255
    rig.gs_heartbeats = True
    rig.ms = 1000
    rig.run(1)
    assert rig.ep.link_quality == 100  # one heard of one expected
    rig.run(6000)
    assert rig.ep.link_quality == 100
    # the unicast ones to this drone count; lose every other (the broadcast ones still come)
    rig.drop_heartbeat = lambda ms, dst: dst == DRONE and ms // 1000 % 2 == 1
    rig.run(10_000 - rig.ms + 7000)  # to t = 17 s: unicast heard at 8, 10, 12, 14, 16 s
    assert rig.ms == 17_000
    rig.run(1)  # t = 17.000: the window (12, 17] holds 14 and 16 (17 was dropped)
    assert rig.ep.link_quality == 40
    rig.drop_heartbeat = lambda ms, dst: True
    rig.run(5000)
    assert rig.ep.link_quality == 0
    assert rig.gs.telemetry[-1][1].payload.link_quality == 0


# -- ground-link loss ----------------------------------------------------------------------------


def _watch_failsafe(rig: Rig, ms: int) -> tuple[int | None, int | None, int | None]:
    """Run; the times FAILSAFE began, its descent began, LANDED was reached."""
    failsafe = descent = landed = None
    for _ in range(ms):
        rig.run(1)
        t = rig.now - MS
        if failsafe is None and rig.mode is Mode.FAILSAFE:
            failsafe = t
            assert rig.fw.commander.failsafe is Failsafe.LINK_LOSS
            hold_z = rig.fw.setpoint.pos_d
        if failsafe is not None and descent is None:
            if rig.fw.setpoint.vel_d > 0:
                descent = t
            else:
                assert rig.fw.setpoint.pos_d == hold_z  # holding
        if landed is None and rig.mode is Mode.LANDED:
            landed = t
            break
    return failsafe, descent, landed


def test_ground_link_loss_holds_then_lands_at_the_commanders_timeouts():
    rig = Rig()
    rig.fly_to_hold()
    rig.run(2000)
    assert rig.mode is Mode.HOLD and rig.fw.sensors.link_rx_us == rig.ep.link_rx_us
    rig.uplink = False
    last = rig.ep.link_rx_us
    failsafe, descent, landed = _watch_failsafe(rig, 30_000)
    assert rig.fw.sensors.link_rx_us == last  # stopped advancing
    timeout = rig.params["cmd.link_timeout_ms"] * MS
    land_after = rig.params["cmd.link_loss_land_ms"] * MS
    slow = S // rig.params["sched.slow_hz"]  # the commander's period
    assert last + timeout <= failsafe < last + timeout + slow
    assert last + timeout + land_after <= descent < last + timeout + land_after + slow
    assert landed is not None and rig.plant.z == pytest.approx(0.0, abs=0.15)
    # what the ground station saw meanwhile (the downlink still worked)
    modes = [p.payload.mode for _, p in rig.gs.telemetry]
    assert Mode.FAILSAFE in modes and modes[-1] in (Mode.FAILSAFE, Mode.LANDED)
    t, tlm = rig.gs.telemetry[-1]
    assert tlm.payload.health & H["GROUND_LINK_LOST"]
    assert tlm.payload.ground_age_ms == min(65535, (t - last) // 1000)


def test_a_drone_the_ground_station_cannot_hear_fails_over_too():
    """Its packets stop reaching the ground station, so the echoes in the ground station's
    heartbeats go stale: they still arrive and are accepted but prove nothing (§6.4)."""
    rig = Rig()
    rig.fly_to_hold()
    rig.downlink = False
    fresh_before = rig.ep.stats[rd.STAT_FRESH]
    failsafe, _, _ = _watch_failsafe(rig, 12_000)
    assert failsafe is not None
    last = rig.ep.link_rx_us
    assert rig.ep.stats[rd.STAT_UNFRESH] >= 2 and rig.ep.stats[rd.STAT_FRESH] > fresh_before
    timeout = rig.params["cmd.link_timeout_ms"] * MS
    assert last + timeout <= failsafe < last + timeout + S // rig.params["sched.slow_hz"]
    # the last fresh packet was a heartbeat whose echo was at most 64 drone packets old
    assert rig.ep.sequence.last - rig.gs.window.highest(DRONE) > fleet.ECHO_MAX_AGE


# -- security: forged, altered, replayed, foreign --------------------------------------------


INBOUND = (*fleet.REJECT_REASONS, rd.STAT_ACCEPTED, rd.STAT_BAD_FRAME)  # one of them per frame


def flood(rig: Rig, packets: list[bytes], mac: bytes = ATTACKER_MAC, batch: int = 250) -> Counter:
    """Deliver ``packets`` (a batch per ms) and check that none changes the mode, is
    accepted or answered, or moves the ground station's MAC. Returns how the endpoint
    counted them (the change of its inbound stats)."""
    mode, acks, ground_mac = rig.mode, len(rig.gs.acks), rig.ep.ground_mac
    before = Counter({k: rig.ep.stats[k] for k in INBOUND})
    heartbeats, rig.gs_heartbeats = rig.gs_heartbeats, False
    for i in range(0, len(packets), batch):
        for data in packets[i : i + batch]:
            rig.radio.inbox.append(RadioFrame(mac, data, -40))
        rig.run(1)
        assert rig.mode is mode
    rig.gs_heartbeats = heartbeats
    delta = Counter({k: rig.ep.stats[k] for k in INBOUND})
    delta.subtract(before)
    assert delta[rd.STAT_ACCEPTED] == 0 and len(rig.gs.acks) == acks
    assert rig.ep.ground_mac == ground_mac
    return +delta


def authentic(rig: Rig, rnd: random.Random, n: int) -> list[bytes]:
    """``n`` new authentic packets the drone would accept (fresh echoes), most of them
    commands that would change its mode — generated, not delivered."""
    choices = [
        Command.land(), Command.abort(), Command.disarm(), Command.goto(5000, 5000, -3000),
        Command.takeoff(5000), Command.arm(), None,
    ]  # fmt: skip
    out = []
    for _ in range(n):
        cmd = rnd.choice(choices)
        out.append(rig.gs.heartbeat() if cmd is None else rig.gs.packet(cmd))
    return out


def still_in_control(rig: Rig) -> None:
    """After an attack: the drone still flies and obeys the real ground station."""
    rig.run(1500)
    assert rig.mode is Mode.HOLD
    assert rig.command(Command.ping()).result == fleet.ACCEPTED


N_ATTACK = 10_000


@pytest.fixture(scope="module")
def flying() -> Rig:
    """One drone in HOLD shared by the attack tests (each leaves it in HOLD, or fails)."""
    rig = Rig()
    rig.fly_to_hold()
    return rig


def test_forged_packets_are_rejected_as_bad_tag(flying):
    rig, rnd = flying, random.Random(1)
    packets = [data[: -fleet.TAG_LEN] + rnd.randbytes(16) for data in authentic(rig, rnd, 7000)]
    for _ in range(N_ATTACK - len(packets)):  # and made up from nothing, with our fleet id
        body = encode_packet(
            OTHER_KEY, Command.abort(), src=0, dst=DRONE, seq=rnd.getrandbits(63) | 1 << 32
        )[: -fleet.TAG_LEN]
        body = body[:4] + KEY.fleet_id.to_bytes(4, "little") + body[8:]
        packets.append(body + rnd.randbytes(16))
    assert flood(rig, packets) == Counter({fleet.BAD_TAG: N_ATTACK})
    still_in_control(rig)


def _altered_reason(offset: int) -> str:
    """Which check a single flipped bit at byte ``offset`` trips (verify's order)."""
    if offset < 2:
        return fleet.BAD_MAGIC
    if offset == 2:
        return fleet.BAD_VERSION
    if offset == 3:
        return fleet.MALFORMED  # no single bit turns a type into another of that length
    if offset < 8:
        return fleet.WRONG_FLEET
    return fleet.BAD_TAG  # src, dst, seq, echo, payload or the tag itself


def test_altered_packets_are_rejected_whichever_bit_flipped(flying):
    rig, rnd = flying, random.Random(2)
    packets, expect = [], Counter()
    for data in authentic(rig, rnd, N_ATTACK):
        bit = rnd.randrange(len(data) * 8)
        altered = bytearray(data)
        altered[bit // 8] ^= 1 << bit % 8
        packets.append(bytes(altered))
        expect[_altered_reason(bit // 8)] += 1
    assert len(expect) == 5 and expect[fleet.BAD_TAG] > 8000
    assert flood(rig, packets) == expect
    still_in_control(rig)


def test_foreign_fleet_packets_are_rejected_before_any_hmac(flying):
    rig, rnd = flying, random.Random(3)
    keys = [OTHER_KEY, FleetKey.insecure()] + [FleetKey(rnd.randbytes(32)) for _ in range(50)]
    assert KEY.fleet_id not in {k.fleet_id for k in keys}
    packets = []
    for data in authentic(rig, rnd, N_ATTACK):
        p = decode_unverified(data)
        packets.append(
            encode_packet(rnd.choice(keys), p.payload, src=p.src, dst=p.dst, seq=p.seq, echo=p.echo)
        )
    assert flood(rig, packets) == Counter({fleet.WRONG_FLEET: N_ATTACK})
    still_in_control(rig)


def test_replayed_packets_are_rejected_within_and_below_the_window():
    rig = Rig()
    rig.run(300)
    rnd = random.Random(4)
    # Recorded on the ground: commands that would end or change a flight, heartbeats, pings.
    ground_phase = [Command.land(), Command.abort(), Command.disarm(), Command.ping(), None]
    for i in range(N_ATTACK):
        cmd = rnd.choice(ground_phase)
        rig.transmit(rig.gs.heartbeat() if cmd is None else rig.gs.packet(cmd))
        if i % 50 == 49:
            rig.run(1)
    rig.run(1)
    assert rig.mode is Mode.DISARMED
    rig.fly_to_hold()  # recorded too: the ARM and TAKEOFF, and the flight's heartbeats
    rig.run(3000)
    recorded = list(rig.sent_by_gs)
    assert len(recorded) > N_ATTACK
    highest = rig.ep.window.highest(GS)
    assert highest == rig.gs.seq.last  # the drone has accepted all of them
    recent = [d for d in recorded if highest - decode_unverified(d).seq < 64]
    packets = recorded + recent * 20  # the last ones many times over
    rnd.shuffle(packets)
    expect = Counter(
        fleet.REPLAYED if highest - decode_unverified(d).seq < 64 else fleet.TOO_OLD
        for d in packets
    )
    assert expect[fleet.REPLAYED] > 1000 and expect[fleet.TOO_OLD] > 9000
    assert len(packets) >= N_ATTACK
    assert flood(rig, packets) == expect
    still_in_control(rig)


def test_replays_after_a_drone_reboot_do_not_fly_or_keep_the_link():
    nvs = FakeNvs({KEY_NVS_KEY: KEY_BYTES})
    gs = Ground()
    rig = Rig(nvs=nvs, ground=gs)
    rig.run(300)
    rig.sent_by_gs.clear()
    for cmd in (Command.arm(), Command.takeoff(2000), Command.land(), Command.abort()):
        rig.command(cmd)
    rig.run(2000)  # and heartbeats
    recorded = list(rig.sent_by_gs)
    listener = Ground()  # the ground station, hearing the rebooted drone's ACKs afresh
    listener.seq = SequenceCounter(GS_EPOCH, gs.seq.last & 0xFFFFFFFF)
    rebooted = Rig(nvs=nvs, ground=listener)  # its window is empty, its epoch new
    rebooted.gs_heartbeats = False
    rebooted.run(300)
    for data in recorded:
        rebooted.deliver(data, mac=ATTACKER_MAC)
    rebooted.run(1)
    commands = [decode_unverified(d) for d in recorded]
    acks = {p.payload.command: listener.acks[p.seq] for p in commands if p.type == fleet.COMMAND}
    assert len(acks) == 4
    assert (acks[fleet.ARM].result, acks[fleet.ARM].detail) == (fleet.STALE_COMMAND, 2)
    assert (acks[fleet.TAKEOFF].result, acks[fleet.TAKEOFF].detail) == (fleet.STALE_COMMAND, 2)
    assert acks[fleet.LAND].result == acks[fleet.ABORT].result == fleet.NOT_FLYING
    assert rebooted.mode is Mode.DISARMED and rebooted.ep.stats[fleet.WRONG_EPOCH] == 2
    assert rebooted.ep.link_rx_us == LINK_NEVER  # recorded heartbeats prove no link
    assert rebooted.ep.stats[rd.STAT_UNFRESH] == len(recorded)
    # played once more, they are replays
    before = rebooted.ep.stats[fleet.REPLAYED]
    for data in recorded:
        rebooted.deliver(data, mac=ATTACKER_MAC)
    rebooted.run(1)
    assert rebooted.ep.stats[fleet.REPLAYED] == before + len(recorded)


# -- junk ------------------------------------------------------------------------------------------


def _counted(stats: Counter) -> int:
    return (
        sum(stats[r] for r in fleet.REJECT_REASONS)
        + stats[rd.STAT_ACCEPTED]
        + stats[rd.STAT_BAD_FRAME]
    )


def _junk_header(rnd_bytes: bytes, ptype: int) -> bytes:
    head = b"CQ" + bytes((fleet.FLEET_VERSION, ptype))
    return head + KEY.fleet_id.to_bytes(4, "little") + rnd_bytes


junk = st.one_of(
    st.binary(max_size=300),
    st.builds(_junk_header, st.binary(max_size=292), st.integers(0, 255)),
    st.builds(lambda b: b"CQ" + b, st.binary(max_size=298)),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=junk,
    src=st.one_of(st.just(ATTACKER_MAC), st.just(GS_MAC), st.binary(max_size=8)),
    rssi=st.integers(-(2**40), 2**40),
)
def test_any_frame_never_raises_and_is_counted_once(data, src, rssi):
    rig = shared_rig()
    before = _counted(rig.ep.stats)
    rig.radio.inbox.append(RadioFrame(src, data, rssi))
    rig.ep.update(rig.now, rig.fw)
    rig.radio.take()
    assert _counted(rig.ep.stats) == before + 1
    assert -128 <= rig.ep.last_rssi <= 127


def test_thousands_of_random_frames_never_raise():
    rig = Rig(plant=False)
    rig.gs_heartbeats = False
    rig.run(300)
    rnd = random.Random(5)
    base = authentic(rig, rnd, 50)
    frames = []
    for i in range(6000):
        kind = i % 4
        if kind == 0:
            data = rnd.randbytes(rnd.randrange(301))
        elif kind == 1:
            data = _junk_header(rnd.randbytes(rnd.randrange(293)), rnd.randrange(1, 5))
        elif kind == 2:  # an authentic packet cut short or extended
            good = rnd.choice(base)
            n = rnd.randrange(301)
            data = good[:n] if n < len(good) else good + rnd.randbytes(n - len(good))
            if len(data) == len(good):
                data = data[:-1]
        else:  # several bytes overwritten
            data = bytearray(rnd.choice(base))
            for _ in range(rnd.randrange(1, 6)):
                data[rnd.randrange(len(data))] = rnd.randrange(256)
            data = bytes(data)
            if data in base:
                continue
        frames.append(data)
    before = Counter(rig.ep.stats)
    delta = flood(rig, frames, mac=ATTACKER_MAC)
    assert sum(delta.values()) == len(frames) and rig.mode is Mode.DISARMED
    assert delta[fleet.MALFORMED] > 1000 and delta[fleet.BAD_TAG] > 1000
    assert before[fleet.BAD_MAGIC] < rig.ep.stats[fleet.BAD_MAGIC]
    assert all(rig.ep.stats[r] >= 0 for r in fleet.REJECT_REASONS)
