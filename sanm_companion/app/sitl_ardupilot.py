"""``sanm-companion sitl --ardupilot PATH``: the daemon flying real ArduCopter SITL on the JSBSim quad.

    sanm-companion sitl --ardupilot ../shared/ardupilot                    # figure8_wind, attitude
    sanm-companion sitl --ardupilot arducopter --output rates --controller geometric --out /tmp/run

Three processes on loopback (``sim_bridge.ardupilot``, docs/ardupilot.md):

* ``sim-bridge --ardupilot`` on the JSON physics port of a free SITL instance N (UDP
  9002 + 10 N), the scenario's true vehicle, disturbances and seed, with the truth log;
* ArduCopter SITL from PATH (a binary, the tarball, or a folder of them) in a fresh run
  folder (``sim_bridge.ardupilot.launcher.ArduPilotSitl``: ``--wipe``, the parameter file of
  the scenario's nominal vehicle, its own session), started at ``--speedup``
  :data:`BOOT_SPEEDUP` so its 41 simulated seconds of start-up (GPS, EKF origin, EKF using
  GPS) pass in a few wall seconds, then set to ``SIM_SPEEDUP = --speed`` (1 by default:
  real time) once it is ready, because it does not wait for the companion: a daemon
  that answers in L wall seconds is L x speed late in ArduPilot's time;
* the fly daemon on a MAVLink link of its own. ArduPilot's MAVLink ports are TCP
  (SERIAL0 ``tcp:127.0.0.1:5760+10N``, SERIAL1 5762+10N used by the launcher) and the
  daemon's link is UDP only, so SITL gets an extra port, ``--serial2
  udpclient:127.0.0.1:P`` (one MAVLink packet per datagram, checked), and the daemon listens
  on ``udpin:127.0.0.1:P``; SERIAL0 stays free for a ground station or a test. When the
  daemon's link has TCP, ``--connect tcp:127.0.0.1:5760+10N`` can replace the extra port.

The daemon runs with ``--lockstep`` (ArduPilot's clock is the physics clock: a stall of the
pair is no loss) and the output mode asked (``attitude`` by default, ArduPilot's ``auto``).
It sets ``GUID_OPTIONS`` bit 3 itself before arming (docs/ardupilot.md).

Printed: the daemon's phase table (against ArduPilot's estimate) and the same phases scored
against the physics' truth (``sanm_companion.logs.truth_score``, in ArduPilot's local frame).
In ``--out``: the daemon's tlog and summary, the truth log, ArduPilot's ``.BIN`` DataFlash
log, the bridge's and ArduCopter's output. Exit code: the daemon's (docs/daemon.md); 1 if
ArduPilot or the bridge failed (ArduPilot never ready: not answering); 2 for a refused build
path, option, scenario or a busy instance.
"""

from __future__ import annotations

import math
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO

from sanm_companion.app.simulator import (
    BRIDGE_COMMAND,
    DEFAULT_HOME,
    ArduPilotError,
    ArduPilotSitl,
    arducopter_parameters,
    autotuned_gains,
    find_ardupilot_builds,
    load_scenario,
)
from sanm_companion.app.sitl import FLY_COMMAND, score_flight, stop_process, wait_for_daemon
from sanm_companion.app.sitl_px4 import format_truth_table
from sanm_companion.config.paths import resolve_config

__all__ = ["ArduPilotFlight", "ArduPilotSitlError", "launch_ardupilot", "run_ardupilot", "BOOT_SPEEDUP",
           "NO_SENSOR_NOISE", "sitl_parameters"]


BOOT_SPEEDUP = 100.0
"""ArduCopter's ``--speedup`` until it is ready (the pair then runs as fast as it can)."""

NO_SENSOR_NOISE = {"SIM_BARO_RND": 0.0}
"""ArduPilot parameters for noise-free simulated sensors (the only noisy one by default in
4.5.7 is the barometer, 0.2 m; IMU, GPS and compass noise default to 0), as the PX4 rows use
sim-bridge's ``--no-sensor-noise``: the estimate is then the truth up to the EKF."""


def sitl_parameters(home_alt_m: float) -> dict:
    """ArduPilot parameters this run adds for the simulated environment (ours).

    ``BARO_GND_TEMP``: the ISA temperature at the home altitude, degC. ArduPilot's SITL
    barometer makes its pressure from the standard atmosphere (``AP_Baro::SimpleAtmosphere``)
    but reports a board temperature of about 30 degC, and ArduPilot turns pressure into
    height (and its air-density ratio) with that ground temperature: 6 % too much height
    per metre (measured here: ArduPilot's estimate 0.09 m above the truth at 2 m, in every
    flight). With the ISA temperature given, its height matches the truth (as PX4's run sets
    EKF2_GPS_DELAY 0 for sim-bridge's GPS); the daemon reads the parameter and uses the same
    temperature for the air-density ratio, as ArduPilot does.
    """
    return {"BARO_GND_TEMP": 15.0}


class ArduPilotSitlError(ValueError):
    """A build path, option or scenario that cannot be flown (exit 2); nothing was started."""


def _free_udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


class ArduPilotFlight:
    """ArduCopter SITL, ``sim-bridge --ardupilot`` and the fly daemon for one flight (a context manager).

    :meth:`start` starts the physics and SITL, waits until SITL is ready, sets its pace and
    starts the daemon (``daemon_stderr=subprocess.PIPE`` lets a caller read its status lines);
    :meth:`wait` waits for the daemon; :meth:`close` stops every process this started (daemon
    SIGTERM, SITL SIGTERM then SIGKILL, bridge SIGINT, each escalating after a grace) and
    collects the logs and scores into :attr:`result`.

    Args:
        ardupilot: build path (binary, tarball or folder; ``$SANM_ARDUPILOT_SITL``).
        scenario: scenario file or built-in name.
        out_dir: folder of the logs.
        controller: the daemon's ``--controller`` (None: the scenario's).
        output: the daemon's ``--output`` (``attitude``, ``rates`` or ``auto``).
        speed: ArduPilot's ``SIM_SPEEDUP`` for the flight (simulated s per wall s, at most).
        params: ArduPilot parameters added to the launcher's (e.g. :data:`NO_SENSOR_NOISE`).
        autotuned: add ArduCopter's AUTOTUNE gains for the scenario's vehicle
            (``sim_bridge.ardupilot.frame.AUTOTUNED_GAINS``); False: ArduCopter's default gains.
        instance: SITL instance ``-I N`` (None: the lowest with every port free).
        fly_args, bridge_args: extra arguments of the daemon and of sim-bridge.
        ready_timeout_s: wall seconds for SITL to become ready (and 30 s for its first HEARTBEAT).
        daemon_log: write the daemon's stdout and stderr to ``OUT/<tag>-daemon.log`` instead of
            this process's (``daemon_stderr`` PIPE wins for stderr).

    Raises:
        ArduPilotSitlError: from the constructor, a wrong build path, option or scenario.
    """

    def __init__(self, ardupilot: str, scenario: str, out_dir: Path, controller: str | None = None,
                 output: str = "attitude", speed: float = 1.0, params: dict | None = None,
                 instance: int | None = None, fly_args=(), bridge_args=(), echo=print, daemon_stderr=None,
                 ready_timeout_s: float = 180.0, autotuned: bool = True, daemon_log: bool = False):
        if output not in ("attitude", "rates", "auto"):
            raise ArduPilotSitlError(f"--output {output}: ArduCopter takes SET_ATTITUDE_TARGET only (attitude or "
                                     "rates); it has no actuator-level offboard input")
        path = Path(resolve_config(scenario, "scenarios"))
        if not path.exists():
            raise ArduPilotSitlError(f"scenario {scenario!r}: {path} does not exist")
        if not (math.isfinite(speed) and 0.05 <= speed <= 100.0):
            raise ArduPilotSitlError(f"--speed must be in [0.05, 100], got {speed}")
        if instance is not None and not 0 <= instance <= 99:
            raise ArduPilotSitlError(f"--ap-instance must be in 0..99, got {instance}")
        try:
            builds = find_ardupilot_builds(ardupilot)
        except ArduPilotError as exc:
            raise ArduPilotSitlError(str(exc)) from None
        if not builds:
            raise ArduPilotSitlError("no ArduPilot build given (--ardupilot PATH or $SANM_ARDUPILOT_SITL)")
        try:
            self.scenario = load_scenario(str(path))
        except Exception as exc:   # ConfigError and friends: one line
            raise ArduPilotSitlError(str(exc)) from None
        self.build = builds[0]
        self.path, self.controller, self.output, self.speed = path, controller, output, float(speed)
        self.params, self.instance, self.autotuned = dict(params or {}), instance, autotuned
        self.fly_args, self.bridge_args, self.echo, self.daemon_stderr = list(fly_args), list(bridge_args), echo, \
            daemon_stderr
        self.ready_timeout_s = float(ready_timeout_s)
        self.out_dir = Path(out_dir)
        tag = f"{path.stem}-{controller or 'default'}-{output}-ardupilot"
        self.tag = tag
        self.tlog, self.summary_json = self.out_dir / f"{tag}.tlog", self.out_dir / f"{tag}-summary.json"
        self.truth = self.out_dir / f"{tag}-truth.tlog"
        self.bridge_log, self.run_dir = self.out_dir / f"{tag}-sim-bridge.log", self.out_dir / f"{tag}-run"
        self.bin_log = self.out_dir / f"{tag}.BIN"
        self.daemon_log = self.out_dir / f"{tag}-daemon.log" if daemon_log else None
        self._dlog: BinaryIO | None = None
        self.sitl: ArduPilotSitl | None = None
        self.bridge: subprocess.Popen[bytes] | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self.daemon_port: int | None = None
        self._blog: BinaryIO | None = None
        self._t0 = math.nan
        self.result: dict[str, Any] = {
            "daemon_code": None, "bridge_code": None, "ardupilot_code": None, "ardupilot_killed": False,
            "timed_out": False, "tlog": str(self.tlog), "summary_json": str(self.summary_json),
            "truth_log": str(self.truth), "bridge_log": str(self.bridge_log), "bin_log": None,
            "summary": None, "truth_phases": None, "build": self.build.label, "wall_s": 0.0,
            "instance": None, "ardupilot_error": None, "pids": {}}

    # ------------------------------------------------------------------ start
    def start(self) -> ArduPilotFlight:
        self._t0 = time.monotonic()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for p in (self.summary_json, self.truth, self.bin_log, self.tlog):
            if p.exists():
                p.unlink()
        if self.run_dir.exists():
            shutil.rmtree(self.run_dir)
        sc = self.scenario
        params = arducopter_parameters(sc.nominal, sc.physics_rate_hz)
        gains = autotuned_gains(sc.vehicle) if self.autotuned else {}
        params.update(gains)
        params.update(sitl_parameters(DEFAULT_HOME[2]))
        params.update(self.params)
        holder = _free_udp_socket()     # keeps the daemon's port until the daemon binds it
        self.daemon_port = holder.getsockname()[1]
        try:
            self.sitl = ArduPilotSitl(self.build, self.run_dir, params=params, instance=self.instance,
                                      home_yaw_deg=math.degrees(sc.initial_yaw_rad), speedup=BOOT_SPEEDUP,
                                      extra_args=("--serial2", f"udpclient:127.0.0.1:{self.daemon_port}"))
            n = self.sitl.reserve()
            self.result["instance"] = n
            bridge_cmd = [*BRIDGE_COMMAND, "--ardupilot", "--scenario", str(self.path),
                          "--ardupilot-port", str(self.sitl.json_port), "--truth-log", str(self.truth),
                          "--ardupilot-timeout", "60", *self.bridge_args]
            self.echo(f"ardupilot: {'AUTOTUNE gains of ' + sc.vehicle.name if gains else 'ArduCopter default gains'}")
            self.echo(f"ardupilot: {self.build.label} ({self.build.binary}), instance {n}: MAVLink "
                      f"{self.sitl.mavlink_url} (SERIAL0, free), daemon link udp 127.0.0.1:{self.daemon_port} "
                      f"(SERIAL2); run folder {self.run_dir}")
            self.echo("bridge: sim-bridge " + " ".join(bridge_cmd[3:]))
            self._blog = open(self.bridge_log, "wb")  # noqa: SIM115  the bridge's output while it runs; closed in close()
            self.bridge = subprocess.Popen(bridge_cmd, stdout=self._blog, stderr=subprocess.STDOUT,
                                           start_new_session=True)
            self.result["pids"]["bridge"] = self.bridge.pid
            self._wait_bridge_bound()
            self.sitl.start()
            assert self.sitl.proc is not None   # start() started it (or raised)
            self.result["pids"]["ardupilot"] = self.sitl.proc.pid
            info = self.sitl.wait_ready(timeout_s=self.ready_timeout_s,
                                        connect_timeout_s=min(30.0, self.ready_timeout_s))
            self.echo(f"ardupilot: ready at t = {info.time_boot_s:.1f} s (ArduPilot's clock) after "
                      f"{info.wall_s:.1f} s wall; flying at SIM_SPEEDUP {self.speed:g}")
            self.sitl.set_parameters({"SIM_SPEEDUP": self.speed})
            fly_cmd = [*FLY_COMMAND, "fly", "--connect", f"udpin:127.0.0.1:{self.daemon_port}",
                       "--target-system", "1", "--sysid", "1", "--mission", str(self.path), "--output", self.output,
                       "--lockstep", "--log", str(self.tlog), "--summary-json", str(self.summary_json)]
            if self.controller:
                fly_cmd += ["--controller", self.controller]
            fly_cmd += self.fly_args
            self.echo("daemon: sanm-companion " + " ".join(fly_cmd[3:]))
        finally:
            holder.close()
        out = err = None
        if self.daemon_log is not None:
            self._dlog = open(self.daemon_log, "wb")  # noqa: SIM115  the daemon's output while it runs; closed in close()
            out = err = self._dlog
        if self.daemon_stderr is not None:
            err = self.daemon_stderr
        self.daemon = subprocess.Popen(fly_cmd, start_new_session=True, stdout=out, stderr=err)
        self.result["pids"]["daemon"] = self.daemon.pid
        return self

    def _wait_bridge_bound(self, timeout_s: float = 60.0) -> None:
        """Until the physics printed its banner (its port is bound); a bridge that exits is an error."""
        assert self.bridge is not None   # start() made it just before
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            text = self.bridge_log.read_text(errors="replace") if self.bridge_log.exists() else ""
            if "ArduPilot JSON physics on" in text:
                return
            if self.bridge.poll() is not None:
                last = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("sim-bridge stats")]
                raise ArduPilotError(f"sim-bridge --ardupilot exited {self.bridge.returncode}"
                                     + (f": {last[-1].strip()}" if last else ""))
            time.sleep(0.05)
        raise ArduPilotError(f"sim-bridge --ardupilot did not bind its port within {timeout_s:g} s")

    # ------------------------------------------------------------------ wait / close
    def wait(self, timeout_s: float, interrupted=()) -> int | None:
        """Wait for the daemon (forwarding each new entry of ``interrupted`` as SIGINT)."""
        bridge, sitl = self.bridge, self.sitl
        assert self.daemon is not None and bridge is not None and sitl is not None   # start() made them
        self.result["daemon_code"] = wait_for_daemon(
            self.daemon, self._t0, timeout_s, lambda: bridge.poll() is None and sitl.running(),
            self.result, interrupted)
        return self.result["daemon_code"]

    def close(self) -> dict:
        """Stop everything this started; collect the .BIN log, the summary and the truth score."""
        r = self.result
        if self.daemon is not None and self.daemon.poll() is None:
            stop_process(self.daemon, signal.SIGTERM, 5.0)
        if self.daemon is not None and r["daemon_code"] is None:
            r["daemon_code"] = self.daemon.returncode
        if self.sitl is not None and r["ardupilot_code"] is None:
            r["ardupilot_code"] = self.sitl.stop(grace_s=3.0)
            r["ardupilot_killed"] = self.sitl.killed
        if self.bridge is not None and r["bridge_code"] is None:
            r["bridge_code"] = stop_process(self.bridge, signal.SIGINT, 10.0)
        for fh in (self._blog, self._dlog):
            if fh is not None:
                fh.close()
        self._blog = self._dlog = None
        r["wall_s"] = time.monotonic() - self._t0 if math.isfinite(self._t0) else 0.0
        bins = self.sitl.bin_logs() if self.sitl is not None else []
        if bins and r["bin_log"] is None:
            newest = max(bins, key=lambda p: p.stat().st_mtime)
            shutil.copyfile(newest, self.bin_log)
            r["bin_log"] = str(self.bin_log)
        score_flight(r, self.summary_json, self.tlog, self.truth, self.echo)
        return r

    def __enter__(self) -> ArduPilotFlight:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()


def launch_ardupilot(ardupilot: str, scenario: str, out_dir: Path, controller: str | None = None,
                     output: str = "attitude", speed: float = 1.0, params: dict | None = None,
                     instance: int | None = None, fly_args=(), bridge_args=(), timeout_s: float = 600.0,
                     ready_timeout_s: float = 180.0, echo=print, autotuned: bool = True,
                     daemon_log: bool = False) -> dict:
    """One flight through ArduCopter SITL; returns codes, paths and summaries (module docstring).

    Raises:
        ArduPilotSitlError: a refused build path, option or scenario (nothing started).
    """

    flight = ArduPilotFlight(ardupilot, scenario, out_dir, controller, output, speed, params, instance, fly_args,
                             bridge_args, echo, ready_timeout_s=ready_timeout_s, autotuned=autotuned,
                             daemon_log=daemon_log)
    interrupted: list = []
    previous = {s: signal.signal(s, lambda signum, frame: interrupted.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        flight.start()
        flight.wait(timeout_s, interrupted)
    except ArduPilotError as exc:
        echo(f"ardupilot: {exc}")
        flight.result["ardupilot_error"] = str(exc)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        flight.close()
    return flight.result


def _parse_params(items) -> dict:
    out = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip().upper()] = float(value)
        except ValueError:
            raise ArduPilotSitlError(f"--ap-param {item!r}: expected NAME=VALUE (a number)") from None
    return out


def run_ardupilot(args) -> int:
    """``sitl --ardupilot``: fly, print the tables. Returns the exit code."""

    try:
        params = dict(NO_SENSOR_NOISE) if args.no_sensor_noise else {}
        params.update(_parse_params(args.ap_param))
        if args.realtime:
            raise ArduPilotSitlError("--realtime: ArduCopter SITL with sim-bridge --ardupilot always runs in "
                                     "lockstep (its pace is --speed)")
        r = launch_ardupilot(args.ardupilot, args.scenario, Path(args.out), args.controller,
                             output="attitude" if args.output is None else args.output,
                             speed=1.0 if args.speed is None else args.speed, params=params,
                             instance=args.ap_instance, fly_args=args.fly_arg, bridge_args=args.bridge_arg,
                             timeout_s=args.timeout_s, ready_timeout_s=args.ap_ready_timeout_s,
                             echo=lambda s: print(s, file=sys.stderr, flush=True),
                             autotuned=not args.ap_default_gains)
    except ArduPilotSitlError as exc:
        print(f"sanm-companion sitl: error: {exc}", file=sys.stderr)
        return 2
    if r["ardupilot_error"] and r["daemon_code"] is None:
        print(f"sanm-companion sitl: error: {r['ardupilot_error']}", file=sys.stderr)
        busy = "port is busy" in r["ardupilot_error"] or "in use" in r["ardupilot_error"]
        return 2 if busy else 1
    if r["truth_phases"]:   # the daemon printed its own table (against ArduPilot's estimate) already
        print(format_truth_table(r["truth_phases"], r["summary"]["trajectory_window_s"]))
        off = r.get("truth_origin_offset_ned_m")
        if off is not None:
            print("(truth in ArduPilot's local frame: its origin is " + ", ".join(f"{x:+.3f}" for x in off)
                  + " m NED from the simulator's, measured on the ground before take-off)")
    print(f"sitl --ardupilot: {r['build']}, instance {r['instance']}; daemon exit {r['daemon_code']}, sim-bridge "
          f"exit {r['bridge_code']}, ArduPilot exit {r['ardupilot_code']}" + (" (timed out)" if r["timed_out"] else "")
          + f", {r['wall_s']:.1f} s wall; tlog {r['tlog']}; truth {r['truth_log']}; .BIN {r['bin_log']}")
    d = r["daemon_code"]
    if d not in (0, None):
        return int(d)
    if d is None or r["timed_out"] or r.get("ardupilot_error"):
        return 1
    return 0
