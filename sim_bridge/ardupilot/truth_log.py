"""The simulator's truth as a ``.tlog``: DEBUG_FLOAT_ARRAY "TRUTH" records stamped in simulation time.

Self-contained (one small class) so it can be merged with the other autopilot backends'
writer. Layout: ``sanm_companion.mavlink.layout.TRUTH_FIELDS`` (the same array sim-bridge
sends on its GCS link, built by ``sim_bridge.link.codec.encode_truth``), from sysid 1 /
compid 1, ``time_usec`` and the tlog record stamp both ``round(t_s * 1e6)`` of the physics
clock. ``sanm-companion log summary|plot|export`` read it.

A record is written at most every ``1 / rate_hz`` of simulation time (the first state is
always written); ``rate_hz = 0`` writes every state offered. When the physics restarts
(its clock goes back to 0) the log simply continues with the new, smaller stamps.
"""

from __future__ import annotations

import os
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sanm_companion.mavlink.tlog_writer import TlogWriter
from sim_bridge.link.codec import encode_truth

__all__ = ["TruthLog"]


class TruthLog:
    """Append truth records to a tlog at a fixed simulation-time rate.

    Args:
        path: the ``.tlog`` to create (truncated; parent folders created). No I/O until
            :meth:`open`.
        rate_hz: records per simulated second (0: every state offered).
        sysid, compid: the MAVLink identity of the records.
    """

    def __init__(self, path: str | os.PathLike, rate_hz: float = 100.0, sysid: int = 1, compid: int = 1):
        if not rate_hz >= 0.0 or rate_hz == float("inf"):
            raise ValueError(f"truth-log rate must be >= 0 Hz, got {rate_hz!r}")
        self.path = os.fspath(path)
        self.period_s = 0.0 if rate_hz == 0 else 1.0 / rate_hz
        self._writer = TlogWriter(self.path)
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._next_t: float | None = None   # due time of the next record (None: the first is due)
        self._last_t = 0.0
        self.records = 0

    def open(self) -> TruthLog:
        """Create the file (raises OSError naming it if that fails)."""
        self._writer.open()
        return self

    def offer(self, t_s: float, truth) -> bool:
        """Write ``truth`` (a ``VehicleTruth`` at physics time ``t_s``) if a record is due; True if written."""
        if self._next_t is not None and self._last_t <= t_s < self._next_t - 1e-9:
            return False            # not due (a clock that went back is always due)
        self.write(t_s, truth)
        return True

    def write(self, t_s: float, truth) -> None:
        """Write one record now."""
        msg: Any = encode_truth(self._mav, t_s, truth)   # a pymavlink message (encode_truth says object)
        t_us = int(round(t_s * 1e6))
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self._writer.write(buf, t_us)
        self.records += 1
        self._next_t = t_s + self.period_s
        self._last_t = t_s

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._writer.close()

    def __enter__(self) -> TruthLog:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
