"""Convergence after a step disturbance: fit ``alpha e^(-beta t) + epsilon`` to the error envelope.

The paper claims near-exponential stability: the tracking error enters a ball of radius
epsilon at rate beta. After a step disturbance starting at ``t_step``:

1. the position error norm ``|e_x|(t)`` is taken from the step on;
2. the fit starts at the largest error within ``peak_window_s`` after the step (``t_0``,
   the peak), because the error first has to grow before it can decay (the window keeps
   a late turbulence excursion from being taken for the step's peak);
3. the envelope is the running maximum from the future, ``env(t) = max_{s >= t} |e_x|(s)``:
   monotone non-increasing, it rides on the peaks of an oscillating decay and equals
   ``|e_x|`` for a monotone one;
4. ``env(t_0 + tau) ~ alpha e^(-beta tau) + epsilon`` is fitted by least squares. For a
   fixed beta the model is linear in (alpha, epsilon), solved exactly with
   alpha, epsilon >= 0 (variable projection); beta is searched on a log grid, then refined
   by golden-section search between the grid neighbours of the best point.

numpy only (no scipy). Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["ExpFit", "fit_exp_decay", "error_envelope", "fit_step_response"]

_GRID = 240
_GOLDEN_ITERS = 60


@dataclass(frozen=True)
class ExpFit:
    """A fit ``y(tau) = alpha e^(-beta tau) + epsilon``.

    Attributes:
        alpha: initial excess over the ball, units of y (m for position errors).
        beta: decay rate, 1/s.
        epsilon: ultimate bound (ball radius), units of y.
        rms_residual: RMS of the fit residual, units of y.
        n_samples: samples fitted.
        t0_s: absolute time of tau = 0 (the peak), s (NaN for a bare fit).
        peak: y at tau = 0.
    """

    alpha: float
    beta: float
    epsilon: float
    rms_residual: float
    n_samples: int
    t0_s: float = math.nan
    peak: float = math.nan

    def as_dict(self) -> dict:
        """Plain dict."""
        return asdict(self)


def _solve(a: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """min |alpha a + eps 1 - y|^2 with alpha, eps >= 0. Returns (sse, alpha, eps)."""
    n = float(a.size)
    sa, saa, sy, say = float(a.sum()), float(a @ a), float(y.sum()), float(a @ y)
    syy = float(y @ y)
    det = saa * n - sa * sa
    cands = []
    if det > 1e-12 * max(saa * n, 1e-300):
        alpha = (say * n - sa * sy) / det
        eps = (saa * sy - sa * say) / det
        if alpha >= 0.0 and eps >= 0.0:
            cands.append((alpha, eps))
    if saa > 0.0:  # eps = 0
        cands.append((max(say / saa, 0.0), 0.0))
    cands.append((0.0, max(sy / n, 0.0)))  # alpha = 0
    best: tuple[float, float, float] | None = None
    for alpha, eps in cands:
        sse = syy + alpha * alpha * saa + eps * eps * n - 2 * alpha * say - 2 * eps * sy + 2 * alpha * eps * sa
        if best is None or sse < best[0]:
            best = (max(sse, 0.0), alpha, eps)
    assert best is not None  # cands always holds the alpha = 0 candidate
    return best


def fit_exp_decay(tau_s: np.ndarray, y: np.ndarray, *, beta_min: float | None = None,
                  beta_max: float | None = None) -> ExpFit:
    """Least-squares fit of ``y = alpha e^(-beta tau) + epsilon`` with alpha, epsilon >= 0.

    Args:
        tau_s: sample times from the start of the decay, s, (N,), increasing, N >= 5.
        y: values (e.g. an error envelope, m), (N,), finite.
        beta_min, beta_max: search range of beta, 1/s; default ``0.1 / span`` to
            ``0.5 / (smallest sample spacing)``.

    Returns:
        :class:`ExpFit` (``t0_s`` and ``peak`` NaN).

    Raises:
        ValueError: fewer than 5 samples, non-finite values, or times not increasing.
    """
    tau = np.asarray(tau_s, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if tau.shape != y.shape or tau.size < 5:
        raise ValueError(f"need at least 5 samples of equal length, got {tau.size} times, {y.size} values")
    if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(y))):
        raise ValueError("times and values must be finite")
    d = np.diff(tau)
    if not np.all(d > 0):
        raise ValueError("times must be strictly increasing")
    tau = tau - tau[0]
    span = float(tau[-1])
    lo = beta_min if beta_min is not None else 0.1 / span
    hi = beta_max if beta_max is not None else 0.5 / float(d.min())
    if not 0.0 < lo < hi:
        raise ValueError(f"bad beta range [{lo}, {hi}]")
    logs = np.linspace(math.log(lo), math.log(hi), _GRID)

    def sse(lb: float):
        return _solve(np.exp(-math.exp(lb) * tau), y)

    vals = [sse(lb)[0] for lb in logs]
    i = int(np.argmin(vals))
    a, b = logs[max(i - 1, 0)], logs[min(i + 1, _GRID - 1)]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, dd = b - g * (b - a), a + g * (b - a)
    fc, fd = sse(c)[0], sse(dd)[0]
    for _ in range(_GOLDEN_ITERS):
        if fc < fd:
            b, dd, fd = dd, c, fc
            c = b - g * (b - a)
            fc = sse(c)[0]
        else:
            a, c, fc = c, dd, fd
            dd = a + g * (b - a)
            fd = sse(dd)[0]
    cands = [(vals[i], logs[i]), (fc, c), (fd, dd)]
    lb = min(cands)[1]
    s, alpha, eps = sse(lb)
    return ExpFit(alpha=float(alpha), beta=float(math.exp(lb)), epsilon=float(eps),
                  rms_residual=math.sqrt(s / y.size), n_samples=int(y.size))


def error_envelope(t_s: np.ndarray, e_norm: np.ndarray, t_step_s: float,
                   peak_window_s: float = math.inf) -> tuple[np.ndarray, np.ndarray, float]:
    """The decaying envelope of an error norm after a step at ``t_step_s``.

    Args:
        t_s: sample times, s, (N,).
        e_norm: error norm, e.g. ``|e_x|`` in m, (N,).
        t_step_s: step time, s.
        peak_window_s: look for the peak in ``[t_step_s, t_step_s + peak_window_s]``, s.

    Returns:
        ``(tau_s, env, t0_s)``: times from the peak after the step, s; the running maximum
        from the future of ``e_norm`` from the peak on; the peak's absolute time, s.

    Raises:
        ValueError: if fewer than 5 samples follow the step.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    e = np.asarray(e_norm, dtype=float).reshape(-1)
    sel = np.flatnonzero(t >= t_step_s)
    if sel.size < 5:
        raise ValueError(f"fewer than 5 samples after the step at {t_step_s:g} s")
    win = sel[t[sel] <= t_step_s + peak_window_s]
    i0 = int(win[0] + np.argmax(e[win]))
    tt, ee = t[i0:], e[i0:]
    if tt.size < 5:
        raise ValueError("the error peaks fewer than 5 samples before the end")
    env = np.maximum.accumulate(ee[::-1])[::-1]
    return tt - tt[0], env, float(tt[0])


def fit_step_response(t_s: np.ndarray, e_x_m: np.ndarray, t_step_s: float,
                      peak_window_s: float = math.inf) -> ExpFit:
    """Fit ``alpha e^(-beta (t - t0)) + epsilon`` to the envelope of ``|e_x|`` after a step.

    Args:
        t_s: sample times, s, (N,).
        e_x_m: position errors, NED, m, (N, 3) (or norms, (N,)).
        t_step_s: when the step disturbance starts, s.
        peak_window_s: see :func:`error_envelope`, s.

    Returns:
        :class:`ExpFit` with ``t0_s`` the peak time and ``peak`` the peak error, m.
    """
    e = np.asarray(e_x_m, dtype=float)
    norm = np.linalg.norm(e, axis=1) if e.ndim == 2 else e.reshape(-1)
    tau, env, t0 = error_envelope(t_s, norm, t_step_s, peak_window_s)
    f = fit_exp_decay(tau, env)
    return ExpFit(f.alpha, f.beta, f.epsilon, f.rms_residual, f.n_samples, t0_s=t0, peak=float(env[0]))
