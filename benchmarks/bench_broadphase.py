"""Time every broad-phase backend on 1600 grains at packing fraction ≈ 0.6.

Systems: monodisperse spheres of diameter 1, a bidisperse 50:50 mix of diameters
1 and 1.4, and cube-like grains (bounding radius 0.866 = circumradius of a unit
cube, packed at φ ≈ 0.6 of the cube volume).  Random positions in a cubic and in
a sheared cell; skin 0.3 of the largest diameter.  Prints a markdown table of the
median time per full search (after one warm-up call that also compiles numba;
the brute-force oracle is timed once).

Usage: ``python benchmarks/bench_broadphase.py [--repeats 9] [--n 1600] [--skip brute-force]``
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from granular import registry


def make_system(kind: str, n: int, rng, shear: float):
    if kind == "spheres d=1":
        radii = np.full(n, 0.5)
        vol = n * np.pi / 6
    elif kind == "spheres d=1/1.4":
        d = np.where(np.arange(n) % 2 == 0, 1.0, 1.4)
        radii = d / 2
        vol = np.sum(np.pi / 6 * d ** 3)
    elif kind == "cubes (r=0.866)":
        radii = np.full(n, np.sqrt(3) / 2)
        vol = float(n)                      # unit cubes
    else:
        raise ValueError(kind)
    length = (vol / 0.6) ** (1 / 3)
    cell = length * np.array([[1.0, shear, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    s = rng.uniform(0.0, 1.0, (n, 3))
    return s, cell, radii


def timeit(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--skin", type=float, default=0.3)
    ap.add_argument("--skip", nargs="*", default=[])
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    names = [b for b in registry.available("broadphases") if b not in args.skip]
    print(f"N = {args.n}, φ ≈ 0.6, skin = {args.skin} × largest diameter, "
          f"median of {args.repeats} (brute force: one call)\n")
    print("| system | cell | backend | ms per full search | pairs |")
    print("|---|---|---|---|---|")
    for system in ["spheres d=1", "spheres d=1/1.4", "cubes (r=0.866)"]:
        for shear, label in [(0.0, "cubic"), (1.5, "sheared xy=1.5")]:
            s, cell, radii = make_system(system, args.n, rng, shear)
            margin = args.skin * 2 * radii.max()
            ref = None
            for name in names:
                bp = registry.create("broadphases", {"kind": name})
                if name == "brute-force":                     # seconds: time one call
                    t0 = time.perf_counter()
                    pl = bp.pairs(s, cell, radii, margin)
                    t = time.perf_counter() - t0
                else:
                    pl = bp.pairs(s, cell, radii, margin)    # warm-up / numba compile
                    t = timeit(lambda: bp.pairs(s, cell, radii, margin), args.repeats)
                same = ""
                if ref is None:
                    ref = pl.canonical()
                elif pl.canonical() != ref:
                    same = " (MISMATCH)"
                print(f"| {system} | {label} | {name} | {1e3 * t:.2f} | {len(pl)}{same} |",
                      flush=True)


if __name__ == "__main__":
    main()
