"""``granular analyze RUN.h5`` without names, and ``render``/``plot`` computing the analysis
they draw when the run file lacks it (issue 16)."""
from __future__ import annotations

import shutil

import h5py
import pytest

import granular
from granular import registry
from granular.analyses.base import APPLIES_TO, COSTS, Analysis
from granular.analyze import analyze_file, default_entries
from granular.spec import RunSpec

from conftest import run_cli, sphere_spec, require

CHEAP_FOR_POLYHEDRA = {"contacts", "stress", "rdf", "translational-order", "nematic", "face-contacts",
                       "shape-descriptors"}
POLYHEDRA_ONLY = {"face-contacts", "nematic"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two finished run files whose specs list no analyses: 8 tetrahedra, 16 spheres."""
    d = tmp_path_factory.mktemp("runs")
    cubes = {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 8}], "stress": {"pressure": 1e-2},
             "convergence": {"force": 1e-5, "stress": 1e-5}}
    granular.run(cubes, out=d / "cubes.h5")
    granular.run(sphere_spec(8, 8, convergence={"force": 1e-6, "stress": 1e-6}), out=d / "spheres.h5")
    return d


def _copy(runs, name, tmp_path):
    return shutil.copy(runs / name, tmp_path / name)


def _stored(path) -> set[str]:
    with h5py.File(path, "r") as f:
        return set(f["analysis"]) if "analysis" in f else set()


def test_every_registered_analysis_declares_cost_and_grains():
    for name in registry.available("analyses"):
        cls = registry.load("analyses", name)
        assert issubclass(cls, Analysis)
        assert cls.cost in COSTS and cls.applies_to in APPLIES_TO, name
    for name in CHEAP_FOR_POLYHEDRA:
        assert registry.load("analyses", name).cost == "cheap", name


def test_default_entries_by_grains():
    cube = RunSpec.from_data({"seed": 1, "grains": [{"shape": {"kind": "cube"}, "count": 2}], "stress": {"pressure": 1e-3}})
    sph = RunSpec.from_data(sphere_spec(1, 1))
    poly = {e["kind"] for e in default_entries([], cube.shapes)}
    round_ = {e["kind"] for e in default_entries([], sph.shapes)}
    assert CHEAP_FOR_POLYHEDRA <= poly
    assert (CHEAP_FOR_POLYHEDRA - POLYHEDRA_ONLY) <= round_ and not (POLYHEDRA_ONLY & round_)
    for kinds in (poly, round_):
        assert all(registry.load("analyses", k).cost == "cheap" for k in kinds)
    # the spec's own entries come first, with their parameters, and are not repeated
    listed = [{"kind": "rdf", "r_max": 2.0, "units": "r_min", "bins": 10, "r_min": None}]
    got = default_entries(listed, cube.shapes)
    assert got[0] == listed[0] and [e["kind"] for e in got].count("rdf") == 1


class _Costly(Analysis):
    """A stand-in for a Hessian: never run unless named."""

    def compute(self, data):
        raise AssertionError("a costly analysis ran without being named")


class _CheapNeedsParams(Analysis):
    from granular._plugin import Parameters as _P

    class Params(_P):
        level: int

    cost = "cheap"

    def compute(self, data):
        raise AssertionError("an analysis that needs parameters ran without them")


def test_analyze_without_names_runs_the_cheap_applicable_ones(runs, tmp_path):
    path = _copy(runs, "cubes.h5", tmp_path)
    assert not _stored(path) & CHEAP_FOR_POLYHEDRA
    registry.register("analyses", "test-costly", _Costly)
    registry.register("analyses", "test-needs-params", _CheapNeedsParams)
    try:
        results = analyze_file(path)             # refused before: "the stored spec lists no analyses"
    finally:
        registry.unregister("analyses", "test-costly")
        registry.unregister("analyses", "test-needs-params")
    assert CHEAP_FOR_POLYHEDRA <= set(results) and CHEAP_FOR_POLYHEDRA <= _stored(path)
    assert "test-costly" not in results and "test-needs-params" not in results
    assert results["face-contacts"]["applicable"] and results["contacts"]["n_contacts"] > 0


def test_analyze_cli_without_names_on_spheres(runs, tmp_path):
    path = _copy(runs, "spheres.h5", tmp_path)
    proc = run_cli("analyze", path, check_rc=0)
    stored = _stored(path)
    assert {"contacts", "stress", "rdf"} <= stored and not (POLYHEDRA_ONLY & stored)
    assert "stored under /analysis" in proc.stdout


def test_render_computes_the_missing_face_contacts(runs, tmp_path, capsys):
    require("matplotlib")
    from granular.export.render import render_run

    path = _copy(runs, "cubes.h5", tmp_path)
    assert "face-contacts" not in _stored(path)
    res = render_run(path, tmp_path / "pic.png", color="cluster-size", dpi=40, size=3)
    assert res["n_grains"] == 8 and (tmp_path / "pic.png").stat().st_size > 0
    err = capsys.readouterr().err
    assert "no /analysis/face-contacts; computing it" in err
    assert "face-contacts" in _stored(path)
    with h5py.File(path, "r") as f:               # the run itself is intact
        assert f.attrs["complete"] and "state" in f
    render_run(path, tmp_path / "pic2.png", color="face-contacts/z_ff", dpi=40, size=3)
    assert "computing" not in capsys.readouterr().err   # stored now: not computed again
    with h5py.File(path, "r") as f:               # z_ff per grain: its mean is Z_ff
        z = f["analysis/face-contacts/z_ff"][()]
        assert z.shape == (8,) and z.mean() == pytest.approx(f["analysis/face-contacts"].attrs["Z_ff"])


def test_plot_computes_the_missing_rdf_and_angles(runs, tmp_path, capsys):
    require("matplotlib")
    from granular.export.plot import plot_all, plot_file

    path = _copy(runs, "cubes.h5", tmp_path)
    plot_file(path, tmp_path / "rdf.png", kind="rdf")
    assert "no /analysis/rdf; computing it" in capsys.readouterr().err
    assert "rdf" in _stored(path)
    made = {r["kind"]: r for r in plot_all(path, tmp_path / "figs")}
    assert made["angles"]["out"] and made["rdf"]["out"]
    assert "face-contacts" in _stored(path)


def test_plot_angles_of_spheres_still_refused(runs, tmp_path):
    require("matplotlib")
    from granular.export.plot import plot_file

    path = _copy(runs, "spheres.h5", tmp_path)
    with pytest.raises(ValueError, match="polyhedra only"):
        plot_file(path, tmp_path / "a.png", kind="angles")
    assert "face-contacts" not in _stored(path)      # nothing stored that does not apply
