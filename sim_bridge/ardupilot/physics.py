"""``sim-bridge --ardupilot``: the JSBSim quad as ArduPilot SITL's JSON physics backend.

ArduCopter SITL started with ``--model JSON`` sends one servo packet per physics frame to
UDP ``127.0.0.1:9002`` (+10 per instance) and blocks until the reply (wire format:
:mod:`sim_bridge.ardupilot.protocol`). :class:`ArduPilotPhysics` binds that port on the
loopback interface only and, for each packet:

* a **new frame** (``frame_count`` greater than the last one): turns servo outputs 1..4
  into rotor commands (:mod:`sim_bridge.ardupilot.frame`: ArduCopter's quad-X motor order,
  our ESC), advances the physics by **one step** of ``1 / physics_rate_hz`` with them and
  replies with the new state. A jump of the counter by more than one is counted
  (``frames_skipped``) and still advances one step.
* a **re-send** (the same ``frame_count`` again: SITL re-sends after about 1 s without a
  reply, i.e. a reply was lost): replies with the current state again, without stepping,
  so ArduPilot's clock, which is the sum of the replies' timestamp increments, never
  runs ahead of the physics.
* a **restart** (``frame_count`` smaller than the last one: a new SITL process): starts
  the physics again from the scenario's initial state at ``t = 0`` (``resets``). ArduPilot
  itself treats a timestamp that goes backwards as a physics reset, so this also works
  the other way round (a new sim-bridge against a running SITL).

The reply is sent to the packet's sender. Its ``timestamp`` is the physics time, so the
pair runs in lockstep: ArduPilot's clock is the physics clock (``--speedup`` only lets
SITL go faster than real time; the pair then runs as fast as both processes allow).
Datagrams that are not servo packets are counted (``rx_malformed``) and dropped.

The physics is the same :class:`~sim_bridge.vehicle.JSBSimQuad` as every other mode:
the scenario's true vehicle, disturbances, seed, physics rate and start position/heading,
on the ground with the motors stopped. The truth goes to a tlog
(:class:`~sim_bridge.ardupilot.truth_log.TruthLog`) at a fixed simulation-time rate.
"""

from __future__ import annotations

import math
import select
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sanm_companion.config.vehicle_file import load_vehicle
from sim_bridge.ardupilot import protocol
from sim_bridge.ardupilot.frame import MotorSetup, quad_x_rotor_order, rotor_commands
from sim_bridge.ardupilot.truth_log import TruthLog
from sim_bridge.scenario import load_scenario
from sim_bridge.vehicle import JSBSimQuad

__all__ = ["PhysicsOptions", "ArduPilotPhysics", "DEFAULT_JSON_PORT", "json_port"]

DEFAULT_JSON_PORT = 9002
# a frame_rate this far from the physics rate is counted (ArduPilot slews its request by
# 1 Hz per frame and truncates it to an integer, so +-1 Hz is normal)
FRAME_RATE_TOLERANCE_HZ = 1.5


def json_port(instance: int) -> int:
    """The UDP port SITL instance ``-I N`` sends servo packets to: 9002 + 10 N (ArduPilot's)."""
    return DEFAULT_JSON_PORT + 10 * int(instance)


@dataclass
class PhysicsOptions:
    """What ``sim-bridge --ardupilot`` can be told.

    Attributes:
        scenario: scenario file or built-in name (true vehicle, disturbances, physics rate,
            seed, start position and heading); None: ``vehicle`` at 1000 Hz, no disturbance.
        vehicle: vehicle file or built-in name when no scenario is given.
        host: address to bind (loopback by default; SITL sends to 127.0.0.1).
        port: UDP port to bind (``json_port(instance)``; 0 picks a free one, for tests).
        truth_log: path of the truth tlog, or None.
        truth_rate_hz: truth records per simulated second (0: every frame).
        duration_s: stop after this much simulated time (None: run until stopped).
        silence_timeout_s: stop when no servo packet arrived for this many wall seconds
            (None: wait for ever).
        motor_setup: ESC range and ArduCopter motor-output parameters assumed.
    """

    scenario: str | None = None
    vehicle: str = "iris"
    host: str = "127.0.0.1"
    port: int = DEFAULT_JSON_PORT
    truth_log: str | None = None
    truth_rate_hz: float = 100.0
    duration_s: float | None = None
    silence_timeout_s: float | None = 60.0
    motor_setup: MotorSetup = field(default_factory=MotorSetup)


class ArduPilotPhysics:
    """The physics server. No I/O before :meth:`open`.

    Attributes:
        stats: counters (see ``STAT_KEYS``).
        stop_reason: why :meth:`run` returned: ``"stopped"``, ``"duration"`` or ``"silent"``.
    """

    STAT_KEYS = ("rx_datagrams", "rx_malformed", "frames", "resends", "resets", "frames_skipped",
                 "frame_rate_mismatch", "tx_replies", "tx_errors", "sender_changes", "truth_records")

    def __init__(self, options: PhysicsOptions):
        self.opt = options
        self.stats = {k: 0 for k in self.STAT_KEYS}
        self.quad: JSBSimQuad | None = None
        self.sock: socket.socket | None = None
        self.truth_log: TruthLog | None = None
        self.stop_reason = ""
        self.scenario_name = ""
        self._opened = False

    # ================================================================ lifecycle
    def open(self) -> None:
        """Load the scenario/vehicle, check the motor layout, start JSBSim, bind, open the log.

        Raises:
            sanm_companion.config.validate.ConfigError: a refused scenario or vehicle file.
            ValueError: the vehicle does not fit ArduCopter's quad X, or a bad option.
            OSError: the port could not be bound (e.g. in use) or the log not created;
                the message names the address or file.
        """
        o = self.opt
        if o.truth_rate_hz < 0 or not math.isfinite(o.truth_rate_hz):
            raise ValueError(f"truth-log rate must be >= 0 Hz, got {o.truth_rate_hz!r}")
        self._x0, self._yaw0, self._disturbances, self._seed, self.physics_hz = (0.0, 0.0, 0.0), 0.0, None, 0, 1000.0
        if o.scenario is not None:
            sc = load_scenario(o.scenario)
            self.vehicle_params = sc.vehicle
            self._disturbances, self._seed, self.physics_hz = sc.disturbances, sc.seed, sc.physics_rate_hz
            self._x0 = (sc.initial_position_ned_m[0], sc.initial_position_ned_m[1], 0.0)
            self._yaw0 = sc.initial_yaw_rad
            self.scenario_name = sc.name
        else:
            self.vehicle_params = load_vehicle(o.vehicle)
        self.rotor_order = quad_x_rotor_order(self.vehicle_params)
        self.n_rotors = len(self.vehicle_params.rotors)
        try:
            self._new_quad()
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock = sock
            try:
                sock.bind((o.host, o.port))
            except OSError as exc:
                raise OSError(exc.errno, f"cannot bind the ArduPilot JSON port {o.host}:{o.port}: "
                                         f"{exc.strerror or exc}") from None
            sock.setblocking(False)
            if o.truth_log:
                self.truth_log = TruthLog(o.truth_log, o.truth_rate_hz)
                try:
                    self.truth_log.open()
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot create the truth log {o.truth_log}: "
                                             f"{exc.strerror or exc}") from None
                self.truth_log.write(self.t_s, self.truth)
        except BaseException:
            self.close()
            raise
        self._last_count: int | None = None
        self._last_sender = None
        self._last_reply = self._reply()
        self._rate_warned = False
        self._opened = True

    def _new_quad(self) -> None:
        if self.quad is not None:
            self.quad.close()
        quad = JSBSimQuad(self.vehicle_params, self._disturbances, physics_rate_hz=self.physics_hz,
                          seed=self._seed, initial_position_ned_m=self._x0, initial_yaw_rad=self._yaw0,
                          on_ground=True)
        self.quad = quad
        quad.start()
        self.truth = quad.truth()

    def close(self) -> None:
        """Close the socket, the log and JSBSim (idempotent)."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.truth_log is not None:
            self.truth_log.close()
        if self.quad is not None:
            self.quad.close()
        self._opened = False

    def __enter__(self) -> ArduPilotPhysics:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ================================================================ state
    @property
    def t_s(self) -> float:
        """Physics time of the current state, s."""
        return float(self.truth.t_s)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        assert self.sock is not None, "ArduPilotPhysics.open() first"
        return self.sock.getsockname()

    def _reply(self) -> bytes:
        tr = self.truth
        return protocol.encode_state(tr.t_s, tr.Omega_frd_rad_s.tolist(), tr.specific_force_frd_m_s2.tolist(),
                                     tr.x_ned_m.tolist(), tr.v_ned_m_s.tolist(), tr.q_wxyz.tolist())

    # ================================================================ frames
    def handle_datagram(self, data: bytes, sender) -> bytes | None:
        """Act on one datagram from ``sender``; returns the reply to send (None: drop it).

        Raises:
            ValueError: the physics produced a non-finite state (a diverged simulation).
        """
        self.stats["rx_datagrams"] += 1
        try:
            pkt = protocol.decode_servo_packet(data)
        except protocol.ProtocolError as exc:
            self.stats["rx_malformed"] += 1
            if self.stats["rx_malformed"] <= 3:
                print(f"sim-bridge: dropped a datagram from {sender[0]}:{sender[1]}: {exc}", file=sys.stderr)
            return None
        if self._last_sender is not None and sender != self._last_sender:
            self.stats["sender_changes"] += 1
        self._last_sender = sender
        last = self._last_count
        count = pkt.frame_count
        if last is not None and count == last:
            self.stats["resends"] += 1
            return self._last_reply
        if last is not None and count < last:
            self.stats["resets"] += 1
            print(f"sim-bridge: SITL frame counter went back ({last} -> {count}): a new SITL; "
                  "physics restarts at t = 0", file=sys.stderr)
            self._new_quad()
            if self.truth_log is not None:
                self.truth_log.write(self.t_s, self.truth)
        elif last is not None and count > last + 1:
            self.stats["frames_skipped"] += count - last - 1
        self._last_count = count
        if abs(pkt.frame_rate_hz - self.physics_hz) > FRAME_RATE_TOLERANCE_HZ:
            self.stats["frame_rate_mismatch"] += 1
            if not self._rate_warned and self.t_s > 1.0:
                self._rate_warned = True
                print(f"sim-bridge: SITL asks for {pkt.frame_rate_hz} Hz frames, the physics steps at "
                      f"{self.physics_hz:g} Hz (set SIM_RATE_HZ {self.physics_hz:g}); ArduPilot follows "
                      "the physics clock either way", file=sys.stderr)
        quad = self.quad
        assert quad is not None     # open() made it (and _last_sender, read above)
        cmd = rotor_commands(pkt.pwm_us, self.rotor_order, self.opt.motor_setup, self.n_rotors)
        quad.step(cmd, 1)
        self.truth = quad.truth()
        self.stats["frames"] += 1
        self._last_reply = self._reply()
        if self.truth_log is not None and self.truth_log.offer(self.t_s, self.truth):
            self.stats["truth_records"] = self.truth_log.records
        return self._last_reply

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> str:
        """Serve frames until ``should_stop()``, ``duration_s`` or ``silence_timeout_s``; returns the reason."""
        if not self._opened:
            raise RuntimeError("ArduPilotPhysics.open() first")
        o = self.opt
        sock = self.sock
        assert sock is not None     # open() made it; close() clears _opened with it
        last_rx = time.monotonic()
        while True:
            if should_stop():
                self.stop_reason = "stopped"
                break
            if o.duration_s is not None and self.t_s >= o.duration_s - 1e-9:
                self.stop_reason = "duration"
                break
            try:
                data, sender = sock.recvfrom(512)
            except BlockingIOError:
                now = time.monotonic()
                if o.silence_timeout_s is not None and now - last_rx > o.silence_timeout_s:
                    self.stop_reason = "silent"
                    break
                try:
                    select.select([sock], [], [], 0.05)
                except InterruptedError:
                    pass
                continue
            except InterruptedError:
                continue
            reply = self.handle_datagram(data, sender)
            if reply is None:
                continue
            last_rx = time.monotonic()
            try:
                sock.sendto(reply, sender)
                self.stats["tx_replies"] += 1
            except OSError:
                self.stats["tx_errors"] += 1
        if self.truth_log is not None:
            self.stats["truth_records"] = self.truth_log.records
        return self.stop_reason

    # ================================================================ report
    def stats_report(self) -> dict:
        """Counters plus the current state summary."""
        out: dict[str, object] = dict(self.stats)
        if self.quad is not None and self.quad.started:
            out.update(t_s=round(self.t_s, 6), x_ned_m=[round(float(c), 4) for c in self.truth.x_ned_m])
        return out
