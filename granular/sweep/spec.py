"""Sweep specs: an ensemble of run specs, as data.

A sweep spec is a base run spec and the parameters to vary, given as dotted
paths into the run spec (integers index lists)::

    {
      "base": {"seed": 1, "grains": [{"shape": {"kind": "octahedral", "s": 0}, "count": 100}],
               "stress": {"pressure": 1e-3}},
      "axes": {"grains.0.shape.s": [0, 0.25, 0.5, 0.75, 1], "seed": [1, 2, 3, 4]}
    }

``mode: "product"`` (default) runs every combination of the axes (the first
axis varies slowest).  ``mode: "points"`` runs the listed ``points`` (each a
mapping of dotted paths to values), each one crossed with the product of the
``axes`` if any are given (e.g. a list of shapes × a seed axis).

A value replaces whatever the base holds at its path, so an axis can swap a
whole object (``"cell": [{"kind": "variable"}, {"kind": "fixed-shape"}]``).
Missing objects on the way are created (``"convergence.force"`` needs no
``convergence`` in the base); a list index must exist.  Every point is
validated as a :class:`~granular.spec.RunSpec` before anything runs, and the
errors name the point and the field.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from ..spec import read_json, RunSpec, SpecError, Strict, format_errors

__all__ = ["SweepSpec", "Point", "load_sweep", "expand", "point_name", "set_path"]

_SEGMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$|^[0-9]+$")
#: Characters a point's file name may hold (POSIX portable file-name set).
_UNSAFE = re.compile(r"[^A-Za-z0-9._\-]+")
_MAX_NAME = 120


class SweepSpec(Strict):
    """An ensemble of runs: a base run spec and the dotted paths to vary."""

    version: Literal[1] = 1
    base: dict[str, Any] | str = Field(description="The run spec every point starts from (an object, "
                                       "or the path of a JSON run spec, relative to the sweep file).")
    axes: dict[str, list[Any]] = Field(default_factory=dict, description="Dotted path → list of values.")
    mode: Literal["product", "points"] = Field("product", description="'product': every combination "
                                               "of the axes; 'points': the listed points (× the axes).")
    points: list[dict[str, Any]] = Field(default_factory=list, description="With mode 'points': "
                                         "one mapping of dotted path → value per point.")
    retries: int = Field(2, ge=0, le=100, description="Times Dask retries a point that raised "
                         "(a point whose worker died is rescheduled by Dask on its own).")

    @field_validator("axes")
    @classmethod
    def _axes(cls, axes):
        for path, values in axes.items():
            _check_path(path)
            if not values:
                raise ValueError(f"{path}: needs at least one value")
            dup = _first_duplicate(values)
            if dup is not None:
                raise ValueError(f"{path}: value {json.dumps(dup)} is listed twice")
        return axes

    @field_validator("points")
    @classmethod
    def _points(cls, points):
        for k, p in enumerate(points):
            if not p:
                raise ValueError(f"point {k}: is empty (give at least one dotted path)")
            for path in p:
                try:
                    _check_path(path)
                except ValueError as exc:
                    raise ValueError(f"point {k}: {exc}") from None
        return points

    @model_validator(mode="after")
    def _mode(self):
        overlap = _overlapping(list(self.axes))
        if overlap:
            raise ValueError(f"axes: {overlap[0]!r} and {overlap[1]!r} overlap (one is inside the other, "
                             "so one would silently override the other); vary one of them")
        for k, p in enumerate(self.points):
            overlap = _overlapping(list(p)) or _overlapping(list(p) + list(self.axes), across=(set(p), set(self.axes)))
            if overlap:
                raise ValueError(f"points.{k}: {overlap[0]!r} and {overlap[1]!r} overlap (one is inside "
                                 "the other, so one would silently override the other)")
        if self.mode == "product" and self.points:
            raise ValueError("points: given, but mode is 'product' (set \"mode\": \"points\")")
        if self.mode == "points":
            if not self.points:
                raise ValueError("points: mode 'points' needs a non-empty list of points")
            for k, p in enumerate(self.points):
                both = sorted(set(p) & set(self.axes))
                if both:
                    raise ValueError(f"points.{k}: {', '.join(both)} is also an axis")
        return self


@dataclass(frozen=True)
class Point:
    """One run of a sweep.

    Attributes
    ----------
    index : int
        Position in the sweep (0-based).
    name : str
        File stem built from the varied parameters (safe characters only).
    params : dict
        Dotted path → value for the parameters this sweep varies.
    spec : RunSpec
        The validated run spec of the point.
    """

    index: int
    name: str
    params: dict
    spec: RunSpec

    @property
    def file(self) -> str:
        return f"{self.name}.h5"


def _check_path(path: str) -> None:
    if not isinstance(path, str) or not path:
        raise ValueError("a parameter path must be a non-empty dotted string")
    for seg in path.split("."):
        if not _SEGMENT.match(seg):
            raise ValueError(f"{path!r}: bad path segment {seg!r} (names and list indices, "
                             "separated by dots: 'grains.0.shape.s')")


def _overlapping(paths: list[str], across: tuple[set, set] | None = None) -> tuple[str, str] | None:
    """The first two dotted paths of which one is a prefix of the other (``grains.0.shape``
    and ``grains.0.shape.s``), or equal; with ``across``, only pairs from different sets."""
    for i, a in enumerate(paths):
        for b in paths[i + 1:]:
            if across is not None and not ((a in across[0] and b in across[1]) or (a in across[1] and b in across[0])):
                continue
            if b.startswith(a + ".") or a.startswith(b + "."):  # equal keys: reported apart
                return (a, b)
    return None


def _first_duplicate(values):
    seen = set()
    for v in values:
        key = json.dumps(v, sort_keys=True)
        if key in seen:
            return v
        seen.add(key)
    return None


def set_path(data: dict, path: str, value: Any) -> None:
    """Set ``value`` at dotted ``path`` in ``data`` (in place).

    Objects missing on the way are created; list indices must exist.
    Raises ``ValueError`` naming the path where it cannot go.
    """
    segs = path.split(".")
    node = data
    for depth, seg in enumerate(segs):
        last = depth == len(segs) - 1
        where = ".".join(segs[:depth]) or "the run spec"
        if isinstance(node, list):
            if not seg.isdigit():
                raise ValueError(f"{path}: {where} is a list; {seg!r} is not an index")
            k = int(seg)
            if k >= len(node):
                raise ValueError(f"{path}: {where} has {len(node)} entr{'y' if len(node) == 1 else 'ies'}, "
                                 f"no index {k}")
            if last:
                node[k] = copy.deepcopy(value)
            else:
                node = node[k]
        elif isinstance(node, dict):
            if last:
                node[seg] = copy.deepcopy(value)
            else:
                if node.get(seg) is None:
                    node[seg] = {}
                node = node[seg]
        else:
            raise ValueError(f"{path}: {where} is {json.dumps(node)}, not an object or a list")


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, str):
        return v
    if isinstance(v, dict) and set(v) == {"kind"}:
        return str(v["kind"])
    if isinstance(v, dict) and "kind" in v:
        rest = {k: x for k, x in v.items() if k != "kind"}
        if all(isinstance(x, (bool, int, float, str)) for x in rest.values()):
            return "-".join([str(v["kind"]), *(f"{k}{_fmt_value(x)}" for k, x in rest.items())])
        return f"{v['kind']}-{_digest(v)}"
    return _digest(v)


def _digest(v: Any, n: int = 8) -> str:
    return hashlib.sha1(json.dumps(v, sort_keys=True).encode()).hexdigest()[:n]


def point_name(params: dict) -> str:
    """File stem of a point: ``path-value`` pairs joined by ``__`` in safe characters.

    Values that are objects with only a ``kind`` give the kind; other objects and
    lists a short hash.  Over-long names are cut and end in a hash of the
    parameters, so distinct parameters always give distinct names.
    """
    if not params:
        return "base"
    parts = []
    for path, v in params.items():
        parts.append(f"{path}-{_fmt_value(v)}")
    name = _UNSAFE.sub("_", "__".join(parts)).strip("._") or "point"
    if len(name) > _MAX_NAME:
        name = f"{name[:_MAX_NAME - 10]}__{_digest(params)}"
    return name


def expand(sweep: SweepSpec) -> list[dict]:
    """The parameters of every point, in order (dotted path → value)."""
    axes = list(sweep.axes.items())
    combos = [dict(zip([a for a, _ in axes], vals)) for vals in itertools.product(*[v for _, v in axes])]
    if sweep.mode == "product":
        return combos
    return [{**p, **c} for p in sweep.points for c in combos]


def _base_path(sweep: SweepSpec, root: Path | None) -> Path:
    path = Path(sweep.base)
    if not path.is_absolute() and root is not None:
        path = root / path
    return path


def _resolve_base(sweep: SweepSpec, source: str, root: Path | None) -> dict:
    if isinstance(sweep.base, dict):
        return sweep.base
    path = _base_path(sweep, root)
    try:
        data = read_json(path)
    except SpecError as exc:
        raise SpecError(f"{source}: base: {exc}") from None
    if not isinstance(data, dict):
        raise SpecError(f"{source}: base: {path} does not hold a JSON object")
    return data


def load_sweep(spec: "SweepSpec | dict | str | Path", source: str | None = None) -> tuple[SweepSpec, list[Point]]:
    """Read, validate and expand a sweep spec (a path to a JSON file, a dict or a model).

    Returns the model and its points, each validated as a run spec.  Raises
    :class:`~granular.spec.SpecError` listing every bad point by index and
    name, with the fields that are wrong.
    """
    root = None
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        source = source or str(path)
        root = path.parent
        spec = read_json(path)
    source = source or "sweep"
    if not isinstance(spec, SweepSpec):
        try:
            spec = SweepSpec.model_validate(spec)
        except ValidationError as exc:
            raise SpecError(format_errors(exc, source).replace("invalid run spec", "invalid sweep spec",
                                                                1)) from None
    base = _resolve_base(spec, source, root)
    # relative file paths (a mesh) mean the same files from every working directory: relative
    # to the base's own file, or to the sweep file for a base written inside it
    from ..spec import resolve_paths

    if not isinstance(spec.base, dict):
        base = resolve_paths(base, _base_path(spec, root).parent)
    elif root is not None:
        base = resolve_paths(base, root)
    problems: list[str] = []
    points: list[Point] = []
    names: dict[str, tuple] = {}
    for k, params in enumerate(expand(spec)):
        name = point_name(params)
        label = f"point {k} ({name})"
        if name in names:
            other = names[name]
            if json.dumps(other[1], sort_keys=True) == json.dumps(params, sort_keys=True):
                problems.append(f"{source}: {label}: same parameters as point {other[0]}")
                continue
            name = f"{name}__{_digest(params)}"
            label = f"point {k} ({name})"
        names[name] = (k, params)
        data = copy.deepcopy(base)
        try:
            for path, value in params.items():
                set_path(data, path, value)
        except ValueError as exc:
            problems.append(f"{source}: {label}: {exc}")
            continue
        if root is not None:  # a path an axis or a point gives: relative to the sweep file
            data = resolve_paths(data, root)
        try:
            run = RunSpec.from_data(data, source=f"{source}: {label}")
        except SpecError as exc:
            problems.append(str(exc))
            continue
        points.append(Point(k, name, params, run))
    if problems:
        n = len(problems)
        head = f"{source}: {n} invalid point{'s' * (n > 1)}" if n > 1 else None
        raise SpecError("\n".join(([head] if head else []) + problems))
    return spec, points
