"""What happened in a flight, from its tlog: :func:`summarize` (a JSON-ready dict) and
:func:`format_summary` (the text ``sanm-companion log summary`` prints).

The summary streams: records are read one at a time (:func:`summarize_file`) and
every number is kept as running sums, counts, a first/last value, a bounded window or
a histogram of integer values; nothing grows with the length of the flight except
lists of events (mode changes, STATUSTEXT, commands, gaps), which are capped at
:data:`MAX_EVENTS` each (the counts stay exact). Medians and percentiles are exact:
they come from histograms of integer stamp steps (us, ms) and latencies (ns).

Definitions (times in s; ``t_rel_s`` is the logger's elapsed time since the first
record, see :mod:`sanm_companion.logs.reader`):

* **Vehicle**: the source of HEARTBEATs with a real autopilot (not
  MAV_AUTOPILOT_INVALID) and a vehicle type (not GCS, not onboard controller).
  **Companion**: the source of the first SANM array or setpoint (SET_ACTUATOR_CONTROL_TARGET
  or SET_ATTITUDE_TARGET), else of an MAV_TYPE_ONBOARD_CONTROLLER heartbeat.
* **Rates**: per message type and source, ``(n - 1) / (t_last - t_first)`` on the
  logger clock; the rate of a type is the sum over its sources.
* **State stream**: the vehicle's ODOMETRY (LOCAL_POSITION_NED if there is none),
  stamped by the vehicle (``time_usec`` / ``time_boot_ms``); without an identified
  vehicle, the source with the most states. Nominal period = median of the positive
  stamp steps; a **gap** is a step longer than ``gap_factor`` (3) nominal periods.
* **Modes**: every change of (armed, custom_mode) in the vehicle's HEARTBEATs; PX4
  custom_mode ``main << 16 | sub << 24`` decoded to names (``AUTO.LAND``).
* **Tracking**: from the SANM array (one row per control step): ``e_x = x - x_d``
  as the controller used it, attitude angle ``2 asin(sqrt(psi_R / 2))`` (the angle of
  ``R_c^T R``, since ``psi_R = 1 - cos(angle)``), saturation flags; metrics per flight
  phase (SANM ``phase`` code) with the definitions of :mod:`sanm_companion.metrics`
  (running sums here; the same numbers).
* **Estimates**: every field of the last SANM row that is not a per-step tracking or
  command quantity (driven by ``layout.SANM_FIELDS``: a field added to the layout is
  reported without a change here), against the simulator's truth where logged.
* **Setpoints**: the companion's SET_ACTUATOR_CONTROL_TARGET (``--output motors|controls``)
  or SET_ATTITUDE_TARGET (``rates|attitude``), whichever it sent first. When their
  stamp echoes state stamps (the project's codec does: ``time_usec``, or ``time_boot_ms``
  = the state's stamp in whole ms), a setpoint answers the state with the same stamp
  (within the last :data:`MATCH_WINDOW` states); otherwise
  it answers the last state before it in the file. A state is **late** if its first
  answer is written after the next state, **missing** if it is never answered (the
  last state is not judged). Latency is the logger-clock delay from the state's record
  to its first answer. Only states from the last one before the first setpoint up to
  the last setpoint are judged (before and after streaming no setpoint is due).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable
from typing import Any

import numpy as np

from sanm_companion.logs.reader import Record, Tlog, c_string, dfa_key, message_name, stream_tlog
from sanm_companion.mavlink import layout
from sanm_companion.mavlink.codec import px4_mode_name as name_of

__all__ = ["summarize", "summarize_file", "summarize_records", "format_summary", "px4_mode_name",
           "attitude_angle_from_psi_rad", "estimate_fields", "MAX_EVENTS", "MATCH_WINDOW"]

MAX_EVENTS = 1000          # events listed per kind (modes, STATUSTEXT, commands, gaps)
MATCH_WINDOW = 4096        # states a setpoint's echoed stamp is looked up in
_SEVERITY = ["EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"]
_MAV_AUTOPILOT_INVALID = 8
_MAV_AUTOPILOT_PX4 = 12
_MAV_TYPE_GCS = 6
_MAV_TYPE_ONBOARD_CONTROLLER = 18
_SAFETY_ARMED = 128
_CUSTOM_MODE_ENABLED = 1
SANM_KEY = "DEBUG_FLOAT_ARRAY.SANM"
TRUTH_KEY = "DEBUG_FLOAT_ARRAY.TRUTH"

_ID_HEARTBEAT, _ID_LPN, _ID_ODOMETRY, _ID_SACT, _ID_DFA = 0, 32, 331, 139, 350
_ID_SAT = 82               # SET_ATTITUDE_TARGET: time_boot_ms (uint32) first
_SETPOINT_TYPES = {_ID_SACT: "SET_ACTUATOR_CONTROL_TARGET", _ID_SAT: "SET_ATTITUDE_TARGET"}
_ID_COMMAND_LONG, _ID_COMMAND_ACK, _ID_STATUSTEXT = 76, 77, 253
_Q = struct.Struct("<Q")
_I = struct.Struct("<I")
_DFA = struct.Struct("<QH10s58f")
_DFA_HEAD = struct.Struct("<QH10s")

# SANM fields that are per-step tracking / command quantities, not estimates
_NOT_ESTIMATES = frozenset({
    "t_s", "x_d_ned_m", "v_d_ned_m_s", "e_x_m", "e_v_m_s", "e_R", "e_Omega_rad_s", "F_d_ned_N",
    "M_d_frd_Nm", "f_d_N", "f_achieved_N", "M_achieved_frd_Nm", "motor_cmd", "saturated",
    "controller", "phase", "dt_s", "psi_R",
})


def estimate_fields() -> list[str]:
    """Names of the SANM array fields the summary reports as estimates (layout order)."""
    return [name for name, _, _ in layout.SANM_FIELDS if name not in _NOT_ESTIMATES]


def px4_mode_name(custom_mode: int) -> str:
    """PX4 custom_mode word -> ``"OFFBOARD"``, ``"AUTO.LAND"``, or ``"mode(main,sub)"``."""

    return name_of((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def attitude_angle_from_psi_rad(psi_R: np.ndarray) -> np.ndarray:
    """Angle of ``R_c^T R`` from ``psi_R = 0.5 tr(I - R_c^T R) = 1 - cos(angle)``, rad.

    ``2 asin(sqrt(psi/2))`` keeps precision for small angles. Shape as ``psi_R``.
    """
    p = np.clip(np.asarray(psi_R, dtype=float), 0.0, 2.0)
    return 2.0 * np.arcsin(np.sqrt(p / 2.0))


def _att_deg(psi: float) -> float:
    """Scalar :func:`attitude_angle_from_psi_rad` in degrees (NaN stays NaN)."""
    if psi != psi:
        return psi
    p = 0.0 if psi < 0.0 else 2.0 if psi > 2.0 else psi
    return math.degrees(2.0 * math.asin(math.sqrt(p / 2.0)))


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


def _pad(payload: bytes, size: int) -> bytes:
    n = len(payload)
    if n < size:
        return payload + bytes(size - n)
    return payload if n == size else payload[:size]


def counter_quantile(counts: Counter, q: float) -> float | None:
    """The ``q`` quantile (0..1) of the values counted in ``counts``, interpolated
    linearly between order statistics (``numpy.percentile``'s default)."""
    total = sum(counts.values())
    if total == 0:
        return None
    h = (total - 1) * q
    lo = math.floor(h)
    keys = sorted(counts)
    # value at order statistic k (0-based)
    def at(k):
        c = 0
        for v in keys:
            c += counts[v]
            if c > k:
                return v
        return keys[-1]
    vlo = at(lo)
    if h == lo:
        return float(vlo)
    vhi = at(lo + 1)
    return float(vlo + (h - lo) * (vhi - vlo))


# ------------------------------------------------------------------------- streaming pieces
class _Metrics:
    """Running :func:`sanm_companion.metrics.tracking_metrics` over samples."""

    __slots__ = ("n", "t0", "t1", "s_sq", "mx_sq", "s_ax", "s_ay", "s_az", "s_att2", "mx_att",
                 "n_sat", "nan_sq", "nan_att")

    def __init__(self):
        self.n = 0
        self.t0 = self.t1 = math.nan
        self.s_sq = self.s_ax = self.s_ay = self.s_az = self.s_att2 = 0.0
        self.mx_sq = self.mx_att = -math.inf
        self.n_sat = 0
        self.nan_sq = self.nan_att = False

    def add(self, t, ex, ey, ez, att_deg, sat):
        if self.n == 0:
            self.t0 = t
        self.t1 = t
        self.n += 1
        ax, ay, az = ex * ex, ey * ey, ez * ez
        sq = ax + ay + az
        self.s_sq += sq
        self.s_ax += ax
        self.s_ay += ay
        self.s_az += az
        if sq > self.mx_sq:
            self.mx_sq = sq
        elif sq != sq:
            self.nan_sq = True
        self.s_att2 += att_deg * att_deg
        if att_deg > self.mx_att:
            self.mx_att = att_deg
        elif att_deg != att_deg:
            self.nan_att = True
        if sat != 0.0:
            self.n_sat += 1

    def as_dict(self) -> dict:
        n = self.n
        nan = math.nan
        if n == 0:
            return {"n_samples": 0, "t_start_s": nan, "t_end_s": nan, "rmse_pos_m": nan,
                    "max_pos_err_m": nan, "rmse_pos_axis_m": [nan, nan, nan], "rmse_att_deg": nan,
                    "max_att_deg": nan, "saturation_frac": nan}
        return {
            "n_samples": n, "t_start_s": self.t0, "t_end_s": self.t1,
            "rmse_pos_m": math.sqrt(self.s_sq / n) if self.s_sq == self.s_sq else nan,
            "max_pos_err_m": nan if self.nan_sq else math.sqrt(self.mx_sq),
            "rmse_pos_axis_m": [math.sqrt(v / n) if v == v else nan for v in (self.s_ax, self.s_ay, self.s_az)],
            "rmse_att_deg": math.sqrt(self.s_att2 / n) if self.s_att2 == self.s_att2 else nan,
            "max_att_deg": nan if self.nan_att else self.mx_att,
            "saturation_frac": self.n_sat / n,
        }


class _Tracking:
    """SANM rows of one source: metrics overall and per phase, the last row."""

    def __init__(self) -> None:
        off = {name: (k, n) for name, (k, n) in _sanm_offsets().items()}
        self.i_t = off["t_s"][0]
        self.i_ex = off["e_x_m"][0]
        self.i_psi = off["psi_R"][0]
        self.i_sat = off["saturated"][0]
        self.i_phase = off["phase"][0]
        self.i_ctrl = off["controller"][0]
        self.overall = _Metrics()
        self.per_phase: dict[int, _Metrics] = {}
        self.controllers: set[int] = set()
        self.last: tuple | None = None
        self.n = 0

    def add(self, data: tuple) -> None:
        self.n += 1
        self.last = data
        t = data[self.i_t]
        k = self.i_ex
        ex, ey, ez = data[k], data[k + 1], data[k + 2]
        att = _att_deg(data[self.i_psi])
        sat = data[self.i_sat]
        self.overall.add(t, ex, ey, ez, att, sat)
        ph = data[self.i_phase]
        if ph == ph and abs(ph) < 1e9:
            m = self.per_phase.get(int(ph))
            if m is None:
                m = self.per_phase[int(ph)] = _Metrics()
            m.add(t, ex, ey, ez, att, sat)
        c = data[self.i_ctrl]
        if c == c and abs(c) < 1e9:
            self.controllers.add(int(c))


_SANM_OFF = None


def _sanm_offsets():
    global _SANM_OFF
    if _SANM_OFF is None:
        out, k = {}, 0
        for name, n, _ in layout.SANM_FIELDS:
            out[name] = (k, n)
            k += n
        _SANM_OFF = out
    return _SANM_OFF


class _Matcher:
    """Which states got a setpoint, as the setpoints stream by (module docstring).

    ``echo``: a setpoint answers the state whose stamp it carries (looked up among the
    last ``window`` states); otherwise it answers the latest state. States are numbered
    k = 0, 1, ... in file order.
    """

    def __init__(self, echo: bool, window: int):
        self.echo = echo
        self.window = window if echo else 1
        self.div = 1                                      # state stamp units per setpoint stamp unit
        self.n_states = 0
        self.pending: dict[int, tuple[float, int]] = {}   # unanswered k -> (t_rel, stamp)
        self.by_stamp: dict[int, int] = {}                # stamp -> first k with it (recent)
        self.k0: int | None = None                        # first judged state
        self.k_tail = 0                                   # states before the last setpoint
        self.answered = 0                                 # first answers to states k >= k0
        self.late = 0
        self.late_at: list[tuple[int, float]] = []
        self.missing_at: list[tuple[int, float]] = []
        self.latency_ns: Counter = Counter()
        self._last_latency: tuple[int, int] | None = None   # (k, ns) of the newest state
        self.n_sps = 0
        self.echoed = 0

    def state(self, t_rel: float, stamp: int) -> None:
        k = self.n_states
        self.n_states += 1
        if self._last_latency is not None:
            self.latency_ns[self._last_latency[1]] += 1
            self._last_latency = None
        self.pending[k] = (t_rel, stamp)
        if self.echo:
            bs = self.by_stamp
            if self.div != 1:
                stamp //= self.div
            if stamp not in bs:
                bs[stamp] = k
                if len(bs) > 2 * self.window:
                    del bs[next(iter(bs))]
        while len(self.pending) > self.window:
            kk = next(iter(self.pending))
            t, _ = self.pending.pop(kk)
            self._missed(kk, t)

    def coarsen(self, div: int) -> None:
        """Key states by ``stamp // div`` from now on (setpoints echo ms of a us stamp)."""
        if div == self.div:
            return
        rekeyed: dict[int, int] = {}
        for st, k in self.by_stamp.items():
            rekeyed.setdefault(st // div, k)
        self.by_stamp, self.div = rekeyed, div

    def _missed(self, k: int, t_rel: float) -> None:
        if self.k0 is not None and k >= self.k0 and len(self.missing_at) < _LISTED:
            self.missing_at.append((k, t_rel))

    def setpoint(self, t_rel: float, stamp: int) -> None:
        self.n_sps += 1
        if self.k0 is None:
            self.k0 = max(self.n_states - 1, 0)
        self.k_tail = self.n_states
        if self.echo:
            k = self.by_stamp.get(stamp)
            if k is None:
                return
            self.echoed += 1
        else:
            k = self.n_states - 1
        entry = self.pending.pop(k, None) if k is not None and k >= 0 else None
        if entry is None:
            return
        t_state = entry[0]
        ns = int(round((t_rel - t_state) * 1e9))
        if k == self.n_states - 1:
            self._last_latency = (k, ns)
        else:
            self.latency_ns[ns] += 1
        if k >= self.k0:
            self.answered += 1
            if k < self.n_states - 1:
                self.late += 1
                self.late_at.append((k, t_state))
                if len(self.late_at) > 4 * _LISTED:
                    self.late_at = sorted(self.late_at)[:_LISTED]

    def result(self) -> dict:
        n = self.n_states - 1            # the last state has no next state
        k0 = self.k0 if self.k0 is not None else 0
        hi = min(self.k_tail, n)
        judged = max(0, hi - k0)
        answered = self.answered
        last = self.n_states - 1
        if last >= 0 and last not in self.pending and k0 <= last < self.k_tail:
            answered -= 1                # the last state is not judged
        missing_at = list(self.missing_at)
        for k, (t, _) in self.pending.items():
            if len(missing_at) >= _LISTED:
                break
            if k >= k0:
                missing_at.append((k, t))
        missing_at = [(k, t) for k, t in missing_at if k < hi][:_LISTED]
        lat = self.latency_ns
        return {
            "states_judged": judged, "late": self.late, "missing": judged - answered,
            "late_t_rel_s": [_f(t) for _, t in sorted(self.late_at)[:_LISTED]],
            "missing_t_rel_s": [_f(t) for _, t in missing_at],
            "latency_median_s": _ns(counter_quantile(lat, 0.5)),
            "latency_p99_s": _ns(counter_quantile(lat, 0.99)),
            "latency_max_s": _ns(max(lat) if lat else None),
        }


_LISTED = 20


def _ns(x):
    return None if x is None else _f(x * 1e-9)


class _StateStream:
    """One source's ODOMETRY or LOCAL_POSITION_NED stream (stamps in integer units)."""

    first: int                                   # the first stamp; the first add() sets it
    last: int                                    # the newest stamp; every add() sets it

    def __init__(self, key: str, stamp: str, scale: float, source: tuple[int, int], gap_factor: float):
        self.key, self.stamp, self.scale, self.source = key, stamp, scale, source
        self.gap_factor = gap_factor
        self.n = 0
        self.t_rel_first = self.t_rel_last = 0.0
        self.non_monotonic = 0
        self.steps: Counter = Counter()          # positive stamp steps, stamp units
        self.candidates: list[tuple[int, int, float]] = []   # (step, stamp before, t_rel before)
        self._threshold = 0.0                    # candidate threshold (stamp units)
        self._next_update = 16
        self.echo = _Matcher(True, MATCH_WINDOW)
        self.order = _Matcher(False, 1)

    def add(self, stamp: int, t_rel: float) -> None:
        if self.n == 0:
            self.first = stamp
            self.t_rel_first = t_rel
        else:
            d = stamp - self.last
            if d <= 0:
                self.non_monotonic += 1
            else:
                self.steps[d] += 1
                if d > self._threshold:
                    self.candidates.append((d, self.last, self.t_rel_last))
                if self.n >= self._next_update:
                    self._update_threshold()
        self.n += 1
        self.last = stamp
        self.t_rel_last = t_rel
        self.echo.state(t_rel, stamp)
        self.order.state(t_rel, stamp)

    def _update_threshold(self) -> None:
        """Candidates for gaps: steps above half the gap threshold of the median so far."""
        self._next_update = self.n * 2 if self.n < 4096 else self.n + 4096
        med = counter_quantile(self.steps, 0.5)
        if med is None:
            return
        self._threshold = 0.5 * self.gap_factor * med
        if len(self.candidates) > 4 * MAX_EVENTS:
            self.candidates = [c for c in self.candidates if c[0] > self._threshold]

    def setpoint_stamp_ms(self, ms: bool) -> None:
        """Setpoints echo the state stamp in whole ms (SET_ATTITUDE_TARGET time_boot_ms)."""
        if ms and self.key == "ODOMETRY":
            self.echo.coarsen(1000)

    def setpoint(self, t_rel: float, stamp: int) -> None:
        self.echo.setpoint(t_rel, stamp)
        self.order.setpoint(t_rel, stamp)

    def result(self) -> dict:
        sc = self.scale
        out: dict[str, Any] = {
            "available": True, "type": self.key, "stamp": self.stamp, "source": list(self.source),
            "n": self.n, "t_first_vehicle_s": _f(self.first * sc), "t_last_vehicle_s": _f(self.last * sc),
            "non_monotonic": self.non_monotonic,
        }
        span_log = self.t_rel_last - self.t_rel_first
        out["vehicle_to_logger_clock"] = _f((self.last - self.first) * sc / span_log) if span_log > 0 else None
        if not self.steps:
            out.update(nominal_period_s=None, rate_hz=None, gaps=[], n_gaps=0, longest_gap_s=None)
            return out
        period = counter_quantile(self.steps, 0.5)
        assert period is not None  # steps is not empty
        thr = self.gap_factor * period
        n_gaps = sum(c for d, c in self.steps.items() if d > thr)
        gaps = [c for c in self.candidates if c[0] > thr][:MAX_EVENTS]
        longest = max(self.steps)
        out.update(
            nominal_period_s=period * sc, rate_hz=1.0 / (period * sc), gap_threshold_s=thr * sc,
            gaps=[{"t_vehicle_s": _f(s * sc), "t_rel_s": _f(tr), "duration_s": _f(d * sc),
                   "missing_states": int(round(d / period)) - 1} for d, s, tr in gaps],
            n_gaps=n_gaps, longest_gap_s=_f(longest * sc) if n_gaps else None,
        )
        return out


class _Summarizer:
    """Everything :func:`summarize` reports, accumulated one record at a time."""

    def __init__(self, gap_factor: float):
        self.gap_factor = gap_factor
        self.per: dict[tuple[int, int, int], list] = {}     # (sys, comp, id) -> [n, t0, t1]
        self.source_order: dict[tuple[int, int], None] = {}
        self.first_hb: dict[tuple[int, int], tuple[int, int]] = {}   # source -> (type, autopilot)
        self.mode_changes: dict[tuple[int, int], list] = {}
        self.mode_prev: dict[tuple[int, int], tuple] = {}
        self.arrays: Counter = Counter()
        self.companion: tuple[int, int] | None = None
        self.onboard: tuple[int, int] | None = None
        self.streams: dict[tuple[int, int, int], _StateStream] = {}
        self.tracking = _Tracking()
        self.truth_payload: bytes | None = None
        self.sp_n = 0
        self.sp_type: int | None = None                    # message id of the setpoints counted
        self.sp_first = self.sp_last = 0.0
        self.sp_prev_t: float | None = None
        self.sp_intervals: Counter = Counter()             # ns
        self.sp_stamp_min = math.inf
        self.sp_stamp_max = -math.inf
        self.statustext: list[dict] = []
        self.statustext_n = 0
        self._open_chunks: dict[tuple, dict] = {}
        self.commands: list[dict] = []
        self.commands_n = 0
        self._pending_cmd: dict[int, dict] = {}
        self.n_records = 0

    # -- per record ---------------------------------------------------------------------
    def add(self, r: Record) -> None:
        self.n_records += 1
        mid = r.msg_id
        src = (r.src_system, r.src_component)
        t = r.t_rel_s
        key = (src[0], src[1], mid if r.known else -mid - 1)
        e = self.per.get(key)
        if e is None:
            self.per[key] = [1, t, t]
            self.source_order.setdefault(src, None)
        else:
            e[0] += 1
            e[2] = t
        if not r.known:
            return
        if mid in (_ID_ODOMETRY, _ID_LPN):
            self._state(r, src, mid, t)
        elif mid in (_ID_SACT, _ID_SAT):
            if self.companion is None:
                self.companion = src
            if src == self.companion:
                if self.sp_type is None:
                    self._first_setpoint_type(mid)
                if mid == self.sp_type:
                    self._setpoint(r, t)
        elif mid == _ID_DFA:
            self._dfa(r, src)
        elif mid == _ID_HEARTBEAT:
            self._heartbeat(r, src, t)
        elif mid == _ID_STATUSTEXT:
            self._statustext(r, src, t)
        elif mid in (_ID_COMMAND_LONG, _ID_COMMAND_ACK):
            self._command(r, src, t)

    def _state(self, r: Record, src, mid: int, t: float) -> None:
        payload = r.payload
        stamp = _Q.unpack_from(_pad(payload, 8))[0] if mid == _ID_ODOMETRY else _I.unpack_from(_pad(payload, 4))[0]
        key = (src[0], src[1], mid)
        s = self.streams.get(key)
        if s is None:
            if mid == _ID_ODOMETRY:
                s = _StateStream("ODOMETRY", "time_usec", 1e-6, src, self.gap_factor)
            else:
                s = _StateStream("LOCAL_POSITION_NED", "time_boot_ms", 1e-3, src, self.gap_factor)
            if self.sp_type is not None:
                s.setpoint_stamp_ms(self.sp_type == _ID_SAT)
            self.streams[key] = s
        s.add(stamp, t)

    def _first_setpoint_type(self, mid: int) -> None:
        self.sp_type = mid
        for s in self.streams.values():
            s.setpoint_stamp_ms(mid == _ID_SAT)

    def _setpoint(self, r: Record, t: float) -> None:
        if self.sp_type == _ID_SAT:
            stamp = _I.unpack_from(_pad(r.payload, 4))[0]
        else:
            stamp = _Q.unpack_from(_pad(r.payload, 8))[0]
        if self.sp_n == 0:
            self.sp_first = t
        else:
            assert self.sp_prev_t is not None  # the first setpoint set it
            self.sp_intervals[int(round((t - self.sp_prev_t) * 1e9))] += 1
        self.sp_prev_t = t
        self.sp_last = t
        self.sp_n += 1
        if stamp < self.sp_stamp_min:
            self.sp_stamp_min = stamp
        if stamp > self.sp_stamp_max:
            self.sp_stamp_max = stamp
        for s in self.streams.values():
            s.setpoint(t, stamp)

    def _dfa(self, r: Record, src) -> None:
        payload = r.payload
        head = _DFA_HEAD.unpack_from(_pad(payload[:20], 20))
        name = head[2].split(b"\x00", 1)[0].decode("utf-8", "replace")
        aid = head[1]
        k = dfa_key(aid, name)
        if k == SANM_KEY:
            self.arrays["SANM"] += 1
            if self.companion is None:
                self.companion = src
            if src == self.companion:
                self.tracking.add(_DFA.unpack(_pad(payload, _DFA.size))[3:])
        elif k == TRUTH_KEY:
            self.arrays["TRUTH"] += 1
            self.truth_payload = payload          # unpacked at the end: only the last row is used
        else:
            self.arrays[f"{name}#{aid}"] += 1

    def _heartbeat(self, r: Record, src, t: float) -> None:
        m = r.msg
        if m is None:
            return
        if src not in self.first_hb:
            self.first_hb[src] = (m.type, m.autopilot)
            if m.type == _MAV_TYPE_ONBOARD_CONTROLLER and self.onboard is None:
                self.onboard = src
        typ, ap = self.first_hb[src]
        if ap == _MAV_AUTOPILOT_INVALID or typ in (_MAV_TYPE_GCS, _MAV_TYPE_ONBOARD_CONTROLLER):
            return
        armed = bool(m.base_mode & _SAFETY_ARMED)
        if m.autopilot == _MAV_AUTOPILOT_PX4 and m.base_mode & _CUSTOM_MODE_ENABLED:
            mode = px4_mode_name(m.custom_mode)
        else:
            mode = f"custom_mode {m.custom_mode}"
        cur = (armed, mode)
        if cur != self.mode_prev.get(src):
            self.mode_prev[src] = cur
            lst = self.mode_changes.setdefault(src, [])
            if len(lst) < MAX_EVENTS:
                lst.append({"t_rel_s": _f(t), "armed": armed, "mode": mode})

    def _statustext(self, r: Record, src, t: float) -> None:
        m = r.msg
        if m is None:
            return
        text = c_string(m.text)
        sev = _SEVERITY[m.severity] if 0 <= m.severity < len(_SEVERITY) else str(m.severity)
        tid = getattr(m, "id", 0)
        entry_key = (src[0], src[1], tid)
        if tid and entry_key in self._open_chunks and getattr(m, "chunk_seq", 0) > 0:
            self._open_chunks[entry_key]["text"] += text
            return
        self.statustext_n += 1
        e = {"t_rel_s": _f(t), "source": [src[0], src[1]], "severity": sev, "text": text}
        if len(self.statustext) < MAX_EVENTS:
            self.statustext.append(e)
        if tid:
            self._open_chunks[entry_key] = e
            if len(self._open_chunks) > 64:
                del self._open_chunks[next(iter(self._open_chunks))]

    def _command(self, r: Record, src, t: float) -> None:
        e: dict[str, Any] | None
        m = r.msg
        if m is None:
            return
        if r.msg_id == _ID_COMMAND_LONG:
            self.commands_n += 1
            e = {"t_rel_s": _f(t), "source": [src[0], src[1]], "command": _enum_name("MAV_CMD", m.command),
                 "params": [_f(getattr(m, f"param{i}")) for i in range(1, 8)], "result": None}
            if len(self.commands) < MAX_EVENTS:
                self.commands.append(e)
            self._pending_cmd[m.command] = e
        else:
            e = self._pending_cmd.pop(m.command, None)
            if e is not None:
                e["result"] = _enum_name("MAV_RESULT", m.result)

    # -- the end ------------------------------------------------------------------------
    def result(self, path: str, report, t_first_log_us: int | None, t_last_log_us: int | None,
               duration_s: float) -> dict:
        sources = []
        for src in self.source_order:
            n = sum(e[0] for k, e in self.per.items() if (k[0], k[1]) == src)
            s: dict[str, Any] = {"sysid": src[0], "compid": src[1], "messages": n}
            if src in self.first_hb:
                typ, ap = self.first_hb[src]
                s["type"] = _enum_name("MAV_TYPE", typ)
                s["autopilot"] = _enum_name("MAV_AUTOPILOT", ap)
            sources.append(s)
        vehicle = None
        for src in self.source_order:
            hb = self.first_hb.get(src)
            if hb is not None and hb[1] != _MAV_AUTOPILOT_INVALID \
                    and hb[0] not in (_MAV_TYPE_GCS, _MAV_TYPE_ONBOARD_CONTROLLER):
                vehicle = src
                break
        companion = self.companion or self.onboard
        counts: dict[str, int] = {}
        by_source: dict[str, dict] = {}
        rates: dict[str, float | None] = {}
        rows = []
        for (sy, co, mid), (n, t0, t1) in self.per.items():
            name = message_name(mid) if mid >= 0 else f"UNKNOWN_{-mid - 1}"
            rows.append((f"{sy}/{co}", name, n, t0, t1))
        for src_label, name, n, t0, t1 in sorted(rows):
            counts[name] = counts.get(name, 0) + n
            rate = (n - 1) / (t1 - t0) if n > 1 and t1 > t0 else None
            by_source.setdefault(src_label, {})[name] = {"count": n, "rate_hz": _f(rate)}
            if rate is not None:
                rates[name] = (rates.get(name) or 0.0) + rate
            else:
                rates.setdefault(name, None)
        stream = self._pick_stream(vehicle)
        states_info = stream.result() if stream else {
            "available": False, "reason": "no ODOMETRY or LOCAL_POSITION_NED in the log"}
        tracking, estimates = self._tracking_result()
        setpoints = self._setpoints_result(stream)
        cannot = []
        for name, d in (("state stream", states_info), ("tracking", tracking), ("setpoints", setpoints)):
            if not d.get("available", True):
                cannot.append(f"{name}: {d['reason']}")
        if vehicle is None:
            cannot.append("vehicle id / modes: no HEARTBEAT from an autopilot")
        if estimates.get("available") and estimates.get("truth") is None:
            cannot.append("estimates against truth: no DEBUG_FLOAT_ARRAY 'TRUTH' in the log")
        return {
            "file": path,
            "read": {**report.as_dict(), "damaged": report.damaged},
            "duration_s": _f(duration_s),
            "t_first_log_s": _f(t_first_log_us * 1e-6) if t_first_log_us is not None else None,
            "t_last_log_s": _f(t_last_log_us * 1e-6) if t_last_log_us is not None else None,
            "vehicle": list(vehicle) if vehicle else None,
            "companion": list(companion) if companion else None,
            "sources": sources,
            "messages": dict(sorted(counts.items())),
            "rates_hz": {k: _f(v) for k, v in sorted(rates.items())},
            "messages_by_source": by_source,
            "debug_float_arrays": dict(self.arrays),
            "state_stream": states_info,
            "modes": self.mode_changes.get(vehicle, []) if vehicle else [],
            "statustext": self.statustext, "statustext_n": self.statustext_n,
            "commands": self.commands, "commands_n": self.commands_n,
            "tracking": tracking,
            "estimates": estimates,
            "saturation_share": tracking["overall"]["saturation_frac"] if tracking.get("available") else None,
            "setpoints": setpoints,
            "cannot_compute": cannot,
        }

    def _pick_stream(self, vehicle) -> _StateStream | None:
        if not self.streams:
            return None
        if vehicle is not None:
            for mid in (_ID_ODOMETRY, _ID_LPN):
                s = self.streams.get((vehicle[0], vehicle[1], mid))
                if s is not None:
                    return s
            return None
        for mid in (_ID_ODOMETRY, _ID_LPN):
            cands = [s for k, s in self.streams.items() if k[2] == mid]
            if cands:
                return max(cands, key=lambda s: s.n)
        return None

    def _tracking_result(self) -> tuple[dict, dict]:
        tr = self.tracking
        if tr.n == 0:
            why = "no DEBUG_FLOAT_ARRAY 'SANM' (the companion's controller telemetry) in the log"
            return {"available": False, "reason": why}, {"available": False, "reason": why}
        names = {v: k for k, v in layout.CONTROLLER_CODES.items()}
        phase_names = {int(c): n for n, c in layout.PHASE_CODES.items()}
        tracking = {
            "available": True, "n_steps": tr.n,
            "controller": [names.get(c, f"code{c}") for c in sorted(tr.controllers)],
            "overall": _clean(tr.overall.as_dict()),
            "per_phase": {phase_names.get(c, f"phase{c}"): _clean(m.as_dict()) for c, m in tr.per_phase.items()},
            "attitude_error": "angle of R_c^T R from psi_R, deg",
        }
        assert tr.last is not None  # n > 0: add() set it
        last = layout.unpack(layout.SANM_ARRAY_ID, tr.last)
        est: dict[str, Any] = {"available": True, "t_s": _f(last["t_s"]), "fields": estimate_fields()}
        for name in est["fields"]:
            v = last[name]
            est[name] = _vec(v) if isinstance(v, np.ndarray) else _f(v)
        if self.truth_payload is not None:
            tru = layout.unpack(layout.TRUTH_ARRAY_ID, _DFA.unpack(_pad(self.truth_payload, _DFA.size))[3:])
            mass = float(tru["mass_kg"])
            J = np.asarray(tru["inertia_diag_kg_m2"], dtype=float)
            est["truth"] = {
                "t_s": _f(tru["t_s"]), "mass_kg": _f(mass), "inertia_diag_kg_m2": _vec(J),
                "force_dist_ned_N": _vec(tru["force_dist_ned_N"]),
                "moment_dist_frd_Nm": _vec(tru["moment_dist_frd_Nm"]),
                "dist_accel_ned_m_s2": _vec(np.asarray(tru["force_dist_ned_N"]) / mass),
                "dist_ang_accel_frd_rad_s2": _vec(np.asarray(tru["moment_dist_frd_Nm"]) / J),
            }
            if "m_bar_kg" in last:
                est["m_bar_error_kg"] = _vec(np.asarray(last["m_bar_kg"]) - mass)
            if "J_bar_kg_m2" in last:
                est["J_bar_error_kg_m2"] = _vec(np.asarray(last["J_bar_kg_m2"]) - J)
        else:
            est["truth"] = None
        return tracking, est

    def _setpoints_result(self, stream: _StateStream | None) -> dict:
        if self.sp_n == 0:
            return {"available": False,
                    "reason": "no SET_ACTUATOR_CONTROL_TARGET or SET_ATTITUDE_TARGET in the log"}
        n = self.sp_n
        comp = self.companion
        # a counted setpoint came from the companion and fixed the setpoint type (add)
        assert comp is not None and self.sp_type is not None
        iv = self.sp_intervals
        out: dict[str, Any] = {
            "available": True, "type": _SETPOINT_TYPES[self.sp_type], "source": [comp[0], comp[1]], "n": n,
            "rate_hz": _f((n - 1) / (self.sp_last - self.sp_first)) if n > 1 and self.sp_last > self.sp_first else None,
            "median_interval_s": _ns(counter_quantile(iv, 0.5)) if iv else None,
            "max_interval_s": _ns(max(iv)) if iv else None,
        }
        if stream is None or stream.n < 2:
            out["states_judged"] = 0
            return out
        sat = self.sp_type == _ID_SAT
        if (stream.key == "ODOMETRY" or sat) and stream.echo.echoed >= 0.5 * stream.echo.n_sps:
            out["matching"] = ("time_boot_ms echoes the state stamp (whole ms)" if sat
                               else "time_usec echoes the state stamp")
            if n > 1 and self.sp_stamp_max > self.sp_stamp_min:
                unit = 1e-3 if sat else 1e-6
                out["rate_vehicle_clock_hz"] = _f((n - 1) / ((self.sp_stamp_max - self.sp_stamp_min) * unit))
            out.update(stream.echo.result())
        else:
            out["matching"] = "file order (a setpoint answers the last state before it)"
            out.update(stream.order.result())
        return out


def _clean(d: dict) -> dict:
    return {k: (_vec(v) if isinstance(v, (list, tuple)) else _f(v) if isinstance(v, float) else v)
            for k, v in d.items()}


# ------------------------------------------------------------------------- public
def summarize_records(records: Iterable[Record], path: str, report, gap_factor: float = 3.0) -> dict:
    """:func:`summarize` over records in file order (``report``: the reader's
    :class:`~sanm_companion.logs.reader.ReadReport`, complete once ``records`` is exhausted)."""
    acc = _Summarizer(gap_factor)
    first = last = None
    t_rel = 0.0
    add = acc.add
    for r in records:
        if first is None:
            first = r.t_log_us
        last = r.t_log_us
        t_rel = r.t_rel_s
        add(r)
    return acc.result(path, report, first, last, t_rel)


def summarize(tlog: Tlog, gap_factor: float = 3.0) -> dict:
    """Everything ``log summary`` reports, as a JSON-serialisable dict (NaN -> None).

    Args:
        tlog: a read log (:func:`sanm_companion.logs.reader.read_tlog`).
        gap_factor: a state-stream step longer than this many nominal periods is a gap.
    """
    return summarize_records(tlog.records, tlog.path, tlog.report, gap_factor)


def summarize_file(path, gap_factor: float = 3.0) -> dict:
    """:func:`summarize` of a tlog file, streamed (memory does not grow with the log).

    Raises:
        NotATlogError: the file is not a (readable, regular) tlog.
    """
    stream = stream_tlog(path)
    return summarize_records(stream, stream.path, stream.report, gap_factor)


def _clock_lines(rd: dict) -> list[str]:
    """The logger-clock anomalies of a read report, as text lines (none if clean)."""
    L = []
    if rd.get("clock_jumps"):
        L.append(f"CLOCK     {len(rd['clock_jumps'])} logger clock jump(s) removed from the duration: "
                 + ", ".join(f"{j:+.1f} s at byte {o}" for o, j in rd["clock_jumps"][:5]))
    if rd.get("clock_backward_steps"):
        L.append(f"CLOCK     {rd['clock_backward_steps']} backward step(s) of the logger clock "
                 f"(largest {rd['clock_backward_largest_s']:+.3f} s, total {rd['clock_backward_total_s']:+.3f} s; "
                 "not counted in the duration): "
                 + ", ".join(f"{j:+.3f} s at byte {o}" for o, j in rd["clock_backward_at"][:5]))
    if rd.get("clock_outliers"):
        L.append(f"CLOCK     {rd['clock_outliers']} outlier stamp(s) ignored (one record off while its "
                 "neighbours agree): " + ", ".join(f"{j:+.3f} s at byte {o}" for o, j in rd["clock_outliers_at"][:5]))
    if rd.get("clock_forward_jumps_n"):
        L.append(f"CLOCK     {rd['clock_forward_jumps_n']} forward step(s) > 5 s between records "
                 "(kept in the duration): "
                 + ", ".join(f"{j:+.1f} s at byte {o}" for o, j in rd["clock_forward_jumps"][:5]))
    return L


def _n(x, fmt="{:.3f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def _vs(v, fmt="{:.4g}") -> str:
    return "[" + ", ".join(_n(x, fmt) for x in v) + "]"


def _state_lines(st: dict) -> list[str]:
    L: list[str] = []
    if st["available"]:
        src = st["source"]
        src = f"{src[0]}/{src[1]}" if isinstance(src, list) else str(src)
        L.append(f"state stream  {st['type']} from {src}: {st['n']} states, "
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
    return L


def _tracking_lines(tr: dict) -> list[str]:
    L: list[str] = []
    if tr["available"]:
        L.append(f"tracking ({', '.join(tr['controller'])}; {tr['n_steps']} control steps; "
                 "attitude = angle of R_c^T R)")
        L.append("  phase          steps  dur_s  rmse_pos_m  max_pos_m  rmse_att_deg  max_att_deg  saturated")
        rows = list(tr["per_phase"].items()) + [("all", tr["overall"])]
        for name, m in rows:
            dur = None if m["t_start_s"] is None else m["t_end_s"] - m["t_start_s"]
            L.append(f"  {name:<12} {m['n_samples']:>7} {_n(dur, '{:6.2f}')} {_n(m['rmse_pos_m'], '{:11.4f}')} "
                     f"{_n(m['max_pos_err_m'], '{:10.4f}')} {_n(m['rmse_att_deg'], '{:13.3f}')} "
                     f"{_n(m['max_att_deg'], '{:12.3f}')} {_n(m['saturation_frac'], '{:10.1%}')}")
    else:
        L.append(f"tracking  not available: {tr['reason']}")
    return L


def _estimate_lines(e: dict) -> list[str]:
    L: list[str] = []
    if e.get("available"):
        L.append(f"estimates at the end (t {_n(e['t_s'], '{:.2f}')} s)")
        tru = e.get("truth")
        beside = {}
        if tru:
            beside = {"m_bar_kg": f"   truth {tru['mass_kg']:.4g}",
                      "J_bar_kg_m2": f"   truth {_vs(tru['inertia_diag_kg_m2'])}",
                      "phi_x_bar_m_s2": f"   F_dist/m {_vs(tru['dist_accel_ned_m_s2'])}",
                      "phi_R_bar_rad_s2": f"   J^-1 M_dist {_vs(tru['dist_ang_accel_frd_rad_s2'])}"}
        for name in e.get("fields", []):
            v = e.get(name)
            shown = _vs(v) if isinstance(v, list) else _n(v, "{:.4g}")
            L.append(f"  {name:<17} {shown}{beside.get(name, '')}")
    return L


def _read_lines(rd: dict) -> list[str]:
    """Damage and unknown ids of the read report, as text lines."""
    L: list[str] = []
    if rd["damaged"]:
        L.append(f"DAMAGE    skipped {rd['bytes_skipped']} bytes: {len(rd['damaged_regions'])} damaged "
                 f"region(s) (~{rd['bad_records']} records lost), truncated tail {rd['truncated_tail_bytes']} bytes")
        for off, n in rd["damaged_regions"][:10]:
            L.append(f"          region at byte {off}, {n} bytes")
    else:
        L.append("read      clean (no damaged or skipped bytes)")
    if rd["unknown_ids"]:
        L.append(f"unknown   message ids not in the dialect (kept, not decoded): {rd['unknown_ids']}")
    return L


def _timeline_lines(s: dict) -> list[str]:
    """Arm/mode timeline, commands and STATUSTEXT, as text lines."""
    L: list[str] = []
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
    elif s.get("statustext_n", 0) > len(s["statustext"]):
        L.append(f"  ... {s['statustext_n'] - len(s['statustext'])} more not listed")
    return L


def _setpoint_lines(sp: dict) -> list[str]:
    """The setpoint stream, as text lines."""
    L: list[str] = []
    if sp["available"]:
        L.append(f"setpoints  {sp['type']} from {sp['source'][0]}/{sp['source'][1]}: {sp['n']}, "
                 f"{_n(sp['rate_hz'], '{:.1f}')} Hz, max interval {_n(sp['max_interval_s'], '{:.3f}')} s")
        if sp.get("rate_vehicle_clock_hz") is not None:
            L.append(f"  {sp['rate_vehicle_clock_hz']:.1f} Hz on the vehicle's clock (echoed state stamps)")
        if sp.get("states_judged"):
            L.append(f"  matched by {sp['matching']}")
            L.append(f"  of {sp['states_judged']} states while streaming: "
                     f"{sp['late']} late (answer after the next state), "
                     f"{sp['missing']} missing; latency median {_n(sp['latency_median_s'], '{:.4f}')} s, "
                     f"p99 {_n(sp['latency_p99_s'], '{:.4f}')} s, max {_n(sp['latency_max_s'], '{:.4f}')} s")
    else:
        L.append(f"setpoints  not available: {sp['reason']}")
    return L


def format_summary(s: dict) -> str:
    """The summary as text for a terminal."""
    L: list[str] = []
    rd = s["read"]
    L.append(f"file      {s['file']}")
    L.append(f"duration  {_n(s['duration_s'], '{:.2f}')} s (logger clock), {rd['records']} records, "
             f"{rd['bytes_total']} bytes")
    L.extend(_read_lines(rd))
    L.extend(_clock_lines(rd))
    v, c = s["vehicle"], s["companion"]
    vehicle = f"{int(v[0])}/{int(v[1])}" if v else "not found"
    companion = f"{int(c[0])}/{int(c[1])}" if c else "not found"
    L.append(f"vehicle   {vehicle}    companion {companion}")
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
    L.extend(_state_lines(s["state_stream"]))
    L.append("")
    L.extend(_timeline_lines(s))
    L.append("")
    L.extend(_tracking_lines(s["tracking"]))
    L.extend(_estimate_lines(s["estimates"]))
    sp = s["setpoints"]
    L.append("")
    L.extend(_setpoint_lines(sp))
    if s["cannot_compute"]:
        L.append("")
        L.append("cannot compute from this log:")
        for c in s["cannot_compute"]:
            L.append(f"  - {c}")
    return "\n".join(L)
