"""Parallel pair loop: the same numbers for any thread count, and the thread setting."""
from __future__ import annotations

import numba
import numpy as np
import pytest

from conftest import run_cli, write_json
from granular._numba import THREADS_ENV, link_parallel_kernels, thread_count, threads
from granular.broadphase.celllist import CellList
from granular.kernels import clip
from granular.kernels.rotation import random_quaternions
from granular.shapes import create

two_threads = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2,
                                 reason="numba's pool has one thread on this machine")


def _scene(n=260, seed=3):
    """Two species (cube, tetrahedron) of overlapping grains in a box: many chunks of pairs."""
    rng = np.random.default_rng(seed)
    shapes = [create("cube"), create("tetrahedron")]
    sp = clip.pack_species([clip.pack_shape(s) for s in shapes])
    species = rng.integers(0, 2, n).astype(np.int64)
    box = 1.15 * n ** (1 / 3)
    pos = rng.uniform(0, box, (n, 3))
    ori = random_quaternions(rng, n)
    d = pos[None, :, :] - pos[:, None, :]
    i, j = np.nonzero(np.triu(np.einsum("ijk,ijk->ij", d, d) < 2.0 ** 2, 1))
    args = (sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"], sp["gvmap"],
            sp["gnbr"], sp["gflab"], np.array([s.volume for s in shapes]),
            np.array([s.circumradius for s in shapes]), species, pos, ori, np.eye(3) * 1e3,
            i.astype(np.int64), j.astype(np.int64), np.zeros((len(i), 3)), 1.0)
    return args, sp


def _bytes(out):
    return [np.asarray(v).tobytes() for v in out]


@two_threads
def test_pair_loop_identical_for_one_and_two_threads():
    args, _ = _scene()
    m = len(args[15])
    assert m > 4 * clip.PAIR_CHUNK          # the work really is split into several items
    serial = clip.overlap_pair_loop(*args)
    m = len(args[15])
    res = np.full((m + 7, clip.PAIR_RESULT_SIZE), np.nan)     # larger than needed, garbage inside
    status = np.full(m + 7, 1, dtype=np.int8)
    link_parallel_kernels()     # a direct call outside threads(n > 1): see its docstring
    with threads(1):
        one = clip.overlap_pair_loop_parallel(*args, res, status)
    with threads(2):
        two = clip.overlap_pair_loop_parallel(*args, res, status)   # buffers reused
    assert serial[4] > 100                   # contacts
    assert _bytes(one) == _bytes(serial)
    assert _bytes(two) == _bytes(serial)


@two_threads
def test_pair_loop_with_own_images_identical_for_one_and_two_threads():
    """Grains that touch their own images (a cell thinner than a grain along x): a pair
    ``i, i`` adds both of its terms to one grain, in the serial loop's order, and both loops
    give the same bytes on 1 and 2 threads."""
    rng = np.random.default_rng(11)
    shapes = [create("cube"), create("tetrahedron")]
    sp = clip.pack_species([clip.pack_shape(s) for s in shapes])
    n = 24
    cell = np.array([[0.8, 0.05, 0.0], [0.0, 5.0, 0.1], [0.0, 0.0, 5.0]])
    frac = rng.uniform(0, 1, (n, 3))
    pos = frac @ cell.T
    ori = random_quaternions(rng, n)
    species = rng.integers(0, 2, n).astype(np.int64)
    rad = np.array([s.circumradius for s in shapes])
    pl = CellList(skin=0.0).pairs(frac, cell, rad[species], 0.0)     # every image, each pair once
    pi, pj = np.ascontiguousarray(pl.i, dtype=np.int64), np.ascontiguousarray(pl.j, dtype=np.int64)
    sh = np.ascontiguousarray(pl.shift, dtype=np.float64)
    args = (sp["voff"], sp["verts"], sp["foff"], sp["normals"], sp["offsets"], sp["goff"], sp["gvmap"],
            sp["gnbr"], sp["gflab"], np.array([s.volume for s in shapes]), rad, species, pos, ori, cell,
            pi, pj, sh, 1.0)
    serial = clip.overlap_pair_loop(*args)
    own = (pi == pj) & (serial[6] > 0)
    assert own.sum() >= n // 2 and ((pi != pj) & (serial[6] > 0)).sum() > n   # both kinds overlap
    m = len(pi)
    res = np.full((m, clip.PAIR_RESULT_SIZE), np.nan)
    status = np.ones(m, dtype=np.int8)
    link_parallel_kernels()
    for nt in (1, 2):
        with threads(nt):
            assert _bytes(clip.overlap_pair_loop_parallel(*args, res, status)) == _bytes(serial)


def test_pair_loop_matches_the_single_pair_kernel():
    """Each pair's volume and force from the parallel loop is bit for bit the single-pair clip's."""
    args, sp = _scene(n=120)
    (voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab, vol, _, species, pos, ori, _,
     pi, pj, _, modulus) = args
    e, forces, torques, virial, nc, fsum, pv, pf, nover, stiff, bulk = clip.overlap_pair_loop(*args)
    assert nover == 0 and nc > 20
    out = np.zeros(clip.RESULT_SIZE)
    energy = 0.0
    f_ref = np.zeros_like(forces)
    for k in range(len(pi)):
        a, b = pi[k], pj[k]
        clip.pair_overlap(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                          species[a], ori[a], species[b], ori[b], pos[b] - pos[a], out)
        assert out[0] == pv[k] or (not out[0] > 0 and pv[k] == 0.0)
        if out[0] > 0:
            vp = 0.5 * (vol[species[a]] + vol[species[b]])
            c = 0.5 * modulus * out[0] / vp
            assert pf[k].tolist() == [-c * out[1], -c * out[2], -c * out[3]]
            energy += 0.25 * modulus * out[0] ** 2 / vp
            f_ref[b] += pf[k]
            f_ref[a] -= pf[k]
    assert e == energy                      # same pair order, same sums
    assert forces.tobytes() == f_ref.tobytes()


@pytest.mark.parametrize("m", [0, 1, clip.PAIR_CHUNK - 1, clip.PAIR_CHUNK, clip.PAIR_CHUNK + 1,
                               3 * clip.PAIR_CHUNK + 5])
def test_culling_blocks_keep_every_pair_decision(m):
    """The bounding-sphere and centroid-line passes run over blocks of PAIR_CHUNK pairs: at
    every list length around a block's edge each pair's volume and force are those of the
    pair alone (a one-pair list), overlapping pairs sit on both sides of every block edge, the
    list mixes pairs that each of the two tests rejects, one grain has a NaN position (its pairs
    pass both tests, as before the passes, and the face-normal test rejects them), and the
    serial and the parallel loop agree to the byte."""
    args, _ = _scene()
    (voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab, vol, rad, species, pos, ori, cell,
     pi, pj, shift, modulus) = args
    ref = np.zeros(clip.RESULT_SIZE)
    overlapping = []
    for k in range(len(pi)):
        clip.pair_overlap(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                          species[pi[k]], ori[pi[k]], species[pj[k]], ori[pj[k]], pos[pj[k]] - pos[pi[k]], ref)
        if ref[0] > 0:
            overlapping.append(k)
    rng = np.random.default_rng(m)
    pick = rng.choice(len(pi), m, replace=False)
    edges = [e for e in {0, clip.PAIR_CHUNK - 1, clip.PAIR_CHUNK, 2 * clip.PAIR_CHUNK - 1, m - 1} if 0 <= e < m]
    pick[edges] = rng.choice(overlapping, len(edges), replace=False)
    pos = pos.copy()
    if m > 2:
        pos[pi[pick[m // 2]]] = np.nan                 # a NaN branch vector (and its grain's other pairs)
    args = (*args[:12], pos, *args[13:])
    pl = (pi[pick], pj[pick], shift[pick])
    out = clip.overlap_pair_loop(*args[:15], *pl, modulus)
    far = separated = 0
    for q, k in enumerate(pick):
        one = clip.overlap_pair_loop(*args[:15], pi[k:k + 1], pj[k:k + 1], shift[k:k + 1], modulus)
        assert one[6].tobytes() == out[6][q:q + 1].tobytes()        # the volume
        assert one[7].tobytes() == out[7][q:q + 1].tobytes()        # the force
        d = pos[pj[k]] - pos[pi[k]]
        a, b = species[pi[k]], species[pj[k]]
        if d @ d >= (rad[a] + rad[b]) ** 2:
            far += 1
        elif np.isfinite(d).all():
            rv = np.empty((2, clip._species_max(voff), 3))
            rn = np.empty((2, clip._species_max(foff), 3))
            clip.rotate_species(voff, verts, foff, normals, np.array([a, b]), ori[[pi[k], pj[k]]], rv, rn)
            separated += clip.centroid_axis_separates(rv, voff, 0, a, 1, b, *d, d @ d)
    for e in edges:
        assert out[6][e] > 0                           # the pairs at the edges were clipped
    if m > 100:
        assert far > 0 and separated > 0               # both passes rejected pairs
    res = np.full((m, clip.PAIR_RESULT_SIZE), np.nan)
    status = np.ones(m, dtype=np.int8)
    with threads(2):
        two = clip.overlap_pair_loop_parallel(*args[:15], *pl, modulus, res, status)
    assert _bytes(two) == _bytes(out)


@two_threads
def test_run_identical_for_one_and_two_threads(monkeypatch):
    """A whole jamming run of polyhedra: the final state is the same bytes on 1 and 2 threads."""
    from granular.simulation import Simulation

    # the compiled step imports the loop by name: bind it to the real one before the spy
    # replaces it (else a cold kernel cache compiles the step against the spy)
    from granular.kernels import fused_poly  # noqa: F401

    calls = []
    parallel = clip.overlap_pair_loop_parallel
    monkeypatch.setattr(clip, "PARALLEL_MIN_PAIRS", 0)       # this small scene in parallel too
    monkeypatch.setattr(clip, "overlap_pair_loop_parallel", lambda *a: calls.append(1) or parallel(*a))

    spec = {"seed": 4, "grains": [{"shape": {"kind": "cube"}, "count": 40}],
            "stress": {"pressure": 1e-3}, "initial": {"kind": "random", "density": 0.2},
            "convergence": {"force": 1e-5, "stress": 1e-5}}
    states = []
    for n in (1, 2):
        with threads(n):
            r = Simulation(spec).run()
        st = r.state
        states.append((st.fractional.tobytes(), st.cell.tobytes(), st.orientations.tobytes(),
                       r.summary["iterations"], r.summary["evaluations"]))
        assert r.summary["iterations"] > 20
    assert states[0] == states[1]
    assert len(calls) > 20                   # the 2-thread run went through the parallel loop


def test_library_calls_stay_on_one_thread():
    from granular._numba import active_threads

    assert active_threads() == 1
    with threads(2):
        assert active_threads() == min(2, numba.config.NUMBA_NUM_THREADS)
        with threads(1):
            assert active_threads() == 1
        assert active_threads() == min(2, numba.config.NUMBA_NUM_THREADS)
    assert active_threads() == 1


def test_threads_restores_the_previous_count():
    before = numba.get_num_threads()
    with threads(2):
        assert numba.get_num_threads() == min(2, numba.config.NUMBA_NUM_THREADS)
    assert numba.get_num_threads() == before
    with threads(None):
        assert numba.get_num_threads() == before
    with threads(10 ** 6):                   # capped at numba's pool
        assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
        with threads(1):
            pass
        assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
    assert numba.get_num_threads() == before


def test_thread_count_sources(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert thread_count() is None
    assert thread_count(3) == 3
    monkeypatch.setenv(THREADS_ENV, "2")
    assert thread_count() == 2
    assert thread_count(1) == 1              # the argument wins over the environment
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            thread_count(bad)
    monkeypatch.setenv(THREADS_ENV, "many")
    with pytest.raises(ValueError, match=THREADS_ENV):
        thread_count()


def test_cli_refuses_a_bad_thread_count(tmp_path, monkeypatch):
    spec = write_json(tmp_path / "s.json", {"seed": 1, "grains": [{"shape": {"kind": "sphere"}, "count": 4}],
                                            "stress": {"pressure": 1e-3}})
    proc = run_cli("run", spec, "--threads", "0", "--quiet")
    assert proc.returncode == 2 and "threads" in proc.stderr and "Traceback" not in proc.stderr
    monkeypatch.setenv(THREADS_ENV, "zero")
    proc = run_cli("run", spec, "--quiet")
    assert proc.returncode == 2 and THREADS_ENV in proc.stderr and "Traceback" not in proc.stderr
