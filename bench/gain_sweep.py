"""Sweep one SANM setting over the shipped disturbance scenarios; print the table the
default was chosen from (docs/controller.md, "Gains").

    python bench/gain_sweep.py                                   # c_R_s over 0.1 .. 0.95 x its bound
    python bench/gain_sweep.py --param gamma_R --values 100,200,400 --jobs 2
    python bench/gain_sweep.py --seeds 3                          # every scenario seed + 0, 1, 2

For every value: the paper's conditions (c_R bound, Xi and its bound, from
``ControllerConfig.stability()``), then per disturbance scenario SANM's position RMSE and
its ratio to geometric and to geometric-integral (the latter flown with the same value when
the setting is shared, as c_R is: the integral baseline integrates e_Omega + c_R e_R), the
mean ratios, and SANM's attitude RMSE on figure8_nowind and unknown_inertia. Geometric
does not depend on SANM's settings and is flown once. Every flight is
``run_scenario`` (the code path of ``sanm-companion sim``).

Choice rule for the default (ours): the value with the lowest mean SANM / geometric ratio
(geometric does not depend on SANM's settings) among those at most 0.9 x the c_R bound (a
margin for gain changes) with Xi below its bound. The ratio to geometric-integral is
reported, not optimised: that baseline shares c_R, and its ratio falls where c_R degrades
the baseline (at small c_R) rather than where SANM improves.
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor

import numpy as np

DISTURBANCE = ("figure8_wind", "hover_mass_plus30", "moment_sine", "payload_drop", "rotor_degraded",
               "step_force", "unknown_inertia")
ATTITUDE = ("figure8_nowind", "unknown_inertia")
SHARED_WITH_BASELINE = {"c_R_s"}   # settings geometric-integral also reads


def _cfg(cfg, param, value):
    """``cfg`` with ``sanm.<param>`` set to ``value`` (every axis of a per-axis setting)."""
    if param is None:
        return cfg
    cur = getattr(cfg.sanm, param)
    if isinstance(cur, np.ndarray):
        value = np.full_like(cur, value)
    return cfg.with_sanm(**{param: value})


def fly(job):
    from sanm_companion.app.sim_loop import run_scenario
    from sim_bridge.scenario import load_scenario

    name, law, param, value, seed = job
    scn = load_scenario(name)
    scn = dataclasses.replace(scn, seed=scn.seed + seed)
    r = run_scenario(scn, law, controller_config=_cfg(scn.controller_config, param, value))
    return job, (r.rmse_pos_m, r.rmse_att_deg, r.diverged)


def main() -> None:
    from sanm_companion.config.controller_file import load_controller_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--param", default="c_R_s", help="a [sanm] setting (scalar or per-axis), default c_R_s")
    ap.add_argument("--values", default="", help="comma-separated values (default for c_R_s: "
                                                  "0.1 .. 0.95 x its bound)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    base = load_controller_config("default")
    bound = base.stability().c_R_bound
    if args.values:
        values = [float(v) for v in args.values.split(",")]
    elif args.param == "c_R_s":
        values = [round(f * bound, 3) for f in (0.1, 0.3, 0.5, 0.64, 0.8, 0.885, 0.95)]
    else:
        ap.error("--values is required for a setting other than c_R_s")
    scen = sorted(set(DISTURBANCE) | set(ATTITUDE))
    # (scenario, law, setting or None, value or None, seed)
    jobs: list[tuple[str, str, str | None, float | None, int]] = [
        (n, "geometric", None, None, s) for n in scen for s in range(args.seeds)]
    for v in values:
        for n in scen:
            for s in range(args.seeds):
                jobs.append((n, "sanm", args.param, v, s))
                if args.param in SHARED_WITH_BASELINE or v == values[0]:
                    jobs.append((n, "geometric-integral", args.param if args.param in SHARED_WITH_BASELINE
                                 else None, v if args.param in SHARED_WITH_BASELINE else None, s))
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        res = dict(pool.map(fly, jobs))

    def mean(n, law, param, value, k=0):
        return float(np.mean([res[(n, law, param, value, s)][k] for s in range(args.seeds)]))

    print(f"sweep of sanm.{args.param}; c_R bound {bound:.4f} (eq. cR bound, k_R {base.k_R_s2:g}, "
          f"k_Omega {base.k_Omega_s:g}); {args.seeds} seed(s) per scenario")
    head = ["value", "c_R/bound", "Xi", "Xi bound"] + [f"{n} (x geo, x gi)" for n in DISTURBANCE] + \
        ["mean x geo", "mean x gi"] + [f"att {n} deg (geo)" for n in ATTITUDE] + ["diverged"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for v in values:
        rep = _cfg(base, args.param, v).stability()
        cells = [f"{v:g}", f"{rep.c_R / rep.c_R_bound:.2f}", f"{rep.xi:.3g}", f"{rep.xi_bound:.3g}"]
        rg, ri, div = [], [], 0
        for n in DISTURBANCE:
            s = mean(n, "sanm", args.param, v)
            g = mean(n, "geometric", None, None)
            gp, gv = (args.param, v) if args.param in SHARED_WITH_BASELINE else (None, None)
            gi = mean(n, "geometric-integral", gp, gv)
            rg.append(s / g)
            ri.append(s / gi)
            cells.append(f"{s:.4f} ({s / g:.2f}, {s / gi:.2f})")
        for n in scen:
            div += sum(int(res[(n, "sanm", args.param, v, s)][2]) for s in range(args.seeds))
        cells += [f"{np.mean(rg):.3f}", f"{np.mean(ri):.3f}"]
        for n in ATTITUDE:
            cells.append(f"{mean(n, 'sanm', args.param, v, 1):.2f} ({mean(n, 'geometric', None, None, 1):.2f})")
        cells.append(str(div))
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
