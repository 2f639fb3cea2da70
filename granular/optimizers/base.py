"""Optimizers minimize a flat problem and know nothing about cells or grains.

A :class:`Problem` offers a value (the enthalpy) and its exact gradient over
one flat float64 vector, a diagonal preconditioner, a bound on the step, a
convergence test and a hook to re-parametrize.  Cell strategies build such a
problem (see :mod:`granular.enthalpy`); an optimizer only moves the vector.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from pydantic import Field

from .._plugin import Parameters, Plugin


@dataclass
class Check:
    """Result of a problem's convergence test at a point.

    Attributes
    ----------
    converged : bool
        All of the problem's residuals are below their tolerances.
    residuals : dict[str, float]
        Named, dimensionless residuals (for display and history).
    """

    converged: bool
    residuals: dict = field(default_factory=dict)


@runtime_checkable
class Problem(Protocol):
    """What an optimizer sees: a smooth function of one flat vector."""

    def value_and_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Value ``f(x)`` and gradient ``∂f/∂x`` (same shape as ``x``)."""

    def preconditioner(self, x: np.ndarray) -> np.ndarray:
        """Positive diagonal estimate of the inverse Hessian at ``x``, shape ``(n,)``.

        Only its relative sizes matter (optimizers rescale it)."""

    def max_step(self, x: np.ndarray, direction: np.ndarray) -> float:
        """Largest ``α > 0`` such that ``x + α·direction`` is an admissible step
        (bounded strain and displacement); ``inf`` when unbounded."""

    def check(self, x: np.ndarray) -> Check:
        """Convergence test at ``x`` (at the point of the latest evaluation)."""

    def rebase(self, x: np.ndarray) -> np.ndarray | None:
        """Return a re-parametrized equivalent of ``x`` when the parametrization
        should be refreshed (optimizer memory is then reset), else ``None``."""


@dataclass
class IterationInfo:
    """Passed to the optimizer's callback after every iteration."""

    iteration: int
    evaluations: int
    x: np.ndarray
    value: float
    gradient: np.ndarray
    check: Check
    #: Returns the optimizer's internal state (a dict of arrays and numbers)
    #: such that ``minimize(..., resume=snapshot())`` continues bit-for-bit;
    #: ``None`` for optimizers that cannot resume exactly.
    snapshot: Callable[[], dict] | None = None


@dataclass
class OptimizeResult:
    """Outcome of one minimization."""

    x: np.ndarray
    value: float
    gradient: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    message: str
    check: Check | None = None


class OptimizerParams(Parameters):
    max_iterations: int = Field(1_000_000, gt=0, description="Stop after this many iterations.")


class Optimizer(Plugin, ABC):
    """Minimizes a :class:`Problem`."""

    Params = OptimizerParams

    @abstractmethod
    def minimize(self, problem: Problem, x0: np.ndarray,
                 callback: Callable[[IterationInfo], bool | None] | None = None,
                 max_iterations: int | None = None, resume: dict | None = None) -> OptimizeResult:
        """Minimize ``problem`` from ``x0``.

        ``callback(info)`` runs after each iteration; returning ``True`` stops
        the run (``converged`` is then False unless the check says so).
        ``max_iterations`` overrides the parameter of the same name (a total,
        counting resumed iterations).  ``resume`` is a dict returned by
        ``info.snapshot()``: the optimizer continues from that state (``x0``
        must be the snapshot's point).  Optimizers that cannot resume exactly
        restart from ``x0`` and say so in their docstring.
        """
