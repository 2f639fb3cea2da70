"""Brute-force broad phase: the plain NumPy oracle.

Every pair ``i <= j`` is tested against every lattice image that the
perpendicular widths of the cell allow within the cutoff, so the result is
exact in any triclinic cell, however skewed (no minimum-image convention).
O(N² · images); meant for tests and small systems.
"""
from __future__ import annotations

import itertools

import numpy as np

from .base import BroadPhase, PairList, perpendicular_widths


def prepare(fractional, cell, radii, margin):
    """Validate ``pairs`` arguments and wrap the positions.

    Parameters
    ----------
    fractional : array_like, shape (N, 3)
        Lattice coordinates, any real values.
    cell : array_like, shape (3, 3)
        Cell matrix ``h`` (columns are lattice vectors), non-singular.
    radii : array_like, shape (N,)
        Interaction radii (length units), non-negative.
    margin : float
        Extra distance (length units), non-negative.

    Returns
    -------
    wrapped : ndarray, shape (N, 3)
        ``fractional - offset``, in ``[0, 1]`` (1 only through rounding).
    offset : ndarray of int64, shape (N, 3)
        ``floor(fractional)``.
    cell, radii : contiguous float64 copies.
    margin : float
    """
    s = np.ascontiguousarray(fractional, dtype=np.float64)
    h = np.ascontiguousarray(cell, dtype=np.float64)
    r = np.ascontiguousarray(radii, dtype=np.float64)
    margin = float(margin)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"fractional must have shape (N, 3), got {s.shape}")
    if h.shape != (3, 3):
        raise ValueError(f"cell must have shape (3, 3), got {h.shape}")
    if r.shape != (s.shape[0],):
        raise ValueError(f"radii must have shape ({s.shape[0]},), got {r.shape}")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(h)) and np.all(np.isfinite(r))
            and np.isfinite(margin)):
        raise ValueError("positions, cell, radii and margin must be finite")
    if np.any(r < 0) or margin < 0:
        raise ValueError("radii and margin must be non-negative")
    if abs(np.linalg.det(h)) <= 1e-300:
        raise ValueError("cell matrix is singular")
    offset = np.floor(s)
    wrapped = s - offset
    return wrapped, offset.astype(np.int64), h, r, margin


def image_range(cell: np.ndarray, cutoff: float) -> np.ndarray:
    """Largest ``|n_a|`` an image within ``cutoff`` can need, for wrapped positions.

    With ``|Δs_a| <= |h Δs| / w_a`` and wrapped coordinates differing by less
    than one, ``|n_a| <= ceil(cutoff / w_a)``.
    """
    w = perpendicular_widths(cell)
    return np.ceil(cutoff / w).astype(np.int64)


def empty_pairs() -> PairList:
    return PairList(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))


def sort_pairs(i, j, n) -> PairList:
    """PairList sorted by ``(i, j, n1, n2, n3)``."""
    if len(i) == 0:
        return empty_pairs()
    order = np.lexsort((n[:, 2], n[:, 1], n[:, 0], j, i))
    return PairList(np.ascontiguousarray(i[order], dtype=np.int64),
                    np.ascontiguousarray(j[order], dtype=np.int64),
                    np.ascontiguousarray(n[order], dtype=np.float64))


class BruteForce(BroadPhase):
    """All pairs against all needed images, in NumPy (the reference)."""

    kind = "brute-force"

    #: Pair–image distances evaluated at once (bounds the temporary memory).
    block = 2_000_000

    def pairs(self, fractional, cell, radii, margin) -> PairList:
        sw, k, h, r, margin = prepare(fractional, cell, radii, margin)
        n_grains = len(sw)
        if n_grains == 0:
            return empty_pairs()
        cutoff = 2.0 * float(r.max()) + margin
        if cutoff <= 0.0:
            return empty_pairs()
        m = image_range(h, cutoff)
        images = np.array(list(itertools.product(*(range(-ma, ma + 1) for ma in m))),
                          dtype=np.float64)                          # (K, 3)
        from ..kernels.fixed import mm
        x = mm(sw, h.T)                                               # (N, 3) = sw hᵀ
        shifts = mm(images, h.T)                                      # (K, 3)
        idx = np.arange(n_grains)
        out_i, out_j, out_n = [], [], []
        rows = max(1, self.block // (n_grains * len(images)))
        for a0 in range(0, n_grains, rows):
            a = idx[a0:a0 + rows]
            # d[a, b, K] = x_b + h n - x_a
            d = x[None, :, None, :] - x[a, None, None, :] + shifts[None, None, :, :]
            d2 = np.einsum("abkc,abkc->abk", d, d)
            lim = r[a, None] + r[None, :] + margin
            hit = d2 < (lim * lim)[:, :, None]
            ia, jb, kk = np.nonzero(hit)
            ia = a[ia]
            keep = ia < jb
            same = ia == jb
            if np.any(same):
                nz = images[kk[same]]
                first = nz[np.arange(len(nz)), np.argmax(nz != 0, axis=1)]
                keep[same] = first > 0          # n ≠ 0 and canonical sign
            ia, jb, kk = ia[keep], jb[keep], kk[keep]
            out_i.append(ia)
            out_j.append(jb)
            out_n.append(images[kk].astype(np.int64) - k[jb] + k[ia])
        i = np.concatenate(out_i)
        j = np.concatenate(out_j)
        n = np.concatenate(out_n)
        return sort_pairs(i, j, n)
