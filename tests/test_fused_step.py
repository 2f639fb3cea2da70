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


def _stepper(optimizer: dict, n=32, seed=2, pressure=1e-3):
    """A sphere problem, its L-BFGS and a started state (the compiled step built)."""
    from granular import registry
    from granular.optimizers.base import Point, evaluate

    spec = RunSpec.model_validate(sphere_spec(n, n, seed=seed, pressure=pressure))
    sim = granular.Simulation(spec)
    problem = sim.problem(sim.initial_state(), spec.stress.pressure, None, None)
    opt = registry.create("optimizers", optimizer)
    x = problem.x0.copy()
    f, g, _ = evaluate(problem, x)
    point = Point(x, f, g, 0, 1)
    st = opt.start(problem, point)
    assert st.fused is not None
    return problem, opt, point, st


def _saved(problem, point, st):
    mem = st.mem
    return dict(S=mem.S.copy(), Y=mem.Y.copy(), rho=mem.rho.copy(), head=mem.head, count=mem.count,
                gamma=st.gamma, alpha_scale=st.alpha_scale, failures=st.failures, since_D=st.since_D,
                D=None if st.D is None else st.D.copy(), last=problem._last,
                evaluations=problem.evaluations, point_evaluations=point.evaluations)


def _restore(problem, point, st, s):
    mem = st.mem
    mem.S[:], mem.Y[:], mem.rho[:] = s["S"], s["Y"], s["rho"]
    mem.head, mem.count = s["head"], s["count"]
    st.gamma, st.alpha_scale, st.failures, st.since_D = s["gamma"], s["alpha_scale"], s["failures"], s["since_D"]
    st.D = None if s["D"] is None else s["D"].copy()
    problem._last, problem.evaluations, point.evaluations = s["last"], s["evaluations"], s["point_evaluations"]


def _after(problem, point, st, out):
    last = problem._last
    arrays = {f"last.{k}": np.asarray(v).tobytes() for k, v in last.items()
              if k not in ("ev", "xref", "core")}
    ev = last["ev"]
    arrays.update({f"ev.{k}": np.asarray(getattr(ev, k)).tobytes() for k in
                   ("energy", "forces", "torques", "virial", "n_contacts", "contact_force_sum",
                    "grain_stiffness", "bulk_stiffness") if getattr(ev, k) is not None})
    return dict(x=out.x.tobytes(), value=out.value, gradient=out.gradient.tobytes(),
                S=st.mem.S.tobytes(), Y=st.mem.Y.tobytes(), rho=st.mem.rho.tobytes(), head=st.mem.head,
                count=st.mem.count, gamma=st.gamma, D=st.D.tobytes(), alpha_scale=st.alpha_scale,
                evaluations=problem.evaluations, point_evaluations=point.evaluations,
                residuals=problem.check(out.x).residuals, **arrays)


def compare_compiled_steps(problem, opt, point, st, after, steps=300):
    """Run ``steps`` iterations; wherever the compiled step takes one, redo it from the saved
    state with the Python step and assert that ``after`` (the state it leaves, in bytes) is the
    same.  Returns ``(compared, longer)``: steps compared, and those whose line search took three
    or more trials."""
    fused_step = st.fused
    compared = longer = 0
    for _ in range(steps):
        s = _saved(problem, point, st)
        out_c = fused_step.step(point, st)
        if out_c is not None:
            got = after(problem, point, st, out_c)
            trials = point.evaluations - s["point_evaluations"]
            _restore(problem, point, st, s)
            st.fused = None
            out_p = opt.step(problem, point, st)
            st.fused = fused_step
            assert after(problem, point, st, out_p) == got
            compared += 1
            longer += trials >= 3
        else:
            out_p = opt.step(problem, point, st)
        if out_p.x is None:
            continue
        point.x, point.value, point.gradient = out_p.x, out_p.value, out_p.gradient
        point.iteration += 1
    return compared, longer


def count_handed_back(problem, opt, point, st, steps=300):
    """Run ``steps`` iterations; assert that every step the compiled path hands back left the
    state untouched (bit for bit); return how many were handed back after the first."""
    handed_back = 0
    for _ in range(steps):
        s = _saved(problem, point, st)
        out = st.fused.step(point, st)
        if out is None:
            now = _saved(problem, point, st)
            assert now["last"] is s["last"]
            for key, value in s.items():
                if isinstance(value, np.ndarray):
                    # bit for bit: the memory's unused slots are uninitialized and may hold NaNs
                    assert now[key].tobytes() == value.tobytes(), key
                elif key != "last":
                    assert now[key] == value, key
            handed_back += point.iteration > 0 and st.mem.count > 0
            out = opt.step(problem, point, st)   # the Python step (it may fail the search)
        if out.x is None:
            continue
        point.x, point.value, point.gradient = out.x, out.value, out.gradient
        point.iteration += 1
    return handed_back


@pytest.mark.parametrize("c2", [0.9, 0.1])
def test_each_compiled_step_is_the_python_step(c2):
    """Step by step from the same state: memory, γ, D, the problem's cached evaluation, the
    convergence residuals and both evaluation counters, in bytes; c2 = 0.1 makes the line
    search bracket (secant, quadratic and bisection trials)."""
    problem, opt, point, st = _stepper({"kind": "lbfgs", "c2": c2})
    compared, longer = compare_compiled_steps(problem, opt, point, st, _after)
    assert compared > 200
    if c2 == 0.1:
        assert longer > 0   # the bracketing branches were compared too


def test_a_handed_back_step_changes_nothing():
    problem, opt, point, st = _stepper({"kind": "lbfgs", "c2": 0.1, "max_linesearch": 2})
    assert count_handed_back(problem, opt, point, st) > 0


def test_compiled_step_gating_more_cases(monkeypatch):
    from granular import registry
    from granular.kernels import pairs

    def build(spec_data, optimizer=None):
        spec = RunSpec.model_validate(spec_data)
        sim = granular.Simulation(spec)
        dev = None
        if spec_data.get("stress", {}).get("deviatoric") is not None:
            dev = np.asarray(spec_data["stress"]["deviatoric"], dtype=float)
        problem = sim.problem(sim.initial_state(), spec.stress.pressure, dev, None)
        opt = registry.create("optimizers", optimizer or {"kind": "lbfgs"})
        return fused.SphereStep.build(problem, opt.params)

    base = sphere_spec(8, 8, seed=1, pressure=1e-3)
    assert build(base) is not None
    one = {**base, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 1}]}
    assert build(one) is None                                                # one grain
    shear = {**base, "stress": {"pressure": 1e-3, "deviatoric": [[0, 1e-4, 0], [1e-4, 0, 0], [0, 0, 0]]}}
    assert build(shear) is None                                              # deviatoric stress
    monkeypatch.setattr(pairs, "PARALLEL_MIN_PAIRS", 0)
    assert build(base) is None                                               # the parallel loop
