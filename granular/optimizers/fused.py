"""A compiled L-BFGS iteration for the commonest problem: harmonic spheres in a variable cell.

:class:`SphereStep` runs :meth:`LBFGS.step <granular.optimizers.lbfgs.LBFGS.step>` as one numba
call (:func:`granular.kernels.fused.sphere_lbfgs_step`) where the problem is an
:class:`~granular.enthalpy.EnthalpyProblem` of harmonic spheres (no orientations, at least two
grains) in a variable cell without deviatoric stress, the optimizer uses the diagonal
preconditioner refreshed every iteration, and the pair loop runs serially.  The compiled step
computes the same numbers as the Python one (the same kernels, the glue as the same IEEE
operations), so the run is the same bit for bit; it only removes the Python between the
kernels (~75 µs per iteration at 400 spheres, docs/performance.md).  Anything it does not
cover (a Verlet rebuild, a degenerate cell, a line search that does not end on its first
trials' usual terms, an empty memory) it hands back untouched, and the Python step runs.

Set ``GRANULAR_FUSED=0`` in the environment to turn it off (for comparisons).
"""
from __future__ import annotations

import os

import numpy as np

from ..potentials.base import Evaluation
from .base import Point, StepOutcome

_kernels = None


def _k():
    global _kernels
    if _kernels is None:
        from ..kernels import fused
        _kernels = fused
    return _kernels


def _ready(problem, point: Point, st) -> bool:
    """Whether the problem's cached evaluation and Verlet list are the ones a compiled step
    continues from (memory not empty, the latest evaluation at ``point.x``, a current list)."""
    last, verlet = problem._last, problem.verlet
    return not (st.mem.count == 0 or last is None or last["xref"] is not point.x or verlet.pairs is None
                or verlet._s0 is None or verlet._s0.shape[0] != problem.n)


def _commit(problem, point: Point, st, nev, repeats, D, xn, stored, gamma, H, grad, ev, Dm, g, h,
            hinv, ginv, V, fmax, tmax, stress) -> StepOutcome:
    """A compiled step's result, booked as the Python step books it: the evaluation counters,
    the problem's cached evaluation with its residuals, the optimizer's state and memory."""
    V = float(V)
    problem.evaluations += nev - repeats   # a repeated point is the problem's cached evaluation
    problem.remember(xn, float(H), grad, ev, Dm, g, h, hinv, ginv, V,
                     core=problem.residuals_from(ev, V, float(fmax), tmax, float(stress)))
    point.evaluations += nev
    st.D = D
    st.since_D = 1
    st.failures = 0
    st.alpha_scale = 1.0
    if stored:
        st.mem.advance()
        st.gamma = float(gamma)
    return StepOutcome.moved(xn, float(H), grad.copy())


class SphereStep:
    """The compiled step for one problem, or use :meth:`build` to learn that there is none."""

    def __init__(self, problem, params) -> None:
        self.problem = problem
        self.params = params
        p = problem
        self.diameters = np.ascontiguousarray(p.potential.diameters, dtype=np.float64)
        self.epsilon = float(p.potential.potential.params.epsilon)
        self.k0 = float(p._stiffness)
        # EnthalpyProblem.preconditioner: static = n k0 (2 r̄)² / 5 and the displacement cap's
        # numerator (limits.displacement · r_min), the same Python floats
        self.static = p.n * p._stiffness * (2.0 * p._mean_radius) ** 2 / 5.0
        self.disp_num = p.limits.displacement * p._min_radius
        self.strain_limit = float(p.limits.strain)

    @classmethod
    def build(cls, problem, params) -> "SphereStep | None":
        """The compiled step where it applies to ``problem`` and these L-BFGS ``params``, else ``None``."""
        if os.environ.get("GRANULAR_FUSED", "1") == "0":
            return None
        from ..cells.metric import VariableCell
        from ..enthalpy import EnthalpyProblem
        from ..kernels import pairs
        from ..potentials.harmonic import BoundHarmonicSpheres

        if not (type(problem) is EnthalpyProblem and type(problem.potential) is BoundHarmonicSpheres
                and type(problem.cell) is VariableCell and problem.n >= 2 and problem.n_rot == 0
                and not problem._deviatoric_load):
            return None
        if not (params.precondition == "diagonal" and params.precondition_every == 1):
            return None
        if pairs.PARALLEL_MIN_PAIRS is not None:
            return None
        return cls(problem, params)

    def step(self, point: Point, st) -> StepOutcome | None:
        """One iteration from ``point``, or ``None`` (nothing changed: run the Python step)."""
        from ..kernels import pairs

        p, prm, mem = self.problem, self.params, st.mem
        if pairs.PARALLEL_MIN_PAIRS is not None or not _ready(p, point, st):
            return None
        last, verlet = p._last, p.verlet
        ev = last["ev"]
        pl = verlet.pairs
        out = _k().sphere_lbfgs_step(
            point.x, point.value, point.gradient, p.n, p.cell._hr, self.diameters, self.epsilon,
            pl.i, pl.j, pl.shift, verlet._s0, verlet._h0inv, verlet.reach, verlet.margin, p.pressure,
            p.T, ev.grain_stiffness, ev.n_contacts, float(ev.bulk_stiffness or 0.0), last["g"],
            last["ginv"], last["h"], last["hinv"], self.k0, self.static, self.disp_num,
            self.strain_limit, mem.S, mem.Y, mem.rho, mem.head, mem.count, st.alpha_scale, prm.c1,
            prm.c2, prm.value_noise_ulps, prm.max_linesearch, prm.expand, prm.curvature_eps)
        status, nev, repeats, D, xn, stored, gamma, e, fmax, stress = out
        if status != 0:
            return None
        (_, H, grad, energy, nc, fsum, bulk, forces, virial, stiffness, Dm, g, h, hinv, ginv, V) = e
        ev = Evaluation(float(energy), forces, None, virial, int(nc), float(fsum), stiffness, float(bulk))
        return _commit(p, point, st, nev, repeats, D, xn, stored, gamma, H, grad, ev, Dm, g, h, hinv,
                       ginv, V, fmax, None, stress)


_poly_kernels = None


def _kp():
    global _poly_kernels
    if _poly_kernels is None:
        from ..kernels import fused_poly
        _poly_kernels = fused_poly
    return _poly_kernels


class PolyhedronStep:
    """The compiled step for polyhedra (:func:`granular.kernels.fused_poly.poly_lbfgs_step`):
    the overlap-volume potential in a variable cell without deviatoric stress, the diagonal
    preconditioner refreshed every iteration; the pair loop serial or shared among numba's
    threads as :class:`~granular.potentials.overlap_volume.BoundOverlapVolume` would run it.  Use
    :meth:`build` to learn whether it applies."""

    def __init__(self, problem, params) -> None:
        from .._numba import link_parallel_kernels
        from ..kernels.clip import PAIR_RESULT_SIZE

        # the compiled step calls the parallel pair loop: the pool must exist before numba
        # loads the step from its cache, whatever the thread count of this run
        link_parallel_kernels()
        self.problem = problem
        self.params = params
        p = problem
        pot = p.potential
        self.tables = tuple(pot.tables)
        self.volumes = np.ascontiguousarray(pot.volumes, dtype=np.float64)
        self.sp_radius = np.ascontiguousarray(pot.radii, dtype=np.float64)
        self.species = np.ascontiguousarray(pot.species, dtype=np.int64)
        self.modulus = float(pot.potential.params.modulus)
        self.oriented = np.ascontiguousarray(p.oriented_index, dtype=np.int64)
        self.radii = np.ascontiguousarray(p.radii, dtype=np.float64)
        self.k0 = float(p._stiffness)
        # the same Python floats as EnthalpyProblem.preconditioner and max_step
        self.static = p.n * p._stiffness * (2.0 * p._mean_radius) ** 2 / 5.0
        self.disp_num = p.limits.displacement * p._min_radius
        self.rotation_limit = float(p.limits.rotation)
        self.strain_limit = float(p.limits.strain)
        self._shift_of = None     # (pair list, its shifts as float64)
        # the serial loop's stand-ins for the parallel loop's work buffers (never read)
        self._no_buffers = (np.empty((0, PAIR_RESULT_SIZE)), np.empty(0, dtype=np.int8))

    @classmethod
    def build(cls, problem, params) -> "PolyhedronStep | None":
        """The compiled step where it applies to ``problem`` and these L-BFGS ``params``, else ``None``."""
        if os.environ.get("GRANULAR_FUSED", "1") == "0":
            return None
        from ..cells.metric import VariableCell
        from ..enthalpy import EnthalpyProblem
        from ..potentials.overlap_volume import BoundOverlapVolume

        if not (type(problem) is EnthalpyProblem and type(problem.potential) is BoundOverlapVolume
                and type(problem.cell) is VariableCell and problem.n >= 2 and problem.n_rot > 0
                and not problem._deviatoric_load and problem.q_full is not None):
            return None
        if not (params.precondition == "diagonal" and params.precondition_every == 1):
            return None
        return cls(problem, params)

    def _shift(self, pl):
        if self._shift_of is None or self._shift_of[0] is not pl:
            self._shift_of = (pl, np.ascontiguousarray(pl.shift, dtype=np.float64))
        return self._shift_of[1]

    def step(self, point: Point, st) -> StepOutcome | None:
        """One iteration from ``point``, or ``None`` (nothing changed: run the Python step)."""
        from .._numba import active_threads
        from ..kernels.clip import PARALLEL_MIN_PAIRS

        p, prm, mem = self.problem, self.params, st.mem
        if not _ready(p, point, st):
            return None
        last, verlet = p._last, p.verlet
        ev = last["ev"]
        pl = verlet.pairs
        # BoundOverlapVolume._run's choice of pair loop (the same bits either way)
        par = active_threads() > 1 and len(pl.i) >= PARALLEL_MIN_PAIRS
        res, status = p.potential._buffers(len(pl.i)) if par else self._no_buffers
        out = _kp().poly_lbfgs_step(
            point.x, point.value, point.gradient, p.n, self.oriented, p.q_full, p.q_ref, self.radii,
            p.cell._hr, *self.tables, self.volumes, self.sp_radius, self.species, self.modulus,
            np.ascontiguousarray(pl.i, dtype=np.int64), np.ascontiguousarray(pl.j, dtype=np.int64),
            self._shift(pl), verlet._s0, verlet._h0inv, verlet.reach, verlet.margin, p.pressure, p.T,
            ev.grain_stiffness, ev.n_contacts, float(ev.bulk_stiffness or 0.0),
            last["g"], last["ginv"], last["h"], last["hinv"], self.k0, self.static, self.disp_num,
            self.rotation_limit, self.strain_limit, mem.S, mem.Y, mem.rho, mem.head, mem.count,
            st.alpha_scale, prm.c1, prm.c2, prm.value_noise_ulps, prm.max_linesearch, prm.expand,
            prm.curvature_eps, par, res, status, False)
        status_, nev, repeats, D, xn, stored, gamma, e, fmax, tmax, stress = out
        if status_ != 0:
            return None
        (_, H, grad, energy, nc, fsum, bulk, forces, torques, virial, stiffness, Dm, g, h, hinv, ginv,
         V) = e
        ev = Evaluation(float(energy), forces, torques, virial, int(nc), float(fsum), stiffness, float(bulk))
        return _commit(p, point, st, nev, repeats, D, xn, stored, gamma, H, grad, ev, Dm, g, h, hinv,
                       ginv, V, fmax, float(tmax), stress)
