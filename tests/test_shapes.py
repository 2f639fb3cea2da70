"""Geometry of the polyhedral shapes: construction, mass properties, the
octahedral family, mesh loading, errors and spec round-trips."""
from __future__ import annotations

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import require

from granular import registry, shapes
from granular.shapes.mesh import MeshPolyhedron
from granular.shapes.octahedral import OctahedralFamily, edge_to_face_length_ratio, octahedral_vertices
from granular.shapes.platonic import Cube, Dodecahedron, Icosahedron, Octahedron, Tetrahedron
from granular.shapes.polyhedron import ConvexPolyhedron, SolidParams, mass_properties

PLATONIC = {"tetrahedron": (Tetrahedron, 4, 4, 3), "cube": (Cube, 8, 6, 4), "octahedron": (Octahedron, 6, 8, 3),
            "dodecahedron": (Dodecahedron, 20, 12, 5), "icosahedron": (Icosahedron, 12, 20, 3)}
S_VALUES = [0.0, 0.01, 0.1, 0.25, 0.4, 0.5, 0.6, 2 ** -0.5, 0.75, 0.99, 1.0]
IRREGULAR = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0.2], [0.9, 0.1, 1.1], [0.3, 0.3, 0.3]]


def all_polyhedra():
    out = [(name, cls()) for name, (cls, *_) in PLATONIC.items()]
    out += [(f"octahedral-{s:.3g}", OctahedralFamily(s=s)) for s in S_VALUES]
    out += [("irregular", ConvexPolyhedron(vertices=IRREGULAR)),
            ("irregular-raw", ConvexPolyhedron(vertices=IRREGULAR, volume=None)),
            ("cube-2.5", Cube(volume=2.5))]
    return out


POLYHEDRA = all_polyhedra()
ids = [name for name, _ in POLYHEDRA]
polys = [p for _, p in POLYHEDRA]


def hull_reference(points):
    """Volume and centroid of the convex hull of ``points`` from scipy's triangulation
    (independent of the face merging under test)."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    inner = points[hull.vertices].mean(axis=0)
    tri = hull.points[hull.simplices] - inner
    vol6 = np.abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])))
    volume = vol6.sum() / 6
    centroid = inner + (vol6[:, None] * tri.sum(axis=1)).sum(axis=0) / (24 * volume)
    return hull.volume, volume, centroid


def divergence_volume(p):
    """Volume from the faces: (1/3) Σ_f A_f d_f (divergence theorem with x)."""
    return float((p.face_areas * p.face_offsets).sum() / 3)


def edge_lengths(p):
    return np.linalg.norm(p.vertices[p.edges[:, 0]] - p.vertices[p.edges[:, 1]], axis=1)


# -- construction invariants ------------------------------------------------------

@pytest.mark.parametrize("p", polys, ids=ids)
def test_volume_divergence_theorem_matches_hull(p):
    qhull_volume, tet_volume, _ = hull_reference(p.vertices)
    assert p.volume == pytest.approx(qhull_volume, rel=1e-10)
    assert divergence_volume(p) == pytest.approx(qhull_volume, rel=1e-10)
    assert tet_volume == pytest.approx(qhull_volume, rel=1e-10)


@pytest.mark.parametrize("p", polys, ids=ids)
def test_centroid_at_origin(p):
    _, _, centroid = hull_reference(p.vertices)
    assert np.linalg.norm(centroid) < 1e-12 * p.circumradius


@pytest.mark.parametrize("p", polys, ids=ids)
def test_outward_normals_and_planar_faces(p):
    n, d = p.face_normals, p.face_offsets
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-14)
    tiny = 1e-12 * p.circumradius
    # every vertex inside every face plane
    assert (p.vertices @ n.T <= d + tiny).all()
    # each face's vertices lie on its plane; the plane is at positive distance
    assert (d > 0).all()
    for k, f in enumerate(p.faces):
        assert len(f) >= 3
        assert np.abs(p.vertices[f] @ n[k] - d[k]).max() < tiny
    # closed surface: Σ A n = 0
    assert np.linalg.norm((p.face_areas[:, None] * n).sum(axis=0)) < 1e-12 * p.face_areas.sum()


@pytest.mark.parametrize("p", polys, ids=ids)
def test_faces_counter_clockwise_from_outside_and_convex(p):
    for k, f in enumerate(p.faces):
        x = p.vertices[f]
        e = np.roll(x, -1, axis=0) - x
        turns = np.cross(e, np.roll(e, -1, axis=0)) @ p.face_normals[k]
        assert (turns > 0).all(), "face not strictly convex and counter-clockwise from outside"


@pytest.mark.parametrize("p", polys, ids=ids)
def test_topology_euler_and_edges(p):
    V, E, F = len(p.vertices), len(p.edges), len(p.faces)
    assert V - E + F == 2
    assert p.edges.dtype == np.int64 and p.edges.shape == (E, 2)
    assert (p.edges[:, 0] < p.edges[:, 1]).all()
    # every edge is shared by exactly two faces, traversed in opposite directions
    directed = [(int(f[i]), int(f[(i + 1) % len(f)])) for f in p.faces for i in range(len(f))]
    assert len(set(directed)) == len(directed) == 2 * E
    assert all((b, a) in set(directed) for a, b in directed)
    # every vertex used, and no near-duplicate vertices
    assert sorted(set(np.concatenate(p.faces).tolist())) == list(range(V))
    dist = np.linalg.norm(p.vertices[:, None] - p.vertices[None], axis=-1) + np.eye(V) * 1e9
    assert dist.min() > 1e-3 * p.circumradius
    assert p.face_areas.min() > 1e-6 * p.face_areas.sum()


@pytest.mark.parametrize("p", polys, ids=ids)
def test_arrays_float64_contiguous_read_only(p):
    for name in ("vertices", "face_normals", "face_offsets", "face_areas", "centroid", "inertia"):
        a = getattr(p, name)
        assert a.dtype == np.float64 and a.flags.c_contiguous and not a.flags.writeable, name
    assert all(f.dtype == np.int64 and not f.flags.writeable for f in p.faces)
    with pytest.raises(ValueError):
        p.vertices[0, 0] = 1.0
    with pytest.raises(AttributeError):
        p.volume = 2.0
    assert p.inradius == pytest.approx(p.face_offsets.min())
    assert p.circumradius == pytest.approx(np.linalg.norm(p.vertices, axis=1).max())
    assert 0 < p.inradius < p.circumradius


@pytest.mark.parametrize("p", polys, ids=ids)
def test_spec_round_trip(p):
    again = registry.create("shapes", p.to_spec())
    assert again == p and hash(again) == hash(p)
    assert np.allclose(again.vertices, p.vertices)
    assert type(again).kind == p.to_spec()["kind"]


@pytest.mark.parametrize("p", polys, ids=ids)
def test_species_record_faces_csr(p):
    rec = p.species_record()
    assert rec["kind"] == p.kind and rec["spec"] == p.to_spec()
    assert np.array_equal(rec["vertices"], p.vertices)
    idx, ptr = rec["face_indices"], rec["face_indptr"]
    assert idx.dtype == np.int64 and ptr.dtype == np.int64 and len(ptr) == len(p.faces) + 1
    for k, f in enumerate(p.faces):
        assert np.array_equal(idx[ptr[k]:ptr[k + 1]], f)


# -- sizes, counts, mass properties ----------------------------------------------------

@pytest.mark.parametrize("name", PLATONIC)
def test_platonic_counts_and_regularity(name):
    cls, V, F, sides = PLATONIC[name]
    p = shapes.create(name)
    assert type(p).kind == name and isinstance(p, cls)
    assert (len(p.vertices), len(p.faces)) == (V, F)
    assert all(len(f) == sides for f in p.faces)
    assert p.volume == 1.0
    L = edge_lengths(p)
    assert L.max() - L.min() < 1e-12 * L.max()
    assert np.allclose(p.face_offsets, p.inradius, rtol=1e-12)
    assert np.allclose(np.linalg.norm(p.vertices, axis=1), p.circumradius, rtol=1e-12)
    # Platonic solids have isotropic inertia
    assert np.allclose(p.inertia, np.trace(p.inertia) / 3 * np.eye(3), atol=1e-12)
    assert set(type(p).Params.model_fields) == {"volume"}


@pytest.mark.parametrize("volume", [1.0, 0.1, 2.5, 1000.0])
def test_volume_normalisation(volume):
    for cls in (Tetrahedron, Cube, Dodecahedron):
        p = cls(volume=volume)
        assert p.volume == volume
        assert divergence_volume(p) == pytest.approx(volume, rel=1e-12)
        assert p.circumradius == pytest.approx(cls().circumradius * volume ** (1 / 3), rel=1e-12)
    o = OctahedralFamily(s=0.3, volume=volume)
    assert divergence_volume(o) == pytest.approx(volume, rel=1e-12)


def test_volume_none_keeps_size_and_centroid_of_input():
    pts = np.array(list(itertools.product((0.0, 2.0), repeat=3))) + [1.0, -3.0, 0.5]
    p = ConvexPolyhedron(vertices=pts.tolist(), volume=None)
    assert p.volume == pytest.approx(8.0, rel=1e-14)
    assert np.allclose(p.centroid, [2.0, -2.0, 1.5], atol=1e-14)
    assert np.allclose(np.abs(p.vertices), 1.0, atol=1e-14)
    assert np.allclose(p.inertia, 8.0 * (4 + 4) / 12 * np.eye(3), atol=1e-12)
    q = ConvexPolyhedron(vertices=pts.tolist())
    assert q.volume == 1.0 and np.allclose(np.abs(q.vertices), 0.5, atol=1e-14)
    # the centroid is that of the volume, not the mean of the points
    irregular = ConvexPolyhedron(vertices=IRREGULAR, volume=None)
    _, _, c = hull_reference(np.array(IRREGULAR, float))
    assert np.allclose(irregular.centroid, c, atol=1e-12)
    assert not np.allclose(irregular.centroid, np.mean(IRREGULAR, axis=0), atol=1e-3)


def test_inertia_analytic():
    assert np.allclose(Cube().inertia, np.eye(3) / 6, atol=1e-14)
    # regular tetrahedron, edge a, unit mass: I = a²/20; octahedron: I = a²/10
    for cls, factor in ((Tetrahedron, 20.0), (Octahedron, 10.0)):
        p = cls()
        a = edge_lengths(p)[0]
        assert np.allclose(p.inertia, a * a / factor * np.eye(3), atol=1e-13)
    # a box 1×2×3 of volume 6: I_xx = V (b² + c²)/12
    box = ConvexPolyhedron(vertices=[[x, y, z] for x in (0, 1) for y in (0, 2) for z in (0, 3)], volume=None)
    assert np.allclose(box.inertia, np.diag([6 * 13 / 12, 6 * 10 / 12, 6 * 5 / 12]), atol=1e-12)


def test_inertia_monte_carlo_irregular():
    p = ConvexPolyhedron(vertices=IRREGULAR)
    rng = np.random.default_rng(1)
    R = p.circumradius
    x = rng.uniform(-R, R, size=(400_000, 3))
    inside = x[(x @ p.face_normals.T <= p.face_offsets).all(axis=1)]
    box_volume = (2 * R) ** 3
    vol_mc = box_volume * len(inside) / len(x)
    assert vol_mc == pytest.approx(1.0, rel=0.02)
    second = box_volume / len(x) * inside.T @ inside
    inertia_mc = np.trace(second) * np.eye(3) - second
    assert np.abs(inertia_mc - p.inertia).max() < 0.03 * np.abs(p.inertia).max()
    assert np.linalg.norm(inside.mean(axis=0)) < 0.01 * R
    assert not np.allclose(p.inertia, np.diag(np.diag(p.inertia)), atol=1e-3)   # genuinely off-diagonal


def test_interior_and_redundant_points_dropped():
    cube = [list(c) for c in itertools.product((0.0, 1.0), repeat=3)]
    extra = [[0.5, 0.5, 0.5], [0.5, 0.5, 0.0], [0.5, 0.0, 0.0], [1.0, 0.3, 0.7], [0.0, 0.0, 0.0],
             [1.0, 1.0, 1.0 + 1e-12]]   # interior, face centre, edge midpoint, on face, duplicate, near-duplicate
    p = ConvexPolyhedron(vertices=cube + extra)
    assert (len(p.vertices), len(p.faces), len(p.edges)) == (8, 6, 12)
    # the same, pushed outwards below the merging tolerance (qhull keeps these as hull vertices)
    eps = 1e-9
    outside = [[0.5, -eps, -eps], [1 + eps, 0.3, 0.7], [0.5, 0.5, 1 + eps], [1 + eps, 1 + eps, 1 + eps],
               [-eps, 0.5, 1 + eps], [1 + eps, 1, 0], [1, 1 + eps, 0], [1, 1, -eps]]
    q = ConvexPolyhedron(vertices=cube + outside)
    assert (len(q.vertices), len(q.faces), len(q.edges)) == (8, 6, 12)
    assert np.allclose(np.abs(q.vertices), 0.5, atol=1e-8)
    assert p == ConvexPolyhedron(vertices=cube + extra) and p != ConvexPolyhedron(vertices=cube)
    assert np.allclose(np.sort(np.abs(p.vertices).ravel()), 0.5)


def test_noisy_coplanar_points_merge_into_faces():
    """Face points perturbed at the float32 level still give a cube."""
    rng = np.random.default_rng(0)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    on_faces = rng.uniform(-1, 1, size=(200, 3))
    axis = rng.integers(0, 3, size=200)
    on_faces[np.arange(200), axis] = rng.choice([-1.0, 1.0], size=200)
    pts = np.vstack([corners, on_faces]).astype(np.float32).astype(np.float64)
    pts += rng.normal(scale=1e-8, size=pts.shape)
    p = ConvexPolyhedron(vertices=pts.tolist())
    assert (len(p.vertices), len(p.faces)) == (8, 6)
    assert np.allclose(np.abs(p.face_normals).max(axis=1), 1.0, atol=1e-6)


def test_random_points_on_sphere():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 3))
    x /= np.linalg.norm(x, axis=1)[:, None]
    p = ConvexPolyhedron(vertices=x.tolist())
    assert len(p.vertices) == 300 and all(len(f) == 3 for f in p.faces)
    assert len(p.vertices) - len(p.edges) + len(p.faces) == 2
    assert p.volume == 1.0 and hull_reference(p.vertices)[0] == pytest.approx(1.0, rel=1e-12)


def test_many_coplanar_points_polygonal_prism():
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    pts = np.concatenate([np.c_[np.cos(th), np.sin(th), np.full_like(th, z)] for z in (0.0, 1.0)])
    p = ConvexPolyhedron(vertices=pts.tolist(), volume=None)
    assert (len(p.vertices), len(p.faces)) == (240, 122)
    assert sorted(len(f) for f in p.faces) == [4] * 120 + [120, 120]
    assert p.volume == pytest.approx(0.5 * 120 * np.sin(2 * np.pi / 120), rel=1e-12)


def test_fine_noisy_sphere_mesh_is_closed():
    trimesh = require("trimesh")
    x = trimesh.creation.icosphere(subdivisions=3).vertices
    x = x + np.random.default_rng(0).normal(scale=1e-7, size=x.shape)
    p = ConvexPolyhedron(vertices=x.tolist())
    assert len(p.vertices) - len(p.edges) + len(p.faces) == 2
    assert hull_reference(p.vertices)[0] == pytest.approx(1.0, rel=1e-9)


# -- errors ----------------------------------------------------------------------

@pytest.mark.parametrize("vertices, message", [
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "at least 4"),
    ([[0, 0, 0]] * 5, "coincide"),
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], "zero volume"),                  # collinear
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.2, 0]], "zero volume"),  # flat
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 1e-9]], "coplanar"),  # nearly flat
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, float("nan")]], "finite"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, float("inf")]], "finite"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0]], "2 coordinates, expected 3"),
])
def test_degenerate_input_refused(vertices, message):
    with pytest.raises(ValueError, match=message):
        ConvexPolyhedron(vertices=vertices)


def test_subclass_non_finite_raw_vertices_refused():
    class Broken(ConvexPolyhedron):
        @staticmethod
        def _raw_vertices(params):
            return [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]

    with pytest.raises(ValueError, match="Broken: .*NaN or infinite"):
        Broken()


def test_bad_parameters_refused():
    with pytest.raises(ValueError):
        Cube(volume=0.0)
    with pytest.raises(ValueError):
        Cube(volume=-1.0)
    with pytest.raises(ValueError):               # extra="forbid": platonic solids take no vertices
        Cube(vertices=[[0, 0, 0]])
    with pytest.raises(ValueError):
        ConvexPolyhedron(vertices=IRREGULAR, colour="red")
    for s in (-0.1, 1.1, float("nan")):
        with pytest.raises(ValueError):
            OctahedralFamily(s=s)
    with pytest.raises(ValueError):
        OctahedralFamily()                         # s is required
    with pytest.raises(ValueError):
        octahedral_vertices(1.5)


# -- the octahedral family ---------------------------------------------------------

@pytest.mark.parametrize("s, V, F, sides", [
    (0.0, 6, 8, {3: 8}),
    (0.1, 24, 14, {4: 6, 6: 8}),
    (0.25, 24, 14, {4: 6, 6: 8}),
    (0.4, 24, 14, {4: 6, 6: 8}),
    (0.5, 12, 14, {3: 8, 4: 6}),
    (0.6, 24, 14, {3: 8, 8: 6}),
    (0.75, 24, 14, {3: 8, 8: 6}),
    (0.9, 24, 14, {3: 8, 8: 6}),
    (1.0, 8, 6, {4: 6}),
])
def test_octahedral_counts(s, V, F, sides):
    p = OctahedralFamily(s=s)
    assert (len(p.vertices), len(p.faces)) == (V, F)
    counts = {}
    for f in p.faces:
        counts[len(f)] = counts.get(len(f), 0) + 1
    assert counts == sides
    assert p.volume == 1.0


@pytest.mark.parametrize("s", S_VALUES)
def test_octahedral_shape_parameter_recovered(s):
    p = OctahedralFamily(s=s)
    assert p.shape_parameter == pytest.approx(s, abs=1e-12)
    assert 0.5 * (math.sqrt(3) * p.d111 / p.d100 - 1) == pytest.approx(s, abs=1e-12)
    # d100 and d111 are the offsets of the {100} / {111} face planes where they are faces
    n = np.abs(p.face_normals)
    axis = np.isclose(n.max(axis=1), 1.0)
    diag = np.isclose(n, 3 ** -0.5).all(axis=1)
    assert (axis | diag).all()
    if s < 1.0:
        assert diag.sum() == 8 and np.allclose(p.face_offsets[diag], p.d111, rtol=1e-12)
    if s > 0.0:
        assert axis.sum() == 6 and np.allclose(p.face_offsets[axis], p.d100, rtol=1e-12)
    assert p.inradius == pytest.approx(min(p.d100, p.d111) if 0 < s < 1 else p.face_offsets.min())


def _same_vertex_set(a, b):
    key = lambda v: np.lexsort(np.round(v, 12).T[::-1])
    return a.shape == b.shape and np.allclose(a[key(a)], b[key(b)], atol=1e-12)


def test_octahedral_ends_are_exactly_octahedron_and_cube():
    o, c = OctahedralFamily(s=0.0), OctahedralFamily(s=1.0)
    assert _same_vertex_set(o.vertices, Octahedron().vertices)
    assert _same_vertex_set(c.vertices, Cube().vertices)
    assert len(octahedral_vertices(0.0)) == 6 and len(octahedral_vertices(1.0)) == 8
    assert len(octahedral_vertices(0.5)) == 12
    assert np.allclose(o.inertia, Octahedron().inertia) and np.allclose(c.inertia, Cube().inertia)


def test_archimedean_members():
    # truncated octahedron: all 36 edges equal; 6 squares + 8 regular hexagons
    t = OctahedralFamily(s=0.25)
    L = edge_lengths(t)
    assert len(L) == 36 and np.ptp(L) < 1e-12 * L.max()
    a = L[0]  # V = 8 √2 a³
    assert t.volume == pytest.approx(8 * math.sqrt(2) * a ** 3, rel=1e-12)
    # cuboctahedron: 24 equal edges, 12 vertices on a sphere of radius = edge
    co = OctahedralFamily(s=0.5)
    L = edge_lengths(co)
    assert len(L) == 24 and np.ptp(L) < 1e-12 * L.max()
    assert np.allclose(np.linalg.norm(co.vertices, axis=1), L[0], rtol=1e-12)
    # Archimedean truncated cube: with s = 0.5 (√3 d111/d100 - 1) it sits at s = 1/√2
    tc = OctahedralFamily(s=2 ** -0.5)
    L = edge_lengths(tc)
    assert len(L) == 36 and np.ptp(L) < 1e-12 * L.max()
    assert tc.volume == pytest.approx((21 + 14 * math.sqrt(2)) / 3 * L[0] ** 3, rel=1e-12)
    # s = 0.75 is a truncated cube (same topology) with octagon-octagon edges √2 × the triangle edges
    q = OctahedralFamily(s=0.75)
    L = edge_lengths(q)
    assert len(L) == 36 and L.max() / L.min() == pytest.approx(math.sqrt(2), rel=1e-12)


def test_edge_to_face_length_ratio():
    assert edge_to_face_length_ratio(0.0) == 0.0 and edge_to_face_length_ratio(0.5) == 0.0
    assert edge_to_face_length_ratio(1.0) == 1.0
    for s in (0.6, 0.75, 0.9):
        p = OctahedralFamily(s=s)
        axis = np.flatnonzero(np.isclose(np.abs(p.face_normals).max(axis=1), 1.0))
        # edge shared by two {100} faces
        f0 = set(p.faces[axis[0]].tolist())
        shared = [e for e in p.edges.tolist() if set(e) <= f0 and any(set(e) <= set(p.faces[k].tolist())
                                                                     for k in axis[1:])]
        le = np.linalg.norm(np.subtract(*p.vertices[shared[0]]))
        assert le / (2 * p.d100) == pytest.approx(edge_to_face_length_ratio(s), rel=1e-12)


# -- meshes ----------------------------------------------------------------------

def _tetra_points():
    return np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0.5, 0.5, 3]], dtype=np.float64)


@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_mesh_round_trip(tmp_path, ext):
    trimesh = require("trimesh")
    pts = _tetra_points()
    mesh = trimesh.Trimesh(vertices=pts, faces=[[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert mesh.is_watertight
    path = tmp_path / f"tet.{ext}"
    mesh.export(path)
    raw = MeshPolyhedron(path=str(path), volume=None)
    assert raw.volume == pytest.approx(1.0, rel=1e-12)     # base 1, height 3 → 2·1/2·3/3
    ref = ConvexPolyhedron(vertices=pts.tolist(), volume=None)
    assert _same_vertex_set(raw.vertices, ref.vertices)
    assert np.allclose(raw.centroid, ref.centroid) and np.allclose(raw.inertia, ref.inertia)
    unit = shapes.create("mesh", path=str(path), volume=2.0)
    assert unit.volume == 2.0 and len(unit.faces) == 4
    assert registry.create("shapes", unit.to_spec()) == unit


def test_mesh_example_params_cube():
    m = MeshPolyhedron(**MeshPolyhedron.example_params())
    assert (len(m.vertices), len(m.faces)) == (8, 6)
    assert np.allclose(m.inertia, np.eye(3) / 6, atol=1e-12)


def test_mesh_example_params_write_nothing():
    # the example is the package's own file: no temporary folder that a killed worker leaves behind
    import tempfile
    from pathlib import Path

    import granular

    path = Path(MeshPolyhedron.example_params()["path"])
    assert path.is_file() and Path(granular.__file__).resolve().parent in path.resolve().parents
    assert not str(path.resolve()).startswith(str(Path(tempfile.gettempdir()).resolve()))


def test_mesh_errors(tmp_path):
    trimesh = require("trimesh")
    with pytest.raises(ValueError, match="missing.stl.*does not exist"):
        MeshPolyhedron(path=str(tmp_path / "missing.stl"))
    garbage = tmp_path / "garbage.stl"
    garbage.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="garbage.stl"):
        MeshPolyhedron(path=str(garbage))
    # non-convex: an icosphere with one vertex pushed in
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = sphere.vertices.copy()
    v[0] *= 0.5
    dented = tmp_path / "dented.stl"
    trimesh.Trimesh(vertices=v, faces=sphere.faces).export(dented)
    with pytest.raises(ValueError, match="dented.stl.*not convex"):
        MeshPolyhedron(path=str(dented))
    # not watertight: a box with one face removed
    box = trimesh.creation.box()
    open_box = tmp_path / "open.ply"
    trimesh.Trimesh(vertices=box.vertices, faces=box.faces[:-1], process=False).export(open_box)
    with pytest.raises(ValueError, match="open.ply.*not watertight"):
        MeshPolyhedron(path=str(open_box))
    # zero volume: a closed (watertight) tetrahedron whose four vertices are coplanar
    flat = tmp_path / "flat.obj"
    trimesh.Trimesh(vertices=[[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, 0]],
                    faces=[[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], process=False).export(flat)
    with pytest.raises(ValueError, match="flat.obj.*zero volume"):
        MeshPolyhedron(path=str(flat))


def test_mesh_non_convex_via_concatenated_boxes(tmp_path):
    """A watertight non-convex mesh: two disjoint boxes (hull volume >> mesh volume)."""
    trimesh = require("trimesh")
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(path)
    with pytest.raises(ValueError, match="two.stl.*not convex"):
        MeshPolyhedron(path=str(path))


# -- registry, subclassing, imports ---------------------------------------------

def test_create_by_name():
    for name in ("cube", "tetrahedron", "octahedron", "dodecahedron", "icosahedron"):
        assert shapes.create(name).to_spec() == {"kind": name, "volume": 1.0}
    assert shapes.create("octahedral", s=0.5).volume == 1.0
    assert shapes.create("octahedral", s=0.5).to_spec() == {"kind": "octahedral", "s": 0.5, "volume": 1.0}
    p = shapes.create("polyhedron", vertices=IRREGULAR, volume=None)
    assert p.to_spec()["vertices"] == [[float(c) for c in v] for v in IRREGULAR]
    assert p.to_spec()["volume"] is None and registry.create("shapes", p.to_spec()) == p
    assert Cube() == shapes.create("cube") and Cube() != Cube(volume=2.0) and Cube() != Octahedron()


def test_write_your_own_shape():
    class TriangularPrism(ConvexPolyhedron):
        """A right prism on an equilateral triangle."""

        @staticmethod
        def _raw_vertices(params):
            tri = [(1, 0), (-0.5, 0.75 ** 0.5), (-0.5, -(0.75 ** 0.5))]
            return [[x, y, z] for x, y in tri for z in (-0.5, 0.5)]

    assert TriangularPrism.Params is SolidParams and TriangularPrism.kind == ""   # kind comes from its entry point
    p = TriangularPrism(volume=3.0)
    assert (len(p.vertices), len(p.faces), p.volume) == (6, 5, 3.0)
    assert sorted(len(f) for f in p.faces) == [3, 3, 4, 4, 4]
    assert hash(p) == hash(TriangularPrism(volume=3.0))
    with pytest.raises(ValueError):
        TriangularPrism(vertices=IRREGULAR)


def test_importing_shapes_does_not_import_trimesh():
    code = ("import sys, granular.shapes, granular.shapes.polyhedron, granular.shapes.platonic, "
            "granular.shapes.octahedral, granular.shapes.mesh; "
            "assert 'trimesh' not in sys.modules, 'trimesh imported'; "
            "granular.shapes.create('cube'); assert 'trimesh' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_subclass_params_without_volume_field_gives_unit_volume():
    """A subclass with its own parameter model that declares no ``volume`` is scaled to unit
    volume (it used to keep the raw size of its vertices: here a box of volume 8 h)."""
    from pydantic import Field

    from granular._plugin import Parameters

    class BoxParams(Parameters):
        height: float = Field(2.0, gt=0)

    class Box(ConvexPolyhedron):
        Params = BoxParams

        @staticmethod
        def _raw_vertices(params):
            return [[x, y, z * params.height] for x, y, z in itertools.product((-1.0, 1.0), repeat=3)]

    tall = Box(height=3.0)
    assert tall.volume == 1.0
    assert np.isclose(mass_properties(tall.vertices, tall.faces)[0], 1.0, rtol=1e-12, atol=0)
    extents = tall.vertices.max(axis=0) - tall.vertices.min(axis=0)
    assert np.allclose(extents / extents[0], [1.0, 1.0, 3.0], rtol=1e-12, atol=0)


def test_subclass_params_with_volume_field_follow_it():
    from pydantic import Field

    from granular._plugin import Parameters

    class BoxParams(Parameters):
        height: float = Field(2.0, gt=0)
        volume: float | None = Field(1.0)

    class Box(ConvexPolyhedron):
        Params = BoxParams

        @staticmethod
        def _raw_vertices(params):
            return [[x, y, z * params.height] for x, y, z in itertools.product((-1.0, 1.0), repeat=3)]

    assert Box(volume=5.0).volume == 5.0
    assert np.isclose(Box(height=3.0, volume=None).volume, 24.0, rtol=1e-12, atol=0)   # raw size kept
    assert Box().volume == 1.0


def test_polyhedron_parameters_cannot_be_changed():
    """Shapes are shared (a spec builds them once for every user), so their parameters are
    immutable: frozen, with the vertices as tuples."""
    p = shapes.create("polyhedron", vertices=IRREGULAR)
    with pytest.raises(TypeError):
        p.params.vertices[0][0] = 5.0
    with pytest.raises(TypeError):
        p.params.vertices[0] = (0.0, 0.0, 0.0)
    with pytest.raises(Exception):
        p.params.volume = 2.0
    assert p.to_spec()["vertices"] == [[float(c) for c in v] for v in IRREGULAR]
