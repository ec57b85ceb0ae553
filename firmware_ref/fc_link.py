"""The ESP32's end of the flight-controller link: MSP to a Betaflight FC over a HAL UART.

The F411 runs Betaflight's attitude estimate and its angle → rate loops; the ESP32 flies it
as a pilot would, through the sticks of an MSP receiver. Facts: ``/work/shared/reference/
protocols.md`` §1.5–§1.6 (RX_MSP, arming, flag tables), §3 (framing, layouts) and §9 (the
request budget, the throttle curve).

Start-up (``identify``): one request at a time, each answered before the next, resent after
``fc.reply_timeout_ms``: MSP_API_VERSION, MSP_FC_VARIANT, MSP_BOXIDS (page by page while a page
comes back full: 32 boxes each), MSP_MODE_RANGES, MSP_RX_MAP, MSP_RC_TUNING,
MSP_PID_ADVANCED, MSP_STATUS, MSP_ANALOG. So the channel order (RX map), the AUX channel and
range of ARM and ANGLE (mode ranges), the flight-mode bit of each box (BOXIDS order), the
stick curves and ``angle_limit`` (rate profile, PID profile) and the arming-disable flag
count (the bit of ARM_SWITCH moves between Betaflight versions) come from the FC. An FC that
answers a request with an error is taken not to have it (an FC that is not Betaflight,
``BTFL``, keeps the linear sticks of ``fc.angle_limit`` and ``fc.yaw_rate_max``).

Running (``run``), every link tick (``sched.link_hz``, 50 Hz): one MSP_SET_RAW_RC with
the sticks, then the polls the budget leaves. Betaflight answers one MSP command per serial
task run (``fc.msp_rate_hz``, 100 Hz by default); past that its queue grows and the sticks
arrive later and later (§9). So requests per second (RC + polls) are held to
``fc.request_share`` of that rate and bytes per second to ``fc.line_share`` of the line;
:meth:`MspFcLink.budget` gives the figures and the constructor refuses parameters that break
them. At the defaults: RC 50/s, polls 30/s (MSP_ATTITUDE and MSP_RAW_IMU 11.25/s each,
MSP_STATUS and MSP_ANALOG 3.75/s each; MSP_STATUS every poll while the FC's arming state
differs from the one commanded).

Sticks (internal channel order R, P, Y, T, AUX1…, sent in the FC's raw order):
:class:`firmware_ref.sticks.Sticks` inverts the FC's curves (Betaflight 4.5 and later take
the angle-mode angle through the rate curve, so a small stick asks for a much smaller angle
than its share of the throw); AUX: ARM in the middle of its range while commanded armed (and
held low while the FC reports a reason not to arm, so the FC's ARM_SWITCH latch is not
tripped; lowered for one frame when it was), ANGLE always in the middle of its range.

Read back: MSP_ATTITUDE (roll and pitch, 0.1°, pitch positive nose down) becomes the
attitude the firmware's position loops use (:class:`FcAttitude`; yaw comes from the ESP32's
own compass through the heading filter, as the F411 has none); MSP_RAW_IMU's accelerometer
(Betaflight's body frame is forward-left-up) becomes the specific force in FRD for the
position filters; MSP_STATUS the FC's armed state, angle mode and arming-disable flags;
MSP_ANALOG the battery voltage (exactly 0 V: the FC measures none, as SITL and an F411 without
a voltage divider: ``commander.BATTERY_UNMONITORED``). No valid frame for ``fc.lost_ms`` sets
FC_LINK_LOST, armed commanded but not reached for ``fc.arm_block_ms`` sets FC_ARMING_BLOCKED
(``protocol.fleet.HEALTH_BITS``); the commander acts on them.

The accelerometer's scale is learned, not assumed: what MSP_RAW_IMU sends per g depends on
the Betaflight version (accADC divided by the MultiWii scale up to 4.4, raw from 4.5) and on
the sensor (MPU6000 2048 per g, SITL 256). The identification narrows it to a few values
(``protocol.msp.raw_imu_acc_scales``); then, disarmed and at rest, ``fc.scale_samples``
readings whose magnitudes agree within ``fc.scale_tolerance`` give the measured 1 g, and the
nearest candidate within that tolerance is taken (``fc.acc_lsb_per_g`` > 0: only that one).
Until a scale is taken FC_IMU_SCALE is set (a pre-arm fault: arming is refused) and the
specific force is passed on normalised to 1 g, so the estimators at rest see gravity; a
measured 1 g that matches no candidate keeps it set (the FC moves, or its scale is unknown).
The gyro is not used (the FC flies the attitude).

Contacts (:class:`ContactGate`): MSP_RAW_IMU arrives about 11 times a second and each sample
stands for the specific force until the next. A wall contact lasts about 50 ms; one sample
of it (Betaflight low-passes accADC at 25 Hz first, ``acc_lpf_hz``), held 90 ms, made the
position filter integrate −9 m/s where the bounce was −2.5 m/s, and the drone, thinking it
was flying away, pushed back into the wall. A sample whose body-horizontal specific force
exceeds ``fc.contact_acc`` (8 m/s²; free flight has only drag there: 2.6 m/s² at 5 m/s) is
therefore not passed on, and the next GNSS fix sets the horizontal velocity. Measured on the
virtual F411's wall demo over seeds 0–9: control kept 10/10 with 4.4 and with 4.5 (without
the gate, 5–7/10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_ref import fixed as fx
from firmware_ref.commander import BATTERY_UNMONITORED
from firmware_ref.estimation import HeadingFilter
from firmware_ref.hal import Uart
from firmware_ref.params import Params
from firmware_ref.sticks import STICK_MAX, STICK_MIN, Sticks
from protocol import msp
from protocol.betaflight_rates import AxisRates, angle_from_setpoint, rates_from_rc_tuning
from protocol.fleet import HEALTH_BITS

__all__ = ["ContactGate", "FcAttitude", "LinkBudget", "MspFcLink"]

FC_LINK_LOST = HEALTH_BITS["FC_LINK_LOST"]
FC_ARMING_BLOCKED = HEALTH_BITS["FC_ARMING_BLOCKED"]
FC_IMU_SCALE = HEALTH_BITS["FC_IMU_SCALE"]
FAULT_BITS = FC_LINK_LOST | FC_ARMING_BLOCKED | FC_IMU_SCALE

BOX_ARM = 0  # permanent box ids (msp_box.c)
BOX_ANGLE = 1
BOXES_PER_PAGE = 32  # MSP_BOXIDS answers a page of at most 32 boxes (serializeBoxReply)
MAX_BOX_PAGES = 8

IDENTIFY = (
    msp.MSP_API_VERSION,
    msp.MSP_FC_VARIANT,
    msp.MSP_BOXIDS,
    msp.MSP_MODE_RANGES,
    msp.MSP_RX_MAP,
    msp.MSP_RC_TUNING,  # the stick curves
    msp.MSP_PID_ADVANCED,  # angle_limit
    msp.MSP_STATUS,
    msp.MSP_ANALOG,  # the battery, before the commander's pre-arm check looks at it
)
# One poll cycle; MSP_STATUS takes every slot while the FC's arming state lags the command.
POLL_CYCLE = (
    msp.MSP_ATTITUDE,
    msp.MSP_RAW_IMU,
    msp.MSP_ATTITUDE,
    msp.MSP_STATUS,
    msp.MSP_RAW_IMU,
    msp.MSP_ATTITUDE,
    msp.MSP_RAW_IMU,
    msp.MSP_ANALOG,
)
# with fc.poll_motors (a bench run on a real FC: the simulated motors follow MSP_MOTOR)
POLL_CYCLE_MOTORS = (
    msp.MSP_ATTITUDE,
    msp.MSP_MOTOR,
    msp.MSP_RAW_IMU,
    msp.MSP_MOTOR,
    msp.MSP_STATUS,
    msp.MSP_ATTITUDE,
    msp.MSP_MOTOR,
    msp.MSP_RAW_IMU,
    msp.MSP_MOTOR,
    msp.MSP_ANALOG,
)
# reply payload sizes for the budget (Betaflight 4.5 / master MSP_STATUS: 24 / 27 + extra)
_REPLY_PAYLOAD = {
    msp.MSP_ATTITUDE: 6,
    msp.MSP_RAW_IMU: 18,
    msp.MSP_STATUS: 27,
    msp.MSP_ANALOG: 9,
    msp.MSP_MOTOR: 16,
}
_V1_OVERHEAD = 6  # $ M dir size cmd ... ck


@dataclass(frozen=True)
class LinkBudget:
    """What the link asks of the FC and the line per second, against what they allow."""

    rc_hz: float
    polls_per_s: float
    requests_per_s: float
    fc_commands_per_s: float  # the FC's MSP processing rate
    tx_bytes_per_s: float  # ESP32 → FC
    rx_bytes_per_s: float  # FC → ESP32
    line_bytes_per_s: float  # baud / 10 (8N1)

    @property
    def request_load(self) -> float:
        return self.requests_per_s / self.fc_commands_per_s

    @property
    def line_load(self) -> float:
        return max(self.tx_bytes_per_s, self.rx_bytes_per_s) / self.line_bytes_per_s


class ContactGate:
    """Keeps a contact's force out of the position filters (see the module doc). A free-flying
    multirotor's specific force lies along its body z (thrust) but for drag; a body-horizontal
    component above ``fc.contact_acc`` is a contact. Held from one sparse FC sample to the
    next it would integrate a far larger impulse than the contact's; so such a sample is
    not passed on (the last free-flight one stays) and ``sensors.acc_contact`` asks the
    position filter to take the next GNSS fix's velocity whole."""

    __slots__ = ("_limit2", "contacts")

    def __init__(self, params: Params) -> None:
        limit = fx.from_float(params["fc.contact_acc"])
        self._limit2 = fx.mul(limit, limit)
        self.contacts = 0  # samples kept out

    def free_flight(self, ax: int, ay: int, sensors) -> bool:
        """Whether a sample's body-horizontal specific force (Q16 m/s², FRD) is free flight;
        if not, count it and flag ``sensors``."""
        if fx.add(fx.mul(ax, ax), fx.mul(ay, ay)) <= self._limit2:
            return True
        self.contacts += 1
        sensors.acc_contact = True
        return False


class FcAttitude:
    """The attitude the firmware flies on when an FC estimates it: roll and pitch from
    MSP_ATTITUDE, yaw from the ESP32's compass (the :class:`AttitudeEstimator` interface:
    ``update`` takes the compass samples; the IMU arguments are the FC's business)."""

    __slots__ = ("fresh", "heading", "pitch", "roll", "tilt", "yaw")

    def __init__(self, params: Params, dt_us: int) -> None:
        self.heading = HeadingFilter(params, dt_us)
        self.roll = self.pitch = self.yaw = 0
        self.tilt = fx.sincos(0) + fx.sincos(0)
        self.fresh = False  # an FC attitude has arrived since start

    def set_fc(self, roll: int, pitch: int) -> None:
        """An MSP_ATTITUDE reply, in Q16 rad (FRD)."""
        self.roll, self.pitch = roll, pitch
        self.tilt = fx.sincos(roll) + fx.sincos(pitch)
        self.fresh = True

    def update(
        self,
        p: int,
        q: int,
        r: int,
        ax: int,
        ay: int,
        az: int,
        mag: tuple[int, int, int] | None = None,
    ) -> tuple[int, int, int]:
        if mag is not None:
            self.yaw = self.heading.update(0, mag=mag, tilt=self.tilt)
        return self.roll, self.pitch, self.yaw


class MspFcLink:
    """The FC link over MSP. ``receive(now_us, sensors)`` every tick, ``send(now_us, cmd)``
    every link tick; ``attitude``, ``armed``, ``angle_mode``, ``faults(now_us)`` for the rest
    of the firmware."""

    def __init__(self, uart: Uart, params: Params, link_hz: int | None = None) -> None:
        p = params
        self.uart = uart
        self.link_hz = link_hz if link_hz is not None else p["sched.link_hz"]
        self.attitude = FcAttitude(p, 1_000_000 // p["sched.attitude_hz"])
        self._parser = msp.MspParser(msp.DIR_REPLY + msp.DIR_ERROR)
        self._channels = p["fc.rc_channels"]
        self.sticks = Sticks(p)
        self._g = fx.from_float(p["vehicle.gravity"])
        self._acc_fixed = p["fc.acc_lsb_per_g"]  # 0: learn it
        self._scale_tol_ppm = round(p["fc.scale_tolerance"] * 1_000_000)
        self._scale_n = p["fc.scale_samples"]
        self.contact = ContactGate(p)
        self.acc_lsb_per_g: int | None = None  # learned (or confirmed) at rest
        self.rest_lsb: int | None = None  # the last measured 1 g at rest, LSB
        self._rest: list[int] = []  # magnitudes of the latest readings at rest
        self._timeout_us = p["fc.reply_timeout_ms"] * 1000
        self._lost_us = p["fc.lost_ms"] * 1000
        self._arm_block_us = p["fc.arm_block_ms"] * 1000
        self._cycle = POLL_CYCLE_MOTORS if p["fc.poll_motors"] else POLL_CYCLE
        # polls per second, whole: the link ticks add it to a credit and poll once per
        # link_hz of credit (integer arithmetic in the tick)
        self._polls_per_s = math.floor(self._poll_rate(p))
        self._msp_rate = p["fc.msp_rate_hz"]
        self._baud = p["fc.baud"]
        b = self.budget()
        if b.request_load > p["fc.request_share"] + 1e-9:
            raise ValueError(
                f"FC link over budget: {b.requests_per_s:.0f} MSP requests/s against an FC that "
                f"processes {b.fc_commands_per_s:.0f}/s (fc.request_share {p['fc.request_share']})"
            )
        if b.line_load > p["fc.line_share"] + 1e-9:
            raise ValueError(
                f"FC link over budget: {max(b.tx_bytes_per_s, b.rx_bytes_per_s):.0f} bytes/s on "
                f"a {p['fc.baud']}-baud line ({b.line_bytes_per_s:.0f} bytes/s)"
            )
        # what the FC told us
        self.api_version: tuple[int, int] | None = None
        self.variant = ""
        self.box_ids: list[int] = []
        self.mode_ranges: list[dict] = []
        self.rcmap: list[int] = list(msp.DEFAULT_RCMAP)
        self.armed = False
        self.angle_mode = False
        self.arming_flags = 0
        self.arming_flag_count = 0
        self.battery_v: int | None = None  # Q16 V
        self.motor_us: tuple[int, ...] = ()  # MSP_MOTOR, with fc.poll_motors
        self.rates: tuple[AxisRates, AxisRates, AxisRates] | None = None  # MSP_RC_TUNING
        self._aux_arm: tuple[int, int, int] | None = None  # aux index, on µs, off µs
        self._aux_angle: tuple[int, int] | None = None  # aux index, on µs
        # link state
        self.identified = False
        self._step = 0  # index into IDENTIFY
        self._box_page = 0  # the MSP_BOXIDS page asked for
        self._outstanding: dict[int, int] = {}  # cmd → time sent (µs)
        self._credit = 0
        self._poll_i = 0
        self._started_us: int | None = None
        self.last_rx_us: int | None = None
        self._arm_pending_since: int | None = None
        self._cycle_switch = False
        self.unsupported: set[int] = set()
        self.stats = {"rc_sent": 0, "polls_sent": 0, "replies": 0, "errors": 0, "timeouts": 0}

    # -- the budget -----------------------------------------------------------------------

    def _poll_rate(self, p: Params) -> float:
        """Polls per second: what the FC's processing rate leaves after the RC frames, and
        no more than the line carries (the larger of the two directions)."""
        by_fc = p["fc.request_share"] * p["fc.msp_rate_hz"] - self.link_hz
        line = p["fc.line_share"] * p["fc.baud"] / 10.0
        tx_room = line - self.link_hz * (_V1_OVERHEAD + 2 * self._channels)
        rx_room = line - self.link_hz * _V1_OVERHEAD
        by_line = min(tx_room / _V1_OVERHEAD, rx_room / _mean_reply(self._cycle))
        return max(0.0, min(by_fc, by_line))

    def budget(self) -> LinkBudget:
        """Requests and bytes per second of the running link at these parameters."""
        polls = float(self._polls_per_s)
        rc_frame = _V1_OVERHEAD + 2 * self._channels
        tx = self.link_hz * rc_frame + polls * _V1_OVERHEAD
        rx = self.link_hz * _V1_OVERHEAD + polls * _mean_reply(self._cycle)
        return LinkBudget(
            float(self.link_hz),
            polls,
            self.link_hz + polls,
            float(self._msp_rate),
            tx,
            rx,
            self._baud / 10.0,
        )

    # -- receiving ------------------------------------------------------------------------

    def receive(self, now_us: int, sensors) -> None:
        """Read what the FC sent; apply each reply to the link state and ``sensors``."""
        if self._started_us is None:
            self._started_us = now_us
        self.sticks.step()  # stick curves from the FC's rates, a few points a tick
        data = self.uart.read()
        if data:
            for frame in self._parser.feed(data):
                self._on_frame(now_us, frame, sensors)
        timeout = self._timeout_us
        for sent in self._outstanding.values():  # every tick: no copy unless one timed out
            if now_us - sent > timeout:
                self._expire(now_us)
                break

    def _expire(self, now_us: int) -> None:
        """Forget the requests that timed out."""
        timeout = self._timeout_us
        for cmd, sent in list(self._outstanding.items()):
            if now_us - sent > timeout:
                del self._outstanding[cmd]
                self.stats["timeouts"] += 1

    def _on_frame(self, now_us: int, frame: msp.MspFrame, sensors) -> None:
        cmd = frame.cmd
        self.last_rx_us = now_us
        self._outstanding.pop(cmd, None)
        if frame.direction == msp.DIR_ERROR:
            self.stats["errors"] += 1
            self.unsupported.add(cmd)
            if not self.identified and cmd == IDENTIFY[self._step]:
                self._step += 1  # an FC without it: go on with what we know
                self._check_identified()
            return
        self.stats["replies"] += 1
        f = frame.fields
        if not f and cmd != msp.MSP_SET_RAW_RC:
            return
        if cmd == msp.MSP_ATTITUDE:
            roll = fx.muldiv(f["roll"], fx.PI, 1800)
            pitch = -fx.muldiv(f["pitch"], fx.PI, 1800)
            self.attitude.set_fc(roll, pitch)
        elif cmd == msp.MSP_RAW_IMU:
            ax, ay, az = f["acc"]
            magnitude = fx.isqrt(ax * ax + ay * ay + az * az)
            if self.acc_lsb_per_g is None:
                self._learn_scale(magnitude)
            lsb = self.acc_lsb_per_g
            if lsb is None:
                lsb = magnitude if magnitude > 0 else 1  # provisional: 1 g as it reads
            g = self._g
            fx_, fy_ = fx.muldiv(ax, g, lsb), -fx.muldiv(ay, g, lsb)
            if self.contact.free_flight(fx_, fy_, sensors):
                sensors.ax, sensors.ay = fx_, fy_
                sensors.az = -fx.muldiv(az, g, lsb)
        elif cmd == msp.MSP_STATUS:
            self._on_status(f)
        elif cmd == msp.MSP_MOTOR:
            self.motor_us = tuple(f["motor"][:4])  # Betaflight's order, "external" µs
        elif cmd == msp.MSP_ANALOG:
            v = f.get("batteryVoltage")
            v = (
                fx.muldiv(v, fx.ONE, 100)
                if v is not None
                else fx.muldiv(f["legacyBatteryVoltage"], fx.ONE, 10)
            )
            self.battery_v = v if v > 0 else BATTERY_UNMONITORED  # 0 V: no sensor
            sensors.battery_v = self.battery_v
        elif cmd == msp.MSP_API_VERSION:
            self.api_version = (f["apiVersionMajor"], f["apiVersionMinor"])
        elif cmd == msp.MSP_FC_VARIANT:
            self.variant = f["flightControllerIdentifier"]
        elif cmd == msp.MSP_BOXIDS:
            ids = list(f["permanentIds"])
            self.box_ids = ids if self._box_page == 0 else self.box_ids + ids
            if len(ids) == BOXES_PER_PAGE and self._box_page + 1 < MAX_BOX_PAGES:
                self._box_page += 1  # a full page: the FC may have more
                return
        elif cmd == msp.MSP_MODE_RANGES:
            self.mode_ranges = [dict(r) for r in f["modeRanges"]]
            self._aux_arm, self._aux_angle = _aux_channels(self.mode_ranges)
        elif cmd == msp.MSP_RX_MAP:
            self.rcmap = list(f["rcmap"])
        elif cmd == msp.MSP_RC_TUNING and self.variant == "BTFL":
            try:
                self.rates = rates_from_rc_tuning(f)
            except ValueError:
                self.rates = None  # a rates type or value this firmware does not know
            else:
                self.sticks.set_fc(self.rates, angle_from_setpoint(self.api_version))
        elif (
            cmd == msp.MSP_PID_ADVANCED
            and self.variant == "BTFL"
            and 0 < f["levelAngleLimit"] <= 90  # Betaflight allows 10..90
        ):
            self.sticks.set_fc(angle_limit_deg=f["levelAngleLimit"])
        if not self.identified and cmd == IDENTIFY[self._step]:
            self._step += 1
            self._check_identified()

    def _check_identified(self) -> None:
        if self._step >= len(IDENTIFY):
            self.identified = True

    def _learn_scale(self, magnitude: int) -> None:
        """One accelerometer reading while the scale is unknown (see the module doc)."""
        if self.armed or not self.identified:
            self._rest.clear()  # only readings at rest, once the FC is known, count
            return
        rest = self._rest
        rest.append(magnitude)
        if len(rest) > self._scale_n:
            del rest[0]
        if len(rest) < self._scale_n:
            return
        mean = sum(rest) // len(rest)
        tol = self._scale_tol_ppm
        if mean <= 0 or (max(rest) - min(rest)) * 1_000_000 > tol * mean:
            return  # moving (or silent): not a measurement of 1 g
        self.rest_lsb = mean
        if self._acc_fixed:
            candidates: tuple[int, ...] = (self._acc_fixed,)
        else:
            candidates = msp.raw_imu_acc_scales(self.variant, self.api_version)
        best = min(candidates, key=lambda c: abs(mean - c) * 1_000_000 // c)
        if abs(mean - best) * 1_000_000 <= tol * best:
            self.acc_lsb_per_g = best

    def _on_status(self, f) -> None:
        active = msp.active_boxes(f, self.box_ids) if self.box_ids else []
        self.armed = BOX_ARM in active
        self.angle_mode = BOX_ANGLE in active
        self.arming_flag_count = f.get("armingDisableFlagsCount", 0)
        self.arming_flags = f.get("armingDisableFlags", 0)

    # -- sending --------------------------------------------------------------------------

    def send(self, now_us: int, cmd) -> None:
        """One link tick: during start-up the next identification request; then the sticks
        for ``cmd`` (an ``FcCommand``) and the polls the budget allows."""
        if self._started_us is None:
            self._started_us = now_us
        if not self.identified:
            want = IDENTIFY[self._step]
            if want not in self._outstanding:
                page = bytes((self._box_page,)) if want == msp.MSP_BOXIDS else b""
                self._request(now_us, want, page)
            return
        self._track_arming(now_us, cmd)
        self.uart.write(msp.encode_request(msp.MSP_SET_RAW_RC, self.rc_payload(cmd)))
        self.stats["rc_sent"] += 1
        self._credit += self._polls_per_s
        while self._credit >= self.link_hz:
            self._credit -= self.link_hz
            self._request(now_us, self._next_poll(cmd))

    def _request(self, now_us: int, cmd: int, payload: bytes = b"") -> None:
        self.uart.write(msp.encode_request(cmd, payload))
        self._outstanding[cmd] = now_us
        self.stats["polls_sent"] += 1

    def _next_poll(self, cmd) -> int:
        if bool(cmd.armed) != self.armed:
            return msp.MSP_STATUS
        cycle = self._cycle
        for _ in range(len(cycle)):
            c = cycle[self._poll_i]
            self._poll_i = (self._poll_i + 1) % len(cycle)
            if c not in self.unsupported:
                return c
        return msp.MSP_STATUS

    def _track_arming(self, now_us: int, cmd) -> None:
        if cmd.armed and not self.armed:
            if self._arm_pending_since is None:
                self._arm_pending_since = now_us
        else:
            self._arm_pending_since = None

    def rc_payload(self, cmd) -> bytes:
        """MSP_SET_RAW_RC for ``cmd`` in the FC's raw channel order."""
        ch = [STICK_MIN] * self._channels
        flying = cmd.armed and self.armed and cmd.throttle > 0
        ch[0], ch[1], ch[2], ch[3] = self.sticks.encode(cmd, flying, self.attitude.yaw)
        if self._aux_angle is not None and 4 + self._aux_angle[0] < self._channels:
            ch[4 + self._aux_angle[0]] = self._aux_angle[1]
        if self._aux_arm is not None and 4 + self._aux_arm[0] < self._channels:
            index, on, off = self._aux_arm
            high = bool(cmd.armed)
            if high and not self.armed:
                count = self.arming_flag_count
                latch = 1 << (count - 1) if count else 0
                if self.arming_flags & latch:
                    high = False  # cycle the switch low to clear the FC's latch
                elif self.arming_flags:
                    high = False  # the FC would refuse and latch: wait
            ch[4 + index] = on if high else off
        raw = msp.raw_from_internal(ch, self.rcmap)
        return msp.encode_payload(msp.MSP_SET_RAW_RC, channels=raw)

    # -- health ---------------------------------------------------------------------------

    def faults(self, now_us: int) -> int:
        """FC_LINK_LOST, FC_ARMING_BLOCKED and FC_IMU_SCALE as they stand at ``now_us``."""
        bits = 0 if self.acc_lsb_per_g is not None else FC_IMU_SCALE
        heard = self.last_rx_us if self.last_rx_us is not None else self._started_us
        if heard is not None and now_us - heard > self._lost_us:
            bits |= FC_LINK_LOST
        if self._arm_pending_since is not None and (
            now_us - self._arm_pending_since > self._arm_block_us or self._aux_arm is None
        ):
            bits |= FC_ARMING_BLOCKED
        return bits


def _mean_reply(cycle: tuple[int, ...] = POLL_CYCLE) -> float:
    """Mean bytes of a poll's reply over the poll cycle."""
    return sum(_V1_OVERHEAD + _REPLY_PAYLOAD[c] for c in cycle) / len(cycle)


def _aux_channels(ranges) -> tuple[tuple[int, int, int] | None, tuple[int, int] | None]:
    """(aux index, on µs, off µs) of the ARM range and (aux index, on µs) of ANGLE's, from
    MSP_MODE_RANGES (unused slots have start = end)."""
    arm = angle = None
    for r in ranges:
        start, end = r["startStep"], r["endStep"]
        if start >= end:
            continue
        lo, hi = msp.step_to_us(start), msp.step_to_us(end)
        on = (lo + hi) // 2
        if r["permanentId"] == BOX_ARM and arm is None:
            off = STICK_MIN if not lo <= STICK_MIN <= hi else STICK_MAX
            arm = (r["auxChannelIndex"], on, off)
        elif r["permanentId"] == BOX_ANGLE and angle is None:
            angle = (r["auxChannelIndex"], on)
    return arm, angle
