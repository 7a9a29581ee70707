"""Monte-Carlo suites: scenario parameters drawn per flight from declared distributions.

A suite's ``[monte_carlo]`` table (or ``[[monte_carlo]]`` array, one entry per study)
names a base scenario, a number of samples, a seed and the parameters to draw::

    [monte_carlo]
    scenario = "step_force"           # a name / path, or an inline [monte_carlo.scenario] table
    samples = 200                     # flights per controller
    seed = 1                          # the study's seed
    controllers = ["geometric", "sanm"]   # default: the suite's
    duration_s = 10.0                 # default: the suite's duration_s, else the scenario's
    seed_per_sample = true            # each sample its own turbulence seed (false: the scenario's)

    [[monte_carlo.parameters]]
    key = "deviations.mass_scale"     # dotted path into the scenario table, [i] for a list element
    dist = "uniform"                  # uniform: low, high
    low = 0.8
    high = 1.3

    [[monte_carlo.parameters]]
    key = "disturbances.wind.mean_ned_m_s[0]"
    dist = "normal"                   # normal: mean, std; optional low, high (truncated)
    mean = 0.0
    std = 2.0

    [[monte_carlo.parameters]]
    key = "deviations.c_T_scale"
    dist = "log-uniform"              # log-uniform: 0 < low < high
    low = 0.8
    high = 1.1

    [[monte_carlo.parameters]]
    key = "disturbances.force.value_ned_N[2]"
    dist = "choice"                   # choice: values; optional weights
    values = [0.0, 1.0, 2.0]

Every controller flies every sample (paired samples: the controllers see the same
vehicles and disturbances). A flight's draws are applied to the scenario table as the
file has it and the result goes through the normal scenario loader
(:func:`sim_bridge.scenario.scenario_from_table`), so a drawn value outside a key's range
is refused by that loader with its own message.

Seeds (ours): sample ``i`` of a study with seed ``S`` draws parameter ``key`` from
``numpy.random.default_rng(SeedSequence(S, spawn_key=(i, crc32(key))))`` and takes its
turbulence seed from ``SeedSequence(S, spawn_key=(i,))``. The draws depend on the study
seed, the sample index and the key only: adding or reordering parameters leaves the
other parameters' draws unchanged, and no global random state is touched. The draws
are made once, where the suite is loaded, and travel to the workers as plain numbers,
so every backend flies the same flights.

Everything here but :func:`parse_monte_carlo` is pure (numpy only).
"""

from __future__ import annotations

import copy
import math
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sanm_companion.app.simulator import scenario_from_table
from sanm_companion.config.paths import resolve_config
from sanm_companion.config.validate import ConfigError, Table

__all__ = ["Distribution", "Parameter", "MonteCarloSpec", "parse_path", "format_path", "get_path",
           "apply_draws", "draw_sample", "sample_seed", "draw_all", "percentile", "wilson_interval",
           "parse_monte_carlo", "DISTRIBUTIONS", "MAX_SAMPLES", "WILSON_Z95"]

DISTRIBUTIONS = ("uniform", "normal", "log-uniform", "choice")
MAX_SAMPLES = 1_000_000
"""Largest ``samples`` accepted (a study of 10 000 flights is the use case)."""
MIN_TRUNCATED_MASS = 1e-3
"""A truncated normal must keep at least this share of the untruncated mass (rejection sampling)."""
MAX_REJECTIONS = 100_000
WILSON_Z95 = 1.959963984540054
"""Standard normal quantile for a two-sided 95 % interval."""

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_\-]*)((?:\[\d+\])*)$")


# ------------------------------------------------------------------------------------ paths
def parse_path(path: str) -> tuple[str | int, ...]:
    """Split a dotted path with indices into its parts.

    ``"disturbances.wind.mean_ned_m_s[0]"`` -> ``("disturbances", "wind", "mean_ned_m_s", 0)``.

    Raises:
        ValueError: for an empty path, an empty or malformed segment, or a bad index.
    """
    if not isinstance(path, str) or not path:
        raise ValueError("expected a dotted key such as 'deviations.mass_scale'")
    parts: list[str | int] = []
    for seg in path.split("."):
        m = _SEGMENT.match(seg)
        if m is None:
            raise ValueError(f"malformed key {path!r} (segment {seg!r}): expected names joined by '.', "
                             "list elements as [i], e.g. 'disturbances.wind.mean_ned_m_s[0]'")
        parts.append(m.group(1))
        parts += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return tuple(parts)


def format_path(parts: Sequence[str | int]) -> str:
    """The inverse of :func:`parse_path`."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def get_path(table: dict, parts: Sequence[str | int]) -> tuple[bool, Any]:
    """Look ``parts`` up in a parsed TOML table.

    Returns:
        ``(True, value)`` if the path exists; ``(False, None)`` if its last part is a
        table key missing from an existing or missing table (the key can be created);
    Raises:
        KeyError: with the reason, when the path cannot exist: an index into something
            that is not a list, an index past a list's end, an index into a list that the
            table does not have, or a name inside something that is not a table.
    """
    node: Any = table
    for k, p in enumerate(parts):
        here = format_path(parts[:k]) or "the top level"
        if isinstance(p, int):
            if node is None:
                raise KeyError(f"{format_path(parts[:k])} is not in the scenario, so it has no element [{p}]")
            if not isinstance(node, list):
                raise KeyError(f"{here} is not a list, it has no element [{p}]")
            if p >= len(node):
                raise KeyError(f"{here} has {len(node)} elements, no element [{p}]")
            node = node[p]
        else:
            if node is None:
                continue                      # a missing table: created with the key
            if not isinstance(node, dict):
                raise KeyError(f"{here} is not a table, it has no key {p!r}")
            node = node.get(p)
    if node is None:
        return False, None
    return True, node


def apply_draws(table: dict, draws: Sequence[tuple[str, float | int]]) -> dict:
    """A deep copy of ``table`` with each ``(path, value)`` of ``draws`` set.

    Missing tables on the way to a missing final key are created. The result is what
    the scenario loader reads; this function does not validate values.

    Raises:
        KeyError: if a path cannot exist in ``table`` (see :func:`get_path`).
    """
    out = copy.deepcopy(table)
    for path, value in draws:
        parts = parse_path(path)
        get_path(out, parts)                  # raises for a path that cannot exist
        node: Any = out
        for p in parts[:-1]:
            node = node[p] if isinstance(p, int) else node.setdefault(p, {})
        node[parts[-1]] = value
    return out


# ------------------------------------------------------------------------------------ draws
@dataclass(frozen=True)
class Distribution:
    """One declared distribution.

    Attributes:
        kind: ``"uniform"`` (low, high), ``"normal"`` (mean, std, optional truncation to
            [low, high]), ``"log-uniform"`` (low, high, both > 0) or ``"choice"`` (values,
            weights).
        low, high: bounds, in the key's unit (None where not used).
        mean, std: normal parameters, in the key's unit.
        values: the choice values (ints stay ints).
        weights: choice probabilities (normalized), or None for equal weights.
    """

    kind: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[float | int, ...] = ()
    weights: tuple[float, ...] | None = None

    def draw(self, rng: np.random.Generator) -> float | int:
        """One draw from ``rng`` (a ``numpy.random.Generator``)."""
        if self.kind == "uniform":
            assert self.low is not None and self.high is not None  # set for this kind (_distribution)
            return float(rng.uniform(self.low, self.high))
        if self.kind == "log-uniform":
            assert self.low is not None and self.high is not None  # set for this kind (_distribution)
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        if self.kind == "normal":
            assert self.mean is not None and self.std is not None  # set for this kind (_distribution)
            lo = -math.inf if self.low is None else self.low
            hi = math.inf if self.high is None else self.high
            for _ in range(MAX_REJECTIONS):
                x = float(rng.normal(self.mean, self.std))
                if lo <= x <= hi:
                    return x
            raise RuntimeError("truncated normal: no draw inside [low, high]")  # mass checked at parse
        if self.kind == "choice":
            i = int(rng.choice(len(self.values), p=None if self.weights is None else list(self.weights)))
            return self.values[i]
        raise ValueError(f"unknown distribution {self.kind!r}")

    def support(self) -> tuple[float, float]:
        """Smallest and largest value a draw can take (inf for an untruncated normal)."""
        if self.kind in ("uniform", "log-uniform"):
            assert self.low is not None and self.high is not None  # set for these kinds (_distribution)
            return float(self.low), float(self.high)
        if self.kind == "normal":
            return (-math.inf if self.low is None else self.low, math.inf if self.high is None else self.high)
        return float(min(self.values)), float(max(self.values))

    def describe(self) -> str:
        """Short text, e.g. ``uniform(0.8, 1.3)``."""
        if self.kind in ("uniform", "log-uniform"):
            return f"{self.kind}({self.low:g}, {self.high:g})"
        if self.kind == "normal":
            lo = "-inf" if self.low is None else f"{self.low:g}"
            hi = "inf" if self.high is None else f"{self.high:g}"
            t = "" if self.low is None and self.high is None else f" in [{lo}, {hi}]"
            return f"normal({self.mean:g}, {self.std:g}){t}"
        w = "" if self.weights is None else ", weights " + "/".join(f"{x:.3g}" for x in self.weights)
        return "choice(" + ", ".join(f"{v:g}" for v in self.values) + w + ")"


@dataclass(frozen=True)
class Parameter:
    """A drawn scenario key.

    Attributes:
        key: dotted path into the scenario table (``[i]`` for a list element).
        dist: its distribution.
        nominal: the scenario file's value, or None if the file does not set the key.
    """

    key: str
    dist: Distribution
    nominal: float | int | None


@dataclass(frozen=True)
class MonteCarloSpec:
    """One Monte-Carlo study of a suite.

    Attributes:
        name: the study's name (default: the base scenario's name).
        scenario: path of the base scenario file, or None for an inline one.
        scenario_data: the base scenario's table as parsed (the file's, or the inline one):
            the jobs carry it, so a worker does not need the file.
        scenario_file: the file errors name (the scenario file, or the suite file for an
            inline scenario).
        scenario_prefix: dotted key of an inline scenario inside the suite file ("" for a file).
        scenario_name: the base scenario's name.
        samples: number of samples; each controller flies each.
        seed: the study's seed.
        controllers: variants flown.
        duration_s: flight time, s.
        parameters: the drawn keys, in declaration order.
        seed_per_sample: each sample its own turbulence seed (else the scenario's).
        base_seed: the base scenario's own seed.
        draws: per sample, the ``(key, value)`` pairs drawn (in parameter order).
        seeds: per sample, the scenario seed the flights use.
    """

    name: str
    scenario: Path | None
    scenario_data: dict | None
    scenario_file: str
    scenario_prefix: str
    scenario_name: str
    samples: int
    seed: int
    controllers: tuple
    duration_s: float
    parameters: tuple[Parameter, ...]
    seed_per_sample: bool
    base_seed: int
    draws: tuple[tuple[tuple[str, float | int], ...], ...]
    seeds: tuple[int, ...]


def _key_stream(key: str) -> int:
    return zlib.crc32(key.encode("utf-8"))


def draw_sample(seed: int, sample: int, parameters: Sequence[Parameter]) -> tuple[tuple[str, float | int], ...]:
    """The draws of sample ``sample`` of a study seeded ``seed``: ``((key, value), ...)``.

    Each key has its own ``numpy.random.Generator`` on
    ``SeedSequence(seed, spawn_key=(sample, crc32(key)))``.
    """
    out = []
    for p in parameters:
        rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(sample), _key_stream(p.key))))
        out.append((p.key, p.dist.draw(rng)))
    return tuple(out)


def sample_seed(seed: int, sample: int) -> int:
    """The turbulence seed of sample ``sample``: 31 bits of ``SeedSequence(seed, spawn_key=(sample,))``."""
    word = np.random.SeedSequence(int(seed), spawn_key=(int(sample),)).generate_state(1, np.uint32)[0]
    return int(word) & 0x7FFFFFFF


def draw_all(seed: int, samples: int, parameters: Sequence[Parameter]):
    """Every sample's draws, as :func:`draw_sample` gives them (tuple of ``samples`` tuples)."""
    return tuple(draw_sample(seed, i, parameters) for i in range(int(samples)))


# ------------------------------------------------------------------------------- statistics
def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0..100) with linear interpolation between order statistics
    (NumPy's default, Hyndman & Fan type 7), where ``inf`` stands for a flight that diverged.

    A percentile that interpolates towards an infinite value is infinite. NaN for no values.
    """
    x = np.sort(np.asarray(values, dtype=float))
    if x.size == 0:
        return math.nan
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile must be in [0, 100], got {q!r}")
    h = (x.size - 1) * q / 100.0
    lo = int(math.floor(h))
    hi = min(lo + 1, x.size - 1)
    frac = h - lo
    if math.isinf(x[lo]) or (frac > 0.0 and math.isinf(x[hi])):
        return math.inf
    return float(x[lo] + frac * (x[hi] - x[lo])) if frac > 0.0 else float(x[lo])


def wilson_interval(k: int, n: int, z: float = WILSON_Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``k / n`` (Wilson 1927).

    Args:
        k: events (0 <= k <= n). n: trials (> 0). z: normal quantile (1.96: 95 %).

    Returns:
        ``(low, high)``, both in [0, 1].
    """
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    den = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, centre - half)      # exact at the ends (rounding aside)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


# ---------------------------------------------------------------------------------- parsing
def _normal_mass(mean: float, std: float, lo: float, hi: float) -> float:
    def cdf(x):
        if not math.isfinite(x):
            return 1.0 if x > 0 else 0.0
        return 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))
    return cdf(hi) - cdf(lo)


def _distribution(p: Table) -> Distribution:
    kind = p.str("dist", choices=DISTRIBUTIONS)
    low: float | None  # None: a normal not truncated on that side
    high: float | None
    if kind in ("uniform", "log-uniform"):
        lo_open = kind == "log-uniform"
        low = p.float("low", lo=0.0 if lo_open else None, lo_open=lo_open)
        high = p.float("high")
        if not high > low:
            raise p.error("high", f"must be > low = {low:g}, got {high:g}")
        return Distribution(kind, low=low, high=high)
    if kind == "normal":
        mean = p.float("mean")
        std = p.float("std", lo=0.0, lo_open=True)
        low = p.float("low") if p.has("low") else None
        high = p.float("high") if p.has("high") else None
        if low is not None and high is not None and not high > low:
            raise p.error("high", f"must be > low = {low:g}, got {high:g}")
        mass = _normal_mass(mean, std, -math.inf if low is None else low, math.inf if high is None else high)
        if mass < MIN_TRUNCATED_MASS:
            raise p.error("low" if low is not None else "high",
                          f"the truncation keeps {mass:.2g} of the normal's mass (at least "
                          f"{MIN_TRUNCATED_MASS:g} needed)")
        return Distribution(kind, low=low, high=high, mean=mean, std=std)
    values = p.raw("values")
    if not isinstance(values, list) or not values:
        raise p.error("values", "expected a non-empty list of numbers")
    for i, v in enumerate(values):
        if not _is_number(v) or not math.isfinite(v):
            raise p.error(f"values[{i}]", f"expected a finite number, got {v!r}")
    weights = None
    if p.has("weights"):
        w = p.vector("weights", len(values), lo=0.0)
        if not w.sum() > 0.0:
            raise p.error("weights", "must not all be zero")
        weights = tuple(float(x) for x in w / w.sum())
    return Distribution(kind, values=tuple(values), weights=weights)


_REFUSED_KEYS = {"seed": "the flights' seeds come from the study's seed (seed_per_sample)",
                 "name": "not a number", "vehicle": "not a number", "description": "not a number"}


def _parameter(p: Table, base: dict, base_label: str) -> Parameter:
    key = p.str("key")
    try:
        parts = parse_path(key)
    except ValueError as exc:
        raise p.error("key", str(exc)) from None
    if parts[0] in _REFUSED_KEYS and len(parts) == 1:
        raise p.error("key", f"{key!r} cannot be drawn: {_REFUSED_KEYS[parts[0]]}")
    try:
        exists, value = get_path(base, parts)
    except KeyError as exc:
        raise p.error("key", f"{key!r} does not exist in scenario {base_label}: {exc.args[0]}") from None
    if exists:
        if isinstance(value, list):
            raise p.error("key", f"{key!r} is a list of {len(value)} in scenario {base_label}: draw one "
                          f"element, e.g. '{key}[0]'")
        if isinstance(value, dict):
            raise p.error("key", f"{key!r} is a table in scenario {base_label}, not a number")
        if not _is_number(value):
            raise p.error("key", f"{key!r} is not numeric in scenario {base_label} "
                          f"(it is {type(value).__name__} {value!r})")
    dist = _distribution(p)
    p.done()
    return Parameter(key, dist, value if exists else None)


def parse_monte_carlo(m: Table, controllers: tuple, duration: float | None, here: Path, suite_path: Path,
                      variants_of) -> MonteCarloSpec:
    """Read one ``[monte_carlo]`` table of a suite and check it against the scenario loader.

    Before anything flies, for every parameter the scenario is loaded with the parameter
    at each end of its distribution's support (for an untruncated normal: its smallest and
    largest draw), the other keys as the file has them, at every value of a ``choice``, and
    once with sample 0's draws together: a key the scenario format does not have, a
    support reaching outside a key's range, or a value of the wrong type is refused here
    with the loader's message. Every flight's table goes through the loader again in the
    worker (checks that involve two keys, e.g. ``settle_s < duration_s``, are only
    complete there: such a flight is reported as failed with the loader's message).

    Args:
        m: the table. controllers: the suite's variants (default). duration: the suite's
        ``duration_s`` or None. here: folder relative references resolve against.
        suite_path: the suite file. variants_of: ``(table, key, default) -> variants``.

    Raises:
        ConfigError: naming the suite file and the key at fault.
    """

    if isinstance(m.raw("scenario"), dict):
        st = m.section("scenario")
        base_data, base_file, base_prefix = st.data, m.file, st.prefix
        base_path = None
    else:
        ref = m.str("scenario")
        base_path = Path(resolve_config(ref, "scenarios", here))
        try:
            bt = Table.load(base_path)
        except ConfigError as exc:
            raise m.error("scenario", f"referenced scenario refused: {exc}") from None
        base_data, base_file, base_prefix = bt.data, str(base_path), ""

    def load(data):
        return scenario_from_table(Table(data, base_file, base_prefix),
                                   Path(base_file) if base_path is not None else Path(suite_path))

    try:
        base = load(copy.deepcopy(base_data))
    except ConfigError as exc:
        raise m.error("scenario", f"referenced scenario refused: {exc}") from None
    name = m.str("name", base.name)
    samples = m.int("samples", lo=1, hi=MAX_SAMPLES)
    seed = m.int("seed", 0, lo=0, hi=2 ** 63 - 1)
    cctrl = variants_of(m, "controllers", controllers)
    dur = duration if duration is not None else base.duration_s
    dur = m.float("duration_s", dur, lo=0.0, lo_open=True, hi=86400.0)
    if base.settle_s >= dur:
        raise m.error("duration_s", f"{dur:g} s is not longer than scenario {base.name!r}'s settle_s = "
                      f"{base.settle_s:g} s")
    per_sample = m.bool("seed_per_sample", True)
    label = repr(base.name)
    ptabs = m.sections("parameters")
    if not ptabs:
        raise m.error("parameters", "expected at least one [[...parameters]] entry")
    plist: list[Parameter] = []
    for pt in ptabs:
        par = _parameter(pt, base_data, label)
        if par.key in {q.key for q in plist}:
            raise pt.error("key", f"{par.key!r} is drawn twice")
        plist.append(par)
    m.done()
    params = tuple(plist)
    draws = draw_all(seed, samples, params)
    seeds = tuple(sample_seed(seed, i) if per_sample else base.seed for i in range(samples))

    # the loader's verdict before anything flies: each parameter alone at both ends of its
    # distribution's support (where the support is unbounded: its smallest and largest draw),
    # every value of a choice, then sample 0's draws together
    checks: list[tuple[str, str, tuple]] = []
    for k, (par, pt) in enumerate(zip(params, ptabs, strict=True)):
        vals = [d[k][1] for d in draws]
        if par.dist.kind == "choice":
            cand = [(f"choice value {v!r}", v) for v in dict.fromkeys(par.dist.values)]
        else:
            lo, hi = par.dist.support()
            i_lo, i_hi = int(np.argmin(vals)), int(np.argmax(vals))
            cand = [(f"the distribution's lower end {lo:g}", lo) if math.isfinite(lo)
                    else (f"the smallest draw {vals[i_lo]!r} (sample {i_lo})", vals[i_lo]),
                    (f"the distribution's upper end {hi:g}", hi) if math.isfinite(hi)
                    else (f"the largest draw {vals[i_hi]!r} (sample {i_hi})", vals[i_hi])]
        for what, v in cand:
            checks.append((pt.key_path("key"), f"{par.key}: {what}", ((par.key, v),)))
    checks.append((m.key_path("parameters"), "sample 0's draws " + ", ".join(f"{k} = {v!r}" for k, v in draws[0]),
                   draws[0]))
    for where, what, dr in checks:
        try:
            load(apply_draws(base_data, dr))
        except ConfigError as exc:
            raise ConfigError(m.file, where, f"{what} refused by the scenario loader: {exc}") from None
    return MonteCarloSpec(name=name, scenario=base_path, scenario_data=base_data,
                          scenario_file=base_file, scenario_prefix=base_prefix, scenario_name=base.name,
                          samples=samples, seed=seed,
                          controllers=cctrl, duration_s=dur, parameters=params, seed_per_sample=per_sample,
                          base_seed=base.seed, draws=draws, seeds=seeds)
