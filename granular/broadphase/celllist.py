"""Cell-list broad phase in lattice coordinates (numba, O(N)).

The unit cube of lattice coordinates is cut into ``n_a = floor(w_a / cutoff)``
slabs per direction, ``w_a`` the perpendicular width of the cell and
``cutoff = 2 max(radii) + margin``.  A pair within the cutoff has
``|Δs_a| <= |h Δs| / w_a < 1 / n_a``, so it lies in the same or an adjacent
cell.  With ``n_a >= 3`` the 3 neighbour offsets of a direction reach 3
distinct cells, each with one image shift, and the search is exact in any
triclinic cell, however skewed.  A direction with ``n_a < 3`` is collapsed to
a single slab whose neighbours are the images ``-m_a .. m_a``,
``m_a = ceil(cutoff / w_a)`` (an all-images search along that direction);
when every direction collapses this is the pairs × images loop.  Only half of
the symmetric neighbour stencil is visited, so every physical pair is found
exactly once.

References
----------
M. P. Allen and D. J. Tildesley, *Computer Simulation of Liquids*, 2nd ed.
(Oxford, 2017), §5.3 (cell structures and linked lists).
"""
from __future__ import annotations

import threading

import numpy as np

from .base import BroadPhase, PairList, perpendicular_widths
from .brute import empty_pairs, prepare


def cell_grid(cell: np.ndarray, cutoff: float, n_grains: int, max_cells: int | None = None):
    """Cells per direction and image ranges for a cutoff.

    Returns ``(ncell, mimg)``: ``ncell[a] = floor(w_a / cutoff)`` where that is
    at least 3, otherwise 1 (collapsed; its neighbours are the images
    ``-mimg[a] .. mimg[a]`` with ``mimg[a] = ceil(cutoff / w_a)``).  The total
    number of cells is capped (coarser cells stay exact).
    """
    w = perpendicular_widths(cell)
    with np.errstate(over="ignore"):
        raw = np.floor(w / cutoff)
    raw = np.minimum(raw, 1 << 20).astype(np.int64)
    if max_cells is None:
        max_cells = max(64, 2 * n_grains)
    ncell = np.where(raw >= 3, raw, 1)
    while int(np.prod(ncell)) > max_cells:
        a = int(np.argmax(ncell))
        ncell[a] = max(ncell[a] // 2, 1)
        if ncell[a] < 3:
            ncell[a] = 1
    mimg = np.where(ncell >= 3, 1, np.ceil(cutoff / w)).astype(np.int64)
    return ncell.astype(np.int64), mimg


class CellList(BroadPhase):
    """Linked-cell search in lattice coordinates, exact in any triclinic cell."""

    kind = "cell-list"

    def pairs(self, fractional, cell, radii, margin) -> PairList:
        sw, k, h, r, margin = prepare(fractional, cell, radii, margin)
        if len(sw) == 0:
            return empty_pairs()
        cutoff = 2.0 * float(r.max()) + margin
        if cutoff <= 0.0:
            return empty_pairs()
        ncell, mimg = cell_grid(h, cutoff, len(sw))
        from ..kernels.celllist import _cell_pairs

        i, j, n, m = _cell_pairs(sw, k, h, r, margin, ncell, mimg, *self._buffers(8 * len(sw)))
        if len(i) != m:                              # scratch too small: grow, redo
            i, j, n, m = _cell_pairs(sw, k, h, r, margin, ncell, mimg,
                                     *self._buffers(m + m // 4))
        return PairList(i, j, n)

    def _buffers(self, cap: int):
        """Per-thread scratch arrays with room for at least ``cap`` pairs."""
        local = self.__dict__.setdefault("_local", threading.local())
        buf = getattr(local, "buf", None)
        if buf is None or len(buf[0]) < cap:
            cap = max(cap, 64)
            buf = (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty((cap, 3), np.int64))
            local.buf = buf
        return buf
