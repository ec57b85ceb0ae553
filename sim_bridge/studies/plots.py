"""Figures of a SIL run and of the CoR sweep (the thesis's figures 4.6–4.7, 4.10–4.12).

matplotlib draws off-screen (the Agg backend): no display is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

if TYPE_CHECKING:
    from sim_bridge.runs.sil import SilResult

__all__ = ["plot_cor_sweep", "plot_run", "plot_sweep"]

THESIS_COR_BAND = (0.5, 0.6)
EXPERIMENT_COR = 0.556  # MiniCoRe, thesis figure 4.13


def plot_run(result: SilResult, path: Path) -> Path:
    """The 3-D path with its setpoint (fig. 4.6), X/Y/Z against time (fig. 4.7) and, when
    the run hit an obstacle, position and velocity around the first contact with the
    contact interval shaded (fig. 4.10–4.11)."""
    s = result.series
    has_contact = bool(result.contacts)
    rows = 3 if has_contact else 2
    fig = plt.figure(figsize=(11, 3.6 * rows))
    ax3 = fig.add_subplot(rows, 2, 1, projection="3d")
    ax3.plot(s["x"], s["y"], -s["z"], label="flown", lw=1.2)
    ax3.plot(s["sp_x"], s["sp_y"], -s["sp_z"], "--", label="setpoint", lw=0.9)
    ax3.set_xlabel("X north (m)")
    ax3.set_ylabel("Y east (m)")
    ax3.set_zlabel("height (m)")
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_title(f"{result.scenario.name}: path")
    ax = fig.add_subplot(rows, 2, 2)
    for name, label in (("x", "X"), ("y", "Y"), ("z", "Z")):
        (line,) = ax.plot(s["t"], s[name], label=label, lw=1.1)
        ax.plot(s["t"], s["sp_" + name], "--", color=line.get_color(), lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("position (m), NED")
    ax.legend(fontsize=8)
    ax.set_title("position (solid) and setpoint (dashed)")
    ax = fig.add_subplot(rows, 2, 3)
    for name in ("roll", "pitch"):
        ax.plot(s["t"], [v * 57.2958 for v in s[name]], label=name, lw=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("angle (°)")
    ax.legend(fontsize=8)
    ax.set_title("attitude")
    ax = fig.add_subplot(rows, 2, 4)
    ax.plot(s["t"], s["throttle"], label="collective", lw=1.0)
    ax2 = ax.twinx()
    ax2.plot(s["t"], s["battery_v"], color="tab:red", lw=0.8, label="battery")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("throttle (PWM ratio)")
    ax2.set_ylabel("battery (V)", color="tab:red")
    ax.set_title("throttle and battery")
    if has_contact:
        c = result.contacts[0]
        t0 = c.t_start_s - 1.0
        t1 = (c.t_end_s or c.t_start_s) + 1.5
        sel = (s["t"] >= t0) & (s["t"] <= t1)
        for col, (name, label) in enumerate((("x", "X (m)"), ("vx", "X velocity (m/s)"))):
            ax = fig.add_subplot(rows, 2, 5 + col)
            ax.plot(s["t"][sel], s[name][sel], lw=1.2)
            ax.axvspan(c.t_start_s, c.t_end_s or c.t_start_s, color="tab:purple", alpha=0.25,
                       label="contact")  # fmt: skip
            if name == "x":
                ax.axhline(c.x_start_m, color="gray", ls=":", lw=0.8,
                           label=f"contact starts at X = {c.x_start_m:.2f} m")  # fmt: skip
            ax.set_xlabel("t (s)")
            ax.set_ylabel(label)
            ax.legend(fontsize=8)
            ax.set_title("the first impact" if col == 0 else "CoG velocity through the impact")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_cor_sweep(rows: Sequence[dict], path: Path, title: str = "") -> Path:
    """CoR against impact speed, with the thesis band 0.5–0.6 and the experiment's 0.556
    (thesis figures 4.12, 4.20). ``rows`` are sweep rows; several series are told apart by
    their ``label`` key."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.axhspan(*THESIS_COR_BAND, color="tab:green", alpha=0.15, label="thesis simulations 0.5–0.6")
    ax.axhline(EXPERIMENT_COR, color="tab:green", ls="--", lw=1, label="MiniCoRe experiment 0.556")
    labels = sorted({r.get("label", "") for r in rows})
    top = 1.05
    for label in labels:
        pts = sorted((r["impact_speed_mps"], r["cor"]) for r in rows
                     if r.get("label", "") == label and r["cor"] is not None)  # fmt: skip
        if pts:
            ax.plot(*zip(*pts, strict=True), "o-", ms=4, label=label or "CoR")
            top = max(top, 1.05 * max(c for _, c in pts))  # a CoR above 1 stays in view
    ax.set_xlabel("impact speed (m/s)")
    ax.set_ylabel("coefficient of restitution |v_out| / |v_in|")
    ax.set_ylim(0, top)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "coefficient of restitution against impact speed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_sweep(rows: Sequence[dict], path: Path) -> Path:
    """The plot of ``corequad-sim sweep cor``: the runs that flew (rows without an error),
    titled with the contact set and variant when the sweep has one of each."""
    title = "CoR against impact speed: wall scenario"
    if len({r["label"] for r in rows}) == 1:
        title += f" ({rows[0]['contact_set']} set, {rows[0]['contact_variant']})"
    return plot_cor_sweep([r for r in rows if r["error"] is None], path, title)
