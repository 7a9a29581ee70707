"""A synthetic flight written as a tlog, with the truth kept beside it.

The flight imitates the daemon's log (companion 1/191 and autopilot 1/1 in one file)
but every number is chosen here, so tests can compare the log tools' results with
values computed directly from these arrays, never from the log.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sanm_companion.mavlink import layout

T0_US = 1_700_000_000_000_000          # wall-clock start of the log, us
STATE_HZ = 100.0
DURATION_S = 15.0
GAP = (7.0, 7.1)                       # ODOMETRY missing for t in [7.0, 7.1)
MISSING_EVERY = 50                     # every 50th state gets no setpoint
LATE_EVERY = 37                        # every 37th state gets its setpoint after the next state
LATE_DELAY_S = 0.015
MODES = [  # (t_s, armed, main, sub) of the vehicle's heartbeat
    (0.0, False, 3, 0), (2.0, True, 3, 0), (3.0, True, 6, 0), (12.0, True, 4, 6), (14.0, False, 4, 6),
]
PHASES = [(0.0, "prestream"), (2.0, "arming"), (3.0, "takeoff"), (5.0, "trajectory"),
          (12.0, "land"), (14.0, "done")]
TRUE_MASS_KG = 1.6
TRUE_J = np.array([0.03, 0.031, 0.055])
STATUSTEXTS = [(2.0, 6, "Armed by external command"), (3.0, 6, "Offboard mode entered"),
               (12.0, 4, "Landing: this text is long enough to need two STATUSTEXT chunks in MAVLink 2")]


def mode_at(t: float):
    cur = MODES[0]
    for m in MODES:
        if t >= m[0]:
            cur = m
    return cur


def phase_at(t: float) -> str:
    cur = PHASES[0][1]
    for t0, name in PHASES:
        if t >= t0:
            cur = name
    return cur


@dataclass
class Flight:
    """The truth of a synthetic flight (all arrays over the states actually sent)."""

    path: str
    t_state_s: np.ndarray            # (N,) vehicle time of each state
    x_ned_m: np.ndarray              # (N, 3)
    x_d_ned_m: np.ndarray            # (N, 3)
    e_x_m: np.ndarray                # (N, 3)
    psi_R: np.ndarray                # (N,)
    phase: list[str]                 # (N,)
    saturated: np.ndarray            # (N,) bool
    m_bar_kg: np.ndarray             # (N, 3)
    J_bar_kg_m2: np.ndarray          # (N, 3)
    motor_cmd: np.ndarray            # (N, 4)
    has_setpoint: np.ndarray         # (N,) bool
    late: np.ndarray                 # (N,) bool
    n_setpoints: int
    counts: dict[str, int] = field(default_factory=dict)
    record_offsets: list[int] = field(default_factory=list)
    record_types: list[str] = field(default_factory=list)
    size: int = 0


class _Writer:
    def __init__(self, path, logger_rate: float = 1.0):
        self.logger_rate = logger_rate
        self.fh = open(path, "wb")  # noqa: SIM115  the writer's file; closed in close()
        self.mavs: dict[tuple[int, int], mavlink2.MAVLink] = {}   # (sysid, compid) -> its encoder
        self.counts: dict[str, int] = {}
        self.offsets: list[int] = []
        self.types: list[str] = []
        self.pos = 0

    def send(self, t_s: float, msg, sysid: int, compid: int):
        mav = self.mavs.get((sysid, compid))
        if mav is None:
            mav = self.mavs[(sysid, compid)] = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        rec = struct.pack(">Q", T0_US + int(round(t_s * self.logger_rate * 1e6))) + bytes(msg.pack(mav))
        self.offsets.append(self.pos)
        self.types.append(msg.get_type())
        self.fh.write(rec)
        self.pos += len(rec)
        self.counts[msg.get_type()] = self.counts.get(msg.get_type(), 0) + 1

    def close(self):
        self.fh.close()


def write_flight(path, seed: int = 7, logger_rate: float = 1.0, setpoint: str = "actuator") -> Flight:
    """Write the synthetic flight to ``path`` and return its truth.

    ``logger_rate`` < 1 stamps the tlog on a clock slower than the vehicle's (a lockstep
    simulation logged on wall time runs several times faster than real time).
    ``setpoint``: ``"actuator"`` (SET_ACTUATOR_CONTROL_TARGET, the state's stamp in us) or
    ``"attitude"`` (SET_ATTITUDE_TARGET body rates, the stamp in whole ms, as
    ``--output rates`` sends them)."""
    rng = np.random.default_rng(seed)
    w = _Writer(path, logger_rate)
    n_all = int(DURATION_S * STATE_HZ)
    t_all = np.arange(n_all) / STATE_HZ
    keep = ~((t_all >= GAP[0] - 1e-9) & (t_all < GAP[1] - 1e-9))
    t = t_all[keep]
    n = t.size
    # reference: climb to 2 m, then a 1.5 m circle, all NED
    x_d = np.zeros((n, 3))
    x_d[:, 2] = -np.clip((t - 3.0) / 2.0, 0, 1) * 2.0
    w_c = 2 * np.pi / 7.0
    in_traj = (t >= 5.0) & (t < 12.0)
    x_d[in_traj, 0] = 1.5 * np.sin(w_c * (t[in_traj] - 5.0))
    x_d[in_traj, 1] = 1.5 * (1 - np.cos(w_c * (t[in_traj] - 5.0)))
    e_x = rng.normal(0.0, 0.05, (n, 3)) * (1 + 2 * in_traj[:, None])
    x = x_d + e_x
    psi = np.abs(rng.normal(0, 0.01, n))
    phase = [phase_at(s) for s in t]
    sat = rng.random(n) < 0.1
    m_bar = 1.5 + 0.1 * (1 - np.exp(-t / 4.0))[:, None] * np.array([0.9, 1.0, 1.1])
    J_bar = np.array([0.028, 0.029, 0.05]) + 0.002 * (1 - np.exp(-t / 4.0))[:, None]
    motor = np.clip(0.5 + 0.1 * rng.normal(size=(n, 4)), 0, 1)
    idx = np.arange(n)
    has_sp = (idx % MISSING_EVERY) != (MISSING_EVERY - 1)
    late = has_sp & ((idx % LATE_EVERY) == 5)
    n_sp = 0

    next_hb, next_truth, si = 0.0, 0.0, 0
    texts = list(STATUSTEXTS)
    pending: list[tuple[float, list]] = []   # late setpoints: (t_write_s, [(msg, sysid, compid)])

    def flush(upto_s):
        while pending and pending[0][0] <= upto_s:
            ts, msgs = pending.pop(0)
            for m, s_, c_ in msgs:
                w.send(ts, m, s_, c_)

    for k in range(n):
        tk = t[k]
        flush(tk)
        while next_hb <= tk:
            _, armed, main, sub = mode_at(next_hb)
            w.send(next_hb, mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                1 | (128 if armed else 0), (main << 16) | (sub << 24), 4, 3), 1, 1)
            w.send(next_hb, mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3), 1, 191)
            next_hb += 1.0
        while texts and texts[0][0] <= tk:
            _, sev, text = texts.pop(0)
            if len(text) <= 50:
                w.send(tk, mavlink2.MAVLink_statustext_message(sev, text.encode(), 0, 0), 1, 1)
            else:
                si += 1
                for c in range(0, len(text), 50):
                    w.send(tk, mavlink2.MAVLink_statustext_message(sev, text[c:c + 50].encode(), si, c // 50), 1, 1)
        tu = int(round(tk * 1e6))
        w.send(tk, mavlink2.MAVLink_odometry_message(
            tu, 1, 12, *x[k].astype(np.float32), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100), 1, 1)
        if tk >= next_truth:
            w.send(tk, mavlink2.MAVLink_debug_float_array_message(tu, b"TRUTH", 2, layout.pack(2, {
                "t_s": tk, "mass_kg": TRUE_MASS_KG, "inertia_diag_kg_m2": TRUE_J,
                "force_dist_ned_N": [0.1, 0.0, 0.0], "moment_dist_frd_Nm": [0.0, 0.0, 0.001],
                "x_ned_m": x[k], "v_ned_m_s": [0, 0, 0], "wind_ned_m_s": [0, 0, 0]})), 1, 1)
            next_truth += 0.1
        if has_sp[k]:
            ts = tk + (LATE_DELAY_S if late[k] else 0.0005)
            if setpoint == "attitude":
                sp = mavlink2.MAVLink_set_attitude_target_message(
                    tu // 1000, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.1, 0.0, float(motor[k].mean()))
            else:
                sp = mavlink2.MAVLink_set_actuator_control_target_message(tu, 0, 1, 1, list(motor[k]) + [0.0] * 4)
            n_sp += 1
            sanm = mavlink2.MAVLink_debug_float_array_message(tu, b"SANM", 1, layout.pack(1, {
                "t_s": tk, "x_d_ned_m": x_d[k], "v_d_ned_m_s": [0, 0, 0], "e_x_m": e_x[k],
                "e_v_m_s": [0, 0, 0], "e_R": [psi[k], 0, 0], "e_Omega_rad_s": [0, 0, 0],
                "m_bar_kg": m_bar[k], "J_bar_kg_m2": J_bar[k], "phi_x_bar_m_s2": [0.06, 0, 0],
                "phi_R_bar_rad_s2": [0, 0, 0.02], "F_d_ned_N": [0, 0, -15.0],
                "M_d_frd_Nm": [0, 0, 0], "f_d_N": 15.0, "f_achieved_N": 15.0,
                "M_achieved_frd_Nm": [0, 0, 0], "motor_cmd": motor[k],
                "saturated": float(sat[k]), "controller": 2.0,
                "phase": float(layout.PHASE_CODES[phase[k]]), "dt_s": 0.01, "psi_R": psi[k]}))
            if late[k]:
                pending.append((ts, [(sp, 1, 191), (sanm, 1, 191)]))
            else:
                w.send(ts, sp, 1, 191)
                w.send(ts, sanm, 1, 191)
    flush(float("inf"))
    w.close()
    # truth follows what was actually written (setpoints/SANM only where a setpoint was sent)
    return Flight(path=str(path), t_state_s=t, x_ned_m=x, x_d_ned_m=x_d, e_x_m=e_x, psi_R=psi,
                  phase=phase, saturated=sat, m_bar_kg=m_bar, J_bar_kg_m2=J_bar, motor_cmd=motor,
                  has_setpoint=has_sp, late=late, n_setpoints=n_sp, counts=dict(w.counts),
                  record_offsets=list(w.offsets), record_types=list(w.types), size=w.pos)


@dataclass
class GcsLog:
    """Truth of a GCS-link log (what MAVProxy records: no SANM array, no setpoints)."""

    path: str
    t_s: np.ndarray                  # (N,) logger time since start, s
    lat_e7: np.ndarray               # (N,) wire values as sent
    lon_e7: np.ndarray
    alt_mm: np.ndarray
    relative_alt_mm: np.ndarray
    vx_cms: np.ndarray
    hdg_cdeg: np.ndarray             # 65535 = unknown in some rows
    roll_rad: np.ndarray
    voltage_mv: int = 12150


def write_gcs_log(path, seed: int = 3, n: int = 200) -> GcsLog:
    """A 20 s GCS-link log at 10 Hz: HEARTBEAT (1 Hz), ATTITUDE, GLOBAL_POSITION_INT, SYS_STATUS."""
    rng = np.random.default_rng(seed)
    w = _Writer(path)
    t = np.arange(n) * 0.1
    lat = (473977420 + rng.integers(-5000, 5000, n)).astype(np.int64)
    lon = (85455940 + rng.integers(-5000, 5000, n)).astype(np.int64)
    alt = rng.integers(480000, 490000, n)
    rel = rng.integers(0, 10000, n)
    vx = rng.integers(-300, 300, n)
    hdg = rng.integers(0, 36000, n)
    hdg[::7] = 65535
    roll = rng.normal(0, 0.1, n)
    for k in range(n):
        if k % 10 == 0:
            w.send(t[k], mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 1 | 128, 4 << 16 | 3 << 24, 4, 3), 1, 1)
            w.send(t[k], mavlink2.MAVLink_sys_status_message(0, 0, 0, 500, 12150, -1, -1, 0, 0, 0, 0, 0, 0), 1, 1)
        w.send(t[k], mavlink2.MAVLink_attitude_message(int(t[k] * 1000), roll[k], 0.0, 0.5, 0.0, 0.0, 0.0), 1, 1)
        w.send(t[k], mavlink2.MAVLink_global_position_int_message(
            int(t[k] * 1000), int(lat[k]), int(lon[k]), int(alt[k]), int(rel[k]), int(vx[k]), 0, 0, int(hdg[k])), 1, 1)
    w.close()
    roll32 = roll.astype(np.float32).astype(float)
    return GcsLog(str(path), t, lat, lon, alt, rel, vx, hdg, roll32)
