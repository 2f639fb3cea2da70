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
# figures `granular plot` accepts on the command line today (its argparse choices live in
# granular/export/cli.py); the others are drawn through granular.export.plot.plot_file
CLI_FIGURES = ("history", "rdf", "shear", "ladder")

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
           ("jamming_density_error", "± fit", "{:.4f}"), ("G_over_p", "G/p", "{:.3g}"),
           ("yield_stress_ratio", "yield τ/p", "{:.3g}"), ("contraction_ratio", "contraction onset τ/p", "{:.3g}"),
           ("compliance_jump", "max strain jump ×", "{:.2g}"), ("jump_ratio", "at τ/p", "{:.3g}"),
           ("residual_strain", "ε_xy after unloading", "{:.2g}"), ("outcome", "outcome", "{}"),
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


def _shear_extras(d) -> dict:
    """Yield read off a loading path the way the paper reads Fig. 6: the first step at which the
    volume contracts after dilating (``contraction_ratio``), and the largest strain increment
    over the median increment of the loading so far (``compliance_jump``) with its τ/p."""
    p = float(d["pressure_ext"])
    tau = np.asarray(d["shear_stress"], dtype=float) / p
    eps = np.asarray(d["shear_strain"], dtype=float)
    vol = np.asarray(d["volumetric_strain"], dtype=float)
    n_up = int(np.argmax(tau)) + 1 if tau.size else 0  # loading part of the path
    out = {"G_over_p": float(d.get("shear_modulus", float("nan"))) / p, "contraction_ratio": float("nan"), "compliance_jump": float("nan"), "jump_ratio": float("nan"),
           "residual_strain": float(eps[-1]) if eps.size and abs(tau[-1]) < 1e-12 else float("nan")}
    dv = np.diff(np.concatenate([[0.0], vol[:n_up]]))
    k = next((i for i in range(1, n_up) if dv[i] < 0 < dv[i - 1]), None)
    if k is not None:
        out["contraction_ratio"] = float(tau[k])
    de = np.abs(np.diff(np.concatenate([[0.0], eps[:n_up]])))
    if n_up > 3:
        ratios = [de[i] / np.median(de[:i]) for i in range(3, n_up)]
        i = int(np.argmax(ratios))
        out["compliance_jump"], out["jump_ratio"] = float(ratios[i]), float(tau[i + 3])
    return out


def load(folder: Path) -> list[dict]:
    rows = list(csv.DictReader(open(folder / "summary.csv")))
    for r in rows:
        h5 = folder / r.get("file", "")
        r["_file"] = h5 if r.get("file") and h5.is_file() else None
        if r.get("translational-order.T") not in (None, "") and h5.is_file():
            r["T2"], r["T2_noise_floor"] = _t_from_2rmin(h5)
        if h5.is_file() and r.get("protocol_kind") is None:
            from granular.io.hdf5 import read_run

            d = read_run(h5)
            if "shear_strain" in d and "volumetric_strain" in d:
                r.update(_shear_extras(d))
            r.setdefault("shear_steps", d.get("shear_steps"))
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
        if kind in CLI_FIGURES:
            cmd = f"`granular plot {root / folder / run} {kind} --out docs/figures/{png}`"
        else:  # not yet among the CLI's choices (granular/export/cli.py): the Python call
            cmd = (f"`python -c \"from granular.export.plot import plot_file; plot_file('{root / folder / run}', "
                   f"'docs/figures/{png}', '{kind}')\"`")
        md += [f"![{caption}](figures/{png})", "", f"*{caption}.*  {cmd}", ""]
    if "paper_octahedral" in data:
        plot_sweep(root / "paper_octahedral", x="grains.0.shape.s",
                   ys=("face-contacts.Z_ff", "density", "nematic.S2"), out=FIGS / "octahedral_sweep.png")
        md += ["![octahedral family](figures/octahedral_sweep.png)", "",
               "*⟨Z_ff⟩, φ and S2 against s for 100 grains, mean ± std over the seeds (cf. Figs. 7b, 8b; "
               "1600 grains there); the s = 0.75 points are crystals (see the notes).*  "
               f"`granular.export.plot.plot_sweep(\"{root / 'paper_octahedral'}\", ys=(\"face-contacts.Z_ff\", "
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
    amorph = lambda r: conv(r) and _num(r.get("density")) < 0.95  # noqa: E731
    rows.append(("S2 cubes (jammed, not crystallized)", "≈ 0.2 (6 of 8 at N = 1600); small systems order",
                 ms(*stat(cub, "nematic.S2", amorph)), "100", wall(cub), "paper_cubes_variable"))
    ncry = sum(1 for r in cub if _num(r.get("density")) > 0.95)
    rows.append(("cubes that crystallized (φ > 0.95, S2 ≈ 1; left out above)", "2 of 4 at N = 100 'artificially high density'",
                 f"{ncry} of {len(cub)}" if cub else "not run", "100", "—", "paper_cubes_variable"))
    rows.append(("⟨Z_ff⟩ cubes", "≈ 2", ms(*stat(cub, "face-contacts.Z_ff", amorph), "{:.2f}"), "100", "—",
                 "paper_cubes_variable"))
    for sv, paper in (("0.0", "≈ 0.6"), ("0.25", "≈ 0.6"), ("0.5", "≈ 0.6"), ("0.75", "between (linear rise from ≈ 0.6 at s = 0.5 to ≈ 2)"),
                      ("1.0", "≈ 2")):
        at = [r for r in octa if r["grains.0.shape.s"] == sv and conv(r)]
        g = ms(*stat(at, "face-contacts.Z_ff"), "{:.2f}")
        if any(_num(r.get("density")) > 0.9 for r in at):
            g += f" — crystallized (φ = {stat(at, 'density')[0]:.2f}, S2 = {stat(at, 'nematic.S2')[0]:.2f})"
        rows.append((f"⟨Z_ff⟩ octahedral family s = {sv}", paper, g, "100", wall(octa) if sv == "0.0" else "—",
                     "paper_octahedral"))
    done = lambda r: r.get("outcome") == "completed"  # noqa: E731
    per = []
    for r in ramp:
        h5 = r.get("_file")
        phi0, s20 = (float("nan"),) * 2
        if h5:
            from granular.io.hdf5 import read_run

            st0 = read_run(h5).get("stages", {}).get("0", {})
            phi0, s20 = _num(st0.get("density")), _num(st0.get("nematic.S2"))
        head = f"seed {r['seed']} (jammed φ = {phi0:.3f}, S2 = {s20:.2f}): "
        if done(r):
            tail = (f"contraction after dilation at τ/p = {_num(r.get('contraction_ratio')):.3f}"
                    if np.isfinite(_num(r.get("contraction_ratio"))) else "no dilation→contraction")
            tail += f", largest strain jump {_num(r.get('compliance_jump')):.1f}× at {_num(r.get('jump_ratio')):.3f}"
        else:
            n = int(_num(r.get("shear_steps")) if np.isfinite(_num(r.get("shear_steps"))) else 0)
            tail = f"flowed at step {n} (τ/p = {0.005 * n:.3f})" if n else str(r.get("outcome"))
        per.append(head + tail)
    rows.append(("cube yield τ_xy/p (shear ramp, steps of 0.005), per seed", "≈ 0.035 (N = 1600)",
                 "; ".join(per) if per else "not run", "100", wall(ramp), "paper_cubes_shear_ramp"))
    rs = [f"seed {r['seed']}: {_num(r.get('residual_strain')):.2g}" for r in ramp if done(r)]
    rows.append(("cube ε_xy left after the ramp back to τ = 0", "does not return (Fig. 6)",
                 "; ".join(rs) if rs else "not run", "100", "—", "paper_cubes_shear_ramp"))
    rows.append(("tetrahedra G/p, oscillatory shear Δτ/p = 5e-3 (1 period, 16 steps)", "— (G of the variable cell > fixed cell)",
                 ms(*stat(osc, "G_over_p", done), "{:.2f}"), "100", wall(osc), "paper_tetrahedra_oscillatory_shear"))
    res = [f"{_num(r.get('residual_strain')):.1e}" for r in osc if done(r)]
    rows.append(("tetrahedra ε_xy left after one period (hysteresis)", "negligible (variable cell)",
                 ("seeds: " + ", ".join(res)) if res else "not run", "100", "—", "paper_tetrahedra_oscillatory_shear"))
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
  the mean contact depth is 0.026–0.028 length units, ≈ 6.5 % of R_min = 0.42, and
  φ(p = 1e-4 Y) ≈ 0.79 lies far
  above φ_J.  The paper's 0.627 is the threshold, so the comparison is with the ladder's
  zero-depth intercept (three pressures, 1e-4, 1e-5 and 1e-6 Y; φ is close to linear in the
  mean depth over them, see the ladder figure).  The four seeds give 0.633, 0.656, 0.655 and
  0.620: the seed spread (± 0.018) is several times the fit errors (≤ 0.004), and the mean,
  0.641, is 2 % above the paper's 0.627 — within one standard deviation of the seeds (the
  standard error of the mean is ≈ 0.009, so the difference is ≈ 1.5 standard errors).  Beyond
  the statistics, N = 100 (periodic images correlate the motion of a small cell) and an
  extrapolation from depths ≥ 0.010 (≈ 2.5 % of R_min) could bias it; a longer ladder (factor
  0.5, `fit_points` 4 near the bottom) and N = 400 would test that.
* **Translational order T.** `translational-order` integrates |g − 1| from r_min = R_min =
  inradius up to 4R_min (docs/physics.md).  For nearly hard grains g ≈ 0 on [R_min, 2R_min]
  (no two centroids come closer than 2R_min), so that shell alone adds
  (2R_min − R_min)/(4R_min − R_min) = 1/3 to T: the first T column sits near 0.5 for any
  packing.  Integrating from the least centroid distance 2R_min instead (second T column,
  recomputed from the stored g(r); the analysis parameter is `lower = 2`) removes the excluded
  shell; that is the normalization the paper's numbers match — the earlier 400-tetrahedra check
  gave 0.089 with r_min = 2R_min against 0.48 with r_min = R_min, beside the paper's 0.064 at
  N = 1600.  At N = 100 the result, ≈ 0.26, is still far above 0.064, and most of it is
  counting noise: an ideal gas of 100 points at the same density and with the same 60 bins has
  T ≈ 0.18 over [2R_min, 4R_min] (the noise-floor row).  The paper also finds T falling with N
  (Fig. 2b); a comparison of T at the 0.06 level needs N ≥ 1600 or coarser bins.
* **Cell shape and ⟨Z_ff⟩.** Tetrahedra in a fixed-shape (cubic) cell give ⟨Z_ff⟩ = 1.14 ± 0.12
  against 1.25 ± 0.11 in the variable cell (and φ(p = 1e-4 Y) 0.775 against 0.794): within
  the seed spread, as the paper finds (⟨Z_ff⟩ ≈ 1.2, insensitive to the cell shape for
  N ≳ 400), though at N = 100 the paper's fixed cells scatter more.
* **Cubes order at N = 100.** The paper notes that 100-cube systems "tend to form highly
  ordered structures as a result of the correlated motions between periodic images" (two of
  four were artificially dense).  Here two of the three cube seeds did exactly that: they
  ordered into a space-filling crystal (φ ≈ 1.001, S2 = 1.000, every contact between aligned
  faces, so ⟨Z_ff⟩ = 14 counts edge and corner neighbours of the lattice too) and were still
  creeping toward convergence when the 240 s wall limit stopped them.  They are left out of
  the S2 and ⟨Z_ff⟩ rows.  The remaining seed (identical to the octahedral sweep's s = 1 point,
  as it should be) has S2 = 0.71 and ⟨Z_ff⟩ = 2.5 — ordered, like the paper's 400-cube
  realizations (S2 up to ≈ 0.75), not the ≈ 0.2 of 1600 cubes.
* **Octahedral family.** Three seeds per shape.  For s ≤ 0.5, ⟨Z_ff⟩ ≈ 0.5–0.6 and
  φ(p = 1e-4 Y) ≈ 0.78–0.79 with no trend in s, as in the paper (≈ 0.6).  At s = 0.75 all three
  100-grain packings crystallized (φ = 0.94–0.99, S2 = 1.00, ⟨Z_ff⟩ = 11–14: in an aligned
  lattice every contact is between parallel faces, so edge and corner neighbours count too,
  and one face-face cluster percolates) — a small-cell artefact of the kind the paper reports
  for 100 cubes, not the paper's jammed state; it is not comparable to the paper's linear rise
  of ⟨Z_ff⟩ between s = 0.5 and 1.  At s = 1 only seed 1 is in the table: seeds 2 and 3 start
  from the same random states as the cube seeds 2 and 3 (s = 1 is the cube; seed 1 gives
  identical numbers in both sweeps), which crystallize and creep for the 200 000-iteration
  limit, so they were stopped (status "incomplete") to save the time.  Seed 1 gives
  ⟨Z_ff⟩ = 2.54 against the paper's ≈ 2.
* **Shear.** The oscillatory amplitude Δτ/p = 5e-3 is ten times the fixed-cell yield point
  of Fig. 4 (5e-4); the paper's variable-cell tetrahedra stay elastic at small amplitude,
  which is what is tested here (16 steps, one period, residuals 1e-6).  Seed 1 is elastic
  and reversible (ε_xy back to ~1e-9 after the period, the volume dilating in both half-cycles
  — the antiphase dilation of Fig. 4a); seed 2 makes one small plastic slip in the negative
  half-cycle (at Δτ/p ≈ −3.5e-3 the strain increment is ≈ 2× the elastic one) and keeps
  ε_xy ≈ 7e-4 after the period.  The 5× yield detector flags neither.  The cube ramp goes
  up in steps of 0.005 to τ_xy/p = 0.05 and back (10 up, 10 down).  The built-in detector
  flags a strain increment above 5× the running median compliance; it flags nothing for the
  converged seed, whose largest increment (3.6×, at the last loading step) coincides with
  the change from dilation to contraction that the paper calls yield ("the system contracts,
  gains more face-face contacts", Fig. 6).  So yield here lies in (0.045, 0.05] against the
  paper's ≈ 0.035 for 1600 cubes — the step size of 0.005 limits the resolution, and this
  100-cube packing is strongly ordered (S2 = 0.71), which may stiffen it.
  ⟨Z_ff⟩ and S2 barely move (figure), unlike Fig. 6, and the shear strain left after the
  unloading (−0.003) shows the same irreversibility as Fig. 6.  Four seeds were sheared and
  only seed 1 is a disordered-enough packing to compare: seed 4 jammed partly crystallized
  (φ = 0.973) and slid at the first step (τ/p = 0.005: the cell stretched past the 2.0
  principal-strain limit, outcome "flowed"); seed 5 jammed as a crystal (φ = 0.931, S2 = 1)
  that slipped once by ε_xy ≈ −0.12 at τ/p = 0.005 and then stayed elastic to 0.05; seed 6
  (φ = 0.828 but S2 = 0.83) flowed at τ/p = 0.015.  Slip planes of small ordered cells give
  way far below the paper's 0.035; a yield stress to compare needs N ≥ 400 cubes.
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
