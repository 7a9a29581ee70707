"""The in-process closed loop: a scenario's JSBSim vehicle flown by one controller, no MAVLink.

``run_scenario`` is what ``sanm-companion sim``, the tests and the evaluation suite fly:

* the vehicle integrates at ``physics_rate_hz``; the controller runs every
  ``physics_rate_hz / control_rate_hz`` physics steps on the TRUE state
  (``JSBSimQuad.state()``: the numbers of ``truth().as_state()``; the full ``truth()``
  is read only when logging, and once at the end), so dt is measured from the
  vehicle's timestamps;
* each command reaches the rotors ``actuator_delay_s`` later (rounded to whole physics
  steps), on top of the vehicle's own input latency; until the first delayed command
  arrives the rotors get the first command;
* the vehicle starts at rest in the air at the scenario's initial position and heading
  (``on_ground=False``): there is no take-off phase in-process;
* a run stops early as diverged when ``|e_x|`` exceeds ``diverge_pos_err_m``, or the
  state or the controller's input turns non-finite;
* metrics (``sanm_companion.metrics``) cover the control samples after ``settle_s``.

Deterministic given the scenario (its seed drives every random process). With
``log_path`` the run is written as a tlog stamped with simulation time, in the
daemon's layout (``sanm_companion.app.sim_telemetry``).
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sanm_companion.app.monitor import FAILSAFE, MonitorLimits
from sanm_companion.app.session import ControlSession, MonitorAction, SessionConfig
from sanm_companion.app.sim_telemetry import TelemetryPacker, t_us
from sanm_companion.app.simulator import JSBSimQuad
from sanm_companion.core.controller import make_controller
from sanm_companion.core.so3 import psi_R
from sanm_companion.mavlink.layout import CONTROLLER_CODES, PHASE_CODES, sanm_values
from sanm_companion.mavlink.tlog_writer import TlogWriter
from sanm_companion.metrics import TrackingMetrics, json_safe, tracking_metrics

__all__ = ["SimResult", "run_scenario", "DIVERGE_POS_ERR_M", "DIVERGE_ATT_HOLD_S"]

DIVERGE_POS_ERR_M = 5.0
"""Default position error norm, m, beyond which a run counts as diverged and stops."""

DIVERGE_ATT_HOLD_S = 0.25
"""A run also counts as diverged (turned over) when its attitude error stays above 90 deg
this long, s."""

ATTITUDE_LOG_RATE_HZ = 50.0
HEARTBEAT_LOG_RATE_HZ = 1.0


@dataclass(frozen=True)
class SimResult:
    """Outcome of one closed-loop run.

    Attributes:
        scenario: scenario name.
        controller: controller name.
        rmse_pos_m, max_pos_err_m: position error RMS and maximum after settle, m.
        rmse_pos_axis_m: per-axis position RMS error, NED, m, (3,).
        rmse_att_deg, max_att_deg: attitude error (angle of R_c^T R) RMS and maximum, deg.
        saturation_frac: share of control steps with a clipped rotor.
        diverged: True if the run stopped early (see ``diverged_reason``).
        diverged_reason: "" or why the run stopped.
        sim_time_s: simulated time flown, s.
        wall_time_s: wall time of the loop (setup excluded), s.
        realtime_factor: ``sim_time_s / wall_time_s``.
        control_steps: controller steps run.
        physics_steps: physics steps run.
        settle_s: time excluded from the metrics, s.
        metrics: the full :class:`TrackingMetrics` after settle.
        estimates: final controller estimates (``ctrl.estimates``): ``m_bar_kg`` (3,),
            ``J_bar_kg_m2`` (3,), ``phi_x_bar_m_s2`` (3,), ``phi_R_bar_rad_s2`` (3,), as lists.
        truth: the true values they estimate at the end: ``mass_kg``, ``inertia_diag_kg_m2``
            (3,), ``phi_x_m_s2`` (external force / true mass, NED, wind drag not included),
            ``phi_R_rad_s2`` (external moment / true inertia, FRD; with J unknown plus the
            gyroscopic term ``-J^-1 (Omega x J Omega)``), as lists.
        log_path: tlog written, or None.
        log_counts: messages written per type (empty without a log).
        failsafe_reason: "" or why the loss-of-control monitor ended the run (its failsafe rung).
        controller_at_end: the law flying at the end (``"geometric"`` after a fallback).
        fallback_reason: "" or why the geometric baseline took over.
        monitor: the monitor's summary (``LossOfControlMonitor.summary``): rung reached, events.
        estimate_bound_share: share of the controller's steps that ended with each estimate
            on a bound (``ControllerState.bound_steps / steps``): ``m_bar``, ``J_bar``,
            ``W_x`` (|row| = r_w_x), ``W_R`` (|row| = r_w_R), 3 per axis each (zeros for the
            baselines).
    """

    scenario: str
    controller: str
    rmse_pos_m: float
    max_pos_err_m: float
    rmse_pos_axis_m: tuple[float, float, float]
    rmse_att_deg: float
    max_att_deg: float
    saturation_frac: float
    diverged: bool
    diverged_reason: str
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float
    control_steps: int
    physics_steps: int
    settle_s: float
    metrics: TrackingMetrics
    estimates: dict[str, list[float]]
    truth: dict[str, Any]
    log_path: str | None = None
    log_counts: dict[str, int] = field(default_factory=dict)
    failsafe_reason: str = ""
    controller_at_end: str = ""
    fallback_reason: str = ""
    monitor: dict = field(default_factory=dict)
    estimate_bound_share: dict[str, list[float]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """JSON-ready dict (NaN and infinity become None)."""
        d = {
            "scenario": self.scenario, "controller": self.controller,
            "rmse_pos_m": self.rmse_pos_m, "max_pos_err_m": self.max_pos_err_m,
            "rmse_pos_axis_m": list(self.rmse_pos_axis_m),
            "rmse_att_deg": self.rmse_att_deg, "max_att_deg": self.max_att_deg,
            "saturation_frac": self.saturation_frac, "diverged": self.diverged,
            "diverged_reason": self.diverged_reason, "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s, "realtime_factor": self.realtime_factor,
            "control_steps": self.control_steps, "physics_steps": self.physics_steps,
            "settle_s": self.settle_s, "estimates": self.estimates, "truth": self.truth,
            "log_path": self.log_path, "log_counts": dict(self.log_counts),
            "failsafe_reason": self.failsafe_reason, "controller_at_end": self.controller_at_end,
            "fallback_reason": self.fallback_reason, "monitor": self.monitor,
            "estimate_bound_share": self.estimate_bound_share,
        }
        return json_safe(d)


def _trajectory_session(scenario, controller_name, controller_config, monitor):
    """run_scenario's control: the controller's name (checked) and its ControlSession, begun
    on the trajectory (see run_scenario for the arguments)."""

    name = controller_name or scenario.controller_name
    if name not in CONTROLLER_CODES:
        raise ValueError(f"unknown controller {name!r} (known: {', '.join(CONTROLLER_CODES)})")
    cfg = controller_config if controller_config is not None else scenario.controller_config
    mission = scenario.mission
    limits = dict(getattr(mission, "monitor", {}) or {})
    if monitor is not None:
        limits["action"] = monitor

    def factory(law, _mission):
        return make_controller(law, cfg, scenario.nominal, J_known=scenario.J_known)

    session = ControlSession(mission, SessionConfig(settle_s=scenario.settle_s, limits=MonitorLimits(**limits)),
                             name, factory)
    session.begin_trajectory()
    return name, session


def _actuate(vehicle, cmd, i_phys: int, n_sub: int, delay_steps: int, pending: deque, current):
    """Step the vehicle ``n_sub`` physics steps on the motor command ``cmd``, which acts
    ``delay_steps`` physics steps late (queued on ``pending``; ``current``: the command acting
    now, None before the first). Returns the physics step count and the command acting now."""
    if delay_steps == 0:
        vehicle.step(cmd, n_sub)
        i_phys += n_sub
        return i_phys, current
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
    return i_phys, current


def run_scenario(scenario, controller_name: str | None = None, log_path: str | os.PathLike | None = None,
                 *, controller_config=None, diverge_pos_err_m: float = DIVERGE_POS_ERR_M,
                 duration_s: float | None = None, measure=None, observer=None,
                 monitor: str | None = None) -> SimResult:
    """Fly ``scenario`` with one controller in one process.

    The control is a :class:`sanm_companion.app.session.ControlSession`, the same object the
    fly daemon flies: the fallback to the geometric baseline on a controller fault and the
    loss-of-control monitor (the scenario's ``[monitor]`` limits) act here as they do there.
    The monitor's failsafe rung ends the run (``failsafe_reason``): in flight that is where
    the autopilot would take over.

    Args:
        scenario: a ``sim_bridge.scenario.Scenario``.
        controller_name: ``"sanm"``, ``"geometric"`` or ``"geometric-integral"``; default the
            scenario's ``[controller].name``.
        log_path: write the run as a tlog there (simulation-time stamps).
        controller_config: settings to use instead of the scenario's gains file (ablations).
        diverge_pos_err_m: stop as diverged beyond this position error norm, m.
        duration_s: fly this long instead of the scenario's ``duration_s``, s.
        measure: optional ``f(true_state) -> VehicleState``: what the controller sees
            (e.g. state noise). Metrics and the divergence checks always use the TRUE state.
        observer: optional ``f(k, true_state, ref, out, controller_state)`` called after
            every control step (time series, weight norms); must not modify its arguments.
        monitor: ``"act"`` or ``"observe"`` (``sanm_companion.app.monitor.MONITOR_ACTIONS``);
            default the scenario's ``[monitor] action``, else ``"act"``. The evaluation
            suite observes, so its numbers are each controller's own.

    The run stops as diverged when the true position error exceeds
    ``diverge_pos_err_m`` or the attitude error stays above 90 deg for
    ``DIVERGE_ATT_HOLD_S`` (the vehicle turned over; counted once the error has been below
    90 deg, so a scenario that starts beyond it may recover first).

    Returns:
        :class:`SimResult`.
    """

    name, session = _trajectory_session(scenario, controller_name, controller_config, monitor)
    duration = float(scenario.duration_s if duration_s is None else duration_s)

    n_sub = scenario.physics_steps_per_control
    delay_steps = scenario.actuator_delay_steps
    n_ctrl = int(math.floor(duration * scenario.control_rate_hz + 1e-9)) + 1
    n_rot = len(scenario.vehicle.rotors)

    log = _TlogSink(log_path, name, scenario, n_rot) if log_path is not None else None
    vehicle = JSBSimQuad(scenario.vehicle, scenario.disturbances,
                         physics_rate_hz=scenario.physics_rate_hz, seed=scenario.seed,
                         initial_position_ned_m=scenario.initial_position_ned_m,
                         initial_yaw_rad=scenario.initial_yaw_rad, on_ground=False,
                         initial_roll_rad=scenario.initial_roll_rad, initial_pitch_rad=scenario.initial_pitch_rad,
                         initial_velocity_ned_m_s=scenario.initial_velocity_ned_m_s,
                         initial_rate_frd_rad_s=scenario.initial_rate_frd_rad_s)
    diverged_reason = ""
    failsafe_reason = ""
    flipped = 0
    flip_armed = 0
    flip_steps = max(1, int(round(DIVERGE_ATT_HOLD_S * scenario.control_rate_hz)))
    k = 0
    i_phys = 0
    t_last = 0.0
    truth = None
    final_truth = None
    out = None
    sim_phase = PHASE_CODES["sim"]
    try:
        vehicle.start()
        if log is not None:
            log.open()
        pending: deque = deque()
        current = None
        wall0 = time.perf_counter()
        while k < n_ctrl:
            if log is not None:
                truth = vehicle.truth()
                meas = truth.as_state()
            else:
                meas = vehicle.state()
            seen = meas if measure is None else measure(meas)
            step = session.step(seen, truth=meas)
            if not step.ok:   # the controller refused a non-finite state (or dt <= 0)
                diverged_reason = f"controller refused its input at t = {meas.t_s:.3f} s: {step.error}"
                break
            out = step.out
            e_x = meas.x_ned_m - step.ref.x_ned_m   # the true error (out.e_x_m is the controller's own)
            t_last = meas.t_s
            if log is not None:
                log.step(k, truth, seen, step.ref, out, step.est, session.cst, sim_phase, step.controller)
            if observer is not None:
                observer(k, meas, step.ref, out, session.cst)
            k += 1
            for ev in step.events:
                if isinstance(ev, MonitorAction) and ev.acted and ev.rung == FAILSAFE:
                    failsafe_reason = f"loss-of-control monitor at t = {meas.t_s:.3f} s: {ev.reason}"
            if failsafe_reason:
                break
            e_norm = math.sqrt(float(e_x @ e_x))
            if not e_norm <= diverge_pos_err_m:
                diverged_reason = (f"position error {e_norm:.3g} m exceeded {diverge_pos_err_m:g} m "
                                   f"at t = {meas.t_s:.3f} s")
                break
            # cos of the attitude error angle = (tr(R_c^T R) - 1) / 2
            # (armed once the error has been below 90 deg: a start beyond it is a recovery)
            if 0.5 * (float(np.vdot(out.R_c, meas.R)) - 1.0) < 0.0:
                flipped += flip_armed
                if flipped >= flip_steps:
                    diverged_reason = (f"attitude error above 90 deg for {DIVERGE_ATT_HOLD_S:g} s "
                                       f"at t = {meas.t_s:.3f} s (turned over)")
                    break
            else:
                flipped = 0
                flip_armed = 1
            if k >= n_ctrl:
                break
            cmd = out.motor_cmd
            i_phys, current = _actuate(vehicle, cmd, i_phys, n_sub, delay_steps, pending, current)
        wall = time.perf_counter() - wall0
        # the vehicle is not stepped after the last control sample: this is its truth then
        final_truth = vehicle.truth()
    finally:
        vehicle.close()
        if log is not None:
            log.close()

    m = session.phase_metrics().get("trajectory") or tracking_metrics(np.zeros(0), np.zeros((0, 3)))
    sim_time = float(t_last) if k else 0.0
    # the estimates acting in the last step (as the tlog's last SANM record has them)
    last = session.last_est if k else session.ctrl.estimates(session.cst)
    est = {key: np.atleast_1d(np.asarray(v, dtype=float)).tolist() for key, v in last.items()}
    true = _truth_values(final_truth, scenario.J_known) if final_truth is not None else {}
    return SimResult(
        scenario=scenario.name, controller=name,
        rmse_pos_m=m.rmse_pos_m, max_pos_err_m=m.max_pos_err_m, rmse_pos_axis_m=m.rmse_pos_axis_m,
        rmse_att_deg=m.rmse_att_deg, max_att_deg=m.max_att_deg, saturation_frac=m.saturation_frac,
        diverged=bool(diverged_reason), diverged_reason=diverged_reason,
        sim_time_s=sim_time, wall_time_s=wall,
        realtime_factor=sim_time / wall if wall > 0 else math.inf,
        control_steps=k, physics_steps=i_phys, settle_s=scenario.settle_s, metrics=m,
        estimates=est, truth=true,
        log_path=None if log is None else log.path,
        log_counts={} if log is None else dict(log.counts),
        failsafe_reason=failsafe_reason, controller_at_end=session.controller_name,
        fallback_reason=session.fallback_reason, monitor=session.monitor.summary(),
        estimate_bound_share=_bound_share(session.cst),
    )


def _bound_share(st) -> dict[str, list[float]]:
    """Per estimate family and axis, the share of steps that ended on a bound (empty for a
    controller whose state keeps no bound counts)."""
    counts = getattr(st, "bound_steps", None)
    if counts is None:
        return {}
    n = max(1, st.steps)
    c = [x / n for x in counts]
    return {"m_bar": c[0:3], "J_bar": c[3:6], "W_x": c[6:9], "W_R": c[9:12]}


def _truth_values(truth, J_known: bool) -> dict[str, Any]:
    """The quantities the SANM estimates approximate, from the vehicle's truth."""
    m = float(truth.mass_kg)
    J = np.asarray(truth.inertia_diag_kg_m2, dtype=float)
    W = np.asarray(truth.Omega_frd_rad_s, dtype=float)
    phi_x = np.asarray(truth.force_dist_ned_N, dtype=float) / m
    phi_R = np.asarray(truth.moment_dist_frd_Nm, dtype=float) / J
    if not J_known:
        phi_R = phi_R - np.cross(W, J * W) / J
    return {"mass_kg": m, "inertia_diag_kg_m2": J.tolist(), "phi_x_m_s2": phi_x.tolist(),
            "phi_R_rad_s2": phi_R.tolist()}


class _TlogSink:
    """Writes one run as a tlog in the daemon's layout (simulation-time stamps)."""

    def __init__(self, path, controller: str, scenario, n_rotors: int):
        self.path = os.fspath(path)
        self.writer = TlogWriter(self.path)
        self.packer = TelemetryPacker()
        self.t_us = t_us
        self.code = CONTROLLER_CODES[controller]
        self.n_rotors = n_rotors
        rate = scenario.control_rate_hz
        self.att_every = max(1, int(round(rate / ATTITUDE_LOG_RATE_HZ)))
        self.hb_every = max(1, int(round(rate / HEARTBEAT_LOG_RATE_HZ)))
        self.counts: dict[str, int] = {}
        self._t_prev = None

    def open(self):
        self.writer.open()

    def _w(self, kind: str, packet: bytes, stamp: int) -> None:
        self.writer.write(packet, stamp)
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def step(self, k: int, truth, meas, ref, out, est, st, phase: int, controller: str | None = None) -> None:
        p = self.packer
        stamp = self.t_us(meas.t_s)
        if k % self.hb_every == 0:
            self._w("HEARTBEAT", p.vehicle_heartbeat(), stamp)
            self._w("HEARTBEAT", p.companion_heartbeat(), stamp)
        self._w("ODOMETRY", p.odometry(meas.t_s, meas.x_ned_m, meas.v_ned_m_s, meas.R,
                                       meas.Omega_frd_rad_s), stamp)
        if k % self.att_every == 0:
            self._w("ATTITUDE_QUATERNION", p.attitude_quaternion(meas.t_s, meas.R,
                                                                 meas.Omega_frd_rad_s), stamp)
        self._w("TRUTH", p.truth(meas.t_s, {
            "t_s": meas.t_s, "mass_kg": truth.mass_kg,
            "inertia_diag_kg_m2": truth.inertia_diag_kg_m2,
            "force_dist_ned_N": truth.force_dist_ned_N,
            "moment_dist_frd_Nm": truth.moment_dist_frd_Nm,
            "x_ned_m": truth.x_ned_m, "v_ned_m_s": truth.v_ned_m_s,
            "wind_ned_m_s": truth.wind_ned_m_s,
        }), stamp)
        self._w("SET_ACTUATOR_CONTROL_TARGET", p.actuator_controls(meas.t_s, out.motor_cmd), stamp)

        dt = math.nan if self._t_prev is None else meas.t_s - self._t_prev
        self._t_prev = meas.t_s
        code = self.code if controller is None else CONTROLLER_CODES[controller]
        values = sanm_values(meas.t_s, ref, out, est, code, phase, dt, psi_R(meas.R, out.R_c))
        self._w("SANM", p.sanm(meas.t_s, values), stamp)

    def close(self):
        self.writer.close()
