"""Narrow-phase timing: µs per pair of the overlap-volume pair loop.

Run ``python benchmarks/bench_clip.py [--pairs 400] [--repeats 9] [--no-reference]
[--shapes cube,octahedral] [--targets 1e-2] [--no-separated]``.

For each shape and target overlap ``V/V_p`` the script builds random pairs
(random orientations, random direction, distance bisected to the target
volume), lays them out as independent two-grain clusters, and times
:func:`granular.kernels.clip.overlap_pair_loop` (one core, everything inside
numba).  Two figures are reported, both medians over repeats:

* ``pair`` — the marginal cost of one pair (bounding-sphere check, separating-axis
  pre-test, clip, reduction, accumulation of energy, forces, torques, virial),
  measured as ``(t(R·M pairs) − t(M pairs)) / ((R−1)·M)`` with the pair list
  repeated, so the once-per-evaluation rotation of the grains is excluded;
* ``pair + rotation`` — ``t(M pairs)/M`` with two grains rotated per pair (an
  upper bound: in a packing a grain has several contacts).

The target ``0`` (row ``separated``) times pairs whose bounding spheres overlap
but whose volumes are zero (random distance below the sum of circumradii):
the cost of rejecting a non-touching candidate pair, mostly the separating-axis
pre-test.

On a shared machine, read the ``min`` column with many ``--repeats`` and a
small ``--rep`` (e.g. ``--repeats 60 --rep 4``: short timing windows are less
often disturbed), and compare two versions in the same session, alternating.

scipy (``HalfspaceIntersection`` + ``ConvexHull`` with a Chebyshev-centre
``linprog``) and manifold3d (float64 mesh boolean, meshes built per call) are timed per pair on a few pairs for
the ratio.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from granular import shapes
from granular.kernels import clip
from granular.kernels.rotation import quat_to_matrix_np, random_quaternions
from granular.geometry import overlap, packed

SHAPES = [("cube", {}, "cube"), ("tetrahedron", {}, "tetrahedron"),
          ("octahedral", {"s": 0.75}, "truncated cube (s=0.75)")]
TARGETS = [1e-4, 1e-2, 1e-1, 0.0]


def make_pairs(shape, target, m, rng):
    """``m`` random poses ``(q_a, q_b, d)`` with ``V/V_p = target`` (to bisection precision).

    ``target = 0``: separated pairs with overlapping bounding spheres (distance
    uniform in ``[0, 2 r_circ)``, kept when the volume is zero).
    """
    out = []
    while len(out) < m:
        qa, qb = random_quaternions(rng, 2)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        f = lambda r: overlap(shape, np.zeros(3), qa, shape, u * r, qb).volume / shape.volume  # noqa: E731
        if target == 0.0:
            r = rng.uniform(0.0, 2.0 * shape.circumradius)
            if f(r) == 0.0:
                out.append((qa, qb, u * r))
            continue
        lo, hi = 0.0, 2.0 * shape.circumradius
        if f(lo) < target:
            continue
        for _ in range(55):
            mid = 0.5 * (lo + hi)
            if f(mid) > target:
                lo = mid
            else:
                hi = mid
        out.append((qa, qb, u * lo))
    return out


def loop_args(shape, poses):
    sp = clip.pack_species([packed(shape)])
    m = len(poses)
    pos = np.zeros((2 * m, 3))
    ori = np.zeros((2 * m, 4))
    for k, (qa, qb, d) in enumerate(poses):
        base = np.array([10.0 * k, 0.0, 0.0])
        pos[2 * k], pos[2 * k + 1] = base, base + d
        ori[2 * k], ori[2 * k + 1] = qa, qb
    species = np.zeros(2 * m, dtype=np.int64)
    return (sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"], sp["gvmap"],
            sp["gnbr"], sp["gflab"], np.array([shape.volume]), np.array([shape.circumradius]),
            species, pos, ori, np.eye(3) * 1e9)


def time_loop(args, m, rep, repeats):
    pi = np.tile(np.arange(0, 2 * m, 2, dtype=np.int64), rep)
    pj = pi + 1
    shift = np.zeros((pi.size, 3))
    clip.overlap_pair_loop(*args, pi, pj, shift, 1.0)     # compile / warm
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        clip.overlap_pair_loop(*args, pi, pj, shift, 1.0)
        ts.append(time.perf_counter() - t)
    return np.array(ts)


def scipy_volume(shape, qa, qb, d):
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    Ra, Rb = quat_to_matrix_np(qa), quat_to_matrix_np(qb)
    n = np.vstack([shape.face_normals @ Ra.T, shape.face_normals @ Rb.T])
    off = np.concatenate([shape.face_offsets, shape.face_offsets + shape.face_normals @ Rb.T @ d])
    res = linprog(np.r_[0, 0, 0, -1], A_ub=np.hstack([n, np.ones((len(n), 1))]), b_ub=off,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.status != 0 or res.x[3] <= 0:
        return 0.0
    hs = HalfspaceIntersection(np.hstack([n, -off[:, None]]), res.x[:3])
    return ConvexHull(hs.intersections).volume


def manifold_volume(shape, qa, qb, d):
    import manifold3d as m3d

    def mesh(q, t):
        v = np.ascontiguousarray(shape.vertices @ quat_to_matrix_np(q).T + t, dtype=np.float64)
        tris = np.array([[f[0], f[k], f[k + 1]] for f in shape.faces for k in range(1, len(f) - 1)],
                        dtype=np.uint64)
        return m3d.Manifold(m3d.Mesh64(vert_properties=v, tri_verts=tris))

    return (mesh(qa, np.zeros(3)) ^ mesh(qb, d)).volume()


def per_call(fn, poses, n):
    ts = []
    for qa, qb, d in poses[:n]:
        t = time.perf_counter()
        fn(qa, qb, d)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--rep", type=int, default=11, help="pair-list repetitions for the marginal cost")
    ap.add_argument("--no-reference", action="store_true", help="skip scipy and manifold3d")
    ap.add_argument("--shapes", default="", help="comma-separated subset of: "
                    + ", ".join(k for k, _, _ in SHAPES))
    ap.add_argument("--targets", default="", help="comma-separated subset of V/V_p values "
                    "(0 = separated pairs with overlapping bounding spheres)")
    ap.add_argument("--no-separated", action="store_true", help="skip the separated-pair rows")
    a = ap.parse_args(argv)
    kinds = [k for k in a.shapes.split(",") if k]
    bad = set(kinds) - {k for k, _, _ in SHAPES}
    if bad:
        ap.error(f"unknown shapes {sorted(bad)}")
    targets = [float(t) for t in a.targets.split(",") if t] or TARGETS
    if a.no_separated:
        targets = [t for t in targets if t != 0.0]
    rows = []
    for kind, kw, label in SHAPES:
        if kinds and kind not in kinds:
            continue
        shape = shapes.create(kind, **kw)
        for target in targets:
            # one generator per (shape, target): a subset run times the same pairs as a full run
            rng = np.random.default_rng([2024, [k for k, _, _ in SHAPES].index(kind), int(round(-np.log10(target)))
                                         if target > 0 else 99])
            poses = make_pairs(shape, target, a.pairs, rng)
            args = loop_args(shape, poses)
            t1 = time_loop(args, a.pairs, 1, a.repeats)
            tr = time_loop(args, a.pairs, a.rep, a.repeats)
            marg = (np.median(tr) - np.median(t1)) / ((a.rep - 1) * a.pairs) * 1e6
            marg_min = (tr.min() - t1.min()) / ((a.rep - 1) * a.pairs) * 1e6
            incl = np.median(t1) / a.pairs * 1e6
            row = [label, f"{target:g}" if target > 0 else "separated", f"{marg:.3f}", f"{marg_min:.3f}",
                   f"{incl:.3f}"]
            if not a.no_reference and target > 0:
                ts = per_call(lambda qa, qb, d: scipy_volume(shape, qa, qb, d), poses, 20) * 1e6
                tm = per_call(lambda qa, qb, d: manifold_volume(shape, qa, qb, d), poses, 50) * 1e6
                row += [f"{ts:.0f}", f"{tm:.0f}", f"{ts / marg:.0f}×", f"{tm / marg:.0f}×"]
            elif not a.no_reference:
                row += ["", "", "", ""]
            rows.append(row)
    head = ["shape", "V/V_p", "pair µs (median)", "pair µs (min)", "pair + rotation µs"]
    if not a.no_reference:
        head += ["scipy µs", "manifold3d µs", "scipy / pair", "manifold3d / pair"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
