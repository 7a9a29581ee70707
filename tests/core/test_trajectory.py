"""Reference trajectories: analytic derivatives against finite differences, closed forms,
boundary conditions, continuity of mission joins, and the [trajectory] config section.

Finite-difference tolerance. Each derivative level k+1 is compared with the 5-point
central difference of level k, step h = 1e-3 s:
    f'(t) ~ (f(t-2h) - 8 f(t-h) + 8 f(t+h) - f(t+2h)) / (12 h),
truncation error h^4/30 |f^(5)| and round-off about 1.5 eps |f| / h. For the positions
below (speeds <= ~3 m/s, moves of >= 2 s) the level-(k+5) derivatives stay below ~1e4
in SI units, so truncation <= 3.3e-14 * 1e4 = 3e-10 and round-off
<= 1.5 * 2.2e-16 * 10 / 1e-3 = 3e-12. The heading along the figure-8 path has larger
high derivatives: the worst normalized error observed there is 2e-9. The tolerance
|err| <= 1e-7 * (1 + |f'|) leaves a factor 50 above the worst case, while a derivative
off by a relative 1e-4 (a wrong factor, a missing chain-rule term) fails it;
`test_fd_check_can_fail` shows that. Samples stay more than 2h away from the points
where a piecewise definition changes (ramp ends, segment joins), where the 5th
derivative of position jumps and the stencil would straddle it; continuity at those
points is tested separately (values of both segments at the join, one-sided limits).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sanm_companion.config.trajectory_section import trajectory_from_table
from sanm_companion.config.validate import ConfigError, Table
from sanm_companion.core.trajectory import (
    Circle,
    Figure8,
    Hover,
    PointToPoint,
    Sequence,
    heading_from_yaw,
    mission,
    rest_to_rest_profile,
)

H = 1e-3
LEVELS = ("x_ned_m", "v_ned_m_s", "a_ned_m_s2", "j_ned_m_s3", "s_ned_m_s4")
HEADING = ("b1d", "b1d_dot", "b1d_ddot")


def fd(traj, attr, t, h=H):
    f = lambda tt: getattr(traj.sample(tt), attr)  # noqa: E731
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


def fd_errors(traj, times, chain):
    """Largest normalized error |analytic - fd| / (1 + |analytic|) over times and levels."""
    worst = 0.0
    for t in times:
        smp = traj.sample(t)
        for lo, hi in zip(chain[:-1], chain[1:], strict=False):
            analytic = getattr(smp, hi)
            err = np.max(np.abs(analytic - fd(traj, lo, t))) / (1.0 + np.max(np.abs(analytic)))
            worst = max(worst, err)
    return worst


def safe_times(t0, t1, n, breaks, margin=3 * H):
    """n evenly spread times in (t0, t1) at least `margin` away from every break point."""
    ts = np.linspace(t0, t1, n + 2)[1:-1]
    return [float(t) for t in ts if all(abs(t - b) > margin for b in breaks)]


P2P = PointToPoint(np.array([1.0, -2.0, -0.5]), np.array([3.5, 1.0, -2.5]), 4.0, start_yaw_rad=0.3, end_yaw_rad=-1.2)
CASES = {
    "hover": (Hover(np.array([0.5, 0.2, -2.0]), yaw_rad=0.7), (0.0, 5.0), []),
    "p2p": (P2P, (-1.0, 5.0), [0.0, 4.0]),
    "circle_fixed": (Circle(np.array([0, 0, -2]), 1.5, 5.0, yaw_rad=0.4), (0.0, 8.0), [0.0]),
    "circle_vel_ramp": (Circle(np.array([1, 2, -3]), 1.0, 4.0, yaw_mode="velocity", phase_rad=0.5,
                               direction="counterclockwise", ramp_s=2.0, duration_s=10.0),
                        (-0.5, 11.0), [0.0, 2.0, 8.0, 10.0]),
    "figure8": (Figure8(np.array([0, 0, -2])), (0.0, 7.0), [0.0]),
    "figure8_vel_ramp": (Figure8(np.array([0.3, -0.2, -1.5]), (1.25, 0.75), 6.0, yaw_mode="velocity",
                                 ramp_s=2.5, duration_s=15.0), (-0.5, 16.0), [0.0, 2.5, 12.5, 15.0]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_position_derivatives_match_finite_differences(name):
    traj, (t0, t1), breaks = CASES[name]
    times = safe_times(t0, t1, 60, breaks)
    assert fd_errors(traj, times, LEVELS) < 1e-7


@pytest.mark.parametrize("name", sorted(CASES))
def test_heading_derivatives_match_finite_differences(name):
    traj, (t0, t1), breaks = CASES[name]
    times = safe_times(t0, t1, 60, breaks)
    assert fd_errors(traj, times, HEADING) < 1e-7
    for t in times:
        b = traj.sample(t).b1d
        assert abs(np.linalg.norm(b) - 1.0) < 1e-15 and b[2] == 0.0


def test_fd_check_can_fail():
    """The checker above detects a derivative off by a relative 1e-4."""

    class Scaled:
        duration_s = math.inf

        def __init__(self, inner, attr, factor):
            self.inner, self.attr, self.factor = inner, attr, factor

        def sample(self, t):
            import dataclasses
            s = self.inner.sample(t)
            return dataclasses.replace(s, **{self.attr: getattr(s, self.attr) * self.factor})

    traj = Figure8([0, 0, -2])
    times = safe_times(0.0, 6.0, 20, [0.0])
    for attr in LEVELS[1:]:
        assert fd_errors(Scaled(traj, attr, 1.0 + 1e-4), times, LEVELS) > 1e-6
    for attr in HEADING[1:]:
        bad = Scaled(Figure8([0, 0, -2], yaw_mode="velocity"), attr, 1.0 + 1e-4)
        assert fd_errors(bad, times, HEADING) > 1e-6


def test_profile_is_the_unique_degree9_rest_to_rest_polynomial():
    """Second implementation: solve the 10 boundary conditions for a degree-9 polynomial."""
    A, b = np.zeros((10, 10)), np.zeros(10)
    for k in range(5):              # d^k/dtau^k of tau^n at 0 and at 1
        for n in range(10):
            c = math.factorial(n) / math.factorial(n - k) if n >= k else 0.0
            A[k, n] = c if n == k else 0.0
            A[5 + k, n] = c
    b[5] = 1.0
    coef = np.linalg.solve(A, b)
    poly = np.polynomial.Polynomial(coef)
    for tau in np.linspace(0.01, 0.99, 23):
        got = rest_to_rest_profile(tau)
        want = [poly.deriv(k)(tau) if k else poly(tau) for k in range(5)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
    assert rest_to_rest_profile(-1.0) == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert rest_to_rest_profile(2.0) == (1.0, 0.0, 0.0, 0.0, 0.0)


def test_point_to_point_boundary_conditions():
    T = P2P.duration_s
    for t in (-0.5, 0.0, T, T + 3.0):
        s = P2P.sample(t)
        for attr in LEVELS[1:] + HEADING[1:]:
            assert np.all(getattr(s, attr) == 0.0), (t, attr)
    assert np.array_equal(P2P.sample(0.0).x_ned_m, [1.0, -2.0, -0.5])
    assert np.array_equal(P2P.sample(T).x_ned_m, [3.5, 1.0, -2.5])          # exact end
    assert np.array_equal(P2P.sample(T + 10).x_ned_m, [3.5, 1.0, -2.5])     # holds it
    np.testing.assert_allclose(P2P.sample(0.0).b1d, [math.cos(0.3), math.sin(0.3), 0], atol=1e-15)
    np.testing.assert_allclose(P2P.sample(T).b1d, [math.cos(-1.2), math.sin(-1.2), 0], atol=1e-15)
    # symmetric profile: half way in time is half way in space, at peak speed 1.875 D/T
    mid = P2P.sample(T / 2)
    D = np.array([2.5, 3.0, -2.0])
    np.testing.assert_allclose(mid.x_ned_m, [1.0, -2.0, -0.5] + D / 2, atol=1e-14)
    np.testing.assert_allclose(mid.v_ned_m_s, D * 630 / 256 / T, rtol=1e-13)
    # the start is approached smoothly: |x - x0| grows like t^5
    d1 = np.linalg.norm(P2P.sample(1e-2).x_ned_m - P2P.start_ned_m)
    d2 = np.linalg.norm(P2P.sample(2e-2).x_ned_m - P2P.start_ned_m)
    assert 31.0 < d2 / d1 < 33.0
    assert PointToPoint([0, 0, 0], [1, 0, 0], 2.0, start_yaw_rad=0.5).end_yaw_rad == 0.5


def test_figure8_matches_closed_form():
    """The figure8_wind pattern: x = 1.25 sin t, y = 0.75 sin 2t (period 2 pi, centre c)."""
    c = np.array([0.4, -0.3, -2.0])
    f8 = Figure8(c, amplitude_m=(1.25, 0.75), period_s=2 * math.pi)
    for t in np.linspace(0.0, 13.0, 41):
        s = f8.sample(t)
        np.testing.assert_allclose(s.x_ned_m, c + [1.25 * math.sin(t), 0.75 * math.sin(2 * t), 0], atol=1e-14)
        np.testing.assert_allclose(s.v_ned_m_s, [1.25 * math.cos(t), 1.5 * math.cos(2 * t), 0], atol=1e-14)
        np.testing.assert_allclose(s.a_ned_m_s2, [-1.25 * math.sin(t), -3 * math.sin(2 * t), 0], atol=1e-14)
        np.testing.assert_allclose(s.j_ned_m_s3, [-1.25 * math.cos(t), -6 * math.cos(2 * t), 0], atol=1e-13)
        np.testing.assert_allclose(s.s_ned_m_s4, [1.25 * math.sin(t), 12 * math.sin(2 * t), 0], atol=1e-13)
        np.testing.assert_array_equal(s.b1d, [1.0, 0.0, 0.0])


def test_ramped_pattern_is_the_pattern_delayed_by_half_the_ramp():
    Tr = 2.0
    plain = Figure8([0, 0, -2], period_s=5.0)
    ramped = Figure8([0, 0, -2], period_s=5.0, ramp_s=Tr, duration_s=30.0)
    for t in np.linspace(Tr, 30.0 - Tr, 25):
        a, b = ramped.sample(t), plain.sample(t - Tr / 2)
        for attr in LEVELS:
            np.testing.assert_allclose(getattr(a, attr), getattr(b, attr), atol=1e-12)
    for t in (-1.0, 0.0, 30.0, 31.0):          # at rest at both ends, through snap
        s = ramped.sample(t)
        for attr in LEVELS[1:]:
            assert np.all(getattr(s, attr) == 0.0), (t, attr)
    np.testing.assert_array_equal(ramped.sample(0.0).x_ned_m, [0, 0, -2])
    # the path is unchanged during the ramps: still on the Lissajous curve
    for t in (0.3, 1.0, 1.7, 28.9):
        x, y, _ = ramped.sample(t).x_ned_m
        th = math.asin(np.clip(x / 1.25, -1, 1))
        assert abs(abs(y) - abs(0.75 * math.sin(2 * th))) < 1e-12


def test_circle_geometry_and_velocity_heading():
    c = np.array([1.0, 2.0, -3.0])
    cw = Circle(c, 1.5, 6.0, yaw_mode="velocity")
    ccw = Circle(c, 1.5, 6.0, direction="counterclockwise")
    om = 2 * math.pi / 6.0
    for t in np.linspace(0.0, 9.0, 19):
        s = cw.sample(t)
        np.testing.assert_allclose(s.x_ned_m, c + 1.5 * np.array([math.cos(om * t), math.sin(om * t), 0]), atol=1e-14)
        assert abs(np.linalg.norm(s.x_ned_m - c) - 1.5) < 1e-13
        assert abs(np.linalg.norm(s.v_ned_m_s) - 1.5 * om) < 1e-13
        np.testing.assert_allclose(s.a_ned_m_s2, -om ** 2 * (s.x_ned_m - c), atol=1e-13)
        np.testing.assert_allclose(s.b1d, s.v_ned_m_s / np.linalg.norm(s.v_ned_m_s), atol=1e-14)
        np.testing.assert_allclose(ccw.sample(t).x_ned_m,
                                   c + 1.5 * np.array([math.cos(om * t), -math.sin(om * t), 0]), atol=1e-14)
    assert cw.sample(1.0).v_ned_m_s[1] > 0          # clockwise from above: north -> east


def test_velocity_heading_follows_travel_during_ramp():
    f8 = Figure8([0, 0, -2], yaw_mode="velocity", ramp_s=2.0, duration_s=20.0)
    for t in np.linspace(0.05, 19.95, 60):
        s = f8.sample(t)
        v = s.v_ned_m_s[:2]
        assert np.linalg.norm(v) > 0
        np.testing.assert_allclose(s.b1d[:2], v / np.linalg.norm(v), atol=1e-12)


def test_heading_from_yaw_closed_form():
    b, bd, bdd = heading_from_yaw(0.0, 2.0, 3.0)
    np.testing.assert_allclose(b, [1, 0, 0])
    np.testing.assert_allclose(bd, [0, 2, 0])
    np.testing.assert_allclose(bdd, [-4, 3, 0])


# --------------------------------------------------------------------------- sequences
def _mission():
    f8 = Figure8([0.5, 0.5, -2.0], (1.25, 0.75), 2 * math.pi, yaw_mode="velocity",
                 ramp_s=2.0, duration_s=12.0)
    return mission([0.0, 0.0, 0.0], f8, climb_s=3.0, land_s=4.0), f8


def test_mission_phases_and_end_points():
    m, f8 = _mission()
    assert m.phase_names == ("takeoff", "trajectory", "land")
    assert m.duration_s == pytest.approx(3.0 + 12.0 + 4.0)
    assert [m.phase_at(t) for t in (-1.0, 0.0, 2.99, 3.0, 14.9, 15.0, 19.0, 19.01, 99.0)] == [
        "takeoff", "takeoff", "takeoff", "trajectory", "trajectory", "land", "land", "hold", "hold"]
    np.testing.assert_array_equal(m.sample(0.0).x_ned_m, [0, 0, 0])
    np.testing.assert_array_equal(m.sample(3.0).x_ned_m, f8.sample(0.0).x_ned_m)
    end = f8.sample(12.0).x_ned_m
    np.testing.assert_array_equal(m.sample(19.0).x_ned_m, [end[0], end[1], 0.0])
    np.testing.assert_array_equal(m.sample(50.0).x_ned_m, [end[0], end[1], 0.0])
    assert m.sample(7.0).t_s == 7.0
    np.testing.assert_allclose(m.sample(7.0).x_ned_m, f8.sample(4.0).x_ned_m, atol=0)
    assert m.start_of("land") == pytest.approx(15.0)


def _join_jump(seq, t_join, delta=1e-7):
    a, b = seq.sample(t_join - delta), seq.sample(t_join + delta)
    return max(float(np.max(np.abs(getattr(a, k) - getattr(b, k)))) for k in LEVELS + HEADING)


def test_mission_is_continuous_through_snap_at_joins():
    m, _ = _mission()
    segs = [traj for _, traj in m.segments]
    for left, right in zip(segs[:-1], segs[1:], strict=False):
        # the two segments' values at the join: left end (left limit) == right start
        a, b = left.sample(left.duration_s), right.sample(0.0)
        for k in LEVELS + HEADING:
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=0, atol=1e-15, err_msg=k)
    for t_join in (3.0, 15.0, 19.0):
        # sampled across the join, every level moves by O(delta) (snap: crackle * delta,
        # crackle <= 15120 D / T^5 ~ 130 m/s^5 here), and shrinks with delta: no step
        j1, j2 = _join_jump(m, t_join, 1e-7), _join_jump(m, t_join, 1e-8)
        assert j1 < 1e-4 and j2 < 0.2 * j1 + 1e-13, (t_join, j1, j2)
    # and the finite-difference check holds on the whole mission away from the joins
    breaks = [0.0, 3.0, 5.0, 13.0, 15.0, 19.0]
    assert fd_errors(m, safe_times(-0.5, 20.0, 120, breaks), LEVELS) < 1e-7
    assert fd_errors(m, safe_times(-0.5, 20.0, 120, breaks), HEADING) < 1e-7


def test_join_check_detects_a_jump_and_mission_refuses_unsmooth_patterns():
    unramped = Figure8([0, 0, -2], duration_s=6.0)
    seq = Sequence([("takeoff", PointToPoint([0, 0, 0], [0, 0, -2], 3.0)), ("trajectory", unramped)])
    assert _join_jump(seq, 3.0) > 1.0           # velocity steps from 0 to (1.25, 1.5)
    with pytest.raises(ValueError, match="start at rest"):
        mission([0, 0, 0], unramped, 3.0)
    with pytest.raises(ValueError, match="finite duration"):
        mission([0, 0, 0], Figure8([0, 0, -2], ramp_s=1.0), 3.0)
    m = mission([0, 0, 0], Figure8([0, 0, -2], ramp_s=1.0), 3.0, land=False)
    assert m.phase_names == ("takeoff", "trajectory") and m.duration_s == math.inf
    moving_at_end = Sequence([("a", Hover([1, 0, -2], duration_s=1.0)),
                              ("b", Circle([0, 0, -2], 1.0, 4.0, duration_s=8.0))])
    assert np.linalg.norm(moving_at_end.sample(9.0).v_ned_m_s) == pytest.approx(2 * math.pi / 4)
    with pytest.raises(ValueError, match="end at rest"):
        mission([0, 0, 0], moving_at_end, 3.0)


def test_invalid_constructions_refused():
    with pytest.raises(ValueError, match="duration_s"):
        PointToPoint([0, 0, 0], [1, 0, 0], 0.0)
    with pytest.raises(ValueError, match="start_ned_m"):
        PointToPoint([0, 0], [1, 0, 0], 1.0)
    with pytest.raises(ValueError, match="position_ned_m"):
        Hover([0, float("nan"), 0])
    with pytest.raises(ValueError, match="period_s"):
        Circle([0, 0, 0], 1.0, -2.0)
    with pytest.raises(ValueError, match="2 \\* ramp_s"):
        Figure8([0, 0, 0], ramp_s=3.0, duration_s=5.0)
    with pytest.raises(ValueError, match="amplitude_m"):
        Figure8([0, 0, 0], amplitude_m=(1.0, 0.0))
    with pytest.raises(ValueError, match="only the last"):
        Sequence([("a", Hover([0, 0, 0])), ("b", Hover([0, 0, 0]))])
    with pytest.raises(ValueError, match="finite"):
        Hover([0, 0, 0]).sample(float("nan"))
    arr = Hover([1, 2, 3]).position_ned_m
    with pytest.raises(ValueError):
        arr[0] = 5.0                            # stored arrays are read-only


# --------------------------------------------------------------------------- config
def _table(d):
    return Table(d, file="scen.toml", prefix="trajectory")


def test_config_builds_each_type():
    f8 = trajectory_from_table(_table({"type": "figure8", "center_ned_m": [0, 0, -2],
                                       "amplitude_m": [1.25, 0.75], "period_s": 2 * math.pi,
                                       "ramp_s": 2.0, "duration_s": 40.0}))
    assert isinstance(f8, Figure8) and f8.amplitude_m == (1.25, 0.75)
    assert f8.ramp_s == 2.0 and f8.duration_s == 40.0 and f8.yaw_mode == "fixed"
    np.testing.assert_array_equal(f8.center_ned_m, [0, 0, -2])
    h = trajectory_from_table(_table({"type": "hover", "position_ned_m": [1, 2, -3], "yaw_rad": 0.5}))
    assert isinstance(h, Hover) and h.duration_s == math.inf and h.yaw_rad == 0.5
    p = trajectory_from_table(_table({"type": "point_to_point", "start_ned_m": [0, 0, -1],
                                      "end_ned_m": [2, 0, -1], "duration_s": 4, "start_yaw_rad": 0.2}))
    assert isinstance(p, PointToPoint) and p.duration_s == 4.0 and p.end_yaw_rad == 0.2
    c = trajectory_from_table(_table({"type": "circle", "center_ned_m": [0, 0, -2], "radius_m": 1.5,
                                      "period_s": 8, "yaw_mode": "velocity",
                                      "direction": "counterclockwise"}))
    assert isinstance(c, Circle) and c.radius_m == 1.5 and c.omega_rad_s < 0
    d = trajectory_from_table(_table({"type": "figure8", "center_ned_m": [0, 0, -2]}))
    assert d.amplitude_m == (1.25, 0.75) and d.period_s == pytest.approx(2 * math.pi)


@pytest.mark.parametrize("table, key, words", [
    ({"type": "hover", "position_ned_m": [0, 0, -2], "radius_m": 1.0}, "trajectory.radius_m", "unknown key"),
    ({"type": "figure8", "center_ned_m": [0, 0, -2], "period": 3.0}, "trajectory.period", "unknown key"),
    ({"type": "figure8", "center_ned_m": [0, 0, -2], "period_s": -1.0}, "trajectory.period_s", ">= 0.5"),
    ({"type": "circle", "center_ned_m": [0, 0, -2], "radius_m": 1, "period_s": "ten"},
     "trajectory.period_s", "expected a number"),
    ({"type": "circle", "center_ned_m": [0, 0, -2], "radius_m": 0, "period_s": 3}, "trajectory.radius_m", ">= 0.001"),
    ({"type": "figure8", "center_ned_m": [0, 0], "period_s": 3}, "trajectory.center_ned_m", "3 numbers"),
    ({"type": "figure8", "center_ned_m": [0, 0, -2], "amplitude_m": [1, -1]}, "trajectory.amplitude_m[1]", ">= 0.001"),
    ({"type": "figure8", "center_ned_m": [0, 0, -2], "ramp_s": 3, "duration_s": 5},
     "trajectory.duration_s", "2 * ramp_s"),
    ({"type": "figure8", "center_ned_m": [0, 0, -2], "ramp_s": -1}, "trajectory.ramp_s", ">= 0"),
    ({"type": "circle", "center_ned_m": [0, 0, -2], "radius_m": 1, "period_s": 3,
      "yaw_mode": "velocity", "yaw_rad": 1.0}, "trajectory.yaw_rad", "not used"),
    ({"type": "spiral"}, "trajectory.type", "not one of"),
    ({"position_ned_m": [0, 0, -2]}, "trajectory.type", "required"),
    ({"type": "point_to_point", "start_ned_m": [0, 0, 0], "end_ned_m": [1, 0, 0]},
     "trajectory.duration_s", "required"),
    ({"type": "hover", "position_ned_m": [0, 0, -2], "duration_s": 0}, "trajectory.duration_s", ">= 0.01"),
    ({"type": "circle", "center_ned_m": [0, 0, -2], "radius_m": 1, "period_s": 3,
      "direction": "left"}, "trajectory.direction", "not one of"),
])
def test_config_refusals_name_file_and_key(table, key, words):
    with pytest.raises(ConfigError) as ei:
        trajectory_from_table(_table(table))
    assert ei.value.key == key and ei.value.file == "scen.toml"
    assert str(ei.value).startswith(f"scen.toml: {key}:") and words in str(ei.value)


def test_config_from_toml_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[trajectory]\ntype = "circle"\ncenter_ned_m = [0.0, 0.0, -2.0]\n'
                 'radius_m = 1.0\nperiod_s = 6.0\nramp_s = 1.5\nduration_s = 30.0\nbogus_m = 1\n')
    with pytest.raises(ConfigError, match=r"s\.toml: trajectory\.bogus_m: unknown key"):
        trajectory_from_table(Table.load(p).section("trajectory"))
    p.write_text(p.read_text().replace("bogus_m = 1\n", ""))
    c = trajectory_from_table(Table.load(p).section("trajectory"))
    assert isinstance(c, Circle) and c.ramp_s == 1.5 and c.duration_s == 30.0
