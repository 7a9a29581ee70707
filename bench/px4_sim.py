"""Simulated seconds per wall second of real PX4 SITL + sim-bridge --px4 in lockstep, in a hover.

    python bench/px4_sim.py                          # PX4 1.13 lockstep, 60 s hold, unpaced
    python bench/px4_sim.py --version 1.15 --seconds 120
    python bench/px4_sim.py --px4 /path/to/build/px4_sitl_default

PX4 is found through ``--px4`` or ``SANM_PX4_SITL`` (a build folder, a tarball or a folder of
them), else ``../shared/px4`` next to the repository. The pair is the one the tests fly
(tests/px4/harness.py): PX4 on a free instance with the launcher's parameters (no ULog),
``sim-bridge --px4 --speed max --no-sensor-noise --scenario hover_nominal`` with a truth log;
a pymavlink client on PX4's offboard link arms and takes off, and the measured stretch is a
hover in AUTO.LOITER of ``--seconds`` of PX4's clock (which in lockstep is the simulation's).

Figures (one line each): simulated seconds per wall second over the hold (PX4 clock over
time.monotonic), and the CPU seconds each process used per simulated second over the
same stretch (from /proc/<pid>/stat), which says where the time goes. No pass/fail.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_bridge.px4.launcher import find_px4_builds, select_build  # noqa: E402
from tests.px4.harness import MissionClient, Px4Pair  # noqa: E402


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its reaped children (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = sum(int(fields[i]) for i in (11, 12, 13, 14))      # utime stime cutime cstime
    return ticks / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", default=None, metavar="PATH", help="PX4 build, tarball or folder (default: SANM_PX4_SITL)")
    ap.add_argument("--version", default="1.13", help="PX4 version to run (default 1.13)")
    ap.add_argument("--seconds", type=float, default=60.0, help="hold length, s of simulation (default 60)")
    args = ap.parse_args()
    spec = args.px4 or os.environ.get("SANM_PX4_SITL") or str(ROOT.parent / "shared" / "px4")
    build = select_build(find_px4_builds(spec), args.version, True)
    if build is None:
        print(f"px4_sim: no PX4 {args.version} lockstep build in {spec}", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="px4-bench-"))
    cpu = {}
    with Px4Pair(tmp, build, "hover_nominal") as pair:
        pair.sitl.wait_ready(timeout_s=120)
        client = MissionClient(pair.sitl.ports, timeout_s=max(120.0, 4 * args.seconds))
        bridge, px4 = pair.bridge, pair.sitl.proc
        assert bridge is not None and px4 is not None  # both started by Px4Pair.start()
        pids = {"sim-bridge": bridge.pid, "px4": px4.pid}

        def mark(key):
            cpu[key] = {k: _cpu_s(p) for k, p in pids.items()}

        client.on_hold_start = lambda: mark("start")
        client.on_hold_end = lambda: mark("end")
        try:
            rec = client.fly_takeoff_hold_land(hold_s=args.seconds)
        finally:
            client.close()
        pair.stop_bridge()
    # a whole flight: fly_takeoff_hold_land returns once PX4 disarmed after the landing
    assert rec.t_hold_start is not None and rec.t_hold_end is not None and rec.wall_hold is not None
    assert rec.t_armed is not None and rec.t_disarmed is not None
    sim_s = rec.t_hold_end - rec.t_hold_start
    wall_s = rec.wall_hold[1] - rec.wall_hold[0]
    print(f"command: python bench/px4_sim.py --version {args.version} --seconds {args.seconds:g}  "
          f"(PX4 {build.version_text} lockstep at {build.root}; {os.cpu_count()} CPUs)")
    print(f"hover hold: {sim_s:.2f} s simulated in {wall_s:.2f} s wall = {sim_s / wall_s:.2f} simulated s per wall s")
    for k in pids:
        used = cpu["end"][k] - cpu["start"][k]
        print(f"CPU {k}: {used:.2f} s over the hold = {used / sim_s:.3f} CPU s per simulated s")
    print(f"whole flight (boot excluded): arm to disarm {rec.t_disarmed - rec.t_armed:.1f} s simulated in "
          f"{rec.wall_s:.1f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
