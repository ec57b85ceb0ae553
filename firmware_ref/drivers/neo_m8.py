"""u-blox NEO-M8 GNSS receiver on a UART: autobaud, UBX configuration, NAV-PVT or NMEA fixes,
local NED position and velocity from home.

Facts: ``/work/shared/reference/sensors.md`` §3 (UBX: frames, NAV-PVT, CFG-PRT/MSG/RATE/NAV5,
the §3.5 byte vectors, factory defaults §3.6) and §4 (NMEA as the M8 emits it). Frames are
built and parsed by ``protocol.ubx``, ``protocol.nmea`` and ``protocol.gnss``; this module
never touches a byte of a frame itself.

The start-up handshake, as :class:`NeoM8` runs it from ``update(now_us)``
--------------------------------------------------------------------------
``probe``
    Autobaud, as PX4 and ArduPilot do it: for each rate of :attr:`NeoM8.bauds` (the
    configured ``gps.baud`` first, in case the receiver is already there after a warm
    restart of the ESP32; then its power-on ``gps.boot_baud`` 9600; then the other common
    rates) set the host UART, send CFG-PRT for UART1 *at that same rate* with our protocol
    masks and wait for its ACK-ACK. A rate where nothing valid arrives is given up after
    ``gps.ack_timeout_ms``; where valid frames arrive (the factory NMEA set) the wait is
    stretched to ``gps.probe_timeout_ms``, because the receiver queues its ACK behind the
    NMEA it is already sending: a factory epoch (RMC, VTG, GGA, 2 GSA, 7 GSV, GLL: 760
    bytes in the BN-880 capture of CORPUS) takes 0.8 s at 9600 baud (PX4 notes the same of
    the M10: "it can't respond with an ACK until the current sentence has completed
    transmission", and waits 2 s there).
    A rate that talks but never ACKs after ``gps.ack_retries`` probes is a receiver that
    ignores UBX input: the driver stays there in NMEA fallback (``run``, not configured).
    Two whole cycles of rates without one valid frame make the driver FAILED; it keeps
    cycling, so a receiver that powers up late is still found.
``switch``
    The receiver answered at a rate other than ``gps.baud``: send CFG-PRT with the new rate
    at the old one. Whether its ACK comes back is not dependable: the receiver queues it at
    the old rate, but its port may change before the ACK is out, and then the ACK is lost or
    garbled. Public drivers do not rely on it (PX4: "no ACK is expected here, but read the
    buffer anyway in case we actually get an ACK"; ArduPilot sends ``$PUBX,41`` and waits
    for nothing). So the driver switches the host UART as soon as that ACK arrives, or,
    without one, once its own frame and a possible 10-byte ACK have left the line at the old
    rate plus ``gps.baud_switch_ms`` (changing a UART's rate with bytes still in its TX FIFO
    would garble them). An ACK-NAK (the rate refused) keeps the old rate.
``verify``
    At the new rate the same CFG-PRT again: its ACK proves both ends agree. No answer after
    ``gps.ack_retries`` sends: back to ``probe``.
``config``
    One message at a time, each waiting ``gps.ack_timeout_ms`` for its ACK-ACK, resent up
    to ``gps.ack_retries`` times: CFG-RATE (``gps.meas_rate_ms``, navRate 1, GPS time),
    CFG-MSG NAV-PVT (8-byte form: rate 1 on UART1, 0 on the other ports), with
    ``gps.nmea_off`` CFG-MSG rate 0 (3-byte form, current port) for each of the factory
    sentences GGA GLL GSA GSV RMC VTG, and CFG-NAV5 (mask 0x0001, dynModel
    ``gps.dyn_model``). An ACK-NAK, or no answer after the retries, is counted, the step is
    listed in :attr:`NeoM8.failed_steps` and the next step follows: the receiver still works
    on its defaults (a refused CFG-RATE means 1 Hz fixes, so the fix timeout becomes
    ``gps.slow_timeout_ms``). A refused NAV-PVT (a receiver older than the M8 protocol: the
    u-blox 6 has no NAV-PVT) replaces the NMEA-off steps by a CFG-PRT that lets NMEA out
    again (out 0x0003), so the driver runs on NMEA fixes. A late ACK of a resent CFG-MSG
    could be taken for the next CFG-MSG's: an ACK names only class and id (the same
    ambiguity PX4 lives with).
``run``
    Fixes arrive. After ``gps.reprobe_ms`` without any valid frame (the receiver lost
    power and came back at 9600 with factory settings, or a cable came loose) the handshake
    starts again. In NMEA fallback a single probe at the current rate is sent every
    ``gps.retry_config_ms``; an ACK resumes the handshake (NMEA fixes continue meanwhile).

Protocol masks: in 0x0007 (UBX + NMEA + RTCM2, the factory input set: nothing is gained by
disabling inputs, and NMEA input keeps ``$PUBX,41`` available to a ground tool on the same
port), out 0x0001 (UBX only: NAV-PVT holds everything the estimator needs, and the factory
NMEA set at 10 Hz would take 7.6 kB/s of the 11.5 kB/s a 115200-baud line carries). This is
the §3.5 vector ``CFG-PRT UART1 115200 8N1, in 0x0007, out 0x0001``; CFG-RATE, CFG-MSG and
CFG-NAV5 are the §3.5 vectors where those apply. Nothing is saved to flash (no CFG-CFG):
the handshake runs at every start, and the receiver's flash stays untouched.

Fixes
-----
Every byte read goes through one :class:`protocol.gnss.GnssParser` (UBX and NMEA), in every
state. A NAV-PVT is a fix; without a NAV-PVT in the UBX timeout, an NMEA GGA is one (paired
with the RMC of the same time for speed and course: the M8 sends RMC first in its epoch,
§4 CORPUS). :func:`fix_from_nav_pvt` and :func:`fix_from_nmea` are the pure functions a
passive log decoder shares. A fix is *usable* with fixType 3 (3D) or 4 (GNSS + dead
reckoning) and gnssFixOK, and a latitude and longitude in range. NAV-PVT bytes 78..91
(flags3, headVeh, magDec) are ignored: on M8 firmware they hold junk (sensors.md §3.2).

Outputs (copied by the firmware when ``seq`` changes): ``gnss_n, gnss_e, gnss_d`` (Q16 m,
NED from home), ``gnss_vn, gnss_ve, gnss_vd`` (Q16 m/s), ``gnss_ok`` (1 with a fresh usable
fix); ``seq`` grows with each usable fix and also when ``gnss_ok`` falls to 0 (an unusable
fix, or no fix within ``gps.fix_timeout_ms``, ``gps.slow_timeout_ms`` for 1 Hz sources), so a
consumer copying on ``seq`` sees the loss. ``fix_us`` is when the fix was received: NAV-PVT
describes the epoch ``iTOW`` about 100 ms earlier (table 4.1; ``est.gnss_delay_ms``).

Health: INIT while configuring and until the first usable fix; OK with usable UBX fixes;
DEGRADED with NMEA fixes (fallback) or once a fix that was had is lost; FAILED after two
autobaud cycles in a row (the first may span the receiver's boot) found nothing valid at any
rate; it leaves FAILED as soon as valid frames arrive again.

Local NED (C-portable)
----------------------
:func:`make_home` computes, once and in floating point, the metres per 1e-7° of latitude
and of longitude at home (WGS-84 meridian radius M and prime-vertical radius N at the home
latitude, plus the home height, times cos(latitude) for east) as integer constants scaled by
2^32. :func:`ned_from_fix` is then integer arithmetic only: Δlat, Δlon (wrapped across
±180°) in 1e-7° times the constants, rounded to Q16 metres with the firmware's one product
rule (:func:`firmware_ref.fixed.mul`); down is the height difference above mean sea level.
Against the local tangent plane at home (geodetic → ECEF → NED) the horizontal error of this
flat-Earth map is at most about 0.58·d²·tan φ / R at a distance d (the meridians converge and
the parallels curve away from the plane; nothing at the equator): at the thesis site (40°)
0.8 mm within 100 m of home, 7 mm within 300 m, 8 cm at 1 km (16 cm at 60°), checked by
``tests/firmware/drivers/test_neo_m8.py``. For the thesis's 10 m square it is far below the
receiver's 1e-7° (1.1 cm) resolution; the same test bounds the error over every latitude to ±80°.
Down is deliberately the height difference, not the tangent plane's down, which drops below
the horizon by d²/2R (0.8 mm at 100 m, 7.8 cm at 1 km). Q16 metres saturate at ±32.7 km
from home (``sat``).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, NamedTuple

from firmware_ref import fixed as fx
from firmware_ref.drivers.base import Backoff, Health
from firmware_ref.hal import HalError, Uart
from firmware_ref.params import Params
from firmware_ref.units import mm_to_q16
from protocol import nmea, ubx
from protocol.gnss import GnssParser
from protocol.nmea import NmeaFramer
from protocol.stream import DROP_REASONS

__all__ = [
    "AUTOBAUD_RATES",
    "FACTORY_NMEA",
    "IN_PROTO",
    "OUT_PROTO",
    "GnssFix",
    "Home",
    "NeoM8",
    "fix_from_nav_pvt",
    "fix_from_nmea",
    "make_home",
    "mm_to_q16",
    "ned_from_fix",
    "velocity_ned",
]

# WGS-84 ellipsoid (NIMA TR8350.2): semi-major axis and flattening.
WGS84_A = 6378137.0
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)

IN_PROTO = ubx.PROTO_UBX | ubx.PROTO_NMEA | ubx.PROTO_RTCM  # 0x0007, the factory input set
OUT_PROTO = ubx.PROTO_UBX  # 0x0001
FACTORY_NMEA = ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG")  # the M8's default set (§3.6)
# Tried after gps.baud and gps.boot_baud, most common first (PX4 tries 38400, 57600, 9600,
# 115200, 230400, 460800, 921600; ArduPilot 9600, 115200, 4800, 19200, 38400, 57600, 230400).
AUTOBAUD_RATES = (9600, 38400, 57600, 115200, 230400, 460800, 19200, 4800)

FIX_3D = 3
FIX_GNSS_DR = 4
_LAT_LIMIT = 900_000_000  # 90° in 1e-7°
_LON_LIMIT = 1_800_000_000
_TURN = 3_600_000_000  # 360° in 1e-7°
_DAY_US = 86_400_000_000
_ACK_FRAME_LEN = 10  # an ACK-ACK / ACK-NAK frame
_PRT_KEY = (ubx.CFG, ubx.CFG_PRT)
_NEVER = 1 << 62
_FAILED_CYCLES = 2  # silent autobaud cycles before FAILED (the first may be the boot)

# GGA quality codes that are a position solution (1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float);
# 6 is dead reckoning, 0 no fix.
_GGA_FIX_QUALITIES = frozenset((1, 2, 4, 5))
_GGA_DEAD_RECKONING = 6


class GnssFix(NamedTuple):
    """One fix, in the receiver's integer units (C-portable: int32 fields).

    ``source`` is ``"ubx"`` (NAV-PVT) or ``"nmea"`` (GGA, with RMC when paired).
    ``fix_type`` uses the NAV-PVT codes (0 none, 1 dead reckoning, 2 2D, 3 3D, 4 GNSS + DR,
    5 time only); ``fix_ok`` is NAV-PVT's gnssFixOK. Latitude and longitude are in 1e-7°,
    heights in mm (``height_mm`` above the ellipsoid, None when unknown), velocities in mm/s
    NED, accuracies in mm and mm/s (None from NMEA), ``itow_ms`` the GPS time of week (None
    from NMEA), ``utc_time_us`` µs since UTC midnight and ``date`` (year, month, day), each
    None when the receiver does not say they are valid.
    """

    source: str
    fix_type: int
    fix_ok: bool
    num_sv: int
    lat_e7: int
    lon_e7: int
    height_msl_mm: int
    height_mm: int | None
    vel_n_mm_s: int
    vel_e_mm_s: int
    vel_d_mm_s: int
    vel_valid: bool
    h_acc_mm: int | None
    v_acc_mm: int | None
    s_acc_mm_s: int | None
    itow_ms: int | None
    utc_time_us: int | None
    date: tuple[int, int, int] | None

    @property
    def usable(self) -> bool:
        """A 3D (or GNSS + dead reckoning) fix the receiver marks valid, in range."""
        return (
            self.fix_ok
            and (self.fix_type == FIX_3D or self.fix_type == FIX_GNSS_DR)
            and -_LAT_LIMIT <= self.lat_e7 <= _LAT_LIMIT
            and -_LON_LIMIT <= self.lon_e7 <= _LON_LIMIT
        )

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (for logs and ``replay --decode``)."""
        out = self._asdict()
        if self.date is not None:
            out["date"] = list(self.date)
        return out


class Home(NamedTuple):
    """The origin of local NED: its position and the integer scale constants of
    :func:`ned_from_fix` (metres per 1e-7° north and east, times 2^32)."""

    lat_e7: int
    lon_e7: int
    height_msl_mm: int
    k_north: int
    k_east: int


def fix_from_nav_pvt(msg: Any) -> GnssFix:
    """The fix in a decoded NAV-PVT (a ``protocol.ubx`` message with its 92-byte payload).

    Raises ValueError for any other message (a poll has no fields).
    """
    if getattr(msg, "name", None) != "NAV-PVT" or not msg.fields:
        raise ValueError(f"not a NAV-PVT solution: {msg!r}")
    f = msg.fields
    valid = f["valid"]
    utc = None
    if valid & 0x02:  # validTime; nano may be negative (the second not yet rounded up)
        hms = (f["hour"] * 60 + f["min"]) * 60 + f["sec"]
        utc = (hms * 1_000_000 + fx.tdiv(f["nano"], 1000)) % _DAY_US
    date = (f["year"], f["month"], f["day"]) if valid & 0x01 else None
    return GnssFix(
        "ubx",
        f["fixType"],
        bool(f["flags"] & 0x01),
        f["numSV"],
        f["lat"],
        f["lon"],
        f["hMSL"],
        f["height"],
        f["velN"],
        f["velE"],
        f["velD"],
        True,
        f["hAcc"],
        f["vAcc"],
        f["sAcc"],
        f["iTOW"],
        utc,
        date,
    )


def fix_from_nmea(gga: Any, rmc: Any = None) -> GnssFix:
    """The fix in a GGA sentence, with speed and course from an RMC of the same epoch if
    given: sentences framed with ``protocol.nmea.NmeaFramer(numbers=False)``, their numbers
    still text, read here as integers (``nmea.scaled``, ``nmea.angle_e7``): no float.

    GGA has no 2D/3D flag: a fix quality of 1, 2, 4 or 5 with an altitude and at least four
    satellites counts as 3D, with fewer as 2D; quality 6 is dead reckoning. An RMC with
    status V makes the fix invalid. Velocity: RMC speed over ground and course, north =
    speed·cos(course), east = speed·sin(course) in integer arithmetic (fixed-point sincos);
    NMEA has no vertical speed (0); without a course (the M8 leaves it empty when nearly
    still) the horizontal velocity is 0. A position a receiver garbled (a lat of ``9999.9``)
    reads as no position; ValueError for a number field that is not an NMEA number (the
    sentence is to be dropped, as a parser that converts numbers drops it).
    """
    f = gga.fields
    try:
        lat = nmea.angle_e7(f.get("lat"), f.get("NS"))
        lon = nmea.angle_e7(f.get("lon"), f.get("EW"))
    except ValueError:
        lat = lon = None
    quality = nmea.scaled(f.get("quality"), 0) or 0
    num_sv = nmea.scaled(f.get("numSV"), 0) or 0
    alt = nmea.scaled(f.get("alt"), 3)  # mm
    sep = nmea.scaled(f.get("sep"), 3)
    has_position = lat is not None and lon is not None
    fix_ok = quality in _GGA_FIX_QUALITIES and has_position
    vn = ve = 0
    vel_valid = False
    date = None
    if rmc is not None:
        r = rmc.fields
        fix_ok = fix_ok and r.get("status") == "A"
        speed = nmea.scaled(r.get("spd"), 3)  # 0.001 knot
        course = nmea.scaled(r.get("cog"), 2)  # 0.01°
        if speed is not None:
            vel_valid = True
            if course is not None:
                speed_mm_s = fx.muldiv(speed, 1852, 3600)
                rad = fx.muldiv(course, fx.PI, 18000)  # Q16 rad
                sin, cos = fx.sincos(rad)
                vn = fx.mul(speed_mm_s, cos)
                ve = fx.mul(speed_mm_s, sin)
        try:
            d = nmea.parse_date(r.get("date"))
        except ValueError:
            d = None
        if d is not None:
            date = (d.year, d.month, d.day)
    if fix_ok:
        fix_type = FIX_3D if alt is not None and num_sv >= 4 else 2
    else:
        fix_type = 1 if quality == _GGA_DEAD_RECKONING else 0
    try:
        utc = nmea.time_of_day_us(f.get("time"))
    except ValueError:
        utc = None
    return GnssFix(
        "nmea",
        fix_type,
        fix_ok,
        num_sv,
        lat if has_position else 0,
        lon if has_position else 0,
        alt if alt is not None else 0,
        alt + sep if alt is not None and sep is not None else None,
        vn,
        ve,
        0,
        vel_valid,
        None,
        None,
        None,
        None,
        utc,
        date,
    )


# make_home's integer constants (computed once at import; int64 is enough for every product)
_Q30 = 1 << 30
_PI_Q30 = 3_373_259_426  # round(π · 2^30)
_E2_Q30 = round(WGS84_E2 * _Q30)
_A_MM = 6_378_137_000
_A_1_E2_MM = round(WGS84_A * (1.0 - WGS84_E2) * 1000.0)  # the meridian radius at the equator
# metres of arc per 1e-7° of radius, × 2^32 (Home's scale), per mm of radius, × 2^32
_UNIT_Q32_PER_MM = round(math.radians(1e-7) * 2.0**32 / 1000.0 * 2.0**32)


def _sin_cos_q30(x: int) -> tuple[int, int]:
    """(sin x, cos x), Q30, of an angle x in [0, π/2] (Q30 rad): Taylor series to x^13 on
    [0, π/4] (truncation below 1e-13) and the complement above it."""
    quarter = _PI_Q30 >> 2
    if x > quarter:
        c, s = _sin_cos_q30((_PI_Q30 >> 1) - x)
        return s, c
    x2 = (x * x + (1 << 29)) >> 30
    sin = cos = _Q30
    for n in (156, 110, 72, 42, 20, 6):  # (2k)(2k+1): 1 − x²/6 · (1 − x²/20 · (…))
        sin = _Q30 - ((x2 * sin) >> 30) // n
    for n in (132, 90, 56, 30, 12, 2):  # (2k−1)(2k): 1 − x²/2 · (1 − x²/12 · (…))
        cos = _Q30 - ((x2 * cos) >> 30) // n
    return (x * sin) >> 30, cos


def make_home(lat_e7: int, lon_e7: int, height_msl_mm: int, height_mm: int | None = None) -> Home:
    """The NED origin at a position (1e-7°, mm); ``height_mm`` above the ellipsoid refines
    the radii (the MSL height is used when it is not known). Integer arithmetic only (it
    runs in the tick of the first fix): WGS-84's radii of curvature
    M = a(1 − e²)/w³ and N = a/w, w = √(1 − e² sin²φ), from a Q30 sine and cosine."""
    for name, value, limit in (("lat_e7", lat_e7, _LAT_LIMIT), ("lon_e7", lon_e7, _LON_LIMIT)):
        if not isinstance(value, int) or not -limit <= value <= limit:
            raise ValueError(f"home {name} must be an integer within ±{limit}, not {value!r}")
    phi = abs(lat_e7) * _PI_Q30 // 1_800_000_000  # |φ|, Q30 rad (sin² and cos are even)
    sin, cos = _sin_cos_q30(phi)
    w = math.isqrt((_Q30 - ((_E2_Q30 * ((sin * sin) >> 30)) >> 30)) << 30)  # Q30
    inv_w = (1 << 60) // w  # Q30, 1..1.0034
    inv_w3 = (((inv_w * inv_w) >> 30) * inv_w) >> 30
    h = height_mm if height_mm is not None else height_msl_mm
    meridian_mm = ((_A_1_E2_MM * inv_w3) >> 30) + h
    prime_mm = ((((_A_MM * inv_w) >> 30) + h) * cos) >> 30  # the parallel's radius
    return Home(
        lat_e7,
        lon_e7,
        height_msl_mm,
        (meridian_mm * _UNIT_Q32_PER_MM + (1 << 31)) >> 32,
        (prime_mm * _UNIT_Q32_PER_MM + (1 << 31)) >> 32,
    )


def ned_from_fix(fix: GnssFix, home: Home) -> tuple[int, int, int]:
    """North, east, down of a fix from ``home``, Q16 metres (integer arithmetic only)."""
    d_lon = fix.lon_e7 - home.lon_e7
    if d_lon > _LON_LIMIT:
        d_lon -= _TURN
    elif d_lon < -_LON_LIMIT:
        d_lon += _TURN
    return (
        fx.mul(fix.lat_e7 - home.lat_e7, home.k_north),
        fx.mul(d_lon, home.k_east),
        mm_to_q16(home.height_msl_mm - fix.height_msl_mm),
    )


def velocity_ned(fix: GnssFix) -> tuple[int, int, int]:
    """The fix's NED velocity in Q16 m/s."""
    return mm_to_q16(fix.vel_n_mm_s), mm_to_q16(fix.vel_e_mm_s), mm_to_q16(fix.vel_d_mm_s)


def _line_us(n_bytes: int, baud: int) -> int:
    """Time ``n_bytes`` take on an 8N1 line (10 bits a byte), rounded up."""
    return -(-n_bytes * 10_000_000 // baud)


# states of the handshake
_PROBE, _SWITCH, _VERIFY, _CONFIG, _RUN = range(5)
_STATE_NAMES = ("probe", "switch", "verify", "config", "run")


class NeoM8:
    """The NEO-M8 driver: ``NeoM8(uart, params)``, then ``update(now_us)`` every tick.

    See the module docstring for the handshake, the fixes, the outputs and the health
    rules. ``stats`` counts: ``bytes``, ``frames_ubx``, ``frames_nmea``, ``nav_pvt``,
    ``nmea_fixes``, ``nmea_malformed`` (a GGA whose number fields are not numbers),
    ``no_fix`` (unusable fixes), ``fix_lost``, ``fix_timeouts``,
    ``probes``, ``probe_ok``, ``probe_cycles``, ``fallback`` (NMEA fallback entered),
    ``acks``, ``naks``, ``stray_acks``, ``timeouts``, ``retries``, ``steps_failed``,
    ``switch_acked``, ``switch_unacked``, ``baud_refused``, ``baud_switches``,
    ``verify_failed``, ``config_done``, ``reprobes``, ``receiver_errors`` (NMEA TXT
    errors, e.g. ``txbuf alloc``), ``rx_overrun`` (a read that filled the ``gps.rx_buffer``
    bytes of the UART's ring buffer: bytes were probably lost), ``uart_errors`` (HAL
    errors), ``drop_<reason>`` (the parser's dropped candidates by reason, and
    ``drop_bytes``).
    """

    def __init__(self, uart: Uart, params: Params) -> None:
        self._uart = uart
        p = params
        self.target_baud: int = p["gps.baud"]
        self.bauds: tuple[int, ...] = tuple(
            dict.fromkeys((p["gps.baud"], p["gps.boot_baud"], *AUTOBAUD_RATES))
        )
        ms = 1000
        self._ack_timeout = p["gps.ack_timeout_ms"] * ms
        self._probe_timeout = p["gps.probe_timeout_ms"] * ms
        self._retries = p["gps.ack_retries"]
        self._switch_margin = p["gps.baud_switch_ms"] * ms
        self._fix_timeout = p["gps.fix_timeout_ms"] * ms
        self._slow_timeout = p["gps.slow_timeout_ms"] * ms
        self._reprobe = p["gps.reprobe_ms"] * ms
        self._retry_config = p["gps.retry_config_ms"] * ms
        self._rx_max: int = p["gps.rx_buffer"]
        dyn_model = p["gps.dyn_model"]
        if dyn_model not in ubx.DYN_MODELS:
            raise ValueError(
                f"parameter gps.dyn_model: {dyn_model!r} is not a CFG-NAV5 dynamic model "
                f"({sorted(ubx.DYN_MODELS)})"
            )
        self._prt = {
            baud: ubx.cfg_prt_uart(baud=baud, in_proto=IN_PROTO, out_proto=OUT_PROTO)
            for baud in self.bauds
        }
        steps = [
            ("CFG-RATE", ubx.cfg_rate(p["gps.meas_rate_ms"])),
            ("CFG-MSG NAV-PVT", ubx.cfg_msg_ports("NAV-PVT", uart1=1)),
        ]
        if p["gps.nmea_off"]:
            steps += [(f"CFG-MSG {s} off", ubx.cfg_msg(f"NMEA-{s}", rate=0)) for s in FACTORY_NMEA]
        steps.append(("CFG-NAV5", ubx.cfg_nav5(dyn_model=dyn_model)))
        #: The configuration messages after the baud handshake, (name, frame), in order.
        self.steps: tuple[tuple[str, bytes], ...] = tuple(steps)
        self._plan: list[tuple[str, bytes]] = list(steps)
        self._parser = GnssParser(nmea=NmeaFramer(numbers=False))  # no float in the tick
        self._backoff = Backoff(1_000, 100_000)

        # outputs
        self.gnss_n = self.gnss_e = self.gnss_d = 0
        self.gnss_vn = self.gnss_ve = self.gnss_vd = 0
        self.gnss_ok = 0
        self.seq = 0
        self.fix: GnssFix | None = None
        self.fix_us: int | None = None
        self.source: str | None = None
        self.home: Home | None = None
        self.health = Health.INIT
        self.stats: Counter[str] = Counter()
        #: Steps of the last configuration that were refused (ACK-NAK) or never answered.
        self.failed_steps: list[str] = []
        #: True once the configuration has run to its end (UBX output set up).
        self.configured = False

        # state machine
        self._started = False
        self._state = _PROBE
        self._deadline = 0
        self._next_us = 0  # earliest time _advance has something to do
        self._fix_deadline = _NEVER
        self._probe_i = 0
        self._attempt = 0
        self._sent_us = 0
        self._alive = False  # a valid frame arrived at the current rate (this probe)
        self._step = 0
        self._step_key = (0, 0)
        self._ubx_timeout = self._fix_timeout
        self._last_valid_us = 0
        self._last_pvt_us = -_NEVER
        self._had_fix = False
        self._silent_cycles = 0
        self._retry_at = _NEVER
        self._probe_pending = False
        self._probe_deadline = _NEVER
        self._rmc: Any = None

    # -- public ----------------------------------------------------------------------------

    @property
    def state(self) -> str:
        """The handshake state: ``probe``, ``switch``, ``verify``, ``config`` or ``run``."""
        return _STATE_NAMES[self._state]

    @property
    def baud(self) -> int:
        """The host UART's current rate."""
        return self._uart.baudrate

    def set_home(self, lat_e7: int, lon_e7: int, height_msl_mm: int) -> None:
        """Fix the NED origin explicitly (otherwise the first usable fix becomes home)."""
        self.home = make_home(lat_e7, lon_e7, height_msl_mm)

    def update(self, now_us: int) -> None:
        """Advance the driver: read what arrived, parse it, run the handshake. Never raises:
        HAL errors are caught and counted, bytes go through parsers that never raise."""
        if not self._started:
            self._started = True
            self._last_valid_us = now_us
            self._enter_baud(0, now_us)
        backoff = self._backoff
        if now_us >= backoff.next_us:
            try:
                data = self._uart.read(self._rx_max)
            except HalError:
                self.stats["uart_errors"] += 1
                backoff.failed(now_us)
                data = b""
            else:
                if backoff.failures:
                    backoff.succeeded()
            if data:
                self._receive(data, now_us)
        if now_us >= self._next_us:
            self._advance(now_us)

    # -- bytes in --------------------------------------------------------------------------

    def _receive(self, data: bytes, now: int) -> None:
        st = self.stats
        st["bytes"] += len(data)
        if len(data) >= self._rx_max:
            st["rx_overrun"] += 1
        frames = self._parser.feed(data)
        if frames:
            self._last_valid_us = now
            self._alive = True
            if self.health == Health.FAILED:
                self.health = Health.DEGRADED if self._had_fix else Health.INIT
            self._silent_cycles = 0
            for msg in frames:
                if msg.protocol == "ubx":
                    self._on_ubx(msg, now)
                else:
                    self._on_nmea(msg, now)
            self._next_us = min(self._deadline, self._fix_deadline)  # a frame may move them
        dropped = self._parser.stats.dropped
        for reason in DROP_REASONS:
            st["drop_" + reason] = dropped[reason]
        st["drop_bytes"] = self._parser.stats.total_dropped_bytes

    def _on_ubx(self, msg: Any, now: int) -> None:
        self.stats["frames_ubx"] += 1
        name = msg.name
        if name == "NAV-PVT":
            if msg.fields:
                self.stats["nav_pvt"] += 1
                self._last_pvt_us = now
                self._on_fix(fix_from_nav_pvt(msg), now, self._ubx_timeout)
        elif name == "ACK-ACK" or name == "ACK-NAK":
            f = msg.fields
            self._on_ack((f["clsID"], f["msgID"]), name == "ACK-ACK", now)

    def _on_nmea(self, msg: Any, now: int) -> None:
        self.stats["frames_nmea"] += 1
        name = msg.name
        if name == "RMC":
            self._rmc = msg
        elif name == "GGA":
            if now - self._last_pvt_us < self._ubx_timeout:
                return  # NAV-PVT is fresh: it wins
            rmc = self._rmc
            if rmc is not None and rmc.fields.get("time") != msg.fields.get("time"):
                rmc = None
            try:
                fix = fix_from_nmea(msg, rmc)
            except ValueError:
                self.stats["nmea_malformed"] += 1  # a number field that is not a number
                return
            self.stats["nmea_fixes"] += 1
            self._on_fix(fix, now, self._slow_timeout)
        elif name == "TXT" and msg.fields.get("msgType") == 0:
            self.stats["receiver_errors"] += 1

    def _on_fix(self, fix: GnssFix, now: int, timeout: int) -> None:
        self.fix = fix
        if not fix.usable:
            self.stats["no_fix"] += 1
            self._lose()
            return
        if self.home is None:
            self.home = make_home(fix.lat_e7, fix.lon_e7, fix.height_msl_mm, fix.height_mm)
        self.gnss_n, self.gnss_e, self.gnss_d = ned_from_fix(fix, self.home)
        self.gnss_vn, self.gnss_ve, self.gnss_vd = velocity_ned(fix)
        self.gnss_ok = 1
        self.seq += 1
        self.fix_us = now
        self.source = fix.source
        self._had_fix = True
        self.health = Health.OK if fix.source == "ubx" else Health.DEGRADED
        self._fix_deadline = now + timeout
        if self._fix_deadline < self._next_us:
            self._next_us = self._fix_deadline

    def _lose(self) -> None:
        if self.gnss_ok:
            self.gnss_ok = 0
            self.seq += 1
            self.stats["fix_lost"] += 1
        self._fix_deadline = _NEVER
        if self._had_fix:
            self.health = Health.DEGRADED

    def _on_ack(self, key: tuple[int, int], ok: bool, now: int) -> None:
        st = self.stats
        st["acks" if ok else "naks"] += 1
        state = self._state
        if state == _CONFIG and key == self._step_key:
            if not ok:
                st["steps_failed"] += 1
                self._step_failed()
            self._next_step(now)
        elif key != _PRT_KEY:
            st["stray_acks"] += 1
        elif state == _PROBE or (state == _RUN and self._probe_pending):
            if ok:
                self._found(now)
            # a NAK: the rate is right but the request refused; the timeout retries it
        elif state == _SWITCH:
            if ok:
                st["switch_acked"] += 1
                self._switch_now(now)
            else:
                st["baud_refused"] += 1
                self.failed_steps.append("CFG-PRT baud")
                self._begin_config(now, keep_failures=True)
        elif state == _VERIFY:
            self._begin_config(now)  # ACK or NAK at the new rate: both ends agree
        else:
            st["stray_acks"] += 1

    # -- the handshake -----------------------------------------------------------------------

    def _advance(self, now: int) -> None:
        if self.gnss_ok and now >= self._fix_deadline:
            self.stats["fix_timeouts"] += 1
            self._lose()
        if now >= self._deadline:
            self._on_deadline(now)
        self._next_us = min(self._deadline, self._fix_deadline)

    def _on_deadline(self, now: int) -> None:
        st = self.stats
        state = self._state
        if state == _RUN:
            self._run_check(now)
        elif state == _PROBE:
            if self._alive and now < self._sent_us + self._probe_timeout:
                self._deadline = self._sent_us + self._probe_timeout  # an ACK may be queued
                return
            st["timeouts"] += 1
            self._attempt += 1
            if self._alive:
                if self._attempt < self._retries:
                    st["retries"] += 1
                    self._send_probe(now)
                else:
                    self._listen(now)  # talks at this rate, ignores UBX configuration
            elif self._probe_i + 1 < len(self.bauds):
                self._enter_baud(self._probe_i + 1, now)
            else:
                st["probe_cycles"] += 1
                self._silent_cycles += 1
                if self._silent_cycles >= _FAILED_CYCLES:
                    self.health = Health.FAILED  # nothing valid at any rate
                self._enter_baud(0, now)
        elif state == _SWITCH:
            st["switch_unacked"] += 1
            self._switch_now(now)
        elif state == _VERIFY:
            st["timeouts"] += 1
            self._attempt += 1
            if self._attempt < self._retries:
                st["retries"] += 1
                self._send(self._prt[self.target_baud], now)
            else:
                st["verify_failed"] += 1
                self._enter_baud(0, now)
        else:  # _CONFIG
            st["timeouts"] += 1
            self._attempt += 1
            if self._attempt < self._retries:
                st["retries"] += 1
                self._send(self._plan[self._step][1], now)
            else:
                st["steps_failed"] += 1
                self._step_failed()
                self._next_step(now)

    def _send(self, frame: bytes, now: int) -> None:
        """Write a frame and arm the ACK timeout (a failed write is a lost frame: the
        timeout retries it)."""
        self._sent_us = now
        self._deadline = now + self._ack_timeout
        try:
            self._uart.write(frame)
        except HalError:
            self.stats["uart_errors"] += 1

    def _set_baud(self, baud: int) -> None:
        try:
            if self._uart.baudrate != baud:
                self._uart.set_baudrate(baud)
        except HalError:
            self.stats["uart_errors"] += 1
        self._parser.reset()  # a frame begun at the old rate is garbage
        self._rmc = None

    def _enter_baud(self, index: int, now: int) -> None:
        self._state = _PROBE
        self.configured = False
        self._probe_pending = False
        self._probe_i = index
        self._set_baud(self.bauds[index])
        self._alive = False
        self._attempt = 0
        self._send_probe(now)

    def _send_probe(self, now: int) -> None:
        self.stats["probes"] += 1
        self._send(self._prt[self.bauds[self._probe_i]], now)

    def _found(self, now: int) -> None:
        self.stats["probe_ok"] += 1
        self._probe_pending = False
        baud = self._uart.baudrate
        if baud == self.target_baud:
            self._begin_config(now)
            return
        self._state = _SWITCH
        frame = self._prt[self.target_baud]
        self._send(frame, now)
        self._deadline = (
            now + _line_us(len(frame), baud) + _line_us(_ACK_FRAME_LEN, baud) + self._switch_margin
        )

    def _switch_now(self, now: int) -> None:
        self.stats["baud_switches"] += 1
        self._set_baud(self.target_baud)
        self._state = _VERIFY
        self._attempt = 0
        self._send(self._prt[self.target_baud], now)

    def _begin_config(self, now: int, keep_failures: bool = False) -> None:
        self._state = _CONFIG
        if not keep_failures:
            self.failed_steps = []
        self._plan = list(self.steps)
        self._step = -1
        self._next_step(now)

    def _step_failed(self) -> None:
        name = self._plan[self._step][0]
        self.failed_steps.append(name)
        if name == "CFG-MSG NAV-PVT":
            # No NAV-PVT (a receiver older than the M8 protocol, or one refusing it): keep
            # the NMEA set instead of turning it off, and let it out of the port.
            nmea_out = ubx.cfg_prt_uart(
                baud=self._uart.baudrate, in_proto=IN_PROTO, out_proto=OUT_PROTO | ubx.PROTO_NMEA
            )
            rest = [s for s in self._plan[self._step + 1 :] if not s[0].endswith(" off")]
            self._plan[self._step + 1 :] = [("CFG-PRT NMEA out", nmea_out), *rest]

    def _next_step(self, now: int) -> None:
        self._step += 1
        self._attempt = 0
        if self._step < len(self._plan):
            frame = self._plan[self._step][1]
            self._step_key = (frame[2], frame[3])
            self._send(frame, now)
            return
        self.stats["config_done"] += 1
        self.configured = True
        self._state = _RUN
        self._step_key = (0, 0)
        self._ubx_timeout = (
            self._slow_timeout if "CFG-RATE" in self.failed_steps else self._fix_timeout
        )
        self._retry_at = _NEVER
        self._last_valid_us = max(self._last_valid_us, now)
        self._deadline = self._last_valid_us + self._reprobe

    def _listen(self, now: int) -> None:
        """NMEA fallback: stay at this rate, take whatever fixes arrive, retry UBX later."""
        self.stats["fallback"] += 1
        self._state = _RUN
        self.configured = False
        self._probe_pending = False
        self._retry_at = now + self._retry_config
        self._deadline = min(self._last_valid_us + self._reprobe, self._retry_at)

    def _run_check(self, now: int) -> None:
        if now - self._last_valid_us >= self._reprobe:
            self.stats["reprobes"] += 1
            self._enter_baud(0, now)
            return
        if not self.configured:
            if self._probe_pending and now >= self._probe_deadline:
                self._probe_pending = False
            if now >= self._retry_at:
                self.stats["probes"] += 1
                self._send(self._prt[self.bauds[self._probe_i]], now)  # the rate we listen at
                self._probe_pending = True
                self._probe_deadline = now + self._probe_timeout
                self._retry_at = now + self._retry_config
        deadline = min(self._last_valid_us + self._reprobe, self._retry_at)
        if self._probe_pending:
            deadline = min(deadline, self._probe_deadline)
        self._deadline = deadline
