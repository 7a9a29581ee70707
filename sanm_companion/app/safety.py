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
* :func:`output_fault`: a non-finite controller output or an estimate outside its
  bounds: switch to the geometric baseline and report.
* :func:`refusal_action`: an arming or mode command refused: retry or abort.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Optional

import numpy as np

__all__ = [
    "SafetyConfig", "EstimateBounds", "FRESH", "STALE", "LOST", "state_verdict",
    "heartbeat_lost", "output_fault", "refusal_action", "FAILSAFE_MODES",
]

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


def _floats(v) -> list:
    """A scalar, sequence or array as a flat list of floats."""
    if isinstance(v, np.ndarray):
        return v.ravel().tolist()
    if isinstance(v, (list, tuple)):
        return [float(x) for x in v]
    return [float(v)]


def output_fault(out, estimates: Mapping[str, np.ndarray], nominal_mass_kg: float,
                 nominal_inertia_kg_m2, bounds: EstimateBounds) -> Optional[str]:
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
        if v is not None and not all(map(math.isfinite, _floats(v))):
            return f"non-finite {name}"
    vals = {name: _floats(v) for name, v in estimates.items()}
    for name, v in vals.items():
        if not all(map(math.isfinite, v)):
            return f"non-finite {name}"
    m = vals.get("m_bar_kg")
    if m is not None:
        lo, hi = bounds.mass_ratio
        m0 = float(nominal_mass_kg)
        if any(x / m0 < lo or x / m0 > hi for x in m):
            return f"m_bar {[round(x, 3) for x in m]} kg outside {lo}-{hi}x nominal"
    J = vals.get("J_bar_kg_m2")
    if J is not None:
        lo, hi = bounds.inertia_ratio
        if any(x / j0 < lo or x / j0 > hi for x, j0 in zip(J, _floats(nominal_inertia_kg_m2))):
            return f"J_bar outside {lo}-{hi}x nominal"
    px = vals.get("phi_x_bar_m_s2")
    if px is not None and max(map(abs, px)) > bounds.phi_x_max_m_s2:
        return f"|phi_x_bar| {max(map(abs, px)):.1f} m/s^2 > {bounds.phi_x_max_m_s2}"
    pR = vals.get("phi_R_bar_rad_s2")
    if pR is not None and max(map(abs, pR)) > bounds.phi_R_max_rad_s2:
        return f"|phi_R_bar| {max(map(abs, pR)):.1f} rad/s^2 > {bounds.phi_R_max_rad_s2}"
    return None


def refusal_action(refusals_so_far: int, cfg: SafetyConfig) -> str:
    """``"retry"`` or ``"abort"`` after the ``refusals_so_far``-th refusal of one command."""
    if cfg.on_refusal == "abort":
        return "abort"
    return "retry" if refusals_so_far < cfg.command_attempts else "abort"
