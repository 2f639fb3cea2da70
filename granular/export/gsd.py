"""GSD export and import (HOOMD-blue's format, read by OVITO, freud, fresnel, ...).

Box convention
--------------
granular's cell ``h`` has the lattice vectors as *columns* and is, in general,
not triangular (the optimizer keeps it symmetric, ``h = g^(1/2)``).  HOOMD, GSD
and freud describe a triclinic box by ``(Lx, Ly, Lz, xy, xz, yz)``, i.e. the
upper-triangular matrix with columns ``a1 = (Lx, 0, 0)``,
``a2 = (xy·Ly, Ly, 0)``, ``a3 = (xz·Lz, yz·Lz, Lz)``.  The two are related by a
proper rotation ``R``::

    h = R · h_tri        (QR decomposition of h, diagonal of h_tri made positive)

so the exported configuration is granular's one seen in a rotated lab frame:
every position is ``Rᵀ r`` and every orientation ``q_{Rᵀ} ⊗ q`` (body frames
are unchanged, so the shapes' body-frame vertices are written as they are).
Positions are put in HOOMD's box centred at the origin: fractional coordinates
wrapped into ``[-1/2, 1/2)``, ``r' = h_tri (s − 1/2)``.

GSD quaternions are ``(w, x, y, z)`` — scalar first, like granular's; no
reordering is needed (scipy, OVITO and others use ``(x, y, z, w)``).

What is written (one frame, ``configuration/step = 0``)
-------------------------------------------------------
``configuration/box``, ``particles/N``, ``position`` and ``orientation``
(float32, as GSD stores them), ``typeid``, ``types`` (shape kinds, made
unique with ``_k``), ``diameter`` (sphere diameter; twice the circumradius of
a polyhedron), ``type_shapes`` (``Sphere`` / ``ConvexPolyhedron`` JSON, which
OVITO renders) and, under ``log/granular/``, the same data in float64
(``box_matrix`` = ``h_tri``, ``rotation`` = ``R``, ``position``,
``orientation``), the species specs (``species``, UTF-8 JSON bytes) and a few
summary figures of the run, so :func:`read_gsd_state` round-trips exactly.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_path

__all__ = ["upper_triangular", "box_from_cell", "cell_from_box", "rotate_quaternions", "type_names",
           "type_shape", "gsd_frame_data", "write_gsd", "export_gsd", "read_gsd_state",
           "shapes_from_type_shapes"]

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_SUMMARY_LOG = ("density", "pressure_ext", "pressure_ratio", "max_shear_ratio", "n_contacts",
                "contact_number", "enthalpy", "energy")


# --------------------------------------------------------------------------- conventions
def upper_triangular(h) -> tuple[np.ndarray, np.ndarray]:
    """``(R, h_tri)`` with ``h = R h_tri``, ``R`` a proper rotation and ``h_tri`` upper
    triangular with a positive diagonal (QR decomposition; unique for ``det h > 0``)."""
    h = np.asarray(h, dtype=float)
    if h.shape != (3, 3):
        raise ValueError(f"a cell matrix is (3, 3), got {h.shape}")
    det = float(np.linalg.det(h)) if np.all(np.isfinite(h)) else float("nan")
    if not (np.isfinite(det) and det > 0):
        raise ValueError(f"cell matrix must be finite and right-handed (det h > 0), got det h = {det}")
    Q, U = np.linalg.qr(h)
    d = np.where(np.diag(U) < 0, -1.0, 1.0)
    Q = Q * d                    # scale columns
    U = d[:, None] * U           # scale rows
    U[np.tril_indices(3, -1)] = 0.0
    return Q, U


def box_from_cell(h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GSD/HOOMD box ``[Lx, Ly, Lz, xy, xz, yz]`` of the cell ``h`` (columns = lattice
    vectors), with the rotation ``R`` and ``h_tri`` of :func:`upper_triangular`."""
    R, t = upper_triangular(h)
    Lx, Ly, Lz = t[0, 0], t[1, 1], t[2, 2]
    box = np.array([Lx, Ly, Lz, t[0, 1] / Ly, t[0, 2] / Lz, t[1, 2] / Lz])
    return box, R, t


def cell_from_box(box) -> np.ndarray:
    """HOOMD's box matrix (upper triangular, columns = lattice vectors) of
    ``[Lx, Ly, Lz, xy, xz, yz]``."""
    Lx, Ly, Lz, xy, xz, yz = (float(v) for v in np.asarray(box, dtype=float).ravel()[:6])
    return np.array([[Lx, xy * Ly, xz * Lz],
                     [0.0, Ly, yz * Lz],
                     [0.0, 0.0, Lz]])


def rotate_quaternions(M, q) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` of ``M ∘ rot(q)`` (``M`` a rotation matrix): the
    orientations seen in a lab frame rotated by ``M``."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float).reshape(-1, 4)
    if len(q) == 0:
        return q.copy()
    rot = Rotation.from_matrix(np.asarray(M, dtype=float)) * Rotation.from_quat(q[:, [1, 2, 3, 0]])
    out = rot.as_quat()[:, [3, 0, 1, 2]]
    out[out[:, 0] < 0] *= -1.0       # same rotation; canonical sign w >= 0
    return out


def type_names(shapes) -> list[str]:
    """Particle type names: the shapes' kinds, with ``_k`` appended where two species
    share a kind."""
    kinds = [str(getattr(s, "kind", None) or type(s).__name__) for s in shapes]
    return [k if kinds.count(k) == 1 else f"{k}_{i}" for i, k in enumerate(kinds)]


def type_shape(shape) -> dict:
    """HOOMD ``type_shapes`` entry of a shape: ``Sphere`` or ``ConvexPolyhedron`` (body frame)."""
    rec = shape.species_record()
    if "vertices" in rec:
        return {"type": "ConvexPolyhedron", "rounding_radius": 0.0,
                "vertices": np.asarray(rec["vertices"], dtype=float).tolist()}
    if "diameter" in rec:
        return {"type": "Sphere", "diameter": float(rec["diameter"])}
    return {"type": "Sphere", "diameter": 2.0 * float(shape.circumradius)}


def _diameter(shape) -> float:
    rec = shape.species_record()
    if "diameter" in rec and "vertices" not in rec:
        return float(rec["diameter"])
    return 2.0 * float(shape.circumradius)


# --------------------------------------------------------------------------- export
def gsd_frame_data(state) -> dict:
    """Everything a GSD frame of ``state`` holds, in float64 (no ``gsd`` needed).

    Returns ``box``, ``box_matrix`` (``h_tri``), ``rotation`` (``R``), ``position``
    (``Rᵀ r`` wrapped into the origin-centred box), ``orientation`` (``q_{Rᵀ} ⊗ q``,
    identity for grains without orientation), ``typeid``, ``types``,
    ``type_shapes``, ``diameter`` and ``species`` (the shapes' spec dicts)."""
    w = state.wrapped()
    box, R, htri = box_from_cell(w.cell)
    s = w.fractional - 0.5                                  # [-1/2, 1/2)
    pos = s @ htri.T
    # float32 storage must not round a coordinate onto the upper face of the box
    s32 = np.linalg.solve(htri, pos.astype(np.float32).astype(float).T).T
    bad = s32 >= 0.5
    if bad.any():
        s[bad] = -0.5
        pos = s @ htri.T
    n = w.n_grains
    q = np.tile(_IDENTITY, (n, 1))
    if w.orientations is not None and n:
        q = rotate_quaternions(R.T, w.orientations)
        q[~w.oriented] = _IDENTITY
    shapes = list(w.shapes)
    return {"box": box, "box_matrix": htri, "rotation": R, "position": pos, "orientation": q,
            "typeid": w.species.astype(np.uint32), "types": type_names(shapes),
            "type_shapes": [type_shape(sh) for sh in shapes],
            "diameter": np.array([_diameter(sh) for sh in shapes])[w.species] if n else np.zeros(0),
            "species": [sh.to_spec() for sh in shapes]}


def write_gsd(state, path, *, summary: dict | None = None) -> dict:
    """Write ``state`` as a one-frame GSD file (atomically).  Returns :func:`gsd_frame_data`."""
    return write_gsd_frames([state], path, summary=summary)


def write_gsd_frames(states, path, *, summary: dict | None = None, steps=None) -> dict:
    """Write ``states`` as consecutive GSD frames (atomically).  Returns the last frame's data."""
    import gsd.hoomd

    frames = []
    for k, state in enumerate(states):
        d, f = _frame(state, summary, step=k if steps is None else int(steps[k]))
        frames.append(f)
    with atomic_path(path) as tmp:
        with gsd.hoomd.open(str(tmp), mode="w") as traj:
            for f in frames:
                traj.append(f)
    return d


def _frame(state, summary, step=0):
    import gsd.hoomd

    d = gsd_frame_data(state)
    f = gsd.hoomd.Frame()
    f.configuration.step = step
    f.configuration.dimensions = 3
    f.configuration.box = d["box"].astype(np.float32)
    p = f.particles
    p.N = int(state.n_grains)
    p.types = d["types"]
    p.typeid = d["typeid"]
    p.position = d["position"].astype(np.float32)
    p.orientation = d["orientation"].astype(np.float32)
    p.diameter = d["diameter"].astype(np.float32)
    p.type_shapes = d["type_shapes"]
    f.log["granular/box_matrix"] = np.ascontiguousarray(d["box_matrix"])
    f.log["granular/rotation"] = np.ascontiguousarray(d["rotation"])
    f.log["granular/position"] = np.ascontiguousarray(d["position"])
    f.log["granular/orientation"] = np.ascontiguousarray(d["orientation"])
    f.log["granular/species"] = np.frombuffer(json.dumps(d["species"]).encode(), dtype=np.uint8).copy()
    for k, v in (summary or {}).items():
        if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
            f.log[f"granular/{k}"] = np.array([float(v)])
    return d, f


def _summary_of(run_path) -> dict:
    from ..io.hdf5 import open_run

    with open_run(run_path) as f:
        return {k: f.attrs[k].item() if hasattr(f.attrs[k], "item") else f.attrs[k]
                for k in _SUMMARY_LOG if k in f.attrs}


def _check_frames(frames: str) -> None:
    if frames not in ("final", "stages"):
        raise ValueError(f"--frames must be 'final' or 'stages', got {frames!r}")


def stage_states(run_path) -> list:
    """The final state of every stage of a run (a protocol path: pressure ladder, shear steps)."""
    from ..io.hdf5 import open_run, read_state

    final = read_state(run_path)
    out = []
    with open_run(run_path) as f:
        sg = f.get("stages")
        keys = sorted(sg, key=int) if sg is not None else []
        for k in keys:
            g = sg[k]
            if "fractional" not in g or "cell_matrix" not in g:
                raise ValueError(f"{run_path}: stage {k} stores no state (a run file written before "
                                 "per-stage states were recorded); export --frames final")
            q = g["orientations"][()] if "orientations" in g else None
            from ..state import State

            out.append(State(g["cell_matrix"][()], g["fractional"][()], q, final.species.copy(),
                             list(final.shapes)))
    if not out:
        raise ValueError(f"{run_path}: no stages recorded")
    return out


def _import_gsd():
    try:
        import gsd.hoomd  # noqa: F401
    except ImportError:
        raise ValueError("GSD export needs the 'gsd' package: pip install 'granular[export]' "
                         "(or pip install gsd)") from None


def export_gsd(run_path, out=None, *, frames: str = "final") -> dict:
    """Export the final state of a run file to GSD.  Returns ``out``, ``n_grains``,
    ``box``, ``rotation``, ``types``."""
    from ..io.atomic import refuse_same
    from ..io.hdf5 import read_state

    _check_frames(frames)
    _import_gsd()
    named = out is not None
    out = Path(out) if named else Path(run_path).with_suffix(".gsd")
    refuse_same(out, ("the run file", run_path), option="--out" if named else "the default output")
    states = stage_states(run_path) if frames == "stages" else [read_state(run_path)]
    d = write_gsd_frames(states, out, summary=_summary_of(run_path))
    return {"out": str(out), "n_grains": states[-1].n_grains, "box": d["box"], "rotation": d["rotation"],
            "types": d["types"], "frames": len(states)}


# --------------------------------------------------------------------------- import
def shapes_from_type_shapes(type_shapes) -> list:
    """granular shapes from HOOMD ``type_shapes``: ``Sphere`` → sphere,
    ``ConvexPolyhedron`` (rounding radius 0) → ``polyhedron`` keeping its size."""
    from .. import registry

    shapes = []
    for k, ts in enumerate(type_shapes):
        if isinstance(ts, str):
            ts = json.loads(ts)
        kind = (ts or {}).get("type")
        if kind == "Sphere":
            shapes.append(registry.create("shapes", {"kind": "sphere", "diameter": float(ts["diameter"])}))
        elif kind == "ConvexPolyhedron":
            if float(ts.get("rounding_radius", 0.0)) != 0.0:
                raise ValueError(f"type {k}: rounded polyhedra (rounding_radius > 0) are not supported")
            shapes.append(registry.create("shapes", {"kind": "polyhedron", "vertices": ts["vertices"],
                                                     "volume": None}))
        else:
            raise ValueError(f"type {k}: type_shapes entry {kind!r} has no granular shape; pass shapes=")
    return shapes


def read_gsd_state(path, frame: int = -1, shapes: list | None = None):
    """A :class:`granular.state.State` from one frame of a GSD file.

    The box becomes ``h_tri`` (float64 ``log/granular/box_matrix`` when present), the
    lattice coordinates ``s = h_tri⁻¹ r + 1/2``, and the state is returned with a
    symmetric cell (``State.symmetrized()``, rotating positions and orientations so
    that the packing is unchanged).  Shapes: ``shapes`` if given, else the granular
    species record (``log/granular/species``), else ``particles/type_shapes``."""
    from .. import registry
    from ..state import State

    _import_gsd()
    import gsd.hoomd

    from ..io.inputs import check_input

    path = Path(path)
    check_input(path, "GSD file")  # a FIFO, device or folder is refused, never waited on
    try:
        traj = gsd.hoomd.open(str(path), mode="r")
    except (RuntimeError, OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable GSD file: {exc}") from None
    with traj:
        if len(traj) == 0:
            raise ValueError(f"{path}: GSD file has no frames")
        try:
            fr = traj[frame]
        except IndexError:
            raise ValueError(f"{path}: no frame {frame} (file has {len(traj)})") from None
    log = fr.log or {}
    n = int(fr.particles.N)
    htri = np.asarray(log["granular/box_matrix"], dtype=float).reshape(3, 3) \
        if "granular/box_matrix" in log else cell_from_box(fr.configuration.box)
    pos = log.get("granular/position")
    pos = np.asarray(pos if pos is not None and len(pos) == n else fr.particles.position, dtype=float)
    q = log.get("granular/orientation")
    q = np.asarray(q if q is not None and len(q) == n else fr.particles.orientation, dtype=float)
    typeid = np.asarray(fr.particles.typeid, dtype=np.int64)
    if shapes is None:
        if "granular/species" in log:
            specs = json.loads(np.asarray(log["granular/species"], dtype=np.uint8).tobytes().decode())
            shapes = [registry.create("shapes", sp) for sp in specs]
        elif fr.particles.type_shapes:
            shapes = shapes_from_type_shapes(fr.particles.type_shapes)
        else:
            raise ValueError(f"{path}: no particles/type_shapes and no granular species record; pass shapes=")
    shapes = list(shapes)
    if n and typeid.max() >= len(shapes):
        raise ValueError(f"{path}: type id {typeid.max()} but only {len(shapes)} shapes")
    s = np.linalg.solve(htri, pos.reshape(-1, 3).T).T + 0.5
    s -= np.floor(s)
    s[s >= 1.0] = 0.0
    oriented = np.array([sh.has_orientation for sh in shapes], dtype=bool)[typeid] if n else np.zeros(0, bool)
    if oriented.any():
        q = q.reshape(-1, 4) / np.linalg.norm(q.reshape(-1, 4), axis=1, keepdims=True)
        q[~oriented] = _IDENTITY
    else:
        q = None
    st = State(htri, s, q, typeid, shapes).symmetrized()
    if st.orientations is not None:
        st.orientations[~st.oriented] = _IDENTITY
    return st
