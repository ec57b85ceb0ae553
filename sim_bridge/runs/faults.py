"""Fault injection for SIL runs and tests: one vocabulary, ``--fault SPEC`` (repeatable).

A spec is ``TARGET:MODE@START`` or ``TARGET:MODE@START-END`` (seconds of simulated time; no
end: to the end of the run):

==========================  ==================================================================
spec                        effect
==========================  ==================================================================
``baro:off@20``             the MS5611 stops answering (every transaction to 0x77 NACKs)
``mag:off@20``              the IST8310 stops answering (0x0E NACKs)
``gps:off@30``              the NEO-M8 sends nothing (a loose connector)
``baro:stuck@20``           the chip's answers freeze: each read returns, byte for byte, what
                            it returned first after 20 s (a hung chip)
``mag:stuck@20``            likewise for the IST8310
``gps:stuck@20``            the receiver keeps reporting the position of t = 20 s
``baro:glitch=+5m@20``      the barometer reads 5 m higher from 20 s (a step; give an end for
                            a jump that comes back)
``gps:glitch=+10m@20``      the fix jumps 10 m north
``mag:glitch=+30deg@20``    the compass reads the heading 30° off (a magnetic disturbance)
``baro:noise=0.5@20``       extra Gaussian noise, σ in the glitch's unit (m, m, deg)
``imu:stuck@20``            the flight controller's IMU repeats its last truth
``imu:glitch=+0.1@20``      a gyro bias of 0.1 rad/s on every axis
``imu:noise=0.05@20``       extra noise, σ rad/s on the gyro and m/s² on the accelerometer
``i2c:nack@12-12.5``        every I2C transaction NACKs (a disturbed bus)
``i2c:stuck@12-12.5``       the bus is held low (transactions fail as bus errors)
``uart:gps:garbage=0.01@0`` each byte from the receiver is corrupted with probability 0.01
``uart:fc:garbage=0.01@0``  likewise on the flight controller's line
``fc:silent@40``            the FC's line goes dead both ways (a cut cable)
``motor3:out@25``           motor 3 (thesis numbering 1..4) delivers no thrust
==========================  ==================================================================

Sensor faults act on the virtual chips (``--sensors chips``); ``imu`` on what the flight
controller measures. Every random draw comes from the run's seed, so the same seed and faults
give the same run. A bad spec raises ``ValueError`` naming it.
"""

from __future__ import annotations

import dataclasses
import math
import random
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from firmware_ref.hal import I2cBusStuck, I2cNack
from sim_bridge.world.truth import TruthSample

__all__ = ["Fault", "FaultPlan", "parse_fault"]

SENSORS = {"baro", "mag", "gps", "imu"}
ADDRESS = {"baro": 0x77, "mag": 0x0E}
_UNITS = {"baro": "m", "gps": "m", "mag": "deg", "imu": ""}
_SPEC = re.compile(
    r"^(?P<target>[a-z][a-z0-9]*(?::[a-z]+)?):(?P<mode>[a-z]+)(?:=(?P<value>[+-]?[0-9.]+(?:e-?[0-9]+)?)"
    r"(?P<unit>[a-z]*))?(?:@(?P<start>[0-9.]*)(?:-(?P<end>[0-9.]+))?)?$"
)
_MODES = {
    "baro": {"off", "stuck", "glitch", "noise"},
    "mag": {"off", "stuck", "glitch", "noise"},
    "gps": {"off", "stuck", "glitch", "noise"},
    "imu": {"stuck", "glitch", "noise"},
    "i2c": {"nack", "stuck"},
    "uart:gps": {"garbage"},
    "uart:fc": {"garbage"},
    "fc": {"silent"},
    "motor1": {"out"},
    "motor2": {"out"},
    "motor3": {"out"},
    "motor4": {"out"},
}
_NEEDS_VALUE = {"glitch", "noise", "garbage"}


@dataclass(frozen=True)
class Fault:
    """One parsed fault: ``target`` (``baro``, ``uart:gps``, ``motor3``…), ``mode``, the
    ``value`` in the target's unit, and the window [start_us, end_us) (end None: open)."""

    spec: str
    target: str
    mode: str
    value: float | None
    start_us: int
    end_us: int | None

    def active(self, t_us: int) -> bool:
        return t_us >= self.start_us and (self.end_us is None or t_us < self.end_us)


def parse_fault(spec: str) -> Fault:
    """Parse one ``--fault`` spec (module docstring); raises ValueError naming it."""
    m = _SPEC.match(spec.strip().lower())
    if m is None:
        raise ValueError(
            f"fault {spec!r}: expected TARGET:MODE[=VALUE]@START[-END], e.g. gps:off@30"
        )
    target, mode = m["target"], m["mode"]
    if target not in _MODES:
        raise ValueError(f"fault {spec!r}: unknown target {target!r}; one of {', '.join(_MODES)}")
    if mode not in _MODES[target]:
        modes = ", ".join(sorted(_MODES[target]))
        raise ValueError(f"fault {spec!r}: {target} has no mode {mode!r}; one of {modes}")
    value = float(m["value"]) if m["value"] is not None else None
    if (value is None) == (mode in _NEEDS_VALUE):
        need = "needs a value (=X)" if mode in _NEEDS_VALUE else "takes no value"
        raise ValueError(f"fault {spec!r}: {mode} {need}")
    unit = m["unit"] or ""
    want = _UNITS.get(target, "")
    if unit and unit != want:
        raise ValueError(f"fault {spec!r}: {target} values are in {want or 'plain numbers'}")
    if mode == "garbage" and not 0.0 <= value <= 1.0:  # type: ignore[operator]
        raise ValueError(f"fault {spec!r}: a garbage probability must be in [0, 1]")
    if mode == "noise" and value < 0:  # type: ignore[operator]
        raise ValueError(f"fault {spec!r}: a noise sigma must not be negative")
    if not m["start"]:
        raise ValueError(f"fault {spec!r}: give when it starts, @START in seconds (e.g. @0)")
    start = float(m["start"])
    end = float(m["end"]) if m["end"] else None
    if end is not None and end <= start:
        raise ValueError(f"fault {spec!r}: the end {end} s is not after the start {start} s")
    return Fault(
        spec, target, mode, value, round(start * 1e6), None if end is None else round(end * 1e6)
    )


class FaultyTruth:
    """A chip's view of the truth with its sensor's faults (stuck, glitch, noise)."""

    def __init__(
        self, inner: Any, sensor: str, faults: Sequence[Fault], rng: random.Random
    ) -> None:
        self.inner = inner
        self.sensor = sensor
        self.faults = list(faults)
        self.rng = rng
        self._frozen: dict[str, TruthSample] = {}

    def sample(self, t_us: int) -> TruthSample:
        s = self.inner.sample(t_us)
        for f in self.faults:
            if not f.active(t_us):
                continue
            if f.mode == "stuck":
                s = self._frozen.setdefault(f.spec, s)
            elif f.mode == "glitch":
                s = self._offset(s, f.value)
            elif f.mode == "noise":
                s = self._offset(s, self.rng.gauss(0.0, f.value))
        return s

    def _offset(self, s: TruthSample, amount: float) -> TruthSample:
        if self.sensor == "baro":  # higher altitude: up is −z
            return dataclasses.replace(s, pos=(s.pos[0], s.pos[1], s.pos[2] - amount))
        if self.sensor == "gps":
            return dataclasses.replace(s, pos=(s.pos[0] + amount, s.pos[1], s.pos[2]))
        roll, pitch, yaw = s.attitude  # mag: the heading the field appears at
        return dataclasses.replace(s, attitude=(roll, pitch, yaw + math.radians(amount)))


class FaultyI2cBus:
    """An I2C bus with fault windows: the whole bus NACKing or held low, one chip absent
    (``off``) or hung (``stuck``: a read repeats the first answer it gave after the fault
    began to the same request after the same previous command)."""

    def __init__(self, inner: Any, clock: Any, faults: Sequence[tuple[Fault, int | None]]) -> None:
        self.inner = inner
        self.clock = clock
        self.faults = list(faults)  # (fault, address or None for all)
        self._frozen: dict[tuple, bytes] = {}
        self._last_write: dict[int, bytes] = {}

    def transfer(self, addr: int, write: bytes, read_len: int) -> bytes:
        now = self.clock.now_us()
        prev = self._last_write.get(addr, b"")
        self._last_write[addr] = write
        for f, only in self.faults:
            if not f.active(now) or (only is not None and only != addr):
                continue
            if only is None and f.mode == "stuck":
                raise I2cBusStuck(f"bus held low (fault {f.spec})")
            if f.mode in ("nack", "off"):
                raise I2cNack(f"0x{addr:02X} did not acknowledge (fault {f.spec})")
            if f.mode == "stuck" and read_len:
                key = (addr, prev, write, read_len)
                if key not in self._frozen:
                    self._frozen[key] = self.inner.transfer(addr, write, read_len)
                return self._frozen[key]
        return self.inner.transfer(addr, write, read_len)


class FaultyUart:
    """A UART whose received bytes are corrupted with a probability, and which goes dead
    both ways in a silent window."""

    def __init__(self, inner: Any, clock: Any, faults: Sequence[Fault], rng: random.Random) -> None:
        self.inner = inner
        self.clock = clock
        self.faults = list(faults)
        self.rng = rng

    def read(self, max_bytes: int = 4096) -> bytes:
        data = self.inner.read(max_bytes)
        now = self.clock.now_us()
        for f in self.faults:
            if not f.active(now):
                continue
            if f.mode == "silent":
                return b""
            if f.mode == "garbage" and data:
                rnd = self.rng.random
                data = bytes(b ^ (1 + int(rnd() * 255)) if rnd() < f.value else b for b in data)
        return data

    def write(self, data: bytes) -> None:
        now = self.clock.now_us()
        if any(f.mode == "silent" and f.active(now) for f in self.faults):
            return
        self.inner.write(data)

    @property
    def baudrate(self) -> int:
        return self.inner.baudrate

    def set_baudrate(self, baud: int) -> None:
        self.inner.set_baudrate(baud)


class FaultPlan:
    """The faults of one run, applied where they act. ``apply_rig`` before the run wraps
    the chips' truths and the buses; ``imu`` and ``motors`` run each tick."""

    def __init__(self, specs: Iterable[str] = (), seed: int = 0) -> None:
        self.faults = [parse_fault(s) for s in specs]
        self.rng = random.Random(f"faults:{seed}")
        self._imu_frozen: tuple | None = None

    def __bool__(self) -> bool:
        return bool(self.faults)

    def of(self, *targets: str) -> list[Fault]:
        return [f for f in self.faults if f.target in targets]

    def check_sensors(self, chips: bool) -> None:
        if not chips and self.of("baro", "mag", "gps", "i2c", "uart:gps"):
            raise ValueError("sensor and bus faults act on the virtual chips: use --sensors chips")

    def apply_rig(self, rig: Any) -> None:
        """Wrap each chip's truth with its sensor's faults; mute the receiver where off."""
        for sensor, chip in (("baro", rig.baro), ("mag", rig.compass), ("gps", rig.receiver)):
            modes = ("stuck", "glitch", "noise") if sensor == "gps" else ("glitch", "noise")
            faults = [f for f in self.of(sensor) if f.mode in modes]
            if faults:
                chip.truth = FaultyTruth(chip.truth, sensor, faults, self.rng)
        for f in self.of("gps"):
            if f.mode == "off":
                rig.receiver.mute(f.start_us, f.end_us if f.end_us is not None else 1 << 62)

    def wrap_i2c(self, bus: Any, clock: Any) -> Any:
        faults = [(f, None) for f in self.of("i2c")]
        faults += [
            (f, ADDRESS[f.target]) for f in self.of("baro", "mag") if f.mode in ("off", "stuck")
        ]
        return FaultyI2cBus(bus, clock, faults) if faults else bus

    def wrap_uart(self, uart: Any, clock: Any, port: str) -> Any:
        faults = self.of(f"uart:{port}") + (self.of("fc") if port == "fc" else [])
        return FaultyUart(uart, clock, faults, self.rng) if faults else uart

    def imu(self, t_us: int, rates: tuple, f_body: tuple) -> tuple[tuple, tuple]:
        """The IMU's truth as the flight controller measures it."""
        for f in self.of("imu"):
            if not f.active(t_us):
                continue
            if f.mode == "stuck":
                if self._imu_frozen is None:
                    self._imu_frozen = (rates, f_body)
                rates, f_body = self._imu_frozen
            elif f.mode == "glitch":
                rates = tuple(r + f.value for r in rates)
            elif f.mode == "noise":
                g = self.rng.gauss
                rates = tuple(r + g(0.0, f.value) for r in rates)
                f_body = tuple(a + g(0.0, f.value) for a in f_body)
        return rates, f_body

    def motors(self, t_us: int, pwm: Sequence[float]) -> tuple[float, ...]:
        out = list(pwm)
        for f in self.faults:
            if f.target.startswith("motor") and f.active(t_us):
                out[int(f.target[5]) - 1] = 0.0
        return tuple(out)
