"""Iterations to jam against N (issue #13, goal 4): bidisperse spheres, one line per run.

Each run is ``examples/spheres_1600.json`` (harmonic bidisperse spheres, 1:1.4, half and half,
variable cell, φ0 = 0.001, p = 1e-4, residuals 1e-8) with the counts set to N/2 and N/2 and
the seed replaced, on one thread, under the spec's own iteration limit (``"auto"``) unless
``--max-iterations`` is given.  ``--optimizer`` and ``--cell`` replace those entries,
``--density`` the initial packing fraction (with a fixed cell, that of the whole run) and
``--pressure`` the imposed pressure: the same quench nearer to or farther from jamming
(docs/performance.md, "Where the growth comes from").  Every run prints one JSON line (N, seed, iterations,
evaluations, converged, CPU and wall seconds, φ, load); ``--fit`` reads such lines (files or
standard input) and fits ``iterations ∝ N^a`` by least squares on ``log`` of the per-N mean
over seeds, with the standard error of ``a`` from the residuals and, beside it, the range of
``a`` over the fits that leave one N out (a systematic: how much one size moves it).  Runs
that stopped unconverged (at the iteration limit) are left out and counted
(``unconverged_left_out``): a count above zero means the exponent is biased low.

Usage::

    python benchmarks/iterations_vs_n.py --sizes 400 800 1600 3200 6400 --seeds 1 2 > runs/iter_n.jsonl
    python benchmarks/iterations_vs_n.py --fit runs/iter_n.jsonl --from 400 --to 6400

The iteration counts do not depend on the machine or its load (the same spec, seed and thread
count give the same bits); the times do.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def spec_for(n: int, seed: int, max_iterations, optimizer: dict | None = None,
             cell: dict | None = None, density: float | None = None,
             pressure: float | None = None, protocol: dict | None = None) -> dict:
    spec = json.loads((ROOT / "examples" / "spheres_1600.json").read_text())
    if protocol is not None:
        spec["protocol"] = protocol
    if pressure is not None:
        spec["stress"]["pressure"] = pressure
    if density is not None:
        spec["initial"]["density"] = density
    if optimizer is not None:
        spec["optimizer"] = optimizer
    if cell is not None:
        spec["cell"] = cell
    spec["seed"] = seed
    spec["grains"][0]["count"] = n // 2
    spec["grains"][1]["count"] = n - n // 2
    if max_iterations is not None:
        spec["convergence"]["max_iterations"] = max_iterations
    return spec


def run_one(n: int, seed: int, max_iterations=None, optimizer: dict | None = None,
            cell: dict | None = None, density: float | None = None,
            pressure: float | None = None, protocol: dict | None = None) -> dict:
    from granular._numba import threads
    from granular.simulation import Simulation

    sim = Simulation(spec_for(n, seed, max_iterations, optimizer, cell, density, pressure, protocol))
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    with threads(1):
        result = sim.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = result.summary
    fixed = sim.spec.cell["kind"] == "fixed"
    return {"n": n, "seed": seed, "optimizer": sim.spec.optimizer["kind"], "cell": sim.spec.cell["kind"],
            "iterations": s["iterations"], "evaluations": s["evaluations"],
            "converged": bool(s["converged"]), "limit": sim.spec.convergence.iteration_limit(n),
            "density0": sim.spec.initial.density,
            # a fixed cell ignores the imposed pressure: its end pressure p_int says how far
            # above jamming the packing is
            "pressure": None if fixed else sim.spec.stress.pressure,
            "p_int": s["pressure_ratio"] * s["pressure_ext"], "Z": s.get("contact_number"),
            "protocol": sim.spec.protocol["kind"],
            "stage_iterations": [st["iterations"] for st in result.stages],
            "cpu_s": round(cpu, 2), "wall_s": round(wall, 2), "density": s.get("density"),
            "load": [round(load0, 2), round(os.getloadavg()[0], 2)]}


def fit(rows: list[dict], lo: int, hi: int) -> dict:
    """``a`` of iterations ∝ N^a over the per-N means of converged runs with lo ≤ N ≤ hi."""
    by_n: dict[int, list[int]] = {}
    unconverged = 0
    for r in rows:
        if lo <= r["n"] <= hi:
            if r["converged"]:
                by_n.setdefault(r["n"], []).append(r["iterations"])
            else:
                unconverged += 1
    ns = np.array(sorted(by_n), dtype=float)
    if len(ns) < 2:
        raise SystemExit(f"need converged runs at two or more sizes in [{lo}, {hi}], have {len(ns)}")
    means = np.array([np.mean(by_n[int(n)]) for n in ns])
    x, y = np.log(ns), np.log(means)
    A = np.vstack([x, np.ones_like(x)]).T
    (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
    out = {"sizes": ns.astype(int).tolist(), "seeds_per_size": [len(by_n[int(n)]) for n in ns],
           "unconverged_left_out": unconverged,
           "mean_iterations": [round(float(m)) for m in means], "exponent": float(a)}
    if len(ns) > 2:
        resid = y - A @ np.array([a, b])
        cov = np.linalg.inv(A.T @ A) * float(resid @ resid) / (len(ns) - 2)
        out["exponent_se"] = float(np.sqrt(cov[0, 0]))
        loo = [float(np.polyfit(np.delete(x, k), np.delete(y, k), 1)[0]) for k in range(len(ns))]
        out["exponent_leave_one_out"] = [min(loo), max(loo)]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[400, 800, 1600, 3200, 6400])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--max-iterations", type=int, default=None)
    ap.add_argument("--optimizer", default=None, metavar="JSON",
                    help='the spec\'s optimizer entry, e.g. \'{"kind": "fire"}\' (default: the example\'s L-BFGS)')
    ap.add_argument("--cell", default=None, metavar="JSON",
                    help='the spec\'s cell entry, e.g. \'{"kind": "fixed-shape"}\' (default: variable)')
    ap.add_argument("--density", type=float, default=None,
                    help="initial packing fraction (default: the example's 0.001); with a fixed cell, "
                         "the packing fraction of the run")
    ap.add_argument("--pressure", type=float, default=None,
                    help="the imposed pressure (default: the example's 1e-4; a fixed cell ignores it)")
    ap.add_argument("--protocol", default=None, metavar="JSON",
                    help='the spec\'s protocol entry, e.g. \'{"kind": "pressure-ladder", "factor": 0.1, '
                         '"steps": 2}\' with --pressure 1e-2 (compress, then decompress to 1e-4)')
    ap.add_argument("--fit", nargs="*", default=None, metavar="JSONL",
                    help="fit the exponent from these files (none: standard input) instead of running")
    ap.add_argument("--from", dest="lo", type=int, default=400)
    ap.add_argument("--to", dest="hi", type=int, default=6400)
    args = ap.parse_args(argv)
    if args.fit is not None:
        lines = [ln for p in args.fit for ln in Path(p).read_text().splitlines()] if args.fit \
            else sys.stdin.read().splitlines()
        rows = [json.loads(ln) for ln in lines if ln.strip().startswith("{")]
        print(json.dumps(fit(rows, args.lo, args.hi)))
        return
    for n in args.sizes:
        for seed in args.seeds:
            print(json.dumps(run_one(n, seed, args.max_iterations,
                                     None if args.optimizer is None else json.loads(args.optimizer),
                                     None if args.cell is None else json.loads(args.cell),
                                     args.density, args.pressure,
                                     None if args.protocol is None else json.loads(args.protocol))),
                  flush=True)


if __name__ == "__main__":
    main()
