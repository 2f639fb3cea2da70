"""Cell strategies: which metric variables are free, and how they map to ``g``.

A cell strategy is the only thing that differs between variable-cell,
fixed-shape and isochoric jamming.  It maps its own variables ``x_c`` to the
metric ``g = hᵀh`` and maps the metric derivative back by the chain rule; the
grain variables and the optimizer are the same for every strategy.

The metric derivative ``D`` is the symmetric 3×3 matrix with
``δH = tr(D δg)`` for every symmetric ``δg``.  For the six independent entries
``(g11, g22, g33, g23, g13, g12)`` this gives ``∂H/∂g_ii = D_ii`` and
``∂H/∂g_ij = 2 D_ij`` (the shared off-diagonal variable counts twice).
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from .._plugin import Plugin

#: Order of the six independent metric entries in a variable cell's vector.
METRIC_INDEX = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))


class Cell(Plugin, ABC):
    """Maps a strategy's cell variables to the metric tensor and back.

    A strategy is bound to a reference metric (the cell at the start of a
    minimization) by :meth:`bind`; fixed entries keep their reference values.
    """

    #: Whether the strategy means the same thing in any lattice basis of the same cell (then
    #: the problem may reduce a strongly skewed basis).  A mask of metric entries does not.
    basis_independent: bool = False

    def bind(self, g_ref: np.ndarray) -> None:
        """Fix the reference metric (shape (3, 3), symmetric positive definite)."""
        self.g_ref = np.array(g_ref, dtype=float)

    def rebase(self, xc: np.ndarray) -> np.ndarray | None:
        """Re-bind the reference to the current metric when the variables have
        drifted far from it; return the new variables, or ``None`` if unchanged."""
        return None

    @property
    @abstractmethod
    def n_variables(self) -> int:
        """Number of free cell variables (0 … 6)."""

    @abstractmethod
    def variables(self, g: np.ndarray) -> np.ndarray:
        """Cell variables, shape (n_variables,), of the metric ``g``."""

    @abstractmethod
    def metric(self, xc: np.ndarray) -> np.ndarray:
        """Metric ``g`` (3, 3) of the cell variables ``xc``."""

    @abstractmethod
    def gradient(self, D: np.ndarray) -> np.ndarray:
        """``∂H/∂x_c`` from the metric derivative ``D`` (see module docstring)."""

    @abstractmethod
    def direction(self, dxc: np.ndarray) -> np.ndarray:
        """The metric change ``δg`` (3, 3) of a change ``dxc`` of the variables."""

    @abstractmethod
    def residuals(self, D: np.ndarray, g: np.ndarray, pressure: float, ginv=None, volume=None) -> np.ndarray:
        """Dimensionless residual of each free variable: ``|∂H/∂x|`` over the size
        of the pressure term's derivative, so that for a cubic cell the entries are
        ``|σ_net,ij| / p`` (variable cell) or ``|p_int/p - 1|`` (fixed shape)."""

    @abstractmethod
    def curvature(self, g: np.ndarray, bulk_stiffness: float, ginv=None) -> np.ndarray:
        """Estimated ``∂²H/∂x_c²`` (for the diagonal preconditioner), shape
        (n_variables,).  ``bulk_stiffness`` ≈ ``V·C``, ``C`` an elastic modulus."""
