"""What happened in a flight, from its tlog: :func:`summarize` (a JSON-ready dict) and
:func:`format_summary` (the text ``sanm-companion log summary`` prints).

Definitions (times in s; ``t_rel_s`` is the logger's clock since the first record):

* **Vehicle**: the source of HEARTBEATs with a real autopilot (not
  MAV_AUTOPILOT_INVALID) and a vehicle type (not GCS, not onboard controller).
  **Companion**: the source of the SANM array or of SET_ACTUATOR_CONTROL_TARGET, else
  of an MAV_TYPE_ONBOARD_CONTROLLER heartbeat.
* **Rates**: per message type and source, ``(n - 1) / (t_last - t_first)`` on the
  logger clock; the rate of a type is the sum over its sources.
* **State stream**: the vehicle's ODOMETRY (LOCAL_POSITION_NED if there is none),
  stamped by the vehicle (``time_usec`` / ``time_boot_ms``). Nominal period = median
  of the positive stamp steps; a **gap** is a step longer than ``gap_factor`` (3)
  nominal periods.
* **Modes**: every change of (armed, custom_mode) in the vehicle's HEARTBEATs; PX4
  custom_mode ``main << 16 | sub << 24`` decoded to names (``AUTO.LAND``).
* **Tracking**: from the SANM array (one row per control step): ``e_x = x - x_d``
  as the controller used it, attitude angle ``2 asin(sqrt(psi_R / 2))`` (the angle of
  ``R_c^T R``, since ``psi_R = 1 - cos(angle)``), saturation flags; metrics per flight
  phase (SANM ``phase`` code) by :mod:`sanm_companion.metrics`.
* **Setpoints**: SET_ACTUATOR_CONTROL_TARGET from the companion. When their
  ``time_usec`` echoes state stamps (the project's codec does), a setpoint answers the
  state with the same stamp; otherwise it answers the last state before it in the
  file. A state is **late** if its first answer is written after the next state,
  **missing** if it is never answered (the last state is not judged). Latency is the
  logger-clock delay from the state's record to its first answer. Only states from
  the last one before the first setpoint up to the last setpoint are judged (before
  and after streaming no setpoint is due).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sanm_companion.logs.reader import Record, Tlog, record_key
from sanm_companion.mavlink import layout

__all__ = ["summarize", "format_summary", "px4_mode_name", "attitude_angle_from_psi_rad"]

_SEVERITY = ["EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"]
_MAV_AUTOPILOT_INVALID = 8
_MAV_AUTOPILOT_PX4 = 12
_MAV_TYPE_GCS = 6
_MAV_TYPE_ONBOARD_CONTROLLER = 18
_SAFETY_ARMED = 128
_CUSTOM_MODE_ENABLED = 1
SANM_KEY = "DEBUG_FLOAT_ARRAY.SANM"
TRUTH_KEY = "DEBUG_FLOAT_ARRAY.TRUTH"


def px4_mode_name(custom_mode: int) -> str:
    """PX4 custom_mode word -> ``"OFFBOARD"``, ``"AUTO.LAND"``, or ``"mode(main,sub)"``."""
    from sanm_companion.mavlink.codec import px4_mode_name as name_of

    return name_of((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def attitude_angle_from_psi_rad(psi_R: np.ndarray) -> np.ndarray:
    """Angle of ``R_c^T R`` from ``psi_R = 0.5 tr(I - R_c^T R) = 1 - cos(angle)``, rad.

    ``2 asin(sqrt(psi/2))`` keeps precision for small angles. Shape as ``psi_R``.
    """
    p = np.clip(np.asarray(psi_R, dtype=float), 0.0, 2.0)
    return 2.0 * np.arcsin(np.sqrt(p / 2.0))


def _enum_name(enum: str, value: int) -> str:
    from pymavlink.dialects.v20 import ardupilotmega as d
    e = d.enums.get(enum, {}).get(value)
    return e.name if e is not None else str(value)


def _f(x) -> float | None:
    """Float for JSON (NaN/Inf -> None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(a) -> list:
    return [_f(v) for v in np.asarray(a, dtype=float).reshape(-1)]


# ------------------------------------------------------------------------- pieces
def _identities(tlog: Tlog) -> dict:
    sources: dict[tuple[int, int], dict] = {}
    for r in tlog.records:
        s = sources.setdefault((r.src_system, r.src_component),
                               {"sysid": r.src_system, "compid": r.src_component, "messages": 0})
        s["messages"] += 1
        if r.msg is not None and r.msg_id == 0 and "type" not in s:
            s["type"] = _enum_name("MAV_TYPE", r.msg.type)
            s["autopilot"] = _enum_name("MAV_AUTOPILOT", r.msg.autopilot)
            s["_type"], s["_autopilot"] = r.msg.type, r.msg.autopilot
    vehicle = companion = None
    for key, s in sources.items():
        if vehicle is None and s.get("_autopilot", _MAV_AUTOPILOT_INVALID) != _MAV_AUTOPILOT_INVALID \
                and s.get("_type") not in (_MAV_TYPE_GCS, _MAV_TYPE_ONBOARD_CONTROLLER):
            vehicle = key
    for r in tlog.records:
        k = record_key(r)
        if k == SANM_KEY or k == "SET_ACTUATOR_CONTROL_TARGET":
            companion = (r.src_system, r.src_component)
            break
    if companion is None:
        for key, s in sources.items():
            if s.get("_type") == _MAV_TYPE_ONBOARD_CONTROLLER:
                companion = key
                break
    for s in sources.values():
        s.pop("_type", None)
        s.pop("_autopilot", None)
    return {"sources": list(sources.values()), "vehicle": vehicle, "companion": companion}


def _messages(tlog: Tlog) -> tuple[dict, dict, dict, dict]:
    """Counts by name; rates by name (sum over sources of each source's rate); per-source
    counts and rates; DEBUG_FLOAT_ARRAY counts by array name."""
    counts: dict[str, int] = {}
    per: dict[tuple[str, str], list] = {}      # (source, name) -> [n, first, last]
    arrays: dict[str, int] = {}
    for r in tlog.records:
        name = r.type
        counts[name] = counts.get(name, 0) + 1
        e = per.setdefault((f"{r.src_system}/{r.src_component}", name), [0, r.t_rel_s, r.t_rel_s])
        e[0] += 1
        e[2] = r.t_rel_s
        if r.msg_id == 350 and r.msg is not None:
            k = record_key(r)
            label = k.split(".")[1] if "." in k else f"{_text(r.msg.name)}#{r.msg.array_id}"
            arrays[label] = arrays.get(label, 0) + 1
    by_source: dict[str, dict] = {}
    rates: dict[str, float | None] = {}
    for (src, name), (n, t0, t1) in sorted(per.items()):
        rate = (n - 1) / (t1 - t0) if n > 1 and t1 > t0 else None
        by_source.setdefault(src, {})[name] = {"count": n, "rate_hz": _f(rate)}
        if rate is not None:
            rates[name] = (rates.get(name) or 0.0) + rate
        else:
            rates.setdefault(name, None)
    return counts, rates, by_source, arrays


def _text(v) -> str:
    if isinstance(v, (bytes, bytearray)):
        return v.split(b"\x00", 1)[0].decode("utf-8", "replace")
    return str(v).split("\x00", 1)[0]


def _state_stream(tlog: Tlog, vehicle, gap_factor: float) -> tuple[dict, list[Record]]:
    src = vehicle or (None, None)
    for key, stamp, scale in (("ODOMETRY", "time_usec", 1e-6), ("LOCAL_POSITION_NED", "time_boot_ms", 1e-3)):
        recs = tlog.select(key, *src) if vehicle else tlog.select(key)
        if recs:
            break
    else:
        return {"available": False, "reason": "no ODOMETRY or LOCAL_POSITION_NED in the log"}, []
    t = np.array([getattr(r.msg, stamp) for r in recs], dtype=float) * scale
    t_rel = np.array([r.t_rel_s for r in recs])
    d = np.diff(t)
    pos = d[d > 0]
    out: dict[str, Any] = {
        "available": True, "type": key, "stamp": stamp, "source": [recs[0].src_system, recs[0].src_component],
        "n": len(recs), "t_first_vehicle_s": _f(t[0]), "t_last_vehicle_s": _f(t[-1]),
        "non_monotonic": int(np.count_nonzero(d <= 0)),
    }
    span_log = t_rel[-1] - t_rel[0]
    # > 1: the vehicle's clock ran faster than the logger's (lockstep simulation)
    out["vehicle_to_logger_clock"] = _f((t[-1] - t[0]) / span_log) if span_log > 0 else None
    if pos.size == 0:
        out.update(nominal_period_s=None, rate_hz=None, gaps=[], n_gaps=0, longest_gap_s=None)
        return out, recs
    period = float(np.median(pos))
    idx = np.nonzero(d > gap_factor * period)[0]
    out.update(
        nominal_period_s=period, rate_hz=1.0 / period, gap_threshold_s=gap_factor * period,
        gaps=[{"t_vehicle_s": _f(t[i]), "t_rel_s": _f(t_rel[i]), "duration_s": _f(d[i]),
               "missing_states": int(round(d[i] / period)) - 1} for i in idx],
        n_gaps=int(idx.size), longest_gap_s=_f(d[idx].max()) if idx.size else None,
    )
    return out, recs


def _modes(tlog: Tlog, vehicle) -> list[dict]:
    if vehicle is None:
        return []
    out, prev = [], None
    for r in tlog.select("HEARTBEAT", *vehicle):
        m = r.msg
        armed = bool(m.base_mode & _SAFETY_ARMED)
        if m.autopilot == _MAV_AUTOPILOT_PX4 and m.base_mode & _CUSTOM_MODE_ENABLED:
            mode = px4_mode_name(m.custom_mode)
        else:
            mode = f"custom_mode {m.custom_mode}"
        cur = (armed, mode)
        if cur != prev:
            out.append({"t_rel_s": _f(r.t_rel_s), "armed": armed, "mode": mode})
            prev = cur
    return out


def _statustexts(tlog: Tlog) -> list[dict]:
    out: list[dict] = []
    open_chunks: dict[tuple, dict] = {}
    for r in tlog.select("STATUSTEXT"):
        m = r.msg
        text = _text(m.text)
        sev = _SEVERITY[m.severity] if 0 <= m.severity < len(_SEVERITY) else str(m.severity)
        tid = getattr(m, "id", 0)
        entry_key = (r.src_system, r.src_component, tid)
        if tid and entry_key in open_chunks and getattr(m, "chunk_seq", 0) > 0:
            open_chunks[entry_key]["text"] += text
            continue
        e = {"t_rel_s": _f(r.t_rel_s), "source": [r.src_system, r.src_component],
             "severity": sev, "text": text}
        out.append(e)
        if tid:
            open_chunks[entry_key] = e
    return out


def _commands(tlog: Tlog) -> list[dict]:
    out, pending = [], {}
    for r in tlog.records:
        if r.msg is None:
            continue
        if r.msg_id == 76:  # COMMAND_LONG
            e = {"t_rel_s": _f(r.t_rel_s), "source": [r.src_system, r.src_component],
                 "command": _enum_name("MAV_CMD", r.msg.command),
                 "params": [_f(getattr(r.msg, f"param{i}")) for i in range(1, 8)], "result": None}
            out.append(e)
            pending[r.msg.command] = e
        elif r.msg_id == 77:  # COMMAND_ACK
            e = pending.pop(r.msg.command, None)
            if e is not None:
                e["result"] = _enum_name("MAV_RESULT", r.msg.result)
    return out


def _tracking(tlog: Tlog, companion) -> tuple[dict, dict]:
    from sanm_companion.metrics import metrics_per_phase, tracking_metrics

    sanm = tlog.table(SANM_KEY, *(companion or (None, None)))
    if len(sanm) == 0:
        why = "no DEBUG_FLOAT_ARRAY 'SANM' (the companion's controller telemetry) in the log"
        return {"available": False, "reason": why}, {"available": False, "reason": why}
    t = sanm["t_s"]
    e_x = sanm["e_x_m"]
    att = attitude_angle_from_psi_rad(sanm["psi_R"])
    sat = sanm["saturated"]
    phase = sanm["phase"]
    overall = tracking_metrics(t, e_x, att, sat).as_dict()
    per = {k: v.as_dict() for k, v in metrics_per_phase(phase, t, e_x, att, sat).items()}
    controllers = sorted({int(c) for c in sanm["controller"] if np.isfinite(c)})
    names = {v: k for k, v in layout.CONTROLLER_CODES.items()}
    tracking = {
        "available": True, "n_steps": len(sanm),
        "controller": [names.get(c, f"code{c}") for c in controllers],
        "overall": _clean(overall), "per_phase": {k: _clean(v) for k, v in per.items()},
        "attitude_error": "angle of R_c^T R from psi_R, deg",
    }
    # estimates at the end, against truth where present
    last = sanm.rows[-1]
    est = {"available": True, "t_s": _f(last["t_s"]),
           "m_bar_kg": _vec(last["m_bar_kg"]), "J_bar_kg_m2": _vec(last["J_bar_kg_m2"]),
           "phi_x_bar_m_s2": _vec(last["phi_x_bar_m_s2"]),
           "phi_R_bar_rad_s2": _vec(last["phi_R_bar_rad_s2"])}
    truth = tlog.table(TRUTH_KEY)
    if len(truth):
        tr = truth.rows[-1]
        mass = float(tr["mass_kg"])
        J = np.asarray(tr["inertia_diag_kg_m2"], dtype=float)
        est["truth"] = {
            "t_s": _f(tr["t_s"]), "mass_kg": _f(mass), "inertia_diag_kg_m2": _vec(J),
            "force_dist_ned_N": _vec(tr["force_dist_ned_N"]),
            "moment_dist_frd_Nm": _vec(tr["moment_dist_frd_Nm"]),
            "dist_accel_ned_m_s2": _vec(np.asarray(tr["force_dist_ned_N"]) / mass),
            "dist_ang_accel_frd_rad_s2": _vec(np.asarray(tr["moment_dist_frd_Nm"]) / J),
        }
        est["m_bar_error_kg"] = _vec(np.asarray(last["m_bar_kg"]) - mass)
        est["J_bar_error_kg_m2"] = _vec(np.asarray(last["J_bar_kg_m2"]) - J)
    else:
        est["truth"] = None
    return tracking, est


def _clean(d: dict) -> dict:
    return {k: (_vec(v) if isinstance(v, (list, tuple)) else _f(v) if isinstance(v, float) else v)
            for k, v in d.items()}


def _setpoints(tlog: Tlog, companion, states: list[Record]) -> dict:
    sps = tlog.select("SET_ACTUATOR_CONTROL_TARGET", *(companion or (None, None)))
    if not sps:
        return {"available": False, "reason": "no SET_ACTUATOR_CONTROL_TARGET in the log"}
    t_rel = np.array([r.t_rel_s for r in sps])
    d = np.diff(t_rel)
    out: dict[str, Any] = {
        "available": True, "type": "SET_ACTUATOR_CONTROL_TARGET",
        "source": [sps[0].src_system, sps[0].src_component], "n": len(sps),
        "rate_hz": _f((len(sps) - 1) / (t_rel[-1] - t_rel[0])) if len(sps) > 1 and t_rel[-1] > t_rel[0] else None,
        "median_interval_s": _f(np.median(d)) if d.size else None,
        "max_interval_s": _f(d.max()) if d.size else None,
    }
    if len(states) < 2:
        out["states_judged"] = 0
        return out
    # position of every record in the file, to compare order
    st_idx = {id(r): i for i, r in enumerate(tlog.records)}
    st_pos = np.array([st_idx[id(r)] for r in states])
    sp_pos = np.array([st_idx[id(r)] for r in sps])
    st_stamp = [getattr(r.msg, "time_usec", None) for r in states]
    sp_stamp = [getattr(r.msg, "time_usec", None) for r in sps]
    stamps = set(s for s in st_stamp if s is not None)
    echoed = sum(1 for s in sp_stamp if s in stamps)
    first_answer = np.full(len(states), -1, dtype=np.int64)    # record index of first answer
    first_answer_t = np.full(len(states), np.nan)
    if states[0].type == "ODOMETRY" and echoed >= 0.5 * len(sps):
        out["matching"] = "time_usec echoes the state stamp"
        tv = np.array(sp_stamp, dtype=float) * 1e-6
        if len(sps) > 1 and tv.max() > tv.min():
            out["rate_vehicle_clock_hz"] = _f((len(sps) - 1) / (tv.max() - tv.min()))
        by_stamp: dict[int, int] = {}
        for k, s in enumerate(st_stamp):
            by_stamp.setdefault(s, k)
        for j, s in enumerate(sp_stamp):
            k = by_stamp.get(s)
            if k is not None and first_answer[k] < 0 and sp_pos[j] > st_pos[k]:
                first_answer[k] = sp_pos[j]
                first_answer_t[k] = sps[j].t_rel_s
    else:
        out["matching"] = "file order (a setpoint answers the last state before it)"
        k_of = np.searchsorted(st_pos, sp_pos) - 1
        for j, k in enumerate(k_of):
            if k >= 0 and first_answer[k] < 0:
                first_answer[k] = sp_pos[j]
                first_answer_t[k] = sps[j].t_rel_s
    n = len(states) - 1                     # the last state has no "next state"
    ans = first_answer[:n]
    nxt = st_pos[1:n + 1]
    missing = ans < 0
    late = (~missing) & (ans > nxt)
    lat = first_answer_t[:n] - np.array([r.t_rel_s for r in states[:n]])
    lat = lat[~missing]
    # judged: from the last state before the first setpoint up to the last setpoint
    # (before and after streaming no setpoint is due)
    k0 = max(int(np.searchsorted(st_pos, sp_pos[0])) - 1, 0)
    active = (np.arange(n) >= k0) & (st_pos[:n] < sp_pos[-1])
    out.update(
        states_judged=int(np.count_nonzero(active)),
        late=int(np.count_nonzero(late & active)), missing=int(np.count_nonzero(missing & active)),
        late_t_rel_s=[_f(states[k].t_rel_s) for k in np.nonzero(late & active)[0][:20]],
        missing_t_rel_s=[_f(states[k].t_rel_s) for k in np.nonzero(missing & active)[0][:20]],
        latency_median_s=_f(np.median(lat)) if lat.size else None,
        latency_p99_s=_f(np.percentile(lat, 99)) if lat.size else None,
        latency_max_s=_f(lat.max()) if lat.size else None,
    )
    return out


# ------------------------------------------------------------------------- public
def summarize(tlog: Tlog, gap_factor: float = 3.0) -> dict:
    """Everything ``log summary`` reports, as a JSON-serialisable dict (NaN -> None).

    Args:
        tlog: a read log (:func:`sanm_companion.logs.reader.read_tlog`).
        gap_factor: a state-stream step longer than this many nominal periods is a gap.
    """
    rep = tlog.report
    ids = _identities(tlog)
    counts, rates, by_source, arrays = _messages(tlog)
    states_info, states = _state_stream(tlog, ids["vehicle"], gap_factor)
    tracking, estimates = _tracking(tlog, ids["companion"])
    setpoints = _setpoints(tlog, ids["companion"], states)
    recs = tlog.records
    cannot = []
    for name, d in (("state stream", states_info), ("tracking", tracking),
                    ("setpoints", setpoints)):
        if not d.get("available", True):
            cannot.append(f"{name}: {d['reason']}")
    if ids["vehicle"] is None:
        cannot.append("vehicle id / modes: no HEARTBEAT from an autopilot")
    if estimates.get("available") and estimates.get("truth") is None:
        cannot.append("estimates against truth: no DEBUG_FLOAT_ARRAY 'TRUTH' in the log")
    return {
        "file": tlog.path,
        "read": {**rep.as_dict(), "damaged": rep.damaged},
        "duration_s": _f(recs[-1].t_rel_s),
        "t_first_log_s": _f(recs[0].t_log_us * 1e-6), "t_last_log_s": _f(recs[-1].t_log_us * 1e-6),
        "vehicle": list(ids["vehicle"]) if ids["vehicle"] else None,
        "companion": list(ids["companion"]) if ids["companion"] else None,
        "sources": ids["sources"],
        "messages": dict(sorted(counts.items())),
        "rates_hz": {k: _f(v) for k, v in sorted(rates.items())},
        "messages_by_source": by_source,
        "debug_float_arrays": arrays,
        "state_stream": states_info,
        "modes": _modes(tlog, ids["vehicle"]),
        "statustext": _statustexts(tlog),
        "commands": _commands(tlog),
        "tracking": tracking,
        "estimates": estimates,
        "saturation_share": tracking["overall"]["saturation_frac"] if tracking.get("available") else None,
        "setpoints": setpoints,
        "cannot_compute": cannot,
    }


def _n(x, fmt="{:.3f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def _vs(v, fmt="{:.4g}") -> str:
    return "[" + ", ".join(_n(x, fmt) for x in v) + "]"


def format_summary(s: dict) -> str:
    """The summary as text for a terminal."""
    L: list[str] = []
    rd = s["read"]
    L.append(f"file      {s['file']}")
    L.append(f"duration  {_n(s['duration_s'], '{:.2f}')} s (logger clock), {rd['records']} records, "
             f"{rd['bytes_total']} bytes")
    if rd["damaged"]:
        L.append(f"DAMAGE    skipped {rd['bytes_skipped']} bytes: {len(rd['damaged_regions'])} damaged "
                 f"region(s) (~{rd['bad_records']} records lost), truncated tail {rd['truncated_tail_bytes']} bytes")
        for off, n in rd["damaged_regions"][:10]:
            L.append(f"          region at byte {off}, {n} bytes")
    else:
        L.append("read      clean (no damaged or skipped bytes)")
    if rd["unknown_ids"]:
        L.append(f"unknown   message ids not in the dialect (kept, not decoded): {rd['unknown_ids']}")
    if rd["clock_jumps"]:
        L.append(f"clock     {len(rd['clock_jumps'])} logger clock jump(s) removed from relative time: "
                 + ", ".join(f"{j:+.1f} s" for _, j in rd["clock_jumps"][:5]))
    v, c = s["vehicle"], s["companion"]
    L.append(f"vehicle   {'%d/%d' % tuple(v) if v else 'not found'}    companion {'%d/%d' % tuple(c) if c else 'not found'}")
    for src in s["sources"]:
        hb = f" {src['type']} / {src['autopilot']}" if "type" in src else ""
        L.append(f"  source {src['sysid']}/{src['compid']}: {src['messages']} messages{hb}")
    L.append("")
    L.append("messages                       source    count    rate_hz")
    for src, msgs in s["messages_by_source"].items():
        for name, m in msgs.items():
            L.append(f"  {name:<28} {src:>7} {m['count']:>8} {_n(m['rate_hz'], '{:10.2f}')}")
    if s["debug_float_arrays"]:
        L.append("  DEBUG_FLOAT_ARRAY by name: " + ", ".join(f"{k} {n}" for k, n in s["debug_float_arrays"].items()))
    L.append("")
    st = s["state_stream"]
    if st["available"]:
        L.append(f"state stream  {st['type']} from {st['source'][0]}/{st['source'][1]}: {st['n']} states, "
                 f"nominal {_n(st['rate_hz'], '{:.1f}')} Hz, {st['n_gaps']} gap(s) > "
                 f"{_n(st.get('gap_threshold_s'), '{:.4f}')} s, longest {_n(st['longest_gap_s'], '{:.3f}')} s, "
                 f"{st['non_monotonic']} non-increasing stamp(s)")
        ratio = st.get("vehicle_to_logger_clock")
        if ratio is not None and abs(ratio - 1.0) > 0.1:
            L.append(f"  note: the vehicle's clock ran {ratio:.2f}x the logger's (lockstep simulation?); "
                     "message rates above are on the logger's clock")
        for g in st["gaps"][:10]:
            L.append(f"  gap at t_rel {g['t_rel_s']:.3f} s (vehicle {g['t_vehicle_s']:.3f} s): "
                     f"{g['duration_s']:.3f} s, ~{g['missing_states']} states missing")
        if len(st["gaps"]) > 10:
            L.append(f"  ... {len(st['gaps']) - 10} more")
    else:
        L.append(f"state stream  not available: {st['reason']}")
    L.append("")
    L.append("arm / mode timeline (t_rel s)")
    for m in s["modes"]:
        L.append(f"  {m['t_rel_s']:9.2f}  {'ARMED   ' if m['armed'] else 'disarmed'}  {m['mode']}")
    if not s["modes"]:
        L.append("  (no vehicle HEARTBEAT)")
    if s["commands"]:
        L.append("commands")
        for cmd in s["commands"][:20]:
            L.append(f"  {cmd['t_rel_s']:9.2f}  {cmd['command']} -> {cmd['result'] or 'no ACK'}")
    L.append("STATUSTEXT")
    for t in s["statustext"]:
        L.append(f"  {t['t_rel_s']:9.2f}  {t['source'][0]}/{t['source'][1]} {t['severity']:<8} {t['text']}")
    if not s["statustext"]:
        L.append("  (none)")
    L.append("")
    tr = s["tracking"]
    if tr["available"]:
        L.append(f"tracking ({', '.join(tr['controller'])}; {tr['n_steps']} control steps; attitude = angle of R_c^T R)")
        L.append("  phase          steps  dur_s  rmse_pos_m  max_pos_m  rmse_att_deg  max_att_deg  saturated")
        rows = list(tr["per_phase"].items()) + [("all", tr["overall"])]
        for name, m in rows:
            dur = None if m["t_start_s"] is None else m["t_end_s"] - m["t_start_s"]
            L.append(f"  {name:<12} {m['n_samples']:>7} {_n(dur, '{:6.2f}')} {_n(m['rmse_pos_m'], '{:11.4f}')} "
                     f"{_n(m['max_pos_err_m'], '{:10.4f}')} {_n(m['rmse_att_deg'], '{:13.3f}')} "
                     f"{_n(m['max_att_deg'], '{:12.3f}')} {_n(m['saturation_frac'], '{:10.1%}')}")
    else:
        L.append(f"tracking  not available: {tr['reason']}")
    e = s["estimates"]
    if e.get("available"):
        L.append(f"estimates at the end (t {_n(e['t_s'], '{:.2f}')} s)")
        tru = e.get("truth")
        L.append(f"  m_bar_kg          {_vs(e['m_bar_kg'])}" + (f"   truth {tru['mass_kg']:.4g}" if tru else ""))
        L.append(f"  J_bar_kg_m2       {_vs(e['J_bar_kg_m2'])}" + (f"   truth {_vs(tru['inertia_diag_kg_m2'])}" if tru else ""))
        L.append(f"  phi_x_bar_m_s2    {_vs(e['phi_x_bar_m_s2'])}" + (f"   F_dist/m {_vs(tru['dist_accel_ned_m_s2'])}" if tru else ""))
        L.append(f"  phi_R_bar_rad_s2  {_vs(e['phi_R_bar_rad_s2'])}" + (f"   J^-1 M_dist {_vs(tru['dist_ang_accel_frd_rad_s2'])}" if tru else ""))
    sp = s["setpoints"]
    L.append("")
    if sp["available"]:
        L.append(f"setpoints  {sp['type']} from {sp['source'][0]}/{sp['source'][1]}: {sp['n']}, "
                 f"{_n(sp['rate_hz'], '{:.1f}')} Hz, max interval {_n(sp['max_interval_s'], '{:.3f}')} s")
        if sp.get("rate_vehicle_clock_hz") is not None:
            L.append(f"  {sp['rate_vehicle_clock_hz']:.1f} Hz on the vehicle's clock (echoed state stamps)")
        if sp.get("states_judged"):
            L.append(f"  matched by {sp['matching']}")
            L.append(f"  of {sp['states_judged']} states while streaming: {sp['late']} late (answer after the next state), "
                     f"{sp['missing']} missing; latency median {_n(sp['latency_median_s'], '{:.4f}')} s, "
                     f"p99 {_n(sp['latency_p99_s'], '{:.4f}')} s, max {_n(sp['latency_max_s'], '{:.4f}')} s")
    else:
        L.append(f"setpoints  not available: {sp['reason']}")
    if s["cannot_compute"]:
        L.append("")
        L.append("cannot compute from this log:")
        for c in s["cannot_compute"]:
            L.append(f"  - {c}")
    return "\n".join(L)
