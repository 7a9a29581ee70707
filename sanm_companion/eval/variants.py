"""Controller variants of the evaluation: a name -> (control law, settings transform).

=====================  ====================  =============================================
variant                law                   settings
=====================  ====================  =============================================
geometric              geometric             Lee 2010 on the nominal model
geometric-integral     geometric-integral    geometric + bounded position/attitude integrals
sanm                   sanm                  every slice on, the gains file's networks
sanm-adaptive-only     sanm                  mass + inertia slices only (no networks)
sanm-networks-only     sanm                  both RBF network families only (m, J nominal)
sanm-n<N>              sanm                  every slice, N neurons per network
                                             (``default_centres(N)``), e.g. sanm-n9
=====================  ====================  =============================================

Pure: no I/O.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from sanm_companion.config.controller_file import ControllerConfig, SliceMask

__all__ = ["Variant", "parse_variant", "KNOWN_VARIANTS", "MAX_NEURONS"]

MAX_NEURONS = 400
"""Largest neuron count a ``sanm-n<N>`` variant accepts (as the gains file)."""

KNOWN_VARIANTS = ("geometric", "geometric-integral", "sanm", "sanm-adaptive-only",
                  "sanm-networks-only", "sanm-n<N>")
"""Names (and the one pattern) :func:`parse_variant` accepts."""

_ON = (True, True, True)
_OFF = (False, False, False)
_NEURONS = re.compile(r"^sanm-n([0-9]+)$")


@dataclass(frozen=True)
class Variant:
    """One controller variant.

    Attributes:
        name: the variant's name as written in a suite file.
        law: the control law passed to ``make_controller``: ``"geometric"``,
            ``"geometric-integral"`` or ``"sanm"``.
        neurons: neurons per network (``sanm-n<N>``), or None to keep the gains file's.
        slices: the SANM slice mask to use, or None to keep the gains file's.
    """

    name: str
    law: str
    neurons: int | None = None
    slices: SliceMask | None = None

    def configure(self, cfg: ControllerConfig) -> ControllerConfig:
        """The controller settings of this variant, derived from a scenario's ``cfg``."""
        if self.neurons is None and self.slices is None:
            return cfg
        return cfg.with_sanm(neurons=self.neurons, slices=self.slices)


def parse_variant(name: str) -> Variant:
    """The :class:`Variant` called ``name``.

    Raises:
        ValueError: for an unknown name or a neuron count outside 1..MAX_NEURONS.
    """
    if name in ("geometric", "geometric-integral", "sanm"):
        return Variant(name, name)
    if name == "sanm-adaptive-only":
        return Variant(name, "sanm", slices=SliceMask(mass=_ON, inertia=_ON, net_x=_OFF, net_R=_OFF))
    if name == "sanm-networks-only":
        return Variant(name, "sanm", slices=SliceMask(mass=_OFF, inertia=_OFF, net_x=_ON, net_R=_ON))
    m = _NEURONS.match(name)
    if m:
        n = int(m.group(1))
        if not 1 <= n <= MAX_NEURONS:
            raise ValueError(f"{name!r}: neurons per network must be in 1..{MAX_NEURONS}, got {n}")
        return Variant(name, "sanm", neurons=n)
    raise ValueError(f"unknown controller variant {name!r} (known: {', '.join(KNOWN_VARIANTS)})")
