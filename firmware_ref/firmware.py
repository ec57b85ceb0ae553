"""The flight computer's 1 kHz loop: sensors → estimators → commander → controllers → FC.

``Firmware.tick`` is the whole pipeline; each stage runs in its rate group (see
``firmware_ref.scheduler`` and the ``sched.*`` parameters):

| stage                                         | group    | rate (default) |
|-----------------------------------------------|----------|----------------|
| fleet radio (commands, ACKs, telemetry)       | fast     | 1 kHz          |
| FC link in, sensor drivers (baro, compass, GNSS) | fast  | 1 kHz          |
| attitude estimate (IMU, compass)              | attitude | 500 Hz         |
| altitude and N/E position estimates           | control  | 100 Hz         |
| commander (modes, failsafes, setpoint)        | slow     | 10 Hz          |
| altitude and position controllers             | control  | 100 Hz         |
| setpoints to the flight controller            | link     | 50 Hz          |

Each group runs every ``sched.tick_hz / sched.<group>_hz`` ticks at its phase (its index in
the group list: fast on tick 0, attitude on odd ticks, control on ticks ≡ 2 mod 10, …).

The measurements arrive in :class:`Sensors`: the sensor drivers fill it when the firmware
is given its buses (:class:`SensorHal`); without a HAL a caller fills it directly. Given the
flight controller's UART (``fc``), the firmware flies through the FC link
(``firmware_ref.fc_link``): the FC's attitude and accelerometer replace the IMU, the link's
faults join the drivers' in the commander's health, the controllers wait for the FC to
report armed, and the command leaves as MSP frames in the link group. The result leaves
in :class:`FcCommand`: the collective throttle and the attitude setpoints the flight
controller's angle mode flies, plus its arming state.
The drivers run in a fixed order (barometer, then compass, on the shared I2C bus), so the
bus traffic of a run is reproducible and a recorded run replays exactly.
"""

from __future__ import annotations

from firmware_ref import fixed as fx
from firmware_ref.commander import LINK_NEVER, Commander, Setpoint, State
from firmware_ref.control import AltitudeController, PositionController
from firmware_ref.drivers.suite import SensorDrivers, SensorHal
from firmware_ref.estimation import (
    AltitudeFilter,
    HorizontalFilter,
    accel_ned_tilt,
    make_attitude_estimator,
)
from firmware_ref.fc_link import FAULT_BITS as FC_FAULT_BITS
from firmware_ref.fc_link import MspFcLink
from firmware_ref.fc_mavlink import MavlinkFcLink
from firmware_ref.hal import Nvs, Radio, Uart
from firmware_ref.impact import ESTIMATOR_RESET, IMPACT_DETECTED, ImpactMonitor
from firmware_ref.params import Params
from firmware_ref.radio import RadioEndpoint
from firmware_ref.scheduler import Scheduler
from protocol.fleet import HEALTH_BITS

FC_PROTOCOLS = ("msp", "mavlink")
STAGE_GROUPS = ("fast", "attitude", "control", "link", "slow")  # the rate groups tick() runs

BARO_FAULT = HEALTH_BITS["BARO_FAULT"]
IMPACT_BITS = IMPACT_DETECTED | ESTIMATOR_RESET

__all__ = ["FcCommand", "Firmware", "SensorHal", "Sensors"]


class Sensors:
    """The latest measurements, Q16 ints in SI units; a producer sets a ``*_new`` flag with
    each sample of a slow sensor and the firmware clears it once the sample is used.

    imu: body rates p, q, r (rad/s) and specific force ax, ay, az (m/s², FRD);
    mag: body field (any unit, only its direction is used);
    baro_z: altitude NED z relative to the ground reference (m, up is negative);
    gnss: N/E/D position from home (m), N/E/D velocity (m/s), ``gnss_ok`` for a 3D fix;
    battery_v (V), health (fault bits of ``protocol.fleet.HEALTH_BITS``), link_rx_us (time
    of the last fresh ground-station packet).
    """

    __slots__ = (
        "acc_contact",
        "ax",
        "ay",
        "az",
        "baro_new",
        "baro_z",
        "battery_v",
        "gnss_d",
        "gnss_e",
        "gnss_n",
        "gnss_new",
        "gnss_ok",
        "gnss_vd",
        "gnss_ve",
        "gnss_vn",
        "health",
        "link_rx_us",
        "mag",
        "mag_new",
        "p",
        "q",
        "r",
    )

    def __init__(self, gravity: int) -> None:
        self.p = self.q = self.r = 0
        self.ax = self.ay = 0
        self.az = -gravity  # level and still
        self.acc_contact = False  # an FC link saw a contact force since the last GNSS fix
        self.mag = (fx.ONE, 0, 0)
        self.mag_new = False
        self.baro_z = 0
        self.baro_new = False
        self.gnss_n = self.gnss_e = self.gnss_d = 0
        self.gnss_vn = self.gnss_ve = self.gnss_vd = 0
        self.gnss_ok = 0
        self.gnss_new = False
        self.battery_v = 0
        self.health = 0
        self.link_rx_us = LINK_NEVER


class FcCommand:
    """What the flight controller is told: armed, throttle (Q16 PWM ratio), roll, pitch,
    yaw setpoints (Q16 rad), and the commander's mode for telemetry."""

    __slots__ = ("armed", "mode", "pitch", "roll", "throttle", "yaw")

    def __init__(self) -> None:
        self.armed = 0
        self.mode = 0
        self.throttle = 0
        self.roll = self.pitch = self.yaw = 0

    def as_tuple(self) -> tuple[int, ...]:
        return self.armed, self.mode, self.throttle, self.roll, self.pitch, self.yaw


class Firmware:
    """The ESP32's flight logic, advanced one tick at a time by ``tick(now_us)``."""

    def __init__(
        self,
        params: Params | None = None,
        hal: SensorHal | None = None,
        fc: Uart | None = None,
        fc_protocol: str = "msp",
        radio: Radio | None = None,
        nvs: Nvs | None = None,
    ) -> None:
        """``hal``: the sensor buses; ``fc``: the flight controller's UART, spoken to in
        ``fc_protocol`` (``msp`` for Betaflight, ``mavlink`` for INAV/ArduPilot); ``radio`` and
        ``nvs``: ESP-NOW and the storage holding the fleet key and boot epoch (both or
        neither)."""
        self.params = p = params if params is not None else Params()
        self.scheduler = s = Scheduler.from_params(p)
        for group in STAGE_GROUPS:
            if group not in s.groups:
                raise ValueError(f"the firmware needs the rate group {group!r}")
        self._gravity = fx.from_float(p["vehicle.gravity"])
        self.sensors = Sensors(self._gravity)
        if fc_protocol not in FC_PROTOCOLS:
            raise ValueError(f"FC protocol {fc_protocol!r}: choose {' or '.join(FC_PROTOCOLS)}")
        link_cls = MspFcLink if fc_protocol == "msp" else MavlinkFcLink
        self.fc_link = None if fc is None else link_cls(fc, p, s.groups["link"].rate_hz)
        if (radio is None) != (nvs is None):
            raise ValueError("radio and nvs: give both (the fleet key and epoch live in NVS)")
        self.radio = None if radio is None else RadioEndpoint(radio, nvs, p)
        self.attitude = (
            make_attitude_estimator(p, s.dt_us("attitude"))
            if self.fc_link is None
            else self.fc_link.attitude
        )
        control_dt = s.dt_us("control")
        self.altitude = AltitudeFilter(p, control_dt)
        self.horizontal = HorizontalFilter(p, control_dt)
        self.commander = Commander(p)
        self.alt_ctrl = AltitudeController(p, control_dt)
        self.pos_ctrl = PositionController(p, control_dt)
        self.state = State()
        self.setpoint: Setpoint = self.commander.setpoint
        self.command = FcCommand()
        self._throttle = 0
        self._roll_sp = self._pitch_sp = 0
        self.drivers = None if hal is None else SensorDrivers(hal, p)
        self.impact = ImpactMonitor(p)
        self._acc_lsb: int | None = None
        self._seq = [0, 0, 0]
        # which groups run on each tick of the schedule's cycle (sched.*_hz, phases)
        self._due = [tuple(s.due(name, k) for name in STAGE_GROUPS) for k in range(s.cycle)]

    def tick(self, now_us: int) -> FcCommand:
        """One tick of the 1 kHz loop; returns the flight controller's command."""
        s = self.scheduler
        fast, attitude, control, link, slow = self._due[s.ticks % s.cycle]
        if fast:
            if self.radio is not None:  # fleet commands in, ACKs and telemetry out
                self.radio.update(now_us, self)
            if self.drivers is not None or self.fc_link is not None:
                self.acquire(now_us)
        if attitude:
            self.estimate_attitude(now_us)
        if control:
            self.estimate_position(now_us)
        if slow:
            self.decide(now_us)
        if control:
            self.control()
        if link:
            self.output(now_us)
        s.ticks += 1
        return self.command

    # -- the stages ------------------------------------------------------------------------

    def acquire(self, now_us: int) -> None:
        """Read the FC link; advance the sensor drivers; copy each new measurement into
        ``sensors``."""
        d, m, seq, fc = self.drivers, self.sensors, self._seq, self.fc_link
        if fc is not None:
            fc.receive(now_us, m)
            lsb = getattr(fc, "acc_lsb_per_g", None)
            if lsb != self._acc_lsb:  # the FC's accelerometer range, once its scale is known
                self._acc_lsb = lsb
                self.impact.set_range(None if not lsb else fx.muldiv(32767, self._gravity, lsb))
        if d is None:
            return
        d.update(now_us)
        baro, compass, gnss = d.baro, d.compass, d.gnss
        if baro.seq != seq[0]:
            seq[0] = baro.seq
            m.baro_z, m.baro_new = baro.z, True
        if compass.seq != seq[1]:
            seq[1] = compass.seq
            m.mag, m.mag_new = compass.mag, True
        if gnss.seq != seq[2]:
            seq[2] = gnss.seq
            m.gnss_n, m.gnss_e, m.gnss_d = gnss.gnss_n, gnss.gnss_e, gnss.gnss_d
            m.gnss_vn, m.gnss_ve, m.gnss_vd = gnss.gnss_vn, gnss.gnss_ve, gnss.gnss_vd
            m.gnss_ok, m.gnss_new = gnss.gnss_ok, True

    def estimate_attitude(self, now_us: int = 0) -> None:
        m = self.sensors
        # impacts in the specific force (500 Hz: a spike lasts 10 ms or more; an FC link's
        # samples come at 10-25 Hz)
        self.impact.sample(now_us, m.ax, m.ay, m.az)
        if m.mag_new:
            m.mag_new = False
            self.attitude.update(m.p, m.q, m.r, m.ax, m.ay, m.az, m.mag)
        else:
            self.attitude.update(m.p, m.q, m.r, m.ax, m.ay, m.az)

    def estimate_position(self, now_us: int = 0) -> None:
        m, att, st, impact = self.sensors, self.attitude, self.state, self.impact
        acc_n, acc_e, acc_d = accel_ned_tilt(att.tilt, att.yaw, m.ax, m.ay, m.az, self._gravity)
        if impact.began():  # the impact stopped the vehicle's vertical motion
            self.altitude.stop()
        reconverging = impact.reconverging(now_us)
        if reconverging:  # no vertical spike, bounce or ringing integrated: the barometer leads
            acc_d = 0
        baro = None
        if m.baro_new:
            baro, m.baro_new = m.baro_z, False
        if st.health & BARO_FAULT:
            # no barometer: the altitude from the GNSS fixes, so a failsafe landing still
            # knows where the ground is
            baro = m.gnss_d if m.gnss_new and m.gnss_ok else None
        st.pos_d, st.vel_d = self.altitude.update(acc_d, baro, reconverging)
        fix = vel = None
        if m.gnss_new:
            m.gnss_new = False
            if m.gnss_ok:
                fix, vel = (m.gnss_n, m.gnss_e), (m.gnss_vn, m.gnss_ve)
        reset = False
        if vel is not None and m.acc_contact:
            reset, m.acc_contact = True, False  # a contact since the last fix: GNSS velocity
        st.pos_n, st.pos_e, st.vel_n, st.vel_e = self.horizontal.update(
            acc_n, acc_e, fix, vel, reset_vel=reset
        )
        st.yaw = att.yaw

    def decide(self, now_us: int) -> None:
        m, st = self.sensors, self.state
        st.battery_v = m.battery_v
        st.health = m.health
        if self.drivers is not None:
            st.health = (m.health & ~SensorDrivers.FAULT_BITS) | self.drivers.faults()
        if self.fc_link is not None:
            st.health = (st.health & ~FC_FAULT_BITS) | self.fc_link.faults(now_us)
        st.health = (st.health & ~IMPACT_BITS) | self.impact.faults(now_us)
        st.gnss_ok = m.gnss_ok
        st.link_rx_us = m.link_rx_us
        st.thrust = self._throttle
        self.setpoint = self.commander.update(now_us, st)

    def control(self) -> None:
        sp, st = self.setpoint, self.state
        fc = self.fc_link
        if sp.motors_cut or not sp.motors_armed or (fc is not None and not fc.armed):
            self.alt_ctrl.reset()
            self.pos_ctrl.reset()
            self._throttle = self._roll_sp = self._pitch_sp = 0
            return
        self._throttle = self.alt_ctrl.update(sp.pos_d, st.pos_d, st.vel_d, sp.vel_d)
        if sp.xy_control:
            self._roll_sp, self._pitch_sp = self.pos_ctrl.update(
                sp.pos_n, sp.pos_e, st.pos_n, st.pos_e, st.yaw, st.vel_n, st.vel_e,
                sp.vel_n, sp.vel_e,
            )  # fmt: skip
        else:
            self.pos_ctrl.reset()
            self._roll_sp = self._pitch_sp = 0

    def output(self, now_us: int = 0) -> None:
        c, sp = self.command, self.setpoint
        c.armed = sp.motors_armed
        c.mode = sp.mode
        c.throttle = self._throttle
        c.roll = self._roll_sp
        c.pitch = self._pitch_sp
        c.yaw = sp.yaw
        if self.fc_link is not None:
            self.fc_link.send(now_us, c)
