"""A simulated fleet: N drones and the ground ESP32 on one simulated air, in real time, for a
person (or a test) to fly with ``corequad-gs`` (``corequad-sim sil --fleet N``).

Each drone is a whole byte-level SIL drone: its plant (spawned ``spacing_m`` apart along
east, in one shared world with the scenario's obstacles), its virtual MS5611, IST8310 and
NEO-M8, its virtual F411 over MSP, and its own firmware instance whose fleet radio
endpoint (``firmware_ref.radio``) sits on the simulated ESP-NOW air (``sim_bridge.links.air``).
The ground relay's firmware (``firmware_ref.ground_relay``) is on the same air; its USB
serial side is a pseudo-terminal or a TCP server (``tcp-listen://127.0.0.1:PORT``, which
pyserial reaches as ``socket://127.0.0.1:PORT``), announced when the fleet starts. Nothing
else commands the drones: they wait on the ground for the ground station.

The fleet key goes into every drone's NVS (``key``), as provisioning would; without one the
drones run with the protocol's well-known insecure key (``fleet.insecure``), which the
ground station must then be told too (``--insecure``).
"""

from __future__ import annotations

import gc
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from firmware_ref.firmware import Firmware
from firmware_ref.ground_relay import GroundRelay
from firmware_ref.params import Params
from firmware_ref.radio import KEY_NVS_KEY
from protocol.fleet import FleetKey
from sim_bridge.devices.rig import SensorRig
from sim_bridge.fc.virtual_f411 import VirtualFc
from sim_bridge.links import open_link
from sim_bridge.links.air import Air
from sim_bridge.runs.pacing import LagWatch, Pacer
from sim_bridge.runs.sil import TUMBLE_PITCH_RAD
from sim_bridge.world.clock import SimClock
from sim_bridge.world.contact import ContactModel, Plane
from sim_bridge.world.environment import World
from sim_bridge.world.plant import Plant, PlantParams
from sim_bridge.world.scenarios import build_scenario
from sim_bridge.world.truth import PlantTruth

__all__ = ["DroneSim", "FleetConfig", "FleetSil", "MemoryNvs", "drone_mac"]

TICK_US = 1000
GROUND_MAC = bytes.fromhex("02c0ffee0000")
GROUND_POSITION = (-5.0, 0.0, -1.0)  # the operator's table, 5 m behind the line of drones


def drone_mac(drone_id: int) -> bytes:
    """The simulated drone's ESP32 MAC (locally administered)."""
    return bytes((0x02, 0xC0, 0x9D, 0x00, 0x00, drone_id))


class MemoryNvs:
    """NVS in memory (``firmware_ref.hal.Nvs``)."""

    def __init__(self, values: Mapping[str, bytes] | None = None) -> None:
        self.values: dict[str, bytes] = dict(values or {})

    def get(self, key: str) -> bytes | None:
        return self.values.get(key)

    def set(self, key: str, value: bytes) -> None:
        self.values[key] = bytes(value)


@dataclass
class FleetConfig:
    """``drones`` 1..254; ``serial``: where the ground relay's USB serial goes (``pty`` or
    ``tcp-listen://HOST:PORT``); ``key`` None runs insecure; ``loss``/``latency_s``: the
    air's; ``overrides``: firmware parameters for every drone; ``world``: the scenario whose
    obstacles stand in the shared world."""

    drones: int = 3
    seed: int = 0
    serial: str = "pty"
    key: FleetKey | None = None
    loss: float = 0.0
    latency_s: float = 0.005
    jitter_s: float = 0.002
    spacing_m: float = 3.0
    world: str = "hover"
    overrides: dict[str, Any] = field(default_factory=dict)
    realtime: bool = True
    spin_us: int = 1500  # the pacer's spin (less when another thread must run alongside)


class DroneSim:
    """One simulated drone of the fleet (see the module doc)."""

    def __init__(self, drone_id: int, config: FleetConfig, clock: SimClock, air: Air,
                 world: World, walls: list[float]) -> None:  # fmt: skip
        over = {**config.overrides, "fleet.drone_id": drone_id}
        if config.key is None:
            over["fleet.insecure"] = True
        self.id = drone_id
        self.params = p = Params(over)
        contact = ContactModel([Plane(1.0, 0.0, 0.0, -x) for x in walls]) if walls else None
        plant_params = PlantParams.from_params(p)
        state = Plant.resting_on_ground(plant_params, y=(drone_id - 1) * config.spacing_m)
        self.plant = Plant(plant_params, contact=contact, state=state)
        seed = config.seed * 1000 + drone_id
        self.rig = SensorRig(PlantTruth(self.plant, world), clock, seed=seed)
        self.fc_line = VirtualFc(p, clock, seed)  # the F411 of sil --fc virtual
        self.fc = self.fc_line.fc
        plant = self.plant
        self.radio = air.radio(drone_mac(drone_id), position_fn=plant.position)
        nvs = MemoryNvs({KEY_NVS_KEY: config.key.key} if config.key is not None else {})
        self.nvs = nvs
        self.firmware = Firmware(p, hal=self.rig.hal(), fc=self.fc_line.uart, radio=self.radio,
                                 nvs=nvs)  # fmt: skip
        self.crashed = False

    def tick(self, now_us: int) -> None:
        if self.crashed:
            return
        plant = self.plant
        _, _, _, rates, f_body, _ = plant.sensor_truth()
        self.rig.step(now_us)
        cmd = self.firmware.tick(now_us)
        pwm = self.fc_line.pwm(now_us, cmd, self.firmware, rates, f_body, plant)
        try:
            plant.step(pwm, TICK_US * 1e-6)
        except (ArithmeticError, ValueError):
            self.crashed = True
        if abs(plant.x[2]) > TUMBLE_PITCH_RAD:
            self.crashed = True  # tumbled (the Euler-angle plant is singular at ±90°)

    def snapshot(self) -> dict[str, Any]:
        x, y, z = self.plant.position()
        fw = self.firmware
        return {
            "id": self.id,
            "mode": fw.setpoint.mode,
            "position_ned_m": (round(x, 3), round(y, 3), round(z, 3)),
            "fc_armed": self.fc.armed,
            "crashed": self.crashed,
        }


class FleetSil:
    """The drones, the air and the ground relay, stepped together at 1 kHz."""

    def __init__(self, config: FleetConfig, announce: Callable[[str], None] | None = None) -> None:
        if not 1 <= config.drones <= 254:
            raise ValueError(f"fleet of {config.drones!r} drones: 1..254")
        self.config = config
        self.clock = clock = SimClock()
        self.world = world = World()
        scenario = build_scenario(config.world)
        self.air = Air(seed=config.seed, loss=config.loss, latency_s=config.latency_s,
                       jitter_s=config.jitter_s, clock=clock)  # fmt: skip
        self.drones = [DroneSim(i + 1, config, clock, self.air, world, list(scenario.walls))
                       for i in range(config.drones)]  # fmt: skip
        self.serial = open_link(config.serial, baud=921600)
        self.relay = GroundRelay(self.serial, self.air.radio(GROUND_MAC,
                                 position_fn=lambda: GROUND_POSITION), MemoryNvs())  # fmt: skip
        self.ticks = 0
        self.pacer = Pacer(TICK_US, spin_us=config.spin_us) if config.realtime else None
        self.lag = None  # warns while the fleet falls behind real time
        if self.pacer is not None and announce is not None:
            self.lag = LagWatch(announce, what=f"{config.drones} drones")
        self._stop = threading.Event()
        self.where = self._where()
        if announce is not None:
            announce(f"ground relay serial: {self.where}")

    def _where(self) -> str:
        s = self.serial
        if hasattr(s, "path"):  # a pty
            return s.path
        if hasattr(s, "port") and hasattr(s, "host"):  # a TCP server
            return f"socket://{s.host}:{s.port}"
        return s.name

    def step(self) -> None:
        """One 1 kHz tick of the whole fleet."""
        k = self.ticks
        if self.pacer is not None:
            late = self.pacer.wait(k)
            if self.lag is not None:
                self.lag.update(k, late)
        now = k * TICK_US
        self.clock.set(now)
        self.air.pump()
        for drone in self.drones:
            drone.tick(now)
        self.relay.update(now)
        self.ticks = k + 1

    def run(self, duration_s: float | None = None) -> None:
        """Step until ``duration_s`` of simulated time (None: until :meth:`stop`)."""
        end = None if duration_s is None else self.ticks + round(duration_s * 1e6 / TICK_US)
        paused = self.pacer is not None and gc.isenabled()
        if paused:
            gc.disable()  # a collection pause is a late tick
        try:
            while not self._stop.is_set() and (end is None or self.ticks < end):
                self.step()
        finally:
            if paused:
                gc.enable()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.serial.close()

    def jitter(self) -> dict[str, Any]:
        return self.pacer.report().to_dict() if self.pacer is not None else {}

    def snapshot(self) -> list[dict[str, Any]]:
        return [d.snapshot() for d in self.drones]

    def report_lines(self) -> list[str]:
        """What ``corequad-sim sil --fleet`` prints when it stops: the tick jitter and each
        drone's mode and position."""
        from protocol.fleet import MODE_NAMES

        j = self.jitter()
        p99, missed = j.get("tick_jitter_p99_us"), j.get("missed_ticks")
        lines = [f"stopped after {self.ticks / 1000:.1f} s; tick jitter p99 {p99} µs, "
                 f"{missed} missed ticks"]  # fmt: skip
        for d in self.snapshot():
            lines.append(f"  drone {d['id']}: {MODE_NAMES.get(d['mode'], d['mode'])}, position "
                         f"{d['position_ned_m']}{', CRASHED' if d['crashed'] else ''}")  # fmt: skip
        return lines
