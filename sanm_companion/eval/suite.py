"""Suite files: which scenarios, controller variants and seeds an evaluation flies.

``configs/suites/*.toml`` (``default``, ``quick``), or any path::

    name = "default"
    description = "every shipped scenario x 9 controller variants x 3 seeds"
    scenarios = "all"                      # or a list of built-in names / paths
    disturbance_scenarios = ["step_force"] # subset of scenarios the targets are checked on
    controllers = ["geometric", "geometric-integral", "sanm", "sanm-n9"]
    seeds = 3                              # 3 -> scenario seed + 0, 1, 2; or a list [1, 5, 9]
    duration_s = 10.0                      # optional: fly this long instead of each scenario's
    reference = "geometric"                # optional: ratios in results.md are to this variant

    [[convergence]]                        # optional, repeatable: fit after a step disturbance
    scenario = "step_force"                # a name / path, or an inline [convergence.scenario] table
    controllers = ["geometric", "sanm"]    # default: the suite's controllers
    step_time_s = 4.0                      # default: the scenario's force step start_s
    duration_s = 30.0                      # default: the suite's duration_s or the scenario's
    peak_window_s = 3.0                    # the fit starts at the largest error this soon after the step
    tail_s = 5.0                           # tail_max_m = largest error over the last tail_s (no fit)

    attitude_scenarios = ["figure8_nowind"] # optional: SANM attitude RMSE <= the reference's here

    [delay_sweep]                          # optional: one scenario flown at several actuator delays
    scenario = "figure8_wind"
    delays_s = [0.0, 0.01, 0.02, 0.03, 0.04]
    controllers = ["geometric", "sanm", "sanm-pred"]   # default: the suite's
    check = "sanm-pred"                    # variant the delay targets are checked on
    check_through_s = 0.02                 # RMSE and saturation targets up to this delay
    seeds = 3                              # default: the suite's

    [long]                                 # optional: flown only with ``--long``
    duration_s = 600.0
    controllers = ["sanm"]
    seed = 11
    position_noise_m = 0.01                # white Gaussian state noise (1 sigma, per axis)
    velocity_noise_m_s = 0.02
    attitude_noise_rad = 0.005
    rate_noise_rad_s = 0.01
    [long.scenario]                        # an inline scenario (docs/scenarios.md format)
    ...

    [monte_carlo]                          # optional, or [[monte_carlo]]: scenario keys drawn per sample
    scenario = "step_force"                # a name / path, or an inline [monte_carlo.scenario] table
    samples = 200
    seed = 1
    [[monte_carlo.parameters]]
    key = "deviations.mass_scale"          # dotted path, [i] for a list element
    dist = "uniform"                       # uniform, normal, log-uniform, choice
    low = 0.8
    high = 1.3

    (``scenarios`` may be left out when the suite has a ``[monte_carlo]`` study;
    ``sanm_companion.eval.montecarlo`` documents the format.)

Relative paths are resolved against the suite file's folder first. Every refusal is a
:class:`~sanm_companion.config.validate.ConfigError` naming the suite file and key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from sanm_companion.app.simulator import list_builtin_scenarios, load_scenario, scenario_from_table
from sanm_companion.common.state_noise import StateNoise
from sanm_companion.config.paths import resolve_config
from sanm_companion.config.validate import ConfigError, Table
from sanm_companion.eval.montecarlo import parse_monte_carlo
from sanm_companion.eval.variants import Variant, parse_variant

__all__ = ["Suite", "ConvergenceSpec", "LongRunSpec", "DelaySweepSpec", "StateNoise", "load_suite",
           "suite_from_table"]

MAX_SEEDS = 100
MAX_LONG_DURATION_S = 86400.0


@dataclass(frozen=True)
class ConvergenceSpec:
    """One step-disturbance convergence fit.

    Attributes:
        scenario: path of the scenario flown, or None for an inline one.
        scenario_data: the inline ``scenario`` table as parsed, or None.
        scenario_file: the suite file (inline scenarios' errors and relative references).
        scenario_name: its name.
        controllers: variants fitted.
        step_time_s: when the step disturbance starts, s.
        duration_s: flight time, s.
        peak_window_s: the fit starts at the largest error this long after the step, s.
        tail_s: the fit-free ball ``tail_max_m`` is the largest error over this last part
            of the flight, s.
    """

    scenario: Path | None
    scenario_data: dict | None
    scenario_file: str
    scenario_name: str
    controllers: tuple[Variant, ...]
    step_time_s: float
    duration_s: float
    peak_window_s: float = 3.0
    tail_s: float = 5.0


@dataclass(frozen=True)
class LongRunSpec:
    """The long hover (``--long``).

    Attributes:
        scenario_data: the inline ``[long.scenario]`` table as parsed (re-validated in the
            worker, which builds the scenario itself).
        scenario_file: the suite file (for error messages and relative references).
        scenario_name: its name.
        duration_s: simulated time, s.
        controllers: variants flown.
        seed: seed of the turbulence and of the state noise.
        noise: state noise.
    """

    scenario_data: dict
    scenario_file: str
    scenario_name: str
    duration_s: float
    controllers: tuple[Variant, ...]
    seed: int
    noise: StateNoise


@dataclass(frozen=True)
class DelaySweepSpec:
    """One scenario flown at several actuator delays (``[delay_sweep]``).

    Attributes:
        scenario: the scenario file. scenario_name: its name.
        delays_s: the ``actuator_delay_s`` values flown, s, increasing.
        controllers: variants flown.
        seeds: seeds (as the suite's, see ``Suite.seed_mode``).
        check: the variant the delay targets are checked on.
        check_through_s: the RMSE and saturation targets apply up to this delay, s.
    """

    scenario: Path
    scenario_name: str
    delays_s: tuple[float, ...]
    controllers: tuple[Variant, ...]
    seeds: tuple[int, ...]
    check: str
    check_through_s: float


@dataclass(frozen=True)
class Suite:
    """A validated suite.

    Attributes:
        name, description, path: from the file.
        scenarios: scenario files, in order.
        scenario_names: their names (unique), in the same order.
        disturbance_scenarios: names the targets are checked on.
        controllers: variants, in order.
        seeds: seed offsets (``seeds = N``) or explicit seeds (a list): see ``seed_mode``.
        seed_mode: ``"offset"`` (added to each scenario's seed) or ``"absolute"``.
        duration_s: flight time override, s, or None.
        reference: variant the ratios are taken to.
        convergence: the convergence fits (possibly none).
        long: the long run, or None.
        attitude_scenarios: names where SANM's attitude RMSE is checked against the reference's.
        delay_sweep: the delay sweep, or None.
        monte_carlo: the Monte-Carlo studies (``sanm_companion.eval.montecarlo.MonteCarloSpec``),
            possibly none.
    """

    name: str
    description: str
    path: Path
    scenarios: tuple[Path, ...]
    scenario_names: tuple[str, ...]
    disturbance_scenarios: tuple[str, ...]
    controllers: tuple[Variant, ...]
    seeds: tuple[int, ...]
    seed_mode: str
    duration_s: float | None
    reference: str
    convergence: tuple[ConvergenceSpec, ...] = ()
    long: LongRunSpec | None = None
    attitude_scenarios: tuple[str, ...] = ()
    delay_sweep: DelaySweepSpec | None = None
    monte_carlo: tuple = ()

    def seed_for(self, scenario_seed: int, seed: int) -> int:
        """The seed a run uses: ``scenario_seed + seed`` (offset mode) or ``seed``."""
        return scenario_seed + seed if self.seed_mode == "offset" else seed


def load_suite(name_or_path: str | os.PathLike) -> Suite:
    """Load and validate a suite (built-in name such as ``"quick"``, or a path).

    Every scenario it names is loaded, so a bad reference is refused here, before
    anything is flown.

    Raises:
        ConfigError: naming the suite file and the key at fault.
    """
    p = resolve_config(name_or_path, "suites")
    return suite_from_table(Table.load(p), Path(p))


def _str_list(t: Table, key: str, default=None) -> list[str] | None:
    v = t.raw(key, default)
    if v is None:
        return None
    if not isinstance(v, list) or not v or not all(isinstance(s, str) and s for s in v):
        raise t.error(key, "expected a non-empty list of strings")
    return list(v)


def _variants(t: Table, key: str, default: tuple[Variant, ...] | None = None) -> tuple[Variant, ...]:
    names = _str_list(t, key, None)
    if names is None:
        if default is None:
            raise t.error(key, "required key is missing")
        return default
    out = []
    for i, n in enumerate(names):
        try:
            out.append(parse_variant(n))
        except ValueError as exc:
            raise t.error(f"{key}[{i}]", str(exc)) from None
    if len({v.name for v in out}) != len(out):
        raise t.error(key, "lists a controller twice")
    return tuple(out)


def _load_scenario_ref(t: Table, key: str, ref: str, here: Path):
    path = resolve_config(ref, "scenarios", here)
    try:
        return path, load_scenario(path)
    except ConfigError as exc:
        raise t.error(key, f"referenced scenario refused: {exc}") from None


def _step_time(scn) -> float | None:
    f = scn.disturbances.force_ned_N
    if f.kind in ("step", "constant") and f.start_s > 0.0:
        return float(f.start_s)
    return None


def _convergence(c: Table, controllers, duration, here: Path, path: Path) -> ConvergenceSpec:
    if isinstance(c.raw("scenario"), dict):
        st = c.section("scenario")
        cscn = scenario_from_table(Table(st.data, c.file, st.prefix), path)
        cpath, data = None, st.data
    else:
        cpath, cscn = _load_scenario_ref(c, "scenario", c.str("scenario"), here)
        data = None
    cctrl = _variants(c, "controllers", controllers)
    dur = duration if duration is not None else cscn.duration_s
    dur = c.float("duration_s", dur, lo=0.0, lo_open=True, hi=MAX_LONG_DURATION_S)
    default_step = _step_time(cscn)
    if c.has("step_time_s") or default_step is None:
        if not c.has("step_time_s"):
            raise c.error("step_time_s", f"required: scenario {cscn.name!r} has no force step to "
                          "take it from")
        step = c.float("step_time_s", lo=0.0, lo_open=True, hi=dur, hi_open=True)
    else:
        step = default_step
    if step >= dur:
        raise c.error("step_time_s", f"step at {step:g} s is not inside the {dur:g} s flight")
    window = c.float("peak_window_s", 3.0, lo=0.0, lo_open=True)
    tail = c.float("tail_s", 5.0, lo=0.0, lo_open=True)
    if tail >= dur - step:
        raise c.error("tail_s", f"{tail:g} s is not shorter than the {dur - step:g} s after the step")
    c.done()
    return ConvergenceSpec(cpath, data, c.file, cscn.name, cctrl, step, dur, window, tail)


def suite_from_table(t: Table, path: Path) -> Suite:
    """Build a :class:`Suite` from a parsed suite file; refuses unknown keys."""
    path = Path(path)
    here = path.resolve().parent
    name = t.str("name", path.stem)
    description = t.str("description", "")
    has_mc = t.has("monte_carlo")
    paths, names, loaded = _scenario_list(t, has_mc, here)
    dist = _named_scenarios(t, "disturbance_scenarios", loaded, names)
    controllers = _variants(t, "controllers")
    seeds, mode = _seeds(t)
    duration = t.float("duration_s", lo=0.0, lo_open=True, hi=MAX_LONG_DURATION_S) \
        if t.has("duration_s") else None
    if duration is not None:
        for n_, scn in loaded.items():
            if scn.settle_s >= duration:
                raise t.error("duration_s", f"{duration:g} s is not longer than scenario {n_!r}'s "
                              f"settle_s = {scn.settle_s:g} s")
    reference = t.str("reference", "geometric")
    if reference not in {v.name for v in controllers}:
        raise t.error("reference", f"{reference!r} is not one of the suite's controllers")
    monte_carlo = _monte_carlo_studies(t, controllers, duration, here, path) if has_mc else []
    convergence = _convergences(t, controllers, duration, here, path)
    att = _named_scenarios(t, "attitude_scenarios", loaded, names)
    sweep = _delay_sweep(t, controllers, seeds, mode, here) if t.has("delay_sweep") else None
    long = _long_run(t, path) if t.has("long") else None
    t.done()
    return Suite(name=name, description=description, path=path, scenarios=tuple(paths),
                 scenario_names=tuple(names), disturbance_scenarios=tuple(dist),
                 controllers=controllers, seeds=seeds, seed_mode=mode, duration_s=duration,
                 reference=reference, convergence=tuple(convergence), long=long,
                 attitude_scenarios=tuple(att), delay_sweep=sweep, monte_carlo=tuple(monte_carlo))


def _scenario_list(t: Table, has_mc: bool, here: Path) -> tuple[list, list, dict]:
    """``scenarios`` (a list, "all", or absent in a Monte-Carlo-only suite): their paths,
    names and loaded scenarios by name; a name twice is refused."""

    raw = t.raw("scenarios", None) if has_mc else t.raw("scenarios")
    refs: list[str] | None
    if raw is None:                       # a Monte-Carlo-only suite
        refs, keys = [], []
    elif raw == "all":
        refs = list_builtin_scenarios()
        keys = [f"scenarios ('all': {r})" for r in refs]
    else:
        refs = _str_list(t, "scenarios")
        assert refs is not None  # "scenarios" is present: _str_list returns None only for an absent key
        keys = [f"scenarios[{i}]" for i in range(len(refs))]
    paths, names, loaded = [], [], {}
    for key, ref in zip(keys, refs, strict=True):
        p, scn = _load_scenario_ref(t, key, ref, here)
        if scn.name in loaded:
            raise t.error(key, f"scenario name {scn.name!r} appears twice")
        paths.append(p)
        names.append(scn.name)
        loaded[scn.name] = scn
    return paths, names, loaded


def _named_scenarios(t: Table, key: str, loaded: dict, names: list) -> list:
    """An optional list of the suite's scenario names (``disturbance_scenarios``, ...)."""
    chosen = _str_list(t, key, []) if t.has(key) else []
    assert chosen is not None  # _str_list returns None only for an absent key with default None
    for i, d in enumerate(chosen):
        if d not in loaded:
            raise t.error(f"{key}[{i}]", f"{d!r} is not one of the suite's scenarios "
                          f"({', '.join(names)})")
    return chosen


def _seeds(t: Table) -> tuple[tuple, str]:
    """``seeds``: a count (offsets to each scenario's seed) or a list of absolute seeds."""
    seeds_raw = t.raw("seeds", 1)
    if isinstance(seeds_raw, bool):
        raise t.error("seeds", "expected a count or a list of integers")
    if isinstance(seeds_raw, int):
        n = t.int("seeds", 1, lo=1, hi=MAX_SEEDS)
        return tuple(range(n)), "offset"
    if isinstance(seeds_raw, list) and seeds_raw and all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2 ** 31 for s in seeds_raw):
        if len(set(seeds_raw)) != len(seeds_raw) or len(seeds_raw) > MAX_SEEDS:
            raise t.error("seeds", f"expected at most {MAX_SEEDS} distinct seeds")
        return tuple(seeds_raw), "absolute"
    raise t.error("seeds", f"expected a count 1..{MAX_SEEDS} or a list of integers in [0, 2^31)")


def _monte_carlo_studies(t: Table, controllers, duration, here: Path, path: Path) -> list:
    """The ``[monte_carlo]`` table or ``[[monte_carlo]]`` entries; a name twice is refused."""

    monte_carlo: list = []
    entries = [t.section("monte_carlo")] if isinstance(t.raw("monte_carlo"), dict) \
        else t.sections("monte_carlo")
    if not entries:
        raise t.error("monte_carlo", "expected a [monte_carlo] table or [[monte_carlo]] entries")
    for m in entries:
        spec = parse_monte_carlo(m, controllers, duration, here, path, _variants)
        if spec.name in {x.name for x in monte_carlo}:
            raise m.error("name", f"Monte-Carlo study {spec.name!r} appears twice (give each a name)")
        monte_carlo.append(spec)
    return monte_carlo


def _convergences(t: Table, controllers, duration, here: Path, path: Path) -> list:
    """The optional ``convergence`` fits; a scenario fitted twice is refused."""
    convergence: list = []
    if t.has("convergence"):
        entries = [t.section("convergence")] if isinstance(t.raw("convergence"), dict) \
            else t.sections("convergence")
        for c in entries:
            spec = _convergence(c, controllers, duration, here, path)
            if spec.scenario_name in {x.scenario_name for x in convergence}:
                raise c.error("scenario", f"scenario name {spec.scenario_name!r} is fitted twice")
            convergence.append(spec)
    return convergence


def _delay_sweep(t: Table, controllers, seeds: tuple, mode: str, here: Path) -> DelaySweepSpec:
    """The ``[delay_sweep]`` section."""
    dt_ = t.section("delay_sweep")
    dpath, dscn = _load_scenario_ref(dt_, "scenario", dt_.str("scenario"), here)
    delays = dt_.vector("delays_s", None, lo=0.0, hi=0.5)
    if len(delays) == 0 or any(b <= a for a, b in zip(delays, delays[1:], strict=False)):
        raise dt_.error("delays_s", "expected a non-empty, increasing list of delays in s")
    dctrl = _variants(dt_, "controllers", controllers)
    check = dt_.str("check", "sanm-pred" if "sanm-pred" in {v.name for v in dctrl} else "sanm")
    if check not in {v.name for v in dctrl}:
        raise dt_.error("check", f"{check!r} is not one of the sweep's controllers")
    through = dt_.float("check_through_s", 0.02, lo=0.0)
    if dt_.has("seeds"):
        n = dt_.int("seeds", 1, lo=1, hi=MAX_SEEDS)
        dseeds = tuple(range(n)) if mode == "offset" else tuple(seeds[:n])
    else:
        dseeds = seeds
    dt_.done()
    return DelaySweepSpec(Path(dpath), dscn.name, tuple(float(d) for d in delays), dctrl, dseeds,
                          check, through)


def _long_run(t: Table, path: Path) -> LongRunSpec:
    """The ``[long]`` section; its scenario is validated now (the worker re-parses it)."""

    lt = t.section("long")
    ldur = lt.float("duration_s", 600.0, lo=0.0, lo_open=True, hi=MAX_LONG_DURATION_S)
    lctrl = _variants(lt, "controllers", (parse_variant("sanm"),))
    lseed = lt.int("seed", 0, lo=0, hi=2 ** 31 - 1)
    noise = StateNoise(
        position_m=lt.float("position_noise_m", 0.0, lo=0.0, hi=1.0),
        velocity_m_s=lt.float("velocity_noise_m_s", 0.0, lo=0.0, hi=10.0),
        attitude_rad=lt.float("attitude_noise_rad", 0.0, lo=0.0, hi=0.5),
        rate_rad_s=lt.float("rate_noise_rad_s", 0.0, lo=0.0, hi=10.0),
    )
    st = lt.section("scenario")
    try:  # validate now; the worker re-parses the same table
        lscn = scenario_from_table(Table(st.data, t.file, st.prefix), path)
    except ConfigError as exc:
        raise exc from None
    lt.done()
    return LongRunSpec(st.data, t.file, lscn.name, ldur, lctrl, lseed, noise)
