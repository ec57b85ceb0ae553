"""The X-quadcopter mixer of thesis appendix E, in fixed point.

Motors as thesis eq. 3.11 (seen from above, x forward): 1 front-left, 2 front-right,
3 rear-right, 4 rear-left; 1 and 3 spin one way, 2 and 4 the other (eq. 3.9: yaw torque
K_D·(m1 − m2 + m3 − m4)).

::

    m1 = T + Δroll + Δpitch + Δyaw        m2 = T − Δroll + Δpitch − Δyaw
    m3 = T − Δroll − Δpitch + Δyaw        m4 = T + Δroll − Δpitch − Δyaw

Outputs are PWM ratios in [0, 1] (Q16). What gives way when a motor would saturate:

1. **Yaw first, then roll and pitch.** If the differential parts span more than the whole
   range (max − min > 1), the yaw part is scaled down by k = (1 − s_rp)/(s − s_rp), where
   s and s_rp are the spans with and without yaw (the span is convex in k, so this always
   fits); if roll and pitch alone span more than 1, yaw is dropped and roll/pitch scaled
   to span exactly 1.
2. **Collective at the top.** If the highest motor exceeds 1, the throttle is lowered so
   that it reaches exactly 1: attitude authority is kept, thrust gives way.
3. **Differential at the bottom.** If the lowest motor would go below 0, the differential
   parts are scaled down so it reaches exactly 0: the throttle is never raised above what
   the altitude loop asked, so a drone idling on the ground cannot lift itself through its
   attitude loops.

Every intermediate is an int32, for any int32 inputs, as in the C twin ``c/mixer.c``:
commands beyond ±4096 (2^28 in Q16; no PID output comes near) are first scaled down by a
power of two, which keeps their ratios, and the mix of such commands is set by their ratios.
"""

from __future__ import annotations

from firmware_ref import fixed as fx

__all__ = ["mix"]

ONE = fx.ONE
_FAST = 1 << 28  # |differential| bound of every sum below (4096: far beyond any PID output)


def _span(a: int, b: int, c: int, d: int) -> tuple[int, int]:
    return min(a, b, c, d), max(a, b, c, d)


def _fit(d_roll: int, d_pitch: int, d_yaw: int) -> tuple[int, int, int]:
    """Differential commands beyond ±_FAST shifted right (floor) by the one count, 1 to 3,
    that brings the largest within it: their ratios are kept, and every sum of the mix then
    fits an int32 (C's ``int32_t``). Only a command beyond ±4096 (full PWM range 4096 times
    over) comes here; the mix of such commands is set by their ratios alone."""
    d_roll, d_pitch, d_yaw = fx.sat(d_roll), fx.sat(d_pitch), fx.sat(d_yaw)
    big = max(abs(d_roll), abs(d_pitch), abs(d_yaw))
    n = 1 if big <= 2 * _FAST else 2 if big <= 4 * _FAST else 3
    return d_roll >> n, d_pitch >> n, d_yaw >> n


def mix(throttle: int, d_roll: int, d_pitch: int, d_yaw: int) -> tuple[int, int, int, int]:
    """Motor PWM ratios (m1, m2, m3, m4), Q16 in [0, 1], from a Q16 collective throttle and
    differential roll, pitch and yaw commands (appendix E), saturating as the module says.

    Every intermediate is an int32 (the C twin ``c/mixer.c`` computes in ``int32_t``):
    commands beyond ±4096 are scaled down by a power of two first (``_fit``); within that,
    |roll ± pitch| ≤ 2^29, each motor's differential part is within ±3·2^28 and every span
    below 3·2^29, and the last sums are saturating.
    """
    t = 0 if throttle < 0 else ONE if throttle > ONE else throttle
    if not (-_FAST <= d_roll <= _FAST and -_FAST <= d_pitch <= _FAST and -_FAST <= d_yaw <= _FAST):
        d_roll, d_pitch, d_yaw = _fit(d_roll, d_pitch, d_yaw)
    rp1, rp2 = d_roll + d_pitch, d_pitch - d_roll
    m1, m2, m3, m4 = t + rp1 + d_yaw, t + rp2 - d_yaw, t - rp1 + d_yaw, t - rp2 - d_yaw
    if 0 <= m1 <= ONE and 0 <= m2 <= ONE and 0 <= m3 <= ONE and 0 <= m4 <= ONE:
        return m1, m2, m3, m4  # nothing gives way: the common case in flight
    rp3 = -rp1
    rp4 = -rp2
    lo, hi = _span(rp1 + d_yaw, rp2 - d_yaw, rp3 + d_yaw, rp4 - d_yaw)
    if hi - lo > ONE:
        lo_rp, hi_rp = _span(rp1, rp2, rp3, rp4)
        s_rp = hi_rp - lo_rp
        if s_rp >= ONE:
            d_yaw = 0
            k = fx.div(ONE, s_rp)
            rp1, rp2, rp3, rp4 = fx.mul(rp1, k), fx.mul(rp2, k), fx.mul(rp3, k), fx.mul(rp4, k)
        else:
            d_yaw = fx.mul(d_yaw, fx.div(ONE - s_rp, (hi - lo) - s_rp))
    m1, m2, m3, m4 = rp1 + d_yaw, rp2 - d_yaw, rp3 + d_yaw, rp4 - d_yaw
    lo, hi = _span(m1, m2, m3, m4)
    if t + hi > ONE:
        t = ONE - hi
    if t + lo < 0:
        k = fx.div(t, -lo)
        m1, m2, m3, m4 = fx.mul(m1, k), fx.mul(m2, k), fx.mul(m3, k), fx.mul(m4, k)
    add = fx.add
    return _clamp(add(t, m1)), _clamp(add(t, m2)), _clamp(add(t, m3)), _clamp(add(t, m4))


def _clamp(m: int) -> int:
    # absorbs the rounding of the scalings above (at most a few LSB)
    return 0 if m < 0 else ONE if m > ONE else m
