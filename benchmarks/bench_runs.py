"""Wall and CPU time of whole runs (goal 1 of issue #13): a spec, seeds, thread counts.

Runs ``granular.run`` on the spec for each seed (the seed replaced), optionally capped at
``--iterations`` optimizer iterations, under each thread count, and prints one JSON line
per run: seed, threads, iterations, evaluations, wall and CPU seconds (CPU of the whole
process, every thread), the 1-minute load before and after, and a hash of the final state
(fractional coordinates, cell, orientations) so that runs of different trees or thread
counts can be checked to be the same computation.

To compare two trees back to back, run the script alternately with each tree first on
``PYTHONPATH`` (the script itself only uses the API every tree has)::

    for s in 1 2 3; do
      PYTHONPATH=/path/to/old/tree python benchmarks/bench_runs.py examples/tetrahedra_400.json --seeds $s --threads 1
      python benchmarks/bench_runs.py examples/tetrahedra_400.json --seeds $s --threads 1 2
    done

A capped run measures the cost per iteration on the path of the full run; where the
trees give bit-identical states (same hash), the iteration counts of the full runs are
equal too and the capped ratio is the ratio of the full runs' times.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402


def state_hash(state) -> str:
    h = hashlib.sha256(np.ascontiguousarray(state.fractional).tobytes()
                       + np.ascontiguousarray(state.cell).tobytes()
                       + (b"" if state.orientations is None
                          else np.ascontiguousarray(state.orientations).tobytes()))
    return h.hexdigest()[:16]


def main():
    import granular
    from granular.spec import RunSpec

    try:
        from granular._numba import threads
    except ImportError:
        threads = None

    ap = argparse.ArgumentParser()
    ap.add_argument("spec")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--threads", nargs="+", type=int, default=[1])
    ap.add_argument("--iterations", type=int, default=None, help="cap on optimizer iterations")
    ap.add_argument("--loop-time", action="store_true",
                    help="also time the polyhedron pair loop's calls from Python (loop_s: their wall "
                         "seconds; loop_calls; rest_ms_per_iteration: the rest of the run per iteration, "
                         "setting up the run included)")
    args = ap.parse_args()
    loop = [0.0, 0]
    if args.loop_time:
        from granular.kernels import clip

        def timed(f):
            def call(*a, **k):
                t0 = time.perf_counter()
                try:
                    return f(*a, **k)
                finally:
                    loop[0] += time.perf_counter() - t0
                    loop[1] += 1
            return call

        # the potential imports these names from the module at each call
        clip.overlap_pair_loop = timed(clip.overlap_pair_loop)
        if hasattr(clip, "overlap_pair_loop_parallel"):
            clip.overlap_pair_loop_parallel = timed(clip.overlap_pair_loop_parallel)
    with open(args.spec) as fh:
        data = json.load(fh)
    for seed in args.seeds:
        d = json.loads(json.dumps(data))
        d["seed"] = seed
        if args.iterations:
            d.setdefault("convergence", {})["max_iterations"] = args.iterations
        # warm the JIT on a small copy (compile time is not the run's)
        w = json.loads(json.dumps(d))
        for g in w["grains"]:
            g["count"] = min(g["count"], 8)
        w.setdefault("convergence", {})["max_iterations"] = 20
        granular.run(RunSpec.from_data(w) if hasattr(RunSpec, "from_data") else w)
        for t in args.threads:
            if threads is None and t != 1:
                continue  # a tree without the thread setting runs on one thread only
            spec = RunSpec.from_data(d) if hasattr(RunSpec, "from_data") else d
            l0 = os.getloadavg()[0]
            with (threads(t) if threads is not None else contextlib.nullcontext()):
                loop[:] = [0.0, 0]
                w0, c0 = time.perf_counter(), time.process_time()
                r = granular.run(spec)
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            extra = {}
            if args.loop_time:
                # no calls: this tree's potential does not call the loop through the module
                its = r.summary["iterations"]
                extra = dict(loop_s=round(loop[0], 3) if loop[1] else None, loop_calls=loop[1],
                             rest_ms_per_iteration=(round((wall - loop[0]) / its * 1e3, 4)
                                                    if loop[1] and its else None))
            print(json.dumps(dict(tree=os.path.dirname(os.path.dirname(granular.__file__)), spec=args.spec,
                                  seed=seed, threads=t, iterations=r.summary["iterations"],
                                  evaluations=r.summary["evaluations"], converged=r.summary["converged"],
                                  wall_s=round(wall, 3), cpu_s=round(cpu, 3),
                                  load=[l0, os.getloadavg()[0]], hash=state_hash(r.state), **extra)),
                  flush=True)


if __name__ == "__main__":
    main()
