"""The state feed: ODOMETRY from the autopilot -> :class:`VehicleState`, with its bookkeeping.

The controller steps once per state message, with ``dt`` from the messages' own
timestamps (``time_usec``); this module never looks at the wall clock for control
purposes. It records the wall time each state arrived only so that the safety rules
can tell a stale feed from a live one, and it measures the feed's rate in vehicle
time (so the rate check means the same in real time and in lockstep).
"""

from __future__ import annotations

from collections import deque
from typing import Optional

import numpy as np

from sanm_companion.core.types import VehicleState
from sanm_companion.mavlink import codec

__all__ = ["StateSource"]


class StateSource:
    """Turns ODOMETRY messages of one autopilot into states.

    Args:
        system, component: ids of the autopilot whose ODOMETRY is used (others ignored).
        rate_window: number of recent vehicle timestamps kept for :meth:`rate_hz`.

    Attributes:
        n_states: states accepted.
        n_rejected: ODOMETRY messages refused by the codec (non-finite, bad frame).
        n_foreign: ODOMETRY messages from another system or component.
        last: the last accepted state (``None`` before the first).
        last_wall_s: wall time the last state arrived (``nan`` before the first).
        last_error: the codec's message for the last refusal.
    """

    def __init__(self, system: int = 1, component: int = codec.AUTOPILOT_COMPONENT_ID,
                 rate_window: int = 64):
        self.system = system
        self.component = component
        self.n_states = 0
        self.n_rejected = 0
        self.n_foreign = 0
        self.last: Optional[VehicleState] = None
        self.last_wall_s = float("nan")
        self.last_error = ""
        self._times = deque(maxlen=rate_window)

    def accept(self, msg, wall_s: float) -> Optional[VehicleState]:
        """The state in ``msg`` if it is a good ODOMETRY of our autopilot, else ``None``.

        Args:
            msg: any pymavlink message.
            wall_s: wall time of arrival, s (staleness only).
        """
        if msg.get_type() != "ODOMETRY":
            return None
        if msg.get_srcSystem() != self.system or msg.get_srcComponent() != self.component:
            self.n_foreign += 1
            return None
        try:
            state = codec.odometry_to_state(msg)
        except codec.CodecError as exc:
            self.n_rejected += 1
            self.last_error = str(exc)
            return None
        self.n_states += 1
        self.last = state
        self.last_wall_s = wall_s
        self._times.append(state.t_s)
        return state

    def rate_hz(self, min_samples: int = 10) -> float:
        """Median rate of the recent states in vehicle time, Hz (``nan`` if too few).

        The median of the positive timestamp differences, so one duplicate or one late
        message does not move it.
        """
        if len(self._times) < min_samples:
            return float("nan")
        d = np.diff(np.asarray(self._times))
        d = d[d > 0]
        if d.size < min_samples - 1:
            return float("nan")
        return float(1.0 / np.median(d))

    def reset_rate(self) -> None:
        """Forget the timestamps used by :meth:`rate_hz` (after asking for a new rate)."""
        self._times.clear()
