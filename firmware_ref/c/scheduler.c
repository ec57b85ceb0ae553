/* scheduler.c - see scheduler.h and firmware_ref/scheduler.py. */
#include "scheduler.h"

static int32_t gcd(int32_t a, int32_t b) {
    while (b != 0) {
        int32_t r = a % b;
        a = b;
        b = r;
    }
    return a;
}

int cq_sched_config(int32_t tick_hz, const int32_t rate_hz[CQ_SCHED_GROUPS],
                    cq_sched_config_t *cfg) {
    cq_sched_config_t c;
    int i;
    if (tick_hz <= 0 || 1000000 % tick_hz != 0) return -1;
    c.cycle = 1;
    for (i = 0; i < CQ_SCHED_GROUPS; i++) {
        int32_t rate = rate_hz[i], period;
        if (rate <= 0 || tick_hz % rate != 0) return -1;
        period = tick_hz / rate;
        c.period[i] = period;
        c.phase[i] = i % period;
        /* each period divides tick_hz, so their lcm does: no overflow */
        c.cycle = c.cycle / gcd(c.cycle, period) * period;
    }
    *cfg = c;
    return 0;
}

int cq_sched_init(cq_sched_t *s, const cq_sched_config_t *cfg) {
    int i;
    if (cfg->cycle < 1) return -1;
    for (i = 0; i < CQ_SCHED_GROUPS; i++) {
        int32_t period = cfg->period[i], phase = cfg->phase[i];
        if (period < 1 || phase < 0 || phase >= period || cfg->cycle % period != 0) return -1;
    }
    s->cfg = *cfg;
    cq_sched_reset(s);
    return 0;
}

void cq_sched_reset(cq_sched_t *s) { s->slot = 0; }

void cq_sched_due(const cq_sched_t *s, uint64_t tick, bool out[CQ_SCHED_GROUPS]) {
    int i;
    for (i = 0; i < CQ_SCHED_GROUPS; i++)
        out[i] = tick % (uint64_t)s->cfg.period[i] == (uint64_t)s->cfg.phase[i];
}

void cq_sched_tick(cq_sched_t *s, bool out[CQ_SCHED_GROUPS]) {
    int i;
    int32_t slot = s->slot;
    for (i = 0; i < CQ_SCHED_GROUPS; i++) out[i] = slot % s->cfg.period[i] == s->cfg.phase[i];
    s->slot = slot + 1 < s->cfg.cycle ? slot + 1 : 0;
}
