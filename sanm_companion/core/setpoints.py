"""From a controller step to the setpoint an autopilot takes: the four output modes.

The controllers end in normalized motor commands (their own allocation). An autopilot that
keeps its own inner loops takes something earlier in the chain instead; these pure
functions make each setpoint from the step's ControlOutput (``fly --output MODE``,
docs/daemon.md "Output modes"):

* ``motors``: the motor commands as they are (a vehicle with a pass-through mixer:
  sim-bridge ``--actuator-map motors``). Every SANM slice acts.
* ``controls``: PX4 v1.13's actuator_controls group 0, i.e. normalized roll, pitch, yaw
  torque and thrust *into PX4's mixer*: the motor commands mapped through the inverse of
  that mixer (:mod:`sanm_companion.common.px4_mixer`), so PX4's mixer reproduces them.
  Every SANM slice acts; exact while PX4's mixer has nothing to desaturate.
* ``rates``: body rates and normalized thrust (SET_ATTITUDE_TARGET, attitude ignored); the
  autopilot's rate loop flies them. Body-rate command (ours): the geometric attitude law's
  proportional part on SO(3) plus the commanded rate, ``Omega_sp = -k_att o e_R + R^T R_c
  Omega_c`` (e_R = vee(R_c^T R - R^T R_c) / 2, Lee 2010), with ``k_att`` PX4's attitude P
  gains by default (MC_ROLL_P, MC_PITCH_P, MC_YAW_P = 6.5, 6.5, 2.8 1/s in v1.13).
  The commanded rate can be led by the autopilot's rate-loop lag (ours): ``Omega_c +
  tau_r Omegadot_c`` in place of ``Omega_c``, so a rate loop that follows its setpoint like
  ``1 / (1 + tau_r s)`` follows Omega_c itself to first order (:data:`PX4_RATE_LOOP_LAG_S`).
* ``attitude``: the commanded attitude as a quaternion and the thrust (ArduPilot GUIDED and
  PX4 both accept it), optionally the body-rate feed-forward ``Omega_c``. An autopilot's
  attitude loop is a P law on the attitude error (PX4: ``rate_sp = k_att o theta``, theta the
  rotation vector from R to the setpoint), and PX4 takes no roll/pitch rate feed-forward
  with an attitude (only a yaw rate), so R_c alone is tracked with a lag of ``Omega_c /
  k_att``, enough to destabilize the outer loop in the figure-8's wind (measured on the
  emulated PX4: 10 deg attitude lag during the take-off). The setpoint sent is therefore
  R_c led by that lag (ours): ``R_sp = R_c exp(hat(Omega_c / k_att))``, for which the
  autopilot's P law gives ``k_att o theta_c + Omega_c`` to first order, the body-rate
  command of ``rates``. ``lead = False`` sends R_c itself.

In ``rates`` and ``attitude`` the autopilot closes the attitude loop, so SANM's moment
``M_d`` is not flown: its translational part acts (F_d with the vertical mass slice and the
translational networks, which set the thrust, R_c and Omega_c), its rotational slices
(inertia, rotational networks) are switched off (their laws would adapt to a moment that
is never applied), and so are the two horizontal mass slices (ours, measured): their
estimates ride up on the feedback terms in their signal (m_bar_x to 2.4 kg, +63 %, within
5 s of the figure-8 in wind through real PX4 v1.13), which raises the horizontal loop gain
until, with the autopilot's inner-loop delay, the attitude error passed 45 deg; without
them the same flight tracks to 12 mm. The horizontal slices are pseudo-model gains anyway
(they do not converge to the physical mass; docs/controller.md), and the translational
networks still take the horizontal disturbance.

Normalized thrust (the autopilot's [0, 1] collective) comes from the vehicle's thrust
model and its ESC map: the autopilot's motor output ``m`` in [0, 1] drives the rotor at
``omega = a m + b`` (:class:`EscMap`; PX4 v1.13 SITL's iris: PWM 1075-1950 us into the
Gazebo-classic iris map ``omega = 1000 pwm_norm + 100`` gives a = 875, b = 175 rad/s; v1.15:
a = 1000, b = 100; a plain ESC: a = omega_max, b = 0), each rotor makes ``c_T omega^2``,
so the output for a collective ``f`` is ``m = (sqrt(f / (n c_T)) - b) / a``, and PX4's
mixer makes ``m`` from a thrust ``T`` through its thrust model ``(1 - k) m + k m^2 = T``
(THR_MDL_FAC = k; 0, linear, is PX4's default for its SITL iris). In ``controls`` the
companion's motor commands (``omega = u omega_max``) go through the same map to the
outputs PX4's mixer must produce.

**ArduCopter's throttle** (GUIDED with ``GUID_OPTIONS`` bit 3: SET_ATTITUDE_TARGET's thrust is
raw throttle) is the same chain with ArduCopter's own pieces (``AP_MotorsMulticopter``,
``Thrust_Linearization``, ``AC_AttitudeControl_Multi``; docs/ardupilot.md): the output ``m``
(``MOT_PWM_MIN..MAX`` -> 0..1, then the ESC map) is ``m = spin_min + (spin_max - spin_min) a``
(``MOT_SPIN_MIN``, ``MOT_SPIN_MAX``) with ``(1 - e) a + e a^2 = T`` (``MOT_THST_EXPO = e``, the
``thr_mdl_fac`` slot) for the mixer's thrust ``T``; ArduCopter reaches ``T`` from the throttle
it is sent by multiplying by its air-density compensation ``1 / rho_ratio`` and, with
``ATC_ANGLE_BOOST`` on, by ``1 / cos(tilt)`` of its current attitude. So the throttle sent is
``T rho_ratio cos(tilt)`` (:attr:`ThrustModel.throttle_gain` = rho_ratio,
:attr:`ThrustModel.tilt_compensated`): the collective then is f_d at any tilt and density.
PX4 is the special case ``spin_min 0, spin_max 1, throttle_gain 1``, no tilt compensation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sanm_companion.core.so3 import R_to_quat, exp_map

__all__ = ["OUTPUT_MODES", "PX4_ATTITUDE_P_GAINS", "PX4_RATE_LOOP_LAG_S", "ARDUCOPTER_ATTITUDE_P_GAINS",
           "ThrustModel", "EscMap",
           "body_rate_command", "Setpoint", "rates_setpoint", "attitude_setpoint", "controls_setpoint",
           "ROTATIONAL_SLICES_ACT", "neutral_setpoint", "motors_setpoint", "arducopter_air_density_ratio",
           "RATE_FEEDFORWARD", "setpoint_rate"]

OUTPUT_MODES = ("motors", "controls", "rates", "attitude")
"""Setpoint interfaces of ``fly --output``."""

ROTATIONAL_SLICES_ACT = {"motors": True, "controls": True, "rates": False, "attitude": False}
"""Whether SANM's inertia and rotational-network slices (and its horizontal mass slices) act
in each mode (module docstring)."""

PX4_ATTITUDE_P_GAINS = (6.5, 6.5, 2.8)
"""PX4 v1.13's MC_ROLL_P, MC_PITCH_P, MC_YAW_P, 1/s (the default ``k_att`` of ``rates``)."""

PX4_RATE_LOOP_LAG_S = 0.08
"""The lag of PX4's rate loop, s, the ``rates`` lead on PX4 (ours, measured): PX4's logged
``vehicle_angular_velocity`` follows its ``vehicle_rates_setpoint`` 80 ms late (the best
cross-correlation, 0.996-0.999) in v1.13.3 and v1.15.4 SITL with the iris gains, in SANM's and the
geometric law's figure-8 (``bench/rates_delay_margin.py`` prints it). Without the lead SANM's
body-rate command through v1.13 lost control with 8 ms of setpoint delay added (2 flights of
2) and, rarely, on a loaded machine without it; with it SANM flew with 24 ms added (docs/px4.md)."""

ARDUCOPTER_ATTITUDE_P_GAINS = (4.5, 4.5, 2.0)
"""The daemon's ``k_att`` on ArduCopter, 1/s: roll and pitch ArduCopter 4.5's default ATC_ANG_RLL_P /
ATC_ANG_PIT_P (4.5); yaw 2 (ours, measured): ArduCopter limits its own yaw acceleration
(ATC_ACCEL_Y_MAX, 4.7 rad/s^2) in its attitude modes, which body-rate commands bypass, and with
4.5 on yaw the figure-8 went into a yaw limit cycle (yaw-rate commands of +-2 rad/s, ArduCopter's
yaw output at +-0.97, then a loss of control); with 2 (and 1) it flies (docs/ardupilot.md)."""


@dataclass(frozen=True)
class EscMap:
    """The autopilot's motor output ``m`` in [0, 1] -> rotor speed ``omega = a m + b``, rad/s.

    Attributes:
        a_rad_s: rotor speed per unit output, rad/s (> 0).
        b_rad_s: rotor speed at output 0 while armed, rad/s (>= 0).
    """

    a_rad_s: float
    b_rad_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a_rad_s) and self.a_rad_s > 0 and math.isfinite(self.b_rad_s)
                and self.b_rad_s >= 0):
            raise ValueError(f"ESC map needs a > 0 and b >= 0 rad/s, got a={self.a_rad_s!r}, b={self.b_rad_s!r}")

    def output(self, omega_rad_s: float) -> float:
        """The output that commands ``omega_rad_s`` (not clipped)."""
        return (omega_rad_s - self.b_rad_s) / self.a_rad_s

    def speed(self, output: float) -> float:
        """The rotor speed of an output, rad/s."""
        return self.a_rad_s * output + self.b_rad_s


@dataclass(frozen=True)
class ThrustModel:
    """Collective thrust <-> the autopilot's normalized thrust (module docstring).

    Attributes:
        n_cT_N_per_radps2: rotors times their thrust coefficient, ``n c_T``.
        esc: the :class:`EscMap` (output -> rotor speed).
        thr_mdl_fac: the autopilot's thrust-curve factor k in [0, 1] (PX4 THR_MDL_FAC,
            ArduCopter MOT_THST_EXPO): ``T = (1 - k) a + k a^2``.
        spin_min, spin_max: the output of ``a = 0`` and ``a = 1`` (ArduCopter MOT_SPIN_MIN /
            MOT_SPIN_MAX; PX4 0 and 1): ``m = spin_min + (spin_max - spin_min) a``.
        throttle_gain: throttle sent per unit of mixer thrust ``T`` (ArduCopter: its air-density
            ratio rho / rho_0, the inverse of its compensation gain; PX4 1), in (0, 2].
        tilt_compensated: the autopilot divides the throttle by cos(tilt) (ArduCopter's
            ATC_ANGLE_BOOST): the setpoint's thrust is multiplied by cos(tilt) first.
    """

    n_cT_N_per_radps2: float
    esc: EscMap
    thr_mdl_fac: float = 0.0
    spin_min: float = 0.0
    spin_max: float = 1.0
    throttle_gain: float = 1.0
    tilt_compensated: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.n_cT_N_per_radps2) and self.n_cT_N_per_radps2 > 0):
            raise ValueError(f"thrust model: n c_T must be > 0, got {self.n_cT_N_per_radps2!r}")
        if not 0.0 <= self.thr_mdl_fac <= 1.0:
            raise ValueError(f"thrust model: thrust-curve factor must be in [0, 1], got {self.thr_mdl_fac!r}")
        if not 0.0 <= self.spin_min < self.spin_max <= 1.0:
            raise ValueError(f"thrust model: need 0 <= spin_min < spin_max <= 1, got {self.spin_min!r}, "
                             f"{self.spin_max!r}")
        if not (math.isfinite(self.throttle_gain) and 0.0 < self.throttle_gain <= 2.0):
            raise ValueError(f"thrust model: throttle gain must be in (0, 2], got {self.throttle_gain!r}")

    @classmethod
    def of(cls, vehicle, thr_mdl_fac: float = 0.0, esc: EscMap | None = None, **kw) -> ThrustModel:
        """From a VehicleParams (the nominal model); default ESC map: ``omega = omega_max m``.
        ``kw``: ``spin_min``, ``spin_max``, ``throttle_gain``, ``tilt_compensated``."""
        return cls(len(vehicle.rotors) * vehicle.c_T_N_per_radps2,
                   esc or EscMap(vehicle.omega_max_rad_s, 0.0), float(thr_mdl_fac), **kw)

    @property
    def f_max_N(self) -> float:
        """Collective thrust at full thrust (``a = 1``: output ``spin_max``), N."""
        return self.n_cT_N_per_radps2 * self.esc.speed(self.spin_max) ** 2

    def output_for(self, f_N: float) -> float:
        """The motor output (all rotors alike) for a collective ``f_N``, clipped to [0, 1]."""
        omega = math.sqrt(max(0.0, f_N) / self.n_cT_N_per_radps2)
        return min(1.0, max(0.0, self.esc.output(omega)))

    def normalized(self, f_N: float, cos_tilt: float = 1.0) -> float:
        """Normalized thrust in [0, 1] for a collective ``f_N``, N.

        ``cos_tilt``: cos of the vehicle's tilt (``R[2, 2]``), used when
        :attr:`tilt_compensated` (held to [0.1, 1], as ArduCopter holds its boost)."""
        m = self.output_for(f_N)
        a = min(1.0, max(0.0, (m - self.spin_min) / (self.spin_max - self.spin_min)))
        k = self.thr_mdl_fac
        t = ((1.0 - k) * a + k * a * a) * self.throttle_gain
        if self.tilt_compensated:
            t *= min(1.0, max(0.1, float(cos_tilt)))
        return min(1.0, max(0.0, t))

    def collective_N(self, thrust: float, cos_tilt: float = 1.0) -> float:
        """The inverse of :meth:`normalized`: collective thrust, N, for a normalized thrust."""
        k = self.thr_mdl_fac
        t = min(1.0, max(0.0, thrust))
        if self.tilt_compensated:
            t /= min(1.0, max(0.1, float(cos_tilt)))
        t = min(1.0, t / self.throttle_gain)
        a = t if k <= 0.0 else (-(1.0 - k) + math.sqrt((1.0 - k) ** 2 + 4.0 * k * t)) / (2.0 * k)
        m = self.spin_min + (self.spin_max - self.spin_min) * a
        return self.n_cT_N_per_radps2 * self.esc.speed(m) ** 2

    def thrust_range_N(self) -> tuple[float, float]:
        """Collective thrust of ``a = 0`` and ``a = 1`` (the range the normalized thrust spans), N."""
        return (self.n_cT_N_per_radps2 * max(0.0, self.esc.speed(self.spin_min)) ** 2, self.f_max_N)


def arducopter_air_density_ratio(pressure_pa: float, ground_temperature_c: float) -> float:
    """ArduCopter's air-density ratio rho / rho_0 from its barometer (AP_Baro ``get_EAS2TAS``,
    ``get_air_density_ratio``): ``rho = p / (287.26 T)``, ``rho_0 = 1.225`` kg/m^3, T its ground
    temperature, K; then held as its motor mixer holds it (``get_compensation_gain``: used only
    within (0.3, 1.5), clamped to [0.5, 1.25]; 1 outside). ArduPilot takes the ground temperature
    as the barometer's, at most 35 degC (``get_external_temperature``).

    Args:
        pressure_pa: static pressure, Pa.
        ground_temperature_c: the barometer's temperature, degC.
    """
    if not (math.isfinite(pressure_pa) and pressure_pa > 0 and math.isfinite(ground_temperature_c)):
        return 1.0
    t_k = min(float(ground_temperature_c), 35.0) + 273.15
    if t_k <= 0:
        return 1.0
    ratio = (float(pressure_pa) / (287.26 * t_k)) / 1.225
    if not 0.3 < ratio < 1.5:
        return 1.0
    return min(1.25, max(0.5, ratio))


def body_rate_command(R: np.ndarray, R_c: np.ndarray, Omega_c_rad_s: np.ndarray, k_att_rad_s) -> np.ndarray:
    """``Omega_sp = -k_att o e_R + R^T R_c Omega_c``, body FRD, rad/s, (3,).

    Args:
        R, R_c: attitude and commanded attitude, body FRD -> NED, (3, 3).
        Omega_c_rad_s: commanded angular velocity in the frame of R_c, rad/s, (3,).
        k_att_rad_s: proportional gains per body axis, 1/s, (3,).
    """
    E = R_c.T @ R
    e_R = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return -np.asarray(k_att_rad_s, dtype=float) * e_R + R.T @ R_c @ np.asarray(Omega_c_rad_s, dtype=float)


@dataclass(frozen=True)
class Setpoint:
    """One setpoint, in the units of its message (fields unused by a mode are None).

    Attributes:
        mode: one of :data:`OUTPUT_MODES`.
        controls: ``motors``: motor commands in [0, 1] (n,); ``controls``: normalized roll,
            pitch, yaw in [-1, 1] and thrust in [0, 1], (4,).
        q_wxyz: ``attitude``: commanded attitude, body FRD -> NED, (4,).
        rates_frd_rad_s: ``rates`` (and ``attitude`` with feed-forward): body rates, (3,).
        thrust: ``rates``/``attitude``: normalized collective thrust in [0, 1].
        clipped: a value had to be clipped into its range.
        R_sp: ``attitude``: the attitude sent, as a matrix (3, 3).
    """

    mode: str
    controls: tuple | None = None
    q_wxyz: tuple | None = None
    rates_frd_rad_s: tuple | None = None
    thrust: float | None = None
    clipped: bool = False
    R_sp: np.ndarray | None = field(default=None, compare=False, repr=False)


def rates_setpoint(R: np.ndarray, out, thrust_model: ThrustModel, k_att_rad_s=PX4_ATTITUDE_P_GAINS,
                   rate_lead_s: float = 0.0) -> Setpoint:
    """``rates``: body rates (:func:`body_rate_command`) and the normalized collective f_d.

    Args:
        R: attitude, body FRD -> NED, (3, 3).
        out: the step's ControlOutput (R_c, Omega_c_rad_s, Omegadot_c_rad_s2, f_d_N).
        thrust_model: the autopilot's thrust chain (normalizes f_d).
        k_att_rad_s: attitude P gains per body axis, 1/s, (3,).
        rate_lead_s: the lead ``tau_r`` of the commanded rate, s (>= 0): ``Omega_c + tau_r
            Omegadot_c`` replaces ``Omega_c`` (module docstring); 0 sends Omega_c.
    """
    Omega_ff = np.asarray(out.Omega_c_rad_s, dtype=float)
    if rate_lead_s:
        Omega_ff = Omega_ff + float(rate_lead_s) * np.asarray(out.Omegadot_c_rad_s2, dtype=float)
    w = body_rate_command(R, out.R_c, Omega_ff, k_att_rad_s)
    f = float(out.f_d_N)
    T = thrust_model.normalized(f, float(R[2, 2]))
    lo, hi = thrust_model.thrust_range_N()
    return Setpoint("rates", rates_frd_rad_s=tuple(w.tolist()), thrust=T, clipped=not lo <= f <= hi)


RATE_FEEDFORWARD = ("none", "omega_c", "setpoint")
"""``attitude``: the body-rate feed-forward sent with the quaternion: none; the controller's
Omega_c; or the rate of the setpoint itself (:func:`setpoint_rate`)."""


def _logm_vee(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix, (3,) (angle < pi)."""
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    th = math.acos(c)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return v
    return v * (th / math.sin(th))


def setpoint_rate(R_prev: np.ndarray, R_now: np.ndarray, dt_s: float) -> np.ndarray:
    """Body-frame rate that turns ``R_prev`` into ``R_now`` in ``dt_s``: ``vee(log(R_prev^T R_now)) / dt``,
    rad/s, (3,) (zero for ``dt_s <= 0``). The feed-forward that matches the setpoints sent,
    whatever the controller's model says (ArduCopter rotates its desired attitude on with the
    rate until the next setpoint, and its input shaping turns a rate that does not match the
    setpoints' motion into a steady attitude offset of rate x ATC_INPUT_TC: docs/ardupilot.md)."""
    if not dt_s > 0.0:
        return np.zeros(3)
    return _logm_vee(np.asarray(R_prev, float).T @ np.asarray(R_now, float)) / float(dt_s)


def attitude_setpoint(out, thrust_model: ThrustModel, rate_feedforward="none",
                      k_att_rad_s=PX4_ATTITUDE_P_GAINS, lead: bool = True, R: np.ndarray | None = None,
                      previous: tuple | None = None) -> Setpoint:
    """``attitude``: R_c (led by ``Omega_c / k_att``, module docstring) as a quaternion, the
    normalized collective f_d, and (optionally) a body-rate feed-forward.

    Args:
        rate_feedforward: one of :data:`RATE_FEEDFORWARD` (``True`` = ``"omega_c"``, ``False`` = ``"none"``).
        R: the vehicle's attitude (body FRD -> NED, (3, 3)), for a tilt-compensated thrust
            model (ArduCopter); level if None.
        previous: ``"setpoint"``: ``(R_sp of the last setpoint, seconds since it)``; None: no rate.
    """
    mode = {True: "omega_c", False: "none"}.get(rate_feedforward, rate_feedforward)
    if mode not in RATE_FEEDFORWARD:
        raise ValueError(f"rate_feedforward must be one of {RATE_FEEDFORWARD}, got {rate_feedforward!r}")
    R_sp = out.R_c
    if lead:
        phi = np.asarray(out.Omega_c_rad_s, dtype=float) / np.asarray(k_att_rad_s, dtype=float)
        R_sp = R_sp @ exp_map(phi)
    q = R_to_quat(R_sp)
    f = float(out.f_d_N)
    lo, hi = thrust_model.thrust_range_N()
    rates = None
    if mode == "omega_c":
        rates = tuple(np.asarray(out.Omega_c_rad_s, float).tolist())
    elif mode == "setpoint":
        rates = (0.0, 0.0, 0.0) if previous is None else tuple(setpoint_rate(previous[0], R_sp, previous[1]).tolist())
    return Setpoint("attitude", q_wxyz=tuple(q.tolist()),
                    thrust=thrust_model.normalized(f, 1.0 if R is None else float(R[2, 2])),
                    rates_frd_rad_s=rates, clipped=not lo <= f <= hi, R_sp=R_sp)


def controls_setpoint(motor_cmd, mixer, omega_max_rad_s: float, esc: EscMap) -> Setpoint:
    """``controls``: the motor commands (``omega = u omega_max``) through the ESC map to the
    outputs PX4's mixer must produce, and through the inverse of that mixer (a
    :class:`sanm_companion.common.px4_mixer.Px4Mixer`), clipped to the input ranges."""
    out = [esc.output(float(u) * omega_max_rad_s) for u in np.asarray(motor_cmd, dtype=float).tolist()]
    c = mixer.unmix(np.asarray(out))
    lo = (-1.0, -1.0, -1.0, 0.0)
    vals = tuple(min(1.0, max(lo_i, float(x))) for x, lo_i in zip(c.tolist(), lo, strict=True))
    return Setpoint("controls", controls=vals, clipped=vals != tuple(c.tolist()))


def motors_setpoint(motor_cmd) -> Setpoint:
    """``motors``: the motor commands as they are, (n,) in [0, 1]."""
    return Setpoint("motors", controls=tuple(np.asarray(motor_cmd, dtype=float).tolist()))


def neutral_setpoint(mode: str, n_rotors: int, R: np.ndarray | None = None) -> Setpoint:
    """The zero-thrust setpoint of a mode (pre-stream before arming, idle after landing):
    motors or controls all 0; rates 0 with thrust 0; attitude ``R`` (level if None) with
    thrust 0."""
    if mode == "motors":
        return Setpoint("motors", controls=(0.0,) * n_rotors)
    if mode == "controls":
        return Setpoint("controls", controls=(0.0, 0.0, 0.0, 0.0))
    if mode == "rates":
        return Setpoint("rates", rates_frd_rad_s=(0.0, 0.0, 0.0), thrust=0.0)
    if mode == "attitude":
        q = (1.0, 0.0, 0.0, 0.0) if R is None else tuple(R_to_quat(R).tolist())
        return Setpoint("attitude", q_wxyz=q, thrust=0.0)
    raise ValueError(f"unknown output mode {mode!r}; one of {', '.join(OUTPUT_MODES)}")
