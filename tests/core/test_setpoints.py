"""The output modes (core.setpoints) and PX4's mixer model (common.px4_mixer), each against
something independent: PX4's own generated mixer table, a second implementation (the
emulated autopilot's PX4 attitude law), round trips and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sanm_companion.common.px4_mixer import (
    PX4_SITL_ESC_MAPS,
    Px4Mixer,
    load_mixer_geometry,
    mismatch,
    mix,
    mixer_scales,
    px4_esc_map,
)
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core import setpoints as sp
from sanm_companion.core.so3 import R_to_quat
from tests.core.ideal_plant import expm_so3

# PX4 v1.13's generated mixer_multirotor_normalized.generated.h, _config_quad_wide (roll,
# pitch, yaw, thrust scales per rotor), as PX4's build prints them (6 decimals)
PX4_QUAD_WIDE = np.array([[-0.495383, 0.707107, 0.765306, 1.0], [0.495383, -0.707107, 1.0, 1.0],
                          [0.495383, 0.707107, -0.765306, 1.0], [-0.495383, -0.707107, -1.0, 1.0]])


def test_quad_wide_scales_are_px4s_generated_table():
    np.testing.assert_allclose(mixer_scales(load_mixer_geometry("quad_wide")), PX4_QUAD_WIDE, atol=1e-6)


def test_unmix_inverts_mix_and_mix_desaturates_like_px4():
    m = Px4Mixer(load_mixer_geometry("quad_wide"))
    rng = np.random.default_rng(2)
    for _ in range(200):
        u = rng.uniform(0.3, 0.7, 4)
        c = m.unmix(u)
        np.testing.assert_allclose(m.mix(c), u, atol=1e-12)
    # airmode off never raises thrust to unsaturate: a large roll at low thrust is cut
    out = mix(m.scales, 1.0, 0.0, 0.0, 0.1)
    assert out.min() >= 0.0 and out.max() <= 1.0 and out.max() < 0.1 + 0.5
    np.testing.assert_allclose(mix(m.scales, 0.0, 0.0, 0.0, 0.6), [0.6] * 4)


def test_mixer_fits_iris_and_refuses_lee2010():
    g = load_mixer_geometry("quad_wide")
    assert mismatch(g, load_vehicle("iris")) == ""
    assert "motor order" in mismatch(g, load_vehicle("lee2010"))


def test_esc_maps_by_px4_version():
    assert px4_esc_map((1, 13, 3)) == PX4_SITL_ESC_MAPS[(1, 13)] == (875.0, 175.0)
    assert px4_esc_map((1, 15, 4)) == (1000.0, 100.0) and px4_esc_map((1, 12, 0)) == (875.0, 175.0)


@pytest.mark.parametrize("esc,k", [(None, 0.0), (sp.EscMap(875.0, 175.0), 0.0), (sp.EscMap(1000.0, 100.0), 0.3)])
def test_thrust_model_round_trip_and_closed_form(esc, k):
    iris = load_vehicle("iris")
    tm = sp.ThrustModel.of(iris, k, esc)
    for f in np.linspace(tm.collective_N(0.0), tm.f_max_N, 17):
        assert tm.collective_N(tm.normalized(f)) == pytest.approx(f, rel=1e-9, abs=1e-9)
    a, b = (iris.omega_max_rad_s, 0.0) if esc is None else (esc.a_rad_s, esc.b_rad_s)
    f = 14.7
    m = (math.sqrt(f / (4 * iris.c_T_N_per_radps2)) - b) / a
    assert tm.normalized(f) == pytest.approx((1 - k) * m + k * m * m, rel=1e-12)
    assert tm.normalized(-5.0) == tm.normalized(tm.collective_N(0.0)) and tm.normalized(1e9) == 1.0


def test_body_rate_command_is_p_on_the_attitude_error_plus_the_feedforward():
    rng = np.random.default_rng(4)
    k = np.array([6.5, 6.5, 2.8])
    for _ in range(50):
        R = expm_so3(rng.normal(size=3))
        small = rng.normal(size=3) * 1e-4
        Rc = R @ expm_so3(small)                     # R_c = R exp(small): e_R = -small to first order
        w = rng.normal(size=3)
        got = sp.body_rate_command(R, Rc, w, k)
        np.testing.assert_allclose(got, k * small + (R.T @ Rc) @ w, atol=1e-7)


def test_attitude_lead_makes_px4s_attitude_law_give_the_rates_command():
    """PX4's attitude law (the emulation's second implementation) on the led setpoint gives,
    to first order, the body-rate command of the rates mode."""
    from types import SimpleNamespace

    from sim_bridge.autopilot.px4_control import attitude_rate_setpoint

    rng = np.random.default_rng(5)
    tm = sp.ThrustModel.of(load_vehicle("iris"))
    k = np.array(sp.PX4_ATTITUDE_P_GAINS)
    for _ in range(30):
        R = expm_so3(rng.normal(size=3) * 0.5)
        Rc = R @ expm_so3(rng.normal(size=3) * 0.01)
        w = rng.normal(size=3) * 0.05
        out = SimpleNamespace(R_c=Rc, Omega_c_rad_s=w, f_d_N=14.7)
        led = sp.attitude_setpoint(out, tm)
        px4 = attitude_rate_setpoint(R_to_quat(R), led.q_wxyz, math.nan)
        np.testing.assert_allclose(px4, sp.body_rate_command(R, Rc, w, k), atol=2e-3)
        plain = attitude_rate_setpoint(R_to_quat(R), sp.attitude_setpoint(out, tm, lead=False).q_wxyz, math.nan)
        assert np.linalg.norm(plain - px4) > 0.5 * np.linalg.norm((R.T @ Rc) @ w)   # the lead is the ff


def test_controls_setpoint_through_px4s_chain_gives_the_motor_commands():
    iris = load_vehicle("iris")
    mixer = Px4Mixer(load_mixer_geometry("quad_wide"))
    esc = sp.EscMap(875.0, 175.0)
    u = np.array([0.62, 0.66, 0.64, 0.63])          # omega = u * omega_max
    s = sp.controls_setpoint(u, mixer, iris.omega_max_rad_s, esc)
    outputs = mixer.mix(s.controls)                 # what PX4 makes of it
    omega = np.array([esc.speed(m) for m in outputs])
    np.testing.assert_allclose(omega / iris.omega_max_rad_s, u, atol=1e-12)
    assert not s.clipped
    assert sp.controls_setpoint(np.zeros(4), mixer, iris.omega_max_rad_s, esc).clipped   # below idle


def test_neutral_setpoints_and_refusals():
    assert sp.neutral_setpoint("motors", 4).controls == (0.0,) * 4
    assert sp.neutral_setpoint("rates", 4).thrust == 0.0
    assert sp.neutral_setpoint("attitude", 4, np.eye(3)).q_wxyz == (1.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        sp.neutral_setpoint("torque", 4)
    with pytest.raises(ValueError):
        sp.EscMap(-1.0, 0.0)
