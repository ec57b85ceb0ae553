"""firmware_ref.units: one integer conversion per unit, the same for the radio, the GNSS and
the commander's SI methods."""

import math
import struct
from fractions import Fraction

from hypothesis import given
from hypothesis import strategies as st

from firmware_ref import fixed as fx
from firmware_ref import units
from firmware_ref.commander import Commander, Mode, Result


def test_known_values():
    assert units.mm_to_q16(1) == 65 and units.mm_to_q16(-1) == -65  # 65.536, toward zero
    assert units.mm_to_q16(1000) == fx.ONE and units.mm_to_q16(125) == 8192
    assert units.mm_to_q16(10**12) == fx.INT32_MAX  # saturated
    assert units.cdeg_to_q16(18000) == fx.PI and units.cdeg_to_q16(-9000) == -(fx.PI // 2)
    assert (
        units.si_to_mm(0.3) == 300 and units.si_to_mm(-0.0005) == 0 and units.si_to_mm(2.5) == 2500
    )
    assert units.si_to_cdeg(math.pi / 2) == 9000
    for bad in (math.nan, math.inf, "1", None, True, 1j, 1e13):
        assert units.si_to_mm(bad) is None and units.si_to_cdeg(bad) is None


@given(st.integers(-1_000_000, 1_000_000))
def test_mm_to_q16_is_the_exact_product_truncated(mm):
    assert units.mm_to_q16(mm) == math.trunc(Fraction(mm * 65536, 1000))


@given(st.integers(-50_000, 50_000), st.integers(-50_000, 50_000), st.integers(-12_000, -500))
def test_a_scripted_goto_and_the_radios_give_the_same_setpoint(n, e, d):
    def commander() -> Commander:
        c = Commander()
        c._mode, c._gnss_ok = Mode.HOLD, True  # flying, as the radio tests' rig has it
        return c

    script, radio = commander(), commander()
    r1 = script.goto(n / 1000, e / 1000, d / 1000, speed=1.5)
    r2 = radio.goto_q16(units.mm_to_q16(n), units.mm_to_q16(e), units.mm_to_q16(d),
                        None, units.mm_to_q16(1500))  # fmt: skip
    assert r1 is r2
    if r1 is Result.ACCEPTED:
        assert (script._tgt_n, script._tgt_e, script._tgt_d) == (radio._tgt_n, radio._tgt_e,
                                                                 radio._tgt_d)  # fmt: skip


@given(st.integers(0, 2**32 - 1))
def test_float32_bits_to_q16_rounds_as_from_float(bits):
    (value,) = struct.unpack("<f", struct.pack("<I", bits))
    got = units.float32_bits_to_q16(bits)
    if not math.isfinite(value):
        assert got is None
    else:
        assert got == fx.from_float(value)


def test_float32_bits_to_q16_known_values():
    def bits(x: float) -> int:
        return struct.unpack("<I", struct.pack("<f", x))[0]

    assert units.float32_bits_to_q16(bits(1.0)) == fx.ONE
    assert units.float32_bits_to_q16(bits(-0.5)) == -32768
    assert units.float32_bits_to_q16(bits(2**-17)) == 1  # half an LSB rounds up
    assert units.float32_bits_to_q16(bits(-(2**-17))) == 0  # ... toward +inf
    assert units.float32_bits_to_q16(bits(1e10)) == fx.INT32_MAX
    assert units.float32_bits_to_q16(bits(-1e10)) == fx.INT32_MIN
    assert units.float32_bits_to_q16(0x7FC0_0000) is None  # NaN
