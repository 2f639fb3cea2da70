"""Exact gradient of the intersection volume, and the overlap-volume pair loop.

* ``∂V/∂t`` and ``∂V/∂ω`` against central differences (rotation ``q → exp(δω) ⊗ q``);
* force and angular-momentum balance of one pair;
* the pair-loop kernel (through :class:`OverlapVolume`) against a sum of
  :func:`granular.geometry.overlap` calls in a small triclinic periodic cell;
* forces, torques and virial against finite differences of ``U``.  Under the
  homogeneous deformation ``r → (I + ε) r``, ``h → (I + ε) h`` at fixed
  orientations every branch vector maps as ``d → (I + ε) d``, so
  ``δU = Σ_k ∂U/∂d_k · ε d_k = −Σ_k F_k · ε d_k = −Σ_ab W_ab ε_ab = −tr(Wᵀ ε)``
  with ``W = Σ F_k ⊗ d_k``.  (This equals ``−tr(W ε)`` only for symmetric ``ε``
  or ``W``; the test uses a general ``ε``.)
"""
from __future__ import annotations

import numpy as np
import pytest

from granular import shapes
from granular.kernels.rotation import random_quaternions
from granular.geometry import overlap
from granular.potentials.overlap_volume import OverlapVolume

SHAPES = [("cube", {}), ("tetrahedron", {}), ("octahedron", {}), ("dodecahedron", {}), ("icosahedron", {}),
          ("octahedral", {"s": 0.25}), ("octahedral", {"s": 0.5}), ("octahedral", {"s": 0.75})]
IDS = [k + "".join(f"-{a}{v}" for a, v in kw.items()) for k, kw in SHAPES]
H = 1e-6


def expmap(w):
    th = np.linalg.norm(w)
    if th == 0:
        return np.array([1.0, 0, 0, 0])
    return np.r_[np.cos(th / 2), np.sin(th / 2) * w / th]


def qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def overlapping_poses(shape_a, shape_b, n, rng, lo=1e-3, hi=0.5):
    out = []
    while len(out) < n:
        qa, qb = random_quaternions(rng, 2)
        ra = rng.normal(size=3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        rb = ra + u * rng.uniform(0, shape_a.circumradius + shape_b.circumradius)
        v = overlap(shape_a, ra, qa, shape_b, rb, qb).volume / min(shape_a.volume, shape_b.volume)
        if lo <= v <= hi:
            out.append((ra, qa, rb, qb))
    return out


def fd_gradients(sa, ra, qa, sb, rb, qb):
    """Central differences of V: translation of a and b, rotation of a and b."""
    def V(ra_, qa_, rb_, qb_):
        return overlap(sa, ra_, qa_, sb, rb_, qb_).volume

    g = np.zeros((4, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = H
        g[0, k] = (V(ra + e, qa, rb, qb) - V(ra - e, qa, rb, qb)) / (2 * H)
        g[1, k] = (V(ra, qa, rb + e, qb) - V(ra, qa, rb - e, qb)) / (2 * H)
        g[2, k] = (V(ra, qmul(expmap(e), qa), rb, qb) - V(ra, qmul(expmap(-e), qa), rb, qb)) / (2 * H)
        g[3, k] = (V(ra, qa, rb, qmul(expmap(e), qb)) - V(ra, qa, rb, qmul(expmap(-e), qb))) / (2 * H)
    return g


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_gradient_against_finite_differences(kind, kw):
    s = shapes.create(kind, **kw)
    rng = np.random.default_rng(31)
    for ra, qa, rb, qb in overlapping_poses(s, s, 8, rng):
        res = overlap(s, ra, qa, s, rb, qb)
        fd = fd_gradients(s, ra, qa, s, rb, qb)
        an = np.array([res.gradient_translation_a, res.gradient_translation_b,
                       res.gradient_rotation_a, res.gradient_rotation_b])
        scale = np.abs(an).max()
        assert np.abs(an - fd).max() <= 1e-6 * scale, (an, fd)


def test_gradient_unlike_shapes():
    rng = np.random.default_rng(8)
    sa = shapes.create("cube")
    sb = shapes.create("octahedral", s=0.75, volume=1.7)
    for ra, qa, rb, qb in overlapping_poses(sa, sb, 8, rng):
        res = overlap(sa, ra, qa, sb, rb, qb)
        fd = fd_gradients(sa, ra, qa, sb, rb, qb)
        an = np.array([res.gradient_translation_a, res.gradient_translation_b,
                       res.gradient_rotation_a, res.gradient_rotation_b])
        assert np.abs(an - fd).max() <= 1e-6 * np.abs(an).max()


@pytest.mark.parametrize("kind,kw", SHAPES, ids=IDS)
def test_force_and_angular_momentum_balance(kind, kw):
    s = shapes.create(kind, **kw)
    rng = np.random.default_rng(12)
    for ra, qa, rb, qb in overlapping_poses(s, s, 30, rng, lo=1e-6, hi=0.9):
        res = overlap(s, ra, qa, s, rb, qb)
        assert np.array_equal(res.gradient_translation_a, -res.gradient_translation_b)
        # total torque about the origin: Σ (∂V/∂ω_k + r_k × ∂V/∂r_k) = 0
        total = (res.gradient_rotation_a + res.gradient_rotation_b
                 + np.cross(ra, res.gradient_translation_a) + np.cross(rb, res.gradient_translation_b))
        scale = max(1.0, np.linalg.norm(ra), np.linalg.norm(rb)) * s.volume ** (2 / 3)
        assert np.abs(total).max() <= 1e-12 * scale


def test_known_gradient_of_aligned_cubes():
    c = shapes.create("cube")
    e = np.array([1.0, 0, 0, 0])
    res = overlap(c, np.zeros(3), e, c, [0.8, 0.3, 0.0], e)
    assert res.volume == pytest.approx(0.2 * 0.7)
    np.testing.assert_allclose(res.gradient_translation_b, [-0.7, -0.2, 0.0], atol=1e-14)


# ----------------------------------------------------------------------------------------
# pair loop in a periodic cell
# ----------------------------------------------------------------------------------------
def periodic_scene(seed=0):
    rng = np.random.default_rng(seed)
    sh = [shapes.create("cube"), shapes.create("octahedral", s=0.75, volume=1.3), shapes.create("tetrahedron")]
    n = 9
    species = np.arange(n) % 3
    L = 2.9
    h = L * np.array([[1.0, 0.12, -0.05], [0.0, 1.0, 0.08], [0.0, 0.0, 1.0]])
    pos = (h @ rng.random((n, 3)).T).T
    ori = random_quaternions(rng, n)
    pi, pj, ps = [], [], []
    for i in range(n):
        for j in range(i, n):
            for a in (-1, 0, 1):
                for b in (-1, 0, 1):
                    for c in (-1, 0, 1):
                        if i == j and (a, b, c) <= (0, 0, 0):
                            continue
                        pi.append(i)
                        pj.append(j)
                        ps.append((a, b, c))
    return sh, species, pos, ori, h, np.array(pi), np.array(pj), np.array(ps, dtype=float)


def reference_sum(sh, species, pos, ori, h, pi, pj, ps, Y):
    n = len(pos)
    e = 0.0
    f = np.zeros((n, 3))
    t = np.zeros((n, 3))
    w = np.zeros((3, 3))
    nc = 0
    for i, j, s in zip(pi, pj, ps):
        a, b = sh[species[i]], sh[species[j]]
        rj = pos[j] + h @ s
        res = overlap(a, pos[i], ori[i], b, rj, ori[j])
        if res.volume <= 0:
            continue
        vp = 0.5 * (a.volume + b.volume)
        e += 0.25 * Y * res.volume ** 2 / vp
        c = 0.5 * Y * res.volume / vp
        f[i] -= c * res.gradient_translation_a
        f[j] -= c * res.gradient_translation_b
        t[i] -= c * res.gradient_rotation_a
        t[j] -= c * res.gradient_rotation_b
        w += np.outer(-c * res.gradient_translation_b, rj - pos[i])
        nc += 1
    return e, f, t, w, nc


def test_pair_loop_matches_sum_of_overlaps():
    sh, species, pos, ori, h, pi, pj, ps = periodic_scene()
    Y = 3.0
    pot = OverlapVolume(modulus=Y).bind(sh, species)
    ev = pot.evaluate(pos, ori, h, pi, pj, ps)
    e, f, t, w, nc = reference_sum(sh, species, pos, ori, h, pi, pj, ps, Y)
    assert nc >= 5 and ev.n_contacts == nc
    assert ev.energy == pytest.approx(e, rel=1e-12)
    scale = np.abs(f).max()
    np.testing.assert_allclose(ev.forces, f, atol=1e-12 * scale)
    np.testing.assert_allclose(ev.torques, t, atol=1e-12 * scale)
    np.testing.assert_allclose(ev.virial, w, atol=1e-12 * np.abs(w).max())
    # Newton's third law and zero net torque about the origin over the whole cell
    np.testing.assert_allclose(ev.forces.sum(0), 0.0, atol=1e-13 * scale)
    ct = pot.contacts(pos, ori, h, pi, pj, ps)
    assert len(ct.i) == nc
    np.testing.assert_allclose(np.einsum("ka,kb->ab", ct.force, ct.branch), ev.virial, atol=1e-13 * scale)
    assert ev.contact_force_sum == pytest.approx(np.linalg.norm(ct.force, axis=1).sum(), rel=1e-13)
    assert (ct.overlap > 0).all()


def _energy(pot, pos, ori, h, pi, pj, ps):
    return pot.evaluate(pos, ori, h, pi, pj, ps).energy


def test_forces_torques_virial_against_finite_differences():
    sh, species, pos, ori, h, pi, pj, ps = periodic_scene(seed=3)
    pot = OverlapVolume(modulus=1.0).bind(sh, species)
    ev = pot.evaluate(pos, ori, h, pi, pj, ps)
    assert ev.n_contacts >= 5
    U = lambda p, o, hh: _energy(pot, p, o, hh, pi, pj, ps)  # noqa: E731
    scale = np.abs(ev.forces).max()
    for g in range(len(pos)):
        for k in range(3):
            e = np.zeros(3)
            e[k] = H
            dp = np.zeros_like(pos)
            dp[g] = e
            fd = -(U(pos + dp, ori, h) - U(pos - dp, ori, h)) / (2 * H)
            assert abs(fd - ev.forces[g, k]) <= 1e-6 * scale
            op, om = ori.copy(), ori.copy()
            op[g] = qmul(expmap(e), ori[g])
            om[g] = qmul(expmap(-e), ori[g])
            fd = -(U(pos, op, h) - U(pos, om, h)) / (2 * H)
            assert abs(fd - ev.torques[g, k]) <= 1e-6 * scale
    # homogeneous deformation r → (I+ε) r, h → (I+ε) h:  ∂U/∂ε_ab = −W_ab
    W = ev.virial
    for a in range(3):
        for b in range(3):
            eps = np.zeros((3, 3))
            eps[a, b] = H
            up = U(pos @ (np.eye(3) + eps).T, ori, (np.eye(3) + eps) @ h)
            um = U(pos @ (np.eye(3) - eps).T, ori, (np.eye(3) - eps) @ h)
            assert abs(-(up - um) / (2 * H) - W[a, b]) <= 1e-6 * np.abs(W).max()
    # a general (non-symmetric) ε: δU = −tr(Wᵀ ε)
    rng = np.random.default_rng(0)
    eps = rng.normal(size=(3, 3)) * H
    du = U(pos @ (np.eye(3) + eps).T, ori, (np.eye(3) + eps) @ h) - U(pos @ (np.eye(3) - eps).T, ori,
                                                                        (np.eye(3) - eps) @ h)
    assert du / 2 == pytest.approx(-np.trace(W.T @ eps), rel=1e-5)


def test_potential_plugin_contract():
    pot = OverlapVolume()
    assert pot.params.modulus == 1.0
    with pytest.raises(Exception):
        OverlapVolume(modulus=0.0)
    c = shapes.create("cube")
    assert pot.supports(c) and not pot.supports(shapes.create("sphere"))
    assert pot.interaction_radius(c) == pytest.approx(c.circumradius)
    with pytest.raises(ValueError):
        pot.bind([shapes.create("sphere")], np.zeros(2, int))
    bound = pot.bind([c], np.zeros(2, int))
    assert bound.stiffness_scale() == pytest.approx(0.5)
    ev = bound.evaluate(np.array([[0, 0, 0], [3.0, 0, 0]]), np.tile([1.0, 0, 0, 0], (2, 1)), np.eye(3) * 10,
                      np.array([0]), np.array([1]), np.zeros((1, 3)))
    assert ev.energy == 0.0 and ev.n_contacts == 0 and ev.torques.shape == (2, 3)
