"""The control side of a flight, with no I/O: a state in, a command, a telemetry record and
events out.

:class:`ControlSession` is what both loops fly, so they cannot drift apart:

* the fly daemon (:mod:`sanm_companion.app.fly`) gives it every state from the autopilot
  and carries out what comes back (the setpoint on the wire, STATUSTEXTs, the flight
  machine's failsafe and landing transitions);
* ``sanm-companion sim`` (:mod:`sanm_companion.app.sim_loop`) gives it the simulated
  vehicle's state and steps physics with the command.

One session owns: the reference (a mission of take-off, trajectory and landing from the
ground point; the scenario's trajectory as it is, for the in-process sim; or a landing
below the vehicle after an interrupt), the controller and its state, the switch to the
geometric baseline on a controller fault (non-finite output, estimates out of bounds:
:func:`sanm_companion.app.safety.output_fault`), the loss-of-control monitor
(:mod:`sanm_companion.app.monitor`), the landing detection, and the tracking metrics per
phase (streamed: constant memory however long the flight).

No sockets, no clocks: every time is the vehicle's, from the states themselves.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from sanm_companion.app import safety as sf
from sanm_companion.app.monitor import FALLBACK, LossOfControlMonitor, MonitorLimits
from sanm_companion.core import setpoints as sp
from sanm_companion.core import trajectory as tr
from sanm_companion.core.controller import make_controller
from sanm_companion.core.errors import ControlInputError, ControlOutputError
from sanm_companion.core.settings import SliceMask
from sanm_companion.core.so3 import psi_R
from sanm_companion.core.types import ControlOutput, TrajectorySample
from sanm_companion.mavlink import layout
from sanm_companion.metrics import StreamingMetrics, attitude_cos_sin

__all__ = ["SessionConfig", "ControlSession", "Step", "PhaseChanged", "FellBack", "MonitorAction",
           "ReferenceDone", "MissionDone", "MISSION", "TRAJECTORY", "LANDING", "bounded_trajectory",
           "PHASE_ORDER", "MONITORED_PHASES"]

MISSION = "mission"        # take-off from the ground point, trajectory, landing (fly)
TRAJECTORY = "trajectory"  # the mission's trajectory as it is, from its time 0 (sim)
LANDING = "landing"        # straight down from where the vehicle is (after an interrupt)

PHASE_ORDER = (*tr.MISSION_PHASES, "interrupt_landing")
"""Phases of the tracking summary, in the order they are reported."""

SIM_PHASE = "sim"          # the phase of every step of a bare trajectory (kind TRAJECTORY)
MONITORED_PHASES = frozenset((tr.TAKEOFF, tr.TRAJECTORY, tr.LAND, SIM_PHASE))
MAX_RATE_LEAD_S = 0.5
"""The largest ``SessionConfig.rate_lead_s``, s (PX4's measured rate-loop lag is 0.08)."""
"""Sub-phases the loss-of-control monitor judges (not ``hold``: on the ground after the
landing reference ended, rotors at their lower bound are not a loss of control)."""


# ---------------------------------------------------------------------- events
@dataclass(frozen=True)
class PhaseChanged:
    """The reference entered sub-phase ``phase`` (``takeoff``, ``trajectory``, ``land``, ``hold``)."""

    phase: str
    after_interrupt: bool


@dataclass(frozen=True)
class FellBack:
    """The geometric baseline took over. ``source``: ``"fault"`` or ``"monitor"``."""

    reason: str
    source: str


@dataclass(frozen=True)
class MonitorAction:
    """The loss-of-control monitor moved up its ladder (``rung``: ``fallback`` or
    ``failsafe``); ``acted`` False when the monitor only observes."""

    rung: str
    reason: str
    acted: bool


@dataclass(frozen=True)
class ReferenceDone:
    """The landing reference reached the ground point (the vehicle may still settle)."""


@dataclass(frozen=True)
class MissionDone:
    """The reference is finished and the vehicle is on the ground (``on_ground`` False:
    the hold timed out without the vehicle settling)."""

    on_ground: bool


@dataclass
class Step:
    """What one :meth:`ControlSession.step` produced.

    Attributes:
        ok: False when the state was refused (duplicate, out of order, non-finite) or even
            the baseline refused it: ``command`` is then the last good command.
        command: normalized motor commands, actuator order, (n_rotors,).
        out: the ControlOutput (None when not ok).
        est: the estimates that step used (None when not ok).
        ref: the TrajectorySample flown (None before the reference was started).
        phase: the reference's sub-phase (``takeoff``, ``trajectory``, ``land``, ``hold``, ``sim``).
        controller: the law that produced ``out``.
        dt_s: vehicle time since the previous good step, s (NaN on the first).
        events: what changed at this step, in order.
        error: why the state was refused ("" when ok).
    """

    ok: bool
    command: np.ndarray
    out: ControlOutput | None = None
    est: dict | None = None
    ref: TrajectorySample | None = None
    phase: str = ""
    controller: str = ""
    dt_s: float = math.nan
    events: list = field(default_factory=list)
    error: str = ""


# ---------------------------------------------------------------------- settings
@dataclass(frozen=True)
class SessionConfig:
    """Settings of a session.

    Attributes:
        climb_s, land_s: take-off and landing times of a mission, s.
        interrupt_land_speed_m_s: peak descent speed of a landing after an interrupt, m/s.
        settle_s: trajectory time left out of the trajectory metrics, s.
        landed_tol_m, landed_speed_m_s: on the ground: within this height of the ground
            point and slower than this.
        hold_timeout_s: vehicle time after the landing reference ends before the mission
            counts as done even if the vehicle has not settled, s.
        bounds: estimate bounds of the fault check (:class:`safety.EstimateBounds`).
        limits: the loss-of-control monitor's :class:`MonitorLimits`.
        output: the setpoint interface (``core.setpoints.OUTPUT_MODES``); in ``rates`` and
            ``attitude`` SANM's rotational slices are off (``core.setpoints``).
        thrust_model: normalized-thrust model (``rates``/``attitude``; default from the
            nominal vehicle with THR_MDL_FAC 0).
        k_att_rad_s: ``rates``: attitude P gains of the body-rate command; ``attitude``: the
            autopilot's attitude P gains the setpoint's lead assumes, 1/s, (3,).
        rate_feedforward: ``attitude``: the body-rate feed-forward, ``core.setpoints.RATE_FEEDFORWARD``
            (``"none"``, ``"omega_c"``: Omega_c, ``"setpoint"``: the rate of the setpoints sent).
        attitude_lead: ``attitude``: lead R_c by Omega_c / k_att (``core.setpoints``).
        rate_lead_s: ``rates``: lead the commanded rate by the autopilot's rate-loop lag, s
            (``Omega_c + rate_lead_s Omegadot_c``; ``core.setpoints``); 0: none.
        mixer: ``controls``: the autopilot's mixer (``common.px4_mixer.Px4Mixer``).
    """

    climb_s: float = 3.0
    land_s: float = 3.0
    interrupt_land_speed_m_s: float = 0.7
    settle_s: float = 0.0
    landed_tol_m: float = 0.15
    landed_speed_m_s: float = 0.3
    hold_timeout_s: float = 5.0
    bounds: sf.EstimateBounds = sf.EstimateBounds()
    limits: MonitorLimits = MonitorLimits()
    output: str = "motors"
    thrust_model: sp.ThrustModel | None = None
    k_att_rad_s: tuple = sp.PX4_ATTITUDE_P_GAINS
    rate_feedforward: str = "none"
    attitude_lead: bool = True
    rate_lead_s: float = 0.0
    mixer: object = None

    def __post_init__(self) -> None:
        if self.output not in sp.OUTPUT_MODES:
            raise ValueError(f"output must be one of {sp.OUTPUT_MODES}, got {self.output!r}")
        if self.output == "controls" and self.mixer is None:
            raise ValueError("output 'controls' needs the autopilot's mixer")
        if not 0.0 <= self.rate_lead_s <= MAX_RATE_LEAD_S:
            raise ValueError(f"rate_lead_s must be in [0, {MAX_RATE_LEAD_S:g}] s, got {self.rate_lead_s!r}")


def bounded_trajectory(traj, duration_s: float):
    """The trajectory flown for ``duration_s`` then brought to rest.

    A hover is held for ``duration_s``. A pattern given without its own ``duration_s``
    (unbounded) but with ``ramp_s > 0`` gets ``duration_s + ramp_s``, so it is identical to
    the unbounded one for the first ``duration_s`` seconds (what ``sanm-companion sim``
    flies and scores) and then slows to rest over ``ramp_s``; the landing starts from there.

    Raises:
        ValueError: an unbounded trajectory without ``ramp_s``.
    """
    d = float(getattr(traj, "duration_s", math.inf))
    if math.isfinite(d):
        return traj
    if isinstance(traj, tr.Hover):   # always at rest: hold it for duration_s
        return dataclasses.replace(traj, duration_s=float(duration_s))
    ramp = float(getattr(traj, "ramp_s", 0.0) or 0.0)
    if ramp <= 0.0:
        raise ValueError("the mission's trajectory is unbounded and has no ramp_s to stop with; "
                         "give [trajectory] duration_s or ramp_s")
    return dataclasses.replace(traj, duration_s=float(duration_s) + ramp)


def _default_factory(name: str, mission):
    return make_controller(name, mission.controller_config, mission.nominal, J_known=mission.J_known)


def _without_rotational_slices(factory):
    """A factory whose SANM has its inertia, rotational-network and horizontal mass slices
    off (the modes in which the autopilot closes the attitude loop: ``core.setpoints``)."""
    def make(name: str, mission):
        if name != "sanm":
            return factory(name, mission)

        cfg = mission.controller_config
        m = cfg.sanm.slices.mass
        mask = SliceMask(mass=(False, False, m[2]), inertia=(False, False, False), net_x=cfg.sanm.slices.net_x,
                         net_R=(False, False, False))
        section = dataclasses.replace(mission.controller, config=cfg.with_sanm(slices=mask))
        return factory(name, dataclasses.replace(mission, controller=section))
    return make


# ---------------------------------------------------------------------- the session
class ControlSession:
    """One flight's control: reference, controller, fallback, monitor, metrics.

    Args:
        mission: a ``Mission`` (``sanm_companion.config.mission_file``) or a ``Scenario``'s
            mission: its trajectory, duration, nominal model and controller settings.
        cfg: :class:`SessionConfig`.
        controller: the law to start with (default: the mission's ``[controller].name``).
        factory: ``(name, mission) -> controller`` (tests pass one to inject faults).

    Attributes:
        controller_name: the law flying now.
        fallback_reason: why the baseline took over ("" if it did not).
        monitor: the :class:`LossOfControlMonitor`.
        counts: ``steps``, ``skipped_input``, ``fallbacks``.
        reference: the reference being flown (None until a ``begin_*``).
        kind: :data:`MISSION`, :data:`TRAJECTORY` or :data:`LANDING`.
        ground_ned_m: the ground point (mission start, or below the landing), NED, m, (3,).
        last_est: the estimates of the last good step.
    """

    def __init__(self, mission, cfg: SessionConfig = SessionConfig(), controller: str | None = None,
                 factory: Callable | None = None):
        self.mission = mission
        self.cfg = cfg
        self._factory = factory or _default_factory
        if not sp.ROTATIONAL_SLICES_ACT[cfg.output]:
            self._factory = _without_rotational_slices(self._factory)
        self.thrust_model = cfg.thrust_model or sp.ThrustModel.of(mission.nominal)
        self.controller_name = controller or mission.controller.name
        self.ctrl = self._factory(self.controller_name, mission)
        self.cst = self.ctrl.initial_state()
        self.fallback_reason = ""
        self.monitor = LossOfControlMonitor(cfg.limits)
        self._act = cfg.limits.action == "act"
        # the rotor-saturation limit judges the companion's own allocation: in rates and
        # attitude the autopilot allocates (and the companion's M_d is not flown)
        self._judge_saturation = sp.ROTATIONAL_SLICES_ACT[cfg.output]
        self.counts = {"steps": 0, "skipped_input": 0, "fallbacks": 0}
        self.reference: tr.Trajectory | None = None
        self.kind = ""
        self.ground_ned_m: np.ndarray | None = None
        self.last_est: dict | None = None
        self._n_rot = len(mission.nominal.rotors)
        self._last_cmd = np.zeros(self._n_rot)
        self._t0_s = math.nan
        self._phase = ""
        self._hold_since = math.nan
        self._done = False
        self._t_prev = math.nan
        self._metrics: dict[str, StreamingMetrics] = {}
        self._traj_window = (cfg.settle_s, float(mission.duration_s))
        # attitude: (R_sp, t_s) of the last setpoint (its rate, "setpoint" feed-forward)
        self._prev_sp: tuple[np.ndarray | None, float] | None = None
        self._nominal_mass = float(mission.nominal.mass_kg)
        self._nominal_J = mission.nominal.inertia_diag_kg_m2

    # ------------------------------------------------------------------ references
    def begin_mission(self, state) -> None:
        """Take off from ``state``'s position, fly the trajectory, land below its end."""
        traj = bounded_trajectory(self.mission.trajectory, self.mission.duration_s)
        self.ground_ned_m = np.array(state.x_ned_m, dtype=float)
        self.reference = tr.mission(self.ground_ned_m, traj, self.cfg.climb_s, land=True,
                                    land_s=self.cfg.land_s)
        self.kind = MISSION
        self._t0_s = float(state.t_s)
        self._restart_phase()

    def begin_trajectory(self) -> None:
        """Fly the mission's trajectory as it is, in the vehicle's time (its time 0 at t = 0)."""
        self.reference = self.mission.trajectory
        self.kind = TRAJECTORY
        self._t0_s = 0.0
        self._traj_window = (self.cfg.settle_s, math.inf)
        self._restart_phase()

    def begin_landing(self, state) -> None:
        """Land straight below ``state`` (to the ground point's height, if known), at a peak
        descent speed of ``interrupt_land_speed_m_s``."""
        ground_z = float(self.ground_ned_m[2]) if self.ground_ned_m is not None else float(state.x_ned_m[2])
        start = np.array(state.x_ned_m, dtype=float)
        below = np.array([start[0], start[1], ground_z])
        dz = abs(ground_z - start[2])
        T = max(1.0, 2.461 * dz / self.cfg.interrupt_land_speed_m_s)
        yaw = math.atan2(state.R[1, 0], state.R[0, 0])
        self.reference = tr.Sequence(((tr.LAND, tr.PointToPoint(start, below, T, start_yaw_rad=yaw)),))
        self.kind = LANDING
        self._t0_s = float(state.t_s)
        if self.ground_ned_m is None:
            self.ground_ned_m = below
        self._restart_phase()

    def _restart_phase(self) -> None:
        self._phase = ""
        self._hold_since = math.nan
        self._done = False

    # ------------------------------------------------------------------ stepping
    @property
    def last_command(self) -> np.ndarray:
        """The last good motor command (zeros before the first step), (n_rotors,)."""
        return self._last_cmd

    def step(self, state, truth=None, landed_state: int | None = None) -> Step:
        """One controller step on ``state``.

        Args:
            state: the VehicleState the controller sees (vehicle time ``t_s``).
            truth: the true VehicleState for the metrics, when it differs (in-process sim
                with state noise); default ``state``.
            landed_state: the autopilot's MAV_LANDED_STATE, if it sends one (its land
                detector then has the last word on "on the ground").

        Returns:
            :class:`Step`.
        """
        if self.reference is None:
            self.begin_mission(state)
        events: list = []
        t_rel = float(state.t_s) - self._t0_s
        t_ref = t_rel if t_rel > 0.0 else 0.0
        ref_traj = self.reference
        assert ref_traj is not None   # begin_mission() above set it
        # a mission or a landing (every kind but TRAJECTORY) flies a tr.Sequence
        phase = SIM_PHASE if self.kind == TRAJECTORY else cast(tr.Sequence, ref_traj).phase_at(t_ref)
        if phase != self._phase:
            self._phase = phase
            events.append(PhaseChanged(phase, self.kind == LANDING))
        ref = ref_traj.sample(t_ref)
        try:
            cst, out = self.ctrl.step(self.cst, state, ref)
            est = self.ctrl.estimates(cst, out)
            fault = None
            if self.controller_name != "geometric":
                fault = sf.output_fault(out, est, self._nominal_mass, self._nominal_J, self.cfg.bounds)
        except ControlInputError as exc:
            # duplicated / out-of-order / non-finite state: skip it, keep the last command
            self.counts["skipped_input"] += 1
            return Step(False, self._last_cmd, ref=ref, phase=phase, controller=self.controller_name,
                        events=events, error=str(exc))
        except ControlOutputError as exc:
            fault = f"{self.controller_name}: {exc}"
            cst = out = est = None
        if fault is not None:
            events.append(FellBack(fault, "fault"))
            cst, out, est, err = self._fall_back(fault, state, ref)
            if out is None:
                return Step(False, self._last_cmd, ref=ref, phase=phase, controller=self.controller_name,
                            events=events, error=err)
        self.cst = cst
        self.last_est = est
        law = self.controller_name   # the law that produced out (the monitor may switch below)
        self.counts["steps"] += 1
        cmd = out.motor_cmd
        self._last_cmd = cmd
        t_s = float(state.t_s)
        dt = t_s - self._t_prev
        self._t_prev = t_s
        # metrics (true state) and monitor (what the controller sees)
        # metrics on the true state (given, or the state itself), the monitor on the state: both
        # from x - x_d (the controller's own e_x is of a predicted state when it predicts)
        R = state.R
        cos_att, sin_att = attitude_cos_sin(R, out.R_c)
        xs, xd = state.x_ned_m.tolist(), ref.x_ned_m.tolist()
        ex, ey, ez = xs[0] - xd[0], xs[1] - xd[1], xs[2] - xd[2]
        if truth is not None and truth is not state:
            xt = truth.x_ned_m.tolist()
            mx, my, mz = xt[0] - xd[0], xt[1] - xd[1], xt[2] - xd[2]
            mcos, msin = attitude_cos_sin(truth.R, out.R_c)
        else:
            mx, my, mz, mcos, msin = ex, ey, ez, cos_att, sin_att
        self._record(phase, t_rel, mx, my, mz, math.atan2(msin, mcos), out.saturated)
        if phase in MONITORED_PHASES:
            verdict = self.monitor.check(t_s, float(R[2, 2]), cos_att, math.sqrt(ex * ex + ey * ey + ez * ez),
                                         out.saturated and self._judge_saturation,
                                         self.controller_name == "geometric")
            if verdict is not None:
                events.append(MonitorAction(verdict.rung, verdict.reason, self._act))
                if self._act and verdict.rung == FALLBACK:
                    events.append(FellBack(f"monitor: {verdict.reason}", "monitor"))
                    self._switch_to_baseline(f"monitor: {verdict.reason}")
        if phase == tr.HOLD and not self._done:
            self._check_landed(state, landed_state, events)
        return Step(True, cmd, out, est, ref, phase, law, dt, events)

    def _record(self, phase: str, t_rel: float, ex: float, ey: float, ez: float, att: float,
                sat: bool) -> None:
        if self.kind == LANDING:
            key = "interrupt_landing"
            t = t_rel
        elif self.kind == TRAJECTORY or phase == tr.TRAJECTORY:
            key = tr.TRAJECTORY
            t = t_rel - (self.cfg.climb_s if self.kind == MISSION else 0.0)
            lo, hi = self._traj_window
            if not lo <= t <= hi:
                return
        else:
            key = phase
            t = t_rel
        m = self._metrics.get(key)
        if m is None:
            m = self._metrics[key] = StreamingMetrics()
        m.add(t, ex, ey, ez, att, sat)

    def _check_landed(self, state, landed_state: int | None, events: list) -> None:
        t = float(state.t_s)
        if not math.isfinite(self._hold_since):
            self._hold_since = t
            events.append(ReferenceDone())
        g = self.ground_ned_m
        assert g is not None   # a hold ends only a mission or a landing, which set the ground point
        v = state.v_ned_m_s.tolist()
        on_ground = (abs(float(state.x_ned_m[2]) - float(g[2])) <= self.cfg.landed_tol_m
                     and math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) <= self.cfg.landed_speed_m_s)
        if landed_state is not None:   # the autopilot's land detector has the last word
            on_ground = on_ground and landed_state == 1   # MAV_LANDED_STATE_ON_GROUND
        if on_ground or t - self._hold_since > self.cfg.hold_timeout_s:
            self._done = True
            events.append(MissionDone(on_ground))

    # ------------------------------------------------------------------ fallback
    def _switch_to_baseline(self, reason: str) -> None:
        self.counts["fallbacks"] += 1
        self.fallback_reason = reason
        self.controller_name = "geometric"
        self.ctrl = self._factory("geometric", self.mission)
        self.cst = self.ctrl.initial_state()

    def _fall_back(self, reason: str, state, ref):
        """Switch to the baseline and step it on this state; (cst, out, est, error)."""
        self._switch_to_baseline(reason)
        cst = self.cst
        try:
            cst, out = self.ctrl.step(cst, state, ref)
        except (ControlInputError, ControlOutputError) as exc:
            return cst, None, None, f"geometric baseline refused this state: {exc}"
        return cst, out, self.ctrl.estimates(cst, out), ""

    # ------------------------------------------------------------------ setpoints
    def setpoint(self, state, step: Step) -> sp.Setpoint:
        """The setpoint of a good step in this session's output mode (``core.setpoints``)."""
        mode = self.cfg.output
        if mode == "motors":
            return sp.motors_setpoint(step.command)
        if mode == "controls":
            return sp.controls_setpoint(step.command, self.cfg.mixer, self.mission.nominal.omega_max_rad_s,
                                        self.thrust_model.esc)
        if mode == "rates":
            return sp.rates_setpoint(state.R, step.out, self.thrust_model, self.cfg.k_att_rad_s,
                                     self.cfg.rate_lead_s)
        prev = None
        if self._prev_sp is not None:
            prev = (self._prev_sp[0], float(state.t_s) - self._prev_sp[1])
        out = sp.attitude_setpoint(step.out, self.thrust_model, self.cfg.rate_feedforward, self.cfg.k_att_rad_s,
                                   self.cfg.attitude_lead, state.R, prev)
        self._prev_sp = (out.R_sp, float(state.t_s))
        return out

    def neutral_setpoint(self, state=None) -> sp.Setpoint:
        """Zero thrust in this session's output mode (``core.setpoints.neutral_setpoint``)."""
        return sp.neutral_setpoint(self.cfg.output, self._n_rot, None if state is None else state.R)

    # ------------------------------------------------------------------ records
    def sanm_values(self, state, step: Step, stale: bool = False) -> dict:
        """The SANM DEBUG_FLOAT_ARRAY fields of a good step (``layout.sanm_values``)."""
        phase_code = layout.PHASE_CODES.get(step.phase, layout.PHASE_CODES[tr.TRAJECTORY])
        if stale:
            phase_code = layout.PHASE_CODES["fallback"]
        out, est = step.out, step.est
        assert out is not None and est is not None   # a good step has both
        return layout.sanm_values(state.t_s, step.ref, out, est,
                                  layout.CONTROLLER_CODES[step.controller], phase_code, step.dt_s,
                                  psi_R(state.R, out.R_c))

    def phase_metrics(self) -> dict:
        """Tracking metrics per phase (:data:`PHASE_ORDER`), as ``TrackingMetrics``."""
        return {k: self._metrics[k].result() for k in PHASE_ORDER if k in self._metrics}

    def trajectory_window_s(self) -> tuple[float, float]:
        """The trajectory time window scored, s."""
        return self._traj_window
