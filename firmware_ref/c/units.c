/* units.c - see units.h and firmware_ref/units.py. */
#include "units.h"

#include "fixed.h"

/* fx.muldiv(x, b, c) of the reference for any int64_t x, 0 < b < 2^18 and c > 0: beyond
 * |x| = 2^45 the exact quotient is far outside int32_t, so it saturates by x's sign; below,
 * x * b fits an int64_t and C's division truncates toward zero as the reference's does. */
static int32_t scale(int64_t x, int64_t b, int64_t c) {
    const int64_t big = INT64_C(1) << 45;
    if (x >= big) return INT32_MAX;
    if (x <= -big) return INT32_MIN;
    return fx_sat(x * b / c);
}

int32_t cq_mm_to_q16(int64_t mm) { return scale(mm, 8192, 125); }

int32_t cq_cdeg_to_q16(int64_t cdeg) { return scale(cdeg, FX_PI, 18000); }

bool cq_float32_bits_to_q16(uint32_t bits, int32_t *out) {
    uint32_t exponent = (bits >> 23) & 0xFFu;
    int64_t mantissa = (int64_t)(bits & 0x7FFFFFu);
    int shift;
    if (exponent == 0xFFu) return false; /* NaN, +-inf */
    if (exponent != 0) {
        mantissa |= 0x800000;
        shift = (int)exponent - 150 + 16; /* value = mantissa * 2^(exponent - 150); Q16: +16 */
    } else {
        shift = -149 + 16; /* subnormal */
    }
    if (bits >> 31) mantissa = -mantissa;
    if (shift >= 0) {
        /* a normal mantissa is at least 2^23: from shift 8 on the value is beyond int32_t,
         * and from 32 on its product would not fit an int64_t (the reference saturates) */
        if (shift >= 32) *out = mantissa > 0 ? INT32_MAX : INT32_MIN;
        else *out = fx_sat(mantissa * (INT64_C(1) << shift));
    } else if (shift < -40) { /* |value| < 2^-17: rounds to 0 */
        *out = 0;
    } else {
        *out = (int32_t)fx_asr64(mantissa + (INT64_C(1) << (-shift - 1)), -shift);
    }
    return true;
}
