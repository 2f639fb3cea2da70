"""The exact gradient of the generalized enthalpy ``H = U + p·sqrt(det g) + tr(T g)``.

Central finite differences of ``H`` against :meth:`EnthalpyProblem.value_and_gradient`
for every class of variables (lattice coordinates, rotation vectors at a
nonzero ``ω`` so the exp-map Jacobian matters, every cell variable), every
cell strategy (variable, masked, fixed-shape, fixed), with and without a
deviatoric stress, for

* bidisperse harmonic spheres in a small skewed symmetric cell where grains
  meet their own periodic images, and
* tetrahedra, cubes and the octahedral family (``s = 0.5``) with the
  overlap-volume potential at a moderately dense random configuration,

with both the brute-force and the cell-list broad phase (which must give the
same ``H``).  Also: the metric derivative of the paper's Eq. (2) form,
``∂U/∂g = -½ V h⁻¹ σ_int h⁻¹``, equals the exact one exactly when ``σ_int`` is
symmetric; and a rigid rotation of the whole packing leaves ``H``, ``U``,
``p_int`` and the stress invariants unchanged.
"""
from __future__ import annotations

import numpy as np
import pytest

from granular import registry
from granular.broadphase.brute import BruteForce
from granular.broadphase.celllist import CellList
from granular.enthalpy import EnthalpyProblem, metric_derivative_internal
from granular.kernels.rotation import quat_to_matrix_np, random_quaternions
from granular.state import State

from conftest import rotation_matrix

RTOL = 1e-6          # required relative accuracy of the analytic gradient
STEP = 1e-6          # relative finite-difference step

CELLS = [
    ("variable", {}),
    ("masked", {"free": ["xx"]}),
    ("masked", {"free": ["zz", "xy"]}),
    ("masked", {"free": ["yz", "xz", "xy"]}),
    ("masked", {"free": ["xx", "yy", "zz", "yz", "xz", "xy"]}),
    ("fixed-shape", {}),
    ("fixed", {}),
]
CELL_IDS = [k + ("-" + "-".join(kw["free"]) if kw else "") for k, kw in CELLS]
BROAD = {"brute-force": BruteForce, "cell-list": CellList}


# --------------------------------------------------------------------------- configurations
def _skewed_symmetric(diag, rng, skew=0.15):
    a = rng.normal(size=(3, 3))
    s = 0.5 * (a + a.T)
    np.fill_diagonal(s, 0.0)
    d = np.asarray(diag, dtype=float)
    h = np.diag(d) + skew * np.sqrt(np.outer(d, d)) * s
    h = 0.5 * (h + h.T)
    assert np.all(np.linalg.eigvalsh(h) > 0)
    return h


def sphere_state(seed=0) -> State:
    """6 bidisperse spheres (d = 1, 1.4) in a skewed symmetric cell 1.3 wide in x,
    so the large spheres overlap their own periodic images."""
    rng = np.random.default_rng(seed)
    shapes = [registry.create("shapes", {"kind": "sphere", "diameter": 1.0}),
              registry.create("shapes", {"kind": "sphere", "diameter": 1.4})]
    h = _skewed_symmetric([1.3, 2.6, 2.4], rng)
    species = np.array([0, 0, 0, 1, 1, 1])
    return State(h, rng.random((6, 3)), None, species, shapes)


POLY = {
    "tetrahedron": {"kind": "tetrahedron"},
    "cube": {"kind": "cube"},
    "octahedral-0.5": {"kind": "octahedral", "s": 0.5},
}


def poly_state(name, seed=0, n=8, density=0.35) -> State:
    rng = np.random.default_rng(seed)
    shape = registry.create("shapes", POLY[name])
    L = (n * shape.volume / density) ** (1 / 3)
    h = _skewed_symmetric([L, 1.05 * L, 0.95 * L], rng, skew=0.1)
    return State(h, rng.random((n, 3)), random_quaternions(rng, n), np.zeros(n, dtype=int), [shape])


def deviatoric(rng, scale):
    a = rng.normal(size=(3, 3))
    t = 0.5 * (a + a.T)
    t -= np.trace(t) / 3 * np.eye(3)
    return scale * t


def make_problem(state, potential_kind, broad, cell, free, pressure, tau):
    pot = registry.create("potentials", {"kind": potential_kind})
    bp = BROAD[broad]()
    cellobj = registry.create("cells", {"kind": cell, **free})
    return EnthalpyProblem(state, pot, bp, cellobj, pressure, tau)


def perturbed_x(problem, rng, omega=0.4):
    """The problem's start with nonzero rotation vectors (|ω| ~ omega) and a strained cell."""
    x = problem.x0.copy()
    if problem.n_rot:
        w = rng.normal(size=(problem.n_rot, 3))
        w *= omega / np.linalg.norm(w, axis=1, keepdims=True) * rng.uniform(0.5, 1.0, (problem.n_rot, 1))
        x[problem.sl_rot] = w.ravel()
    if problem.cell.n_variables:
        xc = x[problem.sl_cell]
        x[problem.sl_cell] = xc + 0.01 * np.maximum(np.abs(xc), 1.0) * rng.normal(size=xc.shape) \
            if problem.cell.kind != "fixed-shape" else xc * 1.02
    return x


def fd_gradient(problem, x, scale):
    g = np.empty_like(x)
    for k in range(len(x)):
        dx = STEP * scale[k]
        xp, xm = x.copy(), x.copy()
        xp[k] += dx
        xm[k] -= dx
        g[k] = (problem.value_and_gradient(xp)[0] - problem.value_and_gradient(xm)[0]) / (2 * dx)
    return g


def variable_scales(problem, x):
    scale = np.ones_like(x)
    if problem.cell.kind == "masked":
        g = problem.cell.metric(x[problem.sl_cell])
        scale[problem.sl_cell] = np.max(np.diag(g))
    return scale


def assert_gradient(problem, x):
    H, grad = problem.value_and_gradient(x)
    assert np.isfinite(H)
    fd = fd_gradient(problem, x, variable_scales(problem, x))
    blocks = {"lattice": problem.sl_pos, "rotation": problem.sl_rot, "cell": problem.sl_cell}
    checked = []
    for name, sl in blocks.items():
        a, b = grad[sl], fd[sl]
        if not len(a):
            continue
        size = np.max(np.abs(a))
        assert size > 0, f"{name}: zero gradient, nothing tested"
        err = np.max(np.abs(a - b)) / size
        assert err <= RTOL, f"{name} gradient: relative error {err:.2e} > {RTOL:g}\nexact {a}\nfd    {b}"
        checked.append(name)
    return checked


# --------------------------------------------------------------------------- spheres
@pytest.mark.parametrize("broad", list(BROAD))
@pytest.mark.parametrize("with_tau", [False, True], ids=["hydrostatic", "deviatoric"])
@pytest.mark.parametrize("cell,free", CELLS, ids=CELL_IDS)
def test_sphere_gradient(cell, free, with_tau, broad):
    rng = np.random.default_rng(11)
    state = sphere_state()
    p = 0.05
    tau = deviatoric(rng, 0.3 * p) if with_tau else None
    problem = make_problem(state, "harmonic", broad, cell, free, p, tau)
    x = perturbed_x(problem, rng)
    checked = assert_gradient(problem, x)
    assert "lattice" in checked
    assert ("cell" in checked) == (cell != "fixed")


def test_spheres_meet_their_own_images():
    """The sphere configuration above really exercises self-image contacts."""
    state = sphere_state().symmetrized()
    pot = registry.create("potentials", {"kind": "harmonic"}).bind(state.shapes, state.species)
    radii = np.array([0.5 * s.diameter for s in state.shapes])[state.species]
    pl = BruteForce().pairs(state.fractional, state.cell, radii, 0.0)
    c = pot.contacts(state.positions, None, state.cell, pl.i, pl.j, pl.shift)
    assert np.any(c.i == c.j), "no grain overlaps its own image"
    assert len(c.i) > len(state.species)


# --------------------------------------------------------------------------- polyhedra
@pytest.mark.parametrize("broad", list(BROAD))
@pytest.mark.parametrize("with_tau", [False, True], ids=["hydrostatic", "deviatoric"])
@pytest.mark.parametrize("cell,free", CELLS, ids=CELL_IDS)
@pytest.mark.parametrize("shape", list(POLY))
def test_polyhedron_gradient(shape, cell, free, with_tau, broad):
    rng = np.random.default_rng(5)
    state = poly_state(shape)
    p = 0.02
    tau = deviatoric(rng, 0.3 * p) if with_tau else None
    problem = make_problem(state, "overlap-volume", broad, cell, free, p, tau)
    x = perturbed_x(problem, rng)
    e = problem._evaluate(x)
    assert e["ev"].n_contacts >= 4, "configuration too dilute to test the potential"
    checked = assert_gradient(problem, x)
    assert "lattice" in checked and "rotation" in checked
    assert ("cell" in checked) == (cell != "fixed")


# --------------------------------------------------------------------------- broad phases agree
@pytest.mark.parametrize("config", ["spheres", *POLY])
def test_broad_phases_give_identical_H(config):
    rng = np.random.default_rng(3)
    tau = deviatoric(rng, 0.01)
    values = {}
    for broad in BROAD:
        if config == "spheres":
            problem = make_problem(sphere_state(), "harmonic", broad, "variable", {}, 0.05, tau)
        else:
            problem = make_problem(poly_state(config), "overlap-volume", broad, "variable", {}, 0.02, tau)
        x = perturbed_x(problem, np.random.default_rng(9))
        H, g = problem.value_and_gradient(x)
        ev = problem._evaluate(x)["ev"]
        values[broad] = (H, g, ev.energy, ev.n_contacts, ev.virial)
    (Ha, ga, Ua, na, Wa), (Hb, gb, Ub, nb, Wb) = values.values()
    assert na == nb and na > 0
    # the same pairs, canonically ordered by both broad phases: the same H bit for bit
    assert Ha == Hb
    assert Ua == Ub
    np.testing.assert_allclose(ga, gb, rtol=1e-10, atol=1e-12 * np.max(np.abs(ga)))
    np.testing.assert_allclose(Wa, Wb, rtol=1e-10, atol=1e-12 * np.max(np.abs(Wa)))


# --------------------------------------------------------------------------- paper's Eq. (2)
def _paper_metric_derivative(problem, x):
    """``D = ½ V h⁻¹ (p I - σ_int) h⁻¹ + T`` (the paper's Eq. (2) form; h symmetric)."""
    e = problem._evaluate(x)
    h, V = e["h"], e["V"]
    sigma = e["ev"].virial / V
    hinv = np.linalg.inv(h)
    return 0.5 * V * hinv @ (problem.pressure * np.eye(3) - sigma) @ hinv + problem.T, e["D"], sigma


def test_paper_form_matches_exact_for_symmetric_stress():
    """Spheres: central forces, σ_int symmetric, the two forms agree."""
    rng = np.random.default_rng(2)
    problem = make_problem(sphere_state(), "harmonic", "brute-force", "variable", {}, 0.05,
                           deviatoric(rng, 0.01))
    x = perturbed_x(problem, rng)
    Dp, D, sigma = _paper_metric_derivative(problem, x)
    assert np.max(np.abs(sigma - sigma.T)) <= 1e-13 * np.max(np.abs(sigma))
    np.testing.assert_allclose(Dp, D, rtol=0, atol=1e-10 * np.max(np.abs(D)))


def test_paper_form_differs_for_asymmetric_stress():
    """Polyhedra away from torque balance: σ_int is not symmetric and only the exact
    (Sylvester) form matches finite differences of H in the metric."""
    rng = np.random.default_rng(4)
    problem = make_problem(poly_state("cube"), "overlap-volume", "brute-force", "masked",
                           {"free": ["xx", "yy", "zz", "yz", "xz", "xy"]}, 0.02, None)
    x = perturbed_x(problem, rng)
    Dp, D, sigma = _paper_metric_derivative(problem, x)
    asym = np.max(np.abs(sigma - sigma.T)) / np.max(np.abs(sigma))
    assert asym > 1e-3
    # finite differences of H in the raw metric entries (masked-all ⇒ ∂H/∂g_ab = w_ab D_ab)
    fd = fd_gradient(problem, x, variable_scales(problem, x))[problem.sl_cell]
    w = np.array([1, 1, 1, 2, 2, 2.0])
    idx = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
    exact = np.array([w[k] * D[a, b] for k, (a, b) in enumerate(idx)])
    paper = np.array([w[k] * Dp[a, b] for k, (a, b) in enumerate(idx)])
    size = np.max(np.abs(exact))
    assert np.max(np.abs(fd - exact)) / size <= RTOL
    assert np.max(np.abs(fd - paper)) / size > 100 * RTOL


def test_sylvester_solution_properties():
    """``metric_derivative_internal``: symmetric, solves h X + X h = sym(-h⁻¹ Wᵀ), and equals
    -½ h⁻¹ W h⁻¹ iff W is symmetric."""
    rng = np.random.default_rng(0)
    h = _skewed_symmetric([1.0, 1.5, 2.0], rng, 0.3)
    hinv = np.linalg.inv(h)
    W = rng.normal(size=(3, 3))
    Ws = 0.5 * (W + W.T)
    for M in (W, Ws):
        X = metric_derivative_internal(h, M)
        np.testing.assert_allclose(X, X.T, atol=1e-14)
        rhs = -np.linalg.solve(h, M.T)
        np.testing.assert_allclose(h @ X + X @ h, 0.5 * (rhs + rhs.T), atol=1e-13)
    np.testing.assert_allclose(metric_derivative_internal(h, Ws), -0.5 * hinv @ Ws @ hinv, atol=1e-13)
    assert np.max(np.abs(metric_derivative_internal(h, W) + 0.5 * hinv @ Ws @ hinv)) > 1e-3


# --------------------------------------------------------------------------- rigid rotations
def _invariants(problem):
    res = problem.residuals(problem.x0)
    e = problem._evaluate(problem.x0)
    sigma = e["ev"].virial / e["V"]
    sym = 0.5 * (sigma + sigma.T)
    return dict(H=res["enthalpy"], U=res["energy"], p_int=res["p_int"], V=res["volume"],
                eig=np.linalg.eigvalsh(sym), J2=float(np.sum((sym - np.trace(sym) / 3 * np.eye(3)) ** 2)),
                tau=res["max_shear_ratio"])


def _rotated(state: State, R: np.ndarray) -> State:
    """The whole packing rotated by R: cell h → R h (positions follow, s unchanged),
    orientations q → R q."""
    q = None
    if state.orientations is not None:
        from scipy.spatial.transform import Rotation

        rot = Rotation.from_matrix(R) * Rotation.from_quat(state.orientations[:, [1, 2, 3, 0]])
        q = rot.as_quat()[:, [3, 0, 1, 2]]
    return State(R @ state.cell, state.fractional.copy(), q, state.species.copy(), list(state.shapes))


def _assert_invariants_equal(a, b, rtol=1e-12):
    for k in ("H", "U", "p_int", "V", "J2", "tau"):
        assert b[k] == pytest.approx(a[k], rel=rtol, abs=0), k
    np.testing.assert_allclose(b["eig"], a["eig"], rtol=0, atol=rtol * np.max(np.abs(a["eig"])))


@pytest.mark.parametrize("config", ["spheres", "tetrahedron", "octahedral-0.5"])
def test_rigid_rotation_invariance(config):
    rng = np.random.default_rng(8)
    if config == "spheres":
        state, kind, p = sphere_state(), "harmonic", 0.05
    else:
        state, kind, p = poly_state(config), "overlap-volume", 0.02
    # a generic (non-symmetric) cell: rotate the symmetric one first
    state = _rotated(state, rotation_matrix(rng))
    ref = None
    for trial in range(4):
        R = np.eye(3) if trial == 0 else rotation_matrix(rng)
        rotated = _rotated(state, R).symmetrized()
        assert np.allclose(rotated.cell, rotated.cell.T, atol=1e-13)
        problem = make_problem(rotated, kind, "brute-force", "variable", {}, p, None)
        inv = _invariants(problem)
        assert inv["U"] > 0 and inv["p_int"] != 0
        if ref is None:
            ref = inv
        else:
            _assert_invariants_equal(ref, inv)


def test_rotation_invariance_of_the_potential_itself():
    """U and the virial's invariants under r → R r, q → R q, h → R h, without symmetrizing."""
    rng = np.random.default_rng(12)
    state = poly_state("cube", density=0.4)
    pot = registry.create("potentials", {"kind": "overlap-volume"}).bind(state.shapes, state.species)
    radii = np.array(pot.interaction_radii)
    pl = BruteForce().pairs(state.fractional, state.cell, radii, 0.0)
    ev0 = pot.evaluate(state.positions, state.orientations, state.cell, pl.i, pl.j, pl.shift)
    assert ev0.energy > 0
    R = rotation_matrix(rng)
    rs = _rotated(state, R)
    ev1 = pot.evaluate(rs.positions, rs.orientations, rs.cell, pl.i, pl.j, pl.shift)
    assert ev1.energy == pytest.approx(ev0.energy, rel=1e-12, abs=0)
    np.testing.assert_allclose(ev1.forces, ev0.forces @ R.T, rtol=0, atol=1e-11 * np.abs(ev0.forces).max())
    np.testing.assert_allclose(ev1.virial, R @ ev0.virial @ R.T, rtol=0, atol=1e-11 * np.abs(ev0.virial).max())
    # the rotated quaternions really are R·q
    np.testing.assert_allclose(quat_to_matrix_np(rs.orientations[0]), R @ quat_to_matrix_np(state.orientations[0]),
                               atol=1e-14)
