"""The paper's sufficient conditions (core/stability.py) and their check at load time.

Independent checks: the c_R bound against the positive definiteness of the paper's
matrices M_R (eq. Matrix_R) and M_R1, M_R2 (eq. Matrix_R_1and2) computed by eigenvalues;
the Xi bound against the Schur complement (eq. Schur Complement1); Xi's linear scaling with
Q; the loader's refusals name file, key and bound; a settings file with Q, eta_m, s_m and
gamma_x rescaled together flies the same controller.
"""

import math

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.validate import ConfigError
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.stability import (
    StabilityDomain,
    c_R_bound,
    coupling_xi,
    in_rotational_domain,
    rbf_norm_max,
    xi_bound,
)
from tests.core.ideal_plant import IdealPlant

K_R, K_OM = 107.0, 31.0


def _pd(M) -> bool:
    return bool(np.linalg.eigvalsh(np.asarray(M, dtype=float)).min() > 0)


def _M_R(c):            # eq. Matrix_R
    return [[K_R * c / 2, -K_OM * c / 2], [-K_OM * c / 2, (K_OM - c) / 2]]


def test_c_R_bound_is_where_the_papers_matrices_stop_being_positive_definite():
    bound, terms = c_R_bound(K_R, K_OM, 1.0)
    assert bound == pytest.approx(K_R * K_OM / (K_OM ** 2 + K_R))     # 3.1058 for these gains
    assert terms["sqrt(k_R)"] == pytest.approx(math.sqrt(K_R)) and terms["k_Omega"] == K_OM
    psi = 1.0
    for c in (0.5 * bound, 0.99 * bound):
        assert _pd(_M_R(c))
        assert _pd([[K_R / 2, -c / 2], [-c / 2, 0.5]])                        # M_R1
        assert _pd([[K_R / (2 - psi), c / 2], [c / 2, 0.5]])                  # M_R2
    assert not _pd(_M_R(1.01 * bound))
    # the first term always binds: k_R k_Om / (k_Om^2 + k_R) <= sqrt(k_R) / 2 (AM-GM) and < k_Om
    rng = np.random.default_rng(3)
    for kR, kO in 10.0 ** rng.uniform(-2, 3, size=(200, 2)):
        b, t = c_R_bound(kR, kO, rng.uniform(0.01, 1.99))
        assert b == t["k_R k_Omega / (k_Omega^2 + k_R)"]


def test_xi_bound_is_the_schur_complement_condition():
    for c in (1.0, 2.0, 2.75, 3.0):
        xb = xi_bound(K_R, K_OM, c)
        for xi, pd in ((0.98 * xb, True), (1.02 * xb, False)):
            schur = [[K_R * c / 2 - xi, -K_OM * c / 2], [-K_OM * c / 2, (K_OM - c) / 2]]
            assert _pd(schur) == pd
    assert xi_bound(K_R, K_OM, K_OM) == -math.inf


def test_xi_scales_linearly_with_the_scale_of_Q():
    a = coupling_xi([16.0] * 3, [5.6] * 3, (1.0, 1.0), 4.0, 50.0, 100.0)
    b = coupling_xi([16.0] * 3, [5.6] * 3, (1e-3, 1e-3), 4.0, 50.0, 100.0)
    assert b == pytest.approx(1e-3 * a, rel=1e-9)


def test_rbf_norm_max():
    c = np.array([[0.0, 0.0], [1, 1], [1, -1], [-1, 1], [-1, -1]])
    # at the origin |h|^2 = 1 + 4 e^-2; the maximum is there by symmetry
    assert rbf_norm_max(c, np.ones(5)) == pytest.approx(math.sqrt(1 + 4 * math.exp(-2)), rel=1e-6)
    assert rbf_norm_max(np.zeros((1, 2)), np.ones(1)) == pytest.approx(1.0)


def test_default_settings_are_inside_the_conditions():
    r = load_controller_config("default").stability()
    assert r.c_R_ok and r.xi_ok
    assert r.c_R == 2.75 and r.c_R / r.c_R_bound < 0.9


def test_rotational_domains():
    # 100 deg roll at rest: Psi = 1 - cos(100 deg) = 1.17: outside D_0, inside D_R0
    psi = 1 - math.cos(math.radians(100))
    d = in_rotational_domain(psi, 2.0, K_R)
    assert not d["in_D_0"] and d["in_D_R0"]
    assert in_rotational_domain(0.1, 0.0, K_R)["in_D_0"]
    assert not in_rotational_domain(1.99, 2.0, K_R)["in_D_R0"]   # 2 k_R (2 - 1.99) = 2.14 < 4


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_loader_refuses_c_R_above_the_bound_naming_file_key_and_bound(tmp_path):
    p = _write(tmp_path, "[sanm]\nc_R_s = 3.2\n")
    with pytest.raises(ConfigError) as e:
        load_controller_config(p)
    assert e.value.file == str(p) and e.value.key == "sanm.c_R_s"
    assert "c_R < 3.10581" in str(e.value) and "unchecked" in str(e.value)
    # the paper's bound moves with the gains: a lower k_Omega tightens it
    p = _write(tmp_path, "[attitude]\nk_Omega_s = 50.0\n[sanm]\nc_R_s = 2.75\n")
    with pytest.raises(ConfigError, match=r"c_R < 2\.052") as e:   # 107*50/(2500+107)
        load_controller_config(p)
    assert e.value.key == "sanm.c_R_s"


def test_loader_refuses_Q_that_breaks_the_coupling_bound(tmp_path):
    p = _write(tmp_path, "[sanm]\nQ_diag = [1.0, 1.0]\n")
    with pytest.raises(ConfigError) as e:
        load_controller_config(p)
    assert e.value.key == "sanm.Q_diag" and "Xi = 1.007e+07" in str(e.value) and "18.5" in str(e.value)


def test_unchecked_flies_outside_on_purpose(tmp_path):
    c = load_controller_config(_write(tmp_path, "[sanm]\nc_R_s = 3.2\n[sanm.stability]\nunchecked = true\n"))
    assert c.stability_unchecked and not c.stability().c_R_ok


def test_bad_domain_keys_refused(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_controller_config(_write(tmp_path, "[sanm.stability]\npsi_R_max = 2.0\n"))
    assert e.value.key == "sanm.stability.psi_R_max"


def test_Q_eta_m_s_m_gamma_x_rescaled_together_is_the_same_controller(tmp_path):
    """Xi only fixes the scale of Q: Q = I with eta_m, s_m, gamma_x scaled back (the
    pre-issue-12 values) flies the default controller to rounding."""
    legacy = load_controller_config(_write(tmp_path, (
        "[sanm]\nQ_diag = [1.0, 1.0]\neta_m = 2.0\ns_m = 0.5\ngamma_x = [150.0, 150.0, 150.0]\n"
        "c_R_s = 2.75\n[sanm.stability]\nunchecked = true\n")))
    default = load_controller_config("default")
    iris = load_vehicle("iris")
    from tests.core.test_controllers import circle_ref

    outs = []
    for cfg in (default, legacy):
        c = make_controller("sanm", cfg, iris)
        plant = IdealPlant(iris.mass_kg * 1.3, iris.inertia_diag_kg_m2, x0=(1.2, 0.0, -2.0), phi_x=(0.5, 0, 0))
        st, series = c.initial_state(), []
        for _ in range(750):
            meas = plant.state()
            st, out = c.step(st, meas, circle_ref(meas.t_s))
            series.append(np.concatenate([out.F_d_ned_N, out.M_d_frd_Nm, st.m_bar_kg]))
            plant.step(out.f_achieved_N, out.M_achieved_frd_Nm, 0.004)
        outs.append(np.array(series))
    assert np.abs(outs[0][:, 6:] - 1.95).max() > 0.05     # the mass law was at work
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-7, atol=1e-9)


def test_domain_defaults():
    d = StabilityDomain()
    assert (d.psi_R_max, d.e_x_max_m, d.e_v_max_m_s, d.a_d_max_m_s2) == (1.0, 0.5, 1.0, 5.0)
