"""Find, start, wait for and stop ArduCopter SITL (``arducopter --model JSON``).

::

    from sim_bridge.ardupilot.frame import arducopter_parameters
    from sim_bridge.ardupilot.launcher import ArduPilotSitl, find_ardupilot_builds

    build = find_ardupilot_builds(os.environ["SANM_ARDUPILOT_SITL"])[0]   # newest first
    sitl = ArduPilotSitl(build, run_dir, params=arducopter_parameters(vehicle, 1000.0))
    sitl.reserve()              # instance N with free ports; sitl.json_port = 9002 + 10 N
    ...                         # start the physics on sitl.json_port (sim-bridge --ardupilot)
    sitl.start()                # arducopter in run_dir (eeprom.bin, logs/), its own session
    info = sitl.wait_ready()    # EKF using GPS and pre-arm checks passing
    ...                         # the companion connects to sitl.mavlink_url (tcp:127.0.0.1:5760+10N)
    sitl.stop()                 # SIGTERM, SIGKILL after a grace; sitl.bin_logs() lists the .BIN logs

A build is an ``arducopter`` SITL binary, or a ``.tar.gz`` holding one (unpacked once into
a per-user cache folder under the system temporary directory, keyed by the tarball's
SHA-256; never next to the tarball), or a folder holding either. ArduPilot's SITL binds
its MAVLink TCP ports on all interfaces; everything here connects to 127.0.0.1 only.

Ports of instance ``-I N`` (ArduPilot's: every port + 10 N): MAVLink TCP 5760 (SERIAL0, for
the companion), 5762 (SERIAL1, used by :meth:`ArduPilotSitl.wait_ready`), 5763 (SERIAL2);
UDP 5501 (RC input, bound by SITL); UDP 9002 (JSON physics, bound by the physics).
:meth:`ArduPilotSitl.reserve` takes the lowest ``N`` whose ports are all free and holds
a lock file for it (``sanm_ardupilot_I<N>.lock`` in the temporary directory), so two
launchers of this project never pick the same instance. Processes are stopped by their
PID only, never by name.

Errors a user can cause (a missing or wrong build, a busy or silent SITL) raise
:class:`ArduPilotError` with a one-line message.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, TypedDict

from pymavlink.dialects.v20 import ardupilotmega as apm

from sim_bridge.ardupilot.frame import parameter_file_text

__all__ = [
    "ArduPilotError", "ArduPilotBuild", "ArduPilotSitl", "ReadyInfo", "find_ardupilot_builds",
    "instance_ports", "ports_free", "DEFAULT_HOME", "BINARY_NAME",
]

BINARY_NAME = "arducopter"
DEFAULT_HOME = (47.397742, 8.545594, 488.0)   # lat deg, lon deg, alt m AMSL (as PX4 SITL and sim-bridge)
_TARBALL_SUFFIXES = (".tar.gz", ".tgz", ".tar")
_VERSION_RE = re.compile(r"Copter-(\d+)\.(\d+)\.(\d+)")

# EKF_STATUS_REPORT flags that must be set for "EKF using GPS" (ArduPilot's EKF_STATUS_FLAGS)
EKF_READY_FLAGS = (apm.EKF_ATTITUDE | apm.EKF_VELOCITY_HORIZ | apm.EKF_VELOCITY_VERT | apm.EKF_POS_HORIZ_REL
                   | apm.EKF_POS_HORIZ_ABS | apm.EKF_POS_VERT_ABS)
EKF_BAD_FLAGS = apm.EKF_CONST_POS_MODE | apm.EKF_UNINITIALIZED
GCS_SYSID, GCS_COMPID = 255, 190           # the launcher's own MAVLink identity (a ground station)


class ArduPilotError(RuntimeError):
    """A user-facing failure: wrong build path, busy ports, SITL silent or exited. One-line message."""


# ====================================================================== builds
@dataclass(frozen=True)
class ArduPilotBuild:
    """One ArduCopter SITL build.

    Attributes:
        binary: the ``arducopter`` executable.
        source: what it was found through (the binary, the tarball, or a folder entry).
        version: ``(major, minor, patch)`` from a ``Copter-X.Y.Z`` in the path, or None.
    """

    binary: Path
    source: Path
    version: tuple[int, int, int] | None = None

    @property
    def label(self) -> str:
        """``Copter-4.5.7`` or the binary's path."""
        return "Copter-{}.{}.{}".format(*self.version) if self.version else str(self.binary)


def _version_of(path: Path) -> tuple[int, int, int] | None:
    m = _VERSION_RE.search(str(path))
    if m is None:
        return None
    major, minor, patch = (int(g) for g in m.groups())
    return major, minor, patch


def _is_tarball(p: Path) -> bool:
    return p.name.endswith(_TARBALL_SUFFIXES)


def _check_binary(p: Path) -> None:
    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise ArduPilotError(f"ArduPilot build {p}: cannot read it: {exc.strerror or exc}") from None
    if head != b"\x7fELF":
        raise ArduPilotError(f"ArduPilot build {p}: not an executable (ELF) file; expected the arducopter "
                             "SITL binary or a .tar.gz holding it")
    if not os.access(p, os.X_OK):
        raise ArduPilotError(f"ArduPilot build {p}: not executable (chmod +x)")


def default_cache_dir() -> Path:
    """Per-user folder for unpacked tarballs, under the system temporary directory."""
    return Path(tempfile.gettempdir()) / f"sanm_ardupilot_{os.getuid()}"


def _unpack(tarball: Path, cache_dir: Path) -> Path:
    """Unpack ``tarball`` once into ``cache_dir/<stem>-<sha12>`` (atomic rename); returns that folder."""
    h = hashlib.sha256()
    try:
        with open(tarball, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError as exc:
        raise ArduPilotError(f"ArduPilot build {tarball}: cannot read it: {exc.strerror or exc}") from None
    stem = tarball.name
    for suf in _TARBALL_SUFFIXES:
        if stem.endswith(suf):
            stem = stem[: -len(suf)]
            break
    dest = cache_dir / f"{stem}-{h.hexdigest()[:12]}"
    if dest.is_dir():
        return dest
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=cache_dir))
    try:
        try:
            with tarfile.open(tarball) as tf:
                tf.extractall(tmp, filter="data")   # refuses absolute paths, '..', devices
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ArduPilotError(f"ArduPilot build {tarball}: cannot unpack it: {exc}") from None
        try:
            os.rename(tmp, dest)
        except OSError:
            if not dest.is_dir():        # not a concurrent unpack that won the race
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _binaries_under(folder: Path, depth: int) -> list[Path]:
    found = []
    for root, dirs, files in os.walk(folder):
        if Path(root).relative_to(folder).parts.__len__() >= depth:
            dirs[:] = []
        if BINARY_NAME in files:
            found.append(Path(root) / BINARY_NAME)
        dirs.sort()
    return found


def find_ardupilot_builds(value: str | os.PathLike | None, cache_dir: Path | None = None) -> list[ArduPilotBuild]:
    """The ArduCopter SITL builds that ``value`` (e.g. ``$SANM_ARDUPILOT_SITL``) names, newest first.

    Args:
        value: an ``arducopter`` binary, a ``.tar.gz``/``.tgz``/``.tar`` holding one, or a
            folder holding binaries (up to two levels down) or tarballs; None or "" gives [].
        cache_dir: where tarballs are unpacked (default :func:`default_cache_dir`).

    Raises:
        ArduPilotError: the path does not exist, is not a SITL binary or tarball, a tarball
            holds no ``arducopter``, or a folder holds no build. The message names the path.
    """
    if value is None or str(value).strip() == "":
        return []
    p = Path(os.path.expanduser(str(value))).resolve()
    cache = cache_dir or default_cache_dir()
    if not p.exists():
        raise ArduPilotError(f"ArduPilot build {p}: no such file or folder")
    if p.is_file():
        if _is_tarball(p):
            bins = _binaries_under(_unpack(p, cache), 3)
            if not bins:
                raise ArduPilotError(f"ArduPilot build {p}: the tarball holds no '{BINARY_NAME}' binary")
            for b in bins:
                _check_binary(b)
            return [ArduPilotBuild(b, p, _version_of(p) or _version_of(b)) for b in bins]
        _check_binary(p)
        return [ArduPilotBuild(p, p, _version_of(p))]
    builds: list[ArduPilotBuild] = []
    for b in _binaries_under(p, 2):
        try:
            _check_binary(b)
        except ArduPilotError:
            continue
        builds.append(ArduPilotBuild(b, b, _version_of(b)))
    for t in sorted(p.iterdir()):
        if t.is_file() and _is_tarball(t):
            builds.extend(find_ardupilot_builds(t, cache))
    if not builds:
        raise ArduPilotError(f"ArduPilot builds {p}: no '{BINARY_NAME}' SITL binary or tarball holding one")
    builds.sort(key=lambda b: b.version or (-1, -1, -1), reverse=True)
    return builds


# ====================================================================== ports
def instance_ports(instance: int) -> dict[str, tuple[str, int]]:
    """The ports SITL instance ``-I N`` uses (ArduPilot's numbering): name -> (protocol, port)."""
    n = 10 * int(instance)
    return {"serial0": ("tcp", 5760 + n), "serial1": ("tcp", 5762 + n), "serial2": ("tcp", 5763 + n),
            "rc_in": ("udp", 5501 + n), "json": ("udp", 9002 + n)}


def ports_free(instance: int) -> bool:
    """True if every port of :func:`instance_ports` can be bound on 127.0.0.1 right now."""
    for proto, port in instance_ports(instance).values():
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


# ====================================================================== SITL
@dataclass(frozen=True)
class ReadyInfo:
    """What :meth:`ArduPilotSitl.wait_ready` saw when ArduPilot became ready.

    Attributes:
        time_boot_s: ArduPilot's boot clock then, s (in lockstep: the physics clock).
        wall_s: wall seconds :meth:`wait_ready` took.
        ekf_flags: the EKF_STATUS_REPORT flags.
        gps_fix_type: GPS_RAW_INT fix type.
        statustexts: every STATUSTEXT received until then, in order.
    """

    time_boot_s: float
    wall_s: float
    ekf_flags: int
    gps_fix_type: int
    statustexts: tuple[str, ...]


class _ReadyState(TypedDict):
    """What :meth:`ArduPilotSitl.wait_ready` has seen so far."""

    ekf: int | None         # the last EKF_STATUS_REPORT flags
    fix: int | None         # the last GPS_RAW_INT fix type
    prearm: bool            # SYS_STATUS: the pre-arm checks pass
    t: float                # ArduPilot's boot clock, s


class _Mavlink:
    """A minimal MAVLink client over one TCP socket (no threads, bounded waits)."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        sock.setblocking(False)
        self.mav = apm.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendall(buf)

    def recv(self, timeout_s: float) -> list:
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        if not r:
            return []
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return []
        if not data:
            raise ConnectionError("ArduPilot closed the MAVLink connection")
        return [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]

    def close(self) -> None:
        self.sock.close()


class ArduPilotSitl:
    """One ArduCopter SITL process in JSON-physics mode. No I/O in the constructor.

    Args:
        build: an :class:`ArduPilotBuild` (or a path, given to :func:`find_ardupilot_builds`).
        run_dir: its working folder (created; ``eeprom.bin`` and ``logs/`` go here; the
            EEPROM is wiped at start, so every run starts from the defaults below).
        params: ArduPilot parameters written to ``run_dir/sanm.parm`` and passed as
            ``--defaults`` (e.g. :func:`~sim_bridge.ardupilot.frame.arducopter_parameters`).
        instance: ``-I N``; None picks the lowest free one (:meth:`reserve`).
        home: (lat deg, lon deg, alt m AMSL) of the physics' NED origin.
        home_yaw_deg: heading given to ``--home``.
        speedup: ``--speedup``: the most simulated seconds per wall second SITL allows
            itself (in lockstep it also waits for the physics; 1 = real time).
        extra_args: more command-line arguments for ``arducopter``.
    """

    def __init__(self, build: ArduPilotBuild | str | os.PathLike, run_dir: str | os.PathLike,
                 params: Mapping[str, float] | None = None, instance: int | None = None,
                 home: tuple[float, float, float] = DEFAULT_HOME, home_yaw_deg: float = 0.0,
                 speedup: float = 1.0, extra_args: tuple[str, ...] = ()):
        self._build_arg = build
        self.build: ArduPilotBuild | None = build if isinstance(build, ArduPilotBuild) else None
        self.run_dir = Path(run_dir)
        self.params = dict(params or {})
        self.instance = instance
        self.home = tuple(float(x) for x in home)
        self.home_yaw_deg = float(home_yaw_deg)
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        self.speedup = float(speedup)
        self.extra_args = tuple(extra_args)
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None
        self.killed = False
        self._lock_fd: int | None = None
        self._out: BinaryIO | None = None    # SITL's output file while it runs

    # ------------------------------------------------------------------ addresses
    @property
    def mavlink_port(self) -> int:
        """SERIAL0's TCP port, 5760 + 10 N: the companion's link."""
        return instance_ports(self._need_instance())["serial0"][1]

    @property
    def mavlink_url(self) -> str:
        """``tcp:127.0.0.1:<5760 + 10 N>`` (pymavlink spelling) for the companion."""
        return f"tcp:127.0.0.1:{self.mavlink_port}"

    @property
    def monitor_port(self) -> int:
        """SERIAL1's TCP port, 5762 + 10 N (used by :meth:`wait_ready`)."""
        return instance_ports(self._need_instance())["serial1"][1]

    @property
    def json_port(self) -> int:
        """UDP port SITL sends servo packets to, 9002 + 10 N: where the physics must listen."""
        return instance_ports(self._need_instance())["json"][1]

    @property
    def log_dir(self) -> Path:
        """Where ArduPilot writes its DataFlash ``.BIN`` logs (``run_dir/logs``)."""
        return self.run_dir / "logs"

    @property
    def output_path(self) -> Path:
        """SITL's stdout and stderr (``run_dir/arducopter.log``)."""
        return self.run_dir / "arducopter.log"

    def running(self) -> bool:
        """True while the ``arducopter`` process this started is alive."""
        return self.proc is not None and self.proc.poll() is None

    def bin_logs(self) -> list[Path]:
        """ArduPilot's ``.BIN`` logs of this run, oldest first."""
        return sorted(self.log_dir.glob("*.BIN")) if self.log_dir.is_dir() else []

    def _need_instance(self) -> int:
        if self.instance is None:
            raise RuntimeError("no instance yet: call reserve() or start() first")
        return self.instance

    # ------------------------------------------------------------------ lifecycle
    def reserve(self, first: int = 0, last: int = 99) -> int:
        """Choose the instance (the given one, or the lowest in ``first..last`` with free ports) and lock it.

        Raises:
            ArduPilotError: the given instance's ports are busy or locked, or none is free.
        """
        if self._lock_fd is not None:
            return self._need_instance()   # reserved already
        candidates = [self.instance] if self.instance is not None else range(first, last + 1)
        for n in candidates:
            fd = self._try_lock(n)
            if fd is None:
                continue
            if ports_free(n):
                self.instance, self._lock_fd = n, fd
                return n
            os.close(fd)
        if self.instance is not None:
            ports = ", ".join(f"{p} {n}" for p, n in instance_ports(self.instance).values())
            raise ArduPilotError(f"ArduPilot SITL instance {self.instance}: a port is busy or the instance is "
                                 f"locked by another launcher ({ports})")
        raise ArduPilotError(f"no ArduPilot SITL instance {first}..{last} has all its ports free")

    @staticmethod
    def _try_lock(n: int) -> int | None:
        path = os.path.join(tempfile.gettempdir(), f"sanm_ardupilot_I{n}.lock")
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return None
        return fd

    def _resolve_build(self) -> ArduPilotBuild:
        if self.build is None:
            arg = self._build_arg
            assert not isinstance(arg, ArduPilotBuild)      # the constructor made that self.build
            self.build = find_ardupilot_builds(arg)[0]
        return self.build

    def command(self) -> list[str]:
        """The ``arducopter`` command line (after :meth:`reserve`).

        Raises:
            ArduPilotError: the build given as a path is wrong.
        """
        build = self._resolve_build()
        lat, lon, alt = self.home
        return [str(build.binary), "--model", "JSON", "--speedup", f"{self.speedup:g}",
                "-I", str(self._need_instance()), "--wipe",
                "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{self.home_yaw_deg:.1f}",
                "--defaults", str(self.run_dir / "sanm.parm"),
                # SERIAL0 without ArduPilot's default ":wait", so SITL boots before the
                # companion connects (wait_ready watches SERIAL1)
                "--serial0", "tcp:0", *self.extra_args]

    def start(self) -> None:
        """Write the parameter file and start ``arducopter`` in ``run_dir`` (its own session).

        Raises:
            ArduPilotError: a wrong build, busy ports, or the binary could not be run.
        """
        if self.proc is not None:
            raise RuntimeError("ArduPilotSitl already started")
        build = self._resolve_build()
        self.reserve()
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.log_dir.mkdir(exist_ok=True)
            (self.run_dir / "sanm.parm").write_text(parameter_file_text(self.params, build.label))
            self._out = open(self.output_path, "wb")  # noqa: SIM115  ArduPilot's output while it runs; closed in stop()
            self.proc = subprocess.Popen(self.command(), cwd=self.run_dir, stdin=subprocess.DEVNULL,
                                         stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            self.stop()
            raise ArduPilotError(f"cannot start ArduPilot SITL {build.binary}: {exc.strerror or exc}") from None

    def _tail(self) -> str:
        try:
            lines = [ln.strip() for ln in self.output_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""

    def _check_alive(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            self.returncode = self.proc.returncode
            raise ArduPilotError(f"arducopter exited with code {self.returncode} before it was ready"
                                 f"{': ' + self._tail() if self._tail() else ''} (output: {self.output_path})")

    def wait_ready(self, timeout_s: float = 120.0, connect_timeout_s: float = 30.0) -> ReadyInfo:
        """Wait until ArduPilot's EKF uses GPS and its pre-arm checks pass.

        Connects to SERIAL1 (127.0.0.1:5762 + 10 N), asks for SYS_STATUS, GPS_RAW_INT,
        EKF_STATUS_REPORT and SYSTEM_TIME at 5 Hz (of ArduPilot's clock), and returns when
        HEARTBEAT (autopilot 3), GPS fix >= 3D, EKF_STATUS_REPORT with attitude, velocity and
        absolute position flags (not in constant-position mode) and SYS_STATUS's pre-arm-check
        health bit have all been seen.

        Args:
            timeout_s: wall seconds for the whole wait.
            connect_timeout_s: wall seconds to get the first HEARTBEAT (SITL answers only
                while the physics answers it).

        Raises:
            ArduPilotError: SITL exited, gave no HEARTBEAT in time (e.g. no physics on
                :attr:`json_port`), or was not ready in time (the message says what was missing).
        """
        if self.proc is None:
            raise RuntimeError("ArduPilotSitl.start() first")
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        link = self._connect(min(deadline, t0 + connect_timeout_s))
        texts: list[str] = []
        try:
            hb = None
            state: _ReadyState = {"ekf": None, "fix": None, "prearm": False, "t": 0.0}
            hb_deadline = min(deadline, t0 + connect_timeout_s)
            requested = False
            while True:
                self._check_alive()
                now = time.monotonic()
                if hb is None and now > hb_deadline:
                    raise ArduPilotError(f"ArduPilot SITL gave no HEARTBEAT on 127.0.0.1:{self.monitor_port} within "
                                         f"{connect_timeout_s:g} s (is the physics answering on udp "
                                         f"127.0.0.1:{self.json_port}?)")
                if now > deadline:
                    raise ArduPilotError(f"ArduPilot SITL not ready after {timeout_s:g} s: "
                                         + self._missing(state, texts))
                try:
                    msgs = link.recv(0.2)
                except (ConnectionError, OSError) as exc:
                    self._check_alive()
                    raise ArduPilotError(f"ArduPilot SITL MAVLink on 127.0.0.1:{self.monitor_port}: {exc}") from None
                for m in msgs:
                    hb = self._note_ready_message(m, hb, state, texts)
                if hb is not None and not requested:
                    for msg_id in (apm.MAVLINK_MSG_ID_SYS_STATUS, apm.MAVLINK_MSG_ID_GPS_RAW_INT,
                                   apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT, apm.MAVLINK_MSG_ID_SYSTEM_TIME):
                        link.send(link.mav.command_long_encode(1, 1, apm.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                               msg_id, 200000, 0, 0, 0, 0, 0))
                    requested = True
                ekf, fix = state["ekf"], state["fix"] or 0
                if (hb is not None and ekf is not None and ekf & EKF_READY_FLAGS == EKF_READY_FLAGS
                        and not ekf & EKF_BAD_FLAGS and fix >= 3 and state["prearm"]):
                    return ReadyInfo(state["t"], time.monotonic() - t0, ekf, fix, tuple(texts))
        finally:
            link.close()

    @staticmethod
    def _note_ready_message(m, hb, state: _ReadyState, texts: list[str]):
        """wait_ready: one message into ``state`` (ArduPilot's clock, EKF flags, GPS fix,
        pre-arm health) or ``texts``; returns the HEARTBEAT seen so far (``m`` if it is
        ArduPilot's)."""
        t = m.get_type()
        if hasattr(m, "time_boot_ms"):
            state["t"] = m.time_boot_ms / 1000.0
        if t == "HEARTBEAT" and m.get_srcSystem() == 1 and m.autopilot == apm.MAV_AUTOPILOT_ARDUPILOTMEGA:
            hb = m
        elif t == "STATUSTEXT":
            texts.append(m.text)
        elif t == "EKF_STATUS_REPORT":
            state["ekf"] = int(m.flags)
        elif t == "GPS_RAW_INT":
            state["fix"] = int(m.fix_type)
        elif t == "SYS_STATUS":
            state["prearm"] = bool(m.onboard_control_sensors_health & apm.MAV_SYS_STATUS_PREARM_CHECK)
        return hb

    @staticmethod
    def _missing(state: _ReadyState, texts: list[str]) -> str:
        parts = []
        ekf = state["ekf"]
        if ekf is None:
            parts.append("no EKF_STATUS_REPORT")
        elif ekf & EKF_READY_FLAGS != EKF_READY_FLAGS or ekf & EKF_BAD_FLAGS:
            parts.append(f"EKF not using GPS (flags {ekf:#x})")
        if (state["fix"] or 0) < 3:
            parts.append(f"GPS fix {state['fix']}")
        if not state["prearm"]:
            pre = [t for t in texts if t.startswith("PreArm")]
            parts.append("pre-arm checks failing" + (f" ({pre[-1]})" if pre else ""))
        return ", ".join(parts) or "unknown"

    def set_parameters(self, values: Mapping[str, float], timeout_s: float = 10.0) -> dict[str, float]:
        """Set ArduPilot parameters at run time (PARAM_SET on SERIAL1) and check each PARAM_VALUE.

        For what must change after start-up, e.g. ``SIM_SPEEDUP`` (start fast, fly at the
        companion's pace). Returns name -> the value ArduPilot reports.

        Raises:
            ArduPilotError: no connection, or a parameter not confirmed with its value within
                ``timeout_s`` (the message names it).
        """
        if self.proc is None:
            raise RuntimeError("ArduPilotSitl.start() first")
        t0 = time.monotonic()
        link = self._connect(t0 + timeout_s)
        got: dict[str, float] = {}
        try:
            for name, value in values.items():
                sent = -1.0
                while name not in got:
                    self._check_alive()
                    now = time.monotonic()
                    if now > t0 + timeout_s:
                        raise ArduPilotError(f"ArduPilot SITL did not confirm parameter {name} = {value:g} within "
                                             f"{timeout_s:g} s")
                    if now - sent > 1.0:
                        link.send(link.mav.param_set_encode(1, 1, name.encode(), float(value),
                                                            apm.MAV_PARAM_TYPE_REAL32))
                        sent = now
                    try:
                        msgs = link.recv(0.2)
                    except (ConnectionError, OSError) as exc:
                        raise ArduPilotError(f"ArduPilot SITL MAVLink on 127.0.0.1:{self.monitor_port}: "
                                             f"{exc}") from None
                    for m in msgs:
                        if m.get_type() == "PARAM_VALUE":
                            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
                            if (pid.rstrip("\x00") == name
                                    and abs(m.param_value - float(value)) <= 1e-6 * max(1.0, abs(value))):
                                got[name] = float(m.param_value)
        finally:
            link.close()
        return got

    def _connect(self, deadline: float) -> _Mavlink:
        last = None
        while time.monotonic() < deadline:
            self._check_alive()
            try:
                sock = socket.create_connection(("127.0.0.1", self.monitor_port), timeout=1.0)
                return _Mavlink(sock)
            except OSError as exc:
                last = exc
                time.sleep(0.1)
        raise ArduPilotError(f"ArduPilot SITL MAVLink port 127.0.0.1:{self.monitor_port} did not accept a connection "
                             f"({last.strerror if last else 'timeout'}; is the physics answering on udp "
                             f"127.0.0.1:{self.json_port}?)")

    def stop(self, grace_s: float = 3.0) -> int | None:
        """SIGTERM, then SIGKILL after ``grace_s`` (SITL ignores SIGTERM while it waits for the
        physics), to SITL's own process group only; releases the instance lock. Idempotent;
        returns the exit code (negative: the signal that ended it)."""
        p = self.proc
        if p is not None and p.poll() is None:
            # SITL runs in its own session (start_new_session): its process group is ours
            try:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.killed = True
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10.0)
            except ProcessLookupError:
                p.wait(timeout=10.0)
        if p is not None:
            self.returncode = p.returncode
        if self._out is not None:
            self._out.close()
            self._out = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        return self.returncode

    def __enter__(self) -> ArduPilotSitl:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
