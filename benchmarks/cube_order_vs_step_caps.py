"""Nematic order of jammed cubes against the optimizer's step caps (docs/results.md, "Cubes").

Runs ``examples/paper/cubes_variable_400.json`` for three seeds with the default step caps
(``limits``), the caps ×4 and the caps ×¼, and prints φ, S2 and ⟨Z_ff⟩ of each, beside the S2
of random orientations at the same N.  About 10 CPU-minutes on one core::

    python benchmarks/cube_order_vs_step_caps.py [SEED ...]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import granular
from granular.analyses.structure import isotropic_nematic_order

SPEC = Path(__file__).resolve().parent.parent / "examples" / "paper" / "cubes_variable_400.json"
CAPS = {"default": {}, "x4": {"strain": 0.2, "displacement": 0.4, "rotation": 0.4},
        "x0.25": {"strain": 0.0125, "displacement": 0.025, "rotation": 0.025}}


def main(seeds):
    base = json.loads(SPEC.read_text())
    n = base["grains"][0]["count"]
    print(f"random orientations, N = {n}: S2 = {isotropic_nematic_order(n):.3f}")
    for seed in seeds:
        for name, limits in CAPS.items():
            spec = dict(base, seed=seed, limits=limits) if limits else dict(base, seed=seed)
            r = granular.run(spec)
            a = r.analysis
            print(f"seed {seed} caps {name:7s} converged={r.summary['converged']} "
                  f"φ={r.summary['density']:.4f} S2={a['nematic']['S2']:.3f} "
                  f"Z_ff={a['face-contacts']['Z_ff']:.2f} iterations={r.summary['iterations']}", flush=True)


if __name__ == "__main__":
    main([int(s) for s in sys.argv[1:]] or [1, 3, 4])
