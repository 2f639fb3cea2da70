"""The top-level overlap API: ``granular.overlap`` stays the function whatever was imported
before it, and ``granular.overlap_many`` gives, pair by pair, the single call's numbers
(bit for bit) and the half-space oracle's volumes."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import granular
from granular import shapes
from granular.kernels.rotation import random_quaternions

from test_clip import scipy_volume  # the half-space oracle (scipy HalfspaceIntersection)

ID = np.array([1.0, 0.0, 0.0, 0.0])

SHAPES = [("tetrahedron", {}), ("cube", {}), ("octahedral", {"s": 0.3}), ("icosahedron", {})]
IDS = [k + "".join(f"-{a}{v}" for a, v in kw.items()) for k, kw in SHAPES]


def _poses(rng, m, spread):
    pa = rng.normal(size=(m, 3)) * spread
    pb = rng.normal(size=(m, 3)) * spread
    return pa, random_quaternions(rng, m), pb, random_quaternions(rng, m)


# --------------------------------------------------------------------------- the name
_SCRIPT = """
import granular, importlib, pkgutil
cube = granular.shapes.create("cube")
args = (cube, [0, 0, 0], [1, 0, 0, 0], cube, [0.9, 0, 0], [1, 0, 0, 0])
first = granular.overlap(*args).volume
import granular.geometry
for m in pkgutil.walk_packages(granular.__path__, "granular."):
    try:
        importlib.import_module(m.name)
    except ImportError:
        pass   # an optional dependency
assert callable(granular.overlap), type(granular.overlap)
assert callable(granular.overlap_many), type(granular.overlap_many)
second = granular.overlap(*args).volume
assert first == second, (first, second)
print("ok", second)
"""


def test_overlap_stays_the_function():
    """Every granular module imported in a fresh interpreter, then the second call: before
    the rename it raised "'module' object is not callable"."""
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[0] == "ok"
    assert float(proc.stdout.split()[1]) == pytest.approx(0.1, rel=1e-12)


def test_overlap_after_every_import_in_process():
    import importlib
    import pkgutil

    cube = shapes.create("cube")
    for m in pkgutil.walk_packages(granular.__path__, "granular."):
        try:
            importlib.import_module(m.name)
        except ImportError:
            pass
    for _ in range(2):
        assert granular.overlap(cube, [0, 0, 0], ID, cube, [0.9, 0, 0], ID).volume == pytest.approx(0.1, rel=1e-12)
    import granular.geometry as geometry

    assert granular.overlap is geometry.overlap and granular.overlap_many is geometry.overlap_many


# --------------------------------------------------------------------------- overlap_many
@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_many_equals_single_bit_for_bit(kind, kw):
    s = shapes.create(kind, **kw)
    rng = np.random.default_rng(7)
    pa, qa, pb, qb = _poses(rng, 400, 0.35 * s.circumradius)
    many = granular.overlap_many(s, pa, qa, s, pb, qb)
    assert len(many) == 400 and many.volume.shape == (400,)
    hits = 0
    for k in range(400):
        one = granular.overlap(s, pa[k], qa[k], s, pb[k], qb[k])
        assert many.volume[k] == one.volume, k
        for name in ("gradient_translation_a", "gradient_translation_b", "gradient_rotation_a",
                     "gradient_rotation_b"):
            assert np.array_equal(getattr(many, name)[k], getattr(one, name)), (k, name)
        hits += one.volume > 0
    assert 20 < hits < 400          # both overlapping and separated pairs were tried
    row = many[3]
    assert isinstance(row, granular.OverlapResult) and row.volume == many.volume[3]


def test_many_unlike_shapes_and_broadcast_pose():
    a, b = shapes.create("cube"), shapes.create("octahedral", s=0.6)
    rng = np.random.default_rng(3)
    pb = rng.uniform(-1.0, 1.0, size=(200, 3))
    qb = random_quaternions(rng, 200)
    qa = random_quaternions(rng, 1)[0]
    many = granular.overlap_many(a, [0.1, 0.0, 0.0], qa, b, pb, qb)    # one A against 200 B's
    for k in range(0, 200, 7):
        one = granular.overlap(a, [0.1, 0.0, 0.0], qa, b, pb[k], qb[k])
        assert many.volume[k] == one.volume
        assert np.array_equal(many.gradient_rotation_b[k], one.gradient_rotation_b)


@pytest.mark.parametrize("kind,kw", SHAPES[:3], ids=IDS[:3])
def test_many_against_half_space_oracle(kind, kw):
    s = shapes.create(kind, **kw)
    rng = np.random.default_rng(11)
    pa, qa, pb, qb = _poses(rng, 60, 0.3 * s.circumradius)
    many = granular.overlap_many(s, pa, qa, s, pb, qb)
    for k in range(60):
        ref = scipy_volume(s, pa[k], qa[k], s, pb[k], qb[k])
        assert many.volume[k] == pytest.approx(ref, rel=1e-9, abs=1e-12 * s.volume), k


def test_many_gradient_against_finite_differences():
    s = shapes.create("tetrahedron")
    rng = np.random.default_rng(5)
    pa, qa, pb, qb = _poses(rng, 20, 0.25)
    many = granular.overlap_many(s, pa, qa, s, pb, qb)
    h = 1e-6
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        up = granular.overlap_many(s, pa, qa, s, pb + e, qb).volume
        dn = granular.overlap_many(s, pa, qa, s, pb - e, qb).volume
        fd = (up - dn) / (2 * h)
        ok = many.volume > 1e-3
        assert ok.sum() >= 5
        assert np.allclose(many.gradient_translation_b[ok, axis], fd[ok], rtol=1e-5, atol=1e-8)
        assert np.array_equal(many.gradient_translation_a, -many.gradient_translation_b)


def test_many_empty():
    c = shapes.create("cube")
    r = granular.overlap_many(c, np.zeros((0, 3)), np.zeros((0, 4)), c, np.zeros((0, 3)), np.zeros((0, 4)))
    assert r.volume.shape == (0,) and r.gradient_rotation_b.shape == (0, 3)


def test_many_refuses_bad_input():
    c = shapes.create("cube")
    q = np.tile(ID, (3, 1))
    p = np.zeros((3, 3))
    with pytest.raises(ValueError, match="positions_b"):
        granular.overlap_many(c, p, q, c, np.zeros((3, 2)), q)
    with pytest.raises(ValueError, match="same number of rows"):
        granular.overlap_many(c, p, q, c, np.zeros((4, 3)), np.tile(ID, (4, 1)))
    bad = q.copy()
    bad[2] = [2.0, 0, 0, 0]
    with pytest.raises(ValueError, match=r"quaternions_a.*row 2"):
        granular.overlap_many(c, p, bad, c, p, q)
    nan = p.copy()
    nan[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"positions_b is not finite in rows \[1\]"):
        granular.overlap_many(c, p, q, c, nan, q)
    with pytest.raises(TypeError, match="shape_b"):
        granular.overlap_many(c, p, q, shapes.create("sphere"), p, q)
