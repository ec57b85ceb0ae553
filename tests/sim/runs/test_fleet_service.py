"""The ground station as operators use it, on three byte-level simulated drones: one service
(``groundstation.service``) holds the relay's port; ``corequad-gs send`` and ``status`` run
as their own processes and exit; the drones keep flying; at once a gateway (its own process)
presents them to a pymavlink ground station and the console (Textual's pilot) shows them,
both as the service's clients. Then the service stops and the drones fail safe on their own
schedule.

The fleet SIL runs in real time in a thread (as in test_fleet_sil.py); the simulation's own
clock times what the drones do. Waits are "until it happened, or a generous deadline"."""

import argparse
import asyncio
import json
import subprocess
import sys
import threading
import time

import pytest
from pymavlink import mavutil

from groundstation import console
from groundstation.service import FleetService, format_address
from groundstation.session import Session, SessionOptions
from protocol import fleet as fp
from sim_bridge.runs.fleet import FleetConfig, FleetSil

KEY = fp.generate_key(bytes(range(40, 72)))
ALT_M = 2.0
LINK_TIMEOUT_S = 1.5  # cmd.link_timeout_ms, the drones' failsafe
HELD_S = 3 * LINK_TIMEOUT_S  # watched after `send` exited: three failsafe timeouts
PATIENCE_S = 60.0


def mode(sim, drone_id):
    return fp.MODE_NAMES.get(sim.drones[drone_id - 1].firmware.setpoint.mode)


def z(sim, drone_id):
    return sim.drones[drone_id - 1].plant.position()[2]


def wait_for(predicate, timeout=PATIENCE_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def gs(*argv, address):
    """``corequad-gs ARGV`` as its own process, through the service at ``address``."""
    done = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", *argv, "--service", address],
        capture_output=True,
        text=True,
        timeout=PATIENCE_S,
    )
    return done.returncode, done.stdout, done.stderr


@pytest.fixture
def served_fleet(tmp_path):
    key_file = tmp_path / "fleet.key"
    key_file.write_text(fp.format_key_file(KEY))
    sim = FleetSil(FleetConfig(drones=3, seed=2, serial="tcp-listen://127.0.0.1:0", key=KEY,
                               spin_us=200))  # fmt: skip
    sim_thread = threading.Thread(target=sim.run, daemon=True)
    sim_thread.start()
    options = SessionOptions(port=sim.where, key=str(key_file), log=str(tmp_path / "f.jsonl"))
    session = Session(options, "serve", warn_events=False, telemetry_log_interval=1.0)
    service = FleetService(session.gs, ("127.0.0.1", 0), log=session.log.write)
    service.open()
    stop = threading.Event()
    service_thread = threading.Thread(target=service.run, args=(stop.is_set,), daemon=True)
    service_thread.start()
    yield sim, session, format_address(service.address), stop
    stop.set()
    service_thread.join(10)
    service.close()
    session.close()
    sim.stop()
    sim_thread.join(10)
    sim.close()


def console_sees(address: str) -> dict:
    """The console as a client of the service at ``address``: its table once every drone
    shows HOLD (or after a deadline)."""
    parser = argparse.ArgumentParser()
    console.add_arguments(parser)
    session = console.open_session(parser.parse_args(["--service", address]))
    assert session.remote is not None  # a client, not a second opener of the port
    app = session.app()
    seen: dict = {}

    async def look() -> None:
        async with app.run_test(size=(150, 40)) as pilot:
            deadline = time.monotonic() + PATIENCE_S
            while time.monotonic() < deadline:
                table = app.table_text()
                if len(table) == 3 and all(row["mode"] == "HOLD" for row in table.values()):
                    break
                await pilot.pause(0.05)
            seen.update(app.table_text())
            await pilot.press("ctrl+q")  # no question: the service holds the link

    asyncio.run(look())
    session.close(0)
    return seen


def mavlink_sees(conn, timeout=PATIENCE_S) -> dict:
    """The latest HEARTBEAT custom mode and LOCAL_POSITION_NED z of systems 1, 2, 3."""
    modes, zs = {}, {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (len(modes) == len(zs) == 3):
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is None:
            continue
        if msg.get_type() == "HEARTBEAT":
            modes[msg.get_srcSystem()] = msg.custom_mode
        elif msg.get_type() == "LOCAL_POSITION_NED":
            zs[msg.get_srcSystem()] = msg.z
    return {"modes": modes, "z": zs}


def test_send_exits_the_drones_fly_on_and_fail_safe_only_when_the_service_stops(
    served_fleet, tmp_path
):
    sim, session, address, stop = served_fleet
    fleet = session.fleet
    assert wait_for(lambda: len(fleet.known()) == 3 and all(
        d.health == 0 and (d.gnss_fix or 0) >= 3 for d in fleet.drones.values()))  # fmt: skip

    code, out, err = gs("send", "arm", address=address)
    assert code == 0, err
    code, out, err = gs("send", "takeoff", "--alt", str(ALT_M), address=address)
    assert code == 0, err
    assert out.count("ACCEPTED") == 3 and "warning" not in err
    assert wait_for(lambda: all(mode(sim, i) == "HOLD" for i in (1, 2, 3)))  # at altitude

    # `send` has exited: the drones hold where they are, three failsafe timeouts long; in
    # the meantime a gateway process and the console, both the service's clients
    t0 = sim.clock.now_us()
    modes: set = set()
    sampling = threading.Event()

    def sample() -> None:
        while not sampling.is_set() or sim.clock.now_us() - t0 < HELD_S * 1e6:
            modes.update(mode(sim, i) for i in (1, 2, 3))
            time.sleep(0.02)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    ground = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = ground.port.getsockname()[1]
    gateway = subprocess.Popen(
        [sys.executable, "-m", "groundstation.cli", "gateway", "--service", address,
         "--mavlink", f"udpout:127.0.0.1:{port}", "--tlog", str(tmp_path / "gw.tlog")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        seen = mavlink_sees(ground)
        table = console_sees(address)
        gateway.terminate()  # SIGTERM stops a gateway as Ctrl-C does: exit 0
        out, err = gateway.communicate(timeout=PATIENCE_S)
    finally:
        if gateway.poll() is None:
            gateway.kill()
        ground.close()
    assert gateway.returncode == 0, err
    assert "a client of the corequad-gs service" in out
    assert seen["modes"] == {1: 5, 2: 5, 3: 5}  # HOLD shown as ArduCopter's LOITER
    assert all(z < -0.9 * ALT_M for z in seen["z"].values()), seen
    assert sorted(table) == [1, 2, 3] and {row["mode"] for row in table.values()} == {"HOLD"}
    sampling.set()  # and at least three failsafe timeouts in all
    sampler.join(PATIENCE_S)
    assert modes == {"HOLD"}, modes
    assert all(z(sim, i) < -0.9 * ALT_M for i in (1, 2, 3))

    code, out, err = gs("status", "--json", address=address)
    assert code == 0, err
    table = json.loads(out)
    assert [row["id"] for row in table] == [1, 2, 3]
    assert {row["mode"] for row in table} == {"HOLD"}

    code, out, err = gs("send", "land", "--drone", "2", address=address)
    assert code == 0 and out.startswith("drone 2: ACCEPTED"), (out, err)
    assert wait_for(lambda: z(sim, 2) > -0.1)
    assert mode(sim, 1) == mode(sim, 3) == "HOLD"

    # the service stops: no more heartbeats, the drones fail safe after their timeout
    stop.set()
    assert wait_for(lambda: mode(sim, 1) == "FAILSAFE" and mode(sim, 3) == "FAILSAFE")
    # on schedule, on the simulation's clock: not before 1.5 s without a ground packet
    for i in (1, 3):
        quiet_s = (sim.clock.now_us() - sim.drones[i - 1].firmware.sensors.link_rx_us) / 1e6
        assert quiet_s >= LINK_TIMEOUT_S, (i, quiet_s)
