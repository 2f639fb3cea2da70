"""Issue #14: criteria fixed in advance and tested on constructed cases.

* the yield criterion (a strain jump above k/G, docs/physics.md "Yield") on constructed
  elastic and plastic paths;
* σ_int = σ_ext at the end of a stage with deviatoric stress, also from a dilute start;
* the φ_J fit forms and their spread (the ladder's systematic error);
* the overlap-free density against analytic expansions;
* the paper-comparable reading of T.
"""
from __future__ import annotations

import numpy as np
import pytest

import granular
from granular.protocols.shear import YIELD_JUMP, detect_yield
from granular.spec import RunSpec

from conftest import sphere_spec


# --------------------------------------------------------------------------- yield
def _elastic_path(rng, n=40, scatter=4.4, softening=2.0, both_signs=True):
    """Stress after each step (uneven steps; loading, unloading and reverse loading when
    ``both_signs``) and the strain of an elastic solid whose compliance per step scatters by
    a factor ``scatter`` (max/min, log-uniform) and softens smoothly by ``softening`` over the
    path (a packing approaching yield gets softer)."""
    t = np.linspace(0.2, 6.1 if both_signs else 1.5, n)
    tau = np.sin(t) if both_signs else t / t[-1]
    dtau = np.diff(np.concatenate([[0.0], tau]))
    lo = 1.0 / np.sqrt(scatter)
    c = np.exp(rng.uniform(np.log(lo), np.log(lo * scatter), n))
    c[np.argmin(c)], c[np.argmax(c)] = lo, lo * scatter      # the full scatter is present
    c *= np.linspace(1.0, softening, n)                        # G falls by `softening`
    deps = -c * dtau                                           # compression-positive stress
    return tau, np.cumsum(deps), c, dtau


def test_yield_criterion_is_silent_on_elastic_paths():
    """Constructed elastic paths with the worst step scatter seen so far (4.4×, a 30-cube
    ramp) and a softening of 2× along the path: k = 10 > 4.4 × 2 never fires, on loading,
    unloading and reverse loading, with uneven steps, over many realizations."""
    assert YIELD_JUMP == 10.0
    rng = np.random.default_rng(14)
    for both in (True, False):
        for _ in range(200):
            tau, eps, *_ = _elastic_path(rng, both_signs=both)
            assert detect_yield(tau, eps) is None
    # the criterion is not vacuous and the paths test it near its edge: their largest step
    # compliance over the running median lies between 3 and 5 (k = 3 fires on about a third of
    # them, k = 5 on none), so k = 10 passes this scatter by a margin of 2-3x, no more
    fired = [sum(detect_yield(*_elastic_path(rng, both_signs=both)[:2], jump=k) is not None
                 for _ in range(100) for both in (True, False)) for k in (3.0, 5.0)]
    assert fired[0] > 20 and fired[1] == 0


@pytest.mark.parametrize("where", [0, 1, 7, 25, 39])
def test_yield_criterion_finds_a_plastic_jump(where):
    """A plastic slip adds, at one step, 25 × the strain an elastic step of the median
    compliance would (the 1600-cube ramps jump by ~25× at the paper's yield, ε_xy −0.0044 →
    −0.012 for Δτ/p = 0.0025 at G/p ≈ 8), on top of the scattered, softening elastic path:
    found at that step, wherever it is (the first step too), and not before it."""
    rng = np.random.default_rng(where)
    tau, eps, c, dtau = _elastic_path(rng)
    slip = np.zeros_like(eps)
    slip[where:] = -25.0 * np.median(c) * dtau[where]
    assert detect_yield(tau, eps + slip) == where


def test_yield_criterion_steps_that_did_not_move_and_too_short_paths():
    rng = np.random.default_rng(3)
    tau, eps, c, dtau = _elastic_path(rng, n=20, scatter=1.0, softening=1.0, both_signs=False)
    moved = np.ones(20, dtype=bool)
    moved[5] = False                          # the minimizer did not move: no strain change
    eps2 = eps.copy()
    eps2[5] = eps[4]                          # step 5's strain increment comes at step 6
    assert detect_yield(tau, eps2, moved=moved) is None
    # judged without `moved`, step 6 carries two steps' strain for one step's stress
    assert detect_yield(tau, eps2, jump=1.5) == 6
    assert detect_yield(tau[:3], eps[:3]) is None          # too few steps for a verdict


def test_shear_summary_reports_the_criterion_and_the_diagnostics():
    from granular.protocols.shear import ShearRamp

    spec = RunSpec.from_data(sphere_spec(16, 16, seed=3, pressure=1e-3, protocol={
        "kind": "shear-ramp", "max_ratio": 0.01, "steps": 4, "back": False}))
    s = granular.run(spec).summary
    assert s["yield_jump"] == ShearRamp.Params().yield_jump == YIELD_JUMP
    assert s["yield_step"] == -1 and "nonaffine_event_step" in s  # the diagnostic is reported


# --------------------------------------------------------------------------- σ_int = σ_ext
def _dilute_sheared(n=32, ratio=0.02, **extra):
    p = 1e-3
    tau = [[0.0, ratio * p, 0.0], [ratio * p, 0.0, 0.0], [0.0, 0.0, 0.0]]
    return RunSpec.from_data(sphere_spec(n, n, seed=3, pressure=p, stress={"pressure": p, "deviatoric": tau},
                                         convergence={"force": 1e-8, "stress": 1e-8}, **extra)), p, np.array(tau)


def test_dilute_start_with_deviatoric_stress_ends_with_sigma_int_equal_sigma_ext():
    """φ0 = 0.001 and τ_xy = 0.02 p: the reference-cell form ties τ to the dilute cell, so
    the first minimization drifts (stopped by the flow guard at p_int/p ≈ 0.3 without
    re-basing); the run re-bases the reference cell and minimizes again until σ_int = σ_ext."""
    spec, p, tau = _dilute_sheared()
    r = granular.run(spec)
    assert r.summary["converged"] and r.summary["outcome"] == "completed", r.stages[0]["message"]
    sigma = np.array(r.stages[0]["stress_int"])
    assert np.max(np.abs(sigma - p * np.eye(3) - tau)) / p < 1e-8
    assert sigma[0, 1] / p == pytest.approx(0.02, abs=1e-8)


def test_sigma_int_unbalanced_after_the_rebasings_stops_with_a_clear_message(monkeypatch):
    import granular.loop as loop

    monkeypatch.setattr(loop, "MAX_REBASES", 0)
    spec, p, tau = _dilute_sheared()
    r = granular.run(spec)
    assert not r.summary["converged"]
    msg = r.stages[0]["message"]
    assert "σ_int ≠ σ_ext" in msg and "cannot carry shear" in msg and "jam first" in msg, msg


def test_a_shear_step_that_stays_unbalanced_is_reported_as_flowing_not_as_a_gas(monkeypatch):
    """A shear step from a jammed state whose balance fails names flow, not a gas (the
    100-cube crystal of seed 5 slid at its first step of τ/p = 0.005 and was called a gas)."""
    import granular.loop as loop

    monkeypatch.setattr(loop, "MAX_REBASES", 0)   # no re-basing: the first step's O(ε τ) miss stays
    spec = sphere_spec(16, 16, seed=3, pressure=1e-3,
                       convergence={"force": 1e-10, "stress": 1e-10})
    spec["protocol"] = {"kind": "shear-ramp", "max_ratio": 0.02, "steps": 2, "back": False}
    r = granular.run(spec)
    assert r.stages[0]["converged"]                # the jam (τ = 0) is not touched
    msg = r.stages[1]["message"]
    assert "σ_int ≠ σ_ext" in msg and "does not come to rest" in msg, msg
    assert "gas" not in msg


def test_a_run_without_deviatoric_stress_is_not_rebased(monkeypatch):
    """τ = 0 is exact in the reference-cell form: one problem per stage, as before."""
    from granular.simulation import Simulation

    built = []
    orig = Simulation.problem
    monkeypatch.setattr(Simulation, "problem", lambda self, *a, **k: built.append(1) or orig(self, *a, **k))
    spec = RunSpec.from_data(sphere_spec(8, 8, seed=3, pressure=1e-2, protocol={
        "kind": "pressure-ladder", "factor": 0.5, "steps": 2, "fit_points": 3}))
    r = granular.run(spec)
    assert len(r.stages) == 3 and len(built) == 3


def test_shear_steps_reach_the_cauchy_stress():
    """Each shear step ends at σ_int = σ_ext within the tolerance (before the re-basing the
    reference-cell form left O(strain step × τ), 1e-7 p here, at a tolerance of 1e-8)."""
    spec = RunSpec.from_data(sphere_spec(32, 32, seed=3, pressure=1e-3, protocol={
        "kind": "oscillatory-shear", "amplitude": 2e-3, "periods": 0.5, "steps_per_period": 8}))
    r = granular.run(spec)
    assert r.summary["outcome"] == "completed"
    for st in r.stages[1:]:
        sigma, t, p = np.array(st["stress_int"]), np.array(st["deviatoric_ext"]), st["pressure_ext"]
        assert np.max(np.abs(sigma - p * np.eye(3) - t)) / p < 1e-8, st["label"]


# --------------------------------------------------------------------------- overlap-free density
def _pair_state(shape_a, shape_b, d, qb=(1.0, 0.0, 0.0, 0.0), L=10.0):
    from granular.state import State

    cell = L * np.eye(3)
    frac = np.array([[0.0, 0.0, 0.0], np.asarray(d, dtype=float) / L])
    oriented = shape_a.has_orientation if hasattr(shape_a, "has_orientation") else True
    q = np.array([[1.0, 0.0, 0.0, 0.0], qb]) if oriented else None
    shapes = [shape_a] if shape_b is shape_a else [shape_a, shape_b]
    species = [0, 0] if shape_b is shape_a else [0, 1]
    return State(cell, frac, q, np.array(species), shapes)


@pytest.mark.parametrize("d, qb, expected", [
    ((0.9, 0.0, 0.0), (1.0, 0, 0, 0), 1 / 0.9),                       # face to face
    ((0.6, 0.8, 0.3), (1.0, 0, 0, 0), 1.25),                           # aligned, off-axis: 1/max|d_i|
    ((1.0, 0.0, 0.0), (np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)),    # B turned 45° about z: its
     0.5 + np.sqrt(0.5)),                                              # edge meets A's face at 0.5 + √2/2
])
def test_overlap_free_expansion_of_a_cube_pair_is_the_analytic_one(d, qb, expected):
    from granular import registry, shapes
    from granular.analyses.overlap_free import overlap_free_expansion

    cube = shapes.create("cube")
    pot = registry.create("potentials", {"kind": "overlap-volume"})
    st = _pair_state(cube, cube, d, qb)
    r = overlap_free_expansion(st, pot)
    assert r["overlapping_pairs"] == 1
    assert r["scale"] == pytest.approx(expected, rel=1e-10)
    assert r["scale_lower"] < r["scale"]


def test_overlap_free_expansion_of_spheres_and_of_a_packing():
    from granular import registry, shapes
    from granular.analyses.base import AnalysisInput
    from granular.analyses.overlap_free import OverlapFreeDensity, overlap_free_expansion

    small, large = shapes.create("sphere", diameter=1.0), shapes.create("sphere", diameter=1.4)
    pot = registry.create("potentials", {"kind": "harmonic"})
    st = _pair_state(small, large, (0.6, 0.8, 0.0))                   # r = 1, σ = 1.2
    assert overlap_free_expansion(st, pot)["scale"] == pytest.approx(1.2, rel=1e-10)
    # a jammed packing: after the expansion nothing overlaps, just before it something does
    spec = RunSpec.from_data(sphere_spec(16, 16, seed=3, pressure=1e-2))
    r = granular.run(spec)
    sim_pot = registry.create("potentials", {"kind": "harmonic"})
    out = OverlapFreeDensity().compute(AnalysisInput(r.state, sim_pot, 1e-2, np.zeros((3, 3))))
    assert out["overlapping_pairs"] == r.summary["n_contacts"]
    assert 1.0 < out["expansion"] < 1.1
    assert out["density_overlap_free"] == pytest.approx(r.summary["density"] / out["expansion"] ** 3)
    # every contact is removed at λ and not before: the largest σ_ij / r over the contacts
    from granular.contacts import state_contacts

    c = state_contacts(r.state, sim_pot)
    ratio = (c.overlap + np.linalg.norm(c.branch, axis=1)) / np.linalg.norm(c.branch, axis=1)
    assert out["expansion"] == pytest.approx(ratio.max(), rel=1e-10)


# --------------------------------------------------------------------------- φ_J fit forms
def test_jamming_density_forms_recover_constructed_ladders():
    from granular.protocols.ladder import jamming_density_forms

    p = np.array([1e-4, 1e-5, 1e-6, 1e-7])
    # φ linear in the depth, depth ~ p^0.5 (face contacts): every form gives φ_J
    depth = 0.05 * (p / 1e-4) ** 0.5
    f = jamming_density_forms(depth, 0.63 + 0.5 * depth, p)
    for key in ("linear", "two_lowest", "quadratic", "power"):
        assert f[key] == pytest.approx(0.63, abs=1e-9), key
    assert f["power_exponent"] == pytest.approx(0.5, rel=1e-4)
    # φ = φ_J + a p^b with b = 0.2 (vertex contacts), three points: the power form is exact,
    # the line in a depth ~ p^0.5 is not
    p3 = p[:3]
    phi = 0.66 + 0.12 * (p3 / 1e-4) ** 0.2
    f = jamming_density_forms(0.05 * (p3 / 1e-4) ** 0.5, phi, p3)
    assert f["power"] == pytest.approx(0.66, abs=1e-7)
    assert f["power_exponent"] == pytest.approx(0.2, rel=1e-4)
    assert abs(f["linear"] - 0.66) > 0.01
    # a curved φ(δ): the quadratic is exact, the linear forms miss
    d = np.array([0.06, 0.03, 0.01])
    f = jamming_density_forms(d, 0.63 + 0.4 * d + 3.0 * d ** 2, p3)
    assert f["quadratic"] == pytest.approx(0.63, abs=1e-12)
    assert f["two_lowest"] == pytest.approx(0.63 - 3.0 * 0.03 * 0.01, abs=1e-12)


def test_ladder_summary_quotes_the_spread_of_fit_forms():
    """A sphere ladder (3 pressures): the summary holds the four forms, and the systematic
    error is half their spread."""
    spec = RunSpec.from_data(sphere_spec(16, 16, seed=3, pressure=1e-2, protocol={
        "kind": "pressure-ladder", "factor": 0.1, "steps": 2, "fit_points": 3}))
    s = granular.run(spec).summary
    forms = [s["jamming_density"], s["jamming_density_two_lowest"], s["jamming_density_quadratic"],
             s["jamming_density_power"]]
    assert s["fit_forms"] == 4 and all(np.isfinite(forms))
    assert s["jamming_density_systematic"] == pytest.approx(0.5 * (max(forms) - min(forms)))
    assert s["jamming_density_systematic"] > 0


# --------------------------------------------------------------------------- T, two readings
def test_translational_order_literal_reading_has_a_floor_of_one_third_the_paper_reading_not():
    """Hard spheres placed at random without overlap (φ ≈ 0.1): g = 0 below contact, g ≈ 1
    beyond.  The literal window [R_min, 4 R_min], R_min the radius, spends a third of its
    length on the empty shell (T ≥ 1/3); the paper-comparable one, R_min the contact
    distance, starts at contact and gives little more than the counting-noise floor."""
    from granular import registry, shapes
    from granular.analyses.base import AnalysisInput
    from granular.analyses.structure import (TranslationalOrder, ideal_gas_abs_deviation,
                                             radial_distribution, translational_order)
    from granular.state import State

    rng = np.random.default_rng(5)
    n, L = 400, 12.8
    pts = []
    while len(pts) < n:
        x = rng.uniform(0, L, 3)
        if all(np.linalg.norm((x - y + L / 2) % L - L / 2) >= 1.0 for y in pts):
            pts.append(x)
    st = State(L * np.eye(3), np.array(pts) / L, None, np.zeros(n, dtype=int), [shapes.create("sphere", diameter=1.0)])
    pot = registry.create("potentials", {"kind": "harmonic"})
    data = AnalysisInput(st, pot, 1e-3, np.zeros((3, 3)))
    lit = TranslationalOrder().compute(data)
    pap = TranslationalOrder(reading="paper").compute(data)
    assert lit["T"] == lit["T_literal"] and pap["T"] == pap["T_paper"] == lit["T_paper"]
    assert lit["T_literal"] > 1 / 3
    assert pap["T"] < 0.1 and pap["T"] < lit["T"] - 0.25
    assert pap["integration_lower"] == pytest.approx(1.0) and pap["integration_upper"] == pytest.approx(4.0)
    assert pap["bin_width"] == pytest.approx(4.0 / 60) and lit["bin_width"] == pytest.approx(2.0 / 60)
    # the paper reading is Eq. (5) on [2, 8] inradii with bins over [0, 8 inradii]
    rdf = radial_distribution(st.fractional, st.cell, 4.0, 60)
    assert pap["T"] == pytest.approx(translational_order(rdf["r"], rdf["g"], 1.0, 4.0), rel=1e-12)
    floor = translational_order(rdf["r"], ideal_gas_abs_deviation(rdf["r_edges"], n, st.volume), 1.0, 4.0)
    assert pap["T_noise_floor"] == pytest.approx(floor, rel=1e-12)
