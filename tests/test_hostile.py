"""Hostile input (issue #17): nothing lost, nothing silently wrong, no traceback.

One test per class of docs/stability.md's "Hostile input" section, each trying several
variants.  Commands run in-process (``granular.cli.main``) where the behaviour allows;
the few subprocess calls are what needs a second process (a lock held elsewhere, a real
Ctrl-C, a read-only mount).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, granular_cmd, sphere_spec, write_json

import granular
from granular import registry
from granular.cli import main

FAST = {"convergence": {"force": 1e-6, "stress": 1e-6}}


def cli(capsys, *args) -> tuple[int, str, str]:
    """``granular ARGS`` in this process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    return rc, out, err


def spheres(**extra) -> dict:
    return sphere_spec(4, 4, seed=3, **{**FAST, **extra})


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished small sphere run: (folder, spec path, run file)."""
    d = tmp_path_factory.mktemp("finished")
    spec = write_json(d / "s.json", spheres())
    out = d / "r.h5"
    res = granular.run(spec, out=out)
    assert res.summary["converged"]
    return d, spec, out


def _cube_stl(path: Path, extents=(1.0, 1.0, 1.0)) -> Path:
    import trimesh

    trimesh.creation.box(extents=extents).export(path)
    return path


# --------------------------------------------------------------------------- data loss
def test_output_that_is_an_input_is_refused_before_computing(tmp_path, capsys, finished):
    _, spec0, run0 = finished
    spec = write_json(tmp_path / "s.json", spheres())
    before = spec.read_bytes()
    (tmp_path / "d").mkdir()
    os.link(spec, tmp_path / "hard.json")
    for out in (spec, tmp_path / "d" / ".." / "s.json", tmp_path / "hard.json"):
        rc, _, err = cli(capsys, "run", spec, "--out", out)
        assert rc == 2 and "itself" in err, err
        assert spec.read_bytes() == before
    # a mesh the spec reads is an input too
    mesh = _cube_stl(tmp_path / "cube.stl")
    mspec = write_json(tmp_path / "m.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": "cube.stl"},
                                                                     "count": 2}], "stress": {"pressure": 1e-3}})
    mesh_bytes = mesh.read_bytes()
    rc, _, err = cli(capsys, "run", mspec, "--out", mesh)
    assert rc == 2 and "mesh" in err and mesh.read_bytes() == mesh_bytes
    # export / render / plot onto the run file, named or by the default output name
    run = tmp_path / "r.h5"
    shutil.copy(run0, run)
    run_bytes = run.read_bytes()
    for args in (["export", run, "--out", run, "--format", "gsd"], ["export", run, "--out", run, "--format", "xyz"],
                 ["render", run, "--out", run], ["plot", run, "history", "--out", run]):
        rc, _, err = cli(capsys, *args)
        assert rc == 2 and "itself" in err, (args, err)
        assert run.read_bytes() == run_bytes
    for suffix, fmt in ((".gsd", "gsd"), (".xyz", "xyz")):
        odd = tmp_path / f"run{suffix}"          # a run file named like its default export
        shutil.copy(run0, odd)
        rc, _, err = cli(capsys, "export", odd, "--format", fmt)
        assert rc == 2 and "default output" in err, err
        assert odd.read_bytes() == run_bytes
    # a sweep whose summary would replace its own sweep spec
    sweep_dir = tmp_path / "sw"
    sweep_dir.mkdir()
    sweep = write_json(sweep_dir / "summary.csv", {"base": spheres(), "axes": {"seed": [1]}})
    sweep_bytes = sweep.read_bytes()
    rc, _, err = cli(capsys, "sweep", sweep, "--out", sweep_dir, "--quiet")
    assert rc == 2 and "summary.csv" in err, err
    assert sweep.read_bytes() == sweep_bytes


def test_links_and_special_files_are_never_written_through(tmp_path, capsys):
    spec = write_json(tmp_path / "s.json", spheres())
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    os.chmod(victim, 0o600)
    link = tmp_path / "out.h5"
    link.symlink_to(victim)
    dangling = tmp_path / "dangling.h5"
    dangling.symlink_to(tmp_path / "nowhere.h5")
    folder = tmp_path / "folder.h5"
    folder.mkdir()
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    for out in (link, dangling, folder, fifo):
        rc, _, err = cli(capsys, "run", spec, "--out", out)
        assert rc == 2 and str(out) in err, err
    assert victim.read_text() == "keep me" and stat.S_IMODE(victim.stat().st_mode) == 0o600
    assert not (tmp_path / "nowhere.h5").exists()


_HOLD = """
import sys, time
from granular.io.atomic import locked
with locked(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()
"""


def test_a_file_in_use_is_refused_and_said_so(tmp_path, capsys, finished):
    _, _, run0 = finished
    run = tmp_path / "r.h5"
    shutil.copy(run0, run)
    spec = write_json(tmp_path / "s.json", spheres())
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(run)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = run.read_bytes()
        for args in (["run", spec, "--out", run], ["analyze", run, "contacts"], ["run", "--resume", run]):
            rc, _, err = cli(capsys, *args)
            assert rc == 2 and "in use" in err and str(holder.pid) in err, (args, err)
        with pytest.raises(OSError, match="in use"):
            granular.run(spec, out=run)
        from granular.spec import RunSpec
        from granular.sweep.run import run_point

        res = run_point(RunSpec.from_file(spec).model_dump(mode="json"), str(run))
        assert res["action"] == "failed" and "in use" in res["error"]
        assert run.read_bytes() == before
        # readers take no lock: an export while the run writes sees a complete file
        rc, _, err = cli(capsys, "export", run, "--out", tmp_path / "x.gsd")
        assert rc == 0, err
    finally:
        holder.communicate("", timeout=30)
    rc, _, err = cli(capsys, "analyze", run, "contacts")  # released: fine now
    assert rc == 0, err


class _Boom:
    """An analysis whose parameter passes validation and fails on the minimized state."""

    @staticmethod
    def make():
        from granular._plugin import Parameters
        from granular.analyses.base import Analysis

        class BoomParams(Parameters):
            scale: float = 1.0

        class Boom(Analysis):
            Params = BoomParams
            cost = "cheap"

            def compute(self, data):
                raise ValueError(f"degenerate range at scale {self.params.scale}")

        return Boom


@pytest.fixture
def boom():
    registry.register("analyses", "boom-17", _Boom.make())
    yield "boom-17"
    registry.unregister("analyses", "boom-17")


def test_failing_analysis_keeps_the_run(tmp_path, capsys, boom):
    from granular.io.hdf5 import read_run

    for analyses in ([{"kind": boom}], [{"kind": "contacts"}, {"kind": boom}]):
        out = tmp_path / f"r{len(analyses)}.h5"
        spec = write_json(tmp_path / f"s{len(analyses)}.json", spheres(analyses=analyses,
                                                                        output={"checkpoint_interval_s": 0.2}))
        rc, _, err = cli(capsys, "run", spec, "--out", out, "--quiet")
        assert rc == 2 and f"analysis {boom} failed" in err and "degenerate range" in err, err
        assert f"stored in {out}" in err
        data = read_run(out)
        assert data["complete"] is True and data["converged"] is True and "checkpoint" not in data
        assert data["state"]["fractional"].shape == (8, 3)
        if len(analyses) == 2:  # the analysis that works is kept
            assert "contacts" in data["analysis"]
        # a resume reads the finished run back instead of failing the same way again
        rc, out_text, err = cli(capsys, "run", "--resume", out, "--json")
        assert rc == 0, err
        assert json.loads(out_text.strip().splitlines()[-1])["converged"] is True
    res = granular.run(spec)  # the Python API reports it on the result
    assert set(res.analysis_errors) == {boom} and "contacts" in res.analysis


# --------------------------------------------------------------------------- special files
def test_inputs_that_are_not_regular_files_are_refused(tmp_path, capsys, finished):
    _, _, run0 = finished
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    for path, what in ((fifo, "FIFO"), (folder, "folder"), (Path("/dev/zero"), "character device")):
        for args in (["validate", path], ["run", path], ["export", path, "--out", tmp_path / "x.gsd"],
                     ["analyze", path], ["render", path, "--out", tmp_path / "x.png"]):
            rc, _, err = cli(capsys, *args)
            assert rc == 2 and what in err and str(path) in err and "does not exist" not in err, (args, err)
        spec = write_json(tmp_path / "m.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": str(path)},
                                                                        "count": 2}], "stress": {"pressure": 1e-3}})
        rc, _, err = cli(capsys, "validate", spec)
        assert rc == 2 and what in err and "does not exist" not in err, err
    # sizes are capped before reading: a sparse 20 MB spec, a sparse 300 MB mesh
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(20 << 20)
    rc, _, err = cli(capsys, "validate", big)
    assert rc == 2 and "bytes" in err, err
    big_mesh = tmp_path / "big.stl"
    with open(big_mesh, "wb") as fh:
        fh.truncate(300 << 20)
    spec = write_json(tmp_path / "bm.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": str(big_mesh)},
                                                                     "count": 2}], "stress": {"pressure": 1e-3}})
    rc, _, err = cli(capsys, "validate", spec)
    assert rc == 2 and "bytes" in err, err


def test_files_a_mesh_refers_to_are_never_opened(tmp_path):
    # an OBJ whose material library is a FIFO: reading it would hang; it is never opened
    import trimesh

    obj = trimesh.creation.box().export(file_type="obj")
    os.mkfifo(tmp_path / "evil.mtl")
    (tmp_path / "cube.obj").write_text("mtllib evil.mtl\nusemtl x\n" + obj)
    spec = write_json(tmp_path / "s.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh",
                                                                              "path": str(tmp_path / "cube.obj")},
                                                                    "count": 2}], "stress": {"pressure": 1e-3}})
    proc = subprocess.run(granular_cmd("validate", spec), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


# --------------------------------------------------------------------------- silent wrong answers
def test_mesh_runs_are_self_contained(tmp_path, monkeypatch, capsys):
    import trimesh

    from granular.io.hdf5 import read_state
    from granular.record import read_result

    d = tmp_path / "proj"
    d.mkdir()
    mesh = _cube_stl(d / "cube.stl", extents=(1.0, 1.2, 0.8))
    spec = write_json(d / "s.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": "cube.stl"}, "count": 4}],
                                     "stress": {"pressure": 1e-3}, **FAST})
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the relative mesh path is the spec folder's, not the cwd's
    out = tmp_path / "r.h5"
    rc, _, err = cli(capsys, "run", spec, "--out", out, "--quiet")
    assert rc in (0, 1), err
    from granular.io.hdf5 import read_attributes

    stored = read_attributes(out)["spec"]
    stored = json.loads(stored) if isinstance(stored, str) else stored
    assert stored["grains"][0]["shape"]["path"] == str(d / "cube.stl")
    assert len(stored["grains"][0]["shape"]["vertices"]) == 8
    before = read_state(out).shapes[0].species_record()["vertices"]
    result_before = read_result(out)
    # the mesh is edited into another shape, then removed: the finished run does not change
    trimesh.creation.box(extents=(3.0, 0.5, 0.5)).export(mesh)
    rc, _, err = cli(capsys, "run", spec, "--resume", out)
    assert rc == 2 and "differs" in err, err
    mesh.unlink()
    for args in (["export", out, "--out", tmp_path / "x.gsd"], ["analyze", out, "contacts"],
                 ["render", out, "--out", tmp_path / "x.png"], ["run", "--resume", out, "--quiet"]):
        rc, _, err = cli(capsys, *args)
        assert rc in (0, 1) and "mesh" not in err, (args, err)
    after = read_result(out)
    np.testing.assert_array_equal(after.state.shapes[0].species_record()["vertices"], before)
    assert after.summary["density"] == result_before.summary["density"]


def test_python_api_refuses_to_resume_under_another_spec(tmp_path, finished):
    from granular.io.hdf5 import RunFileError
    from granular.spec import RunSpec

    _, spec_path, run0 = finished
    run = tmp_path / "r.h5"
    shutil.copy(run0, run)
    base = json.loads(spec_path.read_text())
    for change in ({"seed": 4}, {"stress": {"pressure": 2e-3}},
                   {"grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 5},
                               base["grains"][1]]}):
        other = RunSpec.from_data({**base, **change})
        with pytest.raises(RunFileError, match="different spec"):
            granular.run(other, out=run, resume=True)
    same = granular.run(RunSpec.from_data(base), out=run, resume=True)
    assert same.summary["converged"]


BAD_TYPES = {
    "pressure true": ({"stress": {"pressure": True}}, "stress.pressure"),
    "pressure string": ({"stress": {"pressure": "1e-3"}}, "stress.pressure"),
    "count string": ({"grains": [{"shape": {"kind": "sphere"}, "count": "8"}]}, "grains.0.count"),
    "count true": ({"grains": [{"shape": {"kind": "sphere"}, "count": True}]}, "grains.0.count"),
    "seed string": ({"seed": "3"}, "seed"),
    "plugin float string": ({"grains": [{"shape": {"kind": "octahedral", "s": "0.5"}, "count": 4}]}, "s"),
    "plugin bool as int": ({"optimizer": {"kind": "lbfgs", "precondition": 1}}, "precondition"),
    "plugin bool as string": ({"optimizer": {"kind": "lbfgs", "precondition": "no"}}, "precondition"),
    "matrix entry bool": ({"stress": {"pressure": 1e-3, "deviatoric": [[0, True, 0], [True, 0, 0], [0, 0, 0]]}},
                          "stress.deviatoric"),
}


@pytest.mark.parametrize("name", BAD_TYPES)
def test_types_are_not_coerced(name):
    from granular.spec import RunSpec, SpecError

    change, field = BAD_TYPES[name]
    with pytest.raises(SpecError) as info:
        RunSpec.from_data({**spheres(), **change})
    assert field in str(info.value), str(info.value)


def test_what_json_means_is_still_accepted_and_duplicates_are_errors(tmp_path):
    from granular.spec import RunSpec, SpecError

    ok = RunSpec.from_data({**spheres(), "stress": {"pressure": 1},            # an int for a float
                            "convergence": {"max_iterations": 1e5, "force": 1e-6, "stress": 1e-6}})
    assert ok.stress.pressure == 1.0 and isinstance(ok.stress.pressure, float)
    assert ok.convergence.max_iterations == 100000
    texts = {
        "top level": '{"seed": 1, "seed": 2, "grains": [{"shape": {"kind": "sphere"}, "count": 8}], '
                     '"stress": {"pressure": 1e-3}}',
        "nested": '{"seed": 1, "grains": [{"shape": {"kind": "sphere"}, "count": 8}], '
                  '"stress": {"pressure": 1e-3, "pressure": 1e-2}}',
        "plugin": '{"seed": 1, "grains": [{"shape": {"kind": "sphere", "diameter": 1, "diameter": 2}, '
                  '"count": 8}], "stress": {"pressure": 1e-3}}',
    }
    for name, text in texts.items():
        path = tmp_path / f"{name.replace(' ', '_')}.json"
        path.write_text(text)
        with pytest.raises(SpecError, match="given twice"):
            RunSpec.from_file(path)
    sweep = tmp_path / "sweep.json"
    sweep.write_text('{"base": {}, "axes": {"seed": [1]}, "axes": {"seed": [2]}}')
    from granular.sweep.spec import load_sweep

    with pytest.raises(SpecError, match="given twice"):
        load_sweep(sweep)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(SpecError, match="nested"):
        RunSpec.from_file(deep)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    with pytest.raises(SpecError, match=f"{binary}.*not UTF-8"):
        RunSpec.from_file(binary)


def test_sweep_axes_that_overlap_are_refused():
    from granular.spec import SpecError
    from granular.sweep.spec import load_sweep

    base = spheres()
    bad = [
        {"axes": {"grains.0.shape": [{"kind": "sphere"}], "grains.0.shape.diameter": [1.0, 1.2]}},
        {"axes": {"stress.pressure": [1e-3], "stress": [{"pressure": 1e-2}]}},
        {"mode": "points", "points": [{"grains.0": {"shape": {"kind": "sphere"}, "count": 3}}],
         "axes": {"grains.0.count": [4, 5]}},
        {"mode": "points", "points": [{"convergence": {"force": 1e-6}, "convergence.force": 1e-7}]},
    ]
    for extra in bad:
        with pytest.raises(SpecError, match="overlap"):
            load_sweep({"base": base, **extra})
    # names that share a start but not a path segment do not overlap
    _, points = load_sweep({"base": base, "axes": {"grains.0.count": [4, 5], "grains.0.shape.diameter": [1.0, 1.1]}})
    assert len(points) == 4


def test_deviatoric_checks_are_relative():
    from granular.spec import RunSpec, SpecError

    p = 1e-12
    bad = [
        [[0.3 * p, 0, 0], [0, 0.3 * p, 0], [0, 0, 0.3 * p]],         # trace 0.9 p
        [[0, 0.5 * p, 0], [0, 0, 0], [0, 0, 0]],                    # not symmetric
        [[1e-3 * p, 0, 0], [0, 0, 0], [0, 0, 0]],                   # trace 1e-3 p
    ]
    for tau in bad:
        with pytest.raises(SpecError, match="stress.deviatoric"):
            RunSpec.from_data({**spheres(), "stress": {"pressure": p, "deviatoric": tau}})
    good = [
        [[0.5 * p, 0, 0], [0, -0.25 * p, 0], [0, 0, -0.25 * p]],
        [[0, 0.1 * p, 0], [0.1 * p, 0, 0], [0, 0, 0]],
        [[0.1, 0, 0], [0, 0.2, 0], [0, 0, -0.3]],                   # rounding: trace ≈ 3e-17
    ]
    for tau, pressure in zip(good, (p, p, 1.0)):
        RunSpec.from_data({**spheres(), "stress": {"pressure": pressure, "deviatoric": tau}})


def test_meshes_of_several_shells_are_refused(tmp_path):
    import trimesh

    from granular.spec import RunSpec, SpecError

    box = trimesh.creation.box
    a = box(extents=(1, 1, 1))
    inner = box(extents=(0.2, 0.2, 0.2)).apply_translation((-0.2, 0, 0))
    cavity = box(extents=(0.2, 0.2, 0.2)).apply_translation((0.2, 0, 0))
    cavity.invert()  # a void: volume -0.008, as much as the inner body adds
    shells = {
        "overlapping": trimesh.util.concatenate([a, box(extents=(1, 1, 1)).apply_translation((0.5, 0.2, 0.1))]),
        "body in a cavity": trimesh.util.concatenate([a, inner, cavity]),  # volume == hull volume
        "apart": trimesh.util.concatenate([a, box(extents=(1, 1, 1)).apply_translation((3, 0, 0))]),
    }
    for name, mesh in shells.items():
        path = tmp_path / f"{name.replace(' ', '_')}.stl"
        mesh.export(path)
        with pytest.raises(SpecError, match="not convex|separate"):
            RunSpec.from_data({"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": str(path)}, "count": 2}],
                               "stress": {"pressure": 1e-3}})
    one = tmp_path / "one.stl"
    a.export(one)
    RunSpec.from_data({"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": str(one)}, "count": 2}],
                       "stress": {"pressure": 1e-3}})


# --------------------------------------------------------------------------- tracebacks and messages
def test_interrupt_exits_130(monkeypatch, capsys):
    import granular.cli as gcli

    def systemerror_from_interrupt(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<built-in function kernel> returned a result with an exception set") from exc

    def nested(args):
        try:
            systemerror_from_interrupt(args)
        except SystemError:
            raise SystemError("wrapped again")  # context chain

    def plain(args):
        raise KeyboardInterrupt

    for fn in (systemerror_from_interrupt, nested, plain):
        monkeypatch.setattr(gcli, "cmd_validate", fn)
        rc, _, err = cli(capsys, "validate", "x.json")
        assert rc == 130 and "interrupted" in err and "SystemError" not in err


def test_interrupt_while_the_command_imports(monkeypatch, capsys):
    """Ctrl-C while the command's modules load (pydantic, numpy, h5py: the first half second of
    a run) exits 130 with one line; it printed a traceback (the imports were outside the
    handled block)."""
    import granular.cli as gcli

    class Interrupting:
        def find_spec(self, name, path=None, target=None):
            if name == "granular.io.hdf5":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "granular.io.hdf5", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupting(), *sys.meta_path])
    rc = gcli.main(["validate", "x.json"])
    err = capsys.readouterr().err
    assert rc == 130 and err.strip() == "granular: interrupted"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_an_interrupt_python_dropped_stops_the_run_at_the_next_iteration():
    """A KeyboardInterrupt raised inside a finalizer is printed as "Exception ignored" and
    dropped by Python (numba runs many finalizers while it compiles).  Under the command
    line's handler the interrupt is also recorded, and the run loop raises it at the next
    iteration; without the handler (granular used from Python) nothing is recorded."""
    import gc
    import signal as _signal

    from granular import _interrupt
    from granular.simulation import Simulation

    class Finalized:
        def __del__(self):
            _interrupt._handler(_signal.SIGINT, None)   # what SIGINT does when it lands here

    spec = sphere_spec(4, 4, convergence={"max_iterations": 50})
    before = _signal.getsignal(_signal.SIGINT)
    try:
        # as under a terminal (a test runner started in the background inherits SIGINT ignored)
        _signal.signal(_signal.SIGINT, _signal.default_int_handler)
        with _interrupt.installed():
            assert _signal.getsignal(_signal.SIGINT) is _interrupt._handler
            Finalized()        # its __del__ raises; Python drops the exception
            gc.collect()
            with pytest.raises(KeyboardInterrupt):
                Simulation(spec).run()
        assert _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler   # restored
        result = Simulation(spec).run()              # outside: check() is a no-op
        assert result.summary["iterations"] == 50
        # dropped after the last iteration (analyses, writing): raised when the command ends
        with pytest.raises(KeyboardInterrupt):
            with _interrupt.installed():
                Simulation(spec).run()
                Finalized()
                gc.collect()
        # a second Ctrl-C while the first is being recorded records it again (no lock to hang on)
        with pytest.raises(KeyboardInterrupt):
            with _interrupt.installed():
                try:
                    _interrupt._handler(_signal.SIGINT, None)
                except KeyboardInterrupt:
                    _interrupt._handler(_signal.SIGINT, None)
        # where SIGINT is ignored (nohup, a background job) the handler is not installed
        _signal.signal(_signal.SIGINT, _signal.SIG_IGN)
        with _interrupt.installed():
            assert _signal.getsignal(_signal.SIGINT) is _signal.SIG_IGN
    finally:
        _signal.signal(_signal.SIGINT, before)


@pytest.mark.parametrize("delay", [2.0, 4.0])
def test_ctrl_c_during_a_polyhedron_run(tmp_path, delay):
    # a run of minutes (400 grains to 1e-12 from φ0 = 0.001), so the interrupt always lands
    # inside it: at 2 s during start-up or compilation, at 4 s in the minimization
    spec = write_json(tmp_path / "s.json", {"seed": 3, "grains": [{"shape": {"kind": "octahedral", "s": 0.5},
                                                                    "count": 400}], "stress": {"pressure": 1e-5},
                                            "convergence": {"force": 1e-12, "stress": 1e-12}})
    proc = subprocess.Popen(granular_cmd("run", spec, "--out", tmp_path / "r.h5", "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        if delay < 3.0:
            # known bug, not fixed: in a fresh install (numba compiling) an interrupt that lands
            # in start-up can be swallowed and the run goes on; the short run this test used
            # before finished first and skipped, which hid it
            pytest.xfail("Ctrl-C during start-up/compilation was swallowed (known, open)")
        raise
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "SystemError" not in err and "interrupted" in err


def test_absurd_sizes_are_capped(tmp_path, capsys, finished):
    from granular.spec import RunSpec, SpecError

    cases = [
        ({"grains": [{"shape": {"kind": "sphere"}, "count": 1_000_000_000}]}, "grains.0.count"),
        ({"grains": [{"shape": {"kind": "sphere"}, "count": 1e9}]}, "grains.0.count"),
        ({"grains": [{"shape": {"kind": "sphere"}, "count": 600_000},
                     {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 600_000}]}, "at most"),
        ({"optimizer": {"kind": "lbfgs", "memory": 100_000_000_000}}, "memory"),
        ({"optimizer": {"kind": "scipy-lbfgsb", "memory": 10**11}}, "memory"),
    ]
    for change, words in cases:
        with pytest.raises(SpecError, match=words):
            RunSpec.from_data({**spheres(), **change})
    _, _, run = finished
    for size, dpi, words in (("0", "150", "--size"), ("nan", "150", "--size"), ("1e6", "150", "--size"),
                             ("8", "0", "--dpi"), ("8", "100000", "--dpi"), ("100", "2000", "pixels")):
        rc, _, err = cli(capsys, "render", run, "--out", tmp_path / "x.png", "--size", size, "--dpi", dpi)
        assert rc == 2 and words in err and "NaN" not in err, err
        assert not (tmp_path / "x.png").exists()


def _damage(src: Path, dst: Path, how: str) -> Path:
    import h5py

    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        if how == "no species group":
            del f["species"]
        elif how == "no state species":
            del f["state/species"]
        elif how == "species out of range":
            s = f["state/species"][()]
            s[0] = 7
            f["state/species"][...] = s
        elif how == "negative species":
            s = f["state/species"][()]
            s[1] = -1
            f["state/species"][...] = s
        elif how == "singular cell":
            f["state/cell"][...] = np.zeros((3, 3))
        elif how == "nan cell":
            c = f["state/cell"][()]
            c[0, 0] = np.nan
            f["state/cell"][...] = c
        elif how == "no spec":
            del f.attrs["spec"]
        elif how == "stage renumbered":
            f.move("stages/0", "stages/7")
        elif how == "stage figure missing":
            del f["stages/0"].attrs["density"]
        elif how == "fractional wrong shape":
            del f["state/fractional"]
            f["state/fractional"] = np.zeros((3, 2))
    return dst


DAMAGE = {"no species group": "/species", "no state species": "/state/species",
          "species out of range": "/state/species", "negative species": "/state/species",
          "singular cell": "/state/cell", "nan cell": "/state/cell", "no spec": "spec",
          "stage renumbered": "/stages", "stage figure missing": "/stages/0",
          "fractional wrong shape": "/state/fractional"}


def test_damaged_run_files_exit_2_naming_file_and_part(tmp_path, capsys, finished):
    _, _, run0 = finished
    for k, (how, part) in enumerate(DAMAGE.items()):
        bad = _damage(run0, tmp_path / f"bad{k}.h5", how)
        commands = [["run", "--resume", bad], ["analyze", bad, "contacts"],
                    ["export", bad, "--out", tmp_path / "x.gsd"], ["plot", bad, "history", "--out", tmp_path / "x.png"]]
        if how == "stage figure missing":  # only what reads the stages back needs them
            commands = commands[:1]
        for args in commands:
            rc, _, err = cli(capsys, *args)
            assert rc == 2 and str(bad) in err and part in err, (how, args, err)
            assert len(err.strip().splitlines()) == 1, err


def test_failing_sweep_point_is_one_line_and_not_retried(tmp_path):
    from granular.sweep.run import run_point

    spec = {**spheres(), "initial": {"kind": "file", "path": str(tmp_path / "missing.h5")}}
    res = run_point(spec, str(tmp_path / "p.h5"))   # returned, not raised: Dask does not retry it
    assert res["action"] == "failed" and "missing.h5" in res["error"]
    sweep = write_json(tmp_path / "sweep.json", {"base": spheres(), "axes": {"seed": [1]},
                                                 "mode": "points", "points": [
                                                     {"initial": {"kind": "file", "path": str(tmp_path / "missing.h5")}}]})
    import socket

    other = socket.socket()   # another cluster's dashboard port: no warning for it either
    try:
        other.bind(("127.0.0.1", 8787))
        other.listen()
    except OSError:
        pass                  # held already
    try:
        proc = subprocess.run(granular_cmd("sweep", sweep, "--out", tmp_path / "out", "--quiet", "--workers", "1"),
                              capture_output=True, text=True, timeout=300)
    finally:
        other.close()
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and lines[0].startswith("granular: point") and "missing.h5" in lines[0], proc.stderr


def _read_only(*cmd, timeout=600):
    """Run ``cmd`` with the repository and $HOME on read-only bind mounts (a private mount
    namespace; root can write neither), so numba finds no cache locator."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not available")
    home = Path(os.environ.get("TMPDIR", "/tmp")) / f"granular-rohome-{os.getpid()}"
    home.mkdir(exist_ok=True)
    src = Path(granular.__file__).resolve().parents[1]  # the install granular is imported from
    script = (f"mount --bind {src} {src} && mount -o remount,bind,ro {src} && "
              f"mount --bind {ROOT} {ROOT} && mount -o remount,bind,ro {ROOT} && "
              f"mount --bind {home} {home} && mount -o remount,bind,ro {home} || exit 99; "
              f'cd {home} && HOME={home} XDG_CACHE_HOME={home}/.cache exec "$@"')
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    try:
        proc = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script, "sh",
                               *cmd], capture_output=True, text=True, timeout=timeout, env=env)
    finally:
        shutil.rmtree(home, ignore_errors=True)
    if proc.returncode == 99 or "unshare failed" in proc.stderr or "Operation not permitted" in proc.stderr:
        pytest.skip(f"no read-only bind mount here: {proc.stderr.strip()[:200]}")
    return proc


def test_numba_cache_unwritable_falls_back_to_no_cache():
    code = ("import granular.kernels.cell3, granular.kernels.pairs, granular.kernels.clip, "
            "granular.enthalpy; print('imported')")
    proc = _read_only(sys.executable, "-c", code)
    assert proc.returncode == 0 and "imported" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.slow
def test_numba_cache_unwritable_run(tmp_path):
    proc = _read_only(*granular_cmd("run", ROOT / "examples" / "spheres_small.json", "--json", "--quiet"))
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_messages_say_what_is_wrong(tmp_path, capsys, finished):
    _, _, run = finished
    secret = tmp_path / "notes.txt"
    secret.write_text("password=hunter2\nmore\n")
    spec = write_json(tmp_path / "s.json", {**spheres(), "initial": {"kind": "file", "path": str(secret),
                                                                     "format": "xyz"}})
    rc, _, err = cli(capsys, "run", spec)
    assert rc == 2 and "hunter2" not in err and str(secret) in err, err
    # a truncated run file: one line, the file named, no h5py dump
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(run.read_bytes()[:1000])
    rc, _, err = cli(capsys, "export", trunc, "--out", tmp_path / "x.gsd")
    assert rc == 2 and str(trunc) in err and len(err.strip().splitlines()) == 1, err
    # a folder is a folder, not "does not exist"
    (tmp_path / "dir.stl").mkdir()
    mspec = write_json(tmp_path / "m.json", {"seed": 1, "grains": [{"shape": {"kind": "mesh", "path": "dir.stl"},
                                                                     "count": 2}], "stress": {"pressure": 1e-3}})
    rc, _, err = cli(capsys, "validate", mspec)
    assert rc == 2 and "folder" in err and "does not exist" not in err, err
