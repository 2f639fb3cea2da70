"""Error against run time (work–precision) of every optimizer on three scenes.

Scenes (all at p = 1e-4 from the same seeded dilute start, φ0 = 0.001, seed 1,
variable cell, hydrostatic):

* ``spheres``    1600 bidisperse harmonic spheres, d = 1.0 / 1.4, 50:50
* ``tetrahedra`` 400 tetrahedra, overlap-volume potential, Y = 1
* ``cubes``      400 cubes, overlap-volume potential, Y = 1

Settings: preconditioned L-BFGS (memory 10 = the default; 5 and 20 on the
spheres), L-BFGS without preconditioning, FIRE 2.0, scipy L-BFGS-B.  Every run
records its history at every iteration (``output.history_interval = 1``) with
tolerance 1e-10 on force, torque and cell stress and a wall-time limit.  The
reference of each scene is the default optimizer converged to 1e-11; as the
convergence test reads the tolerances and nothing else does, the default run
at 1e-10 is the same trajectory as the reference, cut where it first passes
1e-10 (``lbfgs-m10`` is derived from ``ref`` unless ``--no-derive``).

Each run is a separate subprocess (``--worker``) that first warms numba's
kernels on a tiny copy of its scene, so JIT loading is outside the timings.
Results are cached in ``runs/granular_evt/<scene>__<setting>.json``; a rerun
only runs what is missing (``--force`` reruns), ``--replot`` only rewrites the
tables and the figure.

Usage::

    python benchmarks/error_vs_time.py [--scenes spheres tetrahedra cubes] [--time-limit S]
        [--settings lbfgs-m10 fire ...] [--replot] [--md docs/error_vs_time_tables.md]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(__file__).resolve().parents[1] / "runs" / "granular_evt"  # ignored by git
FIGURE = ROOT / "docs" / "error_vs_time.png"
PRESSURE = 1e-4
TOL = 1e-10
REF_TOL = 1e-11
LEVELS = (1e-6, 1e-8, 1e-10)

SCENES = {
    "spheres": {
        "title": "1600 bidisperse spheres (harmonic)",
        "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 800},
                   {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 800}],
        "potential": {"kind": "harmonic", "epsilon": 1.0},
        "warm": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 16},
                 {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 16}],
    },
    "tetrahedra": {
        "title": "400 tetrahedra (overlap volume)",
        "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 400}],
        "potential": {"kind": "overlap-volume", "modulus": 1.0},
        "warm": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 16}],
    },
    "cubes": {
        "title": "400 cubes (overlap volume)",
        "grains": [{"shape": {"kind": "cube", "volume": 1.0}, "count": 400}],
        "potential": {"kind": "overlap-volume", "modulus": 1.0},
        "warm": [{"shape": {"kind": "cube", "volume": 1.0}, "count": 16}],
    },
}

# label -> optimizer entry; in priority order
SETTINGS = {
    "lbfgs-m10": {"kind": "lbfgs", "memory": 10},
    "lbfgs-noprec": {"kind": "lbfgs", "memory": 10, "precondition": False},
    "fire": {"kind": "fire"},
    "scipy-lbfgsb": {"kind": "scipy-lbfgsb"},
    "lbfgs-m5": {"kind": "lbfgs", "memory": 5},
    "lbfgs-m20": {"kind": "lbfgs", "memory": 20},
}
DEFAULT_SETTINGS = {
    "spheres": list(SETTINGS),
    "tetrahedra": ["lbfgs-m10", "lbfgs-noprec", "fire", "scipy-lbfgsb"],
    "cubes": ["lbfgs-m10", "lbfgs-noprec", "fire", "scipy-lbfgsb"],
}
REF = {"kind": "lbfgs"}  # the default optimizer (memory 10, preconditioned)


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def make_spec(scene: str, optimizer: dict, tol: float, time_limit: float | None,
              grains=None, max_iterations: int = 10_000_000) -> dict:
    sc = SCENES[scene]
    conv = {"force": tol, "stress": tol, "max_iterations": max_iterations}
    if time_limit is not None:
        conv["max_wall_time_s"] = float(time_limit)
    return {
        "seed": 1,
        "grains": grains or sc["grains"],
        "potential": sc["potential"],
        "cell": {"kind": "variable"},
        "stress": {"pressure": PRESSURE},
        "initial": {"kind": "random", "density": 0.001},
        "protocol": {"kind": "hydrostatic"},
        "optimizer": optimizer,
        "convergence": conv,
        "output": {"history_interval": 1},
    }


def cache_path(scene: str, label: str) -> Path:
    return CACHE / f"{scene}__{label}.json"


# ----------------------------------------------------------------------------- worker
def _jsonable(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else repr(v)
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def worker(scene: str, label: str, time_limit: float) -> int:
    import granular

    if label == "ref":
        optimizer, tol, limit = REF, REF_TOL, time_limit
    else:
        optimizer, tol, limit = SETTINGS[label], TOL, time_limit
    spec = make_spec(scene, optimizer, tol, limit)
    rec = {"scene": scene, "label": label, "spec": spec, "nproc": os.cpu_count(), "cpu": cpu_model(),
           "python": sys.version.split()[0], "load_before": os.getloadavg()}
    # warm numba (cache load / compile) on a tiny copy of the scene, outside the timed run
    t = time.perf_counter()
    try:
        granular.run(make_spec(scene, optimizer, 1e-3, 20.0, grains=SCENES[scene]["warm"], max_iterations=20))
    except Exception:  # noqa: BLE001 - the warm-up is only a warm-up
        pass
    rec["warmup_s"] = time.perf_counter() - t
    t = time.perf_counter()
    c = time.process_time()
    try:
        res = granular.run(spec)
        rec["history"] = {k: _jsonable(np.asarray(v)) for k, v in res.history.items()}
        rec["summary"] = _jsonable(res.summary)
        rec["error"] = None
    except Exception as exc:  # noqa: BLE001 - a crash is a result here
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc()
    rec["wall_s"] = time.perf_counter() - t
    rec["cpu_s"] = time.process_time() - c
    rec["load_after"] = os.getloadavg()
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = cache_path(scene, label).with_suffix(".tmp")
    tmp.write_text(json.dumps(rec))
    tmp.replace(cache_path(scene, label))
    s = rec.get("summary", {})
    print(json.dumps({"scene": scene, "label": label, "wall_s": round(rec["wall_s"], 1),
                      "outcome": s.get("outcome"), "message": s.get("message"), "error": rec["error"],
                      "load": rec["load_after"]}), flush=True)
    return 0


# ----------------------------------------------------------------------------- analysis
def load(scene: str, label: str) -> dict | None:
    p = cache_path(scene, label)
    return json.loads(p.read_text()) if p.exists() else None


def _arr(h, k):
    return np.array([float(x) for x in h[k]], dtype=float)


def curves(rec: dict) -> dict:
    h = rec["history"]
    force, torque, stress = _arr(h, "force"), _arr(h, "torque"), _arr(h, "stress")
    err = np.nanmax(np.vstack([force, torque, stress]), axis=0)
    return {"t": _arr(h, "wall_time_s"), "ev": _arr(h, "evaluations"), "it": _arr(h, "iteration"),
            "err": err, "force": force, "torque": torque, "stress": stress,
            "phi": _arr(h, "density"), "p_err": np.abs(_arr(h, "pressure_ratio") - 1.0),
            "shear": _arr(h, "max_shear_ratio")}


def derive_default(ref: dict) -> dict:
    """The default run at tolerance 1e-10: the reference trajectory, cut at the first 1e-10 pass."""
    rec = json.loads(json.dumps(ref))
    c = curves(ref)
    ok = (c["force"] <= TOL) & (c["torque"] <= TOL) & (c["stress"] <= TOL)
    rec["label"] = "lbfgs-m10"
    rec["derived_from_ref"] = True
    if ok.any():
        n = int(np.argmax(ok)) + 1
        rec["history"] = {k: v[:n] for k, v in ref["history"].items()}
        rec["summary"] = dict(ref["summary"], converged=True, outcome="completed",
                              message="converged (reference trajectory cut at 1e-10)")
    return rec


def get(scene: str, label: str, derive: bool = True) -> dict | None:
    rec = load(scene, label)
    if rec is None and label == "lbfgs-m10" and derive:
        ref = load(scene, "ref")
        if ref is not None and ref.get("error") is None:
            rec = derive_default(ref)
    return rec


def _fmt_t(x):
    return "—" if x is None else f"{x:.1f}"


def _fmt_e(x):
    if x is None or not math.isfinite(x):
        return "nan" if x is not None else "—"
    return f"{x:.1e}"


def describe(rec: dict) -> str:
    if rec.get("error"):
        return "crash: " + rec["error"].splitlines()[0][:120]
    s = rec.get("summary", {})
    if s.get("converged"):
        return "converged"
    return (s.get("message") or s.get("outcome") or "?").replace("|", "/")


def scene_rows(scene: str, labels: list[str], derive: bool = True):
    ref = load(scene, "ref")
    phi_ref = None
    if ref is not None and ref.get("error") is None and len(ref["history"]["density"]):
        phi_ref = curves(ref)["phi"][-1]
    rows = []
    for label in labels:
        rec = get(scene, label, derive)
        if rec is None:
            continue
        row = {"label": label, "optimizer": rec["spec"]["optimizer"], "status": describe(rec),
               "load": rec.get("load_after"), "derived": rec.get("derived_from_ref", False)}
        if rec.get("error") is None and len(rec["history"]["iteration"]):
            c = curves(rec)
            for lv in LEVELS:
                idx = np.nonzero(c["err"] <= lv)[0]
                row[lv] = (float(c["t"][idx[0]]), int(c["ev"][idx[0]])) if len(idx) else None
                if lv == LEVELS[0]:
                    row["self6"] = abs(float(c["phi"][idx[0]] - c["phi"][-1])) if len(idx) else None
            row.update(final_err=float(c["err"][-1]), phi=float(c["phi"][-1]), t_end=float(c["t"][-1]),
                       ev_end=int(c["ev"][-1]), it_end=int(c["it"][-1]), p_err=float(c["p_err"][-1]),
                       shear=float(c["shear"][-1]), force=float(c["force"][-1]),
                       torque=float(c["torque"][-1]), stress=float(c["stress"][-1]),
                       dphi_ref=None if phi_ref is None else abs(float(c["phi"][-1]) - phi_ref),
                       nan=bool(np.isnan(c["err"]).any() or np.isnan(c["phi"]).any()))
        rows.append(row)
    return rows, ref, phi_ref


def markdown(scenes: list[str], settings: dict, derive: bool = True) -> str:
    out = []
    for scene in scenes:
        rows, ref, phi_ref = scene_rows(scene, settings[scene], derive)
        out.append(f"### {SCENES[scene]['title']}\n")
        if ref is not None and ref.get("error") is None:
            rc = curves(ref)
            out.append(f"Reference (`lbfgs`, tolerance {REF_TOL:g}): φ_ref = {phi_ref:.10f}, final "
                       f"max(force, torque, stress) = {rc['err'][-1]:.1e} after {rc['t'][-1]:.1f} s, "
                       f"{int(rc['ev'][-1])} evaluations ({describe(ref)}).\n")
        out.append("Time [s] / evaluations to first reach max(force, torque, stress) ≤ level "
                   "(— never), and the final state:\n")
        out.append("| setting | optimizer | ≤1e-6 | ≤1e-8 | ≤1e-10 | final error | final φ | "
                   "\\|φ − φ_ref\\| | \\|φ(1e-6) − φ_final\\| | run end [s] / evals | outcome |")
        out.append("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            opt = json.dumps({k: v for k, v in r["optimizer"].items() if k in ("kind", "memory", "precondition")
                              and not (k == "precondition" and v)}).replace('"', "")
            cells = [r["label"] + (" ¹" if r["derived"] else ""), f"`{opt}`"]
            if "final_err" not in r:
                cells += ["—"] * 8 + [r["status"]]
            else:
                for lv in LEVELS:
                    v = r.get(lv)
                    cells.append("—" if v is None else f"{v[0]:.1f} / {v[1]}")
                cells += [_fmt_e(r["final_err"]), f"{r['phi']:.8f}", _fmt_e(r["dphi_ref"]), _fmt_e(r.get("self6")),
                          f"{r['t_end']:.1f} / {r['ev_end']}", r["status"] + (" (NaN seen)" if r["nan"] else "")]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
        out.append("Final residuals: force, torque, stress (relative net-stress residual), "
                   "\\|p_int/p − 1\\|, τ_max/p; load average (1 min) at the end of the run:\n")
        out.append("| setting | force | torque | stress | \\|p_int/p − 1\\| | τ_max/p | load |")
        out.append("|---|---|---|---|---|---|---|")
        for r in rows:
            if "final_err" not in r:
                continue
            load = r["load"][0] if r["load"] else float("nan")
            out.append(f"| {r['label']} | {_fmt_e(r['force'])} | {_fmt_e(r['torque'])} | "
                       f"{_fmt_e(r['stress'])} | {_fmt_e(r['p_err'])} | {_fmt_e(r['shear'])} | {load:.2f} |")
        out.append("")
        firsts = []
        for lv in LEVELS:
            best = [(r[lv][0], r["label"]) for r in rows if r.get(lv)]
            firsts.append(f"{lv:g}: " + (f"**{min(best)[1]}** ({min(best)[0]:.1f} s)" if best else "none"))
        out.append("First to reach — " + "; ".join(firsts) + ".\n")
    if derive:
        out.append("¹ derived from the reference run: the same trajectory (the convergence test is the "
                   "only reader of the tolerances), cut at its first 1e-10 pass.\n")
    return "\n".join(out)


def plot(scenes: list[str], settings: dict, path: Path, derive: bool = True) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"lbfgs-m10": "C0", "lbfgs-noprec": "C1", "fire": "C2", "scipy-lbfgsb": "C3",
              "lbfgs-m5": "C4", "lbfgs-m20": "C5"}
    fig, axes = plt.subplots(2, len(scenes), figsize=(5.2 * len(scenes), 8.0), squeeze=False)
    for j, scene in enumerate(scenes):
        ref = load(scene, "ref")
        phi_ref = curves(ref)["phi"][-1] if ref and ref.get("error") is None else None
        ax, axp = axes[0, j], axes[1, j]
        for label in settings[scene]:
            rec = get(scene, label, derive)
            if rec is None or rec.get("error") or not len(rec["history"]["iteration"]):
                continue
            c = curves(rec)
            t = np.maximum(c["t"], 1e-2)
            kw = dict(color=colors.get(label), lw=1.2, label=label)
            ax.loglog(t, c["err"], **kw)
            if phi_ref is not None:
                axp.loglog(t, np.maximum(np.abs(c["phi"] - phi_ref), 1e-16), **kw)
            axp.loglog(t, np.maximum(np.abs(c["phi"] - c["phi"][-1]), 1e-16), color=colors.get(label),
                       lw=0.8, ls=":")
        for lv in LEVELS:
            ax.axhline(lv, color="0.8", lw=0.6, zorder=0)
        ax.set_title(SCENES[scene]["title"], fontsize=10)
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel("max(force, torque, stress) residual")
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=8)
        axp.set_xlabel("wall time [s]")
        axp.set_ylabel("|φ − φ_ref| (solid), |φ − φ_final| (dotted)")
        axp.set_ylim(1e-16, 1)
        axp.grid(True, which="major", alpha=0.3)
    fig.suptitle(f"granular: error against wall time, p = {PRESSURE:g}, φ0 = 0.001, seed 1 "
                 f"({os.cpu_count()} cores, {cpu_model()})", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--settings", nargs="+", default=None, choices=list(SETTINGS) + ["ref"],
                    help="run only these settings (default: all of each scene's list)")
    ap.add_argument("--time-limit", type=float, default=300.0, help="wall-time limit per run [s]")
    ap.add_argument("--ref-time-limit", type=float, default=None, help="for the reference (default: 2 × --time-limit)")
    ap.add_argument("--replot", action="store_true", help="only rewrite the tables and the figure")
    ap.add_argument("--force", action="store_true", help="rerun cached runs")
    ap.add_argument("--no-derive", action="store_true", help="run lbfgs-m10 itself instead of cutting the reference")
    ap.add_argument("--figure", type=Path, default=FIGURE)
    ap.add_argument("--md", type=Path, default=None, help="also write the tables to this file")
    ap.add_argument("--worker", nargs=2, metavar=("SCENE", "SETTING"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker[0], args.worker[1], args.time_limit)
    derive = not args.no_derive
    settings = {s: list(DEFAULT_SETTINGS[s]) for s in args.scenes}
    if not args.replot:
        for scene in args.scenes:
            todo = ["ref"] + settings[scene]
            if args.settings:
                todo = [s for s in todo if s in args.settings]
            for label in todo:
                if label == "lbfgs-m10" and derive:
                    continue
                if cache_path(scene, label).exists() and not args.force:
                    continue
                limit = (args.ref_time_limit or 2 * args.time_limit) if label == "ref" else args.time_limit
                cmd = [sys.executable, __file__, "--worker", scene, label, "--time-limit", str(limit)]
                print(f"# {scene} {label}: limit {limit:g} s, load {os.getloadavg()}", flush=True)
                try:
                    p = subprocess.run(cmd, timeout=limit + 240)
                    if p.returncode != 0 and not cache_path(scene, label).exists():
                        CACHE.mkdir(parents=True, exist_ok=True)
                        cache_path(scene, label).write_text(json.dumps(
                            {"scene": scene, "label": label, "spec": make_spec(scene, SETTINGS.get(label, REF),
                                                                               TOL, limit),
                             "error": f"worker exited with status {p.returncode}"}))
                except subprocess.TimeoutExpired:
                    print(f"# {scene} {label}: worker killed after {limit + 240:g} s", flush=True)
    text = markdown(args.scenes, settings, derive)
    print(text)
    if args.md:
        args.md.write_text(text)
    try:
        plot(args.scenes, settings, args.figure, derive)
        print(f"# figure: {args.figure}")
    except ImportError:
        print("# matplotlib missing: no figure (pip install matplotlib)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
