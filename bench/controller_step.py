"""Time one controller step: SANM and the geometric baseline.

Replays a realistic state sequence (SANM's own closed-loop figure-8 on a rigid body with
mass error, a side force and measurement noise; the controller state threaded through so
every adaptive law runs) and prints one line per controller, after the machine's load:

    load average 1.42 1.80 2.10 (2 CPUs)
    sanm       median  58.4 us  p99 143.9 us  (20000 steps)
    geometric  median 117.8 us  p99 284.6 us  (20000 steps)

Usage: python bench/controller_step.py [--steps N] [--neurons L] [--delay-s S] [--held]

``--delay-s`` times the controllers with the state predictor told an actuator delay of S
seconds (the sequence is the same; the predictor then integrates S / 4 ms in-flight commands
per step); ``--held`` times SANM with Omega_c in the "held" form (estimates held constant).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Any

import numpy as np

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.so3 import exp_map
from sanm_companion.core.trajectory import Figure8
from sanm_companion.core.types import VehicleState


def states(n: int, seed: int = 0):
    """A realistic (state, reference) sequence: SANM flying the figure-8 on a rigid body
    with 30 % more mass than nominal, a steady 1.5 m/s^2 side force and seeded noise on the
    measured position and rates, integrated at 1 kHz with the achieved wrench."""
    rng = np.random.default_rng(seed)
    veh = load_vehicle("iris")
    ctrl = make_controller("sanm", load_controller_config("default"), veh)
    traj = Figure8(np.array([0.0, 0.0, -2.0]), (1.25, 0.75), 2 * np.pi, ramp_s=1.0)
    m, J = 1.3 * veh.mass_kg, np.array(veh.inertia_diag_kg_m2)
    x, v, R, Om = traj.sample(0.0).x_ned_m.copy(), np.zeros(3), np.eye(3), np.zeros(3)
    e3, g, h = np.array([0.0, 0.0, 1.0]), 9.80665, 1e-3
    st, seq = ctrl.initial_state(), []
    for k in range(n):
        t = 0.004 * k
        meas = VehicleState(t, x + rng.normal(scale=0.002, size=3), v.copy(), R.copy(),
                            Om + rng.normal(scale=0.005, size=3))
        ref = traj.sample(t)
        seq.append((meas, ref))
        st, out = ctrl.step(st, meas, ref)
        for _ in range(4):
            a = -out.f_achieved_N / m * (R @ e3) + g * e3 + np.array([0.0, 1.5, 0.0])
            Omd = (out.M_achieved_frd_Nm - np.cross(Om, J * Om)) / J
            v, x, Om = v + h * a, x + h * (v + h * a), Om + h * Omd
            R = R @ exp_map(h * Om)
    return seq


def time_controller(ctrl, seq) -> np.ndarray:
    st = ctrl.initial_state()
    dts = np.empty(len(seq))
    clock = time.perf_counter
    for i, (meas, ref) in enumerate(seq):
        t0 = clock()
        st, _ = ctrl.step(st, meas, ref)
        dts[i] = clock() - t0
    return dts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--neurons", type=int, default=5)
    ap.add_argument("--delay-s", type=float, default=0.0)
    ap.add_argument("--held", action="store_true")
    args = ap.parse_args()
    held: dict[str, Any] = {"omega_c": "held"} if args.held else {}   # with_sanm(**changes)
    cfg = load_controller_config("default").with_sanm(neurons=args.neurons, **held)
    if args.delay_s:
        cfg = dataclasses.replace(cfg, prediction_delay_s=args.delay_s)
    la = os.getloadavg()
    print(f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} ({os.cpu_count()} CPUs)")
    veh = load_vehicle("iris")
    seq = states(args.steps)
    for name in ("sanm", "geometric"):
        ctrl = make_controller(name, cfg, veh)
        time_controller(ctrl, seq[:500])  # warm-up
        dts = time_controller(ctrl, seq) * 1e6
        print(f"{name:<10} median {np.median(dts):6.1f} us  p99 {np.percentile(dts, 99):6.1f} us  ({len(dts)} steps)")


if __name__ == "__main__":
    main()
