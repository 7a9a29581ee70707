"""SANM flying real PX4 SITL: ``sanm-companion sitl --px4`` in each output mode and PX4 version.

Run when ``SANM_PX4_SITL`` names the builds (``.ci/run`` sets it from ../shared/px4); each
test is skipped, with the reason, without the build it needs. Zero sensor noise (the
bridge's ``--no-sensor-noise``: PX4's estimate is then the truth up to its filters), so the
truth-scored numbers measure the control. Every flight is the figure8_wind mission (take-off,
the figure-8 in 8.5 m/s wind, landing, disarm) and must end with exit 0; the position
errors are scored against the simulator's truth.

* v1.13.3 lockstep, ``--output rates``;
* v1.13.3 nolockstep, ``--output controls --realtime`` (SANM's own allocation, PX4's mixer
  inverted: all twelve slices in the loop);
* v1.15.4 lockstep, ``--output rates``;
* PX4's own failsafe: the daemon killed mid-trajectory, PX4 leaves OFFBOARD within
  COM_OF_LOSS_T + 1 s, lands and disarms by itself;
* the wrong pairings refused before anything starts.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from tests.process_output import read_stderr_until
from tests.px4.harness import require_build

pytestmark = pytest.mark.integration

NO_NOISE = ["--no-sensor-noise"]


def _fly(tmp_path, version, lockstep, output, **kw) -> tuple[dict, list[str]]:
    from sanm_companion.app.sitl_px4 import launch_px4

    b = require_build(version, lockstep)
    lines: list[str] = []
    r = launch_px4(str(b.source), "figure8_wind", tmp_path, output=output, realtime=not lockstep,
                   version=version, bridge_args=NO_NOISE, timeout_s=420.0, echo=lines.append, **kw)
    return r, lines


def _check(r, lines, rmse_max_m):
    assert r["daemon_code"] == 0, (r["summary"] or {}).get("exit_reason", lines)
    s = r["summary"]
    assert s["exit_reason"].endswith("mission complete") and s["monitor"]["events"] == []
    tp = r["truth_phases"]["trajectory"]
    assert tp["n_samples"] > 0.9 * s["phases"]["trajectory"]["n_samples"]
    assert tp["rmse_pos_m"] < rmse_max_m, tp
    assert r["ulog"] and os.path.getsize(r["ulog"]) > 100_000
    off = r["truth_origin_offset_ned_m"]
    assert max(abs(off[0]), abs(off[1])) < 0.2, off     # PX4's origin: above the vehicle's start
    # The frames against a second source: the state every step used (SANM arrays: x_d + e_x,
    # decoded from ODOMETRY) is PX4's own logged vehicle_local_position at that stamp. The
    # height of PX4's origin is EKF2's: normally the CG on its gear (offset -0.10 m), once
    # 1.17 m above it on a loaded 2-core CI machine, the flight unharmed.
    gap = _state_vs_ulog_m(r["tlog"], r["ulog"])
    assert gap < 0.01, (gap, off)
    return tp


def _state_vs_ulog_m(tlog, ulog) -> float:
    """Largest distance, m, between the daemon's state at its steps and PX4's logged local
    position interpolated at the same PX4 time."""
    import numpy as np

    from sanm_companion.logs.reader import read_tlog
    from sanm_companion.logs.ulog import read_ulog

    s = read_tlog(str(tlog)).table("DEBUG_FLOAT_ARRAY.SANM")
    t_s = np.asarray(s["t_s"], dtype=float)
    x_est = np.asarray(s["x_d_ned_m"], dtype=float) + np.asarray(s["e_x_m"], dtype=float)
    lp = read_ulog(ulog).raw("vehicle_local_position")
    assert lp is not None, "PX4 logged no vehicle_local_position"
    t_lp = lp["timestamp"] * 1e-6
    inside = (t_s >= t_lp[0]) & (t_s <= t_lp[-1])
    assert inside.sum() > 0.9 * len(t_s)
    x_px4 = np.column_stack([np.interp(t_s[inside], t_lp, lp[c]) for c in "xyz"])
    return float(np.max(np.linalg.norm(x_est[inside] - x_px4, axis=1)))


def test_rates_through_px4_v113_lockstep(tmp_path):
    r, lines = _fly(tmp_path, "1.13", True, "rates")
    _check(r, lines, 0.05)
    assert r["summary"]["output"] == "rates" and r["summary"]["state_rate_hz"] >= 30


@pytest.mark.realtime
def test_controls_through_px4_v113_nolockstep_realtime(tmp_path):
    r, lines = _fly(tmp_path, "1.13", False, "controls")
    _check(r, lines, 0.08)                                   # the 8 cm
    assert r["summary"]["output"] == "controls"


def test_rates_through_px4_v115_lockstep(tmp_path):
    r, lines = _fly(tmp_path, "1.15", True, "rates")
    _check(r, lines, 0.05)


def test_px4_fails_safe_when_the_daemon_dies(tmp_path):
    """COM_OF_LOSS_T (0.5 s x the speed factor) after the last setpoint PX4 leaves OFFBOARD
    (COM_OBL_ACT: land), lands and disarms; all on PX4's clock."""
    from pymavlink import mavutil

    from sanm_companion.app.sitl_px4 import Px4Flight

    b = require_build("1.13", True)
    flight = Px4Flight(str(b.source), "figure8_wind", tmp_path, output="rates", bridge_args=NO_NOISE,
                       echo=lambda s: None, daemon_stderr=subprocess.PIPE)
    with flight:
        read_stderr_until(flight.daemon, "phase: trajectory", 240.0)
        time.sleep(1.0)
        flight.daemon.send_signal(signal.SIGKILL)
        flight.daemon.wait(timeout=10)
        loss_t = flight.sitl.params["COM_OF_LOSS_T"]
        # the daemon's port is free again: listen there, as the companion did
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{flight.sitl.ports.offboard_remote}", dialect="common")
        try:
            t_px4, left_offboard_t, disarmed_t, mode_after = None, None, None, None
            t_end = time.monotonic() + 180.0
            while time.monotonic() < t_end and disarmed_t is None:
                msg = m.recv_match(blocking=True, timeout=1.0)
                if msg is None:
                    continue
                if hasattr(msg, "time_boot_ms"):
                    t_px4 = msg.time_boot_ms * 1e-3
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 and t_px4 is not None:
                    main = (msg.custom_mode >> 16) & 0xFF
                    armed = bool(msg.base_mode & 128)
                    if left_offboard_t is None and main != 6:
                        left_offboard_t, mode_after = t_px4, (main, (msg.custom_mode >> 24) & 0xFF)
                    if left_offboard_t is not None and not armed:
                        disarmed_t = t_px4
        finally:
            m.close()
    # the daemon's last setpoint, on PX4's clock (SET_ATTITUDE_TARGET time_boot_ms)
    from tests.integration.harness import read_tlog

    sent = [x.time_boot_ms * 1e-3 for x in read_tlog(flight.tlog) if x.get_type() == "SET_ATTITUDE_TARGET"]
    assert left_offboard_t is not None, "PX4 never left OFFBOARD"
    assert left_offboard_t - sent[-1] <= loss_t + 1.0, (left_offboard_t, sent[-1], loss_t)
    assert mode_after == (4, 6), mode_after                   # AUTO.LAND (COM_OBL_ACT default)
    assert disarmed_t is not None, "PX4 did not disarm after landing"
    from sanm_companion.logs.reader import read_tlog as read_si

    z = read_si(flight.truth).table("DEBUG_FLOAT_ARRAY.TRUTH")["x_ned_m"][:, 2]
    assert z[-1] > -0.2                                       # on the ground (CG at gear height)


@pytest.mark.parametrize("version,lockstep,kw,words", [
    ("1.13", True, {"realtime": True}, "drop --realtime"),
    ("1.13", False, {"realtime": False}, "add --realtime"),
    ("1.15", True, {"output": "controls", "realtime": True}, "v1.13 or older"),
    ("1.13", True, {"output": "controls"}, "nolockstep"),
    ("1.13", True, {"output": "motors"}, "pass-through"),
])
def test_wrong_pairings_are_refused_before_starting(tmp_path, version, lockstep, kw, words):
    from sanm_companion.app.sitl_px4 import Px4SitlError, launch_px4

    b = require_build(version, lockstep)
    with pytest.raises(Px4SitlError, match=words):
        launch_px4(str(b.source), "figure8_wind", tmp_path, version=version, **kw)
    assert not any(tmp_path.iterdir())                         # nothing started, nothing written
