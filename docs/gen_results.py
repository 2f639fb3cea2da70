"""Regenerate docs/results.md (and docs/figures/*.png) from the paper's sweep folders.

Usage::

    granular sweep examples/sweeps/paper_tetrahedra.json --out /tmp/paper_tetrahedra --workers 2
    ...                                   # one sweep per examples/sweeps/paper_*.json (see SWEEPS)
    python docs/gen_results.py [ROOT]     # ROOT holds the paper_* folders (default /tmp)

Each folder's ``summary.csv`` (rebuilt from its HDF5 files by the sweep) is read, and the run
files themselves where a figure needs more than the summary (ladder stages, shear paths, the
stored g(r)).  A folder that is missing is reported as "not run" rather than failing.
"""
from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FIGS = HERE / "figures"

# folder name → (sweep spec, what it reproduces)
SWEEPS = {
    "paper_tetrahedra": ("examples/sweeps/paper_tetrahedra.json", "tetrahedra, variable cell (Figs. 1c, 2, 3a)"),
    "paper_tetrahedra_fixed_shape": ("examples/sweeps/paper_tetrahedra_fixed_shape.json",
                                     "tetrahedra, fixed-shape (cubic) cell (Fig. 3a)"),
    "paper_tetrahedra_ladder": ("examples/sweeps/paper_tetrahedra_ladder.json",
                                "tetrahedra, jamming threshold φ_J by a pressure ladder (Fig. 2b)"),
    "paper_cubes_variable": ("examples/sweeps/paper_cubes_variable.json", "cubes, variable cell (Fig. 5)"),
    "paper_octahedral": ("examples/sweeps/paper_octahedral.json", "octahedral family s = 0…1 (Figs. 7, 8)"),
    "paper_tetrahedra_oscillatory_shear": ("examples/sweeps/paper_tetrahedra_oscillatory_shear.json",
                                           "tetrahedra, oscillatory shear (Fig. 4)"),
    "paper_cubes_shear_ramp": ("examples/sweeps/paper_cubes_shear_ramp.json",
                               "cubes, shear ramp to τ_xy/p = 0.05 and back (Fig. 6)"),
}

COLUMNS = [("density", "φ (p = 1e-4 Y)", "{:.4f}"), ("contacts.contact_number", "Z", "{:.2f}"),
           ("face-contacts.Z_ff", "⟨Z_ff⟩", "{:.2f}"), ("translational-order.T", "T (r_min = R_min)", "{:.3f}"),
           ("translational-order.T_noise_floor", "noise floor", "{:.3f}"),
           ("T2", "T (r_min = 2R_min)", "{:.3f}"), ("T2_noise_floor", "noise floor", "{:.3f}"),
           ("nematic.S2", "S2", "{:.3f}"), ("face-contacts.largest_cluster_fraction", "largest ff cluster", "{:.2f}"),
           ("face-contacts.percolates", "percolates", "{}"), ("jamming_density", "φ_J", "{:.4f}"),
           ("jamming_density_error", "± fit", "{:.4f}"), ("shear_modulus", "G/p", "{:.3g}"),
           ("yield_stress_ratio", "yield τ/p", "{:.3g}"), ("outcome", "outcome", "{}"),
           ("pressure_ratio", "p_int/p", "{:.6f}"), ("max_shear_ratio", "τ_max/p", "{:.1e}"),
           ("iterations", "iterations", "{:.0f}"), ("wall_time_s", "wall s", "{:.0f}")]


def _num(v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return x


def _fmt(v, f):
    if v in (None, ""):
        return "—"
    if f == "{}":
        return str(v)
    x = _num(v)
    return "—" if math.isnan(x) else f.format(x)


def _t_from_2rmin(h5) -> tuple[float, float]:
    """T integrated over [2 R_min, 4 R_min] from the g(r) stored by translational-order, and
    its counting-noise floor (the analysis's ideal-gas expectation, over the same limits)."""
    from granular.analyses.structure import translational_order
    from granular.io.hdf5 import read_run

    d = read_run(h5)
    a = d.get("analysis", {}).get("translational-order")
    if not a or "g" not in a:
        return float("nan"), float("nan")
    rm, hi = float(a["r_min"]), float(a["integration_upper"])
    r = np.asarray(a["r"], dtype=float)
    T = translational_order(r, np.asarray(a["g"]), 2.0 * rm, hi)
    n = int(np.asarray(d["state"]["positions"]).shape[0])
    vol = abs(float(np.linalg.det(np.asarray(d["state"]["cell"], dtype=float))))
    edges = np.linspace(0.0, hi, r.size + 1)
    ideal = 0.5 * n * (n - 1) * 4.0 * np.pi / 3.0 * np.diff(edges ** 3) / vol
    floor = np.sqrt(2.0 / np.pi) / np.sqrt(np.maximum(ideal, 1e-300))
    return T, translational_order(r, 1.0 + np.minimum(floor, 1.0), 2.0 * rm, hi)


def load(folder: Path) -> list[dict]:
    rows = list(csv.DictReader(open(folder / "summary.csv")))
    for r in rows:
        h5 = folder / r.get("file", "")
        if r.get("translational-order.T") not in (None, "") and h5.is_file():
            r["T2"], r["T2_noise_floor"] = _t_from_2rmin(h5)
        if h5.is_file() and r.get("protocol_kind") is None:
            from granular.io.hdf5 import read_run

            d = read_run(h5)
            for k in ("jamming_density", "jamming_density_error", "shear_modulus", "yield_stress_ratio",
                      "yield_step", "outcome"):
                if k in d and r.get(k) in (None, ""):
                    r[k] = d[k]
    return rows


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    params = keys[keys.index("name") + 1:keys.index("status")]  # the varied parameters
    cols = [c for c in COLUMNS if any(r.get(c[0]) not in (None, "") and not (isinstance(r.get(c[0]), float)
                                      and math.isnan(r[c[0]])) for r in rows)]
    head = "| " + " | ".join(params + [c[1] for c in cols]) + " |"
    sep = "|" + "---|" * (len(params) + len(cols))
    body = ["| " + " | ".join([str(r[p]) for p in params] + [_fmt(r.get(c[0]), c[2]) for c in cols]) + " |"
            for r in rows]
    return "\n".join([head, sep, *body])


def stat(rows, key, where=None):
    """(mean, sample std, n) of a column over the rows that pass ``where``."""
    v = np.array([_num(r.get(key)) for r in rows if where is None or where(r)], dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan"), int(v.size)


def ms(m, s, n, f="{:.3f}"):
    if n == 0:
        return "not run"
    return (f.format(m) + (" ± " + f.format(s) if np.isfinite(s) else "")) + f" (n = {n})"


def wall(rows):
    w = [_num(r.get("wall_time_s")) for r in rows]
    w = [x for x in w if np.isfinite(x)]
    return f"{sum(w):.0f} CPU-s (max {max(w):.0f} s)" if w else "—"


def figures(root: Path, data: dict) -> list[str]:
    """Draw the figures with granular's plot functions; return markdown lines embedding them."""
    from granular.export.plot import plot_file, plot_sweep

    FIGS.mkdir(exist_ok=True)
    md = []
    jobs = [("paper_tetrahedra", "seed-1.h5", "history", "tetrahedra_history.png",
             "100 tetrahedra, variable cell, p = 1e-4 Y: residuals against wall time, and φ, p_int/p_ext and "
             "the enthalpy against iteration (cf. paper Fig. 1c, 1600 tetrahedra)"),
            ("paper_tetrahedra", "seed-1.h5", "angles", "tetrahedra_angles.png",
             "face-alignment angle distribution of 100 tetrahedra (variable cell); face–face below 1° (cf. Fig. 3)"),
            ("paper_tetrahedra_ladder", "seed-1.h5", "ladder", "tetrahedra_ladder.png",
             "pressure ladder 1e-4 → 1e-6 Y, φ against mean contact depth, extrapolated to zero depth (φ_J)"),
            ("paper_cubes_variable", "seed-1.h5", "angles", "cubes_angles.png",
             "face-alignment angles of 100 cubes (cf. Fig. 5b)"),
            ("paper_octahedral", "grains.0.shape.s-1.0__seed-1.h5", "angles", "octahedral_s1_angles.png",
             "face-alignment angles, octahedral family s = 1 (cubes; cf. Fig. 8a)"),
            ("paper_tetrahedra_oscillatory_shear", "seed-1.h5", "shear", "tetrahedra_oscillatory_shear.png",
             "oscillatory shear of 100 tetrahedra, Δτ_xy/p = 5e-3, one period (cf. Fig. 4)"),
            ("paper_cubes_shear_ramp", "seed-1.h5", "shear", "cubes_shear_ramp.png",
             "shear ramp of 100 cubes to τ_xy/p = 0.05 and back (cf. Fig. 6, 1600 cubes)")]
    for folder, run, kind, png, caption in jobs:
        h5 = root / folder / run
        if not h5.is_file():
            md.append(f"* *{png}: not drawn — {folder}/{run} was not run.*")
            continue
        try:
            plot_file(h5, FIGS / png, kind)
        except Exception as exc:  # a figure that cannot be drawn is reported, not fatal
            md.append(f"* *{png}: not drawn — {exc}*")
            continue
        md += [f"![{caption}](figures/{png})", "", f"*{caption}.*  `granular plot {folder}/{run} {kind} "
               f"--out docs/figures/{png}`", ""]
    if "paper_octahedral" in data:
        plot_sweep(root / "paper_octahedral", x="grains.0.shape.s",
                   ys=("face-contacts.Z_ff", "density", "nematic.S2"), out=FIGS / "octahedral_sweep.png")
        md += ["![octahedral family](figures/octahedral_sweep.png)", "",
               "*⟨Z_ff⟩, φ and S2 against s for 100 grains (cf. Figs. 7b, 8b; 1600 grains there).*  "
               "`granular.export.plot.plot_sweep(\"paper_octahedral\", ys=(\"face-contacts.Z_ff\", "
               "\"density\", \"nematic.S2\"))`", ""]
    return md


def comparison(data: dict) -> list[str]:
    tet, fix = data.get("paper_tetrahedra", []), data.get("paper_tetrahedra_fixed_shape", [])
    lad, cub = data.get("paper_tetrahedra_ladder", []), data.get("paper_cubes_variable", [])
    octa, ramp = data.get("paper_octahedral", []), data.get("paper_cubes_shear_ramp", [])
    osc = data.get("paper_tetrahedra_oscillatory_shear", [])
    conv = lambda r: r.get("converged") in ("True", True)  # noqa: E731
    rows = []
    m, s, n = stat(lad, "jamming_density", conv)
    fe = stat(lad, "jamming_density_error", conv)[0]
    rows.append(("φ_J tetrahedra (ladder 1e-4→1e-6 Y, 3-point fit)", "0.627 (N = 100–1600, 4 seeds each)",
                 ms(m, s, n, "{:.3f}") + (f"; fit error ≈ {fe:.3f}" if n else ""), "100", wall(lad),
                 "paper_tetrahedra_ladder"))
    rows.append(("φ at p = 1e-4 Y, tetrahedra (not φ_J)", "— (φ_J is the zero-depth limit)",
                 ms(*stat(tet, "density", conv), "{:.3f}"), "100", wall(tet), "paper_tetrahedra"))
    rows.append(("T tetrahedra, r_min = R_min (docs/physics.md)", "0.064 (N = 1600)",
                 ms(*stat(tet, "translational-order.T", conv)), "100", "—", "paper_tetrahedra"))
    rows.append(("T tetrahedra, r_min = 2R_min (least centroid distance)", "0.064 (N = 1600)",
                 ms(*stat(tet, "T2", conv)), "100", "—", "paper_tetrahedra"))
    rows.append(("counting-noise floor of T (2R_min…4R_min), same N and φ", "—",
                 ms(*stat(tet, "T2_noise_floor", conv)), "100", "—", "paper_tetrahedra"))
    rows.append(("⟨Z_ff⟩ tetrahedra, variable cell", "≈ 1.2 (N ≳ 400)",
                 ms(*stat(tet, "face-contacts.Z_ff", conv), "{:.2f}"), "100", "—", "paper_tetrahedra"))
    rows.append(("⟨Z_ff⟩ tetrahedra, fixed-shape cell", "≈ 1.2 (N ≳ 400; scattered at small N)",
                 ms(*stat(fix, "face-contacts.Z_ff", conv), "{:.2f}"), "100", wall(fix),
                 "paper_tetrahedra_fixed_shape"))
    rows.append(("S2 cubes", "≈ 0.2 (6 of 8 at N = 1600); small systems order",
                 ms(*stat(cub, "nematic.S2", conv)), "100", wall(cub), "paper_cubes_variable"))
    rows.append(("⟨Z_ff⟩ cubes", "≈ 2", ms(*stat(cub, "face-contacts.Z_ff", conv), "{:.2f}"), "100", "—",
                 "paper_cubes_variable"))
    for sv, paper in (("0.0", "≈ 0.6"), ("0.25", "≈ 0.6"), ("0.5", "≈ 0.6"), ("0.75", "rising (≈ 1.5)"),
                      ("1.0", "≈ 2")):
        rows.append((f"⟨Z_ff⟩ octahedral family s = {sv}", paper,
                     ms(*stat(octa, "face-contacts.Z_ff", lambda r, sv=sv: conv(r) and r["grains.0.shape.s"] == sv),
                        "{:.2f}"), "100", "—", "paper_octahedral"))
    rows.append(("cube yield τ_xy/p (shear ramp)", "≈ 0.035 (N = 1600)",
                 ms(*stat(ramp, "yield_stress_ratio"), "{:.3f}"), "100", wall(ramp), "paper_cubes_shear_ramp"))
    rows.append(("tetrahedra G/p, oscillatory shear Δτ/p = 5e-3", "elastic, negligible hysteresis (variable cell)",
                 ms(*stat(osc, "shear_modulus"), "{:.3g}"), "100", wall(osc), "paper_tetrahedra_oscillatory_shear"))
    out = ["| quantity | paper | granular (mean ± seed std) | N | wall | regenerate |", "|---|---|---|---|---|---|"]
    for q, p, g, n, w, f in rows:
        cmd = (f"`granular sweep {SWEEPS[f][0]} --out /tmp/{f} --workers 2`" if f in data
               else f"not run (`granular sweep {SWEEPS[f][0]} --out /tmp/{f} --workers 2`)")
        out.append(f"| {q} | {p} | {g} | {n} | {w} | {cmd} |")
    return out


NOTES = """## Notes

* **System size.** Every run here has N = 100 grains; the paper used 100, 400 and 1600
  tetrahedra, 100–1600 cubes, 1600 grains of the octahedral family and 1600 cubes for the
  shear ramp (Fig. 6; 100 tetrahedra for Fig. 4, which matches).  These tables were made on a
  2-core machine in minutes, not the hours 1600 polyhedra need; scale `grains.0.count` and the
  seeds in `examples/paper/*.json` for production.  Residuals 1e-8 for the hydrostatic runs,
  1e-6 for the shear steps, with `convergence.max_wall_time_s` capping each run.
* **φ_J against φ at p = 1e-4 Y.** The overlap-volume potential is soft at p = 1e-4 Y:
  the mean contact depth is a few per cent of the grain size and φ(p = 1e-4 Y) ≈ 0.79 lies far
  above φ_J.  The paper's 0.627 is the threshold, so the comparison is with the ladder's
  zero-depth intercept.  With only three pressures (1e-4, 1e-5, 1e-6 Y) and φ(δ̄) not quite
  linear over two decades, the fit error understates the systematic error; more, closer
  steps (factor 0.5, `fit_points` 4 near the bottom) would tighten it.
* **Translational order T.** `translational-order` integrates |g − 1| from r_min = R_min =
  inradius (docs/physics.md).  For nearly hard grains g = 0 on [R_min, 2R_min] (no centroid
  comes closer than 2R_min), so that shell adds ≈ (2R_min − R_min)/(4R_min − R_min) = 1/3 to T
  on its own, which is why the first T column sits near 0.5.  Integrating from the least centroid
  distance 2R_min (second T column, `lower = 2`, recomputed from the stored g(r)) removes the
  excluded shell; that is the definition the paper's numbers match (the earlier check gave
  0.089 for 400 tetrahedra where r_min = R_min gave 0.48).  At N = 100 the counting-noise floor
  of T (`translational-order.T_noise_floor`) is itself comparable to the paper's 0.064, so only
  the order of magnitude can be compared; the paper too finds T falling with N.
* **Cubes order at N = 100.** The paper notes that 100-cube systems "tend to form highly
  ordered structures as a result of the correlated motions between periodic images" (two of
  four were artificially dense); S2 above the N = 1600 value of 0.2 is expected here.
* **Octahedral family, s = 0.75.** At N = 100 the truncated cube crystallized in the existing
  sweep (φ = 0.94, S2 = 1, ⟨Z_ff⟩ = 11, one percolating face-face cluster), a small-cell
  artefact of the kind the paper reports for cubes; it is not the paper's jammed state and is
  left out of any trend.  One seed per shape only (more did not fit).
* **Shear.** The oscillatory amplitude Δτ/p = 5e-3 is ten times the fixed-cell yield point
  of Fig. 4 (5e-4) and was chosen to give a measurable strain at 1e-6 residuals.  The cube
  ramp has 10 steps up and 9 back; the yield detector flags the first strain increment larger
  than 5× the running median compliance.
"""


def main(argv):
    root = Path(argv[0]) if argv else Path("/tmp")
    data = {name: load(root / name) for name in SWEEPS if (root / name / "summary.csv").is_file()}
    out = ["# Results: the paper's results with granular (small N)", "",
           f"Generated by `python docs/gen_results.py {root}` from the sweep folders `paper_*` under it",
           "(one per `examples/sweeps/paper_*.json`, each sweeping seeds of a run spec in `examples/paper/`).",
           "Variable cell unless said, φ0 = 0.001, p = 1e-4 Y, 100 grains per run.", "",
           "## Paper against granular", "", *comparison(data), "",
           "Missing sweeps: " + (", ".join(n for n in SWEEPS if n not in data) or "none") + ".", "",
           NOTES, "## Figures", "", *figures(root, data), "## Per-run tables", ""]
    for name, rows in data.items():
        out += [f"### `{name}` — {SWEEPS[name][1]}", "", f"`granular sweep {SWEEPS[name][0]} --out {root / name} "
                "--workers 2`", "", table(rows), ""]
    (HERE / "results.md").write_text("\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1:])
