"""The bridge to a Betaflight SITL: the plant's state out as ``fdm_packet``, motors back.

``corequad-sim sil --fc betaflight-sitl`` replaces the inline flight controller with a real
Betaflight built for the SITL target (docs/betaflight-sitl.md). The links, all facts from the
shared protocol reference (protocols.md §1 and §9, Betaflight master @ 301d01abc40c):

=====================  =====  ===========================  ===================================
link                   port   payload                      direction
=====================  =====  ===========================  ===================================
state (FDM)            9003   ``fdm_packet``, 144 B        plant → SITL (UDP, this module)
RC (optional)          9004   ``rc_packet``, 40 B          plant → SITL (UDP, this module)
motors                 9002   ``servo_packet``, 16 B       SITL → plant (UDP, this module)
motors, raw µs         9001   ``servo_packet_raw``, 68 B   SITL → plant (parsed, not listened)
MSP                    5761   UART1 as a TCP byte stream   firmware FC link ↔ SITL (``msp_url``)
=====================  =====  ===========================  ===================================

Frames: SITL's Gazebo build expects the FC body frame Forward-Left-Up and world
North-West-Up; the plant is NED/FRD (DESIGN.md). ``fdm_packet`` does the conversion, each
sign explained where it is made.

Timing: SITL sets its clock rate from each FDM packet as Δsim/Δwall, with no upper bound
(§1.4, §9). Packets sent in a burst make the FC clock run several times fast, so
``BetaflightSitl`` paces them: never two packets closer than ``min_interval_s`` of wall time,
and a packet's sim time never ahead of the wall time elapsed since the first packet (it trails
by ``trail_s``). SITL answers each FDM packet with one servo packet; ``poll_motors`` reads
whatever has arrived without blocking and applies the newest (waiting for each reply slowed
the loop to 0.61× real time, §9).

Motor order: Betaflight QUADX numbers M1 rear-right, M2 front-right, M3 rear-left,
M4 front-left; the thesis (eq. 3.11) m1 front-left, m2 front-right, m3 rear-right, m4
rear-left. ``sim_bridge.fc.motor_order`` maps between them.

:class:`SitlFc` is SITL behind the runner's flight-controller interface
(``sim_bridge.fc.interface``).
"""

from __future__ import annotations

import calendar
import collections
import contextlib
import math
import os
import socket
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from firmware_ref.params import Params
from protocol import msp
from sim_bridge.fc.motor_order import betaflight_to_thesis
from sim_bridge.world.environment import World

if TYPE_CHECKING:
    from sim_bridge.world.plant import Plant

__all__ = [
    "BOOT_GRACE_S",
    "FDM_FORMAT",
    "FDM_PORT",
    "FDM_SIZE",
    "MAX_FDM_STEP_S",
    "MSP_UART",
    "RC_CHANNELS",
    "RC_FORMAT",
    "RC_MAX_INTERVAL_S",
    "RC_PORT",
    "RC_SIZE",
    "SERVO_FORMAT",
    "SERVO_PORT",
    "SERVO_RAW_FORMAT",
    "SERVO_RAW_PORT",
    "SERVO_RAW_SIZE",
    "SERVO_SIZE",
    "STANDARD_GRAVITY",
    "TCP_BASE_PORT",
    "BetaflightSitl",
    "FcClockProbe",
    "SitlCounters",
    "SitlFc",
    "fdm_packet",
    "parse_servo_packet",
    "parse_servo_packet_raw",
    "rc_packet",
]

# -- ports (sitl.c, serial_tcp.c) ---------------------------------------------------------------
SERVO_RAW_PORT = 9001  # servo_packet_raw, SITL → simulator ("RealFlight bridge")
SERVO_PORT = 9002  # servo_packet, SITL → simulator ("Gazebo")
FDM_PORT = 9003  # fdm_packet, simulator → SITL
RC_PORT = 9004  # rc_packet, simulator → SITL
TCP_BASE_PORT = 5760  # UART N listens on TCP 5760 + N
MSP_UART = 1  # the UART that carries MSP by default
PROBE_UART = 2  # the second MSP port (msp_uart_2 = UART2) the bridge reads SITL's clock on
MSP_RTC = 247  # MSP_RTC: the FC's real-time clock (millis()-based once set)
MSP_SET_RTC = 246  # seconds (u32) and milliseconds (u16)
MIN_GAP_RATIO = 0.9  # two FDM packets never closer in wall time than 0.9 × their Δsim

# -- packet layouts (target/SITL/target.h; native x86-64, little-endian) ------------------------
FDM_FORMAT = "<18d"  # timestamp, gyro[3], accel[3], quat[4] (w,x,y,z), vel[3], pos[3], pressure
RC_FORMAT = "<d16H"  # timestamp, channels[16] (µs, raw RX order)
SERVO_FORMAT = "<4f"  # motor_speed[4], 0..1 ((motor − idle pulse)/1000)
SERVO_RAW_FORMAT = "<H2x16f"  # motorCount, 2 padding bytes, pwm_output_raw[16] (µs)
FDM_SIZE = 144
RC_SIZE = 40
SERVO_SIZE = 16
SERVO_RAW_SIZE = 68
RC_CHANNELS = 16
for _fmt, _size in ((FDM_FORMAT, FDM_SIZE), (RC_FORMAT, RC_SIZE), (SERVO_FORMAT, SERVO_SIZE),
                    (SERVO_RAW_FORMAT, SERVO_RAW_SIZE)):  # fmt: skip
    assert struct.calcsize(_fmt) == _size, (_fmt, _size)

# -- timing (§1.4, §1.5, §1.6) ------------------------------------------------------------------
STANDARD_GRAVITY = 9.80665  # SITL's 1 g (ACC_SCALE = 256/9.80665)
MAX_FDM_STEP_S = 0.020  # SITL rescales its clock only for 0 < Δsim < 20 ms: FDM above 50 Hz
RC_MAX_INTERVAL_S = 0.150  # RC frames further apart than this raise RXLOSS
BOOT_GRACE_S = 5.0  # pwr_on_arm_grace: arming is refused for 5 s (FC time) after boot
WARMUP_MAX_S = 30.0  # the longest a warm-up waits for SITL's calibration

GENERATIONS = ("master", "4.5")  # the two sitl.c conventions (fdm_packet)
FIRST_MASTER_API = (1, 47)  # MSP API of 2025.12, the first with src/platform/SIMULATOR

_FDM = struct.Struct(FDM_FORMAT)
_RC = struct.Struct(RC_FORMAT)
_SERVO = struct.Struct(SERVO_FORMAT)
_SERVO_RAW = struct.Struct(SERVO_RAW_FORMAT)
_HALF_SQRT2 = math.sqrt(0.5)
# receive timestamps (Linux; Python's socket module does not name them): struct timespec
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_CMSG_TIMESPEC = socket.CMSG_SPACE(16)
_Quat = tuple[float, float, float, float]


# -- pure packet functions ----------------------------------------------------------------------


def fdm_packet(
    t_s: float,
    rates_frd: Sequence[float],
    specific_force_frd: Sequence[float],
    attitude_rpy: Sequence[float],
    vel_ned: Sequence[float],
    pos_ned: Sequence[float],
    world: World,
    pressure_pa: float | None = None,
    *,
    mirror_about: tuple[float, float] | None = None,
    generation: str = "master",
) -> bytes:
    """The 144-byte ``fdm_packet`` of one plant state, with the conventions that matched
    Betaflight's estimate to the plant (protocols.md §9).

    ``rates_frd`` (p, q, r) rad/s and ``specific_force_frd`` m/s² in body FRD,
    ``attitude_rpy`` ZYX Euler (φ, θ, ψ) rad, ``vel_ned`` m/s and ``pos_ned`` m from the
    ``world``'s home. ``pressure_pa`` defaults to the world's atmosphere at the altitude (the
    Gazebo build ignores it and derives the barometer from the altitude field). With
    ``mirror_about`` = (lat°, lon°) the position is sent mirrored about that point, which
    undoes the Gazebo build's own mirroring about the first packet (pass the first packet's
    true position). ``generation``: whose ``sitl.c`` reads the packet, :data:`GENERATIONS`
    (``"master"``: src/platform/SIMULATOR, 2025.12 and later; ``"4.5"``:
    src/main/target/SITL of 4.5 and earlier, which negates the yaw rate and sets its attitude
    straight from the packet's quaternion)."""
    if generation not in GENERATIONS:
        raise ValueError(f"generation {generation!r}: expected one of {', '.join(GENERATIONS)}")
    values = (t_s, *rates_frd, *specific_force_frd, *attitude_rpy, *vel_ned, *pos_ned)
    if len(values) != 16:
        raise ValueError(f"fdm_packet: expected 1 + 5×3 values, got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"fdm_packet: non-finite input {values!r}")
    p, q, r = rates_frd
    fx, fy, fz = specific_force_frd
    vn, ve, vd = vel_ned
    lat, lon, alt = world.geodetic(*pos_ned)
    if mirror_about is not None:
        lat, lon = 2.0 * mirror_about[0] - lat, 2.0 * mirror_about[1] - lon
    if pressure_pa is None:
        pressure_pa = world.pressure_pa(alt)
    # Accelerometer: SITL reads acc = −packet (1 g = 256 LSB) and wants the specific force in
    # its body frame, Forward-Left-Up. FRD → FLU negates y and z, so the packet's negated FLU
    # specific force is (−fx, +fy, +fz) of the FRD one. Level and still: FRD (0, 0, −g) →
    # packet (0, 0, −g) → SITL reads +256 on Z (§1.3, verified).
    accel = (-fx, fy, fz)
    # Gyro: SITL's Gazebo path reads roll = +pkt[0], pitch = −pkt[1], yaw = +pkt[2] (§1.3) and
    # wants Betaflight's body rates: roll right-wing-down, pitch nose-down, yaw counter-
    # clockwise from above positive — the FLU rates (p, −q_FRD, −r_FRD). §9 writes the packet
    # as (p, −q, r) with *its* q nose-down and r counter-clockwise positive, i.e. in FLU rates;
    # in our FRD rates (q nose-up, r clockwise positive) the same packet is (p, +q, −r):
    # pitch = −pkt[1] = −q_FRD (nose-down positive), yaw = +pkt[2] = −r_FRD (CCW positive).
    # (The in-tree harness says the same: pitch and yaw negated from nose-down/CW rates.)
    gyro = (p, q, -r)
    quat = _packet_quaternion(*attitude_rpy)
    if generation == "4.5":
        # 4.5's sitl.c reads yaw = −pkt[2] (roll and pitch as master), so CCW-positive yaw is
        # +r_FRD; and it takes the packet quaternion as its own attitude (imuSetAttitudeQuat,
        # no USE_IMU_CALC, no Gazebo re-framing). Measured on 4.5.5: the body FRD → NED
        # quaternion reads back as MSP_ATTITUDE roll +φ, pitch −θ (nose down positive, as
        # master's estimate) and heading ψ; its FLU → NWU form reads pitch and yaw inverted.
        gyro = (p, q, r)
        quat = _quat_zyx(*attitude_rpy)
    # Velocity ENU (SITL: N = [1], E = [0], D = −[2]); position (lon°, lat°, alt m).
    data = _FDM.pack(t_s, *gyro, *accel, *quat, ve, vn, -vd, lon, lat, alt, pressure_pa)
    return data


def _packet_quaternion(roll: float, pitch: float, yaw: float) -> _Quat:
    """The packet quaternion (w, x, y, z) of a ZYX attitude. SITL (Gazebo build) takes the
    packet q, negates y and z (undoing a conjugation by Rx(π)) and pre-multiplies Rz(+90°) to
    get its body(FLU)→world(NWU) attitude (§1.3). §9: pre-multiply the plant's FLU→NWU
    quaternion by Rz(−90°), then send (w, x, −y, −z). With USE_IMU_CALC (master's default)
    this quaternion only drives the synthetic compass; the attitude is estimated."""
    q_ned = _quat_zyx(roll, pitch, yaw)  # body FRD → NED
    # FRD→FLU and NED→NWU are both Rx(π): q_NWU←FLU = Rx(π)·q·Rx(π)⁻¹ = (w, x, −y, −z).
    q_nwu = _conj_rx_pi(q_ned)
    rz_m90 = (_HALF_SQRT2, 0.0, 0.0, -_HALF_SQRT2)
    return _conj_rx_pi(_quat_mul(rz_m90, q_nwu))


def _quat_zyx(roll: float, pitch: float, yaw: float) -> _Quat:
    """q = qz(ψ)·qy(θ)·qx(φ), the quaternion of R = Z(ψ)·Y(θ)·X(φ) (body → world)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _quat_mul(a: _Quat, b: _Quat) -> _Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _conj_rx_pi(q: _Quat) -> _Quat:
    return (q[0], q[1], -q[2], -q[3])


def parse_servo_packet(data: bytes) -> tuple[float, float, float, float] | None:
    """The four motor values (Betaflight order M1..M4, 0..1; −1..1 in 3D mode) of a 16-byte
    ``servo_packet``; None for any other size or a non-finite value. Never raises."""
    if len(data) != SERVO_SIZE:
        return None
    m = _SERVO.unpack(data)
    if not all(math.isfinite(v) for v in m):
        return None
    return m  # type: ignore[return-value]


def parse_servo_packet_raw(data: bytes) -> tuple[int, tuple[float, ...]] | None:
    """(motorCount, the 16 raw outputs in µs: motors first, servos after) of a 68-byte
    ``servo_packet_raw`` (2 padding bytes after motorCount); None for any other size."""
    if len(data) != SERVO_RAW_SIZE:
        return None
    count, *raw = _SERVO_RAW.unpack(data)
    return count, tuple(raw)


def rc_packet(t_s: float, channels_us: Sequence[int]) -> bytes:
    """The 40-byte ``rc_packet``: channels in raw RX order (before rcmap; Betaflight's default
    map is AETR: roll, pitch, throttle, yaw, AUX1, AUX2, ...), µs. Fewer than 16 channels are
    padded with 0, which Betaflight treats as an invalid pulse (below ``rx_min_usec``) and
    handles with its per-channel ``rxfail`` setting."""
    if not 1 <= len(channels_us) <= RC_CHANNELS:
        raise ValueError(f"rc_packet: 1..{RC_CHANNELS} channels, got {len(channels_us)}")
    if not math.isfinite(t_s):
        raise ValueError(f"rc_packet: timestamp {t_s!r} is not finite")
    ch = [int(c) for c in channels_us]
    for c in ch:
        if not 0 <= c <= 0xFFFF:
            raise ValueError(f"rc_packet: channel value {c} µs is outside 0..65535")
    ch += [0] * (RC_CHANNELS - len(ch))
    return _RC.pack(t_s, *ch)


# -- the link -----------------------------------------------------------------------------------


@dataclass
class SitlCounters:
    """What the link did. ``stale``: valid servo packets that a newer one in the same poll
    superseded; ``bad``: datagrams of the wrong size or with non-finite values;
    ``skipped``: FDM sends refused by the pacing (``pacing="skip"``); ``reanchored``: times
    the pacing re-based on the wall clock after the simulation fell behind it;
    ``long_steps``: packets more than ``MAX_FDM_STEP_S`` of sim time after the previous (SITL
    keeps its old clock rate); ``waited_s``: wall time slept by the pacing;
    ``clock_ratio_max``: the largest Δsim/Δwall between two consecutive packets, as they
    left (what SITL computes from them also carries its own receive delay)."""

    fdm_sent: int = 0
    skipped: int = 0
    rc_sent: int = 0
    send_errors: int = 0
    replies: int = 0
    stale: int = 0
    bad: int = 0
    reanchored: int = 0
    long_steps: int = 0
    waited_s: float = 0.0
    clock_ratio_max: float = 0.0


def _yield() -> None:
    with contextlib.suppress(AttributeError, OSError):
        os.sched_yield()


class BetaflightSitl:
    """The UDP link to one Betaflight SITL, paced for its clock (module docstring).

    ``host``: where SITL runs (FDM to ``host:fdm_port``, RC to ``host:rc_port``; the MSP URL
    names it too). Servo packets are received on ``listen_host:servo_port`` (default
    127.0.0.1:9002; SITL sends them to its ``--ip``, default 127.0.0.1). Port 0 binds a free
    port (tests); ``servo_address`` tells which.

    Pacing: two FDM packets are never closer in wall time than ``min_gap_ratio`` (0.9) of
    their Δsim, nor than ``min_interval_s``; a packet's sim time since the first packet may
    not exceed the wall time since it minus ``trail_s``.
    A packet that is not yet due is slept for (``pacing="wait"``: the link then paces the
    caller's loop) or refused (``pacing="skip"``: ``send_state`` returns False). When the
    simulation falls more than ``max_lag_s`` behind that schedule the schedule is re-based on
    the wall clock, so a slow spell is not followed by a catch-up burst: every pair of
    packets gives SITL a Δsim/Δwall of at most 1/0.9. The last ``spin_s`` of a wait may be
    spent polling the clock instead of sleeping (default 0: sleep only). Spinning keeps the
    intervals even where sleeps overshoot, but on a 2-core host it takes the core SITL's
    receive thread needs: SITL stamps a packet when that thread takes it, so packets it takes
    late in a bunch run its clock fast (measured: 1.01–1.27× with a spinning sender, 1.002×
    with a sleeping one). ``clock`` (s, monotonic) and ``sleep`` are injectable for tests.

    Per tick (e.g. 1 kHz, FDM every tick or every 2nd)::

        sitl.send_state(t, plant, world)      # when the runner wants an FDM packet
        pwm = sitl.poll_motors() or pwm       # newest motors, thesis order, never blocks
        plant.step(pwm, dt)

    or ``pwm = sitl.exchange(t, plant, world, send=...)``, which does both and holds the last
    motors between replies.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        *,
        fdm_port: int = FDM_PORT,
        rc_port: int = RC_PORT,
        servo_port: int = SERVO_PORT,
        listen_host: str = "127.0.0.1",
        msp_port: int = TCP_BASE_PORT + MSP_UART,
        min_interval_s: float = 0.0008,
        trail_s: float = 0.001,
        max_lag_s: float = 0.002,
        pacing: str = "wait",
        spin_s: float = 0.0,
        min_gap_ratio: float = MIN_GAP_RATIO,
        mirror_gps: bool = False,
        generation: str = "master",
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if pacing not in ("wait", "skip"):
            raise ValueError(f"pacing {pacing!r}: expected 'wait' or 'skip'")
        for name, value in (("min_interval_s", min_interval_s), ("trail_s", trail_s),
                            ("max_lag_s", max_lag_s), ("spin_s", spin_s)):  # fmt: skip
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a non-negative number of seconds, got {value!r}")
        for name, port in (("fdm_port", fdm_port), ("rc_port", rc_port),
                           ("servo_port", servo_port), ("msp_port", msp_port)):  # fmt: skip
            if not 0 <= port <= 0xFFFF:
                raise ValueError(f"{name} {port!r} is not a UDP/TCP port number")
        try:
            self._host_ip = socket.gethostbyname(host)
        except OSError as e:
            raise ValueError(f"SITL host {host!r} does not resolve: {e}") from None
        self.host = host
        self.fdm_port = fdm_port
        self.rc_port = rc_port
        self.msp_port = msp_port
        self.min_interval_s = min_interval_s
        self.trail_s = trail_s
        self.max_lag_s = max_lag_s
        self.pacing = pacing
        self.spin_s = spin_s
        if not 0.0 <= min_gap_ratio <= 1.0:
            raise ValueError(f"min_gap_ratio {min_gap_ratio!r} is not in [0, 1]")
        self.min_gap_ratio = min_gap_ratio
        self.mirror_gps = mirror_gps
        if generation not in GENERATIONS:
            raise ValueError(f"generation {generation!r}: expected one of {', '.join(GENERATIONS)}")
        self.generation = generation  # whose sitl.c reads the packets (fdm_packet)
        self._clock = clock
        self._sleep = sleep
        self.counters = SitlCounters()
        self._latencies: collections.deque[float] = collections.deque(maxlen=10000)
        self._ratios: collections.deque[float] = collections.deque(maxlen=100_000)
        self._sent_real: collections.deque[float] = collections.deque(maxlen=256)
        self._epoch: tuple[float, float] | None = None  # (wall, sim) the schedule counts from
        self._first: tuple[float, float] | None = None  # (wall, sim) of the first FDM packet
        self._last_t = -math.inf
        self._last_wall = -math.inf
        self._gps_origin: tuple[float, float] | None = None
        self._motors = (0.0, 0.0, 0.0, 0.0)
        self._last_reply_wall: float | None = None
        self._kernel_stamps = False
        self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._tx.setblocking(False)
            self._rx.setblocking(False)
            self._rx.bind((listen_host, servo_port))
        except OSError as e:
            self.close()
            raise OSError(
                f"cannot listen for servo packets on {listen_host}:{servo_port}: {e.strerror}"
            ) from e
        try:
            self._rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            self._kernel_stamps = True
        except OSError:  # no receive timestamps here: replies are timed when polled
            pass

    # -- addresses ------------------------------------------------------------------------------

    @property
    def msp_url(self) -> str:
        """The pyserial URL of SITL's MSP UART (UART1 → TCP 5761) for the firmware's FC link."""
        return f"socket://{self.host}:{self.msp_port}"

    @property
    def servo_address(self) -> tuple[str, int]:
        """(address, port) the servo packets are received on."""
        return self._rx.getsockname()

    @property
    def fdm_address(self) -> tuple[str, int]:
        return (self._host_ip, self.fdm_port)

    @property
    def rc_address(self) -> tuple[str, int]:
        return (self._host_ip, self.rc_port)

    # -- sending --------------------------------------------------------------------------------

    def send_state(self, t_s: float, plant: Plant, world: World) -> bool:
        """Send the plant's state at sim time ``t_s`` (s) as an FDM packet, paced (class
        docstring). ``plant``: a ``sim_bridge.world.plant.Plant`` (anything with
        ``sensor_truth()``).
        Returns whether the packet went out (False: refused by ``pacing="skip"``)."""
        if not self._due(t_s):
            return False
        pos, vel, att, rates, f_body, _ = plant.sensor_truth()
        origin = None
        if self.mirror_gps:
            if self._gps_origin is None:
                self._gps_origin = world.geodetic(*pos)[:2]
            origin = self._gps_origin
        packet = fdm_packet(
            t_s, rates, f_body, att, vel, pos, world,
            mirror_about=origin, generation=self.generation,
        )  # fmt: skip
        self._transmit(t_s, packet)
        return True

    def send_fdm(self, t_s: float, packet: bytes) -> bool:
        """Send a ready-made 144-byte FDM packet stamped ``t_s``, paced like ``send_state``."""
        if len(packet) != FDM_SIZE:
            raise ValueError(f"FDM packet: expected {FDM_SIZE} bytes, got {len(packet)}")
        if not self._due(t_s):
            return False
        self._transmit(t_s, bytes(packet))
        return True

    def send_rc(self, t_s: float, channels_us: Sequence[int]) -> None:
        """Send an RC packet (only read by a SITL using ``FEATURE_RX_UDP``, master's default;
        keep them under ``RC_MAX_INTERVAL_S`` apart)."""
        data = rc_packet(t_s, channels_us)
        try:
            self._tx.sendto(data, self.rc_address)
            self.counters.rc_sent += 1
        except OSError:
            self.counters.send_errors += 1

    def _due(self, t_s: float) -> bool:
        """Apply the pacing rules to a packet stamped ``t_s``: wait or refuse."""
        if not math.isfinite(t_s):
            raise ValueError(f"FDM timestamp {t_s!r} is not finite")
        if self._epoch is None:
            return True
        if not t_s > self._last_t:
            # SITL drops packets whose timestamp decreases and gets no clock rate from Δsim = 0
            raise ValueError(
                f"FDM timestamp {t_s!r} s is not after the last sent {self._last_t!r} s"
            )
        now = self._clock()
        wall0, sim0 = self._epoch
        due = wall0 + (t_s - sim0) + self.trail_s
        if now - due > self.max_lag_s:
            # Behind the schedule: re-base it here, so that when the simulation speeds up
            # again its packets stay paced at real time instead of bunching to catch up.
            self._epoch = (now - (t_s - sim0) - self.trail_s, sim0)
            self.counters.reanchored += 1
            due = now
        gap = max(self.min_interval_s, self.min_gap_ratio * (t_s - self._last_t))
        release = max(due, self._last_wall + gap)
        if now >= release:
            return True
        if self.pacing == "skip":
            self.counters.skipped += 1
            return False
        while now < release:
            if release - now > self.spin_s:
                self._sleep(release - now - self.spin_s)
            later = self._clock()  # within spin_s of the release: spin on the clock
            self.counters.waited_s += later - now
            now = later
        return True

    def _transmit(self, t_s: float, data: bytes) -> None:
        try:
            self._tx.sendto(data, self.fdm_address)
        except OSError:
            self.counters.send_errors += 1
        # Let SITL's receive thread, woken by this datagram, take it now: while this process
        # computes the next tick on the same core, the scheduler may hold the thread back
        # until the next packet queues behind it, and SITL's per-packet clock rate leaps.
        _yield()
        wall = self._clock()  # after the send: the next packet's interval counts from here
        c = self.counters
        if self._epoch is None:
            self._epoch = self._first = (wall, t_s)
        else:
            d_sim, d_wall = t_s - self._last_t, wall - self._last_wall
            if d_sim >= MAX_FDM_STEP_S:
                c.long_steps += 1
            elif d_wall > 0.0:
                ratio = d_sim / d_wall
                c.clock_ratio_max = max(c.clock_ratio_max, ratio)
                self._ratios.append(ratio)
        self._last_t, self._last_wall = t_s, wall
        c.fdm_sent += 1
        self._sent_real.append(time.time())  # the kernel's receive stamps are CLOCK_REALTIME

    # -- receiving ------------------------------------------------------------------------------

    def poll_motors(self) -> tuple[float, float, float, float] | None:
        """Read every servo packet waiting, without blocking; apply the newest valid one and
        return it in thesis order, clamped to [0, 1]; None when none arrived. Malformed
        datagrams are counted (``counters.bad``) and ignored."""
        newest = None
        c = self.counters
        while True:
            try:
                data, arrival = self._receive()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error queued on the socket: not a packet
                c.bad += 1
                continue
            m = parse_servo_packet(data)
            if m is None:
                c.bad += 1
                continue
            if self.generation == "4.5":
                # 4.5's sitl.c sends the motors in the Gazebo ArduCopter plugin's order:
                # packet [0..3] = M2, M3, M4, M1 (pwmCompleteMotorUpdate); master sends M1..M4
                m = (m[3], m[0], m[1], m[2])
            c.replies += 1
            self._note_reply(arrival)
            if newest is not None:
                c.stale += 1
            newest = m
        if newest is None:
            return None
        self._last_reply_wall = self._clock()
        self._motors = betaflight_to_thesis(tuple(min(1.0, max(0.0, v)) for v in newest))
        return self._motors

    def _receive(self) -> tuple[bytes, float]:
        """One datagram and when it reached the socket (the kernel's stamp where there is
        one, so the delay of the caller's poll does not count)."""
        if not self._kernel_stamps:
            data = self._rx.recv(2048)
            return data, time.time()
        data, ancillary, _, _ = self._rx.recvmsg(2048, _CMSG_TIMESPEC)
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                return data, sec + nsec * 1e-9
        return data, time.time()

    def _note_reply(self, arrival: float) -> None:
        """Reply latency: servo packets carry no sequence number, so a reply is timed from
        the newest FDM packet sent before it arrived — a lower bound on the true latency,
        exact while replies come back within one FDM interval."""
        for sent in reversed(self._sent_real):
            if sent <= arrival:
                self._latencies.append(arrival - sent)
                return

    @property
    def motors(self) -> tuple[float, float, float, float]:
        """The motor command in force (thesis order): the newest reply, zeros before any."""
        return self._motors

    def reply_age_s(self) -> float | None:
        """Wall time since the last servo packet arrived (None: none yet)."""
        if self._last_reply_wall is None:
            return None
        return self._clock() - self._last_reply_wall

    def exchange(
        self, t_s: float, plant: Plant, world: World, send: bool = True
    ) -> tuple[float, float, float, float]:
        """One runner tick: send the state (if ``send``), poll, and return the motor command
        in force (thesis order)."""
        if send:
            self.send_state(t_s, plant, world)
        self.poll_motors()
        return self._motors

    # -- reporting and life cycle -----------------------------------------------------------------

    def stats(self) -> dict[str, float | int | None]:
        """The counters, plus ``unanswered`` (FDM packets sent less replies: SITL answers
        each at most once), the reply fraction, the reply latency (s; see ``_note_reply``)
        median/p90/max, and the mean clock ratio Δsim/Δwall since the first packet."""
        out: dict[str, float | int | None] = asdict(self.counters)
        out["unanswered"] = max(0, self.counters.fdm_sent - self.counters.replies)
        lat = sorted(self._latencies)
        n = len(lat)
        out["latency_median_s"] = lat[n // 2] if n else None
        out["latency_p90_s"] = lat[min(n - 1, (9 * n) // 10)] if n else None
        out["latency_max_s"] = lat[-1] if n else None
        sent = self.counters.fdm_sent
        out["reply_fraction"] = self.counters.replies / sent if sent else None
        ratio = None
        if self._first is not None and self._last_wall > self._first[0]:
            ratio = (self._last_t - self._first[1]) / (self._last_wall - self._first[0])
        out["clock_ratio_mean"] = ratio
        pairs = sorted(self._ratios)
        n = len(pairs)
        out["send_ratio_p50"] = pairs[n // 2] if n else None
        out["send_ratio_p99"] = pairs[min(n - 1, (99 * n) // 100)] if n else None
        return out

    def close(self) -> None:
        self._tx.close()
        self._rx.close()

    def __enter__(self) -> BetaflightSitl:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- SITL's own clock ------------------------------------------------------------------------


def generation_for(api_version: tuple[int, int]) -> str:
    """The ``sitl.c`` conventions of the Betaflight whose MSP API version this is (4.5.5 is
    1.46 and has src/main/target/SITL; 2025.12 is 1.47 and moved SITL to
    src/platform/SIMULATOR; verified against 4.5.5 and master 301d01a)."""
    return "master" if tuple(api_version) >= FIRST_MASTER_API else "4.5"


def _ask(host: str, port: int, cmd: int, timeout_s: float) -> dict[str, Any]:
    """One MSP request over a short connection of its own; the reply's fields."""
    parser = msp.MspParser(msp.DIR_REPLY + msp.DIR_ERROR)
    deadline = time.monotonic() + timeout_s
    with socket.create_connection((host, port), timeout=timeout_s) as sock:
        sock.sendall(msp.encode_request(cmd))
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise OSError(f"no {msp.command_name(cmd)} from {host}:{port} in {timeout_s:g} s")
            sock.settimeout(left)
            data = sock.recv(1024)
            if not data:
                raise OSError(f"{host}:{port} closed the connection")
            for frame in parser.feed(data):
                if frame.cmd == cmd:
                    return msp.decode_payload(cmd, bytes(frame.payload))


def identify(host: str, port: int, timeout_s: float = 3.0) -> tuple[int, int]:
    """SITL's MSP API version, asked over one short connection to its MSP port (before the
    firmware's link opens it). ``OSError`` if SITL does not answer."""
    f = _ask(host, port, msp.MSP_API_VERSION, timeout_s)
    return (f["apiVersionMajor"], f["apiVersionMinor"])


def arming_flags(host: str, port: int, timeout_s: float = 3.0) -> list[str]:
    """The names of what keeps SITL from arming now (MSP_STATUS_EX), asked as
    :func:`identify` asks."""
    api = identify(host, port, timeout_s)
    f = _ask(host, port, msp.MSP_STATUS_EX, timeout_s)
    return msp.arming_disable_flag_names(
        f["armingDisableFlags"], f["armingDisableFlagsCount"], api_version=api
    )


class FcClockProbe:
    """Betaflight's own clock during a run, read over a second MSP port.

    SITL's ``millis()`` runs at wall time × its ``simRate`` (module docstring), so what it
    believes the time is can drift from the simulation's even when the packets leave evenly.
    This reads it: on connecting to the MSP port ``host:port`` (SITL's UART2 with
    ``msp_uart_2 = UART2``: TCP 5762, so the firmware's link on UART1 is untouched) it sets
    the FC's real-time clock (MSP_SET_RTC), which Betaflight then keeps as an offset on
    ``millis()``; every ``every_s`` of sim time it asks MSP_RTC back. A reply is dated at the
    middle of its request's round trip in sim time. ``ratios`` are Δfc/Δsim over pairs of
    replies at least ``window_s`` of sim time apart: 1.0 when SITL's clock keeps sim time,
    1.2 when it runs 20 % fast. The round trip (up to a serial task period, 10 ms, each way)
    bounds one ratio's error by about 2·0.01/``window_s``. ``error`` says why nothing was
    measured (the port is closed: SITL not provisioned with a second MSP port)."""

    RTC_EPOCH_S = 1_000_000_000  # what the FC's clock is set to at the first sample

    def __init__(self, host: str, port: int, *, every_s: float = 0.25,
                 window_s: float = 2.0) -> None:  # fmt: skip
        self.every_s = every_s
        self.window_s = window_s
        self.samples: list[tuple[float, int]] = []  # (sim s, fc ms)
        self.error: str | None = None
        self._parser = msp.MspParser(msp.DIR_REPLY + msp.DIR_ERROR)
        self._pending: float | None = None
        self._next = 0.0
        self._sock: socket.socket | None = None
        try:
            sock = socket.create_connection((host, port), timeout=1.0)
        except OSError as e:
            self.error = f"no MSP port at {host}:{port} ({e.strerror or e})"
            return
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._send(msp.encode_request(MSP_SET_RTC, struct.pack("<IH", self.RTC_EPOCH_S, 0)))

    def _send(self, data: bytes) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendall(data)
        except OSError as e:
            self.error = f"MSP port lost ({e.strerror or e})"
            self.close()

    def poll(self, t_s: float) -> None:
        """Read what came back; ask again when due. ``t_s``: the simulation's time now."""
        sock = self._sock
        if sock is None:
            return
        try:
            data = sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            data = None
        except OSError as e:
            self.error = f"MSP port lost ({e.strerror or e})"
            self.close()
            return
        if data == b"":
            self.error = "SITL closed the MSP port"
            self.close()
            return
        for frame in self._parser.feed(data or b""):
            if frame.cmd == MSP_RTC and self._pending is not None:
                fc_ms = _rtc_millis(bytes(frame.payload))
                if fc_ms is not None:
                    self.samples.append(((self._pending + t_s) / 2, fc_ms))
                self._pending = None
        if self._pending is not None and t_s - self._pending > 1.0:
            self._pending = None  # unanswered: ask again
        if self._pending is None and t_s >= self._next:
            self._pending = t_s
            self._next = t_s + self.every_s
            self._send(msp.encode_request(MSP_RTC))

    @property
    def ratios(self) -> list[float]:
        out = []
        samples = self.samples
        j = 0
        for t0, fc0 in samples:
            while j < len(samples) and samples[j][0] - t0 < self.window_s:
                j += 1
            if j == len(samples):
                break
            t1, fc1 = samples[j]
            out.append((fc1 - fc0) / 1000.0 / (t1 - t0))
        return out

    def stats(self) -> dict[str, float | None]:
        """``fc_clock_ratio_p50`` / ``_p1`` / ``_p99`` of :attr:`ratios`, and
        ``fc_clock_ratio_run`` from the first reply to the last."""
        r = sorted(self.ratios)
        n = len(r)
        run = None
        if len(self.samples) > 1 and self.samples[-1][0] > self.samples[0][0]:
            (t0, f0), (t1, f1) = self.samples[0], self.samples[-1]
            run = (f1 - f0) / 1000.0 / (t1 - t0)
        return {
            "fc_clock_ratio_p50": r[n // 2] if n else None,
            "fc_clock_ratio_p1": r[n // 100] if n else None,
            "fc_clock_ratio_p99": r[min(n - 1, (99 * n) // 100)] if n else None,
            "fc_clock_ratio_run": run,
        }

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _rtc_millis(payload: bytes) -> int | None:
    """MSP_RTC's date and time (year u16, month, day, hours, minutes, seconds, millis u16)
    as milliseconds since 1970; None for an empty reply (the FC's clock is not set)."""
    if len(payload) < 9:
        return None
    year, month, day, hours, minutes, seconds, millis = struct.unpack_from("<HBBBBBH", payload)
    try:
        stamp = calendar.timegm((year, month, day, hours, minutes, seconds, 0, 0, 0))
    except (ValueError, OverflowError):
        return None
    return stamp * 1000 + millis


# -- behind the runner's flight-controller interface (sim_bridge.fc.interface) ----------------


class SitlFc:
    """``--fc betaflight-sitl``: Betaflight's SITL build is the flight controller. The plant
    feeds its state packet over UDP and flies the motor outputs it sends back; the firmware's
    FC link talks MSP to SITL's UART1 TCP port. Runs in real time: SITL's clock follows
    the packets' pace, so the bridge paces each state packet against the wall clock itself
    (sim time trailing wall time by ``trail_s``); see docs/betaflight-sitl.md.

    ``ports`` are :class:`BetaflightSitl`'s options, plus ``fdm_every`` (runner ticks per
    state packet, default 2: 500 Hz at the 1 kHz tick), ``probe_port`` (the second MSP
    port :class:`FcClockProbe` reads SITL's clock on; default TCP 5760 + 2, None: none) and
    ``warmup_s``: with ``plant`` given, SITL is fed the plant at rest this long before the
    run's t = 0 (default ``BOOT_GRACE_S`` + 0.5: Betaflight refuses to arm for its first 5 s
    of FC time, and the scenario's t = 0 is taken as well after power-on, as for the
    virtual F411; 0 for a SITL that has been running). SITL
    takes the rate of its clock from each pair of packets and the error of one interval
    weighs in squared, so fewer packets keep its clock closer: at 1 kHz a receive jitter of
    0.1 ms makes it run about 1 % fast, at 500 Hz a quarter of that."""

    protocol = "msp"
    measures_imu = True
    realtime = True
    paces = True  # the bridge paces: a second pacer would only see its trail as lateness

    def __init__(self, params: Params, host: str, world: World, ports: dict[str, Any],
                 plant: Plant | None = None) -> None:  # fmt: skip
        from sim_bridge.links import open_link

        options = dict(ports)
        if "generation" not in options:  # whose sitl.c: from the MSP API version SITL reports
            port = options.get("msp_port", TCP_BASE_PORT + MSP_UART)
            try:
                self.api_version = identify(host, port)
            except OSError as exc:
                raise ValueError(
                    f"Betaflight SITL at {host}:{port} did not identify itself ({exc}); is "
                    "SITL running? see docs/betaflight-sitl.md"
                ) from None
            options["generation"] = generation_for(self.api_version)
        self.fdm_every = int(options.pop("fdm_every", 2))
        probe_port = options.pop("probe_port", TCP_BASE_PORT + PROBE_UART)
        warmup_s = float(options.pop("warmup_s", BOOT_GRACE_S + 0.5))
        if self.fdm_every < 1:
            raise ValueError(f"fdm_every {self.fdm_every!r}: at least one tick per packet")
        self.sitl = BetaflightSitl(host, **options)
        self.world = world
        self._ticks = 0
        self.offset_s = 0.0  # SITL's packet time at the run's t = 0 (after the warm-up)
        self.warmup_s = 0.0
        if plant is not None and warmup_s > 0:
            self._warm_up(plant, warmup_s)
        try:
            self.uart = open_link(self.sitl.msp_url, baud=params["fc.baud"])
        except OSError as exc:
            self.sitl.close()
            raise ValueError(
                f"cannot reach Betaflight SITL's MSP port at {self.sitl.msp_url} ({exc}); "
                "is SITL running? see docs/betaflight-sitl.md"
            ) from None
        self.probe = None if probe_port is None else FcClockProbe(host, probe_port)

    def _warm_up(self, plant: Plant, seconds: float) -> None:
        """The plant at rest for ``seconds``, at the packets' pace, and on (at most
        ``WARMUP_MAX_S``) while SITL still reports BOOT_GRACE_TIME or CALIBRATING: 4.5's
        sensor calibration ends some 11 s after boot, master's within its 5 s grace."""
        period = self.fdm_every * 1e-3
        k, t, check_at = 0, 0.0, seconds
        while True:
            self.sitl.exchange(t, plant, self.world)
            k += 1
            t = k * period
            if t >= check_at:
                if t >= WARMUP_MAX_S or not self._still_starting():
                    break
                check_at = t + 0.5
        self.sitl.poll_motors()
        self.offset_s = self.warmup_s = t

    def _still_starting(self) -> bool:
        """Whether SITL still refuses to arm for its boot grace or a calibration (asked over
        a short MSP connection: the firmware's link has not opened the port yet)."""
        try:
            flags = arming_flags(self.sitl.host, self.sitl.msp_port)
        except OSError:
            return True
        return bool({"BOOT_GRACE_TIME", "CALIBRATING"} & set(flags))

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        k = self._ticks
        self._ticks = k + 1
        t = now_us * 1e-6
        if self.probe is not None:
            self.probe.poll(t)
        send = k % self.fdm_every == 0
        return self.sitl.exchange(t + self.offset_s, plant, self.world, send=send)

    def metrics(self) -> dict[str, Any]:
        st = self.sitl.stats()
        out = {
            "sitl_generation": self.sitl.generation,
            "sitl_warmup_s": round(self.warmup_s, 3),
            "sitl_reply_fraction": st.get("reply_fraction"),
            "sitl_latency_median_s": st.get("latency_median_s"),
            "sitl_send_ratio_p50": st.get("send_ratio_p50"),
            "sitl_send_ratio_p99": st.get("send_ratio_p99"),
        }
        if self.probe is not None:
            out.update(self.probe.stats())
            if self.probe.error is not None:
                out["fc_clock_note"] = self.probe.error
        return out

    def close(self) -> None:
        self.uart.close()
        self.sitl.close()
        if self.probe is not None:
            self.probe.close()
