/*
 * impact.h - impact detection on the accelerometer (portable C99), the C twin of
 * firmware_ref/impact.py's ImpactMonitor, bit for bit: a sample is an impact when its
 * specific force exceeds est.impact_acc (a sum of three squares against a squared limit)
 * or when an axis is at the IMU's range once that is known; the monitor keeps the time of
 * the last impact sample, from which the estimators' windows follow (the reset cue, the
 * re-convergence window, the IMPACT_DETECTED and ESTIMATOR_RESET health bits).
 *
 * Set-up stays in Python: the config holds the squared limit (Q32 (m/s^2)^2) and the two
 * windows in microseconds, by the names of ImpactMonitor's attributes. Times are int64_t
 * microseconds within +-2^62; the samples are any int32_t (Q16 m/s^2): the sum of squares
 * is formed in uint64_t, where three squares of 2^31 fit.
 */
#ifndef COREQUAD_IMPACT_H
#define COREQUAD_IMPACT_H

#include <stdbool.h>
#include <stdint.h>

/* protocol.fleet.HEALTH_BITS */
#define CQ_IMPACT_DETECTED ((uint32_t)1 << 9)
#define CQ_ESTIMATOR_RESET ((uint32_t)1 << 14)
#define CQ_IMPACT_NEVER (-(INT64_C(1) << 62)) /* the last impact sample before any */

typedef struct {
    int64_t limit2;        /* Q32 (m/s^2)^2: est.impact_acc in Q16, squared */
    int64_t hold_us;       /* est.impact_hold_ms * 1000 */
    int64_t reconverge_us; /* est.impact_reconverge_ms * 1000 */
} cq_impact_config_t;

typedef struct {
    cq_impact_config_t cfg;
    bool has_range;   /* the IMU's range is known */
    int32_t range;    /* Q16 m/s^2, the magnitude of a clipped axis */
    int64_t last_us;  /* the latest impact sample */
    bool started;     /* an impact began since the estimators last looked */
    uint32_t impacts; /* impacts seen (a run of impact samples counts once), modulo 2^32 */
} cq_impact_t;

void cq_impact_init(cq_impact_t *m, const cq_impact_config_t *cfg);
/* the accelerometer's range (has_range), or none known (the reference's None) */
void cq_impact_set_range(cq_impact_t *m, bool has_range, int32_t full_scale);
/* one sample (Q16 m/s^2, body axes): true if it is an impact */
bool cq_impact_sample(cq_impact_t *m, int64_t now_us, int32_t ax, int32_t ay, int32_t az);
/* whether an impact began since the last call (the estimators' reset cue) */
bool cq_impact_began(cq_impact_t *m);
/* within est.impact_reconverge_ms of the last impact sample */
bool cq_impact_reconverging(const cq_impact_t *m, int64_t now_us);
/* CQ_IMPACT_DETECTED within est.impact_hold_ms of it, CQ_ESTIMATOR_RESET re-converging */
uint32_t cq_impact_faults(const cq_impact_t *m, int64_t now_us);

#endif /* COREQUAD_IMPACT_H */
