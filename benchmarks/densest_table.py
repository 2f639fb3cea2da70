"""The densest-packing table of docs/mechanics.md ("Densest packings at small N").

Runs each spec of examples/densest/ named on the command line (default: all), one after the
other in this process, and prints a markdown row per spec: shape, grains per cell, starts,
the best overlap-free density φ_free, the soft φ of that packing, the fraction of starts
within 0.5 % and 2 % of the spec's ``record_density`` (thresholds fixed in
``granular.protocols.densest.RECORD_TOLERANCES`` before any data were seen), φ_free/record − 1,
converged starts, and the CPU time (``time.process_time``, numba compilation of the first
run included) beside the wall time.  ``--starts``, ``--cycles`` and ``--relax-steps``
override the specs' protocol parameters; ``--json`` also prints each run's per-start densities.  The fourth-last column is
``best_density_overlap_free / record_density − 1``.

Usage: ``GRANULAR_THREADS=1 python benchmarks/densest_table.py [NAME ...] [--starts N] [--cycles N]
[--relax-steps N] [--json]``
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from granular.simulation import Simulation
from granular.spec import read_json

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "densest"


def row(name: str, overrides: dict, show: bool) -> str:
    data = read_json(EXAMPLES / f"{name}.json")
    for key, value in overrides.items():
        if value is not None:
            data["protocol"][key] = value
    cpu, wall = time.process_time(), time.perf_counter()
    res = Simulation(data).run()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    s = res.summary
    g = data["grains"][0]
    shape = g["shape"]["kind"] + "".join(f" {k}={v}" for k, v in g["shape"].items() if k != "kind")
    p = data["protocol"]
    if show:
        print(json.dumps({"name": name, "start_densities": s["start_densities"],
                          "best_seed": s["best_seed"], "best_cell": s["best_cell"]}))

    def pct(x):
        return "—" if x is None else f"{100 * x:.0f} %"

    return (f"| {shape} | {g['count']} | {p['starts']} | {s['best_density_overlap_free']:.9f} | "
            f"{s['best_soft_density']:.6f} | {pct(s['starts_within_half_percent_of_record'])} | "
            f"{pct(s['starts_within_two_percent_of_record'])} | {p['record_density']:.6f} | "
            f"{s['best_over_record'] - 1:+.1e} | {s['converged_starts']}/{s['starts_run']} | "
            f"{cpu:.1f} | {wall:.1f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="spec names in examples/densest/ (default: all)")
    ap.add_argument("--starts", type=int, default=None)
    ap.add_argument("--cycles", type=int, default=None)
    ap.add_argument("--relax-steps", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    names = a.names or sorted(p.stem for p in EXAMPLES.glob("*.json"))
    print("| shape | per cell | starts | best φ_free | soft φ | within 0.5 % | within 2 % | record | "
          "φ_free/record − 1 | converged | CPU s | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        overrides = {"starts": a.starts, "cycles": a.cycles, "relax_steps": a.relax_steps}
        print(row(name, overrides, a.json), flush=True)


if __name__ == "__main__":
    main()
