"""Build a reference trajectory from a scenario's ``[trajectory]`` table.

Schema (every key carries its unit; unknown keys and out-of-range values are refused
with a :class:`~sanm_companion.config.validate.ConfigError` naming the file and the key).
Positions are NED in metres: altitude is negative z (2 m up is ``z = -2``). Yaw is the
NED yaw in radians (0 = north, pi/2 = east).

``type`` (string, required): ``"hover"``, ``"point_to_point"``, ``"circle"`` or ``"figure8"``.

``type = "hover"`` -> :class:`~sanm_companion.core.trajectory.Hover`
    ``position_ned_m``  [3 numbers], m, required.
    ``yaw_rad``         number, rad, default 0.
    ``duration_s``      number > 0, s, default: unbounded (omit the key).

``type = "point_to_point"`` -> :class:`~sanm_companion.core.trajectory.PointToPoint`
    ``start_ned_m``     [3 numbers], m, required.
    ``end_ned_m``       [3 numbers], m, required.
    ``duration_s``      number > 0, s, required (move time; the end point is held after).
    ``start_yaw_rad``   number, rad, default 0.
    ``end_yaw_rad``     number, rad, default ``start_yaw_rad``.

``type = "circle"`` -> :class:`~sanm_companion.core.trajectory.Circle`
    ``center_ned_m``    [3 numbers], m, required (its z is the altitude).
    ``radius_m``        number > 0, m, required.
    ``period_s``        number > 0, s, required (one lap at full speed).
    ``phase_rad``       number, rad, default 0 (start angle about the centre, 0 = north of it).
    ``direction``       ``"clockwise"`` (default, north -> east seen from above) or
                        ``"counterclockwise"``.
    ``yaw_mode``        ``"fixed"`` (default) or ``"velocity"`` (heading along the path).
    ``yaw_rad``         number, rad, default 0; only with ``yaw_mode = "fixed"``.
    ``ramp_s``          number >= 0, s, default 0 (smooth start/stop ramp length).
    ``duration_s``      number > 0, s, default unbounded; must be >= 2 ``ramp_s``.

``type = "figure8"`` -> :class:`~sanm_companion.core.trajectory.Figure8`
    ``center_ned_m``    [3 numbers], m, required.
    ``amplitude_m``     [2 numbers > 0], m, default [1.25, 0.75]: x = cx + ax sin(w t),
                        y = cy + ay sin(2 w t), w = 2 pi / period_s.
    ``period_s``        number > 0, s, default 2 pi.
    ``yaw_mode``, ``yaw_rad``, ``ramp_s``, ``duration_s``: as for ``circle``.

Example (the ``figure8_wind`` scenario's pattern, 2 m above the origin)::

    [trajectory]
    type = "figure8"
    center_ned_m = [0.0, 0.0, -2.0]
    amplitude_m = [1.25, 0.75]
    period_s = 6.283185307179586
    ramp_s = 2.0
    duration_s = 40.0
"""

from __future__ import annotations

import math

from sanm_companion.config.validate import Table
from sanm_companion.core.trajectory import DIRECTIONS, YAW_MODES, Circle, Figure8, Hover, PointToPoint, Trajectory

__all__ = ["trajectory_from_table", "TRAJECTORY_TYPES"]


# Ranges of the keys (ours): wide enough for any flight, narrow enough that every value
# gives finite derivatives through snap (a 1e-300 s period or ramp overflows them).
POS_MAX_M = 1e5
SIZE_MIN_M = 1e-3
SIZE_MAX_M = 1e4
PERIOD_RANGE_S = (0.5, 1e5)
DURATION_RANGE_S = (1e-2, 86400.0)
RAMP_MIN_S = 0.05
RAMP_MAX_S = 1e4
YAW_MAX_RAD = 100.0

#: Values accepted for ``[trajectory] type``.
TRAJECTORY_TYPES = ("hover", "point_to_point", "circle", "figure8")


def trajectory_from_table(t: Table) -> Trajectory:
    """Build the trajectory described by a ``[trajectory]`` table.

    Args:
        t: the section, e.g. ``Table.load(path).section("trajectory")``; every key of it
            is read and :meth:`Table.done` refuses the rest.

    Returns:
        A :class:`Hover`, :class:`PointToPoint`, :class:`Circle` or :class:`Figure8`
        (all with ``sample(t_s) -> TrajectorySample`` and ``duration_s``).

    Raises:
        ConfigError: naming ``t.file`` and the dotted key: unknown type or key, wrong
            value type, wrong vector length, or a value out of range (see the module
            docstring for every key, unit and default).
    """
    kind = t.str("type", choices=TRAJECTORY_TYPES)
    traj: Trajectory
    if kind == "hover":
        traj = Hover(position_ned_m=t.vector("position_ned_m", 3, lo=-POS_MAX_M, hi=POS_MAX_M),
                     yaw_rad=t.float("yaw_rad", 0.0, lo=-YAW_MAX_RAD, hi=YAW_MAX_RAD),
                     duration_s=_duration(t, required=False))
    elif kind == "point_to_point":
        start_yaw = t.float("start_yaw_rad", 0.0, lo=-YAW_MAX_RAD, hi=YAW_MAX_RAD)
        traj = PointToPoint(start_ned_m=t.vector("start_ned_m", 3, lo=-POS_MAX_M, hi=POS_MAX_M),
                            end_ned_m=t.vector("end_ned_m", 3, lo=-POS_MAX_M, hi=POS_MAX_M),
                            duration_s=_duration(t, required=True),
                            start_yaw_rad=start_yaw,
                            end_yaw_rad=t.float("end_yaw_rad", start_yaw, lo=-YAW_MAX_RAD, hi=YAW_MAX_RAD))
    elif kind == "circle":
        center = t.vector("center_ned_m", 3, lo=-POS_MAX_M, hi=POS_MAX_M)
        radius = t.float("radius_m", lo=SIZE_MIN_M, hi=SIZE_MAX_M)
        period = t.float("period_s", lo=PERIOD_RANGE_S[0], hi=PERIOD_RANGE_S[1])
        phase = t.float("phase_rad", 0.0, lo=-YAW_MAX_RAD, hi=YAW_MAX_RAD)
        direction = t.str("direction", "clockwise", choices=DIRECTIONS)
        yaw_mode, yaw, ramp, duration = _pattern_common(t)
        traj = Circle(center_ned_m=center, radius_m=radius, period_s=period, yaw_rad=yaw,
                      yaw_mode=yaw_mode, phase_rad=phase, direction=direction, ramp_s=ramp,
                      duration_s=duration)
    else:  # figure8
        center = t.vector("center_ned_m", 3, lo=-POS_MAX_M, hi=POS_MAX_M)
        amplitude = t.vector("amplitude_m", 2, [1.25, 0.75], lo=SIZE_MIN_M, hi=SIZE_MAX_M)
        period = t.float("period_s", 2.0 * math.pi, lo=PERIOD_RANGE_S[0], hi=PERIOD_RANGE_S[1])
        yaw_mode, yaw, ramp, duration = _pattern_common(t)
        traj = Figure8(center_ned_m=center, amplitude_m=(amplitude[0], amplitude[1]),
                       period_s=period, yaw_rad=yaw, yaw_mode=yaw_mode, ramp_s=ramp,
                       duration_s=duration)
    t.done()
    return traj


def _duration(t: Table, required: bool) -> float:
    """``duration_s`` > 0 (s); when optional and absent, unbounded (``math.inf``)."""
    if required or t.has("duration_s"):
        return t.float("duration_s", lo=DURATION_RANGE_S[0], hi=DURATION_RANGE_S[1])
    return math.inf


def _pattern_common(t: Table):
    yaw_mode = t.str("yaw_mode", "fixed", choices=YAW_MODES)
    if yaw_mode == "velocity" and t.has("yaw_rad"):
        raise t.error("yaw_rad", 'not used with yaw_mode = "velocity" (the heading follows the '
                      "path); remove it or use yaw_mode = \"fixed\"")
    yaw = t.float("yaw_rad", 0.0, lo=-YAW_MAX_RAD, hi=YAW_MAX_RAD)
    ramp = t.float("ramp_s", 0.0, lo=0.0, hi=RAMP_MAX_S)
    if 0.0 < ramp < RAMP_MIN_S:
        raise t.error("ramp_s", f"must be 0 (no ramp) or at least {RAMP_MIN_S} s, got {ramp!r}")
    duration = _duration(t, required=False)
    if duration < 2.0 * ramp:
        raise t.error("duration_s", f"must be >= 2 * ramp_s = {2.0 * ramp} so the smooth start "
                      f"and stop fit, got {duration}")
    return yaw_mode, yaw, ramp, duration
