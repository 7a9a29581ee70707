"""The simulated vehicle: a JSBSim multirotor, its rotor model and its disturbances.

Public API: :class:`JSBSimQuad`, :class:`VehicleTruth`, :class:`DisturbanceSpec`,
:func:`disturbances_from_table`, :func:`apply_deviations`. See ``docs/vehicle.md`` and
``docs/disturbances.md``.
"""

from sim_bridge.vehicle.disturbances import (
    DisturbanceSpec,
    Gust,
    MotorEfficiency,
    PayloadEvent,
    Profile,
    SineComponent,
    WindSpec,
    apply_deviations,
    disturbances_from_table,
)
from sim_bridge.vehicle.jsbsim_quad import JSBSimQuad
from sim_bridge.vehicle.truth import VehicleTruth

__all__ = [
    "JSBSimQuad", "VehicleTruth", "DisturbanceSpec", "Profile", "SineComponent", "WindSpec", "Gust",
    "PayloadEvent", "MotorEfficiency", "disturbances_from_table", "apply_deviations",
]
