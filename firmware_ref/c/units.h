/*
 * units.h - the integer unit conversions of the flight computer (portable C99), the C twin
 * of firmware_ref/units.py, bit for bit: what the radio and the GNSS carry (mm, mm/s,
 * centidegrees) and what a MAVLink float field carries (its IEEE 754 single-precision bits)
 * into the Q16 SI values the flight logic computes with.
 *
 * Each is defined for every input of its type and equals the Python reference there: the
 * millimetres and centidegrees as int64_t (a difference of two int32_t heights fits), the
 * float as its 32 bits. Integer code only: the float is taken apart, never computed with.
 * No state, no configuration.
 */
#ifndef COREQUAD_UNITS_H
#define COREQUAD_UNITS_H

#include <stdbool.h>
#include <stdint.h>

/* mm (or mm/s) -> Q16 m: mm * 8192 / 125, truncated toward zero, saturated */
int32_t cq_mm_to_q16(int64_t mm);
/* centidegrees -> Q16 rad: cdeg * FX_PI / 18000, truncated toward zero, saturated */
int32_t cq_cdeg_to_q16(int64_t cdeg);
/* an IEEE 754 single's bits -> Q16 (*out), rounded half up and saturated as fx_from_float
 * rounds; false (and *out untouched) for NaN and +-inf, the reference's None */
bool cq_float32_bits_to_q16(uint32_t bits, int32_t *out);

#endif /* COREQUAD_UNITS_H */
