"""Build a run from a spec and carry it out: stages, history, checkpoints, summary."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import registry
from .enthalpy import EnthalpyProblem, StepLimits, Tolerances
from .spec import FileStart, RunSpec
from .state import State

#: Columns of the recorded history, in order.
HISTORY_COLUMNS = ("stage", "iteration", "evaluations", "wall_time_s", "enthalpy", "energy", "density",
                   "p_int", "pressure_ratio", "max_shear_ratio", "force", "torque", "stress",
                   "n_contacts")


@dataclass
class RunResult:
    """What a run returns.

    Attributes
    ----------
    state : State
        Final configuration (lattice coordinates wrapped into [0, 1)).
    history : dict[str, ndarray]
        Convergence history, one array per column of :data:`HISTORY_COLUMNS`.
    summary : dict
        Final figures (the keys of ``granular run --json``).
    stages : list[dict]
        Per-stage summaries (one for a hydrostatic run).
    spec : RunSpec
    """

    state: State
    history: dict
    summary: dict
    stages: list
    spec: RunSpec
    analysis: dict = field(default_factory=dict)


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
        self.shapes = [registry.create("shapes", g.shape) for g in spec.grains]
        self.potential = registry.create("potentials", spec.potential)
        self.cell = registry.create("cells", spec.cell)
        self.optimizer = registry.create("optimizers", spec.optimizer)
        self.broad_phase = registry.create("broadphases", spec.broad_phase)
        self.protocol = registry.create("protocols", spec.protocol)
        self.analyses = [registry.create("analyses", a) for a in spec.analyses]
        self.species = np.repeat(np.arange(len(spec.grains)), [g.count for g in spec.grains])

    # -- provenance ---------------------------------------------------------
    def provenance(self) -> dict:
        import platform

        import numba
        import scipy

        from . import __version__

        used = {"shapes": [g.shape["kind"] for g in self.spec.grains],
                "potentials": [self.spec.potential["kind"]], "cells": [self.spec.cell["kind"]],
                "optimizers": [self.spec.optimizer["kind"]], "protocols": [self.spec.protocol["kind"]],
                "broadphases": [self.spec.broad_phase["kind"]],
                "analyses": [a["kind"] for a in self.spec.analyses]}
        plugins = {}
        for role, names in used.items():
            for name in names:
                i = registry.info(role, name)
                plugins[f"{role}/{name}"] = {"value": i.value, "distribution": i.distribution,
                                             "version": i.version}
        return {"granular": __version__, "python": platform.python_version(), "numpy": np.__version__,
                "scipy": scipy.__version__, "numba": numba.__version__, "plugins": plugins}

    # -- states --------------------------------------------------------------
    def initial_state(self) -> State:
        """The seeded start the spec asks for."""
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

                state = read_state(init.path)
            if state.n_grains != len(self.species):
                raise ValueError(f"initial.path: {init.path} holds {state.n_grains} grains, the spec "
                                 f"asks for {len(self.species)}")
            state.shapes = list(self.shapes)
            state.species = self.species.copy()
            return state
        rng = np.random.default_rng(self.spec.seed)
        n = len(self.species)
        vol = float(sum(self.shapes[k].volume for k in self.species))
        L = (vol / init.density) ** (1.0 / 3.0)
        frac = rng.random((n, 3))
        oriented = np.array([s.has_orientation for s in self.shapes])[self.species]
        q = None
        if oriented.any():
            from .kernels.rotation import random_quaternions

            q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
            q[oriented] = random_quaternions(rng, int(oriented.sum()))
        return State(np.eye(3) * L, frac, q, self.species.copy(), list(self.shapes))

    def problem(self, state: State, pressure: float, deviatoric, cell: dict | None = None) -> EnthalpyProblem:
        """The enthalpy problem of one stage (``cell``: a cell entry overriding the spec's)."""
        lim, conv = self.spec.limits, self.spec.convergence
        strategy = self.cell if cell is None else registry.create("cells", cell)
        return EnthalpyProblem(state, self.potential, self.broad_phase, strategy, pressure, deviatoric,
                               limits=StepLimits(lim.displacement, lim.rotation, lim.strain),
                               tolerances=Tolerances(conv.force, conv.stress))

    # -- running -------------------------------------------------------------
    def run(self, out: str | Path | None = None, progress: bool | Callable = False,
            resume: bool = False) -> RunResult:
        """Carry out the protocol; write ``out`` (HDF5) with checkpoints if given."""
        from .runner import execute

        return execute(self, out=out, progress=progress, resume=resume)

    def stage_summary(self, problem: EnthalpyProblem, x: np.ndarray, result) -> dict:
        res = problem.residuals(x)
        state = problem.state(x)
        depth = 0.0  # no contacts: no overlap
        z_mean = 0.0
        n_rattlers = 0
        try:
            c = self.potential.contacts(state.positions, state.orientations, state.cell,
                                        *_pairs(problem, state))
            if len(c.i):
                depth = float(np.mean(c.overlap if c.depth is None else c.depth))
            z = np.bincount(np.concatenate([c.i, c.j]), minlength=state.n_grains)
            zmin = 7 if state.oriented.any() else 4
            n_rattlers, z_mean = _rattlers(z, c, state.n_grains, zmin)
        except NotImplementedError:
            pass
        return {
            "converged": bool(result.converged), "message": result.message,
            "iterations": int(result.iterations), "evaluations": int(result.evaluations),
            "density": res["density"], "pressure_ext": problem.pressure,
            "pressure_ratio": res["pressure_ratio"], "max_shear_ratio": res["max_shear_ratio"],
            "force_residual": res["force"], "torque_residual": res["torque"],
            "stress_residual": res["stress"], "enthalpy": res["enthalpy"], "energy": res["energy"],
            "n_contacts": res["n_contacts"], "mean_contact_depth": depth,
            "contact_number": z_mean, "n_rattlers": int(n_rattlers),
            "cell": state.transformed(problem.frame_rotation, problem.basis).cell.tolist(),  # caller's frame
            "stress_int": problem.internal_stress(x).tolist(),  # same frame
            "cell_width_ratio": _cell_width_ratio(state.cell, problem.radii),
        }


def _cell_width_ratio(h, radii) -> float:
    """The cell's thinnest width (the least distance between opposite faces) over the largest
    grain's interaction diameter; below 1 a grain can touch its own image."""
    from .broadphase.base import perpendicular_widths

    return float(perpendicular_widths(h).min() / (2.0 * float(np.max(radii))))


def _pairs(problem, state):
    """All pairs within interaction range (no skin) of ``state``, from the problem's broad phase."""
    pl = problem.verlet.broad_phase.pairs(state.fractional, state.cell, problem.radii, 0.0)
    return pl.i, pl.j, pl.shift


def _rattlers(z, contacts, n, zmin=4):
    """Remove rattlers iteratively (fewer than ``zmin`` contacts: d+1 = 4 for spheres,
    7 for grains with orientations); mean Z of the rest."""
    alive = np.ones(n, dtype=bool)
    i, j = contacts.i, contacts.j
    while True:
        keep = alive[i] & alive[j]
        zc = np.bincount(np.concatenate([i[keep], j[keep]]), minlength=n)
        new = alive & (zc >= zmin)
        if np.array_equal(new, alive):
            break
        alive = new
    nr = int(n - alive.sum())
    zmean = float(zc[alive].mean()) if alive.any() else 0.0
    return nr, zmean
