"""corequad-gs send/status end to end, against the fake relay and fake drones of conftest.py.

The fake relay is a thread serving a TCP socket on 127.0.0.1 (an ephemeral port) that speaks
the serial-link frames (docs/fleet-protocol.md §8): RADIO_TX in → TX_STATUS back, the data
handed to every fake drone whose MAC it is for; the drones decode it with protocol.fleet as a
drone would (verify, addressing, replay window, echo freshness) and answer with an ACK;
RADIO_RX out carries their ACKs, 10 Hz telemetry and 1 Hz heartbeats."""

from __future__ import annotations

import json
import socket
from collections import Counter

import pytest
import serial

from groundstation import cli, session
from groundstation.fleet import Fleet
from groundstation.link import GroundStation, RelayLink
from groundstation.log import FleetLog, read_log
from protocol import fleet as fp
from protocol import serial_link as sl
from protocol.espnow import BROADCAST_MAC


def load_key(path) -> fp.FleetKey:
    return fp.parse_key_file(path.read_text())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_line(text: str) -> str:
    """The one error line (the warning that a take-off without a service will fail safe
    is not an error line; test_service checks it)."""
    lines = [
        line for line in text.strip().splitlines() if "warning: no corequad-gs serve" not in line
    ]
    assert len(lines) == 1, lines
    return lines[0]


# -- send ---------------------------------------------------------------------------------


def test_send_takeoff_to_all_prints_each_drone_and_fails_on_a_refusal(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    drones = [
        fake_drone(1, key),
        fake_drone(2, key),
        fake_drone(3, key, refuse={fp.TAKEOFF: (fp.LOW_BATTERY, 3300)}),
    ]
    log = tmp_path / "fleet.jsonl"
    with fake_relay(drones) as relay:
        code = cli.main([
            "send", "takeoff", "--alt", "3.5", "--drone", "all", "--port", relay.url,
            "--key", str(key_file), "--log", str(log), "--listen", "0.4", "--timeout", "2",
        ])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 1
    lines = out.strip().splitlines()
    assert [line.split(" (")[0] for line in lines] == [
        "drone 1: ACCEPTED",
        "drone 2: ACCEPTED",
        "drone 3: refused: LOW_BATTERY",
    ]
    assert lines[2] == "drone 3: refused: LOW_BATTERY (battery 3300 mV)"
    assert "refused by drone 3" in one_line(err)
    for drone in drones[:2]:
        assert drone.executed == [fp.Command.takeoff(3500)]
    assert drones[2].executed == []
    # TAKEOFF to all: one unicast per drone, each to its own MAC, never a broadcast
    sent = relay.commands()
    assert sent and all(mac == drones[p.dst - 1].mac for mac, p in sent)
    assert sorted(p.dst for _, p in sent) == [1, 2, 3]
    assert all(not d.rejected for d in drones)
    records = read_log(log)
    kinds = Counter(r["event"] for r in records)
    assert kinds["session_start"] == 1 and kinds["session_end"] == 1
    assert kinds["drone_new"] == 3 and kinds["command"] == 1 and kinds["ack"] == 3
    assert kinds["command_sent"] == 3 and kinds["command_result"] == 3 and kinds["telemetry"] > 3
    assert kinds["link_connected"] == 1
    assert records[-1] == {**records[-1], "event": "session_end", "exit": 1}
    refused = next(r for r in records if r["event"] == "command_result" and r["drone"] == 3)
    assert refused["result"] == "LOW_BATTERY" and refused["detail"] == 3300
    assert all(isinstance(r["t"], float) for r in records)
    assert (tmp_path / "fleet.key.epoch").exists()


def test_send_abort_to_all_is_broadcast_first(tmp_path, key_file, capsys, fake_drone, fake_relay):
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    with fake_relay(drones) as relay:
        code = cli.main([
            "send", "abort", "--port", relay.url, "--key", str(key_file),
            "--log", str(tmp_path / "log.jsonl"), "--listen", "0.5",
        ])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    assert [line.split(" (")[0] for line in out.strip().splitlines()] == [
        "drone 1: ACCEPTED",
        "drone 2: ACCEPTED",
    ]
    mac, first = relay.commands()[0]
    assert mac == BROADCAST_MAC and first.dst == fp.BROADCAST_ID and first.echo == 0
    assert first.payload == fp.Command.abort()
    assert all(d.executed[0] == fp.Command.abort() for d in drones)
    assert all(d.commands[0][1].seq == first.seq for d in drones)  # both took the broadcast


def test_send_ping_json_and_a_drone_that_never_answers(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    with fake_relay([fake_drone(2, key)]) as relay:
        base = ["--port", relay.url, "--key", str(key_file), "--log", str(tmp_path / "l.jsonl")]
        assert cli.main(["send", "ping", "--drone", "2", "--json", *base]) == 0
        out, _ = capsys.readouterr()
        summary = json.loads(out)
        assert summary["command"] == "PING" and summary["all"] is False
        (result,) = summary["results"]
        assert result["drone"] == 2 and result["ok"] and result["result"] == "ACCEPTED"
        assert result["attempts"] == 1 and result["rtt_s"] >= 0
        code = cli.main(["send", "ping", "--drone", "2,7", "--timeout", "2", *base])
        out, err = capsys.readouterr()
    assert code == 1
    lines = out.strip().splitlines()
    assert lines[0].startswith("drone 2: ACCEPTED")
    assert lines[1].startswith("drone 7: no answer (") and "attempts)" in lines[1]
    assert "no answer from drone 7" in one_line(err)


def test_send_mission_and_start_carry_the_waypoints_in_millimetres(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    drone = fake_drone(1, key)
    with fake_relay([drone]) as relay:
        base = ["--drone", "1", "--port", relay.url, "--key", str(key_file),
                "--log", str(tmp_path / "l.jsonl")]  # fmt: skip
        mission = ["send", "mission", "--wp", "5,0,-2", "--wp=-1.5,2.25,-3", "--speed", "1.5",
                   "--land", *base]  # fmt: skip
        assert cli.main(mission) == 0
        assert drone.mode == 1  # stored on the ground, not flown
        assert cli.main(["send", "start", *base]) == 1  # NOT_FLYING: take off first
        assert cli.main(["send", "takeoff", *base]) == 0
        assert cli.main(["send", "start", "--from", "2", *base]) == 0
        assert cli.main(["send", "start", *base]) == 0
        assert cli.main(["send", "mission", *base]) == 0  # no --wp: clears
    out, _ = capsys.readouterr()
    assert out.count("drone 1: ACCEPTED") == 5 and out.count("drone 1: refused: NOT_FLYING") == 1
    upload, _takeoff, start_2, resume, clear = drone.executed
    assert upload == fp.Command.mission_upload(
        [(5000, 0, -2000), (-1500, 2250, -3000)], 1500, fp.MISSION_END_LAND
    )
    assert (start_2.first_item, resume.first_item) == (1, fp.MISSION_RESUME)
    assert clear == fp.Command.mission_upload([])
    with pytest.raises(SystemExit):
        cli.main(["send", "mission", "--wp", "1,2", *base])
    assert "expected N,E,D in metres" in capsys.readouterr().err


def test_consecutive_runs_take_new_epochs_and_drones_accept_them(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    drone = fake_drone(1, key)
    log = tmp_path / "l.jsonl"
    with fake_relay([drone]) as relay:
        base = ["--drone", "1", "--port", relay.url, "--key", str(key_file), "--log", str(log)]
        assert cli.main(["send", "arm", *base]) == 0
        assert cli.main(["send", "takeoff", *base]) == 0  # within the same second
    capsys.readouterr()
    assert [c.command for c in drone.executed] == [fp.ARM, fp.TAKEOFF]
    assert drone.executed[1].altitude_mm == round(cli.DEFAULT_TAKEOFF_ALT_M * 1000)
    assert len(drone.ground_epochs) == 2 and not drone.rejected
    state = json.loads((tmp_path / "fleet.key.epoch").read_text())
    assert state["epoch"] == max(drone.ground_epochs)
    starts = [r for r in read_log(log) if r["event"] == "session_start"]
    assert starts[1]["epoch"] > starts[0]["epoch"]


def test_send_to_all_with_no_drones_is_a_failed_job(tmp_path, key_file, capsys, fake_relay):
    with fake_relay([]) as relay:
        code = cli.main([
            "send", "land", "--port", relay.url, "--key", str(key_file), "--listen", "0.2",
            "--log", str(tmp_path / "l.jsonl"),
        ])  # fmt: skip
    assert code == 1
    assert "no drones heard on socket://127.0.0.1:" in one_line(capsys.readouterr().err)


# -- status -------------------------------------------------------------------------------


def test_status_json_and_table(tmp_path, key_file, capsys, fake_drone, fake_relay):
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(4, key)]
    drones[1].mode = 3
    log = tmp_path / "l.jsonl"
    with fake_relay(drones) as relay:
        base = ["--port", relay.url, "--key", str(key_file), "--log", str(log), "--wait", "0.5"]
        assert cli.main(["status", "--json", *base]) == 0
        table = json.loads(capsys.readouterr().out)
        assert cli.main(["status", *base]) == 0
        text = capsys.readouterr().out
    assert [row["id"] for row in table] == [1, 4]
    for row in table:
        for name in ("id", "mode", "altitude_m", "position_ned_m", "battery_v", "gnss_fix",
                     "link_quality", "last_heard_s"):  # fmt: skip
            assert name in row
    one, four = table
    assert one["mode"] == "ARMED" and four["mode"] == "HOLD"
    assert four["altitude_m"] == 2.0 and four["position_ned_m"] == [4.0, -0.5, -2.0]
    assert one["battery_v"] == 11.001 and one["gnss_fix"] == 3
    assert 0 <= one["last_heard_s"] < 0.5 and one["link_quality"] >= 90
    assert one["firmware"] == "1.2.3" and one["mac"] == "24:6f:28:00:00:01"
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["ID", "MODE", "ALT"]
    assert lines[1].split()[:3] == ["1", "ARMED", "0.00"]
    assert lines[2].split()[:4] == ["4", "HOLD", "2.00", "4.00"]
    assert "relay 24:6f:28:aa:00:00, channel 6" in text
    tables = [r for r in read_log(log) if r["event"] == "fleet_table"]
    assert len(tables) == 2 and tables[0]["drones"][0]["id"] == 1


def test_insecure_mode_and_the_default_log_in_the_working_directory(
    tmp_path, monkeypatch, capsys, fake_drone, fake_relay
):
    monkeypatch.chdir(tmp_path)
    with fake_relay([fake_drone(1, fp.FleetKey.insecure())]) as relay:
        assert cli.main(["status", "--port", relay.url, "--wait", "0.3", "--insecure"]) == 0
    out, err = capsys.readouterr()
    assert "--insecure" in one_line(err) and out.splitlines()[1].split()[0] == "1"
    records = read_log(tmp_path / "corequad-fleet.jsonl")
    assert records[0]["event"] == "session_start" and records[0]["insecure"] is True
    assert (tmp_path / session.INSECURE_STATE_FILE).exists()


# -- the link ---------------------------------------------------------------------------------


def test_send_survives_the_relay_dropping_the_connection(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    drone = fake_drone(1, key)
    log = tmp_path / "l.jsonl"
    with fake_relay([drone], drop_on_command=1) as relay:
        code = cli.main([
            "send", "arm", "--drone", "1", "--port", relay.url, "--key", str(key_file),
            "--log", str(log), "--timeout", "3",
        ])  # fmt: skip
        connections = relay.connections
    out, err = capsys.readouterr()
    assert code == 0, err
    assert out.startswith("drone 1: ACCEPTED")
    assert connections == 2 and drone.executed == [fp.Command.arm()]
    assert "lost" in err
    kinds = [r["event"] for r in read_log(log)]
    assert kinds.count("link_connected") == 2 and kinds.count("link_lost") == 1
    assert kinds.index("link_lost") < kinds.index("ack")


def test_ground_station_reconnects_and_keeps_the_fleet(tmp_path, key_file, fake_drone, fake_relay):
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    with fake_relay(drones) as relay:
        fleet = Fleet(key)
        link = RelayLink(relay.url, backoff_min_s=0.05)
        with GroundStation(link, fleet, FleetLog(tmp_path / "l.jsonl")) as gs:
            events = []
            gs.add_listener(events.append)
            gs.open()
            sock = link._serial._socket  # pyserial's socket:// socket
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)  # no Nagle delays
            assert gs.run_until(lambda: len(fleet.drones) == 2, 2.0)
            heard = fleet.drones[1].packets
            relay.kick()
            assert gs.run_until(lambda: link.connects == 2, 3.0)
            assert gs.run_until(lambda: fleet.drones[1].packets > heard + 3, 2.0)
            assert set(fleet.drones) == {1, 2} and fleet.drones[1].reboots == 0
            handle = gs.command(fp.Command.ping(), "all")
            assert gs.run_until(lambda: handle.done, 2.0) and handle.ok
            assert fleet.relay is not None and fleet.relay.channel == 6
        kinds = [e.kind for e in events]
        assert kinds.count("link_lost") == 1 and kinds.count("link_connected") == 2
        assert kinds.count("relay_boot") == 1  # the second connection's BOOT status
        assert relay.connections == 2
    assert link.connected is False


def test_random_bytes_from_the_relay_never_break_the_ground_station(
    tmp_path, key_file, fake_drone, fake_relay
):
    key = load_key(key_file)
    drones = [fake_drone(1, key), fake_drone(2, key)]
    with fake_relay(drones, garbage=True) as relay:
        fleet = Fleet(key)
        link = RelayLink(relay.url)
        log = FleetLog(tmp_path / "l.jsonl")
        with GroundStation(link, fleet, log, telemetry_log_interval=0.5) as gs:
            gs.open()
            gs.run_for(1.0)
            handle = gs.command(fp.Command.ping(), "all")
            assert gs.run_until(lambda: handle.done, 3.0)
            assert handle.ok and handle.targets == [1, 2]
            assert sum(fleet.rejects.values()) >= 5
            assert link.parser.stats.total_dropped_bytes > 100
            assert link.connects == 1
    records = read_log(tmp_path / "l.jsonl")
    assert any(r["event"] == "rejects" for r in records)
    logged = Counter(r["drone"] for r in records if r["event"] == "telemetry")
    assert set(logged) == {1, 2} and max(logged.values()) <= 4  # ~1.2 s at most 2 Hz


class FlakyPort:
    """A port object for RelayLink's opener: reads fail once ``unplugged`` is set."""

    def __init__(self) -> None:
        self.unplugged = False
        self.written = bytearray()
        self.closed = False

    def fileno(self):
        raise OSError("no descriptor")

    def read(self, n):
        if self.unplugged:
            raise serial.SerialException("device reports readiness to read but returned no data")
        return b""

    def write(self, data):
        self.written += data
        return len(data)

    def close(self):
        self.closed = True


def test_relay_link_reconnects_with_backoff():
    clock = [100.0]
    ports: list[FlakyPort] = []
    failures = [0]

    def opener(port, **kw):
        # a device is opened exclusively: a second process would steal its frames
        assert kw == {"baudrate": 115200, "timeout": 0, "write_timeout": 0, "exclusive": True}
        if failures[0] > 0:
            failures[0] -= 1
            raise serial.SerialException(f"could not open port {port}: No such device")
        ports.append(FlakyPort())
        return ports[-1]

    link = RelayLink("/dev/ttyFAKE", baudrate=115200, clock=lambda: clock[0], opener=opener)
    link.open()
    assert link.connected and ports[0].written == b"\x00" + sl.StatusRequest().to_bytes()
    ports[0].unplugged = True
    failures[0] = 6
    assert link.poll() == [] and not link.connected and ports[0].closed
    assert not link.send(sl.StatusRequest()) and link.dropped_frames == 1
    tries = []
    while not link.connected and clock[0] < 120:
        before = failures[0]
        link.poll()
        if failures[0] != before or link.connected:
            tries.append(round(clock[0] - 100.0, 2))
        clock[0] = round(clock[0] + 0.01, 2)
    # 0.1 s after the loss, then doubling to 2 s; the 7th attempt opens it
    assert tries == [0.1, 0.3, 0.7, 1.5, 3.1, 5.1, 7.1]
    assert link.connects == 2 and len(ports) == 2
    assert [e.kind for e in link.drain_events()] == [
        "link_connected", "link_lost", "link_reconnect_failed", "link_connected"
    ]  # fmt: skip
    assert link.send(sl.StatusRequest()) and ports[1].written.endswith(
        sl.StatusRequest().to_bytes()
    )
    link.close()
    assert ports[1].closed and link.poll() == []


def test_relay_link_over_loop_url():
    with RelayLink("loop://") as link:
        link.open()
        frame = sl.RadioTx(handle=7, dest_mac=BROADCAST_MAC, data=b"CQ")
        assert link.send(frame)
        link.wait(0.05)
        frames = link.poll()
        assert frames == [sl.StatusRequest(), frame]  # the relay's input, echoed by loop://
    with pytest.raises(ValueError, match="baudrate"):
        RelayLink("loop://", baudrate=0)


def test_an_unopenable_port_is_one_line_and_exit_1(tmp_path, key_file, capsys):
    port = f"socket://127.0.0.1:{free_port()}"
    code = cli.main(["status", "--port", port, "--key", str(key_file), "--log",
                     str(tmp_path / "l.jsonl")])  # fmt: skip
    assert code == 1
    assert "cannot open" in one_line(capsys.readouterr().err)
    assert read_log(tmp_path / "l.jsonl")[-1]["exit"] == 1


# -- the command line -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["send", "ping", "--port", "loop://"],  # no key
        ["send", "ping", "--insecure", "--key", "x"],
        ["send", "takeoff", "--alt", "-1", "--insecure"],
        ["send", "goto", "1", "2", "--insecure"],
        ["send", "goto", "1", "2", "-3", "--yaw", "270", "--insecure"],
        ["send", "ping", "--drone", "300", "--insecure"],
        ["send", "ping", "--timeout", "0", "--insecure"],
        ["send", "fly", "--insecure"],
        ["status", "--wait", "soon", "--insecure"],
        ["status"],
    ],
)
def test_bad_command_lines_are_one_line_exit_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    assert "error" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "corequad-fleet.jsonl").exists()  # refused before any work


def test_a_damaged_key_file_is_a_failed_job(tmp_path, key_file, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    text = key_file.read_text().splitlines()
    text[-1] = ("0" if text[-1][0] != "0" else "1") + text[-1][1:]
    key_file.write_text("\n".join(text) + "\n")
    code = cli.main(["status", "--port", "loop://", "--key", str(key_file)])
    assert code == 1 and "fleet id" in one_line(capsys.readouterr().err)
    assert cli.main(["status", "--port", "loop://", "--key", str(tmp_path / "none")]) == 1
    assert "cannot read key file" in one_line(capsys.readouterr().err)


def test_options_may_come_before_the_send_command(
    tmp_path, key_file, capsys, fake_drone, fake_relay
):
    key = load_key(key_file)
    drone = fake_drone(5, key)
    with fake_relay([drone]) as relay:
        code = cli.main([
            "send", "--drone", "5", "--port", relay.url, "--key", str(key_file),
            "--log", str(tmp_path / "l.jsonl"), "goto", "3", "-1.5", "-2", "--yaw", "-90",
            "--speed", "1.5",
        ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert drone.executed == [fp.Command.goto(3000, -1500, -2000, -9000, 1500)]


def test_the_table_says_a_failsafe_goes_on_after_its_cause_cleared():
    row = {"id": 4, "mode": "FAILSAFE", "health": [], "position_ned_m": [1.0, 2.0, -1.5]}
    lines = cli.format_table([row, {**row, "id": 5, "health": ["GROUND_LINK_LOST"]}])
    assert lines.splitlines()[1].endswith("FAILSAFE, cause cleared: command it")
    assert lines.splitlines()[2].endswith("GROUND_LINK_LOST")


def test_the_table_shows_a_missions_progress():
    row = {"id": 2, "mode": "MISSION", "health": [], "mission": [0, 3]}
    flying, done = cli.format_table([row, {**row, "id": 3, "mode": "HOLD", "mission": [3, 3]}]
                                    ).splitlines()[1:]  # fmt: skip
    assert flying.split()[:3] == ["2", "MISSION", "1/3"] and done.split()[:2] == ["3", "HOLD"]
