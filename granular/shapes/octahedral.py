"""The octahedral family: octahedron → truncated octahedron → cuboctahedron →
truncated cube → cube.

A member is the intersection of the six half-spaces ``|x_i| <= d100`` with the
eight half-spaces ``|±x ± y ± z| <= √3 d111``, where ``d100`` and ``d111`` are
the centroid distances to the {100} and {111} face planes.  The shape
parameter is

    s = 0.5 (√3 d111 / d100 - 1)  ∈ [0, 1],

so that s = 0 is the octahedron (the {100} planes only touch its vertices),
s = 1/4 the Archimedean truncated octahedron, s = 1/2 the cuboctahedron,
s = 1/√2 ≈ 0.7071 the Archimedean truncated cube (at s = 3/4 the octagons are
irregular: octagon-octagon edges are √2 times the triangle edges) and s = 1
the cube (the {111} planes only touch its corners).

Vertices are enumerated exactly (no half-space intersection round-off), so the
degenerate ends give exactly the octahedron (6 vertices, 8 faces) and the cube
(8 vertices, 6 faces).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .polyhedron import ConvexPolyhedron

__all__ = ["OctahedralFamily", "OctahedralParams", "edge_to_face_length_ratio"]


class OctahedralParams(Parameters):
    s: float = Field(..., ge=0.0, le=1.0,
                     description="Shape parameter 0.5 (√3 d111/d100 - 1): 0 octahedron, 0.25 truncated "
                                 "octahedron, 0.5 cuboctahedron, 1 cube.")
    volume: float = Field(1.0, ge=1e-30, le=1e30, description="Volume of the grain, in length units cubed (1e-30 … 1e30).")


def _signed_permutations(point) -> np.ndarray:
    pts = set()
    for perm in itertools.permutations(point):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            pts.add(tuple(float(s * c) + 0.0 for s, c in zip(signs, perm)))
    return np.array(sorted(pts))


def octahedral_vertices(s: float, d100: float = 1.0) -> np.ndarray:
    """Exact vertices of the family member ``s``, shape (V, 3), for the given ``d100``.

    With ``c = √3 d111 = d100 (1 + 2 s)`` the vertices are the signed
    permutations of ``(d100, c - d100, 0)`` for ``s <= 1/2`` and of
    ``(d100, d100, c - 2 d100)`` for ``s >= 1/2`` (6, 24, 12, 24, 8 vertices
    at s = 0, (0, 1/2), 1/2, (1/2, 1), 1).
    """
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"the octahedral shape parameter s must lie in [0, 1], got {s}")
    a = float(d100)
    c = a * (1.0 + 2.0 * s)
    if s <= 0.5:
        return _signed_permutations((a, c - a, 0.0))
    return _signed_permutations((a, a, c - 2.0 * a))


def edge_to_face_length_ratio(s: float) -> float:
    """``l_e / l_f``: length of the edge shared by two {100} faces over a {100} face's size.

    ``l_f = 2 d100`` is the side of the square bounding a {100} face.  {100}
    faces share edges only beyond the cuboctahedron, so the ratio is 0 for
    ``s <= 1/2`` and ``2 s - 1`` above (1 for the cube).
    """
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"the octahedral shape parameter s must lie in [0, 1], got {s}")
    return max(0.0, 2.0 * s - 1.0)


class OctahedralFamily(ConvexPolyhedron):
    """A member of the octahedron–cube family, see the module docstring.

    Parameters
    ----------
    s : float in [0, 1]
        Shape parameter ``0.5 (√3 d111 / d100 - 1)``.
    volume : float, default 1.0
        Volume, in length units cubed.

    Notes
    -----
    For s within about ``tolerance`` (1e-6) of 0 or 1 the vanishing faces are
    merged away and the grain is the octahedron or the cube.
    """

    Params = OctahedralParams
    kind = "octahedral"

    @staticmethod
    def _raw_vertices(params: OctahedralParams) -> np.ndarray:
        return octahedral_vertices(params.s)

    @classmethod
    def example_params(cls) -> dict:
        return {"s": 0.5}

    @property
    def d100(self) -> float:
        """Centroid distance to the {100} planes (support in the [100] directions), length units."""
        return float(np.abs(self.vertices).max())

    @property
    def d111(self) -> float:
        """Centroid distance to the {111} planes (support in the [111] directions), length units."""
        return float(np.abs(self.vertices).sum(axis=1).max() / math.sqrt(3.0))

    @property
    def shape_parameter(self) -> float:
        """``0.5 (√3 d111 / d100 - 1)`` measured on the built geometry (≈ ``params.s``)."""
        return 0.5 * (math.sqrt(3.0) * self.d111 / self.d100 - 1.0)
