"""The drone's end of the fleet link: fleet packets over the HAL's ESP-NOW radio.

``docs/fleet-protocol.md`` is the specification (packets §4, the receiving pipeline §5,
security §6, this endpoint's behaviour §7.1); ``protocol.fleet`` holds the codec and the
stateless checks. :class:`RadioEndpoint` is the state around them:

- **Start** (``__init__``): the fleet key from NVS (``fleet.key``, 32 bytes). Without one the
  endpoint refuses to start, unless ``fleet.insecure`` is set: then it uses the published
  key ``fleet.INSECURE_KEY`` (its own fleet id, so a provisioned fleet rejects it). A key in
  NVS always wins over ``fleet.insecure``, which only permits starting *without* a key; the
  insecure key stored in NVS is refused unless ``fleet.insecure`` is set, so a setting can
  never silently downgrade a provisioned drone. Then the boot epoch (``fleet.epoch``, u32
  little-endian, absent = 0) is incremented and committed (§6.3) — before anything is
  sent, as nothing is sent before the first :meth:`RadioEndpoint.update` — and the
  broadcast peer is added.
- **Receive** (every :meth:`RadioEndpoint.update`): each frame goes through ``verify`` →
  ``check_addressing`` → the replay window (64, ground station only) → ``check_echo``. Every
  rejection is counted under its ``fleet.REJECT_REASONS`` name in :attr:`stats`; nothing a
  frame holds can raise. An authentic, new ground packet sets the ground station's MAC
  (replies go there; it becomes an ESP-NOW peer) and the RSSI; if its echo is also fresh it
  is ground-link evidence (§6.4): ``fw.sensors.link_rx_us`` = the time of the last one,
  which drives the commander's LINK_LOSS failsafe. A COMMAND outside
  ``fleet.FRESH_ECHO_EXEMPT`` with an echo that is not fresh is refused STALE_COMMAND (its
  reason counted too); any other goes to the commander. Every authentic, new command gets
  exactly one ACK. A command is executed once: its identity is the ``seq`` of its first
  attempt (``original_seq`` of a retransmission, else its own ``seq``), and the answers of
  the last ``ANSWERED_MEMORY`` commands are kept, so a retransmission of one of them (its
  first attempt arrived, the ACK was lost) is not executed again but answered with the
  first answer (counted ``STAT_REPEATED``). A STALE_COMMAND refusal is not kept: nothing
  was executed, and the retransmission with a fresh echo is.
- **Send**: TELEMETRY at ``fleet.telemetry_hz`` and HEARTBEAT at ``fleet.heartbeat_hz``,
  unicast to the ground station's MAC once it is known, broadcast before (so the ground
  station can discover the drone); echo = the highest ground-station ``seq`` accepted.
  Send errors (``RadioError``) are counted, never raised: the next period sends again.

Commands → commander (``firmware_ref.commander``; the ACK result is ``FLEET_RESULT`` of the
answer and the detail ``Commander.detail``):

| fleet command                          | commander call                                     |
|----------------------------------------|----------------------------------------------------|
| TAKEOFF ``altitude_mm``                | ``takeoff(altitude_mm / 1000)``                    |
| LAND, ABORT, ARM, DISARM               | ``land()``, ``abort()``, ``arm()``, ``disarm()``   |
| GOTO ``north_mm, east_mm, down_mm,``   | ``goto(north_mm / 1000, east_mm / 1000,``          |
| ``yaw_cdeg, speed_mm_s``               | ``down_mm / 1000, yaw, speed)``: yaw None for      |
|                                        | YAW_KEEP, else yaw_cdeg·π/18000 rad; speed None    |
|                                        | for 0, else speed_mm_s / 1000                      |
| MISSION_UPLOAD ``speed_mm_s, end,``    | ``upload_mission([(n/1000, e/1000, d/1000), …],``  |
| ``waypoints``                          | ``speed, end == MISSION_END_LAND)``: speed as GOTO  |
| MISSION_START ``first_item``           | ``start_uploaded(first_item)``                     |
| PING                                   | none: ACCEPTED                                     |
| any other code                         | none: UNSUPPORTED                                  |

The commander takes SI floats at its command boundary (it converts them to Q16 once); every
other value here is an integer: telemetry from the Q16 state with ``firmware_ref.fixed``
(mm and mm/s rounded half up, centidegrees truncated), every field saturated to its range.

Telemetry sources (``fw`` is the ``firmware_ref.firmware.Firmware``):

| field                     | from                                                      |
|---------------------------|-----------------------------------------------------------|
| mode                      | ``fw.commander.mode`` (current: includes this update's commands) |
| gnss_fix, satellites      | the NEO-M8 driver's last fix (fix 0 while the driver is not |
|                           | usable); without drivers: 3 if ``sensors.gnss_ok`` else 0,  |
|                           | and 0 satellites                                          |
| battery_percent           | ``firmware_ref.battery.pack_percent`` of battery_mv over  |
|                           | ``batt.cells`` cells (the Li-Po resting curve); 255 with  |
|                           | no reading, no sensor or ``batt.source`` 0                |
| battery_mv                | ``fw.sensors.battery_v``                                  |
| north/east/down_mm, v*_mm_s | ``fw.state`` pos_n/e/d, vel_n/e/d                        |
| roll/pitch/yaw_cdeg       | ``fw.attitude`` roll, pitch, yaw (wrapped to ±180°)        |
| health                    | ``fw.state.health | fw.commander.faults``                 |
| rssi_dbm, link_quality    | :attr:`last_rssi`, :attr:`link_quality`                   |
| ground_age_ms             | now − :attr:`link_rx_us` (65535 if none yet)              |
| uptime_ms                 | ``now_us // 1000`` (wraps at 2³²)                          |
| mission_item, mission_count | ``fw.commander.mission_progress``, ``mission_count``     |
| p/q/r_mrad_s              | ``fw.sensors`` p, q, r (the gyro's body rates; saturated)  |

Link quality: the share of the ground station's 1 Hz HEARTBEATs (§4.5, §7.2) received over
the last 5 s — the ones unicast to this drone once the ground station has addressed it,
the broadcast ones before — with the expectation counted from the first one heard (so it
starts at 100 %, not 20 %); 255 until the first.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from typing import Any

from firmware_ref import fixed as fx
from firmware_ref.battery import pack_percent
from firmware_ref.commander import FLEET_RESULT, LINK_NEVER
from firmware_ref.hal import Nvs, Radio, RadioError
from firmware_ref.params import Params
from firmware_ref.units import cdeg_to_q16, mm_to_q16
from protocol import fleet
from protocol.espnow import BROADCAST_MAC

__all__ = [
    "ANSWERED_MEMORY",
    "EPOCH_NVS_KEY",
    "FIRMWARE_VERSION",
    "GROUND_HEARTBEAT_HZ",
    "KEY_NVS_KEY",
    "LINK_QUALITY_WINDOW_US",
    "REPLAY_WINDOW",
    "STAT_ACCEPTED",
    "STAT_ACK_SENT",
    "STAT_BAD_FRAME",
    "STAT_COMMANDS",
    "STAT_FRESH",
    "STAT_HEARTBEAT_SENT",
    "STAT_IGNORED",
    "STAT_PEER_ERROR",
    "STAT_REPEATED",
    "STAT_TELEMETRY_SENT",
    "STAT_TX_ERROR",
    "STAT_TX_FAIL",
    "STAT_TX_OK",
    "STAT_UNFRESH",
    "RadioEndpoint",
]

KEY_NVS_KEY = "fleet.key"  # 32 bytes: the fleet key (docs/fleet-protocol.md §6.1)
EPOCH_NVS_KEY = "fleet.epoch"  # u32 little-endian: the last boot epoch (§6.3)
FIRMWARE_VERSION = (0, 1, 0)  # HEARTBEAT fw_major/minor/patch (the project's version)
GROUND_HEARTBEAT_HZ = 1  # the ground station's HEARTBEAT rate (§4.5, §7.2)
LINK_QUALITY_WINDOW_US = 5_000_000  # TELEMETRY/HEARTBEAT link_quality: "over the last 5 s"
REPLAY_WINDOW = 64  # fleet.ReplayWindow size (§6.3)
# Commands whose answers are kept for their retransmissions: the ground station retries one
# command for seconds (§7.2), a few at a time (one per command in flight), so 16 is plenty
ANSWERED_MEMORY = 16

_GS = fleet.GROUND_STATION_ID
_U32 = 0xFFFFFFFF
_RING = 8  # heartbeat arrival times kept per stream: > 5 s of a 1 Hz stream
_EXPECTED = LINK_QUALITY_WINDOW_US // 1_000_000 * GROUND_HEARTBEAT_HZ  # 5 heartbeats
_HB_PERIOD_US = 1_000_000 // GROUND_HEARTBEAT_HZ
_EXIST = "ESP_ERR_ESPNOW_EXIST"
_UNKNOWN_RSSI = -128
_UNKNOWN_QUALITY = 255

# RadioEndpoint.stats keys besides fleet.REJECT_REASONS (those count rejections, and for
# commands the freshness refusals answered STALE_COMMAND). Each received frame counts once
# under STAT_BAD_FRAME, a rejection reason or STAT_ACCEPTED (an accepted command refused
# for its echo counts its freshness reason as well).
STAT_ACCEPTED = "accepted"  # authentic, addressed to us, new: every packet past the window
STAT_FRESH = "fresh"  # of those, the ones with a fresh echo (ground-link evidence, §6.4)
STAT_UNFRESH = "unfresh"  # of those, the ones without (not link evidence; not a rejection)
STAT_IGNORED = "ignored"  # authentic ground packets a drone does not act on (ACK, TELEMETRY)
STAT_BAD_FRAME = "bad_frame"  # a HAL frame whose source MAC is not a 6-byte unicast MAC
STAT_COMMANDS = "commands"  # commands answered (= ACKs made)
STAT_REPEATED = "repeated"  # of those, retransmissions answered from memory, not executed
STAT_TELEMETRY_SENT = "telemetry_sent"
STAT_HEARTBEAT_SENT = "heartbeat_sent"
STAT_ACK_SENT = "ack_sent"
STAT_TX_OK = "tx_ok"  # send callbacks: ESP_NOW_SEND_SUCCESS
STAT_TX_FAIL = "tx_fail"  # send callbacks: ESP_NOW_SEND_FAIL
STAT_TX_ERROR = "tx_error"  # esp_now_send raised (the packet did not leave)
STAT_PEER_ERROR = "peer_error"  # esp_now_add_peer failed (sent by broadcast meanwhile)


def _clamp(x: int, lo: int, hi: int) -> int:
    return lo if x < lo else hi if x > hi else x


def _milli(q16: int) -> int:
    """A Q16 value in thousandths (m → mm, m/s → mm/s, V → mV), rounded half up."""
    return fx.mul(q16, 1000)


def _cdeg(rad_q16: int) -> int:
    """A Q16 angle in centidegrees, wrapped to [−180°, 180°), truncated toward zero."""
    return fx.muldiv(fx.wrap_pi(rad_q16), 18000, fx.PI)


def _is_unicast_mac(mac: Any) -> bool:
    return isinstance(mac, (bytes, bytearray)) and len(mac) == 6 and not mac[0] & 1


class RadioEndpoint:
    """The fleet link of one drone over ``radio`` (see the module doc).

    ``nvs`` holds the fleet key and the boot epoch; ``params`` gives ``fleet.drone_id``,
    ``fleet.insecure``, ``fleet.telemetry_hz`` and ``fleet.heartbeat_hz``. Raises
    ``ValueError`` when there is no usable key (or the stored epoch is damaged or spent);
    a failing ``nvs.set`` propagates (an uncommitted epoch must not transmit).

    Public state: ``drone_id``, ``key`` (``fleet.FleetKey``), ``insecure``, ``epoch``,
    ``sequence`` (``fleet.SequenceCounter``), ``window`` (``fleet.ReplayWindow``),
    ``stats`` (a ``Counter``: ``accepted``, ``fresh``, every reject reason, sends, errors),
    ``ground_mac`` (bytes or None), ``last_rssi`` (dBm, −128 = none), ``link_rx_us``
    (last fresh ground packet, ``LINK_NEVER`` before), ``link_quality`` (0–100, 255).
    """

    def __init__(self, radio: Radio, nvs: Nvs, params: Params) -> None:
        self._radio = radio
        self._nvs = nvs
        self.drone_id: int = int(params["fleet.drone_id"])
        self.key = self._load_key(nvs, bool(params["fleet.insecure"]))
        self.insecure = self.key.is_insecure
        self.epoch = self._next_epoch()
        self.sequence = fleet.SequenceCounter(self.epoch)
        self.window = fleet.ReplayWindow(REPLAY_WINDOW)
        # command identity -> (code and arguments, ACK result, detail) of the first answer
        self._answered: dict[int, tuple[bytes, int, int]] = {}
        self.stats: Counter[str] = Counter({reason: 0 for reason in fleet.REJECT_REASONS})
        self.ground_mac: bytes | None = None
        self._ground_peer: bytes | None = None  # ground_mac once it is an ESP-NOW peer
        self.last_rssi = _UNKNOWN_RSSI
        self.link_rx_us = LINK_NEVER
        self._now = 0
        self._tlm_period = 1_000_000 // int(params["fleet.telemetry_hz"])
        self._cells = int(params["batt.cells"]) if int(params["batt.source"]) else 0
        self._hb_period = 1_000_000 // int(params["fleet.heartbeat_hz"])
        self._next_tlm: int | None = None  # the first update sends both
        self._next_hb: int | None = None
        # Ground heartbeat arrival rings: [unicast, broadcast], and the first arrival of each.
        self._hb_ring = [[LINK_NEVER] * _RING, [LINK_NEVER] * _RING]
        self._hb_i = [0, 0]
        self._hb_first: list[int | None] = [None, None]
        self._broadcast_peer = self._add_peer(BROADCAST_MAC)

    # -- start -------------------------------------------------------------------------------

    @staticmethod
    def _load_key(nvs: Nvs, insecure: bool) -> fleet.FleetKey:
        stored = nvs.get(KEY_NVS_KEY)
        if stored is None:
            if not insecure:
                raise ValueError(
                    f"NVS {KEY_NVS_KEY}: no fleet key provisioned (set fleet.insecure to fly "
                    "with the published insecure key)"
                )
            return fleet.FleetKey.insecure()
        if not isinstance(stored, (bytes, bytearray)) or len(stored) != fleet.FLEET_KEY_LEN:
            size = len(stored) if isinstance(stored, (bytes, bytearray)) else type(stored)
            raise ValueError(
                f"NVS {KEY_NVS_KEY}: a fleet key is {fleet.FLEET_KEY_LEN} bytes, got {size}"
            )
        key = fleet.FleetKey(bytes(stored))
        if key.is_insecure and not insecure:
            raise ValueError(
                f"NVS {KEY_NVS_KEY}: holds the published insecure key; set fleet.insecure "
                "or provision a real key"
            )
        return key

    def _next_epoch(self) -> int:
        """Increment and commit the boot epoch (§6.3); the caller transmits only after."""
        stored = self._nvs.get(EPOCH_NVS_KEY)
        if stored is None:
            last = 0
        elif isinstance(stored, (bytes, bytearray)) and len(stored) == 4:
            last = int.from_bytes(stored, "little")
        else:
            raise ValueError(f"NVS {EPOCH_NVS_KEY}: expected 4 bytes (u32), got {stored!r}")
        if last >= _U32:
            raise ValueError(f"NVS {EPOCH_NVS_KEY}: epoch {last} is spent; re-provision")
        epoch = last + 1
        self._nvs.set(EPOCH_NVS_KEY, epoch.to_bytes(4, "little"))
        return epoch

    def _add_peer(self, mac: bytes) -> bool:
        try:
            self._radio.add_peer(mac)
        except RadioError as exc:
            if exc.code != _EXIST:
                self.stats[STAT_PEER_ERROR] += 1
                return False
        return True

    # -- the tick ------------------------------------------------------------------------------

    @property
    def link_quality(self) -> int:
        """% of the ground station's expected heartbeats heard over the last 5 s (255:
        none heard yet), as of the last update."""
        stream = 0 if self._hb_first[0] is not None else 1
        first = self._hb_first[stream]
        if first is None:
            return _UNKNOWN_QUALITY
        now = self._now
        since = now - LINK_QUALITY_WINDOW_US
        heard = 0
        for t in self._hb_ring[stream]:
            if since < t <= now:
                heard += 1
        expected = (now - first) // _HB_PERIOD_US + 1
        if expected > _EXPECTED:
            expected = _EXPECTED
        return _clamp(heard * 100 // expected, 0, 100)

    def update(self, now_us: int, fw: Any) -> None:
        """Process every received frame, then send TELEMETRY/HEARTBEAT when due.

        ``fw`` is the ``firmware_ref.firmware.Firmware``: commands go to ``fw.commander``,
        telemetry comes from ``fw.state``/``fw.attitude``/``fw.sensors``, and
        ``fw.sensors.link_rx_us`` is set to :attr:`link_rx_us`. Never raises for anything a
        received frame holds.
        """
        self._now = now_us
        radio = self._radio
        frames = radio.receive()
        if frames:  # polled every tick: mostly nothing
            for frame in frames:
                self._receive(frame, now_us, fw)
        callbacks = radio.sent()
        if callbacks:
            for _mac, ok in callbacks:
                self.stats[STAT_TX_OK if ok else STAT_TX_FAIL] += 1
        fw.sensors.link_rx_us = self.link_rx_us
        next_hb = self._next_hb
        if next_hb is None or now_us >= next_hb:
            self._next_hb = self._next_due(next_hb, self._hb_period, now_us)
            self._send(self._heartbeat(now_us, fw))
            self.stats[STAT_HEARTBEAT_SENT] += 1
        next_tlm = self._next_tlm
        if next_tlm is None or now_us >= next_tlm:
            self._next_tlm = self._next_due(next_tlm, self._tlm_period, now_us)
            self._send(self._telemetry(now_us, fw))
            self.stats[STAT_TELEMETRY_SENT] += 1

    @staticmethod
    def _next_due(due: int | None, period: int, now: int) -> int:
        # On schedule while updates keep up; after a gap, resume from now (no burst).
        nxt = now + period if due is None else due + period
        return nxt if nxt > now else now + period

    # -- receiving -----------------------------------------------------------------------------

    def _receive(self, frame: Any, now: int, fw: Any) -> None:
        src_mac = frame.src
        if not _is_unicast_mac(src_mac):
            self.stats[STAT_BAD_FRAME] += 1
            return
        verdict = fleet.verify(frame.data, self.key)
        if not verdict.ok:
            self.stats[verdict.reason] += 1
            return
        p = verdict.packet
        reason = fleet.check_addressing(p, self.drone_id)
        if reason is None:
            reason = self.window.accept(p.src, p.seq)
        if reason is not None:
            self.stats[reason] += 1
            return
        # Authentic, addressed to us (or all), new.
        self.stats[STAT_ACCEPTED] += 1
        self._learn_ground(bytes(src_mac))
        rssi = frame.rssi_dbm
        self.last_rssi = _clamp(rssi, -128, 127) if isinstance(rssi, int) else _UNKNOWN_RSSI
        fresh = fleet.check_echo(p.echo, self.sequence.last)
        if fresh is None:
            self.stats[STAT_FRESH] += 1
            self.link_rx_us = now
            fw.sensors.link_rx_us = now
        else:
            self.stats[STAT_UNFRESH] += 1
        ptype = p.type
        if ptype == fleet.COMMAND:
            cmd = p.payload
            identity = cmd.original_seq or p.seq
            first = self._answered.get(identity)
            if first is not None and first[0] == bytes((cmd.command,)) + cmd.args:
                self.stats[STAT_REPEATED] += 1
                self._ack(p, first[1], first[2])  # the first answer, to this attempt
            elif fresh is not None and cmd.command not in fleet.FRESH_ECHO_EXEMPT:
                self.stats[fresh] += 1
                self._ack(p, fleet.STALE_COMMAND, fleet.STALE_DETAIL[fresh])
            else:
                result, detail = self._execute(cmd, fw.commander)
                self._remember(identity, cmd, result, detail)
                self._ack(p, result, detail)
        elif ptype == fleet.HEARTBEAT:
            self._heard_heartbeat(0 if p.dst == self.drone_id else 1, now)
        else:
            self.stats[STAT_IGNORED] += 1

    def _remember(self, identity: int, cmd: fleet.Command, result: int, detail: int) -> None:
        answered = self._answered
        answered[identity] = (bytes((cmd.command,)) + cmd.args, result, detail)
        if len(answered) > ANSWERED_MEMORY:
            del answered[next(iter(answered))]  # the oldest (dicts keep insertion order)

    def _learn_ground(self, mac: bytes) -> None:
        """Replies go to the MAC of the latest accepted ground packet (§5)."""
        if mac == self._ground_peer:
            return
        old = self._ground_peer
        self.ground_mac = mac
        self._ground_peer = None
        if old is not None:
            with contextlib.suppress(RadioError):  # gone already: nothing to free
                self._radio.del_peer(old)
        if self._add_peer(mac):
            self._ground_peer = mac

    def _heard_heartbeat(self, stream: int, now: int) -> None:
        ring = self._hb_ring[stream]
        i = self._hb_i[stream]
        ring[i] = now
        self._hb_i[stream] = (i + 1) % _RING
        if self._hb_first[stream] is None:
            self._hb_first[stream] = now

    @staticmethod
    def _execute(cmd: fleet.Command, commander: Any) -> tuple[int, int]:
        """Run one command on the commander: (ACK result code, detail)."""
        code = cmd.command
        if code == fleet.PING:
            return fleet.ACCEPTED, 0
        if code == fleet.ARM:
            result = commander.arm()
        elif code == fleet.DISARM:
            result = commander.disarm()
        elif code == fleet.TAKEOFF:
            result = commander.takeoff_q16(mm_to_q16(cmd.altitude_mm))
        elif code == fleet.LAND:
            result = commander.land()
        elif code == fleet.ABORT:
            result = commander.abort()
        elif code == fleet.GOTO:
            yaw = None if cmd.yaw_cdeg == fleet.YAW_KEEP else cdeg_to_q16(cmd.yaw_cdeg)
            speed = None if cmd.speed_mm_s == 0 else mm_to_q16(cmd.speed_mm_s)
            result = commander.goto_q16(
                mm_to_q16(cmd.north_mm), mm_to_q16(cmd.east_mm), mm_to_q16(cmd.down_mm), yaw, speed
            )
        elif code == fleet.MISSION_UPLOAD:
            speed = None if cmd.speed_mm_s == 0 else mm_to_q16(cmd.speed_mm_s)
            wps = [(mm_to_q16(n), mm_to_q16(e), mm_to_q16(d)) for n, e, d in cmd.waypoints]
            result = commander.upload_mission_q16(wps, speed, cmd.end == fleet.MISSION_END_LAND)
        elif code == fleet.MISSION_START:
            result = commander.start_uploaded(cmd.first_item)
        else:
            return fleet.UNSUPPORTED, 0
        return FLEET_RESULT[result], _clamp(int(commander.detail), 0, _U32)

    # -- sending -------------------------------------------------------------------------------

    def _next_seq(self) -> int:
        try:
            return self.sequence.next()
        except OverflowError:
            # 2³² packets in one boot: start a new epoch, as after a reboot (§6.3).
            self.epoch = self._next_epoch()
            self.sequence = fleet.SequenceCounter(self.epoch)
            return self.sequence.next()

    def _send(self, payload: Any) -> None:
        data = fleet.encode_packet(
            self.key,
            payload,
            src=self.drone_id,
            dst=_GS,
            seq=self._next_seq(),
            echo=self.window.highest(_GS),
        )
        mac = self._ground_peer
        if mac is None:
            if not self._broadcast_peer:
                self._broadcast_peer = self._add_peer(BROADCAST_MAC)
            mac = BROADCAST_MAC
        try:
            self._radio.send(mac, data)
        except RadioError:
            self.stats[STAT_TX_ERROR] += 1

    def _ack(self, p: fleet.FleetPacket, result: int, detail: int) -> None:
        self.stats[STAT_COMMANDS] += 1
        ack = fleet.Ack(command_seq=p.seq, command=p.payload.command, result=result, detail=detail)
        self._send(ack)
        self.stats[STAT_ACK_SENT] += 1

    def _ground_age_ms(self, now: int) -> int:
        if self.link_rx_us == LINK_NEVER:
            return 0xFFFF
        return _clamp((now - self.link_rx_us) // 1000, 0, 0xFFFF)

    def _telemetry(self, now: int, fw: Any) -> fleet.Telemetry:
        st, att, sensors = fw.state, fw.attitude, fw.sensors
        fix_type, satellites = self._gnss(fw)
        return fleet.Telemetry(
            mode=_clamp(int(fw.commander.mode), 0, 255),
            gnss_fix=fix_type,
            satellites=satellites,
            battery_percent=pack_percent(_milli(sensors.battery_v), self._cells),
            battery_mv=_clamp(_milli(sensors.battery_v), 0, 0xFFFF),
            north_mm=_milli(st.pos_n),
            east_mm=_milli(st.pos_e),
            down_mm=_milli(st.pos_d),
            vn_mm_s=_milli(st.vel_n),
            ve_mm_s=_milli(st.vel_e),
            vd_mm_s=_milli(st.vel_d),
            roll_cdeg=_clamp(_cdeg(att.roll), -18000, 18000),
            pitch_cdeg=_clamp(_cdeg(att.pitch), -9000, 9000),
            yaw_cdeg=_clamp(_cdeg(att.yaw), -18000, 18000),
            health=(st.health | fw.commander.faults) & _U32,
            rssi_dbm=self.last_rssi,
            link_quality=self.link_quality,
            ground_age_ms=self._ground_age_ms(now),
            uptime_ms=(now // 1000) & _U32,
            mission_item=_clamp(fw.commander.mission_progress, 0, 255),
            mission_count=fw.commander.mission_count,
            p_mrad_s=_clamp(_milli(sensors.p), -32768, 32767),
            q_mrad_s=_clamp(_milli(sensors.q), -32768, 32767),
            r_mrad_s=_clamp(_milli(sensors.r), -32768, 32767),
        )

    @staticmethod
    def _gnss(fw: Any) -> tuple[int, int]:
        """(fix type, satellites) for TELEMETRY."""
        drivers = getattr(fw, "drivers", None)
        if drivers is None:
            return (3 if fw.sensors.gnss_ok else 0), 0
        gnss = drivers.gnss
        fix = gnss.fix
        if fix is None:
            return 0, 0
        satellites = _clamp(fix.num_sv, 0, 255)
        if not gnss.health.usable or not 0 <= fix.fix_type <= 5:
            return 0, satellites
        return fix.fix_type, satellites

    def _heartbeat(self, now: int, fw: Any) -> fleet.Heartbeat:
        lat = lon = alt = fleet.HOME_UNKNOWN
        drivers = getattr(fw, "drivers", None)
        home = None if drivers is None else drivers.gnss.home
        if home is not None:
            lat, lon = home.lat_e7, home.lon_e7
            alt = _clamp(home.height_msl_mm, fx.INT32_MIN, fx.INT32_MAX)
        major, minor, patch = FIRMWARE_VERSION
        return fleet.Heartbeat(
            mode=_clamp(int(fw.commander.mode), 0, 255),
            fw_major=major,
            fw_minor=minor,
            fw_patch=patch,
            health=(fw.state.health | fw.commander.faults) & _U32,
            uptime_ms=(now // 1000) & _U32,
            link_rssi_dbm=self.last_rssi,
            link_quality=self.link_quality,
            home_lat_e7=lat,
            home_lon_e7=lon,
            home_alt_mm=alt,
        )
