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

import numpy as np

from .._numba import jit
from .base import BroadPhase, PairList, perpendicular_widths
from .brute import empty_pairs, prepare


@jit
def _grow(i_out, j_out, n_out):
    cap = 2 * i_out.shape[0]
    i_new = np.empty(cap, np.int64)
    j_new = np.empty(cap, np.int64)
    n_new = np.empty((cap, 3), np.int64)
    m = i_out.shape[0]
    i_new[:m] = i_out
    j_new[:m] = j_out
    n_new[:m] = n_out
    return i_new, j_new, n_new


@jit
def _cell_pairs(sw, k, h, radii, margin, ncell, mimg):
    """Pairs within ``radii_i + radii_j + margin``.

    Parameters
    ----------
    sw : (N, 3) float64, wrapped lattice coordinates in [0, 1].
    k : (N, 3) int64, offsets with ``s = sw + k``.
    h : (3, 3) float64, cell matrix.
    radii : (N,) float64.
    margin : float.
    ncell : (3,) int64, cells per direction (>= 3, or 1 for a collapsed one).
    mimg : (3,) int64, image range of collapsed directions (ignored otherwise).

    Returns
    -------
    i, j : (M,) int64 and n : (M, 3) int64, sorted by (i, j, n).
    """
    N = sw.shape[0]
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    ncells = nx * ny * nz

    # --- bin grains (counting sort) -------------------------------------
    cid = np.empty(N, np.int64)
    count = np.zeros(ncells + 1, np.int64)
    for p in range(N):
        cx = min(int(sw[p, 0] * nx), nx - 1)
        cy = min(int(sw[p, 1] * ny), ny - 1)
        cz = min(int(sw[p, 2] * nz), nz - 1)
        c = (cx * ny + cy) * nz + cz
        cid[p] = c
        count[c + 1] += 1
    start = np.empty(ncells + 1, np.int64)
    start[0] = 0
    for c in range(ncells):
        start[c + 1] = start[c] + count[c + 1]
    fill = start[:ncells].copy()
    order = np.empty(N, np.int64)
    for p in range(N):
        c = cid[p]
        order[fill[c]] = p
        fill[c] += 1
    # Cartesian positions and radii in cell order (contiguous per cell).
    xs = np.empty((N, 3))
    rs = np.empty(N)
    for q in range(N):
        p = order[q]
        for a in range(3):
            xs[q, a] = h[a, 0] * sw[p, 0] + h[a, 1] * sw[p, 1] + h[a, 2] * sw[p, 2]
        rs[q] = radii[p]

    # --- half stencil: d == 0 or first nonzero component positive --------
    lo = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = -1 if ncell[a] >= 3 else -mimg[a]
    nst = (2 * (-lo[0]) + 1) * (2 * (-lo[1]) + 1) * (2 * (-lo[2]) + 1)
    sten = np.empty((nst, 3), np.int64)
    ns = 0
    for dx in range(lo[0], -lo[0] + 1):
        for dy in range(lo[1], -lo[1] + 1):
            for dz in range(lo[2], -lo[2] + 1):
                if dx > 0 or (dx == 0 and (dy > 0 or (dy == 0 and dz >= 0))):
                    sten[ns, 0] = dx
                    sten[ns, 1] = dy
                    sten[ns, 2] = dz
                    ns += 1

    cap = max(16, 8 * N)
    i_out = np.empty(cap, np.int64)
    j_out = np.empty(cap, np.int64)
    n_out = np.empty((cap, 3), np.int64)
    m = 0
    t = np.empty(3)
    sh = np.empty(3, np.int64)
    for cx in range(nx):
        for cy in range(ny):
            for cz in range(nz):
                c = (cx * ny + cy) * nz + cz
                a0 = start[c]
                a1 = start[c + 1]
                if a0 == a1:
                    continue
                for st in range(ns):
                    ex = cx + sten[st, 0]
                    ey = cy + sten[st, 1]
                    ez = cz + sten[st, 2]
                    # floor division / modulo: neighbour cell and image shift
                    sh[0] = ex // nx
                    sh[1] = ey // ny
                    sh[2] = ez // nz
                    ex -= sh[0] * nx
                    ey -= sh[1] * ny
                    ez -= sh[2] * nz
                    c2 = (ex * ny + ey) * nz + ez
                    b0 = start[c2]
                    b1 = start[c2 + 1]
                    if b0 == b1:
                        continue
                    for a in range(3):
                        t[a] = h[a, 0] * sh[0] + h[a, 1] * sh[1] + h[a, 2] * sh[2]
                    zero = sten[st, 0] == 0 and sten[st, 1] == 0 and sten[st, 2] == 0
                    for qa in range(a0, a1):
                        xa0 = xs[qa, 0] - t[0]
                        xa1 = xs[qa, 1] - t[1]
                        xa2 = xs[qa, 2] - t[2]
                        ra = rs[qa] + margin
                        qb_start = qa + 1 if zero else b0
                        for qb in range(qb_start, b1):
                            d0 = xs[qb, 0] - xa0
                            d1 = xs[qb, 1] - xa1
                            d2 = xs[qb, 2] - xa2
                            lim = ra + rs[qb]
                            if d0 * d0 + d1 * d1 + d2 * d2 < lim * lim:
                                if m == i_out.shape[0]:
                                    i_out, j_out, n_out = _grow(i_out, j_out, n_out)
                                p = order[qa]
                                q = order[qb]
                                # s = sw + k:  n = n' - k_q + k_p
                                if p <= q:
                                    i_out[m] = p
                                    j_out[m] = q
                                    for a in range(3):
                                        n_out[m, a] = sh[a] - k[q, a] + k[p, a]
                                else:
                                    i_out[m] = q
                                    j_out[m] = p
                                    for a in range(3):
                                        n_out[m, a] = -(sh[a] - k[q, a] + k[p, a])
                                m += 1

    # --- deterministic order: by (i, j), then n within equal (i, j) ---------
    key = np.empty(m, np.int64)
    for e in range(m):
        key[e] = i_out[e] * N + j_out[e]
    perm = np.argsort(key, kind="mergesort")
    i_s = np.empty(m, np.int64)
    j_s = np.empty(m, np.int64)
    n_s = np.empty((m, 3), np.int64)
    for e in range(m):
        f = perm[e]
        i_s[e] = i_out[f]
        j_s[e] = j_out[f]
        n_s[e] = n_out[f]
    e = 0
    while e < m:                       # runs of one (i, j): several images (tiny cells)
        g = e + 1
        while g < m and key[perm[g]] == key[perm[e]]:
            g += 1
        for u in range(e + 1, g):      # insertion sort of the run by n
            v = u
            while v > e and (n_s[v, 0] < n_s[v - 1, 0] or (
                    n_s[v, 0] == n_s[v - 1, 0] and (n_s[v, 1] < n_s[v - 1, 1] or (
                        n_s[v, 1] == n_s[v - 1, 1] and n_s[v, 2] < n_s[v - 1, 2])))):
                for a in range(3):
                    tmp = n_s[v, a]
                    n_s[v, a] = n_s[v - 1, a]
                    n_s[v - 1, a] = tmp
                v -= 1
        e = g
    return i_s, j_s, n_s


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
        i, j, n = _cell_pairs(sw, k, h, r, margin, ncell, mimg)
        return PairList(i, j, n.astype(np.float64))
