"""Motor numbering: the thesis's and Betaflight's, and the map between them.

The thesis (eq. 3.11, appendix E) numbers an X quadcopter's motors m1 front-left, m2
front-right, m3 rear-right, m4 rear-left; the plant and the firmware's mixer use that order.
Betaflight's QUADX mixer (``mixerQuadX`` in ``flight/mixer_init.c``) numbers M1 rear-right,
M2 front-right, M3 rear-left, M4 front-left; MSP_MOTOR and SITL's servo packets use it.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["betaflight_to_thesis", "thesis_to_betaflight"]


def betaflight_to_thesis(motors_bf: Sequence[float]) -> tuple[float, float, float, float]:
    """Betaflight QUADX order (M1 rear-right, M2 front-right, M3 rear-left, M4 front-left) →
    thesis order (m1 front-left, m2 front-right, m3 rear-right, m4 rear-left)."""
    rr, fr, rl, fl = motors_bf
    return (fl, fr, rr, rl)


def thesis_to_betaflight(motors_thesis: Sequence[float]) -> tuple[float, float, float, float]:
    """The inverse of ``betaflight_to_thesis``."""
    fl, fr, rr, rl = motors_thesis
    return (rr, fr, rl, fl)
