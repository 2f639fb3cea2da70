"""One enthalpy evaluation on 1 and on 2 (or more) threads, side by side, wall and CPU time.

Goal 3 of issue #13: the pair loop ≥ 1.7× faster on 2 threads than on 1 at N ≥ 1600,
and a cost per grain within 1.25× from 1600 to 12 800 grains.  The thread counts are
measured alternately in one process (rounds of ``--rounds``, each a median over
``--repeats`` blocks of ``--inner`` evaluations at the same point, pair list fixed);
the table gives the median over rounds and the 1-minute load before and after.
Results do not depend on the thread count (the script checks the bytes of the gradient).

Usage::

    python benchmarks/bench_threads.py --states jammed:tetrahedron:1600 random:cube:1600 \\
        random:cube:12800 --threads 1 2

``jammed:SHAPE:N`` is the loosely jammed state of ``bench_evaluation.py`` (cached in ``runs/bench_states/``);
``random:SHAPE:N`` a random overlapping configuration at φ = 0.62 (``scaling.py``; ``sphere``:
the bidisperse spheres, whose pair loop is parallel from ``--parallel-spheres-from`` pairs).
Idle OpenMP threads are made passive (``OMP_WAIT_POLICY=PASSIVE``, as ``granular run`` does).

Each round ends with the host's own ratio, a compute-bound control kernel on 1 and on the
largest thread count (``host_check.py``): on a virtual machine two vCPUs are not always two
free cores, and the per-round lines (``# round``) show how the loop's speed-up follows it.
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402


def problem(token: str):
    kind, shape, n = token.split(":")
    n = int(n)
    if kind == "jammed":
        from bench_evaluation import near_jammed

        sim, state = near_jammed(shape, n)
        return sim.problem(state, 1e-4, np.zeros((3, 3)))
    from scaling import make_problem

    return make_problem(shape, n, 0.62)


def load() -> float:
    return os.getloadavg()[0]


def main():
    from granular._numba import threads
    from host_check import parallel_capacity

    ap = argparse.ArgumentParser()
    ap.add_argument("--states", nargs="+", default=["jammed:tetrahedron:1600", "random:cube:1600"])
    ap.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--inner", type=int, default=5)
    ap.add_argument("--parallel-spheres-from", type=int, default=None,
                    help="pair count from which the sphere pair loop goes parallel "
                         "(default: granular.kernels.pairs.PARALLEL_MIN_PAIRS, None = never; 0: always)")
    args = ap.parse_args()
    if args.parallel_spheres_from is not None:
        from granular.kernels import pairs
        pairs.PARALLEL_MIN_PAIRS = args.parallel_spheres_from
    rows = []
    print("| state | N | threads | wall ms | CPU ms | wall µs/grain | speed-up (wall) | host control | load before→after |")
    print("|---|---|---|---|---|---|---|---|---|")
    for token in args.states:
        pb = problem(token)
        x = pb.x0.copy()
        grads = {}
        times = {t: [] for t in args.threads}
        host = []
        l0 = load()
        for r in range(args.rounds):
            for t in args.threads:
                with threads(t):
                    pb._last = None
                    grads[t] = pb.value_and_gradient(x)[1].tobytes()
                    ws, cs = [], []
                    for _ in range(args.repeats):
                        w, c = time.perf_counter(), time.process_time()
                        for _ in range(args.inner):
                            pb._last = None
                            pb.value_and_gradient(x)
                        ws.append((time.perf_counter() - w) / args.inner)
                        cs.append((time.process_time() - c) / args.inner)
                    times[t].append((float(np.median(ws)), float(np.median(cs))))
            host.append(parallel_capacity(max(args.threads))[2])
            lo, hi = args.threads[0], max(args.threads)     # the table's base, the largest count
            print(f"# round {r + 1} {token}: speed-up {hi} vs {lo} threads "
                  f"{times[lo][-1][0] / times[hi][-1][0]:.2f}, host control {host[-1]:.2f}", flush=True)
        l1 = load()
        same = len(set(grads.values())) == 1
        base = np.median([w for w, _ in times[args.threads[0]]])
        for t in args.threads:
            w = float(np.median([a for a, _ in times[t]]))
            c = float(np.median([b for _, b in times[t]]))
            row = dict(state=token, n=pb.n, threads=t, wall_ms=1e3 * w, cpu_ms=1e3 * c,
                       wall_us_per_grain=1e6 * w / pb.n, speedup=base / w, load=[l0, l1],
                       identical=same, host_control=float(np.median(host)))
            rows.append(row)
            print(f"| {token} | {pb.n} | {t} | {1e3 * w:.2f} | {1e3 * c:.2f} | {1e6 * w / pb.n:.2f} | "
                  f"{base / w:.2f} | {np.median(host):.2f} | {l0:.1f}→{l1:.1f} |", flush=True)
        if not same:
            raise SystemExit(f"{token}: the gradient differs between thread counts")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
