"""The shape library of the anisotropic-particle community, `coxeter`_, as grains.

One shape kind, ``coxeter``, offers every convex polyhedron of coxeter's shape families:
the tabulated Platonic, Archimedean, Catalan and Johnson solids by name, and the
parametrized families (uniform prisms, antiprisms, pyramids, dipyramids, canonical
trapezohedra, tetragonal disphenoids, the truncation families 323+, 423, 523 of Chen et
al. and the truncated-tetrahedron family of Damasceno et al.)::

    {"kind": "coxeter", "family": "archimedean", "name": "Truncated Cube"}
    {"kind": "coxeter", "family": "catalan", "name": "Rhombic Dodecahedron"}
    {"kind": "coxeter", "family": "prism", "n": 6}
    {"kind": "coxeter", "family": "family423", "a": 1.5, "c": 2.5}
    {"kind": "coxeter", "family": "truncated-tetrahedron", "truncation": 0.5}

coxeter supplies the vertices only; granular takes their convex hull, merges coplanar
triangles into faces, centres the grain on its centroid and scales it to ``volume``
(default 1), exactly as for every other polyhedron
(:class:`~granular.shapes.polyhedron.ConvexPolyhedron`), so a coxeter shape and a
built-in one of the same geometry are the same grain to every kernel.

coxeter is an optional dependency (``pip install 'granular[coxeter]'``; the ``test``
extra includes it).  Without it the kind is still registered, and a spec that names it is
refused with that instruction.  A run file records coxeter's version in each coxeter
species (``coxeter_version``), since the tabulated vertices come from its data files.

Names are matched without regard to case, spaces, hyphens and underscores
(``"snub-cuboctahedron"`` is ``"Snub Cuboctahedron"``) and stored as coxeter spells
them.  :func:`catalog` lists every family with its names or parameter ranges
(``python -m granular.shapes.coxeter_shapes`` prints it).

.. _coxeter: https://coxeter.readthedocs.io

References
----------
V. Ramasubramani, B. Dice, T. Dwyer, S. C. Glotzer, "coxeter: A Python package for working
with shapes", J. Open Source Softw. 6, 2547 (2021).
E. R. Chen, D. Klotsa, M. Engel, P. F. Damasceno, S. C. Glotzer, "Complexity in surfaces of
densest packings for families of polyhedra", Phys. Rev. X 4, 011024 (2014).
P. F. Damasceno, M. Engel, S. C. Glotzer, "Crystalline assemblies and densest packings of a
family of truncated tetrahedra and the role of directional entropic forces", ACS Nano 6, 609
(2012).
"""
from __future__ import annotations

import math
import re
from typing import Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_serializer, model_validator

from .._plugin import Parameters
from .polyhedron import ConvexPolyhedron

__all__ = ["CoxeterShape", "CoxeterParams", "FAMILIES", "catalog", "coxeter_version"]

INSTALL_HINT = "pip install 'granular[coxeter]' (or pip install coxeter)"

_S = 2.0 / (1.0 + math.sqrt(5.0))        # inverse golden ratio (coxeter's Family523.s)
_BIG_S = 0.5 * (1.0 + math.sqrt(5.0))    # golden ratio (Family523.S)

#: family → (coxeter class name, the parameters it takes).  Bounds: :data:`BOUNDS`.
FAMILIES: dict[str, tuple[str, tuple[str, ...]]] = {
    "platonic": ("PlatonicFamily", ("name",)),
    "archimedean": ("ArchimedeanFamily", ("name",)),
    "catalan": ("CatalanFamily", ("name",)),
    "johnson": ("JohnsonFamily", ("name",)),
    "prism": ("UniformPrismFamily", ("n",)),
    "antiprism": ("UniformAntiprismFamily", ("n",)),
    "pyramid": ("UniformPyramidFamily", ("n",)),
    "dipyramid": ("UniformDipyramidFamily", ("n",)),
    "trapezohedron": ("CanonicalTrapezohedronFamily", ("n",)),
    "disphenoid": ("TetragonalDisphenoidFamily", ("a", "b", "c")),
    "family323plus": ("Family323Plus", ("a", "c")),
    "family423": ("Family423", ("a", "c")),
    "family523": ("Family523", ("a", "c")),
    "truncated-tetrahedron": ("TruncatedTetrahedronFamily", ("truncation",)),
}

#: Tabulated families (a ``name`` picks the solid).
TABULATED = ("platonic", "archimedean", "catalan", "johnson")

#: (family, parameter) → closed interval; the bounds coxeter states (n: 3 … 64 for the
#: infinite families, 3 … 5 where the faces must stay equilateral).
BOUNDS: dict[tuple[str, str], tuple[float, float]] = {
    ("prism", "n"): (3, 64), ("antiprism", "n"): (3, 64), ("trapezohedron", "n"): (3, 64),
    ("pyramid", "n"): (3, 5), ("dipyramid", "n"): (3, 5),
    ("disphenoid", "a"): (1e-3, 1e3), ("disphenoid", "b"): (1e-3, 1e3), ("disphenoid", "c"): (1e-3, 1e3),
    ("family323plus", "a"): (1.0, 3.0), ("family323plus", "c"): (1.0, 3.0),
    ("family423", "a"): (1.0, 2.0), ("family423", "c"): (2.0, 3.0),
    ("family523", "a"): (1.0, _S * math.sqrt(5.0)), ("family523", "c"): (_BIG_S ** 2, 3.0),
    ("truncated-tetrahedron", "truncation"): (0.0, 1.0),
}

_FAMILY_PARAMS = ("name", "n", "a", "b", "c", "truncation")


def _coxeter():
    """coxeter's ``families`` module, or a ValueError saying how to install it."""
    try:
        import coxeter.families as families
    except ImportError:
        raise ValueError(f"the coxeter shapes need the Python package coxeter: {INSTALL_HINT}") from None
    return families


def coxeter_version() -> str:
    """Version of the installed coxeter (a ValueError if it is not installed)."""
    _coxeter()
    import coxeter

    return str(getattr(coxeter, "__version__", "unknown"))


def _key(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", name).lower()


def family_names(family: str) -> list[str]:
    """The solids of a tabulated family, as coxeter spells them (sorted)."""
    if family not in TABULATED:
        raise ValueError(f"family {family!r} is not tabulated (tabulated: {', '.join(TABULATED)})")
    return sorted(getattr(_coxeter(), FAMILIES[family][0]).names)


def catalog() -> dict[str, object]:
    """Every family: its names (tabulated families) or its parameters with their bounds."""
    out: dict[str, object] = {}
    for fam, (_, params) in FAMILIES.items():
        if fam in TABULATED:
            out[fam] = family_names(fam)
        else:
            out[fam] = {p: BOUNDS.get((fam, p)) for p in params}
    return out


class CoxeterParams(Parameters):
    """Parameters of a coxeter shape: a family, then its name or parameters."""

    family: Literal[tuple(FAMILIES)] = Field(  # type: ignore[valid-type]
        ..., description="coxeter shape family: platonic, archimedean, catalan, johnson (give `name`); "
                         "prism, antiprism, trapezohedron (`n` 3 … 64), pyramid, dipyramid (`n` 3 … 5); "
                         "disphenoid (`a`, `b`, `c`: the inscribing cuboid's edges); family323plus "
                         "(`a`, `c` in [1, 3]), family423 (`a` in [1, 2], `c` in [2, 3]), family523 "
                         "(`a` in [1, √5/φ], `c` in [φ², 3]) (Chen et al. 2014); truncated-tetrahedron "
                         "(`truncation` in [0, 1]).")
    name: str | None = Field(None, min_length=1, max_length=200,
                             description="The solid of a tabulated family, as coxeter names it, e.g. "
                                         "'Truncated Cube', 'Snub Cuboctahedron', 'Rhombic "
                                         "Dodecahedron', 'Elongated Square Gyrobicupola' (case, "
                                         "spaces, hyphens and underscores do not matter).")
    n: int | None = Field(None, description="Vertices of the base polygon (prism, antiprism, "
                                            "trapezohedron: 3 … 64; pyramid, dipyramid: 3 … 5).")
    a: float | None = Field(None, description="Truncation-family / disphenoid parameter a.")
    b: float | None = Field(None, description="Disphenoid parameter b (the cuboid's y edge).")
    c: float | None = Field(None, description="Truncation-family / disphenoid parameter c.")
    truncation: float | None = Field(None, description="Truncated-tetrahedron family: 0 tetrahedron, "
                                                       "2/3 the Archimedean truncated tetrahedron, "
                                                       "1 octahedron.")
    volume: float = Field(1.0, ge=1e-30, le=1e30,
                          description="Volume of the grain, in length units cubed (1e-30 … 1e30).")

    @field_validator("name")
    @classmethod
    def _canonical_name(cls, value: str | None, info: ValidationInfo) -> str | None:
        fam = info.data.get("family")
        if value is None or fam not in TABULATED:
            return value                                      # the model check refuses a misplaced name
        names = family_names(fam)
        match = {_key(x): x for x in names}.get(_key(value))
        if match is None:
            raise ValueError(f"no {fam} solid named {value!r}; {fam} solids: {', '.join(names)}")
        return match                                          # stored as coxeter spells it

    @model_validator(mode="after")
    def _check_family(self):
        fam = self.family
        wanted = FAMILIES[fam][1]
        given = [p for p in _FAMILY_PARAMS if getattr(self, p) is not None]
        extra = [p for p in given if p not in wanted]
        missing = [p for p in wanted if getattr(self, p) is None]
        if extra:
            raise ValueError(f"family {fam!r} takes {', '.join(wanted)}, not {', '.join(extra)}")
        if missing:
            raise ValueError(f"family {fam!r} needs {', '.join(missing)}")
        for p in wanted:
            if p == "name":
                continue
            lo, hi = BOUNDS[(fam, p)]
            v = getattr(self, p)
            if not (lo <= v <= hi):
                raise ValueError(f"{p} = {v!r} is outside [{lo:.6g}, {hi:.6g}] for family {fam!r}")
        _coxeter()                                            # refuse early without coxeter
        return self

    @model_serializer(mode="wrap")
    def _drop_unused(self, handler):
        # a spec holds the family's own parameters only, not the other families' nulls
        data = handler(self)
        return {k: v for k, v in data.items() if not (k in _FAMILY_PARAMS and v is None)}


class CoxeterShape(ConvexPolyhedron):
    """A convex polyhedron from coxeter's shape families (Platonic, Archimedean, Catalan,
    Johnson solids by name; prisms, antiprisms, pyramids, dipyramids, trapezohedra,
    disphenoids and the 323+/423/523/truncated-tetrahedron families by parameters),
    unit volume by default; needs ``pip install 'granular[coxeter]'``."""

    Params = CoxeterParams
    kind = "coxeter"

    def _source(self) -> str:
        p = self.params
        what = p.name if p.name is not None else ", ".join(
            f"{k}={getattr(p, k)!r}" for k in FAMILIES[p.family][1])
        return f"coxeter {p.family} ({what})"

    @staticmethod
    def _raw_vertices(params: CoxeterParams) -> np.ndarray:
        families = _coxeter()
        cls = getattr(families, FAMILIES[params.family][0])
        fam = params.family
        if fam in TABULATED:
            shape = cls.get_shape(params.name)
        elif fam == "disphenoid":
            return np.asarray(cls.make_vertices(params.a, params.b, params.c), dtype=np.float64)
        elif fam in ("family323plus", "family423", "family523"):
            shape = cls.get_shape(params.a, params.c)
        elif fam == "truncated-tetrahedron":
            shape = cls.get_shape(params.truncation)
        else:
            return np.asarray(cls.make_vertices(params.n), dtype=np.float64)
        return np.asarray(shape.vertices, dtype=np.float64)

    def species_record(self) -> dict:
        """:meth:`ConvexPolyhedron.species_record` and ``coxeter_version``."""
        return {**super().species_record(), "coxeter_version": coxeter_version()}

    @classmethod
    def example_params(cls) -> dict:
        return {"family": "archimedean", "name": "Truncated Cube"}


def _main() -> None:  # pragma: no cover - a listing for people
    for fam, what in catalog().items():
        if isinstance(what, list):
            print(f"{fam} ({len(what)}): " + "; ".join(what))
        else:
            print(f"{fam}: " + ", ".join(f"{p} in [{lo:.6g}, {hi:.6g}]" for p, (lo, hi) in what.items()))


if __name__ == "__main__":  # pragma: no cover
    _main()
