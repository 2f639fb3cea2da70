"""Where one polyhedron evaluation goes: the narrow phase stage by stage (issue #13, goal 3).

On the loosely jammed state of ``bench_evaluation.py`` (residuals 1e-3 from φ0 = 0.001 at
p = 1e-4 Y, cached in ``runs/bench_states/``) the pair loop of
:func:`granular.kernels.clip.overlap_pair_loop` is run with its tests cut off after each stage:

0. the bounding-sphere check (the branch vector of every candidate pair);
1. + the centroid-line separating axis;
2. + the face-normal separating-axis test (and the sort of the cutting planes);
3. + the clip and its reduction (volume, gradients).

Each stage's time is the median of repeats on one core; the differences are what each
stage costs, and the counts say how many pairs each stage decides (per grain: 2 × pairs / N).
The full evaluation (``EnthalpyProblem.value_and_gradient`` with the pair list fixed) is
timed beside it; what it adds to stage 3 is the rotations, the accumulation of forces,
torques and virial, the metric and the Python around them.

Usage::

    python benchmarks/narrow_phase_profile.py --n 1600 --shapes cube tetrahedron
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

STAGES = ("bounding spheres", "centroid line", "face normals", "clip")


def _staged():
    from numba import njit

    from granular.kernels import clip as C

    @njit(cache=False)
    def staged(stage, voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_radius, species, positions, cell,
               pair_i, pair_j, pair_shift, rv, rn, rin, counts):
        fmax = C._species_max(foff)
        gmax = C._species_max(goff)
        cap = C.clip_buffer_rows(gmax, fmax)
        pos = np.empty((cap, 3))
        nbr = np.empty((cap, 3), dtype=np.int64)
        flab = np.empty((cap, 3), dtype=np.int64)
        sd = np.empty(cap)
        idx = np.empty((cap, 3), dtype=np.int64)
        pdb = np.empty(fmax)
        key = np.empty(fmax)
        order = np.empty(fmax, dtype=np.int64)
        out = np.empty(13)
        acc = 0.0
        for k in range(pair_i.shape[0]):
            i = pair_i[k]
            j = pair_j[k]
            si = species[i]
            sj = species[j]
            n0 = pair_shift[k, 0]
            n1 = pair_shift[k, 1]
            n2 = pair_shift[k, 2]
            dx = positions[j, 0] - positions[i, 0] + (cell[0, 0] * n0 + cell[0, 1] * n1 + cell[0, 2] * n2)
            dy = positions[j, 1] - positions[i, 1] + (cell[1, 0] * n0 + cell[1, 1] * n1 + cell[1, 2] * n2)
            dz = positions[j, 2] - positions[i, 2] + (cell[2, 0] * n0 + cell[2, 1] * n1 + cell[2, 2] * n2)
            rr = sp_radius[si] + sp_radius[sj]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 >= rr * rr:
                counts[0] += 1
                continue
            if stage < 1:
                continue
            if C.centroid_axis_separates(rv, voff, i, si, j, sj, dx, dy, dz, d2):
                counts[1] += 1
                continue
            if stage < 2:
                continue
            nord = C.separating_test(rv, rn, offsets, i, voff[si + 1] - voff[si], foff[si],
                                     foff[si + 1] - foff[si], sp_radius[si], rin[si],
                                     j, voff[sj + 1] - voff[sj], foff[sj], foff[sj + 1] - foff[sj],
                                     sp_radius[sj], rin[sj], dx, dy, dz, pdb, key, order)
            if nord < 0:
                counts[2] += 1
                continue
            if stage < 3:
                continue
            C.clip_reduce(rv, i, voff[si + 1] - voff[si], gvmap, gnbr, gflab, goff[si],
                          goff[si + 1] - goff[si], rn, j, pdb, order, nord, dx, dy, dz, pos, nbr, flab, sd,
                          idx, out)
            if not out[0] > 0.0:
                counts[3] += 1
                continue
            counts[4] += 1
            acc += out[0]
        return acc

    return staged


def profile(token: str, n: int, repeats: int = 15) -> dict:
    from bench_evaluation import median_time, near_jammed

    from granular.kernels import clip as C

    sim, state = near_jammed(token, n)
    prob = sim.problem(state, 1e-4, np.zeros((3, 3)))
    x = prob.x0.copy()
    prob.value_and_gradient(x)
    bound = prob.potential
    voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab = bound.tables
    s, omega, _, h = prob.unpack(x)
    q = prob.orientations(omega)
    positions = np.ascontiguousarray(s @ h.T)
    pairs = prob.verlet.pairs
    rv = np.empty((n, C._species_max(voff), 3))
    rn = np.empty((n, C._species_max(foff), 3))
    C.rotate_species(voff, verts, foff, normals, bound.species, q, rv, rn)
    args = (voff, foff, offsets, goff, gvmap, gnbr, gflab, bound.radii, bound.species, positions,
            np.ascontiguousarray(h), pairs.i, pairs.j, pairs.shift, rv, rn, C.species_inradius(foff, offsets))
    staged = _staged()
    counts = np.zeros(5, np.int64)
    staged(3, *args, counts)
    times = []
    for stage in range(4):
        scratch = np.zeros(5, np.int64)
        times.append(median_time(lambda: staged(stage, *args, scratch), repeats=repeats))

    def evaluate():
        prob._last = None
        prob.value_and_gradient(x)

    full = median_time(evaluate, repeats=repeats)
    per_grain = (2.0 * counts / n).tolist()
    return {"shape": token, "n": n, "candidates_per_grain": 2.0 * len(pairs) / n,
            "decided_per_grain": dict(zip(["bounding spheres", "centroid line", "face normals",
                                           "clip (V = 0)", "overlapping"], per_grain)),
            "cumulative_ms": [1e3 * t for t in times], "evaluation_ms": 1e3 * full}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--shapes", nargs="+", default=["cube", "tetrahedron"])
    args = ap.parse_args(argv)
    import json

    for token in args.shapes:
        r = profile(token, args.n)
        c = r["cumulative_ms"]
        steps = [c[0]] + [c[k] - c[k - 1] for k in range(1, 4)]
        print(f"# {token}, N = {args.n}: {r['candidates_per_grain']:.1f} candidates per grain; "
              f"evaluation {r['evaluation_ms']:.2f} ms")
        print("| stage | ms | pairs per grain it decides |")
        print("|---|---|---|")
        decided = list(r["decided_per_grain"].values())
        for k, name in enumerate(STAGES):
            what = f"{decided[k]:.2f}" if k < 3 else f"{decided[3]:.2f} V = 0, {decided[4]:.2f} overlapping"
            print(f"| {name} | {steps[k]:.2f} | {what} |")
        print(f"| rest of the evaluation | {r['evaluation_ms'] - c[3]:.2f} | |")
        print(json.dumps(r))


if __name__ == "__main__":
    main()
