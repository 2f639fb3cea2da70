"""Checkpoints and ``--resume``: kill a real run with SIGKILL, resume it, and get
bit for bit the state of an uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from granular.results import SUMMARY_KEYS

from conftest import EXAMPLES, granular_cmd, last_json_line, run_cli, sphere_spec, write_json


def _peek(path):
    """``(complete, has_mid_stage_checkpoint, checkpoint_iterations)`` of a run file, or None
    while it does not exist (or is unreadable)."""
    import h5py

    if not path.exists():
        return None
    try:
        with h5py.File(path, "r") as f:
            ck = f.get("checkpoint")
            has = ck is not None and "x" in ck
            its = int(ck.attrs["iterations"]) if has else -1
            return bool(f.attrs["complete"]), has, its
    except (OSError, KeyError):
        return None


def _final(path):
    import h5py

    with h5py.File(path, "r") as f:
        return (f["state/fractional"][()], f["state/cell"][()], bool(f.attrs["complete"]),
                {k: f.attrs[k] for k in SUMMARY_KEYS})


def _kill_mid_run(spec_path, out, n_checkpoints=2, timeout=120.0):
    """Start ``granular run``; SIGKILL it once ``n_checkpoints`` distinct mid-stage checkpoints
    have been seen in ``out`` (the file was replaced at least that often)."""
    proc = subprocess.Popen(granular_cmd("run", spec_path, "--out", out, "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = set()
    t0 = time.perf_counter()
    try:
        while time.perf_counter() - t0 < timeout:
            if proc.poll() is not None:
                out_, err = proc.communicate()
                pytest.fail(f"run ended (rc {proc.returncode}) before {n_checkpoints} checkpoints "
                            f"were seen ({sorted(seen)}): make the spec slower\n{err[-2000:]}")
            st = _peek(out)
            if st is not None and not st[0] and st[1]:
                seen.add(st[2])
                if len(seen) >= n_checkpoints:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait(timeout=30)
                    assert proc.returncode == -signal.SIGKILL
                    return sorted(seen)
            time.sleep(0.02)
        pytest.fail("no checkpoint appeared in time")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def _kill_and_resume(tmp_path, spec_data, n_checkpoints=2):
    from granular.io.hdf5 import read_run

    spec = write_json(tmp_path / "spec.json", spec_data)
    ref = tmp_path / "ref" / "r.h5"
    ref.parent.mkdir()
    full = run_cli("run", spec, "--out", ref, "--quiet", "--json", timeout=900)
    assert full.returncode == 0, full.stderr
    killed = tmp_path / "killed" / "r.h5"
    killed.parent.mkdir()
    _kill_mid_run(spec, killed, n_checkpoints)
    # the target survived the kill as a valid, unfinished granular run file
    data = read_run(killed)
    assert data["format"] == "granular-run" and data["complete"] is False
    assert "checkpoint" in data and "x" in data["checkpoint"]
    leftovers = [p.name for p in killed.parent.iterdir() if p.name != "r.h5"]
    # a killed writer may leave its temporary and its (released) lock file, nothing else
    assert all(name.startswith(".r.h5.tmp-") or name == ".r.h5.lock" for name in leftovers), leftovers
    cpu_at_checkpoint = float(data["checkpoint"]["cpu_time_s"])
    assert 0.0 < cpu_at_checkpoint < float("inf")
    resumed = run_cli("run", "--resume", killed, "--json", "--quiet", timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr == ""
    s_ref, s_res = last_json_line(full.stdout), last_json_line(resumed.stdout)
    f_ref, c_ref, done_ref, _ = _final(ref)
    f_res, c_res, done_res, _ = _final(killed)
    assert done_ref and done_res
    assert np.array_equal(c_res, c_ref), "cell differs after resume"
    assert np.array_equal(f_res, f_ref), "lattice coordinates differ after resume"
    assert s_res["converged"] and s_ref["converged"]
    assert s_res["iterations"] == s_ref["iterations"]
    assert s_res["density"] == s_ref["density"] and s_res["pressure_ratio"] == s_ref["pressure_ratio"]
    assert "checkpoint" not in read_run(killed)
    # CPU time is counted over the sittings, like the wall time
    assert 0.0 < s_ref["cpu_time_s"] < float("inf")
    assert cpu_at_checkpoint < s_res["cpu_time_s"] < float("inf")


def test_resume_of_a_checkpoint_without_cpu_time(tmp_path):
    """A file written before CPU time was recorded resumes, and says its CPU time is unknown."""
    import h5py

    spec = write_json(tmp_path / "spec.json", sphere_spec(100, 100, seed=7, pressure=1e-4,
                                                          output={"checkpoint_interval_s": 0.2}))
    killed = tmp_path / "r.h5"
    _kill_mid_run(spec, killed, 1)
    with h5py.File(killed, "r+") as f:
        del f["checkpoint"].attrs["cpu_time_s"]
    resumed = run_cli("run", "--resume", killed, "--json", "--quiet", timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    s = last_json_line(resumed.stdout)
    assert s["converged"]
    cpu = s["cpu_time_s"]
    assert cpu is None or cpu != cpu, cpu  # unknown: null (or NaN), not a part counted as the whole


def test_kill_and_resume_small(tmp_path):
    """200 spheres, checkpoints every 0.2 s (~2-3 s of minimization; 64 spheres at p = 1e-3 now
    jam in 0.15 s, before a second checkpoint)."""
    spec = sphere_spec(100, 100, seed=7, pressure=1e-4, output={"checkpoint_interval_s": 0.2})
    _kill_and_resume(tmp_path, spec, n_checkpoints=2)


@pytest.mark.slow
def test_kill_and_resume_400(tmp_path):
    """400 spheres at p = 1e-4 (~10-20 s), killed after three checkpoints."""
    spec = sphere_spec(200, 200, seed=5, pressure=1e-4, output={"checkpoint_interval_s": 0.2})
    _kill_and_resume(tmp_path, spec, n_checkpoints=3)


def test_resume_complete_file_returns_summary(tmp_path):
    out = tmp_path / "r.h5"
    first = run_cli("run", EXAMPLES / "spheres_small.json", "--out", out, "--json", "--quiet", timeout=300)
    assert first.returncode == 0, first.stderr
    mtime = os.stat(out).st_mtime_ns
    again = run_cli("run", "--resume", out, "--json", "--quiet", timeout=300)
    assert again.returncode == 0, again.stderr
    a, b = last_json_line(first.stdout), last_json_line(again.stdout)
    for key in SUMMARY_KEYS:
        assert b[key] == a[key], key
    assert os.stat(out).st_mtime_ns == mtime        # nothing recomputed or rewritten


def _assert_refused(proc, path):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert str(path) in proc.stderr
    assert proc.stderr.strip().count("\n") == 0      # one line


def test_resume_foreign_hdf5(tmp_path):
    import h5py

    path = tmp_path / "foreign.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("data", data=np.arange(10))
        f.attrs["creator"] = "someone else"
    proc = run_cli("run", "--resume", path, "--json", "--quiet", timeout=120)
    _assert_refused(proc, path)
    assert "granular run file" in proc.stderr


def test_resume_garbage_bytes(tmp_path):
    path = tmp_path / "garbage.h5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + os.urandom(200))
    _assert_refused(run_cli("run", "--resume", path, "--quiet", timeout=120), path)


def test_resume_truncated_run_file(tmp_path):
    out = tmp_path / "r.h5"
    spec = write_json(tmp_path / "s.json", sphere_spec(4, 4, convergence={"max_iterations": 3}))
    proc = run_cli("run", spec, "--out", out, "--quiet", timeout=300)
    assert proc.returncode in (0, 1), proc.stderr
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    _assert_refused(run_cli("run", "--resume", out, "--quiet", timeout=120), out)


def test_resume_missing_file(tmp_path):
    path = tmp_path / "nothing.h5"
    _assert_refused(run_cli("run", "--resume", path, "--quiet", timeout=120), path)
