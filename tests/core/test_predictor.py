"""The state predictor for a known actuator delay (core/predictor.py).

Checked against an independent integration (the ideal rigid-body plant at 0.1 ms steps
driven by the same wrench sequence), against the trajectory's own sample at t + tau, and
in closed loop: with a perfect model, a delayed loop with the predictor flies the
undelayed loop's trajectory.
"""

import math
from collections import deque

import numpy as np
import pytest

from sanm_companion.config.controller_file import load_controller_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.controller import make_controller
from sanm_companion.core.predictor import advance_reference_lists, predict, predict_state_lists, push_history
from sanm_companion.core.so3 import euler_to_R
from sanm_companion.core.trajectory import Figure8
from tests.core.ideal_plant import IdealPlant
from tests.core.test_controllers import circle_ref


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


def test_push_history_keeps_only_commands_still_in_flight():
    h = ()
    for k in range(20):
        h = push_history(h, 0.004 * k, 14.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.02)
    # at t = 0.076 the commands acting over [t, t + 0.02) were issued at 0.056 .. 0.072
    ts = [e[0] for e in h]
    assert ts[-1] == pytest.approx(0.076) and ts[0] == pytest.approx(0.056)
    assert len(h[0]) == 8


def test_reference_advanced_by_taylor_equals_the_sample_at_t_plus_tau():
    tau = 0.04
    fig = Figure8(np.array([0.0, 0.0, -2.0]), (1.25, 0.75), 2 * math.pi, ramp_s=1.0)
    for traj in (fig.sample, circle_ref):
        for t in (2.0, 3.7):
            r0, r1 = traj(t), traj(t + tau)
            adv = advance_reference_lists(tau, r0.x_ned_m.tolist(), r0.v_ned_m_s.tolist(), r0.a_ned_m_s2.tolist(),
                                          r0.j_ned_m_s3.tolist(), r0.s_ned_m_s4.tolist(), r0.b1d.tolist(),
                                          r0.b1d_dot.tolist(), r0.b1d_ddot.tolist())
            np.testing.assert_allclose(adv[0], r1.x_ned_m, atol=1e-6)
            np.testing.assert_allclose(adv[1], r1.v_ned_m_s, atol=1e-5)
            np.testing.assert_allclose(adv[2], r1.a_ned_m_s2, atol=1e-3)   # remainder x_d^(5) tau^3 / 6
            np.testing.assert_allclose(adv[5], r1.b1d, atol=1e-6)
            assert np.linalg.norm(adv[5]) == pytest.approx(1.0)


def test_prediction_matches_an_independent_integration(iris):
    """10 in-flight commands of 4 ms (tau = 40 ms) from a tilted, rotating, moving state."""
    rng = np.random.default_rng(7)
    m, J = iris.mass_kg, np.array(iris.inertia_diag_kg_m2)
    t0, tau, dt = 5.0, 0.04, 0.004
    R0 = euler_to_R(0.2, -0.1, 0.7)
    plant = IdealPlant(m, J, x0=(1.0, -0.5, -2.0), v0=(0.8, -0.3, 0.2))
    plant.R, plant.Om, plant.t = R0.copy(), np.array([0.4, -0.6, 0.3]), t0
    start = plant.state()
    wrenches = [(m * 9.80665 * (1 + 0.2 * rng.standard_normal()), 0.05 * rng.standard_normal(3))
                for _ in range(10)]
    h = ()
    for i, (f, M) in enumerate(wrenches):    # issued at t0 - tau + i dt: act from t0 + i dt
        h = push_history(h, t0 - tau + i * dt, f, M, (0.0, 0.0, 0.0), tau)
    for f, M in wrenches:
        plant.step(f, M, dt, h=1e-4)
    x, v, R, Om = predict_state_lists(t0, start.x_ned_m.tolist(), start.v_ned_m_s.tolist(), start.R.tolist(),
                                      start.Omega_frd_rad_s.tolist(), h, tau, [1 / m] * 3, J.tolist())
    np.testing.assert_allclose(x, plant.x, atol=2e-5)
    np.testing.assert_allclose(v, plant.v, atol=1e-3)
    np.testing.assert_allclose(Om, plant.Om, atol=2e-3)
    dR = np.asarray(R).T @ plant.R
    assert math.degrees(math.acos(min(1.0, (np.trace(dR) - 1) / 2))) < 0.02
    # and the array wrapper returns the same state, with the reference at t + tau
    s2, r2 = predict(start, circle_ref(t0), h, tau, np.full(3, 1 / m), J)
    np.testing.assert_allclose(s2.x_ned_m, x) and np.testing.assert_allclose(s2.R, R)
    assert s2.t_s == t0 and r2.t_s == pytest.approx(t0 + tau)
    # nothing to predict without history or delay
    assert predict(start, circle_ref(t0), (), tau, np.full(3, 1 / m), J)[0] is start


@pytest.mark.parametrize("name", ["sanm", "geometric"])
def test_predictor_restores_the_undelayed_loop_under_a_40_ms_delay(iris, name):
    """Nominal plant without motor lag, commands applied 40 ms late: without the predictor
    both controllers limit-cycle against the rotor limits; with it told the delay they
    track as the undelayed loop does."""
    import dataclasses

    base = load_controller_config("default")
    delay_steps, dt, n = 10, 0.004, 1000

    def run(steps, cfg):
        c = make_controller(name, cfg, iris)
        plant = IdealPlant(iris.mass_kg, iris.inertia_diag_kg_m2, x0=(1.2, 0.1, -2.0))
        st, q, sat, errs = c.initial_state(), deque(), 0, []
        hover = (iris.mass_kg * 9.80665, np.zeros(3))
        for _ in range(n):
            meas = plant.state()
            st, out = c.step(st, meas, circle_ref(meas.t_s))
            sat += out.saturated
            errs.append(np.linalg.norm(meas.x_ned_m - circle_ref(meas.t_s).x_ned_m))
            q.append((out.f_achieved_N, out.M_achieved_frd_Nm))
            f, M = q.popleft() if len(q) > steps else hover
            plant.step(f, M, dt)
        return max(errs[250:]), sat

    e0, s0 = run(0, base)
    ep, sp = run(delay_steps, dataclasses.replace(base, prediction_delay_s=delay_steps * dt))
    en, sn = run(delay_steps, base)
    assert sn > 0.5 * n                       # without: saturated most of the time
    assert sp <= s0 + 10 and ep < 1.3 * e0 + 0.01
