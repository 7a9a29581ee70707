"""The state feed: the autopilot's state messages -> :class:`VehicleState`, with its bookkeeping.

Two feeds, one per autopilot family (``StateSource(kind=...)``):

* ``"ODOMETRY"`` (PX4): one ODOMETRY (331) is one state, ``t_s`` its ``time_usec``.
* ``"LOCAL_POSITION_NED+ATTITUDE_QUATERNION"`` (ArduPilot, which has no ODOMETRY stream):
  one LOCAL_POSITION_NED (32) and one ATTITUDE_QUATERNION (31) make one state. ArduPilot
  sends the two from the same pass of its telemetry loop, with the same ``time_boot_ms``
  (on SITL always: its clock only moves between physics frames). They are paired by that
  stamp: a message whose partner of the same stamp (within :data:`PAIR_TOLERANCE_MS`, a
  millisecond tick between the two sends) has arrived, in either order, completes a state;
  the state's time is the attitude's stamp and the position is moved to it with its own
  velocity (``codec.local_position_attitude_to_state``). Each message is used once; one
  whose partner never comes is dropped when a newer one of its type arrives (counted in
  ``n_unpaired``), so a lost datagram costs one state, never a state built from two
  moments. The millisecond stamps are the state's time (``dt`` in whole ms).

**Velocity consistent with the position** (``velocity_bias_tau_s`` > 0; the ArduPilot
profile's 2 s): ArduPilot's LOCAL_POSITION_NED velocity is not the derivative of its
position (measured on the JSBSim quad: a 1-3 cm/s bias, 0.013 m/s standing on the ground,
(-0.020, +0.018) m/s in the figure-8 in wind, while its GPS-corrected position does not
drift by it). A law that integrates the velocity error (SANM's network and mass laws use
``E^T P B = p12 e_x + p22 e_v``) then settles at a position error of ``-(p22/p12)`` times the
bias (5-6 cm seen). The feed subtracts the bias, estimated as the first-order low-pass
(time constant ``velocity_bias_tau_s``) of ``v - dx/dt`` over successive states (ours).

The controller steps once per state, with ``dt`` from the messages' own timestamps; this
module never looks at the wall clock for control purposes. It records the wall time each
state arrived only so that the safety rules can tell a stale feed from a live one, and it
measures the feed's rate in vehicle time (so the rate check means the same in real time and
in lockstep).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from sanm_companion.core.types import VehicleState
from sanm_companion.mavlink import codec

__all__ = ["StateSource", "ODOMETRY", "POSITION_ATTITUDE", "STATE_KINDS", "PAIR_TOLERANCE_MS"]

ODOMETRY = "ODOMETRY"
POSITION_ATTITUDE = "LOCAL_POSITION_NED+ATTITUDE_QUATERNION"
STATE_KINDS = {ODOMETRY: ("ODOMETRY",), POSITION_ATTITUDE: ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")}
"""Feed kind -> the message types it is made of."""

PAIR_TOLERANCE_MS = 1
"""Largest stamp difference, ms, of a LOCAL_POSITION_NED and an ATTITUDE_QUATERNION paired
into one state (ours: one millisecond tick between two sends of one telemetry pass)."""


class StateSource:
    """Turns the state messages of one autopilot into states.

    Args:
        system, component: ids of the autopilot whose messages are used (others ignored).
        rate_window: number of recent vehicle timestamps kept for :meth:`rate_hz`.
        kind: :data:`ODOMETRY` or :data:`POSITION_ATTITUDE`.
        velocity_bias_tau_s: > 0: correct the velocity by the low-pass of ``v - dx/dt`` with
            this time constant, s (module docstring); 0: as received.

    Attributes:
        message_types: the message types this feed reads.
        n_states: states accepted.
        n_rejected: messages (or pairs) refused by the codec (non-finite, bad frame).
        n_foreign: state messages from another system or component.
        n_unpaired: POSITION_ATTITUDE: messages dropped without a partner of their stamp.
        velocity_bias_ned_m_s: the velocity bias subtracted now, NED, m/s, (3,).
        last: the last accepted state (``None`` before the first).
        last_wall_s: wall time the last state arrived (``nan`` before the first).
        last_error: the codec's message for the last refusal.
    """

    def __init__(self, system: int = 1, component: int = codec.AUTOPILOT_COMPONENT_ID,
                 rate_window: int = 64, kind: str = ODOMETRY, velocity_bias_tau_s: float = 0.0):
        if kind not in STATE_KINDS:
            raise ValueError(f"state feed kind must be one of {sorted(STATE_KINDS)}, got {kind!r}")
        if not (velocity_bias_tau_s >= 0.0):
            raise ValueError(f"velocity_bias_tau_s must be >= 0, got {velocity_bias_tau_s!r}")
        self.velocity_bias_tau_s = float(velocity_bias_tau_s)
        self.velocity_bias_ned_m_s = np.zeros(3)
        self._raw_prev: tuple[float, np.ndarray, np.ndarray] | None = None   # (t_s, x, v) of the last state as received
        self.kind = kind
        self.message_types = STATE_KINDS[kind]
        self.system = system
        self.component = component
        self.n_states = 0
        self.n_rejected = 0
        self.n_foreign = 0
        self.n_unpaired = 0
        self.last: VehicleState | None = None
        self.last_wall_s = float("nan")
        self.last_error = ""
        self._times: deque[float] = deque(maxlen=rate_window)
        self._pos = None   # the newest unpaired LOCAL_POSITION_NED
        self._att = None   # the newest unpaired ATTITUDE_QUATERNION

    def accept(self, msg, wall_s: float) -> VehicleState | None:
        """The state ``msg`` completes, if it is a good state message of our autopilot, else ``None``.

        Args:
            msg: any pymavlink message.
            wall_s: wall time of arrival, s (staleness only).
        """
        kind = msg.get_type()
        if kind not in self.message_types:
            return None
        if msg.get_srcSystem() != self.system or msg.get_srcComponent() != self.component:
            self.n_foreign += 1
            return None
        try:
            if kind == "ODOMETRY":
                state = codec.odometry_to_state(msg)
            else:
                paired = self._pair(kind, msg)
                if paired is None:
                    return None
                state = paired
        except codec.CodecError as exc:
            self.n_rejected += 1
            self.last_error = str(exc)
            return None
        if self.velocity_bias_tau_s > 0.0:
            state = self._unbias(state)
        self.n_states += 1
        self.last = state
        self.last_wall_s = wall_s
        self._times.append(state.t_s)
        return state

    def _pair(self, kind: str, msg) -> VehicleState | None:
        if kind == "LOCAL_POSITION_NED":
            other = self._att
            if self._pos is not None:
                self.n_unpaired += 1
            self._pos = msg
        else:
            other = self._pos
            if self._att is not None:
                self.n_unpaired += 1
            self._att = msg
        if other is None or abs(int(other.time_boot_ms) - int(msg.time_boot_ms)) > PAIR_TOLERANCE_MS:
            return None
        pos, att = self._pos, self._att
        self._pos = self._att = None
        return codec.local_position_attitude_to_state(pos, att)

    def _unbias(self, state: VehicleState) -> VehicleState:
        """The state with its velocity less the bias (module docstring)."""
        prev = self._raw_prev
        t, x, v = float(state.t_s), state.x_ned_m, state.v_ned_m_s
        if prev is not None:
            dt = t - prev[0]
            if 0.0 < dt <= 0.5:   # a gap or a restart: keep the estimate, do not learn from it
                d = 0.5 * (v + prev[2]) - (x - prev[1]) / dt     # mean velocity over dt vs displacement
                a = dt / (self.velocity_bias_tau_s + dt)
                self.velocity_bias_ned_m_s = self.velocity_bias_ned_m_s + a * (d - self.velocity_bias_ned_m_s)
        self._raw_prev = (t, x, v)
        return VehicleState(t_s=state.t_s, x_ned_m=x, v_ned_m_s=v - self.velocity_bias_ned_m_s, R=state.R,
                            Omega_frd_rad_s=state.Omega_frd_rad_s)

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
