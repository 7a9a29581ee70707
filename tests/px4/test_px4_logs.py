"""The log tools on real PX4 v1.13.3 SITL logs, written by a flight of this test module.

Run when ``SANM_PX4_SITL`` names the builds (skipped, with the reason, without them). One
``sitl --px4`` flight of hover_nominal (lockstep, ``--output rates``, zero sensor noise)
gives the daemon's tlog, PX4's ULog and the simulator's truth log; the tests read them
with ``sanm-companion log`` and check the numbers against an independent view of the same
flight: the ULog against the tlog (the same SANM arrays, sent and as PX4 logged them), the
combined summary's truth comparison against ``sitl --px4``'s own truth score, PX4's
estimate against the truth. Damaged copies of the real ULog are reported, not a traceback.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from tests.px4.harness import require_build

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def px4_flight(tmp_path_factory) -> dict:
    from sanm_companion.app.sitl_px4 import launch_px4

    b = require_build("1.13", True)
    out = tmp_path_factory.mktemp("px4logs")
    lines: list[str] = []
    r = launch_px4(str(b.source), "hover_nominal", out, output="rates", version="1.13",
                   bridge_args=["--no-sensor-noise"], timeout_s=300.0, echo=lines.append)
    assert r["daemon_code"] == 0, (r["summary"] or {}).get("exit_reason", lines)
    assert r["ulog"], lines
    return r


@pytest.fixture(scope="module")
def ulog(px4_flight):
    from sanm_companion.logs.ulog import read_ulog
    return read_ulog(px4_flight["ulog"])


def _cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "sanm_companion.cli", "log", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_px4_ulog_read_clean_with_every_panel_topic(ulog):
    assert not ulog.report.damaged and not ulog.report.file_corruption
    topics = {name for name, _ in ulog.topics()}
    for t in ("vehicle_local_position", "vehicle_attitude", "vehicle_status", "actuator_outputs",
              "vehicle_attitude_setpoint", "vehicle_rates_setpoint", "debug_array"):
        assert t in topics, t
    assert len(ulog.table("DEBUG_FLOAT_ARRAY.SANM")) > 1000


def test_px4_ulog_summary_against_the_daemons_tlog(px4_flight, ulog):
    """The SANM arrays PX4 logged are the ones the daemon sent: per-phase tracking from the
    ULog equals the tlog's over the same steps; arming and OFFBOARD appear in both."""
    from sanm_companion.logs.reader import read_tlog
    from sanm_companion.logs.summary import summarize
    from sanm_companion.logs.ulog_summary import summarize_ulog

    su = summarize_ulog(ulog)
    st = summarize(read_tlog(px4_flight["tlog"]))
    assert su["format"] == "ulog" and su["vehicle_info"]["sys_name"] == "PX4"
    modes_u = [(m["armed"], m["mode"]) for m in su["modes"]]
    assert (True, "OFFBOARD") in modes_u and modes_u[-1][0] is False          # flew offboard, disarmed
    assert (True, "OFFBOARD") in [(m["armed"], m["mode"]) for m in st["modes"]]
    assert su["state_stream"]["rate_hz"] == pytest.approx(st["state_stream"]["rate_hz"], rel=0.05)
    # every array in PX4's log is one the daemon sent, bit for bit (matched on the state stamp)
    ul, tl = ulog.table("DEBUG_FLOAT_ARRAY.SANM"), read_tlog(px4_flight["tlog"]).table("DEBUG_FLOAT_ARRAY.SANM")
    sent = {float(t): i for i, t in enumerate(np.asarray(tl["t_s"]))}
    idx = [sent.get(float(t)) for t in np.asarray(ul["t_s"])]
    assert None not in idx and len(idx) > 0.8 * len(tl)
    assert np.array_equal(np.asarray(ul["e_x_m"]), np.asarray(tl["e_x_m"])[idx])
    # the ULog's per-phase tracking from its own rows, recomputed here
    from sanm_companion.mavlink import layout
    traj = np.asarray(ul["phase"]) == layout.PHASE_CODES["trajectory"]
    e = np.asarray(ul["e_x_m"], dtype=float)[traj]
    tu = su["tracking"]["per_phase"]["trajectory"]
    assert tu["n_samples"] == int(traj.sum())
    assert tu["rmse_pos_m"] == pytest.approx(math.sqrt(np.mean(np.sum(e ** 2, axis=1))), rel=1e-6)
    assert tu["rmse_pos_m"] == pytest.approx(st["tracking"]["per_phase"]["trajectory"]["rmse_pos_m"], rel=0.05)
    assert su["estimates"]["m_bar_kg"] == pytest.approx(st["estimates"]["m_bar_kg"], rel=1e-6)
    # PX4's own attitude loop against its setpoint: small in a hover
    assert su["setpoints"]["vehicle_attitude_setpoint"]["rmse_att_deg"] < 3.0


def test_px4_flight_from_both_logs_and_the_truth(px4_flight):
    """``log summary tlog ulg --truth``: the arrays matched across the logs, the truth on the
    vehicle clock, the origin and the true error as ``sitl --px4``'s truth score has them."""
    from sanm_companion.logs.combined import summarize_flight

    c = summarize_flight([px4_flight["tlog"], px4_flight["ulog"]], truth=px4_flight["truth_log"])
    link = c["alignment"]["sanm_link"]
    # PX4 v1.13's logger does not record every debug_array its MAVLink receiver publishes
    # (10-12 % missing measured at 2x lockstep speed): each one it logged is one the daemon sent
    assert link["available"] and link["matched"] == link["in_ulog"] > 0.8 * link["sent_in_tlog"]
    assert 0.0 <= link["loop_delay_s"]["median"] < 0.02          # a lockstep step or two
    t = c["against_truth"]
    assert t["available"] and t["truth_in_flight_span_frac"] > 0.9
    off = np.asarray(t["origin_offset_ned_m"])
    assert off == pytest.approx(np.asarray(px4_flight["truth_origin_offset_ned_m"]), abs=0.01)
    # per phase, the truth rows against the per-step truth score: the same error, two samplings
    phases = px4_flight["truth_phases"]
    for name in ("takeoff", "land"):
        assert t["true_tracking_error_per_phase"][name]["rmse_m"] == pytest.approx(
            phases[name]["rmse_pos_m"], rel=0.25, abs=0.005), name
    # zero sensor noise: PX4's estimate is the truth within a few cm
    assert t["position_estimate_error"]["rmse_m"] < 0.05
    assert "vehicle_local_position" in t["position_estimate_error"]["estimate"]
    r = _cli("summary", px4_flight["tlog"], px4_flight["ulog"], "--truth", px4_flight["truth_log"], "--json")
    assert r.returncode == 0, r.stderr
    back = json.loads(r.stdout)
    assert back["against_truth"]["origin_offset_ned_m"] == pytest.approx(list(off), abs=1e-9)


def test_px4_setpoints_in_the_tlog_are_the_rate_commands(px4_flight):
    from sanm_companion.logs.reader import read_tlog
    from sanm_companion.logs.summary import summarize

    sp = summarize(read_tlog(px4_flight["tlog"]))["setpoints"]
    assert sp["available"] and sp["type"] == "SET_ATTITUDE_TARGET"
    assert sp["matching"].startswith("time_boot_ms")
    assert sp["late"] == 0                                       # lockstep: every state answered in time
    # a state the log finds unanswered is one the daemon reports superseded (two states in
    # one read: only the newest is answered), and no other
    assert sp["missing"] == px4_flight["summary"]["counts"]["superseded"]
    assert sp["missing"] <= 0.05 * sp["states_judged"]


def test_px4_ulog_plot_and_export(px4_flight, ulog, tmp_path):
    png = tmp_path / "px4.png"
    r = _cli("plot", px4_flight["ulog"], "-o", str(png))
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 10_000
    out = tmp_path / "lpos.csv"
    r = _cli("export", px4_flight["ulog"], "--types", "vehicle_local_position", "--format", "csv", "-o", str(out))
    assert r.returncode == 0, r.stderr
    rows = out.read_text().splitlines()
    assert len(rows) - 1 == len(ulog.table("vehicle_local_position"))
    header = rows[0].split(",")
    assert "x_m" in header and "time_s" in header


def test_damaged_px4_ulogs_are_reported(px4_flight, ulog, tmp_path):
    from sanm_companion.logs.ulog import read_ulog

    with open(px4_flight["ulog"], "rb") as fh:
        data = fh.read()
    # cut inside a data message: a cut at a fixed fraction lands on a message boundary now and
    # then (once in a CI run), which leaves a shorter, undamaged log
    p_cut = _data_message_offset(bytearray(data), int(len(data) * 0.6))
    assert struct.unpack_from("<H", data, p_cut)[0] >= 2
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: p_cut + 3 + 1])                 # its header and one payload byte
    r = _cli("summary", str(cut), "--json")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    s = json.loads(r.stdout)
    assert s["read"]["damaged"] and s["read"]["truncated_tail_bytes"] > 0
    assert "damaged log" in r.stderr
    # a flipped message-type byte of a data message well inside the file: one region skipped
    buf = bytearray(data)
    p = _data_message_offset(buf, len(buf) // 2)
    buf[p + 2] = ord("Z")
    flip = tmp_path / "flip.ulg"
    flip.write_bytes(bytes(buf))
    log = read_ulog(flip)
    assert log.report.damaged_regions and log.report.damaged_regions[0][0] == p
    assert log.report.records == ulog.report.records - 1
    r = _cli("summary", str(flip))
    assert r.returncode == 0 and "Traceback" not in r.stderr and "damaged log" in r.stderr


def _data_message_offset(buf: bytearray, after: int) -> int:
    """Offset of the first ULog data ('D') message at or after byte ``after``, by walking
    the message headers from the start of the definitions section."""
    p = 16                                     # file header
    while p + 3 <= len(buf):
        size, typ = struct.unpack_from("<HB", buf, p)
        if typ == ord("D") and p >= after:
            return p
        p += 3 + size
    raise AssertionError("no data message found")


def test_truth_score_is_not_a_constant(px4_flight):
    """The truth comparison measures something: the hover's true error is finite and nonzero."""
    e = px4_flight["truth_phases"]["trajectory"]["rmse_pos_m"]
    assert math.isfinite(e) and 0.0 < e < 0.1
