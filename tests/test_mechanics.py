"""Mechanics of jammed packings: Hessian, elastic moduli, modes, constraint counts (issue 15).

Every quantity is checked against a route that does not share its code: the Hessian against
directional derivatives of the exact gradient and, for harmonic spheres, an analytic Cartesian
Hessian; the moduli against small stress steps with full relaxation and, for harmonic spheres,
a dense textbook (Lemaître–Maloney) computation written here; the contact types on contacts
built by hand.
"""
from __future__ import annotations


import numpy as np
import pytest

import granular
from granular import registry
from granular.analyses.base import AnalysisInput
from granular.spec import RunSpec
from granular.state import State

from conftest import run_cli, sphere_spec, write_json

SPHERE_P = 1e-2


def _jam(data):
    spec = RunSpec.from_data(data)
    r = granular.run(spec)
    assert r.summary["converged"]
    pot = registry.create("potentials", spec.potential).bind(r.state.shapes, r.state.species)
    return r.state, pot, float(r.summary["pressure_ext"])


@pytest.fixture(scope="module")
def spheres():
    """32 bidisperse harmonic spheres jammed at p = 1e-2 ε/σ³ (variable cell, to 1e-12)."""
    return _jam(sphere_spec(16, 16, seed=3, pressure=SPHERE_P,
                            convergence={"force": 1e-12, "stress": 1e-12}))


@pytest.fixture(scope="module")
def tetrahedra():
    """12 tetrahedra jammed at p = 1e-3 Y (variable cell, to 1e-10)."""
    return _jam({"seed": 2, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 12}],
                 "potential": {"kind": "overlap-volume"}, "stress": {"pressure": 1e-3},
                 "convergence": {"force": 1e-10, "stress": 1e-10}})


@pytest.fixture(scope="module")
def sphere_hessian(spheres):
    from granular.mechanics.hessian import hessian

    st, pot, p = spheres
    return hessian(st, pot, p)


@pytest.fixture(scope="module")
def tetra_hessian(tetrahedra):
    from granular.mechanics.hessian import hessian

    st, pot, p = tetrahedra
    return hessian(st, pot, p)


def _directional_error(hs, seed=0, t=1e-8):
    """``max |H d − [∇H(x + t d) − ∇H(x − t d)]/2t|`` over ``max`` of the latter, random ``d``."""
    prob, x = hs.problem, hs.x
    d = np.random.default_rng(seed).normal(size=prob.size)
    gp = prob.value_and_gradient(x + t * d)[1]
    gm = prob.value_and_gradient(x - t * d)[1]
    dd = (gp - gm) / (2 * t)
    return float(np.abs(hs.matrix @ d - dd).max() / np.abs(dd).max())


# ----------------------------------------------------------------------------- Hessian
@pytest.mark.parametrize("which", ["sphere_hessian", "tetra_hessian"])
def test_hessian_symmetric_and_directional(which, request):
    hs = request.getfixturevalue(which)
    prob = hs.problem
    assert hs.matrix.shape == (prob.size, prob.size)
    # symmetric to the finite-difference error (raw, before symmetrizing)
    assert hs.asymmetry < 1e-6 and hs.error < 1e-5
    # H·d is the directional derivative of the exact gradient (the whole matrix, all blocks,
    # computed independently of the colouring)
    assert _directional_error(hs) < 1e-6
    assert _directional_error(hs, seed=1) < 1e-6


def test_colouring_separates_neighbourhoods(tetra_hessian):
    hs = tetra_hessian
    c = hs.colours
    nb = [set() for _ in range(hs.problem.n)]
    for i, j in zip(hs.contacts.i, hs.contacts.j):
        if i != j:
            nb[i].add(j)
            nb[j].add(i)
    for a in range(hs.problem.n):
        near = set(nb[a])
        for b in nb[a]:
            near |= nb[b]
        near.discard(a)
        assert all(c[b] != c[a] for b in near)
    # the cost is the colouring's, not 6N full gradient evaluations
    assert hs.evaluations == 2 * 2 * 6


def test_hessian_zero_modes_spheres(spheres):
    """Translations are zero modes; spheres have no rotation variables; a grain without
    contacts has zero rows."""
    from granular.mechanics.hessian import hessian

    st, pot, p = spheres
    # shrink grain 0 to a dust grain: it touches nothing
    shapes = list(st.shapes) + [registry.create("shapes", {"kind": "sphere", "diameter": 0.05})]
    species = st.species.copy()
    species[0] = len(shapes) - 1
    dusty = State(st.cell, st.fractional, None, species, shapes)
    dpot = registry.create("potentials", {"kind": "harmonic"}).bind(shapes, species)
    hs = hessian(dusty, dpot, p, compare_steps=False)
    prob = hs.problem
    assert prob.n_rot == 0 and prob.size == 3 * st.n_grains + 6
    H = hs.matrix.tocsr()
    scale = abs(H).max()
    for a in range(3):
        t = np.zeros(prob.size)
        t[a:3 * prob.n:3] = 1.0
        assert np.abs(H @ t).max() < 1e-7 * scale
    assert H[:3].nnz == 0 or abs(H[:3]).max() == 0.0
    assert abs(H[3:6]).max() > 0


def test_hessian_translations_polyhedra(tetra_hessian):
    H = tetra_hessian.matrix
    prob = tetra_hessian.problem
    for a in range(3):
        t = np.zeros(prob.size)
        t[a:3 * prob.n:3] = 1.0
        assert np.abs(H @ t).max() < 1e-6 * abs(H).max()


def _sphere_pairs(state, pot):
    from granular.contacts import state_contacts

    c = state_contacts(state, pot)
    diam = np.array([s.diameter for s in state.shapes])[state.species]
    return c, diam


def test_hessian_against_analytic_spheres(spheres, sphere_hessian):
    """The lattice-coordinate block equals ``(I⊗hᵀ) H_rr (I⊗h)`` of the analytic Cartesian
    pair Hessian ``k = φ'' n nᵀ + (φ'/r)(I − n nᵀ)``."""
    _, pot, p = spheres
    prob = sphere_hessian.problem
    st = prob.state(sphere_hessian.x)           # the problem's own frame and lattice basis
    c, diam = _sphere_pairs(st, pot)
    n = st.n_grains
    eps = pot.potential.params.epsilon
    Hrr = np.zeros((3 * n, 3 * n))
    for i, j, d in zip(c.i, c.j, c.branch):
        r = np.linalg.norm(d)
        sig = 0.5 * (diam[i] + diam[j])
        f1 = -(eps / sig) * (1 - r / sig)
        f2 = eps / sig ** 2
        u = d / r
        k = f2 * np.outer(u, u) + f1 / r * (np.eye(3) - np.outer(u, u))
        for a, b, s in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            Hrr[3 * a:3 * a + 3, 3 * b:3 * b + 3] += s * k
    h = prob.unpack(sphere_hessian.x)[3]
    T = np.kron(np.eye(n), h)
    Hss = T.T @ Hrr @ T
    got = sphere_hessian.matrix.toarray()[:3 * n, :3 * n]
    assert np.abs(got - Hss).max() < 1e-7 * np.abs(Hss).max()


# ----------------------------------------------------------------------------- moduli
def _dense_textbook_moduli(state, pot, p):
    """Lemaître–Maloney for harmonic spheres, Green strain, reference displacements ``u``:
    ``C = [U_EE − Ξᵀ H_uu⁺ Ξ]/V + p P`` (docs/mechanics.md)."""
    c, diam = _sphere_pairs(state, pot)
    n = state.n_grains
    eps = pot.potential.params.epsilon
    voigt = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
    Huu = np.zeros((3 * n, 3 * n))
    Xi = np.zeros((3 * n, 6))
    born = np.zeros((6, 6))
    I3 = np.eye(3)
    for i, j, d in zip(c.i, c.j, c.branch):
        r = np.linalg.norm(d)
        sig = 0.5 * (diam[i] + diam[j])
        f1 = -(eps / sig) * (1 - r / sig)
        f2 = eps / sig ** 2
        u = d / r
        k = f2 * np.outer(u, u) + f1 / r * (I3 - np.outer(u, u))
        for a, b, s in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            Huu[3 * a:3 * a + 3, 3 * b:3 * b + 3] += s * k
        for I, (a, b) in enumerate(voigt):
            for J, (e, f) in enumerate(voigt):
                born[I, J] += (f2 / r ** 2 - f1 / r ** 3) * d[a] * d[b] * d[e] * d[f]
            xi = f2 * u * d[a] * d[b] / r + f1 * ((I3[:, a] * d[b] + I3[:, b] * d[a]) / r
                                                 - d[a] * d[b] * u / r ** 2)
            Xi[3 * j:3 * j + 3, I] += xi
            Xi[3 * i:3 * i + 3, I] -= xi
    keep = np.arange(3, 3 * n)                       # pin grain 0
    X = np.linalg.solve(Huu[np.ix_(keep, keep)], Xi[keep])
    K = born - Xi[keep].T @ X
    P = np.zeros((6, 6))
    P[:3, :3] = 1 - 2 * np.eye(3)
    P[3:, 3:] = -np.eye(3)
    return K / state.volume + p * P, born / state.volume + p * P


def test_moduli_against_dense_textbook(spheres, sphere_hessian):
    from granular.mechanics.moduli import elastic_moduli

    st, pot, p = spheres
    m = elastic_moduli(hess=sphere_hessian)
    C_ref, C_aff = _dense_textbook_moduli(st, pot, p)
    scale = np.abs(C_ref).max()
    assert np.abs(m.stiffness - C_ref).max() < 1e-6 * scale
    assert np.abs(m.affine - C_aff).max() < 1e-6 * np.abs(C_aff).max()
    # the non-affine relaxation is not small: the test would see a missing Γᵀ H⁻¹ Γ
    assert m.summary()["shear_voigt"] < 0.7 * m.summary()["affine_shear_voigt"]
    # pre-stress: C − C_U = p P exactly, and it is O(p) beside G
    P = -np.eye(6)
    P[:3, :3] += np.ones((3, 3)) - np.eye(3)
    assert np.allclose(m.stiffness - m.energy, p * P, rtol=0, atol=1e-15)


def _stress_step(state, pot, p, tau0, dtau):
    """Green strain (Voigt, engineering shears, caller frame) after a stress step ``dtau``
    (compression-positive, traceless) with full relaxation of grains and cell."""
    from granular.mechanics.hessian import mechanics_problem

    prob = mechanics_problem(state, pot, p, tau0 + dtau)
    prob.tolerances.force = 1e-12
    prob.tolerances.stress = 1e-12
    res = registry.create("optimizers", {"kind": "lbfgs"}).minimize(prob, prob.x0, max_iterations=20000)
    cs = prob.caller_state(res.x)
    h0i = np.linalg.inv(state.cell)
    E = 0.5 * (h0i.T @ cs.cell.T @ cs.cell @ h0i - np.eye(3))
    return np.array([E[0, 0], E[1, 1], E[2, 2], 2 * E[1, 2], 2 * E[0, 2], 2 * E[0, 1]])


def _check_stress_steps(state, pot, tol):
    from granular.mechanics.moduli import reference_stress, elastic_moduli

    p, tau0 = reference_stress(state, pot, None, None, "jammed")
    m = elastic_moduli(state, pot)
    for a, b in ((0, 1), (1, 2), (0, 0)):
        dt = 1e-4 * p
        unit = np.zeros((3, 3))
        unit[a, b] = unit[b, a] = 1.0
        unit -= np.trace(unit) / 3 * np.eye(3)

        def central(step):
            # central difference of ±δτ: the second-order response cancels
            return 0.5 * (_stress_step(state, pot, p, tau0, step * unit)
                          - _stress_step(state, pot, p, tau0, -step * unit)) / step

        # and Richardson's extrapolation over δτ and δτ/10 removes the third-order one, which
        # depends on the realization of the packing: for the spheres of seed 3 the central
        # difference alone erred by 4e-8 (relative) on an AVX-512 machine and by 2e-5 on an
        # AVX2 one, whose packing is another (its error falls 100× per decade of δτ, to the
        # relaxation's floor of ~1e-6 at 1e-6 p)
        got = dt * (100.0 * central(0.1 * dt) - central(dt)) / 99.0
        dtau = dt * unit
        dsig = -np.array([dtau[0, 0], dtau[1, 1], dtau[2, 2], dtau[1, 2], dtau[0, 2], dtau[0, 1]])
        pred = m.compliance @ dsig
        assert np.abs(got - pred).max() < tol * np.abs(pred).max(), (a, b, got, pred)
        if a != b:
            # the shear protocols' G = −Δτ/Δε (tensor strain, other stresses held)
            k = {(0, 1): 5, (1, 2): 3}[(a, b)]
            G = -dt / (0.5 * got[k])
            ref = m.shear_modulus_protocol if k == 5 else 2.0 * m.shear_modulus_yz
            assert abs(G / ref - 1) < 10 * tol
    return m


def test_moduli_stress_steps_spheres(spheres):
    """Route (a): stress steps of ±1e-4 p and ±1e-5 p with full relaxation strain the packing by
    ±S·δσ (central differences extrapolated to a zero step: the error is fifth order in the
    step and the relaxation's 1e-12)."""
    st, pot, p = spheres
    _check_stress_steps(st, pot, tol=1e-6)


def test_moduli_stress_steps_tetrahedra(tetrahedra):
    st, pot, p = tetrahedra
    m = _check_stress_steps(st, pot, tol=1e-4)
    assert m.bulk_modulus > 0 and m.shear_modulus_xy > 0 and m.summary()["min_eigenvalue"] > 0


def test_moduli_refuse_without_contacts():
    from granular.mechanics.moduli import elastic_moduli

    sph = registry.create("shapes", {"kind": "sphere", "diameter": 1.0})
    st = State(np.eye(3) * 10, np.array([[0.1, 0.1, 0.1], [0.6, 0.6, 0.6]]), None, np.zeros(2, int), [sph])
    pot = registry.create("potentials", {"kind": "harmonic"})
    with pytest.raises(ValueError, match="no contacts"):
        elastic_moduli(st, pot, 1e-3)


# ----------------------------------------------------------------------------- modes
def test_modes_spheres_split(spheres, sphere_hessian):
    """Three translational zero modes, no negative mode; stiffness + pre-stress = Hessian, the
    pre-stress part of spheres being Σ −(f/r)(I − n nᵀ) (analytic)."""
    from granular.mechanics.modes import stiffness_rows, vibrational_modes

    _, pot, p = spheres
    st = sphere_hessian.problem.state(sphere_hessian.x)
    m = vibrational_modes(sphere_hessian)
    s = m.summary()
    assert np.all(np.abs(m.eigenvalues[:3]) < 1e-6 * m.eigenvalues[-1])
    assert m.eigenvalues[3] > 1e-4 * m.eigenvalues[-1] and s["negative_modes"] == 0
    assert np.all((m.participation > 0) & (m.participation <= 1 + 1e-12))
    assert s["stiffness_zero_modes"] == 0          # Z > 6: no floppy mode
    with pytest.raises(ValueError, match="max_dofs"):
        vibrational_modes(sphere_hessian, max_dofs=10)
    prob = sphere_hessian.problem
    n = st.n_grains
    cols = np.arange(3 * n)
    c, diam = _sphere_pairs(st, pot)
    J = stiffness_rows(prob, sphere_hessian.x, c, cols)
    S = J.T @ J
    eps = pot.potential.params.epsilon
    h = prob.unpack(sphere_hessian.x)[3]
    Pr = np.zeros((3 * n, 3 * n))
    for i, j, d in zip(c.i, c.j, c.branch):
        r = np.linalg.norm(d)
        sig = 0.5 * (diam[i] + diam[j])
        f1 = -(eps / sig) * (1 - r / sig)
        u = d / r
        k = f1 / r * (np.eye(3) - np.outer(u, u))
        for a, b, sg in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            Pr[3 * a:3 * a + 3, 3 * b:3 * b + 3] += sg * k
    T = np.kron(np.eye(n), h)
    H = sphere_hessian.matrix.toarray()[:3 * n, :3 * n]
    assert np.abs(S + T.T @ Pr @ T - H).max() < 1e-7 * np.abs(H).max()


def _two_grains(shape_a, shape_b, Ra, Rb, dz, L=20.0, lateral=(0.0, 0.0)):
    from scipy.spatial.transform import Rotation

    def quat(R):
        x = Rotation.from_matrix(R).as_quat()
        return np.array([x[3], x[0], x[1], x[2]])

    shapes = [shape_a] if shape_a is shape_b else [shape_a, shape_b]
    species = np.array([0, 0 if shape_a is shape_b else 1])
    pos = np.array([[0, 0, 0], [lateral[0], lateral[1], dz]]) + L / 2
    return State(np.eye(3) * L, pos / L, np.array([quat(Ra), quat(Rb)]), species, shapes)


def test_stiffness_zero_modes_one_contact():
    """Two cubes face to face: the overlap-volume energy is one function of one coordinate V,
    so the stiffness part has rank 1 whatever the contact type: 12 − 1 − 3 = 8 zero modes.
    (B is turned by 7° about the normal and shifted sideways: with coincident footprints the
    side faces of the intersection switch owner at zero shift and V is not twice differentiable.)"""
    from granular.mechanics.hessian import hessian
    from granular.mechanics.modes import vibrational_modes

    cube = registry.create("shapes", {"kind": "cube"})
    st = _two_grains(cube, cube, np.eye(3), _rot("z", 7), 0.99, lateral=(0.1, 0.2))
    pot = registry.create("potentials", {"kind": "overlap-volume"}).bind(st.shapes, st.species)
    hs = hessian(st, pot, 1e-3, compare_steps=False)
    m = vibrational_modes(hs, min_contacts=1)
    assert m.n_contacts == 1 and m.stiffness_zero_modes == 8
    assert 0 <= m.prestress_stabilized <= 8
    assert _directional_error(hs) < 1e-6


# ----------------------------------------------------------------------------- constraints
def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _align(v, t):
    from scipy.spatial.transform import Rotation

    r, _ = Rotation.align_vectors([np.asarray(t, float) / np.linalg.norm(t)],
                                  [np.asarray(v, float) / np.linalg.norm(v)])
    return r.as_matrix()


def _constraints_of(st, **params):
    from granular.analyses.constraints import Constraints

    pot = registry.create("potentials", {"kind": "overlap-volume"}).bind(st.shapes, st.species)
    return Constraints(**params).compute(AnalysisInput(st, pot, 1e-3, np.zeros((3, 3))))


@pytest.mark.parametrize("case,expected,weight", [
    ("face-face", "face-face", 3), ("edge-face", "edge-face", 2), ("vertex-face", "vertex-face", 1),
    ("edge-edge", "edge-edge", 1), ("vertex-vertex", "vertex-vertex", 1),
    ("tilt-0.5", "face-face", 3), ("tilt-2", "edge-face", 2), ("edge-edge-parallel", "edge-edge-parallel", 2),
    ("tetra-vertex-on-cube", "vertex-face", 1), ("tetra-edge-on-cube", "edge-face", 2),
])
def test_contact_types_constructed(case, expected, weight):
    from granular.analyses.constraints import TYPES

    cube = registry.create("shapes", {"kind": "cube"})
    tet = registry.create("shapes", {"kind": "tetrahedron"})
    a = 0.5 * (cube.volume ** (1 / 3))
    s2, s3 = np.sqrt(2), np.sqrt(3)
    I3 = np.eye(3)
    down = _align([1, 1, 1], [0, 0, -1])
    up = _align([1, 1, 1], [0, 0, 1])
    # a tetrahedron with a vertex (resp. an edge) pointing down
    tv = np.asarray(tet.vertices)
    t_vertex = _align(tv[0], [0, 0, -1])
    mid = 0.5 * (tv[0] + tv[1])
    t_edge = _align(mid, [0, 0, -1])
    cases = {
        "face-face": (cube, cube, I3, I3, 2 * a - 0.01),
        "edge-face": (cube, cube, I3, _rot("x", 45), a + a * s2 - 0.01),
        "vertex-face": (cube, cube, I3, down, a + a * s3 - 0.01),
        "edge-edge": (cube, cube, _rot("x", 45), _rot("y", 45), 2 * a * s2 - 0.01),
        "vertex-vertex": (cube, cube, up, down, 2 * a * s3 - 0.01),
        "tilt-0.5": (cube, cube, I3, _rot("x", 0.5), 2 * a - 0.005),
        "tilt-2": (cube, cube, I3, _rot("x", 2), 2 * a - 0.005),
        "edge-edge-parallel": (cube, cube, _rot("x", 45), _rot("x", 45), 2 * a * s2 - 0.01),
        "tetra-vertex-on-cube": (cube, tet, I3, t_vertex, a + np.linalg.norm(tv[0]) - 0.01),
        "tetra-edge-on-cube": (cube, tet, I3, t_edge, a + np.linalg.norm(mid) - 0.01),
    }
    A, B, Ra, Rb, dz = cases[case]
    st = _two_grains(A, B, Ra, Rb, dz)
    r = _constraints_of(st, min_contacts=1)
    assert r["applicable"] and r["n_contacts"] == 1
    assert TYPES[r["contact_type"][0]] == expected
    assert r["constraint_number"] == pytest.approx(weight)        # (2 · w) / 2 grains
    assert r["n_" + expected.replace("-", "_")] == 1


def test_constraints_on_a_packing(tetrahedra):
    st, pot, p = tetrahedra
    from granular.analyses.constraints import Constraints

    r = Constraints().compute(AnalysisInput(st, pot, p, np.zeros((3, 3))))
    counts = np.asarray(r["type_counts"])
    assert counts.sum() == r["n_contacts"]
    w = np.array([1, 1, 2, 3, 1, 1, 2])
    n_alive = st.n_grains - r["n_rattlers"]
    assert r["constraint_number"] == pytest.approx(2 * (counts * w).sum() / n_alive)
    assert r["constraint_number"] >= r["contact_number"]


# ----------------------------------------------------------------------------- command line
def test_analyze_names_mechanics(tmp_path):
    """``granular analyze RUN.h5 hessian moduli modes constraints`` on a saved state; the
    mechanics analyses are not run unless named."""
    spec = sphere_spec(8, 8, seed=2, pressure=1e-2, convergence={"force": 1e-11, "stress": 1e-11},
                       analyses=[{"kind": "contacts"}])
    path = write_json(tmp_path / "s.json", spec)
    out = tmp_path / "run.h5"
    run_cli("run", path, "--out", out, "--quiet", check_rc=0)
    from granular.io.hdf5 import read_run

    assert set(read_run(out).get("analysis", {})) == {"contacts"}
    from granular.mechanics.figures import mechanics_figure

    with pytest.raises(ValueError, match="run.h5.*granular analyze"):      # nothing to draw yet
        mechanics_figure(out, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
    proc = run_cli("analyze", out, "hessian", "moduli", "modes", "constraints", check_rc=0)
    a = read_run(out)["analysis"]
    assert {"hessian", "moduli", "modes", "constraints", "contacts"} <= set(a)
    assert a["moduli"]["bulk_modulus"] > 0 and a["moduli"]["shear_modulus_xy"] > 0
    assert a["hessian"]["nnz"] > 0 and a["hessian"]["error"] < 1e-5
    assert a["modes"]["negative_modes"] == 0
    assert a["constraints"]["applicable"] is False
    from scipy.sparse import csr_matrix

    H = csr_matrix((a["hessian"]["data"], a["hessian"]["indices"], a["hessian"]["indptr"]),
                   shape=tuple(a["hessian"]["shape"]))
    assert abs(H - H.T).max() < 1e-12 * abs(H).max()
    assert "moduli" in proc.stdout
    # the figure (DOS, participation, softest mode) from the stored analyses
    from granular.mechanics.figures import main as figure_main

    png = tmp_path / "mech.png"
    assert figure_main([str(out), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    disp = np.asarray(a["modes"]["mode_displacements"])
    assert disp.shape[1:] == (16, 3) and np.abs(disp).max() > 0
