/* commander.c - see commander.h and firmware_ref/commander.py (the specification). */
#include "commander.h"

#include "fixed.h"

#define US_PER_S INT64_C(1000000)
#define MAX_DT_US INT64_C(1000000)
#define DIFF_LIMIT ((int32_t)1 << 30)

enum { STILL = 0, SEGMENT = 1, DESCEND = 2 };

#define PREARM_FAULTS                                                                    \
    ((uint32_t)(CQ_HEALTH_BARO_FAULT | CQ_HEALTH_MAG_FAULT | CQ_HEALTH_GNSS_FAULT |     \
                CQ_HEALTH_FC_LINK_LOST | CQ_HEALTH_ESTIMATOR_FAULT | CQ_HEALTH_FC_IMU_SCALE))
#define FLIGHT_FAULTS \
    ((uint32_t)(CQ_HEALTH_BARO_FAULT | CQ_HEALTH_FC_LINK_LOST | CQ_HEALTH_ESTIMATOR_FAULT))

static bool ground_mode(int32_t m) {
    return m == CQ_MODE_DISARMED || m == CQ_MODE_ARMED || m == CQ_MODE_LANDED;
}

static bool failsafe_eligible(int32_t m) {
    return m == CQ_MODE_TAKEOFF || m == CQ_MODE_HOLD || m == CQ_MODE_GOTO ||
           m == CQ_MODE_MISSION;
}

/* modes whose setpoint is in the air: stuck on the ground there is a landing */
static bool groundable(int32_t m) {
    return m == CQ_MODE_HOLD || m == CQ_MODE_GOTO || m == CQ_MODE_MISSION ||
           m == CQ_MODE_FAILSAFE;
}

static int32_t clamp_diff(int32_t x) {
    return x > DIFF_LIMIT ? DIFF_LIMIT : x < -DIFF_LIMIT ? -DIFF_LIMIT : x;
}

static bool same_wps(const cq_cmd_wp_t *a, int32_t na, const cq_cmd_wp_t *b, int32_t nb) {
    int32_t i;
    if (na != nb) return false;
    for (i = 0; i < na; i++)
        if (a[i].n != b[i].n || a[i].e != b[i].e || a[i].d != b[i].d) return false;
    return true;
}

void cq_commander_init(cq_commander_t *c, const cq_commander_config_t *cfg) {
    c->cfg = *cfg;
    cq_commander_reset(c);
}

void cq_commander_reset(cq_commander_t *c) {
    int32_t i;
    c->mode = CQ_MODE_DISARMED;
    c->mode_since = 0;
    c->fs = CQ_FAILSAFE_NONE;
    c->fs_land_us = 0;
    c->now = 0;
    c->started = false;
    c->have_state = false;
    c->est_n = c->est_e = c->est_d = 0;
    c->est_vn = c->est_ve = c->est_vd = 0;
    c->est_yaw = 0;
    c->health = 0;
    c->batt_v = 0;
    c->gnss_ok = 0;
    c->thrust = 0;
    c->batt_low = false;
    c->batt_crit = false;
    c->has_batt_low_since = false;
    c->batt_low_since = 0;
    c->has_gnss_bad_since = false;
    c->gnss_bad_since = 0;
    c->gnss_lost = false;
    c->link_ref = CQ_LINK_NEVER;
    c->link_lost = false;
    c->cmd_link_us = CQ_LINK_NEVER;
    c->has_landed_since = false;
    c->landed_since = 0;
    c->has_grounded_since = false;
    c->grounded_since = 0;
    c->sp_n = c->sp_e = c->sp_d = c->sp_yaw = 0;
    c->motion = STILL;
    c->rate = 0;
    c->rate_rem = 0;
    c->tgt_n = c->tgt_e = c->tgt_d = 0;
    c->seg_n0 = c->seg_e0 = c->seg_d0 = 0;
    c->seg_un = c->seg_ue = c->seg_ud = 0;
    c->seg_len = c->seg_acc = c->seg_end = 0;
    c->seg_speed = c->seg_hspeed = 0;
    for (i = 0; i < CQ_CMD_MAX_WAYPOINTS; i++) c->wps[i].n = c->wps[i].e = c->wps[i].d = 0;
    c->n_wps = 0;
    c->wp_i = 0;
    c->wp_speed = c->cfg.mission_speed;
    c->end_land = false;
    for (i = 0; i < CQ_CMD_UPLOAD_MAX_WAYPOINTS; i++)
        c->up_wps[i].n = c->up_wps[i].e = c->up_wps[i].d = 0;
    c->n_up = 0;
    c->up_speed = c->cfg.mission_speed;
    c->up_land = false;
    c->up_next = 0;
    c->on_uploaded = false;
    c->detail = 0;
    c->sp.mode = c->sp.failsafe = 0;
    c->sp.pos_n = c->sp.pos_e = c->sp.pos_d = 0;
    c->sp.vel_n = c->sp.vel_e = c->sp.vel_d = 0;
    c->sp.yaw = 0;
    c->sp.xy_control = c->sp.motors_armed = 0;
    c->sp.motors_cut = 1;
}

/* -- introspection ---------------------------------------------------------------------- */

int32_t cq_commander_failsafe(const cq_commander_t *c) {
    return c->mode == CQ_MODE_FAILSAFE ? c->fs : CQ_FAILSAFE_NONE;
}

uint32_t cq_commander_faults(const cq_commander_t *c) {
    uint32_t bits = c->link_lost ? (uint32_t)CQ_HEALTH_GROUND_LINK_LOST : 0u;
    if (c->batt_v == CQ_BATTERY_UNMONITORED) bits |= (uint32_t)CQ_HEALTH_BATTERY_UNMONITORED;
    if (c->batt_low) bits |= (uint32_t)CQ_HEALTH_BATTERY_LOW;
    if (c->batt_crit) bits |= (uint32_t)CQ_HEALTH_BATTERY_CRITICAL;
    return bits;
}

/* -- motion ------------------------------------------------------------------------------ */

static void set_mode(cq_commander_t *c, int32_t mode) {
    c->mode = mode;
    c->mode_since = c->now;
    c->has_landed_since = false;
    c->has_grounded_since = false;
    if (mode != CQ_MODE_FAILSAFE) c->fs = CQ_FAILSAFE_NONE;
    if (ground_mode(mode)) c->motion = STILL;
}

/* Move the setpoint from where it is to (tn, te, td): at most v_h horizontally,
 * climb_rate up, land_rate down. */
static void start_segment(cq_commander_t *c, int32_t tn, int32_t te, int32_t td, int32_t v_h) {
    int32_t n0 = c->sp_n, e0 = c->sp_e, d0 = c->sp_d;
    int32_t dn, de, dd, speed;
    int64_t h2, length, horizontal;
    c->tgt_n = tn;
    c->tgt_e = te;
    c->tgt_d = td;
    c->seg_hspeed = v_h;
    dn = clamp_diff(fx_sub(tn, n0));
    de = clamp_diff(fx_sub(te, e0));
    dd = clamp_diff(fx_sub(td, d0));
    h2 = (int64_t)dn * dn + (int64_t)de * de; /* < 2^61 */
    length = fx_isqrt(h2 + (int64_t)dd * dd); /* < sqrt(3) * 2^30 < 2^31 */
    if (length == 0) {
        c->motion = STILL;
        c->sp_n = tn;
        c->sp_e = te;
        c->sp_d = td;
        return;
    }
    horizontal = fx_isqrt(h2);
    speed = INT32_MAX;
    if (horizontal > 0) {
        int32_t s = fx_muldiv(v_h, (int32_t)length, (int32_t)horizontal);
        if (s < speed) speed = s;
    }
    if (dd != 0) {
        int32_t v_z = dd < 0 ? c->cfg.climb_rate : c->cfg.land_rate;
        int32_t s = fx_muldiv(v_z, (int32_t)length, dd > 0 ? dd : -dd);
        if (s < speed) speed = s;
    }
    c->seg_n0 = n0;
    c->seg_e0 = e0;
    c->seg_d0 = d0;
    c->seg_un = fx_div(dn, (int32_t)length);
    c->seg_ue = fx_div(de, (int32_t)length);
    c->seg_ud = fx_div(dd, (int32_t)length);
    c->seg_len = length;
    c->seg_acc = 0;
    c->seg_end = length * US_PER_S;
    c->seg_speed = speed;
    c->motion = SEGMENT;
}

/* Move z down at `rate` from the lower of the setpoint and the estimate. */
static void descend(cq_commander_t *c, int32_t rate) {
    if (c->est_d > c->sp_d) c->sp_d = c->est_d;
    c->rate = rate;
    c->rate_rem = 0;
    c->motion = DESCEND;
}

static void hold(cq_commander_t *c) { c->motion = STILL; }

static void advance(cq_commander_t *c, int64_t dt) {
    cq_cmd_setpoint_t *sp = &c->sp;
    if (c->motion == SEGMENT) {
        /* progress in Q16*us: one truncation per position, none accumulated */
        int64_t acc = c->seg_acc + (int64_t)c->seg_speed * dt;
        int32_t s, v;
        if (acc >= c->seg_end) {
            c->sp_n = c->tgt_n;
            c->sp_e = c->tgt_e;
            c->sp_d = c->tgt_d;
            c->motion = STILL;
            sp->vel_n = sp->vel_e = sp->vel_d = 0;
            return;
        }
        c->seg_acc = acc;
        s = (int32_t)(acc / US_PER_S); /* 0 <= acc < seg_end: s < length < 2^31 */
        c->sp_n = fx_add(c->seg_n0, fx_mul(c->seg_un, s));
        c->sp_e = fx_add(c->seg_e0, fx_mul(c->seg_ue, s));
        c->sp_d = fx_add(c->seg_d0, fx_mul(c->seg_ud, s));
        v = c->seg_speed;
        sp->vel_n = fx_mul(c->seg_un, v);
        sp->vel_e = fx_mul(c->seg_ue, v);
        sp->vel_d = fx_mul(c->seg_ud, v);
    } else if (c->motion == DESCEND) {
        /* Python's divmod: floor quotient, remainder in [0, 1 s) */
        int64_t x = c->rate_rem + (int64_t)c->rate * dt;
        int64_t q = x / US_PER_S, r = x % US_PER_S;
        if (r < 0) {
            r += US_PER_S;
            q -= 1;
        }
        c->rate_rem = r;
        c->sp_d = fx_add(c->sp_d, (int32_t)q); /* |q| <= |rate| + 1: an int32_t */
        sp->vel_n = sp->vel_e = 0;
        sp->vel_d = c->rate;
    } else {
        sp->vel_n = sp->vel_e = sp->vel_d = 0;
    }
}

/* Is the estimate within waypoint_radius of (n, e, d)? */
static bool near(const cq_commander_t *c, int32_t n, int32_t e, int32_t d) {
    int64_t r = c->cfg.radius;
    int64_t dn = fx_sub(c->est_n, n), de = fx_sub(c->est_e, e), dd = fx_sub(c->est_d, d);
    if (!(-r <= dn && dn <= r && -r <= de && de <= r && -r <= dd && dd <= r)) return false;
    return dn * dn + de * de + dd * dd <= r * r;
}

/* landed detection, with its hold time */
static bool landed(cq_commander_t *c, int64_t now) {
    int64_t s = c->cfg.landed_speed;
    bool still = -s < c->est_vn && c->est_vn < s && -s < c->est_ve && c->est_ve < s &&
                 -s < c->est_vd && c->est_vd < s;
    bool low = c->thrust < c->cfg.landed_thrust || c->est_d > -(int64_t)c->cfg.cut_alt;
    if (!(still && low)) {
        c->has_landed_since = false;
        return false;
    }
    if (!c->has_landed_since) {
        c->has_landed_since = true;
        c->landed_since = now;
    }
    return now - c->landed_since >= c->cfg.landed_time_us;
}

/* stuck on the ground in a mode that should be flying */
static bool grounded(cq_commander_t *c, int64_t now) {
    int64_t s = c->cfg.landed_speed;
    bool still = -s < c->est_vd && c->est_vd < s;
    bool low = c->est_d > -(int64_t)fx_shr(c->cfg.min_alt, 1);
    bool wants_up = c->sp_d < (int64_t)c->est_d - c->cfg.radius;
    if (!(still && low && wants_up && c->thrust >= c->cfg.landed_thrust)) {
        c->has_grounded_since = false;
        return false;
    }
    if (!c->has_grounded_since) {
        c->has_grounded_since = true;
        c->grounded_since = now;
    }
    return now - c->grounded_since >= c->cfg.landed_time_us;
}

static void enter_failsafe(cq_commander_t *c, int32_t cause) {
    bool escalation = c->mode == CQ_MODE_FAILSAFE;
    c->mode = CQ_MODE_FAILSAFE;
    c->fs = cause;
    if (!escalation) c->mode_since = c->now;
    c->has_landed_since = false;
    if (cause == CQ_FAILSAFE_LINK_LOSS) {
        c->fs_land_us = c->link_ref + c->cfg.link_timeout_us + c->cfg.link_land_us;
        hold(c);
    } else if (cause == CQ_FAILSAFE_GNSS_LOSS) {
        descend(c, c->cfg.gnss_rate);
    } else {
        descend(c, c->cfg.land_rate);
    }
}

static void fly(cq_commander_t *c, const cq_cmd_wp_t *wps, int32_t count, int32_t first,
                int32_t speed, bool land) {
    int32_t i;
    set_mode(c, CQ_MODE_MISSION);
    for (i = 0; i < count; i++) c->wps[i] = wps[i];
    c->n_wps = count;
    c->wp_i = first;
    c->wp_speed = speed;
    c->end_land = land;
    start_segment(c, wps[first].n, wps[first].e, wps[first].d, speed);
}

/* -- command helpers --------------------------------------------------------------------- */

static cq_result_t answer(cq_commander_t *c, cq_result_t result, uint32_t detail) {
    c->detail = detail;
    return result;
}

/* an accepted command came over the ground link: it counts as a fresh packet */
static cq_result_t accept(cq_commander_t *c) {
    c->cmd_link_us = c->now;
    c->link_lost = false;
    return answer(c, CQ_RESULT_ACCEPTED, 0);
}

static uint32_t battery_mv(const cq_commander_t *c) {
    int32_t mv = fx_muldiv(c->batt_v, 1000, FX_ONE);
    return mv > 0 ? (uint32_t)mv : 0u;
}

/* the pre-arm checks: true (and the answer in *r) when refused */
static bool prearm(cq_commander_t *c, cq_result_t *r) {
    uint32_t bad = c->health & PREARM_FAULTS;
    int32_t v = c->batt_v;
    if (!c->have_state) {
        *r = answer(c, CQ_RESULT_SENSOR_UNHEALTHY, (uint32_t)CQ_HEALTH_ESTIMATOR_FAULT);
        return true;
    }
    if (bad) {
        *r = answer(c, CQ_RESULT_SENSOR_UNHEALTHY, bad);
        return true;
    }
    if (v == 0) {
        *r = answer(c, CQ_RESULT_BUSY, 0); /* no battery reading yet: still starting */
        return true;
    }
    if (v != CQ_BATTERY_UNMONITORED && (c->batt_low || v < c->cfg.low_v)) {
        *r = answer(c, CQ_RESULT_BATTERY_LOW, battery_mv(c));
        return true;
    }
    return false;
}

static bool flight_command_mode(cq_commander_t *c, cq_result_t *r) {
    int32_t m = c->mode;
    if (m == CQ_MODE_DISARMED) {
        *r = answer(c, CQ_RESULT_NOT_ARMED, 0);
        return true;
    }
    if (ground_mode(m)) {
        *r = answer(c, CQ_RESULT_NOT_FLYING, 0);
        return true;
    }
    if (m == CQ_MODE_ABORT) {
        *r = answer(c, CQ_RESULT_BUSY, 0);
        return true;
    }
    return false;
}

static bool flight_checks(cq_commander_t *c, cq_result_t *r) {
    uint32_t bad = c->health & FLIGHT_FAULTS;
    if (c->mode == CQ_MODE_FAILSAFE && (bad || c->batt_low || !c->gnss_ok)) {
        *r = answer(c, CQ_RESULT_IN_FAILSAFE, c->health | cq_commander_faults(c));
        return true;
    }
    if (bad) {
        *r = answer(c, CQ_RESULT_SENSOR_UNHEALTHY, bad);
        return true;
    }
    if (c->batt_low) {
        *r = answer(c, CQ_RESULT_BATTERY_LOW, battery_mv(c));
        return true;
    }
    if (!c->gnss_ok) {
        *r = answer(c, CQ_RESULT_NO_GNSS_FIX, 0);
        return true;
    }
    return false;
}

/* a waypoint inside the geofence? */
static bool inside(const cq_commander_t *c, int32_t n, int32_t e, int32_t d) {
    int64_t r = c->cfg.max_radius;
    if (!(-(int64_t)c->cfg.max_alt <= d && d <= -(int64_t)c->cfg.min_alt)) return false;
    if (!(-r <= n && n <= r && -r <= e && e <= r) || (int64_t)n * n + (int64_t)e * e > r * r)
        return false;
    return true;
}

static bool all_inside(const cq_commander_t *c, const cq_cmd_wp_t *wps, size_t count) {
    size_t i;
    for (i = 0; i < count; i++)
        if (!inside(c, wps[i].n, wps[i].e, wps[i].d)) return false;
    return true;
}

static bool speed_ok(const cq_commander_t *c, int32_t speed) {
    return c->cfg.goto_speed_min <= speed && speed <= c->cfg.goto_speed_max;
}

/* -- commands ---------------------------------------------------------------------------- */

cq_result_t cq_commander_arm(cq_commander_t *c) {
    cq_result_t r;
    int32_t m = c->mode;
    if (!ground_mode(m)) return answer(c, CQ_RESULT_ALREADY_FLYING, 0);
    if (m != CQ_MODE_DISARMED) return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    if (prearm(c, &r)) return r;
    set_mode(c, CQ_MODE_ARMED);
    return accept(c);
}

cq_result_t cq_commander_disarm(cq_commander_t *c) {
    int32_t m = c->mode;
    if (!ground_mode(m)) return answer(c, CQ_RESULT_ALREADY_FLYING, 0);
    if (m == CQ_MODE_DISARMED) return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    set_mode(c, CQ_MODE_DISARMED);
    return accept(c);
}

cq_result_t cq_commander_takeoff_q16(cq_commander_t *c, bool has_alt, int32_t alt) {
    cq_result_t r;
    int32_t m = c->mode, a, target_d;
    if (m == CQ_MODE_DISARMED) return answer(c, CQ_RESULT_NOT_ARMED, 0);
    if (m == CQ_MODE_ABORT) return answer(c, CQ_RESULT_BUSY, 0);
    if (!ground_mode(m) && m != CQ_MODE_TAKEOFF) return answer(c, CQ_RESULT_ALREADY_FLYING, 0);
    a = has_alt ? alt : c->cfg.takeoff_alt;
    if (!(c->cfg.min_alt <= a && a <= c->cfg.max_alt))
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    target_d = fx_sub(0, a); /* a >= min_alt > 0: exact */
    if (m == CQ_MODE_TAKEOFF) {
        if (target_d == c->tgt_d) return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
        start_segment(c, c->sp_n, c->sp_e, target_d, c->cfg.mission_speed);
        return accept(c);
    }
    if (prearm(c, &r)) return r;
    if (!c->gnss_ok) return answer(c, CQ_RESULT_NO_GNSS_FIX, 0);
    c->sp_n = c->est_n;
    c->sp_e = c->est_e;
    c->sp_d = c->est_d;
    c->sp_yaw = c->est_yaw;
    set_mode(c, CQ_MODE_TAKEOFF);
    start_segment(c, c->sp_n, c->sp_e, target_d, c->cfg.mission_speed);
    return accept(c);
}

cq_result_t cq_commander_land(cq_commander_t *c) {
    int32_t m = c->mode;
    if (ground_mode(m)) return answer(c, CQ_RESULT_NOT_FLYING, 0);
    if (m == CQ_MODE_ABORT) return answer(c, CQ_RESULT_BUSY, 0);
    if (m == CQ_MODE_LANDING) return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    set_mode(c, CQ_MODE_LANDING);
    descend(c, c->cfg.land_rate);
    return accept(c);
}

cq_result_t cq_commander_abort(cq_commander_t *c) {
    int32_t m = c->mode;
    if (ground_mode(m)) return answer(c, CQ_RESULT_NOT_FLYING, 0);
    if (m == CQ_MODE_ABORT) return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    set_mode(c, CQ_MODE_ABORT);
    descend(c, c->cfg.abort_rate);
    return accept(c);
}

cq_result_t cq_commander_goto_q16(cq_commander_t *c, int32_t n, int32_t e, int32_t d,
                                  bool has_yaw, int32_t yaw, bool has_speed, int32_t speed) {
    cq_result_t r;
    int32_t yaw_q, speed_q;
    if (flight_command_mode(c, &r)) return r;
    yaw_q = has_yaw ? yaw : c->sp_yaw;
    speed_q = has_speed ? speed : c->cfg.mission_speed;
    if (!inside(c, n, e, d) || !(-FX_PI <= yaw_q && yaw_q <= FX_PI) || !speed_ok(c, speed_q))
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    if (c->mode == CQ_MODE_GOTO && n == c->tgt_n && e == c->tgt_e && d == c->tgt_d &&
        yaw_q == c->sp_yaw && speed_q == c->seg_hspeed)
        return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    if (flight_checks(c, &r)) return r;
    set_mode(c, CQ_MODE_GOTO);
    c->sp_yaw = yaw_q;
    c->wps[0].n = n;
    c->wps[0].e = e;
    c->wps[0].d = d;
    c->n_wps = 1;
    c->wp_i = 0;
    c->on_uploaded = false;
    start_segment(c, n, e, d, speed_q);
    return accept(c);
}

/* start_mission with the waypoints of a name or a list, checked as _parse_mission does */
static cq_result_t start_mission(cq_commander_t *c, const cq_cmd_wp_t *wps, size_t count) {
    cq_result_t r;
    if (!all_inside(c, wps, count)) return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    if (c->mode == CQ_MODE_MISSION && same_wps(wps, (int32_t)count, c->wps, c->n_wps))
        return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    if (flight_checks(c, &r)) return r;
    fly(c, wps, (int32_t)count, 0, c->cfg.mission_speed, false);
    c->on_uploaded = false;
    return accept(c);
}

cq_result_t cq_commander_start_mission_named(cq_commander_t *c, int32_t index) {
    cq_result_t r;
    const cq_cmd_mission_t *m;
    if (flight_command_mode(c, &r)) return r;
    if (index < 0 || index >= c->cfg.n_missions || index >= CQ_CMD_MAX_MISSIONS)
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    m = &c->cfg.missions[index];
    if (m->count < 1 || m->count > CQ_CMD_MAX_WAYPOINTS) /* not set up: as an unknown name */
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    return start_mission(c, m->wps, (size_t)m->count);
}

cq_result_t cq_commander_start_mission_q16(cq_commander_t *c, const cq_cmd_wp_t *wps,
                                           size_t count) {
    cq_result_t r;
    if (flight_command_mode(c, &r)) return r;
    if (count < 1 || count > CQ_CMD_MAX_WAYPOINTS || wps == NULL)
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    return start_mission(c, wps, count);
}

cq_result_t cq_commander_upload_mission_q16(cq_commander_t *c, const cq_cmd_wp_t *wps,
                                            size_t count, bool has_speed, int32_t speed,
                                            bool land) {
    int32_t speed_q, i;
    if (c->mode == CQ_MODE_ABORT || c->mode == CQ_MODE_MISSION)
        return answer(c, CQ_RESULT_BUSY, 0);
    speed_q = has_speed ? speed : c->cfg.mission_speed;
    if (count > CQ_CMD_UPLOAD_MAX_WAYPOINTS || (count > 0 && wps == NULL) ||
        (count > 0 && !all_inside(c, wps, count)) || !speed_ok(c, speed_q))
        return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    if (same_wps(wps, (int32_t)count, c->up_wps, c->n_up) && speed_q == c->up_speed &&
        land == c->up_land)
        return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    for (i = 0; i < (int32_t)count; i++) c->up_wps[i] = wps[i];
    c->n_up = (int32_t)count;
    c->up_speed = speed_q;
    c->up_land = land;
    c->up_next = 0;
    return accept(c);
}

cq_result_t cq_commander_start_uploaded(cq_commander_t *c, int32_t first) {
    cq_result_t r;
    int32_t count = c->n_up;
    bool resumed = false;
    if (flight_command_mode(c, &r)) return r;
    if (first == CQ_CMD_MISSION_RESUME) {
        first = c->up_next < count ? c->up_next : 0;
        resumed = true;
    }
    if (!(0 <= first && first < count)) return answer(c, CQ_RESULT_INVALID_ARGUMENT, 0);
    if (c->mode == CQ_MODE_MISSION && c->on_uploaded && (resumed || first == c->wp_i))
        return answer(c, CQ_RESULT_ALREADY_IN_MODE, 0);
    if (flight_checks(c, &r)) return r;
    fly(c, c->up_wps, count, first, c->up_speed, c->up_land);
    c->on_uploaded = true;
    c->up_next = first;
    return accept(c);
}

/* -- the tick ------------------------------------------------------------------------------ */

const cq_cmd_setpoint_t *cq_commander_update(cq_commander_t *c, int64_t now_us,
                                             const cq_cmd_state_t *state) {
    const cq_commander_config_t *cfg = &c->cfg;
    cq_cmd_setpoint_t *sp = &c->sp;
    int64_t dt = c->started ? now_us - c->now : 0, now, link_ref;
    uint32_t health;
    int32_t v, m, cause;
    dt = dt < 0 ? 0 : dt > MAX_DT_US ? MAX_DT_US : dt;
    c->now = now = now_us;
    c->started = true;
    c->have_state = true;
    c->est_n = state->pos_n;
    c->est_e = state->pos_e;
    c->est_d = state->pos_d;
    c->est_vn = state->vel_n;
    c->est_ve = state->vel_e;
    c->est_vd = state->vel_d;
    c->est_yaw = state->yaw;
    c->thrust = state->thrust;
    health = c->health = state->health;
    v = cfg->batt_source ? state->battery_v : CQ_BATTERY_UNMONITORED;
    c->batt_v = v;

    /* Monitors (0: no reading yet; CQ_BATTERY_UNMONITORED: nothing to act on) */
    if (v > 0 && v < cfg->crit_v) {
        c->batt_crit = true;
        c->batt_low = true;
    }
    if (0 < v && v < cfg->low_v) {
        if (!c->has_batt_low_since) {
            c->has_batt_low_since = true;
            c->batt_low_since = now;
        }
        if (now - c->batt_low_since >= cfg->debounce_us) c->batt_low = true;
    } else {
        c->has_batt_low_since = false;
    }
    c->gnss_ok = state->gnss_ok && !(health & (uint32_t)CQ_HEALTH_GNSS_FAULT) ? 1 : 0;
    if (c->gnss_ok) {
        c->has_gnss_bad_since = false;
        c->gnss_lost = false;
    } else {
        if (!c->has_gnss_bad_since) {
            c->has_gnss_bad_since = true;
            c->gnss_bad_since = now;
        }
        if (now - c->gnss_bad_since >= cfg->gnss_timeout_us) c->gnss_lost = true;
    }
    link_ref = state->link_rx_us;
    if (c->cmd_link_us > link_ref) link_ref = c->cmd_link_us;
    c->link_ref = link_ref;
    c->link_lost = now - link_ref >= cfg->link_timeout_us;

    /* Modes */
    advance(c, dt);
    m = c->mode;
    if (m == CQ_MODE_TAKEOFF) {
        if (c->motion == STILL) {
            int64_t err = fx_sub(c->est_d, c->tgt_d);
            if (-(int64_t)cfg->radius <= err && err <= cfg->radius) set_mode(c, CQ_MODE_HOLD);
        }
    } else if (m == CQ_MODE_MISSION) {
        if (c->motion == STILL && near(c, c->tgt_n, c->tgt_e, c->tgt_d)) {
            c->wp_i += 1;
            if (c->on_uploaded) c->up_next = c->wp_i;
            if (c->wp_i < c->n_wps) {
                const cq_cmd_wp_t *w = &c->wps[c->wp_i];
                start_segment(c, w->n, w->e, w->d, c->wp_speed);
            } else if (c->end_land) {
                set_mode(c, CQ_MODE_LANDING);
                descend(c, cfg->land_rate);
            } else {
                set_mode(c, CQ_MODE_HOLD);
            }
        }
    } else if (m == CQ_MODE_ABORT) {
        if (c->est_d > -(int64_t)cfg->cut_alt || landed(c, now)) set_mode(c, CQ_MODE_DISARMED);
    } else if (m == CQ_MODE_LANDING) {
        if (landed(c, now)) set_mode(c, CQ_MODE_LANDED);
    } else if (m == CQ_MODE_FAILSAFE) {
        if (c->motion == DESCEND) {
            if (landed(c, now)) set_mode(c, CQ_MODE_LANDED);
        } else if (c->fs == CQ_FAILSAFE_LINK_LOSS && now >= c->fs_land_us) {
            descend(c, cfg->land_rate);
            sp->vel_d = cfg->land_rate;
        }
    } else if ((m == CQ_MODE_ARMED || m == CQ_MODE_LANDED) &&
               now - c->mode_since >= cfg->auto_disarm_us) {
        set_mode(c, CQ_MODE_DISARMED);
    }
    if (groundable(c->mode) && c->motion != DESCEND && grounded(c, now))
        set_mode(c, CQ_MODE_LANDED); /* motors cut; DISARMED after cmd.auto_disarm_ms */

    /* Failsafes */
    m = c->mode;
    if (failsafe_eligible(m) || m == CQ_MODE_FAILSAFE) {
        if (c->batt_crit)
            cause = CQ_FAILSAFE_BATTERY_CRITICAL;
        else if (c->batt_low)
            cause = CQ_FAILSAFE_BATTERY_LOW;
        else if (health & FLIGHT_FAULTS)
            cause = CQ_FAILSAFE_SENSOR;
        else if (c->gnss_lost)
            cause = CQ_FAILSAFE_GNSS_LOSS;
        else if (c->link_lost)
            cause = CQ_FAILSAFE_LINK_LOSS;
        else
            cause = CQ_FAILSAFE_NONE;
        if (cause != CQ_FAILSAFE_NONE && (m != CQ_MODE_FAILSAFE || cause > c->fs)) {
            enter_failsafe(c, cause);
            if (c->motion == DESCEND)
                sp->vel_d = c->rate;
            else
                sp->vel_n = sp->vel_e = sp->vel_d = 0;
        }
    }

    /* Output */
    m = c->mode;
    sp->mode = m;
    if (ground_mode(m)) {
        sp->failsafe = 0;
        sp->vel_n = sp->vel_e = sp->vel_d = 0;
        sp->xy_control = 0;
        sp->motors_armed = m == CQ_MODE_DISARMED ? 0 : 1;
        sp->motors_cut = 1;
        return sp;
    }
    sp->failsafe = m == CQ_MODE_FAILSAFE ? c->fs : 0;
    sp->pos_n = c->sp_n;
    sp->pos_e = c->sp_e;
    sp->pos_d = c->sp_d;
    sp->yaw = c->sp_yaw;
    sp->xy_control = c->gnss_lost || (health & (uint32_t)CQ_HEALTH_ESTIMATOR_FAULT) ? 0 : 1;
    sp->motors_armed = 1;
    sp->motors_cut = 0;
    return sp;
}
