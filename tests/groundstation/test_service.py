"""corequad-gs serve and its clients, against the fake relay and drones of conftest.py.

The service runs its loop in a thread of the test (as `serve` runs it in its process); the
clients are the real ones: `send`/`status` through `cli.main`, the blocking
ServiceConnection and the asyncio FleetClient. Waits are "until it happened, or a generous
deadline": nothing here depends on how fast the machine is.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest
import serial

from groundstation import cli
from groundstation.client import FleetClient, ServiceConnection, ServiceUnavailable
from groundstation.fleet import NOT_SENT, Fleet
from groundstation.link import GroundStation, RelayLink
from groundstation.log import read_log
from groundstation.service import FleetService, ServiceError, parse_address
from protocol import fleet as fp

PATIENCE_S = 30.0  # a deadline for things that take milliseconds on an idle machine


def load_key(path) -> fp.FleetKey:
    return fp.parse_key_file(path.read_text())


def wait_for(predicate, timeout: float = PATIENCE_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def heartbeats_to(relay, drone_id: int) -> int:
    return sum(
        1
        for _, p in relay.radio_tx
        if p is not None and p.type == fp.HEARTBEAT and p.dst == drone_id
    )


def test_the_link_outlives_a_send_that_exits(
    running_service, tmp_path, key_file, capsys, fake_drone, fake_relay
):
    """The README's trial: `send takeoff` exited and 1.5 s later every drone failed safe.
    Through the service the ground station keeps heart-beating every drone after `send`
    has gone, and `send` never opened the port."""
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    with (
        fake_relay(drones) as relay,
        running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc,
    ):
        assert wait_for(lambda: len(svc.session.fleet.drones) == 2)
        connections = relay.connections
        code = cli.main(["send", "takeoff", "--alt", "3", "--service", svc.text])
        out, err = capsys.readouterr()
        assert code == 0, err
        assert out.splitlines()[0].startswith("drone 1: ACCEPTED")
        assert out.splitlines()[1].startswith("drone 2: ACCEPTED")
        assert "warning" not in err  # no failsafe warning: the service holds the link
        assert [c.command for c in drones[0].executed] == [fp.TAKEOFF]
        assert drones[0].executed[0].params["altitude_mm"] == 3000
        before = {d.id: heartbeats_to(relay, d.id) for d in drones}
        assert wait_for(lambda: all(heartbeats_to(relay, d.id) >= before[d.id] + 3 for d in drones))
        assert relay.connections == connections  # the port stayed the service's


def test_several_clients_at_once_and_a_state_stream(
    running_service, tmp_path, key_file, fake_drone, fake_relay
):
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key), fake_drone(3, key)]
    with (
        fake_relay(drones) as relay,
        running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc,
    ):
        watcher = ServiceConnection(svc.address)
        commander = ServiceConnection(svc.address)
        assert watcher.hello["fleet_id"] == f"0x{key.fleet_id:08x}"
        assert watcher.hello["port"] == relay.url
        watcher.request("subscribe", state_hz=10, events=True)
        result = commander.command("land", 2)
        assert result.ok and [r["drone"] for r in result.results] == [2]
        assert [c.command for c in drones[1].executed] == [fp.LAND]
        assert drones[0].executed == [] and drones[2].executed == []  # land 2 lands only 2
        states, events = [], []
        while len(states) < 3 or not any(e.get("event") == "command_result" for e in events):
            message = watcher._next(PATIENCE_S)
            (states if message["type"] == "state" else events).append(message)
        assert {row["id"] for row in states[-1]["drones"]} == {1, 2, 3}
        assert states[-1]["clients"] == 2 and states[-1]["problems"] == []
        assert any(e.get("event") == "command" for e in events)
        status = commander.status()
        assert status["relay"]["channel"] == 6 and status["link"]["connected"]
        watcher.close()
        commander.close()


def test_the_asyncio_client(running_service, tmp_path, key_file, fake_drone, fake_relay):
    """fleet.arm(all), fleet.takeoff(2, alt=3): awaitable results and a state stream."""
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    for d in drones:
        d.mode = 0  # DISARMED

    async def operator(address):
        async with await FleetClient.connect(address) as fleet:
            refused = await fleet.takeoff(1, alt=2)  # the plain protocol: arm first
            armed = await fleet.arm("all")
            flying = await fleet.takeoff(2, alt=3)
            async for message in fleet.states(hz=20):
                if message["type"] == "state" and message["drones"]:
                    state = message
                    break
            return refused, armed, flying, state

    with (
        fake_relay(drones) as relay,
        running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc,
    ):
        assert wait_for(lambda: len(svc.session.fleet.drones) == 2)
        refused, armed, flying, state = asyncio.run(operator(svc.address))
    assert not refused.ok and refused.results[0]["result"] == "NOT_ARMED"
    assert armed.ok and sorted(armed.by_drone()) == [1, 2]
    assert flying.ok and list(flying.by_drone()) == [2]
    assert drones[1].executed[-1].params["altitude_mm"] == 3000
    assert [c.command for c in drones[0].executed] == [fp.ARM]
    assert {row["id"] for row in state["drones"]} == {1, 2}


def test_takeoff_with_arm_first_arms_the_disarmed_drones(
    running_service, tmp_path, key_file, fake_drone, fake_relay
):
    """What the console and the gateway ask for (QGroundControl's take-off arms first)."""
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key, refuse={fp.ARM: (fp.LOW_BATTERY, 6000)})]
    for d in drones:
        d.mode = 0
    with (
        fake_relay(drones) as relay,
        running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc,
    ):
        assert wait_for(lambda: len(svc.session.fleet.drones) == 2)
        with ServiceConnection(svc.address) as conn:
            result = conn.command("takeoff", "all", arm=True, alt_m=2.5)
    by = result.by_drone()
    assert not result.ok  # drone 2 refused to arm
    assert by[1]["result"] == "ACCEPTED" and "stage" not in by[1]
    assert by[2]["stage"] == "arm" and by[2]["result"] == "LOW_BATTERY"
    assert [c.command for c in drones[0].executed] == [fp.ARM, fp.TAKEOFF]
    assert [c.command for c in drones[1].executed] == []


def test_bad_requests_are_answered_and_the_connection_stays(
    running_service, tmp_path, key_file, fake_relay
):
    with fake_relay([]) as relay, running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc:
        sock = socket.create_connection(svc.address, timeout=PATIENCE_S)
        reader = sock.makefile("rb")
        assert json.loads(reader.readline())["type"] == "hello"
        for line, error in (
            (b"not json\n", "not a JSON line"),
            (b"[1, 2]\n", "a request is a JSON object"),
            (b'{"id": 1, "op": "fly"}\n', "op: expected one of"),
            (b'{"id": 2, "op": "command", "command": "loop"}\n', "unknown command 'loop'"),
            (b'{"id": 3, "op": "command", "command": "goto", "drones": 1}\n', "missing"),
            (b'{"id": 4, "op": "command", "command": "land", "drones": 300}\n', "1..254"),
            (b'{"id": 5, "op": "command", "command": "takeoff", "args": {"alt_m": -1}}\n',
             "above 0 m"),
            (b'{"id": 6, "op": "command", "fleet_command": {"command": 4, "params": {}}}\n',
             "missing"),
            (b'{"id": 7, "op": "command", "fleet_command": {"command": 1, "params": {"a": 1.5}}}\n',
             "params must map names to integers"),
            (b'{"id": 8, "op": "log", "event": "Not A Name"}\n', "event: expected a lower-case"),
            (b'{"id": 8, "op": "log", "event": "x", "fields": {"t": 1}}\n', "without event"),
        ):  # fmt: skip
            sock.sendall(line)
            reply = json.loads(reader.readline())
            assert reply["type"] == "reply" and reply["ok"] is False
            assert error in reply["error"], reply
        sock.sendall(b'{"id": 9, "op": "status"}\n')
        reply = json.loads(reader.readline())
        assert reply["id"] == 9 and reply["ok"] and reply["drones"] == []
        sock.close()


def test_an_address_in_use_and_a_remote_address_are_refused(
    running_service, tmp_path, key_file, fake_relay
):
    with fake_relay([]) as relay, running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc:
        second = FleetService(svc.session.gs, svc.address)
        with pytest.raises(ServiceError, match="in use: is another corequad-gs serve running"):
            second.open()
    with pytest.raises(ValueError, match="not a loopback address"):
        parse_address("0.0.0.0:5781")
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        parse_address("5781")
    assert parse_address("tcp://localhost:5999") == ("127.0.0.1", 5999)


def test_no_service_is_unavailable_and_send_falls_back_with_a_warning(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        nobody = s.getsockname()
    with pytest.raises(ServiceUnavailable, match="no corequad-gs service at"):
        ServiceConnection(nobody)
    key = load_key(key_file)
    drones = [fake_drone(1, key)]
    log = tmp_path / "f.jsonl"
    with fake_relay(drones) as relay:
        argv = ["send", "takeoff", "--port", relay.url, "--key", str(key_file), "--log", str(log)]
        assert cli.main(argv) == 0
        err = capsys.readouterr().err
        assert "no corequad-gs serve running" in err and "--hold S" in err
        assert "fail safe (hold, then land) 1.5 s after it exits" in err
        # --hold keeps heart-beating the drone after the command went out
        mark = len(relay.radio_tx)
        assert cli.main([*argv, "--hold", "2.5"]) == 0
        assert "warning" not in capsys.readouterr().err
        sent = [p for _, p in relay.radio_tx[mark:] if p is not None]
        last_command = max(i for i, p in enumerate(sent) if p.type == fp.COMMAND)
        held = [p for p in sent[last_command:] if p.type == fp.HEARTBEAT and p.dst == 1]
        assert held  # 2.5 s held: at least one 1 Hz heartbeat fell due after the command
        # --service naming nobody is an error, not a fallback
        assert cli.main([*argv, "--service", f"127.0.0.1:{nobody[1]}"]) == 1
        assert "no corequad-gs service at" in capsys.readouterr().err


def test_a_service_holding_another_port_is_not_silently_used(
    running_service, tmp_path, key_file, capsys, fake_relay
):
    with fake_relay([]) as relay, running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc:
        code = cli.main(["status", "--service", svc.text, "--port", "socket://127.0.0.1:1"])
        assert code == 1
        assert f"holds {relay.url}, not socket://127.0.0.1:1" in capsys.readouterr().err


def test_status_through_the_service_names_a_wrong_key_and_exits_1(
    running_service, tmp_path, key_file, capsys, fake_drone, fake_relay
):
    other = fp.FleetKey(bytes(range(7, 39)))
    drones = [fake_drone(1, other), fake_drone(2, fp.FleetKey.insecure())]
    with (
        fake_relay(drones) as relay,
        running_service(relay.url, key_file, tmp_path / "f.jsonl") as svc,
    ):
        assert wait_for(lambda: len(svc.session.fleet.foreign_fleets) == 2)
        code = cli.main(["status", "--service", svc.text])
        captured = capsys.readouterr()
    assert code == 1
    assert "(no drones heard)" in captured.out and "wrong_fleet" in captured.out
    assert f"fleet 0x{other.fleet_id:08x}, not ours" in captured.err
    assert "drones with another key (check --key)" in captured.err
    assert "drones running --insecure" in captured.err
    assert "error: no drones heard on" in captured.err


def test_a_command_while_the_port_is_down_is_not_sent(fake_drone, fake_relay):
    """The console once said "ABORT: no answer (21 attempts)" with the port closed."""
    key = fp.FleetKey(bytes(range(1, 33)))
    opened = []

    def opener(port, **kw):
        if opened:  # the cable stays unplugged after the first loss
            raise serial.SerialException(f"could not open port {port}: No such device")
        opened.append(port)
        return serial.serial_for_url(port, **kw)

    with fake_relay([fake_drone(1, key)]) as relay:
        gs = GroundStation(RelayLink(relay.url, opener=opener), Fleet(key, epoch=5))
        gs.open()
        assert gs.run_until(lambda: 1 in gs.fleet.drones, PATIENCE_S)
        relay.kick()
        assert gs.run_until(lambda: not gs.link.connected, PATIENCE_S)
        handle = gs.command(fp.Command.abort(), "all", timeout=0.5)
        assert gs.run_until(lambda: handle.done, PATIENCE_S)
        gs.close()
    result = handle.results[1]
    assert result.status == NOT_SENT and result.attempts == 0
    assert result.describe() == "not sent (link down)"
    assert not any(p.payload.command == fp.ABORT for _, p in relay.commands())


def test_a_drone_restarted_without_its_epoch_is_reacquired(
    running_service, tmp_path, key_file, fake_drone, fake_relay
):
    """A restarted `sil --fleet` (its drones' NVS is new) once left a running console
    rejecting every packet as too_old. The service re-acquires the drone once its packets
    echo our heartbeat (within a heartbeat period: the fake clock of test_fleet.py times it)
    and says so."""
    key = load_key(key_file)
    drone = fake_drone(1, key, epoch=9)
    log = tmp_path / "f.jsonl"
    with fake_relay([drone]) as relay, running_service(relay.url, key_file, log) as svc:
        fleet = svc.session.fleet
        assert wait_for(lambda: 1 in fleet.drones and fleet.drones[1].epoch == 9)
        drone.window = fp.ReplayWindow(64)  # the restart: new counters, nothing heard yet
        drone.seq = fp.SequenceCounter(1)
        assert wait_for(lambda: fleet.drones[1].epoch == 1)
        with ServiceConnection(svc.address) as conn:
            assert conn.command("ping", 1).ok
    events = [json.loads(line) for line in log.read_text().splitlines()]
    restarts = [e for e in events if e["event"] == "drone_restart"]
    assert len(restarts) == 1 and restarts[0]["old_epoch"] == 9 and restarts[0]["epoch"] == 1


def test_packets_raw_commands_and_client_log_lines(
    running_service, tmp_path, key_file, fake_drone, fake_relay
):
    """What the gateway and the console need as clients (groundstation.remote): every
    accepted TELEMETRY and HEARTBEAT forwarded, a command by its fleet code and integer
    arguments, and their log lines in the service's fleet log."""
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    log_path = tmp_path / "f.jsonl"
    with fake_relay(drones) as relay, running_service(relay.url, key_file, log_path) as svc:
        conn = ServiceConnection(svc.address)
        reply = conn.request("subscribe", state_hz=0, events=False, packets=True)
        assert reply["packets"] is True
        packets = []
        while len({(p["drone"], p["kind"]) for p in packets}) < 4:
            message = conn._next(PATIENCE_S)
            if message["type"] == "packet":
                packets.append(message)
        tlm = next(p for p in packets if p["kind"] == "telemetry" and p["drone"] == 2)
        assert fp.Telemetry(**tlm["fields"]).battery_percent == tlm["fields"]["battery_percent"]
        assert set(tlm["fields"]) == {f[0] for f in fp.Telemetry.FIELDS}
        assert tlm["mac"] == drones[1].mac.hex(":") and tlm["epoch"] is not None
        assert 0 <= tlm["link_quality"] <= 100
        hb = next(p for p in packets if p["kind"] == "heartbeat")
        assert set(hb["fields"]) == {f[0] for f in fp.Heartbeat.FIELDS}
        conn.request("unsubscribe")
        rid = 77
        conn._sock.sendall(
            json.dumps({"id": rid, "op": "command", "drones": [2],
                        "fleet_command": {"command": fp.TAKEOFF,
                                          "params": {"altitude_mm": 2500}}}).encode() + b"\n"
        )  # fmt: skip
        result = conn._wait(rid, ("result",), PATIENCE_S)
        assert result["ok"] and result["command"]["command"] == "TAKEOFF"
        assert drones[1].executed == [fp.Command.takeoff(2500)] and drones[0].executed == []
        conn.request("log", event="gateway_start", fields={"mavlink": ["udpout:127.0.0.1:1"]})
        conn.close()
    line = next(r for r in read_log(log_path) if r["event"] == "gateway_start")
    assert line["client"].startswith("client ") and line["mavlink"] == ["udpout:127.0.0.1:1"]


def test_a_clients_raw_mission_upload_carries_its_waypoints_through_json():
    """The remote ground station (the gateway as a client) sends fleet commands as JSON: a
    MISSION_UPLOAD's waypoints survive the trip, anything but integer triples is refused."""
    from groundstation import remote, service

    upload = fp.Command.mission_upload([(5000, 0, -2000), (-1, 2, -3)], 1500,
                                       fp.MISSION_END_LAND)  # fmt: skip
    raw = json.loads(json.dumps({"command": upload.command, "params": remote._json_params(upload)}))
    assert service._fleet_command(raw) == upload
    for bad in ([[1.5, 0, -2]], [["1", 0, -2]], "x", [[True, 0, 0]]):
        with pytest.raises(ValueError, match="params must map names to integers"):
            params = {"speed_mm_s": 0, "end": 0, "waypoints": bad}
            service._fleet_command({"command": fp.MISSION_UPLOAD, "params": params})
