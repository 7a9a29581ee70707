"""Geometric, geometric-integral and SANM controllers: equilibria, law signs, bounds,
refusals, and SANM-with-slices-off against the independent geometric implementation."""

import dataclasses
import math

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.controller_state import ControllerState
from sanm_companion.core.errors import ControlInputError
from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.core.settings import SliceMask
from sanm_companion.core.so3 import euler_to_R
from sanm_companion.core.types import TrajectorySample, VehicleState
from tests.core.ideal_plant import IdealPlant, fly

Z = np.zeros(3)
OFF = SliceMask((False,) * 3, (False,) * 3, (False,) * 3, (False,) * 3)


@pytest.fixture(scope="module")
def cfg():
    return load_controller_config("default")


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


def hover_ref(t=0.0, z=-2.0):
    return TrajectorySample(t, np.array([0.0, 0.0, z]), Z, Z, Z, Z, np.array([1.0, 0.0, 0.0]), Z, Z)


def hover_state(t=0.0, z=-2.0):
    return VehicleState(t, np.array([0.0, 0.0, z]), Z.copy(), np.eye(3), Z.copy())


def circle_ref(t):
    """Horizontal circle, radius 1 m, 0.5 rad/s, with analytic derivatives."""
    w = 0.5
    c, s = math.cos(w * t), math.sin(w * t)
    x = np.array([c, s, -2.0])
    v = w * np.array([-s, c, 0.0])
    a = -w ** 2 * np.array([c, s, 0.0])
    j = -w ** 2 * v
    sn = w ** 4 * np.array([c, s, 0.0])
    psi, psid = 0.2 * t, 0.2
    b1 = np.array([math.cos(psi), math.sin(psi), 0.0])
    b1d = psid * np.array([-math.sin(psi), math.cos(psi), 0.0])
    b1dd = -psid ** 2 * b1
    return TrajectorySample(t, x, v, a, j, sn, b1, b1d, b1dd)


@pytest.mark.parametrize("name", ["geometric", "geometric-integral", "sanm"])
def test_hover_equilibrium(cfg, iris, name):
    """Zero error at hover: f = m g, M = 0, R_c = I, zero rates; no slice moves."""
    c = make_controller(name, cfg, iris)
    st = c.initial_state()
    for k in range(3):
        st2, out = c.step(st, hover_state(0.004 * k), hover_ref(0.004 * k))
        assert out.f_d_N == pytest.approx(iris.mass_kg * GRAVITY_M_S2, rel=1e-12)
        np.testing.assert_allclose(out.M_d_frd_Nm, 0, atol=1e-12)
        np.testing.assert_allclose(out.R_c, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(out.Omega_c_rad_s, 0, atol=1e-12)
        assert not out.saturated
        np.testing.assert_allclose(st2.inv_m_bar, st.inv_m_bar, rtol=0, atol=0)
        np.testing.assert_allclose(st2.inv_J_bar, st.inv_J_bar, rtol=0, atol=0)
        np.testing.assert_allclose(st2.W_x, 0, atol=0)
        np.testing.assert_allclose(st2.W_R, 0, atol=0)
        np.testing.assert_allclose(st2.int_x_m_s, 0, atol=0)
        st = st2
    # equal thrust sharing for a symmetric rotor layout in roll: forward map gives m g
    assert out.f_achieved_N == pytest.approx(iris.mass_kg * GRAVITY_M_S2, rel=1e-12)


def test_sanm_with_slices_off_equals_geometric(cfg, iris):
    """Second implementation: SANM with all 12 slices off, J known and Omega_c in the "held"
    form (no thrust-rate term, as the baseline) is Lee 2010."""
    geo = make_controller("geometric", cfg, iris)
    sanm = make_controller("sanm", cfg.with_sanm(slices=OFF, omega_c="held"), iris)
    plant = IdealPlant(iris.mass_kg * 1.1, iris.inertia_diag_kg_m2, x0=(1.0, 0.0, -2.0))
    st_g, st_s = geo.initial_state(), sanm.initial_state()
    for _k in range(500):
        meas = plant.state()
        ref = circle_ref(meas.t_s)
        st_g, og = geo.step(st_g, meas, ref)
        st_s, os_ = sanm.step(st_s, meas, ref)
        for fld in ("F_d_ned_N", "M_d_frd_Nm", "motor_cmd", "R_c", "Omega_c_rad_s", "e_R", "e_Omega_rad_s"):
            np.testing.assert_allclose(getattr(os_, fld), getattr(og, fld), rtol=1e-9, atol=1e-10, err_msg=fld)
        plant.step(og.f_achieved_N, og.M_achieved_frd_Nm, 0.004)


@pytest.mark.parametrize("name", ["geometric", "sanm"])
def test_tracks_circle_with_perfect_model(cfg, iris, name):
    c = make_controller(name, cfg, iris)
    # start on the trajectory (position and velocity) so no transient is learnt
    plant = IdealPlant(iris.mass_kg, iris.inertia_diag_kg_m2, x0=(1.0, 0.0, -2.0), v0=(0.0, 0.5, 0.0))
    st, outs = fly(c, plant, circle_ref, 8.0)
    err = np.array([np.linalg.norm(o.e_x_m) for o in outs])
    assert err.max() < 0.01


def test_heavier_true_mass_makes_m_bar_grow(cfg, iris):
    c = make_controller("sanm", cfg, iris)
    plant = IdealPlant(iris.mass_kg * 1.3, iris.inertia_diag_kg_m2)
    st, outs = fly(c, plant, hover_ref, 6.0)
    assert st.m_bar_kg[2] > iris.mass_kg * 1.1       # moved toward the true 1.95 kg
    e_geo = fly(make_controller("geometric", cfg, iris),
                IdealPlant(iris.mass_kg * 1.3, iris.inertia_diag_kg_m2), hover_ref, 6.0)[1][-1].e_x_m[2]
    assert abs(outs[-1].e_x_m[2]) < 0.5 * abs(e_geo)  # and it removed most of the sag


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_constant_force_disturbance_makes_phi_x_bar_move_toward_it(cfg, iris, axis):
    phi = np.zeros(3)
    phi[axis] = 1.5                                   # m/s^2
    c = make_controller("sanm", cfg.with_sanm(slices=SliceMask(mass=(False,) * 3)), iris)
    plant = IdealPlant(iris.mass_kg, iris.inertia_diag_kg_m2, phi_x=phi)
    st, outs = fly(c, plant, hover_ref, 8.0)
    est = c.step(st.copy(), plant.state(), hover_ref(plant.t))[1].phi_x_bar_m_s2
    assert est[axis] == pytest.approx(1.5, rel=0.25)
    assert np.linalg.norm(outs[-1].e_x_m) < 0.05


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_constant_moment_disturbance_makes_phi_R_bar_move_toward_it(cfg, iris, axis):
    phi = np.zeros(3)
    phi[axis] = 2.0                                   # rad/s^2
    c = make_controller("sanm", cfg.with_sanm(slices=SliceMask(inertia=(False,) * 3)), iris)
    plant = IdealPlant(iris.mass_kg, iris.inertia_diag_kg_m2, phi_R=phi)
    st, outs = fly(c, plant, hover_ref, 6.0)
    est = c.step(st.copy(), plant.state(), hover_ref(plant.t))[1].phi_R_bar_rad_s2
    assert est[axis] == pytest.approx(2.0, rel=0.25)


def test_mass_bound_case_pulls_m_bar_back(cfg, iris):
    """Above m_max with s <= 0 the third case applies: m_bar decreases at rate s_m m_bar^2/eta_m."""
    cfg = cfg.with_sanm(m_max_ratio=1.2)   # keeps the test state inside the thrust range
    c = make_controller("sanm", cfg, iris)
    st = c.initial_state()
    m_max = cfg.sanm.m_max_ratio * iris.mass_kg
    st.inv_m_bar = np.full(3, 1.0 / (1.1 * m_max))
    st.t_last_s = 0.0
    # vehicle below the reference and sinking: E^T P B > 0, F_d[2] < 0 -> s < 0
    meas = VehicleState(0.004, np.array([0, 0, -1.9]), np.array([0, 0, 0.2]), np.eye(3), Z.copy())
    st2, out = c.step(st, meas, hover_ref(0.004))
    s = c.p12[2] * 0.1 + c.p22[2] * 0.2
    assert s * out.F_d_ned_N[2] < 0
    expected = st.inv_m_bar[2] + 0.004 * cfg.sanm.s_m / cfg.sanm.eta_m
    assert st2.inv_m_bar[2] == pytest.approx(expected, rel=1e-12)
    assert st2.m_bar_kg[2] < st.m_bar_kg[2]
    # below m_max the same error makes m_bar grow by the main law
    st.inv_m_bar = np.full(3, 1.0 / iris.mass_kg)
    st3, out = c.step(st, meas, hover_ref(0.004))
    expected = st.inv_m_bar[2] + 0.004 * s * out.F_d_ned_N[2] / cfg.sanm.eta_m
    assert st3.inv_m_bar[2] == pytest.approx(expected, rel=1e-12)
    assert st3.m_bar_kg[2] > iris.mass_kg


def test_weight_norm_never_exceeds_r_w(cfg, iris):
    # gamma_x per unit Q (Q_diag scales P, hence the law's signal): 5e3 at Q = I
    small = cfg.with_sanm(r_w_x=0.5, r_w_R=0.7, gamma_x=np.full(3, 5e3 / cfg.sanm.Q_diag[0]),
                          gamma_R=np.full(3, 5e4))
    c = make_controller("sanm", small, iris)
    st = c.initial_state()
    rng = np.random.default_rng(0)
    for k in range(400):
        meas = VehicleState(0.004 * k, rng.normal(scale=0.3, size=3) + [0, 0, -2], rng.normal(size=3),
                            euler_to_R(*rng.normal(scale=0.2, size=3)), rng.normal(size=3))
        st, out = c.step(st, meas, hover_ref(0.004 * k))
        assert np.all(np.linalg.norm(st.W_x, axis=1) <= 0.5 + 1e-12)
        assert np.all(np.linalg.norm(st.W_R, axis=1) <= 0.7 + 1e-12)
        assert np.all(np.isfinite(out.motor_cmd)) and np.all((out.motor_cmd >= 0) & (out.motor_cmd <= 1))
    assert np.linalg.norm(st.W_x, axis=1).max() == pytest.approx(0.5)  # the bound was reached


def test_saturation_holds_the_adaptive_laws(cfg, iris):
    c = make_controller("sanm", cfg, iris)
    st = c.initial_state()
    st.t_last_s = 0.0
    # 3 m below the reference: demands more thrust than exists
    meas = VehicleState(0.004, np.array([0, 0, 3.0]), np.array([0, 0, 3.0]), np.eye(3), Z.copy())
    st2, out = c.step(st, meas, hover_ref(0.004))
    assert out.saturated and out.f_achieved_N < out.f_d_N
    np.testing.assert_array_equal(st2.inv_m_bar, st.inv_m_bar)
    np.testing.assert_array_equal(st2.W_x, st.W_x)


@pytest.mark.parametrize("field,value", [("x_ned_m", [np.nan, 0, 0]), ("Omega_frd_rad_s", [0, np.inf, 0]),
                                         ("R", np.full((3, 3), np.nan))])
@pytest.mark.parametrize("name", ["geometric", "geometric-integral", "sanm"])
def test_non_finite_inputs_refused(cfg, iris, name, field, value):
    c = make_controller(name, cfg, iris)
    st = c.initial_state()
    bad = dataclasses.replace(hover_state(), **{field: np.array(value, dtype=float)})
    with pytest.raises(ControlInputError, match=field):
        c.step(st, bad, hover_ref())
    bad_ref = dataclasses.replace(hover_ref(), a_ned_m_s2=np.array([0, np.nan, 0]))
    with pytest.raises(ControlInputError, match="a_ned_m_s2"):
        c.step(st, hover_state(), bad_ref)
    assert st.t_last_s is None and st.steps == 0   # nothing propagated


@pytest.mark.parametrize("name", ["geometric", "geometric-integral", "sanm"])
def test_dt_not_advancing_refused(cfg, iris, name):
    c = make_controller(name, cfg, iris)
    st, _ = c.step(c.initial_state(), hover_state(1.0), hover_ref(1.0))
    for t in (1.0, 0.9):
        with pytest.raises(ControlInputError, match="does not advance"):
            c.step(st, hover_state(t), hover_ref(t))
    assert st.t_last_s == 1.0


def test_state_copy_and_restore_reproduce_the_run(cfg, iris):
    c = make_controller("sanm", cfg, iris)
    plant = IdealPlant(iris.mass_kg * 1.2, iris.inertia_diag_kg_m2, phi_x=(0.5, 0, 0))
    st, _ = fly(c, plant, hover_ref, 2.0)
    restored = ControllerState.from_dict(st.to_dict())
    meas = plant.state()
    a = c.step(st.copy(), meas, hover_ref(meas.t_s))[1]
    b = c.step(restored, meas, hover_ref(meas.t_s))[1]
    np.testing.assert_array_equal(a.motor_cmd, b.motor_cmd)


def test_scenario_2_drops_the_gyroscopic_term(cfg, iris):
    s1 = make_controller("sanm", cfg, iris, J_known=True)
    s2 = make_controller("sanm", cfg, iris, J_known=False)
    Om = np.array([1.0, -2.0, 3.0])
    meas = VehicleState(0.0, np.array([0, 0, -2.0]), Z.copy(), np.eye(3), Om)
    o1 = s1.step(s1.initial_state(), meas, hover_ref())[1]
    o2 = s2.step(s2.initial_state(), meas, hover_ref())[1]
    J = iris.J_kg_m2
    np.testing.assert_allclose(o1.M_d_frd_Nm - o2.M_d_frd_Nm, np.cross(Om, J @ Om), atol=1e-12)


def test_unknown_controller_name_refused(cfg, iris):
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("pid", cfg, iris)
