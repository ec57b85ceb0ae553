"""The software-in-the-loop runner: the world and the firmware in lockstep at 1 kHz.

One tick::

    sensors (truth / noisy / chips) ─► Firmware.tick ─► flight controller (inline / MSP)
        ▲                                                    │ motor PWM
        └──────────────────── plant.step(1 ms) ◄─────────────┘

The runner owns the plant (``sim_bridge.plant``), its obstacles (``sim_bridge.contact``),
a sensor source (``sim_bridge.sensing``: ``--sensors truth`` or ``noisy``), the firmware
(``firmware_ref.firmware.Firmware``) and a flight controller (``sim_bridge.fc_inline``:
``--fc inline``, the attitude cascade inside the loop as in the thesis). The sensor source
and the flight controller are the two seams a later issue fills with byte-level chips and
an MSP-speaking F411. Nothing waits on the wall clock: the run is deterministic given the
scenario, the seed and the parameters.

The result carries the time series (100 Hz), the contact events (1 kHz resolution) and the
scenario's metrics, named with their units.
"""

from __future__ import annotations

import bisect
import csv
import gc
import hashlib
import itertools
import json
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_ref.commander import MISSIONS, Mode, Result
from firmware_ref.drivers.suite import SensorHal
from firmware_ref.firmware import FcCommand, Firmware
from firmware_ref.params import PARAMS, Params
from protocol.fleet import HEALTH_BITS
from sim_bridge.betaflight import betaflight_to_thesis
from sim_bridge.clock import SimClock
from sim_bridge.contact import CONTACT_SETS, ContactModel, Plane
from sim_bridge.devices.uart import UartLink
from sim_bridge.faults import FaultPlan
from sim_bridge.fc_inline import InlineFlightController
from sim_bridge.pacing import Pacer
from sim_bridge.plant import Plant, PlantParams
from sim_bridge.recorder import LogWriter, RecordingI2cBus, RecordingUart
from sim_bridge.scenarios import Scenario, build_scenario
from sim_bridge.sensing import PlantTruth, make_sensors
from sim_bridge.sensors import SensorRig
from sim_bridge.world import World

__all__ = ["SERIES", "ContactEvent", "SilConfig", "SilResult", "VirtualFc", "run"]

TICK_US = 1000
RECORD_EVERY = 10  # ticks: the time series is 100 Hz
KEPT_WINDOW_S = 5.0
TUMBLE_PITCH_RAD = math.radians(80.0)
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
)  # fmt: skip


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
    faults: list[str] = field(default_factory=list)  # --fault specs (sim_bridge.faults)
    realtime: bool = False  # pace the ticks against the wall clock (sim_bridge.pacing)
    fc_pty: bool = False  # the virtual F411 behind a pseudo-terminal (its path announced)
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
            "faults": list(self.faults),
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


@dataclass
class SilResult:
    config: SilConfig
    scenario: Scenario
    series: dict[str, np.ndarray]
    contacts: list[ContactEvent]
    metrics: dict[str, Any]
    mode_changes: list[tuple[float, str]]

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.name,
            "seed": self.config.seed,
            "sensors": self.config.sensors,
            "fc": self.config.fc,
            "metrics": self.metrics,
        }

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


class OutputDigest:
    """A running digest of the firmware's output (every tick's ``FcCommand``): two runs with
    the same digest commanded the flight controller identically, bit for bit."""

    def __init__(self) -> None:
        self._h = hashlib.blake2b(digest_size=16)
        self._last: tuple[int, ...] | None = None
        self._pack = struct.Struct("<6q").pack

    def add(self, cmd: FcCommand) -> None:
        t = cmd.as_tuple()
        if t != self._last:
            self._last = t
            self._h.update(self._pack(*t))
        else:
            self._h.update(b".")

    def hexdigest(self) -> str:
        return self._h.hexdigest()


# -- flight controllers -----------------------------------------------------------------------


class _InlineFc:
    """``--fc inline``: the attitude cascade inside the loop (``sim_bridge.fc_inline``)."""

    uart = None
    measures_imu = False
    realtime = False  # needs the wall clock (an external flight controller does)

    def __init__(self, params: Params) -> None:
        self.fc = InlineFlightController(params, TICK_US)

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        est, m = fw.attitude, fw.sensors
        return self.fc.update(cmd, (est.roll, est.pitch, est.yaw), (m.p, m.q, m.r))

    def metrics(self) -> dict[str, Any]:
        return {}


class VirtualFc:
    """``--fc virtual``: the virtual F411 behind a simulated UART at ``fc.baud``, speaking MSP
    (or, ``virtual-mavlink``, MAVLink) to the firmware's FC link, measuring the IMU itself."""

    measures_imu = True
    realtime = False

    def __init__(self, params: Params, clock: SimClock, seed: int, protocol: str = "msp") -> None:
        from sim_bridge.flight_controller import F411Config, VirtualF411

        baud = params["fc.baud"]
        self.protocol = protocol
        self.line = UartLink(clock, host_baud=baud, device_baud=baud)
        self.uart = self.line.host
        # the scenario's t = 0 is taken as well after power-on: Betaflight's 5 s boot grace
        # has passed
        config = F411Config(boot_grace_s=0.0, protocol=protocol)
        self.fc = VirtualF411(self.line.device, params, config, seed=seed)

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        b = plant.battery
        return self.fc.step(now_us, rates, f_body, (b.voltage, b.current_a, b.mah_drawn))

    def metrics(self) -> dict[str, Any]:
        return {}


class _PtyFc(VirtualFc):
    """``--fc virtual --fc-pty``: the virtual F411 behind a real pseudo-terminal; the
    firmware's FC link opens the terminal by its path through pyserial, as it would open
    ``/dev/ttyUSB0``. A pty carries bytes as fast as they come (no baud timing)."""

    def __init__(self, params: Params, clock: SimClock, seed: int, announce) -> None:
        from sim_bridge.flight_controller import F411Config, VirtualF411
        from sim_bridge.links import PtyLink, open_link

        baud = params["fc.baud"]
        self.pty = PtyLink(baud)
        self.fc = VirtualF411(self.pty, params, F411Config(boot_grace_s=0.0), seed=seed)
        if announce is not None:
            announce(f"virtual F411 on {self.pty.path}")
        self.uart = open_link(self.pty.path, baud=baud)
        self.path = self.pty.path

    def close(self) -> None:
        self.uart.close()
        self.pty.close()


class _SitlFc:
    """``--fc betaflight-sitl``: Betaflight's SITL build is the flight controller. The plant
    feeds its state packet over UDP and flies the motor outputs it sends back; the firmware's
    FC link talks MSP to SITL's UART1 TCP port. Runs in real time: SITL's clock follows
    the packets' pace, so the bridge paces each state packet against the wall clock itself
    (sim time trailing wall time by ``trail_s``); see docs/betaflight-sitl.md."""

    measures_imu = True
    realtime = False  # the bridge paces; a second pacer would only see its trail as lateness

    def __init__(self, params: Params, host: str, world: World, ports: dict[str, int]) -> None:
        from sim_bridge.betaflight import BetaflightSitl
        from sim_bridge.links import open_link

        self.sitl = BetaflightSitl(host, **ports)
        self.world = world
        try:
            self.uart = open_link(self.sitl.msp_url, baud=params["fc.baud"])
        except OSError as exc:
            self.sitl.close()
            raise ValueError(
                f"cannot reach Betaflight SITL's MSP port at {self.sitl.msp_url} ({exc}); "
                "is SITL running? see docs/betaflight-sitl.md"
            ) from None

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        return self.sitl.exchange(now_us * 1e-6, plant, self.world)

    def metrics(self) -> dict[str, Any]:
        st = self.sitl.stats()
        return {"sitl_reply_fraction": st.get("reply_fraction"),
                "sitl_latency_median_s": st.get("latency_median_s"),
                "sitl_clock_ratio_mean": st.get("clock_ratio_mean")}  # fmt: skip

    def close(self) -> None:
        self.uart.close()
        self.sitl.close()


class _ExternalFc:
    """``--fc msp:URL`` / ``mavlink:URL``: a flight controller outside the simulation (a real
    F411 on a serial port, SITL's MSP port, INAV/ArduPilot), reached through a link spec
    (``sim_bridge.links``). It measures its own IMU, which the plant cannot move, so this is a
    bench run: the firmware identifies it, arms it and sends it the sticks in real time, and
    the plant's motors follow what the FC reports it drives (MSP_MOTOR polled with
    ``fc.poll_motors``; MAVLink SERVO_OUTPUT_RAW), in Betaflight's QUADX order for MSP."""

    measures_imu = True
    realtime = True

    def __init__(self, params: Params, spec: str) -> None:
        from sim_bridge.links import open_link

        protocol, _, url = spec.partition(":")
        if not url:
            raise ValueError(f"--fc {spec!r}: give the FC's link, e.g. msp:/dev/ttyACM0 or "
                             "msp:socket://127.0.0.1:5761")  # fmt: skip
        self.protocol = protocol
        if protocol == "msp":
            params.update({"fc.poll_motors": True})
        self.uart = open_link(url, baud=params["fc.baud"])

    def pwm(self, now_us, cmd, fw, rates, f_body, plant):
        us = fw.fc_link.motor_us
        if len(us) < 4:
            return (0.0, 0.0, 0.0, 0.0)
        if self.protocol == "msp":
            us = betaflight_to_thesis(us[:4])
        return tuple(min(max((u - 1000) / 1000.0, 0.0), 1.0) for u in us[:4])

    def metrics(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        self.uart.close()


FC_MODES = ("virtual", "virtual-mavlink", "inline", "betaflight-sitl", "msp:URL", "mavlink:URL")


def make_flight_controller(config: SilConfig, params: Params, clock: SimClock, world: World):
    """The flight controller of ``--fc``: ``virtual`` (over an in-memory UART, or a pty
    with ``fc_pty``), ``inline`` or ``betaflight-sitl``."""
    if config.fc == "inline":
        return _InlineFc(params)
    if config.fc == "virtual":
        if config.fc_pty:
            return _PtyFc(params, clock, config.seed, config.announce)
        return VirtualFc(params, clock, config.seed)
    if config.fc == "virtual-mavlink":
        return VirtualFc(params, clock, config.seed, protocol="mavlink")
    if config.fc == "betaflight-sitl":
        return _SitlFc(params, config.sitl_host, world, config.sitl_ports)
    if config.fc.startswith(("msp:", "mavlink:")):
        return _ExternalFc(params, config.fc)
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
    fc = make_flight_controller(config, params, clock, world)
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
        if hasattr(fc, "close"):
            fc.close()


def _fly(config, scenario, params, plant, world, clock, fc, fc_uart, sensors, rig, hal, log,
         faults):  # fmt: skip
    fw = Firmware(params, hal=hal, fc=fc_uart, fc_protocol=getattr(fc, "protocol", "msp"))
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
    last_mode = None
    q16 = 1.0 / 65536
    m = fw.sensors
    commander = fw.commander
    outputs = OutputDigest()
    health_seen = 0
    health_events: list[tuple[float, str]] = []
    state = fw.state
    faulty = bool(faults)
    pacer = Pacer(TICK_US) if config.realtime or fc.realtime else None
    gc_was_enabled = gc.isenabled()
    if pacer is not None:
        gc.disable()  # a collection pause is a late tick; the loop makes few cycles
    wall_start = time.perf_counter()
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
        try:
            plant.step(pwm, TICK_US * 1e-6)
        except (ArithmeticError, ValueError):  # the state ran away (after a tumble)
            crashed_at = t
            break
        if abs(plant.x[2]) > TUMBLE_PITCH_RAD:
            # The drone tumbles: past ±90° of pitch the thesis's Euler-angle model is
            # singular. Control is lost; the flight ends here.
            crashed_at = t
            break
        # Contact is judged on the state after the step; the cheap flag of the next tick's
        # read-out is that state's, so the full contact state is only built while touching.
        if watch_contacts:
            now_touching = plant.in_contact()
            if now_touching:
                f = plant.contact_state().force_ned
                if not in_contact:
                    contacts.append(ContactEvent(t, pos[0], vel, att[1]))
                ev = contacts[-1]
                ev.peak_force_n = max(ev.peak_force_n, math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2))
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
                plant.battery.voltage,
            )  # fmt: skip
            for name, value in zip(SERIES, row, strict=True):
                rec[name].append(value)
    wall_time = time.perf_counter() - wall_start
    if gc_was_enabled:
        gc.enable()
    if log is not None:
        log.close(end_us=k * TICK_US, digest=outputs.hexdigest())
    series = {name: np.asarray(values, dtype=float) for name, values in rec.items()}
    sim_time = (ticks if crashed_at is None else k + 1) * TICK_US * 1e-6
    if crashed_at is not None and in_contact:
        contacts[-1].t_end_s = crashed_at
    metrics: dict[str, Any] = {}
    for kind in scenario.metrics:
        metrics.update(METRICS[kind](series, contacts, scenario, plant.params))
    metrics["crashed"] = crashed_at is not None
    if crashed_at is not None:
        metrics["crash_time_s"] = round(crashed_at, 3)
        if metrics.get("control_kept") is None and contacts:
            metrics["control_kept"] = False
    metrics.update(fc.metrics())
    if pacer is not None:
        metrics.update(pacer.report().to_dict())
    metrics["health_events"] = [f"{t_s:.2f} {name}" for t_s, name in health_events]
    metrics["firmware_digest"] = outputs.hexdigest()
    metrics["sim_time_s"] = round(sim_time, 3)
    metrics["wall_time_s"] = round(wall_time, 3)
    metrics["realtime_factor"] = round(sim_time / wall_time, 1) if wall_time > 0 else None
    return SilResult(config, scenario, series, contacts, metrics, mode_changes)


# -- metrics ----------------------------------------------------------------------------------


def _after(series: dict[str, np.ndarray], t0: float) -> np.ndarray:
    return series["t"] >= t0


def hover_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Altitude error statistics once the take-off has settled."""
    sel = _after(series, scenario.settle_s)
    if not sel.any():  # a run shorter than the settling time
        return {"altitude_error_rms_m": None, "altitude_error_max_m": None,
                "altitude_error_mean_m": None}  # fmt: skip
    err = series["z"][sel] - series["sp_z"][sel]
    return {
        "altitude_error_rms_m": round(float(np.sqrt(np.mean(err**2))), 4),
        "altitude_error_max_m": round(float(np.max(np.abs(err))), 4),
        "altitude_error_mean_m": round(float(np.mean(err)), 4),
    }


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (N×3) to the polyline ``path`` (M×3)."""
    best = np.full(len(points), np.inf)
    for a, b in itertools.pairwise(path):
        ab = b - a
        u = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        closest = a + u[:, None] * ab
        best = np.minimum(best, np.linalg.norm(points - closest, axis=1))
    return best


def tracking_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Tracking along the mission, from ``settle_s`` after it started to its end (mode
    MISSION): ``tracking_error_m`` is the mean distance to the path (the polyline through
    the waypoints: how far the drone strays from the route, the thesis's "path tracking"),
    ``setpoint_error_m`` the mean distance to the moving setpoint (the route as a function
    of time; it adds the lag behind the setpoint, which the thesis's drag-free plant and
    derivative-on-error PID did not have, see docs/results.md)."""
    mission = series["mode"] == int(Mode.MISSION)
    if not mission.any():
        return {"tracking_error_m": None, "tracking_error_max_m": None, "setpoint_error_m": None,
                "mission_time_s": 0.0, "mission_complete": False}  # fmt: skip
    t_start = series["t"][mission][0]
    sel = mission & _after(series, t_start + scenario.settle_s)
    pos = np.stack([series["x"][sel], series["y"][sel], series["z"][sel]], axis=1)
    sp = np.stack([series["sp_x"][sel], series["sp_y"][sel], series["sp_z"][sel]], axis=1)
    d = np.linalg.norm(pos - sp, axis=1)
    waypoints = next(args[0] for _, name, args in scenario.commands if name == "start_mission")
    path = np.asarray(MISSIONS[waypoints] if isinstance(waypoints, str) else waypoints, float)
    off_path = _distance_to_path(pos, path)
    if not len(off_path):  # the run ended before the mission settled
        return {"tracking_error_m": None, "tracking_error_max_m": None, "setpoint_error_m": None,
                "mission_time_s": round(float(series["t"][mission][-1] - t_start), 2),
                "mission_complete": False}  # fmt: skip
    return {
        "tracking_error_m": round(float(np.mean(off_path)), 4),
        "tracking_error_max_m": round(float(np.max(off_path)), 4),
        "setpoint_error_m": round(float(np.mean(d)), 4),
        "mission_time_s": round(float(series["t"][mission][-1] - t_start), 2),
        "mission_complete": bool(series["mode"][-1] != int(Mode.MISSION)),
    }


def impact_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """The first wall contact: where it began, how fast, how long, how hard, the CoR of the
    CoG's X velocity |v_out|/|v_in|, the approach pitch, and whether control was kept (for
    the ``KEPT_WINDOW_S`` after the impact the drone stayed upright, off the ground, within
    1 m of its altitude setpoint)."""
    if not contacts:
        return {"contact_start_x_m": None, "impact_speed_mps": None, "cor": None,
                "impact_duration_s": None, "peak_contact_force_n": None,
                "approach_pitch_deg": None, "control_kept": None, "contacts": 0}  # fmt: skip
    c = contacts[0]
    v_in = abs(c.v_in[0])
    cor = abs(c.v_out[0]) / v_in if c.v_out is not None and v_in > 0 else None
    t0 = c.t_end_s or c.t_start_s
    after = _after(series, t0) & (series["t"] <= t0 + KEPT_WINDOW_S)
    kept = (
        bool(
            np.all(np.abs(series["z"][after] - series["sp_z"][after]) < 1.0)
            and np.all(np.abs(series["roll"][after]) < math.radians(30))
            and np.all(np.abs(series["pitch"][after]) < math.radians(30))
            and np.all(series["z"][after] < -0.3)
        )
        if t0 + KEPT_WINDOW_S <= series["t"][-1]
        else None
    )
    return {
        "contact_start_x_m": round(c.x_start_m, 4),
        "impact_speed_mps": round(v_in, 4),
        "cor": None if cor is None else round(cor, 4),
        "impact_duration_s": None if c.t_end_s is None else round(c.t_end_s - c.t_start_s, 4),
        "peak_contact_force_n": round(c.peak_force_n, 3),
        "approach_pitch_deg": round(math.degrees(c.pitch_in_rad), 2),
        "control_kept": kept,
        "contacts": len(contacts),
    }


def freefall_metrics(series, contacts, scenario, plant_params) -> dict[str, Any]:
    """Fall height (of the landing gear), time and impact speed on the ground after the
    motors were cut, with the analytic fall through linear drag c for comparison:
    v(t) = v_T·(1 − e^(−t/τ)), τ = m/c, v_T = g·τ (without drag v = √(2gh))."""
    cut_t = next(t for t, name, _ in scenario.commands if name == "cut_motors")
    sel = _after(series, cut_t)
    z, vz, t = series["z"][sel], series["vz"][sel], series["t"][sel]
    h = -float(z[0]) - plant_params.gear_height_m
    i_hit = int(np.argmax(vz)) if len(vz) else 0
    g, m, c = plant_params.gravity, plant_params.mass, plant_params.drag_n_per_mps
    if c > 0:
        tau = m / c
        v_t = g * tau
        # time to fall h: h = v_T·(t − τ(1 − e^(−t/τ))), solved by Newton's method
        fall_t = math.sqrt(2 * h / g)
        for _ in range(30):
            e = math.exp(-fall_t / tau)
            fall_t -= (v_t * (fall_t - tau * (1 - e)) - h) / (v_t * (1 - e))
        v_analytic = v_t * (1 - math.exp(-fall_t / tau))
    else:
        v_analytic = math.sqrt(2 * g * max(h, 0.0))
    return {
        "fall_height_m": round(h, 3),
        "impact_speed_mps": round(float(vz[i_hit]), 3),
        "analytic_impact_speed_mps": round(v_analytic, 3),
        "fall_time_s": round(float(t[i_hit] - t[0]), 3),
        "no_drag_impact_speed_mps": round(math.sqrt(2 * g * max(h, 0.0)), 3),
    }


METRICS = {
    "hover": hover_metrics,
    "tracking": tracking_metrics,
    "impact": impact_metrics,
    "freefall": freefall_metrics,
}
