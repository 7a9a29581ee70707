"""SET_ACTUATOR_CONTROL_TARGET group 0 -> normalized motor commands.

Two mappings (``--actuator-map``):

* ``motors`` (default): ``controls[i]`` for i < n_rotors is motor i's normalized command
  in [0, 1], in the vehicle file's rotor order (PX4 quad-X for ``iris``: 1 front-right
  CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW). The rotor-speed command is
  ``omega_i = u_i * omega_max_rad_s``.
* ``mixer``: ``controls[0..3]`` are PX4's normalized roll, pitch, yaw in [-1, 1] and
  thrust in [0, 1] (actuator_controls group 0), mixed by PX4's quad-X table::

      u_i = thrust + roll * r_i + pitch * p_i + yaw * y_i
      (r, p, y) = FR (-0.707, +0.707, +1), RL (+0.707, -0.707, +1),
                  FL (+0.707, +0.707, -1), RR (-0.707, -0.707, -1)

  then clipped to [0, 1]. The vehicle must be a quad-X in PX4 order (checked).

A setpoint with a NaN or Inf in a used channel is refused whole (the previous command
stays); finite values outside the range are clamped and counted. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sanm_companion.core.params import VehicleParams

__all__ = ["ActuatorMapper", "MappedSetpoint", "QUAD_X_MIX", "ACTUATOR_MAPS"]

ACTUATOR_MAPS = ("motors", "mixer")

_S = 0.707107
QUAD_X_MIX = np.array([
    # roll, pitch, yaw scale per motor (PX4 quad_x, thrust scale 1)
    [-_S, +_S, +1.0],   # 1 front-right CCW
    [+_S, -_S, +1.0],   # 2 rear-left CCW
    [+_S, +_S, -1.0],   # 3 front-left CW
    [-_S, -_S, -1.0],   # 4 rear-right CW
])
"""PX4 quad-X mixer rows (roll, pitch, yaw scales), motor order 1..4, shape (4, 3)."""


@dataclass(frozen=True)
class MappedSetpoint:
    """Result of mapping one setpoint.

    Attributes:
        ok: False if refused (non-finite used channel); ``motor_cmd`` is then None.
        motor_cmd: normalized commands in [0, 1], rotor order, (n_rotors,).
        n_clamped: number of used channels (motors: commands; mixer: inputs or mixed
            outputs) that were out of range and clamped.
        reason: why it was refused ("" if ok).
    """

    ok: bool
    motor_cmd: np.ndarray | None
    n_clamped: int
    reason: str = ""


class ActuatorMapper:
    """Maps group-0 controls[8] to motor commands for one vehicle.

    Args:
        vehicle: the vehicle (rotor count, geometry for the mixer check).
        mapping: ``"motors"`` or ``"mixer"``.

    Raises:
        ValueError: unknown mapping, more than 8 rotors, or ``mixer`` on a vehicle that
            is not a quad-X in PX4 motor order.
    """

    def __init__(self, vehicle: VehicleParams, mapping: str = "motors"):
        if mapping not in ACTUATOR_MAPS:
            raise ValueError(f"actuator map must be one of {ACTUATOR_MAPS}, got {mapping!r}")
        self.n = len(vehicle.rotors)
        if self.n > 8:
            raise ValueError(f"vehicle {vehicle.name!r} has {self.n} rotors; group 0 carries 8 controls")
        if mapping == "mixer":
            check_quad_x(vehicle)
        self.mapping = mapping

    def map(self, controls) -> MappedSetpoint:
        """Map ``controls`` (sequence of 8 floats, unitless) to motor commands."""
        c = np.asarray(controls, dtype=float).ravel()
        if c.size < (4 if self.mapping == "mixer" else self.n):
            return MappedSetpoint(False, None, 0, f"only {c.size} controls")
        if self.mapping == "motors":
            used = c[:self.n]
            vals = used.tolist()  # plain floats: these checks cost less than numpy's on (n,)
            if not all(map(math.isfinite, vals)):
                return MappedSetpoint(False, None, 0, "non-finite motor command")
            if min(vals) >= 0.0 and max(vals) <= 1.0:  # the usual case: nothing to clamp
                return MappedSetpoint(True, used.copy(), 0)
            out = np.clip(used, 0.0, 1.0)
            return MappedSetpoint(True, out, int(np.count_nonzero(out != used)))
        used = c[:4]
        if not np.all(np.isfinite(used)):
            return MappedSetpoint(False, None, 0, "non-finite roll/pitch/yaw/thrust")
        lo = np.array([-1.0, -1.0, -1.0, 0.0])
        rpyt = np.clip(used, lo, 1.0)
        n_clamped = int(np.count_nonzero(rpyt != used))
        mixed = rpyt[3] + QUAD_X_MIX @ rpyt[:3]
        out = np.clip(mixed, 0.0, 1.0)
        n_clamped += int(np.count_nonzero(out != mixed))
        return MappedSetpoint(True, out, n_clamped)


def check_quad_x(vehicle: VehicleParams) -> None:
    """Raise ValueError unless the rotors are PX4 quad-X order: FR ccw, RL ccw, FL cw, RR cw."""
    want = [((1, 1), "ccw"), ((-1, -1), "ccw"), ((1, -1), "cw"), ((-1, 1), "cw")]
    if len(vehicle.rotors) != 4:
        raise ValueError(f"the mixer needs a quad-X; vehicle {vehicle.name!r} has {len(vehicle.rotors)} rotors")
    for i, (r, ((sx, sy), spin)) in enumerate(zip(vehicle.rotors, want)):
        x, y = r.position_frd_m[0], r.position_frd_m[1]
        if np.sign(x) != sx or np.sign(y) != sy or r.spin != spin:
            raise ValueError(
                f"the mixer needs PX4 quad-X motor order (1 FR ccw, 2 RL ccw, 3 FL cw, 4 RR cw); "
                f"vehicle {vehicle.name!r} rotor {i + 1} is at x={x:g}, y={y:g} m, {r.spin}")
