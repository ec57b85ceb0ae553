/* control.c - see control.h and firmware_ref/control.py. */
#include "control.h"

#include "fixed.h"

void cq_pid_init(cq_pid_t *pid, const cq_pid_config_t *cfg) {
    pid->cfg = *cfg;
    cq_pid_reset(pid);
}

void cq_pid_reset(cq_pid_t *pid) {
    pid->integ = 0;
    pid->d = 0;
    pid->prev = 0;
    pid->has_prev = false;
}

int32_t cq_pid_update(cq_pid_t *pid, int64_t setpoint, int64_t measurement, bool has_rate,
                      int64_t rate, int64_t setpoint_rate) {
    const cq_pid_config_t *c = &pid->cfg;
    int64_t e = setpoint - measurement;
    int64_t p = fx_round16(c->kp * e);
    int64_t d, step, integ, u, lim = c->integ_limit, out_limit = c->out_limit;
    if (!has_rate && c->kd_dt == 0 && pid->d == 0) {
        /* no derivative gain: the filtered D term stays 0 (the general path gives 0 too) */
        d = 0;
    } else {
        int64_t d_raw;
        if (has_rate)
            d_raw = fx_round16(c->kd * (setpoint_rate - rate));
        else if (!pid->has_prev)
            d_raw = 0;
        else
            d_raw = fx_round16(c->kd_dt * (pid->prev - measurement));
        d = pid->d;
        d += fx_round16(c->d_alpha * (d_raw - d));
        pid->d = fx_sat(d);
        d = pid->d;
    }
    pid->prev = measurement;
    pid->has_prev = true;
    step = fx_round16(c->ki_dt * e);
    integ = pid->integ + step;
    integ = integ > lim ? lim : integ < -lim ? -lim : integ;
    u = p + fx_round16(integ) + d;
    if ((u > out_limit && step > 0) || (u < -out_limit && step < 0))
        u = p + fx_round16(pid->integ) + d; /* hold the integrator */
    else
        pid->integ = integ;
    return (int32_t)(u > out_limit ? out_limit : u < -out_limit ? -out_limit : u);
}

void cq_altitude_ctl_init(cq_altitude_ctl_t *c, const cq_altitude_ctl_config_t *cfg) {
    cq_pid_init(&c->pid, &cfg->pid);
    c->hover = cfg->hover;
    c->throttle_min = cfg->throttle_min;
    c->throttle_max = cfg->throttle_max;
}

void cq_altitude_ctl_reset(cq_altitude_ctl_t *c) { cq_pid_reset(&c->pid); }

int32_t cq_altitude_ctl_update(cq_altitude_ctl_t *c, int32_t z_sp, int32_t z, bool has_vz,
                               int32_t vz, int32_t vz_sp) {
    /* the PID sees (-z) as the measurement: its error is z - z_sp, positive when too low */
    int32_t correction = cq_pid_update(&c->pid, -(int64_t)z_sp, -(int64_t)z, has_vz,
                                       -(int64_t)vz, -(int64_t)vz_sp);
    int64_t t = (int64_t)c->hover + correction;
    if (t < c->throttle_min) return c->throttle_min;
    return t < c->throttle_max ? (int32_t)t : c->throttle_max;
}

void cq_position_ctl_init(cq_position_ctl_t *c, const cq_position_ctl_config_t *cfg) {
    cq_pid_init(&c->x, &cfg->x);
    cq_pid_init(&c->y, &cfg->y);
    c->tilt_max = cfg->tilt_max;
}

void cq_position_ctl_reset(cq_position_ctl_t *c) {
    cq_pid_reset(&c->x);
    cq_pid_reset(&c->y);
}

void cq_position_ctl_update(cq_position_ctl_t *c, int32_t n_sp, int32_t e_sp, int32_t n,
                            int32_t e, int32_t yaw, bool has_vel, int32_t vn, int32_t ve,
                            int32_t vn_sp, int32_t ve_sp, int32_t out[2]) {
    int32_t s32, c32;
    int64_t s, co, fwd_sp, right_sp, fwd, right, v_fwd = 0, v_right = 0, v_fwd_sp, v_right_sp;
    fx_sincos(yaw, &s32, &c32);
    s = s32;
    co = c32;
    /* heading frame: x forward = R(yaw)^T (N, E), int64 sums of Q16 products */
    fwd_sp = fx_round16(co * n_sp + s * e_sp);
    right_sp = fx_round16(co * e_sp - s * n_sp);
    fwd = fx_round16(co * n + s * e);
    right = fx_round16(co * e - s * n);
    if (has_vel) {
        v_fwd = fx_round16(co * vn + s * ve);
        v_right = fx_round16(co * ve - s * vn);
    }
    v_fwd_sp = fx_round16(co * vn_sp + s * ve_sp);
    v_right_sp = fx_round16(co * ve_sp - s * vn_sp);
    out[1] = -cq_pid_update(&c->x, fwd_sp, fwd, has_vel, v_fwd, v_fwd_sp);       /* pitch */
    out[0] = cq_pid_update(&c->y, right_sp, right, has_vel, v_right, v_right_sp); /* roll */
}

void cq_axes_ctl_init(cq_axes_ctl_t *c, const cq_axes_ctl_config_t *cfg) {
    cq_pid_init(&c->roll, &cfg->roll);
    cq_pid_init(&c->pitch, &cfg->pitch);
    cq_pid_init(&c->yaw, &cfg->yaw);
}

void cq_axes_ctl_reset(cq_axes_ctl_t *c) {
    cq_pid_reset(&c->roll);
    cq_pid_reset(&c->pitch);
    cq_pid_reset(&c->yaw);
}

void cq_attitude_ctl_update(cq_axes_ctl_t *c, int32_t roll_sp, int32_t pitch_sp, int32_t yaw_sp,
                            int32_t roll, int32_t pitch, int32_t yaw, int32_t out[3]) {
    /* the yaw loop sees the wrapped error: setpoint = error, measurement = 0 */
    int32_t yaw_err = fx_wrap_pi(fx_sub(yaw_sp, yaw));
    out[0] = cq_pid_update(&c->roll, roll_sp, roll, false, 0, 0);
    out[1] = cq_pid_update(&c->pitch, pitch_sp, pitch, false, 0, 0);
    out[2] = cq_pid_update(&c->yaw, yaw_err, 0, false, 0, 0);
}

void cq_rate_ctl_update(cq_axes_ctl_t *c, int32_t p_sp, int32_t q_sp, int32_t r_sp, int32_t p,
                        int32_t q, int32_t r, int32_t out[3]) {
    out[0] = cq_pid_update(&c->roll, p_sp, p, false, 0, 0);
    out[1] = cq_pid_update(&c->pitch, q_sp, q, false, 0, 0);
    out[2] = cq_pid_update(&c->yaw, r_sp, r, false, 0, 0);
}
