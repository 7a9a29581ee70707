"""A small ideal rigid-body plant for controller tests (independent of JSBSim).

Applies a commanded collective thrust f (along -b3) and body moment M exactly (no motor
lag), with a true mass/inertia and constant disturbances at acceleration level, as in
the paper's eq. (1):

    v' = -f/m R e3 + g e3 + phi_x,   Omega' = J^-1 (M - Omega x J Omega) + phi_R

Semi-implicit Euler with the rotation updated by the exponential map, 1 ms steps.
"""

from __future__ import annotations

import numpy as np

from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.core.so3 import hat
from sanm_companion.core.types import VehicleState

E3 = np.array([0.0, 0.0, 1.0])


def expm_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = hat(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K


class IdealPlant:
    def __init__(self, mass_kg, J_diag, x0=(0.0, 0.0, -2.0), phi_x=(0, 0, 0), phi_R=(0, 0, 0), v0=(0, 0, 0)):
        self.m = float(mass_kg)
        self.J = np.diag(J_diag)
        self.Jinv = np.linalg.inv(self.J)
        self.x = np.array(x0, dtype=float)
        self.v = np.array(v0, dtype=float)
        self.R = np.eye(3)
        self.Om = np.zeros(3)
        self.t = 0.0
        self.phi_x = np.array(phi_x, dtype=float)
        self.phi_R = np.array(phi_R, dtype=float)

    def state(self) -> VehicleState:
        return VehicleState(self.t, self.x.copy(), self.v.copy(), self.R.copy(), self.Om.copy())

    def step(self, f_N: float, M_Nm: np.ndarray, duration_s: float, h: float = 1e-3) -> None:
        n = max(1, int(round(duration_s / h)))
        h = duration_s / n
        for _ in range(n):
            a = -f_N / self.m * (self.R @ E3) + GRAVITY_M_S2 * E3 + self.phi_x
            Omd = self.Jinv @ (M_Nm - np.cross(self.Om, self.J @ self.Om)) + self.phi_R
            self.v = self.v + h * a
            self.x = self.x + h * self.v
            self.Om = self.Om + h * Omd
            self.R = self.R @ expm_so3(h * self.Om)
            self.t += h


def fly(ctrl, plant: IdealPlant, traj_sample, duration_s: float, rate_hz: float = 250.0):
    """Close the loop; returns (final controller state, list of outputs)."""
    st = ctrl.initial_state()
    outs = []
    dt = 1.0 / rate_hz
    for _ in range(int(round(duration_s * rate_hz))):
        meas = plant.state()
        st, out = ctrl.step(st, meas, traj_sample(meas.t_s))
        outs.append(out)
        plant.step(out.f_achieved_N, out.M_achieved_frd_Nm, dt)
    return st, outs
