"""granular, LAMMPS and ASE side by side on the soft-sphere reference problem.

Every tool starts from the same configuration (:func:`problem.initial_config`: N bidisperse
harmonic spheres, d = 1.0/1.4 50:50, φ0 = 0.05, ``numpy.random.default_rng(seed)``), jams at
p = 1e-4 and is judged by the same NumPy evaluator (:func:`problem.judge`): the largest grain
force over the mean contact force, and max|σ − pI|/p (variable cell) or |p_int/p − 1|
(cubic cell).  For each target (default 1e-8 and 1e-10) the wall and CPU time, iterations
and evaluations at the first state that passes are recorded.  The runs go one after another,
each on one core (``GRANULAR_THREADS``, numba, OpenMP and BLAS set to one thread).

Install the peers with ``pip install -e '.[peers]'`` (the PyPI ``lammps`` wheel, with
``mpich``, and ``ase``).

Usage::

    python benchmarks/peers/run.py --n 400 --tools granular lammps ase --cell variable \\
        --seeds 1 2 3 --time-limit 300 --out /tmp/peers

writes one JSON file per run (``<tool>_n<N>_<cell>_s<seed>.json``) and ``summary.json``
(medians over the seeds, ratios LAMMPS/granular and ASE/granular) to ``--out``, and prints
a table.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
             "GRANULAR_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

TOOLS = ("granular", "lammps", "ase")


def _driver(tool: str):
    if tool == "granular":
        import granular_driver as mod
    elif tool == "lammps":
        import lammps_driver as mod
    else:
        import ase_driver as mod
    return mod


def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def summarize(runs: list[dict], targets) -> dict:
    """Medians over seeds per tool and target, and the ratios of each peer over granular.

    A target counts as reached only where every seed reached it; ``reached`` gives how many.
    """
    out: dict = {}
    for tool in TOOLS:
        mine = [r for r in runs if r["tool"] == tool]
        if not mine:
            continue
        row = {"seeds": [r["seed"] for r in mine], "phi": _median([r["judge"]["phi"] for r in mine]),
               "final_worst": _median([r["judge"]["worst"] for r in mine]),
               "wall_s": _median([r["wall_s"] for r in mine]), "cpu_s": _median([r["cpu_s"] for r in mine]),
               "us_per_evaluation_cpu": _median([1e6 * r["cpu_s"] / max(1, r["evaluations"]) for r in mine])}
        for level in targets:
            key = f"{level:.0e}"
            hits = [r["marks"].get(key) for r in mine]
            row[key] = {"reached": sum(h is not None for h in hits), "of": len(hits)}
            if all(h is not None for h in hits):
                for field in ("wall_s", "cpu_s", "iterations", "evaluations"):
                    row[key][field] = _median([h[field] for h in hits])
        out[tool] = row
    if "granular" in out:
        for peer in ("lammps", "ase"):
            if peer not in out:
                continue
            ratios = {}
            for level in targets:
                key = f"{level:.0e}"
                g, q = out["granular"][key], out[peer][key]
                if "cpu_s" in g and "cpu_s" in q:
                    ratios[key] = {f: q[f] / g[f] for f in ("cpu_s", "wall_s", "evaluations")}
                else:
                    ratios[key] = "not reached by " + ("both" if "cpu_s" not in g and "cpu_s" not in q
                                                       else peer if "cpu_s" not in q else "granular")
            out[f"{peer}_over_granular"] = ratios
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=400, help="number of spheres (even)")
    ap.add_argument("--tools", nargs="+", choices=TOOLS, default=list(TOOLS))
    ap.add_argument("--cell", choices=("variable", "fixed"), default="variable",
                    help="variable: 6-dof cell; fixed: cubic cell, volume only")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--targets", type=float, nargs="+", default=[1e-8, 1e-10])
    ap.add_argument("--time-limit", type=float, default=300.0, help="wall-clock seconds per run")
    ap.add_argument("--out", type=Path, required=True, help="folder for the JSON results")
    args = ap.parse_args(argv)
    if args.n < 2 or args.n % 2:
        ap.error(f"--n: an even number >= 2 is needed, got {args.n}")
    if any(not (0 < t < 1) for t in args.targets):
        ap.error(f"--targets: each must lie in (0, 1), got {args.targets}")
    from granular.io.atomic import atomic_write_text, probe_writable

    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe_writable(args.out / "summary.json")
    except (OSError, ValueError) as exc:
        ap.error(f"--out: cannot write results in {args.out}: {exc}")
    meta = {"argv": sys.argv, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "python": platform.python_version(), "nproc": os.cpu_count(), "loadavg_start": os.getloadavg()}
    runs = []
    for seed in args.seeds:
        for tool in args.tools:
            load = os.getloadavg()
            result = _driver(tool).run(args.n, seed, args.cell == "variable", tuple(args.targets),
                                       args.time_limit)
            result["loadavg_start"], result["loadavg_end"] = load, os.getloadavg()
            runs.append(result)
            atomic_write_text(args.out / f"{tool}_n{args.n}_{args.cell}_s{seed}.json",
                              json.dumps(result, indent=1, default=float) + "\n")
            marks = "  ".join(f"{k}: {m['cpu_s']:.2f} s cpu, {m['wall_s']:.2f} s wall, {m['iterations']} it, "
                              f"{m['evaluations']} ev" for k, m in result["marks"].items())
            j = result["judge"]
            print(f"{tool:8s} N={args.n} seed={seed}: phi={j['phi']:.5f} force={j['force_residual']:.1e} "
                  f"cell={j['cell_residual']:.1e} | {result['iterations']} it, {result['evaluations']} ev, "
                  f"{result['cpu_s']:.2f} s cpu, {result['wall_s']:.2f} s wall ({result['message']}) | {marks}",
                  flush=True)
    meta["loadavg_end"] = os.getloadavg()
    summary = {"meta": meta, "summary": summarize(runs, args.targets)}
    atomic_write_text(args.out / "summary.json", json.dumps(summary, indent=1, default=float) + "\n")
    print(json.dumps(summary["summary"], indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
