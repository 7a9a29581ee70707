"""Loopback harness: the fly daemon and sim-bridge as subprocesses on free ports, always killed.

Every wait has a timeout; :meth:`Loopback.close` SIGCONTs (if paused) and SIGKILLs
whatever is still running, so a failing test never leaves a process behind.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from sanm_companion.app.sitl import free_udp_port
from sanm_companion.config.paths import resolve_config

FLY = "import sys; from sanm_companion.cli import main; sys.exit(main())"
BRIDGE = "import sys; from sim_bridge.cli import main; sys.exit(main())"


class Loopback:
    """One daemon + one bridge.

    Args:
        tmp: folder for the tlog, summary and bridge output.
        scenario: scenario name or path (both processes get it).
        fly_args, bridge_args: extra arguments.
        lockstep: bridge in lockstep (default) or real time.
        signing_key: key file: both sign, the bridge requires signing.
        bridge_quiet: False to keep the bridge's start banner (``bridge_local_ports``).
    """

    def __init__(self, tmp: Path, scenario: str = "figure8_wind", fly_args=(), bridge_args=(),
                 lockstep: bool = True, signing_key=None, bridge_quiet: bool = True):
        self.tmp = Path(tmp)
        self.scenario = str(resolve_config(scenario, "scenarios"))
        self.fly_args = list(fly_args)
        self.bridge_args = list(bridge_args)
        self.lockstep = lockstep
        self.signing_key = signing_key
        self.bridge_quiet = bridge_quiet
        self.api_port = free_udp_port()
        self.gcs_port = free_udp_port()
        self.tlog = self.tmp / "fly.tlog"
        self.summary_json = self.tmp / "summary.json"
        self.bridge_out = self.tmp / "bridge.log"
        self.daemon: subprocess.Popen[bytes] | None = None   # start(daemon=True) makes it
        self.bridge: subprocess.Popen[bytes] | None = None   # start(bridge=True) makes it
        self.lines: list[str] = []
        self._buf = b""
        self.stdout = ""

    # ------------------------------------------------------------------ processes
    def bridge_cmd(self):
        cmd = [sys.executable, "-c", BRIDGE, "--scenario", self.scenario, "--actuator-map", "motors",
               "--api-url", f"udpout:127.0.0.1:{self.api_port}",
               "--gcs-url", f"udpout:127.0.0.1:{self.gcs_port}"]
        if self.bridge_quiet:
            cmd.append("--quiet")
        if self.lockstep:
            cmd.append("--lockstep")
        if self.signing_key:
            cmd += ["--signing-key", str(self.signing_key), "--require-signing"]
        return cmd + self.bridge_args

    def fly_cmd(self):
        cmd = [sys.executable, "-c", FLY, "fly", "--connect", f"udpin:127.0.0.1:{self.api_port}",
               "--mission", self.scenario, "--output", "motors", "--log", str(self.tlog),
               "--summary-json", str(self.summary_json)]
        if self.signing_key:
            cmd += ["--signing-key", str(self.signing_key)]
        return cmd + self.fly_args

    def start(self, daemon: bool = True, bridge: bool = True) -> Loopback:
        if daemon:
            self.daemon = proc = subprocess.Popen(self.fly_cmd(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            assert proc.stderr is not None  # a pipe
            os.set_blocking(proc.stderr.fileno(), False)
            time.sleep(0.3)
        if bridge:
            self._bridge_fh = open(self.bridge_out, "wb")  # noqa: SIM115  the bridge's output; closed in close()
            self.bridge = subprocess.Popen(self.bridge_cmd(), stdout=self._bridge_fh, stderr=subprocess.STDOUT)
        return self

    def _read(self, timeout: float) -> None:
        daemon = self.daemon
        assert daemon is not None and daemon.stderr is not None  # start(daemon=True): stderr a pipe
        fd = daemon.stderr.fileno()
        r, _, _ = select.select([fd], [], [], timeout)
        if not r:
            return
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            return
        self._buf += chunk
        *done, self._buf = self._buf.split(b"\n")
        self.lines += [d.decode(errors="replace") for d in done]

    def wait_for(self, text: str, timeout: float) -> str:
        """Wait for a daemon status line containing ``text``; AssertionError after ``timeout``."""
        daemon = self.daemon
        assert daemon is not None  # start(daemon=True) made it
        t_end = time.monotonic() + timeout
        k = 0
        while time.monotonic() < t_end:
            for line in self.lines[k:]:
                if text in line:
                    return line
            k = len(self.lines)
            if daemon.poll() is not None:
                self._read(0.0)
                if not any(text in ln for ln in self.lines[k:]):
                    break
            self._read(0.05)
        raise AssertionError(f"daemon never said {text!r}; it said:\n" + "\n".join(self.lines[-40:]))

    def wait_daemon(self, timeout: float) -> int:
        """Wait for the daemon to exit (reading its output); returns its exit code."""
        daemon = self.daemon
        assert daemon is not None and daemon.stdout is not None  # start(daemon=True): stdout a pipe
        t_end = time.monotonic() + timeout
        while daemon.poll() is None and time.monotonic() < t_end:
            self._read(0.05)
        if daemon.poll() is None:
            raise AssertionError(f"daemon still running after {timeout} s:\n" + "\n".join(self.lines[-40:]))
        self._read(0.0)
        self._read(0.0)
        self.stdout = daemon.stdout.read().decode(errors="replace")
        return daemon.returncode

    def bridge_local_ports(self, timeout: float = 30.0) -> dict:
        """``{"api": (host, port), "gcs": ...}``: the bridge's own sockets, from its start banner."""
        assert not self.bridge_quiet, "Loopback(bridge_quiet=False) keeps the banner"
        t_end = time.monotonic() + timeout
        pat = re.compile(r"(api|gcs) \S+ \(local ([0-9.]+):(\d+)\)")
        while time.monotonic() < t_end:
            text = self.bridge_out.read_text(errors="replace") if self.bridge_out.exists() else ""
            found = {m.group(1): (m.group(2), int(m.group(3))) for m in pat.finditer(text)}
            if "api" in found:
                return found
            time.sleep(0.05)
        raise AssertionError("no sim-bridge start banner:\n" + (self.bridge_out.read_text(errors="replace")
                                                                if self.bridge_out.exists() else ""))

    def bridge_stats(self) -> dict:
        """The counters the bridge printed at exit (``sim-bridge stats: {json}``)."""
        for line in reversed(self.bridge_out.read_text(errors="replace").splitlines()):
            if line.startswith("sim-bridge stats: "):
                return json.loads(line[len("sim-bridge stats: "):])
        raise AssertionError("the bridge printed no stats")

    def stop_bridge(self, timeout: float = 10.0) -> int:
        """SIGINT the bridge and wait (SIGKILL after ``timeout``); its exit code."""
        from sanm_companion.app.sitl import stop_process

        bridge = self.bridge
        assert bridge is not None  # start(bridge=True) made it
        if bridge.poll() is None:
            bridge.send_signal(signal.SIGCONT)   # it may be paused (SIGSTOP) by a test
        return stop_process(bridge, signal.SIGINT, timeout)

    def close(self) -> None:
        for p in (self.daemon, self.bridge):
            if p is not None and p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)
                    p.kill()
                    p.wait(timeout=5)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    pass
        for p in (self.daemon,):
            if p is not None:
                for f in (p.stdout, p.stderr):
                    if f is not None:
                        f.close()
        fh = getattr(self, "_bridge_fh", None)
        if fh is not None:
            fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_tlog(path):
    """All messages of a tlog (pymavlink), with their tlog timestamps."""
    from pymavlink import mavutil

    r = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = r.recv_match()
        if m is None:
            break
        out.append(m)
    r.close()
    return out
