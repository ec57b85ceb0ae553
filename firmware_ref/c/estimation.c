/* estimation.c - see estimation.h and firmware_ref/estimation.py. */
#include "estimation.h"

#include "fixed.h"

/* Q16 x Q32 -> Q32 and Q32 -> Q16, rounded half up: (x * c + 2^15) >> 16 */
#define RND16 fx_round16

/* x << 16 of the reference, for any sign (a left shift of a negative value is undefined) */
static int64_t q32(int64_t x) { return x * 65536; }

static int64_t wrap_pi32(int64_t y) { /* the reference's while loops */
    while (y > CQ_PI32) y -= CQ_TWO_PI32;
    while (y < -CQ_PI32) y += CQ_TWO_PI32;
    return y;
}

static int64_t hold(int64_t x, int64_t lo, int64_t hi) { return x > hi ? hi : x < lo ? lo : x; }

static int64_t gain(int64_t k32, int32_t n) { /* k * n updates, at most 1.0 (Q32) */
    int64_t g = k32 * n;
    return g < CQ_COEF_MAX ? g : CQ_COEF_MAX;
}

/* -- shared kinematics ------------------------------------------------------------------ */

void cq_tilt(int32_t roll, int32_t pitch, int32_t tilt[4]) {
    fx_sincos(roll, &tilt[0], &tilt[1]);
    fx_sincos(pitch, &tilt[2], &tilt[3]);
}

void cq_accel_ned_tilt(const int32_t tilt[4], int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                       int32_t gravity, int32_t out[3]) {
    int64_t sr = tilt[0], cr = tilt[1], sp = tilt[2], cp = tilt[3], y1, z1, x2, z2;
    int32_t sy32, cy32;
    int64_t sy, cy;
    fx_sincos(yaw, &sy32, &cy32);
    sy = sy32;
    cy = cy32;
    /* R = Z(yaw) Y(pitch) X(roll), applied right to left */
    y1 = RND16(cr * fy) - RND16(sr * fz);
    z1 = RND16(sr * fy) + RND16(cr * fz);
    x2 = RND16(cp * fx_) + RND16(sp * z1);
    z2 = RND16(cp * z1) - RND16(sp * fx_);
    out[0] = fx_sat(RND16(cy * x2) - RND16(sy * y1));
    out[1] = fx_sat(RND16(sy * x2) + RND16(cy * y1));
    out[2] = fx_sat(z2 + gravity);
}

void cq_accel_ned(int32_t roll, int32_t pitch, int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                  int32_t gravity, int32_t out[3]) {
    int32_t tilt[4];
    cq_tilt(roll, pitch, tilt);
    cq_accel_ned_tilt(tilt, yaw, fx_, fy, fz, gravity, out);
}

int32_t cq_mag_heading_tilt(int32_t mx, int32_t my, int32_t mz, const int32_t tilt[4],
                            int32_t declination) {
    int64_t sr = tilt[0], cr = tilt[1], sp = tilt[2], cp = tilt[3], xh, yh, h;
    xh = RND16(mx * cp) + RND16((RND16(my * sr) + RND16(mz * cr)) * sp);
    yh = RND16(my * cr) - RND16(mz * sr);
    h = (int64_t)fx_atan2_64(-yh, xh) + declination;
    if (h > FX_PI)
        h -= FX_TWO_PI;
    else if (h < -FX_PI)
        h += FX_TWO_PI;
    return fx_sat(h);
}

int32_t cq_mag_heading(int32_t mx, int32_t my, int32_t mz, int32_t roll, int32_t pitch,
                       int32_t declination) {
    int32_t tilt[4];
    cq_tilt(roll, pitch, tilt);
    return cq_mag_heading_tilt(mx, my, mz, tilt, declination);
}

/* -- complementary attitude ---------------------------------------------------------------- */

void cq_comp_attitude_init(cq_comp_attitude_t *a, const cq_comp_attitude_config_t *cfg) {
    a->cfg = *cfg;
    cq_comp_attitude_reset(a, 0, 0);
}

void cq_comp_attitude_reset(cq_comp_attitude_t *a, int32_t roll, int32_t pitch) {
    a->roll32 = q32(roll);
    a->pitch32 = q32(pitch);
    a->roll = roll;
    a->pitch = pitch;
    cq_tilt(roll, pitch, a->tilt);
    a->yaw_rate = 0;
}

void cq_comp_attitude_update(cq_comp_attitude_t *a, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az) {
    int64_t dt32 = a->cfg.dt32, k32 = a->cfg.k32, roll_rate, pitch_rate, r32, p32, e;
    uint64_t f2;
    if (a->cfg.small) {
        roll_rate = p;
        pitch_rate = q;
        a->yaw_rate = r;
    } else {
        /* the Euler-rate kinematics at the previous estimate; cp > 0, so the quotients
         * truncate toward zero as C's / does */
        int64_t sr = a->tilt[0], cr = a->tilt[1], sp = a->tilt[2], cp = a->tilt[3], t;
        if (cp < CQ_COS_MIN) cp = CQ_COS_MIN;
        t = RND16(q * sr) + RND16(r * cr);
        roll_rate = fx_sat(p + t * sp / cp);
        pitch_rate = RND16(q * cr) - RND16(r * sr);
        a->yaw_rate = fx_sat(q32(t) / cp);
    }
    r32 = wrap_pi32(a->roll32 + RND16(roll_rate * dt32));
    p32 = hold(a->pitch32 + RND16(pitch_rate * dt32), -CQ_HALF_PI32, CQ_HALF_PI32);

    e = (int64_t)fx_atan2_64(-(int64_t)ay, -(int64_t)az) - RND16(r32);
    if (e > FX_PI)
        e -= FX_TWO_PI;
    else if (e < -FX_PI)
        e += FX_TWO_PI;
    r32 += RND16(e * k32);
    if (r32 > CQ_PI32)
        r32 -= CQ_TWO_PI32;
    else if (r32 < -CQ_PI32)
        r32 += CQ_TWO_PI32;
    /* ay^2 + az^2 reaches 2^63 only at ay = az = INT32_MIN: unsigned, it always fits */
    f2 = (uint64_t)((int64_t)ay * ay) + (uint64_t)((int64_t)az * az);
    e = (int64_t)fx_atan2_64(ax, (int64_t)fx_isqrt_u64(f2)) - RND16(p32);
    p32 += RND16(e * k32);

    a->roll32 = r32;
    a->pitch32 = p32;
    a->roll = (int32_t)RND16(r32);
    a->pitch = (int32_t)RND16(p32);
    cq_tilt(a->roll, a->pitch, a->tilt);
}

/* -- heading ----------------------------------------------------------------------------- */

void cq_heading_init(cq_heading_t *h, const cq_heading_config_t *cfg) {
    h->cfg = *cfg;
    cq_heading_reset(h, false, 0);
}

void cq_heading_reset(cq_heading_t *h, bool has_yaw, int32_t yaw) {
    h->initialised = has_yaw;
    h->yaw = has_yaw ? yaw : 0;
    h->yaw32 = q32(h->yaw);
}

int32_t cq_heading_update(cq_heading_t *h, int32_t yaw_rate, int32_t roll, int32_t pitch,
                          const int32_t *mag, const int32_t *tilt) {
    int64_t y = wrap_pi32(h->yaw32 + RND16(yaw_rate * h->cfg.dt32));
    if (mag != 0) {
        int32_t own[4], heading;
        if (tilt == 0) {
            cq_tilt(roll, pitch, own);
            tilt = own;
        }
        heading = cq_mag_heading_tilt(mag[0], mag[1], mag[2], tilt, h->cfg.decl);
        if (h->initialised) {
            int64_t e = heading - RND16(y);
            if (e > FX_PI)
                e -= FX_TWO_PI;
            else if (e < -FX_PI)
                e += FX_TWO_PI;
            y += RND16(e * h->cfg.k32);
            if (y > CQ_PI32)
                y -= CQ_TWO_PI32;
            else if (y < -CQ_PI32)
                y += CQ_TWO_PI32;
        } else {
            y = q32(heading);
            h->initialised = true;
        }
    }
    h->yaw32 = y;
    h->yaw = (int32_t)RND16(y);
    return h->yaw;
}

/* -- ComplementaryAHRS ----------------------------------------------------------------------- */

void cq_comp_ahrs_init(cq_comp_ahrs_t *s, const cq_comp_ahrs_config_t *cfg) {
    cq_comp_attitude_init(&s->attitude, &cfg->attitude);
    cq_heading_init(&s->heading, &cfg->heading);
    s->roll = s->pitch = s->yaw = 0;
}

void cq_comp_ahrs_update(cq_comp_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                         int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]) {
    cq_comp_attitude_t *att = &s->attitude;
    cq_comp_attitude_update(att, p, q, r, ax, ay, az);
    s->yaw = cq_heading_update(&s->heading, att->yaw_rate, att->roll, att->pitch, mag, att->tilt);
    s->roll = att->roll;
    s->pitch = att->pitch;
    out[0] = s->roll;
    out[1] = s->pitch;
    out[2] = s->yaw;
}

/* -- altitude ---------------------------------------------------------------------------- */

void cq_altitude_filter_init(cq_altitude_filter_t *f, const cq_altitude_filter_config_t *cfg) {
    f->cfg = *cfg;
    cq_altitude_filter_reset(f);
}

void cq_altitude_filter_reset(cq_altitude_filter_t *f) {
    f->z32 = f->v32 = 0;
    f->steps = 0;
    f->z = f->vz = 0;
    f->initialised = false;
}

void cq_altitude_filter_stop(cq_altitude_filter_t *f) {
    f->v32 = 0;
    f->vz = 0;
}

void cq_altitude_filter_update(cq_altitude_filter_t *f, int32_t acc_down, bool has_baro,
                               int32_t z_baro, bool boost) {
    int64_t dt32 = f->cfg.dt32, v = f->v32;
    int64_t v_new = v + RND16(acc_down * dt32);
    int64_t z = f->z32 + RND16(fx_asr64(v + v_new + 65536, 17) * dt32); /* trapezoid */
    int32_t n = f->steps;
    if (n < f->cfg.max_steps) n++;
    if (has_baro) {
        if (f->initialised) {
            int64_t e = fx_sat(RND16(q32(z_baro) - z));
            int64_t kp = boost ? f->cfg.boost32[0] : f->cfg.kp32;
            int64_t kv = boost ? f->cfg.boost32[1] : f->cfg.kv32;
            z += RND16(e * gain(kp, n));
            v_new += RND16(e * gain(kv, n));
        } else {
            z = q32(z_baro);
            v_new = 0;
            f->initialised = true;
        }
        n = 0;
    }
    z = hold(z, CQ_STATE_MIN, CQ_STATE_MAX);
    v_new = hold(v_new, CQ_STATE_MIN, CQ_STATE_MAX);
    f->steps = n;
    f->z32 = z;
    f->v32 = v_new;
    f->z = fx_sat(RND16(z)); /* a state at CQ_STATE_MAX rounds up to 2^31 */
    f->vz = fx_sat(RND16(v_new));
}

/* -- horizontal position ----------------------------------------------------------------- */

int cq_position_axis_init(cq_position_axis_t *a, const cq_position_axis_config_t *cfg) {
    if (cfg->delay < 0 || cfg->delay >= CQ_POS_HISTORY_MAX) return -1;
    a->cfg = *cfg;
    cq_position_axis_reset(a);
    return 0;
}

void cq_position_axis_reset(cq_position_axis_t *a) {
    int32_t i;
    a->p32 = a->v32 = 0;
    a->off_p = a->off_v = 0;
    a->idx = 0;
    a->steps = 0;
    for (i = 0; i <= a->cfg.delay; i++) a->hist_p[i] = a->hist_v[i] = 0;
    a->pos = a->vel = 0;
    a->initialised = false;
}

static void rebase(cq_position_axis_t *a) { /* fold the offsets into the history */
    int32_t i;
    for (i = 0; i <= a->cfg.delay; i++) {
        a->hist_p[i] += a->off_p;
        a->hist_v[i] += a->off_v;
    }
    a->off_p = a->off_v = 0;
}

void cq_position_axis_update(cq_position_axis_t *a, int32_t acc, bool has_pos, int32_t pos,
                             bool has_vel, int32_t vel, bool reset_vel) {
    int64_t dt32 = a->cfg.dt32, v = a->v32;
    int64_t v_new = v + RND16(acc * dt32);
    int64_t p = a->p32 + RND16(fx_asr64(v + v_new + 65536, 17) * dt32);
    int32_t n = a->steps, i = a->idx, delay = a->cfg.delay;
    if (n < a->cfg.max_steps) n++;
    a->hist_p[i] = p - a->off_p;
    a->hist_v[i] = v_new - a->off_v;
    if (has_pos) {
        if (a->initialised) {
            int32_t j = i - delay;
            int64_t e, dp, dv;
            if (j < 0) j += delay + 1;
            e = fx_sat(RND16(q32(pos) - (a->hist_p[j] + a->off_p)));
            dp = RND16(e * gain(a->cfg.kp32, n));
            dv = RND16(e * gain(a->cfg.kv32, n));
            if (has_vel) {
                int64_t ev = fx_sat(RND16(q32(vel) - (a->hist_v[j] + a->off_v)));
                if (reset_vel)
                    dv = q32(ev);
                else
                    dv += RND16(ev * gain(a->cfg.kvv32, n));
            }
            p += dp;
            v_new += dv;
            a->off_p += dp;
            a->off_v += dv;
            if (!(-CQ_REBASE_LIMIT < a->off_p && a->off_p < CQ_REBASE_LIMIT) ||
                !(-CQ_REBASE_LIMIT < a->off_v && a->off_v < CQ_REBASE_LIMIT))
                rebase(a);
        } else {
            int32_t k;
            p = q32(pos);
            v_new = has_vel ? q32(vel) : 0;
            for (k = 0; k <= delay; k++) {
                a->hist_p[k] = p;
                a->hist_v[k] = v_new;
            }
            a->off_p = a->off_v = 0;
            a->initialised = true;
        }
        n = 0;
    }
    p = hold(p, CQ_STATE_MIN, CQ_STATE_MAX);
    v_new = hold(v_new, CQ_STATE_MIN, CQ_STATE_MAX);
    i++;
    a->idx = i > delay ? 0 : i;
    a->steps = n;
    a->p32 = p;
    a->v32 = v_new;
    a->pos = fx_sat(RND16(p));
    a->vel = fx_sat(RND16(v_new));
}

int cq_horizontal_filter_init(cq_horizontal_filter_t *f, const cq_position_axis_config_t *cfg) {
    if (cq_position_axis_init(&f->north, cfg) != 0) return -1;
    return cq_position_axis_init(&f->east, cfg);
}

void cq_horizontal_filter_update(cq_horizontal_filter_t *f, int32_t acc_n, int32_t acc_e,
                                 const int32_t *fix, const int32_t *vel, bool reset_vel,
                                 int32_t out[4]) {
    bool has_fix = fix != 0, has_vel = has_fix && vel != 0;
    cq_position_axis_update(&f->north, acc_n, has_fix, has_fix ? fix[0] : 0, has_vel,
                            has_vel ? vel[0] : 0, has_vel && reset_vel);
    cq_position_axis_update(&f->east, acc_e, has_fix, has_fix ? fix[1] : 0, has_vel,
                            has_vel ? vel[1] : 0, has_vel && reset_vel);
    out[0] = f->north.pos;
    out[1] = f->east.pos;
    out[2] = f->north.vel;
    out[3] = f->east.vel;
}

/* -- low-pass ---------------------------------------------------------------------------- */

void cq_lowpass_init(cq_lowpass_t *f, const cq_lowpass_config_t *cfg) {
    f->cfg = *cfg;
    cq_lowpass_reset(f);
}

void cq_lowpass_reset(cq_lowpass_t *f) {
    f->y32 = 0;
    f->y = 0;
    f->initialised = false;
}

int32_t cq_lowpass_update(cq_lowpass_t *f, int32_t x) {
    int64_t y;
    if (f->initialised) {
        y = f->y32;
        y += RND16((int64_t)fx_sat(RND16(q32(x) - y)) * f->cfg.k32);
    } else {
        y = q32(x);
        f->initialised = true;
    }
    f->y32 = y;
    f->y = (int32_t)RND16(y);
    return f->y;
}
