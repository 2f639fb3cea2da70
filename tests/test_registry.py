"""The plugin registry: every entry point loads, unknown and duplicate names are
errors listing what is available, and nothing heavy is imported before it is used."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from importlib.metadata import EntryPoint

import pytest

from granular import registry
from granular._plugin import Plugin

from conftest import run_cli

ALL = [(role, name) for role in registry.GROUPS for name in registry.available(role)]


@pytest.fixture
def fresh_registry():
    """Forget cached entry points before and after the test (monkeypatches are undone first)."""
    registry.refresh()
    yield
    registry.refresh()


def test_every_role_has_plugins():
    for role in registry.GROUPS:
        assert registry.available(role), role
    assert set(registry.GROUPS) == {"shapes", "potentials", "cells", "optimizers", "protocols",
                                    "broadphases", "analyses"}


@pytest.mark.parametrize("role,name", ALL, ids=[f"{r}/{n}" for r, n in ALL])
def test_every_registered_name_loads(role, name):
    cls = registry.load(role, name)
    assert isinstance(cls, type) and issubclass(cls, Plugin)
    assert cls.kind == name
    assert registry.load(role, name) is cls          # cached
    info = registry.info(role, name)
    assert info.role == role and info.name == name and ":" in info.value
    assert info.distribution != "unknown"


@pytest.mark.parametrize("role", list(registry.GROUPS))
def test_unknown_name_lists_available(role):
    with pytest.raises(registry.RegistryError) as exc:
        registry.load(role, "no-such-plugin")
    msg = str(exc.value)
    assert "'no-such-plugin'" in msg
    for name in registry.available(role):
        assert name in msg
    with pytest.raises(registry.RegistryError):
        registry.create(role, {"kind": "no-such-plugin"})
    with pytest.raises(registry.RegistryError, match="kind"):
        registry.create(role, {})


def test_unknown_role():
    with pytest.raises(registry.RegistryError, match="shapes"):
        registry.available("flavours")


class _FakeDist:
    def __init__(self, name, version):
        self.metadata = {"Name": name}
        self.version = version


def _ep(name, value, group, dist):
    ep = EntryPoint(name=name, value=value, group=group)
    if hasattr(ep, "_for"):
        return ep._for(dist)
    vars(ep).update(dist=dist)
    return ep


def _fake_entry_points(extra):
    from importlib.metadata import entry_points as real

    def fake(group=None, **kw):
        eps = list(real(group=group, **kw))
        return eps + [e for e in extra if e.group == group]
    return fake


def test_duplicate_registration_names_both(monkeypatch, fresh_registry):
    group = registry.GROUPS["shapes"]
    dup = _ep("cube", "evil_shapes.shapes:Cube", group, _FakeDist("evil-shapes", "6.6.6"))
    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([dup]))
    registry.refresh()
    with pytest.raises(registry.RegistryError) as exc:
        registry.available("shapes")
    msg = str(exc.value)
    assert "'cube'" in msg and "twice" in msg
    assert "granular" in msg and "granular.shapes.platonic:Cube" in msg     # the first registration
    assert "evil-shapes" in msg and "evil_shapes.shapes:Cube" in msg        # and the second
    with pytest.raises(registry.RegistryError):
        registry.load("shapes", "sphere")                                   # the whole role is refused
    # other roles are unaffected
    assert "harmonic" in registry.available("potentials")


def test_duplicate_between_two_third_parties(monkeypatch, fresh_registry):
    group = registry.GROUPS["potentials"]
    a = _ep("lennard-jones", "pkg_a:LJ", group, _FakeDist("pkg-a", "1.0"))
    b = _ep("lennard-jones", "pkg_b:LJ", group, _FakeDist("pkg-b", "2.0"))
    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([a, b]))
    registry.refresh()
    with pytest.raises(registry.RegistryError) as exc:
        registry.available("potentials")
    msg = str(exc.value)
    assert "pkg-a" in msg and "pkg-b" in msg and "pkg_a:LJ" in msg and "pkg_b:LJ" in msg


def test_same_entry_point_seen_twice_is_not_a_conflict(monkeypatch, fresh_registry):
    """The same distribution found twice on sys.path (identical value) is one plugin."""
    group = registry.GROUPS["cells"]
    again = _ep("fixed", "granular.cells.metric:FixedCell", group, _FakeDist("granular", "0.1.0"))
    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([again]))
    registry.refresh()
    assert registry.available("cells").count("fixed") == 1


def test_broken_plugin_is_an_error(monkeypatch, fresh_registry):
    group = registry.GROUPS["shapes"]
    bad = _ep("broken-shape", "granular_no_such_module:Shape", group, _FakeDist("broken", "0"))
    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([bad]))
    registry.refresh()
    assert "broken-shape" in registry.available("shapes")       # listing imports nothing
    with pytest.raises(registry.RegistryError, match="failed to import"):
        registry.load("shapes", "broken-shape")


def test_refresh_restores_real_entry_points(fresh_registry):
    assert "cube" in registry.available("shapes")
    assert registry.load("shapes", "cube").kind == "cube"


# --------------------------------------------------------------------------- lazy imports
HEAVY = ("numba", "h5py", "scipy", "trimesh", "fcl")


def _modules_after(code: str) -> dict:
    prog = textwrap.dedent(code) + textwrap.dedent(f"""
        import json, sys
        print(json.dumps({{m: m in sys.modules for m in {HEAVY + ("tqdm",)!r}}}))
    """)
    out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_granular_is_light():
    loaded = _modules_after("import granular")
    assert not any(loaded.values()), loaded


def test_registry_listing_imports_nothing_heavy():
    loaded = _modules_after("""
        import granular
        granular.registry.all_plugins()
    """)
    assert not any(loaded.values()), loaded


SPHERE_SPEC = {"seed": 1, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 8}],
               "stress": {"pressure": 1e-3}}


def test_validating_a_sphere_spec_imports_nothing_heavy():
    loaded = _modules_after(f"""
        import granular
        spec = granular.RunSpec.from_data({SPHERE_SPEC!r})
        assert spec.potential["kind"] == "harmonic"
    """)
    assert not any(loaded[m] for m in ("numba", "h5py", "trimesh", "fcl")), loaded


def test_validating_a_polyhedron_spec_imports_nothing_heavy():
    """Building a polyhedron's geometry (hull, faces, offsets) is NumPy and SciPy only: its
    fixed-order dot products are written out, not numba kernels."""
    loaded = _modules_after("""
        import granular
        spec = granular.RunSpec.from_data({"seed": 1, "grains": [{"shape": {"kind": "cube", "volume": 1.0},
                                           "count": 8}], "potential": {"kind": "overlap-volume"},
                                           "stress": {"pressure": 1e-3}})
        assert spec.shapes[0].volume == 1.0
    """)
    assert not any(loaded[m] for m in ("numba", "h5py", "trimesh", "fcl")), loaded


def test_validating_a_brute_force_sphere_spec_imports_nothing_heavy():
    """Narrows the bug above to the cell-list module: with another broad phase the
    spec validates without numba, h5py, trimesh or fcl."""
    spec = dict(SPHERE_SPEC, broad_phase={"kind": "brute-force"})
    loaded = _modules_after(f"""
        import granular
        granular.RunSpec.from_data({spec!r})
    """)
    assert not any(loaded[m] for m in ("numba", "h5py", "trimesh", "fcl")), loaded


# --------------------------------------------------------------------------- third-party plugin
def test_cli_lists_third_party_plugin():
    proc = run_cli("plugins", check_rc=0, timeout=120)
    lines = [ln for ln in proc.stdout.splitlines() if "truncated-tetrahedron" in ln]
    assert len(lines) == 1, proc.stdout
    assert "granular-extra-shapes" in lines[0]
    # listed under shapes
    text = proc.stdout
    assert text.index("shapes:") < text.index("truncated-tetrahedron") < text.index("potentials:")
    js = json.loads(run_cli("plugins", "--json", check_rc=0, timeout=120).stdout)
    found = [p for p in js["shapes"] if p["name"] == "truncated-tetrahedron"]
    assert found and found[0]["distribution"] == "granular-extra-shapes"
    assert registry.info("shapes", "truncated-tetrahedron").distribution == "granular-extra-shapes"


# --------------------------------------------------------------------------- the role table
def test_roles_are_listed_once():
    """GROUPS, the spec's entry fields and the schema's definitions all come from ROLES."""
    from granular._plugin import plugin_fields
    from granular.spec import GrainSpec, RunSpec, run_spec_schema

    assert [r.name for r in registry.ROLES] == list(registry.GROUPS)
    assert all(registry.GROUPS[r.name] == r.group == f"granular.{r.name}" for r in registry.ROLES)
    spec_fields = plugin_fields(RunSpec)
    for r in registry.ROLES:
        if r.field == "grains[].shape":
            assert plugin_fields(GrainSpec)["shape"] == ("shapes", False)
        else:
            name, many = r.field.removesuffix("[]"), r.field.endswith("[]")
            assert spec_fields.pop(name) == (r.name, many), r
    assert not spec_fields, f"RunSpec plugin fields missing from registry.ROLES: {spec_fields}"
    defs = run_spec_schema()["$defs"]
    for r in registry.ROLES:
        assert len(defs[r.entry_type]["oneOf"]) == len(registry.available(r.name)), r
    assert registry.ROLE["broadphases"].entry_type == "BroadPhaseEntry"
    assert registry.ROLE["analyses"].singular == "analysis"


def test_unknown_analysis_message_is_singular():
    with pytest.raises(registry.RegistryError, match="unknown analysis 'blob'"):
        registry.load("analyses", "blob")


# --------------------------------------------------------------------------- in-process registration
class _Gel(Plugin):
    """An in-process test plugin with one parameter."""

    from granular._plugin import Parameters as _P

    class Params(_P):
        stiffness: float = 1.0


@pytest.fixture
def inprocess():
    """Names registered by the test, unregistered afterwards (even if it fails)."""
    made = []

    def reg(role, name, cls, **kw):
        info = registry.register(role, name, cls, **kw)
        made.append((role, name))
        return info
    yield reg
    for role, name in reversed(made):
        if name in registry._REGISTERED[role]:
            registry.unregister(role, name)


def test_register_is_visible_everywhere(inprocess, capsys):
    from granular import cli

    assert "gel" not in registry.available("analyses")
    info = inprocess("analyses", "gel", _Gel)
    assert "gel" in registry.available("analyses")
    assert registry.load("analyses", "gel") is _Gel and _Gel.kind == "gel"
    obj = registry.create("analyses", {"kind": "gel", "stiffness": 2.0})
    assert isinstance(obj, _Gel) and obj.params.stiffness == 2.0
    assert obj.to_spec() == {"kind": "gel", "stiffness": 2.0}
    # provenance: in-process, the class's module
    assert info == registry.info("analyses", "gel")
    assert info.source == registry.IN_PROCESS and info.version == "in-process"
    assert info.distribution == __name__ and info.value == f"{__name__}:_Gel"
    assert info in registry.all_plugins()["analyses"]
    # spec validation fills its defaults and refuses bad parameters
    from granular.spec import RunSpec, SpecError

    spec = RunSpec.from_data({**SPHERE_SPEC, "analyses": [{"kind": "gel"}]})
    assert spec.analyses == [{"kind": "gel", "stiffness": 1.0}]
    assert ("analyses", {"kind": "gel", "stiffness": 1.0}) in spec.plugin_entries()
    with pytest.raises(SpecError, match="stiffness"):
        RunSpec.from_data({**SPHERE_SPEC, "analyses": [{"kind": "gel", "stiffness": "soft"}]})
    # granular plugins, run in this process
    assert cli.main(["plugins"]) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.split()[:1] == ["gel"]]
    assert len(line) == 1 and f"{__name__}:_Gel" in line[0] and "in-process" in line[0]
    assert cli.main(["plugins", "--json"]) == 0
    listed = [p for p in json.loads(capsys.readouterr().out)["analyses"] if p["name"] == "gel"]
    assert listed and listed[0]["source"] == "in-process"


def test_unregister(inprocess):
    inprocess("analyses", "gel", _Gel)
    registry.unregister("analyses", "gel")
    assert "gel" not in registry.available("analyses")
    with pytest.raises(registry.RegistryError, match="unknown analysis 'gel'"):
        registry.load("analyses", "gel")
    with pytest.raises(registry.RegistryError, match="not registered in-process"):
        registry.unregister("analyses", "gel")
    with pytest.raises(registry.RegistryError, match="not registered in-process"):
        registry.unregister("shapes", "cube")            # entry points cannot be unregistered
    assert "cube" in registry.available("shapes")


def test_register_clash_with_an_entry_point_is_an_error(inprocess):
    from granular.shapes.platonic import Tetrahedron

    class MyCube(Tetrahedron):
        pass

    with pytest.raises(registry.RegistryError) as exc:
        inprocess("shapes", "cube", MyCube)
    msg = str(exc.value)
    assert "'cube'" in msg and "granular.shapes.platonic:Cube" in msg and "replace=True" in msg
    assert registry.load("shapes", "cube").__name__ == "Cube"      # nothing changed
    # replace=True shadows the entry point until unregistered
    inprocess("shapes", "cube", MyCube, replace=True)
    assert registry.load("shapes", "cube") is MyCube
    assert registry.info("shapes", "cube").source == registry.IN_PROCESS
    assert registry.available("shapes").count("cube") == 1
    registry.unregister("shapes", "cube")
    assert registry.load("shapes", "cube").__name__ == "Cube"
    assert registry.info("shapes", "cube").distribution == "granular"


def test_register_clash_with_an_earlier_registration_is_an_error(inprocess):
    class Other(_Gel):
        pass

    inprocess("analyses", "gel", _Gel)
    with pytest.raises(registry.RegistryError, match="already exists.*in-process"):
        inprocess("analyses", "gel", Other)
    assert registry.load("analyses", "gel") is _Gel
    inprocess("analyses", "gel", Other, replace=True)
    assert registry.load("analyses", "gel") is Other
    # refresh() forgets entry points, not registrations
    registry.refresh()
    assert registry.load("analyses", "gel") is Other


def test_register_refuses_bad_input(inprocess):
    with pytest.raises(registry.RegistryError, match="roles are"):
        inprocess("flavours", "gel", _Gel)
    with pytest.raises(registry.RegistryError, match="not a granular plugin class"):
        inprocess("analyses", "gel", object)
    with pytest.raises(registry.RegistryError, match="not a granular plugin class"):
        inprocess("analyses", "gel", _Gel())
    with pytest.raises(registry.RegistryError, match="name"):
        inprocess("analyses", "", _Gel)
    assert "gel" not in registry.available("analyses")


def test_entry_point_installed_after_a_registration_is_a_clash(monkeypatch, fresh_registry, inprocess):
    """A registration does not silently shadow an entry point that appears later (refresh)."""
    inprocess("potentials", "lennard-jones", _Gel)
    group = registry.GROUPS["potentials"]
    ep = _ep("lennard-jones", "pkg_a:LJ", group, _FakeDist("pkg-a", "1.0"))
    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([ep]))
    registry.refresh()
    with pytest.raises(registry.RegistryError) as exc:
        registry.available("potentials")
    assert "pkg-a" in str(exc.value) and f"{__name__}:_Gel" in str(exc.value)


def test_entry_point_like_objects_load(monkeypatch, fresh_registry):
    """Entry points of the importlib_metadata backport (not importlib.metadata.EntryPoint
    instances) load like any other: only classes are taken as in-process registrations."""
    from granular.shapes.platonic import Cube

    class DuckCube(Cube):
        kind = "duck-cube"

    class DuckEntryPoint:
        name, value, group = "duck-cube", "duck:DuckCube", registry.GROUPS["shapes"]
        dist = _FakeDist("duck-shapes", "1.0")

        def load(self):
            return DuckCube

    monkeypatch.setattr(registry, "entry_points", _fake_entry_points([DuckEntryPoint()]))
    registry.refresh()
    assert registry.load("shapes", "duck-cube") is DuckCube
    info = registry.info("shapes", "duck-cube")
    assert (info.distribution, info.source) == ("duck-shapes", registry.ENTRY_POINT)
