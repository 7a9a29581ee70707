"""Sensor models of sim-bridge --px4, the [sensors] table, the wire codec and the actuator map."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sanm_companion.config.validate import ConfigError, Table  # noqa: E402
from sanm_companion.core import so3  # noqa: E402
from sanm_companion.mavlink.fastpath import pack  # noqa: E402
from sim_bridge.link.codec import GeoOrigin, ned_to_geodetic, pressure_Pa_at  # noqa: E402
from sim_bridge.px4 import codec  # noqa: E402
from sim_bridge.px4.actuators import RotorSpeedMap, hover_output  # noqa: E402
from sim_bridge.px4.sensors import (  # noqa: E402
    ACCEL_DITHER_M_S2,
    GYRO_DITHER_RAD_S,
    SensorModel,
    SensorSpec,
    isa_density_kg_m3,
    isa_pressure_Pa,
    isa_temperature_C,
    parse_override,
    sensors_from_table,
    sensors_with_overrides,
)

HOME = GeoOrigin()
G = 9.80665


@dataclass
class FakeTruth:
    t_s: float
    x_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    R: np.ndarray
    Omega_frd_rad_s: np.ndarray
    specific_force_frd_m_s2: np.ndarray


def _rest(t=0.0, R=None, x=(0.0, 0.0, -0.1)):
    return FakeTruth(t, np.array(x, float), np.zeros(3), np.eye(3) if R is None else R, np.zeros(3),
                     np.array([0.0, 0.0, -G]))


def _model(**kw):
    return SensorModel(SensorSpec(**kw), 0, lambda x: ned_to_geodetic(x, HOME))


# ------------------------------------------------------------------ physics
def test_isa_against_hydrostatic_integration_and_the_bridge_formula():
    # dp/dh = -p g / (R_air T(h)), T = 288.15 - 0.0065 h, integrated numerically from sea level
    h = np.linspace(0.0, 3000.0, 300001)
    T = 288.15 - 0.0065 * h
    lnp = math.log(101325.0) - np.concatenate(([0.0], np.cumsum(
        0.5 * (G / (287.05287 * T[1:]) + G / (287.05287 * T[:-1])) * np.diff(h))))
    for alt in (0.0, 488.0, 1500.0, 3000.0):
        p_num = math.exp(np.interp(alt, h, lnp))
        assert isa_pressure_Pa(alt) == pytest.approx(p_num, rel=1e-7)
        assert isa_pressure_Pa(alt) == pytest.approx(pressure_Pa_at(alt), abs=0.5)
        assert isa_density_kg_m3(alt) == pytest.approx(p_num / (287.05287 * (288.15 - 0.0065 * alt)), rel=1e-6)
    assert isa_temperature_C(0.0) == pytest.approx(15.0)


def test_noise_off_is_truth_plus_a_zero_mean_alternating_dither():
    m = _model(noise=False)
    a = [m.imu(_rest(k * 0.004)) for k in range(1, 5)]
    acc = np.array([s.accel_frd_m_s2 for s in a])
    gyr = np.array([s.gyro_frd_rad_s for s in a])
    assert np.allclose(np.abs(acc - [0, 0, -G]), ACCEL_DITHER_M_S2, rtol=0, atol=1e-12)
    assert np.allclose(np.abs(gyr), GYRO_DITHER_RAD_S, rtol=0, atol=1e-15)
    assert np.allclose(acc[0::2] + acc[1::2], 2 * np.array([0, 0, -G]))     # zero mean over two samples
    assert np.allclose(gyr[0::2] + gyr[1::2], 0.0)


def _px4_stale(values: np.ndarray, lsb: float) -> int:
    """PX4 simulator_mavlink + DataValidator: quantise (truncate) then count equal values (shared counter)."""
    q = np.trunc(values / lsb) * lsb
    count, worst = 0, 0
    for k in range(1, len(q)):
        for i in range(q.shape[1]):
            count = count + 1 if abs(q[k, i] - q[k - 1, i]) < 1e-6 else 0
        worst = max(worst, count)
    return worst


def test_dither_keeps_px4_from_declaring_a_resting_imu_stale():
    m = _model(noise=False)
    s = [m.imu(_rest(k * 0.004)) for k in range(1, 400)]
    assert _px4_stale(np.array([x.accel_frd_m_s2 for x in s]), G / 2048) == 0
    assert _px4_stale(np.array([x.gyro_frd_rad_s for x in s]), math.radians(2000 / 32768)) == 0
    baro = [m.baro(_rest(k * 0.02)) for k in range(1, 200)]
    p = np.array([[b.pressure_Pa / 100.0] for b in baro if b is not None], dtype=np.float32).astype(float)
    assert _px4_stale(p, 1e-9) == 0
    # and without the dither the same resting IMU would be stale within PX4's 100 samples
    flat = np.tile([0.0, 0.0, -G], (400, 1))
    assert _px4_stale(flat, G / 2048) > 100


def test_noise_sizes_and_biases_match_the_spec_and_are_seeded():
    spec = dict(accel_noise_m_s2=0.03, accel_bias_m_s2=0.05, gyro_noise_rad_s=0.003, gyro_bias_rad_s=0.0087)
    m = SensorModel(SensorSpec(**spec), 5, lambda x: ned_to_geodetic(x, HOME))
    s = [m.imu(_rest(k * 0.004)) for k in range(1, 20001)]
    acc = np.array([x.accel_frd_m_s2 for x in s]) - [0, 0, -G]
    gyr = np.array([x.gyro_frd_rad_s for x in s])
    assert np.allclose(acc.std(axis=0), np.hypot(0.03, ACCEL_DITHER_M_S2), rtol=0.03)
    assert np.allclose(gyr.std(axis=0), np.hypot(0.003, GYRO_DITHER_RAD_S), rtol=0.03)
    assert np.allclose(acc.mean(axis=0), m.accel_bias_m_s2, atol=4 * 0.03 / math.sqrt(20000))
    assert np.allclose(gyr.mean(axis=0), m.gyro_bias_rad_s, atol=4 * 0.003 / math.sqrt(20000))
    same = SensorModel(SensorSpec(**spec), 5, lambda x: ned_to_geodetic(x, HOME)).imu(_rest(0.004))
    other = SensorModel(SensorSpec(**spec), 6, lambda x: ned_to_geodetic(x, HOME)).imu(_rest(0.004))
    assert same == s[0] and other != s[0]
    # a sensor's noise stream does not depend on another sensor's settings
    alt = SensorModel(SensorSpec(**spec, mag_rate_hz=20.0, gps_noise_h_m=3.0), 5, lambda x: ned_to_geodetic(x, HOME))
    assert alt.imu(_rest(0.004)) == s[0]


def test_magnetometer_is_the_home_field_in_body_axes():
    m = _model(noise=False)
    R = so3.quat_to_R(np.array([math.cos(0.6), 0.1, -0.2, math.sin(0.6)]) / np.linalg.norm(
        [math.cos(0.6), 0.1, -0.2, math.sin(0.6)]))
    got = m.mag(_rest(0.0, R=R))
    field = np.array(SensorSpec().mag_field_ned_gauss)
    assert np.allclose(np.array(got.field_frd_gauss), R.T @ field, atol=1.1e-4)
    assert np.linalg.norm(R @ np.array(got.field_frd_gauss) - field) < 2e-4
    yaw90 = m.mag(_rest(0.01, R=np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])))   # nose east
    assert yaw90.field_frd_gauss[1] == pytest.approx(-field[0], abs=2e-4)          # north is on the left


def test_barometer_noise_is_consistent_between_pressure_and_pressure_altitude():
    m = _model(noise=True, baro_noise_Pa=1.0, seed=2)
    for k in range(30):
        b = m.baro(_rest(k * 0.02, x=(0.0, 0.0, -10.0)))
        # the altitude whose ISA pressure is the measured one
        lo, hi = 400.0, 600.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if isa_pressure_Pa(mid) > b.pressure_Pa else (lo, mid)
        assert b.pressure_alt_m == pytest.approx(0.5 * (lo + hi), abs=2e-4)
        assert abs(b.pressure_alt_m - 498.0) < 1.0


def test_gps_without_noise_is_the_truth_and_its_drift_has_the_set_size_and_time_constant():
    m = _model(noise=False)
    t = _rest(0.0, x=(3.0, -4.0, -2.0))
    g = m.gps(t)
    assert (g.lat_deg, g.lon_deg, g.alt_m) == ned_to_geodetic(t.x_ned_m, HOME)
    drift = SensorModel(SensorSpec(gps_noise_h_m=0.0, gps_noise_v_m=0.0, gps_drift_h_m=0.5, gps_drift_v_m=1.0,
                                   gps_drift_tau_s=20.0, gps_vel_noise_m_s=0.0), 3, lambda x: x.copy())
    xs = []
    for k in range(100000):               # 10 Hz for 10000 s
        f = drift.gps(_rest(k * 0.1, x=(0.0, 0.0, 0.0)))
        xs.append((f.lat_deg, f.lon_deg, f.alt_m))
    e = np.array(xs)
    assert np.allclose(e.std(axis=0), [0.5, 0.5, 1.0], rtol=0.1)
    # first-order Gauss-Markov: e[k+1] = a e[k] + w, a = exp(-dt / tau) (least-squares slope)
    for i in range(3):
        a = float(np.dot(e[:-1, i], e[1:, i]) / np.dot(e[:-1, i], e[:-1, i]))
        assert a == pytest.approx(math.exp(-0.1 / 20.0), abs=1e-3)


def test_sensor_rates_on_the_imu_grid():
    m = _model(noise=False)
    n = {"mag": 0, "baro": 0, "gps": 0}
    for k in range(1, 2501):               # 10 s at 250 Hz, the first step at 4 ms (as the simulator)
        tr = _rest(k * 0.004)
        m.imu(tr)
        n["mag"] += m.mag(tr) is not None
        n["baro"] += m.baro(tr) is not None
        n["gps"] += m.gps(tr) is not None
    # due at k / rate, k = 0 .. 10 rate; the t = 0 sample goes out with the first step (4 ms)
    assert n == {"mag": 1001, "baro": 501, "gps": 101}


# ------------------------------------------------------------------ the [sensors] table
def test_sensors_table_defaults_overrides_and_refusals(tmp_path):
    assert sensors_from_table(Table({}, "f.toml", "sensors")) == SensorSpec()
    s = sensors_with_overrides({"baro_noise_Pa": 2.0}, [("noise", False), ("gps_rate_hz", 5)], "f.toml")
    assert s.noise is False and s.baro_noise_Pa == 2.0 and s.gps_rate_hz == 5.0
    with pytest.raises(ConfigError, match=r"^f\.toml: sensors\.gyro_nois: unknown key"):
        sensors_from_table(Table({"gyro_nois": 0.1}, "f.toml", "sensors"))
    with pytest.raises(ConfigError, match=r"sensors\.mag_rate_hz: must be <= 250"):
        sensors_from_table(Table({"mag_rate_hz": 400}, "f.toml", "sensors"))
    with pytest.raises(ConfigError, match=r"sensors\.mag_field_ned_gauss: field strength"):
        sensors_from_table(Table({"mag_field_ned_gauss": [0.0, 0.0, 0.01]}, "f.toml", "sensors"))
    with pytest.raises(ConfigError, match=r"sensors\.noise: expected true or false"):
        sensors_from_table(Table({"noise": 1}, "f.toml", "sensors"))
    assert parse_override("mag_field_ned_gauss=[0.2, 0, 0.4]") == ("mag_field_ned_gauss", [0.2, 0, 0.4])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_override("noise")
    with pytest.raises(ValueError, match="not a number"):
        parse_override("noise=yes please")


def test_scenario_sensors_table_is_validated_with_file_and_key(tmp_path):
    from sanm_companion.config.mission_file import load_mission
    from sim_bridge.scenario import load_scenario

    good = tmp_path / "s.toml"
    good.write_text('vehicle = "iris"\nduration_s = 5.0\n[trajectory]\ntype = "hover"\n'
                    'position_ned_m = [0.0, 0.0, -2.0]\n[sensors]\nnoise = false\ngps_rate_hz = 5.0\n')
    sc = load_scenario(good)
    assert sc.sensors.noise is False and sc.sensors.gps_rate_hz == 5.0
    assert load_mission(good).name == "s"       # the fly daemon ignores the simulator's table
    assert load_scenario("hover_nominal").sensors == SensorSpec()
    bad = tmp_path / "b.toml"
    bad.write_text(good.read_text().replace("gps_rate_hz = 5.0", "gps_rate_hz = -5.0"))
    with pytest.raises(ConfigError, match=rf"^{bad}: sensors\.gps_rate_hz: must be >= 0\.5"):
        load_scenario(bad)
    odd = tmp_path / "o.toml"
    odd.write_text(good.read_text().replace("[sensors]\n", "[sensors]\nimu_rate_hz = 300.0\n"))
    with pytest.raises(ConfigError, match=rf"^{odd}: sensors\.imu_rate_hz: 300 Hz must divide the physics rate"):
        load_scenario(odd)


# ------------------------------------------------------------------ wire
def test_hil_sensor_round_trip_through_pymavlink():
    m = _model(noise=False)
    tr = _rest(0.004)
    imu, mag, baro = m.imu(tr), m.mag(tr), m.baro(tr)
    mav = mavlink.MAVLink(None, 1, 1)
    buf = pack(mav, codec.HIL_SENSOR_CLASS, codec.hil_sensor_fields(imu, mag, baro))
    msg = mavlink.MAVLink(None).parse_buffer(buf)[0]
    assert msg.get_type() == "HIL_SENSOR" and msg.time_usec == 4000
    assert msg.fields_updated == 0x1FFF & ~0x400                       # all but differential pressure
    assert msg.zacc == pytest.approx(imu.accel_frd_m_s2[2], rel=1e-6)
    assert msg.abs_pressure == pytest.approx(baro.pressure_Pa / 100.0, rel=1e-7)
    assert msg.xmag == pytest.approx(mag.field_frd_gauss[0], rel=1e-6)
    only_imu = codec.hil_sensor_fields(imu)
    assert only_imu[14] == 0x3F


def test_hil_gps_units():
    m = _model(noise=False)
    tr = FakeTruth(0.1, np.array([10.0, -5.0, -3.0]), np.array([1.5, -2.0, 0.5]), np.eye(3), np.zeros(3),
                   np.array([0, 0, -G]))
    g = m.gps(tr)
    mav = mavlink.MAVLink(None, 1, 1)
    msg = mavlink.MAVLink(None).parse_buffer(pack(mav, codec.HIL_GPS_CLASS, codec.hil_gps_fields(g)))[0]
    lat, lon, alt = ned_to_geodetic(tr.x_ned_m, HOME)
    assert msg.lat == round(lat * 1e7) and msg.lon == round(lon * 1e7) and msg.alt == round(alt * 1e3)
    assert (msg.vn, msg.ve, msg.vd, msg.vel) == (150, -200, 50, 250)
    assert msg.cog == round(math.degrees(math.atan2(-2.0, 1.5)) * 100) % 36000
    assert msg.eph == 100 and msg.epv == 150 and msg.fix_type == 3


# ------------------------------------------------------------------ actuators
def test_rotor_speed_map_is_gazebo_classic_iris():
    r = RotorSpeedMap()
    assert r.rotor_speeds([0.0, 0.5, 1.0, 0.075], True, 1100.0) == ([100.0, 600.0, 1100.0, 175.0], 0)
    assert r.rotor_speeds([0.7] * 4, False, 1100.0) == ([0.0] * 4, 0)
    assert r.rotor_speeds([-0.2, 1.3], True, 1100.0) == ([100.0, 1100.0], 2)
    assert r.rotor_speeds([1.0], True, 900.0) == ([900.0], 0)           # capped at the vehicle's omega_max


def test_hover_output_against_the_jsbsim_vehicle():
    from sanm_companion.config.vehicle_file import load_vehicle
    from sim_bridge.vehicle import JSBSimQuad

    v = load_vehicle("iris")
    u = hover_output(v.mass_kg, v.c_T_N_per_radps2, len(v.rotors), G)
    assert u == pytest.approx((math.sqrt(1.5 * G / (4 * 5.84e-6)) - 100.0) / 1000.0)
    assert 0.65 < u < 0.75       # PX4 v1.13 thrust (u - 0.075) / 0.875 = 0.71, inside MPC_THR_HOVER's 0.1..0.8
    with JSBSimQuad(v, physics_rate_hz=1000.0, on_ground=False, initial_position_ned_m=(0, 0, -5)) as q:
        w, _ = RotorSpeedMap().normalized([float(np.float32(u))] * 4, True, v.omega_max_rad_s)
        assert w[0] == pytest.approx(q.hover_cmd, rel=1e-6)
        q.step(w, 2000)
        assert abs(q.truth().x_ned_m[2] + 5.0) < 0.01
