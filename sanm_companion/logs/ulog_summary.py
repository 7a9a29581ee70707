"""What happened in a flight, from PX4's ULog: :func:`summarize_ulog` (a JSON-ready dict)
and :func:`format_ulog_summary` (text), on the same definitions as the tlog summary
(:mod:`sanm_companion.logs.summary`) where a ULog holds the same thing:

* **Time**: PX4's boot clock (``timestamp``, us); ``t_rel_s`` is time since the first
  data sample; ``duration_s`` the span of all data samples. In lockstep SITL this clock
  is the simulation's.
* **Topics**: samples and rate ``(n - 1) / (t_last - t_first)`` per topic instance.
* **State stream**: ``vehicle_local_position`` (PX4's estimate, NED, m) on its
  ``timestamp``: nominal period = median positive step, a gap is a step longer than
  ``gap_factor`` nominal periods, non-increasing stamps counted (as for a tlog's
  ODOMETRY).
* **Attitude**: ``vehicle_attitude`` samples, rate and the largest tilt (angle between
  body z and NED down, from ``q``), deg.
* **Modes**: each change of (armed, nav_state) in ``vehicle_status``; ``nav_state`` named
  as the tlog summary names PX4 modes (``OFFBOARD``, ``AUTO.LAND``), armed =
  ``arming_state == 2`` (PX4 v1.13).
* **Messages**: PX4's logged strings (``PX4_INFO``/``PX4_WARN``... ; the ULog 'L'
  messages) with their level, as the tlog summary lists STATUSTEXT.
* **Tracking / estimates**: from ``debug_array`` samples carrying the SANM layout (PX4
  publishes every DEBUG_FLOAT_ARRAY it receives as ``debug_array``; its logger writes
  that topic only when SDLOG_PROFILE has the debug bit, 32: e.g. 33 = default + debug),
  with the same code as for a tlog; against TRUTH arrays when the ULog holds them.
* **Setpoints**: ``vehicle_local_position_setpoint`` (PX4's position controller input):
  count, rate and PX4's own position tracking (``vehicle_local_position`` minus the
  setpoint held at each position sample; axes the setpoint leaves NaN are left out),
  ``vehicle_attitude_setpoint`` with PX4's attitude against it (the angle of
  ``q_d^-1 q`` for the setpoint in force at each ``vehicle_attitude`` sample, deg),
  and ``actuator_outputs`` (what PX4 sent to the motors): count, rate, outputs in use,
  their range as logged.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sanm_companion.logs.summary import (
    MAX_EVENTS,
    _clean,
    _estimate_lines,
    _f,
    _n,
    _state_lines,
    _StateStream,
    _Tracking,
    _tracking_lines,
    _vec,
    estimate_fields,
)
from sanm_companion.logs.ulog import ARMING_STATE_ARMED, SANM_KEY, TRUTH_KEY, ULogFlight, _char_column, nav_state_name
from sanm_companion.mavlink import layout

__all__ = ["summarize_ulog", "format_ulog_summary"]

_LEVELS = {"EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"}


def _rate(t_s: np.ndarray) -> float | None:
    if len(t_s) < 2 or t_s[-1] <= t_s[0]:
        return None
    return (len(t_s) - 1) / float(t_s[-1] - t_s[0])


def _state_stream(flight: ULogFlight, gap_factor: float) -> dict:
    d = flight.raw("vehicle_local_position")
    if d is None or "timestamp" not in d:
        return {"available": False, "reason": "no vehicle_local_position in the ULog"}
    t0 = flight.t0_us or 0
    s = _StateStream("vehicle_local_position", "timestamp", 1e-6, (0, 0), gap_factor)
    for ts in d["timestamp"].astype(np.int64).tolist():
        s.add(ts, (ts - t0) * 1e-6)
    out = s.result()
    out["source"] = "multi_id 0"
    return out


def _attitude(flight: ULogFlight) -> dict:
    t = flight.table("vehicle_attitude")
    if len(t) == 0 or "q" not in t:
        return {"available": False, "reason": "no vehicle_attitude in the ULog"}
    q = np.asarray(t["q"], dtype=float)
    # tilt: angle between body z and NED down; cos = 1 - 2 (qx^2 + qy^2) for a unit q
    n2 = np.sum(q * q, axis=1)
    c = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2) / np.where(n2 > 0, n2, np.nan)
    tilt = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return {"available": True, "n": len(t), "rate_hz": _f(_rate(t["time_s"])),
            "max_tilt_deg": _f(np.nanmax(tilt)) if np.any(np.isfinite(tilt)) else None}


def _modes(flight: ULogFlight) -> list[dict]:
    d = flight.raw("vehicle_status")
    if d is None or "nav_state" not in d or "arming_state" not in d:
        return []
    t0 = flight.t0_us or 0
    out: list[dict] = []
    prev: tuple | None = None
    for ts, nav, arm in zip(d["timestamp"].tolist(), d["nav_state"].tolist(), d["arming_state"].tolist(), strict=True):
        cur = (arm == ARMING_STATE_ARMED, nav)
        if cur != prev:
            prev = cur
            if len(out) < MAX_EVENTS:
                out.append({"t_rel_s": _f((ts - t0) * 1e-6), "armed": cur[0], "mode": nav_state_name(nav),
                            "nav_state": int(nav), "arming_state": int(arm)})
    return out


def _tracking(flight: ULogFlight) -> tuple[dict, dict]:
    sanm = flight.table(SANM_KEY)
    if len(sanm) == 0:
        why = ("no debug_array 'SANM' (the companion's DEBUG_FLOAT_ARRAY as PX4 logged it) in the ULog; "
               "PX4 logs debug_array only with the debug bit of SDLOG_PROFILE (32), e.g. SDLOG_PROFILE 33")
        return {"available": False, "reason": why}, {"available": False, "reason": why}
    tr = _Tracking()
    cols = [sanm[name] for name, _, _ in layout.SANM_FIELDS]
    flat = np.column_stack([c.reshape(len(sanm), -1) for c in cols])
    for k in range(0, len(flat), 4096):          # a block at a time: no list of every row's floats
        for row in flat[k:k + 4096].tolist():
            tr.add(tuple(row))
    names = {v: k for k, v in layout.CONTROLLER_CODES.items()}
    phase_names = {int(c): n for n, c in layout.PHASE_CODES.items()}
    tracking = {
        "available": True, "n_steps": tr.n,
        "controller": [names.get(c, f"code{c}") for c in sorted(tr.controllers)],
        "overall": _clean(tr.overall.as_dict()),
        "per_phase": {phase_names.get(c, f"phase{c}"): _clean(m.as_dict()) for c, m in tr.per_phase.items()},
        "attitude_error": "angle of R_c^T R from psi_R, deg",
    }
    assert tr.last is not None  # the table has rows: add() set it
    last = layout.unpack(layout.SANM_ARRAY_ID, tr.last)
    est: dict[str, Any] = {"available": True, "t_s": _f(last["t_s"]), "fields": estimate_fields()}
    for name in est["fields"]:
        v = last[name]
        est[name] = _vec(v) if isinstance(v, np.ndarray) else _f(v)
    truth = flight.table(TRUTH_KEY)
    if len(truth):
        mass = float(truth["mass_kg"][-1])
        J = np.asarray(truth["inertia_diag_kg_m2"][-1], dtype=float)
        est["truth"] = {"t_s": _f(truth["t_s"][-1]), "mass_kg": _f(mass), "inertia_diag_kg_m2": _vec(J),
                        "force_dist_ned_N": _vec(truth["force_dist_ned_N"][-1]),
                        "moment_dist_frd_Nm": _vec(truth["moment_dist_frd_Nm"][-1]),
                        "dist_accel_ned_m_s2": _vec(np.asarray(truth["force_dist_ned_N"][-1]) / mass),
                        "dist_ang_accel_frd_rad_s2": _vec(np.asarray(truth["moment_dist_frd_Nm"][-1]) / J)}
        est["m_bar_error_kg"] = _vec(np.asarray(last["m_bar_kg"]) - mass)
        est["J_bar_error_kg_m2"] = _vec(np.asarray(last["J_bar_kg_m2"]) - J)
    else:
        est["truth"] = None
    return tracking, est


def attitude_error_deg(flight: ULogFlight) -> tuple[np.ndarray, np.ndarray] | None:
    """(t_rel_s, angle) of PX4's attitude against its attitude setpoint: at each
    ``vehicle_attitude`` sample, the angle of ``q_d^-1 q`` for the ``vehicle_attitude_setpoint``
    in force (the last one at or before it), deg; None if either topic is missing."""
    att = flight.table("vehicle_attitude")
    sp = flight.table("vehicle_attitude_setpoint")
    if len(att) == 0 or len(sp) == 0 or "q" not in att or "q_d" not in sp:
        return None
    idx = np.searchsorted(sp["time_s"], att["time_s"], side="right") - 1
    ok = idx >= 0
    q = np.asarray(att["q"], dtype=float)[ok]
    qd = np.asarray(sp["q_d"], dtype=float)[idx[ok]]
    nq = np.linalg.norm(q, axis=1) * np.linalg.norm(qd, axis=1)
    dot = np.abs(np.sum(q * qd, axis=1)) / np.where(nq > 0, nq, np.nan)
    return np.asarray(att["t_rel_s"], dtype=float)[ok], np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def _attitude_tracking(flight: ULogFlight) -> dict:
    sp = flight.table("vehicle_attitude_setpoint")
    if len(sp) == 0:
        return {"available": False, "reason": "no vehicle_attitude_setpoint in the ULog"}
    e: dict[str, Any] = {"available": True, "n": len(sp), "rate_hz": _f(_rate(sp["time_s"]))}
    err = attitude_error_deg(flight)
    if err is not None and np.any(np.isfinite(err[1])):
        a = err[1][np.isfinite(err[1])]
        e.update(attitude_samples=int(a.size), rmse_att_deg=_f(math.sqrt(float(np.mean(a * a)))),
                 max_att_deg=_f(float(a.max())))
    return e


def _setpoints(flight: ULogFlight) -> dict:
    out: dict[str, Any] = {}
    sp = flight.table("vehicle_local_position_setpoint")
    pos = flight.table("vehicle_local_position")
    if len(sp):
        e: dict[str, Any] = {"available": True, "n": len(sp), "rate_hz": _f(_rate(sp["time_s"]))}
        if len(pos) and all(k in sp for k in ("x_m", "y_m", "z_m")):
            # the setpoint in force at each position sample (the last one at or before it)
            idx = np.searchsorted(sp["time_s"], pos["time_s"], side="right") - 1
            ok = idx >= 0
            errs = []
            for a in ("x_m", "y_m", "z_m"):
                s_a = np.where(ok, np.asarray(sp[a], dtype=float)[np.maximum(idx, 0)], np.nan)
                errs.append(np.asarray(pos[a], dtype=float) - s_a)
            err = np.stack(errs, axis=1)
            used = [bool(np.any(np.isfinite(err[:, j]))) for j in range(3)]
            rows = np.all(np.isfinite(err[:, used]), axis=1) if any(used) else np.zeros(len(err), bool)
            if np.any(rows):
                sq = np.sum(np.where(np.isfinite(err[rows]), err[rows], 0.0) ** 2, axis=1)
                e.update(position_samples=int(np.count_nonzero(rows)),
                         axes_used=[a for a, u in zip("NED", used, strict=True) if u],
                         rmse_pos_m=_f(math.sqrt(float(np.mean(sq)))), max_pos_err_m=_f(math.sqrt(float(np.max(sq)))))
        out["vehicle_local_position_setpoint"] = e
    else:
        out["vehicle_local_position_setpoint"] = {"available": False,
                                                  "reason": "no vehicle_local_position_setpoint in the ULog"}
    out["vehicle_attitude_setpoint"] = _attitude_tracking(flight)
    ao = flight.table("actuator_outputs")
    if len(ao) and "output" in ao:
        u = np.asarray(ao["output"], dtype=float)
        n_used = int(np.max(ao["noutputs"])) if "noutputs" in ao else u.shape[1]
        n_used = max(0, min(n_used, u.shape[1]))
        out["actuator_outputs"] = {
            "available": True, "n": len(ao), "rate_hz": _f(_rate(ao["time_s"])), "noutputs": n_used,
            "min": _vec(np.min(u[:, :n_used], axis=0)) if n_used else [],
            "max": _vec(np.max(u[:, :n_used], axis=0)) if n_used else [],
        }
    else:
        out["actuator_outputs"] = {"available": False, "reason": "no actuator_outputs in the ULog"}
    return out


def summarize_ulog(flight: ULogFlight, gap_factor: float = 3.0) -> dict:
    """Everything ``log summary`` reports for a ULog, JSON-serialisable (NaN -> None).

    Args:
        flight: a read ULog (:func:`sanm_companion.logs.ulog.read_ulog`).
        gap_factor: a state-stream step longer than this many nominal periods is a gap.
    """
    t0 = flight.t0_us or 0
    topics = {}
    for name, mid in flight.topics():
        d = flight.raw(name, mid)
        assert d is not None  # a topic topics() lists
        ts = d["timestamp"] * 1e-6 if "timestamp" in d else np.array([])
        topics[name if mid == 0 else f"{name}.{mid}"] = {"count": int(len(ts)), "rate_hz": _f(_rate(ts))}
    arrays: dict[str, int] = {}
    for name, mid in flight.topics():
        if name == "debug_array":
            d = flight.raw(name, mid)
            assert d is not None  # a topic topics() lists
            for aid, label in zip(d["id"].tolist(), _char_column(d, "name").tolist(), strict=True):
                key = label if (aid, label) in ((layout.SANM_ARRAY_ID, "SANM"), (layout.TRUTH_ARRAY_ID, "TRUTH")) \
                    else f"{label}#{aid}"
                arrays[key] = arrays.get(key, 0) + 1
    state = _state_stream(flight, gap_factor)
    tracking, estimates = _tracking(flight)
    setpoints = _setpoints(flight)
    texts = [{"t_rel_s": _f((ts - t0) * 1e-6), "severity": lvl if lvl in _LEVELS else "UNKNOWN", "text": txt}
             for ts, lvl, txt in flight.logged_messages[:MAX_EVENTS]]
    info = {k: v for k, v in flight.info.items() if isinstance(v, (str, int, float))}
    cannot = []
    for name, d in (("state stream", state), ("tracking", tracking),
                    ("position setpoints", setpoints["vehicle_local_position_setpoint"]),
                    ("actuator outputs", setpoints["actuator_outputs"])):
        if not d.get("available", True):
            cannot.append(f"{name}: {d['reason']}")
    modes = _modes(flight)
    if not modes:
        cannot.append("modes: no vehicle_status (nav_state, arming_state) in the ULog")
    if estimates.get("available") and estimates.get("truth") is None:
        cannot.append("estimates against truth: no TRUTH array in the ULog (give the simulator's truth log)")
    return {
        "file": flight.path, "format": "ulog",
        "read": flight.report.as_dict(),
        "duration_s": _f(flight.duration_s),
        "t_first_vehicle_s": _f(flight.t0_us * 1e-6) if flight.t0_us is not None else None,
        "t_last_vehicle_s": _f(flight.t1_us * 1e-6) if flight.t1_us is not None else None,
        "vehicle_info": info,
        "topics": topics,
        "debug_float_arrays": arrays,
        "state_stream": state,
        "attitude": _attitude(flight),
        "modes": modes,
        "statustext": texts, "statustext_n": len(flight.logged_messages),
        "tracking": tracking,
        "estimates": estimates,
        "saturation_share": tracking["overall"]["saturation_frac"] if tracking.get("available") else None,
        "setpoints": setpoints,
        "cannot_compute": cannot,
        # the keys the plot reads from a tlog summary
        "vehicle": None, "companion": None,
    }


def _setpoint_lines(sps: dict) -> list[str]:
    """PX4's position and attitude setpoints and actuator outputs, as text lines."""

    L: list[str] = []
    sp = sps["vehicle_local_position_setpoint"]
    if sp["available"]:
        line = f"setpoints  vehicle_local_position_setpoint: {sp['n']}, {_n(sp['rate_hz'], '{:.1f}')} Hz"
        if "rmse_pos_m" in sp:
            line += (f"; PX4 tracking of it ({'/'.join(sp['axes_used'])}): RMSE {_n(sp['rmse_pos_m'], '{:.4f}')} m, "
                     f"max {_n(sp['max_pos_err_m'], '{:.4f}')} m")
        L.append(line)
    else:
        L.append(f"setpoints  not available: {sp['reason']}")
    asp = sps.get("vehicle_attitude_setpoint", {"available": False, "reason": "not read"})
    if asp["available"]:
        line = f"           vehicle_attitude_setpoint: {asp['n']}, {_n(asp['rate_hz'], '{:.1f}')} Hz"
        if "rmse_att_deg" in asp:
            line += (f"; PX4 attitude against it: RMSE {_n(asp['rmse_att_deg'], '{:.3f}')} deg, "
                     f"max {_n(asp['max_att_deg'], '{:.3f}')} deg")
        L.append(line)
    ao = sps["actuator_outputs"]
    if ao["available"]:
        L.append(f"actuators  actuator_outputs: {ao['n']}, {_n(ao['rate_hz'], '{:.1f}')} Hz, {ao['noutputs']} outputs, "
                 f"range {_n(min(ao['min'], default=None), '{:.4g}')} .. {_n(max(ao['max'], default=None), '{:.4g}')} "
                 "(as logged)")
    else:
        L.append(f"actuators  not available: {ao['reason']}")
    return L


def format_ulog_summary(s: dict) -> str:
    """The ULog summary as text for a terminal."""

    L: list[str] = []
    rd = s["read"]
    L.append(f"file      {s['file']} (PX4 ULog)")
    L.append(f"duration  {_n(s['duration_s'], '{:.2f}')} s (PX4 boot clock, "
             f"{_n(s['t_first_vehicle_s'], '{:.3f}')} .. {_n(s['t_last_vehicle_s'], '{:.3f}')} s), "
             f"{rd['records']} data messages, {rd['bytes_total']} bytes")
    if rd["damaged"]:
        L.append(f"DAMAGE    skipped {rd['bytes_skipped']} bytes: {len(rd['damaged_regions'])} damaged "
                 f"region(s), truncated tail {rd['truncated_tail_bytes']} bytes")
        for off, n in rd["damaged_regions"][:10]:
            L.append(f"          region at byte {off}, {n} bytes")
    else:
        L.append("read      clean (no damaged or skipped bytes; ULog has no checksums, so flipped "
                 "payload bits cannot be seen)")
    if rd["dropouts"]:
        L.append(f"DROPOUTS  the logger reports {rd['dropouts']} dropout(s), {rd['dropout_total_s']:.3f} s in total")
    for w in rd["pyulog_warnings"][:5]:
        L.append(f"pyulog    {w}")
    info = s["vehicle_info"]
    L.append("vehicle   " + ", ".join(f"{k} {info[k]}" for k in ("sys_name", "ver_sw", "ver_hw") if k in info))
    L.append("")
    L.append("topics                                    count    rate_hz")
    for name, t in s["topics"].items():
        L.append(f"  {name:<38} {t['count']:>7} {_n(t['rate_hz'], '{:10.2f}')}")
    if s["debug_float_arrays"]:
        L.append("  debug_array by name: " + ", ".join(f"{k} {n}" for k, n in s["debug_float_arrays"].items()))
    L.append("")
    L.extend(_state_lines(s["state_stream"]))
    att = s["attitude"]
    if att["available"]:
        L.append(f"attitude      vehicle_attitude: {att['n']} samples, {_n(att['rate_hz'], '{:.1f}')} Hz, "
                 f"largest tilt {_n(att['max_tilt_deg'], '{:.2f}')} deg")
    L.append("")
    L.append("arm / mode timeline (t_rel s; vehicle_status)")
    for m in s["modes"]:
        L.append(f"  {m['t_rel_s']:9.2f}  {'ARMED   ' if m['armed'] else 'disarmed'}  {m['mode']}")
    if not s["modes"]:
        L.append("  (no vehicle_status)")
    L.append("logged messages")
    for t in s["statustext"]:
        L.append(f"  {t['t_rel_s']:9.2f}  {t['severity']:<8} {t['text']}")
    if not s["statustext"]:
        L.append("  (none)")
    L.append("")
    L.extend(_tracking_lines(s["tracking"]))
    L.extend(_estimate_lines(s["estimates"]))
    L.append("")
    L.extend(_setpoint_lines(s["setpoints"]))
    if s["cannot_compute"]:
        L.append("")
        L.append("cannot compute from this log:")
        for c in s["cannot_compute"]:
            L.append(f"  - {c}")
    return "\n".join(L)
