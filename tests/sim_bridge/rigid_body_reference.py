"""A small, independent multirotor integrator (classical RK4) used as a test reference.

It shares no code with ``sim_bridge.vehicle``: plain numpy, SI units, NED/FRD frames,
attitude as a unit quaternion [w, x, y, z] (body FRD -> NED). Modelled: rigid body with
diagonal inertia, uniform gravity, rotor thrust ``c_T w^2`` along body -z at the rotor
hubs, reaction moment ``yaw_sign c_M w^2`` about body +z, first-order rotor lag with
separate up/down time constants (integrated as an ODE inside RK4), optional per-axis body
drag ``-0.5 rho |v_air| v_air CdA`` on the air-relative velocity, optional constant NED
force and body moment. No ground.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] -> rotation matrix (body -> NED)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass
class RefVehicle:
    """Parameters of the reference vehicle (SI; positions FRD relative to the CG)."""

    mass_kg: float
    J_diag: np.ndarray            # (3,)
    rotor_pos_frd_m: np.ndarray   # (n, 3)
    yaw_sign: np.ndarray          # (n,)
    c_T: float
    c_M: float
    tau_up_s: float
    tau_down_s: float
    g_m_s2: float = 9.80665
    rho_kg_m3: float = 1.225
    drag_area_m2: np.ndarray | None = None  # (3,) or None
    wind_ned_m_s: np.ndarray | None = None  # (3,) or None
    force_ned_N: np.ndarray | None = None   # (3,) or None
    moment_frd_Nm: np.ndarray | None = None  # (3,) or None


def _deriv(veh: RefVehicle, s: np.ndarray, w_cmd: np.ndarray) -> np.ndarray:
    n = len(w_cmd)
    v = s[3:6]
    q = s[6:10]
    Om = s[10:13]
    w = s[13:13 + n]
    R = quat_to_R(q)
    T = veh.c_T * w * w
    F_body = np.array([0.0, 0.0, -T.sum()])
    M = np.zeros(3)
    for i in range(n):
        M += np.cross(veh.rotor_pos_frd_m[i], np.array([0.0, 0.0, -T[i]]))
    M[2] += np.sum(veh.yaw_sign * veh.c_M * w * w)
    if veh.drag_area_m2 is not None:
        wind = veh.wind_ned_m_s if veh.wind_ned_m_s is not None else np.zeros(3)
        va = R.T @ (v - wind)
        F_body = F_body - 0.5 * veh.rho_kg_m3 * np.linalg.norm(va) * va * veh.drag_area_m2
    if veh.moment_frd_Nm is not None:
        M = M + veh.moment_frd_Nm
    F_ned = R @ F_body + np.array([0.0, 0.0, veh.mass_kg * veh.g_m_s2])
    if veh.force_ned_N is not None:
        F_ned = F_ned + veh.force_ned_N
    J = veh.J_diag
    Om_dot = (M - np.cross(Om, J * Om)) / J
    wq, xq, yq, zq = q
    p, qq, r = Om
    q_dot = 0.5 * np.array([
        -xq * p - yq * qq - zq * r,
        wq * p + yq * r - zq * qq,
        wq * qq + zq * p - xq * r,
        wq * r + xq * qq - yq * p,
    ])
    tau = np.where(w_cmd > w, veh.tau_up_s, veh.tau_down_s)
    w_dot = (w_cmd - w) / tau
    return np.concatenate([v, F_ned / veh.mass_kg, q_dot, Om_dot, w_dot])


def simulate(veh: RefVehicle, x0: np.ndarray, q0: np.ndarray, w0: np.ndarray,
             w_cmd_of_t: Callable[[float], np.ndarray], t_end_s: float, h_s: float) -> dict:
    """Integrate from rest-state (x0, q0, zero velocity and rate, rotor speeds w0) to t_end.

    Args:
        w_cmd_of_t: commanded rotor speeds (rad/s, (n,)) as a function of time; it is
            sampled at the start of each RK4 step and held over the step (so switch
            times should be multiples of ``h_s``).
        h_s: RK4 step, s.

    Returns:
        dict of arrays sampled at every step: t (N,), x (N,3), v (N,3), q (N,4), Omega (N,3), w (N,n).
    """
    n = len(w0)
    s = np.concatenate([x0, np.zeros(3), q0, np.zeros(3), w0]).astype(float)
    steps = int(round(t_end_s / h_s))
    out: dict[str, list] = {k: [] for k in ("t", "x", "v", "q", "Omega", "w")}

    def record(t, s):
        out["t"].append(t)
        out["x"].append(s[0:3].copy())
        out["v"].append(s[3:6].copy())
        out["q"].append(s[6:10] / np.linalg.norm(s[6:10]))
        out["Omega"].append(s[10:13].copy())
        out["w"].append(s[13:13 + n].copy())

    record(0.0, s)
    for k in range(steps):
        t = k * h_s
        u = np.asarray(w_cmd_of_t(t), dtype=float)
        k1 = _deriv(veh, s, u)
        k2 = _deriv(veh, s + 0.5 * h_s * k1, u)
        k3 = _deriv(veh, s + 0.5 * h_s * k2, u)
        k4 = _deriv(veh, s + h_s * k3, u)
        s = s + h_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        s[6:10] /= np.linalg.norm(s[6:10])
        record((k + 1) * h_s, s)
    return {k: np.array(v) for k, v in out.items()}
