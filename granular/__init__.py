"""granular: variable-cell, stress-controlled jamming of soft frictionless grains.

Quick use::

    import granular
    spec = granular.RunSpec.from_file("examples/spheres_1600.json")
    result = granular.run(spec, out="run.h5")
    print(result.summary["density"])

    cube = granular.shapes.create("cube")
    granular.overlap(cube, [0, 0, 0], [1, 0, 0, 0], cube, [0.9, 0, 0], [1, 0, 0, 0]).volume   # 0.1
    granular.overlap_many(cube, pos_a, quat_a, cube, pos_b, quat_b).volume              # (M,)

Importing this package is cheap and changes no global state: numba, h5py,
scipy and the plugins load only when something uses them.
"""
from __future__ import annotations

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    "RunSpec": ("granular.spec", "RunSpec"),
    "SpecError": ("granular.spec", "SpecError"),
    "Simulation": ("granular.simulation", "Simulation"),
    "RunResult": ("granular.results", "RunResult"),
    "RunSummary": ("granular.results", "RunSummary"),
    "StageResult": ("granular.results", "StageResult"),
    "Run": ("granular.loop", "Run"),
    "Observer": ("granular.loop", "Observer"),
    "read_result": ("granular.record", "read_result"),
    "State": ("granular.state", "State"),
    "overlap": ("granular.geometry", "overlap"),
    "overlap_many": ("granular.geometry", "overlap_many"),
    "OverlapResult": ("granular.geometry", "OverlapResult"),
    "OverlapManyResult": ("granular.geometry", "OverlapManyResult"),
    "geometry": ("granular.geometry", None),
    "registry": ("granular.registry", None),
    "shapes": ("granular.shapes", None),
    "sweep": ("granular.sweep", None),
}


def run(spec, out=None, progress: bool = False, resume: bool = False):
    """Build the run a spec describes and carry it out.

    Parameters
    ----------
    spec : RunSpec, dict or path
        The run spec (a path to a JSON file, a dict, or a validated model).
    out : path, optional
        HDF5 file to write (atomically, with checkpoints).
    progress : bool
        Show a progress line on stderr.
    resume : bool
        Continue the unfinished run stored in ``out``.

    Returns
    -------
    RunResult
        ``.state`` (final packing), ``.history`` (convergence history),
        ``.summary`` (a :class:`~granular.results.RunSummary`, readable by attribute or
        key), ``.stages`` (:class:`~granular.results.StageResult` per stage), ``.analysis``.
    """
    from pathlib import Path

    from .simulation import Simulation
    from .spec import RunSpec

    if isinstance(spec, (str, Path)):
        spec = RunSpec.from_file(spec)
    return Simulation(spec).run(out=out, progress=progress, resume=resume)


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        m = import_module(mod)
        return m if attr is None else getattr(m, attr)
    raise AttributeError(f"module 'granular' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
