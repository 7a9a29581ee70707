"""Trajectory RMSE against the simulator's truth: every controller, every output mode, real PX4
SITL and the emulated bridge, on the figure8_wind mission.

    SANM_PX4_SITL=../shared/px4 python bench/px4_table.py            # the whole table
    python bench/px4_table.py --only emulated                         # no PX4 needed
    python bench/px4_table.py --controllers sanm geometric --noise    # PX4's default sensor noise
    SANM_PX4_SITL=../shared/px4 python bench/px4_table.py --outputs rates   # the rates rows only

Rows: (autopilot, output mode); columns: sanm, geometric, geometric-integral, and the
ratios of SANM to each baseline. Real PX4 rows: ``sanm-companion sitl --px4`` (v1.13.3
lockstep ``rates`` and ``attitude``, v1.13.3 nolockstep ``controls`` in real time, v1.15.4
lockstep ``rates``), scored with ``sanm_companion.logs.truth_score`` (in PX4's local frame);
sensor noise off unless ``--noise``. Emulated rows: ``sanm-companion sitl --output MODE``
(the emulated bridge's state is the truth: its summary is the truth score). A flight that
did not end with exit 0 shows its exit code. Not a test: several minutes of wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sanm_companion.core.controller import CONTROLLER_NAMES  # noqa: E402  (after the path set-up)

CONTROLLERS = ("sanm",) + tuple(n for n in CONTROLLER_NAMES if n != "sanm")   # SANM first in the table
PX4_ROWS = (("PX4 v1.13.3 lockstep", "1.13", False, "rates"),
            ("PX4 v1.13.3 lockstep", "1.13", False, "attitude"),
            ("PX4 v1.13.3 nolockstep", "1.13", True, "controls"),
            ("PX4 v1.15.4 lockstep", "1.15", False, "rates"))
EMULATED_MODES = ("motors", "controls", "rates", "attitude")


def px4_cell(px4, version, realtime, output, controller, noise, out):
    from sanm_companion.app.sitl_px4 import launch_px4

    r = launch_px4(px4, "figure8_wind", out, controller=controller, output=output, realtime=realtime,
                   version=version, bridge_args=[] if noise else ["--no-sensor-noise"], echo=lambda s: None)
    if r["daemon_code"] != 0 or not r["truth_phases"]:
        return None, r["daemon_code"]
    return r["truth_phases"]["trajectory"]["rmse_pos_m"], 0


def emulated_cell(output, controller, out):
    from sanm_companion.app.sitl import launch

    r = launch("figure8_wind", out, controller=controller, output=output, echo=lambda s: None)
    s = r["summary"]
    if r["daemon_code"] != 0 or s is None:
        return None, r["daemon_code"]
    return s["phases"]["trajectory"]["rmse_pos_m"], 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("px4", "emulated"), default=None)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--noise", action="store_true", help="PX4 rows with sim-bridge's default sensor noise")
    ap.add_argument("--outputs", nargs="+", default=list(EMULATED_MODES), choices=EMULATED_MODES,
                    help="only the rows of these output modes (default: all)")
    args = ap.parse_args(argv)
    px4 = os.environ.get("SANM_PX4_SITL", "")
    rows = []
    work = Path(tempfile.mkdtemp(prefix="sanm-px4-table-"))
    if args.only != "px4":
        for mode in (m for m in EMULATED_MODES if m in args.outputs):
            rows.append(("emulated PX4 (sim-bridge)", mode,
                         {c: emulated_cell(mode, c, work / f"emu-{mode}-{c}") for c in args.controllers}))
            print(rows[-1], flush=True)
    if args.only != "emulated":
        if not px4:
            print("SANM_PX4_SITL is not set: PX4 rows skipped", file=sys.stderr)
        for label, version, realtime, mode in PX4_ROWS if px4 else ():
            if mode not in args.outputs:
                continue
            rows.append((label, mode, {c: px4_cell(px4, version, realtime, mode, c, args.noise,
                                                   work / f"px4-{version}-{mode}-{c}") for c in args.controllers}))
            print(rows[-1], flush=True)
    print(f"\nfigure8_wind, trajectory 3-15 s, position RMSE against truth, m "
          f"({'default' if args.noise else 'no'} sensor noise on the PX4 rows)\n")
    cs = args.controllers
    head = "| autopilot | output | " + " | ".join(cs) + " | " + " | ".join(f"sanm / {c}" for c in cs if c != "sanm")
    print(head + " |")
    print("|" + "---|" * (2 + len(cs) + len([c for c in cs if c != "sanm"])))
    for label, mode, cells in rows:
        def f(c, cells=cells):
            v, code = cells[c]
            return f"{v:.4f}" if v is not None else f"exit {code}"
        ratios = []
        for c in cs:
            if c == "sanm":
                continue
            a, b = cells.get("sanm", (None, 0))[0], cells[c][0]
            ratios.append(f"{a / b:.2f}" if a is not None and b else "-")
        print(f"| {label} | {mode} | " + " | ".join(f(c) for c in cs) + " | " + " | ".join(ratios) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
