"""``sanm-companion eval``: fly a suite of scenarios x controller variants x seeds.

    sanm-companion eval                               # the default suite, 2 workers
    sanm-companion eval --suite quick --out /tmp/ev   # the CI suite
    sanm-companion eval --suite my_suite.toml --jobs 4
    sanm-companion eval --long                        # also the 600 s noisy hover
    sanm-companion eval --suite mc_quick --backend ray --address HEAD:6379   # on a Ray cluster

Writes ``results.json``, ``results.md``, ``rmse.png`` (and ``convergence.png``) into
``--out``. Exit codes: 0 every run flew (also when a target is not met, or a run
diverged: the report says so), 1 a run failed with an error, 2 the suite or an option
was refused, or the backend could not start (nothing is flown).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``sanm-companion eval``."""
    parser.add_argument("--suite", default="default", metavar="PATH|NAME",
                        help="suite file, or a built-in name: default, quick (default: default)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), metavar="N",
                        help="worker processes, one flight each (default: min(2, CPUs)); with --backend "
                             "ray and no --address: the private cluster's CPUs")
    parser.add_argument("--out", default="eval_results", metavar="DIR",
                        help="output folder (created; default: ./eval_results)")
    parser.add_argument("--long", action="store_true",
                        help="also fly the suite's [long] run (600 s hover in turbulence with state noise)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="where the flights run: local worker processes (default), or Ray tasks "
                             "(pip install 'sanm-companion[ray]')")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="with --backend ray: the cluster's head, HOST:PORT or 'auto' (default: "
                             "RAY_ADDRESS, else a private cluster on 127.0.0.1 with --jobs CPUs)")
    parser.add_argument("--retries", type=int, default=3, metavar="N",
                        help="a flight whose worker was lost is flown again up to N times (default: 3)")


def run(args: argparse.Namespace) -> int:
    """Load the suite, fly it, write the reports. Returns the exit code."""
    from sanm_companion.config.validate import ConfigError
    from sanm_companion.eval.backends import BackendError, RayBackend, make_backend
    from sanm_companion.eval.report import write_all
    from sanm_companion.eval.runner import Progress, build_jobs, run_jobs
    from sanm_companion.eval.suite import load_suite

    prog = "sanm-companion eval"
    if not 1 <= args.jobs <= 256:
        print(f"{prog}: error: --jobs must be in 1..256, got {args.jobs}", file=sys.stderr)
        return 2
    backend_name = getattr(args, "backend", "local")
    address = getattr(args, "address", None)
    retries = getattr(args, "retries", 3)
    if address is not None and backend_name != "ray":
        print(f"{prog}: error: --address is for --backend ray", file=sys.stderr)
        return 2
    if not 0 <= retries <= 100:
        print(f"{prog}: error: --retries must be in 0..100, got {retries}", file=sys.stderr)
        return 2
    try:
        suite = load_suite(args.suite)
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    if args.long and suite.long is None:
        print(f"{prog}: error: --long given but suite {suite.path} has no [long] table", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"{prog}: error: --out {out} exists and is not a folder", file=sys.stderr)
        return 2
    jobs = build_jobs(suite, long=args.long)
    backend = make_backend(backend_name, jobs=args.jobs, address=address, retries=retries)
    try:
        backend.start()
    except BackendError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        if backend_name == "ray":
            assert isinstance(backend, RayBackend)  # what make_backend("ray") makes
            where = (f"Ray at {backend.address}" + (" (private, 127.0.0.1)" if backend.head is not None else "")
                     + f", {backend.cpus} CPU(s) on {len(backend.nodes) or '?'} node(s)")
        else:
            where = f"{args.jobs} worker(s)"
        print(f"{prog}: suite {suite.name} ({suite.path}): {len(jobs)} flights on {where}", file=sys.stderr)
        progress = Progress(len(jobs), None if args.no_progress else sys.stderr)
        t0 = time.perf_counter()
        results = run_jobs(jobs, progress=progress, backend=backend)
        wall = time.perf_counter() - t0
        described = backend.describe()
    finally:
        backend.stop()
    meta = {"jobs": args.jobs, "wall_time_s": wall, "long": bool(args.long),
            "python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count(), **described}
    if described.get("resubmitted"):
        print(f"{prog}: {described['resubmitted']} flight(s) flown again after their worker was lost",
              file=sys.stderr)
    try:
        summary = write_all(out, suite, results, meta)
    except OSError as exc:
        print(f"{prog}: error: cannot write results to {out}: {exc}", file=sys.stderr)
        return 1
    for t in summary["targets"]:
        print(f"  {'MET    ' if t['met'] else 'NOT MET'}  {t['target']} ({t['detail']})", file=sys.stderr)
    print(f"{prog}: {len(jobs)} flights in {wall:.1f} s; results in {out}/results.md", file=sys.stderr)
    failed = [r for r in results if r.get("status") != "ok"]
    for r in failed[:5]:
        print(f"{prog}: run failed: {r['kind']} {r.get('scenario_file')} {r['controller']} "
              f"seed {r.get('seed')}: {r.get('error')}", file=sys.stderr)
    return 1 if failed else 0
