"""``granular sweep SWEEP.json --out DIR``: the command line of sweeps.

``register(subparsers)`` adds the ``sweep`` command to granular's CLI.  This
module imports nothing heavy: Dask loads inside the handler, and only when
there are points to run.

Exit codes: 0 every point converged (with ``--only``, every selected point; with
``--dry-run``, the sweep is valid); 1 some point did not converge or failed; 2 bad input (spec, folder,
arguments, an unreachable scheduler).
"""
from __future__ import annotations

import json
import math
import os
import sys

HELP = "run an ensemble of run specs on Dask (one HDF5 file per point, a summary table)"


def register(sub) -> None:
    """Add the ``sweep`` subcommand to granular's subparsers."""
    s = sub.add_parser("sweep", help=HELP, description=HELP + ". Re-running skips the points done "
                       "and resumes the unfinished ones.")
    s.add_argument("spec", metavar="SWEEP.json", help="sweep spec: a base run spec and the axes to vary")
    s.add_argument("--out", required=True, metavar="DIR", help="folder for DIR/<point>.h5 and DIR/summary.csv")
    s.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster (e.g. tcp://host:8786 or one from dask-jobqueue) "
                        "instead of a LocalCluster")
    s.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: one per core, single-threaded)")
    s.add_argument("--retries", type=int, metavar="K", help="times Dask retries a point that raised "
                   "(default: the spec's 'retries', 2)")
    s.add_argument("--only", action="append", metavar="PARAM=VALUE[,VALUE…]", default=[],
                   help="run only the points whose varied parameter PARAM (a dotted path of the "
                        "sweep's axes, e.g. seed or grains.0.shape.s) has one of these values (JSON); "
                        "repeat for several parameters (all must match); the summary still lists "
                        "every point")
    s.add_argument("--dry-run", action="store_true", help="list the points, what would run and an "
                   "estimated cost; run nothing")
    s.add_argument("--summary-only", action="store_true",
                   help="rebuild DIR/summary.csv from the files; run nothing")
    s.add_argument("--json", action="store_true", help="print the result as one JSON line (last line)")
    s.add_argument("--quiet", action="store_true", help="no progress display")
    s.set_defaults(func=cmd_sweep)


def _clean(v):
    from ..cli import _clean as clean  # one JSON-safe conversion for every command

    return clean(v)


def _records(table) -> list[dict]:
    if hasattr(table, "to_dict"):
        import pandas as pd

        rows = table.astype(object).where(pd.notna(table), None).to_dict(orient="records")
    else:
        rows = list(table)
    return [{k: _clean(v) for k, v in r.items()} for r in rows]


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover
        return os.cpu_count() or 1


def _fmt(v, spec=".6g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


def _print_rows(rows, columns):
    widths = {c: max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns}
    print("  ".join(c.ljust(widths[c]) for c in columns))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(widths[c]) for c in columns))


def parse_only(items) -> dict:
    """``["seed=1,2", "grains.0.shape.s=0.5"]`` → ``{"seed": [1, 2], "grains.0.shape.s": [0.5]}``;
    each value is read as JSON (a bare word as a string)."""
    only: dict = {}
    for item in items or []:
        key, sep, vals = item.partition("=")
        key = key.strip()
        if not sep or not key or not vals.strip():
            raise ValueError(f"--only {item!r}: expected PARAM=VALUE[,VALUE…], e.g. seed=1")
        only.setdefault(key, []).extend(_values(vals, item))
    return only


def _values(text: str, item: str) -> list:
    """Comma-separated values, each JSON (so a list or an object may hold commas) or else a bare
    word up to the next comma."""
    dec = json.JSONDecoder()
    values, i, n = [], 0, len(text)
    while True:
        while i < n and text[i].isspace():
            i += 1
        try:
            v, j = dec.raw_decode(text, i)
            while j < n and text[j].isspace():
                j += 1
            if j < n and text[j] != ",":
                raise ValueError
        except ValueError:
            j = text.find(",", i)
            j = n if j < 0 else j
            v = text[i:j].strip()
            if not v:
                raise ValueError(f"--only {item!r}: an empty value") from None
        values.append(v)
        if j >= n:
            return values
        i = j + 1


def cmd_sweep(args) -> int:
    from . import run as sweep_run
    from .spec import load_sweep

    if args.workers is not None and args.workers < 1:
        raise ValueError("--workers: must be at least 1")
    if args.retries is not None and args.retries < 0:
        raise ValueError("--retries: must be at least 0")
    if args.scheduler and args.workers:
        raise ValueError("--workers: sizes a LocalCluster; with --scheduler the cluster is yours to size")
    _, points = load_sweep(args.spec)
    only = parse_only(args.only)
    chosen = {p.name for p in sweep_run.select(points, only)}

    if args.dry_run:
        rows = sweep_run.plan(args.spec, args.out, only=only)
        todo = [r for r in rows if r["action"] not in ("skip", "not selected")]
        cpu = sum(r["estimated_s"] for r in todo)
        workers = args.workers or (None if args.scheduler else _cpu_count())
        c = sweep_run.COST_PER_GRAIN_S
        note = (f"estimate = grains × {c['polyhedron']} s per polyhedral grain, {c['sphere']} s per "
                "sphere × (N/100)^0.3 × stages (a shear step 0.2 of the jam) — CPU seconds on one "
                "core; an order of magnitude: pressure, tolerance and seed move it by ×2–3")
        if args.json:
            print(json.dumps({"points": [{k: _clean(v) for k, v in r.items()} for r in rows],
                              "selected": len(chosen), "to_run": len(todo), "estimated_cpu_s": cpu, "workers": workers,
                              "estimated_wall_s": cpu / workers if workers else None, "note": note}))
            return 0
        cols = ["point", "name", *sweep_run.varied(points), "n_grains", "status", "action", "estimated_s"]
        _print_rows(rows, cols)
        wall = f", ≈ {cpu / workers:.3g} s on {workers} workers" if workers else ""
        n_done = sum(r["action"] == "skip" for r in rows)
        n_out = sum(r["action"] == "not selected" for r in rows)
        print(f"{len(rows)} points, {len(todo)} to run ({n_done} done"
              + (f", {n_out} not selected" if n_out else "") + f"): estimated {cpu:.3g} CPU-s{wall}")
        print(note)
        return 0

    if args.summary_only:
        table = sweep_run.summary_table(args.spec, args.out)
    else:
        try:
            table = sweep_run.sweep(args.spec, args.out, scheduler=args.scheduler, workers=args.workers,
                                    retries=args.retries, progress=not args.quiet, only=only)
        except OSError as exc:  # e.g. the scheduler cannot be reached
            raise OSError(f"sweep: {exc}") from None
    rows = _records(table)
    attrs = dict(getattr(table, "attrs", {}) or {})
    n_ok = sum(r["status"] == "converged" for r in rows)
    # the exit code judges the points asked for: all of them, or those --only selects
    n_asked = sum(r["name"] in chosen for r in rows)
    n_ok_asked = sum(r["status"] == "converged" and r["name"] in chosen for r in rows)
    out_csv = os.path.join(args.out, "summary.csv")
    if args.json:
        print(json.dumps({"points": rows, "converged": n_ok, "total": len(rows), "selected": n_asked,
                          "selected_converged": n_ok_asked,
                          **{k: attrs.get(k) for k in ("ran", "resumed", "skipped", "failed")},
                          "summary": out_csv}, default=str))
    else:
        cols = ["point", "name", *sweep_run.varied(points), "status", "density", "pressure_ratio", "iterations",
                "wall_time_s"]
        _print_rows(rows, [c for c in cols if any(c in r for r in rows)])
        ran = len(attrs.get("ran", [])) + len(attrs.get("resumed", []))
        extra = (f"; this call ran {ran}, resumed {len(attrs.get('resumed', []))}, skipped "
                 f"{len(attrs.get('skipped', []))}" if attrs else "")
        sel = f" ({n_ok_asked}/{n_asked} of those selected)" if n_asked < len(rows) else ""
        print(f"{n_ok}/{len(rows)} points converged{sel}{extra} → {out_csv}")
        for name, msg in (attrs.get("failed") or {}).items():
            print(f"granular: point {name} failed: {msg}", file=sys.stderr)
    return 0 if n_ok_asked == n_asked else 1
