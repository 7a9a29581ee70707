"""The in-process closed loop: acceptance on the shipped scenarios, scheduling, divergence,
determinism, the ``sim`` command's JSON and its tlog."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

import sanm_companion.app.sim_loop as sim_loop_mod
from sanm_companion.app.sim_loop import run_scenario
from sanm_companion.cli import main as cli_main
from sanm_companion.core.types import ControlOutput, VehicleState
from sanm_companion.mavlink.layout import SANM_ARRAY_ID, TRUTH_ARRAY_ID, unpack
from sim_bridge.scenario import list_builtin_scenarios, load_scenario

# attitude_recovery is an initial-condition scenario, not a disturbance one (tested below)
DISTURBANCE_SCENARIOS = [n for n in list_builtin_scenarios() if n not in ("hover_nominal", "attitude_recovery")]


# ----------------------------------------------------------------------------- acceptance
@pytest.mark.parametrize("controller", ["geometric", "sanm"])
def test_hover_nominal_below_one_centimetre(controller):
    r = run_scenario(load_scenario("hover_nominal"), controller)
    assert not r.diverged
    assert r.sim_time_s == pytest.approx(10.0)
    assert r.rmse_pos_m < 0.01 and r.max_pos_err_m < 0.01


def test_disturbance_scenarios_exist():
    assert len(DISTURBANCE_SCENARIOS) >= 8


@pytest.mark.parametrize("name", DISTURBANCE_SCENARIOS)
def test_sanm_beats_geometric_and_does_not_diverge(name):
    sc = load_scenario(name)
    geo = run_scenario(sc, "geometric")
    sanm = run_scenario(sc, "sanm")
    assert not sanm.diverged, sanm.diverged_reason
    assert sanm.sim_time_s == pytest.approx(sc.duration_s)
    # the disturbance must be felt: geometric control is visibly off the reference
    assert geo.rmse_pos_m > 0.002, f"{name}: geometric RMSE {geo.rmse_pos_m:.4f} m, no real disturbance"
    assert sanm.rmse_pos_m < geo.rmse_pos_m, (name, sanm.rmse_pos_m, geo.rmse_pos_m)


def test_estimates_account_for_the_true_weight():
    r = run_scenario(load_scenario("hover_mass_plus30"), "sanm")
    g = 9.80665
    assert r.truth["mass_kg"] == pytest.approx(1.95)
    m_z, phi_z = r.estimates["m_bar_kg"][2], r.estimates["phi_x_bar_m_s2"][2]
    # the mass slice grows from the nominal 1.5 kg (heavier vehicle -> larger m_bar) ...
    assert 1.5 < m_z < 1.95
    # ... and with phi_x_bar it predicts the true weight: F_d,z = -m_bar (g + phi_bar) = -m g
    assert m_z * (g + phi_z) == pytest.approx(1.95 * g, rel=0.02)
    # horizontal axes see no disturbance and stay at the nominal mass
    assert r.estimates["m_bar_kg"][:2] == pytest.approx([1.5, 1.5], abs=1e-6)


# ----------------------------------------------------------------------------- determinism
def test_same_seed_same_run_other_seed_other_turbulence():
    sc = load_scenario("figure8_wind")
    a = run_scenario(sc, "sanm", duration_s=4.0)
    b = run_scenario(sc, "sanm", duration_s=4.0)
    assert a.rmse_pos_m == b.rmse_pos_m and a.estimates == b.estimates
    c = run_scenario(dataclasses.replace(sc, seed=sc.seed + 1), "sanm", duration_s=4.0)
    assert c.rmse_pos_m != a.rmse_pos_m


# ----------------------------------------------------------------------------- scheduling
class _RecordingVehicle:
    """Stands in for JSBSimQuad: records which command each physics step received."""

    instances: list[_RecordingVehicle] = []

    def __init__(self, params, disturbances=None, physics_rate_hz=1000.0, seed=0,
                 initial_position_ned_m=(0, 0, 0), initial_yaw_rad=0.0, on_ground=True, **initial_motion) -> None:
        self.dt = 1.0 / physics_rate_hz
        self.i = 0
        self.applied: list[float] = []
        self.on_ground = on_ground
        self.x0 = np.asarray(initial_position_ned_m, dtype=float)
        _RecordingVehicle.instances.append(self)

    def start(self):
        pass

    def step(self, motor_cmd, n_steps=1):
        self.applied += [float(motor_cmd[0])] * n_steps
        self.i += n_steps

    def truth(self):
        t = self.i * self.dt
        state = VehicleState(t, self.x0.copy(), np.zeros(3), np.eye(3), np.zeros(3))
        return _Truth(state)

    def state(self):
        return self.truth().as_state()

    def close(self):
        pass


class _Truth:
    def __init__(self, state):
        self.state = state
        self.mass_kg = 1.5
        self.inertia_diag_kg_m2 = np.ones(3)
        self.force_dist_ned_N = np.zeros(3)
        self.moment_dist_frd_Nm = np.zeros(3)
        self.Omega_frd_rad_s = np.zeros(3)

    def as_state(self):
        return self.state


class _CountingController:
    """Returns motor command = 1e-3 * step index, and records the times it was given."""

    def __init__(self) -> None:
        self.times: list[float] = []

    def initial_state(self):
        return 0

    def step(self, st, meas, ref):
        self.times.append(meas.t_s)
        z = np.zeros(3)
        out = ControlOutput(np.full(4, 1e-3 * st), z, z, 0.0, 0.0, z, False, np.eye(3), z, z, z, z, z)
        return st + 1, out

    def estimates(self, st, out=None):
        # the iris model's own mass and inertia: inside the fault check's bounds (the session
        # would otherwise switch to the baseline, which here is this controller again)
        return {"m_bar_kg": np.full(3, 1.5), "J_bar_kg_m2": np.array([0.029125, 0.029125, 0.055225]),
                "phi_x_bar_m_s2": np.zeros(3), "phi_R_bar_rad_s2": np.zeros(3)}


@pytest.mark.parametrize("delay_s,rates", [(0.0, (1000.0, 250.0)), (0.006, (1000.0, 250.0)),
                                           (0.002, (500.0, 100.0)), (0.004, (1000.0, 250.0))])
def test_control_rate_and_actuator_delay_are_honoured(monkeypatch, delay_s, rates):
    ctrl = _CountingController()
    monkeypatch.setattr(sim_loop_mod, "JSBSimQuad", _RecordingVehicle)     # the names sim_loop flies with
    monkeypatch.setattr(sim_loop_mod, "make_controller", lambda *a, **k: ctrl)
    _RecordingVehicle.instances.clear()
    physics, control = rates
    sc = dataclasses.replace(load_scenario("hover_nominal"), physics_rate_hz=physics,
                             control_rate_hz=control, actuator_delay_s=delay_s, duration_s=1.0)
    r = run_scenario(sc, "sanm")
    veh = _RecordingVehicle.instances[-1]
    n_sub = int(physics / control)
    d = int(round(delay_s * physics))
    assert veh.on_ground is False  # in-process runs start in the air
    # one controller step per n_sub physics steps, timed by the vehicle clock
    assert r.control_steps == int(control * 1.0) + 1 == len(ctrl.times)
    np.testing.assert_allclose(np.diff(ctrl.times), 1.0 / control, rtol=1e-12)
    assert r.physics_steps == len(veh.applied) == (r.control_steps - 1) * n_sub
    # command k (computed at physics step k n_sub) acts from physics step k n_sub + d on;
    # before the first delayed command arrives the rotors hold command 0
    expected = [1e-3 * max(0, (i - d) // n_sub) for i in range(len(veh.applied))]
    np.testing.assert_allclose(veh.applied, expected, atol=1e-15)


# ----------------------------------------------------------------------------- divergence
def test_divergence_is_detected_and_stops_the_run(tmp_path):
    p = tmp_path / "shove.toml"
    p.write_text("""\
name = "shove"
duration_s = 10.0
settle_s = 0.0
[trajectory]
type = "hover"
position_ned_m = [0.0, 0.0, -2.0]
[disturbances.force]
kind = "step"
start_s = 0.5
value_ned_N = [80.0, 0.0, 0.0]
""")
    # the divergence checks alone (the monitor, observing, would have ended it earlier)
    r = run_scenario(load_scenario(p), "geometric", monitor="observe")
    assert r.diverged and "exceeded 5 m" in r.diverged_reason
    # 80 N north on 1.5 kg with 28 N of thrust: blown out of 5 m within about a second
    assert 0.5 < r.sim_time_s < 3.0
    assert r.max_pos_err_m > 5.0


@pytest.mark.parametrize("controller", ["geometric", "geometric-integral", "sanm"])
def test_attitude_recovery_from_100_deg(controller):
    """The [initial] table starts the vehicle rolled 100 deg, rolling away and drifting: every
    controller rights it (the turned-over check is armed only once the error has been below
    90 deg) and holds the hover after settle_s."""
    sc = load_scenario("attitude_recovery")
    r = run_scenario(sc, controller)
    assert not r.diverged, r.diverged_reason
    assert r.max_att_deg < 15.0 and r.rmse_pos_m < 0.1


def test_initial_state_reaches_the_vehicle():
    """roll, pitch, velocity and rate of [initial] are the vehicle's state at t = 0."""
    from sanm_companion.core.so3 import euler_to_R

    sc = dataclasses.replace(load_scenario("attitude_recovery"), initial_pitch_rad=0.3, initial_yaw_rad=0.7)
    first = []
    run_scenario(sc, "geometric", duration_s=0.02, observer=lambda k, m, r, o, s: first.append(m) if k == 0 else None)
    m = first[0]
    assert m.t_s == 0.0
    np.testing.assert_allclose(m.R, euler_to_R(sc.initial_roll_rad, 0.3, 0.7), atol=1e-9)
    np.testing.assert_allclose(m.v_ned_m_s, sc.initial_velocity_ned_m_s, atol=1e-9)
    np.testing.assert_allclose(m.Omega_frd_rad_s, sc.initial_rate_frd_rad_s, atol=1e-9)


def test_turning_over_is_divergence(tmp_path):
    """80 N up: F_d points down, b3c flips, the attitude error passes 90 deg and stays."""
    p = tmp_path / "lift.toml"
    p.write_text("""\
name = "lift"
duration_s = 10.0
settle_s = 0.0
[trajectory]
type = "hover"
position_ned_m = [0.0, 0.0, -2.0]
[disturbances.force]
kind = "step"
start_s = 0.5
value_ned_N = [0.0, 0.0, -80.0]
""")
    r = run_scenario(load_scenario(p), "geometric", monitor="observe")
    assert r.diverged and "turned over" in r.diverged_reason
    assert r.max_att_deg > 90.0 and 0.5 < r.sim_time_s < 3.0
    # the monitor saw it first: with the baseline flying, its first breach is the failsafe
    ev = r.monitor["events"]
    assert ev and ev[0]["rung"] == "failsafe" and ev[0]["t_s"] < r.sim_time_s
    # acting, it ends the run there, before the vehicle turns over
    acted = run_scenario(load_scenario(p), "geometric")
    assert not acted.diverged and acted.failsafe_reason.startswith("loss-of-control monitor")
    assert acted.sim_time_s == pytest.approx(ev[0]["t_s"]) and acted.sim_time_s < r.sim_time_s


# ----------------------------------------------------------------------------- command line
def test_json_output_parses_with_the_documented_fields(capsys):
    rc = cli_main(["sim", "--scenario", "hover_mass_plus30", "--json", "--duration", "4"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("scenario", "controller", "rmse_pos_m", "max_pos_err_m", "rmse_att_deg",
                "saturation_frac", "diverged", "sim_time_s", "wall_time_s", "realtime_factor",
                "estimates", "truth"):
        assert key in out
    assert out["scenario"] == "hover_mass_plus30" and out["controller"] == "sanm"
    assert out["sim_time_s"] == pytest.approx(4.0) and out["diverged"] is False
    assert out["realtime_factor"] == pytest.approx(out["sim_time_s"] / out["wall_time_s"])
    assert len(out["estimates"]["m_bar_kg"]) == 3 and out["truth"]["mass_kg"] == pytest.approx(1.95)
    assert 0.0 < out["rmse_pos_m"] < 0.5
    share = out["estimate_bound_share"]
    assert set(share) == {"m_bar", "J_bar", "W_x", "W_R"} and all(len(v) == 3 for v in share.values())
    assert all(0.0 <= x <= 1.0 for v in share.values() for x in v)


def test_readable_summary(capsys):
    assert cli_main(["sim", "--scenario", "hover_nominal", "--controller", "geometric",
                     "--duration", "3"]) == 0
    text = capsys.readouterr().out
    assert "controller  geometric" in text and "RMSE" in text and "diverged    no" in text


def test_bad_scenario_exits_2_naming_file_and_key_and_flies_nothing(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text('duration_s = 5.0\nwind_m_s = 3.0\n[trajectory]\ntype = "hover"\n'
                 'position_ned_m = [0.0, 0.0, -2.0]\n')
    log = tmp_path / "never.tlog"
    rc = cli_main(["sim", "--scenario", str(p), "--log", str(log)])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"{p}: wind_m_s: unknown key" in err
    assert not log.exists()
    assert cli_main(["sim", "--scenario", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml: file not found" in capsys.readouterr().err


def test_log_is_a_tlog_pymavlink_reads_with_counts_matching_the_run(tmp_path):
    from pymavlink import mavutil

    path = tmp_path / "run.tlog"
    sc = load_scenario("step_force")
    r = run_scenario(sc, "sanm", log_path=path, duration_s=5.0)
    n = r.control_steps
    assert n == 1251 and path.stat().st_size > 0
    conn = mavutil.mavlink_connection(str(path))
    counts: dict[tuple, int] = {}
    odom_t, sanm_t, stamps, truths = [], [], [], []
    while True:
        msg = conn.recv_msg()
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "BAD_DATA":
            pytest.fail(f"undecodable record in the tlog: {msg}")
        key = (kind, msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "DEBUG_FLOAT_ARRAY":
            key += (msg.name,)
        counts[key] = counts.get(key, 0) + 1
        stamps.append((msg._timestamp, getattr(msg, "time_usec", None)))
        if kind == "ODOMETRY":
            odom_t.append(msg.time_usec)
        elif kind == "DEBUG_FLOAT_ARRAY" and msg.array_id == SANM_ARRAY_ID:
            sanm_t.append(unpack(SANM_ARRAY_ID, msg.data)["t_s"])
        elif kind == "DEBUG_FLOAT_ARRAY" and msg.array_id == TRUTH_ARRAY_ID:
            truths.append(unpack(TRUTH_ARRAY_ID, msg.data))
    hb = int(math.ceil(n / sc.control_rate_hz))
    att = int(math.ceil(n / 5))
    assert counts == {
        ("HEARTBEAT", 1, 1): hb, ("HEARTBEAT", 1, 191): hb,
        ("ODOMETRY", 1, 1): n, ("ATTITUDE_QUATERNION", 1, 1): att,
        ("DEBUG_FLOAT_ARRAY", 1, 1, "TRUTH"): n,
        ("SET_ACTUATOR_CONTROL_TARGET", 1, 191): n, ("DEBUG_FLOAT_ARRAY", 1, 191, "SANM"): n,
    }
    assert sum(counts.values()) == sum(r.log_counts.values())
    # simulation-time stamps: ODOMETRY at k / control rate, the tlog stamp equal to it
    np.testing.assert_array_equal(odom_t, [round(k * 4000) for k in range(n)])
    np.testing.assert_allclose(sanm_t, np.arange(n) / 250.0, atol=1e-6)
    for stamp_s, time_usec in stamps:
        if time_usec is not None:
            assert stamp_s == pytest.approx(time_usec * 1e-6, abs=1e-6)
    # the truth carries the step force once it is on
    assert truths[0]["force_dist_ned_N"] == pytest.approx([0.0, 0.0, 0.0])
    assert truths[-1]["force_dist_ned_N"] == pytest.approx([3.0, 0.0, 2.0])
    assert truths[-1]["mass_kg"] == pytest.approx(1.5)


def test_log_reproducible_byte_for_byte(tmp_path):
    sc = load_scenario("moment_sine")
    run_scenario(sc, "sanm", log_path=tmp_path / "a.tlog", duration_s=1.0)
    run_scenario(sc, "sanm", log_path=tmp_path / "b.tlog", duration_s=1.0)
    assert (tmp_path / "a.tlog").read_bytes() == (tmp_path / "b.tlog").read_bytes()
