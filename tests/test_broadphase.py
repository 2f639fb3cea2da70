"""Broad phase: every backend against the brute-force oracle, and the Verlet list.

The pair contract (``BroadPhase.pairs``): every ``(i, j, n)`` with ``i <= j``
and ``|h (s_j - s_i + n)| < r_i + r_j + margin`` for the positions as given,
each physical pair once, ``i == j`` only with ``n != 0`` listed with the first
nonzero component of ``n`` positive.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from granular import registry
from granular.broadphase.base import PairList, VerletList, perpendicular_widths
from granular.broadphase.brute import BruteForce
from granular.broadphase.celllist import CellList, cell_grid
from granular.broadphase.fcl import FCLBroadPhase

BACKENDS = registry.available("broadphases")
FAST = [CellList, FCLBroadPhase]

SKEWED = np.array([[1.0, 3.0, 0.5], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]])
SKEWED_MORE = np.array([[1.0, 6.0, -4.5], [0.0, 1.0, 5.0], [0.0, 0.0, 1.0]])


def rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def system(rng, n, phi, shape=np.eye(3), ratio=1.0, spread=0.0):
    """Random grains at packing fraction ``phi`` in a cell of the given shape.

    Radii uniform in ``[0.5/ratio, 0.5]``; positions uniform in the cell,
    shifted by random integers in ``[-spread, spread]`` (unwrapped input).
    """
    radii = rng.uniform(0.5 / ratio, 0.5, n)
    volume = (4.0 / 3.0) * np.pi * np.sum(radii ** 3) / phi
    shape = np.asarray(shape, float)
    cell = shape * (volume / abs(np.linalg.det(shape))) ** (1.0 / 3.0)
    s = rng.uniform(0.0, 1.0, (n, 3))
    if spread:
        s += rng.integers(-spread, spread + 1, (n, 3))
    return s, cell, radii


def check_contract(pl: PairList, s, cell, radii, margin):
    """Types, ordering conventions, no duplicates, and every pair within the cutoff."""
    m = len(pl)
    assert pl.i.dtype == np.int64 and pl.j.dtype == np.int64
    assert pl.shift.dtype == np.float64
    assert pl.i.shape == (m,) and pl.j.shape == (m,) and pl.shift.shape == (m, 3)
    assert np.all(pl.shift == np.round(pl.shift))
    assert np.all(pl.i <= pl.j)
    if m:
        assert pl.i.min() >= 0 and pl.j.max() < len(s)
    same = pl.i == pl.j
    for n in pl.shift[same]:
        nz = n[n != 0]
        assert len(nz) and nz[0] > 0, "self-image pair not canonical"
    assert len(pl.canonical()) == m, "a pair is listed twice"
    d = (s[pl.j] - s[pl.i] + pl.shift) @ cell.T
    dist = np.linalg.norm(d, axis=1)
    assert np.all(dist < radii[pl.i] + radii[pl.j] + margin)


def assert_same_as_brute(s, cell, radii, margin, backends=FAST):
    ref = BruteForce().pairs(s, cell, radii, margin)
    check_contract(ref, s, cell, radii, margin)
    for cls in backends:
        got = cls().pairs(s, cell, radii, margin)
        check_contract(got, s, cell, radii, margin)
        assert got.canonical() == ref.canonical(), cls.__name__
    return ref


def naive_all_images(s, cell, radii, margin):
    """Oracle for the oracle: for every pair, without wrapping, every image in the box
    ``|Δs_a| <= |row_a(h⁻¹)| · cutoff`` (one spare image each way)."""
    cutoff = 2 * radii.max() + margin
    reach = np.ceil(cutoff * np.linalg.norm(np.linalg.inv(cell), axis=1)).astype(int) + 1
    axes = [np.arange(-m, m + 1) for m in reach]
    box = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    out = set()
    for i in range(len(s)):
        for j in range(i, len(s)):
            base = np.floor(s[i]) - np.floor(s[j])
            grid = box + base
            d = (s[j] - s[i] + grid) @ cell.T
            hit = np.linalg.norm(d, axis=1) < radii[i] + radii[j] + margin
            for n in grid[hit].astype(int).tolist():
                if i == j and tuple(n) <= (0, 0, 0):
                    continue
                out.add((i, j, *n))
    return out


# --------------------------------------------------------------- random systems

@pytest.mark.parametrize("shape", [np.eye(3), SKEWED, SKEWED_MORE], ids=["cubic", "skewed", "skewed-more"])
@pytest.mark.parametrize("phi,ratio", [(0.6, 1.0), (0.05, 1.0), (0.6, 5.0), (0.3, 1.4)],
                         ids=["dense", "dilute", "polydisperse5", "bidisperse"])
def test_random_systems_match_brute(shape, phi, ratio):
    rng = np.random.default_rng(hash((phi, ratio, float(shape[0, 1]))) % 2 ** 32)
    s, cell, radii = system(rng, 300, phi, shape=shape, ratio=ratio)
    margin = 0.3 * 2 * radii.max()
    ref = assert_same_as_brute(s, cell, radii, margin)
    assert len(ref) > 0


def test_general_triclinic_rotated_and_left_handed():
    rng = np.random.default_rng(7)
    for shape in [rotation(rng) @ SKEWED, SKEWED_MORE.T, SKEWED @ np.diag([1, 1, -1.0])]:
        s, cell, radii = system(rng, 200, 0.5, shape=shape, ratio=2.0, spread=3)
        assert_same_as_brute(s, cell, radii, 0.2)


def test_skewed_cell_defeats_minimum_image():
    """In the strongly skewed cell some listed pairs are not minimum-image pairs,
    so a minimum-image search would miss them."""
    rng = np.random.default_rng(3)
    s, cell, radii = system(rng, 300, 0.6, shape=SKEWED_MORE)
    ref = assert_same_as_brute(s, cell, radii, 0.3)
    sw = s - np.floor(s)
    ds = sw[ref.j] - sw[ref.i]
    n_min = -np.round(ds)
    n_true = ref.shift + np.floor(s[ref.j]) - np.floor(s[ref.i])
    assert np.any(np.any(n_min != n_true, axis=1))


def test_unwrapped_positions():
    rng = np.random.default_rng(11)
    s, cell, radii = system(rng, 250, 0.5, shape=SKEWED, ratio=2.0)
    offsets = rng.integers(-40, 41, s.shape)
    far = s + offsets
    ref = assert_same_as_brute(far, cell, radii, 0.25)
    # the same physical pairs, with shifts referring to the shifted input
    base = BruteForce().pairs(s, cell, radii, 0.25)
    moved = {(i, j, *(int(v) for v in np.array(n) + offsets[i] - offsets[j]))
             for i, j, *n in base.canonical()}
    assert moved == ref.canonical()


def test_edge_positions_and_coincident_grains():
    rng = np.random.default_rng(5)
    s, cell, radii = system(rng, 60, 0.4, shape=SKEWED)
    s[0] = [0.0, 0.0, 0.0]
    s[1] = [1.0, 1.0, 1.0]                 # the same point as grain 0 after wrapping
    s[2] = [-1e-17, 0.5, 1.0 - 1e-17]      # wraps to exactly 1.0 in floating point
    s[3] = s[4]                            # two coincident grains
    s[5] = [-3.0, 2.0, 7.0]
    assert_same_as_brute(s, cell, radii, 0.1)


@pytest.mark.parametrize("n_grains", [1, 2, 3])
@pytest.mark.parametrize("shape", [np.eye(3), SKEWED, SKEWED_MORE], ids=["cubic", "skewed", "skewed-more"])
def test_tiny_systems_meet_their_own_images(n_grains, shape):
    rng = np.random.default_rng(100 + n_grains)
    cell = np.asarray(shape, float) * 1.7
    s = rng.uniform(-3, 3, (n_grains, 3))
    radii = rng.uniform(0.8, 1.6, n_grains)
    margin = 0.2
    ref = assert_same_as_brute(s, cell, radii, margin)
    assert np.any(ref.i == ref.j), "the test should contain self-image pairs"
    assert ref.canonical() == naive_all_images(s, cell, radii, margin)


def test_cutoff_much_larger_than_cell():
    cell = np.diag([1.0, 1.3, 0.9]) @ np.array([[1, 0.4, 0], [0, 1, 0.3], [0, 0, 1.0]])
    s = np.array([[0.1, 0.2, 0.3], [0.7, -4.2, 0.55]])
    radii = np.array([1.6, 0.9])
    ref = assert_same_as_brute(s, cell, radii, 0.3)
    assert ref.canonical() == naive_all_images(s, cell, radii, 0.3)
    assert len(ref) > 50


def test_brute_force_matches_naive_loop_on_small_systems():
    rng = np.random.default_rng(21)
    for shape in [np.eye(3), SKEWED, SKEWED_MORE]:
        s, cell, radii = system(rng, 12, 0.5, shape=shape, ratio=3.0, spread=2)
        got = BruteForce().pairs(s, cell, radii, 0.3).canonical()
        assert got == naive_all_images(s, cell, radii, 0.3)


def test_thin_cell_mixes_cells_and_images():
    """One direction with fewer than 3 cells (collapsed to images), the others binned."""
    rng = np.random.default_rng(8)
    shape = np.array([[1, 0.5, 0.8], [0, 1, 0.6], [0, 0, 1.0]]) @ np.diag([6.0, 6.0, 0.35])
    s, cell, radii = system(rng, 300, 0.5, shape=shape)
    ncell, mimg = cell_grid(cell, 2 * radii.max() + 0.2, len(s))
    assert ncell[2] == 1 and ncell[0] >= 3 and ncell[1] >= 3
    ref = assert_same_as_brute(s, cell, radii, 0.2)
    assert np.any(np.abs(ref.shift[:, 2] + np.floor(s[ref.j, 2]) - np.floor(s[ref.i, 2])) >= 1)


def test_cell_grid_is_at_least_one_cutoff_wide():
    rng = np.random.default_rng(2)
    for _ in range(20):
        cell = rotation(rng) @ np.triu(rng.uniform(-3, 3, (3, 3))) + np.diag(rng.uniform(4, 9, 3))
        cutoff = rng.uniform(0.3, 4.0)
        ncell, mimg = cell_grid(cell, cutoff, 1000)
        w = perpendicular_widths(cell)
        for a in range(3):
            if ncell[a] >= 3:
                assert w[a] / ncell[a] >= cutoff
            else:
                assert ncell[a] == 1 and mimg[a] * w[a] >= cutoff


def test_cell_list_output_is_sorted_and_deterministic():
    rng = np.random.default_rng(4)
    s, cell, radii = system(rng, 200, 0.6, shape=SKEWED, ratio=2.0)
    a = CellList().pairs(s, cell, radii, 0.3)
    b = CellList().pairs(s, cell, radii, 0.3)
    for x, y in [(a.i, b.i), (a.j, b.j), (a.shift, b.shift)]:
        assert np.array_equal(x, y)
    keys = np.column_stack([a.i, a.j, a.shift]).tolist()
    assert keys == sorted(keys)
    tiny = CellList().pairs(np.array([[0.2, 0.3, 0.4]]), np.eye(3), np.array([1.3]), 0.0)
    keys = np.column_stack([tiny.i, tiny.j, tiny.shift]).tolist()
    assert keys == sorted(keys) and len(keys) > 10


@pytest.mark.parametrize("cls", [BruteForce, CellList, FCLBroadPhase])
def test_empty_and_degenerate_inputs(cls):
    bp = cls()
    pl = bp.pairs(np.zeros((0, 3)), np.eye(3), np.zeros(0), 0.1)
    assert len(pl) == 0 and pl.shift.shape == (0, 3)
    pl = bp.pairs(np.random.default_rng(0).uniform(size=(5, 3)), np.eye(3) * 3, np.zeros(5), 0.0)
    assert len(pl) == 0
    with pytest.raises(ValueError):
        bp.pairs(np.full((2, 3), np.nan), np.eye(3), np.ones(2), 0.1)
    with pytest.raises(ValueError):
        bp.pairs(np.zeros((2, 3)), np.eye(3), np.ones(3), 0.1)
    with pytest.raises(ValueError):
        bp.pairs(np.zeros((2, 3)), np.zeros((3, 3)), np.ones(2), 0.1)


# --------------------------------------------------------------- plugin contract

@pytest.mark.parametrize("name", BACKENDS)
def test_registered_broadphase_contract(name):
    cls = registry.load("broadphases", name)
    bp = registry.create("broadphases", {"kind": name, **cls.example_params()})
    assert bp.kind == name
    again = registry.create("broadphases", bp.to_spec())
    assert again.to_spec() == bp.to_spec()
    rng = np.random.default_rng(31)
    for shape, n in [(SKEWED, 150), (np.eye(3), 2)]:
        s, cell, radii = system(rng, n, 0.5, shape=shape, ratio=2.0, spread=5)
        if n == 2:
            cell = cell * 0.5                      # cutoff larger than the cell
        margin = 0.15
        got = bp.pairs(s, cell, radii, margin)
        assert isinstance(got, PairList)
        check_contract(got, s, cell, radii, margin)
        assert got.canonical() == BruteForce().pairs(s, cell, radii, margin).canonical()


# --------------------------------------------------------------- Verlet list

def _strain(rng, eps):
    e = rng.normal(size=(3, 3))
    return np.eye(3) + eps * e / np.linalg.norm(e, 2)


@pytest.mark.parametrize("cls", FAST)
def test_verlet_list_stays_complete_without_rebuild(cls):
    rng = np.random.default_rng(17)
    s0, h0, radii = system(rng, 300, 0.6, shape=SKEWED, ratio=1.4)
    vl = VerletList(cls(skin=0.3), radii)
    vl.update(s0, h0)
    assert vl.builds == 1
    reach = 2 * radii.max()
    for trial in range(10):
        h = _strain(rng, 0.02) @ h0
        dmax = 0.1 * reach
        disp = rng.normal(size=s0.shape)
        disp *= rng.uniform(0, dmax, (len(s0), 1)) / np.linalg.norm(disp, axis=1, keepdims=True)
        s = s0 + disp @ np.linalg.inv(h).T
        listed = vl.update(s, h)
        assert vl.builds == 1, "rebuilt although the skin covers the motion"
        need = BruteForce().pairs(s, h, radii, 0.0)
        assert need.canonical() <= listed.canonical()


def test_verlet_list_worst_case_approach_is_covered():
    """Pairs just outside the list radius, moved straight toward each other by the
    largest displacement the validity test allows, are still listed or not touching."""
    rng = np.random.default_rng(23)
    s0, h0, radii = system(rng, 300, 0.3, shape=SKEWED)
    vl = VerletList(CellList(skin=0.3), radii)
    vl.update(s0, h0)
    dmax = 0.5 * vl.margin * 0.999              # the largest the validity test allows
    outside = BruteForce().pairs(s0, h0, radii, 3 * vl.margin)
    listed = vl.pairs.canonical()
    s = s0.copy()
    moved = set()
    for i, j, n in zip(outside.i, outside.j, outside.shift):
        if (i, j, *n.astype(int)) in listed or i == j or i in moved or j in moved:
            continue
        d = h0 @ (s0[j] - s0[i] + n)
        u = d / np.linalg.norm(d)
        s[i] += np.linalg.solve(h0, dmax * u)
        s[j] -= np.linalg.solve(h0, dmax * u)
        moved |= {i, j}
    assert moved
    got = vl.update(s, h0)
    assert vl.builds == 1
    assert BruteForce().pairs(s, h0, radii, 0.0).canonical() <= got.canonical()


def test_verlet_list_rebuilds_when_motion_exceeds_skin():
    rng = np.random.default_rng(19)
    s0, h0, radii = system(rng, 200, 0.5, shape=SKEWED)
    vl = VerletList(CellList(skin=0.3), radii)
    vl.update(s0, h0)
    big = 0.6 * vl.margin                        # 2 · big > margin
    s = s0.copy()
    s[7] += np.linalg.solve(h0, np.array([big, 0.0, 0.0]))
    got = vl.update(s, h0)
    assert vl.builds == 2
    assert got.canonical() == BruteForce().pairs(s, h0, radii, vl.margin).canonical()
    # a large strain forces a rebuild too
    vl.update(s, np.diag([0.75, 1.0, 1.0]) @ h0)   # σ_min(h h0⁻¹) = 0.75
    assert vl.builds == 3
    # a different number of grains as well
    vl2 = VerletList(CellList(), radii[:100])
    vl2.update(s0[:100], h0)
    vl2.radii = radii[:50]
    vl2.update(s0[:50], h0)
    assert vl2.builds == 2
    # and an explicit invalidation
    vl.invalidate()
    vl.update(s, h0)
    assert vl.builds == 4


def test_small_image_outside_the_cell_touching_a_large_grain():
    """A ghost whose own bounding sphere stays outside the cell can still touch a
    large grain inside it: ghosts must be chosen with the largest radius added."""
    cell = np.eye(3) * 10.0
    s = np.array([[0.05, 0.5, 0.5], [0.9, 0.5, 0.5]])
    radii = np.array([2.0, 0.2])
    ref = assert_same_as_brute(s, cell, radii, 0.05)
    assert ref.canonical() == {(0, 1, -1, 0, 0)}


def test_fcl_translation_lookup_survives_hash_collisions(monkeypatch):
    import granular.broadphase.fcl as fclmod
    monkeypatch.setattr(fclmod, "_row_keys", lambda x: np.zeros(len(np.asarray(x).reshape(-1, 3)), np.uint64))
    rng = np.random.default_rng(9)
    s, cell, radii = system(rng, 80, 0.5, shape=SKEWED)
    s[3] = s[4]
    assert_same_as_brute(s, cell, radii, 0.2, backends=[fclmod.FCLBroadPhase])


@pytest.mark.parametrize("shape", [{"kind": "sphere", "diameter": 1.0}, {"kind": "cube"}])
def test_run_is_the_same_bytes_for_any_skin(shape, monkeypatch):
    """The skin only decides when the list is rebuilt and how many far pairs it carries: the
    pair list is sorted by (i, j, n) and the loops add only the pairs in contact, in list
    order, so a whole run gives the same bytes with another skin (a speed setting only,
    docs/performance.md)."""
    from granular.broadphase import base
    from granular.simulation import Simulation

    lists = []                                   # each run's Verlet list (its `builds` count)
    init = base.VerletList.__init__

    def spy(self, *a, **k):
        init(self, *a, **k)
        lists.append(self)

    monkeypatch.setattr(base.VerletList, "__init__", spy)
    runs = []
    for skin in (0.05, 0.5):
        spec = {"seed": 5, "grains": [{"shape": shape, "count": 48}], "stress": {"pressure": 1e-3},
                "initial": {"kind": "random", "density": 0.15}, "broad_phase": {"kind": "cell-list", "skin": skin},
                "convergence": {"force": 1e-7, "stress": 1e-7}}
        r = Simulation(spec).run()
        st = r.state
        runs.append((st.fractional.tobytes(), st.cell.tobytes(),
                     b"" if st.orientations is None else st.orientations.tobytes(),
                     r.summary["iterations"], r.summary["evaluations"]))
        assert r.summary["iterations"] > 50
    assert len(lists) == 2
    assert lists[0].builds > 2 * lists[1].builds > 0        # the small skin rebuilt far more often
    assert runs[0] == runs[1]
