"""SANM: Sliced Adaptive-Neuro Mapping on geometric SE(3) control (paper section III).

Per axis j = 1..3 (NED for translation, FRD for rotation), with
E_xj = (e_x[j], e_v[j]), B = (0, 1)^T and P_j solving Lambda_j^T P_j + P_j Lambda_j = -Q_j:

Wrench (eqs. Fd, Md)::

    F_d[j] = m_bar[j] (-k_p[j] e_x[j] - k_d[j] e_v[j] + xdd_d[j] - g delta_j3 - phi_x_bar[j])
    M_d[j] = J_bar[j] (-k_R e_R[j] - k_Omega e_Omega[j] - ([Omega]x R^T R_c Omega_c)[j]
                       + (R^T R_c Omegadot_c)[j] - phi_R_bar[j]
                       + (J^-1 [Omega]x J Omega)[j]        # Scenario 1 (J known) only)

Mass and inertia slices (eqs. Adaptive Law of mass / Inertia Tensor), reciprocal form::

    s_mj = E_xj^T P_j B F_d[j]
    m_bar'[j] = -(m_bar[j]^2 / eta_m) s_mj        if s_mj > 0 or m_bar[j] < m_max
              = -s_m m_bar[j]^2 / eta_m           if s_mj <= 0 and m_bar[j] >= m_max
    (same for J_bar with s_Jj = (e_Omega[j] + c_R e_R[j]) M_d[j], eta_J, J_max[j], s_J)

Network slices (eqs. Phi_hat, Estimated Weights)::

    phi_x_bar[j] = W_xj^T h(x_xj),   x_xj = E_xj
    phi_R_bar[j] = W_Rj^T h(x_Rj),   x_Rj = (e_R[j], e_Omega[j])
    h_k(x) = exp(-|x - c_k|^2 / (2 b_k^2))
    W_xj' = gamma_xj E_xj^T P_j B h(x_xj)
    W_Rj' = gamma_Rj (e_Omega[j] + c_R e_R[j]) h(x_Rj)

Choices the paper leaves open (docs/controller.md explains each):
    * discretisation: explicit Euler with the measured dt (capped at dt_max_s); the
      mass/inertia laws are integrated in reciprocal form, where they are linear:
      d(1/m_bar)/dt = s/eta_m (or s_m/eta_m in the bound case);
    * a lower projection bound m_min, J_min (the proof assumes m_min <= m_bar);
    * |W| <= r_w enforced by radial projection after each step (separate r_w for the
      translational and rotational families, whose outputs have different units);
    * network inputs divided by ``input_scale`` so centres and widths are unitless;
    * anti-windup: while the allocation cannot deliver the thrust, the translational
      slices hold; while it cannot deliver M_d[j], rotational slice j holds;
    * R_c, Omega_c, Omegadot_c analytic (core/attitude_command.py) from F_d and its
      model-predicted derivatives (m_bar and phi_bar held constant over the step).

Implementation note: per-step math uses Python floats for the 3-vectors and numpy only
for the (3, l) network arrays; this is what keeps a step near 50 us in CPython.
"""

from __future__ import annotations

import math

import numpy as np

from sanm_companion.core.allocation import allocation_from_params
from sanm_companion.core.attitude_command import attitude_command_tuples
from sanm_companion.core.controller_state import ControllerState
from sanm_companion.core.errors import ControlInputError, ControlOutputError
from sanm_companion.core.geometric import check_inputs, measured_dt
from sanm_companion.core.lyapunov import lambda_matrix, solve_lyapunov
from sanm_companion.core.params import GRAVITY_M_S2, VehicleParams
from sanm_companion.core.predictor import advance_reference_lists, predict_state_lists, push_history
from sanm_companion.core.settings import ControllerConfig
from sanm_companion.core.types import ControlOutput, TrajectorySample, VehicleState, control_output

__all__ = ["SanmController", "rbf"]


def rbf(x_scaled: np.ndarray, centres: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Gaussian activations h_k(x) = exp(-|x - c_k|^2 / (2 b_k^2)).

    Args:
        x_scaled: inputs (already divided by input_scale), (..., 2).
        centres: (l, 2). widths: (l,).
    Returns:
        (..., l).
    """
    d = x_scaled[..., None, :] - centres
    return np.exp(-(d * d).sum(-1) / (2.0 * widths * widths))


_exp = math.exp
_ZERO3 = (0.0, 0.0, 0.0)
_ONE3 = (1.0, 1.0, 1.0)


def _features(a, b, scale, neurons, W, gain, keep) -> tuple[list, tuple, list]:
    """RBF activations h_k of the three axes' scaled inputs (a[j] * scale[0], b[j] * scale[1]),
    the network outputs phi[j] = W[j] . h[j], and each row's Euler step
    ``keep[j] * W[j] + gain[j] * h[j]`` with its squared norm.

    ``neurons`` is a list of (c_k0, c_k1, 1/(2 b_k^2)), ``W`` (3, l) nested lists, ``gain``
    and ``keep`` 3 floats (gain = gamma s dt of the weight law, keep = 1 - sigma dt).
    Returns ((3, l) nested lists, 3-tuple, [(stepped row or None, |row|^2)] * 3): a row with
    gain 0 and keep 1 is not stepped (None). One loop for all three (explicit loops are
    faster than comprehensions in CPython 3.11 at this size).
    """
    sa, sb = scale
    out = []
    phi = []
    rows: list[tuple[list[float] | None, float]] = []
    for xa, xb, w, gk, kk in ((a[0] * sa, b[0] * sb, W[0], gain[0], keep[0]),
                              (a[1] * sa, b[1] * sb, W[1], gain[1], keep[1]),
                              (a[2] * sa, b[2] * sb, W[2], gain[2], keep[2])):
        row = []
        acc = 0.0
        if gk == 0.0 and kk == 1.0:
            for (c0, c1, ib), wk in zip(neurons, w, strict=True):
                d0 = xa - c0
                d1 = xb - c1
                h = _exp(-(d0 * d0 + d1 * d1) * ib)
                row.append(h)
                acc += wk * h
            rows.append((None, 0.0))
        else:
            stepped = []
            n2 = 0.0
            for (c0, c1, ib), wk in zip(neurons, w, strict=True):
                d0 = xa - c0
                d1 = xb - c1
                h = _exp(-(d0 * d0 + d1 * d1) * ib)
                row.append(h)
                acc += wk * h
                q = kk * wk + gk * h
                n2 += q * q
                stepped.append(q)
            rows.append((stepped, n2))
        out.append(row)
        phi.append(acc)
    return out, (phi[0], phi[1], phi[2]), rows


def _delivered(res, f, M) -> tuple[bool, tuple[bool, bool, bool]]:
    """Whether the allocation delivered the thrust f (N) and each body moment M (FRD, N m)
    the laws were formed with; both always true when it did not saturate."""
    if not res.saturated:   # unsaturated: the allocation delivered (f_d, M_d) exactly
        return True, (True, True, True)
    thrust_ok = abs(res.f_N - f) <= 1e-6 * max(1.0, abs(f))
    Ma0, Ma1, Ma2 = res.M_frd_Nm.tolist()
    moment_ok = (abs(Ma0 - M[0]) <= 1e-6 + 1e-3 * abs(M[0]), abs(Ma1 - M[1]) <= 1e-6 + 1e-3 * abs(M[1]),
                 abs(Ma2 - M[2]) <= 1e-6 + 1e-3 * abs(M[2]))
    return thrust_ok, moment_ok


def _projected(row, n2: float, r: float) -> tuple[list, int]:
    """A stepped weight row radially projected onto |w| <= r; (row, 1 if on the bound)."""
    if n2 >= r * r:
        k = r / math.sqrt(n2)
        return [q * k for q in row], 1
    return row, 0


class SanmController:
    """The SANM controller (12 slices) on geometric SE(3) control.

    Args:
        cfg: settings (gains at acceleration level, SANM constants).
        nominal: the controller's nominal vehicle: initial m_bar, J_bar, the allocation's
            geometry and c'_T, c'_M, and (Scenario 1) the J of the gyroscopic term.
        J_known: Scenario 1 (True) compensates J^-1 [Omega]x J Omega with the nominal J;
            Scenario 2 (False) leaves it to phi_R_bar.
    """

    def __init__(self, cfg: ControllerConfig, nominal: VehicleParams, J_known: bool = True):
        self.name = "sanm"
        self.cfg = cfg
        self.nominal = nominal
        self.J_known = bool(J_known)
        s = cfg.sanm
        self.m0 = nominal.mass_kg
        self.J0 = np.asarray(nominal.inertia_diag_kg_m2, dtype=float)
        self.kp = [float(k) for k in cfg.k_p_s2]
        self.kd = [float(k) for k in cfg.k_d_s]
        self.kR = float(cfg.k_R_s2)
        self.kOm = float(cfg.k_Omega_s)
        self.c_R = float(s.c_R_s)
        Q = np.diag(s.Q_diag)
        self.P = [solve_lyapunov(lambda_matrix(self.kp[j], self.kd[j]), Q) for j in range(3)]
        self.p12 = [float(P[0, 1]) for P in self.P]
        self.p22 = [float(P[1, 1]) for P in self.P]
        self.inv_m_max = 1.0 / (s.m_max_ratio * self.m0)
        self.inv_m_min = 1.0 / (s.m_min_ratio * self.m0)
        self.inv_J_max = (1.0 / (s.J_max_ratio * self.J0)).tolist()
        self.inv_J_min = (1.0 / (s.J_min_ratio * self.J0)).tolist()
        self.nx = s.network_x
        self.nR = s.network_R
        self._inv_scale_x = 1.0 / s.network_x.input_scale
        self._inv_scale_R = 1.0 / s.network_R.input_scale
        self._inv2b2_x = 1.0 / (2.0 * s.network_x.widths ** 2)
        self._inv2b2_R = 1.0 / (2.0 * s.network_R.widths ** 2)
        self._sx_list = self._inv_scale_x.tolist()
        self._sR_list = self._inv_scale_R.tolist()
        self._cx_list = [tuple(c) for c in s.network_x.centres.tolist()]
        self._cR_list = [tuple(c) for c in s.network_R.centres.tolist()]
        self._ibx_list = self._inv2b2_x.tolist()
        self._ibR_list = self._inv2b2_R.tolist()
        self.mask = s.slices
        self._mask_x = np.array(s.slices.net_x, dtype=float)[:, None]
        self._mask_R = np.array(s.slices.net_R, dtype=float)[:, None]
        self._gx = (s.gamma_x * np.array(s.slices.net_x, dtype=float)).tolist()
        self._gR = (s.gamma_R * np.array(s.slices.net_R, dtype=float)).tolist()
        self.alloc = allocation_from_params(nominal)
        self._J0 = self.J0.tolist()
        self._full = s.omega_c == "full"
        self._delay = float(cfg.prediction_delay_s)
        dom = cfg.stability_domain
        self._gate = bool(s.hold_outside_domain)
        self._psi_max, self._ex_max, self._ev_max = dom.psi_R_max, dom.e_x_max_m, dom.e_v_max_m_s
        # bound tests with a relative tolerance of 1e-9 (reciprocal form)
        self._inv_m_max_tol = self.inv_m_max * (1.0 + 1e-9)
        self._inv_m_min_tol = self.inv_m_min * (1.0 - 1e-9)
        self._inv_J_max_tol = [v * (1.0 + 1e-9) for v in self.inv_J_max]
        self._inv_J_min_tol = [v * (1.0 - 1e-9) for v in self.inv_J_min]
        self._inv_J0 = (1.0 / self.J0).tolist()
        self._s = s
        self._dt_max = s.dt_max_s
        self._fd_constants = (1.0 / s.eta_m, s.s_m, 0.5 * self.inv_m_max, self.inv_m_min, self.inv_m_max,
                              s.sigma_m, s.sigma_W_x, 1.0 / self.m0, s.r_w_x * s.r_w_x)
        self._cib_x = [(c0, c1, ib) for (c0, c1), ib in zip(self._cx_list, self._ibx_list, strict=True)]
        self._cib_R = [(c0, c1, ib) for (c0, c1), ib in zip(self._cR_list, self._ibR_list, strict=True)]

    # ------------------------------------------------------------------ state
    def initial_state(self) -> ControllerState:
        """m_bar = nominal mass, J_bar = nominal inertia, all weights zero."""
        return ControllerState(None, np.full(3, 1.0 / self.m0), 1.0 / self.J0,
                               np.zeros((3, self.nx.neurons)), np.zeros((3, self.nR.neurons)))

    def estimates(self, st: ControllerState, out: ControlOutput | None = None) -> dict[str, np.ndarray]:
        """Current estimates: m_bar (3,) kg, J_bar (3,) kg m^2, phi_x_bar (3,) m/s^2 and
        phi_R_bar (3,) rad/s^2.

        Args:
            st: the controller state.
            out: the ControlOutput of the step that produced ``st``: its phi values (the
                ones that step used) are reported. Without it the networks are evaluated at
                zero error.
        """
        if out is not None:
            phix, phiR = out.phi_x_bar_m_s2, out.phi_R_bar_rad_s2
        else:
            zero = np.zeros((3, 2))
            phix = (st.W_x * rbf(zero, self.nx.centres, self.nx.widths)).sum(1)
            phiR = (st.W_R * rbf(zero, self.nR.centres, self.nR.widths)).sum(1)
        return {"m_bar_kg": 1.0 / st.inv_m_bar, "J_bar_kg_m2": 1.0 / st.inv_J_bar,
                "phi_x_bar_m_s2": phix, "phi_R_bar_rad_s2": phiR}

    # ------------------------------------------------------------------ step
    def step(self, st: ControllerState, meas: VehicleState, ref: TrajectorySample):
        """One control step.

        Returns ``(new_state, output)``; the output carries the phi_x_bar and phi_R_bar
        this step used.

        Raises:
            ControlInputError: non-finite input or dt <= 0 (state unchanged).
            ControlOutputError: non-finite wrench or command (nothing emitted).
        """
        x = meas.x_ned_m.tolist()
        v = meas.v_ned_m_s.tolist()
        R = meas.R.tolist()
        Om = meas.Omega_frd_rad_s.tolist()
        xd = ref.x_ned_m.tolist()
        vd = ref.v_ned_m_s.tolist()
        ad = ref.a_ned_m_s2.tolist()
        jd = ref.j_ned_m_s3.tolist()
        sd = ref.s_ned_m_s4.tolist()
        b1 = ref.b1d.tolist()
        b1_d = ref.b1d_dot.tolist()
        b1_dd = ref.b1d_ddot.tolist()
        total = (sum(x) + sum(v) + sum(R[0]) + sum(R[1]) + sum(R[2]) + sum(Om) + sum(xd) + sum(vd)
                 + sum(ad) + sum(jd) + sum(sd) + sum(b1) + sum(b1_d) + sum(b1_dd) + meas.t_s)
        if not math.isfinite(total):
            check_inputs(meas, ref)  # names the offending field
            raise ControlInputError("non-finite controller input")
        t_meas = float(meas.t_s)
        dt = self._dt(st, t_meas)
        tau = self._delay
        if tau and st.history:   # act on the state the command will meet (core/predictor.py)
            x, v, R, Om = predict_state_lists(t_meas, x, v, R, Om, st.history, tau, st.inv_m_bar.tolist(),
                                              self._J0)
            xd, vd, ad, jd, sd, b1, b1_d, b1_dd = advance_reference_lists(tau, xd, vd, ad, jd, sd, b1, b1_d,
                                                                          b1_dd)
        g = GRAVITY_M_S2
        kp0, kp1, kp2 = self.kp
        kd0, kd1, kd2 = self.kd
        ex = (x[0] - xd[0], x[1] - xd[1], x[2] - xd[2])
        ev = (v[0] - vd[0], v[1] - vd[1], v[2] - vd[2])

        # translational networks: phi_x_bar[j] = W_xj . h(E_xj)
        Wx = st.W_x.tolist()
        p12, p22 = self.p12, self.p22
        # E_xj^T P_j B = p12 e_x[j] + p22 e_v[j]: the translational laws' signal
        sx = (p12[0] * ex[0] + p22[0] * ev[0], p12[1] * ex[1] + p22[1] * ev[1], p12[2] * ex[2] + p22[2] * ev[2])
        gx = self._gx
        if dt > 0.0:   # the weight law's Euler step is formed with the features (kept only if applied)
            kx = 1.0 - dt * self._s.sigma_W_x
            hx, phix, Wx_step = _features(ex, ev, self._sx_list, self._cib_x, Wx,
                                          (gx[0] * sx[0] * dt, gx[1] * sx[1] * dt, gx[2] * sx[2] * dt),
                                          (kx if gx[0] else 1.0, kx if gx[1] else 1.0, kx if gx[2] else 1.0))
        else:
            hx, phix, Wx_step = _features(ex, ev, self._sx_list, self._cib_x, Wx, _ZERO3, _ONE3)

        u0, u1, u2 = st.inv_m_bar.tolist()
        m0, m1, m2 = 1.0 / u0, 1.0 / u1, 1.0 / u2
        # eq. (Fd): F_d[j] = m_bar[j] (-K_j . E_xj + xdd_d[j] - g delta_j3 - phi_x_bar[j])
        F = (m0 * (-kp0 * ex[0] - kd0 * ev[0] + ad[0] - phix[0]),
             m1 * (-kp1 * ex[1] - kd1 * ev[1] + ad[1] - phix[1]),
             m2 * (-kp2 * ex[2] - kd2 * ev[2] + ad[2] - g - phix[2]))
        Re3 = (R[0][2], R[1][2], R[2][2])
        f = -(F[0] * Re3[0] + F[1] * Re3[1] + F[2] * Re3[2])          # f_d = -F_d . R e3
        # model-predicted acceleration error e_a and its derivative e_j (m_bar, phi held)
        RhOe3 = (R[0][0] * Om[1] - R[0][1] * Om[0], R[1][0] * Om[1] - R[1][1] * Om[0],
                 R[2][0] * Om[1] - R[2][1] * Om[0])                   # R [Omega]x e3
        # the thrust the rotors can push: f_d < 0 (attitude error beyond 90 deg) gives none
        fp = f if f > 0.0 else 0.0
        ea = (-fp * Re3[0] / m0 + phix[0] - ad[0], -fp * Re3[1] / m1 + phix[1] - ad[1],
              -fp * Re3[2] / m2 + phix[2] - ad[2] + g)
        if self._full:
            F_dot, F_ddot = self._force_derivatives(st, ex, ev, ea, jd, sd, F, fp, Re3, RhOe3, hx, Wx,
                                                    phix, (m0, m1, m2), (u0, u1, u2), sx)
        else:  # "held": m_bar and phi_x_bar treated as constants when differentiating F_d
            ej = (-(fp / m0) * RhOe3[0] - jd[0], -(fp / m1) * RhOe3[1] - jd[1], -(fp / m2) * RhOe3[2] - jd[2])
            F_dot = (m0 * (-kp0 * ev[0] - kd0 * ea[0] + jd[0]), m1 * (-kp1 * ev[1] - kd1 * ea[1] + jd[1]),
                     m2 * (-kp2 * ev[2] - kd2 * ea[2] + jd[2]))
            F_ddot = (m0 * (-kp0 * ea[0] - kd0 * ej[0] + sd[0]), m1 * (-kp1 * ea[1] - kd1 * ej[1] + sd[1]),
                      m2 * (-kp2 * ea[2] - kd2 * ej[2] + sd[2]))
        if not F[0] * F[0] + F[1] * F[1] + F[2] * F[2] > 0.0:
            raise ControlOutputError("desired force F_d is zero: commanded attitude undefined")
        Rc, Oc, Odc = attitude_command_tuples(F, F_dot, F_ddot, b1, b1_d, b1_dd)

        # e_R = 1/2 (Rc^T R - R^T Rc)^vee with E = Rc^T R; R^T Rc = E^T
        c0, c1, c2 = Rc
        r0, r1, r2 = R
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = c0, c1, c2
        (q00, q01, q02), (q10, q11, q12), (q20, q21, q22) = r0, r1, r2
        E0 = (a00 * q00 + a10 * q10 + a20 * q20, a00 * q01 + a10 * q11 + a20 * q21, a00 * q02 + a10 * q12 + a20 * q22)
        E1 = (a01 * q00 + a11 * q10 + a21 * q20, a01 * q01 + a11 * q11 + a21 * q21, a01 * q02 + a11 * q12 + a21 * q22)
        E2 = (a02 * q00 + a12 * q10 + a22 * q20, a02 * q01 + a12 * q11 + a22 * q21, a02 * q02 + a12 * q12 + a22 * q22)
        eR = (0.5 * (E2[1] - E1[2]), 0.5 * (E0[2] - E2[0]), 0.5 * (E1[0] - E0[1]))
        w = (E0[0] * Oc[0] + E1[0] * Oc[1] + E2[0] * Oc[2], E0[1] * Oc[0] + E1[1] * Oc[1] + E2[1] * Oc[2],
             E0[2] * Oc[0] + E1[2] * Oc[1] + E2[2] * Oc[2])                 # R^T Rc Omega_c
        wd = (E0[0] * Odc[0] + E1[0] * Odc[1] + E2[0] * Odc[2], E0[1] * Odc[0] + E1[1] * Odc[1] + E2[1] * Odc[2],
              E0[2] * Odc[0] + E1[2] * Odc[1] + E2[2] * Odc[2])             # R^T Rc Omegadot_c
        eOm = (Om[0] - w[0], Om[1] - w[1], Om[2] - w[2])                    # e_Omega
        Omxw = (Om[1] * w[2] - Om[2] * w[1], Om[2] * w[0] - Om[0] * w[2], Om[0] * w[1] - Om[1] * w[0])

        # rotational networks: phi_R_bar[j] = W_Rj . h(e_R[j], e_Omega[j])
        WR = st.W_R.tolist()
        c_R = self.c_R
        sR = (eOm[0] + c_R * eR[0], eOm[1] + c_R * eR[1], eOm[2] + c_R * eR[2])   # (e_Omega + c_R e_R)[j]
        gR = self._gR
        if dt > 0.0:
            kR_ = 1.0 - dt * self._s.sigma_W_R
            hR, phiR, WR_step = _features(eR, eOm, self._sR_list, self._cib_R, WR,
                                          (gR[0] * sR[0] * dt, gR[1] * sR[1] * dt, gR[2] * sR[2] * dt),
                                          (kR_ if gR[0] else 1.0, kR_ if gR[1] else 1.0, kR_ if gR[2] else 1.0))
        else:
            hR, phiR, WR_step = _features(eR, eOm, self._sR_list, self._cib_R, WR, _ZERO3, _ONE3)

        if self.J_known:   # Scenario 1: + (J^-1 [Omega]x J Omega)[j] with the nominal J
            J0, J1, J2 = self._J0
            gyro = ((Om[1] * J2 * Om[2] - Om[2] * J1 * Om[1]) / J0, (Om[2] * J0 * Om[0] - Om[0] * J2 * Om[2]) / J1,
                    (Om[0] * J1 * Om[1] - Om[1] * J0 * Om[0]) / J2)
        else:
            gyro = (0.0, 0.0, 0.0)
        j0, j1, j2 = st.inv_J_bar.tolist()
        j0, j1, j2 = 1.0 / j0, 1.0 / j1, 1.0 / j2
        kR, kOm = self.kR, self.kOm
        # eq. (Md)
        M = (j0 * (-kR * eR[0] - kOm * eOm[0] - Omxw[0] + wd[0] - phiR[0] + gyro[0]),
             j1 * (-kR * eR[1] - kOm * eOm[1] - Omxw[1] + wd[1] - phiR[1] + gyro[1]),
             j2 * (-kR * eR[2] - kOm * eOm[2] - Omxw[2] + wd[2] - phiR[2] + gyro[2]))

        res = self.alloc.allocate(f, M)
        # finite f_d and M_d give finite rotor thrusts, clipped to [0, T_max] or already inside
        # it, so finite motor commands: checking the wrench checks the command
        if not math.isfinite(F[0] + F[1] + F[2] + M[0] + M[1] + M[2] + f):
            raise ControlOutputError(f"sanm produced a non-finite command (F_d {F}, M_d {M})")

        new = ControllerState(t_meas, st.inv_m_bar, st.inv_J_bar, st.W_x, st.W_R,
                              st.int_x_m_s, st.int_R_rad, st.steps + 1, st.saturated_steps + int(res.saturated),
                              st.bound_flags, st.bound_steps, st.history, st.laws_held)
        if dt > 0.0:
            if self._gate and not (0.5 * (3.0 - (E0[0] + E1[1] + E2[2])) <= self._psi_max
                                   and -self._ex_max <= ex[0] <= self._ex_max and -self._ex_max <= ex[1] <= self._ex_max
                                   and -self._ex_max <= ex[2] <= self._ex_max and -self._ev_max <= ev[0] <= self._ev_max
                                   and -self._ev_max <= ev[1] <= self._ev_max
                                   and -self._ev_max <= ev[2] <= self._ev_max):
                new.laws_held = 15   # outside the domain the proof covers: every law holds
            else:
                self._update(new, st, dt, sx, sR, F, M, f, res, Wx_step, WR_step)
            flags = new.bound_flags   # count the step for every estimate on a bound (held or not)
            if flags:
                new.bound_steps = tuple([c + ((flags >> i) & 1) for i, c in enumerate(st.bound_steps)])
        if tau:
            new.history = push_history(st.history, t_meas, res.f_N, res.M_frd_Nm.tolist(), phix, tau)
        # one array, sliced into the output's vectors (views; cheaper than 10 arrays)
        b = np.array((*F, *M, *Oc, *ex, *ev, *eR, *eOm, *c0, *c1, *c2, *phix, *phiR, *Odc)).reshape(13, 3)
        out = control_output(res.motor_cmd, b[0], b[1], f, res.f_N, res.M_frd_Nm, res.saturated, b[7:10], b[2],
                             b[3], b[4], b[5], b[6], b[10], b[11], b[12], new.bound_flags)
        return new, out

    def _force_derivatives(self, st, ex, ev, ea, jd, sd, F, f, Re3, RhOe3, hx, Wx, phix, m, u, sxs):
        """dF_d/dt and d^2F_d/dt^2 with every term of eq. (Fd) differentiated ("full" form).

        F_d[j] = m_bar[j] a[j] with a[j] = -k_p e_x - k_d e_v + xdd_d - g delta_j3 - phi_x_bar[j], so

            F_d'  = m_bar' a + m_bar a'
            F_d'' = m_bar'' a + 2 m_bar' a' + m_bar a''
            a'    = -k_p e_v - k_d e_a + jerk_d - phi_x_bar'
            a''   = -k_p e_a - k_d e_j + snap_d - phi_x_bar''

        where e_a, e_j are the model-predicted acceleration error and its derivative
        (e_a = g e3 - f u R e3 + phi_x_bar - xdd_d per axis, u = 1/m_bar; e_j includes
        f', u' and phi_x_bar'); m_bar' and m_bar'' follow from the mass law (reciprocal
        form: u' = s/eta_m, u'' = s'/eta_m with s = E^T P B F_d); and phi_x_bar = W . h(xs)
        with xs = E_x / scale gives phi' = W' . h + W . h',
        phi'' = W'' . h + 2 W' . h' + W . h'', where W' = gamma (E^T P B) h - sigma W (the
        law, with its optional leakage) and, with d_k = xs - c_k and 1/(2 b_k^2) = i_k,
        h_k' = -2 i_k h_k (d_k . xs'),
        h_k'' = -2 i_k (h_k' (d_k . xs') + h_k (|xs'|^2 + d_k . xs'')).
        The sums over neurons are accumulated as scalars (no per-neuron lists).

        The laws are taken as active: the anti-windup hold is decided only after the
        allocation. A mass rate that would push m_bar through its projection bound is zero;
        at |W| >= r_w the outward radial part of W' is removed (W'' is not corrected there).

        Args (per NED axis, 3-tuples of floats unless stated): e_x m, e_v m/s, e_a m/s^2,
        jerk_d m/s^3, snap_d m/s^4, F_d N; f N (the thrust the model uses, >= 0; f' = 0 at 0);
        R e3 and R [Omega]x e3 (NED, 1 and 1/s);
        hx, Wx: (3, l) lists of activations and weights; phix: phi_x_bar m/s^2; m: m_bar kg;
        u: 1/m_bar, 1/kg; sxs: the laws' signal E_xj^T P_j B.
        Returns:
            (F_d', F_d'') as lists of 3 floats, N/s and N/s^2.
        """
        p12, p22 = self.p12, self.p22
        kp, kd = self.kp, self.kd
        sa, sb = self._sx_list
        neurons = self._cib_x
        gx = self._gx
        inv_eta, s_m, lo, hi, inv_max, sig_m, sig_w, u_nom, rx2 = self._fd_constants
        mask_m = self.mask.mass
        if st.laws_held & 1:   # the translational laws held at the last step: no law rates
            mask_m = (False, False, False)
            gx = (0.0, 0.0, 0.0)
        F_dot = [0.0, 0.0, 0.0]
        cache = []
        for j in (0, 1, 2):
            uj, mj, Fj = u[j], m[j], F[j]
            exj, evj, eaj = ex[j], ev[j], ea[j]
            sx = sxs[j]
            # reciprocal mass rate u' (the law's case, leakage, projection)
            ud = 0.0
            bound_case = False
            if mask_m[j]:
                sm = sx * Fj
                if sm > 0.0 or uj > inv_max:
                    ud = sm * inv_eta
                else:
                    ud = s_m * inv_eta
                    bound_case = True
                if sig_m:
                    ud -= sig_m * (uj - u_nom)
                if (uj >= hi and ud > 0.0) or (uj <= lo and ud < 0.0):
                    ud = 0.0
            md = -ud * mj * mj                                   # m_bar' = -u'/u^2
            # network: accumulate the neuron sums (i_k = 1/(2 b_k^2), d_k = xs - c_k, q_k = d_k . xs')
            x0, x1 = exj * sa, evj * sb
            xd0, xd1 = evj * sa, eaj * sb
            vv = xd0 * xd0 + xd1 * xd1
            A = B = C0 = D0 = D1 = H2 = N2 = 0.0
            for (c0, c1, ib), hk, wk in zip(neurons, hx[j], Wx[j], strict=True):
                d0 = x0 - c0
                d1 = x1 - c1
                qk = d0 * xd0 + d1 * xd1
                ih = ib * hk
                wh = wk * ih
                A += wh * qk                                     # sum i W h q
                B += ih * hk * qk                                # sum i h^2 q
                C0 += wh * (vv - 2.0 * ib * qk * qk)
                D0 += wh * d0
                D1 += wh * d1
                H2 += hk * hk
                N2 += wk * wk
            WHd = -2.0 * A                                       # W . h'
            HHd = -2.0 * B                                       # h . h'
            g = gx[j]
            WdH = WdHd = 0.0
            if g:
                ph = phix[j]
                WdH = g * sx * H2 - sig_w * ph                   # W' . h
                WdHd = g * sx * HHd - sig_w * WHd                # W' . h'
                if rx2 <= N2:
                    radial = g * sx * ph - sig_w * N2            # W . W'
                    if radial > 0.0:
                        k = radial / N2
                        WdH -= k * ph
                        WdHd -= k * WHd
            phid = WdH + WHd
            aj = Fj / mj
            adot = -kp[j] * evj - kd[j] * eaj + jd[j] - phid
            F_dot[j] = md * aj + mj * adot
            cache.append((sx, ud, bound_case, md, phid, aj, adot, C0, D0, D1, H2, HHd, WdH, WdHd))
        # f' = -(F_d' . R e3 + F_d . R [Omega]x e3)
        f_dot = -(F_dot[0] * Re3[0] + F_dot[1] * Re3[1] + F_dot[2] * Re3[2]
                  + F[0] * RhOe3[0] + F[1] * RhOe3[1] + F[2] * RhOe3[2]) if f > 0.0 else 0.0
        F_ddot = [0.0, 0.0, 0.0]
        for j in (0, 1, 2):
            sx, ud, bound_case, md, phid, aj, adot, C0, D0, D1, H2, HHd, WdH, WdHd = cache[j]
            uj, mj, eaj = u[j], m[j], ea[j]
            # jerk error e_j = d/dt e_a
            ejj = -(f_dot * uj + f * ud) * Re3[j] - f * uj * RhOe3[j] + phid - jd[j]
            sxd = p12[j] * ev[j] + p22[j] * eaj
            # u'' from the law: s' = (p12 e_v + p22 e_a) F_d + s_x F_d'
            udd = 0.0
            if ud != 0.0:
                udd = -sig_m * ud
                if not bound_case:
                    udd += (sxd * F[j] + sx * F_dot[j]) * inv_eta
            mdd = (2.0 * ud * ud * mj - udd) * mj * mj          # m'' = -u''/u^2 + 2 u'^2/u^3
            # W . h'' with xs'' = (e_a / scale_0, e_j / scale_1)
            phidd = -2.0 * (C0 + eaj * sa * D0 + ejj * sb * D1)
            g = gx[j]
            if g:  # W'' . h + 2 W' . h',  W'' = gamma (s' h + s h') - sigma W'
                phidd += g * (sxd * H2 + sx * HHd) - sig_w * WdH + 2.0 * WdHd
            addot = -kp[j] * eaj - kd[j] * ejj + sd[j] - phidd
            F_ddot[j] = mdd * aj + 2.0 * md * adot + mj * addot
        return F_dot, F_ddot

    def _dt(self, st: ControllerState, t_meas: float) -> float:
        """measured_dt (core/geometric.py), inline: 0 on the first step, else the time (s) since
        the last step capped at dt_max; raises ControlInputError naming both times if not > 0."""
        if st.t_last_s is None:
            return 0.0
        dt = t_meas - st.t_last_s
        if not dt > 0.0:
            measured_dt(st, t_meas, self._dt_max)   # raises ControlInputError naming both times
        if dt > self._dt_max:
            dt = self._dt_max
        return dt

    def _update(self, new, st, dt, sx, sR, F, M, f, res, Wx_step, WR_step) -> None:
        """Discrete adaptive laws (explicit Euler, measured dt) with projection, anti-windup,
        the optional leakage, and the bound flags and counters of the new state."""
        thrust_ok, moment_ok = _delivered(res, f, M)
        prev = st.bound_flags
        flags = self._mass_law(new, st, dt, sx, F, thrust_ok)
        flags |= self._inertia_law(new, st, dt, sR, M, moment_ok)
        # weight laws: the Euler steps formed with the features, projected onto |W| <= r_w
        if thrust_ok:
            flags |= self._weight_law_x(new, st, Wx_step)
        else:
            flags |= prev & 0x1C0
        flags |= self._weight_law_R(new, st, WR_step, moment_ok, prev)
        new.bound_flags = flags
        new.laws_held = (0 if thrust_ok else 1) | (0 if moment_ok[0] else 2) | (0 if moment_ok[1] else 4) \
            | (0 if moment_ok[2] else 8)

    def _mass_law(self, new, st, dt, sx, F, thrust_ok) -> int:
        """The m_bar law (held while the thrust was not delivered); its bound flags (bits 0-2)."""
        s = self._s
        mask_m = self.mask.mass
        flags = 0
        inv_m = st.inv_m_bar.tolist()
        if thrust_ok and (mask_m[0] or mask_m[1] or mask_m[2]):
            k_main, k_bound = dt / s.eta_m, dt * s.s_m / s.eta_m
            leak, u_nom = dt * s.sigma_m, 1.0 / self.m0
            lo, hi, inv_max = 0.5 * self.inv_m_max, self.inv_m_min, self.inv_m_max
            for j in (0, 1, 2):
                if mask_m[j]:
                    sm = sx[j] * F[j]
                    if sm > 0.0 or inv_m[j] > inv_max:     # case 1, 2 (m_bar < m_max)  # noqa: SIM108  paper's cases
                        v = inv_m[j] + k_main * sm
                    else:                                  # case 3: s <= 0, m_bar >= m_max
                        v = inv_m[j] + k_bound
                    if leak:                               # sigma-modification (ours, off by default)
                        v -= leak * (inv_m[j] - u_nom)
                    # m_min <= m_bar (projection); m_bar <= 2 m_max as a hard backstop for
                    # one large step (case 3 is what keeps m_bar near m_max)
                    inv_m[j] = hi if v > hi else (lo if v < lo else v)
            new.inv_m_bar = np.array(inv_m)
        for j in (0, 1, 2):   # on a bound: m_bar >= m_max or at the m_min projection
            if inv_m[j] <= self._inv_m_max_tol or inv_m[j] >= self._inv_m_min_tol:
                flags |= 1 << j
        return flags

    def _inertia_law(self, new, st, dt, sR, M, moment_ok) -> int:
        """The J_bar law (each axis held while its moment was not delivered); bound flags (bits 3-5)."""
        s = self._s
        mask_J = self.mask.inertia
        flags = 0
        inv_J = st.inv_J_bar.tolist()
        if (mask_J[0] and moment_ok[0]) or (mask_J[1] and moment_ok[1]) or (mask_J[2] and moment_ok[2]):
            k_main, k_bound = dt / s.eta_J, dt * s.s_J / s.eta_J
            leak = dt * s.sigma_J
            for j in (0, 1, 2):
                if mask_J[j] and moment_ok[j]:
                    sj = sR[j] * M[j]
                    if sj > 0.0 or inv_J[j] > self.inv_J_max[j]:  # noqa: SIM108  the paper's cases, as for m
                        v = inv_J[j] + k_main * sj
                    else:
                        v = inv_J[j] + k_bound
                    if leak:
                        v -= leak * (inv_J[j] - self._inv_J0[j])
                    lo, hi = 0.5 * self.inv_J_max[j], self.inv_J_min[j]
                    inv_J[j] = hi if v > hi else (lo if v < lo else v)
            new.inv_J_bar = np.array(inv_J)
        for j in (0, 1, 2):
            if inv_J[j] <= self._inv_J_max_tol[j] or inv_J[j] >= self._inv_J_min_tol[j]:
                flags |= 8 << j
        return flags

    def _weight_law_x(self, new, st, Wx_step) -> int:
        """W_x: the stepped rows projected onto |W| <= r_w_x; their projection flags (bits 6-8)."""
        flags = 0
        if Wx_step[0][0] is not None or Wx_step[1][0] is not None or Wx_step[2][0] is not None:
            rx = self._s.r_w_x
            rows = []
            Wx = None
            for j in (0, 1, 2):
                stepped, n2 = Wx_step[j]
                if stepped is None:   # slice off: the row as it was
                    if Wx is None:
                        Wx = st.W_x.tolist()
                    rows.append(Wx[j])
                    continue
                r, b = _projected(stepped, n2, rx)
                flags |= b << (6 + j)
                rows.append(r)
            new.W_x = np.array(rows[0] + rows[1] + rows[2]).reshape(3, -1)
        return flags

    def _weight_law_R(self, new, st, WR_step, moment_ok, prev) -> int:
        """W_R: as W_x, each row held (its flag kept) while its moment was not delivered (bits 9-11)."""
        flags = 0
        if WR_step[0][0] is not None or WR_step[1][0] is not None or WR_step[2][0] is not None:
            rR = self._s.r_w_R
            rows = []
            WR = None
            for j in (0, 1, 2):
                stepped, n2 = WR_step[j]
                if stepped is None or not moment_ok[j]:
                    if WR is None:
                        WR = st.W_R.tolist()
                    rows.append(WR[j])
                    if stepped is not None:
                        flags |= prev & (1 << (9 + j))
                    continue
                r, b = _projected(stepped, n2, rR)
                flags |= b << (9 + j)
                rows.append(r)
            new.W_R = np.array(rows[0] + rows[1] + rows[2]).reshape(3, -1)
        return flags
