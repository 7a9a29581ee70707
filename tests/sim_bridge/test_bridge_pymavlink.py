"""sim-bridge against a real pymavlink client over loopback (arm, pre-stream, OFFBOARD, climb, failsafe, land, disarm).

heartbeat seen; ODOMETRY requested at 250 Hz and received at that rate; parameter
protocol; command refusals (pre-arm failure, OFFBOARD without setpoints, unsupported
command, another system); arm; pre-stream; OFFBOARD; thrust above hover climbs; the
stream stops -> the failsafe engages within COM_OF_LOSS_T + 0.5 s, the vehicle lands
and disarms. The helpers here are reused by the other test_bridge_* files.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("common")
mavlink = mavutil.mavlink

pytestmark = pytest.mark.integration

PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)


def client(source_system: int = 255, source_component: int = 190):
    """A pymavlink udpin connection on a free loopback port; returns (conn, port)."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=source_system,
                                      source_component=source_component)
    return conn, conn.port.getsockname()[1]


class BridgeProcess:
    """``python -m sim_bridge.cli`` with the given arguments; stop() returns the final stats."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "--quiet", "--actuator-map", "motors",
                                      *args],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.stderr = ""

    def stop(self, sig=signal.SIGINT, timeout_s: float = 15.0) -> dict:
        """Send ``sig``, wait (bounded) and parse the ``sim-bridge stats:`` line."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            _, self.stderr = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, self.stderr = self.proc.communicate(timeout=5)
            raise AssertionError("sim-bridge did not stop on " + signal.Signals(sig).name) from None
        for line in self.stderr.splitlines():
            if line.startswith("sim-bridge stats: "):
                return json.loads(line[len("sim-bridge stats: "):])
        raise AssertionError(f"no stats line; stderr:\n{self.stderr}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=5)


class Seen:
    """What the client has received so far."""

    def __init__(self) -> None:
        self.heartbeat = None
        self.heartbeat_wall: list = []       # (wall s, HEARTBEAT)
        self.texts: list[str] = []
        self.acks: list = []
        self.params: dict = {}
        self.odometry: list = []
        self.local = None
        self.counts: dict = {}
        self.other: dict = {}

    def take(self, m) -> None:
        t = m.get_type()
        self.counts[t] = self.counts.get(t, 0) + 1
        if m.get_srcSystem() != 1:
            return
        if t == "HEARTBEAT":
            self.heartbeat = m
            self.heartbeat_wall.append((time.monotonic(), m))
        elif t == "STATUSTEXT":
            self.texts.append(m.text)
        elif t == "COMMAND_ACK":
            self.acks.append(m)
        elif t == "PARAM_VALUE":
            self.params[m.param_id] = m
        elif t == "ODOMETRY":
            self.odometry.append((time.monotonic(), m))
        elif t == "LOCAL_POSITION_NED":
            self.local = m
        else:
            self.other[t] = m


def pump(conn, seen: Seen, duration_s: float, setpoint=None, rate_hz: float = 50.0,
         until=None, target_system: int = 1):
    """Receive for ``duration_s`` (wall), sending ``setpoint`` (8 floats) at ``rate_hz``.

    Returns early (True) when ``until(seen)`` becomes true; False on timeout.
    """
    t_end = time.monotonic() + duration_s
    next_sp = time.monotonic()
    while True:
        now = time.monotonic()
        if until is not None and until(seen):
            return True
        if now >= t_end:
            return False
        if setpoint is not None and now >= next_sp:
            conn.mav.set_actuator_control_target_send(0, 0, target_system, 1, list(setpoint))
            next_sp += 1.0 / rate_hz
        wait = max(0.0, min(t_end, next_sp if setpoint is not None else t_end) - now)
        m = conn.recv_match(blocking=True, timeout=min(wait, 0.02) + 1e-4)
        while m is not None:
            seen.take(m)
            m = conn.recv_match(blocking=False)


def command(conn, seen: Seen, cmd: int, *params, timeout_s: float = 3.0, setpoint=None, target_system=1):
    """COMMAND_LONG and wait (bounded) for its COMMAND_ACK; returns the result or None."""
    p = list(params) + [0.0] * (7 - len(params))
    n0 = len(seen.acks)
    conn.mav.command_long_send(target_system, 1, cmd, 0, *p)
    ok = pump(conn, seen, timeout_s, setpoint=setpoint,
              until=lambda s: any(a.command == cmd for a in s.acks[n0:]))
    if not ok:
        return None
    return next(a.result for a in seen.acks[n0:] if a.command == cmd)


def wait_heartbeat(conn, seen: Seen, timeout_s: float = 10.0) -> None:
    assert pump(conn, seen, timeout_s, until=lambda s: s.heartbeat is not None), "no HEARTBEAT from 1/1"


def test_pymavlink_flight_failsafe_land_disarm():
    conn, port = client()
    bridge = BridgeProcess("--api-url", f"udpout:127.0.0.1:{port}", "--gcs-url", "none")
    seen = Seen()
    try:
        wait_heartbeat(conn, seen)
        hb = seen.heartbeat
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
        assert hb.get_srcComponent() == 1 and hb.custom_mode == PX4_HOLD
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        # --- ODOMETRY at 250 Hz: stamps 4000 us apart in simulation time, ~250/s on the wall
        assert command(conn, seen, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 331, 4000) == mavlink.MAV_RESULT_ACCEPTED
        seen.odometry.clear()
        pump(conn, seen, 2.0)
        stamps = [m.time_usec for _, m in seen.odometry]
        diffs = {b - a for a, b in zip(stamps, stamps[1:], strict=False)}
        assert diffs == {4000}, f"ODOMETRY stamp spacing {sorted(diffs)[:5]}"
        wall = seen.odometry[-1][0] - seen.odometry[0][0]
        rate = (len(seen.odometry) - 1) / wall
        assert 200.0 < rate < 300.0, f"ODOMETRY received at {rate:.0f} Hz"
        o = seen.odometry[-1][1]
        assert (o.frame_id, o.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
        assert abs(o.q[0] - 1.0) < 1e-3 and -0.2 < o.z < 0.0   # level, CG just above the ground

        # --- parameters: list, set float, set int byte-wise, refusals keep the value
        conn.mav.param_request_list_send(1, 1)
        assert pump(conn, seen, 3.0, until=lambda s: len(s.params) >= 6)
        assert seen.params["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
        conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_set_send(1, 1, b"MPC_LAND_SPEED", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_set_send(1, 1, b"COM_DISARM_LAND", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        two = struct.unpack("<f", struct.pack("<i", 2))[0]
        conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", two, mavlink.MAV_PARAM_TYPE_INT32)   # unsupported
        conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        assert pump(conn, seen, 3.0, until=lambda s: s.params["COM_DISARM_LAND"].param_value == 1.0
                    and any("NO_SUCH_PARAM" in t for t in s.texts))
        assert seen.params["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)
        obl = seen.params["COM_OBL_RC_ACT"]
        assert obl.param_type == mavlink.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", obl.param_value))[0] == 4
        assert any("COM_OBL_RC_ACT" in t for t in seen.texts)
        conn.mav.param_request_read_send(1, 1, b"MPC_LAND_SPEED", -1)
        seen.params.pop("MPC_LAND_SPEED")
        assert pump(conn, seen, 3.0, until=lambda s: "MPC_LAND_SPEED" in s.params)
        assert seen.params["MPC_LAND_SPEED"].param_value == pytest.approx(1.0)

        # --- refusals
        assert command(conn, seen, mavlink.MAV_CMD_NAV_TAKEOFF) == mavlink.MAV_RESULT_UNSUPPORTED
        assert command(conn, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert any("OFFBOARD denied" in t for t in seen.texts)
        assert command(conn, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6) == mavlink.MAV_RESULT_ACCEPTED
        assert command(conn, seen, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_DENIED
        assert any("Arming denied: not possible in LAND" in t for t in seen.texts)
        assert command(conn, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3) == mavlink.MAV_RESULT_ACCEPTED
        # an ARM for system 7 is not for us: no ACK, still disarmed
        assert command(conn, seen, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=0.5, target_system=7) is None
        assert command(conn, seen, mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink.MAV_RESULT_ACCEPTED
        assert pump(conn, seen, 2.0, until=lambda s: "AUTOPILOT_VERSION" in s.other)
        conn.mav.timesync_send(0, 123456789)
        assert pump(conn, seen, 2.0, until=lambda s: "TIMESYNC" in s.other)
        assert seen.other["TIMESYNC"].ts1 == 123456789 and seen.other["TIMESYNC"].tc1 > 0

        # --- arm, pre-stream, OFFBOARD
        assert command(conn, seen, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        idle = [0.0] * 8
        pump(conn, seen, 1.2, setpoint=idle)
        assert command(conn, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0, setpoint=idle) == mavlink.MAV_RESULT_ACCEPTED
        assert pump(conn, seen, 2.0, setpoint=idle, until=lambda s: s.heartbeat.custom_mode == PX4_OFFBOARD)
        assert seen.heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        # --- thrust above hover: climb
        z0 = seen.local.z
        up = [0.78] * 4 + [0.0] * 4          # hover is 0.72 for iris
        pump(conn, seen, 1.0, setpoint=up)
        hover = [0.7214] * 4 + [0.0] * 4
        pump(conn, seen, 0.2, setpoint=hover)
        assert seen.local.z < z0 - 0.4 and seen.local.vz < -0.5, (z0, seen.local.z, seen.local.vz)

        # --- stop the stream: failsafe within COM_OF_LOSS_T + 0.5 s, then land and disarm
        t_stop = time.monotonic()
        assert pump(conn, seen, 0.5 + 0.5, until=lambda s: s.heartbeat.custom_mode == PX4_LAND), \
            "no failsafe LAND within COM_OF_LOSS_T + 0.5 s"
        t_fs = next(t for t, h in seen.heartbeat_wall if t >= t_stop and h.custom_mode == PX4_LAND)
        assert t_fs - t_stop <= 1.0
        assert any("Failsafe" in t for t in seen.texts)
        assert pump(conn, seen, 20.0, until=lambda s: not s.heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), \
            "did not land and disarm"
        att = seen.other["ATTITUDE"]
        assert abs(att.roll) < 0.2 and abs(att.pitch) < 0.2, (att.roll, att.pitch)
        assert -0.2 < seen.local.z < 0.0 and abs(seen.local.vz) < 0.2, (seen.local.z, seen.local.vz)
        assert any("Disarmed by landing" in t for t in seen.texts)
        stats = bridge.stop()
        assert stats["rx_other_system"] >= 1
        assert stats["failsafes"] == 1 and stats["armed"] is False
        assert stats["setpoints_valid"] > 50 and stats["commands_unsupported"] == 1
    finally:
        bridge.kill()
        conn.close()


def test_sigterm_stops_cleanly_and_help_works():
    out = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "--help"], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 0 and "--lockstep" in out.stdout and "14540" in out.stdout
    conn, port = client()
    bridge = BridgeProcess("--api-url", f"udpout:127.0.0.1:{port}", "--gcs-url", "none")
    try:
        seen = Seen()
        wait_heartbeat(conn, seen)
        assert pump(conn, seen, 5.0, until=lambda s: len(s.odometry) >= 10)
        stats = bridge.stop(signal.SIGTERM)
        assert bridge.proc.returncode == 0 and stats["ticks"] > 0
    finally:
        bridge.kill()
        conn.close()


def test_bad_options_are_refused_with_a_message():
    for args, needle in ((["--api-url", "mcast:1.2.3.4:5"], "udpin:HOST:PORT"),
                         (["--api-url", "serial:/dev/nonexistent-tty:57600"], "/dev/nonexistent-tty"),
                         (["--allow-control", "1/x"], "--allow-control"),
                         (["--require-signing"], "--signing-key"),
                         (["--scenario", "/nonexistent/x.toml"], "x.toml"),
                         (["--param", "COM_OF_LOSS_T=-3"], "COM_OF_LOSS_T"),
                         (["--param", "NOPE=1"], "NOPE")):
        out = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "--gcs-url", "none", *args],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, (args, out.stderr)
        assert needle in out.stderr, (args, out.stderr)
