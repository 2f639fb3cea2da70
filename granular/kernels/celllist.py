"""Cell-list kernels (numba) behind :class:`granular.broadphase.celllist.CellList`."""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def _counting_order(key, m, nkeys, within):
    """Stable order of ``within`` (a permutation of ``range(m)``) by ``key``."""
    start = np.zeros(nkeys + 1, np.int64)
    for e in range(m):
        start[key[e] + 1] += 1
    for c in range(nkeys):
        start[c + 1] += start[c]
    out = np.empty(m, np.int64)
    for e in range(m):
        f = within[e]
        c = key[f]
        out[start[c]] = f
        start[c] += 1
    return out


@jit
def _cell_pairs(sw, k, h, radii, margin, ncell, mimg, i_out, j_out, n_out):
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
    i_out, j_out : (cap,) int64 and n_out : (cap, 3) int64, scratch space for
        the unsorted pairs (reused between calls: fresh large arrays cost page
        faults comparable to the search itself).

    Returns
    -------
    i, j : (M,) int64 and n : (M, 3) float64, sorted by (i, j, n); ``M`` the
    number of pairs.  If ``M > cap`` the arrays are empty and the caller
    retries with ``cap >= M`` (no array is reallocated inside the loops: numba
    would then refcount the arrays in the innermost loop, ~20× slower).
    """
    cap = i_out.shape[0]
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

    m = 0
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
                    sh0 = ex // nx
                    sh1 = ey // ny
                    sh2 = ez // nz
                    ex -= sh0 * nx
                    ey -= sh1 * ny
                    ez -= sh2 * nz
                    c2 = (ex * ny + ey) * nz + ez
                    b0 = start[c2]
                    b1 = start[c2 + 1]
                    if b0 == b1:
                        continue
                    t0 = h[0, 0] * sh0 + h[0, 1] * sh1 + h[0, 2] * sh2
                    t1 = h[1, 0] * sh0 + h[1, 1] * sh1 + h[1, 2] * sh2
                    t2 = h[2, 0] * sh0 + h[2, 1] * sh1 + h[2, 2] * sh2
                    zero = sten[st, 0] == 0 and sten[st, 1] == 0 and sten[st, 2] == 0
                    for qa in range(a0, a1):
                        xa0 = xs[qa, 0] - t0
                        xa1 = xs[qa, 1] - t1
                        xa2 = xs[qa, 2] - t2
                        ra = rs[qa] + margin
                        qb_start = qa + 1 if zero else b0
                        for qb in range(qb_start, b1):
                            d0 = xs[qb, 0] - xa0
                            d1 = xs[qb, 1] - xa1
                            d2 = xs[qb, 2] - xa2
                            lim = ra + rs[qb]
                            if d0 * d0 + d1 * d1 + d2 * d2 < lim * lim:
                                if m >= cap:
                                    m += 1
                                    continue
                                p = order[qa]
                                q = order[qb]
                                # s = sw + k:  n = n' - k_q + k_p
                                n0 = sh0 - k[q, 0] + k[p, 0]
                                n1 = sh1 - k[q, 1] + k[p, 1]
                                n2 = sh2 - k[q, 2] + k[p, 2]
                                if p > q:
                                    p, q = q, p
                                    n0, n1, n2 = -n0, -n1, -n2
                                i_out[m] = p
                                j_out[m] = q
                                n_out[m, 0] = n0
                                n_out[m, 1] = n1
                                n_out[m, 2] = n2
                                m += 1

    if m > cap:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), m
    # --- deterministic order: LSD radix sort (stable counting sorts by j, then
    # by i), then the rare runs of one (i, j) with several images by n --------
    perm_j = _counting_order(j_out, m, N, np.arange(m))
    perm = _counting_order(i_out, m, N, perm_j)
    i_s = np.empty(m, np.int64)
    j_s = np.empty(m, np.int64)
    n_s = np.empty((m, 3))
    for e in range(m):
        f = perm[e]
        i_s[e] = i_out[f]
        j_s[e] = j_out[f]
        n_s[e, 0] = n_out[f, 0]
        n_s[e, 1] = n_out[f, 1]
        n_s[e, 2] = n_out[f, 2]
    e = 0
    while e < m:
        g = e + 1
        while g < m and i_s[g] == i_s[e] and j_s[g] == j_s[e]:
            g += 1
        for u in range(e + 1, g):          # insertion sort of the run by n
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
    return i_s, j_s, n_s, m


