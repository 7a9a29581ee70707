"""What the daemon must know about each autopilot family: one small profile each (pure data).

The flight machine (:mod:`sanm_companion.app.flight`) and the daemon
(:mod:`sanm_companion.app.fly`) are the same for every autopilot; what differs is here:

=====================  =====================================  ==========================================
                       PX4 (MAV_AUTOPILOT 12)                  ArduPilot / ArduCopter (MAV_AUTOPILOT 3)
=====================  =====================================  ==========================================
offboard mode          OFFBOARD (main 6)                       GUIDED (4); GUIDED_NOGPS (20) counts too
hold / land            AUTO.LOITER (4/3) / AUTO.LAND (4/6)     BRAKE (17) / LAND (9)
order                  arm, then OFFBOARD (PX4 wants the       GUIDED, then arm (ArduCopter arms in
                       setpoint stream first)                  GUIDED; no pre-stream rule)
state messages         ODOMETRY (331)                          LOCAL_POSITION_NED (32) +
                                                               ATTITUDE_QUATERNION (31), paired by stamp
set up before arming   nothing                                 GUID_OPTIONS bit 3 (thrust = throttle),
                                                               read MOT_THST_EXPO, MOT_SPIN_MIN/MAX,
                                                               ATC_ANGLE_BOOST, GUID_TIMEOUT,
                                                               BARO_GND_TEMP; one
                                                               SCALED_PRESSURE (air-density ratio)
``--output auto``      rates                                   attitude
attitude setpoint      R_c led by Omega_c / k_att, no rate     R_c, no lead, no rate feed-forward
                       feed-forward (PX4 takes none)           (``--rate-ff setpoint`` sends the rate
                                                               of the setpoints: ArduCopter keeps
                                                               integrating it for GUID_TIMEOUT if
                                                               the companion dies; see below)
k_att (rates)          PX4's MC_*_P 6.5, 6.5, 2.8              ArduCopter's ATC_ANG_RLL/PIT_P 4.5, 4.5;
                                                               yaw 2 (``ARDUCOPTER_ATTITUDE_P_GAINS``)
rate lead (rates)      80 ms, PX4's measured rate-loop lag     none (not measured)
                       (``PX4_RATE_LOOP_LAG_S``)
=====================  =====================================  ==========================================

**Take-off on ArduCopter 4.5.** In GUIDED with SET_ATTITUDE_TARGET, ArduCopter 4.5.7 detects a
take-off only from a positive *climb rate* (``ModeGuided::angle_control_run``); with
``GUID_OPTIONS`` bit 3 (thrust) nothing clears its landed flag but the land detector, which
then raises "Internal Errors 0x100000" (flow_of_control: "take-off should be detected at the
flight mode level"; seen on the first flight here), and an internal error refuses every later
arming until ArduPilot restarts. After arming it also holds the motors for 2 s
(ARMING_DELAY_SEC) and spools them up (MOT_SPOOL_TIME), about 3 s in which a take-off reference
would run ahead of a vehicle that cannot move (it did: 1.8 m of error and a wound-up
controller). So the daemon asks for ArduCopter's own take-off (MAV_CMD_NAV_TAKEOFF to the
trajectory's start height), sends no setpoint meanwhile, and starts the mission (SANM's
take-off from the ground point) the moment ArduCopter reports it left the ground state
(EXTENDED_SYS_STATE TAKEOFF): its landed flag is then cleared by the flight mode, at the end of
its spool-up, with the vehicle still on the ground; the first SET_ATTITUDE_TARGET ends
ArduCopter's take-off. Later ArduPilot releases test the thrust too.

Hold on ArduPilot is **BRAKE**, not LOITER (ours): LOITER takes its climb rate and position
changes from the pilot's sticks, so with the throttle stick low, or no RC at all (SITL: RC3
rests at its minimum) it descends; BRAKE stops and holds position and altitude with no pilot
input, as PX4's AUTO.LOITER does. A pilot leaves BRAKE by switching modes.

The mode tables and the HEARTBEAT decoding are in :mod:`sanm_companion.mavlink.codec`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from sanm_companion.core.setpoints import ARDUCOPTER_ATTITUDE_P_GAINS, PX4_ATTITUDE_P_GAINS, PX4_RATE_LOOP_LAG_S
from sanm_companion.mavlink import codec
from sanm_companion.mavlink.state_source import ODOMETRY, POSITION_ATTITUDE

__all__ = ["StreamRequest", "ParamSetting", "AutopilotProfile", "PX4", "ARDUPILOT", "PROFILES", "profile_for",
           "GUID_OPTIONS_THRUST_BIT"]

_CUSTOM_MODE_ENABLED = 1.0

GUID_OPTIONS_THRUST_BIT = 8
"""ArduCopter GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is throttle, not a climb rate."""


@dataclass(frozen=True)
class StreamRequest:
    """One SET_MESSAGE_INTERVAL the daemon sends in phase ``stream``.

    Attributes:
        message_id, name: the message.
        rate_hz: its rate, Hz; None: the mission's control rate (a state message).
    """

    message_id: int
    name: str
    rate_hz: float | None = None


@dataclass(frozen=True)
class ParamSetting:
    """A parameter the daemon reads before arming, and the bits it must have set.

    Attributes:
        name: parameter name (<= 16 characters).
        set_bits: bits that must be set (0: read only); if they are not, the daemon sets them
            with PARAM_SET (``value | set_bits``), only while disarmed, and checks the
            PARAM_VALUE that answers.
        param_type: MAV_PARAM_TYPE used in PARAM_SET.
        why: what the daemon uses it for (reports).
    """

    name: str
    set_bits: int = 0
    param_type: int = codec.mavlink.MAV_PARAM_TYPE_REAL32
    why: str = ""


@dataclass(frozen=True)
class AutopilotProfile:
    """Everything autopilot-specific the flight sequence needs (module docstring).

    Attributes:
        name: ``"PX4"`` or ``"ArduPilot"``.
        mav_autopilot: HEARTBEAT ``autopilot`` value.
        default_output: ``--output auto``.
        state_kind: the :class:`~sanm_companion.mavlink.state_source.StateSource` kind.
        streams: SET_MESSAGE_INTERVAL requests of phase ``stream`` (the state messages first).
        modes: ``"offboard"``, ``"hold"``, ``"land"`` -> (base flag, custom 1, custom 2): the
            DO_SET_MODE params.
        mode_names: the same keys -> readable names.
        mode_before_arming: True: offboard mode first, then arm (ArduPilot); False: arm, then
            offboard (PX4).
        params: :class:`ParamSetting` read (and set) in phase ``setup``, before arming.
        samples: message types the setup needs one of (``SCALED_PRESSURE``), and their ids.
        k_att_rad_s, rate_feedforward, attitude_lead, rate_lead_s: the session's defaults for
            ``rates`` and ``attitude`` (``core.setpoints``). ``rate_lead_s``: PX4 its rate loop's
            measured lag (``PX4_RATE_LOOP_LAG_S``); ArduPilot 0 (not measured there).
        max_state_rate_hz: the most the state messages are asked for (None: the mission's
            control rate). ArduPilot: 100 Hz (ours): it does not wait for the companion, whose
            steps then must keep up in real time; at 250 Hz on a shared 2-core machine (load 6)
            most setpoints were superseded by newer states (527 of 610 in one run) and the
            setpoint stream stalled; the position loop needs a tenth of 100 Hz.
        velocity_bias_tau_s: the state feed's velocity-bias correction (``StateSource``): ArduPilot 2 s,
            PX4 0 (off).
        autopilot_liftoff: after arming, the autopilot's own take-off command (MAV_CMD_NAV_TAKEOFF)
            clears its landed state and the mission starts the moment EXTENDED_SYS_STATE leaves
            ON_GROUND (ArduCopter 4.5: below).
        landed_state_ends_landing: the autopilot's EXTENDED_SYS_STATE has the last word on "on the
            ground" at the end of the landing (PX4); ArduCopter's land detector needs its throttle
            at the minimum, which the companion's hold at the ground point never gives.
        disarm_by_land_mode: to disarm a vehicle the autopilot does not report ON_GROUND, ask for its
            LAND mode (it lands, if it is not down already, and disarms itself; a plain disarm
            follows if it is still armed after ``FlightConfig.landed_wait_s``): ArduCopter refuses a
            disarm in GUIDED until its land detector agrees, and in GUIDED with thrust setpoints
            that detector never does (it waits for ``is_throttle_mix_min``, which only ArduCopter's
            own altitude modes set).
    """

    name: str
    mav_autopilot: int
    default_output: str
    state_kind: str
    streams: tuple
    modes: Mapping[str, tuple]
    mode_names: Mapping[str, str]
    mode_before_arming: bool
    params: tuple = ()
    samples: Mapping[str, int] = field(default_factory=dict)
    k_att_rad_s: tuple = PX4_ATTITUDE_P_GAINS
    rate_feedforward: str = "none"
    attitude_lead: bool = True
    rate_lead_s: float = 0.0
    max_state_rate_hz: float | None = None
    velocity_bias_tau_s: float = 0.0
    autopilot_liftoff: bool = False
    landed_state_ends_landing: bool = True
    disarm_by_land_mode: bool = False

    def mode_params(self, name: str) -> tuple:
        """DO_SET_MODE params for ``"offboard"``, ``"hold"`` or ``"land"``."""
        return self.modes[name]

    def is_mode(self, hb, name: str) -> bool:
        """Whether the decoded HEARTBEAT ``hb`` shows the mode ``name`` (``"offboard"``, ...)."""
        p = self.modes[name]
        if self.mav_autopilot == codec.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return hb.main_mode == int(p[1])
        return hb.main_mode == int(p[1]) and hb.sub_mode == int(p[2])

    def mode_label(self, name: str) -> str:
        """``"OFFBOARD"``, ``"GUIDED"``, ``"AUTO.LAND"``, ``"LAND"``, ..."""
        return self.mode_names[name]

    @property
    def state_messages(self) -> str:
        """The state messages, for reports (``"ODOMETRY"``, ``"LOCAL_POSITION_NED + ..."``)."""
        return " + ".join(s.name for s in self.streams if s.rate_hz is None)

    def state_rate_hz(self, control_rate_hz: float) -> float:
        """The rate the state messages are asked for, Hz."""
        if self.max_state_rate_hz is None:
            return float(control_rate_hz)
        return min(float(control_rate_hz), self.max_state_rate_hz)

    def stream_requests(self, control_rate_hz: float) -> list[tuple[int, float, str]]:
        """``(message id, interval us, name)`` for every stream request."""
        out = []
        for s in self.streams:
            rate = self.state_rate_hz(control_rate_hz) if s.rate_hz is None else s.rate_hz
            out.append((s.message_id, 1e6 / rate, s.name))
        return out


PX4 = AutopilotProfile(
    name="PX4", mav_autopilot=codec.MAV_AUTOPILOT_PX4, default_output="rates", state_kind=ODOMETRY,
    streams=(StreamRequest(331, "ODOMETRY"),),
    modes={"offboard": (_CUSTOM_MODE_ENABLED, float(codec.PX4_MAIN_MODES["OFFBOARD"]), 0.0),
           "hold": (_CUSTOM_MODE_ENABLED, float(codec.PX4_MAIN_MODES["AUTO"]),
                    float(codec.PX4_AUTO_SUB_MODES["LOITER"])),
           "land": (_CUSTOM_MODE_ENABLED, float(codec.PX4_MAIN_MODES["AUTO"]),
                    float(codec.PX4_AUTO_SUB_MODES["LAND"]))},
    mode_names={"offboard": "OFFBOARD", "hold": "AUTO.LOITER", "land": "AUTO.LAND"},
    mode_before_arming=False, samples={},
    k_att_rad_s=PX4_ATTITUDE_P_GAINS, rate_feedforward="none", attitude_lead=True, rate_lead_s=PX4_RATE_LOOP_LAG_S)

_INT32 = codec.mavlink.MAV_PARAM_TYPE_INT32
_INT8 = codec.mavlink.MAV_PARAM_TYPE_INT8

ARDUPILOT = AutopilotProfile(
    name="ArduPilot", mav_autopilot=codec.MAV_AUTOPILOT_ARDUPILOTMEGA, default_output="attitude",
    state_kind=POSITION_ATTITUDE,
    streams=(StreamRequest(32, "LOCAL_POSITION_NED"), StreamRequest(31, "ATTITUDE_QUATERNION"),
             StreamRequest(245, "EXTENDED_SYS_STATE", 50.0), StreamRequest(29, "SCALED_PRESSURE", 2.0)),
    modes={"offboard": (_CUSTOM_MODE_ENABLED, 4.0, 0.0), "hold": (_CUSTOM_MODE_ENABLED, 17.0, 0.0),
           "land": (_CUSTOM_MODE_ENABLED, 9.0, 0.0)},
    mode_names={"offboard": "GUIDED", "hold": "BRAKE", "land": "LAND"},
    mode_before_arming=True,
    params=(ParamSetting("GUID_OPTIONS", GUID_OPTIONS_THRUST_BIT, _INT32,
                         "bit 3: SET_ATTITUDE_TARGET thrust is throttle (set once, before arming)"),
            ParamSetting("MOT_THST_EXPO", why="thrust curve"),
            ParamSetting("MOT_SPIN_MIN", why="output of zero thrust"),
            ParamSetting("MOT_SPIN_MAX", why="output of full thrust"),
            ParamSetting("ATC_ANGLE_BOOST", param_type=_INT8, why="throttle divided by cos(tilt)"),
            ParamSetting("GUID_TIMEOUT", why="ArduPilot's own setpoint timeout, s"),
            ParamSetting("BARO_GND_TEMP", why="ground temperature of the air-density ratio (0: the barometer's)")),
    samples={"SCALED_PRESSURE": 29},
    # no rate feed-forward by default: ArduCopter integrates the last one into its target for
    # GUID_TIMEOUT after the companion goes silent (a roll of 50 degrees in 3 s from a daemon
    # killed in the figure-8: a crash); the tracking is the same without it (docs/ardupilot.md)
    k_att_rad_s=ARDUCOPTER_ATTITUDE_P_GAINS, rate_feedforward="none", attitude_lead=False,
    max_state_rate_hz=100.0, velocity_bias_tau_s=2.0, autopilot_liftoff=True, landed_state_ends_landing=False,
    disarm_by_land_mode=True)

PROFILES = {p.mav_autopilot: p for p in (PX4, ARDUPILOT)}
"""HEARTBEAT ``autopilot`` -> profile: the autopilots the daemon flies."""


def profile_for(autopilot: int) -> AutopilotProfile | None:
    """The profile of a HEARTBEAT's ``autopilot`` value, or None (not supported)."""
    return PROFILES.get(int(autopilot))
