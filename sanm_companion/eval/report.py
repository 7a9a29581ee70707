"""Evaluation outputs: ``results.json`` (every run), ``results.md`` (tables), PNG charts.

* ``results.json``: the suite, every run's full result (``SimResult.as_dict`` plus the
  variant, law and seed), the convergence fits and series, the long runs, the summary
  and the targets check. NaN/inf are written as null.
* ``results.md``: per scenario, RMSE and maximum position error of each controller
  (mean over seeds, with the spread), the ratio to the reference (geometric); the mean
  ratio SANM / geometric-integral; the convergence fits; the long run; the targets.
* ``rmse.png``: grouped bar chart of the mean position RMSE per scenario and controller;
  ``convergence.png``: |e_x| after the step per controller (if the suite fits one).

``summarize`` is pure; the ``write_*`` functions do the file I/O.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from sanm_companion.eval.montecarlo import percentile, wilson_interval
from sanm_companion.eval.variants import parse_variant
from sanm_companion.metrics import json_safe

__all__ = ["summarize", "write_json", "write_markdown", "write_charts", "write_all",
           "TARGET_RATIO_GEOMETRIC", "TARGET_RATIO_GEOMETRIC_INTEGRAL", "TARGET_DELAY_RATIO",
           "TARGET_DELAY_SATURATION"]

TARGET_RATIO_GEOMETRIC = 0.5
"""Target: SANM RMSE <= this x geometric on every disturbance scenario."""
TARGET_RATIO_GEOMETRIC_INTEGRAL = 0.3
"""Target: mean over disturbance scenarios of SANM RMSE / geometric-integral RMSE <= this."""
TARGET_DELAY_RATIO = 0.5
"""Delay sweep target: the checked variant's RMSE <= this x the reference's through ``check_through_s``."""
TARGET_DELAY_SATURATION = 0.2
"""Delay sweep target: the checked variant's saturated share < this through ``check_through_s``.

These targets are the project's (issue 12), not the paper's."""
LOST_ATTITUDE_DEG = 90.0
"""A run whose attitude error (angle of R_c^T R) ever exceeds this has lost attitude control
(the vehicle turned over), even if its position error stayed inside the sim's divergence
bound; the summary counts such runs and the "no divergence" target fails on them."""


def _finite(x) -> TypeGuard[float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _mean(xs) -> float | None:
    xs = [x for x in xs if _finite(x)]
    return float(np.mean(xs)) if xs else None


def _g(x) -> str:
    """A length in m: 4 decimals, or 3 significant digits below 1 mm."""
    if not _finite(x):
        return "n/a"
    return f"{x:.4f}" if abs(x) >= 1e-3 or x == 0 else f"{x:.3g}"


def _lost(r: dict) -> bool:
    """True if a run's attitude error exceeded LOST_ATTITUDE_DEG."""
    m = r.get("max_att_deg")
    return _finite(m) and m > LOST_ATTITUDE_DEG


def _monitor_rungs(r: dict) -> int:
    """The loss-of-control monitor's rung reached in one run (0 when it saw nothing)."""
    return int((r.get("monitor") or {}).get("rung") or 0)


def _bound_share_mean(runs: list[dict]) -> dict | None:
    """Mean over runs of each estimate family's largest per-axis share of steps on a bound."""
    shares = [sh for r in runs if (sh := r.get("estimate_bound_share"))]
    if not shares:
        return None
    return {k: float(np.mean([max(sh[k]) for sh in shares])) for k in shares[0]}


def _ratio(a, b) -> float | None:
    if _finite(a) and _finite(b) and b > 0:
        return float(a) / float(b)
    return None


def _scenario_stats(suite, results: list[dict], by_file: dict, variants: list, ref: str) -> dict[str, dict[str, Any]]:
    """Scenario name -> variant -> statistics of its suite runs, with the ratios to ``ref``."""
    scen: dict[str, dict[str, Any]] = {}
    for name in suite.scenario_names:
        scen[name] = {}
        for v in variants:
            runs = [r for r in results if r["kind"] == "suite" and r["controller"] == v
                    and by_file.get(r.get("scenario_file")) == name]
            ok = [r for r in runs if r["status"] == "ok"]
            rm = [r["rmse_pos_m"] for r in ok if not r["diverged"]]
            mx = [r["max_pos_err_m"] for r in ok if not r["diverged"]]
            att = [r["rmse_att_deg"] for r in ok if not r["diverged"]]
            sat = [r["saturation_frac"] for r in ok if not r["diverged"]]
            scen[name][v] = {
                "runs": len(runs), "errors": len(runs) - len(ok),
                "diverged": sum(1 for r in ok if r["diverged"]),
                "lost_attitude": sum(1 for r in ok if _lost(r)),
                "rmse_pos_m": _mean(rm), "rmse_pos_m_min": min(rm) if rm else None,
                "rmse_pos_m_max": max(rm) if rm else None,
                "max_pos_err_m": _mean(mx), "rmse_att_deg": _mean(att),
                "saturation_frac": _mean(sat), "bound_share": _bound_share_mean(ok),
                # the loss-of-control monitor observes (the flight is not changed): runs in which
                # it would have fallen back, and failed safe
                "monitor_fallback": sum(1 for r in ok if _monitor_rungs(r) >= 1),
                "monitor_failsafe": sum(1 for r in ok if _monitor_rungs(r) >= 2),
            }
        for v in variants:
            s = scen[name][v]
            r = scen[name].get(ref, {})
            # a diverged or failed run makes the mean meaningless: no ratio then
            clean = s["diverged"] == 0 and s["errors"] == 0 and r.get("diverged") == 0 and r.get("errors") == 0
            s["ratio_rmse_to_ref"] = _ratio(s["rmse_pos_m"], r.get("rmse_pos_m")) if clean else None
            s["ratio_max_to_ref"] = _ratio(s["max_pos_err_m"], r.get("max_pos_err_m")) if clean else None
    return scen


def _convergence_fits(suite, results: list[dict]) -> tuple[dict[str, dict[str, Any]], dict[str, list]]:
    """The convergence fits (scenario -> variant -> fit) and, per scenario, the sorted
    (neurons, epsilon, beta, tail max) of the variants with a neuron count."""

    conv: dict[str, dict[str, Any]] = {}
    eps_by: dict[str, list] = {}
    for c in suite.convergence:
        conv[c.scenario_name] = {}
        eps_n = []
        for r in results:
            if r["kind"] != "convergence" or r.get("name") != c.scenario_name:
                continue
            conv[c.scenario_name][r["controller"]] = {
                k: r.get(k) for k in ("status", "error", "neurons", "fit", "rmse_pos_m", "max_pos_err_m",
                                      "diverged", "diverged_reason", "tail_max_m", "tail_s")}
            if r["status"] == "ok" and r.get("fit") and parse_variant(r["controller"]).neurons is not None:
                eps_n.append((r["neurons"], r["fit"]["epsilon"], r["fit"]["beta"], r.get("tail_max_m")))
        eps_by[c.scenario_name] = sorted(eps_n)
    return conv, eps_by


def summarize(suite, results: list[dict]) -> dict:
    """The summary of one evaluation (pure).

    Args:
        suite: the :class:`~sanm_companion.eval.suite.Suite` flown.
        results: :func:`~sanm_companion.eval.runner.run_jobs` output.

    Returns:
        dict with ``scenarios`` (name -> variant -> statistics), ``mean_ratio_sanm_gi``
        (over disturbance scenarios and over all), ``convergence`` (variant -> fit),
        ``epsilon_vs_neurons``, ``long`` (list), ``targets`` (list of checks) and
        ``counts``. RMSE and maximum error are in m.
    """
    by_file: dict[str | None, str] = {str(p): n for p, n in zip(suite.scenarios, suite.scenario_names, strict=True)}
    variants = [v.name for v in suite.controllers]
    ref = suite.reference
    scen = _scenario_stats(suite, results, by_file, variants, ref)

    def mean_ratio(names, num, den):
        rs = [_ratio(scen[n][num]["rmse_pos_m"], scen[n][den]["rmse_pos_m"]) for n in names
              if num in scen[n] and den in scen[n]
              and scen[n][num]["diverged"] == 0 and scen[n][den]["diverged"] == 0]
        rs = [r for r in rs if r is not None]
        return {"mean": float(np.mean(rs)) if rs else None, "scenarios": len(rs),
                "per_scenario": {n: _ratio(scen[n][num]["rmse_pos_m"], scen[n][den]["rmse_pos_m"])
                                 for n in names if num in scen[n] and den in scen[n]}}

    dist = list(suite.disturbance_scenarios)
    gi = {"disturbance": mean_ratio(dist, "sanm", "geometric-integral"),
          "all": mean_ratio(list(suite.scenario_names), "sanm", "geometric-integral")}

    conv, eps_by = _convergence_fits(suite, results)
    long = [r for r in results if r["kind"] == "long"]

    targets = []
    if "sanm" in variants and "geometric" in variants and dist:
        worst = None
        ok = True
        for n in dist:
            s, g = scen[n]["sanm"], scen[n]["geometric"]
            rr = _ratio(s["rmse_pos_m"], g["rmse_pos_m"]) if s["diverged"] == 0 else None
            if rr is None or rr > TARGET_RATIO_GEOMETRIC:
                ok = False
            if rr is not None and (worst is None or rr > worst[1]):
                worst = (n, rr)
        targets.append({"target": f"SANM RMSE <= {TARGET_RATIO_GEOMETRIC} x geometric on every "
                                  "disturbance scenario", "met": ok,
                        "detail": (f"worst {worst[0]}: {worst[1]:.3f}" if worst else "no ratio")})
    if "sanm" in variants and "geometric-integral" in variants and dist:
        m = gi["disturbance"]["mean"]
        targets.append({"target": f"mean SANM / geometric-integral RMSE <= "
                                  f"{TARGET_RATIO_GEOMETRIC_INTEGRAL} over disturbance scenarios",
                        "met": m is not None and m <= TARGET_RATIO_GEOMETRIC_INTEGRAL,
                        "detail": "n/a" if m is None else f"{m:.3f} over {gi['disturbance']['scenarios']}"})
    for n in suite.attitude_scenarios:
        if n in scen and "sanm" in variants and ref in variants:
            a_s, a_r = scen[n]["sanm"]["rmse_att_deg"], scen[n][ref]["rmse_att_deg"]
            targets.append({"target": f"SANM attitude RMSE <= {ref}'s on {n}",
                            "met": _finite(a_s) and _finite(a_r) and a_s <= a_r,
                            "detail": f"{_f(a_s, '.2f')} deg against {_f(a_r, '.2f')} deg"})
    delay = _delay_summary(suite, results)
    if delay is not None:
        targets += delay["targets"]
    n_err = sum(1 for r in results if r.get("status") != "ok")
    lost = [r for r in results if r.get("status") == "ok" and r["kind"] == "suite" and _lost(r)]
    # the delay sweep's turn-overs are its own target (a baseline may limit-cycle there), and a
    # Monte-Carlo study reports its divergence rate (its draws may be meant to break a controller)
    own = ("delay", "mc")
    n_div = sum(1 for r in results if r.get("status") == "ok" and r.get("diverged") and r["kind"] not in own)
    n_delay = sum(1 for r in results if r["kind"] == "delay")
    n_mc = sum(1 for r in results if r["kind"] == "mc")
    lost_where = sorted({f"{by_file.get(r.get('scenario_file'), '?')}/{r['controller']}" for r in lost})
    targets.append({"target": "no divergence", "met": n_div == 0 and n_err == 0 and not lost,
                    "detail": f"{n_div} diverged (|e_x| > bound), {len(lost)} lost attitude (error > "
                              f"{LOST_ATTITUDE_DEG:g} deg" + (": " + ", ".join(lost_where) if lost_where else "")
                              + f"), {n_err} failed, of {len(results) - n_delay - n_mc} runs"
                              + (f" (the {n_delay} delay-sweep runs are checked below)" if n_delay else "")
                              + (f" (the {n_mc} Monte-Carlo flights report their own divergence rate; "
                                 "failures count here)" if n_mc else "")})
    for cname, eps_n in eps_by.items():
        if len(eps_n) < 2:
            continue
        eps = [e for _, e, _, _ in eps_n]
        falling = all(b <= a for a, b in zip(eps, eps[1:], strict=False))
        targets.append({"target": f"epsilon falls as neurons increase ({cname})", "met": falling,
                        "detail": ", ".join(f"n={n}: eps {_g(e)} m, tail max {_g(tm)} m"
                                            for n, e, _, tm in eps_n)})
    return {
        "scenarios": scen, "reference": ref, "mean_ratio_sanm_gi": gi,
        "convergence": conv,
        "epsilon_vs_neurons": {k: [{"neurons": n, "epsilon_m": e, "beta_1_s": b, "tail_max_m": tm}
                                   for n, e, b, tm in v]
                               for k, v in eps_by.items()},
        "long": long, "targets": targets, "delay_sweep": delay,
        "monte_carlo": {M.name: monte_carlo_summary(M, results) for M in getattr(suite, "monte_carlo", ())},
        "counts": {"runs": len(results), "diverged": n_div, "errors": n_err, "lost_attitude": len(lost)},
    }


MC_PERCENTILES = (50, 90, 99)
"""Percentiles of the position RMSE reported per controller of a Monte-Carlo study (and the max)."""


def _rate(k: int, n: int) -> dict:
    """A proportion with its 95 % Wilson score interval."""

    if n == 0:
        return {"events": k, "flights": n, "rate": None, "ci95": None}
    lo, hi = wilson_interval(k, n)
    return {"events": k, "flights": n, "rate": k / n, "ci95": [lo, hi]}


def monte_carlo_summary(M, results: list[dict]) -> dict:
    """One Monte-Carlo study's statistics per controller (pure).

    Per controller, over the study's flights that flew (``status == "ok"``):
    ``rmse_pos_m``: p50, p90, p99 and max of the position RMSE, m, where a flight the loop
    stopped as diverged ranks above every other (an infinite RMSE: a percentile that reaches
    it is None and listed in ``diverged_percentiles``); ``divergence``: flights that diverged
    or lost attitude (error above 90 deg), with the 95 % Wilson score interval;
    ``monitor_fallback`` / ``monitor_failsafe``: flights in which the observing monitor
    reached its fallback / failsafe rung, with the same interval; ``errors``: flights that
    could not be flown.
    """

    mine = [r for r in results if r["kind"] == "mc" and r.get("name") == M.name]
    out = {"scenario": M.scenario_name, "samples": M.samples, "seed": M.seed, "duration_s": M.duration_s,
           "seed_per_sample": M.seed_per_sample,
           "parameters": [{"key": p.key, "dist": p.dist.kind, "describe": p.dist.describe(),
                           "nominal": p.nominal} for p in M.parameters],
           "controllers": {}}
    for v in M.controllers:
        runs = [r for r in mine if r["controller"] == v.name]
        ok = [r for r in runs if r["status"] == "ok"]
        rm = [math.inf if r["diverged"] or not _finite(r.get("rmse_pos_m")) else float(r["rmse_pos_m"])
              for r in ok]
        pct = {f"p{q}": percentile(rm, q) for q in MC_PERCENTILES}
        pct["max"] = max(rm) if rm else math.nan
        out["controllers"][v.name] = {
            "flights": len(runs), "errors": len(runs) - len(ok),
            "diverged": sum(1 for r in ok if r["diverged"]),
            "lost_attitude": sum(1 for r in ok if _lost(r) and not r["diverged"]),
            "rmse_pos_m": {k: (x if _finite(x) else None) for k, x in pct.items()},
            "diverged_percentiles": [k for k, x in pct.items() if isinstance(x, float) and math.isinf(x)],
            "rmse_pos_m_mean": _mean([x for x in rm if math.isfinite(x)]),
            "divergence": _rate(sum(1 for r in ok if r["diverged"] or _lost(r)), len(ok)),
            "monitor_fallback": _rate(sum(1 for r in ok if _monitor_rungs(r) >= 1), len(ok)),
            "monitor_failsafe": _rate(sum(1 for r in ok if _monitor_rungs(r) >= 2), len(ok)),
        }
    return out


def _delay_summary(suite, results: list[dict]) -> dict | None:
    """The delay sweep's table and targets (None without a sweep)."""
    D = suite.delay_sweep
    if D is None:
        return None
    ref = suite.reference if suite.reference in {v.name for v in D.controllers} else D.controllers[0].name
    rows: dict[str, dict[str, Any]] = {}
    for d in D.delays_s:
        key = f"{d:g}"
        rows[key] = {}
        for v in D.controllers:
            runs = [r for r in results if r["kind"] == "delay" and r["controller"] == v.name
                    and r.get("delay_s") is not None and abs(r["delay_s"] - d) < 1e-12]
            ok = [r for r in runs if r["status"] == "ok"]
            clean = [r for r in ok if not r["diverged"]]
            rows[key][v.name] = {
                "runs": len(runs), "errors": len(runs) - len(ok),
                "turned_over": sum(1 for r in ok if r["diverged"] or _lost(r)),
                "rmse_pos_m": _mean([r["rmse_pos_m"] for r in clean]),
                "rmse_att_deg": _mean([r["rmse_att_deg"] for r in clean]),
                "saturation_frac": _mean([r["saturation_frac"] for r in clean]),
            }
        for v in D.controllers:
            s, g = rows[key][v.name], rows[key][ref]
            s["ratio_rmse_to_ref"] = (_ratio(s["rmse_pos_m"], g["rmse_pos_m"])
                                      if s["turned_over"] == 0 and g["turned_over"] == 0 else None)
    c = D.check
    over = [k for k, row in rows.items() if row[c]["turned_over"] or row[c]["errors"]]
    upto = [k for k, d in zip(rows, D.delays_s, strict=True) if d <= D.check_through_s + 1e-12]
    bad_ratio = [k for k in upto if rows[k][c]["ratio_rmse_to_ref"] is None
                 or rows[k][c]["ratio_rmse_to_ref"] > TARGET_DELAY_RATIO]
    bad_sat = [k for k in upto if not _finite(rows[k][c]["saturation_frac"])
               or rows[k][c]["saturation_frac"] >= TARGET_DELAY_SATURATION]
    last = f"{D.delays_s[-1] * 1e3:g} ms"
    through = f"{D.check_through_s * 1e3:g} ms"
    targets = [
        {"target": f"delay sweep ({D.scenario_name}): {c} never turns over through {last}",
         "met": not over, "detail": "none" if not over else "at " + ", ".join(f"{float(k) * 1e3:g} ms" for k in over)},
        {"target": f"delay sweep: {c} RMSE <= {TARGET_DELAY_RATIO} x {ref} through {through}",
         "met": not bad_ratio,
         "detail": ", ".join(f"{float(k) * 1e3:g} ms: {_f(rows[k][c]['ratio_rmse_to_ref'], '.2f')}" for k in upto)},
        {"target": f"delay sweep: {c} saturated share < {TARGET_DELAY_SATURATION:.0%} through {through}",
         "met": not bad_sat, "detail": ", ".join(f"{float(k) * 1e3:g} ms: {_f(rows[k][c]['saturation_frac'], '.3f')}"
                                                 for k in upto)},
    ]
    return {"scenario": D.scenario_name, "reference": ref, "check": c, "check_through_s": D.check_through_s,
            "rows": rows, "targets": targets}


def suite_info(suite) -> dict:
    """The suite as a JSON-ready dict."""
    info = {"name": suite.name, "description": suite.description, "path": str(suite.path),
            "scenarios": list(suite.scenario_names), "scenario_files": [str(p) for p in suite.scenarios],
            "disturbance_scenarios": list(suite.disturbance_scenarios),
            "controllers": [v.name for v in suite.controllers], "seeds": list(suite.seeds),
            "seed_mode": suite.seed_mode, "duration_s": suite.duration_s, "reference": suite.reference}
    info["convergence"] = [{"scenario": c.scenario_name, "file": None if c.scenario is None else str(c.scenario),
                            "inline": c.scenario_data is not None,
                            "controllers": [v.name for v in c.controllers],
                            "step_time_s": c.step_time_s, "duration_s": c.duration_s}
                           for c in suite.convergence]
    info["monte_carlo"] = [{"name": M.name, "scenario": M.scenario_name,
                            "file": None if M.scenario is None else str(M.scenario), "samples": M.samples,
                            "seed": M.seed, "seed_per_sample": M.seed_per_sample, "duration_s": M.duration_s,
                            "controllers": [v.name for v in M.controllers],
                            "parameters": [{"key": p.key, "distribution": dataclasses.asdict(p.dist),
                                            "nominal": p.nominal} for p in M.parameters]}
                           for M in getattr(suite, "monte_carlo", ())]
    return info


def write_json(path: Path, suite, results: list[dict], summary: dict, meta: dict) -> None:
    """Write ``results.json``."""
    doc = {"suite": suite_info(suite), "meta": meta, "summary": summary, "runs": results}
    Path(path).write_text(json.dumps(json_safe(doc), indent=1, allow_nan=False) + "\n")


def _f(x, fmt=".4f") -> str:
    return "n/a" if not _finite(x) else format(x, fmt)


def _scenario_markdown(suite, summary: dict, variants: list[str], ref: str) -> list[str]:
    """The overview, per-scenario and estimates-on-a-bound sections."""
    L: list[str] = []
    # overview: RMSE per scenario x controller
    L += ["## Overview: position RMSE, m (ratio to " + ref + ")", "",
          "| scenario | " + " | ".join(variants) + " |",
          "|---|" + "---:|" * len(variants)]
    for n in suite.scenario_names:
        cells = []
        for v in variants:
            s = summary["scenarios"][n][v]
            c = _g(s["rmse_pos_m"])
            if s["diverged"] or s["errors"]:
                c += f" ({s['diverged']} div, {s['errors']} err)"
            elif s["lost_attitude"]:
                c += f" ({s['lost_attitude']} lost att.)"
            elif s["ratio_rmse_to_ref"] is not None and v != ref:
                c += f" ({s['ratio_rmse_to_ref']:.2f})"
            cells.append(c)
        star = " *" if n in suite.disturbance_scenarios else ""
        L.append(f"| {n}{star} | " + " | ".join(cells) + " |")
    L += ["", "`*` disturbance scenario (targets are checked on these).", ""]
    L += ["## Per scenario", ""]
    for n in suite.scenario_names:
        L += [f"### {n}", "",
              f"| controller | RMSE m | max error m | RMSE / {ref} | max / {ref} | attitude RMSE deg | "
              "diverged | lost attitude | monitor fallback / failsafe |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for v in variants:
            s = summary["scenarios"][n][v]
            rm = _g(s["rmse_pos_m"])
            if _finite(s["rmse_pos_m_min"]) and s["rmse_pos_m_max"] - s["rmse_pos_m_min"] > 5e-5:
                rm += f" [{s['rmse_pos_m_min']:.4f}, {s['rmse_pos_m_max']:.4f}]"
            L.append(f"| {v} | {rm} | {_g(s['max_pos_err_m'])} | {_f(s['ratio_rmse_to_ref'], '.3f')} | "
                     f"{_f(s['ratio_max_to_ref'], '.3f')} | {_f(s['rmse_att_deg'], '.2f')} | "
                     f"{s['diverged']}/{s['runs']}" + (f" ({s['errors']} failed)" if s["errors"] else "")
                     + f" | {s['lost_attitude']}/{s['runs']} | {s['monitor_fallback']} / {s['monitor_failsafe']} |")
        L.append("")
    L += ["The loss-of-control monitor (docs/daemon.md) observes in the evaluation: the last column "
          "counts the runs in which its ladder would have switched to the geometric fallback, and "
          "asked for the failsafe mode, had it been acting (as it does in flight).", ""]
    sanm_variants = [v.name for v in suite.controllers if v.law == "sanm"]
    if sanm_variants:
        L += ["## Estimates on a bound", "",
              "Share of control steps that ended with the estimate on a bound (largest axis; mean over "
              "seeds): m_bar at or above m_max or at the m_min projection, J_bar likewise, a weight row "
              "at |W| = r_w. An estimate that rides on its bound is not identifying the vehicle.", "",
              "| scenario | " + " | ".join(f"{v} m_bar / J_bar / W_x / W_R" for v in sanm_variants) + " |",
              "|---|" + "---:|" * len(sanm_variants)]
        for n in suite.scenario_names:
            cells = []
            for v in sanm_variants:
                b = summary["scenarios"][n][v].get("bound_share")
                cells.append("n/a" if not b
                             else " / ".join(f"{100 * b[k]:.0f}%" for k in ("m_bar", "J_bar", "W_x", "W_R")))
            L.append(f"| {n} | " + " | ".join(cells) + " |")
        L.append("")
    return L


def _delay_markdown(dl: dict) -> list[str]:
    """The delay sweep's section of ``results.md``."""
    L: list[str] = []
    names = list(next(iter(dl["rows"].values())).keys())
    L += [f"## Delay sweep ({dl['scenario']})", "",
          f"`actuator_delay_s` added to the scenario; position RMSE m (ratio to `{dl['reference']}`), "
          "attitude RMSE deg, saturated share of steps, runs that turned over (attitude error above "
          "90 deg, or stopped). A `-pred` variant's state predictor is told the flight's delay; "
          "`-predNN` is told NN ms whatever the flight's delay.", "",
          "| delay ms | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k, row in dl["rows"].items():
        cells = []
        for v in names:
            x = row[v]
            c = _g(x["rmse_pos_m"])
            if x["ratio_rmse_to_ref"] is not None and v != dl["reference"]:
                c += f" ({x['ratio_rmse_to_ref']:.2f})"
            c += f", {_f(x['rmse_att_deg'], '.1f')} deg, sat {_f(x['saturation_frac'], '.2f')}"
            if x["turned_over"]:
                c += f", **{x['turned_over']}/{x['runs']} turned over**"
            cells.append(c)
        L.append(f"| {float(k) * 1e3:g} | " + " | ".join(cells) + " |")
    L.append("")
    return L


def _convergence_markdown(c, summary: dict) -> list[str]:
    """One convergence fit's section of ``results.md``."""
    L: list[str] = []
    L += [f"## Convergence after the step ({c.scenario_name}, step at {c.step_time_s:g} s, "
          f"{c.duration_s:g} s flown)", "",
          "Envelope `env(t) = max_{s>=t} |e_x|(s)` from the peak after the step, fitted to "
          "`alpha e^(-beta (t - t_peak)) + epsilon` (least squares, alpha, epsilon >= 0); the peak is "
          f"the largest error within {c.peak_window_s:g} s of the step. `tail max` is the largest "
          f"`|e_x|` over the last {c.tail_s:g} s (no fit).", "",
          "| controller | neurons | peak m | t_peak s | alpha m | beta 1/s | epsilon m | fit residual m "
          "| tail max m |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for v, r in summary["convergence"].get(c.scenario_name, {}).items():
        f = r.get("fit") or {}
        if r["status"] != "ok":
            L.append(f"| {v} | | failed: {r.get('error')} | | | | | | |")
            continue
        if r.get("diverged"):
            L.append(f"| {v} | | diverged: {r.get('diverged_reason')} | | | | | | |")
            continue
        L.append(f"| {v} | {r.get('neurons') or '-'} | {_g(f.get('peak'))} | {_f(f.get('t0_s'), '.2f')} | "
                 f"{_g(f.get('alpha'))} | {_f(f.get('beta'), '.3f')} | {_g(f.get('epsilon'))} | "
                 f"{_g(f.get('rms_residual'))} | {_g(r.get('tail_max_m'))} |")
    L.append("")
    return L


def _long_markdown(long: list[dict]) -> list[str]:
    """The long run's section of ``results.md``."""
    L: list[str] = []
    L += ["## Long run", "",
          "Weight norms: Frobenius norm of the (3, l) matrix, and the largest norm of one axis' row "
          "(what the projection bound r_w limits). Estimate ranges are over the whole flight.", "",
          "| controller | flown s | RMSE m | max error m | max \\|W_x\\| (row, r_w_x) | "
          "max \\|W_R\\| (row, r_w_R) | m_bar range kg (true) | J_bar / J_true range | "
          "max \\|phi_x_bar\\| m/s^2 | max \\|phi_R_bar\\| rad/s^2 | max attitude error deg | "
          "on a bound m_bar / J_bar / W_x / W_R | diverged |",
          "|---|---:|---:|---:|---:|---:|---|---|---:|---:|---:|---|---|"]
    for r in long:
        if r["status"] != "ok":
            L.append(f"| {r['controller']} | failed: {r.get('error')} | | | | | | | | |")
            continue
        mn, mx = r["min_estimates"], r["max_abs_estimates"]
        m_rng = f"{min(mn['m_bar_kg']):.3f} .. {max(mx['m_bar_kg']):.3f} ({r.get('truth_mass_kg', math.nan):.3f})"
        Jt = np.asarray(r.get("truth_inertia_diag_kg_m2") or [math.nan] * 3)
        J_rng = f"{min(np.asarray(mn['J_bar_kg_m2']) / Jt):.2f} .. {max(np.asarray(mx['J_bar_kg_m2']) / Jt):.2f}"
        L.append(f"| {r['controller']} | {r['sim_time_s']:.1f} | {_g(r['rmse_pos_m'])} | "
                 f"{_g(r['max_pos_err_m'])} | {r['max_norm_W_x']:.3f} ({max(r['max_row_norm_W_x']):.3f}, "
                 f"{r['r_w_x']:g}) | {r['max_norm_W_R']:.3f} ({max(r['max_row_norm_W_R']):.3f}, {r['r_w_R']:g}) | "
                 f"{m_rng} | {J_rng} | {max(mx['phi_x_bar_m_s2']):.3f} | {max(mx['phi_R_bar_rad_s2']):.3f} | "
                 f"{_f(r.get('max_att_deg'), '.2f')} | {_share_cell(r.get('estimate_bound_share'))} | "
                 f"{'YES: ' + r['diverged_reason'] if r['diverged'] else 'no'} |")
    n0 = long[0].get("noise") or {}
    L += ["", "State noise (1 sigma): " + ", ".join(f"{k} {v:g}" for k, v in n0.items()), ""]
    return L


def write_markdown(path: Path, suite, summary: dict, meta: dict, chart_names: list[str]) -> None:
    """Write ``results.md``."""
    ref = summary["reference"]
    L = [f"# Evaluation: suite `{suite.name}`", ""]
    if suite.description:
        L += [suite.description, ""]
    seeds = ", ".join(map(str, suite.seeds))
    L += [f"Suite file `{suite.path}`; seeds {'scenario seed + ' if suite.seed_mode == 'offset' else ''}"
          f"{{{seeds}}}; {summary['counts']['runs']} runs ({summary['counts']['diverged']} diverged, "
          f"{summary['counts']['errors']} failed, {summary['counts']['lost_attitude']} lost attitude "
          f"control: attitude error > {LOST_ATTITUDE_DEG:g} deg); {meta.get('jobs')} worker(s), wall time "
          f"{_f(meta.get('wall_time_s'), '.1f')} s.", "",
          "Position error `|e_x|` after each scenario's `settle_s`: RMSE and maximum in m, mean over "
          f"seeds (RMSE range over seeds in brackets when they differ); ratios are to `{ref}`.", ""]
    variants = [v.name for v in suite.controllers]
    if suite.scenario_names:
        L += _scenario_markdown(suite, summary, variants, ref)
    dl = summary.get("delay_sweep")
    if dl:
        L += _delay_markdown(dl)
    gi = summary["mean_ratio_sanm_gi"]
    if gi["all"]["scenarios"]:
        L += ["## SANM / geometric-integral", "",
              f"Mean over disturbance scenarios of RMSE(sanm) / RMSE(geometric-integral): "
              f"**{_f(gi['disturbance']['mean'], '.3f')}** ({gi['disturbance']['scenarios']} scenarios); "
              f"over all scenarios: {_f(gi['all']['mean'], '.3f')} ({gi['all']['scenarios']}).", "",
              "| scenario | sanm / geometric-integral |", "|---|---:|"]
        L += [f"| {n} | {_f(r, '.3f')} |" for n, r in gi["all"]["per_scenario"].items()]
        L.append("")
    for c in suite.convergence:
        L += _convergence_markdown(c, summary)
    if summary["long"]:
        L += _long_markdown(summary["long"])
    for name, mc in (summary.get("monte_carlo") or {}).items():
        L += _monte_carlo_markdown(name, mc)
    L += ["## Targets", ""]
    for t in summary["targets"]:
        L.append(f"- {'MET' if t['met'] else 'NOT MET'}: {t['target']} ({t['detail']})")
    L.append("")
    for c in chart_names:
        L += [f"![{c}]({c})", ""]
    Path(path).write_text("\n".join(L))


def _pct_cell(x, key: str, c: dict) -> str:
    return "diverged" if key in c["diverged_percentiles"] else _g(x)


def _rate_cell(r: dict) -> str:
    if r["rate"] is None:
        return "n/a"
    lo, hi = r["ci95"]
    return f"{r['events']}/{r['flights']} = {100 * r['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def _monte_carlo_markdown(name: str, mc: dict) -> list[str]:
    L = [f"## Monte-Carlo: {name} ({mc['scenario']}, {mc['samples']} samples, seed {mc['seed']}, "
         f"{mc['duration_s']:g} s flown)", "",
         "Drawn per sample (every controller flies every sample; "
         + ("each sample its own turbulence seed" if mc["seed_per_sample"] else "the scenario's seed")
         + "):", ""]
    L += [f"- `{p['key']}`: {p['describe']}"
          + ("" if p["nominal"] is None else f" (file: {p['nominal']:g})") for p in mc["parameters"]]
    L += ["", "Position RMSE after `settle_s`, m, over the samples (a diverged flight ranks above every "
          "other); divergence = diverged or lost attitude; monitor = flights in which the observing "
          "monitor would have fallen back / failed safe. Rates with the 95 % Wilson score interval, %.", "",
          "| controller | flights | p50 | p90 | p99 | max | divergence | monitor fallback | monitor failsafe |",
          "|---|---:|---:|---:|---:|---:|---|---|---|"]
    for v, c in mc["controllers"].items():
        r = c["rmse_pos_m"]
        fl = f"{c['flights']}" + (f" ({c['errors']} failed)" if c["errors"] else "")
        L.append(f"| {v} | {fl} | {_pct_cell(r['p50'], 'p50', c)} | {_pct_cell(r['p90'], 'p90', c)} | "
                 f"{_pct_cell(r['p99'], 'p99', c)} | {_pct_cell(r['max'], 'max', c)} | "
                 f"{_rate_cell(c['divergence'])} | {_rate_cell(c['monitor_fallback'])} | "
                 f"{_rate_cell(c['monitor_failsafe'])} |")
    L.append("")
    return L


def _share_cell(share) -> str:
    if not share:
        return "n/a"
    return " / ".join(f"{100 * max(share[k]):.0f}%" for k in ("m_bar", "J_bar", "W_x", "W_R"))


def write_charts(out_dir: Path, suite, summary: dict, results: list[dict]) -> list[str]:
    """Write ``rmse.png`` (and ``convergence.png``); returns the file names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    for M in getattr(suite, "monte_carlo", ()):
        names.append(_monte_carlo_chart(Path(out_dir), M, results, plt))
    variants = [v.name for v in suite.controllers]
    scen = list(suite.scenario_names)
    if not scen:
        return names
    fig, ax = plt.subplots(figsize=(min(16.0, max(8.0, 0.16 * len(scen) * max(1, len(variants)))), 5.2))
    w = 0.8 / max(1, len(variants))
    x = np.arange(len(scen))
    cmap = plt.get_cmap("tab10")
    for i, v in enumerate(variants):
        h = [summary["scenarios"][n][v]["rmse_pos_m"] for n in scen]
        h = [np.nan if y is None else y for y in h]
        ax.bar(x - 0.4 + w * (i + 0.5), h, w, label=v, color=cmap(i % 10))
    ax.set_xticks(x)
    ax.set_xticklabels(scen, rotation=25, ha="right")
    ax.set_ylabel("position RMSE, m (after settle)")
    ax.set_yscale("log")
    ax.set_title(f"suite {suite.name}: mean over {len(suite.seeds)} seed(s)")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(Path(out_dir) / "rmse.png", dpi=110)
    plt.close(fig)
    names.append("rmse.png")
    specs = [c for c in suite.convergence
             if any(r["kind"] == "convergence" and r.get("name") == c.scenario_name and r["status"] == "ok"
                    and r.get("series") for r in results)]
    if specs:
        fig, axes = plt.subplots(len(specs), 1, figsize=(8, 4.2 * len(specs)), squeeze=False)
        for ax, c in zip(axes[:, 0], specs, strict=True):
            conv = [r for r in results if r["kind"] == "convergence" and r.get("name") == c.scenario_name
                    and r["status"] == "ok" and r.get("series")]
            for i, r in enumerate(conv):
                t = np.asarray(r["series"]["t_s"])
                e = np.asarray(r["series"]["e_norm_m"])
                ax.plot(t, e, color=cmap(i % 10), lw=1, label=r["controller"])
                f = r["fit"]
                tt = t[t >= f["t0_s"]]
                ax.plot(tt, f["alpha"] * np.exp(-f["beta"] * (tt - f["t0_s"])) + f["epsilon"],
                        color=cmap(i % 10), lw=1, ls="--")
            ax.axvline(c.step_time_s, color="k", lw=0.8, ls=":")
            ax.set_xlabel("t, s")
            ax.set_ylabel("|e_x|, m")
            ax.set_yscale("log")
            ax.set_title(f"{c.scenario_name}: error (solid) and fitted envelope (dashed)")
            ax.legend(fontsize=7, ncol=3)
            ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(Path(out_dir) / "convergence.png", dpi=110)
        plt.close(fig)
        names.append("convergence.png")
    return names


def _monte_carlo_chart(out_dir: Path, M, results: list[dict], plt) -> str:
    """``mc_<name>.png``: RMSE against each drawn parameter, one panel per parameter, one
    colour per controller; diverged flights as crosses on the top edge."""

    mine = [r for r in results if r["kind"] == "mc" and r.get("name") == M.name and r["status"] == "ok"]
    n = len(M.parameters)
    cols = n if n <= 3 else (2 if n == 4 else 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    cmap = plt.get_cmap("tab10")
    finite = [r["rmse_pos_m"] for r in mine if not r["diverged"] and _finite(r.get("rmse_pos_m"))
              and r["rmse_pos_m"] > 0]
    top = max(finite) * 2.0 if finite else 1.0
    for k, (p, ax) in enumerate(zip(M.parameters, axes.flat, strict=False)):
        for ci, v in enumerate(M.controllers):
            runs = [r for r in mine if r["controller"] == v.name]
            ok = [r for r in runs if not r["diverged"] and _finite(r.get("rmse_pos_m")) and r["rmse_pos_m"] > 0]
            bad = [r for r in runs if r not in ok]
            ax.scatter([r["params"][p.key] for r in ok], [r["rmse_pos_m"] for r in ok], s=12,
                       color=cmap(ci % 10), alpha=0.75, label=v.name if k == 0 else None)
            if bad:
                ax.scatter([r["params"][p.key] for r in bad], [top] * len(bad), marker="x", s=30,
                           color=cmap(ci % 10), label=f"{v.name} diverged" if k == 0 else None)
        if p.nominal is not None:
            ax.axvline(float(p.nominal), color="k", lw=0.8, ls=":")
        ax.set_xlabel(f"{p.key}\n{p.dist.describe()}", fontsize=8)
        ax.set_ylabel("position RMSE, m")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    fig.suptitle(f"Monte-Carlo {M.name}: {M.samples} samples of {M.scenario_name}", fontsize=10)
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    name = "mc_" + re.sub(r"[^A-Za-z0-9_.-]+", "_", M.name) + ".png"
    fig.savefig(out_dir / name, dpi=110)
    plt.close(fig)
    return name


def write_all(out_dir: Path, suite, results: list[dict], meta: dict) -> dict:
    """Summarize and write every output into ``out_dir`` (created). Returns the summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(suite, results)
    charts = write_charts(out_dir, suite, summary, results)
    write_json(out_dir / "results.json", suite, results, summary, meta)
    write_markdown(out_dir / "results.md", suite, summary, meta, charts)
    return summary
