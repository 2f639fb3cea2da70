"""CPU per L-BFGS iteration on the soft-sphere reference problem, and what each piece costs.

Issue #13's goal is an iteration that costs the evaluation plus a few microseconds.  This
script builds the reference problem (``benchmarks/peers/problem.py``: N bidisperse harmonic
spheres, φ0 = 0.05, p = 1e-4, variable cell, one thread), jams it for ``--warm`` iterations,
then

* times ``--rounds`` blocks of ``--block`` iterations of the whole loop from that point
  (a fresh optimizer each time; the same iterations every block), median CPU and wall per
  iteration;
* times each piece of an iteration at that point, ``--calls`` calls each (CPU µs per call):
  the evaluation, the pair kernel alone, the preconditioner, the step cap, the convergence
  check, the rebase test and the two-loop recursion.

Run it once per tree to compare trees (``PYTHONPATH=<tree>``), back to back::

    python benchmarks/bench_iteration.py --n 1600 --warm 20000 --block 2000
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "GRANULAR_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))


def build(n: int, seed: int):
    import problem as ref
    from granular import registry
    from granular.enthalpy import EnthalpyProblem, Tolerances
    from granular.shapes.sphere import Sphere
    from granular.state import State

    positions, diam, cell_rows = ref.initial_config(n, seed)
    side = cell_rows[0, 0]
    state = State(side * np.eye(3), positions / side, None, (diam == ref.D_LARGE).astype(int),
                  [Sphere(diameter=ref.D_SMALL), Sphere(diameter=ref.D_LARGE)])
    return EnthalpyProblem(state, registry.create("potentials", {"kind": "harmonic", "epsilon": ref.EPSILON}),
                           registry.create("broadphases", {"kind": "cell-list"}),
                           registry.create("cells", {"kind": "variable"}), ref.PRESSURE,
                           tolerances=Tolerances(1e-13, 1e-13))


def per_call(fn, calls: int) -> float:
    fn()
    c = time.process_time()
    for _ in range(calls):
        fn()
    return 1e6 * (time.process_time() - c) / calls


def main():
    import granular
    from granular import registry
    from granular.kernels.spheres import harmonic_pairs
    from granular.optimizers.lbfgs import _Memory

    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--warm", type=int, default=20000)
    ap.add_argument("--block", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    prob = build(args.n, args.seed)
    r = registry.create("optimizers", {"kind": "lbfgs"}).minimize(prob, prob.x0, max_iterations=args.warm)
    x = r.x
    blocks = []
    for _ in range(args.rounds):
        ev0 = prob.evaluations
        c, w = time.process_time(), time.perf_counter()
        rb = registry.create("optimizers", {"kind": "lbfgs"}).minimize(prob, x, max_iterations=args.block)
        blocks.append((time.process_time() - c, time.perf_counter() - w, rb.iterations, prob.evaluations - ev0))
    its, evs = blocks[0][2], blocks[0][3]
    out = {"tree": str(Path(granular.__file__).resolve().parents[1]), "n": args.n, "warm": args.warm,
           "iterations": its, "evaluations": evs,
           "loop_cpu_us_per_iteration": round(1e6 * statistics.median(b[0] for b in blocks) / its, 1),
           "loop_wall_us_per_iteration": round(1e6 * statistics.median(b[1] for b in blocks) / its, 1),
           "state_hash": hashlib.sha256(rb.x.tobytes()).hexdigest()[:12]}
    # the pieces, at the warm point (fresh points for the evaluation: tiny offsets, same pair list)
    f, g = prob.value_and_gradient(x)
    d = -1e-3 * g
    xs = iter([x + 1e-15 * k * x for k in range(args.calls + 2)])
    pieces = {"evaluation (value_and_gradient)": lambda: prob.value_and_gradient(next(xs))}
    prob.value_and_gradient(x)
    s, _, _, h = prob.unpack(x)
    s = np.ascontiguousarray(s)
    pl = prob.verlet.pairs
    r_cart = s @ h.T
    n = args.n

    def kernel():
        F, W, k = np.zeros((n, 3)), np.zeros((3, 3)), np.zeros(n)
        harmonic_pairs(r_cart, prob.potential.diameters, h, pl.i, pl.j, pl.shift, 1.0, F, W, k)

    mem = _Memory(10, x.size)
    rng = np.random.default_rng(0)
    for _ in range(10):
        mem.push(rng.random(x.size), rng.random(x.size), 1.0)
    D = prob.preconditioner(x)
    pieces.update({"pair kernel alone (harmonic_pairs)": kernel,
                   "preconditioner": lambda: prob.preconditioner(x),
                   "max_step": lambda: prob.max_step(x, d),
                   "check": lambda: prob.check(x),
                   "rebase": lambda: prob.rebase(x),
                   "two-loop (memory 10)": lambda: mem.direction(g, D)})
    out["pieces_cpu_us"] = {name: round(per_call(fn, args.calls), 2) for name, fn in pieces.items()}
    out["pairs"], out["contacts"] = len(pl), int(prob._evaluate(x)["ev"].n_contacts)
    out["load"] = [load0, os.getloadavg()[0]]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
