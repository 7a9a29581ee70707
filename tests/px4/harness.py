"""Flying real PX4 SITL with sim-bridge --px4 in tests (and bench/px4_sim.py).

* :func:`env_builds` / :func:`require_build`: the builds ``SANM_PX4_SITL`` names; a test
  asks for the version and lockstep it needs and is skipped, with the reason, without it.
* :class:`Px4Pair`: PX4 (through :class:`sim_bridge.px4.launcher.Px4Sitl`, a free
  instance) plus ``sim-bridge --px4`` as a subprocess on that instance's simulator port,
  with a truth log; both always stopped (SIGINT/SIGTERM, then SIGKILL).
* :class:`MissionClient`: a pymavlink client on PX4's offboard link (UDP 14540 + N, as a
  companion computer or MAVSDK would listen): arm, MAV_CMD_NAV_TAKEOFF, hold, MAV_CMD_NAV_LAND,
  wait for PX4 to disarm by itself. Every wait has a wall-clock timeout; "hold" is measured
  on PX4's clock (``time_boot_ms``), which in lockstep is the simulation clock.
* :func:`truth_table`, :func:`hold_metrics`: the truth log read back with the project's
  tlog reader, and the numbers the acceptance criteria are about.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from sanm_companion.app.sitl import stop_process  # noqa: E402

BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"
_BUILDS_CACHE: dict = {}


def env_builds():
    """(builds, reason): the PX4 builds ``SANM_PX4_SITL`` names, or [] and why not."""
    spec = os.environ.get("SANM_PX4_SITL", "").strip()
    if not spec:
        return [], "SANM_PX4_SITL is not set (a PX4 SITL build folder, tarball or folder of them)"
    if spec not in _BUILDS_CACHE:
        from sim_bridge.px4.launcher import Px4BuildError, find_px4_builds

        try:
            _BUILDS_CACHE[spec] = (find_px4_builds(spec), "")
        except Px4BuildError as exc:
            _BUILDS_CACHE[spec] = ([], f"SANM_PX4_SITL={spec}: {exc}")
    return _BUILDS_CACHE[spec]


def require_build(version: str, lockstep: bool):
    """The build of ``version`` (prefix) and ``lockstep`` from ``SANM_PX4_SITL``, or pytest.skip."""
    import pytest

    from sim_bridge.px4.launcher import select_build

    builds, why = env_builds()
    if not builds:
        pytest.skip(why)
    b = select_build(builds, version, lockstep)
    if b is None:
        have = "; ".join(x.describe() for x in builds)
        pytest.skip(f"no PX4 {version} {'lockstep' if lockstep else 'nolockstep'} build in SANM_PX4_SITL "
                    f"(have: {have})")
    return b


class Px4Pair:
    """PX4 SITL + ``sim-bridge --px4`` for one flight (a context manager).

    Args:
        tmp: folder for the run folder, truth log and bridge output.
        build: the PX4 build.
        scenario: scenario for the bridge.
        realtime: bridge ``--realtime`` (nolockstep builds).
        bridge_args: extra bridge arguments (default: zero sensor noise, unpaced lockstep).
        params: extra PX4 parameters.
    """

    def __init__(self, tmp: Path, build, scenario: str = "hover_nominal", realtime: bool = False,
                 bridge_args=None, params=None):
        from sim_bridge.px4.launcher import Px4Sitl

        self.tmp = Path(tmp)
        self.build = build
        self.scenario = scenario
        self.realtime = realtime
        self.bridge_args = ["--no-sensor-noise"] if bridge_args is None else list(bridge_args)
        self.truth_log = self.tmp / "truth.tlog"
        self.bridge_out = self.tmp / "bridge.log"
        self.sitl = Px4Sitl(build, run_dir=self.tmp / "px4", params=params, ulog=False)
        self.bridge: subprocess.Popen | None = None
        self.bridge_code: int | None = None
        self._out: BinaryIO | None = None     # the bridge's output file while it runs

    def start(self) -> Px4Pair:
        self.sitl.start()
        ports = self.sitl.ports
        assert ports is not None  # start() chose the instance
        cmd = [sys.executable, "-c", BRIDGE, "--px4", "--px4-port", str(ports.sim_tcp),
               "--scenario", self.scenario, "--truth-log", str(self.truth_log), "--truth-log-rate", "100",
               "--px4-connect-timeout", "60"]
        cmd += ["--realtime"] if self.realtime else ["--speed", "max"]
        cmd += self.bridge_args
        self._out = open(self.bridge_out, "wb")  # noqa: SIM115  the bridge's output; closed when it stops
        self.bridge = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True)
        return self

    def stop_bridge(self) -> int | None:
        """SIGINT the bridge (it writes its stats and closes the truth log); its exit code (None: never started)."""
        if self.bridge is not None and self.bridge_code is None:
            self.bridge_code = stop_process(self.bridge, signal.SIGINT, 10.0)
        return self.bridge_code

    def bridge_text(self) -> str:
        return self.bridge_out.read_text(errors="replace") if self.bridge_out.exists() else ""

    def close(self) -> None:
        try:
            if self.bridge is not None:
                self.stop_bridge()
        finally:
            self.sitl.stop()
            if self._out is not None:
                self._out.close()
                self._out = None

    def __enter__(self) -> Px4Pair:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class FlightRecord:
    """What the client saw. Times are PX4's clock, s (``time_boot_ms`` / 1000)."""

    lpos: list = field(default_factory=list)        # (t_s, x, y, z, vx, vy, vz)
    modes: list = field(default_factory=list)       # (t_s, armed, main, sub)
    texts: list = field(default_factory=list)       # (t_s, text)
    origin: tuple | None = None                     # GPS_GLOBAL_ORIGIN (lat_deg, lon_deg, alt_m)
    t_armed: float | None = None
    t_takeoff_cmd: float | None = None
    t_hold_start: float | None = None
    t_hold_end: float | None = None
    t_disarmed: float | None = None
    takeoff_alt_m: float | None = None              # MIS_TAKEOFF_ALT read back
    acks: list = field(default_factory=list)        # (command, result)
    servo: list = field(default_factory=list)       # (t_s, output 1..4 as PWM us) from SERVO_OUTPUT_RAW
    wall_s: float = 0.0
    wall_hold: tuple | None = None                  # (wall s at the hold's start, at its end), time.monotonic

    def lpos_array(self) -> np.ndarray:
        return np.array(self.lpos, dtype=float).reshape(-1, 7)

    def hold_output(self) -> float | None:
        """Mean motor output during the hold, as HIL_ACTUATOR_CONTROLS carries it: (PWM - 1000) / 1000."""
        a = np.array(self.servo, dtype=float).reshape(-1, 5)
        sel = (a[:, 0] >= self.t_hold_start) & (a[:, 0] <= self.t_hold_end)
        if not sel.any():
            return None
        return float(np.mean((a[sel, 1:] - 1000.0) / 1000.0))


class MissionClient:
    """pymavlink on PX4's offboard link: arm, take off, hold, land (see module docstring)."""

    def __init__(self, ports, timeout_s: float = 120.0):
        from pymavlink import mavutil

        self.ports = ports
        self.sysid = ports.sysid
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ports.offboard_remote}", source_system=245,
                                            source_component=190, dialect="common")
        self.timeout_s = timeout_s
        self.rec = FlightRecord()
        self.armed = False
        self.mode = (0, 0)
        self.t_px4 = 0.0
        self._next_hb = 0.0
        self._t0 = time.monotonic()
        self.on_hold_start: Callable[[], object] | None = None   # optional callables (bench: CPU counters)
        self.on_hold_end: Callable[[], object] | None = None

    def close(self) -> None:
        self.m.close()

    # ------------------------------------------------------------------ plumbing
    def _pump(self, wait_s: float = 0.02) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self.m.mav.heartbeat_send(6, 8, 0, 0, 4)       # GCS, invalid autopilot, active
            self._next_hb = now + 0.2
        end = time.monotonic() + wait_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if msg is None:
                return
            self._on(msg)
            if time.monotonic() >= end:
                return

    def _on(self, msg) -> None:
        if msg.get_srcSystem() != self.sysid:
            return
        t = msg.get_type()
        if hasattr(msg, "time_boot_ms"):
            self.t_px4 = max(self.t_px4, msg.time_boot_ms * 1e-3)
        if t == "LOCAL_POSITION_NED":
            self.rec.lpos.append((msg.time_boot_ms * 1e-3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        elif t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & 128)
            mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            if armed != self.armed or mode != self.mode:
                self.rec.modes.append((self.t_px4, armed, mode[0], mode[1]))
            if self.armed and not armed and self.rec.t_disarmed is None and self.rec.t_armed is not None:
                self.rec.t_disarmed = self.t_px4
            self.armed, self.mode = armed, mode
        elif t == "STATUSTEXT":
            self.rec.texts.append((self.t_px4, msg.text))
        elif t == "GPS_GLOBAL_ORIGIN":
            self.rec.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif t == "COMMAND_ACK":
            self.rec.acks.append((int(msg.command), int(msg.result)))
        elif t == "SERVO_OUTPUT_RAW" and msg.port == 0:
            self.rec.servo.append((msg.time_usec * 1e-6, msg.servo1_raw, msg.servo2_raw, msg.servo3_raw,
                                   msg.servo4_raw))
        elif t == "PARAM_VALUE" and str(msg.param_id).rstrip("\x00") == "MIS_TAKEOFF_ALT":
            self.rec.takeoff_alt_m = float(msg.param_value)

    def _until(self, cond, what: str, timeout_s: float | None = None) -> None:
        end = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting for {what}; PX4 said: "
                                     + " | ".join(t for _, t in self.rec.texts[-6:]))
            self._pump()

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [math.nan] * (7 - len(params))
        self.m.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def request_message(self, msg_id: int) -> None:
        self.command(512, float(msg_id), 0, 0, 0, 0, 0, 0)

    def ack_of(self, cmd: int) -> int | None:
        for c, r in reversed(self.rec.acks):
            if c == cmd:
                return r
        return None

    # ------------------------------------------------------------------ the flight
    def fly_takeoff_hold_land(self, hold_s: float = 10.0, settled_m: float = 0.1) -> FlightRecord:
        """Arm, take off (MIS_TAKEOFF_ALT), hold ``hold_s`` of PX4 time in LOITER, land, wait for disarm.

        The hold starts once PX4 reports AUTO.LOITER after the take-off *and* its own local
        position is within ``settled_m`` of the take-off altitude (relative to where it
        armed) with a vertical speed under ``settled_m`` per second: PX4 v1.13 declares the
        take-off done about a metre short and finishes the climb in LOITER. Only what PX4
        reports is used for this, never the truth.
        """
        t0 = time.monotonic()
        rec = self.rec
        self._until(lambda: self.mode != (0, 0) and len(rec.lpos) > 0, "PX4 heartbeat and local position")
        self.m.mav.param_request_read_send(self.sysid, 1, b"MIS_TAKEOFF_ALT", -1)
        self.request_message(49)       # GPS_GLOBAL_ORIGIN
        self.command(511, 36.0, 50000.0)   # SERVO_OUTPUT_RAW at 20 Hz (PX4's motor outputs, PWM us)
        end = time.monotonic() + 60.0
        while not self.armed:          # PX4 may still refuse arming while its estimator settles
            if time.monotonic() > end:
                raise AssertionError("PX4 did not arm; it said: " + " | ".join(t for _, t in rec.texts[-6:]))
            rec.acks.clear()
            self.command(400, 1.0, 0.0)
            self._until(lambda: self.ack_of(400) is not None, "the ARM ack", 10.0)
            if self.ack_of(400) == 0:
                self._until(lambda: self.armed, "the armed heartbeat", 10.0)
            else:
                self._pump(1.0)
        rec.t_armed = self.t_px4
        z_arm = rec.lpos[-1][3]
        self._until(lambda: rec.takeoff_alt_m is not None, "MIS_TAKEOFF_ALT", 10.0)
        self.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)    # NAV_TAKEOFF: MIS_TAKEOFF_ALT
        rec.t_takeoff_cmd = self.t_px4
        self._until(lambda: self.ack_of(22) is not None, "the TAKEOFF ack", 10.0)
        assert self.ack_of(22) == 0, f"NAV_TAKEOFF refused ({self.ack_of(22)}): {rec.texts[-3:]}"
        self._until(lambda: self.mode == (4, 2), "AUTO.TAKEOFF", 30.0)
        self._until(lambda: self.mode == (4, 3), "AUTO.LOITER after the take-off", 60.0)
        z_goal = z_arm - rec.takeoff_alt_m
        self._until(lambda: abs(rec.lpos[-1][3] - z_goal) < settled_m and abs(rec.lpos[-1][6]) < settled_m,
                    "PX4 settled at the take-off altitude", 60.0)
        rec.t_hold_start = self.t_px4
        w0 = time.monotonic()
        if self.on_hold_start is not None:
            self.on_hold_start()
        self._until(lambda: self.t_px4 >= rec.t_hold_start + hold_s, f"{hold_s:g} s of hold", 120.0)
        rec.t_hold_end = self.t_px4
        rec.wall_hold = (w0, time.monotonic())
        if self.on_hold_end is not None:
            self.on_hold_end()
        assert self.mode == (4, 3) and self.armed, f"left LOITER during the hold: {rec.modes[-3:]}"
        self._until(lambda: rec.origin is not None or self.t_px4 > rec.t_hold_end + 0.5, "GPS_GLOBAL_ORIGIN", 20.0)
        rec.acks.clear()
        self.command(21, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)    # NAV_LAND here
        self._until(lambda: self.ack_of(21) is not None, "the LAND ack", 10.0)
        assert self.ack_of(21) == 0, f"NAV_LAND refused ({self.ack_of(21)})"
        self._until(lambda: rec.t_disarmed is not None, "PX4 disarming by itself after landing", 120.0)
        rec.wall_s = time.monotonic() - t0
        return rec


# ---------------------------------------------------------------------------- analysis
def truth_table(path: Path):
    """The truth log as arrays: t_s (n,), x_ned_m (n, 3), v_ned_m_s (n, 3), wind_ned_m_s (n, 3)."""
    from sanm_companion.logs.reader import read_tlog

    tab = read_tlog(path).table("DEBUG_FLOAT_ARRAY.TRUTH")
    return (np.asarray(tab["t_s"], float), np.asarray([list(v) for v in tab["x_ned_m"]], float),
            np.asarray([list(v) for v in tab["v_ned_m_s"]], float),
            np.asarray([list(v) for v in tab["wind_ned_m_s"]], float))


def origin_ned(origin, home=None) -> np.ndarray:
    """PX4's local-frame origin (GPS_GLOBAL_ORIGIN, deg/deg/m AMSL) in the simulator's NED, m."""
    from sim_bridge.link.codec import GeoOrigin, geodetic_to_ned

    return geodetic_to_ned(origin[0], origin[1], origin[2], home or GeoOrigin())


def interp_truth(t_truth, x_truth, t) -> np.ndarray:
    """Truth position at times ``t`` (linear interpolation per axis), (len(t), 3)."""
    return np.stack([np.interp(t, t_truth, x_truth[:, k]) for k in range(3)], axis=1)


def clock_offset(rec: FlightRecord, t_truth, x_truth, search_s: float = 2.0) -> float:
    """Offset ``d`` (s) with truth time = PX4 time + d, from the take-off climb.

    First guess: the times at which each side's z first rises 0.3 m above its value at
    arming; then least squares over a 1 ms grid within ``search_s`` of it, of PX4's local z
    against the true z during the climb (a constant origin offset between them is fitted
    too). Used for nolockstep PX4, whose clock is not the simulation's; in lockstep it
    comes out as PX4's estimation lag (a few tens of ms).
    """
    assert rec.t_armed is not None and rec.t_takeoff_cmd is not None and rec.t_hold_start is not None, \
        "a record of a whole flight (MissionClient.fly_takeoff_hold_land)"
    a = rec.lpos_array()
    arm_p = int(np.searchsorted(a[:, 0], rec.t_armed))
    z0p = a[min(arm_p, len(a) - 1), 3]
    ip = int(np.argmax(a[arm_p:, 3] < z0p - 0.3)) + arm_p
    # the truth's lift-off: the first time after its start that z rises 0.3 m above the ground rest
    z0t = x_truth[0, 2]
    it = int(np.argmax(x_truth[:, 2] < z0t - 0.3))
    guess = float(t_truth[it] - a[ip, 0])
    sel = (a[:, 0] >= rec.t_takeoff_cmd - 1.0) & (a[:, 0] <= rec.t_hold_start + 2.0)
    tp, zp = a[sel, 0], a[sel, 3]
    best = (math.inf, guess)
    for step, half in ((0.01, search_s), (0.001, 0.012)):
        for d in np.arange(best[1] - half, best[1] + half, step):
            r = np.interp(tp + d, t_truth, x_truth[:, 2]) - zp
            err = float(np.mean((r - r.mean()) ** 2))
            if err < best[0]:
                best = (err, float(d))
    return best[1]


@dataclass
class HoldMetrics:
    """Numbers of one hold (m): worst and RMS deviation of the truth from the take-off point
    (horizontal) and the take-off altitude (vertical), and PX4's estimate against the truth."""

    max_h_dev_m: float
    max_v_dev_m: float
    rms_h_dev_m: float
    rms_v_dev_m: float
    max_est_err_m: float
    rms_est_err_m: float
    n_truth: int
    n_est: int
    takeoff_point_ned_m: tuple
    target_down_m: float

    def line(self) -> str:
        return (f"hold: truth vs take-off point max {self.max_h_dev_m:.3f} m horizontal, {self.max_v_dev_m:.3f} m "
                f"vertical (RMS {self.rms_h_dev_m:.3f}, {self.rms_v_dev_m:.3f}); PX4 LOCAL_POSITION_NED vs truth "
                f"max {self.max_est_err_m:.3f} m, RMS {self.rms_est_err_m:.3f} m ({self.n_truth} truth, "
                f"{self.n_est} estimates)")


def hold_metrics(rec: FlightRecord, truth, offset_s: float = 0.0) -> HoldMetrics:
    """The hold's numbers from the flight record and the truth log (``offset_s``: see :func:`clock_offset`)."""
    assert rec.t_armed is not None and rec.t_hold_start is not None and rec.t_hold_end is not None, \
        "a record of a whole flight (MissionClient.fly_takeoff_hold_land)"
    t_tr, x_tr = truth[0], truth[1]
    ta = rec.t_armed + offset_s
    i0 = int(np.searchsorted(t_tr, ta))
    takeoff = x_tr[max(0, i0 - 1)]
    target_down = float(takeoff[2] - rec.takeoff_alt_m)
    h0, h1 = rec.t_hold_start + offset_s, rec.t_hold_end + offset_s
    sel = (t_tr >= h0) & (t_tr <= h1)
    xs = x_tr[sel]
    dh = np.hypot(xs[:, 0] - takeoff[0], xs[:, 1] - takeoff[1])
    dv = np.abs(xs[:, 2] - target_down)
    a = rec.lpos_array()
    se = (a[:, 0] + offset_s >= h0) & (a[:, 0] + offset_s <= h1)
    est = a[se, 1:4] + origin_ned(rec.origin)
    tru = interp_truth(t_tr, x_tr, a[se, 0] + offset_s)
    err = np.linalg.norm(est - tru, axis=1)
    return HoldMetrics(float(dh.max()), float(dv.max()), float(np.sqrt(np.mean(dh ** 2))),
                       float(np.sqrt(np.mean(dv ** 2))), float(err.max()), float(np.sqrt(np.mean(err ** 2))),
                       int(sel.sum()), int(se.sum()), tuple(float(c) for c in takeoff), target_down)
