"""Regenerate docs/results.md (and docs/figures/*.png) from the paper's sweep folders.

Usage::

    granular sweep examples/sweeps/paper_tetrahedra.json --out runs/paper_tetrahedra --workers 2
    ...                                   # one sweep per examples/sweeps/paper_*.json (see SWEEPS)
    python docs/gen_results.py [ROOT]     # ROOT holds the paper_* folders (default runs/, a folder the repository ignores)
    python docs/gen_results.py --partial ROOT   # print only the rows of the folders ROOT has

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

# folder name (= the sweep spec examples/sweeps/<name>.json and its output folder) → what it reproduces
SWEEPS = {
    "paper_tetrahedra": "100 tetrahedra, variable cell (Figs. 1c, 2, 3a)",
    "paper_tetrahedra_400": "400 tetrahedra, variable cell (Figs. 2, 3a)",
    "paper_tetrahedra_1600": "1600 tetrahedra, variable cell (Figs. 1c, 2)",
    "paper_tetrahedra_fixed_shape": "100 tetrahedra, fixed-shape (cubic) cell (Fig. 3a)",
    "paper_tetrahedra_fixed_shape_400": "400 tetrahedra, fixed-shape (cubic) cell (Fig. 3a)",
    "paper_tetrahedra_ladder": "100 tetrahedra, jamming threshold φ_J by a pressure ladder (Fig. 2b)",
    "paper_tetrahedra_ladder_400": "400 tetrahedra, jamming threshold φ_J by a pressure ladder (Fig. 2b)",
    "paper_tetrahedra_ladder_deep": "100 tetrahedra, pressure ladder 1e-4 → 1e-8 Y, φ_J with fit-form systematics",
    "paper_tetrahedra_ladder_deep_400": "400 tetrahedra, pressure ladder 1e-4 → 1e-8 Y, φ_J with fit-form systematics",
    "paper_cubes_variable": "100 cubes, variable cell (Fig. 5)",
    "paper_cubes_400": "400 cubes, variable cell (Fig. 5)",
    "paper_cubes_1600": "1600 cubes, variable cell (Fig. 5)",
    "paper_octahedral": "100 grains of the octahedral family s = 0…1 (Figs. 7, 8)",
    "paper_octahedral_400": "400 grains of the octahedral family s = 0…1 (Figs. 7, 8)",
    "paper_octahedral_1600": "1600 grains of the octahedral family s = 0…1, the paper's N (Figs. 7, 8)",
    "paper_octahedral_ladder_200": "200 grains of the octahedral family, φ_J by a pressure ladder (Fig. 7b)",
    "paper_octahedral_ladder_1600": "1600 grains of the octahedral family, φ_J by a pressure ladder 1e-4 → 1e-6 Y, the paper's N (Fig. 7b)",
    "paper_octahedral_ladder_deep_200": "200 grains of the octahedral family, ladder 1e-4 → 1e-8 Y (Fig. 7b)",
    "paper_tetrahedra_oscillatory_shear": "100 tetrahedra, oscillatory shear (Fig. 4)",
    "paper_tetrahedra_oscillatory_shear_fixed_cell":
        "100 tetrahedra jammed in a fixed-shape cell, then sheared with the cell free, Δτ/p = 2e-3 (Fig. 4)",
    "paper_cubes_shear_ramp": "100 cubes, shear ramp to τ_xy/p = 0.05 and back (Fig. 6)",
    "paper_cubes_shear_ramp_1600":
        "1600 cubes, shear ramp to τ_xy/p = 0.05 in steps of 0.0025 and back (Fig. 6)",
    "paper_cubes_shear_ramp_400":
        "400 cubes, shear ramp to τ_xy/p = 0.05 in steps of 0.0025 and back (Fig. 6)",
}


def _spec_path(name: str) -> str:
    return f"examples/sweeps/{name}.json"


COLUMNS = [("density", "φ (p = 1e-4 Y)", "{:.4f}"), ("contacts.contact_number", "Z", "{:.2f}"),
           ("face-contacts.Z_ff", "⟨Z_ff⟩", "{:.2f}"),
           ("T_literal", "T literal ([1, 4] inradii)", "{:.3f}"), ("T_literal_noise_floor", "noise floor", "{:.3f}"),
           ("T_paper", "T paper-comparable ([2, 8] inradii)", "{:.3f}"),
           ("T_paper_noise_floor", "noise floor", "{:.3f}"),
           ("nematic.S2", "S2", "{:.3f}"), ("face-contacts.largest_cluster_fraction", "largest ff cluster", "{:.2f}"),
           ("face-contacts.percolates", "percolates", "{}"), ("jamming_density", "φ_J", "{:.4f}"),
           ("jamming_density_error", "± stat", "{:.4f}"), ("jamming_density_systematic", "± sys (fit forms)", "{:.4f}"),
           ("overlap-free-density.density_overlap_free", "φ overlap-free (last stage)", "{:.4f}"),
           ("G_over_p", "G/p", "{:.3g}"),
           ("yield_stress_ratio", "yield τ/p (strain jump, k = 10)", "{:.3g}"),
           ("nonaffine_event_stress_ratio", "first non-affine event τ/p", "{:.3g}"),
           ("contraction_stress_ratio", "contraction onset τ/p", "{:.3g}"),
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


def _t_readings(h5: Path, d) -> dict:
    """T of the run's final state under both readings (docs/results.md, "Translational order"),
    as the translational-order analysis computes them now (also for files written before the
    paper-comparable reading existed): ``T_literal`` on [1, 4] inradii, ``T_paper`` on [2, 8]
    inradii, each with 60 bins on [0, 4 R_min] of its reading and its counting-noise floor."""
    import granular
    from granular.analyses.base import AnalysisInput
    from granular.analyses.structure import TranslationalOrder
    from granular.io.hdf5 import read_state

    if not d.get("analysis", {}).get("translational-order"):
        return {}
    st = read_state(h5, shapes=[granular.shapes.create("tetrahedron")])
    out = TranslationalOrder().compute(AnalysisInput(st, None, 1.0, np.zeros((3, 3))))
    return {k: out[k] for k in ("T_literal", "T_literal_noise_floor", "bin_width_literal", "T_paper",
                                "T_paper_noise_floor", "bin_width_paper", "inradius")}


T_WINDOWS = ((1, 4), (2, 4), (2, 8))   # integration windows of T, in R_min
T_BINS = (15, 3.75)                     # bins per R_min (the analysis default: 60 on [0, 4 R_min])


def t_windows(folder: Path) -> list[str]:
    """T of every complete run in ``folder`` recomputed from its state for the windows of
    :data:`T_WINDOWS` and the bin widths of :data:`T_BINS`, with the ideal-gas noise floor;
    markdown table rows (mean ± std over the runs)."""
    import h5py

    import granular
    from granular.analyses.structure import (ideal_gas_abs_deviation, r_min_of, radial_distribution,
                                             translational_order)
    from granular.io.hdf5 import read_state

    vals = {}
    for h5 in sorted(folder.glob("*.h5")):
        with h5py.File(h5, "r") as f:
            if not f.attrs.get("complete", False):
                continue
        st = read_state(h5, shapes=[granular.shapes.create("tetrahedron")])
        rm = r_min_of(st)
        n, vol = st.n_grains, abs(np.linalg.det(st.cell))
        for per in T_BINS:
            hi = max(w[1] for w in T_WINDOWS) * rm
            bins = int(round(per * hi / rm))
            rdf = radial_distribution(st.fractional, st.cell, hi, bins)
            floor = ideal_gas_abs_deviation(rdf["r_edges"], n, vol)
            for lo, up in T_WINDOWS:
                vals.setdefault((lo, up, per), []).append(translational_order(rdf["r"], rdf["g"], lo * rm, up * rm))
                vals.setdefault((lo, up, per, "floor"), []).append(translational_order(rdf["r"], floor, lo * rm, up * rm))
    if not vals:
        return []
    f = lambda v: f"{np.mean(v):.3f} ± {np.std(v, ddof=1):.3f}" if len(v) > 1 else f"{v[0]:.3f}"  # noqa: E731
    rows = ["| window (inradii = the literal R_min) | " + " | ".join(f"T, bin R_min/{per:g}" for per in T_BINS)
            + " | " + " | ".join(f"noise floor, bin R_min/{per:g}" for per in T_BINS) + " |",
            "|---|" + "---|" * (2 * len(T_BINS))]
    for lo, up in T_WINDOWS:
        rows.append(f"| [{lo}, {up}] R_min | " + " | ".join(f(vals[lo, up, per]) for per in T_BINS) + " | "
                    + " | ".join(f(vals[lo, up, per, "floor"]) for per in T_BINS) + " |")
    rows.append("")
    rows.append(f"*{len(vals[T_WINDOWS[0] + (T_BINS[0],)])} runs of {folder.name}; the paper: 0.064 at N = 1600.*")
    return rows


def _shear_extras(d) -> dict:
    """G/p, the shear strain left where the path returns to τ = 0, and yield and contraction
    recomputed from the stored stages with the current detector (runs made by an earlier
    version keep comparable figures)."""
    from granular.protocols.shear import shear_events

    p = float(d.get("stages", {}).get("0", {}).get("pressure_ext", d["pressure_ext"]))  # the jam's
    tau = np.asarray(d["shear_stress"], dtype=float)
    eps = np.asarray(d["shear_strain"], dtype=float)
    out = {"residual_strain": float(eps[-1]) if eps.size and abs(tau[-1]) < 1e-12 * p else float("nan")}
    ev = shear_events(d)
    out.update({"yield_stress_ratio": ev["yield_stress_ratio"], "contraction_stress_ratio": ev["contraction_stress_ratio"],
                "nonaffine_event_stress_ratio": ev["nonaffine_event_stress_ratio"],
                "largest_ratio": ev["largest_rearrangement_stress_ratio"], "largest_size": ev["largest_rearrangement_ratio"],
                "G_over_p": ev["shear_modulus"] / p, "G_after_yield_over_p": ev["shear_modulus_after_yield"] / p})
    return out


def load(folder: Path) -> list[dict]:
    rows = list(csv.DictReader(open(folder / "summary.csv")))
    for r in rows:
        h5 = folder / r.get("file", "")
        r["_file"] = h5 if r.get("file") and h5.is_file() else None
        if r["_file"] is not None:
            from granular.io.hdf5 import read_run

            d = read_run(h5)  # once per run: T, shear figures and the jammed stage come from it
            r["_jammed"] = d.get("stages", {}).get("0", {})
            if r.get("translational-order.T") not in (None, ""):
                r.update(_t_readings(h5, d))
            if "shear_strain" in d and "volumetric_strain" in d:
                r.update(_shear_extras(d))
            r.setdefault("shear_steps", d.get("shear_steps"))
            for k in ("jamming_density", "jamming_density_error", "jamming_density_systematic",
                      "jamming_density_two_lowest", "jamming_density_quadratic", "jamming_density_power",
                      "shear_modulus", "yield_stress_ratio",
                      "yield_step", "contraction_stress_ratio", "contraction_step", "outcome"):
                if k in d and r.get(k) in (None, ""):
                    r[k] = d[k]
        # a stress ratio at the reversal of an oscillatory path is sin(π) times the amplitude,
        # ~1e-19, not a stress: print it as 0
        for k in ("yield_stress_ratio", "nonaffine_event_stress_ratio", "contraction_stress_ratio"):
            x = _num(r.get(k))
            if not math.isnan(x) and abs(x) < 1e-12:
                r[k] = 0.0
    return rows


def table(rows: list[dict]) -> str:
    keys = list(rows[0])
    params = keys[keys.index("name") + 1:keys.index("status")]  # the varied parameters
    cols = [c for c in COLUMNS if any(r.get(c[0]) not in (None, "") and not (isinstance(r.get(c[0]), float)
                                      and math.isnan(r[c[0]])) for r in rows)]
    # a ladder's summary holds its last stage: φ, Z, ⟨Z_ff⟩ and S2 at the lowest pressure
    ladder = any(c[0] == "jamming_density" for c in cols)
    names = [("φ (lowest p; Z, ⟨Z_ff⟩, S2 there too)" if ladder and c[0] == "density" else c[1]) for c in cols]
    head = "| " + " | ".join(params + names) + " |"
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
        return "—"
    return (f.format(m) + (" ± " + f.format(s) if np.isfinite(s) else "")) + f" (n = {n})"


def wall(rows):
    w = [_num(r.get("wall_time_s")) for r in rows]
    w = [x for x in w if np.isfinite(x)]
    return f"{sum(w):.0f} CPU-s (max {max(w):.0f} s)" if w else "—"


def _first(root: Path, folders, run: str):
    """The first of ``folders`` (largest N first) whose ``run`` file exists and is complete."""
    import h5py

    for f in folders:
        h5 = root / f / run
        if h5.is_file():
            with h5py.File(h5, "r") as fh:
                if fh.attrs.get("complete", False):
                    return f
    return None


def _amorphous_row(r: dict) -> bool:
    return (r.get("status") == "converged" and _num(r.get("density")) < 0.95
            and not _num(r.get("nematic.S2")) > 0.95)


def figures(root: Path, data: dict) -> list[str]:
    """Draw the figures with granular's plot functions; return markdown lines embedding them."""
    from granular.export.plot import plot_file, plot_sweep
    from granular.export.render import render_run

    FIGS.mkdir(exist_ok=True)
    md = []
    tets = ("paper_tetrahedra_1600", "paper_tetrahedra_400", "paper_tetrahedra")
    cubes = ("paper_cubes_1600", "paper_cubes_400", "paper_cubes_variable")
    octa = ("paper_octahedral_400", "paper_octahedral")
    jobs = [(tets, "seed-1.h5", "history", "tetrahedra_history.png",
             "{n} tetrahedra, variable cell, p = 1e-4 Y: residuals against wall time, and φ, p_int/p_ext and "
             "the enthalpy against iteration (cf. paper Fig. 1c, 1600 tetrahedra)"),
            (tets, "seed-1.h5", "angles", "tetrahedra_angles.png",
             "face-alignment angle distribution of {n} tetrahedra (variable cell); face–face below 1° (cf. Fig. 3)"),
            (tets, "seed-1.h5", "rdf", "tetrahedra_rdf.png",
             "g(r) of {n} tetrahedra, stored by the translational-order analysis, with the range T integrates "
             "over (cf. Fig. 2a)"),
            (("paper_tetrahedra_ladder_400", "paper_tetrahedra_ladder"), "seed-1.h5", "ladder", "tetrahedra_ladder.png",
             "pressure ladder of {n} tetrahedra, 1e-4 → 1e-6 Y: φ against mean contact depth, extrapolated to "
             "zero depth (φ_J)"),
            (cubes, "seed-1.h5", "angles", "cubes_angles.png", "face-alignment angles of {n} cubes (cf. Fig. 5b)"),
            (octa, "grains.0.shape.s-0.75__seed-1.h5", "angles", "octahedral_s075_angles.png",
             "face-alignment angles, {n} grains of the octahedral family at s = 0.75 (cf. Fig. 8a)"),
            (("paper_tetrahedra_oscillatory_shear",), "seed-2.h5", "shear", "tetrahedra_oscillatory_shear.png",
             "oscillatory shear of {n} tetrahedra (seed 2), Δτ_xy/p = 5e-3, one period: Lissajous curve, "
             "strains against pseudo-time, the grains' non-affine motion per step (cf. Fig. 4)"),
            (("paper_cubes_shear_ramp_1600", "paper_cubes_shear_ramp_400", "paper_cubes_shear_ramp"), "seed-1.h5",
             "shear", "cubes_shear_ramp.png",
             "shear ramp of {n} cubes to τ_xy/p = 0.05 and back (cf. Fig. 6, 1600 cubes)")]
    for folders, run, kind, png, caption in jobs:
        folder = _first(root, folders, run)
        if folder is None:
            md.append(f"* *{png}: not drawn — {run} is in none of {', '.join(folders)}.*")
            continue
        h5 = root / folder / run
        n = next((r.get("n_grains") for r in data.get(folder, []) if r.get("file") == run), "?")
        caption = caption.format(n=n)
        try:
            plot_file(h5, FIGS / png, kind)
        except Exception as exc:  # a figure that cannot be drawn is reported, not fatal
            md.append(f"* *{png}: not drawn — {exc}*")
            continue
        cmd = f"`granular plot {h5} {kind} --out docs/figures/{png}`"
        md += [f"![{caption}](figures/{png})", "", f"*{caption}.*  {cmd}", ""]
    for run, png, what in (("grains.0.shape.s-0.5__seed-1.h5", "octahedral_s05_clusters.png",
                            "s = 0.5 (cuboctahedra): isolated grains and dimers"),
                           ("grains.0.shape.s-0.75__seed-2.h5", "octahedral_s075_clusters.png",
                            "s = 0.75: one face–face cluster holds most grains and wraps the cell")):
        folder = _first(root, octa, run)
        if folder is None:
            continue
        h5 = root / folder / run
        render_run(h5, FIGS / png, color="cluster-size")
        md += [f"![face-face clusters, {what}](figures/{png})", "",
               f"*Jammed grains of the octahedral family, {what}; coloured by the size of the face–face "
               "cluster each belongs to (cf. Fig. 8b).*  "
               f"`granular render {h5} --color cluster-size --out docs/figures/{png}`", ""]
    for folder, ys, png, caption in (
            ("paper_octahedral_400", ("face-contacts.Z_ff", "density", "nematic.S2"), "octahedral_sweep.png",
             "⟨Z_ff⟩, φ(p = 1e-4 Y) and S2 against s for 400 grains (cf. Figs. 8b, 8c; 1600 grains there)"),
            ("paper_octahedral_ladder_200", ("jamming_density", "face-contacts.Z_ff"), "octahedral_phi_j.png",
             "jamming threshold φ_J (pressure ladder) against s for 200 grains, and ⟨Z_ff⟩ at the ladder's "
             "lowest pressure (cf. Fig. 7b)")):
        if folder not in data:
            continue
        plot_sweep(root / folder, x="grains.0.shape.s", ys=ys, out=FIGS / png, keep=_amorphous_row)
        md += [f"![{caption}](figures/{png})", "",
               f"*{caption}; grey dots are the runs, black the mean ± std over seeds; crystallized runs "
               "(φ or S2 > 0.95) are left out.*  "
               f"`granular.export.plot.plot_sweep(\"{root / folder}\", ys={ys!r}, keep=...)`", ""]
    return md


def _n(rows) -> str:
    ns = sorted({int(_num(r.get("n_grains"))) for r in rows if np.isfinite(_num(r.get("n_grains")))})
    return "/".join(str(n) for n in ns) if ns else "—"


def _shear_rows(rows, step) -> list[str]:
    """One line per seed: the jammed state, the yield by the one criterion (a strain jump above
    k/G, docs/physics.md), then the diagnostics (first and largest non-affine events, the onset
    of contraction) or how the path ended."""
    per = []
    for r in rows:
        st0 = r.get("_jammed", {})
        phi0, s20 = _num(st0.get("density")), _num(st0.get("nematic.S2"))
        head = f"seed {r['seed']} (φ = {phi0:.3f}" + (f", S2 = {s20:.2f}" if np.isfinite(s20) else "") + "): "
        y, c = _num(r.get("yield_stress_ratio")), _num(r.get("contraction_stress_ratio"))
        bits = [f"yield {y:.4g}" if np.isfinite(y) else "no yield"]
        diag = []
        first, big, size = (_num(r.get("nonaffine_event_stress_ratio")), _num(r.get("largest_ratio")),
                            _num(r.get("largest_size")))
        if np.isfinite(first):
            diag.append(f"first non-affine event {first:.4g}")
        if np.isfinite(big):
            diag.append(f"largest {big:.4g} ({size:.0f}× the median step)")
        if np.isfinite(c):
            diag.append(f"contraction from {c:.4g}")
        if diag:
            bits.append("diagnostics: " + ", ".join(diag))
        if r.get("outcome") != "completed":
            n = int(_num(r.get("shear_steps"))) if np.isfinite(_num(r.get("shear_steps"))) else 0
            bits.append(f"flowed at step {n} (τ/p = {step * n:.4g})" if n else str(r.get("outcome")))
        per.append(head + "; ".join(bits))
    return per


def comparison(data: dict) -> list[str]:
    get = lambda name: data.get(name, [])  # noqa: E731
    conv = lambda r: r.get("converged") in ("True", True)  # noqa: E731
    crystal = lambda r: _num(r.get("density")) > 0.95 or _num(r.get("nematic.S2")) > 0.95  # noqa: E731
    amorph = lambda r: conv(r) and not crystal(r)  # noqa: E731
    done = lambda r: r.get("outcome") == "completed"  # noqa: E731
    rows = []

    def add(quantity, paper, folder, value, with_wall=True):
        value = value if folder in data else "not run"
        rows.append((quantity, paper, value, _n(get(folder)) if folder in data else "—",
                     wall(get(folder)) if with_wall and folder in data else "—", folder))

    for f, span in (("paper_tetrahedra_ladder", "1e-4→1e-6"), ("paper_tetrahedra_ladder_400", "1e-4→1e-6"),
                    ("paper_tetrahedra_ladder_deep", "1e-4→1e-8"), ("paper_tetrahedra_ladder_deep_400", "1e-4→1e-8")):
        lad = get(f)
        m, s, n = stat(lad, "jamming_density", conv)
        fe = stat(lad, "jamming_density_error", conv)[0]
        sy = stat(lad, "jamming_density_systematic", conv)[0]
        free = stat(lad, "overlap-free-density.density_overlap_free", conv)
        value = ms(m, s, n) + (f"; stat (fit) ± {fe:.3f}" if n else "")
        if n and np.isfinite(sy):
            value += f"; sys (fit forms) ± {sy:.3f}"
        if free[2]:
            value += f"; overlap-free density at the lowest p {ms(*free)}"
        add(f"φ_J tetrahedra (ladder {span} Y; criterion: intercept of the line φ(δ̄) through the 3 lowest "
            "pressures; stat = its standard error, sys = half the spread of 4 fit forms)",
            "0.627 (N = 100–1600, 4 seeds each)", f, value)
    olad = get("paper_octahedral_ladder_200")
    for k, sv in enumerate(("0.0", "0.25", "0.5", "0.75", "1.0")):
        at = [r for r in olad if _num(r["grains.0.shape.s"]) == float(sv)]
        g = ms(*stat(at, "jamming_density", amorph))
        ncry = sum(1 for r in at if crystal(r))
        if ncry:
            g += f"; {ncry} crystallized (φ ≈ {stat([r for r in at if crystal(r)], 'density')[0]:.2f}, left out)"
        add(f"φ_J octahedral family s = {sv} (ladder)", "rises markedly near s ≈ 0.5 (Fig. 7b, N = 1600)" if k == 0 else "″",
            "paper_octahedral_ladder_200", g, with_wall=k == 0)
    for f in ("paper_tetrahedra", "paper_tetrahedra_400", "paper_tetrahedra_1600"):
        add("φ at p = 1e-4 Y, tetrahedra (not φ_J)", "— (φ_J is the zero-depth limit)",
            f, ms(*stat(get(f), "density", conv)))
    for f in ("paper_tetrahedra", "paper_tetrahedra_400", "paper_tetrahedra_1600"):
        add("T tetrahedra, literal reading (R_min = inradius; [1, 4] R_min; bin R_min/15)", "0.064 (N = 1600)", f,
            ms(*stat(get(f), "T_literal", conv)) + f"; noise floor {stat(get(f), 'T_literal_noise_floor', conv)[0]:.3f}",
            with_wall=False)
        add("T tetrahedra, paper-comparable reading (R_min = least centroid distance = 2 × inradius; "
            "[1, 4] R_min = [2, 8] inradii; bin R_min/15)", "0.064 (N = 1600)", f,
            ms(*stat(get(f), "T_paper", conv)) + f"; noise floor {stat(get(f), 'T_paper_noise_floor', conv)[0]:.3f}",
            with_wall=False)
    for f in ("paper_tetrahedra", "paper_tetrahedra_400", "paper_tetrahedra_1600"):
        add("⟨Z_ff⟩ tetrahedra, variable cell", "≈ 1.2 (N ≳ 400)", f,
            ms(*stat(get(f), "face-contacts.Z_ff", conv), "{:.2f}"), with_wall=False)
    for f in ("paper_tetrahedra_fixed_shape", "paper_tetrahedra_fixed_shape_400"):
        add("⟨Z_ff⟩ tetrahedra, fixed-shape cell", "≈ 1.2 (N ≳ 400; scattered at small N)", f,
            ms(*stat(get(f), "face-contacts.Z_ff", conv), "{:.2f}")
            + f"; mean τ_max/p = {stat(get(f), 'max_shear_ratio', conv)[0]:.3f}")
    for f in ("paper_cubes_variable", "paper_cubes_400", "paper_cubes_1600"):
        cub = get(f)
        ncry = sum(1 for r in cub if crystal(r))
        each = ", ".join(f"{_num(r.get('nematic.S2')):.2f}" for r in cub if amorph(r))
        iso = ""
        if cub:
            from granular.analyses.structure import isotropic_nematic_order

            iso = f"; random orientations: {isotropic_nematic_order(int(_num(cub[0]['n_grains']))):.2f}"
        add("S2 cubes (left out: crystallized, φ or S2 > 0.95)", "≈ 0.2 (N = 1600, 6 of 8); up to ≈ 0.75 at N = 400",
            f, ms(*stat(cub, "nematic.S2", amorph)) + (f" [{each}]" if each else "")
            + (f"; {ncry} of {len(cub)} crystallized" if cub else "") + iso)
        add("⟨Z_ff⟩ cubes", "≈ 2", f, ms(*stat(cub, "face-contacts.Z_ff", amorph), "{:.2f}"), with_wall=False)
    for f in ("paper_octahedral", "paper_octahedral_400", "paper_octahedral_1600"):
        octa = get(f)
        for k, (sv, paper) in enumerate((("0.0", "≈ 0.6"), ("0.25", "≈ 0.6"), ("0.5", "≈ 0.6"),
                                         ("0.75", "linear rise from ≈ 0.6 at s = 0.5 …"), ("1.0", "… to ≈ 2"))):
            at = [r for r in octa if _num(r["grains.0.shape.s"]) == float(sv)]
            g = ms(*stat(at, "face-contacts.Z_ff", amorph), "{:.2f}")
            ncry = sum(1 for r in at if crystal(r))
            if ncry:
                g += f"; {ncry} crystallized (left out)"
            add(f"⟨Z_ff⟩ octahedral family s = {sv}", paper, f, g, with_wall=k == 0)
    for f, step in (("paper_cubes_shear_ramp", 0.005), ("paper_cubes_shear_ramp_400", 0.0025),
                    ("paper_cubes_shear_ramp_1600", 0.0025)):
        per = _shear_rows(get(f), step)
        add(f"cube yield τ_xy/p (shear ramp, steps of {step}; criterion: the first step with −Δε/Δτ > 10/G, "
            "G the modulus of the path so far), per seed", "≈ 0.035 (N = 1600)", f,
            "; ".join(per) if per else "not run")
        rs = [f"seed {r['seed']}: {_num(r.get('residual_strain')):.2g}" for r in get(f) if done(r)]
        add("cube ε_xy left after the ramp back to τ = 0", "does not return (Fig. 6)", f,
            "; ".join(rs) if rs else "—", with_wall=False)
    osc = get("paper_tetrahedra_oscillatory_shear")
    add("tetrahedra G/p, oscillatory shear Δτ/p = 5e-3 (1 period, 16 steps)", "— (G of the variable cell > fixed cell)",
        "paper_tetrahedra_oscillatory_shear", ms(*stat(osc, "G_over_p", done), "{:.2f}"))
    add("tetrahedra: yield and ε_xy left after one period", "elastic (variable cell)",
        "paper_tetrahedra_oscillatory_shear",
        "; ".join(f"seed {r['seed']}: " + (f"yield at Δτ/p = {_num(r.get('yield_stress_ratio')):.2g}"
                                           if np.isfinite(_num(r.get("yield_stress_ratio"))) else "no yield")
                  + f", ε_xy left {_num(r.get('residual_strain')):.1e}" for r in osc if done(r)) or "—",
        with_wall=False)
    oscf = get("paper_tetrahedra_oscillatory_shear_fixed_cell")
    add("tetrahedra jammed in a fixed-shape cell: G/p, oscillatory shear Δτ/p = 2e-3", "below the variable cell's",
        "paper_tetrahedra_oscillatory_shear_fixed_cell",
        "; ".join(f"seed {r['seed']}: " + (f"{_num(r.get('G_over_p')):.2f}" if np.isfinite(_num(r.get("G_over_p")))
                                           else "—")
                  + (f" before yield, {_num(r.get('G_after_yield_over_p')):.2f} after"
                     if np.isfinite(_num(r.get("G_after_yield_over_p"))) else "") for r in oscf if done(r)) or "—")
    add("… its yield", "Δτ/p ≈ 5e-4, then contraction (Fig. 4a)", "paper_tetrahedra_oscillatory_shear_fixed_cell",
        "; ".join(f"seed {r['seed']}: " + (f"yield at Δτ/p = {_num(r.get('yield_stress_ratio')):.2g}"
                                           if np.isfinite(_num(r.get("yield_stress_ratio"))) else "no yield")
                  + f", ε_xy left {_num(r.get('residual_strain')):.1e}" for r in oscf if done(r)) or "—",
        with_wall=False)
    out = ["| quantity | paper | granular (mean ± seed std) | N | wall | regenerate |", "|---|---|---|---|---|---|"]
    for q, p, g, n, w, f in rows:
        cmd = (f"`granular sweep {_spec_path(f)} --out runs/{f} --workers 2`" if f in data
               else f"not run (`granular sweep {_spec_path(f)} --out runs/{f} --workers 2`)")
        out.append(f"| {q} | {p} | {g} | {n} | {w} | {cmd} |")
    return out


NOTES = """## Notes

* **What ran, and what did not.**  Tetrahedra at N = 100, 400 and 1600 (4 seeds each, the
  paper's sizes and seed count), cubes at 100, 400 and 1600 (4 seeds at 100 and 400; 8 at 1600, the paper's count),
  the octahedral family at N = 100 and 400 and, begun in session 5, at the paper's 1600 (its 8
  seeds: the finished points are in the table), jamming thresholds by
  pressure ladders at N = 100 and 400 (tetrahedra) and 200 (family), the shear paths at 100
  (tetrahedra, as in the paper's Fig. 4) and 100, 400 and 1600 cubes (the paper: 1600).  All on
  the 2-core development machine, two runs at a time, while other jobs ran.  At the paper's N,
  `examples/sweeps/paper_octahedral_1600.json` was begun (≈ 2–5 CPU-minutes a point; the sweep
  resumes the rest) and `paper_octahedral_ladder_1600.json` was begun in session 10 (seed 1 of
  s = 0 and 0.25; `granular sweep … --dry-run` estimates 12 CPU-hours for its 40 points).
  Residuals 1e-8 for hydrostatic runs, 1e-6 for shear steps; `convergence.max_wall_time_s`
  caps each run.
* **φ_J against φ at p = 1e-4 Y.** The overlap-volume potential is soft at p = 1e-4 Y
  (mean contact depth ≈ 6.5 % of R_min), so φ(p = 1e-4 Y) ≈ 0.79 lies far above φ_J; the
  paper's 0.627 is the threshold, compared here with the ladders' zero-depth intercept (three
  pressures 1e-4, 1e-5, 1e-6 Y; φ close to linear in the mean depth over them, see the ladder
  figure).  The seed spread is several times the fit errors.  N = 100 gives 0.641 ± 0.018
  (1.5 standard errors above 0.627), N = 400 gives 0.633 ± 0.007 (4 seeds; 1.6 standard errors
  above, 1 % high) — the paper's φ_J, reproduced within the seed spread.  These errors are
  statistical only.  Criterion for the systematic error, fixed before the deep ladders were
  run: half the spread of four fit forms over the same stages (the line in δ̄ quoted, the line
  through the two lowest pressures, a quadratic in δ̄, φ_J + a·p^b), `jamming_density_systematic`;
  and an independent reference, the overlap-free density of each state (docs/physics.md,
  "Jamming density"), which bounds the hard-grain density from below and needs no extrapolation.
* **φ_J and ⟨Z_ff⟩ against s.** 200-grain ladders (3 seeds): φ_J = 0.682 for the octahedron,
  0.707 and 0.703 for s = 0.25 and 0.5, then 0.76 and 0.75 for s = 0.75 and 1 — the paper's
  "marked increase near s ≈ 0.5" (Fig. 7b).  At p = 1e-4 Y and N = 400 (4 seeds), ⟨Z_ff⟩ is
  0.48–0.73 for s ≤ 0.5 (mean 0.58; paper ≈ 0.6) and rises for s > 0.5: 1.6–3.1 at s = 0.75
  (a fourth seed crystallized), 1.5–1.7 at s = 1 and 6.0 for one strongly ordered packing
  (S2 = 0.88) — the paper's rise toward ≈ 2.  Face–face clusters span the cell in every s > 0.5
  packing and in none below, and percolate (wrap) in two of the seven non-crystalline ones —
  the paper's cluster percolation for s > 0.5 (pictures below).  At the paper's N = 1600 (all 40
  points, seeds 1–8, every run converged): ⟨Z_ff⟩ = 0.54–0.64 for s ≤ 0.5 (means 0.58, 0.58,
  0.57), 1.46–1.84 at s = 0.75 (mean 1.62 ± 0.13 s.d.) and 1.74–1.95 at s = 1 (mean 1.86 ± 0.08;
  the cube: the same runs as `paper_cubes_1600` seeds 1–8, bit for bit) — the paper's plateau
  and rise toward ≈ 2 — with S2 = 0.12–0.18 for s ≤ 0.5 and 0.21–0.44 above; the largest
  face–face cluster holds at most 1 % of the grains for s ≤ 0.5 and up to 35 % above, and one
  packing of the 16 with s > 0.5 percolates (seed 4, s = 0.75; 2 of 7 did at N = 400), so the
  paper's percolation above s = 0.5 is seen at this N in one seed in sixteen.  In four of the eight
  s = 0.25 packings (seeds 3, 6, 7, 8) the iterative rattler removal with the fixed 7-contact
  threshold removes every grain — a k-core collapse, with 9.06–9.12 contacts per grain over all
  grains, the fewest of the family — so their non-rattler Z in `summary.csv` is 0; the other
  four keep 97.8–98.8 % of their grains, and no packing of another s loses more than 12 grains.
  The tables' Z counts all grains.  At this s the 7-contact core is marginal: whether it
  survives is decided seed by seed, as a k-core (k ≥ 3) tends to be either macroscopic or empty.  At N = 100 the s = 0.75
  packings all crystallized (a small-cell artefact, as the paper reports for 100 cubes) and are
  left out; one of the three s = 0.75 ladders at N = 200 did too.
* **Translational order T: two readings, the argument from the paper's text.**  Eq. (5)
  integrates |g − 1| from r_min to r_max = 4 R_min; "2 R_min is the minimum distance between
  the centroids of non-overlapping tetrahedra", and footnote 4 sets r_min = R_min.  Read
  literally (the *literal* reading, the analysis default), R_min is the inradius; but then no
  two centroids come closer than 2 R_min, g = 0 on [R_min, 2 R_min], and that empty shell alone
  adds (2 − 1)/(4 − 1) = 1/3: T ≥ 1/3 for any packing, which the paper's 0.058–0.064 cannot
  be.  The paper also says the fixed-cell RDF has extra "peaks in the range 1 ≲ r/R_min ≲ 2"
  (Fig. 2a): under the literal reading that range is empty, so there R_min must be the least
  centroid distance itself (2 × inradius), and [1, 2] R_min is the first coordination shell.
  Under that *paper-comparable* reading (`{"kind": "translational-order", "reading": "paper"}`;
  both are always reported, `T_literal` and `T_paper`) the window is [1, 4] R_min = [2, 8]
  inradii and starts at contact.  The bin width the paper used is not stated: each reading
  uses 60 bins on [0, 4 R_min] of its own R_min (width R_min/15), fixed before the data were
  looked at; the counting-noise floor (the ideal-gas expectation of |g − 1| integrated the same
  way) is reported beside each T, and the table below shows how T moves with the bin width.
* **Cell shape.** Tetrahedra jammed in a fixed-shape (cubic) cell give ⟨Z_ff⟩ = 1.17 ± 0.06 at
  N = 400 against 1.23 ± 0.02 in the variable cell, and carry a residual shear stress
  τ_max/p = 0.022 (0.058 at N = 100): the fixed cell's shear stress falls with N and ⟨Z_ff⟩ is
  insensitive to the cell shape for N ≳ 400, as the paper finds.
* **Cubes: more nematic order than the paper's.** At N = 1600, 8 seeds (the paper's count; none
  crystallized by the fixed rule): S2 = 0.297 ± 0.023 (standard error; seed s.d. 0.066, range
  0.21–0.44) against the paper's ≈ 0.2, 4.2 standard errors above it.  Random orientations give
  0.12 at this N (the estimator's finite-N floor, the same at the paper's N; the nematic analysis
  reports it as `S2_isotropic`), so granular's cubes are somewhat more ordered.  The systematic
  error is the optimizer path (below: ±0.2 across step caps at N = 400, not measured at 1600).  S2
  depends on the path of the minimization, not only on the seed: three 400-cube seeds give
  S2 = 0.26, 0.39, 0.44 with the default step caps (`limits.strain`, `displacement`,
  `rotation`), 0.47, 0.30, 0.86 with the caps ×4 and 0.60, 0.69, 0.37 with the caps ×¼ — no
  trend, a path-to-path spread of ±0.2 at this N (`python benchmarks/cube_order_vs_step_caps.py`,
  ≈ 10 CPU-minutes).  So a different
  optimizer path (the paper does not describe step caps) can plausibly account for the paper's
  lower S2; it is not resolved here.  ⟨Z_ff⟩ = 1.86 ± 0.03 at N = 1600 (standard error; s.d. 0.08; paper ≈ 2).  At N = 100
  two of three seeds crystallized (left out), as the paper found for small cube systems.
* **Yield under shear: one criterion, fixed in advance.**  A step yields when its compliance
  −Δε/Δτ exceeds k/G, G the elastic modulus of the path so far (the median step modulus of the
  steps before it) and k = 10 — above the worst elastic-step scatter seen (4.4×) times a
  softening of 2× along the path; tested on constructed elastic and plastic paths
  (docs/physics.md, "Shear paths and yield").  It is applied unchanged to every shear run
  (recomputed from the stored stages by `granular.protocols.shear.shear_events`, also for files
  written before it).  The non-affine events of the grains (the first above 5× its path median,
  and the largest) and the onset of contraction are diagnostics reported after it, not yields.
  The runs of the December sitting (the section "Issue #14" of docs/results.md) use it; the
  earlier account of the 1600-cube ramps — the built-in detector and the contraction onset both
  at τ/p = 0.0075, the "largest rearrangement" at 0.0375 and 0.0225 matched to the paper's 0.035
  after the fact — is superseded; those runs were not repeated here (23 CPU-minutes each).
"""


def partial(root: Path) -> list[str]:
    """The comparison rows and per-run tables of the sweep folders under ``root`` only (a
    section for the rows a sitting reran; the full page needs every folder)."""
    data = {name: load(root / name) for name in SWEEPS if (root / name / "summary.csv").is_file()}
    rows = [ln for ln in comparison(data) if "| not run (`granular sweep" not in ln and "| not run |" not in ln]
    out = [*rows, ""]
    for name, r in data.items():
        out += [f"#### `{name}` — {SWEEPS[name]}", "", f"`granular sweep {_spec_path(name)} --out {root / name} "
                "--workers 2`", "", table(r), ""]
    return out


def main(argv):
    root = Path(argv[0]) if argv else Path("runs")
    data = {name: load(root / name) for name in SWEEPS if (root / name / "summary.csv").is_file()}
    out = ["# Results: the paper's results with granular", "",
           f"Generated by `python docs/gen_results.py {root}` from the sweep folders `paper_*` under it",
           "(one per `examples/sweeps/paper_*.json`, each sweeping seeds of a run spec in `examples/paper/`).",
           "Variable cell unless said, φ0 = 0.001, p = 1e-4 Y; N is the number of grains per run, "
           "wall the CPU seconds summed over the sweep's runs (one core each) and the longest run.", "",
           "## Paper against granular", "", *comparison(data), "",
           "Missing sweeps: " + (", ".join(n for n in SWEEPS if n not in data) or "none") + ".", "",
           NOTES, "### T of 1600 tetrahedra by integration window and bin width", "",
           *t_windows(root / "paper_tetrahedra_1600"), "",
           "## Figures", "", *figures(root, data), "## Per-run tables", ""]
    for name, rows in data.items():
        out += [f"### `{name}` — {SWEEPS[name]}", "", f"`granular sweep {_spec_path(name)} --out {root / name} "
                "--workers 2`", "", table(rows), ""]
    from granular.io.atomic import atomic_write_text

    atomic_write_text(HERE / "results.md", "\n".join(out))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--partial"]:   # print the rows of the folders present (no page written)
        print("\n".join(partial(Path(sys.argv[2]))))
    else:
        main(sys.argv[1:])
