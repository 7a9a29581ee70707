"""The simulated vehicle's true state, in SI units, NED inertial / FRD body frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sanm_companion.core.types import VehicleState

__all__ = ["VehicleTruth"]


@dataclass(frozen=True)
class VehicleTruth:
    """A snapshot of the simulated vehicle at simulation time ``t_s``.

    Every force-like quantity is the one acting over the physics step that starts at
    ``t_s`` (JSBSim evaluates forces at the state it has just propagated to).

    Attributes:
        t_s: vehicle (simulation) time, s.
        x_ned_m: centre-of-mass position, NED, m, (3,). Origin on the ground below the
            start point; ``x_ned_m[2] < 0`` above the ground.
        v_ned_m_s: velocity relative to the (non-rotating) ground, NED, m/s, (3,).
        R: attitude, body FRD -> NED, (3, 3).
        q_wxyz: the same attitude as a unit quaternion [w, x, y, z], (4,), w >= 0.
        Omega_frd_rad_s: body angular velocity, FRD, rad/s, (3,).
        specific_force_frd_m_s2: non-gravitational force / mass (what an ideal
            accelerometer at the CG reads), FRD, m/s^2, (3,).
        accel_ned_m_s2: acceleration of the CG, NED, m/s^2, (3,) (= R f + g e3).
        omega_rotor_rad_s: rotor speeds, actuator order, rad/s, (n_rotors,).
        force_dist_ned_N: external disturbance force (profile) acting now, NED, N, (3,);
            wind/drag forces are not included (see ``wind_ned_m_s``).
        moment_dist_frd_Nm: external disturbance moment (profile) acting now, FRD, N m, (3,).
        wind_ned_m_s: total wind (steady + gusts + turbulence) at the vehicle, NED, m/s, (3,).
        mass_kg: true total mass including attached payload, kg.
        inertia_diag_kg_m2: true principal inertia about the current CG, FRD axes, kg m^2, (3,).
        on_ground: True when any landing-gear contact is compressed (weight on wheels).
    """

    t_s: float
    x_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    R: np.ndarray
    q_wxyz: np.ndarray
    Omega_frd_rad_s: np.ndarray
    specific_force_frd_m_s2: np.ndarray
    accel_ned_m_s2: np.ndarray
    omega_rotor_rad_s: np.ndarray
    force_dist_ned_N: np.ndarray
    moment_dist_frd_Nm: np.ndarray
    wind_ned_m_s: np.ndarray
    mass_kg: float
    inertia_diag_kg_m2: np.ndarray
    on_ground: bool

    def as_state(self) -> VehicleState:
        """The rigid-body part as a :class:`VehicleState` (copies of the arrays)."""
        return VehicleState(
            t_s=float(self.t_s),
            x_ned_m=self.x_ned_m.copy(),
            v_ned_m_s=self.v_ned_m_s.copy(),
            R=self.R.copy(),
            Omega_frd_rad_s=self.Omega_frd_rad_s.copy(),
        )
