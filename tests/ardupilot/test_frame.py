"""ArduCopter's motor order, our ESC, and the ArduCopter parameters (pure; no SITL needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.params import GRAVITY_M_S2
from sim_bridge.ardupilot.frame import (
    PARAMETER_NOTES,
    MotorSetup,
    arducopter_parameters,
    best_thrust_expo,
    hover_throttle,
    quad_x_rotor_order,
    rotor_commands,
)

IRIS = load_vehicle("iris")


def test_iris_rotor_order_is_arducopter_quad_x_order():
    assert quad_x_rotor_order(IRIS) == (0, 1, 2, 3)


def test_motor_quadrants_match_arducopter_layout():
    # ArduCopter quad X (AP_MotorsMatrix): 1 front right, 2 rear left, 3 front left, 4 rear right
    expected_sign_xy = {1: (1, 1), 2: (-1, -1), 3: (1, -1), 4: (-1, 1)}
    expected_spin = {1: "ccw", 2: "ccw", 3: "cw", 4: "cw"}
    order = quad_x_rotor_order(IRIS)
    for motor in range(1, 5):
        r = IRIS.rotors[order[motor - 1]]
        assert (np.sign(r.position_frd_m[0]), np.sign(r.position_frd_m[1])) == expected_sign_xy[motor]
        assert r.spin == expected_spin[motor]


def test_permuted_vehicle_file_gives_the_permutation():
    perm = (2, 0, 3, 1)                       # file lists FL, FR, RR, RL
    shuffled = IRIS.with_changes(rotors=tuple(IRIS.rotors[i] for i in perm))
    order = quad_x_rotor_order(shuffled)
    for motor in range(4):
        assert shuffled.rotors[order[motor]] == IRIS.rotors[motor]
    u = rotor_commands([1100, 1200, 1300, 1400] + [0] * 12, order, MotorSetup())
    for motor in range(4):
        assert u[order[motor]] == pytest.approx(0.1 * (motor + 1))


def test_wrong_layouts_are_refused_with_the_vehicle_named():
    with pytest.raises(ValueError, match=r"'lee2010'.*spins cw.*spins ccw"):
        quad_x_rotor_order(load_vehicle("lee2010"))
    hexa = IRIS.with_changes(rotors=IRIS.rotors + IRIS.rotors[:2])
    with pytest.raises(ValueError, match="needs 4 rotors, the file has 6"):
        quad_x_rotor_order(hexa)
    plus_xy = [(0.2, 0.0), (-0.2, 0.0), (0.0, -0.2), (0.0, 0.2)]
    plus = IRIS.with_changes(rotors=tuple(r.__class__((x, y, 0.0), r.spin) for r, (x, y) in
                                          zip(IRIS.rotors, plus_xy, strict=True)))
    with pytest.raises(ValueError, match="exactly one per diagonal quadrant"):
        quad_x_rotor_order(plus)


def test_esc_maps_pwm_linearly_and_clips():
    s = MotorSetup()
    u = rotor_commands([0, 1000, 1500, 2100] + [1500] * 12, (0, 1, 2, 3), s)
    assert u == [0.0, 0.0, 0.5, 1.0]
    assert rotor_commands([900, 1250, 2000, 1999], (0, 1, 2, 3), s) == pytest.approx([0.0, 0.25, 1.0, 0.999])


def test_default_thrust_expo_is_the_least_squares_fit():
    e = best_thrust_expo(MotorSetup())
    assert e == pytest.approx(0.647, abs=0.002)
    assert abs(e - MotorSetup().thrust_expo) < 0.01


def _ardupilot_thrust_to_actuator(thrust: float, s: MotorSetup) -> float:
    """ArduPilot's Thrust_Linearization::thrust_to_actuator (voltage scaling off), written from its formula."""
    e = s.thrust_expo
    ratio = ((e - 1.0) + math.sqrt((1.0 - e) ** 2 + 4.0 * e * thrust)) / (2.0 * e)
    return s.spin_min + (s.spin_max - s.spin_min) * ratio


def test_hover_throttle_makes_arducopter_output_the_hover_rotor_speed():
    s = MotorSetup()
    thr = hover_throttle(IRIS, s)
    u = _ardupilot_thrust_to_actuator(thr, s)           # what ArduCopter outputs for that demand
    thrust_N = 4 * IRIS.c_T_N_per_radps2 * (u * IRIS.omega_max_rad_s) ** 2
    assert thrust_N == pytest.approx(IRIS.mass_kg * GRAVITY_M_S2, rel=1e-9)
    assert 0.125 <= thr <= 0.6875


def test_hover_throttle_refuses_a_vehicle_that_cannot_hover():
    heavy = IRIS.with_changes(mass_kg=3.0)
    with pytest.raises(ValueError, match="iris"):
        hover_throttle(heavy, MotorSetup())


def test_parameters_written_for_the_launcher():
    p = arducopter_parameters(IRIS, 1000.0)
    assert list(p) == list(PARAMETER_NOTES)
    assert (p["FRAME_CLASS"], p["FRAME_TYPE"], p["MOT_PWM_MIN"], p["MOT_PWM_MAX"], p["SIM_RATE_HZ"]) == \
        (1, 1, 1000, 2000, 1000)
    assert p["MOT_THST_HOVER"] == pytest.approx(hover_throttle(IRIS, MotorSetup()), abs=1e-4)
    with pytest.raises(ValueError, match="400 Hz"):
        arducopter_parameters(IRIS, 250.0)
    with pytest.raises(ValueError, match="MOT_SPIN"):
        MotorSetup(spin_min=0.05, spin_arm=0.1)
