"""Build a run from a validated spec: every object it names, made once.

:class:`Simulation` only builds — shapes, the potential, the cell strategy, optimizer,
broad phase, protocol, analyses, the initial state and each stage's
:class:`~granular.enthalpy.EnthalpyProblem`.  Carrying the run out is the run loop's
(:mod:`granular.loop`); what it returns is typed in :mod:`granular.results`.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Callable

import numpy as np

from . import registry
from ._fixedmath import cbrt
from .enthalpy import EnthalpyProblem, StepLimits, Tolerances
from .kernels import fixed
from .results import RunResult
from .spec import FileStart, RunSpec
from .state import State


class Simulation:
    """The objects a run spec names, ready to run.

    Parameters
    ----------
    spec : RunSpec or dict
        A validated spec (a dict is validated first).
    """

    def __init__(self, spec: RunSpec | dict):
        if not isinstance(spec, RunSpec):
            spec = RunSpec.from_data(spec)
        self.spec = spec
        self.shapes = spec.shapes  # built once, while the spec was validated
        self.potential = registry.create("potentials", spec.potential)
        self.cell = registry.create("cells", spec.cell)
        self.optimizer = registry.create("optimizers", spec.optimizer)
        self.broad_phase = registry.create("broadphases", spec.broad_phase)
        self.protocol = registry.create("protocols", spec.protocol)
        self.protocol.seed = spec.seed
        self.analyses = [registry.create("analyses", a) for a in spec.analyses]
        self.species = np.repeat(np.arange(len(spec.grains)), [g.count for g in spec.grains])
        #: The potential bound once to the run's shapes and species (immutable, shared by
        #: every stage, summary and analysis).
        self.evaluator = self.potential.bind(self.shapes, self.species)
        self._stage_cells: dict[str, object] = {}
        self._stage_analyses: dict[str, object] = {}

    # -- provenance ---------------------------------------------------------
    def provenance(self) -> dict:
        import platform

        import numba
        import scipy

        from . import __version__

        plugins = {}
        for role, entry in self.spec.plugin_entries():  # nested entries (a shear_cell) too
            i = registry.info(role, entry["kind"])
            plugins[f"{role}/{entry['kind']}"] = {"value": i.value, "distribution": i.distribution,
                                                  "version": i.version, "source": i.source}
        return {"granular": __version__, "python": platform.python_version(), "numpy": np.__version__,
                "scipy": scipy.__version__, "numba": numba.__version__, "plugins": plugins}

    # -- states --------------------------------------------------------------
    def initial_state(self, start: int | None = None) -> State:
        """The seeded start the spec asks for.

        Parameters
        ----------
        start : int, optional
            Draw start number ``start`` of a protocol with several starts: the random
            initial state with the seed ``spec.seed + start`` (``None`` or 0: the spec's
            own seed).  A start from a file is the same for every ``start``; a spec that
            asks for several is refused when it is read (``Protocol.random_starts``).
        """
        init = self.spec.initial
        if isinstance(init, FileStart):
            if init.format == "gsd":
                from .export.gsd import read_gsd_state

                state = read_gsd_state(init.path, frame=init.frame, shapes=list(self.shapes))
            elif init.format == "xyz":
                from .export.xyz import read_xyz_state

                state = read_xyz_state(init.path, shapes=list(self.shapes))
            else:
                from .io.hdf5 import read_state

                state = read_state(init.path, shapes=list(self.shapes))
            if state.n_grains != len(self.species):
                raise ValueError(f"initial.path: {init.path} holds {state.n_grains} grains, the spec "
                                 f"asks for {len(self.species)}")
            state.shapes = list(self.shapes)
            state.species = self.species.copy()
            return state
        rng = np.random.default_rng(self.spec.seed + (start or 0))
        n = len(self.species)
        vol = float(sum(self.shapes[k].volume for k in self.species))
        L = cbrt(vol / init.density)
        frac = rng.random((n, 3))
        oriented = np.array([s.has_orientation for s in self.shapes])[self.species]
        q = None
        if oriented.any():
            from .kernels.rotation import random_quaternions

            q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
            q[oriented] = random_quaternions(rng, int(oriented.sum()))
        h = np.eye(3) * L
        if init.cell_strain > 0:  # drawn last: a cubic start draws what it always drew
            e = rng.uniform(-init.cell_strain, init.cell_strain, (3, 3))
            h = np.eye(3) + 0.5 * (e + e.T)
            h *= L / cbrt(fixed.det3(h))
        return State(h, frac, q, self.species.copy(), list(self.shapes))

    def stage_analyses(self, entries) -> list:
        """The analysis objects of a stage's ``analyses`` entries (built once per run)."""
        import json

        out = []
        for entry in entries:
            key = json.dumps(entry, sort_keys=True)
            a = self._stage_analyses.get(key)
            if a is None:
                a = self._stage_analyses[key] = registry.create("analyses", entry)
            out.append(a)
        return out

    def problem(self, state: State, pressure: float, deviatoric, cell: dict | None = None) -> EnthalpyProblem:
        """The enthalpy problem of one stage (``cell``: a cell entry overriding the spec's)."""
        lim, conv = self.spec.limits, self.spec.convergence
        if cell is None:
            strategy = self.cell
        else:  # a stage's own cell entry (a shear protocol's shear_cell): built once per run
            import json

            key = json.dumps(cell, sort_keys=True)
            strategy = self._stage_cells.get(key)
            if strategy is None:
                strategy = self._stage_cells[key] = registry.create("cells", cell)
        # each problem binds its own copy of the strategy to its reference metric (the built object
        # stays unbound), so building the next stage's problem leaves an earlier one intact
        strategy = copy.copy(strategy)
        return EnthalpyProblem(state, self.evaluator, self.broad_phase, strategy, pressure, deviatoric,
                               limits=StepLimits(lim.displacement, lim.rotation, lim.strain),
                               tolerances=Tolerances(conv.force, conv.stress))

    # -- running -------------------------------------------------------------
    def run(self, out: str | Path | None = None, progress: bool | Callable = False,
            resume: bool = False) -> RunResult:
        """Carry out the protocol (:class:`granular.loop.Run`); write ``out`` (HDF5) with
        checkpoints if given."""
        from .loop import Run

        return Run(self, out=out, progress=progress, resume=resume).run()
