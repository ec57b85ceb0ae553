"""groundstation.mavlink_mission: items to the fleet's MISSION_UPLOAD and back, and the
mission protocol's state machine with its clock given (re-requests, give-up, answers)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from groundstation import mavlink_mission as mm
from groundstation.fleet import ACKED, NO_ANSWER, DroneState
from groundstation.geodesy import geodetic_to_ned, ned_to_geodetic
from protocol import fleet as fp
from protocol import mavlink as mav

HOME = (47.3977419, 8.5455939, 488.0)
WP, LAND = mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_CMD_NAV_LAND
REL = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT
LOCAL = mavlink2.MAV_FRAME_LOCAL_NED
GCS = (255, 190)


def item(seq, command=WP, frame=REL, north=0.0, east=0.0, up=0.0, home=HOME):
    if frame == LOCAL:
        return mm.Item(seq, frame, command, north, east, -up)
    lat, lon, _ = ned_to_geodetic(*home, north, east, 0.0)
    return mm.Item(seq, frame, command, lat, lon, up)


def land_here(seq):
    return mm.Item(seq, REL, LAND, 0.0, 0.0, 0.0)  # latitude and longitude 0: land in place


def home_item():
    return mm.Item(0, mavlink2.MAV_FRAME_GLOBAL, WP, HOME[0], HOME[1], HOME[2])


def test_waypoints_become_the_drones_home_frame_in_millimetres():
    items = [home_item(), item(1, north=10.0, up=2.0), item(2, north=10.0, east=5.0, up=3.0),
             mm.Item(3, mavlink2.MAV_FRAME_GLOBAL, WP, *ned_to_geodetic(*HOME, 0, 5, -4)[:2],
                     HOME[2] + 4.0),  # above mean sea level
             item(4, frame=LOCAL, north=-1.5, east=0.25, up=1.0)]  # fmt: skip
    cmd = mm.mission_command(items, HOME)
    assert cmd.command == fp.MISSION_UPLOAD and cmd.end == fp.MISSION_END_HOLD
    assert cmd.waypoints == (
        (10_000, 0, -2_000), (10_000, 5_000, -3_000), (0, 5_000, -4_000), (-1_500, 250, -1_000)
    )  # fmt: skip


def test_a_final_nav_land_lands_there_or_at_the_last_waypoint():
    here = mm.mission_command([home_item(), item(1, north=4.0, up=2.0),
                               land_here(2)], HOME)  # fmt: skip
    assert (here.end, here.waypoints) == (fp.MISSION_END_LAND, ((4_000, 0, -2_000),))
    there = mm.mission_command([home_item(), item(1, north=4.0, up=2.0),
                                item(2, LAND, north=4.0, east=3.0)], HOME)  # fmt: skip
    assert there.waypoints == ((4_000, 0, -2_000), (4_000, 3_000, -2_000))  # the same height
    assert there.end == fp.MISSION_END_LAND


@pytest.mark.parametrize(
    ("items", "home", "result", "why"),
    [
        ([home_item(), item(1, mavlink2.MAV_CMD_NAV_LOITER_TIME)], HOME,
         mavlink2.MAV_MISSION_UNSUPPORTED, "item 1: NAV_LOITER_TIME not supported"),
        ([home_item(), land_here(1), item(2)], HOME,
         mavlink2.MAV_MISSION_UNSUPPORTED, "NAV_LAND must be the last item"),
        ([home_item(), item(1)], None, mavlink2.MAV_MISSION_DENIED, "no home yet"),
        ([home_item(), item(1, frame=mavlink2.MAV_FRAME_BODY_FRD)], HOME,
         mavlink2.MAV_MISSION_UNSUPPORTED_FRAME, "item 1: frame"),
        ([home_item()] + [item(i, up=2.0) for i in range(1, 18)], HOME,
         mavlink2.MAV_MISSION_NO_SPACE, "17 waypoints: at most 16"),
        ([home_item(), land_here(1)], HOME, mavlink2.MAV_MISSION_INVALID,
         "a mission needs a waypoint"),
        ([home_item(), item(1, LAND, north=3.0)], HOME, mavlink2.MAV_MISSION_INVALID,
         "NAV_LAND at a place needs a waypoint"),
    ],
)  # fmt: skip
def test_what_the_drone_cannot_fly_is_refused_with_its_reason(items, home, result, why):
    with pytest.raises(mm.MissionError, match=why) as info:
        mm.mission_command(items, home)
    assert info.value.result == result


def test_a_stored_mission_downloads_as_the_items_it_came_from():
    items = [home_item(), item(1, north=10.0, up=2.0), item(2, north=-3.0, east=7.5, up=4.0),
             land_here(3)]  # fmt: skip
    cmd = mm.mission_command(items, HOME)
    back = mm.items_for(cmd, HOME)
    assert [b["seq"] for b in back] == [0, 1, 2, 3] and back[3]["command"] == LAND
    assert (back[0]["x"], back[0]["y"], back[0]["z"]) == (
        round(HOME[0] * 1e7), round(HOME[1] * 1e7), HOME[2])  # fmt: skip
    for got, sent in zip(back[1:3], items[1:3], strict=True):
        assert got["frame"] == mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        n0, e0, _ = geodetic_to_ned(HOME, sent.x, sent.y, HOME[2])
        n1, e1, _ = geodetic_to_ned(HOME, got["x"] / 1e7, got["y"] / 1e7, HOME[2])
        assert (n1, e1) == (pytest.approx(n0, abs=0.02), pytest.approx(e0, abs=0.02))
        assert got["z"] == pytest.approx(sent.z, abs=1e-3)
    # without a home: the drone's own frame, LOCAL_NED in metres × 10⁴
    local = mm.items_for(cmd, None)
    assert (local[1]["frame"], local[1]["x"], local[1]["y"], local[1]["z"]) == (
        LOCAL, 100_000, 0, -2.0)  # fmt: skip
    again = mm.Item.from_message(mav.make_message("MISSION_ITEM_INT", target_system=1,
                                                  target_component=1, **local[1]))  # fmt: skip
    assert (again.x, again.y, again.z) == (10.0, 0.0, -2.0)


class FakeHandle:
    def __init__(self) -> None:
        self.results: dict = {}


class FakeResult:
    def __init__(self, status, ok=True, result=fp.ACCEPTED):
        self.status, self.ok, self.result, self.final = status, ok, result, True

    def describe(self) -> str:
        return f"{self.status} {fp.RESULT_NAMES.get(self.result)}"


class Server:
    """A MissionServer with recording callbacks."""

    def __init__(self) -> None:
        self.sent: list = []
        self.commands: list = []
        self.texts: list = []
        self.server = mm.MissionServer(self._send, self._command, self._text)
        self.drone = DroneState(1, 0.0)
        self.drone.heartbeat = fp.Heartbeat(
            mode=3, fw_major=1, fw_minor=0, fw_patch=0, health=0, uptime_ms=0,
            link_rssi_dbm=-50, link_quality=100, home_lat_e7=round(HOME[0] * 1e7),
            home_lon_e7=round(HOME[1] * 1e7), home_alt_mm=round(HOME[2] * 1000),
        )  # fmt: skip

    def _send(self, system, msg, now):
        self.sent.append((now, msg))

    def _command(self, cmd, drone):
        handle = FakeHandle()
        self.commands.append((cmd, handle))
        return handle

    def _text(self, system, text, now):
        self.texts.append(text)

    def got(self, name):
        return [m for _, m in self.sent if m.get_type() == name]

    def handle(self, name, now=0.0, **fields):
        msg = mav.make_message(name, target_system=1, target_component=1, **fields)
        self.server.handle(msg, self.drone, GCS, now)


def wp_fields(seq, north, up):
    lat, lon, _ = ned_to_geodetic(*HOME, north, 0.0, 0.0)
    return dict(seq=seq, frame=mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=WP,
                current=0, autocontinue=1, param1=0, param2=0, param3=0, param4=0,
                x=round(lat * 1e7), y=round(lon * 1e7), z=up)  # fmt: skip


def test_an_upload_asks_item_by_item_re_asks_and_answers_after_the_drone():
    s = Server()
    s.handle("MISSION_COUNT", 0.0, count=3)
    assert [m.seq for m in s.got("MISSION_REQUEST_INT")] == [0]
    s.handle("MISSION_ITEM_INT", 0.1, **wp_fields(0, 0.0, 0.0))
    s.handle("MISSION_ITEM_INT", 0.2, **wp_fields(2, 6.0, 2.0))  # out of order: item 1 again
    assert [m.seq for m in s.got("MISSION_REQUEST_INT")] == [0, 1, 1]
    s.server.step(0.5)  # not yet due
    s.server.step(1.3)  # no item 1 for 1.1 s: asked again
    assert [m.seq for m in s.got("MISSION_REQUEST_INT")] == [0, 1, 1, 1]
    s.handle("MISSION_ITEM_INT", 1.4, **wp_fields(1, 3.0, 2.0))
    s.handle("MISSION_ITEM_INT", 1.5, **wp_fields(2, 6.0, 2.0))
    assert not s.got("MISSION_ACK")  # the drone has not answered yet
    (cmd, handle), = s.commands  # fmt: skip
    # to the millimetre, but for the degE7 quantum of the items (1.1 cm of latitude)
    assert [pytest.approx(wp, abs=12) for wp in cmd.waypoints] == [(3_000, 0, -2_000),
                                                                   (6_000, 0, -2_000)]  # fmt: skip
    handle.results[1] = FakeResult(ACKED)
    s.server.step(1.6)
    assert [m.type for m in s.got("MISSION_ACK")] == [mavlink2.MAV_MISSION_ACCEPTED]
    assert s.server.stored[1] is cmd and s.server.uploaded == 1


def test_an_upload_the_station_stops_feeding_is_cancelled_and_a_refusal_is_an_error():
    s = Server()
    s.handle("MISSION_COUNT", 0.0, count=2)
    for k in range(1, mm.ITEM_RETRIES + 2):
        s.server.step(k * (mm.ITEM_TIMEOUT_S + 0.01))
    assert len(s.got("MISSION_REQUEST_INT")) == 1 + mm.ITEM_RETRIES
    assert [m.type for m in s.got("MISSION_ACK")] == [mavlink2.MAV_MISSION_OPERATION_CANCELLED]
    assert s.texts == ["mission upload: no item 0"] and not s.commands
    s.handle("MISSION_CLEAR_ALL", 10.0)  # clears: an empty MISSION_UPLOAD
    (cmd, handle), = s.commands  # fmt: skip
    assert cmd == fp.Command.mission_upload([])
    handle.results[1] = FakeResult(NO_ANSWER, ok=False)
    s.server.step(10.1)
    assert s.got("MISSION_ACK")[-1].type == mavlink2.MAV_MISSION_ERROR
    assert s.texts[-1].startswith("mission upload: ")
    s.handle("MISSION_COUNT", 11.0, count=fp.MISSION_MAX_ITEMS + 3)
    assert s.got("MISSION_ACK")[-1].type == mavlink2.MAV_MISSION_NO_SPACE
    s.handle("MISSION_COUNT", 11.0, count=2, mission_type=mavlink2.MAV_MISSION_TYPE_FENCE)
    assert s.got("MISSION_ACK")[-1].type == mavlink2.MAV_MISSION_UNSUPPORTED


def test_progress_reports_the_item_flown_to_and_each_item_reached():
    s = Server()
    s.server.progress(s.drone, 0.0)  # no telemetry: no mission
    assert s.got("MISSION_CURRENT")[-1].mission_state == mavlink2.MISSION_STATE_NO_MISSION

    def telemetry(mode, item, count=3):
        s.drone.mode = mode
        s.drone.telemetry = fp.Telemetry(
            mode=mode, gnss_fix=3, satellites=9, battery_percent=80, battery_mv=8000,
            north_mm=0, east_mm=0, down_mm=-2000, vn_mm_s=0, ve_mm_s=0, vd_mm_s=0,
            roll_cdeg=0, pitch_cdeg=0, yaw_cdeg=0, health=0, rssi_dbm=-50, link_quality=100,
            ground_age_ms=0, uptime_ms=0, mission_item=item, mission_count=count,
        )  # fmt: skip
        s.server.progress(s.drone, 0.0)
        return s.got("MISSION_CURRENT")[-1]

    current = telemetry(3, 0)
    assert (current.seq, current.total, current.mission_state) == (
        1, 4, mavlink2.MISSION_STATE_NOT_STARTED)  # fmt: skip
    assert telemetry(8, 0).mission_state == mavlink2.MISSION_STATE_ACTIVE
    assert telemetry(8, 2).seq == 3  # two waypoints passed in one stream period
    assert [m.seq for m in s.got("MISSION_ITEM_REACHED")] == [1, 2]
    assert telemetry(4, 2).mission_state == mavlink2.MISSION_STATE_PAUSED  # a goto
    assert telemetry(8, 3).mission_state == mavlink2.MISSION_STATE_COMPLETE
    assert [m.seq for m in s.got("MISSION_ITEM_REACHED")] == [1, 2]  # not reached in GOTO
