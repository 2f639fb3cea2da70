"""The compiled L-BFGS iteration of polyhedra in a variable cell is the Python one, bit for bit.

Whole runs with the compiled step on and off (one thread: the serial pair loop; two threads
with the parallel loop forced on a small scene), step by step from the same state (memory, γ,
D, the problem's cached evaluation with its forces and torques, the residuals, both evaluation
counters), a handed-back step changing nothing, and the cases where it must not be built.
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

import granular
from granular._numba import threads
from granular.optimizers import fused
from granular.spec import RunSpec

from test_fused_step import _after, compare_compiled_steps, count_handed_back

_STEP = fused.PolyhedronStep.step


def _tetrahedra(n=24, seed=2, pressure=1e-4, **changes):
    spec = {"seed": seed, "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": n}],
            "potential": {"kind": "overlap-volume", "modulus": 1.0}, "cell": {"kind": "variable"},
            "stress": {"pressure": pressure}, "initial": {"kind": "random", "density": 0.001},
            "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 8000}}
    spec.update(changes)
    return spec


def _run(monkeypatch, enabled: bool, spec: dict):
    counts = {"taken": 0, "handed_back": 0}

    def counting(self, point, st):
        out = _STEP(self, point, st)
        counts["taken" if out is not None else "handed_back"] += 1
        return out

    monkeypatch.setenv("GRANULAR_FUSED", "1" if enabled else "0")
    monkeypatch.setattr(fused.PolyhedronStep, "step", counting)
    return granular.run(RunSpec.model_validate(spec)), counts


def _same_run(on, off):
    assert on.summary["iterations"] == off.summary["iterations"]
    assert on.summary["evaluations"] == off.summary["evaluations"]
    assert on.summary["converged"] == off.summary["converged"]
    assert on.summary["message"] == off.summary["message"]
    for name in ("fractional", "cell", "orientations"):
        assert getattr(on.state, name).tobytes() == getattr(off.state, name).tobytes(), name
    assert on.summary["enthalpy"] == off.summary["enthalpy"]


@pytest.mark.parametrize("seed, shape", [(2, "tetrahedron"), (3, "cube")])   # the cubes stop at the limit
def test_compiled_polyhedron_step_is_the_python_step(monkeypatch, seed, shape):
    spec = _tetrahedra(seed=seed, grains=[{"shape": {"kind": shape, "volume": 1.0}, "count": 24}])
    with threads(1):
        off, c_off = _run(monkeypatch, False, spec)
        on, c_on = _run(monkeypatch, True, spec)
    assert c_off == {"taken": 0, "handed_back": 0}                     # never built when off
    assert c_on["taken"] > 0.8 * on.summary["iterations"], c_on
    assert c_on["handed_back"] > 0, c_on
    assert on.summary["iterations"] > 1000
    _same_run(on, off)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba's pool has one thread here")
def test_compiled_step_with_the_parallel_pair_loop(monkeypatch):
    """Where the Python path runs the parallel pair loop, the compiled step runs it too (from
    compiled code), and the run is the same bits as without the compiled step and as on one
    thread."""
    from granular.kernels import clip

    monkeypatch.setattr(clip, "PARALLEL_MIN_PAIRS", 1)   # the parallel loop even for a small scene
    spec = _tetrahedra(n=30, seed=4)
    with threads(2):
        off, _ = _run(monkeypatch, False, spec)
        on, c_on = _run(monkeypatch, True, spec)
    assert c_on["taken"] > 0.8 * on.summary["iterations"], c_on
    assert on.summary["converged"]
    _same_run(on, off)
    with threads(1):
        serial, c_serial = _run(monkeypatch, True, spec)
    assert c_serial["taken"] > 0.8 * serial.summary["iterations"], c_serial
    _same_run(serial, on)                                               # any thread count


def _stepper(optimizer: dict, n=24, seed=5):
    from granular import registry
    from granular.optimizers.base import Point, evaluate

    spec = RunSpec.model_validate(_tetrahedra(n=n, seed=seed))
    sim = granular.Simulation(spec)
    problem = sim.problem(sim.initial_state(), spec.stress.pressure, None, None)
    opt = registry.create("optimizers", optimizer)
    x = problem.x0.copy()
    f, g, _ = evaluate(problem, x)
    point = Point(x, f, g, 0, 1)
    st = opt.start(problem, point)
    assert isinstance(st.fused, fused.PolyhedronStep)
    return problem, opt, point, st


@pytest.mark.parametrize("c2", [0.9, 0.1])
def test_each_compiled_polyhedron_step_is_the_python_step(c2):
    problem, opt, point, st = _stepper({"kind": "lbfgs", "c2": c2})
    with threads(1):
        compared, longer = compare_compiled_steps(problem, opt, point, st, _after)
    assert compared > 200
    if c2 == 0.1:
        assert longer > 0


def test_a_handed_back_polyhedron_step_changes_nothing():
    problem, opt, point, st = _stepper({"kind": "lbfgs", "c2": 0.1, "max_linesearch": 2})
    with threads(1):
        assert count_handed_back(problem, opt, point, st) > 0


def test_compiled_polyhedron_step_applies_only_where_it_is_exact():
    from granular import registry

    def built(spec_data, optimizer=None):
        spec = RunSpec.model_validate(spec_data)
        sim = granular.Simulation(spec)
        dev = None
        if spec_data.get("stress", {}).get("deviatoric") is not None:
            dev = np.asarray(spec_data["stress"]["deviatoric"], dtype=float)
        problem = sim.problem(sim.initial_state(), spec.stress.pressure, dev, None)
        opt = registry.create("optimizers", optimizer or {"kind": "lbfgs"})
        return fused.PolyhedronStep.build(problem, opt.params) is not None

    base = _tetrahedra(n=8, seed=1)
    assert built(base)
    assert not built({**base, "cell": {"kind": "fixed-shape"}})
    assert not built(base, {"kind": "lbfgs", "precondition": "contacts"})
    assert not built(base, {"kind": "lbfgs", "precondition_every": 2})
    assert not built(base, {"kind": "lbfgs", "precondition": "none"})
    assert not built({**base, "stress": {"pressure": 1e-4, "deviatoric": [[0, 1e-6, 0], [1e-6, 0, 0], [0, 0, 0]]}})
    assert not built({**base, "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 1}]})


_FRESH_PROCESS = r"""
import sys
import granular
from granular._numba import active_threads, threads
from granular.kernels import clip
from granular.optimizers import fused
from granular.spec import RunSpec
taken = [0]
step = fused.PolyhedronStep.step
def counting(self, point, st):
    out = step(self, point, st)
    taken[0] += out is not None and active_threads() > 1
    return out
fused.PolyhedronStep.step = counting
spec = {"seed": 3, "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 16}],
        "potential": {"kind": "overlap-volume", "modulus": 1.0}, "cell": {"kind": "variable"},
        "stress": {"pressure": 1e-4}, "initial": {"kind": "random", "density": 0.001},
        "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 300}}
if sys.argv[1] == "outside":
    granular.run(RunSpec.model_validate(spec))    # the compiled step loaded outside any thread block
clip.PARALLEL_MIN_PAIRS = 1
with threads(2):
    r = granular.run(RunSpec.model_validate(spec))   # ... and then running the parallel loop
print(r.summary["iterations"], taken[0])
"""


def _fresh_process(first_run: str, env: dict) -> tuple[int, int]:
    """Run :data:`_FRESH_PROCESS` in a new interpreter (``first_run``: ``"outside"`` for a run
    outside any thread block first, else ``"no"``); ``(iterations, parallel compiled steps)``."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in {**os.environ, **env}.items() if k != "GRANULAR_THREADS"}
    out = subprocess.run([sys.executable, "-c", _FRESH_PROCESS, first_run], env=env,
                         capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, (env.get("GRANULAR_FUSED"), out.returncode, out.stderr[-2000:])
    iterations, parallel_steps = map(int, out.stdout.split()[-2:])
    return iterations, parallel_steps


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba's pool has one thread here")
def test_compiled_step_loaded_from_the_cache_runs_the_parallel_loop():
    """numba links a cached kernel against its threading layer's symbols only if the pool has
    started: the compiled step, loaded from the cache before any parallel loop ran, once
    crashed (SIGSEGV) when it reached the parallel pair loop.  Two fresh processes: the
    first may compile, the second loads everything from the cache.  The crash needs a cache
    in which the step was compiled against an already cached parallel loop, which this test
    meets only after such a history (e.g. a developer's tree);
    :func:`test_compiled_step_compiled_against_a_cached_parallel_loop` builds that state."""
    for _ in range(2):
        iterations, parallel_steps = _fresh_process("outside", {"GRANULAR_FUSED": "1"})
        assert iterations == 300
        assert parallel_steps > 200          # compiled steps that ran the parallel loop


@pytest.mark.slow
@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba's pool has one thread here")
def test_compiled_step_compiled_against_a_cached_parallel_loop(tmp_path):
    """The state that crashed, built on purpose in a private numba cache: (1) a run without the
    compiled step caches the parallel loop; (2) a second process compiles the step against
    that cached loop, which numba then caches without the hook that starts the pool on
    reload; (3) a third process loads the step outside any thread block and runs the parallel
    loop from it.  Without ``link_parallel_kernels`` step (3) dies with SIGSEGV (seen on
    numba 0.68.1); minutes of compiling, hence ``slow``."""
    cache = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    _fresh_process("no", {**cache, "GRANULAR_FUSED": "0"})
    _fresh_process("no", {**cache, "GRANULAR_FUSED": "1"})
    iterations, parallel_steps = _fresh_process("outside", {**cache, "GRANULAR_FUSED": "1"})
    assert iterations == 300
    assert parallel_steps > 200
