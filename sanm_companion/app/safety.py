"""The fly daemon's safety rules, as pure functions of times, settings and numbers.

No sockets, no clocks, no state of their own: the daemon passes in the wall times it
measured and acts on the verdicts. Each rule has a test in ``tests/app/test_safety.py``
and an integration test against sim-bridge in ``tests/integration/``.

Rules (docs/daemon.md gives the operator's view and the exit codes):

* :func:`state_verdict`: the state feed is *fresh*, *stale* (older than
  ``stale_after_s``: keep re-sending the last safe command, at most for
  ``stale_grace_s``), or *lost* (ask the autopilot for HOLD or LAND and give up).
* :func:`heartbeat_lost`: no autopilot HEARTBEAT for ``heartbeat_timeout_s`` (3 s, as
  MAVSDK): stop the setpoints, report, exit non-zero.
* Lockstep (the vehicle's clock stands still while it waits for the companion): the same
  rules on the vehicle's clock. :func:`lockstep_state_verdict` holds (stale) for as long as
  no state arrives, up to a wall-clock backstop; :func:`state_gap_lost` declares the feed
  lost when a state arrives after more *vehicle* time than the stale grace (the vehicle
  flew on without us); :func:`lockstep_heartbeat_lost` counts vehicle time between
  heartbeats, with the same backstop. A busy machine that stalls either process for
  seconds is then no loss at all, as it is not for the vehicle.
* :func:`output_fault`: a non-finite controller output or an estimate outside its
  bounds: switch to the geometric baseline and report.
* :func:`refusal_action`: an arming or mode command refused: retry or abort.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SafetyConfig", "EstimateBounds", "FRESH", "STALE", "LOST", "state_verdict",
    "heartbeat_lost", "output_fault", "refusal_action", "FAILSAFE_MODES", "lockstep_state_verdict",
    "lockstep_heartbeat_lost", "state_gap_lost", "LOCKSTEP_BACKSTOP_S",
]

LOCKSTEP_BACKSTOP_S = 10.0
"""Wall-clock backstop of the lockstep rules, s: a lockstep vehicle silent this long is lost."""

FRESH, STALE, LOST = "fresh", "stale", "lost"

FAILSAFE_MODES = ("hold", "land")
"""Modes the daemon may ask for when the state feed is lost (PX4 AUTO.LOITER / AUTO.LAND)."""


@dataclass(frozen=True)
class EstimateBounds:
    """Plausible ranges of the adaptive estimates; outside them the daemon falls back.

    Ratios are relative to the nominal model the controller was given.

    Attributes:
        mass_ratio: (lo, hi) for each m_bar / nominal mass.
        inertia_ratio: (lo, hi) for each J_bar / nominal J.
        phi_x_max_m_s2: largest |phi_x_bar| component, m/s^2.
        phi_R_max_rad_s2: largest |phi_R_bar| component, rad/s^2.
    """

    mass_ratio: tuple[float, float] = (0.2, 5.0)
    inertia_ratio: tuple[float, float] = (0.1, 10.0)
    phi_x_max_m_s2: float = 30.0
    phi_R_max_rad_s2: float = 200.0


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety rules (all times wall-clock seconds).

    Attributes:
        stale_after_s: a state older than this is stale (default 0.1 s: 25 periods at 250 Hz).
        stale_grace_s: how long the last safe command is held while stale before the
            feed counts as lost.
        failsafe_mode: ``"hold"`` or ``"land"``: what to ask the autopilot for when lost.
        heartbeat_timeout_s: autopilot HEARTBEAT silence that ends the flight (3 s).
        on_refusal: ``"retry"`` (up to ``command_attempts`` refusals) or ``"abort"``.
        command_attempts: refusals of one command before giving up (``"retry"``).
        retry_interval_s: wait between a refusal and the retry.
        bounds: :class:`EstimateBounds`.
    """

    stale_after_s: float = 0.1
    stale_grace_s: float = 0.5
    failsafe_mode: str = "land"
    heartbeat_timeout_s: float = 3.0
    on_refusal: str = "retry"
    command_attempts: int = 3
    retry_interval_s: float = 1.0
    bounds: EstimateBounds = EstimateBounds()

    def __post_init__(self) -> None:
        for name in ("stale_after_s", "stale_grace_s", "heartbeat_timeout_s", "retry_interval_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if self.failsafe_mode not in FAILSAFE_MODES:
            raise ValueError(f"failsafe_mode must be one of {FAILSAFE_MODES}, got {self.failsafe_mode!r}")
        if self.on_refusal not in ("retry", "abort"):
            raise ValueError(f"on_refusal must be 'retry' or 'abort', got {self.on_refusal!r}")
        if self.command_attempts < 1:
            raise ValueError(f"command_attempts must be >= 1, got {self.command_attempts}")


def state_verdict(now_s: float, last_state_s: float, cfg: SafetyConfig) -> str:
    """Freshness of the state feed.

    Args:
        now_s: wall time now, s.
        last_state_s: wall time the last state arrived, s (``nan``: none yet, counts
            from whenever the caller started waiting, so pass that time instead).
        cfg: the settings.

    Returns:
        :data:`FRESH` if the age is at most ``stale_after_s``; :data:`STALE` up to
        ``stale_after_s + stale_grace_s``; :data:`LOST` beyond (or if ``last_state_s``
        is not finite).
    """
    if not math.isfinite(last_state_s):
        return LOST
    age = now_s - last_state_s
    if age <= cfg.stale_after_s:
        return FRESH
    if age <= cfg.stale_after_s + cfg.stale_grace_s:
        return STALE
    return LOST


def heartbeat_lost(now_s: float, last_heartbeat_s: float, cfg: SafetyConfig) -> bool:
    """True when the autopilot's last HEARTBEAT is older than ``heartbeat_timeout_s``.

    Args:
        now_s, last_heartbeat_s: wall times, s (a non-finite ``last_heartbeat_s`` is lost).
    """
    if not math.isfinite(last_heartbeat_s):
        return True
    return now_s - last_heartbeat_s > cfg.heartbeat_timeout_s


def lockstep_state_verdict(now_s: float, last_state_s: float, cfg: SafetyConfig,
                           backstop_s: float = LOCKSTEP_BACKSTOP_S) -> str:
    """Freshness of a lockstep feed (its clock only moves when states flow).

    Args:
        now_s, last_state_s: wall times, s, as :func:`state_verdict`.
        backstop_s: wall time without a state after which the feed is lost.

    Returns:
        :data:`FRESH` up to ``stale_after_s``; :data:`STALE` (hold and re-send the last
        command, which also restarts a lockstep vehicle whose state was lost) up to
        ``backstop_s``; :data:`LOST` beyond.
    """
    if not math.isfinite(last_state_s):
        return LOST
    age = now_s - last_state_s
    if age <= cfg.stale_after_s:
        return FRESH
    return STALE if age <= backstop_s else LOST


def state_gap_lost(t_prev_s: float, t_s: float, cfg: SafetyConfig) -> bool:
    """True when consecutive states are further apart in *vehicle* time than the feed may be
    stale (``stale_after_s + stale_grace_s``): the vehicle flew on without the companion.

    Args:
        t_prev_s, t_s: vehicle times of the previous and the new state, s (NaN: no previous).
    """
    return math.isfinite(t_prev_s) and t_s - t_prev_s > cfg.stale_after_s + cfg.stale_grace_s


def lockstep_heartbeat_lost(vehicle_now_s: float, last_hb_vehicle_s: float, now_s: float,
                            last_hb_wall_s: float, cfg: SafetyConfig,
                            backstop_s: float = LOCKSTEP_BACKSTOP_S) -> bool:
    """Heartbeat rule of a lockstep vehicle.

    Args:
        vehicle_now_s: vehicle time of the newest state, s (NaN: none yet).
        last_hb_vehicle_s: vehicle time of the newest state when the last HEARTBEAT came, s.
        now_s, last_hb_wall_s: wall times, s.
        backstop_s: wall-time backstop, s.

    Returns:
        True when more than ``heartbeat_timeout_s`` of vehicle time passed since the last
        HEARTBEAT, or ``backstop_s`` of wall time (or there never was one).
    """
    if not math.isfinite(last_hb_wall_s) or now_s - last_hb_wall_s > backstop_s:
        return True
    return (math.isfinite(vehicle_now_s) and math.isfinite(last_hb_vehicle_s)
            and vehicle_now_s - last_hb_vehicle_s > cfg.heartbeat_timeout_s)


def _floats(v) -> list:
    """A scalar, sequence or array as a flat list of floats."""
    if isinstance(v, np.ndarray):
        return v.ravel().tolist()
    if isinstance(v, (list, tuple)):
        return [float(x) for x in v]
    return [float(v)]


def _finite(vals: list) -> bool:
    # the sum of floats is finite only if every term is (inf - inf is NaN); an overflow of
    # terms near 1e308 also counts as non-finite, which is on the safe side
    return math.isfinite(sum(vals))


def output_fault(out, estimates: Mapping[str, np.ndarray], nominal_mass_kg: float,
                 nominal_inertia_kg_m2, bounds: EstimateBounds) -> str | None:
    """Why a controller step must not be flown, or ``None`` if it may.

    Args:
        out: the step's ``ControlOutput``.
        estimates: ``ctrl.estimates(state)``: ``m_bar_kg`` (3,), ``J_bar_kg_m2`` (3,),
            ``phi_x_bar_m_s2`` (3,), ``phi_R_bar_rad_s2`` (3,) (missing keys are skipped).
        nominal_mass_kg: the controller's nominal mass, kg.
        nominal_inertia_kg_m2: nominal principal inertia, kg m^2, (3,).
        bounds: :class:`EstimateBounds`.

    Returns:
        A short reason (fits a STATUSTEXT) naming the first offending quantity.
    """
    # plain floats: this runs every control step, where numpy's per-call cost dominates
    for name in ("motor_cmd", "F_d_ned_N", "M_d_frd_Nm", "f_d_N", "M_achieved_frd_Nm", "f_achieved_N"):
        v = getattr(out, name, None)
        if v is not None and not _finite(_floats(v)):
            return f"non-finite {name}"
    vals = {name: _floats(v) for name, v in estimates.items()}
    for name, v in vals.items():
        if not _finite(v):
            return f"non-finite {name}"
    m = vals.get("m_bar_kg")
    if m is not None:
        lo, hi = bounds.mass_ratio
        m0 = float(nominal_mass_kg)
        if min(m) < lo * m0 or max(m) > hi * m0:
            return f"m_bar {[round(x, 3) for x in m]} kg outside {lo}-{hi}x nominal"
    J = vals.get("J_bar_kg_m2")
    if J is not None:
        lo, hi = bounds.inertia_ratio
        if any(x < lo * j0 or x > hi * j0 for x, j0 in zip(J, _floats(nominal_inertia_kg_m2), strict=False)):
            return f"J_bar outside {lo}-{hi}x nominal"
    px = vals.get("phi_x_bar_m_s2")
    if px is not None and max(max(px), -min(px)) > bounds.phi_x_max_m_s2:
        return f"|phi_x_bar| {max(map(abs, px)):.1f} m/s^2 > {bounds.phi_x_max_m_s2}"
    pR = vals.get("phi_R_bar_rad_s2")
    if pR is not None and max(max(pR), -min(pR)) > bounds.phi_R_max_rad_s2:
        return f"|phi_R_bar| {max(map(abs, pR)):.1f} rad/s^2 > {bounds.phi_R_max_rad_s2}"
    return None


def refusal_action(refusals_so_far: int, cfg: SafetyConfig) -> str:
    """``"retry"`` or ``"abort"`` after the ``refusals_so_far``-th refusal of one command."""
    if cfg.on_refusal == "abort":
        return "abort"
    return "retry" if refusals_so_far < cfg.command_attempts else "abort"
