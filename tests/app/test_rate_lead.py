"""The ``rates`` lead (``Omega_c + tau_r Omegadot_c``) and the daemon's test setpoint delay:
the lead cancels a first-order rate loop's lag (integrated, against the analytic lag), the
profiles' defaults and the options that override them, and the delay line's order."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np
import pytest

from sanm_companion.app import fly
from sanm_companion.app.autopilots import ARDUPILOT, PX4
from sanm_companion.app.fly_cli import add_arguments, options_from_args
from sanm_companion.cli import main as companion_main
from sanm_companion.config.mission_file import load_mission
from sanm_companion.config.paths import resolve_config
from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core import setpoints as sp


def _track_ramp(lead_s: float, tau_r: float = 0.08, a=(0.0, 0.6, 0.0), t_end: float = 1.5) -> np.ndarray:
    """Body rate minus Omega_c at ``t_end`` when a first-order rate loop ``Omega' = (Omega_sp -
    Omega) / tau_r`` flies ``rates_setpoint`` for the ramp ``Omega_c = a t`` (R = R_c = I, so
    the attitude term is zero), rad/s, (3,)."""
    tm = sp.ThrustModel.of(load_vehicle("iris"))
    a_v = np.asarray(a)
    om, dt, t = np.zeros(3), 1e-4, 0.0
    while t < t_end - 1e-12:
        out = SimpleNamespace(R_c=np.eye(3), Omega_c_rad_s=a_v * t, Omegadot_c_rad_s2=a_v, f_d_N=14.7)
        w = np.asarray(sp.rates_setpoint(np.eye(3), out, tm, rate_lead_s=lead_s).rates_frd_rad_s)
        om = om + dt * (w - om) / tau_r
        t += dt
    return om - a_v * t


def test_the_lead_cancels_a_first_order_rate_loops_lag():
    a, tau_r = 0.6, 0.08
    lag = _track_ramp(0.0, tau_r, (0.0, a, 0.0))
    # without the lead the loop trails the ramp by a tau_r (1 - exp(-t / tau_r)) (analytic)
    assert lag[1] == pytest.approx(-a * tau_r * (1.0 - np.exp(-1.5 / tau_r)), rel=2e-3)
    led = _track_ramp(tau_r, tau_r, (0.0, a, 0.0))
    assert abs(led[1]) < 1e-3 * a * tau_r            # with it: none left (Euler's O(dt) only)


def test_rates_setpoint_with_the_lead_is_the_command_for_omega_c_plus_tau_omegadot_c():
    rng = np.random.default_rng(8)
    tm = sp.ThrustModel.of(load_vehicle("iris"))
    for _ in range(20):
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
        Rc = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        Rc *= np.sign(np.linalg.det(Rc))
        w, wd = rng.normal(size=3), rng.normal(size=3)
        out = SimpleNamespace(R_c=Rc, Omega_c_rad_s=w, Omegadot_c_rad_s2=wd, f_d_N=14.7)
        got = sp.rates_setpoint(R, out, tm, rate_lead_s=0.05).rates_frd_rad_s
        want = sp.body_rate_command(R, Rc, w + 0.05 * wd, sp.PX4_ATTITUDE_P_GAINS)
        np.testing.assert_allclose(got, want, atol=1e-12)
        assert sp.rates_setpoint(R, out, tm).rates_frd_rad_s == tuple(
            sp.body_rate_command(R, Rc, w, sp.PX4_ATTITUDE_P_GAINS).tolist())     # default: no lead


def _options(argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--no-log"] + argv)
    return options_from_args(args, load_mission(resolve_config(args.mission, "scenarios")))


def test_profiles_and_options():
    assert PX4.rate_lead_s == sp.PX4_RATE_LOOP_LAG_S == 0.08 and ARDUPILOT.rate_lead_s == 0.0
    assert "rate_lead_s" in fly.PROFILE_SESSION_FIELDS
    o = _options([])
    assert "rate_lead_s" in o.session_auto and o.test_setpoint_delay == 0     # the autopilot's
    o = _options(["--rate-lead-s", "0"])
    assert "rate_lead_s" not in o.session_auto and o.session.rate_lead_s == 0.0
    o = _options(["--rate-lead-s", "0.05", "--lockstep", "--test-setpoint-delay", "3"])
    assert o.session.rate_lead_s == 0.05 and o.test_setpoint_delay == 3


@pytest.mark.parametrize("argv, words", [
    (["--rate-lead-s", "0.6"], "--rate-lead-s"),
    (["--rate-lead-s", "-0.01"], "--rate-lead-s"),
    (["--test-setpoint-delay", "3"], "without --lockstep"),
    (["--test-setpoint-delay", "101", "--lockstep"], "--test-setpoint-delay"),
])
def test_bad_values_are_refused_in_one_line(argv, words, capsys):
    code = companion_main(["fly", "--no-log", "--connect", "udpin:127.0.0.1:0", "--connect-timeout-s", "1"] + argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and words in err[0] and "Traceback" not in err[0], err


def test_flyoptions_refuse_a_delay_without_lockstep():
    with pytest.raises(ValueError, match="lockstep"):
        fly.FlyOptions(test_setpoint_delay=2)
    with pytest.raises(ValueError, match="test_setpoint_delay"):
        fly.FlyOptions(test_setpoint_delay=-1, lockstep=True)


class _Sink:
    def __init__(self):
        self.sent: list = []

    def send(self, t_us, setpoint):
        self.sent.append((t_us, setpoint))
        return True


@pytest.mark.parametrize("n", [0, 1, 3])
def test_the_delay_line_sends_the_setpoint_of_n_states_before(n):
    mission = load_mission(resolve_config("figure8_wind", "scenarios"))
    d = fly.FlyDaemon(mission, fly.FlyOptions(lockstep=True, test_setpoint_delay=n))
    sink = _Sink()
    d.sink = sink   # a recording stand-in: the daemon is not opened
    sps = [sp.Setpoint("rates", rates_frd_rad_s=(0.0, 0.0, float(i)), thrust=0.5) for i in range(8)]
    for i, s in enumerate(sps):
        d._send_cmd(1000 * i, s, float(i))
    assert [t for t, _ in sink.sent] == [1000 * i for i in range(8)]          # the stamps are the states'
    assert [s.rates_frd_rad_s[2] for _, s in sink.sent] == [float(max(0, i - n)) for i in range(8)]
