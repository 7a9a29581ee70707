"""The evaluation's flights: jobs as plain data, the flight function, a text progress bar.

JSBSim's binding holds the GIL, so each flight runs in its own worker process, on a
backend (``sanm_companion.eval.backends``: the local process pool, or Ray). A job is a
small picklable :class:`Job`; :func:`execute`, a module-level function, loads the job's
scenario itself and returns a JSON-ready dict. A job that raises is returned as
``status = "error"`` with the message, so one failure does not lose the other results.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from sanm_companion.app.sim_loop import run_scenario
from sanm_companion.app.simulator import load_scenario, scenario_from_table
from sanm_companion.config.paths import configs_dir
from sanm_companion.config.validate import ConfigError, Table
from sanm_companion.eval.convergence import fit_step_response
from sanm_companion.eval.loop import fly_recorded
from sanm_companion.eval.montecarlo import apply_draws
from sanm_companion.eval.suite import StateNoise
from sanm_companion.eval.variants import parse_variant

__all__ = ["Job", "Progress", "execute", "run_jobs", "build_jobs", "failure", "mc_scenario"]

ENVELOPE_POINTS = 400
"""Points of the |e_x| series kept per convergence run (for the plot)."""


@dataclass(frozen=True)
class Job:
    """One flight.

    Attributes:
        kind: ``"suite"`` (metrics via ``run_scenario``), ``"convergence"`` (recorded, fitted)
            or ``"long"`` (recorded, with state noise, weight norms).
        scenario: scenario file path (``"suite"``, ``"convergence"``), as a string.
        variant: controller variant name.
        seed: the seed the scenario runs with (turbulence; for ``"long"`` also the noise).
        duration_s: flight time override, s, or None.
        step_time_s: step time for ``"convergence"``, s.
        peak_window_s, tail_s: fit window start and tail length (``"convergence"``), s.
        name: the convergence entry's scenario name.
        scenario_data, scenario_file: inline scenario table and its file (``"long"``).
        noise: ``StateNoise`` as a dict (``"long"``).
        delay_s: the flight's ``actuator_delay_s`` (``"delay"``), s.
        sample: the Monte-Carlo sample index (``"mc"``).
        params: the Monte-Carlo draws ``((dotted key, value), ...)`` applied to the scenario
            table (``"mc"``).
        scenario_prefix: dotted key of an inline scenario inside ``scenario_file``.
    """

    kind: str
    variant: str
    scenario: str = ""
    seed: int | None = None
    duration_s: float | None = None
    step_time_s: float | None = None
    scenario_data: dict | None = None
    scenario_file: str = ""
    noise: dict | None = None
    name: str = ""
    peak_window_s: float = math.inf
    tail_s: float = 5.0
    delay_s: float | None = None
    sample: int | None = None
    params: tuple = ()
    scenario_prefix: str = ""

    @property
    def label(self) -> str:
        """Short text for the progress bar."""

        where = self.name or (Path(self.scenario).stem if self.scenario else self.kind)
        delay = "" if self.delay_s is None else f":{self.delay_s * 1e3:g}ms"
        if self.sample is not None:
            delay += f"#{self.sample}"
        return f"{self.kind}:{where}{delay}:{self.variant}" + ("" if self.seed is None else f":{self.seed}")


def build_jobs(suite, *, long: bool = False) -> list[Job]:
    """Every job of ``suite``: the long runs (if asked) and the convergence runs first
    (they are the longest), then scenarios x controllers x seeds."""

    jobs: list[Job] = []
    if long and suite.long is not None:
        L = suite.long
        for v in L.controllers:
            jobs.append(Job("long", v.name, seed=L.seed, duration_s=L.duration_s,
                            scenario_data=L.scenario_data, scenario_file=L.scenario_file,
                            noise=dataclasses.asdict(L.noise)))
    for c in suite.convergence:
        for v in c.controllers:
            jobs.append(Job("convergence", v.name, scenario="" if c.scenario is None else str(c.scenario),
                            duration_s=c.duration_s, step_time_s=c.step_time_s,
                            peak_window_s=c.peak_window_s, tail_s=c.tail_s,
                            scenario_data=c.scenario_data, scenario_file=c.scenario_file,
                            name=c.scenario_name))
    if suite.delay_sweep is not None:
        D = suite.delay_sweep
        base_seed = load_scenario(D.scenario).seed
        for d in D.delays_s:
            for v in D.controllers:
                for s in D.seeds:
                    jobs.append(Job("delay", v.name, scenario=str(D.scenario), seed=suite.seed_for(base_seed, s),
                                    duration_s=suite.duration_s, delay_s=d, name=D.scenario_name))
    for M in getattr(suite, "monte_carlo", ()):
        for i in range(M.samples):
            for v in M.controllers:
                jobs.append(Job("mc", v.name, scenario="" if M.scenario is None else str(M.scenario),
                                seed=M.seeds[i], duration_s=M.duration_s, name=M.name, sample=i,
                                params=M.draws[i], scenario_data=M.scenario_data,
                                scenario_file=M.scenario_file, scenario_prefix=M.scenario_prefix))
    for path in suite.scenarios:
        base_seed = load_scenario(path).seed
        for v in suite.controllers:
            for s in suite.seeds:
                jobs.append(Job("suite", v.name, scenario=str(path), seed=suite.seed_for(base_seed, s),
                                duration_s=suite.duration_s))
    return jobs


def execute(job: Job) -> dict:
    """Fly one job (in whatever process calls it). Never raises: errors come back as
    ``{"status": "error", "error": ...}`` together with the job's identity."""
    head = _head(job)
    try:
        return {**head, "status": "ok", **_execute(job)}
    except Exception as exc:  # noqa: BLE001 - reported, not swallowed
        return {**head, "status": "error", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=8)}


def _head(job: Job) -> dict:
    """The identity of a job's flight, as every result (and every failure record) starts."""
    head: dict[str, Any] = {"kind": job.kind, "controller": job.variant, "seed": job.seed,
            "scenario_file": job.scenario, "name": job.name, "delay_s": job.delay_s}
    if job.kind == "mc":
        head["sample"] = job.sample
        head["params"] = {k: v for k, v in job.params}
    return head


def failure(job: Job, message: str) -> dict:
    """The result recorded for a job that could not be flown (e.g. its worker was lost)."""
    return {**_head(job), "status": "error", "error": message}


def mc_scenario(job: Job):
    """The scenario of a Monte-Carlo job: its base table with the draws applied, through the
    normal scenario loader (a refused draw raises ValueError naming the sample and the draws)."""

    if job.scenario_data is not None:
        base, file, where = copy.deepcopy(job.scenario_data), job.scenario_file, Path(job.scenario_file)
    else:
        t = Table.load(scenario_path(job.scenario))
        base, file, where = t.data, t.file, Path(t.file)
    try:
        scn = scenario_from_table(Table(apply_draws(base, job.params), file, job.scenario_prefix), where)
    except ConfigError as exc:
        drawn = ", ".join(f"{k} = {v!r}" for k, v in job.params)
        raise ValueError(f"sample {job.sample}: drawn {drawn} refused by the scenario loader: {exc}") from None
    assert job.seed is not None  # every "mc" job has one (build_jobs)
    return dataclasses.replace(scn, seed=int(job.seed))


def _execute(job: Job) -> dict:
    variant = parse_variant(job.variant)
    if job.kind in ("suite", "delay", "mc"):
        if job.kind == "mc":
            scn = mc_scenario(job)
        else:
            assert job.seed is not None  # every "suite" and "delay" job has one (build_jobs)
            scn = dataclasses.replace(load_scenario(scenario_path(job.scenario)), seed=int(job.seed))
        if job.kind == "delay":
            assert job.delay_s is not None  # every "delay" job has one (build_jobs)
            scn = dataclasses.replace(scn, actuator_delay_s=float(job.delay_s))
        cfg = variant.configure(scn.controller_config, scn.actuator_delay_s)
        # the monitor observes: the numbers stay each controller's own, its events are counted
        r = run_scenario(scn, variant.law, controller_config=cfg, duration_s=job.duration_s, monitor="observe")
        d = r.as_dict()
        d.pop("controller", None)
        d["law"] = variant.law
        d["prediction_delay_s"] = cfg.prediction_delay_s
        return d
    if job.kind == "convergence":
        scn = _job_scenario(job, "convergence.scenario")
        rec = fly_recorded(scn, variant.law, variant.configure(scn.controller_config),
                           duration_s=job.duration_s)
        out = {"scenario": scn.name, "law": variant.law, "step_time_s": job.step_time_s,
               "sim_time_s": rec.sim_time_s, "diverged": rec.diverged,
               "diverged_reason": rec.diverged_reason,
               "rmse_pos_m": _num(rec.metrics.rmse_pos_m), "max_pos_err_m": _num(rec.metrics.max_pos_err_m)}
        ccfg = variant.configure(scn.controller_config)
        nets = any(ccfg.sanm.slices.net_x) or any(ccfg.sanm.slices.net_R)
        out["neurons"] = ccfg.sanm.network_x.neurons if variant.law == "sanm" and nets else None
        if rec.diverged:
            out["fit"] = None
            return out
        assert job.step_time_s is not None  # every "convergence" job has one (build_jobs)
        fit = fit_step_response(rec.t_s, rec.e_x_m, float(job.step_time_s), job.peak_window_s)
        out["fit"] = {k: _num(v) for k, v in fit.as_dict().items()}
        norm = np.linalg.norm(rec.e_x_m, axis=1)
        out["tail_s"] = job.tail_s
        out["tail_max_m"] = float(norm[rec.t_s >= rec.t_s[-1] - job.tail_s].max())
        every = max(1, int(math.ceil(norm.size / ENVELOPE_POINTS)))
        out["series"] = {"t_s": rec.t_s[::every].round(4).tolist(),
                         "e_norm_m": norm[::every].round(6).tolist()}
        return out
    if job.kind == "long":
        assert job.seed is not None and job.noise is not None  # every "long" job has both (build_jobs)
        scn = dataclasses.replace(_job_scenario(job, "long.scenario"), seed=int(job.seed))
        noise = StateNoise(**job.noise)
        rec = fly_recorded(scn, variant.law, variant.configure(scn.controller_config),
                           duration_s=job.duration_s, noise=noise, noise_seed=int(job.seed))
        m = rec.metrics
        return {"scenario": scn.name, "law": variant.law, "sim_time_s": rec.sim_time_s,
                "diverged": rec.diverged, "diverged_reason": rec.diverged_reason,
                "noise": dataclasses.asdict(noise),
                "rmse_pos_m": _num(m.rmse_pos_m), "max_pos_err_m": _num(m.max_pos_err_m),
                "rmse_att_deg": _num(m.rmse_att_deg), "max_att_deg": _num(m.max_att_deg),
                "max_norm_W_x": rec.max_norm_W_x, "max_norm_W_R": rec.max_norm_W_R,
                "max_row_norm_W_x": rec.max_row_norm_W_x, "max_row_norm_W_R": rec.max_row_norm_W_R,
                "r_w_x": scn.controller_config.sanm.r_w_x, "r_w_R": scn.controller_config.sanm.r_w_R,
                "truth_mass_kg": float(scn.vehicle.mass_kg),
                "truth_inertia_diag_kg_m2": [float(v) for v in scn.vehicle.inertia_diag_kg_m2],
                "max_abs_estimates": rec.max_abs_estimates, "min_estimates": rec.min_estimates,
                "final_estimates": rec.final_estimates, "estimate_bound_share": rec.estimate_bound_share}
    raise ValueError(f"unknown job kind {job.kind!r}")


def scenario_path(path: str) -> str:
    """A job's scenario file on this machine: the path itself, or, where it does not exist and
    named a built-in scenario on the driver (``.../configs/scenarios/NAME.toml``), this
    installation's built-in of that name (the nodes of a cluster may install the package in
    different folders)."""

    p = Path(path)
    if not p.exists() and p.parent.name == "scenarios" and p.parent.parent.name == "configs":
        mine = configs_dir() / "scenarios" / p.name
        if mine.exists():
            return str(mine)
    return path


def _job_scenario(job: Job, prefix: str):
    """The job's scenario: a file, or an inline table of the suite file."""

    if job.scenario_data is not None:
        return scenario_from_table(Table(job.scenario_data, job.scenario_file, prefix), Path(job.scenario_file))
    return load_scenario(scenario_path(job.scenario))


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


class Progress:
    """A text progress bar: ``[#####.....] 12/40  30%  0:21 elapsed  ETA 0:49  last-label``.

    On a terminal the line is redrawn in place; otherwise (CI logs) a line is printed
    at each 10 % and at the end.

    Args:
        total: number of items.
        stream: where to write (default ``sys.stderr``); None writes nothing.
        width: bar characters.
        clock: a monotonic clock, s.
    """

    def __init__(self, total: int, stream: TextIO | None = sys.stderr, width: int = 30,
                 clock: Callable[[], float] = time.monotonic):
        self.total = max(int(total), 0)
        self.stream = stream
        self.width = width
        self.clock = clock
        self.done = 0
        self.failed = 0
        self.t0 = clock()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self._last_decile = -1

    @staticmethod
    def _hms(s: float) -> str:
        s = int(round(s))
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"

    def line(self, label: str = "") -> str:
        """The current bar as text."""
        frac = self.done / self.total if self.total else 1.0
        n = int(round(frac * self.width))
        el = self.clock() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else math.nan
        eta_s = self._hms(eta) if math.isfinite(eta) else "?"
        fail = f"  {self.failed} failed" if self.failed else ""
        return (f"[{'#' * n}{'.' * (self.width - n)}] {self.done}/{self.total} {100 * frac:3.0f}%  "
                f"{self._hms(el)} elapsed  ETA {eta_s}{fail}  {label}")

    def advance(self, label: str = "", failed: bool = False) -> None:
        """Count one finished item and redraw."""
        self.done += 1
        self.failed += int(failed)
        if self.stream is None:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + self.line(label)[:200])
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
            return
        decile = int(10 * self.done / self.total) if self.total else 10
        if decile != self._last_decile or self.done >= self.total:
            self._last_decile = decile
            self.stream.write(self.line(label) + "\n")
            self.stream.flush()


def run_jobs(jobs: list[Job], n_jobs: int = 1, progress: Progress | None = None, backend=None) -> list[dict]:
    """Fly ``jobs`` on ``backend`` (default: :class:`~sanm_companion.eval.backends.LocalBackend`
    with ``n_jobs`` worker processes; in this process if ``n_jobs == 1``).

    The backend must be started (``with backend:``); a default one is started and stopped
    here. Results are counted on ``progress`` as they come back, in any order.

    Returns:
        one result dict per job, in the order of ``jobs`` (whatever order they finished in).
    """
    from sanm_companion.eval.backends import LocalBackend

    results: list[dict | None] = [None] * len(jobs)
    own = backend is None
    if own:
        backend = LocalBackend(n_jobs)
        backend.start()
    try:
        for i, r in backend.run(execute, jobs):
            if results[i] is not None:
                raise RuntimeError(f"backend {backend.name} returned job {i} twice")
            results[i] = r
            if progress is not None:
                progress.advance(jobs[i].label, failed=r.get("status") != "ok")
    finally:
        if own:
            backend.stop()
    missing = [i for i, r in enumerate(results) if r is None]
    if missing:
        raise RuntimeError(f"backend {backend.name} returned no result for {len(missing)} job(s)")
    return [r for r in results if r is not None]   # all of them: none is missing
