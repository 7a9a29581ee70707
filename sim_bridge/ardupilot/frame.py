"""ArduCopter's view of the simulated quad: motor order, the ESC's PWM mapping, and the
ArduCopter parameters that make ArduCopter's motor model match the physics.

Pure functions (no I/O). Documented in ``docs/ardupilot.md``.

**Motor order.** ArduCopter's quad X (``FRAME_CLASS 1``, ``FRAME_TYPE 1``) numbers its
motors as ``AP_MotorsMatrix::setup_quad_matrix`` does (ArduPilot's): motor 1 at 45 deg
(front right) CCW, motor 2 at -135 deg (rear left) CCW, motor 3 at -45 deg (front left)
CW, motor 4 at 135 deg (rear right) CW, angles measured from the nose, positive to the
right (towards body +y). Motor k drives servo output k (``SERVOk_FUNCTION = 32 + k``,
ArduCopter's default). :func:`quad_x_rotor_order` finds, for each ArduCopter motor, the
vehicle-file rotor in the same quadrant with the same spin; ``iris.toml`` lists its rotors
in exactly this order (it is PX4's quad-X order too), so the map is the identity there.

**ESC (ours).** The simulated ESC commands a rotor speed linear in the pulse width:
``u = (pwm - MOT_PWM_MIN) / (MOT_PWM_MAX - MOT_PWM_MIN)`` clipped to [0, 1] and
``omega_cmd = u * omega_max`` (then the vehicle's first-order motor lag), so static thrust
is ``c_T omega_max^2 u^2``. A pulse of 0 (output disabled) stops the rotor.

**ArduCopter's thrust model** (ArduPilot's ``Thrust_Linearization``): for a normalized
thrust demand ``t`` it outputs ``actuator = spin_min + (spin_max - spin_min) a`` with
``(1 - e) a + e a^2 = t`` (``e = MOT_THST_EXPO``; voltage scaling off). On our ESC
``actuator = u``; the least-squares ``e`` for ``thrust ~ u^2`` over the flight range
``a`` in [0, 1] with the default ``MOT_SPIN_MIN 0.15`` / ``MOT_SPIN_MAX 0.95`` is
0.647 (:func:`best_thrust_expo`), so ArduCopter's default 0.65 is kept; the largest
thrust error of the fit is 2.5 % of ``spin_max``'s thrust.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sanm_companion.core.params import GRAVITY_M_S2, VehicleParams

__all__ = [
    "ARDUCOPTER_QUAD_X", "MotorSetup", "quad_x_rotor_order", "rotor_commands",
    "arducopter_thrust", "plant_thrust", "best_thrust_expo", "hover_throttle",
    "arducopter_parameters", "parameter_file_text", "PARAMETER_NOTES", "THST_HOVER_RANGE",
    "AUTOTUNED_GAINS", "autotuned_gains",
]

# (ArduCopter motor number, angle from the nose in deg (positive right), spin seen from
# above): AP_MotorsMatrix::setup_quad_matrix, MOTOR_FRAME_TYPE_X (ArduPilot's).
ARDUCOPTER_QUAD_X: tuple[tuple[int, float, str], ...] = (
    (1, 45.0, "ccw"), (2, -135.0, "ccw"), (3, -45.0, "cw"), (4, 135.0, "cw"),
)

# ArduPilot clamps the (learned) hover throttle to this range
# (AP_MOTORS_THST_HOVER_MIN / _MAX in AP_MotorsMulticopter.h).
THST_HOVER_RANGE = (0.125, 0.6875)


@dataclass(frozen=True)
class MotorSetup:
    """The ESC range and ArduCopter's motor-output parameters the mapping assumes.

    Attributes:
        pwm_min_us, pwm_max_us: ``MOT_PWM_MIN`` / ``MOT_PWM_MAX``, us: the pulse of a
            stopped and of a full-speed rotor on our ESC.
        spin_arm: ``MOT_SPIN_ARM``, actuator fraction output when armed and idle.
        spin_min: ``MOT_SPIN_MIN``, actuator fraction of zero thrust demand in flight.
        spin_max: ``MOT_SPIN_MAX``, actuator fraction of full thrust demand.
        thrust_expo: ``MOT_THST_EXPO``, ArduCopter's thrust-curve exponent ``e``.

    The defaults are ArduCopter 4.5's own defaults, except the PWM range (ArduCopter's
    default 0 / 0 means "take RC3_MIN / RC3_MAX"; written out here so the ESC map does not
    depend on the RC calibration).
    """

    pwm_min_us: int = 1000
    pwm_max_us: int = 2000
    spin_arm: float = 0.10
    spin_min: float = 0.15
    spin_max: float = 0.95
    thrust_expo: float = 0.65

    def __post_init__(self):
        if not 0 < self.pwm_min_us < self.pwm_max_us <= 65535:
            raise ValueError(f"PWM range must be 0 < min < max <= 65535 us, got "
                             f"{self.pwm_min_us}..{self.pwm_max_us}")
        if not 0.0 <= self.spin_arm <= self.spin_min < self.spin_max <= 1.0:
            raise ValueError("motor spin fractions must satisfy 0 <= MOT_SPIN_ARM <= MOT_SPIN_MIN "
                             f"< MOT_SPIN_MAX <= 1, got {self.spin_arm}, {self.spin_min}, {self.spin_max}")
        if not 0.0 <= self.thrust_expo <= 1.0:
            raise ValueError(f"MOT_THST_EXPO must be in [0, 1], got {self.thrust_expo}")


def quad_x_rotor_order(vehicle: VehicleParams) -> tuple[int, int, int, int]:
    """Which vehicle rotor each ArduCopter quad-X motor drives.

    Args:
        vehicle: the simulated vehicle (rotor positions body FRD, m; spins).

    Returns:
        ``order`` with ``order[k]`` = index (0-based, vehicle-file order) of the rotor that
        ArduCopter motor ``k + 1`` (servo output ``k + 1``) drives.

    Raises:
        ValueError: naming the vehicle, if it does not have four rotors, one in each
            diagonal quadrant, spinning as ArduCopter's quad X expects.
    """
    rotors = vehicle.rotors
    if len(rotors) != 4:
        raise ValueError(f"vehicle {vehicle.name!r}: ArduCopter quad X needs 4 rotors, the file has {len(rotors)}")
    order = []
    for motor, angle_deg, spin in ARDUCOPTER_QUAD_X:
        found = []
        for i, r in enumerate(rotors):
            x, y = float(r.position_frd_m[0]), float(r.position_frd_m[1])
            if math.hypot(x, y) == 0.0:
                continue
            bearing = math.degrees(math.atan2(y, x))
            diff = (bearing - angle_deg + 180.0) % 360.0 - 180.0
            if abs(diff) < 45.0:
                found.append(i)
        if len(found) != 1:
            raise ValueError(f"vehicle {vehicle.name!r}: ArduCopter quad X motor {motor} sits at "
                             f"{angle_deg:+g} deg from the nose; the file has {len(found)} rotors within "
                             "45 deg of it (need exactly one per diagonal quadrant)")
        i = found[0]
        if rotors[i].spin != spin:
            raise ValueError(f"vehicle {vehicle.name!r}: rotor {i + 1} is where ArduCopter quad X motor "
                             f"{motor} is ({angle_deg:+g} deg) but spins {rotors[i].spin}, ArduCopter's "
                             f"motor {motor} spins {spin}")
        order.append(i)
    m1, m2, m3, m4 = order
    return m1, m2, m3, m4


def rotor_commands(pwm_us: Sequence[int], order: Sequence[int], setup: MotorSetup,
                   n_rotors: int = 4) -> list[float]:
    """Our ESC: servo pulses -> normalized rotor-speed commands.

    Args:
        pwm_us: servo outputs 1..16 (or 32), us (``pwm_us[k]`` is output ``k + 1``).
        order: :func:`quad_x_rotor_order`.
        setup: the PWM range.
        n_rotors: length of the result.

    Returns:
        ``u`` per rotor, vehicle-file order, each in [0, 1] (``omega_cmd = u omega_max``).
    """
    lo = setup.pwm_min_us
    span = float(setup.pwm_max_us - lo)
    u = [0.0] * n_rotors
    for k, rotor in enumerate(order):
        v = (pwm_us[k] - lo) / span
        u[rotor] = 0.0 if v <= 0.0 else (1.0 if v >= 1.0 else v)
    return u


def arducopter_thrust(a, setup: MotorSetup):
    """ArduCopter's assumed thrust curve: normalized thrust ``(1 - e) a + e a^2``.

    ``a`` in [0, 1] is the position between ``spin_min`` and ``spin_max``
    (``actuator = spin_min + (spin_max - spin_min) a``); thrust 1 is the thrust at
    ``spin_max``. Scalar or array.
    """
    e = setup.thrust_expo
    return (1.0 - e) * a + e * a * a


def plant_thrust(a, setup: MotorSetup):
    """Our physics on the same scale: thrust at ``actuator = spin_min + (spin_max - spin_min) a``
    divided by the thrust at ``spin_max`` (rotor speed linear in PWM, thrust ~ speed^2)."""
    act = setup.spin_min + (setup.spin_max - setup.spin_min) * a
    return act * act / (setup.spin_max * setup.spin_max)


def best_thrust_expo(setup: MotorSetup, n: int = 1001) -> float:
    """The ``MOT_THST_EXPO`` that fits :func:`plant_thrust` best (least squares over ``a`` in [0, 1])."""
    a = np.linspace(0.0, 1.0, n)
    d = a * a - a
    return float(np.sum((plant_thrust(a, setup) - a) * d) / np.sum(d * d))


def hover_throttle(vehicle: VehicleParams, setup: MotorSetup) -> float:
    """``MOT_THST_HOVER`` for ``vehicle``: the thrust demand ArduCopter outputs in a level hover.

    Equal rotor speeds carrying the weight need ``u_h = sqrt(m g / (n c_T omega_max^2))``;
    ArduCopter produces that actuator from the demand ``(1 - e) a_h + e a_h^2`` with
    ``a_h = (u_h - spin_min) / (spin_max - spin_min)``. That is the demand at the mixer's
    input; ArduCopter multiplies its throttle by an air-density compensation
    ``1 / rho_ratio`` from its barometer first (``get_compensation_gain``), which the
    physics (thrust independent of density) has no counterpart for, so its learned hover
    throttle (``MOT_HOVER_LEARN``, ``CTUN.ThO``) is this times ``rho_ratio``: 0.525 for
    iris at a 488 m home with SITL's 30 degC barometer (``docs/ardupilot.md``).

    Raises:
        ValueError: naming the vehicle, if hover needs more than ``spin_max`` or the result
            is outside ArduPilot's hover-throttle range :data:`THST_HOVER_RANGE`.
    """
    n = len(vehicle.rotors)
    u_h = math.sqrt(vehicle.mass_kg * GRAVITY_M_S2 / (n * vehicle.thrust_max_per_rotor_N))
    if u_h >= setup.spin_max:
        raise ValueError(f"vehicle {vehicle.name!r}: hover needs rotor command {u_h:.3f} >= "
                         f"MOT_SPIN_MAX {setup.spin_max}")
    a_h = max(0.0, (u_h - setup.spin_min) / (setup.spin_max - setup.spin_min))
    thr = float(arducopter_thrust(a_h, setup))
    lo, hi = THST_HOVER_RANGE
    if not lo <= thr <= hi:
        raise ValueError(f"vehicle {vehicle.name!r}: hover throttle {thr:.3f} is outside ArduCopter's "
                         f"range [{lo}, {hi}] for MOT_THST_HOVER")
    return thr


# Why each parameter is set (the launcher writes these as comments; docs/ardupilot.md lists them).
PARAMETER_NOTES: dict[str, str] = {
    "FRAME_CLASS": "1 quad: the vehicle file's four rotors",
    "FRAME_TYPE": "1 X: ArduCopter's quad-X motor order (motor 1 front right CCW ...), = iris.toml's rotor order",
    "MOT_PWM_MIN": "pulse of a stopped rotor on the simulated ESC (ArduCopter default 0 = RC3_MIN)",
    "MOT_PWM_MAX": "pulse of omega_max on the simulated ESC (ArduCopter default 0 = RC3_MAX)",
    "MOT_SPIN_ARM": "ArduCopter default, written out: the ESC map uses it",
    "MOT_SPIN_MIN": "ArduCopter default, written out: the ESC map uses it",
    "MOT_SPIN_MAX": "ArduCopter default, written out: the ESC map uses it",
    "MOT_THST_EXPO": "ArduCopter default 0.65 = least-squares fit of thrust ~ (rotor speed)^2 with speed linear in PWM",
    "MOT_THST_HOVER": "hover thrust demand at the mixer for the controller's vehicle (ArduCopter default 0.35); "
                      "ArduCopter learns it times its air-density ratio in flight (MOT_HOVER_LEARN 2)",
    "MOT_BAT_VOLT_MAX": "0 = no voltage compensation (ArduCopter default): the simulated thrust does not depend on "
                        "battery voltage",
    "MOT_BAT_VOLT_MIN": "0 (ArduCopter default), with MOT_BAT_VOLT_MAX",
    "SIM_RATE_HZ": "physics frames per second = the physics rate of the scenario (ArduPilot SITL default 1200)",
    "BATT_MONITOR": "4 analog: report ArduPilot SITL's simulated battery (SIM_BATT_VOLTAGE, no sag: the physics has "
                    "no battery), as ArduPilot's copter.parm does",
}


def arducopter_parameters(nominal: VehicleParams, physics_rate_hz: float,
                          setup: MotorSetup | None = None) -> dict[str, float]:
    """The ArduCopter parameters that fly the simulated quad with ArduCopter's default gains.

    Args:
        nominal: the vehicle the autopilot is set up for (a scenario's ``[controller]``
            vehicle; its hover throttle goes into ``MOT_THST_HOVER``).
        physics_rate_hz: the physics rate of the simulation (one frame per physics step).
        setup: ESC range and motor-output parameters (default :class:`MotorSetup`).

    Returns:
        ``{name: value}`` in the order of :data:`PARAMETER_NOTES`; every other parameter is
        left at ArduCopter's default.
    """
    s = setup or MotorSetup()
    if not (math.isfinite(physics_rate_hz) and 400.0 <= physics_rate_hz <= 65535.0):
        raise ValueError(f"physics rate {physics_rate_hz!r} Hz: ArduCopter SITL needs frames at or above its "
                         "400 Hz main loop")
    values = {
        "FRAME_CLASS": 1, "FRAME_TYPE": 1,
        "MOT_PWM_MIN": s.pwm_min_us, "MOT_PWM_MAX": s.pwm_max_us,
        "MOT_SPIN_ARM": s.spin_arm, "MOT_SPIN_MIN": s.spin_min, "MOT_SPIN_MAX": s.spin_max,
        "MOT_THST_EXPO": s.thrust_expo, "MOT_THST_HOVER": round(hover_throttle(nominal, s), 4),
        "MOT_BAT_VOLT_MAX": 0, "MOT_BAT_VOLT_MIN": 0,
        "SIM_RATE_HZ": int(round(physics_rate_hz)),
        "BATT_MONITOR": 4,
    }
    assert list(values) == list(PARAMETER_NOTES)
    return {k: float(v) for k, v in values.items()}


# ArduCopter 4.5.7's AUTOTUNE on the JSBSim vehicles (bench/ardupilot_autotune.py: hover_nominal,
# sensor noise off, AUTOTUNE_AXES 7, AUTOTUNE_AGGR 0.1, from LOITER at 10 m), as AUTOTUNE reported
# them ("AutoTune: Roll Rate: P:0.277, I:0.277, D:0.0065", ...). ArduCopter's default rate gains
# (ATC_RAT_RLL/PIT_P 0.135) are for a frame with more torque per unit output than this one
# (iris.toml: roll arm 0.21 m, pitch arm 0.13 m, J 0.029 kg m^2): with them ArduCopter tracks a
# pitch attitude target with -84 deg of phase at 2 Hz and a 1.46 gain peak at 1 Hz (with its
# rate feed-forward; bench/ardupilot_attitude_response.py), too slow an inner loop for a
# companion's position loop; with these, -14 deg at 2 Hz. A user tunes a real vehicle the same way.
AUTOTUNED_GAINS: dict[str, dict[str, float]] = {
    "iris": {
        "ATC_RAT_RLL_P": 0.277, "ATC_RAT_RLL_I": 0.277, "ATC_RAT_RLL_D": 0.0065, "ATC_ANG_RLL_P": 27.154,
        "ATC_ACCEL_R_MAX": 209313.0,
        "ATC_RAT_PIT_P": 0.475, "ATC_RAT_PIT_I": 0.475, "ATC_RAT_PIT_D": 0.0104, "ATC_ANG_PIT_P": 25.861,
        "ATC_ACCEL_P_MAX": 152361.0,
        "ATC_RAT_YAW_P": 0.523, "ATC_RAT_YAW_I": 0.052, "ATC_RAT_YAW_D": 0.0, "ATC_ANG_YAW_P": 4.618,
        "ATC_ACCEL_Y_MAX": 27096.0,
    },
}


def autotuned_gains(vehicle: VehicleParams) -> dict[str, float]:
    """ArduCopter's AUTOTUNE result for ``vehicle`` (:data:`AUTOTUNED_GAINS`, by name), or {} (none known)."""
    return dict(AUTOTUNED_GAINS.get(vehicle.name, {}))


def parameter_file_text(params: dict[str, float], source: str) -> str:
    """``params`` as an ArduPilot parameter file (``NAME VALUE`` lines, ``#`` comments from
    :data:`PARAMETER_NOTES`), for ``arducopter --defaults``; ``source`` goes in the header."""
    lines = [f"# ArduCopter parameters for {source} (sim_bridge.ardupilot.frame); every other parameter is "
             "left at ArduCopter's default"]
    for name, value in params.items():
        note = PARAMETER_NOTES.get(name)
        lines.append(f"{name} {value:g}" + (f"    # {note}" if note else ""))
    return "\n".join(lines) + "\n"
