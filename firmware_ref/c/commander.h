/*
 * commander.h - flight modes, operator commands, failsafes and the moving setpoint
 * (portable C99), the C twin of firmware_ref/commander.py, bit for bit: the same Result
 * and detail of every command, the same mode, failsafe cause, setpoint, faults and
 * mission progress after every update (tests/firmware/test_c_commander.py compares them
 * step by step). The module doc of commander.py is the specification: modes, the command
 * table, the failsafes and their escalation, landed and grounded detection, the segment
 * generator.
 *
 * Set-up stays in Python: cq_commander_config_t holds the integers Commander.__init__
 * derives from its parameters (Q16 rates, altitudes, speeds and voltages, times in us),
 * by the names of the Python attributes without the leading '_', and the named missions
 * (commander.MISSIONS as Q16, in the order of that mapping: a name is its index here).
 * sim_bridge.studies.ctwin.config_of(twin, commander) fills one. The parameter checks of
 * Commander.__init__ (takeoff_alt within [min_alt, max_alt]) are set-up, not here.
 *
 * The SI methods (takeoff(alt_m), goto(n, e, d, ...), upload_mission(...) with floats)
 * and the SI start_mission list stay in Python; C takes Q16: a start_mission list is the
 * Q16 waypoints the Python method makes of its metres. Optional Python arguments (None)
 * are a has_* flag. Every argument is an int32_t, the range the radio's conversions
 * saturate to (units.mm_to_q16): a Python argument that is not a Q16 int has no C form.
 *
 *   Q16      int32_t   positions, velocities, yaw, rates, speeds, volts, thrust
 *   us       int64_t   times; inputs within [-2^62, 2^62) (commander.LINK_NEVER = -2^62
 *                      is "no packet yet"), where every difference of two fits int64_t
 *   Q16*us   int64_t   segment progress (< 2^52)
 *
 * Intermediates: segment components are clamped to +-2^30 before squaring (sums < 2^62);
 * a segment's length is < 2^31; products of a config value with an estimate are formed in
 * int64_t, negations of config values too. No allocation, no global state.
 */
#ifndef COREQUAD_COMMANDER_H
#define COREQUAD_COMMANDER_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

enum {
    CQ_CMD_MAX_WAYPOINTS = 32,        /* commander.MAX_WAYPOINTS: a start_mission list */
    CQ_CMD_UPLOAD_MAX_WAYPOINTS = 16, /* commander.UPLOAD_MAX_WAYPOINTS: one upload */
    CQ_CMD_MAX_MISSIONS = 4,          /* named missions the config holds */
    CQ_CMD_MISSION_RESUME = 255       /* commander.MISSION_RESUME: start_uploaded(first) */
};

/* commander.Mode: the fleet telemetry mode codes */
typedef enum {
    CQ_MODE_DISARMED = 0,
    CQ_MODE_ARMED = 1,
    CQ_MODE_TAKEOFF = 2,
    CQ_MODE_HOLD = 3,
    CQ_MODE_GOTO = 4,
    CQ_MODE_LANDING = 5,
    CQ_MODE_ABORT = 6,
    CQ_MODE_FAILSAFE = 7,
    CQ_MODE_MISSION = 8,
    CQ_MODE_LANDED = 9
} cq_mode_t;

/* commander.Result: the fleet ACK result codes */
typedef enum {
    CQ_RESULT_ACCEPTED = 0,
    CQ_RESULT_ALREADY_IN_MODE = 1,
    CQ_RESULT_NOT_ARMED = 2,
    CQ_RESULT_BATTERY_LOW = 3,
    CQ_RESULT_NO_GNSS_FIX = 4,
    CQ_RESULT_BUSY = 5,
    CQ_RESULT_INVALID_ARGUMENT = 6,
    CQ_RESULT_ALREADY_FLYING = 8,
    CQ_RESULT_NOT_FLYING = 9,
    CQ_RESULT_IN_FAILSAFE = 10,
    CQ_RESULT_SENSOR_UNHEALTHY = 11
} cq_result_t;

/* commander.Failsafe: causes in increasing priority */
typedef enum {
    CQ_FAILSAFE_NONE = 0,
    CQ_FAILSAFE_LINK_LOSS = 1,
    CQ_FAILSAFE_GNSS_LOSS = 2,
    CQ_FAILSAFE_SENSOR = 3,
    CQ_FAILSAFE_BATTERY_LOW = 4,
    CQ_FAILSAFE_BATTERY_CRITICAL = 5
} cq_failsafe_t;

/* protocol.fleet.HEALTH_BITS the commander reads or owns */
enum {
    CQ_HEALTH_BARO_FAULT = 1 << 0,
    CQ_HEALTH_MAG_FAULT = 1 << 1,
    CQ_HEALTH_GNSS_FAULT = 1 << 2,
    CQ_HEALTH_FC_LINK_LOST = 1 << 3,
    CQ_HEALTH_GROUND_LINK_LOST = 1 << 4,
    CQ_HEALTH_BATTERY_LOW = 1 << 5,
    CQ_HEALTH_BATTERY_CRITICAL = 1 << 6,
    CQ_HEALTH_ESTIMATOR_FAULT = 1 << 7,
    CQ_HEALTH_BATTERY_UNMONITORED = 1 << 12,
    CQ_HEALTH_FC_IMU_SCALE = 1 << 13
};

#define CQ_BATTERY_UNMONITORED ((int32_t)-1)        /* State.battery_v: no sensor */
#define CQ_LINK_NEVER (-(INT64_C(1) << 62))          /* State.link_rx_us: no packet yet */

/* a waypoint: Q16 m, NED from home */
typedef struct {
    int32_t n, e, d;
} cq_cmd_wp_t;

/* a named mission: commander.MISSIONS[name] as Q16 (fixed.from_float of its metres) */
typedef struct {
    int32_t count;
    cq_cmd_wp_t wps[CQ_CMD_MAX_WAYPOINTS];
} cq_cmd_mission_t;

typedef struct {
    int32_t climb_rate, land_rate, abort_rate, gnss_rate; /* Q16 m/s */
    int32_t cut_alt, landed_speed, landed_thrust, radius; /* Q16 m, m/s, PWM ratio, m */
    int32_t mission_speed, goto_speed_min, goto_speed_max; /* Q16 m/s */
    int32_t min_alt, max_alt, max_radius, takeoff_alt;     /* Q16 m */
    int32_t low_v, crit_v;                                 /* Q16 V */
    int32_t batt_source;                                   /* 0: no voltage sensor */
    int64_t link_timeout_us, link_land_us, gnss_timeout_us; /* us */
    int64_t debounce_us, landed_time_us, auto_disarm_us;    /* us */
    int32_t n_missions;
    cq_cmd_mission_t missions[CQ_CMD_MAX_MISSIONS];
} cq_commander_config_t;

/* commander.State: the inputs of one update */
typedef struct {
    int32_t pos_n, pos_e, pos_d; /* Q16 m, NED from home */
    int32_t vel_n, vel_e, vel_d; /* Q16 m/s */
    int32_t yaw;                 /* Q16 rad */
    int32_t battery_v;           /* Q16 V; 0: no reading yet; CQ_BATTERY_UNMONITORED */
    uint32_t health;             /* protocol.fleet.HEALTH_BITS */
    int32_t gnss_ok;             /* non-zero: a usable 3D fix */
    int64_t link_rx_us;          /* the last fresh ground packet; CQ_LINK_NEVER */
    int32_t thrust;              /* Q16 collective the altitude loop last commanded */
} cq_cmd_state_t;

/* commander.Setpoint: the outputs of one update (the same fields, the same order) */
typedef struct {
    int32_t mode, failsafe;
    int32_t pos_n, pos_e, pos_d;
    int32_t vel_n, vel_e, vel_d;
    int32_t yaw;
    int32_t xy_control, motors_armed, motors_cut;
} cq_cmd_setpoint_t;

/* The commander's state: the attributes of commander.Commander (its *_since times that
 * may be None carry a has_* flag). */
typedef struct {
    cq_commander_config_t cfg;
    int32_t mode;
    int64_t mode_since;
    int32_t fs;
    int64_t fs_land_us;
    int64_t now;
    bool started, have_state;
    int32_t est_n, est_e, est_d, est_vn, est_ve, est_vd, est_yaw;
    uint32_t health;
    int32_t batt_v, gnss_ok, thrust;
    bool batt_low, batt_crit;
    bool has_batt_low_since;
    int64_t batt_low_since;
    bool has_gnss_bad_since;
    int64_t gnss_bad_since;
    bool gnss_lost;
    int64_t link_ref;
    bool link_lost;
    int64_t cmd_link_us;
    bool has_landed_since;
    int64_t landed_since;
    bool has_grounded_since;
    int64_t grounded_since;
    int32_t sp_n, sp_e, sp_d, sp_yaw;
    int32_t motion; /* 0 still, 1 segment, 2 descend */
    int32_t rate;
    int64_t rate_rem;
    int32_t tgt_n, tgt_e, tgt_d;
    int32_t seg_n0, seg_e0, seg_d0, seg_un, seg_ue, seg_ud;
    int64_t seg_len, seg_acc, seg_end;
    int32_t seg_speed, seg_hspeed;
    cq_cmd_wp_t wps[CQ_CMD_MAX_WAYPOINTS]; /* the mission flown (GOTO: its one target) */
    int32_t n_wps;
    int32_t wp_i; /* mission_index */
    int32_t wp_speed;
    bool end_land;
    cq_cmd_wp_t up_wps[CQ_CMD_UPLOAD_MAX_WAYPOINTS]; /* the uploaded mission */
    int32_t n_up;                                  /* mission_count */
    int32_t up_speed;
    bool up_land;
    int32_t up_next; /* mission_progress */
    bool on_uploaded;
    uint32_t detail; /* the last command's ACK detail */
    cq_cmd_setpoint_t sp;
} cq_commander_t;

void cq_commander_init(cq_commander_t *c, const cq_commander_config_t *cfg);
void cq_commander_reset(cq_commander_t *c);
/* Commander.update: one tick; the setpoint is c->sp, filled in place */
const cq_cmd_setpoint_t *cq_commander_update(cq_commander_t *c, int64_t now_us,
                                             const cq_cmd_state_t *state);

cq_result_t cq_commander_arm(cq_commander_t *c);
cq_result_t cq_commander_disarm(cq_commander_t *c);
cq_result_t cq_commander_takeoff_q16(cq_commander_t *c, bool has_alt, int32_t alt);
cq_result_t cq_commander_land(cq_commander_t *c);
cq_result_t cq_commander_abort(cq_commander_t *c);
cq_result_t cq_commander_goto_q16(cq_commander_t *c, int32_t n, int32_t e, int32_t d,
                                  bool has_yaw, int32_t yaw, bool has_speed, int32_t speed);
/* start_mission(name): the config's mission number `index` (none there: an unknown name) */
cq_result_t cq_commander_start_mission_named(cq_commander_t *c, int32_t index);
/* start_mission(list): `count` Q16 NED waypoints */
cq_result_t cq_commander_start_mission_q16(cq_commander_t *c, const cq_cmd_wp_t *wps,
                                           size_t count);
/* upload_mission_q16: `count` Q16 waypoints (0: clear; wps may then be NULL) */
cq_result_t cq_commander_upload_mission_q16(cq_commander_t *c, const cq_cmd_wp_t *wps,
                                            size_t count, bool has_speed, int32_t speed,
                                            bool land);
cq_result_t cq_commander_start_uploaded(cq_commander_t *c, int32_t first);

/* Commander.failsafe and Commander.faults */
int32_t cq_commander_failsafe(const cq_commander_t *c);
uint32_t cq_commander_faults(const cq_commander_t *c);

#endif /* COREQUAD_COMMANDER_H */
