"""granular.io.atomic: the one atomic-write helper, and every writer that uses it.

Issue #12: atomic writes were implemented four times, with different modes
(exported GSD 0640 beside HDF5 0644), predictable temporary names
(``.NAME.tmp-PID``), no refusal of a planted symbolic link, and fsync of the
folder in only one of them.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from conftest import require
from granular import registry
from granular.io import atomic
from granular.io.atomic import (UnsafeTargetError, atomic_path, atomic_write_bytes,
                                atomic_write_text, check_target, probe_writable)
from granular.io.hdf5 import RunFileError, check_writable, write_run
from granular.state import State


def _mode(path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


@pytest.fixture
def umask():
    """Set the process umask for one test (restored after it)."""
    old = os.umask(0o022)
    os.umask(old)
    yield os.umask
    os.umask(old)


def _state() -> State:
    rng = np.random.default_rng(0)
    shapes = [registry.create("shapes", {"kind": "sphere", "diameter": 1.0})]
    return State(4.0 * np.eye(3), rng.random((6, 3)), None, np.zeros(6, dtype=np.int64), shapes)


def _write_h5(path):
    state = _state()
    write_run(path, spec_json="{}", state=state, history={}, summary={"n_grains": state.n_grains},
              provenance={}, stages=[], complete=True)
    return path


def _write_gsd(path):
    require("gsd")
    from granular.export.gsd import write_gsd

    write_gsd(_state(), path)
    return path


def _write_xyz(path):
    from granular.export.xyz import write_xyz

    write_xyz(_state(), path)
    return path


def _write_png(path):
    require("matplotlib")
    from matplotlib.figure import Figure

    from granular.export.plot import save_figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1], [0, 1])
    save_figure(fig, path, dpi=20)
    return path


def _write_csv(path):
    from granular.sweep.run import _write_csv

    _write_csv(path, [{"a": 1, "b": None}], ["a", "b"])
    return path


WRITERS = {"hdf5": (_write_h5, "run.h5"), "gsd": (_write_gsd, "run.gsd"),
           "xyz": (_write_xyz, "run.xyz"), "figure": (_write_png, "run.png"),
           "csv": (_write_csv, "summary.csv"),
           "bytes": (lambda p: atomic_write_bytes(p, b"new\n"), "f.bin"),
           "text": (lambda p: atomic_write_text(p, "new\n"), "f.txt")}


# --------------------------------------------------------------------------- modes
@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077, 0o002])
@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_new_file_gets_the_umask_mode(tmp_path, umask, writer, mask):
    """A new file gets what a plain open() gives: 0o666 less the umask (GSD asked for 0640)."""
    umask(mask)
    write, name = WRITERS[writer]
    path = write(tmp_path / name)
    assert _mode(path) == 0o666 & ~mask, oct(_mode(path))


@pytest.mark.parametrize("writer", sorted(WRITERS))
@pytest.mark.parametrize("mode", [0o600, 0o640, 0o604])
def test_existing_file_keeps_its_mode(tmp_path, umask, writer, mode):
    umask(0o022)
    write, name = WRITERS[writer]
    path = tmp_path / name
    path.write_bytes(b"old")
    path.chmod(mode)
    write(path)
    assert path.read_bytes() != b"old"
    assert _mode(path) == mode, oct(_mode(path))


def test_gsd_export_and_hdf5_run_file_have_the_same_mode(tmp_path, umask):
    """The defect of issue #12: exported GSD was 0640 while the HDF5 beside it was 0644."""
    umask(0o022)
    h5 = _write_h5(tmp_path / "run.h5")
    gsd = _write_gsd(tmp_path / "run.gsd")
    png = _write_png(tmp_path / "run.png")
    assert _mode(gsd) == _mode(h5) == _mode(png) == 0o644


# --------------------------------------------------------------------------- links and odd targets
@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_planted_symlink_is_refused_and_its_file_untouched(tmp_path, writer):
    write, name = WRITERS[writer]
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    victim.chmod(0o600)
    link = tmp_path / name
    link.symlink_to(victim)
    with pytest.raises(UnsafeTargetError, match="symbolic link") as err:
        write(link)
    assert str(link) in str(err.value)
    assert victim.read_bytes() == b"precious" and _mode(victim) == 0o600
    assert link.is_symlink() and os.readlink(link) == str(victim)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "victim"])


def test_dangling_symlink_is_refused(tmp_path):
    link = tmp_path / "out.h5"
    link.symlink_to(tmp_path / "elsewhere.h5")
    with pytest.raises(UnsafeTargetError, match="symbolic link"):
        atomic_write_bytes(link, b"x")
    assert not (tmp_path / "elsewhere.h5").exists()


def test_check_writable_refuses_a_symlink_before_any_computing(tmp_path):
    victim = tmp_path / "victim.h5"
    victim.write_bytes(b"precious")
    (tmp_path / "out.h5").symlink_to(victim)
    with pytest.raises(RunFileError, match="out.h5: is a symbolic link"):
        check_writable(tmp_path / "out.h5")
    assert victim.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5", "victim.h5"]


def test_folder_fifo_and_missing_folder_are_refused(tmp_path):
    (tmp_path / "dir").mkdir()
    with pytest.raises(UnsafeTargetError, match="is a folder"):
        atomic_write_bytes(tmp_path / "dir", b"x")
    with pytest.raises(RunFileError, match="is a folder"):
        check_writable(tmp_path / "dir")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(UnsafeTargetError, match="not a regular file"):
        check_target(tmp_path / "fifo")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_bytes(tmp_path / "no" / "f.bin", b"x")
    with pytest.raises(RunFileError, match="folder .* does not exist"):
        check_writable(tmp_path / "no" / "f.h5")


# --------------------------------------------------------------------------- temporary names
def test_temporary_names_are_unpredictable_and_exclusive(tmp_path):
    target = tmp_path / "run.h5"
    names = []
    for _ in range(2):
        with atomic_path(target) as tmp:
            names.append(tmp.name)
            assert tmp.parent == tmp_path and tmp.exists() and tmp.stat().st_size == 0
            assert tmp.name.startswith(".run.h5" + atomic.TEMP_MARK)
            tmp.write_bytes(b"data")
    assert names[0] != names[1]
    assert str(os.getpid()) not in [n.rsplit("-", 1)[1] for n in names]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_file_planted_at_the_old_temporary_name_is_not_touched(tmp_path, writer):
    """The old writers used ``.NAME.tmp-PID``: they wrote through, then removed, what was there."""
    write, name = WRITERS[writer]
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    planted = tmp_path / f".{name}.tmp-{os.getpid()}"
    planted.symlink_to(victim)
    plain = tmp_path / f".{name}.tmp-{os.getpid()}-x"
    plain.write_bytes(b"mine")
    write(tmp_path / name)
    assert planted.is_symlink() and victim.read_bytes() == b"precious"
    assert plain.read_bytes() == b"mine"
    assert (tmp_path / name).is_file() and not (tmp_path / name).is_symlink()


def test_exclusive_creation_retries_on_a_taken_name(tmp_path, monkeypatch):
    tokens = iter(["a" * 32, "a" * 32, "b" * 32])
    monkeypatch.setattr(atomic.secrets, "token_hex", lambda n: next(tokens))
    taken = tmp_path / f".f.bin{atomic.TEMP_MARK}{'a' * 32}"
    taken.write_bytes(b"someone else's")
    with atomic_path(tmp_path / "f.bin") as tmp:
        assert tmp.name.endswith("b" * 32)
        tmp.write_bytes(b"x")
    assert taken.read_bytes() == b"someone else's"


# --------------------------------------------------------------------------- failure and durability
def test_an_error_inside_leaves_the_old_target_and_no_temporary(tmp_path):
    target = tmp_path / "run.h5"
    target.write_bytes(b"old")
    target.chmod(0o640)
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old" and _mode(target) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


def test_an_error_in_write_run_leaves_the_old_run_file(tmp_path):
    path = _write_h5(tmp_path / "run.h5")
    before = path.read_bytes()
    with pytest.raises(Exception):
        write_run(path, spec_json="{}", state=_state(), history={"bad": object()}, summary={},
                  provenance={}, stages=[], complete=True)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


def test_file_and_folder_are_synced_before_and_after_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", "folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", Path(dst).name))
        return real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    atomic_write_text(tmp_path / "f.txt", "hello")
    assert events == [("fsync", "file"), ("replace", "f.txt"), ("fsync", "folder")]
    assert (tmp_path / "f.txt").read_text() == "hello"


def test_probe_leaves_nothing_behind(tmp_path):
    probe_writable(tmp_path / "run.h5")
    check_writable(tmp_path / "run.h5")
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_match_the_sweep_cleaner(tmp_path):
    """What a killed writer leaves is still found by the sweep's cleaner (``.NAME.tmp-*``)."""
    from granular.sweep.run import _clean_temporaries

    target = tmp_path / "p.h5"
    tmp, fd = atomic._create_temporary(target)  # the state a SIGKILL inside the block leaves
    os.close(fd)
    assert tmp.name.startswith(".p.h5" + atomic.TEMP_MARK)
    _clean_temporaries(target)
    assert list(tmp_path.iterdir()) == []


def test_run_onto_a_planted_symlink_is_refused_before_computing(tmp_path):
    from conftest import EXAMPLES, run_cli

    victim = tmp_path / "victim.h5"
    victim.write_bytes(b"precious")
    link = tmp_path / "out.h5"
    link.symlink_to(victim)
    proc = run_cli("run", EXAMPLES / "spheres_small.json", "--out", link, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "out.h5: is a symbolic link" in proc.stderr and "Traceback" not in proc.stderr
    assert "stage 1/1" not in proc.stderr  # refused before the first iteration
    assert victim.read_bytes() == b"precious" and link.is_symlink()
