"""The offboard control daemon's loop: one MAVLink link, the flight machine, a control session.

It connects to the autopilot (HEARTBEAT as an onboard computer, compid 191), asks for
its state messages at the mission's control rate (PX4: ODOMETRY; ArduPilot:
LOCAL_POSITION_NED + ATTITUDE_QUATERNION, paired into one state:
``sanm_companion.mavlink.state_source``) and checks that they arrive, sets up what the
autopilot needs before arming (ArduPilot: GUID_OPTIONS, its thrust parameters and air
density: ``sanm_companion.app.autopilots``), pre-streams neutral setpoints, arms and
enters the offboard mode (PX4: arm, then OFFBOARD; ArduPilot: GUIDED, then arm), flies the
mission (take-off to the trajectory's start, the trajectory, landing below its end), and
disarms. One controller step per state, dt from the states' own timestamps; the command
goes out in the ``--output`` mode (``sanm_companion.mavlink.setpoint_sink`` says which
autopilots accept which). Its own telemetry (DEBUG_FLOAT_ARRAY "SANM" per step,
NAMED_VALUE_FLOAT at 2 Hz, STATUSTEXT at every phase change and fault) goes to the
autopilot's link, and everything sent and received goes to the tlog.

The loop is a plain ``select`` loop on the link's one descriptor (any transport: UDP, TCP,
serial; ``sanm_companion.mavlink.link``, bound to the one autopilot and signed if a key is
given) and one wake-up socket (signals); it never blocks elsewhere. The pieces it wires
together are pure and unit-tested:

* :mod:`sanm_companion.app.flight`: the flight sequence (commands, ACKs, exit codes);
* :mod:`sanm_companion.app.session`: the control (reference, controller, fallback, the
  loss-of-control monitor, landing detection, metrics), shared with ``sanm-companion sim``;
* :mod:`sanm_companion.app.safety`: state-feed and heartbeat rules, on the wall clock or, in
  lockstep, on the vehicle's clock.

The link's round-trip latency is measured with TIMESYNC (every ``TIMESYNC_PERIOD_S``) in
vehicle time, for the monitor: the wall-clock round trip times the feed's clock rate, but
never more than the vehicle time that passed between request and reply plus one state
period (so a lockstep pause, in which the vehicle does not move, is no latency). A log write
that fails (disk full) is reported once and logging stops; the flight goes on. Exit codes:
:data:`sanm_companion.app.flight.EXIT_CODES` (docs/daemon.md). The command line is
:mod:`sanm_companion.app.fly_cli`.
"""

from __future__ import annotations

import dataclasses
import math
import select
import socket
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sanm_companion.app import flight as fl
from sanm_companion.app import safety as sf
from sanm_companion.app import session as ss
from sanm_companion.app.autopilots import PROFILES, AutopilotProfile, profile_for
from sanm_companion.app.monitor import FAILSAFE
from sanm_companion.config.mission_file import MIN_CLEARANCE_M
from sanm_companion.core.params import GRAVITY_M_S2
from sanm_companion.core.setpoints import Setpoint, ThrustModel, arducopter_air_density_ratio
from sanm_companion.core.trajectory import lowest_z_ned_m
from sanm_companion.core.types import VehicleState
from sanm_companion.mavlink import codec, layout
from sanm_companion.mavlink.fastpath import pack as _fast_pack
from sanm_companion.mavlink.link import MavlinkLink
from sanm_companion.mavlink.setpoint_sink import SetpointSink
from sanm_companion.mavlink.signing import SigningState, default_state_path
from sanm_companion.mavlink.state_source import StateSource
from sanm_companion.mavlink.tlog_writer import TlogWriter
from sanm_companion.metrics import json_safe

__all__ = ["FlyOptions", "FlyDaemon", "DEFAULT_CONNECT", "DEFAULT_MISSION", "TIMESYNC_PERIOD_S",
           "AUTO_OUTPUT", "STREAM_MIN_HZ"]

AUTO_OUTPUT = {p.name: p.default_output for p in PROFILES.values()}
"""``--output auto``: the mode each autopilot takes in every release (lockstep too)."""

MAX_TEST_SETPOINT_DELAY = 100
"""The most setpoints ``FlyOptions.test_setpoint_delay`` may hold back."""

PROFILE_SESSION_FIELDS = ("k_att_rad_s", "rate_feedforward", "attitude_lead", "rate_lead_s")
"""SessionConfig fields an autopilot profile has defaults for (``FlyOptions.session_auto``)."""

STREAM_MIN_HZ = {"motors": 80.0, "controls": 80.0, "rates": 30.0, "attitude": 20.0}
"""The slowest state feed each output mode flies on, Hz (ours): with motor-level outputs the
companion closes the attitude loop itself (bandwidth about 5-10 Hz at the default gains:
80 Hz is about ten times that); with rates or attitude the autopilot's inner loops run at
their own rate and the companion closes only position. The autopilot is asked for the
mission's rate; what it delivers (PX4 SITL: 125 Hz in lockstep, 80-125 Hz in real time) is
flown at, reported when the feed is accepted and in the summary (``state_rate_hz``)."""

DEFAULT_CONNECT = "udpin:127.0.0.1:14540"   # loopback unless told otherwise
DEFAULT_MISSION = "figure8_wind"
NAMED_VALUE_PERIOD_S = 0.5
HOLD_RESEND_PERIOD_S = 0.1
TIMESYNC_PERIOD_S = 0.25
CLOCK_RATE_WINDOW_S = 1.0   # wall span over which the vehicle clock's rate is measured


@dataclass
class FlyOptions:
    """Everything the daemon needs besides the mission.

    Attributes:
        connect: connection URL (any form of ``sanm_companion.mavlink.urls``).
        baud: serial speed for a device given without one (None: 115200).
        signing_key: MAVLink 2 signing key file (None: no signing).
        signing_state: the signing state file (None: beside the key).
        signing_link_id: this link's id in outgoing signatures.
        controller: controller law; ``None``: the mission's ``[controller].name``.
        log_path: tlog path, or ``None`` for no log.
        summary_json: where the CLI writes the summary (checked before the flight).
        target_system, target_component: the autopilot (1/1).
        source_system: this companion's system id (the vehicle's, by convention).
        lockstep: the vehicle is a lockstep simulator: state and heartbeat timers count its
            clock, with the wall-clock backstop ``lockstep_backstop_s`` (safety.py).
        lockstep_backstop_s: wall-clock backstop of the lockstep rules, s.
        session: :class:`sanm_companion.app.session.SessionConfig` (take-off, landing,
            settle time, estimate bounds, monitor limits).
        flight: :class:`sanm_companion.app.flight.FlightConfig`.
        print_status: where status lines go (default: stderr).
        output_auto: ``session.output`` is a placeholder: take :data:`AUTO_OUTPUT` of the
            autopilot found (``--output auto``).
        session_auto: names of :data:`PROFILE_SESSION_FIELDS` whose ``session`` value is a
            placeholder: take the autopilot profile's (``--k-att``, ``--rate-ff``,
            ``--attitude-lead``, ``--rate-lead-s`` not given).
        air_density_ratio: ArduPilot: its air-density ratio rho / rho_0 to match its throttle
            compensation (None: computed from its SCALED_PRESSURE as ArduPilot computes it).
        test_setpoint_delay: testing, lockstep only: every setpoint goes out this many
            setpoints late (the one of N states before; the first N repeat the first), a
            delay of N state periods added to the loop to measure its delay margin
            (``bench/rates_delay_margin.py``); 0: off.
    """

    connect: str = DEFAULT_CONNECT
    baud: int | None = None
    signing_key: str | None = None
    signing_state: str | None = None
    signing_link_id: int = 0
    controller: str | None = None
    log_path: str | None = None
    summary_json: str | None = None
    target_system: int = 1
    target_component: int = 1
    source_system: int = 1
    lockstep: bool = False
    lockstep_backstop_s: float = sf.LOCKSTEP_BACKSTOP_S
    session: ss.SessionConfig = field(default_factory=ss.SessionConfig)
    flight: fl.FlightConfig = field(default_factory=fl.FlightConfig)
    print_status: Callable[[str], None] | None = None
    output_auto: bool = False
    session_auto: frozenset = frozenset()
    air_density_ratio: float | None = None
    test_setpoint_delay: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.test_setpoint_delay <= MAX_TEST_SETPOINT_DELAY:
            raise ValueError(f"test_setpoint_delay must be in [0, {MAX_TEST_SETPOINT_DELAY}] setpoints, "
                             f"got {self.test_setpoint_delay}")
        if self.test_setpoint_delay and not self.lockstep:
            raise ValueError("a test setpoint delay is for lockstep simulators only (--lockstep)")


class FlyDaemon:
    """The offboard daemon. ``open()``, then ``run()`` (returns the exit code), then ``close()``.

    Args:
        mission: a ``sanm_companion.config.mission_file.Mission``.
        options: :class:`FlyOptions`.
        clock: wall clock in s (I/O timeouts only; never used by the control law).
        controller_factory: ``(name, mission) -> controller`` for the session (tests pass a
            wrapper to inject faults); default the mission's controller settings.

    Nothing is opened in the constructor.
    """

    def __init__(self, mission, options: FlyOptions, clock: Callable[[], float] = time.monotonic,
                 controller_factory=None):
        self.mission = mission
        self.opt = options
        self.clock = clock
        self._factory = controller_factory
        self.machine = fl.FlightMachine(options.flight)
        self.link: MavlinkLink | None = None
        self.signing: SigningState | None = None
        self.sink: SetpointSink | None = None
        self.source: StateSource | None = None
        self.tlog: TlogWriter | None = None
        self.session: ss.ControlSession | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._interrupt_requests = 0
        self._interrupts_handled = 0
        self._last_t_us = 0
        self._last_send_wall = -math.inf
        # (t_us, setpoint) of the newest state, sent after the drain
        self._pending_sp: tuple[int, Setpoint] | None = None
        self._last_sp: Setpoint | None = None      # the last controller setpoint (held while the feed is stale)
        # FlyOptions.test_setpoint_delay: the last N + 1 setpoints, the one to send first
        n_delay = options.test_setpoint_delay
        self._delay_line: deque[Setpoint] | None = deque(maxlen=n_delay + 1) if n_delay > 0 else None
        # telemetry of the last controller step, built and sent after that step's setpoint
        # (off the state -> setpoint path) and before anything else goes out
        self._pending_tlm: tuple[VehicleState, ss.Step, bool] | None = None
        self._stale_reported = False
        self._landed_state: int | None = None  # EXTENDED_SYS_STATE, if the autopilot sends it
        self._nvf_next_t = -math.inf
        self._recent: deque = deque()
        self._hb_next = -math.inf
        self._last_hb_wall = math.nan
        self._last_hb_vehicle = math.nan
        self._stream_n0 = 0
        self._start_wall = math.nan
        self._t_prev_state = math.nan
        self._log_failure_reported = False
        self._lowest_z_m = -math.inf   # NED z of the trajectory's lowest point (open())
        self._start_z_m = 0.0          # NED z of the trajectory's start (open())
        # TIMESYNC latency: requests in flight (ts1 -> sent), vehicle clock rate samples
        self._ts_next = -math.inf
        self._ts_sent: dict[int, tuple[float, float]] = {}   # ts1 -> (wall s, vehicle s) sent
        self._clock_samples: deque = deque()
        self.counts = {"resent": 0, "output_refused": 0, "superseded": 0, "timesync_replies": 0,
                       "state_gaps": 0}
        self.profile: AutopilotProfile | None = None   # the AutopilotProfile found (first HEARTBEAT)
        self._pressure: tuple[float, float] | None = None   # ArduPilot: (Pa, degC) of its last SCALED_PRESSURE
        self.thrust_info: dict = {}         # how the normalized thrust is made (summary)
        self.result_code: int | None = None
        self.result_reason = ""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> FlyDaemon:
        """Open the tlog, the link and the wake-up socket pair; build the control session."""
        o = self.opt
        if o.signing_key:
            self.signing = SigningState(o.signing_key, o.signing_state or default_state_path(o.signing_key, "fly"))
            self.signing.open()
        if self.opt.log_path:
            self.tlog = TlogWriter(self.opt.log_path).open()
        # the autopilot may move to another address only after a silence this long (link.py)
        silence = max(o.flight.safety.heartbeat_timeout_s, o.lockstep_backstop_s if o.lockstep else 0.0)
        self.link = MavlinkLink(o.connect, source_system=o.source_system, tlog=self.tlog, wall_clock=time.time,
                                baud=o.baud, autopilot=(o.target_system, o.target_component),
                                signing=self.signing, signing_link_id=o.signing_link_id,
                                rebind_silence_s=silence, notify=self._link_event).open()
        self.source = StateSource(self.opt.target_system, self.opt.target_component)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._build_session(self.opt.session)
        traj = ss.bounded_trajectory(self.mission.trajectory, self.mission.duration_s)
        self._lowest_z_m = lowest_z_ned_m(traj, self.mission.duration_s)[0]
        self._start_z_m = float(traj.sample(0.0).x_ned_m[2])
        return self

    def _build_session(self, cfg: ss.SessionConfig) -> None:
        self.opt.session = cfg
        self.session = ss.ControlSession(self.mission, cfg, self.opt.controller, self._factory)
        assert self.link is not None   # open() made it before the first session
        self.sink = SetpointSink(self.link, cfg.output, self.opt.target_system, self.opt.target_component,
                                 n_motors=len(self.mission.nominal.rotors))
        self.machine.cfg = dataclasses.replace(self.machine.cfg, stream_min_hz=STREAM_MIN_HZ[cfg.output])

    def _adopt_autopilot(self, autopilot: int) -> None:
        """The autopilot found: its state feed, and the session defaults left to it (``--output
        auto``, ``session_auto``), before anything is sent to it."""
        prof = profile_for(autopilot)
        if prof is None or self.profile is not None:
            return
        self.profile = prof
        assert self.source is not None   # open() made it
        if self.source.kind != prof.state_kind or prof.velocity_bias_tau_s > 0.0:
            self.source = StateSource(self.opt.target_system, self.opt.target_component, kind=prof.state_kind,
                                      velocity_bias_tau_s=prof.velocity_bias_tau_s)
        if self.opt.air_density_ratio is not None:
            self.machine.samples_needed = set()
        changes = {f: getattr(prof, f) for f in PROFILE_SESSION_FIELDS if f in self.opt.session_auto}
        if self.opt.output_auto:
            self.opt.output_auto = False
            changes["output"] = prof.default_output
        if changes:
            self._build_session(dataclasses.replace(self.opt.session, **changes))
        if "output" in changes:
            self._status(f"output {self.opt.session.output} ({prof.name}'s default)")

    def _configure(self, params: dict) -> None:
        """Phase setup done: the thrust model from the autopilot's own parameters (ArduPilot:
        MOT_THST_EXPO, MOT_SPIN_MIN/MAX, ATC_ANGLE_BOOST and its air-density ratio), before arming."""
        prof = self.profile
        cfg = self.opt.session
        if prof is None or prof.name != "ArduPilot":
            return
        expo, lo, hi = params["MOT_THST_EXPO"], params["MOT_SPIN_MIN"], params["MOT_SPIN_MAX"]
        boost = params.get("ATC_ANGLE_BOOST", 1.0) != 0.0
        if self.opt.air_density_ratio is not None:
            rho, how = float(self.opt.air_density_ratio), "given"
        elif self._pressure is not None:
            p_pa, t_c = self._pressure
            t_gnd = params.get("BARO_GND_TEMP", 0.0)
            if t_gnd != 0.0:   # ArduPilot's ground temperature is the user's when set
                t_c, src = t_gnd, "BARO_GND_TEMP"
            else:
                src = "SCALED_PRESSURE"
            rho = arducopter_air_density_ratio(p_pa, t_c)
            how = f"from SCALED_PRESSURE {p_pa:.0f} Pa and {src} {t_c:.1f} degC"
        else:   # not reachable: the setup waits for a SCALED_PRESSURE
            rho, how = 1.0, "no SCALED_PRESSURE"
        esc = (cfg.thrust_model.esc if cfg.thrust_model is not None
               else ThrustModel.of(self.mission.nominal).esc)
        try:
            tm = ThrustModel.of(self.mission.nominal, expo, esc, spin_min=lo, spin_max=hi, throttle_gain=rho,
                                tilt_compensated=boost)
        except ValueError as exc:
            self._do(self.machine.refuse(f"ArduPilot's thrust parameters cannot be flown: {exc}", self.clock()),
                     self.clock())
            return
        self._build_session(dataclasses.replace(cfg, thrust_model=tm))
        hover = tm.normalized(self.mission.nominal.mass_kg * GRAVITY_M_S2)
        self.thrust_info = {"MOT_THST_EXPO": expo, "MOT_SPIN_MIN": lo, "MOT_SPIN_MAX": hi, "angle_boost": boost,
                            "air_density_ratio": rho, "air_density_source": how, "hover_throttle": hover,
                            "GUID_TIMEOUT_s": params.get("GUID_TIMEOUT")}
        self._status(f"thrust: MOT_THST_EXPO {expo:g}, MOT_SPIN_MIN/MAX {lo:g}/{hi:g}, angle boost "
                     f"{'on' if boost else 'off'}, air-density ratio {rho:.4f} ({how}): hover throttle "
                     f"{hover:.4f}; GUID_TIMEOUT {params.get('GUID_TIMEOUT', float('nan')):g} s")

    def close(self) -> None:
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None
        if self.link is not None:
            self.link.close()
        if self.signing is not None:
            try:
                self.signing.close()
            except ValueError as exc:    # SigningError: the state could not be saved
                _stderr(f"[fly warning] {exc}")
        if self.tlog is not None:
            self.tlog.close()

    def request_interrupt(self) -> None:
        """Ask for a clean stop (signal-handler safe: sets a count and wakes the loop)."""
        self._interrupt_requests += 1
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"!")
            except OSError:
                pass

    # ------------------------------------------------------------------ output
    def _link_event(self, text: str) -> None:
        """The link's connection events (stderr only: called from inside the link)."""
        (self.opt.print_status or _stderr)(f"[fly link] {text}")

    def _status(self, text: str, severity: str = "info") -> None:
        line = f"[fly {severity}] {text}"
        (self.opt.print_status or _stderr)(line)
        if self.link is not None:
            for m in codec.statustext_chunks(self.link.mav, text, severity):
                self._send(m)

    def _do(self, actions, now: float) -> None:
        for a in actions:
            if isinstance(a, fl.Report):
                self._status(a.text, a.severity)
            elif isinstance(a, fl.SendCommand):
                self._flush_setpoint(now)
                assert self.link is not None   # open() made it
                self._send(codec.command_long(self.link.mav, self.opt.target_system,
                                              self.opt.target_component, a.command, a.params,
                                              a.confirmation))
                if a.command == fl.MAV_CMD_SET_MESSAGE_INTERVAL:
                    assert self.source is not None   # open() made it
                    self.source.reset_rate()
                    self._stream_n0 = self.source.n_states
            elif isinstance(a, fl.SendParam):
                name = a.name.encode("ascii")
                assert self.link is not None   # open() made it
                if a.value is None:
                    msg = self.link.mav.param_request_read_encode(self.opt.target_system, self.opt.target_component,
                                                                  name, -1)
                else:
                    msg = self.link.mav.param_set_encode(self.opt.target_system, self.opt.target_component, name,
                                                         float(a.value), int(a.param_type))
                self._flush_setpoint(now)   # a parameter change is a command too
                self._send(msg)
            elif isinstance(a, fl.Configured):
                self._configure(a.params)
            elif isinstance(a, fl.Finish):
                self.result_code, self.result_reason = a.code, a.reason

    def _flush_setpoint(self, now: float) -> None:
        """Send the setpoint already decided before a command (COMMAND_LONG, PARAM_SET).

        A command never overtakes the setpoint already decided: the vehicle then sees
        setpoints and commands in the order they were decided, however the received
        messages were split into drains (in lockstep the flight is then the same from run
        to run: an ACK arriving in the same drain as the state it follows made the mode
        change one step earlier)."""
        if self._pending_sp is not None:
            if self.machine.output != "none":
                self._send_cmd(*self._pending_sp, now, after_telemetry=False)
            self._pending_sp = None

    def _queue(self, t_us: int, setpoint) -> None:
        if self._pending_sp is not None:
            self.counts["superseded"] += 1
        self._pending_sp = (t_us, setpoint)

    def _send(self, msg) -> bool:
        """Send ``msg`` after the pending step telemetry (so the wire order stays step order)."""
        if self._pending_tlm is not None:
            self._flush_telemetry()
        assert self.link is not None   # open() made it
        return self.link.send(msg)

    def _send_cmd(self, t_us: int, setpoint, now: float, after_telemetry: bool = True) -> None:
        """Send a setpoint; ``after_telemetry=False`` only for the newest state's setpoint,
        which goes out ahead of its own step's telemetry."""
        if after_telemetry and self._pending_tlm is not None:
            self._flush_telemetry()
        assert self.sink is not None   # open() made it
        line = self._delay_line
        if line is not None:   # testing (FlyOptions.test_setpoint_delay): the one of N setpoints before
            line.append(setpoint)
            setpoint = line[0]
        try:
            self.sink.send(t_us, setpoint)
        except codec.CodecError as exc:  # never happens with a checked command; counted if it does
            self.counts["output_refused"] += 1
            self._status(f"setpoint refused: {exc}", "critical")
            return
        self._last_send_wall = now

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        """Fly. Returns the exit code (see ``flight.EXIT_CODES``)."""
        try:
            return self._run()
        except Exception as exc:  # a bug: report it, stop sending, exit 1
            traceback.print_exc()
            try:
                self._status(f"internal error: {type(exc).__name__}: {exc}", "critical")
            except Exception:
                pass
            self.result_code, self.result_reason = fl.EXIT_INTERNAL, f"internal error: {exc}"
            return fl.EXIT_INTERNAL

    def _run(self) -> int:
        now = self.clock()
        self._start_wall = now
        self._do(self.machine.start(now), now)
        while self.result_code is None:
            timeout = max(0.0, min(self._hb_next - now, 0.02))
            assert self.link is not None and self._wake_r is not None   # open() made them
            try:
                rlist: list[int | socket.socket] = [self.link.fileno(), self._wake_r]
                ready, _, _ = select.select(rlist, [], [], timeout)
            except InterruptedError:  # pragma: no cover - PEP 475 retries select
                ready = []
            now = self.clock()
            if self._wake_r in ready:
                self._drain_wake()
            while self._interrupts_handled < self._interrupt_requests:
                self._interrupts_handled += 1
                self._on_interrupt(now)
            if self.result_code is not None:
                break
            # drain: every message is handled (one controller step per state), then only the
            # setpoint of the newest state goes out (latest wins: answering an older state
            # is obsolete in real time, and in lockstep it would keep an extra setpoint
            # circulating, i.e. an extra period of delay)
            batch = self.link.receive()
            while batch and self.result_code is None:
                for i, msg in enumerate(batch):
                    self._dispatch(msg, now)
                    if self.result_code is not None:
                        self._count_unacted(batch[i + 1:], now)
                        break
                batch = self.link.receive() if self.result_code is None else []
            if self._pending_sp is not None:
                if self.result_code is None and self.machine.output != "none":
                    self._send_cmd(*self._pending_sp, now, after_telemetry=False)
                self._pending_sp = None
            if self._pending_tlm is not None:
                self._flush_telemetry()
            if self.result_code is None:
                self._periodic(self.clock())
        if self._pending_tlm is not None:
            self._flush_telemetry()
        self._check_log()
        return self.result_code

    def _drain_wake(self) -> None:
        """Empty the wake-up socket (the signal handlers' bytes)."""
        assert self._wake_r is not None   # _run() calls this only when it is ready
        try:
            while self._wake_r.recv(64):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _count_unacted(self, rest: list, now: float) -> None:
        """The messages of a batch after the one that ended the run: already received (and
        logged): keep the state count true to the log, without acting on them."""
        assert self.source is not None   # open() made it
        for msg in rest:
            if (msg.get_type() in self.source.message_types
                    and msg.get_srcSystem() == self.opt.target_system
                    and msg.get_srcComponent() == self.opt.target_component):
                self.source.accept(msg, now)

    def _dispatch(self, msg, now: float) -> None:
        if msg.get_srcSystem() != self.opt.target_system or msg.get_srcComponent() != self.opt.target_component:
            return
        assert self.source is not None   # open() made it
        kind = msg.get_type()
        if kind in self.source.message_types:
            state = self.source.accept(msg, now)
            if state is not None:
                self._on_state(state, now)
        elif kind == "HEARTBEAT":
            if self.machine.phase == "connect":
                self._adopt_autopilot(int(msg.autopilot))
            self._last_hb_wall = now
            last = self.source.last
            self._last_hb_vehicle = float(last.t_s) if last is not None else math.nan
            self._do(self.machine.on_heartbeat(codec.decode_heartbeat(msg), now), now)
        elif kind == "COMMAND_ACK":
            self._do(self.machine.on_ack(msg.command, msg.result, now), now)
        elif kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
            self._do(self.machine.on_landed_state(self._landed_state, now), now)
        elif kind == "PARAM_VALUE":
            name, value, _ = codec.param_value_fields(msg)
            self._do(self.machine.on_param_value(name, value, now), now)
        elif kind == "SCALED_PRESSURE" and self.profile is not None and kind in self.profile.samples:
            try:
                self._pressure = codec.scaled_pressure_si(msg)
            except codec.CodecError:
                return
            self._do(self.machine.on_sample(kind, now), now)
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
            text = text.rstrip("\x00")
            self.machine.on_statustext(text, now)
            (self.opt.print_status or _stderr)(f"[autopilot] {text}")

    # ------------------------------------------------------------------ latency
    def _on_timesync(self, msg, now: float) -> None:
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:   # a request from the autopilot: answer with our clock
            assert self.link is not None   # open() made it
            self.link.send(self.link.mav.timesync_encode(time.monotonic_ns(), ts1))
            return
        sent = self._ts_sent.pop(ts1, None)
        if sent is None:
            return
        sent_wall, sent_vehicle = sent
        self.counts["timesync_replies"] += 1
        latency = (now - sent_wall) * self._clock_rate()
        assert self.source is not None and self.session is not None   # open() made them
        last = self.source.last
        if last is not None and math.isfinite(sent_vehicle):
            rate = self.source.rate_hz()
            period = 1.0 / rate if rate > 0 else 1.0 / self.opt.flight.control_rate_hz
            latency = min(latency, max(0.0, float(last.t_s) - sent_vehicle) + period)
        self.session.monitor.on_latency(latency)

    def _clock_rate(self) -> float:
        """Vehicle seconds per wall second over the last ``CLOCK_RATE_WINDOW_S`` of states (1 if
        unknown): the round-trip latency in wall time times this is its vehicle time."""
        s = self._clock_samples
        if len(s) < 2 or s[-1][0] - s[0][0] < 0.1:
            return 1.0
        return max(0.0, (s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0]))

    def _send_timesync(self, now: float) -> None:
        ts1 = time.monotonic_ns()
        # replies to requests older than a few periods will not come: keep the table small
        for k in [k for k, (t, _) in self._ts_sent.items() if now - t > 4.0]:
            del self._ts_sent[k]
        assert self.source is not None and self.link is not None   # open() made them
        last = self.source.last
        self._ts_sent[ts1] = (now, float(last.t_s) if last is not None else math.nan)
        self._send(self.link.mav.timesync_encode(0, ts1))

    # ------------------------------------------------------------------ periodic
    def _periodic(self, now: float) -> None:
        if now >= self._hb_next:
            assert self.link is not None   # open() made it
            self._send(codec.companion_heartbeat(self.link.mav))
            self._hb_next = now + 1.0
        self._check_log()
        m = self.machine
        self._do(m.poll(now), now)
        if self.result_code is not None:
            return
        if m.phase == "stream":
            assert self.source is not None   # open() made it
            self._do(m.on_state_rate(self.source.rate_hz(), self.source.n_states - self._stream_n0, now), now)
        if m.phase not in ("idle", "connect", "done") and self._heartbeat_lost(now):
            self._do(m.on_heartbeat_lost(now), now)
            return
        if m.airborne_phase and now >= self._ts_next:
            self._ts_next = now + TIMESYNC_PERIOD_S
            self._send_timesync(now)
        if m.output == "none":
            return
        # the state feed: fresh, stale (hold the last safe command), or lost
        if m.phase not in ("stream", "connect", "idle"):
            assert self.source is not None   # open() made it
            last = self.source.last_wall_s if math.isfinite(self.source.last_wall_s) else self._start_wall
            cfg = self.opt.flight.safety
            if self.opt.lockstep:
                verdict = sf.lockstep_state_verdict(now, last, cfg, self.opt.lockstep_backstop_s)
            else:
                verdict = sf.state_verdict(now, last, cfg)
            if verdict == sf.LOST:
                self._do(m.on_state_lost(now), now)
                if m.output == "none" or self.result_code is not None:
                    return
            elif verdict == sf.STALE:
                if not self._stale_reported:
                    self._stale_reported = True
                    if not self.opt.lockstep:   # in lockstep a pause is the vehicle's, not a fault
                        self._status(f"state feed stale ({now - last:.2f} s): holding the last command",
                                     "warning")
                if now - self._last_send_wall >= HOLD_RESEND_PERIOD_S:
                    # hold: re-send the last safe command at 10 Hz (keeps the autopilot's
                    # offboard feed alive, > 2 Hz; also restarts a lockstep vehicle whose
                    # state message was lost) with the time_usec of the state it answered
                    self.counts["resent"] += 1
                    self._send_cmd(self._last_t_us, self._output_cmd(), now)

    def _heartbeat_lost(self, now: float) -> bool:
        cfg = self.opt.flight.safety
        if self.opt.lockstep:
            assert self.source is not None   # open() made it
            last = self.source.last
            vehicle_now = float(last.t_s) if last is not None else math.nan
            return sf.lockstep_heartbeat_lost(vehicle_now, self._last_hb_vehicle, now, self._last_hb_wall,
                                              cfg, self.opt.lockstep_backstop_s)
        return sf.heartbeat_lost(now, self._last_hb_wall, cfg)

    def _check_log(self) -> None:
        """A failed log write: report it once; the link has stopped logging (the flight goes on)."""
        t = self.tlog
        if t is None or t.failed is None or self._log_failure_reported:
            return
        self._log_failure_reported = True
        self._status(f"tlog write failed ({t.failed}): logging stopped after {t.records} records, "
                     "flying on", "warning")

    def _output_cmd(self):
        """The setpoint to hold: the last controller one in flight, else zero thrust."""
        if self.machine.output == "control" and self._last_sp is not None:
            return self._last_sp
        assert self.session is not None and self.source is not None   # open() made them
        return self.session.neutral_setpoint(self.source.last)

    def _on_interrupt(self, now: float) -> None:
        self._do(self.machine.on_interrupt(now), now)
        assert self.session is not None and self.source is not None   # open() made them
        if self.machine.phase == "landing" and self.session.kind != ss.LANDING and self.source.last is not None:
            self.session.begin_landing(self.source.last)

    # ------------------------------------------------------------------ states
    def _on_state(self, state, now: float) -> None:
        m = self.machine
        if self._stale_reported:
            self._stale_reported = False
            if not self.opt.lockstep:
                self._status("state feed back")
        t_s = float(state.t_s)
        s = self._clock_samples
        if not s or now - s[-1][0] >= 0.05:
            s.append((now, t_s))
            while len(s) > 2 and now - s[1][0] >= CLOCK_RATE_WINDOW_S:
                s.popleft()
        gap = self.opt.lockstep and m.airborne_phase and sf.state_gap_lost(self._t_prev_state, t_s,
                                                                            self.opt.flight.safety)
        if t_s > self._t_prev_state or not math.isfinite(self._t_prev_state):
            self._t_prev_state = t_s
        if gap:
            self.counts["state_gaps"] += 1
            self._do(m.on_state_lost(now), now)
            return
        if m.phase == "prestream":   # the autopilot's own take-off (ArduCopter) goes to the trajectory's start
            m.liftoff_alt_m = max(0.5, float(state.x_ned_m[2]) - self._start_z_m)
        if m.phase == "prestream" and self._lowest_z_m > float(state.x_ned_m[2]) - MIN_CLEARANCE_M:
            self._do(m.on_mission_refused(
                f"the trajectory comes to {float(state.x_ned_m[2]) - self._lowest_z_m:.2f} m above the "
                f"vehicle's ground point (NED z {float(state.x_ned_m[2]):.2f} m); at least "
                f"{MIN_CLEARANCE_M} m needed", now), now)
            return
        self._do(m.on_state(t_s, now), now)
        t_us = int(round(t_s * 1e6))
        if m.phase == "control_lost":
            if self._on_ground(state):
                self._do(m.on_landed(now), now)
            return
        if m.output == "none" or self.result_code is not None:
            return
        if m.output in ("neutral", "idle"):
            self._last_t_us = t_us
            assert self.session is not None   # open() made it
            self._queue(t_us, self.session.neutral_setpoint(state))
            return
        self._control(state, t_us, now)

    def _on_ground(self, state) -> bool:
        if self._landed_state is not None:
            return self._landed_state == 1   # MAV_LANDED_STATE_ON_GROUND
        assert self.session is not None   # open() made it
        g = self.session.ground_ned_m
        cfg = self.opt.session
        return (g is not None and abs(float(state.x_ned_m[2]) - float(g[2])) <= cfg.landed_tol_m
                and float(np.linalg.norm(state.v_ned_m_s)) <= cfg.landed_speed_m_s)

    def _control(self, state, t_us: int, now: float) -> None:
        if self._pending_tlm is not None:  # a second state in one drain: the first one's telemetry first
            self._flush_telemetry()
        use_landed = self.profile is None or self.profile.landed_state_ends_landing
        assert self.session is not None   # open() made it
        step = self.session.step(state, landed_state=self._landed_state if use_landed else None)
        self._last_t_us = t_us
        if step.ok:
            self._last_sp = self.session.setpoint(state, step)
            self._pending_tlm = (state, step, self._stale_reported)
        self._queue(t_us, self._output_cmd())
        for ev in step.events:
            self._on_event(ev, now)

    def _on_event(self, ev, now: float) -> None:
        m = self.machine
        if isinstance(ev, ss.PhaseChanged):
            self._status(f"phase: {ev.phase}" + (" (landing after interrupt)" if ev.after_interrupt else ""))
        elif isinstance(ev, ss.FellBack):
            what = "controller fault" if ev.source == "fault" else "loss-of-control monitor"
            self._status(f"{what} ({ev.reason}): switching to geometric baseline", "critical")
            self._do(m.on_fallback(ev.reason, now), now)
        elif isinstance(ev, ss.MonitorAction):
            if not ev.acted:
                self._status(f"monitor (observing only) would take rung {ev.rung}: {ev.reason}", "warning")
            elif ev.rung == FAILSAFE:
                self._do(m.on_loss_of_control(ev.reason, now), now)
        elif isinstance(ev, ss.ReferenceDone):
            m.on_reference_done(now)
        elif isinstance(ev, ss.MissionDone):
            if not ev.on_ground:
                self._status("landing reference finished but the vehicle is not on the ground", "warning")
            self._do(m.on_mission_done(now), now)

    def _flush_telemetry(self) -> None:
        assert self._pending_tlm is not None   # every caller checks it first
        (state, step, stale), self._pending_tlm = self._pending_tlm, None
        assert self.session is not None and self.link is not None   # open() made them
        values = self.session.sanm_values(state, step, stale)
        t_us = int(round(state.t_s * 1e6))
        fields = codec.debug_float_array_fields(t_us, layout.SANM_ARRAY_NAME, layout.SANM_ARRAY_ID,
                                                layout.pack(layout.SANM_ARRAY_ID, values))
        self.link.send_packet(_fast_pack(self.link.mav, codec.DEBUG_FLOAT_ARRAY_CLASS, fields))
        # low-rate NAMED_VALUE_FLOAT for ground stations (vehicle time)
        out, est = step.out, step.est
        assert out is not None and est is not None   # a good step (only those are queued)
        self._recent.append((state.t_s, bool(out.saturated)))
        while self._recent and self._recent[0][0] < state.t_s - 1.0:
            self._recent.popleft()
        if state.t_s >= self._nvf_next_t:
            self._nvf_next_t = state.t_s + NAMED_VALUE_PERIOD_S
            ms = int(round(state.t_s * 1e3))
            sat = sum(1 for _, s in self._recent if s) / max(1, len(self._recent))
            for name, val in (("sanm_ex", float(np.linalg.norm(out.e_x_m))),
                              ("sanm_eR", float(np.linalg.norm(out.e_R))),
                              ("sanm_m", float(np.mean(est["m_bar_kg"]))),
                              ("sanm_sat", sat), ("sanm_rate", float(len(self._recent)))):
                self.link.send(codec.named_value_float(self.link.mav, ms, name, val))

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """Tracking summary of the flight (JSON-ready; NaN as None)."""
        sess = self.session
        traj_to = float(self.mission.duration_s)
        counts = dict(self.counts)
        if sess is not None:
            counts.update(sess.counts)
        out = {
            "mission": self.mission.name, "controller": self.opt.controller or self.mission.controller.name,
            "controller_at_end": sess.controller_name if sess else None,
            "fallback_reason": sess.fallback_reason if sess else "",
            "exit_code": self.result_code, "exit_reason": self.result_reason,
            "settle_s": self.opt.session.settle_s, "trajectory_window_s": [self.opt.session.settle_s, traj_to],
            "counts": counts,
            "link": dataclasses.asdict(self.link.counters) if self.link is not None else {},
            "states": {"accepted": self.source.n_states, "rejected": self.source.n_rejected,
                       "unpaired": self.source.n_unpaired, "messages": " + ".join(self.source.message_types),
                       "velocity_bias_ned_m_s": self.source.velocity_bias_ned_m_s.tolist()}
            if self.source is not None else {},
            "phases": {},
            "output": self.opt.session.output, "state_rate_hz": self.machine.stream_rate_hz,
            "autopilot": self.profile.name if self.profile is not None else None,
            "autopilot_params": dict(self.machine.params), "thrust": dict(self.thrust_info),
            "monitor": sess.monitor.summary() if sess else {},
            "log": self._log_summary(),
        }
        if sess is not None:
            out["phases"] = {k: v.as_dict() for k, v in sess.phase_metrics().items()}
            if sess.last_est is not None:   # the estimates acting in the last step flown
                out["estimates"] = {k: np.atleast_1d(np.asarray(v, float)).tolist()
                                    for k, v in sess.last_est.items()}
        return json_safe(out)

    def _log_summary(self) -> dict:
        t = self.tlog
        if t is None:
            return {"path": None}
        return {"path": t.path, "records": t.records, "dropped": t.dropped,
                "error": None if t.failed is None else str(t.failed), "truncated": t.failed is not None}


def _stderr(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):   # stderr gone: the flight does not depend on it
        pass
