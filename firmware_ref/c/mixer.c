/* mixer.c - see mixer.h and firmware_ref/mixer.py. */
#include "mixer.h"

#include "fixed.h"

#define FAST ((int32_t)1 << 28) /* |command| bound of every sum below */

static int32_t min4(int32_t a, int32_t b, int32_t c, int32_t d) {
    int32_t m = a < b ? a : b;
    m = m < c ? m : c;
    return m < d ? m : d;
}

static int32_t max4(int32_t a, int32_t b, int32_t c, int32_t d) {
    int32_t m = a > b ? a : b;
    m = m > c ? m : c;
    return m > d ? m : d;
}

static int64_t mag(int32_t v) { return v < 0 ? -(int64_t)v : v; }

static int32_t clamp01(int32_t m) { return m < 0 ? 0 : m > FX_ONE ? FX_ONE : m; }

static int in_fast(int32_t v) { return -FAST <= v && v <= FAST; }

static int in01(int32_t m) { return 0 <= m && m <= FX_ONE; }

void cq_mix(int32_t throttle, int32_t d_roll, int32_t d_pitch, int32_t d_yaw, int32_t out[4]) {
    int32_t t = throttle < 0 ? 0 : throttle > FX_ONE ? FX_ONE : throttle;
    int32_t rp1, rp2, rp3, rp4, m1, m2, m3, m4, lo, hi;
    if (!(in_fast(d_roll) && in_fast(d_pitch) && in_fast(d_yaw))) {
        /* beyond +-4096: scale down by a power of two, keeping the ratios (mixer.py _fit) */
        int64_t big = mag(d_roll);
        int n;
        big = mag(d_pitch) > big ? mag(d_pitch) : big;
        big = mag(d_yaw) > big ? mag(d_yaw) : big;
        n = big <= 2 * (int64_t)FAST ? 1 : big <= 4 * (int64_t)FAST ? 2 : 3;
        d_roll = fx_shr(d_roll, n);
        d_pitch = fx_shr(d_pitch, n);
        d_yaw = fx_shr(d_yaw, n);
    }
    /* |d_*| <= 2^28 from here: |rp| <= 2^29, motor parts within +-3 * 2^28, spans < 2^31 */
    rp1 = d_roll + d_pitch;
    rp2 = d_pitch - d_roll;
    m1 = t + rp1 + d_yaw;
    m2 = t + rp2 - d_yaw;
    m3 = t - rp1 + d_yaw;
    m4 = t - rp2 - d_yaw;
    if (in01(m1) && in01(m2) && in01(m3) && in01(m4)) {
        out[0] = m1; /* nothing gives way: the common case in flight */
        out[1] = m2;
        out[2] = m3;
        out[3] = m4;
        return;
    }
    rp3 = -rp1;
    rp4 = -rp2;
    lo = min4(rp1 + d_yaw, rp2 - d_yaw, rp3 + d_yaw, rp4 - d_yaw);
    hi = max4(rp1 + d_yaw, rp2 - d_yaw, rp3 + d_yaw, rp4 - d_yaw);
    if (hi - lo > FX_ONE) {
        int32_t s_rp = max4(rp1, rp2, rp3, rp4) - min4(rp1, rp2, rp3, rp4);
        if (s_rp >= FX_ONE) {
            int32_t k = fx_div(FX_ONE, s_rp);
            d_yaw = 0;
            rp1 = fx_mul(rp1, k);
            rp2 = fx_mul(rp2, k);
            rp3 = fx_mul(rp3, k);
            rp4 = fx_mul(rp4, k);
        } else {
            d_yaw = fx_mul(d_yaw, fx_div(FX_ONE - s_rp, (hi - lo) - s_rp));
        }
    }
    m1 = rp1 + d_yaw;
    m2 = rp2 - d_yaw;
    m3 = rp3 + d_yaw;
    m4 = rp4 - d_yaw;
    lo = min4(m1, m2, m3, m4);
    hi = max4(m1, m2, m3, m4);
    if (t + hi > FX_ONE) t = FX_ONE - hi;
    if (t + lo < 0) {
        int32_t k = fx_div(t, -lo);
        m1 = fx_mul(m1, k);
        m2 = fx_mul(m2, k);
        m3 = fx_mul(m3, k);
        m4 = fx_mul(m4, k);
    }
    out[0] = clamp01(fx_add(t, m1));
    out[1] = clamp01(fx_add(t, m2));
    out[2] = clamp01(fx_add(t, m3));
    out[3] = clamp01(fx_add(t, m4));
}
