"""The compiled L-BFGS iteration of harmonic spheres in a variable cell is the Python one, bit for bit."""
from __future__ import annotations

import numpy as np
import pytest

import granular
from granular.optimizers import fused
from granular.spec import RunSpec

from conftest import sphere_spec

_STEP = fused.SphereStep.step   # the unwrapped method (each run below wraps it afresh)


def _run(monkeypatch, enabled: bool, spec: dict):
    """The run with the compiled step on or off, and how many steps it took / handed back."""
    counts = {"taken": 0, "handed_back": 0}

    def counting(self, point, st):
        out = _STEP(self, point, st)
        counts["taken" if out is not None else "handed_back"] += 1
        return out

    monkeypatch.setenv("GRANULAR_FUSED", "1" if enabled else "0")
    monkeypatch.setattr(fused.SphereStep, "step", counting)
    result = granular.run(RunSpec.model_validate(spec))
    return result, counts


@pytest.mark.parametrize("seed, pressure", [(3, 1e-3), (5, 1e-2)])
def test_compiled_sphere_step_is_the_python_step(monkeypatch, seed, pressure):
    spec = sphere_spec(40, 40, seed=seed, pressure=pressure)
    off, c_off = _run(monkeypatch, False, spec)
    on, c_on = _run(monkeypatch, True, spec)
    assert c_off["taken"] == 0 and c_off["handed_back"] == 0       # never built when off
    # it carries nearly every iteration; the rest (empty memory after a start or re-basing,
    # Verlet rebuilds, unusual line searches) it hands back to the Python step
    assert c_on["taken"] > 0.8 * on.summary["iterations"], c_on
    assert c_on["handed_back"] > 0, c_on
    assert on.summary["iterations"] == off.summary["iterations"]
    assert on.summary["evaluations"] == off.summary["evaluations"]
    assert on.summary["converged"] and off.summary["converged"]
    assert np.array_equal(on.state.fractional, off.state.fractional)
    assert np.array_equal(on.state.cell, off.state.cell)
    assert on.summary["enthalpy"] == off.summary["enthalpy"]


def test_compiled_step_applies_only_where_it_is_exact():
    from granular import registry
    from granular.optimizers.lbfgs import LBFGS

    def built(spec_changes: dict, optimizer: dict | None = None) -> bool:
        spec = RunSpec.model_validate({**sphere_spec(8, 8, seed=1, pressure=1e-3), **spec_changes})
        sim = granular.Simulation(spec)
        problem = sim.problem(sim.initial_state(), spec.stress.pressure, None, None)
        opt = registry.create("optimizers", optimizer or {"kind": "lbfgs"})
        assert isinstance(opt, LBFGS)
        return fused.SphereStep.build(problem, opt.params) is not None

    assert built({})
    assert not built({"cell": {"kind": "fixed-shape"}})
    assert not built({}, {"kind": "lbfgs", "precondition": "none"})
    assert not built({}, {"kind": "lbfgs", "precondition_every": 2})
    assert not built({}, {"kind": "lbfgs", "precondition": "contacts"})
