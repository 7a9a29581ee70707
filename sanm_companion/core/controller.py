"""Controller factory: one name -> one controller object with the shared interface.

Every controller has::

    name: str
    initial_state() -> ControllerState
    step(state, meas: VehicleState, ref: TrajectorySample) -> (ControllerState, ControlOutput)
    estimates(state, out=None) -> {"m_bar_kg", "J_bar_kg_m2", "phi_x_bar_m_s2", "phi_R_bar_rad_s2"}
        (with ``out``, the step's ControlOutput: the disturbance estimates that step used;
        without: the networks evaluated at zero error)

and is itself immutable after construction (all memory is in the state object).
"""

from __future__ import annotations

from sanm_companion.core.geometric import GeometricController
from sanm_companion.core.params import VehicleParams
from sanm_companion.core.sanm import SanmController
from sanm_companion.core.settings import ControllerConfig

__all__ = ["CONTROLLER_NAMES", "make_controller"]

CONTROLLER_NAMES = ("geometric", "geometric-integral", "sanm")


def make_controller(name: str, cfg: ControllerConfig, nominal: VehicleParams, J_known: bool = True):
    """Build a controller.

    Args:
        name: ``"geometric"`` (Lee 2010), ``"geometric-integral"`` or ``"sanm"``.
        cfg: settings (see configs/controllers/default.toml).
        nominal: the controller's nominal vehicle model.
        J_known: SANM Scenario 1 (True) or 2 (False); the baselines always use the
            nominal J (they have no other way to compute their moment).
    """
    if name == "sanm":
        return SanmController(cfg, nominal, J_known=J_known)
    if name == "geometric":
        return GeometricController(cfg, nominal, integral=False)
    if name == "geometric-integral":
        return GeometricController(cfg, nominal, integral=True)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")

