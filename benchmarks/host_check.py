"""How many cores the machine gives right now: a control for every two-thread figure.

A virtual machine's two vCPUs are not always two free physical cores: on the development
machine (a 2-vCPU KVM guest) the same compute-bound kernel ran 1.97× faster on two threads in
one minute and 1.17× in the next, with nothing else running in the guest (docs/performance.md,
"Two threads on a shared host").  A two-thread ratio of granular's loops means nothing without
the machine's own ratio beside it.

:func:`parallel_capacity` times a kernel that shares nothing between threads (each work item
updates its own 8 KB row in L1, vectorised multiply-adds: no memory traffic, no false sharing,
no allocation) on one and on ``threads`` threads and returns the ratio.  On free cores it is
≈ ``threads``; whatever it falls short of that, the host took.

Usage::

    python benchmarks/host_check.py --rounds 5      # one line per round: 1-thread ms, n-thread ms, ratio
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

_kernel = None


def _compiled():
    global _kernel
    if _kernel is None:
        from numba import njit, prange

        @njit(parallel=True, cache=False)
        def control(y, reps):
            for c in prange(y.shape[0]):
                row = y[c]
                for _ in range(reps):
                    for i in range(row.shape[0]):
                        row[i] = row[i] * 0.999999 + 1e-7
            return y[0, 0]

        _kernel = control
    return _kernel


def parallel_capacity(threads: int = 2, reps: int = 2000, samples: int = 3) -> tuple[float, float, float]:
    """``(one-thread ms, n-thread ms, ratio)`` of the control kernel, back to back now: the
    medians of ``samples`` timings of each, alternating 1, n, 1, n, …

    64 work items handed out one at a time; about 13 ms on one thread of the development
    machine at the default ``reps``.  Restores numba's thread count and chunk size."""
    import numba

    f = _compiled()
    y = np.ones((64, 1024))
    prev = numba.get_num_threads(), numba.get_parallel_chunksize()
    times = {1: [], threads: []}
    try:
        numba.set_parallel_chunksize(1)
        for _ in range(samples):
            for n in (1, threads):
                numba.set_num_threads(n)
                f(y, 1)
                t = time.perf_counter()
                f(y, reps)
                times[n].append((time.perf_counter() - t) * 1e3)
    finally:
        numba.set_num_threads(prev[0])
        numba.set_parallel_chunksize(prev[1])
    one, many = float(np.median(times[1])), float(np.median(times[threads]))
    return one, many, one / many


def main():
    import numba

    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=min(2, numba.config.NUMBA_NUM_THREADS))
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    print(f"| round | 1 thread ms | {args.threads} threads ms | ratio | load |")
    print("|---|---|---|---|---|")
    for r in range(args.rounds):
        one, many, ratio = parallel_capacity(args.threads)
        print(f"| {r + 1} | {one:.1f} | {many:.1f} | {ratio:.2f} | {os.getloadavg()[0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
