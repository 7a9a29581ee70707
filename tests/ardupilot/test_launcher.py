"""The ArduCopter SITL launcher: finding builds, instances and ports, start/stop, failures.

The first group needs no ArduPilot (stand-in executables play the failing binary); the
last tests run real ArduCopter SITL from ``$SANM_ARDUPILOT_SITL`` and are skipped with the
reason when it is unset.
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import sys
import tarfile
import time
from pathlib import Path

import pytest

from sim_bridge.ardupilot.launcher import (
    ArduPilotBuild,
    ArduPilotError,
    ArduPilotSitl,
    find_ardupilot_builds,
    instance_ports,
    ports_free,
)
from tests.ardupilot.harness import SitlPair, require_build

TRUE = shutil.which("true")        # an ELF executable that is not arducopter


def _tarball(path: Path, members: dict[str, bytes | Path]) -> Path:
    with tarfile.open(path, "w:gz") as tf:
        for name, content in members.items():
            if isinstance(content, Path):
                tf.add(content, arcname=name)
            else:
                info = tarfile.TarInfo(name)
                info.size = len(content)
                tf.addfile(info, io.BytesIO(content))
    return path


# ------------------------------------------------------------------ builds
def test_wrong_build_paths_are_one_line_errors(tmp_path):
    (tmp_path / "notes.txt").write_text("not a binary")
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [(tmp_path / "missing", "no such file or folder"),
             (tmp_path / "notes.txt", "not an executable (ELF) file"),
             (empty, "no 'arducopter' SITL binary or tarball"),
             (_tarball(tmp_path / "bad.tar.gz", {"README": b"x"}), "holds no 'arducopter'")]
    for path, why in cases:
        with pytest.raises(ArduPilotError) as ei:
            find_ardupilot_builds(path, cache_dir=tmp_path / "cache")
        msg = str(ei.value)
        assert why in msg and str(path.name) in msg and "\n" not in msg
    assert find_ardupilot_builds(None) == [] and find_ardupilot_builds("  ") == []


def test_tarball_is_unpacked_once_into_the_cache(tmp_path):
    tb = _tarball(tmp_path / "arducopter_sitl_Copter-4.5.7.tar.gz",
                  {"arducopter_sitl_Copter-4.5.7/arducopter": Path(TRUE)})
    cache = tmp_path / "cache"
    (b1,) = find_ardupilot_builds(tb, cache_dir=cache)
    (b2,) = find_ardupilot_builds(tb, cache_dir=cache)
    assert b1 == b2 and b1.version == (4, 5, 7) and b1.label == "Copter-4.5.7" and b1.source == tb
    assert cache in b1.binary.parents and os.access(b1.binary, os.X_OK)
    assert not list(tmp_path.glob("arducopter_sitl_*/"))            # nothing unpacked beside it
    # a folder holding the tarball and an unpacked older build: newest first
    old = tmp_path / "arducopter_sitl_Copter-4.4.0"
    old.mkdir()
    shutil.copy(TRUE, old / "arducopter")
    builds = find_ardupilot_builds(tmp_path, cache_dir=cache)
    assert [b.version for b in builds] == [(4, 5, 7), (4, 4, 0)]


# ------------------------------------------------------------------ instances
def test_instance_ports_follow_ardupilot_numbering():
    assert instance_ports(3) == {"serial0": ("tcp", 5790), "serial1": ("tcp", 5792), "serial2": ("tcp", 5793),
                                 "rc_in": ("udp", 5531), "json": ("udp", 9032)}


def _busy_instance() -> tuple[int, socket.socket]:
    for n in range(60, 99):
        if ports_free(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", instance_ports(n)["serial1"][1]))
            s.listen(1)
            return n, s
    pytest.skip("no instance 60..98 with free ports on this machine")


def test_reserve_skips_busy_instances_and_refuses_a_busy_one(tmp_path):
    n, holder = _busy_instance()
    try:
        assert not ports_free(n)
        sitl = ArduPilotSitl(ArduPilotBuild(Path(TRUE), Path(TRUE)), tmp_path / "run", instance=n)
        with pytest.raises(ArduPilotError, match=f"instance {n}: a port is busy"):
            sitl.reserve()
        auto = ArduPilotSitl(ArduPilotBuild(Path(TRUE), Path(TRUE)), tmp_path / "run2")
        got = auto.reserve(first=n, last=n + 5)
        assert got != n and ports_free(got)
        # a second launcher cannot take an instance that is reserved (locked)
        other = ArduPilotSitl(ArduPilotBuild(Path(TRUE), Path(TRUE)), tmp_path / "run3", instance=got)
        with pytest.raises(ArduPilotError, match="locked by another launcher"):
            other.reserve()
        auto.stop()
        other.reserve()
        other.stop()
    finally:
        holder.close()


# ------------------------------------------------------------------ processes
def test_a_binary_that_is_not_arducopter_fails_fast_and_is_stopped(tmp_path):
    sitl = ArduPilotSitl(TRUE, tmp_path / "run")
    sitl.start()
    t0 = time.monotonic()
    with pytest.raises(ArduPilotError, match=r"exited with code 0 before it was ready") as ei:
        sitl.wait_ready(timeout_s=30.0, connect_timeout_s=20.0)
    assert time.monotonic() - t0 < 15.0 and "\n" not in str(ei.value)
    sitl.stop()
    assert sitl.proc.poll() == 0 and (tmp_path / "run" / "sanm.parm").exists()


def test_missing_binary_starts_nothing(tmp_path):
    sitl = ArduPilotSitl(tmp_path / "nowhere" / "arducopter", tmp_path / "run")
    with pytest.raises(ArduPilotError, match="no such file"):
        sitl.start()
    assert sitl.proc is None


def test_stop_escalates_to_sigkill_when_sigterm_is_ignored(tmp_path):
    fake = tmp_path / "arducopter"
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} -c 'import signal, time; "
                    "signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)'\n")
    fake.chmod(0o755)
    sitl = ArduPilotSitl(ArduPilotBuild(fake, fake), tmp_path / "run")    # bypasses the ELF check
    sitl.start()
    time.sleep(1.0)                                       # let it install the handler
    t0 = time.monotonic()
    code = sitl.stop(grace_s=1.0)
    assert sitl.killed and code == -9 and sitl.proc.poll() == -9 and time.monotonic() - t0 < 5.0
    assert sitl.stop() == -9                              # idempotent


# ------------------------------------------------------------------ real ArduCopter SITL
@pytest.mark.integration
def test_sitl_without_physics_is_reported_and_killed(tmp_path):
    """ArduPilot waiting for a physics that never answers: a one-line error naming the JSON
    port, and the process stopped (this early in its start it still dies of SIGTERM; once
    running it ignores SIGTERM while it waits, which the flight test checks)."""
    build = require_build()
    with SitlPair(tmp_path, build, physics=False) as pair:
        pair.start()
        t0 = time.monotonic()
        with pytest.raises(ArduPilotError) as ei:
            pair.sitl.wait_ready(timeout_s=30.0, connect_timeout_s=4.0)
        msg = str(ei.value)
        assert time.monotonic() - t0 < 15.0 and "\n" not in msg
        assert f"udp 127.0.0.1:{pair.sitl.json_port}" in msg, msg
        assert "No JSON sensor message received" in pair.sitl.output_path.read_text()
        code = pair.sitl.stop(grace_s=2.0)
        assert pair.sitl.proc.poll() is not None and code in (-15, -9)
