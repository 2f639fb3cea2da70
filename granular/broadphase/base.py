"""Broad phase: candidate pairs in a triclinic periodic cell, and the Verlet list.

A :class:`BroadPhase` finds every pair of grains (with its lattice image) whose
bounding spheres, grown by a skin, overlap.  :class:`VerletList` decides when
the list must be rebuilt: only when grains or the cell moved enough that a pair
outside the list could now interact.  Bounding spheres are orientation-free, so
rotations never invalidate the list.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from .._plugin import Parameters, Plugin


def _inv3(h):
    """``h⁻¹`` with one rounding order on every CPU (:mod:`granular.kernels.fixed`)."""
    from ..kernels.fixed import inv3
    return inv3(np.asarray(h, dtype=float))


@dataclass
class PairList:
    """Candidate pairs.

    Attributes
    ----------
    i, j : ndarray of int64, shape (M,)
        Grain indices, ``i <= j``; ``i == j`` only for a grain and one of its own
        periodic images (each such image pair listed once).
    shift : ndarray of float64, shape (M, 3)
        Integer lattice image vector ``n``; the separation is ``h (s_j - s_i + n)``.
    """

    i: np.ndarray
    j: np.ndarray
    shift: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    def canonical(self) -> set:
        """Pairs as a set of ``(i, j, n1, n2, n3)`` with a canonical image sign,
        for comparing backends."""
        out = set()
        for a, b, n in zip(self.i.tolist(), self.j.tolist(), self.shift.astype(int).tolist()):
            if a > b or (a == b and tuple(n) < (0, 0, 0)):
                a, b, n = b, a, [-v for v in n]
            out.add((a, b, *n))
        return out


class BroadPhaseParams(Parameters):
    skin: float = Field(0.3, ge=0, description="Verlet skin, as a fraction of the largest "
                        "interaction diameter (dimensionless).")


class BroadPhase(Plugin, ABC):
    """Finds candidate pairs for given fractional positions, cell and radii."""

    Params = BroadPhaseParams

    @abstractmethod
    def pairs(self, fractional: np.ndarray, cell: np.ndarray, radii: np.ndarray,
              margin: float) -> PairList:
        """Every pair with ``|h (s_j - s_i + n)| < radii_i + radii_j + margin``.

        Parameters
        ----------
        fractional : ndarray, shape (N, 3)
            Lattice coordinates (any real values; the search wraps them).
        cell : ndarray, shape (3, 3)
            Cell matrix ``h``, columns are lattice vectors.
        radii : ndarray, shape (N,)
            Interaction radii (length units).
        margin : float
            Extra distance (the skin), length units.

        Returns
        -------
        PairList
            Pairs whose image vectors refer to the *unwrapped* input coordinates, so
            ``h (s_j - s_i + n)`` is the separation for the ``fractional`` array as given.
        """


def perpendicular_widths(cell: np.ndarray) -> np.ndarray:
    """Distances between opposite faces of the cell, shape (3,): ``1/|b_a|``
    with ``b_a`` the reciprocal vectors (rows of ``h⁻¹``)."""
    from ..kernels.fixed import inv3
    inv = inv3(np.asarray(cell, dtype=float))
    return 1.0 / np.linalg.norm(inv, axis=1)


_verlet_still_valid = None  # the numba kernel, imported on first use (validation stays light)


class VerletList:
    """A pair list with a skin, rebuilt only when needed.

    The list built at cell ``h0`` and positions ``s0`` with list radius
    ``r_a + r_b + margin`` stays complete at ``h, s`` as long as
    ``σ_min(h h0⁻¹) (r_a + r_b + margin) - 2 max_k |h (s_k - s0_k)| ≥ r_a + r_b``
    for the largest ``r_a + r_b``: distances of pairs outside the list shrink at
    most by the cell's smallest stretch and by both grains' own displacements.
    """

    def __init__(self, broad_phase: BroadPhase, radii: np.ndarray):
        self.broad_phase = broad_phase
        self.radii = np.ascontiguousarray(radii, dtype=float)
        self.reach = 2.0 * float(self.radii.max())
        self.margin = broad_phase.params.skin * self.reach
        self.builds = 0
        self._s0 = None
        self._h0inv = None
        self.pairs: PairList | None = None

    def update(self, fractional: np.ndarray, cell: np.ndarray) -> PairList:
        """The current pair list, rebuilt if the skin no longer covers the motion."""
        if self._s0 is None or not self._still_valid(fractional, cell):
            self.pairs = self.broad_phase.pairs(fractional, cell, self.radii, self.margin)
            self._s0 = fractional.copy()
            self._h0 = cell.copy()
            self._h0inv = _inv3(cell)
            self.builds += 1
        return self.pairs

    def _still_valid(self, fractional: np.ndarray, cell: np.ndarray) -> bool:
        if fractional.shape != self._s0.shape:
            return False
        global _verlet_still_valid
        if _verlet_still_valid is None:
            from ..kernels.cell3 import verlet_still_valid as _v
            _verlet_still_valid = _v
        return bool(_verlet_still_valid(np.ascontiguousarray(fractional), self._s0,
                                       np.ascontiguousarray(cell), self._h0inv, self.reach, self.margin))

    def invalidate(self) -> None:
        self._s0 = None

    def snapshot(self) -> dict:
        """What rebuilds the same list (for checkpoints)."""
        if self._s0 is None:
            return {"builds": self.builds}
        return {"s0": self._s0.copy(), "h0": self._h0.copy(), "builds": self.builds}

    def restore(self, snap: dict) -> None:
        self.builds = int(snap.get("builds", 0))
        if "s0" not in snap:
            self._s0 = None
            return
        self._s0 = np.ascontiguousarray(snap["s0"], dtype=float)
        self._h0 = np.ascontiguousarray(snap["h0"], dtype=float)
        self._h0inv = _inv3(self._h0)
        self.pairs = self.broad_phase.pairs(self._s0, self._h0, self.radii, self.margin)
