"""Cost of the firmware's 1 kHz tick: fixed point against float64, in the same run.

Both versions run the pipeline of ``firmware_ref.firmware.Firmware.tick`` (attitude at
500 Hz, altitude/position estimation and control at 100 Hz, FC output at 50 Hz, commander
at 10 Hz) over the same 10 simulated seconds of sensor input: a take-off to 2 m, then a
GOTO, with the noise of thesis table 4.1. The float64 version is built from the float64
twins the tests check the fixed-point code against (``tests/firmware/test_estimation.py``,
``tests/firmware/test_control.py``); both use the same commander (mode logic, not arithmetic).
Every tick is timed alone (``perf_counter_ns``); the figures are the mean, the 99th
percentile and the worst tick, and the ratio fixed/float.

The byte-level tick is the same firmware as flown (``sim_bridge.runs.scripted``): the sensor
drivers on the virtual chips' I2C bus and UART, the FC link to the virtual F411 over MSP, the
fleet radio with a ground station's commands (arm, take-off, GOTO, a mission, land): its mean,
p99 and worst tick in the thread's CPU time (and when, in which rate groups), against the
bare fixed-point tick. The HAL calls inside the tick are the simulated chips' and air's:
their cost is in the figures too.

The C twin (``firmware_ref/c/firmware.c``) runs the same input through its cffi binding,
timed the same way (the call alone); and the SIL's hover (``corequad-sim sil hover``
in-process) runs with ``--firmware python`` and ``--firmware c`` in interleaved rounds:
the tick of each, in the thread's CPU time, and whether their digests agree.

    python bench/firmware_tick.py [--seconds 10] [--byte-seconds 21] [--sil-seconds 10]
"""

from __future__ import annotations

import argparse
import gc
import math
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "firmware"))  # the float64 twins live in the tests

from test_control import PidFloat  # noqa: E402
from test_estimation import CompTwin, HeadingTwin, KinematicTwin  # noqa: E402

from firmware_ref import fixed as fx  # noqa: E402
from firmware_ref.commander import Commander, State  # noqa: E402
from firmware_ref.firmware import Firmware  # noqa: E402
from firmware_ref.params import Params  # noqa: E402

Q, F = fx.from_float, fx.to_float


def sensor_script(seconds: float, seed: int = 1) -> list[dict]:
    """Per tick: the samples that arrive (IMU every tick, compass 100 Hz, baro 50 Hz,
    GNSS 10 Hz), as floats, for a climb to 2 m in 4 s and a 2 m/s leg north after 5 s."""
    rnd = random.Random(seed)
    g = 9.81
    out = []
    for k in range(int(seconds * 1000)):
        t = k / 1000
        z = -2.0 * min(1.0, t / 4)
        n = 0.0 if t < 5 else 2.0 * (t - 5)
        s = {
            "imu": (
                rnd.gauss(0, 2.5e-3),
                rnd.gauss(0, 2.5e-3),
                rnd.gauss(0, 2.5e-3),
                rnd.gauss(0, 0.05),
                rnd.gauss(0, 0.05),
                -g + rnd.gauss(0, 0.05),
            ),
        }
        if k % 10 == 0:
            s["mag"] = (20.0 + rnd.gauss(0, 0.2), rnd.gauss(0, 0.2), 45.0 + rnd.gauss(0, 0.2))
        if k % 20 == 0:
            s["baro"] = z + rnd.gauss(0, 0.15)
        if k % 100 == 0:
            s["gnss"] = (n + rnd.gauss(0, 0.15), rnd.gauss(0, 0.15), z, 2.0 if t >= 5 else 0.0, 0.0)
        out.append(s)
    return out


def run_fixed(params: Params, script: list[dict]) -> list[int]:
    fw = Firmware(params)
    s = fw.sensors
    s.battery_v, s.gnss_ok = Q(8.0), 1
    fw.commander.arm()
    fw.commander.takeoff(2.0)
    inputs = []
    for step in script:  # convert outside the timed region: the drivers deliver Q16
        imu = tuple(Q(v) for v in step["imu"])
        mag = tuple(Q(v) for v in step["mag"]) if "mag" in step else None
        baro = Q(step["baro"]) if "baro" in step else None
        gnss = tuple(Q(v) for v in step["gnss"]) if "gnss" in step else None
        inputs.append((imu, mag, baro, gnss))
    times = []
    clock = time.perf_counter_ns
    for k, (imu, mag, baro, gnss) in enumerate(inputs):
        now = k * 1000
        s.link_rx_us = now
        s.p, s.q, s.r, s.ax, s.ay, s.az = imu
        if mag is not None:
            s.mag, s.mag_new = mag, True
        if baro is not None:
            s.baro_z, s.baro_new = baro, True
        if gnss is not None:
            s.gnss_n, s.gnss_e, s.gnss_d, s.gnss_vn, s.gnss_ve = gnss
            s.gnss_new = True
        if k == 6000:
            fw.commander.goto(10.0, 0.0, -2.0)
        t0 = clock()
        fw.tick(now)
        times.append(clock() - t0)
    return times


class FloatFirmware:
    """Firmware.tick's pipeline with the float64 twins (same rate groups, same order)."""

    def __init__(self, params: Params) -> None:
        p = params
        self.g = p["vehicle.gravity"]
        self.att = CompTwin(p["est.comp_alpha"], 0.002)
        self.head = HeadingTwin(p["est.heading_alpha"], 0.002, p["est.mag_declination"])
        self.alt = KinematicTwin(p["est.alt_k_pos"], p["est.alt_k_vel"], 0.0, 0.01)
        delay = round(p["est.gnss_delay_ms"] / 10)
        kp, kv, kgv = p["est.pos_k_pos"], p["est.pos_k_vel"], p["est.pos_k_gnss_vel"]
        self.north = KinematicTwin(kp, kv, kgv, 0.01, delay)
        self.east = KinematicTwin(kp, kv, kgv, 0.01, delay)
        self.commander = Commander(p)
        self.hover = p.hover_throttle

        def pid(name, out, i_lim, d_cut):
            return PidFloat(
                p[f"{name}.kp"], p[f"{name}.ki"], p[f"{name}.kd"], 10_000, out, i_lim, d_cut
            )

        self.alt_pid = pid(
            "alt_pid", p["alt_pid.out_limit"], p["alt_pid.i_limit"], p["alt_pid.d_cutoff_hz"]
        )
        tilt = p["limits.tilt_max"]
        self.x_pid = pid("pos_x_pid", tilt, tilt, p["pos_pid.d_cutoff_hz"])
        self.y_pid = pid("pos_y_pid", tilt, tilt, p["pos_pid.d_cutoff_hz"])
        self.state = State()
        self.sp = self.commander.setpoint
        self.imu = (0.0, 0.0, 0.0, 0.0, 0.0, -self.g)
        self.mag = self.baro = self.gnss = None
        self.link_rx_us = 0
        self.z = self.vz = self.n = self.e = self.vn = self.ve = self.yaw = 0.0
        self.throttle = self.roll_sp = self.pitch_sp = 0.0
        self.out = (0, 0.0, 0.0, 0.0)
        self.ticks = 0
        self.impact2 = p["est.impact_acc"] ** 2
        self.last_impact_us = -(1 << 62)

    def tick(self, now_us: int) -> None:
        k = self.ticks
        attitude, control, link, slow = k % 2 == 1, k % 10 == 2, k % 20 == 3, k % 100 == 4
        if attitude:
            p, q, r, ax, ay, az = self.imu
            if ax * ax + ay * ay + az * az > self.impact2:  # firmware_ref.impact's check
                self.last_impact_us = now_us
            roll, pitch = self.att.update(p, q, r, ax, ay, az)
            self.yaw = self.head.update(self.att.yaw_rate, roll, pitch, self.mag)
            self.mag = None
        if control:
            self.estimate()
        if slow:
            st = self.state
            st.pos_n, st.pos_e, st.pos_d = Q(self.n), Q(self.e), Q(self.z)
            st.vel_n, st.vel_e, st.vel_d, st.yaw = Q(self.vn), Q(self.ve), Q(self.vz), Q(self.yaw)
            st.battery_v, st.gnss_ok, st.link_rx_us, st.thrust = (
                Q(8.0),
                1,
                self.link_rx_us,
                Q(self.throttle),
            )
            self.sp = self.commander.update(now_us, st)
        if control:
            self.control()
        if link:
            self.out = (self.sp.motors_armed, self.throttle, self.roll_sp, self.pitch_sp)
        self.ticks = k + 1

    def estimate(self) -> None:
        att = self.att
        sr, cr = math.sin(att.roll), math.cos(att.roll)
        sp, cp = math.sin(att.pitch), math.cos(att.pitch)
        sy, cy = math.sin(self.yaw), math.cos(self.yaw)
        _, _, _, fx_, fy, fz = self.imu
        y1 = cr * fy - sr * fz
        z1 = sr * fy + cr * fz
        x2 = cp * fx_ + sp * z1
        acc_d = cp * z1 - sp * fx_ + self.g
        acc_n, acc_e = cy * x2 - sy * y1, sy * x2 + cy * y1
        self.z, self.vz = self.alt.update(acc_d, self.baro)
        self.baro = None
        if self.gnss is not None:
            gn, ge, _, gvn, gve = self.gnss
            self.n, self.vn = self.north.update(acc_n, gn, gvn)
            self.e, self.ve = self.east.update(acc_e, ge, gve)
            self.gnss = None
        else:
            self.n, self.vn = self.north.update(acc_n)
            self.e, self.ve = self.east.update(acc_e)

    def control(self) -> None:
        sp = self.sp
        if sp.motors_cut or not sp.motors_armed:
            self.throttle = self.roll_sp = self.pitch_sp = 0.0
            return
        corr = self.alt_pid.update(-F(sp.pos_d), -self.z, -self.vz)
        self.throttle = min(max(self.hover + corr, 0.0), 1.0)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        n_sp, e_sp = F(sp.pos_n), F(sp.pos_e)
        fwd_sp, right_sp = c * n_sp + s * e_sp, c * e_sp - s * n_sp
        fwd, right = c * self.n + s * self.e, c * self.e - s * self.n
        v_fwd, v_right = c * self.vn + s * self.ve, c * self.ve - s * self.vn
        self.pitch_sp = -self.x_pid.update(fwd_sp, fwd, v_fwd)
        self.roll_sp = self.y_pid.update(right_sp, right, v_right)


def run_float(params: Params, script: list[dict]) -> list[int]:
    fw = FloatFirmware(params)
    fw.commander.arm()
    fw.commander.takeoff(2.0)
    times = []
    clock = time.perf_counter_ns
    for k, step in enumerate(script):
        now = k * 1000
        fw.link_rx_us = now
        fw.imu = step["imu"]
        fw.mag = step.get("mag", fw.mag)
        if "baro" in step:
            fw.baro = step["baro"]
        if "gnss" in step:
            fw.gnss = step["gnss"]
        if k == 6000:
            fw.commander.goto(10.0, 0.0, -2.0)
        t0 = clock()
        fw.tick(now)
        times.append(clock() - t0)
    return times


def run_c(params: Params, script: list[dict]) -> list[int]:
    """The C twin's tick (firmware_ref/c/firmware.c) through the cffi binding, on the same
    Q16 inputs; only the call is timed, as ``fw.tick`` is for the Python versions."""
    from sim_bridge.twin import ctwin
    from sim_bridge.twin.cfirmware import CCommander

    twin = ctwin.build()
    ffi, lib = twin.ffi, twin.lib
    fw = ctwin.new_firmware(twin, Firmware(params))
    commander = CCommander(twin, fw)
    m, out = ffi.new("cq_sensors_t *"), ffi.new("cq_fc_command_t *")
    m.az, m.mag, m.battery_v, m.gnss_ok = -Q(params["vehicle.gravity"]), [Q(1.0), 0, 0], Q(8.0), 1
    commander.arm()
    commander.takeoff(2.0)
    tick = lib.cq_firmware_tick
    times = []
    clock = time.perf_counter_ns
    for k, step in enumerate(script):
        now = k * 1000
        m.link_rx_us = now
        m.p, m.q, m.r, m.ax, m.ay, m.az = (Q(v) for v in step["imu"])
        if "mag" in step:
            m.mag, m.mag_new = [Q(v) for v in step["mag"]], True
        if "baro" in step:
            m.baro_z, m.baro_new = Q(step["baro"]), True
        if "gnss" in step:
            m.gnss_n, m.gnss_e, m.gnss_d, m.gnss_vn, m.gnss_ve = (Q(v) for v in step["gnss"])
            m.gnss_new = True
        if k == 6000:
            commander.goto(10.0, 0.0, -2.0)
        t0 = clock()
        tick(fw, now, m, out)
        times.append(clock() - t0)
    return times


def run_sil_hover(firmware: str, seconds: float) -> tuple[list[int], str]:
    """``corequad-sim sil hover`` in-process (chips, the virtual F411 over MSP) with
    ``--firmware python`` or ``c``: every firmware tick's thread CPU ns, and the digest."""
    from sim_bridge.runs import sil
    from sim_bridge.twin.cfirmware import CFirmware

    cls = CFirmware if firmware == "c" else Firmware
    times: list[int] = []
    clock = time.thread_time_ns
    real = cls.tick

    def timed(self, now):
        t0 = clock()
        out = real(self, now)
        times.append(clock() - t0)
        return out

    cls.tick = timed  # type: ignore[method-assign]
    try:
        config = sil.SilConfig(scenario="hover", duration_s=seconds, sensors="chips",
                               fc="virtual", firmware=firmware)  # fmt: skip
        result = sil.run(config)
    finally:
        cls.tick = real  # type: ignore[method-assign]
    return times, result.metrics["firmware_digest"]


def summary(times: list[int]) -> tuple[float, float]:
    ordered = sorted(times)
    return sum(times) / len(times) / 1000, ordered[int(0.99 * len(ordered))] / 1000


def run_byte_level(seconds: float) -> tuple[list[int], list[str]]:
    """Per tick of a byte-level flight: the firmware tick's CPU ns and the groups it ran."""
    from sim_bridge.runs import scripted

    times: list[int] = []
    groups: list[str] = []
    # the thread's CPU time: a tick the OS preempted (another process on a shared core) is
    # not counted as the firmware's cost, which the worst tick would otherwise mostly be
    clock = time.thread_time_ns

    def wrap(tick):
        fw = tick.__self__  # the drone's Firmware

        def timed(now):
            s = fw.scheduler
            due = fw._due[s.ticks % s.cycle]
            t0 = clock()
            out = tick(now)
            times.append(clock() - t0)
            groups.append("+".join(n for n, on in zip(GROUPS, due, strict=True) if on))
            return out

        return timed

    scripted.fly(seconds, wrap_tick=wrap)
    return times, groups


GROUPS = ("fast", "attitude", "control", "link", "slow")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds (default 10)")
    ap.add_argument("--repeat", type=int, default=5, help="alternating rounds; best kept")
    ap.add_argument("--byte-seconds", type=float, default=21.0,
                    help="simulated seconds of the byte-level flight (default 21)")  # fmt: skip
    ap.add_argument(
        "--sil-seconds",
        type=float,
        default=10.0,
        help="simulated seconds of the SIL hover per firmware (default 10)",
    )
    ap.add_argument("--sil-repeat", type=int, default=3, help="SIL rounds (default 3)")
    args = ap.parse_args()
    params = Params()
    script = sensor_script(args.seconds)
    results: dict[str, tuple[float, float, float]] = {}
    # Rounds alternate the two versions, so a slow spell of this shared machine hits both;
    # each keeps its best round.
    for _ in range(args.repeat):
        for name, run in (("fixed", run_fixed), ("float64", run_float), ("c", run_c)):
            gc.collect()
            gc.disable()
            try:
                times = run(params, script)
            finally:
                gc.enable()
            mean, p99 = summary(times)
            if name not in results or mean < results[name][0]:
                results[name] = (mean, p99, max(times) / 1000)
    (fm, fp, fw_), (dm, dp, dw) = results["fixed"], results["float64"]
    ticks = int(args.seconds * 1000)
    print(
        f"python {sys.version.split()[0]}, {ticks} ticks ({args.seconds:g} s at 1 kHz), best of "
        f"{args.repeat}, gc off"
    )
    print(f"fixed point: mean {fm:6.2f} µs  p99 {fp:6.2f} µs  worst {fw_:7.2f} µs  "
          f"({fm / 10:.2f} % of real time)")  # fmt: skip
    print(f"float64:     mean {dm:6.2f} µs  p99 {dp:6.2f} µs  worst {dw:7.2f} µs")
    cm, cp, cw = results["c"]
    print(f"C twin:      mean {cm:6.2f} µs  p99 {cp:6.2f} µs  worst {cw:7.2f} µs  "
          f"(through cffi; fixed/C {fm / cm:.1f}x)")  # fmt: skip
    print(
        f"ratio fixed/float: mean {fm / dm:.2f}x  p99 {fp / dp:.2f}x  (target <= 2x; mean "
        f"< 15 µs: {'ok' if fm < 15 and fm / dm <= 2 else 'MISSED'})"
    )
    gc.collect()
    gc.disable()
    try:
        times, groups = run_byte_level(args.byte_seconds)
    finally:
        gc.enable()
    bm, bp = summary(times)
    worst = max(range(len(times)), key=times.__getitem__)
    print(
        f"byte-level tick (drivers, MSP link, radio; {len(times)} ticks, one run, CPU time): mean "
        f"{bm:6.2f} µs  p99 {bp:6.2f} µs  worst {times[worst] / 1000:7.2f} µs at tick {worst} "
        f"({worst / 1000:.3f} s, groups {groups[worst] or 'none'})"
    )
    ranked = sorted(range(len(times)), key=times.__getitem__, reverse=True)[:5]
    print("  the five worst: " + ", ".join(
        f"{times[k] / 1000:.1f} µs at {k / 1000:.3f} s ({groups[k]})" for k in ranked))  # fmt: skip
    print(f"ratio byte-level/bare fixed: mean {bm / fm:.2f}x  p99 {bp / fp:.2f}x")
    # the SIL's hover (chips, virtual F411, MSP) with the Python tick and the C tick,
    # interleaved rounds, each keeping its best
    sil_best: dict[str, tuple[float, float, float]] = {}
    digests: dict[str, str] = {}
    for _ in range(args.sil_repeat):
        for fw_name in ("python", "c"):
            gc.collect()
            gc.disable()
            try:
                times, digests[fw_name] = run_sil_hover(fw_name, args.sil_seconds)
            finally:
                gc.enable()
            mean, p99 = summary(times)
            if fw_name not in sil_best or mean < sil_best[fw_name][0]:
                sil_best[fw_name] = (mean, p99, max(times) / 1000)
    same = "equal" if digests["python"] == digests["c"] else "DIFFER"
    print(f"SIL hover, {args.sil_seconds:g} s (chips, virtual F411 over MSP; CPU time, best of "
          f"{args.sil_repeat}, firmware_digest {same}):")  # fmt: skip
    for fw_name in ("python", "c"):
        mean, p99, worst = sil_best[fw_name]
        print(f"  --firmware {fw_name:6} mean {mean:6.2f} µs  p99 {p99:6.2f} µs  "
              f"worst {worst:7.2f} µs")  # fmt: skip
    print(f"  ratio python/c: mean {sil_best['python'][0] / sil_best['c'][0]:.2f}x")


if __name__ == "__main__":
    main()
