"""The Ray backend of ``sanm-companion eval``: one private Ray head on 127.0.0.1 for the
module (free ports, its own temp folder, stopped by PID at the end even when a test
fails), the quick Monte-Carlo suite flown on it through the command line equal to the
local backend flight for flight, and a Ray worker killed mid-suite (by PID) with every
flight still reported, with the same numbers. Skipped when Ray is not installed
(``pip install -e '.[test,ray]'``)."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed (pip install 'sanm-companion[ray]'); the Ray backend tests need it",
                allow_module_level=True)

from sanm_companion.eval.ray_head import LOOPBACK_ENV, _identity  # noqa: E402
from sanm_companion.eval.runner import build_jobs, run_jobs  # noqa: E402
from sanm_companion.eval.suite import load_suite  # noqa: E402

pytestmark = pytest.mark.integration


def _args(**kw):
    import argparse

    d = dict(suite="mc_quick", jobs=2, out="x", long=False, no_progress=True, backend="local",
             address=None, retries=3)
    d.update(kw)
    return argparse.Namespace(**d)


def _strip(runs):
    """Runs without their wall-clock fields (everything else is flown and must be equal)."""
    return [{k: v for k, v in json.loads(json.dumps(r)).items() if k not in ("wall_time_s", "realtime_factor")}
            for r in runs]


@pytest.fixture(scope="module")
def local_doc(mc_quick_local):
    """mc_quick on the local backend (2 worker processes; conftest.py): the reference."""
    return mc_quick_local[0]


@pytest.fixture(scope="module")
def cluster():
    """A RayBackend on its private head (127.0.0.1, 2 CPUs), connected from this process."""
    from sanm_companion.eval.backends import RayBackend

    saved = {k: os.environ.get(k) for k in LOOPBACK_ENV}
    backend = RayBackend(None, local_cpus=2)
    seen: set = set()
    try:
        backend.start()
        assert backend.head is not None and backend.address.startswith("127.0.0.1:")
        seen |= {i for i in map(_identity, backend.head.processes()) if i is not None}
        yield backend
    finally:
        head = backend.head
        if head is not None and head.proc is not None:
            seen |= {i for i in map(_identity, head.processes()) if i is not None}
        backend.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    left = [pid for pid, t0 in seen if _identity(pid) == (pid, t0)]
    assert not left, f"Ray processes left running: {left}"


def test_ray_head_listens_on_loopback_only(cluster):
    out = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        pytest.skip("ss is not available")
    pids = {f"pid={p}," for p in cluster.head.processes()}
    mine = [line for line in out.stdout.splitlines() if any(p in line for p in pids)]
    if "users:" not in out.stdout:
        pytest.skip("ss shows no process names here (needs root)")
    assert mine, "the head listens on nothing?"
    for line in mine:
        local = line.split()[3]
        assert local.startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:")), line
    assert [n["ip"] for n in cluster.nodes] == ["127.0.0.1"]


def test_mc_quick_on_ray_equals_local_flight_for_flight(cluster, local_doc, tmp_path):
    """The command line, as a user runs it, against the running head."""
    out = tmp_path / "ray"
    env = {**os.environ, **LOOPBACK_ENV, "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-m", "sanm_companion.cli", "eval", "--suite", "mc_quick",
                        "--backend", "ray", "--address", cluster.address, "--out", str(out)],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "16 flights on Ray at " + cluster.address in r.stderr
    assert "16/16 100%" in r.stderr                     # the same progress bar
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["backend"] == "ray" and doc["meta"]["address"] == cluster.address
    assert len(doc["runs"]) == len(local_doc["runs"]) == 16
    assert _strip(doc["runs"]) == _strip(local_doc["runs"])       # same seeds, same numbers
    assert doc["summary"] == local_doc["summary"]
    assert doc["suite"] == local_doc["suite"]
    assert (out / "mc_step_force.png").exists()


def _kill_a_busy_worker(cluster, jobs, **settings):
    """Run ``jobs`` on ``cluster`` in a thread; after the first result, SIGKILL one Ray
    worker process that is running a flight (by PID). Returns (results, killed PID)."""
    for k, v in settings.items():
        setattr(cluster, k, v)
    cluster.resubmitted = 0
    first = threading.Event()

    class Counting:
        def advance(self, label, failed=False):
            first.set()

    out: dict = {}

    def fly():
        try:
            out["r"] = run_jobs(jobs, progress=Counting(), backend=cluster)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["exc"] = exc

    th = threading.Thread(target=fly, daemon=True)
    th.start()
    assert first.wait(300), "no flight finished"
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and time.monotonic() < deadline and th.is_alive():
        busy = cluster.head.worker_pids(busy_with="execute")
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            killed = busy[0]
        else:
            time.sleep(0.005)
    th.join(600)
    assert not th.is_alive(), "the suite did not finish"
    if "exc" in out:
        raise out["exc"]
    return out["r"], killed


@pytest.mark.parametrize("mode", ["ray-retries", "resubmission"])
def test_worker_killed_mid_suite_every_flight_reported(cluster, local_doc, mode):
    """Ray retries the lost task itself (``max_retries``); with that off, the backend sees the
    WorkerCrashedError and resubmits. Either way no flight is lost and the numbers are the
    undisturbed run's (flights are deterministic)."""
    jobs = build_jobs(load_suite("mc_quick"))[:10]       # 10 of the 16 flights keep the test short
    settings = dict(task_retries=3, retries=0) if mode == "ray-retries" else dict(task_retries=0, retries=2)
    try:
        results, killed = _kill_a_busy_worker(cluster, jobs, **settings)
    finally:
        cluster.task_retries, cluster.retries = 3, 3
    assert killed is not None, "no busy Ray worker to kill"
    assert _identity(killed) is None                    # it is gone
    assert len(results) == len(jobs) and [r["status"] for r in results] == ["ok"] * len(jobs)
    assert _strip(results) == _strip(local_doc["runs"][:10])
    if mode == "resubmission":
        assert cluster.resubmitted >= 1                 # the backend saw the loss and flew it again
    else:
        assert cluster.resubmitted == 0                 # Ray's own retry did it
