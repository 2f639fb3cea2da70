"""Headless picture of a packing (matplotlib, Agg backend, mplot3d).

* polyhedra: one :class:`~mpl_toolkits.mplot3d.art3d.Poly3DCollection` of all
  faces, each grain's body-frame vertices rotated by its orientation and put at
  its centroid (faces from ``/species/<k>/face_indices`` + ``face_indptr``);
  faces are shaded by a fixed light;
* spheres: scatter markers, sized from the diameter at the figure's scale
  (approximate: marker sizes are in points, not data units);
* the cell's 12 edges as lines; axes labelled ``x``, ``y``, ``z`` in granular's
  frame (the run file's, not rotated).

Centroids are wrapped into the cell, so grains near a face stick out of it (no
periodic images are drawn).  The painter's algorithm of mplot3d sorts whole
polygons, which is approximate for interpenetrating faces; this is a picture for a
quick look, not a renderer (use OVITO or fresnel on the GSD export for that).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["render_run", "render_state", "grain_values"]


def grain_values(path, color: str, n: int):
    """``(values, categorical, label)`` for ``--color``: ``species`` (None: use species),
    ``cluster`` (``/analysis/face-contacts/cluster_label``) or a per-grain dataset.  An
    analysis the colour needs and the file lacks is computed and stored first
    (:func:`granular.analyze.ensure_analyses`, a note on stderr)."""
    from ..io.hdf5 import open_run

    if color == "species":
        return None, True, "species"
    _compute_missing(path, color)
    with open_run(path) as f:
        if color in ("cluster", "cluster-size"):
            key = "analysis/face-contacts/" + ("cluster_label" if color == "cluster" else "cluster_size")
            if key not in f:
                raise ValueError(f"{path}: no {key}: the face-contacts analysis needs polyhedral grains")
            vals = np.asarray(f[key][()])
            if color == "cluster":
                return vals, True, "face-contact cluster"
            return size_classes(vals), True, "face–face cluster size"
        candidates = [color.lstrip("/"), f"analysis/{color.lstrip('/')}", f"state/{color}"]
        if "analysis" in f:
            candidates += [f"analysis/{g}/{color}" for g in f["analysis"]]
        found = [c for c in candidates if c in f and hasattr(f[c], "shape")]
        good = [c for c in found if f[c].ndim == 1 and f[c].shape[0] == n and f[c].dtype.kind in "biuf"]
        if not good:
            what = f"found {found[0]} with shape {f[found[0]].shape}" if found else "no such dataset"
            raise ValueError(f"{path}: --color {color}: need species, cluster or a numeric per-grain "
                             f"dataset of length {n} (e.g. face-contacts/cluster_size); {what}")
        vals = np.asarray(f[good[0]][()])
        return vals.astype(float), vals.dtype.kind in "biu", good[0]


def _compute_missing(path, color: str) -> None:
    """Compute and store the analysis ``--color`` reads when the run file lacks it (with a
    note on stderr): ``face-contacts`` for ``cluster``/``cluster-size``, ``NAME`` for
    ``NAME/dataset`` when ``NAME`` is a registered analysis."""
    from .. import registry
    from ..analyze import ensure_analyses

    if color in ("cluster", "cluster-size"):
        name = "face-contacts"
    else:
        head = color.lstrip("/").split("/")
        if head[0] == "analysis" and len(head) > 2:
            head = head[1:]
        name = head[0] if len(head) > 1 else None
        if name not in registry.available("analyses"):
            return
    ensure_analyses(path, [name], who="granular render")


#: Classes of face–face cluster size for ``--color cluster-size`` (lower bounds).
SIZE_CLASSES = (1, 2, 3, 6, 11, 51)


def size_classes(sizes) -> np.ndarray:
    """Index into :data:`SIZE_CLASSES` of each grain's cluster size (``render_state`` names
    the classes "1", "2", "3–5", "6–10", "11–50", "≥ 51" in its legend)."""
    return (np.searchsorted(SIZE_CLASSES, np.asarray(sizes), side="right") - 1).astype(float)


def _size_class_names():
    lo = SIZE_CLASSES
    names = []
    for k, a in enumerate(lo):
        b = lo[k + 1] - 1 if k + 1 < len(lo) else None
        names.append(f"{a}" if b == a else (f"{a}–{b}" if b is not None else f"≥ {a}"))
    return names


def _faces_of(path, k, shape):
    rec = None
    if path is not None:
        from ..io.hdf5 import open_run

        with open_run(path) as f:
            g = f.get(f"species/{k}")
            if g is not None and "vertices" in g and "face_indices" in g and "face_indptr" in g:
                rec = {"vertices": g["vertices"][()], "face_indices": g["face_indices"][()],
                       "face_indptr": g["face_indptr"][()]}
    if rec is None:
        rec = shape.species_record()
    if "vertices" not in rec or "face_indices" not in rec:
        return None, None
    idx, ptr = np.asarray(rec["face_indices"]), np.asarray(rec["face_indptr"])
    return np.asarray(rec["vertices"], float), [idx[ptr[i]:ptr[i + 1]] for i in range(len(ptr) - 1)]


def render_state(state, out, *, values=None, categorical: bool = True, label: str = "species",
                 title: str | None = None, size: float = 8.0, dpi: int = 150, path=None,
                 elev: float = 22.0, azim: float = -58.0) -> dict:
    """Draw ``state`` to ``out`` (PNG, or any format matplotlib writes).  ``values``:
    one number per grain (``None``: colour by species)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib import colors as mcolors
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection
    from scipy.spatial.transform import Rotation

    t0 = time.perf_counter()
    w = state.wrapped()
    n = w.n_grains
    pos = w.positions
    h = w.cell
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) @ h.T
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]

    if values is None:
        vals, categorical, label = w.species.astype(float), True, "species"
    else:
        vals = np.asarray(values, dtype=float)
        if vals.shape != (n,):
            raise ValueError(f"colour values must have one entry per grain ({n}), got {vals.shape}")
    if categorical:
        cats, inv = np.unique(vals, return_inverse=True)
        cmap = plt.get_cmap("tab10" if len(cats) <= 10 else "tab20")
        rgba = cmap(inv % cmap.N)
        norm = None
    else:
        finite = vals[np.isfinite(vals)]
        lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
        norm = mcolors.Normalize(lo, hi if hi > lo else lo + 1.0)
        cmap = plt.get_cmap("viridis")
        rgba = cmap(norm(np.nan_to_num(vals, nan=lo)))

    fig = plt.figure(figsize=(size, size))
    ax = fig.add_subplot(projection="3d")
    ax.view_init(elev=elev, azim=azim)
    ax.add_collection3d(Line3DCollection([corners[[a, b]] for a, b in edges], colors="k", linewidths=0.8))

    polys, face_rgba = [], []
    lo_all, hi_all = corners.min(0), corners.max(0)
    sphere_idx = []
    q = w.orientations
    for k, shape in enumerate(w.shapes):
        sel = np.flatnonzero(w.species == k)
        if not len(sel):
            continue
        V, faces = _faces_of(path, k, shape)
        if V is None:
            sphere_idx.append(sel)
            continue
        if q is not None and shape.has_orientation:
            M = Rotation.from_quat(q[sel][:, [1, 2, 3, 0]]).as_matrix()
        else:
            M = np.tile(np.eye(3), (len(sel), 1, 1))
        lab = pos[sel, None, :] + np.einsum("nij,vj->nvi", M, V)      # (n_k, V, 3)
        lo_all, hi_all = np.minimum(lo_all, lab.min((0, 1))), np.maximum(hi_all, lab.max((0, 1)))
        for f in faces:
            p = lab[:, f, :]                                           # (n_k, len f, 3)
            polys.extend(p)
            face_rgba.append(rgba[sel])
    if polys:
        fc = np.concatenate(face_rgba)
        # a fixed light: brightness from the face normal (grain-independent ordering is fine)
        P = np.array([p[:3] for p in polys])
        nrm = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-300
        light = np.array([-0.4, -0.5, 0.77])
        light /= np.linalg.norm(light)
        shade = 0.55 + 0.45 * np.abs(nrm @ light)
        fc = fc.copy()
        fc[:, :3] *= shade[:, None]
        ax.add_collection3d(Poly3DCollection(polys, facecolors=fc, edgecolors=(0, 0, 0, 0.35),
                                             linewidths=0.2))
    span = float(np.max(hi_all - lo_all))
    if sphere_idx:
        sel = np.concatenate(sphere_idx)
        diam = np.array([2.0 * float(sh.circumradius) for sh in w.shapes])[w.species[sel]]
        pts_per_unit = 0.72 * size * 72.0 / span          # rough: the axes fill ~70 % of the figure
        ax.scatter(pos[sel, 0], pos[sel, 1], pos[sel, 2], s=(diam * pts_per_unit) ** 2, c=rgba[sel],
                   edgecolors=(0, 0, 0, 0.3), linewidths=0.2, depthshade=True)
    ax.set_xlim(lo_all[0], hi_all[0])
    ax.set_ylim(lo_all[1], hi_all[1])
    ax.set_zlim(lo_all[2], hi_all[2])
    ax.set_box_aspect(tuple(np.maximum(hi_all - lo_all, 1e-12 * span)))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    if title is None:
        title = f"N = {n}, φ = {w.density:.4f}" if w.shapes else f"N = {n}"
    ax.set_title(title)
    if categorical:
        names = None
        if values is None:
            from .gsd import type_names
            names = type_names(w.shapes)
        elif label == "face–face cluster size":
            names = [f"size {s}" for s in _size_class_names()]
        cats_shown = cats[:12]
        handles = [Patch(color=cmap(i % cmap.N), label=(names[int(c)] if names else f"{label} {c:g}"))
                   for i, c in enumerate(cats_shown)]
        if len(cats) > 12:
            handles.append(Patch(color="w", label=f"… {len(cats)} in all"))
        ax.legend(handles=handles, loc="upper left", fontsize="small")
    else:
        sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(sm, ax=ax, shrink=0.6, label=label)
    out = Path(out)
    from .plot import save_figure

    save_figure(fig, out, dpi=dpi)
    plt.close(fig)
    return {"out": str(out), "n_grains": n, "n_faces": len(polys), "seconds": time.perf_counter() - t0}


def render_run(path, out, *, color: str = "species", size: float = 8.0, dpi: int = 150) -> dict:
    """Render the final state of a run file; ``color``: ``species``, ``cluster`` (one colour
    per face–face cluster), ``cluster-size`` (by the size of the cluster a grain belongs to,
    the paper's Figs. 2b and 8b) or a per-grain dataset (e.g. ``face-contacts/cluster_size``).  Returns ``out``, ``n_grains``,
    ``n_faces``, ``seconds`` (drawing and saving) and ``total_seconds`` (with reading)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ValueError("render needs matplotlib: pip install 'granular[export]'") from None
    from ..io.hdf5 import read_state

    t0 = time.perf_counter()
    out = Path(out)
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise OSError(f"{out}: folder {folder} does not exist")
    state = read_state(path)
    vals, categorical, label = grain_values(path, color, state.n_grains)
    res = render_state(state, out, values=vals, categorical=categorical, label=label, size=size,
                       dpi=dpi, path=path, title=f"{Path(path).name}: N = {state.n_grains}, "
                                                 f"φ = {state.density:.4f}, colour: {label}")
    res["total_seconds"] = time.perf_counter() - t0
    return res
