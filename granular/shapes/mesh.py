"""Convex polyhedra read from a mesh file (STL, OBJ, PLY, ... via trimesh).

trimesh is imported only when a mesh shape is built, never at import time.
"""
from __future__ import annotations

import os
import tempfile
from typing import ClassVar

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .polyhedron import ConvexPolyhedron

__all__ = ["MeshPolyhedron", "MeshParams"]


class MeshParams(Parameters):
    path: str = Field(..., description="Mesh file (STL, OBJ, PLY, ...) of a closed convex surface.")
    volume: float | None = Field(
        1.0, ge=1e-30, le=1e30, description="Scale the grain to this volume (length units cubed); "
                               "None keeps the size in the file.")


class MeshPolyhedron(ConvexPolyhedron):
    """A convex polyhedron read from a closed, convex triangle mesh.

    Parameters
    ----------
    path : str
        Mesh file readable by trimesh (STL, OBJ, PLY, ...).
    volume : float or None, default 1.0
        Scale to this volume; ``None`` keeps the file's size (file units are
        taken as length units).

    Raises
    ------
    ValueError
        The file is missing or unreadable, the mesh is not watertight, has
        zero volume or is not convex (its volume differs from its convex
        hull's by more than ``convexity_rtol``).  The message names the file.
    """

    Params = MeshParams
    kind = "mesh"
    #: Relative tolerance of the convexity test |V_mesh - V_hull| <= rtol V_hull.
    convexity_rtol: ClassVar[float] = 1e-6

    def _source(self) -> str:
        return f"mesh file {self.params.path!r}"

    @classmethod
    def _raw_vertices(cls, params: MeshParams) -> np.ndarray:
        path = params.path
        if not os.path.isfile(path):
            raise ValueError(f"mesh file {path!r} does not exist")
        import trimesh

        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:  # trimesh raises many types for bad files
            raise ValueError(f"mesh file {path!r} could not be read: {exc}") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh file {path!r} could not be read as a triangle mesh (no faces found)")
        if not mesh.is_watertight:
            raise ValueError(f"mesh file {path!r} is not watertight (the surface has holes or "
                             f"non-manifold edges)")
        extent = float(np.max(mesh.extents))
        with np.errstate(invalid="ignore", divide="ignore"):   # trimesh divides by a zero volume
            volume = abs(float(mesh.volume))
        if not np.isfinite(volume) or volume <= 1e-9 * extent ** 3:
            raise ValueError(f"mesh file {path!r} encloses zero volume")
        hull_volume = float(mesh.convex_hull.volume)
        if abs(hull_volume - volume) > cls.convexity_rtol * hull_volume:
            raise ValueError(f"mesh file {path!r} is not convex: mesh volume {volume:.9g} vs convex hull "
                             f"volume {hull_volume:.9g} (relative tolerance {cls.convexity_rtol:g})")
        return np.asarray(mesh.vertices, dtype=np.float64)

    @classmethod
    def example_params(cls) -> dict:
        """A unit cube written as STL into a fresh temporary directory."""
        import trimesh

        path = os.path.join(tempfile.mkdtemp(prefix="granular-mesh-"), "cube.stl")
        trimesh.creation.box(extents=(1.0, 1.0, 1.0)).export(path)
        return {"path": path}
