"""Cost of a run block by block: wall ms per iteration, evaluations, compiled steps handed back
to Python, Verlet rebuilds and their time, pair count (issue #13, goal 1).

One JSON line per block of ``--block`` iterations, from an observer on
:meth:`granular.loop.Run.irun`; the compiled polyhedron step
(:class:`granular.optimizers.fused.PolyhedronStep`) and :meth:`VerletList.update
<granular.broadphase.base.VerletList.update>` are wrapped to count hand-backs and rebuilds.
Use it to compare two seeds' per-iteration cost in one sitting (the wrappers add about a
microsecond per iteration).

Usage::

    python benchmarks/iteration_blocks.py examples/tetrahedra_1600.json --seed 2 --threads 2 --iterations 33000
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=None, help="iteration limit (default: the spec's)")
    ap.add_argument("--block", type=int, default=1000)
    args = ap.parse_args(argv)

    import granular.optimizers.fused as fused
    from granular._numba import threads
    from granular.broadphase.base import VerletList
    from granular.loop import Run
    from granular.simulation import Simulation

    stats = {"handed_back": 0, "step_s": 0.0, "build_s": 0.0, "builds": 0, "pairs": 0}
    step, update = fused.PolyhedronStep.step, VerletList.update

    def timed_step(self, point, st):
        t = time.perf_counter()
        out = step(self, point, st)
        stats["step_s"] += time.perf_counter() - t
        stats["handed_back"] += out is None
        return out

    def counted_update(self, fractional, cell):
        b, t = self.builds, time.perf_counter()
        out = update(self, fractional, cell)
        if self.builds != b:
            stats["build_s"] += time.perf_counter() - t
            stats["builds"] += 1
        stats["pairs"] = 0 if out is None else len(out.i)
        return out

    fused.PolyhedronStep.step, VerletList.update = timed_step, counted_update
    try:
        spec = json.loads(open(args.spec).read())
        if args.seed is not None:
            spec["seed"] = args.seed
        if args.iterations is not None:
            spec["convergence"]["max_iterations"] = args.iterations
        sim = Simulation(spec)
        prev = dict(stats, t=time.perf_counter(), evaluations=0)
        with threads(args.threads):
            for it in Run(sim).irun():
                if it.iteration % args.block:
                    continue
                t = time.perf_counter()
                print(json.dumps({
                    "iteration": it.iteration,
                    "ms_per_iteration": round(1e3 * (t - prev["t"]) / args.block, 3),
                    "evaluations_per_iteration": round((it.evaluations - prev["evaluations"]) / args.block, 3),
                    "handed_back": stats["handed_back"] - prev["handed_back"],
                    "compiled_ms_per_iteration": round(1e3 * (stats["step_s"] - prev["step_s"]) / args.block, 3),
                    "rebuilds": stats["builds"] - prev["builds"],
                    "rebuild_ms_per_iteration": round(1e3 * (stats["build_s"] - prev["build_s"]) / args.block, 3),
                    "pairs": stats["pairs"], "load": round(os.getloadavg()[0], 2)}), flush=True)
                prev = dict(stats, t=t, evaluations=it.evaluations)
    finally:
        fused.PolyhedronStep.step, VerletList.update = step, update


if __name__ == "__main__":
    main()
