"""Missions end to end on the real firmware: one simulated drone of the fleet SIL (real time,
in a thread), the gateway with its ground station in another thread, and a pymavlink ground
station that uploads a mission with the MAVLink mission protocol (as MAVProxy's ``wp load``
does), downloads it back, takes off and flies it with MISSION_START; and the fleet protocol's
own MISSION_UPLOAD / MISSION_START from the ground station's command API."""

from __future__ import annotations

import math
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from groundstation.fleet import Fleet
from groundstation.gateway import MavlinkEndpoint, MavlinkGateway
from groundstation.geodesy import ned_to_geodetic
from groundstation.link import GroundStation, RelayLink
from protocol import fleet as fp
from sim_bridge.runs.fleet import FleetConfig, FleetSil

KEY = fp.generate_key(bytes(range(32)))
PATIENCE_S = 60.0  # generous: the machine may be busy (nothing here is timed)
LEGS = [(3.0, 0.0, -2.0), (3.0, 2.0, -2.5)]  # NED metres from home


@pytest.fixture
def flying_fleet():
    sim = FleetSil(FleetConfig(drones=1, seed=3, serial="tcp-listen://127.0.0.1:0", key=KEY,
                               spin_us=200))  # fmt: skip
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    gs = GroundStation(RelayLink(sim.where), Fleet(KEY))
    gs.open()
    yield sim, gs
    gs.close()
    sim.stop()
    thread.join(5)
    sim.close()


def position(sim) -> tuple[float, float, float]:
    return sim.drones[0].plant.position()


def wait(predicate, step, timeout: float = PATIENCE_S) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        step()
        if predicate():
            return True
    return False


def test_a_mission_uploaded_with_the_mavlink_mission_protocol_is_flown(flying_fleet):
    sim, gs = flying_fleet
    endpoint = MavlinkEndpoint("udpin:127.0.0.1:0")
    gateway = MavlinkGateway(gs, [endpoint], tlog=None, rate_hz=5.0)
    gateway.open()
    stop = threading.Event()
    runner = threading.Thread(target=gateway.run, kwargs={"should_stop": stop.is_set},
                              daemon=True)  # fmt: skip
    runner.start()
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{endpoint.address[1]}",
                                      source_system=255, source_component=190)  # fmt: skip
    got: list = []

    def pump() -> None:
        conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None and msg.get_type() != "BAD_DATA":
            got.append(msg)

    def latest(name: str):
        return next((m for m in reversed(got) if m.get_type() == name), None)

    def fresh(name: str, since: int):
        return [m for m in got[since:] if m.get_type() == name]

    try:
        # the drone is ready: a 3D fix and a home
        assert wait(lambda: (d := gs.fleet.drones.get(1)) is not None and d.home is not None
                    and d.health == 0 and latest("HEARTBEAT") is not None, pump)  # fmt: skip
        home = gs.fleet.drones[1].home
        points = [ned_to_geodetic(*home, *leg) for leg in LEGS]
        items = [
            (
                mavlink2.MAV_FRAME_GLOBAL_INT,
                mavlink2.MAV_CMD_NAV_WAYPOINT,
                round(home[0] * 1e7),
                round(home[1] * 1e7),
                home[2],
            )
        ]  # item 0: home
        items += [(mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink2.MAV_CMD_NAV_WAYPOINT,
                   round(lat * 1e7), round(lon * 1e7), -leg[2])
                  for (lat, lon, _), leg in zip(points, LEGS, strict=True)]  # fmt: skip

        # upload: MISSION_COUNT, then each item as the vehicle asks for it
        mark = len(got)
        conn.mav.mission_count_send(1, 1, len(items), mavlink2.MAV_MISSION_TYPE_MISSION)
        asked: list[int] = []
        while True:
            assert wait(lambda: len(fresh("MISSION_REQUEST_INT", mark)) > len(asked)
                        or fresh("MISSION_ACK", mark), pump)  # fmt: skip
            if fresh("MISSION_ACK", mark):
                break
            for request in fresh("MISSION_REQUEST_INT", mark)[len(asked) :]:
                frame, command, x, y, z = items[request.seq]
                conn.mav.mission_item_int_send(
                    1, 1, request.seq, frame, command, 0, 1, 0, 0, 0, 0, x, y, z,
                    mavlink2.MAV_MISSION_TYPE_MISSION,
                )  # fmt: skip
                asked.append(request.seq)
        assert asked == [0, 1, 2]
        assert fresh("MISSION_ACK", mark)[0].type == mavlink2.MAV_MISSION_ACCEPTED
        assert wait(lambda: gs.fleet.drones[1].mission == (0, 2), pump)  # on the drone

        # download: the same waypoints back (to the centimetre: the drone stores mm)
        mark = len(got)
        conn.mav.mission_request_list_send(1, 1, mavlink2.MAV_MISSION_TYPE_MISSION)
        assert wait(lambda: fresh("MISSION_COUNT", mark), pump)
        assert fresh("MISSION_COUNT", mark)[0].count == 3
        for seq in range(3):
            conn.mav.mission_request_int_send(1, 1, seq, mavlink2.MAV_MISSION_TYPE_MISSION)
            assert wait(lambda s=seq: [m for m in fresh("MISSION_ITEM_INT", mark)
                                       if m.seq == s], pump)  # fmt: skip
        back = {m.seq: m for m in fresh("MISSION_ITEM_INT", mark)}
        for seq in (1, 2):
            frame, command, x, y, z = items[seq]
            assert (back[seq].frame, back[seq].command) == (frame, command)
            assert (back[seq].x, back[seq].y) == (pytest.approx(x, abs=1), pytest.approx(y, abs=1))
            assert back[seq].z == pytest.approx(z, abs=1e-3)
        conn.mav.mission_ack_send(1, 1, mavlink2.MAV_MISSION_ACCEPTED)

        # take off, then fly it: MISSION_START, the drone in AUTO, each item reached
        steps = ((mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0]),
                 (mavlink2.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, 2.0]))  # fmt: skip
        for command, params in steps:
            mark = len(got)
            conn.mav.command_long_send(1, 1, command, 0, *params)
            assert wait(lambda c=command, m=mark: [a for a in fresh("COMMAND_ACK", m)
                                                   if a.command == c], pump)  # fmt: skip
            assert fresh("COMMAND_ACK", mark)[-1].result == mavlink2.MAV_RESULT_ACCEPTED
        assert wait(lambda: gs.fleet.drones[1].mode_name == "HOLD", pump)
        mark = len(got)
        conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        assert wait(lambda: [a for a in fresh("COMMAND_ACK", mark)
                             if a.command == mavlink2.MAV_CMD_MISSION_START], pump)  # fmt: skip
        ack = [a for a in fresh("COMMAND_ACK", mark)
               if a.command == mavlink2.MAV_CMD_MISSION_START]  # fmt: skip
        assert ack[0].result == mavlink2.MAV_RESULT_ACCEPTED
        assert wait(lambda: (h := latest("HEARTBEAT")) is not None and h.custom_mode == 3, pump)
        assert wait(lambda: len(fresh("MISSION_ITEM_REACHED", mark)) == 2, pump)
        assert [m.seq for m in fresh("MISSION_ITEM_REACHED", mark)] == [1, 2]
        assert wait(lambda: gs.fleet.drones[1].mode_name == "HOLD", pump)  # ends holding
        current = latest("MISSION_CURRENT")
        assert (current.total, current.mission_state) == (3, mavlink2.MISSION_STATE_COMPLETE)
        n, e, d = position(sim)
        assert math.hypot(n - LEGS[1][0], e - LEGS[1][1]) < 0.5
        assert d == pytest.approx(-2.5, abs=0.4)
    finally:
        stop.set()
        runner.join(10)
        gateway.close()
        conn.close()


def test_the_fleet_protocols_mission_commands_fly_the_real_firmware(flying_fleet):
    sim, gs = flying_fleet

    def command(cmd, timeout=15.0):
        handle = gs.command(cmd, [1])
        assert gs.run_until(lambda: handle.done, timeout), handle.as_dict()
        return handle.results[1]

    assert gs.run_until(lambda: (d := gs.fleet.drones.get(1)) is not None and d.health == 0
                        and (d.gnss_fix or 0) >= 3, PATIENCE_S)  # fmt: skip
    legs = [tuple(round(v * 1000) for v in leg) for leg in LEGS]
    upload = fp.Command.mission_upload(legs, speed_mm_s=1500, end=fp.MISSION_END_LAND)
    assert command(upload).result == fp.ACCEPTED  # stored on the ground
    assert command(fp.Command.mission_start()).result == fp.NOT_ARMED
    assert command(fp.Command.arm()).result == fp.ACCEPTED
    assert command(fp.Command.takeoff(2000)).result == fp.ACCEPTED
    assert gs.run_until(lambda: gs.fleet.drones[1].mode_name == "HOLD", PATIENCE_S)
    assert command(fp.Command.mission_start(5)).result == fp.INVALID_ARGUMENT  # beyond it
    assert command(fp.Command.mission_start()).result == fp.ACCEPTED
    seen: set = set()

    def progress() -> bool:
        drone = gs.fleet.drones[1]
        if drone.mode_name == "MISSION":
            seen.add(drone.mission)
        return drone.mode_name == "LAND"

    assert gs.run_until(progress, PATIENCE_S)  # it lands at the end, as uploaded
    assert {(0, 2), (1, 2)} <= seen
    n, e, _ = position(sim)
    assert math.hypot(n - LEGS[1][0], e - LEGS[1][1]) < 0.5
    assert gs.run_until(lambda: gs.fleet.drones[1].mode_name in ("LANDED", "DISARMED"),
                        PATIENCE_S)  # fmt: skip
