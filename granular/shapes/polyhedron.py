"""Convex polyhedra built from a point set.

:class:`ConvexPolyhedron` takes any point cloud, keeps its convex hull, merges
coplanar hull triangles into polygonal faces, centres the body frame on the
volume centroid and (by default) scales the grain to unit volume.  All the
geometry is computed once, in ``__init__``.

Writing a new shape is a matter of returning raw vertices; the base class does
the rest (hull, faces, centring, scaling, mass properties)::

    import numpy as np

    from granular.shapes.polyhedron import ConvexPolyhedron

    class TriangularPrism(ConvexPolyhedron):
        '''A right prism on an equilateral triangle, height = edge.'''

        @staticmethod
        def _raw_vertices(params):
            a = np.array([[1, 0], [-0.5, 0.75 ** 0.5], [-0.5, -0.75 ** 0.5]]) * 3 ** -0.5
            return [[x, y, z] for x, y in a for z in (-0.5, 0.5)]

A subclass that overrides ``_raw_vertices`` and declares no ``Params`` gets
:class:`SolidParams` (a single ``volume`` parameter) automatically; register it
under the ``granular.shapes`` entry-point group to make it available by name
(the registry sets ``kind`` to the entry-point name; a subclass never inherits
its parent's ``kind``).  A subclass with its own ``Params`` is scaled to unit
volume unless that model declares a ``volume`` field (whose value is then used;
``None`` keeps the size of the raw vertices).
"""
from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, field_validator

from .._fixedmath import cbrt
from .._plugin import Parameters
from .base import Shape

__all__ = ["ConvexPolyhedron", "PolyhedronParams", "SolidParams", "mass_properties"]


def _dot3(a, b) -> float:
    """``a · b`` of two 3-vectors as three products and two sums in this order (BLAS's dot
    rounds differently per CPU type; shapes must be the same bits everywhere)."""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def _rows_dot3(x, n):
    """``x @ n`` for ``x`` (k, 3), elementwise in a fixed order (not BLAS's gemv)."""
    return x[:, 0] * n[0] + x[:, 1] * n[1] + x[:, 2] * n[2]


class PolyhedronParams(Parameters):
    """Parameters of a general convex polyhedron."""

    # Tuples, not lists: a shape's parameters cannot be changed after it is built (a spec's
    # shapes are shared by everything that runs it); JSON dumps them as arrays all the same.
    vertices: tuple[tuple[float, ...], ...] = Field(
        ..., description="Points (N, 3), N >= 4, in length units; the grain is their convex hull "
                         "(interior points are dropped).")
    volume: float | None = Field(
        1.0, ge=1e-30, le=1e30, description="Scale the grain to this volume (length units cubed); "
                               "None keeps the size of the given vertices.")

    @field_validator("vertices")
    @classmethod
    def _check_vertices(cls, value: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        if len(value) < 4:
            raise ValueError(f"a convex polyhedron needs at least 4 vertices, got {len(value)}")
        for i, point in enumerate(value):
            if len(point) != 3:
                raise ValueError(f"vertex {i} has {len(point)} coordinates, expected 3")
        return value


class SolidParams(Parameters):
    """Parameters of a polyhedron whose shape is fixed by its class (only its size is free)."""

    volume: float = Field(1.0, ge=1e-30, le=1e30, description="Volume of the grain, in length units cubed (1e-30 … 1e30).")


def _readonly(array: np.ndarray, dtype=np.float64) -> np.ndarray:
    out = np.ascontiguousarray(array, dtype=dtype).copy()
    out.flags.writeable = False
    return out


def _dedupe(points: np.ndarray, tol: float) -> np.ndarray:
    """Indices (sorted) of one representative per cluster of points closer than ``tol``."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")
    parent = np.arange(len(points))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(len(points))])
    return np.unique(roots)


def _hull_faces(points: np.ndarray, rel_tol: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Vertices and polygonal faces of the convex hull of ``points``.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Input points, in length units.
    rel_tol : float
        Tolerance relative to the largest extent of the point set: points
        closer than this are merged, and hull triangles whose vertices lie
        within this distance of a common plane form one face.

    Returns
    -------
    vertices : ndarray, shape (V, 3)
        The extreme points, in input order (interior, duplicate, face-interior
        and edge-interior points dropped).
    faces : list of ndarray of int64
        Vertex indices of each face, counter-clockwise seen from outside,
        starting at the smallest index.

    Raises
    ------
    ValueError
        Fewer than 4 points, non-finite coordinates, or (nearly) zero volume.
    """
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"vertices must be an (N, 3) array, got shape {pts.shape}")
    if len(pts) < 4:
        raise ValueError(f"a convex polyhedron needs at least 4 vertices, got {len(pts)}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)[:5].tolist()
        raise ValueError(f"vertices contain NaN or infinite coordinates (rows {bad})")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    size = float(np.max(hi - lo))
    if size == 0.0:
        raise ValueError("all vertices coincide: the polyhedron has zero volume")
    tol = rel_tol * size
    local = pts - 0.5 * (lo + hi)

    keep = _dedupe(local, tol)
    if len(keep) < 4:
        raise ValueError(f"only {len(keep)} distinct vertices: the polyhedron has zero volume")
    try:
        hull = ConvexHull(local[keep])
    except QhullError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "qhull error"
        raise ValueError(f"vertices are coplanar or collinear: the polyhedron has zero volume ({first})") from None
    if hull.volume <= rel_tol * size ** 3:
        raise ValueError(f"vertices are (nearly) coplanar: hull volume {hull.volume:.3g} is negligible "
                         f"against size**3 = {size ** 3:.3g}")

    P = hull.points
    simplices = hull.simplices
    normals = hull.equations[:, :3]
    offsets = -hull.equations[:, 3]
    tri = P[simplices]                                       # (T, 3, 3)
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    # 1. Group hull triangles into faces: flood fill over adjacent triangles
    #    whose vertices lie within ``tol`` of the seed's plane, largest
    #    triangles seeding first (degenerate slivers join a face they touch).
    label = np.full(len(simplices), -1)
    neighbors = hull.neighbors
    n_faces = 0
    for t in np.argsort(-areas, kind="stable"):
        if label[t] >= 0:
            continue
        n, d = normals[t], offsets[t]
        label[t] = n_faces
        stack = [int(t)]
        while stack:
            for w in neighbors[stack.pop()]:
                if label[w] < 0 and _dot3(normals[w], n) > 0.0 and np.abs(_rows_dot3(tri[w], n) - d).max() <= tol:
                    label[w] = n_faces
                    stack.append(int(w))
        n_faces += 1

    # 2. Face boundaries from the topology (so neighbouring faces always agree):
    #    directed edges of the outward-oriented triangles whose twin lies in
    #    another face.  Corners are the vertices touching >= 3 faces; vertices
    #    inside a face (1) or inside an edge (2) are dropped.
    oriented = simplices.copy()
    flip = np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), normals) < 0
    oriented[flip] = oriented[flip][:, [0, 2, 1]]
    edge_face = {}
    for t, (i, j, k) in enumerate(oriented.tolist()):
        f = int(label[t])
        edge_face[(i, j)] = edge_face[(j, k)] = edge_face[(k, i)] = f
    incident: dict[int, set] = {}
    for t, tri_v in enumerate(oriented.tolist()):
        for v in tri_v:
            incident.setdefault(v, set()).add(int(label[t]))
    corner = {v for v, fs in incident.items() if len(fs) >= 3}
    successor: list[dict] = [{} for _ in range(n_faces)]
    for (i, j), f in edge_face.items():
        if edge_face.get((j, i), f) != f:
            if i in successor[f]:
                raise ValueError("could not build a closed convex surface: a face touches itself "
                                 "(nearly degenerate input: features below the merging tolerance?)")
            successor[f][i] = j
    loops = []
    for f in range(n_faces):
        succ = successor[f]
        if not succ:
            raise ValueError("could not build a closed convex surface: a face has no boundary")
        start = min(succ)
        loop, v = [start], succ[start]
        while v != start and len(loop) <= len(succ):
            loop.append(v)
            v = succ[v]
        if len(loop) != len(succ):
            raise ValueError("could not build a closed convex surface: a face boundary is not a single loop "
                             "(nearly degenerate input: features below the merging tolerance?)")
        ring = [v for v in loop if v in corner]
        if len(ring) >= 3:
            loops.append(ring)

    # 3. Renumber the corners in input order; each face starts at its smallest index.
    used = np.array(sorted(corner, key=lambda v: keep[v]), dtype=np.int64)
    new_index = np.full(len(P), -1, dtype=np.int64)
    new_index[used] = np.arange(len(used))
    vertices = pts[keep[used]]
    faces: list[np.ndarray] = []
    for ring in loops:
        r = new_index[np.array(ring)]
        faces.append(np.roll(r, -int(np.argmin(r))).astype(np.int64))

    # 5. A closed, oriented 2-manifold of genus 0, or refuse.
    directed = [(int(f[i]), int(f[(i + 1) % len(f)])) for f in faces for i in range(len(f))]
    dset = set(directed)
    ok = (len(dset) == len(directed) and all((b, a) in dset for a, b in directed)
          and len(vertices) - len(directed) // 2 + len(faces) == 2)
    if not ok:
        raise ValueError("could not build a closed convex surface from the vertices "
                         "(nearly degenerate input: features below the merging tolerance?)")
    faces.sort(key=lambda f: tuple(f.tolist()))
    return vertices, faces


def mass_properties(vertices: np.ndarray, faces: list[np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, centroid and inertia tensor of a closed polyhedron (divergence theorem).

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
        Vertex coordinates, in length units.
    faces : list of int arrays
        Vertex indices of each face, counter-clockwise seen from outside.

    Returns
    -------
    volume : float
        In length units cubed.
    centroid : ndarray, shape (3,)
        Volume centroid, in length units.
    inertia : ndarray, shape (3, 3)
        Inertia tensor per unit density about the centroid, ``∫ (|r|² 1 - r rᵀ) dV``,
        in length units to the fifth.
    """
    v = np.asarray(vertices, dtype=np.float64)
    ref = v.mean(axis=0)
    x = v - ref
    tris = np.array([(f[0], f[i], f[i + 1]) for f in faces for i in range(1, len(f) - 1)], dtype=np.int64)
    a, b, c = x[tris[:, 0]], x[tris[:, 1]], x[tris[:, 2]]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))          # 6 × signed tetra volumes (apex at ref)
    volume = vol6.sum() / 6.0
    s = a + b + c
    centroid = (vol6[:, None] * s).sum(axis=0) / (24.0 * volume)
    second = (np.einsum("t,ti,tj->ij", vol6, a, a) + np.einsum("t,ti,tj->ij", vol6, b, b)
              + np.einsum("t,ti,tj->ij", vol6, c, c) + np.einsum("t,ti,tj->ij", vol6, s, s)) / 120.0
    second -= volume * np.outer(centroid, centroid)            # about the centroid
    inertia = np.trace(second) * np.eye(3) - second
    return float(volume), centroid + ref, 0.5 * (inertia + inertia.T)


class ConvexPolyhedron(Shape):
    """A convex polyhedron: the convex hull of the given vertices.

    Parameters
    ----------
    vertices : list of [x, y, z]
        At least 4 finite points (length units), not all coplanar.  Interior,
        duplicate and face/edge-interior points are dropped.
    volume : float or None, default 1.0
        Scale to this volume; ``None`` keeps the given size.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Body-frame vertices (centroid at the origin), in length units.
    faces : list of ndarray of int64
        Vertex indices of each face, counter-clockwise seen from outside.
    face_normals : ndarray, shape (F, 3)
        Unit outward normals.
    face_offsets : ndarray, shape (F,)
        Plane offsets: the grain is ``{x : face_normals @ x <= face_offsets}``.
    face_areas : ndarray, shape (F,)
        In length units squared.
    edges : ndarray of int64, shape (E, 2)
        Vertex index pairs ``i < j``, sorted.
    volume : float
        In length units cubed.
    centroid : ndarray, shape (3,)
        Volume centroid of the input vertices, before centring and scaling.
    inertia : ndarray, shape (3, 3)
        Inertia tensor per unit density about the centroid (length⁵).
    inradius, circumradius : float
        Smallest face offset and largest vertex norm.

    Notes
    -----
    Subclasses define a shape by overriding :meth:`_raw_vertices` (see the
    module docstring).  Coplanarity and duplicate tests use ``tolerance``
    (a class attribute, relative to the largest extent of the input).
    """

    Params: ClassVar[type[Parameters]] = PolyhedronParams
    kind: ClassVar[str] = "polyhedron"
    has_orientation: ClassVar[bool] = True
    #: Merging tolerance, relative to the largest extent of the raw vertices.
    tolerance: ClassVar[float] = 1e-6

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # A subclass is not its parent's spec name: it gets its kind from its
        # entry point (the registry sets it) or from its own ``kind``.
        if "kind" not in cls.__dict__:
            cls.kind = ""
        # A fixed shape (overrides _raw_vertices, declares no Params) has only a volume.
        if "_raw_vertices" in cls.__dict__ and "Params" not in cls.__dict__ and cls.Params is PolyhedronParams:
            cls.Params = SolidParams

    @classmethod
    def _raw_vertices(cls, params: Parameters) -> Any:
        """Raw vertices (N, 3) of the shape, in any position, orientation and size.

        Override in subclasses (as a classmethod or staticmethod); the base
        class takes the hull, centres and scales.
        """
        return params.vertices

    def _source(self) -> str:
        """How error messages name this grain."""
        return type(self).__name__

    def __init__(self, params: Parameters | dict | None = None, **kwargs: Any) -> None:
        super().__init__(params, **kwargs)
        raw = type(self)._raw_vertices(self.params)
        try:
            self._build(np.asarray(raw, dtype=np.float64), self._target_volume())
        except ValueError as exc:
            raise ValueError(f"{self._source()}: {exc}") from None

    def _target_volume(self) -> float | None:
        """Volume to scale the grain to, length units cubed; ``None`` keeps the raw size.

        Unit volume unless the parameters say otherwise: a parameter model with a
        ``volume`` field gives its value (``None`` there means "keep the size of the
        vertices"); a model without one (a subclass's own ``Params``) means 1.
        """
        if "volume" in type(self.params).model_fields:
            return self.params.volume
        return 1.0

    def _build(self, raw: np.ndarray, target_volume: float | None) -> None:
        verts, faces = _hull_faces(raw, self.tolerance)
        volume, centroid, _ = mass_properties(verts, faces)
        verts = verts - centroid
        scale = 1.0 if target_volume is None else cbrt(target_volume / volume)
        verts = verts * scale
        volume, c, inertia = mass_properties(verts, faces)
        verts = verts - c                                    # round-off re-centring
        if target_volume is not None:
            volume = float(target_volume)

        normals, offsets, areas = [], [], []
        for f in faces:
            x = np.asarray(verts[f], dtype=float)
            newell = 0.5 * np.cross(x, np.roll(x, -1, axis=0)).sum(axis=0)   # area vector
            area = math.sqrt(_dot3(newell, newell))
            n = newell / area
            normals.append(n)
            areas.append(area)
            offsets.append(float(_rows_dot3(x, n).mean()))
        edges = {(min(int(f[i]), int(f[i - 1])), max(int(f[i]), int(f[i - 1]))) for f in faces for i in range(len(f))}

        self._vertices = _readonly(verts)
        self._faces = tuple(_readonly(f, np.int64) for f in faces)
        self._face_normals = _readonly(np.array(normals).reshape(-1, 3))
        self._face_offsets = _readonly(np.array(offsets))
        self._face_areas = _readonly(np.array(areas))
        self._edges = _readonly(np.array(sorted(edges), dtype=np.int64).reshape(-1, 2), np.int64)
        self._volume = float(volume)
        self._centroid = _readonly(centroid)
        self._inertia = _readonly(inertia)
        self._inradius = float(self._face_offsets.min())
        self._circumradius = float(np.linalg.norm(self._vertices, axis=1).max())

    # -- read-only geometry -------------------------------------------------
    @property
    def vertices(self) -> np.ndarray:
        """Body-frame vertices, shape (V, 3), length units (centroid at the origin)."""
        return self._vertices

    @property
    def faces(self) -> list[np.ndarray]:
        """Vertex indices (int64) of each face, counter-clockwise seen from outside."""
        return list(self._faces)

    @property
    def face_normals(self) -> np.ndarray:
        """Unit outward face normals, shape (F, 3)."""
        return self._face_normals

    @property
    def face_offsets(self) -> np.ndarray:
        """Face-plane offsets, shape (F,): inside is ``face_normals @ x <= face_offsets``."""
        return self._face_offsets

    @property
    def face_areas(self) -> np.ndarray:
        """Face areas, shape (F,), length units squared."""
        return self._face_areas

    @property
    def edges(self) -> np.ndarray:
        """Edges as sorted vertex index pairs ``i < j``, shape (E, 2), int64."""
        return self._edges

    @property
    def volume(self) -> float:
        """Volume, length units cubed."""
        return self._volume

    @property
    def centroid(self) -> np.ndarray:
        """Volume centroid of the raw input vertices (before centring and scaling), shape (3,)."""
        return self._centroid

    @property
    def inertia(self) -> np.ndarray:
        """Inertia tensor per unit density about the centroid, shape (3, 3), length⁵."""
        return self._inertia

    @property
    def inradius(self) -> float:
        """Distance from the centroid to the nearest face plane."""
        return self._inradius

    @property
    def circumradius(self) -> float:
        """Distance from the centroid to the farthest vertex."""
        return self._circumradius

    def species_record(self) -> dict:
        """Base record plus ``vertices`` (V, 3), faces in CSR form (``face_indices``
        flat int64 and ``face_indptr`` (F + 1,) so that face ``k`` is
        ``face_indices[face_indptr[k]:face_indptr[k + 1]]``), the face planes
        (``face_normals``, ``face_offsets``), ``volume``, ``inertia``,
        ``inradius`` and ``circumradius``."""
        lengths = np.array([len(f) for f in self._faces], dtype=np.int64)
        indptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        return {**super().species_record(),
                "vertices": np.array(self._vertices),
                "face_indices": np.concatenate(self._faces).astype(np.int64),
                "face_indptr": indptr,
                "face_normals": np.array(self._face_normals),
                "face_offsets": np.array(self._face_offsets),
                "volume": self._volume,
                "inertia": np.array(self._inertia),
                "inradius": self._inradius,
                "circumradius": self._circumradius}

    def __hash__(self) -> int:  # params may hold lists (unhashable)
        return hash((type(self).__name__, self.params.model_dump_json()))

    @classmethod
    def example_params(cls) -> dict:
        if cls.Params is PolyhedronParams:
            # A slightly irregular hexahedron with one interior point.
            return {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0.2],
                                 [0.9, 0.1, 1.1], [0.3, 0.3, 0.3]]}
        return {}
