"""Cost of the sensor drivers and their virtual chips per simulated second, and replay speed.

Every figure is compared with its peer in the same run:

- each driver (MS5611, IST8310, NEO-M8, then the three in the suite) **alone**, on a tape
  HAL that hands back the answers of an earlier run of the same scenario from lists (its own
  cost is a list step per call), against the same driver **with its virtual chip** (the
  chip's answers computed from the truth, the receiver's solutions at 10 Hz);
- **recording** (drivers + chips + the cqlog recorder writing a file) against drivers + chips;
- the **rerun** (``sim_bridge.logs.rerun.rerun``: the drivers on the replay HAL, every write
  checked) and the **passive decode** (``LogDecoder``) of that log, in simulated seconds per
  wall second, against the live drivers + chips.

The chips run at their real rates: the barometer at 50 pressures/s (``baro.pressure_per_temp``
= 1 at the default 10 ms interval: one temperature per pressure), the compass at 100 Hz, the
GNSS at 10 Hz after its start-up handshake; the rates reached are printed. Scenario: the
survey flight with the noise of thesis table 4.1. Each timing is the best of ``--rounds``
alternating rounds, garbage collector off (as ``timeit``).

    python bench/drivers.py [--seconds 30] [--rounds 3]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from firmware_ref.drivers.ist8310 import Ist8310  # noqa: E402
from firmware_ref.drivers.ms5611 import Ms5611  # noqa: E402
from firmware_ref.drivers.neo_m8 import NeoM8  # noqa: E402
from firmware_ref.drivers.suite import SensorDrivers, SensorHal  # noqa: E402
from firmware_ref.hal import I2cError  # noqa: E402
from firmware_ref.params import Params  # noqa: E402
from sim_bridge.devices.rig import SensorRig  # noqa: E402
from sim_bridge.logs.decode import LogDecoder  # noqa: E402
from sim_bridge.logs.rerun import rerun  # noqa: E402
from sim_bridge.runs.record import record, scenario_truth  # noqa: E402
from sim_bridge.world.clock import SimClock  # noqa: E402

PARAMS = {"baro.pressure_per_temp": 1}  # 50 pressures/s at the default 10 ms interval
SEED = 1
TICK_US = 1000


# -- the tape HAL: answers of an earlier run, served from lists ------------------------------


class TapingI2c:
    """Passes transactions to ``bus`` and keeps each answer (or error) per address."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.answers: dict[int, list] = {}

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        tape = self.answers.setdefault(addr, [])
        try:
            data = self.bus.transfer(addr, write, read_len)
        except I2cError as exc:
            tape.append(exc)
            raise
        tape.append(data)
        return data


class TapingUart:
    """Passes calls to ``uart`` and keeps what every read returned (empty ones too)."""

    def __init__(self, uart) -> None:
        self.uart = uart
        self.reads: list[bytes] = []
        self.initial_baud = uart.baudrate

    def read(self, max_bytes: int = 4096) -> bytes:
        data = self.uart.read(max_bytes)
        self.reads.append(data)
        return data

    def write(self, data: bytes) -> None:
        self.uart.write(data)

    @property
    def baudrate(self) -> int:
        return self.uart.baudrate

    def set_baudrate(self, baud: int) -> None:
        self.uart.set_baudrate(baud)


class TapeI2c:
    """An I2C bus that returns the taped answers of each address in order (no checks)."""

    def __init__(self, answers: dict[int, list]) -> None:
        self._queues = {addr: deque(tape) for addr, tape in answers.items()}

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        answer = self._queues[addr].popleft()
        if isinstance(answer, Exception):
            raise answer
        return answer


class TapeUart:
    """A UART whose reads return the taped reads in order; writes go nowhere."""

    def __init__(self, reads: list[bytes], baud: int) -> None:
        self._reads = deque(reads)
        self._baud = baud

    def read(self, max_bytes: int = 4096) -> bytes:
        return self._reads.popleft()

    def write(self, data: bytes) -> None:
        pass

    @property
    def baudrate(self) -> int:
        return self._baud

    def set_baudrate(self, baud: int) -> None:
        self._baud = baud


# -- the runs --------------------------------------------------------------------------------


def make_tape(seconds: float) -> tuple[dict[int, list], list[bytes], int, dict[str, float]]:
    """One live run of the suite with taping buses: the answers, and the rates reached."""
    params = Params(PARAMS)
    truth = scenario_truth("survey", seconds)
    clock = SimClock()
    rig = SensorRig(truth, clock, seed=SEED)
    i2c, gps = TapingI2c(rig.i2c), TapingUart(rig.gps_link.host)
    drivers = SensorDrivers(SensorHal(i2c, gps), params)
    counted_from = 2_000_000  # after the GNSS handshake and the ground reference
    seq_at = None
    n = ticks(seconds)
    for t in range(0, n * TICK_US, TICK_US):
        if t == counted_from:
            seq_at = (drivers.baro.seq, drivers.compass.seq, drivers.gnss.seq)
        clock.set(t)
        rig.step(t)
        drivers.update(t)
    span = (n * TICK_US - counted_from) / 1e6
    baro0, mag0, gnss0 = seq_at or (0, 0, 0)
    rates = {
        "baro": (drivers.baro.seq - baro0) / span,
        "compass": (drivers.compass.seq - mag0) / span,
        "gnss": (drivers.gnss.seq - gnss0) / span,
    }
    return i2c.answers, gps.reads, gps.initial_baud, rates


def ticks(seconds: float) -> int:
    return round(seconds * 1e6 / TICK_US)


def timed(fn: Callable[[], object]) -> float:
    gc.collect()
    gc.disable()
    try:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0
    finally:
        gc.enable()


def alone(which: str, tape, seconds: float) -> Callable[[], None]:
    """A run of one driver (or the suite) on the tape."""
    answers, reads, baud, _ = tape
    n = ticks(seconds)
    params = Params(PARAMS)

    def run() -> None:
        i2c, uart = TapeI2c(answers), TapeUart(reads, baud)
        if which == "suite":
            update = SensorDrivers(SensorHal(i2c, uart), params).update
        elif which == "baro":
            update = Ms5611(i2c, params).update
        elif which == "compass":
            update = Ist8310(i2c, params).update
        else:
            update = NeoM8(uart, params).update
        for t in range(0, n * TICK_US, TICK_US):
            update(t)

    return run


def with_chips(which: str, seconds: float) -> Callable[[], None]:
    """A run of one driver (or the suite) with its virtual chip(s)."""
    n = ticks(seconds)
    params = Params(PARAMS)
    truth = scenario_truth("survey", seconds)

    def run() -> None:
        clock = SimClock()
        rig = SensorRig(truth, clock, seed=SEED)
        set_time, step = clock.set, rig.step
        if which == "suite":
            update = SensorDrivers(rig.hal(), params).update
        elif which == "baro":
            update = Ms5611(rig.i2c, params).update
        elif which == "compass":
            update = Ist8310(rig.i2c, params).update
        else:
            update = NeoM8(rig.gps_link.host, params).update
        if which in ("suite", "gnss"):  # the receiver acts on its own
            for t in range(0, n * TICK_US, TICK_US):
                set_time(t)
                step(t)
                update(t)
        else:
            for t in range(0, n * TICK_US, TICK_US):
                set_time(t)
                update(t)

    return run


def empty_loop(seconds: float) -> Callable[[], None]:
    n = ticks(seconds)

    def run() -> None:
        for _t in range(0, n * TICK_US, TICK_US):
            pass

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated seconds (30)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, best kept (3)")
    args = ap.parse_args()
    seconds = args.seconds

    tape = make_tape(seconds)
    rates = tape[3]
    rows = ("baro", "compass", "gnss", "suite")
    jobs: dict[str, Callable[[], None]] = {"empty loop": empty_loop(seconds)}
    for row in rows:
        jobs[f"{row} alone"] = alone(row, tape, seconds)
        jobs[f"{row} chips"] = with_chips(row, seconds)

    tmp = tempfile.mkdtemp(prefix="bench-drivers-")
    log_path = os.path.join(tmp, "survey.cqlog")
    info: dict[str, object] = {}

    def do_record() -> None:
        result = record(log_path, scenario="survey", seconds=seconds, seed=SEED, params=PARAMS)
        info["events"] = result.events
        info["digest"] = result.trace.digest

    def do_rerun() -> None:
        result = rerun(log_path)
        assert result.ok, result.divergence
        info["rerun_digest"] = result.trace.digest

    def do_decode() -> None:
        decoder = LogDecoder(log_path)
        info["records"] = sum(1 for _ in decoder)

    jobs["record"] = do_record
    jobs["rerun"] = do_rerun
    jobs["decode"] = do_decode

    best = dict.fromkeys(jobs, float("inf"))
    for _ in range(args.rounds):
        for name, job in jobs.items():
            best[name] = min(best[name], timed(job))
    assert info["digest"] == info["rerun_digest"], "the rerun did not reproduce the recording"
    size = os.path.getsize(log_path)
    os.remove(log_path)
    os.rmdir(tmp)

    def per_s(name: str) -> float:  # ms of wall time per simulated second
        return best[name] / seconds * 1e3

    print(
        f"{seconds:g} simulated s of the survey (seed {SEED}, 1 kHz ticks), best of "
        f"{args.rounds} rounds, Python {sys.version.split()[0]}"
    )
    print(
        f"rates after 2 s: baro {rates['baro']:.1f} pressures/s, compass "
        f"{rates['compass']:.1f} samples/s, GNSS {rates['gnss']:.1f} fixes/s"
    )
    print(f"empty tick loop: {per_s('empty loop'):.2f} ms per simulated s")
    print(f"{'':10} {'alone':>12} {'with chips':>12} {'ratio':>7}   (ms per simulated s)")
    names = {"baro": "MS5611", "compass": "IST8310", "gnss": "NEO-M8", "suite": "all three"}
    for row in rows:
        a, c = per_s(f"{row} alone"), per_s(f"{row} chips")
        print(f"{names[row]:10} {a:12.2f} {c:12.2f} {c / a:6.2f}×")
    live = per_s("suite chips")
    rec = per_s("record")
    print(
        f"record (drivers + chips + recorder): {rec:.2f} ms per simulated s, "
        f"{rec / live:.2f}× drivers + chips; log {info['events']} events, "
        f"{size / seconds / 1e3:.1f} kB per simulated s"
    )
    live_speed = 1e3 / live
    for name in ("rerun", "decode"):
        speed = seconds / best[name]
        print(
            f"{name}: {speed:.0f} simulated s per wall s ({per_s(name):.2f} ms per simulated s), "
            f"{speed / live_speed:.2f}× the live drivers + chips ({live_speed:.0f} s/s)"
        )
    print(f"decode: {info['records']} measurements; rerun reproduced the recording's digest")


if __name__ == "__main__":
    main()
