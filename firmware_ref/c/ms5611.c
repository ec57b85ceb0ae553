/* ms5611.c - see ms5611.h and firmware_ref/drivers/ms5611.py. */
#include "ms5611.h"

#include "fixed.h"
#include "ms5611_table.h"

#define ASR fx_asr64 /* floor(x / 2^n), the reference's >> */

#define SEG_SHIFT (CQ_MS5611_TABLE_SHIFT + 8) /* one table step in Pa * 256 */
#define SEG_ROUND (INT64_C(1) << (SEG_SHIFT - 1))
#define FIRST_Q8 ((int64_t)CQ_MS5611_TABLE_FIRST_PA * 256)

uint8_t cq_ms5611_crc4(const uint16_t words[8]) {
    uint32_t rem = 0;
    int i, bit;
    for (i = 0; i < 16; i++) {
        uint32_t word = i < 14 ? words[i >> 1] : (uint32_t)(words[7] & 0xFF00u);
        rem ^= (i & 1) == 0 ? word >> 8 : word & 0xFFu;
        for (bit = 0; bit < 8; bit++) {
            rem = (rem & 0x8000u) ? (rem << 1) ^ 0x3000u : rem << 1;
            rem &= 0xFFFFu;
        }
    }
    return (uint8_t)((rem >> 12) & 0xFu);
}

bool cq_ms5611_prom_valid(const uint16_t words[8]) {
    bool zeros = true, ones = true;
    int i;
    for (i = 0; i < 8; i++) {
        zeros = zeros && words[i] == 0;
        ones = ones && words[i] == 0xFFFFu;
    }
    if (zeros || ones) return false;
    return cq_ms5611_crc4(words) == (words[7] & 0xFu);
}

void cq_ms5611_compensation_terms(const uint16_t prom[8], uint32_t d1, uint32_t d2,
                                  cq_ms5611_comp_t *out) {
    int64_t c1 = prom[1], c2 = prom[2], c3 = prom[3], c4 = prom[4], c5 = prom[5], c6 = prom[6];
    int64_t raw1 = d1 & 0xFFFFFFu, raw2 = d2 & 0xFFFFFFu;
    int64_t dt = raw2 - c5 * 256;
    int64_t temp = 2000 + ASR(dt * c6, 23);
    int64_t off = c2 * 65536 + ASR(c4 * dt, 7);
    int64_t sens = c1 * 32768 + ASR(c3 * dt, 8);
    int64_t t2 = 0, off2 = 0, sens2 = 0;
    if (temp < 2000) {
        int64_t cold = (temp - 2000) * (temp - 2000);
        t2 = ASR(dt * dt, 31);
        off2 = ASR(5 * cold, 1);
        sens2 = ASR(5 * cold, 2);
        if (temp < -1500) {
            int64_t very_cold = (temp + 1500) * (temp + 1500);
            off2 += 7 * very_cold;
            sens2 += ASR(11 * very_cold, 1);
        }
        temp -= t2;
        off -= off2;
        sens -= sens2;
    }
    out->dt = dt;
    out->temp = temp;
    out->off = off;
    out->sens = sens;
    out->t2 = t2;
    out->off2 = off2;
    out->sens2 = sens2;
    out->p = ASR(ASR(raw1 * sens, 21) - off, 15);
}

void cq_ms5611_compensate(const uint16_t prom[8], uint32_t d1, uint32_t d2, int32_t *pressure_pa,
                          int32_t *temp_centi_c) {
    cq_ms5611_comp_t c;
    cq_ms5611_compensation_terms(prom, d1, d2, &c);
    *pressure_pa = (int32_t)c.p; /* |P| < 2^25, |TEMP| < 2^18 (ms5611.h) */
    *temp_centi_c = (int32_t)c.temp;
}

int64_t cq_ms5611_isa_height_q16(int64_t pressure_pa_q8) {
    int64_t u = pressure_pa_q8 - FIRST_Q8, i = ASR(u, SEG_SHIFT), h0;
    if (i < 0) i = 0;
    else if (i > CQ_MS5611_TABLE_LEN - 2) i = CQ_MS5611_TABLE_LEN - 2;
    h0 = cq_ms5611_isa_height[i];
    return h0 + ASR((cq_ms5611_isa_height[i + 1] - h0) * (u - i * (INT64_C(1) << SEG_SHIFT)) +
                        SEG_ROUND,
                    SEG_SHIFT);
}

int cq_ms5611_altitude_init(cq_ms5611_altitude_t *a, int32_t ground_pa_q8) {
    if (ground_pa_q8 < CQ_MS5611_PRESSURE_MIN_PA * 256 ||
        ground_pa_q8 > CQ_MS5611_PRESSURE_MAX_PA * 256)
        return -1;
    a->ground_pa_q8 = ground_pa_q8;
    a->h0 = cq_ms5611_isa_height_q16(ground_pa_q8);
    return 0;
}

int32_t cq_ms5611_altitude_height_q16(const cq_ms5611_altitude_t *a, int32_t pressure_pa) {
    return fx_sat(cq_ms5611_isa_height_q16((int64_t)pressure_pa * 256) - a->h0);
}

int cq_ms5611_pressure_to_altitude(int32_t pressure_pa, int32_t ground_pa_q8, int32_t *out) {
    cq_ms5611_altitude_t a;
    if (cq_ms5611_altitude_init(&a, ground_pa_q8) != 0) return -1;
    *out = cq_ms5611_altitude_height_q16(&a, pressure_pa);
    return 0;
}
