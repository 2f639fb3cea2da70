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
    assert dumped["initial"] == {"kind": "random", "density": 0.001}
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
