"""Controller settings: ``configs/controllers/*.toml`` -> :class:`~sanm_companion.core.settings.ControllerConfig`
(the type lives in the control core; this module loads and checks files).

Gains are at acceleration level (per unit mass / inertia), as SANM's laws are written;
the geometric baselines multiply them by the nominal mass and inertia, so every
controller shares the same gains where the structure is the same.

File format (every key optional except where marked; defaults in ``default.toml``)::

    [position]
    k_p_s2 = [16.0, 16.0, 16.0]     # per NED axis, 1/s^2
    k_d_s = [5.6, 5.6, 5.6]         # 1/s
    [attitude]
    k_R_s2 = 107.0                  # 1/s^2
    k_Omega_s = 31.0                # 1/s
    [integral]                      # geometric-integral only
    k_i_x_s3 = [4.0, 4.0, 4.0]      # position integral gain, 1/s^3
    k_i_R_s2 = 40.0                 # attitude integral gain (on e_Omega + c_R e_R), 1/s^2
    limit_x_m_s = 2.0               # |integral of e_x| bound per axis, m s
    limit_R_rad = 1.0               # |integral of e_Omega + c_R e_R| bound per axis, rad
    [sanm]
    c_R_s = 2.75                    # c_R, 1/s (inside the paper's bound, checked at load)
    Q_diag = [1e-6, 1e-6]           # Q_j = diag(q1, q2), same for every axis (scale set by Xi)
    eta_m = 2e-6                    # mass slice adaptation constant (scales with Q)
    eta_J = 0.005                   # inertia slice adaptation constant
    m_max_ratio = 2.0               # m_max = ratio * nominal mass
    m_min_ratio = 0.5               # lower projection bound (the proof assumes one)
    J_max_ratio = 3.0
    J_min_ratio = 0.3
    s_m = 5e-7                      # scaling factor of the m_max case (scales with Q)
    s_J = 0.05
    gamma_x = [1.5e8, 1.5e8, 1.5e8] # W_x learning rates per axis (scale with 1/Q)
    gamma_R = [200.0, 200.0, 200.0] # W_R learning rates per axis
    r_w_x = 20.0                    # |W_x| bound (projection)
    r_w_R = 200.0                   # |W_R| bound (projection)
    dt_max_s = 0.05                 # longest step the laws integrate over
    omega_c = "full"                # or "held": Omega_c with m_bar, phi_x_bar held constant
    [sanm.leakage]                  # sigma-modification, 1/s (ours, beyond the paper; 0 = off)
    sigma_m = 0.0
    sigma_J = 0.0
    sigma_W_x = 0.0
    sigma_W_R = 0.0
    [sanm.stability]                # the domain of the paper's conditions (ours)
    psi_R_max = 1.0                 # Psi_R bound, (0, 2); 1 = the paper's D_0 (90 deg)
    e_x_max_m = 0.5                 # |e_x[j]| bound, m
    e_v_max_m_s = 1.0               # |e_v[j]| bound, m/s
    a_d_max_m_s2 = 5.0              # |xdd_d[j]| bound of the trajectories flown, m/s^2
    unchecked = false               # true: fly settings outside the conditions on purpose
    hold_outside = true             # the adaptive laws hold outside this domain
    [sanm.slices]                   # each of the 12 slices on or off, per axis
    mass = [true, true, true]
    inertia = [true, true, true]
    net_x = [true, true, true]
    net_R = [true, true, true]
    [sanm.network_x]
    neurons = 5                     # or give centres/widths explicitly
    input_scale = [0.5, 1.0]        # (e_x m, e_v m/s) that map to 1.0
    centres = [[0,0],[1,1],...]     # optional, (l, 2) in scaled units
    widths = [1.0, ...]             # optional, (l,) in scaled units
    [sanm.network_R]
    neurons = 5
    input_scale = [0.2, 2.0]        # (e_R, e_Omega rad/s)
    [prediction]                    # every controller (ours, beyond the paper)
    delay_s = 0.0                   # actuator delay the state predictor compensates, s (0 = off)

At load the paper's sufficient conditions are evaluated (``core/stability.py``): c_R below
eq. (cR bound) and the coupling term Xi below eq. (Xi bound); a file outside them is
refused naming the key and the bound unless ``[sanm.stability] unchecked = true``.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from sanm_companion.config.paths import resolve_config
from sanm_companion.config.validate import Table
from sanm_companion.core.settings import (
    MAX_PREDICTION_DELAY_S,
    ControllerConfig,
    IntegralConfig,
    NetworkConfig,
    SanmConfig,
    SliceMask,
    default_centres,
)
from sanm_companion.core.stability import StabilityDomain, StabilityReport, stability_report

__all__ = ["load_controller_config", "controller_config_from_table"]

# Ranges of the gains (ours, in the file's per-unit-mass/inertia units): far outside any
# tuning that flies, and inside what the laws can integrate in floats (a gain of 1e300
# overflowed the Lyapunov solution; 1e-300 left Lambda_j numerically singular). Q, eta_m,
# s_m and gamma_x scale together (docs/controller.md: the paper's coupling bound fixes Q's
# size), hence their wide ranges.
GAIN_MIN = 1e-3
MAX_NEURONS = 400

def load_controller_config(name_or_path: str | os.PathLike = "default",
                           relative_to: Path | None = None) -> ControllerConfig:
    """Load controller settings by built-in name (``"default"``) or path."""
    path = resolve_config(name_or_path, "controllers", relative_to)
    return controller_config_from_table(Table.load(path))


def _network(t: Table, default_scale) -> NetworkConfig:
    neurons = t.int("neurons", 5, lo=1, hi=MAX_NEURONS)
    scale = t.vector("input_scale", 2, default_scale, lo=1e-6, hi=1e6)
    c_def, w_def = default_centres(neurons)
    if t.has("centres"):
        c = t.matrix("centres", (None, 2))
        if not 1 <= len(c) <= MAX_NEURONS:
            raise t.error("centres", f"1 to {MAX_NEURONS} centres, got {len(c)}")
        if float(np.abs(c).max()) > 1e3:
            raise t.error("centres", "centres are in scaled input units: within +-1000")
        if t.has("neurons") and len(c) != neurons:
            raise t.error("centres", f"{len(c)} centres given but neurons = {neurons}")
    else:
        c = c_def
    if t.has("widths"):
        w = t.vector("widths", len(c), lo=1e-6, hi=1e3)
    else:
        w = w_def if len(c) == len(c_def) else np.ones(len(c))
    t.done()
    return NetworkConfig(c, w, scale)


def _bools(t: Table, key: str) -> tuple[bool, bool, bool]:
    v = t.raw(key, [True, True, True])
    if isinstance(v, bool):
        return (v, v, v)
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(x, bool) for x in v):
        raise t.error(key, "expected true/false or a list of 3 booleans (per axis)")
    return (v[0], v[1], v[2])


def controller_config_from_table(t: Table) -> ControllerConfig:
    """Validate a parsed controller file; refuses unknown keys and out-of-range values."""
    pos = t.section("position", {})
    k_p = pos.vector("k_p_s2", 3, [16.0, 16.0, 16.0], lo=GAIN_MIN, hi=1e4)
    k_d = pos.vector("k_d_s", 3, [5.6, 5.6, 5.6], lo=GAIN_MIN, hi=1e3)
    pos.done()
    att = t.section("attitude", {})
    k_R = att.float("k_R_s2", 107.0, lo=GAIN_MIN, hi=1e5)
    k_Om = att.float("k_Omega_s", 31.0, lo=GAIN_MIN, hi=1e4)
    att.done()
    it = t.section("integral", {})
    integral = IntegralConfig(
        k_i_x_s3=it.vector("k_i_x_s3", 3, [4.0, 4.0, 4.0], lo=0.0, hi=1e4),
        k_i_R_s2=it.float("k_i_R_s2", 40.0, lo=0.0, hi=1e5),
        limit_x_m_s=it.float("limit_x_m_s", 2.0, lo=0.0, lo_open=True, hi=1e3),
        limit_R_rad=it.float("limit_R_rad", 1.0, lo=0.0, lo_open=True, hi=1e3),
    )
    it.done()
    s = t.section("sanm", {})
    c_R = s.float("c_R_s", 2.75, lo=GAIN_MIN, hi=1e3)
    Q = s.vector("Q_diag", 2, [1.0e-6, 1.0e-6], lo=1e-12, hi=1e6)
    sl = s.section("slices", {})
    slices = SliceMask(_bools(sl, "mass"), _bools(sl, "inertia"), _bools(sl, "net_x"), _bools(sl, "net_R"))
    sl.done()
    m_min = s.float("m_min_ratio", 0.5, lo=0.01, hi=1.0)
    m_max = s.float("m_max_ratio", 2.0, lo=1.0, hi=100.0)
    J_min = s.float("J_min_ratio", 0.3, lo=0.01, hi=1.0)
    J_max = s.float("J_max_ratio", 3.0, lo=1.0, hi=100.0)
    lk = s.section("leakage", {})
    sanm = SanmConfig(
        c_R_s=c_R,
        Q_diag=(float(Q[0]), float(Q[1])),
        eta_m=s.float("eta_m", 2.0e-6, lo=1e-15, hi=1e6),
        eta_J=s.float("eta_J", 0.005, lo=1e-9, hi=1e6),
        m_max_ratio=m_max,
        m_min_ratio=m_min,
        J_max_ratio=J_max,
        J_min_ratio=J_min,
        s_m=s.float("s_m", 5.0e-7, lo=0.0, hi=1e4),
        s_J=s.float("s_J", 0.05, lo=0.0, hi=1e4),
        gamma_x=s.vector("gamma_x", 3, [1.5e8, 1.5e8, 1.5e8], lo=0.0, hi=1e14),
        gamma_R=s.vector("gamma_R", 3, [200.0, 200.0, 200.0], lo=0.0, hi=1e8),
        r_w_x=s.float("r_w_x", 20.0, lo=0.0, lo_open=True, hi=1e6),
        r_w_R=s.float("r_w_R", 200.0, lo=0.0, lo_open=True, hi=1e6),
        dt_max_s=s.float("dt_max_s", 0.05, lo=0.0, lo_open=True, hi=1.0),
        slices=slices,
        network_x=_network(s.section("network_x", {}), [0.5, 1.0]),
        network_R=_network(s.section("network_R", {}), [0.2, 2.0]),
        omega_c=s.str("omega_c", "full", choices=("full", "held")),
        sigma_m=lk.float("sigma_m", 0.0, lo=0.0),
        sigma_J=lk.float("sigma_J", 0.0, lo=0.0),
        sigma_W_x=lk.float("sigma_W_x", 0.0, lo=0.0),
        sigma_W_R=lk.float("sigma_W_R", 0.0, lo=0.0),
    )
    lk.done()
    stab = s.section("stability", {})
    domain = StabilityDomain(
        psi_R_max=stab.float("psi_R_max", 1.0, lo=0.0, lo_open=True, hi=2.0, hi_open=True),
        e_x_max_m=stab.float("e_x_max_m", 0.5, lo=0.0, lo_open=True),
        e_v_max_m_s=stab.float("e_v_max_m_s", 1.0, lo=0.0, lo_open=True),
        a_d_max_m_s2=stab.float("a_d_max_m_s2", 5.0, lo=0.0),
    )
    unchecked = stab.bool("unchecked", False)
    hold_outside = stab.bool("hold_outside", True)
    stab.done()
    s.done()
    pr = t.section("prediction", {})
    delay = pr.float("delay_s", 0.0, lo=0.0, hi=MAX_PREDICTION_DELAY_S)
    pr.done()
    t.done()
    sanm = replace(sanm, hold_outside_domain=hold_outside)
    report = stability_report(k_p, k_d, k_R, k_Om, c_R, sanm.Q_diag, m_max, m_min, sanm.r_w_x,
                              sanm.network_x.centres, sanm.network_x.widths, domain)
    if not unchecked:
        _refuse_outside(t, report, k_R, k_Om, c_R)
    return ControllerConfig(k_p, k_d, k_R, k_Om, integral, sanm, source=t.file, prediction_delay_s=delay,
                            stability_domain=domain, stability_unchecked=unchecked)


def _refuse_outside(t: Table, r: StabilityReport, k_R: float, k_Om: float, c_R: float) -> None:
    """Refuse gains outside the paper's sufficient conditions (file, key and bound named)."""
    hint = " (sanm.stability.unchecked = true flies it on purpose)"
    if not r.c_R_ok:
        which = min(r.c_R_terms, key=lambda k: r.c_R_terms[k])
        raise t.error("sanm.c_R_s", f"{c_R:g} is outside the paper's condition c_R < {r.c_R_bound:.6g} "
                      f"(eq. cR bound: the smallest term is {which} with k_R = {k_R:g}, "
                      f"k_Omega = {k_Om:g})" + hint)
    if not r.xi_ok:
        raise t.error("sanm.Q_diag", f"coupling term Xi = {r.xi:.4g} is not below the paper's bound "
                      f"{r.xi_bound:.4g} (eq. Xi bound with k_R = {k_R:g}, k_Omega = {k_Om:g}, "
                      f"c_R = {c_R:g}; Xi scales with Q: scale Q_diag down, eta_m down and gamma_x up "
                      "by the same factor to keep the same controller)" + hint)
