"""Iterations, evaluations and CPU time to jam against N, for L-BFGS preconditioners (issue #13, goal 4).

Bidisperse harmonic spheres (``examples/spheres_1600.json`` with the counts changed: half
diameter 1.0, half 1.4), φ0 = 0.001, p = 1e-4, to residuals 1e-8, for each size, seed and
``precondition`` value back to back (one core; the JIT is warmed on a small copy first).
One JSON line per run: iterations, evaluations, CPU and wall seconds, the iteration at which
the worst residual first fell below 1e-1, 1e-2, 1e-4, 1e-6 (from the run's history, every
``--history`` iterations), density φ, contact number Z (non-rattlers) and rattlers, the load.
Then a markdown table of means ± s.d. over seeds, and a last line fits ``iterations ∝ N^b`` per preconditioner (least squares on the log of the
mean over seeds), when there are two sizes or more.

Usage::

    python benchmarks/bench_precon.py --sizes 400 1600 6400 --seeds 1 2 \\
        --precondition diagonal contacts [--spec examples/tetrahedra_400.json] \\
        [--option contacts_every=20]

``--spec`` runs another scene (its grain counts are scaled to each size, as fractions of
its total); ``--option key=value`` sets an optimizer parameter on every run (JSON values).
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

MILESTONES = (1e-1, 1e-2, 1e-4, 1e-6)


def scene(spec: dict, n: int, seed: int, precondition: str, options: dict) -> dict:
    d = json.loads(json.dumps(spec))
    d["seed"] = seed
    total = sum(g["count"] for g in d["grains"])
    counts = [int(round(n * g["count"] / total)) for g in d["grains"]]
    counts[-1] = n - sum(counts[:-1])
    for g, c in zip(d["grains"], counts):
        g["count"] = c
    d["optimizer"] = {**d.get("optimizer", {"kind": "lbfgs"}), **options, "precondition": precondition}
    d.setdefault("convergence", {})
    return d


def milestones(history: dict) -> dict:
    it = np.asarray(history["iteration"])
    worst = np.maximum(np.asarray(history["force"]), np.asarray(history["stress"]))
    if "torque" in history:
        worst = np.maximum(worst, np.asarray(history["torque"]))
    out = {}
    for m in MILESTONES:
        k = np.flatnonzero(worst < m)
        out[f"{m:.0e}"] = int(it[k[0]]) if len(k) else None
    return out


def summarize(rows: list) -> str:
    """A markdown table: per size and preconditioner, mean ± sample s.d. over seeds."""
    out = ["| N | precondition | seeds | iterations | CPU s | φ | Z (non-rattlers) |",
           "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["n"], r["precondition"]) for r in rows})
    for n, prec in keys:
        sel = [r for r in rows if r["n"] == n and r["precondition"] == prec]

        def ms(k, fmt):
            v = np.array([r[k] for r in sel], dtype=float)
            sd = v.std(ddof=1) if len(v) > 1 else float("nan")
            return f"{v.mean():{fmt}} ± {sd:{fmt}}"
        out.append(f"| {n} | {prec} | {len(sel)} | {ms('iterations', '.0f')} | {ms('cpu_s', '.1f')} | "
                   f"{ms('density', '.4f')} | {ms('z', '.3f')} |")
    return "\n".join(out)


def main():
    import granular
    from granular.spec import RunSpec

    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=os.path.join(os.path.dirname(__file__), "..", "examples",
                                                   "spheres_1600.json"))
    ap.add_argument("--sizes", nargs="+", type=int, default=[400, 1600, 6400])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--precondition", nargs="+", default=["diagonal", "contacts"])
    ap.add_argument("--option", action="append", default=[], help="optimizer key=value (JSON value)")
    ap.add_argument("--history", type=int, default=10, help="history interval (iterations)")
    args = ap.parse_args()
    with open(args.spec) as fh:
        spec = json.load(fh)
    options = {}
    for kv in args.option:
        k, v = kv.split("=", 1)
        try:
            options[k] = json.loads(v)
        except ValueError:
            options[k] = v
    # warm the JIT (compilation is not the run's)
    for prec in args.precondition:
        w = scene(spec, 16, 1, prec, dict(options))
        w["convergence"]["max_iterations"] = 200
        granular.run(RunSpec.from_data(w))
    iters: dict = {}
    rows: list = []
    for n in args.sizes:
        for seed in args.seeds:
            for prec in args.precondition:
                d = scene(spec, n, seed, prec, dict(options))
                d.setdefault("output", {})["history_interval"] = args.history
                l0 = os.getloadavg()[0]
                w0, c0 = time.perf_counter(), time.process_time()
                r = granular.run(RunSpec.from_data(d))
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                s = r.summary
                iters.setdefault(prec, {}).setdefault(n, []).append(s["iterations"])
                rows.append(dict(n=n, precondition=prec, iterations=s["iterations"],
                                 cpu_s=cpu, density=s["density"], z=s["contact_number"]))
                print(json.dumps(dict(
                    n=n, seed=seed, precondition=prec, options=options,
                    iterations=s["iterations"], evaluations=s["evaluations"],
                    converged=s["converged"], cpu_s=round(cpu, 2), wall_s=round(wall, 2),
                    first_below=milestones(r.history), density=s["density"],
                    z=s["contact_number"], rattlers=s["n_rattlers"],
                    load=[round(l0, 2), round(os.getloadavg()[0], 2)])), flush=True)
    print(summarize(rows))
    for prec, by_n in iters.items():
        if len(by_n) >= 2:
            ns = np.array(sorted(by_n), dtype=float)
            means = np.array([np.mean(by_n[int(k)]) for k in ns])
            b = np.polyfit(np.log(ns), np.log(means), 1)[0]
            print(json.dumps(dict(fit=prec, sizes=ns.astype(int).tolist(),
                                  mean_iterations=means.tolist(), exponent=round(float(b), 3))))


if __name__ == "__main__":
    main()
