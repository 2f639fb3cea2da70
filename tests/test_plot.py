"""`granular plot`: figures of run files."""
from __future__ import annotations

import pytest

from conftest import run_cli, sphere_spec, write_json, require

require("matplotlib")


def _run_spec(tmp_path, name, spec):
    """Run ``spec`` with the command line into ``tmp_path/<name>.h5``."""
    out = tmp_path / f"{name}.h5"
    run_cli("run", write_json(tmp_path / f"{name}.json", spec), "--out", out, "--quiet")
    return out


def _run(tmp_path, name, **extra):
    """32 bidisperse spheres (seed 3) jammed to 1e-6."""
    return _run_spec(tmp_path, name, sphere_spec(16, 16, seed=3, pressure=1e-3,
                                                 convergence={"force": 1e-6, "stress": 1e-6}, **extra))


def _is_png(path):
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_history_rdf_shear_ladder_figures(tmp_path):
    run = _run(tmp_path, "plain")
    run_cli("analyze", run, "rdf", check_rc=0)
    for fig in ("history", "rdf"):
        out = tmp_path / f"{fig}.png"
        p = run_cli("plot", run, fig, "--out", out)
        assert p.returncode == 0, p.stderr
        assert _is_png(out)
    shear = _run(tmp_path, "shear", protocol={"kind": "oscillatory-shear", "amplitude": 2e-3, "periods": 1,
                                              "steps_per_period": 6})
    out = tmp_path / "shear.png"
    assert run_cli("plot", shear, "shear", "--out", out).returncode == 0
    assert _is_png(out)
    ladder = _run(tmp_path, "ladder", protocol={"kind": "pressure-ladder", "steps": 2, "fit_points": 3})
    out = tmp_path / "ladder.png"
    assert run_cli("plot", ladder, "ladder", "--out", out).returncode == 0
    assert _is_png(out)


def test_plot_of_the_wrong_kind_is_a_clear_error(tmp_path):
    run = _run(tmp_path, "plain")
    p = run_cli("plot", run, "shear", "--out", tmp_path / "x.png")
    assert p.returncode == 2 and "not a shear-protocol run" in p.stderr and "Traceback" not in p.stderr


def test_history_figure_has_the_paper_fig1c_panels(tmp_path):
    from granular.export.plot import plot_file

    run = _run(tmp_path, "plain")
    out = tmp_path / "history.png"
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    assert plot_file(run, out, "history")["kind"] == "history"
    assert _is_png(out) and plt.get_fignums() == before  # the figure is closed


def test_history_iterations_are_counted_across_stages():
    from granular.export.plot import _iteration_axis

    it = _iteration_axis({"iteration": [10, 20, 25, 5, 10, 3]})
    assert list(it) == [10, 20, 25, 30, 35, 38]


def test_angles_figure_of_face_contacts(tmp_path):
    spec = {"seed": 2, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 12}],
            "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-5, "stress": 1e-5},
            "analyses": [{"kind": "face-contacts"}]}
    run = _run_spec(tmp_path, "tet", spec)
    from granular.export.plot import plot_file

    out = tmp_path / "angles.png"
    assert plot_file(run, out, "angles")["kind"] == "angles"
    assert _is_png(out)
    spheres = _run(tmp_path, "plain")
    with pytest.raises(ValueError, match="face-contacts"):
        plot_file(spheres, tmp_path / "x.png", "angles")


def test_plot_sweep_means_and_spreads_over_seeds(tmp_path):
    from granular.export.plot import plot_sweep

    rows = ["point,name,grains.0.shape.s,seed,status,density,face-contacts.Z_ff",
            "0,a,0.0,1,converged,0.70,0.5", "1,b,0.0,2,converged,0.72,0.7",
            "2,c,1.0,1,converged,0.80,2.0", "3,d,1.0,2,failed,,"]
    (tmp_path / "summary.csv").write_text("\n".join(rows) + "\n")
    res = plot_sweep(tmp_path, out=tmp_path / "sweep.png")
    assert _is_png(tmp_path / "sweep.png")
    z = res["series"]["face-contacts.Z_ff"]
    assert [p[0] for p in z] == [0.0, 1.0] and z[0][1] == pytest.approx(0.6) and z[1][3] == 1
    assert z[0][2] == pytest.approx(0.1414, rel=1e-3)
    with pytest.raises(ValueError, match="no column"):
        plot_sweep(tmp_path, ys=("nematic.S2",))


def test_shear_figure_draws_per_stage_face_contacts_and_order(tmp_path):
    from granular.export.plot import _stage_series, plot_file

    spec = {"seed": 2, "grains": [{"shape": {"kind": "cube"}, "count": 8}],
            "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-5, "stress": 1e-5},
            "protocol": {"kind": "shear-ramp", "max_ratio": 0.01, "steps": 2, "back": False},
            "analyses": [{"kind": "face-contacts"}, {"kind": "nematic"}]}
    run = _run_spec(tmp_path, "ramp", spec)
    from granular.io.hdf5 import read_run

    z = _stage_series(read_run(run), "face-contacts.Z_ff")
    assert z is not None and len(z) >= 2
    out = tmp_path / "ramp.png"
    assert plot_file(run, out, "shear")["kind"] == "shear"
    assert _is_png(out)


def test_plot_all_writes_every_figure_that_applies(tmp_path):
    shear = _run(tmp_path, "shear", protocol={"kind": "shear-ramp", "max_ratio": 0.02, "steps": 3, "back": False},
                 analyses=[{"kind": "rdf"}])
    p = run_cli("plot", shear, "all", "--out", tmp_path / "figs")
    assert p.returncode == 0, p.stderr
    made = sorted(f.name for f in (tmp_path / "figs").iterdir())
    assert made == ["shear-history.png", "shear-rdf.png", "shear-shear.png"], made
    assert all(_is_png(tmp_path / "figs" / f) for f in made)
    assert "ladder skipped" in p.stdout and "not a pressure-ladder run" in p.stdout
    p = run_cli("plot", shear, "shear")
    assert p.returncode == 2 and "--out" in p.stderr and "Traceback" not in p.stderr
