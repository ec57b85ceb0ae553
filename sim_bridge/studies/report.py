"""``corequad-sim report thesis``: the thesis reproduction page (docs/results.md) from one
command.

Every configuration the page reports is a :class:`Run` with each setting pinned (sensors,
flight controller, contact set and variant, plant model, seed, noise scale, overrides), so
the page does not depend on any default. The runs fly in worker processes; the plant-level
studies (the level contact fit, the stiff-solver reference, the rigid-body energy check) run
in this one. The page is printed and written, with the commit it was made at. ``quick``
flies a reduced set (short square, two wall speeds) with the same page structure, for the
test.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import platform
import re
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_ref.commander import Mode

__all__ = ["Run", "build_page", "fly", "report_runs", "thesis_report"]

THESIS_WINDOW_FROM_S = 40.0  # the thesis's square error counts from t = 40 s (§4.2.6)
COR_BAND = (0.5, 0.6)  # thesis simulations above 2 m/s (figures 4.12, 4.20)
EXPERIMENT_COR = 0.556


@dataclass(frozen=True)
class Run:
    """One SIL flight of the page, every setting explicit."""

    key: str
    scenario: str
    speed: float = 2.0
    sensors: str = "noisy"
    fc: str = "inline"
    seed: int = 0
    noise_scale: float = 1.0
    contact_set: str = "calibrated"
    contact_variant: str = "equations"
    overrides: tuple[tuple[str, Any], ...] = ()
    duration_s: float | None = None
    plot: str | None = None  # write the run's plot to this path
    stiff: bool = False  # also fly the impact with the stiff solver (see fly)

    @property
    def settings(self) -> dict[str, Any]:
        """The overrides with the plant model pinned (rigid unless the run says)."""
        return {"plant.model": "rigid", **dict(self.overrides)}

    def describe(self) -> str:
        """The configuration as the CLI would take it."""
        parts = [f"sil {self.scenario}"]
        if self.scenario == "wall":
            parts.append(f"--speed {self.speed:g}")
        parts += [f"--sensors {self.sensors}", f"--fc {self.fc}", f"--seed {self.seed}"]
        if self.noise_scale != 1.0:
            parts.append(f"--noise-scale {self.noise_scale:g}")
        parts += [f"--contact-set {self.contact_set}", f"--contact-variant {self.contact_variant}"]
        parts += [f"--set {k}={v}" for k, v in self.settings.items()]
        if self.duration_s is not None:
            parts.append(f"--duration {self.duration_s:g}")
        return " ".join(parts)


STIFF_LEAD_S = 0.5  # the stiff solver takes over this long before the first touch
STIFF_AFTER_S = 1.0  # ... and the run ends this long after it


def fly(run: Run) -> dict[str, Any]:
    """Fly ``run``; its metrics, and for a mission the tracking also from t ≥ 40 s. A
    ``stiff`` run is flown twice: with RK4, then the same flight with every tick solved by
    Radau from ``STIFF_LEAD_S`` before the first touch (the flight before it is RK4's in
    both, bit for bit) to ``STIFF_AFTER_S`` after; metrics ``rk4`` and ``radau``."""
    if run.stiff:
        first = _fly_one(dataclasses.replace(run, stiff=False))["metrics"]
        t_c = first["contact_start_s"]
        if t_c is None:
            return {"key": run.key, "metrics": {"rk4": first, "radau": None}}
        stiff = dataclasses.replace(
            run, stiff=False, duration_s=t_c + STIFF_AFTER_S,
            overrides=(*run.overrides, ("plant.integrator", "radau"),
                       ("plant.integrator_from_s", round(t_c - STIFF_LEAD_S, 3))),
        )  # fmt: skip
        return {"key": run.key, "metrics": {"rk4": first, "radau": _fly_one(stiff)["metrics"]}}
    return _fly_one(run)


def _fly_one(run: Run) -> dict[str, Any]:
    from sim_bridge.runs.metrics import tracking_metrics
    from sim_bridge.runs.sil import SilConfig
    from sim_bridge.runs.sil import run as sil_run

    result = sil_run(
        SilConfig(
            scenario=run.scenario,
            seed=run.seed,
            duration_s=run.duration_s,
            sensors=run.sensors,
            fc=run.fc,
            speed=run.speed,
            noise_scale=run.noise_scale,
            overrides=run.settings,
            contact_set=run.contact_set,
            contact_variant=run.contact_variant,
        )
    )
    metrics = dict(result.metrics)
    metrics["contact_start_s"] = result.contacts[0].t_start_s if result.contacts else None
    series = result.series
    if "tracking" in result.scenario.metrics:
        mission = series["mode"] == int(Mode.MISSION)
        if mission.any():
            t0 = float(series["t"][mission][0])
            late = dataclasses.replace(result.scenario, settle_s=THESIS_WINDOW_FROM_S - t0)
            w = tracking_metrics(series, result.contacts, late, None)
            metrics["tracking_error_t40_m"] = w["tracking_error_m"]
            metrics["setpoint_error_t40_m"] = w["setpoint_error_m"]
            metrics["tracking_error_max_t40_m"] = w["tracking_error_max_m"]
    if run.plot:
        from sim_bridge.studies.plots import plot_run

        Path(run.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_run(result, Path(run.plot))
    return {"key": run.key, "metrics": metrics}


# -- the runs of the page -----------------------------------------------------------------------


def report_runs(quick: bool = False, img: str = "docs/img") -> list[Run]:
    """Every SIL flight the page reports (``quick``: a reduced set for the test)."""
    sq = dict(scenario="square", duration_s=45.0 if quick else None)
    runs = [
        Run("square", **sq, plot=None if quick else f"{img}/square.png"),
        Run("square_noise2", **sq, noise_scale=2.0),
        Run("square_truth", **sq, sensors="truth"),
        Run("square_alpha_0998", **sq, overrides=(("est.comp_alpha", 0.998),)),
        Run("wall_2", "wall", 2.0, plot=None if quick else f"{img}/wall-2.png"),
    ]
    if not quick:
        runs += [
            Run("square_no_drag", **sq, overrides=(("plant.drag_n_per_mps", 0.0),)),
            Run("square_thesis_plant", **sq, overrides=(("plant.model", "thesis"),)),
        ]
        runs += [Run(f"square_seed{s}", **sq, seed=s) for s in (1, 2, 3)]
        runs += [Run(f"square_noise2_seed{s}", **sq, seed=s, noise_scale=2.0) for s in (1, 2, 3)]
        runs += [
            Run("square_alpha_098", **sq, overrides=(("est.comp_alpha", 0.98),)),
            Run("square_no_gnss_vel", **sq, overrides=(("est.pos_k_gnss_vel", 0.0),)),
            Run("square_chips_virtual", **sq, sensors="chips", fc="virtual"),
            Run("wall_9", "wall", 9.0, plot=f"{img}/wall-9.png"),
            Run("wall_9_truth", "wall", 9.0, sensors="truth"),
            Run("wall_9_no_drag", "wall", 9.0, overrides=(("plant.drag_n_per_mps", 0.0),)),
            Run("wall_5_thesis_plant", "wall", 5.0, overrides=(("plant.model", "thesis"),)),
            Run("wall_2_chips_virtual", "wall", 2.0, sensors="chips", fc="virtual"),
        ]
        runs += [Run(f"stiff_{cs}_{v:g}", "wall", v, contact_set=cs, stiff=True)
                 for cs in ("calibrated", "thesis") for v in (2.0, 4.5)]  # fmt: skip
    for v in sweep_speeds(quick):
        runs.append(Run(f"cor_cal_{v:g}", "wall", v))
        runs.append(Run(f"cor_thesis_{v:g}", "wall", v, contact_set="thesis"))
        if not quick:
            nodrag = (("plant.drag_n_per_mps", 0.0),)
            runs.append(Run(f"cor_cal_nodrag_{v:g}", "wall", v, overrides=nodrag))
            runs.append(
                Run(
                    f"cor_listing_{v:g}",
                    "wall",
                    v,
                    contact_set="thesis",
                    contact_variant="thesis_listing",
                )
            )
    return runs


def sweep_speeds(quick: bool) -> list[float]:
    return [2.0, 5.0] if quick else [0.5 * k for k in range(1, 11)]


# -- the plant-level studies ----------------------------------------------------------------


def _elastic_energy_change(model: str, attitude_deg: tuple[float, float, float]) -> float:
    """Relative change of the total energy in an elastic (D = 0), frictionless wall impact
    of a motorless, drag-free drone at ``attitude_deg`` flying at 3 m/s, over 0.3 s."""
    from sim_bridge.world.contact import ContactModel, ContactParams, Plane
    from sim_bridge.world.plant import Plant, PlantParams

    params = PlantParams(ground=False, drag_n_per_mps=0.0, model=model, substep_lambda_h=0.1)
    wall = ContactModel([Plane(1.0, 0.0, 0.0, -10.0)], ContactParams(D=0.0, mu_d=0.0), housing=None)
    phi, theta, psi = (math.radians(a) for a in attitude_deg)
    plant = Plant(params, contact=wall, state=[phi, 0, theta, 0, psi, 0, 9.8, 3.0, 0, 0, -2, 0])

    def energy() -> float:
        return plant.kinetic_energy() - params.mass * params.gravity * plant.position()[2]

    e0 = energy()
    for _ in range(300):
        plant.step((0.0,) * 4, 1e-3)
    return energy() / e0 - 1.0


def plant_studies(quick: bool) -> dict[str, Any]:
    """The level contact fit, the stiff-solver reference and the energy check."""
    from sim_bridge.studies.fit import fit_contact, format_report
    from sim_bridge.studies.stiff import closed_loop_impact

    speeds = [2.0, 5.0] if quick else [2.0 + 0.5 * k for k in range(7)]
    fit = fit_contact(EXPERIMENT_COR, speeds, compare=() if quick else (0.5, 0.6))
    stiff = []
    cases = [(2.0, 0.0)] if quick else [(2.0, 0.0), (4.5, 0.0), (4.5, -4.0)]
    for cs in ("calibrated", "thesis"):
        for v, pitch in cases:
            a, b = (closed_loop_impact(v, cs, i, pitch_deg=pitch) for i in ("rk4", "radau"))
            stiff.append((cs, v, pitch, a, b))
    attitudes = (
        [(0.0, -19.4, 20.0)]
        if quick
        else [(0.0, -8.5, 5.0), (0.0, -19.4, 20.0), (10.0, 25.0, -40.0)]
    )
    energy = [
        (a, _elastic_energy_change("rigid", a), _elastic_energy_change("thesis", a))
        for a in attitudes
    ]
    # the fit's own wall time is no result: the page must come out the same on every run
    lines = [re.sub(r" runs in [0-9.]+ s;", " runs;", line) for line in format_report(fit)]
    return {"fit": fit, "fit_lines": lines, "stiff": stiff, "energy": energy}


# -- the page -----------------------------------------------------------------------------------


def _f(value: Any, spec: str = ".3f") -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    text = format(value, spec)
    if text.startswith("-") and not text.strip("-0.e%"):
        text = text[1:]  # −0.0: a sign that rounded away
    return text


def _commit() -> str:
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return f"{sha}{' (with uncommitted changes)' if dirty else ''}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def build_page(
    runs: Sequence[Run],
    results: dict[str, dict[str, Any]],
    studies: dict[str, Any],
    quick: bool,
    command: str,
    img: str = "img",
    commit: str | None = None,
) -> str:
    """The markdown page from the runs' metrics and the plant studies; ``commit`` the
    checkout's commit as taken before the runs wrote their figures (default: now)."""
    by = {r.key: r for r in runs}
    m = {k: v["metrics"] for k, v in results.items()}
    L: list[str] = []
    add = L.append
    add("# Thesis reproduction: the simulation results of chapter 4")
    add("")
    add(
        f"Generated by `{command}` at commit {commit or _commit()} on "
        f"{_dt.date.today().isoformat()} (Python {platform.python_version()})"
        f"{', quick mode: a reduced set of runs' if quick else ''}. Every number on this page "
        "comes from one of the runs listed with it, each with its whole configuration; the "
        "command prints the page it writes. Nothing here was tuned by hand to match the "
        "thesis; where a number misses, the page says by how much."
    )
    add("")
    base = by["square"]
    add(
        "Unless a run says otherwise: sensors `noisy` (thesis table 4.1's noise and delay, "
        "and the NAV-PVT velocity's own noise), flight controller `inline` (the thesis's "
        "attitude cascade in the firmware's tick), contact set `calibrated`, variant "
        "`equations`, plant model `rigid`, seed 0. For example the square: "
        f"`corequad-sim {base.describe()}`."
    )
    add("")
    # -- summary
    sq, sq2 = m["square"], m["square_noise2"]
    speeds = sweep_speeds(quick)
    cal = [m[f"cor_cal_{v:g}"] for v in speeds]
    above = [c for v, c in zip(speeds, cal, strict=True) if v >= 2.0]
    cors = [c["cor"] for c in above if c["cor"] is not None]
    inside = bool(cors) and all(COR_BAND[0] <= c <= COR_BAND[1] for c in cors)
    speed_err = max(abs(c["impact_speed_mps"] / v - 1.0) for v, c in zip(speeds, cal, strict=True))
    pitch_max = max(abs(c["approach_pitch_deg"]) for c in cal)
    thesis_cors = [m[f"cor_thesis_{v:g}"]["cor"] for v in speeds if v >= 2.0]
    noise_gain = sq2["tracking_error_t40_m"] / sq["tracking_error_t40_m"] - 1.0
    add("## Summary")
    add("")
    rows = [
        [
            "square path, mean distance to the path, t ≥ 40 s (§4.2.6)",
            "0.2314 m",
            f"{_f(sq['tracking_error_t40_m'], '.4f')} m",
            "meets"
            if sq["tracking_error_t40_m"] <= 0.2314
            else f"misses by {sq['tracking_error_t40_m'] - 0.2314:+.4f} m",
        ],
        [
            "the same with doubled noise",
            "0.2949 m (+27 %)",
            f"{_f(sq2['tracking_error_t40_m'], '.4f')} m ({noise_gain:+.1%})",
            "see the square",
        ],
        [
            "contact start, wall at X = 10 m (§4.2.8)",
            "9.88 m",
            f"{min(c['contact_start_x_m'] for c in cal):.4f}–"
            f"{max(c['contact_start_x_m'] for c in cal):.4f} m",
            "",
        ],
        [
            "impact speed, level approach",
            "0.5–5 m/s",
            f"within {speed_err:.1%} of the commanded",
            "",
        ],
        [
            "approach pitch at 5 m/s",
            "about −4°",
            f"{m[f'cor_cal_{speeds[-1]:g}']['approach_pitch_deg']:.1f}° "
            f"(at most {pitch_max:.1f}° from level)",
            "",
        ],
        [
            "CoR above 2 m/s, calibrated set (level fit to 0.556)",
            "0.5–0.6",
            f"{min(cors):.3f}–{max(cors):.3f}" if cors else "–",
            "inside" if inside else "outside",
        ],
        [
            "CoR above 2 m/s, table 4.6 as printed (D = 8)",
            "0.5–0.6",
            f"{min(thesis_cors):.3f}–{max(thesis_cors):.3f}",
            "the printed D misses",
        ],
    ]
    L += _table(["result", "thesis", "here", ""], rows)
    add("")
    # -- square
    add("## Square path (thesis figures 4.6–4.7)")
    add("")
    if not quick:
        add(f"![square path]({img}/square.png)")
        add("")
    add(
        "- **distance to the path**: the mean distance from the drone's true position to the "
        "polyline through the waypoints (how far it strays from the route; the thesis's "
        '"path tracking").'
    )
    add(
        "- **distance to the setpoint**: the mean distance to the moving setpoint (the route "
        "as a function of time); it adds the lag along the route."
    )
    add(
        "- **windows**: from 5 s after the mission starts to its end, and from t = 40 s to its "
        "end (the thesis's window; its drone started in free fall)."
    )
    add("- **max**: the largest distance to the path in the t ≥ 40 s window.")
    add("")
    keys = ["square", "square_noise2", "square_truth"]
    if not quick:
        keys += [f"square_seed{s}" for s in (1, 2, 3)]
        keys += [f"square_noise2_seed{s}" for s in (1, 2, 3)] + ["square_chips_virtual"]
    rows = []
    for k in keys:
        r, mm = by[k], m[k]
        rows.append(
            [
                k,
                f"`{_delta(r)}`",
                _f(mm["tracking_error_m"], ".4f"),
                _f(mm["setpoint_error_m"], ".4f"),
                _f(mm.get("tracking_error_t40_m"), ".4f"),
                _f(mm.get("setpoint_error_t40_m"), ".4f"),
                _f(mm.get("tracking_error_max_t40_m"), ".3f"),
                _f(mm["mission_complete"]),
            ]
        )
    L += _table(
        [
            "run",
            "configuration (besides the defaults above)",
            "path, +5 s (m)",
            "setpoint, +5 s (m)",
            "path, t ≥ 40 s (m)",
            "setpoint, t ≥ 40 s (m)",
            "max (m)",
            "mission complete",
        ],
        rows,
    )
    add("")
    add(
        f"Doubling the noise changes the distance to the path by {noise_gain:+.1%} (thesis "
        f"+27 %). With exact sensors it is {m['square_truth']['tracking_error_t40_m']:.4f} m, "
        f"{m['square_truth']['tracking_error_t40_m'] / sq['tracking_error_t40_m']:.0%} of the "
        "noisy value: most of the error is the deterministic response of table 4.5's P-only "
        "position loop at the corners, which the noise barely adds to."
    )
    if not quick:
        cv = m["square_chips_virtual"]
        add("")
        add(
            "Flown byte for byte through the virtual chips and the virtual F411 the distance "
            f"is {_f(cv['tracking_error_t40_m'], '.4f')} m: there the attitude the position "
            "loop flies on is the virtual F411's (Betaflight's estimator), not the firmware's "
            "filter, which the α departure below shows to matter."
        )
    add("")
    # -- the impact at 2 m/s
    w2 = m["wall_2"]
    add("## The impact at 2 m/s (thesis figures 4.10–4.11)")
    add("")
    add(f"`corequad-sim {by['wall_2'].describe()}`")
    add("")
    if not quick:
        add(f"![wall impact at 2 m/s]({img}/wall-2.png)")
        add("")
    rows = [
        [
            "contact start (CoG X at the tick of the first touch)",
            f"{w2['contact_start_x_m']:.4f} m",
        ],
        ["impact speed (CoG X velocity at the first touch)", f"{w2['impact_speed_mps']:.3f} m/s"],
        ["approach pitch (at the first touch)", f"{w2['approach_pitch_deg']:.2f}°"],
        ["CoR (−v_out/v_in of the CoG's X velocity)", _f(w2["cor"], ".4f")],
        [
            "contact duration (first to last tick touching)",
            _f(w2["impact_duration_s"], ".3f") + " s",
        ],
        ["peak contact force", f"{w2['peak_contact_force_n']:.1f} N"],
        ["deepest bumper penetration", f"{1000 * w2['max_penetration_m']:.1f} mm"],
        ["housing touched (penetration past the 40 mm bumper radius)", _f(w2["housing_contact"])],
        [
            "control kept (upright, airborne, back near the wall's setpoint 5 s later)",
            _f(w2["control_kept"]),
        ],
    ]
    L += _table(["metric", "value"], rows)
    add("")
    # -- the sweep
    add("## CoR over 0.5–5 m/s (thesis figures 4.12, 4.20)")
    add("")
    add(
        "The wall scenario's run-up ramps the setpoint's speed at 0.5 m/s² and holds it 15 s "
        "before the wall, so the drone arrives at the commanded speed, at the steady tilt "
        "that balances the rotor drag, atan(c·v/(m·g)). Columns: **impact** the measured "
        "speed, **pitch** the approach pitch, **CoR** −v_out/v_in, **pen** the deepest "
        "bumper penetration, **housing** whether the stiff contact past the bumper radius "
        "acted, **force** the peak contact force, **kept** control kept; `thesis` is table "
        "4.6 as printed (D = 8), `listing` the same set with the appendix F listing's "
        "variant, `no drag` the calibrated set in the thesis's drag-free plant "
        "(`--set plant.drag_n_per_mps=0`)."
    )
    add("")
    if not quick:
        add(f"![CoR against impact speed]({img}/cor-sweep.png)")
        add("")
    rows = []
    for v in speeds:
        c, t = m[f"cor_cal_{v:g}"], m[f"cor_thesis_{v:g}"]
        n = m.get(f"cor_cal_nodrag_{v:g}") or dict.fromkeys(c)
        lst = m.get(f"cor_listing_{v:g}")
        rows.append(
            [
                f"{v:g}",
                f"{c['impact_speed_mps']:.3f}",
                f"{c['approach_pitch_deg']:.1f}",
                _f(c["cor"], ".4f"),
                _f(1000 * c["max_penetration_m"], ".1f"),
                _f(c["housing_contact"]),
                f"{c['peak_contact_force_n']:.1f}",
                _f(c["control_kept"]),
                _f(t["cor"], ".4f"),
                _f(lst["cor"], ".4f") if lst else "–",
                _f(n["impact_speed_mps"], ".3f"),
                _f(n["approach_pitch_deg"], ".1f"),
                _f(n["cor"], ".4f"),
            ]
        )
    L += _table(
        [
            "commanded (m/s)",
            "impact (m/s)",
            "pitch (°)",
            "CoR",
            "pen (mm)",
            "housing",
            "force (N)",
            "kept",
            "CoR thesis",
            "CoR listing",
            "no drag: impact",
            "no drag: pitch",
            "no drag: CoR",
        ],
        rows,
    )
    add("")
    add(
        f"Above 2 m/s the calibrated set's CoR is {min(cors):.3f}–{max(cors):.3f}, "
        f"{'inside' if inside else 'not inside'} the thesis's 0.5–0.6; every impact speed is "
        f"within {speed_err:.1%} of the commanded one and every approach pitch within "
        f"{pitch_max:.1f}° of level. Table 4.6's D = 8 with the equations gives "
        f"{min(thesis_cors):.3f}–{max(thesis_cors):.3f}: the printed damping is far more "
        "than the bumper's (the listing variant reaches the band only through its "
        "defects, see `sim_bridge/world/contact.py`)."
    )
    lost = [f"{v:g}" for v, c in zip(speeds, cal, strict=True) if not c["control_kept"]]
    housing = [f"{v:g}" for v, c in zip(speeds, cal, strict=True) if c["housing_contact"]]
    add("")
    add(
        (
            "Control is kept after every impact"
            if not lost
            else "Control is kept after every impact except at " + ", ".join(lost) + " m/s"
        )
        + " (the thesis: lost only above 5 m/s). The housing touches the wall "
        + (f"from {housing[0]} m/s on" if housing else "at no speed")
        + " (the bumpers "
        "compressed past their 40 mm radius; Gazebo showed the housing touching at 5 m/s, "
        "figure 4.19), and the peak force jumps with it."
    )
    add("")
    # -- the fit
    fit = studies["fit"]
    add("## The calibrated set: D fitted on level impacts")
    add("")
    add(
        "`corequad-sim fit contact --cor 0.556 --speeds 2:5:0.5` (the shipped set is this fit, "
        "written with `--write`; `sim_bridge/world/contact_calibrated.json` keeps its "
        "provenance). A level, head-on impact of the plant at each speed, hover thrust, no "
        "controller, so the parameters describe the bumper and not the approach. `pen_mm` is "
        "the deepest penetration, `peak_n` the peak force, `dcor/dD` the sensitivity; σ is "
        "from the Jacobian at the optimum. CoR values alone fix only D·K^(−1/3), so K stays "
        "table 4.6's."
    )
    add("")
    add("```")
    L += studies["fit_lines"]
    add("```")
    add("")
    from sim_bridge.world.contact import CONTACT_SETS

    shipped = CONTACT_SETS["calibrated"].D
    if abs(fit.values["D"] - shipped) < 5e-4:
        why = "the same fit"
    elif quick:
        why = "quick mode fits fewer speeds"
    else:
        why = "they differ: the model changed since the set was written; rerun with --write"
    add(
        f"Fitted here: D = {fit.values['D']:.4f}. The shipped set, which the flown runs use: "
        f"D = {shipped:.4f} ({why})."
    )
    add("")
    # -- the stiff reference
    add("## RK4 at 1 kHz against a stiff variable-step solver (the thesis's ode15s)")
    add("")
    add(
        "`sim_bridge.studies.stiff.closed_loop_impact`: a drone 5 cm before the touch, level "
        "or held 4° nose down (the SIL's approach, where the thrust holds the bumpers on the "
        "wall and their friction sticks), "
        "an attitude PD loop at 1 kHz and an altitude loop at 50 Hz on the true state, each "
        "command held through its tick (zero-order hold); once with the plant's RK4 (1 kHz, "
        "substeps while touching), once with every tick solved by Radau (rtol 1e-9). "
        "Duration from the CoG crossing the touch position inwards to outwards, "
        "interpolated in the tick."
    )
    add("")
    rows = []
    for cs, v, pitch, a, b in studies["stiff"]:
        rows.append(
            [
                cs,
                f"{v:g}",
                f"{pitch:g}",
                f"{a.cor:.5f}",
                f"{b.cor:.5f}",
                f"{a.peak_force_n:.2f}",
                f"{b.peak_force_n:.2f}",
                f"{1000 * a.duration_s:.3f}",
                f"{1000 * b.duration_s:.3f}",
                f"{_largest_difference(a, b):.1e}",
                f"{1000 * a.max_penetration_m:.1f}",
            ]
        )
    L += _table(
        [
            "set",
            "speed (m/s)",
            "pitch (°)",
            "CoR RK4",
            "CoR Radau",
            "force RK4 (N)",
            "force Radau (N)",
            "duration RK4 (ms)",
            "duration Radau (ms)",
            "largest relative difference",
            "pen (mm)",
        ],
        rows,
    )
    add("")
    add(
        "While touching, RK4's substeps cover the contact's fastest rate: the normal force's, "
        "and while a bumper's contact point sticks on the wall its smoothed friction's "
        "(μ·N/v_slip on the point's effective mass, up to ~1e5/s); a substep in which a "
        "second contact begins is cut at the onset (the plant's module docstring). "
        "Counting the normal force alone put the pitched impacts' peak force 2.8–3.4 % above "
        "Radau's."
    )
    add("")
    if not quick:
        add(
            "The same with the firmware in the loop: the SIL's wall run (`--fc inline`, noisy "
            "sensors) flown with RK4, then again with every tick solved by Radau from "
            f"{STIFF_LEAD_S:g} s before the first touch (`--set plant.integrator=radau --set "
            "plant.integrator_from_s=T`; the flight before is the same RK4 flight), the "
            "firmware's commands held through each 1 ms tick. The SIL's contact duration "
            "counts whole ticks (1 ms)."
        )
        add("")
        rows = []
        for cs in ("calibrated", "thesis"):
            for v in (2.0, 4.5):
                a, b = m[f"stiff_{cs}_{v:g}"]["rk4"], m[f"stiff_{cs}_{v:g}"]["radau"] or {}
                rows.append([cs, f"{v:g}", _f(a["cor"], ".5f"), _f(b.get("cor"), ".5f"),
                             _f(a["peak_contact_force_n"], ".2f"),
                             _f(b.get("peak_contact_force_n"), ".2f"),
                             _f(a["impact_duration_s"], ".3f"),
                             _f(b.get("impact_duration_s"), ".3f"),
                             _f(1000 * a["max_penetration_m"], ".1f")])  # fmt: skip
        L += _table(["set", "speed (m/s)", "CoR RK4", "CoR Radau", "force RK4 (N)",
                     "force Radau (N)", "duration RK4 (s)", "duration Radau (s)", "pen (mm)"],
                    rows)  # fmt: skip
        add("")
        diffs = {"cor": 0.0, "peak_contact_force_n": 0.0}
        for cs in ("calibrated", "thesis"):
            for v in (2.0, 4.5):
                a, b = m[f"stiff_{cs}_{v:g}"]["rk4"], m[f"stiff_{cs}_{v:g}"]["radau"]
                if b is not None:
                    for name in diffs:
                        diffs[name] = max(diffs[name], abs(a[name] / b[name] - 1.0))
        add(
            f"Largest relative difference: CoR {diffs['cor']:.2%}, peak force "
            f"{diffs['peak_contact_force_n']:.2%}."
            + (
                ""
                if diffs["peak_contact_force_n"] <= 0.01
                else " The peak force misses the 1 % the issue asks for."
            )
        )
        add("")
        # -- 9 m/s
        add("## What happens at 9 m/s")
        add("")
        rows = []
        for k in ("wall_9", "wall_9_truth", "wall_9_no_drag"):
            mm = m[k]
            rows.append(
                [
                    k,
                    f"`{_delta(by[k])}`",
                    _f(mm["impact_speed_mps"], ".3f"),
                    _f(mm["approach_pitch_deg"], ".1f"),
                    _f(mm["cor"], ".3f"),
                    _f(mm["control_kept"]),
                    _f(mm.get("contact_start_s"), ".2f"),
                    _f(mm.get("tumble_time_s"), ".2f"),
                    _f(mm.get("crash_time_s"), ".2f"),
                    mm.get("crash_reason", "") or "–",
                ]
            )
        L += _table(
            [
                "run",
                "configuration",
                "impact (m/s)",
                "pitch (°)",
                "CoR",
                "kept",
                "contact at (s)",
                "tumbled at (s)",
                "crashed at (s)",
                "why",
            ],
            rows,
        )
        add("")
        add(f"![the 9 m/s run]({img}/wall-9.png)")
        add("")
        w9 = m["wall_9"]
        lost = "kept" if w9["control_kept"] else "lost"
        t_lost = w9.get("tumble_time_s") or w9.get("crash_time_s")
        when = ""
        if not w9["control_kept"] and t_lost is not None and w9["contact_start_s"] is not None:
            when = " after the impact" if t_lost >= w9["contact_start_s"] else " before it"
        add(
            "The thesis reports −36° of approach pitch at 9 m/s and control lost after the "
            f"impact. Here the approach is settled at {_f(w9['approach_pitch_deg'], '.1f')}° "
            f"(the drag tilt), the drone hits at {_f(w9['impact_speed_mps'], '.2f')} m/s, and "
            f"control is {lost}{when} (`control_kept`: upright, airborne and back near the "
            "setpoint 5 s after the impact; tumbled: roll or pitch past 80°)."
        )
        add("")
    # -- departures
    add("## Departures from the thesis, each with the run that shows its effect")
    add("")
    dep = [("square", "this project"), ("square_alpha_0998", "α = 0.998 (1 s)")]
    if not quick:
        dep += [
            ("square_alpha_098", "α = 0.98, the thesis's"),
            ("square_no_drag", "no drag, the thesis's plant"),
            ("square_thesis_plant", "eq. 3.5's plant (Euler rates as body rates)"),
            ("square_no_gnss_vel", "no GNSS velocity in the horizontal filter"),
        ]
    rows = [
        [
            label,
            f"`{_delta(by[k])}`",
            _f(m[k].get("tracking_error_t40_m"), ".4f"),
            _f(m[k]["mission_complete"]),
            _f(m[k]["crashed"]),
        ]
        for k, label in dep
    ]
    L += _table(
        ["square", "configuration", "path, t ≥ 40 s (m)", "mission complete", "crashed"], rows
    )
    add("")
    add(
        "- **α (eq. 4.3) is 0.99995, not 0.98**: at 500 Hz a 40 s time constant. A faster "
        "filter pulls the tilt estimate towards the accelerometer's apparent vertical, which "
        "in an acceleration is nearly body z (thrust plus a little drag), and hides the tilt "
        "from the position loop."
    )
    add(
        "- **Rotor drag 0.0278 N/(m/s)**: the Crazyflie 2.0's identified rotor drag scaled "
        "to this drone's hover tip speed (`sim_bridge/world/plant.py`, \"Aerodynamic "
        "drag\"); the thesis's plant had none. Without it an accelerometer cannot see a "
        "steady tilt at all. The sweep's `no drag` columns show its effect on the "
        "impact."
    )
    add(
        "- **The horizontal filter uses the GNSS velocity** (`est.pos_k_gnss_vel`): the "
        "receiver's NAV-PVT velocity damps the position loop, where the thesis derived "
        "velocity from the position corrections alone."
    )
    if not quick:

        def dist(key: str) -> str:
            run = m[key]
            value = run.get("tracking_error_t40_m")
            if value is not None:
                return f"{_f(value, '.4f')} m"
            if run.get("crashed"):
                return f"a crash at {_f(run.get('crash_time_s'), '.1f')} s"
            if run.get("tumbled"):
                return f"a tumble at {_f(run.get('tumble_time_s'), '.1f')} s"
            return "no distance (the mission was not flown past t = 40 s)"

        add("")
        add(
            f"Measured (distance to the path, t ≥ 40 s): {dist('square')} as "
            f"configured; {dist('square_alpha_0998')} with α = 0.998 and "
            f"{dist('square_alpha_098')} with the thesis's 0.98; "
            f"{dist('square_no_drag')} in the drag-free plant; "
            f"{dist('square_no_gnss_vel')} without the GNSS velocity; "
            f"{dist('square_thesis_plant')} in eq. 3.5's plant (near level the "
            "two plants agree; they part in tumbles and pitched impacts, below)."
        )
    add(
        "- **The plant is a rigid body** (Euler's equations, a quaternion); eq. 3.5 puts the "
        "Euler-angle rates where the body rates belong. Energy in an elastic (D = 0), "
        "frictionless wall impact of a motorless drone at 3 m/s, over 0.3 s:"
    )
    add("")
    rows = [
        [f"({a[0]:g}°, {a[1]:g}°, {a[2]:g}°)", f"{r:+.2e}", f"{t:+.2%}"]
        for a, r, t in studies["energy"]
    ]
    L += _table(
        ["attitude (roll, pitch, yaw)", "rigid body: energy change", "eq. 3.5: energy change"], rows
    )
    if not quick:
        t5, c5 = m["wall_5_thesis_plant"], m["cor_cal_5"]
        add("")
        add(
            f"At 5 m/s the wall impact gives CoR {_f(c5['cor'], '.4f')} (rigid) and "
            f"{_f(t5['cor'], '.4f')} (eq. 3.5's plant), control kept {_f(c5['control_kept'])} "
            f"and {_f(t5['control_kept'])}."
        )
    add("")
    return "\n".join(L) + "\n"


def _largest_difference(a: Any, b: Any) -> float:
    """The largest relative difference of CoR, peak force and duration between two runs."""
    return max(
        abs(a.cor / b.cor - 1.0),
        abs(a.peak_force_n / b.peak_force_n - 1.0),
        abs(a.duration_s / b.duration_s - 1.0),
    )


def _delta(run: Run) -> str:
    """The run's settings that differ from the page's defaults."""
    d = []
    if run.scenario == "wall":
        d.append(f"--speed {run.speed:g}")
    if run.sensors != "noisy":
        d.append(f"--sensors {run.sensors}")
    if run.fc != "inline":
        d.append(f"--fc {run.fc}")
    if run.seed:
        d.append(f"--seed {run.seed}")
    if run.noise_scale != 1.0:
        d.append(f"--noise-scale {run.noise_scale:g}")
    if run.contact_set != "calibrated":
        d.append(f"--contact-set {run.contact_set}")
    if run.contact_variant != "equations":
        d.append(f"--contact-variant {run.contact_variant}")
    d += [f"--set {k}={v}" for k, v in run.overrides]
    if run.duration_s is not None:
        d.append(f"--duration {run.duration_s:g}")
    return " ".join(d) or "(defaults)"


def thesis_report(
    out: Path,
    quick: bool = False,
    workers: int | None = None,
    command: str = "corequad-sim report thesis",
    progress: bool = False,
) -> str:
    """Fly every run, run the plant studies, write the page to ``out`` (its images beside it
    in ``img/``) and return it."""
    from sim_bridge.studies.sweep import Progress, run_jobs

    commit = _commit()  # before the runs write their figures into the checkout
    img_dir = out.parent / "img"
    runs = report_runs(quick, img=str(img_dir))
    bar = Progress(len(runs), "report thesis").start() if progress else None
    try:
        results = run_jobs(fly, runs, workers=workers, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    by_key = {r["key"]: r for r in results}
    studies = plant_studies(quick)
    if not quick:
        from sim_bridge.studies.plots import plot_cor_sweep

        rows = []
        for name, prefix in (
            ("calibrated", "cor_cal_"),
            ("thesis (D = 8)", "cor_thesis_"),
            ("calibrated, no drag", "cor_cal_nodrag_"),
            ("thesis, listing", "cor_listing_"),
        ):
            for v in sweep_speeds(quick):
                mm = by_key[f"{prefix}{v:g}"]["metrics"]
                if mm["cor"] is not None:
                    rows.append(
                        {
                            "label": name,
                            "impact_speed_mps": mm["impact_speed_mps"],
                            "cor": mm["cor"],
                        }
                    )
        plot_cor_sweep(rows, img_dir / "cor-sweep.png")
    page = build_page(runs, by_key, studies, quick, command, commit=commit)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return page
