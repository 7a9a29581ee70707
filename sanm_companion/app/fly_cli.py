"""``sanm-companion fly``: the command line of the offboard control daemon.

    sanm-companion fly                                   # udpin:127.0.0.1:14540, figure8_wind's mission
    sanm-companion fly --connect /dev/serial0,921600 --mission configs/scenarios/figure8_wind.toml \\
                       --controller sanm --log out/flight.tlog

The daemon itself is :class:`sanm_companion.app.fly.FlyDaemon`; this module turns the
arguments into its options, checks every output path before anything flies, installs the
signal handlers, prints the summary and returns the exit code (docs/daemon.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

from sanm_companion.app import flight as fl
from sanm_companion.app import safety as sf
from sanm_companion.app.fly import (
    AUTO_OUTPUT,
    DEFAULT_CONNECT,
    DEFAULT_MISSION,
    MAX_TEST_SETPOINT_DELAY,
    FlyDaemon,
    FlyOptions,
)
from sanm_companion.app.monitor import MONITOR_ACTIONS, MonitorLimits
from sanm_companion.app.session import MAX_RATE_LEAD_S, SessionConfig, bounded_trajectory
from sanm_companion.common.px4_mixer import Px4Mixer, load_mixer_geometry, mismatch
from sanm_companion.config.mission_file import CONTROLLER_NAMES, load_mission
from sanm_companion.config.paths import resolve_config
from sanm_companion.config.validate import ConfigError, Table
from sanm_companion.core.setpoints import OUTPUT_MODES, PX4_ATTITUDE_P_GAINS, RATE_FEEDFORWARD, EscMap, ThrustModel
from sanm_companion.mavlink.link import LinkError, parse_url

__all__ = ["add_arguments", "run", "options_from_args", "format_summary", "check_writable"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``sanm-companion fly``."""
    g = parser.add_argument_group("connection")
    g.add_argument("--connect", default=DEFAULT_CONNECT, metavar="URL",
                   help="udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
                        "serial:DEVICE:BAUD, DEVICE,BAUD or DEVICE (with --baud) "
                        f"(default {DEFAULT_CONNECT}; docs/daemon.md)")
    g.add_argument("--baud", type=int, default=None, metavar="BAUD",
                   help="serial speed of a bare DEVICE (default 115200, as pymavlink)")
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: the secret key (32 bytes raw or 64 hex digits) in FILE, not readable "
                        "by other users; everything sent is signed, everything received must be")
    g.add_argument("--signing-state", default=None, metavar="FILE",
                   help="where the signing timestamps are kept so they never go back "
                        "(default FILE.fly.state beside the key)")
    g.add_argument("--signing-link-id", type=int, default=0, metavar="N",
                   help="this link's id in the signatures (0..255, default 0)")
    g.add_argument("--target-system", type=int, default=1, metavar="ID", help="autopilot system id (1)")
    g.add_argument("--target-component", type=int, default=1, metavar="ID", help="autopilot component id (1)")
    g.add_argument("--sysid", type=int, default=1, metavar="ID",
                   help="this companion's system id (default 1, the vehicle's; component is 191)")
    g.add_argument("--lockstep", action="store_true",
                   help="the vehicle is a lockstep simulator: judge the state feed and heartbeats on its "
                        "clock (sanm-companion sitl sets this)")
    g.add_argument("--test-setpoint-delay", type=int, default=0, metavar="N",
                   help="testing, --lockstep only: send every setpoint N setpoints late (N state periods "
                        "of added loop delay, to measure the delay margin: bench/rates_delay_margin.py)")
    g.add_argument("--lockstep-backstop-s", type=float, default=sf.LOCKSTEP_BACKSTOP_S, metavar="S",
                   help=f"lockstep: wall time without states or heartbeats that still ends the flight "
                        f"({sf.LOCKSTEP_BACKSTOP_S:g} s)")
    g = parser.add_argument_group("setpoints")
    g.add_argument("--output", choices=("auto",) + OUTPUT_MODES, default="auto",
                   help="setpoint interface: motors (pass-through mixer), controls (PX4 v1.13 group 0 "
                        "through the inverse of its mixer; nolockstep), rates (SET_ATTITUDE_TARGET body "
                        "rates + thrust), attitude (quaternion + thrust); auto: what the detected "
                        f"autopilot takes ({', '.join(f'{k} {v}' for k, v in AUTO_OUTPUT.items())})")
    g.add_argument("--px4-mixer", default="quad_wide", metavar="NAME|PATH",
                   help="controls: PX4's mixer geometry of the airframe (configs/mixers/; default quad_wide, "
                        "PX4's iris)")
    g.add_argument("--esc-map", type=float, nargs=2, default=None, metavar=("A", "B"),
                   help="rates/attitude/controls: the autopilot's motor output m in [0, 1] drives rotor "
                        "speed A m + B rad/s (default: omega_max m; PX4 v1.13 SITL iris 875 175, v1.15 "
                        "1000 100; sanm-companion sitl sets it)")
    g.add_argument("--thr-mdl-fac", type=float, default=0.0, metavar="K",
                   help="rates/attitude/controls: PX4's thrust-model factor (THR_MDL_FAC, 0); ArduPilot's "
                        "MOT_THST_EXPO, MOT_SPIN_MIN/MAX are read from the autopilot")
    g.add_argument("--air-density-ratio", type=float, default=None, metavar="R",
                   help="ArduPilot: its air-density ratio rho/rho0, which its throttle compensates (default: "
                        "computed from its SCALED_PRESSURE as ArduPilot does; docs/ardupilot.md)")
    g.add_argument("--k-att", type=float, nargs=3, default=None, metavar=("R", "P", "Y"),
                   help="rates: attitude P gains of the body-rate command, 1/s (default: the autopilot's, "
                        "PX4 6.5 6.5 2.8, ArduPilot 4.5 4.5 4.5)")
    g.add_argument("--rate-lead-s", type=float, default=None, metavar="S",
                   help="rates: lead the commanded rate by the autopilot's rate-loop lag, Omega_c + S "
                        "Omegadot_c (default: the autopilot's, PX4 0.08 (its measured lag), ArduPilot 0; "
                        "docs/px4.md)")
    g.add_argument("--rate-ff", nargs="?", const="omega_c", default=None, choices=RATE_FEEDFORWARD,
                   help="attitude: the body-rate feed-forward sent with the quaternion: none, omega_c (the "
                        "commanded Omega_c; the value when the option is given alone) or setpoint (the rate of "
                        "the setpoints themselves); default: the autopilot's, PX4 none, ArduPilot setpoint")
    g.add_argument("--attitude-lead", action=argparse.BooleanOptionalAction, default=None,
                   help="attitude: lead R_c by Omega_c / k_att (default: PX4 yes, ArduPilot no; "
                        "--no-attitude-lead sends R_c itself; docs/daemon.md)")
    g = parser.add_argument_group("mission")
    g.add_argument("--mission", default=DEFAULT_MISSION, metavar="PATH",
                   help="mission or scenario file, or a built-in scenario name (default figure8_wind)")
    g.add_argument("--controller", choices=CONTROLLER_NAMES, default=None,
                   help="controller law (default: the mission's [controller].name)")
    g.add_argument("--climb-s", type=float, default=3.0, metavar="S", help="take-off time (3 s)")
    g.add_argument("--land-s", type=float, default=3.0, metavar="S", help="landing time (3 s)")
    g.add_argument("--settle-s", type=float, default=None, metavar="S",
                   help="trajectory time left out of the summary (default: the file's settle_s, else 0)")
    g = parser.add_argument_group("logging")
    g.add_argument("--log", default=None, metavar="PATH.tlog",
                   help="tlog of everything sent and received (default out/fly-<UTC time>.tlog)")
    g.add_argument("--no-log", action="store_true", help="write no tlog")
    g.add_argument("--summary-json", default=None, metavar="PATH", help="write the tracking summary as JSON")
    g = parser.add_argument_group("safety")
    g.add_argument("--stale-after-s", type=float, default=0.1, metavar="S",
                   help="state older than this is stale: hold the last command (0.1 s)")
    g.add_argument("--stale-grace-s", type=float, default=0.5, metavar="S",
                   help="hold this long, then ask for the failsafe mode and exit 4 (0.5 s)")
    g.add_argument("--failsafe", choices=sf.FAILSAFE_MODES, default="land",
                   help="mode to ask for when the state feed is lost or control is lost (land)")
    g.add_argument("--heartbeat-timeout-s", type=float, default=3.0, metavar="S",
                   help="autopilot heartbeat silence that ends the flight, exit 3 (3 s)")
    g.add_argument("--on-refusal", choices=("retry", "abort"), default="retry",
                   help="arming/mode refused: retry (up to --attempts) or abort, exit 5 (retry)")
    g.add_argument("--attempts", type=int, default=3, metavar="N", help="refusals before aborting (3)")
    g.add_argument("--retry-interval-s", type=float, default=1.0, metavar="S", help="wait before a retry (1 s)")
    g.add_argument("--mass-ratio", type=float, nargs=2, default=(0.2, 5.0), metavar=("LO", "HI"),
                   help="m_bar / nominal mass outside [LO, HI] -> geometric fallback (0.2 5)")
    g.add_argument("--monitor", choices=MONITOR_ACTIONS, default=None,
                   help="loss-of-control monitor: act on its limits, or only observe and report them "
                        "(default: the mission's [monitor] action, else act)")
    g.add_argument("--control-lost-timeout-s", type=float, default=60.0, metavar="S",
                   help="after a loss of control, wait this long for the vehicle to be disarmed, then "
                        "leave it to the autopilot (exit 9 either way; 60 s)")
    g.add_argument("--prestream-s", type=float, default=1.5, metavar="S",
                   help="vehicle time of neutral setpoints before arming (1.5 s)")
    g.add_argument("--connect-timeout-s", type=float, default=30.0, metavar="S",
                   help="wait this long for the autopilot, then exit 7 (30 s)")


def options_from_args(args: argparse.Namespace, mission, settle_default: float = 0.0) -> FlyOptions:
    """FlyOptions from parsed arguments (ValueError on a bad value)."""
    bounds = dataclasses.replace(sf.EstimateBounds(), mass_ratio=tuple(args.mass_ratio))
    safety = sf.SafetyConfig(stale_after_s=args.stale_after_s, stale_grace_s=args.stale_grace_s,
                             failsafe_mode=args.failsafe, heartbeat_timeout_s=args.heartbeat_timeout_s,
                             on_refusal=args.on_refusal, command_attempts=args.attempts,
                             retry_interval_s=args.retry_interval_s, bounds=bounds)
    if not (args.prestream_s >= 0 and args.connect_timeout_s > 0 and args.climb_s > 0 and args.land_s > 0):
        raise ValueError("--prestream-s must be >= 0; --connect-timeout-s, --climb-s, --land-s > 0")
    if not (args.lockstep_backstop_s > 0 and args.control_lost_timeout_s > 0):
        raise ValueError("--lockstep-backstop-s and --control-lost-timeout-s must be > 0")
    if not 0 <= args.signing_link_id <= 255:
        raise ValueError("--signing-link-id must be 0..255")
    try:                                        # a bad URL or --baud is refused before anything opens
        parse_url(args.connect, args.baud)
    except LinkError as exc:
        raise ValueError(exc.strerror or str(exc)) from None
    flight = fl.FlightConfig(control_rate_hz=mission.control_rate_hz, prestream_s=args.prestream_s,
                             connect_timeout_s=args.connect_timeout_s,
                             control_lost_timeout_s=args.control_lost_timeout_s, safety=safety)
    limits = dict(mission.monitor)
    if args.monitor is not None:
        limits["action"] = args.monitor
    if not 0.0 <= args.thr_mdl_fac <= 1.0:
        raise ValueError(f"--thr-mdl-fac must be in [0, 1], got {args.thr_mdl_fac}")
    if args.k_att is not None and not all(0.0 < k <= 100.0 for k in args.k_att):
        raise ValueError(f"--k-att gains must be in (0, 100] 1/s, got {args.k_att}")
    if args.test_setpoint_delay and not (0 < args.test_setpoint_delay <= MAX_TEST_SETPOINT_DELAY and args.lockstep):
        raise ValueError(f"--test-setpoint-delay must be in [0, {MAX_TEST_SETPOINT_DELAY}] and needs --lockstep, "
                         f"got {args.test_setpoint_delay}{'' if args.lockstep else ' without --lockstep'}")
    if args.rate_lead_s is not None and not 0.0 <= args.rate_lead_s <= MAX_RATE_LEAD_S:
        raise ValueError(f"--rate-lead-s must be in [0, {MAX_RATE_LEAD_S:g}] s, got {args.rate_lead_s}")
    if args.air_density_ratio is not None and not 0.5 <= args.air_density_ratio <= 1.25:
        raise ValueError(f"--air-density-ratio must be in [0.5, 1.25] (ArduPilot's range), "
                         f"got {args.air_density_ratio}")
    auto = frozenset(name for name, given in (("k_att_rad_s", args.k_att), ("rate_feedforward", args.rate_ff),
                                              ("attitude_lead", args.attitude_lead),
                                              ("rate_lead_s", args.rate_lead_s)) if given is None)
    mixer = px4_mixer_for(args.px4_mixer, mission.nominal, args.thr_mdl_fac) if args.output == "controls" else None
    session = SessionConfig(climb_s=args.climb_s, land_s=args.land_s,
                            settle_s=settle_default if args.settle_s is None else args.settle_s,
                            bounds=bounds, limits=MonitorLimits(**limits),
                            output="motors" if args.output == "auto" else args.output,
                            thrust_model=ThrustModel.of(mission.nominal, args.thr_mdl_fac,
                                                        EscMap(*args.esc_map) if args.esc_map else None),
                            k_att_rad_s=tuple(args.k_att) if args.k_att is not None else PX4_ATTITUDE_P_GAINS,
                            rate_feedforward=args.rate_ff or "none",
                            attitude_lead=args.attitude_lead is not False,
                            rate_lead_s=args.rate_lead_s or 0.0, mixer=mixer)
    log = None
    if not args.no_log:
        log = args.log or os.path.join("out", time.strftime("fly-%Y%m%dT%H%M%SZ.tlog", time.gmtime()))
    return FlyOptions(connect=args.connect, baud=args.baud, signing_key=args.signing_key,
                      signing_state=args.signing_state, signing_link_id=args.signing_link_id,
                      controller=args.controller, log_path=log,
                      summary_json=args.summary_json, target_system=args.target_system,
                      target_component=args.target_component, source_system=args.sysid,
                      lockstep=args.lockstep, lockstep_backstop_s=args.lockstep_backstop_s,
                      test_setpoint_delay=args.test_setpoint_delay,
                      session=session, flight=flight, output_auto=args.output == "auto", session_auto=auto,
                      air_density_ratio=args.air_density_ratio)


def px4_mixer_for(name_or_path: str, vehicle, thr_mdl_fac: float):
    """PX4's mixer for the nominal vehicle, checked against it (ConfigError otherwise)."""

    geom = load_mixer_geometry(name_or_path)
    why = mismatch(geom, vehicle)
    if why:
        raise ConfigError(str(name_or_path), "rotor", why)
    return Px4Mixer(geom, thr_mdl_fac)


def check_writable(path: str, what: str) -> None:
    """Refuse (OSError, naming ``what``) an output path that cannot be written, before flying.

    Creates the parent folders and opens the file for appending (creating it empty when new),
    which is what the later write needs.
    """
    p = Path(path)
    try:
        if p.exists() and not p.is_file():
            raise OSError(f"{what} {path}: not a regular file")
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "a"):
            pass
    except OSError as exc:
        raise OSError(f"{what} {path}: cannot write: {exc.strerror or exc}") from None


def _settle_of(path: Path) -> float:
    t = Table.load(path)
    v = t.data.get("settle_s", 0.0)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0


def format_summary(s: dict) -> str:
    """Readable tracking summary of :meth:`FlyDaemon.summary`."""
    lines = [f"mission {s['mission']}  controller {s['controller']}"
             + (f" -> {s['controller_at_end']} ({s['fallback_reason']})" if s.get("fallback_reason") else ""),
             f"exit {s['exit_code']}: {s['exit_reason']}"]
    lines.append(f"{'phase':<18}{'samples':>8}{'rmse_pos_m':>12}{'max_pos_m':>11}{'rmse_att_deg':>14}{'sat':>7}")
    for name, m in s["phases"].items():
        label = name
        if name == "trajectory":
            w = s["trajectory_window_s"]
            label = f"trajectory {w[0]:g}-{w[1]:g}s"

        def f(x, fmt):
            return "n/a" if x is None else format(x, fmt)
        lines.append(f"{label:<18}{m['n_samples']:>8}{f(m['rmse_pos_m'], '.4f'):>12}"
                     f"{f(m['max_pos_err_m'], '.4f'):>11}{f(m['rmse_att_deg'], '.3f'):>14}"
                     f"{f(m['saturation_frac'], '.3f'):>7}")
    c = s["counts"]
    lines.append(f"steps {c['steps']}, skipped inputs {c['skipped_input']}, superseded states "
                 f"{c.get('superseded', 0)} (answered by a newer state's setpoint), re-sent setpoints "
                 f"{c['resent']}, fallbacks {c['fallbacks']}; link {s.get('link', {})}")
    mon = s.get("monitor") or {}
    for ev in mon.get("events", []):
        lines.append(f"monitor: {ev['rung']} at t = {ev['t_s']:.2f} s: {ev['reason']}")
    if mon.get("max_latency_s") is not None:
        lines.append(f"link round-trip latency: last {mon['latency_s'] * 1e3:.1f} ms, "
                     f"max {mon['max_latency_s'] * 1e3:.1f} ms (vehicle time)")
    log = s.get("log") or {}
    if log.get("truncated"):
        lines.append(f"tlog TRUNCATED: {log['error']}; {log['records']} records written, "
                     f"{log['dropped']} dropped")
    if "estimates" in s:
        e = s["estimates"]
        lines.append("estimates: m_bar " + ", ".join(f"{x:.3f}" for x in e["m_bar_kg"]) + " kg; phi_x_bar "
                     + ", ".join(f"{x:.2f}" for x in e["phi_x_bar_m_s2"]) + " m/s^2")
    return "\n".join(lines)


def _error(text: str) -> int:
    print(f"sanm-companion fly: error: {text}", file=sys.stderr)
    return fl.EXIT_USAGE


def run(args: argparse.Namespace) -> int:
    """Load the mission, check the outputs, fly, print the summary. Returns the exit code."""
    try:
        path = resolve_config(args.mission, "scenarios")
        mission = load_mission(path)
        opts = options_from_args(args, mission, _settle_of(path))
        bounded_trajectory(mission.trajectory, mission.duration_s)   # refuses an unflyable one now
    except (ConfigError, ValueError) as exc:
        return _error(str(exc))
    try:
        if opts.summary_json:
            check_writable(opts.summary_json, "--summary-json")
    except OSError as exc:
        return _error(str(exc))
    daemon = FlyDaemon(mission, opts)
    previous = {}

    def on_signal(signum, frame):
        daemon.request_interrupt()

    try:
        daemon.open()
    except (LinkError, OSError, ValueError) as exc:
        daemon.close()
        return _error(exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc))
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)
    try:
        code = daemon.run()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        summary = daemon.summary()
        daemon.close()
    try:
        print(format_summary(summary), flush=True)
        if opts.log_path:
            print(f"tlog: {opts.log_path}", flush=True)
    except OSError:
        pass
    if opts.summary_json:
        try:
            Path(opts.summary_json).write_text(json.dumps(summary, indent=1))
        except OSError as exc:   # the flight is over: report, keep its exit code
            print(f"sanm-companion fly: warning: --summary-json {opts.summary_json} not written: "
                  f"{exc.strerror or exc}", file=sys.stderr)
    return code
