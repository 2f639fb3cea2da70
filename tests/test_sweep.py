"""Sweeps on Dask: per-point results bit-identical to serial runs, resumability from the
files, a worker killed mid-sweep, spec errors naming the point and the field, and the CLI."""
from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import granular
from granular.spec import SpecError

from conftest import ROOT, run_cli, write_json, require

require("distributed")
require("pandas")

from granular.sweep import load_sweep, point_name  # noqa: E402
from granular.sweep import run as sweep_run  # noqa: E402

SWEEPS = ROOT / "examples" / "sweeps"
TOL = {"force": 1e-6, "stress": 1e-6}

#: 2 shapes (a 1 : 1.4 sphere pair, tetrahedra) × 2 seeds, N = 16.
SMALL = {
    "base": {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 16}],
             "stress": {"pressure": 1e-3}, "convergence": TOL},
    "mode": "points",
    "points": [
        {"grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 8},
                    {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 8}]},
        {"grains": [{"shape": {"kind": "tetrahedron"}, "count": 16}]},
    ],
    "axes": {"seed": [1, 2]},
}


def _state(path):
    import h5py

    with h5py.File(path, "r") as f:
        st = f["state"]
        return {k: st[k][()] for k in ("fractional", "cell", "orientations") if k in st}


def _same_state(a, b):
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and np.array_equal(sa[k], sb[k]), (a, b, k)


def _mtimes(folder):
    return {p.name: p.stat().st_mtime_ns for p in Path(folder).glob("*.h5")}


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    cluster = sweep_run.local_cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def swept(client, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "runs"
    table = granular.sweep.sweep(SMALL, out, client=client)
    return out, table


# --------------------------------------------------------------------------- running
def test_points_match_serial_runs_bit_for_bit(swept, tmp_path):
    out, table = swept
    _, points = load_sweep(SMALL)
    assert len(points) == 4 and len(table) == 4
    assert list(table["status"]) == ["converged"] * 4
    assert sorted(table.attrs["ran"]) == sorted(p.name for p in points)
    assert table.attrs["skipped"] == [] and table.attrs["failed"] == {}
    assert sorted(p.name for p in Path(out).glob("*.h5")) == sorted(p.file for p in points)
    for p in points:
        ref = tmp_path / p.file
        granular.run(p.spec, out=ref)
        _same_state(out / p.file, ref)
    # the table: the varied parameters and the run's figures, one row per point, also on disk
    for col in ("point", "name", "grains", "seed", "status", "n_grains", "density", "pressure_ratio",
                "iterations", "wall_time_s", "converged", "file"):
        assert col in table.columns, col
    assert list(table["seed"]) == [1, 2, 1, 2]
    assert all(abs(r - 1) < 1e-5 for r in table["pressure_ratio"])
    import pandas as pd

    disk = pd.read_csv(out / "summary.csv")
    assert list(disk["name"]) == list(table["name"])
    assert np.allclose(disk["density"], table["density"], rtol=0, atol=1e-15)


def test_rerun_skips_done_points_and_reruns_a_deleted_one(swept, client, tmp_path, monkeypatch):
    src, _ = swept
    out = tmp_path / "runs"
    shutil.copytree(src, out)
    before = _mtimes(out)

    def no_cluster(*a, **k):
        raise AssertionError("a cluster was started with nothing to run")

    monkeypatch.setattr(sweep_run, "local_cluster", no_cluster)
    table = granular.sweep.sweep(SMALL, out)            # everything done: no cluster, no task
    assert table.attrs["ran"] == [] and len(table.attrs["skipped"]) == 4
    assert _mtimes(out) == before
    assert list(table["status"]) == ["converged"] * 4

    victim = sorted(before)[1]
    (out / victim).unlink()
    table = granular.sweep.sweep(SMALL, out, client=client)
    assert [f"{n}.h5" for n in table.attrs["ran"]] == [victim]
    after = _mtimes(out)
    assert {k: v for k, v in after.items() if k != victim} == {k: v for k, v in before.items() if k != victim}
    _same_state(out / victim, src / victim)
    assert len(table) == 4 and list(table["status"]) == ["converged"] * 4


def test_only_runs_the_selected_points_and_the_summary_lists_all(swept, client, tmp_path):
    src, _ = swept
    out = tmp_path / "runs"
    table = granular.sweep.sweep(SMALL, out, client=client, only={"seed": [2]})
    _, points = load_sweep(SMALL)
    chosen = [p.name for p in points if p.params["seed"] == 2]
    assert len(chosen) == 2 and sorted(table.attrs["ran"]) == sorted(chosen)
    assert sorted(f.stem for f in out.glob("*.h5")) == sorted(chosen)
    assert len(table) == 4
    status = dict(zip(table["name"], table["status"]))
    assert all(status[n] == ("converged" if n in chosen else "missing") for n in status)
    for n in chosen:                                    # the same bits as the full sweep's point
        _same_state(out / f"{n}.h5", src / f"{n}.h5")
    # a second call with the other seed runs only what is left; the first two are skipped
    table = granular.sweep.sweep(SMALL, out, client=client, only={"seed": [1, 2]})
    assert sorted(table.attrs["skipped"]) == sorted(chosen) and len(table.attrs["ran"]) == 2
    assert list(table["status"]) == ["converged"] * 4


def test_only_selects_by_every_condition_and_refuses_typos():
    _, points = load_sweep(SMALL)
    two = sweep_run.select(points, {"seed": [1]})
    assert [p.params["seed"] for p in two] == [1, 1]
    grains = points[0].params["grains"]                 # an object-valued parameter (mode "points")
    one = sweep_run.select(points, {"seed": [1.0], "grains": [grains]})
    assert [p.name for p in one] == [points[0].name]
    assert sweep_run.select(points, None) == points and sweep_run.select(points, {}) == points
    with pytest.raises(ValueError, match="--only sed: not a parameter"):
        sweep_run.select(points, {"sed": [1]})
    with pytest.raises(ValueError, match="--only seed=3: no point"):
        sweep_run.select(points, {"seed": [3]})
    with pytest.raises(ValueError, match="no point"):
        sweep_run.select(points, {"seed": [True]})      # a bool is not the seed 1
    other = points[2].params["grains"]
    assert other != grains
    with pytest.raises(ValueError, match="no point has all of these values"):
        sweep_run.select([p for p in points if p.params["seed"] == 1 and p.params["grains"] == grains]
                         + [p for p in points if p.params["seed"] == 2 and p.params["grains"] == other],
                         {"seed": [2], "grains": [grains]})   # each value exists, never together
    assert [p.params["seed"] for p in sweep_run.select(points, {"seed": 2})] == [2, 2]   # one value


def test_cli_only(tmp_path):
    from granular.sweep.cli import parse_only

    assert parse_only(["seed=1,2", "grains.0.shape.s=0.5", "seed=3"]) == {
        "seed": [1, 2, 3], "grains.0.shape.s": [0.5]}
    assert parse_only(["cell=fixed"]) == {"cell": ["fixed"]}
    # JSON values may hold commas: lists and objects are read whole
    assert parse_only(['x=[1,2], 3', 'g={"kind": "octahedral", "s": 0.5},{"kind": "cube"}']) == {
        "x": [[1, 2], 3], "g": [{"kind": "octahedral", "s": 0.5}, {"kind": "cube"}]}
    for bad in ("seed=1,", "seed=,1", "seed"):
        with pytest.raises(ValueError, match="--only"):
            parse_only([bad])
    path = SWEEPS / "octahedral_family.json"
    _, points = load_sweep(path)
    proc = run_cli("sweep", path, "--out", tmp_path / "runs", "--dry-run", "--json", "--only", "seed=1",
                   check_rc=0, timeout=120)
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    want = [p.name for p in points if p.params.get("seed") == 1]
    assert 0 < len(want) < len(points)
    assert [r["name"] for r in data["points"] if r["action"] == "run"] == want
    assert all(r["action"] == "not selected" for r in data["points"] if r["name"] not in want)
    assert data["to_run"] == len(want)
    for bad, msg in ((["--only", "seed"], "expected PARAM=VALUE"), (["--only", "sed=1"], "not a parameter"),
                     (["--only", "seed=99"], "no point of the sweep")):
        proc = run_cli("sweep", path, "--out", tmp_path / "runs", "--dry-run", *bad, timeout=120)
        assert proc.returncode == 2 and msg in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_table_without_pandas_is_a_list_of_dicts(swept, monkeypatch, tmp_path):
    src, _ = swept
    out = tmp_path / "runs"
    shutil.copytree(src, out)
    monkeypatch.setitem(sys.modules, "pandas", None)
    rows = sweep_run.summary_table(SMALL, out)
    assert isinstance(rows, list) and len(rows) == 4 and all(isinstance(r, dict) for r in rows)
    assert [r["status"] for r in rows] == ["converged"] * 4
    (out / rows[0]["file"]).unlink()
    rows = sweep_run.summary_table(SMALL, out)
    assert rows[0]["status"] == "missing" and rows[0]["density"] is None
    assert [r["status"] for r in sweep_run.plan(SMALL, out)] == ["missing"] + ["done"] * 3


def test_other_spec_in_the_folder_is_refused(swept, tmp_path):
    from granular.io.hdf5 import RunFileError

    src, _ = swept
    out = tmp_path / "runs"
    shutil.copytree(src, out)
    other = json.loads(json.dumps(SMALL))
    other["base"]["stress"]["pressure"] = 2e-3
    with pytest.raises(RunFileError, match="different spec"):
        granular.sweep.sweep(other, out)


def test_failing_point_is_reported_and_the_others_finish(client, tmp_path):
    spec = {"base": {"seed": 1, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 8}],
                     "stress": {"pressure": 1e-3}, "convergence": TOL},
            "mode": "points", "retries": 1,
            "points": [{"seed": 1}, {"seed": 2, "initial": {"kind": "file", "path": str(tmp_path / "none.h5")}}]}
    out = tmp_path / "runs"
    table = granular.sweep.sweep(spec, out, client=client)
    good, bad = table["name"]
    assert list(table["status"]) == ["converged", "failed"]
    assert table.attrs["ran"] == [good] and list(table.attrs["failed"]) == [bad]
    assert "none.h5" in table["error"][1] and (out / f"{bad}.error").exists()
    again = granular.sweep.sweep(spec, out, client=client)       # the failed point is tried again
    assert again.attrs["skipped"] == [good] and list(again.attrs["failed"]) == [bad]


def test_killed_worker_mid_sweep(client, tmp_path):
    """SIGKILL the worker process running a point once that point has written a mid-stage
    checkpoint: Dask reschedules it, it resumes from the checkpoint, and the sweep ends with
    every point present exactly once and the resumed point bit-identical to a serial run."""
    spec = {"base": {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 24}],
                     "stress": {"pressure": 1e-3}, "convergence": TOL,
                     "output": {"checkpoint_interval_s": 0.1}},
            "axes": {"seed": [1, 2, 3, 4]}}
    _, points = load_sweep(spec)
    out = tmp_path / "runs"
    box = {}

    def go():
        try:
            box["table"] = granular.sweep.sweep(spec, out, client=client)
        except BaseException as exc:  # pragma: no cover - reported below
            box["error"] = exc

    th = threading.Thread(target=go)
    th.start()
    victim = None
    t0 = time.perf_counter()
    try:
        while victim is None and time.perf_counter() - t0 < 120 and th.is_alive():
            for p in points:
                if sweep_run.point_status(out / p.file) != "incomplete":
                    continue
                running = client.run(lambda dask_worker: (os.getpid(), [str(ts.key) for ts in
                                                                        dask_worker.state.executing]))
                for addr, (pid, keys) in running.items():
                    if any(k.startswith(f"granular-sweep-{p.name}-") for k in keys):
                        os.kill(pid, signal.SIGKILL)
                        victim = p
                        break
                if victim is not None:
                    break
            time.sleep(0.02)
    finally:
        th.join(timeout=300)
    assert victim is not None, "no point was caught mid-run with a checkpoint"
    assert "error" not in box, box.get("error")
    table = box["table"]
    assert sorted(table["name"]) == sorted(p.name for p in points)
    assert list(table["status"]) == ["converged"] * 4
    assert victim.name in table.attrs["resumed"]
    done = table.attrs["ran"] + table.attrs["resumed"]
    assert sorted(done) == sorted(p.name for p in points)       # each point finished exactly once
    assert sorted(f.name for f in out.iterdir()) == sorted([p.file for p in points] + ["summary.csv"])
    ref = tmp_path / "serial.h5"
    granular.run(victim.spec, out=ref)
    _same_state(out / victim.file, ref)
    client.wait_for_workers(2, timeout=60)


# --------------------------------------------------------------------------- specs
def _error(spec) -> str:
    with pytest.raises(SpecError) as info:
        load_sweep(spec, source="s.json")
    return str(info.value)


def test_bad_point_names_the_point_and_the_field():
    msg = _error({"base": {"seed": 1, "grains": [{"shape": {"kind": "octahedral", "s": 0}, "count": 8}],
                           "stress": {"pressure": 1e-3}},
                  "axes": {"grains.0.shape.s": [0.5, 1.5], "seed": [1, 2]}})
    assert "2 invalid points" in msg
    assert "point 2 (grains.0.shape.s-1.5__seed-1)" in msg and "point 3 (grains.0.shape.s-1.5__seed-2)" in msg
    assert "grains.0.shape" in msg and "s:" in msg and "point 0" not in msg


def test_bad_paths_and_values():
    base = {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 8}], "stress": {"pressure": 1e-3}}
    assert "no index 3" in _error({"base": base, "axes": {"grains.3.count": [4]}})
    assert "point 0 (seed-x)" in _error({"base": base, "axes": {"seed": ["x"]}})
    assert "seed" in _error({"base": base, "axes": {"seed": [-1]}})
    msg = _error({"base": base, "axes": {"stress.pressure": [1e-3, 1e-3]}})
    assert "axes" in msg and "listed twice" in msg
    assert "axis: Extra inputs" in _error({"base": base, "axis": {"seed": [1]}})
    assert "bad path segment" in _error({"base": base, "axes": {"grains..count": [4]}})
    assert "mode 'points'" in _error({"base": base, "mode": "points"})
    assert "set \"mode\": \"points\"" in _error({"base": base, "points": [{"seed": 1}]})
    assert "same parameters as point 0" in _error({"base": base, "mode": "points",
                                                   "points": [{"seed": 1}, {"seed": 1}]})
    assert "also an axis" in _error({"base": base, "mode": "points", "points": [{"seed": 1}],
                                     "axes": {"seed": [2]}})
    msg = _error({"base": base, "axes": {"cell": [{"kind": "no-such-cell"}]}})
    assert "point 0 (cell-no-such-cell)" in msg and "cell: unknown cell" in msg


def test_values_replace_objects_and_names_are_safe():
    base = {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 8}], "stress": {"pressure": 1e-3}}
    _, points = load_sweep({"base": base, "axes": {"cell": [{"kind": "variable"}, {"kind": "fixed-shape"}],
                                                   "convergence.force": [1e-6]}})
    assert [p.spec.cell["kind"] for p in points] == ["variable", "fixed-shape"]
    assert all(p.spec.convergence.force == 1e-6 for p in points)
    assert points[1].name == "cell-fixed-shape__convergence.force-1e-06"
    for params in ({"a/b": "x y/../z"}, {"x": [1, 2]}, {"s": {"kind": "polyhedron", "vertices": [[0, 0, 0]]}}):
        name = point_name(params)
        assert name and set(name) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
    assert len(point_name({f"k{i}": "v" * 40 for i in range(10)})) <= 120


@pytest.mark.parametrize("path", sorted(SWEEPS.glob("*.json")), ids=lambda p: p.name)
def test_examples_expand(path):
    _, points = load_sweep(path)      # every point validated as a run spec
    assert points and len({p.name for p in points}) == len(points)


# --------------------------------------------------------------------------- CLI
def test_cli_dry_run_lists_the_points(tmp_path):
    path = SWEEPS / "octahedral_family.json"
    _, points = load_sweep(path)
    proc = run_cli("sweep", path, "--out", tmp_path / "runs", "--dry-run", check_rc=0, timeout=120)
    for p in points:
        assert p.name in proc.stdout
    assert f"{len(points)} points, {len(points)} to run" in proc.stdout and "estimate" in proc.stdout
    assert not (tmp_path / "runs").exists()
    proc = run_cli("sweep", path, "--out", tmp_path / "runs", "--dry-run", "--json", check_rc=0, timeout=120)
    data = json.loads(proc.stdout.strip().splitlines()[-1])
    assert [r["name"] for r in data["points"]] == [p.name for p in points]
    assert data["to_run"] == len(points) and data["estimated_cpu_s"] > 0


def test_cli_bad_sweep_exits_2(tmp_path):
    bad = write_json(tmp_path / "bad.json", {"base": {"seed": 1, "grains": [{"shape": {"kind": "cube"},
                                                                               "count": 0}],
                                                      "stress": {"pressure": 1e-3}},
                                             "axes": {"seed": [1, 2]}})
    proc = run_cli("sweep", bad, "--out", tmp_path / "runs", "--dry-run", timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "point 0 (seed-1)" in proc.stderr and "grains.0.count" in proc.stderr
    assert "Traceback" not in proc.stderr
