"""JSBSim aircraft XML for a multirotor, generated from :class:`VehicleParams`.

The XML is produced as a string (no I/O here); :class:`~sim_bridge.vehicle.jsbsim_quad.JSBSimQuad`
writes it into a temporary folder at ``start()``, so the model works from an installed
wheel as well as from the repository.

Mapping (see ``docs/vehicle.md``):

* ``<planet>``: a sphere of radius 6378137 m, not rotating, ``GM = g0 R^2``, ``J2 = 0``, so
  gravity at the surface is exactly :data:`GRAVITY_M_S2` and there is no Coriolis or
  centrifugal term (JSBSim's default rotating WGS84 earth makes ``thrust = m g`` climb).
* ``<mass_balance>``: empty weight, diagonal inertia, CG at the structural origin; one
  ``<pointmass>`` per payload event (weight switched at run time).
* ``<ground_reactions>``: one ``STRUCTURE`` contact per ``params.ground`` point.
* ``<external_reactions>``: per rotor a BODY ``<force>`` ``rotorI`` along body -z at the
  rotor hub, magnitude (lbf) set from Python each step; one BODY ``<moment>`` ``yaw``
  about body +z for the summed reaction torque (lbf ft); three BODY drag forces whose
  magnitude is a JSBSim ``<function>`` of the air-relative velocity; one LOCAL (NED)
  ``<force>`` ``dist_force`` and one BODY ``<moment>`` ``dist_moment`` for the external
  disturbance profiles (components set from Python).

JSBSim's structural frame has x aft, y right, z up (locations); BODY directions are FRD.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sanm_companion.core.params import GRAVITY_M_S2, VehicleParams

__all__ = [
    "FT_M", "LBF_N", "SLUG_KG", "PLANET_RADIUS_M", "PayloadMass", "frd_to_structural_m",
    "build_aircraft_xml", "MODEL_NAME",
]

FT_M = 0.3048
"""Metres per foot (exact)."""
LBF_N = 4.4482216152605
"""Newtons per pound-force (exact)."""
SLUG_KG = LBF_N / FT_M
"""Kilograms per slug (lbf s^2 / ft)."""
PLANET_RADIUS_M = 6378137.0
"""Radius of the spherical, non-rotating planet, m."""
MODEL_NAME = "sanm_quad"
"""Aircraft name (folder and file stem) of the generated model."""


@dataclass(frozen=True)
class PayloadMass:
    """A JSBSim point mass used for one payload event.

    Attributes:
        name: point-mass name in the XML.
        mass_kg: mass when attached, kg.
        location_frd_m: position relative to the vehicle's (empty) centre of mass, body FRD, m, (3,).
        attached_at_start: weight at load time is ``mass_kg`` if True, else 0.
    """

    name: str
    mass_kg: float
    location_frd_m: tuple[float, float, float]
    attached_at_start: bool


def frd_to_structural_m(p_frd_m: Sequence[float]) -> tuple[float, float, float]:
    """Body FRD offset from the CG (m) -> JSBSim structural location (x aft, y right, z up), m."""
    x, y, z = (float(v) for v in p_frd_m)
    return (-x, y, -z)


def _loc(tag_attrs: str, p_frd_m: Sequence[float]) -> str:
    x, y, z = frd_to_structural_m(p_frd_m)
    return (f"<location{tag_attrs} unit=\"M\"><x>{x!r}</x><y>{y!r}</y><z>{z!r}</z></location>")


def _dir(x: float, y: float, z: float) -> str:
    return f"<direction><x>{x!r}</x><y>{y!r}</y><z>{z!r}</z></direction>"


def build_aircraft_xml(params: VehicleParams, payloads: Sequence[PayloadMass] = ()) -> str:
    """The JSBSim aircraft file (``fdm_config``) for ``params``, as a string.

    Args:
        params: the TRUE vehicle (after any deviations).
        payloads: point masses for payload events.

    Returns:
        XML text. Rotor forces are named ``rotor0`` .. ``rotor{n-1}`` in actuator order.
    """
    R = PLANET_RADIUS_M
    gm_ft3_s2 = GRAVITY_M_S2 * R * R / FT_M ** 3
    # Inertia in slug ft^2 with exact factors (JSBSim's own KG*M2 factor is rounded at 1e-4).
    Jx, Jy, Jz = (j / (SLUG_KG * FT_M * FT_M) for j in params.inertia_diag_kg_m2)
    lines: list[str] = [
        '<?xml version="1.0"?>',
        f'<fdm_config name="{MODEL_NAME}" version="2.0" release="BETA">',
        f"  <fileheader><author>sanm-companion</author><description>multirotor "
        f"{params.name} generated from its vehicle file</description></fileheader>",
        '  <planet name="sphere_nonrotating">',
        f'    <semimajor_axis unit="M">{R!r}</semimajor_axis>',
        f'    <semiminor_axis unit="M">{R!r}</semiminor_axis>',
        '    <rotation_rate unit="RAD/SEC">0.0</rotation_rate>',
        f'    <GM unit="FT3/SEC2">{gm_ft3_s2!r}</GM>',
        '    <J2>0.0</J2>',
        '  </planet>',
        '  <metrics>',
        '    <wingarea unit="M2">1.0</wingarea><wingspan unit="M">1.0</wingspan><chord unit="M">1.0</chord>',
        '    ' + _loc(' name="AERORP"', (0, 0, 0)),
        '    ' + _loc(' name="EYEPOINT"', (0, 0, 0)),
        '    ' + _loc(' name="VRP"', (0, 0, 0)),
        '  </metrics>',
        '  <mass_balance>',
        f'    <ixx unit="SLUG*FT2">{Jx!r}</ixx><iyy unit="SLUG*FT2">{Jy!r}</iyy><izz unit="SLUG*FT2">{Jz!r}</izz>',
        '    <ixy unit="SLUG*FT2">0.0</ixy><ixz unit="SLUG*FT2">0.0</ixz><iyz unit="SLUG*FT2">0.0</iyz>',
        f'    <emptywt unit="KG">{params.mass_kg!r}</emptywt>',
        '    ' + _loc(' name="CG"', (0, 0, 0)),
    ]
    for p in payloads:
        w = p.mass_kg if p.attached_at_start else 0.0
        lines += [
            f'    <pointmass name="{p.name}">',
            f'      <weight unit="KG">{w!r}</weight>',
            '      ' + _loc('', p.location_frd_m),
            '    </pointmass>',
        ]
    lines.append('  </mass_balance>')
    lines.append('  <ground_reactions>')
    if params.ground is not None:
        g = params.ground
        for i, pos in enumerate(g.positions_frd_m):
            lines += [
                f'    <contact type="STRUCTURE" name="leg{i}">',
                '      ' + _loc('', pos),
                f'      <static_friction>{g.friction!r}</static_friction>',
                f'      <dynamic_friction>{g.friction!r}</dynamic_friction>',
                f'      <spring_coeff unit="N/M">{g.spring_N_per_m!r}</spring_coeff>',
                f'      <damping_coeff unit="N/M/SEC">{g.damping_N_s_per_m!r}</damping_coeff>',
                '    </contact>',
            ]
    lines.append('  </ground_reactions>')
    lines.append('  <external_reactions>')
    for i, rotor in enumerate(params.rotors):
        lines += [
            f'    <force name="rotor{i}" frame="BODY" unit="LBS">',
            '      ' + _loc('', rotor.position_frd_m),
            '      ' + _dir(0.0, 0.0, -1.0),
            '    </force>',
        ]
    lines += [
        '    <moment name="yaw" frame="BODY" unit="LBSFT">',
        '      ' + _dir(0.0, 0.0, 1.0),
        '    </moment>',
    ]
    # Body drag: F_i = -0.5 rho |v_air| v_air_i CdA_i per FRD axis, on the air-relative
    # velocity. rho [slug/ft^3] * |v| [ft/s] * v [ft/s] * CdA [ft^2] = lbf.
    for axis, comp, cda in zip("xyz", "uvw", params.drag_area_m2, strict=True):
        if cda <= 0.0:
            continue
        cda_ft2 = cda / FT_M ** 2
        d = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[axis]
        lines += [
            f'    <force name="drag_{axis}" frame="BODY" unit="LBS">',
            '      <function><product>',
            f'        <value>{-0.5 * cda_ft2!r}</value>',
            '        <property>atmosphere/rho-slugs_ft3</property>',
            '        <property>velocities/vt-fps</property>',
            f'        <property>velocities/{comp}-aero-fps</property>',
            '      </product></function>',
            '      ' + _loc('', (0, 0, 0)),
            '      ' + _dir(*d),
            '    </force>',
        ]
    lines += [
        '    <force name="dist_force" frame="LOCAL" unit="LBS">',
        '      ' + _loc('', (0, 0, 0)),
        '      ' + _dir(1.0, 0.0, 0.0),
        '    </force>',
        '    <moment name="dist_moment" frame="BODY" unit="LBSFT">',
        '      ' + _dir(1.0, 0.0, 0.0),
        '    </moment>',
        '  </external_reactions>',
        '  <propulsion/>',
        "  <aerodynamics>",
        "    <axis name=\"X\"/><axis name=\"Y\"/><axis name=\"Z\"/>",
        "    <axis name=\"ROLL\"/><axis name=\"PITCH\"/><axis name=\"YAW\"/>",
        "  </aerodynamics>",
        '</fdm_config>',
        '',
    ]
    return "\n".join(lines)
