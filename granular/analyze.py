"""``granular analyze``: run analyses on a saved state and store them in the file."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def analyze_file(path: str | Path, names: list[str] | None = None) -> dict:
    """Run the analyses the stored spec lists (or ``names``) on the file's state and
    write them under ``/analysis`` (atomically, through :func:`granular.io.atomic.atomic_path`).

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
    stored = data.get("spec")
    stored = json.loads(stored) if isinstance(stored, str) else stored
    spec = RunSpec.from_stored(stored, source=f"{path} (stored spec)")
    entries = [{"kind": n} for n in names] if names else list(spec.analyses)
    if not entries:
        raise ValueError(f"{path}: the stored spec lists no analyses; name some "
                         f"(available: {', '.join(registry.available('analyses'))})")
    analyses = [registry.create("analyses", e) for e in entries]
    shapes = spec.shapes                 # built once, while the spec was validated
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
