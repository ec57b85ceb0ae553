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
"""

from __future__ import annotations

from firmware_ref import fixed as fx

__all__ = ["mix"]

ONE = fx.ONE
_FAST = 1 << 28  # |differential| bound of the fast path (far beyond any PID output)


def _span(a: int, b: int, c: int, d: int) -> tuple[int, int]:
    return min(a, b, c, d), max(a, b, c, d)


def mix(throttle: int, d_roll: int, d_pitch: int, d_yaw: int) -> tuple[int, int, int, int]:
    """Motor PWM ratios (m1, m2, m3, m4), Q16 in [0, 1], from a Q16 collective throttle and
    differential roll, pitch and yaw commands (appendix E), saturating as the module says."""
    t = 0 if throttle < 0 else ONE if throttle > ONE else throttle
    if -_FAST <= d_roll <= _FAST and -_FAST <= d_pitch <= _FAST and -_FAST <= d_yaw <= _FAST:
        # No sum can saturate int32 here, so the motors are plain sums; when all four are in
        # [0, 1] nothing gives way and this is the whole mix (the common case in flight).
        rp1, rp2 = d_roll + d_pitch, d_pitch - d_roll
        m1, m2, m3, m4 = t + rp1 + d_yaw, t + rp2 - d_yaw, t - rp1 + d_yaw, t - rp2 - d_yaw
        if 0 <= m1 <= ONE and 0 <= m2 <= ONE and 0 <= m3 <= ONE and 0 <= m4 <= ONE:
            return m1, m2, m3, m4
    rp1 = fx.add(d_roll, d_pitch)
    rp2 = fx.sub(d_pitch, d_roll)
    rp3 = fx.sub(0, rp1)
    rp4 = fx.sub(0, rp2)
    lo, hi = _span(fx.add(rp1, d_yaw), fx.sub(rp2, d_yaw), fx.add(rp3, d_yaw), fx.sub(rp4, d_yaw))
    if hi - lo > ONE:
        lo_rp, hi_rp = _span(rp1, rp2, rp3, rp4)
        s_rp = hi_rp - lo_rp
        if s_rp >= ONE:
            d_yaw = 0
            k = fx.div(ONE, s_rp)
            rp1, rp2, rp3, rp4 = fx.mul(rp1, k), fx.mul(rp2, k), fx.mul(rp3, k), fx.mul(rp4, k)
        else:
            d_yaw = fx.mul(d_yaw, fx.div(ONE - s_rp, (hi - lo) - s_rp))
    m1, m2, m3, m4 = fx.add(rp1, d_yaw), fx.sub(rp2, d_yaw), fx.add(rp3, d_yaw), fx.sub(rp4, d_yaw)
    lo, hi = _span(m1, m2, m3, m4)
    if t + hi > ONE:
        t = ONE - hi
    if t + lo < 0:
        k = fx.div(t, -lo)
        m1, m2, m3, m4 = fx.mul(m1, k), fx.mul(m2, k), fx.mul(m3, k), fx.mul(m4, k)
    return _clamp(t + m1), _clamp(t + m2), _clamp(t + m3), _clamp(t + m4)


def _clamp(m: int) -> int:
    # absorbs the rounding of the scalings above (at most a few LSB)
    return 0 if m < 0 else ONE if m > ONE else m
