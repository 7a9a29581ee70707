"""The log tools on the fly daemon's own tlog from a loopback flight (``sanm-companion sitl``:
sim-bridge in lockstep + the daemon, two processes, free ports on 127.0.0.1).

The daemon's summary JSON is computed in memory (float64) while flying; the log
summary recomputes the same phase metrics from the float32 SANM array in the file."""

from __future__ import annotations

import pytest

from sanm_companion.logs.plot import PANEL_TITLES, plot_flight
from sanm_companion.logs.reader import read_tlog
from sanm_companion.logs.summary import summarize

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def loopback(tmp_path_factory):
    from sanm_companion.app.sitl import launch

    out = tmp_path_factory.mktemp("sitl")
    res = launch("figure8_wind", out, timeout_s=120.0, echo=lambda *a, **k: None)
    if res["daemon_code"] != 0 or res["summary"] is None:
        pytest.fail(f"loopback flight failed: {res}")
    return res, read_tlog(res["tlog"])


def test_daemon_log_summary_agrees_with_the_daemon(loopback):
    res, log = loopback
    daemon = res["summary"]
    s = summarize(log)
    assert not s["read"]["damaged"]
    assert s["vehicle"] == [1, 1] and s["companion"] == [1, 191]
    assert s["state_stream"]["n"] == daemon["states"]["accepted"]
    assert s["state_stream"]["n_gaps"] == 0
    assert s["tracking"]["n_steps"] == daemon["counts"]["steps"]
    modes = [m["mode"] for m in s["modes"]]
    assert "OFFBOARD" in modes
    assert s["modes"][-1]["armed"] is False                      # landed and disarmed
    # phases whose window the daemon does not trim: every sample of the phase
    compared = 0
    for name, m in daemon["phases"].items():
        mine = s["tracking"]["per_phase"].get(name)
        if mine is None or mine["n_samples"] != m["n_samples"]:
            continue
        compared += 1
        assert mine["rmse_pos_m"] == pytest.approx(m["rmse_pos_m"], rel=1e-4), name
        assert mine["max_pos_err_m"] == pytest.approx(m["max_pos_err_m"], rel=1e-4), name
        assert mine["rmse_att_deg"] == pytest.approx(m["rmse_att_deg"], rel=1e-3, abs=1e-3), name
        assert mine["saturation_frac"] == pytest.approx(m["saturation_frac"], abs=1e-12), name
    assert compared >= 2
    for k in ("m_bar_kg", "J_bar_kg_m2", "phi_x_bar_m_s2"):
        assert s["estimates"][k] == pytest.approx(daemon["estimates"][k], rel=1e-5, abs=1e-6)
    sp = s["setpoints"]
    # every state answered but the ones the daemon superseded (it drained two and answered the
    # newer: 0 on an idle machine, 1 in a loaded CI run), as the daemon counted them
    assert sp["missing"] == daemon["counts"]["superseded"]
    assert sp["rate_vehicle_clock_hz"] == pytest.approx(s["state_stream"]["rate_hz"], rel=0.01)


def test_daemon_log_plot(loopback, tmp_path):
    _, log = loopback
    fig = plot_flight(log, tmp_path / "sitl.png")
    assert (tmp_path / "sitl.png").stat().st_size > 50_000
    assert [ax.get_title(loc="left") for ax in fig.axes] == list(PANEL_TITLES)
