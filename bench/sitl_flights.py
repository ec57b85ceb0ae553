"""The SITL flights of docs/benchmarks.md: hover, square and demo against a stock Betaflight
SITL binary, each N times, beside the same scenario against the virtual F411 emulating the
same MSP generation (the peer: our model of Betaflight, flown by the same firmware).

Each SITL run is the whole user command, ``corequad-sim sil SCENARIO --fc betaflight-sitl
--sitl PATH --no-plot --json`` (it provisions SITL, starts it in a private network
namespace, flies, stops it); "process" is that command's wall time, "flight" the flight
loop's wall time per simulated second as the run reports it. The virtual runs are
deterministic, so once each. The ratio column is the SITL result over the virtual one
(hover: altitude RMS; square and demo: tracking error).

Targets (issue 12): hover RMS < 0.2 m; square complete with tracking < 0.3 m; demo hits the
wall, keeps control and lands; SITL's clock p99 within 0.95..1.05; flight wall/sim ≤ 1.1.

    python bench/sitl_flights.py --sitl obj/main/betaflight_SITL.elf [--runs 3]
        [--scenarios hover square demo]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

SCENARIOS = ("hover", "square", "demo")
VARIANT = {"4.5": "4.5", "master": "master-sitl"}
"""The virtual F411's ``--fc-variant`` for each SITL generation the run reports."""


def fly(args: list[str]) -> tuple[dict, float, int]:
    """Run ``corequad-sim sil ARGS --no-plot --json``; its metrics, wall time and status."""
    cmd = [sys.executable, "-m", "sim_bridge.cli", "sil", *args, "--no-plot", "--json"]
    t0 = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    try:
        metrics = json.loads(done.stdout)["metrics"]
    except (json.JSONDecodeError, KeyError):
        metrics = {"error": (done.stderr.strip().splitlines() or ["no output"])[-1]}
    return metrics, wall, done.returncode


def headline(scenario: str, m: dict) -> float | None:
    """The number a scenario is judged by (m)."""
    return m.get("altitude_error_rms_m") if scenario == "hover" else m.get("tracking_error_m")


def result(scenario: str, m: dict) -> str:
    if "error" in m:
        return f"failed: {m['error']}"
    if scenario == "hover":
        text = f"RMS {m['altitude_error_rms_m']:.3f} m, max {m['altitude_error_max_m']:.3f} m"
    else:
        text = f"tracking {m['tracking_error_m']:.3f} m, max {m['tracking_error_max_m']:.3f} m"
        text += f", {'complete' if m.get('mission_complete') else 'NOT complete'}"
        text += f" {m['mission_time_s']:.1f} s" if m.get("mission_complete") else ""
    if scenario == "demo" and m.get("contacts"):
        text += (f"; wall at X {m['contact_start_x_m']:.3f} m, {m['impact_speed_mps']:.2f} m/s,"
                 f" CoR {m['cor']:.3f}")  # fmt: skip
    flags = [name for name in ("control_kept", "landed") if m.get(name)]
    if m.get("crashed"):
        flags.append("CRASHED")
    return text + (", " + ", ".join(flags).replace("_", " ") if flags else "")


def meets(scenario: str, m: dict) -> bool:
    if "error" in m or m.get("crashed") or not m.get("reached_setpoint"):
        return False
    if not 0.95 <= (m.get("fc_clock_ratio_p99") or 0.0) <= 1.05:
        return False
    if (m.get("wall_time_s") or 0.0) > 1.1 * m.get("sim_time_s", 0.0):
        return False
    if scenario == "hover":
        return m["altitude_error_rms_m"] < 0.2
    if scenario == "square":
        return bool(m.get("mission_complete")) and m["tracking_error_m"] < 0.3
    return bool(m.get("contacts") and m.get("control_kept") and m.get("landed"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sitl", default=os.environ.get("CQ_BETAFLIGHT_SITL"),
                        help="the SITL binary (default: $CQ_BETAFLIGHT_SITL)")  # fmt: skip
    parser.add_argument("--runs", type=int, default=3, help="SITL runs per scenario")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    parser.add_argument("--raw", metavar="FILE", help="append every run's metrics (JSON lines)")
    args = parser.parse_args(argv)
    if not args.sitl:
        parser.error("--sitl PATH (or CQ_BETAFLIGHT_SITL) names the SITL binary")
    print("| run | result | SITL clock p1 / p50 / p99 | flight wall/sim | process (sim) "
          "| vs virtual | meets |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    failures = 0
    for scenario in args.scenarios:
        virtual: dict | None = None
        for k in range(1, args.runs + 1):
            m, wall, status = fly([scenario, "--fc", "betaflight-sitl", "--sitl", args.sitl])
            if args.raw:
                with open(args.raw, "a", encoding="utf-8") as f:
                    f.write(json.dumps({"scenario": scenario, "run": k, "metrics": m}) + "\n")
            if virtual is None and m.get("sitl_generation") in VARIANT:
                virtual, _, _ = fly([scenario, "--fc-variant", VARIANT[m["sitl_generation"]]])
            ok = status == 0 and meets(scenario, m)
            failures += not ok
            clock = " / ".join(f"{m.get(f'fc_clock_ratio_{p}') or float('nan'):.3f}"
                               for p in ("p1", "p50", "p99"))  # fmt: skip
            sim = m.get("sim_time_s") or float("nan")
            mine, peer = headline(scenario, m), headline(scenario, virtual or {})
            ratio = f"{mine / peer:.2f}×" if mine is not None and peer else "–"
            print(f"| {scenario} {k} ({m.get('sitl_generation', '?')}) | {result(scenario, m)} "
                  f"| {clock} | {(m.get('wall_time_s') or float('nan')) / sim:.3f} "
                  f"| {wall:.1f} s ({sim:g} s) | {ratio} | {'yes' if ok else 'NO'} |",
                  flush=True)  # fmt: skip
        if virtual is not None:
            print(
                f"| {scenario} virtual ({virtual.get('fc_api_version', '?')}) "
                f"| {result(scenario, virtual)} | – | – | – | 1.00× | – |",
                flush=True,
            )
    print(f"\n{failures} run(s) missed a target" if failures else "\nevery run met its targets")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
