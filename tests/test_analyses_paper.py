"""The paper's structural analyses: g(r), T, S2, face–face contacts and clusters, shape descriptors.

Synthetic states only (N ≤ 2000 points for g(r), no jamming runs).  Reference
behaviour from /work/shared/notes/physics.md ("Analyses named in the paper").
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from granular import registry
from granular.analyses.base import AnalysisInput
from granular.analyses.faces import FaceContacts, bounded_kde, face_alignment_angles, face_clusters
from granular.analyses.shape import ShapeDescriptors, describe_shape, octahedral_shape_parameter
from granular.analyses.structure import (NematicOrder, RadialDistribution, TranslationalOrder,
                                         nematic_order, radial_distribution, translational_order)
from granular.broadphase.base import perpendicular_widths
from granular.kernels.rotation import quat_to_matrix_np, random_quaternions
from granular.shapes.octahedral import OctahedralFamily
from granular.state import State

SKEWED = np.array([[10.0, 3.0, 1.0], [0.0, 9.0, 2.5], [0.0, 0.0, 11.0]])


def _quat(rot: Rotation) -> np.ndarray:
    x = rot.as_quat()
    return np.concatenate([x[..., 3:], x[..., :3]], axis=-1)


def _input(state, potential=None):
    return AnalysisInput(state=state, potential=potential, pressure=1e-3, deviatoric=np.zeros((3, 3)))


def _sc_lattice(m=6, a=1.0):
    g = np.arange(m)
    s = np.array(list(itertools.product(g, g, g)), dtype=float) / m
    return s, np.eye(3) * m * a


# --------------------------------------------------------------------------- g(r) and T
def test_rdf_ideal_gas_is_one_in_a_skewed_cell():
    rng = np.random.default_rng(1)
    n = 2000
    s = rng.random((n, 3))
    r_max = 0.5 * perpendicular_widths(SKEWED).min()
    out = radial_distribution(s, SKEWED, r_max, bins=30)
    V = abs(np.linalg.det(SKEWED))
    ideal = 0.5 * n * (n - 1) * 4 * np.pi / 3 * np.diff(out["r_edges"] ** 3) / V
    assert out["self_images"] == 0
    # Poisson error of each bin: |g - 1| sqrt(ideal) is O(1)
    z = np.abs(out["g"] - 1.0) * np.sqrt(ideal)
    assert z.max() < 5.0, z
    far = out["r"] > r_max / 3
    assert abs(out["g"][far].mean() - 1.0) < 0.01
    # the total count is N(N-1)/2 × (sphere volume / V) to within ~5 sigma
    total = out["counts"].sum()
    expect = ideal.sum()
    assert abs(total - expect) < 5 * math.sqrt(expect)


def test_rdf_simple_cubic_first_peak_and_coordination():
    s, h = _sc_lattice(6, 1.0)
    w = 1.0 / (19 + 0.5)                                   # bin centre 19 sits exactly on r = 1
    out = radial_distribution(s, h, 48 * w, bins=48)
    first = int(np.flatnonzero(out["counts"])[0])
    assert out["r"][first] == pytest.approx(1.0, abs=1e-12)
    assert out["g"][first - 1] == 0.0 and out["g"][first + 1] == 0.0
    n = len(s)
    shell = 4 * np.pi / 3 * (out["r_edges"][first + 1] ** 3 - out["r_edges"][first] ** 3)
    assert out["g"][first] == pytest.approx(6 * n / 2 / (n * (n - 1) / 2 * shell / 216.0), rel=1e-12)
    assert out["coordination"][first] == pytest.approx(6.0, abs=1e-12)     # 6 nearest neighbours
    nxt = int(np.flatnonzero(out["counts"])[1])
    assert out["r"][nxt] == pytest.approx(math.sqrt(2), abs=w / 2)
    assert out["coordination"][nxt] == pytest.approx(18.0, abs=1e-12)      # + 12 at √2


def test_rdf_same_lattice_in_a_sheared_cell_representation():
    """The same periodic packing described by a skewed cell (h' = h U, U unimodular) has the same g(r),
    also beyond half the (smaller) perpendicular width, where images must be searched."""
    rng = np.random.default_rng(2)
    s, h = _sc_lattice(4, 1.0)
    s = s + rng.normal(scale=0.03, size=s.shape)
    U = np.array([[1, 2, 0], [0, 1, -1], [0, 0, 1]], dtype=float)
    h2 = h @ U
    s2 = s @ np.linalg.inv(U).T
    r_max = 1.9                                           # < 2 = half-width of the cube, > half-width of h2
    assert r_max > 0.5 * perpendicular_widths(h2).min()
    a = radial_distribution(s, h, r_max, bins=40)
    b = radial_distribution(s2, h2, r_max, bins=40)
    np.testing.assert_array_equal(a["counts"], b["counts"])
    np.testing.assert_allclose(a["g"], b["g"], rtol=1e-12)


def _sphere_state(s, h, diameter):
    sphere = registry.create("shapes", {"kind": "sphere", "diameter": diameter})
    return State(h, s, None, np.zeros(len(s), dtype=int), [sphere])


def test_translational_order_ideal_gas_small_crystal_large():
    rng = np.random.default_rng(3)
    gas = _sphere_state(rng.random((2000, 3)), SKEWED, 2.0)       # R_min = 1, r_max = 4 < half width
    t_gas = TranslationalOrder(bins=60).compute(_input(gas))
    assert t_gas["r_min"] == 1.0 and t_gas["integration_upper"] == 4.0
    assert 0.0 <= t_gas["T"] < 0.03
    assert 0.5 < t_gas["T"] / t_gas["T_noise_floor"] < 1.5     # the gas's T is counting noise
    s, h = _sc_lattice(6, 1.0)
    s = s + rng.normal(scale=0.01, size=s.shape)
    crystal = _sphere_state(s, h, 1.0)
    t_xtal = TranslationalOrder().compute(_input(crystal))
    assert t_xtal["T"] > 0.5
    assert t_xtal["T"] > 20 * t_gas["T"]


def test_translational_order_integral():
    r = np.linspace(0.0, 5.0, 501)
    g = 1.0 + np.where(r < 2.0, 0.5, -0.25)               # |g-1| = 0.5 on [1, 2], 0.25 on [2, 4]
    assert translational_order(r, g, 1.0, 4.0) == pytest.approx((0.5 + 0.5) / 3.0, abs=2e-3)


def test_rdf_analysis_units_of_r_min():
    rng = np.random.default_rng(4)
    st = _sphere_state(rng.random((200, 3)), np.eye(3) * 8.0, 1.0)
    out = RadialDistribution(r_max=3.0, bins=30).compute(_input(st))
    assert out["r_max"] == pytest.approx(1.5) and out["r_min"] == 0.5
    out = RadialDistribution(r_max=3.0, units="length", bins=30).compute(_input(st))
    assert out["r_edges"][-1] == pytest.approx(3.0)


# --------------------------------------------------------------------------- S2
def _axes(q):
    return np.transpose(quat_to_matrix_np(q), (0, 2, 1))         # axes[i, a] = R_i e_a


def test_nematic_aligned_cubes_give_one():
    q = np.tile(_quat(Rotation.from_rotvec([0.3, -0.2, 0.9])), (50, 1))
    out = nematic_order(_axes(q))
    assert out["S2"] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(out["lambda_max"], 1.0, atol=1e-12)


def test_nematic_cubic_symmetry_operations_give_one():
    rng = np.random.default_rng(5)
    group = [M for M in (np.diag(sg)[list(p)] for p in itertools.permutations(range(3))
                         for sg in itertools.product((1, -1), repeat=3)) if np.linalg.det(M) > 0]
    assert len(group) == 24
    base = Rotation.from_rotvec([0.7, 0.1, -0.4])
    rots = [base * Rotation.from_matrix(group[k]) for k in rng.integers(0, 24, size=200)]
    q = np.array([_quat(r) for r in rots])
    out = NematicOrder().compute(_input(State(np.eye(3) * 20, rng.random((200, 3)), q,
                                              np.zeros(200, int), [registry.create("shapes", {"kind": "cube"})])))
    assert out["applicable"] and out["n_grains"] == 200
    assert out["S2"] == pytest.approx(1.0, abs=1e-12)


def test_nematic_random_cubes_sorting_bias():
    """Uniformly random cubes, N = 1600: S2 ≈ 0.14, not 0 (director sorting bias, physics.md)."""
    q = random_quaternions(np.random.default_rng(6), 1600)
    out = nematic_order(_axes(q))
    assert 0.08 < out["S2"] < 0.22
    assert np.all(out["lambda_max"] > 0.5) and np.all(out["lambda_max"] < 0.62)


def test_nematic_isotropic_reference_falls_with_n_and_matches_a_random_set():
    from granular.analyses.structure import isotropic_nematic_order

    ref = {n: isotropic_nematic_order(n) for n in (100, 400, 1600)}
    assert ref[100] > ref[400] > ref[1600] > 0.05              # finite-N bias, shrinking
    # an independent random set of the same size lands near the reference
    q = random_quaternions(np.random.default_rng(123), 400)
    assert abs(nematic_order(_axes(q))["S2"] - ref[400]) < 0.05
    # ordered cubes stand far above it
    tilt = Rotation.from_rotvec(0.2 * np.random.default_rng(4).normal(size=(400, 3)))
    assert nematic_order(_axes(_quat(tilt)))["S2"] > ref[400] + 0.5


def test_nematic_invariant_under_global_rotation():
    rng = np.random.default_rng(7)
    # partly ordered: small random tilts about a common frame, plus random cubes
    q = np.concatenate([_quat(Rotation.from_rotvec(0.4 * rng.normal(size=(150, 3)))),
                        random_quaternions(rng, 150)])
    a = nematic_order(_axes(q))
    G = Rotation.from_rotvec([1.1, -0.3, 2.0])
    q2 = _quat(G * Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)))
    b = nematic_order(_axes(q2))
    assert b["S2"] == pytest.approx(a["S2"], abs=1e-10)
    np.testing.assert_allclose(b["lambda_max"], a["lambda_max"], atol=1e-10)
    # directors rotate with the packing (up to sign)
    rot = a["directors"] @ G.as_matrix().T
    np.testing.assert_allclose(np.abs(np.einsum("ak,ak->a", rot, b["directors"])), 1.0, atol=1e-8)
    assert 0.2 < a["S2"] < 1.0


# --------------------------------------------------------------------------- face contacts


def _cube_scene(positions, quats, cell=None, angle=1.0, shape=None):
    shape = shape or registry.create("shapes", {"kind": "cube"})
    pot = registry.create("potentials", {"kind": "overlap-volume"})
    h = np.eye(3) * 10.0 if cell is None else np.asarray(cell, dtype=float)
    pos = np.asarray(positions, dtype=float)
    st = State(h, pos @ np.linalg.inv(h).T, np.asarray(quats, dtype=float), np.zeros(len(pos), int), [shape])
    pot = pot.bind([shape], st.species)
    return FaceContacts(angle_deg=angle).compute(_input(st, pot))


IDENT = [1.0, 0.0, 0.0, 0.0]


def test_face_to_face_cubes():
    out = _cube_scene([[0, 0, 0], [0.3, -0.2, 0.999]], [IDENT, IDENT])
    assert out["n_contacts"] == 1
    assert out["theta_deg"][0] == pytest.approx(0.0, abs=1e-9)
    assert out["n_face_face"] == 1 and out["Z_ff"] == pytest.approx(1.0)
    assert out["largest_cluster"] == 2 and out["cluster_size"].tolist() == [2, 2]
    assert not out["percolates"] and out["max_wrap_rank"] == 0


@pytest.mark.parametrize("axis", ["x", "y"])
def test_tilted_cube_is_face_face_only_at_a_wider_threshold(axis):
    rot = Rotation.from_euler(axis, 2.0, degrees=True)
    hz = 0.5 * np.abs(rot.as_matrix()[2]).sum()             # half height of the tilted cube
    pos = [[0, 0, 0], [0.05, -0.05, 0.5 + hz - 0.01]]
    q = [IDENT, _quat(rot)]
    one = _cube_scene(pos, q, angle=1.0)
    assert one["n_contacts"] == 1
    assert one["theta_deg"][0] == pytest.approx(2.0, abs=1e-9)
    assert one["n_face_face"] == 0 and one["Z_ff"] == 0.0
    three = _cube_scene(pos, q, angle=3.0)
    assert three["n_face_face"] == 1 and three["Z_ff"] == pytest.approx(1.0)


def test_tilted_overhanging_cube_is_not_face_face():
    """B overhangs A in x and is tilted about x: the side faces ±x stay parallel and bound the
    intersection, but they are not the contact faces."""
    rot = Rotation.from_euler("x", 2.0, degrees=True)
    hz = 0.5 * np.abs(rot.as_matrix()[2]).sum()
    out = _cube_scene([[0, 0, 0], [0.6, 0.0, 0.5 + hz - 0.01]], [IDENT, _quat(rot)])
    assert out["n_contacts"] == 1
    assert out["theta_deg"][0] == pytest.approx(2.0, abs=1e-9)


def test_edge_and_corner_on_face():
    rot = Rotation.from_euler("x", 45.0, degrees=True)
    out = _cube_scene([[0, 0, 0], [0.1, 0.1, 0.5 + math.sqrt(0.5) - 0.01]], [IDENT, _quat(rot)])
    assert out["theta_deg"][0] == pytest.approx(45.0, abs=1e-6)
    assert out["n_face_face"] == 0
    corner = Rotation.from_rotvec(np.array([1.0, -1.0, 0.0]) / math.sqrt(2) * math.acos(1 / math.sqrt(3)))
    out = _cube_scene([[0, 0, 0], [0.1, 0.1, 0.5 + math.sqrt(0.75) - 0.01]], [IDENT, _quat(corner)])
    assert out["theta_deg"][0] == pytest.approx(math.degrees(math.acos(1 / math.sqrt(3))), abs=1e-6)


def test_face_face_column_wraps_the_cell():
    """Three cubes stacked face to face along z in a cell of height 3 × 0.99: the column closes on
    its own image, a percolating (rank 1) cluster of 3 with ⟨Z_ff⟩ = 2."""
    h = np.diag([3.0, 3.0, 2.97])
    pos = [[0, 0, 0], [0.02, 0, 0.99], [0, 0.03, 1.98]]
    out = _cube_scene(pos, [IDENT] * 3, cell=h)
    assert out["n_contacts"] == 3 and out["n_face_face"] == 3
    assert out["Z_ff"] == pytest.approx(2.0)
    assert out["n_clusters"] == 1 and out["largest_cluster"] == 3
    assert out["percolates"] and out["largest_wrap_rank"] == 1
    assert out["spans"] and out["cluster_span_directions"][0].tolist() == [False, False, True]


def test_face_alignment_angle_ties():
    na = np.eye(3)[None].repeat(1, 0)
    na = np.concatenate([na, -na], axis=1)                  # cube normals
    c = np.array([[0.0, 0.0, 1.0]])
    theta, fa, fb = face_alignment_angles(na, na, c)
    assert theta[0] == 0.0 and np.allclose(na[0, fa[0]], [0, 0, 1]) and np.allclose(na[0, fb[0]], [0, 0, -1])


def test_bounded_kde_normalized_and_reflected():
    rng = np.random.default_rng(8)
    x = np.abs(rng.normal(scale=3.0, size=4000))          # half-normal: density peaks at the bound 0
    grid, dens, bw, n = bounded_kde(x, 90.0, 901)
    assert n == 4000 and bw == pytest.approx(np.std(x, ddof=1) * 4000 ** -0.2)
    assert np.trapezoid(dens, grid) == pytest.approx(1.0, abs=1e-3)
    true0 = 2.0 / (3.0 * math.sqrt(2 * math.pi))
    assert dens[0] == pytest.approx(true0, rel=0.1)       # no boundary dip at 0
    assert dens[0] >= dens[10]


# --------------------------------------------------------------------------- clusters
def test_chain_wrapping_the_cell_percolates():
    n = 10
    i = np.arange(n)
    j = (i + 1) % n
    shift = np.zeros((n, 3))
    shift[-1] = (1, 0, 0)
    s = np.column_stack([np.arange(n) / n, np.full(n, 0.5), np.full(n, 0.5)])
    out = face_clusters(n, i, j, shift, s, np.eye(3) * 10)
    assert out["cluster_sizes"].tolist() == [10]
    assert out["wrap_rank"].tolist() == [1]
    assert np.abs(out["wrap_vectors"][0, 0]).tolist() == [1, 0, 0]
    assert out["spans"][0]


def test_long_chain_spanning_without_wrapping_does_not_percolate():
    n = 15
    unwrapped = np.column_stack([0.08 * np.arange(n), np.full(n, 0.3), np.full(n, 0.6)])
    s = unwrapped - np.floor(unwrapped)
    k = np.floor(unwrapped).astype(int)
    i, j = np.arange(n - 1), np.arange(1, n)
    shift = k[j] - k[i]                                     # r_j + h n continues the chain
    out = face_clusters(n, i, j, shift, s, SKEWED)
    assert out["cluster_sizes"].tolist() == [15]
    assert out["wrap_rank"].tolist() == [0]
    assert out["span_directions"][0].tolist() == [True, False, False]
    # a closed loop inside the cell (zero net shift) does not wrap either
    loop = face_clusters(4, [0, 1, 2, 3], [1, 2, 3, 0], np.zeros((4, 3)))
    assert loop["wrap_rank"].tolist() == [0] and not loop["spans"][0]


def test_sheet_wraps_in_two_directions_and_network_in_three():
    m = 4
    idx = np.arange(m * m).reshape(m, m)
    i, j, sh = [], [], []
    for x in range(m):
        for y in range(m):
            i += [idx[x, y], idx[x, y]]
            j += [idx[(x + 1) % m, y], idx[x, (y + 1) % m]]
            sh += [[1 if x == m - 1 else 0, 0, 0], [0, 1 if y == m - 1 else 0, 0]]
    # plus isolated grains: sizes still sum to N
    n = m * m + 5
    out = face_clusters(n, i, j, sh)
    assert sorted(out["cluster_sizes"].tolist()) == [1] * 5 + [16]
    assert out["cluster_sizes"].sum() == n
    big = int(np.argmax(out["cluster_sizes"]))
    assert out["wrap_rank"][big] == 2 and out["wrap_rank"].sum() == 2
    assert out["span_directions"][big].tolist() == [True, True, False]
    assert out["grain_cluster_size"].tolist() == [16] * 16 + [1] * 5
    # 3-D: a simple-cubic network wraps in all three directions
    g = np.arange(3)
    cells = np.array(list(itertools.product(g, g, g)))
    lab = {tuple(c): k for k, c in enumerate(cells)}
    i, j, sh = [], [], []
    for c in cells:
        for a in range(3):
            d = c.copy()
            d[a] += 1
            n_img = np.zeros(3)
            n_img[a] = d[a] // 3
            d[a] %= 3
            i.append(lab[tuple(c)])
            j.append(lab[tuple(d)])
            sh.append(n_img)
    assert face_clusters(27, i, j, sh)["wrap_rank"].tolist() == [3]
    # a pair touching twice, once through an image: wraps
    assert face_clusters(2, [0, 0], [1, 1], [[0, 0, 0], [0, 0, 1]])["wrap_rank"].tolist() == [1]


# --------------------------------------------------------------------------- shape descriptors
@pytest.mark.parametrize("s", [0.0, 0.25, 0.5, 0.75, 1.0])
def test_octahedral_shape_parameter_recovered(s):
    shape = OctahedralFamily(s=s)
    d = describe_shape(shape)
    assert d["shape_parameter"] == pytest.approx(s, abs=1e-12)
    assert d["edge_to_face_length_ratio"] == pytest.approx(max(0.0, 2 * s - 1), abs=1e-12)
    # the same geometry as a plain polyhedron: s from the support along <100> and <111>
    plain = registry.create("shapes", {"kind": "polyhedron", "vertices": np.asarray(shape.vertices).tolist()})
    assert octahedral_shape_parameter(plain) == pytest.approx(s, abs=1e-9)


def test_shape_descriptors_cube_sphere_tetrahedron():
    cube = registry.create("shapes", {"kind": "cube"})
    tet = registry.create("shapes", {"kind": "tetrahedron"})
    sph = registry.create("shapes", {"kind": "sphere"})
    st = State(np.eye(3) * 10, np.random.default_rng(0).random((3, 3)),
               np.tile(IDENT, (3, 1)), np.array([0, 1, 2]), [cube, tet, sph])
    out = ShapeDescriptors().compute(_input(st))
    assert out["sphericity"][0] == pytest.approx((math.pi / 6) ** (1 / 3), abs=1e-12)
    assert out["sphericity"][2] == pytest.approx(1.0, abs=1e-12)
    assert out["inradius"][0] == pytest.approx(0.5) and out["circumradius"][0] == pytest.approx(math.sqrt(3) / 2)
    assert out["has_shape_parameter"].tolist() == [True, False, False]
    assert out["shape_parameter_species"].tolist() == [0]
    assert out["shape_parameter"].tolist() == [1.0]
    assert out["edge_to_face_length_ratio"].tolist() == [1.0]


# --------------------------------------------------------------------------- robustness on spheres
ALL = [RadialDistribution, TranslationalOrder, NematicOrder, FaceContacts, ShapeDescriptors]


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_analyses_run_on_a_small_sphere_state(cls):
    """What the plugin contract does: defaults, a dense 8-sphere state in a skewed cell (r_max beyond
    half the cell), numbers only, all finite; not-applicable analyses say so."""
    rng = np.random.default_rng(0)
    pot = registry.create("potentials", {"kind": "harmonic"})
    sph = registry.create("shapes", {"kind": "sphere"})
    n = 8
    L = (n * sph.volume / 0.6) ** (1 / 3)
    a = rng.normal(size=(3, 3))
    st = State(L * (np.eye(3) + 0.05 * (a + a.T)), rng.random((n, 3)), None, np.zeros(n, int), [sph])
    pot = pot.bind([sph], st.species)
    out = cls().compute(_input(st, pot))
    assert isinstance(out, dict) and out
    for k, v in out.items():
        arr = np.asarray(v)
        assert arr.dtype.kind in "biuf", k
        assert np.all(np.isfinite(arr)), k
    if cls in (NematicOrder, FaceContacts):
        assert out["applicable"] is False
    else:
        assert out["applicable"] is True


NAMES = {"rdf": RadialDistribution, "translational-order": TranslationalOrder, "nematic": NematicOrder,
         "face-contacts": FaceContacts, "shape-descriptors": ShapeDescriptors}


@pytest.mark.parametrize("name", sorted(NAMES))
def test_registered_under_entry_point(name):
    if name not in registry.available("analyses"):
        pytest.skip(f"entry point {name!r} not installed yet (pyproject.toml is the lead's)")
    assert registry.load("analyses", name) is NAMES[name]
