"""A private single-machine Ray cluster: ``ray start --head --block`` on 127.0.0.1.

Every server of the head (GCS, raylet, workers, agents) listens on 127.0.0.1 only
(:data:`LOOPBACK_ENV`); the driver that connects must run with the same variable set
before it imports ``ray`` (:class:`~sanm_companion.eval.backends.RayBackend` does so for
the cluster it starts itself).

Used by ``sanm-companion eval --backend ray`` without ``--address``, by the tests and by
``bench/eval_backends.py``. Every port is chosen free at run time, the session files go
to a fresh temporary folder, and the head runs in its own session (process group), so
stopping it never touches another user's Ray: :meth:`LocalRayHead.stop` signals that
process group and the processes it started (found through ``/proc`` by parent PID),
SIGTERM first, SIGKILL after a grace, then removes the folder. Never ``ray stop``, which
kills Ray processes by name.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO

__all__ = ["LocalRayHead", "RayHeadError", "descendants", "free_port", "LOOPBACK_ENV"]

LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""Ray replaces a node address of 127.0.0.1 with the machine's network address (and its
servers then listen there) unless multi-node clusters are switched off, which is what this
variable does (Ray reads it when ``ray`` is imported; the name says Windows and macOS, where
it is off by default). With it, the head, its raylet and its workers listen on 127.0.0.1
only, and a driver must have it too to find the node. No other node can join such a head."""

START_TIMEOUT_S = 120.0
STOP_GRACE_S = 10.0


class RayHeadError(RuntimeError):
    """The head did not start (the message carries the end of its log)."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (bound to port 0, then closed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _children_map() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as fh:
                stat = fh.read().decode("ascii", "replace")
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces and parentheses
        try:
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        except (ValueError, IndexError):
            continue
        out.setdefault(ppid, []).append(int(d))
    return out


def descendants(pid: int) -> list[int]:
    """PIDs of every living descendant of ``pid`` (Linux ``/proc``), parents before children."""
    kids = _children_map()
    out, todo = [], list(kids.get(pid, []))
    while todo:
        p = todo.pop(0)
        out.append(p)
        todo += kids.get(p, [])
    return out


def _stat(pid: int) -> list[str] | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
        return stat[stat.rindex(")") + 2:].split()
    except (OSError, ValueError):
        return None


def _identity(pid: int) -> tuple[int, str] | None:
    """``(pid, start time)`` of a living process: a PID reused later has another start time."""
    st = _stat(pid)
    return None if st is None or st[0] == "Z" else (pid, st[19])


def _alive(pid: int) -> bool:
    return _identity(pid) is not None


class LocalRayHead:
    """A Ray head node on 127.0.0.1 with free ports and its own temporary folder.

    Args:
        num_cpus: CPUs the node offers (one flight runs per CPU).
        temp_root: folder the session folder is made in (default: the system's, e.g. /tmp;
            Ray's socket paths must stay short, so keep it short).
        env: extra environment for the head.

    Use as a context manager, or call :meth:`start` and :meth:`stop` (``stop`` is safe to
    call more than once and after a failed start).
    """

    def __init__(self, num_cpus: int = 2, temp_root: str | None = None, env: dict | None = None):
        self.num_cpus = int(num_cpus)
        self.temp_root = temp_root
        self.env = dict(env or {})
        self.proc: subprocess.Popen | None = None
        self.temp_dir: str | None = None
        self.address: str | None = None
        self._log: IO[bytes] | None = None

    def __enter__(self) -> LocalRayHead:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def command(self, port: int) -> list[str]:
        """The ``ray start`` command line (all ports free at run time, bound to 127.0.0.1)."""
        ports = {opt: free_port() for opt in ("--node-manager-port", "--object-manager-port",
                                              "--dashboard-agent-listen-port", "--dashboard-agent-grpc-port",
                                              "--runtime-env-agent-port", "--metrics-export-port")}
        cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block",
               "--node-ip-address", "127.0.0.1", "--port", str(port), "--temp-dir", str(self.temp_dir),
               "--num-cpus", str(self.num_cpus), "--num-gpus", "0", "--include-dashboard", "false",
               "--disable-usage-stats", "--min-worker-port", "0", "--max-worker-port", "0"]
        for opt, p in ports.items():
            cmd += [opt, str(p)]
        return cmd

    def start(self) -> str:
        """Start the head and wait until it serves. Returns its address ``127.0.0.1:PORT``.

        Raises:
            RayHeadError: if it exits or does not come up within ``START_TIMEOUT_S``.
        """
        self.temp_dir = tempfile.mkdtemp(prefix="sanm-ray-", dir=self.temp_root)
        port = free_port()
        env = {**os.environ, **LOOPBACK_ENV, "RAY_USAGE_STATS_ENABLED": "0",
               "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0", **self.env}
        log_path = Path(self.temp_dir) / "head.log"
        self._log = open(log_path, "wb")  # noqa: SIM115  the head's output for its lifetime; closed in stop()
        try:
            self.proc = subprocess.Popen(self.command(port), stdin=subprocess.DEVNULL, stdout=self._log,
                                         stderr=subprocess.STDOUT, env=env, start_new_session=True)
        except BaseException:
            self.stop()
            raise
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            while True:
                text = log_path.read_text(errors="replace")
                if "Ray runtime started" in text:
                    break
                if self.proc.poll() is not None:
                    raise RayHeadError(f"ray start exited with code {self.proc.returncode}: "
                                       + " | ".join(text.strip().splitlines()[-5:]))
                if time.monotonic() > deadline:
                    raise RayHeadError(f"ray start did not come up within {START_TIMEOUT_S:g} s: "
                                       + " | ".join(text.strip().splitlines()[-5:]))
                time.sleep(0.2)
        except BaseException:
            self.stop()
            raise
        self.address = f"127.0.0.1:{port}"
        return self.address

    def processes(self) -> list[int]:
        """PIDs of the head and every process it started that is alive now."""
        if self.proc is None:
            return []
        return ([self.proc.pid] if _alive(self.proc.pid) else []) + descendants(self.proc.pid)

    def raylet_pid(self) -> int | None:
        """PID of the node's raylet (the parent of its worker processes)."""
        for pid in self.processes():
            try:
                with open(f"/proc/{pid}/comm") as fh:
                    if fh.read().strip() == "raylet":
                        return pid
            except OSError:
                continue
        return None

    def worker_pids(self, busy_with: str | None = None) -> list[int]:
        """PIDs of this node's Ray worker processes (children of its raylet whose title
        starts with ``ray::``); ``busy_with="execute"`` keeps those running that task."""
        rl = self.raylet_pid()
        if rl is None:
            return []
        out = []
        for pid in _children_map().get(rl, []):
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as fh:
                    title = fh.read().split(b"\0")[0].decode("utf-8", "replace")
            except OSError:
                continue
            if not title.startswith("ray::") or title in ("ray::DashboardAgent", "ray::RuntimeEnvAgent"):
                continue
            if busy_with is None or title.startswith(f"ray::{busy_with}"):
                out.append(pid)
        return out

    def stop(self) -> None:
        """Stop the head and everything it started (SIGTERM, then SIGKILL after a grace);
        remove the temporary folder."""
        if self.proc is not None:
            procs = {i for i in map(_identity, self.processes()) if i is not None}
            pgid = self.proc.pid            # start_new_session: the head leads its process group
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(pgid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
                # workers live in process groups of their own; signal only the very processes
                # seen (same PID and start time), never a PID reused since
                procs |= {i for i in map(_identity, descendants(self.proc.pid)) if i is not None}
                for pid, t0 in procs:
                    if _identity(pid) == (pid, t0):
                        try:
                            os.kill(pid, sig)
                        except (ProcessLookupError, PermissionError):
                            pass
                deadline = time.monotonic() + STOP_GRACE_S
                while time.monotonic() < deadline:
                    self.proc.poll()
                    if not any(_identity(pid) == (pid, t0) for pid, t0 in procs):
                        break
                    time.sleep(0.1)
                else:
                    continue
                break
            try:
                self.proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                pass
            self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.temp_dir is not None:
            shutil.rmtree(self.temp_dir, ignore_errors=True)
            self.temp_dir = None
