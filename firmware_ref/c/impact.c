/* impact.c - see impact.h and firmware_ref/impact.py. */
#include "impact.h"

void cq_impact_init(cq_impact_t *m, const cq_impact_config_t *cfg) {
    m->cfg = *cfg;
    m->has_range = false;
    m->range = 0;
    m->last_us = CQ_IMPACT_NEVER;
    m->started = false;
    m->impacts = 0;
}

void cq_impact_set_range(cq_impact_t *m, bool has_range, int32_t full_scale) {
    m->has_range = has_range;
    m->range = has_range ? full_scale : 0;
}

static uint64_t square(int32_t a) { /* a^2 <= 2^62, also for INT32_MIN */
    uint64_t u = a < 0 ? (uint64_t)0 - (uint64_t)a : (uint64_t)a;
    return u * u;
}

bool cq_impact_sample(cq_impact_t *m, int64_t now_us, int32_t ax, int32_t ay, int32_t az) {
    /* three squares of int32 values: below 3 * 2^62, within uint64_t */
    uint64_t m2 = square(ax) + square(ay) + square(az);
    /* an axis clipped at the range has at least the range's square; a negative limit2
       (no square is) lets every sample through, as in the reference */
    bool below_limit = m->cfg.limit2 >= 0 && m2 <= (uint64_t)m->cfg.limit2;
    bool below_range = !m->has_range || m2 < square(m->range);
    if (below_limit && below_range)
        return false;
    if (now_us - m->last_us > m->cfg.hold_us) {
        m->impacts++;
        m->started = true;
    }
    m->last_us = now_us;
    return true;
}

bool cq_impact_began(cq_impact_t *m) {
    bool started = m->started;
    m->started = false;
    return started;
}

bool cq_impact_reconverging(const cq_impact_t *m, int64_t now_us) {
    return now_us - m->last_us <= m->cfg.reconverge_us;
}

uint32_t cq_impact_faults(const cq_impact_t *m, int64_t now_us) {
    int64_t since = now_us - m->last_us;
    uint32_t bits = since <= m->cfg.reconverge_us ? CQ_ESTIMATOR_RESET : 0;
    return since <= m->cfg.hold_us ? bits | CQ_IMPACT_DETECTED : bits;
}
