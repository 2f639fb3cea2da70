"""Intersection volume of two convex polyhedra and its exact gradient.

>>> from granular import shapes
>>> from granular.overlap import overlap
>>> cube = shapes.create("cube")
>>> r = overlap(cube, [0, 0, 0], [1, 0, 0, 0], cube, [0.9, 0, 0], [1, 0, 0, 0])
>>> round(r.volume, 12)
0.1
>>> r.gradient_translation_b.round(12)
array([-1.,  0.,  0.])

The gradients are those of the exact clipped-polyhedron volume (see
:mod:`granular.kernels.clip`): translations are of the centroids, rotations are
small lab-frame rotation vectors ``ω`` about each centroid, applied on the left
of the quaternion (``q → exp(ω) ⊗ q``).
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .kernels import clip as _clip
from .potentials.base import Polyhedral

__all__ = ["OverlapResult", "overlap", "is_polyhedron", "Polyhedral"]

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
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise ValueError(f"quaternion_{name} must be a unit quaternion (w, x, y, z); |q| = {norm!r}")
    return r, np.ascontiguousarray(q / norm)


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
