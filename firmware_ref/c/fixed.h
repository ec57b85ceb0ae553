/*
 * fixed.h - the fixed-point core of the corequad ESP32 firmware (portable C99).
 *
 * The Python reference firmware_ref/fixed.py computes bit for bit the same results;
 * tests/firmware/test_fixed.py and test_c_twin.py compile this file and check it. The Q
 * formats, the rounding and saturation rules and the error bounds of the trigonometry are
 * documented there.
 *
 *   Q16  int32_t, 16 fractional bits: metres, m/s, radians, gains (range +-32768)
 *   Q28  int32_t, 28 fractional bits: trigonometry internals
 *   Q32  int64_t, 32 fractional bits: angle range reduction
 *
 * Multiplication rounds half up; division truncates toward zero; every result
 * saturates to the int32_t range. Right shifts are arithmetic (floor) on every
 * compiler, not only on those whose >> of a negative value happens to be.
 *
 * fx_shr(a, n) = floor(a / 2^n) and fx_shl(a, n) = sat(a * 2^n) for every int n: a
 * negative count shifts the other way, a count beyond 31 gives the result of 31 (the
 * exact value for an int32_t a). The count is checked, never handed to C's shift
 * operators out of range, so no count is undefined behaviour.
 * fx_wrap_pi returns [-FX_PI, FX_PI): the one residue that would give +FX_PI gives -FX_PI.
 *
 * Everything but fx_from_float and fx_to_float (set-up and display only) is integer
 * code; define FX_NO_FLOAT to leave those two out (a build without a float unit or
 * without <math.h>, e.g. -ffreestanding).
 */
#ifndef COREQUAD_FIXED_H
#define COREQUAD_FIXED_H

#include <stdint.h>

#define FX_FRAC 16
#define FX_ONE ((int32_t)1 << FX_FRAC)
#define FX_HALF ((int32_t)1 << (FX_FRAC - 1))
#define FX_PI ((int32_t)205887)
#define FX_TWO_PI ((int32_t)411775)

/* floor(x / 2^n), 0 <= n <= 63, without the implementation-defined >> of a negative
 * value: for x < 0, ~x = -x - 1 is non-negative. */
static inline int64_t fx_asr64(int64_t x, int n) { return x >= 0 ? x >> n : ~(~x >> n); }

/* A product or sum with 16 extra fractional bits back to its format, rounded half up:
 * (x + 2^15) >> 16, the rounding rule of fx_mul (Q16 x Q32 -> Q32, Q32 -> Q16). */
static inline int64_t fx_round16(int64_t x) { return fx_asr64(x + 32768, 16); }

int32_t fx_sat(int64_t x);
int32_t fx_add(int32_t a, int32_t b);
int32_t fx_sub(int32_t a, int32_t b);
int32_t fx_mul(int32_t a, int32_t b);
int32_t fx_div(int32_t a, int32_t b);
int32_t fx_muldiv(int32_t a, int32_t b, int32_t c);
int32_t fx_shr(int32_t a, int n);
int32_t fx_shl(int32_t a, int n);
int32_t fx_from_int(int32_t n);
#ifndef FX_NO_FLOAT
int32_t fx_from_float(double x);
double fx_to_float(int32_t a);
#endif
int64_t fx_isqrt(int64_t n);
uint64_t fx_isqrt_u64(uint64_t n); /* floor(sqrt(n)) over the whole uint64_t range */
int32_t fx_sqrt(int32_t a);
int32_t fx_sin(int32_t a);
int32_t fx_cos(int32_t a);
void fx_sincos(int32_t a, int32_t *s, int32_t *c); /* the bits of fx_sin and fx_cos */
int32_t fx_atan2(int32_t y, int32_t x);
int32_t fx_atan2_64(int64_t y, int64_t x); /* fx_atan2 of equally scaled |y|, |x| < 2^39 */
int32_t fx_asin(int32_t a);
int32_t fx_wrap_pi(int32_t a);

#endif /* COREQUAD_FIXED_H */
