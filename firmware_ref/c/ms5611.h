/*
 * ms5611.h - the MS5611 barometer's integer arithmetic (portable C99), the C twin of the
 * pure functions of firmware_ref/drivers/ms5611.py, bit for bit: the PROM's AN520 CRC-4
 * and validity, the datasheet's first- and second-order compensation of the raw D1
 * (pressure) and D2 (temperature) conversions, and the pressure altitude from the
 * standard-atmosphere table (ms5611_table.h, generated from the reference's
 * ISA_HEIGHT_TABLE). Not the driver's I2C state machine: the drivers stay Python.
 *
 * Compensation: int64_t intermediates, every division by 2^n of the datasheet a floor
 * (fx_asr64: arithmetic on any compiler, not only where >> of a negative value is). Defined
 * for any PROM words and any uint32_t D1, D2 of which the low 24 bits are taken (the ADC's
 * width; the reference's raw values have no more): then every intermediate fits an int64_t
 * (|D1 * SENS| < 2^61) and TEMP and P fit an int32_t (|TEMP| < 2^18, |P| < 2^25).
 *
 * Altitude: cq_ms5611_isa_height_q16 interpolates the table (the end segments extended
 * beyond it) for any pressure in Pa * 256 within +-2^39 (any int32_t pressure in Pa,
 * shifted), where the product fits; an altitude table is the ground reference's h_ISA,
 * each height one interpolation and a subtraction, saturated to int32_t.
 */
#ifndef COREQUAD_MS5611_H
#define COREQUAD_MS5611_H

#include <stdbool.h>
#include <stdint.h>

/* the datasheet's operating range (a ground reference outside it is refused) */
#define CQ_MS5611_PRESSURE_MIN_PA 1000
#define CQ_MS5611_PRESSURE_MAX_PA 120000
#define CQ_MS5611_TEMP_MIN (-4000) /* 0.01 degC */
#define CQ_MS5611_TEMP_MAX 8500

/* the AN520 CRC-4 of the 8 PROM words (word 7's low byte, which holds it, taken as 0) */
uint8_t cq_ms5611_crc4(const uint16_t words[8]);
/* the CRC matches words[7] & 0xF and the PROM is not blank (all 0x0000 or all 0xFFFF) */
bool cq_ms5611_prom_valid(const uint16_t words[8]);

/* The datasheet's intermediate values (Compensation): temp, off and sens after the
 * second-order terms t2, off2, sens2 are subtracted. */
typedef struct {
    int64_t dt;
    int64_t temp; /* 0.01 degC */
    int64_t off, sens, t2, off2, sens2;
    int64_t p; /* Pa */
} cq_ms5611_comp_t;

/* first- and second-order compensation with C1..C6 = prom[1..6] */
void cq_ms5611_compensation_terms(const uint16_t prom[8], uint32_t d1, uint32_t d2,
                                  cq_ms5611_comp_t *out);
/* pressure (Pa) and temperature (0.01 degC) */
void cq_ms5611_compensate(const uint16_t prom[8], uint32_t d1, uint32_t d2, int32_t *pressure_pa,
                          int32_t *temp_centi_c);

/* h_ISA (Q16 m) of a pressure in Pa * 256, |pressure_pa_q8| <= 2^39 */
int64_t cq_ms5611_isa_height_q16(int64_t pressure_pa_q8);

/* AltitudeTable: heights above a ground reference */
typedef struct {
    int32_t ground_pa_q8; /* Pa * 256 */
    int64_t h0;           /* its h_ISA, Q16 m */
} cq_ms5611_altitude_t;

/* 0, or -1 (nothing changed) for a ground outside the operating range, where the
 * reference raises ValueError */
int cq_ms5611_altitude_init(cq_ms5611_altitude_t *a, int32_t ground_pa_q8);
/* height (Q16 m, up positive) of a pressure in Pa above the ground reference */
int32_t cq_ms5611_altitude_height_q16(const cq_ms5611_altitude_t *a, int32_t pressure_pa);
/* pressure_to_altitude: 0 and *out, or -1 for a ground out of range */
int cq_ms5611_pressure_to_altitude(int32_t pressure_pa, int32_t ground_pa_q8, int32_t *out);

#endif /* COREQUAD_MS5611_H */
