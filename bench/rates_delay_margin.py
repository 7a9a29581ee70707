"""Delay margin of the ``rates`` loop through real PX4 SITL: how much setpoint delay each
controller's body-rate command survives, with and without the rate lead.

    SANM_PX4_SITL=../shared/px4 python bench/rates_delay_margin.py
    SANM_PX4_SITL=../shared/px4 python bench/rates_delay_margin.py --version 1.15 --delays 0 1 3 6

Each cell is one ``sanm-companion sitl --px4`` figure8_wind flight (lockstep, sensor noise
off, ``--output rates``) with ``fly --test-setpoint-delay N``: every setpoint goes out N
setpoints late, N state periods (8 ms at the 125 Hz state rate) added to the loop. A cell
shows the trajectory RMSE against the truth, m, or the exit code of a flight that did not
end with exit 0 (10: the monitor's fallback to the geometric law, 9: loss of control).
Variants: the PX4 profile's rate lead (``core.setpoints.PX4_RATE_LOOP_LAG_S``) and
``--rate-lead-s 0``. The last lines give PX4's rate-loop lag in each undelayed flight: the
shift that best aligns its logged ``vehicle_angular_velocity`` with its
``vehicle_rates_setpoint`` (cross-correlation, 4 ms steps). Not a test: several minutes.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

STATE_PERIOD_S = 0.008          # the daemon's 125 Hz state rate through PX4 (ODOMETRY)


def rate_loop_lag_s(ulog_path: str, axis: int = 1, max_lag_s: float = 0.24) -> tuple[float, float]:
    """PX4's rate-loop lag, s, and the correlation at it: the shift of the logged body rate
    (``vehicle_angular_velocity.xyz[axis]``, rad/s) that best matches the logged rate setpoint
    (``vehicle_rates_setpoint``: roll, pitch, yaw), over the 22-35 s after the first setpoint."""
    from sanm_companion.logs.ulog import read_ulog

    log = read_ulog(ulog_path)
    sp, av = log.raw("vehicle_rates_setpoint"), log.raw("vehicle_angular_velocity")
    if sp is None or av is None:
        raise ValueError(f"{ulog_path}: no vehicle_rates_setpoint or vehicle_angular_velocity logged")
    ts, tv = sp["timestamp"] * 1e-6, av["timestamp"] * 1e-6
    grid = np.arange(ts[0] + 22.0, min(ts[0] + 35.0, ts[-1], tv[-1]), 0.004)
    a = np.interp(grid, ts, sp[("roll", "pitch", "yaw")[axis]])
    b = np.interp(grid, tv, av[f"xyz[{axis}]"])
    n = int(round(max_lag_s / 0.004))
    corr = [float(np.corrcoef(a[:len(a) - k], b[k:])[0, 1]) for k in range(n)]
    k = int(np.argmax(corr))
    return 0.004 * k, corr[k]


def cell(px4, version, controller, delay, lead, out):
    from sanm_companion.app.sitl_px4 import launch_px4

    fly = [f"--test-setpoint-delay={delay}"] + ([] if lead else ["--rate-lead-s=0"])
    r = launch_px4(px4, "figure8_wind", out, controller=controller, output="rates", version=version,
                   fly_args=fly, bridge_args=["--no-sensor-noise"], echo=lambda s: None)
    ok = r["daemon_code"] == 0 and r["truth_phases"]
    return (r["truth_phases"]["trajectory"]["rmse_pos_m"] if ok else None), r["daemon_code"], r["ulog"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--version", default="1.13", help="PX4 version of the lockstep build (1.13)")
    ap.add_argument("--controllers", nargs="+", default=["sanm", "geometric"])
    ap.add_argument("--delays", nargs="+", type=int, default=[0, 1, 3, 6], help="setpoints of delay")
    args = ap.parse_args(argv)
    px4 = os.environ.get("SANM_PX4_SITL", "")
    if not px4:
        print("SANM_PX4_SITL is not set (a PX4 SITL build, tarball or folder of them)", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="sanm-delay-margin-"))
    rows, lags = [], []
    for controller in args.controllers:
        for lead in (True, False):
            cells = {}
            for d in args.delays:
                rmse, code, ulog = cell(px4, args.version, controller, d, lead,
                                        work / f"{controller}-{'lead' if lead else 'nolead'}-d{d}")
                cells[d] = f"{rmse:.4f}" if rmse is not None else f"exit {code}"
                print(controller, "lead" if lead else "no lead", d, cells[d], flush=True)
                if d == 0 and ulog:
                    lags.append((controller, lead, *rate_loop_lag_s(ulog)))
            rows.append((controller, "PX4 profile's" if lead else "none (--rate-lead-s 0)", cells))
    print(f"\nPX4 v{args.version} lockstep, --output rates, figure8_wind: trajectory RMSE against truth, m, "
          f"with N setpoints ({STATE_PERIOD_S * 1e3:g} ms each) of added delay\n")
    print("| controller | rate lead | " + " | ".join(f"N={d} ({d * STATE_PERIOD_S * 1e3:g} ms)" for d in args.delays)
          + " |")
    print("|" + "---|" * (2 + len(args.delays)))
    for controller, lead_label, cells in rows:
        print(f"| {controller} | {lead_label} | " + " | ".join(cells[d] for d in args.delays) + " |")
    print()
    for controller, lead, lag, c in lags:
        print(f"PX4 rate-loop lag ({controller}, {'lead' if lead else 'no lead'}, N=0): "
              f"{lag * 1e3:.0f} ms (correlation {c:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
