"""Analyses: measurements on a state, run only when a spec or a command asks."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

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


class Analysis(Plugin, ABC):
    """``compute(input) → dict`` of plain values and arrays."""

    @abstractmethod
    def compute(self, data: AnalysisInput) -> dict:
        """Measure ``data.state``; return named figures (numbers, lists, arrays)."""


def contacts_of(data: AnalysisInput):
    """All contacts of ``data.state`` (:func:`granular.contacts.state_contacts`, zero skin)."""
    from ..contacts import state_contacts

    return state_contacts(data.state, data.potential)
