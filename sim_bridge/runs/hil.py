"""The ``corequad-sim bridge hil`` job: the plant of a scenario flown by a flight controller in
MAVLink HIL mode (the bridge is ``sim_bridge.fc.hil``), until the scenario's time is up."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from sim_bridge.fc.hil import (
    TABLE_4_1_NOISE,
    TICK_S,
    HilBridge,
    LockstepTimeout,
    open_connection,
    parse_url,
)
from sim_bridge.runs.sil import SilConfig, build_world
from sim_bridge.world.environment import World
from sim_bridge.world.scenarios import build_scenario

__all__ = ["PROG", "HilOptions", "run_hil"]

PROG = "corequad-sim bridge hil"


@dataclass
class HilOptions:
    """What to run (the options of ``corequad-sim bridge hil``, with its defaults)."""

    mavlink: str
    baud: int | None = None  # serial links: DEFAULT_BAUD
    lockstep: bool = False
    duration: float | None = None  # the scenario's duration
    scenario: str = "hover"
    sensor_hz: float = 250.0
    gps_hz: float = 10.0
    state_hz: float = 50.0
    dt: float = TICK_S
    seed: int = 0
    noise_scale: float = 1.0
    link_timeout: float = 3.0  # 0: never lost
    link_evidence: str = "any"
    lockstep_timeout: float = 1.0
    realtime: bool | None = None  # default: yes unless lockstep
    json: bool = False


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


def run_hil(options: HilOptions) -> int:
    """Run the bridge; print the summary. Returns 0, 2 for a malformed URL or scenario, 1
    when the link cannot be opened, a lockstep wait times out or the plant diverges, 130 on
    Ctrl-C."""
    o = options
    try:
        parse_url(o.mavlink, o.baud)
        scenario = build_scenario(o.scenario, duration_s=o.duration)
        _, plant = build_world(SilConfig(scenario=o.scenario, seed=o.seed), scenario)
    except ValueError as exc:
        _error(str(exc))
        return 2
    try:
        connection = open_connection(o.mavlink, baud=o.baud)
    except (OSError, ValueError) as exc:
        _error(str(exc))
        return 1
    bridge = HilBridge(
        connection,
        plant,
        World(),
        sensor_hz=o.sensor_hz,
        gps_hz=o.gps_hz,
        state_hz=o.state_hz,
        lockstep=o.lockstep,
        lockstep_timeout_s=o.lockstep_timeout,
        link_timeout_s=o.link_timeout or None,
        link_evidence=o.link_evidence,
        seed=o.seed,
        noise=None if o.noise_scale == 0 else TABLE_4_1_NOISE.scaled(o.noise_scale),
    )
    code = 0
    try:
        bridge.run(scenario.duration_s, realtime=o.realtime, dt=o.dt)
    except LockstepTimeout as exc:
        _error(str(exc))
        code = 1
    except (ArithmeticError, ValueError) as exc:
        _error(f"the plant diverged at t = {plant.t:.3f} s ({type(exc).__name__}: {exc})")
        code = 1
    except KeyboardInterrupt:
        code = 130
    finally:
        bridge.close()
    if o.json:
        print(json.dumps(bridge.stats.as_dict(), separators=(",", ":")))
    else:
        mode = "lockstep" if o.lockstep else "free-running"
        print(f"hil bridge on {o.mavlink} ({mode}, scenario {o.scenario})")
        print("\n".join(bridge.stats.summary_lines()))
    return code
