"""The autopilot's own controller for HOLD and LAND (and the offboard-loss failsafe).

It is the project's geometric SE(3) controller (``make_controller("geometric", ...)``)
with the bridge's vehicle as its model, tracking a constant-position reference (HOLD)
or a descent at ``MPC_LAND_SPEED`` above the point where LAND began (LAND: the
horizontal reference is that point; vertically the reference moves with the vehicle,
so the controller tracks the descent speed without winding up a height error, as
PX4's velocity-controlled landing does). Frames NED/FRD, SI. No I/O.
"""

from __future__ import annotations

import math

import numpy as np

from sanm_companion.core.params import VehicleParams
from sanm_companion.core.types import TrajectorySample, VehicleState
from sim_bridge.autopilot.commander import Commander, OutputSource

__all__ = ["FallbackPilot", "hold_reference", "land_reference"]

def _heading(yaw_rad: float) -> np.ndarray:
    return np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])


def hold_reference(t_s: float, x_ned_m: np.ndarray, yaw_rad: float) -> TrajectorySample:
    """Constant reference at ``x_ned_m`` (3,) with heading ``yaw_rad``, zero derivatives."""
    z = np.zeros(3)
    return TrajectorySample(t_s, np.array(x_ned_m, dtype=float), z, z, z, z, _heading(yaw_rad), z, z)


def land_reference(t_s: float, x0_ned_m: np.ndarray, yaw_rad: float, speed_m_s: float,
                   z_now_m: float) -> TrajectorySample:
    """Descent at ``speed_m_s`` (m/s, down) over the north/east of ``x0_ned_m`` (3,).

    The reference height is the vehicle's own ``z_now_m`` (no height error), its
    velocity ``speed_m_s`` down: a velocity-controlled descent.
    """
    zeros = np.zeros(3)
    x = np.array([float(x0_ned_m[0]), float(x0_ned_m[1]), float(z_now_m)])
    v = np.array([0.0, 0.0, speed_m_s])
    return TrajectorySample(t_s, x, v, zeros, zeros, zeros, _heading(yaw_rad), zeros, zeros)


class FallbackPilot:
    """Runs the geometric controller for the HOLD and LAND output sources.

    Args:
        nominal: vehicle model the controller uses.
        controller_config: a ``ControllerConfig``; None loads the built-in ``default``.
    """

    def __init__(self, nominal: VehicleParams, controller_config=None):
        from sanm_companion.config.controller_file import load_controller_config
        from sanm_companion.core.controller import make_controller

        cfg = controller_config if controller_config is not None else load_controller_config("default")
        self.controller = make_controller("geometric", cfg, nominal)
        self.n = len(nominal.rotors)
        self._state = None
        self._key = None
        self.last_output = None

    def step(self, source: OutputSource, cmdr: Commander, meas: VehicleState) -> np.ndarray:
        """Motor commands (n_rotors,) in [0, 1] for HOLD or LAND; zeros if the state is unusable."""
        if source is OutputSource.HOLD:
            key = ("hold", tuple(cmdr.hold_x_ned_m), cmdr.hold_yaw_rad)
            ref = hold_reference(meas.t_s, cmdr.hold_x_ned_m, cmdr.hold_yaw_rad)
        elif source is OutputSource.LAND:
            key = ("land", tuple(cmdr.land_x0_ned_m), cmdr.land_t0_s)
            ref = land_reference(meas.t_s, cmdr.land_x0_ned_m, cmdr.land_yaw_rad,
                                 cmdr.params.get("MPC_LAND_SPEED"), float(meas.x_ned_m[2]))
        else:
            raise ValueError(f"the fallback pilot flies HOLD and LAND, not {source.value}")
        if key != self._key or self._state is None:
            self._state = self.controller.initial_state()
            self._key = key
        try:
            self._state, out = self.controller.step(self._state, meas, ref)
        except ValueError:
            # non-finite state or a non-increasing timestamp: start over next time
            self._state = None
            return np.zeros(self.n)
        self.last_output = out
        cmd = np.asarray(out.motor_cmd, dtype=float)
        if cmd.shape != (self.n,) or not np.all(np.isfinite(cmd)):
            return np.zeros(self.n)
        return np.clip(cmd, 0.0, 1.0)
