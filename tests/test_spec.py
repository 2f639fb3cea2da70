"""Run specs: round trips, defaults, and refusal of bad input with the field named."""
from __future__ import annotations

import copy
import json
import math
import warnings

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from granular import registry
from granular.spec import RunSpec, SpecError

from conftest import EXAMPLES

SPHERES = {
    "seed": 3,
    "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 32},
               {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 32}],
    "stress": {"pressure": 1e-3},
}
TETRA = {"seed": 2, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 24}], "stress": {"pressure": 1e-3}}
FULL = {
    **SPHERES,
    "potential": {"kind": "harmonic", "epsilon": 2.0},
    "cell": {"kind": "masked", "free": ["xx", "yy", "zz"]},
    "stress": {"pressure": 1e-3, "deviatoric": [[1e-4, 2e-5, 0.0], [2e-5, -1e-4, 0.0], [0.0, 0.0, 0.0]]},
    "initial": {"kind": "random", "density": 0.01},
    "protocol": {"kind": "pressure-ladder", "factor": 0.5, "steps": 3, "fit_points": 3},
    "optimizer": {"kind": "fire"},
    "broad_phase": {"kind": "brute-force", "skin": 0.2},
    "convergence": {"force": 1e-7, "stress": 1e-7, "max_iterations": 1000, "max_wall_time_s": 10.0},
    "limits": {"displacement": 0.2, "rotation": 0.2, "strain": 0.1},
    "output": {"history_interval": 5, "checkpoint_interval_s": 1.0},
    "analyses": [{"kind": "stress"}, {"kind": "contacts"}],
}


def spec_error(data) -> str:
    with pytest.raises(SpecError) as info:
        RunSpec.from_data(data)
    return str(info.value)


def mutated(base, fn):
    d = copy.deepcopy(base)
    fn(d)
    return d


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("data", [SPHERES, TETRA, FULL], ids=["spheres", "tetrahedra", "full"])
def test_json_round_trip(data):
    spec = RunSpec.from_data(data)
    text = spec.to_json()
    again = RunSpec.from_data(json.loads(text))
    assert again == spec
    assert again.to_json() == text
    # validating the dumped (fully explicit) form changes nothing
    assert RunSpec.from_data(spec.model_dump(mode="json")) == spec


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.json")), ids=lambda p: p.name)
def test_examples_round_trip(path):
    spec = RunSpec.from_file(path)
    assert RunSpec.from_data(json.loads(spec.to_json())) == spec


def _entries(spec: RunSpec):
    out = [("shapes", g.shape) for g in spec.grains]
    out += [("potentials", spec.potential), ("cells", spec.cell), ("optimizers", spec.optimizer),
            ("protocols", spec.protocol), ("broadphases", spec.broad_phase)]
    out += [("analyses", a) for a in spec.analyses]
    return out


@pytest.mark.parametrize("data", [SPHERES, TETRA, FULL], ids=["spheres", "tetrahedra", "full"])
def test_objects_round_trip(data):
    spec = RunSpec.from_data(data)
    for role, entry in _entries(spec):
        obj = registry.create(role, entry)
        assert obj.kind == entry["kind"]
        assert obj.to_spec() == entry, role
        again = registry.create(role, obj.to_spec())
        assert type(again) is type(obj)
        assert again.params == obj.params
        assert json.loads(json.dumps(obj.to_spec())) == obj.to_spec()


def test_defaults_filled():
    spec = RunSpec.from_data(SPHERES)
    dumped = spec.model_dump(mode="json")
    assert dumped["cell"] == {"kind": "variable", **registry.load("cells", "variable").Params().model_dump(mode="json")}
    assert dumped["optimizer"] == {"kind": "lbfgs",
                                   **registry.load("optimizers", "lbfgs").Params().model_dump(mode="json")}
    assert dumped["broad_phase"]["kind"] == "cell-list" and "skin" in dumped["broad_phase"]
    assert dumped["protocol"] == {"kind": "hydrostatic"}
    assert dumped["initial"] == {"kind": "random", "density": 0.001, "cell_strain": 0.0}
    assert dumped["stress"]["deviatoric"] == [[0.0] * 3] * 3
    assert dumped["convergence"]["force"] == 1e-8 and dumped["convergence"]["stress"] == 1e-8
    assert dumped["analyses"] == []
    assert dumped["version"] == 1
    # the shape's own defaults too
    tet = RunSpec.from_data(TETRA)
    assert tet.grains[0].shape == {"kind": "tetrahedron",
                                   **registry.load("shapes", "tetrahedron").Params().model_dump(mode="json")}


def test_potential_default_by_shape():
    assert RunSpec.from_data(SPHERES).potential == {"kind": "harmonic", "epsilon": 1.0}
    assert RunSpec.from_data(TETRA).potential == {"kind": "overlap-volume", "modulus": 1.0}
    cubes = mutated(TETRA, lambda d: d["grains"].append({"shape": {"kind": "octahedral", "s": 0.5}, "count": 3}))
    assert RunSpec.from_data(cubes).potential["kind"] == "overlap-volume"


@pytest.mark.parametrize("data,potential", [(SPHERES, "overlap-volume"), (TETRA, "harmonic")])
def test_mismatched_potential_refused(data, potential):
    msg = spec_error(mutated(data, lambda d: d.update(potential={"kind": potential})))
    assert "potential" in msg and potential in msg


def test_mixed_spheres_and_polyhedra_refused():
    msg = spec_error(mutated(SPHERES, lambda d: d["grains"].append({"shape": {"kind": "cube"}, "count": 2})))
    assert "potential" in msg and "sphere" in msg


# --------------------------------------------------------------------------- bad input
def _located(msg: str, loc: str) -> bool:
    """The message has a line starting with the field path ``loc``."""
    return any(line.strip().startswith(loc + ":") for line in msg.splitlines())


BAD = {
    "unknown top-level field": (lambda d: d.update(colour="red"), "colour", "extra"),
    "unknown field in plugin": (lambda d: d["grains"][0]["shape"].update(radius=1.0), "grains.0.shape", "radius"),
    "unknown field in cell plugin": (lambda d: d.update(cell={"kind": "masked", "fre": ["xx"]}), "cell", "fre"),
    "unknown field in nested model": (lambda d: d["stress"].update(tau=0), "stress.tau", "extra"),
    "plugin without kind": (lambda d: d.update(optimizer={"memory": 3}), "optimizer", "kind"),
    "negative count": (lambda d: d["grains"][0].update(count=-3), "grains.0.count", "greater than 0"),
    "zero count": (lambda d: d["grains"][1].update(count=0), "grains.1.count", "greater than 0"),
    "zero pressure": (lambda d: d["stress"].update(pressure=0.0), "stress.pressure", "greater than 0"),
    "negative pressure": (lambda d: d["stress"].update(pressure=-1e-3), "stress.pressure", "greater than 0"),
    "nan pressure": (lambda d: d["stress"].update(pressure=float("nan")), "stress.pressure", "finite"),
    "inf pressure": (lambda d: d["stress"].update(pressure=float("inf")), "stress.pressure", "finite"),
    "nan diameter": (lambda d: d["grains"][0]["shape"].update(diameter=float("nan")), "grains.0.shape", "finite"),
    "inf density": (lambda d: d.update(initial={"kind": "random", "density": float("inf")}),
                    "initial.random.density", "finite"),
    "nan deviatoric": (lambda d: d["stress"].update(deviatoric=[[float("nan"), 0, 0], [0, 0, 0], [0, 0, 0]]),
                       "stress.deviatoric.0.0", "finite"),
    "-inf epsilon": (lambda d: d.update(potential={"kind": "harmonic", "epsilon": float("-inf")}), "potential",
                     "finite"),
    "non-symmetric deviatoric": (lambda d: d["stress"].update(deviatoric=[[0, 1e-4, 0], [0, 0, 0], [0, 0, 0]]),
                                 "stress.deviatoric", "symmetric"),
    "non-traceless deviatoric": (lambda d: d["stress"].update(deviatoric=[[1e-4, 0, 0], [0, 0, 0], [0, 0, 0]]),
                                 "stress.deviatoric", "traceless"),
    "deviatoric not 3x3": (lambda d: d["stress"].update(deviatoric=[[0, 0], [0, 0]]), "stress.deviatoric", "3"),
    "count as string": (lambda d: d["grains"][0].update(count="ten"), "grains.0.count", "integer"),
    "fractional count": (lambda d: d["grains"][0].update(count=2.5), "grains.0.count", "integer"),
    "seed as string": (lambda d: d.update(seed="abc"), "seed", "integer"),
    "negative seed": (lambda d: d.update(seed=-1), "seed", "greater than or equal"),
    "missing seed": (lambda d: d.pop("seed"), "seed", "required"),
    "grains not a list": (lambda d: d.update(grains={"shape": "sphere"}), "grains", "list"),
    "empty grains": (lambda d: d.update(grains=[]), "grains", "at least 1"),
    "plugin as string": (lambda d: d.update(cell="variable"), "cell", "dictionary"),
    "pressure as list": (lambda d: d["stress"].update(pressure=[1e-3]), "stress.pressure", "number"),
    "bad version": (lambda d: d.update(version=2), "version", "1"),
    "bad initial kind": (lambda d: d.update(initial={"kind": "lattice"}), "initial", "kind"),
    "out of range strain": (lambda d: d.update(limits={"strain": 5.0}), "limits.strain", "less than"),
    "bad mask entry": (lambda d: d.update(cell={"kind": "masked", "free": ["qq"]}), "cell", "qq"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_names_field(name):
    fn, loc, words = BAD[name]
    msg = spec_error(mutated(SPHERES, fn))
    assert msg.startswith("spec: invalid run spec"), msg
    assert _located(msg, loc), f"field {loc!r} not named:\n{msg}"
    assert words.lower() in msg.lower(), msg
    assert "Traceback" not in msg


@pytest.mark.parametrize("role,field", [("shapes", "grains.0.shape"), ("cells", "cell"), ("optimizers", "optimizer"),
                                        ("protocols", "protocol"), ("broadphases", "broad_phase"),
                                        ("potentials", "potential"), ("analyses", "analyses.0")])
def test_unknown_plugin_kind_lists_available(role, field):
    def fn(d):
        if role == "shapes":
            d["grains"][0]["shape"] = {"kind": "blob"}
        elif role == "analyses":
            d["analyses"] = [{"kind": "blob"}]
        else:
            d[field] = {"kind": "blob"}
    msg = spec_error(mutated(SPHERES, fn))
    assert _located(msg, field), msg
    assert "'blob'" in msg
    for name in registry.available(role):
        assert name in msg, f"{name} not listed:\n{msg}"


def test_several_errors_reported_together():
    def fn(d):
        d["grains"][0]["count"] = -1
        d["stress"]["pressure"] = 0
        d["extra"] = 1
    msg = spec_error(mutated(SPHERES, fn))
    assert _located(msg, "grains.0.count") and _located(msg, "stress.pressure") and _located(msg, "extra")
    assert "3 errors" in msg


def test_from_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(mutated(SPHERES, lambda d: d["grains"][0].update(count=-1))))
    with pytest.raises(SpecError) as info:
        RunSpec.from_file(bad)
    assert str(bad) in str(info.value) and "grains.0.count" in str(info.value)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(SpecError, match="not valid JSON"):
        RunSpec.from_file(broken)
    with pytest.raises(SpecError, match="cannot read"):
        RunSpec.from_file(tmp_path / "missing.json")


# Accepted specs must describe grains with finite geometry (the spec module promises
# "NaN/inf and out-of-range numbers are errors").  Extreme but finite sizes used to pass
# the ``gt=0`` checks and give shapes whose volume or radii overflow to inf/NaN
# (found by this suite; the shapes now bound their sizes).
@pytest.mark.parametrize("shape", [{"kind": "sphere", "diameter": 1e300},
                                   {"kind": "octahedral", "s": 0.5, "volume": 1e300},
                                   {"kind": "tetrahedron", "volume": 1e-320}],
                         ids=["sphere-1e300", "octahedral-1e300", "tetrahedron-1e-320"])
def test_accepted_shapes_have_finite_geometry(shape):
    base = SPHERES if shape["kind"] == "sphere" else TETRA
    data = mutated(base, lambda d: d.update(grains=[{"shape": shape, "count": 4}]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            spec = RunSpec.from_data(data)
        except SpecError:
            return  # refused: fine
        s = registry.create("shapes", spec.grains[0].shape)
        assert all(math.isfinite(v) and v > 0 for v in (s.volume, s.circumradius, s.inradius))


# --------------------------------------------------------------------------- fuzzing
_json = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20)

_KEYS = ["seed", "grains", "potential", "cell", "stress", "initial", "protocol", "optimizer",
         "broad_phase", "convergence", "limits", "output", "analyses", "version", "kind", "count", "shape",
         "pressure", "deviatoric", "diameter", "volume", "s", "free", "density", "path", "vertices"]
_KINDS = sorted({n for role in registry.GROUPS for n in registry.available(role)}) + ["random", "file"]
_values = (_json | st.sampled_from(_KINDS) | st.sampled_from([0, -1, 1, 0.5, 1e-3, 1e308, -0.0, 2**63])
           | st.builds(lambda k: {"kind": k}, st.sampled_from(_KINDS)))


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_specs(draw):
    data = copy.deepcopy(draw(st.sampled_from([SPHERES, TETRA, FULL])))
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(data))
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if not path:
            continue
        parent = data
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        if op == "replace":
            parent[key] = draw(_values)
        elif op == "delete":
            del parent[key]
        elif isinstance(parent[key], dict):
            parent[key][draw(st.sampled_from(_KEYS) | st.text(max_size=5))] = draw(_values)
        elif isinstance(parent[key], list):
            parent[key].append(draw(_values))
    return data


def _only_spec_errors(data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            spec = RunSpec.from_data(data)
        except SpecError as exc:
            msg = str(exc)
            assert msg.startswith("spec: ") and len(msg.splitlines()) >= 1
            return
    assert isinstance(spec, RunSpec)
    # anything accepted dumps to plain JSON and reads back the same
    assert RunSpec.from_data(json.loads(spec.to_json())) == spec


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_json | st.dictionaries(st.sampled_from(_KEYS), _values, max_size=6))
def test_fuzz_random_data(data):
    _only_spec_errors(data)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_specs())
def test_fuzz_mutated_specs(data):
    _only_spec_errors(data)


# --------------------------------------------------------------------------- nested plugin entries
RAMP = {"seed": 1, "grains": [{"shape": {"kind": "cube"}, "count": 8}], "stress": {"pressure": 1e-3},
        "protocol": {"kind": "shear-ramp", "steps": 2}}


@pytest.mark.parametrize("protocol", ["shear-ramp", "oscillatory-shear"])
def test_nested_plugin_entry_validated_up_front(protocol):
    """A shear protocol's ``shear_cell`` is a cell entry, checked when the spec is (it used to
    be a plain dict, refused only when the first shear stage started, after the jam)."""
    def with_cell(cell):
        return mutated(RAMP, lambda d: d.update(protocol={"kind": protocol, "shear_cell": cell}))

    msg = spec_error(with_cell({"kind": "no-such-cell", "bogus": 1}))
    assert _located(msg, "protocol") and "shear_cell" in msg and "'no-such-cell'" in msg
    for name in registry.available("cells"):
        assert name in msg
    msg = spec_error(with_cell({"kind": "fixed-shape", "bogus": 1}))
    assert "shear_cell" in msg and "bogus" in msg
    msg = spec_error(with_cell({"kind": "variable", "rebase_strain": -1}))
    assert "shear_cell" in msg and "rebase_strain" in msg
    msg = spec_error(with_cell("variable"))
    assert "shear_cell" in msg and "with a 'kind' naming a cell, got str 'variable'" in msg
    assert RunSpec.from_data(with_cell({"kind": "fixed-shape"})).protocol["shear_cell"]["kind"] == "fixed-shape"


def test_nested_plugin_entry_refused_by_granular_validate(tmp_path):
    from conftest import run_cli

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(mutated(RAMP, lambda d: d["protocol"].update(
        shear_cell={"kind": "no-such-cell", "bogus": 1}))))
    proc = run_cli("validate", str(bad), check_rc=2, timeout=120)
    assert "shear_cell" in proc.stderr and "no-such-cell" in proc.stderr


def test_nested_plugin_entry_refused_in_sweep_points():
    from granular.sweep.spec import load_sweep

    sweep = {"base": RAMP, "axes": {"protocol.shear_cell": [{"kind": "variable"}, {"kind": "no-such-cell"}]}}
    with pytest.raises(SpecError) as info:
        load_sweep(sweep)
    msg = str(info.value)
    assert "point 1" in msg and "shear_cell" in msg and "no-such-cell" in msg and "point 0" not in msg


def test_nested_plugin_entry_normalized_and_round_trips():
    cell_defaults = registry.load("cells", "variable").Params().model_dump(mode="json")
    spec = RunSpec.from_data(RAMP)
    assert spec.protocol["shear_cell"] == {"kind": "variable", **cell_defaults}   # default filled
    given = RunSpec.from_data(mutated(RAMP, lambda d: d["protocol"].update(shear_cell={"kind": "variable"})))
    assert given == spec
    text = spec.to_json()
    again = RunSpec.from_data(json.loads(text))
    assert again == spec and again.to_json() == text
    # the protocol object holds the same normalized entry and writes it back
    proto = registry.create("protocols", spec.protocol)
    assert proto.to_spec() == spec.protocol
    # and it is part of what the run uses
    assert spec.plugin_entries().count(("cells", {"kind": "variable", **cell_defaults})) == 2


def test_nested_plugin_entry_in_schema():
    from granular.spec import run_spec_schema

    schema = run_spec_schema()
    ramp = next(o for o in schema["$defs"]["ProtocolEntry"]["oneOf"]
                if o["properties"]["kind"] == {"const": "shear-ramp"})
    field = ramp["properties"]["shear_cell"]
    assert field["$ref"] == "#/$defs/CellEntry"
    assert field["description"] == "Cell strategy during the shear steps."
    # no plugin-entry marker is left anywhere, every reference resolves
    text = json.dumps(schema)
    assert "x-granular-role" not in text
    for ref in set(__import__("re").findall(r'"\$ref": "#/\$defs/([^"]+)"', text)):
        assert ref in schema["$defs"], ref
    props = schema["properties"]
    assert props["cell"]["$ref"] == "#/$defs/CellEntry" and props["potential"]["$ref"] == "#/$defs/PotentialEntry"
    assert props["analyses"]["items"] == {"$ref": "#/$defs/AnalysisEntry"}
    assert schema["$defs"]["GrainSpec"]["properties"]["shape"] == {"$ref": "#/$defs/ShapeEntry"}


def test_plugin_field_usable_by_any_plugin():
    """The field type a plugin's own Params can use for an entry of another role."""
    from pydantic import Field, ValidationError

    from granular._plugin import Parameters, PluginField, nested_entries, plugin_fields

    class Params(Parameters):
        optimizer: PluginField("optimizers") = Field(default_factory=lambda: {"kind": "fire"},
                                                     validate_default=True)
        extra: list[PluginField("analyses")] = []
        maybe: PluginField("cells") | None = None

    p = Params()
    assert p.optimizer == {"kind": "fire", **registry.load("optimizers", "fire").Params().model_dump(mode="json")}
    assert plugin_fields(Params) == {"optimizer": ("optimizers", False), "extra": ("analyses", True),
                                     "maybe": ("cells", False)}
    assert Params(extra=[{"kind": "stress"}], maybe={"kind": "fixed"}).extra == [{"kind": "stress"}]
    with pytest.raises(ValidationError, match="unknown optimizer 'nope'"):
        Params(optimizer={"kind": "nope"})
    with pytest.raises(registry.RegistryError, match="roles are"):
        PluginField("optimiser")
    assert nested_entries("protocols", RunSpec.from_data(RAMP).protocol) == [
        ("cells", RunSpec.from_data(RAMP).protocol["shear_cell"])]


# --------------------------------------------------------------------------- each object built once
TWO_SPECIES = {"seed": 4, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 3},
                                     {"shape": {"kind": "octahedral", "s": 0.3}, "count": 2}],
               "stress": {"pressure": 1e-3}}


@pytest.fixture
def hull_count(monkeypatch):
    """Number of convex hulls built (calls of the polyhedron hull builder)."""
    from granular.shapes import polyhedron

    calls = []
    real = polyhedron._hull_faces

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)
    monkeypatch.setattr(polyhedron, "_hull_faces", counting)
    return calls


def test_spec_builds_each_shape_once(hull_count):
    spec = RunSpec.from_data(TWO_SPECIES)
    assert len(hull_count) == 2                      # validation built one shape per species
    shapes = spec.shapes
    assert [s.kind for s in shapes] == ["tetrahedron", "octahedral"]
    assert all(a is b for a, b in zip(shapes, spec.shapes))
    assert len(hull_count) == 2
    # copies share them; a changed species is rebuilt (and only that copy sees it)
    copy_ = spec.model_copy(deep=True)
    assert all(a is b for a, b in zip(copy_.shapes, shapes)) and copy_ == spec
    changed = spec.model_copy(deep=True)
    changed.grains[1].shape = {"kind": "cube", "volume": 1.0}
    assert [s.kind for s in changed.shapes] == ["tetrahedron", "cube"]
    assert spec.shapes[1] is shapes[1]
    assert RunSpec.from_data(spec.model_dump(mode="json")) == spec


def test_run_builds_each_shape_once(hull_count):
    """RunSpec.from_data + building the run construct each shape (its hull) once: the builder
    takes the spec's shapes (it used to build every hull a second time)."""
    from granular.simulation import Simulation

    spec = RunSpec.from_data(TWO_SPECIES)
    sim = Simulation(spec)
    assert len(hull_count) == 2
    assert all(a is b for a, b in zip(sim.shapes, spec.shapes))


def test_shared_shapes_are_immutable():
    spec = RunSpec.from_data(mutated(TWO_SPECIES, lambda d: d["grains"].append(
        {"shape": {"kind": "polyhedron", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "count": 1})))
    for shape in spec.shapes:
        with pytest.raises(Exception):
            shape.params.volume = 2.0                            # frozen parameters
        for name in ("vertices", "face_normals", "face_offsets", "face_areas", "edges", "inertia"):
            assert not getattr(shape, name).flags.writeable, name
        for face in shape.faces:
            assert not face.flags.writeable
    poly = spec.shapes[2]
    assert isinstance(poly.params.vertices, tuple) and isinstance(poly.params.vertices[0], tuple)
    assert poly.to_spec()["vertices"] == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]


def test_built_shapes_not_pickled():
    import pickle

    spec = RunSpec.from_data(TWO_SPECIES)
    again = pickle.loads(pickle.dumps(spec))
    assert again == spec and [s.params for s in again.shapes] == [s.params for s in spec.shapes]


def test_sweep_point_written_before_nested_defaults_is_not_a_mismatch(tmp_path):
    """A sweep point's file written when ``shear_cell`` was stored as given ({"kind":
    "variable"}) is a run of the same spec now that the spec stores it normalized."""
    import h5py

    from granular.io.hdf5 import FORMAT
    from granular.sweep.run import point_status

    spec = RunSpec.from_data(RAMP)
    old = json.loads(spec.to_json())
    old["protocol"]["shear_cell"] = {"kind": "variable"}               # as files stored it before
    path = tmp_path / "p.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update(format=FORMAT, complete=True, converged=True, spec=json.dumps(old))
        for name in ("state/cell", "state/fractional", "state/species"):
            f[name] = [0]
    assert point_status(path, spec) == "done"
    other = RunSpec.from_data(mutated(RAMP, lambda d: d["protocol"].update(shear_cell={"kind": "fixed-shape"})))
    assert point_status(path, other) == "mismatch"
    with h5py.File(path, "a") as f:
        f.attrs["spec"] = json.dumps({**old, "seed": -1})            # no longer a valid spec
    assert point_status(path, spec) == "mismatch"


# -- the iteration limit: "auto" grows with N (issue #13, goal 4) ----------------------------
def _with_counts(n_small: int, n_large: int, **convergence) -> dict:
    data = copy.deepcopy(SPHERES)
    data["grains"][0]["count"] = n_small
    data["grains"][1]["count"] = n_large
    if convergence:
        data["convergence"] = convergence
    return data


def test_iteration_limit_auto_grows_with_the_scene():
    from granular.spec import AUTO_ITERATIONS_MIN, AUTO_ITERATIONS_PER_GRAIN

    small = RunSpec.from_data(_with_counts(32, 32))
    assert small.convergence.max_iterations == "auto"
    assert small.convergence.iteration_limit(small.n_grains) == AUTO_ITERATIONS_MIN == 200_000
    big = RunSpec.from_data(_with_counts(6400, 6400))
    assert big.convergence.iteration_limit(big.n_grains) == AUTO_ITERATIONS_PER_GRAIN * 12_800 == 1_280_000
    fixed = RunSpec.from_data(_with_counts(6400, 6400, max_iterations=5000))
    assert fixed.convergence.iteration_limit(fixed.n_grains) == 5000
    # "auto" is kept as written (a file stores what the user asked for)
    assert json.loads(big.to_json())["convergence"]["max_iterations"] == "auto"


@pytest.mark.parametrize("bad, shown", [("Auto", '"Auto"'), ("100", '"100"'), (True, "true"), (0, "0"),
                                        (-5, "-5"), (2.5, "2.5"), (None, "null"), ([100], "[100]")])
def test_iteration_limit_refuses_what_is_not_an_integer_or_auto(bad, shown):
    """One line per wrong value, naming the field and what it takes."""
    with pytest.raises(SpecError) as info:
        RunSpec.from_data(_with_counts(4, 4, max_iterations=bad))
    lines = str(info.value).splitlines()
    assert lines[1:] == [f'  convergence.max_iterations: expected a positive integer or "auto", got {shown}']


def test_iteration_limit_takes_integral_numbers():
    assert RunSpec.from_data(_with_counts(4, 4, max_iterations=1e5)).convergence.max_iterations == 100_000
    assert RunSpec.from_data(_with_counts(4, 4, max_iterations=7)).convergence.max_iterations == 7


def test_iteration_limit_auto_is_the_old_default_for_older_files():
    """A file written when the default was a fixed 200 000 is a run of the same spec where
    "auto" means 200 000 (N ≤ 2000), and not where it means more (the runs differ)."""
    from granular.spec import same_spec

    for counts, same in (((32, 32), True), ((1000, 1000), True), ((1500, 1500), False)):
        spec = RunSpec.from_data(_with_counts(*counts))
        old = json.loads(spec.stored_json())
        old["convergence"]["max_iterations"] = 200_000          # as files stored the old default
        diff = same_spec(json.dumps(old), spec)
        assert (diff is None) == same, (counts, diff)
        if not same:
            assert diff.startswith("convergence.max_iterations"), diff
        explicit = RunSpec.from_data(_with_counts(*counts, max_iterations=200_000))
        assert same_spec(json.dumps(old), explicit) is None


def test_run_stops_at_the_auto_limit(monkeypatch):
    """The loop takes the resolved limit: with the minimum made 3 and 1 per grain, 8 grains
    stop after 8 iterations, not converged."""
    from granular import spec as spec_module
    from granular.simulation import Simulation

    monkeypatch.setattr(spec_module, "AUTO_ITERATIONS_MIN", 3)
    monkeypatch.setattr(spec_module, "AUTO_ITERATIONS_PER_GRAIN", 1)
    result = Simulation(_with_counts(4, 4)).run()
    assert result.summary["iterations"] == 8
    assert not result.summary["converged"]
