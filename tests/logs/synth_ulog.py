"""A synthetic PX4 flight written as a ULog (by tests/logs/ulog_writer.py), truth kept beside it.

Topics with the PX4 v1.13 field names the log tools read: vehicle_local_position,
vehicle_attitude, vehicle_status, vehicle_local_position_setpoint, actuator_outputs,
debug_array (the companion's SANM array as PX4 logs what it receives, plus an array of
another name that must be left alone). Every number is chosen here, so tests compare
the tools' results with values computed from these arrays, never from the log.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sanm_companion.mavlink import layout
from tests.logs.ulog_writer import Topic, ULogWriter

T0_US = 5_000_000                 # first sample 5 s after PX4 boot
POS_HZ = 50.0
SANM_HZ = 100.0
DURATION_S = 12.0
GAP = (6.0, 6.3)                  # vehicle_local_position missing in [6.0, 6.3)
SANM_DELAY_US = 1500              # the array reaches PX4 1.5 ms after the state it answers
STATUS = [  # (t_s, nav_state, arming_state)
    (0.0, 2, 1), (1.0, 2, 2), (2.0, 14, 2), (10.0, 18, 2), (11.5, 18, 1)]
PHASES = [(0.0, "prestream"), (1.0, "arming"), (2.0, "takeoff"), (4.0, "trajectory"), (10.0, "land")]
LOGGED = [(1.0, 6, "Armed by external command"), (10.0, 4, "Landing detected soon")]
TRUE_MASS_KG = 1.5

LOCAL_POSITION = Topic("vehicle_local_position", [
    ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float", "x"), ("float", "y"),
    ("float", "z"), ("float", "vx"), ("float", "vy"), ("float", "vz"), ("float", "heading"),
    ("bool", "xy_valid"), ("bool", "z_valid"), ("uint8_t[6]", "_padding0")])
ATTITUDE = Topic("vehicle_attitude", [
    ("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[4]", "q"),
    ("float[4]", "delta_q_reset"), ("uint8_t", "quat_reset_counter"), ("uint8_t[7]", "_padding0")])
STATUS_T = Topic("vehicle_status", [
    ("uint64_t", "timestamp"), ("uint8_t", "nav_state"), ("uint8_t", "arming_state"),
    ("uint8_t[6]", "_padding0")])
SETPOINT = Topic("vehicle_local_position_setpoint", [
    ("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"), ("float", "yaw"),
    ("float", "vx"), ("float", "vy"), ("float", "vz"), ("float[3]", "acceleration"),
    ("float[3]", "thrust"), ("uint8_t[4]", "_padding0")])
ATT_SETPOINT = Topic("vehicle_attitude_setpoint", [
    ("uint64_t", "timestamp"), ("float", "roll_body"), ("float", "pitch_body"), ("float", "yaw_body"),
    ("float", "yaw_sp_move_rate"), ("float[4]", "q_d"), ("float[3]", "thrust_body"), ("bool", "reset_integral"),
    ("bool", "fw_control_yaw"), ("uint8_t[6]", "_padding0")])
OUTPUTS = Topic("actuator_outputs", [
    ("uint64_t", "timestamp"), ("uint32_t", "noutputs"), ("float[16]", "output"), ("uint8_t[4]", "_padding0")])
DEBUG_ARRAY = Topic("debug_array", [
    ("uint64_t", "timestamp"), ("uint16_t", "id"), ("char[10]", "name"), ("float[58]", "data"),
    ("uint8_t[6]", "_padding0")])


@dataclass
class ULogFlight:
    """The truth of the synthetic ULog flight."""

    path: str
    data: bytes
    t_pos_us: np.ndarray          # (N,) vehicle_local_position timestamps
    pos_ned_m: np.ndarray         # (N, 3)
    t_sanm_us: np.ndarray         # (M,) debug_array timestamps (receive time)
    sanm_t_s: np.ndarray          # (M,) the array's own t_s (state time)
    e_x_m: np.ndarray             # (M, 3)
    psi_R: np.ndarray             # (M,)
    saturated: np.ndarray         # (M,)
    phase: list                   # (M,) names
    m_bar_kg: np.ndarray          # (M, 3)
    x_d_ned_m: np.ndarray         # (M, 3)
    max_tilt_deg: float
    att_err_deg: np.ndarray       # angle between vehicle_attitude and the setpoint in force, deg
    n_outputs: int
    counts: dict                  # topic -> samples


def phase_at(t: float) -> str:
    cur = PHASES[0][1]
    for t0, name in PHASES:
        if t >= t0:
            cur = name
    return cur


def status_at(t: float):
    cur = STATUS[0]
    for s in STATUS:
        if t >= s[0]:
            cur = s
    return cur


def reference(t: float) -> np.ndarray:
    """Reference position x_d(t), NED, m: a 1 m circle at 2 m altitude."""
    return np.array([math.cos(0.5 * t), math.sin(0.5 * t), -2.0])


def write_ulog(path, seed: int = 11) -> ULogFlight:
    rng = np.random.default_rng(seed)
    w = ULogWriter(start_us=T0_US - 100_000)
    w.info("sys_name", "PX4")
    w.info("ver_sw", "1.13.3-synthetic")
    w.info("ver_hw", "PX4_SITL")
    w.parameter("COM_OF_LOSS_T", 1.0)
    w.parameter("MAV_SYS_ID", 1)
    ids = {t.name: w.add_topic(t) for t in (LOCAL_POSITION, ATTITUDE, STATUS_T, SETPOINT, OUTPUTS, ATT_SETPOINT)}
    dbg = w.add_topic(DEBUG_ARRAY)
    events: list[tuple[int, int, Callable[..., None]]] = []   # (t_us, order, callable)
    t_pos, pos = [], []
    n_pos = int(DURATION_S * POS_HZ)
    for k in range(n_pos):
        t = k / POS_HZ
        if GAP[0] <= t < GAP[1]:
            continue
        tu = T0_US + int(round(t * 1e6))
        p = reference(t) + rng.normal(0.0, 0.05, 3)
        t_pos.append(tu)
        pos.append(p)
        events.append((tu, 0, lambda tu=tu, p=p: w.data(ids["vehicle_local_position"], [
            tu, tu - 2000, p[0], p[1], p[2], 0.1, 0.2, 0.3, 0.5, True, True, [0] * 6])))
        sp = reference(t)
        events.append((tu, 1, lambda tu=tu, sp=sp: w.data(ids["vehicle_local_position_setpoint"], [
            tu, sp[0], sp[1], sp[2], 0.0, math.nan, math.nan, math.nan, [0, 0, 0], [0, 0, -0.5], [0] * 4])))
    max_tilt = 0.0
    att_err = []
    for k in range(int(DURATION_S * POS_HZ)):
        t = k / POS_HZ
        tu = T0_US + int(round(t * 1e6)) + 100
        tilt = math.radians(10.0 * math.sin(0.3 * t))         # roll only
        max_tilt = max(max_tilt, abs(math.degrees(tilt)))
        q = [math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0]
        events.append((tu, 2, lambda tu=tu, q=q: w.data(ids["vehicle_attitude"], [
            tu, tu - 1000, q, [1, 0, 0, 0], 0, [0] * 7])))
        att_err.append(abs(math.degrees(tilt)))    # the setpoint is level: the error is the tilt
        events.append((tu - 50, 2, lambda tu=tu: w.data(ids["vehicle_attitude_setpoint"], [
            tu - 50, 0.0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -0.5], False, False])))
        out = [1500.0 + 100 * math.sin(t + i) for i in range(4)] + [0.0] * 12
        events.append((tu + 50, 3, lambda tu=tu, out=out: w.data(ids["actuator_outputs"], [tu + 50, 4, out, [0] * 4])))
    prev = None
    for k in range(int(DURATION_S * 10)):
        t = k / 10.0
        s = status_at(t)
        tu = T0_US + int(round(t * 1e6)) + 200
        events.append((tu, 4, lambda tu=tu, s=s: w.data(ids["vehicle_status"], [tu, s[1], s[2], [0] * 6])))
        prev = s
    del prev
    n_sanm = int(DURATION_S * SANM_HZ)
    t_sanm, sanm_t, e_x, psi, sat, phases, mbar, xd = [], [], [], [], [], [], [], []
    for k in range(n_sanm):
        t = k / SANM_HZ
        t_state = T0_US + int(round(t * 1e6))
        tu = t_state + SANM_DELAY_US
        ph = phase_at(t)
        scale = 3.0 if ph == "trajectory" else 1.0
        e = rng.normal(0.0, 0.05 * scale, 3)
        ps = float(1.0 - math.cos(math.radians(abs(rng.normal(0.0, 3.0)))))
        st = 1.0 if rng.random() < 0.1 else 0.0
        mb = np.full(3, 1.4 + 0.1 * t / DURATION_S)
        x_d = reference(t)
        values: dict[str, float | Sequence[float] | np.ndarray]   # layout.pack's argument
        values = {"t_s": t_state * 1e-6, "x_d_ned_m": x_d, "v_d_ned_m_s": [0, 0, 0], "e_x_m": e,
                  "e_v_m_s": [0, 0, 0], "e_R": [0, 0, 0], "e_Omega_rad_s": [0, 0, 0], "m_bar_kg": mb,
                  "J_bar_kg_m2": [0.03, 0.03, 0.05], "phi_x_bar_m_s2": [0.1, 0, 0],
                  "phi_R_bar_rad_s2": [0, 0, 0], "F_d_ned_N": [0, 0, -15], "M_d_frd_Nm": [0, 0, 0],
                  "f_d_N": 15.0, "f_achieved_N": 15.0, "M_achieved_frd_Nm": [0, 0, 0],
                  "motor_cmd": [0.5] * 4, "saturated": st, "controller": float(layout.CONTROLLER_CODES["sanm"]),
                  "phase": float(layout.PHASE_CODES[ph]), "dt_s": 0.01, "psi_R": ps}
        data = np.asarray(layout.pack(layout.SANM_ARRAY_ID, values), dtype=np.float32)
        t_sanm.append(tu)
        sanm_t.append(float(np.float32(t_state * 1e-6)))
        e_x.append(data[_off("e_x_m"):_off("e_x_m") + 3].astype(float))
        psi.append(float(data[_off("psi_R")]))
        sat.append(st)
        phases.append(ph)
        mbar.append(data[_off("m_bar_kg"):_off("m_bar_kg") + 3].astype(float))
        xd.append(data[_off("x_d_ned_m"):_off("x_d_ned_m") + 3].astype(float))
        events.append((tu, 5, lambda tu=tu, data=data: w.data(dbg, [
            tu, layout.SANM_ARRAY_ID, b"SANM", [float(x) for x in data], [0] * 6])))
        if k % 50 == 0:   # an array of another name: PX4 logs it too, the tools leave it alone
            events.append((tu, 6, lambda tu=tu: w.data(dbg, [tu, 7, b"OTHER", [1.0] * 58, [0] * 6])))
    for t, level, text in LOGGED:
        tu = T0_US + int(round(t * 1e6)) + 300
        events.append((tu, 7, lambda tu=tu, level=level, text=text: w.log(level, tu, text)))
    events.sort(key=lambda e: (e[0], e[1]))
    for i, (_, _, f) in enumerate(events):
        f()
        if i % 2000 == 1999:
            w.sync()
    raw = w.bytes()
    with open(path, "wb") as fh:
        fh.write(raw)
    counts = {"vehicle_local_position": len(t_pos), "vehicle_local_position_setpoint": len(t_pos),
              "vehicle_attitude": int(DURATION_S * POS_HZ), "actuator_outputs": int(DURATION_S * POS_HZ),
              "vehicle_attitude_setpoint": int(DURATION_S * POS_HZ),
              "vehicle_status": int(DURATION_S * 10), "debug_array": n_sanm + (n_sanm + 49) // 50}
    return ULogFlight(
        path=str(path), data=raw, t_pos_us=np.array(t_pos), pos_ned_m=np.array(pos),
        t_sanm_us=np.array(t_sanm), sanm_t_s=np.array(sanm_t), e_x_m=np.array(e_x), psi_R=np.array(psi),
        saturated=np.array(sat), phase=phases, m_bar_kg=np.array(mbar), x_d_ned_m=np.array(xd),
        max_tilt_deg=max_tilt, att_err_deg=np.array(att_err), n_outputs=4, counts=counts)


def _off(name: str) -> int:
    k = 0
    for n, length, _ in layout.SANM_FIELDS:
        if n == name:
            return k
        k += length
    raise KeyError(name)
