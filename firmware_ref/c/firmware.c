/*
 * firmware.c - the 1 kHz tick (firmware.h), the C twin of firmware_ref/firmware.py.
 */
#include "firmware.h"

#define BARO_FAULT ((uint32_t)CQ_HEALTH_BARO_FAULT)
#define IMPACT_BITS (CQ_IMPACT_DETECTED | CQ_ESTIMATOR_RESET)

enum { FAST, ATTITUDE, CONTROL, LINK, SLOW };

static void command_init(cq_fc_command_t *c) {
    c->armed = c->mode = c->throttle = 0;
    c->roll = c->pitch = c->yaw = 0;
}

int cq_firmware_init(cq_firmware_t *fw, const cq_firmware_config_t *cfg) {
    if (cfg->attitude_filter != CQ_FW_COMPLEMENTARY && cfg->attitude_filter != CQ_FW_MADGWICK)
        return -1;
    if (cq_sched_init(&fw->sched, &cfg->sched) != 0)
        return -1;
    if (cq_horizontal_filter_init(&fw->horizontal, &cfg->horizontal) != 0)
        return -1;
    fw->ticks = 0;
    fw->gravity = cfg->gravity;
    fw->attitude_filter = cfg->attitude_filter;
    cq_comp_ahrs_init(&fw->comp, &cfg->comp);
    cq_madgwick_ahrs_init(&fw->madgwick, &cfg->madgwick);
    fw->external_attitude = false;
    fw->fc_gate = fw->fc_armed = false;
    fw->roll = fw->pitch = fw->yaw = 0;
    cq_tilt(0, 0, fw->tilt);
    cq_impact_init(&fw->impact, &cfg->impact);
    cq_altitude_filter_init(&fw->altitude, &cfg->altitude);
    cq_commander_init(&fw->commander, &cfg->commander);
    cq_altitude_ctl_init(&fw->alt_ctl, &cfg->alt_ctl);
    cq_position_ctl_init(&fw->pos_ctl, &cfg->pos_ctl);
    fw->state.pos_n = fw->state.pos_e = fw->state.pos_d = 0;
    fw->state.vel_n = fw->state.vel_e = fw->state.vel_d = 0;
    fw->state.yaw = 0;
    fw->state.battery_v = 0;
    fw->state.health = 0;
    fw->state.gnss_ok = 0;
    fw->state.link_rx_us = CQ_LINK_NEVER;
    fw->state.thrust = 0;
    fw->throttle = fw->roll_sp = fw->pitch_sp = 0;
    command_init(&fw->command);
    return 0;
}

void cq_firmware_estimate_attitude(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *m) {
    const int32_t *mag = 0;
    int32_t out[3];
    (void)cq_impact_sample(&fw->impact, now_us, m->ax, m->ay, m->az);
    if (m->mag_new) {
        m->mag_new = false;
        mag = m->mag;
    }
    if (fw->external_attitude)
        return; /* the caller's estimate (an FC link's attitude) */
    if (fw->attitude_filter == CQ_FW_MADGWICK) {
        cq_madgwick_ahrs_update(&fw->madgwick, m->p, m->q, m->r, m->ax, m->ay, m->az, mag, out);
        cq_tilt(out[0], out[1], fw->tilt);
    } else {
        cq_comp_ahrs_update(&fw->comp, m->p, m->q, m->r, m->ax, m->ay, m->az, mag, out);
        fw->tilt[0] = fw->comp.attitude.tilt[0];
        fw->tilt[1] = fw->comp.attitude.tilt[1];
        fw->tilt[2] = fw->comp.attitude.tilt[2];
        fw->tilt[3] = fw->comp.attitude.tilt[3];
    }
    fw->roll = out[0];
    fw->pitch = out[1];
    fw->yaw = out[2];
}

void cq_firmware_estimate_position(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *m) {
    cq_cmd_state_t *st = &fw->state;
    int32_t acc[3], fix[2], vel[2], out[4];
    bool has_baro = false, has_fix = false, reconverging, reset = false;
    int32_t baro = 0;
    cq_accel_ned_tilt(fw->tilt, fw->yaw, m->ax, m->ay, m->az, fw->gravity, acc);
    if (cq_impact_began(&fw->impact)) /* the impact stopped the vertical motion */
        cq_altitude_filter_stop(&fw->altitude);
    reconverging = cq_impact_reconverging(&fw->impact, now_us);
    if (reconverging) /* the barometer leads */
        acc[2] = 0;
    if (m->baro_new) {
        has_baro = true;
        baro = m->baro_z;
        m->baro_new = false;
    }
    if (st->health & BARO_FAULT) { /* no barometer: the altitude from the GNSS fixes */
        has_baro = m->gnss_new && m->gnss_ok;
        baro = has_baro ? m->gnss_d : 0;
    }
    cq_altitude_filter_update(&fw->altitude, acc[2], has_baro, baro, reconverging);
    st->pos_d = fw->altitude.z;
    st->vel_d = fw->altitude.vz;
    if (m->gnss_new) {
        m->gnss_new = false;
        if (m->gnss_ok) {
            has_fix = true;
            fix[0] = m->gnss_n;
            fix[1] = m->gnss_e;
            vel[0] = m->gnss_vn;
            vel[1] = m->gnss_ve;
        }
    }
    if (has_fix && m->acc_contact) { /* a contact since the last fix: GNSS velocity */
        reset = true;
        m->acc_contact = false;
    }
    cq_horizontal_filter_update(&fw->horizontal, acc[0], acc[1], has_fix ? fix : 0,
                                has_fix ? vel : 0, reset, out);
    st->pos_n = out[0];
    st->pos_e = out[1];
    st->vel_n = out[2];
    st->vel_e = out[3];
    st->yaw = fw->yaw;
}

void cq_firmware_decide(cq_firmware_t *fw, int64_t now_us, const cq_sensors_t *m) {
    cq_cmd_state_t *st = &fw->state;
    st->battery_v = m->battery_v;
    st->health = (m->health & ~IMPACT_BITS) | cq_impact_faults(&fw->impact, now_us);
    st->gnss_ok = m->gnss_ok;
    st->link_rx_us = m->link_rx_us;
    st->thrust = fw->throttle;
    (void)cq_commander_update(&fw->commander, now_us, st);
}

void cq_firmware_control(cq_firmware_t *fw) {
    const cq_cmd_setpoint_t *sp = &fw->commander.sp;
    const cq_cmd_state_t *st = &fw->state;
    int32_t out[2];
    if (sp->motors_cut || !sp->motors_armed || (fw->fc_gate && !fw->fc_armed)) {
        cq_altitude_ctl_reset(&fw->alt_ctl);
        cq_position_ctl_reset(&fw->pos_ctl);
        fw->throttle = fw->roll_sp = fw->pitch_sp = 0;
        return;
    }
    fw->throttle = cq_altitude_ctl_update(&fw->alt_ctl, sp->pos_d, st->pos_d, true, st->vel_d,
                                          sp->vel_d);
    if (sp->xy_control) {
        cq_position_ctl_update(&fw->pos_ctl, sp->pos_n, sp->pos_e, st->pos_n, st->pos_e, st->yaw,
                               true, st->vel_n, st->vel_e, sp->vel_n, sp->vel_e, out);
        fw->roll_sp = out[0];
        fw->pitch_sp = out[1];
    } else {
        cq_position_ctl_reset(&fw->pos_ctl);
        fw->roll_sp = fw->pitch_sp = 0;
    }
}

void cq_firmware_output(cq_firmware_t *fw) {
    const cq_cmd_setpoint_t *sp = &fw->commander.sp;
    cq_fc_command_t *c = &fw->command;
    c->armed = sp->motors_armed;
    c->mode = sp->mode;
    c->throttle = fw->throttle;
#ifdef CQ_BREAK_FOR_TEST /* a deliberately wrong build: the tests must see it */
    c->throttle = fw->throttle + (fw->throttle > 0x8000 ? 1 : 0);
#endif
    c->roll = fw->roll_sp;
    c->pitch = fw->pitch_sp;
    c->yaw = sp->yaw;
}

void cq_firmware_tick(cq_firmware_t *fw, int64_t now_us, cq_sensors_t *sensors,
                      cq_fc_command_t *out) {
    bool due[CQ_SCHED_GROUPS];
    cq_sched_tick(&fw->sched, due);
    if (due[ATTITUDE])
        cq_firmware_estimate_attitude(fw, now_us, sensors);
    if (due[CONTROL])
        cq_firmware_estimate_position(fw, now_us, sensors);
    if (due[SLOW])
        cq_firmware_decide(fw, now_us, sensors);
    if (due[CONTROL])
        cq_firmware_control(fw);
    if (due[LINK])
        cq_firmware_output(fw);
    fw->ticks++;
    *out = fw->command;
}
