"""The fixed-point core of the firmware, with the semantics of its C twin ``c/fixed.c``.

Every value is a Python int held to the C ``int32_t`` range; products and sums are formed
in (at most) ``int64_t`` width, as the C code does, then rounded and saturated.

Q formats used by the firmware
------------------------------

| name | C type  | frac | holds                                            | range  | resolution |
|------|---------|------|--------------------------------------------------|--------|------------|
| Q16  | int32_t | 16   | metres, m/s, m/s², rad, rad/s, gains, PWM ratio, | ±32768 | 1.526e-5   |
|      |         |      | filter coefficients, dimensionless ratios        |        |            |
| Q28  | int32_t | 28   | asin internals                                   | ±8     | 3.725e-9   |
| Q30  | int32_t | 30   | sin, cos and atan tables, trig internals         | ±2     | 9.313e-10  |
| turn | uint32  | 32   | binary angles: 2^32 = one turn (sin, cos)        | 1 turn | 1.463e-9 rad |
| Q32  | int64_t | 32   | filter and integrator states (see their modules) | ±2^31  | 2.328e-10  |
| µs   | int64_t | 0    | time in integer microseconds                     |        | 1 µs       |

Sensor raw values (Pa, 0.01 °C, counts) stay plain ints in their own units until a driver
converts them to Q16.

Rules (identical in C)
----------------------
- Saturation: every result is clamped to [INT32_MIN, INT32_MAX] (``sat``).
- Multiplication rounds half up: ``(a·b + 2^15) >> 16`` with an arithmetic (floor) shift.
  This one rounding rule is used for every fixed-point product, in every Q format.
- Division truncates toward zero, as C does: ``(a·2^16) / b``. Dividing by zero returns
  INT32_MAX for a > 0, INT32_MIN for a < 0 and 0 for 0 (C would be undefined).
- ``shr`` is an arithmetic shift (floor); ``shl`` saturates. Both are defined for every
  shift count: ``shr(a, n)`` = floor(a / 2^n) and ``shl(a, n)`` = sat(a · 2^n), a negative
  count shifting the other way; a count beyond 31 gives the result of 31, which for an int32
  is the exact value (C's own shifts are undefined there; ``fx_shr``/``fx_shl`` check the
  count, so no count is undefined in the twin either).
- ``wrap_pi`` wraps into [−PI, PI): floor modulo TWO_PI (the Q16 2π, 2·PI + 1, as 2π is
  0.84 LSB above 2·PI) and the one residue that lands on +PI goes to −PI (Q16 PI and −PI are
  0.84 LSB apart on the circle: the same angle at this resolution).
- ``from_float`` rounds half up and saturates; ``to_float`` is exact. Both are for set-up
  and display only: the hot path never touches a float.

Trigonometry (inputs and outputs Q16 radians unless stated), maximum errors against the exact
function at the exact value of the Q16 input, checked by ``tests/firmware/test_fixed.py``:

| function | domain                          | max abs error |
|----------|---------------------------------|---------------|
| sin, cos | abs(a) ≤ 100 rad                | 1.3e-5        |
| sin, cos | any Q16 angle (±32768 rad)      | 3.0e-5        |
| atan2    | the whole plane                 | 1.0e-5 rad    |
| asin     | [-1, 1]                         | 1.0e-5 rad    |

sin and cos take the nearest of 1024 points of a sin and a cos table (Q30) over one turn
and correct by the first-order Taylor term, reached through a binary angle (Q32 turns;
the conversion constant's rounding is what grows the error on huge angles); atan2
interpolates a 256-step table of atan on [0, 1] in the first octant. Tables are faster
than polynomials in Python and as cheap in C (8 KB + 1 KB of flash).
"""

from __future__ import annotations

import math

__all__ = [
    "HALF",
    "INT32_MAX",
    "INT32_MIN",
    "ONE",
    "PI",
    "TWO_PI",
    "add",
    "asin",
    "atan2",
    "cos",
    "div",
    "from_float",
    "from_int",
    "isqrt",
    "mul",
    "muldiv",
    "sat",
    "shl",
    "shr",
    "sin",
    "sincos",
    "sqrt",
    "sub",
    "tdiv",
    "to_float",
    "wrap_pi",
]

INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
INT64_MAX = (1 << 63) - 1

FRAC = 16
ONE = 1 << FRAC  # 1.0 in Q16
HALF = 1 << (FRAC - 1)  # 0.5 in Q16: the rounding bias of ``mul``

PI = 205887  # π in Q16
TWO_PI = 411775  # 2π in Q16

_ONE_Q28 = 1 << 28
_PI_Q30 = 3373259426  # round(π · 2^30)
_HALF_PI_Q30 = 1686629713  # round(π/2 · 2^30)

# Trigonometry by tables (the same tables are literals in fixed.c; tests/firmware/test_fixed.py
# checks they agree). An angle becomes a binary angle first, Q32 turns (2^32 = one turn),
# so the range reduction is a free modulo 2^32; then the nearest of 1024 table points
# x_i and the remainder δ give sin(x_i + δ) ≈ sin x_i + δ·cos x_i and
# cos(x_i + δ) ≈ cos x_i − δ·sin x_i (|δ| ≤ π/1024: error ≤ δ²/2 = 4.7e-6).
_RAD_TO_TURNS = 683565276  # round(2^32 / 2π): Q16 radians · this >> 16 = Q32 turns
_TURN_TO_RAD = 102944  # round(2π · 2^14): (Q32 turns · this) >> 16 = Q30 radians
_SIN_Q30 = tuple(round(math.sin(2 * math.pi * i / 1024) * 2**30) for i in range(1024))
_COS_Q30 = tuple(round(math.cos(2 * math.pi * i / 1024) * 2**30) for i in range(1024))
_ATAN_Q30 = tuple(round(math.atan(i / 256) * 2**30) for i in range(257))


def sat(x: int) -> int:
    """Clamp an integer to the int32 range."""
    if x > INT32_MAX:
        return INT32_MAX
    if x < INT32_MIN:
        return INT32_MIN
    return x


def add(a: int, b: int) -> int:
    """Saturating a + b."""
    s = a + b
    return INT32_MAX if s > INT32_MAX else INT32_MIN if s < INT32_MIN else s


def sub(a: int, b: int) -> int:
    """Saturating a − b."""
    s = a - b
    return INT32_MAX if s > INT32_MAX else INT32_MIN if s < INT32_MIN else s


def mul(a: int, b: int) -> int:
    """Q16 product, rounded half up, saturated."""
    p = (a * b + HALF) >> FRAC
    return INT32_MAX if p > INT32_MAX else INT32_MIN if p < INT32_MIN else p


def div(a: int, b: int) -> int:
    """Q16 quotient a / b, truncated toward zero, saturated (see the module doc for b = 0)."""
    if b == 0:
        return INT32_MAX if a > 0 else INT32_MIN if a < 0 else 0
    n = a << FRAC
    q = abs(n) // abs(b)
    if (n < 0) != (b < 0):
        q = -q
    return INT32_MAX if q > INT32_MAX else INT32_MIN if q < INT32_MIN else q


def muldiv(a: int, b: int, c: int) -> int:
    """a·b / c with a 64-bit product, truncated toward zero, saturated; c = 0 as ``div``.

    Scale-free: use it to rescale by a ratio of integers (e.g. counts · full_scale / 32768).
    """
    p = a * b
    if c == 0:
        return INT32_MAX if p > 0 else INT32_MIN if p < 0 else 0
    q = abs(p) // abs(c)
    if (p < 0) != (c < 0):
        q = -q
    return INT32_MAX if q > INT32_MAX else INT32_MIN if q < INT32_MIN else q


def tdiv(a: int, b: int) -> int:
    """a / b truncated toward zero, not saturated: C's ``/`` on int64_t operands (b ≠ 0),
    for the int64 intermediates of set-up and unit arithmetic."""
    q = abs(a) // abs(b)
    return -q if (a < 0) != (b < 0) else q


def shr(a: int, n: int) -> int:
    """Arithmetic shift right: floor(a / 2^n), for any integer count n (as ``fx_shr``).

    A count beyond 31 gives the result of 31 (0 or −1: the exact floor for an int32 a); a
    negative count shifts left, saturated, as ``shl(a, −n)``.
    """
    if n < 0:
        return shl(a, 31 if n < -31 else -n)
    return a >> (31 if n > 31 else n)


def shl(a: int, n: int) -> int:
    """Shift left, saturated: sat(a · 2^n), for any integer count n (as ``fx_shl``).

    A count beyond 31 gives the result of 31 (INT32_MAX, INT32_MIN or 0: the exact saturated
    value for an int32 a); a negative count shifts right, as ``shr(a, −n)``.
    """
    if n < 0:
        return shr(a, 31 if n < -31 else -n)
    return sat(a << (31 if n > 31 else n))


def from_int(n: int) -> int:
    """An integer as Q16, saturated."""
    return sat(n << FRAC)


def from_float(x: float) -> int:
    """A float as Q16, rounded half up and saturated (set-up and display only)."""
    if x != x:  # NaN
        raise ValueError("cannot convert NaN to fixed point")
    scaled = x * ONE + 0.5
    if scaled >= INT32_MAX:
        return INT32_MAX
    if scaled <= INT32_MIN:
        return INT32_MIN
    return math.floor(scaled)


def to_float(a: int) -> float:
    """A Q16 value as a float (exact)."""
    return a / ONE


def isqrt(n: int) -> int:
    """floor(sqrt(n)) for 0 <= n <= INT64_MAX; negative n gives 0."""
    return math.isqrt(n) if n > 0 else 0


def sqrt(a: int) -> int:
    """Q16 square root (floor); negative inputs give 0."""
    return math.isqrt(a << FRAC) if a > 0 else 0


def wrap_pi(a: int) -> int:
    """A Q16 angle wrapped into [−PI, PI): floor modulo TWO_PI (as C's ``%`` corrected for
    sign), the one residue that would give +PI given as −PI (see the module doc)."""
    w = (a + PI) % TWO_PI - PI
    return -PI if w == PI else w


def _mul28(a: int, b: int) -> int:
    return (a * b + (1 << 27)) >> 28


def sincos(a: int) -> tuple[int, int]:
    """(sin a, cos a), Q16, of a Q16 angle in radians (the rotations of the estimators take
    both at once)."""
    t = ((a * _RAD_TO_TURNS) >> 16) + (1 << 21)  # + half a step: round to the nearest point
    i = (t >> 22) & 1023
    d = (((t & 0x3FFFFF) - (1 << 21)) * _TURN_TO_RAD) >> 16  # δ, Q30 rad
    s0 = _SIN_Q30[i]
    c0 = _COS_Q30[i]
    return (
        (s0 + ((c0 * d + (1 << 29)) >> 30) + 8192) >> 14,
        (c0 - ((s0 * d + (1 << 29)) >> 30) + 8192) >> 14,
    )


def sin(a: int) -> int:
    """Q16 sine of a Q16 angle in radians."""
    return sincos(a)[0]


def cos(a: int) -> int:
    """Q16 cosine of a Q16 angle in radians."""
    return sincos(a)[1]


def atan2(y: int, x: int) -> int:
    """Q16 atan2(y, x) in [-π, π] for Q16 (or any equally scaled: |y|, |x| < 2^39) y and x;
    atan2(0, 0) = 0. The octant's ratio z in [0, 1] (Q24) indexes a 256-step table of atan
    (Q30), interpolated, then rounded to Q16."""
    if x == 0 and y == 0:
        return 0
    ax = -x if x < 0 else x
    ay = -y if y < 0 else y
    z = (ay << 24) // ax if ax >= ay else (ax << 24) // ay
    i = z >> 16
    t = _ATAN_Q30[i]
    if i < 256:
        t += ((_ATAN_Q30[i + 1] - t) * (z & 0xFFFF) + 32768) >> 16
    if ax < ay:
        t = _HALF_PI_Q30 - t
    if x < 0:
        t = _PI_Q30 - t
    return ((-t if y < 0 else t) + 8192) >> 14


def asin(a: int) -> int:
    """Q16 arcsine of a Q16 value; inputs beyond ±1 are clamped to ±1."""
    if a > ONE:
        a = ONE
    elif a < -ONE:
        a = -ONE
    s = a << 12  # Q16 -> Q28, exact
    c = _ONE_Q28 - _mul28(s, s)
    root = math.isqrt(c << 28) if c > 0 else 0  # Q28
    return atan2(s, root)
