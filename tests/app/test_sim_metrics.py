"""Tracking metrics against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sanm_companion.core.so3 import euler_to_R
from sanm_companion.metrics import attitude_angle_rad, metrics_per_phase, tracking_metrics


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_position_rmse_max_and_axes_by_hand():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    e = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    m = tracking_metrics(t, e)
    # |e|^2 = 25, 0, 1, 4 -> mean 7.5
    assert m.rmse_pos_m == pytest.approx(math.sqrt(7.5), rel=1e-15)
    assert m.max_pos_err_m == 5.0
    assert m.rmse_pos_axis_m == pytest.approx((math.sqrt(10 / 4), math.sqrt(16 / 4), math.sqrt(4 / 4)))
    assert sum(a * a for a in m.rmse_pos_axis_m) == pytest.approx(m.rmse_pos_m ** 2)
    assert (m.n_samples, m.t_start_s, m.t_end_s) == (4, 0.0, 3.0)
    assert math.isnan(m.rmse_att_deg) and math.isnan(m.saturation_frac)


def test_window_and_mask_select_samples():
    t = np.arange(6, dtype=float)
    e = np.zeros((6, 3))
    e[:, 0] = [100.0, 100.0, 1.0, 2.0, 3.0, 100.0]
    m = tracking_metrics(t, e, t_from_s=2.0, t_to_s=4.0)
    assert m.n_samples == 3
    assert m.rmse_pos_m == pytest.approx(math.sqrt((1 + 4 + 9) / 3))
    m2 = tracking_metrics(t, e, mask=[False, False, True, False, True, False])
    assert m2.rmse_pos_m == pytest.approx(math.sqrt((1 + 9) / 2)) and m2.max_pos_err_m == 3.0
    empty = tracking_metrics(t, e, t_from_s=10.0)
    assert empty.n_samples == 0 and math.isnan(empty.rmse_pos_m)


def test_attitude_and_saturation_by_hand():
    t = np.arange(4, dtype=float)
    angles_deg = np.array([0.0, 1.0, 2.0, 3.0])
    R = np.stack([rot_z(math.radians(a)) for a in angles_deg])
    Rc = np.stack([np.eye(3)] * 4)
    att = attitude_angle_rad(R, Rc)
    np.testing.assert_allclose(np.degrees(att), angles_deg, atol=1e-12)
    m = tracking_metrics(t, np.zeros((4, 3)), att, [True, False, False, True])
    assert m.rmse_att_deg == pytest.approx(math.sqrt((0 + 1 + 4 + 9) / 4))
    assert m.max_att_deg == pytest.approx(3.0)
    assert m.saturation_frac == 0.5


def test_attitude_angle_precision_and_range():
    # small angles keep full precision (acos of the trace would not)
    assert float(attitude_angle_rad(rot_z(1e-9), np.eye(3))) == pytest.approx(1e-9, rel=1e-6)
    # a half turn is pi, and the angle does not depend on the axis or on the reference
    assert float(attitude_angle_rad(euler_to_R(math.pi, 0.0, 0.0), np.eye(3))) == pytest.approx(math.pi)
    Rc = euler_to_R(0.3, -0.2, 1.0)
    R = Rc @ euler_to_R(0.0, 0.25, 0.0)
    assert float(attitude_angle_rad(R, Rc)) == pytest.approx(0.25)
    assert float(attitude_angle_rad(Rc, R)) == pytest.approx(0.25)


def test_nan_errors_are_not_dropped():
    e = np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    m = tracking_metrics(np.array([0.0, 1.0]), e)
    assert math.isnan(m.rmse_pos_m) and math.isnan(m.max_pos_err_m)


def test_per_phase_splits_by_code():
    t = np.arange(6, dtype=float)
    e = np.zeros((6, 3))
    e[:, 2] = [1.0, 1.0, 0.0, 0.5, 0.5, 2.0]
    phase = np.array([3, 3, 4, 4, 4, 5])  # takeoff, trajectory, land
    out = metrics_per_phase(phase, t, e)
    assert list(out) == ["takeoff", "trajectory", "land"]
    assert out["takeoff"].rmse_pos_m == pytest.approx(1.0)
    assert out["trajectory"].rmse_pos_m == pytest.approx(math.sqrt(0.5 / 3))
    assert out["land"].max_pos_err_m == 2.0 and out["land"].n_samples == 1
    custom = metrics_per_phase(np.array([9, 9, 9, 9, 9, 9]), t, e, names={"a": 1})
    assert list(custom) == ["phase9"]


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError):
        tracking_metrics(np.arange(3.0), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        tracking_metrics(np.arange(3.0), np.zeros((3, 3)), att_err_rad=np.zeros(2))
