"""A recording closed loop for the evaluation: time series, state noise, weight norms.

``sanm_companion.app.sim_loop.run_scenario`` returns summary metrics only. The
convergence fit needs the position-error time series and the long run needs state noise
and the largest network-weight norms, so this module flies the same loop
(same rates, same actuator delay handling, same divergence stop, same metrics module)
and records them. ``tests/app/test_eval.py`` checks that, without noise, it reproduces
``run_scenario``'s metrics.

State noise (``StateNoise``) is added to what the controller sees, never to the vehicle:
white Gaussian per control step on x, v, Omega, and an attitude perturbation
``R exp(hat(d))`` with ``d`` a Gaussian body-frame rotation vector. It is drawn from
``np.random.default_rng(noise_seed)``. Position errors recorded and scored are the TRUE
ones (``x - x_d`` from the vehicle's truth), so noise shows up only through control.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sanm_companion.metrics import TrackingMetrics, attitude_angle_rad, tracking_metrics

__all__ = ["RecordedRun", "fly_recorded", "rotation_exp"]


def rotation_exp(d: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation matrix ``exp(hat(d))`` of a rotation vector ``d`` (3,), rad."""
    th = math.sqrt(float(d @ d))
    K = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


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
        noise: ``sanm_companion.eval.suite.StateNoise`` or None.
        noise_seed: seed of the state noise generator.
        diverge_pos_err_m: stop as diverged beyond this TRUE position error norm, m.
        estimate_every: evaluate the estimates (for their extremes) every this many steps.
    """
    from sanm_companion.core.controller import make_controller
    from sanm_companion.core.errors import ControlInputError
    from sim_bridge.vehicle import JSBSimQuad

    ctrl = make_controller(law, cfg, scenario.nominal, J_known=scenario.J_known)
    st = ctrl.initial_state()
    traj = scenario.trajectory
    duration = float(scenario.duration_s if duration_s is None else duration_s)
    n_sub = scenario.physics_steps_per_control
    delay_steps = scenario.actuator_delay_steps
    n_ctrl = int(math.floor(duration * scenario.control_rate_hz + 1e-9)) + 1
    rng = np.random.default_rng(noise_seed)
    noisy = noise is not None and noise.any

    t_log = np.full(n_ctrl, np.nan)
    e_log = np.full((n_ctrl, 3), np.nan)
    R_log = np.empty((n_ctrl, 3, 3))
    Rc_log = np.empty((n_ctrl, 3, 3))
    sat_log = np.zeros(n_ctrl, dtype=bool)
    max_wx = max_wr = 0.0
    row_wx = np.zeros(3)
    row_wr = np.zeros(3)
    ext_max: dict[str, np.ndarray] = {}
    ext_min: dict[str, np.ndarray] = {}

    def track(est):
        for key, v in est.items():
            a = np.atleast_1d(np.asarray(v, dtype=float))
            if key in ext_max:
                np.maximum(ext_max[key], np.abs(a), out=ext_max[key])
                np.minimum(ext_min[key], a, out=ext_min[key])
            else:
                ext_max[key] = np.abs(a).copy()
                ext_min[key] = a.copy()

    vehicle = JSBSimQuad(scenario.vehicle, scenario.disturbances,
                         physics_rate_hz=scenario.physics_rate_hz, seed=scenario.seed,
                         initial_position_ned_m=scenario.initial_position_ned_m,
                         initial_yaw_rad=scenario.initial_yaw_rad, on_ground=False)
    diverged_reason = ""
    k = 0
    i_phys = 0
    try:
        vehicle.start()
        pending: deque = deque()
        current = None
        while k < n_ctrl:
            truth = vehicle.truth()
            meas = truth.as_state()
            ref = traj.sample(meas.t_s)
            seen = meas
            if noisy:
                seen = replace(
                    meas,
                    x_ned_m=meas.x_ned_m + noise.position_m * rng.standard_normal(3),
                    v_ned_m_s=meas.v_ned_m_s + noise.velocity_m_s * rng.standard_normal(3),
                    R=meas.R @ rotation_exp(noise.attitude_rad * rng.standard_normal(3)),
                    Omega_frd_rad_s=meas.Omega_frd_rad_s + noise.rate_rad_s * rng.standard_normal(3))
            try:
                st, out = ctrl.step(st, seen, ref)
            except ControlInputError as exc:
                diverged_reason = f"controller refused its input at t = {meas.t_s:.3f} s: {exc}"
                break
            e_x = np.asarray(meas.x_ned_m, dtype=float) - np.asarray(ref.x_ned_m, dtype=float)
            t_log[k] = meas.t_s
            e_log[k] = e_x
            R_log[k] = meas.R
            Rc_log[k] = out.R_c
            sat_log[k] = out.saturated
            rx = np.linalg.norm(st.W_x, axis=1)
            rr = np.linalg.norm(st.W_R, axis=1)
            np.maximum(row_wx, rx, out=row_wx)
            np.maximum(row_wr, rr, out=row_wr)
            max_wx = max(max_wx, float(math.sqrt(rx @ rx)))
            max_wr = max(max_wr, float(math.sqrt(rr @ rr)))
            if k % estimate_every == 0:
                track(ctrl.estimates(st))
            k += 1
            e_norm = math.sqrt(float(e_x @ e_x))
            if not e_norm <= diverge_pos_err_m:
                diverged_reason = (f"position error {e_norm:.3g} m exceeded {diverge_pos_err_m:g} m "
                                   f"at t = {meas.t_s:.3f} s")
                break
            if k >= n_ctrl:
                break
            cmd = out.motor_cmd
            if delay_steps == 0:
                vehicle.step(cmd, n_sub)
                i_phys += n_sub
                continue
            pending.append((i_phys + delay_steps, cmd))
            if current is None:
                current = cmd
            end = i_phys + n_sub
            while i_phys < end:
                while pending and pending[0][0] <= i_phys:
                    current = pending.popleft()[1]
                nxt = pending[0][0] if pending else end
                n = min(end, max(nxt, i_phys + 1)) - i_phys
                vehicle.step(current, n)
                i_phys += n
    finally:
        vehicle.close()

    final = ctrl.estimates(st)
    track(final)
    att = attitude_angle_rad(R_log[:k], Rc_log[:k])
    m = tracking_metrics(t_log[:k], e_log[:k], att, sat_log[:k], t_from_s=scenario.settle_s)
    return RecordedRun(
        t_s=t_log[:k].copy(), e_x_m=e_log[:k].copy(), metrics=m, diverged_reason=diverged_reason,
        max_norm_W_x=max_wx, max_norm_W_R=max_wr,
        max_row_norm_W_x=row_wx.tolist(), max_row_norm_W_R=row_wr.tolist(),
        max_abs_estimates={key: v.tolist() for key, v in ext_max.items()},
        min_estimates={key: v.tolist() for key, v in ext_min.items()},
        final_estimates={key: np.atleast_1d(np.asarray(v, dtype=float)).tolist()
                         for key, v in final.items()},
        sim_time_s=float(t_log[k - 1]) if k else 0.0)
