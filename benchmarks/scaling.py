"""Cost of one enthalpy evaluation and of one pair-list rebuild against N (O(N) check).

Random configurations at a fixed packing fraction (overlapping grains, random
orientations): the per-grain work matches a dense packing, so the time per grain
must stay flat as N grows.  One core, medians.

Usage::

    python benchmarks/scaling.py [--shapes sphere tetrahedron cube] [--sizes 100 400 1600 6400 12800]
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def make_problem(kind: str, n: int, phi: float, seed: int = 0):
    from granular.kernels.rotation import random_quaternions
    from granular.simulation import Simulation
    from granular.state import State

    if kind == "sphere":
        grains = [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": n // 2},
                  {"shape": {"kind": "sphere", "diameter": 1.4}, "count": n - n // 2}]
    else:
        grains = [{"shape": {"kind": kind}, "count": n}]
    sim = Simulation({"seed": seed, "grains": grains, "stress": {"pressure": 1e-4}})
    rng = np.random.default_rng(seed)
    vol = sum(sim.shapes[k].volume for k in sim.species)
    L = (vol / phi) ** (1 / 3)
    q = random_quaternions(rng, n) if sim.shapes[0].has_orientation else None
    st = State(np.eye(3) * L, rng.random((n, 3)), q, sim.species.copy(), list(sim.shapes))
    return sim.problem(st, 1e-4, np.zeros((3, 3)))


def median_time(fn, budget_s=2.0, min_reps=5):
    fn()
    ts = []
    t_end = time.perf_counter() + budget_s
    while len(ts) < min_reps or time.perf_counter() < t_end:
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        if len(ts) > 200:
            break
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shapes", nargs="+", default=["sphere", "tetrahedron", "cube"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[100, 400, 1600, 6400, 12800])
    ap.add_argument("--phi", type=float, default=0.62)
    args = ap.parse_args()
    print("| shape | N | contacts/grain | evaluation ms | µs per grain | rebuild ms | µs per grain |")
    print("|---|---|---|---|---|---|---|")
    for kind in args.shapes:
        for n in args.sizes:
            pb = make_problem(kind, n, args.phi)
            x = pb.x0.copy()
            pb.value_and_gradient(x)
            nc = pb._last["ev"].n_contacts

            def ev():
                pb._last = None
                pb.value_and_gradient(x)

            t_ev = median_time(ev)
            s, _, _, h = pb.unpack(x)
            bp = pb.verlet.broad_phase
            t_rb = median_time(lambda: bp.pairs(s, h, pb.radii, pb.verlet.margin))
            print(f"| {kind} | {n} | {2 * nc / n:.1f} | {1e3 * t_ev:.2f} | {1e6 * t_ev / n:.2f} | "
                  f"{1e3 * t_rb:.2f} | {1e6 * t_rb / n:.2f} |", flush=True)


if __name__ == "__main__":
    main()
