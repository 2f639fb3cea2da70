"""An exported GSD file opened with OVITO's own Python module (``ovito`` on PyPI).

OVITO is not in the ``test`` extra (with PySide6 it is about 500 MB); without it these
tests are skipped.  To run them::

    .venv/bin/pip install -e '.[ovito]'
    .venv/bin/python -m pytest -m ovito tests/test_ovito.py

They check what a user sees in OVITO: the particle count, the cell volume, every grain's
orientation (as the rotation of its body frame) and position, each type's shape mesh
(the species' polyhedron), and the recipe of ``docs/export.md`` that colours the grains
by a per-grain dataset of the run file.
"""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from conftest import require

require("gsd")
pytest.importorskip("ovito")

import granular  # noqa: E402
from granular.export.gsd import export_gsd, type_names  # noqa: E402
from granular.io.hdf5 import read_state  # noqa: E402
from granular.kernels.rotation import quat_to_matrix_np  # noqa: E402

pytestmark = pytest.mark.ovito


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("ovito")
    spec = {"seed": 2, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 5},
                                  {"shape": {"kind": "cube", "volume": 2.0}, "count": 4}],
            "stress": {"pressure": 1e-2}, "convergence": {"force": 1e-5, "stress": 1e-5},
            "analyses": [{"kind": "face-contacts"}]}
    run = d / "run.h5"
    granular.run(spec, out=run)
    export_gsd(run, d / "run.gsd")
    return run, d / "run.gsd"


def _ovito_data(path):
    from ovito.io import import_file

    return import_file(str(path)).compute()


def _rotation(path):
    import gsd.hoomd

    with gsd.hoomd.open(str(path), "r") as f:
        return np.asarray(f[0].log["granular/rotation"], dtype=float).reshape(3, 3)


def test_count_cell_and_types(exported):
    run, gsd_path = exported
    state = read_state(run)
    data = _ovito_data(gsd_path)
    assert data.particles.count == state.n_grains == 9
    cell = np.asarray(data.cell[...])[:, :3]               # columns: the three cell vectors
    assert abs(np.linalg.det(cell)) == pytest.approx(state.volume, rel=1e-6)
    # the same metric as granular's cell (GSD's box is granular's seen from a rotated frame)
    assert cell.T @ cell == pytest.approx(state.cell.T @ state.cell, rel=1e-6, abs=1e-6)
    names = [t.name for t in data.particles.particle_types.types]
    assert names == type_names(state.shapes)
    ptype = np.asarray(data.particles["Particle Type"][...])
    ids = {t.id: k for k, t in enumerate(data.particles.particle_types.types)}
    assert np.array_equal([ids[int(p)] for p in ptype], state.species)


def test_orientations_and_positions(exported):
    run, gsd_path = exported
    state = read_state(run)
    data = _ovito_data(gsd_path)
    R = _rotation(gsd_path)                                 # v_granular = R v_gsd
    q = np.asarray(data.particles["Orientation"][...], dtype=float)   # OVITO's order (x, y, z, w)
    assert q.shape == (9, 4)
    m_ovito = quat_to_matrix_np(q[:, [3, 0, 1, 2]])
    m_granular = quat_to_matrix_np(state.orientations)
    # each grain's body frame in OVITO is granular's, seen from the exported frame
    assert np.einsum("ji,njk->nik", R, m_granular) == pytest.approx(m_ovito, abs=2e-6)
    # positions: the same fractional coordinates, up to a lattice vector
    cell = np.asarray(data.cell[...])
    s = np.linalg.solve(cell[:, :3], (np.asarray(data.particles["Position"][...]) - cell[:, 3]).T).T
    ds = s - state.fractional
    assert np.abs(ds - np.round(ds)).max() < 1e-6


def _mesh_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_shape_meshes(exported):
    run, gsd_path = exported
    state = read_state(run)
    data = _ovito_data(gsd_path)
    for k, t in enumerate(data.particles.particle_types.types):
        shape = state.shapes[k]
        mesh = t.mesh
        assert mesh is not None, t.name
        v = np.asarray(mesh.get_vertices(), dtype=float)
        f = np.asarray(mesh.get_faces(), dtype=np.int64)
        ours = np.asarray(shape.vertices)
        assert len(v) == len(ours)
        # every mesh vertex is a vertex of the species' polyhedron (and the reverse)
        dist = np.linalg.norm(v[:, None, :] - ours[None, :, :], axis=2)
        assert dist.min(axis=1).max() < 1e-6 and dist.min(axis=0).max() < 1e-6
        assert len(f) == 2 * len(v) - 4                      # a closed triangulated convex surface
        assert abs(_mesh_volume(v, f)) == pytest.approx(shape.volume, rel=1e-6)


def test_colour_by_a_per_grain_dataset(exported):
    """The recipe of docs/export.md: a run file's dataset as a particle property, colour-coded."""
    from ovito.io import import_file
    from ovito.modifiers import ColorCodingModifier

    run, gsd_path = exported
    with h5py.File(run, "r") as f:
        g = f["analysis/face-contacts"]
        assert g["z_ff"].shape == (9,)
        # a per-grain number that varies in this small packing: each grain's contacts
        z_ff = np.bincount(np.r_[g["contact_i"][()], g["contact_j"][()]], minlength=9)
    assert len(set(z_ff.tolist())) >= 2
    pipeline = import_file(str(gsd_path))

    def add_z_ff(frame, data):
        data.particles_.create_property("z_ff", data=z_ff)

    pipeline.modifiers.append(add_z_ff)
    pipeline.modifiers.append(ColorCodingModifier(property="z_ff", start_value=0.0,
                                                  end_value=float(max(1, z_ff.max()))))
    data = pipeline.compute()
    assert np.array_equal(np.asarray(data.particles["z_ff"][...]), z_ff)
    colour = np.asarray(data.particles["Color"][...])
    assert colour.shape == (9, 3)
    for a in range(9):                                        # the same value, the same colour
        for b in range(9):
            if z_ff[a] == z_ff[b]:
                assert np.array_equal(colour[a], colour[b])
            else:
                assert not np.array_equal(colour[a], colour[b])
