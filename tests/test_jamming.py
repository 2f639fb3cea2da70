"""End-to-end jamming physics.

Fast (default run): 64 bidisperse spheres jam from φ0 = 0.001 at p = 1e-3 to a
converged state; the same seed gives the same state bit for bit, another seed
another state.  Slow (``-m slow``): the paper's checks — 1600 bidisperse spheres
in the variable and the fixed-shape cell, a pressure ladder's extrapolated
jamming density, and 400 tetrahedra.

Final states of sphere runs are re-evaluated with an independent NumPy
implementation of the harmonic potential (all pairs × all images), so
``p_int`` and the shear stress are not taken on the engine's word.
"""
from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

import granular
from granular.spec import RunSpec

from conftest import EXAMPLES, sphere_spec

TOL = 1e-6


def independent_sphere_stress(state):
    """``(σ_int, max |F_i|, mean contact force)`` of a sphere packing, plain NumPy."""
    h = state.cell
    diam = np.array([s.diameter for s in state.shapes])[state.species]
    r = (state.fractional - np.floor(state.fractional)) @ h.T
    widths = 1.0 / np.linalg.norm(np.linalg.inv(h), axis=1)
    m = np.ceil(diam.max() / widths).astype(int)
    n = len(r)
    W = np.zeros((3, 3))
    F = np.zeros((n, 3))
    fsum, nc = 0.0, 0
    images = [np.array(v) for v in itertools.product(*(range(-k, k + 1) for k in m))]
    for img in images:
        shift = h @ img
        d = r[None, :, :] - r[:, None, :] + shift          # d[i, j] = r_j - r_i + h n
        dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
        sig = 0.5 * (diam[:, None] + diam[None, :])
        iu = np.triu(np.ones((n, n), dtype=bool), k=0 if np.any(img) else 1)
        if np.any(img):
            # a pair (i, j, n) and (j, i, -n) is the same contact: keep i < j, and i == j once per ±n
            first = tuple(img) > tuple(-img)
            iu = np.triu(np.ones((n, n), dtype=bool), k=1) | (np.eye(n, dtype=bool) & first)
        mask = iu & (dist < sig) & (dist > 0)
        i, j = np.nonzero(mask)
        if not len(i):
            continue
        dd, rr, ss = d[i, j], dist[i, j], sig[i, j]
        fmag = (1.0 - rr / ss) / ss                        # -dE/dr, ε = 1
        f = (fmag / rr)[:, None] * dd                      # force on j from i
        W += np.einsum("ka,kb->ab", f, dd)
        np.add.at(F, j, f)
        np.add.at(F, i, -f)
        fsum += float(np.sum(np.abs(fmag)))
        nc += len(i)
    V = abs(np.linalg.det(h))
    return W / V, float(np.sqrt((F ** 2).sum(axis=1)).max()), fsum / max(nc, 1)


def shear_ratio(sigma, p):
    lam = np.linalg.eigvalsh(0.5 * (sigma + sigma.T))
    return 0.5 * (lam[-1] - lam[0]) / p


def assert_jammed_spheres(result, p, shear_max=TOL):
    s = result.summary
    assert s["converged"] is True, s.get("message")
    assert abs(s["pressure_ratio"] - 1) <= TOL
    if shear_max is not None:
        assert s["max_shear_ratio"] <= shear_max
    sigma, fmax, fmean = independent_sphere_stress(result.state)
    assert abs(np.trace(sigma) / 3 / p - 1) <= TOL
    assert fmax / fmean <= 1e-6
    return sigma


# --------------------------------------------------------------------------- fast
@pytest.fixture(scope="module")
def small_runs():
    specs = {k: RunSpec.from_data(sphere_spec(32, 32, seed=seed, pressure=1e-3))
             for k, seed in (("a", 11), ("b", 11), ("c", 12))}
    return {k: granular.run(spec) for k, spec in specs.items()}


def test_small_jam_converges(small_runs):
    r = small_runs["a"]
    sigma = assert_jammed_spheres(r, 1e-3)
    assert shear_ratio(sigma, 1e-3) <= TOL
    assert r.summary["n_grains"] == 64
    assert 0.5 < r.summary["density"] < 0.75
    # it really started dilute: the first recorded density is far below the final one
    assert r.history["density"][0] < 0.01 < r.summary["density"]
    assert r.state.density == pytest.approx(r.summary["density"], rel=1e-12)


def test_same_seed_is_bit_identical(small_runs):
    a, b = small_runs["a"], small_runs["b"]
    assert np.array_equal(a.state.fractional, b.state.fractional)
    assert np.array_equal(a.state.cell, b.state.cell)
    assert a.summary["iterations"] == b.summary["iterations"]


def test_different_seed_differs(small_runs):
    a, c = small_runs["a"], small_runs["c"]
    assert c.summary["converged"]
    assert not np.array_equal(a.state.fractional, c.state.fractional)
    assert not np.array_equal(a.state.cell, c.state.cell)


# --------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_1600_spheres_variable_cell():
    spec = RunSpec.from_file(EXAMPLES / "spheres_1600.json")
    assert spec.n_grains == 1600 and spec.cell["kind"] == "variable" and spec.stress.pressure == 1e-4
    r = granular.run(spec)
    sigma = assert_jammed_spheres(r, 1e-4)
    assert shear_ratio(sigma, 1e-4) <= TOL
    print("1600 spheres, variable cell:", json.dumps({k: r.summary[k] for k in
                                                       ("density", "pressure_ratio", "max_shear_ratio",
                                                        "iterations", "wall_time_s")}))
    assert 0.63 <= r.summary["density"] <= 0.66


@pytest.mark.slow
def test_1600_spheres_fixed_shape_cell():
    data = json.loads((EXAMPLES / "spheres_1600.json").read_text())
    data["cell"] = {"kind": "fixed-shape"}
    r = granular.run(RunSpec.from_data(data))
    sigma = assert_jammed_spheres(r, 1e-4, shear_max=None)
    tau = shear_ratio(sigma, 1e-4)
    print("1600 spheres, fixed-shape cell:", r.summary["density"], r.summary["pressure_ratio"], tau)
    # the shape is not relaxed: a residual shear stress remains
    assert tau > 1e-4
    assert r.summary["max_shear_ratio"] == pytest.approx(tau, rel=1e-6)
    # the cell kept its (cubic) shape
    c = r.state.cell
    np.testing.assert_allclose(c / c[0, 0], np.eye(3), atol=1e-12)


@pytest.mark.slow
def test_pressure_ladder_jamming_density():
    data = sphere_spec(200, 200, seed=4, pressure=1e-3,
                       protocol={"kind": "pressure-ladder", "factor": 0.5, "steps": 6, "fit_points": 4})
    r = granular.run(RunSpec.from_data(data))
    s = r.summary
    assert s["converged"] is True
    assert len(r.stages) == 7
    dens = [st["density"] for st in r.stages]
    assert all(b < a for a, b in zip(dens, dens[1:])), dens          # unloading lowers φ
    for st in r.stages:
        assert abs(st["pressure_ratio"] - 1) <= TOL
    print("pressure ladder, 400 spheres: jamming_density", s["jamming_density"], "±",
          s["jamming_density_error"], "stages", dens)
    assert s["jamming_density"] < dens[-1]
    assert 0.62 <= s["jamming_density"] <= 0.66


@pytest.fixture(scope="module")
def tetrahedra_400():
    spec = RunSpec.from_file(EXAMPLES / "tetrahedra_400.json")
    assert spec.n_grains == 400 and spec.grains[0].shape["kind"] == "tetrahedron"
    r = granular.run(spec)
    print("400 tetrahedra:", json.dumps({k: r.summary[k] for k in ("density", "pressure_ratio", "max_shear_ratio",
                                                                   "iterations", "wall_time_s")}))
    return r


@pytest.mark.slow
def test_400_tetrahedra_converge(tetrahedra_400):
    s = tetrahedra_400.summary
    assert s["converged"] is True
    assert abs(s["pressure_ratio"] - 1) <= TOL
    assert s["max_shear_ratio"] <= TOL
    assert s["torque_residual"] <= 1e-8 and s["force_residual"] <= 1e-8


@pytest.mark.slow
def test_400_tetrahedra_density_above_threshold(tetrahedra_400):
    # At p = 1e-4 Y vertex-face contacts (V ~ δ³, E ~ δ⁶) are so soft that the
    # packing sits far above its jamming threshold (measured φ ≈ 0.79); the
    # paper's 0.627 is the threshold, extrapolated to zero contact depth
    # (see test_tetrahedra_jamming_threshold).
    assert 0.63 <= tetrahedra_400.summary["density"] <= 0.85


@pytest.mark.slow
def test_tetrahedra_jamming_threshold():
    """Pressure ladder 1e-4 → 1e-7 Y on 100 tetrahedra: the density falls at every step and
    its extrapolation to zero contact depth lies near the paper's φ_J ≈ 0.627."""
    data = {"seed": 4, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 100}],
            "stress": {"pressure": 1e-4},
            "protocol": {"kind": "pressure-ladder", "factor": 0.1, "steps": 3, "fit_points": 3},
            "convergence": {"force": 1e-6, "stress": 1e-6}}
    r = granular.run(RunSpec.from_data(data))
    dens = [st["density"] for st in r.stages]
    depth = [st["mean_contact_depth"] for st in r.stages]
    print("tetrahedra ladder: densities", dens, "depths", depth, "phi_J", r.summary["jamming_density"],
          "±", r.summary["jamming_density_error"])
    assert all(st["converged"] for st in r.stages)
    assert all(b < a for a, b in zip(dens, dens[1:]))
    assert all(b < a for a, b in zip(depth, depth[1:]))
    assert 0.58 <= r.summary["jamming_density"] <= 0.68
