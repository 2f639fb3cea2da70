"""Ensembles of runs on Dask: ``granular sweep SWEEP.json --out DIR``.

A sweep spec (:class:`SweepSpec`) is a base run spec and the dotted paths to
vary; each point runs as one Dask task writing ``DIR/<name>.h5``, and
``DIR/summary.csv`` is rebuilt from the files after every sweep.  Re-running
skips the points already done and resumes the unfinished ones.

From Python::

    import granular.sweep
    table = granular.sweep.sweep("examples/sweeps/tetrahedra_seeds.json", out="runs/")
    # or, with the lead's re-export: granular.sweep("...", out="runs/")

The module itself is callable (``granular.sweep(spec, out)`` is
``granular.sweep.sweep(spec, out)``), so ``granular.sweep`` works both as the
package and as the function.  Importing it is cheap: Dask loads only when a
sweep has points to run.
"""
from __future__ import annotations

import sys
import types
from .._lazy import lazy_attributes

_LAZY = {name: "granular.sweep.spec" for name in ("SweepSpec", "Point", "load_sweep", "expand", "point_name")}


def sweep(spec, out, client=None, **kwargs):
    """Run a sweep (see :func:`granular.sweep.run.sweep`); returns the summary table."""
    from .run import sweep as _sweep

    return _sweep(spec, out, client=client, **kwargs)


def plan(spec, out, only=None):
    """Points, their status on disk and estimated cost (see :func:`granular.sweep.run.plan`)."""
    from .run import plan as _plan

    return _plan(spec, out, only=only)


def summary_table(spec, out, write: bool = True):
    """The summary table rebuilt from ``out`` (see :func:`granular.sweep.run.summary_table`)."""
    from .run import summary_table as _table

    return _table(spec, out, write=write)


__all__ = ["sweep", "plan", "summary_table", "SweepSpec", "Point", "load_sweep", "expand", "point_name"]


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)


class _CallableModule(types.ModuleType):
    def __call__(self, spec, out, client=None, **kwargs):
        return sweep(spec, out, client=client, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
