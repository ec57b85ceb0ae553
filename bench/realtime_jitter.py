"""Tick jitter of ``--realtime``: how late each 1 kHz tick starts against its absolute
deadline, with the SIL running inside the loop, and, in the same run, the same pacer with
no work in it (the floor the machine and the sleep-then-spin pacer allow).

    python bench/realtime_jitter.py [--seconds 60] [--sensors chips] [--fc virtual]

Target (issue 6): p99 at most 150 µs with the SIL inside and no missed ticks.
"""

from __future__ import annotations

import argparse
import gc
import sys

from sim_bridge.runs.pacing import Pacer
from sim_bridge.runs.sil import SilConfig, run


def empty_loop(seconds: float) -> dict:
    pacer = Pacer(1000)
    gc.disable()
    try:
        for k in range(round(seconds * 1000)):
            pacer.wait(k)
    finally:
        gc.enable()
    return pacer.report().to_dict()


def sil_loop(seconds: float, sensors: str, fc: str) -> dict:
    config = SilConfig(scenario="hover", sensors=sensors, fc=fc, seed=1, duration_s=seconds,
                       realtime=True)  # fmt: skip
    return run(config).metrics


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="wall seconds of each loop")
    ap.add_argument("--sensors", default="chips")
    ap.add_argument("--fc", default="virtual")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, 1 kHz, {args.seconds:.0f} s per loop")
    empty = empty_loop(args.seconds)
    sil = sil_loop(args.seconds, args.sensors, args.fc)
    for name, m in (("pacer alone", empty), (f"SIL hover {args.sensors}/{args.fc}", sil)):
        p50, p99 = m["tick_jitter_p50_us"], m["tick_jitter_p99_us"]
        print(f"{name:<28} p50 {p50:7.1f} µs  p99 {p99:7.1f} µs"
              f"  max {m['tick_jitter_max_us']:8.1f} µs  missed {m['missed_ticks']}")  # fmt: skip
    ratio = sil["tick_jitter_p99_us"] / max(empty["tick_jitter_p99_us"], 1.0)
    ok = sil["tick_jitter_p99_us"] <= 150 and sil["missed_ticks"] == 0
    print(
        f"p99 SIL / pacer alone: {ratio:.2f}   (target p99 <= 150 µs, no missed tick: "
        f"{'ok' if ok else 'MISSED'})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
