"""Does a run depend on which BLAS kernels OpenBLAS picks?  (issue #13, goal 5)

OpenBLAS built with ``DYNAMIC_ARCH`` (NumPy's and SciPy's wheels) chooses its kernels per CPU
at run time; ``OPENBLAS_CORETYPE`` overrides the choice.  ``Sandybridge`` (AVX, no FMA) and
``Prescott`` (SSE3) run on any x86-64 CPU and round dot products, matrix products, LAPACK's
eigensolvers and inverses, and SuperLU's factors differently from the CPU's own kernels, as
another CPU type would.  This script runs each scene once per core type, one thread, each in a
fresh process, and prints one JSON line per run: scene, core type, iterations, density, CPU
seconds and a hash of the final state (fractional coordinates, cell, orientations).  Equal
hashes across the core types mean the run does not depend on BLAS's rounding.

    python benchmarks/blas_kernels.py                         # the three built-in scenes
    python benchmarks/blas_kernels.py --spec examples/tetrahedra_400.json --iterations 3000
    PYTHONPATH=runs/base python benchmarks/blas_kernels.py    # another checkout (same API)

It also prints the bits of one NumPy dot product per core type, so that a reader can see the
core types did change BLAS's rounding on the machine (where they do not, equal hashes prove
nothing).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CORETYPES = ("", "Sandybridge", "Prescott", "glibc-no-fma")

#: glibc's tunable that hides FMA and AVX2 from its function selection (its sin, cos, pow and
#: exp then take the versions a CPU without FMA gets); "glibc-no-fma" runs the CPU's own BLAS
#: kernels with it
NO_FMA_LIBM = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX"

#: small versions of the project's scenes: bidisperse spheres (compiled step), tetrahedra
#: (Python step, overlap volume) and tetrahedra with the contact-network preconditioner
SCENES = {
    "spheres_200": {"seed": 1, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 100},
                                          {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 100}],
                    "potential": {"kind": "harmonic", "epsilon": 1.0}, "cell": {"kind": "variable"},
                    "stress": {"pressure": 1e-4}, "initial": {"kind": "random", "density": 0.001},
                    "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 4000}},
    "tetrahedra_60": {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 60}],
                      "potential": {"kind": "overlap-volume", "modulus": 1.0}, "cell": {"kind": "variable"},
                      "stress": {"pressure": 1e-4}, "initial": {"kind": "random", "density": 0.001},
                      "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 1500}},
}
SCENES["tetrahedra_60_contacts"] = {**SCENES["tetrahedra_60"],
                                    "optimizer": {"kind": "lbfgs", "precondition": "contacts"}}

_CHILD = """
import hashlib, json, sys, time
import numpy as np
import granular
spec = granular.RunSpec.from_data(json.loads(sys.argv[1]))
rng = np.random.default_rng(0)
v, w = rng.standard_normal((2, 1001))
import math
libm = hashlib.sha256(np.array([math.sin(x) for x in rng.uniform(-7, 7, 20000)]).tobytes()).hexdigest()[:12]
t0 = time.process_time()
r = granular.run(spec)
cpu = time.process_time() - t0
st = r.state
h = hashlib.sha256(np.ascontiguousarray(st.fractional).tobytes() + np.ascontiguousarray(st.cell).tobytes()
                   + (b"" if st.orientations is None else np.ascontiguousarray(st.orientations).tobytes()))
print(json.dumps({"iterations": int(r.summary["iterations"]), "density": float(r.summary["density"]),
                  "cpu_s": round(cpu, 2), "state_hash": h.hexdigest()[:16],
                  "numpy_dot_bits": np.float64(v @ w).tobytes().hex(), "libm_sin": libm}))
"""


def run(spec: dict, coretype: str) -> dict:
    env = dict(os.environ, GRANULAR_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env.pop("OPENBLAS_CORETYPE", None)
    env.pop("GLIBC_TUNABLES", None)
    if coretype == "glibc-no-fma":
        env["GLIBC_TUNABLES"] = NO_FMA_LIBM
    elif coretype:
        env["OPENBLAS_CORETYPE"] = coretype
    # from a neutral directory: ``python -c`` puts the working directory first on sys.path,
    # which would shadow a checkout named on PYTHONPATH
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec)], env=env,
                         capture_output=True, text=True, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(f"run failed (OPENBLAS_CORETYPE={coretype!r}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", help="a run spec (JSON) instead of the built-in scenes")
    ap.add_argument("--iterations", type=int, help="cap convergence.max_iterations")
    ap.add_argument("--coretypes", nargs="+", default=list(CORETYPES),
                    help="OPENBLAS_CORETYPE values ('' = the CPU's own; glibc-no-fma = the CPU's "
                         "own with glibc's non-FMA sin/cos/pow)")
    args = ap.parse_args(argv)
    if args.spec:
        with open(args.spec) as fh:
            scenes = {os.path.basename(args.spec): json.load(fh)}
    else:
        scenes = SCENES
    for name, spec in scenes.items():
        spec = json.loads(json.dumps(spec))
        if args.iterations:
            spec.setdefault("convergence", {})["max_iterations"] = args.iterations
        hashes = set()
        for ct in args.coretypes:
            r = run(spec, ct)
            hashes.add(r["state_hash"])
            print(json.dumps({"scene": name, "coretype": ct or "(own)", **r}), flush=True)
        print(json.dumps({"scene": name, "distinct_final_states": len(hashes)}), flush=True)


if __name__ == "__main__":
    main()
