"""The pre-registered ensemble test of the contacts preconditioner (docs/performance.md).

Reads the ``summary.csv`` of sweep folders made by ``examples/sweeps/precon_*_400.json`` (one
run per seed and ``optimizer.precondition``) and applies the criterion written down before the
runs:

* left out: unconverged runs and crystallized ones (φ or S2 > 0.95), counted;
* for each observable (φ, Z of the non-rattlers, ⟨Z_ff⟩, S2 where measured) the difference of
  the means is "unchanged" when it is at most one sample s.d. of the diagonal runs **and**
  Welch's |t| < 2;
* the cost: iterations, evaluations and the run's wall time (one thread per run), medians.

Usage::

    python benchmarks/precon_ensemble.py DIR [DIR ...]     # one folder per shape

Prints a markdown table per folder and a verdict line.
"""
from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np

OBSERVABLES = (("density", "φ"), ("contacts.contact_number_nonrattler", "Z (non-rattlers)"),
               ("face-contacts.Z_ff", "⟨Z_ff⟩"), ("nematic.S2", "S2"))
COSTS = (("iterations", "iterations"), ("evaluations", "evaluations"), ("wall_time_s", "wall s"))
ARMS = ("diagonal", "contacts")


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _kept(r: dict) -> bool:
    return (r.get("status") == "converged" and not _num(r.get("density")) > 0.95
            and not _num(r.get("nematic.S2")) > 0.95)


def welch(a: np.ndarray, b: np.ndarray) -> float:
    """Welch's t of mean(b) - mean(a)."""
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    return (b.mean() - a.mean()) / se if se > 0 else math.inf


def analyse(folder: Path) -> tuple[list[str], bool]:
    rows = list(csv.DictReader(open(folder / "summary.csv")))
    arms = {arm: [r for r in rows if r.get("optimizer.precondition") == arm] for arm in ARMS}
    kept = {arm: [r for r in arms[arm] if _kept(r)] for arm in ARMS}
    out = [f"**{folder.name}**: " + "; ".join(
        f"{arm}: {len(kept[arm])} of {len(arms[arm])} runs kept "
        f"({sum(r.get('status') != 'converged' for r in arms[arm])} unconverged, "
        f"{sum(r.get('status') == 'converged' and not _kept(r) for r in arms[arm])} crystallized)"
        for arm in ARMS), "",
        "| observable | diagonal mean ± s.d. | contacts mean ± s.d. | Δ / s.d.(diagonal) | Welch t | unchanged |",
        "|---|---|---|---|---|---|"]
    ok = all(r.get("status") == "converged" for arm in ARMS for r in arms[arm])  # every run converges
    for key, label in OBSERVABLES:
        a = np.array([_num(r.get(key)) for r in kept["diagonal"]])
        b = np.array([_num(r.get(key)) for r in kept["contacts"]])
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if a.size < 2 or b.size < 2:
            continue
        sd = a.std(ddof=1)
        d = b.mean() - a.mean()
        t = welch(a, b)
        same = abs(d) <= sd and abs(t) < 2
        ok &= same
        out.append(f"| {label} | {a.mean():.4f} ± {sd:.4f} | {b.mean():.4f} ± {b.std(ddof=1):.4f} | "
                   f"{d / sd if sd > 0 else math.inf:+.2f} | {t:+.2f} | {'yes' if same else '**no**'} |")
    out += ["", "| cost (all runs) | diagonal median [range] | contacts median [range] | ratio of medians |",
            "|---|---|---|---|"]
    for key, label in COSTS:
        a = np.array([_num(r.get(key)) for r in arms["diagonal"]])
        b = np.array([_num(r.get(key)) for r in arms["contacts"]])
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if not (a.size and b.size):
            continue
        out.append(f"| {label} | {np.median(a):.0f} [{a.min():.0f}, {a.max():.0f}] | "
                   f"{np.median(b):.0f} [{b.min():.0f}, {b.max():.0f}] | {np.median(a) / np.median(b):.2f}× |")
    a = np.array([_num(r.get("wall_time_s")) for r in arms["diagonal"]])
    b = np.array([_num(r.get("wall_time_s")) for r in arms["contacts"]])
    faster = np.median(a) / np.median(b) if a.size and b.size else math.nan
    ok &= faster >= 1.2
    out += ["", f"per-seed iterations (diagonal / contacts): " + ", ".join(
        f"{r['seed']}: {r['iterations']} / {c['iterations']}"
        for r in arms["diagonal"] for c in arms["contacts"] if c["seed"] == r["seed"]), ""]
    return out, bool(ok)


def main(argv: list[str]) -> int:
    verdicts = []
    for arg in argv:
        lines, ok = analyse(Path(arg))
        print("\n".join(lines))
        verdicts.append(ok)
    print(f"verdict: {'adopt' if verdicts and all(verdicts) else 'keep the diagonal'} "
          f"({', '.join('passes' if v else 'fails' for v in verdicts)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
