"""Run specs: declarative, validated descriptions of a jamming run.

A run spec is data (JSON); the objects it names are behaviour.  Each plugin
entry is ``{"kind": <registered name>, **parameters}``; the plugin class is
loaded lazily from the registry and its own parameter model (``extra="forbid"``)
validates the parameters.  Unknown fields, unknown plugins, wrong types,
NaN/inf and out-of-range numbers are errors that name the field.

Units
-----
Lengths are in the unit of the shapes' sizes (polyhedra default to unit volume,
spheres to the diameter given), energies in the potential's scale (``epsilon``
for harmonic spheres, ``modulus`` Y × length³ for the overlap-volume
potential), and the pressure and the deviatoric stress in energy/length³ (so a
pressure of 1e-4 with ``modulus`` 1 is the paper's ``p = 1e-4 Y``).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator,
                      model_validator)

from . import registry
from ._plugin import SCHEMA_ROLE_KEY, PluginField, nested_entries, plugin_fields, validate_entry

__all__ = ["RunSpec", "SpecError", "PluginField", "read_json", "format_errors", "run_spec_schema",
           "ShapeEntry", "PotentialEntry", "CellEntry", "OptimizerEntry", "ProtocolEntry",
           "BroadPhaseEntry", "AnalysisEntry"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


# One entry type per role of registry.ROLES (the JSON Schema names them by Role.entry_type).
ShapeEntry = PluginField("shapes")
PotentialEntry = PluginField("potentials")
CellEntry = PluginField("cells")
OptimizerEntry = PluginField("optimizers")
ProtocolEntry = PluginField("protocols")
BroadPhaseEntry = PluginField("broadphases")
AnalysisEntry = PluginField("analyses")


class _Built:
    """Objects built from a validated spec while validating it (its shapes), handed to
    whoever builds the run so that each is constructed once.

    Not part of the spec's value: every ``_Built`` compares equal, copies of a spec
    share it (the objects are immutable), and it is not pickled (rebuilt on demand).
    ``key`` is the JSON of the shape entries the shapes were built from.
    """

    __slots__ = ("key", "shapes")

    def __init__(self, key: str | None = None, shapes: tuple = ()) -> None:
        self.key = key
        self.shapes = shapes

    def __eq__(self, other) -> bool:
        return isinstance(other, _Built)

    __hash__ = None

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (_Built, ())


class GrainSpec(Strict):
    """One species: a shape and how many grains of it."""

    shape: ShapeEntry
    count: int = Field(gt=0, description="Number of grains of this species.")


class StressSpec(Strict):
    """External stress ``σ_ext = p I + τ``."""

    pressure: float = Field(gt=0, description="External pressure p (energy/length³).")
    deviatoric: list[list[float]] = Field(
        default_factory=lambda: [[0.0] * 3 for _ in range(3)],
        description="Deviatoric stress τ (3×3, symmetric, traceless; energy/length³), "
                    "applied in reference-cell form: T = ½ V0 h0⁻¹ τ h0⁻ᵀ, h0 the cell at the "
                    "start of each minimization.")

    @field_validator("deviatoric")
    @classmethod
    def _dev(cls, v):
        if len(v) != 3 or any(len(r) != 3 for r in v):
            raise ValueError("must be a 3×3 matrix")
        if any(abs(v[a][b] - v[b][a]) > 1e-12 * (1 + abs(v[a][b])) for a in range(3) for b in range(3)):
            raise ValueError("must be symmetric")
        tr = v[0][0] + v[1][1] + v[2][2]
        if abs(tr) > 1e-12 * (1 + sum(abs(x) for r in v for x in r)):
            raise ValueError(f"must be traceless (trace is {tr}); put the mean stress in 'pressure'")
        return v


class RandomStart(Strict):
    """Random centroids and uniformly random orientations in a cubic cell at density φ0."""

    kind: Literal["random"] = "random"
    density: float = Field(0.001, gt=0, lt=1, description="Initial packing fraction φ0.")


class FileStart(Strict):
    """Start from a packing made elsewhere: a granular run file (its final or checkpointed
    state), a GSD frame (HOOMD-blue) or an extended-XYZ file (ASE, OVITO)."""

    kind: Literal["file"]
    path: str
    format: Literal["hdf5", "gsd", "xyz"] = Field("hdf5", description="File format: a granular run "
                                                  "file, a GSD frame or an extended-XYZ file.")
    frame: int = Field(-1, description="GSD frame index (format 'gsd' only; -1 = the last).")


InitialSpec = Annotated[Union[RandomStart, FileStart], Field(discriminator="kind")]


class ConvergenceSpec(Strict):
    """When a minimization is done (all relative, dimensionless)."""

    force: float = Field(1e-8, gt=0, description="Largest net force (torque) on a grain over the mean "
                         "contact force (× mean interaction radius).")
    stress: float = Field(1e-8, gt=0, description="Largest cell residual: |σ_net,ij|/p for each free "
                          "metric entry (|p_int/p - 1| for a fixed-shape cell).")
    max_iterations: int = Field(200_000, gt=0)
    max_wall_time_s: float | None = Field(None, gt=0, description="Stop (not converged) after this long.")


class LimitsSpec(Strict):
    """Bounds on each optimizer step."""

    displacement: float = Field(0.1, gt=0, description="Largest grain displacement per step, "
                                "as a fraction of the smallest interaction radius.")
    rotation: float = Field(0.1, gt=0, le=1.0, description="Largest grain rotation per step (rad).")
    strain: float = Field(0.05, gt=0, le=0.5, description="Largest principal cell strain per step.")
    max_cell_strain: float = Field(2.0, gt=0, description="Stop a minimization whose cell has "
                                   "stretched by a larger principal Green strain since the stage "
                                   "began (the packing flows: no equilibrium at this stress).")


class OutputSpec(Strict):
    history_interval: int = Field(10, gt=0, description="Record the history every this many iterations.")
    checkpoint_interval_s: float = Field(60.0, gt=0, description="Write a checkpoint at most this often.")


class RunSpec(Strict):
    """A complete run: grains, interactions, cell, stress, start, protocol, optimizer."""

    version: Literal[1] = 1
    seed: int = Field(ge=0, description="Seed of every random choice of the run (explicit, required).")
    grains: list[GrainSpec] = Field(min_length=1)
    potential: PotentialEntry | None = Field(None, description="Default: harmonic for spheres, "
                                             "overlap-volume for polyhedra.")
    cell: CellEntry = Field(default_factory=lambda: {"kind": "variable"})
    stress: StressSpec
    initial: InitialSpec = Field(default_factory=RandomStart)
    protocol: ProtocolEntry = Field(default_factory=lambda: {"kind": "hydrostatic"})
    optimizer: OptimizerEntry = Field(default_factory=lambda: {"kind": "lbfgs"})
    broad_phase: BroadPhaseEntry = Field(default_factory=lambda: {"kind": "cell-list"})
    convergence: ConvergenceSpec = Field(default_factory=ConvergenceSpec)
    limits: LimitsSpec = Field(default_factory=LimitsSpec)
    output: OutputSpec = Field(default_factory=OutputSpec)
    analyses: list[AnalysisEntry] = Field(default_factory=list)

    _built: _Built = PrivateAttr(default_factory=_Built)

    @model_validator(mode="after")
    def _compatible(self):
        shapes = self.shapes
        if self.potential is None:
            kind = "harmonic" if all(not s.has_orientation for s in shapes) else "overlap-volume"
            self.potential = validate_entry("potentials", {"kind": kind})
        pot = registry.create("potentials", self.potential)
        bad = [s.kind for s in shapes if not pot.supports(s)]
        if bad:
            raise ValueError(f"potential: {self.potential['kind']!r} cannot act between grains of "
                             f"kind {sorted(set(bad))}")
        return self

    @property
    def shapes(self) -> list:
        """One shape object per species (``grains[k].shape``), built once.

        The shapes are built while the spec is validated and the same
        (immutable) objects are returned on every call, so a run, an analysis
        or an export that takes them from here constructs each shape (its
        convex hull) only once.  They are rebuilt only if ``grains`` was
        changed after validation.

        Returns
        -------
        list of Shape
            A new list, length ``len(grains)``, of the shared shape objects.
        """
        key = json.dumps([g.shape for g in self.grains], sort_keys=True)
        built = self._built
        if built.key != key:
            built = _Built(key, tuple(registry.create("shapes", g.shape) for g in self.grains))
            self._built = built         # a new object: copies sharing the old one keep theirs
        return list(built.shapes)

    def plugin_entries(self) -> list[tuple[str, dict]]:
        """Every plugin entry of the spec, nested ones included (a shear protocol's
        ``shear_cell``), as ``(role, entry)`` pairs in the order of
        :data:`granular.registry.ROLES` (nested entries after their parent).

        This is what a run uses, for provenance: ``registry.info(role, entry["kind"])``.
        """
        out: list[tuple[str, dict]] = []
        for r in registry.ROLES:
            for entry in self._entries_of(r):
                out.append((r.name, entry))
                out.extend(nested_entries(r.name, entry))
        return out

    def _entries_of(self, r: "registry.Role") -> list[dict]:
        if r.field == "grains[].shape":
            return [g.shape for g in self.grains]
        name, many = r.field.removesuffix("[]"), r.field.endswith("[]")
        value = getattr(self, name)
        return list(value) if many else ([] if value is None else [value])

    @property
    def n_grains(self) -> int:
        return sum(g.count for g in self.grains)

    @classmethod
    def from_file(cls, path: str | Path) -> "RunSpec":
        """Read and validate a JSON spec; errors name the file."""
        return cls.from_data(read_json(path), source=str(path))

    @classmethod
    def from_data(cls, data: Any, source: str = "spec") -> "RunSpec":
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise SpecError(format_errors(exc, source)) from None
        except registry.RegistryError as exc:
            raise SpecError(f"{source}: {exc}") from None

    @classmethod
    def from_stored(cls, data: Any, source: str = "stored spec") -> "RunSpec":
        """Validate a spec stored in a run file (JSON text or data), written by this or an
        older version: parameters that were retired without ever changing a run (an
        optimizer's ``max_iterations``) are dropped first, so older files stay readable."""
        from .optimizers.base import upgrade_stored_spec

        return cls.from_data(upgrade_stored_spec(data), source=source)

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)


class SpecError(ValueError):
    """A run spec is invalid; the message names the file and field."""


def read_json(path: str | Path):
    """The JSON data of a spec file; a :class:`SpecError` naming the file if it cannot be read."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecError(f"{path}: not valid JSON: {exc}") from None


def format_errors(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid run spec ({exc.error_count()} error{'s' * (exc.error_count() > 1)})"]
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def run_spec_schema() -> dict:
    """JSON Schema of a run spec, with every registered plugin's parameters.

    Each role of :data:`granular.registry.ROLES` has a definition
    ``#/$defs/<Role.entry_type>`` (``CellEntry``, ...): one option per
    registered plugin.  Every plugin field - the spec's own and those nested in
    a plugin's parameters, such as a shear protocol's ``shear_cell`` - refers
    to it.
    """
    schema = RunSpec.model_json_schema()
    defs = schema.setdefault("$defs", {})
    for r in registry.ROLES:
        options = []
        for kind in registry.available(r.name):
            try:
                cls = registry.load(r.name, kind)
            except registry.RegistryError:
                continue
            sub = cls.Params.model_json_schema()
            sub.setdefault("properties", {})
            sub["properties"] = {"kind": {"const": kind}, **sub["properties"]}
            sub["required"] = ["kind", *sub.get("required", [])]
            sub["additionalProperties"] = False
            sub["title"] = f"{r.singular} {kind}"
            for k, v in sub.pop("$defs", {}).items():
                defs[k] = v
            options.append(sub)
        defs[r.entry_type] = {"oneOf": options, "title": r.entry_type}
    _replace_plugin_refs(schema)
    return schema


def _replace_plugin_refs(node: Any) -> Any:
    """Replace, in place, every schema node marked as a plugin entry (by :func:`PluginField`)
    with a reference to its role's definition, keeping the field's description and default;
    an optional entry (``X | None`` with default None) becomes the reference alone."""
    if isinstance(node, list):
        return [_replace_plugin_refs(v) for v in node]
    if not isinstance(node, dict):
        return node
    if SCHEMA_ROLE_KEY in node:
        ref = {"$ref": f"#/$defs/{registry.role(node[SCHEMA_ROLE_KEY]).entry_type}"}
        for k in ("description", "default"):
            if k in node:
                ref[k] = node[k]
        return ref
    for k, v in list(node.items()):
        node[k] = _replace_plugin_refs(v)
    options = node.get("anyOf")
    if (isinstance(options, list) and len(options) == 2 and {"type": "null"} in options
            and node.get("default", ...) is None):
        (ref,) = [o for o in options if o != {"type": "null"}]
        if set(ref) == {"$ref"}:
            del node["anyOf"]
            node.update(ref)
            node.pop("default")
    node.pop("title", None) if "$ref" in node else None
    return node
