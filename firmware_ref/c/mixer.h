/*
 * mixer.h - the X-quadcopter mixer of thesis appendix E (portable C99), the C twin of
 * firmware_ref/mixer.py, bit for bit: Q16 collective throttle and differential roll, pitch
 * and yaw commands in, four Q16 PWM ratios in [0, 1] out (motors as thesis eq. 3.11).
 *
 * What gives way when a motor would saturate (yaw first, then roll and pitch; the
 * collective at the top; the differential at the bottom) is described in mixer.py. Every
 * intermediate is an int32_t, for any int32_t inputs: commands beyond +-4096 (2^28 in Q16)
 * are first shifted right by the one count, 1 to 3, that brings the largest within it.
 * No state, no configuration.
 */
#ifndef COREQUAD_MIXER_H
#define COREQUAD_MIXER_H

#include <stdint.h>

void cq_mix(int32_t throttle, int32_t d_roll, int32_t d_pitch, int32_t d_yaw, int32_t out[4]);

#endif /* COREQUAD_MIXER_H */
