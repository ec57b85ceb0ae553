/*
 * control.h - the cascaded PID controllers of thesis figure 4.1 (portable C99), the C twin
 * of firmware_ref/control.py: bit for bit the same outputs and states, in the same order of
 * operations and with the same rounding (tests/firmware/test_c_twin.py replays the golden
 * vectors and compares with the Python classes on random inputs).
 *
 * Set-up stays in Python: the config structs hold the integers the Python classes derive
 * from their float parameters at start-up (Q16 gains, Q32 ki*dt and integrator limit, the
 * derivative low-pass coefficient), by the names of the Python attributes; the init
 * functions take them as they are, so no float enters this code. No allocation: every
 * state is a struct the caller owns.
 *
 *   Q16  int32_t  setpoints, measurements, outputs, kp, kd, kd_dt, out_limit, d_alpha
 *   Q32  int64_t  ki_dt (< 2^31), the integrator and its limit
 *
 * The PID forms its terms in int64_t, as the Python reference does; setpoints and
 * measurements are int64_t here because the position loop hands the PID rotated sums,
 * which within the estimators' input domain (|x| <= 2^30, estimation.h) fit an int32_t
 * but are not saturated in the reference.
 */
#ifndef COREQUAD_CONTROL_H
#define COREQUAD_CONTROL_H

#include <stdbool.h>
#include <stdint.h>

typedef struct {
    int32_t kp;          /* Q16 */
    int32_t kd;          /* Q16: on the estimator's rate, when one is given */
    int32_t kd_dt;       /* Q16: kd / dt, on the differenced measurement */
    int64_t ki_dt;       /* Q32: integrator step per unit error */
    int32_t out_limit;   /* Q16: output saturation, +-out_limit */
    int64_t integ_limit; /* Q32: integrator clamp, +-integ_limit */
    int32_t d_alpha;     /* Q16: derivative low-pass coefficient (FX_ONE: unfiltered) */
} cq_pid_config_t;

typedef struct {
    cq_pid_config_t cfg;
    int64_t integ; /* Q32, in output units */
    int32_t d;     /* Q16: the filtered derivative term */
    int64_t prev;  /* the last measurement (valid when has_prev) */
    bool has_prev;
} cq_pid_t;

void cq_pid_init(cq_pid_t *pid, const cq_pid_config_t *cfg);
void cq_pid_reset(cq_pid_t *pid);
/* Pid.update(setpoint, measurement, rate if has_rate else None, setpoint_rate) */
int32_t cq_pid_update(cq_pid_t *pid, int64_t setpoint, int64_t measurement, bool has_rate,
                      int64_t rate, int64_t setpoint_rate);

/* AltitudeController: NED z -> collective throttle (hover feed-forward + PID). */
typedef struct {
    cq_pid_config_t pid;
    int32_t hover, throttle_min, throttle_max; /* Q16 PWM ratios */
} cq_altitude_ctl_config_t;

typedef struct {
    cq_pid_t pid;
    int32_t hover, throttle_min, throttle_max;
} cq_altitude_ctl_t;

void cq_altitude_ctl_init(cq_altitude_ctl_t *c, const cq_altitude_ctl_config_t *cfg);
void cq_altitude_ctl_reset(cq_altitude_ctl_t *c);
int32_t cq_altitude_ctl_update(cq_altitude_ctl_t *c, int32_t z_sp, int32_t z, bool has_vz,
                               int32_t vz, int32_t vz_sp);

/* PositionController: N/E position -> roll and pitch setpoints, in the heading frame. */
typedef struct {
    cq_pid_config_t x, y;
    int32_t tilt_max; /* Q16 rad */
} cq_position_ctl_config_t;

typedef struct {
    cq_pid_t x, y;
    int32_t tilt_max;
} cq_position_ctl_t;

void cq_position_ctl_init(cq_position_ctl_t *c, const cq_position_ctl_config_t *cfg);
void cq_position_ctl_reset(cq_position_ctl_t *c);
/* out = (roll_sp, pitch_sp); the velocities (vn, ve) are used when has_vel */
void cq_position_ctl_update(cq_position_ctl_t *c, int32_t n_sp, int32_t e_sp, int32_t n,
                            int32_t e, int32_t yaw, bool has_vel, int32_t vn, int32_t ve,
                            int32_t vn_sp, int32_t ve_sp, int32_t out[2]);

/* The three axes of AttitudeController and of RateController. */
typedef struct {
    cq_pid_config_t roll, pitch, yaw;
} cq_axes_ctl_config_t;

typedef struct {
    cq_pid_t roll, pitch, yaw;
} cq_axes_ctl_t;

void cq_axes_ctl_init(cq_axes_ctl_t *c, const cq_axes_ctl_config_t *cfg);
void cq_axes_ctl_reset(cq_axes_ctl_t *c);
/* AttitudeController.update: angles -> body-rate setpoints, the yaw error wrapped */
void cq_attitude_ctl_update(cq_axes_ctl_t *c, int32_t roll_sp, int32_t pitch_sp, int32_t yaw_sp,
                            int32_t roll, int32_t pitch, int32_t yaw, int32_t out[3]);
/* RateController.update: body rates -> differential PWM */
void cq_rate_ctl_update(cq_axes_ctl_t *c, int32_t p_sp, int32_t q_sp, int32_t r_sp, int32_t p,
                        int32_t q, int32_t r, int32_t out[3]);

#endif /* COREQUAD_CONTROL_H */
