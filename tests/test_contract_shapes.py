"""The shape plugin CONTRACT: every registered shape (granular's own and any
installed third-party distribution's, e.g. plugins/granular-extra-shapes) must
pass these checks, built from ``cls(**cls.example_params())``."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from granular import registry
from granular.shapes.base import Shape
from granular.shapes.polyhedron import ConvexPolyhedron

NAMES = registry.available("shapes")


@pytest.fixture(scope="module", params=NAMES)
def built(request):
    cls = registry.load("shapes", request.param)
    return request.param, cls, cls(**cls.example_params())


def _hull(vertices):
    from scipy.spatial import ConvexHull

    return ConvexHull(np.asarray(vertices, dtype=np.float64))


def test_registered_and_named(built):
    name, cls, shape = built
    assert issubclass(cls, Shape) and isinstance(shape, Shape)
    assert cls.kind == name and shape.kind == name
    assert registry.info("shapes", name).name == name


def test_volume_and_radii(built):
    _, _, shape = built
    assert isinstance(shape.volume, float) and math.isfinite(shape.volume) and shape.volume > 0
    assert math.isfinite(shape.inradius) and math.isfinite(shape.circumradius)
    assert 0 < shape.inradius <= shape.circumradius
    # volume lies between the inscribed and circumscribed balls
    ball = 4 * math.pi / 3
    assert ball * shape.inradius ** 3 * (1 - 1e-12) <= shape.volume <= ball * shape.circumradius ** 3 * (1 + 1e-12)


def test_spec_round_trip(built):
    name, _, shape = built
    spec = shape.to_spec()
    assert spec["kind"] == name
    assert json.loads(json.dumps(spec)) == spec           # plain JSON
    again = registry.create("shapes", spec)
    assert again == shape and hash(again) == hash(shape)
    assert again.to_spec() == spec
    assert again.volume == pytest.approx(shape.volume, rel=1e-12)


def test_unknown_parameter_refused(built):
    _, cls, _ = built
    with pytest.raises(ValueError):
        cls(**cls.example_params(), no_such_parameter=1)


def test_species_record(built):
    name, _, shape = built
    rec = shape.species_record()
    assert rec["kind"] == name
    assert rec["spec"] == shape.to_spec()
    for key, value in rec.items():
        assert isinstance(key, str)
        assert isinstance(value, (int, float, str, bool, dict, np.ndarray, np.integer, np.floating)), key


def _vertices(shape):
    return np.asarray(shape.vertices, dtype=np.float64)


def test_oriented_shapes_are_polyhedra(built):
    _, cls, shape = built
    if not cls.has_orientation:
        pytest.skip("no orientation (e.g. sphere)")
    assert issubclass(cls, ConvexPolyhedron) or hasattr(shape, "vertices")
    v = _vertices(shape)
    assert v.ndim == 2 and v.shape[1] == 3 and len(v) >= 4 and np.isfinite(v).all()
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(shape.circumradius, rel=1e-12)


def test_oriented_shapes_convex(built):
    _, cls, shape = built
    if not cls.has_orientation:
        pytest.skip("no orientation")
    v = _vertices(shape)
    hull = _hull(v)
    assert len(hull.vertices) == len(v), "some vertices are not extreme points"
    assert hull.volume == pytest.approx(shape.volume, rel=1e-9)
    if hasattr(shape, "face_normals"):
        n, d = np.asarray(shape.face_normals), np.asarray(shape.face_offsets)
        assert (v @ n.T <= d + 1e-12 * shape.circumradius).all()
        assert d.min() == pytest.approx(shape.inradius, rel=1e-12)
        for k, f in enumerate(shape.faces):
            assert np.abs(v[f] @ n[k] - d[k]).max() < 1e-12 * shape.circumradius


def test_oriented_shapes_closed_surface(built):
    _, cls, shape = built
    if not cls.has_orientation:
        pytest.skip("no orientation")
    if hasattr(shape, "face_normals"):
        areas, normals = np.asarray(shape.face_areas), np.asarray(shape.face_normals)
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
        # V = (1/3) Σ A d
        assert (areas * np.asarray(shape.face_offsets)).sum() / 3 == pytest.approx(shape.volume, rel=1e-10)
    else:
        hull = _hull(_vertices(shape))
        normals = hull.equations[:, :3]
        tri = hull.points[hull.simplices]
        areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert np.linalg.norm((areas[:, None] * normals).sum(axis=0)) < 1e-12 * areas.sum()


def test_oriented_shapes_centred(built):
    _, cls, shape = built
    if not cls.has_orientation:
        pytest.skip("no orientation")
    hull = _hull(_vertices(shape))
    inner = hull.points[hull.vertices].mean(axis=0)
    tri = hull.points[hull.simplices] - inner
    vol6 = np.abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])))
    centroid = inner + (vol6[:, None] * tri.sum(axis=1)).sum(axis=0) / (4 * vol6.sum())
    assert np.linalg.norm(centroid) < 1e-10 * shape.circumradius
