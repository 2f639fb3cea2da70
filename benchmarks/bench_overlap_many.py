"""The batched overlap against the single call: µs per pair, side by side in one run.

Run ``python benchmarks/bench_overlap_many.py [--pairs 2000] [--repeats 7]
[--shapes tetrahedron,cube,snub-cube] [--targets 1e-2,0]``.

For each shape and target overlap ``V/V_p`` the script builds ``--pairs`` random poses
(random orientations and direction, distance bisected to the target volume, as
``bench_clip.py`` does; target ``0``: separated pairs whose bounding spheres overlap),
then times, alternating, in the same process:

* ``single`` — ``granular.overlap(a, r_a, q_a, b, r_b, q_b)`` called once per pair from
  Python (what a user without a batched call writes);
* ``many`` — one ``granular.overlap_many(a, R_a, Q_a, b, R_b, Q_b)`` call on all pairs.

Both are reported per pair, median (and minimum) over repeats, with their ratio; the
two give bit-identical numbers (checked here on every pair before timing).  The
``snub-cube`` row needs coxeter (``pip install 'granular[coxeter]'``).  On a shared
machine compare the ``min`` columns.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import granular
from granular import shapes

from bench_clip import make_pairs

SHAPES = {"tetrahedron": ("tetrahedron", {}), "cube": ("cube", {}),
          "snub-cube": ("coxeter", {"family": "archimedean", "name": "Snub Cuboctahedron"})}


def poses(shape, target, m, rng):
    pairs = make_pairs(shape, target, m, rng)
    qa = np.array([p[0] for p in pairs])
    qb = np.array([p[1] for p in pairs])
    rb = np.array([p[2] for p in pairs])
    return np.zeros((m, 3)), qa, rb, qb


def time_single(shape, ra, qa, rb, qb):
    t = time.perf_counter()
    for k in range(len(ra)):
        granular.overlap(shape, ra[k], qa[k], shape, rb[k], qb[k])
    return (time.perf_counter() - t) / len(ra)


def time_many(shape, ra, qa, rb, qb):
    t = time.perf_counter()
    granular.overlap_many(shape, ra, qa, shape, rb, qb)
    return (time.perf_counter() - t) / len(ra)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--shapes", default="tetrahedron,cube,snub-cube")
    ap.add_argument("--targets", default="1e-2,0")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    print(f"{'shape':<12} {'V/V_p':>7} {'single µs/pair':>22} {'many µs/pair':>20} {'ratio':>7}")
    print(f"{'':<12} {'':>7} {'median':>11}{'min':>11} {'median':>10}{'min':>10} {'(median)':>8}")
    for name in a.shapes.split(","):
        kind, kw = SHAPES[name]
        try:
            shape = shapes.create(kind, **kw)
        except Exception as exc:   # coxeter not installed
            print(f"{name:<12} skipped ({exc})")
            continue
        for target in (float(t) for t in a.targets.split(",")):
            ra, qa, rb, qb = poses(shape, target, a.pairs, rng)
            many = granular.overlap_many(shape, ra, qa, shape, rb, qb)      # compiles; checked:
            for k in range(len(ra)):
                one = granular.overlap(shape, ra[k], qa[k], shape, rb[k], qb[k])
                assert one.volume == many.volume[k]
                assert np.array_equal(one.gradient_rotation_b, many.gradient_rotation_b[k])
            ts, tm = [], []
            for _ in range(a.repeats):                                       # alternating
                ts.append(time_single(shape, ra, qa, rb, qb))
                tm.append(time_many(shape, ra, qa, rb, qb))
            s, m = np.median(ts) * 1e6, np.median(tm) * 1e6
            label = "separated" if target == 0 else f"{target:g}"
            print(f"{name:<12} {label:>7} {s:>11.2f}{min(ts) * 1e6:>11.2f} {m:>10.3f}{min(tm) * 1e6:>10.3f} "
                  f"{s / m:>8.0f}", flush=True)


if __name__ == "__main__":
    main()
