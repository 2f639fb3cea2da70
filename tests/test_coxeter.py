"""The coxeter shape plugin (``{"kind": "coxeter", ...}``) and the built-in shapes checked
against coxeter's geometry.

* Every shape the plugin offers (all tabulated solids, each parametrized family at its
  ends and inside) passes the shape plugin contract (the checks of
  ``tests/test_contract_shapes.py``, which itself runs only each plugin's example).
* Built-in shapes and their coxeter twins: volume, in- and circumradius about the
  centroid, principal moments of inertia (coxeter computes these with its own code).
* Coxeter shapes jam: two species in one small run (default suite); every family
  together, and every offered shape alone (``-m slow``:
  ``.venv/bin/python -m pytest -m slow tests/test_coxeter.py``).

Needs coxeter (in the ``test`` extra; ``pip install 'granular[coxeter]'``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import require

require("coxeter")

import test_contract_shapes as contract  # noqa: E402  (the shape contract checks)

import granular  # noqa: E402
from granular import registry, shapes  # noqa: E402
from granular.shapes.coxeter_shapes import BOUNDS, FAMILIES, TABULATED, CoxeterShape, catalog  # noqa: E402
from granular.spec import RunSpec, SpecError  # noqa: E402


def _param_points(fam: str) -> list[dict]:
    params = FAMILIES[fam][1]
    if params == ("n",):
        lo, hi = BOUNDS[(fam, "n")]
        return [{"n": n} for n in sorted({int(lo), int(lo) + 1, min(int(hi), 5), min(int(hi), 8), int(hi)})]
    if fam == "disphenoid":
        return [{"a": 1.0, "b": 1.0, "c": 1.0}, {"a": 1.0, "b": 1.0, "c": math.sqrt(2.0)},
                {"a": 0.5, "b": 2.0, "c": 1.0}]
    if fam == "truncated-tetrahedron":
        return [{"truncation": t} for t in (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)]
    (alo, ahi), (clo, chi) = BOUNDS[(fam, "a")], BOUNDS[(fam, "c")]
    pts = [(alo, clo), (alo, chi), (ahi, clo), (ahi, chi), (0.5 * (alo + ahi), 0.5 * (clo + chi)),
           (alo + 0.3 * (ahi - alo), clo + 0.8 * (chi - clo))]
    return [{"a": a, "c": c} for a, c in pts]


def offered() -> list[dict]:
    """Every shape the plugin offers: each tabulated solid, sample points of the others."""
    out = []
    for fam, what in catalog().items():
        if fam in TABULATED:
            out += [{"family": fam, "name": n} for n in what]
        else:
            out += [{"family": fam, **p} for p in _param_points(fam)]
    return out


OFFERED = offered()
OFFERED_IDS = ["-".join(str(v) for v in p.values()).replace(" ", "_") for p in OFFERED]
CHECKS = [getattr(contract, n) for n in dir(contract) if n.startswith("test_")]


def test_registered_through_the_entry_point():
    assert "coxeter" in registry.available("shapes")
    info = registry.info("shapes", "coxeter")
    assert info.source == registry.ENTRY_POINT and info.value == "granular.shapes.coxeter_shapes:CoxeterShape"
    assert info.distribution == "granular"


def test_catalog_covers_every_family():
    import coxeter.families as cf

    cat = catalog()
    assert set(cat) == set(FAMILIES)
    assert len(cat["platonic"]) == 5 and len(cat["archimedean"]) == 13
    assert len(cat["catalan"]) == 13 and len(cat["johnson"]) == 92
    for fam in TABULATED:
        assert cat[fam] == sorted(getattr(cf, FAMILIES[fam][0]).names)
    assert len(OFFERED) > 150


@pytest.mark.parametrize("params", OFFERED, ids=OFFERED_IDS)
def test_every_offered_shape_passes_the_contract(params):
    shape = shapes.create("coxeter", **params)
    built = ("coxeter", CoxeterShape, shape)
    for check in CHECKS:
        if check.__name__ == "test_unknown_parameter_refused":
            with pytest.raises(ValueError):
                CoxeterShape(**params, no_such_parameter=1)
            continue
        check(built)
    assert shape.volume == pytest.approx(1.0, rel=1e-12)
    assert shape.species_record()["coxeter_version"]


def test_spec_form_and_normalized_names():
    s = shapes.create("coxeter", family="archimedean", name="truncated-cube")
    assert s.to_spec() == {"kind": "coxeter", "family": "archimedean", "name": "Truncated Cube", "volume": 1.0}
    assert shapes.create("coxeter", family="prism", n=6).to_spec() == {"kind": "coxeter", "family": "prism",
                                                                        "n": 6, "volume": 1.0}
    big = shapes.create("coxeter", family="catalan", name="Rhombic Dodecahedron", volume=8.0)
    assert big.volume == pytest.approx(8.0, rel=1e-12)
    unit = shapes.create("coxeter", family="catalan", name="Rhombic Dodecahedron")
    assert big.circumradius == pytest.approx(2.0 * unit.circumradius, rel=1e-12)
    # geometry counts (independent of coxeter's tables: Euler and the known solids)
    snub = shapes.create("coxeter", family="archimedean", name="Snub Cuboctahedron")
    assert (len(snub.vertices), len(snub.faces)) == (24, 38)
    assert (len(unit.vertices), len(unit.faces)) == (14, 12)


@pytest.mark.parametrize("params,match", [
    ({"family": "archimedean"}, "needs name"),
    ({"family": "archimedean", "name": "Snub Cube"}, "no archimedean solid named 'Snub Cube'.*Snub Cuboctahedron"),
    ({"family": "prism", "n": 2}, r"n = 2 is outside \[3, 64\]"),
    ({"family": "pyramid", "n": 6}, r"outside \[3, 5\]"),
    ({"family": "prism", "n": 4, "name": "Cube"}, "takes n, not name"),
    ({"family": "family423", "a": 2.5, "c": 2.5}, "a = 2.5 is outside"),
    ({"family": "hexagonal"}, "family"),
])
def test_bad_parameters_refused(params, match):
    with pytest.raises(ValueError, match=match):
        shapes.create("coxeter", **params)


def test_spec_error_names_the_field():
    data = {"grains": [{"shape": {"kind": "coxeter", "family": "catalan", "name": "Rhombic Dodecahedra"},
                        "count": 4}], "stress": {"pressure": 1e-3}}
    with pytest.raises(SpecError, match=r"grains.*0.*shape.*Rhombic Dodecahedron"):
        RunSpec.from_data(data)


# --------------------------------------------------------------------------- built-ins vs coxeter
def _coxeter_reference(vertices):
    """Volume, in-/circumradius about the centroid and principal moments of the hull of
    ``vertices`` scaled to unit volume, all computed by coxeter."""
    import coxeter

    c = coxeter.shapes.ConvexPolyhedron(np.asarray(vertices, dtype=np.float64))
    c.volume = 1.0
    c.center = np.zeros(3)                 # coxeter's center is the centroid
    rin = float(c.maximal_centered_bounded_sphere.radius)
    rout = float(c.minimal_centered_bounding_sphere.radius)
    return float(c.volume), rin, rout, np.linalg.eigvalsh(np.asarray(c.inertia_tensor))


def _coxeter_solid(family, name):
    import coxeter.families as cf

    return getattr(cf, FAMILIES[family][0]).get_shape(name)


TWINS = [({"kind": "tetrahedron"}, ("platonic", "Tetrahedron")),
         ({"kind": "cube"}, ("platonic", "Cube")),
         ({"kind": "octahedron"}, ("platonic", "Octahedron")),
         ({"kind": "dodecahedron"}, ("platonic", "Dodecahedron")),
         ({"kind": "icosahedron"}, ("platonic", "Icosahedron")),
         ({"kind": "octahedral", "s": 0.0}, ("platonic", "Octahedron")),
         ({"kind": "octahedral", "s": 0.25}, ("archimedean", "Truncated Octahedron")),
         ({"kind": "octahedral", "s": 0.5}, ("archimedean", "Cuboctahedron")),
         ({"kind": "octahedral", "s": 1 / math.sqrt(2.0)}, ("archimedean", "Truncated Cube")),
         ({"kind": "octahedral", "s": 1.0}, ("platonic", "Cube")),
         ({"kind": "truncated-tetrahedron"}, ("archimedean", "Truncated Tetrahedron")),
         ({"kind": "rhombic-dodecahedron"}, ("catalan", "Rhombic Dodecahedron"))]


@pytest.mark.parametrize("spec,twin", TWINS, ids=[f"{s['kind']}{s.get('s', '')}" for s, _ in TWINS])
def test_builtin_shapes_against_coxeter(spec, twin):
    if spec["kind"] not in registry.available("shapes"):
        pytest.skip(f"{spec['kind']} is not installed (pip install -e plugins/granular-extra-shapes)")
    ours = registry.create("shapes", spec)
    # coxeter's own solid, scaled to unit volume and measured by coxeter
    vol, rin, rout, moments = _coxeter_reference(_coxeter_solid(*twin).vertices)
    assert ours.volume == pytest.approx(vol, rel=1e-12) == pytest.approx(1.0, rel=1e-12)
    assert ours.inradius == pytest.approx(rin, rel=1e-9)
    assert ours.circumradius == pytest.approx(rout, rel=1e-9)
    assert np.linalg.eigvalsh(ours.inertia) == pytest.approx(moments, rel=1e-9)
    # and the same grain through the plugin
    theirs = shapes.create("coxeter", family=twin[0], name=twin[1])
    assert theirs.inradius == pytest.approx(ours.inradius, rel=1e-9)
    assert np.linalg.eigvalsh(theirs.inertia) == pytest.approx(np.linalg.eigvalsh(ours.inertia), rel=1e-9)
    assert (len(theirs.vertices), len(theirs.faces)) == (len(ours.vertices), len(ours.faces))


@pytest.mark.parametrize("params", [p for p in OFFERED if p["family"] in ("archimedean", "catalan")][::3],
                         ids=lambda p: p["name"].replace(" ", "_"))
def test_plugin_geometry_against_coxeter(params):
    ours = shapes.create("coxeter", **params)
    vol, rin, rout, moments = _coxeter_reference(_coxeter_solid(params["family"], params["name"]).vertices)
    assert ours.volume == pytest.approx(vol, rel=1e-10)
    assert ours.inradius == pytest.approx(rin, rel=1e-9)
    assert ours.circumradius == pytest.approx(rout, rel=1e-9)
    assert np.linalg.eigvalsh(ours.inertia) == pytest.approx(moments, rel=1e-9)


# --------------------------------------------------------------------------- jams
def _jam(species, count, seed=1):
    spec = {"seed": seed, "grains": [{"shape": {"kind": "coxeter", **p}, "count": count} for p in species],
            "stress": {"pressure": 1e-2}, "convergence": {"force": 1e-5, "stress": 1e-5}}
    return granular.run(spec).summary


def _jammed(s, n):
    assert s.n_grains == n
    assert s.converged and abs(s.pressure_ratio - 1.0) < 1e-4
    assert 0.3 < s.density < 1.3 and s.n_contacts >= n // 2


def test_coxeter_grains_jam():
    """Two coxeter species (a tabulated solid and a parametrized one) in one run."""
    _jammed(_jam([{"family": "archimedean", "name": "Truncated Cube"}, {"family": "prism", "n": 6}], 4), 8)


@pytest.mark.slow
def test_every_family_jams_together():
    """Two grains of every family (its first sample point) in one run."""
    one = {}
    for p in OFFERED:
        one.setdefault(p["family"], p)
    _jammed(_jam(list(one.values()), 2), 2 * len(FAMILIES))


@pytest.mark.slow
@pytest.mark.parametrize("params", OFFERED, ids=OFFERED_IDS)
def test_every_offered_shape_jams(params):
    """Converged at p_int = p with contacts.  No upper bound on φ here: the flattest grains
    (the 64-gonal prism and antiprism, thin discs) overlap deeply at p = 1e-2 Y (φ ≈ 1.6–1.7)."""
    s = _jam([params], 4)
    assert s.n_grains == 4 and s.converged and abs(s.pressure_ratio - 1.0) < 1e-4
    assert s.density > 0.3 and s.n_contacts >= 2
