"""Hydrostatic (or any fixed-stress) jamming: one minimization at the spec's stress."""
from __future__ import annotations

from .._plugin import Parameters
from .base import Protocol, Stage


class HydrostaticParams(Parameters):
    pass


class HydrostaticJamming(Protocol):
    """Minimize the enthalpy once at ``σ_ext = p I + τ`` from the initial state.

    With the default random start at φ0 = 0.001 this is the paper's protocol
    (Sec. III): the cell contracts until the grains jam at the applied stress.
    """

    Params = HydrostaticParams

    def stages(self, pressure, deviatoric):
        return [Stage("jam", pressure, deviatoric)]
