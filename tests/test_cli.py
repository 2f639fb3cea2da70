"""The command line, run as a user would (subprocess): validate, run, plugins, schema.

Exit codes: 0 success, 1 finished without converging, 2 bad input (one line per
problem, naming the file and field, no traceback)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from granular.results import SUMMARY_KEYS
from granular.results import HISTORY_COLUMNS

from conftest import EXAMPLES, last_json_line, run_cli, sphere_spec, write_json

EXAMPLE_FILES = sorted(EXAMPLES.glob("*.json"))


def _no_traceback(proc):
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr


# --------------------------------------------------------------------------- validate
@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=lambda p: p.name)
def test_validate_examples(path):
    proc = run_cli("validate", path, check_rc=0, timeout=120)
    assert str(path) in proc.stdout and "valid" in proc.stdout
    _no_traceback(proc)


def test_validate_print_fills_defaults():
    proc = run_cli("validate", "--print", EXAMPLES / "spheres_small.json", check_rc=0, timeout=120)
    text = proc.stdout[proc.stdout.index("{"):]
    spec = json.loads(text)
    assert spec["cell"]["kind"] == "variable" and spec["potential"]["kind"] == "harmonic"
    assert "skin" in spec["broad_phase"]


BAD_SPECS = {
    "negative count": (lambda d: d["grains"][0].update(count=-2), ["grains.0.count"]),
    "three problems": (lambda d: (d["grains"][1].update(count=0), d["stress"].update(pressure=-1.0),
                                  d.update(colour="red")), ["grains.1.count", "stress.pressure", "colour"]),
    "unknown shape": (lambda d: d["grains"][0].update(shape={"kind": "blob"}), ["grains.0.shape"]),
    "unknown plugin field": (lambda d: d.update(cell={"kind": "variable", "stiff": 1}), ["cell"]),
    "non-traceless deviatoric": (lambda d: d["stress"].update(deviatoric=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
                                 ["stress.deviatoric"]),
    "wrong type": (lambda d: d.update(seed="one"), ["seed"]),
}


@pytest.mark.parametrize("name", list(BAD_SPECS))
def test_validate_bad_spec(tmp_path, name):
    fn, fields = BAD_SPECS[name]
    data = sphere_spec(4, 4)
    fn(data)
    path = write_json(tmp_path / "bad.json", data)
    proc = run_cli("validate", path, check_rc=2, timeout=120)
    _no_traceback(proc)
    lines = proc.stderr.strip().splitlines()
    assert str(path) in lines[0]
    assert len(lines) == 1 + len(fields), proc.stderr          # a header and one line per problem
    for f in fields:
        assert sum(ln.strip().startswith(f + ":") for ln in lines[1:]) == 1, (f, proc.stderr)
    assert proc.stdout == ""


def test_validate_not_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"seed": 1,')
    proc = run_cli("validate", path, check_rc=2, timeout=120)
    _no_traceback(proc)
    assert str(path) in proc.stderr and "JSON" in proc.stderr


@pytest.mark.parametrize("command", ["validate", "run"])
def test_missing_spec_file(tmp_path, command):
    path = tmp_path / "does-not-exist.json"
    proc = run_cli(command, path, check_rc=2, timeout=120)
    _no_traceback(proc)
    assert str(path) in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_arguments_exit_2():
    proc = run_cli("run", "--no-such-flag", check_rc=2, timeout=120)
    _no_traceback(proc)


# --------------------------------------------------------------------------- run
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli-run")
    out = folder / "run.h5"
    proc = run_cli("run", EXAMPLES / "spheres_small.json", "--json", "--quiet", "--out", out, timeout=300)
    return proc, out, folder


def test_run_json_summary(small_run):
    proc, out, _ = small_run
    assert proc.returncode == 0, proc.stderr
    s = last_json_line(proc.stdout)
    for key in SUMMARY_KEYS:
        assert key in s, key
    assert s["converged"] is True
    assert abs(s["pressure_ratio"] - 1) <= 1e-6
    assert 0 <= s["max_shear_ratio"] <= 1e-6
    assert s["n_grains"] == 64
    assert s["pressure_ext"] == pytest.approx(1e-3, rel=1e-15)
    assert 0 < s["density"] < 1
    assert s["iterations"] > 0 and s["evaluations"] >= s["iterations"]
    assert s["wall_time_s"] > 0


def test_run_quiet_is_quiet(small_run):
    proc, _, _ = small_run
    assert proc.returncode == 0
    assert proc.stderr == ""
    # --json --quiet: stdout is exactly the one JSON line
    assert len(proc.stdout.strip().splitlines()) == 1


def test_run_file_schema(small_run):
    import h5py

    proc, out, folder = small_run
    assert proc.returncode == 0
    s = last_json_line(proc.stdout)
    # atomic writes leave no temporary or probe files behind
    assert sorted(p.name for p in folder.iterdir()) == ["run.h5"]
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "granular-run" and int(f.attrs["format_version"]) == 1
        assert bool(f.attrs["complete"]) is True
        spec = json.loads(f.attrs["spec"])
        assert spec["grains"][0]["count"] == 32 and spec["seed"] == 3
        prov = json.loads(f.attrs["provenance"])
        assert "granular" in prov and "numpy" in prov and "plugins" in prov
        assert prov["plugins"]["shapes/sphere"]["distribution"] == "granular"
        for key in SUMMARY_KEYS:
            assert key in f.attrs, key
        assert f.attrs["n_grains"] == s["n_grains"] and f.attrs["iterations"] == s["iterations"]
        assert f.attrs["density"] == pytest.approx(s["density"], rel=1e-15)
        cell = f["state/cell"][()]
        pos = f["state/positions"][()]
        frac = f["state/fractional"][()]
        species = f["state/species"][()]
        assert cell.shape == (3, 3) and cell.dtype == np.float64
        assert pos.shape == (64, 3) and frac.shape == (64, 3)
        assert species.shape == (64,) and species.dtype.kind == "i"
        assert np.array_equal(np.bincount(species), [32, 32])
        wrapped = frac - np.floor(frac)
        np.testing.assert_allclose(pos, wrapped @ cell.T, rtol=0, atol=1e-12 * np.abs(cell).max())
        assert np.all((pos @ np.linalg.inv(cell).T > -1e-12) & (pos @ np.linalg.inv(cell).T < 1 + 1e-12))
        assert "orientations" not in f["state"]
        assert f["species/0"].attrs["kind"] == "sphere" and f["species/1"].attrs["kind"] == "sphere"
        assert float(f["species/1"].attrs["diameter"]) == 1.4
        assert json.loads(f["species/0"].attrs["spec"]) == {"kind": "sphere", "diameter": 1.0}
        assert set(f["history"]) == set(HISTORY_COLUMNS)
        lengths = {len(f["history"][c]) for c in HISTORY_COLUMNS}
        assert len(lengths) == 1 and lengths.pop() > 0
        assert f["history/iteration"][-1] == s["iterations"]
        assert "0" in f["stages"] and bool(f["stages/0"].attrs["converged"])
        assert "checkpoint" not in f
        # the volume in the file is the reported density's
        vol = abs(np.linalg.det(cell))
        grains = 32 * np.pi / 6 * (1.0 + 1.4 ** 3)
        assert grains / vol == pytest.approx(s["density"], rel=1e-12)


def test_run_progress_goes_to_stderr(tmp_path):
    proc = run_cli("run", EXAMPLES / "spheres_small.json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    _no_traceback(proc)
    assert "stage 1/1" in proc.stderr
    assert "converged" in proc.stdout and "stage 1/1" not in proc.stdout


def test_run_not_converged_exits_1(tmp_path):
    spec = write_json(tmp_path / "short.json", sphere_spec(8, 8, convergence={"max_iterations": 5}))
    proc = run_cli("run", spec, "--json", "--quiet", timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert last_json_line(proc.stdout)["converged"] is False


@pytest.mark.parametrize("where", ["missing-folder", "is-a-directory"])
def test_unwritable_output_fails_before_computing(tmp_path, where):
    out = tmp_path / "nope" / "run.h5" if where == "missing-folder" else tmp_path
    before = sorted(tmp_path.rglob("*"))
    # with progress on, a run that took even one iteration opens its "stage 1/1" line on stderr
    proc = run_cli("run", EXAMPLES / "spheres_small.json", "--out", out, timeout=300)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    _no_traceback(proc)
    assert "stage 1/1" not in proc.stderr, f"computed before checking the output: {proc.stderr}"
    assert proc.stdout == ""
    assert [ln for ln in proc.stderr.splitlines() if ln.strip()] == [
        ln for ln in proc.stderr.splitlines() if ln.startswith("granular: error:")]
    assert str(out) in proc.stderr
    assert sorted(tmp_path.rglob("*")) == before
    assert not (tmp_path / "nope").exists()


# --------------------------------------------------------------------------- plugins, schema
def test_plugins_lists_all_groups():
    proc = run_cli("plugins", check_rc=0, timeout=120)
    for group in ("shapes", "potentials", "cells", "optimizers", "protocols", "broadphases", "analyses"):
        assert f"{group}:" in proc.stdout.splitlines(), group
    for name in ("sphere", "harmonic", "variable", "lbfgs", "hydrostatic", "cell-list", "stress"):
        assert name in proc.stdout
    js = json.loads(run_cli("plugins", "--json", check_rc=0, timeout=120).stdout)
    assert len(js) == 7 and all(js[g] for g in js)


def test_schema_is_json_with_plugin_defs():
    proc = run_cli("schema", check_rc=0, timeout=120)
    schema = json.loads(proc.stdout)
    defs = schema["$defs"]
    for entry in ("ShapeEntry", "PotentialEntry", "CellEntry", "OptimizerEntry", "ProtocolEntry",
                  "BroadPhaseEntry", "AnalysisEntry"):
        assert entry in defs and defs[entry]["oneOf"], entry
    kinds = {o["properties"]["kind"]["const"] for o in defs["ShapeEntry"]["oneOf"]}
    assert {"sphere", "tetrahedron", "octahedral", "truncated-tetrahedron"} <= kinds
    assert all(o["additionalProperties"] is False for o in defs["CellEntry"]["oneOf"])
    assert schema["properties"]["cell"]["$ref"] == "#/$defs/CellEntry"
    assert "seed" in schema["required"]
    # every $ref resolves
    text = json.dumps(schema)
    import re

    for ref in set(re.findall(r'"\$ref": "#/\$defs/([^"]+)"', text)):
        assert ref in defs, ref
