"""Reading PX4 ULog (``.ulg``) files through pyulog, tolerating damage.

PX4's logger writes ULog: a 16-byte header (``ULog`` magic, version, start time),
definitions (flag bits, message formats, info, parameters), then the data section of
subscriptions, data messages (one uORB topic sample each, ``timestamp`` in us of
PX4's boot clock), logged strings, dropouts and sync markers. Every message is
``uint16 size, uint8 type, payload``. ULog carries **no checksums**: a flipped bit
inside a data payload cannot be detected, only framing damage can.

Reading is two steps:

1. Our own framing walk (:func:`_scan`), so that damage is located and counted like
   for a tlog: a message is accepted when its type is one the format defines, its
   size fits the file, and (data) its msg_id was subscribed and its size matches the
   subscription's format; a subscription must name a defined format. Anything else is
   damage: the walk resynchronises at the next offset where three messages in a row
   are acceptable (every offset of the next 64 KiB, then only where sync messages
   start), and the skipped bytes are one *damaged region*. A message cut by the end of the file is a *truncated tail*.
2. pyulog (the PX4 project's reader) parses the accepted messages only (the damaged
   bytes are left out of what it is given), so its arrays never hold misframed data.
   Its own printed warnings are captured and reported.

A file is refused (:class:`~sanm_companion.logs.reader.NotATlogError`, exit 2) when it
is not a regular file, is empty, does not start with the ULog magic, sets an
incompatible flag pyulog cannot read, or when less than half of its bytes form
acceptable messages.

Topics come out as :class:`~sanm_companion.logs.reader.Table` columns in SI units
with the unit in the name, like a tlog's: ``timestamp`` (us) becomes ``time_s``,
``t_rel_s`` is time since the log's first data sample (PX4's boot clock), and the
PX4 fields the log tools use get their unit (``x_m``, ``vx_m_s``, ``heading_rad``;
see :data:`UNITS`). uORB arrays (pyulog's ``q[0]`` .. ``q[3]``) become one (N, k)
column. ``debug_array`` samples that carry the project's SANM or TRUTH layout are the
tables ``DEBUG_FLOAT_ARRAY.SANM`` / ``DEBUG_FLOAT_ARRAY.TRUTH`` with the fields of
:mod:`sanm_companion.mavlink.layout`, exactly as from a tlog.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import struct
from dataclasses import dataclass, field

import numpy as np

from sanm_companion.logs.reader import NotATlogError, Table, open_regular_file
from sanm_companion.mavlink import layout

__all__ = ["ULOG_MAGIC", "is_ulog", "read_ulog", "ULogFlight", "ULogReadReport", "UNITS",
           "nav_state_name", "SANM_KEY", "TRUTH_KEY"]

ULOG_MAGIC = b"ULog\x01\x12\x35"
SYNC_MAGIC = b"\x2F\x73\x13\x20\x25\x0C\xBB\x12"
SANM_KEY = "DEBUG_FLOAT_ARRAY.SANM"
TRUTH_KEY = "DEBUG_FLOAT_ARRAY.TRUTH"
_HDR = struct.Struct("<HB")
_BASIC = {"int8_t": 1, "uint8_t": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4, "uint32_t": 4,
          "int64_t": 8, "uint64_t": 8, "float": 4, "double": 8, "bool": 1, "char": 1}
_DEF_TYPES = frozenset(b"FIMPQB")
_DATA_TYPES = frozenset(b"ADRLCOSIMPQ")
_CHAIN = 3
_SCAN_BYTES = 1 << 16       # damaged-region bytes tried one by one before jumping to sync markers

# uORB field -> SI column, per topic (PX4's fields are SI already; the unit goes in the name)
_POS = {"x": "x_m", "y": "y_m", "z": "z_m", "vx": "vx_m_s", "vy": "vy_m_s", "vz": "vz_m_s",
        "ax": "ax_m_s2", "ay": "ay_m_s2", "az": "az_m_s2", "heading": "heading_rad",
        "z_deriv": "z_deriv_m_s", "dist_bottom": "dist_bottom_m", "eph": "eph_m", "epv": "epv_m",
        "evh": "evh_m_s", "evv": "evv_m_s"}
UNITS: dict[str, dict[str, str]] = {
    "vehicle_local_position": _POS,
    "vehicle_local_position_setpoint": {**_POS, "yaw": "yaw_rad", "yawspeed": "yawspeed_rad_s",
                                        "acceleration": "acceleration_m_s2", "jerk": "jerk_m_s3"},
    "trajectory_setpoint": {**_POS, "position": "position_m", "velocity": "velocity_m_s",
                            "acceleration": "acceleration_m_s2", "jerk": "jerk_m_s3", "yaw": "yaw_rad",
                            "yawspeed": "yawspeed_rad_s"},
    "vehicle_attitude_setpoint": {"roll_body": "roll_body_rad", "pitch_body": "pitch_body_rad",
                                  "yaw_body": "yaw_body_rad", "yaw_sp_move_rate": "yaw_sp_move_rate_rad_s"},
    "vehicle_rates_setpoint": {"roll": "roll_rad_s", "pitch": "pitch_rad_s", "yaw": "yaw_rad_s"},
    "vehicle_angular_velocity": {"xyz": "xyz_rad_s", "xyz_derivative": "xyz_derivative_rad_s2"},
    "vehicle_odometry": {"x": "x_m", "y": "y_m", "z": "z_m", "vx": "vx_m_s", "vy": "vy_m_s",
                         "vz": "vz_m_s", "position": "position_m", "velocity": "velocity_m_s",
                         "rollspeed": "rollspeed_rad_s", "pitchspeed": "pitchspeed_rad_s",
                         "yawspeed": "yawspeed_rad_s", "angular_velocity": "angular_velocity_rad_s"},
}

# PX4 vehicle_status.nav_state (v1.13 numbering) -> the names the tlog summary uses
# for the same modes (PX4 custom_mode names); others as nav_state(N)
_NAV_STATES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO.MISSION", 4: "AUTO.LOITER",
               5: "AUTO.RTL", 10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD",
               15: "STABILIZED", 17: "AUTO.TAKEOFF", 18: "AUTO.LAND", 19: "AUTO.FOLLOW_TARGET",
               20: "AUTO.PRECLAND", 21: "ORBIT"}
ARMING_STATE_ARMED = 2   # vehicle_status.arming_state (PX4 v1.13)


def nav_state_name(nav_state: int) -> str:
    """PX4 ``vehicle_status.nav_state`` -> ``"OFFBOARD"``, ``"AUTO.LAND"``, ``"nav_state(N)"``."""
    return _NAV_STATES.get(int(nav_state), f"nav_state({int(nav_state)})")


def is_ulog(path: str | os.PathLike) -> bool:
    """True if ``path`` is a regular file starting with the ULog magic bytes (reads 7 bytes).

    Raises:
        NotATlogError: not a regular file, or cannot be read.
    """
    with open_regular_file(path, "log") as fh:
        return fh.read(len(ULOG_MAGIC)) == ULOG_MAGIC


@dataclass
class ULogReadReport:
    """What reading a ULog found (the tlog :class:`ReadReport`'s keys where they apply).

    Attributes:
        path, bytes_total, bytes_read (in accepted messages, header included), records
            (accepted data messages), damaged_regions ``(offset, length)``,
            bad_records (messages that looked framed inside damaged regions),
            truncated_tail_bytes: as for a tlog.
        dropouts: logger dropouts the log itself reports (count), dropout_total_s: their
            summed duration, s (PX4 writes these when its buffer overflowed).
        pyulog_warnings: lines pyulog printed while parsing.
        file_corruption: pyulog's own corruption flag (after our framing it should be False).
    """

    path: str
    bytes_total: int = 0
    bytes_read: int = 0
    records: int = 0
    damaged_regions: list[tuple[int, int]] = field(default_factory=list)
    bad_records: int = 0
    truncated_tail_bytes: int = 0
    dropouts: int = 0
    dropout_total_s: float = 0.0
    pyulog_warnings: list[str] = field(default_factory=list)
    file_corruption: bool = False

    @property
    def bytes_skipped(self) -> int:
        return sum(n for _, n in self.damaged_regions) + self.truncated_tail_bytes

    @property
    def damaged(self) -> bool:
        return bool(self.damaged_regions or self.truncated_tail_bytes)

    def as_dict(self) -> dict:
        return {
            "path": self.path, "format": "ulog", "bytes_total": self.bytes_total,
            "bytes_read": self.bytes_read, "bytes_skipped": self.bytes_skipped, "records": self.records,
            "damaged_regions": [list(r) for r in self.damaged_regions], "bad_records": self.bad_records,
            "truncated_tail_bytes": self.truncated_tail_bytes, "dropouts": self.dropouts,
            "dropout_total_s": self.dropout_total_s, "pyulog_warnings": list(self.pyulog_warnings),
            "file_corruption": self.file_corruption, "damaged": self.damaged,
        }


# ------------------------------------------------------------------------------ framing
def _format_sizes(formats: dict[str, list[tuple[str, int, str]]]) -> dict[str, tuple[int, int]]:
    """Per format name: (size with trailing padding, size without it), bytes."""
    sizes: dict[str, tuple[int, int]] = {}

    def size_of(name, depth=0):
        if name in sizes:
            return sizes[name][0]
        if depth > 16 or name not in formats:
            raise KeyError(name)
        total, core = 0, 0
        for typ, n, fname in formats[name]:
            one = _BASIC[typ] if typ in _BASIC else size_of(typ, depth + 1)
            total += one * max(n, 1)
            if not fname.startswith("_padding"):
                core = total
        sizes[name] = (total, core)
        return total

    for name in list(formats):
        try:
            size_of(name)
        except (KeyError, RecursionError):
            pass
    return sizes


_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d{1,5})\])? ([A-Za-z_][A-Za-z0-9_]*)$")


def _parse_format(payload: bytes):
    """``name:type field;...`` -> (name, [(type, array_len, field)]) or None if malformed."""
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError:
        return None
    name, sep, rest = text.partition(":")
    if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        return None
    fields = []
    for part in rest.split(";"):
        if not part:
            continue
        m = _FIELD.match(part)
        if m is None:
            return None
        fields.append((m.group(1), int(m.group(2) or 0), m.group(3)))
    return name, fields


def _shape_ok(typ: int, body: bytes, size: int, p: int) -> bool:
    """Whether a message of a type that needs no definitions has a possible size and content
    (``p``: its offset in the file; the flag bits 'B' come right after the 16-byte header)."""
    if typ == 0x53:                                    # 'S'
        return body == SYNC_MAGIC
    if typ in (0x4F, 0x52):                            # 'O', 'R'
        return size == 2
    if typ in (0x4C, 0x43):                            # 'L', 'C'
        return size >= 9
    if typ in (0x49, 0x4D, 0x50, 0x51):                # 'I', 'M', 'P', 'Q'
        k = 1 if typ in (0x4D, 0x51) else 0
        return not (size < k + 1 or body[k] == 0 or k + 1 + body[k] > size)
    if typ == 0x42:                                    # 'B'
        return p == 16 and size >= 40
    return True

class _Walk:
    """The framing walk over a whole ULog in memory (module docstring, step 1)."""

    def __init__(self, buf: bytes, report: ULogReadReport):
        self.buf = buf
        self.n = len(buf)
        self.rep = report
        self.formats: dict[str, list] = {}
        self.sizes: dict[str, tuple[int, int]] = {}
        self.subs: dict[int, tuple[int, int]] = {}     # msg_id -> (max size, min size)
        self.keep: list[tuple[int, int]] = []          # accepted byte ranges

    def _ok(self, p: int, apply: bool) -> int | None:
        """End of an acceptable message at ``p``, or None; ``apply`` registers definitions."""
        buf, n = self.buf, self.n
        if p + 3 > n:
            return None
        size, typ = _HDR.unpack_from(buf, p)
        end = p + 3 + size
        if end > n or typ not in _DATA_TYPES and typ not in _DEF_TYPES:
            return None
        body = buf[p + 3:end]
        # 'D', 'F', 'A' are read against the definitions so far; the others by their shape alone
        ok = self._definition_ok(typ, body, size, apply) if typ in (0x44, 0x46, 0x41) else _shape_ok(typ, body, size, p)
        return end if ok else None

    def _definition_ok(self, typ: int, body: bytes, size: int, apply: bool) -> bool:
        """A 'D' (data), 'F' (format) or 'A' (subscription) message checked against the formats
        and subscriptions read so far; ``apply`` registers an 'F' or 'A'."""
        if typ == 0x44:                                      # 'D'
            if size < 2:
                return False
            sub = self.subs.get(body[0] | (body[1] << 8))
            return not (sub is None or size - 2 != sub[1])   # trailing padding is not logged
        if typ == 0x46:                                      # 'F'
            parsed = _parse_format(body)
            if parsed is None:
                return False
            if apply:
                self.formats[parsed[0]] = parsed[1]
                self.sizes = _format_sizes(self.formats)
            return True
        # 'A'
        if size < 4:
            return False
        try:
            name = body[3:].decode("ascii")
        except UnicodeDecodeError:
            return False
        s = self.sizes.get(name)
        if s is None:
            return False
        if apply:
            self.subs[body[1] | (body[2] << 8)] = s
        return True

    def _chain_ok(self, p: int) -> bool:
        q = p
        for _ in range(_CHAIN):
            if q >= self.n:
                return True
            e = self._ok(q, apply=False)
            if e is None:
                return False
            q = e
        return True

    def run(self) -> None:
        rep, buf, n = self.rep, self.buf, self.n
        p = 16
        self.keep.append((0, 16))
        while p < n:
            end = self._ok(p, apply=True)
            if end is not None:
                typ = buf[p + 2]
                if typ == 0x44:
                    rep.records += 1
                elif typ == 0x4F:
                    rep.dropouts += 1
                    rep.dropout_total_s += struct.unpack_from("<H", buf, p + 3)[0] * 1e-3
                self.keep.append((p, end))
                rep.bytes_read += end - p
                p = end
                continue
            # cut by the end of the file?
            if p + 3 > n or p + 3 + _HDR.unpack_from(buf, p)[0] > n and self._plausible_header(p):
                rep.truncated_tail_bytes = n - p
                return
            q = self._resync(p)
            if q is None:
                rep.damaged_regions.append((p, n - p))
                rep.bad_records += 1
                return
            rep.damaged_regions.append((p, q - p))
            rep.bad_records += 1
            p = q

    def _plausible_header(self, p: int) -> bool:
        typ = self.buf[p + 2]
        return typ in _DATA_TYPES or typ in _DEF_TYPES

    def _resync(self, p: int) -> int | None:
        """The next offset after ``p`` from which three messages in a row are acceptable,
        or None if there is none. Every offset of the next 64 KiB is tried; beyond that
        only the offsets where a sync message starts (PX4's logger writes them so that a
        reader can find its way back), found at C speed."""
        stop = min(self.n - 2, p + 1 + _SCAN_BYTES)
        for q in range(p + 1, stop):
            if self._chain_ok(q):
                return q
        q = stop
        while True:
            s = self.buf.find(SYNC_MAGIC, q)
            if s < 0:
                return None
            if s >= 3 and self._chain_ok(s - 3):
                return s - 3
            q = s + 1

    def cleaned(self) -> bytes:
        """The file with damaged regions and the truncated tail left out."""
        return b"".join(self.buf[a:b] for a, b in self.keep)


# ------------------------------------------------------------------------------ the log
class ULogFlight:
    """A read ULog: topics as SI tables, info, logged messages, the read report.

    Attributes:
        path, report (:class:`ULogReadReport`), info (pyulog's info dict: ``sys_name``,
        ``ver_sw``, ``ver_hw``, ...), parameters (initial), logged_messages
        (``(timestamp_us, level_name, text)``), t0_us (first data timestamp, us, PX4
        boot clock), t1_us (last).
    """

    kind = "ulog"

    def __init__(self, path: str, ulog, report: ULogReadReport):
        self.path = path
        self.report = report
        self.info = dict(ulog.msg_info_dict)
        self.parameters = dict(ulog.initial_parameters)
        self.logged_messages = [(int(m.timestamp), m.log_level_str(), m.message) for m in ulog.logged_messages]
        self._data: dict[tuple[str, int], dict[str, np.ndarray]] = {}
        t0 = t1 = None
        for d in ulog.data_list:
            self._data[(d.name, d.multi_id)] = d.data
            ts = d.data.get("timestamp")
            if ts is not None and len(ts):
                nz = ts[ts > 0]
                if len(nz):
                    a, b = int(nz.min()), int(nz.max())
                    t0 = a if t0 is None else min(t0, a)
                    t1 = b if t1 is None else max(t1, b)
        self.t0_us = t0
        self.t1_us = t1
        self._tables: dict[str, Table] = {}

    @property
    def duration_s(self) -> float:
        if self.t0_us is None:
            return 0.0
        assert self.t1_us is not None  # set together with t0_us (__init__)
        return (self.t1_us - self.t0_us) * 1e-6

    def topics(self) -> list[tuple[str, int]]:
        """``(topic, multi_id)`` present, sorted."""
        return sorted(self._data)

    def raw(self, topic: str, multi_id: int = 0) -> dict[str, np.ndarray] | None:
        """pyulog's arrays of one topic instance (field names as logged), or None."""
        return self._data.get((topic, multi_id))

    def keys(self) -> list[str]:
        keys = [f"{t}" if m == 0 else f"{t}.{m}" for t, m in self.topics() if t != "debug_array"]
        for k in (SANM_KEY, TRUTH_KEY):
            if len(self.table(k)):
                keys.append(k)
        return keys

    def table(self, key: str, *_ignored) -> Table:
        """SI columns of a topic (``name`` or ``name.<multi_id>``) or of the SANM / TRUTH
        arrays (``DEBUG_FLOAT_ARRAY.SANM`` / ``.TRUTH``); an empty Table if absent.
        Extra arguments (a tlog's source ids) are ignored: a ULog has one source."""
        if key not in self._tables:
            self._tables[key] = self._build(key)
        return self._tables[key]

    def _build(self, key: str) -> Table:
        if key in (SANM_KEY, TRUTH_KEY):
            return self._array_table(key)
        topic, _, mid = key.partition(".")
        d = self._data.get((topic, int(mid) if mid.isdigit() else 0))
        if d is None:
            return Table(key, [])
        cols = topic_columns(topic, d, self.t0_us or 0)
        return _ColumnTable(key, cols)

    def _array_table(self, key: str) -> Table:
        aid = layout.SANM_ARRAY_ID if key == SANM_KEY else layout.TRUTH_ARRAY_ID
        want = layout.SANM_ARRAY_NAME if key == SANM_KEY else layout.TRUTH_ARRAY_NAME
        parts = []
        for (topic, _), d in sorted(self._data.items()):
            if topic != "debug_array" or "id" not in d:
                continue
            names = _char_column(d, "name")
            sel = (d["id"] == aid) & (names == want)
            if np.any(sel):
                parts.append((d, sel))
        if not parts:
            return Table(key, [])
        ts = np.concatenate([d["timestamp"][s] for d, s in parts]).astype(np.int64)
        data = np.concatenate([np.stack([d[f"data[{i}]"][s] for i in range(layout.DEBUG_ARRAY_LEN)], axis=1)
                               for d, s in parts]).astype(float)
        order = np.argsort(ts, kind="stable")
        ts, data = ts[order], data[order]
        cols: dict[str, np.ndarray] = {"t_rel_s": (ts - (self.t0_us or 0)) * 1e-6, "time_s": ts * 1e-6,
                                       "t_log_s": ts * 1e-6}
        fields = layout.SANM_FIELDS if key == SANM_KEY else layout.TRUTH_FIELDS
        k = 0
        for name, n, _ in fields:
            cols[name] = data[:, k] if n == 1 else data[:, k:k + n]
            k += n
        return _ColumnTable(key, cols)


class _ColumnTable(Table):
    """A :class:`Table` built from columns (no per-row dicts until ``rows`` is read)."""

    def __init__(self, key: str, columns: dict[str, np.ndarray]):
        self.key = key
        self.columns = columns
        self._n = len(next(iter(columns.values()))) if columns else 0
        self._rows: list[dict] | None = None

    def __len__(self) -> int:
        return self._n

    @property
    def rows(self) -> list[dict]:  # type: ignore[override]  # built on first read; Table sets it in __init__
        if self._rows is None:
            self._rows = [{k: (tuple(float(x) for x in v[i]) if v.ndim == 2 else v[i].item())
                           for k, v in self.columns.items()} for i in range(self._n)]
        return self._rows


def _char_column(d: dict[str, np.ndarray], name: str) -> np.ndarray:
    """A uORB char[k] field (pyulog: ``name[0]`` .. ``name[k-1]`` int8) as str per row."""
    k = 0
    while f"{name}[{k}]" in d:
        k += 1
    if k == 0:
        return np.array([""] * len(d.get("timestamp", [])), dtype=object)
    raw = np.stack([d[f"{name}[{i}]"].astype(np.uint8) for i in range(k)], axis=1)
    return np.array([bytes(r).split(b"\x00", 1)[0].decode("utf-8", "replace") for r in raw], dtype=object)


_ARRAY_FIELD = re.compile(r"^(.*)\[(\d+)\]$")


def topic_columns(topic: str, d: dict[str, np.ndarray], t0_us: int) -> dict[str, np.ndarray]:
    """SI columns of one topic's pyulog arrays (module docstring): ``t_rel_s``,
    ``time_s`` (from ``timestamp``), then every field with its unit in the name; arrays
    (``q[0]`` ..) as one (N, k) column; ``timestamp_*`` fields (us) as ``*_s``."""
    units = UNITS.get(topic, {})
    out: dict[str, np.ndarray] = {}
    ts = d.get("timestamp")
    if ts is not None:
        out["t_rel_s"] = (ts.astype(np.int64) - t0_us) * 1e-6
        out["time_s"] = ts.astype(np.int64) * 1e-6
        out["t_log_s"] = out["time_s"]
    groups: dict[str, list[tuple[int, np.ndarray]]] = {}
    for name, col in d.items():
        if name == "timestamp" or name.startswith("_padding"):
            continue
        m = _ARRAY_FIELD.match(name)
        if m and "." not in m.group(1):
            groups.setdefault(m.group(1), []).append((int(m.group(2)), col))
            continue
        if name.startswith("timestamp_") or name.endswith("_timestamp"):
            if name.endswith("_timestamp"):
                base = name[:-len("_timestamp")] + "_time"
            else:
                base = "time_" + name[len("timestamp_"):]
            out[f"{base}_s"] = col.astype(np.int64) * 1e-6
            continue
        out[units.get(name, name)] = col
    for base, items in groups.items():
        items.sort()
        out[units.get(base, base)] = np.stack([c for _, c in items], axis=1)
    return out


def read_ulog(path: str | os.PathLike) -> ULogFlight:
    """Read a ULog (see the module docstring).

    Raises:
        NotATlogError: not a regular readable file, not a ULog, unreadable by pyulog, or
            mostly not ULog messages.
    """
    path = os.fspath(path)
    with open_regular_file(path, "ULog") as fh:
        buf = fh.read()
    if not buf:
        raise NotATlogError(f"{path}: empty file, not a ULog")
    if len(buf) < 16 or buf[:7] != ULOG_MAGIC:
        raise NotATlogError(f"{path}: not a ULog (no 'ULog' header magic in the first 16 bytes)")
    rep = ULogReadReport(path=path, bytes_total=len(buf))
    walk = _Walk(buf, rep)
    walk.run()
    rep.bytes_read += 16
    if rep.bytes_read < 0.5 * rep.bytes_total:
        raise NotATlogError(f"{path}: not a readable ULog: only {rep.bytes_read} of {rep.bytes_total} bytes "
                            f"form ULog messages")
    try:
        from pyulog import ULog
    except ImportError as exc:  # pragma: no cover - a dependency
        raise NotATlogError(f"{path}: reading a ULog needs pyulog ({exc})") from None
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            # a clean file goes to pyulog as it is (no copy); a damaged one without its damage
            data = walk.cleaned() if rep.damaged else buf
            del walk, buf
            ulog = ULog(io.BytesIO(data))
            del data
    except Exception as exc:  # pyulog raises ULogException, struct.error, KeyError, ...
        raise NotATlogError(f"{path}: damaged ULog: pyulog could not parse it "
                            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    rep.pyulog_warnings = [ln for ln in printed.getvalue().splitlines() if ln.strip()][:20]
    rep.file_corruption = bool(ulog.file_corruption)
    return ULogFlight(path, ulog, rep)
