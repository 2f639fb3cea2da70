"""Harmonic soft spheres: the pair law, lifted by the shared radial pair loop."""
from __future__ import annotations

from .._numba import jit
from .pairs import radial_contacts, radial_pairs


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
def harmonic_contacts(positions, diameters, cell, pair_i, pair_j, pair_shift, epsilon):
    """Per-contact data: mask of contacts, force on j (M, 3), branch (M, 3), depth (M,)."""
    return radial_contacts(harmonic_law, epsilon, positions, diameters, cell, pair_i, pair_j, pair_shift)
