/*
 * firmware.h - the 1 kHz tick of the flight computer (portable C99), the C twin of
 * firmware_ref/firmware.py's Firmware.tick without a HAL, an FC link or a radio: a caller
 * fills cq_sensors_t each tick (as the `tick` golden vectors do) and receives the flight
 * controller's command, cq_fc_command_t, bit for bit with the reference.
 *
 * The stages run in their rate groups (scheduler.h): attitude estimate and impact sample
 * (attitude), altitude and N/E position estimates (control), the commander (slow), the
 * altitude and position controllers (control), the command (link). The attitude estimator
 * is the configured one (est.attitude_filter: 0 complementary, 1 Madgwick); with
 * external_attitude set, the estimator is skipped and the caller's roll, pitch, yaw and tilt
 * (an FC link's attitude) are used instead, the impact sample still taken; with fc_gate set,
 * the controllers also wait for the caller's fc_armed (the FC link reports it armed).
 *
 * The commander's commands (arm, takeoff_q16, goto_q16, ...) are called on fw->commander
 * between ticks, as the radio and the scripts do. Set-up stays in Python: the config
 * aggregates the stages' configs (sim_bridge.studies.ctwin.config_of of a Firmware).
 */
#ifndef COREQUAD_FIRMWARE_H
#define COREQUAD_FIRMWARE_H

#include <stdbool.h>
#include <stdint.h>

#include "commander.h"
#include "control.h"
#include "estimation.h"
#include "impact.h"
#include "madgwick.h"
#include "scheduler.h"

#define CQ_FW_COMPLEMENTARY 0 /* est.attitude_filter */
#define CQ_FW_MADGWICK 1

/* firmware.Sensors: Q16 SI units; a producer sets a *_new flag with each sample of a slow
 * sensor and the tick clears it once the sample is used */
typedef struct {
    int32_t p, q, r;    /* body rates, rad/s */
    int32_t ax, ay, az; /* specific force, m/s^2 FRD */
    bool acc_contact;   /* an FC link saw a contact force since the last GNSS fix */
    int32_t mag[3];
    bool mag_new;
    int32_t baro_z;
    bool baro_new;
    int32_t gnss_n, gnss_e, gnss_d, gnss_vn, gnss_ve, gnss_vd;
    int32_t gnss_ok;
    bool gnss_new;
    int32_t battery_v;
    uint32_t health;
    int64_t link_rx_us;
} cq_sensors_t;

/* firmware.FcCommand */
typedef struct {
    int32_t armed, mode, throttle, roll, pitch, yaw;
} cq_fc_command_t;

typedef struct {
    cq_sched_config_t sched;
    int32_t gravity; /* Q16 m/s^2, vehicle.gravity */
    int32_t attitude_filter; /* CQ_FW_COMPLEMENTARY or CQ_FW_MADGWICK */
    cq_comp_ahrs_config_t comp;
    cq_madgwick_ahrs_config_t madgwick;
    cq_impact_config_t impact;
    cq_altitude_filter_config_t altitude;
    cq_position_axis_config_t horizontal;
    cq_commander_config_t commander;
    cq_altitude_ctl_config_t alt_ctl;
    cq_position_ctl_config_t pos_ctl;
} cq_firmware_config_t;

typedef struct {
    cq_sched_t sched;
    uint64_t ticks; /* Scheduler.ticks */
    int32_t gravity;
    int32_t attitude_filter;
    cq_comp_ahrs_t comp;
    cq_madgwick_ahrs_t madgwick;
    bool external_attitude;          /* roll, pitch, yaw, tilt come from the caller */
    int32_t roll, pitch, yaw;        /* the attitude estimate */
    int32_t tilt[4];                 /* its (sin roll, cos roll, sin pitch, cos pitch) */
    bool fc_gate;  /* an FC link flies the command: control waits for fc_armed */
    bool fc_armed; /* the FC reports armed (the caller sets it each tick) */
    cq_impact_t impact;
    cq_altitude_filter_t altitude;
    cq_horizontal_filter_t horizontal;
    cq_commander_t commander;
    cq_altitude_ctl_t alt_ctl;
    cq_position_ctl_t pos_ctl;
    cq_cmd_state_t state;
    int32_t throttle, roll_sp, pitch_sp;
    cq_fc_command_t command;
} cq_firmware_t;

/* 0, or -1 for a config the reference refuses (schedule, estimator, GNSS delay) */
int cq_firmware_init(cq_firmware_t *fw, const cq_firmware_config_t *cfg);
/* sensors: firmware.Sensors, at 1 kHz (its *_new flags are cleared as the samples are
 * used); out: the command after this tick */
void cq_firmware_tick(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *sensors,
                      cq_fc_command_t *out);
/* The stages, as Firmware's methods (the tick calls them in its groups). */
void cq_firmware_estimate_attitude(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *m);
void cq_firmware_estimate_position(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *m);
void cq_firmware_decide(cq_firmware_t *fw, int64_t now_us, const cq_sensors_t *m);
void cq_firmware_control(cq_firmware_t *fw);
void cq_firmware_output(cq_firmware_t *fw);

#endif /* COREQUAD_FIRMWARE_H */
