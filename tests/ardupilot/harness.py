"""ArduCopter SITL + ``sim-bridge --ardupilot`` as subprocesses, for the tests in this folder.

The build comes from ``$SANM_ARDUPILOT_SITL`` (a binary, a tarball or a folder of them);
:func:`require_build` skips the test with the reason when it is unset or holds no build.
:class:`SitlPair` reserves a SITL instance with free ports, starts the physics on its
JSON port, then SITL, bounds every wait, and stops both (SIGTERM/SIGINT, then SIGKILL)
in :meth:`SitlPair.close`, also when the test fails.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import BinaryIO

import pytest

from sanm_companion.app.sitl import stop_process
from sim_bridge.ardupilot.frame import arducopter_parameters
from sim_bridge.ardupilot.launcher import ArduPilotError, ArduPilotSitl, find_ardupilot_builds

ENV = "SANM_ARDUPILOT_SITL"
BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"
# SITL may run this many times faster than real time; in lockstep the physics sets the pace
SPEEDUP = 100.0


def require_build():
    """The newest build named by ``$SANM_ARDUPILOT_SITL``, or ``pytest.skip`` with the reason."""
    value = os.environ.get(ENV, "").strip()
    if not value:
        pytest.skip(f"{ENV} is not set (a folder, binary or tarball of ArduCopter SITL; .ci/run sets it "
                    "to ../shared/ardupilot when that folder exists)")
    try:
        builds = find_ardupilot_builds(value)
    except ArduPilotError as exc:
        pytest.skip(f"{ENV}={value}: {exc}")
    return builds[0]


class SitlPair:
    """One ArduCopter SITL and one physics process.

    Args:
        tmp: folder for the run directory, truth log and process output.
        build: the ArduCopter build.
        scenario: scenario for the physics (its nominal vehicle sets MOT_THST_HOVER).
        physics: False to start SITL with no physics at all.
    """

    def __init__(self, tmp: Path, build, scenario: str = "hover_nominal", physics: bool = True,
                 bridge_args=()):
        from sim_bridge.scenario import load_scenario

        self.tmp = Path(tmp)
        self.scenario = load_scenario(scenario)
        self.truth_log = self.tmp / "truth.tlog"
        self.bridge_out = self.tmp / "sim-bridge.log"
        self.physics = physics
        self.bridge_args = list(bridge_args)
        sc = self.scenario
        self.sitl = ArduPilotSitl(build, self.tmp / "ap", params=arducopter_parameters(sc.nominal, sc.physics_rate_hz),
                                  home_yaw_deg=math.degrees(sc.initial_yaw_rad), speedup=SPEEDUP)
        self.bridge: subprocess.Popen | None = None
        self._fh: BinaryIO | None = None     # the physics' output file while it runs

    def bridge_cmd(self) -> list[str]:
        return [sys.executable, "-c", BRIDGE, "--ardupilot", "--scenario", str(self.scenario.path),
                "--ardupilot-port", str(self.sitl.json_port), "--truth-log", str(self.truth_log),
                "--ardupilot-timeout", "60", *self.bridge_args]

    def start(self) -> SitlPair:
        self.sitl.reserve()
        if self.physics:
            self._fh = open(self.bridge_out, "wb")  # noqa: SIM115  the physics' output while it runs; closed in close()
            self.bridge = subprocess.Popen(self.bridge_cmd(), stdout=self._fh, stderr=subprocess.STDOUT,
                                           start_new_session=True)
            self._wait_bound()
        self.sitl.start()
        return self

    def _wait_bound(self, timeout_s: float = 30.0) -> None:
        """Until the physics prints its banner (it has bound the port) or exits."""
        bridge = self.bridge
        assert bridge is not None  # start() made it just before
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if "ArduPilot JSON physics on" in self.bridge_output():
                return
            if bridge.poll() is not None:
                raise AssertionError(f"sim-bridge --ardupilot exited {bridge.returncode}: {self.bridge_output()}")
            time.sleep(0.05)
        raise AssertionError("sim-bridge --ardupilot did not start: " + self.bridge_output())

    def bridge_output(self) -> str:
        try:
            return self.bridge_out.read_text(errors="replace")
        except OSError:
            return ""

    def stop_bridge(self) -> int:
        """SIGINT the physics (it exits 0 and prints its counters); its exit code."""
        assert self.bridge is not None  # start() made it (physics=True)
        return stop_process(self.bridge, signal.SIGINT, 10.0)

    def close(self) -> None:
        try:
            self.sitl.stop()
        finally:
            if self.bridge is not None and self.bridge.poll() is None:
                stop_process(self.bridge, signal.SIGTERM, 5.0)
            if self._fh is not None:
                self._fh.close()

    def __enter__(self) -> SitlPair:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Gcs:
    """A pymavlink client on SITL's SERIAL0 (the companion's port), every wait bounded."""

    def __init__(self, url: str, timeout_s: float = 30.0):
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190, autoreconnect=False)
        hb = self.m.wait_heartbeat(timeout=timeout_s)
        if hb is None:
            raise AssertionError(f"no HEARTBEAT on {url} within {timeout_s} s")
        self.texts: list[str] = []
        self.armed = bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.custom_mode = int(hb.custom_mode)

    def set_interval(self, msg_id: int, interval_us: int) -> None:
        self.m.mav.command_long_send(1, 1, self.mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                     msg_id, interval_us, 0, 0, 0, 0, 0)

    def pump(self, until, timeout_s: float, on_msg=None):
        """Read messages until ``until(msg)`` is true (returns it); AssertionError after ``timeout_s``."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            msg = self.m.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "STATUSTEXT":
                self.texts.append(msg.text)
            elif t == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
                self.armed = bool(msg.base_mode & self.mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = int(msg.custom_mode)
            if on_msg is not None:
                on_msg(msg)
            if until(msg):
                return msg
        raise AssertionError(f"timed out after {timeout_s} s; ArduPilot said: {self.texts[-10:]}")

    def command(self, cmd: int, *params: float, timeout_s: float = 20.0, on_msg=None) -> int:
        """COMMAND_LONG to 1/1; the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.pump(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout_s, on_msg)
        return int(ack.result)

    def close(self) -> None:
        self.m.close()
