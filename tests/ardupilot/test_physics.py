"""``sim-bridge --ardupilot`` without ArduPilot: the wire format, lockstep frame handling, the
physics behind the servo outputs, the truth log and the command line (no SITL needed).

ArduPilot's side is played by a UDP client sending servo packets built with ``struct``
from the layout in ArduPilot's ``libraries/SITL/examples/JSON/readme.md``; replies are
checked both with ``json.loads`` and against how ArduPilot's own parser reads them.
"""

from __future__ import annotations

import json
import math
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from sanm_companion.config.vehicle_file import load_vehicle
from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.logs.reader import read_tlog
from sim_bridge.ardupilot import protocol
from sim_bridge.ardupilot.physics import ArduPilotPhysics, PhysicsOptions
from sim_bridge.vehicle.truth import VehicleTruth

BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"
SENDER = ("127.0.0.1", 40000)
IRIS = load_vehicle("iris")
U_HOVER = math.sqrt(IRIS.mass_kg * GRAVITY_M_S2 / (4 * IRIS.thrust_max_per_rotor_N))   # 0.7214


def servo_packet(count: int, pwm=(1000, 1000, 1000, 1000), rate: int = 1000, magic: int = 18458) -> bytes:
    n = 16 if magic == 18458 else 32
    pwm = list(pwm) + [0] * (n - len(pwm))
    return struct.pack(f"<HHI{n}H", magic, rate, count, *pwm)


def pwm_for(u: float) -> int:
    return int(round(1000 + 1000 * u))


def parse(reply: bytes) -> dict:
    assert reply.startswith(b"\n") and reply.endswith(b"\n") and reply.count(b"\n") == 2
    return json.loads(reply)


@pytest.fixture
def phys():
    p = ArduPilotPhysics(PhysicsOptions(scenario="hover_nominal", port=0, silence_timeout_s=None))
    p.open()
    yield p
    p.close()


# ------------------------------------------------------------------ wire format
def test_servo_packet_layouts():
    p16 = protocol.decode_servo_packet(servo_packet(7, (1100, 1200, 1300, 1400), rate=1200))
    assert ((p16.frame_rate_hz, p16.frame_count, p16.pwm_us[:5], len(p16.pwm_us))
            == (1200, 7, (1100, 1200, 1300, 1400, 0), 16))
    p32 = protocol.decode_servo_packet(servo_packet(8, (1500,) * 32, magic=29569))
    assert len(p32.pwm_us) == 32 and p32.frame_count == 8
    for bad, why in ((servo_packet(1)[:39], "39 bytes"), (b"\x00" * 40, "magic 0"),
                     (servo_packet(1, magic=29569)[:40], "magic 29569 has 40 bytes"), (b"", "0 bytes")):
        with pytest.raises(protocol.ProtocolError, match=why):
            protocol.decode_servo_packet(bad)


def test_reply_reads_as_ardupilot_reads_it():
    rep = protocol.encode_state(1.25, [0.1, -0.2, 3e-7], [0.0, 0.5, -9.80665], [1, 2, -3], [0.5, 0, -1e-12],
                                [1.0, 0.0, 0.0, 0.0])
    d = parse(rep)
    assert d["timestamp"] == 1.25 and d["imu"]["accel_body"] == [0.0, 0.5, -9.80665]
    text = rep.decode()
    assert ": " not in text and " " not in text.strip()
    # ArduPilot: strstr for the key, skip `"key":`, then sscanf("[%f, %f, %f]")
    for key, n in (("gyro", 3), ("accel_body", 3), ("position", 3), ("velocity", 3), ("quaternion", 4)):
        p = text.index(f'"{key}"') + len(key) + 3
        m = re.match(r"\[([^\]]*)\]", text[p:])
        assert m and len([float(v) for v in m.group(1).split(",")]) == n
    assert float(text[text.index('"timestamp"') + 12:].split(",")[0]) == 1.25
    with pytest.raises(ValueError, match="non-finite"):
        protocol.encode_state(0.0, [math.nan, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0, 0])


# ------------------------------------------------------------------ frames
def test_frames_step_the_physics_one_step_each(phys):
    dt = 1.0 / phys.physics_hz
    d0 = parse(phys.handle_datagram(servo_packet(0), SENDER))
    assert d0["timestamp"] == pytest.approx(dt, abs=1e-12)
    # resting on the gear, motors stopped: the accelerometer reads -g, level, at the origin
    assert d0["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -GRAVITY_M_S2], abs=2e-3)
    assert d0["quaternion"] == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-9)
    assert d0["position"][:2] == pytest.approx([0.0, 0.0], abs=1e-9) and -0.11 < d0["position"][2] < -0.09
    for k in range(1, 50):
        d = parse(phys.handle_datagram(servo_packet(k), SENDER))
        assert d["timestamp"] == pytest.approx((k + 1) * dt, abs=1e-9)
    assert phys.stats["frames"] == 50 and phys.stats["resends"] == 0


def test_a_resend_repeats_the_state_without_stepping(phys):
    first = phys.handle_datagram(servo_packet(10, (1800,) * 4), SENDER)
    again = phys.handle_datagram(servo_packet(10, (1800,) * 4), SENDER)
    assert again == first and phys.stats["resends"] == 1 and phys.stats["frames"] == 1
    nxt = parse(phys.handle_datagram(servo_packet(11, (1800,) * 4), SENDER))
    assert nxt["timestamp"] == pytest.approx(2.0 / phys.physics_hz)


def test_skipped_frames_are_counted_and_a_restarted_sitl_restarts_the_physics(phys):
    for k in range(100):
        phys.handle_datagram(servo_packet(k, (pwm_for(0.9),) * 4), SENDER)
    phys.handle_datagram(servo_packet(105, (pwm_for(0.9),) * 4), SENDER)
    assert phys.stats["frames_skipped"] == 5 and phys.t_s == pytest.approx(0.101)
    z_flying = phys.truth.x_ned_m[2]
    d = parse(phys.handle_datagram(servo_packet(0), SENDER))          # a new SITL counts from 0
    assert phys.stats["resets"] == 1
    assert d["timestamp"] == pytest.approx(1.0 / phys.physics_hz)
    assert d["position"][2] > z_flying and d["velocity"] == pytest.approx([0, 0, 0], abs=1e-6)


def test_malformed_datagrams_are_counted_and_dropped(phys):
    assert phys.handle_datagram(b"hello", SENDER) is None
    assert phys.handle_datagram(servo_packet(1)[:-2], SENDER) is None
    assert phys.stats["rx_malformed"] == 2 and phys.stats["frames"] == 0 and phys.t_s == 0.0


def _fly(phys, pwm, seconds, count0=0):
    n = int(round(seconds * phys.physics_hz))
    for k in range(n):
        phys.handle_datagram(servo_packet(count0 + k, pwm), SENDER)
    return count0 + n


def test_thrust_follows_the_esc_map(phys):
    z0 = phys.truth.x_ned_m[2]
    c = _fly(phys, (pwm_for(U_HOVER - 0.02),) * 4, 1.0)            # below hover: stays on the gear
    assert abs(phys.truth.x_ned_m[2] - z0) < 2e-3
    _fly(phys, (pwm_for(U_HOVER + 0.08),) * 4, 1.0, c)             # above hover: climbs
    assert phys.truth.x_ned_m[2] < z0 - 0.1 and phys.truth.v_ned_m_s[2] < -0.2


def test_servo_outputs_drive_arducopter_motor_positions(phys):
    # more thrust on motors 1 and 4 (front right, rear right): the right side lifts, roll < 0
    hi, lo = pwm_for(U_HOVER + 0.1), pwm_for(U_HOVER - 0.1)
    _fly(phys, (hi, lo, lo, hi), 0.15)
    assert phys.truth.Omega_frd_rad_s[0] < -0.5
    assert abs(phys.truth.Omega_frd_rad_s[1]) < 0.2 * abs(phys.truth.Omega_frd_rad_s[0])


def test_frame_rate_mismatch_is_counted(phys):
    for k in range(5):
        phys.handle_datagram(servo_packet(k, rate=1200), SENDER)
    phys.handle_datagram(servo_packet(5, rate=1001), SENDER)
    assert phys.stats["frame_rate_mismatch"] == 5


# ------------------------------------------------------------------ over UDP, the command line
def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _start(tmp_path, *args):
    out = open(tmp_path / "bridge.log", "wb")  # noqa: SIM115  returned with the process; the test closes it
    proc = subprocess.Popen([sys.executable, "-c", BRIDGE, "--ardupilot", *args], stdout=out,
                            stderr=subprocess.STDOUT)
    return proc, out


def _wait_banner(tmp_path, proc, timeout_s=30.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if "ArduPilot JSON physics on" in (tmp_path / "bridge.log").read_text():
            return
        assert proc.poll() is None, (tmp_path / "bridge.log").read_text()
        time.sleep(0.05)
    raise AssertionError("no banner")


def test_udp_lockstep_and_truth_log(tmp_path):
    port = _free_udp_port()
    tlog = tmp_path / "truth.tlog"
    proc, out = _start(tmp_path, "--scenario", "hover_nominal", "--ardupilot-port", str(port),
                       "--truth-log", str(tlog), "--truth-log-rate", "50")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    try:
        _wait_banner(tmp_path, proc)
        stamps = []
        for k in range(500):
            count = k if k != 300 else 299                   # frame 299 sent twice (a re-send)
            if k == 100:
                client.sendto(b"junk", ("127.0.0.1", port))  # handled (dropped) before frame 100
            client.sendto(servo_packet(count, (pwm_for(0.9),) * 4), ("127.0.0.1", port))
            r, _, _ = select.select([client], [], [], 10.0)
            assert r, f"no reply to frame {k}"
            data, addr = client.recvfrom(4096)
            assert addr == ("127.0.0.1", port)
            stamps.append(parse(data)["timestamp"])
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        client.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        out.close()
    assert stamps[299] == stamps[300] and stamps[301] == pytest.approx(stamps[299] + 0.001)
    assert np.allclose(np.diff(stamps[:300]), 0.001)
    text = (tmp_path / "bridge.log").read_text()
    stats = json.loads(text.split("sim-bridge stats: ")[1])
    assert (stats["frames"], stats["resends"], stats["tx_replies"], stats["rx_malformed"]) == (499, 1, 500, 1)
    tab = read_tlog(tlog).table("DEBUG_FLOAT_ARRAY.TRUTH")
    t = np.asarray(tab["t_s"])
    assert t[0] == 0.0 and np.allclose(np.diff(t), 0.02) and t[-1] == pytest.approx(0.48)
    assert np.allclose(tab["t_log_s"], t, atol=1e-6)                      # tlog stamps = simulation time
    assert tab["mass_kg"][0] == pytest.approx(1.5)
    assert tab["x_ned_m"][-1][2] < tab["x_ned_m"][0][2]                   # it climbed at u = 0.9


def test_port_in_use_is_a_one_line_error(tmp_path):
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    try:
        r = subprocess.run([sys.executable, "-c", BRIDGE, "--ardupilot", "--ardupilot-port", str(port)],
                           capture_output=True, text=True, timeout=60)
    finally:
        holder.close()
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if not ln.startswith("sim-bridge stats:")]
    assert err == [f"sim-bridge: cannot bind the ArduPilot JSON port 127.0.0.1:{port}: Address already in use"]


def test_silent_ardupilot_ends_with_exit_3(tmp_path):
    port = _free_udp_port()
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", BRIDGE, "--ardupilot", "--ardupilot-port", str(port),
                        "--ardupilot-timeout", "0.5", "--quiet"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3 and time.monotonic() - t0 < 30
    err = [ln for ln in r.stderr.splitlines() if not ln.startswith("sim-bridge stats:")]
    assert len(err) == 1 and "no servo packet from ArduPilot" in err[0] and str(port) in err[0]


@pytest.mark.parametrize("args, message", [
    (["--ardupilot", "--lockstep", "--speed", "2"], "--lockstep and --speed do not apply with --ardupilot"),
    (["--truth-log", "x.tlog"], "--truth-log needs --px4 or --ardupilot"),
    (["--ardupilot", "--vehicle", "lee2010"], "'lee2010'"),
    (["--ardupilot", "--scenario", "no_such_scenario"], "no_such_scenario"),
])
def test_bad_options_are_one_line_errors(args, message, tmp_path):
    r = subprocess.run([sys.executable, "-c", BRIDGE, *args], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if not ln.startswith("sim-bridge stats:")]
    assert len(err) == 1 and message in err[0], r.stderr
    assert "Traceback" not in r.stderr


def _replies(scenario: str, n: int) -> list[bytes | None | VehicleTruth]:   # the n replies, then the truth
    p = ArduPilotPhysics(PhysicsOptions(scenario=scenario, port=0, silence_timeout_s=None))
    p.open()
    try:
        out: list[bytes | None | VehicleTruth] = [
            p.handle_datagram(servo_packet(k, (pwm_for(0.8),) * 4), SENDER) for k in range(n)]
        out.append(p.truth)
        return out
    finally:
        p.close()


def test_scenarios_are_deterministic_and_their_disturbances_act():
    a = _replies("figure8_wind", 400)
    b = _replies("figure8_wind", 400)
    assert a[:-1] == b[:-1]                                # same seed, same frames: identical replies
    wind = a[-1].wind_ned_m_s                              # 8.5 m/s towards east plus Dryden turbulence
    assert 6.0 < wind[1] < 11.0 and abs(wind[0]) < 3.0
    calm = _replies("hover_nominal", 400)[-1]
    assert np.allclose(calm.wind_ned_m_s, 0.0)
