"""Per-link telemetry rates, driven by simulation time. Pure Python, no clock of its own.

Each message has an interval (s) or is off. :meth:`TelemetryScheduler.due` returns the
messages whose time has come at ``t_s`` and books the next slot one interval later, so
the long-run rate equals the requested rate whenever ``due`` is called at least that
often (the bridge calls it once per control period).
"""

from __future__ import annotations

import math

__all__ = ["TelemetryScheduler", "API_DEFAULT_RATES_HZ", "GCS_DEFAULT_RATES_HZ"]

# Defaults, Hz (PX4 "onboard" and "normal" profiles, with ODOMETRY as the state feed)
_EPS_S = 1e-6   # times within 1 us count as equal (float sums of intervals)

API_DEFAULT_RATES_HZ = {
    "ODOMETRY": 250.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE": 20.0, "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 10.0, "HIGHRES_IMU": 50.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 2.0,
    "GPS_RAW_INT": 5.0, "VFR_HUD": 4.0, "BATTERY_STATUS": 1.0, "HOME_POSITION": 0.5,
    "ACTUATOR_OUTPUT_STATUS": 10.0, "DEBUG_FLOAT_ARRAY": 0.0,
}
GCS_DEFAULT_RATES_HZ = {
    "ODOMETRY": 0.0, "ATTITUDE_QUATERNION": 10.0, "ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 5.0, "HIGHRES_IMU": 2.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0,
    "GPS_RAW_INT": 2.0, "VFR_HUD": 4.0, "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.5,
    "ACTUATOR_OUTPUT_STATUS": 2.0, "DEBUG_FLOAT_ARRAY": 10.0,
}


class TelemetryScheduler:
    """Intervals and next-due times for one link.

    Args:
        rates_hz: message name -> rate, Hz (0 = off). The defaults are kept so that
            SET_MESSAGE_INTERVAL with interval 0 ("default rate") can restore them.
        max_rate_hz: requests above this are served at this rate (the control rate limit).
    """

    def __init__(self, rates_hz: dict[str, float], max_rate_hz: float = 1000.0):
        self.defaults_hz = dict(rates_hz)
        self.max_rate_hz = float(max_rate_hz)
        self._interval_s: dict[str, float | None] = {}
        self._next_s: dict[str, float] = {}
        for name, hz in rates_hz.items():
            self._set_rate(name, hz, 0.0)

    def _set_rate(self, name: str, hz: float, t_s: float) -> None:
        if hz <= 0.0 or not math.isfinite(hz):
            self._interval_s[name] = None
        else:
            self._interval_s[name] = 1.0 / min(hz, self.max_rate_hz)
            self._next_s[name] = t_s

    def known(self, name: str) -> bool:
        """True if ``name`` can be scheduled on this link."""
        return name in self._interval_s

    def rate_hz(self, name: str) -> float:
        """Current rate of ``name``, Hz (0 if off or unknown)."""
        iv = self._interval_s.get(name)
        return 0.0 if iv is None else 1.0 / iv

    def interval_us(self, name: str) -> int:
        """MESSAGE_INTERVAL encoding: us, -1 if off, 0 unknown."""
        if name not in self._interval_s:
            return 0
        iv = self._interval_s[name]
        return -1 if iv is None else int(round(iv * 1e6))

    def set_interval_us(self, name: str, interval_us: float, t_s: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: us > 0 sets, -1 turns off, 0 restores the default.

        Returns False (nothing changed) for an unknown message or a bad interval.
        """
        if name not in self._interval_s or not math.isfinite(interval_us):
            return False
        if interval_us == 0:
            self._set_rate(name, self.defaults_hz.get(name, 0.0), t_s)
        elif interval_us < 0:
            if interval_us != -1:
                return False
            self._set_rate(name, 0.0, t_s)
        else:
            self._set_rate(name, 1e6 / interval_us, t_s)
        return True

    def due(self, t_s: float) -> list[str]:
        """Messages due at ``t_s`` (in the order of the rate table); books their next slot."""
        out = []
        for name, iv in self._interval_s.items():
            if iv is None:
                continue
            nxt = self._next_s[name]
            if nxt <= t_s + _EPS_S:
                out.append(name)
                nxt += iv
                if nxt <= t_s + _EPS_S:        # fell more than one interval behind: resync
                    nxt = t_s + iv
                self._next_s[name] = nxt
        return out
