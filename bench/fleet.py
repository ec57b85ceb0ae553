"""Fleet link figures: command round trips through the whole chain, and the largest fleet
the SIL holds in real time on one core.

Round trip: the ground station's fleet API (``GroundStation.command``) → its serial link
(pyserial ``socket://`` to the relay's TCP side) → the ground relay's firmware → the simulated
ESP-NOW air → each drone's radio endpoint and commander → the ACK back the same way. The
fleet SIL runs in real time in a thread of the same process; PING to all five drones,
repeatedly, with 0 % and with 30 % of the air's packets lost. The same through
``corequad-gs serve`` (a ``FleetService`` in a thread, its client a ``ServiceConnection``):
the drones' round trips as the tracker times them, and the command as its client waits for
it (request to result), against the direct command's wait in the same run.

Fleet size: the byte-level fleet SIL stepped as fast as it goes (no pacing) with every drone
hovering at 2 m; real-time factor against the number of drones. In real time the fleet also
needs the ground station and the pacer's margin, so the largest fleet is the largest N whose
factor is at least 1.25.

Real time in worker processes (``--realtime``): ``corequad-sim sil --fleet N --workers W``
as the user runs it, in real time for ``--seconds`` of simulated time, with a ground station
in this process that arms every drone and takes it off to 2 m through the relay (as an
operator would) and keeps the link; then each process's report: its ticks, p99 lateness and
missed ticks (a tick that started a whole period late), and whether it warned that it fell
behind. The largest N kept in real time (no lag warning, at most 0.1 s behind at the end),
any N with every tick on time, and the same largest N in one process (the peer). The
machine's speed (µs per hovering drone tick, unpaced) is measured before and after the
table: a VM's speed changes with its neighbours, and the sizes it keeps with it.

Stages (``--stages``): what one hovering drone's tick costs, stage by stage (the plant's
truth for the chips, the virtual chips, the firmware, the virtual F411, the plant's step, and
the air and relay per drone), three rounds, and each stage's share of the whole.

    python bench/fleet.py [--rounds 40] [--realtime 8 12 16 18] [--workers 2] [--seconds 40]
    python bench/fleet.py --stages [--against TREE]   # TREE: e.g. `git archive REV | tar x`
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from groundstation.client import ServiceConnection
from groundstation.fleet import Fleet
from groundstation.link import GroundStation, RelayLink
from groundstation.service import FleetService
from protocol import fleet as fp
from sim_bridge.runs.fleet import TICK_US, FleetConfig, FleetSil

KEY = fp.generate_key(bytes(range(32)))
HEADROOM = 1.25


def round_trips(rounds: int, loss: float, *, service: bool = False) -> tuple[list, list]:
    """(per-drone round trips, per-command waits) in seconds: PING to all five drones,
    ``rounds`` times, directly or through a FleetService."""
    sim = FleetSil(FleetConfig(drones=5, seed=1, serial="tcp-listen://127.0.0.1:0", key=KEY,
                               loss=loss, spin_us=200))  # fmt: skip
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    gs = GroundStation(RelayLink(sim.where), Fleet(KEY))
    rtts: list[float] = []
    waits: list[float] = []
    svc = stop = svc_thread = conn = None
    try:
        gs.open()
        if not gs.run_until(lambda: len(gs.fleet.known()) == 5, 10.0):
            raise RuntimeError("the five drones were not heard")
        if service:
            svc = FleetService(gs, ("127.0.0.1", 0))
            svc.open()
            stop = threading.Event()
            svc_thread = threading.Thread(target=svc.run, args=(stop.is_set,), daemon=True)
            svc_thread.start()
            conn = ServiceConnection(svc.address)
        for _ in range(rounds):
            t0 = time.perf_counter()
            if conn is not None:
                result = conn.command("ping", "all", timeout=3.0)
                waits.append(time.perf_counter() - t0)
                rtts += [r["rtt_s"] for r in result.results if r["ok"] and r["rtt_s"] is not None]
                time.sleep(0.05)
            else:
                handle = gs.command(fp.Command(fp.PING), "all", timeout=3.0)
                gs.run_until(lambda h=handle: h.done, 4.0)
                waits.append(time.perf_counter() - t0)
                rtts += [r.rtt_s for r in handle.results.values() if r.ok and r.rtt_s is not None]
                gs.run_for(0.05)
    finally:
        if conn is not None:
            conn.close()
        if stop is not None:
            stop.set()
            svc_thread.join(5)
            svc.close()
        gs.close()
        sim.stop()
        thread.join(5)
        sim.close()
    return rtts, waits


def hovering_fleet(drones: int) -> FleetSil:
    """An unpaced fleet SIL with every drone flown up and hovering (the caller closes it).
    No ground station: the link-loss failsafe holds each drone where it is (still flying,
    which is what is measured) and would land it only after the hold."""
    sim = FleetSil(FleetConfig(drones=drones, seed=2, serial="tcp-listen://127.0.0.1:0",
                               key=KEY, realtime=False,
                               overrides={"cmd.link_loss_land_ms": 600_000}))  # fmt: skip
    sim.run(2.0)  # the sensors start (baro reference, GNSS handshake and fix)
    for d in sim.drones:  # straight to each commander: the radio is not what is measured
        d.firmware.commander.arm()
    sim.run(0.2)
    for d in sim.drones:
        d.firmware.commander.takeoff(2.0)
    sim.run(5.0)  # climbing to 2 m
    return sim


def hover_rtf(drones: int, seconds: float = 4.0) -> float:
    sim = hovering_fleet(drones)
    try:
        t0 = time.perf_counter()
        sim.run(seconds)
        wall = time.perf_counter() - t0
        airborne = sum(d.plant.position()[2] < -0.5 for d in sim.drones)
        if airborne < drones:
            print(f"  (only {airborne} of {drones} drones airborne)")
        return seconds / wall
    finally:
        sim.close()


STAGES = ("plant truth", "virtual chips", "firmware", "virtual F411", "plant step")


def stage_costs(drones: int = 4, ticks: int = 5000) -> dict[str, float]:
    """µs per hovering drone tick of each stage of ``DroneSim.tick`` (and the air and relay,
    per drone), unpaced. The loop below is ``FleetSil.step`` and ``DroneSim.tick`` written
    out with clocks between the stages: keep it in step with them."""
    sim = hovering_fleet(drones)
    clock = time.perf_counter_ns
    spent = dict.fromkeys((*STAGES, "air and relay"), 0)
    try:
        for _ in range(ticks):
            now = sim.ticks * TICK_US
            sim.clock.set(now)
            t0 = clock()
            sim.air.pump()
            spent["air and relay"] += clock() - t0
            for d in sim.drones:
                plant = d.plant
                t0 = clock()
                _, _, _, rates, f_body, _ = plant.sensor_truth()
                t1 = clock()
                d.rig.step(now)
                t2 = clock()
                cmd = d.firmware.tick(now)
                t3 = clock()
                pwm = d.fc_line.pwm(now, cmd, d.firmware, rates, f_body, plant)
                t4 = clock()
                plant.step(pwm, TICK_US * 1e-6)
                t5 = clock()
                for name, a, b in zip(STAGES, (t0, t1, t2, t3, t4), (t1, t2, t3, t4, t5),
                                      strict=True):  # fmt: skip
                    spent[name] += b - a
            t0 = clock()
            sim.relay.update(now)
            spent["air and relay"] += clock() - t0
            sim.ticks += 1
    finally:
        sim.close()
    return {name: ns / 1000 / ticks / drones for name, ns in spent.items()}


def _stage_costs_in(tree: str) -> dict[str, float]:
    """:func:`stage_costs` of another source tree (a checkout of an earlier commit), in a
    process started there so that its packages are the ones imported."""
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import fleet; "
            "print(json.dumps(fleet.stage_costs()))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code, os.path.dirname(os.path.abspath(__file__))],
                         cwd=tree, check=True, capture_output=True, text=True).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


def stages_table(rounds: int = 3, against: str | None = None) -> None:
    print("\nstages of a hovering drone's tick, µs (4 drones, unpaced), per round:")
    runs, peers = [], []
    for _ in range(rounds):  # interleaved with the peer tree: the machine's speed drifts
        runs.append(stage_costs())
        if against is not None:
            peers.append(_stage_costs_in(against))
    for name in runs[0]:
        print(f"  {name:14s} " + " / ".join(f"{r[name]:5.1f}" for r in runs))
    totals = [sum(r.values()) for r in runs]
    print(f"  {'total':14s} " + " / ".join(f"{t:5.1f}" for t in totals))
    shares = ", ".join(f"{name} {runs[0][name] / totals[0]:.0%}" for name in runs[0])
    print(f"  share of the total (round 1): {shares}")
    if peers:
        best = min(totals)
        peer_totals = [sum(r.values()) for r in peers]
        print(f"  {against}: total " + " / ".join(f"{t:5.1f}" for t in peer_totals))
        for name in runs[0]:
            mine, theirs = min(r[name] for r in runs), min(r[name] for r in peers)
            print(
                f"    {name:14s} best {theirs:5.1f} there, {mine:5.1f} here ({mine / theirs:.2f}×)"
            )
        print(f"  best total here / there: {best:.1f} / {min(peer_totals):.1f} µs = "
              f"{best / min(peer_totals):.2f}×")  # fmt: skip


_REPORT = re.compile(r"(?:drones? (\d+)(?:–(\d+))?: )?stopped after ([\d.]+) s; tick jitter "
                     r"p99 ([\d.]+) µs, (\d+) missed ticks, (\d+) ms behind")  # fmt: skip
KEPT_LAG_MS = 100  # "in real time": never warned (LagWatch: 0.1 s) and at most this behind


def realtime_fleet(drones: int, workers: int, seconds: float) -> dict:
    """``sil --fleet drones --workers workers`` in real time, flown up by a ground station
    here; each process's (drones, ticks, p99 µs, missed ticks), the lag warnings, and how
    many drones reached 1.5 m."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "sim_bridge.cli", "sil", "--fleet", str(drones), "--insecure",
           "--workers", str(workers), "--serial", f"tcp-listen://127.0.0.1:{port}",
           "--duration", str(seconds), "--set", "cmd.link_loss_land_ms=600000"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        lines.extend(line.rstrip() for line in proc.stdout)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + 60
    while not any("drones on the ground" in line for line in lines):
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            raise RuntimeError(f"{drones} drones did not start: {lines[-3:]}")
        time.sleep(0.1)
    key = fp.FleetKey.insecure()
    gs = GroundStation(RelayLink(f"socket://127.0.0.1:{port}"), Fleet(key))
    airborne = 0
    try:
        gs.open()
        ids = list(range(1, drones + 1))
        ready = gs.run_until(lambda: gs.fleet.known() == ids and all(
            d.health == 0 and (d.gnss_fix or 0) >= 3 for d in gs.fleet.drones.values()),
            seconds / 2)  # fmt: skip
        if ready:
            arm = gs.command(fp.Command.arm(), ids)
            gs.run_until(lambda: arm.done, 10.0)
            takeoff = gs.command(fp.Command.takeoff(2000), ids)
            gs.run_until(lambda: takeoff.done, 10.0)
        while proc.poll() is None:
            gs.step(0.05)
            if gs.fleet.drones:
                airborne = max(airborne, sum((d.altitude_m or 0.0) > 1.5
                                             for d in gs.fleet.drones.values()))  # fmt: skip
    finally:
        gs.close()
        proc.wait(60)
        reader.join(5)
    shares = []
    for line in lines:
        m = _REPORT.search(line)
        if m:
            first = int(m.group(1) or 1)
            last = int(m.group(2) or m.group(1) or drones)
            shares.append((last - first + 1, float(m.group(3)) * 1000, float(m.group(4)),
                           int(m.group(5)), int(m.group(6))))  # fmt: skip
    return {
        "shares": shares,
        "warnings": sum("behind real time" in line for line in lines),
        "airborne": airborne,
    }


def tick_cost_us(drones: int = 4, seconds: float = 3.0) -> float:
    """This machine's speed now: µs of one process per hovering drone's tick, unpaced."""
    return 1e6 / (hover_rtf(drones, seconds) * 1000 * drones)


def realtime_table(sizes: list[int], workers: int, seconds: float) -> None:
    # the host's speed varies (a VM's neighbours): it is measured before and after the table
    print(f"\nthis machine before: {tick_cost_us():.1f} µs per hovering drone tick (4 drones, "
          "unpaced, one process)")  # fmt: skip
    print(f"real time, {workers} worker processes, {seconds:g} s simulated, a ground station "
          "flying them:")  # fmt: skip
    held = []
    for n in sizes:
        r = realtime_fleet(n, min(workers, n), seconds)
        missed = sum(s[3] for s in r["shares"])
        ticks = sum(s[1] for s in r["shares"]) or 1.0
        parts = ", ".join(f"{s[0]} drones: p99 {s[2] / 1000:.1f} ms, {s[3]} missed, "
                          f"{s[4]} ms behind at the end" for s in r["shares"])  # fmt: skip
        print(f"  {n:2d} drones: {parts}; missed {100 * missed / ticks:.1f} % of ticks; lag "
              f"warnings {r['warnings']}; airborne {r['airborne']}/{n}", flush=True)  # fmt: skip
        if r["shares"] and missed == 0:
            print(f"  {n:2d} drones: every tick on time")
        kept = r["shares"] and all(s[4] <= KEPT_LAG_MS for s in r["shares"])
        if kept and r["warnings"] == 0:
            held.append(n)
    print(f"this machine after: {tick_cost_us():.1f} µs per hovering drone tick")
    if not held:
        print(f"  no size kept within {KEPT_LAG_MS} ms of real time")
        return
    largest = max(held)
    one = realtime_fleet(largest, 1, seconds)
    missed_one = sum(s[3] for s in one["shares"])
    ticks_one = sum(s[1] for s in one["shares"]) or 1.0
    behind = max((s[4] for s in one["shares"]), default=0)
    print(f"  largest fleet kept in real time (never {KEPT_LAG_MS} ms behind) in {workers} "
          f"processes: {largest} drones; the same {largest} in one process (peer): "
          f"{100 * missed_one / ticks_one:.1f} % of ticks missed, {behind} ms behind at the "
          f"end, lag warnings {one['warnings']}")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=40, help="PING rounds per loss setting")
    ap.add_argument("--realtime", type=int, nargs="*", metavar="N",
                    help="only these real-time sizes, in worker processes")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--stages", action="store_true", help="only the cost of each tick stage")
    ap.add_argument("--against", metavar="TREE",
                    help="with --stages: the same in another source tree (the peer)")  # fmt: skip
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}")
    if args.stages:
        stages_table(against=args.against)
        return 0
    if args.realtime:
        realtime_table(args.realtime, args.workers, args.seconds)
        return 0
    results = {}
    for loss in (0.0, 0.3):
        for via in ("direct", "service"):
            rtt, wait = round_trips(args.rounds, loss, service=via == "service")
            rtt, wait = np.array(rtt) * 1000, np.array(wait) * 1000
            results[loss, via] = (rtt, wait)
            print(f"{via:7s} {loss:3.0%} loss: {len(rtt)} ACKs of {5 * args.rounds}; drone round "
                  f"trip p50 {np.percentile(rtt, 50):.1f} ms, p99 {np.percentile(rtt, 99):.1f} "
                  f"ms, max {rtt.max():.1f} ms; command to all p50 "
                  f"{np.percentile(wait, 50):.1f} ms, "
                  f"p99 {np.percentile(wait, 99):.1f} ms")  # fmt: skip
        (_, d), (_, v) = results[loss, "direct"], results[loss, "service"]
        print(f"  {loss:.0%} loss: command wait via the service / direct: p50 "
              f"{np.percentile(v, 50) / np.percentile(d, 50):.2f}, p99 "
              f"{np.percentile(v, 99) / np.percentile(d, 99):.2f}")  # fmt: skip
    p99 = {k: np.percentile(r[0], 99) for k, r in results.items()}
    print(
        f"drone round trip p99 30 % / 0 % (direct): {p99[0.3, 'direct'] / p99[0.0, 'direct']:.2f}"
    )
    rtf = {}
    n = 1
    while True:
        rtf[n] = hover_rtf(n)
        print(f"fleet SIL, {n:2d} drones hovering: {rtf[n]:5.2f}x real time "
              f"(per drone {rtf[n] * n:5.2f}x)")  # fmt: skip
        if rtf[n] < HEADROOM or n >= 32:
            break
        n *= 2
    held = [k for k, v in rtf.items() if v >= HEADROOM]
    if not held:
        print(f"not even one drone holds real time with a margin of {HEADROOM}")
        return 0
    # the per-drone cost at the largest size that held predicts the largest size; measure it
    k = max(held)
    largest = max(k, int(rtf[k] * k / HEADROOM))
    while largest > k:
        rtf[largest] = hover_rtf(largest)
        print(f"fleet SIL, {largest:2d} drones hovering: {rtf[largest]:5.2f}x real time")
        if rtf[largest] >= HEADROOM:
            break
        largest -= 1
    print(
        f"largest fleet in real time on one core (factor >= {HEADROOM}): {largest} drones; "
        f"per drone at that size {rtf[largest] * largest:.1f}x, one drone alone "
        f"{rtf[1]:.1f}x (ratio {rtf[largest] * largest / rtf[1]:.2f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
