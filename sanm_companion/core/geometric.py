"""Baselines: geometric tracking control on SE(3) (Lee, Leok, McClamroch 2010), with and
without integral terms.

Written in plain matrix form, independently of :mod:`sanm_companion.core.sanm`, so that
SANM with every slice switched off can be checked against it (they must agree to
rounding).

Lee 2010 in NED (e3 down), nominal mass m and inertia J:

    F_d = -k_x e_x - k_v e_v - m g e3 + m xdd_d            (desired force, NED)
    f   = -F_d . R e3
    M   = -k_R e_R - k_Omega e_Omega + Omega x J Omega
          - J ([Omega]x R^T R_c Omega_c - R^T R_c Omegadot_c)

with ``k_x = m k_p``, ``k_v = m k_d``, ``k_R = J_jj k_R_s2``, ``k_Omega = J_jj k_Omega_s``
(the project's gains are per unit mass / inertia, shared with SANM).

Geometric-integral (after Goodarzi & Lee 2015): adds ``-m k_i_x int(e_x)`` to F_d and
``-J_jj k_i_R int(e_Omega + c_R e_R)`` to M, each integrator clamped to its limit and
frozen while the allocation saturates on that axis (anti-windup). Its model of the
acceleration (used for dF_d/dt) includes the integrator's disturbance estimate
``k_i_x int(e_x)``, as SANM's includes phi_x_bar.

Both use the model-predicted acceleration error ``e_a = g e3 - (f/m) R e3 (+ estimate)
- xdd_d`` for dF_d/dt, as Lee 2010 does. Under an unmodelled steady force the plain
geometric controller's prediction is biased (it predicts an acceleration that is not
there), so its Omega_c carries a spurious rate; that is a property of the baseline as
published and is kept.
"""

from __future__ import annotations

import numpy as np

from sanm_companion.core.allocation import allocation_from_params
from sanm_companion.core.attitude_command import attitude_command
from sanm_companion.core.controller_state import ControllerState
from sanm_companion.core.errors import ControlInputError, ControlOutputError
from sanm_companion.core.params import GRAVITY_M_S2, VehicleParams
from sanm_companion.core.predictor import predict, push_history
from sanm_companion.core.settings import ControllerConfig
from sanm_companion.core.so3 import angular_velocity_error, attitude_error, hat
from sanm_companion.core.types import ControlOutput, TrajectorySample, VehicleState

__all__ = ["GeometricController", "check_inputs", "measured_dt"]

_E3 = np.array([0.0, 0.0, 1.0])


def check_inputs(meas: VehicleState, ref: TrajectorySample) -> None:
    """Refuse non-finite states or references (ControlInputError names the field)."""
    for obj, names in ((meas, ("t_s", "x_ned_m", "v_ned_m_s", "R", "Omega_frd_rad_s")),
                       (ref, ("x_ned_m", "v_ned_m_s", "a_ned_m_s2", "j_ned_m_s3", "s_ned_m_s4",
                              "b1d", "b1d_dot", "b1d_ddot"))):
        for n in names:
            if not np.all(np.isfinite(getattr(obj, n))):
                raise ControlInputError(f"{type(obj).__name__}.{n} is not finite: {getattr(obj, n)!r}")


def measured_dt(st: ControllerState, t_s: float, dt_max_s: float) -> float:
    """Step the laws integrate over: t_s - t_last, capped at dt_max_s; 0 on the first step.

    Raises ControlInputError if t_s does not advance (dt <= 0)."""
    if st.t_last_s is None:
        return 0.0
    dt = t_s - st.t_last_s
    if not dt > 0.0:
        raise ControlInputError(f"state time {t_s!r} s does not advance past {st.t_last_s!r} s (dt = {dt!r} s)")
    return min(dt, dt_max_s)


class GeometricController:
    """Lee 2010 geometric controller with the nominal model; optional integral terms.

    Args:
        cfg: gains (acceleration level).
        nominal: the controller's nominal vehicle (mass, inertia, rotors, c'_T, c'_M).
        integral: add the integral terms (the ``geometric-integral`` baseline).
    """

    def __init__(self, cfg: ControllerConfig, nominal: VehicleParams, integral: bool = False):
        self.name = "geometric-integral" if integral else "geometric"
        self.cfg = cfg
        self.nominal = nominal
        self.integral = integral
        self.m = nominal.mass_kg
        self.J = nominal.J_kg_m2
        Jd = np.diag(self.J)
        self.k_x = self.m * cfg.k_p_s2
        self.k_v = self.m * cfg.k_d_s
        self.k_R = Jd * cfg.k_R_s2
        self.k_Om = Jd * cfg.k_Omega_s
        self.k_i_x = self.m * cfg.integral.k_i_x_s3
        self.k_i_R = Jd * cfg.integral.k_i_R_s2
        self.alloc = allocation_from_params(nominal)

    def initial_state(self) -> ControllerState:
        l_x = self.cfg.sanm.network_x.neurons
        l_R = self.cfg.sanm.network_R.neurons
        return ControllerState(None, np.full(3, 1.0 / self.m), 1.0 / np.diag(self.J),
                               np.zeros((3, l_x)), np.zeros((3, l_R)))

    def estimates(self, st: ControllerState, out: ControlOutput | None = None) -> dict[str, np.ndarray]:
        """The nominal model and zero disturbance estimates (this controller does not adapt)."""
        return {"m_bar_kg": np.full(3, self.m), "J_bar_kg_m2": np.diag(self.J).copy(),
                "phi_x_bar_m_s2": np.zeros(3), "phi_R_bar_rad_s2": np.zeros(3)}

    def step(self, st: ControllerState, meas: VehicleState, ref: TrajectorySample):
        """One control step; returns (new state, ControlOutput). See module doc for the law."""
        check_inputs(meas, ref)
        t_meas = float(meas.t_s)
        dt = measured_dt(st, t_meas, self.cfg.sanm.dt_max_s)
        tau = float(self.cfg.prediction_delay_s)
        if tau:   # act on the state the command will meet (core/predictor.py)
            meas, ref = predict(meas, ref, st.history, tau, np.full(3, 1.0 / self.m), np.diag(self.J))
        m, J, g = self.m, self.J, GRAVITY_M_S2
        R, Om = meas.R, meas.Omega_frd_rad_s
        e_x = meas.x_ned_m - ref.x_ned_m
        e_v = meas.v_ned_m_s - ref.v_ned_m_s
        F = -self.k_x * e_x - self.k_v * e_v - m * g * _E3 + m * ref.a_ned_m_s2
        F_dot_i = np.zeros(3)
        phi_est = np.zeros(3)
        if self.integral:
            F = F - self.k_i_x * st.int_x_m_s
            F_dot_i = -self.k_i_x * e_x
            # the integrator is this controller's estimate of the disturbance
            # acceleration (at steady state m k_i int(e_x) balances it); its model of the
            # acceleration includes it, as SANM's includes phi_x_bar
            phi_est = (self.k_i_x / m) * st.int_x_m_s
        Re3 = R @ _E3
        f = -float(F @ Re3)
        # model-predicted acceleration error and its derivative (Lee 2010)
        fp = max(f, 0.0)   # the thrust the rotors can push (none when f_d < 0: error beyond 90 deg)
        e_a = g * _E3 - (fp / m) * Re3 + phi_est - ref.a_ned_m_s2
        e_j = -(fp / m) * (R @ hat(Om) @ _E3) - ref.j_ned_m_s3
        F_dot = -self.k_x * e_v - self.k_v * e_a + m * ref.j_ned_m_s3 + F_dot_i
        F_ddot = -self.k_x * e_a - self.k_v * e_j + m * ref.s_ned_m_s4
        if not float(F @ F) > 0.0:
            raise ControlOutputError("desired force F_d is zero: commanded attitude undefined")
        R_c, Om_c, Omd_c = attitude_command(F, F_dot, F_ddot, ref.b1d, ref.b1d_dot, ref.b1d_ddot)
        e_R = attitude_error(R, R_c)
        e_Om = angular_velocity_error(R, R_c, Om, Om_c)
        RtRc = R.T @ R_c
        M = (-self.k_R * e_R - self.k_Om * e_Om + np.cross(Om, J @ Om)
             - J @ (hat(Om) @ RtRc @ Om_c - RtRc @ Omd_c))
        if self.integral:
            M = M - self.k_i_R * st.int_R_rad
        res = self.alloc.allocate(f, M)
        if not (np.all(np.isfinite(res.motor_cmd)) and np.all(np.isfinite(F)) and np.all(np.isfinite(M))):
            raise ControlOutputError(f"{self.name} produced a non-finite command (F_d {F}, M_d {M})")
        new = st.copy()
        new.t_last_s = t_meas
        if tau:
            new.history = push_history(st.history, t_meas, res.f_N, res.M_frd_Nm, phi_est, tau)
        new.steps += 1
        new.saturated_steps += int(res.saturated)
        if self.integral and dt > 0.0:
            c = self.cfg.integral
            thrust_ok = abs(res.f_N - f) <= 1e-6 * max(1.0, abs(f))
            if thrust_ok:
                new.int_x_m_s = np.clip(st.int_x_m_s + dt * e_x, -c.limit_x_m_s, c.limit_x_m_s)
            moment_ok = np.abs(res.M_frd_Nm - M) <= 1e-6 + 1e-3 * np.abs(M)
            upd = np.clip(st.int_R_rad + dt * (e_Om + self.cfg.sanm.c_R_s * e_R), -c.limit_R_rad, c.limit_R_rad)
            new.int_R_rad = np.where(moment_ok, upd, st.int_R_rad)
        out = ControlOutput(res.motor_cmd, F, M, f, res.f_N, res.M_frd_Nm, res.saturated, R_c, Om_c,
                            e_x, e_v, e_R, e_Om, Omegadot_c_rad_s2=Omd_c)
        return new, out
