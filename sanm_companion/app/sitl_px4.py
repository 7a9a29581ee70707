"""``sanm-companion sitl --px4 PATH``: SANM flying real PX4 SITL, which flies the JSBSim quad.

    sanm-companion sitl --px4 ../shared/px4 --output rates                 # lockstep build
    sanm-companion sitl --px4 build/px4_sitl_default                        # a PX4 build folder
    sanm-companion sitl --px4 px4_sitl_v1.13.3_nolockstep.tar.gz --output controls --realtime

Three processes on loopback: PX4 (``sim_bridge.px4.launcher.Px4Sitl``: a fresh run folder,
the Iris airframe, a free instance N, the parameters a simulator-only vehicle needs),
``sim-bridge --px4`` as PX4's simulator on its TCP port (lockstep by default, paced at
``--speed`` x real time with PX4's link-loss timeouts scaled to match; ``--realtime`` for a
nolockstep build), and the fly daemon on PX4's offboard link (UDP 14540 + N, PX4's system
id N + 1). PX4 logs the daemon's SANM arrays (``debug_array``: SDLOG_PROFILE debug bit).

The build must fit the timing: a lockstep build with ``--realtime``, or a nolockstep build
without it, is refused (exit 2); ``controls`` needs a PX4 that still has
SET_ACTUATOR_CONTROL_TARGET (v1.13 and older, nolockstep). The daemon's ESC map is the
build's (``common.px4_mixer.px4_esc_map``).

Printed: the daemon's phase table (against PX4's estimate) and the same phases scored
against the simulator's truth. In ``--out``: the daemon's tlog and summary, the truth log,
PX4's ULog, the bridge's and PX4's output. Exit code: the daemon's (docs/daemon.md); 1 if
PX4 or the bridge failed; 2 for a refused build, option or scenario.
"""

from __future__ import annotations

import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import BinaryIO

from sanm_companion.app.simulator import (
    BRIDGE_COMMAND,
    Px4BuildError,
    Px4Sitl,
    Px4StartError,
    find_px4_builds,
    select_build,
)
from sanm_companion.app.sitl import FLY_COMMAND, score_flight, stop_process, wait_for_daemon
from sanm_companion.common.px4_mixer import px4_esc_map
from sanm_companion.config.paths import resolve_config

__all__ = ["launch_px4", "run_px4", "Px4SitlError", "PX4_PARAMS", "Px4Flight"]


PX4_PARAMS = {"SDLOG_PROFILE": 163.0, "EKF2_GPS_DELAY": 0.0}
"""Parameters added to the launcher's: SDLOG_PROFILE 131 (PX4 SITL's default) plus the debug
bit 32, so PX4's ULog holds the SANM arrays it receives (``debug_array``); EKF2_GPS_DELAY 0
ms, because sim-bridge's HIL_GPS has no latency (v1.13's default 110 ms, a real receiver's,
made EKF2 fuse each fix 110 ms late: 0.1-0.2 m of estimate error in the figure-8)."""


class Px4SitlError(ValueError):
    """A build, option or scenario that cannot be flown (exit 2)."""


def _select(px4: str, version: str | None, realtime: bool, output: str):
    if output == "motors":
        raise Px4SitlError("--output motors needs a pass-through mixer; real PX4 mixes (use controls, rates "
                           "or attitude)")
    try:
        builds = find_px4_builds(px4)
    except Px4BuildError as exc:
        raise Px4SitlError(str(exc)) from None
    have = "; ".join(x.describe() for x in builds)
    any_version = select_build(builds, version, None)
    if any_version is None:
        raise Px4SitlError(f"{px4}: no PX4 {version or ''} build (have: {have})")
    if output == "controls" and not any(x.version is not None and x.version[:2] <= (1, 13) for x in builds
                                        if x.matches(version)):
        raise Px4SitlError(f"--output controls needs PX4 v1.13 or older (SET_ACTUATOR_CONTROL_TARGET was "
                           f"removed in v1.14); have: {have}")
    b = select_build(builds, version, not realtime)
    if b is None:
        raise Px4SitlError(f"{px4}: no {'nolockstep' if realtime else 'lockstep'} build (have: {have}); "
                           + ("a lockstep build needs lockstep: drop --realtime" if realtime else
                              "a nolockstep build runs on the wall clock: add --realtime"))
    if output == "controls" and b.lockstep:
        raise Px4SitlError("--output controls needs a nolockstep build with --realtime (PX4's lockstep SITL "
                           "refuses SET_ACTUATOR_CONTROL_TARGET)")
    return b


class Px4Flight:
    """PX4 SITL, ``sim-bridge --px4`` and the fly daemon for one flight (a context manager).

    :meth:`start` starts PX4 and the bridge, waits until PX4 is ready and starts the daemon
    (``daemon_stderr=subprocess.PIPE`` lets a caller read its status lines);
    :meth:`wait` waits for the daemon; :meth:`close` stops every process this started
    (SIGINT/SIGTERM, then SIGKILL) and collects the logs and scores into :attr:`result`.
    Arguments as :func:`launch_px4`.

    Raises:
        Px4SitlError: from the constructor, a refused build, option or scenario.
    """

    def __init__(self, px4: str, scenario: str, out_dir: Path, controller: str | None = None,
                 output: str = "rates", realtime: bool = False, speed: float = 1.0, version: str | None = None,
                 fly_args=(), bridge_args=(), echo=print, daemon_stderr=None):
        path = Path(resolve_config(scenario, "scenarios"))
        if not path.exists():
            raise Px4SitlError(f"scenario {scenario!r}: {path} does not exist")
        if not (speed > 0):
            raise Px4SitlError(f"--speed must be > 0, got {speed}")
        self.build = _select(px4, version, realtime, output)
        self.path, self.controller, self.output, self.realtime, self.speed = path, controller, output, realtime, speed
        self.fly_args, self.bridge_args, self.echo, self.daemon_stderr = list(fly_args), list(bridge_args), echo, \
            daemon_stderr
        self.out_dir = Path(out_dir)
        tag = f"{path.stem}-{controller or 'default'}-{output}"
        self.tlog, self.summary_json = self.out_dir / f"{tag}.tlog", self.out_dir / f"{tag}-summary.json"
        self.truth = self.out_dir / f"{tag}-truth.tlog"
        self.bridge_log, self.run_dir = self.out_dir / f"{tag}-sim-bridge.log", self.out_dir / f"{tag}-px4"
        self.ulog = self.out_dir / f"{tag}.ulg"
        self.sitl: Px4Sitl | None = None
        self.bridge: subprocess.Popen[bytes] | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self._blog: BinaryIO | None = None
        self._t0 = math.nan
        self.result = {"daemon_code": None, "bridge_code": None, "px4_code": None, "timed_out": False,
                       "tlog": str(self.tlog), "summary_json": str(self.summary_json), "truth_log": str(self.truth),
                       "bridge_log": str(self.bridge_log), "ulog": None, "summary": None, "truth_phases": None,
                       "build": self.build.describe(), "wall_s": 0.0}

    def start(self) -> Px4Flight:
        self._t0 = time.monotonic()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for p in (self.summary_json, self.truth, self.ulog):
            if p.exists():
                p.unlink()
        if self.run_dir.exists():
            shutil.rmtree(self.run_dir)
        self.sitl = Px4Sitl(self.build, run_dir=self.run_dir, params=PX4_PARAMS,
                            speed_factor=None if self.realtime else self.speed)
        self.sitl.start()
        ports = self.sitl.ports
        assert ports is not None   # start() chose the instance (or raised)
        bridge_cmd = [*BRIDGE_COMMAND, "--px4", "--px4-port", str(ports.sim_tcp),
                      "--scenario", str(self.path), "--truth-log", str(self.truth), "--truth-log-rate", "0",
                      "--px4-connect-timeout", "60"]
        bridge_cmd += ["--realtime"] if self.realtime else ["--speed", f"{self.speed:g}"]
        bridge_cmd += self.bridge_args
        self.echo(f"px4: {self.build.describe()}, instance {ports.instance} (run folder {self.run_dir})")
        self.echo("bridge: sim-bridge " + " ".join(bridge_cmd[3:]))
        self._blog = open(self.bridge_log, "wb")  # noqa: SIM115  the bridge's output while it runs; closed in close()
        self.bridge = subprocess.Popen(bridge_cmd, stdout=self._blog, stderr=subprocess.STDOUT,
                                       start_new_session=True)
        self.sitl.wait_ready(timeout_s=180.0)
        a, b = px4_esc_map(self.build.version or (1, 13))
        fly_cmd = [*FLY_COMMAND, "fly", "--connect", f"udpin:127.0.0.1:{ports.offboard_remote}",
                   "--target-system", str(ports.sysid), "--sysid", str(ports.sysid), "--mission", str(self.path),
                   "--output", self.output, "--esc-map", f"{a:g}", f"{b:g}", "--log", str(self.tlog),
                   "--summary-json", str(self.summary_json)]
        if self.controller:
            fly_cmd += ["--controller", self.controller]
        if not self.realtime:
            fly_cmd.append("--lockstep")
        fly_cmd += self.fly_args
        self.echo("daemon: sanm-companion " + " ".join(fly_cmd[3:]))
        self.daemon = subprocess.Popen(fly_cmd, start_new_session=True, stderr=self.daemon_stderr)
        return self

    def wait(self, timeout_s: float, interrupted=()) -> int | None:
        """Wait for the daemon (forwarding each new entry of ``interrupted`` as SIGINT)."""
        bridge, sitl = self.bridge, self.sitl
        assert self.daemon is not None and bridge is not None and sitl is not None   # start() made them
        self.result["daemon_code"] = wait_for_daemon(
            self.daemon, self._t0, timeout_s, lambda: bridge.poll() is None and sitl.running(),
            self.result, interrupted)
        return self.result["daemon_code"]

    def close(self) -> dict:
        """Stop everything this started; collect the ULog, the summary and the truth score."""
        r = self.result
        if self.daemon is not None and self.daemon.poll() is None:
            stop_process(self.daemon, signal.SIGTERM, 5.0)
        if self.daemon is not None and r["daemon_code"] is None:
            r["daemon_code"] = self.daemon.returncode
        if self.bridge is not None and r["bridge_code"] is None:
            r["bridge_code"] = stop_process(self.bridge, signal.SIGINT, 10.0)
        if self.sitl is not None and r["px4_code"] is None:
            r["px4_code"] = self.sitl.stop()
        if self._blog is not None:
            self._blog.close()
            self._blog = None
        r["wall_s"] = time.monotonic() - self._t0
        ulogs = sorted(self.run_dir.glob("log/**/*.ulg"), key=lambda p: p.stat().st_mtime)
        if ulogs and r["ulog"] is None:
            shutil.copyfile(ulogs[-1], self.ulog)
            r["ulog"] = str(self.ulog)
        score_flight(r, self.summary_json, self.tlog, self.truth, self.echo)
        return r

    def __enter__(self) -> Px4Flight:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()


def launch_px4(px4: str, scenario: str, out_dir: Path, controller: str | None = None, output: str = "rates",
               realtime: bool = False, speed: float = 1.0, version: str | None = None,
               fly_args=(), bridge_args=(), timeout_s: float = 600.0, echo=print) -> dict:
    """One flight through real PX4 SITL; returns codes, paths and summaries (module docstring).

    Raises:
        Px4SitlError: a refused build, option or scenario (nothing started).
    """

    flight = Px4Flight(px4, scenario, out_dir, controller, output, realtime, speed, version, fly_args,
                       bridge_args, echo)
    interrupted: list = []
    previous = {s: signal.signal(s, lambda signum, frame: interrupted.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        flight.start()
        flight.wait(timeout_s, interrupted)
    except Px4StartError as exc:
        echo(f"px4: {exc}")
        flight.result["px4_error"] = str(exc)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        flight.close()
    return flight.result


def format_truth_table(phases: dict, window) -> str:
    """The phase table scored against the truth."""
    lines = ["against the simulator's truth:",
             f"{'phase':<18}{'samples':>8}{'rmse_pos_m':>12}{'max_pos_m':>11}"]

    def f(x):
        return "n/a" if x is None else f"{x:.4f}"

    for name, m in phases.items():
        label = f"trajectory {window[0]:g}-{window[1]:g}s" if name == "trajectory" else name
        lines.append(f"{label:<18}{m['n_samples']:>8}{f(m['rmse_pos_m']):>12}{f(m['max_pos_err_m']):>11}")
    return "\n".join(lines)


def run_px4(args) -> int:
    """``sitl --px4``: fly, print the tables. Returns the exit code."""
    try:
        r = launch_px4(args.px4, args.scenario, Path(args.out), args.controller,
                       output="rates" if args.output is None else args.output, realtime=args.realtime,
                       speed=args.speed, version=args.px4_version, fly_args=args.fly_arg,
                       bridge_args=args.bridge_arg, timeout_s=args.timeout_s,
                       echo=lambda s: print(s, file=sys.stderr, flush=True))
    except Px4SitlError as exc:
        print(f"sanm-companion sitl: error: {exc}", file=sys.stderr)
        return 2
    if r["truth_phases"]:   # the daemon printed its own table (against PX4's estimate) already
        print(format_truth_table(r["truth_phases"], r["summary"]["trajectory_window_s"]))
        off = r.get("truth_origin_offset_ned_m")
        if off is not None:
            print("(truth in PX4's local frame: its origin is " + ", ".join(f"{x:+.3f}" for x in off)
                  + " m NED from the simulator's, measured on the ground before take-off)")
    print(f"sitl --px4: {r['build']}; daemon exit {r['daemon_code']}, sim-bridge exit {r['bridge_code']}, "
          f"PX4 exit {r['px4_code']}" + (" (timed out)" if r["timed_out"] else "")
          + f", {r['wall_s']:.1f} s wall; tlog {r['tlog']}; truth {r['truth_log']}; ULog {r['ulog']}")
    d = r["daemon_code"]
    if d not in (0, None):
        return int(d)
    if d is None or r["timed_out"] or r.get("px4_error"):
        return 1
    return 0
