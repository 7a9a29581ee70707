"""sim_bridge.px4.launcher without PX4: fake builds (shell scripts standing in for bin/px4)."""

from __future__ import annotations

import os
import signal
import socket
import tarfile
import time
from pathlib import Path

import pytest

from sim_bridge.px4.launcher import (
    DEFAULT_PARAMS,
    Px4Build,
    Px4BuildError,
    Px4Ports,
    Px4Sitl,
    Px4StartError,
    find_px4_builds,
    inspect_build,
    loss_timeout_params,
    parse_version,
    select_build,
    unpack_tarball,
)

SCRIPT = """#!/bin/sh
echo "args: $@" > invocation.txt
echo "PX4_SIM_MODEL=$PX4_SIM_MODEL PX4_SYS_AUTOSTART=$PX4_SYS_AUTOSTART" >> invocation.txt
echo "PATH=$PATH" >> invocation.txt
{body}
exit 0
"""


def fake_build(root: Path, version: str | None = "v1.13.3-test", lockstep: bool = True, style: str = "old",
               body: str = "sleep 30") -> Path:
    (root / "bin").mkdir(parents=True)
    airframes = root / "etc" / "init.d-posix" / "airframes"
    airframes.mkdir(parents=True)
    (airframes / ("10016_iris" if style == "old" else "10016_none_iris")).write_text("#!/bin/sh\n")
    (root / "etc" / "init.d-posix" / "px4-rc.simulator").write_text(
        "simulator_tcp_port=$((4560+px4_instance))\nsimulator start -c $simulator_tcp_port\n")
    tail = b"# " + (b"\x00" + version.encode() + b"\x00Linux\x00" if version else b"")
    tail += b"px4_lockstep_progress\x00" if lockstep else b""
    exe = root / "bin" / "px4"
    exe.write_bytes(SCRIPT.format(body=body).encode() + tail + b"\n")
    exe.chmod(0o755)
    return root


def test_inspect_build_reads_version_and_lockstep_from_the_binary(tmp_path):
    b = inspect_build(fake_build(tmp_path / "a"))
    assert b.version == (1, 13, 3) and b.version_text == "v1.13.3-test" and b.version_evidence == "binary"
    assert b.lockstep is True and b.lockstep_evidence == "binary" and not b.new_style
    c = inspect_build(fake_build(tmp_path / "px4_sitl_v1.15.4", version=None, lockstep=False, style="new"))
    assert c.version == (1, 15, 4) and c.version_evidence == "name" and c.new_style
    d = inspect_build(fake_build(tmp_path / "nolockstep_build", version=None, lockstep=False, style="new"))
    assert d.version is None and d.lockstep is False and d.new_style     # airframe 10016_none_iris
    assert b.matches("1.13", True) and b.matches((1, 13, 3)) and not b.matches("1.15") and not b.matches(lockstep=False)
    assert parse_version("v1.15.4") == (1, 15, 4)
    with pytest.raises(ValueError, match="expected MAJOR"):
        parse_version("latest")


def test_missing_and_wrong_paths_are_one_line_errors(tmp_path):
    with pytest.raises(Px4BuildError, match="no such file or folder"):
        find_px4_builds(tmp_path / "nope")
    with pytest.raises(Px4BuildError, match="holds no PX4 build"):
        find_px4_builds(tmp_path)
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(Px4BuildError, match="neither a build folder nor"):
        find_px4_builds(tmp_path / "f.txt")
    (tmp_path / "bad.tar.gz").write_text("not a tar")
    with pytest.raises(Px4BuildError, match="not a readable tar archive"):
        find_px4_builds(tmp_path / "bad.tar.gz", cache_dir=tmp_path / "cache")
    (tmp_path / "b" / "bin").mkdir(parents=True)
    with pytest.raises(Px4BuildError, match=r"no bin/px4"):
        inspect_build(tmp_path / "b")
    assert find_px4_builds(None) == [] and find_px4_builds("") == []


def test_tarballs_unpack_once_into_the_cache_and_folders_of_several_are_scanned(tmp_path):
    src = fake_build(tmp_path / "src" / "px4_sitl_v1.13.3")
    tb = tmp_path / "dist" / "px4_sitl_v1.13.3_lockstep.tar.gz"
    tb.parent.mkdir()
    with tarfile.open(tb, "w:gz") as tar:
        tar.add(src, arcname="px4_sitl_v1.13.3")
    fake_build(tmp_path / "dist" / "px4_sitl_v1.15.4", version="v1.15.4", style="new")
    cache = tmp_path / "cache"
    root = unpack_tarball(tb, cache)
    assert root.name == "px4_sitl_v1.13.3" and (root / "bin" / "px4").is_file()
    assert os.access(root / "bin" / "px4", os.X_OK)
    mtime = root.stat().st_mtime_ns
    assert unpack_tarball(tb, cache) == root and root.stat().st_mtime_ns == mtime     # reused, not unpacked again
    builds = find_px4_builds(tb.parent, cache_dir=cache)
    assert sorted(b.version for b in builds) == [(1, 13, 3), (1, 15, 4)]
    assert select_build(builds, "1.15", True).version == (1, 15, 4)
    assert select_build(builds, "1.13", False) is None
    assert select_build(builds, "1.13", True).source == tb.resolve()
    both = find_px4_builds(f"{tb}{os.pathsep}{tmp_path / 'dist' / 'px4_sitl_v1.15.4'}", cache_dir=cache)
    assert len(both) == 2


def test_a_tarball_member_leaving_the_folder_is_refused(tmp_path):
    evil = tmp_path / "evil.tar"
    payload = tmp_path / "x.txt"
    payload.write_text("x")
    with tarfile.open(evil, "w") as tar:
        tar.add(payload, arcname="../../escaped.txt")
    with pytest.raises(Px4BuildError, match="leaves the folder"):
        unpack_tarball(evil, tmp_path / "cache")
    assert not (tmp_path / "escaped.txt").exists()


def test_ports_of_an_instance():
    p = Px4Ports.for_instance(3)
    assert (p.sysid, p.sim_tcp, p.offboard_local, p.offboard_remote, p.gcs_local, p.gcs_remote) == \
        (4, 4563, 14583, 14543, 18573, 14550)
    assert (p.payload_local, p.payload_remote, p.gimbal_local) == (14283, 14033, 13033)
    assert Px4Ports.for_instance(12).offboard_remote == 14549          # PX4's rule above instance 9
    assert Px4Ports.for_instance(0, sim_tcp=5000).sim_tcp == 5000


def test_loss_timeouts_scale_like_px4_sim_speed_factor():
    assert loss_timeout_params(3.0) == {"COM_DL_LOSS_T": 30.0, "COM_RC_LOSS_T": 1.5, "COM_OF_LOSS_T": 1.5,
                                        "COM_OBC_LOSS_T": 15.0}
    assert loss_timeout_params(2.55)["COM_DL_LOSS_T"] == 26.0            # integer parameter, rounded up
    with pytest.raises(ValueError):
        loss_timeout_params(0.0)


def _build(tmp_path, **kw) -> Px4Build:
    return inspect_build(fake_build(tmp_path / "build", **kw))


def test_start_writes_params_and_starts_each_generation_its_own_way(tmp_path):
    for style, expect_env, expect_args in (("old", "PX4_SIM_MODEL=iris PX4_SYS_AUTOSTART=", "-s etc/init.d-posix/rcS"),
                                           ("new", "PX4_SIM_MODEL=none_iris PX4_SYS_AUTOSTART=10016", None)):
        b = inspect_build(fake_build(tmp_path / style, version="v1.13.3" if style == "old" else "v1.15.4",
                                     style=style, body="exit 0"))
        sitl = Px4Sitl(b, run_dir=tmp_path / f"run-{style}", params={"MIS_TAKEOFF_ALT": 3.5}, speed_factor=2.0,
                       ulog=False)
        with sitl:
            sitl.proc.wait(10)
            inv = (sitl.run_dir / "invocation.txt").read_text()
            n = sitl.instance
        assert f"args: -i {n} -d {b.etc}" in inv
        assert expect_env in inv
        assert (expect_args in inv) if expect_args else ("-s" not in inv.split("\n")[0])
        assert inv.split("PATH=")[1].startswith(str(sitl.run_dir) + os.pathsep)
        params = (sitl.run_dir / "px4-rc.params").read_text()
        for name, (value, _) in DEFAULT_PARAMS.items():
            assert f"param set {name} {value}" in params
        assert "param set MIS_TAKEOFF_ALT 3.5" in params and "param set COM_OF_LOSS_T 1 " in params
        assert "param set SDLOG_MODE -1 " in params
        assert not (sitl.run_dir / "px4-rc.simulator").exists()          # PX4's own 4560 + N


def test_another_simulator_port_goes_through_a_run_folder_px4_rc_simulator(tmp_path):
    b = _build(tmp_path, body="exit 0")
    with Px4Sitl(b, run_dir=tmp_path / "run", sim_port=5999) as sitl:
        sitl.proc.wait(10)
    assert "simulator_tcp_port=5999" in (tmp_path / "run" / "px4-rc.simulator").read_text()
    assert sitl.ports.sim_tcp == 5999


def test_parallel_runs_get_different_instances_and_a_busy_port_is_skipped(tmp_path):
    b = _build(tmp_path)
    a = Px4Sitl(b, run_dir=tmp_path / "a").start()
    blocker = None
    try:
        nxt = a.instance + 1
        blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            blocker.bind(("127.0.0.1", 18570 + nxt))                    # the next instance's GCS port is taken
        except OSError:
            pass                                                          # taken by someone already: as good
        c = Px4Sitl(b, run_dir=tmp_path / "c").start()
        try:
            assert c.instance not in (a.instance, nxt)
        finally:
            c.stop()
        with pytest.raises(Px4StartError, match=f"PX4 instance {a.instance}: its ports are in use"):
            Px4Sitl(b, run_dir=tmp_path / "d", instance=a.instance).start()
    finally:
        if blocker is not None:
            blocker.close()
        a.stop()


def test_used_run_folder_and_bad_params_are_refused(tmp_path):
    b = _build(tmp_path)
    (tmp_path / "used" / "eeprom").mkdir(parents=True)
    with pytest.raises(Px4StartError, match="holds an earlier PX4 run"):
        Px4Sitl(b, run_dir=tmp_path / "used").start()
    with pytest.raises(ValueError, match="parameter name"):
        Px4Sitl(b, params={"bad name": 1})
    with pytest.raises(ValueError, match="must be finite"):
        Px4Sitl(b, params={"MPC_XY_VEL_MAX": float("nan")})


def test_stop_escalates_to_sigkill_of_the_whole_group(tmp_path):
    body = "trap '' TERM\nsleep 60 &\necho $! > child.pid\nwait\nwait"
    b = _build(tmp_path, body=body)
    sitl = Px4Sitl(b, run_dir=tmp_path / "run").start()
    pidfile = sitl.run_dir / "child.pid"
    end = time.monotonic() + 10
    while not (pidfile.exists() and pidfile.read_text().strip()):
        assert time.monotonic() < end, "fake px4 did not start"
        time.sleep(0.02)
    child = int(pidfile.read_text())
    t0 = time.monotonic()
    code = sitl.stop(grace_s=0.5)
    assert code == -signal.SIGKILL
    assert time.monotonic() - t0 < 10
    end = time.monotonic() + 5
    while True:            # the child was killed with the group (it may linger as a zombie of init briefly)
        try:
            os.kill(child, 0)
            if Path(f"/proc/{child}/stat").exists() and Path(f"/proc/{child}/stat").read_text().split()[2] == "Z":
                break
        except ProcessLookupError:
            break
        assert time.monotonic() < end, "the startup script's child survived stop()"
        time.sleep(0.05)
    assert sitl.stop() == code                                  # idempotent


def test_wait_ready_reports_a_px4_that_exited(tmp_path):
    b = _build(tmp_path, body='echo "ERROR [init] something went wrong"\nexit 3')
    with Px4Sitl(b, run_dir=tmp_path / "run") as sitl, \
            pytest.raises(Px4StartError, match=r"PX4 exited with code 3 before it was ready .*something went wrong"):
        sitl.wait_ready(timeout_s=10)


def test_wait_ready_times_out_with_what_was_missing(tmp_path):
    b = _build(tmp_path)
    with Px4Sitl(b, run_dir=tmp_path / "run") as sitl, \
            pytest.raises(Px4StartError, match="not ready after 0.5 s: no MAVLink from PX4"):
        sitl.wait_ready(timeout_s=0.5)


def test_a_parameter_the_build_refuses_is_reported_by_name(tmp_path):
    # the stand-in sources px4-rc.params from PATH as PX4's startup script does, with a 'param'
    # that refuses one name, under 'set -e' as PX4 v1.13's rcS
    body = ('set -e\nparam() { [ "$2" = "NO_SUCH_PARAM" ] && return 1; echo "param $*" >> params.log; }\n'
            '. px4-rc.params\necho "after params" >> params.log\nsleep 30')
    b = _build(tmp_path, body=body)
    with Px4Sitl(b, run_dir=tmp_path / "run", params={"NO_SUCH_PARAM": 1, "MPC_XY_VEL_MAX": 5}) as sitl:
        with pytest.raises(Px4StartError, match="refused parameter NO_SUCH_PARAM"):
            sitl.wait_ready(timeout_s=20)
        log = (sitl.run_dir / "params.log").read_text()
    assert "param set COM_RC_IN_MODE 4" in log and "param set MPC_XY_VEL_MAX 5" in log
    assert "after params" in log                      # the startup script went on


def test_sim_setup_and_hold_rotor_speeds():
    import numpy as np

    from sim_bridge.sim_setup import hold_rotor_speeds, load_sim_setup

    s = load_sim_setup("figure8_wind")
    assert s.name == "figure8_wind" and s.seed == 4 and s.physics_rate_hz == 1000.0
    assert s.disturbances.wind.mean_ned_m_s == (0.0, 8.5, 0.0)
    assert s.steps_per(0.004) == 4
    with pytest.raises(ValueError, match="not a whole number"):
        s.steps_per(0.0045)
    bare = load_sim_setup(None, "iris")
    assert bare.scenario is None and bare.disturbances is None and bare.start_ne_m == (0.0, 0.0)
    a, b = bare.make_vehicle(), bare.make_vehicle()
    a.start()
    b.start()
    try:
        hold_rotor_speeds(a, [800.0, 2000.0, -5.0, 550.0], 10)
        b.step([800.0 / 1100.0, 1.0, 0.0, 0.5], 10)
        assert np.array_equal(a.truth().x_ned_m, b.truth().x_ned_m)
        with pytest.raises(ValueError, match="NaN"):
            hold_rotor_speeds(a, [float("nan")] * 4, 1)
    finally:
        a.close()
        b.close()
