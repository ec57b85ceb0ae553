/*
 * estimation.h - the fixed-point state estimators of the flight computer (portable C99),
 * the C twin of the fixed-point part of firmware_ref/estimation.py (thesis section 4.2.3,
 * eq. 4.1-4.3): the shared kinematics, the complementary attitude filter and the heading
 * filter (together ComplementaryAHRS), the altitude filter, the horizontal filter and its
 * per-axis filter, the low-pass. Bit for bit the Python reference's outputs and states, in
 * its order of operations and with its rounding. The float32 Madgwick filter is madgwick.h.
 *
 * Set-up stays in Python: the config structs hold the integers the Python classes derive
 * from their float parameters at start-up (Q32 dt and gains, step counts, the declination
 * in Q16), by the names of the Python attributes (the leading _ dropped); the init
 * functions take them as they are, so no float enters this code. No allocation: every
 * state is a struct the caller owns (the GNSS delay line of a position axis is an array of
 * CQ_POS_HISTORY_MAX entries).
 *
 *   Q16  int32_t  inputs and outputs (m, m/s, m/s^2, rad, rad/s, field units)
 *   Q32  int64_t  filter states and coefficients (dt32, k32, ...)
 *
 * Input domain (as the Python reference): every Q16 input within +-2^30; then every
 * intermediate fits an int64_t. Angles are held to [-pi, pi] (the heading and roll states)
 * and [-pi/2, pi/2] (pitch); positions and altitude to the Q16 range.
 *
 * A tilt is (sin roll, cos roll, sin pitch, cos pitch), Q16: every attitude estimator keeps
 * the one of its estimate, so one rotation's trigonometry serves all users.
 */
#ifndef COREQUAD_ESTIMATION_H
#define COREQUAD_ESTIMATION_H

#include <stdbool.h>
#include <stdint.h>

#define CQ_COS_MIN ((int32_t)4096)         /* |cos pitch| floor of the Euler-rate kinematics */
#define CQ_PI32 INT64_C(13493037705)       /* round(pi * 2^32) */
#define CQ_TWO_PI32 (2 * CQ_PI32)
#define CQ_HALF_PI32 (CQ_PI32 / 2)         /* the reference's _PI32 >> 1 (positive) */
#define CQ_STATE_MAX ((INT64_C(1) << 47) - 1) /* Q32 states held to the Q16 range */
#define CQ_STATE_MIN (-(INT64_C(1) << 47))
#define CQ_COEF_MAX (INT64_C(1) << 32)     /* 1.0 in Q32 */
#define CQ_REBASE_LIMIT (INT64_C(1) << 40) /* 256 m in Q32 */

#ifndef CQ_POS_HISTORY_MAX
#define CQ_POS_HISTORY_MAX 128 /* GNSS delay line of a position axis: delay + 1 entries */
#endif

/* -- shared kinematics ------------------------------------------------------------------ */

void cq_tilt(int32_t roll, int32_t pitch, int32_t tilt[4]);
/* accel_ned_tilt: R f + (0, 0, g), NED, from the body specific force (fx_, fy, fz) */
void cq_accel_ned_tilt(const int32_t tilt[4], int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                       int32_t gravity, int32_t out[3]);
void cq_accel_ned(int32_t roll, int32_t pitch, int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                  int32_t gravity, int32_t out[3]);
/* mag_heading_tilt: tilt-compensated heading in [-pi, pi] (declination within +-pi) */
int32_t cq_mag_heading_tilt(int32_t mx, int32_t my, int32_t mz, const int32_t tilt[4],
                            int32_t declination);
int32_t cq_mag_heading(int32_t mx, int32_t my, int32_t mz, int32_t roll, int32_t pitch,
                       int32_t declination);

/* -- complementary attitude (eq. 4.3): ComplementaryAttitude ------------------------------ */

typedef struct {
    int64_t dt32; /* Q32 s */
    int64_t k32;  /* Q32: 1 - alpha */
    bool small;   /* est.comp_small_angle: integrate the body rates directly */
} cq_comp_attitude_config_t;

typedef struct {
    cq_comp_attitude_config_t cfg;
    int64_t roll32, pitch32; /* Q32 rad */
    int32_t roll, pitch;     /* Q16 rad: the estimate */
    int32_t tilt[4];         /* of the estimate */
    int32_t yaw_rate;        /* Q16 rad/s: the Euler yaw rate of the last update */
} cq_comp_attitude_t;

void cq_comp_attitude_init(cq_comp_attitude_t *a, const cq_comp_attitude_config_t *cfg);
void cq_comp_attitude_reset(cq_comp_attitude_t *a, int32_t roll, int32_t pitch);
/* body rates (p, q, r) and specific force (ax, ay, az) -> a->roll, a->pitch */
void cq_comp_attitude_update(cq_comp_attitude_t *a, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az);

/* -- heading: HeadingFilter ---------------------------------------------------------------- */

typedef struct {
    int64_t dt32; /* Q32 s */
    int64_t k32;  /* Q32: 1 - alpha_h */
    int32_t decl; /* Q16 rad: magnetic declination, east positive */
} cq_heading_config_t;

typedef struct {
    cq_heading_config_t cfg;
    int64_t yaw32; /* Q32 rad */
    int32_t yaw;   /* Q16 rad */
    bool initialised;
} cq_heading_t;

void cq_heading_init(cq_heading_t *h, const cq_heading_config_t *cfg);
/* restart at yaw (has_yaw) or wait for the first magnetometer sample */
void cq_heading_reset(cq_heading_t *h, bool has_yaw, int32_t yaw);
/* mag: the body field when a new sample came, else NULL; tilt: NULL to take roll and pitch */
int32_t cq_heading_update(cq_heading_t *h, int32_t yaw_rate, int32_t roll, int32_t pitch,
                          const int32_t *mag, const int32_t *tilt);

/* -- ComplementaryAHRS: the two above behind one update -------------------------------------- */

typedef struct {
    cq_comp_attitude_config_t attitude;
    cq_heading_config_t heading;
} cq_comp_ahrs_config_t;

typedef struct {
    cq_comp_attitude_t attitude;
    cq_heading_t heading;
    int32_t roll, pitch, yaw;
} cq_comp_ahrs_t;

void cq_comp_ahrs_init(cq_comp_ahrs_t *s, const cq_comp_ahrs_config_t *cfg);
/* mag: NULL unless a new field sample came; out = (roll, pitch, yaw) */
void cq_comp_ahrs_update(cq_comp_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                         int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]);

/* -- altitude: AltitudeFilter -------------------------------------------------------------- */

typedef struct {
    int64_t dt32, kp32, kv32; /* Q32: dt, k_pos * dt, k_vel * dt */
    int64_t boost32[2];       /* Q32: kp32, kv32 re-converging after an impact (boost) */
    int32_t max_steps;        /* the longest correction gap, in updates */
} cq_altitude_filter_config_t;

typedef struct {
    cq_altitude_filter_config_t cfg;
    int64_t z32, v32; /* Q32 m, m/s (NED, down) */
    int32_t steps;    /* updates since the last barometer sample */
    int32_t z, vz;    /* Q16 */
    bool initialised;
} cq_altitude_filter_t;

void cq_altitude_filter_init(cq_altitude_filter_t *f, const cq_altitude_filter_config_t *cfg);
void cq_altitude_filter_reset(cq_altitude_filter_t *f);
/* zero the vertical velocity (an impact stopped the vehicle: firmware_ref/impact.py) */
void cq_altitude_filter_stop(cq_altitude_filter_t *f);
/* a_D and, when a new sample came (has_baro), z_baro -> f->z, f->vz; boost: the
 * barometer's correction with the gains boost32 (est.impact_boost times faster at the
 * same damping), while re-converging after an impact */
void cq_altitude_filter_update(cq_altitude_filter_t *f, int32_t acc_down, bool has_baro,
                               int32_t z_baro, bool boost);

/* -- horizontal position: PositionAxis, HorizontalFilter --------------------------------- */

typedef struct {
    int64_t dt32, kp32, kv32, kvv32; /* Q32: dt, k_pos dt, k_vel dt, k_gnss_vel dt */
    int32_t delay;                   /* GNSS delay in updates (< CQ_POS_HISTORY_MAX) */
    int32_t max_steps;
} cq_position_axis_config_t;

typedef struct {
    cq_position_axis_config_t cfg;
    int64_t p32, v32;     /* Q32 */
    int64_t off_p, off_v; /* corrections since the history was stored (added on lookup) */
    int64_t hist_p[CQ_POS_HISTORY_MAX], hist_v[CQ_POS_HISTORY_MAX];
    int32_t idx, steps;
    int32_t pos, vel; /* Q16 */
    bool initialised;
} cq_position_axis_t;

/* 0, or -1 (and nothing set) when the delay does not fit the history */
int cq_position_axis_init(cq_position_axis_t *a, const cq_position_axis_config_t *cfg);
void cq_position_axis_reset(cq_position_axis_t *a);
/* acc and, when a fix came (has_pos), its position and optionally (has_vel) velocity */
void cq_position_axis_update(cq_position_axis_t *a, int32_t acc, bool has_pos, int32_t pos,
                             bool has_vel, int32_t vel, bool reset_vel);

typedef struct {
    cq_position_axis_t north, east;
} cq_horizontal_filter_t;

int cq_horizontal_filter_init(cq_horizontal_filter_t *f, const cq_position_axis_config_t *cfg);
/* fix = (N, E) or NULL, vel = (vN, vE) or NULL; out = (pos_n, pos_e, vel_n, vel_e) */
void cq_horizontal_filter_update(cq_horizontal_filter_t *f, int32_t acc_n, int32_t acc_e,
                                 const int32_t *fix, const int32_t *vel, bool reset_vel,
                                 int32_t out[4]);

/* -- LowPass ----------------------------------------------------------------------------- */

typedef struct {
    int64_t k32; /* Q32: 1 - exp(-2 pi f_c dt) */
} cq_lowpass_config_t;

typedef struct {
    cq_lowpass_config_t cfg;
    int64_t y32;
    int32_t y;
    bool initialised;
} cq_lowpass_t;

void cq_lowpass_init(cq_lowpass_t *f, const cq_lowpass_config_t *cfg);
void cq_lowpass_reset(cq_lowpass_t *f);
int32_t cq_lowpass_update(cq_lowpass_t *f, int32_t x);

#endif /* COREQUAD_ESTIMATION_H */
