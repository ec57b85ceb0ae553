"""The MAVLink mission protocol of the gateway's systems, over the fleet's MISSION commands.

A ground station uploads a mission to system N (drone N) as to an ArduCopter: MISSION_COUNT,
then the vehicle asks for each item (MISSION_REQUEST_INT, re-asked after
:data:`ITEM_TIMEOUT_S`, given up after :data:`ITEM_RETRIES`) and the station sends it
(MISSION_ITEM_INT, or MISSION_ITEM with degrees); after the last item the gateway sends the
drone one fleet MISSION_UPLOAD and answers MISSION_ACK once the drone has answered
(ACCEPTED; a refusal is MAV_MISSION_ERROR with a STATUSTEXT saying why).

What the items may be (ArduPilot's conventions, where our drones can follow them):

- item 0 is home, as in ArduPilot: its contents are not flown (a download gives the drone's
  home there);
- MAV_CMD_NAV_WAYPOINT in MAV_FRAME_GLOBAL_RELATIVE_ALT[_INT] (altitude above home),
  MAV_FRAME_GLOBAL[_INT] (above mean sea level), or MAV_FRAME_LOCAL_NED (x north, y east,
  z down, metres from home): a waypoint of the drone's home frame
  (:func:`groundstation.geodesy.geodetic_to_ned`); the hold time, acceptance radius and
  yaw (params 1–4) are not carried: the drone passes a waypoint within its own
  ``cmd.waypoint_radius`` and keeps its heading;
- MAV_CMD_NAV_LAND as the last item: the drone lands at the end (the fleet's
  ``MISSION_END_LAND``); with a latitude and longitude it first flies there at the previous
  waypoint's height, with 0/0 it lands at the last waypoint;
- anything else is refused (MAV_MISSION_UNSUPPORTED, and a STATUSTEXT naming the item),
  as are a mission of more than ``protocol.fleet.MISSION_MAX_ITEMS`` waypoints
  (MAV_MISSION_NO_SPACE) and global frames before the drone has a home (MAV_MISSION_DENIED).

MISSION_COUNT 0 and MISSION_CLEAR_ALL clear the drone's mission. A download
(MISSION_REQUEST_LIST) gives back the items of the last mission uploaded through this
gateway and accepted, while the drone still reports a mission of that length; otherwise
(a mission uploaded with ``corequad-gs send mission``, or by another gateway) only the count
0, with a STATUSTEXT: the fleet protocol does not read missions back. Fence and rally
missions (``mission_type`` other than MISSION) are not supported.

Flying it: MAV_CMD_MISSION_START (param1 the first item, 0 or 1 = from the start) and
DO_SET_MODE AUTO (resume where it stopped) become fleet MISSION_START (in
:mod:`groundstation.gateway`); MISSION_SET_CURRENT while the drone flies the mission starts
it from that item. Progress: MISSION_CURRENT with each telemetry stream (``seq`` the item
flown to, ``total`` the items with home, ``mission_state``), and MISSION_ITEM_REACHED when the
drone passes an item.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from groundstation.fleet import ACKED, CommandHandle, DroneState
from groundstation.geodesy import geodetic_to_ned, ned_to_geodetic
from protocol import fleet as fp
from protocol import mavlink as mav

__all__ = [
    "ITEM_RETRIES",
    "ITEM_TIMEOUT_S",
    "MissionError",
    "MissionServer",
    "items_for",
    "mission_command",
]

ITEM_TIMEOUT_S = 1.0  # re-ask an item not received for this long
ITEM_RETRIES = 5  # then give the upload up (MAV_MISSION_OPERATION_CANCELLED)
_MISSION = mavlink2.MAV_MISSION_TYPE_MISSION
_MODE_MISSION = 8  # protocol.fleet.MODE_NAMES
_RELATIVE = frozenset({mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                       mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})  # fmt: skip
_MSL = frozenset({mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT})
_LOCAL = mavlink2.MAV_FRAME_LOCAL_NED
_LOCAL_INT = 1e-4  # MISSION_ITEM_INT x, y in a local frame: metres × 10⁴
_FLOAT_FRAME = {  # the frames of a MISSION_ITEM (degrees) for those of a MISSION_ITEM_INT
    mavlink2.MAV_FRAME_GLOBAL_INT: mavlink2.MAV_FRAME_GLOBAL,
    mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
}


class MissionError(ValueError):
    """A mission the drone cannot fly: ``result`` is the MAV_MISSION_RESULT to answer."""

    def __init__(self, result: int, message: str) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class Item:
    """One mission item as received (latitude/longitude in degrees whatever the message)."""

    seq: int
    frame: int
    command: int
    x: float
    y: float
    z: float

    @classmethod
    def from_message(cls, msg: mav.MAVLinkMessage) -> Item:
        scale = 1.0
        if msg.get_type() == "MISSION_ITEM_INT":  # degrees × 10⁷, or local metres × 10⁴
            scale = _LOCAL_INT if msg.frame == _LOCAL else 1e-7
        return cls(msg.seq, msg.frame, msg.command, msg.x * scale, msg.y * scale, float(msg.z))


def _point(item: Item, home: tuple[float, float, float] | None) -> tuple[float, float, float]:
    """The NED metres of an item's position from home."""
    if item.frame == _LOCAL:
        values = (item.x, item.y, item.z)
        if not all(math.isfinite(v) for v in values):
            raise MissionError(mavlink2.MAV_MISSION_INVALID, f"item {item.seq}: not a number")
        return values
    if item.frame not in _RELATIVE and item.frame not in _MSL:
        raise MissionError(mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
                           f"item {item.seq}: frame {item.frame} not supported")  # fmt: skip
    if home is None:
        raise MissionError(mavlink2.MAV_MISSION_DENIED, "no home yet: global items refused")
    msl = home[2] + item.z if item.frame in _RELATIVE else item.z
    try:
        return geodetic_to_ned(home, item.x, item.y, msl)
    except ValueError:
        raise MissionError(mavlink2.MAV_MISSION_INVALID,
                           f"item {item.seq}: not a position") from None  # fmt: skip


def mission_command(items: list[Item], home: tuple[float, float, float] | None) -> fp.Command:
    """The fleet MISSION_UPLOAD of a received mission (item 0 home; module doc), or
    :class:`MissionError`."""
    points: list[tuple[float, float, float]] = []
    land = False
    for item in items[1:]:
        if land:
            raise MissionError(mavlink2.MAV_MISSION_UNSUPPORTED,
                               f"item {item.seq - 1}: NAV_LAND must be the last item")  # fmt: skip
        if item.command == mavlink2.MAV_CMD_NAV_WAYPOINT:
            points.append(_point(item, home))
        elif item.command == mavlink2.MAV_CMD_NAV_LAND:
            land = True
            if item.x != 0 or item.y != 0:
                if not points:
                    why = "NAV_LAND at a place needs a waypoint before it"
                    raise MissionError(mavlink2.MAV_MISSION_INVALID, why)
                n, e, _ = _point(Item(item.seq, item.frame, item.command, item.x, item.y, 0.0),
                                 home)  # fmt: skip
                points.append((n, e, points[-1][2]))  # there, at the previous height
        else:
            name = mavlink2.enums["MAV_CMD"].get(item.command)
            what = name.name.removeprefix("MAV_CMD_") if name else str(item.command)
            raise MissionError(mavlink2.MAV_MISSION_UNSUPPORTED,
                               f"item {item.seq}: {what} not supported")  # fmt: skip
    if not points and items[1:]:
        raise MissionError(mavlink2.MAV_MISSION_INVALID, "a mission needs a waypoint")
    if len(points) > fp.MISSION_MAX_ITEMS:
        raise MissionError(mavlink2.MAV_MISSION_NO_SPACE,
                           f"{len(points)} waypoints: at most {fp.MISSION_MAX_ITEMS}")  # fmt: skip
    mm = [tuple(round(v * 1000) for v in p) for p in points]
    if not all(-(1 << 31) <= v < (1 << 31) for p in mm for v in p):
        raise MissionError(mavlink2.MAV_MISSION_INVALID, "a waypoint too far from home")
    end = fp.MISSION_END_LAND if land else fp.MISSION_END_HOLD
    return fp.Command.mission_upload(mm, end=end)


def items_for(cmd: fp.Command, home: tuple[float, float, float] | None) -> list[mav.MAVLinkMessage]:
    """The MISSION_ITEM_INTs (without targets) of an uploaded fleet mission: home as item 0,
    each waypoint as NAV_WAYPOINT (global, altitude above home, when the home is known; else
    LOCAL_NED), and a NAV_LAND at 0/0 last if it ends landing."""

    def item(seq: int, command: int, frame: int, x: int, y: int, z: float) -> Any:
        return dict(seq=seq, frame=frame, command=command, current=0, autocontinue=1,
                    param1=0, param2=0, param3=0, param4=0, x=x, y=y, z=z,
                    mission_type=_MISSION)  # fmt: skip

    out = []
    if home is None:
        out.append(item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, _LOCAL, 0, 0, 0.0))
    else:
        out.append(item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, mavlink2.MAV_FRAME_GLOBAL_INT,
                        round(home[0] * 1e7), round(home[1] * 1e7), home[2]))  # fmt: skip
    for seq, (n, e, d) in enumerate(cmd.waypoints, start=1):
        if home is None:  # metres × 10⁴ from mm
            out.append(item(seq, mavlink2.MAV_CMD_NAV_WAYPOINT, _LOCAL, n * 10, e * 10, d / 1000))
            continue
        lat, lon, _ = ned_to_geodetic(*home, n / 1000, e / 1000, d / 1000)
        out.append(item(seq, mavlink2.MAV_CMD_NAV_WAYPOINT,
                        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, round(lat * 1e7),
                        round(lon * 1e7), -d / 1000))  # fmt: skip
    if cmd.end == fp.MISSION_END_LAND:
        frame = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if home is not None else _LOCAL
        out.append(item(len(out), mavlink2.MAV_CMD_NAV_LAND, frame, 0, 0, 0.0))
    return out


@dataclass
class _Upload:
    drone: int
    requester: tuple[int, int]
    count: int
    items: list[Item] = field(default_factory=list)
    asked_at: float = 0.0
    retries: int = 0
    handle: CommandHandle | None = None  # the fleet MISSION_UPLOAD, once sent
    command: fp.Command | None = None


@dataclass
class _Progress:
    item: int | None = None  # the drone's last mission_item
    mode: int | None = None


class MissionServer:
    """The mission protocol of every presented system (module doc).

    ``send(system, msg, now)`` sends a message as that system; ``command(cmd, drone)`` sends
    a fleet command and returns its handle; ``statustext(system, text, now)`` tells a
    problem. :meth:`handle` takes the MISSION_* messages addressed to one system; call
    :meth:`step` every loop (item re-requests, the drones' answers) and :meth:`progress`
    with each telemetry stream of a drone."""

    HANDLED = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                         "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
                         "MISSION_CLEAR_ALL", "MISSION_ACK", "MISSION_SET_CURRENT"})  # fmt: skip

    def __init__(
        self,
        send: Callable[[int, mav.MAVLinkMessage, float], None],
        command: Callable[[fp.Command, int], CommandHandle],
        statustext: Callable[[int, str, float], None],
    ) -> None:
        self._send = send
        self._command = command
        self._statustext = statustext
        self.uploads: dict[int, _Upload] = {}  # drone -> its upload in progress
        self.stored: dict[int, fp.Command] = {}  # drone -> the mission last accepted
        self._progress: dict[int, _Progress] = {}
        self.uploaded = 0  # missions accepted by a drone
        self.refused = 0

    # -- receiving

    def handle(self, msg: mav.MAVLinkMessage, drone: DroneState, src: tuple[int, int],
               now: float) -> None:  # fmt: skip
        name = msg.get_type()
        system = drone.id
        mission_type = getattr(msg, "mission_type", _MISSION)
        if name == "MISSION_ACK":
            return  # the end of a download: nothing to do
        if name == "MISSION_SET_CURRENT":
            self._set_current(msg, drone, now)
            return
        if mission_type != _MISSION:
            self._ack(system, src, mavlink2.MAV_MISSION_UNSUPPORTED, now, mission_type)
            return
        if name == "MISSION_COUNT":
            self._begin(system, src, msg.count, now)
        elif name in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(system, src, msg, drone, now)
        elif name == "MISSION_CLEAR_ALL":
            self._begin(system, src, 0, now)
        elif name == "MISSION_REQUEST_LIST":
            self._send_count(drone, src, now)
        elif name in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._send_item(drone, src, msg.seq, name == "MISSION_REQUEST_INT", now)

    def _begin(self, system: int, src: tuple[int, int], count: int, now: float) -> None:
        self.uploads.pop(system, None)  # a new upload replaces one in progress
        if count > fp.MISSION_MAX_ITEMS + 2:  # home, waypoints, a NAV_LAND
            self._refuse(system, src, mavlink2.MAV_MISSION_NO_SPACE,
                         f"mission of {count} items: at most {fp.MISSION_MAX_ITEMS} waypoints",
                         now)  # fmt: skip
            return
        upload = self.uploads[system] = _Upload(system, src, count)
        if count == 0:
            self._upload(upload, fp.Command.mission_upload([]))
            return
        self._request(upload, now)

    def _item(self, system: int, src: tuple[int, int], msg: Any, drone: DroneState,
              now: float) -> None:  # fmt: skip
        upload = self.uploads.get(system)
        if upload is None or upload.requester != src or upload.handle is not None:
            return  # not asked for: ArduPilot ignores it too
        if msg.seq != len(upload.items):
            self._request(upload, now)  # out of order: ask again for the one expected
            return
        upload.items.append(Item.from_message(msg))
        upload.retries = 0
        if len(upload.items) < upload.count:
            self._request(upload, now)
            return
        try:
            cmd = mission_command(upload.items, drone.home)
        except MissionError as exc:
            del self.uploads[system]
            self._refuse(system, src, exc.result, str(exc), now)
            return
        self._upload(upload, cmd)

    def _upload(self, upload: _Upload, cmd: fp.Command) -> None:
        upload.command = cmd
        upload.handle = self._command(cmd, upload.drone)

    def _request(self, upload: _Upload, now: float) -> None:
        upload.asked_at = now
        msg = mav.make_message("MISSION_REQUEST_INT", target_system=upload.requester[0],
                               target_component=upload.requester[1], seq=len(upload.items),
                               mission_type=_MISSION)  # fmt: skip
        self._send(upload.drone, msg, now)

    def _set_current(self, msg: Any, drone: DroneState, now: float) -> None:
        if drone.mode != _MODE_MISSION or msg.seq < 1:
            self._statustext(drone.id, "MISSION_SET_CURRENT: only while flying the mission "
                             "(AUTO), item 1 or later", now)  # fmt: skip
            return
        self._command(fp.Command.mission_start(min(msg.seq - 1, fp.MISSION_MAX_ITEMS - 1)),
                      drone.id)  # fmt: skip

    # -- downloads

    def _known(self, drone: DroneState) -> fp.Command | None:
        cmd = self.stored.get(drone.id)
        count = 0 if drone.mission is None else drone.mission[1]
        if cmd is None or len(cmd.waypoints) != count:
            return None
        return cmd

    def _send_count(self, drone: DroneState, src: tuple[int, int], now: float) -> None:
        cmd = self._known(drone)
        count = 0 if cmd is None else len(items_for(cmd, drone.home))
        if cmd is None and drone.mission is not None:
            self._statustext(drone.id, "mission not uploaded here: the fleet protocol does "
                             "not read it back", now)  # fmt: skip
        self._send(drone.id, mav.make_message("MISSION_COUNT", target_system=src[0],
                                              target_component=src[1], count=count,
                                              mission_type=_MISSION), now)  # fmt: skip

    def _send_item(self, drone: DroneState, src: tuple[int, int], seq: int, as_int: bool,
                   now: float) -> None:  # fmt: skip
        cmd = self._known(drone)
        items = [] if cmd is None else items_for(cmd, drone.home)
        if not 0 <= seq < len(items):
            self._ack(drone.id, src, mavlink2.MAV_MISSION_INVALID_SEQUENCE, now)
            return
        fields = dict(items[seq], target_system=src[0], target_component=src[1])
        if not as_int:
            scale = _LOCAL_INT if fields["frame"] == _LOCAL else 1e-7
            fields["x"], fields["y"] = fields["x"] * scale, fields["y"] * scale
            if fields["frame"] != _LOCAL:
                fields["frame"] = _FLOAT_FRAME[fields["frame"]]
            self._send(drone.id, mav.make_message("MISSION_ITEM", **fields), now)
            return
        self._send(drone.id, mav.make_message("MISSION_ITEM_INT", **fields), now)

    # -- stepping

    def step(self, now: float) -> None:
        """Re-ask items not received, give up stalled uploads, answer finished ones."""
        for system, upload in list(self.uploads.items()):
            if upload.handle is None:
                if now - upload.asked_at < ITEM_TIMEOUT_S:
                    continue
                if upload.retries >= ITEM_RETRIES:
                    del self.uploads[system]
                    self._refuse(system, upload.requester,
                                 mavlink2.MAV_MISSION_OPERATION_CANCELLED,
                                 f"mission upload: no item {len(upload.items)}", now)  # fmt: skip
                    continue
                upload.retries += 1
                self._request(upload, now)
                continue
            result = upload.handle.results.get(system)
            if result is None or not result.final:
                continue
            del self.uploads[system]
            if result.status == ACKED and result.ok:
                assert upload.command is not None
                self.stored[system] = upload.command
                self.uploaded += 1
                self._ack(system, upload.requester, mavlink2.MAV_MISSION_ACCEPTED, now)
            else:
                self._refuse(system, upload.requester, mavlink2.MAV_MISSION_ERROR,
                             f"mission upload: {result.describe()}", now)  # fmt: skip

    def progress(self, drone: DroneState, now: float) -> None:
        """MISSION_CURRENT for ``drone`` (with its telemetry stream), and
        MISSION_ITEM_REACHED for each waypoint passed since the last call."""
        mission = drone.mission
        seen = self._progress.setdefault(drone.id, _Progress())
        if mission is None:
            seen.item = None
            msg = mav.make_message("MISSION_CURRENT", seq=0, total=0,
                                   mission_state=mavlink2.MISSION_STATE_NO_MISSION)  # fmt: skip
            self._send(drone.id, msg, now)
            return
        item, count = mission
        flying = drone.mode == _MODE_MISSION
        if seen.item is not None and item > seen.item and seen.mode == _MODE_MISSION:
            for passed in range(seen.item, min(item, count)):
                self._send(drone.id, mav.make_message("MISSION_ITEM_REACHED", seq=passed + 1),
                           now)  # fmt: skip
        seen.item, seen.mode = item, drone.mode
        if item >= count:
            state = mavlink2.MISSION_STATE_COMPLETE
        elif flying:
            state = mavlink2.MISSION_STATE_ACTIVE
        elif item == 0:
            state = mavlink2.MISSION_STATE_NOT_STARTED
        else:
            state = mavlink2.MISSION_STATE_PAUSED
        known = self._known(drone)
        total = count + 1  # with home
        if known is not None and known.end == fp.MISSION_END_LAND:
            total += 1  # and its NAV_LAND
        msg = mav.make_message("MISSION_CURRENT", seq=min(item + 1, count), total=total,
                               mission_state=state)  # fmt: skip
        self._send(drone.id, msg, now)

    # -- answering

    def _refuse(self, system: int, src: tuple[int, int], result: int, why: str,
                now: float) -> None:  # fmt: skip
        self.refused += 1
        self._ack(system, src, result, now)
        self._statustext(system, why, now)

    def _ack(self, system: int, src: tuple[int, int], result: int, now: float,
             mission_type: int = _MISSION) -> None:  # fmt: skip
        msg = mav.make_message("MISSION_ACK", target_system=src[0], target_component=src[1],
                               type=result, mission_type=mission_type)  # fmt: skip
        self._send(system, msg, now)
