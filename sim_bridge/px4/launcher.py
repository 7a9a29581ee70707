"""Running real PX4 SITL from the project: find a build, start ``bin/px4`` as an Iris, wait, stop.

Usage (the simulator, ``sim-bridge --px4``, runs separately and listens on
``sitl.ports.sim_tcp``; in lockstep PX4 does not boot before it gets sensor data)::

    from sim_bridge.px4.launcher import Px4Sitl, find_px4_builds, select_build

    build = select_build(find_px4_builds(os.environ["SANM_PX4_SITL"]), version="1.13", lockstep=True)
    with Px4Sitl(build, run_dir=tmp) as sitl:        # picks a free instance N; start() in __enter__
        ...                                          # start sim-bridge --px4 --px4-port sitl.ports.sim_tcp
        sitl.wait_ready(timeout_s=60)                # valid local position and home, params checked
        sitl.ports.offboard_remote                   # 14540 + N: PX4 sends its offboard link here
    # stop(): SIGTERM, SIGKILL after a grace

**Builds.** A build is a folder with ``bin/px4`` and ``etc/`` (ROMFS): a user's own
``build/px4_sitl_default`` after ``make px4_sitl_default``, or one of the project's
tarballs unpacked. :func:`find_px4_builds` takes a build folder, a tarball (``.tar.gz``,
``.tgz``; unpacked once into a cache under the system temporary folder), a folder holding
several of either (also a PX4 checkout: its ``build/*``), or several of these separated by
``os.pathsep``. :func:`inspect_build` detects, in this order of evidence:

* version: the firmware tag PX4 compiles into ``bin/px4`` (the string ``vX.Y.Z[-...]`` stored
  next to the OS name, what PX4's ``ver all`` prints); else ``vX.Y.Z`` in the tarball or
  folder name; else unknown (None);
* lockstep: the lockstep scheduler's symbols in ``bin/px4`` (``px4_lockstep_progress``: only
  a lockstep build links it); else ``nolockstep`` in the tarball or folder name;
* how it starts (:attr:`Px4Build.new_style`): v1.14 and later (or, version unknown, an
  ``etc/init.d-posix/airframes/10016_none_iris``) take the airframe from
  ``PX4_SYS_AUTOSTART=10016`` with ``PX4_SIM_MODEL=none_iris``; v1.13 and earlier (an
  ``10016_iris`` airframe) from ``PX4_SIM_MODEL=iris`` with ``-s etc/init.d-posix/rcS``.

**Instances and ports.** PX4 instance N (``bin/px4 -i N``) connects to its simulator on TCP
4560+N and binds UDP 18570+N (GCS link, sending to 14550), 14580+N (offboard/API link,
sending to 14540+N until a client speaks to it), 14280+N (payload link, sending to
14030+N) and 13030+N (gimbal link); its MAV_SYS_ID is N+1 (:class:`Px4Ports`). When no
instance is given, :class:`Px4Sitl` takes the lowest N in 0..9 whose TCP port and UDP ports
are free at that moment and holds an exclusive lock file for N (``sanm-px4-instance-N.lock``
in the temporary folder) for its lifetime, so runs started through this module never
collide; ports used by programs not using it are seen by the bind test.

**Parameters.** Written to ``px4-rc.params`` in the run folder, which PX4's startup script
sources from ``PATH`` ("user defined params for instances"), so they are in place before
commander starts. :data:`DEFAULT_PARAMS` says which and why; ``docs/px4.md`` too.

**Readiness.** :meth:`Px4Sitl.wait_ready` talks to PX4 on the *payload* link (UDP 14280+N;
the first sender becomes that link's partner), so the GCS link (14550) and the
offboard link (14540+N) stay free for ground stations and companion computers. Ready:
LOCAL_POSITION_NED and HOME_POSITION received (PX4 streams the local position only
while it is valid), and every parameter set reads back with the value written.

**Stopping.** :meth:`Px4Sitl.stop` sends SIGTERM to the PX4 process it started, waits a
grace, then SIGKILL to its process group (PX4 was started in a session of its own);
nothing is ever signalled by name.
"""

from __future__ import annotations

import errno
import fcntl
import math
import os
import re
import select as _select
import shutil
import signal
import socket
import struct
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from sim_bridge.px4.stream import StreamParser

__all__ = [
    "Px4Build", "Px4Ports", "Px4Sitl", "Px4BuildError", "Px4StartError", "DEFAULT_PARAMS",
    "find_px4_builds", "inspect_build", "select_build", "parse_version", "unpack_tarball",
    "instance_is_free", "loss_timeout_params", "MAX_INSTANCE",
]

MAX_INSTANCE = 9
"""Highest instance chosen automatically: above 9 PX4 sends every offboard link to 14549."""

DEFAULT_PARAMS: Mapping[str, tuple[float, str]] = {
    "COM_RC_IN_MODE": (4, "no RC transmitter and no joystick exist: 'stick input disabled', "
                          "else arming is denied with 'manual control lost'"),
    "NAV_RCL_ACT": (0, "no RC-loss failsafe action (there is no RC to lose)"),
    "COM_RCL_EXCEPT": (7, "ignore RC loss in mission, hold and offboard (bits 0-2)"),
    "NAV_DLL_ACT": (0, "no data-link-loss action: a ground station is optional, and in fast lockstep "
                       "a wall-clock heartbeat is rare in simulation time"),
}
"""Parameters a simulator-only, RC-less vehicle needs: name -> (value, why)."""

_BINARY_VERSION = re.compile(rb"\x00(v(\d+)\.(\d+)\.(\d+)[0-9A-Za-z.+_-]*)\x00(?:Linux|Darwin|NuttX|QURT|Windows)\x00")
_NAME_VERSION = re.compile(r"v?(\d+)\.(\d+)\.(\d+)")
_TARBALL_SUFFIXES = (".tar.gz", ".tgz", ".tar")
_PARAM_FAIL = "sanm-launcher: param set failed:"


class Px4BuildError(ValueError):
    """A PX4 path that is missing, unreadable or holds no usable SITL build (one-line message)."""


class Px4StartError(RuntimeError):
    """PX4 did not start, exited, or was not ready in time (one-line message; see ``px4.log``)."""


# ============================================================================ builds
@dataclass(frozen=True)
class Px4Build:
    """One PX4 SITL build.

    Attributes:
        root: folder with ``bin/px4`` and ``etc/``.
        version: (major, minor, patch) or None if unknown.
        version_text: the tag as found (e.g. ``"v1.13.3-dirty"``), "" if unknown.
        lockstep: True for a lockstep build, False for nolockstep, None if unknown.
        source: what it was found from (the folder, or the tarball).
        version_evidence, lockstep_evidence: where each came from (``"binary"``, ``"name"``, ``""``).
    """

    root: Path
    version: tuple[int, int, int] | None
    version_text: str
    lockstep: bool | None
    source: Path
    version_evidence: str = ""
    lockstep_evidence: str = ""

    @property
    def px4(self) -> Path:
        """The executable."""
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        """The ROMFS folder."""
        return self.root / "etc"

    @property
    def new_style(self) -> bool:
        """True if the airframe comes from ``PX4_SYS_AUTOSTART`` (v1.14+), False for ``PX4_SIM_MODEL=iris``."""
        if self.version is not None:
            return self.version >= (1, 14, 0)
        return (self.etc / "init.d-posix" / "airframes" / "10016_none_iris").exists()

    def matches(self, version: str | Sequence[int] | None = None, lockstep: bool | None = None) -> bool:
        """True if the build has ``version`` (a prefix: ``"1.13"`` matches 1.13.3) and ``lockstep``."""
        if lockstep is not None and self.lockstep is not lockstep:
            return False
        if version is not None:
            want = parse_version(version) if isinstance(version, str) else tuple(int(v) for v in version)
            if self.version is None or tuple(self.version[:len(want)]) != tuple(want):
                return False
        return True

    def describe(self) -> str:
        """One line: version, lockstep, where."""
        v = self.version_text or "unknown version"
        ls = {True: "lockstep", False: "nolockstep", None: "lockstep unknown"}[self.lockstep]
        return f"PX4 {v} ({ls}) at {self.root}" + (f" from {self.source}" if self.source != self.root else "")


def parse_version(text: str) -> tuple[int, ...]:
    """``"1.13"`` -> (1, 13); ``"v1.15.4"`` -> (1, 15, 4). ValueError on anything else."""
    m = re.fullmatch(r"v?(\d+)(?:\.(\d+))?(?:\.(\d+))?", str(text).strip())
    if not m:
        raise ValueError(f"PX4 version {text!r}: expected MAJOR[.MINOR[.PATCH]], e.g. 1.13 or 1.15.4")
    return tuple(int(g) for g in m.groups() if g is not None)


def _is_build(p: Path) -> bool:
    return (p / "bin" / "px4").is_file() and (p / "etc").is_dir()


def inspect_build(root: str | os.PathLike, source: str | os.PathLike | None = None) -> Px4Build:
    """Inspect a build folder (see the module docstring for the evidence used).

    Raises:
        Px4BuildError: no ``bin/px4`` or no ``etc/`` in ``root``.
    """
    root = Path(root)
    src = Path(source) if source is not None else root
    if not root.exists():
        raise Px4BuildError(f"PX4 build {root}: no such folder")
    if not (root / "bin" / "px4").is_file():
        raise Px4BuildError(f"PX4 build {root}: no bin/px4 (expected a PX4 SITL build folder, "
                            "e.g. build/px4_sitl_default, or a tarball)")
    if not (root / "etc").is_dir():
        raise Px4BuildError(f"PX4 build {root}: no etc/ folder (ROMFS) next to bin/")
    try:
        data = (root / "bin" / "px4").read_bytes()
    except OSError as exc:
        raise Px4BuildError(f"PX4 build {root}: cannot read bin/px4: {exc.strerror}") from None
    names = f"{src.name} {root.name}"
    version, text, v_ev = None, "", ""
    m = _BINARY_VERSION.search(data)
    if m:
        version, text, v_ev = (int(m.group(2)), int(m.group(3)), int(m.group(4))), m.group(1).decode(), "binary"
    else:
        mn = _NAME_VERSION.search(names)
        if mn:
            version = (int(mn.group(1)), int(mn.group(2)), int(mn.group(3)))
            text, v_ev = f"v{version[0]}.{version[1]}.{version[2]}", "name"
    if b"px4_lockstep_progress" in data or b"lockstep_scheduler" in data or b"px4_lockstep" in data:
        lockstep, l_ev = True, "binary"
    elif data.startswith(b"\x7fELF") and len(data) > 100_000:
        lockstep, l_ev = False, "binary"
    elif "nolockstep" in names:
        lockstep, l_ev = False, "name"
    else:
        lockstep, l_ev = None, ""
    return Px4Build(root.resolve(), version, text, lockstep, src.resolve(), v_ev, l_ev)


def _cache_root() -> Path:
    return Path(tempfile.gettempdir()) / f"sanm-px4-cache-{os.getuid()}"


def unpack_tarball(tarball: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Path:
    """Unpack a PX4 SITL tarball once; return the build folder inside it.

    The cache entry is keyed by the tarball's name, size and modification time and is
    created atomically (unpacked into a temporary folder, then renamed), so parallel
    callers share one copy. Member paths that would leave the folder are refused.

    Raises:
        Px4BuildError: missing, unreadable or not a tar archive, or no build inside.
    """
    tb = Path(tarball)
    try:
        st = tb.stat()
    except FileNotFoundError:
        raise Px4BuildError(f"PX4 tarball {tb}: no such file") from None
    except OSError as exc:
        raise Px4BuildError(f"PX4 tarball {tb}: {exc.strerror}") from None
    base = Path(cache_dir) if cache_dir is not None else _cache_root()
    name = tb.name
    for suf in _TARBALL_SUFFIXES:
        if name.endswith(suf):
            name = name[: -len(suf)]
            break
    dest = base / f"{name}-{st.st_size}-{st.st_mtime_ns}"
    if not dest.exists():
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=base))
        try:
            try:
                with tarfile.open(tb) as tar:
                    for mem in tar.getmembers():
                        target = (tmp / mem.name).resolve()
                        if not str(target).startswith(str(tmp.resolve()) + os.sep) and target != tmp.resolve():
                            raise Px4BuildError(f"PX4 tarball {tb}: member {mem.name!r} leaves the folder")
                    if hasattr(tarfile, "data_filter"):
                        tar.extractall(tmp, filter="data")
                    else:  # pragma: no cover - Python without extraction filters
                        tar.extractall(tmp)
            except (tarfile.TarError, EOFError, OSError) as exc:
                raise Px4BuildError(f"PX4 tarball {tb}: not a readable tar archive ({exc})") from None
            try:
                os.rename(tmp, dest)
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    roots = [dest] if _is_build(dest) else sorted(p for p in dest.iterdir() if p.is_dir() and _is_build(p))
    if not roots:
        raise Px4BuildError(f"PX4 tarball {tb}: holds no folder with bin/px4 and etc/")
    return roots[0]


def _is_tarball(p: Path) -> bool:
    return p.is_file() and p.name.endswith(_TARBALL_SUFFIXES)


def find_px4_builds(spec: str | os.PathLike | None, cache_dir: str | os.PathLike | None = None) -> list[Px4Build]:
    """Every PX4 SITL build that ``spec`` names (see the module docstring); [] for None or "".

    Raises:
        Px4BuildError: a path that does not exist, or a named file/folder that holds no
            build (one line naming it). A folder of several that holds none also raises.
    """
    if spec is None or str(spec).strip() == "":
        return []
    out: list[Px4Build] = []
    for part in str(spec).split(os.pathsep):
        part = part.strip()
        if not part:
            continue
        p = Path(part).expanduser()
        if not p.exists():
            raise Px4BuildError(f"PX4 SITL path {p}: no such file or folder")
        if _is_tarball(p):
            out.append(inspect_build(unpack_tarball(p, cache_dir), p))
        elif p.is_dir() and _is_build(p):
            out.append(inspect_build(p))
        elif p.is_dir():
            found = []
            kids = sorted(p.iterdir())
            if (p / "build").is_dir():
                kids += sorted((p / "build").iterdir())
            for k in kids:
                if _is_tarball(k):
                    found.append(inspect_build(unpack_tarball(k, cache_dir), k))
                elif k.is_dir() and _is_build(k):
                    found.append(inspect_build(k))
            if not found:
                raise Px4BuildError(f"PX4 SITL path {p}: holds no PX4 build (bin/px4 + etc/) or tarball")
            out.extend(found)
        else:
            raise Px4BuildError(f"PX4 SITL path {p}: neither a build folder nor a .tar.gz tarball")
    return out


def select_build(builds: Iterable[Px4Build], version: str | None = None,
                 lockstep: bool | None = None) -> Px4Build | None:
    """The first build matching ``version`` (prefix) and ``lockstep``; None if there is none."""
    for b in builds:
        if b.matches(version, lockstep):
            return b
    return None


# ============================================================================ ports
@dataclass(frozen=True)
class Px4Ports:
    """The ports of PX4 SITL instance N (all on 127.0.0.1).

    Attributes:
        instance: N.
        sysid: PX4's MAV_SYS_ID (N + 1).
        sim_tcp: TCP port PX4 connects to (its simulator listens there): 4560 + N.
        offboard_local: UDP port PX4 binds for its offboard/API link (14580 + N); send here.
        offboard_remote: where PX4 sends that link until a client speaks (14540 + N; MAVSDK's
            and the companion's ``udpin:`` port).
        gcs_local: UDP port of the GCS link (18570 + N).
        gcs_remote: where the GCS link sends (14550, the same for every instance).
        payload_local, payload_remote: the payload link (14280 + N, 14030 + N).
        gimbal_local: the gimbal link (13030 + N).
    """

    instance: int
    sysid: int
    sim_tcp: int
    offboard_local: int
    offboard_remote: int
    gcs_local: int
    gcs_remote: int
    payload_local: int
    payload_remote: int
    gimbal_local: int

    @classmethod
    def for_instance(cls, n: int, sim_tcp: int | None = None) -> Px4Ports:
        """The ports PX4's startup scripts give instance ``n`` (``sim_tcp`` overrides 4560 + n)."""
        n = int(n)
        if not 0 <= n <= 255:
            raise ValueError(f"PX4 instance {n} out of range 0..255")
        return cls(n, n + 1, 4560 + n if sim_tcp is None else int(sim_tcp), 14580 + n,
                   14540 + n if n <= 9 else 14549, 18570 + n, 14550, 14280 + n, 14030 + n, 13030 + n)

    @property
    def udp_bound_by_px4(self) -> tuple[int, ...]:
        """UDP ports PX4 binds."""
        return (self.offboard_local, self.gcs_local, self.payload_local, self.gimbal_local)


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _tcp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def instance_is_free(ports: Px4Ports, offboard_remote: bool = True) -> bool:
    """True if PX4's UDP ports, the simulator TCP port and (``offboard_remote``) the port PX4
    sends its offboard link to all bind now."""
    udp = ports.udp_bound_by_px4 + ((ports.offboard_remote,) if offboard_remote else ())
    return all(_udp_free(p) for p in udp) and _tcp_free(ports.sim_tcp)


class _InstanceLock:
    """An exclusive lock file for one instance number (released on close)."""

    def __init__(self, n: int, lock_dir: Path):
        self.n = n
        self.path = lock_dir / f"sanm-px4-instance-{n}.lock"
        self.fd: int | None = None

    def acquire(self) -> bool:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        self.fd = fd
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        return True

    def release(self) -> None:
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None


def loss_timeout_params(speed_factor: float) -> dict[str, float]:
    """What PX4's startup script derives from ``PX4_SIM_SPEED_FACTOR`` (f): link-loss timeouts x f.

    COM_DL_LOSS_T = 10 f, COM_RC_LOSS_T = 0.5 f, COM_OF_LOSS_T = 0.5 f, COM_OBC_LOSS_T = 5 f
    (seconds of PX4's clock): external inputs that arrive at wall-clock rates are f times
    rarer in simulation time when the simulation runs f times faster than real time.
    """
    f = float(speed_factor)
    if not f > 0 or math.isinf(f):
        raise ValueError(f"speed factor must be a positive number, got {speed_factor!r}")
    # COM_DL_LOSS_T is an integer parameter (s): rounded up
    return {"COM_DL_LOSS_T": float(math.ceil(10.0 * f)), "COM_RC_LOSS_T": 0.5 * f, "COM_OF_LOSS_T": 0.5 * f,
            "COM_OBC_LOSS_T": 5.0 * f}


# ============================================================================ running
def _fmt_param(name: str, value: float) -> str:
    if float(value).is_integer() and abs(value) < 2 ** 31:
        return str(int(value))
    return repr(float(value))


@dataclass
class _Reader:
    """A UDP MAVLink socket talking to one PX4 link (the launcher's readiness checks)."""

    port: int
    sysid: int
    sock: socket.socket | None = None
    seen: dict = field(default_factory=dict)
    texts: list = field(default_factory=list)
    params: dict = field(default_factory=dict)

    first_lpos_ms: int | None = None

    def open(self) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink.dialects.v20 import common as mavlink

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        self.sock = s
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self._parser_cls = StreamParser

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def send(self, msg) -> None:
        sock = self.sock
        assert sock is not None     # open() made it
        try:
            sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.port))
        except OSError:
            pass

    def heartbeat(self) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                            mavlink.MAV_STATE_ACTIVE))

    def request_param(self, name: str) -> None:
        self.send(self.mav.param_request_read_encode(self.sysid, 1, name.encode(), -1))

    def poll(self, timeout_s: float) -> None:
        sock = self.sock
        assert sock is not None     # open() made it
        r, _, _ = _select.select([sock], [], [], max(0.0, timeout_s))
        if not r:
            return
        for _ in range(256):
            try:
                data, _addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            for m in self._parser_cls().feed(data):
                if m.get_srcSystem() != self.sysid:
                    continue
                t = m.get_type()
                self.seen[t] = self.seen.get(t, 0) + 1
                if t == "STATUSTEXT":
                    self.texts.append(m.text)
                elif t == "LOCAL_POSITION_NED" and self.first_lpos_ms is None:
                    self.first_lpos_ms = int(m.time_boot_ms)
                elif t == "PARAM_VALUE":
                    name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
                    name = name.rstrip("\x00")
                    v = float(m.param_value)
                    if int(m.param_type) in (5, 6, 1, 2, 3, 4):     # INT32/UINT32/(U)INT8/16: bytewise in the float
                        v = float(struct.unpack("<i", struct.pack("<f", v))[0])
                    self.params[name] = v


def _wait_exit_unreaped(pid: int, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for process ``pid`` (our child) to exit, leaving it unreaped."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT | os.WNOHANG)
        except ChildProcessError:
            return True
        if info is not None:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


class Px4Sitl:
    """One PX4 SITL process (an Iris), its run folder, its instance and ports.

    Args:
        build: the :class:`Px4Build` to run.
        run_dir: fresh folder for PX4's files (eeprom/parameters, dataman, log/, px4.log);
            created if missing; None: a new temporary folder. Must not hold an earlier run
            (``eeprom``/``parameters.bson`` there would restore old parameters): refused.
        instance: PX4 instance N (None: the lowest free one in 0..9, locked, see module doc;
            a number given here only needs PX4's own ports free, so a companion or MAVSDK may
            already listen on 14540 + N).
        sim_port: TCP port PX4 connects to; None: 4560 + N (PX4's own). Another port is
            set by a ``px4-rc.simulator`` in the run folder that runs the build's own script
            with that port.
        params: extra parameters ``{name: value}``, applied after :data:`DEFAULT_PARAMS`
            (which they may override).
        speed_factor: simulated seconds per wall second the run is expected to go at; sets
            :func:`loss_timeout_params` (None: PX4's defaults, for real time).
        ulog: False sets SDLOG_MODE = -1 (no ULog: saves 4-12 MB and some CPU per run).
        env: extra environment variables for PX4.

    No I/O before :meth:`start`. Use as a context manager to always stop PX4.
    """

    def __init__(self, build: Px4Build, run_dir: str | os.PathLike | None = None, instance: int | None = None,
                 sim_port: int | None = None, params: Mapping[str, float] | None = None,
                 speed_factor: float | None = None, ulog: bool = True, env: Mapping[str, str] | None = None):
        if not isinstance(build, Px4Build):
            raise TypeError(f"build must be a Px4Build (from find_px4_builds), got {type(build).__name__}")
        if instance is not None and not 0 <= int(instance) <= 255:
            raise ValueError(f"PX4 instance {instance} out of range 0..255")
        if sim_port is not None and not 1 <= int(sim_port) <= 65535:
            raise ValueError(f"sim_port {sim_port} out of range")
        self.build = build
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self._want_instance = None if instance is None else int(instance)
        self._want_sim_port = None if sim_port is None else int(sim_port)
        p = {k: float(v) for k, (v, _) in DEFAULT_PARAMS.items()}
        if speed_factor is not None:
            p.update(loss_timeout_params(speed_factor))
        if not ulog:
            p["SDLOG_MODE"] = -1.0
        for k, v in (params or {}).items():
            if not re.fullmatch(r"[A-Z0-9_]{1,16}", str(k)):
                raise ValueError(f"PX4 parameter name {k!r}: expected up to 16 of A-Z 0-9 _")
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"PX4 parameter {k}: value must be finite, got {v!r}")
            p[str(k)] = v
        self.params: dict[str, float] = p
        self.env = dict(env or {})
        self.proc: subprocess.Popen | None = None
        self.ports: Px4Ports | None = None
        self._lock: _InstanceLock | None = None
        self._log_fh: BinaryIO | None = None   # PX4's output file while it runs
        self.log_path: Path | None = None
        self.ready_info: dict = {}
        self._reader: _Reader | None = None

    # ------------------------------------------------------------------ start
    @property
    def instance(self) -> int | None:
        """The instance N (after :meth:`start`)."""
        return None if self.ports is None else self.ports.instance

    def _choose_instance(self) -> None:
        lock_dir = Path(tempfile.gettempdir())
        candidates = [self._want_instance] if self._want_instance is not None else range(0, MAX_INSTANCE + 1)
        for n in candidates:
            ports = Px4Ports.for_instance(n, self._want_sim_port)
            lock = _InstanceLock(n, lock_dir)
            if not lock.acquire():
                continue
            # an instance asked for by number may have its companion already listening on 14540 + N
            if instance_is_free(ports, offboard_remote=self._want_instance is None):
                self._lock, self.ports = lock, ports
                return
            lock.release()
        if self._want_instance is not None:
            raise Px4StartError(f"PX4 instance {self._want_instance}: its ports are in use "
                                f"(TCP {Px4Ports.for_instance(self._want_instance, self._want_sim_port).sim_tcp}, "
                                "UDP 14580+N, 18570+N, 14280+N, 13030+N) or another run holds it")
        raise Px4StartError(f"no free PX4 instance in 0..{MAX_INSTANCE}: every one has a port in use or is locked")

    def _write_run_files(self) -> None:
        d, ports = self.run_dir, self.ports
        assert d is not None and ports is not None      # start() made the folder and chose the instance
        lines = ["#!/bin/sh", "# written by sim_bridge.px4.launcher: parameters of a simulator-only vehicle"]
        lines.append("# a failing 'param set' (no such parameter in this build) must not end PX4's startup")
        lines.append("# script (v1.13's runs with set -e); wait_ready() reports the marker line instead")
        for k, v in self.params.items():
            why = DEFAULT_PARAMS[k][1] if k in DEFAULT_PARAMS else ""
            lines.append(f"param set {k} {_fmt_param(k, v)} || echo \"{_PARAM_FAIL} {k}\""
                         + (f"  # {why}" if why else ""))
        (d / "px4-rc.params").write_text("\n".join(lines) + "\n")
        if ports.sim_tcp != 4560 + ports.instance:
            orig = self.build.etc / "init.d-posix" / "px4-rc.simulator"
            text = orig.read_text()
            pat = "simulator_tcp_port=$((4560+px4_instance))"
            if pat not in text:
                raise Px4StartError(f"cannot move PX4's simulator port: {orig} has no '{pat}' line")
            (d / "px4-rc.simulator").write_text(text.replace(pat, f"simulator_tcp_port={ports.sim_tcp}"))

    def command(self) -> tuple[list[str], dict[str, str]]:
        """The command line and the environment additions that start this build as an Iris."""
        assert self.ports is not None, "start() chooses the instance"
        b = self.build
        argv = [str(b.px4), "-i", str(self.ports.instance), "-d", str(b.etc)]
        env: dict[str, str] = {}
        if b.new_style:
            env.update(PX4_SYS_AUTOSTART="10016", PX4_SIM_MODEL="none_iris")
        else:
            env.update(PX4_SIM_MODEL="iris")
            argv += ["-s", "etc/init.d-posix/rcS"]
        return argv, env

    def start(self) -> Px4Sitl:
        """Choose the instance, prepare the run folder, start ``bin/px4`` (does not wait).

        Raises:
            Px4BuildError: the build's executable is missing or not executable.
            Px4StartError: no free instance, a used run folder, or PX4 could not be started.
        """
        if self.proc is not None:
            raise Px4StartError("PX4 already started")
        b = self.build
        if not b.px4.is_file():
            raise Px4BuildError(f"PX4 build {b.root}: no bin/px4")
        if not os.access(b.px4, os.X_OK):
            raise Px4BuildError(f"PX4 build {b.root}: bin/px4 is not executable")
        if self.run_dir is None:
            self.run_dir = Path(tempfile.mkdtemp(prefix="sanm-px4-run-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("eeprom", "parameters.bson", "parameters_backup.bson", "dataman"):
            if (self.run_dir / stale).exists():
                raise Px4StartError(f"run folder {self.run_dir} holds an earlier PX4 run ({stale}); "
                                    "give a fresh folder")
        self._choose_instance()
        try:
            self._write_run_files()
            argv, env_add = self.command()
            env = dict(os.environ)
            env.update(env_add)
            env.update(self.env)
            env["PATH"] = f"{self.run_dir}{os.pathsep}{env.get('PATH', '/usr/bin:/bin')}"
            self.log_path = self.run_dir / "px4.log"
            self._log_fh = open(self.log_path, "wb")  # noqa: SIM115  the log of the PX4 run; closed in stop()
            try:
                self.proc = subprocess.Popen(argv, cwd=self.run_dir, env=env, stdin=subprocess.DEVNULL,
                                             stdout=self._log_fh, stderr=subprocess.STDOUT, start_new_session=True)
            except OSError as exc:
                raise Px4StartError(f"cannot start {b.px4}: {exc.strerror or exc}") from None
        except BaseException:
            self._release()
            raise
        return self

    # ------------------------------------------------------------------ state
    def running(self) -> bool:
        """True while the PX4 process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, n: int = 5) -> list[str]:
        """The last ``n`` non-empty lines PX4 printed."""
        if self.log_path is None or not self.log_path.exists():
            return []
        lines = [ln.strip() for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        return lines[-n:]

    def log_text(self) -> str:
        """Everything PX4 printed so far."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout_s: float = 60.0, check_params: bool = True) -> dict:
        """Wait until PX4 reports a valid local position and a home position (and the params read back).

        Talks to PX4 on its payload link (see module docstring); needs the simulator running.

        Returns:
            dict: ``t_wall_s`` (wall seconds waited), ``time_boot_ms`` (PX4's clock at the
            first LOCAL_POSITION_NED), ``params`` (read back), ``statustexts``.

        Raises:
            Px4StartError: PX4 exited, or not ready within ``timeout_s`` (says what was missing).
        """
        if self.proc is None:
            raise Px4StartError("wait_ready() before start()")
        r = self._payload_link()
        t0 = time.monotonic()
        next_hb = 0.0
        next_req = 0.0
        while True:
            now = time.monotonic()
            if not self.running():
                tail = " | ".join(self.log_tail(3))
                raise Px4StartError(f"PX4 exited with code {self.proc.returncode} before it was ready "
                                    f"(see {self.log_path}): {tail}")
            log = self.log_text()
            failed = [ln.split(_PARAM_FAIL, 1)[1].strip() for ln in log.splitlines() if _PARAM_FAIL in ln]
            failed += [n for n in re.findall(r"Parameter (\w+) not found", log) if n in self.params]
            if failed:
                raise Px4StartError(f"PX4 {self.build.version_text or ''} refused parameter {failed[0]} "
                                    f"(no such parameter in this build? see {self.log_path})")
            pos_ok = r.seen.get("LOCAL_POSITION_NED", 0) > 0 and r.seen.get("HOME_POSITION", 0) > 0
            missing = [k for k, v in self.params.items() if k not in r.params] if check_params else []
            wrong = [k for k, v in self.params.items()
                     if k in r.params and abs(r.params[k] - v) > 1e-4 * max(1.0, abs(v))] if check_params else []
            if wrong:
                k = wrong[0]
                raise Px4StartError(f"PX4 parameter {k} reads {r.params[k]:g}, expected {self.params[k]:g} "
                                    f"(px4-rc.params not applied?)")
            if pos_ok and not missing:
                self.ready_info = {"t_wall_s": now - t0, "time_boot_ms": r.first_lpos_ms,
                                   "params": {k: r.params[k] for k in self.params if k in r.params},
                                   "statustexts": list(r.texts)}
                return self.ready_info
            if now - t0 > timeout_s:
                what = []
                if not r.seen:
                    what.append("no MAVLink from PX4 on its payload link (is the simulator running?)")
                else:
                    if not r.seen.get("LOCAL_POSITION_NED"):
                        what.append("no valid local position")
                    if not r.seen.get("HOME_POSITION"):
                        what.append("no home position")
                    if missing:
                        what.append(f"parameter {missing[0]} not read back")
                raise Px4StartError(f"PX4 instance {self.instance} not ready after {timeout_s:g} s: "
                                    + "; ".join(what))
            if now >= next_hb:
                r.heartbeat()
                next_hb = now + 0.5
            if check_params and missing and now >= next_req and r.seen:
                for k in missing[:8]:
                    r.request_param(k)
                next_req = now + 0.5
            r.poll(0.05)

    def _payload_link(self) -> _Reader:
        # PX4 keeps the first address that speaks to a UDP link as its partner: one socket
        # for the lifetime of this run, so later requests are still answered
        if self._reader is None:
            assert self.ports is not None   # start() chose the instance (the callers check proc)
            self._reader = _Reader(self.ports.payload_local, self.ports.sysid)
            self._reader.open()
        return self._reader

    def param(self, name: str, timeout_s: float = 5.0) -> float:
        """PX4's current value of parameter ``name`` (PARAM_REQUEST_READ on the payload link).

        Raises:
            Px4StartError: not started, or no answer within ``timeout_s``.
        """
        if self.proc is None:
            raise Px4StartError("param() before start()")
        r = self._payload_link()
        r.params.pop(name, None)
        end = time.monotonic() + timeout_s
        next_req = 0.0
        while name not in r.params:
            now = time.monotonic()
            if now > end:
                raise Px4StartError(f"PX4 did not report parameter {name} within {timeout_s:g} s")
            if now >= next_req:
                r.heartbeat()
                r.request_param(name)
                next_req = now + 0.5
            r.poll(0.05)
        return r.params[name]

    # ------------------------------------------------------------------ stop
    def stop(self, grace_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL to PX4's process group after ``grace_s``; returns the exit code.

        Idempotent; also releases the instance lock and the log file.
        """
        code = None
        p = self.proc
        if p is not None:
            if p.returncode is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
                _wait_exit_unreaped(p.pid, grace_s)
                # PX4 may ignore SIGTERM while its simulator link is stuck, and its startup
                # shell and px4-* clients share its process group (a session of its own). The
                # leader is not reaped yet, so its id still names only that group: SIGKILL it.
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                try:
                    p.wait(timeout=10.0)
                except subprocess.TimeoutExpired:  # pragma: no cover - a process that survives SIGKILL
                    pass
            code = p.returncode
        self._release()
        return code

    def _release(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> Px4Sitl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
