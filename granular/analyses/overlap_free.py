"""Overlap-free density: the density of a soft packing once every overlap is removed by
the smallest affine expansion.

A soft packing at pressure ``p`` overlaps; its density lies above that of the hard grains
it stands for.  Expanding the cell and the centroids affinely, ``h → λ h`` with the
lattice coordinates ``s`` and the orientations fixed, separates every pair: for two convex
grains with fixed orientations the separations ``d`` at which they overlap form the
convex set ``A ⊕ (−B)`` (the Minkowski difference), which contains ``d = 0``; so
``λ d`` overlaps for ``λ ≤ λ*`` and not beyond, and a pair that does not overlap at
``λ = 1`` never overlaps again.  The smallest ``λ`` that removes every overlap is found by
bisection with the potential's exact overlap test (the clipped intersection volume for
polyhedra, ``r < σ_ij`` for spheres) over all pairs the broad phase finds at each ``λ``.
The result, ``φ_free = φ / λ³``, is the density of a hard-grain packing (every grain
where it was, nothing overlapping): a lower bound on the density the hard grains can
reach from this structure, and an estimate of φ_J that needs no extrapolation.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Analysis, AnalysisInput

__all__ = ["OverlapFreeDensity", "overlap_free_expansion"]


def _overlapping(state, potential, scale: float) -> int:
    """Number of overlapping pairs of ``state`` with its cell scaled by ``scale``."""
    from ..contacts import state_contacts
    from ..state import State

    st = State(state.cell * scale, state.fractional, state.orientations, state.species, list(state.shapes))
    c = state_contacts(st, potential)
    return int(np.count_nonzero(np.asarray(c.overlap) > 0.0))


def overlap_free_expansion(state, potential, rtol: float = 1e-12, max_doublings: int = 60) -> dict:
    """The smallest affine expansion ``λ ≥ 1`` of ``state`` (cell and centroids, orientations
    fixed) after which no two grains overlap.

    Parameters
    ----------
    state : State
    potential : BoundPotential or Potential
        Its per-contact ``overlap`` is the overlap test (> 0: overlapping).
    rtol : float
        Relative width of the final bracket ``[λ_lo, λ_hi]``; ``λ_hi`` is returned (no
        overlap there).

    Returns
    -------
    dict
        ``scale`` (λ, overlap-free), ``scale_lower`` (the last λ with an overlap; equal to
        1 with no overlap at all), ``overlapping_pairs`` at λ = 1, ``bisections``.
    """
    n0 = _overlapping(state, potential, 1.0)
    if n0 == 0:
        return {"scale": 1.0, "scale_lower": 1.0, "overlapping_pairs": 0, "bisections": 0}
    lo, hi = 1.0, 2.0
    for _ in range(max_doublings):
        if _overlapping(state, potential, hi) == 0:
            break
        lo, hi = hi, 2.0 * hi
    else:
        raise ValueError(f"overlaps persist after expanding the cell {hi:g}×: not a packing of "
                         "convex grains with their centroids inside")
    k = 0
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        if _overlapping(state, potential, mid):
            lo = mid
        else:
            hi = mid
        k += 1
    return {"scale": hi, "scale_lower": lo, "overlapping_pairs": n0, "bisections": k}


class OverlapFreeParams(Parameters):
    rtol: float = Field(1e-12, gt=0, lt=1e-2, description="Relative width of the final bisection "
                        "bracket on the expansion factor.")


class OverlapFreeDensity(Analysis):
    """``φ_free = φ/λ³``, ``λ`` the smallest affine expansion (cell and centroids, orientations
    fixed) that removes every overlap (:func:`overlap_free_expansion`): the density of the
    same structure made of hard grains, a lower bound on the hard-grain density that needs no
    extrapolation.  Returns ``density_overlap_free``, ``density``, ``expansion`` (λ),
    ``linear_strain`` (λ − 1), ``overlapping_pairs`` and ``bisections``."""

    Params = OverlapFreeParams

    def compute(self, data: AnalysisInput) -> dict:
        st = data.state
        r = overlap_free_expansion(st, data.potential, self.params.rtol)
        lam = r["scale"]
        return {"density_overlap_free": float(st.density / lam ** 3), "density": float(st.density),
                "expansion": float(lam), "linear_strain": float(lam - 1.0),
                "overlapping_pairs": int(r["overlapping_pairs"]), "bisections": int(r["bisections"])}
