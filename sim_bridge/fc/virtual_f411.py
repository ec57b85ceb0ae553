"""The virtual GepRC STABLE F411 running Betaflight, behind a UART that speaks MSP (or, as
an FC with a MAVLink receiver, MAVLink).

The ESP32's FC link (``firmware_ref.fc_link``) talks to this object exactly as it would to
the real board: MSP v1/v2 frames over a serial line. The contract between the two is
``/work/notes/issue6-fc-contract.md``; the facts are ``/work/shared/reference/protocols.md``
§1.5, §1.6, §3 and §9. One call of :meth:`VirtualF411.step` is one 1 kHz tick::

    plant truth ─► MPU6000 model ─► attitude estimate ─┐
    UART bytes ─► RX buffer ─► serial task (1 MSP command per run) ─► rcData ─┤
                              replies ◄─ telemetry                           ▼
    arming rules, RX-loss failsafe ─► stick setpoints ─► angle → rate cascade ─► mixer ─► PWM

What is modelled
----------------
- **MSP server.** Answers MSP_API_VERSION, FC_VARIANT, FC_VERSION, BOARD_INFO, BOXIDS,
  BOXNAMES, MODE_RANGES, RX_MAP, STATUS, STATUS_EX, RAW_IMU, ATTITUDE, ANALOG, MOTOR, RC with
  Betaflight's layouts (``protocol.msp`` codecs), in the variant configured (``"4.4"``: API
  1.45, 26 flags, MultiWii-scaled accelerometer; ``"4.5"``: API 1.46, 26 arming-disable
  flags; ``"master"``: API 1.49, CalVer version, 30 flags).
  MSP_SET_RAW_RC is the receiver (RX_MSP): up to 18 channels in raw order, acked with an
  empty reply; more than 18 get ``!``. Every other command gets an error frame ``!`` (a real
  Betaflight knows many more). A reply goes out in the framing of its request (v1, v2, v2 in
  v1, flag echoed); a frame arriving with ``>`` is taken as a reply and answered with nothing.
- **Serial task.** Betaflight's TASK_SERIAL runs at ``serial_update_rate_hz`` (100 Hz) and
  handles ONE complete MSP frame per run per port (``mspSerialProcess`` breaks after a
  command). Bytes read from the UART wait in an RX buffer of ``rx_buffer`` bytes (the F4's
  UART ring, 256); what arrives while it is full is lost (``rx_overruns``). The occupancy
  counted is the complete frames waiting plus the partial frame being received; bytes that
  begin no frame are dropped at once. A client sending more requests per second than the
  task rate sees its replies, and the effect of its RC frames, drift later and later until
  the buffer overflows and frames break (``bad_frames``).
- **MAVLink mode** (``F411Config(protocol="mavlink")``): the same board as an FC that speaks
  MAVLink 2 (INAV, ArduPilot) instead of MSP, through ``protocol.mavlink`` (pymavlink).
  RC_CHANNELS_OVERRIDE is the receiver (raw channels in the RX map's order, AETR): taken
  only from system ``mav_gcs_system_id`` (255, ArduPilot's SYSID_MYGCS rule; others are
  counted in ``overrides_refused``) and addressed to this system and component (or 0);
  "ignore" keeps a channel's last value, "release" leaves it without one. Each serial task
  run handles every complete frame waiting (a MAVLink FC parses its whole buffer), the RX
  buffer limit as with MSP; nothing is answered. Streamed from the FC's own state, each at
  its rate from boot: HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC; base_mode
  MANUAL_INPUT, + SAFETY_ARMED armed, + STABILIZE_ENABLED in ANGLE; system_status STANDBY,
  ACTIVE armed, CRITICAL in a stage-2 failsafe), ATTITUDE 50 Hz (the estimate in rad, the
  chip's rates), SCALED_IMU 50 Hz (the specific force in FRD in mG: level reads zacc =
  −1000, as ArduPilot; rates in mrad/s; int16), SYS_STATUS 2 Hz (gyro and accelerometer
  present and healthy, the battery in mV and cA). Arming, RX loss and the failsafe are the
  MSP model's: overrides stopping is RX loss.
- **Receiver and sticks.** ``rcData`` in internal order (R, P, Y, T, AUX1…) through the RX
  map (AETR default); before the first frame sticks 1500, throttle 885 (``rx_min_usec``),
  aux 1500. A frame is valid when its four flight channels are within 885..2115 µs; an aux
  channel that is missing or out of range keeps its last value. Angle mode (ANGLE box):
  roll setpoint +d·60°, pitch setpoint −d·60° (stick up = nose down), yaw rate +d·200 °/s,
  d = clamp((µs − 1500)/500, −1, 1). Without ANGLE: acro, all three sticks are rates
  (±200 °/s, linear).
- **Arming** (``fc/core.c`` ``updateArmingStatus``, evaluated every tick while disarmed):
  RXLOSS (bit 2), FAILSAFE (1), NOT_DISARMED (3: the RC came back with the arm switch high),
  THROTTLE (7: throttle above ``mincheck``), ANGLE (8: estimated tilt beyond
  ``small_angle``), BOOTGRACE (9: uptime below ``boot_grace_s``), ARM_SWITCH (25 in 4.5, 29
  in master: the switch was high while anything blocked arming; cleared when it goes low).
  The ARM box entering its range arms when no flag is set; leaving it disarms, but only with
  the RC signal present and no stage-2 failsafe active (as ``rc_controls.c``).
- **RX loss and failsafe** (``flight/failsafe.c``, procedure AUTO-LAND). No valid
  MSP_SET_RAW_RC processed for ``rx_loss_ms`` (150 ms, RXLOSS_TRIGGER_INTERVAL): RXLOSS is set
  and stage 1 begins: sticks centred, throttle held at its last value, aux channels held
  (an ARM switch cannot disarm). ``failsafe_delay_s`` (1.5 s) after the last valid frame the
  link is down: armed, stage 2 "LANDING" starts: ANGLE mode forced (level), sticks centred,
  throttle ``failsafe_throttle_us``, FAILSAFE flight mode; it ends in a disarm after
  ``failsafe_off_delay_s`` or when a touchdown is detected. Armed with the throttle low for
  ``failsafe_throttle_low_delay_s`` (10 s) before the link went down, stage 2 disarms at once
  (Betaflight's "JustDisarm"). After a failsafe disarm FAILSAFE blocks arming until the link
  has been back for ``failsafe_recovery_delay_s``; with the switch still high, ARM_SWITCH
  and NOT_DISARMED hold until it goes low. RC back during stage 1: control returns at once
  (RXLOSS clears after the recovery delay); RC back during stage 2 for the recovery delay:
  the failsafe ends and the flight goes on armed.
- **IMU**: an MPU6000-like chip sampled every tick from the plant's truth with the noise
  and delay of thesis table 4.1 (gyro 2.5e-3 rad/s, 3 ms; accelerometer 0.05 m/s², 6 ms;
  amplitude = 2σ; ``sim_bridge.devices.sensor_models.NoisySensors``'s values and seeded
  ``GaussianStream``), quantised to 16.4 LSB per °/s and 2048 LSB/g, saturating at int16,
  in Betaflight's body frame (X forward, Y left, Z up; +1 g on Z when level).
- **Estimation and control**: ``firmware_ref.estimation.make_attitude_estimator`` every
  ``attitude_every`` ticks (100 Hz: Betaflight's ``TASK_ATTITUDE`` runs
  ``imuUpdateAttitude`` at ``TASK_PERIOD_HZ(100)``) on the IMU samples averaged over that
  interval (as Betaflight's IMU task averages the gyro), no magnetometer (yaw integrates the
  gyro from 0 at boot); ``firmware_ref.control.AttitudeController``'s roll and pitch PIDs
  at 500 Hz and ``RateController`` at 1 kHz with the gains of ``firmware_ref.params.Params``;
  the yaw stick is a rate setpoint (Betaflight's angle mode levels roll and pitch only).
- **Sticks** (``fc/rc.c``, ``flight/pid.c``): each stick's deflection through the rate
  profile's curve (``rates``: Betaflight's default ACTUAL, 70 °/s at the centre, 670 °/s at
  full stick) gives the acro and yaw rates; angle mode's angle is ``angle_limit_deg`` times
  the deflection up to 4.4 and times the curve over its full-stick rate from 4.5, as
  Betaflight. MSP_RC_TUNING and MSP_PID_ADVANCED report them. Over MAVLink the sticks are
  those of the FCs that speak it (ArduPilot's STABILIZE, INAV's ANGLE): the angle
  ``angle_limit_deg`` times the deflection, rates 200 °/s times it (``MAVLINK_STICK_RATES``);
  ``rates`` is not used.
- **Motors**: ``firmware_ref.mixer.mix`` in thesis order (m1 front-left, m2 front-right,
  m3 rear-right, m4 rear-left) over the armed output range [idle, 1]: collective
  u = idle + (1 − idle)·clamp((µs − 1050)/950, 0, 1) with idle 0.055 (DShot idle 5.5 %),
  the differential terms unchanged in PWM units. Disarmed: 0. Armed at throttle ≤ mincheck:
  every motor at idle, controllers reset. MSP_MOTOR reports Betaflight QUADX order
  (M1 rear-right, M2 front-right, M3 rear-left, M4 front-left = thesis m3, m2, m4, m1) as
  1000 + 1000·u (µs-like), 0 for motors 5–8.

Telemetry units: MSP_ATTITUDE roll and pitch in 0.1° (pitch positive nose down), yaw whole
degrees 0–359 (heading = the estimate's ψ); MSP_RAW_IMU acc after Betaflight's accelerometer
low-pass (``acc_lpf_hz``, a PT2 at 25 Hz by default, run every tick: ``sensors/
acceleration.c``, 4.5 and master), as the variant sends it for the configured sensor
(``acc_1g``: an MPU6000's 2048 per g raw from 4.5, 2048 / 4 = 512 in 4.4; SITL's 256 either
way), gyro in raw LSB (16.4 per °/s: ``gyroRateDps`` divides by the
sensor's scale in every version), mag 0 (protocol.msp documents each); MSP_ANALOG from the
battery the runner passes to ``step`` (0 V with ``battery_sensor`` off, as SITL).

Simplifications against real Betaflight
---------------------------------------
- Rates: the rate profile's curves and, from 4.5, angle mode through them
  (``protocol.betaflight_rates``), but no RC smoothing or feed-forward; no gyro/D-term
  filters, anti-gravity, TPA, I-term relax; the thesis's PIDs instead of Betaflight's.
  MSP_PID_ADVANCED carries ``angle_limit``; its other fields are zeros. Airmode off: at
  low throttle motors idle and the loops reset.
- Failsafe: stage 1 starts at 150 ms with centred sticks and held throttle (Betaflight
  holds every channel for 300 ms first, then applies ``rxfail`` values, whose default for
  throttle is low, not hold); AUTO-LAND only (no DROP, no GPS rescue, no BOXFAILSAFE
  switch); the touchdown detector (an accelerometer reading of ``landing_jolt_g`` or more
  during stage 2) stands in for the pilot's landing (Betaflight 4.5 disarms on
  ``failsafe_landing_time`` or crash recovery only). A frame with an invalid flight channel
  is ignored as a whole. Disarm by switch is immediate (Betaflight waits a few RC frames).
- Attitude: the thesis's complementary filter (or Madgwick) instead of the Mahony DCM;
  ``attitude_tau_s`` sets its accelerometer time constant to Betaflight's armed
  ``imu_dcm_kp`` (0.25 /s → 4 s); the faster disarmed and reset gains are not modelled.
- Serial: no CLI (``#``), no reboot character, one MSP port, the TX side unlimited (the
  UART's baud rate paces it; Betaflight drops a reply that does not fit its TX buffer).
  The serial task runs ``msp_rate_hz`` times per second, several times in one tick when
  that rate exceeds the tick rate.
- MAVLink: a Betaflight-like FC behind a MAVLink receiver (its arming rules, modes and
  failsafe, not ArduPilot's or INAV's: no MAV_CMD_COMPONENT_ARM_DISARM, no flight-mode
  channel, no RC_OVERRIDE_TIME fallback to a radio); only the messages above, no
  parameters, missions or stream-rate requests; the streams are phase-locked to the
  simulation clock (a real FC's crystal drifts against the ESP32's).
- Per-tick cost: :meth:`VirtualF411.step` is written as one method with the per-tick
  constants precomputed, rcData and what follows from it (box states, stick setpoints, the
  collective) recomputed only when an RC frame or the failsafe's hold changes it, and the
  IMU noise drawn a block at a time; the outputs are bit for bit those of the stage-by-stage
  form (``tests/sim/fc/test_virtual_f411.py`` keeps a 20 s closed-loop digest).
- Boxes: a fixed active set (:data:`F411_BOXES`); only ARM and ANGLE have ranges, no
  MSP_SET_MODE_RANGE / MSP_SET_RX_MAP / MSP_SET_MOTOR / MSP_SET_ARMING_DISABLED.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from firmware_ref import fixed as fx
from firmware_ref.control import AttitudeController, RateController
from firmware_ref.estimation import make_attitude_estimator
from firmware_ref.mixer import mix
from firmware_ref.params import Params
from protocol import msp
from protocol.betaflight_rates import (
    DEFAULT_ANGLE_LIMIT_DEG,
    DEFAULT_RATES,
    RATES_TYPE_ACTUAL,
    AxisRates,
    angle_fraction,
    angle_from_setpoint,
    rc_tuning_fields,
)
from protocol.mavlink import MavlinkCodec, RcOverride, rc_override_channels
from protocol.mavlink import attitude as mav_attitude
from protocol.mavlink import heartbeat as mav_heartbeat
from protocol.mavlink import scaled_imu as mav_scaled_imu
from protocol.mavlink import sys_status as mav_sys_status
from protocol.msp import MspFrame, MspParser, encode_error, encode_payload, encode_response
from protocol.stream import UNKNOWN_START
from sim_bridge.devices.mpu6000 import Mpu6000
from sim_bridge.devices.uart import UartLink
from sim_bridge.fc.motor_order import thesis_to_betaflight
from sim_bridge.world.clock import SimClock

__all__ = [
    "BUILDS",
    "F411_BOXES",
    "PROTOCOLS",
    "VARIANTS",
    "F411Config",
    "SerialPort",
    "StickSetpoint",
    "Variant",
    "VirtualF411",
]

_Q = 65536.0
_F = 1.0 / 65536
_DEG = math.pi / 180.0
_floor = math.floor

# -- Betaflight constants -----------------------------------------------------------------

PWM_RANGE_MIN = 1000
PWM_RANGE_MAX = 2000
PWM_RANGE_MIDDLE = 1500
MAX_SUPPORTED_MOTORS = 8  # MSP_MOTOR always carries 8 values
NON_AUX_CHANNEL_COUNT = 4
ROLL, PITCH, YAW, THROTTLE = 0, 1, 2, 3  # internal channel order (rc_controls.h)
SENSOR_ACC = 1 << 0
SENSOR_GYRO = 1 << 5
CPU_TEMP_C = 40  # an F411 at the bench; the MCU's sensor is not modelled
PID_PROFILE_COUNT = 4  # 4.5 and master
CONTROL_RATE_PROFILE_COUNT = 4
BATTERY_PROFILE_COUNT = 3  # master (API 1.48+)
# ACTUAL with the centre rate equal to the full-stick rate is a straight line: 200 °/s
MAVLINK_STICK_RATES = AxisRates(RATES_TYPE_ACTUAL, rc_rate=20, rate=20, expo=0)
PID_ADVANCED_TAIL = 43  # MSP_PID_ADVANCED bytes after levelAngleLimit (master: 61 in all)

# arming-disable flags shared by 4.5 and master (fc/runtime_config.h, protocols.md §1.6)
ARMING_DISABLED_FAILSAFE = 1 << 1
ARMING_DISABLED_RX_FAILSAFE = 1 << 2
ARMING_DISABLED_NOT_DISARMED = 1 << 3
ARMING_DISABLED_THROTTLE = 1 << 7
ARMING_DISABLED_ANGLE = 1 << 8
ARMING_DISABLED_BOOT_GRACE_TIME = 1 << 9

F411_BOXES: tuple[int, ...] = (
    0,  # ARM
    1,  # ANGLE
    2,  # HORIZON
    6,  # HEADFREE
    27,  # FAILSAFE
    7,  # HEADADJ
    13,  # BEEPER
    19,  # OSD DISABLE
    26,  # BLACKBOX
    30,  # FPV ANGLE MIX
    32,  # CAMERA CONTROL 1
    33,  # CAMERA CONTROL 2
    34,  # CAMERA CONTROL 3
    35,  # FLIP OVER AFTER CRASH
    36,  # PREARM
    39,  # VTX PIT MODE
    45,  # PARALYZE
    48,  # VTX CONTROL DISABLE
    49,  # LAUNCH CONTROL
    51,  # STICK COMMANDS DISABLE
    52,  # BEEPER MUTE
)
"""Permanent ids of the active boxes of an F411 with accelerometer, OSD and DShot and no
baro, compass or GPS, in Betaflight's box-enum order (the flight modes ANGLE, HORIZON,
HEADFREE, FAILSAFE first): the order of MSP_BOXIDS / MSP_BOXNAMES and of the flight-mode
bits of MSP_STATUS (FAILSAFE, permanent id 27, is bit 4)."""


@dataclass(frozen=True)
class Variant:
    """What one Betaflight generation answers to the identification commands."""

    name: str
    api_version: tuple[int, int, int]  # MSP_API_VERSION: protocol, major, minor
    fc_version: tuple[int, int, int]  # 4.x: major, minor, patch; CalVer: year−2000, month, patch
    version_string: str | None  # CalVer builds append it to MSP_FC_VERSION
    arming_flags: tuple[str, ...]  # names of the arming-disable bits (count = len)
    mcu_type_id: int  # BOARD_INFO: 2 = STM32F411 (4.5); master sends 254 (ask MSP2_MCU_INFO)
    raw_acc: bool  # MSP_RAW_IMU acc: accADC raw (4.5 and later) or / the MultiWii scale (4.4)
    status_tail: bool  # master's STATUS adds rate/battery profile counts (API 1.48+)

    @property
    def arm_switch_bit(self) -> int:
        return 1 << self.arming_flags.index("ARM_SWITCH")


VARIANTS: dict[str, Variant] = {
    "4.4": Variant(
        "4.4",
        (0, 1, 45),
        (4, 4, 3),
        None,
        msp.ARMING_DISABLE_FLAG_NAMES_BY_VERSION["4.4"],
        2,
        False,
        False,
    ),
    "4.5": Variant(
        "4.5",
        (0, 1, 46),
        (4, 5, 1),
        None,
        msp.ARMING_DISABLE_FLAG_NAMES_BY_VERSION["4.5"],
        2,
        True,
        False,
    ),
    "master": Variant(
        "master",
        (0, 1, 49),
        (26, 12, 0),
        "2026.12.0-alpha",
        msp.ARMING_DISABLE_FLAG_NAMES_BY_VERSION["2026.12"],
        254,
        True,
        True,
    ),
}
"""The firmware generations :class:`VirtualF411` can present (``F411Config.variant``)."""

PROTOCOLS = ("msp", "mavlink")
"""What the virtual F411 speaks on its UART (``F411Config.protocol``)."""

BUILDS: dict[str, dict[str, Any]] = {
    "4.4": {"variant": "4.4"},
    "4.5": {"variant": "4.5"},
    "master": {"variant": "master"},
    # what a stock SITL answers: master's MSP, a 256-per-g accelerometer, no battery sensor
    "master-sitl": {"variant": "master", "acc_1g": 256, "battery_sensor": False},
}
"""The boards ``--fc-variant`` selects: the firmware generation and its sensors (an F411 with
an MPU6000 and a voltage divider, unless said otherwise)."""


@dataclass(frozen=True)
class F411Config:
    """The virtual F411's Betaflight configuration; defaults as the contract and Betaflight.

    ``mode_ranges`` are (permanent box id, aux channel index, start µs, end µs), the range
    active for start ≤ value < end (µs on the 25 µs step grid, 900..2100).
    ``attitude_tau_s``: the complementary filter's accelerometer time constant (None keeps
    ``est.comp_alpha`` of the parameters). ``protocol`` is ``"msp"`` or ``"mavlink"``; the
    ``mav_*`` fields set the MAVLink mode's identity, the one GCS system whose
    RC_CHANNELS_OVERRIDE it takes (None: any) and its stream rates (Hz).
    """

    variant: str = "4.5"
    msp_rate_hz: float = 100.0  # serial_update_rate_hz
    rx_buffer: int = 256  # bytes (F4 UART RX ring)
    boot_grace_s: float = 5.0  # pwr_on_arm_grace
    angle_limit_deg: int = DEFAULT_ANGLE_LIMIT_DEG  # angle_limit (10..90)
    # the rate profile, roll, pitch, yaw (Betaflight's defaults: ACTUAL 70 / 670 °/s)
    rates: tuple[AxisRates, AxisRates, AxisRates] = (DEFAULT_RATES,) * 3
    motor_idle: float = 0.055  # dshot_idle_value 5.5 %
    mincheck_us: int = 1050  # min_check
    rx_min_us: int = 885  # rx_min_usec: valid pulse range
    rx_max_us: int = 2115  # rx_max_usec
    small_angle_deg: float = 25.0  # small_angle
    rx_loss_ms: int = 150  # RXLOSS_TRIGGER_INTERVAL
    failsafe_delay_s: float = 1.5  # failsafe_delay 15
    failsafe_recovery_delay_s: float = 0.5  # failsafe_recovery_delay 5
    # below the plant's hover (stick ≈ 1291): the collective of a steady 1 m/s descent
    # against the plant's 0.1 N/(m/s) drag (hover − 0.1 N/(4·kT))
    failsafe_throttle_us: int = 1275
    failsafe_off_delay_s: float = 60.0  # failsafe_landing_time (4.5; older failsafe_off_delay)
    failsafe_throttle_low_delay_s: float = 10.0  # failsafe_throttle_low_delay 100
    landing_jolt_g: float = 2.0  # touchdown: |acc| at or above this during stage 2
    imu_noise_scale: float = 1.0  # × table 4.1 amplitudes
    # the accelerometer's acc_1G: 2048 (MPU6000 at ±16 g), 256 (SITL's virtual sensor)
    acc_1g: int = 2048
    # acc_lpf_hz: Betaflight's PT2 on accADC at the sample rate, before MSP_RAW_IMU (0: off)
    acc_lpf_hz: float = 25.0
    battery_sensor: bool = True  # False: no voltage divider (SITL): MSP_ANALOG reports 0 V
    attitude_tau_s: float | None = 4.0  # 1 / imu_dcm_kp (0.25 /s, armed)
    angle_every: int = 2  # ticks per angle-loop update (500 Hz)
    attitude_every: int = 10  # ticks per attitude estimate (Betaflight TASK_ATTITUDE, 100 Hz)
    rcmap: tuple[int, ...] = msp.DEFAULT_RCMAP  # AETR1234
    mode_ranges: tuple[tuple[int, int, int, int], ...] = ((0, 0, 1700, 2100), (1, 1, 1700, 2100))
    boxes: tuple[int, ...] = F411_BOXES
    # the serial protocol: "msp" (Betaflight's MSP server) or "mavlink" (see the module doc)
    protocol: str = "msp"
    mav_system_id: int = 1  # SYSID_THISMAV
    mav_component_id: int = 1  # MAV_COMP_ID_AUTOPILOT1
    mav_gcs_system_id: int | None = 255  # SYSID_MYGCS: overrides from it only (None: any)
    mav_heartbeat_hz: float = 1.0
    mav_attitude_hz: float = 50.0
    mav_imu_hz: float = 50.0  # SCALED_IMU
    mav_sys_status_hz: float = 2.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"F411 variant {self.variant!r}: choose from {', '.join(VARIANTS)}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(
                f"F411 config protocol: {self.protocol!r}; choose from {', '.join(PROTOCOLS)}"
            )
        ids = [("mav_system_id", self.mav_system_id), ("mav_component_id", self.mav_component_id)]
        if self.mav_gcs_system_id is not None:
            ids.append(("mav_gcs_system_id", self.mav_gcs_system_id))
        for name, v in ids:
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
                raise ValueError(f"F411 config {name}: {v!r} is not a MAVLink id 1..255")
        positive = ("msp_rate_hz", "failsafe_delay_s", "landing_jolt_g", "mav_heartbeat_hz",
                    "mav_attitude_hz", "mav_imu_hz", "mav_sys_status_hz")  # fmt: skip
        non_negative = ("boot_grace_s", "failsafe_recovery_delay_s", "failsafe_off_delay_s",
                        "failsafe_throttle_low_delay_s", "imu_noise_scale",
                        "acc_lpf_hz")  # fmt: skip
        for name in positive + non_negative:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"F411 config {name}: expected a finite number, got {v!r}")
            if v <= 0 if name in positive else v < 0:
                kind = "positive" if name in positive else "non-negative"
                raise ValueError(f"F411 config {name}: must be {kind}, got {v!r}")
        a = self.angle_limit_deg
        if isinstance(a, bool) or not isinstance(a, int) or not 10 <= a <= 90:
            raise ValueError(f"F411 config angle_limit_deg: {a!r} is not an int 10..90")
        if len(self.rates) != 3 or not all(isinstance(r, AxisRates) for r in self.rates):
            raise ValueError(f"F411 config rates: {self.rates!r} is not 3 AxisRates")
        if len({r.rates_type for r in self.rates}) != 1:
            raise ValueError("F411 config rates: one rates_type for all axes")
        if self.acc_1g not in (256, 512, 1024, 2048, 4096):
            raise ValueError(f"F411 config acc_1g: {self.acc_1g!r} is not a sensor scale")
        if not 0.0 <= self.motor_idle < 1.0:
            raise ValueError(f"F411 config motor_idle: {self.motor_idle!r} is not in [0, 1)")
        if not 0.0 < self.small_angle_deg <= 180.0:
            raise ValueError(
                f"F411 config small_angle_deg: {self.small_angle_deg!r} not in (0, 180]"
            )
        if not 8 <= self.rx_buffer <= 1 << 20:
            raise ValueError(f"F411 config rx_buffer: {self.rx_buffer!r} bytes not in 8..2^20")
        if not PWM_RANGE_MIN <= self.mincheck_us < PWM_RANGE_MAX:
            raise ValueError(f"F411 config mincheck_us: {self.mincheck_us!r} not in 1000..1999")
        if not 0 < self.rx_min_us < self.rx_max_us <= 0xFFFF:
            raise ValueError(
                f"F411 config rx_min_us/rx_max_us: {self.rx_min_us!r}..{self.rx_max_us!r}"
            )
        if not isinstance(self.rx_loss_ms, int) or self.rx_loss_ms <= 0:
            raise ValueError(f"F411 config rx_loss_ms: {self.rx_loss_ms!r} is not a positive int")
        if not 0 <= self.failsafe_throttle_us <= PWM_RANGE_MAX:
            raise ValueError(
                f"F411 config failsafe_throttle_us: {self.failsafe_throttle_us!r} not in 0..2000"
            )
        if self.attitude_tau_s is not None and not self.attitude_tau_s > 0:
            raise ValueError(f"F411 config attitude_tau_s: {self.attitude_tau_s!r} is not > 0")
        for name in ("angle_every", "attitude_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"F411 config {name}: {v!r} is not an int >= 1")
        if sorted(self.rcmap) != list(range(msp.RX_MAPPABLE_CHANNEL_COUNT)):
            raise ValueError(f"F411 config rcmap: {self.rcmap!r} is not a permutation of 0..7")
        if len(set(self.boxes)) != len(self.boxes) or not {0, 1} <= set(self.boxes):
            raise ValueError(f"F411 config boxes: {self.boxes!r} must hold ARM 0 and ANGLE 1 once")
        unknown = [b for b in self.boxes if b not in msp.BOX_NAMES]
        if unknown:
            raise ValueError(f"F411 config boxes: unknown permanent id {unknown[0]!r}")
        if len(self.mode_ranges) > msp.MAX_MODE_ACTIVATION_CONDITION_COUNT:
            raise ValueError(f"F411 config mode_ranges: more than 20 ({len(self.mode_ranges)})")
        for entry in self.mode_ranges:
            box, aux, start, end = entry
            ok = (
                box in self.boxes
                and 0 <= aux < msp.MAX_SUPPORTED_RC_CHANNEL_COUNT - NON_AUX_CHANNEL_COUNT
                and msp.CHANNEL_RANGE_MIN <= start < end <= msp.CHANNEL_RANGE_MAX
                and start % 25 == 0
                and end % 25 == 0
            )
            if not ok:
                raise ValueError(f"F411 config mode_ranges: bad range {entry!r}")

    @property
    def variant_info(self) -> Variant:
        return VARIANTS[self.variant]


class StickSetpoint(NamedTuple):
    """What the sticks ask for this tick. In angle mode ``roll``/``pitch`` are angles (rad,
    FRD: roll + right wing down, pitch + nose up), else body rates (rad/s); ``yaw`` is always
    a rate (rad/s, + clockwise from above); ``throttle`` the collective PWM ratio (0 when
    disarmed)."""

    angle_mode: bool
    roll: float
    pitch: float
    yaw: float
    throttle: float


class SerialPort(Protocol):
    """The FC's end of the serial line: a ``firmware_ref.hal.Uart``'s read and write."""

    def read(self, max_bytes: int = 4096) -> bytes: ...

    def write(self, data: bytes) -> Any: ...


# Q16 FRD from the chip's LSB (FLU): rad/s per LSB and m/s² per LSB, times 2^16
_GYRO_Q16 = _DEG / Mpu6000.GYRO_LSB_PER_DPS * _Q
_ACC_Q16 = Mpu6000.STANDARD_GRAVITY / Mpu6000.ACC_LSB_PER_G * _Q

# failsafe phases (flight/failsafe.h, the ones this model passes through)
IDLE = "IDLE"
LANDING = "LANDING"
RX_LOSS_MONITORING = "RX_LOSS_MONITORING"

# what the failsafe does to the sticks of the last valid frame
_RC_LIVE = 0
_RC_STAGE1 = 1  # sticks centred, throttle and aux held
_RC_LANDING = 2  # sticks centred, the failsafe throttle

_MOTORS_OFF = (0.0, 0.0, 0.0, 0.0)
_I32_MIN = fx.INT32_MIN
_I32_MAX = fx.INT32_MAX


def _box_active(ranges: Sequence[tuple[int, int, int, int]], rc: Sequence[int]) -> bool:
    """Whether any of a box's mode ranges holds its aux channel of ``rc`` (rcData)."""
    for _, aux, start, end in ranges:
        value = rc[NON_AUX_CHANNEL_COUNT + aux]
        value = min(max(value, msp.CHANNEL_RANGE_MIN), msp.CHANNEL_RANGE_MAX - 1)
        if start <= value < end:
            return True
    return False


def _stick(us: int) -> float:
    """A stick's deflection in [−1, 1] from its µs."""
    d = (us - PWM_RANGE_MIDDLE) / 500.0
    return -1.0 if d < -1.0 else 1.0 if d > 1.0 else d


def _msp_size(frame: MspFrame) -> int:
    return len(frame.raw)


def _mavlink_size(msg: Any) -> int:
    return len(msg.get_msgbuf())


def _clamp_round(x: float, lo: int, hi: int) -> int:
    v = round(x) if math.isfinite(x) else 0
    return lo if v < lo else hi if v > hi else v


def _int16(x: float) -> int:
    return _clamp_round(x, -32768, 32767)


class VirtualF411:
    """A GepRC F411 running Betaflight, behind ``uart`` (anything with ``read(max_bytes)``
    and ``write(data)``: a ``sim_bridge.devices.uart`` end, a pty, a socket wrapper).

    ``params`` gives the PID gains and the estimator (``firmware_ref.params``), ``config`` the
    Betaflight set-up (:class:`F411Config`), ``seed`` the IMU noise, ``tick_us`` the interval
    between :meth:`step` calls (the PID loop period). The FC boots at the first ``step``.
    """

    def __init__(
        self,
        uart: SerialPort,
        params: Params | None = None,
        config: F411Config | None = None,
        seed: int = 0,
        tick_us: int = 1000,
    ) -> None:
        if not isinstance(tick_us, int) or isinstance(tick_us, bool) or tick_us <= 0:
            raise ValueError(f"tick_us {tick_us!r} is not a positive integer")
        self.uart = uart
        self.params = params = params if params is not None else Params()
        self.config = cfg = config if config is not None else F411Config()
        self.variant = cfg.variant_info
        self.tick_us = tick_us
        self.imu = Mpu6000(seed, cfg.imu_noise_scale, tick_us)
        # MSP_RAW_IMU acc per chip LSB: the sensor's acc_1G over the chip model's 2048, and up
        # to 4.4 the MultiWii scale (msp.c: 8 if acc_1G > 2048, 4 if > 1024, 2 if >= 512)
        a1g = cfg.acc_1g
        wii = 1 if self.variant.raw_acc else (8 if a1g > 2048 else 4 if a1g > 1024 else
                                               2 if a1g >= 512 else 1)  # fmt: skip
        self._acc_out = a1g / Mpu6000.ACC_LSB_PER_G / wii
        # pt2FilterGain: a PT1 gain at f·1.553773974 (the −3 dB correction), then two stages
        if cfg.acc_lpf_hz > 0:
            omega = 2.0 * math.pi * cfg.acc_lpf_hz * 1.553773974 * tick_us * 1e-6
            self._acc_lpf_k = omega / (omega + 1.0)
        else:
            self._acc_lpf_k = 1.0
        g1 = float(Mpu6000.ACC_LSB_PER_G)  # level at rest, chip LSB
        self._acc_lpf = [[0.0, 0.0, g1], [0.0, 0.0, g1]]  # stage 1, stage 2
        est_dt = tick_us * cfg.attitude_every
        est_params = params
        if cfg.attitude_tau_s is not None:
            alpha = cfg.attitude_tau_s / (cfg.attitude_tau_s + est_dt * 1e-6)
            est_params = Params({**dict(params), "est.comp_alpha": alpha})
        self.estimator = make_attitude_estimator(est_params, est_dt)
        self.angle_loop = AttitudeController(params, tick_us * cfg.angle_every)
        self.rate_loop = RateController(params, tick_us)
        self._idle_q = fx.from_float(cfg.motor_idle)
        self._span_q = fx.ONE - self._idle_q
        self._motors_idle = (self._idle_q * _F,) * 4
        self._angle_every = cfg.angle_every
        self._cos_small = math.cos(cfg.small_angle_deg * _DEG)
        self._angle_limit = cfg.angle_limit_deg * _DEG
        if cfg.protocol == "mavlink":  # a MAVLink FC's sticks: linear (see the module doc)
            self._rates = (MAVLINK_STICK_RATES,) * 3
            self._angle_from_setpoint = False
        else:
            self._rates = cfg.rates
            self._angle_from_setpoint = angle_from_setpoint(self.variant.api_version[1:])
        self._arm_ranges = [r for r in cfg.mode_ranges if r[0] == msp.BOX_IDS["ARM"]]
        self._angle_ranges = [r for r in cfg.mode_ranges if r[0] == msp.BOX_IDS["ANGLE"]]
        self._box_bit = {box: 1 << i for i, box in enumerate(cfg.boxes)}
        self._serial_period_us = 1e6 / cfg.msp_rate_hz
        # per-tick constants (the same float products the rules are written with)
        self._rx_loss_us = cfg.rx_loss_ms * 1000
        self._fs_delay_us = cfg.failsafe_delay_s * 1e6
        self._recovery_us = cfg.failsafe_recovery_delay_s * 1e6
        self._throttle_low_delay_us = cfg.failsafe_throttle_low_delay_s * 1e6
        self._boot_grace_us = cfg.boot_grace_s * 1e6
        self._acc_k = _ACC_Q16 / cfg.attitude_every  # the estimator's input: mean acc, Q16
        self._attitude_every = cfg.attitude_every
        self._rate_updates = (self.rate_loop.roll.update, self.rate_loop.pitch.update,
                              self.rate_loop.yaw.update)  # fmt: skip
        self._handlers = {
            msp.MSP_API_VERSION: self._api_version,
            msp.MSP_FC_VARIANT: self._fc_variant,
            msp.MSP_FC_VERSION: self._fc_version,
            msp.MSP_BOARD_INFO: self._board_info,
            msp.MSP_BOXIDS: self._boxids,
            msp.MSP_BOXNAMES: self._boxnames,
            msp.MSP_MODE_RANGES: self._mode_ranges,
            msp.MSP_RX_MAP: self._rx_map,
            msp.MSP_RC_TUNING: self._rc_tuning,
            msp.MSP_PID_ADVANCED: self._pid_advanced,
            msp.MSP_STATUS: self._status,
            msp.MSP_STATUS_EX: self._status_ex,
            msp.MSP_RAW_IMU: self._raw_imu,
            msp.MSP_ATTITUDE: self._attitude,
            msp.MSP_ANALOG: self._analog,
            msp.MSP_MOTOR: self._motor,
            msp.MSP_RC: self._rc,
            msp.MSP_SET_RAW_RC: self._set_raw_rc,
        }
        # serial port
        self.mav: MavlinkCodec | None = None
        if cfg.protocol == "mavlink":
            self.mav = MavlinkCodec(cfg.mav_system_id, cfg.mav_component_id)
            self.parser: MspParser | MavlinkCodec = self.mav
            self._frame_size = _mavlink_size
            self._streams = [  # [next due µs, period µs, encoder]
                [0.0, 1e6 / cfg.mav_heartbeat_hz, self._mav_heartbeat],
                [0.0, 1e6 / cfg.mav_attitude_hz, self._mav_attitude],
                [0.0, 1e6 / cfg.mav_imu_hz, self._mav_scaled_imu],
                [0.0, 1e6 / cfg.mav_sys_status_hz, self._mav_sys_status],
            ]
            self._next_stream_us = 0.0
            self.overrides_refused = 0  # from a system other than the GCS, or not for us
            self.gcs_heartbeats = 0
            self.mav_ignored = 0  # other messages (no reply: a real FC knows many more)
        else:
            self.parser = MspParser.for_flight_controller()
            self._frame_size = _msp_size
        self._acks: dict[tuple[int, int, int, bool], bytes] = {}
        self._queue: deque[tuple[Any, int, int]] = deque()  # complete frames, arrival µs, bytes
        self._queued_bytes = 0
        self.commands_processed = 0
        self.errors_sent = 0
        self.max_queue_depth = 0
        self.rx_overruns = 0
        self.rc_frames = 0
        self.last_rc_us: int | None = None
        self.last_command_delay_us = 0
        # receiver: raw channels of the last valid frame, rcData in internal order
        n = msp.MAX_SUPPORTED_RC_CHANNEL_COUNT
        self._raw = [PWM_RANGE_MIDDLE] * n
        self._raw[cfg.rcmap[THROTTLE]] = cfg.rx_min_us
        self._rc_new = False  # a valid frame processed since the last tick
        # rcData and what follows from it alone, composed again only when the raw channels
        # or the failsafe's hold on them change (see _compose_rc)
        self._stick_memo: tuple[Any, ...] = (None, None, None)
        self._compose_rc(_RC_LIVE)
        # failsafe (failsafe.c state)
        self._valid_rx_at: int | None = None  # validRxDataReceivedAt
        self._rx_failed_at: int | None = None  # validRxDataFailedAt
        self._link_up = False  # rxLinkState
        self._phase = IDLE
        self._failsafe_active = False
        self._failsafe_mode = False  # FAILSAFE_MODE flight mode
        self._landing_deadline_us = 0
        self._throttle_low_until_us = 0  # throttleLowPeriod
        self._receiving_period_us = 0  # receivingRxDataPeriod
        # arming and modes
        self._flags = ARMING_DISABLED_BOOT_GRACE_TIME | ARMING_DISABLED_RX_FAILSAFE
        self._had_rx = False
        self.armed = False
        self._angle_mode = False
        # time
        self._boot_us: int | None = None
        self._now_us = 0
        self._next_serial_us = 0.0
        self._ticks = 0
        # control
        self._acc_sum = [0, 0, 0]
        self._gyro_sum = [0, 0, 0]
        self._n_sum = 0
        self._rate_sp = (0, 0, 0)
        self._angle_clean = True  # the angle loop is as reset left it
        self._loops_clean = True  # both loops too, and the rate setpoint zero
        self.motors = _MOTORS_OFF
        self._battery: Sequence[float] = (0.0, 0.0, 0.0)

    # -- the tick --------------------------------------------------------------------------

    def step(
        self,
        now_us: int,
        rates_body: Sequence[float],
        specific_force_body: Sequence[float],
        battery: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> tuple[float, float, float, float]:
        """One tick at ``now_us``: IMU sample from the plant's body rates (rad/s, FRD) and
        specific force (m/s², FRD), the serial task when due, RX loss and failsafe, arming,
        the cascade and the mixer (and, in MAVLink mode, the streams due). ``battery`` is
        (volts, amps, mAh drawn) for MSP_ANALOG and SYS_STATUS. Returns the motors' PWM
        ratios (m1..m4, thesis order, in [0, 1])."""
        # One method on purpose: at 1 kHz in a Python SIL, the calls and attribute look-ups
        # of a method per stage cost more than the arithmetic (see _compose_rc for what is
        # cached between RC frames).
        if self._boot_us is None:
            self._boot_us = now_us
            self._next_serial_us = float(now_us)
        elif now_us < self._now_us:
            raise ValueError(f"time went back from {self._now_us} to {now_us} µs")
        self._now_us = now_us
        self._battery = battery  # read by MSP_ANALOG, within this call
        imu = self.imu
        imu.sample(rates_body, specific_force_body)
        a0, a1, a2 = imu.acc
        k = self._acc_lpf_k
        s1, s2 = self._acc_lpf
        v = s1[0] = s1[0] + k * (a0 - s1[0])
        s2[0] += k * (v - s2[0])
        v = s1[1] = s1[1] + k * (a1 - s1[1])
        s2[1] += k * (v - s2[1])
        v = s1[2] = s1[2] + k * (a2 - s1[2])
        s2[2] += k * (v - s2[2])
        data = self.uart.read(4096)
        if data:
            self._receive(data)
        if now_us >= self._next_serial_us:
            while now_us >= self._next_serial_us:
                self._next_serial_us += self._serial_period_us
                if self.mav is None:
                    self._serial_task(now_us)
                else:
                    self._mavlink_task()
        if self.mav is not None and now_us >= self._next_stream_us:
            self._mav_streams(now_us)

        # rx.c and failsafe.c's link bookkeeping
        valid_at = self._valid_rx_at
        if self._rc_new:
            self._valid_rx_data(now_us)
            rx_signal = True
        elif (
            valid_at is not None
            and now_us - valid_at <= self._rx_loss_us
            and now_us - valid_at <= self._fs_delay_us
        ):
            rx_signal = True  # receiving: nothing to do
        else:
            rx_signal = self._rx_failing(now_us)

        # the failsafe (its throttle-low test sees the previous tick's rcData)
        if self._phase == IDLE:
            if not self.armed:
                self._throttle_low_until_us = 0
            else:
                if not self._thr_low:
                    self._throttle_low_until_us = now_us + self._throttle_low_delay_us
                if not self._link_up:
                    self._failsafe_begins(now_us)
        else:
            self._update_failsafe(now_us)

        # this tick's rcData: the last valid frame, with stage 1 or stage 2 applied
        if self._phase == LANDING:
            kind = _RC_LANDING
        elif rx_signal or self._valid_rx_at is None:
            kind = _RC_LIVE
        else:
            kind = _RC_STAGE1
        if kind != self._rc_kind or self._rc_dirty:
            self._compose_rc(kind)

        # arming
        if self.armed:
            if not self._arm_box and rx_signal and not self._failsafe_active:
                self._disarm()
        else:
            self._update_arming(now_us, rx_signal)
        angle = self._angle_mode = self._angle_box or self._failsafe_active

        # estimation: FLU chip axes to FRD, Q16; the estimator on the interval's mean
        g0, g1, g2 = imu.gyro
        p = _floor(g0 * _GYRO_Q16 + 0.5)
        q = _floor(-g1 * _GYRO_Q16 + 0.5)
        r = _floor(-g2 * _GYRO_Q16 + 0.5)
        gs, acs = self._gyro_sum, self._acc_sum
        gs[0] += p
        gs[1] += q
        gs[2] += r
        acs[0] += a0  # imu.acc, unpacked above
        acs[1] += -a1
        acs[2] += -a2
        n = self._n_sum = self._n_sum + 1
        if n >= self._attitude_every:
            k = self._acc_k
            self.estimator.update(
                round(gs[0] / n), round(gs[1] / n), round(gs[2] / n),
                _floor(acs[0] * k + 0.5), _floor(acs[1] * k + 0.5), _floor(acs[2] * k + 0.5),
            )  # fmt: skip
            gs[0] = gs[1] = gs[2] = acs[0] = acs[1] = acs[2] = 0
            self._n_sum = 0

        # control
        ticks = self._ticks
        self._ticks = ticks + 1
        if not self.armed:
            self.motors = _MOTORS_OFF
            return _MOTORS_OFF
        if self._thr_low:  # armed at throttle <= mincheck: idle, loops reset (airmode off)
            if not self._loops_clean:
                self._reset_loops()
            self.motors = self._motors_idle
            return self._motors_idle
        if ticks % self._angle_every == 0:
            sq = self._sp_q
            if angle:
                est = self.estimator
                al = self.angle_loop
                self._rate_sp = (al.roll.update(sq[0], est.roll), al.pitch.update(sq[1], est.pitch),
                                 sq[4])  # fmt: skip
                self._angle_clean = False
            else:
                if not self._angle_clean:
                    self.angle_loop.reset()
                    self._angle_clean = True
                self._rate_sp = (sq[2], sq[3], sq[4])
        self._loops_clean = False
        roll_update, pitch_update, yaw_update = self._rate_updates
        p_sp, q_sp, r_sp = self._rate_sp
        span = self._span_q
        # fixed.div(Δ, span) written out (span > 0: the quotient truncates toward zero by
        # the numerator's sign), saturated to int32 as div does
        x = roll_update(p_sp, p) << 16
        dr = x // span if x >= 0 else -(-x // span)
        x = pitch_update(q_sp, q) << 16
        dp = x // span if x >= 0 else -(-x // span)
        x = yaw_update(r_sp, r) << 16
        dy = x // span if x >= 0 else -(-x // span)
        if not (_I32_MIN <= dr <= _I32_MAX and _I32_MIN <= dp <= _I32_MAX
                and _I32_MIN <= dy <= _I32_MAX):  # fmt: skip
            dr, dp, dy = fx.sat(dr), fx.sat(dp), fx.sat(dy)
        m1, m2, m3, m4 = mix(self._t_q, dr, dp, dy)
        # the mix over [idle, 1]: idle + fixed.mul(span, m), which cannot saturate (m and
        # span are within [0, 1])
        idle = self._idle_q
        m = self.motors = (
            (idle + ((span * m1 + 32768) >> 16)) * _F,
            (idle + ((span * m2 + 32768) >> 16)) * _F,
            (idle + ((span * m3 + 32768) >> 16)) * _F,
            (idle + ((span * m4 + 32768) >> 16)) * _F,
        )
        return m

    # -- serial --------------------------------------------------------------------------

    def _receive(self, data: bytes) -> None:
        room = self.config.rx_buffer - self._queued_bytes - self.parser.pending
        if len(data) > room:
            self.rx_overruns += len(data) - max(room, 0)
            data = data[: max(room, 0)]
            if not data:
                return
        now = self._now_us
        size = self._frame_size
        for frame in self.parser.feed(data):
            n = size(frame)
            self._queue.append((frame, now, n))
            self._queued_bytes += n
        if len(self._queue) > self.max_queue_depth:
            self.max_queue_depth = len(self._queue)

    def _serial_task(self, now_us: int) -> None:
        """One run of TASK_SERIAL: at most one MSP frame handled."""
        if not self._queue:
            return
        frame, arrived, size = self._queue.popleft()
        self._queued_bytes -= size
        self.commands_processed += 1
        self.last_command_delay_us = now_us - arrived
        if frame.direction != msp.DIR_REQUEST:
            return  # a reply to the FC (MSP_PACKET_REPLY): nothing to answer
        handler = self._handlers.get(frame.cmd)
        payload = None if handler is None else handler(frame)
        opts = {"flag": frame.flag, "v2_in_v1": frame.v2_in_v1}
        if payload is None:
            self.errors_sent += 1
            self.uart.write(encode_error(frame.cmd, frame.version, **opts))
        elif payload:
            self.uart.write(encode_response(frame.cmd, payload, frame.version, **opts))
        else:  # an ack (MSP_SET_RAW_RC 50 times a second): the same bytes every time
            key = (frame.cmd, frame.version, frame.flag, frame.v2_in_v1)
            ack = self._acks.get(key)
            if ack is None:
                ack = self._acks[key] = encode_response(frame.cmd, b"", frame.version, **opts)
            self.uart.write(ack)

    # -- MAVLink (F411Config.protocol "mavlink") -------------------------------------------

    def _mavlink_task(self) -> None:
        """One serial task run: every complete MAVLink frame waiting is handled (a MAVLink
        FC parses what its UART holds; nothing is answered)."""
        now_us = self._now_us
        queue = self._queue
        while queue:
            msg, arrived, size = queue.popleft()
            self._queued_bytes -= size
            self.commands_processed += 1
            self.last_command_delay_us = now_us - arrived
            name = msg.get_type()
            if name == "RC_CHANNELS_OVERRIDE":
                self._rc_override(msg)
            elif name == "HEARTBEAT":
                self.gcs_heartbeats += 1
            else:
                self.mav_ignored += 1

    def _rc_override(self, msg: Any) -> None:
        """RC_CHANNELS_OVERRIDE as the receiver: accepted from the GCS system only (ArduPilot's
        SYSID_MYGCS rule) and addressed to this FC; "ignore" keeps a channel's last value,
        "release" hands it back to a radio this FC does not have (no value)."""
        cfg = self.config
        gcs = cfg.mav_gcs_system_id
        if (
            (gcs is not None and msg.get_srcSystem() != gcs)
            or msg.target_system not in (0, cfg.mav_system_id)
            or msg.target_component not in (0, cfg.mav_component_id)
        ):
            self.overrides_refused += 1
            return
        raw = self._raw
        channels = [
            raw[i] if v is RcOverride.IGNORE else 0 if v is RcOverride.RELEASE else v
            for i, v in enumerate(rc_override_channels(msg))
        ]
        self._rc_frame(channels)

    def _mav_streams(self, now_us: int) -> None:
        """The streams due at this tick, each once (a late tick does not send a burst)."""
        out = []
        for stream in self._streams:
            if now_us >= stream[0]:
                while now_us >= stream[0]:
                    stream[0] += stream[1]
                out.append(self.mav.encode(stream[2]()))
        self._next_stream_us = min(stream[0] for stream in self._streams)
        self.uart.write(b"".join(out))

    def _mav_heartbeat(self) -> Any:
        """HEARTBEAT: a generic autopilot on a quadrotor; base_mode armed, stabilised (ANGLE),
        manual input; system_status STANDBY, ACTIVE armed, CRITICAL in a stage-2 failsafe."""
        base = mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if self._angle_mode:
            base |= mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self._failsafe_active:
            state = mavlink2.MAV_STATE_CRITICAL
        else:
            state = mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY
        return mav_heartbeat(
            type=mavlink2.MAV_TYPE_QUADROTOR,
            autopilot=mavlink2.MAV_AUTOPILOT_GENERIC,
            base_mode=base,
            system_status=state,
        )

    def _gyro_frd(self) -> tuple[float, float, float]:
        """The chip's latest rates in FRD, rad/s."""
        g, k = self.imu.gyro, _DEG / Mpu6000.GYRO_LSB_PER_DPS
        return g[0] * k, -g[1] * k, -g[2] * k

    def _mav_attitude(self) -> Any:
        """ATTITUDE: the estimate (rad, FRD/ZYX; yaw from the gyro, 0 at boot) and the body
        rates (rad/s)."""
        e = self.estimator
        p, q, r = self._gyro_frd()
        return mav_attitude(self._boot_ms(), e.roll * _F, e.pitch * _F, e.yaw * _F, p, q, r)

    def _mav_scaled_imu(self) -> Any:
        """SCALED_IMU: the specific force in FRD in mG (level: zacc −1000, as ArduPilot sends
        it) and the rates in mrad/s, int16; no magnetometer, no temperature."""
        a = self.imu.acc
        k = 1000 / Mpu6000.ACC_LSB_PER_G
        p, q, r = self._gyro_frd()
        return mav_scaled_imu(
            self._boot_ms(),
            xacc=_int16(a[0] * k),
            yacc=_int16(-a[1] * k),
            zacc=_int16(-a[2] * k),
            xgyro=_int16(p * 1000),
            ygyro=_int16(q * 1000),
            zgyro=_int16(r * 1000),
        )

    def _mav_sys_status(self) -> Any:
        """SYS_STATUS: gyro and accelerometer present, enabled, healthy; the battery the
        runner passes to ``step`` (mV, cA; the remaining charge is not estimated)."""
        volts, amps, _ = self._battery
        sensors = mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        return mav_sys_status(
            onboard_control_sensors_present=sensors,
            onboard_control_sensors_enabled=sensors,
            onboard_control_sensors_health=sensors,
            voltage_battery=_clamp_round(float(volts) * 1000, 0, 0xFFFE),
            current_battery=_clamp_round(float(amps) * 100, -1, 0x7FFF),
        )

    def _boot_ms(self) -> int:
        return (self.uptime_us // 1000) & 0xFFFFFFFF

    # -- the MSP commands (each returns the reply payload, None for an error reply) ---------

    def _api_version(self, frame: MspFrame) -> bytes:
        proto, major, minor = self.variant.api_version
        return encode_payload(
            msp.MSP_API_VERSION,
            mspProtocolVersion=proto,
            apiVersionMajor=major,
            apiVersionMinor=minor,
        )

    def _fc_variant(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_FC_VARIANT, flightControllerIdentifier="BTFL")

    def _fc_version(self, frame: MspFrame) -> bytes:
        a, b, c = self.variant.fc_version
        extra = {} if self.variant.version_string is None else {
            "versionString": self.variant.version_string}  # fmt: skip
        return encode_payload(
            msp.MSP_FC_VERSION, versionMajor=a, versionMinor=b, versionPatchLevel=c, **extra
        )

    def _board_info(self, frame: MspFrame) -> bytes:
        return encode_payload(
            msp.MSP_BOARD_INFO,
            boardIdentifier="S411",  # TARGET_BOARD_IDENTIFIER of the STM32F411 unified target
            hardwareRevision=0,
            boardType=2,  # FC with MAX7456 OSD
            targetCapabilities=0x01,  # VCP (USB)
            targetName="STM32F411",
            boardName="GEPRCF411",
            manufacturerId="GEPR",
            signature=bytes(32),
            mcuTypeId=self.variant.mcu_type_id,
            configurationState=2,  # CONFIGURED
            gyroSampleRateHz=round(1e6 / self.tick_us),
            configurationProblems=0,
            spiDeviceCount=2,  # gyro, OSD
            i2cDeviceCount=0,
        )

    def _page(self, frame: MspFrame) -> list[int]:
        page = frame.payload[0] if frame.payload else 0
        return list(self.config.boxes[page * 32 : page * 32 + 32])

    def _boxids(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_BOXIDS, permanentIds=self._page(frame))

    def _boxnames(self, frame: MspFrame) -> bytes:
        names = [msp.BOX_NAMES[b] for b in self._page(frame)]
        return encode_payload(msp.MSP_BOXNAMES, boxNames=names)

    def _mode_ranges(self, frame: MspFrame) -> bytes:
        ranges = [
            {
                "permanentId": box,
                "auxChannelIndex": aux,
                "startStep": msp.us_to_step(start),
                "endStep": msp.us_to_step(end),
            }
            for box, aux, start, end in self.config.mode_ranges
        ]
        empty = {"permanentId": 0, "auxChannelIndex": 0, "startStep": 0, "endStep": 0}
        ranges += [empty] * (msp.MAX_MODE_ACTIVATION_CONDITION_COUNT - len(ranges))
        return encode_payload(msp.MSP_MODE_RANGES, modeRanges=ranges)

    def _rx_map(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_RX_MAP, rcmap=list(self.config.rcmap))

    def _rc_tuning(self, frame: MspFrame) -> bytes:
        fields = rc_tuning_fields(*self.config.rates)
        if self.variant.api_version[1:] < (1, 47):
            del fields["thrHover8"]  # added in API 1.47
        return encode_payload(msp.MSP_RC_TUNING, **fields)

    def _pid_advanced(self, frame: MspFrame) -> bytes:
        zeros = dict.fromkeys(
            ("reserved0", "reserved1", "yawPLimit", "reserved2", "vbatPidCompensation",
             "dtermSetpointWeightLow", "reserved3", "reserved4", "reserved5"), 0,
        )  # fmt: skip
        return encode_payload(
            msp.MSP_PID_ADVANCED,
            **zeros,
            feedforwardTransition=0,
            rateAccelLimit=0,
            yawRateAccelLimit=0,
            levelAngleLimit=self.config.angle_limit_deg,
            trailing=bytes(PID_ADVANCED_TAIL),
        )

    def _status_fields(self) -> dict[str, Any]:
        flags = self.flight_mode_flags
        n_boxes = len(self.config.boxes)
        extra_bytes = max(0, min(15, (n_boxes - 32 + 7) // 8))
        fields: dict[str, Any] = {
            "cycleTime": self.tick_us,
            "i2cErrorCount": 0,
            "sensors": SENSOR_ACC | SENSOR_GYRO,
            "flightModeFlags": flags & 0xFFFFFFFF,
            "pidProfileIndex": 0,
            "averageSystemLoadPercent": 0,
            "extraFlightModeFlags": (flags >> 32).to_bytes(extra_bytes, "little"),
            "armingDisableFlagsCount": len(self.variant.arming_flags),
            "armingDisableFlags": self._flags,
            "configStateFlags": 0,
            "cpuTemp": CPU_TEMP_C,
        }
        if self.variant.status_tail:
            fields["controlRateProfileCount"] = CONTROL_RATE_PROFILE_COUNT
            fields["batteryProfileCount"] = BATTERY_PROFILE_COUNT
            fields["batteryProfileIndex"] = 0
        return fields

    def _status(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_STATUS, gyroCycleTime=0, **self._status_fields())

    def _status_ex(self, frame: MspFrame) -> bytes:
        return encode_payload(
            msp.MSP_STATUS_EX,
            pidProfileCount=PID_PROFILE_COUNT,
            rateProfileIndex=0,
            **self._status_fields(),
        )

    def _raw_imu(self, frame: MspFrame) -> bytes:
        # accADC (after acc_lpf_hz) at the configured sensor's acc_1G, then (up to 4.4) / the
        # MultiWii scale; the gyro as gyroRateDps(): raw LSB in every version (protocol.msp)
        acc = [round(a * self._acc_out) for a in self._acc_lpf[1]]
        return encode_payload(msp.MSP_RAW_IMU, acc=acc, gyro=list(self.imu.gyro), mag=[0, 0, 0])

    def _attitude(self, frame: MspFrame) -> bytes:
        roll, pitch, yaw = self.attitude
        yaw_dd = round(math.degrees(yaw) * 10) % 3600
        return encode_payload(
            msp.MSP_ATTITUDE,
            roll=round(math.degrees(roll) * 10),
            pitch=-round(math.degrees(pitch) * 10),  # Betaflight: + nose down
            yaw=yaw_dd // 10,
        )

    def _analog(self, frame: MspFrame) -> bytes:
        volts, amps, mah = self._battery if self.config.battery_sensor else (0.0, 0.0, 0.0)

        def clamp(x: float, lo: int, hi: int) -> int:
            v = round(x) if math.isfinite(x) else 0
            return lo if v < lo else hi if v > hi else v

        return encode_payload(
            msp.MSP_ANALOG,
            legacyBatteryVoltage=clamp(volts * 10, 0, 255),
            mAhDrawn=clamp(mah, 0, 0xFFFF),
            rssi=0,
            amperage=clamp(amps * 100, -32768, 32767),
            batteryVoltage=clamp(volts * 100, 0, 0xFFFF),
        )

    def _motor(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_MOTOR, motor=self.motor_values)

    def _rc(self, frame: MspFrame) -> bytes:
        return encode_payload(msp.MSP_RC, rcData=list(self._rc_data))

    def _set_raw_rc(self, frame: MspFrame) -> bytes | None:
        n = len(frame.payload) // 2
        if n > msp.MAX_SUPPORTED_RC_CHANNEL_COUNT:
            return None
        channels = struct.unpack_from(f"<{n}H", frame.payload)
        self._rc_frame(channels)
        return b""

    # -- receiver --------------------------------------------------------------------------

    def _internal(self, raw: Sequence[int]) -> list[int]:
        rcmap = self.config.rcmap
        out = list(raw)
        for internal, raw_ch in enumerate(rcmap):
            out[internal] = raw[raw_ch]
        return out

    def _rc_frame(self, channels: Sequence[int]) -> None:
        """An RC frame processed (rxMspFrameReceive; channels not sent are zero)."""
        cfg = self.config
        lo, hi = cfg.rx_min_us, cfg.rx_max_us
        n = len(channels)
        for internal in range(NON_AUX_CHANNEL_COUNT):
            ch = cfg.rcmap[internal]
            if ch >= n or not lo <= channels[ch] <= hi:
                return  # a flight channel invalid: no valid RC in this frame
        raw = self._raw
        for i, v in enumerate(channels):
            if lo <= v <= hi:
                raw[i] = v
        self.rc_frames += 1
        self.last_rc_us = self._now_us
        self._rc_new = True
        self._rc_dirty = True

    def _valid_rx_data(self, now: int) -> None:
        """failsafeOnValidDataReceived."""
        self._rc_new = False
        self._valid_rx_at = now
        if self._rx_failed_at is None:
            self._rx_failed_at = now
            self._flags |= ARMING_DISABLED_RX_FAILSAFE
        if now - self._rx_failed_at > self._recovery_us:
            self._link_up = True
            self._flags &= ~ARMING_DISABLED_RX_FAILSAFE

    def _rx_failing(self, now: int) -> bool:
        """No new frame and the last one old (or none): failsafeOnValidDataFailed and
        failsafeCheckDataFailurePeriod. Returns rxIsReceivingSignal."""
        valid_at = self._valid_rx_at
        since = now - (self._boot_us if valid_at is None else valid_at)
        rx_signal = valid_at is not None and since <= self._rx_loss_us
        if not rx_signal:
            self._flags |= ARMING_DISABLED_RX_FAILSAFE
            self._rx_failed_at = now
        if since > self._fs_delay_us:
            self._link_up = False
            self._flags |= ARMING_DISABLED_RX_FAILSAFE
        return rx_signal

    def _compose_rc(self, kind: int) -> None:
        """rcData from the last valid frame with stage 1 (``_RC_STAGE1``: sticks centred) or
        stage 2 (``_RC_LANDING``: sticks centred, the failsafe throttle) applied, and what
        depends on it alone: the boxes' states, the stick setpoints, the collective."""
        cfg = self.config
        rc = self._internal(self._raw)
        if kind == _RC_LANDING:
            rc[ROLL] = rc[PITCH] = rc[YAW] = PWM_RANGE_MIDDLE
            rc[THROTTLE] = cfg.failsafe_throttle_us
        elif kind == _RC_STAGE1:
            rc[ROLL] = rc[PITCH] = rc[YAW] = PWM_RANGE_MIDDLE
        self._rc_data = rc
        self._rc_kind = kind
        self._rc_dirty = False
        self._arm_box = _box_active(self._arm_ranges, rc)
        self._angle_box = _box_active(self._angle_ranges, rc)
        sticks = self._stick_terms(rc[ROLL], rc[PITCH], rc[YAW])
        self._sticks = sticks
        self._sp_q = (
            _floor(sticks[0] * _Q + 0.5),
            _floor(sticks[1] * _Q + 0.5),
            _floor(sticks[2] * _Q + 0.5),
            _floor(sticks[3] * _Q + 0.5),
            _floor(sticks[4] * _Q + 0.5),
        )
        thr_us = rc[THROTTLE]
        self._thr_low = thr_us <= cfg.mincheck_us
        t = (thr_us - cfg.mincheck_us) / (PWM_RANGE_MAX - cfg.mincheck_us)
        t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        self._t_q = fx.from_float(t)
        self._collective = cfg.motor_idle + (1 - cfg.motor_idle) * t

    def _stick_terms(self, roll_us: int, pitch_us: int, yaw_us: int) -> tuple[float, ...]:
        """(roll, pitch) in angle mode (angles) and in acro (rates), the yaw rate, from the
        sticks' µs: the rate curves (rc.c) and, from 4.5, the angle through them (pid.c
        pidLevel). Each axis's terms are a pure function of its µs (a whole number within
        the valid RC range): remembered, as a new RC frame mostly repeats a value seen."""
        r_rates, p_rates, y_rates = rates = self._rates
        angle, from_sp = self._angle_limit, self._angle_from_setpoint
        memo = self._stick_memo
        if memo[0] is not rates or memo[1] != angle or memo[2] != from_sp:
            memo = self._stick_memo = (rates, angle, from_sp, {}, {}, {})
        roll, pitch, yaw = memo[3], memo[4], memo[5]
        r = roll.get(roll_us)
        if r is None:
            d = _stick(roll_us)
            r = roll[roll_us] = (angle * angle_fraction(r_rates, d, from_sp),
                                 r_rates.setpoint(d) * _DEG)  # fmt: skip
        p = pitch.get(pitch_us)
        if p is None:
            d = _stick(pitch_us)
            p = pitch[pitch_us] = (-angle * angle_fraction(p_rates, d, from_sp),
                                   -p_rates.setpoint(d) * _DEG)  # fmt: skip
        y = yaw.get(yaw_us)
        if y is None:
            y = yaw[yaw_us] = y_rates.setpoint(_stick(yaw_us)) * _DEG
        return (r[0], p[0], r[1], p[1], y)

    @property
    def rx_signal(self) -> bool:
        """A valid RC frame was processed within ``rx_loss_ms`` (rxIsReceivingSignal)."""
        v = self._valid_rx_at
        return v is not None and self._now_us - v <= self._rx_loss_us

    # -- failsafe --------------------------------------------------------------------------

    def _failsafe_begins(self, now: int) -> None:
        """failsafeUpdateState, IDLE, armed, the link down: stage 2 (or JustDisarm)."""
        self._failsafe_active = True
        self._failsafe_mode = True
        if now > self._throttle_low_until_us:  # JustDisarm
            self._landed(now)
            return
        self._phase = LANDING
        self._landing_deadline_us = now + self.config.failsafe_off_delay_s * 1e6

    def _update_failsafe(self, now: int) -> None:
        """failsafeUpdateState (AUTO-LAND) in the LANDING and RX_LOSS_MONITORING phases (the
        IDLE phase is inline in :meth:`step`)."""
        if self._phase == LANDING:
            if self._link_up:
                self._recovered(now)
                return
            acc = self.imu.acc
            jolt = math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2) / Mpu6000.ACC_LSB_PER_G
            if (
                now > self._landing_deadline_us
                or jolt >= self.config.landing_jolt_g
                or not self.armed
            ):
                self._landed(now)
            return
        # RX_LOSS_MONITORING
        if self._link_up:
            if now > self._receiving_period_us:
                self._recovered(now)
        else:
            self._receiving_period_us = now + self._recovery_us

    def _landed(self, now: int) -> None:
        self._disarm()
        self._flags |= ARMING_DISABLED_FAILSAFE
        self._receiving_period_us = now + self._recovery_us
        self._phase = RX_LOSS_MONITORING

    def _recovered(self, now: int) -> None:
        self._throttle_low_until_us = now + self._throttle_low_delay_us
        self._phase = IDLE
        self._failsafe_active = False
        self._failsafe_mode = False
        self._flags &= ~ARMING_DISABLED_FAILSAFE

    # -- arming ----------------------------------------------------------------------------

    def _update_arming(self, now: int, have_rx: bool) -> None:
        """updateArmingStatus while disarmed; arms when the ARM box is on and nothing blocks."""
        arm_box = self._arm_box
        flags = self._flags
        if now - self._boot_us >= self._boot_grace_us:
            flags &= ~ARMING_DISABLED_BOOT_GRACE_TIME
        if have_rx and not self._had_rx and arm_box:
            flags |= ARMING_DISABLED_NOT_DISARMED
        elif have_rx and not arm_box:
            flags &= ~ARMING_DISABLED_NOT_DISARMED
        self._had_rx = have_rx
        if self._thr_low:
            flags &= ~ARMING_DISABLED_THROTTLE
        else:
            flags |= ARMING_DISABLED_THROTTLE
        _, cr, _, cp = self.estimator.tilt  # (sin φ, cos φ, sin θ, cos θ)
        if cr * cp * (_F * _F) < self._cos_small:
            flags |= ARMING_DISABLED_ANGLE
        else:
            flags &= ~ARMING_DISABLED_ANGLE
        arm_switch = self.variant.arm_switch_bit
        if flags and arm_box:
            flags |= arm_switch
        elif not arm_box:
            flags &= ~arm_switch
        self._flags = flags
        if arm_box and not flags:
            self.armed = True
            self._reset_loops()

    def _disarm(self) -> None:
        self.armed = False
        self._reset_loops()

    def _reset_loops(self) -> None:
        self.angle_loop.reset()
        self.rate_loop.reset()
        self._rate_sp = (0, 0, 0)
        self._angle_clean = self._loops_clean = True

    # -- read-outs ---------------------------------------------------------------------------

    @property
    def uptime_us(self) -> int:
        """µs since the first ``step`` (the FC's boot)."""
        return 0 if self._boot_us is None else self._now_us - self._boot_us

    def arming_disable_flags(self) -> int:
        """The arming-disable bits MSP_STATUS sends (the variant's bit numbering)."""
        return self._flags

    def arming_disable_flag_names(self) -> list[str]:
        """Names of the set arming-disable bits (``protocol.msp`` names), lowest first."""
        names = self.variant.arming_flags
        return [names[i] for i in range(len(names)) if self._flags >> i & 1]

    @property
    def angle_mode(self) -> bool:
        """ANGLE_MODE: the ANGLE box is active or a stage-2 failsafe forces it."""
        return self._angle_mode

    @property
    def failsafe_phase(self) -> str:
        """``"IDLE"``, ``"LANDING"`` (stage 2) or ``"RX_LOSS_MONITORING"`` (disarmed by the
        failsafe, waiting for the link)."""
        return self._phase

    @property
    def failsafe_active(self) -> bool:
        """Stage 2 (failsafeIsActive): from the link going down until it has recovered."""
        return self._failsafe_active

    @property
    def stage(self) -> int:
        """0: RC present (or none received yet); 1: RC lost, stage 1; 2: failsafe active
        (landing, or disarmed by it until the link recovers)."""
        if self._failsafe_active:
            return 2
        return 0 if self.rx_signal or self._valid_rx_at is None else 1

    @property
    def flight_mode_flags(self) -> int:
        """MSP_STATUS's flight-mode bits: bit i = the i-th box of BOXIDS is on."""
        bit = self._box_bit
        flags = bit[0] if self.armed else 0
        if self._angle_mode:
            flags |= bit[1]
        if self._failsafe_mode and 27 in bit:
            flags |= bit[27]
        return flags

    @property
    def flight_modes(self) -> list[str]:
        """Names of the boxes whose flight-mode bit is set, in BOXIDS order."""
        flags = self.flight_mode_flags
        return [msp.BOX_NAMES[b] for i, b in enumerate(self.config.boxes) if flags >> i & 1]

    @property
    def acc_filtered(self) -> tuple[float, float, float]:
        """accADC after ``acc_lpf_hz`` (chip LSB, FLU): what MSP_RAW_IMU scales and sends."""
        x, y, z = self._acc_lpf[1]
        return x, y, z

    @property
    def attitude(self) -> tuple[float, float, float]:
        """The FC's estimate (roll, pitch, yaw) in rad, FRD/ZYX like the plant (yaw from the
        gyro alone, 0 at boot)."""
        e = self.estimator
        return e.roll * _F, e.pitch * _F, e.yaw * _F

    @property
    def rc_data(self) -> list[int]:
        """rcData (µs) in internal order R, P, Y, T, AUX1…, as MSP_RC sends it."""
        return list(self._rc_data)

    @property
    def setpoint(self) -> StickSetpoint:
        """What the sticks asked for at the last tick."""
        if self._boot_us is None:
            return StickSetpoint(False, 0.0, 0.0, 0.0, 0.0)
        angle = self._angle_mode
        r_angle, p_angle, r_acro, p_acro, yaw_rate = self._sticks
        return StickSetpoint(
            angle,
            r_angle if angle else r_acro,
            p_angle if angle else p_acro,
            yaw_rate,
            self._collective if self.armed else 0.0,
        )

    @property
    def motor_values(self) -> list[int]:
        """MSP_MOTOR: Betaflight order M1..M4 = thesis m3, m2, m4, m1, as 1000 + 1000·u;
        motors 5–8 absent (0)."""
        bf = thesis_to_betaflight(self.motors)
        return [PWM_RANGE_MIN + round(1000 * u) for u in bf] + [0] * (MAX_SUPPORTED_MOTORS - 4)

    @property
    def queue_depth(self) -> int:
        """Complete MSP frames waiting for the serial task."""
        return len(self._queue)

    @property
    def rx_buffered(self) -> int:
        """Bytes held in the RX buffer (frames waiting and the partial frame)."""
        return self._queued_bytes + self.parser.pending

    @property
    def bad_frames(self) -> int:
        """Frame candidates the MSP parser rejected (checksum, size, direction, …)."""
        dropped = self.parser.stats.dropped
        return sum(n for reason, n in dropped.items() if reason != UNKNOWN_START)

    def counters(self) -> dict[str, Any]:
        """The serial and receiver counters in one dict (for logs and metrics)."""
        out = {
            "commands_processed": self.commands_processed,
            "errors_sent": self.errors_sent,
            "queue_depth": self.queue_depth,
            "max_queue_depth": self.max_queue_depth,
            "rx_overruns": self.rx_overruns,
            "bad_frames": self.bad_frames,
            "rc_frames": self.rc_frames,
            "last_rc_us": self.last_rc_us,
            "last_command_delay_us": self.last_command_delay_us,
        }
        if self.mav is not None:
            out["overrides_refused"] = self.overrides_refused
            out["gcs_heartbeats"] = self.gcs_heartbeats
            out["mav_ignored"] = self.mav_ignored
        return out


# -- behind the runner's flight-controller interface (sim_bridge.fc.interface) ----------------


class VirtualFc:
    """``--fc virtual``: the virtual F411 behind a simulated UART at ``fc.baud``, speaking MSP
    (or, ``virtual-mavlink``, MAVLink) to the firmware's FC link, measuring the IMU itself."""

    measures_imu = True
    realtime = False
    paces = False

    def __init__(self, params: Params, clock: SimClock, seed: int, protocol: str = "msp",
                 build: str = "4.5") -> None:  # fmt: skip
        baud = params["fc.baud"]
        self.protocol = protocol
        self.line = UartLink(clock, host_baud=baud, device_baud=baud)
        self.uart = self.line.host
        # the scenario's t = 0 is taken as well after power-on: Betaflight's 5 s boot grace
        # has passed
        config = F411Config(boot_grace_s=0.0, protocol=protocol, **_build(build))
        self.fc = VirtualF411(self.line.device, params, config, seed=seed)

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        b = plant.battery
        return self.fc.step(now_us, rates, f_body, (b.voltage, b.current_a, b.mah_drawn))

    def metrics(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


class PtyFc(VirtualFc):
    """``--fc virtual --fc-pty``: the virtual F411 behind a real pseudo-terminal; the
    firmware's FC link opens the terminal by its path through pyserial, as it would open
    ``/dev/ttyUSB0``. A pty carries bytes as fast as they come (no baud timing)."""

    def __init__(self, params: Params, seed: int, announce: Callable[[str], Any] | None,
                 build: str = "4.5") -> None:  # fmt: skip
        from sim_bridge.links import PtyLink, open_link

        baud = params["fc.baud"]
        self.protocol = "msp"
        self.pty = PtyLink(baud)
        config = F411Config(boot_grace_s=0.0, **_build(build))
        self.fc = VirtualF411(self.pty, params, config, seed=seed)
        if announce is not None:
            announce(f"virtual F411 on {self.pty.path}")
        self.uart = open_link(self.pty.path, baud=baud)
        self.path = self.pty.path

    def close(self) -> None:
        self.uart.close()
        self.pty.close()


def _build(name: str) -> dict[str, Any]:
    try:
        return BUILDS[name]
    except KeyError:
        raise ValueError(f"F411 build {name!r}: choose from {', '.join(BUILDS)}") from None
