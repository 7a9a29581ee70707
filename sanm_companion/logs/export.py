"""Exporting tlog messages in SI units as CSV or JSON Lines (``sanm-companion log export``).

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
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from typing import Sequence, TextIO

from sanm_companion.logs.reader import Tlog, iter_rows

__all__ = ["ExportError", "export", "csv_header"]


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
    rows = list(iter_rows(tlog, patterns, exclude, src_system, src_component))
    if not rows:
        raise ExportError(f"{tlog.path}: no message matches types={','.join(patterns or ['*'])}"
                          f"{' nottypes=' + ','.join(exclude) if exclude else ''}"
                          f"{' source-system=%d' % src_system if src_system is not None else ''}"
                          f"{' source-component=%d' % src_component if src_component is not None else ''}"
                          f" (present: {', '.join(tlog.keys())})")
    counts: dict[str, int] = {}
    for k, _ in rows:
        counts[k] = counts.get(k, 0) + 1
    if fmt == "json":
        fh = open(out, "w", encoding="utf-8") if out else stdout
        try:
            for k, r in rows:
                meta = {"type": k, **{c: r[c] for c in _META}}
                data = {c: _json_value(v) for c, v in r.items() if c not in _META}
                fh.write(json.dumps({"meta": meta, "data": data}) + "\n")
        finally:
            if out:
                fh.close()
        return counts
    if fmt != "csv":
        raise ExportError(f"unknown export format {fmt!r} (csv or json)")
    if len(counts) > 1 and not out:
        raise ExportError(f"CSV holds one message type per file and {len(counts)} types match "
                          f"({', '.join(counts)}): give -o STEM.csv or narrow --types")
    targets: dict[str, str | None] = {}
    if len(counts) == 1:
        targets[next(iter(counts))] = out
    else:
        stem, ext = os.path.splitext(out)
        for k in counts:
            targets[k] = f"{stem}.{k}{ext or '.csv'}"
    for key, path in targets.items():
        fh = open(path, "w", newline="", encoding="utf-8") if path else stdout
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
    return counts
