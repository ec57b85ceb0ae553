"""The MAVLink HIL bridge: the plant as PX4's simulator, for a flight controller in HIL mode.

``corequad-sim bridge hil --mavlink URL`` (the job: ``sim_bridge.runs.hil``) puts the plant on
the other end of a flight controller's simulator interface (protocols.md §5): PX4 SITL's
``simulator_mavlink`` or a real board in HITL (``SYS_HITL=1``, the same messages over its USB
MAVLink link).

Message flow (one :meth:`HilBridge.step`)::

    read every waiting frame ── HIL_ACTUATOR_CONTROLS → motor PWM (thesis order)
                             ├─ HEARTBEAT             → link liveness, FC armed flag
                             └─ COMMAND_LONG SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION)
    send what is due ── HIL_SENSOR (sensor_hz), HIL_GPS (gps_hz),
                        HIL_STATE_QUATERNION (state_hz), HEARTBEAT (1 Hz)
    lockstep: wait for the HIL_ACTUATOR_CONTROLS answering this HIL_SENSOR
    plant.step(motor PWM, dt)

Identity. The bridge speaks as system 1, component 200 (MAV_COMP_ID_IMU), as PX4's Gazebo
``mavlink_interface`` plugin and other PX4 simulators do (they encode every HIL message with
``(1, 200)``). PX4 does not filter HIL messages by sender. Its own HEARTBEAT is type
MAV_TYPE_GENERIC, autopilot MAV_AUTOPILOT_INVALID (a component that is not a flight
controller), MAV_STATE_ACTIVE, at 1 Hz. All frames are MAVLink 2, encoded by
``protocol.mavlink`` (pymavlink underneath); every received byte goes through its stream
parser.

Messages sent (all time stamps ``time_usec`` are simulated time in µs; the plant's clock
at the state sent):

* **HIL_SENSOR** (sensor id 0): accelerometer = specific force in body FRD (m/s², level and
  still ≈ (0, 0, −9.81)), gyro = body rates (rad/s), magnetometer = ``World``'s field rotated
  into the body (gauss = µT / 100), ``abs_pressure`` from the MSL altitude by the ICAO
  standard atmosphere of ``World`` (hPa), ``pressure_alt`` the pressure altitude of that
  pressure (ISA, 1013.25 hPa, m), ``temperature`` the ISA temperature there (°C).
  ``fields_updated`` has the accel, gyro, mag and baro groups (0x1BFF when all are sent:
  ``DIFF_PRESSURE`` is not sent; a quadrotor has no airspeed sensor and PX4 would publish
  a differential pressure of 0 if it were). ``mag_hz``/``baro_hz`` may be lower than
  ``sensor_hz``; their group bits are then set only on the messages that carry them
  (PX4 uses a group only when all of its bits are set). With lockstep the HIL_SENSOR of
  sensor id 0 is PX4's clock: each one is one lockstep step.
* **HIL_GPS** at ``gps_hz`` (10 Hz): fix type 3, lat/lon degE7 and alt mm MSL from
  ``World.geodetic``, ``eph``/``epv`` 100/150 (HDOP 1.0/VDOP 1.5 by the spec; PX4 reads
  them as 1.0 m/1.5 m accuracy), ground speed and NED velocity cm/s, course over ground
  cdeg (65535 below 0.1 m/s), 10 satellites.
* **HIL_STATE_QUATERNION** at ``state_hz`` (ground truth, noise free): the attitude
  quaternion (w, x, y, z) of R = Z(ψ)·Y(θ)·X(φ) (body → NED, Hamilton, as PX4), body rates,
  lat/lon/alt, NED velocity cm/s, and the NED kinematic acceleration in mG as the spec
  says (PX4 divides it by 1000 and stores it as m/s² in its ground-truth local position, a
  factor g off; ground truth only, no estimator reads it). A COMMAND_LONG
  MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION (PX4 SITL asks for 5000 µs) sets
  its rate and is acknowledged; other messages' intervals are denied.

Motors. HIL_ACTUATOR_CONTROLS ``controls[0..3]`` are PX4's motors 1–4, 0..1, all 0 when
disarmed; they are used only when ``mode`` has MAV_MODE_FLAG_SAFETY_ARMED (128), otherwise
the motors are 0. PX4's quadrotor X (airframe reference, ``CA_ROTORn_P*`` of its quad-X
airframes) numbers them motor 1 front-right, 2 rear-left, 3 front-left, 4 rear-right; the
thesis (eq. 3.11) m1 front-left, m2 front-right, m3 rear-right, m4 rear-left. The bridge maps
by position (:data:`PX4_QUAD_X_TO_THESIS`)::

    thesis m1 (front-left)  = controls[2]  (PX4 motor 3)
    thesis m2 (front-right) = controls[0]  (PX4 motor 1)
    thesis m3 (rear-right)  = controls[3]  (PX4 motor 4)
    thesis m4 (rear-left)   = controls[1]  (PX4 motor 2)

Spin directions differ, and no mapping can fix that: PX4's stock quad X spins motors 1 and 2
(front-right, rear-left) counter-clockwise seen from above (``CA_ROTOR0_KM`` =
``CA_ROTOR1_KM`` = +0.05; "positive for CCW", control_allocator/module.yaml), while the
thesis plant's yaw equation ψ̈ ∝ +(m1 − m2 + m3 − m4) makes its front-left and rear-right
rotors the CCW pair (``sim_bridge.world.plant``). With the stock parameters PX4's yaw command
would act reversed on this plant. Set the moment coefficients to the thesis's rotors on the
FC: ``CA_ROTOR0_KM -0.05``, ``CA_ROTOR1_KM -0.05``, ``CA_ROTOR2_KM 0.05``,
``CA_ROTOR3_KM 0.05`` (positions unchanged).

Lockstep (``lockstep=True``, as PX4's Gazebo bridge): once the FC has sent its first
HIL_ACTUATOR_CONTROLS (PX4 boots on sensor data alone, so nothing is waited for before),
every step that sends a HIL_SENSOR waits for the next HIL_ACTUATOR_CONTROLS before it steps
the plant; after ``lockstep_timeout_s`` it raises :class:`LockstepTimeout` (counted in
``stats.lockstep_timeouts``) without stepping.

Link. Heartbeats (and, with ``link_evidence="any"``, the default, actuator messages too: PX4
SITL's ``simulator_mavlink`` sends one HEARTBEAT at start and then only actuator messages)
from the FC prove it alive. After ``link_timeout_s`` of wall time without proof the link is
lost: the motors go to 0, the stored controls are dropped and ``stats.link_losses`` counts
it; the next proof restores the link and the next actuator message the motors.
``link_evidence="heartbeat"`` accepts heartbeats only (actuator messages while lost are
then ignored). Wall time, because that is what a flight controller's failsafe runs on; the
clock is injectable.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from protocol import mavlink as mv
from sim_bridge.devices.sensor_models import GaussianStream
from sim_bridge.world.environment import ISA_LAPSE_K_PER_M, World, rotation_body_to_ned

__all__ = [
    "DEFAULT_BAUD",
    "HIL_COMPONENT_ID",
    "HIL_SYSTEM_ID",
    "LINK_EVIDENCE",
    "NO_NOISE",
    "PX4_QUAD_X_TO_THESIS",
    "TABLE_4_1_NOISE",
    "HilBridge",
    "HilNoise",
    "HilStats",
    "LockstepTimeout",
    "open_connection",
    "parse_url",
    "pressure_altitude_m",
    "px4_controls_to_thesis",
    "quaternion_from_euler",
]


HIL_SYSTEM_ID = 1
HIL_COMPONENT_ID = mavlink2.MAV_COMP_ID_IMU  # 200, as PX4's Gazebo mavlink_interface
DEFAULT_BAUD = 921600  # PX4's USB/TELEM HITL link speed
TICK_S = 0.001  # the plant's tick (DESIGN.md: 1 kHz)

# thesis motor i (m1..m4) takes HIL_ACTUATOR_CONTROLS.controls[PX4_QUAD_X_TO_THESIS[i]]
PX4_QUAD_X_TO_THESIS = (2, 0, 3, 1)

GPS_FIX_3D = mavlink2.GPS_FIX_TYPE_3D_FIX
GPS_EPH = 100  # HDOP 1.0 ×100 (PX4: 1.0 m)
GPS_EPV = 150  # VDOP 1.5 ×100 (PX4: 1.5 m)
GPS_SATELLITES = 10
GPS_COG_MIN_SPEED_MPS = 0.1  # below this the course is sent as unknown

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED  # 128
MSG_ID_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION  # 115

# ICAO standard atmosphere (pressure altitude is defined against it, not against the site)
ISA_P0_PA = 101325.0
ISA_T0_K = 288.15
ISA_G = 9.80665
ISA_R_AIR = 287.05287
G_PER_MPS2 = 1.0 / ISA_G

_INT16 = (-0x8000, 0x7FFF)
LINK_EVIDENCE = ("any", "heartbeat")


class LockstepTimeout(TimeoutError):
    """In lockstep, no HIL_ACTUATOR_CONTROLS answered a HIL_SENSOR in time."""


@dataclass(frozen=True)
class HilNoise:
    """Standard deviations (1σ) of the white Gaussian noise on the sensor messages.

    Defaults are thesis table 4.1 (its amplitudes are 2σ, as ``sim_bridge.devices.sensor_models``):
    accelerometer 0.05 m/s², gyro 2.5e-3 rad/s, barometer 0.15 m, GNSS 0.15 m per axis; the
    magnetometer 0.6 µT (the IST8310 model of ``sensing``). GNSS velocity noise is not in
    the table: 0.05 m/s is chosen (a u-blox M8's typical speed accuracy). The barometer's
    noise is an altitude noise, turned into pressure by the atmosphere."""

    accel_mps2: float = 0.025
    gyro_rad_s: float = 1.25e-3
    mag_ut: float = 0.3
    baro_alt_m: float = 0.075
    gps_pos_m: float = 0.075
    gps_vel_mps: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0.0:
                raise ValueError(f"HilNoise.{f.name} = {v!r}: needs a number >= 0")

    def scaled(self, factor: float) -> HilNoise:
        """Every σ times ``factor`` (>= 0)."""
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not factor >= 0:
            raise ValueError(f"noise scale {factor!r}: needs a number >= 0")
        return replace(self, **{f.name: getattr(self, f.name) * factor for f in fields(self)})


TABLE_4_1_NOISE = HilNoise()
NO_NOISE = HilNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class HilStats:
    """What a bridge has done: frames per message type each way, bytes, the FC's actuator
    latency (wall time from a HIL_SENSOR to the first HIL_ACTUATOR_CONTROLS after it), link
    losses, lockstep timeouts, and the receive parser's drops."""

    sent: Counter = field(default_factory=Counter)
    received: Counter = field(default_factory=Counter)
    bytes_sent: int = 0
    bytes_received: int = 0
    latency_count: int = 0
    latency_sum_s: float = 0.0
    latency_max_s: float = 0.0
    link_losses: int = 0
    lockstep_timeouts: int = 0
    actuators_ignored: int = 0  # actuator messages not applied (link lost, heartbeat mode)
    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    parser_dropped: int = 0  # bytes the receive parser dropped

    @property
    def latency_mean_s(self) -> float | None:
        return self.latency_sum_s / self.latency_count if self.latency_count else None

    def as_dict(self) -> dict[str, Any]:
        mean = self.latency_mean_s
        return {
            "sent": dict(sorted(self.sent.items())),
            "received": dict(sorted(self.received.items())),
            "bytes_sent": self.bytes_sent,
            "bytes_received": self.bytes_received,
            "actuator_latency_ms": {
                "count": self.latency_count,
                "mean": None if mean is None else round(mean * 1e3, 3),
                "max": round(self.latency_max_s * 1e3, 3) if self.latency_count else None,
            },
            "link_losses": self.link_losses,
            "lockstep_timeouts": self.lockstep_timeouts,
            "actuators_ignored": self.actuators_ignored,
            "steps": self.steps,
            "sim_time_s": round(self.sim_time_s, 6),
            "wall_time_s": round(self.wall_time_s, 3),
            "parser_dropped": self.parser_dropped,
        }

    def summary_lines(self) -> list[str]:
        """The human summary ``run_from_args`` prints."""

        def counts(c: Counter) -> str:
            return "  ".join(f"{k} {v}" for k, v in sorted(c.items())) or "none"

        mean = self.latency_mean_s
        latency = (
            f"mean {mean * 1e3:.3f} ms, max {self.latency_max_s * 1e3:.3f} ms "
            f"({self.latency_count} replies)"
            if mean is not None
            else "no replies"
        )
        return [
            f"simulated {self.sim_time_s:.3f} s in {self.wall_time_s:.3f} s wall "
            f"({self.steps} steps)",
            f"  sent      {counts(self.sent)}  ({self.bytes_sent} bytes)",
            f"  received  {counts(self.received)}  ({self.bytes_received} bytes)",
            f"  actuator latency  {latency}",
            f"  link losses {self.link_losses}, lockstep timeouts {self.lockstep_timeouts}, "
            f"actuator messages ignored {self.actuators_ignored}, "
            f"parser drops {self.parser_dropped} bytes",
        ]


# -- pure helpers ---------------------------------------------------------------------------


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """(w, x, y, z) of R = Z(ψ)·Y(θ)·X(φ), body → NED (Hamilton convention, as PX4's
    ``matrix::Quatf(Eulerf)``), with w >= 0."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    return q if q[0] >= 0.0 else tuple(-c for c in q)


def pressure_altitude_m(pressure_pa: float) -> float:
    """The ICAO standard-atmosphere altitude (m) of a static pressure (Pa): the inverse of
    p = p0·(1 − L·h/T0)^(g/(R·L)) with p0 = 1013.25 hPa, T0 = 288.15 K."""
    if not pressure_pa > 0.0:
        raise ValueError(f"pressure {pressure_pa!r} Pa: needs a positive pressure")
    exponent = ISA_R_AIR * ISA_LAPSE_K_PER_M / ISA_G
    return ISA_T0_K / ISA_LAPSE_K_PER_M * (1.0 - (pressure_pa / ISA_P0_PA) ** exponent)


def px4_controls_to_thesis(controls: Sequence[float]) -> tuple[float, float, float, float]:
    """Thesis-order motor PWM (m1 FL, m2 FR, m3 RR, m4 RL) from HIL_ACTUATOR_CONTROLS
    ``controls`` in PX4 quad-X order (motor 1 FR, 2 RL, 3 FL, 4 RR), each clipped to [0, 1]
    (NaN → 0)."""
    if len(controls) < 4:
        raise ValueError(f"controls {list(controls)!r}: needs at least four values")
    out = []
    for index in PX4_QUAD_X_TO_THESIS:
        v = float(controls[index])
        out.append(0.0 if not v > 0.0 else min(v, 1.0))
    return (out[0], out[1], out[2], out[3])


def _clamp_int(value: float, lo: int, hi: int) -> int:
    return max(lo, min(hi, round(value)))


def _period_us(name: str, hz: float | None) -> int | None:
    if hz is None:
        return None
    if isinstance(hz, bool) or not isinstance(hz, (int, float)) or not 0.0 < hz <= 1e6:
        raise ValueError(f"{name} = {hz!r}: needs a rate in Hz, 0 < rate <= 1e6")
    return max(1, round(1e6 / hz))


# -- connections ----------------------------------------------------------------------------

_SOCKET_SCHEMES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")


def _check_host_port(url: str, rest: str) -> None:
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"MAVLink URL {url!r}: needs HOST:PORT after the scheme")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"MAVLink URL {url!r}: port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: port {number} is outside 0..65535")


def parse_url(url: str, baud: int | None = None) -> tuple[str, int]:
    """Check a pymavlink connection string; return (device, baud) for
    ``mavlink_connection``. Accepted: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
    ``udp:HOST:PORT`` (as udpin), ``tcp:HOST:PORT`` (connect), ``tcpin:HOST:PORT`` (listen,
    as PX4 SITL expects on 4560), and a serial device (``/dev/ttyACM0``, ``COM3``) with an
    optional ``,BAUD`` (else ``baud``, else :data:`DEFAULT_BAUD`). Raises ``ValueError``
    naming the bad part."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"MAVLink URL {url!r}: empty")
    url = url.strip()
    for scheme in _SOCKET_SCHEMES:
        if url.startswith(scheme):
            _check_host_port(url, url[len(scheme) :])
            return url, baud or DEFAULT_BAUD
    device, sep, rate = url.partition(",")
    if ":" in device and not device.upper().startswith("COM"):
        scheme = device.split(":", 1)[0]
        raise ValueError(
            f"MAVLink URL {url!r}: unknown scheme {scheme + ':'!r} (use udpin:, udpout:, "
            "tcp:, tcpin: or a serial device such as /dev/ttyACM0,921600)"
        )
    if not (device.startswith("/") or device.upper().startswith("COM")):
        raise ValueError(
            f"MAVLink URL {url!r}: neither udpin:/udpout:/tcp:/tcpin:HOST:PORT nor a serial "
            "device path (/dev/..., COMn)"
        )
    if sep:
        try:
            baud = int(rate)
        except ValueError:
            raise ValueError(f"MAVLink URL {url!r}: baud rate {rate!r} is not a number") from None
    baud = baud or DEFAULT_BAUD
    if not 50 <= baud <= 20_000_000:
        raise ValueError(f"MAVLink URL {url!r}: baud rate {baud} is not plausible")
    return device, baud


def open_connection(url: str, *, baud: int | None = None) -> Any:
    """A pymavlink connection (``mavutil.mavlink_connection``) for ``url`` (see
    :func:`parse_url`), identified as the bridge (system 1, component 200). TCP connects
    once, without pymavlink's retry sleeps. Raises ``ValueError`` for a malformed URL and
    ``OSError`` (one line, naming the URL) when it cannot be opened."""
    from pymavlink import mavutil

    device, rate = parse_url(url, baud)
    try:
        return mavutil.mavlink_connection(
            device,
            baud=rate,
            source_system=HIL_SYSTEM_ID,
            source_component=HIL_COMPONENT_ID,
            retries=0,
            reconnect_delay=0,
            autoreconnect=False,
        )
    except Exception as exc:  # serial.SerialException, socket errors, pymavlink's own
        reason = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
        raise OSError(f"cannot open MAVLink connection {url!r}: {reason}") from None


# -- the bridge -----------------------------------------------------------------------------


class HilBridge:
    """The plant behind PX4's simulator MAVLink interface (module docstring).

    ``connection`` is a pymavlink connection (or anything with ``write(bytes)``,
    ``recv(n) -> bytes`` non-blocking and ``select(timeout) -> bool``); ``plant`` a
    ``sim_bridge.world.plant.Plant``; ``world`` a ``World`` (home position, atmosphere, field).
    Rates in Hz; ``mag_hz``/``baro_hz`` ``None`` = in every HIL_SENSOR. ``noise``: a
    :class:`HilNoise` (``None`` = exact values), drawn from a generator seeded by ``seed``.
    ``link_timeout_s`` ``None`` disables link-loss detection. ``clock``: wall time in
    seconds (``time.monotonic``), for link timeouts, lockstep waits and latency (a lockstep
    wait ends only when this clock passes its deadline: a hand-moved test clock must not be
    combined with a lockstep wait that is never answered).
    """

    def __init__(
        self,
        connection: Any,
        plant: Any,
        world: World | None = None,
        *,
        sensor_hz: float = 250.0,
        gps_hz: float = 10.0,
        state_hz: float = 50.0,
        mag_hz: float | None = None,
        baro_hz: float | None = None,
        heartbeat_hz: float = 1.0,
        lockstep: bool = False,
        lockstep_timeout_s: float = 1.0,
        link_timeout_s: float | None = 3.0,
        link_evidence: str = "any",
        seed: int = 0,
        noise: HilNoise | None = TABLE_4_1_NOISE,
        system_id: int = HIL_SYSTEM_ID,
        component_id: int = HIL_COMPONENT_ID,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.connection = connection
        self.plant = plant
        self.world = world if world is not None else World()
        self._sensor_period = _period_us("sensor_hz", sensor_hz)
        self._gps_period = _period_us("gps_hz", gps_hz)
        self._state_period = _period_us("state_hz", state_hz)
        self._mag_period = _period_us("mag_hz", mag_hz)
        self._baro_period = _period_us("baro_hz", baro_hz)
        self._heartbeat_period = _period_us("heartbeat_hz", heartbeat_hz)
        if not (isinstance(lockstep_timeout_s, (int, float)) and lockstep_timeout_s > 0):
            raise ValueError(f"lockstep_timeout_s = {lockstep_timeout_s!r}: needs seconds > 0")
        if link_timeout_s is not None and not (
            isinstance(link_timeout_s, (int, float)) and link_timeout_s > 0
        ):
            raise ValueError(f"link_timeout_s = {link_timeout_s!r}: needs seconds > 0 or None")
        if link_evidence not in LINK_EVIDENCE:
            raise ValueError(f"link_evidence = {link_evidence!r}: choose 'any' or 'heartbeat'")
        if noise is not None and not isinstance(noise, HilNoise):
            raise ValueError(f"noise = {noise!r}: needs a HilNoise or None")
        self.lockstep = bool(lockstep)
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.link_timeout_s = None if link_timeout_s is None else float(link_timeout_s)
        self.link_evidence = link_evidence
        self.noise = noise
        self.codec = mv.MavlinkCodec(system_id, component_id)
        self._rng = GaussianStream(seed)
        self._clock = clock
        self.stats = HilStats()
        self.time_us = round(plant.t * 1e6)
        due = self.time_us
        self._next = {
            "sensor": due,
            "gps": due,
            "state": due,
            "mag": due,
            "baro": due,
            "heartbeat": due,
        }
        # link and actuators
        self.link_state = "waiting"  # "waiting" (no proof yet), "up", "lost"
        self._last_alive: float | None = None
        self.fc_system: tuple[int, int] | None = None  # (sysid, compid) of the FC's heartbeat
        self.fc_armed_heartbeat: bool | None = None  # base_mode armed bit of its heartbeat
        self.fc_armed = False  # mode armed bit of the last applied actuator message
        self.controls: tuple[float, ...] = ()  # last applied controls (16, PX4 order)
        self.motor_pwm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.lockstep_engaged = False  # an actuator message arrived: waits begin
        self.lockstep_timed_out = False  # the last wait timed out
        self._actuator_seq = 0  # actuator messages received (any state)
        self._sensor_sent_at: float | None = None  # wall time of the last HIL_SENSOR
        self._started_wall: float | None = None

    # -- properties

    @property
    def link_up(self) -> bool:
        return self.link_state == "up"

    @property
    def link_lost(self) -> bool:
        return self.link_state == "lost"

    @property
    def state_hz(self) -> float:
        """The current HIL_STATE_QUATERNION rate (the FC may change it)."""
        return 1e6 / self._state_period

    # -- I/O

    def _send(self, msg: mv.MAVLinkMessage) -> None:
        frame = self.codec.encode(msg)
        self.connection.write(frame)
        self.stats.sent[msg.get_type()] += 1
        self.stats.bytes_sent += len(frame)

    def poll(self) -> int:
        """Read and handle every frame waiting on the connection, without blocking; return
        the number of messages handled. (``step`` calls it; call it alone to serve the link
        without stepping.)"""
        handled = 0
        for _ in range(4096):  # bounded: a flooding peer cannot stall the step forever
            data = self.connection.recv(4096)
            if not data:
                break
            if isinstance(data, str):
                data = data.encode("latin-1")
            self.stats.bytes_received += len(data)
            for msg in self.codec.feed(data):
                self._handle(msg)
                handled += 1
        self.stats.parser_dropped = self.codec.stats.total_dropped_bytes
        self._check_link()
        return handled

    def _alive(self) -> None:
        self._last_alive = self._clock()
        self.link_state = "up"

    def _check_link(self) -> None:
        if self.link_timeout_s is None or self.link_state != "up":
            return
        if self._clock() - self._last_alive > self.link_timeout_s:
            self.link_state = "lost"
            self.stats.link_losses += 1
            self.controls = ()
            self.fc_armed = False
            self.motor_pwm = (0.0, 0.0, 0.0, 0.0)

    def _handle(self, msg: mv.MAVLinkMessage) -> None:
        name = msg.get_type()
        self.stats.received[name] += 1
        if name == "HIL_ACTUATOR_CONTROLS":
            self._on_actuators(msg)
        elif name == "HEARTBEAT":
            self._on_heartbeat(msg)
        elif name == "COMMAND_LONG":
            self._on_command(msg)

    def _on_heartbeat(self, msg: mv.MAVLinkMessage) -> None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if source == (self.codec.system_id, self.codec.component_id):
            return  # our own, echoed
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return  # a GCS or another component, not the flight controller
        self.fc_system = source
        self.fc_armed_heartbeat = bool(msg.base_mode & ARMED)
        self._alive()

    def _on_actuators(self, msg: mv.MAVLinkMessage) -> None:
        now = self._clock()
        self._actuator_seq += 1
        self.lockstep_engaged = True
        if self._sensor_sent_at is not None:
            latency = now - self._sensor_sent_at
            st = self.stats
            st.latency_count += 1
            st.latency_sum_s += latency
            st.latency_max_s = max(st.latency_max_s, latency)
            self._sensor_sent_at = None  # only the first reply after a HIL_SENSOR counts
        if self.link_evidence == "any":
            self._alive()
        elif self.link_state == "lost":
            self.stats.actuators_ignored += 1
            return
        self.controls = tuple(msg.controls)
        self.fc_armed = bool(msg.mode & ARMED)
        self.motor_pwm = (
            px4_controls_to_thesis(self.controls) if self.fc_armed else (0.0, 0.0, 0.0, 0.0)
        )

    def _on_command(self, msg: mv.MAVLinkMessage) -> None:
        if msg.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        if msg.target_system not in (0, self.codec.system_id):
            return
        if msg.target_component not in (0, self.codec.component_id):
            return
        result = mavlink2.MAV_RESULT_DENIED
        interval = msg.param2
        if round(msg.param1) == MSG_ID_HIL_STATE_QUATERNION and interval > 0 and interval <= 1e7:
            self._state_period = max(1, round(interval))
            self._next["state"] = min(self._next["state"], self.time_us + self._state_period)
            result = mavlink2.MAV_RESULT_ACCEPTED
        self._send(
            mv.command_ack(
                msg.command,
                result,
                target_system=msg.get_srcSystem(),
                target_component=msg.get_srcComponent(),
            )
        )

    # -- what is sent

    def _due(self, name: str, period: int | None) -> bool:
        """Whether ``name`` is due now; advances its schedule (no bursts after a long step)."""
        if period is None:
            return True
        now = self.time_us
        nxt = self._next[name]
        if now < nxt:
            return False
        nxt += period
        if nxt <= now:
            nxt = now + period - (now - self._next[name]) % period
        self._next[name] = nxt
        return True

    def _noisy3(self, values: Sequence[float], sigma: float) -> tuple[float, float, float]:
        if sigma == 0.0:
            return (values[0], values[1], values[2])
        n = self._rng.three()
        return (values[0] + sigma * n[0], values[1] + sigma * n[1], values[2] + sigma * n[2])

    def _noise(self, attr: str) -> float:
        return 0.0 if self.noise is None else getattr(self.noise, attr)

    def hil_sensor_message(
        self, truth: tuple[Any, ...] | None = None, *, mag: bool = True, baro: bool = True
    ) -> mv.MAVLinkMessage:
        """The HIL_SENSOR of the plant's current state (noise drawn as configured)."""
        pos, _vel, att, rates, f_body, _ = self.plant.sensor_truth() if truth is None else truth
        accel = self._noisy3(f_body, self._noise("accel_mps2"))
        gyro = self._noisy3(rates, self._noise("gyro_rad_s"))
        fields_kw: dict[str, Any] = {"accel": accel, "gyro": gyro}
        if mag:
            r = rotation_body_to_ned(*att)
            m_ned = self.world.magnetic_field_ned()
            m_body = [sum(r[i][j] * m_ned[i] for i in range(3)) for j in range(3)]
            m_body = self._noisy3(m_body, self._noise("mag_ut"))
            fields_kw["mag"] = tuple(0.01 * v for v in m_body)  # µT → gauss
        if baro:
            alt = self.world.home_alt_msl_m - pos[2]
            sigma = self._noise("baro_alt_m")
            baro_alt = alt if sigma == 0.0 else self._rng.gauss(alt, sigma)
            pressure_pa = self.world.pressure_pa(baro_alt)
            fields_kw["abs_pressure"] = pressure_pa / 100.0
            fields_kw["pressure_alt"] = pressure_altitude_m(pressure_pa)
            fields_kw["temperature"] = self.world.temperature_c(alt)
        return mv.hil_sensor(self.time_us, sensor_id=0, **fields_kw)

    def hil_gps_message(self, truth: tuple[Any, ...] | None = None) -> mv.MAVLinkMessage:
        """The HIL_GPS of the plant's current state."""
        pos, vel, *_ = self.plant.sensor_truth() if truth is None else truth
        pos = self._noisy3(pos, self._noise("gps_pos_m"))
        vel = self._noisy3(vel, self._noise("gps_vel_mps"))
        lat, lon, alt = self.world.geodetic(*pos)
        speed = math.hypot(vel[0], vel[1])
        cog = None
        if speed >= GPS_COG_MIN_SPEED_MPS:
            cog = round(math.degrees(math.atan2(vel[1], vel[0])) * 100) % 36000
        return mv.hil_gps(
            self.time_us,
            GPS_FIX_3D,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            eph=GPS_EPH,
            epv=GPS_EPV,
            vel=min(round(speed * 100), mv.UINT16_MAX - 1),
            vn=_clamp_int(vel[0] * 100, *_INT16),
            ve=_clamp_int(vel[1] * 100, *_INT16),
            vd=_clamp_int(vel[2] * 100, *_INT16),
            cog=cog,
            satellites_visible=GPS_SATELLITES,
        )

    def hil_state_message(self, truth: tuple[Any, ...] | None = None) -> mv.MAVLinkMessage:
        """The HIL_STATE_QUATERNION (ground truth) of the plant's current state."""
        pos, vel, att, rates, *_ = self.plant.sensor_truth() if truth is None else truth
        lat, lon, alt = self.world.geodetic(*pos)
        acc = self.plant.acceleration()
        mg = [_clamp_int(a * G_PER_MPS2 * 1000, *_INT16) for a in acc]
        speed_cm = min(round(math.sqrt(sum(v * v for v in vel)) * 100), mv.UINT16_MAX)
        return mv.hil_state_quaternion(
            self.time_us,
            attitude_quaternion=quaternion_from_euler(*att),
            rollspeed=rates[0],
            pitchspeed=rates[1],
            yawspeed=rates[2],
            lat=round(lat * 1e7),
            lon=round(lon * 1e7),
            alt=round(alt * 1000),
            vx=_clamp_int(vel[0] * 100, *_INT16),
            vy=_clamp_int(vel[1] * 100, *_INT16),
            vz=_clamp_int(vel[2] * 100, *_INT16),
            xacc=mg[0],
            yacc=mg[1],
            zacc=mg[2],
            ind_airspeed=speed_cm,
            true_airspeed=speed_cm,
        )

    def _send_due(self) -> bool:
        """Send what is due at ``time_us``; return whether a HIL_SENSOR went out."""
        if self._due("heartbeat", self._heartbeat_period):
            self._send(
                mv.heartbeat(
                    type=mavlink2.MAV_TYPE_GENERIC,
                    autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
                    system_status=mavlink2.MAV_STATE_ACTIVE,
                )
            )
        sensor = self._due("sensor", self._sensor_period)
        gps = self._due("gps", self._gps_period)
        state = self._due("state", self._state_period)
        if not (sensor or gps or state):
            return False
        truth = self.plant.sensor_truth()
        if sensor:
            mag = self._mag_period is None or self._due("mag", self._mag_period)
            baro = self._baro_period is None or self._due("baro", self._baro_period)
            self._send(self.hil_sensor_message(truth, mag=mag, baro=baro))
            self._sensor_sent_at = self._clock()
        if gps:
            self._send(self.hil_gps_message(truth))
        if state:
            self._send(self.hil_state_message(truth))
        return sensor

    def _wait_for_actuators(self, seq_before: int) -> None:
        deadline = self._clock() + self.lockstep_timeout_s
        while self._actuator_seq == seq_before:
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                self.stats.lockstep_timeouts += 1
                self.lockstep_timed_out = True
                raise LockstepTimeout(
                    f"lockstep: no HIL_ACTUATOR_CONTROLS within {self.lockstep_timeout_s:g} s "
                    f"of the HIL_SENSOR at t = {self.time_us} µs"
                )
            self.connection.select(min(remaining, 0.05))
            self.poll()
        self.lockstep_timed_out = False

    # -- stepping

    def step(self, dt: float = TICK_S) -> None:
        """One step of ``dt`` seconds: read what the FC sent, send what is due, (lockstep)
        wait for the actuator message answering this step's HIL_SENSOR, then step the plant
        with the motors. Raises :class:`LockstepTimeout` (the plant not stepped) when the
        wait times out, ``ValueError`` for a bad ``dt``."""
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not dt > 0.0:
            raise ValueError(f"dt = {dt!r}: needs a time step in seconds > 0")
        dt_us = round(dt * 1e6)
        if dt_us < 1:
            raise ValueError(f"dt = {dt!r}: shorter than 1 µs")
        if self._started_wall is None:
            self._started_wall = self._clock()
        self.poll()
        seq_before = self._actuator_seq
        sent_sensor = self._send_due()
        if self.lockstep and sent_sensor and self.lockstep_engaged:
            self._wait_for_actuators(seq_before)
        self._check_link()
        self.plant.step(self.motor_pwm, dt_us * 1e-6)
        self.time_us += dt_us
        st = self.stats
        st.steps += 1
        st.sim_time_s += dt_us * 1e-6
        st.wall_time_s = self._clock() - self._started_wall

    def run(
        self,
        duration_s: float,
        *,
        realtime: bool | None = None,
        dt: float = TICK_S,
        sleep: Callable[[float], None] = time.sleep,
    ) -> HilStats:
        """Step for ``duration_s`` simulated seconds in steps of ``dt``. ``realtime``: pace
        the steps against the wall clock (default: unless lockstep, where the FC's answers
        pace the run). Returns the stats; :class:`LockstepTimeout` and the plant's errors
        propagate."""
        if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)):
            raise ValueError(f"duration_s = {duration_s!r}: needs seconds")
        if not duration_s >= 0.0 or not math.isfinite(duration_s):
            raise ValueError(f"duration_s = {duration_s!r}: needs finite seconds >= 0")
        if realtime is None:
            realtime = not self.lockstep
        steps = round(duration_s / dt)
        start_wall = self._clock()
        for k in range(steps):
            self.step(dt)
            if realtime:
                ahead = start_wall + (k + 1) * dt - self._clock()
                if ahead > 0.0:
                    sleep(ahead)
        return self.stats

    def close(self) -> None:
        """Close the connection."""
        close = getattr(self.connection, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> HilBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
