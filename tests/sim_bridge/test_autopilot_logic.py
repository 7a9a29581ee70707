"""The autopilot logic without sockets: modes, arming checks, offboard rules, failsafe,
auto-disarm, parameters, actuator mapping, telemetry scheduler, pacer, codec units."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.so3 import R_to_quat, euler_to_R
from sim_bridge.autopilot.actuators import ActuatorMapper
from sim_bridge.autopilot.commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    Commander,
    LandDetector,
    Observation,
    OutputSource,
)
from sim_bridge.autopilot.modes import FlightMode, custom_mode_of, mode_from_custom
from sim_bridge.autopilot.params import ParamStore
from sim_bridge.link import codec
from sim_bridge.link.clock import RealTimePacer
from sim_bridge.link.endpoint import UdpEndpoint, parse_url
from sim_bridge.link.scheduler import TelemetryScheduler

DT = 0.004


def obs(t, z=-0.1, on_ground=True, v=(0, 0, 0), R=None, battery=1.0):
    return Observation(t, np.array([0.0, 0.0, z]), np.array(v, float), np.eye(3) if R is None else R,
                       on_ground, battery)


def stream(c: Commander, t0: float, t1: float, o=None):
    t = t0
    while t < t1 - 1e-9:
        c.on_setpoint(t)
        c.update(t, o or obs(t))
        t += DT
    return t


# ------------------------------------------------------------------ modes
def test_custom_mode_round_trip_and_px4_numbers():
    assert custom_mode_of(FlightMode.OFFBOARD) == 6 << 16
    assert custom_mode_of(FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert custom_mode_of(FlightMode.LAND) == (4 << 16) | (6 << 24)
    for m in FlightMode:
        assert mode_from_custom(custom_mode_of(m)) is m
    assert mode_from_custom(3 << 16) is None          # POSCTL not implemented


# ------------------------------------------------------------------ arming and modes
def test_prearm_checks_refuse_with_reasons_and_force_overrides():
    c = Commander(ParamStore(), obs(0.0))
    tilted = euler_to_R(math.radians(70), 0, 0)
    assert c.command_arm(0.0, obs(0.0, R=tilted), True, False) == MAV_RESULT_DENIED
    assert any("tilt 70 deg" in m.text for m in c.drain_messages())
    assert c.command_arm(0.0, obs(0.0, battery=0.05), True, False) == MAV_RESULT_DENIED
    assert any("battery" in m.text for m in c.drain_messages())
    nan = Observation(0.0, np.array([np.nan, 0, 0]), np.zeros(3), np.eye(3), True)
    assert c.command_arm(0.0, nan, True, False) == MAV_RESULT_DENIED
    assert not c.armed
    assert c.command_arm(0.0, obs(0.0, R=tilted), True, True) == MAV_RESULT_ACCEPTED   # 21196
    assert c.armed and c.output_source() is OutputSource.IDLE


def test_disarm_in_air_refused_unless_forced():
    c = Commander(ParamStore(), obs(0.0))
    assert c.command_arm(0.0, obs(0.0), True, False) == MAV_RESULT_ACCEPTED
    for k in range(50):
        c.update(k * DT, obs(k * DT, z=-2.0, on_ground=False))
    assert not c.landed and c.has_flown
    assert c.command_arm(0.2, obs(0.2), False, False) == MAV_RESULT_DENIED
    assert c.armed
    assert c.command_arm(0.2, obs(0.2), False, True) == MAV_RESULT_ACCEPTED
    assert not c.armed


def test_offboard_needs_a_live_setpoint_stream_as_px4():
    """The default (as PX4 v1.13.3 SITL): one setpoint within COM_OF_LOSS_T is enough."""
    c = Commander(ParamStore(), obs(0.0))
    assert c.command_set_mode(0.0, obs(0.0), 6, 0) == MAV_RESULT_TEMPORARILY_REJECTED
    t = stream(c, 0.0, 0.1)
    assert c.command_set_mode(t, obs(t), 6, 0) == MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.OFFBOARD


def test_offboard_with_a_prestream_rule_needs_one_second_of_setpoints_at_more_than_2_hz():
    p = ParamStore()
    assert p.set("COM_OF_PRESTRM_T", 1.0)[0]
    c = Commander(p, obs(0.0))
    assert c.command_set_mode(0.0, obs(0.0), 6, 0) == MAV_RESULT_TEMPORARILY_REJECTED
    t = stream(c, 0.0, 0.9)
    assert c.command_set_mode(t, obs(t), 6, 0) == MAV_RESULT_TEMPORARILY_REJECTED
    t = stream(c, t, 1.01)
    assert c.command_set_mode(t, obs(t), 6, 0) == MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.OFFBOARD
    # a gap longer than 0.5 s restarts the pre-stream
    c2 = Commander(p, obs(0.0))
    for t in (0.0, 0.4, 0.8, 1.4, 1.6):
        c2.on_setpoint(t)
    assert not c2.offboard_available(1.6)
    assert c2.offboard_available(2.4) is False and c2.offboard_signal(1.6)
    assert c.command_set_mode(t, obs(t), 2, 0) == MAV_RESULT_DENIED     # ALTCTL: not available


def test_arming_in_offboard_needs_setpoints_and_land_mode_cannot_arm():
    c = Commander(ParamStore(), obs(0.0))
    assert c.command_set_mode(0.0, obs(0.0), 4, 6) == MAV_RESULT_ACCEPTED
    assert c.command_arm(0.0, obs(0.0), True, False) == MAV_RESULT_DENIED
    assert any("LAND" in m.text for m in c.drain_messages())
    t = stream(c, 0.0, 1.1)
    assert c.command_set_mode(t, obs(t), 6, 0) == MAV_RESULT_ACCEPTED
    assert c.command_arm(t + 2.0, obs(t + 2.0), True, False) == MAV_RESULT_DENIED   # stream stopped
    assert c.command_arm(t, obs(t), True, False) == MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("act, target", [(0, FlightMode.LAND), (1, FlightMode.HOLD)])
def test_offboard_loss_failsafe_after_com_of_loss_t(act, target):
    p = ParamStore()
    assert p.set("COM_OBL_ACT", act)[0] and p.set("COM_OF_LOSS_T", 0.5)[0]
    c = Commander(p, obs(0.0))
    t = stream(c, 0.0, 1.2)
    c.command_arm(t, obs(t), True, False)
    assert c.command_set_mode(t, obs(t), 6, 0) == MAV_RESULT_ACCEPTED
    t_last = stream(c, t, 2.0, obs(t, z=-3.0, on_ground=False)) - DT
    c.drain_messages()
    for k in range(1, 200):
        tk = t_last + k * DT
        c.update(tk, obs(tk, z=-3.0, on_ground=False))
        if c.mode is not FlightMode.OFFBOARD:
            break
    assert c.mode is target and c.failsafe_active
    assert 0.5 < tk - t_last <= 0.5 + DT + 1e-9
    assert any("Failsafe" in m.text for m in c.drain_messages())
    assert c.output_source() is (OutputSource.LAND if act == 0 else OutputSource.HOLD)
    np.testing.assert_allclose(c.hold_x_ned_m if act == 1 else c.land_x0_ned_m, [0, 0, -3.0])


def test_auto_disarm_after_landing_and_preflight():
    p = ParamStore()
    c = Commander(p, obs(0.0))
    c.command_arm(0.0, obs(0.0), True, False)
    t = 0.0
    while c.armed and t < 20:
        t += DT
        c.update(t, obs(t))
    assert not c.armed and abs(t - p.get("COM_DISARM_PRFLT")) < 2 * DT
    # flew, then landed: COM_DISARM_LAND (2 s) after touchdown (+ 0.3 s detector)
    c.command_arm(t, obs(t), True, False)
    for _k in range(100):
        t += DT
        c.update(t, obs(t, z=-1.0, on_ground=False))
    t_touch = t
    while c.armed and t < t_touch + 10:
        t += DT
        c.update(t, obs(t))
    assert not c.armed
    assert abs((t - t_touch) - (LandDetector.LAND_CONFIRM_S + 2.0)) < 3 * DT


def test_land_detector_hysteresis():
    d = LandDetector(True, 0.0)
    assert d.update(0.05, False, 0.0) is True      # short hop is not take-off
    assert d.update(0.20, False, 0.0) is False
    assert d.update(0.25, True, 1.0) is False      # touching while fast is not landed
    assert d.update(0.30, True, 0.1) is False
    assert d.update(0.61, True, 0.1) is True


# ------------------------------------------------------------------ parameters
def test_param_store_limits_and_choices():
    p = ParamStore()
    assert p.set("COM_OF_LOSS_T", 2.5) == (True, "") and p.get("COM_OF_LOSS_T") == 2.5
    assert p.set("COM_OF_LOSS_T", -1.0)[0] is False and p.get("COM_OF_LOSS_T") == 2.5
    assert p.set("COM_OF_LOSS_T", math.nan)[0] is False
    assert p.set("COM_OBL_RC_ACT", 2)[0] is False and p.get("COM_OBL_RC_ACT") == 4
    assert p.set("COM_OBL_RC_ACT", 4.5)[0] is False
    assert p.set("NOPE", 1)[0] is False
    assert all(len(n) <= 16 for n in p.names())


def test_param_int_bytewise_and_c_cast_decoding():
    four_bytewise = struct.unpack("<f", struct.pack("<i", 4))[0]
    assert codec.decode_param_value(four_bytewise, mavlink.MAV_PARAM_TYPE_INT32, "int") == 4
    assert codec.decode_param_value(5.0, mavlink.MAV_PARAM_TYPE_INT32, "int") == 5      # C cast sender
    assert codec.decode_param_value(0.5, mavlink.MAV_PARAM_TYPE_REAL32, "float") == 0.5
    mav = mavlink.MAVLink(None, 1, 1)
    m = codec.encode_param_value(mav, "COM_OBL_RC_ACT", "int", 5, 6, 1)
    assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == 5


# ------------------------------------------------------------------ actuators
def test_motor_mapping_refuses_nonfinite_and_clamps():
    iris = load_vehicle("iris")
    m = ActuatorMapper(iris, "motors")
    r = m.map([0.5, 1.2, -0.1, 0.3, math.nan, 0, 0, 0])      # NaN in an unused channel is fine
    assert r.ok and r.n_clamped == 2
    np.testing.assert_allclose(r.motor_cmd, [0.5, 1.0, 0.0, 0.3])
    assert not m.map([math.inf, 0, 0, 0, 0, 0, 0, 0]).ok


def test_mixer_matches_vehicle_geometry():
    """Each mixer input must produce a moment of the right sign on the real geometry."""
    iris = load_vehicle("iris")
    m = ActuatorMapper(iris, "mixer")
    pos, ys = iris.rotor_positions_frd_m, iris.rotor_yaw_signs

    def moment(u):
        T = iris.c_T_N_per_radps2 * (u * iris.omega_max_rad_s) ** 2
        roll = np.sum(-pos[:, 1] * T)       # thrust along -z at (x, y): M = r x F
        pitch = np.sum(pos[:, 0] * T)
        yaw = np.sum(ys * iris.c_M_Nm_per_radps2 * (u * iris.omega_max_rad_s) ** 2)
        return np.array([roll, pitch, yaw])

    base = moment(m.map([0, 0, 0, 0.6, 0, 0, 0, 0]).motor_cmd)
    np.testing.assert_allclose(base, 0.0, atol=0.02)
    for axis in range(3):
        c = [0.0] * 8
        c[axis], c[3] = 0.1, 0.6
        M = moment(m.map(c).motor_cmd) - base
        assert M[axis] > 0.05 * abs(M).max() and np.argmax(np.abs(M)) == axis, (axis, M)
    with pytest.raises(ValueError, match="does not fit vehicle 'lee2010'"):
        ActuatorMapper(load_vehicle("lee2010"), "mixer")
    assert ActuatorMapper(load_vehicle("lee2010"), "motors").mixer is None   # pass-through needs none


# ------------------------------------------------------------------ scheduler, pacer
def test_scheduler_rates_and_message_interval_semantics():
    s = TelemetryScheduler({"ODOMETRY": 250.0, "ATTITUDE": 10.0, "GPS_RAW_INT": 0.0})
    counts = {}
    for k in range(1000):                # 4 s at 250 Hz
        for n in s.due(k * DT):
            counts[n] = counts.get(n, 0) + 1
    assert counts == {"ODOMETRY": 1000, "ATTITUDE": 40}
    assert s.set_interval_us("GPS_RAW_INT", 200000, 0.0) and s.rate_hz("GPS_RAW_INT") == pytest.approx(5.0)
    assert s.set_interval_us("ATTITUDE", -1, 0.0) and s.interval_us("ATTITUDE") == -1
    assert s.set_interval_us("ATTITUDE", 0, 0.0) and s.rate_hz("ATTITUDE") == pytest.approx(10.0)
    assert not s.set_interval_us("NOT_A_MESSAGE", 1000, 0.0)
    assert not s.set_interval_us("ATTITUDE", -5, 0.0)


def test_pacer_deadlines_and_resync():
    p = RealTimePacer(speed=2.0, max_lag_s=0.1)
    p.anchor(100.0, 0.0)
    assert p.deadline(1.0) == pytest.approx(100.5)
    assert not p.behind(100.49, 1.0) and p.behind(100.5, 1.0)
    assert p.behind(101.0, 1.0) and p.overruns == 1          # 0.5 s late: re-anchored
    assert p.deadline(1.004) == pytest.approx(101.002)
    with pytest.raises(ValueError):
        RealTimePacer(speed=0.0)


# ------------------------------------------------------------------ codec
def _snapshot(R=None, x=(10.0, -20.0, -5.0), v=(1.0, 2.0, -0.5)):
    R = euler_to_R(0.1, -0.2, 2.0) if R is None else R
    return codec.Snapshot(12.3456, np.array(x), np.array(v), R_to_quat(R), R, np.array([0.1, -0.2, 0.3]),
                          np.array([0.0, 0.0, -9.8]), np.zeros(3), np.array([0.5, 0.6, 0.7, 0.8]))


def _roundtrip(mav, msg):
    rx = mavlink.MAVLink(None)
    return rx.decode(bytearray(msg.pack(mav)))


def test_codec_units_survive_the_wire():
    mav = mavlink.MAVLink(None, 1, 1)
    s = _snapshot()
    o = _roundtrip(mav, codec.encode_odometry(mav, s))
    assert o.time_usec == 12345600 and (o.x, o.y, o.z) == pytest.approx((10.0, -20.0, -5.0))
    np.testing.assert_allclose(s.R @ np.array([o.vx, o.vy, o.vz]), s.v_ned_m_s, atol=1e-6)   # body FRD
    np.testing.assert_allclose(o.q, s.q_wxyz, atol=1e-7)
    g = _roundtrip(mav, codec.encode_global_position_int(mav, s, codec.GeoOrigin(), 488.0))
    back = codec.geodetic_to_ned(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3, codec.GeoOrigin())
    np.testing.assert_allclose(back, s.x_ned_m, atol=0.02)
    assert g.relative_alt == 5000 and (g.vx, g.vy, g.vz) == (100, 200, -50) and g.hdg == round(math.degrees(2.0) * 100)
    a = _roundtrip(mav, codec.encode_attitude(mav, s))
    assert (a.roll, a.pitch, a.yaw) == pytest.approx((0.1, -0.2, 2.0), abs=1e-6)
    assert a.time_boot_ms == 12345
    h = _roundtrip(mav, codec.encode_vfr_hud(mav, s, codec.GeoOrigin()))
    assert h.alt == pytest.approx(493.0) and h.climb == pytest.approx(0.5) and h.throttle == 65
    imu = _roundtrip(mav, codec.encode_highres_imu(mav, s, codec.GeoOrigin()))
    assert imu.zacc == pytest.approx(-9.8) and 900 < imu.abs_pressure < 1013.25


def test_codec_geodesy_against_known_distances():
    o = codec.GeoOrigin(47.0, 8.0, 0.0)
    lat, lon, alt = codec.ned_to_geodetic([1000.0, 0.0, 0.0], o)
    assert (lat - 47.0) * 111_200 == pytest.approx(1000.0, rel=3e-3)     # ~111.2 km per degree at 47 deg
    lat, lon, alt = codec.ned_to_geodetic([0.0, 1000.0, -10.0], o)
    assert (lon - 8.0) * 111_320 * math.cos(math.radians(47)) == pytest.approx(1000.0, rel=3e-3)
    assert alt == 10.0


def test_truth_array_uses_the_shared_layout():
    from sanm_companion.mavlink import layout

    class T:
        mass_kg, inertia_diag_kg_m2 = 1.6, np.array([0.03, 0.03, 0.05])
        force_dist_ned_N, moment_dist_frd_Nm = np.array([1.0, 0, 0]), np.array([0, 0.1, 0])
        x_ned_m, v_ned_m_s, wind_ned_m_s = np.array([1.0, 2, -3]), np.zeros(3), np.array([2.0, 0, 0])

    mav = mavlink.MAVLink(None, 1, 1)
    m = _roundtrip(mav, codec.encode_truth(mav, 2.5, T()))
    assert m.name == "TRUTH" and m.array_id == layout.TRUTH_ARRAY_ID
    d = layout.unpack(layout.TRUTH_ARRAY_ID, m.data)
    assert d["mass_kg"] == pytest.approx(1.6) and d["t_s"] == pytest.approx(2.5)
    np.testing.assert_allclose(d["x_ned_m"], [1, 2, -3])


# ------------------------------------------------------------------ endpoint parsing (no socket)
def test_endpoint_counts_and_isolates_datagrams():
    ep = UdpEndpoint("udpin:127.0.0.1:0", 1, 1, "t")
    tx = mavlink.MAVLink(None, 255, 190)
    hb = tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx)
    assert len(ep.parse_datagram(hb)) == 1
    assert ep.parse_datagram(hb[:7]) == [] and ep.stats["rx_truncated"] == 1
    assert len(ep.parse_datagram(hb)) == 1                 # the cut one did not poison this one
    bad = bytearray(hb)
    bad[-3] ^= 0xFF
    assert ep.parse_datagram(bytes(bad)) == [] and ep.stats["rx_bad_crc"] == 1
    assert ep.parse_datagram(b"\x01\x02\x03hello") == [] and ep.stats["rx_malformed"] >= 1
    unknown = bytes([0xFD, 2, 0, 0, 0, 9, 1, 0xDE, 0xBC, 0x0A, 0, 0, 0, 0])
    assert ep.parse_datagram(unknown) == [] and ep.stats["rx_unknown_id"] == 1
    assert ep.stats["rx_msgs"] == 2


def test_url_parsing():
    assert str(parse_url("udpout://127.0.0.1:14540")) == "udpout:127.0.0.1:14540"
    assert parse_url("udpin:0.0.0.0:14550").mode == "udpin"
    assert parse_url("tcp:1.2.3.4:5").kind == "tcp"
    for bad in ("udpout:127.0.0.1", "udpout:127.0.0.1:0", "udpin:h:x", "udpin:h:70000", "mcast:1.2.3.4:5"):
        with pytest.raises(ValueError):
            parse_url(bad)
