"""One flight from several logs at once: the daemon's tlog, PX4's ULog, the simulator's
truth log (``sanm-companion log summary A B --truth T``).

**Common time base: the vehicle's clock**, in s. For PX4 that is its boot clock
(``hrt``, what every ULog ``timestamp`` is); in lockstep SITL it is the simulation's
clock, which is also what the simulator's truth log is stamped with (the TRUTH array's
``t_s``, the time of the simulated state). How each log gets there:

* **ULog**: its timestamps are the vehicle's clock already.
* **SANM array** (in a tlog or a ULog): its ``t_s`` is the vehicle stamp of the state
  the control step used, so it needs no mapping either.
* **tlog records** are stamped by the logger's clock (the daemon's wall clock). The
  vehicle's state messages in the tlog carry the vehicle's own stamp (ODOMETRY
  ``time_usec``, else LOCAL_POSITION_NED ``time_boot_ms``), so each state is a pair
  (logger time, vehicle time). A tlog record is mapped through these pairs by linear
  interpolation (vehicle time made non-decreasing first), which follows lockstep time
  as well as real time; outside the pairs the end offsets are held. The mapping
  places a record at the vehicle time of the newest state received, i.e. it is late
  by the downlink delay; the spread of the pairs' offsets is reported.
* **Cross-check**: the SANM arrays appear in both the daemon's tlog (sent) and PX4's
  ULog (``debug_array``, stamped when PX4 received them); matched by their ``t_s``
  (bit-identical float32), they show how many arrays reached PX4's log and the loop
  delay from the state's sample to PX4's receipt of the step that answered it, both
  on PX4's clock (no mapping involved).

**Against truth** (TRUTH rows: true position and velocity, NED): the true tracking
error ``x_true - x_d`` (reference from the SANM array, interpolated at the truth
times), the controller's view of its error against it (``e_x`` from the array minus
the true error: the state-estimate error as the controller saw it), and the
vehicle's position estimate (ULog ``vehicle_local_position`` or the tlog's ODOMETRY,
interpolated at the truth times) minus the true position. Truth at a time outside the
other series' span is not compared. The truth is first shifted into the autopilot's
local frame (PX4's origin is where EKF2 started, not the simulator's origin): by the
offset at the controller's first step, on the ground before take-off
(:func:`sanm_companion.logs.truth_score.origin_offset_ned_m`, the same rule as
``sitl --px4``'s truth score); the offset is reported.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sanm_companion.logs.reader import NotATlogError, Tlog, read_tlog
from sanm_companion.logs.summary import SANM_KEY, TRUTH_KEY, _f, _n, format_summary, summarize
from sanm_companion.logs.truth_score import origin_offset_ned_m
from sanm_companion.logs.ulog import ULogFlight, is_ulog, read_ulog
from sanm_companion.logs.ulog_summary import format_ulog_summary, summarize_ulog
from sanm_companion.mavlink import layout

__all__ = ["summarize_flight", "format_combined", "tlog_clock_map"]

TIME_BASE = ("vehicle clock, s (PX4's boot clock; the simulation clock in lockstep SITL; "
             "the TRUTH array's t_s)")


def tlog_clock_map(tlog, summary: dict):
    """(function logger t_log_s -> vehicle time s, description) for a read tlog, or
    (None, reason) when the tlog holds no vehicle-stamped state stream."""
    st = summary.get("state_stream", {})
    if not st.get("available"):
        return None, "no vehicle-stamped state stream (ODOMETRY / LOCAL_POSITION_NED) in the tlog"
    table = tlog.table(st["type"], *st["source"])
    stamp = "time_s" if "time_s" in table else "time_boot_s"
    t_log = np.asarray(table["t_log_s"], dtype=float)
    t_veh = np.maximum.accumulate(np.asarray(table[stamp], dtype=float))
    order = np.argsort(t_log, kind="stable")
    t_log, t_veh = t_log[order], t_veh[order]
    off = t_veh - t_log
    ratio = ((t_veh[-1] - t_veh[0]) / (t_log[-1] - t_log[0])) if t_log[-1] > t_log[0] else None

    def f(t):
        t = np.asarray(t, dtype=float)
        out = np.interp(t, t_log, t_veh)
        out = np.where(t < t_log[0], t + off[0], out)
        return np.where(t > t_log[-1], t + off[-1], out)

    desc = {"method": f"interpolation through {len(t_log)} {st['type']} (logger time, {st['stamp']}) pairs",
            "pairs": int(len(t_log)), "offset_median_s": _f(np.median(off)),
            "offset_p5_s": _f(np.percentile(off, 5)), "offset_p95_s": _f(np.percentile(off, 95)),
            "vehicle_to_logger_clock": _f(ratio)}
    return f, desc


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "median": None, "p95": None, "max": None}
    return {"n": int(x.size), "median": _f(np.median(x)), "p95": _f(np.percentile(x, 95)), "max": _f(x.max())}


def _err_stats(err: np.ndarray) -> dict:
    """RMSE and max of the norm of (N, 3) errors, m; per-axis RMSE."""
    err = np.asarray(err, dtype=float)
    ok = np.all(np.isfinite(err), axis=1)
    e = err[ok]
    if len(e) == 0:
        return {"n": 0, "rmse_m": None, "max_m": None, "rmse_axis_m": [None, None, None]}
    sq = np.sum(e * e, axis=1)
    return {"n": int(len(e)), "rmse_m": _f(math.sqrt(float(np.mean(sq)))), "max_m": _f(math.sqrt(float(sq.max()))),
            "rmse_axis_m": [_f(math.sqrt(float(np.mean(e[:, j] ** 2)))) for j in range(3)]}


def _interp_rows(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, k) values at times ``t`` by linear interpolation, NaN outside ``t_src``'s span."""
    order = np.argsort(t_src, kind="stable")
    ts, vs = t_src[order], v_src[order]
    out = np.stack([np.interp(t, ts, vs[:, j]) for j in range(vs.shape[1])], axis=1)
    out[(t < ts[0]) | (t > ts[-1])] = np.nan
    return out


def _sanm_link(tl, ul) -> dict:
    """The SANM arrays of a tlog (sent) matched with a ULog's (received by PX4)."""
    a = tl.table(SANM_KEY)
    b = ul.table(SANM_KEY)
    if len(a) == 0 or len(b) == 0:
        return {"available": False, "reason": "the SANM array is not in both logs"}
    key_a = {int(round(float(t) * 1e6)): i for i, t in enumerate(np.asarray(a["t_s"], dtype=np.float32).astype(float))}
    tb = np.asarray(b["t_s"], dtype=np.float32).astype(float)
    rb = np.asarray(b["time_s"], dtype=float)
    delay, matched = [], 0
    seen = set()
    for t, r in zip(tb, rb, strict=False):
        k = int(round(t * 1e6))
        if k in key_a and k not in seen:
            seen.add(k)
            matched += 1
            delay.append(r - t)
    return {"available": True, "sent_in_tlog": len(a), "in_ulog": len(b), "matched": matched,
            "not_in_ulog": len(key_a) - matched, "only_in_ulog": len(b) - matched,
            "loop_delay_s": _stats(np.array(delay)),
            "loop_delay": "PX4's receipt of the array (debug_array timestamp) minus the stamp of the state "
                          "the step used (t_s): sample -> daemon -> PX4, on PX4's clock"}


def _against_truth(truth, sanm, pos_t: np.ndarray | None, pos_x: np.ndarray | None, pos_src: str) -> dict:
    if truth is None or len(truth) == 0:
        return {"available": False, "reason": "no TRUTH array (give the simulator's truth log with --truth)"}
    tt = np.asarray(truth["t_s"], dtype=float)
    xt = np.asarray(truth["x_ned_m"], dtype=float)
    out: dict[str, Any] = {"available": True, "truth_rows": int(len(tt)),
                           "t_first_s": _f(tt.min()), "t_last_s": _f(tt.max())}
    spans = [np.asarray(sanm["t_s"], dtype=float)] if sanm is not None and len(sanm) else []
    if pos_t is not None and len(pos_t):
        spans.append(np.asarray(pos_t, dtype=float))
    if spans:
        lo, hi = min(x.min() for x in spans), max(x.max() for x in spans)
        # the truth log's clock must be the vehicle's: most of its rows inside the flight's span
        out["truth_in_flight_span_frac"] = _f(np.mean((tt >= lo) & (tt <= hi)))
    order_t = np.argsort(tt, kind="stable")
    tt, xt = tt[order_t], xt[order_t]
    # the autopilot's local origin in the simulator's frame (truth_score.origin_offset_ned_m):
    # from the controller's first step (x_d + e_x), else from the first position estimate
    offset, offset_src = np.zeros(3), "none (no estimate inside the truth's span)"
    if sanm is not None and len(sanm):
        s_t = np.asarray(sanm["t_s"], dtype=float)
        s_x = np.asarray(sanm["x_d_ned_m"], dtype=float) + np.asarray(sanm["e_x_m"], dtype=float)
        o = np.argsort(s_t, kind="stable")
        offset, offset_src = origin_offset_ned_m(tt, xt, s_t[o], s_x[o]), "the controller's first step"
    elif pos_t is not None and len(pos_t):
        assert pos_x is not None  # given with pos_t (summarize_flight)
        o = np.argsort(pos_t, kind="stable")
        offset, offset_src = origin_offset_ned_m(tt, xt, pos_t[o], pos_x[o]), pos_src
    out["origin_offset_ned_m"] = [float(v) for v in offset]
    out["origin_offset_from"] = offset_src
    xt = xt - offset
    if sanm is not None and len(sanm):
        ts = np.asarray(sanm["t_s"], dtype=float)
        xd = _interp_rows(ts, np.asarray(sanm["x_d_ned_m"], dtype=float), tt)
        ex = _interp_rows(ts, np.asarray(sanm["e_x_m"], dtype=float), tt)
        true_err = xt - xd
        out["true_tracking_error"] = _err_stats(true_err)
        out["controller_view_minus_true"] = _err_stats(ex - true_err)
        phase = np.asarray(sanm["phase"], dtype=float)
        order = np.argsort(ts, kind="stable")
        idx = np.clip(np.searchsorted(ts[order], tt, side="right") - 1, 0, len(ts) - 1)
        ph = phase[order][idx]
        names = {int(c): n for n, c in layout.PHASE_CODES.items()}
        per = {}
        for code in dict.fromkeys(int(c) for c in ph[np.isfinite(ph)]):
            sel = (ph == code) & np.all(np.isfinite(true_err), axis=1)
            if np.any(sel):
                per[names.get(code, f"phase{code}")] = _err_stats(true_err[sel])
        out["true_tracking_error_per_phase"] = per
    else:
        out["true_tracking_error"] = None
    if pos_t is not None and len(pos_t):
        assert pos_x is not None  # given with pos_t (summarize_flight)
        xe = _interp_rows(pos_t, pos_x, tt)
        out["position_estimate_error"] = {**_err_stats(xe - xt), "estimate": pos_src}
    else:
        out["position_estimate_error"] = None
    return out


def _read(path: str, gap_factor: float):
    log: Tlog | ULogFlight
    if is_ulog(path):
        log = read_ulog(path)
        return log, summarize_ulog(log, gap_factor)
    log = read_tlog(path)
    s = summarize(log, gap_factor)
    s["format"] = "tlog"
    return log, s


def _find_truth(truth: str | None, logs: list) -> tuple[Any, str | None]:
    """The TRUTH table and its file: from the truth tlog if given (NotATlogError if it has
    none), else the first of the flight's logs that has one; (None, None) if none does."""
    if truth:
        tl = read_tlog(truth)
        table = tl.table(TRUTH_KEY)
        if len(table) == 0:
            raise NotATlogError(f"{truth}: no DEBUG_FLOAT_ARRAY 'TRUTH' in this tlog (not a truth log)")
        return table, tl.path
    for log, _ in logs:
        t = log.table(TRUTH_KEY)
        if len(t):
            return t, log.path
    return None, None


def summarize_flight(paths: Sequence[str], truth: str | None = None, gap_factor: float = 3.0) -> dict:
    """Summaries of one flight's logs, aligned on the vehicle's clock (module docstring).

    Args:
        paths: tlog and/or ULog files of one flight.
        truth: the simulator's truth tlog (TRUTH arrays); else TRUTH rows found in the
            given logs are used.

    Raises:
        NotATlogError: a file is not a log.
    """
    logs = [_read(os.fspath(p), gap_factor) for p in paths]
    tlogs = [(lg, s) for lg, s in logs if s.get("format") == "tlog"]
    ulogs = [(lg, s) for lg, s in logs if s.get("format") == "ulog"]
    alignment: dict[str, Any] = {"time_base": TIME_BASE, "logs": []}
    timeline = []
    fmap: Callable[[float], float] | None
    for log, s in logs:
        if s["format"] == "ulog":
            entry = {"file": log.path, "format": "ulog", "method": "timestamps are the vehicle's clock"}
            t0 = log.t0_us * 1e-6 if log.t0_us is not None else 0.0
            fmap = lambda t_rel, t0=t0: t0 + t_rel   # noqa: E731
        else:
            f, desc = tlog_clock_map(log, s)
            entry = {"file": log.path, "format": "tlog", **(desc if isinstance(desc, dict) else {"method": desc})}
            first = log.records[0].t_log_us * 1e-6 if log.records else 0.0
            fmap = (lambda t_rel, f=f, first=first: float(f(first + t_rel))) if f else None
        alignment["logs"].append(entry)
        if fmap is None:
            continue
        for m in s.get("modes", []):
            timeline.append({"t_vehicle_s": _f(fmap(m["t_rel_s"])), "log": os.path.basename(log.path),
                             "event": f"{'ARMED' if m['armed'] else 'disarmed'} {m['mode']}"})
        for t in s.get("statustext", []):
            timeline.append({"t_vehicle_s": _f(fmap(t["t_rel_s"])), "log": os.path.basename(log.path),
                             "event": f"{t['severity']} {t['text']}"})
    timeline.sort(key=lambda e: (e["t_vehicle_s"] is None, e["t_vehicle_s"] or 0.0))
    if tlogs and ulogs:
        alignment["sanm_link"] = _sanm_link(tlogs[0][0], ulogs[0][0])
    truth_table, truth_src = _find_truth(truth, logs)
    sanm = None
    for log, _ in ulogs + tlogs:         # the array as PX4 logged it, else as the daemon sent it
        t = log.table(SANM_KEY)
        if len(t):
            sanm = t
            break
    pos_t = pos_x = None
    pos_src = ""
    if ulogs and len(ulogs[0][0].table("vehicle_local_position")):
        p = ulogs[0][0].table("vehicle_local_position")
        pos_t = np.asarray(p["time_s"], dtype=float)
        pos_x = np.stack([np.asarray(p[a], dtype=float) for a in ("x_m", "y_m", "z_m")], axis=1)
        pos_src = f"vehicle_local_position ({os.path.basename(ulogs[0][0].path)})"
    elif tlogs and tlogs[0][1]["state_stream"].get("available"):
        st = tlogs[0][1]["state_stream"]
        p = tlogs[0][0].table(st["type"], *st["source"])
        stamp = "time_s" if "time_s" in p else "time_boot_s"
        pos_t = np.asarray(p[stamp], dtype=float)
        pos_x = np.stack([np.asarray(p[a], dtype=float) for a in ("x_m", "y_m", "z_m")], axis=1)
        pos_src = f"{st['type']} ({os.path.basename(tlogs[0][0].path)})"
    against = _against_truth(truth_table, sanm, pos_t, pos_x, pos_src)
    if against.get("available"):
        against["truth_log"] = truth_src
    return {"files": [s for _, s in logs], "alignment": alignment, "timeline": timeline[:1000],
            "against_truth": against}


def format_combined(c: dict) -> str:
    """The combined summary as text: each log's summary, then alignment and truth."""
    L: list[str] = []
    for s in c["files"]:
        L.append("=" * 100)
        L.append(format_ulog_summary(s) if s.get("format") == "ulog" else format_summary(s))
    L.append("=" * 100)
    a = c["alignment"]
    L.append(f"one flight, {len(c['files'])} log(s), aligned on the {a['time_base']}")
    for e in a["logs"]:
        line = f"  {os.path.basename(e['file'])} ({e['format']}): {e['method']}"
        if e.get("offset_median_s") is not None:
            line += (f"; vehicle - logger offset median {e['offset_median_s']:.6f} s "
                     f"(p5 {e['offset_p5_s']:.6f}, p95 {e['offset_p95_s']:.6f})")
        L.append(line)
    lk = a.get("sanm_link")
    if lk:
        if lk["available"]:
            d = lk["loop_delay_s"]
            L.append(f"  SANM arrays: {lk['sent_in_tlog']} sent (tlog), {lk['in_ulog']} in PX4's log, "
                     f"{lk['matched']} matched by t_s, {lk['not_in_ulog']} sent but not in PX4's log")
            L.append(f"  loop delay state sample -> PX4 received the answer: median {_n(d['median'], '{:.4f}')} s, "
                     f"p95 {_n(d['p95'], '{:.4f}')} s, max {_n(d['max'], '{:.4f}')} s")
        else:
            L.append(f"  SANM arrays: {lk['reason']}")
    if c["timeline"]:
        L.append("timeline (vehicle clock, s)")
        for e in c["timeline"][:40]:
            L.append(f"  {_n(e['t_vehicle_s'], '{:10.3f}')}  {e['log']:<24} {e['event']}")
    t = c["against_truth"]
    L.append("")
    if not t["available"]:
        L.append(f"against truth  not available: {t['reason']}")
        return "\n".join(L)
    L.append(f"against truth ({os.path.basename(t['truth_log'])}: {t['truth_rows']} rows, "
             f"t {t['t_first_s']:.3f} .. {t['t_last_s']:.3f} s)")
    off = t.get("origin_offset_ned_m")
    if off is not None:
        L.append(f"  truth shifted into the autopilot's local frame: its origin is {off[0]:+.3f}, {off[1]:+.3f}, "
                 f"{off[2]:+.3f} m NED from the simulator's (measured at {t['origin_offset_from']})")
    frac = t.get("truth_in_flight_span_frac")
    if frac is not None and frac < 0.5:
        L.append(f"  WARNING: only {frac:.0%} of the truth rows fall inside the flight's span on the vehicle "
                 "clock: the truth log is not on the vehicle's clock (or is of another flight)")
    te = t.get("true_tracking_error")
    if te:
        L.append(f"  true tracking error |x_true - x_d|: RMSE {_n(te['rmse_m'], '{:.4f}')} m, "
                 f"max {_n(te['max_m'], '{:.4f}')} m "
                 f"({te['n']} truth rows)")
        for name, m in t.get("true_tracking_error_per_phase", {}).items():
            L.append(f"    {name:<12} RMSE {_n(m['rmse_m'], '{:.4f}')} m, max {_n(m['max_m'], '{:.4f}')} m ({m['n']})")
        cv = t["controller_view_minus_true"]
        L.append(f"  controller's e_x minus the true error: RMSE {_n(cv['rmse_m'], '{:.4f}')} m, "
                 f"max {_n(cv['max_m'], '{:.4f}')} m")
    pe = t.get("position_estimate_error")
    if pe:
        L.append(f"  position estimate ({pe['estimate']}) minus truth: RMSE {_n(pe['rmse_m'], '{:.4f}')} m, "
                 f"max {_n(pe['max_m'], '{:.4f}')} m")
    return "\n".join(L)
