"""The fly daemon's flight state machine, as pure logic (no sockets, no clocks).

The daemon feeds it what it observed (autopilot HEARTBEATs, COMMAND_ACKs, STATUSTEXTs,
the state feed's rate and timestamps, signals, safety verdicts) with the wall time of
the observation, and carries out the actions it returns: send a command, report a
STATUSTEXT, finish with an exit code. The machine also says what the setpoint stream
must carry (:attr:`FlightMachine.output`):

* ``"none"``: send nothing (before the autopilot is found; after giving up);
* ``"neutral"``: all motors 0, streamed so the autopilot sees a live offboard feed
  before OFFBOARD is asked for (PX4 wants about 1 s of it), and so a lockstep vehicle
  advances;
* ``"control"``: the controller's command for the mission (or the landing);
* ``"idle"``: all motors 0 on the ground after landing, while disarming.

Phases::

    connect -> stream [-> setup] -> prestream -> arming -> offboard -> mission -> disarm -> done
                                                    \\          \\          \\-> landing (signal) -> disarm
                                                     \\-> abort: disarm -> done (exit code kept)
    (ArduPilot: ... -> prestream -> offboard (GUIDED) -> arming -> mission: the mode first)
    failsafe (state feed lost in flight): ask HOLD or LAND, then finish with EXIT_STATE_LOST
    control_lost (the loss-of-control monitor's failsafe rung): setpoints stop, ask HOLD or
        LAND, wait for the autopilot to disarm (or disarm on the ground), finish with
        EXIT_LOSS_OF_CONTROL

A mission that completes after the geometric fallback took over (a controller fault, or the
monitor's first rung) finishes with EXIT_FALLBACK, not EXIT_OK: exit 0 means the flight
stayed inside its limits on the law it was started with.

What differs between autopilots (mode numbers, the order of arming and mode, the state
messages asked for, the parameters set up before arming) is the
:class:`~sanm_companion.app.autopilots.AutopilotProfile` of the autopilot found, chosen from
its first HEARTBEAT; an autopilot without a profile is refused. ``setup`` (ArduPilot only)
reads the profile's parameters with PARAM_REQUEST_READ, sets the bits it needs with
PARAM_SET (only while disarmed: ArduCopter's GUID_OPTIONS must not change in flight) and
checks the PARAM_VALUE that answers; a parameter refused, missing or not verified refuses the
flight (EXIT_REFUSED) before anything is armed. It also waits for one of each of the
profile's sample messages (SCALED_PRESSURE). The parameters read come back to the daemon in
:class:`Configured`.

Timing: wall time for every I/O timeout (ACK, retries, connect), vehicle time (the
state messages' own clock) for the pre-stream length, so lockstep and real time
behave the same. The exit codes are listed in :data:`EXIT_CODES` and docs/daemon.md.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from sanm_companion.app.autopilots import PROFILES, PX4, AutopilotProfile, profile_for
from sanm_companion.app.safety import SafetyConfig, refusal_action
from sanm_companion.mavlink.codec import MAV_RESULT_NAMES, Heartbeat, mavlink

__all__ = [
    "FlightConfig", "FlightMachine", "SendCommand", "Report", "Finish", "EXIT_CODES", "SendParam",
    "Configured", "MAV_CMD_REQUEST_MESSAGE", "MAV_CMD_NAV_TAKEOFF",
    "EXIT_OK", "EXIT_INTERNAL", "EXIT_USAGE", "EXIT_HEARTBEAT_LOST", "EXIT_STATE_LOST",
    "EXIT_REFUSED", "EXIT_TAKEN_OVER", "EXIT_NO_VEHICLE", "EXIT_INTERRUPTED_TWICE",
    "EXIT_LOSS_OF_CONTROL", "EXIT_FALLBACK",
    "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_DO_SET_MODE", "MAV_CMD_SET_MESSAGE_INTERVAL",
    "MSG_ID_ODOMETRY", "mode_params",
]

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_HEARTBEAT_LOST = 3
EXIT_STATE_LOST = 4
EXIT_REFUSED = 5
EXIT_TAKEN_OVER = 6
EXIT_NO_VEHICLE = 7
EXIT_INTERRUPTED_TWICE = 8
EXIT_LOSS_OF_CONTROL = 9
EXIT_FALLBACK = 10

EXIT_CODES = {
    EXIT_OK: "mission flown (or interrupted) and the vehicle landed and disarmed",
    EXIT_INTERNAL: "internal error (a bug: the traceback is printed)",
    EXIT_USAGE: "bad command line or mission file (the message names the file and key)",
    EXIT_HEARTBEAT_LOST: "autopilot HEARTBEAT lost for heartbeat_timeout_s; setpoints stopped",
    EXIT_STATE_LOST: "state feed lost (stale beyond the grace); HOLD or LAND requested",
    EXIT_REFUSED: "the autopilot refused (or never acknowledged) arming, a mode change or disarming",
    EXIT_TAKEN_OVER: "the autopilot left OFFBOARD or disarmed during the flight",
    EXIT_NO_VEHICLE: "no autopilot HEARTBEAT, or no state stream at the rate asked for",
    EXIT_INTERRUPTED_TWICE: "second SIGINT/SIGTERM: LAND requested from the autopilot, daemon left",
    EXIT_LOSS_OF_CONTROL: "loss of control: the monitor stopped the setpoints and asked for HOLD or LAND",
    EXIT_FALLBACK: "mission flown and landed, but on the geometric fallback (controller fault or a limit breached)",
}

SUPPORTED_AUTOPILOTS = {k: p.name for k, p in PROFILES.items()}
"""MAV_AUTOPILOT values whose modes the daemon knows (HEARTBEAT.autopilot) -> name."""


def _autopilot_name(code: int) -> str:
    e = mavlink.enums["MAV_AUTOPILOT"].get(int(code))
    return e.name.replace("MAV_AUTOPILOT_", "") if e is not None else "unknown"


MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_NAV_TAKEOFF = 22
MAV_LANDED_STATE_ON_GROUND = 1
MSG_ID_ODOMETRY = 331
LANDED_DISARM_RETRY_S = 3.0
"""After a loss of control, on the ground and still armed: seconds between disarm requests
(an accepted disarm shows in the autopilot's next HEARTBEAT, 1 Hz on PX4 and ArduPilot)."""


def mode_params(name: str, profile: AutopilotProfile = PX4) -> tuple[float, float, float]:
    """DO_SET_MODE params for ``"offboard"``, ``"hold"``, ``"land"`` (PX4's unless ``profile``)."""
    return profile.mode_params(name)


@dataclass(frozen=True)
class SendCommand:
    """Send COMMAND_LONG ``command`` with ``params`` (label: for reports)."""

    command: int
    params: tuple
    confirmation: int
    label: str


@dataclass(frozen=True)
class Report:
    """Send a STATUSTEXT (and print it)."""

    text: str
    severity: str = "info"


@dataclass(frozen=True)
class SendParam:
    """Send PARAM_REQUEST_READ of ``name`` (``value`` None), or PARAM_SET ``name`` = ``value``."""

    name: str
    value: float | None = None
    param_type: int = 9


@dataclass(frozen=True)
class Configured:
    """Phase ``setup`` finished: ``params`` holds every parameter read (and set), name -> value."""

    params: dict


@dataclass(frozen=True)
class Finish:
    """Stop: the daemon closes the log and exits with ``code``."""

    code: int
    reason: str


@dataclass(frozen=True)
class FlightConfig:
    """Settings of the flight sequence.

    Attributes:
        control_rate_hz: the ODOMETRY rate asked for, Hz (one controller step per message).
        connect_timeout_s: wall time to wait for the autopilot's first HEARTBEAT.
        stream_timeout_s: wall time to wait for the feed at the rate, per request.
        stream_min_ratio: the measured feed rate must reach this share of the rate asked.
        stream_min_hz: or, if given, this rate (the output mode's floor: an autopilot that
            streams less than asked but enough for the mode is flown at its own rate).
        stream_min_states: states needed before the rate is judged.
        prestream_s: vehicle time of neutral setpoints before arming (PX4 wants ~1 s).
        command_timeout_s: wall time to wait for a COMMAND_ACK before resending.
        command_resends: resends of an unacknowledged command before giving up.
        confirm_timeout_s: wall time for the HEARTBEAT to show an accepted command's effect.
        control_lost_timeout_s: wall time to wait, after a loss of control, for the vehicle
            to be disarmed (by the autopilot or by us on the ground) before leaving it to
            the autopilot.
        liftoff_timeout_s: vehicle time for the autopilot's own take-off to leave the ground
            state (profiles with ``autopilot_liftoff``; ArduCopter needs about 3 s).
        landed_wait_s: wall time after asking for LAND (profiles with ``disarm_by_land_mode``)
            before a plain disarm if the vehicle is still armed.
        safety: the :class:`SafetyConfig` (refusal policy, failsafe mode, ...).
    """

    control_rate_hz: float = 250.0
    connect_timeout_s: float = 30.0
    stream_timeout_s: float = 3.0
    stream_min_ratio: float = 0.8
    stream_min_hz: float | None = None
    stream_min_states: int = 20
    prestream_s: float = 1.5
    command_timeout_s: float = 1.0
    command_resends: int = 3
    confirm_timeout_s: float = 3.0
    control_lost_timeout_s: float = 60.0
    liftoff_timeout_s: float = 10.0
    landed_wait_s: float = 10.0
    safety: SafetyConfig = SafetyConfig()


@dataclass
class _Pending:
    command: int
    params: tuple
    label: str
    sent_s: float
    confirmation: int = 0
    refusals: int = 0
    retry_at_s: float = math.nan  # set after a refusal: resend then
    acked_s: float = math.nan     # ACCEPTED at this time; the HEARTBEAT must confirm


class FlightMachine:
    """The flight sequence. Feed it observations; carry out the returned actions.

    Args:
        cfg: :class:`FlightConfig`.

    Attributes:
        phase: current phase name (see the module docstring).
        output: what the setpoint stream carries now (``none/neutral/control/idle``).
        armed, mode: the autopilot's state from its last HEARTBEAT.
        finished: the :class:`Finish` once the machine has stopped, else ``None``.
    """

    def __init__(self, cfg: FlightConfig = FlightConfig()):
        self.cfg = cfg
        self.phase = "idle"
        self.output = "none"
        self.armed = False
        self.mode = ""
        self.finished: Finish | None = None
        self.interrupts = 0
        self._phase_since_s = math.nan
        self._pending: _Pending | None = None
        self._stream_requests = 0
        self._prestream_t0: float | None = None
        self._exit_after_disarm = EXIT_OK
        self._exit_reason = "mission complete"
        self._texts: deque = deque(maxlen=8)
        self._reference_done = False
        self.fallback_reason = ""
        self.control_lost_reason = ""
        self.autopilot: int | None = None
        self.profile: AutopilotProfile = PX4
        self.stream_rate_hz = math.nan
        self._stream_queue: list = []     # stream requests of this round not sent yet
        self.params: dict = {}            # phase setup: parameters read (name -> value)
        self._setup_queue: list = []      # phase setup: (kind, item) still to do
        self._setup_item: tuple[str, Any] | None = None   # the one in progress
        self._setup_sent_s = math.nan
        self._setup_sends = 0
        self._samples_seen: set = set()
        self.samples_needed: set | None = None     # None: all of the profile's samples
        self.landed_state: int | None = None       # the autopilot's EXTENDED_SYS_STATE landed_state
        self.liftoff_alt_m = 1.0                   # MAV_CMD_NAV_TAKEOFF altitude (the daemon sets it)
        self._liftoff_t0: float | None = None      # vehicle time the liftoff phase began
        self._disarm_due = False                   # a plain disarm follows LAND (disarm_by_land_mode)
        self._landed_disarm_s = -math.inf          # control_lost: the last disarm sent on the ground

    # ------------------------------------------------------------------ helpers
    def _enter(self, phase: str, now_s: float, output: str | None = None) -> None:
        self.phase = phase
        self._phase_since_s = now_s
        if output is not None:
            self.output = output

    def _command(self, command: int, params: tuple, label: str, now_s: float) -> SendCommand:
        self._pending = _Pending(command, tuple(params), label, now_s)
        return SendCommand(command, tuple(params), 0, label)

    def _finish(self, code: int, reason: str, severity: str = "info") -> list:
        self.finished = Finish(code, reason)
        self.output = "none"
        self._pending = None
        self._enter("done", self._phase_since_s)
        return [Report(reason, severity), self.finished]

    def _reasons(self, now_s: float) -> str:
        recent = [t for (ts, t) in self._texts if now_s - ts <= 3.0]
        return "; ".join(recent)

    def _disarm(self, now_s: float, code: int, reason: str) -> list:
        self._exit_after_disarm = code
        self._exit_reason = reason
        self._enter("disarm", now_s, "idle")
        P = self.profile
        if P.disarm_by_land_mode and self.armed and self.landed_state != MAV_LANDED_STATE_ON_GROUND:
            self._disarm_due = True
            label = P.mode_label("land")
            return [Report(f"disarming ({reason}): asking for {label}, which lands and disarms "
                           f"({P.name} does not see the vehicle landed in {P.mode_label('offboard')})"),
                    self._command(MAV_CMD_DO_SET_MODE, P.mode_params("land"), label, now_s)]
        self._disarm_due = False
        return [Report(f"disarming ({reason})"),
                self._command(MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), "disarm", now_s)]

    def _send_due_disarm(self, now_s: float, why: str) -> list:
        self._disarm_due = False
        return [Report(f"disarming ({why})"), self._command(MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), "disarm", now_s)]

    def on_landed_state(self, landed_state: int, now_s: float) -> list:
        """The autopilot's EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE)."""
        self.landed_state = int(landed_state)
        if self.finished:
            return []
        if self.phase == "liftoff" and self.landed_state not in (0, MAV_LANDED_STATE_ON_GROUND):
            self._pending = None
            self._enter("mission", now_s, "control")
            return [Report("the autopilot's take-off left the ground state: mission start")]
        if (self.phase == "disarm" and self._disarm_due and self.landed_state == MAV_LANDED_STATE_ON_GROUND
                and (self._pending is None or self._pending.command != MAV_CMD_COMPONENT_ARM_DISARM)):
            return self._send_due_disarm(now_s, "the autopilot reports the vehicle on the ground")
        return []

    @property
    def airborne_phase(self) -> bool:
        """True in the phases where the controller flies the vehicle."""
        return self.phase in ("mission", "landing")

    # ------------------------------------------------------------------ inputs
    def start(self, now_s: float) -> list:
        """Begin: wait for the autopilot."""
        self._enter("connect", now_s, "none")
        return [Report("waiting for the autopilot heartbeat")]

    def on_statustext(self, text: str, now_s: float) -> None:
        """Remember an autopilot STATUSTEXT (reasons for refusals)."""
        self._texts.append((now_s, text))

    def on_heartbeat(self, hb: Heartbeat, now_s: float) -> list:
        """An autopilot HEARTBEAT."""
        if self.finished:
            return []
        was_armed, self.armed, self.mode = self.armed, hb.armed, hb.mode
        acts: list = []
        if self.phase == "connect" and hb.autopilot not in SUPPORTED_AUTOPILOTS:
            return self._finish(EXIT_NO_VEHICLE, f"the autopilot is {_autopilot_name(hb.autopilot)} "
                                f"(MAV_AUTOPILOT {hb.autopilot}); this daemon has mode mappings for "
                                + ", ".join(f"{v} ({k})" for k, v in SUPPORTED_AUTOPILOTS.items()), "error")
        P = self.profile
        if self.phase == "connect":
            self.autopilot = hb.autopilot
            prof = profile_for(hb.autopilot)
            assert prof is not None   # a supported autopilot (refused above otherwise)
            self.profile = P = prof
            self._enter("stream", now_s, "neutral")
            self._stream_requests = 1
            acts.append(Report(f"autopilot found: {P.name} ({hb.mode}, {'armed' if hb.armed else 'disarmed'}); "
                               f"asking for {P.state_messages} at {P.state_rate_hz(self.cfg.control_rate_hz):g} Hz"))
            acts += self._stream_round(now_s)
        elif self.phase == "arming" and hb.armed and not P.mode_before_arming:
            self._pending = None
            self._enter("offboard", now_s)
            acts.append(Report(f"armed; asking for {P.mode_label('offboard')}"))
            acts.append(self._command(MAV_CMD_DO_SET_MODE, P.mode_params("offboard"), P.mode_label("offboard"),
                                      now_s))
        elif self.phase == "arming" and hb.armed:   # mode first (ArduPilot): armed in it is the start
            acts += self._armed_in_mode(hb, now_s, P)
        elif self.phase == "offboard" and hb.offboard and hb.armed:
            self._pending = None
            self._enter("mission", now_s, "control")
            acts.append(Report(f"{hb.mode}: mission start"))
        elif self.phase == "offboard" and hb.offboard and P.mode_before_arming:
            self._pending = None
            self._enter("arming", now_s)
            acts.append(Report(f"{hb.mode}; arming"))
            acts.append(self._command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arming", now_s))
        elif self.phase == "offboard" and was_armed and not hb.armed:
            acts += self._finish(EXIT_REFUSED, f"autopilot disarmed before {P.mode_label('offboard')} "
                                 f"({self._reasons(now_s) or 'no reason given'})", "error")
        elif self.airborne_phase:
            acts += self._airborne_heartbeat(hb, P)
        elif self.phase == "control_lost" and not hb.armed:
            acts += self._finish(EXIT_LOSS_OF_CONTROL, f"loss of control ({self.control_lost_reason}); "
                                 f"{self.cfg.safety.failsafe_mode.upper()} requested, vehicle disarmed",
                                 "critical")
        elif (self.phase == "disarm" and hb.armed and self._pending is not None
              and self._pending.command == MAV_CMD_DO_SET_MODE and P.is_mode(hb, "land")):
            self._pending = None   # LAND shown: the autopilot lands and disarms (or landed_wait_s)
        elif self.phase in ("disarm", "failsafe") and not hb.armed:
            acts += self._finish(self._exit_after_disarm, f"disarmed: {self._exit_reason}",
                                 "info" if self._exit_after_disarm == EXIT_OK else "warning")
        return acts

    def _armed_in_mode(self, hb: Heartbeat, now_s: float, P: AutopilotProfile) -> list:
        """on_heartbeat, phase "arming", armed, the mode set before arming (ArduPilot): the
        autopilot's take-off (autopilot_liftoff), the mission, or a disarm if it left the mode."""
        acts: list = []
        self._pending = None
        if hb.offboard and P.autopilot_liftoff:
            self._enter("liftoff", now_s, "none")
            self._liftoff_t0 = None
            acts.append(Report(f"armed in {hb.mode}; the autopilot's take-off to {self.liftoff_alt_m:.2f} m "
                               "clears its landed state, the mission starts when it has"))
            acts.append(self._command(MAV_CMD_NAV_TAKEOFF,
                                      (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(self.liftoff_alt_m)),
                                      "TAKEOFF", now_s))
        elif hb.offboard:
            self._enter("mission", now_s, "control")
            acts.append(Report(f"armed in {hb.mode}: mission start"))
        else:
            acts += self._disarm(now_s, EXIT_TAKEN_OVER, f"armed, but the autopilot left "
                                 f"{P.mode_label('offboard')} (now {hb.mode}) before take-off")
        return acts

    def _airborne_heartbeat(self, hb: Heartbeat, P: AutopilotProfile) -> list:
        """on_heartbeat in an airborne phase: finish if the autopilot disarmed (after landing:
        the mission's completion) or left the offboard mode; else nothing."""
        acts: list = []
        if not hb.armed and self._reference_done:
            code, reason = self._completion()
            acts += self._finish(code, f"autopilot disarmed after landing ({reason})",
                                 "info" if code == EXIT_OK else "warning")
        elif not hb.armed:
            acts += self._finish(EXIT_TAKEN_OVER, "autopilot disarmed during the flight", "critical")
        elif not hb.offboard:
            acts += self._finish(EXIT_TAKEN_OVER, f"autopilot left {P.mode_label('offboard')} (now {hb.mode})",
                                 "critical")
        return acts

    def _stream_round(self, now_s: float) -> list:
        """Send the first of this round's SET_MESSAGE_INTERVAL requests (the rest follow their ACKs)."""
        self._stream_queue = list(self.profile.stream_requests(self.cfg.control_rate_hz))
        return self._next_stream_request(now_s)

    def _next_stream_request(self, now_s: float) -> list:
        self._pending = None
        if not self._stream_queue:
            return []
        msg_id, interval_us, name = self._stream_queue.pop(0)
        return [self._command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), float(interval_us)),
                              f"{name} interval", now_s)]

    def on_ack(self, command: int, result: int, now_s: float) -> list:
        """A COMMAND_ACK for ``command`` with MAV_RESULT ``result``."""
        p = self._pending
        if self.finished or p is None or p.command != command:
            return []
        name = MAV_RESULT_NAMES.get(result, str(result))
        if result == 5:  # IN_PROGRESS: keep waiting
            p.sent_s = now_s
            return []
        if result == 0:
            p.retry_at_s = math.nan
            p.sent_s = math.inf  # acknowledged: no resend; the phase waits for the HEARTBEAT
            p.acked_s = now_s
            if self.phase == "stream":
                return self._next_stream_request(now_s)
            elif self.phase == "failsafe":
                return self._finish(EXIT_STATE_LOST, f"state feed lost; autopilot accepted {p.label}",
                                    "critical")
            elif self.phase == "liftoff":
                self._pending = None   # the landed state decides (on_landed_state, on_state)
                return []
            elif self.phase == "control_lost":
                self._pending = None   # the autopilot flies now; the disarm ends the flight
                if command == MAV_CMD_COMPONENT_ARM_DISARM:
                    return [Report("autopilot accepted the disarm; waiting for its HEARTBEAT to show it",
                                   "warning")]
                return [Report(f"autopilot accepted {p.label}; waiting for it to land and disarm", "warning")]
            return []
        # refused
        if self.phase == "stream":
            return [Report(f"{p.label} request {name}; checking whether the feed "
                           "arrives anyway", "warning")] + self._next_stream_request(now_s)
        if self.phase == "failsafe":
            return self._finish(EXIT_STATE_LOST, f"state feed lost; autopilot refused {p.label}: {name}",
                                "critical")
        p.refusals += 1
        why = self._reasons(now_s)
        text = f"{p.label} refused: {name}" + (f" ({why})" if why else "")
        if refusal_action(p.refusals, self.cfg.safety) == "retry":
            p.retry_at_s = now_s + self.cfg.safety.retry_interval_s
            p.sent_s = math.inf
            return [Report(f"{text}; retry {p.refusals}/{self.cfg.safety.command_attempts - 1} "
                           f"in {self.cfg.safety.retry_interval_s:g} s", "warning")]
        return self._give_up(text, now_s)

    def _give_up(self, text: str, now_s: float) -> list:
        if self.phase == "control_lost":
            return self._finish(EXIT_LOSS_OF_CONTROL, f"loss of control ({self.control_lost_reason}); "
                                f"{text}", "critical")
        if self.phase in ("offboard", "liftoff") and self.armed:
            return [Report(text, "error")] + self._disarm(now_s, EXIT_REFUSED, text)
        return self._finish(EXIT_REFUSED, text, "error")

    def on_state_rate(self, rate_hz: float, n_states: int, now_s: float) -> list:
        """The feed's measured rate (vehicle time) and count; judged in phase ``stream``."""
        if self.phase != "stream" or self.finished:
            return []
        need = (self.cfg.stream_min_hz if self.cfg.stream_min_hz is not None
                else self.cfg.stream_min_ratio * self.profile.state_rate_hz(self.cfg.control_rate_hz))
        if n_states >= self.cfg.stream_min_states and math.isfinite(rate_hz) and rate_hz >= need:
            if self._stream_queue or self._pending is not None:   # the other requests go out first
                return []
            self.stream_rate_hz = rate_hz
            asked = self.profile.state_rate_hz(self.cfg.control_rate_hz)
            report = Report(f"state feed at {rate_hz:.0f} Hz (asked {asked:g}, need {need:g})")
            if self.profile.params or self.profile.samples:
                return [report] + self._begin_setup(now_s)
            return [report] + self._begin_prestream(now_s)
        if now_s - self._phase_since_s > self.cfg.stream_timeout_s * self._stream_requests:
            if self._stream_requests > self.cfg.command_resends:
                got = f"{rate_hz:.0f} Hz" if math.isfinite(rate_hz) else "nothing"
                return self._finish(EXIT_NO_VEHICLE, f"state feed: got {got} after {self._stream_requests} "
                                    f"requests, need {need:.0f} Hz", "error")
            self._stream_requests += 1
            return self._stream_round(now_s)
        return []

    def _begin_prestream(self, now_s: float) -> list:
        self._pending = None
        self._enter("prestream", now_s, "neutral")
        self._prestream_t0 = None
        return [Report("pre-streaming setpoints")]

    # ------------------------------------------------------------------ setup (parameters)
    def _begin_setup(self, now_s: float) -> list:
        self._pending = None
        self._enter("setup", now_s, "neutral")
        self.params = {}
        self._setup_queue = [("read", p) for p in self.profile.params]
        self._setup_queue += [("sample", name) for name in self.profile.samples
                              if self.samples_needed is None or name in self.samples_needed]
        names = ", ".join(p.name for p in self.profile.params)
        return [Report(f"reading {self.profile.name} parameters {names}")] + self._next_setup(now_s)

    def _next_setup(self, now_s: float) -> list:
        while self._setup_queue:
            kind, item = self._setup_queue.pop(0)
            if kind == "sample" and item in self._samples_seen:
                continue
            self._setup_item, self._setup_sent_s, self._setup_sends = (kind, item), now_s, 1
            return self._setup_send()
        self._setup_item = None
        acts: list = [Configured(dict(self.params))]
        return acts + self._begin_prestream(now_s)

    def _setup_send(self) -> list:
        assert self._setup_item is not None   # every caller has just set or checked it
        kind, item = self._setup_item
        if kind == "read":
            return [SendParam(item.name, None, item.param_type)]
        if kind == "set":
            setting, value = item
            return [SendParam(setting.name, float(value), setting.param_type)]
        msg_id = self.profile.samples[item]
        return [SendCommand(MAV_CMD_REQUEST_MESSAGE, (float(msg_id),), self._setup_sends - 1, f"{item} request")]

    def on_param_value(self, name: str, value: float, now_s: float) -> list:
        """A PARAM_VALUE (name, value) from the autopilot."""
        if self.finished or self.phase != "setup" or self._setup_item is None:
            return []
        kind, item = self._setup_item
        if kind == "read" and item.name == name:
            if not math.isfinite(value):
                return self._finish(EXIT_REFUSED, f"parameter {name} reads {value!r}: not a number", "error")
            self.params[name] = value
            bits = item.set_bits
            if bits and (int(value) & bits) != bits:
                if self.armed:
                    return self._finish(EXIT_REFUSED, f"{name} is {int(value)} (needs bits {bits} set: {item.why}) "
                                        "and the vehicle is already armed: it is only changed before arming",
                                        "error")
                target = int(value) | bits
                self._setup_item, self._setup_sent_s, self._setup_sends = ("set", (item, target)), now_s, 1
                return [Report(f"setting {name} {int(value)} -> {target} ({item.why})")] + self._setup_send()
            return self._next_setup(now_s)
        if kind == "set" and item[0].name == name:
            setting, target = item
            if int(round(value)) != int(target):
                return self._finish(EXIT_REFUSED, f"{name} set to {target} but the autopilot reports "
                                    f"{value:g}: flight refused ({setting.why})", "error")
            self.params[name] = value
            return [Report(f"{name} = {int(target)} verified")] + self._next_setup(now_s)
        return []

    def on_sample(self, kind: str, now_s: float) -> list:
        """A message the setup may wait for (the profile's ``samples``) arrived."""
        self._samples_seen.add(kind)
        if (self.finished or self.phase != "setup" or self._setup_item is None
                or self._setup_item != ("sample", kind)):
            return []
        return self._next_setup(now_s)

    def _poll_setup(self, now_s: float) -> list:
        if self._setup_item is None or now_s - self._setup_sent_s <= self.cfg.command_timeout_s:
            return []
        kind, item = self._setup_item
        if self._setup_sends > self.cfg.command_resends:
            what = {"read": f"parameter {getattr(item, 'name', '')}: no PARAM_VALUE",
                    "set": f"{item[0].name} set to {item[1]}: not verified (no PARAM_VALUE)" if kind == "set" else "",
                    "sample": f"no {item} from the autopilot"}[kind]
            return self._finish(EXIT_REFUSED, f"{what} after {self._setup_sends} requests: flight refused",
                                "error")
        self._setup_sends += 1
        self._setup_sent_s = now_s
        return self._setup_send()

    def on_state(self, t_s: float, now_s: float) -> list:
        """A state with vehicle time ``t_s`` (drives the pre-stream length and the liftoff timeout)."""
        if self.phase == "liftoff" and not self.finished:
            if self._liftoff_t0 is None or t_s < self._liftoff_t0:
                self._liftoff_t0 = t_s
            if t_s - self._liftoff_t0 > self.cfg.liftoff_timeout_s:
                text = (f"the autopilot's take-off did not leave the ground state within "
                        f"{self.cfg.liftoff_timeout_s:g} s (landed state {self.landed_state})")
                return [Report(text, "error")] + self._disarm(now_s, EXIT_REFUSED, text)
            return []
        if self.phase != "prestream" or self.finished:
            return []
        if self._prestream_t0 is None or t_s < self._prestream_t0:
            self._prestream_t0 = t_s
        if t_s - self._prestream_t0 >= self.cfg.prestream_s:
            P = self.profile
            label = P.mode_label("offboard")
            if self.armed or P.mode_before_arming:  # armed already (by someone else), or mode first
                self._enter("offboard", now_s)
                return [Report(("already armed; " if self.armed else "") + f"asking for {label}"),
                        self._command(MAV_CMD_DO_SET_MODE, P.mode_params("offboard"), label, now_s)]
            self._enter("arming", now_s)
            return [Report("arming"), self._command(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arming", now_s)]
        return []

    def on_reference_done(self, now_s: float) -> None:
        """The landing reference has reached the ground point (the vehicle may still settle):
        from now on an autopilot disarm (its land detector) ends the flight normally."""
        if self.airborne_phase:
            self._reference_done = True

    def on_mission_done(self, now_s: float) -> list:
        """The reference is finished and the vehicle is on the ground."""
        if not self.airborne_phase or self.finished:
            return []
        code, reason = self._completion()
        return [Report(f"landed: {reason}")] + self._disarm(now_s, code, reason)

    def _completion(self) -> tuple[int, str]:
        reason = "mission complete" if self.phase == "mission" else "landed after interrupt"
        if self.fallback_reason:
            return EXIT_FALLBACK, f"{reason} on the geometric fallback ({self.fallback_reason})"
        return EXIT_OK, reason

    def on_interrupt(self, now_s: float) -> list:
        """SIGINT or SIGTERM. The first lands (or disarms, or quits on the ground); the
        second asks the autopilot to LAND and leaves."""
        self.interrupts += 1
        if self.finished:
            return []
        if self.interrupts >= 2:
            acts = [SendCommand(MAV_CMD_DO_SET_MODE, self.profile.mode_params("land"), 0,
                                self.profile.mode_label("land"))]
            return acts + self._finish(EXIT_INTERRUPTED_TWICE, "interrupted again: LAND requested "
                                       "from the autopilot", "warning")
        if self.phase in ("idle", "connect", "stream", "setup", "prestream"):
            return self._finish(EXIT_OK, "interrupted before arming")
        if self.phase in ("arming", "offboard", "liftoff"):
            return self._disarm(now_s, EXIT_OK, "interrupted before take-off")
        if self.phase == "mission":
            self._reference_done = False
            self._enter("landing", now_s, "control")
            return [Report("interrupted: landing", "warning")]
        return []

    def on_fallback(self, reason: str, now_s: float) -> list:
        """The geometric baseline took over (fault or monitor): the flight is no longer clean."""
        if not self.fallback_reason:
            self.fallback_reason = reason
        return []

    def on_mission_refused(self, reason: str, now_s: float) -> list:
        """The mission cannot be flown from where the vehicle is (checked before arming):
        finish with EXIT_USAGE, nothing armed."""
        if self.finished or self.phase not in ("stream", "setup", "prestream"):
            return []
        return self._finish(EXIT_USAGE, f"mission refused: {reason}", "error")

    def refuse(self, reason: str, now_s: float) -> list:
        """The daemon cannot fly what the autopilot reported (before arming): finish with EXIT_REFUSED."""
        if self.finished or self.phase not in ("stream", "setup", "prestream"):
            return []
        return self._finish(EXIT_REFUSED, reason, "error")

    def on_loss_of_control(self, reason: str, now_s: float) -> list:
        """The monitor's failsafe rung: stop the setpoints and ask for the failsafe mode."""
        if self.finished or not self.airborne_phase:
            return []
        mode = self.cfg.safety.failsafe_mode
        self.control_lost_reason = reason
        self._enter("control_lost", now_s, "none")
        label = self.profile.mode_label(mode)
        return [Report(f"loss of control ({reason}): setpoints stopped, asking for {label}",
                       "critical"),
                self._command(MAV_CMD_DO_SET_MODE, self.profile.mode_params(mode), label, now_s)]

    def on_landed(self, now_s: float) -> list:
        """The vehicle is on the ground while the autopilot flies the failsafe mode: disarm."""
        if self.finished or self.phase != "control_lost" or not self.armed:
            return []
        if self._pending is not None and self._pending.command == MAV_CMD_COMPONENT_ARM_DISARM:
            return []
        # an accepted disarm shows in the next HEARTBEAT (1 Hz): ask again only after that
        if now_s - self._landed_disarm_s < LANDED_DISARM_RETRY_S:
            return []
        first = self._landed_disarm_s == -math.inf
        self._landed_disarm_s = now_s
        text = ("on the ground after the loss of control: disarming" if first else
                "on the ground after the loss of control, still armed: asking again to disarm")
        return [Report(text, "warning"),
                self._command(MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), "disarm", now_s)]

    def on_heartbeat_lost(self, now_s: float) -> list:
        """No autopilot HEARTBEAT for the timeout: stop the setpoints and finish."""
        if self.finished or self.phase in ("idle", "connect"):
            return []
        if self.phase == "failsafe":  # the feed went first, then the autopilot itself
            return self._finish(EXIT_HEARTBEAT_LOST, "state feed lost, then the autopilot heartbeat: "
                                f"{self.cfg.safety.failsafe_mode.upper()} requested, no answer", "critical")
        return self._finish(EXIT_HEARTBEAT_LOST, "autopilot heartbeat lost: setpoints stopped",
                            "critical")

    def on_state_lost(self, now_s: float) -> list:
        """The feed stayed stale beyond the grace."""
        if self.finished or self.phase in ("idle", "connect", "stream", "failsafe"):
            return []
        if self.airborne_phase:
            mode = self.cfg.safety.failsafe_mode
            self._enter("failsafe", now_s, "none")
            self._exit_after_disarm = EXIT_STATE_LOST
            self._exit_reason = "state feed lost"
            label = self.profile.mode_label(mode)
            return [Report(f"state feed lost: setpoints stopped, asking for {label}", "critical"),
                    self._command(MAV_CMD_DO_SET_MODE, self.profile.mode_params(mode), label, now_s)]
        if self.armed:
            return self._disarm(now_s, EXIT_STATE_LOST, "state feed lost before take-off")
        return self._finish(EXIT_STATE_LOST, "state feed lost before arming", "error")

    def poll(self, now_s: float) -> list:
        """Timeouts and retries; call every loop turn."""
        if self.finished:
            return []
        if self.phase == "connect" and now_s - self._phase_since_s > self.cfg.connect_timeout_s:
            return self._finish(EXIT_NO_VEHICLE, f"no autopilot heartbeat within "
                                f"{self.cfg.connect_timeout_s:g} s", "error")
        if self.phase == "control_lost" and now_s - self._phase_since_s > self.cfg.control_lost_timeout_s:
            return self._finish(EXIT_LOSS_OF_CONTROL, f"loss of control ({self.control_lost_reason}); "
                                f"vehicle still armed after {self.cfg.control_lost_timeout_s:g} s, left to "
                                "the autopilot", "critical")
        if self.phase == "setup":
            return self._poll_setup(now_s)
        if self.phase == "liftoff" and now_s - self._phase_since_s > 3.0 * self.cfg.liftoff_timeout_s:
            text = (f"the autopilot's take-off did not leave the ground state within "
                    f"{3.0 * self.cfg.liftoff_timeout_s:g} s of wall time (no state feed?)")
            return [Report(text, "error")] + self._disarm(now_s, EXIT_REFUSED, text)
        if (self.phase == "disarm" and self._disarm_due and now_s - self._phase_since_s > self.cfg.landed_wait_s
                and (self._pending is None or self._pending.command != MAV_CMD_COMPONENT_ARM_DISARM)):
            return self._send_due_disarm(now_s, f"still armed {self.cfg.landed_wait_s:g} s after asking for "
                                         f"{self.profile.mode_label('land')}")
        p = self._pending
        if p is None:
            return []
        if math.isfinite(p.acked_s) and now_s - p.acked_s > self.cfg.confirm_timeout_s:
            return self._give_up(f"{p.label} accepted but the heartbeat did not show it within "
                                 f"{self.cfg.confirm_timeout_s:g} s", now_s)
        if math.isfinite(p.retry_at_s) and now_s >= p.retry_at_s:
            p.retry_at_s = math.nan
            p.sent_s = now_s
            p.confirmation = 0
            return [SendCommand(p.command, p.params, 0, p.label)]
        if math.isfinite(p.sent_s) and now_s - p.sent_s > self.cfg.command_timeout_s:
            if p.confirmation >= self.cfg.command_resends:
                if self.phase == "stream":  # the rate check decides
                    return [Report(f"no ACK for the {p.label} request", "warning")] + self._next_stream_request(now_s)
                if self.phase == "failsafe":
                    return self._finish(EXIT_STATE_LOST, f"state feed lost; no ACK for {p.label}",
                                        "critical")
                return self._give_up(f"no ACK for {p.label} after {p.confirmation + 1} sends", now_s)
            p.confirmation += 1
            p.sent_s = now_s
            return [SendCommand(p.command, p.params, p.confirmation, p.label)]
        return []
