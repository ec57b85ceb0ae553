"""firmware_ref.fixed: C semantics, error bounds, and bit-exactness against c/fixed.c."""

import ctypes
import math
import random
import re
from fractions import Fraction
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_ref import fixed as fx

C_DIR = Path(fx.__file__).parent / "c"
I32 = (fx.INT32_MIN, fx.INT32_MAX)
EDGES = [
    fx.INT32_MIN,
    fx.INT32_MIN + 1,
    -fx.ONE - 1,
    -fx.ONE,
    -fx.HALF,
    -2,
    -1,
    0,
    1,
    2,
    fx.HALF,
    fx.ONE,
    fx.ONE + 1,
    fx.PI,
    fx.TWO_PI,
    fx.INT32_MAX - 1,
    fx.INT32_MAX,
]


# -- C semantics, by hand --------------------------------------------------------------


def test_saturation():
    assert fx.add(fx.INT32_MAX, 1) == fx.INT32_MAX
    assert fx.sub(fx.INT32_MIN, 1) == fx.INT32_MIN
    assert fx.mul(fx.from_int(30000), fx.from_int(30000)) == fx.INT32_MAX
    assert fx.mul(fx.from_int(-30000), fx.from_int(30000)) == fx.INT32_MIN
    assert fx.shl(1 << 30, 1) == fx.INT32_MAX and fx.shl(-(1 << 30), 2) == fx.INT32_MIN
    assert fx.from_int(40000) == fx.INT32_MAX


def test_multiplication_rounds_half_up():
    # 1 LSB × 0.5 = 0.5 LSB: a tie, rounds up to 1; -0.5 LSB rounds up to 0.
    assert fx.mul(1, fx.HALF) == 1
    assert fx.mul(-1, fx.HALF) == 0
    assert fx.mul(3, fx.HALF) == 2  # 1.5 -> 2
    assert fx.mul(-3, fx.HALF) == -1  # -1.5 -> -1
    assert fx.mul(fx.from_float(1.5), fx.from_float(-2.0)) == fx.from_float(-3.0)


def test_division_truncates_toward_zero():
    two = fx.from_int(2)
    assert fx.div(-1, two) == 0  # -0.5 LSB -> 0 (floor division would give -1)
    assert fx.div(-3, two) == -1
    assert fx.div(fx.from_int(-7), two) == fx.from_float(-3.5)
    assert fx.div(fx.from_int(1), fx.from_int(3)) == 21845  # 0.33333 truncated
    assert fx.div(fx.from_int(-1), fx.from_int(3)) == -21845
    assert fx.div(5, 0) == fx.INT32_MAX and fx.div(-5, 0) == fx.INT32_MIN and fx.div(0, 0) == 0
    assert fx.muldiv(-7, 1, 2) == -3 and fx.muldiv(7, -1, 2) == -3


def test_shift_is_arithmetic():
    assert fx.shr(-1, 1) == -1 and fx.shr(-3, 1) == -2 and fx.shr(3, 1) == 1


def test_float_conversion():
    assert fx.from_float(1.0) == fx.ONE
    assert fx.from_float(-0.5 / fx.ONE) == 0  # -0.5 LSB rounds half up to 0
    assert fx.from_float(0.5 / fx.ONE) == 1
    assert fx.from_float(1e12) == fx.INT32_MAX and fx.from_float(-1e12) == fx.INT32_MIN
    assert fx.to_float(fx.from_float(3.25)) == 3.25
    with pytest.raises(ValueError, match="NaN"):
        fx.from_float(float("nan"))


def test_wrap_pi():
    # [-PI, PI): floor modulo TWO_PI (= 2·PI + 1, the Q16 2π), and the one residue that
    # would give +PI gives -PI (the same angle: Q16 ±PI are 0.84 LSB apart on the circle)
    assert fx.wrap_pi(fx.PI) == -fx.PI and fx.wrap_pi(-fx.PI) == -fx.PI
    assert fx.wrap_pi(fx.PI - 1) == fx.PI - 1 and fx.wrap_pi(-fx.PI + 1) == -fx.PI + 1
    assert fx.wrap_pi(fx.PI + 1) == -fx.PI  # PI + 1 − TWO_PI
    assert fx.wrap_pi(-fx.PI - 1) == -fx.PI  # −PI − 1 + TWO_PI = +PI, given as −PI
    assert fx.wrap_pi(-fx.PI - 2) == fx.PI - 1
    assert fx.wrap_pi(fx.PI + 2 * fx.TWO_PI) == -fx.PI and fx.wrap_pi(0) == 0
    assert fx.wrap_pi(fx.from_float(3 * math.pi / 2)) == fx.from_float(3 * math.pi / 2) - fx.TWO_PI
    near = [k * fx.TWO_PI + fx.PI + d for k in (-3, -1, 0, 1, 5000) for d in range(-3, 4)]
    for a in EDGES + near + [-a for a in near]:
        w = fx.wrap_pi(a)
        assert -fx.PI <= w < fx.PI, a
        assert (w - a) % fx.TWO_PI == 0 or (w == -fx.PI and (a - fx.PI) % fx.TWO_PI == 0), a


def _exact_shift(a, n):
    """sat(floor(a · 2^n)), by exact rational arithmetic."""
    return fx.sat(math.floor(Fraction(a) * Fraction(2) ** n))


def test_shifts_are_defined_for_every_count():
    # shr(a, n) = floor(a / 2^n), shl(a, n) = sat(a · 2^n), for any int n: a negative count
    # shifts the other way, a count beyond 31 gives the (exact) result of 31
    values = [*EDGES, 3, -3, 12345, -12345, 1 << 30, -(1 << 30)]
    for a in values:
        for n in range(-70, 71):
            assert fx.shr(a, n) == _exact_shift(a, -n), (a, n)
            assert fx.shl(a, n) == _exact_shift(a, n), (a, n)
    big = 10**9  # held at 31, not a shift by a billion
    assert fx.shl(1, big) == fx.INT32_MAX and fx.shl(-1, big) == fx.INT32_MIN
    assert fx.shl(0, big) == 0 and fx.shr(-5, big) == -1 and fx.shr(5, big) == 0
    assert fx.shr(1, -big) == fx.INT32_MAX and fx.shl(-7, -big) == -1


def test_square_roots():
    assert fx.sqrt(fx.from_int(4)) == fx.from_int(2)
    assert fx.sqrt(fx.from_int(2)) == math.isqrt(2 << 32)
    assert fx.sqrt(-5) == 0 and fx.isqrt(-1) == 0
    assert fx.isqrt((1 << 63) - 1) == 3037000499


# -- accuracy of the trigonometry ---------------------------------------------------------

BOUNDS = {"sin": 3.0e-5, "cos": 3.0e-5, "atan2": 1.0e-5, "asin": 1.0e-5}  # fixed.py's table


def _max_error(fn, ref, args):
    return max(abs(fx.to_float(fn(*a)) - ref(*a)) for a in args)


def test_trig_error_bounds():
    rnd = random.Random(7)
    angles = (
        [rnd.randint(*I32) for _ in range(40_000)]
        + [rnd.randint(-800_000, 800_000) for _ in range(40_000)]
        + EDGES
    )
    assert (
        _max_error(fx.sin, lambda a: math.sin(a / fx.ONE), [(a,) for a in angles]) < BOUNDS["sin"]
    )
    assert (
        _max_error(fx.cos, lambda a: math.cos(a / fx.ONE), [(a,) for a in angles]) < BOUNDS["cos"]
    )
    plane = [(rnd.randint(*I32), rnd.randint(*I32)) for _ in range(40_000)]
    plane += [(rnd.randint(-300, 300), rnd.randint(-300, 300)) for _ in range(20_000)]
    plane += [(y, x) for y in EDGES for x in EDGES if (x, y) != (0, 0)]
    assert _max_error(fx.atan2, math.atan2, plane) < BOUNDS["atan2"]
    unit = [(rnd.randint(-fx.ONE, fx.ONE),) for _ in range(40_000)] + [(a,) for a in EDGES]
    assert (
        _max_error(fx.asin, lambda a: math.asin(max(-1.0, min(1.0, a / fx.ONE))), unit)
        < BOUNDS["asin"]
    )
    flight = [(rnd.randint(-100 * fx.ONE, 100 * fx.ONE),) for _ in range(40_000)]
    for fn, ref in ((fx.sin, math.sin), (fx.cos, math.cos)):
        assert _max_error(fn, lambda a, ref=ref: ref(a / fx.ONE), flight) < 1.3e-5


def test_c_tables_are_the_python_tables():
    source = (C_DIR / "fixed.c").read_text()
    for name, table in (
        ("SIN_Q30", fx._SIN_Q30),
        ("COS_Q30", fx._COS_Q30),
        ("ATAN_Q30", fx._ATAN_Q30),
    ):
        body = re.search(rf"{name}\[\d+\] = \{{(.*?)\}};", source, re.S).group(1)
        assert tuple(int(v) for v in body.replace("\n", " ").split(",") if v.strip()) == table


def test_trig_special_values():
    assert fx.atan2(0, 0) == 0
    assert fx.atan2(0, -fx.ONE) == fx.PI  # the result range is (-π, π]
    assert fx.atan2(fx.ONE, 0) == fx.from_float(math.pi / 2)
    assert fx.sin(0) == 0 and fx.cos(0) == fx.ONE
    assert fx.asin(fx.ONE) == fx.from_float(math.pi / 2)
    assert fx.asin(2 * fx.ONE) == fx.asin(fx.ONE)  # clamped


# -- bit-exactness against the C twin ----------------------------------------------------------


@pytest.fixture(scope="module")
def libfixed(libfixed_path):
    c = ctypes.CDLL(str(libfixed_path))
    i32, i64 = ctypes.c_int32, ctypes.c_int64
    sigs = {
        "sat": ([i64], i32),
        "add": ([i32, i32], i32),
        "sub": ([i32, i32], i32),
        "mul": ([i32, i32], i32),
        "div": ([i32, i32], i32),
        "muldiv": ([i32, i32, i32], i32),
        "shr": ([i32, ctypes.c_int], i32),
        "shl": ([i32, ctypes.c_int], i32),
        "from_int": ([i32], i32),
        "from_float": ([ctypes.c_double], i32),
        "to_float": ([i32], ctypes.c_double),
        "isqrt": ([i64], i64),
        "sqrt": ([i32], i32),
        "sin": ([i32], i32),
        "cos": ([i32], i32),
        "wrap_pi": ([i32], i32),
        "atan2": ([i32, i32], i32),
        "asin": ([i32], i32),
    }
    for name, (argtypes, restype) in sigs.items():
        fn = getattr(c, "fx_" + name)
        fn.argtypes, fn.restype = argtypes, restype
    return c


def _int32s(rnd, n):
    """Uniform int32s mixed with small values, powers of two ± 1, and the edges."""
    out = list(EDGES)
    while len(out) < n:
        kind = rnd.random()
        if kind < 0.5:
            out.append(rnd.randint(*I32))
        elif kind < 0.8:
            out.append(rnd.randint(-4 * fx.ONE, 4 * fx.ONE))
        else:
            out.append(fx.sat(rnd.choice((-1, 1)) * (1 << rnd.randrange(32)) + rnd.randint(-1, 1)))
    return out


N = 100_000


@pytest.mark.parametrize("name", ["add", "sub", "mul", "div", "atan2"])
def test_binary_ops_bit_exact(libfixed, name):
    rnd = random.Random(name)
    a, b = _int32s(rnd, N), _int32s(rnd, N)
    rnd.shuffle(b)
    py, c = getattr(fx, name), getattr(libfixed, "fx_" + name)
    pairs = list(zip(a, b, strict=True)) + [(x, y) for x in EDGES for y in EDGES]
    bad = [(x, y, py(x, y), c(x, y)) for x, y in pairs if py(x, y) != c(x, y)]
    assert bad[:5] == []


@pytest.mark.parametrize("name", ["sin", "cos", "asin", "sqrt", "from_int", "wrap_pi"])
def test_unary_ops_bit_exact(libfixed, name):
    rnd = random.Random(name)
    values = _int32s(rnd, N)
    if name == "asin":
        values += [rnd.randint(-fx.ONE - 10, fx.ONE + 10) for _ in range(N)]
    py, c = getattr(fx, name), getattr(libfixed, "fx_" + name)
    bad = [(v, py(v), c(v)) for v in values if py(v) != c(v)]
    assert bad[:5] == []


def test_muldiv_and_shifts_bit_exact(libfixed):
    rnd = random.Random(3)
    a, b, d = _int32s(rnd, N), _int32s(rnd, N), _int32s(rnd, N)
    rnd.shuffle(b)
    rnd.shuffle(d)
    assert [
        (x, y, z)
        for x, y, z in zip(a, b, d, strict=True)
        if fx.muldiv(x, y, z) != libfixed.fx_muldiv(x, y, z)
    ] == []
    shifts = [rnd.randrange(32) for _ in range(N)]
    assert [
        (x, n) for x, n in zip(a, shifts, strict=True) if fx.shr(x, n) != libfixed.fx_shr(x, n)
    ] == []
    assert [
        (x, n) for x, n in zip(a, shifts, strict=True) if fx.shl(x, n) != libfixed.fx_shl(x, n)
    ] == []
    big = [rnd.randint(-(1 << 40), (1 << 63) - 1) for _ in range(N)] + [0, 1, (1 << 63) - 1]
    assert [n for n in big if fx.isqrt(n) != libfixed.fx_isqrt(n)] == []
    sats = [rnd.randint(-(1 << 40), 1 << 40) for _ in range(N)] + [-(1 << 63), (1 << 63) - 1]
    assert [n for n in sats if fx.sat(n) != libfixed.fx_sat(n)] == []


def test_shift_counts_outside_0_31_are_defined_and_equal_in_c(libfixed):
    # C's own shifts are undefined for these counts; fx_shr / fx_shl check the count
    counts = [*range(-70, 71), -(2**31), -(2**31) + 1, 2**31 - 1, 2**31 - 2, 1000, -1000]
    values = _int32s(random.Random(6), 300)
    for n in counts:
        for a in values:
            assert libfixed.fx_shr(a, n) == fx.shr(a, n), (a, n)
            assert libfixed.fx_shl(a, n) == fx.shl(a, n), (a, n)


def test_sincos_is_sin_and_cos_bit_for_bit(libfixed):
    fn = libfixed.fx_sincos
    fn.argtypes = [ctypes.c_int32, ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_int32)]
    s, c = ctypes.c_int32(), ctypes.c_int32()
    for a in _int32s(random.Random("sincos"), N):
        fn(a, ctypes.byref(s), ctypes.byref(c))
        assert fx.sincos(a) == (fx.sin(a), fx.cos(a)) == (s.value, c.value), a


def test_float_conversions_bit_exact(libfixed):
    rnd = random.Random(4)
    xs = [rnd.uniform(-40000, 40000) for _ in range(N)] + [rnd.uniform(-2, 2) for _ in range(N)]
    xs += [k / fx.ONE + 0.5 / fx.ONE for k in range(-2000, 2000)]  # exact rounding ties
    xs += [0.0, -0.0, 1e300, -1e300, float("inf"), float("-inf")]
    assert [x for x in xs if fx.from_float(x) != libfixed.fx_from_float(x)] == []
    assert all(fx.to_float(v) == libfixed.fx_to_float(v) for v in _int32s(random.Random(5), 10_000))


@given(st.integers(-(2**63), 2**63 - 1), st.integers(-(2**63), 2**63 - 1).filter(bool))
def test_tdiv_is_cs_int64_division(a, b):
    q = fx.tdiv(a, b)
    assert q == math.trunc(Fraction(a, b))  # C99 6.5.5: truncation toward zero
    assert abs(a - q * b) < abs(b)  # the remainder, with the dividend's sign
    assert fx.tdiv(-7, 2) == -3 and fx.tdiv(7, -2) == -3 and fx.tdiv(-7, -2) == 3
