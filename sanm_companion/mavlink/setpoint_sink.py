"""Where the companion's commands go: actuator setpoints to the autopilot.

Setpoint types the companion emits
----------------------------------
Only one: **SET_ACTUATOR_CONTROL_TARGET** (msg 139), group 0 (``group_mlx = 0``),
``controls[i]`` = normalized command ``u_i`` in [0, 1] of motor ``i`` in the vehicle
file's actuator order (``omega_i = u_i omega_max``), unused slots 0, ``time_usec`` = the
vehicle timestamp of the state the command was computed from (so the vehicle, or a
sniffer, can pair each setpoint with its state). This is what MAVSDK's
``Offboard.set_actuator_control`` sends.

Who accepts it:

* ``sim-bridge`` (this project): yes, in OFFBOARD, PX4 quad-X motor order by default.
* PX4 v1.13 and older in OFFBOARD: yes (the ``actuator_controls`` offboard input), but
  PX4 applies its own mixer to group 0 (roll, pitch, yaw, thrust), so direct motor
  commands need a pass-through mixer on the vehicle; run the bridge's ``mixer`` mapping
  to check that case against the simulator.
* PX4 v1.14 and newer: **no**. v1.14 removed this offboard input (dynamic control
  allocation replaced the actuator-control groups); offboard there takes position,
  velocity, acceleration, attitude and body-rate setpoints over MAVLink, and direct
  motor commands only over uXRCE-DDS (``/fmu/in/actuator_motors`` with
  ``OffboardControlMode.direct_actuator``).
* ArduPilot: no (it does not act on SET_ACTUATOR_CONTROL_TARGET).

The sink is the last gate before the wire: a non-finite command is refused here
(``codec.CodecError``), never sent, and values outside [0, 1] are clamped and counted.
"""

from __future__ import annotations

import math

import numpy as np

from sanm_companion.mavlink import codec
from sanm_companion.mavlink.fastpath import pack
from sanm_companion.mavlink.link import MavlinkLink

__all__ = ["ActuatorSetpointSink"]


class ActuatorSetpointSink:
    """Sends normalized motor commands as SET_ACTUATOR_CONTROL_TARGET group 0.

    Args:
        link: an open :class:`MavlinkLink`.
        target_system, target_component: the autopilot.
        n_motors: number of motor commands per setpoint (<= 8).

    Attributes:
        n_sent: setpoints sent; n_clamped: setpoints with a value clamped into [0, 1];
        n_refused: non-finite setpoints refused (never sent).
    """

    def __init__(self, link: MavlinkLink, target_system: int = 1,
                 target_component: int = codec.AUTOPILOT_COMPONENT_ID, n_motors: int = 4):
        if not 1 <= n_motors <= 8:
            raise ValueError(f"n_motors must be 1..8, got {n_motors}")
        self.link = link
        self.target_system = target_system
        self.target_component = target_component
        self.n_motors = n_motors
        self.n_sent = 0
        self.n_clamped = 0
        self.n_refused = 0

    def send(self, t_state_us: int, motor_cmd) -> bool:
        """Send one setpoint answering the state stamped ``t_state_us`` (us).

        Args:
            motor_cmd: (n_motors,) normalized commands, [0, 1].

        Returns True if it went out. Raises ``codec.CodecError`` (and sends nothing) for a
        non-finite command or the wrong number of motors.
        """
        u = np.asarray(motor_cmd, dtype=float).reshape(-1)
        if u.size != self.n_motors:
            self.n_refused += 1
            raise codec.CodecError(f"expected {self.n_motors} motor commands, got {u.size}")
        vals = u.tolist()  # plain floats: the checks below cost less than numpy's on (n,)
        if not all(map(math.isfinite, vals)):
            self.n_refused += 1
            raise codec.CodecError(f"refusing to send a non-finite motor command {vals}")
        if min(vals) < 0.0 or max(vals) > 1.0:
            self.n_clamped += 1
        # the bytes of codec.actuator_setpoint(...).pack(mav), without the message object
        fields = codec.actuator_setpoint_fields(t_state_us, vals, self.target_system, self.target_component)
        ok = self.link.send_packet(pack(self.link.mav, codec.SET_ACTUATOR_CONTROL_TARGET_CLASS, fields))
        self.n_sent += int(ok)
        return ok
