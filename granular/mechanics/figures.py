"""Figures of the mechanics analyses stored in a run file.

    python -m granular.mechanics.figures RUN.h5 --out mechanics.png

Panels (those whose analysis is in ``/analysis``; run
``granular analyze RUN.h5 modes constraints`` first): the density of vibrational states, the
participation ratio of each mode against its frequency, the softest non-translational mode
drawn on the packing (grain centroids projected on the x–y plane, arrows its translational
part), the contact types and the constraints per grain.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["mechanics_figure", "main"]


def mechanics_figure(path: str | Path, out: str | Path, mode: int = 0) -> Path:
    """Draw the figure of the run file ``path`` into ``out`` (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ..analyses.constraints import TYPES
    from ..io.atomic import atomic_path
    from ..io.hdf5 import read_run

    path = Path(path)
    data = read_run(path)
    ana = data.get("analysis", {}) or {}
    modes, cons = ana.get("modes"), ana.get("constraints")
    if modes is None and (cons is None or not cons.get("applicable")):
        raise ValueError(f"{path}: no 'modes' or 'constraints' analysis stored; run "
                         f"`granular analyze {path} modes constraints` first")
    panels = []
    if modes is not None:
        panels += ["dos", "pr", "mode"]
    if cons is not None and cons.get("applicable"):
        panels += ["types", "grain"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    ax = dict(zip(panels, axes[0]))
    if modes is not None:
        f = np.asarray(modes["frequencies"], dtype=float)[3:]
        a = ax["dos"]
        a.hist(f, bins=40, density=True, color="0.3")
        a.set_xlabel("frequency ω (unit mass)")
        a.set_ylabel("D(ω)")
        a.set_title(f"density of states ({len(f)} modes)")
        a = ax["pr"]
        a.semilogy(f, np.asarray(modes["participation"], dtype=float)[3:], ".", ms=3)
        a.set_xlabel("frequency ω")
        a.set_ylabel("participation ratio")
        a.set_title("participation")
        a = ax["mode"]
        disp = np.asarray(modes.get("mode_displacements", np.zeros((0, 0, 3))), dtype=float)
        if disp.shape[0] > mode:
            from ..io.hdf5 import read_state

            st = read_state(path)
            grains = np.asarray(modes["grains"], dtype=np.int64)
            s = np.asarray(st.fractional)[grains] % 1.0
            r = s @ np.asarray(st.cell).T
            u = disp[mode]
            a.scatter(r[:, 0], r[:, 1], s=6, c="0.6")
            a.quiver(r[:, 0], r[:, 1], u[:, 0], u[:, 1], angles="xy", color="C3", width=0.004)
            a.set_aspect("equal")
            a.set_title(f"softest mode, ω = {np.asarray(modes['frequencies'])[3 + mode]:.3g} (x–y)")
        else:
            a.text(0.5, 0.5, "no mode vectors stored", ha="center", transform=a.transAxes)
    if "types" in ax:
        counts = np.asarray(cons["type_counts"], dtype=int)
        a = ax["types"]
        a.bar(range(len(TYPES)), counts, color="C0")
        a.set_xticks(range(len(TYPES)), [t.replace("-", "–") for t in TYPES], rotation=45, ha="right",
                     fontsize=7)
        a.set_title(f"contact types (Z = {cons['contact_number']:.2f})")
        a = ax["grain"]
        per = np.asarray(cons["grain_constraints"], dtype=float)
        per = per[per > 0]
        a.hist(per, bins=np.arange(0, per.max() + 2) - 0.5 if len(per) else 10, color="C2")
        a.axvline(12, color="k", ls="--", lw=1)
        a.set_xlabel("constraints per grain")
        a.set_title(f"z_c = {cons['constraint_number']:.2f} (isostatic 12)")
    fig.tight_layout()
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m granular.mechanics.figures", description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run file (HDF5) with stored modes and/or constraints analyses")
    ap.add_argument("--out", required=True, help="PNG file to write")
    ap.add_argument("--mode", type=int, default=0, help="which of the stored softest modes to draw (0: softest)")
    args = ap.parse_args(argv)
    try:
        mechanics_figure(args.run, args.out, args.mode)
    except (ValueError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
