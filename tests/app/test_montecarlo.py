"""Monte-Carlo suites (sanm_companion/eval/montecarlo.py) and the local backend: dotted
paths, seeded draws, the statistics against independent computations, every refusal with
file and key, draws that reach the flown vehicle, and a killed pool worker's flights
flown again with the same numbers."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sanm_companion.config.validate import ConfigError
from sanm_companion.eval import cli as eval_cli
from sanm_companion.eval.montecarlo import (
    Distribution,
    Parameter,
    apply_draws,
    draw_all,
    draw_sample,
    format_path,
    get_path,
    parse_path,
    percentile,
    sample_seed,
    wilson_interval,
)
from sanm_companion.eval.runner import Job, build_jobs, execute, run_jobs
from sanm_companion.eval.suite import load_suite


# ------------------------------------------------------------------------------ paths
def test_paths_parse_and_format_round_trip():
    assert parse_path("disturbances.wind.mean_ned_m_s[0]") == ("disturbances", "wind", "mean_ned_m_s", 0)
    assert parse_path("deviations.mass_scale") == ("deviations", "mass_scale")
    assert parse_path("a[1][2]") == ("a", 1, 2)
    for p in ("disturbances.wind.mean_ned_m_s[0]", "deviations.mass_scale", "a[1][2]", "x"):
        assert format_path(parse_path(p)) == p
    for bad in ("", "a..b", "a[x]", "a[-1]", ".a", "a.", "a[0]b", "1a"):
        with pytest.raises(ValueError):
            parse_path(bad)


def test_get_and_apply_paths():
    t = {"deviations": {"mass_scale": 1.3}, "disturbances": {"force": {"value_ned_N": [3.0, 0.0, 2.0]}},
         "name": "x"}
    assert get_path(t, parse_path("deviations.mass_scale")) == (True, 1.3)
    assert get_path(t, parse_path("disturbances.force.value_ned_N[2]")) == (True, 2.0)
    assert get_path(t, parse_path("deviations.c_T_scale")) == (False, None)        # creatable
    assert get_path(t, parse_path("sensors.imu_rate_hz")) == (False, None)         # table created too
    for bad in ("disturbances.force.value_ned_N[3]", "disturbances.wind.mean_ned_m_s[0]",
                "deviations.mass_scale.x", "name[0]"):
        with pytest.raises(KeyError):
            get_path(t, parse_path(bad))
    out = apply_draws(t, (("deviations.c_T_scale", 0.9), ("disturbances.force.value_ned_N[0]", 5.0),
                          ("sensors.imu_rate_hz", 250.0)))
    assert out["deviations"] == {"mass_scale": 1.3, "c_T_scale": 0.9}
    assert out["disturbances"]["force"]["value_ned_N"] == [5.0, 0.0, 2.0]
    assert out["sensors"] == {"imu_rate_hz": 250.0}
    assert t["disturbances"]["force"]["value_ned_N"] == [3.0, 0.0, 2.0] and "sensors" not in t  # copied


# ------------------------------------------------------------------------------ draws
def _params():
    return (Parameter("a", Distribution("uniform", low=0.8, high=1.3), 1.0),
            Parameter("b[0]", Distribution("normal", mean=3.0, std=1.0, low=0.0, high=6.0), 3.0),
            Parameter("c", Distribution("log-uniform", low=0.1, high=10.0), None),
            Parameter("d", Distribution("choice", values=(0, 1, 2), weights=(0.5, 0.25, 0.25)), None))


def test_draws_are_seeded_per_sample_and_key_and_leave_global_state_alone():
    state = np.random.get_state()[1].copy()
    p = _params()
    a = draw_all(7, 50, p)
    assert a == draw_all(7, 50, p)                       # same seed, same draws
    assert a != draw_all(8, 50, p)
    assert a[3] == draw_sample(7, 3, p)                  # a sample alone gives the same draws
    # adding or reordering parameters leaves the others' draws unchanged
    extra = (Parameter("z", Distribution("uniform", low=0.0, high=1.0), None),) + p[::-1]
    b = draw_all(7, 50, extra)
    for sa, sb in zip(a, b, strict=True):
        assert dict(sa) == {k: v for k, v in sb if k != "z"}
    # the draw is the documented Generator's
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(3, __import__("zlib").crc32(b"a"))))
    assert a[3][0] == ("a", float(rng.uniform(0.8, 1.3)))
    ref = int(np.random.SeedSequence(7, spawn_key=(3,)).generate_state(1, np.uint32)[0]) & 0x7FFFFFFF
    assert sample_seed(7, 3) == ref
    assert len({sample_seed(7, i) for i in range(50)}) == 50
    assert np.array_equal(np.random.get_state()[1], state)


def test_distributions_respect_their_support_and_moments():
    p = _params()
    d = draw_all(1, 4000, p)
    a = np.array([s[0][1] for s in d])
    b = np.array([s[1][1] for s in d])
    c = np.array([s[2][1] for s in d])
    ch = [s[3][1] for s in d]
    assert a.min() >= 0.8 and a.max() <= 1.3 and abs(a.mean() - 1.05) < 0.01
    assert b.min() >= 0.0 and b.max() <= 6.0 and abs(b.mean() - 3.0) < 0.05 and abs(b.std() - 0.97) < 0.05
    # log-uniform: log10 uniform on [-1, 1]
    assert c.min() >= 0.1 and c.max() <= 10.0 and abs(np.log10(c).mean()) < 0.03
    assert all(type(x) is int for x in ch)                       # ints stay ints
    assert abs(ch.count(0) / len(ch) - 0.5) < 0.03 and abs(ch.count(2) / len(ch) - 0.25) < 0.03


# ------------------------------------------------------------------------------ statistics
def test_percentile_matches_numpy_and_ranks_diverged_flights_last():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 100):
        x = rng.lognormal(size=n)
        for q in (0, 50, 90, 99, 100):
            assert percentile(x, q) == pytest.approx(float(np.percentile(x, q)), rel=1e-12)
    x = [0.1, 0.2, 0.3, math.inf]
    assert percentile(x, 50) == pytest.approx(0.25)
    assert percentile(x, 99) == math.inf and percentile(x, 100) == math.inf
    assert percentile(x, 100 * 2 / 3) == pytest.approx(0.3)      # exactly at the last finite value
    assert math.isnan(percentile([], 50))


def test_wilson_interval_against_published_values():
    # Newcombe (1998), Table I: 0/10 -> 0, 0.2775; 1/10 -> 0.0179, 0.4042; 81/263 -> 0.2553, 0.3662
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(1, 10) == pytest.approx((0.0179, 0.4042), abs=1e-4)
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.2775, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


# ------------------------------------------------------------------------------ refusals
MC_HEAD = """
name = "t"
controllers = ["geometric"]
[monte_carlo]
scenario = "step_force"
samples = 4
seed = 1
duration_s = 5.0
"""


def _param(key, body):
    return f'\n[[monte_carlo.parameters]]\nkey = "{key}"\n{body}\n'


@pytest.mark.parametrize("extra,key,words", [
    (_param("disturbances.wind.mean_ned_m_s[0]", 'dist = "uniform"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].key", "does not exist in scenario 'step_force'"),
    (_param("disturbances.force.value_ned_N[3]", 'dist = "uniform"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].key", "has 3 elements"),
    (_param("disturbances.force.value_ned_N", 'dist = "uniform"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].key", "draw one element"),
    (_param("trajectory.type", 'dist = "uniform"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].key", "is not numeric"),
    (_param("disturbances.force", 'dist = "uniform"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].key", "is a table"),
    (_param("seed", 'dist = "choice"\nvalues = [1, 2]'), "monte_carlo.parameters[0].key", "cannot be drawn"),
    (_param("deviations.mass_scale", 'dist = "uniform"\nlow = 1.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].high", "must be > low"),
    (_param("deviations.mass_scale", 'dist = "normal"\nmean = 1.0\nstd = 0.0'),
     "monte_carlo.parameters[0].std", "must be > 0"),
    (_param("deviations.mass_scale", 'dist = "normal"\nmean = 1.0\nstd = 0.01\nlow = 2.0'),
     "monte_carlo.parameters[0].low", "keeps"),
    (_param("deviations.mass_scale", 'dist = "log-uniform"\nlow = 0.0\nhigh = 2.0'),
     "monte_carlo.parameters[0].low", "must be > 0"),
    (_param("deviations.mass_scale", 'dist = "choice"\nvalues = []'), "monte_carlo.parameters[0].values",
     "non-empty"),
    (_param("deviations.mass_scale", 'dist = "choice"\nvalues = [1.0, "x"]'),
     "monte_carlo.parameters[0].values[1]", "finite number"),
    (_param("deviations.mass_scale", 'dist = "choice"\nvalues = [1.0, 2.0]\nweights = [0.0, 0.0]'),
     "monte_carlo.parameters[0].weights", "not all be zero"),
    (_param("deviations.mass_scale", 'dist = "beta"\nlow = 0.0\nhigh = 1.0'),
     "monte_carlo.parameters[0].dist", "is not one of"),
    (_param("deviations.mass_scale", 'dist = "uniform"\nlow = 0.9\nhigh = 1.1\nmean = 1.0'),
     "monte_carlo.parameters[0].mean", "unknown key"),
    # the scenario loader's own verdicts, before anything flies
    (_param("deviations.mass_scale", 'dist = "uniform"\nlow = 0.05\nhigh = 1.1'),
     "monte_carlo.parameters[0].key", "deviations.mass_scale: must be >= 0.1"),
    (_param("deviations.mass_scal", 'dist = "uniform"\nlow = 0.9\nhigh = 1.1'),
     "monte_carlo.parameters[0].key", "deviations.mass_scal: unknown key"),
    (_param("disturbances.force.value_ned_N[0]", 'dist = "normal"\nmean = 0.0\nstd = 1e5'),
     "monte_carlo.parameters[0].key", "refused by the scenario loader"),
    (_param("deviations.mass_scale", 'dist = "uniform"\nlow = 0.9\nhigh = 1.1')
     + _param("deviations.mass_scale", 'dist = "uniform"\nlow = 0.9\nhigh = 1.1'),
     "monte_carlo.parameters[1].key", "drawn twice"),
    ("", "monte_carlo.parameters", "required key is missing"),
])
def test_bad_monte_carlo_refused_naming_file_and_key(tmp_path, extra, key, words):
    p = tmp_path / "bad.toml"
    p.write_text(MC_HEAD + extra)
    with pytest.raises(ConfigError) as e:
        load_suite(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert words in msg, msg


def test_bad_monte_carlo_on_the_command_line_exits_2_and_flies_nothing(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(MC_HEAD + _param("deviations.mass_scale", 'dist = "uniform"\nlow = 0.05\nhigh = 1.1'))
    out = tmp_path / "out"
    args = _args(suite=str(p), out=str(out))
    assert eval_cli.run(args) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "monte_carlo.parameters[0].key" in err and "Traceback" not in err
    assert not out.exists()


def test_drawn_value_refused_in_the_worker_is_that_flight_error():
    # a cross-key check the loader applies only to the whole table: settle_s < duration_s
    job = Job("mc", "geometric", scenario=str(Path(load_suite("mc_quick").monte_carlo[0].scenario)),
              seed=1, duration_s=5.0, name="x", sample=3, params=(("settle_s", 99.0),))
    r = execute(job)
    assert r["status"] == "error" and r["sample"] == 3 and r["params"] == {"settle_s": 99.0}
    assert "sample 3: drawn settle_s = 99.0 refused by the scenario loader" in r["error"]
    assert "settle_s: must be shorter than duration_s" in r["error"]


# ------------------------------------------------------------------------------ flights
def _args(**kw):
    import argparse

    d = dict(suite="mc_quick", jobs=1, out="x", long=False, no_progress=True, backend="local",
             address=None, retries=3)
    d.update(kw)
    return argparse.Namespace(**d)


def test_mc_quick_flies_the_draws_and_summarizes_them(mc_quick_local):
    doc, out = mc_quick_local
    suite = load_suite("mc_quick")
    M = suite.monte_carlo[0]
    runs = doc["runs"]
    assert len(runs) == M.samples * len(M.controllers) == 16
    assert all(r["status"] == "ok" and r["kind"] == "mc" for r in runs)
    for r in runs:
        i = r["sample"]
        assert r["params"] == dict(M.draws[i]) and r["seed"] == M.seeds[i]
        # the draw reached the flown vehicle and disturbance (independent: the simulator's truth,
        # read back from JSBSim, whose mass goes through slugs: 1e-7)
        p = r["params"]
        assert r["truth"]["mass_kg"] == pytest.approx(1.5 * p["deviations.mass_scale"], rel=1e-7)
        assert r["truth"]["phi_x_m_s2"][0] == pytest.approx(p["disturbances.force.value_ned_N[0]"]
                                                            / r["truth"]["mass_kg"], rel=1e-9)
        assert r["sim_time_s"] == pytest.approx(6.0, abs=0.01)
    mc = doc["summary"]["monte_carlo"]["step_force"]
    for v in ("geometric", "sanm"):
        rm = [r["rmse_pos_m"] for r in runs if r["controller"] == v]
        c = mc["controllers"][v]
        assert c["flights"] == 8 and c["errors"] == 0
        for q in (50, 90, 99):
            assert c["rmse_pos_m"][f"p{q}"] == pytest.approx(float(np.percentile(rm, q)), rel=1e-12)
        assert c["rmse_pos_m"]["max"] == max(rm)
        k = sum(1 for r in runs if r["controller"] == v and (r["diverged"] or r["max_att_deg"] > 90))
        assert c["divergence"]["events"] == k and c["divergence"]["ci95"] == pytest.approx(list(wilson_interval(k, 8)))
        assert c["monitor_fallback"]["flights"] == 8
    # SANM rejects the step better than geometric in every sample (paired samples)
    by = {(r["sample"], r["controller"]): r["rmse_pos_m"] for r in runs}
    assert all(by[(i, "sanm")] < by[(i, "geometric")] for i in range(8))
    assert (out / "mc_step_force.png").stat().st_size > 10_000
    md = (out / "results.md").read_text()
    assert "## Monte-Carlo: step_force" in md and "| sanm | 8 |" in md and "Wilson" in md
    assert doc["meta"]["backend"] == "local" and doc["meta"]["resubmitted"] == 0


def _pool_children() -> list[int]:
    """PIDs of this process's multiprocessing (spawn) workers, read from /proc."""
    from sanm_companion.eval.ray_head import descendants

    out = []
    for pid in descendants(os.getpid()):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                cmd = fh.read()
        except OSError:
            continue
        if b"multiprocessing" in cmd and b"spawn_main" in cmd:
            out.append(pid)
    return out


def test_local_pool_worker_killed_mid_suite_its_flights_are_flown_again(mc_quick_local):
    """A pool worker is killed (SIGKILL, by PID) after the first result: the pool is rebuilt,
    the unfinished flights are flown again, and every number equals the undisturbed run."""
    from sanm_companion.eval.backends import LocalBackend

    doc, _ = mc_quick_local
    jobs = build_jobs(load_suite("mc_quick"))
    first = threading.Event()
    killed: list[int] = []

    class Counting:
        def advance(self, label, failed=False):
            first.set()

    backend = LocalBackend(2)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("r", run_jobs(jobs, progress=Counting(), backend=backend)),
                          daemon=True)
    th.start()
    assert first.wait(120), "no flight finished"
    deadline = time.monotonic() + 30
    while not killed and time.monotonic() < deadline and th.is_alive():
        kids = _pool_children()
        if kids:
            os.kill(kids[0], signal.SIGKILL)
            killed.append(kids[0])
        time.sleep(0.01)
    th.join(300)
    assert not th.is_alive()
    assert killed, "no pool worker to kill"
    r = out["r"]
    assert backend.resubmitted >= 1
    assert [x["status"] for x in r] == ["ok"] * len(jobs)
    assert _strip(r) == _strip(doc["runs"])


def _strip(runs):
    """Runs without their wall-clock fields (everything else is flown, and must be equal)."""
    return [{k: v for k, v in json.loads(json.dumps(r, default=float)).items()
             if k not in ("wall_time_s", "realtime_factor")} for r in runs]


def test_jobs_travel_to_a_node_with_another_install_folder():
    """A built-in scenario named by the driver's path is found in the worker's own install;
    a Monte-Carlo job carries its base table, so the worker needs no file at all."""
    from sanm_companion.config.paths import configs_dir
    from sanm_companion.eval.runner import scenario_path

    elsewhere = "/nonexistent/site-packages/sanm_companion/configs/scenarios/step_force.toml"
    assert scenario_path(elsewhere) == str(configs_dir() / "scenarios" / "step_force.toml")
    assert scenario_path("/nonexistent/x/step_force.toml") == "/nonexistent/x/step_force.toml"
    job = build_jobs(load_suite("mc_quick"))[0]
    assert job.scenario_data is not None
    import dataclasses

    moved = dataclasses.replace(job, scenario="/nonexistent/configs/scenarios/step_force.toml",
                                scenario_file="/nonexistent/configs/scenarios/step_force.toml")
    a, b = execute(job), execute(moved)
    assert a["status"] == b["status"] == "ok" and a["rmse_pos_m"] == b["rmse_pos_m"]
    r = execute(Job("suite", "geometric", scenario=elsewhere, seed=5, duration_s=3.0))
    assert r["status"] == "ok", r.get("error")


def test_bad_backend_options_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    assert eval_cli.run(_args(out=str(out), retries=-1)) == 2
    assert "--retries must be in 0..100" in capsys.readouterr().err
    assert eval_cli.run(_args(out=str(out), address="127.0.0.1:1")) == 2
    assert "--address is for --backend ray" in capsys.readouterr().err
    assert not out.exists()
