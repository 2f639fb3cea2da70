"""``granular analyze``: run analyses on a saved state and store them in the file."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def analyze_file(path: str | Path, names: list[str] | None = None) -> dict:
    """Run ``names`` (default: :func:`default_entries`, the stored spec's analyses and every
    cheap registered analysis that applies to the grains) on the file's state and write
    them under ``/analysis`` (atomically, through :func:`granular.io.atomic.atomic_path`).

    The file's lock is held from reading to writing (:func:`granular.io.atomic.locked`):
    while a run writes the file, ``analyze`` is refused (``FileInUseError``) instead of
    replacing the run's newer checkpoint or result with its own copy of an older one."""
    from .io.atomic import locked

    with locked(path, "run file"):
        return _analyze_file(path, names)


def _analyze_file(path: str | Path, names: list[str] | None = None) -> dict:
    import h5py

    from . import registry
    from .analyses.base import AnalysisInput
    from .io.atomic import atomic_path
    from .io.hdf5 import _write_tree, open_run, read_run, read_state
    from .spec import RunSpec

    path = Path(path)
    data = read_run(path)
    stored = data.get("spec")  # JSON text or its data: RunSpec.from_stored takes either
    spec = RunSpec.from_stored(stored, source=f"{path} (stored spec)")
    shapes = spec.shapes                 # built once, while the spec was validated
    entries = [{"kind": n} for n in names] if names else default_entries(spec.analyses, shapes)
    analyses = [registry.create("analyses", e) for e in entries]
    state = read_state(path, shapes=shapes)
    potential = registry.create("potentials", spec.potential).bind(state.shapes, state.species)
    # the external stress of the stage that produced the saved state (a protocol changes it)
    stage_p = float(data.get("pressure_ext", spec.stress.pressure))
    stages = data.get("stages", {})
    last = stages.get(str(len(stages) - 1), {}) if stages else {}
    tau = last.get("deviatoric_ext", spec.stress.deviatoric)
    inp = AnalysisInput(state, potential, stage_p, np.array(tau, dtype=float))
    results = {a.kind: a.compute(inp) for a in analyses}
    with atomic_path(path) as tmp:
        with open_run(path) as src, h5py.File(tmp, "w") as dst:
            for k, v in src.attrs.items():
                dst.attrs[k] = v
            for k in src:
                if k != "analysis":
                    src.copy(src[k], dst, name=k)
            old = src.get("analysis")
            g = dst.create_group("analysis")
            if old is not None:
                for k in old:
                    if k not in results:
                        old.copy(old[k], g, name=k)
            _write_tree(g, results)
    return results


def ensure_analyses(path: str | Path, names, *, who: str = "granular", note=None) -> list[str]:
    """Compute and store (through :func:`analyze_file`, atomically) those of the analyses
    ``names`` that the run file ``path`` does not hold yet and that apply to its grains;
    for each, a note on ``note`` (default ``sys.stderr``).  For ``granular render`` and
    ``granular plot``, which draw stored analyses.

    Returns
    -------
    list of str
        The analyses computed now (empty when every one was stored or none applies).
    """
    import sys

    from . import registry
    from .io.hdf5 import open_run, read_run
    from .spec import RunSpec

    path = Path(path)
    with open_run(path) as f:
        missing = [n for n in names if f"analysis/{n}" not in f]
    if not missing:
        return []
    data = read_run(path)
    stored = data.get("spec")  # JSON text or its data: RunSpec.from_stored takes either
    shapes = RunSpec.from_stored(stored, source=f"{path} (stored spec)").shapes
    todo = [n for n in missing if registry.load("analyses", n).applies(shapes)]
    if not todo:
        return []
    out = sys.stderr if note is None else note
    print(f"{who}: {path} has no /analysis/{', /analysis/'.join(todo)}; computing "
          f"{'it' if len(todo) == 1 else 'them'} (stored in the file, as `granular analyze "
          f"{path} {' '.join(todo)}` would)", file=out, flush=True)
    analyze_file(path, todo)
    return todo


def default_entries(listed, shapes) -> list[dict]:
    """What ``granular analyze RUN.h5`` runs without names: the analyses the run's spec
    lists (with their parameters), then every other registered analysis that is cheap
    (:attr:`~granular.analyses.base.Analysis.cost`), applies to the run's grains
    (:meth:`~granular.analyses.base.Analysis.applies`) and needs no parameters; costly
    ones (a Hessian, normal modes) run only when named."""
    from pydantic import ValidationError

    from . import registry

    entries = [dict(e) for e in listed]
    seen = {e["kind"] for e in entries}
    for name in registry.available("analyses"):
        if name in seen:
            continue
        cls = registry.load("analyses", name)
        if getattr(cls, "cost", "costly") != "cheap" or not cls.applies(shapes):
            continue
        try:
            cls.Params()
        except ValidationError:          # needs parameters: only when named with them
            continue
        entries.append({"kind": name})
    return entries


def to_jsonable(obj):
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
