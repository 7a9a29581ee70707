"""A recording closed loop for the evaluation: time series, state noise, weight norms.

The loop itself is ``sanm_companion.app.sim_loop.run_scenario`` (same rates, actuator
delay, divergence checks and metrics); this module adds, through its ``measure`` and
``observer`` hooks, what the evaluation needs beyond the summary: the position-error time
series (convergence fit), state noise and the extremes of the weights and estimates
(long run).

State noise (``StateNoise``) is added to what the controller sees, never to the vehicle:
white Gaussian per control step on x, v, Omega, and an attitude perturbation
``R exp(hat(d))`` with ``d`` a Gaussian body-frame rotation vector. It is drawn from
``np.random.default_rng(noise_seed)``. Position errors recorded and scored are the TRUE
ones (``x - x_d`` from the vehicle's truth), so noise shows up only through control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sanm_companion.app.sim_loop import run_scenario
from sanm_companion.core.controller import make_controller
from sanm_companion.metrics import TrackingMetrics

__all__ = ["RecordedRun", "fly_recorded"]


@dataclass(frozen=True)
class RecordedRun:
    """One recorded flight.

    Attributes:
        t_s: control sample times, s, (N,).
        e_x_m: true position error ``x - x_d``, NED, m, (N, 3).
        metrics: :class:`TrackingMetrics` after the scenario's ``settle_s``.
        diverged_reason: "" or why the run stopped early.
        max_norm_W_x, max_norm_W_R: largest Frobenius norm of the weight matrices over the
            flight (0 for the baselines).
        max_row_norm_W_x, max_row_norm_W_R: largest norm of one axis' weight vector (a row)
            over the flight, per axis, (3,) lists: what the projection bounds ``r_w_x``,
            ``r_w_R`` limit.
        max_abs_estimates: largest absolute value over the flight, per estimate key
            (``m_bar_kg``, ``J_bar_kg_m2``, ``phi_x_bar_m_s2``, ``phi_R_bar_rad_s2``), per axis, lists.
        min_estimates: smallest value per estimate key and axis, lists.
        final_estimates: estimates at the end, lists.
        sim_time_s: simulated time flown, s.
        estimate_bound_share: share of steps each estimate ended on a bound
            (``SimResult.estimate_bound_share``).
    """

    t_s: np.ndarray
    e_x_m: np.ndarray
    metrics: TrackingMetrics
    diverged_reason: str
    max_norm_W_x: float
    max_norm_W_R: float
    max_row_norm_W_x: list
    max_row_norm_W_R: list
    max_abs_estimates: dict
    min_estimates: dict
    final_estimates: dict
    sim_time_s: float
    estimate_bound_share: dict | None = None

    @property
    def diverged(self) -> bool:
        return bool(self.diverged_reason)


def fly_recorded(scenario, law: str, cfg, *, duration_s: float | None = None, noise=None,
                 noise_seed: int = 0, diverge_pos_err_m: float = 5.0,
                 estimate_every: int = 25) -> RecordedRun:
    """Fly ``scenario`` with ``law`` and settings ``cfg``, recording the error time series.

    Args:
        scenario: a ``sim_bridge.scenario.Scenario``.
        law: ``"geometric"``, ``"geometric-integral"`` or ``"sanm"``.
        cfg: ``ControllerConfig``.
        duration_s: fly this long instead of the scenario's duration, s.
        noise: ``sanm_companion.common.state_noise.StateNoise`` or None.
        noise_seed: seed of the state noise generator.
        diverge_pos_err_m: stop as diverged beyond this TRUE position error norm, m.
        estimate_every: sample the estimates (for their extremes) every this many steps.
    """

    rng = np.random.default_rng(noise_seed)

    def noisy(meas):
        x, v, R, w = noise.perturb(rng, meas.x_ned_m, meas.v_ned_m_s, meas.R, meas.Omega_frd_rad_s)
        return replace(meas, x_ned_m=x, v_ned_m_s=v, R=R, Omega_frd_rad_s=w)

    measure = noisy if noise is not None and noise.active else None

    # the same controller object run_scenario builds, to read its estimates
    ctrl = make_controller(law, cfg, scenario.nominal, J_known=scenario.J_known)
    t_rec: list[float] = []
    e_rec: list[np.ndarray] = []
    row_wx = np.zeros(3)
    row_wr = np.zeros(3)
    norms = [0.0, 0.0]
    ext_max: dict[str, np.ndarray] = {}
    ext_min: dict[str, np.ndarray] = {}
    last = {}

    def track(est):
        for key, v in est.items():
            a = np.atleast_1d(np.asarray(v, dtype=float))
            if key in ext_max:
                np.maximum(ext_max[key], np.abs(a), out=ext_max[key])
                np.minimum(ext_min[key], a, out=ext_min[key])
            else:
                ext_max[key] = np.abs(a).copy()
                ext_min[key] = a.copy()

    def observer(k, meas, ref, out, st):
        t_rec.append(meas.t_s)
        e_rec.append(meas.x_ned_m - ref.x_ned_m)
        rx = np.linalg.norm(st.W_x, axis=1)
        rr = np.linalg.norm(st.W_R, axis=1)
        np.maximum(row_wx, rx, out=row_wx)
        np.maximum(row_wr, rr, out=row_wr)
        norms[0] = max(norms[0], float(math.sqrt(rx @ rx)))
        norms[1] = max(norms[1], float(math.sqrt(rr @ rr)))
        last["st"], last["out"] = st, out
        if k % estimate_every == 0:
            track(ctrl.estimates(st, out))

    res = run_scenario(scenario, law, controller_config=cfg, diverge_pos_err_m=diverge_pos_err_m,
                       duration_s=duration_s, measure=measure, observer=observer, monitor="observe")
    final = ctrl.estimates(last["st"], last["out"]) if last else {}
    track(final)
    return RecordedRun(
        t_s=np.asarray(t_rec), e_x_m=np.asarray(e_rec).reshape(-1, 3), metrics=res.metrics,
        diverged_reason=res.diverged_reason, max_norm_W_x=norms[0], max_norm_W_R=norms[1],
        max_row_norm_W_x=row_wx.tolist(), max_row_norm_W_R=row_wr.tolist(),
        max_abs_estimates={key: v.tolist() for key, v in ext_max.items()},
        min_estimates={key: v.tolist() for key, v in ext_min.items()},
        final_estimates={key: np.atleast_1d(np.asarray(v, dtype=float)).tolist()
                         for key, v in final.items()},
        sim_time_s=res.sim_time_s, estimate_bound_share=res.estimate_bound_share)
