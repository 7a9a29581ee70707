"""sim-bridge --px4 against a stand-in for PX4's simulator link (no PX4 needed).

The stand-in (tests/sim_bridge/px4_fake.py) parses with pymavlink's own parser and
answers like PX4's simulator_mavlink; the physics are checked against JSBSimQuad driven
directly with the same commands (a second path to the same numbers).
"""

from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from sim_bridge.px4.actuators import RotorSpeedMap, hover_output
from sim_bridge.px4.simulator import EXIT_LINK_LOST, EXIT_NOT_PX4, Px4LinkError, Px4SimOptions, Px4Simulator
from tests.sim_bridge.px4_fake import FakePx4

BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"
pytestmark = pytest.mark.integration


class Running:
    """A Px4Simulator running in a thread; the exception it ended with is kept."""

    def __init__(self, **kw) -> None:
        kw.setdefault("port", 0)
        kw.setdefault("speed", math.inf)
        kw.setdefault("sensor_overrides", [("noise", False)])
        kw.setdefault("connect_timeout_s", 20.0)
        kw.setdefault("log", lambda s: None)
        self.sim = Px4Simulator(Px4SimOptions(**kw))
        self.sim.open()
        self.stop = False
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            self.sim.run(lambda: self.stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def join(self, timeout_s: float = 20.0) -> None:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "simulator did not stop"

    def close(self) -> None:
        self.stop = True
        self.join()
        self.sim.close()


@pytest.fixture
def running():
    made = []

    def make(**kw):
        r = Running(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.stop = True
        r.thread.join(20.0)
        r.sim.close()


def _hover_u():
    from sanm_companion.config.vehicle_file import load_vehicle

    v = load_vehicle("iris")
    return hover_output(v.mass_kg, v.c_T_N_per_radps2, len(v.rotors), 9.80665)


def test_lockstep_one_step_per_actuator_message_and_same_physics_as_jsbsim(running, tmp_path):
    r = running(scenario="hover_nominal", truth_log=str(tmp_path / "t.tlog"))
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        first = px4.next_sensor()
        cmds = [[_hover_u() + 0.08] * 4] * 150 + [[0.0] * 4] * 50
        times = [first.time_usec]
        for u in cmds:
            px4.actuators(u, armed=True)
        # whatever boot-phase sensors were in flight, then exactly one per actuator message
        t_end = None
        while t_end is None or times[-1] < t_end:
            s = px4.next_sensor()
            times.append(s.time_usec)
            if r.sim.t_first_actuator_sim is not None:
                t_end = int(round((r.sim.t_first_actuator_sim + len(cmds) * 0.004) * 1e6))
        assert np.all(np.diff(times) == 4000), "HIL_SENSOR time_usec must advance one IMU period per message"
        time.sleep(0.3)
        assert not [m for m in px4.read(0.2) if m.get_type() == "HIL_SENSOR"], "stepped without an actuator message"
    finally:
        px4.close()
        r.close()
    st = r.sim.stats
    boot = int(round(r.sim.t_first_actuator_sim / 0.004))
    assert st["steps"] == boot + len(cmds)
    assert st["actuator_msgs"] == len(cmds)
    assert r.sim.px4_sysid == 7 and r.sim.px4_lockstep_flag is True

    # the same commands straight into JSBSimQuad: the same trajectory
    from sim_bridge.sim_setup import load_sim_setup

    setup = load_sim_setup("hover_nominal")
    quad = setup.make_vehicle()
    quad.start()
    rmap = RotorSpeedMap()
    for _ in range(boot):
        quad.step([0.0] * 4, 4)
    for u in cmds:   # the wire carries float32
        quad.step(rmap.normalized([float(np.float32(x)) for x in u], True, 1100.0)[0], 4)
    direct = quad.truth()
    quad.close()
    assert np.array_equal(direct.x_ned_m, r.sim.truth.x_ned_m)
    assert direct.x_ned_m[2] < -0.15, "0.08 above the hover output for 0.6 s must lift the vehicle"

    from tests.px4.harness import truth_table

    t, x, v, w = truth_table(tmp_path / "t.tlog")
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert abs(t[-1] - r.sim.t_s) <= 0.02
    assert np.allclose(x[-1], r.sim.truth.x_ned_m, atol=0.05)


def test_sensor_stream_content_and_rates(running):
    r = running(vehicle="iris")
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello(state_interval_us=5000)
        px4.next_sensor()
        sensors = []
        for _ in range(500):                      # 2 s of simulation
            px4.actuators([0.0] * 4, armed=False)
            sensors.append(px4.next_sensor())
    finally:
        px4.close()
        r.close()
    flags = np.array([s.fields_updated for s in sensors])
    assert np.all(flags & 0x3F == 0x3F)           # accel + gyro every message
    n_mag = int(np.sum(flags & 0x1C0 == 0x1C0))
    n_baro = int(np.sum(flags & 0x1A00 == 0x1A00))
    assert abs(n_mag - 200) <= 1 and abs(n_baro - 100) <= 1
    assert np.all(flags & 0x400 == 0)             # no differential pressure
    gps = [m for m in px4.others if m.get_type() == "HIL_GPS"]
    state = [m for m in px4.others if m.get_type() == "HIL_STATE_QUATERNION"]
    assert abs(len(gps) - 20) <= 1 and abs(len(state) - 400) <= 2
    g = gps[-1]
    assert g.fix_type == 3 and g.lat == 473977420 and g.lon == 85455940
    # at rest on the gear: accel (0, 0, -g) within the dither, zero rates, baro at home + CG height
    s = sensors[-1]
    assert abs(s.zacc + 9.80665) < 0.01 and abs(s.xgyro) < 0.002
    baro = [x for x in sensors if x.fields_updated & 0x1A00 == 0x1A00][-1]
    assert abs(baro.pressure_alt - (488.0 + 0.098)) < 0.01
    assert baro.abs_pressure == pytest.approx(101325.0 * (1 - 0.0065 * 488.098 / 288.15) ** 5.25588 / 100, abs=2e-3)


def test_no_hil_state_quaternion_unless_asked(running):
    r = running(vehicle="iris")
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello(state_interval_us=None)
        px4.next_sensor()
        for _ in range(50):
            px4.actuators([0.0] * 4, armed=False)
            px4.next_sensor()
    finally:
        px4.close()
        r.close()
    assert not [m for m in px4.others if m.get_type() == "HIL_STATE_QUATERNION"]


def test_nonfinite_actuator_message_is_refused_and_the_clock_goes_on(running):
    r = running(vehicle="iris")
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        px4.next_sensor()
        px4.actuators([0.5] * 4)
        a = px4.next_sensor()
        px4.actuators([0.5, float("nan"), 0.5, 0.5])
        b = px4.next_sensor()
        # before PX4's first output the simulator steps on its own, so the sensors read so far
        # may predate the two messages: wait (bounded) until it has read both of them
        deadline = time.monotonic() + 20.0
        while r.sim.stats["actuator_msgs"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        u_after = list(r.sim.u_cmd)
    finally:
        px4.close()
        r.close()
    assert b.time_usec - a.time_usec == 4000
    assert r.sim.stats["actuator_refused_nonfinite"] == 1
    assert u_after == [(1000 * 0.5 + 100) / 1100] * 4


def test_realtime_never_waits_for_px4(running):
    r = running(vehicle="iris", realtime=True, speed=1.0)
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        got = [px4.next_sensor(timeout_s=10.0) for _ in range(40)]
    finally:
        px4.close()
        r.close()
    assert r.sim.stats["actuator_msgs"] == 0
    assert np.all(np.diff([s.time_usec for s in got]) == 4000)


def test_garbage_stream_is_refused_with_exit_4(running):
    r = running(vehicle="iris")
    s = socket.create_connection(("127.0.0.1", r.sim.port), timeout=5)
    rnd = random.Random(3)
    try:
        s.sendall(bytes(rnd.randrange(256) for _ in range(6000)))
        r.join()
    finally:
        s.close()
        r.close()
    assert isinstance(r.error, Px4LinkError) and r.error.exit_code == EXIT_NOT_PX4
    assert "no valid MAVLink" in str(r.error)


def test_disconnect_is_exit_3(running):
    r = running(vehicle="iris")
    px4 = FakePx4(r.sim.port)
    px4.hello()
    px4.next_sensor()
    for _ in range(5):
        px4.actuators([0.0] * 4, armed=False)
        px4.next_sensor()
    px4.finish()      # an orderly close: a plain one with unread data would be a reset
    r.join()
    r.close()
    assert isinstance(r.error, Px4LinkError) and r.error.exit_code == EXIT_LINK_LOST
    assert "PX4 closed the simulator connection" in str(r.error)


def test_silent_px4_is_exit_3(running):
    r = running(vehicle="iris", link_timeout_s=0.5)
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        px4.next_sensor()
        px4.actuators([0.0] * 4, armed=False)
        r.join()
    finally:
        px4.close()
        r.close()
    assert isinstance(r.error, Px4LinkError) and r.error.exit_code == EXIT_LINK_LOST
    assert "sent nothing for 0.5 s" in str(r.error)


def test_no_connection_and_no_boot_are_exit_3(running):
    r = running(vehicle="iris", connect_timeout_s=0.3)
    r.join()
    r.close()
    assert isinstance(r.error, Px4LinkError) and r.error.exit_code == EXIT_LINK_LOST
    assert "no PX4 connected" in str(r.error)
    r2 = running(vehicle="iris", boot_timeout_s=0.5)
    px4 = FakePx4(r2.sim.port)
    try:
        px4.hello()
        r2.join()
    finally:
        px4.close()
        r2.close()
    assert isinstance(r2.error, Px4LinkError) and r2.error.exit_code == EXIT_LINK_LOST
    assert "no HIL_ACTUATOR_CONTROLS within 0.5 s" in str(r2.error)


def test_duration_ends_the_run_cleanly(running):
    r = running(vehicle="iris", duration_s=0.2)
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        px4.next_sensor()
        for _ in range(60):
            px4.actuators([0.0] * 4, armed=False)
            if r.error is not None or not r.thread.is_alive():
                break
            try:
                px4.next_sensor(timeout_s=1.0)
            except AssertionError:
                break
        r.join()
    finally:
        px4.close()
        r.close()
    assert r.error is None
    assert r.sim.t_s == pytest.approx(0.2)


# ------------------------------------------------------------------ the command line
def _bridge(args, timeout=60, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", BRIDGE, *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def _error_lines(stderr: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [ln for ln in stderr.splitlines() if ln.startswith("sim-bridge:") and "stats:" not in ln
            and not ln.startswith("sim-bridge: PX4 simulator on") and "PX4 connected" not in ln]


def test_cli_port_in_use_is_exit_2():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        p = _bridge(["--px4", "--px4-port", str(port), "--quiet"])
    finally:
        s.close()
    assert p.returncode == 2
    lines = _error_lines(p.stderr)
    assert len(lines) == 1 and f"cannot listen on TCP 127.0.0.1:{port}" in lines[0], p.stderr


def test_cli_bad_sensor_value_names_the_key():
    p = _bridge(["--px4", "--px4-port", "0", "--sensor", "gps_noise_h_m=-1", "--quiet"])
    assert p.returncode == 2
    lines = _error_lines(p.stderr)
    assert len(lines) == 1 and "sensors.gps_noise_h_m" in lines[0] and "--sensor" in lines[0], p.stderr
    p = _bridge(["--px4", "--px4-port", "0", "--sensor", "gps_noise=1", "--quiet"])
    assert p.returncode == 2 and "sensors.gps_noise: unknown key" in p.stderr


def test_cli_garbage_peer_is_exit_4_and_disconnect_is_exit_3():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    for garbage, code, text in ((True, 4, "no valid MAVLink packet"),
                                (False, 3, "PX4 closed the simulator connection")):
        proc = subprocess.Popen([sys.executable, "-c", BRIDGE, "--px4", "--px4-port", str(port), "--quiet",
                                 "--px4-connect-timeout", "30"], stderr=subprocess.PIPE, text=True)
        try:
            px4 = FakePx4(port, connect_timeout_s=30.0)
            if garbage:
                px4.sock.sendall(bytes(random.Random(1).randrange(256) for _ in range(5000)))
            else:
                px4.hello()
                px4.next_sensor(timeout_s=10.0)
            px4.finish()
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        assert proc.returncode == code, err
        lines = _error_lines(err)
        assert len(lines) == 1 and text in lines[0], err
        assert "sim-bridge stats: {" in err


@pytest.mark.parametrize("what", ["missing", "empty_folder", "not_a_tarball"])
def test_cli_bad_px4_path_is_exit_2(tmp_path, what):
    path = {"missing": tmp_path / "nope", "empty_folder": tmp_path, "not_a_tarball": tmp_path / "x.tar.gz"}[what]
    if what == "not_a_tarball":
        path.write_text("not a tar archive")
    p = _bridge(["--px4", "--px4-sitl", str(path), "--quiet"])
    assert p.returncode == 2, p.stderr
    lines = _error_lines(p.stderr)
    assert len(lines) == 1 and str(path) in lines[0], p.stderr


def test_starts_on_the_ground_at_the_scenario_start_point(running, tmp_path):
    from sim_bridge.link.codec import GeoOrigin, ned_to_geodetic

    sc = tmp_path / "start.toml"
    sc.write_text('vehicle = "iris"\nduration_s = 5.0\n[trajectory]\ntype = "hover"\n'
                  'position_ned_m = [3.0, -2.0, -2.0]\nyaw_rad = 0.5\n')
    r = running(scenario=str(sc))
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        for _ in range(30):
            px4.actuators([0.0] * 4, armed=False)
            px4.next_sensor()
    finally:
        px4.close()
        r.close()
    tr = r.sim.truth
    assert tr.on_ground and np.allclose(tr.x_ned_m[:2], [3.0, -2.0], atol=1e-6)
    assert tr.x_ned_m[2] == pytest.approx(-0.098, abs=0.002)          # CG on the sagging gear
    yaw = math.atan2(tr.R[1, 0], tr.R[0, 0])
    assert yaw == pytest.approx(0.5, abs=1e-6)
    gps = [m for m in px4.others if m.get_type() == "HIL_GPS"][-1]
    lat, lon, _ = ned_to_geodetic(tr.x_ned_m, GeoOrigin())
    assert (gps.lat, gps.lon) == (round(lat * 1e7), round(lon * 1e7))


def test_cli_px4_options_need_px4_and_speed_max_needs_lockstep_px4():
    p = _bridge(["--truth-log", "x.tlog"])
    assert p.returncode == 2 and "--truth-log needs --px4" in p.stderr
    p = _bridge(["--speed", "max"])
    assert p.returncode == 2 and "--speed max is only for --px4" in p.stderr
    p = _bridge(["--px4", "--realtime", "--speed", "2", "--px4-port", "0"])
    assert p.returncode == 2 and "--speed must be 1" in p.stderr


def test_realtime_with_px4_answering_outlives_the_boot_timeout(running):
    """The boot timeout ends at PX4's first output in real time too (regression)."""
    r = running(vehicle="iris", realtime=True, speed=1.0, boot_timeout_s=0.3)
    px4 = FakePx4(r.sim.port)
    try:
        px4.hello()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            px4.next_sensor(timeout_s=5.0)
            px4.actuators([0.0] * 4, armed=False, lockstep=False)
        assert r.thread.is_alive() and r.error is None
    finally:
        px4.close()
        r.close()
    assert r.sim.stats["actuator_msgs"] > 0 and r.sim.px4_lockstep_flag is False
