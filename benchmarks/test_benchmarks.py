"""pytest-benchmark suite, kept out of the test run (testpaths = tests).

Run: ``.venv/bin/python -m pytest benchmarks/test_benchmarks.py --benchmark-only``
(add ``--benchmark-json=out.json`` to keep the figures).  Medians are what
docs/performance.md quotes; the machine must be stated with them.
"""
from __future__ import annotations

import numpy as np
import pytest

from scaling import make_problem  # benchmarks/ is on sys.path when pytest collects this file

pytest.importorskip("pytest_benchmark")


@pytest.mark.parametrize("shape", ["cube", "tetrahedron", "octahedral"])
@pytest.mark.parametrize("target", [1e-4, 1e-2, 1e-1])
def test_narrow_phase_pair(benchmark, shape, target):
    """Pair loop over 2000 overlapping pairs of one shape at V/V_p ≈ target (µs/pair = mean/2000)."""
    from granular import shapes
    from granular.kernels.rotation import random_quaternions
    from granular.geometry import overlap
    from granular.potentials.overlap_volume import OverlapVolume

    sh = shapes.create(shape, **({"s": 0.75} if shape == "octahedral" else {}))
    rng = np.random.default_rng(1)
    n = 2000
    pos, q = [], []
    # place grain B along a random direction at the distance that gives V/V_p ≈ target
    for _ in range(n):
        qa, qb = random_quaternions(rng, 2)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        lo, hi = 0.0, 2 * sh.circumradius
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            v = overlap(sh, np.zeros(3), qa, sh, mid * u, qb).volume / sh.volume
            lo, hi = (mid, hi) if v > target else (lo, mid)
        pos += [np.zeros(3), lo * u]
        q += [qa, qb]
    pos = np.array(pos) + np.repeat(np.arange(n)[:, None] * 10.0, 2, axis=0) * np.array([1.0, 0, 0])
    q = np.array(q)
    pot = OverlapVolume().bind([sh], np.zeros(2 * n, dtype=np.int64))
    pi = np.arange(0, 2 * n, 2, dtype=np.int64)
    pj = pi + 1
    shift = np.zeros((n, 3))
    cell = np.eye(3) * 1e5
    benchmark(pot.evaluate, pos, q, cell, pi, pj, shift)


@pytest.mark.parametrize("shape", ["sphere", "tetrahedron", "cube"])
@pytest.mark.parametrize("n", [400, 1600, 6400])
def test_enthalpy_evaluation(benchmark, shape, n):
    """One evaluation of H and its gradient (pair list fixed), random dense configuration."""
    pb = make_problem(shape, n, 0.62)
    x = pb.x0.copy()
    pb.value_and_gradient(x)

    def ev():
        pb._last = None
        pb.value_and_gradient(x)

    benchmark(ev)


@pytest.mark.parametrize("backend", ["cell-list", "fcl"])
def test_pair_list_rebuild(benchmark, backend):
    """One full pair search, 1600 cubes at φ = 0.62."""
    from granular import registry

    pb = make_problem("cube", 1600, 0.62)
    s, _, _, h = pb.unpack(pb.x0)
    bp = registry.create("broadphases", {"kind": backend})
    benchmark(bp.pairs, s, h, pb.radii, pb.verlet.margin)


def test_full_jam_spheres(benchmark):
    """A full hydrostatic jam of 400 bidisperse spheres from φ0 = 0.001 to 1e-8."""
    import granular

    spec = {"seed": 1, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 200},
                                  {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 200}],
            "stress": {"pressure": 1e-4}}
    result = benchmark.pedantic(granular.run, args=(spec,), rounds=1, iterations=1)
    assert result.summary["converged"]
