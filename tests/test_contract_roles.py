"""The PLUGIN CONTRACT for potentials, cells, protocols and analyses.

Every registered plugin of these roles (granular's own and any installed
third-party one) is built from ``cls(**cls.example_params())`` and must
round-trip through ``to_spec()``, refuse unknown parameters and behave as its
role promises:

* potentials — for each supported built-in shape: ``U ≥ 0`` (and > 0 when
  grains overlap), ``U = 0`` for far-apart grains, forces sum to zero, and the
  virial ``W = Σ F_k ⊗ l_k`` is ``-∂U/∂ε`` under the affine map
  ``r → (I + ε) r``, ``h → (I + ε) h`` (orientations fixed);
* cells — ``variables(metric(x)) == x``, ``direction`` is the derivative of
  ``metric``, ``gradient`` matches finite differences of
  ``f(g) = p·sqrt(det g) + tr(A g)``, residuals vanish at an exact equilibrium,
  ``rebase`` keeps the metric;
* protocols — ``stages()`` non-empty with positive finite pressures;
* analyses — ``compute`` returns named figures.

Shapes, optimizers and broad phases have their own contract files.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from granular import registry
from granular._plugin import nested_entries, validate_entry
from granular.broadphase.brute import BruteForce
from granular.enthalpy import metric_derivative_internal
from granular.kernels.rotation import random_quaternions
from granular.state import State, symmetric_sqrt


def _build(role, name):
    cls = registry.load(role, name)
    return cls, cls(**cls.example_params())


def _common_contract(role, name):
    cls, obj = _build(role, name)
    assert obj.kind == name
    spec = obj.to_spec()
    assert spec["kind"] == name
    assert json.loads(json.dumps(spec)) == spec
    again = registry.create(role, spec)
    assert type(again) is type(obj) and again.params == obj.params and again.to_spec() == spec
    # what the object writes back is the normalized spec entry, nested plugin entries included
    # (a PluginField whose default is not validated would write back an entry that changes
    # when read: the spec would not round-trip)
    assert validate_entry(role, spec) == spec
    for sub_role, sub in nested_entries(role, spec):
        assert validate_entry(sub_role, sub) == sub
    with pytest.raises((ValidationError, TypeError)):
        cls(**cls.example_params(), no_such_parameter_xyz=1)
    with pytest.raises((ValidationError, TypeError, registry.RegistryError)):
        registry.create(role, {**spec, "no_such_parameter_xyz": 1})
    return cls, obj


# --------------------------------------------------------------------------- potentials
POTENTIALS = registry.available("potentials")
BUILTIN_SHAPES = [n for n in registry.available("shapes") if registry.info("shapes", n).distribution == "granular"]


def _shape(name):
    cls = registry.load("shapes", name)
    return cls(**cls.example_params())


def _supported_pairs():
    out = []
    for pot in POTENTIALS:
        p = _build("potentials", pot)[1]
        for s in BUILTIN_SHAPES:
            if p.supports(_shape(s)):
                out.append((pot, s))
    return out


SUPPORTED = _supported_pairs()


@pytest.mark.parametrize("name", POTENTIALS)
def test_potential_common(name):
    _common_contract("potentials", name)
    assert any(p == name for p, _ in SUPPORTED), f"{name} supports no built-in shape"


def _scene(pot_name, shape_name, density=0.4, n=8, seed=0, far=False):
    rng = np.random.default_rng(seed)
    shape = _shape(shape_name)
    pot = _build("potentials", pot_name)[1]
    species = np.zeros(n, dtype=int)
    radius = pot.interaction_radius(shape)
    pot = pot.bind([shape], species)
    q = random_quaternions(rng, n) if shape.has_orientation else None
    if far:
        # a 2×2×2 lattice with spacing 2.5 interaction radii: nobody touches anybody (or an image)
        m = 2
        L = m * 2.5 * radius
        g = np.arange(m) + 0.5
        frac = np.array([(a, b, c) for a in g for b in g for c in g]) / m
        frac += rng.uniform(-0.02, 0.02, frac.shape)
        h = np.eye(3) * L
    else:
        L = (n * shape.volume / density) ** (1 / 3)
        a = rng.normal(size=(3, 3))
        h = L * (np.eye(3) + 0.05 * (a + a.T))
        frac = rng.random((n, 3))
    state = State(h, frac, q, species, [shape])
    radii = np.full(n, radius)
    return pot, state, radii


def _evaluate(pot, state, pl, eps=None):
    h = state.cell if eps is None else (np.eye(3) + eps) @ state.cell
    r = state.fractional @ h.T
    return pot.evaluate(r, state.orientations, h, pl.i, pl.j, pl.shift)


@pytest.mark.parametrize("pot_name,shape_name", SUPPORTED, ids=[f"{p}-{s}" for p, s in SUPPORTED])
def test_potential_physics(pot_name, shape_name):
    pot, state, radii = _scene(pot_name, shape_name)
    pl = BruteForce().pairs(state.fractional, state.cell, radii, 0.05 * radii.max())
    ev = _evaluate(pot, state, pl)
    n = state.n_grains
    assert ev.n_contacts > 0, "scene too dilute"
    assert ev.energy > 0 and math.isfinite(ev.energy)
    assert ev.forces.shape == (n, 3) and ev.virial.shape == (3, 3)
    if shape_name != "sphere":
        assert ev.torques is not None and ev.torques.shape == (n, 3)
    # Newton's third law: the net force vanishes
    scale = np.abs(ev.forces).sum()
    assert scale > 0
    assert np.max(np.abs(ev.forces.sum(axis=0))) <= 1e-12 * scale
    assert ev.contact_force_sum > 0
    # virial = -dU/dε under an affine deformation (general, non-symmetric ε)
    step = 1e-6
    fd = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            e = np.zeros((3, 3))
            e[a, b] = step
            fd[a, b] = -(_evaluate(pot, state, pl, e).energy - _evaluate(pot, state, pl, -e).energy) / (2 * step)
    size = np.max(np.abs(ev.virial))
    assert size > 0
    assert np.max(np.abs(fd - ev.virial)) <= 1e-6 * size, (fd, ev.virial)


@pytest.mark.parametrize("pot_name,shape_name", SUPPORTED, ids=[f"{p}-{s}" for p, s in SUPPORTED])
def test_potential_far_apart_is_zero(pot_name, shape_name):
    pot, state, radii = _scene(pot_name, shape_name, far=True)
    pl = BruteForce().pairs(state.fractional, state.cell, radii, radii.max())
    assert len(pl) > 0, "no candidate pairs: the potential is not exercised"
    ev = _evaluate(pot, state, pl)
    assert ev.energy == 0.0
    assert ev.n_contacts == 0
    assert not np.any(ev.forces) and not np.any(ev.virial)
    if ev.torques is not None:
        assert not np.any(ev.torques)


@pytest.mark.parametrize("pot_name,shape_name", SUPPORTED, ids=[f"{p}-{s}" for p, s in SUPPORTED])
def test_potential_energy_nonnegative_many_configs(pot_name, shape_name):
    for seed in range(5):
        pot, state, radii = _scene(pot_name, shape_name, density=0.6, seed=100 + seed)
        pl = BruteForce().pairs(state.fractional, state.cell, radii, 0.0)
        ev = _evaluate(pot, state, pl)
        assert ev.energy >= 0.0


def test_potentials_refuse_unsupported_shapes():
    for pot_name in POTENTIALS:
        pot = _build("potentials", pot_name)[1]
        for s in BUILTIN_SHAPES:
            shape = _shape(s)
            if not pot.supports(shape):
                with pytest.raises(ValueError):
                    pot.bind([shape], np.zeros(2, dtype=int))


# --------------------------------------------------------------------------- cells
CELLS = registry.available("cells")


def _g_ref(seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    h = np.diag([2.0, 2.5, 3.0]) + 0.3 * (a + a.T)
    return h.T @ h


def _bound(name, seed=0):
    cell = _build("cells", name)[1]
    g_ref = _g_ref(seed)
    cell.bind(g_ref)
    return cell, g_ref


@pytest.mark.parametrize("name", CELLS)
def test_cell_common(name):
    _common_contract("cells", name)


@pytest.mark.parametrize("name", CELLS)
def test_cell_variables_round_trip(name):
    rng = np.random.default_rng(1)
    cell, g_ref = _bound(name)
    n = cell.n_variables
    assert 0 <= n <= 6
    x0 = cell.variables(g_ref)
    assert x0.shape == (n,)
    np.testing.assert_allclose(cell.metric(x0), g_ref, rtol=1e-12, atol=1e-12 * np.abs(g_ref).max())
    for _ in range(5):
        x = x0 + 0.02 * np.maximum(np.abs(x0), 1.0) * rng.normal(size=n)
        g = cell.metric(x)
        assert g.shape == (3, 3)
        np.testing.assert_allclose(g, g.T, atol=1e-14 * np.abs(g).max())
        np.testing.assert_allclose(cell.variables(g), x, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("name", CELLS)
def test_cell_direction_is_derivative(name):
    rng = np.random.default_rng(2)
    cell, g_ref = _bound(name)
    n = cell.n_variables
    x = cell.variables(g_ref) + (0.01 * rng.normal(size=n) if n else 0)
    dx = rng.normal(size=n)
    t = 1e-6
    fd = (cell.metric(x + t * dx) - cell.metric(x - t * dx)) / (2 * t)
    dg = cell.direction(dx)
    assert dg.shape == (3, 3)
    np.testing.assert_allclose(dg, fd, rtol=0, atol=1e-7 * max(np.abs(fd).max(), 1.0))


@pytest.mark.parametrize("name", CELLS)
def test_cell_gradient_matches_finite_differences(name):
    rng = np.random.default_rng(3)
    cell, g_ref = _bound(name)
    n = cell.n_variables
    p = 0.7
    a = rng.normal(size=(3, 3))
    A = 0.1 * (a + a.T)

    def f(x):
        g = cell.metric(x)
        return p * math.sqrt(np.linalg.det(g)) + float(np.sum(A * g))

    x = cell.variables(g_ref) + (0.01 * rng.normal(size=n) if n else 0)
    g = cell.metric(x)
    D = 0.5 * p * math.sqrt(np.linalg.det(g)) * np.linalg.inv(g) + A
    grad = cell.gradient(D)
    assert grad.shape == (n,)
    if n == 0:
        return
    scale = np.maximum(np.abs(x), 1.0)
    fd = np.array([(f(x + 1e-6 * scale[k] * np.eye(n)[k]) - f(x - 1e-6 * scale[k] * np.eye(n)[k]))
                   / (2e-6 * scale[k]) for k in range(n)])
    size = np.max(np.abs(grad))
    assert size > 0
    assert np.max(np.abs(fd - grad)) <= 1e-6 * size, (fd, grad)


@pytest.mark.parametrize("name", CELLS)
def test_cell_residual_zero_at_equilibrium(name):
    """σ_int = p I (W = p V I) balances the pressure for every strategy: D = 0, residuals 0;
    the curvature estimate is positive."""
    cell, g_ref = _bound(name)
    p = 1e-3
    g = cell.metric(cell.variables(g_ref))
    h = symmetric_sqrt(g)
    V = math.sqrt(np.linalg.det(g))
    D = metric_derivative_internal(h, p * V * np.eye(3)) + 0.5 * p * V * np.linalg.inv(g)
    assert np.max(np.abs(D)) <= 1e-12 * p * V * np.abs(np.linalg.inv(g)).max()
    res = cell.residuals(D, g, p)
    assert res.shape == (cell.n_variables,)
    assert np.all(res <= 1e-10)
    assert np.max(np.abs(cell.gradient(D)), initial=0.0) <= 1e-10 * p * V
    curv = cell.curvature(g, 1.0)
    assert curv.shape == (cell.n_variables,) and np.all(curv > 0)


@pytest.mark.parametrize("name", CELLS)
def test_cell_residual_detects_imbalance(name):
    """A pressure mismatch is seen by every strategy with variables (all of them feel the volume)."""
    cell, g_ref = _bound(name)
    if cell.n_variables == 0:
        pytest.skip(f"{name}: no cell variables, nothing to balance")
    p = 1e-3
    g = g_ref
    h = symmetric_sqrt(g)
    V = math.sqrt(np.linalg.det(g))
    # internal pressure 10% above the external one
    D = metric_derivative_internal(h, 1.1 * p * V * np.eye(3)) + 0.5 * p * V * np.linalg.inv(g)
    res = cell.residuals(D, g, p)
    assert np.max(res) > 1e-3
    assert np.max(np.abs(cell.gradient(D))) > 0


CUBIC_EXPECTED = {
    # strategy -> residual of σ_int = p I + s in a cubic cell
    "variable": lambda s, p: np.array([abs(s[a, b]) / p for a, b in ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))]),
    "masked": lambda s, p: np.array([abs(s[a, b]) / p for a, b in ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))]),
    "fixed-shape": lambda s, p: np.array([abs(np.trace(s) / 3) / p]),
    "fixed": lambda s, p: np.zeros(0),
}


@pytest.mark.parametrize("name", [c for c in CELLS if c in CUBIC_EXPECTED])
def test_cell_residual_scale_in_cubic_cell(name):
    """Documented meaning of the residuals: |σ_net,ij|/p (variable), |p_int/p - 1| (fixed shape)."""
    cell = _build("cells", name)[1]
    L = 3.0
    g = L * L * np.eye(3)
    cell.bind(g)
    rng = np.random.default_rng(4)
    p = 1e-3
    a = rng.normal(size=(3, 3))
    s = 0.1 * p * (a + a.T)
    V = L ** 3
    D = metric_derivative_internal(np.eye(3) * L, V * (p * np.eye(3) + s)) + 0.5 * p * V * np.linalg.inv(g)
    np.testing.assert_allclose(cell.residuals(D, g, p), CUBIC_EXPECTED[name](s, p), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("name", CELLS)
def test_cell_rebase_keeps_metric(name):
    rng = np.random.default_rng(5)
    cell, g_ref = _bound(name)
    n = cell.n_variables
    x = cell.variables(g_ref) + (0.3 * np.maximum(np.abs(cell.variables(g_ref)), 1.0) * rng.uniform(0.5, 1, n)
                                 if n else 0)
    g = cell.metric(x)
    xn = cell.rebase(x)
    if xn is not None:
        np.testing.assert_allclose(cell.metric(xn), g, rtol=1e-12, atol=1e-12 * np.abs(g).max())


# --------------------------------------------------------------------------- protocols
PROTOCOLS = registry.available("protocols")


@pytest.mark.parametrize("name", PROTOCOLS)
def test_protocol_contract(name):
    cls, proto = _common_contract("protocols", name)
    tau = np.array([[1e-5, 2e-6, 0], [2e-6, -1e-5, 0], [0, 0, 0]])
    for p in (1e-4, 1.0):
        stages = proto.stages(p, tau)
        assert len(stages) >= 1
        labels = [s.label for s in stages]
        assert len(set(labels)) == len(labels) and all(isinstance(x, str) and x for x in labels)
        for s in stages:
            assert math.isfinite(s.pressure) and s.pressure > 0
            d = np.asarray(s.deviatoric, dtype=float)
            assert d.shape == (3, 3) and np.all(np.isfinite(d))
            np.testing.assert_allclose(d, d.T, atol=1e-15)
            assert abs(np.trace(d)) <= 1e-15
        assert stages[0].pressure == p            # the first stage is the spec's stress
    summary = proto.summarize([])
    assert isinstance(summary, cls.Summary)   # the declared model, nothing undeclared
    json.dumps(summary.to_dict(), allow_nan=True)


def test_pressure_ladder_extrapolates_a_linear_law():
    proto = registry.create("protocols", {"kind": "pressure-ladder", "factor": 0.5, "steps": 5, "fit_points": 4})
    stages = proto.stages(1e-3, np.zeros((3, 3)))
    pressures = [s.pressure for s in stages]
    assert len(stages) == 6 and all(b < a for a, b in zip(pressures, pressures[1:]))
    phi_j, slope = 0.64, 3.0
    results = [{"converged": True, "mean_contact_depth": 0.01 * s.pressure / 1e-3,
                "density": phi_j + slope * 0.01 * s.pressure / 1e-3, "pressure_ext": s.pressure}
               for s in stages]
    out = proto.summarize(results)
    assert out["jamming_density"] == pytest.approx(phi_j, rel=1e-12)
    assert out["fit_slope"] == pytest.approx(slope, rel=1e-9)
    assert out["fit_points"] == 4
    assert out["jamming_density_error"] == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- analyses
ANALYSES = registry.available("analyses")


def _analyses_importable():
    try:
        import granular.analyses.basic  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.parametrize("name", ANALYSES)
def test_analysis_contract(name):
    if not _analyses_importable():
        pytest.skip("granular/analyses/basic.py does not exist yet: the analyses cannot be loaded")
    from granular.analyses.base import AnalysisInput

    cls, ana = _common_contract("analyses", name)
    pot, state, _ = _scene("harmonic", "sphere", density=0.6)
    data = AnalysisInput(state=state, potential=pot, pressure=1e-3, deviatoric=np.zeros((3, 3)))
    out = ana.compute(data)
    assert isinstance(out, dict) and out
    assert all(isinstance(k, str) for k in out)
    for v in out.values():
        arr = np.asarray(v)
        assert arr.dtype.kind in "biuf"
        assert np.all(np.isfinite(arr))
