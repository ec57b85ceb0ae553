/*
 * madgwick.h - Madgwick's gradient-descent orientation filter (thesis appendix D.2), in
 * float32 by design, and its Q16 interface MadgwickAHRS: the C twin of Madgwick and
 * MadgwickAHRS in firmware_ref/estimation.py, bit for bit.
 *
 * The only floating-point code of the flight logic, as in the reference: every operation
 * is IEEE-754 single precision, in the order written there. Build it with
 * -ffp-contract=off (no fused a*b + c) and with float evaluated in float
 * (FLT_EVAL_METHOD == 0: on 32-bit x86, -msse2 -mfpmath=sse; madgwick.c refuses
 * anything else). sqrtf and the divisions are correctly rounded; the arctangents of the
 * Euler angles are float32 operations written out (cq_atan2f), not the C library's.
 *
 * Set-up: beta and dt are the float32 values the reference holds (np.float32 of the
 * parameters), handed over as they are; the declination of MadgwickAHRS likewise.
 */
#ifndef COREQUAD_MADGWICK_H
#define COREQUAD_MADGWICK_H

#include <stdbool.h>
#include <stdint.h>

typedef struct {
    float beta; /* rad/s */
    float dt;   /* s */
    float q0, q1, q2, q3;
} cq_madgwick_t;

void cq_madgwick_init(cq_madgwick_t *m, float beta, float dt);
void cq_madgwick_reset(cq_madgwick_t *m);
void cq_madgwick_update_imu(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                            float az);
void cq_madgwick_update_marg(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                             float az, float mx, float my, float mz);
/* ZYX Euler angles (roll, pitch, yaw) of q, float32 rad */
void cq_madgwick_euler(const cq_madgwick_t *m, float out[3]);

/* atan2 and asin of the reference (_atan2f, _asinf): error below 3e-7 rad */
float cq_atan2f(float y, float x);
float cq_asinf(float s);

/* MadgwickAHRS: Q16 in, Q16 out; IMU updates until the first field sample, MARG after. */
typedef struct {
    float beta, dt, decl;
} cq_madgwick_ahrs_config_t;

typedef struct {
    cq_madgwick_t filter;
    float decl;
    bool has_mag;
    float mag[3];
    int32_t roll, pitch, yaw; /* Q16 rad */
} cq_madgwick_ahrs_t;

void cq_madgwick_ahrs_init(cq_madgwick_ahrs_t *s, const cq_madgwick_ahrs_config_t *cfg);
/* mag: NULL unless a new field sample came; out = (roll, pitch, yaw) */
void cq_madgwick_ahrs_update(cq_madgwick_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]);

#endif /* COREQUAD_MADGWICK_H */
