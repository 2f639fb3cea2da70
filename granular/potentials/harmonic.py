"""Harmonic soft spheres (O'Hern, Silbert, Liu & Nagel, PRE 68, 011306 (2003))."""
from __future__ import annotations

import threading

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import BoundPotential, Contacts, Evaluation, Potential, Spherical


class HarmonicParams(Parameters):
    epsilon: float = Field(1.0, gt=0, description="Energy scale ε (energy units). Pressure is in ε/length³.")


class _Kernels:
    """The numba modules of the evaluation, imported on first use (validation stays light)."""

    def __init__(self):
        from .. import _numba
        from ..kernels import pairs, spheres

        self.pairs, self.spheres, self.active_threads = pairs, spheres, _numba.active_threads


_KERNELS = None


def _kernels() -> _Kernels:
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = _Kernels()
    return _KERNELS


class BoundHarmonicSpheres(BoundPotential):
    """:class:`HarmonicSpheres` bound to a scene.

    Attributes
    ----------
    diameters : ndarray, shape (N,)
        Diameter of each grain (length, read-only).
    """

    def _tables(self, potential, shapes, species) -> dict:
        diam = np.array([s.diameter for s in shapes], dtype=float)
        # the parallel loop's per-pair buffer and the pair list's incidence, per calling thread
        return {"diameters": np.ascontiguousarray(diam[species]), "_work": threading.local()}

    def _parallel_buffers(self, pair_i, pair_j):
        """``(ptr, idx, sign, work)`` of :func:`~granular.kernels.spheres.harmonic_lattice_parallel`.

        The incidence is kept for the latest pair list (the same ``pair_i``/``pair_j``
        objects, which pair lists never modify in place) and rebuilt for a new one."""
        from ..kernels.pairs import RADIAL_RESULT_SIZE, incidence

        w = self._work
        if getattr(w, "pairs", None) is None or w.pairs[0] is not pair_i or w.pairs[1] is not pair_j:
            w.ptr, w.idx, w.sign = incidence(pair_i, pair_j, self.species.shape[0])
            w.pairs = (pair_i, pair_j)
        m = pair_i.shape[0]
        work = getattr(w, "res", None)
        if work is None or work.shape[0] < m:
            w.res = work = np.empty((max(m, 1024) * 5 // 4, RADIAL_RESULT_SIZE))
        return w.ptr, w.idx, w.sign, work

    def evaluate(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Evaluation:
        from ..kernels.spheres import harmonic_pairs

        n = positions.shape[0]
        forces = np.zeros((n, 3))
        virial = np.zeros((3, 3))
        stiffness = np.zeros(n)
        e, nc, fsum, bulk = harmonic_pairs(positions, self.diameters, cell, pair_i, pair_j, pair_shift,
                                           self.potential.params.epsilon, forces, virial, stiffness)
        return Evaluation(float(e), forces, None, virial, int(nc), float(fsum), stiffness, float(bulk))

    def evaluate_lattice(self, fractional, orientations, cell, pair_i, pair_j, pair_shift,
                         gradient) -> Evaluation:
        """One compiled call (:func:`~granular.kernels.spheres.harmonic_lattice`): the same
        numbers as the default; inside ``threads(n > 1)`` and from
        :data:`granular.kernels.pairs.PARALLEL_MIN_PAIRS` pairs (off by default) shared among
        threads (:func:`~granular.kernels.spheres.harmonic_lattice_parallel`, the same bits)."""
        k = _kernels()
        if fractional.shape[0] < 2:   # BLAS takes another path for one row; keep its numbers
            return super().evaluate_lattice(fractional, orientations, cell, pair_i, pair_j, pair_shift,
                                            gradient)
        eps = self.potential.params.epsilon
        least = k.pairs.PARALLEL_MIN_PAIRS
        if least is not None and len(pair_i) >= least and k.active_threads() > 1:
            out = k.spheres.harmonic_lattice_parallel(fractional, self.diameters, cell, pair_i, pair_j,
                                                      pair_shift, eps, gradient,
                                                      *self._parallel_buffers(pair_i, pair_j))
        else:
            out = k.spheres.harmonic_lattice(fractional, self.diameters, cell, pair_i, pair_j, pair_shift,
                                             eps, gradient)
        e, nc, fsum, bulk, forces, virial, stiffness = out
        return Evaluation(float(e), forces, None, virial, int(nc), float(fsum), stiffness, float(bulk))

    def contacts(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Contacts:
        from ..kernels.spheres import harmonic_contacts

        mask, f, b, d = harmonic_contacts(positions, self.diameters, cell, pair_i, pair_j,
                                          pair_shift, self.potential.params.epsilon)
        return Contacts(pair_i[mask], pair_j[mask], pair_shift[mask], f[mask], b[mask], d[mask])

    def stiffness_scale(self) -> float:
        """``ε / ⟨d⟩²`` (energy/length²), ``⟨d⟩`` the mean grain diameter."""
        d = float(np.mean(self.diameters))
        return self.potential.params.epsilon / d ** 2


class HarmonicSpheres(Potential):
    """``E_ij = (ε/2)(1 - r/σ_ij)²`` for ``r < σ_ij``, ``σ_ij = (d_i + d_j)/2``.

    Mono- and polydisperse spheres (any shape without orientation that is
    :class:`~granular.potentials.base.Spherical`, i.e. has a ``diameter``).
    Units: lengths in the unit of the diameters, energies in ε, pressure in ε/length³.
    The pair law is :func:`granular.kernels.spheres.harmonic_law`, lifted to a
    pair list by the shared radial pair loop (:mod:`granular.kernels.pairs`).

    References
    ----------
    C. S. O'Hern, L. E. Silbert, A. J. Liu, S. R. Nagel, Phys. Rev. E 68, 011306 (2003).
    """

    Params = HarmonicParams
    Bound = BoundHarmonicSpheres

    def supports(self, shape) -> bool:
        return not shape.has_orientation and isinstance(shape, Spherical)

    def interaction_radius(self, shape) -> float:
        return 0.5 * shape.diameter
