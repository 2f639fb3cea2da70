"""The five Platonic solids, unit volume by default.

Each is a :class:`~granular.shapes.polyhedron.ConvexPolyhedron` whose only
parameter is ``volume`` (length units cubed).  Body frames: the tetrahedron
has vertices on alternate cube corners, the cube and octahedron are aligned
with the axes, the dodecahedron and icosahedron are in the standard
golden-ratio orientation (a 2-fold axis along each coordinate axis).
"""
from __future__ import annotations

import itertools

import numpy as np

from .polyhedron import ConvexPolyhedron

__all__ = ["Tetrahedron", "Cube", "Octahedron", "Dodecahedron", "Icosahedron"]

_PHI = 0.5 * (1.0 + 5.0 ** 0.5)


def _cyclic(point) -> list[tuple[float, float, float]]:
    """All sign changes of ``point`` and of its cyclic permutations."""
    x, y, z = point
    out = set()
    for p in ((x, y, z), (y, z, x), (z, x, y)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            out.add(tuple(float(s * c) + 0.0 for s, c in zip(signs, p)))
    return sorted(out)


class Tetrahedron(ConvexPolyhedron):
    """Regular tetrahedron (4 triangles); vertices on alternate corners of a cube."""

    kind = "tetrahedron"

    @staticmethod
    def _raw_vertices(params) -> np.ndarray:
        return np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)


class Cube(ConvexPolyhedron):
    """Cube (6 squares), faces normal to the axes."""

    kind = "cube"

    @staticmethod
    def _raw_vertices(params) -> np.ndarray:
        return np.array(list(itertools.product((-1.0, 1.0), repeat=3)))


class Octahedron(ConvexPolyhedron):
    """Regular octahedron (8 triangles), vertices on the axes."""

    kind = "octahedron"

    @staticmethod
    def _raw_vertices(params) -> np.ndarray:
        return np.array(_cyclic((1.0, 0.0, 0.0)))


class Dodecahedron(ConvexPolyhedron):
    """Regular dodecahedron (12 pentagons, 20 vertices)."""

    kind = "dodecahedron"

    @staticmethod
    def _raw_vertices(params) -> np.ndarray:
        cube = list(itertools.product((-1.0, 1.0), repeat=3))
        return np.array(cube + _cyclic((0.0, 1.0 / _PHI, _PHI)))


class Icosahedron(ConvexPolyhedron):
    """Regular icosahedron (20 triangles, 12 vertices)."""

    kind = "icosahedron"

    @staticmethod
    def _raw_vertices(params) -> np.ndarray:
        return np.array(_cyclic((0.0, 1.0, _PHI)))
