"""The polyhedron pair loop of this tree against another tree's, interleaved in one process.

Both trees' :func:`granular.kernels.clip.overlap_pair_loop` (one thread) and
``overlap_pair_loop_parallel`` (``--threads``) run on the same loosely jammed states of
``bench_evaluation.py`` (cached in ``runs/bench_states/``), alternately, ``--rounds``
rounds of ``--repeats`` calls each; the table gives the median over rounds of the median
call, the ratio base / this tree, and whether the two trees return the same bytes (every
output array: energy, forces, torques, virial, per-pair volumes and forces, stiffness).

The other tree's ``granular`` package is copied under a new name into a temporary folder and
imported from there (its imports are relative), so one interpreter holds both.  Both loops are
given this tree's packed shape tables, so the other tree must share their layout
(:func:`granular.kernels.clip.pack_species`; unchanged since the clipper was written).

Usage::

    git worktree add runs/base <commit>
    python benchmarks/pair_loop_ab.py --base runs/base --states tetrahedron:1600 cube:1600 tetrahedron:400
"""
from __future__ import annotations

import argparse
import importlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _base_clip(base: Path, tmp: Path):
    shutil.copytree(base / "granular", tmp / "granular_base",
                    ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(tmp))
    return importlib.import_module("granular_base.kernels.clip")


def _args_of(shape: str, n: int):
    """The pair loop's arguments at the loosely jammed state (as the potential passes them)."""
    import granular.potentials.overlap_volume as ov
    from bench_evaluation import near_jammed

    seen = {}
    run = ov.BoundOverlapVolume._run

    def spy(self, *a, **k):
        seen["self"], seen["a"] = self, a
        return run(self, *a, **k)

    sim, state = near_jammed(shape, n)
    problem = sim.problem(state, 1e-4, np.zeros((3, 3)))
    ov.BoundOverlapVolume._run = spy
    try:
        problem.value_and_gradient(problem.x0)
    finally:
        ov.BoundOverlapVolume._run = run
    pot, (positions, orientations, cell, pi, pj, shift) = seen["self"], seen["a"][:6]
    args = (*pot.tables, pot.volumes, pot.radii, pot.species, np.ascontiguousarray(positions),
            np.ascontiguousarray(orientations), np.ascontiguousarray(cell),
            np.ascontiguousarray(pi, dtype=np.int64), np.ascontiguousarray(pj, dtype=np.int64),
            np.ascontiguousarray(shift, dtype=np.float64), 1.0)
    return args, pot._buffers(len(pi))


def _same(a, b) -> bool:
    return len(a) == len(b) and all(np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(a, b))


def main():
    from granular._numba import threads
    from granular.kernels import clip

    ap = argparse.ArgumentParser()
    ap.add_argument("--base", type=Path, required=True, help="a checkout of the tree to compare with")
    ap.add_argument("--states", nargs="+", default=["tetrahedron:1600", "cube:1600", "tetrahedron:400"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--sums-only", action="store_true",
                    help="per_pair=False, as an evaluation calls the loops (the default, per_pair=True, "
                         "also fills the per-pair volumes and forces, as the contact analysis does)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = _base_clip(args.base.resolve(), Path(tmp))
        print(f"| state | pairs | loop | base ms | this tree ms | base / this | same bytes | load |")
        print("|---|---|---|---|---|---|---|---|")
        for token in args.states:
            shape, n = token.split(":")
            a, (res, status) = _args_of(shape, int(n))
            pp = not args.sums_only
            loops = {
                "1 thread": (lambda m: (lambda: m.overlap_pair_loop(*a, pp)), 1),
                f"{args.threads} threads": (lambda m: (lambda: m.overlap_pair_loop_parallel(*a, res, status, pp)),
                                            args.threads),
            }
            for name, (make, nt) in loops.items():
                with threads(nt):
                    same = _same(make(base)(), make(clip)())
                    times = {"base": [], "this": []}
                    for _ in range(args.rounds):
                        for key, mod in (("base", base), ("this", clip)):
                            f = make(mod)
                            calls = []
                            for _ in range(args.repeats):
                                t0 = time.perf_counter()
                                f()
                                calls.append(time.perf_counter() - t0)
                            times[key].append(np.median(calls) * 1e3)
                b, t = np.median(times["base"]), np.median(times["this"])
                print(f"| {token} | {len(a[15])} | {name} | {b:.3f} | {t:.3f} | {b / t:.3f} | {same} | "
                      f"{os.getloadavg()[0]:.1f} |")


if __name__ == "__main__":
    main()
