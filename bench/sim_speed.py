"""Real-time factor of the SIL (simulated seconds per wall second, one core) against peers.

Ours: the ``square`` scenario at 1 kHz with noisy sensors (table 4.1), the full stack:
plant with RK4 and contact checks, sensor models, the fixed-point firmware tick, the
inline flight controller. Peers, in the same run:

- RotorPy (PyPI ``rotorpy``, its own example: the Crazyflie parameters, the SE(3)
  controller, a circular trajectory) at its 100 Hz default and at 1 kHz;
- a minimal plain-float 1 kHz loop of the same physics (the thesis's 12-state model, RK4)
  with a 4-loop PID cascade (altitude, position, angle, rate), written here: the cost floor
  of a pure-Python simulator of this kind.

    pip install rotorpy          # the peer (optional: skipped with a note when absent)
    python bench/sim_speed.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time

from sim_bridge.runs.sil import SilConfig, run


def ours(duration_s: float) -> float:
    result = run(SilConfig(scenario="square", sensors="noisy", seed=1, duration_s=duration_s))
    return result.metrics["sim_time_s"] / result.metrics["wall_time_s"]


def rotorpy_rtf(rate_hz: int, t_final: float) -> float | None:
    try:
        import numpy as np
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.environments import Environment
        from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
        from rotorpy.vehicles.crazyflie_params import quad_params
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError:
        return None
    sim = Environment(
        vehicle=Multirotor(quad_params),
        controller=SE3Control(quad_params),
        trajectory=ThreeDCircularTraj(radius=np.array([2, 2, 0])),
        sim_rate=rate_hz,
    )
    sim.vehicle.initial_state = {
        "x": np.zeros(3), "v": np.zeros(3), "q": np.array([0, 0, 0, 1]), "w": np.zeros(3),
        "wind": np.zeros(3), "rotor_speeds": np.full(4, 1788.53),
    }  # fmt: skip
    t0 = time.perf_counter()
    sim.run(t_final=t_final, use_mocap=False, terminate=False, plot=False,
            animate_bool=False, verbose=False)  # fmt: skip
    return t_final / (time.perf_counter() - t0)


def minimal_loop(duration_s: float) -> float:
    """The thesis's plant (eq. 3.5, table 3.1) by RK4 at 1 kHz under a float PID cascade
    flying to (1, 1, −2): the least a Python SIL of this kind can cost per step."""
    m, g, ixx, iyy, izz, arm, kt, kd = (
        0.1913,
        9.81,
        4.190758e-4,
        4.523956e-4,
        8.304871e-4,
        0.08,
        1.589,
        0.09,
    )
    a1, a3, a5 = (iyy - izz) / ixx, (izz - ixx) / iyy, (ixx - iyy) / izz

    def deriv(s, u1, u2, u3, u4):
        phi, dphi, th, dth, psi, dpsi, _, vx, _, vy, _, vz = s
        cphi, sphi, cth, sth, cpsi, spsi = (math.cos(phi), math.sin(phi), math.cos(th),
                                            math.sin(th), math.cos(psi), math.sin(psi))  # fmt: skip
        ux = cphi * sth * cpsi + sphi * spsi
        uy = cphi * sth * spsi - sphi * cpsi
        return (dphi, dth * dpsi * a1 + arm / ixx * u2, dth, dphi * dpsi * a3 + arm / iyy * u3,
                dpsi, dphi * dth * a5 + u4 / izz, vx, -ux * u1 / m - 0.5 * vx, vy,
                -uy * u1 / m - 0.5 * vy, vz, g - cphi * cth * u1 / m)  # fmt: skip

    class Pid:
        def __init__(self, kp, ki, kd, dt, lim):
            self.kp, self.ki, self.kd, self.dt, self.lim, self.i, self.prev = (
                kp,
                ki,
                kd,
                dt,
                lim,
                0.0,
                None,
            )

        def __call__(self, sp, y):
            e = sp - y
            self.i += self.ki * e * self.dt
            d = 0.0 if self.prev is None else -self.kd * (y - self.prev) / self.dt
            self.prev = y
            return max(-self.lim, min(self.lim, self.kp * e + self.i + d))

    dt = 1e-3
    alt, px, py = (
        Pid(0.035, 0.004, 0.074, dt, 0.3),
        Pid(0.016, 0, 0.065, dt, 0.09),
        Pid(0.023, 0, 0.073, dt, 0.09),
    )
    ar, ap, ay = Pid(5.27, 0.54, 0, dt, 3), Pid(5.08, 0.45, 0, dt, 3), Pid(5.2, 0.48, 0, dt, 3)
    rr, rp, ry = (
        Pid(0.0079, 0.024, 0, dt, 0.1),
        Pid(0.0088, 0.014, 0, dt, 0.1),
        Pid(0.023, 0.036, 0, dt, 0.1),
    )
    hover = m * g / (4 * kt)
    s = [0.0] * 10 + [-2.0, 0.0]
    steps = int(duration_s / dt)
    t0 = time.perf_counter()
    for _ in range(steps):
        phi, dphi, th, dth, psi, dpsi, x, _, y, _, z, _ = s
        thr = hover - alt(-2.0, z) * 1.0
        pitch_sp = -px(1.0, x)
        roll_sp = py(1.0, y)
        dr = rr(ar(roll_sp, phi), dphi)
        dp = rp(ap(pitch_sp, th), dth)
        dy = ry(ay(0.0, psi), dpsi)
        mot = (thr + dr + dp + dy, thr - dr + dp - dy, thr - dr - dp + dy, thr + dr - dp - dy)
        u1 = kt * sum(mot)
        u2 = kt * (mot[0] - mot[1] - mot[2] + mot[3])
        u3 = kt * (mot[0] + mot[1] - mot[2] - mot[3])
        u4 = kd * (mot[0] - mot[1] + mot[2] - mot[3])
        k1 = deriv(s, u1, u2, u3, u4)
        k2 = deriv([a + 0.5 * dt * b for a, b in zip(s, k1, strict=True)], u1, u2, u3, u4)
        k3 = deriv([a + 0.5 * dt * b for a, b in zip(s, k2, strict=True)], u1, u2, u3, u4)
        k4 = deriv([a + dt * b for a, b in zip(s, k3, strict=True)], u1, u2, u3, u4)
        s = [a + dt / 6 * (b + 2 * c + 2 * d + e)
             for a, b, c, d, e in zip(s, k1, k2, k3, k4, strict=True)]  # fmt: skip
    return duration_s / (time.perf_counter() - t0)


def alternating_best(jobs: dict[str, tuple], repeat: int) -> dict[str, float | None]:
    """Each job's best figure over ``repeat`` rounds, the jobs interleaved round by round so
    that a slow spell of the shared machine hits every job alike and the ratios hold."""
    best: dict[str, float | None] = dict.fromkeys(jobs, 0.0)
    for _ in range(repeat):
        for name, (fn, *args) in jobs.items():
            if best[name] is None:
                continue
            gc.collect()
            v = fn(*args)
            best[name] = None if v is None else max(best[name], v)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="rounds; the best of each is kept")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, one core, best of {args.repeat} alternating rounds")
    r = alternating_best(
        {
            "ours": (ours, 125.0),
            "minimal": (minimal_loop, 20.0),
            "rp100": (rotorpy_rtf, 100, 20.0),
            "rp1k": (rotorpy_rtf, 1000, 4.0),
        },
        args.repeat,
    )
    r_ours, r_min, r_rp100, r_rp1k = r["ours"], r["minimal"], r["rp100"], r["rp1k"]
    print(f"corequad sil square, 1 kHz, noisy sensors: {r_ours:6.1f}x real time "
          f"(target >= 30x: {'ok' if r_ours >= 30 else 'MISSED'})")  # fmt: skip
    print(
        f"minimal plain-float RK4 + PID loop, 1 kHz: {r_min:6.1f}x   ours/minimal "
        f"{r_ours / r_min:.2f} (target >= 0.5: {'ok' if r_ours >= 0.5 * r_min else 'MISSED'})"
    )
    if r_rp100 is None:
        print("RotorPy not installed (pip install rotorpy): peer skipped")
    else:
        print(
            f"RotorPy, its example, 100 Hz:               {r_rp100:6.2f}x   ours/RotorPy "
            f"{r_ours / r_rp100:.1f}"
        )
        print(
            f"RotorPy, its example, 1 kHz:                {r_rp1k:6.2f}x   ours/RotorPy "
            f"{r_ours / r_rp1k:.1f}"
        )


if __name__ == "__main__":
    main()
