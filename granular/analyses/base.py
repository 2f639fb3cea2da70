"""Analyses: measurements on a state, run only when a spec or a command asks."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .._plugin import Plugin


@dataclass
class AnalysisInput:
    """What an analysis may use.

    Attributes
    ----------
    state : State
    potential : BoundPotential
        The run's evaluator, bound for ``state``'s shapes and species
        (:meth:`granular.potentials.base.Potential.bind`); an unbound
        :class:`~granular.potentials.base.Potential` is accepted and bound on use.
    pressure : float
        External pressure of the stage (energy/length³).
    deviatoric : ndarray (3, 3)
    """

    state: object
    potential: object
    pressure: float
    deviatoric: np.ndarray


#: Values of :attr:`Analysis.cost`.
COSTS = ("cheap", "costly")
#: Values of :attr:`Analysis.applies_to`.
APPLIES_TO = ("any", "polyhedra", "oriented")


class Analysis(Plugin, ABC):
    """``compute(input) → dict`` of plain values and arrays.

    Attributes
    ----------
    cost : {"cheap", "costly"}
        ``"cheap"``: no minimization and no matrix over all degrees of freedom, about
        the work of finding the state's contacts (``granular analyze RUN.h5`` without
        names runs it); ``"costly"`` (the default, so that an analysis that does not say
        is never run unasked): only when named (a Hessian, normal modes, ...).
    applies_to : {"any", "polyhedra", "oriented"}
        Grains it measures: any, convex polyhedra (at least one polyhedral species),
        grains with an orientation.  :meth:`applies` decides for a run's shapes.
    """

    cost: ClassVar[str] = "costly"
    applies_to: ClassVar[str] = "any"

    @classmethod
    def applies(cls, shapes) -> bool:
        """Whether the analysis measures something on grains of these ``shapes``."""
        if cls.applies_to == "polyhedra":
            from ..geometry import is_polyhedron

            return any(bool(getattr(s, "has_orientation", False)) and is_polyhedron(s) for s in shapes)
        if cls.applies_to == "oriented":
            return any(bool(getattr(s, "has_orientation", False)) for s in shapes)
        return True

    @abstractmethod
    def compute(self, data: AnalysisInput) -> dict:
        """Measure ``data.state``; return named figures (numbers, lists, arrays)."""


def contacts_of(data: AnalysisInput):
    """All contacts of ``data.state`` (:func:`granular.contacts.state_contacts`, zero skin)."""
    from ..contacts import state_contacts

    return state_contacts(data.state, data.potential)
