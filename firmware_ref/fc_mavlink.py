"""The ESP32's end of the flight-controller link over MAVLink, for FCs that speak it (INAV,
ArduPilot on an F411). Same interface as :class:`firmware_ref.fc_link.MspFcLink`:
``receive(now_us, sensors)`` every tick, ``send(now_us, cmd)`` every link tick, and
``attitude``, ``armed``, ``angle_mode``, ``identified``, ``faults(now_us)``, ``budget()``,
``stats`` for the rest of the firmware. MAVLink 2 frames are pymavlink's, through
``protocol.mavlink`` (builders, :class:`~protocol.mavlink.MavlinkCodec`'s robust parser).

Who speaks
----------
The ESP32 speaks as system :data:`GCS_SYSTEM_ID` (255), component
:data:`COMPONENT_ID` (MAV_COMP_ID_ONBOARD_COMPUTER, 191): ArduPilot takes
RC_CHANNELS_OVERRIDE only from the system id its ``SYSID_MYGCS`` (``MAV_GCS_SYSID`` in newer
releases) names, 255 by default, and drops any other silently. The FC is the first system
whose HEARTBEAT names a real autopilot (``autopilot`` ≠ MAV_AUTOPILOT_INVALID, ``type`` not a
GCS or an onboard controller); from then on ``identified`` is true, the overrides target its
system and component, and messages from anyone else on the line are ignored (``stats``).

Out (ESP32 → FC)
----------------
- HEARTBEAT at :data:`HEARTBEAT_HZ` (1 Hz) from the first ``send``: MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE (a companion computer's; it also feeds a GCS
  heartbeat failsafe where the FC has one).
- RC_CHANNELS_OVERRIDE every link tick (``sched.link_hz``, 50 Hz) once identified:
  ``fc.rc_channels`` channels in AETR order (ArduPilot's default RCMAP, INAV's default map):
  ch1 roll, ch2 pitch, ch3 throttle, ch4 yaw, ch5 AUX1 the arm switch (1900 µs on, 1000 µs
  off), ch6 AUX2 the angle-mode switch (1900 µs, always on), other AUX channels 1000 µs,
  channels 9..18 "ignore". The sticks are :class:`firmware_ref.sticks.Sticks`, linear (MAVLink
  does not say the FC's curves): roll µs = 1500 + 500·φ_sp/limit, pitch µs = 1500 −
  500·θ_sp/limit (stick up is nose down), yaw µs = 1500 + 500·r/``fc.yaw_rate_max`` with r =
  ``fc.yaw_p``·wrap(ψ_sp − ψ), throttle µs = mincheck + (2000 − mincheck)·(u − idle)/(1 −
  idle) armed and flying, else 1000 (all held to 1000..2000).

The FC set-up this assumes: ARM on AUX1 and the self-levelling mode (INAV ANGLE, ArduPilot
STABILIZE) on AUX2 at 1900 µs, the sticks' ranges 1000..2000 µs, RC overrides accepted
(ArduPilot: the sender's system id = SYSID_MYGCS; an arm/disarm switch on ch5, RC5_OPTION
153, and the flight-mode channel moved off ch5; INAV: the MAVLink receiver).

Arming: the switch goes high while ``cmd.armed``. A FC refuses a switch that comes up while
something blocks arming and wants it cycled (Betaflight/INAV's ARM_SWITCH latch; ArduPilot
arms on the switch's rising edge), and MAVLink does not say why it refused. So when a
HEARTBEAT received :data:`ARM_SEEN_US` or more after the switch went up still reports
disarmed, the next override carries the switch low for one frame and the one after raises
it again: one retry per heartbeat, never while the FC reports armed.

In (FC → ESP32), streamed by the FC (nothing is requested; configure the FC to stream)
---------------------------------------------------------------------------------------
:data:`FC_STREAMS` are the rates the budget counts on: HEARTBEAT 1 Hz, ATTITUDE 50 Hz,
SCALED_IMU 50 Hz, SYS_STATUS 2 Hz (ArduPilot: the SRn_* stream rates of the port; INAV: its
MAVLink telemetry rates).

- HEARTBEAT: ``armed`` = base_mode & MAV_MODE_FLAG_SAFETY_ARMED; ``angle_mode`` = base_mode &
  MAV_MODE_FLAG_STABILIZE_ENABLED; ``system_status`` kept.
- ATTITUDE: roll and pitch (rad, MAVLink's aeronautical frame: FRD, ZYX, the same as ours)
  become :class:`~firmware_ref.fc_link.FcAttitude`'s (Q16); yaw comes from the ESP32's
  compass through the heading filter, as with MSP. Non-finite angles are dropped
  (``stats["bad_values"]``).
- SCALED_IMU: xacc, yacc, zacc (mG) are taken as the specific force in FRD, which is how
  ArduPilot reports them (level and still: zacc = −1000 mG), so ``sensors.ax, ay, az`` =
  acc·g/1000 with no sign change (the firmware's Sensors are FRD specific force too). An FC
  that reports the other sign would need it flipped here. A sample with a contact's force
  is kept out of the position filters as over MSP (``fc_link.ContactGate``). The gyro
  fields are not used (as with MSP: the FC runs the rate loops).
- SYS_STATUS: voltage_battery (mV) becomes ``battery_v`` and ``sensors.battery_v`` (Q16 V);
  UINT16_MAX (the spec's "not sent") and 0 (no sensor) become
  ``commander.BATTERY_UNMONITORED``.

Health: no valid message from the FC for ``fc.lost_ms`` (from the first ``receive``, or from
the last message) sets FC_LINK_LOST; armed commanded but a HEARTBEAT received
``fc.arm_block_ms`` or more after the command still reporting disarmed sets
FC_ARMING_BLOCKED (the heartbeat, at 1 Hz, is the only armed state MAVLink streams, so the
bit waits for one that could have seen the arming).

Budget (:meth:`MavlinkFcLink.budget`): bytes per second each way at the largest MAVLink 2
frames of these messages (header 10 + payload + CRC 2, unsigned; zero-truncation only makes
them shorter) against the line's baud/10 (8N1); the constructor refuses parameters whose
larger direction exceeds ``fc.line_share`` of the line. At 115200 baud: ESP32 → FC 2.5 kB/s
(RC at 50 Hz), FC → ESP32 3.9 kB/s: 34 % of the line.

Nothing here reads a clock or touches the OS: time is the ``now_us`` the caller passes, bytes
go through the HAL ``Uart`` given. (pymavlink's MAVLink object, inside the codec, stores
``time.time()`` when it is built and never uses it.)
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from firmware_ref import fixed as fx
from firmware_ref.commander import BATTERY_UNMONITORED
from firmware_ref.fc_link import FC_ARMING_BLOCKED, FC_LINK_LOST, ContactGate, FcAttitude
from firmware_ref.hal import Uart
from firmware_ref.params import Params
from firmware_ref.sticks import Sticks
from firmware_ref.units import float32_bits_to_q16
from protocol import mavlink as mav

__all__ = [
    "ARM_SEEN_US",
    "COMPONENT_ID",
    "FC_STREAMS",
    "GCS_SYSTEM_ID",
    "HEARTBEAT_HZ",
    "MavlinkBudget",
    "MavlinkFcLink",
]

GCS_SYSTEM_ID = 255  # ArduPilot SYSID_MYGCS default: the only sender of accepted overrides
COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
HEARTBEAT_HZ = 1.0  # MAVLink's heartbeat rate (the microservice's default 1 Hz)
FC_STREAMS: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 50.0,
    "SCALED_IMU": 50.0,
    "SYS_STATUS": 2.0,
}
"""Messages per second the link expects the FC to stream (and budgets for)."""

ARM_SEEN_US = 100_000
"""chosen: a HEARTBEAT received this long after the arm switch went up has seen it (the
override's 3 ms on the wire plus an FC serial task, with margin)."""

_RC_FRAME = "RC_CHANNELS_OVERRIDE"
_FRAME_OVERHEAD = 12  # MAVLink 2 header 10 + CRC 2 (unsigned)
_STICK_MIN = 1000
_AUX_ON = 1900
_AUX_OFF = 1000
_AUX_ARM = 4  # internal (and raw, AETR) index of AUX1
_AUX_ANGLE = 5  # AUX2
_NOT_AN_FC = (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)


def _max_frame(name: str) -> int:
    """Bytes of the longest MAVLink 2 frame of a message (no truncation, unsigned)."""
    cls = getattr(mavlink2, f"MAVLink_{name.lower()}_message")
    return _FRAME_OVERHEAD + cls.unpacker.size


@dataclass(frozen=True)
class MavlinkBudget:
    """What the MAVLink link puts on the line per second each way, against what it carries."""

    rc_hz: float  # RC_CHANNELS_OVERRIDE
    heartbeat_hz: float  # ours
    streams: tuple[tuple[str, float], ...]  # the FC's, messages/s
    tx_bytes_per_s: float  # ESP32 → FC
    rx_bytes_per_s: float  # FC → ESP32
    line_bytes_per_s: float  # baud / 10 (8N1)

    @property
    def line_load(self) -> float:
        return max(self.tx_bytes_per_s, self.rx_bytes_per_s) / self.line_bytes_per_s


class MavlinkFcLink:
    """The FC link over MAVLink (see the module doc). ``uart`` is the HAL UART to the FC,
    ``link_hz`` the rate ``send`` is called at (default ``sched.link_hz``)."""

    def __init__(self, uart: Uart, params: Params, link_hz: int | None = None) -> None:
        p = params
        self.uart = uart
        self.link_hz = link_hz if link_hz is not None else p["sched.link_hz"]
        if not self.link_hz > 0:
            raise ValueError(f"link_hz {self.link_hz!r}: the link needs a positive rate")
        self.attitude = FcAttitude(p, 1_000_000 // p["sched.attitude_hz"])
        self.codec = mav.MavlinkCodec(GCS_SYSTEM_ID, COMPONENT_ID)
        self._channels = p["fc.rc_channels"]
        self.sticks = Sticks(p)
        self.contact = ContactGate(p)
        self._g = fx.from_float(p["vehicle.gravity"])
        self._lost_us = p["fc.lost_ms"] * 1000
        self._arm_block_us = p["fc.arm_block_ms"] * 1000
        self._heartbeat_us = round(1e6 / HEARTBEAT_HZ)
        self._baud = p["fc.baud"]
        b = self.budget()
        if b.line_load > p["fc.line_share"] + 1e-9:
            raise ValueError(
                f"FC link over budget: {max(b.tx_bytes_per_s, b.rx_bytes_per_s):.0f} bytes/s "
                f"of MAVLink on a {p['fc.baud']}-baud line ({b.line_bytes_per_s:.0f} bytes/s, "
                f"fc.line_share {p['fc.line_share']})"
            )
        # what the FC told us
        self.fc_system_id: int | None = None
        self.fc_component_id: int | None = None
        self.autopilot: int | None = None  # MAV_AUTOPILOT of its HEARTBEAT
        self.vehicle_type: int | None = None  # MAV_TYPE
        self.system_status: int | None = None  # MAV_STATE
        self.armed = False
        self.angle_mode = False
        self.battery_v: int | None = None  # Q16 V
        self.identified = False
        # link state
        self._started_us: int | None = None
        self.last_rx_us: int | None = None
        self._last_heartbeat_us: int | None = None
        self._next_heartbeat_us: int | None = None
        self._arm_pending_since: int | None = None
        self._switch_up_since: int | None = None
        self._cycle_switch = False
        self.stats = {
            "rc_sent": 0,
            "heartbeats_sent": 0,
            "messages": 0,  # accepted from the FC
            "heartbeats": 0,
            "ignored": 0,  # from other systems, or before the FC was identified
            "bad_values": 0,
            "switch_cycles": 0,
        }

    # -- the budget -----------------------------------------------------------------------

    def budget(self) -> MavlinkBudget:
        """Bytes per second each way at this link rate and :data:`FC_STREAMS`."""
        tx = self.link_hz * _max_frame(_RC_FRAME) + HEARTBEAT_HZ * _max_frame("HEARTBEAT")
        rx = sum(hz * _max_frame(name) for name, hz in FC_STREAMS.items())
        return MavlinkBudget(
            float(self.link_hz),
            HEARTBEAT_HZ,
            tuple(FC_STREAMS.items()),
            tx,
            rx,
            self._baud / 10.0,
        )

    # -- receiving ------------------------------------------------------------------------

    def receive(self, now_us: int, sensors) -> None:
        """Read what the FC sent; apply each of its messages to the link state and
        ``sensors``."""
        if self._started_us is None:
            self._started_us = now_us
        data = self.uart.read()
        if data:
            for msg in self.codec.feed(data):
                self._on_message(now_us, msg, sensors)

    def _on_message(self, now_us: int, msg, sensors) -> None:
        header = msg.get_header()
        source = (header.srcSystem, header.srcComponent)
        name = msg.get_type()
        if self.fc_system_id is None:
            if not (
                name == "HEARTBEAT"
                and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
                and msg.type not in _NOT_AN_FC
            ):
                self.stats["ignored"] += 1
                return
            self.fc_system_id, self.fc_component_id = source
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
            self.identified = True
        elif source != (self.fc_system_id, self.fc_component_id):
            self.stats["ignored"] += 1
            return
        self.last_rx_us = now_us
        self.stats["messages"] += 1
        if name == "HEARTBEAT":
            self._on_heartbeat(now_us, msg)
        elif name == "ATTITUDE":
            # the float fields' bits, converted in integers (no float in the tick)
            roll = float32_bits_to_q16(mav.field_bits(msg, "roll"))
            pitch = float32_bits_to_q16(mav.field_bits(msg, "pitch"))
            if roll is None or pitch is None:
                self.stats["bad_values"] += 1
                return
            self.attitude.set_fc(roll, pitch)
        elif name == "SCALED_IMU":
            g = self._g
            ax, ay = fx.muldiv(msg.xacc, g, 1000), fx.muldiv(msg.yacc, g, 1000)
            if self.contact.free_flight(ax, ay, sensors):  # as the MSP link (fc_link.py)
                sensors.ax, sensors.ay = ax, ay
                sensors.az = fx.muldiv(msg.zacc, g, 1000)
        elif name == "SERVO_OUTPUT_RAW":  # the FC's motor outputs (ArduPilot streams them)
            self.motor_us = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)
        elif name == "SYS_STATUS":
            mv = msg.voltage_battery
            if mv == mav.UINT16_MAX or mv == 0:  # "not sent" by the spec; 0: no sensor
                self.battery_v = BATTERY_UNMONITORED
            else:
                self.battery_v = fx.muldiv(mv, fx.ONE, 1000)
            sensors.battery_v = self.battery_v

    motor_us: tuple[int, ...] = ()  # SERVO_OUTPUT_RAW servo1..4 (µs), the FC's own order

    def _on_heartbeat(self, now_us: int, msg) -> None:
        self.stats["heartbeats"] += 1
        self._last_heartbeat_us = now_us
        self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self.angle_mode = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED)
        self.system_status = msg.system_status
        up = self._switch_up_since
        if not self.armed and up is not None and now_us - up >= ARM_SEEN_US:
            self._cycle_switch = True  # it saw the switch and did not arm: cycle it

    # -- sending --------------------------------------------------------------------------

    def send(self, now_us: int, cmd) -> None:
        """One link tick: our HEARTBEAT when due; once the FC is identified, the sticks and
        switches for ``cmd`` (an ``FcCommand``) as one RC_CHANNELS_OVERRIDE."""
        if self._started_us is None:
            self._started_us = now_us
        if self._next_heartbeat_us is None or now_us >= self._next_heartbeat_us:
            self._next_heartbeat_us = now_us + self._heartbeat_us
            beat = mav.heartbeat(
                type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
                system_status=mavlink2.MAV_STATE_ACTIVE,
            )
            self.uart.write(self.codec.encode(beat))
            self.stats["heartbeats_sent"] += 1
        if not self.identified:
            return
        if cmd.armed and not self.armed:
            if self._arm_pending_since is None:
                self._arm_pending_since = now_us
        else:
            self._arm_pending_since = None
        override = mav.rc_channels_override(
            self.fc_system_id, self.fc_component_id, self.rc_channels(cmd, now_us)
        )
        self.uart.write(self.codec.encode(override))
        self.stats["rc_sent"] += 1

    def rc_channels(self, cmd, now_us: int | None = None) -> list[int]:
        """The ``fc.rc_channels`` pulses (µs, AETR order) for ``cmd``. With ``now_us`` (the
        time it is sent) the arm switch's state advances; without, it is only read."""
        ch = [_STICK_MIN] * self._channels
        flying = cmd.armed and self.armed and cmd.throttle > 0
        roll, pitch, yaw, throttle = self.sticks.encode(cmd, flying, self.attitude.yaw)
        ch[0], ch[1], ch[2], ch[3] = roll, pitch, throttle, yaw  # AETR
        ch[_AUX_ARM] = _AUX_ON if self._arm_switch(cmd, now_us) else _AUX_OFF
        if self._channels > _AUX_ANGLE:
            ch[_AUX_ANGLE] = _AUX_ON
        return ch

    def _arm_switch(self, cmd, now_us: int | None) -> bool:
        if not cmd.armed:
            if now_us is not None:
                self._switch_up_since = None
                self._cycle_switch = False
            return False
        if self._cycle_switch and not self.armed:
            if now_us is not None:  # this frame low; the next one raises it again
                self._cycle_switch = False
                self._switch_up_since = None
                self.stats["switch_cycles"] += 1
            return False
        if now_us is not None and self._switch_up_since is None:
            self._switch_up_since = now_us
        return True

    # -- health ---------------------------------------------------------------------------

    def faults(self, now_us: int) -> int:
        """FC_LINK_LOST and FC_ARMING_BLOCKED as they stand at ``now_us``."""
        bits = 0
        heard = self.last_rx_us if self.last_rx_us is not None else self._started_us
        if heard is not None and now_us - heard > self._lost_us:
            bits |= FC_LINK_LOST
        pending, beat = self._arm_pending_since, self._last_heartbeat_us
        if (
            pending is not None
            and not self.armed
            and beat is not None
            and beat - pending >= self._arm_block_us
        ):
            bits |= FC_ARMING_BLOCKED
        return bits
