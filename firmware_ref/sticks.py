"""The sticks the ESP32 sends an FC: the stick position that makes the FC fly the angle, yaw
rate and collective the firmware wants. Shared by the MSP and MAVLink links.

An FC in angle mode reads roll and pitch sticks as angles and the yaw stick as a rate, each
through a curve of the FC's configuration (``protocol.betaflight_rates``). :class:`Sticks`
inverts those curves; until the FC has said what they are (and for an FC that does not
say, such as one over MAVLink) they are linear with full stick at ``fc.angle_limit`` and
``fc.yaw_rate_max``.

- roll: x = C_roll⁻¹(φ_sp / angle_limit), µs = 1500 + 500·x; pitch: x = C_pitch⁻¹(θ_sp /
  angle_limit), µs = 1500 − 500·x (stick up is nose down; θ > 0 is nose up in FRD);
- yaw: angle mode's yaw stick is a rate, so the yaw angle loop runs here:
  r = ``fc.yaw_p``·wrap(ψ_sp − ψ), x = C_yaw⁻¹(r / yaw_max), µs = 1500 + 500·x;
- throttle: the FC maps the stick above ``fc.mincheck_us`` linearly onto idle..1 of each
  motor, so the collective PWM ratio u becomes mincheck + (2000 − mincheck)·(u − idle)/(1 −
  idle); 1000 while disarmed or with the collective at zero.

C is a curve's output over its full-stick output (angle mode up to Betaflight 4.4: the
identity; from 4.5: setpoint(x)/setpoint(1)). :class:`StickCurve` tabulates it at
``POINTS`` + 1 deflections once the FC's rates arrive (:class:`CurveBuild`,
``POINTS_PER_TICK`` points a tick over the 13 ticks after MSP_RC_TUNING, the old curves flying
meanwhile: :func:`rate_curve_q16`, Betaflight's ``applyRates`` in integer arithmetic;
the table is within 5·10⁻⁴ of the float curve's for any setting of the five rate types, a
quarter of a microsecond of stick), and inverts it every link tick in Q16: a binary search
of the table and a straight line between its two points (for the default ACTUAL curve the
deflection comes out within 2·10⁻⁴ of the exact inverse, a tenth of a microsecond of stick: the Q16
resolution of the output where the curve is flattest).
"""

from __future__ import annotations

from bisect import bisect_left

from firmware_ref import fixed as fx
from firmware_ref.params import Params
from protocol.betaflight_rates import (
    RATES_TYPE_ACTUAL,
    RATES_TYPE_BETAFLIGHT,
    RATES_TYPE_KISS,
    RATES_TYPE_RACEFLIGHT,
    RC_RATE_INCREMENTAL,
    SETPOINT_RATE_LIMIT,
    AxisRates,
)

__all__ = ["POINTS", "POINTS_PER_TICK", "CurveBuild", "StickCurve", "Sticks", "rate_curve_q16"]

POINTS = 128  # table intervals over 0..full stick
STICK_MID = 1500
STICK_HALF = 500
STICK_MIN = 1000
STICK_MAX = 2000


ONE = fx.ONE
_RC_INCREMENTAL = fx.from_float(RC_RATE_INCREMENTAL)  # constants: at import
_SETPOINT_LIMIT = round(SETPOINT_RATE_LIMIT) << 16
_ONE_PERCENT = ONE // 100  # Betaflight's constrainf(…, 0.01, 1) floor


def _m(a: int, b: int) -> int:
    """a·b in Q16, rounded half up, not saturated (int64 in C: the curve's values reach
    2^34 for settings no pilot flies)."""
    return (a * b + 0x8000) >> 16


def _d(a: int, b: int) -> int:
    """a / b in Q16, truncated toward zero, not saturated (int64 in C)."""
    return fx.tdiv(a << 16, b)


def _pct(value: int) -> int:
    """value / 100, truncated toward zero (a CLI setting in percent applied to Q16)."""
    return fx.tdiv(value, 100)


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else hi if v > hi else v


def rate_curve_q16(rates: AxisRates, x: int) -> int:
    """``applyRates(axis, x, |x|)`` of ``protocol.betaflight_rates.AxisRates.curve`` in
    integer arithmetic: the rate (Q16 °/s, int64) at deflection ``x`` (Q16, −ONE..ONE)."""
    a = -x if x < 0 else x
    kind = rates.rates_type
    expo = _pct(rates.expo * ONE)
    if kind == RATES_TYPE_BETAFLIGHT:
        if rates.expo:
            x = _m(_m(x, _m(_m(a, a), a)), expo) + _m(x, ONE - expo)
        rc = rates.rc_rate * ONE  # Q16 hundredths: rc_rate/100 is the CLI's rate
        if rates.rc_rate > 200:
            rc += _m(_RC_INCREMENTAL, rc - 200 * ONE)
        rate = 2 * _m(rc, x)  # 200 · (rc/100) · x
        if rates.rate:
            rate = _d(rate, _clamp(ONE - _pct(a * rates.rate), _ONE_PERCENT, ONE))
        return rate
    if kind == RATES_TYPE_RACEFLIGHT:
        shaped = (ONE + _pct(rates.expo * (_m(x, x) - ONE))) * x  # Q32
        scale = (ONE + _pct(a * rates.rate)) * 10 * rates.rc_rate
        return (shaped * scale + (1 << 31)) >> 32  # one rounding (int64 in C)
    if kind == RATES_TYPE_KISS:
        use_rates = _d(ONE, _clamp(ONE - _pct(a * rates.rate), _ONE_PERCENT, ONE))
        x3 = _m(_m(x, x), x)
        command = _m(x3, expo) + _m(x, ONE - expo)  # before rc_rate/1000
        rate = 2 * rates.rc_rate * _m(use_rates, command)  # 2000 · use_rates · command
        return _clamp(rate, -_SETPOINT_LIMIT, _SETPOINT_LIMIT)
    if kind == RATES_TYPE_ACTUAL:
        x2 = _m(x, x)
        x5 = _m(_m(x2, x2), x)
        inner = _m(x5, expo) + _m(x, ONE - expo)
        centre = rates.rc_rate * 10
        movement = max(0, rates.rate * 10 - centre)
        return x * centre + ((a * inner * movement + 0x8000) >> 16)  # one rounding
    # QUICK, quickrates_rc_expo off
    rc = rates.rc_rate * 2
    max_dps = max(rates.rate * 10, rc)
    super_config = ONE - (rc << 16) // max_dps
    shaped = _m(_m(_m(a, a), a), expo) + _m(a, ONE - expo)
    factor = _d(ONE, _clamp(ONE - _m(shaped, super_config), _ONE_PERCENT, ONE))
    return _clamp(_m(x * rc, factor), -_SETPOINT_LIMIT, _SETPOINT_LIMIT)


class StickCurve:
    """An odd, non-decreasing map from deflection to output (both Q16, full stick = ONE
    deflection) and its inverse. ``table[i]`` is the output at deflection i/POINTS; a table
    that falls somewhere (a curve no pilot would fly) is flattened to its running maximum,
    so the inverse takes the smallest deflection that reaches an output. ``top`` is where
    the FC clamps the output (``rate_limit``): the table holds the curve unclamped, so the
    inverse of an output at or above ``top`` is the deflection where the curve meets it,
    not a straight line across the corner."""

    __slots__ = ("table", "top")

    def __init__(self, table: list[int], top: int | None = None) -> None:
        if len(table) != POINTS + 1 or table[0] != 0:
            raise ValueError(f"a stick curve has {POINTS + 1} points from 0")
        high = 0
        flat = []
        for v in table:
            high = max(high, v)
            flat.append(high)
        if high <= 0:
            raise ValueError("a stick curve that never rises cannot be inverted")
        self.table = flat
        self.top = high if top is None else min(top, high)

    @classmethod
    def linear(cls) -> StickCurve:
        return cls([fx.ONE * i // POINTS for i in range(POINTS + 1)])

    @classmethod
    def angle(cls, rates: AxisRates, from_setpoint: bool) -> StickCurve:
        """Angle mode's roll or pitch: the angle over ``angle_limit``."""
        if not from_setpoint:
            return cls.linear()
        return cls.rate(rates)

    @classmethod
    def rate(cls, rates: AxisRates) -> StickCurve:
        """A rate stick (yaw), and angle mode from 4.5: the setpoint over the full-stick
        rate ``rates.max_rate``."""
        build = CurveBuild(rates)
        build.step(POINTS + 1)
        return build.curve()

    def invert(self, out: int) -> int:
        """The deflection (Q16, −ONE..ONE) whose output is ``out`` (Q16); beyond ``top``,
        the deflection that reaches ``top``."""
        t = self.table
        a = -out if out < 0 else out
        if a > self.top:
            a = self.top
        i = bisect_left(t, a)  # a ≤ top ≤ t[POINTS]: i ≤ POINTS
        if i == 0:
            return 0
        lo = t[i - 1]
        x = ((i - 1) * fx.ONE + fx.muldiv(a - lo, fx.ONE, t[i] - lo)) // POINTS
        return -x if out < 0 else x


class CurveBuild:
    """A rate curve's :class:`StickCurve`, computed a few points at a time: the FC's rates
    arrive in a tick, and 387 curve points at once are the costliest tick of a flight
    (0.9 ms in CPython), so :class:`Sticks` spreads them over the ticks that follow."""

    __slots__ = ("_full", "_high", "_rates", "table", "top")

    def __init__(self, rates: AxisRates) -> None:
        full = rate_curve_q16(rates, ONE)
        if not full > 0:
            raise ValueError(f"rates {rates} give no rate at full stick")
        self._rates, self._full = rates, full
        self.top = min(ONE, _d(rates.rate_limit << 16, full))
        self.table: list[int] = []
        self._high = 0

    @property
    def done(self) -> bool:
        return len(self.table) > POINTS

    def step(self, n: int) -> int:
        """Compute up to ``n`` more points (their running maximum, as StickCurve keeps it);
        returns how many were computed."""
        t, step, k = self.table, ONE // POINTS, 0
        while k < n and len(t) <= POINTS:
            v = _d(rate_curve_q16(self._rates, len(t) * step), self._full)
            if v > self._high:
                self._high = v
            t.append(self._high)
            k += 1
        return k

    def curve(self) -> StickCurve:
        """The finished curve."""
        if not self.done:
            raise ValueError("the stick curve is not finished")
        return StickCurve(self.table, top=self.top)


POINTS_PER_TICK = 32  # curve points Sticks.step computes per tick: 13 ticks for three curves


class Sticks:
    """The stick encoding of the module docstring: :meth:`encode` gives (roll, pitch, yaw,
    throttle) in µs; :meth:`set_fc` takes what the FC reported of its rates and angle limit."""

    __slots__ = (
        "_builds",
        "_idle",
        "_limit",
        "_mincheck",
        "_pitch",
        "_roll",
        "_yaw",
        "_yaw_max",
        "_yaw_max_next",
        "_yaw_p",
    )

    def __init__(self, params: Params) -> None:
        self._limit = fx.from_float(params["fc.angle_limit"])
        self._yaw_max = fx.from_float(params["fc.yaw_rate_max"])
        self._yaw_p = fx.from_float(params["fc.yaw_p"])
        self._idle = fx.from_float(params["fc.motor_idle"])
        self._mincheck = params["fc.mincheck_us"]
        self._roll = self._pitch = self._yaw = StickCurve.linear()
        self._builds: list[CurveBuild | None] | None = None  # roll, pitch, yaw being built
        self._yaw_max_next = self._yaw_max

    @property
    def angle_limit(self) -> int:
        """Full stick's angle, Q16 rad."""
        return self._limit

    @property
    def yaw_rate_max(self) -> int:
        """Full yaw stick's rate, Q16 rad/s."""
        return self._yaw_max

    def set_fc(
        self,
        rates: tuple[AxisRates, AxisRates, AxisRates] | None = None,
        angle_from_setpoint: bool = False,
        angle_limit_deg: int | None = None,
    ) -> None:
        """The FC's roll, pitch and yaw rates (MSP_RC_TUNING) and whether its angle mode
        follows the rate curve (Betaflight 4.5 and later); its ``angle_limit`` in degrees
        (MSP_PID_ADVANCED). What is not given stays as it was. New curves are built by
        :meth:`step` over the next ticks (the old ones fly until they are complete)."""
        if rates is not None:
            roll, pitch, yaw = rates
            self._builds = [
                CurveBuild(roll) if angle_from_setpoint else None,  # None: linear (≤ 4.4)
                CurveBuild(pitch) if angle_from_setpoint else None,
                CurveBuild(yaw),
            ]
            self._yaw_max_next = fx.muldiv(rate_curve_q16(yaw, ONE), fx.PI, 180 << 16)
        if angle_limit_deg is not None:
            if not 0 < angle_limit_deg <= 90:
                raise ValueError(f"FC angle_limit {angle_limit_deg}° is not in 1..90")
            self._limit = fx.muldiv(angle_limit_deg, fx.PI, 180)

    @property
    def building(self) -> bool:
        """Whether curves from the FC's rates are still being built."""
        return self._builds is not None

    def step(self, points: int = POINTS_PER_TICK) -> None:
        """Once per tick: compute up to ``points`` points of the curves being built; when all
        three are complete they replace the ones in use."""
        builds = self._builds
        if builds is None:
            return
        for b in builds:
            if b is not None and not b.done:
                points -= b.step(points)
                if points <= 0:
                    return
        roll, pitch, yaw = (StickCurve.linear() if b is None else b.curve() for b in builds)
        self._roll, self._pitch, self._yaw = roll, pitch, yaw
        self._yaw_max = self._yaw_max_next
        self._builds = None

    def settle(self) -> None:
        """Finish the curves being built now (set-up and tests; the tick uses :meth:`step`)."""
        while self._builds is not None:
            self.step(3 * (POINTS + 1))

    def encode(self, cmd, flying: bool, yaw: int) -> tuple[int, int, int, int]:
        """The sticks for ``cmd`` (an ``FcCommand``) with the heading ``yaw`` (Q16 rad);
        centred with the throttle low unless ``flying``."""
        if not flying:
            return STICK_MID, STICK_MID, STICK_MID, STICK_MIN
        roll = _stick(STICK_MID + _half(self._roll.invert(_share(cmd.roll, self._limit))))
        pitch = _stick(STICK_MID - _half(self._pitch.invert(_share(cmd.pitch, self._limit))))
        rate = fx.mul(self._yaw_p, fx.wrap_pi(cmd.yaw - yaw))
        yaw_us = _stick(STICK_MID + _half(self._yaw.invert(_share(rate, self._yaw_max))))
        thr = cmd.throttle - self._idle
        if thr > 0:
            span = STICK_MAX - self._mincheck
            throttle = _stick(self._mincheck + fx.muldiv(thr, span, fx.ONE - self._idle))
        else:
            throttle = self._mincheck
        return roll, pitch, yaw_us, throttle


def _share(value: int, full: int) -> int:
    """value / full in Q16, held to ±ONE (full stick)."""
    s = fx.muldiv(value, fx.ONE, full)
    return fx.ONE if s > fx.ONE else -fx.ONE if s < -fx.ONE else s


def _half(x: int) -> int:
    """A Q16 deflection as µs from the centre, truncated toward the centre."""
    return fx.muldiv(x, STICK_HALF, fx.ONE)


def _stick(us: int) -> int:
    return STICK_MIN if us < STICK_MIN else STICK_MAX if us > STICK_MAX else us
