"""Cost of one enthalpy evaluation near jamming, and of the Verlet-list rebuild.

For each shape, jams N grains loosely (residuals 1e-3, from φ0 = 0.001 at
p = 1e-4 Y; the state is cached in ``runs/bench_states/`` of the repository, which git
ignores) and then times, one core, medians of
repeats:

* one full evaluation of H and its gradient (rotations, pair loop with
  bounding-sphere check, separating-axis pre-test and clip, forces, torques,
  virial, metric gradient) with the pair list fixed;
* one rebuild of the pair list (cell list, and FCL for comparison).

Usage::

    python benchmarks/bench_evaluation.py --n 1600 --shapes cube tetrahedron octahedral:0.75 sphere
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

#: Where the loosely jammed states are kept between runs (inside the repository, ignored by git).
CACHE = Path(__file__).resolve().parents[1] / "runs" / "bench_states"


def shape_entry(token: str) -> dict:
    if token.startswith("octahedral:"):
        return {"kind": "octahedral", "s": float(token.split(":")[1])}
    if token == "sphere":
        return {"kind": "sphere", "diameter": 1.0}
    return {"kind": token}


def near_jammed(token: str, n: int, seed: int = 1):
    from granular.io.hdf5 import read_state
    from granular.simulation import Simulation

    path = CACHE / f"{token.replace(':', '_')}_{n}_{seed}.h5"
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = {"seed": seed, "grains": [{"shape": shape_entry(token), "count": n}],
            "stress": {"pressure": 1e-4}, "convergence": {"force": 1e-3, "stress": 1e-3}}
    if token == "sphere":
        spec["grains"] = [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": n // 2},
                          {"shape": {"kind": "sphere", "diameter": 1.4}, "count": n - n // 2}]
    sim = Simulation(spec)
    if not path.exists():
        t = time.perf_counter()
        sim.run(out=path)
        print(f"# loose jam of {n} {token}: {time.perf_counter() - t:.1f} s")
    return sim, read_state(path, shapes=sim.shapes)


def median_time(fn, repeats=15, inner=5):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t) / inner)
    return float(np.median(ts))


def bench(token: str, n: int) -> dict:
    from granular import registry

    sim, state = near_jammed(token, n)
    prob = sim.problem(state, 1e-4, np.zeros((3, 3)))
    x = prob.x0.copy()
    prob.value_and_gradient(x)
    res = prob.residuals(x)
    pairs = prob.verlet.pairs

    def evaluate():
        prob._last = None  # force a full evaluation at the same point (list reused)
        prob.value_and_gradient(x)

    t_eval = median_time(evaluate)
    s, _, _, h = prob.unpack(x)
    cl = registry.create("broadphases", {"kind": "cell-list"})
    t_cl = median_time(lambda: cl.pairs(s, h, prob.radii, prob.verlet.margin))
    out = {"shape": token, "n": n, "density": res["density"], "contacts_per_grain": 2 * res["n_contacts"] / n,
           "candidates_per_grain": 2 * len(pairs) / n, "evaluation_ms": 1e3 * t_eval,
           "cell_list_rebuild_ms": 1e3 * t_cl}
    if os.environ.get("BENCH_FCL", "1") == "1":
        fc = registry.create("broadphases", {"kind": "fcl"})
        out["fcl_rebuild_ms"] = 1e3 * median_time(lambda: fc.pairs(s, h, prob.radii, prob.verlet.margin),
                                                  repeats=3, inner=1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--shapes", nargs="+", default=["cube", "tetrahedron", "octahedral:0.75", "sphere"])
    args = ap.parse_args()
    rows = [bench(t, args.n) for t in args.shapes]
    print("| shape | N | φ | contacts/grain | candidates/grain | evaluation ms | cell-list rebuild ms | fcl rebuild ms |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['shape']} | {r['n']} | {r['density']:.3f} | {r['contacts_per_grain']:.1f} | "
              f"{r['candidates_per_grain']:.1f} | {r['evaluation_ms']:.2f} | {r['cell_list_rebuild_ms']:.2f} | "
              f"{r.get('fcl_rebuild_ms', float('nan')):.1f} |")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
