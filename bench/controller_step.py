"""Time one controller step: SANM and the geometric baseline.

Replays a realistic state sequence (a hover in which position, attitude and rate carry
seeded small errors, the controller state threaded through so every adaptive law runs)
and prints one line per controller:

    sanm       median  48.1 us  p99  70.2 us  (20000 steps)
    geometric  median 130.0 us  p99 160.3 us  (20000 steps)

Usage: python bench/controller_step.py [--steps N] [--neurons L]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.so3 import euler_to_R
from sanm_companion.core.types import TrajectorySample, VehicleState


def states(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    z = np.zeros(3)
    ref = TrajectorySample(0.0, np.array([0.0, 0.0, -2.0]), z, z, z, z, np.array([1.0, 0.0, 0.0]), z, z)
    out = []
    for k in range(n):
        out.append(VehicleState(0.004 * k, np.array([0.0, 0.0, -2.0]) + rng.normal(scale=0.01, size=3),
                                rng.normal(scale=0.05, size=3), euler_to_R(*rng.normal(scale=0.01, size=3)),
                                rng.normal(scale=0.05, size=3)))
    return out, ref


def time_controller(ctrl, seq, ref) -> np.ndarray:
    st = ctrl.initial_state()
    dts = np.empty(len(seq))
    clock = time.perf_counter
    for i, meas in enumerate(seq):
        t0 = clock()
        st, _ = ctrl.step(st, meas, ref)
        dts[i] = clock() - t0
    return dts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--neurons", type=int, default=5)
    args = ap.parse_args()
    cfg = load_controller_config("default").with_sanm(neurons=args.neurons)
    veh = load_vehicle("iris")
    seq, ref = states(args.steps)
    for name in ("sanm", "geometric"):
        ctrl = make_controller(name, cfg, veh)
        time_controller(ctrl, seq[:500], ref)  # warm-up
        dts = time_controller(ctrl, seq, ref) * 1e6
        print(f"{name:<10} median {np.median(dts):6.1f} us  p99 {np.percentile(dts, 99):6.1f} us  ({len(dts)} steps)")


if __name__ == "__main__":
    main()
