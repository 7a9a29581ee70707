"""Reading pymavlink ``.tlog`` files into SI arrays, tolerating damage.

A tlog is a concatenation of records: an 8-byte big-endian unsigned timestamp in
microseconds (the logger's clock: wall time for the daemon and MAVProxy, simulation
time for ``sanm-companion sim --log``), then one raw MAVLink 1 or 2 packet.

Reading is our own framing (not ``mavutil``), so that damage can be measured:

* A record is accepted when its packet has a MAVLink magic byte (0xFE or 0xFD), a
  length that fits the file, a valid CRC (for message ids the dialect knows), and a
  timestamp within ``[-10 s, +1 h]`` of the last good record. A timestamp outside that
  window is still accepted (and reported as a clock jump) when the next two records
  chain consistently from it: companion computers without a real-time clock jump
  forward when NTP syncs.
* A record with an id the dialect does not know cannot be CRC-checked; it is accepted
  as *unknown* (counted by id, not decoded) when the record after it is well formed.
* Anything else is damage. The reader then resynchronises: it scans forward byte by
  byte (via the magic bytes) for the next offset that holds an acceptable record and
  resumes there. The skipped bytes form one *damaged region*; the number of records
  that looked framed inside it is reported as ``bad_records``.
* Bytes at the end of the file that do not form a whole record are a *truncated tail*.

A file is refused (:class:`NotATlogError`) when it is empty, holds no acceptable
record, or when less than half of its bytes belong to acceptable records: that is
not a damaged tlog, it is some other file.

The dialect is pymavlink's ``ardupilotmega`` (a superset of ``common``), so logs from
other tools decode as far as possible.

Output: :class:`Tlog` with ``records`` (:class:`Record`, file order) and
:meth:`Tlog.table`, which gives one message type as columns of numpy arrays in SI
units with unit-suffixed names (see :func:`si_fields`).
"""

from __future__ import annotations

import fnmatch
import math
import os
import struct
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np

from sanm_companion.mavlink import layout

__all__ = [
    "NotATlogError", "ReadReport", "Record", "Table", "Tlog", "read_tlog",
    "si_fields", "record_key", "match_types",
]

_TS = struct.Struct(">Q")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_WINDOW_BACK_US = 10_000_000        # a record may be stamped up to 10 s before the last one
_WINDOW_FWD_US = 3_600_000_000      # ... and up to 1 h after it
_CHAIN = 2                          # records that must follow a clock jump consistently


class NotATlogError(ValueError):
    """The file is not a tlog (or not readable at all); the message names the file."""


def _mavlink():
    """A pymavlink ardupilotmega (superset of common) MAVLink 2 codec, no transport."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect
    return dialect, dialect.MAVLink(None, srcSystem=255, srcComponent=0)


@dataclass
class ReadReport:
    """What reading a tlog found.

    Attributes:
        path: the file.
        bytes_total: file size, bytes.
        bytes_read: bytes inside accepted records (timestamps included).
        records: accepted records (known and unknown ids).
        unknown_ids: accepted records whose message id the dialect does not know,
            counted by id (not decoded, not damage).
        damaged_regions: ``(offset, length)`` of each skipped byte run, bytes.
        bad_records: records that looked framed (magic and plausible length) inside
            the damaged regions, i.e. an estimate of records lost to damage.
        truncated_tail_bytes: bytes at the end that do not form a whole record.
        clock_jumps: ``(offset, jump_s)`` of accepted timestamp jumps outside the window.
    """

    path: str
    bytes_total: int = 0
    bytes_read: int = 0
    records: int = 0
    unknown_ids: dict[int, int] = field(default_factory=dict)
    damaged_regions: list[tuple[int, int]] = field(default_factory=list)
    bad_records: int = 0
    truncated_tail_bytes: int = 0
    clock_jumps: list[tuple[int, float]] = field(default_factory=list)

    @property
    def bytes_skipped(self) -> int:
        """Bytes in damaged regions plus the truncated tail."""
        return sum(n for _, n in self.damaged_regions) + self.truncated_tail_bytes

    @property
    def damaged(self) -> bool:
        return bool(self.damaged_regions or self.truncated_tail_bytes)

    def as_dict(self) -> dict:
        return {
            "path": self.path, "bytes_total": self.bytes_total, "bytes_read": self.bytes_read,
            "bytes_skipped": self.bytes_skipped, "records": self.records,
            "unknown_ids": {str(k): v for k, v in sorted(self.unknown_ids.items())},
            "damaged_regions": [list(r) for r in self.damaged_regions],
            "bad_records": self.bad_records,
            "truncated_tail_bytes": self.truncated_tail_bytes,
            "clock_jumps": [list(j) for j in self.clock_jumps],
        }


@dataclass
class Record:
    """One accepted tlog record.

    Attributes:
        t_log_us: the tlog timestamp, us (logger clock).
        offset: byte offset of the record in the file.
        src_system, src_component: MAVLink source ids of the packet.
        msg_id: MAVLink message id.
        msg: the decoded pymavlink message, or ``None`` for an unknown id.
        t_rel_s: time since the first record on the logger's clock, s, with accepted
            clock jumps removed (set by :func:`read_tlog`).
    """

    t_log_us: int
    offset: int
    src_system: int
    src_component: int
    msg_id: int
    msg: object | None
    t_rel_s: float = 0.0

    @property
    def type(self) -> str:
        """MAVLink message name (``UNKNOWN_<id>`` for ids the dialect does not know)."""
        return self.msg.get_type() if self.msg is not None else f"UNKNOWN_{self.msg_id}"


def _frame_len(buf, p: int) -> int | None:
    """Packet length starting at ``p`` (magic byte), or None if the header is not there."""
    n = len(buf)
    if p >= n:
        return None
    magic = buf[p]
    if magic == _MAGIC_V2:
        if p + 10 > n:
            return None
        sig = 13 if buf[p + 2] & 0x01 else 0
        return 10 + buf[p + 1] + 2 + sig
    if magic == _MAGIC_V1:
        if p + 6 > n:
            return None
        return 6 + buf[p + 1] + 2
    return None


class _Framer:
    """Stateful tlog framing over an in-memory buffer (see the module docstring)."""

    def __init__(self, buf: bytes, path: str):
        self.buf = buf
        self.n = len(buf)
        self.dialect, self.mav = _mavlink()
        self.report = ReadReport(path=path, bytes_total=self.n)

    # -- one record -------------------------------------------------------------------
    def _try(self, p: int, last_ts: int | None, chain: bool = True):
        """Try to accept a record at ``p``.

        Returns ``(status, record_or_None, end)``; status is ``"ok"``, ``"unknown"``,
        ``"jump"``, ``"short"`` (does not fit the file) or ``"bad"``.
        """
        buf, n = self.buf, self.n
        if p + 8 + 6 > n:
            return "short", None, n
        L = _frame_len(buf, p + 8)
        if L is None:
            return ("short" if p + 8 + 10 > n and buf[p + 8] == _MAGIC_V2 else "bad"), None, p
        end = p + 8 + L
        if end > n:
            return "short", None, n
        ts = _TS.unpack_from(buf, p)[0]
        pkt = bytearray(buf[p + 8:end])
        if pkt[0] == _MAGIC_V2:
            msg_id = pkt[7] | (pkt[8] << 8) | (pkt[9] << 16)
            sysid, compid = pkt[5], pkt[6]
        else:
            msg_id, sysid, compid = pkt[5], pkt[3], pkt[4]
        known = msg_id in self.dialect.mavlink_map
        if known:
            try:
                msg = self.mav.decode(pkt)
            except Exception:  # pymavlink raises MAVError, struct.error, ...
                return "bad", None, p
        else:
            msg = None
            # cannot check a CRC: require the next record to be well framed, or EOF
            if end != n and not self._framed(end):
                return "bad", None, p
        rec = Record(ts, p, sysid, compid, msg_id, msg)
        in_window = last_ts is None or (last_ts - _WINDOW_BACK_US <= ts <= last_ts + _WINDOW_FWD_US)
        if in_window:
            return ("ok" if known else "unknown"), rec, end
        if not chain:
            return "bad", None, p
        # a clock jump is accepted only if the following records chain from it
        q, t = end, ts
        for _ in range(_CHAIN):
            if q >= n:
                break
            st, r2, q2 = self._try(q, t, chain=False)
            if st not in ("ok", "unknown"):
                return "bad", None, p
            q, t = q2, r2.t_log_us
        return "jump", rec, end

    def _framed(self, p: int) -> bool:
        """True if a record header (timestamp + magic + length fitting the file) is at p."""
        if p + 8 >= self.n:
            return False
        L = _frame_len(self.buf, p + 8)
        return L is not None and p + 8 + L <= self.n

    # -- resynchronisation ------------------------------------------------------------
    def _resync(self, p: int, last_ts: int | None):
        """Find the first acceptable record after ``p``. Returns (q, status, rec, end) or None."""
        buf = self.buf
        q = p + 1
        while True:
            # next magic byte at or after q + 8
            a = buf.find(b"\xfd", q + 8)
            b = buf.find(b"\xfe", q + 8)
            cands = [x for x in (a, b) if x >= 0]
            if not cands:
                return None
            m = min(cands)
            q = m - 8
            st, rec, end = self._try(q, last_ts)
            if st in ("ok", "unknown", "jump"):
                return q, st, rec, end
            q += 1

    def _count_framed(self, start: int, stop: int) -> int:
        """Records that look framed in buf[start:stop] (walking lengths where possible)."""
        count, p = 0, start
        while p < stop:
            L = _frame_len(self.buf, p + 8) if p + 8 < stop else None
            if L is not None and p + 8 + L <= stop:
                count += 1
                p += 8 + L
            else:
                nxt = [x for x in (self.buf.find(b"\xfd", p + 9, stop), self.buf.find(b"\xfe", p + 9, stop)) if x >= 0]
                if not nxt:
                    break
                p = min(nxt) - 8
        return max(count, 1)

    # -- the whole file ---------------------------------------------------------------
    def records(self) -> Iterator[Record]:
        rep = self.report
        p, last_ts = 0, None
        while p < self.n:
            st, rec, end = self._try(p, last_ts)
            if st in ("bad", "short"):
                found = self._resync(p, last_ts)
                if found is None:
                    if st == "short" or self._looks_truncated(p):
                        rep.truncated_tail_bytes = self.n - p
                    else:
                        rep.damaged_regions.append((p, self.n - p))
                        rep.bad_records += self._count_framed(p, self.n)
                    return
                q, st, rec, end = found
                rep.damaged_regions.append((p, q - p))
                rep.bad_records += self._count_framed(p, q)
                p = q
            if st == "jump" and last_ts is not None:
                rep.clock_jumps.append((rec.offset, (rec.t_log_us - last_ts) * 1e-6))
            if rec.msg is None:
                rep.unknown_ids[rec.msg_id] = rep.unknown_ids.get(rec.msg_id, 0) + 1
            rep.records += 1
            rep.bytes_read += end - p
            last_ts = rec.t_log_us
            yield rec
            p = end

    def _looks_truncated(self, p: int) -> bool:
        """True if the bytes from p to EOF are the beginning of one record cut short."""
        if p + 8 >= self.n:
            return True
        if self.buf[p + 8] not in (_MAGIC_V1, _MAGIC_V2):
            return False
        L = _frame_len(self.buf, p + 8)
        return L is None or p + 8 + L > self.n


# ------------------------------------------------------------------------------------
# SI conversion
# ------------------------------------------------------------------------------------

# wire unit -> (SI suffix, scale). The suffix replaces a unit already in the field name.
_UNITS: dict[str, tuple[str, float]] = {
    "us": ("s", 1e-6), "ms": ("s", 1e-3), "cs": ("s", 1e-2), "ds": ("s", 1e-1), "s": ("s", 1.0),
    "ns": ("s", 1e-9),
    "m": ("m", 1.0), "dm": ("m", 0.1), "cm": ("m", 0.01), "mm": ("m", 1e-3), "dam": ("m", 10.0),
    "m/s": ("m_s", 1.0), "dm/s": ("m_s", 0.1), "cm/s": ("m_s", 0.01), "mm/s": ("m_s", 1e-3),
    "m/s/s": ("m_s2", 1.0), "m/s*5": ("m_s", 0.2),
    "rad": ("rad", 1.0), "rad/s": ("rad_s", 1.0), "mrad/s": ("rad_s", 1e-3),
    "deg": ("deg", 1.0), "cdeg": ("deg", 0.01), "degE7": ("deg", 1e-7), "degE5": ("deg", 1e-5),
    "deg/2": ("deg", 2.0), "deg/s": ("deg_s", 1.0), "ddeg/s": ("deg_s", 0.1),
    "degC": ("degC", 1.0), "cdegC": ("degC", 0.01),
    "V": ("V", 1.0), "mV": ("V", 1e-3), "cV": ("V", 1e-2),
    "A": ("A", 1.0), "cA": ("A", 1e-2), "mA": ("A", 1e-3),
    "mAh": ("mAh", 1.0), "hJ": ("J", 100.0), "W": ("W", 1.0),
    "%": ("pct", 1.0), "c%": ("pct", 0.01), "d%": ("pct", 0.1),
    "Pa": ("Pa", 1.0), "hPa": ("Pa", 100.0), "kPa": ("Pa", 1000.0), "mbar": ("Pa", 100.0),
    "gauss": ("gauss", 1.0), "mgauss": ("gauss", 1e-3), "mG": ("g0", 1e-3), "g": ("g", 1.0),
    "kg": ("kg", 1.0), "Hz": ("Hz", 1.0), "rpm": ("rpm", 1.0), "dB": ("dB", 1.0),
    "bytes": ("bytes", 1.0), "bits/s": ("bit_s", 1.0), "KiB/s": ("KiB_s", 1.0),
    "MiB": ("MiB", 1.0), "MiB/s": ("MiB_s", 1.0), "pix": ("px", 1.0), "l": ("l", 1.0),
    "cm^2": ("m2", 1e-4), "cm^3": ("m3", 1e-6), "cm^3/min": ("m3_s", 1e-6 / 60.0),
}
# unit words that may already end a field name (time_boot_ms -> time_boot_s)
_NAME_UNIT_SUFFIXES = ("_usec", "_us", "_ms", "_mm", "_cm", "_cdeg", "_mv", "_ca", "_degE7")
# wire values that mean "unknown" (become NaN)
_SENTINELS: dict[tuple[str, str], float] = {
    ("GLOBAL_POSITION_INT", "hdg"): 65535, ("GPS_RAW_INT", "eph"): 65535,
    ("GPS_RAW_INT", "epv"): 65535, ("GPS_RAW_INT", "vel"): 65535, ("GPS_RAW_INT", "cog"): 65535,
    ("SYS_STATUS", "current_battery"): -1, ("SYS_STATUS", "battery_remaining"): -1,
    ("BATTERY_STATUS", "current_battery"): -1, ("BATTERY_STATUS", "battery_remaining"): -1,
}

_plan_cache: dict[str, list] = {}


def _plan(msg) -> list[tuple[str, str, float, float | None]]:
    """Per message class: ``(field, column, scale, sentinel)`` for every field."""
    name = msg.get_type()
    plan = _plan_cache.get(name)
    if plan is not None:
        return plan
    units = getattr(msg, "fieldunits_by_name", {}) or {}
    plan = []
    for f in msg.get_fieldnames():
        u = units.get(f)
        if u in _UNITS:
            suffix, scale = _UNITS[u]
            base = f
            for s in _NAME_UNIT_SUFFIXES:
                if base.lower().endswith(s.lower()):
                    base = base[: -len(s)]
                    break
            col = f"{base}_{suffix}"
        elif u:
            col, scale = f"{f}_{u.replace('/', '_').replace('^', '')}", 1.0
        else:
            col, scale = f, 1.0
        plan.append((f, col, scale, _SENTINELS.get((name, f))))
    _plan_cache[name] = plan
    return plan


def _text(v) -> str:
    if isinstance(v, (bytes, bytearray)):
        return v.split(b"\x00", 1)[0].decode("utf-8", "replace")
    return str(v).split("\x00", 1)[0]


def _dfa_key(msg) -> str:
    name = _text(msg.name)
    if msg.array_id == layout.SANM_ARRAY_ID and name == layout.SANM_ARRAY_NAME:
        return "DEBUG_FLOAT_ARRAY.SANM"
    if msg.array_id == layout.TRUTH_ARRAY_ID and name == layout.TRUTH_ARRAY_NAME:
        return "DEBUG_FLOAT_ARRAY.TRUTH"
    return "DEBUG_FLOAT_ARRAY"


def record_key(rec: Record) -> str:
    """Table key of a record: the message name, with the project's DEBUG_FLOAT_ARRAY
    layouts split out as ``DEBUG_FLOAT_ARRAY.SANM`` and ``DEBUG_FLOAT_ARRAY.TRUTH``."""
    if rec.msg is not None and rec.msg_id == 350:
        return _dfa_key(rec.msg)
    return rec.type


def si_fields(rec: Record) -> dict[str, object]:
    """The record as SI columns (scalars, tuples for arrays, str for text).

    Column names carry the unit: wire units are converted once here
    (``lat`` degE7 -> ``lat_deg``, ``alt`` mm -> ``alt_m``, ``vx`` cm/s -> ``vx_m_s``,
    ``time_boot_ms`` -> ``time_boot_s``, ``time_usec`` -> ``time_s``); fields pymavlink
    gives no unit keep their name. The SANM and TRUTH arrays are expanded to the named
    fields of :mod:`sanm_companion.mavlink.layout` (already SI, names carry the unit).
    Every row also has ``t_log_s`` (tlog stamp, s), ``t_rel_s`` (s since the first
    record, clock jumps removed), ``src_system``, ``src_component``.
    """
    out: dict[str, object] = {
        "t_log_s": rec.t_log_us * 1e-6, "t_rel_s": rec.t_rel_s, "src_system": rec.src_system,
        "src_component": rec.src_component,
    }
    msg = rec.msg
    if msg is None:
        out["msg_id"] = rec.msg_id
        return out
    key = record_key(rec)
    if key in ("DEBUG_FLOAT_ARRAY.SANM", "DEBUG_FLOAT_ARRAY.TRUTH"):
        out["time_s"] = msg.time_usec * 1e-6
        aid = layout.SANM_ARRAY_ID if key.endswith("SANM") else layout.TRUTH_ARRAY_ID
        for k, v in layout.unpack(aid, msg.data).items():
            out[k] = tuple(float(x) for x in v) if isinstance(v, np.ndarray) else float(v)
        return out
    for f, col, scale, sentinel in _plan(msg):
        v = getattr(msg, f)
        if isinstance(v, (bytes, bytearray, str)):
            out[col] = _text(v)
        elif isinstance(v, (list, tuple)):
            out[col] = tuple(float(x) * scale if scale != 1.0 else x for x in v)
        else:
            if sentinel is not None and v == sentinel:
                out[col] = math.nan
            else:
                out[col] = v * scale if scale != 1.0 else v
    return out


def match_types(key: str, patterns: Sequence[str]) -> bool:
    """mavlogdump-style type filter: fnmatch (case-insensitive) on the table key, its
    base message name, or the DEBUG_FLOAT_ARRAY layout name (``SANM``, ``TRUTH``)."""
    names = {key.upper(), key.split(".")[0].upper(), key.split(".")[-1].upper()}
    return any(fnmatch.fnmatchcase(n, p.upper()) for p in patterns for n in names)


class Table:
    """One message type as columns.

    ``columns[name]`` is a numpy array of shape (N,) (float or int), (N, k) for array
    fields, or an object array of str for text. Units are in the names (see
    :func:`si_fields`). ``len(table)`` is N.
    """

    def __init__(self, key: str, rows: list[dict]):
        self.key = key
        self.rows = rows
        self.columns: dict[str, np.ndarray] = {}
        if rows:
            for name in rows[0]:
                vals = [r.get(name) for r in rows]
                first = vals[0]
                if isinstance(first, str):
                    self.columns[name] = np.asarray(vals, dtype=object)
                elif isinstance(first, tuple):
                    self.columns[name] = np.asarray(vals, dtype=float)
                else:
                    self.columns[name] = np.asarray(vals)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def get(self, name: str, default=None):
        return self.columns.get(name, default)


class Tlog:
    """A read tlog: ``records`` in file order, ``report`` (:class:`ReadReport`)."""

    def __init__(self, path: str, records: list[Record], report: ReadReport):
        self.path = path
        self.records = records
        self.report = report
        self._tables: dict[tuple, Table] = {}

    def keys(self) -> list[str]:
        """Table keys present, in first-seen order."""
        seen: dict[str, None] = {}
        for r in self.records:
            seen.setdefault(record_key(r), None)
        return list(seen)

    def select(self, key: str | None = None, src_system: int | None = None,
               src_component: int | None = None) -> list[Record]:
        """Records of one table key (or all) from one source (or any)."""
        return [r for r in self.records
                if (key is None or record_key(r) == key)
                and (src_system is None or r.src_system == src_system)
                and (src_component is None or r.src_component == src_component)]

    def table(self, key: str, src_system: int | None = None,
              src_component: int | None = None) -> Table:
        """SI columns of one table key, optionally from one source only (cached)."""
        ck = (key, src_system, src_component)
        if ck not in self._tables:
            rows = [si_fields(r) for r in self.select(key, src_system, src_component)]
            self._tables[ck] = Table(key, rows)
        return self._tables[ck]


def read_tlog(path: str | os.PathLike) -> Tlog:
    """Read a tlog (see the module docstring for framing, damage and refusal rules).

    Raises:
        NotATlogError: missing/unreadable file, empty file, or not a tlog.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            buf = fh.read()
    except OSError as exc:
        raise NotATlogError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if not buf:
        raise NotATlogError(f"{path}: empty file, not a tlog")
    framer = _Framer(buf, path)
    records = list(framer.records())
    rep = framer.report
    if not records:
        raise NotATlogError(
            f"{path}: not a tlog (no MAVLink record with a valid checksum in {len(buf)} bytes; "
            "a tlog is 8-byte big-endian us timestamps, each followed by a MAVLink packet)")
    if rep.bytes_read < 0.5 * rep.bytes_total:
        raise NotATlogError(
            f"{path}: not a tlog: only {rep.bytes_read} of {rep.bytes_total} bytes form "
            f"timestamped MAVLink records ({len(records)} records)")
    _set_relative_times(records, rep)
    return Tlog(path, records, rep)


def _set_relative_times(records: list[Record], rep: ReadReport) -> None:
    """``t_rel_s`` = logger time since the first record, accepted clock jumps removed."""
    jumps = {off for off, _ in rep.clock_jumps}
    t_rel, prev = 0.0, records[0].t_log_us
    for r in records:
        if r.offset not in jumps:
            t_rel += (r.t_log_us - prev) * 1e-6
        r.t_rel_s = t_rel
        prev = r.t_log_us


def iter_rows(tlog: Tlog, patterns: Sequence[str] | None = None,
              exclude: Sequence[str] | None = None, src_system: int | None = None,
              src_component: int | None = None) -> Iterable[tuple[str, dict]]:
    """``(key, si_row)`` in file order, filtered like mavlogdump (see :func:`match_types`)."""
    for r in tlog.records:
        if src_system is not None and r.src_system != src_system:
            continue
        if src_component is not None and r.src_component != src_component:
            continue
        key = record_key(r)
        if patterns and not match_types(key, patterns):
            continue
        if exclude and match_types(key, exclude):
            continue
        yield key, si_fields(r)
