"""SANM's estimates made visible and kept honest: bound flags and counters, the optional
sigma-leakage, the hold outside the stability domain, the attitude recovery of
Proposition 1 from 170 deg."""

import dataclasses
import math

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.controller_state import BOUND_BITS, ControllerState
from sanm_companion.core.so3 import euler_to_R, rotation_angle_rad
from sanm_companion.core.types import VehicleState
from sanm_companion.mavlink import layout
from tests.core.ideal_plant import IdealPlant
from tests.core.test_controllers import Z, hover_ref


@pytest.fixture(scope="module")
def cfg():
    return load_controller_config("default")


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


def test_bound_flags_and_counters_follow_the_weight_projection(cfg, iris):
    small = cfg.with_sanm(r_w_x=0.5, r_w_R=0.7, gamma_x=np.full(3, 5e3 / cfg.sanm.Q_diag[0]),
                          gamma_R=np.full(3, 5e4))
    c = make_controller("sanm", dataclasses.replace(small, stability_domain=dataclasses.replace(
        small.stability_domain, e_x_max_m=10.0, e_v_max_m_s=10.0, psi_R_max=1.99)), iris)
    st = c.initial_state()
    rng = np.random.default_rng(0)
    counted = np.zeros(12, dtype=int)
    for k in range(300):
        meas = VehicleState(0.004 * k, rng.normal(scale=0.3, size=3) + [0, 0, -2], rng.normal(size=3),
                            euler_to_R(*rng.normal(scale=0.2, size=3)), rng.normal(size=3))
        st, out = c.step(st, meas, hover_ref(0.004 * k))
        wx = np.linalg.norm(st.W_x, axis=1)
        wr = np.linalg.norm(st.W_R, axis=1)
        for j in range(3):   # a set bit means the row sits on its bound
            assert bool(st.bound_flags >> (6 + j) & 1) == bool(wx[j] >= 0.5 * (1 - 1e-9))
            assert bool(st.bound_flags >> (9 + j) & 1) == bool(wr[j] >= 0.7 * (1 - 1e-9))
        assert out.bound_flags == st.bound_flags
        if k:
            counted += [(st.bound_flags >> i) & 1 for i in range(12)]
    assert list(st.bound_steps) == counted.tolist() and counted[6:].max() > 100
    # the SANM array carries the mask and the share comes back out of it
    assert layout.BOUND_BITS == BOUND_BITS
    share = layout.bound_share([float(st.bound_flags)] * 3 + [math.nan])
    assert share["W_x[0]"] == float(st.bound_flags & (1 << 6) > 0)
    vals = layout.sanm_values(0.0, hover_ref(), out, c.estimates(st, out), 2, 8, 0.004, 0.0)
    assert layout.unpack(layout.SANM_ARRAY_ID, layout.pack(layout.SANM_ARRAY_ID, vals))["bound_mask"] == st.bound_flags


def test_mass_on_its_bound_is_flagged(cfg, iris):
    c = make_controller("sanm", cfg, iris)
    st = c.initial_state()
    st.inv_m_bar = np.array([1.0 / iris.mass_kg, 1.0 / (2.1 * iris.mass_kg), 1.0 / (0.5 * iris.mass_kg)])
    st.t_last_s = 0.0
    st2, _ = c.step(st, VehicleState(0.004, np.array([0, 0, -2.0]), Z.copy(), np.eye(3), Z.copy()), hover_ref(0.004))
    # beyond m_max on axis 1 (the paper's third case pulls it back slowly), at m_min on axis 2
    assert st2.bound_flags & 0b111 == 0b110
    assert st2.bound_steps[:3] == (0, 1, 1)
    d = ControllerState.from_dict(st2.to_dict())
    assert d.bound_flags == st2.bound_flags and d.bound_steps == st2.bound_steps


def test_sigma_leakage_pulls_estimates_back_with_zero_error(cfg, iris):
    """At zero error the laws' signals vanish; with sigma the weights decay as exp(-sigma t)
    and 1/m_bar relaxes toward the nominal (ours, off by default)."""
    sig = 0.5
    leaky = make_controller("sanm", cfg.with_sanm(sigma_m=sig, sigma_J=sig, sigma_W_x=sig, sigma_W_R=sig), iris)
    plain = make_controller("sanm", cfg, iris)
    for c, decays in ((leaky, True), (plain, False)):
        st = c.initial_state()
        st.W_x[2] = 0.2   # vertical only: a fixed state with a tilt command would saturate
        st.inv_m_bar = np.full(3, 1.0 / (1.2 * iris.mass_kg))
        st.t_last_s = 0.0
        W0, u0 = st.W_x.copy(), st.inv_m_bar.copy()
        for k in range(1, 251):   # 1 s at the reference: zero error
            meas = VehicleState(0.004 * k, np.array([0, 0, -2.0]), Z.copy(), np.eye(3), Z.copy())
            st, _ = c.step(st, meas, hover_ref(0.004 * k))
        if decays:
            # discrete: (1 - sigma dt)^250
            np.testing.assert_allclose(st.W_x, W0 * (1 - sig * 0.004) ** 250, rtol=0.02)
            assert abs(st.inv_m_bar[0] - 1 / iris.mass_kg) < 0.7 * abs(u0[0] - 1 / iris.mass_kg)
        else:
            np.testing.assert_allclose(st.W_x[:2], W0[:2], rtol=1e-3)


def test_laws_hold_outside_the_stability_domain(cfg, iris):
    c = make_controller("sanm", cfg, iris)
    st = c.initial_state()
    st.t_last_s = 0.0
    # climbing at 1.2 m/s (> e_v_max_m_s = 1): less thrust, level, nothing saturates
    far = VehicleState(0.004, np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, -1.2]), np.eye(3), Z.copy())
    st2, _ = c.step(st, far, hover_ref(0.004))
    assert st2.laws_held == 15
    np.testing.assert_array_equal(st2.W_x, st.W_x)
    np.testing.assert_array_equal(st2.inv_m_bar, st.inv_m_bar)
    near = VehicleState(0.004, np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, -0.8]), np.eye(3), Z.copy())
    st3, _ = c.step(st, near, hover_ref(0.004))
    assert st3.laws_held == 0 and not np.array_equal(st3.W_x, st.W_x)
    # switched off, the laws run out there too
    c_off = make_controller("sanm", cfg.with_sanm(hold_outside_domain=False), iris)
    st4, _ = c_off.step(st, far, hover_ref(0.004))
    assert st4.laws_held == 0 and not np.array_equal(st4.W_x, st.W_x)


@pytest.mark.parametrize("name", ["sanm", "geometric"])
def test_attitude_recovers_from_170_deg(cfg, iris, name):
    """Proposition 1 (almost-global attitude attraction): from a 170 deg roll at rest the
    attitude error falls below 2 deg within 2 s, on the ideal plant (no ground, no position
    bound; the vehicle falls while it rights itself). Later, climbing back at full thrust,
    the desired force points down and R_c itself turns over (geometric control has no tilt
    limit), so only the recovery is checked."""
    c = make_controller(name, cfg, iris)
    plant = IdealPlant(iris.mass_kg, iris.inertia_diag_kg_m2, x0=(0.0, 0.0, -50.0))
    plant.R = euler_to_R(math.radians(170.0), 0.0, 0.0)
    st = c.initial_state()
    errs = []
    for _ in range(500):   # 2 s at 250 Hz
        meas = plant.state()
        st, out = c.step(st, meas, hover_ref(meas.t_s, z=-50.0))
        errs.append(math.degrees(rotation_angle_rad(meas.R, out.R_c)))
        assert np.all(np.isfinite(out.motor_cmd))
        plant.step(out.f_achieved_N, out.M_achieved_frd_Nm, 0.004)
    assert errs[0] > 169.0 and min(errs) < 2.0
