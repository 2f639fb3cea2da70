"""Intersection volume of two convex polyhedra against independent references.

References: scipy's ``HalfspaceIntersection`` + ``ConvexHull`` (interior point =
Chebyshev centre by ``linprog``), manifold3d's mesh boolean (float64 meshes),
and closed forms for the degenerate families.
"""
from __future__ import annotations

import numpy as np
import pytest

from granular import shapes
from granular.kernels import clip
from granular.kernels.rotation import quat_to_matrix_np, random_quaternions
from granular.geometry import overlap, packed

SHAPES = [("cube", {}), ("tetrahedron", {}), ("octahedron", {}), ("dodecahedron", {}), ("icosahedron", {}),
          ("octahedral", {"s": 0.25}), ("octahedral", {"s": 0.5}), ("octahedral", {"s": 0.75})]
IDS = [k + "".join(f"-{a}{v}" for a, v in kw.items()) for k, kw in SHAPES]
ID = np.array([1.0, 0.0, 0.0, 0.0])


def make(kind, **kw):
    return shapes.create(kind, **kw)


def axis_angle(axis, angle):
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    return np.r_[np.cos(0.5 * angle), np.sin(0.5 * angle) * axis]


def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def rotation_taking(u, v):
    """A unit quaternion rotating unit vector ``u`` onto ``v``."""
    u, v = np.asarray(u, float), np.asarray(v, float)
    c = float(u @ v)
    if c < -1 + 1e-12:
        p = np.cross(u, [1.0, 0, 0])
        if np.linalg.norm(p) < 1e-6:
            p = np.cross(u, [0, 1.0, 0])
        return axis_angle(p, np.pi)
    w = np.cross(u, v)
    q = np.r_[1.0 + c, w]
    return q / np.linalg.norm(q)


def planes(shape, r, q):
    R = quat_to_matrix_np(q)
    n = shape.face_normals @ R.T
    return n, shape.face_offsets + n @ r


def scipy_volume(sa, ra, qa, sb, rb, qb):
    """Reference ``|A ∩ B|`` (0 when the intersection has no interior)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    na, da = planes(sa, np.asarray(ra, float), qa)
    nb, db = planes(sb, np.asarray(rb, float), qb)
    n, d = np.vstack([na, nb]), np.r_[da, db]
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.hstack([n, np.ones((len(n), 1))]), b_ub=d,
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if res.status != 0 or res.x[3] <= 1e-13:
        return 0.0
    c = res.x[:3]
    hs = HalfspaceIntersection(np.hstack([n, -(d - n @ c)[:, None]]), np.zeros(3))
    return float(ConvexHull(hs.intersections).volume)


def manifold_volume(sa, ra, qa, sb, rb, qb):
    import manifold3d as m3d

    def mesh(s, r, q):
        v = np.ascontiguousarray(s.vertices @ quat_to_matrix_np(q).T + r, dtype=np.float64)
        tris = np.array([[f[0], f[k], f[k + 1]] for f in s.faces for k in range(1, len(f) - 1)], dtype=np.uint64)
        return m3d.Manifold(m3d.Mesh64(vert_properties=v, tri_verts=tris))

    return float((mesh(sa, ra, qa) ^ mesh(sb, rb, qb)).volume())


def vol(sa, ra, qa, sb, rb, qb):
    res = overlap(sa, ra, qa, sb, rb, qb)
    for g in (res.gradient_translation_b, res.gradient_rotation_a, res.gradient_rotation_b):
        assert np.isfinite(g).all()
    assert np.isfinite(res.volume)
    return res.volume


def random_pairs(shape, n, rng, lo=1e-6, hi=0.5):
    """``n`` random poses ``(q_a, q_b, d)`` with ``V/V_p`` log-uniform in ``[lo, hi]``."""
    out = []
    while len(out) < n:
        target = np.exp(rng.uniform(np.log(lo), np.log(hi)))
        qa, qb = random_quaternions(rng, 2)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        f = lambda r: vol(shape, np.zeros(3), qa, shape, u * r, qb) / shape.volume  # noqa: E731
        a, b = 0.0, 2.0 * shape.circumradius
        if f(a) < target:
            continue
        for _ in range(45):
            m = 0.5 * (a + b)
            if f(m) > target:
                a = m
            else:
                b = m
        out.append((qa, qb, u * a))
    return out


# ----------------------------------------------------------------------------------------
# packing
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_packed_graph_is_three_regular_closed_surface(kind, kw):
    s = make(kind, **kw)
    p = packed(s)
    g, nb, lab = p["gvmap"], p["gnbr"], p["gflab"]
    ng = len(g)
    # every directed edge has its reverse, and every vertex has degree 3
    for v in range(ng):
        for k in range(3):
            u = nb[v, k]
            assert u != v and v in nb[u]
    # faces traced by the walk rule carry one label each; Euler characteristic 2
    seen = np.zeros((ng, 3), bool)
    nfaces = 0
    for v0 in range(ng):
        for p0 in range(3):
            if seen[v0, p0]:
                continue
            nfaces += 1
            vc, pc = v0, p0
            while not seen[vc, pc]:
                seen[vc, pc] = True
                assert lab[vc, pc] == lab[v0, p0]
                vn = nb[vc, pc]
                k = list(nb[vn]).index(vc)
                vc, pc = vn, (k + 1) % 3
    assert nfaces == len(s.faces)
    assert ng - 3 * ng // 2 + nfaces == 2
    # degree-4 vertices were split into coincident copies
    if kind == "octahedron" or kw.get("s") == 0.5:
        assert ng == 2 * len(s.vertices)


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_identical_coincident_grains(kind, kw):
    s = make(kind, **kw)
    rng = np.random.default_rng(7)
    for q in random_quaternions(rng, 20):
        r = rng.normal(size=3)
        res = overlap(s, r, q, s, r, q)
        assert res.volume == pytest.approx(s.volume, rel=1e-13)
        for g in (res.gradient_translation_b, res.gradient_rotation_a, res.gradient_rotation_b):
            assert np.isfinite(g).all() and np.abs(g).max() < 10.0


# ----------------------------------------------------------------------------------------
# random pairs against scipy
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_random_pairs_against_scipy(kind, kw):
    s = make(kind, **kw)
    rng = np.random.default_rng(hash(IDS[SHAPES.index((kind, kw))]) % 2 ** 32)
    worst = 0.0
    for qa, qb, d in random_pairs(s, 250, rng):
        v = vol(s, np.zeros(3), qa, s, d, qb)
        ref = scipy_volume(s, np.zeros(3), qa, s, d, qb)
        worst = max(worst, abs(v - ref) / ref)
    assert worst <= 1e-10


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_random_distances_against_scipy(kind, kw):
    """Uniform distances, so non-overlapping, separated-by-edge and tiny overlaps appear too."""
    s = make(kind, **kw)
    rng = np.random.default_rng(11)
    for _ in range(120):
        qa, qb = random_quaternions(rng, 2)
        u = rng.normal(size=3)
        d = u / np.linalg.norm(u) * rng.uniform(0, 2 * s.circumradius)
        v = vol(s, np.zeros(3), qa, s, d, qb)
        ref = scipy_volume(s, np.zeros(3), qa, s, d, qb)
        assert v >= 0.0
        assert abs(v - ref) <= 1e-10 * max(ref, 1e-6 * s.volume)


def test_unlike_shapes_against_scipy():
    rng = np.random.default_rng(5)
    for (ka, kwa), (kb, kwb) in [(SHAPES[0], SHAPES[1]), (SHAPES[2], SHAPES[7]), (SHAPES[3], SHAPES[4])]:
        sa = make(ka, **kwa)
        sb = make(kb, volume=2.0, **kwb)
        for _ in range(60):
            qa, qb = random_quaternions(rng, 2)
            u = rng.normal(size=3)
            d = u / np.linalg.norm(u) * rng.uniform(0, sa.circumradius + sb.circumradius)
            v = vol(sa, np.zeros(3), qa, sb, d, qb)
            ref = scipy_volume(sa, np.zeros(3), qa, sb, d, qb)
            assert abs(v - ref) <= 1e-10 * max(ref, 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_many_random_pairs_against_scipy(kind, kw):
    s = make(kind, **kw)
    rng = np.random.default_rng(99)
    worst = 0.0
    for qa, qb, d in random_pairs(s, 2000, rng, lo=1e-8, hi=0.9):
        ref = scipy_volume(s, np.zeros(3), qa, s, d, qb)
        worst = max(worst, abs(vol(s, np.zeros(3), qa, s, d, qb) - ref) / ref)
    assert worst <= 1e-10


@pytest.mark.parametrize("kind,kw", [SHAPES[0], SHAPES[2], SHAPES[4], SHAPES[7]], ids=[IDS[0], IDS[2], IDS[4], IDS[7]])
def test_random_pairs_against_manifold3d(kind, kw):
    s = make(kind, **kw)
    rng = np.random.default_rng(3)
    for qa, qb, d in random_pairs(s, 40, rng, lo=1e-3, hi=0.5):
        v = vol(s, np.zeros(3), qa, s, d, qb)
        ref = manifold_volume(s, np.zeros(3), qa, s, d, qb)
        assert abs(v - ref) <= 1e-9 * ref


# ----------------------------------------------------------------------------------------
# degenerate contacts
# ----------------------------------------------------------------------------------------
def test_aligned_face_to_face_cubes():
    c = make("cube")
    rng = np.random.default_rng(1)
    for depth in [0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3, 0.1, 0.5, 1.0]:
        for lat in [(0, 0), (0.3, 0), (0.25, -0.4), (1.0, 0.0), (0.999999, 0.5)]:
            d = np.array([1.0 - depth, *lat])
            expect = depth * max(0.0, 1 - abs(lat[0])) * max(0.0, 1 - abs(lat[1]))
            assert vol(c, np.zeros(3), ID, c, d, ID) == pytest.approx(expect, rel=1e-12, abs=1e-15)
    # the same, arbitrarily oriented as a pair
    for q in random_quaternions(rng, 30):
        R = quat_to_matrix_np(q)
        r = rng.normal(size=3)
        d = R @ np.array([0.9, 0.2, -0.1])
        assert vol(c, r, q, c, r + d, q) == pytest.approx(0.1 * 0.8 * 0.9, rel=1e-12)


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_face_to_face_any_shape(kind, kw):
    """B's face g anti-parallel and coplanar-shifted onto A's face f, random twist."""
    s = make(kind, **kw)
    rng = np.random.default_rng(17)
    for _ in range(12):
        qa = random_quaternions(rng, 1)[0]
        f, g = rng.integers(len(s.faces)), rng.integers(len(s.faces))
        Ra = quat_to_matrix_np(qa)
        nf = Ra @ s.face_normals[f]
        q1 = rotation_taking(s.face_normals[g], -nf)
        qb = qmul(axis_angle(nf, rng.uniform(0, 2 * np.pi)), q1)
        for depth in [0.0, 1e-9, 1e-4, 0.02]:
            lateral = rng.normal(size=3) * 0.05
            lateral -= (lateral @ nf) * nf
            d = nf * (s.face_offsets[f] + s.face_offsets[g] - depth) + lateral
            v = vol(s, np.zeros(3), qa, s, d, qb)
            ref = scipy_volume(s, np.zeros(3), qa, s, d, qb)
            assert abs(v - ref) <= 1e-10 * max(ref, 1e-9) + 1e-15
            if depth == 0.0:
                assert abs(v) <= 1e-14


def test_coplanar_tops():
    c = make("cube")
    for dx in [0.0, 0.3, 0.7, 0.999, 1.0]:
        d = np.array([dx, 0.0, 0.0])
        assert vol(c, np.zeros(3), ID, c, d, ID) == pytest.approx(1.0 - dx, rel=1e-13, abs=1e-15)
    # stacked cuboctahedra sharing square faces' planes
    s = make("octahedral", s=0.5)
    for dx in [0.0, 0.1, 0.4]:
        ref = scipy_volume(s, np.zeros(3), ID, s, [dx, 0, 0], ID)
        assert vol(s, np.zeros(3), ID, s, [dx, 0, 0], ID) == pytest.approx(ref, rel=1e-11)


def test_edge_on_face():
    c = make("cube")
    q45 = axis_angle([0, 0, 1], np.pi / 4)
    half_diag = np.sqrt(0.5)
    for depth in [0.0, 1e-12, 1e-8, 1e-4, 0.01, 0.2]:
        d = np.array([0.5 + half_diag - depth, 0.0, 0.0])
        # triangular prism of the 90° wedge, length 1 along z (end faces coplanar)
        assert vol(c, np.zeros(3), ID, c, d, q45) == pytest.approx(depth ** 2, rel=1e-9, abs=1e-16)
    # edge lying exactly on the face, shifted sideways: still zero
    for lat in [0.0, 0.3, 0.5]:
        d = np.array([0.5 + half_diag, lat, 0.2])
        assert abs(vol(c, np.zeros(3), ID, c, d, q45)) <= 1e-15


def test_vertex_on_vertex():
    c = make("cube")
    for depth in [0.0, 1e-10, 1e-5, 1e-2, 0.3]:
        d = np.full(3, 1.0 - depth)
        assert vol(c, np.zeros(3), ID, c, d, ID) == pytest.approx(depth ** 3, rel=1e-9, abs=1e-16)
    # tetrahedra tip to tip along a 3-fold axis
    t = make("tetrahedron")
    v = t.vertices[0]
    u = v / np.linalg.norm(v)
    q = rotation_taking(u, -u)
    for depth in [0.0, 1e-6, 1e-3, 0.1]:
        d = u * (2 * np.linalg.norm(v) - depth)
        ref = scipy_volume(t, np.zeros(3), ID, t, d, q)
        assert vol(t, np.zeros(3), ID, t, d, q) == pytest.approx(ref, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_one_grain_deep_inside_another(kind, kw):
    small = make(kind, **kw)
    big = make(kind, volume=100.0, **kw)
    rng = np.random.default_rng(2)
    for qa, qb in random_quaternions(rng, 20).reshape(10, 2, 4):
        r = rng.normal(size=3) * 0.05
        for a, b in [(small, big), (big, small)]:
            res = overlap(a, np.zeros(3), qa, b, r, qb)
            assert res.volume == pytest.approx(small.volume, rel=1e-12)
            # the small grain moves freely inside: zero gradient
            for g in (res.gradient_translation_b, res.gradient_rotation_a, res.gradient_rotation_b):
                assert np.abs(g).max() <= 1e-12


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_separated_and_touching(kind, kw):
    s = make(kind, **kw)
    rng = np.random.default_rng(4)
    # beyond the bounding spheres, and just separated along a face normal
    for q in random_quaternions(rng, 5):
        assert vol(s, np.zeros(3), q, s, [2.01 * s.circumradius, 0, 0], q) == 0.0
    n = s.face_normals[0]
    for gap in [1e-3, 1e-12, 0.0]:
        q1 = rotation_taking(n, -n)
        d = n * (2 * s.face_offsets[0] + gap)
        # the reflected face sits flush (gap 0: exactly touching)
        assert vol(s, np.zeros(3), ID, s, d, qmul(axis_angle(n, 0.3), q1)) <= 1e-15


def test_tiny_rotations_of_coplanar_contacts():
    """1000+ near-coplanar face contacts, rotations of 1e-16 … 1e-6 rad."""
    c = make("cube")
    t = make("tetrahedron")
    rng = np.random.default_rng(23)
    worst = 0.0
    count = 0
    for k in range(1100):
        ang = 10.0 ** rng.uniform(-16, -6)
        axis = rng.normal(size=3)
        dq = axis_angle(axis, ang)
        if k % 2 == 0:
            s, qa = c, ID
            d = np.array([0.9, rng.uniform(-0.5, 0.5), rng.choice([0.0, rng.uniform(-0.5, 0.5)])])
            qb = dq
        else:
            s, qa = t, ID
            n = t.face_normals[0]
            q1 = qmul(axis_angle(n, rng.uniform(0, 2 * np.pi)), rotation_taking(n, -n))
            qb = qmul(dq, q1)
            d = n * (2 * t.face_offsets[0] - 0.05)
        v = vol(s, np.zeros(3), qa, s, d, qb)
        ref = scipy_volume(s, np.zeros(3), qa, s, d, qb)
        worst = max(worst, abs(v - ref) / ref)
        count += 1
    assert count >= 1000
    assert worst <= 1e-10


def test_no_nan_at_exact_degeneracies_in_pair_loop():
    """Touching, coincident and nested grains through the pair-loop kernel."""
    c = make("cube")
    sp = clip.pack_species([packed(c)])
    pos = np.array([[0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0], [0, 0, 0], [2.0, 1.0, 1.0]])
    ori = np.tile(ID, (5, 1))
    pi = np.array([0, 1, 0, 1, 0, 2], dtype=np.int64)
    pj = np.array([1, 2, 3, 4, 2, 4], dtype=np.int64)
    out = clip.overlap_pair_loop(sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"],
                                 sp["gvmap"], sp["gnbr"], sp["gflab"], np.array([1.0]), np.array([c.circumradius]),
                                 np.zeros(5, np.int64), pos, ori, np.eye(3) * 10, pi, pj,
                                 np.zeros((6, 3)), 1.0)
    e, f, tq, w, nc, fs, pv, pf, nover, stiff, bulk = out
    assert np.isfinite(stiff).all() and bulk >= 0.0
    assert nover == 0 and nc == 1
    assert e == pytest.approx(0.25)
    assert np.isfinite(f).all() and np.isfinite(tq).all() and np.isfinite(w).all()
    assert pv.tolist() == [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]


def test_overlap_validation():
    c = make("cube")
    with pytest.raises(TypeError):
        overlap(make("sphere"), np.zeros(3), ID, c, np.zeros(3), ID)
    with pytest.raises(ValueError, match="unit quaternion"):
        overlap(c, np.zeros(3), [2.0, 0, 0, 0], c, np.zeros(3), ID)
    with pytest.raises(ValueError, match="not finite"):
        overlap(c, [np.nan, 0, 0], ID, c, np.zeros(3), ID)
    with pytest.raises(ValueError, match="shape"):
        overlap(c, np.zeros(2), ID, c, np.zeros(3), ID)
    # within 1e-6 of unit: normalized
    assert overlap(c, np.zeros(3), ID * (1 + 1e-9), c, np.zeros(3), ID).volume == pytest.approx(1.0)
