"""Typed results of a run: what a stage and a whole run report, and the history columns.

A leaf module (it imports nothing of granular's): the run loop writes these values,
the run file stores them whole, and :func:`granular.record.read_result` (resume,
``granular run --resume``, the Python API) gives the same typed values back.  (Plots,
sweep tables and ``granular analyze`` still read the file's attributes as plain values.)

* :class:`StageResult` — one minimization: convergence, residuals, density, contacts,
  the cell and the internal stress in the caller's frame, plus the protocol's own
  per-stage measures (its :attr:`~granular.protocols.base.Protocol.StageMeasures`)
  and the scalars of the analyses a protocol runs after every stage.
* :class:`RunSummary` — the run: the last stage's figures, totals, the outcome, and
  the protocol's own summary (its :attr:`~granular.protocols.base.Protocol.Summary`).
* :class:`RunResult` — what :func:`granular.run` returns: final state, history,
  summary, stage results and analyses.

Each protocol declares its summary fields the way each plugin declares its parameters:
a pydantic model (:class:`ProtocolSummary`) whose fields are the figures it computes.
Results are read like freud's result properties (``summary.density``) and, for
scripts written against the README, also by key (``summary["density"]``,
``summary.get("jamming_density")``, ``dict(summary)``); the key view is flat, the
protocol's fields beside the common ones, as in ``granular run --json``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, SerializeAsAny

#: Columns of the recorded history, in order.
HISTORY_COLUMNS = ("stage", "iteration", "evaluations", "wall_time_s", "enthalpy", "energy", "density",
                   "p_int", "pressure_ratio", "max_shear_ratio", "force", "torque", "stress",
                   "n_contacts")

#: Root attributes of a run file that are not summary figures.
FILE_ATTRIBUTES = frozenset({"format", "format_version", "spec", "complete", "provenance"})


class _Record(BaseModel):
    """A frozen, strict record with a read-only mapping view over its flat figures
    (``r["key"]``, ``r.get``, ``key in r``, ``keys``, ``items``, ``for key in r``,
    ``dict(r)``), as the plain dicts of earlier versions offered.

    The keys are the figures that are set; a record may declare fields that are keys even
    when unset (:meth:`_always_shown`: a protocol's figures, ``None`` where it could not
    compute them, as ``null`` in the ``--json`` line)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=True)

    # -- the flat mapping view ------------------------------------------------
    #: Fields whose own figures are merged into the flat view (dicts or records).
    _nested: ClassVar[tuple[str, ...]] = ()

    def flat(self) -> dict[str, Any]:
        """Every figure as one flat dict (nested records merged in, unset ones as ``None``)."""
        out = {k: getattr(self, k) for k in type(self).model_fields if k not in self._nested}
        for k in self._nested:
            part = getattr(self, k)
            out.update(part.flat() if isinstance(part, _Record) else part)
        return out

    def _always_shown(self) -> frozenset:
        return frozenset()

    def keys(self) -> list[str]:
        always = self._always_shown()
        return [k for k, v in self.flat().items() if v is not None or k in always]

    def __getitem__(self, key: str):
        flat = self.flat()
        if key not in flat:
            raise KeyError(key)
        return flat[key]

    def get(self, key: str, default=None):
        flat = self.flat()
        return flat[key] if key in flat and key in self.keys() else default

    def __contains__(self, key) -> bool:
        return key in self.keys()

    def __iter__(self):  # the keys, as a dict's (pydantic's own iteration is not used here)
        return iter(self.keys())

    def values(self) -> list:
        flat = self.flat()
        return [flat[k] for k in self.keys()]

    def items(self) -> list[tuple[str, Any]]:
        flat = self.flat()
        return [(k, flat[k]) for k in self.keys()]

    def __len__(self) -> int:
        return len(self.keys())

    def to_dict(self) -> dict[str, Any]:
        """The flat figures that are keys: what the run file's attributes and the ``--json``
        line hold."""
        return dict(self.items())

    @classmethod
    def from_flat(cls, data: dict) -> "_Record":
        """Rebuild from a flat dict (:meth:`to_dict`); a key that is not a figure of this
        record is an error (nothing is dropped silently)."""
        return cls.model_validate(dict(data))

    def same_as(self, other: "_Record") -> bool:
        """Equal field by field (nested records too, with their types), NaN equal to NaN
        (round-trip tests)."""
        return type(self) is type(other) and _same(self._fields(), other._fields())

    def _fields(self) -> dict:
        return {k: getattr(self, k) for k in type(self).model_fields}


def _same(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, _Record) or isinstance(b, _Record):
        return isinstance(a, _Record) and isinstance(b, _Record) and a.same_as(b)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


Matrix3 = list[list[float]]


class ProtocolSummary(_Record):
    """Base of a protocol's own summary figures (none for a plain jam); every declared
    figure is a key, ``None`` where the protocol could not compute it."""

    def _always_shown(self) -> frozenset:
        return frozenset(type(self).model_fields)


class StageMeasures(_Record):
    """Base of the scalars a protocol measures between a stage's state and the previous one."""


class StageResult(_Record):
    """The outcome of one stage's minimization (all figures at its final state).

    Stresses are in energy/length³ (compression positive), residuals relative, the cell
    and the internal stress in the caller's frame and lattice basis.
    """

    label: str = Field(description="The stage's name in the protocol's schedule.")
    converged: bool
    message: str
    iterations: int = Field(description="Optimizer iterations of this stage.")
    evaluations: int = Field(description="Enthalpy evaluations of this stage.")
    density: float = Field(description="Packing fraction φ.")
    pressure_ext: float = Field(description="External pressure of the stage.")
    deviatoric_ext: Matrix3 = Field(description="External deviatoric stress of the stage (3×3).")
    pressure_ratio: float = Field(description="p_int / p_ext.")
    max_shear_ratio: float = Field(description="Largest |σ_int,ij − σ_ext,ij| (i ≠ j) over p.")
    force_residual: float
    torque_residual: float
    stress_residual: float
    enthalpy: float
    energy: float
    n_contacts: int
    mean_contact_depth: float = Field(description="Mean contact depth (length).")
    contact_number: float = Field(description="Mean contact number of the non-rattlers.")
    n_rattlers: int
    cell: Matrix3 = Field(description="Cell matrix h (columns are lattice vectors).")
    stress_int: Matrix3 = Field(description="Internal stress σ_int = W/V.")
    cell_width_ratio: float = Field(description="The cell's thinnest width over the largest grain's "
                                    "interaction diameter (below 1 a grain touches its own image).")
    measures: dict[str, float | int | bool] = Field(
        default_factory=dict, description="The protocol's stage measures (its ``Measures`` model's "
        "figures, e.g. the non-affine displacement since the last stage).")
    analysis: dict[str, float | int | bool] = Field(
        default_factory=dict, description="Scalars of the analyses run after this stage, keyed "
        "'<analysis kind>.<figure>'.")

    _nested: ClassVar[tuple[str, ...]] = ("measures", "analysis")

    @classmethod
    def from_flat(cls, data: dict, measures: type[StageMeasures] | None = None) -> "StageResult":
        """Rebuild from a flat dict (:meth:`to_dict`, a run file's stage attributes): keys with a
        dot are analysis scalars; the other keys that are not common figures are the protocol's
        measures, validated by its ``measures`` model when given (a name it does not declare is
        an error), else kept as they are."""
        own = {k: v for k, v in data.items() if k in cls.model_fields and k not in ("measures", "analysis")}
        extra = {k: v for k, v in data.items() if k not in cls.model_fields}
        analysis = {k: v for k, v in extra.items() if "." in k}
        found = {k: v for k, v in extra.items() if "." not in k}
        if measures is not None and found:
            found = measures.model_validate(found).to_dict()
        return cls.model_validate({**own, "measures": found, "analysis": analysis})


class RunSummary(_Record):
    """The figures of a whole run (those of ``granular run --json``).

    The common figures are those of the last stage plus the run's totals; the
    protocol's own (``protocol``) are merged into the flat key view.
    """

    n_grains: int
    density: float
    pressure_ext: float
    pressure_ratio: float
    max_shear_ratio: float
    iterations: int = Field(description="Optimizer iterations over all stages.")
    evaluations: int = Field(description="Enthalpy evaluations over all stages.")
    wall_time_s: float
    cpu_time_s: float | None = Field(
        None, description="CPU seconds of the process over all stages (every thread; NaN for a "
                          "run resumed from a file written before CPU time was recorded, absent "
                          "in such files).")
    converged: bool = Field(description="Every stage converged and the schedule was not stopped.")
    outcome: str | None = Field(None, description="'completed', 'not converged', or why the "
                                "schedule stopped early; unset in a checkpoint.")
    stages: int = Field(description="Number of stages run.")
    message: str | None = None
    force_residual: float | None = None
    torque_residual: float | None = None
    stress_residual: float | None = None
    enthalpy: float | None = None
    energy: float | None = None
    n_contacts: int | None = None
    contact_number: float | None = None
    n_rattlers: int | None = None
    mean_contact_depth: float | None = None
    cell_width_ratio: float | None = None
    warning: str | None = None
    modulus: float | None = Field(None, description="The overlap-volume potential's Y.")
    epsilon: float | None = Field(None, description="The harmonic potential's ε.")
    protocol: SerializeAsAny[ProtocolSummary] = Field(default_factory=ProtocolSummary,
                                                      description="The protocol's own figures.")

    _nested: ClassVar[tuple[str, ...]] = ("protocol",)

    def _always_shown(self) -> frozenset:
        return self.protocol._always_shown()

    @classmethod
    def from_flat(cls, data: dict, protocol_summary: type[ProtocolSummary] = ProtocolSummary) -> "RunSummary":
        """Rebuild from a flat dict (:meth:`to_dict`, or a run file's root attributes, whose
        :data:`FILE_ATTRIBUTES` are skipped) with the protocol's ``protocol_summary`` model;
        a key that is neither a common nor a protocol figure is an error."""
        data = {k: v for k, v in data.items() if k not in FILE_ATTRIBUTES}
        own = {k: v for k, v in data.items() if k in cls.model_fields and k != "protocol"}
        rest = {k: v for k, v in data.items() if k not in own}
        return cls.model_validate(own).with_protocol(protocol_summary.from_flat(rest))

    def with_protocol(self, proto: ProtocolSummary) -> "RunSummary":
        """This summary with the protocol's figures ``proto``."""
        return self.model_copy(update={"protocol": proto})


@dataclass
class RunResult:
    """What a run returns.

    Attributes
    ----------
    state : State
        Final configuration (lattice coordinates wrapped into [0, 1)).
    history : dict[str, ndarray]
        Convergence history, one array per column of :data:`HISTORY_COLUMNS`.
    summary : RunSummary
        Final figures (the keys of ``granular run --json``; readable by key).
    stages : list[StageResult]
        Per-stage results (one for a hydrostatic run).
    spec : RunSpec
    analysis : dict
        Results of the spec's analyses on the final state, by analysis kind.
    analysis_errors : dict
        The message of each analysis that failed, by kind (the run is kept all the same).
    """

    state: Any
    history: dict
    summary: RunSummary
    stages: list
    spec: Any
    analysis: dict = field(default_factory=dict)
    analysis_errors: dict = field(default_factory=dict)


#: Figures every run summary has (the rest depend on the stages run and the protocol).
SUMMARY_KEYS = tuple(k for k, f in RunSummary.model_fields.items() if f.is_required())

#: Names a protocol's figures may not use: the common figures, the run file's own root
#: attributes, and the names of the records' methods.
RESERVED = (frozenset(RunSummary.model_fields) | frozenset(StageResult.model_fields) | FILE_ATTRIBUTES
            | frozenset(n for n in dir(_Record) if not n.startswith("_")))
