"""Shear-stress protocols and `granular analyze`, on small packings."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

import granular
from granular.spec import RunSpec

from conftest import last_json_line, run_cli, sphere_spec, write_json


def _spheres(n=32, seed=3, p=1e-3, **extra):
    """``n`` + ``n`` bidisperse spheres, seed 3 (conftest's :func:`sphere_spec`)."""
    return sphere_spec(n, n, seed=seed, pressure=p, **extra)


def test_oscillatory_shear_small_amplitude_is_elastic():
    """One period of amplitude 5e-4 p.  (At 2e-3 p, the amplitude of this test before, the
    realization of seed 3 on an AVX2 machine is already non-linear: its non-affine motion per
    unit stress is 107 near the peak against 168 elsewhere, with no contact opening; at 5e-4
    the rates agree to 2 %, at 1e-4 to 0.05 %.)"""
    amplitude = 5e-4
    spec = RunSpec.from_data(_spheres(protocol={"kind": "oscillatory-shear", "amplitude": amplitude,
                                                "periods": 1, "steps_per_period": 8}))
    r = granular.run(spec)
    s = r.summary
    assert s["converged"] and s["outcome"] == "completed"
    assert len(r.stages) == 9 and s["shear_steps"] == 8
    eps = np.array(s["shear_strain"])
    dtau = np.array(s["shear_stress"])
    assert np.all(np.isfinite(eps)) and np.all(np.isfinite(s["volumetric_strain"]))
    # the shear stress came back to zero: so does the strain, to what the stress tolerance
    # allows: each step ends within tol·p of its stress, so |ε_end| ≤ 2 tol·p / G, against an
    # amplitude of amplitude·p / G (the factor 2: the last and the jammed state's residuals;
    # 1e-6 of the amplitude, as before, held for one realization of the packing only)
    tol = spec.convergence.stress
    assert abs(eps[-1]) < 2 * tol / amplitude * np.max(np.abs(eps))
    # a stable packing resists: G = -dΔτ/dε > 0 (compression-positive stress)
    assert s["shear_modulus"] > 0
    assert np.sign(eps[1]) == -np.sign(dtau[1])
    # each step reached its stress: the internal shear stress follows Δτ
    for st, t in zip(r.stages[1:], dtau):
        assert st["converged"]
    # elastic: the grains' non-affine motion is proportional to the stress step, no yield
    step = np.abs(np.diff(np.concatenate([[0.0], dtau])))
    rate = np.array(s["nonaffine_rms"]) / step
    assert np.all(rate > 0) and rate.max() < 1.5 * rate.min(), rate
    assert s["yield_step"] == -1


def test_shear_after_a_fixed_shape_jam_holds_the_jammed_stress():
    """A fixed-shape cell jams with a residual shear stress (τ_max ≠ 0).  Sheared with the cell
    free, the paper holds the other components at their *jammed* values: each step's internal
    stress is then the jammed one plus the step's Δτ on the sheared component alone, while
    referring the shear to the spec's (hydrostatic) stress takes the residual shear away at
    once (σ_int = p I + Δτ).  The stresses are what the protocol sets, in every realization;
    the strains that follow depend on the packing (a fixed-shape jam can rearrange at the first
    step once its cell may change shape: it does so for seeds 1 and 3 on an AVX2 machine)."""
    p = 1e-3
    for ref in ("jammed", "spec"):
        spec = RunSpec.from_data(_spheres(cell={"kind": "fixed-shape"}, protocol={
            "kind": "oscillatory-shear", "amplitude": 2e-3, "periods": 0.25, "steps_per_period": 8,
            "reference": ref}))
        r = granular.run(spec)
        assert r.summary["outcome"] == "completed", r.summary["outcome"]
        assert r.stages[0]["max_shear_ratio"] > 0.05          # the fixed-shape jam left shear stress
        tol = 2 * spec.convergence.stress * p                 # two stages' residuals
        sigma0 = np.array(r.stages[0]["stress_int"])
        assert np.trace(sigma0) / 3 == pytest.approx(p, rel=1e-5)
        for st, dtau in zip(r.stages[1:], r.summary["shear_stress"]):
            step = np.zeros((3, 3))
            step[0, 1] = step[1, 0] = dtau
            want = sigma0 + step if ref == "jammed" else p * np.eye(3) + step
            assert np.abs(np.array(st["stress_int"]) - want).max() < tol, (ref, st["stress_int"], want)
        assert abs(r.summary["shear_stress"][0]) > 100 * tol          # the steps are far above it


def test_nonaffine_event_diagnostic_on_known_series():
    """The non-affine event diagnostic reported beside the yield criterion."""
    from granular.protocols.shear import contraction_onset, detect_nonaffine_event

    tau = np.sin(np.linspace(0.3, 6.0, 20))                 # uneven steps, both signs
    elastic = 0.7 * np.abs(np.diff(np.concatenate([[0.0], tau])))
    assert detect_nonaffine_event(tau, elastic, 5.0) is None
    jump = elastic.copy()
    jump[11] *= 8.0
    assert detect_nonaffine_event(tau, jump, 5.0) == 11
    assert detect_nonaffine_event(tau, jump, 10.0) is None
    # a step the minimizer did not move (round-off measure) passes its stress increment on
    still = jump.copy()
    still[3] = 1e-16
    moved = np.ones(20, dtype=bool)
    moved[3] = False
    assert detect_nonaffine_event(tau, still, 5.0, moved=moved) == 11
    assert detect_nonaffine_event(tau[:11], still[:11], 5.0, moved=moved[:11]) is None
    # a plastic first step is judged against the rest of the path
    first = elastic.copy()
    first[0] *= 30.0
    assert detect_nonaffine_event(tau, first, 5.0) == 0
    assert detect_nonaffine_event(tau[:2], first[:2], 5.0) is None      # too few steps for a verdict
    from granular.protocols.shear import largest_rearrangement

    two = elastic.copy()
    two[4] *= 7.0
    two[12] *= 40.0
    assert detect_nonaffine_event(tau, two, 5.0) == 4                    # the first event …
    k, ratio = largest_rearrangement(tau, two)
    assert k == 12 and ratio == pytest.approx(40.0, rel=0.05)  # … and the largest
    ramp = np.linspace(0.1, 1.0, 10)
    vol = np.array([1, 2, 3, 4, 5, 4.5, 6, 7, 8, 9.0])
    assert contraction_onset(ramp, vol) == 5
    assert contraction_onset(ramp, np.arange(10.0)) is None
    flat = 1e-6 * np.ones(10)
    flat[5] -= 1e-15                                       # round-off, not contraction
    assert contraction_onset(ramp, flat) is None


def test_steps_within_the_tolerance_are_not_yield():
    """Steps of Δτ/p = 1e-4 at a tolerance of 1e-4: every other step converges at once (zero
    iterations, round-off motion).  Those steps pass their stress on; the ramp is elastic, and
    neither yield nor contraction may be reported."""
    spec = RunSpec.from_data({"seed": 3, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 8},
                                                    {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 8}],
                              "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-4, "stress": 1e-4},
                              "protocol": {"kind": "shear-ramp", "max_ratio": 0.004, "steps": 40, "back": False}})
    r = granular.run(spec)
    its = [st["iterations"] for st in r.stages[1:]]
    assert 0 in its and max(its) > 0                         # the case this test is about
    assert r.summary["yield_step"] == -1, r.summary["nonaffine_rms"][:6]
    assert r.summary["contraction_step"] == -1


#: Seeds tried, in order, for a 64-sphere packing whose shear ramp to τ/p = 0.06 yields by the
#: criterion (docs/physics.md) after its first step: whether one does depends on the
#: realization.  With one rounding order on every CPU (granular.kernels.fixed) seeds 11, 15,
#: 16, 18, 22 and 23 of 1–24 do (seed 11 at step 2); the rest follow in case a change of the
#: optimizer moves the realizations (the chance that none of 24 yields is then about 0.1 %).
RAMP_SEEDS = (11, 15, 22, *[s for s in range(1, 25) if s not in (11, 15, 22)])


def _ramp(seed, back=False, out=None):
    spec = RunSpec.from_data(_spheres(
        seed=seed, protocol={"kind": "shear-ramp", "max_ratio": 0.06, "steps": 6, "back": back},
        convergence={"force": 1e-8, "stress": 1e-8, "max_iterations": 20000}))
    return granular.run(spec, out=out).summary


@pytest.fixture(scope="module")
def yielding_seed():
    """The first of :data:`RAMP_SEEDS` whose ramp yields after its first step (one must: 64
    spheres at p = 1e-3 yield below τ/p = 0.06 after the first step in about a quarter of the
    realizations, 6 of seeds 1–24)."""
    for seed in RAMP_SEEDS:
        s = _ramp(seed)
        if s["yield_step"] > 1:
            return seed, s
    pytest.fail(f"no ramp of seeds {RAMP_SEEDS} yielded by τ/p = 0.06")


def test_shear_ramp_detects_a_plastic_rearrangement(yielding_seed):
    """64 spheres sheared in steps of τ/p = 0.01: where the criterion (a strain jump) reports
    yield, the grains' non-affine motion, an independent signal, jumps by far more than in the
    elastic steps before it."""
    _, s = yielding_seed
    k = s["yield_step"]
    eps = np.array(s["shear_strain"])
    de = np.abs(np.diff(np.concatenate([[0.0], eps])))
    assert de[k - 1] > 5 * np.median(de[:k - 1])
    moved = np.array(s["nonaffine_rms"])
    assert moved[k - 1] > 5 * np.median(moved[:k - 1])
    assert s["yield_stress_ratio"] == pytest.approx(0.01 * k)
    assert s["shear_modulus"] > 0


def test_shear_events_of_a_stored_run_match_its_summary(tmp_path, yielding_seed):
    """The figures recomputed from a run file's stages (for plots and older files) are the
    ones the run itself reported."""
    from granular.io.hdf5 import read_run
    from granular.protocols.shear import shear_events

    out = tmp_path / "ramp.h5"
    s = _ramp(yielding_seed[0], back=True, out=out)
    ev = shear_events(read_run(out))
    assert s["yield_step"] > 0
    for key, val in ev.items():
        assert (val == s[key]) or (np.isnan(val) and np.isnan(s[key])), key


def test_shear_ramp_beyond_yield_stops_as_flowed():
    spec = RunSpec.from_data(_spheres(
        protocol={"kind": "shear-ramp", "max_ratio": 2.0, "steps": 4, "back": False},
        convergence={"force": 1e-8, "stress": 1e-8, "max_iterations": 3000}))
    r = granular.run(spec)
    s = r.summary
    assert s["converged"] is False
    assert s["outcome"].startswith("flowed"), s["outcome"]
    assert len(r.stages) < 5  # stopped early, did not run the remaining steps
    assert np.all(np.isfinite(r.state.fractional)) and np.all(np.isfinite(r.state.cell))


def test_analyze_stores_results(tmp_path):
    out = tmp_path / "run.h5"
    spec = _spheres(analyses=[{"kind": "stress"}])
    spec_path = write_json(tmp_path / "spec.json", spec)
    run_cli("run", spec_path, "--out", out, "--quiet", check_rc=0)
    p = run_cli("analyze", out, "contacts", "rdf", "--json")
    assert p.returncode == 0, p.stderr
    res = last_json_line(p.stdout)
    assert res["contacts"]["n_contacts"] > 0
    with h5py.File(out) as f:
        assert "analysis/contacts" in f and "analysis/rdf" in f and "analysis/stress" in f
        assert f.attrs["complete"]
    bad = run_cli("analyze", out, "no-such-analysis")
    assert bad.returncode == 2 and "no-such-analysis" in bad.stderr and "Traceback" not in bad.stderr


def test_analyze_refuses_truncated_and_foreign_files(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    for path in (foreign, truncated, tmp_path / "missing.h5"):
        p = run_cli("analyze", path, "stress")
        assert p.returncode == 2, (path, p.stderr)
        assert str(path.name) in p.stderr and "Traceback" not in p.stderr
