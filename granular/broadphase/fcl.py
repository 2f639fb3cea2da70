"""Broad phase through python-fcl's dynamic AABB tree, with ghost images.

FCL knows no periodic boundaries, so periodic images ("ghosts") of the grains
near the cell faces are added as extra objects.  Every grain is a bounding
sphere of radius ``ρ_i = r_i + margin/2``, so two spheres touch exactly when
``|d| < r_i + r_j + margin``.

Which ghosts are needed: a pair is found as (original ``i`` in the cell,
image ``j + n``).  Since ``|d| < ρ_i + ρ_j <= ρ_max + ρ_j``, the image's
sphere *grown by* ``ρ_max`` reaches into the cell.  (The image's own sphere
need not: a large grain ``i`` near a face touches small images that stay
outside.)  That is tested conservatively slab by slab in lattice coordinates,
``-D_j / w_a < s_a + n_a < 1 + D_j / w_a`` with ``D_j = ρ_j + ρ_max``, which
is exact for any triclinic cell.  Originals and ghosts live in two AABB trees
(originals against themselves, then against the ghosts), so ghost–ghost
overlaps are never reported; the two
copies of every pair across a face are merged, and the candidates (FCL's
AABB overlaps) are filtered by the exact distance criterion.

python-fcl (0.7) reports candidates only through a Python callback; the
callback records the two objects' translations, which are mapped back to the
objects afterwards in NumPy.  That callback is the bottleneck (≈ µs per AABB
overlap); this backend is a cross-check, not the production search.
"""
from __future__ import annotations

import itertools

import numpy as np

from .base import BroadPhase, PairList, perpendicular_widths
from .brute import empty_pairs, prepare, sort_pairs


def ghost_images(sw: np.ndarray, cell: np.ndarray, reach: np.ndarray):
    """Grains and images whose centre lies within ``reach`` of the cell (slab test).

    Parameters
    ----------
    sw : ndarray, shape (N, 3)
        Wrapped lattice coordinates in ``[0, 1]``.
    cell : ndarray, shape (3, 3)
    reach : ndarray, shape (N,)
        Distance (length units) within which an image must come to the cell.

    Returns
    -------
    grain : ndarray of int64, shape (K,)
    image : ndarray of int64, shape (K, 3)
        The originals (image 0) first, in grain order, then the ghosts.
    """
    w = perpendicular_widths(cell)
    m = np.ceil(reach.max() / w).astype(np.int64) + 1
    images = np.array([n for n in itertools.product(*(range(-ma, ma + 1) for ma in m))
                       if any(n)], dtype=np.int64).reshape(-1, 3)
    tol = reach[:, None] / w[None, :]                                    # (N, 3)
    u = sw[:, None, :] + images[None, :, :]                               # (N, K, 3)
    ok = np.all((u > -tol[:, None, :]) & (u < 1.0 + tol[:, None, :]), axis=2)
    g, kk = np.nonzero(ok)
    n_grains = len(sw)
    grain = np.concatenate([np.arange(n_grains), g])
    image = np.concatenate([np.zeros((n_grains, 3), np.int64), images[kk]])
    return grain, image


_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def _row_keys(x: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row's exact bit pattern, shape (M,)."""
    bits = np.ascontiguousarray(x, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    with np.errstate(over="ignore"):
        k = bits * _MIX
        k = k[:, 0] ^ (k[:, 1] >> np.uint64(1)) ^ (k[:, 2] << np.uint64(1)) ^ k[:, 1] ^ k[:, 2]
    return k


def _match_rows(rows: np.ndarray, queries: list[np.ndarray]):
    """Find bit-identical rows.

    Returns ``order`` (a permutation of the rows) and, for each query array,
    ranges ``[lo, hi)`` such that ``rows[order[lo:hi]]`` are exactly the rows
    equal to each query row (several only for coincident objects).  Rows are
    sorted by a 64-bit hash of their bits; if two different rows share a hash,
    an exact lexicographic sort is used instead (slower, never wrong).
    """
    keys = _row_keys(rows)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    rb = rows.view(np.uint64).reshape(-1, 3)[order]
    dup = ks[1:] == ks[:-1]
    if np.any(np.any(rb[1:][dup] != rb[:-1][dup], axis=1)):
        rec = np.dtype([("x", "u8"), ("y", "u8"), ("z", "u8")])
        keys = np.ascontiguousarray(rows.view(np.uint64).reshape(-1, 3)).view(rec).ravel()
        order = np.argsort(keys, kind="stable")
        ks = keys[order]
        to_key = lambda q: np.ascontiguousarray(q).view(np.uint64).reshape(-1, 3).view(rec).ravel()
    else:
        to_key = _row_keys
    out = []
    for q in queries:
        qk = to_key(q)
        lo = np.searchsorted(ks, qk, side="left")
        hi = np.searchsorted(ks, qk, side="right")
        ok = hi > lo
        if ok.all():
            ok = np.all(rows[order[lo]].view(np.uint64).reshape(-1, 3)
                        == np.ascontiguousarray(q).view(np.uint64).reshape(-1, 3), axis=1)
        if not ok.all():
            raise RuntimeError("FCL reported an object that is not registered")
        out.append((lo, hi))
    return order, out


class FCLBroadPhase(BroadPhase):
    """python-fcl ``DynamicAABBTreeCollisionManager`` over bounding spheres with ghosts."""

    kind = "fcl"

    def pairs(self, fractional, cell, radii, margin) -> PairList:
        import fcl  # lazy: python-fcl is only needed when this backend is used

        sw, k, h, r, margin = prepare(fractional, cell, radii, margin)
        n_grains = len(sw)
        if n_grains == 0:
            return empty_pairs()
        rho = r + 0.5 * margin
        if 2.0 * rho.max() <= 0.0:
            return empty_pairs()
        grain, image = ghost_images(sw, h, rho + rho.max())
        from ..kernels.fixed import mm
        pos = mm(sw[grain] + image, h.T)                                  # (K, 3)

        objs = [fcl.CollisionObject(fcl.Sphere(float(rho[g])), fcl.Transform(x))
                for g, x in zip(grain.tolist(), pos)]
        # Originals and ghosts in two trees: originals against themselves and
        # against the ghosts, so ghost–ghost overlaps never reach Python.
        originals = fcl.DynamicAABBTreeCollisionManager()
        originals.registerObjects(objs[:n_grains])
        originals.setup()
        ghosts = fcl.DynamicAABBTreeCollisionManager()
        if len(objs) > n_grains:
            ghosts.registerObjects(objs[n_grains:])
            ghosts.setup()

        # Read back the translations FCL holds (bit-identical to what it tests).
        held = np.array([o.getTranslation() for o in objs]).reshape(-1, 3)
        trans = []
        record = trans.append

        def callback(o1, o2, _data):
            record(o1.getTranslation())
            record(o2.getTranslation())
            return False

        data = fcl.CollisionData()
        originals.collide(data, callback)
        if len(objs) > n_grains:
            originals.collide(ghosts, data, callback)
        if not trans:
            return empty_pairs()
        cand = np.array(trans).reshape(-1, 2, 3)

        # translation → object (exact bit patterns; coincident objects give a
        # range of candidates, expanded below)
        order, ((lo_a, hi_a), (lo_b, hi_b)) = _match_rows(held, [cand[:, 0], cand[:, 1]])
        ca, cb = hi_a - lo_a, hi_b - lo_b
        if np.all(ca == 1) and np.all(cb == 1):
            oa, ob = order[lo_a], order[lo_b]
        else:
            tot = ca * cb
            rep = np.repeat(np.arange(len(tot)), tot)
            u = np.arange(len(rep)) - np.repeat(np.cumsum(tot) - tot, tot)
            oa = order[lo_a[rep] + u // cb[rep]]
            ob = order[lo_b[rep] + u % cb[rep]]
        keep = oa != ob
        oa, ob = oa[keep], ob[keep]
        # drop ghost–ghost candidates
        keep = ~(np.any(image[oa] != 0, axis=1) & np.any(image[ob] != 0, axis=1))
        oa, ob = oa[keep], ob[keep]

        ga, gb = grain[oa], grain[ob]
        nprime = image[ob] - image[oa]                  # separation h (sw_b - sw_a + n')
        d = mm(sw[gb] - sw[ga] + nprime, h.T)
        lim = r[ga] + r[gb] + margin
        hit = np.einsum("ij,ij->i", d, d) < lim * lim
        ga, gb, nprime = ga[hit], gb[hit], nprime[hit]
        n = nprime - k[gb] + k[ga]                      # refer to the unwrapped input
        # canonical orientation: i < j, or i == j with first nonzero n positive
        first = n[np.arange(len(n)), np.argmax(n != 0, axis=1)] if len(n) else np.zeros(0)
        flip = (ga > gb) | ((ga == gb) & (first < 0))
        i = np.where(flip, gb, ga)
        j = np.where(flip, ga, gb)
        n = np.where(flip[:, None], -n, n)
        rows = np.unique(np.column_stack([i, j, n]), axis=0)    # merge duplicates
        return sort_pairs(rows[:, 0], rows[:, 1], rows[:, 2:5])
