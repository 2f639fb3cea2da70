"""``granular plot``: figures of a run file that look like figures in a paper.

* ``history``: the convergence of a run — residuals (force, torque, stress,
  |p_int/p - 1|, τ_max/p) against wall time on log–log axes, and, like paper
  Fig. 1(c), the packing fraction, p_int/p_ext and the enthalpy against the
  iteration on a log iteration axis (iterations counted across stages).
* ``rdf``: g(r) from ``/analysis/rdf`` (computed and stored first when the file lacks it).
* ``shear``: a shear protocol's path — Δτ/p against shear strain (the Lissajous
  curve) and the volumetric strain against pseudo-time, and (like paper Fig. 6) ⟨Z_ff⟩
  and S2 per step where the protocol stored the analyses at every stage.
* ``ladder``: a pressure ladder — density against mean contact depth with the
  extrapolation to zero depth.
* ``angles``: the face–face alignment-angle distribution of ``/analysis/face-contacts``
  (the KDE ``kde_theta_deg``/``kde_density`` over a histogram of the per-contact
  ``theta_deg``), with the face–face threshold ``angle_deg`` (1°) marked (paper Fig. 3);
  computed and stored first when the file lacks it.

A figure's analysis missing from the run file is computed and stored in it (atomically,
through ``granular analyze``'s own path), with a note on stderr.

:func:`plot_sweep` draws sweep-level figures from a sweep folder's ``summary.csv``
(e.g. ⟨Z_ff⟩ and φ against the octahedral-family parameter ``s``, mean ± standard
deviation over the seeds).

matplotlib (Agg backend) is imported only when a figure is drawn.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from .figures import FIGURES as KINDS  # noqa: E402  (one list for the CLI and the plotter)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.labelsize": 11, "legend.fontsize": 9,
                         "axes.grid": True, "grid.alpha": 0.3, "figure.dpi": 150})
    return plt


def _title(data, path):
    s = data.get("spec")
    s = json.loads(s) if isinstance(s, str) else (s or {})
    kinds = ", ".join(sorted({g["shape"]["kind"] for g in s.get("grains", [])}))
    n = data.get("n_grains", "?")
    return f"{Path(path).name}: {n} grains ({kinds}), p = {data.get('pressure_ext', float('nan')):.3g}"


def plot_file(path: str | Path, out: str | Path, kind: str = "history") -> dict:
    """Draw the figure ``kind`` of the run file ``path`` into ``out`` (PNG, PDF or SVG)."""
    from ..io.hdf5 import read_run

    if kind not in KINDS or kind == "all":
        raise ValueError(f"plot: unknown figure {kind!r}; choose from {', '.join(KINDS)}")
    _compute_missing(path, [kind])
    return _draw(read_run(path), path, out, kind)


#: The analysis each figure draws; computed and stored when the run file lacks it.
NEEDS = {"rdf": "rdf", "angles": "face-contacts"}


def _compute_missing(path, kinds) -> list[str]:
    """Compute and store the analyses the figures ``kinds`` draw and the run file lacks
    (only those that apply to its grains; a note on stderr).  The g(r) a stored
    translational-order analysis holds serves the ``rdf`` figure."""
    from ..analyze import ensure_analyses
    from ..io.hdf5 import open_run

    names = []
    with open_run(path) as f:
        for k in kinds:
            name = NEEDS.get(k)
            if name is None or name in names:
                continue
            if k == "rdf" and "analysis/translational-order/g" in f:
                continue
            names.append(name)
    return ensure_analyses(path, names, who="granular plot") if names else []


def _draw(data, path, out, kind) -> dict:
    """Draw the figure ``kind`` of the run data ``data`` (read from ``path``) into ``out``."""
    plt = _pyplot()
    before = set(plt.get_fignums())
    try:
        fig = {"history": _history, "rdf": _rdf, "shear": _shear, "ladder": _ladder,
               "angles": _angles}[kind](plt, data, path)
        fig.suptitle(_title(data, path), fontsize=10)
        fig.tight_layout()
        out = save_figure(fig, out)
    finally:  # a figure function that raised may have left its figure open
        for num in set(plt.get_fignums()) - before:
            plt.close(num)
    return {"out": str(out), "kind": kind}


def save_figure(fig, out: str | Path, **kwargs) -> Path:
    """``fig.savefig`` written atomically (:func:`granular.io.atomic.atomic_path`); the format follows
    the suffix of ``out`` (PNG, PDF, SVG, …; none: ``.png`` is added).  Returns the path."""
    from ..io.atomic import atomic_path

    out = Path(out)
    if not out.suffix:
        out = out.with_suffix(".png")  # what savefig itself does with a bare name
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format=out.suffix.lstrip(".").lower(), **kwargs)
    return out


def plot_all(path: str | Path, out_dir: str | Path | None = None) -> list[dict]:
    """Every figure that applies to the run file ``path``, as ``out_dir/<stem>-<kind>.png``
    (default: beside the run file).  Figures the run has no data for (a ladder figure of a
    hydrostatic run, g(r) without an RDF analysis) are skipped, and listed with the reason."""
    from ..io.hdf5 import read_run

    path = Path(path)
    out_dir = path.parent if out_dir is None else Path(out_dir)
    if out_dir.suffix.lower() in (".png", ".pdf", ".svg") and not out_dir.is_dir():
        raise ValueError(f"plot all: --out {out_dir} names a file; give a folder for the figures")
    out_dir.mkdir(parents=True, exist_ok=True)
    _compute_missing(path, [k for k in KINDS if k != "all"])
    data = read_run(path)  # once for all the figures
    done = []
    for kind in KINDS:
        if kind == "all":
            continue
        target = out_dir / f"{path.stem}-{kind}.png"
        try:
            done.append(_draw(data, path, target, kind))
        except (ValueError, KeyError) as exc:  # no data for this figure in the run
            done.append({"out": None, "kind": kind, "skipped": str(exc)})
    return done


def _iteration_axis(h):
    """Iterations counted across stages (each stage's optimizer restarts at 0)."""
    it = np.asarray(h["iteration"], dtype=float)
    if it.size < 2 or np.all(np.diff(it) > 0):
        return it
    out, offset = it.copy(), 0.0
    for k in range(1, it.size):
        if it[k] < it[k - 1]:
            offset += it[k - 1]
        out[k] = it[k] + offset
    return out


def _history(plt, data, path):
    h = data.get("history", {})
    if not len(np.atleast_1d(h.get("iteration", []))):
        raise ValueError(f"{path}: no history recorded")
    t = np.asarray(h["wall_time_s"], dtype=float)
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.4))
    a, b, c, d = axes.ravel()
    curves = {"force": "max |F_i| / ⟨|F_c|⟩", "torque": "max |τ_i| / (⟨|F_c|⟩ R)",
              "stress": "cell residual", "pressure": "|p_int/p − 1|", "shear": "τ_max / p"}
    series = {"force": h["force"], "torque": h.get("torque"), "stress": h["stress"],
              "pressure": np.abs(np.asarray(h["pressure_ratio"]) - 1.0), "shear": h["max_shear_ratio"]}
    for key, label in curves.items():
        y = series.get(key)
        if y is None:
            continue
        y = np.asarray(y, dtype=float)
        ok = np.isfinite(y) & (y > 0) & (t > 0)
        if ok.any():
            a.loglog(t[ok], y[ok], label=label, lw=1.2)
    a.set_xlabel("wall time (s)")
    a.set_ylabel("residual (dimensionless)")
    a.legend(loc="lower left", fontsize=7)
    it = _iteration_axis(h)
    pos = it > 0
    panels = [(b, "density", "packing fraction φ", "k"),
              (c, "pressure_ratio", "p_int / p_ext", "tab:blue"),
              (d, "enthalpy", "enthalpy H (Y · length³)", "tab:red")]
    for ax, key, label, color in panels:
        y = np.asarray(h[key], dtype=float)
        ok = pos & np.isfinite(y)
        ax.plot(it[ok], y[ok], lw=1.2, color=color)
        ax.set_xscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
    c.axhline(1.0, color="0.5", lw=0.8, ls="--")
    yh = np.asarray(h["enthalpy"], dtype=float)[pos]
    if yh.size and np.all(yh[np.isfinite(yh)] > 0):
        d.set_yscale("log")
    return fig


def _angles(plt, data, path):
    a = data.get("analysis", {}).get("face-contacts")
    if a is None or not a.get("applicable", True) or "kde_density" not in a:
        raise ValueError(f"{path}: no /analysis/face-contacts angle distribution — run "
                         f"`granular analyze {path} face-contacts` first (polyhedra only)")
    grid = np.asarray(a["kde_theta_deg"], dtype=float)
    dens = np.asarray(a["kde_density"], dtype=float)
    theta = np.asarray(a.get("theta_deg", []), dtype=float)
    theta = theta[np.isfinite(theta)]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    if theta.size:
        ax.hist(theta, bins=np.linspace(0, grid.max(), 46), density=True, color="0.8",
                label=f"{theta.size} contacts")
    ax.plot(grid, dens, color="k", lw=1.3,
            label=f"KDE (bandwidth {float(a.get('kde_bandwidth_deg', float('nan'))):.2g}°)")
    thr = float(a.get("angle_deg", 1.0))
    ax.axvline(thr, color="tab:red", ls="--", lw=1.0,
               label=f"face–face: θ < {thr:g}° (⟨Z_ff⟩ = {float(a.get('Z_ff', float('nan'))):.2f})")
    ax.set_xlim(0, grid.max())
    ax.set_xlabel("face alignment angle θ (degrees)")
    ax.set_ylabel("probability density (1/degree)")
    ax.legend(fontsize=8)
    return fig


def plot_sweep(folder: str | Path, x: str = "grains.0.shape.s",
               ys: tuple[str, ...] = ("face-contacts.Z_ff", "density"),
               out: str | Path | None = None, labels: dict | None = None,
               keep: Callable[[dict], bool] | None = None) -> dict:
    """A sweep-level figure from ``folder/summary.csv``: each column of ``ys`` against ``x``.

    Points sharing an ``x`` (the seeds) are averaged; error bars are the sample
    standard deviation over them.  Failed points (empty cells) are left out, and so
    are the rows (dicts of the CSV's strings) for which ``keep`` returns False.
    Writes ``out`` (default ``folder/sweep.png``) and returns ``{"out", "x",
    "series": {y: [(x, mean, std, n), ...]}}``.
    """
    import csv

    folder = Path(folder)
    with open(folder / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{folder}: empty summary.csv")
    if keep is not None:
        rows = [r for r in rows if keep(r)]
        if not rows:
            raise ValueError(f"{folder}: keep() left no rows")
    for key in (x, *ys):
        if key not in rows[0]:
            raise ValueError(f"{folder}/summary.csv: no column {key!r}")

    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return float("nan")

    labels = {"grains.0.shape.s": "shape parameter s", "face-contacts.Z_ff": "⟨Z_ff⟩",
              "density": "packing fraction φ", "nematic.S2": "S2", "jamming_density": "φ_J (ladder)",
              **(labels or {})}
    series = {}
    for y in ys:
        groups: dict[float, list[float]] = {}
        for r in rows:
            xv, yv = num(r[x]), num(r[y])
            if np.isfinite(xv) and np.isfinite(yv):
                groups.setdefault(xv, []).append(yv)
        series[y] = [(xv, float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, len(v))
                     for xv, v in sorted(groups.items())]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(ys), figsize=(4.2 * len(ys), 3.6), squeeze=False)
    for ax, y in zip(axes[0], ys):
        pts = np.array([p[:3] for p in series[y]]).reshape(-1, 3)
        each = np.array([(num(r[x]), num(r[y])) for r in rows]).reshape(-1, 2)
        ax.plot(each[:, 0], each[:, 1], ".", color="0.6", ms=5, label="each run")
        ax.errorbar(pts[:, 0], pts[:, 1], yerr=pts[:, 2], fmt="o-", color="k", ms=4, capsize=3, lw=1.0)
        ax.set_xlabel(labels.get(x, x))
        ax.set_ylabel(labels.get(y, y))
    n_seeds = max((p[3] for s in series.values() for p in s), default=0)
    fig.suptitle(f"{folder.name}: {len(rows)} points (up to {n_seeds} per {labels.get(x, x)})", fontsize=10)
    fig.tight_layout()
    out = Path(out) if out is not None else folder / "sweep.png"
    save_figure(fig, out)
    plt.close(fig)
    return {"out": str(out), "x": x, "series": series}


def _rdf(plt, data, path):
    analysis = data.get("analysis", {})
    a, t = analysis.get("rdf"), analysis.get("translational-order")
    fig, ax = plt.subplots(figsize=(5, 3.6))
    if a is not None:
        x = np.asarray(a.get("r_over_r_min", a["r"]))
        ax.set_xlabel("r / R_min" if "r_over_r_min" in a else "r (length units)")
    elif t is not None and "g" in t:  # the g(r) the translational order was computed from
        a = t
        x = np.asarray(t["r"]) / float(t["r_min"])
        lo, hi = float(t["integration_lower"]) / t["r_min"], float(t["integration_upper"]) / t["r_min"]
        ax.axvspan(lo, hi, color="tab:blue", alpha=0.08, label=f"T = {float(t['T']):.3f} over [{lo:g}, {hi:g}] R_min")
        ax.set_xlabel("r / R_min (2 R_min: least centroid distance)")
        ax.legend(loc="upper right")
    else:
        plt.close(fig)
        raise ValueError(f"{path}: no /analysis/rdf — run `granular analyze {path} rdf` first")
    ax.plot(x, np.asarray(a["g"]), lw=1.2, color="k")
    ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_ylabel("g(r)")
    return fig


def _stage_series(data, key):
    """A per-stage scalar (e.g. ``face-contacts.Z_ff``, stored when the protocol runs the
    analyses at every stage), in stage order; ``None`` when absent."""
    stages = data.get("stages", {})
    rows = [stages[str(k)] for k in range(len(stages)) if str(k) in stages]
    vals = [r.get(key) for r in rows]
    if len(rows) < 2 or all(v is None for v in vals):
        return None
    return np.array([np.nan if v is None else float(v) for v in vals])


def _shear(plt, data, path):
    if "shear_strain" not in data:
        raise ValueError(f"{path}: not a shear-protocol run (no shear_strain in the summary)")
    eps = np.asarray(data["shear_strain"], dtype=float)
    dtau = np.asarray(data["shear_stress"], dtype=float) / float(data["pressure_ext"])
    vol = np.asarray(data["volumetric_strain"], dtype=float)
    moved = np.asarray(data.get("nonaffine_rms", []), dtype=float)
    zff, s2 = _stage_series(data, "face-contacts.Z_ff"), _stage_series(data, "nematic.S2")
    fourth = zff is not None or s2 is not None
    fig, axes = plt.subplots(1, 4 if fourth else 3, figsize=(17 if fourth else 13, 3.6))
    a, b, c = axes[0], axes[1], axes[2]
    from ..protocols.shear import shear_events

    ev = shear_events(data) if "stages" in data else {}   # current criteria, also for older files
    k = int(ev.get("yield_step", data.get("yield_step", -1)))
    big = int(ev.get("largest_rearrangement_step", data.get("largest_rearrangement_step", -1)))
    t = np.arange(1, len(eps) + 1)
    # (a) Lissajous curve (paper Fig. 4b)
    a.plot(eps, dtau, "o-", ms=3, lw=1.0, color="k")
    a.set_xlabel("shear strain ε_xy")
    a.set_ylabel("Δτ_xy / p")
    if k > 0:
        a.plot(eps[k - 1], dtau[k - 1], "r*", ms=10, label=f"first plastic event (step {k})")
    if big > 0 and big != k:
        a.plot(eps[big - 1], dtau[big - 1], "D", color="tab:purple", ms=7,
               label=f"largest rearrangement (step {big})")
    if k > 0 or big > 0:
        a.legend(loc="best", fontsize="small")
    # (b) strains against pseudo-time, the applied stress behind (paper Fig. 4a)
    b.plot(t, eps, "o-", ms=3, lw=1.0, color="k", label="ε_xy")
    b.set_xlabel("pseudo-time step")
    b.set_ylabel("shear strain ε_xy")
    bv = b.twinx()
    bv.plot(t, vol, "s-", ms=3, lw=1.0, color="tab:blue", label="ε_v = V/V0 − 1")
    bv.set_ylabel("volumetric strain ε_v", color="tab:blue")
    bv.grid(False)
    b.legend(handles=b.get_lines() + bv.get_lines(), loc="best")
    # (c) the applied stress and the grains' non-affine motion per step (the yield signal)
    c.plot(t, dtau, "-", lw=1.0, color="0.4", label="Δτ_xy / p")
    c.set_xlabel("pseudo-time step")
    c.set_ylabel("Δτ_xy / p")
    if len(moved) == len(t) and np.all(np.isfinite(moved)) and np.all(moved > 0):
        cm = c.twinx()
        cm.semilogy(t, moved, "o", ms=3, color="tab:red", label="non-affine rms / (V/N)^⅓")
        cm.set_ylabel("non-affine displacement per step", color="tab:red")
        cm.grid(False)
        if k > 0:
            cm.plot(t[k - 1], moved[k - 1], "r*", ms=10)
        if big > 0 and big != k:
            cm.plot(t[big - 1], moved[big - 1], "D", color="tab:purple", ms=7)
        labelled = [ln for ln in c.get_lines() + cm.get_lines() if not ln.get_label().startswith("_")]
        c.legend(handles=labelled, loc="best", fontsize="small")
    if fourth:
        # like paper Fig. 6: ⟨Z_ff⟩ and S2 along the stress path (stage 0 = the jammed state)
        d = axes[3]
        tt = np.arange(0, len(eps) + 1)
        if zff is not None:
            d.plot(tt, zff[:len(tt)], "o-", ms=3, lw=1.0, color="tab:green", label="⟨Z_ff⟩")
        d.set_xlabel("pseudo-time step (0 = jammed)")
        d.set_ylabel("⟨Z_ff⟩")
        if s2 is not None:
            d2 = d.twinx()
            d2.plot(tt, s2[:len(tt)], "s--", ms=3, lw=1.0, color="tab:purple", label="S2")
            d2.set_ylabel("nematic S2", color="tab:purple")
            d2.grid(False)
        d.legend(loc="upper left")
    fig.tight_layout()
    return fig


def _ladder(plt, data, path):
    stages = data.get("stages", {})
    rows = [stages[str(k)] for k in range(len(stages))]
    if len(rows) < 2 or "jamming_density" not in data:
        raise ValueError(f"{path}: not a pressure-ladder run")
    depth = np.array([r["mean_contact_depth"] for r in rows])
    phi = np.array([r["density"] for r in rows])
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(depth, phi, "o", color="k", label="stages")
    x = np.linspace(0, depth.max(), 50)
    ax.plot(x, data["jamming_density"] + data.get("fit_slope", 0.0) * x, "--", color="tab:red",
            label=f"φ_J = {data['jamming_density']:.4f} ± {data.get('jamming_density_error', 0):.1g}")
    ax.set_xlabel("mean contact depth (length units)")
    ax.set_ylabel("packing fraction φ")
    ax.legend()
    return fig
