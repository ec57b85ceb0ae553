"""Three simulated drones flown by the ground station over the real serial path: the fleet SIL
runs in real time in a thread (drones, air, ground relay with its USB serial on a local TCP
server), the ground station (``groundstation.link.GroundStation``) connects through pyserial's
``socket://`` as it would to the ground ESP32 on ``/dev/ttyUSB0``."""

import threading
import time

import pytest

from groundstation.fleet import Fleet
from groundstation.link import GroundStation, RelayLink
from groundstation.log import FleetLog, read_log
from protocol import fleet as fp
from protocol.fleet import Command
from sim_bridge.runs.fleet import FleetConfig, FleetSil
from sim_bridge.runs.fleet import shares as fp_shares

KEY = fp.generate_key(bytes(range(32)))
ALT_M = 2.0
LINK_TIMEOUT_S, HOLD_S = 1.5, 3.0  # cmd.link_timeout_ms (default) and a short hold


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    config = FleetConfig(
        drones=3, seed=1, serial="tcp-listen://127.0.0.1:0", key=KEY, spin_us=200,
        overrides={"cmd.link_loss_land_ms": round(HOLD_S * 1000)},
    )  # fmt: skip
    sim = FleetSil(config)
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    log_path = tmp_path_factory.mktemp("gs") / "fleet.jsonl"
    gs = GroundStation(RelayLink(sim.where), Fleet(KEY), FleetLog(log_path))
    gs.open()
    yield sim, gs, log_path
    gs.close()
    sim.stop()
    thread.join(5)
    sim.close()


def z(sim, drone_id):
    return sim.drones[drone_id - 1].plant.position()[2]


def mode(sim, drone_id):
    return fp.MODE_NAMES.get(sim.drones[drone_id - 1].firmware.setpoint.mode)


def command_all(gs, cmd, timeout=8.0, drones="all"):
    handle = gs.command(cmd, drones)
    assert gs.run_until(lambda: handle.done, timeout), handle.as_dict()
    return handle


def fly_up(sim, gs):
    # as an operator does: wait for three drones reporting healthy sensors, then arm
    assert gs.run_until(lambda: len(gs.fleet.known()) == 3
                        and all(d.health == 0 and (d.gnss_fix or 0) >= 3
                                for d in gs.fleet.drones.values()), 10.0)  # fmt: skip
    arm = command_all(gs, Command.arm())
    assert arm.ok, arm.as_dict()
    takeoff = command_all(gs, Command.takeoff(round(ALT_M * 1000)))
    assert takeoff.ok, takeoff.as_dict()
    assert gs.run_until(lambda: all(z(sim, i) < -0.9 * ALT_M for i in (1, 2, 3)), 15.0)


def test_take_off_all_land_one_silence_and_abort_with_packet_loss(fleet):
    sim, gs, log_path = fleet
    fly_up(sim, gs)
    assert [d["id"] for d in gs.fleet.table()] == [1, 2, 3]

    # land 2: only drone 2 comes down
    land = command_all(gs, Command.land(), drones=[2])
    assert land.ok
    assert gs.run_until(lambda: z(sim, 2) > -0.1, 15.0)
    assert z(sim, 1) < -0.9 * ALT_M and z(sim, 3) < -0.9 * ALT_M

    # silence the ground station: drones 1 and 3 hold, then land, at the failsafe timeouts,
    # watched tick by tick in the simulation's own thread and on its clock
    failsafe_at: dict[int, float] = {}  # seconds after the drone's last fresh ground packet
    landed_at: dict[int, float] = {}

    def watched(i, drone):
        tick = drone.tick

        def watching(now_us):
            tick(now_us)
            since = (now_us - drone.firmware.sensors.link_rx_us) / 1e6
            if i not in failsafe_at and mode(sim, i) == "FAILSAFE":
                failsafe_at[i] = since
            if i in failsafe_at and i not in landed_at and z(sim, i) > -0.1:
                landed_at[i] = since

        return watching

    for i in (1, 3):
        sim.drones[i - 1].tick = watched(i, sim.drones[i - 1])
    try:
        deadline = time.monotonic() + LINK_TIMEOUT_S + HOLD_S + 60.0  # a generous give-up
        while len(landed_at) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        for i in (1, 3):
            del sim.drones[i - 1].tick  # the class's own tick again
    assert set(failsafe_at) == {1, 3} and set(landed_at) == {1, 3}
    for i in (1, 3):
        assert LINK_TIMEOUT_S <= failsafe_at[i] < LINK_TIMEOUT_S + 0.1  # the link timeout
        # held for HOLD_S, then the landing from 2 m at cmd.land_rate (0.4 m/s)
        assert landed_at[i] > LINK_TIMEOUT_S + HOLD_S + 3.0

    # back in the air, then abort all with 30 % of the packets lost
    assert gs.run_until(lambda: all(mode(sim, i) in ("DISARMED", "LANDED") for i in (1, 2, 3)), 10)
    fly_up(sim, gs)
    sim.air.loss = 0.3
    before = [z(sim, i) for i in (1, 2, 3)]
    abort = command_all(gs, Command.abort(), timeout=3.0)
    sim.air.loss = 0.0
    for i in (1, 2, 3):
        r = abort.results[i]
        assert r.ok and r.rtt_s is not None, r.as_dict()  # (round trips: bench/fleet.py)
        # whichever attempt got through, the answer is the first one's: executed once
        assert r.result == fp.ACCEPTED, r.as_dict()
    descended = lambda: all(z(sim, i) > b + 0.5 for i, b in zip((1, 2, 3), before, strict=True))  # noqa: E731
    assert gs.run_until(descended, 5.0)
    assert not any(d.crashed for d in sim.drones)

    events = {line["event"] for line in read_log(log_path)}
    assert {"command", "ack"} <= events or {"command_sent", "ack"} <= events


def test_the_fleet_command_lines_meet_over_the_relays_tcp_serial(tmp_path):
    import json
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.cli", "sil", "hover", "--fleet", "2", "--insecure",
         "--serial", f"tcp-listen://127.0.0.1:{port}", "--duration", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    try:
        first = sim.stdout.readline()
        assert first.strip() == f"ground relay serial: socket://127.0.0.1:{port}"
        status = subprocess.run(
            [sys.executable, "-m", "groundstation.cli", "status", "--port",
             f"socket://127.0.0.1:{port}", "--insecure", "--wait", "2", "--json"],
            capture_output=True, text=True, timeout=60, cwd=tmp_path,
        )  # fmt: skip
        assert status.returncode == 0, status.stderr
        table = json.loads(status.stdout)
        assert [d["id"] for d in table] == [1, 2]
        assert all(d["mode"] == "DISARMED" and d["battery_v"] > 7 for d in table)
    finally:
        sim.kill()
        sim.communicate()
    assert (tmp_path / "corequad-fleet.jsonl").exists()  # the status run's fleet log


def test_worker_processes_share_one_air(tmp_path):
    """Issue 13 §4: with workers, drones fly in processes of their own and their radios meet
    this process's over loopback UDP: the ground station hears all of them through the one
    relay, commands one in each process, and the report names each process's share."""
    assert [len(s) for s in fp_shares(5, 2)] == [3, 2] and fp_shares(5, 2)[1] == [4, 5]
    config = FleetConfig(drones=4, seed=3, serial="tcp-listen://127.0.0.1:0", key=KEY,
                         spin_us=200, workers=2)  # fmt: skip
    sim = FleetSil(config)
    assert [d.id for d in sim.drones] == [1, 2] and [w.ids for w in sim.workers] == [[3, 4]]
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    gs = GroundStation(RelayLink(sim.where), Fleet(KEY), FleetLog(tmp_path / "fleet.jsonl"))
    try:
        gs.open()
        assert gs.run_until(lambda: gs.fleet.known() == [1, 2, 3, 4], 30.0), gs.fleet.known()
        drones = gs.fleet.drones

        def ready(d) -> bool:
            return drones[d].health == 0 and (drones[d].gnss_fix or 0) >= 3 and drones[d].home

        assert gs.run_until(lambda: all(ready(d) for d in drones), 30.0)
        handle = command_all(gs, Command.arm(), timeout=30.0, drones=[2, 4])
        assert handle.ok, handle.as_dict()
        assert gs.run_until(
            lambda: all(gs.fleet.drones[d].mode_name == "ARMED" for d in (2, 4)), 30.0
        )
        assert gs.fleet.drones[1].mode_name == gs.fleet.drones[3].mode_name == "DISARMED"
        offsets = {row["id"]: row["home_offset_ned_m"] for row in gs.fleet.table()}
    finally:
        gs.close()
        sim.stop()
        thread.join(10)
        sim.close()
    # one world across the processes: drone 4's home 3 spacings east of drone 1's
    assert offsets[1] == [0.0, 0.0, 0.0]
    assert offsets[4][1] == pytest.approx(3 * config.spacing_m, abs=1.0)
    lines = sim.report_lines()
    assert lines[0].startswith("drones 1–2: stopped after ")
    assert lines[1].startswith("drones 3–4: stopped after ")
    snap = sim.snapshot()
    assert [d["id"] for d in snap] == [1, 2, 3, 4]
    assert [d["fc_armed"] for d in snap] == [False, True, False, True]


def test_workers_need_real_time_and_a_drone_each():
    with pytest.raises(ValueError, match="need realtime"):
        FleetSil(FleetConfig(drones=4, workers=2, realtime=False, serial="loop://"))
    with pytest.raises(ValueError, match="3 workers for 2 drones"):
        FleetSil(FleetConfig(drones=2, workers=3, serial="loop://"))
