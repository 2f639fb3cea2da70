"""Carry out a sweep on Dask: one task per point, one HDF5 file per point, a summary table.

Each point runs ``granular.run(spec, out=DIR/<name>.h5)`` on a Dask worker.  The
files are the truth: which points are done, which resume from a checkpoint and
what the summary table says are all read back from ``DIR`` (granular writes
every file atomically, so a file is either absent, an earlier checkpoint or
the finished run).

Nothing here imports Dask until a sweep actually has points to run.
"""
from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from .spec import Point, load_sweep

__all__ = ["select", "sweep", "plan", "summary_table", "point_status", "run_point", "estimate_cost",
           "local_cluster", "WORKER_ENV", "COST_PER_GRAIN_S"]

#: Environment of LocalCluster workers: one thread per worker process, for numba
#: and every BLAS (the workers are the parallelism).
#: The statistical profiler (for the dashboard's profile page) is off: it takes the GIL
#: every 10 ms in a process that does nothing but run points.
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1", "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}

#: Rough CPU seconds per grain for ``--dry-run``'s estimate, by grain family.  Measured
#: on one core of a 2.6 GHz Xeon for N = 16–100 at p = 1e-3 and tolerance 1e-8
#: (see docs/sweeps.md); the real cost grows faster than N and depends on the
#: pressure, tolerance and seed, so read it as an order of magnitude.
COST_PER_GRAIN_S = {"sphere": 0.015, "polyhedron": 0.1}

#: Root attributes of a run file that are not summary figures.
_NOT_SUMMARY = {"format", "format_version", "spec", "provenance"}
#: Status of a point's file → what a sweep does with it.
ACTIONS = {"done": "skip", "missing": "run", "incomplete": "resume", "not-converged": "rerun",
           "unreadable": "rerun", "failed": "rerun"}


# --------------------------------------------------------------------------- files
def _error_file(path: Path) -> Path:
    return path.with_name(path.stem + ".error")


def point_status(path: str | Path, spec=None) -> str:
    """What is on disk for one point.

    ``"missing"``, ``"done"`` (complete and converged), ``"not-converged"``
    (complete, not converged), ``"incomplete"`` (a checkpoint to resume from),
    ``"unreadable"`` (not a readable granular run file, or unfinished without a
    checkpoint), ``"mismatch"`` (a run of a different spec than ``spec``), or
    ``"failed"`` (no usable file, an error recorded by an earlier sweep).
    """
    from ..io.hdf5 import RunFileError, open_run

    path = Path(path)
    if not path.exists():
        return "failed" if _error_file(path).exists() else "missing"
    try:
        with open_run(path, check=False) as f:  # the root attributes are what is read here
            complete = bool(f.attrs.get("complete", False))
            converged = bool(f.attrs.get("converged", False))
            has_ck = "checkpoint" in f
            stored = f.attrs.get("spec")
    except (RunFileError, OSError):
        return "unreadable"
    if spec is not None:
        from ..spec import same_spec

        if isinstance(stored, bytes):
            stored = stored.decode()
        if stored is None:
            return "unreadable"
        # compared self-contained and normalized: a file written before a plugin gained a
        # defaulted parameter is still a run of this spec; a mesh edited since is not
        if same_spec(stored, spec) is not None:
            return "mismatch"
    if complete:
        return "done" if converged else "not-converged"
    return "incomplete" if has_ck else "unreadable"


def _clean_temporaries(path: Path) -> None:
    """Remove what a killed writer of ``path`` left behind (granular's temp and probe files)."""
    for pattern in (f".{path.name}.tmp-*", f".{path.name}.probe-*"):
        for stale in path.parent.glob(pattern):
            with contextlib.suppress(OSError):
                stale.unlink()


def _write_atomic(path: Path, write) -> None:
    """``write(tmp)`` then ``tmp`` replaces ``path`` (:func:`granular.io.atomic.atomic_path`)."""
    from ..io.atomic import atomic_path

    with atomic_path(path) as tmp:
        write(tmp)


# --------------------------------------------------------------------------- the task
def run_point(spec_data: dict, path: str) -> dict:
    """Run one point on a worker (the Dask task).

    Decides at run time, from the file, whether to start afresh or resume a
    checkpoint, so a point rescheduled after its worker died continues where
    the last checkpoint left it.
    """
    import granular
    from granular.spec import RunSpec

    from granular.io.atomic import FileInUseError, locked
    from granular.io.hdf5 import RunFileError
    from granular.spec import SpecError

    t0, c0 = time.perf_counter(), time.thread_time()
    info = {"pid": os.getpid()}
    try:
        spec = RunSpec.from_data(spec_data, source=Path(path).name)
        path = Path(path)
        # the point's file is locked before its temporaries are cleaned: a second sweep on
        # the same folder is refused this point instead of deleting a running writer's files
        with locked(path, "run file"):
            status = point_status(path, spec)
            info["status_before"] = status
            if status == "done":
                return dict(info, action="skip", converged=True, wall_s=0.0, cpu_s=0.0)
            if status == "mismatch":
                raise RunFileError(f"{path}: holds a run of a different spec")
            _clean_temporaries(path)
            resume = status == "incomplete"
            result = granular.run(spec, out=path, resume=resume)
    except (SpecError, RunFileError, FileInUseError, ValueError, ArithmeticError, NotImplementedError) as exc:
        # deterministic: the same spec fails the same way again, so the point is reported
        # failed (one line) rather than raised (Dask would retry it and log a traceback)
        return dict(info, action="failed", converged=False, error=f"{type(exc).__name__}: "
                    f"{' '.join(str(exc).split())}", wall_s=time.perf_counter() - t0,
                    cpu_s=time.thread_time() - c0)
    with contextlib.suppress(OSError):
        _error_file(path).unlink()
    failed = getattr(result, "analysis_errors", None) or {}
    if failed:
        return dict(info, action="failed", converged=bool(result.summary["converged"]),
                    error="; ".join(f"analysis {k} failed: {m}" for k, m in failed.items()),
                    wall_s=time.perf_counter() - t0, cpu_s=time.thread_time() - c0)
    return dict(info, action="resume" if resume else "run", converged=bool(result.summary["converged"]),
                wall_s=time.perf_counter() - t0, cpu_s=time.thread_time() - c0)


# --------------------------------------------------------------------------- planning
def estimate_cost(spec) -> float:
    """Rough CPU seconds of one run: Σ grains × :data:`COST_PER_GRAIN_S` of their family,
    × (N/100)^0.3 (iterations grow with N), × the protocol's stages (the first in full, each
    later one at the protocol's ``stage_cost``: 1 for a pressure ladder, 0.2 for a shear step)."""
    from .. import registry

    total, n = 0.0, 0
    for g in spec.grains:
        fam = "sphere" if g.shape["kind"] == "sphere" else "polyhedron"
        total += g.count * COST_PER_GRAIN_S[fam]
        n += g.count
    total *= max(n / 100.0, 1.0) ** 0.3
    import numpy as np

    proto = registry.create("protocols", spec.protocol)
    n_stages = len(proto.stages(spec.stress.pressure, np.asarray(spec.stress.deviatoric, dtype=float)))
    return total * (1.0 + proto.stage_cost * (n_stages - 1))


def _param_value(v: Any):
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return v


def varied(points: list[Point]) -> list[str]:
    """The parameters the sweep varies (dotted paths), in the order the points first name them."""
    cols: list[str] = []
    for p in points:
        cols += [k for k in p.params if k not in cols]
    return cols


def _same_value(a, b) -> bool:
    """``a`` and ``b`` are the same parameter value: numbers by value (1 is 1.0, a bool is not
    a number), objects and lists element by element, anything else by equality."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_value(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def select(points: list[Point], only: dict | None) -> list[Point]:
    """The points whose parameters take one of the listed values for every key of ``only``.

    ``only`` maps a varied parameter (its dotted path, as in the sweep's axes or points) to a
    list of values (a single value is a list of one); ``None`` or ``{}`` selects every point.  A
    key that the sweep does not vary, a value that no point has, or conditions that no point
    meets together are errors naming them (a typo would otherwise select nothing).
    """
    if not only:
        return list(points)
    only = {k: (list(v) if isinstance(v, (list, tuple)) else [v]) for k, v in only.items()}
    names = varied(points)
    for key, values in only.items():
        if key not in names:
            raise ValueError(f"--only {key}: not a parameter this sweep varies "
                             f"({', '.join(sorted(names)) or 'none'})")
        for v in values:
            if not any(key in p.params and _same_value(p.params[key], v) for p in points):
                raise ValueError(f"--only {key}={json.dumps(v)}: no point of the sweep has this value")
    chosen = [p for p in points
              if all(key in p.params and any(_same_value(p.params[key], v) for v in values)
                     for key, values in only.items())]
    if not chosen:
        raise ValueError("--only " + " ".join(f"{k}={','.join(json.dumps(v) for v in vs)}" for k, vs in only.items())
                         + ": no point has all of these values")
    return chosen


def plan(spec, out, only: dict | None = None) -> list[dict]:
    """Every point with its status on disk, the action a sweep takes and its estimated cost
    (``"not selected"`` for a point that ``only`` leaves out, see :func:`select`)."""
    _, points = load_sweep(spec)
    chosen = {p.name for p in select(points, only)}
    out = Path(out)
    rows = []
    for p in points:
        st = point_status(out / p.file, p.spec)
        # a mismatched file refuses the whole sweep, selected or not: the plan says so
        action = ACTIONS.get(st, "error") if p.name in chosen or st == "mismatch" else "not selected"
        rows.append({"point": p.index, "name": p.name, **{k: _param_value(v) for k, v in p.params.items()},
                     "n_grains": p.spec.n_grains, "status": st, "action": action,
                     "estimated_s": estimate_cost(p.spec)})
    return rows


# --------------------------------------------------------------------------- the table
class SweepTable(list):
    """The summary as a list of dicts (when pandas is not installed); ``.attrs`` as a DataFrame's."""

    attrs: dict


def _scalar(v):
    import numpy as np

    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, str) and v == "null":
        return None
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, np.ndarray):
        return json.dumps(v.tolist())
    return json.dumps(v)


def _read_summary(path: Path) -> dict:
    """Root summary attributes, plus every scalar of ``/analysis/<kind>`` as ``kind.key``."""
    import h5py

    from ..io.hdf5 import open_run

    with open_run(path) as f:
        out = {k: _scalar(v) for k, v in f.attrs.items() if k not in _NOT_SUMMARY}
        an = f.get("analysis")
        if an is not None:
            for kind in an:
                g = an[kind]
                if not isinstance(g, h5py.Group):
                    continue
                for key, val in g.attrs.items():
                    v = _scalar(val)
                    if isinstance(v, (bool, int, float)) or v is None:
                        out[f"{kind}.{key}"] = v
        return out


def summary_table(spec, out, write: bool = True):
    """The sweep's summary, rebuilt from the files in ``out``: one row per point.

    Columns: ``point``, ``name``, the varied parameters (dotted paths; objects as
    JSON), ``status`` (``converged``, ``not converged``, ``incomplete``,
    ``missing``, ``failed``, ``unreadable``, ``mismatch``), the run's summary
    figures (the HDF5 root attributes: ``n_grains``, ``density``,
    ``pressure_ratio``, ``iterations``, ``wall_time_s``, ``converged`` …),
    ``error`` and ``file``.  With ``write``, also stores ``out/summary.csv``
    (and ``out/summary.parquet`` when pyarrow is importable), atomically.

    Returns a pandas DataFrame if pandas is installed, else a list of dicts.
    """
    sweep_spec, points = load_sweep(spec)
    out = Path(out)
    if write and not out.is_dir():
        from ..io.hdf5 import RunFileError

        raise RunFileError(f"{out}: no such folder")
    if write:
        _refuse_inputs_as_outputs(spec, sweep_spec, points, out)
    return _table(points, out, write)


def _table(points: list[Point], out: Path, write: bool = True):
    from ..results import SUMMARY_KEYS

    rows = []
    for p in points:
        path = out / p.file
        st = point_status(path, p.spec)
        row = {"point": p.index, "name": p.name, **{k: _param_value(v) for k, v in p.params.items()}}
        row["status"] = {"done": "converged", "not-converged": "not converged"}.get(st, st)
        if st in ("done", "not-converged", "incomplete", "mismatch"):
            with contextlib.suppress(Exception):
                summ = _read_summary(path)
                summ.pop("complete", None)
                row.update({k: summ[k] for k in SUMMARY_KEYS if k in summ})
                row.update({k: summ[k] for k in sorted(summ) if k not in row})
        err = _error_file(path)
        row["error"] = err.read_text().strip() if err.exists() and st != "done" else None
        row["file"] = p.file
        rows.append(row)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    rows = [{c: r.get(c) for c in columns} for r in rows]
    if write:
        _write_csv(out / "summary.csv", rows, columns)
    try:
        import pandas as pd
    except ImportError:
        table = SweepTable(rows)
        table.attrs = {}
        return table
    df = pd.DataFrame(rows, columns=columns)
    if write:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            pass
        else:
            _write_atomic(out / "summary.parquet", lambda tmp: df.to_parquet(tmp, index=False))
    return df


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=columns)
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    _write_atomic(path, write)


# --------------------------------------------------------------------------- clusters
def local_cluster(workers: int | None = None, **kwargs):
    """A ``distributed.LocalCluster`` for sweeps: ``workers`` single-threaded worker
    processes (default: one per core), numba/BLAS threads pinned to 1, the dashboard on a
    free port (at distributed's fixed 8787 a second cluster on the machine — another sweep —
    warns on stderr)."""
    import logging

    import dask.system
    from distributed import LocalCluster

    n = int(workers or dask.system.CPU_COUNT or 1)
    opts = dict(n_workers=n, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                dashboard_address=":0", silence_logs=logging.ERROR)
    opts.update(kwargs)
    return LocalCluster(**opts)


@contextlib.contextmanager
def _client(client=None, scheduler: str | None = None, workers: int | None = None):
    if client is not None:
        yield client
        return
    from distributed import Client

    if scheduler:
        c = Client(scheduler)
        try:
            yield c
        finally:
            c.close()
        return
    cluster = local_cluster(workers)
    try:
        c = Client(cluster)
        try:
            yield c
        finally:
            c.close()
    finally:
        cluster.close()


# --------------------------------------------------------------------------- progress
class _Display:
    """tqdm on stderr: points done / running / failed and time per point."""

    def __init__(self, total: int, skipped: int, enabled: bool):
        self.bar = None
        self.walls: list[float] = []
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, file=sys.stderr, unit="pt", dynamic_ncols=True,
                            desc=f"sweep ({skipped} done before)" if skipped else "sweep",
                            bar_format="{desc}: {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}")
        self.done = self.failed = self.running = 0

    def update(self, finished: int = 0, running: int | None = None):
        if running is not None:
            self.running = running
        if self.bar is None:
            return
        per = f"{sum(self.walls) / len(self.walls):.1f}s/pt" if self.walls else "-"
        self.bar.set_postfix_str(f"done={self.done} running={self.running} failed={self.failed} "
                                 f"time/pt={per}", refresh=False)
        self.bar.update(finished)
        self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _running(client, keys: set) -> int | None:
    """Points executing now: per worker, our tasks assigned to it, at most its thread count."""
    try:
        proc = client.processing()
        nth = client.nthreads()
    except Exception:  # pragma: no cover - a display figure, never fatal
        return None
    return sum(min(sum(1 for k in ks if k in keys), nth.get(w, 1)) for w, ks in proc.items())


# --------------------------------------------------------------------------- the sweep
def sweep(spec, out, client=None, *, scheduler: str | None = None, workers: int | None = None,
          progress: bool = False, retries: int | None = None, only: dict | None = None):
    """Run every point of a sweep that is not already done, then rebuild the summary.

    Parameters
    ----------
    spec : SweepSpec, dict or path
        The sweep spec (a JSON file, its data, or a model).
    out : path
        Folder for the per-point HDF5 files and ``summary.csv`` (created if needed).
    client : distributed.Client, optional
        Run on this client's cluster.  Without one, ``scheduler`` (an address) is
        connected to, or a :func:`local_cluster` of ``workers`` processes is started
        and closed again.  No cluster starts when every point is already done.
    progress : bool
        Show a progress display on stderr.
    retries : int, optional
        Times Dask retries a point that raised (default: the spec's ``retries``).
    only : dict, optional
        Run only the points this selects (:func:`select`: dotted path → list of values);
        the summary still lists every point, the others with their status on disk, and
        ``.attrs["selected"]`` names the selected points.

    Returns
    -------
    pandas.DataFrame or list of dict
        The summary table (see :func:`summary_table`); ``.attrs`` holds the
        names of the points this call ``ran``, ``resumed``, ``skipped`` and saw
        ``failed`` (name → error), and the ``wall_s`` and ``cpu_s`` (CPU time of
        the task's thread) of each point it ran.
    """
    from ..io.hdf5 import RunFileError, check_writable

    sweep_spec, points = load_sweep(spec)
    chosen = {p.name for p in select(points, only)}
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFileError(f"{out}: is not a folder")
    _refuse_inputs_as_outputs(spec, sweep_spec, points, out)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "summary.csv")
    out = out.resolve()
    status = {p.name: point_status(out / p.file, p.spec) for p in points}
    bad = [p for p in points if status[p.name] == "mismatch"]
    if bad:
        names = ", ".join(str(out / p.file) for p in bad[:5]) + (" …" if len(bad) > 5 else "")
        raise RunFileError(f"{len(bad)} file{'s' * (len(bad) > 1)} in {out} hold a run of a different "
                           f"spec than the sweep's point of that name ({names}); use another --out "
                           "or remove them")
    todo = [p for p in points if status[p.name] != "done" and p.name in chosen]
    report = {"ran": [], "resumed": [], "skipped": [p.name for p in points if status[p.name] == "done"],
              "failed": {}, "wall_s": {}, "cpu_s": {},
              "selected": [p.name for p in points if p.name in chosen]}
    retries = sweep_spec.retries if retries is None else int(retries)
    if todo:
        with _client(client, scheduler, workers) as c:
            _execute(c, todo, out, retries, report, progress, len(report["skipped"]))
    table = _table(points, out)
    table.attrs.update(report)
    return table


def _refuse_inputs_as_outputs(spec, sweep_spec, points, out: Path) -> None:
    """Refuse a sweep whose outputs (a point's file, ``summary.csv``, ``summary.parquet``)
    would replace its own sweep spec or base file, before anything runs."""
    from ..io.atomic import refuse_same

    inputs = []
    if isinstance(spec, (str, Path)):
        inputs.append(("the sweep spec", Path(spec)))
        if isinstance(sweep_spec.base, str):
            base = Path(sweep_spec.base)
            inputs.append(("the sweep's base spec", base if base.is_absolute() else Path(spec).parent / base))
    outputs = [out / "summary.csv", out / "summary.parquet", *(out / p.file for p in points)]
    for o in outputs:
        refuse_same(o, *inputs, option=f"the sweep's output {o.name}")


def _execute(client, todo: list[Point], out: Path, retries: int, report: dict, progress: bool,
             skipped: int) -> None:
    from distributed import wait

    token = uuid.uuid4().hex[:8]
    futures = {}
    for p in todo:
        key = f"granular-sweep-{p.name}-{token}"
        f = client.submit(run_point, p.spec.model_dump(mode="json"), str(out / p.file), key=key,
                          retries=retries, pure=False)
        futures[f] = p
    display = _Display(len(todo), skipped, progress)
    pending = set(futures)
    keys = {f.key for f in futures}
    last_poll = 0.0
    try:
        display.update(0, 0)
        while pending:
            try:
                done, _ = wait(list(pending), timeout=1.0, return_when="FIRST_COMPLETED")
            except (TimeoutError, asyncio.TimeoutError):
                done = set()
            finished = 0
            for f in done:
                p = futures[f]
                pending.discard(f)
                keys.discard(f.key)
                finished += 1
                if f.status == "finished" and f.result()["action"] == "failed":
                    msg = f.result()["error"]
                    report["failed"][p.name] = msg
                    display.failed += 1
                    with contextlib.suppress(OSError):
                        _write_atomic(_error_file(out / p.file), lambda tmp, m=msg: Path(tmp).write_text(m + "\n"))
                elif f.status == "finished":
                    res = f.result()
                    if res["action"] == "skip":
                        report["skipped"].append(p.name)
                    else:
                        report["resumed" if res["action"] == "resume" else "ran"].append(p.name)
                        report["wall_s"][p.name] = res["wall_s"]
                        report["cpu_s"][p.name] = res["cpu_s"]
                        display.walls.append(res["wall_s"])
                    display.done += 1
                else:
                    exc = f.exception()
                    msg = f"{type(exc).__name__}: {exc}"
                    report["failed"][p.name] = msg
                    display.failed += 1
                    with contextlib.suppress(OSError):
                        _write_atomic(_error_file(out / p.file), lambda tmp, m=msg: Path(tmp).write_text(m + "\n"))
                f.release()
            now = time.perf_counter()
            running = None
            if display.bar is not None and (finished or now - last_poll > 2.0):
                running = _running(client, keys)
                last_poll = now
            display.update(finished, running)
    finally:
        display.close()
        for f in pending:
            f.cancel()
