"""Identify the contact parameters from a measured coefficient of restitution
(``corequad-sim fit contact``).

The thesis chose table 4.6 by trial and error against the MiniCoRe impact experiments
(CoR 0.556, §4.2.8). Here the damping D (optionally the spring ratio K and exponent n) is
found by least squares: the wall scenario of :mod:`sim_bridge.world.scenarios` is flown at each
approach speed with the controller active, and ``scipy.optimize.least_squares`` (trust
region reflective, with bounds) drives the residuals ``CoR_model(speed) − CoR_measured`` to
their least sum of squares.

How one evaluation is flown
---------------------------
Sensors: noisy (thesis table 4.1) with a fixed seed by default. Nothing before the first
touch depends on the contact parameters, so for a fixed seed every evaluation flies exactly
the same approach and hits the wall in the same state; the residuals are then a deterministic
and, in the parameters, smooth function (the CoR moves by ~0.1 per unit of D while the
1 kHz tick at which the contact is seen to end adds steps of about 0.002), which is what a
least-squares solver needs. Noisy rather than truth sensors because the fitted set is used,
and judged, in noisy runs (``sil`` and ``sweep`` default to them), the thesis's own CoR came
from its noisy simulations and the MiniCoRe numbers from a real drone: the noise changes
the approach (impact speed and pitch) and so the CoR the model gives at a commanded speed,
and the fit should see the same approach as the runs it calibrates. How much the result
depends on the seed is measured by refitting with other seeds (``--seed``; docs/results.md);
``--sensors truth`` fits against exact sensors instead.

Cost: the contact start time does not depend on the parameters either, so one flight per
speed against a wall that exerts no force (:func:`sim_bridge.studies.sweep.contact_start_time`)
finds it, and every run of an evaluation ends 0.3 s after it (1 s if the contact has not
ended by then; :func:`sim_bridge.studies.sweep.impact_window_run`): the CoR is the full run's, and
the crash that follows a lost impact, which can make the plant's state diverge, is never
flown. A contact that has not ended after 1 s counts as CoR 0 (the drone stays at the
wall). The speeds of one evaluation fly in parallel worker processes
(:func:`sim_bridge.studies.sweep.run_jobs`), and the tolerances are coarse (``xtol``/``ftol`` 1e-3):
the data's own misfit is far larger.

Uncertainty: from the Jacobian J at the optimum (forward differences with a relative step of
:data:`DIFF_STEP`, large enough to step over the tick quantisation), the covariance
``(JᵀJ)⁻¹·s²`` with ``s² = Σr²/(m − p)`` (m speeds, p parameters), σ the square roots of its
diagonal. With a constant measured CoR the residuals are dominated by the model's own trend
with speed, not by measurement noise, so σ says how tightly the speed range pins the
parameters given that misfit; it is not a confidence interval of the physical bumper.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from sim_bridge.studies.sweep import (
    WallJob,
    check_job,
    contact_start_time,
    default_workers,
    impact_window_run,
    run_jobs,
)
from sim_bridge.world.contact import CALIBRATED_FILE, CONTACT_SETS, VARIANTS, ContactParams

__all__ = [
    "BOUNDS",
    "DIFF_STEP",
    "FitError",
    "FitResult",
    "fit_contact",
    "format_report",
    "parse_fit",
    "write_calibrated",
]

#: Parameters the fit may free, with their bounds.
BOUNDS: dict[str, tuple[float, float]] = {
    "D": (0.0, 50.0),
    "K": (1.0e3, 1.0e6),
    "n": (1.0, 3.0),
}
DIFF_STEP = 0.1  # relative finite-difference step of the Jacobian
TOLERANCE = 1e-3  # xtol and ftol of least_squares
MAX_EVALUATIONS = 60


def _impact(arg: tuple[WallJob, float]) -> dict[str, Any]:
    return impact_window_run(*arg)


class FitError(ValueError):
    """The fit cannot be done: no contact at a speed, a run that diverged, bad data."""


def parse_fit(text: str) -> tuple[str, ...]:
    """``D``, ``D,K``, ``D,K,n`` (any order, each once) → the names in :data:`BOUNDS` order."""
    names = [p.strip() for p in text.split(",")]
    for name in names:
        if name not in BOUNDS:
            raise ValueError(f"fit parameter {name!r}: choose from {', '.join(BOUNDS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"fit parameters {text!r}: a parameter appears twice")
    return tuple(n for n in BOUNDS if n in names)


@dataclass
class FitResult:
    """The fitted parameters with their σ, the data and the residual per speed."""

    names: tuple[str, ...]
    values: dict[str, float]
    sigma: dict[str, float | None]
    start: dict[str, float]
    params: ContactParams
    base_set: str
    variant: str
    sensors: str
    seed: int
    speeds: list[float]
    target: list[float]
    cor: list[float]
    impact_speeds: list[float | None]
    residuals: list[float]
    rms_residual: float
    evaluations: int
    runs: int
    wall_time_s: float
    success: bool
    message: str
    at_bound: list[str] = field(default_factory=list)
    correlation: list[list[float]] | None = None

    def to_json(self, command: str = "") -> dict[str, Any]:
        """The record ``--write`` stores: the parameter set and the fit's provenance."""
        return {
            "set": "calibrated",
            "params": {
                "K": self.params.K,
                "D": self.params.D,
                "n": self.params.n,
                "mu_d": self.params.mu_d,
                "bumper_radius": self.params.bumper_radius,
                "v_slip": self.params.v_slip,
            },
            "fit": {
                "fitted": list(self.names),
                "values": self.values,
                "sigma": self.sigma,
                "start": self.start,
                "bounds": {n: list(BOUNDS[n]) for n in self.names},
                "correlation": self.correlation,
                "base_set": self.base_set,
                "variant": self.variant,
                "scenario": "wall",
                "sensors": self.sensors,
                "seed": self.seed,
                "speeds_mps": self.speeds,
                "target_cor": self.target,
                "model_cor": self.cor,
                "impact_speeds_mps": self.impact_speeds,
                "residuals": self.residuals,
                "rms_residual": self.rms_residual,
                "evaluations": self.evaluations,
                "runs": self.runs,
                "success": self.success,
                "message": self.message,
                "at_bound": self.at_bound,
            },
            "provenance": {
                "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "command": command,
                "corequad_version": _version(),
                "git_commit": _git_commit(),
                "wall_time_s": round(self.wall_time_s, 1),
            },
        }


def _git_commit() -> str | None:
    """The checkout's commit (with ``+dirty`` for uncommitted changes), if it is one."""
    import subprocess

    here = Path(__file__).parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        if head.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, timeout=5,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("corequad")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def fit_contact(
    target: float | Sequence[float],
    speeds: Sequence[float],
    fit: Sequence[str] = ("D",),
    base_set: str = "thesis",
    variant: str = "equations",
    sensors: str = "noisy",
    seed: int = 0,
    start: dict[str, float] | None = None,
    workers: int | None = None,
    log: Callable[[str], None] | None = None,
) -> FitResult:
    """Least-squares fit of the contact parameters ``fit`` so that the wall scenario's CoR
    matches ``target`` (one CoR for every speed, or one per speed) at the approach speeds.

    The parameters not fitted, and the starting values unless ``start`` gives them, come
    from ``CONTACT_SETS[base_set]``. ``log`` receives one line per evaluation.
    """
    t_begin = time.perf_counter()
    names = tuple(parse_fit(",".join(fit)))
    speeds = [float(v) for v in speeds]
    if not speeds:
        raise FitError("no speeds to fit")
    if isinstance(target, (int, float)):
        targets = [float(target)] * len(speeds)
    else:
        targets = [float(t) for t in target]
        if len(targets) != len(speeds):
            raise FitError(f"{len(targets)} measured CoR values for {len(speeds)} speeds")
    for t in targets:
        if not 0.0 <= t <= 1.0:
            raise FitError(f"measured CoR {t!r} is outside 0..1")
    if base_set not in CONTACT_SETS:
        raise FitError(f"unknown contact set {base_set!r}; choose from {', '.join(CONTACT_SETS)}")
    if variant not in VARIANTS:
        raise FitError(f"unknown contact variant {variant!r}; choose from {', '.join(VARIANTS)}")
    base = CONTACT_SETS[base_set]
    x0 = []
    for n in names:
        value = float((start or {}).get(n, getattr(base, n)))
        lo, hi = BOUNDS[n]
        x0.append(min(max(value, lo), hi))
    for name in start or {}:
        if name not in names:
            raise FitError(f"start value for {name!r}, which is not fitted")
    say = log or (lambda line: None)

    def job(x: Sequence[float], speed: float) -> WallJob:
        return WallJob(
            speed=speed,
            contact_set=base_set,
            contact_variant=variant,
            seed=seed,
            sensors=sensors,
            overrides=tuple((f"contact.{n}", float(v)) for n, v in zip(names, x, strict=True)),
        )

    for v in speeds:
        check_job(job(x0, v))
    workers = default_workers() if workers is None else workers
    runs = 0
    cache: dict[tuple[float, ...], list[dict[str, Any]]] = {}
    pool = None
    try:
        if workers > 1 and len(speeds) > 1:
            import multiprocessing

            pool = multiprocessing.Pool(min(workers, len(speeds)))

        def fly(fn, args: list[Any]) -> list[Any]:
            nonlocal runs
            runs += len(args)
            return run_jobs(fn, args, workers=workers, pool=pool)

        # where the contact starts at each speed: the same for any parameters
        starts = fly(contact_start_time, [job(x0, v) for v in speeds])
        missing = [v for v, t in zip(speeds, starts, strict=True) if t is None]
        if missing:
            raise FitError(
                "the drone never reaches the wall at " + ", ".join(f"{v:g} m/s" for v in missing)
            )
        n_eval = 0

        def evaluate(x: np.ndarray) -> list[dict[str, Any]]:
            key = tuple(float(v) for v in x)
            if key not in cache:
                args = [(job(key, v), t) for v, t in zip(speeds, starts, strict=True)]
                cache[key] = fly(_impact, args)
            return cache[key]

        def model_cor(rows: list[dict[str, Any]], x: Sequence[float]) -> np.ndarray:
            out = []
            for v, row in zip(speeds, rows, strict=True):
                if row["error"] is not None:
                    raise FitError(
                        f"the wall run at {v:g} m/s with "
                        + ", ".join(f"{n} = {a:.6g}" for n, a in zip(names, x, strict=True))
                        + f" failed: {row['error']}"
                    )
                out.append(0.0 if row["cor"] is None else row["cor"])  # no rebound
            return np.asarray(out)

        def residuals(x: np.ndarray) -> np.ndarray:
            nonlocal n_eval
            t = time.perf_counter()
            r = model_cor(evaluate(x), x) - np.asarray(targets)
            n_eval += 1
            values = ", ".join(f"{n} = {a:.6g}" for n, a in zip(names, x, strict=True))
            say(
                f"fit contact: evaluation {n_eval}: {values}: rms residual "
                f"{math.sqrt(float(np.mean(r**2))):.4f} ({time.perf_counter() - t:.1f} s)"
            )
            return r

        lo = [BOUNDS[n][0] for n in names]
        hi = [BOUNDS[n][1] for n in names]
        scale = [abs(v) if v != 0 else 1.0 for v in x0]
        sol = least_squares(
            residuals,
            np.asarray(x0),
            bounds=(lo, hi),
            method="trf",
            x_scale=np.asarray(scale),
            diff_step=DIFF_STEP,
            xtol=TOLERANCE,
            ftol=TOLERANCE,
            max_nfev=MAX_EVALUATIONS,
        )
        best = [float(v) for v in sol.x]
        rows = evaluate(sol.x)
        cor = model_cor(rows, best)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    r = cor - np.asarray(targets)
    m, p = len(speeds), len(names)
    sigma: dict[str, float | None] = dict.fromkeys(names)
    correlation = None
    if m > p:
        jac = np.asarray(sol.jac, dtype=float)
        s2 = float(r @ r) / (m - p)
        cov = np.linalg.pinv(jac.T @ jac) * s2
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        sigma = {n: float(s) for n, s in zip(names, sd, strict=True)}
        if p > 1:
            with np.errstate(divide="ignore", invalid="ignore"):
                corr = cov / np.outer(sd, sd)
            correlation = [[round(float(c), 4) for c in row] for row in np.nan_to_num(corr)]
    at_bound = [
        n for n, v in zip(names, best, strict=True) if v <= BOUNDS[n][0] or v >= BOUNDS[n][1]
    ]
    values = dict(zip(names, best, strict=True))
    return FitResult(
        names=names,
        values=values,
        sigma=sigma,
        start=dict(zip(names, x0, strict=True)),
        params=base.replace(**values),
        base_set=base_set,
        variant=variant,
        sensors=sensors,
        seed=seed,
        speeds=speeds,
        target=targets,
        cor=[float(c) for c in cor],
        impact_speeds=[row["impact_speed_mps"] for row in rows],
        residuals=[round(float(v), 6) for v in r],
        rms_residual=round(math.sqrt(float(np.mean(r**2))), 6),
        evaluations=n_eval,
        runs=runs,
        wall_time_s=time.perf_counter() - t_begin,
        success=bool(sol.success),
        message=str(sol.message),
        at_bound=at_bound,
        correlation=correlation,
    )


def write_calibrated(result: FitResult, path: Path | None = None, command: str = "") -> Path:
    """Store ``result`` as the ``calibrated`` contact set (JSON, see
    :data:`sim_bridge.world.contact.CALIBRATED_FILE`, the default) and load it into
    ``CONTACT_SETS`` of this process."""
    path = Path(CALIBRATED_FILE if path is None else path)
    path.write_text(json.dumps(result.to_json(command), indent=2) + "\n")
    if path == Path(CALIBRATED_FILE):
        CONTACT_SETS["calibrated"] = result.params
    return path


def format_report(result: FitResult) -> list[str]:
    """The fit as lines of text: values ± σ, the fixed parameters, the residual per speed."""
    fixed = [n for n in ("K", "D", "n", "mu_d") if n not in result.names]
    lines = [
        f"fit contact: {', '.join(result.names)} by least squares over "
        f"{len(result.speeds)} speeds (wall scenario, controller active, {result.sensors} "
        f"sensors, seed {result.seed}, {result.variant} variant)",
    ]
    for n in result.names:
        s = result.sigma[n]
        sd = f" ± {s:.3g}" if s is not None else " (no σ: not more speeds than parameters)"
        bound = "  (at its bound)" if n in result.at_bound else ""
        lines.append(f"  {n} = {result.values[n]:.5g}{sd}  (start {result.start[n]:g}){bound}")
    if result.correlation is not None:
        lines.append(f"  correlation {result.correlation}")
    lines.append(
        "  fixed from the "
        + result.base_set
        + " set: "
        + ", ".join(f"{n} = {getattr(result.params, n):g}" for n in fixed)
    )
    lines.append("  speed_mps  impact_speed_mps  cor     measured  residual")
    for v, vi, c, t, r in zip(
        result.speeds, result.impact_speeds, result.cor, result.target, result.residuals,
        strict=True,
    ):  # fmt: skip
        vi_text = "" if vi is None else f"{vi:.3f}"
        lines.append(f"  {v:<9g}  {vi_text:<16}  {c:.4f}  {t:<8.4g}  {r:+.4f}")
    lines.append(
        f"  rms residual {result.rms_residual:.4f}; {result.evaluations} evaluations, "
        f"{result.runs} runs in {result.wall_time_s:.0f} s; {result.message}"
    )
    return lines


def stderr_log(line: str) -> None:
    sys.stderr.write(line + "\n")
    sys.stderr.flush()
