"""SANM flying real ArduCopter 4.5.7 SITL: ``sanm-companion sitl --ardupilot`` (``$SANM_ARDUPILOT_SITL``).

The JSBSim quad is ArduCopter's physics (``sim-bridge --ardupilot``), ArduCopter runs its own
EKF3, attitude and rate loops, and the daemon flies the figure8_wind mission (take-off, the
figure-8 in 8.5 m/s wind, landing, disarm) through SET_ATTITUDE_TARGET with GUID_OPTIONS bit 3
(thrust = throttle) set by itself before arming. ArduPilot's simulated barometer without noise
(``NO_SENSOR_NOISE``, as the PX4 tests use ``--no-sensor-noise``), so the truth-scored numbers
measure the control. Each test is skipped, with the reason, without a build.

* ``--output attitude`` and ``--output rates``: exit 0, the trajectory's RMSE against the truth
  within a bound (``RMSE_BOUND_M``, below), no internal error in ArduPilot's own log;
* the daemon killed mid-trajectory: what ArduPilot does about it (GUID_TIMEOUT), from its own
  HEARTBEATs, ATTITUDE_TARGET and positions;
* bad input: a wrong build path, the JSON port in use, ArduPilot not answering: one-line errors,
  no hang, every process stopped.

The three flights are ``realtime`` (tests/conftest.py: run with ``SANM_REALTIME_TESTS=1``):
ArduPilot runs in lockstep with its physics but not with the daemon, so on a loaded machine the
daemon's share of each simulated second, and with it the flight, depends on the wall clock.
ArduCopter flying its own controllers on the JSBSim quad (test_arducopter_flight.py) has no
daemon in the loop and always runs.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.ardupilot.harness import require_build
from tests.process_output import read_stderr_until

pytestmark = pytest.mark.integration

RMSE_BOUND_M = {"attitude": 0.06, "rates": 0.07}
"""Trajectory RMSE against the truth, m. Measured (bench/ardupilot_table.py, docs/ardupilot.md):
SANM 0.049-0.052 m in attitude (three runs) and 0.052 m in rates; the geometric baseline 0.060 and
0.096 m. Of SANM's error about 0.04 m is ArduPilot's own position estimate against the truth (its
EKF3 in the figure-8; SANM tracks that estimate to 0.022 m), common to all controllers. The bounds
leave 10-20 mm for run-to-run spread (the daemon runs in real time against ArduPilot, which does not
wait for it), stay at or below geometric's figure, and every broken set-up tried on the way gave far
more: the air-density ratio left out 0.13 m, Omega_c as the rate feed-forward 0.095 m, ArduPilot's
velocity bias uncorrected 0.097 m, ArduCopter's default gains a loss of control."""


def _fly(tmp_path, output, **kw) -> tuple[dict, list[str]]:
    from sanm_companion.app.sitl_ardupilot import NO_SENSOR_NOISE, launch_ardupilot

    b = require_build()
    lines: list[str] = []
    r = launch_ardupilot(str(b.source), "figure8_wind", tmp_path, output=output, params=NO_SENSOR_NOISE,
                         timeout_s=300.0, echo=lines.append, **kw)
    return r, lines


def _bin_messages(path, types):
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path))
    out = []
    while True:
        m = r.recv_match(type=types)
        if m is None:
            return out
        out.append(m)


def _check_flight(r, lines, output):
    s = r["summary"]
    assert r["daemon_code"] == 0, (s or {}).get("exit_reason", lines)
    assert s["exit_reason"].endswith("mission complete") and s["monitor"]["events"] == []
    assert s["autopilot"] == "ArduPilot" and s["output"] == output
    assert int(s["autopilot_params"]["GUID_OPTIONS"]) & 8                 # thrust = throttle, verified
    assert s["states"]["messages"] == "LOCAL_POSITION_NED + ATTITUDE_QUATERNION" and s["state_rate_hz"] >= 100
    th = s["thrust"]
    assert 0.85 < th["air_density_ratio"] < 0.95 and th["angle_boost"]   # 488 m, SITL's 30 degC barometer
    tp = r["truth_phases"]["trajectory"]
    assert tp["n_samples"] > 0.9 * s["phases"]["trajectory"]["n_samples"]
    assert tp["rmse_pos_m"] < RMSE_BOUND_M[output], tp
    assert abs(r["truth_origin_offset_ned_m"][2]) < 0.2                   # ArduPilot's origin: CG on its gear
    # ArduPilot's own log: the GUIDED flight, no internal error, GUID_OPTIONS as the daemon set it
    assert r["bin_log"] and os.path.getsize(r["bin_log"]) > 100_000
    texts = [m.Message for m in _bin_messages(r["bin_log"], ["MSG"])]
    assert not [t for t in texts if "Internal Error" in t], texts
    guid = [m.Value for m in _bin_messages(r["bin_log"], ["PARM"]) if m.Name == "GUID_OPTIONS"]
    assert guid and int(guid[-1]) == 8
    assert r["ardupilot_code"] is not None and r["bridge_code"] == 0      # everything stopped
    return tp


@pytest.mark.realtime
def test_figure8_wind_through_arducopter_attitude(tmp_path):
    r, lines = _fly(tmp_path, "attitude")
    tp = _check_flight(r, lines, "attitude")
    print(f"attitude: trajectory RMSE against truth {tp['rmse_pos_m']:.4f} m (max {tp['max_pos_err_m']:.3f} m)")


@pytest.mark.realtime
def test_figure8_wind_through_arducopter_rates(tmp_path):
    r, lines = _fly(tmp_path, "rates")
    tp = _check_flight(r, lines, "rates")
    print(f"rates: trajectory RMSE against truth {tp['rmse_pos_m']:.4f} m (max {tp['max_pos_err_m']:.3f} m)")


# ---------------------------------------------------------------------- GUID_TIMEOUT
@pytest.mark.realtime
def test_arducopter_guid_timeout_when_the_daemon_dies(tmp_path):
    """The daemon killed 1 s into its take-off phase (hovering at the trajectory's start in the
    wind). ArduCopter has no failsafe of its own for a silent companion (FS_GCS_ENABLE 0): it
    stays in GUIDED and armed, keeps the last attitude target and throttle for GUID_TIMEOUT (3 s of
    its clock), then levels, stops climbing or sinking with its own altitude controller and holds
    nothing horizontally: in the 8.5 m/s wind it drifts downwind. All asserted from ArduPilot's own
    messages on SERIAL0.

    Flown with ``--rate-ff none`` (the ArduPilot profile's default, given here explicitly):
    ArduCopter integrates the last body-rate feed-forward into its target for the whole
    GUID_TIMEOUT (ModeGuided's angle control passes the rates to input_quaternion on every
    loop). With ``--rate-ff setpoint`` a death 1 s into the figure-8 (last roll rate -16.6 deg/s) rolled the target
    from -15 to -65 degrees in those 3 s; the vehicle, at 2 m, hit the ground and ArduPilot's crash
    check disarmed it (docs/ardupilot.md). Without a feed-forward the held target is exactly the
    last quaternion sent, which this test checks, and the wind-hover attitude keeps it flying."""
    from pymavlink import mavutil

    from sanm_companion.app.sitl_ardupilot import NO_SENSOR_NOISE, ArduPilotFlight
    from tests.integration.harness import read_tlog

    b = require_build()
    flight = ArduPilotFlight(str(b.source), "figure8_wind", tmp_path, output="attitude", params=NO_SENSOR_NOISE,
                             fly_args=["--rate-ff", "none"], echo=lambda s: None, daemon_stderr=subprocess.PIPE)
    hbs, targets, pos = [], [], []
    t_ap = -math.inf

    def collect(m, until):   # ArduPilot's messages on SERIAL0 until until() or 60 s of wall time
        nonlocal t_ap
        t_end = time.monotonic() + 60.0
        while time.monotonic() < t_end and not until():
            msg = m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if hasattr(msg, "time_boot_ms"):
                t_ap = msg.time_boot_ms * 1e-3
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
                hbs.append((t_ap, int(msg.custom_mode), bool(msg.base_mode & 128)))
            elif kind == "ATTITUDE_TARGET":
                targets.append((t_ap, list(msg.q)))
            elif kind == "LOCAL_POSITION_NED":
                pos.append((t_ap, msg.x, msg.y, msg.z))

    with flight:
        read_stderr_until(flight.daemon, "phase: takeoff", 240.0)
        # ArduPilot's streams are requested (and read) while the daemon still flies, so the 3 s
        # after its death are seen however long the kill and the tlog read take on a busy machine
        m = mavutil.mavlink_connection(flight.sitl.mavlink_url, source_system=255, source_component=190,
                                       autoreconnect=False)
        try:
            for msg_id in (83, 32):        # ATTITUDE_TARGET, LOCAL_POSITION_NED at 50 Hz of its clock
                m.mav.command_long_send(1, 1, 511, 0, msg_id, 20000, 0, 0, 0, 0, 0)
            t_kill = time.monotonic() + 1.0
            collect(m, lambda: time.monotonic() >= t_kill)
            flight.daemon.send_signal(signal.SIGKILL)
            t_killed = t_ap                # ArduPilot's clock at the kill (its last message read)
            timeout_s = 3.0                # GUID_TIMEOUT, ArduCopter's default (the daemon reads it)
            collect(m, lambda: t_ap >= t_killed + timeout_s + 7.0)   # reading on, so nothing is dropped
            flight.daemon.wait(timeout=10)
        finally:
            m.close()
        # the daemon's last setpoint, on ArduPilot's clock (SET_ATTITUDE_TARGET time_boot_ms)
        last = [x for x in read_tlog(flight.tlog) if x.get_type() == "SET_ATTITUDE_TARGET"][-1]
        t_last, q_last = last.time_boot_ms * 1e-3, np.array(last.q)
    assert (last.body_roll_rate, last.body_pitch_rate, last.body_yaw_rate) == (0.0, 0.0, 0.0)   # --rate-ff none
    assert targets and pos and hbs, (len(targets), len(pos), len(hbs))
    # still GUIDED and armed to the end: ArduPilot did not notice the companion's death by itself
    other = [(t, mode, armed) for t, mode, armed in hbs if t > t_last and not (mode == 4 and armed)]
    assert not other, (t_last, other)
    # the last target is held until GUID_TIMEOUT, then levelled
    def tilt_deg(q):
        w, x, y, z = q
        return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))))

    def off_deg(q):   # angle to the last quaternion sent, degrees (q and -q: the same rotation)
        return math.degrees(2.0 * math.acos(min(1.0, abs(float(np.dot(q, q_last))))))
    # ArduCopter's input shaping converges on a new target within about 0.5 s (time constant ~0.1 s)
    held = [(t, off_deg(q)) for t, q in targets if t_last + 0.5 < t < t_last + timeout_s - 0.05]
    assert len(held) > 50, "too few attitude targets seen while the last one is held"   # 50 Hz, 2.45 s
    assert max(d for t, d in held) < 1.0, max(held, key=lambda x: x[1])
    leave = [t for t, q in targets if t > t_last + 0.5 and off_deg(q) >= 1.0]
    assert leave, "ArduPilot never left the last attitude target"
    t_leave = leave[0]
    level = [t for t, q in targets if t > t_leave and tilt_deg(q) < 0.5]
    assert level, "ArduPilot never levelled its attitude target"
    t_level = level[0]
    print(f"last setpoint at t = {t_last:.3f} s (ArduPilot's clock); target left at {t_leave:.3f} s "
          f"({t_leave - t_last:.3f} s later; GUID_TIMEOUT {timeout_s:g} s), level at {t_level:.3f} s")
    assert timeout_s - 0.05 <= t_leave - t_last <= timeout_s + 0.25
    assert t_level - t_leave < 1.0
    assert all(tilt_deg(q) < 0.5 for t, q in targets if t >= t_level + 0.1)
    # then ArduPilot's own altitude controller, climb rate 0 from wherever it is (ModeGuided sets
    # climb_rate_cms 0 and re-initialises its z controller: it stops, it does not return to an
    # altitude; the held throttle may have been climbing), and nothing held horizontally (wind drift)
    p = np.array([r for r in pos if r[0] >= t_level])
    assert p[-1, 0] - p[0, 0] > 5.0
    tail = p[p[:, 0] >= p[-1, 0] - 2.0]
    assert np.ptp(tail[:, 3]) < 0.3, np.ptp(tail[:, 3])          # altitude held for the last 2 s
    drift = np.hypot(p[-1, 1] - p[0, 1], p[-1, 2] - p[0, 2])
    print(f"after the timeout: altitude {-(tail[-1, 3] - p[0, 3]):+.2f} m from the level point, then held within "
          f"{np.ptp(tail[:, 3]):.3f} m for 2 s; drifted {drift:.2f} m in {p[-1, 0] - p[0, 0]:.1f} s")
    assert drift > 1.0


# ---------------------------------------------------------------------- bad input
def _sitl_cli(tmp_path, *args, timeout_s=120.0):
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", "import sys; from sanm_companion.cli import main; sys.exit(main())",
                        "sitl", "--out", str(tmp_path / "out"), *args], capture_output=True, text=True,
                       timeout=timeout_s)
    return p, time.monotonic() - t0


def test_wrong_build_path_is_one_line_and_starts_nothing(tmp_path):
    p, wall = _sitl_cli(tmp_path, "--ardupilot", str(tmp_path / "no-such-arducopter"))
    assert p.returncode == 2 and wall < 30
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert err == [f"sanm-companion sitl: error: ArduPilot build {tmp_path / 'no-such-arducopter'}: no such file "
                   "or folder"], p.stderr
    assert not (tmp_path / "out").exists()
    fake = tmp_path / "arducopter"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    p, _ = _sitl_cli(tmp_path, "--ardupilot", str(fake))
    assert p.returncode == 2 and "not an executable (ELF) file" in p.stderr and len(p.stderr.splitlines()) == 1
    p, _ = _sitl_cli(tmp_path, "--ardupilot", str(fake), "--output", "motors")
    assert p.returncode == 2 and "SET_ATTITUDE_TARGET only" in p.stderr


def test_json_port_in_use_is_one_line_and_starts_nothing(tmp_path):
    from sim_bridge.ardupilot.launcher import instance_ports, ports_free

    b = require_build()
    n = next(i for i in range(40, 99) if ports_free(i))
    json_port = instance_ports(n)["json"][1]
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", json_port))
    try:
        p, wall = _sitl_cli(tmp_path, "--ardupilot", str(b.source), "--ap-instance", str(n))
    finally:
        squatter.close()
    err = [ln for ln in p.stderr.splitlines() if "error" in ln]
    assert p.returncode == 2 and wall < 60, p.stderr
    assert len(err) == 1 and f"instance {n}" in err[0] and f"udp {json_port}" in err[0], p.stderr
    assert not list((tmp_path / "out").glob("*-run/logs/*.BIN"))


def test_arducopter_not_answering_is_one_line_no_hang_everything_stopped(tmp_path) -> None:
    """SITL started but its physics is not on its JSON port (sim-bridge told another one), so
    ArduPilot never opens its MAVLink ports: the ready wait gives up after --ap-ready-timeout-s
    with one line naming the port, and SITL and the bridge are stopped."""
    from sanm_companion.app.sitl import free_udp_port
    from sanm_companion.app.sitl_ardupilot import launch_ardupilot

    b = require_build()
    lines: list[str] = []
    t0 = time.monotonic()
    r = launch_ardupilot(str(b.source), "hover_nominal", tmp_path, bridge_args=["--ardupilot-port",
                                                                                str(free_udp_port())],
                         ready_timeout_s=8.0, echo=lines.append)
    wall = time.monotonic() - t0
    assert r["ardupilot_error"] and r["daemon_code"] is None and wall < 60, (r, lines)
    assert "is the physics answering on udp 127.0.0.1:" in r["ardupilot_error"]
    assert "\n" not in r["ardupilot_error"]
    for _name, pid in r["pids"].items():         # reaped: the launcher waited for each
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert r["ardupilot_code"] is not None and r["bridge_code"] is not None
