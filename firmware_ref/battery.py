"""The battery's state of charge from its voltage: the percent TELEMETRY reports.

The drone has a voltage and no current sensor (the thesis's 2S Li-Po pack, §2.3.7), so the
charge is read from the voltage per cell, along the resting-voltage curve of a Li-Po cell as
battery makers publish it (the widely copied table whose 0 % is 3.27 V, as in AMPOW's Li-Po
voltage chart, blog.ampow.com/lipo-voltage-chart: 4.20 V full, 3.85 V about half; the points
were not checked one by one against that page here). In flight the pack sags under load,
so the percent reads low while the motors draw and recovers at rest; the commander's
low-battery thresholds (``cmd.battery_low_v``, ``cmd.battery_critical_v``) stay in volts.

Betaflight does the same without a capacity: linear from ``vbatmincellvoltage`` (3.30 V) to
``vbatmaxcellvoltage`` (4.30 V) per cell (``calculateBatteryPercentageRemaining`` in
``src/main/sensors/battery.c``); a Li-Po's curve is flat in the middle, so a linear scale
reads 55 % at 3.85 V where the cell holds about half its charge, and 0 % above the curve's
knee. Integer arithmetic only, as the ESP32 runs it.
"""

from __future__ import annotations

__all__ = ["CELL_CURVE_MV", "UNKNOWN_PERCENT", "cell_percent", "pack_percent"]

UNKNOWN_PERCENT = 255  # TELEMETRY's "no battery model / no reading"

CELL_CURVE_MV: tuple[tuple[int, int], ...] = (
    (4200, 100), (4150, 95), (4110, 90), (4080, 85), (4020, 80), (3980, 75), (3950, 70),
    (3910, 65), (3870, 60), (3850, 55), (3840, 50), (3820, 45), (3800, 40), (3790, 35),
    (3770, 30), (3750, 25), (3730, 20), (3710, 15), (3690, 10), (3610, 5), (3270, 0),
)  # fmt: skip
"""(cell mV at rest, % charge), falling: the published table's points."""


def cell_percent(cell_mv: int) -> int:
    """The charge (0–100 %) of a Li-Po cell resting at ``cell_mv``: linear between the
    curve's points, rounded to the nearest percent; 100 above 4.20 V, 0 below 3.27 V."""
    top_mv, top_pct = CELL_CURVE_MV[0]
    if cell_mv >= top_mv:
        return top_pct
    for mv, pct in CELL_CURVE_MV[1:]:
        if cell_mv >= mv:
            span_mv, span_pct = top_mv - mv, top_pct - pct
            return pct + ((cell_mv - mv) * span_pct * 2 + span_mv) // (2 * span_mv)
        top_mv, top_pct = mv, pct
    return 0


def pack_percent(pack_mv: int, cells: int) -> int:
    """The charge of a pack of ``cells`` cells in series at ``pack_mv`` (the cells taken as
    balanced); :data:`UNKNOWN_PERCENT` for no reading (0 mV or less: none yet, or no
    sensor)."""
    if pack_mv <= 0 or cells <= 0:
        return UNKNOWN_PERCENT
    return cell_percent(pack_mv // cells)
