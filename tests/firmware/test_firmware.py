"""firmware_ref.firmware: the 1 kHz pipeline closed around a simple plant.

The plant is a rigid point mass whose attitude follows the flight controller's setpoints
with a 50 ms lag (an ideal angle-mode FC), with thrust 4·kT·throttle along body −z, linear
drag, a ground at z = 0 and the sensor noise of thesis table 4.1. It is enough to check
that the stages are wired the right way round; the full plant comes with the SIL.
"""

import math
import random
from types import SimpleNamespace

import pytest

from firmware_ref import fixed as fx
from firmware_ref.commander import Mode
from firmware_ref.firmware import Firmware
from firmware_ref.params import Params

Q, F = fx.from_float, fx.to_float


class PointMassPlant:
    def __init__(self, params: Params, seed: int = 1) -> None:
        self.m, self.kt, self.g = (
            params["vehicle.mass"],
            params["vehicle.k_t"],
            params["vehicle.gravity"],
        )
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.roll = self.pitch = 0.0
        self.rates = (0.0, 0.0)
        self.rnd = random.Random(seed)

    def step(self, cmd, dt=1e-3):
        lag = dt / 0.05
        roll = self.roll + lag * (F(cmd.roll) - self.roll)
        pitch = self.pitch + lag * (F(cmd.pitch) - self.pitch)
        self.rates = ((roll - self.roll) / dt, (pitch - self.pitch) / dt)
        self.roll, self.pitch = roll, pitch
        thrust = 4 * self.kt * F(cmd.throttle) if cmd.armed else 0.0
        sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
        body_z = (cr * sp, -sr, cr * cp)  # R·(0, 0, 1) at yaw 0
        drag = [-0.1 * v / self.m for v in self.vel]
        acc = [-thrust / self.m * body_z[i] + drag[i] for i in range(3)]
        acc[2] += self.g
        for i in range(3):
            self.vel[i] += acc[i] * dt
            self.pos[i] += self.vel[i] * dt
        if self.pos[2] >= 0:  # on the ground
            self.pos[2] = 0.0
            self.vel = [0.0, 0.0, min(self.vel[2], 0.0)]
            acc = [0.0, 0.0, 0.0]
        # specific force in the body frame: Rᵀ·(acc − g)
        f = (acc[0], acc[1], acc[2] - self.g)
        fb_x = cp * f[0] - sp * f[2]
        fb_y = sr * sp * f[0] + cr * f[1] + sr * cp * f[2]
        fb_z = cr * sp * f[0] - sr * f[1] + cr * cp * f[2]
        return fb_x, fb_y, fb_z

    def feed(self, fw: Firmware, k: int, f) -> None:
        s, n = fw.sensors, self.rnd.gauss
        s.p, s.q, s.r = (
            Q(self.rates[0] + n(0, 2.5e-3)),
            Q(self.rates[1] + n(0, 2.5e-3)),
            Q(n(0, 2.5e-3)),
        )
        s.ax, s.ay, s.az = (Q(v + n(0, 0.05)) for v in f)
        if k % 10 == 0:
            s.mag, s.mag_new = (Q(20.0), 0, Q(45.0)), True
        if k % 20 == 0:
            s.baro_z, s.baro_new = Q(self.pos[2] + n(0, 0.05)), True
        if k % 100 == 0:
            s.gnss_n, s.gnss_e, s.gnss_d = (Q(v + n(0, 0.05)) for v in self.pos)
            s.gnss_vn, s.gnss_ve, s.gnss_vd = (Q(v) for v in self.vel)
            s.gnss_ok, s.gnss_new = 1, True


def fly(fw: Firmware, plant: PointMassPlant, seconds: float, start_ms: int = 0, events=None):
    f = plant.step(fw.command)
    for k in range(start_ms, start_ms + int(seconds * 1000)):
        if events and k in events:
            events[k](fw)
        fw.sensors.link_rx_us = k * 1000
        plant.feed(fw, k, f)
        f = plant.step(fw.tick(k * 1000))
    return start_ms + int(seconds * 1000)


@pytest.fixture
def ready():
    fw = Firmware()
    fw.sensors.battery_v = Q(8.0)
    plant = PointMassPlant(fw.params)
    t = fly(fw, plant, 1.0)  # estimators settle on the ground
    return fw, plant, t


def test_disarmed_on_the_ground_commands_nothing(ready):
    fw, plant, _ = ready
    assert fw.setpoint.mode == Mode.DISARMED
    assert fw.command.as_tuple()[:3] == (0, Mode.DISARMED, 0)
    assert plant.pos == [0.0, 0.0, 0.0]


def test_takeoff_hold_goto_land(ready):
    fw, plant, t = ready
    assert fw.commander.arm().ok and fw.commander.takeoff(2.0).ok
    t = fly(fw, plant, 20.0, t)
    assert fw.setpoint.mode == Mode.HOLD
    assert plant.pos[2] == pytest.approx(-2.0, abs=0.2)
    assert abs(F(fw.state.pos_d) - plant.pos[2]) < 0.1  # the estimate follows the truth
    assert fw.commander.goto(3.0, -2.0, -2.0).ok
    t = fly(fw, plant, 40.0, t)
    assert plant.pos[0] == pytest.approx(3.0, abs=0.3) and plant.pos[1] == pytest.approx(
        -2.0, abs=0.3
    )
    assert (
        max(abs(F(fw.command.roll)), abs(F(fw.command.pitch)))
        <= fw.params["limits.tilt_max"] + 1e-4
    )
    assert fw.commander.land().ok
    fly(fw, plant, 15.0, t)
    assert plant.pos[2] == 0.0
    assert fw.setpoint.mode in (Mode.LANDED, Mode.DISARMED)


STAGES = ("radio", "acquire", "estimate_attitude", "estimate_position", "decide", "control",
          "output")  # fmt: skip


def stages_run(overrides: dict, ticks: int) -> list[list[str]]:
    """The stages ``Firmware.tick`` called on each of ``ticks`` ticks (each stage replaced by a
    recorder; a radio and drivers present so that the fast group has work)."""
    fw = Firmware(Params(overrides))
    log: list[list[str]] = []

    def recorder(name):
        return lambda *args: log[-1].append(name)

    for name in STAGES[1:]:
        setattr(fw, name, recorder(name))
    fw.radio = SimpleNamespace(update=recorder("radio"))  # type: ignore[assignment]
    fw.drivers = SimpleNamespace()  # type: ignore[assignment]
    for k in range(ticks):
        log.append([])
        fw.tick(k * fw.scheduler.tick_us)
    return log


@pytest.mark.parametrize(
    ("overrides", "every", "first"),
    [
        ({}, (1, 1, 2, 10, 100, 10, 20), (0, 0, 1, 2, 4, 2, 3)),
        (
            {"sched.fast_hz": 500, "sched.control_hz": 200, "sched.slow_hz": 20},
            (2, 2, 2, 5, 50, 5, 20),
            (0, 0, 1, 2, 4, 2, 3),
        ),
    ],
)
def test_each_stage_runs_in_its_rate_group(overrides, every, first):
    log = stages_run(overrides, 1000)
    for stage, period, phase in zip(STAGES, every, first, strict=True):
        ticks = [k for k, ran in enumerate(log) if stage in ran]
        assert ticks == list(range(phase, 1000, period)), stage
    for ran in log:  # the pipeline's order within a tick
        assert ran == sorted(ran, key=STAGES.index)


def test_the_firmware_is_deterministic():
    outputs = []
    for _ in range(2):
        fw = Firmware()
        fw.sensors.battery_v = Q(8.0)
        plant = PointMassPlant(fw.params, seed=7)
        trace = []
        fly(fw, plant, 1.0)
        fw.commander.arm()
        fw.commander.takeoff(1.5)
        f = plant.step(fw.command)
        for k in range(1000, 4000):
            fw.sensors.link_rx_us = k * 1000
            plant.feed(fw, k, f)
            trace.append(fw.tick(k * 1000).as_tuple())
            f = plant.step(fw.command)
        outputs.append(trace)
    assert outputs[0] == outputs[1]
    assert any(c[2] > 0 for c in outputs[0])  # it did fly


def test_ground_link_loss_holds_then_lands(ready):
    fw, plant, t = ready
    fw.commander.arm()
    fw.commander.takeoff(2.0)
    t = fly(fw, plant, 15.0, t)
    silent_from = t
    f = plant.step(fw.command)
    for k in range(t, t + 30_000):
        plant.feed(fw, k, f)  # link_rx_us stays at its last value
        f = plant.step(fw.tick(k * 1000))
        if k == silent_from + 5_000:
            assert fw.setpoint.mode == Mode.FAILSAFE and plant.pos[2] < -1.5  # holding
    assert plant.pos[2] == 0.0


def test_madgwick_can_replace_the_complementary_filter():
    fw = Firmware(Params({"est.attitude_filter": 1}))
    fw.sensors.battery_v = Q(8.0)
    plant = PointMassPlant(fw.params)
    t = fly(fw, plant, 1.0)
    fw.commander.arm()
    fw.commander.takeoff(2.0)
    fly(fw, plant, 20.0, t)
    assert plant.pos[2] == pytest.approx(-2.0, abs=0.25)


def test_firmware_needs_its_rate_groups():
    with pytest.raises(ValueError, match="does not divide"):
        Firmware(Params({"sched.control_hz": 300}))
