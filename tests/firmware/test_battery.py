"""The Li-Po state-of-charge curve behind TELEMETRY's battery_percent (firmware_ref.battery)."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from firmware_ref import battery as bt


def test_the_charts_points_are_met_exactly():
    for mv, pct in bt.CELL_CURVE_MV:
        assert bt.cell_percent(mv) == pct
    assert bt.cell_percent(4350) == 100  # a freshly charged HV-ish cell: full, not above
    assert bt.cell_percent(3000) == 0  # below the knee: empty, never negative


def test_between_points_linear_and_rounded_half_up():
    assert bt.cell_percent(3860) == 58  # 3.85 → 55, 3.87 → 60: halfway is 57.5
    assert bt.cell_percent(3440) == 3  # 3.27 → 0, 3.61 → 5: 170/340 of 5 = 2.5 → 3
    assert bt.cell_percent(3439) == 2


def test_a_2s_pack_at_the_thesis_thresholds():
    # cmd.battery_low_v 6.8 V and cmd.battery_critical_v 6.4 V on the thesis's 2S pack:
    # 3.40 and 3.20 V a cell, past the curve's knee: 2 % and empty
    assert bt.pack_percent(6800, 2) == 2
    assert bt.pack_percent(6400, 2) == 0
    assert bt.pack_percent(8400, 2) == 100
    assert bt.pack_percent(7700, 2) == 55 and bt.pack_percent(7680, 2) == 50  # 3.85, 3.84 V
    assert bt.pack_percent(0, 2) == bt.UNKNOWN_PERCENT  # no reading, no sensor
    assert bt.pack_percent(7400, 0) == bt.UNKNOWN_PERCENT  # batt.source 0: no model


@given(st.integers(2500, 4500), st.integers(2500, 4500))
def test_more_voltage_never_reads_less_charge(a, b):
    lo, hi = sorted((a, b))
    assert 0 <= bt.cell_percent(lo) <= bt.cell_percent(hi) <= 100


@given(st.integers(1, 6), st.integers(1, 30_000))
def test_a_pack_reads_as_its_average_cell(cells, pack_mv):
    assert bt.pack_percent(pack_mv, cells) == bt.cell_percent(pack_mv // cells)
