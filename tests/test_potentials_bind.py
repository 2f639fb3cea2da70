"""Potentials bound once: immutable evaluators, declared shape protocols, one shared pair loop."""
from __future__ import annotations

import numpy as np
import pytest

from granular import registry
from granular._numba import jit
from granular.broadphase.brute import BruteForce
from granular.enthalpy import EnthalpyProblem
from granular.kernels.pairs import radial_contacts, radial_pairs
from granular.kernels.rotation import random_quaternions
from granular.kernels.spheres import harmonic_contacts, harmonic_law, harmonic_pairs
from granular.geometry import is_polyhedron, overlap
from granular.potentials.base import BoundPotential, Polyhedral, Potential, Spherical, bound
from granular.state import State


def _spheres(seed=0, n=12, density=0.7):
    rng = np.random.default_rng(seed)
    shapes = [registry.create("shapes", {"kind": "sphere", "diameter": 1.0}),
              registry.create("shapes", {"kind": "sphere", "diameter": 1.4})]
    species = np.arange(n) % 2
    vol = sum(shapes[s].volume for s in species)
    L = (vol / density) ** (1 / 3)
    a = rng.normal(size=(3, 3))
    h = L * (np.eye(3) + 0.05 * (a + a.T))
    return State(h, rng.random((n, 3)), None, species, shapes)


def _cubes(seed=0, n=8, density=0.45):
    rng = np.random.default_rng(seed)
    shape = registry.create("shapes", {"kind": "cube"})
    L = (n * shape.volume / density) ** (1 / 3)
    return State(np.eye(3) * L, rng.random((n, 3)), random_quaternions(rng, n), np.zeros(n, dtype=int),
                 [shape])


SCENES = {"harmonic": _spheres, "overlap-volume": _cubes}


# ----------------------------------------------------------------------------- bind
@pytest.mark.parametrize("kind", sorted(SCENES))
def test_bind_returns_an_immutable_evaluator(kind):
    st = SCENES[kind]()
    pot = registry.create("potentials", {"kind": kind})
    before = dict(vars(pot))
    ev = pot.bind(st.shapes, st.species)
    assert isinstance(ev, BoundPotential)
    assert vars(pot) == before, "binding must not mutate the potential"
    assert ev.potential is pot
    assert ev.shapes == tuple(st.shapes)
    np.testing.assert_array_equal(ev.species, st.species)
    expected = np.array([pot.interaction_radius(s) for s in st.shapes])[st.species]
    np.testing.assert_array_equal(ev.interaction_radii, expected)
    # every array it holds is read-only, and no attribute can be set or deleted
    arrays = [v for v in vars(ev).values() if isinstance(v, np.ndarray)]
    arrays += [a for v in vars(ev).values() if isinstance(v, tuple) for a in v if isinstance(a, np.ndarray)]
    assert len(arrays) >= 2
    for a in arrays:
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a.flat[0] = 0
    with pytest.raises(AttributeError):
        ev.species = np.zeros(3)
    with pytest.raises(AttributeError):
        ev.anything = 1
    with pytest.raises(AttributeError):
        del ev.potential
    # the caller's species array is copied, not frozen in place
    assert st.species.flags.writeable


def test_potentials_have_no_prepare():
    for kind in registry.available("potentials"):
        cls = registry.load("potentials", kind)
        assert issubclass(cls, Potential) and issubclass(cls.Bound, BoundPotential)
        assert not hasattr(cls, "prepare"), f"{kind} still mutates itself in prepare()"
        assert not hasattr(cls, "evaluate"), f"{kind}: evaluate belongs to the bound evaluator"


@pytest.mark.parametrize("kind", sorted(SCENES))
def test_bind_refuses_bad_species_and_shapes(kind):
    st = SCENES[kind]()
    pot = registry.create("potentials", {"kind": kind})
    with pytest.raises(ValueError):
        pot.bind(st.shapes, np.full(3, len(st.shapes)))
    with pytest.raises(ValueError):
        pot.bind(st.shapes, np.zeros((2, 2), dtype=int))
    other = {"harmonic": {"kind": "cube"}, "overlap-volume": {"kind": "sphere"}}[kind]
    with pytest.raises(ValueError):
        pot.bind([registry.create("shapes", other)], np.zeros(2, dtype=int))


@pytest.mark.parametrize("kind", sorted(SCENES))
def test_enthalpy_problem_takes_a_bound_or_an_unbound_potential(kind):
    st = SCENES[kind]()
    pot = registry.create("potentials", {"kind": kind})
    ev = pot.bind(st.shapes, st.species)

    def problem(p):
        return EnthalpyProblem(st, p, registry.create("broadphases", {"kind": "cell-list"}),
                               registry.create("cells", {"kind": "variable"}), 1e-3)

    a, b = problem(pot), problem(ev)
    assert b.potential is ev
    assert isinstance(a.potential, BoundPotential) and a.potential is not ev
    va, ga = a.value_and_gradient(a.x0)
    vb, gb = b.value_and_gradient(b.x0)
    assert va == vb and np.array_equal(ga, gb)
    assert np.array_equal(a.preconditioner(a.x0), b.preconditioner(b.x0))
    # an evaluator bound for other species is refused, not silently used
    wrong = pot.bind(st.shapes, np.zeros(st.n_grains + 1, dtype=int))
    with pytest.raises(ValueError, match="bound for other"):
        problem(wrong)
    with pytest.raises(TypeError):
        bound(object(), st.shapes, st.species)


# ----------------------------------------------------------------------------- shape protocols
class _DuckCube:
    """A cube that is no Shape subclass: it only declares the polyhedral data."""

    has_orientation = True
    kind = "duck-cube"

    def __init__(self):
        c = registry.create("shapes", {"kind": "cube"})
        self.vertices, self.faces = c.vertices, c.faces
        self.face_normals, self.face_offsets = c.face_normals, c.face_offsets
        self.volume, self.circumradius = c.volume, c.circumradius


class _DuckSphere:
    has_orientation = False
    kind = "duck-sphere"
    diameter = 1.2


def test_shapes_satisfy_the_declared_protocols():
    cube = registry.create("shapes", {"kind": "cube"})
    sphere = registry.create("shapes", {"kind": "sphere"})
    assert isinstance(cube, Polyhedral) and is_polyhedron(cube)
    assert not isinstance(sphere, Polyhedral) and not is_polyhedron(sphere)
    assert isinstance(sphere, Spherical) and not isinstance(cube, Spherical)
    ov = registry.create("potentials", {"kind": "overlap-volume"})
    hs = registry.create("potentials", {"kind": "harmonic"})
    assert ov.supports(_DuckCube()) and not ov.supports(_DuckSphere())
    assert hs.supports(_DuckSphere()) and not hs.supports(_DuckCube())
    # the duck cube overlaps like the registered one
    q = [1.0, 0, 0, 0]
    assert overlap(_DuckCube(), [0, 0, 0], q, cube, [0.9, 0, 0], q).volume == pytest.approx(0.1, rel=1e-12)
    ev = hs.bind([_DuckSphere()], np.zeros(2, dtype=int))
    np.testing.assert_array_equal(ev.interaction_radii, [0.6, 0.6])


# ----------------------------------------------------------------------------- one pair loop, many laws
@jit(inline=True)
def hertz_law(r, sigma, epsilon):
    """``E = ε (1 − r/σ)^{5/2}`` (Hertzian spheres): ``(E, −dE/dr, d²E/dr²)``."""
    ov = 1.0 - r / sigma
    s = np.sqrt(ov)
    return epsilon * ov * ov * s, 2.5 * epsilon * ov * s / sigma, 3.75 * epsilon * s / (sigma * sigma)


def _radial(law, params, st, pl, h=None, pos=None):
    h = st.cell if h is None else h
    pos = st.fractional @ h.T if pos is None else pos
    d = np.array([s.diameter for s in st.shapes])[st.species]
    f = np.zeros((st.n_grains, 3))
    w = np.zeros((3, 3))
    k = np.zeros(st.n_grains)
    e, nc, fsum, bulk = radial_pairs(law, params, pos, d, h, pl.i, pl.j, pl.shift, f, w, k)
    return e, nc, fsum, bulk, f, w, k


def test_harmonic_kernel_is_the_shared_loop_of_its_law():
    st = _spheres(seed=4)
    d = np.array([s.diameter for s in st.shapes])[st.species]
    pl = BruteForce().pairs(st.fractional, st.cell, 0.5 * d, 0.0)
    f = np.zeros((st.n_grains, 3))
    w = np.zeros((3, 3))
    k = np.zeros(st.n_grains)
    out = harmonic_pairs(st.positions, d, st.cell, pl.i, pl.j, pl.shift, 1.7, f, w, k)
    e, nc, fsum, bulk, f2, w2, k2 = _radial(harmonic_law, 1.7, st, pl)
    assert out[1] > 5
    assert (e, nc, fsum, bulk) == tuple(out)
    assert np.array_equal(f, f2) and np.array_equal(w, w2) and np.array_equal(k, k2)
    c1 = harmonic_contacts(st.positions, d, st.cell, pl.i, pl.j, pl.shift, 1.7)
    c2 = radial_contacts(harmonic_law, 1.7, st.positions, d, st.cell, pl.i, pl.j, pl.shift)
    for a, b in zip(c1, c2):
        assert np.array_equal(a, b)


def test_hertz_law_written_once_has_exact_forces_virial_and_stiffness():
    """A new radial law is one small jitted function; the shared loop gives its exact derivatives."""
    st = _spheres(seed=2, density=0.75)
    d = np.array([s.diameter for s in st.shapes])[st.species]
    pl = BruteForce().pairs(st.fractional, st.cell, 0.5 * d, 0.2)  # margin: list valid under the steps
    eps = 2.0
    e, nc, fsum, bulk, f, w, k = _radial(hertz_law, eps, st, pl)
    assert nc >= 8 and e > 0
    assert np.max(np.abs(f.sum(axis=0))) <= 1e-12 * np.abs(f).sum()
    step = 1e-6
    pos = st.positions

    def energy(p=pos, h=st.cell):
        return _radial(hertz_law, eps, st, pl, h=h, pos=p)[0]

    # forces = -∂U/∂r by central differences of every coordinate
    fd = np.empty_like(pos)
    for g in range(st.n_grains):
        for a in range(3):
            dp = np.zeros_like(pos)
            dp[g, a] = step
            fd[g, a] = -(energy(p=pos + dp) - energy(p=pos - dp)) / (2 * step)
    scale = np.abs(f).max()
    assert np.max(np.abs(fd - f)) <= 1e-6 * scale
    # virial = -∂U/∂ε under the affine deformation r → (1 + ε) r, h → (1 + ε) h
    fdw = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            de = np.zeros((3, 3))
            de[a, b] = step
            up, dn = np.eye(3) + de, np.eye(3) - de
            fdw[a, b] = -(energy(p=pos @ up.T, h=up @ st.cell) - energy(p=pos @ dn.T, h=dn @ st.cell)) / (2 * step)
    assert np.max(np.abs(fdw - w)) <= 1e-6 * np.abs(w).max()
    # the law's own derivatives: -dE/dr and d²E/dr² (the stiffness the preconditioner reads)
    for r in (0.7, 0.95, 1.15):
        E0, F0, K0 = hertz_law(r, 1.2, eps)
        Ep, Fp, _ = hertz_law(r + step, 1.2, eps)
        Em, Fm, _ = hertz_law(r - step, 1.2, eps)
        assert F0 == pytest.approx(-(Ep - Em) / (2 * step), rel=1e-7)
        assert K0 == pytest.approx(-(Fp - Fm) / (2 * step), rel=1e-7)
    # per-contact data through the same law
    m, cf, cb, cdep = radial_contacts(hertz_law, eps, pos, d, st.cell, pl.i, pl.j, pl.shift)
    assert int(m.sum()) == nc
    np.testing.assert_allclose(np.einsum("ki,kj->ij", cf[m], cb[m]), w, rtol=1e-12, atol=1e-15 * np.abs(w).max())
    assert np.all(cdep[m] > 0)
