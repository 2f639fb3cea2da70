"""Harmonic soft spheres: the pair law, lifted by the shared radial pair loop."""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .lattice import lattice_gradient, to_cartesian
from .pairs import radial_contacts, radial_pairs, radial_pairs_parallel


@jit(inline=True)
def harmonic_law(r, sigma, epsilon):
    """``E = (ε/2)(1 − r/σ)²`` for ``r < σ``.

    Returns ``(E, −dE/dr, d²E/dr²) = (E, ε(1 − r/σ)/σ, ε/σ²)`` (energy, energy/length,
    energy/length²).

    References
    ----------
    C. S. O'Hern, L. E. Silbert, A. J. Liu, S. R. Nagel, Phys. Rev. E 68, 011306 (2003).
    """
    ov = 1.0 - r / sigma
    return 0.5 * epsilon * ov * ov, epsilon * ov / sigma, epsilon / (sigma * sigma)


@jit
def harmonic_pairs(positions, diameters, cell, pair_i, pair_j, pair_shift, epsilon, forces, virial,
                   stiffness):
    """Energy of ``E = (ε/2)(1 - r/σ_ij)²`` (``r < σ_ij``) over candidate pairs.

    Accumulates into ``forces`` (N, 3) (``-∂U/∂r``) and ``virial`` (3, 3)
    (``Σ F_k ⊗ l_k``, force on ``j``) and ``stiffness`` (N,) (``Σ ε/σ_ij²``
    over each grain's contacts).  Returns ``(energy, n_contacts, Σ|F_k|,
    Σ_k (ε/σ²) r²)``.  ``σ_ij = (d_i + d_j)/2``.  (:func:`granular.kernels.pairs.radial_pairs`
    of :func:`harmonic_law`.)
    """
    return radial_pairs(harmonic_law, epsilon, positions, diameters, cell, pair_i, pair_j, pair_shift,
                        forces, virial, stiffness)


@jit
def harmonic_lattice(fractional, diameters, cell, pair_i, pair_j, pair_shift, epsilon, gradient):
    """One whole evaluation in one call: ``r = h s``, :func:`harmonic_pairs`, ``∂U/∂s = −hᵀ F``.

    ``gradient`` (N, 3) receives ``−hᵀ F_k`` per grain.  Returns ``(energy, n_contacts,
    Σ|F_k|, bulk, forces (N, 3), virial (3, 3), stiffness (N,))``, the same bits as
    ``harmonic_pairs(fractional @ cell.T, …)`` followed by ``-(forces @ cell)`` where the
    BLAS products use FMA (:mod:`granular.kernels.lattice`).
    """
    n = fractional.shape[0]
    positions = np.empty((n, 3))
    to_cartesian(fractional, cell, positions)
    forces = np.zeros((n, 3))
    virial = np.zeros((3, 3))
    stiffness = np.zeros(n)
    e, nc, fsum, bulk = radial_pairs(harmonic_law, epsilon, positions, diameters, cell, pair_i, pair_j,
                                     pair_shift, forces, virial, stiffness)
    lattice_gradient(forces, cell, gradient)
    return e, nc, fsum, bulk, forces, virial, stiffness


@jit(parallel=True)
def harmonic_lattice_parallel(fractional, diameters, cell, pair_i, pair_j, pair_shift, epsilon, gradient,
                              ptr, idx, sign, work):
    """:func:`harmonic_lattice` shared among numba's threads, the same bits for any thread count
    (:func:`granular.kernels.pairs.radial_pairs_parallel`; ``ptr, idx, sign`` from
    :func:`granular.kernels.pairs.incidence` of the pair list, ``work`` at least (M, 11))."""
    n = fractional.shape[0]
    positions = np.empty((n, 3))
    to_cartesian(fractional, cell, positions)
    forces = np.empty((n, 3))
    virial = np.empty((3, 3))
    stiffness = np.empty(n)
    e, nc, fsum, bulk = radial_pairs_parallel(harmonic_law, epsilon, positions, diameters, cell, pair_i,
                                              pair_j, pair_shift, forces, virial, stiffness, ptr, idx, sign,
                                              work)
    lattice_gradient(forces, cell, gradient)
    return e, nc, fsum, bulk, forces, virial, stiffness


@jit
def harmonic_contacts(positions, diameters, cell, pair_i, pair_j, pair_shift, epsilon):
    """Per-contact data: mask of contacts, force on j (M, 3), branch (M, 3), depth (M,)."""
    return radial_contacts(harmonic_law, epsilon, positions, diameters, cell, pair_i, pair_j, pair_shift)
