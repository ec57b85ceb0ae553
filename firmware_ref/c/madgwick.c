/* madgwick.c - see madgwick.h and Madgwick in firmware_ref/estimation.py (equation numbers
 * of Madgwick's 2010 report, as there). */
#include "madgwick.h"

#include <float.h>
#include <math.h>

#include "fixed.h"

#if !defined(FLT_EVAL_METHOD) || FLT_EVAL_METHOD != 0
#error "madgwick.c needs float evaluated in float (FLT_EVAL_METHOD 0; x86-32: -msse2 -mfpmath=sse)"
#endif

/* the reference's np.float32 constants, as their exact bits */
#define F_PI 0x1.921fb6p+1f     /* float32(pi) */
#define F_TWO_PI 0x1.921fb6p+2f /* float32(2 pi) */
#define F_PI_2 0x1.921fb6p+0f
#define F_PI_4 0x1.921fb6p-1f
#define F_TAN_PI_8 0x1.a8279ap-2f
#define F_Q16 0x1p-16f
#define ATAN_C0 -0x1.5553d2p-2f
#define ATAN_C1 0x1.990630p-3f
#define ATAN_C2 -0x1.1b201ep-3f
#define ATAN_C3 0x1.43b17ep-4f

float cq_atan2f(float y, float x) {
    float ax = fabsf(x), ay = fabsf(y), z, a, z2, r;
    if (ax >= ay) {
        if (ax == 0.0f) return 0.0f;
        z = ay / ax;
    } else {
        z = ax / ay;
    }
    if (z > F_TAN_PI_8) { /* atan z = pi/4 + atan((z - 1)/(z + 1)) */
        a = F_PI_4;
        z = (z - 1.0f) / (z + 1.0f);
    } else {
        a = 0.0f;
    }
    z2 = z * z;
    r = a + (z + z * z2 * (((ATAN_C3 * z2 + ATAN_C2) * z2 + ATAN_C1) * z2 + ATAN_C0));
    if (ax < ay) r = F_PI_2 - r;
    if (x < 0.0f) r = F_PI - r;
    return y < 0.0f ? -r : r;
}

float cq_asinf(float s) { return cq_atan2f(s, sqrtf((1.0f - s) * (1.0f + s))); }

void cq_madgwick_init(cq_madgwick_t *m, float beta, float dt) {
    m->beta = beta;
    m->dt = dt;
    cq_madgwick_reset(m);
}

void cq_madgwick_reset(cq_madgwick_t *m) {
    m->q0 = 1.0f;
    m->q1 = m->q2 = m->q3 = 0.0f;
}

static void step(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay, float az,
                 const float *mag) {
    float w = m->q0, x = m->q1, y = m->q2, z = m->q3;
    /* eq. 11: the quaternion rate from the gyro */
    float dw = 0.5f * (-x * gx - y * gy - z * gz);
    float dx = 0.5f * (w * gx + y * gz - z * gy);
    float dy = 0.5f * (w * gy - x * gz + z * gx);
    float dz = 0.5f * (w * gz + x * gy - y * gx);
    float n2 = ax * ax + ay * ay + az * az, inv, dt;
    if (n2 > 0.0f) {
        float sx, sy, sz, f1, f2, f3, g0, g1, g2, g3, gn2;
        inv = -1.0f / sqrtf(n2); /* gravity direction = -(specific force) */
        sx = ax * inv;
        sy = ay * inv;
        sz = az * inv;
        /* eq. 25: f_g, and eq. 26/34: J_g^T f_g */
        f1 = 2.0f * (x * z - w * y) - sx;
        f2 = 2.0f * (w * x + y * z) - sy;
        f3 = 1.0f - 2.0f * (x * x + y * y) - sz;
        g0 = -2.0f * y * f1 + 2.0f * x * f2;
        g1 = 2.0f * z * f1 + 2.0f * w * f2 - 4.0f * x * f3;
        g2 = -2.0f * w * f1 + 2.0f * z * f2 - 4.0f * y * f3;
        g3 = 2.0f * x * f1 + 2.0f * y * f2;
        if (mag != 0) {
            float mx = mag[0], my = mag[1], mz = mag[2];
            float m2 = mx * mx + my * my + mz * mz;
            if (m2 > 0.0f) {
                float hx, hy, hz, bx, bz, f4, f5, f6, bx2, bz2;
                inv = 1.0f / sqrtf(m2);
                mx = mx * inv;
                my = my * inv;
                mz = mz * inv;
                /* eq. 45-46: the field in NED, folded onto the N-D plane */
                hx = mx * (1.0f - 2.0f * (y * y + z * z)) + 2.0f * my * (x * y - w * z) +
                     2.0f * mz * (x * z + w * y);
                hy = 2.0f * mx * (x * y + w * z) + my * (1.0f - 2.0f * (x * x + z * z)) +
                     2.0f * mz * (y * z - w * x);
                hz = 2.0f * mx * (x * z - w * y) + 2.0f * my * (y * z + w * x) +
                     mz * (1.0f - 2.0f * (x * x + y * y));
                bx = sqrtf(hx * hx + hy * hy);
                bz = hz;
                /* eq. 29: f_b, and eq. 30/34: J_b^T f_b added to the gradient */
                f4 = 2.0f * bx * (0.5f - y * y - z * z) + 2.0f * bz * (x * z - w * y) - mx;
                f5 = 2.0f * bx * (x * y - w * z) + 2.0f * bz * (w * x + y * z) - my;
                f6 = 2.0f * bx * (w * y + x * z) + 2.0f * bz * (0.5f - x * x - y * y) - mz;
                bx2 = 2.0f * bx;
                bz2 = 2.0f * bz;
                g0 = g0 + (-bz2 * y * f4 + (-bx2 * z + bz2 * x) * f5 + bx2 * y * f6);
                g1 = g1 + (bz2 * z * f4 + (bx2 * y + bz2 * w) * f5 +
                           (bx2 * z - 2.0f * bz2 * x) * f6);
                g2 = g2 + ((-2.0f * bx2 * y - bz2 * w) * f4 + (bx2 * x + bz2 * z) * f5 +
                           (bx2 * w - 2.0f * bz2 * y) * f6);
                g3 = g3 + ((-2.0f * bx2 * z + bz2 * x) * f4 + (-bx2 * w + bz2 * y) * f5 +
                           bx2 * x * f6);
            }
        }
        gn2 = g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3;
        if (gn2 > 0.0f) {
            /* eq. 42: remove beta along the normalised gradient */
            float k = m->beta / sqrtf(gn2);
            dw = dw - k * g0;
            dx = dx - k * g1;
            dy = dy - k * g2;
            dz = dz - k * g3;
        }
    }
    /* eq. 43: integrate, then normalise */
    dt = m->dt;
    w = w + dw * dt;
    x = x + dx * dt;
    y = y + dy * dt;
    z = z + dz * dt;
    inv = 1.0f / sqrtf(w * w + x * x + y * y + z * z);
    m->q0 = w * inv;
    m->q1 = x * inv;
    m->q2 = y * inv;
    m->q3 = z * inv;
}

void cq_madgwick_update_imu(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                            float az) {
    step(m, gx, gy, gz, ax, ay, az, 0);
}

void cq_madgwick_update_marg(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                             float az, float mx, float my, float mz) {
    float mag[3];
    mag[0] = mx;
    mag[1] = my;
    mag[2] = mz;
    step(m, gx, gy, gz, ax, ay, az, mag);
}

void cq_madgwick_euler(const cq_madgwick_t *m, float out[3]) {
    float w = m->q0, x = m->q1, y = m->q2, z = m->q3, s;
    out[0] = cq_atan2f(2.0f * (w * x + y * z), 1.0f - 2.0f * (x * x + y * y));
    s = 2.0f * (w * y - x * z);
    if (s > 1.0f)
        s = 1.0f;
    else if (s < -1.0f)
        s = -1.0f;
    out[1] = cq_asinf(s);
    out[2] = cq_atan2f(2.0f * (w * z + x * y), 1.0f - 2.0f * (y * y + z * z));
}

void cq_madgwick_ahrs_init(cq_madgwick_ahrs_t *s, const cq_madgwick_ahrs_config_t *cfg) {
    cq_madgwick_init(&s->filter, cfg->beta, cfg->dt);
    s->decl = cfg->decl;
    s->has_mag = false;
    s->mag[0] = s->mag[1] = s->mag[2] = 0.0f;
    s->roll = s->pitch = s->yaw = 0;
}

void cq_madgwick_ahrs_update(cq_madgwick_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]) {
    float e[3], yaw;
    if (mag != 0) {
        s->mag[0] = (float)mag[0] * F_Q16;
        s->mag[1] = (float)mag[1] * F_Q16;
        s->mag[2] = (float)mag[2] * F_Q16;
        s->has_mag = true;
    }
    step(&s->filter, (float)p * F_Q16, (float)q * F_Q16, (float)r * F_Q16, (float)ax * F_Q16,
         (float)ay * F_Q16, (float)az * F_Q16, s->has_mag ? s->mag : 0);
    cq_madgwick_euler(&s->filter, e);
    yaw = e[2] + s->decl;
    if (yaw > F_PI)
        yaw = yaw - F_TWO_PI;
    else if (yaw < -F_PI)
        yaw = yaw + F_TWO_PI;
    s->roll = fx_from_float((double)e[0]);
    s->pitch = fx_from_float((double)e[1]);
    s->yaw = fx_from_float((double)yaw);
    out[0] = s->roll;
    out[1] = s->pitch;
    out[2] = s->yaw;
}
