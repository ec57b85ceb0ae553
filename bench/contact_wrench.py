"""Cost of one contact-model evaluation (``ContactModel.wrench``), far from every obstacle and
with two bumpers on the wall, per call on one core.

The plant asks for the wrench on every RK4 stage while an obstacle is within reach, so the
in-contact cost bounds how fast an impact is simulated; far from everything the broad phase
must make it nearly free. Targets: far < 2 µs, in contact < 40 µs. The peer is the far call
itself: the ratio in contact / far says what the narrow phase costs.

    python bench/contact_wrench.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import timeit

from sim_bridge.world.contact import Box, ContactModel, Ground, Plane
from sim_bridge.world.environment import rotation_body_to_ned

CALLS = 20_000


def cost_us(fn, *args, repeat: int) -> float:
    timer = timeit.Timer(lambda: fn(*args))
    return min(timer.repeat(repeat, CALLS)) / CALLS * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5, help="timing rounds (best kept)")
    args = parser.parse_args(argv)
    wall = Plane(1.0, 0.0, 0.0, -10.0)  # X = 10 m
    model = ContactModel([wall, Box((20.0, -1.0, -5.0), (21.0, 1.0, 0.0)), Ground()])
    rows = rotation_body_to_ned(0.05, -0.07, 0.3)
    vel, rates = (1.0, 0.0, 0.0), (0.1, 0.2, 0.3)
    far = cost_us(model.wrench, (0.0, 0.0, -2.0), vel, rows, rates, repeat=args.repeat)
    near = cost_us(model.wrench, (9.9, 0.0, -2.0), vel, rows, rates, repeat=args.repeat)
    print(f"wrench far from every obstacle   {far:6.2f} µs  (target < 2)")
    print(f"wrench, two bumpers on the wall  {near:6.2f} µs  (target < 40)")
    print(f"ratio in contact / far           {near / far:6.1f}")
    return 0 if far < 2.0 and near < 40.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
