"""Intersection volume of convex polyhedra and its exact gradient: one pair, or many.

>>> import granular
>>> from granular import shapes
>>> cube = shapes.create("cube")
>>> r = granular.overlap(cube, [0, 0, 0], [1, 0, 0, 0], cube, [0.9, 0, 0], [1, 0, 0, 0])
>>> round(r.volume, 12)
0.1
>>> r.gradient_translation_b.round(12)
array([-1.,  0.,  0.])
>>> m = granular.overlap_many(cube, [[0, 0, 0]] * 2, [[1, 0, 0, 0]] * 2,
...                           cube, [[0.9, 0, 0], [0, 0.5, 0]], [[1, 0, 0, 0]] * 2)
>>> m.volume.round(12)
array([0.1, 0.5])

:func:`overlap_many` runs all pairs through one numba loop over the clip kernel's pair
functions (those of :func:`granular.kernels.clip.pair_overlap`), so a pair costs about
what it costs inside a run, and its numbers are those of :func:`overlap` for the same
pose, bit for bit.

This module was ``granular/overlap.py``; it was renamed so that ``granular.overlap`` is
always the function (a submodule of the same name replaced it on the package after its
first import).

The gradients are those of the exact clipped-polyhedron volume (see
:mod:`granular.kernels.clip`): translations are of the centroids, rotations are
small lab-frame rotation vectors ``ω`` about each centroid, applied on the left
of the quaternion (``q → exp(ω) ⊗ q``).
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from ._numba import jit
from .kernels import clip as _clip
from .potentials.base import Polyhedral

__all__ = ["OverlapResult", "OverlapManyResult", "overlap", "overlap_many", "is_polyhedron", "Polyhedral"]

#: Largest accepted deviation of ``|q|`` from 1; within it a quaternion is normalized.
QUATERNION_TOLERANCE = 1e-6

_PACKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class OverlapResult:
    """Intersection volume of grains A and B and its derivatives (lab frame).

    Attributes
    ----------
    volume : float
        ``V = |A ∩ B|`` (length³).
    gradient_translation_a, gradient_translation_b : ndarray, shape (3,)
        ``∂V/∂r_a``, ``∂V/∂r_b`` (length²); ``∂V/∂r_a = −∂V/∂r_b``.
    gradient_rotation_a, gradient_rotation_b : ndarray, shape (3,)
        ``∂V/∂ω_a``, ``∂V/∂ω_b`` (length³ per radian), small rotation vector
        about each grain's own centroid.
    """

    volume: float
    gradient_translation_a: np.ndarray
    gradient_translation_b: np.ndarray
    gradient_rotation_a: np.ndarray
    gradient_rotation_b: np.ndarray


def is_polyhedron(shape) -> bool:
    """Whether ``shape`` is :class:`~granular.potentials.base.Polyhedral`: it declares the
    convex-polyhedron data the clipper reads (``vertices``, ``faces``, ``face_normals``,
    ``face_offsets``)."""
    return isinstance(shape, Polyhedral)


def packed(shape) -> dict:
    """The clip-kernel arrays of ``shape`` (:func:`granular.kernels.clip.pack_shape`), cached."""
    try:
        return _PACKED[shape]
    except (KeyError, TypeError):
        pass
    p = _clip.pack_shape(shape)
    try:
        _PACKED[shape] = p
    except TypeError:
        pass
    return p


def _pose(position, quaternion, name):
    r = np.asarray(position, dtype=np.float64)
    if r.shape != (3,):
        raise ValueError(f"position_{name} must have shape (3,), got {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError(f"position_{name} is not finite: {r}")
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion_{name} must have shape (4,) as (w, x, y, z), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"quaternion_{name} is not finite: {q}")
    norm = float(_norms(q[None, :])[0])
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise ValueError(f"quaternion_{name} must be a unit quaternion (w, x, y, z); |q| = {norm!r}")
    return r, np.ascontiguousarray(q / norm)


def _norms(q: np.ndarray) -> np.ndarray:
    """``|q|`` of each row of ``q`` (M, 4), one formula for :func:`overlap` and
    :func:`overlap_many` (so that both normalize a quaternion to the same bits)."""
    return np.sqrt(np.einsum("ij,ij->i", q, q))


def overlap(shape_a, position_a, quaternion_a, shape_b, position_b, quaternion_b) -> OverlapResult:
    """Intersection volume of two posed convex polyhedra, with its exact gradient.

    Parameters
    ----------
    shape_a, shape_b : ConvexPolyhedron
        Shapes with ``vertices`` (body frame, centroid at the origin), ``faces``,
        ``face_normals`` and ``face_offsets``.
    position_a, position_b : array_like, shape (3,)
        Lab-frame centroids (length units).
    quaternion_a, quaternion_b : array_like, shape (4,)
        Orientations ``(w, x, y, z)``, body → lab.  Must be unit to within
        ``1e-6`` (then normalized); otherwise a ``ValueError`` is raised.

    Returns
    -------
    OverlapResult

    Raises
    ------
    TypeError
        A shape is not a polyhedron.
    ValueError
        A non-finite pose or a non-unit quaternion.
    """
    for name, s in (("shape_a", shape_a), ("shape_b", shape_b)):
        if not is_polyhedron(s):
            raise TypeError(f"{name} must be a convex polyhedron (with vertices, faces, face_normals, "
                            f"face_offsets); got {type(s).__name__}")
    ra, qa = _pose(position_a, quaternion_a, "a")
    rb, qb = _pose(position_b, quaternion_b, "b")
    sp = _clip.pack_species([packed(shape_a), packed(shape_b)])
    out = np.zeros(_clip.RESULT_SIZE)
    st = _clip.pair_overlap(sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"],
                            sp["gvmap"], sp["gnbr"], sp["gflab"], 0, qa, 1, qb, rb - ra, out)
    if st != 0:
        raise RuntimeError("clip work buffers overflowed (please report this pose)")
    gb = out[1:4].copy()
    return OverlapResult(volume=float(out[0]), gradient_translation_a=-gb, gradient_translation_b=gb,
                         gradient_rotation_a=out[7:10].copy(), gradient_rotation_b=out[10:13].copy())


@dataclass(frozen=True)
class OverlapManyResult:
    """Intersection volumes of ``M`` pairs ``(A_k, B_k)`` and their derivatives (lab frame).

    Row ``k`` of each array is :class:`OverlapResult` of pair ``k``.

    Attributes
    ----------
    volume : ndarray, shape (M,)
        ``V_k = |A_k ∩ B_k|`` (length³); 0 for pairs that do not overlap.
    gradient_translation_a, gradient_translation_b : ndarray, shape (M, 3)
        ``∂V_k/∂r_a``, ``∂V_k/∂r_b`` (length²).
    gradient_rotation_a, gradient_rotation_b : ndarray, shape (M, 3)
        ``∂V_k/∂ω_a``, ``∂V_k/∂ω_b`` (length³ per radian) about each grain's centroid.
    """

    volume: np.ndarray
    gradient_translation_a: np.ndarray
    gradient_translation_b: np.ndarray
    gradient_rotation_a: np.ndarray
    gradient_rotation_b: np.ndarray

    def __len__(self) -> int:
        return int(self.volume.shape[0])

    def __getitem__(self, k: int) -> OverlapResult:
        """Pair ``k`` as an :class:`OverlapResult`."""
        return OverlapResult(volume=float(self.volume[k]),
                             gradient_translation_a=self.gradient_translation_a[k].copy(),
                             gradient_translation_b=self.gradient_translation_b[k].copy(),
                             gradient_rotation_a=self.gradient_rotation_a[k].copy(),
                             gradient_rotation_b=self.gradient_rotation_b[k].copy())


@jit
def _overlap_pairs(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab, qa, qb, dvec, out):
    """:func:`granular.kernels.clip.pair_overlap` of species 0 and 1 for every row ``k``
    (orientations ``qa[k]``, ``qb[k]``, separation ``dvec[k]``), with its work buffers
    allocated once.  ``out`` (M, 13) is written as ``pair_overlap``'s ``out``; returns the
    first pair whose clip overflowed its buffers, or -1."""
    m = qa.shape[0]
    vmax = 1
    fmax = 1
    gmax = 1
    for s in range(2):
        vmax = max(vmax, voff[s + 1] - voff[s])
        fmax = max(fmax, foff[s + 1] - foff[s])
        gmax = max(gmax, goff[s + 1] - goff[s])
    species = np.empty(2, dtype=np.int64)
    species[0] = 0
    species[1] = 1
    ori = np.empty((2, 4))
    rv = np.empty((2, vmax, 3))
    rn = np.empty((2, fmax, 3))
    pd = np.empty(fmax)
    key = np.empty(fmax)
    order = np.empty(fmax, dtype=np.int64)
    cap = _clip.clip_buffer_rows(gmax, fmax)
    pos = np.empty((cap, 3))
    nbr = np.empty((cap, 3), dtype=np.int64)
    flab = np.empty((cap, 3), dtype=np.int64)
    sd = np.empty(cap)
    idx = np.empty((cap, 3), dtype=np.int64)
    res = np.empty(_clip.RESULT_SIZE)
    ra = 0.0
    for v in range(voff[0], voff[1]):
        ra = max(ra, np.sqrt(verts[v, 0] ** 2 + verts[v, 1] ** 2 + verts[v, 2] ** 2))
    rb = 0.0
    for v in range(voff[1], voff[2]):
        rb = max(rb, np.sqrt(verts[v, 0] ** 2 + verts[v, 1] ** 2 + verts[v, 2] ** 2))
    rin = _clip.species_inradius(foff, offsets)
    nva = voff[1] - voff[0]
    nvb = voff[2] - voff[1]
    nfa = foff[1] - foff[0]
    nfb = foff[2] - foff[1]
    overflow = -1
    for k in range(m):
        for c in range(4):
            ori[0, c] = qa[k, c]
            ori[1, c] = qb[k, c]
        _clip.rotate_species(voff, verts, foff, normals, species, ori, rv, rn)
        for q in range(_clip.RESULT_SIZE):
            res[q] = 0.0
        nord = _clip.separating_test(rv, rn, offsets, 0, nva, foff[0], nfa, ra, rin[0],
                                     1, nvb, foff[1], nfb, rb, rin[1],
                                     dvec[k, 0], dvec[k, 1], dvec[k, 2], pd, key, order)
        if nord >= 0:
            st = _clip.clip_reduce(rv, 0, nva, gvmap, gnbr, gflab, goff[0], goff[1] - goff[0], rn, 1, pd,
                                   order, nord, dvec[k, 0], dvec[k, 1], dvec[k, 2], pos, nbr, flab, sd,
                                   idx, res)
            if st != 0 and overflow < 0:
                overflow = k
        for q in range(_clip.RESULT_SIZE):
            out[k, q] = res[q]
    return overflow


def _poses(position, quaternion, name) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(position, dtype=np.float64)
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"positions_{name} must have shape (M, 3) (or (3,) for one pose), got {r.shape}")
    q = np.asarray(quaternion, dtype=np.float64)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quaternions_{name} must have shape (M, 4) as (w, x, y, z) (or (4,) for one "
                         f"pose), got {q.shape}")
    bad = ~np.isfinite(r).all(axis=1)
    if bad.any():
        raise ValueError(f"positions_{name} is not finite in rows {np.flatnonzero(bad)[:5].tolist()}")
    bad = ~np.isfinite(q).all(axis=1)
    if bad.any():
        raise ValueError(f"quaternions_{name} is not finite in rows {np.flatnonzero(bad)[:5].tolist()}")
    norm = _norms(q)
    bad = np.abs(norm - 1.0) > QUATERNION_TOLERANCE
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(f"quaternions_{name} must be unit quaternions (w, x, y, z); row {k} has "
                         f"|q| = {norm[k]!r} ({int(bad.sum())} rows off by more than {QUATERNION_TOLERANCE:g})")
    return r, q / norm[:, None]


def overlap_many(shape_a, positions_a, quaternions_a, shape_b, positions_b, quaternions_b) -> OverlapManyResult:
    """Intersection volumes of many posed pairs of two convex polyhedra, with exact gradients.

    The batched form of :func:`overlap`: pair ``k`` is ``shape_a`` at
    ``(positions_a[k], quaternions_a[k])`` and ``shape_b`` at ``(positions_b[k],
    quaternions_b[k])``.  All pairs go through one numba loop over the clip kernel's
    pair functions (:func:`~granular.kernels.clip.separating_test`,
    :func:`~granular.kernels.clip.clip_reduce`, as in
    :func:`~granular.kernels.clip.pair_overlap`), with the work buffers allocated once,
    and give, pair by pair, exactly the numbers of :func:`overlap`.

    Parameters
    ----------
    shape_a, shape_b : ConvexPolyhedron
        As :func:`overlap`.
    positions_a, positions_b : array_like, shape (M, 3)
        Lab-frame centroids (length units).  A single pose of shape ``(3,)`` (with its
        quaternion ``(4,)`` or ``(M, 4)``) is used for every pair.
    quaternions_a, quaternions_b : array_like, shape (M, 4)
        Orientations ``(w, x, y, z)``, body → lab, unit to within ``1e-6`` (then
        normalized).

    Returns
    -------
    OverlapManyResult
        Arrays of ``M`` rows; ``result[k]`` is pair ``k`` as an :class:`OverlapResult`.

    Raises
    ------
    TypeError
        A shape is not a polyhedron.
    ValueError
        Arrays of the wrong shape or of different lengths, non-finite values, non-unit
        quaternions (the message names the argument and the row).
    """
    for name, s in (("shape_a", shape_a), ("shape_b", shape_b)):
        if not is_polyhedron(s):
            raise TypeError(f"{name} must be a convex polyhedron (with vertices, faces, face_normals, "
                            f"face_offsets); got {type(s).__name__}")
    ra, qa = _poses(positions_a, quaternions_a, "a")
    rb, qb = _poses(positions_b, quaternions_b, "b")
    lengths = {"positions_a": len(ra), "quaternions_a": len(qa), "positions_b": len(rb),
               "quaternions_b": len(qb)}
    m = max(lengths.values())
    wrong = {k: v for k, v in lengths.items() if v not in (1, m)}
    if wrong:
        raise ValueError("overlap_many: the pose arrays must have the same number of rows M (or one "
                         f"row, used for every pair); got {lengths}")
    ra, qa, rb, qb = (np.broadcast_to(x, (m, x.shape[1])) for x in (ra, qa, rb, qb))

    sp = _clip.pack_species([packed(shape_a), packed(shape_b)])
    out = np.empty((m, _clip.RESULT_SIZE))
    bad = _overlap_pairs(sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"],
                         sp["gvmap"], sp["gnbr"], sp["gflab"], np.ascontiguousarray(qa),
                         np.ascontiguousarray(qb), np.ascontiguousarray(rb - ra), out)
    if bad >= 0:
        raise RuntimeError(f"clip work buffers overflowed for pair {bad} (please report this pose)")
    gb = out[:, 1:4].copy()
    return OverlapManyResult(volume=out[:, 0].copy(), gradient_translation_a=-gb, gradient_translation_b=gb,
                             gradient_rotation_a=out[:, 7:10].copy(), gradient_rotation_b=out[:, 10:13].copy())
