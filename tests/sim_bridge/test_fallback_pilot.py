"""The emulated autopilot's own HOLD/LAND controller (PX4's cascade) against independent references.

* the pure position law against closed forms (hover, a pure offset, the tilt limit, the
  integral bounds, PX4's constrainXY);
* the closed loop on the bridge's JSBSim vehicle, in process, against the linearised cascade
  (per axis: ``e' = v``, ``v' = a``, ``a = K_vp (-K_p e - v) + I - K_vd f``, ``I' = K_vi (-K_p e - v)``,
  ``f`` the 5 Hz low-pass of ``v'``; solved with the matrix exponential), with the attitude and
  rate loops, the mixer and the motors ignored: HOLD from an offset and a velocity, a force step
  rejected by the integral (and not without it: ``e = d / (K_vp K_p)``), LAND at MPC_LAND_SPEED
  to touchdown, landing detection and disarm, the tilt limit, a hexacopter;
* a NaN never reaches a motor.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.core.types import VehicleState
from sim_bridge.autopilot.commander import Commander, Observation, OutputSource
from sim_bridge.autopilot.fallback import MAX_GAP_S, FallbackPilot, hover_thrust_of
from sim_bridge.autopilot.modes import FlightMode
from sim_bridge.autopilot.params import ParamStore
from sim_bridge.autopilot.px4_position import PositionSetpoint, Px4PositionControl, Px4PositionGains, constrain_xy
from sim_bridge.vehicle import JSBSimQuad
from sim_bridge.vehicle.disturbances import DisturbanceSpec, Profile

G = GRAVITY_M_S2
GAINS = Px4PositionGains()
TICK_S = 0.004          # the bridge's default control period (ODOMETRY at 250 Hz)
PHYSICS_HZ = 1000.0


@pytest.fixture(scope="module")
def iris():
    return load_vehicle("iris")


# ----------------------------------------------------------------------------- references
def linear_axis(kp, kvp, kvi, kvd, x0, ts, d_m_s2=0.0, lp_hz=5.0):
    """The linearised cascade on one axis: [e, v, I, f] at times ``ts`` (s) from ``x0``,
    with a constant disturbance acceleration ``d_m_s2`` acting from t = 0."""
    wc = 2.0 * math.pi * lp_hz
    a_row = np.array([-kvp * kp, -kvp, 1.0, -kvd, 1.0])                 # v' = a_cmd + d
    A = np.array([[0.0, 1.0, 0.0, 0.0, 0.0],
                  a_row,
                  [-kvi * kp, -kvi, 0.0, 0.0, 0.0],
                  wc * (a_row - np.array([0.0, 0.0, 0.0, 1.0, 0.0])),   # f' = wc (v' - f)
                  np.zeros(5)])
    w, V = np.linalg.eig(A[:4, :4]) if d_m_s2 == 0.0 else np.linalg.eig(A)
    z0 = np.array([*x0, d_m_s2])[: len(w)]
    Vi = np.linalg.inv(V)
    return np.array([(V @ (np.exp(w * t) * (Vi @ z0))).real for t in ts])


def linear_hold(axis, x0, ts, d_m_s2=0.0, kvi=None):
    """:func:`linear_axis` with PX4's horizontal (axis 0, 1) or vertical (2) default gains."""
    g = GAINS
    if axis < 2:
        return linear_axis(g.xy_p, g.xy_vel_p, g.xy_vel_i if kvi is None else kvi, g.xy_vel_d, x0, ts, d_m_s2)
    return linear_axis(g.z_p, g.z_vel_p, g.z_vel_i if kvi is None else kvi, g.z_vel_d, x0, ts, d_m_s2)


# ----------------------------------------------------------------------------- closed loop
def _obs(tr) -> Observation:
    return Observation(tr.t_s, tr.x_ned_m, tr.v_ned_m_s, tr.R, tr.on_ground)


class Flight:
    """The bridge's tick in process: the commander decides the source, HOLD/LAND fly the pilot."""

    def __init__(self, params, mode: FlightMode, x0, v0=(0.0, 0.0, 0.0), dist=None, pilot=None,
                 hold_ned_m=None, params_override=None):
        self.q = JSBSimQuad(params, dist, physics_rate_hz=PHYSICS_HZ, on_ground=False,
                            initial_position_ned_m=x0, initial_velocity_ned_m_s=v0)
        self.q.start()
        store = ParamStore()
        for k, v in (params_override or {}).items():
            assert store.set(k, v)[0]
        tr = self.q.truth()
        self.cmdr = Commander(store, _obs(tr))
        assert self.cmdr.command_arm(0.0, _obs(tr), arm=True, force=True) == 0
        assert self.cmdr.command_set_mode(0.0, _obs(tr), *mode.value) == 0
        if hold_ned_m is not None:
            self.cmdr.hold_x_ned_m = np.array(hold_ned_m, dtype=float)
        self.pilot = pilot if pilot is not None else FallbackPilot(params)
        self.n = len(params.rotors)
        self.log: list[tuple] = []   # (t, x(3), v(3), tilt, source, armed, on_ground, cmd, setpoint tilt or None)

    def run(self, duration_s: float):
        k = int(round(TICK_S * PHYSICS_HZ))
        for _ in range(int(round(duration_s / TICK_S))):
            src = self.cmdr.output_source()
            sp_tilt = None
            if src in (OutputSource.HOLD, OutputSource.LAND):
                cmd = self.pilot.step(src, self.cmdr, self.q.state())
                sp = self.pilot.last_setpoint
                assert sp is not None  # set by every step that flew (the states here are valid)
                sp_tilt = sp.tilt_rad
            else:
                cmd = np.zeros(self.n)
            assert cmd.shape == (self.n,) and np.all(np.isfinite(cmd)) and np.all((cmd >= 0) & (cmd <= 1))
            self.q.step(cmd, k)
            tr = self.q.truth()
            self.cmdr.update(tr.t_s, _obs(tr))
            tilt = math.acos(max(-1.0, min(1.0, tr.R[2, 2])))
            self.log.append((tr.t_s, tr.x_ned_m.copy(), tr.v_ned_m_s.copy(), tilt, src, self.cmdr.armed,
                             tr.on_ground, cmd, sp_tilt))
        return self

    def close(self):
        self.q.close()

    def arrays(self):
        t = np.array([r[0] for r in self.log])
        x = np.array([r[1] for r in self.log])
        v = np.array([r[2] for r in self.log])
        tilt = np.array([r[3] for r in self.log])
        return t, x, v, tilt


# ----------------------------------------------------------------------------- pure law
def test_pure_law_at_the_setpoint_hovers_level_with_the_heading():
    pc = Px4PositionControl(0.52)
    att = pc.update((1.0, 2.0, -5.0), (0.0, 0.0, 0.0), PositionSetpoint((1.0, 2.0, -5.0), yaw_rad=0.7), 0.0)
    assert att.thrust == pytest.approx(0.52, abs=1e-12) and att.tilt_rad == pytest.approx(0.0, abs=1e-12)
    w, x, y, z = att.q_wxyz
    assert (w, x, y, z) == pytest.approx((math.cos(0.35), 0.0, 0.0, math.sin(0.35)), abs=1e-12)


def test_pure_law_offset_gives_the_cascade_acceleration_tilt_and_thrust():
    """First step (no integral, no derivative): a = -K_vp K_p e; tilt atan(|a| / g); thrust h / cos(tilt);
    the desired body z axis along -(thrust vector) with the nose on the heading."""
    h, e = 0.52, np.array([0.8, -0.5, 0.3])
    pc = Px4PositionControl(h)
    sp = PositionSetpoint((0.0, 0.0, -5.0), yaw_rad=-1.2)
    att = pc.update(np.array([0.0, 0.0, -5.0]) + e, (0.0, 0.0, 0.0), sp, 0.0)
    a = -np.array([GAINS.xy_vel_p * GAINS.xy_p, GAINS.xy_vel_p * GAINS.xy_p, GAINS.z_vel_p * GAINS.z_p]) * e
    np.testing.assert_allclose(att.acc_sp_ned_m_s2, a, atol=1e-12)
    tilt = math.atan(math.hypot(a[0], a[1]) / G)
    assert att.tilt_rad == pytest.approx(tilt, abs=1e-12)
    assert att.thrust == pytest.approx((h - a[2] * h / G) / math.cos(tilt), rel=1e-12)
    w, x, y, z = att.q_wxyz
    Rd = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    thr = np.array(att.thrust_ned)
    np.testing.assert_allclose(Rd[:, 2], -thr / np.linalg.norm(thr), atol=1e-12)
    np.testing.assert_allclose(Rd.T @ Rd, np.eye(3), atol=1e-12)
    # body x lies in the vertical plane of the heading
    assert np.dot(Rd[:, 0], [-math.sin(-1.2), math.cos(-1.2), 0.0]) == pytest.approx(0.0, abs=1e-12)
    assert np.dot(Rd[:, 0], [math.cos(-1.2), math.sin(-1.2), 0.0]) > 0.9


def test_pure_law_tilt_and_velocity_limits():
    """100 m away: the velocity setpoint is MPC_XY_VEL_MAX along the error, the tilt exactly MPC_TILTMAX_AIR."""
    pc = Px4PositionControl(0.5)
    att = pc.update((100.0, -100.0, -5.0), (0.0, 0.0, 0.0), PositionSetpoint((0.0, 0.0, -5.0)), 0.0)
    vx, vy, vz = att.vel_sp_ned_m_s
    assert math.hypot(vx, vy) == pytest.approx(GAINS.xy_vel_max_m_s, rel=1e-12) and vx == pytest.approx(-vy)
    assert att.tilt_rad == pytest.approx(GAINS.tilt_max_rad, abs=1e-12)
    assert att.thrust == pytest.approx(0.5 / math.cos(GAINS.tilt_max_rad), rel=1e-12)
    # far below the setpoint: climb at MPC_Z_V_AUTO_UP, thrust capped at MPC_THR_MAX with the margin kept
    att = pc.update((0.0, 0.0, 50.0), (0.0, 0.0, 0.0), PositionSetpoint((0.0, 0.0, -5.0)), 0.0)
    assert att.vel_sp_ned_m_s[2] == pytest.approx(-GAINS.z_vel_max_up_m_s)
    assert att.thrust <= GAINS.thr_max + 1e-12


def test_constrain_xy_keeps_the_position_part_first():
    assert constrain_xy((1.0, 0.0), (0.5, 0.0), 2.0) == (1.5, 0.0)                   # fits
    assert constrain_xy((3.0, 4.0), (1.0, 0.0), 2.0) == pytest.approx((1.2, 1.6))    # v0 alone too long
    x, y = constrain_xy((1.0, 0.0), (0.0, 5.0), 2.0)                                 # v0 + s u1, |.| = 2
    assert x == pytest.approx(1.0) and y == pytest.approx(math.sqrt(3.0)) and math.hypot(x, y) == pytest.approx(2.0)


def test_integrals_stay_bounded_and_anti_windup_holds_them():
    """A vehicle stuck below and beside its setpoint for 60 s: |I_z| reaches g and stops there
    (hover 0.2: the thrust never saturates first), |I_xy| never exceeds g tan(tilt_max)."""
    pc = Px4PositionControl(0.2)
    sp = PositionSetpoint((0.0, 0.0, -5.0))
    worst_xy = 0.0
    for _ in range(15000):
        assert pc.update((-3.0, 2.0, -4.5), (0.0, 0.0, 0.0), sp, TICK_S) is not None
        worst_xy = max(worst_xy, math.hypot(*pc.vel_int[:2]))
    assert pc.vel_int[2] == pytest.approx(-G, abs=1e-12)
    assert worst_xy <= G * math.tan(GAINS.tilt_max_rad) + 1e-9


def test_pure_law_refuses_bad_inputs_without_touching_its_state():
    pc = Px4PositionControl(0.5)
    sp = PositionSetpoint((0.0, 0.0, -5.0))
    assert pc.update((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), sp, 0.0) is not None
    assert pc.update((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), sp, TICK_S) is not None
    before = (pc.vel_int, pc._vd_u, pc._vd_lp)
    bad = [((math.nan, 0.0, -5.0), (0.0, 0.0, 0.0), sp, TICK_S),
           ((1.0, 0.0, -5.0), (0.0, math.inf, 0.0), sp, TICK_S),
           ((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), PositionSetpoint((math.nan, 0.0, -5.0)), TICK_S),   # N without E
           ((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), PositionSetpoint((0.0, 0.0, math.nan)), TICK_S),    # z uncontrolled
           ((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), PositionSetpoint((0.0, 0.0, -5.0), yaw_rad=math.nan), TICK_S),
           ((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), sp, -TICK_S),
           ((1.0, 0.0, -5.0), (0.0, 0.0, 0.0), sp, math.nan),
           ((1.0, 0.0, -5.0), (1e308, 0.0, 0.0), sp, TICK_S)]                                      # overflows
    for args in bad:
        assert pc.update(*args) is None, args
        assert (pc.vel_int, pc._vd_u, pc._vd_lp) == before
    with pytest.raises(ValueError, match="hover thrust"):
        Px4PositionControl(1.2)
    with pytest.raises(ValueError, match="xy_vel_p"):
        Px4PositionControl(0.5, Px4PositionGains(xy_vel_p=0.0))


# ----------------------------------------------------------------------------- closed loop: HOLD
def test_hold_from_an_offset_and_a_velocity_follows_the_linearised_cascade(iris):
    """1 m / -0.6 m / 0.4 m off and moving at (0, 0.5, -0.3) m/s: each axis within 6 % of the
    initial offset (plus 3 cm) of the linear prediction; settled within 2 cm at 15 s."""
    e0 = np.array([1.0, -0.6, -0.4])
    v0 = np.array([0.0, 0.5, -0.3])
    hold = np.array([0.0, 0.0, -5.0])
    f = Flight(iris, FlightMode.HOLD, hold + e0, v0, hold_ned_m=hold).run(15.0)
    f.close()
    t, x, v, tilt = f.arrays()
    for axis in range(3):
        lin = linear_hold(axis, (e0[axis], v0[axis], 0.0, 0.0), t)
        dev = np.max(np.abs((x[:, axis] - hold[axis]) - lin[:, 0]))
        assert dev < 0.06 * max(abs(e0[axis]), 0.5) + 0.03, (axis, dev)
        assert abs(x[-1, axis] - hold[axis]) < abs(lin[-1, 0]) + 0.02, (axis, x[-1, axis])
    assert f.pilot.counts["episodes"] == 1 and f.pilot.counts["steps"] == len(t)
    # the hover command at rest is the physics' own: n c_T (u omega_max)^2 = m g
    u = f.log[-1][7]
    assert u == pytest.approx(np.full(4, math.sqrt(iris.mass_kg * G / (4 * iris.thrust_max_per_rotor_N))), rel=2e-3)


def test_a_force_step_is_rejected_by_the_velocity_integral(iris):
    """A 1.5 N north step on the 1.5 kg iris at t = 1 s (1 m/s^2): the peak follows the linear
    model (within 10 %; the attitude loop's lag makes it a little larger and earlier), the whole
    response within 15 % of that peak, and the error decays with the model's slow pole; with
    MPC_XY_VEL_I_ACC = 0 it stays at the P law's d / (K_vp K_p) instead."""
    d = 1.0
    dist = DisturbanceSpec(force_ned_N=Profile(kind="step", value=(d * iris.mass_kg, 0.0, 0.0), start_s=1.0))
    hold = np.array([0.0, 0.0, -5.0])
    f = Flight(iris, FlightMode.HOLD, hold, dist=dist, hold_ned_m=hold).run(16.0)
    f.close()
    t, x, _, _ = f.arrays()
    after = t >= 1.0
    lin = linear_hold(0, (0.0, 0.0, 0.0, 0.0), t[after] - 1.0, d_m_s2=d)
    e = x[after, 0] - hold[0]
    peak = np.max(lin[:, 0])
    assert np.max(e) == pytest.approx(peak, rel=0.10)
    assert np.max(np.abs(e - lin[:, 0])) < 0.15 * peak
    assert abs(e[-1] - lin[-1, 0]) < 0.005 and abs(e[-1]) < 0.03
    # the integral carries the force (-d at the end, as the model's), not the position error
    assert f.pilot.position.vel_int[0] == pytest.approx(lin[-1, 2], abs=0.01) and lin[-1, 2] < -0.95 * d
    f = Flight(iris, FlightMode.HOLD, hold, dist=dist, hold_ned_m=hold,
               pilot=FallbackPilot(iris, gains=Px4PositionGains(xy_vel_i=0.0))).run(9.0)
    f.close()
    t, x, _, _ = f.arrays()
    assert x[-1, 0] - hold[0] == pytest.approx(d / (GAINS.xy_vel_p * GAINS.xy_p), rel=0.03)


def test_hold_tilt_stays_within_MPC_TILTMAX_AIR(iris):
    """20 m away: the tilt setpoint sits at the 45 deg limit, never beyond; the vehicle follows it
    with the attitude loop's step overshoot (under 5 deg for the 0 -> 45 deg step at the start,
    within 1.5 deg after it), flies at most MPC_XY_VEL_MAX and holds its height within 0.2 m."""
    hold = np.array([0.0, 0.0, -10.0])
    f = Flight(iris, FlightMode.HOLD, hold + [20.0, 0.0, 0.0], hold_ned_m=hold).run(5.0)
    f.close()
    t, x, v, tilt = f.arrays()
    sp_tilt = np.array([r[8] for r in f.log])
    assert np.max(sp_tilt) == pytest.approx(GAINS.tilt_max_rad, abs=1e-12)   # reached, not exceeded
    assert math.degrees(np.max(tilt)) < 45.0 + 5.0
    assert math.degrees(np.max(tilt[t > 0.6])) < 45.0 + 1.5
    assert np.max(np.hypot(v[:, 0], v[:, 1])) < GAINS.xy_vel_max_m_s
    assert np.max(np.abs(x[:, 2] - hold[2])) < 0.2


def test_a_hexacopter_holds_on_its_own_mixer():
    """The vehicle-file geometry gives the mixer: six rotors in PX4's hex-X order hold position."""
    hexa = load_vehicle("hexa_x")
    hold = np.array([0.0, 0.0, -5.0])
    f = Flight(hexa, FlightMode.HOLD, hold + [0.6, -0.4, -0.3], (0.3, 0.0, 0.0), hold_ned_m=hold).run(12.0)
    f.close()
    t, x, v, tilt = f.arrays()
    assert np.linalg.norm(x[-1] - hold) < 0.03
    lin = linear_hold(0, (0.6, 0.3, 0.0, 0.0), t)
    assert np.max(np.abs(x[:, 0] - lin[:, 0])) < 0.08
    u = f.log[-1][7]
    assert u == pytest.approx(np.full(6, math.sqrt(hover_thrust_of(hexa))), rel=5e-3)


# ----------------------------------------------------------------------------- closed loop: LAND
@pytest.mark.parametrize("speed", [0.7, 1.2])
def test_land_descends_at_MPC_LAND_SPEED_touches_down_and_disarms(iris, speed):
    """From 6 m: the descent rate follows the vertical velocity PI's linear step response to
    MPC_LAND_SPEED (within 1 cm/s after the first 0.3 s; it overshoots by 8 % and settles with the
    PI's slow pole) and ends within 2 % of it; north/east held within 5 cm; touchdown when the
    model's height reaches the gear; landed 0.3 s later; disarmed COM_DISARM_LAND (2 s) after."""
    x0 = np.array([0.5, -0.5, -6.0])
    f = Flight(iris, FlightMode.LAND, x0, params_override={"MPC_LAND_SPEED": speed}).run(6.0 / speed + 3.0)
    f.close()
    t, x, v, tilt = f.arrays()
    src = [r[4] for r in f.log]
    ground = np.array([r[6] for r in f.log])
    armed = np.array([r[5] for r in f.log])
    gear_m = max(p[2] for p in iris.ground.positions_frd_m)
    # velocity-controlled axis: u = v - v_sp obeys the cascade with K_p = 0, u(0) = -speed
    lin = linear_axis(0.0, GAINS.z_vel_p, GAINS.z_vel_i, GAINS.z_vel_d, (0.0, -speed, 0.0, 0.0), t)
    air = -x[:, 2] > gear_m + 0.05
    desc = air & (t > 0.3)
    assert desc.sum() > 100
    assert np.max(np.abs(v[desc, 2] - (speed + lin[desc, 1]))) < 0.01
    assert np.max(np.abs(x[air, 2] - (x0[2] + speed * t[air] + lin[air, 0]))) < 0.03
    assert v[desc, 2][-1] == pytest.approx(speed, rel=0.02)
    assert np.max(np.hypot(x[:, 0] - x0[0], x[:, 1] - x0[1])) < 0.05
    assert ground.any()
    t_touch = t[np.argmax(ground)]
    t_model = t[np.argmax(x0[2] + speed * t + lin[:, 0] >= -gear_m)]
    assert t_touch == pytest.approx(t_model, abs=0.05)
    t_idle = t[src.index(OutputSource.IDLE)]
    assert t_touch + 0.3 - TICK_S <= t_idle < t_touch + 0.6
    assert not armed[-1]
    t_disarm = t[np.argmin(armed)]
    assert t_disarm == pytest.approx(t_idle + 2.0, abs=2 * TICK_S)
    assert any("Disarmed by landing detected" in m.text for m in f.cmdr.drain_messages())


# ----------------------------------------------------------------------------- NaN never reaches a motor
def _state(t, x=(0.0, 0.0, -5.0), v=(0.0, 0.0, 0.0), R=None, w=(0.0, 0.0, 0.0)):
    return VehicleState(t, np.array(x, float), np.array(v, float), np.eye(3) if R is None else np.array(R, float),
                        np.array(w, float))


def _cmdr():
    c = Commander(ParamStore(), Observation(0.0, np.array([0.0, 0.0, -5.0]), np.zeros(3), np.eye(3), False))
    c.armed = True
    return c


def test_a_nan_state_or_setpoint_never_reaches_a_motor(iris):
    """A state with NaN/Inf (or an attitude that is not a rotation) keeps the episode's last command
    (the nominal hover command before there is one), a corrupt target flies hover, the controller
    state is untouched; repeated timestamps repeat the command; a long gap starts a new episode."""
    pilot = FallbackPilot(iris)
    cm = _cmdr()
    hold = OutputSource.HOLD
    first = pilot.step(hold, cm, _state(0.0, x=(math.nan, 0.0, -5.0)))     # nothing flown yet: nominal hover
    np.testing.assert_array_equal(first, pilot.hover_cmd)
    cmds = [pilot.step(hold, cm, _state(k * TICK_S, x=(0.3, 0.0, -5.0))) for k in range(1, 6)]
    last = cmds[-1]
    nan_states = [_state(6 * TICK_S, x=(math.nan, 0.0, -5.0)), _state(6 * TICK_S, v=(0.0, math.inf, 0.0)),
                  _state(6 * TICK_S, R=np.full((3, 3), math.nan)), _state(6 * TICK_S, w=(0.0, 0.0, -math.inf)),
                  _state(math.nan),
                  _state(6 * TICK_S, R=np.diag([1.0, 1.0, -1.0])),                    # a reflection
                  _state(6 * TICK_S, R=0.5 * np.eye(3)),                               # not orthonormal
                  _state(6 * TICK_S, R=np.eye(3) + 1e-3)]
    for s in nan_states:
        np.testing.assert_array_equal(pilot.step(hold, cm, s), last)
    assert pilot.counts["bad_state"] == 1 + len(nan_states)
    integ = pilot.position.vel_int
    cm.hold_x_ned_m = np.array([math.nan, 0.0, -5.0])                    # a corrupt target: not this episode's
    np.testing.assert_array_equal(pilot.step(hold, cm, _state(6 * TICK_S, x=(0.3, 0.0, -5.0))), pilot.hover_cmd)
    assert pilot.counts["bad_setpoint"] == 1 and pilot.position.vel_int == integ
    cm.hold_x_ned_m = np.array([0.0, 0.0, -5.0])                         # the same episode goes on
    out = pilot.step(hold, cm, _state(7 * TICK_S, x=(0.3, 0.0, -5.0)))
    assert np.all(np.isfinite(out)) and pilot.counts["episodes"] == 1 and pilot.counts["steps"] == 6
    # a repeated timestamp returns the same command; a gap restarts the episode
    np.testing.assert_array_equal(pilot.step(hold, cm, _state(7 * TICK_S, x=(0.9, 0.0, -5.0))), out)
    assert pilot.counts["repeats"] == 1
    n_ep = pilot.counts["episodes"]
    pilot.step(hold, cm, _state(7 * TICK_S + MAX_GAP_S + 0.1, x=(0.3, 0.0, -5.0)))
    assert pilot.counts["episodes"] == n_ep + 1
    with pytest.raises(ValueError, match="HOLD and LAND"):
        pilot.step(OutputSource.OFFBOARD, cm, _state(1.0))


def test_random_garbage_states_always_give_finite_commands_in_range(iris):
    rng = np.random.default_rng(14)
    pilot = FallbackPilot(iris)
    cm = _cmdr()
    specials = np.array([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 0.0])
    t = 0.0
    for k in range(400):
        t += TICK_S if k % 7 else -TICK_S    # now and then time goes back
        vals = rng.normal(0.0, 3.0, 18)
        mask = rng.random(18) < 0.1
        vals[mask] = rng.choice(specials, mask.sum())
        R = vals[6:15].reshape(3, 3) if k % 3 else np.eye(3)
        src = OutputSource.HOLD if k % 2 else OutputSource.LAND
        out = pilot.step(src, cm, _state(t, vals[0:3], vals[3:6], R, vals[15:18]))
        assert out.shape == (4,) and np.all(np.isfinite(out)) and np.all((out >= 0.0) & (out <= 1.0)), (k, out)
    assert pilot.counts["bad_state"] > 50 and pilot.counts["steps"] > 50


def test_a_model_that_cannot_hover_is_refused(iris):
    with pytest.raises(ValueError, match="hover needs"):
        FallbackPilot(iris.with_changes(mass_kg=5.0))
