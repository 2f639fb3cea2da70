"""Optimizers on small analytic problems.

Every problem here is a plain class with the :class:`~granular.optimizers.base.Problem`
methods; its ``check`` is the only convergence test (as in the real runs).
"""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from granular import registry
from granular.optimizers.base import Check, Optimizer, Problem
from granular.optimizers.fire import FIRE
from granular.optimizers.lbfgs import LBFGS
from granular.optimizers.scipy_lbfgsb import ScipyLBFGSB

OURS = [LBFGS, FIRE]
ALL = [LBFGS, FIRE, ScipyLBFGSB]


# --------------------------------------------------------------------------- problems
class _Base:
    """Counts evaluations; check is ``max|g| ≤ tol·max|g(x0)|`` (relative) or absolute."""

    relative = True

    def __init__(self, tol: float) -> None:
        self.tol = tol
        self.g0 = None
        self.evaluations = 0
        self.points: list[np.ndarray] = []

    def value_and_gradient(self, x):
        self.evaluations += 1
        self.points.append(np.array(x))
        return self._fg(x)

    def check(self, x) -> Check:
        g = self._fg(x)[1]
        r = float(np.abs(g).max())
        if self.relative:
            if self.g0 is None:
                self.g0 = r
            r = r / self.g0
        return Check(bool(r <= self.tol), {"gradient": r})

    def max_step(self, x, d):
        return np.inf

    def rebase(self, x):
        return None


class Quadratic(_Base):
    """``f = offset + ½ (x-c)ᵀA(x-c)`` with three variable classes of curvature 1, 1e3, 1e6.

    ``A = S^{1/2} B S^{1/2}``, ``B`` a well-conditioned coupling (condition ~3),
    so the whole problem has condition ~1e6.  ``preconditioner`` is
    ``"exact"`` (``1/S`` times an arbitrary scale), ``"identity"`` (wrong by
    1e6 between classes) or ``"noisy"`` (``1/S`` with random factors in
    [0.1, 10]).
    """

    def __init__(self, n=60, cond=1e6, offset=0.0, preconditioner="exact", tol=1e-10,
                 scale=1e3, seed=0):
        super().__init__(tol)
        rng = np.random.default_rng(seed)
        self.s = np.logspace(0, np.log10(cond), 3)[np.arange(n) % 3]
        B = rng.normal(size=(n, n)) * (0.3 / np.sqrt(n))
        B = np.eye(n) + 0.5 * (B + B.T)
        self.A = np.sqrt(self.s)[:, None] * B * np.sqrt(self.s)[None, :]
        self.c = rng.normal(size=n)
        self.offset = offset
        self.kind = preconditioner
        self.scale = scale
        self.noise = 10.0 ** rng.uniform(-1, 1, size=n)
        self.n = n

    def _fg(self, x):
        r = x - self.c
        Ar = self.A @ r
        return self.offset + 0.5 * float(r @ Ar), Ar

    def preconditioner(self, x):
        if self.kind == "identity":
            return np.ones_like(x)
        D = self.scale / self.s
        return D * self.noise if self.kind == "noisy" else D

    def x0(self):
        return np.zeros(self.n)


class Rosenbrock(_Base):
    """Chained Rosenbrock, minimum at ones; absolute check on ``max|g|``."""

    relative = False

    def __init__(self, n=20, offset=0.0, tol=1e-8):
        super().__init__(tol)
        self.n, self.offset = n, offset

    def _fg(self, x):
        a = x[1:] - x[:-1] ** 2
        b = 1.0 - x[:-1]
        g = np.zeros_like(x)
        g[:-1] = -400.0 * x[:-1] * a - 2.0 * b
        g[1:] += 200.0 * a
        return self.offset + float(np.sum(100.0 * a * a + b * b)), g

    def preconditioner(self, x):
        return np.ones_like(x)

    def x0(self):
        x = np.ones(self.n)
        x[::2] = -1.2
        return x


class Dilute(_Base):
    """Like a dilute start: ``f = -w·x + ½k Σ max(0, x - b)²`` is linear (no
    curvature, unbounded below along the descent direction) until each
    "contact" at ``x_i = b_i``, and steps are capped at ``|Δx|_∞ ≤ cap``."""

    def __init__(self, n=12, k=1e3, cap=0.1, tol=1e-10, seed=1):
        super().__init__(tol)
        rng = np.random.default_rng(seed)
        self.w = rng.uniform(0.5, 1.5, size=n)
        self.b = rng.uniform(3.0, 6.0, size=n)
        self.k, self.cap, self.n = k, cap, n
        self.base = None  # x of the latest max_step call
        self.violations = 0

    def value_and_gradient(self, x):
        if self.base is not None and np.abs(x - self.base).max() > self.cap * (1 + 1e-12):
            self.violations += 1
        return super().value_and_gradient(x)

    def _fg(self, x):
        o = np.maximum(x - self.b, 0.0)
        return float(-self.w @ x + 0.5 * self.k * (o @ o)), -self.w + self.k * o

    def preconditioner(self, x):
        return np.ones_like(x)

    def max_step(self, x, d):
        self.base = np.array(x)
        m = float(np.abs(d).max())
        return self.cap / m if m > 0 else np.inf

    def x0(self):
        return np.zeros(self.n)

    def solution(self):
        return self.b + self.w / self.k


class Walled(_Base):
    """``f = ½ Σ λ (x-c)²`` inside the ball ``|x| < R``, ``inf`` (and NaN
    gradient) outside; the minimum is near the wall and the preconditioner is
    100 times too large, so first trials land outside."""

    def __init__(self, n=10, R=1.0, tol=1e-10, seed=2):
        super().__init__(tol)
        rng = np.random.default_rng(seed)
        c = rng.normal(size=n)
        self.c = 0.9 * R * c / np.linalg.norm(c)
        self.lam = np.linspace(1.0, 10.0, n)
        self.R, self.n = R, n
        self.nonfinite = 0

    def _fg(self, x):
        if np.linalg.norm(x) >= self.R:
            return np.inf, np.full_like(x, np.nan)
        r = x - self.c
        return 0.5 * float(self.lam @ (r * r)), self.lam * r

    def value_and_gradient(self, x):
        f, g = super().value_and_gradient(x)
        self.nonfinite += not np.isfinite(f)
        return f, g

    def preconditioner(self, x):
        return 100.0 / self.lam

    def x0(self):
        return np.zeros(self.n)


class Rebasing(Quadratic):
    """The quadratic in a parametrization ``y = a·x`` whose scale ``a`` doubles
    at every 4th ``rebase`` call, three times (an equivalent point, as a cell
    re-reduction)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.a = 1.0
        self.calls = 0
        self.rebases = 0

    def _fg(self, x):
        f, g = super()._fg(self.a * x)
        return f, self.a * g

    def preconditioner(self, x):
        return super().preconditioner(x) / self.a ** 2

    def rebase(self, x):
        self.calls += 1
        if self.calls % 4 or self.rebases >= 3:
            return None
        self.rebases += 1
        self.a *= 2.0
        return x / 2.0


def run(cls, problem, budget, **params):
    opt = cls(**params)
    assert isinstance(problem, Problem)
    res = opt.minimize(problem, problem.x0(), max_iterations=budget)
    assert np.isfinite(res.x).all() and np.isfinite(res.value) and np.isfinite(res.gradient).all()
    return res


# --------------------------------------------------------------------------- convergence
# iteration budgets: a few times what each method needs (see the report in the PR)
@pytest.mark.parametrize("cls,budget", [(LBFGS, 60), (FIRE, 600), (ScipyLBFGSB, 60)])
@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e4])
def test_quadratic_exact_preconditioner(cls, budget, scale):
    """Condition 1e6, exact diagonal up to an arbitrary scale: a handful of iterations."""
    res = run(cls, Quadratic(scale=scale), budget)
    assert res.converged, res.message
    assert res.check.residuals["gradient"] <= 1e-10


@pytest.mark.parametrize("cls,budget", [(LBFGS, 3000), (FIRE, 6000), (ScipyLBFGSB, 3000)])
def test_quadratic_noisy_preconditioner(cls, budget):
    res = run(cls, Quadratic(preconditioner="noisy"), budget)
    assert res.converged, res.message


@pytest.mark.parametrize("cls,budget", [(LBFGS, 8000), (FIRE, 20000), (ScipyLBFGSB, 8000)])
def test_quadratic_wrong_preconditioner(cls, budget):
    """Identity on a condition-1e6 problem: slow but must get there."""
    res = run(cls, Quadratic(preconditioner="identity"), budget)
    assert res.converged, res.message


@pytest.mark.parametrize("cls,budget", [(LBFGS, 400), (FIRE, 3000), (ScipyLBFGSB, 400)])
@pytest.mark.parametrize("n", [10, 50])
def test_rosenbrock(cls, budget, n):
    p = Rosenbrock(n)
    res = run(cls, p, budget)
    assert res.converged, res.message
    np.testing.assert_allclose(res.x, 1.0, atol=1e-7)


# --------------------------------------------------------------------------- round-off in f
@pytest.mark.parametrize("cls,budget", [
    (LBFGS, 60), (FIRE, 600),
    pytest.param(ScipyLBFGSB, 60, marks=pytest.mark.xfail(
        reason="value-based line search: stops when f differences are round-off", strict=False)),
])
def test_huge_offset_quadratic(cls, budget):
    """f = 1e8 + q(x): value differences are lost after a few iterations
    (ulp(1e8) ≈ 1.5e-8), the gradient must still reach 1e-10 relative."""
    res = run(cls, Quadratic(offset=1e8), budget)
    assert res.converged, res.message
    assert res.check.residuals["gradient"] <= 1e-10


@pytest.mark.parametrize("cls,budget", [(LBFGS, 8000), (FIRE, 20000)])
def test_huge_offset_wrong_preconditioner(cls, budget):
    """The same with an identity preconditioner: thousands of iterations, all
    but the first few decided on derivatives only."""
    res = run(cls, Quadratic(offset=1e8, preconditioner="identity"), budget)
    assert res.converged, res.message


@pytest.mark.parametrize("cls,budget", [
    (LBFGS, 400), (FIRE, 3000),
    pytest.param(ScipyLBFGSB, 400, marks=pytest.mark.xfail(
        reason="value-based line search: stops when f differences are round-off", strict=False)),
])
def test_huge_offset_rosenbrock(cls, budget):
    res = run(cls, Rosenbrock(20, offset=1e8, tol=1e-9), budget)
    assert res.converged, res.message
    np.testing.assert_allclose(res.x, 1.0, atol=1e-8)


def test_lbfgs_line_search_is_derivative_based():
    """With the offset, the approximate-Wolfe branch must carry the run: almost
    every iteration still costs a single evaluation."""
    p = Quadratic(offset=1e8, preconditioner="identity")
    res = run(LBFGS, p, 8000)
    assert res.converged
    assert res.evaluations <= 1.2 * res.iterations


# --------------------------------------------------------------------------- step limits
@pytest.mark.parametrize("cls", OURS)
def test_max_step_is_honoured(cls):
    p = Dilute()
    xs = [p.x0()]
    res = cls().minimize(p, p.x0(), callback=lambda info: xs.append(info.x), max_iterations=5000)
    assert res.converged, res.message
    steps = np.abs(np.diff(np.array(xs), axis=0)).max(axis=1)
    assert steps.max() <= p.cap * (1 + 1e-12)
    assert p.violations == 0  # no trial point beyond the cap either
    np.testing.assert_allclose(res.x, p.solution(), rtol=1e-9)
    # the linear (dilute) stretch is crossed at the cap, not in tiny steps
    first_contact = next(k for k, x in enumerate(xs) if (x >= p.b).any())
    assert first_contact <= 2 * p.b.min() / p.cap + 30


def test_lbfgs_dilute_start_without_cap():
    """Unbounded max_step: the line search must expand until the kink."""
    p = Dilute()
    p.max_step = lambda x, d: np.inf
    res = run(LBFGS, p, 500)
    assert res.converged, res.message
    np.testing.assert_allclose(res.x, p.solution(), rtol=1e-9)


@pytest.mark.parametrize("cls,budget,params", [
    (LBFGS, 200, {}),
    # unscaled unit masses and Δt above the stability limit 2/√10: the first steps overshoot
    (FIRE, 3000, {"auto_scale": False, "precondition": False, "dt": 1.0, "dt_max": 10.0}),
])
def test_non_finite_region(cls, budget, params):
    p = Walled()
    res = run(cls, p, budget, **params)
    assert res.converged, res.message
    assert p.nonfinite > 0  # the region was actually hit
    np.testing.assert_allclose(res.x, p.c, atol=1e-9)


@pytest.mark.parametrize("auto_scale", [True, False])
def test_fire_never_moves_into_non_finite_region(auto_scale):
    p = Walled()
    xs = []
    res = FIRE(auto_scale=auto_scale).minimize(p, p.x0(), callback=lambda info: xs.append(info.x), max_iterations=3000)
    assert res.converged
    assert max(np.linalg.norm(x) for x in xs) < p.R


@pytest.mark.parametrize("cls,budget", [(LBFGS, 200), (FIRE, 2000), (ScipyLBFGSB, 200)])
def test_rebase(cls, budget):
    p = Rebasing()
    res = run(cls, p, budget)
    assert res.converged, res.message
    assert p.rebases == 3
    np.testing.assert_allclose(p.a * res.x, p.c, rtol=0, atol=1e-3)  # cond 1e6, |g| ≤ 1e-10·|g0|


def test_lbfgs_gives_up_cleanly_when_tolerance_is_below_noise():
    """A check that can never pass (gradient floor from round-off): the run
    must stop with converged=False and a message, not loop or go NaN."""
    p = Quadratic(offset=1e8, tol=-1.0)
    res = run(LBFGS, p, 100000)
    assert not res.converged
    assert "line search failed" in res.message or "zero gradient" in res.message


# --------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("cls", ALL)
def test_deterministic(cls):
    r1 = run(cls, Rosenbrock(20), 5000)
    r2 = run(cls, Rosenbrock(20), 5000)
    assert np.array_equal(r1.x, r2.x)
    assert (r1.iterations, r1.evaluations) == (r2.iterations, r2.evaluations)


def test_evaluations_counted_honestly():
    for cls in ALL:
        p = Rosenbrock(10)
        res = run(cls, p, 5000)
        assert res.evaluations == p.evaluations, cls


def test_lbfgs_memory_helps():
    its = {m: run(LBFGS, Rosenbrock(30), 5000, memory=m).iterations for m in (1, 10)}
    assert its[10] < its[1]


# --------------------------------------------------------------------------- parameters
def test_params_are_strict():
    with pytest.raises(ValidationError):
        LBFGS(memroy=5)
    with pytest.raises(ValidationError):
        LBFGS(c1=0.5, c2=0.4)
    with pytest.raises(ValidationError):
        FIRE(dt=2.0, dt_max=1.0)
    with pytest.raises(ValidationError):
        ScipyLBFGSB(tol=1e-3)


# --------------------------------------------------------------------------- plugin contract
NAMES = registry.available("optimizers")


def test_registry_has_the_three():
    assert {"lbfgs", "fire", "scipy-lbfgsb"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_contract_minimizes_quadratic(name):
    cls = registry.load("optimizers", name)
    assert issubclass(cls, Optimizer)
    opt = cls(**cls.example_params())
    p = Quadratic(n=30, tol=1e-8)
    res = opt.minimize(p, p.x0(), max_iterations=5000)
    assert res.converged, res.message
    assert res.check is not None and res.check.converged
    assert res.iterations > 0 and res.evaluations >= res.iterations
    np.testing.assert_allclose(res.gradient, p.A @ (res.x - p.c), rtol=0, atol=1e-12 * p.g0 + 1e-300)


@pytest.mark.parametrize("name", NAMES)
def test_contract_callback_stop(name):
    cls = registry.load("optimizers", name)
    opt = cls(**cls.example_params())
    p = Quadratic(n=30, preconditioner="identity")
    seen = []

    def cb(info):
        seen.append(info.iteration)
        assert info.check.residuals == p.check(info.x).residuals
        return info.iteration >= 3

    res = opt.minimize(p, p.x0(), callback=cb)
    assert seen == [1, 2, 3]
    assert res.iterations == 3 and not res.converged
    assert "callback" in res.message


@pytest.mark.parametrize("name", NAMES)
def test_contract_spec_round_trip(name):
    cls = registry.load("optimizers", name)
    opt = cls(**cls.example_params())
    again = registry.create("optimizers", opt.to_spec())
    assert again.params == opt.params
    assert again.to_spec()["kind"] == name


@pytest.mark.parametrize("name", NAMES)
def test_contract_converged_at_start(name):
    cls = registry.load("optimizers", name)
    p = Quadratic(n=12, tol=1e-8)
    p.g0 = 1.0
    res = cls(**cls.example_params()).minimize(p, p.c.copy())
    assert res.converged and res.iterations == 0


# --------------------------------------------------------------------------- one loop, one iteration limit
@pytest.mark.parametrize("name", NAMES)
def test_optimizer_max_iterations_is_refused(name):
    """Issue #12: ``optimizer.max_iterations`` was accepted and ignored (5 ran 881 iterations)."""
    cls = registry.load("optimizers", name)
    with pytest.raises(ValidationError, match="optimizer.max_iterations: not an optimizer parameter; "
                                              "the iteration limit is convergence.max_iterations"):
        cls(max_iterations=5)


def test_validate_refuses_optimizer_max_iterations(tmp_path):
    from conftest import run_cli, sphere_spec, write_json

    spec = write_json(tmp_path / "s.json", sphere_spec(4, 4, optimizer={"kind": "fire", "max_iterations": 5}))
    proc = run_cli("validate", spec, check_rc=2)
    assert "optimizer.max_iterations: not an optimizer parameter; the iteration limit is " \
           "convergence.max_iterations" in proc.stderr


@pytest.mark.parametrize("name", NAMES)
def test_minimize_default_iteration_limit(name, monkeypatch):
    """Called from Python without a limit, the loop stops at ``base.DEFAULT_MAX_ITERATIONS``."""
    from granular.optimizers import base

    assert base.DEFAULT_MAX_ITERATIONS == 1_000_000
    monkeypatch.setattr(base, "DEFAULT_MAX_ITERATIONS", 4)
    cls = registry.load("optimizers", name)
    p = Quadratic(preconditioner="identity")
    res = cls().minimize(p, p.x0())
    assert (res.iterations, res.converged) == (4, False)
    assert res.message == "maximum number of iterations reached"


def _trace(res, infos):
    return ([(i.iteration, i.evaluations, i.x.tobytes(), i.value, i.gradient.tobytes()) for i in infos],
            res.iterations, res.evaluations, res.x.tobytes(), res.value, res.message, res.converged)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("problem", ["quadratic", "walled", "rebasing"])
def test_iterate_is_minimize(name, problem):
    """``iterate`` yields exactly what ``minimize`` passes to its callback, and ends with its result."""
    cls = registry.load("optimizers", name)
    make = {"quadratic": lambda: Quadratic(preconditioner="noisy"), "walled": Walled,
            "rebasing": Rebasing}[problem]
    p1 = make()
    seen = []
    r1 = cls().minimize(p1, p1.x0(), callback=seen.append, max_iterations=4000)
    p2 = make()
    run = cls().iterate(p2, p2.x0(), max_iterations=4000)
    infos = list(run)
    assert run.done
    assert _trace(run.result, infos) == _trace(r1, seen)
    assert p1.evaluations == p2.evaluations


@pytest.mark.parametrize("name", NAMES)
def test_iterate_break_stops_like_a_callback(name):
    cls = registry.load("optimizers", name)
    p = Quadratic(n=30, preconditioner="identity")
    run = cls().iterate(p, p.x0())
    for info in run:
        if info.iteration == 3:
            break
    res = run.result
    assert res.iterations == 3 and not res.converged
    assert res.message == "stopped by callback"
    run = cls().iterate(p, p.x0())
    for info in run:
        if info.iteration == 2:
            run.stop("stopped by an observer")
    assert run.result.iterations == 2 and run.result.message == "stopped by an observer"


@pytest.mark.parametrize("cls", OURS)
@pytest.mark.parametrize("at", [1, 7, 40])
def test_resume_through_iterate_is_bit_identical(cls, at):
    """A snapshot taken at any iteration continues bit-for-bit (Rosenbrock, absolute check)."""
    full = []
    ref = cls().minimize(Rosenbrock(10), Rosenbrock(10).x0(), callback=full.append, max_iterations=5000)
    assert ref.converged and ref.iterations > at
    snap = {}
    run = cls().iterate(Rosenbrock(10), Rosenbrock(10).x0(), max_iterations=5000)
    for info in run:
        if info.iteration == at:
            snap = {"x": info.x, "state": info.snapshot()}
            break
    rest = list(cls().iterate(Rosenbrock(10), snap["x"], max_iterations=5000, resume=snap["state"]))
    res_run = cls().iterate(Rosenbrock(10), snap["x"], max_iterations=5000, resume=snap["state"])
    for _ in res_run:
        pass
    assert [i.x.tobytes() for i in rest] == [i.x.tobytes() for i in full[at:]]
    assert [i.evaluations for i in rest] == [i.evaluations for i in full[at:]]
    assert (res_run.result.iterations, res_run.result.evaluations, res_run.result.x.tobytes()) == \
        (ref.iterations, ref.evaluations, ref.x.tobytes())


def test_an_optimizer_writes_only_its_step():
    """A third-party optimizer: preconditioned gradient descent at the step cap, nothing else.

    The base class does the first evaluation, checks, rebases, counts, stops and resumes."""
    from granular.optimizers.base import StepOutcome

    class Descent(Optimizer):
        def start(self, problem, point):
            return {"steps": 0}

        def step(self, problem, point, state):
            d = -0.6 * problem.preconditioner(point.x) * point.gradient
            d *= min(1.0, problem.max_step(point.x, d))
            xn = point.x + d
            f, g, finite = point.evaluate(problem, xn)
            if not finite:
                return StepOutcome.stop("non-finite")
            state["steps"] += 1
            return StepOutcome.moved(xn, f, g)

        def snapshot(self, state):
            return dict(state)

        def restore(self, problem, point, snapshot):
            return {"steps": snapshot["steps"]}

    p = Rebasing(preconditioner="exact", scale=1.0)
    seen = []
    res = Descent().minimize(p, p.x0(), callback=seen.append, max_iterations=20000)
    assert res.converged, res.message
    assert p.rebases == 3
    assert res.evaluations == p.evaluations == res.iterations + 1 + p.rebases
    assert [i.iteration for i in seen] == list(range(1, res.iterations + 1))
    assert seen[-1].snapshot() == {"steps": res.iterations, "iteration": res.iterations,
                                   "evaluations": res.evaluations}
    capped = Descent().minimize(Quadratic(), Quadratic().x0(), max_iterations=3)
    assert capped.iterations == 3 and capped.message == "maximum number of iterations reached"


def test_scipy_iterate_abandoned_frees_its_thread():
    import threading

    p = Quadratic(n=30, preconditioner="identity")
    run = ScipyLBFGSB().iterate(p, p.x0())
    next(run)
    assert any(t.name == "granular-optimizer" for t in threading.enumerate())
    run.close()
    assert not any(t.name == "granular-optimizer" for t in threading.enumerate())


def test_stored_specs_of_older_files_are_upgraded():
    """Run files written before #12 store ``optimizer.max_iterations`` (it was ignored):
    ``upgrade_stored_spec`` drops it so that they can still be resumed and analysed."""
    import json

    from granular.optimizers.base import upgrade_stored_spec
    from granular.spec import RunSpec, SpecError

    from conftest import sphere_spec

    old = sphere_spec(4, 4, optimizer={"kind": "lbfgs", "max_iterations": 1_000_000, "memory": 7})
    with pytest.raises(SpecError, match="optimizer.max_iterations"):
        RunSpec.from_data(old)
    spec = RunSpec.from_data(upgrade_stored_spec(json.dumps(old)))
    assert spec.optimizer["memory"] == 7 and "max_iterations" not in spec.optimizer
    assert upgrade_stored_spec(old)["optimizer"] == {"kind": "lbfgs", "memory": 7}
    assert old["optimizer"]["max_iterations"] == 1_000_000  # the caller's data is not changed
    assert upgrade_stored_spec("not json") == "not json"
