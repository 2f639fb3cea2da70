"""``granular plot``: figures of a run file that look like figures in a paper.

* ``history``: the convergence of a run — residuals (force, torque, stress,
  |p_int/p - 1|, τ_max/p) against wall time on log–log axes, and the density
  against iteration.  This is the "error against run time" view of any run.
* ``rdf``: g(r) from ``/analysis/rdf`` (run ``granular analyze RUN.h5 rdf`` first).
* ``shear``: a shear protocol's path — Δτ/p against shear strain (the Lissajous
  curve) and the volumetric strain against pseudo-time.
* ``ladder``: a pressure ladder — density against mean contact depth with the
  extrapolation to zero depth.

matplotlib (Agg backend) is imported only when a figure is drawn.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

KINDS = ("history", "rdf", "shear", "ladder")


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

    if kind not in KINDS:
        raise ValueError(f"plot: unknown figure {kind!r}; choose from {', '.join(KINDS)}")
    data = read_run(path)
    plt = _pyplot()
    fig = {"history": _history, "rdf": _rdf, "shear": _shear, "ladder": _ladder}[kind](plt, data, path)
    fig.suptitle(_title(data, path), fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return {"out": str(out), "kind": kind}


def _history(plt, data, path):
    h = data.get("history", {})
    if not len(np.atleast_1d(h.get("iteration", []))):
        raise ValueError(f"{path}: no history recorded")
    t = np.asarray(h["wall_time_s"], dtype=float)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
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
    a.legend(loc="lower left")
    b.plot(np.asarray(h["iteration"]), np.asarray(h["density"]), lw=1.2, color="k")
    b.set_xscale("symlog", linthresh=10)
    b.set_xlabel("iteration")
    b.set_ylabel("packing fraction φ")
    return fig


def _rdf(plt, data, path):
    a = data.get("analysis", {}).get("rdf")
    if a is None:
        raise ValueError(f"{path}: no /analysis/rdf — run `granular analyze {path} rdf` first")
    fig, ax = plt.subplots(figsize=(5, 3.6))
    x = np.asarray(a.get("r_over_r_min", a["r"]))
    ax.plot(x, np.asarray(a["g"]), lw=1.2, color="k")
    ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax.set_xlabel("r / R_min" if "r_over_r_min" in a else "r (length units)")
    ax.set_ylabel("g(r)")
    return fig


def _shear(plt, data, path):
    if "shear_strain" not in data:
        raise ValueError(f"{path}: not a shear-protocol run (no shear_strain in the summary)")
    eps = np.asarray(data["shear_strain"], dtype=float)
    dtau = np.asarray(data["shear_stress"], dtype=float) / float(data["pressure_ext"])
    vol = np.asarray(data["volumetric_strain"], dtype=float)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    a.plot(eps, dtau, "o-", ms=3, lw=1.0, color="k")
    a.set_xlabel("shear strain ε_xy")
    a.set_ylabel("Δτ_xy / p")
    k = int(data.get("yield_step", -1))
    if k > 0:
        a.plot(eps[k - 1], dtau[k - 1], "r*", ms=10, label="yield")
        a.legend()
    t = np.arange(1, len(eps) + 1)
    b.plot(t, vol, "o-", ms=3, lw=1.0, color="tab:blue", label="ε_v = V/V0 − 1")
    b.set_xlabel("pseudo-time step")
    b.set_ylabel("volumetric strain")
    b.legend()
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
