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
    potential : Potential
        Prepared for ``state``'s species.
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
    """All contacts of the state (pairs found with zero skin)."""
    from ..broadphase.celllist import CellList

    st = data.state
    radii = np.array([data.potential.interaction_radius(s) for s in st.shapes])[st.species]
    pl = CellList(skin=0.0).pairs(st.fractional, st.cell, radii, 0.0)
    return data.potential.contacts(st.positions, st.orientations, st.cell, pl.i, pl.j, pl.shift)
