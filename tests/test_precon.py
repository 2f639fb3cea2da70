"""The contact-network preconditioner of L-BFGS (``precondition: "contacts"``)."""
from __future__ import annotations

import numba
import numpy as np
import pytest

from conftest import sphere_spec
from granular._numba import threads
from granular.optimizers.lbfgs import LBFGS, LBFGSParams, _Memory
from granular.optimizers.precon import ContactPreconditioner
from granular.simulation import Simulation
from granular.state import State


def _dense_problem(n=40, phi=0.75, seed=2, kind="sphere"):
    """Overlapping random grains in a cubic cell: a contact network with many edges."""
    from granular.kernels.rotation import random_quaternions

    if kind == "sphere":
        grains = [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": n // 2},
                  {"shape": {"kind": "sphere", "diameter": 1.4}, "count": n - n // 2}]
    else:
        grains = [{"shape": {"kind": kind}, "count": n}]
    sim = Simulation({"seed": seed, "grains": grains, "stress": {"pressure": 1e-3}})
    rng = np.random.default_rng(seed)
    vol = sum(sim.shapes[k].volume for k in sim.species)
    L = (vol / phi) ** (1 / 3)
    q = random_quaternions(rng, n) if sim.shapes[0].has_orientation else None
    st = State(np.diag([L, 1.1 * L, 0.9 * L]), rng.random((n, 3)), q, sim.species.copy(), list(sim.shapes))
    return sim.problem(st, 1e-3, np.zeros((3, 3)))


@pytest.mark.parametrize("kind", ["sphere", "tetrahedron"])
def test_contact_preconditioner_is_symmetric_positive_definite(kind):
    prob = _dense_problem(kind=kind, n=40 if kind == "sphere" else 24, phi=0.75 if kind == "sphere" else 0.6)
    x = prob.x0
    P = prob.contact_preconditioner(x)
    assert P is not None and len(P.i) > prob.n            # a network, not a diagonal
    D = prob.preconditioner(x)
    A = P.dense(D)
    assert A.shape == (prob.size, prob.size)
    np.testing.assert_allclose(A, A.T, rtol=0, atol=1e-12 * np.abs(A).max())
    lam = np.linalg.eigvalsh(0.5 * (A + A.T))
    assert lam[0] > 0
    # couplings between grains, weighted by the metric: off-diagonal grain blocks are -w g
    blk = A[:3 * prob.n, :3 * prob.n]
    a, b = int(P.i[0]), int(P.j[0])
    w = P.weight[(P.i == a) & (P.j == b)].sum() + P.weight[(P.i == b) & (P.j == a)].sum()
    np.testing.assert_allclose(blk[3 * a:3 * a + 3, 3 * b:3 * b + 3], -w * P.metric, rtol=1e-12)
    # outside the translational block it is the diagonal preconditioner's inverse
    rest = slice(3 * prob.n, prob.size)
    np.testing.assert_allclose(np.diag(A)[rest], 1.0 / D[rest], rtol=1e-12)
    # solve is the inverse of the matrix
    v = np.random.default_rng(0).normal(size=prob.size)
    np.testing.assert_allclose(P.solve(A @ v, D), v, rtol=1e-9, atol=1e-9 * np.abs(v).max())


def test_harmonic_edge_weights_are_the_pair_stiffness():
    """For harmonic spheres |F|/δ is ε/σ_ij² exactly."""
    prob = _dense_problem()
    P = prob.contact_preconditioner(prob.x0)
    d = np.asarray(prob.potential.diameters)
    sigma = 0.5 * (d[P.i] + d[P.j])
    np.testing.assert_allclose(P.weight, 1.0 / sigma ** 2, rtol=1e-9)


def test_contact_preconditioner_refuses_bad_input():
    g = np.eye(3)
    with pytest.raises(ValueError, match="itself"):
        ContactPreconditioner(3, [0], [0], [1.0], [2.0, 2.0, 2.0], g)
    with pytest.raises(ValueError, match="positive"):
        ContactPreconditioner(3, [0], [1], [-1.0], [2.0, 2.0, 2.0], g)
    with pytest.raises(ValueError, match="diagonal"):
        ContactPreconditioner(3, [0], [1], [1.0], [1.0, 2.0, 2.0], g)   # no shift on grain 0


def test_no_contacts_means_no_network():
    """Grains on a simple cubic lattice of spacing 2 diameters: no contacts, no network."""
    sim = Simulation(sphere_spec(4, 4))
    s = (np.indices((2, 2, 2)).reshape(3, -1).T + 0.5) / 2.0
    st = State(np.eye(3) * 5.6, s, None, sim.species.copy(), list(sim.shapes))
    prob = sim.problem(st, 1e-3, np.zeros((3, 3)))
    assert prob.contact_preconditioner(prob.x0) is None


def _pairs(rng, m, n):
    """``m`` curvature pairs of a random SPD quadratic (``yᵀs > 0``)."""
    Q = rng.normal(size=(n, n))
    A = Q @ Q.T + n * np.eye(n)
    S = rng.normal(size=(m, n))
    return S, S @ A


def test_two_loop_with_a_general_H0_matches_the_diagonal_kernel_and_descends():
    rng = np.random.default_rng(5)
    n, m = 30, 7
    mem = _Memory(10, n)
    S, Y = _pairs(rng, 12, n)
    for s, y in zip(S, Y):                                   # wraps around the circular store
        mem.push(s, y, float(s @ y))
    g = rng.normal(size=n)
    D = rng.uniform(0.5, 2.0, n)
    j = mem.latest()
    gamma = float(mem.S[j] @ mem.Y[j]) / float(mem.Y[j] @ (D * mem.Y[j]))
    ref = mem.direction(g, D)
    got = mem.direction_with(g, lambda q: gamma * (D * q))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    # with an SPD, non-diagonal H0 the direction is a descent direction
    B = rng.normal(size=(n, n))
    H0 = B @ B.T + 0.1 * np.eye(n)
    for _ in range(m):
        g = rng.normal(size=n)
        assert g @ mem.direction_with(g, lambda q: H0 @ q) < 0


def test_precondition_option_is_validated():
    assert LBFGSParams().precondition == "diagonal"                     # the default is unchanged
    assert LBFGSParams(precondition="contacts").precondition == "contacts"
    assert LBFGSParams(precondition=True).precondition == "diagonal"   # older specs
    assert LBFGSParams(precondition=False).precondition == "none"
    for bad in ("sparse", 1, None):
        with pytest.raises(ValueError):
            LBFGSParams(precondition=bad)
    for bad in ({"contacts_shift": 0.0}, {"contacts_shift": 2.0}, {"contacts_every": 0}):
        with pytest.raises(ValueError):
            LBFGSParams(**bad)
    sim = Simulation(sphere_spec(4, 4, optimizer={"kind": "lbfgs", "precondition": "contacts"}))
    assert sim.optimizer.params.precondition == "contacts"
    with pytest.raises(ValueError, match="precondition"):
        Simulation(sphere_spec(4, 4, optimizer={"kind": "lbfgs", "precondition": "sparse"}))


def test_contacts_needs_a_problem_with_a_network():
    class Plain:
        def value_and_gradient(self, x):
            return float(x @ x), 2 * x

        def preconditioner(self, x):
            return np.ones_like(x)

        def max_step(self, x, d):
            return np.inf

        def check(self, x):
            from granular.optimizers.base import Check
            return Check(bool(np.abs(x).max() < 1e-9))

        def rebase(self, x):
            return None

    with pytest.raises(ValueError, match="contact"):
        LBFGS(precondition="contacts").minimize(Plain(), np.ones(4))


def _jam(n_small, n_large, seed, precondition, **conv):
    spec = sphere_spec(n_small, n_large, seed=seed, pressure=1e-4,
                       initial={"kind": "random", "density": 0.05},
                       optimizer={"kind": "lbfgs", "precondition": precondition},
                       convergence={"force": 1e-8, "stress": 1e-8, **conv})
    return Simulation(spec).run()


def test_contacts_run_converges_to_a_jammed_state():
    """Same quality as the diagonal run: converged, the same contact number and density range."""
    res = {p: _jam(40, 40, 3, p) for p in ("diagonal", "contacts")}
    for p, r in res.items():
        s = r.summary
        assert s["converged"], (p, s["message"])
        assert s["force_residual"] <= 1e-8 and s["stress_residual"] <= 1e-8
        assert abs(s["pressure_ratio"] - 1) < 1e-6
    zc, zd = res["contacts"].summary["contact_number"], res["diagonal"].summary["contact_number"]
    assert 5.5 < zc < 7.0 and abs(zc - zd) < 0.5                  # isostatic ≈ 6 (finite N, p)
    pc, pd = res["contacts"].summary["density"], res["diagonal"].summary["density"]
    assert abs(pc - pd) < 0.03


two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2,
                                 reason="numba's pool has one thread on this machine")


@two_threads
def test_contacts_run_identical_for_one_and_two_threads():
    out = []
    for t in (1, 2):
        with threads(t):
            r = _jam(24, 24, 5, "contacts")
        out.append((r.state.fractional.tobytes(), r.state.cell.tobytes(), r.summary["iterations"]))
    assert out[0] == out[1]
    assert out[0][2] > 50


def test_snapshot_resume_with_contacts_is_bit_identical(tmp_path):
    """Stop mid-run, store the optimizer and problem snapshots in HDF5 (as a checkpoint does),
    rebuild the problem, resume: the same iterates, bit for bit."""
    import h5py

    from granular.io.hdf5 import _read_tree, _write_tree

    spec = sphere_spec(20, 20, seed=2, pressure=1e-4, initial={"kind": "random", "density": 0.3},
                       optimizer={"kind": "lbfgs", "precondition": "contacts", "contacts_every": 7})
    sim = Simulation(spec)

    def fresh():
        return sim.problem(sim.initial_state(), 1e-4, np.zeros((3, 3)))

    prob = fresh()
    full = [i.x.tobytes() for i in sim.optimizer.iterate(prob, prob.x0, max_iterations=400)]
    assert len(full) > 60
    at = 45                                                  # mid-way between two factorizations
    prob = fresh()
    run = sim.optimizer.iterate(prob, prob.x0, max_iterations=400)
    for info in run:
        if info.iteration == at:
            with h5py.File(tmp_path / "ck.h5", "w") as f:
                _write_tree(f.create_group("o"), info.snapshot())
                _write_tree(f.create_group("p"), prob.snapshot())
                x = info.x
            break
    run.close()
    with h5py.File(tmp_path / "ck.h5", "r") as f:
        opt_state, prob_state = _read_tree(f["o"]), _read_tree(f["p"])
    assert "P" in opt_state and 0 < opt_state["since_P"] < 7
    prob = fresh()
    prob.restore(prob_state)
    rest = [i.x.tobytes() for i in sim.optimizer.iterate(prob, x, max_iterations=400, resume=opt_state)]
    assert rest == full[at:]
