"""Every tunable of the firmware, in one place, with the thesis value as its default.

A parameter has a dotted name (``alt_pid.kp``), a default, a unit, an allowed range and the
source of its default. ``Params`` holds one set of values; overrides come as a mapping
(``Params({"alt_pid.kp": 0.04})``) or as TOML text whose tables give the dots::

    [alt_pid]
    kp = 0.04

An unknown name, a value of the wrong type or outside its range raises ``ValueError``
naming it. The values are floats (or ints/bools) for set-up; the flight code converts
the ones it uses to fixed point once, when it is built.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["PARAMS", "RATE_GROUPS", "Param", "Params"]


@dataclass(frozen=True)
class Param:
    """One tunable: its default, unit, allowed range [lo, hi] and where the default is from."""

    name: str
    default: float | int | bool
    unit: str
    lo: float
    hi: float
    source: str

    def check(self, value: Any) -> float | int | bool:
        kind = type(self.default)
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"parameter {self.name}: expected true/false, got {value!r}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"parameter {self.name}: expected a number, got {value!r}")
        if kind is int and value != int(value):
            raise ValueError(f"parameter {self.name}: expected an integer, got {value!r}")
        if not (self.lo <= value <= self.hi) or (isinstance(value, float) and math.isnan(value)):
            raise ValueError(
                f"parameter {self.name}: {value!r} is outside "
                f"[{self.lo:g}, {self.hi:g}] {self.unit}"
            )
        return kind(value)


G = 9.81  # m/s², as the thesis's plant (appendix B)
DEG = math.pi / 180


def _p(name, default, unit, lo, hi, source) -> Param:
    return Param(name, default, unit, lo, hi, source)


_ALL = [
    # -- vehicle (thesis table 3.1, appendix A/B) ------------------------------------------
    _p("vehicle.mass", 0.1913, "kg", 0.01, 10.0, "appendix B (220 g with batteries: §2.3)"),
    _p("vehicle.ixx", 4.190758e-4, "kg·m²", 1e-6, 1.0, "table 3.1"),
    _p("vehicle.iyy", 4.523956e-4, "kg·m²", 1e-6, 1.0, "table 3.1"),
    _p("vehicle.izz", 8.304871e-4, "kg·m²", 1e-6, 1.0, "table 3.1"),
    _p("vehicle.jr", 1.4844e-7, "kg·m²", 0.0, 1e-3, "table 3.1"),
    _p("vehicle.arm", 0.08, "m", 0.01, 1.0, "table 3.1"),
    _p("vehicle.k_t", 1.589, "N/pwm", 0.01, 100.0, "table 3.1, appendix A"),
    _p("vehicle.k_d", 0.09, "N·m/pwm", 0.0, 10.0, "table 3.1, appendix A"),
    _p("vehicle.gravity", G, "m/s²", 9.0, 10.0, "appendix B"),
    # -- altitude controller (table 4.2): error = z − z_sp (NED, positive when too low) -------
    _p("alt_pid.kp", 0.03526, "pwm/m", 0.0, 10.0, "table 4.2"),
    _p("alt_pid.ki", 0.004146, "pwm/(m·s)", 0.0, 10.0, "table 4.2"),
    _p("alt_pid.kd", 0.07363, "pwm/(m/s)", 0.0, 10.0, "table 4.2"),
    _p("alt_pid.i_limit", 0.15, "pwm", 0.0, 1.0, "chosen: integrator share of throttle"),
    _p("alt_pid.out_limit", 0.3, "pwm", 0.0, 1.0, "chosen: correction around hover throttle"),
    _p("alt_pid.d_cutoff_hz", 20.0, "Hz", 0.1, 500.0, "chosen: derivative low-pass"),
    # -- X/Y position controllers (table 4.5): output = pitch/roll setpoint ------------------
    _p("pos_x_pid.kp", 0.016, "rad/m", 0.0, 10.0, "table 4.5"),
    _p("pos_x_pid.ki", 0.0, "rad/(m·s)", 0.0, 10.0, "table 4.5"),
    _p("pos_x_pid.kd", 0.06549, "rad/(m/s)", 0.0, 10.0, "table 4.5"),
    _p("pos_y_pid.kp", 0.022556, "rad/m", 0.0, 10.0, "table 4.5"),
    _p("pos_y_pid.ki", 0.0, "rad/(m·s)", 0.0, 10.0, "table 4.5"),
    _p("pos_y_pid.kd", 0.0732, "rad/(m/s)", 0.0, 10.0, "table 4.5"),
    _p("pos_pid.d_cutoff_hz", 5.0, "Hz", 0.1, 500.0, "chosen: derivative low-pass"),
    # -- angle controllers (table 4.4): output = body rate setpoint ------------------------
    _p("angle_roll_pid.kp", 5.2665, "1/s", 0.0, 100.0, "table 4.4"),
    _p("angle_roll_pid.ki", 0.53648, "1/s²", 0.0, 100.0, "table 4.4"),
    _p("angle_roll_pid.kd", 0.0, "1", 0.0, 100.0, "table 4.4"),
    _p("angle_pitch_pid.kp", 5.0797, "1/s", 0.0, 100.0, "table 4.4"),
    _p("angle_pitch_pid.ki", 0.4539, "1/s²", 0.0, 100.0, "table 4.4"),
    _p("angle_pitch_pid.kd", 0.0, "1", 0.0, 100.0, "table 4.4"),
    _p("angle_yaw_pid.kp", 5.1967, "1/s", 0.0, 100.0, "table 4.4"),
    _p("angle_yaw_pid.ki", 0.48043, "1/s²", 0.0, 100.0, "table 4.4"),
    _p("angle_yaw_pid.kd", 0.0, "1", 0.0, 100.0, "table 4.4"),
    _p("angle_pid.i_limit", 0.5, "rad/s", 0.0, 20.0, "chosen"),
    _p("angle_pid.rate_limit", 3.0, "rad/s", 0.1, 20.0, "chosen: rate setpoint saturation"),
    # -- rate controllers (table 4.3): output = differential PWM ------------------------------
    _p("rate_roll_pid.kp", 0.007877, "pwm/(rad/s)", 0.0, 10.0, "table 4.3"),
    _p("rate_roll_pid.ki", 0.024234, "pwm/rad", 0.0, 10.0, "table 4.3"),
    _p("rate_roll_pid.kd", 0.0, "pwm/(rad/s²)", 0.0, 10.0, "table 4.3"),
    _p("rate_pitch_pid.kp", 0.008786, "pwm/(rad/s)", 0.0, 10.0, "table 4.3"),
    _p("rate_pitch_pid.ki", 0.013915, "pwm/rad", 0.0, 10.0, "table 4.3"),
    _p("rate_pitch_pid.kd", 0.0, "pwm/(rad/s²)", 0.0, 10.0, "table 4.3"),
    _p("rate_yaw_pid.kp", 0.022785, "pwm/(rad/s)", 0.0, 10.0, "table 4.3"),
    _p("rate_yaw_pid.ki", 0.036088, "pwm/rad", 0.0, 10.0, "table 4.3"),
    _p("rate_yaw_pid.kd", 0.0, "pwm/(rad/s²)", 0.0, 10.0, "table 4.3"),
    _p("rate_pid.i_limit", 0.05, "pwm", 0.0, 1.0, "chosen"),
    _p("rate_pid.out_limit", 0.1, "pwm", 0.0, 1.0, "§4.2.4.2 saturation block (value chosen)"),
    # -- limits (§4.2.4, §4.2.8) ------------------------------------------------------------
    _p("limits.tilt_max", 5.0 * DEG, "rad", 0.0, 60.0 * DEG, "§4.2.8: ±5° linearised range"),
    _p("limits.throttle_min", 0.0, "pwm", 0.0, 1.0, "PWM ratio range [0, 1] (eq. 3.9)"),
    _p("limits.throttle_max", 1.0, "pwm", 0.0, 1.0, "PWM ratio range [0, 1] (eq. 3.9)"),
    # -- estimation (eq. 4.3, appendix C/D, table 4.1) ------------------------------------
    _p("est.attitude_filter", 0, "0 compl., 1 Madgwick", 0, 1, "§4.2.3, appendix D"),
    # eq. 4.3 gives α = 0.98 per update; with a physical accelerometer (specific force) that
    # pulls the tilt estimate towards the acceleration within 0.1 s at 500 Hz, and the
    # position loop fails even with perfect sensors (docs/results.md). 0.998 at 500 Hz is
    # a 1 s time constant: long against a manoeuvre's accelerations, short against drift.
    # A 40 s time constant at 500 Hz (dt·α/(1 − α)): an accelerating drone's accelerometer
    # reads thrust plus a little rotor drag, nearly along body z, so a faster filter pulls
    # the tilt estimate towards level and hides the tilt of an acceleration from the
    # position loop; with this drone's rotor drag (plant drag_n_per_mps) 1 s (0.998) let a
    # 2 m/s run-up grow a ±3 m/s oscillation and crash. 40 s is long against a manoeuvre's
    # 10–40 s of acceleration and short against a calibrated gyro's drift.
    _p("est.comp_alpha", 0.99995, "1", 0.0, 1.0, "eq. 4.3 (thesis 0.98; see docs/results.md)"),
    _p("est.madgwick_beta", math.sqrt(3 / 4) * 40 * DEG, "rad/s", 0.0, 10.0, "appendix D.2"),
    _p("est.heading_alpha", 0.98, "1", 0.0, 1.0, "chosen, as eq. 4.3"),
    _p("est.alt_k_pos", 2.0, "1/s", 0.0, 100.0, "chosen: baro correction of altitude"),
    _p("est.alt_k_vel", 1.0, "1/s²", 0.0, 100.0, "chosen: baro correction of climb rate"),
    _p("est.pos_k_pos", 1.5, "1/s", 0.0, 100.0, "chosen: GNSS correction of position"),
    _p("est.pos_k_vel", 0.8, "1/s²", 0.0, 100.0, "chosen: GNSS correction of velocity"),
    _p("est.gnss_delay_ms", 100, "ms", 0, 1000, "table 4.1: NEO-M8 delay"),
    _p("est.baro_lpf_hz", 5.0, "Hz", 0.1, 500.0, "§4.2.3: LPF on the barometer"),
    _p("est.gnss_lpf_hz", 2.0, "Hz", 0.1, 500.0, "§4.2.3: LPF on the GNSS"),
    _p("est.comp_small_angle", False, "bool", 0, 1, "eq. D.2, appendix C: φ̇ = p, θ̇ = q"),
    _p("est.mag_declination", 0.0, "rad", -math.pi, math.pi, "site-dependent (east +)"),
    _p("est.pos_k_gnss_vel", 1.0, "1/s", 0.0, 100.0, "chosen: NAV-PVT velocity term (0 = off)"),
    # impacts (firmware_ref/impact.py): full thrust gives this drone 1/hover ≈ 3.3 g
    _p("est.impact_acc", 39.2, "m/s²", 5.0, 500.0, "chosen: 4 g, above full thrust's 3.3 g"),
    _p("est.impact_hold_ms", 100, "ms", 0, 1000, "chosen: IMPACT_DETECTED after the last spike"),
    _p("est.impact_reconverge_ms", 1000, "ms", 0, 10_000, "chosen: baro alone, raised gains"),
    _p("est.impact_boost", 6.0, "×", 1.0, 20.0, "chosen: baro loop 6× faster re-converging"),
    # -- commander: modes, failsafes ---------------------------------------------------------
    _p("cmd.takeoff_alt", 2.0, "m", 0.3, 100.0, "§4.2.6: climb to −2 m"),
    _p("cmd.max_alt", 30.0, "m", 1.0, 500.0, "chosen: geofence ceiling"),
    _p("cmd.climb_rate", 0.5, "m/s", 0.05, 5.0, "chosen"),
    _p("cmd.land_rate", 0.4, "m/s", 0.05, 5.0, "chosen"),
    _p("cmd.abort_rate", 1.2, "m/s", 0.1, 5.0, "chosen: fast but controlled"),
    _p("cmd.gnss_loss_rate", 0.2, "m/s", 0.05, 5.0, "chosen: slow descent without GNSS"),
    _p("cmd.motor_cut_alt", 0.15, "m", 0.0, 2.0, "chosen: motors cut only near the ground"),
    _p("cmd.landed_speed", 0.1, "m/s", 0.0, 1.0, "chosen: landed detection"),
    _p("cmd.waypoint_radius", 0.3, "m", 0.05, 10.0, "chosen"),
    _p("cmd.mission_speed", 1.0, "m/s", 0.1, 10.0, "chosen: setpoint speed along a path"),
    _p("cmd.link_timeout_ms", 1500, "ms", 100, 60_000, "chosen: no valid ground packet"),
    _p("cmd.link_loss_land_ms", 10_000, "ms", 0, 600_000, "chosen: hold, then land"),
    _p("cmd.gnss_timeout_ms", 1000, "ms", 100, 60_000, "chosen: 10 missed 10 Hz fixes"),
    _p("batt.source", 1, "enum", 0, 1, "1: the FC's voltage (0 V there: no sensor); 0: none"),
    _p("batt.cells", 2, "cells", 1, 6, "2S Li-Po (§2.3.7): the percent in TELEMETRY"),
    _p("cmd.battery_low_v", 6.8, "V", 0.0, 60.0, "2S Li-Po, 3.4 V/cell (§2.3.7)"),
    _p("cmd.battery_critical_v", 6.4, "V", 0.0, 60.0, "2S Li-Po, 3.2 V/cell (§2.3.7)"),
    _p("cmd.battery_debounce_ms", 2000, "ms", 0, 60_000, "chosen: sag under load"),
    _p("cmd.min_alt", 0.5, "m", 0.1, 10.0, "chosen: lowest commanded altitude"),
    _p("cmd.max_radius", 100.0, "m", 1.0, 1000.0, "chosen: horizontal geofence of targets"),
    _p("cmd.landed_time_ms", 1000, "ms", 0, 10_000, "chosen: landed detection hold time"),
    _p("cmd.landed_thrust", 0.8, "× hover", 0.0, 1.5, "chosen: landed: thrust below hover"),
    _p("cmd.auto_disarm_ms", 5000, "ms", 1000, 600_000, "Betaflight auto_disarm_delay (5 s)"),
    # -- barometer driver (MS5611; sensors.md §1) ----------------------------------------------
    _p("baro.osr", 1024, "samples", 256, 4096, "PX4, ArduPilot: OSR 1024 against self-heating"),
    _p("baro.pressure_per_temp", 3, "1", 1, 100, "PX4 MS5611_MEASUREMENT_RATIO (§1.3)"),
    _p("baro.interval_us", 10_000, "µs", 0, 1_000_000, "PX4: 10 ms conversion interval (§1.3)"),
    _p("baro.ground_samples", 50, "samples", 1, 1000, "chosen: 0.7 s; σ/√50 ≈ 1 cm"),
    _p("baro.reinit_after", 10, "failures", 1, 1000, "chosen: reset + PROM re-read"),
    _p("baro.fail_after", 20, "failures", 1, 10_000, "chosen: FAILED after this many in a row"),
    _p("baro.stuck_ms", 2000, "ms", 100, 60_000, "ArduPilot BARO_DATA_CHANGE_TIMEOUT_MS"),
    _p("baro.prom_tries", 3, "reads", 1, 100, "chosen: bad PROM reads before giving up"),
    _p("baro.retry_min_us", 1000, "µs", 1, 10_000_000, "chosen: first back-off after an error"),
    _p("baro.retry_max_us", 100_000, "µs", 1, 10_000_000, "chosen: longest back-off"),
    # -- compass driver (IST8310; sensors.md §2) ----------------------------------------------
    _p("mag.rate_hz", 100, "Hz", 1, 140, "ArduPilot IST8310: a sample every 10 ms (§2.3)"),
    _p("mag.res16", False, "bool", 0, 1, "datasheet 14-bit, 0.3 µT/LSB; PX4 16-bit (§6.2)"),
    _p("mag.axis_x", 1, "±chip axis", -3, 3, "PX4/ArduPilot: body = (x, y, −z) (§2.4)"),
    _p("mag.axis_y", 2, "±chip axis", -3, 3, "PX4/ArduPilot: body = (x, y, −z) (§2.4)"),
    _p("mag.axis_z", -3, "±chip axis", -3, 3, "PX4/ArduPilot: body = (x, y, −z) (§2.4)"),
    _p("mag.off_x", 0.0, "µT", -2500.0, 2500.0, "calibration: no hard iron (body frame)"),
    _p("mag.off_y", 0.0, "µT", -2500.0, 2500.0, "calibration: no hard iron (body frame)"),
    _p("mag.off_z", 0.0, "µT", -2500.0, 2500.0, "calibration: no hard iron (body frame)"),
    _p("mag.m_xx", 1.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_xy", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_xz", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_yx", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_yy", 1.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_yz", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_zx", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_zy", 0.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.m_zz", 1.0, "1", -10.0, 10.0, "calibration: soft iron, identity"),
    _p("mag.check_ms", 100, "ms", 10, 10_000, "PX4 IST8310: a config register every 100 ms"),
    _p("mag.drdy_timeout_ms", 20, "ms", 7, 1000, "chosen: PX4 reads 20 ms after a trigger"),
    _p("mag.fail_ms", 1000, "ms", 10, 60_000, "chosen: no good sample for 1 s: FAILED"),
    # -- GNSS driver (u-blox NEO-M8; sensors.md §3, §4) ----------------------------------------
    _p("gps.baud", 115200, "baud", 4800, 921_600, "PX4: 115200 for M8 and newer (§3.6)"),
    _p("gps.boot_baud", 9600, "baud", 4800, 921_600, "NEO-M8 factory UART1: 9600 8N1 (§3.6)"),
    _p("gps.meas_rate_ms", 100, "ms", 25, 1000, "§2.3: GNSS at 10 Hz (CFG-RATE measRate)"),
    _p("gps.dyn_model", 7, "CFG-NAV5 code", 0, 9, "PX4 GPS_UBX_DYNMODEL: 7 = airborne <2g"),
    _p("gps.nmea_off", True, "bool", 0, 1, "chosen: CFG-MSG rate 0 for the default NMEA set"),
    _p("gps.ack_timeout_ms", 250, "ms", 10, 5000, "PX4 ubx.cpp UBX_CONFIG_TIMEOUT (250 ms)"),
    _p("gps.ack_retries", 3, "tries", 1, 10, "chosen: sends of a CFG message before giving up"),
    _p("gps.probe_timeout_ms", 1200, "ms", 100, 10_000, "chosen: ACK behind a 9600 NMEA epoch"),
    _p("gps.baud_switch_ms", 50, "ms", 0, 1000, "chosen: margin once CFG-PRT and its ACK left"),
    _p("gps.fix_timeout_ms", 300, "ms", 50, 10_000, "chosen: 3 missed 10 Hz solutions"),
    _p("gps.slow_timeout_ms", 2500, "ms", 500, 60_000, "chosen: 1 Hz fixes (NMEA, 1 Hz rate)"),
    _p("gps.reprobe_ms", 3000, "ms", 500, 60_000, "chosen: silence before autobaud again"),
    _p("gps.retry_config_ms", 10_000, "ms", 1000, 600_000, "chosen: UBX retry on NMEA"),
    _p("gps.rx_buffer", 1024, "bytes", 64, 65_536, "chosen: ESP32 UART driver RX ring size"),
    # -- flight-controller link (MSP to Betaflight; protocols.md §1.5, §1.6, §3, §9) --------------
    _p("fc.baud", 115200, "baud", 9600, 2_000_000, "Betaflight MSP default (§3.1)"),
    _p("fc.msp_rate_hz", 100, "Hz", 10, 2000, "Betaflight serial_update_rate_hz default (§9)"),
    _p("fc.request_share", 0.8, "1", 0.1, 1.0, "chosen: requests/s at most this × msp_rate_hz"),
    _p("fc.line_share", 0.5, "1", 0.1, 1.0, "chosen: bytes/s at most this × baud/10"),
    _p("fc.rc_channels", 8, "channels", 5, 18, "AETR + AUX1..4 (MSP_SET_RAW_RC ≤ 18, §3.2)"),
    _p(
        "fc.angle_limit",
        60.0 * DEG,
        "rad",
        5.0 * DEG,
        90.0 * DEG,
        "full stick's angle until a Betaflight reports its angle_limit (default 60°)",
    ),
    _p(
        "fc.yaw_rate_max",
        200.0 * DEG,
        "rad/s",
        10.0 * DEG,
        2000.0 * DEG,
        "full yaw stick, linear, until a Betaflight reports its rates (MSP_RC_TUNING)",
    ),
    _p(
        "fc.yaw_p",
        2.0,
        "1/s",
        0.0,
        20.0,
        "chosen: yaw angle loop on the ESP32 (angle mode's yaw is a rate)",
    ),
    _p("fc.motor_idle", 0.055, "pwm", 0.0, 0.3, "Betaflight dshot_idle_value 5.5 % (§9)"),
    _p("fc.mincheck_us", 1050, "µs", 1000, 1500, "Betaflight min_check (§1.6)"),
    _p(
        "fc.acc_lsb_per_g",
        0,
        "LSB/g",
        0,
        8192,
        "0: learned at rest from the FC's identification (protocol.msp.raw_imu_acc_scales)",
    ),
    _p("fc.scale_tolerance", 0.03, "ratio", 0.005, 0.2, "chosen: 1 g at rest within 3 %"),
    _p("fc.scale_samples", 8, "samples", 2, 100, "chosen: MSP_RAW_IMU replies at rest (~0.7 s)"),
    _p(
        "fc.contact_acc",
        8.0,
        "m/s²",
        1.0,
        100.0,
        "chosen: body-horizontal specific force above this is a contact (free flight: drag only)",
    ),
    _p("fc.poll_motors", False, "bool", 0, 1, "poll MSP_MOTOR (a bench run against a real FC)"),
    _p(
        "fc.reply_timeout_ms",
        100,
        "ms",
        10,
        5000,
        "chosen: a reply is late after 10 serial task runs",
    ),
    _p("fc.lost_ms", 500, "ms", 50, 60_000, "chosen: no valid reply: FC_LINK_LOST"),
    _p(
        "fc.arm_block_ms",
        1000,
        "ms",
        100,
        60_000,
        "chosen: commanded armed, FC not: FC_ARMING_BLOCKED",
    ),
    # -- fleet radio (ESP-NOW; docs/fleet-protocol.md) --------------------------------------------
    _p("fleet.drone_id", 1, "id", 1, 254, "docs/fleet-protocol.md §4.1: drones are 1..254"),
    _p("fleet.insecure", False, "bool", 0, 1, "fly without a fleet key (the well-known key)"),
    _p("fleet.telemetry_hz", 10, "Hz", 1, 50, "docs/fleet-protocol.md §7.1: TELEMETRY 10 Hz"),
    _p("fleet.heartbeat_hz", 1, "Hz", 1, 10, "docs/fleet-protocol.md §7.1: HEARTBEAT 1 Hz"),
    # -- scheduler (§4.2.9: the fastest loop runs at 1 kHz) -----------------------------------
    _p("sched.tick_hz", 1000, "Hz", 100, 10_000, "§4.2.9"),
    _p("sched.fast_hz", 1000, "Hz", 1, 10_000, "chosen: drivers, links"),
    _p("sched.attitude_hz", 500, "Hz", 1, 10_000, "chosen: attitude estimation and loops"),
    _p("sched.control_hz", 100, "Hz", 1, 10_000, "chosen: altitude/position loops"),
    _p("sched.link_hz", 50, "Hz", 1, 10_000, "chosen: setpoints to the FC (MSP RC 50 Hz)"),
    _p("sched.slow_hz", 10, "Hz", 1, 10_000, "chosen: commander, GNSS (10 Hz, §2.3)"),
]

RATE_GROUPS = ("fast", "attitude", "control", "link", "slow")  # in the order they run

PARAMS: dict[str, Param] = {p.name: p for p in _ALL}


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from _flatten(value, name + ".")
        else:
            yield name, value


class Params(Mapping[str, Any]):
    """One set of parameter values: the defaults, with validated overrides."""

    def __init__(self, overrides: Mapping[str, Any] | None = None) -> None:
        self._values: dict[str, Any] = {name: p.default for name, p in PARAMS.items()}
        if overrides:
            self.update(overrides)

    @classmethod
    def from_toml(cls, text: str) -> Params:
        """Parameters from TOML text (tables give the dotted names)."""
        try:
            table = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"parameter file: {exc}") from None
        return cls(dict(_flatten(table)))

    def update(self, overrides: Mapping[str, Any]) -> None:  # type: ignore[override]
        """Apply overrides (flat dotted names, or nested tables); all or nothing."""
        checked = {}
        for name, value in _flatten(overrides):
            spec = PARAMS.get(name)
            if spec is None:
                close = [n for n in PARAMS if n.split(".")[-1] == name.split(".")[-1]][:3]
                hint = f" (did you mean {', '.join(close)}?)" if close else ""
                raise ValueError(f"unknown parameter {name!r}{hint}")
            checked[name] = spec.check(value)
        self._values.update(checked)
        self._check_consistency()

    def _check_consistency(self) -> None:
        v = self._values
        if v["limits.throttle_min"] > v["limits.throttle_max"]:
            raise ValueError("parameter limits.throttle_min is above limits.throttle_max")
        if v["cmd.battery_critical_v"] > v["cmd.battery_low_v"]:
            raise ValueError("parameter cmd.battery_critical_v is above cmd.battery_low_v")

    def __getitem__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def changed(self) -> dict[str, Any]:
        """The values that differ from their defaults."""
        return {n: v for n, v in self._values.items() if v != PARAMS[n].default}

    @property
    def rate_groups(self) -> list[tuple[str, int]]:
        """The scheduler's rate groups, (name, Hz), in run order."""
        return [(name, self._values[f"sched.{name}_hz"]) for name in RATE_GROUPS]

    @property
    def hover_throttle(self) -> float:
        """Per-motor PWM ratio that balances gravity: m·g / (4·kT) (feed-forward, §4.2.4.1)."""
        v = self._values
        return v["vehicle.mass"] * v["vehicle.gravity"] / (4 * v["vehicle.k_t"])
