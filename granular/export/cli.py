"""``granular export``, ``granular render`` and ``granular plot`` (registered by ``granular.cli``).

Importing this module is cheap: gsd, matplotlib, h5py and NumPy load inside the
handlers only.
"""
from __future__ import annotations

import sys
from pathlib import Path

from .figures import FIGURES  # the figures of ``granular plot`` (drawn by .plot)

_SUFFIX = {".gsd": "gsd", ".xyz": "xyz", ".extxyz": "xyz"}


def cmd_export(args) -> int:
    fmt = args.format
    if fmt is None:
        fmt = _SUFFIX.get(Path(args.out).suffix.lower()) if args.out else None
        if fmt is None:
            raise ValueError("export: give --format gsd|xyz (or an --out ending in .gsd or .xyz)")
    if fmt == "gsd":
        from .gsd import export_gsd

        res = export_gsd(args.run, args.out, frames=args.frames)
        Lx, Ly, Lz, xy, xz, yz = (float(v) for v in res["box"])
        print(f"{args.run} → {res['out']}: GSD, {res.get('frames', 1)} frame(s), {res['n_grains']} grains, types "
              f"{', '.join(res['types'])}, box Lx={Lx:.6g} Ly={Ly:.6g} Lz={Lz:.6g} "
              f"xy={xy:.6g} xz={xz:.6g} yz={yz:.6g}")
    else:
        from .xyz import export_xyz

        res = export_xyz(args.run, args.out, frames=args.frames)
        print(f"{args.run} → {res['out']}: extended XYZ, {res.get('frames', 1)} frame(s), {res['n_grains']} grains, "
              f"types {', '.join(res['types'])}")
    return 0


#: Largest picture ``granular render`` draws: figure size in inches, dots per inch, and
#: pixels in all (100 megapixels: a 10000 × 10000 PNG).
MAX_RENDER_SIZE_IN, MAX_RENDER_DPI, MAX_RENDER_PIXELS = 200.0, 2400, 100_000_000


def check_picture(size: float, dpi: int) -> None:
    """Refuse a picture size that is not positive and finite, or absurdly large."""
    import math

    if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0):
        raise ValueError(f"--size: must be a positive number of inches, got {size}")
    if size > MAX_RENDER_SIZE_IN:
        raise ValueError(f"--size: {size} inches is more than the {MAX_RENDER_SIZE_IN:g} granular draws")
    if not dpi > 0:
        raise ValueError(f"--dpi: must be a positive integer, got {dpi}")
    if dpi > MAX_RENDER_DPI:
        raise ValueError(f"--dpi: {dpi} is more than the {MAX_RENDER_DPI} granular draws")
    if (size * dpi) ** 2 > MAX_RENDER_PIXELS:
        raise ValueError(f"--size {size:g} × --dpi {dpi} makes a picture of {int(size * dpi)}² pixels, "
                         f"more than the {MAX_RENDER_PIXELS:.0e} granular draws; lower one")


def cmd_render(args) -> int:
    from ..io.atomic import refuse_same
    from .render import render_run

    check_picture(args.size, args.dpi)
    refuse_same(args.out, ("the run file", args.run))

    res = render_run(args.run, args.out, color=args.color, size=args.size, dpi=args.dpi)
    print(f"{args.run} → {res['out']}: {res['n_grains']} grains, {res['n_faces']} faces, "
          f"{res['total_seconds']:.1f} s")
    return 0


def cmd_plot(args) -> int:
    from .plot import plot_all, plot_file

    if args.figure == "all":
        if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
            raise ValueError(f"--out {args.out}: with 'all', --out is a folder, and this is a file")
        made = plot_all(args.run, args.out)
        for res in made:
            print(f"{args.run} → {res['out']}: {res['kind']}" if res["out"]
                  else f"{args.run}: {res['kind']} skipped ({res['skipped']})")
        return 0 if any(r["out"] for r in made) else 2
    if args.out is None:
        print(f"granular plot: --out FIG.png is required for the figure {args.figure!r} "
              "(only 'all' writes beside the run file)", file=sys.stderr)
        return 2
    from ..io.atomic import refuse_same

    refuse_same(args.out if Path(args.out).suffix else Path(args.out).with_suffix(".png"),
                ("the run file", args.run))
    res = plot_file(args.run, args.out, kind=args.figure)
    print(f"{args.run} → {res['out']}: {res['kind']}")
    return 0


def register(sub) -> None:
    """Add the ``export`` and ``render`` subcommands to ``granular``'s subparsers."""
    e = sub.add_parser("export", help="write a run's final state as GSD (HOOMD, OVITO, freud) "
                                      "or extended XYZ (ASE, OVITO)")
    e.add_argument("run", metavar="RUN.h5")
    e.add_argument("--format", choices=("gsd", "xyz"),
                   help="output format (default: from the --out suffix)")
    e.add_argument("--out", metavar="FILE", help="output file (default: RUN with .gsd/.xyz)")
    e.add_argument("--frames", choices=("final", "stages"), default="final",
                   help="'final' (default): the final state; 'stages' (GSD): one frame per "
                        "protocol stage (pressure ladder, shear steps)")
    e.set_defaults(func=cmd_export)
    r = sub.add_parser("render", help="draw a run's final state to a picture (matplotlib, headless)")
    r.add_argument("run", metavar="RUN.h5")
    r.add_argument("--out", required=True, metavar="PIC.png")
    r.add_argument("--color", default="species",
                   help="species (default), cluster (one colour per face-face cluster), "
                        "cluster-size (by the size of a grain's face-face cluster) or a per-grain "
                        "dataset, e.g. face-contacts/z_ff")
    r.add_argument("--size", type=float, default=8.0, help="figure size in inches (square)")
    r.add_argument("--dpi", type=int, default=150)
    r.set_defaults(func=cmd_render)
    p = sub.add_parser("plot", help="figures of a run file: convergence history, g(r), shear path, "
                                    "pressure ladder")
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument("figure", nargs="?", default="history", choices=FIGURES,
                   help="the figure (default: history); 'all': every figure the run has data for")
    p.add_argument("--out", metavar="FIG.png", help="PNG, PDF or SVG; with 'all' a folder "
                   "(default: beside the run file, as RUN-<figure>.png)")
    p.set_defaults(func=cmd_plot)
