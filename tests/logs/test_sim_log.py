"""The log tools on a real log: ``run_scenario(..., log_path=)`` (what ``sanm-companion
sim --log`` writes). The summary's numbers, computed from the float32 telemetry in the
file, are checked against the sim's own in-memory float64 metrics and estimates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sanm_companion.logs.plot import PANEL_TITLES, plot_flight
from sanm_companion.logs.reader import read_tlog
from sanm_companion.logs.summary import summarize

DURATION_S = 4.0


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    from sanm_companion.app.sim_loop import run_scenario
    from sanm_companion.config.paths import resolve_config
    from sim_bridge.scenario import load_scenario

    sc = load_scenario(resolve_config("figure8_wind", "scenarios"))
    sc = dataclasses.replace(sc, settle_s=0.0)          # the sim's metrics then cover every sample
    path = tmp_path_factory.mktemp("sim") / "figure8.tlog"
    result = run_scenario(sc, "sanm", log_path=path, duration_s=DURATION_S)
    return result, read_tlog(path)


def test_sim_log_summary_matches_the_sims_metrics(sim_run):
    result, log = sim_run
    assert not result.diverged
    s = summarize(log)
    assert not s["read"]["damaged"]
    assert s["messages"] == {"ATTITUDE_QUATERNION": result.log_counts["ATTITUDE_QUATERNION"],
                             "HEARTBEAT": result.log_counts["HEARTBEAT"],
                             "ODOMETRY": result.log_counts["ODOMETRY"],
                             "SET_ACTUATOR_CONTROL_TARGET": result.log_counts["SET_ACTUATOR_CONTROL_TARGET"],
                             "DEBUG_FLOAT_ARRAY": result.log_counts["SANM"] + result.log_counts["TRUTH"]}
    assert s["vehicle"] == [1, 1] and s["companion"] == [1, 191]
    assert s["duration_s"] == pytest.approx(DURATION_S, abs=1e-6)
    assert s["state_stream"]["n_gaps"] == 0
    assert s["state_stream"]["n"] == result.control_steps
    tr = s["tracking"]
    assert list(tr["per_phase"]) == ["sim"] and tr["controller"] == ["sanm"]
    m = tr["overall"]
    assert m["n_samples"] == result.metrics.n_samples
    assert m["rmse_pos_m"] == pytest.approx(result.rmse_pos_m, rel=1e-5)
    assert m["max_pos_err_m"] == pytest.approx(result.max_pos_err_m, rel=1e-5)
    assert m["rmse_pos_axis_m"] == pytest.approx(list(result.rmse_pos_axis_m), rel=1e-4, abs=1e-7)
    assert m["rmse_att_deg"] == pytest.approx(result.rmse_att_deg, rel=1e-3, abs=1e-3)
    assert m["max_att_deg"] == pytest.approx(result.max_att_deg, rel=1e-3, abs=1e-3)
    assert s["saturation_share"] == pytest.approx(result.saturation_frac, abs=1e-12)
    est = s["estimates"]
    for k in ("m_bar_kg", "J_bar_kg_m2", "phi_x_bar_m_s2"):
        assert est[k] == pytest.approx(result.estimates[k], rel=1e-5, abs=1e-6)
    assert est["truth"]["mass_kg"] == pytest.approx(result.truth["mass_kg"], rel=1e-6)
    assert est["truth"]["inertia_diag_kg_m2"] == pytest.approx(result.truth["inertia_diag_kg_m2"], rel=1e-6)
    sp = s["setpoints"]
    assert sp["n"] == result.control_steps and sp["late"] == 0 and sp["missing"] == 0
    assert sp["rate_hz"] == pytest.approx(s["state_stream"]["rate_hz"], rel=1e-6)


def test_sim_log_plot(sim_run, tmp_path):
    _, log = sim_run
    out = tmp_path / "sim.png"
    fig = plot_flight(log, out)
    assert out.stat().st_size > 50_000
    assert [ax.get_title(loc="left") for ax in fig.axes] == list(PANEL_TITLES)
    top = fig.axes[0]
    east_flown, east_ref = top.lines[0].get_xdata(), top.lines[1].get_xdata()
    assert np.ptp(east_ref) > 0.5                      # the figure-8 is drawn, not a point
    assert np.max(np.abs(np.asarray(east_flown[-50:]) - np.asarray(east_ref[-50:]))) < 0.5
