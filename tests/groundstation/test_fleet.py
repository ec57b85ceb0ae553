"""The ground station's fleet model and command tracker, on a fake clock (no I/O).

Drones here are scripted by hand with protocol.fleet, as a drone's radio endpoint would
build its packets (docs/fleet-protocol.md §5, §7.1)."""

from __future__ import annotations

import itertools
import json
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.fleet import (
    ABORT_RETRY,
    ACKED,
    DEFAULT_RETRY,
    NO_ANSWER,
    NOT_SENT,
    PENDING,
    SUPERSEDED,
    Fleet,
    RetryPolicy,
    choose_epoch,
    home_offset_ned,
    read_epoch_state,
    reserve_epoch,
)
from groundstation.gateway import ned_to_geodetic
from protocol import fleet as fp
from protocol import serial_link as sl
from protocol.espnow import BROADCAST_MAC

KEY = fp.FleetKey(bytes(range(1, 33)))
OTHER_KEY = fp.FleetKey(bytes(range(101, 133)))
RELAY_MAC = bytes.fromhex("246f28ffff00")
GS_EPOCH = 1_700_000_000


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Drone:
    """A drone's side of the protocol, by hand: its counter, its window for the ground
    station, and packets built and checked with protocol.fleet."""

    def __init__(self, drone_id: int, epoch: int = 7, key: fp.FleetKey = KEY) -> None:
        self.id = drone_id
        self.mac = bytes.fromhex(f"246f2800{drone_id:04x}")
        self.key = key
        self.seq = fp.SequenceCounter(epoch)
        self.window = fp.ReplayWindow(64)

    def rx(self, payload, *, echo: int | None = None, rssi: int = -50, dst: int = 0, src=None):
        """A RADIO_RX of a packet from this drone (echo: the latest ground seq it holds)."""
        echo = self.window.highest(0) if echo is None else echo
        data = fp.encode_packet(
            self.key,
            payload,
            src=self.id if src is None else src,
            dst=dst,
            seq=self.seq.next(),
            echo=echo,
        )
        return sl.RadioRx(
            src_mac=self.mac, dst_mac=RELAY_MAC, rssi_dbm=rssi, rx_time_us=0, data=data
        )

    def telemetry(self, mode: int = 1, down_mm: int = 0, *, echo=None, dst=0, **kw):
        fields = dict(
            mode=mode,
            gnss_fix=3,
            satellites=11,
            battery_percent=87,
            battery_mv=11_900,
            north_mm=1500,
            east_mm=-250,
            down_mm=down_mm,
            vn_mm_s=10,
            ve_mm_s=0,
            vd_mm_s=-5,
            roll_cdeg=120,
            pitch_cdeg=-300,
            yaw_cdeg=9000,
            health=0,
            rssi_dbm=-61,
            link_quality=97,
            ground_age_ms=80,
            uptime_ms=12_345,
        )
        fields.update(kw)
        return self.rx(fp.Telemetry(**fields), echo=echo, dst=dst)

    def hear(self, tx: sl.RadioTx) -> fp.FleetPacket | None:
        """The drone's receive pipeline for one RADIO_TX (None if not for it / rejected)."""
        if tx.dest_mac not in (self.mac, BROADCAST_MAC):
            return None
        verdict = fp.verify(tx.data, self.key)
        if not verdict.ok:
            return None
        p = verdict.packet
        if fp.check_addressing(p, self.id) or self.window.accept(0, p.seq):
            return None
        return p

    def ack(self, command_packet: fp.FleetPacket, result: int = fp.ACCEPTED, detail: int = 0):
        ack = fp.Ack(
            command_seq=command_packet.seq,
            command=command_packet.payload.command,
            result=result,
            detail=detail,
        )
        return self.rx(ack)


def make_fleet(clock: FakeClock | None = None, **kw) -> Fleet:
    return Fleet(KEY, clock=clock or FakeClock(), epoch=GS_EPOCH, **kw)


def packets(frames):
    return [fp.verify(f.data, KEY).packet for f in frames]


def commands(frames):
    return [(f, p) for f, p in zip(frames, packets(frames), strict=True) if p.type == fp.COMMAND]


def run(fleet: Fleet, clock: FakeClock, until: float, step: float | None = None):
    """Poll up to clock time ``until``: at every time the fleet says something is due
    (``next_due``), or every ``step`` s; returns [(time, frame, packet)]."""
    out = []
    while clock.t < until - 1e-9:
        for frame in fleet.poll():
            out.append((clock.t, frame, fp.verify(frame.data, KEY).packet))
        if step is None:
            due = fleet.next_due()
            clock.t = due if due > clock.t else clock.t + 0.001
        else:
            clock.t = round(clock.t + step, 9)
    return out


def expected_attempt_times(policy: RetryPolicy, timeout: float) -> list[float]:
    times, t, n = [0.0], 0.0, 1
    while True:
        t += policy.wait_after(n)
        if t >= timeout:
            return times
        times.append(t)
        n += 1


# -- the tracker's timeline -------------------------------------------------------------


def test_retry_policy_values():
    assert [DEFAULT_RETRY.wait_after(n) for n in range(1, 6)] == [0.25, 0.375, 0.5625, 0.84375, 1.0]
    assert [ABORT_RETRY.wait_after(n) for n in (1, 2, 3, 4)] == [0.1, 0.125, 0.15625, 0.1953125]
    assert ABORT_RETRY.wait_after(10) == 0.25
    with pytest.raises(ValueError, match="factor"):
        RetryPolicy(0.1, 0.5, 1.0)
    with pytest.raises(ValueError, match="first_s"):
        RetryPolicy(0.0, 1.5, 1.0)


def test_unanswered_command_is_retried_with_backoff_until_the_deadline():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    t0 = clock.t
    handle = fleet.command(fp.Command.takeoff(2500), 1, timeout=5.0)
    sent = [(t - t0, p) for t, _, p in run(fleet, clock, t0 + 6.0) if p.type == fp.COMMAND]
    times = [round(t, 6) for t, _ in sent]
    assert times == [0.0, 0.25, 0.625, 1.1875, 2.03125, 3.03125, 4.03125]
    assert times == [round(t, 6) for t in expected_attempt_times(DEFAULT_RETRY, 5.0)]
    seqs = [p.seq for _, p in sent]
    assert len(set(seqs)) == len(seqs) and seqs == sorted(seqs)  # a new packet each time
    assert {p.echo for _, p in sent} == {drone.seq.last}  # the drone's latest seq
    assert all(p.payload == fp.Command.takeoff(2500) and p.dst == 1 for _, p in sent)
    result = handle.results[1]
    assert result.status == NO_ANSWER and result.attempts == 7 and handle.done
    assert not handle.ok and handle.unanswered() == [1]
    assert abs(result.finished_at - (t0 + 5.0)) < 0.002
    assert result.describe() == "no answer (7 attempts)"
    assert fleet.active == []


def test_every_retransmission_names_the_first_attempt():
    """The drone executes a command once (docs/fleet-protocol.md §7.1): every retry after
    the first attempt carries that attempt's seq; a broadcast's unicast retries carry the
    broadcast's."""
    clock = FakeClock()
    fleet = make_fleet(clock)
    for drone_id in (1, 2):
        fleet.handle_frame(Drone(drone_id).telemetry())
    t0 = clock.t
    fleet.command(fp.Command.takeoff(2500), 1, timeout=2.0)
    sent = [p for _, _, p in run(fleet, clock, t0 + 2.5) if p.type == fp.COMMAND]
    assert len(sent) >= 3
    first = sent[0]
    assert first.payload.original_seq == 0
    assert {p.payload.original_seq for p in sent[1:]} == {first.seq}
    assert all(p.payload == fp.Command.takeoff(2500) for p in sent)
    t0 = clock.t
    fleet.command(fp.Command.abort(), "all", timeout=1.0)
    sent = [p for _, _, p in run(fleet, clock, t0 + 1.5) if p.type == fp.COMMAND]
    broadcast = sent[0]
    assert broadcast.dst == fp.BROADCAST_ID and broadcast.payload.original_seq == 0
    assert {p.dst for p in sent[1:]} == {1, 2}
    assert {p.payload.original_seq for p in sent[1:]} == {broadcast.seq}


def test_abort_is_retried_faster_than_anything_else():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    t0 = clock.t
    fleet.command(fp.Command.abort(), 1, timeout=2.0)
    abort = [t - t0 for t, _, p in run(fleet, clock, t0 + 2.5) if p.type == fp.COMMAND]
    assert abort[:5] == pytest.approx([0.0, 0.1, 0.225, 0.38125, 0.57656], abs=1e-5)
    assert abort == pytest.approx(expected_attempt_times(ABORT_RETRY, 2.0), abs=1e-9)
    gaps = [b - a for a, b in itertools.pairwise(abort)]
    assert max(gaps) <= 0.2501 and min(gaps) >= 0.0999
    takeoff = expected_attempt_times(DEFAULT_RETRY, 2.0)
    assert len(abort) >= 2 * len(takeoff)  # 9 ABORTs where a TAKEOFF gets 4


def test_an_ack_of_any_attempt_ends_tracking_and_later_acks_change_nothing():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    t0 = clock.t
    handle = fleet.command(fp.Command.arm(), 1)
    sent = [(t, p) for t, _, p in run(fleet, clock, t0 + 0.7) if p.type == fp.COMMAND]
    assert len(sent) == 3
    clock.t = t0 + 0.7
    fleet.handle_frame(drone.ack(sent[0][1]))  # the first attempt's ACK, delayed
    result = handle.results[1]
    assert result.status == ACKED and result.ok and result.result_name == "ACCEPTED"
    assert result.rtt_s == pytest.approx(0.7) and result.attempts == 3
    assert handle.done and handle.ok
    fleet.drain_events()
    fleet.handle_frame(drone.ack(sent[2][1], fp.BUSY))  # a later attempt's ACK
    assert result.result == fp.ACCEPTED
    assert [e.kind for e in fleet.drain_events()] == ["late_ack"]
    later = [p for _, _, p in run(fleet, clock, t0 + 3.0) if p.type == fp.COMMAND]
    assert later == []


def test_per_drone_results_accepted_refused_and_no_answer():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drones = {i: Drone(i) for i in (1, 2, 3)}
    for d in drones.values():
        fleet.handle_frame(d.telemetry())
    handle = fleet.command(fp.Command.takeoff(2000), "all", timeout=1.0)
    first = commands(fleet.poll())
    # TAKEOFF to all: one unicast per drone, to its MAC, with its own echo
    assert [(p.dst, f.dest_mac, p.echo) for f, p in first] == [
        (i, drones[i].mac, drones[i].seq.last) for i in (1, 2, 3)
    ]
    clock.t += 0.05
    fleet.handle_frame(drones[1].ack(drones[1].hear(first[0][0])))
    fleet.handle_frame(drones[2].ack(drones[2].hear(first[1][0]), fp.LOW_BATTERY, 3300))
    run(fleet, clock, clock.t + 1.2)
    r = handle.results
    assert r[1].ok and r[1].describe().startswith("ACCEPTED (1 attempt, 50 ms")
    assert r[2].refused and r[2].result_name == "LOW_BATTERY" and r[2].detail == 3300
    assert r[2].describe() == "refused: LOW_BATTERY (battery 3300 mV)"
    assert r[3].status == NO_ANSWER and r[3].attempts == 3
    assert handle.refused() == [2] and handle.unanswered() == [3] and not handle.ok
    summary = handle.as_dict()
    assert summary["command"] == "TAKEOFF" and summary["args"] == {"altitude_mm": 2000}
    assert [x["status"] for x in summary["results"]] == ["acked", "acked", "no_answer"]
    json.dumps(summary)


@pytest.mark.parametrize("command", [fp.Command.abort(), fp.Command.land()])
def test_abort_and_land_to_all_go_as_one_broadcast_then_per_drone_unicasts(command):
    clock = FakeClock()
    fleet = make_fleet(clock)
    d1, d2, d3 = Drone(1), Drone(2), Drone(3)
    fleet.handle_frame(d1.telemetry())
    fleet.handle_frame(d2.telemetry())
    t0 = clock.t
    handle = fleet.command(command, "all", timeout=3.0)
    first = commands(fleet.poll())
    assert len(first) == 1
    frame, bcast = first[0]
    assert frame.dest_mac == BROADCAST_MAC and bcast.dst == fp.BROADCAST_ID and bcast.echo == 0
    assert handle.broadcast and handle.broadcast_seq == bcast.seq
    # both drones hear the broadcast; only drone 1's ACK gets back
    assert d1.hear(frame) is not None and d2.hear(frame) is not None
    clock.t += 0.02
    fleet.handle_frame(d1.ack(bcast))
    assert handle.results[1].ok and handle.results[1].attempts == 1
    # drone 3 is first heard now: adopted, and its unicast goes at once
    fleet.handle_frame(d3.telemetry())
    assert handle.targets == [1, 2, 3]
    later = [(t - t0, f, p) for t, f, p in run(fleet, clock, t0 + 0.6) if p.type == fp.COMMAND]
    to2 = [(round(t, 3), f, p) for t, f, p in later if p.dst == 2]
    to3 = [(round(t, 3), f, p) for t, f, p in later if p.dst == 3]
    assert {p.dst for _, _, p in later} == {2, 3}  # never again to drone 1, never broadcast
    policy = handle.retry
    assert to2[0][0] == pytest.approx(policy.wait_after(1), abs=0.002)
    assert to2[0][1].dest_mac == d2.mac and to2[0][2].echo == d2.seq.last
    assert to3[0][0] == pytest.approx(0.02, abs=0.002)
    fleet.handle_frame(d2.ack(d2.hear(to2[-1][1])))
    fleet.handle_frame(d3.ack(d3.hear(to3[0][1])))
    assert handle.done and handle.ok
    assert handle.results[2].attempts == 1 + len(to2)  # the broadcast counted


def test_abort_all_adopts_a_drone_whose_first_packet_is_its_ack_of_the_broadcast():
    clock = FakeClock()
    fleet = make_fleet(clock)
    handle = fleet.command(fp.Command.abort(), "all")
    assert handle.targets == [] and handle.done  # nobody known yet
    frame, bcast = commands(fleet.poll())[0]
    stranger = Drone(9)
    assert stranger.hear(frame) is not None
    fleet.handle_frame(stranger.ack(bcast))
    assert handle.targets == [9] and handle.results[9].ok


def test_takeoff_to_all_is_never_broadcast():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    fleet.command(fp.Command.takeoff(1000), "all")
    sent = run(fleet, clock, clock.t + 3)
    assert all(p.dst == 1 for _, _, p in sent if p.type == fp.COMMAND)


def test_stale_command_is_retried_at_once_with_the_acks_seq_as_echo():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    handle = fleet.command(fp.Command.goto(1000, 2000, -1500), 1)
    ((frame, p),) = commands(fleet.poll())
    clock.t += 0.03
    stale = drone.ack(drone.hear(frame), fp.STALE_COMMAND, fp.STALE_DETAIL[fp.STALE])
    fleet.handle_frame(stale)
    assert handle.results[1].status == PENDING
    ((frame2, p2),) = commands(fleet.poll())
    assert p2.seq > p.seq and p2.echo == fp.verify(stale.data, KEY).packet.seq
    assert p2.payload == p.payload
    fleet.handle_frame(drone.ack(drone.hear(frame2)))
    assert handle.results[1].ok and handle.results[1].attempts == 2


def test_a_tx_failure_allows_one_immediate_retry():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    t0 = clock.t
    fleet.command(fp.Command.arm(), 1)
    ((f1, _),) = commands(fleet.poll())
    clock.t = t0 + 0.01
    fleet.handle_frame(sl.TxStatus(handle=f1.handle, status=sl.TX_FAIL, esp_err=0))
    ((f2, _),) = commands(fleet.poll())  # at once
    clock.t = t0 + 0.02
    fleet.handle_frame(sl.TxStatus(handle=f2.handle, status=sl.TX_FAIL, esp_err=0))
    assert commands(fleet.poll()) == []  # not twice in a row
    assert fleet.tx_failures == {"TX_FAIL": 2} and fleet.drones[1].tx_failures == 2
    # the back-off of the replaced attempt continues: next at 0.01 + 0.25
    sent = [round(t - t0, 3) for t, _, p in run(fleet, clock, t0 + 0.7) if p.type == fp.COMMAND]
    assert sent == [0.26, 0.635]


def test_fresh_echo_commands_wait_for_the_drone_but_abort_goes_at_once():
    clock = FakeClock()
    fleet = make_fleet(clock)
    takeoff = fleet.command(fp.Command.takeoff(1500), 4, timeout=2.0)
    abort = fleet.command(fp.Command.abort(), 5, timeout=2.0)
    first = commands(fleet.poll())
    assert [(p.dst, f.dest_mac, p.echo) for f, p in first] == [(5, BROADCAST_MAC, 0)]
    assert fleet.next_due() <= clock.t + ABORT_RETRY.first_s
    clock.t += 0.3
    d4 = Drone(4)
    fleet.handle_frame(d4.telemetry())
    sent = commands(fleet.poll())
    to4 = [(f, p) for f, p in sent if p.dst == 4]
    assert len(to4) == 1 and to4[0][0].dest_mac == d4.mac and to4[0][1].echo == d4.seq.last
    fleet.handle_frame(d4.ack(d4.hear(to4[0][0])))
    assert takeoff.results[4].ok and takeoff.results[4].attempts == 1
    assert abort.results[5].status == PENDING


def test_a_new_command_supersedes_pending_ones_except_abort():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    old_goto = fleet.command(fp.Command.goto(5000, 0, -2000), 1)
    fleet.poll()
    abort = fleet.command(fp.Command.abort(), 1)
    assert old_goto.results[1].status == SUPERSEDED
    ping = fleet.command(fp.Command.ping(), 1)
    takeoff = fleet.command(fp.Command.takeoff(2000), 1)
    assert abort.results[1].status == PENDING and ping.results[1].status == PENDING
    clock.t += 1.0
    sent = {p.payload.command for _, p in commands(fleet.poll())}
    assert sent == {fp.ABORT, fp.PING, fp.TAKEOFF}
    assert "superseded" in old_goto.results[1].describe()
    assert takeoff.results[1].status == PENDING


def test_cancel_stops_the_retries():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    handle = fleet.command(fp.Command.land(), "all")
    fleet.poll()
    handle.cancel(clock.t)
    assert handle.results[1].status == "cancelled" and handle.done and not handle.ok
    assert [p for _, _, p in run(fleet, clock, clock.t + 2) if p.type == fp.COMMAND] == []
    fleet.handle_frame(Drone(2).telemetry())
    assert handle.targets == [1]  # a cancelled all-drones command adopts nobody


def test_relay_boot_resends_what_is_pending():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    fleet.command(fp.Command.arm(), 1)
    assert len(commands(fleet.poll())) == 1
    clock.t += 0.05
    assert commands(fleet.poll()) == []

    def status(flags, uptime_ms):
        return sl.RelayStatus(
            link_version=1, fw_major=1, fw_minor=0, fw_patch=0, mac=RELAY_MAC, channel=1,
            espnow_version=1, peer_count=1, flags=flags, uptime_ms=uptime_ms,
            rx_packets=0, tx_packets=0, tx_failures=0, serial_errors=0,
        )  # fmt: skip

    fleet.handle_frame(status(0, 90_000))
    assert commands(fleet.poll()) == []
    fleet.drain_events()
    boot = status(sl.RELAY_STATUS_BOOT, 20)
    fleet.handle_frame(boot)
    assert len(commands(fleet.poll())) == 1
    assert fleet.relay == boot
    assert [(e.kind, e.level) for e in fleet.drain_events() if e.kind.startswith("relay")] == [
        ("relay_boot", "warning")
    ]


def _relay_status(flags: int, uptime_ms: int) -> sl.RelayStatus:
    return sl.RelayStatus(
        link_version=1, fw_major=1, fw_minor=0, fw_patch=0, mac=RELAY_MAC, channel=1,
        espnow_version=1, peer_count=1, flags=flags, uptime_ms=uptime_ms,
        rx_packets=0, tx_packets=0, tx_failures=0, serial_errors=0,
    )  # fmt: skip


def test_after_a_reconnect_nothing_goes_out_until_the_relay_answers_then_once():
    """The port reopened: frames wait for the relay's first status (here the BOOT of an
    ESP32 reset by the port opening), then what is pending goes once; a second status (the
    reply to the link's STATUS_REQUEST) re-sends nothing."""
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    fleet.link_connected()
    handle = fleet.command(fp.Command.arm(), 1)
    assert not fleet.relay_ready
    assert fleet.poll() == [] and fleet.next_due() == clock.t + 2.0  # not even a heartbeat
    clock.t += 0.3
    assert fleet.poll() == []
    fleet.handle_frame(_relay_status(sl.RELAY_STATUS_BOOT, 20))
    assert fleet.relay_ready
    sent = commands(fleet.poll())
    assert len(sent) == 1 and handle.results[1].attempts == 1
    fleet.handle_frame(_relay_status(0, 60))
    clock.t += 0.01
    assert commands(fleet.poll()) == []  # the second status is no reason to send again
    fleet.handle_frame(drone.ack(sent[0][1]))
    assert handle.ok and handle.results[1].attempts == 1


def test_a_relay_that_never_answers_is_written_to_after_the_timeout():
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    fleet.link_connected()
    fleet.command(fp.Command.ping(), 1)
    clock.t += 1.99
    assert fleet.poll() == []
    clock.t += 0.01
    assert len(commands(fleet.poll())) == 1 and fleet.relay_ready


def test_a_command_while_the_link_is_down_is_not_sent_and_says_so():
    """The console once reported "ABORT: no answer (21 attempts)" with the port closed:
    nothing had left it. Attempts count only what was written to the relay."""
    clock = FakeClock()
    fleet = make_fleet(clock)
    fleet.handle_frame(Drone(1).telemetry())
    fleet.poll()
    fleet.link_lost()
    handle = fleet.command(fp.Command.abort(), "all", timeout=1.0)
    frames = run(fleet, clock, clock.t + 1.5)
    assert frames == []
    result = handle.results[1]
    assert result.status == NOT_SENT and result.attempts == 0
    assert result.describe() == "not sent (link down)"
    assert handle.unsent() == [1] and handle.unanswered() == []
    kinds = [e.kind for e in fleet.drain_events()]
    assert "command_sent" not in kinds and kinds.count("link_down") == 1
    assert handle.as_dict()["results"][0]["reason"] == "link down"


def test_a_link_back_before_the_deadline_sends_the_command_once_the_relay_answers():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    fleet.link_lost()
    handle = fleet.command(fp.Command.arm(), 1, timeout=5.0)
    assert run(fleet, clock, clock.t + 1.0, step=0.1) == []
    fleet.link_connected()
    fleet.handle_frame(_relay_status(0, 1000))
    sent = commands(fleet.poll())
    assert len(sent) == 1 and handle.results[1].attempts == 1
    fleet.handle_frame(drone.ack(sent[0][1]))
    assert handle.ok


def test_a_command_to_a_drone_never_heard_is_not_sent_for_that_reason():
    clock = FakeClock()
    fleet = make_fleet(clock)
    handle = fleet.command(fp.Command.takeoff(2000), 5, timeout=1.0)  # needs a fresh echo
    assert commands([frame for _, frame, _ in run(fleet, clock, clock.t + 1.5)]) == []
    assert handle.results[5].describe() == "not sent (drone not heard)"


def test_a_drone_restarted_with_a_lower_sequence_is_reacquired_once_it_hears_us():
    """A drone whose NVS epoch did not survive (a SIL restarted) counts from below its
    window: its packets are TOO_OLD until one carries an echo of our recent packets (it
    heard our 1 Hz broadcast heartbeat), which no replay could carry."""
    clock = FakeClock()
    fleet = make_fleet(clock)
    old = Drone(2, epoch=7)
    for _ in range(20):
        fleet.handle_frame(old.telemetry(mode=3, down_mm=-2000))
    replay = old.telemetry()  # recorded now, replayed after the restart
    fleet.poll()
    fleet.drain_events()
    restarted_at = clock.t
    new = Drone(2, epoch=1)
    fleet.handle_frame(new.telemetry(mode=0))  # echo 0: it has heard nothing yet
    assert fleet.rejects[fp.TOO_OLD] == 1
    heard, unheard_packets = None, 1
    while heard is None:
        clock.t = round(clock.t + 0.1, 6)
        for frame in fleet.poll():
            if new.hear(frame) is not None:
                heard = clock.t
        fleet.handle_frame(new.telemetry(mode=0))  # 10 Hz telemetry
        unheard_packets += heard is None
    assert heard - restarted_at <= 1.0 + 1e-9  # the next broadcast heartbeat
    assert fleet.rejects[fp.TOO_OLD] == unheard_packets  # then the first one is accepted
    events = [e for e in fleet.drain_events() if e.kind == "drone_restart"]
    assert len(events) == 1 and events[0].level == "error"  # it was flying (HOLD)
    assert "epoch 7 -> 1" in events[0].message
    assert fleet.drones[2].epoch == 1 and fleet.drones[2].reboots == 1
    assert fleet.echo(2) == new.seq.last
    before = fleet.rejects[fp.TOO_OLD]
    fleet.handle_frame(replay)  # the epoch it left: rejected without a fresh echo
    assert fleet.rejects[fp.TOO_OLD] == before + 1 and fleet.drones[2].epoch == 1
    fleet.handle_frame(Drone(2, epoch=8).telemetry())  # a real reboot, to a new epoch
    assert fleet.drones[2].epoch == 8
    fleet.handle_frame(new.telemetry(mode=0))
    assert fleet.rejects[fp.TOO_OLD] == before + 1 and fleet.accepted > 20


def test_command_arguments_are_checked():
    fleet = make_fleet()
    with pytest.raises(ValueError, match="drone"):
        fleet.command(fp.Command.ping(), 0)
    with pytest.raises(ValueError, match="drone"):
        fleet.command(fp.Command.ping(), [1, 255])
    with pytest.raises(ValueError, match="drones"):
        fleet.command(fp.Command.ping(), "everyone")
    with pytest.raises(ValueError, match="timeout"):
        fleet.command(fp.Command.ping(), 1, timeout=0)
    with pytest.raises(ValueError, match="cmd"):
        fleet.command(fp.PING, 1)


# -- receiving ----------------------------------------------------------------------------


def test_reboot_is_detected_when_a_drones_epoch_increases():
    clock = FakeClock()
    fleet = make_fleet(clock)
    before = Drone(2, epoch=41)
    fleet.handle_frame(before.telemetry(mode=3, down_mm=-2000))  # HOLD, 2 m up
    fleet.drain_events()
    clock.t += 1
    after = Drone(2, epoch=42)
    fleet.handle_frame(after.telemetry(mode=0))
    events = [e for e in fleet.drain_events() if e.kind == "drone_reboot"]
    assert len(events) == 1 and events[0].drone == 2
    assert events[0].level == "error"  # in flight: an incident
    assert "epoch 41 -> 42" in events[0].message and "HOLD" in events[0].message
    assert fleet.drones[2].reboots == 1 and fleet.drones[2].epoch == 42
    # the old epoch's packets are now below the window
    fleet.handle_frame(before.telemetry())
    assert fleet.rejects[fp.TOO_OLD] == 1
    # a reboot on the ground is a warning
    fleet.handle_frame(Drone(2, epoch=43).telemetry(mode=0))
    assert [e.level for e in fleet.drain_events() if e.kind == "drone_reboot"] == ["warning"]


def test_every_reject_reason_is_counted_and_changes_nothing():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    good = drone.telemetry()
    assert fleet.handle_frame(good) is not None
    state_before = fleet.drones[1].packets

    def rx(data):
        return sl.RadioRx(src_mac=drone.mac, dst_mac=RELAY_MAC, rssi_dbm=-40, rx_time_us=1,
                          data=data)  # fmt: skip

    tampered = bytearray(drone.telemetry().data)
    tampered[-1] ^= 0x01
    foreign = Drone(1, key=OTHER_KEY).telemetry()
    v2 = bytearray(drone.telemetry().data)
    v2[2] = fp.FLEET_VERSION + 1  # another protocol version
    cases = [
        rx(b""),  # malformed
        rx(b"\x00" * 20),  # malformed: too short
        rx(b"XY" + bytes(60)),  # bad magic
        rx(bytes(v2)),  # bad version
        foreign,  # wrong fleet
        rx(bytes(tampered)),  # bad tag
        good,  # replayed
        drone.telemetry(dst=2),  # not for me (to another drone)
        drone.rx(fp.Ack(command_seq=1 << 32, command=1, result=0, detail=0), src=0, dst=1),
        drone.telemetry(echo=fp.make_seq(GS_EPOCH - 1, 5)),  # an earlier ground epoch
        drone.telemetry(echo=fp.make_seq(GS_EPOCH, 999)),  # names a packet never sent
    ]
    for frame in cases:
        assert fleet.handle_frame(frame) is None
    # too old: more than 64 packets below the highest accepted
    old = drone.telemetry()
    for _ in range(70):
        fleet.handle_frame(drone.telemetry())
    fleet.handle_frame(old)
    counted = {k: v for k, v in fleet.rejects.items() if v}
    assert counted == {
        fp.MALFORMED: 2,
        fp.BAD_MAGIC: 1,
        fp.BAD_VERSION: 1,
        fp.WRONG_FLEET: 1,
        fp.BAD_TAG: 1,
        fp.REPLAYED: 1,
        fp.NOT_FOR_ME: 1,
        fp.REFLECTED: 1,
        fp.WRONG_EPOCH: 1,
        fp.BAD_ECHO: 1,
        fp.TOO_OLD: 1,
    }
    assert set(fleet.rejects) == set(fp.REJECT_REASONS)
    assert fleet.drones[1].packets == state_before + 70 and list(fleet.drones) == [1]


def test_an_echo_rejected_packet_does_not_move_the_window():
    fleet = make_fleet()
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    echo_before = fleet.echo(1)
    fleet.handle_frame(drone.telemetry(echo=fp.make_seq(GS_EPOCH - 1, 1)))
    assert fleet.rejects[fp.WRONG_EPOCH] == 1 and fleet.echo(1) == echo_before


def test_drone_table_values():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(3)
    fleet.handle_frame(drone.telemetry(mode=3, down_mm=-2150, health=fp.HEALTH_BITS["BATTERY_LOW"]))
    clock.t += 0.25
    hb = fp.Heartbeat(
        mode=3, fw_major=1, fw_minor=4, fw_patch=2, health=0, uptime_ms=5000,
        link_rssi_dbm=-55, link_quality=99, home_lat_e7=473_977_418, home_lon_e7=85_455_938,
        home_alt_mm=488_000,
    )  # fmt: skip
    fleet.handle_frame(drone.rx(hb, rssi=-47))
    (row,) = fleet.table()
    assert row["id"] == 3 and row["mode"] == "HOLD"
    assert row["altitude_m"] == 2.15 and row["position_ned_m"] == [1.5, -0.25, -2.15]
    assert row["battery_v"] == 11.9 and row["battery_percent"] == 87
    assert row["gnss_fix"] == 3 and row["satellites"] == 11
    assert row["attitude_deg"] == [1.2, -3.0, 90.0]
    assert row["drone_link_quality"] == 97 and row["rssi_dbm"] == -47
    assert row["last_heard_s"] == 0.0 and row["epoch"] == 7 and row["reboots"] == 0
    assert row["firmware"] == "1.4.2" and row["home"] == [47.3977418, 8.5455938, 488.0]
    assert row["health"] == []  # the heartbeat came last and reports none
    assert row["mac"] == "24:6f:28:00:00:03"
    clock.t += 2.0
    assert fleet.table()[0]["last_heard_s"] == 2.0
    json.dumps(fleet.table())


def test_link_quality_counts_lost_packets_and_silence():
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    for i in range(1, 56):  # 5 s at 11 packets/s, every packet heard
        fleet.handle_frame(drone.telemetry())
        assert fleet.drones[1].link_quality(clock.t) == 100, i
        clock.t += 1 / 11
    for i in range(55):  # the next 5 s: every second packet lost
        packet = drone.telemetry()
        if i % 2 == 0:
            fleet.handle_frame(packet)
        clock.t += 1 / 11
    assert fleet.drones[1].link_quality(clock.t) == pytest.approx(50, abs=2)
    fleet.drain_events()
    clock.t += 2.0
    assert fleet.drones[1].link_quality(clock.t) == pytest.approx(30, abs=3)  # 3 s at 50 %
    fleet.poll()
    assert not [e for e in fleet.drain_events() if e.kind == "drone_silent"]
    clock.t += 1.5
    fleet.poll()
    assert [e.kind for e in fleet.drain_events() if e.drone == 1] == ["drone_silent"]
    clock.t += 1.6  # 5.1 s of silence: nothing left in the window
    assert fleet.drones[1].link_quality(clock.t) == 0
    assert fleet.table()[0]["silent"] is True
    fleet.handle_frame(drone.telemetry())
    assert "drone_back" in [e.kind for e in fleet.drain_events()]


# -- heartbeats -------------------------------------------------------------------------------


def test_heartbeat_schedule_unicast_per_known_drone_and_one_broadcast():
    clock = FakeClock()
    fleet = make_fleet(clock, firmware=(0, 1, 0))
    t0 = clock.t
    (only,) = packets(fleet.poll())  # first poll: nobody known, the broadcast only
    assert only.type == fp.HEARTBEAT and only.dst == fp.BROADCAST_ID and only.echo == 0
    assert (only.payload.fw_major, only.payload.fw_minor, only.payload.link_quality) == (0, 1, 255)
    d1, d2 = Drone(1), Drone(2)
    fleet.handle_frame(d1.telemetry())
    fleet.handle_frame(d2.rx(fp.Ack(command_seq=1 << 32, command=7, result=0, detail=0), rssi=-70))
    sent = run(fleet, clock, t0 + 3.5, step=0.01)
    beats = [(round(t - t0, 2), f, p) for t, f, p in sent]
    assert all(p.type == fp.HEARTBEAT for _, _, p in beats)
    assert sorted({t for t, _, _ in beats}) == [1.0, 2.0, 3.0]
    at1 = [(f, p) for t, f, p in beats if t == 1.0]
    assert [(p.dst, f.dest_mac) for f, p in at1] == [
        (1, d1.mac), (2, d2.mac), (255, BROADCAST_MAC)
    ]  # fmt: skip
    assert [p.echo for _, p in at1] == [d1.seq.last, d2.seq.last, 0]
    assert [p.payload.link_rssi_dbm for _, p in at1] == [-50, -70, -128]
    assert at1[0][1].payload.uptime_ms == 1000 and at1[0][1].payload.mode == 0
    # a late poll sends one round, not the missed ones
    clock.t = t0 + 7.2
    assert len(fleet.poll()) == 3
    assert fleet.poll() == []
    clock.t = t0 + 8.2
    assert len(fleet.poll()) == 3
    seqs = [p.seq for _, _, p in beats]
    assert seqs == sorted(seqs) and all(s >> 32 == GS_EPOCH for s in seqs)


# -- epochs ---------------------------------------------------------------------------------


def test_choose_epoch_is_max_of_stored_plus_one_and_unix_seconds():
    assert choose_epoch(None, 1_767_225_600.9) == 1_767_225_600
    assert choose_epoch(1_767_225_600, 1_767_225_600.2) == 1_767_225_601
    assert choose_epoch(1_000, 1_767_225_600.0) == 1_767_225_600
    assert choose_epoch(None, 0) == 1
    with pytest.raises(ValueError, match="epoch"):
        choose_epoch(0xFFFFFFFF, 10)


def test_reserve_epoch_persists_and_never_repeats(tmp_path):
    state = tmp_path / "fleet.key.epoch"
    assert read_epoch_state(state) is None
    first = reserve_epoch(state, 1_767_225_600.5)
    second = reserve_epoch(state, 1_767_225_600.7)  # the same second
    third = reserve_epoch(state, 1_767_225_700.0)
    assert (first, second, third) == (1_767_225_600, 1_767_225_601, 1_767_225_700)
    assert read_epoch_state(state) == third
    fleet = Fleet(KEY, state_file=state, unix_time=lambda: 1_767_225_650.0)
    assert fleet.epoch == third + 1 and read_epoch_state(state) == third + 1
    assert [p.epoch for p in packets(fleet.poll())] == [third + 1]
    state.write_text("garbage")
    with pytest.raises(ValueError, match="epoch state"):
        reserve_epoch(state, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fleet.key.epoch"]  # no temp files


# -- robustness ------------------------------------------------------------------------------


def _radio_rx(data: bytes) -> sl.RadioRx:
    return sl.RadioRx(src_mac=b"\x02" * 6, dst_mac=RELAY_MAC, rssi_dbm=-90, rx_time_us=0,
                      data=data)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_random_radio_data_never_raises(data):
    fleet = make_fleet()
    fleet.handle_frame(_radio_rx(data))
    fleet.poll()
    assert sum(fleet.rejects.values()) == 1 and fleet.drones == {}


def test_mutated_packets_never_raise_and_are_all_rejected():
    rng = random.Random(7)
    clock = FakeClock()
    fleet = make_fleet(clock)
    drone = Drone(1)
    fleet.handle_frame(drone.telemetry())
    originals = [drone.telemetry().data, drone.ack(fp.FleetPacket(
        KEY.fleet_id, 0, 1, fp.make_seq(GS_EPOCH, 1), 0, fp.Command.ping())).data]  # fmt: skip
    for data in originals:  # accepted once; unchanged copies are then replays
        assert fleet.handle_frame(_radio_rx(data)) is not None
    for _ in range(2000):
        data = bytearray(rng.choice(originals))
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            if op < 0.6 and data:
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            elif op < 0.8:
                data = data[: rng.randrange(len(data) + 1)]
            else:
                data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 20)))
        assert fleet.handle_frame(_radio_rx(bytes(data[:300]))) is None
        clock.t += 0.001
        fleet.poll()
    assert fleet.accepted == 3 and sum(fleet.rejects.values()) == 2000
    for frame in (sl.StatusRequest(), sl.SetChannel(channel=3), sl.Log(level=1, text="x"), None):
        fleet.handle_frame(frame)


@pytest.mark.parametrize("lat0", [0.0, 47.3977419, -33.9, 69.6])
def test_home_offsets_invert_the_gateways_geodetic_conversion(lat0):
    """home_offset_ned against groundstation.gateway.ned_to_geodetic (itself checked against
    an ECEF reference in test_gateway.py): a few hundred metres round trip to millimetres."""
    origin = (lat0, 8.5455938, 488.0)
    for ned in [(3.0, 0.0, 0.0), (0.0, 3.0, 0.0), (-120.0, 250.0, -4.5), (400.0, -300.0, 2.0)]:
        home = ned_to_geodetic(*origin, *ned)
        assert home_offset_ned(origin, home) == pytest.approx(ned, abs=2e-3)


def test_the_table_puts_every_drone_in_one_frame():
    clock = FakeClock()
    fleet = make_fleet(clock)
    origin = (47.3977419, 8.5455938, 488.0)
    for drone_id, east in ((1, 0.0), (2, 3.0)):
        lat, lon, alt = ned_to_geodetic(*origin, 0.0, east, 0.0)
        d = Drone(drone_id)
        hb = fp.Heartbeat(
            mode=3, fw_major=1, fw_minor=0, fw_patch=0, health=0, uptime_ms=1000,
            link_rssi_dbm=-50, link_quality=100, home_lat_e7=round(lat * 1e7),
            home_lon_e7=round(lon * 1e7), home_alt_mm=round(alt * 1000),
        )  # fmt: skip
        fleet.handle_frame(d.rx(hb))
        fleet.handle_frame(d.telemetry(mode=3, down_mm=-2000))  # north 1.5, east -0.25 (home)
    rows = {r["id"]: r for r in fleet.table()}
    assert rows[1]["home_offset_ned_m"] == [0.0, 0.0, 0.0]
    assert rows[2]["home_offset_ned_m"] == pytest.approx([0.0, 3.0, 0.0], abs=0.02)
    assert rows[1]["fleet_position_ned_m"] == pytest.approx([1.5, -0.25, -2.0], abs=0.01)
    assert rows[2]["fleet_position_ned_m"] == pytest.approx([1.5, 2.75, -2.0], abs=0.02)
