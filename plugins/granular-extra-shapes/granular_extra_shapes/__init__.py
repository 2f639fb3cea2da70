"""Extra convex grain shapes for granular, registered as ``granular.shapes`` plugins."""
from __future__ import annotations

import itertools

import numpy as np

from granular.shapes.polyhedron import ConvexPolyhedron

__all__ = ["TruncatedTetrahedron", "RhombicDodecahedron"]


class TruncatedTetrahedron(ConvexPolyhedron):
    """Archimedean truncated tetrahedron: 4 hexagons, 4 triangles, 12 vertices."""

    kind = "truncated-tetrahedron"

    @staticmethod
    def _raw_vertices(params):
        # Permutations of (3, 1, 1) with an even number of minus signs.
        return np.array([p for q in set(itertools.permutations((3.0, 1.0, 1.0)))
                         for s in itertools.product((1, -1), repeat=3) if np.prod(s) > 0
                         for p in [np.multiply(s, q)]])


class RhombicDodecahedron(ConvexPolyhedron):
    """Rhombic dodecahedron (Voronoi cell of fcc): 12 rhombi, 14 vertices."""

    kind = "rhombic-dodecahedron"

    @staticmethod
    def _raw_vertices(params):
        cube = list(itertools.product((-1.0, 1.0), repeat=3))
        axes = [s * e for e in np.eye(3) * 2.0 for s in (1.0, -1.0)]
        return np.array(cube + axes)
