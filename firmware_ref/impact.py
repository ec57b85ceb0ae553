"""Impacts in the accelerometer, and how the position estimators ride them out.

A hard landing, a drop with the motors cut or a wall strike gives the accelerometer a spike
that no dead reckoning survives: it is brief (10–50 ms), far larger than thrust can make,
and often clipped at the IMU's range, so integrating it (or holding one sparse FC sample of
it for a whole poll period) leaves the altitude filter with a velocity of metres per second
that the drone does not have. The barometer then needs many seconds to pull the estimate
back, and the altitude controller flies on the wrong altitude meanwhile.

:class:`ImpactMonitor` looks at the accelerometer in the attitude group (500 Hz: a spike
lasts 10 ms or more, and an FC link's samples come at 10–25 Hz). A sample is an impact
when its specific force exceeds ``est.impact_acc`` (above the 3.3 g that full thrust gives
this drone) or reaches the IMU's range (the FC's, once its identification gave the
accelerometer scale: ±32767 LSB; an axis clipped there is at least that). Then, as the
estimators use it (:class:`firmware_ref.firmware.Firmware`):

- at the impact's first sample the altitude filter's vertical velocity is set to zero (the
  ground stopped whatever the filter believed; in a wall strike it was near zero anyway);
- from then until ``est.impact_reconverge_ms`` after the impact's last sample no vertical
  acceleration is integrated and the barometer's correction runs ``est.impact_boost`` times
  faster (the altitude filter's error dynamics at the same damping: 6 rad/s instead of 1,
  an error left at 2 % after a second). Not only the spike is
  left out: over MSP the FC's accelerometer arrives at 10–25 Hz, so a bounce's second touch
  of 2–3 g (below any impact threshold) is one sample held for 40–100 ms, a metre per second
  of error if integrated (``corequad-sim sil freefall``: 11 g, then 1.7 g and 3.1 g);
- the ``IMPACT_DETECTED`` health bit is set while impact samples come (and for
  ``est.impact_hold_ms`` after the last), ``ESTIMATOR_RESET`` while the estimate
  re-converges (each a health event in the SIL's metrics).

The horizontal filter is left to what it had: the FC links' contact gate keeps a sparse
sample's horizontal contact force out and has the next GNSS velocity taken whole
(``fc_link.ContactGate``); with the IMU at 1 kHz (``--fc inline``) the wall's impulse is
measured and integrated (coasting through it instead lost a 9 m/s drag-free wall strike).

Integer arithmetic only (a sum of three squares against a squared limit).
"""

from __future__ import annotations

from firmware_ref import fixed as fx
from firmware_ref.params import Params
from protocol.fleet import HEALTH_BITS

__all__ = ["ESTIMATOR_RESET", "IMPACT_DETECTED", "ImpactMonitor"]

IMPACT_DETECTED = HEALTH_BITS["IMPACT_DETECTED"]
ESTIMATOR_RESET = HEALTH_BITS["ESTIMATOR_RESET"]
_NEVER = -(1 << 62)
_UNKNOWN_RANGE2 = 1 << 126  # no clipping known: above any sum of three int32 squares


class ImpactMonitor:
    """Impact detection on the specific force, and the windows the estimators follow."""

    __slots__ = (
        "_clip2",
        "_hold_us",
        "_last_us",
        "_limit2",
        "_reconverge_us",
        "_started",
        "impacts",
    )

    def __init__(self, params: Params) -> None:
        limit = fx.from_float(params["est.impact_acc"])
        self._limit2 = limit * limit  # Q32 (m/s²)²: compared with a Q32 sum of squares
        self._hold_us = params["est.impact_hold_ms"] * 1000
        self._reconverge_us = params["est.impact_reconverge_ms"] * 1000
        self._clip2 = _UNKNOWN_RANGE2  # the IMU's range squared (Q32), when known
        self._last_us = _NEVER  # the latest impact sample
        self._started = False  # an impact began since the estimators last looked
        self.impacts = 0  # impacts seen (a run of impact samples counts once)

    def set_range(self, full_scale: int | None) -> None:
        """The accelerometer's range (Q16 m/s², the magnitude of a clipped axis), or None."""
        self._clip2 = _UNKNOWN_RANGE2 if full_scale is None else full_scale * full_scale

    def sample(self, now_us: int, ax: int, ay: int, az: int) -> bool:
        """One accelerometer sample (Q16 m/s², body axes); True if it is an impact: above
        ``est.impact_acc``, or as large as the IMU's range (an axis clipped at it is at
        least that; with any real IMU's range, 8 or 16 g, above 4 g anyway)."""
        m2 = ax * ax + ay * ay + az * az
        if m2 <= self._limit2 and m2 < self._clip2:
            return False
        if now_us - self._last_us > self._hold_us:
            self.impacts += 1
            self._started = True
        self._last_us = now_us
        return True

    def began(self) -> bool:
        """Whether an impact began since the last call (the estimators' reset cue)."""
        started, self._started = self._started, False
        return started

    def reconverging(self, now_us: int) -> bool:
        """Within ``est.impact_reconverge_ms`` of the last impact sample: no acceleration is
        integrated, the barometer's gains are raised."""
        return now_us - self._last_us <= self._reconverge_us

    def faults(self, now_us: int) -> int:
        """IMPACT_DETECTED within ``est.impact_hold_ms`` of the last impact sample,
        ESTIMATOR_RESET while re-converging."""
        since = now_us - self._last_us
        bits = ESTIMATOR_RESET if since <= self._reconverge_us else 0
        return bits | IMPACT_DETECTED if since <= self._hold_us else bits
