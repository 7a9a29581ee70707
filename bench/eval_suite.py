"""Time the evaluation suite: ``sanm-companion eval --suite default --jobs 2``.

Target: the default suite finishes within 10 minutes on a 2-core machine with
2 workers. Prints the flights, the wall time, the sum of the flights' own loop time and
whether the target was met; the reports land in ``--out``:

    default suite: 252 flights in 412.3 s wall (2 workers); target 600 s: met

Usage: python bench/eval_suite.py [--suite default] [--jobs 2] [--out DIR] [--target-s 600]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="default")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--target-s", type=float, default=600.0)
    args = ap.parse_args(argv)

    from sanm_companion.eval.report import write_all
    from sanm_companion.eval.runner import Progress, build_jobs, run_jobs
    from sanm_companion.eval.suite import load_suite

    suite = load_suite(args.suite)
    jobs = build_jobs(suite)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="eval_bench_"))
    t0 = time.perf_counter()
    results = run_jobs(jobs, args.jobs, Progress(len(jobs), sys.stderr))
    wall = time.perf_counter() - t0
    write_all(out, suite, results, {"jobs": args.jobs, "wall_time_s": wall})
    loop_s = sum(r.get("wall_time_s") or 0.0 for r in results if r.get("kind") == "suite")
    sim_s = sum(r.get("sim_time_s") or 0.0 for r in results)
    met = wall <= args.target_s
    print(f"{suite.name} suite: {len(jobs)} flights ({sim_s:.0f} s simulated) in {wall:.1f} s wall "
          f"({args.jobs} workers; suite flights' own loop time {loop_s:.1f} s); "
          f"target {args.target_s:g} s: {'met' if met else 'NOT met'}; reports in {out}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
