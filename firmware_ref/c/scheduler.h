/*
 * scheduler.h - the rate groups of the 1 kHz tick (portable C99), the C twin of
 * firmware_ref/scheduler.py as firmware_ref/firmware.py's Firmware uses it: which of the
 * groups fast, attitude, control, link and slow (firmware.STAGE_GROUPS, in that order) run
 * on a tick.
 *
 * A group runs every period = sched.tick_hz / sched.<group>_hz ticks, on the ticks
 * k = phase (mod period), its phase being its index in the group list modulo its period;
 * the whole schedule repeats every cycle ticks, the least common multiple of the periods.
 * The config holds those integers: from Python (sim_bridge.studies.ctwin.config_of of a
 * Scheduler, the set-up the reference does), or from the rates by cq_sched_config, the
 * Scheduler's own derivation and checks. The state is the tick's slot in the cycle, so
 * the count never overflows however long the drone flies.
 */
#ifndef COREQUAD_SCHEDULER_H
#define COREQUAD_SCHEDULER_H

#include <stdbool.h>
#include <stdint.h>

#define CQ_SCHED_GROUPS 5 /* fast, attitude, control, link, slow */

typedef struct {
    int32_t period[CQ_SCHED_GROUPS]; /* ticks between two runs of the group */
    int32_t phase[CQ_SCHED_GROUPS];  /* the first tick it runs on, 0 <= phase < period */
    int32_t cycle;                   /* the least common multiple of the periods */
} cq_sched_config_t;

typedef struct {
    cq_sched_config_t cfg;
    int32_t slot; /* the next tick's number modulo cycle */
} cq_sched_t;

/* The config of a tick_hz tick with the groups' rates (Scheduler.__init__ with the five
 * groups): 0, or -1 where the reference raises ValueError (tick_hz not positive or not a
 * whole number of microseconds, a rate not positive or not dividing tick_hz). */
int cq_sched_config(int32_t tick_hz, const int32_t rate_hz[CQ_SCHED_GROUPS],
                    cq_sched_config_t *cfg);
/* 0, or -1 (nothing changed) for a config that is not a schedule: a period below 1, a
 * phase outside [0, period), a cycle below 1 or not a multiple of every period */
int cq_sched_init(cq_sched_t *s, const cq_sched_config_t *cfg);
void cq_sched_reset(cq_sched_t *s); /* the next tick is tick 0 */
/* which groups run on tick number tick (Scheduler.due of each group) */
void cq_sched_due(const cq_sched_t *s, uint64_t tick, bool out[CQ_SCHED_GROUPS]);
/* the groups due on the next tick (Firmware.tick's row of its _due table); then the tick
 * count advances */
void cq_sched_tick(cq_sched_t *s, bool out[CQ_SCHED_GROUPS]);

#endif /* COREQUAD_SCHEDULER_H */
