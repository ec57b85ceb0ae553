"""A ``Firmware`` whose tick runs in C (``firmware_ref/c/firmware.c``): the SIL's
``--firmware c``.

The drivers, the FC link (MSP or MAVLink) and the fleet radio stay Python, run as in
``Firmware.tick``/``acquire``: they fill the :class:`~firmware_ref.firmware.Sensors` that are
copied into the C tick. With an FC link, its attitude (``FcAttitude``: the FC's roll and
pitch, the compass's yaw) is the attitude the C tick uses (``external_attitude``), the
drivers' and the link's faults join the health the C commander sees, and the controllers
wait for the FC to report armed (``fc_gate``). ``commander`` is a proxy onto the C commander
with the methods and properties the radio and the SIL call; ``state``, ``setpoint``,
``command``, ``attitude``, ``scheduler.ticks`` are what ``Firmware`` has.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import ModuleType
from typing import Any

from firmware_ref import commander as cmd
from firmware_ref.commander import Failsafe, Mode, Result
from firmware_ref.drivers.suite import SensorDrivers
from firmware_ref.fc_link import FAULT_BITS as FC_FAULT_BITS
from firmware_ref.firmware import FcCommand, Firmware
from sim_bridge.twin import ctwin

__all__ = ["CCommander", "CFirmware"]


def _opt(x: int | None) -> tuple[bool, int]:
    return (False, 0) if x is None else (True, x)


class CCommander:
    """The C commander (``fw->commander``) behind ``Commander``'s interface: the commands
    (SI forms through the same Q16 conversions as Python's), Result answers, and the
    properties the radio and the SIL read."""

    def __init__(self, twin: ModuleType, c: Any) -> None:
        self._twin, self._lib = twin, twin.lib
        self._c = twin.ffi.addressof(c, "commander")

    def _r(self, code: int) -> Result:
        return Result(int(code))

    # -- commands --------------------------------------------------------------------------
    def arm(self) -> Result:
        return self._r(self._lib.cq_commander_arm(self._c))

    def disarm(self) -> Result:
        return self._r(self._lib.cq_commander_disarm(self._c))

    def land(self) -> Result:
        return self._r(self._lib.cq_commander_land(self._c))

    def abort(self) -> Result:
        return self._r(self._lib.cq_commander_abort(self._c))

    def takeoff_q16(self, alt: int | None = None) -> Result:
        if alt is not None and not cmd._is_q16(alt):
            alt = cmd._BAD
        return self._r(self._lib.cq_commander_takeoff_q16(self._c, *_opt(alt)))

    def takeoff(self, alt: float | None = None) -> Result:
        return self.takeoff_q16(None if alt is None else cmd.si_length(alt))

    def goto_q16(
        self, n: int, e: int, d: int, yaw: int | None = None, speed: int | None = None
    ) -> Result:
        lib = self._lib
        return self._r(lib.cq_commander_goto_q16(self._c, n, e, d, *_opt(yaw), *_opt(speed)))

    def goto(self, n: float, e: float, d: float, yaw: float | None = None,
             speed: float | None = None) -> Result:  # fmt: skip
        m = cmd.si_length
        return self.goto_q16(
            m(n), m(e), m(d), None if yaw is None else cmd.si_angle(yaw),
            None if speed is None else m(speed),
        )  # fmt: skip

    def start_mission(self, mission: str | Sequence[Sequence[float]]) -> Result:
        if isinstance(mission, str):
            names = list(cmd._MISSIONS_Q16)
            index = names.index(mission) if mission in names else -1
            return self._r(self._lib.cq_commander_start_mission_named(self._c, index))
        wps = [tuple(cmd.si_length(x) for x in wp) for wp in mission]
        arr = self._twin.ffi.new("cq_cmd_wp_t[]", [list(wp) for wp in wps] or 1)
        return self._r(self._lib.cq_commander_start_mission_q16(self._c, arr, len(wps)))

    def upload_mission_q16(self, mission: Sequence[Sequence[int]] | None,
                           speed: int | None = None, land: bool = False) -> Result:  # fmt: skip
        wps = [] if mission is None else [list(wp) for wp in mission]
        arr = self._twin.ffi.new("cq_cmd_wp_t[]", wps or 1)
        return self._r(
            self._lib.cq_commander_upload_mission_q16(
                self._c, arr, len(wps), *_opt(speed), bool(land)
            )
        )

    def upload_mission(self, mission: Sequence[Sequence[float]], speed: float | None = None,
                       land: bool = False) -> Result:  # fmt: skip
        wps = [tuple(cmd.si_length(x) for x in wp) for wp in mission]
        return self.upload_mission_q16(wps, None if speed is None else cmd.si_length(speed), land)

    def start_uploaded(self, first: int = cmd.MISSION_RESUME) -> Result:
        return self._r(self._lib.cq_commander_start_uploaded(self._c, first))

    # -- what the radio and the SIL read ---------------------------------------------------
    @property
    def mode(self) -> Mode:
        return Mode(self._c.mode)

    @property
    def failsafe(self) -> Failsafe:
        return Failsafe(self._lib.cq_commander_failsafe(self._c))

    @property
    def detail(self) -> int:
        return int(self._c.detail)

    @property
    def faults(self) -> int:
        return int(self._lib.cq_commander_faults(self._c))

    @property
    def setpoint(self) -> Any:
        return self._c.sp

    @property
    def mission_index(self) -> int:
        return int(self._c.wp_i)

    @property
    def mission_progress(self) -> int:
        return int(self._c.up_next)

    @property
    def mission_count(self) -> int:
        return int(self._c.n_up)


class _CAttitude:
    """The C tick's attitude estimate, read like an estimator's (roll, pitch, yaw, tilt)."""

    def __init__(self, c: Any) -> None:
        self._c = c

    roll = property(lambda self: self._c.roll)
    pitch = property(lambda self: self._c.pitch)
    yaw = property(lambda self: self._c.yaw)
    tilt = property(lambda self: tuple(self._c.tilt))


class _CImpactRange:
    """``Firmware.acquire``'s ``impact.set_range`` onto the C impact monitor."""

    def __init__(self, twin: ModuleType, c: Any) -> None:
        self._lib, self._m = twin.lib, twin.ffi.addressof(c, "impact")

    def set_range(self, full_scale: int | None) -> None:
        self._lib.cq_impact_set_range(self._m, full_scale is not None, full_scale or 0)


class CFirmware:
    """``Firmware(params, hal, fc, fc_protocol, radio, nvs)`` with the tick in C (a
    ``twin`` module of :func:`ctwin.build`, built if None)."""

    def __init__(self, params: Any = None, hal: Any = None, fc: Any = None,
                 fc_protocol: str = "msp", radio: Any = None, nvs: Any = None,
                 twin: ModuleType | None = None) -> None:  # fmt: skip
        self._twin = twin = ctwin.build() if twin is None else twin
        self._py = py = Firmware(params, hal=hal, fc=fc, fc_protocol=fc_protocol, radio=radio,
                                 nvs=nvs)  # fmt: skip
        self._c = c = ctwin.new_firmware(twin, py)
        self._m = twin.ffi.new("cq_sensors_t *")
        self._out = twin.ffi.new("cq_fc_command_t *")
        py.impact = _CImpactRange(twin, c)  # type: ignore[assignment]
        self.params, self.scheduler, self.sensors = py.params, py.scheduler, py.sensors
        self.fc_link, self.radio, self.drivers = py.fc_link, py.radio, py.drivers
        if self.fc_link is not None:
            c.external_attitude = c.fc_gate = True
            self.attitude: Any = self.fc_link.attitude
        else:
            self.attitude = _CAttitude(c)
        self.commander = CCommander(twin, c)
        self.state = c.state
        self.setpoint = c.commander.sp
        self.command = FcCommand()

    def tick(self, now_us: int) -> FcCommand:
        """One tick: the radio and the drivers and FC link in Python, the rest in C."""
        py, s, m, c, fc = self._py, self.scheduler, self.sensors, self._c, self.fc_link
        fast, attitude, control, link, slow = py._due[s.ticks % s.cycle]
        if fast:
            if self.radio is not None:
                self.radio.update(now_us, self)
            if self.drivers is not None or fc is not None:
                py.acquire(now_us)
        if fc is not None:
            att = fc.attitude
            if attitude:  # the compass's yaw (the FC's roll and pitch came with acquire)
                att.update(m.p, m.q, m.r, m.ax, m.ay, m.az, m.mag if m.mag_new else None)
            if control:  # the C tick reads the attitude in its position estimate
                c.roll, c.pitch, c.yaw, c.tilt = att.roll, att.pitch, att.yaw, list(att.tilt)
            c.fc_armed = bool(fc.armed)
        # Only what the C tick reads on this tick crosses the binding: the IMU every tick,
        # a slow sensor's sample with its flag, the rest on the groups that read it.
        cm = self._m
        cm.p, cm.q, cm.r, cm.ax, cm.ay, cm.az = m.p, m.q, m.r, m.ax, m.ay, m.az
        mag_new, baro_new, gnss_new = m.mag_new, m.baro_new, m.gnss_new
        if mag_new:
            cm.mag, cm.mag_new = list(m.mag), True
        if baro_new:
            cm.baro_z, cm.baro_new = m.baro_z, True
        if gnss_new:
            cm.gnss_n, cm.gnss_e, cm.gnss_d = m.gnss_n, m.gnss_e, m.gnss_d
            cm.gnss_vn, cm.gnss_ve, cm.gnss_vd = m.gnss_vn, m.gnss_ve, m.gnss_vd
            cm.gnss_new = True
        if control:
            cm.acc_contact = m.acc_contact
        if slow or gnss_new:
            cm.gnss_ok = m.gnss_ok
        if slow:
            health = m.health
            if self.drivers is not None:
                health = (health & ~SensorDrivers.FAULT_BITS) | self.drivers.faults()
            if fc is not None:
                health = (health & ~FC_FAULT_BITS) | fc.faults(now_us)
            cm.health, cm.battery_v, cm.link_rx_us = health, m.battery_v, m.link_rx_us
        out = self._out
        self._twin.lib.cq_firmware_tick(c, now_us, cm, out)
        if mag_new and not cm.mag_new:  # the C tick used the sample: cleared
            m.mag_new = False
        if baro_new and not cm.baro_new:
            m.baro_new = False
        if gnss_new and not cm.gnss_new:
            m.gnss_new = False
        if control and m.acc_contact and not cm.acc_contact:
            m.acc_contact = False
        k = self.command
        if link:
            k.armed, k.mode, k.throttle = out.armed, out.mode, out.throttle
            k.roll, k.pitch, k.yaw = out.roll, out.pitch, out.yaw
            if fc is not None:
                fc.send(now_us, k)
        s.ticks += 1
        return k
