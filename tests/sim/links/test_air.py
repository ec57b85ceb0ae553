"""The simulated ESP-NOW air: ESP-IDF's errors and limits, loss, latency, RSSI, channel
time, determinism, and the UDP bridge between processes (loopback only)."""

from __future__ import annotations

import itertools
import json
import math
import os
import random
import socket
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from firmware_ref.hal import Radio, RadioError, RadioFrame
from protocol import espnow
from protocol.espnow import BROADCAST_MAC, ESP_NOW_MAX_TOTAL_PEER_NUM, airtime_us, frame_length
from sim_bridge.links.air import (
    ACK_US,
    CW_MIN,
    DIFS_US,
    SIFS_US,
    SLOT_US,
    TX_PENDING_LIMIT,
    Air,
    AirFrame,
    UdpAir,
)
from sim_bridge.world.clock import SimClock

ROOT = Path(__file__).resolve().parents[3]


def mac(i: int) -> bytes:
    return bytes.fromhex("246f2820") + i.to_bytes(2, "big")


def at(x: float, y: float = 0.0, z: float = 0.0):
    return lambda: (x, y, z)


def step(clock: SimClock, ms: float = 1.0) -> None:
    clock.advance(round(ms * 1000))


# -- ESP-IDF behaviour of one radio --------------------------------------------------------


def test_sim_radio_is_a_hal_radio_with_esp_idf_errors():
    air = Air()
    a = air.radio(mac(1))
    assert isinstance(a, Radio)
    assert a.mac == mac(1)
    with pytest.raises(RadioError) as err:
        a.send(BROADCAST_MAC, b"x")  # even broadcast needs its peer entry
    assert err.value.code == "ESP_ERR_ESPNOW_NOT_FOUND"
    a.add_peer(BROADCAST_MAC)
    a.send(BROADCAST_MAC, bytes(250))
    with pytest.raises(RadioError) as err:
        a.send(BROADCAST_MAC, bytes(251))
    assert err.value.code == "ESP_ERR_ESPNOW_ARG"
    with pytest.raises(RadioError) as err:
        a.send(mac(2), b"x")
    assert err.value.code == "ESP_ERR_ESPNOW_NOT_FOUND"
    with pytest.raises(RadioError) as err:
        a.add_peer(BROADCAST_MAC)
    assert err.value.code == "ESP_ERR_ESPNOW_EXIST"
    for i in range(ESP_NOW_MAX_TOTAL_PEER_NUM - 1):
        a.add_peer(mac(100 + i))
    assert len(a.peers) == ESP_NOW_MAX_TOTAL_PEER_NUM
    with pytest.raises(RadioError) as err:
        a.add_peer(mac(200))
    assert err.value.code == "ESP_ERR_ESPNOW_FULL"
    a.del_peer(mac(100))
    a.add_peer(mac(200))
    with pytest.raises(RadioError) as err:
        a.del_peer(mac(100))
    assert err.value.code == "ESP_ERR_ESPNOW_NOT_FOUND"
    with pytest.raises(RadioError) as err:
        a.add_peer(b"\x01\x02")
    assert err.value.code == "ESP_ERR_ESPNOW_ARG"


def test_channel_no_mem_power_and_v2_limits():
    air = Air()
    a = air.radio(mac(1))
    a.add_peer(mac(2), channel=6)  # a fixed channel other than the interface's
    with pytest.raises(RadioError) as err:
        a.send(mac(2), b"x")
    assert err.value.code == "ESP_ERR_ESPNOW_CHAN"
    a.set_channel(6)
    a.send(mac(2), b"x")
    with pytest.raises(ValueError, match="channel"):
        a.set_channel(15)
    a.add_peer(BROADCAST_MAC)
    for _ in range(TX_PENDING_LIMIT - 1):
        a.send(BROADCAST_MAC, b"burst")
    with pytest.raises(RadioError) as err:
        a.send(BROADCAST_MAC, b"one too many")
    assert err.value.code == "ESP_ERR_ESPNOW_NO_MEM"
    a.powered = False
    with pytest.raises(RadioError) as err:
        a.send(BROADCAST_MAC, b"x")
    assert err.value.code == "ESP_ERR_ESPNOW_NOT_INIT"
    v2 = air.radio(mac(3), espnow_version=2)
    v2.add_peer(BROADCAST_MAC)
    v2.send(BROADCAST_MAC, bytes(espnow.ESP_NOW_MAX_DATA_LEN_V2))
    with pytest.raises(RadioError) as err:
        v2.send(BROADCAST_MAC, bytes(espnow.ESP_NOW_MAX_DATA_LEN_V2 + 1))
    assert err.value.code == "ESP_ERR_ESPNOW_ARG"


def test_radio_arguments_are_checked():
    air = Air()
    air.radio("24:6f:28:00:00:01")
    with pytest.raises(ValueError, match="already"):
        air.radio(bytes.fromhex("246f28000001"))
    with pytest.raises(ValueError, match="group"):
        air.radio(BROADCAST_MAC)
    with pytest.raises(ValueError, match="mac"):
        air.radio(b"\x00")
    with pytest.raises(ValueError, match="loss"):
        Air(loss=1.5)
    with pytest.raises(ValueError, match="rate"):
        Air(rate_mbps=3)
    with pytest.raises(ValueError, match="clock"):
        Air(clock=42)


# -- delivery ----------------------------------------------------------------------------


def test_broadcast_reaches_every_other_radio_unicast_only_its_destination():
    clock = SimClock()
    air = Air(seed=1, clock=clock)
    radios = [air.radio(mac(i)) for i in range(10)]
    sender = radios[0]
    sender.add_peer(BROADCAST_MAC)
    sender.add_peer(mac(4))
    sender.send(BROADCAST_MAC, b"all")
    step(clock, 20)
    sender.send(mac(4), b"four")
    step(clock, 20)
    heard = {r.mac: r.receive() for r in radios}
    assert heard[sender.mac] == []
    for r in radios[1:]:
        expected = [b"all", b"four"] if r.mac == mac(4) else [b"all"]
        assert [f.data for f in heard[r.mac]] == expected
        assert all(f.src == sender.mac for f in heard[r.mac])
        assert heard[r.mac][0].dst == BROADCAST_MAC
    assert heard[mac(4)][1].dst == mac(4)
    assert isinstance(heard[mac(4)][0], AirFrame) and isinstance(heard[mac(4)][0], RadioFrame)
    assert sender.sent() == [(BROADCAST_MAC, True), (mac(4), True)]


def test_unicast_fails_without_a_listener_after_its_mac_retries():
    clock = SimClock()
    air = Air(seed=2, clock=clock, unicast_attempts=4)
    a, b = air.radio(mac(1)), air.radio(mac(2))
    a.add_peer(mac(2))
    a.add_peer(mac(9))  # nobody has this MAC
    b.powered = False
    a.send(mac(2), b"to the off radio")
    step(clock, 30)
    b.powered = True
    b.set_channel(11)
    a.send(mac(2), b"to another channel")
    step(clock, 30)
    a.send(mac(9), b"to nobody")
    step(clock, 30)
    assert a.sent() == [(mac(2), False), (mac(2), False), (mac(9), False)]
    assert b.receive() == []
    assert air.stats["attempts"] == 3 * 4
    b.set_channel(1)
    a.send(mac(2), b"now")
    step(clock, 30)
    assert a.sent() == [(mac(2), True)]
    assert [f.data for f in b.receive()] == [b"now"]


def _loss_run(seed: int, unicast: bool, n: int = 10_000):
    clock = SimClock()
    air = Air(seed=seed, loss=0.2, clock=clock)
    a, b = air.radio(mac(1)), air.radio(mac(2))
    dest = mac(2) if unicast else BROADCAST_MAC
    a.add_peer(dest)
    received = 0
    callbacks = []
    for i in range(n):
        a.send(dest, i.to_bytes(4, "little"))
        step(clock, 3)
        received += len(b.receive())
        callbacks += a.sent()
    step(clock, 50)
    received += len(b.receive())
    callbacks += a.sent()
    return air, received, callbacks


def test_loss_rate_over_10000_packets_is_within_binomial_bounds():
    n, p = 10_000, 0.2
    air, received, callbacks = _loss_run(seed=11, unicast=False, n=n)
    lost = n - received
    sd = math.sqrt(n * p * (1 - p))
    assert abs(lost - n * p) < 4.5 * sd  # 1800..2200
    assert air.stats["lost"] == lost
    assert all(ok for _, ok in callbacks) and len(callbacks) == n  # broadcast: always success

    # unicast with 3 MAC attempts: a packet fails only if all three are lost
    air, received, callbacks = _loss_run(seed=11, unicast=True, n=n)
    q = p**3
    failed = sum(1 for _, ok in callbacks if not ok)
    assert abs(failed - n * q) < 5 * math.sqrt(n * q * (1 - q))  # 80 ± 45
    assert received == n - failed  # success reported exactly when the packet arrived
    assert air.stats["attempts"] > n


def _scenario(seed: int):
    clock = SimClock()
    air = Air(seed=seed, loss=0.3, clock=clock)
    radios = [air.radio(mac(i), at(10.0 * i)) for i in range(4)]
    for r in radios:
        r.add_peer(BROADCAST_MAC)
        for other in radios:
            if other is not r:
                r.add_peer(other.mac)
    log = []
    for k in range(300):
        r = radios[k % 4]
        dest = BROADCAST_MAC if k % 3 == 0 else radios[(k + 1) % 4].mac
        r.send(dest, bytes([k & 0xFF]) * (1 + k % 40))
        step(clock, 2)
        for x in radios:
            log += [(x.mac, f.src, f.data, f.rssi_dbm, f.rx_time_us) for f in x.receive()]
            log += [(x.mac, m, ok, clock.now_us()) for m, ok in x.sent()]
    return log


def test_same_seed_same_outcomes():
    first = _scenario(5)
    assert first == _scenario(5)
    assert first != _scenario(6)
    assert len(first) > 300


def test_latency_and_jitter_distribution():
    clock = SimClock()
    air = Air(seed=3, latency_s=0.005, jitter_s=0.001, clock=clock)
    a, b = air.radio(mac(1)), air.radio(mac(2))
    a.add_peer(BROADCAST_MAC)
    data = bytes(90)  # a TELEMETRY-sized packet
    air_us = airtime_us(frame_length(len(data)))
    assert air_us == 1256  # docs/fleet-protocol.md §4.6
    delays = []
    for _ in range(2000):
        sent_at = clock.now_us()
        a.send(BROADCAST_MAC, data)
        step(clock, 20)
        (frame,) = b.receive()
        delays.append(frame.rx_time_us - sent_at)
    fixed = DIFS_US + air_us
    assert min(delays) >= 4000 + fixed
    assert max(delays) <= 6000 + fixed + CW_MIN * SLOT_US
    # stack latency uniform over ±1 ms plus a backoff uniform over 0..31 slots
    mean = 5000 + fixed + CW_MIN / 2 * SLOT_US
    sd = math.sqrt(2000**2 / 12 + SLOT_US**2 * ((CW_MIN + 1) ** 2 - 1) / 12)
    assert abs(statistics.fmean(delays) - mean) < 5 * sd / math.sqrt(len(delays))
    assert abs(statistics.pstdev(delays) / sd - 1) < 0.08
    quartiles = statistics.quantiles(delays, n=4)
    assert abs(quartiles[1] - mean) < 60
    assert 5 * 1000 < statistics.fmean(delays) < 7 * 1000  # the field's 5–7 ms


def test_a_busy_channel_serializes_frames():
    clock = SimClock()
    air = Air(seed=4, latency_s=0.001, jitter_s=0.0, clock=clock)
    senders = [air.radio(mac(i)) for i in range(3)]
    listener = air.radio(mac(10))
    other_channel = air.radio(mac(20), channel=6)
    listener_6 = air.radio(mac(21), channel=6)
    data = bytes(200)
    air_us = airtime_us(frame_length(len(data)))
    for r in [*senders, other_channel]:
        r.add_peer(BROADCAST_MAC)
        r.send(BROADCAST_MAC, data)  # all at t = 0
    step(clock, 30)
    times = sorted(f.rx_time_us for f in listener.receive())
    assert len(times) == 3
    assert all(t2 - t1 >= air_us + DIFS_US for t1, t2 in itertools.pairwise(times))
    assert times[0] <= 1000 + DIFS_US + CW_MIN * SLOT_US + air_us
    assert air.channel_busy_until(1) == times[-1]
    # channel 6 is another medium: its frame did not wait for channel 1's
    (alone,) = listener_6.receive()
    assert alone.rx_time_us <= 1000 + DIFS_US + CW_MIN * SLOT_US + air_us
    # a unicast occupies the channel for its ACK as well
    senders[0].add_peer(listener.mac)
    start = clock.now_us()
    senders[0].send(listener.mac, data)
    step(clock, 30)
    (frame,) = listener.receive()
    assert air.channel_busy_until(1) == frame.rx_time_us + SIFS_US + ACK_US
    assert frame.rx_time_us > start


def test_rssi_falls_with_distance():
    clock = SimClock()
    air = Air(seed=8, clock=clock)
    assert air.expected_rssi(1.0) == -40.0
    assert air.expected_rssi(0.2) == -40.0  # closer than 1 m counts as 1 m
    assert air.expected_rssi(10.0) == pytest.approx(-65.0)  # exponent 2.5
    distances = [1, 3, 10, 30, 60, 100]
    curve = [air.expected_rssi(d) for d in distances]
    assert all(a > b for a, b in itertools.pairwise(curve))
    tx = air.radio(mac(1), at(0.0))
    tx.add_peer(BROADCAST_MAC)
    rx = {d: air.radio(mac(100 + d), at(float(d))) for d in [*distances, 300]}
    heard = {d: [] for d in rx}
    for _ in range(300):
        tx.send(BROADCAST_MAC, b"beacon")
        step(clock, 10)
        for d, r in rx.items():
            heard[d] += r.receive()
    means = []
    for d in distances:
        frames = heard[d]
        assert len(frames) >= 290  # well above the sensitivity: (nearly) all arrive
        means.append(statistics.fmean(f.rssi_dbm for f in frames))
        assert abs(means[-1] - air.expected_rssi(d)) < 0.5
    assert all(a > b for a, b in itertools.pairwise(means))
    assert len(heard[300]) <= 2  # −102 dBm expected, sensitivity −95 dBm


def test_capture_holds_the_esp_now_frames_with_retries():
    clock = SimClock()
    frames = []
    air = Air(seed=9, clock=clock, capture=lambda t, ch, f: frames.append((t, ch, f)))
    a = air.radio(mac(1))
    a.add_peer(mac(2))  # not on the air: every attempt goes unanswered
    a.add_peer(BROADCAST_MAC)
    a.send(mac(2), b"anyone?")
    a.send(BROADCAST_MAC, b"hello")
    step(clock, 30)
    decoded = [espnow.decode_frame(f, fcs=True) for _, _, f in frames]
    assert [d.destination for d in decoded] == [mac(2)] * 3 + [BROADCAST_MAC]
    assert [d.flags & 0x08 for d in decoded] == [0, 8, 8, 0]  # the Retry bit
    assert [d.sequence_number for d in decoded] == [0, 0, 0, 1]
    assert all(d.source == mac(1) for d in decoded)
    assert [d.body for d in decoded] == [b"anyone?"] * 3 + [b"hello"]
    assert [t for t, _, _ in frames] == sorted(t for t, _, _ in frames)
    assert {ch for _, ch, _ in frames} == {1}


def test_a_callable_clock_and_a_v1_receiver_of_a_long_body():
    now = [0]
    air = Air(seed=1, clock=lambda: now[0])
    v2, v1 = air.radio(mac(1), espnow_version=2), air.radio(mac(2))
    other_v2 = air.radio(mac(3), espnow_version=2)
    v2.add_peer(BROADCAST_MAC)
    v2.send(BROADCAST_MAC, bytes(600))
    now[0] += 30_000
    assert v1.receive() == []  # a v1.0 receiver drops what it cannot hold
    assert v1.stats["rx_too_long"] == 1
    assert [len(f.data) for f in other_v2.receive()] == [600]


# -- across processes --------------------------------------------------------------------


def _pump_until(bridges, condition, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for b in bridges:
            b.pump()
        if condition():
            return True
        time.sleep(0.002)
    return False


def test_udp_air_joins_airs_over_loopback():
    clocks = [SimClock(), SimClock(), SimClock()]
    airs = [Air(seed=i, clock=c, rssi_noise_db=0.0) for i, c in enumerate(clocks)]
    a = airs[0].radio(mac(1), at(0.0))
    b = airs[1].radio(mac(2), at(10.0))
    c = airs[2].radio(mac(3))
    quick = {"hello_interval_s": 0.05, "peer_timeout_s": 0.5}
    hub = UdpAir(airs[0], **quick)
    second = UdpAir(airs[1], peers=[hub.port], **quick)
    third = UdpAir(airs[2], peers=[("127.0.0.1", hub.port)], **quick)
    bridges = [hub, second, third]
    try:
        assert hub.host == "127.0.0.1"
        # the second and the third know only the hub; they find each other through it
        assert _pump_until(
            bridges,
            lambda: (
                all(len(x.remote_radios) == 2 for x in bridges) and third.address in second.peers
            ),
        )
        assert set(second.remote_radios) == {a.mac, c.mac}

        a.add_peer(BROADCAST_MAC)
        a.send(BROADCAST_MAC, b"over udp")
        step(clocks[0], 20)
        got = {b.mac: [], c.mac: []}

        def both_heard():
            for r in (b, c):
                got[r.mac] += r.receive()
            return all(got.values())

        assert _pump_until(bridges, both_heard)
        (fb,) = got[b.mac]
        assert (fb.src, fb.data, fb.dst) == (a.mac, b"over udp", BROADCAST_MAC)
        assert fb.rssi_dbm == -65  # 10 m at exponent 2.5, the positions from the hellos
        assert got[c.mac][0].rssi_dbm == -40  # no position: 1 m

        # unicast back: the sender's air decides, and the ACK follows the delivery
        b.add_peer(a.mac)
        b.send(a.mac, b"ack me")
        step(clocks[1], 20)
        assert b.sent() == [(a.mac, True)]
        rx = []
        assert _pump_until(bridges, lambda: rx.extend(a.receive()) or rx)
        assert [(f.src, f.data, f.dst) for f in rx] == [(b.mac, b"ack me", a.mac)]
        assert c.receive() == []

        # a bridge that goes silent is forgotten, and its radios leave the air
        third.close()
        assert _pump_until(
            [hub, second],
            lambda: (
                c.mac not in second.remote_radios + hub.remote_radios
                and third.address not in second.peers
            ),
        )
        b.add_peer(c.mac)
        b.send(c.mac, b"gone")
        step(clocks[1], 20)
        assert b.sent() == [(c.mac, False)]
    finally:
        for x in bridges:
            x.close()


def test_udp_air_refuses_addresses_off_the_machine():
    air = Air()
    with pytest.raises(ValueError, match="loopback"):
        UdpAir(air, host="0.0.0.0")
    with pytest.raises(ValueError, match="loopback"):
        UdpAir(air, peers=[("10.0.0.1", 5000)])


def test_udp_air_survives_junk_datagrams():
    rng = random.Random(0)
    air = Air()
    radio = air.radio(mac(1))
    junk = [
        b"",
        b"CQAIR1",
        b"CQAIR1X",
        b"CQAIR1D",
        b"CQAIR1D" + mac(1) + b"\x00",
        b"CQAIR1D" + mac(1) + b"\x00" + espnow.encode_frame(BROADCAST_MAC, mac(2), b"x"),  # no FCS
        b"CQAIR1H{",
        b"CQAIR1H[]",
        b"CQAIR1H" + json.dumps({"radios": [{"mac": "ff:ff:ff:ff:ff:ff", "channel": 1}]}).encode(),
        b"CQAIR1H" + json.dumps({"radios": [{"mac": "24:6f:28:00:00:09", "channel": 99}]}).encode(),
        b"CQAIR1H" + json.dumps({"radios": [{"mac": 5, "channel": 1}]}).encode(),
        b"CQAIR1H"
        + json.dumps(
            {"radios": [{"mac": "24:6f:28:00:00:09", "channel": 1, "position": ["a", 1, 2]}]}
        ).encode(),
        b"CQAIR1H" + json.dumps({"radios": [], "peers": [["127.0.0.1"]]}).encode(),
        b"CQAIR1H\xff\xfe",
    ]
    junk += [rng.randbytes(rng.randrange(0, 300)) for _ in range(100)]
    junk += [
        b"CQAIR1" + rng.choice(b"HD").to_bytes(1, "big") + rng.randbytes(40) for _ in range(100)
    ]
    with UdpAir(air) as bridge, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        for datagram in junk:
            sock.sendto(datagram, bridge.address)
        assert _pump_until([bridge], lambda: bridge.stats["bad_datagrams"] == len(junk))
        assert bridge.stats["hellos_received"] == bridge.stats["deliveries_received"] == 0
        assert bridge.remote_radios == []
        assert radio.receive() == []
        # a well-formed delivery still gets through
        frame = espnow.encode_frame(BROADCAST_MAC, mac(2), b"real", fcs=True)
        sock.sendto(
            b"CQAIR1D" + mac(1) + (-60).to_bytes(1, "big", signed=True) + frame, bridge.address
        )
        got = []
        assert _pump_until([bridge], lambda: got.extend(radio.receive()) or got)
        assert [(f.src, f.data, f.rssi_dbm) for f in got] == [(mac(2), b"real", -60)]


ECHO = textwrap.dedent(
    """
    import sys, time
    from sim_bridge.links.air import Air, UdpAir
    air = Air(seed=1, clock=lambda: time.monotonic_ns() // 1000)
    echo = air.radio(bytes.fromhex("246f2899aa01"))
    bridge = UdpAir(air, peers=[int(sys.argv[1])], hello_interval_s=0.05)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        bridge.pump()
        for frame in echo.receive():
            if frame.src not in echo.peers:
                echo.add_peer(frame.src)
            if frame.data == b"bye":
                bridge.close()
                sys.exit(0)
            echo.send(frame.src, frame.data[::-1])
        echo.sent()
        time.sleep(0.001)
    sys.exit(3)
    """
)


def test_udp_air_between_two_processes():
    air = Air(seed=2, clock=lambda: time.monotonic_ns() // 1000)
    me = air.radio(mac(1))
    echo_mac = bytes.fromhex("246f2899aa01")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with UdpAir(air, hello_interval_s=0.05) as bridge:
        proc = subprocess.Popen([sys.executable, "-c", ECHO, str(bridge.port)], env=env)
        try:
            assert _pump_until([bridge], lambda: echo_mac in bridge.remote_radios, 10.0)
            me.add_peer(echo_mac)
            me.send(echo_mac, b"ping")
            replies, callbacks = [], []

            def done():
                replies.extend(me.receive())
                callbacks.extend(me.sent())
                return replies

            assert _pump_until([bridge], done, 5.0)
            assert [(f.src, f.data) for f in replies] == [(echo_mac, b"gnip")]
            assert callbacks == [(echo_mac, True)]
            me.send(echo_mac, b"bye")
            _pump_until([bridge], lambda: me.sent(), 2.0)
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
