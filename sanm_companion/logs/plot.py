"""One-page flight figure from a tlog or a PX4 ULog (``sanm-companion log plot FILE -o OUT.png``).

Panels (titles are stable; tests look for them):

1. ``Path, top view``: flown north/east (vehicle's ODOMETRY, else LOCAL_POSITION_NED)
   against the reference ``x_d`` from the SANM array; east to the right, north up.
2. ``Altitude``: ``-z`` flown and referenced, m, against time.
3. ``Position error |e_x|``, m (SANM array).
4. ``Attitude error``: angle of ``R_c^T R``, deg, from ``psi_R`` (SANM array).
5. ``Mass estimate m_bar``, kg, per NED axis, with the true mass (TRUTH) dashed.
6. ``Inertia estimate J_bar``, kg m^2, per FRD axis, with the true inertia dashed.
7. ``Disturbance estimates``: ``phi_x_bar`` (m/s^2, NED) and ``phi_R_bar`` (rad/s^2, FRD).
8. ``Motor commands``: the SET_ACTUATOR_CONTROL_TARGET controls the companion sent
   (normalized [0, 1]), else the SANM array's ``motor_cmd``; for a ULog, PX4's
   ``actuator_outputs`` (PWM values in 1000..2000 us shown as 0..1, PX4's default
   PWM_MAIN_MIN/MAX; anything else as logged).

For a ULog the same panels come from PX4's topics: ``vehicle_local_position`` for the
flown path (with ``vehicle_local_position_setpoint`` as the reference when the log has
no SANM array), the ``debug_array`` SANM samples PX4 logged for errors and estimates,
``vehicle_status`` for the mode marks; time is PX4's boot clock since the first sample.

Time on every axis is ``t_rel_s`` (logger clock since the first record), except when
the vehicle's clock ran more than 10 % faster or slower than the logger's (a lockstep
simulation logged on wall time): then it is the vehicle's clock since the first
state, every record mapped through the state stream (logger time -> vehicle stamp,
interpolated; extrapolated at the measured clock ratio outside it). Mode and arm
changes from the vehicle's HEARTBEAT are marked on every time axis. A panel whose
data the log does not hold says so instead of being blank.

Rendering uses matplotlib's ``Figure`` with the Agg canvas directly: no pyplot, no
global backend switch, nothing happens at import time.
"""

from __future__ import annotations

import os

import numpy as np

from sanm_companion.logs.reader import Tlog
from sanm_companion.logs.summary import SANM_KEY, TRUTH_KEY, attitude_angle_from_psi_rad, summarize
from sanm_companion.logs.ulog import ULogFlight
from sanm_companion.logs.ulog_summary import attitude_error_deg, summarize_ulog

__all__ = ["plot_flight", "PANEL_TITLES"]

PANEL_TITLES = (
    "Path, top view", "Altitude", "Position error |e_x|", "Attitude error",
    "Mass estimate m_bar", "Inertia estimate J_bar", "Disturbance estimates", "Motor commands",
)


def _none(ax, text):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9,
            color="0.4", wrap=True)


def _time_base(pos, st):
    """(t_rel -> plotted time, axis label); see the module docstring."""
    ratio = st.get("vehicle_to_logger_clock") if st.get("available") else None
    if pos is None or len(pos) < 2 or ratio is None or abs(ratio - 1.0) <= 0.1:
        return (lambda t: np.asarray(t, dtype=float)), "t_rel, s (logger clock)"
    stamp = "time_s" if "time_s" in pos else "time_boot_s"
    tr = np.asarray(pos["t_rel_s"], dtype=float)
    tv = np.maximum.accumulate(np.asarray(pos[stamp], dtype=float))
    tv = tv - tv[0]

    def f(t):
        t = np.asarray(t, dtype=float)
        out = np.interp(t, tr, tv)
        out = np.where(t < tr[0], (t - tr[0]) * ratio, out)
        return np.where(t > tr[-1], tv[-1] + (t - tr[-1]) * ratio, out)
    return f, "t, s (vehicle clock since the first state)"


def _marks(ax, modes, tf, label: bool):
    if not modes:
        return
    t = tf([m["t_rel_s"] for m in modes])
    span = max(float(t[-1] - t[0]), 1e-9)
    for i, m in enumerate(modes):
        ax.axvline(t[i], color="0.55", lw=0.8, ls=":")
        # of changes closer than 2 % of the span, only the last one is named
        if label and (i + 1 == len(modes) or t[i + 1] - t[i] > 0.02 * span):
            ax.text(t[i], 1.0, f" {m['mode']}{'' if m['armed'] else ' (disarmed)'}",
                    transform=ax.get_xaxis_transform(), rotation=90, va="top", ha="left",
                    fontsize=7, color="0.3")


def plot_flight(tlog: Tlog | ULogFlight, out: str | os.PathLike, summary: dict | None = None,
                dpi: int = 110):
    """Render the flight figure to ``out`` (format from the suffix, e.g. .png/.pdf/.svg).

    Args:
        tlog: a read log.
        out: output path; parent folders are created.
        summary: a :func:`summarize` result to reuse (computed if None).

    Returns:
        the matplotlib ``Figure`` (already saved), for callers that inspect it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if summary is None:
        summary = summarize_ulog(tlog) if isinstance(tlog, ULogFlight) else summarize(tlog)
    s = summary
    veh = tuple(s["vehicle"]) if s["vehicle"] else (None, None)
    comp = tuple(s["companion"]) if s["companion"] else (None, None)
    modes = s["modes"]
    sanm = tlog.table(SANM_KEY, *comp)
    truth = tlog.table(TRUTH_KEY)
    st = s["state_stream"]
    ulog = getattr(tlog, "kind", "tlog") == "ulog"
    if not st.get("available"):
        pos = None
    elif ulog:
        pos = tlog.table(st["type"])
    else:
        pos = tlog.table(st["type"], *st["source"])

    fig = Figure(figsize=(14, 15), layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(4, 2)
    ax_top, ax_alt, ax_ex, ax_att, ax_m, ax_J, ax_phi, ax_mot = axs.ravel()
    for ax, title in zip(axs.ravel(), PANEL_TITLES, strict=True):
        ax.set_title(title, fontsize=10, loc="left")
        ax.grid(True, lw=0.4, alpha=0.5)
    tf, t_label = _time_base(pos, st)
    if ulog:
        t_label = "t_rel, s (PX4's clock since the first sample)"
    no_sanm = "no SANM array (DEBUG_FLOAT_ARRAY 'SANM') in this log"

    _plot_path(ax_top, ax_alt, tlog, pos, sanm, ulog, veh, tf)               # 1, 2
    _plot_errors(ax_ex, ax_att, tlog, sanm, ulog, tf, no_sanm)              # 3, 4
    _plot_estimates(ax_m, ax_J, ax_phi, sanm, truth, tf, no_sanm)           # 5-7
    _plot_motors(ax_mot, tlog, sanm, ulog, comp, tf)                        # 8

    time_axes = (ax_alt, ax_ex, ax_att, ax_m, ax_J, ax_phi, ax_mot)
    for ax in time_axes:
        _marks(ax, modes, tf, label=ax in (ax_alt, ax_mot))
        ax.set_xlabel(t_label)

    head = _headline(tlog, s, tf, t_label)
    fig.suptitle(head, fontsize=11)
    out = os.fspath(out)
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return fig


def _plot_path(ax_top, ax_alt, tlog, pos, sanm, ulog: bool, veh, tf) -> None:
    """Panels 1, 2: the path seen from above and the altitude, flown and referenced."""
    has_sanm = len(sanm) > 0
    if pos is not None and len(pos):
        ax_top.plot(pos["y_m"], pos["x_m"], lw=1.2, label="flown")
        ax_alt.plot(tf(pos["t_rel_s"]), -pos["z_m"], lw=1.2, label="flown")
    else:
        gp = tlog.table("GLOBAL_POSITION_INT", *veh)
        if len(gp):
            ax_alt.plot(tf(gp["t_rel_s"]), gp["relative_alt_m"], lw=1.2, label="flown (relative_alt)")
        _none(ax_top, "no local position (ODOMETRY / LOCAL_POSITION_NED) in this log")
    if has_sanm:
        xd = sanm["x_d_ned_m"]
        ax_top.plot(xd[:, 1], xd[:, 0], "--", lw=1.0, label="reference x_d")
        ax_alt.plot(tf(sanm["t_rel_s"]), -xd[:, 2], "--", lw=1.0, label="reference")
    elif ulog:
        lsp = tlog.table("vehicle_local_position_setpoint")
        if len(lsp) and "x_m" in lsp:
            ax_top.plot(lsp["y_m"], lsp["x_m"], "--", lw=1.0, label="PX4 position setpoint")
            ax_alt.plot(tf(lsp["t_rel_s"]), -np.asarray(lsp["z_m"], dtype=float), "--", lw=1.0,
                        label="PX4 position setpoint")
    ax_top.set_xlabel("east, m")
    ax_top.set_ylabel("north, m")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_alt.set_ylabel("altitude -z, m")
    for ax in (ax_top, ax_alt):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)


def _plot_errors(ax_ex, ax_att, tlog, sanm, ulog: bool, tf, no_sanm: str) -> None:
    """Panels 3, 4: position error |e_x| and the attitude error angle."""
    has_sanm = len(sanm) > 0
    if has_sanm:
        t = tf(sanm["t_rel_s"])
        ax_ex.plot(t, np.linalg.norm(sanm["e_x_m"], axis=1), lw=1.0)
        ax_att.plot(t, np.degrees(attitude_angle_from_psi_rad(sanm["psi_R"])), lw=1.0)
    else:
        _none(ax_ex, no_sanm)
        err = None
        if ulog:
            err = attitude_error_deg(tlog)
        if err is not None:
            ax_att.plot(tf(err[0]), err[1], lw=1.0, label="PX4: vehicle_attitude vs vehicle_attitude_setpoint")
            ax_att.legend(fontsize=7)
        else:
            _none(ax_att, no_sanm)
    ax_ex.set_ylabel("|e_x|, m")
    ax_att.set_ylabel("angle of R_c^T R, deg")


def _plot_estimates(ax_m, ax_J, ax_phi, sanm, truth, tf, no_sanm: str) -> None:
    """Panels 5-7: m_bar, J_bar (with the truth where logged) and the disturbance estimates."""
    has_sanm = len(sanm) > 0
    if has_sanm:
        t = tf(sanm["t_rel_s"])
        for j, a in enumerate("NED"):
            ax_m.plot(t, sanm["m_bar_kg"][:, j], lw=1.0, label=f"m_bar {a}")
        for j, a in enumerate("FRD"):
            ax_J.plot(t, sanm["J_bar_kg_m2"][:, j], lw=1.0, label=f"J_bar {a}")
        for j, a in enumerate("NED"):
            ax_phi.plot(t, sanm["phi_x_bar_m_s2"][:, j], color=f"C{j}", lw=1.0, label=f"phi_x {a}, m/s^2")
        for j, a in enumerate("FRD"):
            ax_phi.plot(t, sanm["phi_R_bar_rad_s2"][:, j], "--", color=f"C{j}", lw=1.0,
                        label=f"phi_R {a}, rad/s^2")
        if len(truth):
            ax_m.plot(tf(truth["t_rel_s"]), truth["mass_kg"], "k--", lw=1.0, label="true mass")
            for j in range(3):
                ax_J.plot(tf(truth["t_rel_s"]), truth["inertia_diag_kg_m2"][:, j], "--", color=f"C{j}",
                          lw=0.8, label="true J" if j == 0 else None)
        for ax in (ax_m, ax_J, ax_phi):
            ax.legend(fontsize=7, ncol=2)
    else:
        for ax in (ax_m, ax_J, ax_phi):
            _none(ax, no_sanm)
    ax_m.set_ylabel("kg")
    ax_J.set_ylabel("kg m^2")
    ax_phi.set_ylabel("m/s^2 (solid), rad/s^2 (dashed)")


def _plot_motors(ax_mot, tlog, sanm, ulog: bool, comp, tf) -> None:
    """Panel 8: motor commands (PX4's actuator_outputs, the daemon's setpoints or the SANM array)."""
    has_sanm = len(sanm) > 0
    sp = tlog.table("SET_ACTUATOR_CONTROL_TARGET", *comp) if not ulog else None
    ao = tlog.table("actuator_outputs") if ulog else None
    if ao is not None and len(ao) and "output" in ao:
        u = np.asarray(ao["output"], dtype=float)
        n_used = int(np.max(ao["noutputs"])) if "noutputs" in ao else u.shape[1]
        u = u[:, :max(1, min(n_used, u.shape[1]))]
        label = "actuator_outputs as logged"
        finite = u[np.isfinite(u)]
        if finite.size and finite.min() >= 900.0 and finite.max() <= 2100.0:
            u = (u - 1000.0) / 1000.0           # PWM 1000..2000 us -> 0..1 (PX4's PWM_MAIN_MIN/MAX defaults)
            label = "actuator_outputs, PWM 1000..2000 us as 0..1"
        for i in range(u.shape[1]):
            ax_mot.plot(tf(ao["t_rel_s"]), u[:, i], lw=0.8, label=f"motor {i + 1}")
        ax_mot.legend(fontsize=7, ncol=4, title=label, title_fontsize=7)
    elif sp is not None and len(sp):
        u = sp["controls"]
        used = [i for i in range(u.shape[1]) if np.any(u[:, i] != 0)] or list(range(4))
        for i in used:
            ax_mot.plot(tf(sp["t_rel_s"]), u[:, i], lw=0.8, label=f"motor {i + 1}")
        ax_mot.legend(fontsize=7, ncol=4)
    elif has_sanm:
        for i in range(sanm["motor_cmd"].shape[1]):
            ax_mot.plot(tf(sanm["t_rel_s"]), sanm["motor_cmd"][:, i], lw=0.8, label=f"motor {i + 1}")
        ax_mot.legend(fontsize=7, ncol=4)
    else:
        _none(ax_mot, "no motor commands (SET_ACTUATOR_CONTROL_TARGET or SANM) in this log")
    ax_mot.set_ylabel("normalized command")


def _headline(tlog, s: dict, tf, t_label: str) -> str:
    """The figure's title: file, duration, controller and overall tracking, damage."""
    tr = s["tracking"]
    head = f"{os.path.basename(tlog.path)}: {s['duration_s']:.1f} s logged"
    if t_label.startswith("t, s (vehicle"):
        head += f" ({float(tf(s['duration_s'])) - float(tf(0.0)):.1f} s on the vehicle's clock)"
    if tr.get("available"):
        o = tr["overall"]
        head += (f", {', '.join(tr['controller'])}, position RMSE {o['rmse_pos_m']:.3f} m, "
                 f"max {o['max_pos_err_m']:.3f} m")
    if s["read"]["damaged"]:
        head += f"  [damaged log: {s['read']['bytes_skipped']} bytes skipped]"
    return head
