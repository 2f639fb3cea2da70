"""Extended XYZ export and import (ASE, OVITO, QUIP, and anything reading extxyz).

Extended XYZ takes a general (not triangular) cell, so nothing is rotated: the
positions are granular's Cartesian centroids ``h s`` (``s`` wrapped into
[0, 1)) and the orientations granular's own.  The comment line holds::

    Lattice="a1x a1y a1z a2x a2y a2z a3x a3y a3z"      lattice vectors as ROWS (h's columns)
    Properties=species:S:1:pos:R:3:Z:I:1[:orientation:R:4]:radius:R:1
    pbc="T T T"
    orientation_order=xyzw                              the orientation columns' order
    granular_types=tetrahedron,sphere                   type names, species index order
    granular_species=<base64 of JSON>                   the shapes' granular specs

* ``species`` — the type name (shape kind, ``_k`` added where two species share
  one); OVITO makes it the particle type.  ASE needs chemical symbols there, so
  ``Z`` (species index + 1) is written as well: ASE takes the atomic numbers
  from ``Z`` and ignores ``species`` (every grain reads as H, He, ... by species).
* ``orientation`` — the body → lab quaternion in OVITO's order ``(x, y, z, w)``
  (granular and GSD use ``(w, x, y, z)``); with the standard column name OVITO
  maps it onto its ``Orientation`` property.  Written only when grains have
  orientations (identity for spheres in a mixture).
* ``radius`` — the sphere radius, and for a polyhedron the radius of the sphere
  of equal volume (what OVITO draws when it has no shape for the type).

Numbers are written with 17 significant digits, so a round trip is exact to
rounding.
"""
from __future__ import annotations

import base64
import json
import math
import shlex
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from .gsd import _check_frames, type_names

__all__ = ["write_xyz", "export_xyz", "read_xyz_state", "parse_comment"]

_F = "{:.17g}"


def _radius(shape) -> float:
    rec = shape.species_record()
    if "diameter" in rec and "vertices" not in rec:
        return 0.5 * float(rec["diameter"])
    return (3.0 * float(shape.volume) / (4.0 * math.pi)) ** (1.0 / 3.0)


def write_xyz(state, path) -> dict:
    """Write ``state`` as one extended-XYZ frame (atomically).  Returns ``out``, ``types``."""
    return write_xyz_frames([state], path)


def write_xyz_frames(states, path) -> dict:
    """Write ``states`` as consecutive extended-XYZ frames (atomically)."""
    text = []
    for st in states:
        lines, names = _xyz_lines(st)
        text.append("\n".join(lines) + "\n")
    atomic_write_text(path, "".join(text))
    return {"out": str(path), "types": names, "frames": len(states)}


def _xyz_lines(state):
    w = state.wrapped()
    shapes = list(w.shapes)
    names = type_names(shapes)
    h = w.cell
    pos = w.positions
    n = w.n_grains
    has_q = w.orientations is not None
    props = "species:S:1:pos:R:3:Z:I:1" + (":orientation:R:4" if has_q else "") + ":radius:R:1"
    meta = base64.b64encode(json.dumps([sh.to_spec() for sh in shapes]).encode()).decode()
    lattice = " ".join(_F.format(x) for x in h.T.ravel())        # rows = lattice vectors
    comment = (f'Lattice="{lattice}" Properties={props} pbc="T T T" orientation_order=xyzw '
               f'granular_types={",".join(names)} granular_species={meta}')
    radius = np.array([_radius(sh) for sh in shapes])
    lines = [str(n), comment]
    q = None
    if has_q:
        q = w.orientations.copy()
        q[~w.oriented] = (1.0, 0.0, 0.0, 0.0)
        q = q[:, [1, 2, 3, 0]]                                    # (w,x,y,z) -> OVITO's (x,y,z,w)
    for i in range(n):
        k = int(w.species[i])
        cols = [names[k], *(_F.format(x) for x in pos[i]), str(k + 1)]
        if has_q:
            cols += [_F.format(x) for x in q[i]]
        cols.append(_F.format(radius[k]))
        lines.append(" ".join(cols))
    return lines, names


def export_xyz(run_path, out=None, *, frames: str = "final") -> dict:
    """Export the final state of a run file to extended XYZ."""
    from ..io.hdf5 import read_state

    from .gsd import stage_states

    from ..io.atomic import refuse_same

    _check_frames(frames)
    named = out is not None
    out = Path(out) if named else Path(run_path).with_suffix(".xyz")
    refuse_same(out, ("the run file", run_path), option="--out" if named else "the default output")
    states = stage_states(run_path) if frames == "stages" else [read_state(run_path)]
    res = write_xyz_frames(states, out)
    return {**res, "n_grains": states[-1].n_grains}


def parse_comment(line: str) -> dict:
    """``key=value`` pairs of an extended-XYZ comment line (quotes removed, keys as written)."""
    out = {}
    try:
        tokens = shlex.split(line, posix=True)
    except ValueError as exc:
        raise ValueError(f"unreadable extended-XYZ comment line: {exc}") from None
    for tok in tokens:
        key, sep, val = tok.partition("=")
        out[key] = val if sep else "T"
    return out


def _properties(spec: str) -> list[tuple[str, str, int]]:
    parts = spec.split(":")
    if len(parts) % 3:
        raise ValueError(f"Properties={spec!r} is not name:type:count triples")
    return [(parts[i], parts[i + 1].upper(), int(parts[i + 2])) for i in range(0, len(parts), 3)]


def read_xyz_state(path, shapes=None):
    """A :class:`granular.state.State` from the first frame of an extended-XYZ file.

    ``shapes``: a list (species index order, i.e. the file's ``granular_types`` order,
    or the type names' order of first appearance), a dict ``{type name: shape}``, or
    ``None`` to rebuild them from the file's ``granular_species`` record.  The cell
    must be given (``Lattice=``); the state comes back with a symmetric cell
    (``State.symmetrized()``)."""
    from .. import registry
    from ..state import State

    import io

    from ..io.inputs import read_input_text

    path = Path(path)
    # a regular file of bounded size, read once (a FIFO or device is refused, never waited on)
    with io.StringIO(read_input_text(path, "XYZ file")) as fh:
        head = fh.readline()
        try:
            n = int(head.split()[0])
        except (ValueError, IndexError):
            # the file's own text is not echoed: it may be any file the path pointed at
            raise ValueError(f"{path}: not an extended-XYZ file (its first line is not a particle "
                             "count)") from None
        if n < 1:
            raise ValueError(f"{path}: not an extended-XYZ file (particle count {n})")
        info = parse_comment(fh.readline())
        rows = [fh.readline().split() for _ in range(n)]
    keys = {k.lower(): k for k in info}
    if "lattice" not in keys:
        raise ValueError(f"{path}: no Lattice= on the comment line (a periodic cell is needed)")
    lat = np.array([float(x) for x in info[keys["lattice"]].split()])
    if lat.size != 9:
        raise ValueError(f"{path}: Lattice= needs 9 numbers, got {lat.size}")
    h = lat.reshape(3, 3).T                                   # rows -> columns
    if not np.linalg.det(h) > 0:
        raise ValueError(f"{path}: Lattice= must be a right-handed cell (det > 0)")
    props = _properties(info[keys["properties"]]) if "properties" in keys else \
        [("species", "S", 1), ("pos", "R", 3)]
    if any(len(r) < sum(c for _, _, c in props) for r in rows):
        raise ValueError(f"{path}: fewer than {n} complete particle lines")
    col, where = 0, {}
    for name, _typ, cnt in props:
        where[name.lower()] = (col, cnt)
        col += cnt
    if "species" not in where or "pos" not in where:
        raise ValueError(f"{path}: Properties must include species and pos")
    c0, _ = where["species"]
    species_names = [r[c0] for r in rows]
    p0, _ = where["pos"]
    pos = np.array([[float(x) for x in r[p0:p0 + 3]] for r in rows], dtype=float).reshape(-1, 3)

    types = info.get("granular_types")
    types = types.split(",") if types else list(dict.fromkeys(species_names))
    if isinstance(shapes, dict):
        types = list(shapes)
        shapes = list(shapes.values())
    elif shapes is None:
        if "granular_species" not in info:
            raise ValueError(f"{path}: no granular_species record on the comment line; pass shapes=")
        specs = json.loads(base64.b64decode(info["granular_species"]).decode())
        shapes = [registry.create("shapes", sp) for sp in specs]
    shapes = list(shapes)
    index = {t: k for k, t in enumerate(types)}
    try:
        species = np.array([index[s] for s in species_names], dtype=np.int64)
    except KeyError as exc:
        raise ValueError(f"{path}: particle type {exc.args[0]!r} is not among {types}") from None
    if n and species.max() >= len(shapes):
        raise ValueError(f"{path}: {len(types)} types but {len(shapes)} shapes")

    oriented = np.array([sh.has_orientation for sh in shapes], dtype=bool)[species] if n else np.zeros(0, bool)
    q = None
    if oriented.any():
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        if "orientation" in where:
            o0, cnt = where["orientation"]
            if cnt != 4:
                raise ValueError(f"{path}: orientation has {cnt} columns, expected 4")
            raw = np.array([[float(x) for x in r[o0:o0 + 4]] for r in rows])
            order = info.get("orientation_order", "xyzw").lower()
            if sorted(order) != sorted("wxyz"):
                raise ValueError(f"{path}: orientation_order={order!r} is not a permutation of wxyz")
            q = raw[:, [order.index(c) for c in "wxyz"]]
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            q[~oriented] = (1.0, 0.0, 0.0, 0.0)
    s = np.linalg.solve(h, pos.T).T
    st = State(h, s, q, species, shapes).symmetrized()
    if st.orientations is not None:
        st.orientations[~st.oriented] = (1.0, 0.0, 0.0, 0.0)
    return st
