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
from ._strict import _show, refuse_coercion
from ._plugin import SCHEMA_ROLE_KEY, PluginField, nested_entries, plugin_fields, validate_entry

__all__ = ["RunSpec", "SpecError", "PluginField", "read_json", "format_errors", "run_spec_schema",
           "ShapeEntry", "PotentialEntry", "CellEntry", "OptimizerEntry", "ProtocolEntry",
           "BroadPhaseEntry", "AnalysisEntry"]


class _Plain(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


class Strict(_Plain):
    @field_validator("*", mode="before")
    @classmethod
    def _no_coercion(cls, value, info):  # "pressure": true, "count": "8" are errors (granular._strict)
        return refuse_coercion(cls, value, info)


#: Most grains a run may have (a larger count is refused when the spec is read, before
#: any memory is allocated): a million spheres take hours, a million polyhedra days.
MAX_GRAINS = 1_000_000
#: Relative tolerance of the symmetry and trace checks of the deviatoric stress, on the
#: scale max(p, max |τ_ij|) (the checks are relative: at p = 1e-12 a trace of 0.9 p fails).
DEVIATORIC_RTOL = 1e-12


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
    count: int = Field(gt=0, le=MAX_GRAINS, description="Number of grains of this species.")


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
    def _dev(cls, v, info):
        if len(v) != 3 or any(len(r) != 3 for r in v):
            raise ValueError("must be a 3×3 matrix")
        # relative to the stress scale of the spec, never absolute: at p = 1e-12 a trace of
        # 0.9 p is not "traceless" (the pressure is validated first; absent if it was wrong)
        p = info.data.get("pressure")
        scale = max(p or 0.0, max(abs(x) for r in v for x in r))
        tol = DEVIATORIC_RTOL * scale
        if any(abs(v[a][b] - v[b][a]) > tol for a in range(3) for b in range(3)):
            raise ValueError(f"must be symmetric (to {DEVIATORIC_RTOL:g} of max(p, |τ|) = {scale:.6g})")
        tr = v[0][0] + v[1][1] + v[2][2]
        if abs(tr) > tol:
            rel = f", {abs(tr) / p:.3g} × the pressure" if p else ""
            raise ValueError(f"must be traceless (trace is {tr:.6g}{rel}); put the mean stress in 'pressure'")
        return v


class RandomStart(_Plain):   # not Strict: "kind" is a discriminator (no before-validators)
    """Random centroids and uniformly random orientations in a cubic cell (or a randomly
    strained one, `cell_strain`) at density φ0."""

    kind: Literal["random"] = "random"
    density: float = Field(0.001, gt=0, lt=1, description="Initial packing fraction φ0.")
    cell_strain: float = Field(0.0, ge=0, le=0.5, description="Largest entry of a random symmetric "
                               "strain ε given to the cubic cell, h ∝ I + ε at the same φ0 (0: a "
                               "cube).  One sphere in a cubic cell is a symmetric stationary point "
                               "that never shears; a lattice search needs ε ≠ 0 there.")

    @field_validator("density", "cell_strain", mode="before")
    @classmethod
    def _no_coercion(cls, value, info):
        return refuse_coercion(cls, value, info)


class FileStart(_Plain):   # not Strict: "kind" is a discriminator
    """Start from a packing made elsewhere: a granular run file (its final or checkpointed
    state), a GSD frame (HOOMD-blue) or an extended-XYZ file (ASE, OVITO)."""

    kind: Literal["file"]
    path: str
    format: Literal["hdf5", "gsd", "xyz"] = Field("hdf5", description="File format: a granular run "
                                                  "file, a GSD frame or an extended-XYZ file.")
    frame: int = Field(-1, description="GSD frame index (format 'gsd' only; -1 = the last).")

    @field_validator("frame", mode="before")
    @classmethod
    def _no_coercion(cls, value, info):
        return refuse_coercion(cls, value, info)


InitialSpec = Annotated[Union[RandomStart, FileStart], Field(discriminator="kind")]


class ConvergenceSpec(Strict):
    """When a minimization is done (all relative, dimensionless)."""

    force: float = Field(1e-8, gt=0, description="Largest net force (torque) on a grain over the mean "
                         "contact force (× mean interaction radius).")
    stress: float = Field(1e-8, gt=0, description="Largest cell residual: |σ_net,ij|/p for each free "
                          "metric entry (|p_int/p - 1| for a fixed-shape cell).")
    max_iterations: Union[Annotated[int, Field(gt=0)], Literal["auto"]] = Field(
        "auto", description="Most optimizer iterations of one minimization (each stage of a protocol). "
        "\"auto\": max(200 000, 100 N) for N grains, since the iterations to jam grow with N "
        "(docs/performance.md, \"Iterations against N\").")
    max_wall_time_s: float | None = Field(None, gt=0, description="Stop (not converged) after this long.")

    @field_validator("max_iterations", mode="before")
    @classmethod
    def _positive_integer_or_auto(cls, value):
        # one message for every wrong value (pydantic's would name its union members)
        if isinstance(value, str) and value == "auto":
            return value
        if (isinstance(value, int) and not isinstance(value, bool) and value > 0) or (
                isinstance(value, float) and value.is_integer() and value > 0):
            return int(value)
        raise ValueError(f'expected a positive integer or "auto", got {_show(value)}')

    def iteration_limit(self, n_grains: int) -> int:
        """``max_iterations`` for a scene of ``n_grains`` grains (``"auto"`` resolved)."""
        if self.max_iterations == "auto":
            return auto_iteration_limit(n_grains)
        return int(self.max_iterations)


#: The automatic iteration limit (``convergence.max_iterations = "auto"``): at least
#: :data:`AUTO_ITERATIONS_MIN`, and :data:`AUTO_ITERATIONS_PER_GRAIN` per grain.  Until
#: December 2026 the default was a fixed 200 000, which stops a 12 800-sphere jam
#: (docs/performance.md); for N ≤ 2000 the two are the same limit, so older run files of
#: such scenes resume under the new default.
AUTO_ITERATIONS_MIN = 200_000
AUTO_ITERATIONS_PER_GRAIN = 100


def auto_iteration_limit(n_grains: int) -> int:
    """``max(AUTO_ITERATIONS_MIN, AUTO_ITERATIONS_PER_GRAIN × n_grains)``."""
    return max(AUTO_ITERATIONS_MIN, AUTO_ITERATIONS_PER_GRAIN * int(n_grains))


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
        if self.n_grains > MAX_GRAINS:
            raise ValueError(f"grains: {self.n_grains} grains in all; granular runs at most {MAX_GRAINS}")
        shapes = self.shapes
        if self.potential is None:
            kind = "harmonic" if all(not s.has_orientation for s in shapes) else "overlap-volume"
            self.potential = validate_entry("potentials", {"kind": kind})
        pot = registry.create("potentials", self.potential)
        bad = [s.kind for s in shapes if not pot.supports(s)]
        if bad:
            raise ValueError(f"potential: {self.potential['kind']!r} cannot act between grains of "
                             f"kind {sorted(set(bad))}")
        if isinstance(self.initial, FileStart):
            starts = registry.create("protocols", self.protocol).random_starts
            if starts > 1:
                raise ValueError(f"initial: protocol {self.protocol['kind']!r} draws {starts} seeded "
                                 "starts, but a start from a file is the same every time; use the "
                                 "random initial state")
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
        """Read and validate a JSON spec; errors name the file.  Relative file paths in it
        (a mesh shape's ``path``, a file start's ``path``) are taken relative to the spec
        file's folder (:func:`resolve_paths`)."""
        path = Path(path)
        return cls.from_data(resolve_paths(read_json(path), path.parent), source=str(path))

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

    def stored_data(self) -> dict:
        """The spec as a run file stores it: self-contained.

        Each grain's shape entry is the entry of the shape as built (``shape.to_spec()``),
        so what a shape read from an outside file needs (a mesh's vertices) is in the
        run file, and exporting, analysing, rendering or resuming the run never reads
        that file again.  Compare specs in this form (a resume, a sweep's files): a mesh
        edited since the run is then a different spec.
        """
        data = self.model_dump(mode="json")
        for k, shape in enumerate(self.shapes):
            built = shape.to_spec()
            if built != data["grains"][k]["shape"] and built.get("kind") == data["grains"][k]["shape"]["kind"]:
                data["grains"][k]["shape"] = built
        return data

    def stored_json(self) -> str:
        """:meth:`stored_data` as JSON text (what :class:`granular.record.RunFile` writes)."""
        return json.dumps(self.stored_data())


def _first_difference(a: Any, b: Any, where: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            d = _first_difference(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{where}.{k}" if where else k)
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{where}.{i}" if where else str(i))
            if d is not None:
                return d
        return None
    return None if a == b else (where or "(top level)")


def same_spec(stored: Any, spec: "RunSpec", source: str = "stored spec") -> str | None:
    """``None`` if the spec stored in a run file (JSON text or data) is a run of ``spec``,
    else the dotted path of the first field that differs.

    Both are compared self-contained (:meth:`RunSpec.stored_data`: a mesh edited since the
    run differs) and normalized (a file written before a plugin gained a defaulted
    parameter, or without a mesh's vertices, is still a run of the same spec)."""
    if isinstance(stored, (bytes, str)):
        try:
            stored = json.loads(stored)
        except (TypeError, ValueError):
            return "(the stored spec is not JSON)"
    mine = spec.stored_data()
    if stored == mine or stored == spec.model_dump(mode="json"):
        return None
    try:
        theirs_spec = RunSpec.from_stored(stored, source=source)
        theirs = theirs_spec.stored_data()
    except SpecError as exc:
        return f"the stored spec is not valid: {str(exc).splitlines()[0]}"
    except ValueError as exc:  # a mesh file of an older run that cannot be read
        return f"the stored spec cannot be built: {' '.join(str(exc).split())}"
    # the iteration limit as it applies ("auto" and the integer it stands for are one run)
    theirs["convergence"]["max_iterations"] = theirs_spec.convergence.iteration_limit(theirs_spec.n_grains)
    mine["convergence"]["max_iterations"] = spec.convergence.iteration_limit(spec.n_grains)
    return _first_difference(theirs, mine)


class SpecError(ValueError):
    """A run spec is invalid; the message names the file and field."""


#: Deepest nesting of objects and lists accepted in a JSON spec (a run spec nests 5 deep).
MAX_JSON_DEPTH = 64


def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


class _DuplicateKey(ValueError):
    pass


def _depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` in JSON text (strings skipped), without recursion."""
    depth = best = 0
    in_str = esc = False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
        elif ch in "]}":
            depth -= 1
    return best


def parse_json(text: str, source: str):
    """JSON data of ``text`` with the checks a spec needs: a key given twice in one object,
    nesting deeper than :data:`MAX_JSON_DEPTH` and invalid JSON are :class:`SpecError`
    naming ``source`` (never a silent last-value-wins, never a ``RecursionError``)."""
    if _depth(text) > MAX_JSON_DEPTH:
        raise SpecError(f"{source}: nested more than {MAX_JSON_DEPTH} levels deep; not a run spec")
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise SpecError(f"{source}: the key {exc.args[0]!r} is given twice in one object "
                        "(JSON readers disagree on which value wins; keep one)") from None
    except json.JSONDecodeError as exc:
        raise SpecError(f"{source}: not valid JSON: {exc}") from None
    except RecursionError:
        raise SpecError(f"{source}: nested too deeply; not a run spec") from None


def read_json(path: str | Path):
    """The JSON data of a spec file; a :class:`SpecError` naming the file if it cannot be read
    (missing, a folder, FIFO or device, larger than :data:`granular.io.inputs.MAX_SPEC_BYTES`,
    binary, invalid JSON, a duplicate key, absurdly deep nesting)."""
    from .io.inputs import MAX_SPEC_BYTES, InputFileError, read_input_text

    path = Path(path)
    try:
        text = read_input_text(path, limit=MAX_SPEC_BYTES)
    except InputFileError as exc:
        raise SpecError(str(exc)) from None
    return parse_json(text, str(path))


def resolve_paths(data: Any, root: str | Path) -> Any:
    """A copy of spec ``data`` in which every relative file path a grain's shape
    (``grains[].shape.path``, a mesh) or a file start (``initial.path``) names is joined
    to ``root`` (the folder of the spec file), so a spec means the same files from every
    working directory."""
    import copy

    if not isinstance(data, dict):
        return data
    data = copy.deepcopy(data)
    root = Path(root)

    def fix(entry):
        if isinstance(entry, dict) and isinstance(entry.get("path"), str) and entry["path"]:
            p = Path(entry["path"])
            if not p.is_absolute():
                entry["path"] = str(root / p)

    grains = data.get("grains")
    for g in grains if isinstance(grains, list) else []:
        if isinstance(g, dict):
            fix(g.get("shape"))
    if isinstance(data.get("initial"), dict) and data["initial"].get("kind") == "file":
        fix(data["initial"])
    return data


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
