"""``sim-bridge --px4``: the JSBSim vehicle as PX4 SITL's simulator (PX4's ``simulator_mavlink``).

PX4 SITL is the TCP *client* of its simulator: it keeps connecting to 127.0.0.1:4560+N
until a simulator listens. :class:`Px4Simulator` listens there, accepts PX4, and then
each simulator step (one IMU period, ``[sensors].imu_rate_hz``, 250 Hz by default =
``physics_rate_hz / imu_rate_hz`` JSBSim steps):

1. applies PX4's latest HIL_ACTUATOR_CONTROLS to the rotors
   (:class:`~sim_bridge.px4.actuators.RotorSpeedMap`) and advances the physics one step;
2. sends HIL_GPS (when due), HIL_STATE_QUATERNION (ground truth, at the interval PX4
   asks for with SET_MESSAGE_INTERVAL; PX4 asks for 200 Hz) and last HIL_SENSOR, stamped
   with the simulation time of the new state (``time_usec``; the first step is at one
   IMU period, PX4's clock never sees t = 0);
3. appends the truth to ``--truth-log`` when a record is due.

Time:

* **Lockstep** (PX4's default build; the default here): until PX4's first
  HIL_ACTUATOR_CONTROLS the sensor stream runs at real time, so PX4 can boot (its startup
  script waits for the first HIL_SENSOR, and its modules start in wall time). From then
  on the simulator takes exactly one step per HIL_ACTUATOR_CONTROLS, with the command it
  carries: PX4's clock is the HIL_SENSOR ``time_usec``, and the pair runs as fast as both
  sides compute, capped at ``speed`` x real time (``speed = inf``: no cap).
* **Real time** (``--realtime``, for PX4's ``px4_sitl_nolockstep`` build, whose clock is
  the wall clock): steps are paced by the wall clock at 1 x and never wait for PX4; the
  latest actuator command is held.

The vehicle starts at rest on its landing gear at the scenario's start point. Link
failures raise :class:`Px4LinkError` with a one-line message and an exit code
(``EXIT_*``, documented in docs/px4.md): PX4 closing the connection or going silent
(3), a peer that speaks no MAVLink (4). No I/O happens before :meth:`Px4Simulator.open`.
"""

from __future__ import annotations

import collections
import math
import select
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sanm_companion.config.validate import Table
from sanm_companion.mavlink.fastpath import pack
from sim_bridge.link import codec as bridge_codec
from sim_bridge.link.clock import RealTimePacer
from sim_bridge.px4 import codec as px4_codec
from sim_bridge.px4.actuators import RotorSpeedMap
from sim_bridge.px4.sensors import RateSchedule, SensorModel, SensorSpec, sensors_with_overrides
from sim_bridge.px4.stream import StreamParser
from sim_bridge.sim_setup import SimSetup, load_sim_setup
from sim_bridge.truth_log import TruthLogWriter
from sim_bridge.vehicle import JSBSimQuad

__all__ = ["Px4SimOptions", "Px4Simulator", "Px4LinkError", "EXIT_OK", "EXIT_FAILURE", "EXIT_USAGE",
           "EXIT_LINK_LOST", "EXIT_NOT_PX4", "NOT_MAVLINK_BYTES"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_LINK_LOST = 3
EXIT_NOT_PX4 = 4

NOT_MAVLINK_BYTES = 4096
"""A peer that sends this many bytes before one valid MAVLink packet is not PX4."""

_MSG_ID_HIL_STATE_QUATERNION = 115
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_BOOT_SPEED = 1.0


class Px4LinkError(RuntimeError):
    """The PX4 link failed; ``exit_code`` is the process exit code that reports it."""

    def __init__(self, message: str, exit_code: int = EXIT_LINK_LOST):
        super().__init__(message)
        self.exit_code = int(exit_code)


@dataclass
class Px4SimOptions:
    """Everything ``sim-bridge --px4`` can be told (the CLI fills it; see ``sim-bridge --help``).

    Attributes:
        scenario: scenario file or built-in name (vehicle, disturbances, physics rate, seed,
            start point, ``[sensors]``); None: ``vehicle`` with no disturbance.
        vehicle: vehicle file or built-in name when no scenario is given.
        host, port: where to listen for PX4 (PX4 instance N connects to 4560 + N).
        realtime: wall-clock pacing for nolockstep PX4 builds (see module docstring).
        speed: lockstep: at most this many simulated seconds per wall second (``math.inf``:
            unpaced). Real time: must be 1.
        sensor_overrides: ``(key, value)`` pairs replacing keys of the scenario's ``[sensors]``.
        home: geodetic position of local NED (0, 0, 0).
        truth_log: tlog path for the TRUTH records (None: none).
        truth_log_rate_hz: TRUTH records per simulated second.
        duration_s: stop after this much simulated time (None: until stopped).
        connect_timeout_s: wall seconds to wait for PX4 to connect (None: forever).
        boot_timeout_s: wall seconds from the connection to PX4's first HIL_ACTUATOR_CONTROLS.
        link_timeout_s: wall seconds PX4 may stay silent once it runs.
        rotor_map: PX4 output -> rotor speed.
        log: where one-line notices go (a callable taking a string).
    """

    scenario: str | None = None
    vehicle: str = "iris"
    host: str = "127.0.0.1"
    port: int = 4560
    realtime: bool = False
    speed: float = 1.0
    sensor_overrides: list = field(default_factory=list)
    home: bridge_codec.GeoOrigin = field(default_factory=bridge_codec.GeoOrigin)
    truth_log: str | None = None
    truth_log_rate_hz: float | None = 100.0
    duration_s: float | None = None
    connect_timeout_s: float | None = None
    boot_timeout_s: float = 60.0
    link_timeout_s: float = 10.0
    rotor_map: RotorSpeedMap = field(default_factory=RotorSpeedMap)
    log: Callable[[str], None] = field(default=lambda s: print(s, file=sys.stderr, flush=True))


class Px4Simulator:
    """PX4's simulator: owns the vehicle, the listening socket, PX4's connection and the truth log.

    Attributes:
        stats: counters (see :meth:`stats_report`).
        setup: the :class:`~sim_bridge.sim_setup.SimSetup` flown (after :meth:`open`).
        sensor_spec: the :class:`~sim_bridge.px4.sensors.SensorSpec` used (after :meth:`open`).
    """

    STAT_KEYS = ("steps", "hil_sensor_sent", "hil_gps_sent", "hil_state_sent", "actuator_msgs",
                 "actuator_refused_nonfinite", "actuator_channels_clamped", "lockstep_waits", "rx_other",
                 "realtime_overruns", "truth_records")

    setup: SimSetup                 # the scenario flown; open() makes it
    sensor_spec: SensorSpec         # the sensor models used; open() makes it

    def __init__(self, options: Px4SimOptions):
        o = options
        if o.realtime and o.speed != 1.0:
            raise ValueError("--realtime runs at the wall clock: --speed must be 1 "
                             f"(PX4's nolockstep clock is real time), got {o.speed:g}")
        if not (o.speed > 0):
            raise ValueError(f"--speed must be > 0, got {o.speed!r}")
        if not 0 <= int(o.port) <= 65535:
            raise ValueError(f"--px4-port {o.port} out of range")
        for name in ("boot_timeout_s", "link_timeout_s"):
            if not getattr(o, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(o, name)!r}")
        self.opt = o
        self.stats = {k: 0 for k in self.STAT_KEYS}
        self.vehicle: JSBSimQuad | None = None
        self._listen: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._truth_log: TruthLogWriter | None = None
        self._px4_offsets: collections.deque = collections.deque()   # real time: PX4 clock - sim time, s
        self.parser = StreamParser()
        self.px4_sysid: int | None = None
        self.px4_lockstep_flag: bool | None = None
        self.t_connected_wall: float | None = None
        self.t_first_actuator_wall: float | None = None
        self.t_first_actuator_sim: float | None = None
        self._opened = False

    # ================================================================ lifecycle
    def open(self) -> None:
        """Load the scenario, start JSBSim, bind and listen on the PX4 port, create the truth log.

        Raises:
            sanm_companion.config.validate.ConfigError: a refused scenario, vehicle or
                ``[sensors]`` value (also from ``--sensor``).
            ValueError: inconsistent options (e.g. the IMU rate does not divide the physics rate).
            OSError: the port cannot be bound (in use) or the truth log cannot be created.
        """

        o = self.opt
        setup = load_sim_setup(o.scenario, o.vehicle)
        if setup.scenario is not None:
            raw = Table.load(setup.scenario.path).data.get("sensors", {})
            file = str(setup.scenario.path)
        else:
            raw, file = {}, "--sensor"
        if setup.scenario is None or o.sensor_overrides:
            spec = sensors_with_overrides(raw if isinstance(raw, dict) else {}, o.sensor_overrides,
                                          file if not o.sensor_overrides else f"{file} + --sensor")
        else:
            spec = setup.scenario.sensors
        self.steps_per_imu = spec.check_physics_rate(setup.physics_rate_hz, "sensors.imu_rate_hz")
        self.setup, self.sensor_spec = setup, spec
        home = o.home
        self._geo = lambda x: bridge_codec.ned_to_geodetic(x, home)
        self.sensors = SensorModel(spec, setup.seed, self._geo)
        self.n_rotors = len(setup.vehicle.rotors)
        if self.n_rotors > 16:
            raise ValueError(f"vehicle {setup.vehicle.name!r} has {self.n_rotors} rotors; "
                             "HIL_ACTUATOR_CONTROLS carries 16 channels")
        self.omega_max = float(setup.vehicle.omega_max_rad_s)
        self.imu_period_s = self.steps_per_imu / setup.physics_rate_hz
        self.vehicle = setup.make_vehicle()
        try:
            self.vehicle.start()
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                # a restart may bind the port while an earlier session's connection is in
                # TIME_WAIT on it (the bridge closed first); Linux still refuses a second listener
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((o.host, int(o.port)))
                s.listen(1)
                s.setblocking(False)
            except OSError as exc:
                s.close()
                raise OSError(exc.errno, f"cannot listen on TCP {o.host}:{o.port}: {exc.strerror}") from None
            self._listen = s
            if o.truth_log:
                try:
                    self._truth_log = TruthLogWriter(o.truth_log, o.truth_log_rate_hz).open()
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot create the truth log {o.truth_log}: {exc.strerror}") from None
        except BaseException:
            self.close()
            raise
        from pymavlink.dialects.v20 import common as mavlink

        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)   # PX4 does not check the source
        self.truth = self.vehicle.truth()
        self.u_cmd = [0.0] * self.n_rotors
        self.armed = False
        self._cmd_queue: collections.deque = collections.deque()
        self._state_sched: RateSchedule | None = None   # HIL_STATE_QUATERNION: off until PX4 asks
        self._truth_pending = [self.truth]     # written once PX4's system id is known (see _log_truth)
        self._opened = True

    @property
    def port(self) -> int:
        """The TCP port listened on (after :meth:`open`; useful with port 0)."""
        s = self._listen if self._listen is not None else self._conn
        assert s is not None, "not open"
        return s.getsockname()[1]

    def close(self) -> None:
        """Close PX4's connection, the listening socket, the truth log and JSBSim (idempotent)."""
        for s in (self._conn, self._listen):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._conn = self._listen = None
        if self._truth_log is not None:
            self._flush_truth()
            self._truth_log.close()
            self.stats["truth_records"] = self._truth_log.records
        if self.vehicle is not None:
            self.vehicle.close()
        self._opened = False

    def __enter__(self) -> Px4Simulator:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def t_s(self) -> float:
        """Simulation time of the current state, s."""
        return float(self.truth.t_s)

    # ================================================================ run
    def run(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Accept PX4 and simulate until ``should_stop()``, ``duration_s``, or a link failure.

        Raises:
            Px4LinkError: PX4 did not connect in time, disconnected, went silent, or the
                peer is not a MAVLink simulator link.
        """
        if not self._opened:
            raise RuntimeError("Px4Simulator.open() first")
        if not self._accept(should_stop):
            return
        try:
            self._serve(should_stop)
        finally:
            if self._truth_log is not None:
                self.stats["truth_records"] = self._truth_log.records

    def _accept(self, should_stop) -> bool:
        o = self.opt
        listen = self._listen
        assert listen is not None       # open() made it; run() accepts once
        t0 = time.monotonic()
        while not should_stop():
            if o.connect_timeout_s is not None and time.monotonic() - t0 > o.connect_timeout_s:
                raise Px4LinkError(f"no PX4 connected to TCP {o.host}:{self.port} within "
                                   f"{o.connect_timeout_s:g} s", EXIT_LINK_LOST)
            try:
                r, _, _ = select.select([listen], [], [], 0.1)
            except InterruptedError:
                continue
            if not r:
                continue
            try:
                conn, addr = listen.accept()
            except (BlockingIOError, InterruptedError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(o.link_timeout_s)
            self._conn = conn
            listen.close()               # one PX4 per simulator; frees the port for nobody else to queue on
            self._listen = None
            self.t_connected_wall = time.monotonic()
            o.log(f"sim-bridge: PX4 connected from {addr[0]}:{addr[1]}")
            return True
        return False

    def _serve(self, should_stop) -> None:
        o = self.opt
        conn = self._conn
        assert conn is not None         # _accept() made it
        lockstep = not o.realtime
        pacer = RealTimePacer(_BOOT_SPEED if lockstep else 1.0, max_lag_s=0.1)
        now = time.monotonic()
        pacer.anchor(now, self.t_s)
        stepping_on_actuators = False      # lockstep after PX4's first HIL_ACTUATOR_CONTROLS
        seen_mavlink = False
        last_rx = now
        dt = self.imu_period_s
        while not should_stop():
            if o.duration_s is not None and self.t_s >= o.duration_s - 1e-9:
                return
            wait = self._wait_s(stepping_on_actuators, pacer, dt, time.monotonic())
            try:
                readable, _, _ = select.select([conn], [], [], wait)
            except InterruptedError:
                readable = []
            if readable:
                msgs = self._receive(conn)
                last_rx = time.monotonic()
                if msgs:
                    seen_mavlink = True
                elif not seen_mavlink and self.parser.stats["rx_bytes"] >= NOT_MAVLINK_BYTES:
                    raise Px4LinkError(
                        f"the peer on TCP port {o.port} sent {self.parser.stats['rx_bytes']} bytes and no valid "
                        "MAVLink packet: not PX4's simulator link", EXIT_NOT_PX4)
                for m in msgs:
                    self._handle(m)
                if self._cmd_queue and self.t_first_actuator_wall is None:     # PX4 runs: its first output
                    self.t_first_actuator_wall = time.monotonic()
                    self.t_first_actuator_sim = self.t_s
                    if lockstep:
                        stepping_on_actuators = True
                        if not math.isinf(o.speed):
                            pacer = RealTimePacer(o.speed, max_lag_s=0.1)
                            pacer.anchor(time.monotonic(), self.t_s)
            self._check_link(time.monotonic(), seen_mavlink, last_rx)
            if stepping_on_actuators:
                self._step_on_actuators(conn, pacer, dt)
            else:
                self._step_paced(conn, pacer, dt)
            self.stats["realtime_overruns"] = pacer.overruns

    def _wait_s(self, stepping_on_actuators: bool, pacer: RealTimePacer, dt: float, now: float) -> float:
        """How long to wait for PX4 (s): in lockstep on actuators, until the next step is due
        (none unpaced) if a command waits, else 50 ms; otherwise until the next step, at most 50 ms."""
        if stepping_on_actuators:
            if self._cmd_queue:
                return 0.0 if math.isinf(self.opt.speed) else max(0.0, pacer.deadline(self.t_s + dt) - now)
            return 0.05
        return max(0.0, min(pacer.deadline(self.t_s + dt) - now, 0.05))

    def _check_link(self, now: float, seen_mavlink: bool, last_rx: float) -> None:
        """Raise Px4LinkError if PX4 did not start within the boot timeout, or went silent."""
        o = self.opt
        if self.t_first_actuator_wall is None:
            if self.t_connected_wall is not None and now - self.t_connected_wall > o.boot_timeout_s:
                what = "no valid MAVLink" if not seen_mavlink else "no HIL_ACTUATOR_CONTROLS"
                raise Px4LinkError(f"PX4 connected but sent {what} within {o.boot_timeout_s:g} s "
                                   f"(t = {self.t_s:.3f} s)", EXIT_LINK_LOST if seen_mavlink else EXIT_NOT_PX4)
        elif now - last_rx > o.link_timeout_s:
            raise Px4LinkError(f"PX4 sent nothing for {o.link_timeout_s:g} s (t = {self.t_s:.3f} s)",
                               EXIT_LINK_LOST)

    def _step_on_actuators(self, conn, pacer: RealTimePacer, dt: float) -> None:
        """Lockstep: one step per queued command (at most 64 a pass), paced unless unpaced."""
        n = 0
        while self._cmd_queue and n < 64:
            if not math.isinf(self.opt.speed) and not pacer.behind(time.monotonic(), self.t_s + dt):
                break
            self._apply(self._cmd_queue.popleft())
            self._step_and_send(conn)
            n += 1
        if not self._cmd_queue:
            self.stats["lockstep_waits"] += 1

    def _step_paced(self, conn, pacer: RealTimePacer, dt: float) -> None:
        """Boot phase (lockstep) or real time: wall-clock paced, holding the latest command."""
        if self._cmd_queue:
            while len(self._cmd_queue) > 1:
                self._cmd_queue.popleft()
            self._apply(self._cmd_queue.popleft())
        n = 0
        while n < 25 and pacer.behind(time.monotonic(), self.t_s + dt):
            self._step_and_send(conn)
            n += 1

    # ================================================================ receive
    def _receive(self, conn) -> list:
        try:
            data = conn.recv(65536)
        except (ConnectionResetError, BrokenPipeError) as exc:
            raise Px4LinkError(f"PX4 dropped the simulator connection ({exc.strerror or exc}) "
                               f"at t = {self.t_s:.3f} s", EXIT_LINK_LOST) from None
        except TimeoutError:
            return []
        if not data:
            raise Px4LinkError(f"PX4 closed the simulator connection at t = {self.t_s:.3f} s", EXIT_LINK_LOST)
        return self.parser.feed(data)

    def _handle(self, m) -> None:
        t = m.get_type()
        if self.px4_sysid is None:
            self.px4_sysid = m.get_srcSystem()
            if self._truth_log is not None:
                self._truth_log.set_source(self.px4_sysid, 1)
                if not self.opt.realtime:   # in real time the records also wait for PX4's clock
                    self._flush_truth()
        if t == "HIL_ACTUATOR_CONTROLS":
            self.stats["actuator_msgs"] += 1
            armed, controls, finite, lockstep_flag = px4_codec.decode_actuator_controls(m, self.n_rotors)
            if self.px4_lockstep_flag is None:
                self.px4_lockstep_flag = lockstep_flag
                if lockstep_flag == self.opt.realtime:
                    self.opt.log("sim-bridge: warning: PX4 reports a " + ("lockstep" if lockstep_flag else "nolockstep")
                                 + " build; " + ("drop --realtime" if lockstep_flag else "use --realtime") +
                                 " for this build")
            if self.opt.realtime and self._truth_log is not None:
                self._track_px4_clock(float(m.time_usec) * 1e-6)
            if not finite:
                self.stats["actuator_refused_nonfinite"] += 1
                self._cmd_queue.append(None)      # still one step (PX4's clock must go on); command held
            else:
                self._cmd_queue.append((armed, controls))
        elif t == "COMMAND_LONG" and int(m.command) == _MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(round(m.param1)) == _MSG_ID_HIL_STATE_QUATERNION:
                us = float(m.param2)
                self._state_sched = None if us < 0 else RateSchedule(200.0 if us == 0 else 1e6 / max(us, 1.0))
        else:
            self.stats["rx_other"] += 1

    def _apply(self, cmd) -> None:
        if cmd is None:
            return
        armed, controls = cmd
        self.armed = armed
        u, clamped = self.opt.rotor_map.normalized(controls, armed, self.omega_max)
        self.u_cmd = u
        self.stats["actuator_channels_clamped"] += clamped

    # ================================================================ step
    def _step_and_send(self, conn) -> None:
        vehicle = self.vehicle
        assert vehicle is not None      # open() made it
        vehicle.step(self.u_cmd, self.steps_per_imu)
        tr = vehicle.truth()
        self.truth = tr
        self.stats["steps"] += 1
        sm = self.sensors
        imu = sm.imu(tr)
        mag = sm.mag(tr)
        baro = sm.baro(tr)
        gps = sm.gps(tr)
        mav = self.mav
        out = bytearray()
        if gps is not None:
            out += pack(mav, px4_codec.HIL_GPS_CLASS, px4_codec.hil_gps_fields(gps))
            mav.seq = (mav.seq + 1) % 256
            self.stats["hil_gps_sent"] += 1
        if self._state_sched is not None and self._state_sched.due(tr.t_s):
            out += pack(mav, px4_codec.HIL_STATE_QUATERNION_CLASS, px4_codec.hil_state_quaternion_fields(tr, self._geo))
            mav.seq = (mav.seq + 1) % 256
            self.stats["hil_state_sent"] += 1
        out += pack(mav, px4_codec.HIL_SENSOR_CLASS, px4_codec.hil_sensor_fields(imu, mag, baro))
        mav.seq = (mav.seq + 1) % 256
        self.stats["hil_sensor_sent"] += 1
        try:
            conn.sendall(out)
        except TimeoutError:
            raise Px4LinkError(f"PX4 stopped reading the simulator link for {self.opt.link_timeout_s:g} s "
                               f"(t = {tr.t_s:.3f} s)", EXIT_LINK_LOST) from None
        except (BrokenPipeError, ConnectionResetError) as exc:
            raise Px4LinkError(f"PX4 dropped the simulator connection ({exc.strerror or exc}) "
                               f"at t = {tr.t_s:.3f} s", EXIT_LINK_LOST) from None
        self._log_truth(tr)

    def _track_px4_clock(self, t_px4_s: float) -> None:
        """Real time: PX4 runs on its own clock (boot time), so the truth log is stamped on it:
        offset = PX4's HIL_ACTUATOR_CONTROLS time_usec - the simulation time at its receipt,
        the smallest of the last 64 (the link's delay only ever adds)."""
        w = self._px4_offsets
        w.append(t_px4_s - self.t_s)
        if len(w) > 64:
            w.popleft()
        assert self._truth_log is not None      # the caller checked
        self._truth_log.clock_offset_s = min(w)
        if self._truth_pending and self.px4_sysid is not None:
            self._flush_truth()

    def _log_truth(self, tr) -> None:
        """Truth log records carry PX4's system id (and, in real time, PX4's clock): the few
        before PX4's first message wait for it."""
        if self._truth_log is None:
            return
        if self.px4_sysid is None or (self.opt.realtime and not self._px4_offsets):
            self._truth_pending.append(tr)
        else:
            self._truth_log.maybe_write(tr)

    def _flush_truth(self) -> None:
        log = self._truth_log
        assert log is not None      # every caller checked
        pending, self._truth_pending = self._truth_pending, []
        for tr in pending:
            log.maybe_write(tr)

    # ================================================================ report
    def stats_report(self) -> dict:
        """Counters, link parser counters, timing and the current state summary."""
        out: dict[str, object] = dict(self.stats)
        out.update({f"link.{k}": v for k, v in self.parser.stats.items()})
        out["px4_sysid"] = self.px4_sysid
        out["px4_lockstep_flag"] = self.px4_lockstep_flag
        t_wall0 = self.t_first_actuator_wall
        if self.t_first_actuator_sim is not None and t_wall0 is not None:      # set together (_serve)
            out["t_first_actuator_s"] = round(self.t_first_actuator_sim, 6)
            wall = time.monotonic() - t_wall0
            out["wall_since_first_actuator_s"] = round(wall, 3)
            if wall > 0:
                out["sim_per_wall"] = round((self.t_s - self.t_first_actuator_sim) / wall, 3)
        if self.vehicle is not None and self.vehicle.started:
            out.update(t_s=round(self.t_s, 6), armed=self.armed,
                       x_ned_m=[round(float(c), 4) for c in self.truth.x_ned_m])
        return out
