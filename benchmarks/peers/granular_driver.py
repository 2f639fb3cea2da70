"""granular on the reference problem, through its Python API.

The problem is built directly (``EnthalpyProblem`` over a ``State`` made from
:func:`problem.initial_config`), minimised by the registered optimizer (L-BFGS by default)
on one thread, and watched after every iteration: the wall and CPU time, evaluations and
iterations at which granular's own worst residual first falls to each target are recorded,
and the state there is handed to :func:`problem.judge`.
"""
from __future__ import annotations

import time

import numpy as np

import problem as ref


def run(n: int, seed: int, variable: bool, targets=(1e-8, 1e-10), time_limit: float = 300.0,
        optimizer: dict | None = None, pressure: float = ref.PRESSURE) -> dict:
    """Jam the reference problem with granular on one thread.

    Parameters
    ----------
    n, seed : int
        Size and seed of the reference problem.
    variable : bool
        6-dof cell (``variable``) or a cubic one (``fixed-shape``: volume only).
    targets : sequence of float
        Residual levels to time.  Whenever granular's own worst residual is at or below the
        next level, the state is judged (:func:`problem.judge`, its time left out of the
        clocks); the level is marked when the judge passes it too.  The run stops when the
        judge has passed the smallest level, at ``time_limit`` seconds of wall time, or when
        granular's own test passes a tenth of the smallest level.
    optimizer : dict, optional
        Optimizer spec, default ``{"kind": "lbfgs"}``.

    Returns
    -------
    dict
        ``tool``, ``wall_s``/``cpu_s``/``evaluations``/``iterations`` of the whole run,
        ``marks`` (per target: the same counters at the first crossing and the judge's
        figures of that state) and ``judge`` (of the final state).  Compilation is done
        before the clock starts.
    """
    from granular import registry
    from granular._numba import threads
    from granular.enthalpy import EnthalpyProblem, StepLimits, Tolerances
    from granular.shapes.sphere import Sphere
    from granular.state import State

    positions, diam, cell_rows = ref.initial_config(n, seed)
    side = cell_rows[0, 0]
    shapes = [Sphere(diameter=ref.D_SMALL), Sphere(diameter=ref.D_LARGE)]
    species = (diam == ref.D_LARGE).astype(int)
    state = State(side * np.eye(3), positions / side, None, species, shapes)
    tol = 0.1 * min(targets)   # granular's own test must not stop it before the judge agrees
    prob = EnthalpyProblem(state,
                           registry.create("potentials", {"kind": "harmonic", "epsilon": ref.EPSILON}),
                           registry.create("broadphases", {"kind": "cell-list"}),
                           registry.create("cells", {"kind": "variable" if variable else "fixed-shape"}),
                           pressure, limits=StepLimits(), tolerances=Tolerances(tol, tol))
    opt = registry.create("optimizers", optimizer or {"kind": "lbfgs"})
    pending = sorted(targets, reverse=True)
    marks: dict[str, dict] = {}

    def judge_x(x):
        st = prob.state(x)
        return ref.judge(st.positions, st.cell.T, diam, pressure, variable)

    with threads(1):
        # compile everything the optimizer touches before the clock starts
        x0 = prob.x0
        _, g0 = prob.value_and_gradient(x0)
        prob.preconditioner(x0)
        prob.max_step(x0, -g0)
        prob.check(x0)
        prob.evaluations = 0

        judged = {"wall_s": 0.0, "cpu_s": 0.0}

        def watch(info):
            wall = time.perf_counter() - t0 - judged["wall_s"]
            cpu = time.process_time() - c0 - judged["cpu_s"]
            res = info.check.residuals
            own = max(res["force"], res["stress"])
            while pending and own <= pending[0]:
                # granular's residual says yes; the judge decides (its time is not counted)
                w0, j0 = time.perf_counter(), time.process_time()
                figures = judge_x(info.x)
                judged["wall_s"] += time.perf_counter() - w0
                judged["cpu_s"] += time.process_time() - j0
                if figures["worst"] > pending[0]:
                    break
                marks[f"{pending.pop(0):.0e}"] = {"wall_s": wall, "cpu_s": cpu, "evaluations": prob.evaluations,
                                                  "iterations": info.iteration, "own_residual": own,
                                                  "judge": figures}
            return not pending or wall > time_limit

        c0 = time.process_time()
        t0 = time.perf_counter()
        result = opt.minimize(prob, x0, callback=watch, max_iterations=100_000_000)
        wall = time.perf_counter() - t0 - judged["wall_s"]
        cpu = time.process_time() - c0 - judged["cpu_s"]
    return {"tool": "granular", "n": n, "seed": seed, "cell": "variable" if variable else "fixed",
            "optimizer": optimizer or {"kind": "lbfgs"}, "wall_s": wall, "cpu_s": cpu,
            "evaluations": prob.evaluations, "iterations": result.iterations,
            "message": result.message, "judge_s": judged["wall_s"], "marks": marks, "judge": judge_x(result.x)}
