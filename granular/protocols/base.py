"""Protocols: schedules of minimizations.

A protocol is a value: a list of :class:`Stage` s known before the run starts
(a pressure ladder, a shear-stress path), each minimized from the end of the
previous one, and a summary of the stages' results.  Because the schedule is
known up front, a killed run resumes at the stage where it stopped.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .._plugin import Plugin
from ..results import ProtocolSummary, StageMeasures


@dataclass
class Stage:
    """One minimization of a protocol.

    Attributes
    ----------
    label : str
    pressure : float
        External pressure (energy/length³).
    deviatoric : ndarray (3, 3)
        External deviatoric stress (reference-cell form, see :mod:`granular.enthalpy`).
    """

    label: str
    pressure: float
    deviatoric: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    #: Cell strategy entry for this stage (``None``: the spec's cell).
    cell: dict | None = None
    #: Begin this stage from a fresh seeded start instead of the previous stage's final
    #: state: the spec's random initial state drawn with the seed ``spec.seed + start``
    #: (``None``: go on from the previous stage; the first stage always starts from the
    #: spec's initial state, with the seed ``spec.seed + start`` where ``start`` is set).
    start: int | None = None
    #: Analysis entries (``{"kind": ..., **params}``) run on this stage's final state; their
    #: scalars join the stage result's ``analysis`` figures (``"kind.figure"``).
    analyses: tuple = ()


class Protocol(Plugin, ABC):
    """A schedule of minimizations and the summary of their results.

    A protocol declares the figures it reports the way it declares its parameters:
    ``Summary`` (a :class:`~granular.results.ProtocolSummary`) for the run and
    ``Measures`` (a :class:`~granular.results.StageMeasures`) for what it measures after
    each stage.  The run file stores them and reads them back whole.

    The ``stage_results`` the methods receive are :class:`~granular.results.StageResult`
    values (readable by key, as ``r["density"]``).
    """

    Summary: ClassVar[type[ProtocolSummary]] = ProtocolSummary
    Measures: ClassVar[type[StageMeasures]] = StageMeasures

    @abstractmethod
    def stages(self, pressure: float, deviatoric: np.ndarray) -> list[Stage]:
        """The schedule, given the spec's external stress."""

    #: The spec's seed, set when the run is built (``Simulation``): a protocol whose stages
    #: draw seeded starts (``Stage.start``) reports the seed of each as ``seed + start``.
    seed: int | None = None
    #: Run the spec's analyses after every stage (their scalars join the stage summary).
    analyses_every_stage: bool = False
    #: CPU cost of a stage after the first relative to the first (for sweep estimates).
    stage_cost: float = 1.0
    #: The protocol looks for packings whose grains touch their own periodic images on
    #: purpose (lattice packings, a few grains per cell): no "periodic film" warning.
    self_images: bool = False

    def summarize(self, stage_results: list) -> ProtocolSummary:
        """Protocol-level figures from the stage results (default: none)."""
        return self.Summary()

    def resolve(self, index: int, stage: Stage, stage_results: list) -> Stage:
        """The stage to run at ``index``, given the results of the stages before it (a
        stress referred to the jammed state, say); default: ``stage`` as scheduled.  Must
        depend only on ``stage_results``, so that a resumed run repeats it."""
        return stage

    def stage_measures(self, previous, current) -> StageMeasures:
        """Scalars comparing a stage's final state with the previous stage's (both
        :class:`~granular.state.State` in the run's frame and basis), stored in the
        stage result; default: none."""
        return self.Measures()

    def should_stop(self, stage_results: list) -> str | None:
        """A reason to end the schedule early (e.g. the packing flowed), or ``None``."""
        return None

    def final_stage(self, stage_results: list) -> int | None:
        """The index of the stage whose final state is the run's final state (the state the
        run file stores, and whose figures are the run summary's), given the stage results;
        default ``None``: the last stage run.  A search over several starts returns its best."""
        return None

    @property
    def random_starts(self) -> int:
        """How many different seeded starts the schedule draws (stages with ``start`` set);
        more than one needs the spec's random initial state."""
        return 1
