"""Omega_c and Omegadot_c of SANM against finite differences of R_c along a closed-loop run
with every adaptive law active (paper eq. Omegac: Omega_c = (R_c^T R_c')^vee).

The plant integrates the controller's own model of the translational dynamics (per axis
v' = g e3 - f u_j (R e3)_j + phi_x_bar_j with the m_bar and phi_x_bar the step used), so R_c
along the run has exactly the derivative the analytic chain rule claims; the check is
independent of that chain rule: R_c is only evaluated (the controller's forward path at each
state) and differenced. The laws are integrated by the controller at the plant's 0.1 ms
step, so the estimates move as their continuous laws (m_bar' from the mass law, W' from the
network law, phi_x_bar' also through the networks' inputs). The "held" form (estimates
treated as constant) is checked to FAIL the same test, so the test can fail.
"""

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.core.so3 import vee
from sanm_companion.core.trajectory import Figure8
from sanm_companion.core.types import VehicleState
from tests.core.ideal_plant import expm_so3

E3 = np.array([0.0, 0.0, 1.0])
DT = 1e-4


def _closed_loop(mode: str, T: float = 1.0):
    """Closed loop at 10 kHz with the controller's translational model as the plant.

    Returns (R_c (N,3,3), Omega_c (N,3), Omegadot_c (N,3), saturated (N,), m_bar range,
    |W_x| change)."""
    veh = load_vehicle("iris")
    ctrl = make_controller("sanm", load_controller_config("default").with_sanm(omega_c=mode), veh)
    traj = Figure8(np.array([0.0, 0.0, -2.0]), (1.25, 0.75), 2 * np.pi, ramp_s=1.0)
    J = np.array(veh.inertia_diag_kg_m2)
    x = traj.sample(0.0).x_ned_m + np.array([0.1, -0.1, 0.05])
    v = np.array([0.1, 0.0, -0.1])
    R, Om = np.eye(3), np.zeros(3)
    st = ctrl.initial_state()
    rng = np.random.default_rng(1)
    st.W_x = rng.normal(scale=0.7, size=st.W_x.shape)          # the networks matter from the start
    st.inv_m_bar = 1.0 / np.array([1.4, 1.7, 1.6])             # so do the per-axis masses
    W0 = st.W_x.copy()
    Rc, Oc, Odc, sat, m = [], [], [], [], []
    for k in range(int(round(T / DT))):
        t = k * DT
        u = st.inv_m_bar.copy()
        st, out = ctrl.step(st, VehicleState(t, x.copy(), v.copy(), R.copy(), Om.copy()), traj.sample(t))
        Rc.append(out.R_c.copy())
        Oc.append(out.Omega_c_rad_s.copy())
        Odc.append(out.Omegadot_c_rad_s2.copy())
        sat.append(out.saturated)
        m.append(1.0 / st.inv_m_bar)
        a = GRAVITY_M_S2 * E3 - out.f_d_N * (R @ E3) * u + out.phi_x_bar_m_s2
        x = x + DT * v + 0.5 * DT * DT * a
        v = v + DT * a
        Omd = (out.M_d_frd_Nm - np.cross(Om, J * Om)) / J
        R = R @ expm_so3(DT * Om + 0.5 * DT * DT * Omd)
        Om = Om + DT * Omd
    m_arr = np.array(m)
    return (np.array(Rc), np.array(Oc), np.array(Odc), np.array(sat), m_arr.max(0) - m_arr.min(0),
            float(np.abs(st.W_x - W0).max()))


def _fd_errors(Rc, Oc, Odc, sat, skip=500):
    fd = np.array([vee(Rc[k].T @ (Rc[k + 1] - Rc[k - 1])) / (2 * DT) for k in range(1, len(Rc) - 1)])
    fd2 = (Oc[2:] - Oc[:-2]) / (2 * DT)
    ok = ~(sat[:-2] | sat[1:-1] | sat[2:])
    ok[:skip] = False                       # the start transient (the allocation saturates there)
    e1 = np.abs(fd - Oc[1:-1]).max(axis=1)[ok]
    e2 = np.abs(fd2 - Odc[1:-1]).max(axis=1)[ok]
    return e1, e2


@pytest.fixture(scope="module")
def full_run():
    return _closed_loop("full")


def test_full_omega_c_matches_finite_differences_of_R_c(full_run):
    Rc, Oc, Odc, sat, m_moved, w_moved = full_run
    # the adaptation really ran: the estimates moved during the check
    assert m_moved.max() > 1e-3 and w_moved > 1e-2
    e1, e2 = _fd_errors(Rc, Oc, Odc, sat)
    assert e1.size > 0.8 * (len(Rc) - 500)
    scale1, scale2 = np.abs(Oc).max(), np.abs(Odc).max()
    assert scale1 > 1.0 and scale2 > 5.0    # a manoeuvre worth checking
    # O(dt) agreement (the laws are Euler-integrated at DT): median and 99th percentile
    assert np.median(e1) < 1e-3 * scale1 and np.percentile(e1, 99) < 3e-3 * scale1
    assert np.median(e2) < 1e-3 * scale2 and np.percentile(e2, 99) < 3e-3 * scale2


def test_held_form_fails_the_same_check():
    Rc, Oc, Odc, sat, _, _ = _closed_loop("held", T=0.3)
    e1, _ = _fd_errors(Rc, Oc, Odc, sat)
    assert np.median(e1) > 0.05 * np.abs(Oc).max()
