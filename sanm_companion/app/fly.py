"""``sanm-companion fly``: the offboard control daemon.

    sanm-companion fly                                   # udpin:0.0.0.0:14540, figure8_wind's mission
    sanm-companion fly --connect udpin:0.0.0.0:14540 --mission configs/scenarios/figure8_wind.toml \\
                       --controller sanm --log out/flight.tlog

It connects to the autopilot (HEARTBEAT as an onboard computer, compid 191), asks for
ODOMETRY at the mission's control rate and checks that it arrives, pre-streams neutral
actuator setpoints, arms, enters OFFBOARD, flies the mission (take-off to the
trajectory's start, the trajectory, landing below its end), and disarms. One controller
step per ODOMETRY message, dt from the messages' ``time_usec``; the command goes out as
SET_ACTUATOR_CONTROL_TARGET group 0 (see ``sanm_companion.mavlink.setpoint_sink`` for
which autopilots accept it). Its own telemetry (DEBUG_FLOAT_ARRAY "SANM" per step,
NAMED_VALUE_FLOAT at 2 Hz, STATUSTEXT at every phase change and fault) goes to the
autopilot's link, and everything sent and received goes to the tlog.

The loop is a plain ``select`` loop on one UDP socket and one wake-up socket (signals);
it never blocks elsewhere. The flight sequence is :mod:`sanm_companion.app.flight`, the
safety rules :mod:`sanm_companion.app.safety`; both are pure and unit-tested. Exit codes:
:data:`sanm_companion.app.flight.EXIT_CODES` (docs/daemon.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import select
import signal
import socket
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from sanm_companion.app import flight as fl
from sanm_companion.app import safety as sf
from sanm_companion.core.errors import ControlInputError, ControlOutputError
from sanm_companion.core.so3 import psi_R
from sanm_companion.mavlink import layout
from sanm_companion.mavlink.layout import PHASE_CODES
from sanm_companion.metrics import json_safe

# pymavlink (sanm_companion.mavlink.codec) is imported by FlyDaemon.open(), not here, so
# that building the command line stays light; the hot path uses this module reference.
codec = None


_fast_pack = None


def _import_codec():
    global codec, _fast_pack
    if codec is None:
        from sanm_companion.mavlink import codec as _codec
        from sanm_companion.mavlink.fastpath import pack

        codec, _fast_pack = _codec, pack
    return codec


__all__ = ["FlyOptions", "FlyDaemon", "add_arguments", "run", "options_from_args",
           "DEFAULT_CONNECT", "DEFAULT_MISSION"]

DEFAULT_CONNECT = "udpin:0.0.0.0:14540"
DEFAULT_MISSION = "figure8_wind"
NAMED_VALUE_PERIOD_S = 0.5
HOLD_RESEND_PERIOD_S = 0.1


@dataclass
class FlyOptions:
    """Everything the daemon needs besides the mission.

    Attributes:
        connect: connection URL (``udpin:HOST:PORT`` or ``udpout:HOST:PORT``).
        controller: controller law; ``None``: the mission's ``[controller].name``.
        log_path: tlog path, or ``None`` for no log.
        summary_json: write the tracking summary there as JSON at exit (``None``: don't).
        target_system, target_component: the autopilot (1/1).
        source_system: this companion's system id (the vehicle's, by convention).
        climb_s, land_s: take-off and landing times of the mission, s.
        interrupt_land_speed_m_s: peak descent speed of the landing after a signal, m/s.
        settle_s: trajectory time left out of the summary's trajectory metrics, s.
        landed_tol_m, landed_speed_m_s: on the ground: within this height of the take-off
            point and slower than this.
        flight: :class:`sanm_companion.app.flight.FlightConfig`.
        print_status: where status lines go (default: stderr).
    """

    connect: str = DEFAULT_CONNECT
    controller: Optional[str] = None
    log_path: Optional[str] = None
    summary_json: Optional[str] = None
    target_system: int = 1
    target_component: int = 1
    source_system: int = 1
    climb_s: float = 3.0
    land_s: float = 3.0
    interrupt_land_speed_m_s: float = 0.7
    settle_s: float = 0.0
    landed_tol_m: float = 0.15
    landed_speed_m_s: float = 0.3
    flight: fl.FlightConfig = field(default_factory=fl.FlightConfig)
    print_status: Optional[Callable[[str], None]] = None


class _Track:
    """Per-step samples for the end-of-flight summary (bounded memory per phase)."""

    def __init__(self):
        self.rows: dict[str, list] = {}

    def add(self, phase: str, t_s: float, e_x, R, R_c, saturated: bool) -> None:
        self.rows.setdefault(phase, []).append((t_s, np.array(e_x, float), np.array(R, float),
                                                np.array(R_c, float), bool(saturated)))

    def metrics(self, phase: str, t_from_s: float = -math.inf, t_to_s: float = math.inf):
        from sanm_companion.metrics import attitude_angle_rad, tracking_metrics

        rows = self.rows.get(phase, [])
        if not rows:
            return tracking_metrics(np.zeros(0), np.zeros((0, 3)))
        t = np.array([r[0] for r in rows])
        e = np.array([r[1] for r in rows])
        att = attitude_angle_rad(np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))
        sat = np.array([r[4] for r in rows])
        return tracking_metrics(t, e, att, sat, t_from_s=t_from_s, t_to_s=t_to_s)


class FlyDaemon:
    """The offboard daemon. ``open()``, then ``run()`` (returns the exit code), then ``close()``.

    Args:
        mission: a ``sanm_companion.config.mission_file.Mission``.
        options: :class:`FlyOptions`.
        clock: wall clock in s (I/O timeouts only; never used by the control law).
        controller_factory: ``(name, mission) -> controller``; default
            ``make_controller(name, mission.controller_config, mission.nominal, mission.J_known)``
            (tests pass a wrapper to inject faults).

    Nothing is opened in the constructor.
    """

    def __init__(self, mission, options: FlyOptions, clock: Callable[[], float] = time.monotonic,
                 controller_factory=None):
        self.mission = mission
        self.opt = options
        self.clock = clock
        self._factory = controller_factory or _default_factory
        rate = options.flight.control_rate_hz
        self.period_s = 1.0 / rate
        self.machine = fl.FlightMachine(options.flight)
        self.link = None
        self.sink = None
        self.source = None
        self.tlog = None
        self._wake_r = self._wake_w = None
        self._interrupt_requests = 0
        self._interrupts_handled = 0
        # control
        self.controller_name = options.controller or mission.controller.name
        self.ctrl = None
        self.cst = None
        self.fallback_reason = ""
        self.reference = None
        self._ref_kind = ""
        self._t0_s = math.nan
        self._ground_ned_m = None
        self._subphase = ""
        self._last_cmd = np.zeros(len(mission.nominal.rotors))
        self._last_t_us = 0
        self._last_send_wall = -math.inf
        self._pending_sp = None  # (t_us, command) of the newest state, sent after the drain
        # telemetry of the last controller step, built and sent after that step's setpoint
        # (off the state -> setpoint path) and before anything else goes out
        self._pending_tlm = None
        self._stale_reported = False
        self._t_prev_step = None
        self._hold_since = math.nan
        self._landed_state: Optional[int] = None  # EXTENDED_SYS_STATE, if the autopilot sends it
        self._nvf_next_t = -math.inf
        self._recent = deque()
        self._hb_next = -math.inf
        self._last_hb_wall = math.nan
        self._stream_n0 = 0
        self._start_wall = math.nan
        self._last_est = None
        self.counts = {"steps": 0, "skipped_input": 0, "resent": 0, "fallbacks": 0,
                       "output_refused": 0, "superseded": 0}
        self.track = _Track()
        self.result_code: Optional[int] = None
        self.result_reason = ""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "FlyDaemon":
        """Open the tlog, the link and the wake-up socket pair; build the controller."""
        from sanm_companion.mavlink.link import MavlinkLink
        from sanm_companion.mavlink.setpoint_sink import ActuatorSetpointSink
        from sanm_companion.mavlink.state_source import StateSource
        from sanm_companion.mavlink.tlog_writer import TlogWriter

        _import_codec()
        if self.opt.log_path:
            self.tlog = TlogWriter(self.opt.log_path).open()
        self.link = MavlinkLink(self.opt.connect, source_system=self.opt.source_system,
                                tlog=self.tlog, wall_clock=time.time).open()
        self.sink = ActuatorSetpointSink(self.link, self.opt.target_system, self.opt.target_component,
                                         n_motors=len(self.mission.nominal.rotors))
        self.source = StateSource(self.opt.target_system, self.opt.target_component)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.ctrl = self._factory(self.controller_name, self.mission)
        self.cst = self.ctrl.initial_state()
        return self

    def close(self) -> None:
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None
        if self.link is not None:
            self.link.close()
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
    def _status(self, text: str, severity: str = "info") -> None:
        line = f"[fly {severity}] {text}"
        (self.opt.print_status or (lambda s: print(s, file=sys.stderr, flush=True)))(line)
        if self.link is not None:
            for m in codec.statustext_chunks(self.link.mav, text, severity):
                self._send(m)

    def _do(self, actions, now: float) -> None:
        for a in actions:
            if isinstance(a, fl.Report):
                self._status(a.text, a.severity)
            elif isinstance(a, fl.SendCommand):
                self._send(codec.command_long(self.link.mav, self.opt.target_system,
                                                  self.opt.target_component, a.command, a.params,
                                                  a.confirmation))
                if a.command == fl.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.source.reset_rate()
                    self._stream_n0 = self.source.n_states
            elif isinstance(a, fl.Finish):
                self.result_code, self.result_reason = a.code, a.reason

    def _queue(self, t_us: int, u) -> None:
        if self._pending_sp is not None:
            self.counts["superseded"] += 1
        self._pending_sp = (t_us, np.array(u, dtype=float))

    def _send(self, msg) -> bool:
        """Send ``msg`` after the pending step telemetry (so the wire order stays step order)."""
        if self._pending_tlm is not None:
            self._flush_telemetry()
        return self.link.send(msg)

    def _send_cmd(self, t_us: int, u, now: float, after_telemetry: bool = True) -> None:
        """Send a setpoint; ``after_telemetry=False`` only for the newest state's setpoint,
        which goes out ahead of its own step's telemetry."""
        if after_telemetry and self._pending_tlm is not None:
            self._flush_telemetry()
        try:
            self.sink.send(t_us, u)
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
            timeout = self._timeout(now)
            try:
                ready, _, _ = select.select([self.link.fileno(), self._wake_r], [], [], timeout)
            except InterruptedError:  # pragma: no cover - PEP 475 retries select
                ready = []
            now = self.clock()
            if self._wake_r in ready:
                try:
                    while self._wake_r.recv(64):
                        pass
                except (BlockingIOError, InterruptedError):
                    pass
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
                        # already received (and logged): keep the state count true to the
                        # log, without acting on them
                        for rest in batch[i + 1:]:
                            if (rest.get_type() == "ODOMETRY"
                                    and rest.get_srcSystem() == self.opt.target_system
                                    and rest.get_srcComponent() == self.opt.target_component):
                                self.source.accept(rest, now)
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
        return self.result_code

    def _timeout(self, now: float) -> float:
        return max(0.0, min(self._hb_next - now, 0.02))

    def _dispatch(self, msg, now: float) -> None:
        if msg.get_srcSystem() != self.opt.target_system or msg.get_srcComponent() != self.opt.target_component:
            return
        kind = msg.get_type()
        if kind == "ODOMETRY":
            state = self.source.accept(msg, now)
            if state is not None:
                self._on_state(state, now)
        elif kind == "HEARTBEAT":
            self._last_hb_wall = now
            self._do(self.machine.on_heartbeat(codec.decode_heartbeat(msg), now), now)
        elif kind == "COMMAND_ACK":
            self._do(self.machine.on_ack(msg.command, msg.result, now), now)
        elif kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
            text = text.rstrip("\x00")
            self.machine.on_statustext(text, now)
            (self.opt.print_status or (lambda s: print(s, file=sys.stderr, flush=True)))(
                f"[autopilot] {text}")

    def _periodic(self, now: float) -> None:
        if now >= self._hb_next:
            self._send(codec.companion_heartbeat(self.link.mav))
            self._hb_next = now + 1.0
        m = self.machine
        self._do(m.poll(now), now)
        if self.result_code is not None:
            return
        if m.phase == "stream":
            self._do(m.on_state_rate(self.source.rate_hz(), self.source.n_states - self._stream_n0, now), now)
        if m.phase not in ("idle", "connect", "done") and sf.heartbeat_lost(
                now, self._last_hb_wall, self.opt.flight.safety):
            self._do(m.on_heartbeat_lost(now), now)
            return
        if m.output == "none":
            return
        # the state feed: fresh, stale (hold the last safe command), or lost
        if m.phase not in ("stream", "connect", "idle"):
            last = self.source.last_wall_s if math.isfinite(self.source.last_wall_s) else self._start_wall
            verdict = sf.state_verdict(now, last, self.opt.flight.safety)
            if verdict == sf.LOST:
                self._do(m.on_state_lost(now), now)
                if m.output == "none" or self.result_code is not None:
                    return
            elif verdict == sf.STALE:
                if not self._stale_reported:
                    self._stale_reported = True
                    self._status(f"state feed stale ({now - last:.2f} s): holding the last command", "warning")
                if now - self._last_send_wall >= HOLD_RESEND_PERIOD_S:
                    # hold: re-send the last safe command at 10 Hz (keeps the autopilot's
                    # offboard feed alive, > 2 Hz; also restarts a lockstep vehicle whose
                    # state message was lost) with the time_usec of the state it answered
                    self.counts["resent"] += 1
                    self._send_cmd(self._last_t_us, self._output_cmd(), now)

    def _output_cmd(self) -> np.ndarray:
        if self.machine.output == "control":
            return self._last_cmd
        return np.zeros_like(self._last_cmd)

    def _on_interrupt(self, now: float) -> None:
        self._do(self.machine.on_interrupt(now), now)
        if self.machine.phase == "landing" and self._ref_kind != "landing":
            self._start_landing()

    # ------------------------------------------------------------------ states
    def _on_state(self, state, now: float) -> None:
        m = self.machine
        if self._stale_reported:
            self._stale_reported = False
            self._status("state feed back")
        self._do(m.on_state(state.t_s, now), now)
        t_us = int(round(state.t_s * 1e6))
        if m.output == "none" or self.result_code is not None:
            return
        if m.output in ("neutral", "idle"):
            self._last_t_us = t_us
            self._queue(t_us, np.zeros_like(self._last_cmd))
            return
        self._control(state, t_us, now)

    def _start_mission(self, state) -> None:
        from sanm_companion.core.trajectory import mission as build_mission

        traj = _bounded(self.mission.trajectory, self.mission.duration_s)
        self._ground_ned_m = np.array(state.x_ned_m, dtype=float)
        self.reference = build_mission(self._ground_ned_m, traj, self.opt.climb_s, land=True,
                                       land_s=self.opt.land_s)
        self._ref_kind = "mission"
        self._t0_s = state.t_s

    def _start_landing(self) -> None:
        from sanm_companion.core import trajectory as tr

        st = self.source.last
        if st is None:
            return
        ground_z = float(self._ground_ned_m[2]) if self._ground_ned_m is not None else float(st.x_ned_m[2])
        start = np.array(st.x_ned_m, dtype=float)
        below = np.array([start[0], start[1], ground_z])
        dz = abs(ground_z - start[2])
        T = max(1.0, 2.461 * dz / self.opt.interrupt_land_speed_m_s)
        yaw = math.atan2(st.R[1, 0], st.R[0, 0])
        self.reference = tr.Sequence((("land", tr.PointToPoint(start, below, T, start_yaw_rad=yaw)),))
        self._ref_kind = "landing"
        self._t0_s = st.t_s
        self._hold_since = math.nan
        if self._ground_ned_m is None:
            self._ground_ned_m = below

    def _control(self, state, t_us: int, now: float) -> None:
        if self._pending_tlm is not None:  # a second state in one drain: the first one's telemetry first
            self._flush_telemetry()
        if self.reference is None:
            self._start_mission(state)
        t_rel = state.t_s - self._t0_s
        sub = self.reference.phase_at(max(0.0, t_rel))
        if sub != self._subphase:
            self._subphase = sub
            self._status(f"phase: {sub}" + (" (landing after interrupt)" if self._ref_kind == "landing" else ""))
        ref = self.reference.sample(max(0.0, t_rel))
        try:
            cst, out = self.ctrl.step(self.cst, state, ref)
            est = self.ctrl.estimates(cst, out)
            fault = None
            if self.controller_name != "geometric":
                fault = sf.output_fault(out, est, self.mission.nominal.mass_kg,
                                        self.mission.nominal.inertia_diag_kg_m2,
                                        self.opt.flight.safety.bounds)
        except ControlInputError:
            # duplicated / out-of-order / non-finite state: skip, count, keep the last command
            self.counts["skipped_input"] += 1
            self._last_t_us = t_us
            self._queue(t_us, self._output_cmd())
            return
        except ControlOutputError as exc:
            fault = f"{self.controller_name}: {exc}"
            cst = out = est = None
        if fault is not None:
            cst, out, est = self._fall_back(fault, state, ref)
            if out is None:  # even the baseline refused: keep the last command
                self._last_t_us = t_us
                self._queue(t_us, self._output_cmd())
                return
        self.cst = cst
        self._last_est = est
        self.counts["steps"] += 1
        self._last_cmd = np.asarray(out.motor_cmd, dtype=float)
        self._last_t_us = t_us
        self._queue(t_us, self._last_cmd)
        self._pending_tlm = (state, ref, out, est, sub, self.controller_name, self._stale_reported)
        self._after_step(state, sub, t_rel, out, now)

    def _fall_back(self, reason: str, state, ref):
        self.counts["fallbacks"] += 1
        self.fallback_reason = reason
        self._status(f"controller fault ({reason}): switching to geometric baseline", "critical")
        self.controller_name = "geometric"
        self.ctrl = self._factory("geometric", self.mission)
        cst = self.ctrl.initial_state()
        try:
            cst, out = self.ctrl.step(cst, state, ref)
        except (ControlInputError, ControlOutputError) as exc:
            self._status(f"geometric baseline refused this state: {exc}", "critical")
            self.cst = cst
            return cst, None, None
        return cst, out, self.ctrl.estimates(cst, out)

    def _flush_telemetry(self) -> None:
        args, self._pending_tlm = self._pending_tlm, None
        self._telemetry(*args)

    def _telemetry(self, state, ref, out, est, sub: str, controller_name: str, stale: bool) -> None:
        dt = math.nan if self._t_prev_step is None else state.t_s - self._t_prev_step
        self._t_prev_step = state.t_s
        phase_code = PHASE_CODES.get(sub, PHASE_CODES["land"] if sub == "hold" else PHASE_CODES["trajectory"])
        if stale:
            phase_code = PHASE_CODES["fallback"]
        values = layout.sanm_values(state.t_s, ref, out, est, layout.CONTROLLER_CODES[controller_name],
                                    phase_code, dt, psi_R(state.R, out.R_c))
        t_us = int(round(state.t_s * 1e6))
        fields = codec.debug_float_array_fields(t_us, layout.SANM_ARRAY_NAME, layout.SANM_ARRAY_ID,
                                                layout.pack(layout.SANM_ARRAY_ID, values))
        self.link.send_packet(_fast_pack(self.link.mav, codec.DEBUG_FLOAT_ARRAY_CLASS, fields))
        # low-rate NAMED_VALUE_FLOAT for ground stations (vehicle time)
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

    def _after_step(self, state, sub: str, t_rel: float, out, now: float) -> None:
        if self._ref_kind == "mission":
            t_traj = t_rel - self.opt.climb_s
            key = sub
            self.track.add(key, t_traj if sub == "trajectory" else t_rel, out.e_x_m, state.R, out.R_c,
                           out.saturated)
        else:
            self.track.add("interrupt_landing", t_rel, out.e_x_m, state.R, out.R_c, out.saturated)
        if sub == "hold":
            if not math.isfinite(self._hold_since):
                self._hold_since = state.t_s
                self.machine.on_reference_done(now)
            g = self._ground_ned_m
            on_ground = (abs(float(state.x_ned_m[2]) - float(g[2])) <= self.opt.landed_tol_m
                         and float(np.linalg.norm(state.v_ned_m_s)) <= self.opt.landed_speed_m_s)
            if self._landed_state is not None:  # the autopilot's land detector has the last word
                on_ground = on_ground and self._landed_state == 1  # MAV_LANDED_STATE_ON_GROUND
            if on_ground or state.t_s - self._hold_since > 5.0:
                if not on_ground:
                    self._status("landing reference finished but the vehicle is not on the ground", "warning")
                self._do(self.machine.on_mission_done(now), now)

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """Tracking summary of the flight (JSON-ready; NaN as None)."""
        traj_to = float(self.mission.duration_s)
        out = {
            "mission": self.mission.name, "controller": self.opt.controller or self.mission.controller.name,
            "controller_at_end": self.controller_name, "fallback_reason": self.fallback_reason,
            "exit_code": self.result_code, "exit_reason": self.result_reason,
            "settle_s": self.opt.settle_s, "trajectory_window_s": [self.opt.settle_s, traj_to],
            "counts": dict(self.counts),
            "link": dataclasses.asdict(self.link.counters) if self.link is not None else {},
            "states": {"accepted": self.source.n_states, "rejected": self.source.n_rejected}
            if self.source is not None else {},
            "phases": {},
        }
        for phase in ("takeoff", "trajectory", "land", "hold", "interrupt_landing"):
            if phase not in self.track.rows:
                continue
            if phase == "trajectory":
                mt = self.track.metrics(phase, self.opt.settle_s, traj_to)
            else:
                mt = self.track.metrics(phase)
            out["phases"][phase] = mt.as_dict()
        if self._last_est is not None:   # the estimates acting in the last step flown
            out["estimates"] = {k: np.atleast_1d(np.asarray(v, float)).tolist()
                                for k, v in self._last_est.items()}
        return json_safe(out)


def _default_factory(name: str, mission):
    from sanm_companion.core.controller import make_controller

    return make_controller(name, mission.controller_config, mission.nominal, J_known=mission.J_known)


def _bounded(traj, duration_s: float):
    """The trajectory flown for ``duration_s`` then brought to rest.

    A hover is held for ``duration_s``. A pattern given without its own ``duration_s``
    (unbounded) but with ``ramp_s > 0``
    gets ``duration_s + ramp_s``, so it is identical to the unbounded one for the first
    ``duration_s`` seconds (what ``sanm-companion sim`` flies and scores) and then slows
    to rest over ``ramp_s``; the landing starts from there.
    """
    d = float(getattr(traj, "duration_s", math.inf))
    if math.isfinite(d):
        return traj
    from sanm_companion.core.trajectory import Hover

    if isinstance(traj, Hover):   # always at rest: hold it for duration_s
        return dataclasses.replace(traj, duration_s=float(duration_s))
    ramp = float(getattr(traj, "ramp_s", 0.0) or 0.0)
    if ramp <= 0.0:
        raise ValueError("the mission's trajectory is unbounded and has no ramp_s to stop with; "
                         "give [trajectory] duration_s or ramp_s")
    return dataclasses.replace(traj, duration_s=float(duration_s) + ramp)


# ---------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``sanm-companion fly``."""
    g = parser.add_argument_group("connection")
    g.add_argument("--connect", default=DEFAULT_CONNECT, metavar="URL",
                   help=f"udpin:HOST:PORT or udpout:HOST:PORT (default {DEFAULT_CONNECT})")
    g.add_argument("--target-system", type=int, default=1, metavar="ID", help="autopilot system id (1)")
    g.add_argument("--target-component", type=int, default=1, metavar="ID", help="autopilot component id (1)")
    g.add_argument("--sysid", type=int, default=1, metavar="ID",
                   help="this companion's system id (default 1, the vehicle's; component is 191)")
    g = parser.add_argument_group("mission")
    g.add_argument("--mission", default=DEFAULT_MISSION, metavar="PATH",
                   help="mission or scenario file, or a built-in scenario name (default figure8_wind)")
    g.add_argument("--controller", choices=("sanm", "geometric", "geometric-integral"), default=None,
                   help="controller law (default: the mission's [controller].name)")
    g.add_argument("--climb-s", type=float, default=3.0, metavar="S", help="take-off time (3 s)")
    g.add_argument("--land-s", type=float, default=3.0, metavar="S", help="landing time (3 s)")
    g.add_argument("--settle-s", type=float, default=None, metavar="S",
                   help="trajectory time left out of the summary (default: the file's settle_s, else 0)")
    g = parser.add_argument_group("logging")
    g.add_argument("--log", default=None, metavar="PATH.tlog",
                   help="tlog of everything sent and received (default out/fly-<UTC time>.tlog)")
    g.add_argument("--no-log", action="store_true", help="write no tlog")
    g.add_argument("--summary-json", default=None, metavar="PATH", help="write the tracking summary as JSON")
    g = parser.add_argument_group("safety")
    g.add_argument("--stale-after-s", type=float, default=0.1, metavar="S",
                   help="state older than this is stale: hold the last command (0.1 s)")
    g.add_argument("--stale-grace-s", type=float, default=0.5, metavar="S",
                   help="hold this long, then ask for the failsafe mode and exit 4 (0.5 s)")
    g.add_argument("--failsafe", choices=sf.FAILSAFE_MODES, default="land",
                   help="mode to ask for when the state feed is lost (land)")
    g.add_argument("--heartbeat-timeout-s", type=float, default=3.0, metavar="S",
                   help="autopilot heartbeat silence that ends the flight, exit 3 (3 s)")
    g.add_argument("--on-refusal", choices=("retry", "abort"), default="retry",
                   help="arming/mode refused: retry (up to --attempts) or abort, exit 5 (retry)")
    g.add_argument("--attempts", type=int, default=3, metavar="N", help="refusals before aborting (3)")
    g.add_argument("--retry-interval-s", type=float, default=1.0, metavar="S", help="wait before a retry (1 s)")
    g.add_argument("--mass-ratio", type=float, nargs=2, default=(0.2, 5.0), metavar=("LO", "HI"),
                   help="m_bar / nominal mass outside [LO, HI] -> geometric fallback (0.2 5)")
    g.add_argument("--prestream-s", type=float, default=1.5, metavar="S",
                   help="vehicle time of neutral setpoints before arming (1.5 s)")
    g.add_argument("--connect-timeout-s", type=float, default=30.0, metavar="S",
                   help="wait this long for the autopilot, then exit 7 (30 s)")


def options_from_args(args: argparse.Namespace, mission, settle_default: float = 0.0) -> FlyOptions:
    """FlyOptions from parsed arguments (ValueError on a bad value)."""
    bounds = dataclasses.replace(sf.EstimateBounds(), mass_ratio=tuple(args.mass_ratio))
    safety = sf.SafetyConfig(stale_after_s=args.stale_after_s, stale_grace_s=args.stale_grace_s,
                             failsafe_mode=args.failsafe, heartbeat_timeout_s=args.heartbeat_timeout_s,
                             on_refusal=args.on_refusal, command_attempts=args.attempts,
                             retry_interval_s=args.retry_interval_s, bounds=bounds)
    if not (args.prestream_s >= 0 and args.connect_timeout_s > 0 and args.climb_s > 0 and args.land_s > 0):
        raise ValueError("--prestream-s must be >= 0; --connect-timeout-s, --climb-s, --land-s > 0")
    flight = fl.FlightConfig(control_rate_hz=mission.control_rate_hz, prestream_s=args.prestream_s,
                             connect_timeout_s=args.connect_timeout_s, safety=safety)
    log = None
    if not args.no_log:
        log = args.log or os.path.join("out", time.strftime("fly-%Y%m%dT%H%M%SZ.tlog", time.gmtime()))
    return FlyOptions(connect=args.connect, controller=args.controller, log_path=log,
                      summary_json=args.summary_json, target_system=args.target_system,
                      target_component=args.target_component, source_system=args.sysid,
                      climb_s=args.climb_s, land_s=args.land_s,
                      settle_s=settle_default if args.settle_s is None else args.settle_s, flight=flight)


def _settle_of(path: Path) -> float:
    from sanm_companion.config.validate import Table

    t = Table.load(path)
    v = t.data.get("settle_s", 0.0)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0


def format_summary(s: dict) -> str:
    """Readable tracking summary of :meth:`FlyDaemon.summary`."""
    lines = [f"mission {s['mission']}  controller {s['controller']}"
             + (f" -> {s['controller_at_end']} ({s['fallback_reason']})" if s.get("fallback_reason") else ""),
             f"exit {s['exit_code']}: {s['exit_reason']}"]
    lines.append(f"{'phase':<18}{'samples':>8}{'rmse_pos_m':>12}{'max_pos_m':>11}{'rmse_att_deg':>14}{'sat':>7}")
    for name, m in s["phases"].items():
        label = name
        if name == "trajectory":
            w = s["trajectory_window_s"]
            label = f"trajectory {w[0]:g}-{w[1]:g}s"

        def f(x, fmt):
            return "n/a" if x is None else format(x, fmt)
        lines.append(f"{label:<18}{m['n_samples']:>8}{f(m['rmse_pos_m'], '.4f'):>12}"
                     f"{f(m['max_pos_err_m'], '.4f'):>11}{f(m['rmse_att_deg'], '.3f'):>14}"
                     f"{f(m['saturation_frac'], '.3f'):>7}")
    c = s["counts"]
    lines.append(f"steps {c['steps']}, skipped inputs {c['skipped_input']}, re-sent setpoints "
                 f"{c['resent']}, fallbacks {c['fallbacks']}; link {s.get('link', {})}")
    if "estimates" in s:
        e = s["estimates"]
        lines.append("estimates: m_bar " + ", ".join(f"{x:.3f}" for x in e["m_bar_kg"]) + " kg; phi_x_bar "
                     + ", ".join(f"{x:.2f}" for x in e["phi_x_bar_m_s2"]) + " m/s^2")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Load the mission, fly, print the summary. Returns the exit code."""
    from sanm_companion.config.mission_file import load_mission
    from sanm_companion.config.paths import resolve_config
    from sanm_companion.config.validate import ConfigError
    from sanm_companion.mavlink.link import LinkError

    try:
        path = resolve_config(args.mission, "scenarios")
        mission = load_mission(path)
        opts = options_from_args(args, mission, _settle_of(path))
    except (ConfigError, ValueError) as exc:
        print(f"sanm-companion fly: error: {exc}", file=sys.stderr)
        return fl.EXIT_USAGE
    daemon = FlyDaemon(mission, opts)
    previous = {}

    def on_signal(signum, frame):
        daemon.request_interrupt()

    try:
        daemon.open()
    except (LinkError, OSError, ValueError) as exc:
        print(f"sanm-companion fly: error: {exc}", file=sys.stderr)
        daemon.close()
        return fl.EXIT_USAGE
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)
    try:
        code = daemon.run()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        summary = daemon.summary()
        daemon.close()
    print(format_summary(summary), flush=True)
    if opts.log_path:
        print(f"tlog: {opts.log_path}", flush=True)
    if opts.summary_json:
        Path(opts.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.summary_json).write_text(json.dumps(summary, indent=1))
    return code
