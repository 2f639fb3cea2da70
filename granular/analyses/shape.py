"""Shape descriptors per species: octahedral shape parameter ``s``, ``l_e/l_f``, radii, sphericity.

``s = 0.5 (√3 d111 / d100 − 1)`` (paper, Eq. (7)) with ``d100`` and ``d111``
the centroid distances to the {100} and {111} planes, i.e. the support
function of the grain along ⟨100⟩ and ⟨111⟩ (a face's offset where the grain
has such a face; for the cube the {111} planes touch only its corners, for the
octahedron the {100} planes only its vertices).  It is reported for an
:class:`~granular.shapes.octahedral.OctahedralFamily` grain (its own
``d100``/``d111``) and for any other polyhedron with octahedral symmetry in
its body frame (every face normal along a ⟨100⟩ or ⟨111⟩ direction and the
vertex set invariant under the octahedral group, e.g. the Platonic cube and
octahedron); otherwise it is undefined.  ``l_e/l_f`` is the length of the
edge shared by two {100} faces over the side ``2 d100`` of a {100} face,
``max(0, 2 s − 1)``.  Sphericity is ``(36 π V² / A³)^(1/3)`` (1 for the
sphere, ``(π/6)^(1/3)`` for the cube).
"""
from __future__ import annotations

import itertools
import math

import numpy as np

from .._plugin import Parameters
from .base import Analysis, AnalysisInput

__all__ = ["ShapeDescriptors", "octahedral_shape_parameter", "describe_shape"]


def _octahedral_group() -> np.ndarray:
    """The 48 signed permutation matrices."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            out.append(M)
    return np.array(out)


_OH = _octahedral_group()


def octahedral_shape_parameter(shape, tol: float = 1e-6) -> float | None:
    """``s`` of a grain with octahedral symmetry in its body frame; ``None`` if it has none."""
    from ..shapes.octahedral import OctahedralFamily

    if isinstance(shape, OctahedralFamily):
        return _clip01(float(shape.shape_parameter))
    verts = getattr(shape, "vertices", None)
    normals = getattr(shape, "face_normals", None)
    if verts is None or normals is None:
        return None
    v = np.asarray(verts, dtype=float)
    scale = float(np.abs(v).max())
    a = np.abs(np.asarray(normals, dtype=float))
    along100 = np.isclose(np.sort(a, axis=1), [0.0, 0.0, 1.0], atol=tol).all(axis=1)
    along111 = np.isclose(a, 1.0 / math.sqrt(3.0), atol=tol).all(axis=1)
    if not np.all(along100 | along111):
        return None
    from scipy.spatial import cKDTree

    tree = cKDTree(v)
    for M in _OH:
        d, _ = tree.query(v @ M.T)
        if d.max() > tol * scale:
            return None
    d100 = float(np.abs(v).max())
    d111 = float(np.abs(v).sum(axis=1).max() / math.sqrt(3.0))
    return _clip01(0.5 * (math.sqrt(3.0) * d111 / d100 - 1.0))


def _clip01(s: float) -> float:
    """Round-off at the family's ends: values within 1e-12 of [0, 1] are clipped onto it."""
    return min(max(s, 0.0), 1.0) if -1e-12 <= s <= 1.0 + 1e-12 else s


def describe_shape(shape) -> dict:
    """Volume, surface area, inradius, circumradius, sphericity, ``s`` and ``l_e/l_f`` of one shape."""
    V = float(shape.volume)
    if hasattr(shape, "face_areas"):
        A = float(np.sum(shape.face_areas))
    elif getattr(shape, "kind", "") == "sphere" or hasattr(shape, "diameter"):
        A = math.pi * float(shape.diameter) ** 2
    else:
        A = float("nan")
    s = octahedral_shape_parameter(shape)
    return {"volume": V, "surface_area": A, "inradius": float(shape.inradius),
            "circumradius": float(shape.circumradius),
            "sphericity": (36.0 * math.pi * V * V / A ** 3) ** (1.0 / 3.0) if A > 0 else float("nan"),
            "shape_parameter": s,
            "edge_to_face_length_ratio": None if s is None else max(0.0, 2.0 * min(max(s, 0.0), 1.0) - 1.0)}


class ShapeParams(Parameters):
    pass


class ShapeDescriptors(Analysis):
    """Per-species shape descriptors (see the module docstring).

    Returns per-species arrays (index = species id) ``volume``,
    ``surface_area``, ``inradius``, ``circumradius``, ``sphericity``,
    ``count`` (grains of each species), ``has_shape_parameter``; and, for the
    species listed in ``shape_parameter_species`` only, ``shape_parameter``
    (``s``) and ``edge_to_face_length_ratio`` (``l_e/l_f``) — empty when no
    species belongs to the octahedral family.
    """

    Params = ShapeParams
    cost = "cheap"

    def compute(self, data: AnalysisInput) -> dict:
        st = data.state
        rows = [describe_shape(s) for s in st.shapes]
        has = np.array([r["shape_parameter"] is not None for r in rows], dtype=bool)
        out = {"applicable": True, "n_species": len(rows),
               "count": np.bincount(st.species, minlength=len(rows)).astype(np.int64),
               "has_shape_parameter": has,
               "shape_parameter_species": np.flatnonzero(has).astype(np.int64),
               "shape_parameter": np.array([r["shape_parameter"] for r in rows if r["shape_parameter"] is not None],
                                           dtype=float),
               "edge_to_face_length_ratio": np.array([r["edge_to_face_length_ratio"] for r in rows
                                                      if r["shape_parameter"] is not None], dtype=float)}
        for key in ("volume", "surface_area", "inradius", "circumradius", "sphericity"):
            out[key] = np.array([r[key] for r in rows], dtype=float)
        return out
