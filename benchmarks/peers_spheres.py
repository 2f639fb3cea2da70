"""Soft-sphere reference problem side by side with the LAMMPS and ASE baselines.

Starts granular from the peers' initial configuration
(``../shared/peers/spheres_common.initial_config``, φ0 = 0.05) and records the
wall time and evaluations at which both residuals (largest grain force over
mean contact force, and max|σ_int - pI|/p) first fall below 1e-6, 1e-8 and
1e-10; the final state is judged by the peers' own numpy evaluator
(``spheres_common.analyse``).

Usage::

    python benchmarks/peers_spheres.py --n 1600 --cell variable [--optimizer lbfgs] [--memory 10]
    python benchmarks/peers_spheres.py --n 1600 --cell variable --with-lammps   # side by side, one run
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

PEERS = Path(__file__).resolve().parents[2] / "shared" / "peers"


def granular_run(n, seed, cell_kind, optimizer, tol, time_limit, p=1e-4):
    sys.path.insert(0, str(PEERS))
    import spheres_common as sc

    from granular import registry
    from granular.enthalpy import EnthalpyProblem, StepLimits, Tolerances
    from granular.shapes.sphere import Sphere
    from granular.state import State

    pos, diam, cell_rows = sc.initial_config(n, seed)
    L = cell_rows[0, 0]
    shapes = [Sphere(diameter=sc.D_SMALL), Sphere(diameter=sc.D_LARGE)]
    species = (diam == sc.D_LARGE).astype(int)
    state = State(np.eye(3) * L, pos / L, None, species, shapes)
    pot = registry.create("potentials", {"kind": "harmonic", "epsilon": 1.0})
    bp = registry.create("broadphases", {"kind": "cell-list"})
    cell = registry.create("cells", {"kind": cell_kind})
    opt = registry.create("optimizers", optimizer)
    prob = EnthalpyProblem(state, pot, bp, cell, p, limits=StepLimits(), tolerances=Tolerances(tol, tol))
    marks = {}
    t0 = time.perf_counter()

    def cb(info):
        r = info.check.residuals
        worst = max(r["force"], r["stress"])
        for level in (1e-6, 1e-8, 1e-10):
            if worst <= level and level not in marks:
                marks[level] = {"wall_s": time.perf_counter() - t0, "evaluations": prob.evaluations,
                                "iterations": info.iteration}
        return time.perf_counter() - t0 > time_limit

    # compile outside the timed region
    prob.value_and_gradient(prob.x0)
    prob.evaluations = 0
    t0 = time.perf_counter()
    res = opt.minimize(prob, prob.x0, callback=cb, max_iterations=10_000_000)
    wall = time.perf_counter() - t0
    st = prob.state(res.x)
    rows = st.cell.T
    ana = sc.analyse(st.positions, rows, diam, p)
    return {"tool": "granular", "n": n, "cell": cell_kind, "optimizer": optimizer, "wall_s": wall,
            "evaluations": prob.evaluations, "iterations": res.iterations, "converged": res.converged,
            "message": res.message, "marks": {f"{k:.0e}": v for k, v in marks.items()},
            "peer_evaluator": {k: ana[k] for k in ("phi", "p_ratio", "shear_max_over_p",
                                                   "stress_residual_over_p", "fmax_over_mean_contact",
                                                   "z_mean_nonrattler", "n_rattlers_lt4")}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cell", default="variable", choices=["variable", "fixed-shape"])
    ap.add_argument("--optimizer", default='{"kind": "lbfgs"}', help="optimizer spec (JSON)")
    ap.add_argument("--tol", type=float, default=1e-10)
    ap.add_argument("--time-limit", type=float, default=600)
    ap.add_argument("--with-lammps", action="store_true",
                    help="also run ../shared/peers/lammps_spheres.py at the same time (needs lammps)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    proc = None
    if args.with_lammps:
        import subprocess

        proc = subprocess.Popen([sys.executable, str(PEERS / "lammps_spheres.py"), "--n", str(args.n),
                                 "--p", "1e-4", "--seed", str(args.seed),
                                 "--cell", "variable" if args.cell == "variable" else "fixed",
                                 "--tol", "1e-8", "--time-limit", "900"],
                                stdout=subprocess.PIPE, text=True)
    out = granular_run(args.n, args.seed, args.cell, json.loads(args.optimizer), args.tol, args.time_limit)
    print(json.dumps(out))
    if proc is not None:
        lam = proc.communicate()[0].strip().splitlines()[-1]
        lam = json.loads(lam)
        print(json.dumps({"tool": "lammps", **lam}))
        if "1e-08" in out["marks"]:
            print(json.dumps({"ratio_wall_lammps_over_granular": lam.get("wall_s", float("nan"))
                              / out["marks"]["1e-08"]["wall_s"]}))


if __name__ == "__main__":
    main()
