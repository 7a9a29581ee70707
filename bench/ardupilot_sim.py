"""Speed of the lockstep pair ArduCopter SITL + ``sim-bridge --ardupilot`` (real ArduCopter).

    SANM_ARDUPILOT_SITL=../shared/ardupilot python bench/ardupilot_sim.py
    python bench/ardupilot_sim.py --build PATH --hold-s 30 --speedup 100
    python bench/ardupilot_sim.py --pin 1          # both processes on CPU 1 (diagnostic)

ArduCopter's own controllers fly the JSBSim quad (``hover_nominal``, 1000 Hz physics =
1000 frames per simulated second): GUIDED, arm, take-off to 2 m, then a hover of
``--hold-s`` simulated seconds. Printed:

* **hover**: simulated seconds per wall second over the hover, from ArduPilot's own
  clock (LOCAL_POSITION_NED ``time_boot_ms``, which in lockstep is the physics clock)
  against this process's monotonic clock; with the frames per wall second and the CPU
  share of each process (``/proc/PID/stat`` utime + stime over the same window);
* **start-up**: simulated seconds until ArduPilot was ready (EKF using GPS, pre-arm
  checks passing) and the wall seconds that took, process start included.

``--speedup`` is SITL's ``--speedup``: the most it lets itself run ahead of real time;
in lockstep the pair then runs as fast as the two processes allow. No pass/fail: the
figures, one line each, and the command lines used.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_bridge.ardupilot.frame import arducopter_parameters  # noqa: E402
from sim_bridge.ardupilot.launcher import ArduPilotError, ArduPilotSitl, find_ardupilot_builds  # noqa: E402
from sim_bridge.scenario import load_scenario  # noqa: E402

BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"
GUIDED = 4


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=os.environ.get("SANM_ARDUPILOT_SITL"),
                    help="ArduCopter SITL binary, tarball or folder (default: $SANM_ARDUPILOT_SITL)")
    ap.add_argument("--scenario", default="hover_nominal")
    ap.add_argument("--hold-s", type=float, default=20.0, help="simulated seconds of hover measured (20)")
    ap.add_argument("--speedup", type=float, default=100.0, help="SITL --speedup (100)")
    ap.add_argument("--pin", type=int, default=None, metavar="CPU", help="run both processes on this CPU")
    args = ap.parse_args(argv)
    try:
        builds = find_ardupilot_builds(args.build)
    except ArduPilotError as exc:
        print(f"ardupilot_sim: {exc}", file=sys.stderr)
        return 2
    if not builds:
        print("ardupilot_sim: no build: give --build or set SANM_ARDUPILOT_SITL", file=sys.stderr)
        return 2
    from pymavlink import mavutil

    mav = mavutil.mavlink
    sc = load_scenario(args.scenario)
    tmp = Path(tempfile.mkdtemp(prefix="sanm_ap_bench_"))
    sitl = ArduPilotSitl(builds[0], tmp / "ap", params=arducopter_parameters(sc.nominal, sc.physics_rate_hz),
                         home_yaw_deg=math.degrees(sc.initial_yaw_rad), speedup=args.speedup)
    bridge = None
    out = open(tmp / "sim-bridge.log", "wb")  # noqa: SIM115  closed in the finally below, after the process
    try:
        sitl.reserve()
        cmd = [sys.executable, "-c", BRIDGE, "--ardupilot", "--scenario", str(sc.path), "--ardupilot-port",
               str(sitl.json_port), "--ardupilot-timeout", "60", "--quiet"]
        t_start = time.monotonic()
        bridge = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        sitl.start()
        sitl_proc = sitl.proc
        assert sitl_proc is not None  # start() made it (and nothing unsets it)
        if args.pin is not None:
            for pid in (bridge.pid, sitl_proc.pid):
                os.sched_setaffinity(pid, {args.pin})
        print("physics: sim-bridge " + " ".join(cmd[3:]))
        print("sitl:    " + " ".join(sitl.command()))
        ready = sitl.wait_ready(timeout_s=300.0)
        wall_ready = time.monotonic() - t_start
        m = mavutil.mavlink_connection(sitl.mavlink_url, source_system=255, source_component=190,
                                       autoreconnect=False)
        if m.wait_heartbeat(timeout=30) is None:
            raise ArduPilotError("no HEARTBEAT on " + sitl.mavlink_url)
        m.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                20000, 0, 0, 0, 0, 0)

        def wait(pred, timeout_s):
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                msg = m.recv_match(blocking=True, timeout=0.2)
                if msg is not None and pred(msg):
                    return msg
            raise ArduPilotError(f"timed out after {timeout_s} s")

        def command(c, *p):
            p = list(p) + [0.0] * (7 - len(p))
            m.mav.command_long_send(1, 1, c, 0, *p)
            ack = wait(lambda x: x.get_type() == "COMMAND_ACK" and x.command == c, 30)
            if ack.result != 0:
                raise ArduPilotError(f"command {c} refused ({ack.result})")

        command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        z0 = wait(lambda x: x.get_type() == "LOCAL_POSITION_NED", 30).z
        command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        first = wait(lambda x: x.get_type() == "LOCAL_POSITION_NED" and abs(x.z - (z0 - 2.0)) < 0.05, 120)
        w0, c0 = time.monotonic(), (_cpu_s(bridge.pid), _cpu_s(sitl_proc.pid))
        t0 = first.time_boot_ms / 1000.0
        last = wait(lambda x: x.get_type() == "LOCAL_POSITION_NED" and x.time_boot_ms / 1000.0 >= t0 + args.hold_s,
                    30 * args.hold_s + 60)
        w1, c1 = time.monotonic(), (_cpu_s(bridge.pid), _cpu_s(sitl_proc.pid))
        sim_s, wall_s = last.time_boot_ms / 1000.0 - t0, w1 - w0
        m.close()
    except ArduPilotError as exc:
        print(f"ardupilot_sim: {exc}", file=sys.stderr)
        return 1
    finally:
        if bridge is not None and bridge.poll() is None:
            bridge.send_signal(signal.SIGINT)
            try:
                bridge.wait(timeout=10)
            except subprocess.TimeoutExpired:
                bridge.kill()
                bridge.wait()
        sitl.stop()
        out.close()
    where = "" if args.pin is None else f", both processes on CPU {args.pin}"
    rate = sc.physics_rate_hz
    print(f"hover: {sim_s:.1f} simulated s in {wall_s:.2f} wall s = {sim_s / wall_s:.2f} simulated s per wall s "
          f"({sim_s * rate / wall_s:.0f} frames/s at {rate:g} Hz physics); CPU share: sim-bridge "
          f"{(c1[0] - c0[0]) / wall_s:.2f}, arducopter {(c1[1] - c0[1]) / wall_s:.2f} "
          f"(SITL --speedup {args.speedup:g}{where}; {builds[0].label})")
    print(f"start-up: ready (EKF using GPS, pre-arm good) at {ready.time_boot_s:.1f} simulated s, "
          f"{wall_ready:.1f} wall s after the processes started")
    return 0


if __name__ == "__main__":
    sys.exit(main())
