"""Real-time factor of the byte-level SIL against the model-level one, in the same run.

Both fly the default scenario (``demo``: take-off, square, wall impact, landing; 64 s):

- byte level: ``--sensors chips --fc virtual`` — the virtual MS5611, IST8310 and NEO-M8
  answer the firmware's drivers byte by byte, the virtual F411 speaks MSP to the firmware's FC
  link over a simulated 115200-baud UART and runs the attitude cascade on its own IMU model;
- model level: ``--sensors noisy --fc inline`` — table 4.1 noise written into the
  firmware's measurements, the attitude cascade inside the loop (the thesis's set-up).

    python bench/sil_speed.py [--repeat 3] [--scenario demo]

Targets (issue 6): byte level at least 20× real time on one core; it may cost at most a
third more than the model level (ratio byte/model ≥ 0.75 of the speed).
"""

from __future__ import annotations

import argparse
import gc
import sys

from sim_bridge.runs.sil import SilConfig, run


def rtf(scenario: str, sensors: str, fc: str) -> float:
    m = run(SilConfig(scenario=scenario, sensors=sensors, fc=fc, seed=0)).metrics
    return m["sim_time_s"] / m["wall_time_s"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="rounds; the best of each is kept")
    ap.add_argument("--scenario", default="demo")
    args = ap.parse_args()
    best = {"byte": 0.0, "model": 0.0}
    for _ in range(args.repeat):  # interleaved, so a slow spell of the machine hits both
        for name, (sensors, fc) in (("byte", ("chips", "virtual")), ("model", ("noisy", "inline"))):
            gc.collect()
            best[name] = max(best[name], rtf(args.scenario, sensors, fc))
    b, m = best["byte"], best["model"]
    print(f"python {sys.version.split()[0]}, one core, {args.scenario}, best of {args.repeat}")
    print(f"byte level  (chips, virtual F411 over MSP): {b:6.1f}x real time "
          f"(target >= 20x: {'ok' if b >= 20 else 'MISSED'})")  # fmt: skip
    print(f"model level (noisy, inline cascade):        {m:6.1f}x real time")
    print(f"byte / model: {b / m:.2f} (target >= 0.75: {'ok' if b / m >= 0.75 else 'MISSED'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
