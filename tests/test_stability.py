"""Numerical-stability suite: the engine at the edges of what users ask for.

Every case either converges correctly (``|p_int/p - 1| <= 1e-6``, residuals
below the requested tolerances) or stops cleanly (``converged`` False with a
specific message that names the limit that stopped it: the iteration cap, the
spec's wall-time limit, the flow guard or the line search giving up; no test
asserts on elapsed time) — never NaN, never a hang, never a silent wrong answer.  Known defects are strict ``xfail`` tests that name the bug.

Fast part (default, small N, well under a minute of CPU); the minutes-long
cases are marked ``slow`` (``pytest -m slow``).  Each case prints one
``STABILITY`` line (run with ``-s`` to see them); docs/stability.md tabulates
them.  Bad input (spec and CLI errors) is covered by tests/test_spec.py and
tests/test_cli.py and is not repeated here.
"""
from __future__ import annotations

import itertools
import json
import math
import time

import numpy as np
import pytest

import granular
from granular import registry
from granular.potentials.base import bound
from granular.simulation import Simulation
from granular.state import State

from conftest import rotation_matrix

TOL = 1e-6
Z3 = np.zeros((3, 3))
SPHERES = [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 8},
           {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 8}]
TET = {"kind": "tetrahedron"}
#: residual keys of a summary (may be +inf only while there are no contacts)
RESIDUALS = ("force_residual", "torque_residual", "stress_residual")


# --------------------------------------------------------------------------- helpers
def grains(shape: dict, count: int) -> list[dict]:
    return [{"shape": shape, "count": count}]


def box(a: float, b: float, c: float) -> dict:
    """An a × b × c box through the general ``polyhedron`` shape."""
    return {"kind": "polyhedron",
            "vertices": [[x * a / 2, y * b / 2, z * c / 2] for x, y, z in itertools.product((-1, 1), repeat=3)]}


def hexagonal_prism(diameter: float, height: float) -> dict:
    r = diameter / 2
    return {"kind": "polyhedron",
            "vertices": [[r * math.cos(k * math.pi / 3), r * math.sin(k * math.pi / 3), z * height / 2]
                         for k in range(6) for z in (-1, 1)]}


def flat_tetrahedron(height: float) -> dict:
    """A regular triangle (unit circumradius) and an apex ``height`` above its centre."""
    return {"kind": "polyhedron",
            "vertices": [[1, 0, 0], [-0.5, 0.75 ** 0.5, 0], [-0.5, -(0.75 ** 0.5), 0], [0, 0, height]]}


def sphere_hull(n: int, seed: int = 3) -> dict:
    """Convex hull of ``n`` random points on the unit sphere (≈ 2n triangular faces)."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return {"kind": "polyhedron", "vertices": v.tolist()}


def spec_of(grain_list, pressure, seed=1, **extra) -> dict:
    spec = {"seed": seed, "grains": grain_list, "stress": {"pressure": pressure}}
    spec.update(extra)
    return spec


def record(case: str, summary: dict, wall: float, **more) -> None:
    keys = ("converged", "message", "density", "pressure_ratio", "max_shear_ratio", "force_residual",
            "torque_residual", "stress_residual", "iterations", "n_contacts")
    alias = {"force_residual": "force", "torque_residual": "torque", "stress_residual": "stress"}
    row = {k: summary.get(k, summary.get(alias.get(k, k))) for k in keys}
    row.update(more)
    row["wall_s"] = round(wall, 3)
    print(f"STABILITY {case} {json.dumps(row, default=float)}")


def run_case(case: str, spec: dict, **more):
    t = time.perf_counter()
    result = granular.run(spec)
    wall = time.perf_counter() - t
    record(case, result.summary, wall, **more)
    assert_finite(result)
    return result, wall


def assert_finite(result) -> None:
    """No NaN anywhere; +inf only as a residual of a state without contacts."""
    s = result.summary
    for k, v in s.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        assert not math.isnan(v), f"summary[{k!r}] is NaN"
        if math.isinf(v):
            assert k in RESIDUALS and s.get("n_contacts", 0) == 0 and not s["converged"], \
                f"summary[{k!r}] is {v} with {s.get('n_contacts')} contacts"
    assert np.isfinite(np.asarray(s.get("cell", result.state.cell), dtype=float)).all()
    st = result.state
    assert np.isfinite(st.cell).all() and np.isfinite(st.fractional).all()
    if st.orientations is not None:
        assert np.isfinite(st.orientations).all()
        np.testing.assert_allclose(np.linalg.norm(st.orientations, axis=1), 1.0, atol=1e-12)
    assert abs(np.linalg.det(st.cell)) > 0
    for col, arr in result.history.items():
        a = np.asarray(arr, dtype=float)
        assert not np.isnan(a).any(), f"history[{col!r}] has NaN"


def assert_converged(result, pressure, force=1e-8, stress=1e-8, shear=True) -> None:
    s = result.summary
    assert s["converged"] is True, s.get("message")
    assert s["message"] == "converged"
    assert abs(s["pressure_ratio"] - 1) <= TOL, s["pressure_ratio"]
    assert s["pressure_ext"] == pytest.approx(pressure, rel=1e-15)
    assert s["force_residual"] <= force and s["torque_residual"] <= force
    assert s["stress_residual"] <= stress
    if shear:
        assert s["max_shear_ratio"] <= TOL
    assert s["n_contacts"] > 0
    assert result.state.density == pytest.approx(s["density"], rel=1e-12)


#: The messages of the stops that bound a run (its own limits, no assert on elapsed time).
ITERATION_CAP = "maximum number of iterations reached"
WALL_LIMIT = "wall time limit"
LINE_SEARCH = "line search failed"
FLOWED = "the cell stretched by a principal strain"
GAS_UNDER_SHEAR = "cannot carry shear stress"  # σ_int ≠ σ_ext after the bounded re-basings (#14)


def assert_clean_stop(result, *reasons: str) -> None:
    """Unconverged, with a message that names one of ``reasons`` (the run stopped on one of
    the limits that bound it, not by chance or by a hang)."""
    s = result.summary
    assert s["converged"] is False
    msg = s.get("message", "")
    assert isinstance(msg, str) and msg and msg != "converged"
    assert any(r in msg for r in reasons), f"stopped with {msg!r}, expected one of {reasons}"


def problem_of(spec: dict, state: State, pressure: float, deviatoric=Z3):
    sim = Simulation(spec)
    return sim, sim.problem(state, pressure, deviatoric)


def minimize(problem, max_iterations=50_000):
    opt = registry.create("optimizers", {"kind": "lbfgs"})
    t = time.perf_counter()
    res = opt.minimize(problem, problem.x0, max_iterations=max_iterations)
    return res, problem.residuals(res.x), time.perf_counter() - t


def overlap_fractions(result) -> np.ndarray:
    """Overlap volume / V_p of every contact of a polyhedron packing's final state."""
    sim = Simulation(result.spec)
    st = result.state
    pot = bound(sim.potential, st.shapes, st.species)
    radii = np.array(pot.interaction_radii)
    pl = registry.create("broadphases", {"kind": "brute-force"}).pairs(st.fractional, st.cell, radii, 0.0)
    c = pot.contacts(st.positions, st.orientations, st.cell, pl.i, pl.j, pl.shift)
    vols = np.array([s.volume for s in st.shapes])[st.species]
    return c.overlap / (0.5 * (vols[c.i] + vols[c.j]))


# --------------------------------------------------------------------------- pressure range
@pytest.mark.parametrize("pressure,phi0", [(1e-6, 0.5), (1e-4, 0.001), (1e-2, 0.001), (1e-1, 0.001)])
def test_pressure_range_spheres(pressure, phi0):
    r, _ = run_case(f"spheres-16 p={pressure:g}",
                    spec_of(SPHERES, pressure, initial={"kind": "random", "density": phi0}))
    assert_converged(r, pressure)
    assert 0.55 < r.summary["density"] < 1.2


def test_lowest_pressure_spheres_stop_cleanly():
    """p = 1e-8 ε/d³: contacts overlap by ~1e-8 d, so force balance to 1e-8 of the contact
    force needs positions to ~1e-16 d — below double precision.  Bounded by max_iterations the
    run must stop unconverged, finite, with a message."""
    r, _ = run_case("spheres-16 p=1e-8 (capped)",
                       spec_of(SPHERES, 1e-8, initial={"kind": "random", "density": 0.5},
                               convergence={"max_iterations": 3000}))
    assert_clean_stop(r, ITERATION_CAP, LINE_SEARCH)
    assert r.summary["iterations"] <= 3000
    if ITERATION_CAP in r.summary["message"]:
        assert r.summary["iterations"] == 3000


@pytest.mark.parametrize("pressure", [1e-4, 1e-1])
def test_pressure_range_tetrahedra(pressure):
    r, _ = run_case(f"tetrahedra-8 p={pressure:g}", spec_of(grains(TET, 8), pressure))
    assert_converged(r, pressure)
    frac = overlap_fractions(r)
    if pressure == 1e-1:
        # deep overlaps: the largest pair overlap is a large fraction of a grain's volume
        assert frac.max() > 0.1, frac.max()
        assert r.summary["density"] > 1.5
    assert np.isfinite(frac).all() and frac.max() < 1.0


# --------------------------------------------------------------------------- shapes
def test_octahedral_s0_is_octahedron_and_jams():
    shape = granular.shapes.create("octahedral", s=0.0)
    assert len(shape.vertices) == 6
    r, _ = run_case("octahedral s=0, 8", spec_of(grains({"kind": "octahedral", "s": 0.0}, 8), 1e-4))
    assert_converged(r, 1e-4)


def test_octahedral_s1_is_cube_and_stops_cleanly():
    """s = 1 is exactly the cube.  8 randomly started cubes crystallize; the force residual then
    falls very slowly (measured: 1e-5 after 200 000 iterations, 2 min), so a capped run must stop
    cleanly.  (The exact cube crystal converges in a few iterations: see the degenerate cases.)"""
    shape = granular.shapes.create("octahedral", s=1.0)
    assert len(shape.vertices) == 8
    np.testing.assert_allclose(np.sort(np.abs(shape.vertices).ravel()), 0.5, atol=1e-12)
    r, _ = run_case("octahedral s=1 (cube), 8, capped",
                       spec_of(grains({"kind": "octahedral", "s": 1.0}, 8), 1e-4,
                               convergence={"max_iterations": 3000}))
    s = r.summary
    if s["converged"]:
        assert_converged(r, 1e-4)
    else:
        assert_clean_stop(r, ITERATION_CAP)
        assert s["iterations"] == 3000


@pytest.mark.parametrize("case,shape,conv", [
    ("needle 10x1x1 box", box(10, 1, 1), {}),
    ("hexagonal plate d/h=10", hexagonal_prism(1.0, 0.1), {"force": 1e-6, "stress": 1e-7}),
    ("flat tetrahedron h/r=0.1", flat_tetrahedron(0.1), {"force": 1e-6, "stress": 1e-7}),
    ("120-point sphere hull", sphere_hull(120), {}),
])
def test_extreme_shapes(case, shape, conv):
    built = registry.create("shapes", shape)
    assert built.volume == pytest.approx(1.0, rel=1e-12)
    if "hull" in case:
        assert len(built.faces) >= 100
    r, _ = run_case(f"{case}, 6", spec_of(grains(shape, 6), 1e-4, convergence=conv))
    assert_converged(r, 1e-4, force=conv.get("force", 1e-8), stress=conv.get("stress", 1e-8))


# --------------------------------------------------------------------------- stiffness contrast
def test_bidisperse_spheres_size_ratio_5():
    g = [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 14},
         {"shape": {"kind": "sphere", "diameter": 5.0}, "count": 2}]
    r, _ = run_case("spheres 14×d1 + 2×d5", spec_of(g, 1e-3))
    assert_converged(r, 1e-3)


def test_bidisperse_tetrahedra_size_ratio_5():
    g = grains(TET, 8) + grains({"kind": "tetrahedron", "volume": 125.0}, 1)
    r, _ = run_case("tetrahedra 8×V1 + 1×V125", spec_of(g, 1e-4))
    assert_converged(r, 1e-4)


def test_mixture_cubes_tetrahedra():
    r, _ = run_case("4 cubes + 4 tetrahedra", spec_of(grains({"kind": "cube"}, 4) + grains(TET, 4), 1e-4))
    assert_converged(r, 1e-4)


# --------------------------------------------------------------------------- tiny systems
@pytest.mark.parametrize("n", [1, 2, 3])
def test_tiny_sphere_systems(n):
    r, _ = run_case(f"spheres N={n}", spec_of(grains({"kind": "sphere", "diameter": 1.0}, n), 1e-3))
    assert_converged(r, 1e-3)
    # a grain meets its own images: N = 1 has only self-image contacts
    if n == 1:
        assert r.summary["n_contacts"] >= 3


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tiny_tetrahedron_systems(n):
    r, _ = run_case(f"tetrahedra N={n}", spec_of(grains(TET, n), 1e-4))
    assert_converged(r, 1e-4)
    # a cell thinner than a grain is flagged: the packing is a film touching its own images
    assert r.summary["cell_width_ratio"] < 1 and "own periodic images" in r.summary["warning"]


def test_bulk_packing_has_no_thin_cell_warning():
    r, _ = run_case("spheres N=64", spec_of(grains({"kind": "sphere", "diameter": 1.0}, 64), 1e-3))
    assert r.summary["cell_width_ratio"] > 1 and "warning" not in r.summary


def fcc_radius(p: float) -> float:
    """Contact distance r of a harmonic fcc crystal (σ = ε = 1) at pressure p:
    p = 2√2 (1 - r)/r², solved by Newton."""
    r = 1.0
    for _ in range(60):
        f = 2 * math.sqrt(2) * (1 - r) / r ** 2 - p
        df = 2 * math.sqrt(2) * (-1 / r ** 2 - 2 * (1 - r) / r ** 3)
        r -= f / df
    return r


def test_single_sphere_fcc_exact_contact_matches_analytic_density():
    """One sphere in the fcc primitive cell, exactly touching its 12 images: no overlap at the
    start beyond rounding, then compressed to the analytic density of a harmonic fcc crystal.

    "Exactly touching" holds to rounding only: the cell is made symmetric first (h = R h_s, an
    eigendecomposition), so an image distance can come out an ulp short of 1, which counts a
    contact of energy ~1e-32 (the bits depend on the eigensolver's rounding)."""
    spec = spec_of(grains({"kind": "sphere", "diameter": 1.0}, 1), 1e-3,
                   convergence={"force": 1e-10, "stress": 1e-10})
    h = np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]) / math.sqrt(2)      # nearest image at distance 1
    sim = Simulation(spec)
    pb = sim.problem(State(h, np.array([[0.3, 0.3, 0.3]]), None, np.zeros(1, int), sim.shapes), 1e-3, Z3)
    r0 = pb.residuals(pb.x0)
    assert r0["energy"] <= 1e-28                             # overlaps of at most a few ulps
    res, rr, wall = minimize(pb)
    record("1 sphere, fcc cell at exact contact", {**rr, "converged": res.converged, "message": res.message,
                                                   "iterations": res.iterations}, wall)
    assert res.converged and rr["n_contacts"] == 6          # 12 image contacts, listed once per ±n
    r = fcc_radius(1e-3)
    phi = (math.pi / 6) / (r ** 3 / math.sqrt(2))
    assert rr["density"] == pytest.approx(phi, rel=1e-9)
    assert abs(rr["pressure_ratio"] - 1) <= 1e-9


# --------------------------------------------------------------------------- starts
@pytest.mark.parametrize("case,grain_list,p", [("spheres-16", SPHERES, 1e-3), ("tetrahedra-8", grains(TET, 8), 1e-4)])
def test_very_dilute_start(case, grain_list, p):
    r, _ = run_case(f"{case} φ0=1e-4", spec_of(grain_list, p, initial={"kind": "random", "density": 1e-4}))
    assert_converged(r, p)
    assert r.history["density"][0] < 1e-3


@pytest.mark.parametrize("case,grain_list,p", [("spheres-16", SPHERES, 1e-3), ("tetrahedra-8", grains(TET, 8), 1e-4)])
def test_overcompressed_start_expands(case, grain_list, p):
    r, _ = run_case(f"{case} φ0=0.95", spec_of(grain_list, p, initial={"kind": "random", "density": 0.95}))
    assert_converged(r, p)
    # the cell expanded (deep overlaps relaxed) instead of blowing up
    assert r.summary["density"] < 0.95
    assert r.summary["density"] > 0.5


# --------------------------------------------------------------------------- degenerate geometry
def cube_crystal(sim, n_side=2, gap=0.0):
    a = 1.0 + gap
    frac = (np.array(list(itertools.product(range(n_side), repeat=3)), float) + 0.5) / n_side
    n = len(frac)
    return State(np.eye(3) * a * n_side, frac, np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros(n, int), sim.shapes)


def test_simple_cubic_cube_crystal_in_exact_face_contact():
    spec = spec_of(grains({"kind": "cube"}, 8), 1e-4)
    sim = Simulation(spec)
    pb = sim.problem(cube_crystal(sim), 1e-4, Z3)
    r0 = pb.residuals(pb.x0)
    assert r0["energy"] == 0.0 and r0["n_contacts"] == 0 and math.isfinite(r0["enthalpy"])
    f, g = pb.value_and_gradient(pb.x0)
    assert np.isfinite(f) and np.isfinite(g).all()
    res, rr, wall = minimize(pb)
    record("8 cubes, sc crystal, exact face contact",
           {**rr, "converged": res.converged, "message": res.message, "iterations": res.iterations}, wall)
    assert res.converged, res.message
    assert abs(rr["pressure_ratio"] - 1) <= TOL and rr["max_shear_ratio"] <= TOL
    # the crystal stays a crystal: every centroid keeps its lattice site and orientation
    st = pb.state(res.x)
    np.testing.assert_allclose(st.fractional, cube_crystal(sim).fractional, atol=1e-9)
    # face-face contacts, V = A δ (A = 1): H per cube = 3·¼ Y δ² + p a³, a = 1 - δ,
    # so at the minimum δ = 2 p a² / Y
    a = st.cell[0, 0] / 2
    assert 1.0 - a == pytest.approx(2e-4 * a * a, rel=1e-6)


def test_exactly_touching_sphere_pair_has_no_force():
    spec = spec_of(grains({"kind": "sphere", "diameter": 1.0}, 2), 1e-3)
    sim = Simulation(spec)
    st = State(np.eye(3) * 3.0, np.array([[0.2, 0.5, 0.5], [0.2 + 1 / 3, 0.5, 0.5]]), None, np.zeros(2, int),
               sim.shapes)
    pb = sim.problem(st, 1e-3, Z3)
    assert np.linalg.norm(st.positions[1] - st.positions[0]) == 1.0
    r0 = pb.residuals(pb.x0)
    f, g = pb.value_and_gradient(pb.x0)
    assert r0["energy"] == 0.0 and np.isfinite(g).all()
    assert np.all(g[:6] == 0.0)
    res, rr, wall = minimize(pb)
    record("2 spheres at exact contact", {**rr, "converged": res.converged, "message": res.message,
                                         "iterations": res.iterations}, wall)
    assert res.converged and abs(rr["pressure_ratio"] - 1) <= TOL


def test_coincident_sphere_centres_are_not_reported_converged():
    spec = spec_of(grains({"kind": "sphere", "diameter": 1.0}, 2), 1e-3)
    sim = Simulation(spec)
    st = State(np.eye(3) * 1.5, np.full((2, 3), 0.5), None, np.zeros(2, int), sim.shapes)
    pb = sim.problem(st, 1e-3, Z3)
    res, rr, wall = minimize(pb, max_iterations=2000)
    record("2 spheres, coincident centres", {**rr, "converged": res.converged, "message": res.message,
                                             "iterations": res.iterations}, wall)
    d = pb.state(res.x).fractional
    separated = not np.array_equal(d[0], d[1])
    assert separated or not res.converged
    assert not res.converged and res.message  # a clean stop (the run loop explains it, see below)
    assert pb.coincident_pairs(res.x) == 1


def test_coincident_tetrahedra_are_not_reported_converged():
    spec = spec_of(grains(TET, 2), 1e-4)
    sim = Simulation(spec)
    st = State(np.eye(3) * 3.0, np.full((2, 3), 0.5), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros(2, int),
               sim.shapes)
    pb = sim.problem(st, 1e-4, Z3)
    with np.errstate(all="ignore"):
        res, rr, wall = minimize(pb, max_iterations=2000)
    record("2 tetrahedra, coincident centroids", {**rr, "converged": res.converged, "message": res.message,
                                                  "iterations": res.iterations}, wall)
    assert all(math.isfinite(rr[k]) for k in ("energy", "p_int", "density"))
    d = pb.state(res.x).fractional
    assert not np.array_equal(d[0], d[1]) or not res.converged


def test_summary_has_no_nan_without_contacts():
    p = 1e-3
    spec = spec_of(SPHERES, p, stress={"pressure": p, "deviatoric": [[0, 2 * p, 0], [2 * p, 0, 0], [0, 0, 0]]},
                   convergence={"max_iterations": 3000})
    r = granular.run(spec)
    assert r.summary["n_contacts"] == 0
    bad = [k for k, v in r.summary.items() if isinstance(v, float) and math.isnan(v)]
    assert not bad, bad


# --------------------------------------------------------------------------- skewed cells
UNIMODULAR = np.array([[1, 2, 0], [0, 1, 3], [0, 0, 1]]) @ np.array([[1, 0, 0], [-2, 1, 0], [1, 0, 1]])


def twin(state: State, M: np.ndarray) -> State:
    """The same packing in the cell ``h·M`` (``det M = 1``), ``s' = M⁻¹ s``."""
    assert round(np.linalg.det(M)) == 1
    q = None if state.orientations is None else state.orientations.copy()
    return State(state.cell @ M, state.fractional @ np.linalg.inv(M).T, q, state.species.copy(), state.shapes)


@pytest.fixture(scope="module")
def jammed():
    """Small jammed packings (converged to 1e-6) to perturb."""
    out = {}
    for name, g, p in (("spheres", SPHERES, 1e-3), ("tetrahedra", grains(TET, 8), 1e-4)):
        spec = spec_of(g, p, seed=3, convergence={"force": 1e-6, "stress": 1e-6})
        r = granular.run(spec)
        assert r.summary["converged"]
        out[name] = (spec, r.state, p)
    return out


@pytest.mark.parametrize("name", ["spheres", "tetrahedra"])
def test_skewed_twin_cell_same_pairs_and_energy(jammed, name):
    spec, st, p = jammed[name]
    st2 = twin(st, UNIMODULAR)
    off = np.abs(st2.cell - np.diag(np.diag(st2.cell))).max() / np.abs(np.diag(st2.cell)).min()
    assert off > 1.9                                    # strongly skewed representation
    vals = {}
    for bp in ("cell-list", "brute-force"):
        for label, s in (("h", st), ("hM", st2)):
            sim, pb = problem_of(dict(spec, broad_phase={"kind": bp}), s, p)
            rr = pb.residuals(pb.x0)
            vals[bp, label] = rr
    ref = vals["brute-force", "h"]
    for key, rr in vals.items():
        assert rr["n_contacts"] == ref["n_contacts"], key
        assert rr["energy"] == pytest.approx(ref["energy"], rel=1e-9), key
        assert rr["p_int"] == pytest.approx(ref["p_int"], rel=1e-9), key
    # within one cell representation, the two broad phases agree exactly
    for label in ("h", "hM"):
        assert vals["cell-list", label]["energy"] == vals["brute-force", label]["energy"]


def test_skewed_cell_random_start_converges():
    """Random spheres in a cell with off-diagonals 2.5× the diagonal, φ0 = 0.3."""
    spec = spec_of(SPHERES, 1e-3)
    sim = Simulation(spec)
    h = np.array([[1, 2.5, 2.5], [0, 1, 2.5], [0, 0, 1.0]])
    vol = sum(sim.shapes[k].volume for k in sim.species)
    h = h * (vol / 0.3 / np.linalg.det(h)) ** (1 / 3)
    st = State(h, np.random.default_rng(5).random((16, 3)), None, sim.species.copy(), sim.shapes)
    e = {}
    for bp in ("cell-list", "brute-force"):
        _, pb = problem_of(dict(spec, broad_phase={"kind": bp}), st, 1e-3)
        e[bp] = pb.residuals(pb.x0)
    assert e["cell-list"]["n_contacts"] == e["brute-force"]["n_contacts"] > 0
    assert e["cell-list"]["energy"] == e["brute-force"]["energy"]
    pb = sim.problem(st, 1e-3, Z3)
    res, rr, wall = minimize(pb)
    record("16 spheres, skewed cell (off-diag 2.5×), φ0=0.3",
           {**rr, "converged": res.converged, "message": res.message, "iterations": res.iterations}, wall)
    assert res.converged, res.message
    assert abs(rr["pressure_ratio"] - 1) <= TOL and rr["max_shear_ratio"] <= TOL


# --------------------------------------------------------------------------- deviatoric > pressure
def write_initial(path, spec, state):
    from granular.io.hdf5 import write_run

    write_run(path, spec_json=json.dumps(spec), state=state, history={}, summary={}, provenance={},
              stages=[], complete=True)
    return str(path)


@pytest.mark.parametrize("start", ["dilute", "jammed"])
def test_deviatoric_twice_the_pressure_stops_cleanly(jammed, tmp_path, start):
    """τ_xy = 2p: a frictionless packing cannot carry it, the cell flows.  The run must stop
    (max_iterations, wall time, the cell-strain guard, or σ_int ≠ σ_ext after the bounded
    re-basings of the reference cell), unconverged, finite, with a message."""
    spec0, st, p = jammed["spheres"]
    spec = spec_of(SPHERES, p, stress={"pressure": p, "deviatoric": [[0, 2 * p, 0], [2 * p, 0, 0], [0, 0, 0]]},
                   convergence={"max_iterations": 3000, "max_wall_time_s": 20})
    if start == "jammed":
        spec["initial"] = {"kind": "file", "path": write_initial(tmp_path / "jammed.h5", spec0, st)}
    r, _ = run_case(f"spheres-16 τxy=2p from {start}", spec)
    assert_clean_stop(r, ITERATION_CAP, WALL_LIMIT, FLOWED, GAS_UNDER_SHEAR)
    assert r.summary["iterations"] <= 3000
    if ITERATION_CAP in r.summary["message"]:
        assert r.summary["iterations"] == 3000


# --------------------------------------------------------------------------- precision
@pytest.mark.parametrize("name,M", [
    ("spheres", np.array([[1, 1, 0], [0, 1, 1], [0, 0, 1]])),
    ("tetrahedra", np.array([[1, 1, 0], [0, 1, 1], [0, 0, 1]])),
    pytest.param("tetrahedra", UNIMODULAR, marks=pytest.mark.slow),
])
def test_unimodular_twin_converges_to_same_density(jammed, name, M):
    """Re-jam at 2p to 1e-10 from a cell and from its unimodular twin h·M: same density to 1e-8."""
    spec, st, p = jammed[name]
    spec = dict(spec, convergence={"force": 1e-10, "stress": 1e-10})
    dens = []
    for label, s in (("h", st), ("hM", twin(st, M))):
        sim, pb = problem_of(spec, s, 2 * p)
        res, rr, wall = minimize(pb)
        record(f"{name} re-jam at 2p from {label} (M offdiag max {int(np.abs(M - np.eye(3)).max())})",
               {**rr, "converged": res.converged, "message": res.message, "iterations": res.iterations}, wall)
        assert res.converged, res.message
        assert abs(rr["pressure_ratio"] - 1) <= 1e-9
        dens.append(rr["density"])
    assert abs(dens[1] - dens[0]) <= 1e-8 * dens[0]


def test_strongly_skewed_twin_sphere_precision_floor(jammed):
    """Spheres in the strongly skewed twin (|h_ij| up to ~15 grain sizes): the force residual
    bottoms out near 1e-9 (round-off of r = h s), so 1e-10 is out of reach; the engine must then
    stop cleanly, and the density must still agree with the untwisted cell to 1e-8."""
    spec, st, p = jammed["spheres"]
    spec = dict(spec, convergence={"force": 1e-10, "stress": 1e-10})
    out = {}
    for label, s in (("h", st), ("hM", twin(st, UNIMODULAR))):
        sim, pb = problem_of(spec, s, 2 * p)
        res, rr, wall = minimize(pb, max_iterations=20_000)
        record(f"spheres re-jam at 2p from {label} (strong twin)",
               {**rr, "converged": res.converged, "message": res.message, "iterations": res.iterations}, wall)
        out[label] = (res, rr)
        assert math.isfinite(rr["force"]) and rr["force"] < 1e-8
        assert res.converged or "line search failed" in res.message
    assert out["h"][0].converged
    assert abs(out["hM"][1]["density"] - out["h"][1]["density"]) <= 1e-8


@pytest.mark.parametrize("name", ["spheres", "tetrahedra"])
def test_rigid_rotation_leaves_energy_and_stress_invariants(jammed, name):
    spec, st, p = jammed[name]
    sim = Simulation(spec)
    pot = bound(sim.potential, st.shapes, st.species)
    radii = np.array(pot.interaction_radii)
    pl = registry.create("broadphases", {"kind": "brute-force"}).pairs(st.fractional, st.cell, radii, 0.0)
    R = rotation_matrix(np.random.default_rng(7))

    def evaluate(cell, q):
        pos = st.fractional @ cell.T
        ev = pot.evaluate(pos, q, cell, pl.i, pl.j, pl.shift)
        V = abs(np.linalg.det(cell))
        sig = ev.virial / V
        lam = np.linalg.eigvalsh(0.5 * (sig + sig.T))
        return ev, lam

    q = st.orientations
    qr = None
    if q is not None:
        from scipy.spatial.transform import Rotation
        qr = (Rotation.from_matrix(R) * Rotation.from_quat(q[:, [1, 2, 3, 0]])).as_quat()[:, [3, 0, 1, 2]]
        qr = np.ascontiguousarray(qr)
    ev0, lam0 = evaluate(st.cell, q)
    ev1, lam1 = evaluate(R @ st.cell, qr)
    assert ev0.n_contacts == ev1.n_contacts > 0
    assert ev1.energy == pytest.approx(ev0.energy, rel=1e-12)
    scale = np.abs(lam0).max()
    np.testing.assert_allclose(lam1, lam0, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(ev1.virial, R @ ev0.virial @ R.T, rtol=0, atol=1e-12 * np.abs(ev0.virial).max())
    # and through the whole problem (which symmetrizes the rotated cell back)
    _, pb0 = problem_of(spec, st, p)
    _, pb1 = problem_of(spec, State(R @ st.cell, st.fractional.copy(), qr, st.species.copy(), st.shapes), p)
    r0, r1 = pb0.residuals(pb0.x0), pb1.residuals(pb1.x0)
    for k in ("energy", "p_int", "enthalpy"):
        assert r1[k] == pytest.approx(r0[k], rel=1e-11), k
    assert r1["max_shear_ratio"] == pytest.approx(r0["max_shear_ratio"], rel=1e-6, abs=1e-12)


# --------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_lowest_pressure_spheres_default_tolerance():
    """p = 1e-8 to the default 1e-8 tolerances: converges or stops on the line-search
    round-off message within a minute (measured: stops at force ~1e-7, |p_int/p-1| ~ 5e-9)."""
    r, _ = run_case("spheres-16 p=1e-8 (default tol, 60 s)",
                       spec_of(SPHERES, 1e-8, initial={"kind": "random", "density": 0.5},
                               convergence={"max_wall_time_s": 60}))
    if r.summary["converged"]:
        assert_converged(r, 1e-8)
    else:
        assert_clean_stop(r, LINE_SEARCH, WALL_LIMIT)


@pytest.mark.slow
@pytest.mark.parametrize("pressure", [1e-8, 1e-6])
def test_low_pressure_tetrahedra(pressure):
    r, _ = run_case(f"tetrahedra-8 p={pressure:g} (φ0=0.5)",
                       spec_of(grains(TET, 8), pressure, initial={"kind": "random", "density": 0.5},
                               convergence={"max_wall_time_s": 120}))
    if r.summary["converged"]:
        assert_converged(r, pressure)
    else:
        assert_clean_stop(r, LINE_SEARCH, WALL_LIMIT)


@pytest.mark.slow
def test_random_cubes_loose_tolerance():
    r, _ = run_case("8 cubes, random start, tol 1e-6 (120 s)",
                       spec_of(grains({"kind": "cube"}, 8), 1e-4,
                               convergence={"force": 1e-6, "stress": 1e-6, "max_wall_time_s": 120}))
    if r.summary["converged"]:
        assert_converged(r, 1e-4, force=1e-6, stress=1e-6)
    else:
        assert_clean_stop(r, LINE_SEARCH, WALL_LIMIT)


@pytest.mark.slow
def test_extreme_shapes_default_tolerance():
    for case, shape in (("hexagonal plate d/h=10", hexagonal_prism(1.0, 0.1)),
                        ("flat tetrahedron h/r=0.05", flat_tetrahedron(0.05)),
                        ("flat tetrahedron h/r=0.1", flat_tetrahedron(0.1))):
        r, _ = run_case(f"{case}, 6, tol 1e-8", spec_of(grains(shape, 6), 1e-4))
        assert_converged(r, 1e-4)


@pytest.mark.slow
def test_skewed_cell_random_tetrahedra_converge():
    spec = spec_of(grains(TET, 8), 1e-4)
    sim = Simulation(spec)
    h = np.array([[1, 2.5, 2.5], [0, 1, 2.5], [0, 0, 1.0]])
    h = h * (8.0 / 0.3 / np.linalg.det(h)) ** (1 / 3)
    st = State(h, np.random.default_rng(5).random((8, 3)), np.tile([1.0, 0, 0, 0], (8, 1)),
               sim.species.copy(), sim.shapes)
    pb = sim.problem(st, 1e-4, Z3)
    res, rr, wall = minimize(pb, max_iterations=100_000)
    record("8 tetrahedra, skewed cell (off-diag 2.5×), φ0=0.3",
           {**rr, "converged": res.converged, "message": res.message, "iterations": res.iterations}, wall)
    assert res.converged, res.message
    assert abs(rr["pressure_ratio"] - 1) <= TOL


def test_coincident_centres_explained_by_the_run_loop(tmp_path):
    """Through `granular.run` (a file start), the stop message names the cause."""
    from granular.io.hdf5 import write_run

    spec = spec_of(grains({"kind": "sphere", "diameter": 1.0}, 2), 1e-3)
    sim = Simulation(spec)
    st = State(np.eye(3) * 1.5, np.full((2, 3), 0.5), None, np.zeros(2, int), sim.shapes)
    path = tmp_path / "start.h5"
    write_run(path, spec_json=sim.spec.model_dump_json(), state=st, history={}, summary={},
              provenance={}, stages=[], complete=True)
    data = dict(spec, initial={"kind": "file", "path": str(path)},
                convergence={"force": 1e-8, "stress": 1e-8, "max_iterations": 2000})
    r = granular.run(data)
    assert r.summary["converged"] is False
    assert "coincident centroids" in r.summary["message"]


def test_lattice_reduction_keeps_the_packing():
    """State.reduced: an integer unimodular change of basis that leaves every Cartesian
    position (and the lattice) unchanged and undoes a strong twist."""
    rng = np.random.default_rng(7)
    M = np.array([[1, 3, -2], [0, 1, 4], [0, 0, 1]])
    shapes = [granular.shapes.create("sphere", diameter=1.0)]
    st = State(np.diag([5.0, 6.0, 7.0]) @ M, rng.random((12, 3)), None, np.zeros(12, int), shapes)
    r = st.reduced()
    np.testing.assert_allclose(r.positions, st.positions, atol=1e-12)
    assert abs(abs(np.linalg.det(r.cell)) - abs(np.linalg.det(st.cell))) < 1e-9
    Mr = np.linalg.solve(st.cell, r.cell)
    np.testing.assert_allclose(Mr, np.rint(Mr), atol=1e-9)
    assert round(np.linalg.det(Mr)) == 1
    np.testing.assert_allclose(np.sort(np.linalg.norm(r.cell, axis=0)), [5.0, 6.0, 7.0], atol=1e-9)
    again = r.reduced()
    np.testing.assert_array_equal(again.cell, r.cell)


@pytest.mark.parametrize("name", ["spheres", "tetrahedra"])
def test_problem_hands_back_the_callers_frame_and_basis(jammed, name):
    """The problem reduces the basis and makes the cell symmetric internally; caller_state
    maps its variables back to the frame and basis it was given (positions, cell, lattice
    coordinates, orientations), so a protocol's stages share one frame."""
    spec, st, p = jammed[name]
    R = rotation_matrix(np.random.default_rng(11))
    tw = twin(st, UNIMODULAR)
    st_in = tw.transformed(R, np.eye(3, dtype=int))
    np.testing.assert_allclose(st_in.positions, st.positions @ R.T, atol=1e-10)
    sim, pb = problem_of(spec, st_in, p)
    assert not np.array_equal(pb.basis, np.eye(3, dtype=int))       # it did reduce
    back = pb.caller_state(pb.x0)
    scale = np.abs(st_in.cell).max()
    np.testing.assert_allclose(back.cell, st_in.cell, atol=1e-12 * scale)
    np.testing.assert_allclose(back.fractional, st_in.fractional, atol=1e-12 * scale)
    np.testing.assert_allclose(back.positions, st_in.positions, atol=1e-12 * scale)
    if st_in.orientations is not None:
        dot = np.abs(np.einsum("ij,ij->i", back.orientations, st_in.orientations))
        np.testing.assert_allclose(dot, 1.0, atol=1e-12)


def test_run_keeps_the_spec_frame_and_basis(jammed, tmp_path):
    """A run started from a strongly skewed basis ends in that basis (the cell deformed,
    not re-based): h_in⁻¹ h_out is the identity up to the relaxation strain."""
    spec0, st, p = jammed["spheres"]
    tw = twin(st, UNIMODULAR)
    spec = spec_of(SPHERES, 2 * p, convergence={"force": 1e-8, "stress": 1e-8},
                   initial={"kind": "file", "path": write_initial(tmp_path / "twin.h5", spec0, tw)})
    r = granular.run(spec)
    assert r.summary["converged"], r.summary["message"]
    F = np.linalg.solve(tw.cell, r.state.cell)
    assert np.abs(F - np.eye(3)).max() < 0.05, F


def test_shear_path_independent_of_the_starting_basis_and_frame(jammed, tmp_path):
    """A shear ramp from the jammed packing, and from the same packing given in a skewed
    or permuted basis: the same strains (the stress and the strains refer to the jammed state's basis,
    whatever basis the minimizer works in)."""
    spec0, st, p = jammed["spheres"]
    eps = {}
    cyclic = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]])  # reduced but not symmetric: a frame rotation
    for label, s in (("h", st), ("hM", twin(st, UNIMODULAR)), ("hP", twin(st, cyclic))):
        spec = spec_of(SPHERES, p, convergence={"force": 1e-10, "stress": 1e-10},
                       initial={"kind": "file", "path": write_initial(tmp_path / f"{label}.h5", spec0, s)},
                       protocol={"kind": "shear-ramp", "max_ratio": 0.01, "steps": 2, "back": False})
        r = granular.run(spec)
        assert r.summary["converged"], r.summary["message"]
        eps[label] = np.array(r.summary["shear_strain"])
    assert np.abs(eps["h"]).max() > 1e-5                    # it did shear
    for label in ("hM", "hP"):
        np.testing.assert_allclose(eps[label], eps["h"], atol=1e-6 * np.abs(eps["h"]).max() + 1e-9)
