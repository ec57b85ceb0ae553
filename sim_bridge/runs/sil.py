"""The software-in-the-loop runner: the world and the firmware in lockstep at 1 kHz.

One tick::

    sensors (chips / noisy / truth) ─► Firmware.tick ─► flight controller ─► motor PWM
        ▲                                                                       │
        └──────────────────────────── plant.step(1 ms) ◄────────────────────────┘

The runner owns the plant and its obstacles (``sim_bridge.world``), a sensor source
(``sim_bridge.devices``: the virtual chips behind the HAL with ``--sensors chips``, or the
value-level models with ``truth`` / ``noisy``), the firmware (``firmware_ref.firmware``) and
a flight controller (``sim_bridge.fc``: the virtual F411 over MSP, the inline cascade,
Betaflight SITL, a board outside). Nothing waits on the wall clock unless the flight
controller lives on it: the run is deterministic given the scenario, the seed and the
parameters.

The result carries the time series (100 Hz), the contact events (1 kHz resolution) and the
scenario's metrics (``sim_bridge.runs.metrics``), named with their units.
"""

from __future__ import annotations

import bisect
import csv
import gc
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_ref.commander import FLYING_MODES, Mode, Result
from firmware_ref.drivers.suite import SensorHal
from firmware_ref.firmware import Firmware
from firmware_ref.params import PARAMS, Params
from protocol import msp
from protocol.fleet import HEALTH_BITS
from sim_bridge.devices.rig import SensorRig
from sim_bridge.devices.sensor_models import make_sensors
from sim_bridge.fc.betaflight_sitl import SitlFc
from sim_bridge.fc.external import ExternalFc
from sim_bridge.fc.inline import InlineFc
from sim_bridge.fc.interface import FlightController
from sim_bridge.fc.virtual_f411 import PtyFc, VirtualFc
from sim_bridge.logs.cqlog import LogWriter
from sim_bridge.logs.digest import OutputDigest
from sim_bridge.logs.recording import RecordingI2cBus, RecordingUart
from sim_bridge.runs.faults import FaultPlan
from sim_bridge.runs.metrics import METRICS, estimate_metrics
from sim_bridge.runs.pacing import Pacer
from sim_bridge.world.clock import SimClock
from sim_bridge.world.contact import CONTACT_SETS, ContactModel, Plane
from sim_bridge.world.environment import World
from sim_bridge.world.plant import Plant, PlantParams
from sim_bridge.world.scenarios import Scenario, build_scenario
from sim_bridge.world.truth import PlantTruth

__all__ = [
    "FC_MODES",
    "SERIES",
    "TICK_US",
    "TUMBLE_PITCH_RAD",
    "ContactEvent",
    "SilConfig",
    "SilResult",
    "build_world",
    "make_flight_controller",
    "make_sensor_source",
    "run",
]

TICK_US = 1000
RECORD_EVERY = 10  # ticks: the time series is 100 Hz
TUMBLE_PITCH_RAD = math.radians(80.0)  # |roll| or |pitch| past this: tumbling
AIRBORNE_M = 0.5  # "left the ground": the gear this far above it
FALL_MPS = 2.5  # a touchdown faster than this, with the motors running, is a crash
TOUCHDOWN_M = 0.02  # gear this close to the ground: touching it
HEALTH_FROM_TICK = 3000  # health events are reported from 3 s on (after the start-up)
OPERATOR_RETRY_S = 10.0
OPERATOR_RETRY_EVERY_S = 0.25
RETRYABLE = {
    Result.NOT_ARMED,
    Result.NO_GNSS_FIX,
    Result.BUSY,
    Result.SENSOR_UNHEALTHY,
    Result.BATTERY_LOW,
}  # (a battery not read yet reads as low)
_ZERO3 = (0.0, 0.0, 0.0)
SERIES = (
    "t", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw",
    "sp_x", "sp_y", "sp_z", "est_x", "est_y", "est_z",
    "throttle", "m1", "m2", "m3", "m4", "mode", "contact", "fx", "fy", "fz", "battery_v",
    "waypoint",
)  # fmt: skip


FIRMWARES = ("python", "c")  # --firmware: the reference, or its C twin (firmware_ref/c)


@dataclass
class SilConfig:
    """What to run. ``overrides``: firmware parameters by their ``params.py`` names,
    ``plant.<field>`` for ``PlantParams`` fields, ``contact.<field>`` for the contact
    parameters (``ContactParams``); ``contact_set`` names the contact parameter set and
    ``contact_variant`` the model variant (``equations`` or ``thesis_listing``)."""

    scenario: str = "demo"
    seed: int = 0
    duration_s: float | None = None
    sensors: str = "noisy"
    fc: str = "inline"
    speed: float = 2.0
    noise_scale: float = 1.0
    overrides: dict[str, Any] = field(default_factory=dict)
    contact_set: str = "calibrated"
    contact_variant: str = "equations"
    record: str | Path | None = None  # write the run's HAL traffic to this cqlog
    faults: list[str] = field(default_factory=list)  # --fault specs (sim_bridge.runs.faults)
    realtime: bool = False  # pace the ticks against the wall clock (sim_bridge.runs.pacing)
    fc_pty: bool = False  # the virtual F411 behind a pseudo-terminal (its path announced)
    fc_variant: str = "4.5"  # the virtual F411's firmware and sensors (virtual_f411.BUILDS)
    firmware: str = "python"  # the tick: python (firmware_ref) or c (its C twin, cffi)
    sitl_host: str = "127.0.0.1"  # --fc betaflight-sitl
    sitl_ports: dict[str, Any] = field(default_factory=dict)  # BetaflightSitl's options (ports)
    announce: Any = None  # called with a line for the operator (the pty's path), or None

    def to_header(self) -> dict[str, Any]:
        """The configuration as the cqlog header's ``info.sil`` (JSON values)."""
        return {
            "scenario": self.scenario, "seed": self.seed, "duration_s": self.duration_s,
            "sensors": self.sensors, "fc": self.fc, "speed": self.speed,
            "noise_scale": self.noise_scale, "overrides": dict(self.overrides),
            "contact_set": self.contact_set, "contact_variant": self.contact_variant,
            "faults": list(self.faults), "fc_variant": self.fc_variant,
            **({} if self.firmware == "python" else {"firmware": self.firmware}),
        }  # fmt: skip


@dataclass
class ContactEvent:
    """One contact with an obstacle (not the ground): from its first to its last tick."""

    t_start_s: float
    x_start_m: float
    v_in: tuple[float, float, float]
    pitch_in_rad: float
    t_end_s: float | None = None
    v_out: tuple[float, float, float] | None = None
    peak_force_n: float = 0.0
    max_penetration_m: float = 0.0  # deepest bumper penetration δ during the contact
    housing: bool = False  # the stiff contact beyond the bumper engaged (δ > ρ, force > 0)


@dataclass
class SilResult:
    config: SilConfig
    scenario: Scenario
    series: dict[str, np.ndarray]
    contacts: list[ContactEvent]
    metrics: dict[str, Any]
    mode_changes: list[tuple[float, str]]
    failure: str | None = None  # why the run did not do its job (never armed, never flew)
    interrupted: bool = False  # stopped by Ctrl-C: the metrics are of the time flown

    def to_json(self) -> dict[str, Any]:
        out = {
            "scenario": self.scenario.name,
            "seed": self.config.seed,
            "sensors": self.config.sensors,
            "fc": self.config.fc,
            "metrics": self.metrics,
        }
        if self.failure is not None:
            out["failure"] = self.failure
        if self.interrupted:
            out["interrupted"] = True
        return out

    def report_lines(self) -> list[str]:
        """The run as ``corequad-sim sil`` prints it: what flew, then one metric a line."""
        c = self.config
        lines = [f"{self.scenario.name}: {self.scenario.description} (seed {c.seed}, "
                 f"{c.sensors} sensors, fc {c.fc})"]  # fmt: skip
        width = max(len(k) for k in self.metrics)
        lines += [f"  {name:<{width}}  {value}" for name, value in self.metrics.items()]
        return lines

    def write(self, out_dir: Path) -> list[Path]:
        """Write ``series.csv``, ``metrics.json`` and ``contacts.json`` into ``out_dir``."""
        out_dir.mkdir(parents=True, exist_ok=True)
        series_path = out_dir / "series.csv"
        with series_path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(SERIES)
            cols = [self.series[name] for name in SERIES]
            for row in zip(*cols, strict=True):
                w.writerow([f"{v:.6g}" for v in row])
        metrics_path = out_dir / "metrics.json"
        metrics_path.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        contacts_path = out_dir / "contacts.json"
        contacts_path.write_text(
            json.dumps([c.__dict__ for c in self.contacts], indent=2, default=list) + "\n"
        )
        return [series_path, metrics_path, contacts_path]


# -- flight controllers -----------------------------------------------------------------------


FC_MODES = ("virtual", "virtual-mavlink", "inline", "betaflight-sitl", "msp:URL", "mavlink:URL")


def make_flight_controller(
    config: SilConfig, params: Params, clock: SimClock, world: World, plant: Plant | None = None
) -> FlightController:
    """The flight controller of ``--fc`` (``sim_bridge.fc``): ``virtual`` (over an in-memory
    UART, or a pty with ``fc_pty``), ``virtual-mavlink``, ``inline``, ``betaflight-sitl``, or
    ``msp:LINK`` / ``mavlink:LINK``."""
    if config.fc == "inline":
        return InlineFc(params, TICK_US)
    if config.fc == "virtual":
        if config.fc_pty:
            return PtyFc(params, config.seed, config.announce, build=config.fc_variant)
        return VirtualFc(params, clock, config.seed, build=config.fc_variant)
    if config.fc == "virtual-mavlink":
        return VirtualFc(params, clock, config.seed, protocol="mavlink", build=config.fc_variant)
    if config.fc == "betaflight-sitl":
        return SitlFc(params, config.sitl_host, world, config.sitl_ports, plant=plant)
    if config.fc.startswith(("msp:", "mavlink:")):
        return ExternalFc(params, config.fc)
    raise ValueError(f"flight controller {config.fc!r}: choose {', '.join(FC_MODES)}")


def make_sensor_source(config: SilConfig, plant: Plant, world: World, clock: SimClock,
                       fc_has_imu: bool):  # fmt: skip
    """The firmware's sensors for ``--sensors``: (a model writing ``Sensors`` directly or
    None, the virtual chips or None). With ``chips`` the barometer, compass and GNSS are
    the virtual chips the firmware's drivers read; the IMU comes from the flight controller
    over its link, or, with the inline FC, from the noisy model."""
    if config.sensors == "chips":
        rig = SensorRig(PlantTruth(plant, world), clock, seed=config.seed,
                        noise=config.noise_scale > 0)  # fmt: skip
        if fc_has_imu:
            return None, rig
        imu = make_sensors("noisy", world, config.seed, config.noise_scale)
        imu.slow = False
        return imu, rig
    sensors = make_sensors(config.sensors, world, config.seed, config.noise_scale)
    sensors.imu = not fc_has_imu
    return sensors, None


def _split_overrides(overrides: dict[str, Any]) -> tuple[dict, dict, dict]:
    firmware, plant, contact = {}, {}, {}
    for name, value in overrides.items():
        if name.startswith("plant."):
            plant[name[6:]] = value
        elif name.startswith("contact."):
            contact[name[8:]] = value
        elif name in PARAMS:
            firmware[name] = value
        else:
            raise ValueError(
                f"unknown parameter {name!r}: a firmware parameter (params.py), "
                "plant.<field> or contact.<field>"
            )
    return firmware, plant, contact


def build_world(config: SilConfig, scenario: Scenario) -> tuple[Params, Plant]:
    """The firmware parameters and the plant (with its obstacles) of a run."""
    fw_over, plant_over, contact_over = _split_overrides(config.overrides)
    params = Params({**scenario.params, **fw_over})
    try:
        contact_params = CONTACT_SETS[config.contact_set]
    except KeyError:
        raise ValueError(
            f"unknown contact set {config.contact_set!r}; choose from {', '.join(CONTACT_SETS)}"
        ) from None
    if contact_over:
        contact_params = contact_params.replace(**contact_over)
    walls = [Plane(1.0, 0.0, 0.0, -x) for x in scenario.walls]
    contact = ContactModel(walls, contact_params, variant=config.contact_variant) if walls else None
    plant = Plant(PlantParams.from_params(params, **plant_over), contact=contact)
    return params, plant


def run(config: SilConfig) -> SilResult:
    """Fly one scenario; return its series, contact events and metrics."""
    scenario = build_scenario(config.scenario, duration_s=config.duration_s, speed=config.speed)
    params, plant = build_world(config, scenario)
    world = World()
    clock = SimClock()
    faults = FaultPlan(config.faults, config.seed)
    faults.check_sensors(config.sensors == "chips")
    fc = make_flight_controller(config, params, clock, world, plant)
    sensors, rig = make_sensor_source(config, plant, world, clock, fc_has_imu=fc.measures_imu)
    log = None
    hal = rig.hal() if rig is not None else None
    fc_uart = fc.uart
    if faults:
        if rig is not None:
            faults.apply_rig(rig)
            hal = SensorHal(
                faults.wrap_i2c(hal.i2c, clock), faults.wrap_uart(hal.gps, clock, "gps")
            )
        if fc_uart is not None:
            fc_uart = faults.wrap_uart(fc_uart, clock, "fc")
        elif faults.of("fc", "uart:fc"):
            raise ValueError("FC link faults need a flight controller over a UART (--fc virtual)")
    if config.record is not None:
        if fc_uart is None:
            raise ValueError(
                "--record needs a flight controller over a UART (--fc virtual, msp:URL, ...): "
                "with --fc inline the IMU does not cross the HAL, so a rerun could not repeat it"
            )
        info = {"sil": config.to_header(), "tick_us": TICK_US, "start_us": 0}
        log = LogWriter(config.record, source="sim", params=dict(params), info=info)
        if hal is not None:
            hal = SensorHal(
                i2c=RecordingI2cBus(hal.i2c, log, clock, 0),
                gps=RecordingUart(hal.gps, log, clock, "gps"),
            )
        fc_uart = RecordingUart(fc_uart, log, clock, "fc")
    try:
        return _fly(config, scenario, params, plant, world, clock, fc, fc_uart, sensors, rig,
                    hal, log, faults)  # fmt: skip
    except BaseException:
        if log is not None:
            log.abort()
        raise
    finally:
        fc.close()


def _fly(config, scenario, params, plant, world, clock, fc, fc_uart, sensors, rig, hal, log,
         faults):  # fmt: skip
    if config.firmware not in FIRMWARES:
        raise ValueError(f"firmware {config.firmware!r}: choose {' or '.join(FIRMWARES)}")
    fw_cls: Any = Firmware
    if config.firmware == "c":
        from sim_bridge.twin.cfirmware import CFirmware  # cffi and a compiler: only for c

        fw_cls = CFirmware
    fw = fw_cls(params, hal=hal, fc=fc_uart, fc_protocol=fc.protocol)
    inline = fc.uart is None
    commands = sorted(scenario.commands, key=lambda c: c[0])
    ticks = round(scenario.duration_s * 1e6 / TICK_US)
    rec: dict[str, list[float]] = {name: [] for name in SERIES}
    contacts: list[ContactEvent] = []
    mode_changes: list[tuple[float, str]] = []
    in_contact = False
    watch_contacts = plant.contact is not None
    force = _ZERO3
    motors_cut = False
    crashed_at: float | None = None
    crash_reason = ""
    tumbled_at: float | None = None
    euler_plant = plant.params.model == "thesis"
    fc_link = fw.fc_link  # None with the inline FC: then the command is what is armed
    armed_ticks = 0
    was_armed = False
    ground_z = plant.params.ground_z_m - plant.params.gear_height_m  # CoG z on the gear
    top_z = ground_z  # the highest the CoG got (NED: the lowest z)
    last_arm: tuple[Result, int] | None = None  # the commander's last answer to arm()
    interrupted = False
    last_mode = None
    q16 = 1.0 / 65536
    m = fw.sensors
    commander = fw.commander
    outputs = OutputDigest()
    health_seen = 0
    health_events: list[tuple[float, str]] = []
    state = fw.state
    faulty = bool(faults)
    realtime = config.realtime or fc.realtime
    pacer = Pacer(TICK_US) if realtime and not fc.paces else None
    gc_was_enabled = gc.isenabled()
    if realtime:
        gc.disable()  # a collection pause is a late tick; the loop makes few cycles
    wall_start = time.perf_counter()
    k = 0
    try:
        for k in range(ticks):
            now = k * TICK_US
            t = now * 1e-6
            if pacer is not None:
                pacer.wait(k)
            clock.set(now)
            while commands and commands[0][0] <= t:
                due, name, args, *deadline = commands.pop(0)
                if log is not None:
                    log.command(now, name, args)
                if name == "cut_motors":
                    motors_cut = True
                    continue
                result = getattr(commander, name)(*args)
                if name == "arm":
                    last_arm = (result, commander.detail)
                # the operator presses again while the drone is not ready (sensors starting up,
                # not armed yet), as long as OPERATOR_RETRY_S allows
                limit = deadline[0] if deadline else due + OPERATOR_RETRY_S
                if result in RETRYABLE and t + OPERATOR_RETRY_EVERY_S <= limit:
                    bisect.insort(commands, (t + OPERATOR_RETRY_EVERY_S, name, args, limit),
                                  key=lambda c: c[0])  # fmt: skip
            pos, vel, att, rates, f_body, _ = plant.sensor_truth()
            if faulty:
                rates, f_body = faults.imu(now, rates, f_body)
            if rig is not None:
                rig.step(now)
            if sensors is not None:
                sensors.update((pos, vel, att, rates, f_body), m)
            if inline:
                m.battery_v = math.floor(plant.battery.voltage * 65536 + 0.5)
            m.link_rx_us = now
            cmd = fw.tick(now)
            outputs.add(cmd)
            pwm = fc.pwm(now, cmd, fw, rates, f_body, plant)
            if faulty:
                pwm = faults.motors(now, pwm)
            if state.health != health_seen:
                new = state.health & ~health_seen
                health_seen = state.health
                if k >= HEALTH_FROM_TICK:  # not the sensors' start-up
                    health_events += [(t, name) for name, bit in HEALTH_BITS.items() if new & bit]
            if motors_cut:
                pwm = (0.0, 0.0, 0.0, 0.0)
            armed = fc_link.armed if fc_link is not None else cmd.armed
            if armed:
                armed_ticks += 1
            elif was_armed and pos[2] < ground_z - AIRBORNE_M and not motors_cut:
                crashed_at, crash_reason = t, f"disarmed in the air at {ground_z - pos[2]:.2f} m"
                break
            was_armed = armed
            if pos[2] < top_z:
                top_z = pos[2]
            try:
                plant.step(pwm, TICK_US * 1e-6)
            except (ArithmeticError, ValueError):  # the state ran away (after a tumble)
                crashed_at, crash_reason = t, "the plant's state ran away"
                break
            roll, pitch, _ = plant.attitude()  # the read-outs the next tick's sensors use
            tilt = max(abs(roll), abs(pitch))
            if tumbled_at is None and tilt > TUMBLE_PITCH_RAD:
                tumbled_at = t  # tumbling, or upside down: control is lost
                if euler_plant:
                    # past ±90° of pitch the thesis's Euler-angle model is singular: the
                    # flight ends here (the rigid body follows the tumble to the ground)
                    crashed_at, crash_reason = t, "tumbled (roll or pitch past 80°)"
                    break
            vz, z = plant.velocity()[2], plant.position()[2]
            if vz > FALL_MPS and z > ground_z - TOUCHDOWN_M and not motors_cut:
                crashed_at, crash_reason = t, f"fell onto the ground at {vz:.1f} m/s"
                break
            # Contact is judged on the state after the step; the cheap flag of the next tick's
            # read-out is that state's, so the full contact state is only built while touching.
            if watch_contacts:
                now_touching = plant.in_contact()
                if now_touching:
                    cs = plant.contact_state()
                    f = cs.force_ned
                    if not in_contact:
                        contacts.append(ContactEvent(t, pos[0], vel, att[1]))
                    ev = contacts[-1]
                    ev.peak_force_n = max(
                        ev.peak_force_n, math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
                    )
                    for b in cs.bumpers:
                        if b.penetration_m > ev.max_penetration_m:
                            ev.max_penetration_m = b.penetration_m
                        if getattr(b, "housing_force_n", 0.0) > 0.0:
                            ev.housing = True
                    force = f
                elif in_contact:
                    contacts[-1].t_end_s = t
                    contacts[-1].v_out = plant.velocity()
                    if len(contacts) == 1 and scenario.on_contact_end is not None:
                        name, args = scenario.on_contact_end
                        getattr(commander, name)(*args)
                in_contact = now_touching
            if k % RECORD_EVERY == 0:
                sp, st = fw.setpoint, fw.state
                if sp.mode != last_mode:
                    last_mode = sp.mode
                    mode_changes.append((t, Mode(sp.mode).name))
                if not in_contact:
                    force = _ZERO3
                row = (
                    t, *pos, *vel, *att,
                    sp.pos_n * q16, sp.pos_e * q16, sp.pos_d * q16,
                    st.pos_n * q16, st.pos_e * q16, st.pos_d * q16,
                    cmd.throttle * q16, *pwm, sp.mode, float(in_contact), *force,
                    plant.battery.voltage, commander.mission_index,
                )  # fmt: skip
                for name, value in zip(SERIES, row, strict=True):
                    rec[name].append(value)
    except KeyboardInterrupt:  # Ctrl-C: the flight so far is measured
        interrupted = True
    wall_time = time.perf_counter() - wall_start
    if gc_was_enabled:
        gc.enable()
    if log is not None:
        log.close(end_us=k * TICK_US, digest=outputs.hexdigest())
    series = {name: np.asarray(values, dtype=float) for name, values in rec.items()}
    flown = k if interrupted else ticks if crashed_at is None else k + 1
    sim_time = flown * TICK_US * 1e-6
    if crashed_at is not None and in_contact:
        contacts[-1].t_end_s = crashed_at
    metrics: dict[str, Any] = {}
    for kind in scenario.metrics:
        metrics.update(METRICS[kind](series, contacts, scenario, plant.params))
    metrics["crashed"] = crashed_at is not None
    if crashed_at is not None:
        metrics["crash_time_s"] = round(crashed_at, 3)
        metrics["crash_reason"] = crash_reason
        if metrics.get("control_kept") is None and contacts:
            metrics["control_kept"] = False
    metrics["tumbled"] = tumbled_at is not None
    if tumbled_at is not None:
        metrics["tumble_time_s"] = round(tumbled_at, 3)
        if metrics.get("control_kept"):
            metrics["control_kept"] = False
    metrics.update(_flight_metrics(series, armed_ticks, ground_z - top_z, params))
    metrics.update(estimate_metrics(series, contacts, AIRBORNE_M, TOUCHDOWN_M))
    if "control_kept" not in metrics:
        metrics["control_kept"] = metrics["airborne"] and crashed_at is None
    metrics.update(fc.metrics())
    if fc_link is not None:
        metrics.update(_fc_link_metrics(fc_link))
    if pacer is not None:
        metrics.update(pacer.report().to_dict())
    metrics["health_events"] = [f"{t_s:.2f} {name}" for t_s, name in health_events]
    metrics["firmware_digest"] = outputs.hexdigest()
    metrics["sim_time_s"] = round(sim_time, 3)
    metrics["wall_time_s"] = round(wall_time, 3)
    metrics["realtime_factor"] = round(sim_time / wall_time, 1) if wall_time > 0 else None
    failure = _failure(metrics, last_arm, fc_link)
    return SilResult(config, scenario, series, contacts, metrics, mode_changes, failure,
                     interrupted)  # fmt: skip


def _fc_link_metrics(fc_link: Any) -> dict[str, Any]:
    """What the firmware learned of its flight controller: who it is and the accelerometer
    scale it found at rest (docs/flight-logic.md)."""
    api = getattr(fc_link, "api_version", None)
    return {
        "fc_identified": getattr(fc_link, "variant", "") or None,
        "fc_api_version": None if api is None else f"{api[0]}.{api[1]}",
        "fc_acc_lsb_per_g": getattr(fc_link, "acc_lsb_per_g", None),
    }


def _flight_metrics(series, armed_ticks: int, top_m: float, params: Params) -> dict[str, Any]:
    """Whether the run flew: ``armed_s`` (time the FC was armed, or with the inline FC the
    command), ``airborne`` (the gear ``AIRBORNE_M`` above the ground at some point),
    ``max_altitude_m`` (of the gear), ``reached_setpoint`` (in flight, within
    ``cmd.waypoint_radius`` of the setpoint at some sample), ``landed`` (it flew and ends on
    the ground, LANDED or DISARMED)."""
    flying = np.isin(series["mode"], [int(m) for m in FLYING_MODES])
    err = np.abs(series["z"] - series["sp_z"])
    reached = bool(np.any(flying & (err <= params["cmd.waypoint_radius"])))
    on_ground = series["z"][-1] - series["z"].max() > -TOUCHDOWN_M if len(series["z"]) else True
    landed = bool(on_ground and series["mode"][-1] in (int(Mode.LANDED), int(Mode.DISARMED)))
    return {
        "armed_s": round(armed_ticks * TICK_US * 1e-6, 3),
        "airborne": bool(top_m > AIRBORNE_M),
        "max_altitude_m": round(top_m, 3),
        "reached_setpoint": reached,
        "landed": bool(top_m > AIRBORNE_M) and landed,  # flew, and ended on the ground
    }


def _failure(metrics: dict[str, Any], last_arm, fc_link) -> str | None:
    """One line saying why a run did not do its job, or None: every scenario must arm and
    leave the ground."""
    if metrics["armed_s"] == 0:
        if last_arm is not None and not last_arm[0].ok:
            result, detail = last_arm
            why = f"ARM answered {result.name}"
            if result is Result.SENSOR_UNHEALTHY and detail:
                why += " (" + ", ".join(n for n, b in HEALTH_BITS.items() if detail & b) + ")"
            elif result is Result.BATTERY_LOW:
                why += f" ({detail / 1000:.2f} V)"
            return f"the drone never armed: {why}"
        flags = getattr(fc_link, "arming_flags", 0)
        if flags:
            names = msp.arming_disable_flag_names(
                flags, fc_link.arming_flag_count, api_version=fc_link.api_version
            )
            return f"the flight controller never armed: arming disabled by {' '.join(names)}"
        return "the drone never armed"
    if not metrics["airborne"]:
        return f"the drone armed but never left the ground ({metrics['max_altitude_m']} m)"
    return None
