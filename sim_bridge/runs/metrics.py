"""What a SIL run measured: each scenario names the metrics it is judged by (``Scenario.metrics``)
and each is computed here from the run's 100 Hz series and its contact events."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from firmware_ref.commander import MISSIONS, Mode
from sim_bridge.runs.mission import mission_completed, waypoints_reached

__all__ = [
    "KEPT_WINDOW_S",
    "METRICS",
    "estimate_metrics",
    "freefall_metrics",
    "hover_metrics",
    "impact_metrics",
    "tracking_metrics",
]

KEPT_WINDOW_S = 5.0  # control is kept when the drone stays in hand this long after an impact
ESTIMATE_AFTER_S = 1.0  # the estimate's error is judged this long after a touchdown or impact


def _after(series: dict[str, np.ndarray], t0: float) -> np.ndarray:
    return series["t"] >= t0


def hover_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Altitude error statistics once the take-off has settled."""
    sel = _after(series, scenario.settle_s)
    if not sel.any():  # a run shorter than the settling time
        return {"altitude_error_rms_m": None, "altitude_error_max_m": None,
                "altitude_error_mean_m": None}  # fmt: skip
    err = series["z"][sel] - series["sp_z"][sel]
    return {
        "altitude_error_rms_m": round(float(np.sqrt(np.mean(err**2))), 4),
        "altitude_error_max_m": round(float(np.max(np.abs(err))), 4),
        "altitude_error_mean_m": round(float(np.mean(err)), 4),
    }


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (N×3) to the polyline ``path`` (M×3)."""
    best = np.full(len(points), np.inf)
    for a, b in itertools.pairwise(path):
        ab = b - a
        u = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        closest = a + u[:, None] * ab
        best = np.minimum(best, np.linalg.norm(points - closest, axis=1))
    return best


def tracking_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Tracking along the mission, from ``settle_s`` after it started to its end (mode
    MISSION): ``tracking_error_m`` is the mean distance to the path (the polyline through
    the waypoints: how far the drone strays from the route, the thesis's "path tracking"),
    ``setpoint_error_m`` the mean distance to the moving setpoint (the route as a function
    of time; it adds the lag behind the setpoint, which the thesis's drag-free plant and
    derivative-on-error PID did not have, see docs/results.md)."""
    mission = series["mode"] == int(Mode.MISSION)
    if not mission.any():
        return {"tracking_error_m": None, "tracking_error_max_m": None, "setpoint_error_m": None,
                "mission_time_s": 0.0, "mission_complete": False,
                "waypoints_reached": 0}  # fmt: skip
    t_start = series["t"][mission][0]
    sel = mission & _after(series, t_start + scenario.settle_s)
    pos = np.stack([series["x"][sel], series["y"][sel], series["z"][sel]], axis=1)
    sp = np.stack([series["sp_x"][sel], series["sp_y"][sel], series["sp_z"][sel]], axis=1)
    d = np.linalg.norm(pos - sp, axis=1)
    waypoints = next(args[0] for _, name, args in scenario.commands if name == "start_mission")
    path = np.asarray(MISSIONS[waypoints] if isinstance(waypoints, str) else waypoints, float)
    off_path = _distance_to_path(pos, path)
    if not len(off_path):  # the run ended before the mission settled
        return {"tracking_error_m": None, "tracking_error_max_m": None, "setpoint_error_m": None,
                "mission_time_s": round(float(series["t"][mission][-1] - t_start), 2),
                "mission_complete": False,
                "waypoints_reached": waypoints_reached(series)}  # fmt: skip
    return {
        "tracking_error_m": round(float(np.mean(off_path)), 4),
        "tracking_error_max_m": round(float(np.max(off_path)), 4),
        "setpoint_error_m": round(float(np.mean(d)), 4),
        "mission_time_s": round(float(series["t"][mission][-1] - t_start), 2),
        # completed by the mission itself, not ended by a goto that pre-empted it
        "mission_complete": mission_completed(series, scenario),
        "waypoints_reached": waypoints_reached(series),
    }


def impact_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """The first wall contact: where it began, how fast, how long, how hard, the CoR of the
    CoG's X velocity |v_out|/|v_in|, the approach pitch, and whether control was kept (for
    the ``KEPT_WINDOW_S`` after the impact the drone stayed upright, off the ground, within
    1 m of its altitude setpoint), the deepest bumper penetration of that contact
    (``max_penetration_m``) and whether the bumpers were compressed past their radius so
    that the stiff housing contact behind them engaged (``housing_contact``, see
    ``sim_bridge.world.contact``)."""
    if not contacts:
        return {"contact_start_x_m": None, "impact_speed_mps": None, "cor": None,
                "impact_duration_s": None, "peak_contact_force_n": None,
                "approach_pitch_deg": None, "control_kept": None, "contacts": 0,
                "max_penetration_m": None, "housing_contact": None}  # fmt: skip
    c = contacts[0]
    v_in = abs(c.v_in[0])
    cor = abs(c.v_out[0]) / v_in if c.v_out is not None and v_in > 0 else None
    t0 = c.t_end_s or c.t_start_s
    after = _after(series, t0) & (series["t"] <= t0 + KEPT_WINDOW_S)
    kept = (
        bool(
            np.all(np.abs(series["z"][after] - series["sp_z"][after]) < 1.0)
            and np.all(np.abs(series["roll"][after]) < math.radians(30))
            and np.all(np.abs(series["pitch"][after]) < math.radians(30))
            and np.all(series["z"][after] < -0.3)
        )
        if t0 + KEPT_WINDOW_S <= series["t"][-1]
        else None
    )
    return {
        "contact_start_x_m": round(c.x_start_m, 4),
        "impact_speed_mps": round(v_in, 4),
        "cor": None if cor is None else round(cor, 4),
        "impact_duration_s": None if c.t_end_s is None else round(c.t_end_s - c.t_start_s, 4),
        "peak_contact_force_n": round(c.peak_force_n, 3),
        "approach_pitch_deg": round(math.degrees(c.pitch_in_rad), 2),
        "control_kept": kept,
        "contacts": len(contacts),
        "max_penetration_m": round(c.max_penetration_m, 5),
        "housing_contact": c.housing,
    }


def freefall_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Fall height (of the landing gear), time and impact speed on the ground after the
    motors were cut, with the analytic fall through linear drag c for comparison:
    v(t) = v_T·(1 − e^(−t/τ)), τ = m/c, v_T = g·τ (without drag v = √(2gh))."""
    cut_t = next(t for t, name, _ in scenario.commands if name == "cut_motors")
    sel = _after(series, cut_t)
    z, vz, t = series["z"][sel], series["vz"][sel], series["t"][sel]
    h = -float(z[0]) - plant_params.gear_height_m
    i_hit = int(np.argmax(vz)) if len(vz) else 0
    g, m, c = plant_params.gravity, plant_params.mass, plant_params.drag_n_per_mps
    if c > 0:
        tau = m / c
        v_t = g * tau
        # time to fall h: h = v_T·(t − τ(1 − e^(−t/τ))), solved by Newton's method
        fall_t = math.sqrt(2 * h / g)
        for _ in range(30):
            e = math.exp(-fall_t / tau)
            fall_t -= (v_t * (fall_t - tau * (1 - e)) - h) / (v_t * (1 - e))
        v_analytic = v_t * (1 - math.exp(-fall_t / tau))
    else:
        v_analytic = math.sqrt(2 * g * max(h, 0.0))
    return {
        "fall_height_m": round(h, 3),
        "impact_speed_mps": round(float(vz[i_hit]), 3),
        "analytic_impact_speed_mps": round(v_analytic, 3),
        "fall_time_s": round(float(t[i_hit] - t[0]), 3),
        "no_drag_impact_speed_mps": round(math.sqrt(2 * g * max(h, 0.0)), 3),
    }


METRICS = {
    "hover": hover_metrics,
    "tracking": tracking_metrics,
    "impact": impact_metrics,
    "freefall": freefall_metrics,
}


def _estimate_error_at(series, t: float) -> float | None:
    """|estimated − true| altitude at time ``t`` (the estimate's zero is the resting CoG of
    the start), or None past the run's end."""
    k = int(np.searchsorted(series["t"], t))
    if k >= len(series["t"]):
        return None
    z0 = series["z"][0]
    return round(float(abs(series["est_z"][k] - (series["z"][k] - z0))), 4)


def estimate_metrics(series, contacts, airborne_m: float, touchdown_m: float) -> dict[str, Any]:
    """How the firmware's altitude estimate came through the run's hardest moments:
    ``touchdown_s``, the first time the drone, having been ``airborne_m`` up, is back within
    ``touchdown_m`` of its resting height; ``estimate_error_after_touchdown_m`` and (with a
    wall contact) ``estimate_error_after_impact_m``, the altitude estimate's error
    ``ESTIMATE_AFTER_S`` after each (issue 15: within 0.3 m)."""
    t, z = series["t"], series["z"]
    out: dict[str, Any] = {"touchdown_s": None, "estimate_error_after_touchdown_m": None}
    if len(t):
        height = z[0] - z  # up
        up = np.nonzero(height >= airborne_m)[0]
        if len(up):
            down = np.nonzero(height[up[0] :] <= touchdown_m)[0]
            if len(down):
                td = float(t[up[0] + down[0]])
                out["touchdown_s"] = round(td, 3)
                out["estimate_error_after_touchdown_m"] = _estimate_error_at(
                    series, td + ESTIMATE_AFTER_S
                )
    if contacts:
        out["estimate_error_after_impact_m"] = _estimate_error_at(
            series, contacts[0].t_start_s + ESTIMATE_AFTER_S
        )
    return out
