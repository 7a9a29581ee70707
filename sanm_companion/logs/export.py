"""Exporting log messages in SI units as CSV or JSON Lines, or in mavlogdump's JSON
(``sanm-companion log export``).

Filters follow mavlogdump: ``--types`` / ``--nottypes`` take comma-separated fnmatch
patterns on message names (case-insensitive; the project's DEBUG_FLOAT_ARRAY layouts
also match as ``SANM`` / ``TRUTH``), ``--source-system`` / ``--source-component`` keep
one source.

Columns are the SI fields of :func:`sanm_companion.logs.reader.si_fields` (unit in the
name: ``lat_deg``, ``alt_m``, ``vx_m_s``, ``time_boot_s``) preceded by ``t_log_s``,
``t_rel_s``, ``src_system``, ``src_component``. In CSV an array field of k values
becomes k columns ``name[0]`` ... ``name[k-1]``; NaN is written as ``nan``.

* CSV holds one message type per file. With one matching type the CSV goes to ``-o``
  (or stdout); with several, ``-o`` is required and names a stem: ``OUT.csv`` becomes
  ``OUT.ODOMETRY.csv``, ``OUT.HEARTBEAT.csv``, ...
* JSON is JSON Lines in mavlogdump's shape: one object per message,
  ``{"meta": {"type", "t_log_s", "t_rel_s", "src_system", "src_component"},
  "data": {<SI columns>}}``, arrays as lists, NaN as ``null``; all types in one
  stream, file order.
* ``mavlogdump-json`` (tlogs only) is byte-compatible with the records of pymavlink's
  ``mavlogdump.py --format json``: one line per message, ``{"meta": {"type": NAME,
  "timestamp": TLOG_S}, "data": {raw field names and wire values}}``, made exactly as
  mavlogdump makes it (pymavlink's ``to_dict()`` without ``mavpackettype``, bytes as
  text, ``json.dumps`` defaults: NaN stays ``NaN``), with ``"srcSystem"`` and
  ``"srcComponent"`` in ``meta`` when asked (``--show-source``, as mavlogdump's). What
  differs by design: damaged bytes are skipped and reported on stderr instead of being
  printed as ``BAD_DATA`` records, and the filters also know the SANM/TRUTH array names.
  It streams: memory does not grow with the log.
* A PX4 ULog exports its topics the same way as CSV or JSON Lines: ``meta`` holds
  ``type`` (the topic, ``name.<multi_id>`` for a second instance, or
  ``DEBUG_FLOAT_ARRAY.SANM`` / ``.TRUTH`` for the project's arrays), ``t_rel_s`` and
  ``time_s`` (PX4's boot clock); columns as in :mod:`sanm_companion.logs.ulog`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import TextIO

from sanm_companion.logs.reader import Tlog, iter_rows, iter_selected, match_types

__all__ = ["ExportError", "export", "export_mavlogdump_json", "mavlogdump_record", "csv_header",
           "FORMATS"]

FORMATS = ("csv", "json", "mavlogdump-json")


_META = ("t_log_s", "t_rel_s", "src_system", "src_component")


class ExportError(ValueError):
    """The export cannot be written as asked (message says why)."""


def _flat(row: dict) -> dict:
    out = {}
    for k, v in row.items():
        if isinstance(v, tuple):
            for i, x in enumerate(v):
                out[f"{k}[{i}]"] = x
        else:
            out[k] = v
    return out


def csv_header(row: dict) -> list[str]:
    """CSV column names of one SI row (arrays expanded to ``name[i]``)."""
    return list(_flat(row))


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    return v


def _csv_value(v):
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    return v


def export(tlog: Tlog, fmt: str, out: str | None, patterns: Sequence[str] | None = None,
           exclude: Sequence[str] | None = None, src_system: int | None = None,
           src_component: int | None = None, stdout: TextIO | None = None) -> dict[str, int]:
    """Write the selected messages; returns rows written per type key.

    Args:
        fmt: ``"csv"`` or ``"json"``.
        out: output path (CSV with several types: a stem, see the module docstring);
            None writes to ``stdout``.

    Raises:
        ExportError: unknown format, nothing matched, or several CSV types to stdout.
    """
    stdout = stdout or sys.stdout
    if fmt == "mavlogdump-json":
        if getattr(tlog, "kind", "tlog") != "tlog":
            raise ExportError(f"{tlog.path}: mavlogdump-json is for MAVLink logs; a ULog holds uORB topics "
                              "(use --format json or csv)")
        return export_mavlogdump_json(tlog.records, out, patterns, exclude, src_system, src_component,
                                      stdout=stdout, path=tlog.path)
    if getattr(tlog, "kind", "tlog") == "ulog":
        rows = list(_ulog_rows(tlog, patterns, exclude))
    else:
        rows = list(iter_rows(tlog, patterns, exclude, src_system, src_component))
    if not rows:
        raise ExportError(f"{tlog.path}: no message matches types={','.join(patterns or ['*'])}"
                          f"{' nottypes=' + ','.join(exclude) if exclude else ''}"
                          f"{f' source-system={int(src_system)}' if src_system is not None else ''}"
                          f"{f' source-component={int(src_component)}' if src_component is not None else ''}"
                          f" (present: {', '.join(tlog.keys())})")
    counts: dict[str, int] = {}
    for k, _ in rows:
        counts[k] = counts.get(k, 0) + 1
    if fmt == "json":
        _write_json(rows, out, stdout)
        return counts
    if fmt != "csv":
        raise ExportError(f"unknown export format {fmt!r} ({', '.join(FORMATS)})")
    if len(counts) > 1 and not out:
        raise ExportError(f"CSV holds one message type per file and {len(counts)} types match "
                          f"({', '.join(counts)}): give -o STEM.csv or narrow --types")
    _write_csv(rows, counts, out, stdout)
    return counts


def _write_json(rows: list, out: str | None, stdout: TextIO) -> None:
    """One JSON object a line (``meta`` and ``data``) per row, to ``out`` or ``stdout``."""
    fh = open(out, "w", encoding="utf-8") if out else stdout  # noqa: SIM115  stdout is not ours to close
    try:
        for k, r in rows:
            meta = {"type": k, **{c: r[c] for c in _META if c in r}}
            data = {c: _json_value(v) for c, v in r.items() if c not in _META}
            fh.write(json.dumps({"meta": meta, "data": data}) + "\n")
    finally:
        if out:
            fh.close()


def _write_csv(rows: list, counts: dict[str, int], out: str | None, stdout: TextIO) -> None:
    """One CSV per type key: to ``out`` (one type), ``STEM.KEY.csv`` (several) or ``stdout``."""
    targets: dict[str, str | None] = {}
    if len(counts) == 1:
        targets[next(iter(counts))] = out
    else:
        assert out is not None  # export() refuses several CSV types without out
        stem, ext = os.path.splitext(out)
        for k in counts:
            targets[k] = f"{stem}.{k}{ext or '.csv'}"
    for key, path in targets.items():
        fh = open(path, "w", newline="", encoding="utf-8") if path else stdout  # noqa: SIM115  as above
        try:
            w = None
            for k, r in rows:
                if k != key:
                    continue
                flat = _flat(r)
                if w is None:
                    w = csv.DictWriter(fh, fieldnames=list(flat), extrasaction="ignore", restval="")
                    w.writeheader()
                w.writerow({c: _csv_value(v) for c, v in flat.items()})
        finally:
            if path:
                fh.close()


def _ulog_rows(flight, patterns, exclude):
    """``(key, SI row)`` of a ULog, topic by topic (each in time order)."""

    for key in flight.keys():  # noqa: SIM118  a ULogFlight: keys() only, not iterable
        if patterns and not match_types(key, patterns):
            continue
        if exclude and match_types(key, exclude):
            continue
        for r in flight.table(key).rows:
            yield key, r


def mavlogdump_record(rec, show_source: bool = False) -> str:
    """One record as the line ``mavlogdump.py --format json`` prints for it.

    Args:
        rec: a :class:`~sanm_companion.logs.reader.Record`.
        show_source: add ``srcSystem`` / ``srcComponent`` to ``meta`` (mavlogdump's
            ``--show-source``).
    """
    m = rec.msg
    ts = rec.t_log_us * 1.0e-6           # mavutil's tlog timestamp, the same float
    if m is None:
        m_type = f"UNKNOWN_{rec.msg_id}"
        data = {"data": list(rec.payload)}
    else:
        m_type = m.get_type()
        data = m.to_dict()
        del data["mavpackettype"]
        if "data" in data and type(data["data"]) is not dict:
            data["data"] = list(data["data"])
        for key in data:
            if type(data[key]) is bytes:
                data[key] = data[key].decode(errors="backslashreplace")
    meta = {"type": m_type, "timestamp": ts}
    if show_source:
        meta["srcSystem"] = rec.src_system
        meta["srcComponent"] = rec.src_component
    return json.dumps({"meta": meta, "data": data})


def export_mavlogdump_json(records, out: str | None, patterns: Sequence[str] | None = None,
                           exclude: Sequence[str] | None = None, src_system: int | None = None,
                           src_component: int | None = None, show_source: bool = False,
                           stdout: TextIO | None = None, path: str = "") -> dict[str, int]:
    """Write records as ``mavlogdump.py --format json`` lines (module docstring), streaming.

    Returns rows written per table key. Raises ExportError when nothing matched.
    """
    stdout = stdout or sys.stdout
    counts: dict[str, int] = {}
    fh = open(out, "w", encoding="utf-8") if out else stdout  # noqa: SIM115  stdout is not ours to close
    try:
        for key, rec in iter_selected(records, patterns, exclude, src_system, src_component):
            fh.write(mavlogdump_record(rec, show_source) + "\n")
            counts[key] = counts.get(key, 0) + 1
    finally:
        if out:
            fh.close()
    if not counts:
        raise ExportError(f"{path}: no message matches types={','.join(patterns or ['*'])}"
                          f"{' nottypes=' + ','.join(exclude) if exclude else ''}")
    return counts
