"""The HDF5 run file (h5py), written atomically.

Schema (version 1)
------------------
``/state/cell``            (3, 3) float64, columns are lattice vectors ``h``
``/state/positions``       (N, 3) float64, Cartesian centroids ``h s`` (``s`` wrapped into [0, 1))
``/state/fractional``      (N, 3) float64, the lattice coordinates ``s`` themselves
``/state/orientations``    (N, 4) float64, quaternions ``(w, x, y, z)`` body → lab (only when grains have orientations)
``/state/species``         (N,) int64, species index ``k``
``/species/<k>``           attributes ``kind``, ``spec`` (JSON) and the shape's size (``diameter``);
                           datasets ``vertices`` (V, 3) body frame and ``faces``/``face_offsets`` for polyhedra
``/history/<column>``      1-D arrays, one entry per recorded iteration (see ``HISTORY_COLUMNS``)
``/stages/<k>``            attributes: that stage's summary; datasets ``cell_matrix`` (h),
                           ``fractional`` (and ``orientations``): the stage's final state
``/checkpoint``            present while a run is unfinished: what ``--resume`` needs
``/analysis/<name>``       results of the analyses the spec lists (datasets and attributes)
root attributes            ``format`` = "granular-run", ``format_version`` = 1, ``spec`` (JSON),
                           ``complete`` (bool), ``provenance`` (JSON), and the summary figures
                           (``n_grains``, ``density``, ``pressure_ext``, ``pressure_ratio``, ...)

Every write goes to a temporary file in the same folder, is flushed to disk
and then renamed over the target, so a reader (or a run killed at any
moment) sees either the previous complete file or the new one.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FORMAT = "granular-run"
FORMAT_VERSION = 1


class RunFileError(ValueError):
    """A file is not a readable granular run file; the message names it."""


def _attr(v):
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v)
    if v is None:
        return "null"
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, str) and (v[:1] in '[{"' or v == "null"):
        return json.dumps(v)  # a text that would read back as JSON is stored quoted
    return v


def check_writable(path: str | Path) -> Path:
    """Fail early (before any computing) if ``path`` cannot be written.

    Refuses what :func:`granular.io.atomic.atomic_path` would refuse (a
    symbolic link, a folder, a missing folder) and probes the folder with an
    exclusively created, unpredictably named temporary file."""
    from .atomic import UnsafeTargetError, probe_writable

    path = Path(path)
    try:
        probe_writable(path)
    except (UnsafeTargetError, FileNotFoundError) as exc:
        raise RunFileError(f"{path}: {exc.strerror}") from None
    except OSError as exc:
        folder = path.parent if str(path.parent) else Path(".")
        raise RunFileError(f"{path}: cannot write to {folder}: {exc.strerror}") from None
    return path


def write_run(path: str | Path, *, spec_json: str, state, history: dict, summary: dict,
              provenance: dict, stages: list, complete: bool, checkpoint: dict | None = None,
              analysis: dict | None = None, stage_states: list | None = None) -> None:
    """Write a run file atomically (:func:`granular.io.atomic.atomic_path`: exclusive
    temporary, fsync, rename, folder fsync; an existing file keeps its mode)."""
    import h5py

    from .atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["spec"] = spec_json
            f.attrs["complete"] = bool(complete)
            f.attrs["provenance"] = json.dumps(provenance)
            for k, v in summary.items():
                f.attrs[k] = _attr(v)
            _write_state(f.create_group("state"), state)
            sp = f.create_group("species")
            for k, shape in enumerate(state.shapes):
                g = sp.create_group(str(k))
                for key, val in shape.species_record().items():
                    if isinstance(val, np.ndarray):
                        g.create_dataset(key, data=val)
                    else:
                        g.attrs[key] = _attr(val)
            hg = f.create_group("history")
            for col, arr in history.items():
                hg.create_dataset(col, data=np.asarray(arr))
            sg = f.create_group("stages")
            for k, st in enumerate(stages):
                g = sg.create_group(str(k))
                for key, val in st.items():
                    g.attrs[key] = _attr(val)
                if stage_states is not None and k < len(stage_states) and stage_states[k] is not None:
                    for key, arr in stage_states[k].items():
                        if arr is not None:
                            g.create_dataset(key, data=arr)
            if checkpoint is not None:
                cg = f.create_group("checkpoint")
                _write_tree(cg, checkpoint)
            if analysis:
                _write_tree(f.create_group("analysis"), analysis)
            f.flush()


def _write_state(g, state):
    w = state.wrapped()
    g.create_dataset("cell", data=w.cell)
    g.create_dataset("positions", data=w.positions)
    g.create_dataset("fractional", data=state.fractional)
    g.create_dataset("species", data=w.species)
    if w.orientations is not None:
        g.create_dataset("orientations", data=w.orientations)


def _write_tree(g, tree: dict):
    for k, v in tree.items():
        if isinstance(v, dict):
            _write_tree(g.create_group(k), v)
        elif isinstance(v, np.ndarray) and v.ndim > 0:
            g.create_dataset(k, data=v)
        else:
            g.attrs[k] = _attr(v)


def _read_tree(g) -> dict:
    import h5py

    out = {k: _parse(v) for k, v in g.attrs.items()}
    for k, v in g.items():
        out[k] = _read_tree(v) if isinstance(v, h5py.Group) else v[()]
    return out


def _parse(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in '[{"' or v == "null":
        try:
            return json.loads(v)
        except (json.JSONDecodeError, TypeError):
            return v
    if isinstance(v, np.generic):
        return v.item()
    return v


#: Largest run file opened (h5py reads lazily; the cap only refuses absurd inputs).
MAX_RUN_FILE_BYTES = 1 << 40


def open_run(path: str | Path, check: bool = True):
    """Open a run file for reading, with clear errors for missing, non-regular (a folder,
    FIFO or device), truncated, foreign or (with ``check``) damaged files (:func:`check_run`;
    without it only the format and the three state datasets are required: for readers of
    the root attributes alone, such as a sweep's status of its files)."""
    import h5py

    from .inputs import InputFileError, check_input

    path = Path(path)
    try:
        check_input(path, "", MAX_RUN_FILE_BYTES)
    except InputFileError as exc:
        raise RunFileError(str(exc).replace("cannot read: does not exist", "no such file")) from None
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        why = " ".join(str(exc).split())
        why = why.split("(", 1)[-1].rstrip(")") if "(" in why else why
        raise RunFileError(f"{path}: not a readable HDF5 file (truncated or foreign?): {why}") from None
    try:
        if f.attrs.get("format") != FORMAT:
            raise RunFileError(f"{path}: not a granular run file (no format='{FORMAT}' attribute)")
        if check:
            check_run(f, path)
        else:
            for req in ("state/cell", "state/fractional", "state/species"):
                if req not in f:
                    raise RunFileError(f"{path}: granular run file lacks /{req}")
    except BaseException:
        f.close()
        raise
    return f


def _damaged(path, part: str, why: str) -> RunFileError:
    return RunFileError(f"{path}: damaged run file: {part} {why}")


def check_run(f, path) -> None:
    """Refuse a run file whose parts are missing or inconsistent, naming the part.

    Checked: ``/state`` (``cell`` a finite, non-singular 3×3 matrix; ``fractional`` (N, 3)
    finite; ``species`` (N,) integers naming a group of ``/species``; ``orientations``
    (N, 4) finite and non-zero), ``/species/<k>`` for k = 0 … K-1 with their ``spec``,
    the ``spec`` attribute, ``/stages/<k>`` numbered 0 … S-1, ``/history`` columns of one
    length, and ``/checkpoint``'s counters.

    Raises
    ------
    RunFileError
        "PATH: damaged run file: PART ..." for the first problem found.
    """
    import h5py

    for req in ("state/cell", "state/fractional", "state/species"):
        if req not in f or not isinstance(f[req], h5py.Dataset):
            raise RunFileError(f"{path}: granular run file lacks /{req}")
    if "spec" not in f.attrs:
        raise _damaged(path, "the root", "lacks the 'spec' attribute (the run's spec)")
    cell = np.asarray(f["state/cell"][()])
    if cell.shape != (3, 3) or not np.issubdtype(cell.dtype, np.floating):
        raise _damaged(path, "/state/cell", f"is {cell.shape} {cell.dtype}, not a 3×3 float matrix")
    if not np.all(np.isfinite(cell)):
        raise _damaged(path, "/state/cell", "holds non-finite numbers")
    norms = np.linalg.norm(cell, axis=0)
    det = float(np.linalg.det(cell))
    if not det > 1e-12 * float(np.prod(norms)):
        raise _damaged(path, "/state/cell", f"is singular or left-handed (det h = {det:.3g})")
    frac = f["state/fractional"]
    if frac.ndim != 2 or frac.shape[1] != 3:
        raise _damaged(path, "/state/fractional", f"has shape {frac.shape}, not (N, 3)")
    n = frac.shape[0]
    if n == 0:
        raise _damaged(path, "/state/fractional", "holds no grains")
    if not np.all(np.isfinite(frac[()])):
        raise _damaged(path, "/state/fractional", "holds non-finite numbers")
    species = f["state/species"]
    if species.shape != (n,) or not np.issubdtype(species.dtype, np.integer):
        raise _damaged(path, "/state/species", f"is {species.shape} {species.dtype}, not ({n},) integers")
    sp = f.get("species")
    if not isinstance(sp, h5py.Group) or len(sp) == 0:
        raise _damaged(path, "/species", "is missing or empty")
    names = set(sp)
    k_species = len(names)
    if names != {str(k) for k in range(k_species)}:
        raise _damaged(path, "/species", f"has groups {sorted(names)}, not 0 … {k_species - 1}")
    for k in range(k_species):
        if "spec" not in sp[str(k)].attrs:
            raise _damaged(path, f"/species/{k}", "lacks its 'spec' attribute")
    s = species[()]
    if s.min() < 0 or s.max() >= k_species:
        raise _damaged(path, "/state/species", f"names species {int(s.min())} … {int(s.max())}, but the "
                       f"file has {k_species} (0 … {k_species - 1})")
    if "orientations" in f["state"]:
        q = f["state/orientations"]
        if q.shape != (n, 4):
            raise _damaged(path, "/state/orientations", f"has shape {q.shape}, not ({n}, 4)")
        qv = q[()]
        if not np.all(np.isfinite(qv)) or np.any(np.linalg.norm(qv, axis=1) < 1e-6):
            raise _damaged(path, "/state/orientations", "holds non-finite or zero quaternions")
    st = f.get("stages")
    if st is not None:
        keys = set(st)
        if keys != {str(k) for k in range(len(keys))}:
            raise _damaged(path, "/stages", f"has groups {sorted(keys)[:6]}, not 0 … {len(keys) - 1}")
    hist = f.get("history")
    if hist is not None:
        lengths = {k: hist[k].shape for k in hist if isinstance(hist[k], h5py.Dataset)}
        if len({v for v in lengths.values()}) > 1 or any(len(v) != 1 for v in lengths.values()):
            raise _damaged(path, "/history", "columns are not 1-D arrays of one length")
    ck = f.get("checkpoint")
    if ck is not None:
        for key in ("stage", "iterations", "evaluations", "wall_time_s"):
            if key not in ck.attrs:
                raise _damaged(path, "/checkpoint", f"lacks {key!r}")
        stage = ck.attrs["stage"]
        if not isinstance(stage, (int, np.integer)) or stage < 0:
            raise _damaged(path, "/checkpoint", f"names stage {stage!r}")


def read_run(path: str | Path) -> dict:
    """Everything in a run file as plain Python/NumPy values (a group hides a root
    attribute of the same name, such as the summary's ``stages`` count: read the
    summary with :func:`read_attributes`)."""
    with open_run(path) as f:
        return _read_tree(f)


def read_attributes(path: str | Path) -> dict:
    """The root attributes of a run file (the summary figures, ``spec``, ``complete``, …)."""
    with open_run(path) as f:
        return {k: _parse(v) for k, v in f.attrs.items()}


def read_state(path: str | Path, shapes: list | None = None):
    """The state stored in a run file (shapes rebuilt from ``/species`` unless given)."""
    from .. import registry
    from ..state import State

    with open_run(path) as f:
        st = f["state"]
        cell = st["cell"][()]
        frac = st["fractional"][()]
        q = st["orientations"][()] if "orientations" in st else None
        species = st["species"][()]
        if shapes is None:
            shapes = []
            for k in sorted(f["species"], key=int):
                spec = _parse(f["species"][k].attrs["spec"])
                shapes.append(registry.create("shapes", spec))
    return State(cell, frac, q, species, shapes)
