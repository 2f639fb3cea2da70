"""granular.export: GSD / extended XYZ export and import, rendering, the CLI commands."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import require
from scipy.spatial.transform import Rotation

from granular import registry
from granular.export.gsd import (box_from_cell, cell_from_box, export_gsd, read_gsd_state,
                                 shapes_from_type_shapes, upper_triangular)
from granular.export.xyz import export_xyz, read_xyz_state
from granular.io.hdf5 import read_state, write_run
from granular.state import State

#: A general (not symmetric, not triangular), mildly skewed, right-handed cell.
SKEWED = np.array([[4.0, 0.6, -0.3],
                   [0.25, 3.6, 0.5],
                   [-0.4, 0.2, 3.9]])


def _mat(q):
    """Rotation matrices of (w, x, y, z) quaternions."""
    return Rotation.from_quat(np.asarray(q, float)[:, [1, 2, 3, 0]]).as_matrix()


def _state(n_tet=16, n_sph=8, cell=SKEWED, seed=0):
    rng = np.random.default_rng(seed)
    shapes = [registry.create("shapes", {"kind": "tetrahedron", "volume": 0.5}),
              registry.create("shapes", {"kind": "sphere", "diameter": 0.8})]
    n = n_tet + n_sph
    species = np.array([0] * n_tet + [1] * n_sph)
    q = Rotation.random(n, random_state=seed).as_quat()[:, [3, 0, 1, 2]]
    q[species == 1] = (1.0, 0.0, 0.0, 0.0)
    frac = rng.random((n, 3)) * 3.0 - 1.0          # unwrapped on purpose
    return State(np.array(cell, float), frac, q, species, shapes)


def _write(path, state, analysis=None):
    write_run(path, spec_json="{}", state=state, history={}, summary={"n_grains": state.n_grains,
              "density": state.density}, provenance={}, stages=[], complete=True, analysis=analysis)
    return path


@pytest.fixture
def skewed_run(tmp_path):
    return _write(tmp_path / "skewed.h5", _state())


def _lattice_residual(d, h):
    """Distance of the rows of ``d`` from the lattice of ``h`` (fractional units)."""
    f = np.linalg.solve(h, np.asarray(d, float).T).T
    return np.abs(f - np.round(f)).max()


def _rotation_between(h_new, h_old):
    """The rotation ``Q`` with ``h_new = Q h_old`` (asserts it is one)."""
    Q = h_new @ np.linalg.inv(h_old)
    assert np.allclose(Q.T @ Q, np.eye(3), atol=1e-10) and np.linalg.det(Q) > 0
    return Q


# --------------------------------------------------------------------------- conventions
def test_upper_triangular_box_convention():
    rng = np.random.default_rng(3)
    for _ in range(20):
        h = np.eye(3) * 3 + rng.normal(scale=0.8, size=(3, 3))
        if np.linalg.det(h) <= 0:
            continue
        R, t = upper_triangular(h)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-13) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(R @ t, h, atol=1e-12)
        assert np.all(np.diag(t) > 0) and np.allclose(np.tril(t, -1), 0.0)
        box, R2, t2 = box_from_cell(h)
        np.testing.assert_allclose(cell_from_box(box), t, atol=1e-12)
        np.testing.assert_allclose(t.T @ t, h.T @ h, atol=1e-12 * np.abs(h).max() ** 2)
    with pytest.raises(ValueError, match="right-handed"):
        upper_triangular(np.diag([1.0, 1.0, -1.0]))


# --------------------------------------------------------------------------- GSD
def test_gsd_box_positions_shapes_orientations(skewed_run, tmp_path):
    gsd_hoomd = require("gsd.hoomd")
    st = read_state(skewed_run).wrapped()
    out = tmp_path / "skewed.gsd"
    res = export_gsd(skewed_run, out)
    with gsd_hoomd.open(str(out), "r") as traj:
        assert len(traj) == 1
        fr = traj[0]
    h = st.cell
    # box: float64 record to 1e-12, float32 box to float32 precision
    t64 = fr.log["granular/box_matrix"]
    scale = np.abs(h).max() ** 2
    np.testing.assert_allclose(t64.T @ t64, h.T @ h, atol=1e-12 * scale)
    t32 = cell_from_box(fr.configuration.box)
    np.testing.assert_allclose(t32.T @ t32, h.T @ h, atol=1e-6 * scale)
    np.testing.assert_allclose(t32, t64, atol=1e-6 * np.abs(h).max())
    R = res["rotation"]
    np.testing.assert_allclose(R @ t64, h, atol=1e-12)
    # positions: R^T r modulo the lattice, shifted by half a box diagonal into HOOMD's
    # origin-centred box
    rot = st.positions @ R - t64 @ np.full(3, 0.5)
    assert _lattice_residual(fr.log["granular/position"] - rot, t64) < 1e-12
    assert _lattice_residual(fr.particles.position - rot, t64) < 1e-5
    frac = np.linalg.solve(t32, fr.particles.position.astype(float).T).T
    assert frac.min() >= -0.5 - 1e-6 and frac.max() < 0.5
    # types and shapes
    assert fr.particles.N == st.n_grains
    np.testing.assert_array_equal(fr.particles.typeid, st.species)
    assert fr.particles.types == ["tetrahedron", "sphere"]
    ts = [json.loads(x) if isinstance(x, str) else x for x in fr.particles.type_shapes]
    assert ts[0]["type"] == "ConvexPolyhedron" and ts[0]["rounding_radius"] == 0
    np.testing.assert_allclose(ts[0]["vertices"], st.shapes[0].species_record()["vertices"], atol=1e-15)
    assert ts[1] == {"type": "Sphere", "diameter": 0.8}
    np.testing.assert_allclose(fr.particles.diameter[st.species == 1], 0.8, rtol=1e-7)
    # orientations (w, x, y, z): each grain's lab-frame vertex set is R^T of granular's
    V = np.asarray(ts[0]["vertices"])
    tet = st.species == 0
    want = np.einsum("ij,njk,vk->nvi", R.T, _mat(st.orientations[tet]), V)
    for q, tol in ((fr.log["granular/orientation"], 1e-12), (fr.particles.orientation, 2e-6)):
        got = np.einsum("nij,vj->nvi", _mat(q[tet]), V)
        np.testing.assert_allclose(got, want, atol=tol * 4)
    np.testing.assert_allclose(fr.particles.orientation[~tet], [[1, 0, 0, 0]] * int((~tet).sum()))
    assert fr.log["granular/density"][0] == pytest.approx(st.density)


def test_gsd_pair_distances_match_granular(skewed_run, tmp_path):
    gsd_hoomd = require("gsd.hoomd")
    from granular.broadphase.celllist import CellList

    st = read_state(skewed_run)
    out = tmp_path / "d.gsd"
    export_gsd(skewed_run, out)
    with gsd_hoomd.open(str(out), "r") as traj:
        fr = traj[0]
    rc = 1.6                     # below half the smallest perpendicular width of SKEWED
    pl = CellList(skin=0.0).pairs(st.fractional, st.cell, np.full(st.n_grains, 0.5 * rc), 0.0)
    x = st.positions
    d = x[pl.j] - x[pl.i] + np.asarray(pl.shift, float) @ st.cell.T
    r_gr = np.sort(np.linalg.norm(d, axis=1))
    r_gr = r_gr[r_gr < rc]
    # brute force over the 27 nearest images in the exported (rotated, float32) frame
    t = cell_from_box(fr.configuration.box)
    p = fr.particles.position.astype(float)
    imgs = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]) @ t.T
    i, j = np.triu_indices(len(p), 1)
    dd = (p[j] - p[i])[:, None, :] + imgs[None]
    r = np.linalg.norm(dd, axis=2).ravel()
    r_gsd = np.sort(r[r < rc])
    assert len(r_gr) == len(r_gsd) > 10
    np.testing.assert_allclose(r_gsd, r_gr, atol=2e-5)


def test_gsd_round_trip(skewed_run, tmp_path):
    require("gsd.hoomd")
    st = read_state(skewed_run)
    out = tmp_path / "rt.gsd"
    export_gsd(skewed_run, out)
    back = read_gsd_state(out)
    assert np.allclose(back.cell, back.cell.T, atol=1e-12)            # symmetric cell
    np.testing.assert_allclose(back.cell.T @ back.cell, st.cell.T @ st.cell, atol=1e-11)
    df = back.fractional - st.fractional
    np.testing.assert_allclose(df - np.round(df), 0.0, atol=1e-12)
    np.testing.assert_array_equal(back.species, st.species)
    assert back.shapes == st.shapes
    Q = _rotation_between(back.cell, st.cell)                            # the global rotation
    tet = st.species == 0
    np.testing.assert_allclose(_mat(back.orientations[tet]), Q @ _mat(st.orientations[tet]), atol=1e-12)
    np.testing.assert_allclose(back.orientations[~tet], [[1, 0, 0, 0]] * int((~tet).sum()))
    assert back.density == pytest.approx(st.density, rel=1e-12)
    # shapes rebuilt from type_shapes alone (files written by HOOMD)
    sh = shapes_from_type_shapes([{"type": "ConvexPolyhedron", "rounding_radius": 0,
                                   "vertices": st.shapes[0].species_record()["vertices"].tolist()},
                                  {"type": "Sphere", "diameter": 0.8}])
    assert sh[0].volume == pytest.approx(0.5, rel=1e-12) and sh[1].diameter == 0.8
    with pytest.raises(ValueError, match="no frame"):
        read_gsd_state(out, frame=5)


def test_gsd_spheres_only(tmp_path):
    require("gsd.hoomd")
    st = _state(n_tet=0, n_sph=10)
    st = State(st.cell, st.fractional, None, np.zeros(10, int), [st.shapes[1]])
    path = _write(tmp_path / "s.h5", st)
    export_gsd(path, tmp_path / "s.gsd")
    back = read_gsd_state(tmp_path / "s.gsd")
    assert back.orientations is None
    np.testing.assert_allclose(back.cell.T @ back.cell, st.cell.T @ st.cell, atol=1e-11)


# --------------------------------------------------------------------------- XYZ
def test_xyz_round_trip(skewed_run, tmp_path):
    st = read_state(skewed_run)
    out = tmp_path / "rt.xyz"
    export_xyz(skewed_run, out)
    lines = out.read_text().splitlines()
    assert lines[0] == str(st.n_grains)
    assert 'pbc="T T T"' in lines[1] and "Properties=species:S:1:pos:R:3:Z:I:1:orientation:R:4" in lines[1]
    lat = np.array(lines[1].split('Lattice="')[1].split('"')[0].split(), float).reshape(3, 3)
    np.testing.assert_allclose(lat, st.cell.T, atol=1e-15)          # rows = lattice vectors
    back = read_xyz_state(out)
    np.testing.assert_allclose(back.cell.T @ back.cell, st.cell.T @ st.cell, atol=1e-11)
    df = back.fractional - st.fractional
    np.testing.assert_allclose(df - np.round(df), 0.0, atol=1e-12)
    np.testing.assert_array_equal(back.species, st.species)
    assert back.shapes == st.shapes
    Q = _rotation_between(back.cell, st.cell)
    tet = st.species == 0
    np.testing.assert_allclose(_mat(back.orientations[tet]), Q @ _mat(st.orientations[tet]), atol=1e-12)
    # shapes given by name instead of the file's record
    by_name = read_xyz_state(out, shapes={"tetrahedron": st.shapes[0], "sphere": st.shapes[1]})
    np.testing.assert_array_equal(by_name.species, st.species)


def test_xyz_reads_in_ase(skewed_run, tmp_path):
    ase_io = require("ase.io")
    st = read_state(skewed_run).wrapped()
    out = tmp_path / "a.xyz"
    export_xyz(skewed_run, out)
    atoms = ase_io.read(str(out))
    np.testing.assert_allclose(np.asarray(atoms.cell), st.cell.T, atol=1e-14)
    np.testing.assert_allclose(atoms.get_positions(), st.positions, atol=1e-12)
    assert list(atoms.pbc) == [True, True, True]
    np.testing.assert_array_equal(atoms.numbers, st.species + 1)
    q = atoms.arrays["orientation"]                                     # (x, y, z, w)
    np.testing.assert_allclose(q[:, [3, 0, 1, 2]], st.orientations, atol=1e-15)


# --------------------------------------------------------------------------- freud
def test_freud_rdf_agrees_with_granular(tmp_path):
    require("gsd.hoomd")
    freud = require("freud")
    import gsd.hoomd

    from granular.analyses.base import AnalysisInput
    from granular.analyses.structure import RadialDistribution

    cell = np.array([[7.0, 0.5, 0.3], [0.2, 7.5, -0.4], [0.1, 0.3, 7.2]])
    st = _state(n_tet=0, n_sph=300, cell=cell, seed=5)
    st = State(st.cell, st.fractional, None, np.zeros(300, int), [st.shapes[1]])
    path = _write(tmp_path / "rdf.h5", st)
    export_gsd(path, tmp_path / "rdf.gsd")
    with gsd.hoomd.open(str(tmp_path / "rdf.gsd"), "r") as traj:
        fr = traj[0]
    r_max, bins = 3.0, 30
    ours = RadialDistribution(r_max=r_max, units="length", bins=bins).compute(
        AnalysisInput(read_state(path), None, 0.0, np.zeros((3, 3))))
    box = freud.box.Box.from_box(fr.configuration.box)
    rdf = freud.density.RDF(bins=bins, r_max=r_max, normalization_mode="finite_size")
    rdf.compute(system=(box, fr.particles.position))
    np.testing.assert_allclose(rdf.bin_centers, ours["r"], atol=1e-6)
    # same pairs: freud counts ordered pairs; float32 positions may move a pair across an edge
    assert np.abs(rdf.bin_counts - 2 * ours["counts"]).sum() <= 4
    ideal = np.where(ours["g"] > 0, ours["counts"] / np.where(ours["g"] > 0, ours["g"], 1), np.inf)
    sigma = np.sqrt(np.maximum(ours["g"], 1.0) / ideal)                 # Poisson error of g
    assert np.all(np.abs(rdf.rdf - ours["g"]) <= 3 * sigma + 1e-6)


# --------------------------------------------------------------------------- render
def test_render_png(tmp_path):
    require("matplotlib")
    from granular.export.render import render_run

    st = _state(n_tet=12, n_sph=6)
    z = np.arange(st.n_grains, dtype=float)
    path = _write(tmp_path / "r.h5", st, analysis={"face-contacts": {
        "z_ff": z, "cluster_label": (np.arange(st.n_grains) % 3).astype(np.int64),
        "cluster_size": np.array([1, 2, 2, 3, 3, 3, 7, 7, 7, 7, 7, 7, 7, 60, 60, 60, 60, 60], np.int64)}})
    for color in ("species", "cluster", "cluster-size", "face-contacts/z_ff", "z_ff"):
        out = tmp_path / f"pic-{color.replace('/', '_')}.png"
        res = render_run(path, out, color=color, size=4, dpi=60)
        data = out.read_bytes()
        assert len(data) > 0 and data[:8] == b"\x89PNG\r\n\x1a\n"
        assert res["n_faces"] == 12 * 4
    with pytest.raises(ValueError, match="per-grain"):
        render_run(path, tmp_path / "x.png", color="nonsense")
    from granular.export.render import size_classes

    assert size_classes([1, 2, 3, 5, 6, 10, 11, 50, 51, 1000]).tolist() == [0, 1, 2, 2, 3, 3, 4, 4, 5, 5]


# --------------------------------------------------------------------------- CLI
def test_cli_export_render_on_a_real_run(tmp_path, capsys):
    import granular
    from granular.cli import main

    run = tmp_path / "tet16.h5"
    spec = {"seed": 3, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 16}],
            "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-6, "stress": 1e-6}}
    granular.run(spec, out=run)
    st = read_state(run)
    assert main(["export", str(run), "--format", "xyz", "--out", str(tmp_path / "t.xyz")]) == 0
    back = read_xyz_state(tmp_path / "t.xyz")
    np.testing.assert_allclose(back.cell, st.cell, atol=1e-12)           # already symmetric
    np.testing.assert_allclose(back.fractional, st.wrapped().fractional, atol=1e-12)
    assert main(["export", str(tmp_path / "missing.h5"), "--format", "xyz"]) == 2
    assert main(["export", str(run)]) == 2                                # no format, no suffix
    if _has("gsd"):
        assert main(["export", str(run), "--out", str(tmp_path / "t.gsd")]) == 0
        g = read_gsd_state(tmp_path / "t.gsd")
        np.testing.assert_allclose(g.cell, st.cell, atol=1e-12)
        np.testing.assert_allclose(_mat(g.orientations), _mat(st.orientations), atol=1e-12)
    if _has("matplotlib"):
        assert main(["render", str(run), "--out", str(tmp_path / "t.png"), "--dpi", "50"]) == 0
        assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
        # the face-contacts analysis the colour needs is computed and stored (issue 16)
        assert main(["render", str(run), "--out", str(tmp_path / "c.png"), "--color", "cluster"]) == 0
        import h5py

        with h5py.File(run, "r") as f:
            assert "analysis/face-contacts/cluster_label" in f
        assert main(["render", str(run), "--out", str(tmp_path / "d.png"), "--color", "no-such-data"]) == 2


def _has(mod):
    try:
        __import__(mod)
        return True
    except ImportError:
        return False


def test_cli_module_import_is_cheap():
    code = ("import sys, granular.export.cli as c; "
            "bad = [m for m in ('gsd', 'matplotlib', 'numpy', 'h5py') if m in sys.modules]; "
            "assert not bad, bad; assert callable(c.register)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.parametrize("fmt", ["gsd", "xyz"])
def test_run_starts_from_an_exported_packing(tmp_path, fmt):
    """A packing exported to GSD / extended XYZ starts a new run (initial kind 'file')."""
    require("gsd") if fmt == "gsd" else None
    import granular

    base = {"seed": 5, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 12}],
            "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-6, "stress": 1e-6}}
    first = tmp_path / "first.h5"
    r1 = granular.run(base, out=first)
    assert r1.summary["converged"]
    exported = tmp_path / f"first.{fmt}"
    (export_gsd if fmt == "gsd" else export_xyz)(first, exported)
    r2 = granular.run(dict(base, initial={"kind": "file", "path": str(exported), "format": fmt}))
    assert r2.summary["converged"]
    # it started jammed: far fewer iterations than from the dilute start, same density
    assert r2.summary["iterations"] < r1.summary["iterations"] / 5
    assert abs(r2.summary["density"] - r1.summary["density"]) < 1e-4


def test_protocol_path_exports_as_frames(tmp_path):
    """A pressure ladder exports one frame per stage (GSD and extended XYZ)."""
    import granular
    from granular.export.gsd import stage_states
    from granular.export.xyz import export_xyz

    run = tmp_path / "ladder.h5"
    spec = {"seed": 3, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 12}],
            "stress": {"pressure": 1e-3}, "protocol": {"kind": "pressure-ladder", "steps": 2, "fit_points": 3},
            "convergence": {"force": 1e-6, "stress": 1e-6}}
    r = granular.run(spec, out=run)
    states = stage_states(run)
    assert len(states) == len(r.stages) == 3
    # the last stage is the final state; densities follow the stage summaries
    np.testing.assert_array_equal(states[-1].fractional, read_state(run).fractional)
    for st, summ in zip(states, r.stages):
        assert st.density == pytest.approx(summ["density"], rel=1e-12)
    res = export_xyz(run, tmp_path / "ladder.xyz", frames="stages")
    assert res["frames"] == 3
    assert (tmp_path / "ladder.xyz").read_text().count("Lattice=") == 3
    if _has("gsd"):
        import gsd.hoomd

        export_gsd(run, tmp_path / "ladder.gsd", frames="stages")
        with gsd.hoomd.open(str(tmp_path / "ladder.gsd")) as traj:
            assert len(traj) == 3
            assert [int(f.configuration.step) for f in traj] == [0, 1, 2]
