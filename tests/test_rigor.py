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
    # the criterion is not vacuous: k below the scatter × softening fires on some paths
    fired = sum(detect_yield(*_elastic_path(rng)[:2], jump=3.0) is not None for _ in range(50))
    assert fired > 0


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
    assert s["yield_step"] == -1 and s["nonaffine_event_step"] in (-1, 1, 2, 3, 4)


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
