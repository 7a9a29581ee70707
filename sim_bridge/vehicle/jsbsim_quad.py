"""The simulated multirotor: JSBSim rigid body + Python rotor model + disturbances.

Usage::

    from sanm_companion.config.vehicle_file import load_vehicle
    from sim_bridge.vehicle import JSBSimQuad

    with JSBSimQuad(load_vehicle("iris"), physics_rate_hz=1000.0, on_ground=False,
                    initial_position_ned_m=(0, 0, -2)) as quad:   # context manager calls start()
        quad.step(np.full(4, quad.hover_cmd), n_steps=4)         # hold commands for 4 ms
        truth = quad.truth()                                      # VehicleTruth, SI NED/FRD
        meas = quad.state()                                       # VehicleState (cheaper, same numbers)

Timing (see ``docs/vehicle.md``): a command passed to :meth:`JSBSimQuad.step` when the
vehicle is at time ``t`` drives the motors from ``t + dt`` on (JSBSim integrates the
forces it evaluated at the end of the previous ``run()``); this one-physics-step
transport delay is reported as :attr:`JSBSimQuad.transport_delay_s`. Disturbance
profiles are known functions of time and are applied without delay.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from sanm_companion.core.params import GRAVITY_M_S2, VehicleParams
from sanm_companion.core.types import VehicleState
from sim_bridge.vehicle.disturbances import TURBULENCE_MODELS, DisturbanceSpec
from sim_bridge.vehicle.motors import lag_coefficients
from sim_bridge.vehicle.truth import VehicleTruth
from sim_bridge.vehicle.xml_model import (
    FT_M,
    LBF_N,
    MODEL_NAME,
    SLUG_KG,
    PayloadMass,
    build_aircraft_xml,
    frd_to_structural_m,
)

__all__ = ["JSBSimQuad"]

_IN_M = 0.0254
_NM_PER_LBFFT = LBF_N * FT_M
_SLUGFT2_KGM2 = SLUG_KG * FT_M * FT_M


def _euler_to_R_rows(phi: float, theta: float, psi: float) -> tuple:
    """R = Rz(psi) Ry(theta) Rx(phi) (body FRD -> NED) from Euler angles (rad), row-major, 9 floats.

    From JSBSim's attitude angles: cheaper than ``get_Tl2b()`` and exact away from
    theta = +-90 deg, where the angles lose about 1e-8 rad.
    """
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    return (cth * cps, sph * sth * cps - cph * sps, cph * sth * cps + sph * sps,
            cth * sps, sph * sth * sps + cph * cps, cph * sth * sps - sph * cps,
            -sth, sph * cth, cph * cth)


_TRUTH_PROPERTIES = (
    "position/lat-gc-rad", "position/long-gc-rad", "position/radius-to-vehicle-ft",
    "position/h-sl-ft",
    "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
    "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs",
    "inertia/mass-slugs", "inertia/ixx-slugs_ft2", "inertia/iyy-slugs_ft2", "inertia/izz-slugs_ft2",
    "accelerations/gravity-ft_sec2",
    "atmosphere/total-wind-north-fps", "atmosphere/total-wind-east-fps", "atmosphere/total-wind-down-fps",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
)
"""What :meth:`JSBSimQuad.truth` reads, in its order; :meth:`JSBSimQuad.state` reads the first
10 and the Euler angles (the last 3)."""


class _Handles:
    """The JSBSim property nodes a started :class:`JSBSimQuad` reads and writes, looked up once
    (cached nodes with bound get/set methods: about 1.5x faster than string property access).

    Built by :meth:`JSBSimQuad.start` from the loaded model's property manager, dropped by
    :meth:`JSBSimQuad.close`. ``step4`` holds the four-rotor stepping constants (``fdm.run``,
    the lag coefficients, the rotor setters), set by :meth:`JSBSimQuad.start` for four rotors.

    Raises:
        RuntimeError: a property the model should have is missing.
    """

    __slots__ = ("rotor_nodes", "rotor_setters", "yaw_node", "fx", "fy", "fz", "fmag", "ml", "mm", "mn", "mmag",
                 "gust_nodes", "payload_nodes", "force_loc_nodes", "truth_getters", "state_getters", "step4")

    def __init__(self, pm, n_rotors: int, n_payloads: int):
        def node(path: str):
            found = pm.get_node(path, False)
            if found is None:
                raise RuntimeError(f"JSBSim property {path!r} not found")
            return found

        self.rotor_nodes = [node(f"external_reactions/rotor{i}/magnitude") for i in range(n_rotors)]
        self.rotor_setters = tuple(nd.set_double_value for nd in self.rotor_nodes)
        self.yaw_node = node("external_reactions/yaw/magnitude-lbsft")
        self.fx, self.fy, self.fz = (node(f"external_reactions/dist_force/{c}") for c in "xyz")
        self.fmag = node("external_reactions/dist_force/magnitude")
        self.ml, self.mm, self.mn = (node(f"external_reactions/dist_moment/{c}") for c in "lmn")
        self.mmag = node("external_reactions/dist_moment/magnitude-lbsft")
        self.gust_nodes = [node(f"atmosphere/gust-{c}-fps") for c in ("north", "east", "down")]
        self.payload_nodes = [node(f"inertia/pointmass-weight-lbs[{i}]") for i in range(n_payloads)]
        self.force_loc_nodes = [node(f"external_reactions/dist_force/location-{c}-in") for c in "xyz"]
        self.truth_getters = tuple(node(path).get_double_value for path in _TRUTH_PROPERTIES)
        self.state_getters = self.truth_getters[:10] + self.truth_getters[21:24]
        self.step4: tuple | None = None


def _check_start_height(params: VehicleParams, on_ground: bool, x0: np.ndarray) -> None:
    """ValueError unless the start position x0 (NED, m) fits the start: on the ground (the vehicle
    has ground contacts; the down component is 0) or in the air (the CG above the contacts)."""
    if on_ground:
        if params.ground is None:
            raise ValueError(f"vehicle {params.name!r} has no [ground_contact]; cannot start on the ground")
        if x0[2] != 0.0:
            raise ValueError("on_ground=True: the down component of initial_position_ned_m must be 0 "
                             f"(the landing gear sets the height), got {x0[2]!r}")
    else:
        clearance = 0.0
        if params.ground is not None:
            clearance = max(p[2] for p in params.ground.positions_frd_m)
        if -x0[2] <= clearance:
            raise ValueError(f"on_ground=False needs the CG above {clearance!r} m "
                             f"(initial down position < {-clearance!r}), got {x0[2]!r}")

class JSBSimQuad:
    """A JSBSim X-quadrotor (any rotor count) built from :class:`VehicleParams`.

    Args:
        params: the TRUE vehicle (apply scenario deviations first, see
            :func:`~sim_bridge.vehicle.disturbances.apply_deviations`).
        disturbances: what acts on it; None for none.
        physics_rate_hz: JSBSim integration rate, Hz (50 .. 10000).
        seed: seeds JSBSim's random generator (turbulence); runs with equal seeds are identical.
        initial_position_ned_m: start position, NED, m, (3,). The NED origin is on the
            (flat, sea-level) ground, so the down component must be < 0 in the air.
            With ``on_ground=True`` the down component must be 0: the landing gear sets it.
        initial_yaw_rad: start heading, rad.
        initial_roll_rad, initial_pitch_rad: start roll and pitch, rad (ZYX Euler angles with
            the heading; in the air only).
        initial_velocity_ned_m_s: start velocity over ground, NED, m/s, (3,) (in the air only).
        initial_rate_frd_rad_s: start body rates, FRD, rad/s, (3,) (in the air only).
        on_ground: start resting on the landing gear with the motors stopped; otherwise
            start in the air with every motor at the speed that balances the true weight.
        initial_rotor_cmd: normalized speed every rotor is at (in steady state) at t = 0,
            overriding the default above (0 on the ground, :attr:`hover_cmd` in the air);
            e.g. 0.0 in the air starts a free fall.

    Raises:
        ValueError: bad arguments (no I/O happens here; JSBSim is loaded by :meth:`start`).
    """

    def __init__(self, params: VehicleParams, disturbances: DisturbanceSpec | None = None,
                 physics_rate_hz: float = 1000.0, seed: int = 0,
                 initial_position_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
                 initial_yaw_rad: float = 0.0, on_ground: bool = True,
                 initial_rotor_cmd: float | None = None, initial_roll_rad: float = 0.0,
                 initial_pitch_rad: float = 0.0, initial_velocity_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0),
                 initial_rate_frd_rad_s: Sequence[float] = (0.0, 0.0, 0.0)):
        if not (math.isfinite(physics_rate_hz) and 50.0 <= physics_rate_hz <= 10000.0):
            raise ValueError(f"physics_rate_hz must be in [50, 10000], got {physics_rate_hz!r}")
        x0 = np.asarray(initial_position_ned_m, dtype=float)
        if x0.shape != (3,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_position_ned_m must be 3 finite numbers, got {initial_position_ned_m!r}")
        if not math.isfinite(initial_yaw_rad):
            raise ValueError(f"initial_yaw_rad must be finite, got {initial_yaw_rad!r}")
        motion = [float(initial_roll_rad), float(initial_pitch_rad)]
        v0 = np.asarray(initial_velocity_ned_m_s, dtype=float)
        w0 = np.asarray(initial_rate_frd_rad_s, dtype=float)
        if v0.shape != (3,) or w0.shape != (3,) or not (np.all(np.isfinite(v0)) and np.all(np.isfinite(w0))
                                                         and all(map(math.isfinite, motion))):
            raise ValueError("initial roll/pitch must be finite and initial velocity/rate 3 finite numbers, got "
                             f"{initial_roll_rad!r}, {initial_pitch_rad!r}, {initial_velocity_ned_m_s!r}, "
                             f"{initial_rate_frd_rad_s!r}")
        if on_ground and (any(motion) or np.any(v0) or np.any(w0)):
            raise ValueError("on_ground=True starts level and at rest: initial roll, pitch, velocity and rate "
                             "must be 0")
        if not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2 ** 31:
            raise ValueError(f"seed must be an integer in [0, 2^31), got {seed!r}")
        self.params = params
        self.disturbances = disturbances if disturbances is not None else DisturbanceSpec()
        n = len(params.rotors)
        self.n_rotors = n
        for e in self.disturbances.motor_efficiency:
            if not 0 <= e.motor_index < n:
                raise ValueError(f"motor efficiency entry for motor {e.motor_index + 1}, vehicle has {n} rotors")
        _check_start_height(params, on_ground, x0)
        self.physics_rate_hz = float(physics_rate_hz)
        self._dt = 1.0 / self.physics_rate_hz
        self.seed = int(seed)
        self.initial_position_ned_m = x0
        self._x0_ne = (float(x0[0]), float(x0[1]))   # Python floats for truth()
        self.initial_yaw_rad = float(initial_yaw_rad)
        self.initial_roll_rad, self.initial_pitch_rad = motion
        self.initial_velocity_ned_m_s = v0
        self.initial_rate_frd_rad_s = w0
        self.on_ground_at_start = bool(on_ground)

        self._up, self._down = lag_coefficients(params.motor_tau_up_s, params.motor_tau_down_s, self._dt)
        self._cT_lbf = params.c_T_N_per_radps2 / LBF_N
        self._cM_lbfft = params.c_M_Nm_per_radps2 / _NM_PER_LBFFT
        self._yaw_sign = [float(s) for s in params.rotor_yaw_signs]
        self._omega_max = float(params.omega_max_rad_s)
        m0 = params.mass_kg + self.disturbances.payload_mass_at_start_kg()
        eff0 = self._efficiencies_at(0.0)
        if sum(eff0) <= 0.0:
            raise ValueError("every motor has zero efficiency at t = 0")
        omega_h = math.sqrt(m0 * GRAVITY_M_S2 / (params.c_T_N_per_radps2 * sum(eff0)))
        if omega_h > self._omega_max:
            raise ValueError(f"true vehicle cannot hover: needs {omega_h:.0f} rad/s > omega_max {self._omega_max:.0f}")
        self._omega_hover = omega_h
        if initial_rotor_cmd is not None and not (
                isinstance(initial_rotor_cmd, (int, float)) and 0.0 <= initial_rotor_cmd <= 1.0):
            raise ValueError(f"initial_rotor_cmd must be in [0, 1] or None, got {initial_rotor_cmd!r}")
        self._initial_rotor_cmd = initial_rotor_cmd

        # Fixed by the arguments (pure, computed once): contact points, disturbance bookkeeping.
        self._contacts_tuples = tuple(tuple(float(c) for c in row) for row in params.ground.positions_frd_m) \
            if params.ground is not None else ()
        dist = self.disturbances
        self._force_prof = dist.force_ned_N
        self._moment_prof = dist.moment_frd_Nm
        self._force_live = not self._force_prof.is_zero and not self._force_prof.is_constant_in_time
        self._moment_live = not self._moment_prof.is_zero and not self._moment_prof.is_constant_in_time
        self._gusts = dist.gusts
        self._live_inputs = self._force_live or self._moment_live or bool(self._gusts)
        events = sorted({ev.time_s for ev in dist.payloads} | {e.start_s for e in dist.motor_efficiency})
        self._event_times_at_start = tuple(t for t in events if t > 0.0)

        # JSBSim, between start() and close(): the executive, its folder, the property handles.
        self._fdm: Any = None            # jsbsim.FGFDMExec (untyped extension)
        self._tmpdir: str | None = None
        self._h: _Handles | None = None

        # The motion state, at its t = 0 values (start() sets them again and hands them to JSBSim).
        self._k = 0                      # physics steps run
        self._w_now: list[float] = []    # rotor speeds at the current time, rad/s
        self._w_end: list[float] = []    # rotor speeds at the end of the step already committed, rad/s
        self._cmd: list[float] = []      # commanded rotor speeds driving the committed step, rad/s
        self._eff: list[float] = []      # motor efficiencies in force
        self._payload_state: list[bool] = []   # payload i attached
        self._event_times: list[float] = []    # payload / efficiency events still to come, s
        self._force_now = (0.0, 0.0, 0.0)      # disturbance force applied now, NED, N
        self._moment_now = (0.0, 0.0, 0.0)     # disturbance moment applied now, FRD, N m
        self._reset_motion()

    def _reset_motion(self) -> None:
        """The motion state at t = 0 (no I/O: JSBSim gets it in :meth:`_setup_ic`)."""
        n = self.n_rotors
        if self._initial_rotor_cmd is not None:
            om = float(self._initial_rotor_cmd) * self._omega_max
        else:
            om = self._omega_hover if not self.on_ground_at_start else 0.0
        self._k = 0
        self._w_now = [om] * n
        self._w_end = [om] * n
        self._cmd = [om] * n
        self._eff = self._efficiencies_at(0.0)
        self._payload_state = [ev.kind == "drop" for ev in self.disturbances.payloads]
        self._event_times = list(self._event_times_at_start)
        self._force_now = (0.0, 0.0, 0.0)
        self._moment_now = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ properties
    @property
    def dt_s(self) -> float:
        """Physics step, s."""
        return self._dt

    @property
    def t_s(self) -> float:
        """Current simulation time, s (0 before and right after :meth:`start`)."""
        return self._k * self._dt

    @property
    def transport_delay_s(self) -> float:
        """Delay from a :meth:`step` command to the motors seeing it, s (one physics step)."""
        return self._dt

    @property
    def hover_cmd(self) -> float:
        """Normalized command that balances the true initial weight with equal rotor speeds."""
        return self._omega_hover / self._omega_max

    @property
    def started(self) -> bool:
        """True between :meth:`start` and :meth:`close`."""
        return self._fdm is not None

    def _handles(self) -> _Handles:
        """The property handles of a started vehicle (RuntimeError before :meth:`start`)."""
        h = self._h
        if h is None:
            raise RuntimeError("JSBSimQuad: start() first")
        return h

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Write the XML to a temporary folder, load JSBSim, set the initial state, run_ic.

        Raises:
            RuntimeError: already started, or JSBSim refused the model.
        """
        if self._fdm is not None:
            raise RuntimeError("JSBSimQuad already started")
        import jsbsim  # local import: keep module import cheap and free of JSBSim's banner

        p = self.params
        dist = self.disturbances
        payloads = [PayloadMass(f"payload{i}", ev.mass_kg, ev.location_frd_m,
                                (ev.kind == "drop") == (ev.time_s > 0.0))
                    for i, ev in enumerate(dist.payloads)]
        self._tmpdir = tempfile.mkdtemp(prefix="sanm_jsbsim_")
        try:
            folder = os.path.join(self._tmpdir, "aircraft", MODEL_NAME)
            os.makedirs(folder)
            with open(os.path.join(folder, MODEL_NAME + ".xml"), "w", encoding="utf-8") as fh:
                fh.write(build_aircraft_xml(p, payloads))
            jsbsim.FGJSBBase().debug_lvl = 0  # JSBSim's console chatter (process-wide setting)
            fdm = jsbsim.FGFDMExec(self._tmpdir, None)
            fdm.set_debug_level(0)
            fdm.disable_output()
            if not fdm.load_model(MODEL_NAME):
                raise RuntimeError(f"JSBSim refused the generated model in {folder}")
            fdm.set_dt(self._dt)
            self._fdm = fdm
            self._setup_ic(jsbsim)
        except BaseException:
            self._fdm = None
            self._h = None
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
            raise

    def close(self) -> None:
        """Release JSBSim and remove the temporary folder (idempotent)."""
        self._fdm = None
        self._h = None                 # holds fdm.run and the property nodes
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def __enter__(self) -> JSBSimQuad:
        if self._fdm is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort cleanup
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ setup
    def _setup_ic(self, jsbsim) -> None:
        fdm = self._fdm
        p = self.params
        dist = self.disturbances
        pm = fdm.get_property_manager()
        fdm["simulation/randomseed"] = float(self.seed)
        fdm["atmosphere/randomseed"] = float(self.seed)

        if self.on_ground_at_start:
            g = p.ground
            assert g is not None   # _check_start_height refuses on_ground without a ground contact
            depth = float(np.mean([q[2] for q in g.positions_frd_m]))
            m0 = p.mass_kg + dist.payload_mass_at_start_kg()
            sag = m0 * GRAVITY_M_S2 / (len(g.positions_frd_m) * g.spring_N_per_m)
            h0 = depth - sag
        else:
            h0 = -float(self.initial_position_ned_m[2])
        fdm["ic/lat-gc-deg"] = 0.0
        fdm["ic/long-gc-deg"] = 0.0
        fdm["ic/terrain-elevation-ft"] = 0.0
        fdm["ic/h-sl-ft"] = h0 / FT_M
        fdm["ic/phi-rad"] = self.initial_roll_rad
        fdm["ic/theta-rad"] = self.initial_pitch_rad
        fdm["ic/psi-true-rad"] = self.initial_yaw_rad
        # run_ic() resets the atmosphere's wind from the IC, so the horizontal steady wind
        # goes in through the IC (magnitude and the direction it blows towards); the IC
        # velocities below are then relative to the ground (at rest).
        w = dist.wind
        wn, we, wd = w.mean_ned_m_s
        fdm["ic/vw-mag-fps"] = math.hypot(wn, we) / FT_M
        fdm["ic/vw-dir-deg"] = math.degrees(math.atan2(we, wn))
        for k in ("ic/u-fps", "ic/v-fps", "ic/w-fps"):
            fdm[k] = 0.0
        for k, val in zip(("ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec"), self.initial_rate_frd_rad_s, strict=True):
            fdm[k] = float(val)
        if np.any(self.initial_velocity_ned_m_s):   # over ground, NED (after the body components)
            for k, val in zip(("ic/vn-fps", "ic/ve-fps", "ic/vd-fps"), self.initial_velocity_ned_m_s, strict=True):
                fdm[k] = float(val) / FT_M
        fdm["atmosphere/turb-type"] = float(TURBULENCE_MODELS[w.turbulence])
        if w.turbulence != "none":
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = w.turbulence_windspeed_20ft_m_s / FT_M
            fdm["atmosphere/turbulence/milspec/severity"] = float(w.turbulence_severity)

        h = _Handles(pm, self.n_rotors, len(dist.payloads))
        self._h = h
        self._reset_motion()
        h.fmag.set_double_value(1.0)
        h.mmag.set_double_value(1.0)
        self._apply_payloads(0.0)
        self._apply_profiles(0.0)

        # Motors: state at t = 0 and the input for the first step [0, dt].
        n = self.n_rotors
        om = self._w_now[0]
        self._set_rotor_forces([om * om] * n)
        if n == 4:
            up, down = self._up, self._down
            h.step4 = (fdm.run, up.a, up.k1, up.k2, down.a, down.k1, down.k2,
                       self._cT_lbf, self._cM_lbfft, *self._yaw_sign,
                       *h.rotor_setters, h.yaw_node.set_double_value, self._dt)
        if not fdm.run_ic():
            raise RuntimeError("JSBSim run_ic failed")
        # The IC carries no vertical wind: it acts from the first step on.
        fdm["atmosphere/wind-north-fps"] = wn / FT_M
        fdm["atmosphere/wind-east-fps"] = we / FT_M
        fdm["atmosphere/wind-down-fps"] = wd / FT_M

    # ------------------------------------------------------------------ disturbances
    def _efficiencies_at(self, t_s: float) -> list[float]:
        eff = [1.0] * self.n_rotors
        for e in self.disturbances.motor_efficiency:
            if t_s >= e.start_s:
                eff[e.motor_index] = e.factor
        return eff

    def _apply_payloads(self, t_s: float) -> None:
        """Point-mass weights for the step starting at ``t_s``; keeps the disturbance force at the CG."""
        dist = self.disturbances
        h = self._handles()
        m_tot = self.params.mass_kg
        mr = np.zeros(3)
        for i, ev in enumerate(dist.payloads):
            attached = (t_s < ev.time_s) if ev.kind == "drop" else (t_s >= ev.time_s)
            self._payload_state[i] = attached
            m = ev.mass_kg if attached else 0.0
            h.payload_nodes[i].set_double_value(m * GRAVITY_M_S2 / LBF_N)
            m_tot += m
            mr += m * np.asarray(frd_to_structural_m(ev.location_frd_m))
        cg_struct_m = mr / m_tot
        for node, v in zip(h.force_loc_nodes, cg_struct_m, strict=True):
            node.set_double_value(float(v) / _IN_M)

    def _apply_profiles(self, t_s: float) -> None:
        """Force, moment and gust inputs for the step starting at ``t_s``."""
        h = self._handles()
        fx, fy, fz = self._force_prof.value_at(t_s)
        self._force_now = (fx, fy, fz)
        h.fx.set_double_value(fx / LBF_N)
        h.fy.set_double_value(fy / LBF_N)
        h.fz.set_double_value(fz / LBF_N)
        mx, my, mz = self._moment_prof.value_at(t_s)
        self._moment_now = (mx, my, mz)
        h.ml.set_double_value(mx / _NM_PER_LBFFT)
        h.mm.set_double_value(my / _NM_PER_LBFFT)
        h.mn.set_double_value(mz / _NM_PER_LBFFT)
        self._apply_gusts(t_s)

    def _apply_gusts(self, t_s: float) -> None:
        gn = ge = gd = 0.0
        for g in self._gusts:
            a, b, c = g.value_at(t_s)
            gn += a
            ge += b
            gd += c
        nodes = self._handles().gust_nodes
        nodes[0].set_double_value(gn / FT_M)
        nodes[1].set_double_value(ge / FT_M)
        nodes[2].set_double_value(gd / FT_M)

    def _set_rotor_forces(self, mean_w2: list[float]) -> None:
        cT = self._cT_lbf
        eff = self._eff
        ys = self._yaw_sign
        yaw = 0.0
        for i, node in enumerate(self._handles().rotor_nodes):
            m2 = eff[i] * mean_w2[i]
            node.set_double_value(cT * m2)
            yaw += ys[i] * m2
        self._handles().yaw_node.set_double_value(self._cM_lbfft * yaw)

    # ------------------------------------------------------------------ stepping
    def step(self, motor_cmd: npt.ArrayLike, n_steps: int = 1) -> None:
        """Hold normalized motor commands for ``n_steps`` physics steps.

        Args:
            motor_cmd: commands in [0, 1], actuator order, (n_rotors,); command ``u`` asks
                for rotor speed ``u * omega_max``.
            n_steps: number of physics steps (>= 1).

        Raises:
            ValueError: wrong shape, NaN/Inf or a value outside [0, 1] (nothing is applied).
            RuntimeError: not started.
        """
        if self._fdm is None:
            raise RuntimeError("JSBSimQuad.step before start()")
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        u = np.asarray(motor_cmd, dtype=float)
        if u.shape != (self.n_rotors,):
            raise ValueError(f"motor_cmd must have shape ({self.n_rotors},), got {u.shape}")
        ul = u.tolist()
        # NaN fails every comparison, so one chained test catches NaN, Inf and range.
        for x in ul:
            if not 0.0 <= x <= 1.0:
                if not np.all(np.isfinite(u)):
                    raise ValueError(f"motor_cmd contains NaN or Inf: {ul}")
                raise ValueError(f"motor_cmd outside [0, 1]: {ul}")
        om = self._omega_max
        wc = [x * om for x in ul]
        self._cmd = wc
        if self.n_rotors == 4:
            self._step4(wc, int(n_steps))
        else:
            self._step_any(wc, int(n_steps))

    def _step_any(self, wc: list[float], n_steps: int) -> None:
        """The physics steps of :meth:`step` for any rotor count.

        ``wc``: commanded rotor speeds, rad/s, (n_rotors,). Per rotor and step: the exact
        lag solution of :mod:`~sim_bridge.vehicle.motors` (end speed, mean speed^2), thrust
        ``c_T eff mean(omega^2)`` and its reaction moment; then one JSBSim step.
        """
        n = self.n_rotors
        run = self._fdm.run
        up, down = self._up, self._down
        ua, uk1, uk2 = up.a, up.k1, up.k2
        da, dk1, dk2 = down.a, down.k1, down.k2
        cT = self._cT_lbf
        cM = self._cM_lbfft
        ys = self._yaw_sign
        h = self._handles()
        nodes = h.rotor_nodes
        yaw_node = h.yaw_node
        dt = self._dt
        rng = range(n)
        for _ in range(n_steps):
            t_next = (self._k + 1) * dt
            self._before_step(t_next)
            eff = self._eff
            w0 = self._w_end
            w1 = [0.0] * n
            yaw = 0.0
            for i in rng:
                c = wc[i]
                d = w0[i] - c
                if d < 0.0:
                    w1[i] = c + d * ua
                    m2 = c * c + 2.0 * c * d * uk1 + d * d * uk2
                else:
                    w1[i] = c + d * da
                    m2 = c * c + 2.0 * c * d * dk1 + d * d * dk2
                m2 *= eff[i]
                nodes[i].set_double_value(cT * m2)
                yaw += ys[i] * m2
            yaw_node.set_double_value(cM * yaw)
            run()
            self._k += 1
            self._w_now = w0
            self._w_end = w1

    def _before_step(self, t_next: float) -> None:
        """Events (payload, motor efficiency) and profile/gust inputs for the step ending at ``t_next``."""
        if self._event_times and t_next >= self._event_times[0] - 1e-12:
            while self._event_times and t_next >= self._event_times[0] - 1e-12:
                self._event_times.pop(0)
            self._eff = self._efficiencies_at(t_next + 1e-12)
            self._apply_payloads(t_next + 1e-12)
        if self._force_live or self._moment_live:
            self._apply_profiles(t_next)
        elif self._gusts:
            self._apply_gusts(t_next)

    def _step4(self, wc: list[float], n_steps: int) -> None:
        """:meth:`_step_any` for four rotors, unrolled: the same operations in the same order.

        ``wc``: commanded rotor speeds, rad/s, (4,). Every control period runs this, so the
        per-rotor work is done on local variables with the constants unpacked once
        (``_Handles.step4``, built by :meth:`start`).
        """
        step4 = self._handles().step4
        if step4 is None:   # start() builds it for four rotors
            raise RuntimeError("JSBSimQuad: the four-rotor step of a vehicle with another rotor count")
        (run, ua, uk1, uk2, da, dk1, dk2, cT, cM, y0, y1, y2, y3, s0, s1, s2, s3, set_yaw, dt) = step4
        c0, c1, c2, c3 = wc
        q0, q1, q2, q3 = c0 * c0, c1 * c1, c2 * c2, c3 * c3          # c^2
        t0, t1, t2, t3 = 2.0 * c0, 2.0 * c1, 2.0 * c2, 2.0 * c3      # 2 c
        busy = self._live_inputs or bool(self._event_times)
        k = self._k
        w_prev = self._w_now
        w0 = self._w_end
        e0, e1, e2, e3 = self._eff
        a0, a1, a2, a3 = w0
        try:
            for _ in range(n_steps):
                if busy:
                    self._before_step((k + 1) * dt)
                    e0, e1, e2, e3 = self._eff
                d = a0 - c0
                if d < 0.0:
                    a0 = c0 + d * ua
                    m0 = (q0 + t0 * d * uk1 + d * d * uk2) * e0
                else:
                    a0 = c0 + d * da
                    m0 = (q0 + t0 * d * dk1 + d * d * dk2) * e0
                d = a1 - c1
                if d < 0.0:
                    a1 = c1 + d * ua
                    m1 = (q1 + t1 * d * uk1 + d * d * uk2) * e1
                else:
                    a1 = c1 + d * da
                    m1 = (q1 + t1 * d * dk1 + d * d * dk2) * e1
                d = a2 - c2
                if d < 0.0:
                    a2 = c2 + d * ua
                    m2 = (q2 + t2 * d * uk1 + d * d * uk2) * e2
                else:
                    a2 = c2 + d * da
                    m2 = (q2 + t2 * d * dk1 + d * d * dk2) * e2
                d = a3 - c3
                if d < 0.0:
                    a3 = c3 + d * ua
                    m3 = (q3 + t3 * d * uk1 + d * d * uk2) * e3
                else:
                    a3 = c3 + d * da
                    m3 = (q3 + t3 * d * dk1 + d * d * dk2) * e3
                s0(cT * m0)
                s1(cT * m1)
                s2(cT * m2)
                s3(cT * m3)
                set_yaw(cM * (((0.0 + y0 * m0) + y1 * m1) + y2 * m2 + y3 * m3))
                run()
                k += 1
                w_prev, w0 = w0, [a0, a1, a2, a3]
        finally:  # the state after the steps actually run
            self._k = k
            self._w_now = w_prev
            self._w_end = w0

    # ------------------------------------------------------------------ truth
    def state(self) -> VehicleState:
        """The true rigid-body state now: the same numbers as ``truth().as_state()``, cheaper.

        Returns:
            :class:`VehicleState` with ``t_s`` (vehicle time, s), ``x_ned_m`` (CG position,
            NED, m, (3,)), ``v_ned_m_s`` (NED, m/s, (3,)), ``R`` (body FRD -> NED, (3, 3)) and
            ``Omega_frd_rad_s`` (FRD, rad/s, (3,)); fresh arrays, owned by the caller.

        Raises:
            RuntimeError: not started.
        """
        if self._fdm is None:
            raise RuntimeError("JSBSimQuad.state before start()")
        (lat, lon, r_ft, h_ft, vn, ve, vd, p, q, r, phi, theta, psi) = [
            get() for get in self._handles().state_getters]
        r_m = r_ft * FT_M
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _euler_to_R_rows(phi, theta, psi)
        x0n, x0e = self._x0_ne
        flat = np.array([x0n + lat * r_m, x0e + lon * r_m * math.cos(lat), -h_ft * FT_M,
                         vn * FT_M, ve * FT_M, vd * FT_M, p, q, r])
        return VehicleState(t_s=self._k * self._dt, x_ned_m=flat[0:3], v_ned_m_s=flat[3:6],
                            R=np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]]),
                            Omega_frd_rad_s=flat[6:9])

    def truth(self) -> VehicleTruth:
        """The true state now (see :class:`VehicleTruth`), SI NED/FRD."""
        if self._fdm is None:
            raise RuntimeError("JSBSimQuad.truth before start()")
        (lat, lon, r_ft, h_ft, vn, ve, vd, p, q, r, fbx, fby, fbz, m_sl, ixx, iyy, izz, g_ft,
         wn, we, wd, phi, theta, psi) = [get() for get in self._handles().truth_getters]
        r_m = r_ft * FT_M
        # R and its quaternion from JSBSim's Euler angles (see _euler_to_R_rows).
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _euler_to_R_rows(phi, theta, psi)
        R = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
        c1, s1 = math.cos(0.5 * phi), math.sin(0.5 * phi)
        c2, s2 = math.cos(0.5 * theta), math.sin(0.5 * theta)
        c3, s3 = math.cos(0.5 * psi), math.sin(0.5 * psi)
        qw = c1 * c2 * c3 + s1 * s2 * s3
        qx = s1 * c2 * c3 - c1 * s2 * s3
        qy = c1 * s2 * c3 + s1 * c2 * s3
        qz = c1 * c2 * s3 - s1 * s2 * c3
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        mass_kg = m_sl * SLUG_KG
        k_f = LBF_N / mass_kg
        f0, f1, f2 = fbx * k_f, fby * k_f, fbz * k_f
        x0n, x0e = self._x0_ne
        xd = -h_ft * FT_M
        # Weight on the gear: any contact point at or below the ground plane (down >= 0).
        wow = False
        for cx, cy, cz in self._contacts_tuples:
            if xd + (cx * r20 + cy * r21 + cz * r22) > -1e-6:
                wow = True
                break
        S = _SLUGFT2_KGM2
        flat = np.array([
            x0n + lat * r_m, x0e + lon * r_m * math.cos(lat), xd,      # 0:3 x
            vn * FT_M, ve * FT_M, vd * FT_M,                           # 3:6 v
            p, q, r,                                                   # 6:9 Omega
            f0, f1, f2,                                                # 9:12 specific force
            qw, qx, qy, qz,                                            # 12:16 q
            ixx * S, iyy * S, izz * S,                                 # 16:19 J
            wn * FT_M, we * FT_M, wd * FT_M,                           # 19:22 wind
            *self._force_now, *self._moment_now,                       # 22:25, 25:28
            r00 * f0 + r01 * f1 + r02 * f2,                            # 28:31 R f + g e3
            r10 * f0 + r11 * f1 + r12 * f2,
            r20 * f0 + r21 * f1 + r22 * f2 + g_ft * FT_M,
            *self._w_now,                                              # 31: rotor speeds
        ])
        return VehicleTruth(
            t_s=self._k * self._dt,
            x_ned_m=flat[0:3],
            v_ned_m_s=flat[3:6],
            R=R,
            q_wxyz=flat[12:16],
            Omega_frd_rad_s=flat[6:9],
            specific_force_frd_m_s2=flat[9:12],
            accel_ned_m_s2=flat[28:31],
            omega_rotor_rad_s=flat[31:],
            force_dist_ned_N=flat[22:25],
            moment_dist_frd_Nm=flat[25:28],
            wind_ned_m_s=flat[19:22],
            mass_kg=mass_kg,
            inertia_diag_kg_m2=flat[16:19],
            on_ground=wow,
        )
