"""Betaflight's stick curves: what a roll, pitch or yaw stick asks the flight controller for.

Facts from Betaflight's sources (``src/main/fc/rc.c``, ``flight/pid.c``,
``fc/controlrate_profile.c``, ``msp/msp.c``; tags 4.4.0, 4.5.0 and master 301d01a):

- A stick's deflection x ∈ [−1, 1] is (rcData − 1500) / 500 (``deadband`` 0). The rate
  profile's curve turns it into a rate setpoint in °/s (``applyRates``: one of the five
  ``rates_type`` curves below), clamped to ± ``rate_limit`` (1998 °/s at most).
- In angle mode roll and pitch are angles. Up to 4.4 the angle is ``angle_limit`` · x
  (pidLevel: ``levelAngleLimit * getRcDeflection(axis)``). From 4.5 it is ``angle_limit`` ·
  setpoint(x) / setpoint(1) (pidLevel: ``angleLimit * currentPidSetpoint *
  maxSetpointRateInv``, with ``getMaxRcRate`` the unclamped full-stick rate), so the curve's
  shape reaches the angle: with the default ACTUAL rates (70 °/s at the centre, 670 °/s at
  full stick) a tenth of the stick asks for 1.9 % of ``angle_limit``, not 10 %. The yaw stick
  stays a rate in every version.
- MSP_RC_TUNING carries the profile (roll and pitch each, yaw); MSP_PID_ADVANCED carries
  ``angle_limit`` (byte 17). Each curve's constants are the CLI's: ``roll_rc_rate``
  (``rc_rate``), ``roll_srate`` (``rate``), ``roll_expo`` (``expo``) and so on.
  ``quickrates_rc_expo`` is not sent over MSP; it is taken as its default, off.

The firmware needs the inverse (the stick for an angle or a rate it wants):
``firmware_ref.sticks.StickCurve`` builds it from these curves.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "AXES",
    "CONTROL_RATE_CONFIG_RATE_LIMIT_MAX",
    "DEFAULT_ANGLE_LIMIT_DEG",
    "DEFAULT_RATES",
    "MSP_API_ANGLE_FROM_SETPOINT",
    "RATES_TYPE_ACTUAL",
    "RATES_TYPE_BETAFLIGHT",
    "RATES_TYPE_KISS",
    "RATES_TYPE_NAMES",
    "RATES_TYPE_QUICK",
    "RATES_TYPE_RACEFLIGHT",
    "AxisRates",
    "angle_fraction",
    "angle_from_setpoint",
    "rates_from_rc_tuning",
    "rc_tuning_fields",
]

RATES_TYPE_BETAFLIGHT = 0
RATES_TYPE_RACEFLIGHT = 1
RATES_TYPE_KISS = 2
RATES_TYPE_ACTUAL = 3
RATES_TYPE_QUICK = 4
RATES_TYPE_NAMES = ("BETAFLIGHT", "RACEFLIGHT", "KISS", "ACTUAL", "QUICK")
# (rc_rate, rate, expo) maxima of each type (ratesSettingLimits)
RATES_SETTING_LIMITS = ((255, 100, 100), (200, 255, 100), (255, 99, 100), (200, 200, 100),
                        (255, 200, 100))  # fmt: skip
CONTROL_RATE_CONFIG_RATE_LIMIT_MAX = 1998  # °/s
SETPOINT_RATE_LIMIT = 1998.0  # °/s, the clamp of KISS and QUICK
RC_RATE_INCREMENTAL = 14.54  # BETAFLIGHT rates above rc_rate 2.0
DEFAULT_ANGLE_LIMIT_DEG = 60  # angle_limit
MSP_API_ANGLE_FROM_SETPOINT = (1, 46)  # 4.5.0: the angle follows the rate curve
AXES = ("roll", "pitch", "yaw")


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


@dataclass(frozen=True)
class AxisRates:
    """One axis of a rate profile, in the CLI's integer units; defaults are Betaflight's
    (``pgResetFn_controlRateProfiles``: ACTUAL, centre 70 °/s, full stick 670 °/s, no expo)."""

    rates_type: int = RATES_TYPE_ACTUAL
    rc_rate: int = 7
    rate: int = 67
    expo: int = 0
    rate_limit: int = CONTROL_RATE_CONFIG_RATE_LIMIT_MAX

    def __post_init__(self) -> None:
        if self.rates_type not in range(len(RATES_TYPE_NAMES)):
            raise ValueError(f"rates_type {self.rates_type!r} is not 0..4")
        limits = RATES_SETTING_LIMITS[self.rates_type]
        for name, hi in zip(("rc_rate", "rate", "expo"), limits, strict=True):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
                kind = RATES_TYPE_NAMES[self.rates_type]
                raise ValueError(f"{kind} rates: {name} {v!r} not in 0..{hi}")
        if not 0 <= self.rate_limit <= CONTROL_RATE_CONFIG_RATE_LIMIT_MAX:
            raise ValueError(f"rate_limit {self.rate_limit!r} not in 0..1998")
        if self.rates_type == RATES_TYPE_QUICK and self.rc_rate == 0:
            raise ValueError("QUICK rates: rc_rate 0 divides by zero in Betaflight")

    def curve(self, x: float) -> float:
        """``applyRates(axis, x, |x|)``: the rate (°/s) at deflection ``x``, before
        ``rate_limit``."""
        a = abs(x)
        kind = self.rates_type
        expo = self.expo / 100.0
        if kind == RATES_TYPE_BETAFLIGHT:
            if self.expo:
                x = x * a**3 * expo + x * (1 - expo)
            rc_rate = self.rc_rate / 100.0
            if rc_rate > 2.0:
                rc_rate += RC_RATE_INCREMENTAL * (rc_rate - 2.0)
            rate = 200.0 * rc_rate * x
            if self.rate:
                rate /= _clamp(1.0 - a * self.rate / 100.0, 0.01, 1.0)
            return rate
        if kind == RATES_TYPE_RACEFLIGHT:
            x = (1.0 + 0.01 * self.expo * (x * x - 1.0)) * x
            return 10.0 * self.rc_rate * x * (1 + a * self.rate * 0.01)
        if kind == RATES_TYPE_KISS:
            use_rates = 1.0 / _clamp(1.0 - a * self.rate / 100.0, 0.01, 1.0)
            command = (x**3 * expo + x * (1 - expo)) * (self.rc_rate / 1000.0)
            return _clamp(2000.0 * use_rates * command, -SETPOINT_RATE_LIMIT, SETPOINT_RATE_LIMIT)
        if kind == RATES_TYPE_ACTUAL:
            shaped = a * (x**5 * expo + x * (1 - expo))
            centre = self.rc_rate * 10.0
            movement = max(0.0, self.rate * 10.0 - centre)
            return x * centre + movement * shaped
        # QUICK, quickrates_rc_expo off
        rc_rate = self.rc_rate * 2
        max_dps = max(self.rate * 10, rc_rate)
        super_config = (max_dps / rc_rate - 1) / (max_dps / rc_rate)
        shaped = a**3 * expo + a * (1 - expo)
        super_factor = 1.0 / _clamp(1.0 - shaped * super_config, 0.01, 1.0)
        return _clamp(x * rc_rate * super_factor, -SETPOINT_RATE_LIMIT, SETPOINT_RATE_LIMIT)

    def setpoint(self, x: float) -> float:
        """The rate setpoint (°/s) at deflection ``x`` ∈ [−1, 1]: the curve within
        ± ``rate_limit`` (rawSetpoint)."""
        lim = float(self.rate_limit)
        return _clamp(self.curve(_clamp(x, -1.0, 1.0)), -lim, lim)

    @property
    def max_rate(self) -> float:
        """``getMaxRcRate``: the curve at full stick, not clamped (°/s)."""
        return self.curve(1.0)


DEFAULT_RATES = AxisRates()


def angle_from_setpoint(api_version: tuple[int, int] | None) -> bool:
    """Whether an FC of this MSP API version takes the angle-mode angle from the rate
    setpoint (4.5 and later) rather than from the stick (4.4 and earlier)."""
    return api_version is not None and tuple(api_version) >= MSP_API_ANGLE_FROM_SETPOINT


def angle_fraction(rates: AxisRates, x: float, from_setpoint: bool) -> float:
    """The angle-mode angle at deflection ``x`` as a fraction of ``angle_limit``."""
    x = _clamp(x, -1.0, 1.0)
    if not from_setpoint:
        return x
    top = rates.max_rate
    return _clamp(rates.setpoint(x) / top, -1.0, 1.0) if top > 0 else 0.0


def rates_from_rc_tuning(fields: Mapping[str, Any]) -> tuple[AxisRates, AxisRates, AxisRates]:
    """Roll, pitch and yaw rates from a decoded MSP_RC_TUNING reply. Fields an older FC does
    not send take what that FC meant by their absence: no ``ratesType`` (before API 1.43) is
    BETAFLIGHT rates, no rate limits (before 1.42) the largest."""
    kind = fields.get("ratesType", RATES_TYPE_BETAFLIGHT)
    out = []
    for axis in AXES:
        suffix = axis.capitalize()
        out.append(
            AxisRates(
                rates_type=kind,
                rc_rate=fields[f"rcRate{suffix}"],
                rate=fields[f"rate{suffix}"],
                expo=fields[f"rcExpo{suffix}"],
                rate_limit=fields.get(f"rateLimit{suffix}", CONTROL_RATE_CONFIG_RATE_LIMIT_MAX),
            )
        )
    roll, pitch, yaw = out
    return roll, pitch, yaw


def rc_tuning_fields(
    roll: AxisRates, pitch: AxisRates, yaw: AxisRates, *, thr_mid8: int = 50, thr_expo8: int = 0
) -> dict[str, Any]:
    """The MSP_RC_TUNING reply fields (API 1.47, master) of a profile whose axes share one
    ``rates_type``, for ``protocol.msp.encode_payload``."""
    if not roll.rates_type == pitch.rates_type == yaw.rates_type:
        raise ValueError("a rate profile has one rates_type for all axes")
    fields: dict[str, Any] = {
        "tpaRate": 0,
        "thrMid8": thr_mid8,
        "thrExpo8": thr_expo8,
        "tpaBreakpoint": 0,
        "throttleLimitType": 0,
        "throttleLimitPercent": 100,
        "ratesType": roll.rates_type,
        "thrHover8": 50,
    }
    for axis, r in zip(AXES, (roll, pitch, yaw), strict=True):
        suffix = axis.capitalize()
        fields[f"rcRate{suffix}"] = r.rc_rate
        fields[f"rcExpo{suffix}"] = r.expo
        fields[f"rate{suffix}"] = r.rate
        fields[f"rateLimit{suffix}"] = r.rate_limit
    return fields
