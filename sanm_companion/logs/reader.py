"""Reading pymavlink ``.tlog`` files into SI values, streaming and tolerating damage.

A tlog is a concatenation of records: an 8-byte big-endian unsigned timestamp in
microseconds (the logger's clock: wall time for the daemon and MAVProxy, simulation
time for ``sanm-companion sim --log``), then one raw MAVLink 1 or 2 packet.

Reading is our own framing (not ``mavutil``), so that damage can be measured, and it
streams: the file is read in 1 MiB chunks and records are yielded one at a time
(:func:`stream_tlog`); memory does not grow with the log (except over one damaged
region, which is held until the reader resynchronises after it). A record's packet is
CRC-checked when it is framed but decoded by pymavlink only when ``Record.msg`` is
read, so a consumer that needs a few fields of a few types (``log summary``) pays
for what it reads.

* A record is accepted when its packet has a MAVLink magic byte (0xFE or 0xFD), a
  length that fits the file, a valid CRC (for message ids the dialect knows, with the
  message's ``crc_extra``, as pymavlink checks it), and a timestamp within
  ``[-10 s, +1 h]`` of the last good record. A timestamp outside that window is still
  accepted (and reported as a clock jump, removed from relative time) when the next
  two records chain consistently from it: companion computers without a real-time
  clock jump forward when NTP syncs.
* A record with an id the dialect does not know cannot be CRC-checked; it is accepted
  as *unknown* (counted by id, not decoded) when the record after it is well formed.
* Anything else is damage. The reader then resynchronises: it scans forward byte by
  byte (via the magic bytes) for the next offset that holds an acceptable record and
  resumes there. The skipped bytes form one *damaged region*; the number of records
  that looked framed inside it is reported as ``bad_records``.
* Bytes at the end of the file that do not form a whole record are a *truncated tail*.

Logger-clock anomalies inside the window are reported too (``ReadReport``), and kept
out of the relative time ``t_rel_s`` (the elapsed logging time every duration, rate
and timeline is computed from):

* a **backward step** (a stamp earlier than the one before it) does not move
  ``t_rel_s`` back; the steps are counted, with the largest and the first few;
* an **outlier stamp** (one record off by more than 10 ms while the records on both
  sides of it agree, as a flipped timestamp bit gives) does not move ``t_rel_s`` and
  is not used as the reference for the next record;
* a **forward jump** of more than 5 s between consecutive records is kept in
  ``t_rel_s`` (a tlog may really have had nothing to log) but listed.

A file is refused (:class:`NotATlogError`) when it is not a regular file (a FIFO, a
directory, a device: refused before it is read, so nothing blocks), is empty, holds no
acceptable record (in its first MiB: the rest is then not scanned), or when less than
half of its bytes belong to acceptable records:
that is not a damaged tlog, it is some other file.

The dialect is pymavlink's ``ardupilotmega`` (a superset of ``common``), so logs from
other tools decode as far as possible.

Output: :func:`read_tlog` gives :class:`Tlog` with ``records`` (:class:`Record`, file
order) and :meth:`Tlog.table`, one message type as columns of numpy arrays in SI
units with unit-suffixed names (see :func:`si_fields`).
"""

from __future__ import annotations

import fnmatch
import math
import os
import stat
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO

import numpy as np

from sanm_companion.mavlink import layout

__all__ = [
    "NotATlogError", "ReadReport", "Record", "Table", "Tlog", "read_tlog", "stream_tlog",
    "TlogStream", "open_regular_file", "si_fields", "record_key", "match_types", "iter_rows", "c_string",
]

_TS = struct.Struct(">Q")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_WINDOW_BACK_US = 10_000_000        # a record may be stamped up to 10 s before the last one
_WINDOW_FWD_US = 3_600_000_000      # ... and up to 1 h after it
_CHAIN = 2                          # records that must follow a clock jump consistently
_MAX_PACKET = 280                   # MAVLink 2: 10 header + 255 payload + 2 CRC + 13 signature
_LOOKAHEAD = (_CHAIN + 2) * (8 + _MAX_PACKET)   # bytes kept ahead of the read position
_CHUNK = 1 << 20                    # bytes read at a time
_PROBE_BYTES = 1 << 20              # a file with no acceptable record in its first MiB is refused
_OUTLIER_US = 10_000                # a stamp off by more than this, alone, is an outlier
_FORWARD_JUMP_US = 5_000_000        # forward steps longer than this are listed
_LISTED = 20                        # anomalies listed (all are counted)


class NotATlogError(ValueError):
    """The file is not a tlog (or not readable at all); the message names the file."""


_CODEC = None


def _mavlink():
    """A pymavlink ardupilotmega (superset of common) MAVLink 2 codec, no transport."""
    global _CODEC
    if _CODEC is None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink.dialects.v20 import ardupilotmega as dialect
        _CODEC = (dialect, dialect.MAVLink(None, srcSystem=255, srcComponent=0))
    return _CODEC


def _crc_function():
    try:
        from fastcrc.crc16 import mcrf4xx
        return mcrf4xx
    except Exception:  # pragma: no cover - pymavlink installs fastcrc
        from sanm_companion.mavlink.fastpath import mcrf4xx
        return mcrf4xx


def open_regular_file(path: str | os.PathLike, what: str = "log") -> BinaryIO:
    """Open ``path`` for binary reading if it is a regular file; NotATlogError otherwise.

    The file is opened non-blocking and checked with ``fstat`` before anything is read,
    so a FIFO (which would block until a writer appears), a directory or a device is
    refused at once with a one-line message naming the file and its kind.
    """
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        if isinstance(exc, IsADirectoryError):
            raise NotATlogError(f"{path}: is a directory, not a {what} file") from None
        raise NotATlogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode)
                    else "a character device" if stat.S_ISCHR(mode) else "a block device"
                    if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
            raise NotATlogError(f"{path}: is {kind}, not a {what} file (only regular files are read)")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        fh = os.fdopen(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise
    return fh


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
        clock_jumps: ``(offset, jump_s)`` of accepted timestamp jumps outside the window
            (removed from relative time).
        clock_backward_steps: records stamped earlier than the record before them.
        clock_backward_largest_s: the largest backward step, s (negative; 0 if none).
        clock_backward_total_s: sum of the backward steps, s (negative; 0 if none).
        clock_backward_at: ``(offset, step_s)`` of the first backward steps (20 listed).
        clock_outliers: records whose stamp was off alone (see the module docstring).
        clock_outliers_at: ``(offset, off_by_s)`` of the first outliers (20 listed).
        clock_forward_jumps: ``(offset, step_s)`` of forward steps > 5 s (20 listed).
        clock_forward_jumps_n: how many forward steps > 5 s there were.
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
    clock_backward_steps: int = 0
    clock_backward_largest_s: float = 0.0
    clock_backward_total_s: float = 0.0
    clock_backward_at: list[tuple[int, float]] = field(default_factory=list)
    clock_outliers: int = 0
    clock_outliers_at: list[tuple[int, float]] = field(default_factory=list)
    clock_forward_jumps: list[tuple[int, float]] = field(default_factory=list)
    clock_forward_jumps_n: int = 0

    @property
    def bytes_skipped(self) -> int:
        """Bytes in damaged regions plus the truncated tail."""
        return sum(n for _, n in self.damaged_regions) + self.truncated_tail_bytes

    @property
    def damaged(self) -> bool:
        return bool(self.damaged_regions or self.truncated_tail_bytes)

    @property
    def clock_anomalies(self) -> bool:
        """True if the logger's clock jumped, went backwards or had outlier stamps."""
        return bool(self.clock_jumps or self.clock_backward_steps or self.clock_outliers
                    or self.clock_forward_jumps_n)

    def as_dict(self) -> dict:
        return {
            "path": self.path, "bytes_total": self.bytes_total, "bytes_read": self.bytes_read,
            "bytes_skipped": self.bytes_skipped, "records": self.records,
            "unknown_ids": {str(k): v for k, v in sorted(self.unknown_ids.items())},
            "damaged_regions": [list(r) for r in self.damaged_regions],
            "bad_records": self.bad_records,
            "truncated_tail_bytes": self.truncated_tail_bytes,
            "clock_jumps": [list(j) for j in self.clock_jumps],
            "clock_backward_steps": self.clock_backward_steps,
            "clock_backward_largest_s": self.clock_backward_largest_s,
            "clock_backward_total_s": self.clock_backward_total_s,
            "clock_backward_at": [list(j) for j in self.clock_backward_at],
            "clock_outliers": self.clock_outliers,
            "clock_outliers_at": [list(j) for j in self.clock_outliers_at],
            "clock_forward_jumps": [list(j) for j in self.clock_forward_jumps],
            "clock_forward_jumps_n": self.clock_forward_jumps_n,
        }


class Record:
    """One accepted tlog record.

    Attributes:
        t_log_us: the tlog timestamp, us (logger clock).
        offset: byte offset of the record in the file.
        src_system, src_component: MAVLink source ids of the packet.
        msg_id: MAVLink message id.
        pkt: the raw MAVLink packet (bytes).
        t_rel_s: elapsed logger time since the first record, s (clock jumps, backward
            steps and outlier stamps removed; see the module docstring).
        msg: the decoded pymavlink message (decoded on first access), or ``None`` for
            an id the dialect does not know.
    """

    __slots__ = ("t_log_us", "offset", "src_system", "src_component", "msg_id", "pkt", "t_rel_s",
                 "known", "_msg")

    def __init__(self, t_log_us: int, offset: int, src_system: int, src_component: int,
                 msg_id: int, pkt: bytes, known: bool = True, t_rel_s: float = 0.0):
        self.t_log_us = t_log_us
        self.offset = offset
        self.src_system = src_system
        self.src_component = src_component
        self.msg_id = msg_id
        self.pkt = pkt
        self.known = known
        self.t_rel_s = t_rel_s
        self._msg = False

    @property
    def msg(self):
        m = self._msg
        if m is False:
            m = None
            if self.known:
                try:
                    m = _mavlink()[1].decode(bytearray(self.pkt))
                except Exception:  # CRC was checked when framing; anything else: unknown
                    m = None
            self._msg = m
        return m

    @property
    def payload(self) -> bytes:
        """The MAVLink payload as sent (MAVLink 2 may have cut trailing zeros)."""
        p = self.pkt
        if p[0] == _MAGIC_V2:
            return p[10:10 + p[1]]
        return p[6:6 + p[1]]

    @property
    def type(self) -> str:
        """MAVLink message name (``UNKNOWN_<id>`` for ids the dialect does not know)."""
        name = _names().get(self.msg_id) if self.known else None
        return name if name is not None else f"UNKNOWN_{self.msg_id}"


_NAMES: dict[int, str] | None = None


def _names() -> dict[int, str]:
    global _NAMES
    if _NAMES is None:
        dialect = _mavlink()[0]
        _NAMES = {i: c.msgname for i, c in dialect.mavlink_map.items()}
    return _NAMES


def message_name(msg_id: int) -> str:
    """MAVLink message name of an id in the dialect, ``UNKNOWN_<id>`` otherwise."""
    return _names().get(msg_id, f"UNKNOWN_{msg_id}")


def _frame_len(buf, i: int) -> int | None:
    """Packet length at buffer index ``i`` (magic byte), or None if no header is there."""
    n = len(buf)
    if i >= n:
        return None
    magic = buf[i]
    if magic == _MAGIC_V2:
        if i + 10 > n:
            return None
        sig = 13 if buf[i + 2] & 0x01 else 0
        return 10 + buf[i + 1] + 2 + sig
    if magic == _MAGIC_V1:
        if i + 6 > n:
            return None
        return 6 + buf[i + 1] + 2
    return None


class _Framer:
    """Streaming tlog framing over a file (see the module docstring).

    Offsets are absolute (bytes from the start of the file). ``buf`` holds the bytes
    ``[base, base + len(buf))`` of the file; ``n`` is the file size.
    """

    def __init__(self, fh: BinaryIO, size: int, path: str):
        self.fh = fh
        self.n = size
        self.buf = b""
        self.base = 0
        dialect = _mavlink()[0]
        self.extra = {i: bytes((c.crc_extra,)) for i, c in dialect.mavlink_map.items()}
        self.crc = _crc_function()
        self.report = ReadReport(path=path, bytes_total=size)

    # -- buffer -----------------------------------------------------------------------
    def _fill(self, keep_from: int, need_to: int) -> None:
        """Make ``buf`` cover ``[keep_from, need_to)`` (as far as the file goes)."""
        end = self.base + len(self.buf)
        if need_to <= end or end >= self.n:
            return
        want = max(need_to - end, _CHUNK)
        parts, got = [], 0
        while got < want:
            more = self.fh.read(want - got)
            if not more:
                break
            parts.append(more)
            got += len(more)
        if end + got < self.n and got < want:   # the file got shorter while read
            self.n = end + got
        self.buf = self.buf[keep_from - self.base:] + b"".join(parts)
        self.base = keep_from

    def _byte(self, p: int) -> int:
        return self.buf[p - self.base]

    # -- one record -------------------------------------------------------------------
    def _try(self, p: int, last_ts: int | None, chain: bool = True):
        """Try to accept a record at ``p`` (``buf`` must cover ``p`` + lookahead).

        Returns ``(status, record_or_None, end)``; status is ``"ok"``, ``"unknown"``,
        ``"jump"``, ``"short"`` (does not fit the file) or ``"bad"``.
        """
        buf, n, base = self.buf, self.n, self.base
        i = p - base
        if p + 8 + 6 > n:
            return "short", None, n
        L = _frame_len(buf, i + 8)
        if L is None:
            return ("short" if p + 8 + 10 > n and buf[i + 8] == _MAGIC_V2 else "bad"), None, p
        end = p + 8 + L
        if end > n:
            return "short", None, n
        ts = _TS.unpack_from(buf, i)[0]
        j = i + 8
        if buf[j] == _MAGIC_V2:
            if buf[j + 2] & 0xFE:           # incompatibility flags other than signing
                return "bad", None, p
            msg_id = buf[j + 7] | (buf[j + 8] << 8) | (buf[j + 9] << 16)
            sysid, compid = buf[j + 5], buf[j + 6]
            crc_end = j + 10 + buf[j + 1]
        else:
            msg_id, sysid, compid = buf[j + 5], buf[j + 3], buf[j + 4]
            crc_end = j + 6 + buf[j + 1]
        extra = self.extra.get(msg_id)
        if extra is not None:
            if self.crc(buf[j + 1:crc_end] + extra) != buf[crc_end] | (buf[crc_end + 1] << 8):
                return "bad", None, p
        elif end != n and not self._framed(end):
            # cannot check a CRC: require the next record to be well framed, or EOF
            return "bad", None, p
        rec = Record(ts, p, sysid, compid, msg_id, buf[j:end - base], extra is not None)
        if last_ts is None or (last_ts - _WINDOW_BACK_US <= ts <= last_ts + _WINDOW_FWD_US):
            return ("ok" if extra is not None else "unknown"), rec, end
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
        L = _frame_len(self.buf, p - self.base + 8)
        return L is not None and p + 8 + L <= self.n

    # -- resynchronisation ------------------------------------------------------------
    def _resync(self, p: int, last_ts: int | None):
        """First acceptable record after ``p``: ``(q, status, rec, end)`` or None.

        Bytes from ``p`` on stay in the buffer (the damaged region is counted later).
        """
        q = p + 1
        while True:
            if self.report.records == 0 and q > _PROBE_BYTES:
                return None     # nothing acceptable in the first MiB: not a tlog, do not scan on
            self._fill(p, q + 8 + _LOOKAHEAD)
            buf, base = self.buf, self.base
            lo = q + 8 - base
            a = buf.find(b"\xfd", lo)
            b = buf.find(b"\xfe", lo)
            cands = [x for x in (a, b) if x >= 0]
            if not cands:
                if base + len(buf) >= self.n:
                    return None
                q = base + len(buf) - 8     # nothing in this chunk: read on
                continue
            m = min(cands) + base
            q = m - 8
            self._fill(p, q + _LOOKAHEAD)
            st, rec, end = self._try(q, last_ts)
            if st in ("ok", "unknown", "jump"):
                return q, st, rec, end
            q += 1

    def _count_framed(self, start: int, stop: int) -> int:
        """Records that look framed in [start, stop) (walking lengths where possible)."""
        buf, base = self.buf, self.base
        count, p = 0, start
        while p < stop:
            L = _frame_len(buf, p - base + 8) if p + 8 < stop else None
            if L is not None and p + 8 + L <= stop:
                count += 1
                p += 8 + L
            else:
                nxt = [x for x in (buf.find(b"\xfd", p - base + 9, stop - base),
                                   buf.find(b"\xfe", p - base + 9, stop - base)) if x >= 0]
                if not nxt:
                    break
                p = min(nxt) + base - 8
        return max(count, 1)

    def _looks_truncated(self, p: int) -> bool:
        """True if the bytes from p to EOF are the beginning of one record cut short."""
        if p + 8 >= self.n:
            return True
        i = p - self.base
        if self.buf[i + 8] not in (_MAGIC_V1, _MAGIC_V2):
            return False
        L = _frame_len(self.buf, i + 8)
        return L is None or p + 8 + L > self.n

    # -- the whole file ---------------------------------------------------------------
    def records(self) -> Iterator[Record]:
        rep = self.report
        p, last_ts = 0, None
        ref_ts = None           # the stamp relative time advances from (outliers excluded)
        t_rel = 0.0
        extra_of, crc, unpack_ts = self.extra.get, self.crc, _TS.unpack_from
        while p < self.n:
            if p + _LOOKAHEAD > self.base + len(self.buf):
                self._fill(p, p + _LOOKAHEAD)
            # the common case inline (an unsigned MAVLink 2 packet of a known id, stamp in
            # the window); everything else through _try, which gives the same answer
            buf, base = self.buf, self.base
            i = p - base
            rec = None
            if i + 20 <= len(buf) and buf[i + 8] == _MAGIC_V2 and buf[i + 10] == 0:
                L = buf[i + 9]
                end = p + 20 + L
                if end <= self.n:
                    j = i + 8
                    msg_id = buf[j + 7] | (buf[j + 8] << 8) | (buf[j + 9] << 16)
                    extra = extra_of(msg_id)
                    c = j + 10 + L
                    if extra is not None and crc(buf[j + 1:c] + extra) == buf[c] | (buf[c + 1] << 8):
                        ts = unpack_ts(buf, i)[0]
                        if last_ts is None or last_ts - _WINDOW_BACK_US <= ts <= last_ts + _WINDOW_FWD_US:
                            rec = Record(ts, p, buf[j + 5], buf[j + 6], msg_id, buf[j:c + 2])
                            st = "ok"
            if rec is None:
                st, rec, end = self._try(p, last_ts)
            if st == "bad" or st == "short":
                found = self._skip_damage(p, last_ts, st)
                if found is None:
                    return
                p, st, rec, end = found
            ts = rec.t_log_us
            if ref_ts is None:
                ref_ts = ts
            elif st == "jump":
                assert last_ts is not None  # _try answers "jump" only after a first stamp
                rep.clock_jumps.append((rec.offset, (ts - last_ts) * 1e-6))
                ref_ts = ts
            else:
                adv = self._advance(rec, ts - ref_ts, end, ref_ts)
                if adv is not None:
                    t_rel += adv
                    ref_ts = ts
            rec.t_rel_s = t_rel
            if not rec.known:
                rep.unknown_ids[rec.msg_id] = rep.unknown_ids.get(rec.msg_id, 0) + 1
            rep.records += 1
            rep.bytes_read += end - p
            last_ts = ts
            yield rec
            p = end

    def _skip_damage(self, p: int, last_ts, st: str):
        """Damage (``st`` "bad") or a cut (``st`` "short") at byte ``p``: recorded in the report;
        ``(q, st, rec, end)`` of the next good record at ``q``, or None if none follows."""
        rep = self.report
        found = self._resync(p, last_ts)
        if found is None:
            if st == "short" or self._looks_truncated(p):
                rep.truncated_tail_bytes = self.n - p
            else:
                rep.damaged_regions.append((p, self.n - p))
                rep.bad_records += self._count_framed(p, self.n)
            return None
        q = found[0]
        rep.damaged_regions.append((p, q - p))
        rep.bad_records += self._count_framed(p, q)
        return found

    def _advance(self, rec: Record, d: int, end: int, ref_ts: int) -> float | None:
        """The relative time (s) a record ``d`` us after the reference stamp adds (0 for a step
        back, counted), or None for an outlier (counted; the reference stays)."""
        if d > _OUTLIER_US or d < -_OUTLIER_US:
            kept = self._unless_outlier(rec, d, end, ref_ts)
            if kept is None:
                return None
            d = kept
        if d < 0:
            self._note_backward_step(rec, d)
            return 0.0
        if d > _FORWARD_JUMP_US:
            self._note_forward_jump(rec, d)
        return d * 1e-6

    def _unless_outlier(self, rec: Record, d: int, end: int, ref_ts: int) -> int | None:
        """``d`` (us from the reference stamp), or None (counted) if this stamp alone is off:
        the record after it agrees with the reference."""
        nxt = self._next_stamp(end)
        if nxt is not None and abs(nxt - ref_ts) * 2 < abs(d):
            rep = self.report
            rep.clock_outliers += 1
            if len(rep.clock_outliers_at) < _LISTED:
                rep.clock_outliers_at.append((rec.offset, d * 1e-6))
            return None
        return d

    def _note_backward_step(self, rec: Record, d: int) -> None:
        """The clock stepped back by ``-d`` us at ``rec``: counted (relative time holds)."""
        rep = self.report
        rep.clock_backward_steps += 1
        rep.clock_backward_total_s += d * 1e-6
        rep.clock_backward_largest_s = min(rep.clock_backward_largest_s, d * 1e-6)
        if len(rep.clock_backward_at) < _LISTED:
            rep.clock_backward_at.append((rec.offset, d * 1e-6))

    def _note_forward_jump(self, rec: Record, d: int) -> None:
        """A forward step of ``d`` us at ``rec``, longer than a gap: counted (kept in the duration)."""
        rep = self.report
        rep.clock_forward_jumps_n += 1
        if len(rep.clock_forward_jumps) < _LISTED:
            rep.clock_forward_jumps.append((rec.offset, d * 1e-6))

    def _next_stamp(self, p: int) -> int | None:
        """The raw timestamp of the record at ``p`` if one looks framed there."""
        if not self._framed(p):
            return None
        return _TS.unpack_from(self.buf, p - self.base)[0]


class TlogStream:
    """A tlog read record by record (see :func:`stream_tlog`).

    Iterate it once for the records (file order, ``t_rel_s`` set); ``report`` fills as
    it goes; :meth:`check` (called at the end of the iteration) raises
    :class:`NotATlogError` if the file turned out not to be a tlog.
    """

    def __init__(self, path: str, fh: BinaryIO, size: int):
        self.path = path
        self._fh = fh
        self._framer = _Framer(fh, size, path)
        self.report = self._framer.report
        self.first_t_log_us: int | None = None
        self.last_t_log_us: int | None = None
        self.last_t_rel_s = 0.0

    def __iter__(self) -> Iterator[Record]:
        try:
            for rec in self._framer.records():
                if self.first_t_log_us is None:
                    self.first_t_log_us = rec.t_log_us
                self.last_t_log_us = rec.t_log_us
                self.last_t_rel_s = rec.t_rel_s
                yield rec
        finally:
            self._fh.close()
        self.check()

    def check(self) -> None:
        """Raise :class:`NotATlogError` if what was read is not a tlog."""
        rep, path = self.report, self.path
        if rep.records == 0:
            raise NotATlogError(
                f"{path}: not a tlog (no MAVLink record with a valid checksum in {rep.bytes_total} bytes; "
                "a tlog is 8-byte big-endian us timestamps, each followed by a MAVLink packet)")
        if rep.bytes_read < 0.5 * rep.bytes_total:
            raise NotATlogError(
                f"{path}: not a tlog: only {rep.bytes_read} of {rep.bytes_total} bytes form "
                f"timestamped MAVLink records ({rep.records} records)")

    def close(self) -> None:
        self._fh.close()


def stream_tlog(path: str | os.PathLike) -> TlogStream:
    """Open a tlog for streaming (see the module docstring).

    Raises:
        NotATlogError: missing/unreadable file, not a regular file, or empty. A file
            that is not a tlog is refused when the iteration ends (``TlogStream.check``).
    """
    path = os.fspath(path)
    fh = open_regular_file(path, "tlog")
    size = os.fstat(fh.fileno()).st_size
    if size == 0:
        fh.close()
        raise NotATlogError(f"{path}: empty file, not a tlog")
    return TlogStream(path, fh, size)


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


def c_string(v) -> str:
    """A MAVLink char[] field as text: up to the first NUL, bytes decoded as UTF-8 (bad bytes replaced)."""
    if isinstance(v, (bytes, bytearray)):
        return v.split(b"\x00", 1)[0].decode("utf-8", "replace")
    return str(v).split("\x00", 1)[0]


def _dfa_key(msg) -> str:
    return dfa_key(msg.array_id, c_string(msg.name))


_DFA_HEAD = struct.Struct("<QH10s")


def dfa_header(payload: bytes) -> tuple[int, int, str]:
    """``(time_usec, array_id, name)`` of a DEBUG_FLOAT_ARRAY payload (MAVLink 2 may
    have cut trailing zeros; they are put back)."""
    if len(payload) < 20:
        payload = payload + bytes(20 - len(payload))
    t, aid, name = _DFA_HEAD.unpack_from(payload)
    return t, aid, name.split(b"\x00", 1)[0].decode("utf-8", "replace")


def dfa_key(array_id: int, name: str) -> str:
    """Table key of a DEBUG_FLOAT_ARRAY with this id and name (see :func:`record_key`)."""
    if array_id == layout.SANM_ARRAY_ID and name == layout.SANM_ARRAY_NAME:
        return "DEBUG_FLOAT_ARRAY.SANM"
    if array_id == layout.TRUTH_ARRAY_ID and name == layout.TRUTH_ARRAY_NAME:
        return "DEBUG_FLOAT_ARRAY.TRUTH"
    return "DEBUG_FLOAT_ARRAY"


def record_key(rec: Record) -> str:
    """Table key of a record: the message name, with the project's DEBUG_FLOAT_ARRAY
    layouts split out as ``DEBUG_FLOAT_ARRAY.SANM`` and ``DEBUG_FLOAT_ARRAY.TRUTH``."""
    if rec.msg_id == 350 and rec.known:
        _, aid, name = dfa_header(rec.payload)
        return dfa_key(aid, name)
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
            out[col] = c_string(v)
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

    kind = "tlog"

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
    """Read a whole tlog into memory (see the module docstring for framing, damage and
    refusal rules; :func:`stream_tlog` reads without keeping the records).

    Raises:
        NotATlogError: missing/unreadable/non-regular file, empty file, or not a tlog.
    """
    stream = stream_tlog(path)
    records = list(stream)
    return Tlog(stream.path, records, stream.report)


def iter_rows(tlog: Tlog | Iterable[Record], patterns: Sequence[str] | None = None,
              exclude: Sequence[str] | None = None, src_system: int | None = None,
              src_component: int | None = None) -> Iterable[tuple[str, dict]]:
    """``(key, si_row)`` in file order, filtered like mavlogdump (see :func:`match_types`)."""
    for key, r in iter_selected(tlog, patterns, exclude, src_system, src_component):
        yield key, si_fields(r)


def iter_selected(tlog: Tlog | Iterable[Record], patterns: Sequence[str] | None = None,
                  exclude: Sequence[str] | None = None, src_system: int | None = None,
                  src_component: int | None = None) -> Iterable[tuple[str, Record]]:
    """``(key, record)`` in file order, filtered like mavlogdump (see :func:`match_types`)."""
    records = tlog.records if isinstance(tlog, Tlog) else tlog
    verdict: dict[str, bool] = {}
    for r in records:
        if src_system is not None and r.src_system != src_system:
            continue
        if src_component is not None and r.src_component != src_component:
            continue
        key = record_key(r)
        ok = verdict.get(key)
        if ok is None:
            ok = verdict[key] = ((not patterns or match_types(key, patterns))
                                 and not (exclude and match_types(key, exclude)))
        if ok:
            yield key, r
