"""The integer unit conversions of the firmware: what the radio and the GNSS carry (mm, mm/s,
centidegrees) into the Q16 SI values the flight logic computes with.

One conversion per unit, used by every path (the GNSS driver, the fleet radio's commands,
the commander's SI methods), so that a command and a fix of the same value give the same
Q16 number. Integer arithmetic only; a C twin is one int64 multiply and divide each.
"""

from __future__ import annotations

import math
import numbers

from firmware_ref import fixed as fx

__all__ = ["cdeg_to_q16", "float32_bits_to_q16", "mm_to_q16", "si_to_cdeg", "si_to_mm"]


def mm_to_q16(mm: int) -> int:
    """Millimetres (or mm/s) to Q16 metres: mm · 2^16 / 1000 = mm · 8192 / 125, truncated
    toward zero (as C divides); saturated to int32."""
    return fx.muldiv(mm, 8192, 125)


def cdeg_to_q16(cdeg: int) -> int:
    """Centidegrees to Q16 radians: cdeg · π / 18000 with π in Q16 (``fixed.PI``), truncated
    toward zero; saturated to int32."""
    return fx.muldiv(cdeg, fx.PI, 18000)


def float32_bits_to_q16(bits: int) -> int | None:
    """An IEEE 754 single (its 32 bits, as a MAVLink float field arrives) as Q16, rounded
    half up and saturated, as ``fixed.from_float`` would round it; None for NaN and ±inf.
    Integer arithmetic only: sign, exponent and mantissa, and one shift."""
    exponent = (bits >> 23) & 0xFF
    if exponent == 0xFF:
        return None
    mantissa = bits & 0x7F_FFFF
    if exponent:
        mantissa |= 0x80_0000
        shift = exponent - 150 + 16  # value = mantissa · 2^(exponent − 150); Q16: + 16
    else:
        shift = -149 + 16  # subnormal
    if bits >> 31:
        mantissa = -mantissa
    if shift >= 0:
        q = mantissa << shift if shift < 40 else (fx.INT32_MAX if mantissa > 0 else fx.INT32_MIN)
        return fx.INT32_MAX if q > fx.INT32_MAX else fx.INT32_MIN if q < fx.INT32_MIN else q
    if shift < -40:  # |value| < 2^-17: rounds to 0
        return 0
    return (mantissa + (1 << (-shift - 1))) >> -shift


def si_to_mm(x: float) -> int | None:
    """A finite real number of metres (or m/s) as whole millimetres, rounded half up; None
    for anything else. The host's side (scripts, tests): a float in, the radio's unit out."""
    f = _finite(x)
    return None if f is None else math.floor(f * 1000.0 + 0.5)


def si_to_cdeg(x: float) -> int | None:
    """A finite real angle in radians as whole centidegrees, rounded half up; None for
    anything else (the host's side, as :func:`si_to_mm`)."""
    f = _finite(x)
    return None if f is None else math.floor(math.degrees(f) * 100.0 + 0.5)


def _finite(x: object) -> float | None:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        return None
    try:
        f = float(x)
    except (OverflowError, ValueError):
        return None
    return f if math.isfinite(f) and abs(f) < 1e12 else None
