"""Convex polyhedra read from a mesh file (STL, OBJ, PLY, ... via trimesh).

trimesh is imported only when a mesh shape is built, never at import time.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .polyhedron import ConvexPolyhedron

__all__ = ["MeshPolyhedron", "MeshParams"]


class MeshParams(Parameters):
    path: str = Field(..., description="Mesh file (STL, OBJ, PLY, ...) of a closed convex surface "
                      "(a relative path is relative to the spec file's folder).")
    volume: float | None = Field(
        1.0, ge=1e-30, le=1e30, description="Scale the grain to this volume (length units cubed); "
                               "None keeps the size in the file.")
    vertices: list[list[float]] | None = Field(
        None, description="The mesh's vertices as read from 'path' (file units).  Filled in when "
        "the shape is built, so that a run file stores them and never reads the mesh file "
        "again; when given, 'path' is not read (it only names where they came from).")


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
    #: Largest mesh file read (bytes) and most vertices kept.
    max_file_bytes: ClassVar[int] = 256 << 20
    max_vertices: ClassVar[int] = 1_000_000
    #: Relative tolerance of the convexity test |V_mesh - V_hull| <= rtol V_hull.
    convexity_rtol: ClassVar[float] = 1e-6

    def _source(self) -> str:
        return f"mesh file {self.params.path!r}"

    def __init__(self, params: MeshParams | dict | None = None, **kwargs) -> None:
        if params is None:
            params = self.Params(**kwargs)
        elif isinstance(params, dict):
            params = self.Params(**{**params, **kwargs})
        elif kwargs:
            params = params.model_copy(update=kwargs)
        if isinstance(params, MeshParams) and params.vertices is None:
            # read once; the shape's own parameters then hold the vertices (to_spec() is
            # self-contained, and a run file stores it)
            raw = self._read_mesh(params.path)
            params = params.model_copy(update={"vertices": raw.tolist()})
        super().__init__(params)

    @classmethod
    def _raw_vertices(cls, params: MeshParams) -> np.ndarray:
        if params.vertices is not None:
            v = np.asarray(params.vertices, dtype=np.float64)
            if v.ndim != 2 or v.shape[1] != 3:
                raise ValueError(f"mesh {params.path!r}: stored vertices must be a list of [x, y, z]")
            return v
        return cls._read_mesh(params.path)

    @classmethod
    def _read_mesh(cls, path: str) -> np.ndarray:
        """The vertices of the closed convex mesh in ``path`` (checked; errors name the file)."""
        import io

        from ..io.inputs import InputFileError, read_input_bytes

        try:
            data = read_input_bytes(path, "mesh file", cls.max_file_bytes)
        except InputFileError as exc:
            raise ValueError(str(exc)) from None
        import trimesh

        suffix = os.path.splitext(path)[1].lower().lstrip(".")
        if not suffix:
            raise ValueError(f"mesh file {path!r} has no suffix naming its format (.stl, .obj, .ply, ...)")
        try:
            # from the bytes read above, with no resolver: a file the mesh refers to (an OBJ's
            # material library, a texture) is never opened
            mesh = trimesh.load(io.BytesIO(data), file_type=suffix, force="mesh", resolver=None)
        except Exception as exc:  # trimesh raises many types for bad files
            text = " ".join(str(exc).split())[:200]
            raise ValueError(f"mesh file {path!r} could not be read as a .{suffix} mesh: "
                             f"{type(exc).__name__}: {text}") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"mesh file {path!r} could not be read as a triangle mesh (no faces found)")
        if len(mesh.vertices) > cls.max_vertices:
            raise ValueError(f"mesh file {path!r} has {len(mesh.vertices)} vertices; a grain may have "
                             f"at most {cls.max_vertices}")
        if not np.all(np.isfinite(mesh.vertices)):
            raise ValueError(f"mesh file {path!r} has non-finite vertex coordinates")
        if not mesh.is_watertight:
            raise ValueError(f"mesh file {path!r} is not watertight (the surface has holes or "
                             f"non-manifold edges)")
        bodies = int(mesh.body_count)
        if bodies != 1:
            raise ValueError(f"mesh file {path!r} is not convex: it holds {bodies} separate closed "
                             "surfaces (shells), not one")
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
        """A unit cube, the STL file shipped with the package (``granular/shapes/data/cube.stl``;
        nothing is written)."""
        return {"path": str(EXAMPLE_MESH)}


#: The unit-cube STL of :meth:`MeshPolyhedron.example_params` (package data).
EXAMPLE_MESH = Path(__file__).resolve().parent / "data" / "cube.stl"
