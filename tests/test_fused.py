"""The fused evaluation path: the numba kernels that replaced NumPy glue give the same numbers.

* the harmonic spheres' one-call evaluation (``r = h s``, pair loop, ``−hᵀ F``) against the
  potential's generic path (NumPy products around the pair kernel);
* the parallel sphere pair loop against the serial one, bit for bit, on 1 and 2 threads
  (self-image pairs and pairs out of contact included), and a whole jam on 1 and 2 threads;
* the variable cell's 3×3 kernels against the NumPy expressions they replace.

Bit-equality with NumPy holds where BLAS computes a product of inner dimension 3 as the FMA
chain the kernels use (OpenBLAS on x86-64 with FMA3); elsewhere these tests check agreement
to rounding (:func:`blas_is_fma_chain` decides).
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

from granular import registry
from granular._numba import threads
from granular.broadphase.brute import BruteForce
from granular.cells.metric import VariableCell, _COLS, _EYE, _ROWS, _WEIGHTS
from granular.kernels import cell3, pairs as kpairs
from granular.kernels.fixed import eigvalsh3
from granular.kernels.lattice import to_cartesian
from granular.kernels.spheres import harmonic_lattice, harmonic_lattice_parallel
from granular.potentials.base import BoundPotential
from granular.shapes.sphere import Sphere

two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2,
                                 reason="numba's pool has one thread on this machine")


def blas_is_fma_chain() -> bool:
    """Whether NumPy's 3-inner-dimension products are ``fma(a₂b₂, fma(a₁b₁, a₀b₀))`` here."""
    rng = np.random.default_rng(0)
    s = rng.standard_normal((64, 3))
    h = rng.standard_normal((3, 3))
    return np.array_equal(s @ h.T, _fma_rows(s, h)) and np.array_equal(h @ h.T, cell3.mm3(h, h.T.copy()))


@numba.njit
def _to_cartesian(s, h, out):
    to_cartesian(s, h, out)


def _fma_rows(s, h):
    out = np.empty_like(s)
    _to_cartesian(s, h, out)
    return out


def _same(a, b, exact):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if exact:
        assert a.tobytes() == b.tobytes()
    else:
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15 * max(1.0, float(np.abs(b).max(initial=0))))


def _dense_spheres(n=900, seed=3, phi=0.7):
    """Bidisperse spheres in a sheared triclinic cell, dense: many pairs, about half touching."""
    rng = np.random.default_rng(seed)
    diam = np.where(np.arange(n) < n // 2, 1.0, 1.4)
    side = (np.pi / 6 * np.sum(diam ** 3) / phi) ** (1 / 3)
    h = side * np.array([[1.0, 0.07, -0.03], [0.07, 0.96, 0.05], [-0.03, 0.05, 1.04]])
    s = rng.random((n, 3))
    shapes = [Sphere(diameter=1.0), Sphere(diameter=1.4)]
    species = (diam == 1.4).astype(np.int64)
    pot = registry.create("potentials", {"kind": "harmonic", "epsilon": 1.3}).bind(shapes, species)
    pl = BruteForce().pairs(s, h, 0.5 * diam, 0.3)
    return s, h, pot, pl


def test_sphere_evaluation_in_one_call_is_the_generic_path():
    s, h, pot, pl = _dense_spheres(n=300)
    exact = blas_is_fma_chain()
    G1, G2 = np.empty_like(s), np.empty_like(s)
    fused = pot.evaluate_lattice(s, None, h, pl.i, pl.j, pl.shift, G1)
    generic = BoundPotential.evaluate_lattice(pot, s, None, h, pl.i, pl.j, pl.shift, G2)
    assert 100 < fused.n_contacts < len(pl) and fused.n_contacts == generic.n_contacts
    _same(G1, G2, exact)
    for name in ("forces", "virial", "grain_stiffness"):
        _same(getattr(fused, name), getattr(generic, name), exact)
    for name in ("energy", "contact_force_sum", "bulk_stiffness"):
        _same(getattr(fused, name), getattr(generic, name), exact)


def _parallel(s, h, pot, pl):
    G = np.empty_like(s)
    ptr, idx, sign = kpairs.incidence(pl.i, pl.j, len(s))
    work = np.full((len(pl) + 5, kpairs.RADIAL_RESULT_SIZE), np.nan)   # garbage beyond the pairs
    out = harmonic_lattice_parallel(s, pot.diameters, h, pl.i, pl.j, pl.shift, 1.3, G, ptr, idx, sign, work)
    return [np.asarray(v).tobytes() for v in (*out, G)]


def _serial(s, h, pot, pl):
    G = np.empty_like(s)
    out = harmonic_lattice(s, pot.diameters, h, pl.i, pl.j, pl.shift, 1.3, G)
    return [np.asarray(v).tobytes() for v in (*out, G)]


def test_parallel_sphere_loop_is_the_serial_loop_bit_for_bit():
    s, h, pot, pl = _dense_spheres()
    assert len(pl) > 4 * kpairs.PAIR_CHUNK
    with threads(1):
        one = _parallel(s, h, pot, pl)
    assert one == _serial(s, h, pot, pl)


@two_threads
def test_parallel_sphere_loop_identical_for_one_and_two_threads(monkeypatch):
    s, h, pot, pl = _dense_spheres()
    serial = _serial(s, h, pot, pl)
    monkeypatch.setattr(kpairs, "PARALLEL_MIN_PAIRS", 1000)
    calls = []
    from granular.kernels import spheres
    par = spheres.harmonic_lattice_parallel
    monkeypatch.setattr(spheres, "harmonic_lattice_parallel", lambda *a: calls.append(1) or par(*a))
    with threads(2):
        assert _parallel(s, h, pot, pl) == serial
        # through the potential, as a run calls it (the incidence is cached per pair list)
        G = np.empty_like(s)
        ev = pot.evaluate_lattice(s, None, h, pl.i, pl.j, pl.shift, G)
        ev2 = pot.evaluate_lattice(s, None, h, pl.i, pl.j, pl.shift, np.empty_like(s))
    assert len(calls) == 2
    G1 = np.empty_like(s)
    ref = pot.evaluate_lattice(s, None, h, pl.i, pl.j, pl.shift, G1)
    assert G.tobytes() == G1.tobytes() and ev.forces.tobytes() == ref.forces.tobytes()
    assert ev2.virial.tobytes() == ref.virial.tobytes() and ev.energy == ref.energy


def test_parallel_sphere_loop_with_self_images():
    """A cell smaller than two diameters: grains touch their own images (pairs with i == j)."""
    rng = np.random.default_rng(5)
    n = 6
    h = np.diag([1.3, 1.25, 3.0])
    s = rng.random((n, 3))
    shapes = [Sphere(diameter=1.0), Sphere(diameter=1.4)]
    species = np.arange(n) % 2
    pot = registry.create("potentials", {"kind": "harmonic", "epsilon": 1.3}).bind(shapes, species)
    d = np.where(species == 1, 1.4, 1.0)
    pl = BruteForce().pairs(s, h, 0.5 * d, 0.1)
    assert np.any(pl.i == pl.j)
    for nt in (1, 2):
        with threads(nt):
            assert _parallel(s, h, pot, pl) == _serial(s, h, pot, pl)


@two_threads
def test_sphere_jam_identical_for_one_and_two_threads(monkeypatch):
    from granular.enthalpy import EnthalpyProblem

    monkeypatch.setattr(kpairs, "PARALLEL_MIN_PAIRS", 0)
    calls = []
    from granular.kernels import spheres
    par = spheres.harmonic_lattice_parallel
    monkeypatch.setattr(spheres, "harmonic_lattice_parallel", lambda *a: calls.append(1) or par(*a))
    from granular.state import State

    rng = np.random.default_rng(2)
    n = 200
    diam = np.where(np.arange(n) < n // 2, 1.0, 1.4)
    side = (np.pi / 6 * np.sum(diam ** 3) / 0.3) ** (1 / 3)
    state = State(side * np.eye(3), rng.random((n, 3)), None, (diam == 1.4).astype(int),
                  [Sphere(diameter=1.0), Sphere(diameter=1.4)])
    out = []
    for nt in (1, 2):
        prob = EnthalpyProblem(state, registry.create("potentials", {"kind": "harmonic"}),
                               registry.create("broadphases", {"kind": "cell-list"}),
                               registry.create("cells", {"kind": "variable"}), 1e-3)
        with threads(nt):
            r = registry.create("optimizers", {"kind": "lbfgs"}).minimize(prob, prob.x0, max_iterations=400)
        out.append((r.x.tobytes(), r.iterations, r.evaluations))
    assert out[0][1] == 400
    assert out[0] == out[1]
    assert len(calls) > 100


def test_variable_cell_kernels_are_the_numpy_expressions():
    exact = blas_is_fma_chain()
    rng = np.random.default_rng(7)
    cell = VariableCell()
    for _ in range(25):
        A = rng.standard_normal((3, 3)) * 0.1 + np.eye(3) * 3
        cell.bind(A @ A.T)
        hr = cell._hr
        xc = rng.standard_normal(6) * 0.05
        g = hr @ (_EYE + 2.0 * cell._sym(xc)) @ hr
        _same(cell.metric(xc), 0.5 * (g + g.T), exact)
        _same(cell.direction(xc), 2.0 * hr @ cell._sym(xc) @ hr, exact)
        D = rng.standard_normal((3, 3))
        _same(cell.gradient(D), _WEIGHTS * (2.0 * hr @ D @ hr)[_ROWS, _COLS], exact)
        gg = cell.metric(xc)
        ginv = np.linalg.inv(gg)
        V = float(np.sqrt(np.linalg.det(gg)))
        a, b = hr @ D @ hr, np.diag(hr @ ginv @ hr)
        want = np.abs(a[_ROWS, _COLS]) / (0.5 * 1e-3 * V * np.sqrt(b[_ROWS] * b[_COLS]))
        _same(cell.residuals(D, gg, 1e-3, ginv=ginv, volume=V), want, exact)
        hinv = np.linalg.inv(hr)
        dg = cell.direction(xc)
        M = 0.5 * hinv @ dg @ hinv
        # the eigenvalues are granular's own Jacobi (one rounding order on every CPU; LAPACK's
        # agree to rounding, tests/test_fixed.py), the products BLAS's FMA chain
        ev = eigvalsh3(0.5 * (M + M.T))
        _same(cell3.strain_radius(hinv, dg), max(abs(ev[0]), abs(ev[2])), exact)
        lapack = np.linalg.eigvalsh(0.5 * (M + M.T))
        _same(cell3.strain_radius(hinv, dg), max(abs(lapack[0]), abs(lapack[2])), False)


def test_geometry_refuses_a_non_finite_metric():
    g = np.eye(3)
    g[0, 1] = g[1, 0] = np.nan
    assert cell3.geometry(g)[3] == -1.0
    assert cell3.geometry(np.eye(3) * 4.0)[3] == 8.0


def test_polyhedron_evaluation_without_per_pair_arrays_has_the_same_sums():
    """``per_pair=False`` (what an evaluation asks for) leaves the pair arrays empty and every
    other output bit for bit as with them, on the serial and the parallel loop."""
    from granular.kernels import clip
    from test_threads import _scene

    args, _ = _scene(n=150)
    full = clip.overlap_pair_loop(*args)
    lean = clip.overlap_pair_loop(*args, False)
    assert full[4] > 20 and len(full[6]) == len(args[15]) and len(lean[6]) == 0 and lean[7].shape == (0, 3)
    keep = (0, 1, 2, 3, 4, 5, 8, 9, 10)
    assert [np.asarray(full[k]).tobytes() for k in keep] == [np.asarray(lean[k]).tobytes() for k in keep]
    m = len(args[15])
    res, status = np.empty((m, clip.PAIR_RESULT_SIZE)), np.empty(m, dtype=np.int8)
    with threads(1):
        par = clip.overlap_pair_loop_parallel(*args, res, status, False)
    assert [np.asarray(full[k]).tobytes() for k in keep] == [np.asarray(par[k]).tobytes() for k in keep]
    assert len(par[6]) == 0
