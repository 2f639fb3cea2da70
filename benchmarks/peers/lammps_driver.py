"""LAMMPS on the reference problem, through its Python module (``pip install -e '.[peers]'``).

The recipe that works for hydrostatic jamming with ``fix box/relax`` (the only cell fix; it
accepts only ``min_style cg`` or ``sd``):

* ``pair_style harmonic/cut``: E = k (r_c − r)², so k_ij = ε/(2σ_ij²), r_c = σ_ij;
* ``thermo_modify norm no``: with ``units lj`` LAMMPS otherwise divides the energy the
  minimizer sees by N, which changes the path (and the counts) of the minimization;
* ``min_style cg`` with ``min_modify line forcezero`` (the energy-based line searches stop
  at force residuals of order 1, since H ≈ 0.06 swamps the changes of U in round-off);
* a cubic stage (``box/relax iso``) first, then, for the variable cell, ``box/relax tri``
  (tilts relaxed straight from φ0 = 0.05 drift without a restoring force);
* in each stage repeated short calls (``minimize 0 1e-14 10000 1000000``), alternating an
  atoms-only call with a box/relax call (each call resets the box reference), until the
  judge passes, or six calls in a row fail to halve the worst residual once it is below
  1e-3, or the time limit.

The judge (:func:`problem.judge`) runs after every ``minimize`` call; its time is counted
in ``judge_s`` and left out of ``wall_s``/``cpu_s``.
"""
from __future__ import annotations

import ctypes
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import problem as ref


def _lammps():
    # the PyPI wheel links MPICH's libmpi.so.12, which the mpich wheel puts in <prefix>/lib
    lib = Path(sys.prefix) / "lib" / "libmpi.so.12"
    if lib.exists():
        ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    try:
        from lammps import lammps
    except ImportError as exc:
        raise SystemExit(f"lammps: the Python module is missing ({exc}); pip install -e '.[peers]'")
    return lammps


def _data_file(path: Path, positions, diam, side, triclinic):
    types = np.where(diam == ref.D_SMALL, 1, 2)
    lines = ["reference spheres", "", f"{len(positions)} atoms", "2 atom types", "",
             f"0 {side:.17g} xlo xhi", f"0 {side:.17g} ylo yhi", f"0 {side:.17g} zlo zhi"]
    if triclinic:
        lines.append("0 0 0 xy xz yz")
    lines += ["", "Masses", "", "1 1.0", "2 1.0", "", "Atoms # atomic", ""]
    lines += [f"{k + 1} {t} {x:.17g} {y:.17g} {z:.17g}" for k, (t, (x, y, z)) in enumerate(zip(types, positions))]
    path.write_text("\n".join(lines) + "\n")


def _state(lmp, n):
    lo, hi, xy, yz, xz, _, _ = lmp.extract_box()
    cell = np.array([[hi[0] - lo[0], 0, 0], [xy, hi[1] - lo[1], 0], [xz, yz, hi[2] - lo[2]]], float)
    ids = np.asarray(lmp.numpy.extract_atom("id"))[:n]
    x = np.asarray(lmp.numpy.extract_atom("x"))[:n]
    return x[np.argsort(ids)].copy(), cell


_STATS = re.compile(r"Iterations, force evaluations = (\d+) (\d+)")


def run(n: int, seed: int, variable: bool, targets=(1e-8, 1e-10), time_limit: float = 300.0,
        pressure: float = ref.PRESSURE, vmax: float = 1e-3, maxiter: int = 10_000,
        stall_calls: int = 6, max_calls: int = 1000) -> dict:
    """Jam the reference problem with LAMMPS (serial) by the recipe above.

    Returns
    -------
    dict
        ``tool``, ``wall_s``/``cpu_s`` (judge excluded), ``judge_s``, ``iterations`` (CG
        iterations summed over all calls), ``evaluations`` (LAMMPS force evaluations),
        ``minimize_calls``, ``marks`` (per target: the counters after the first call whose
        state the judge passes, the same at the check before, between which the crossing
        lies, and the judge's figures) and ``judge`` (final state).
    """
    lammps = _lammps()
    positions, diam, cell = ref.initial_config(n, seed)
    tmp = Path(tempfile.mkdtemp(prefix="granular-peers-lammps-"))
    data, log = tmp / "init.data", tmp / "log.lammps"
    _data_file(data, positions, diam, cell[0, 0], variable)
    pending = sorted(targets, reverse=True)
    totals = {"iterations": 0, "evaluations": 0, "minimize_calls": 0, "judge_s": 0.0, "judge_cpu_s": 0.0}
    marks: dict[str, dict] = {}
    previous = {"wall_s": 0.0, "cpu_s": 0.0, "evaluations": 0}
    c0, t0 = time.process_time(), time.perf_counter()
    lmp = lammps(cmdargs=["-log", str(log), "-screen", "none", "-nocite"])
    k = {s: ref.EPSILON / (2.0 * s * s) for s in (ref.D_SMALL, ref.D_LARGE, 0.5 * (ref.D_SMALL + ref.D_LARGE))}
    s1, s2, s12 = ref.D_SMALL, ref.D_LARGE, 0.5 * (ref.D_SMALL + ref.D_LARGE)
    lmp.commands_string(f"""
units lj
atom_style atomic
boundary p p p
atom_modify map array sort 0 0.0
read_data {data}
pair_style harmonic/cut
pair_coeff 1 1 {k[s1]:.17g} {s1:.17g}
pair_coeff 2 2 {k[s2]:.17g} {s2:.17g}
pair_coeff 1 2 {k[s12]:.17g} {s12:.17g}
neighbor 0.3 bin
neigh_modify every 1 delay 0 check yes
thermo 0
thermo_modify norm no
min_style cg
min_modify line forcezero
""")

    def elapsed():
        return (time.perf_counter() - t0 - totals["judge_s"], time.process_time() - c0 - totals["judge_cpu_s"])

    def minimize():
        start = log.stat().st_size
        lmp.command(f"minimize 0 1e-14 {maxiter} 1000000")
        with open(log) as f:
            f.seek(start)
            stats = _STATS.findall(f.read())
        for it, ev in stats:
            totals["iterations"] += int(it)
            totals["evaluations"] += int(ev)
            totals["minimize_calls"] += 1

    def check(stage_variable):
        w0, j0 = time.perf_counter(), time.process_time()
        x, h = _state(lmp, n)
        figures = ref.judge(x, h, diam, pressure, stage_variable)
        totals["judge_s"] += time.perf_counter() - w0
        totals["judge_cpu_s"] += time.process_time() - j0
        return figures

    def stage(style):
        fix = f"fix relax all box/relax {style} {pressure:.17g} vmax {vmax:.17g}"
        lmp.command(fix)
        best, since = np.inf, 0
        for call in range(max_calls):
            if call:
                lmp.command("unfix relax")
                minimize()
                lmp.command(fix)
            minimize()
            final = style == ("tri" if variable else "iso")
            figures = check(style == "tri")
            wall, cpu = elapsed()
            while final and pending and figures["worst"] <= pending[0]:
                level = pending.pop(0)
                # the crossing lies between the previous check and this one
                marks[f"{level:.0e}"] = {"wall_s": wall, "cpu_s": cpu, **{key: totals[key] for key in
                                         ("iterations", "evaluations", "minimize_calls")},
                                         "previous_check": dict(previous), "judge": figures}
            previous.update(wall_s=wall, cpu_s=cpu, evaluations=totals["evaluations"])
            if figures["worst"] <= min(targets) or wall > time_limit:
                return "target reached" if figures["worst"] <= min(targets) else "time limit"
            if figures["worst"] < 0.5 * best:
                best, since = figures["worst"], 0
            elif best < 1e-3:
                since += 1
                if since >= stall_calls:
                    return f"stalled: {stall_calls} calls without halving the worst residual"
        return "call limit"

    stop = stage("iso")
    if variable:
        lmp.command("unfix relax")
        stop = stage("tri")
    wall, cpu = elapsed()
    x, h = _state(lmp, n)
    version = lmp.version()
    lmp.close()
    for f in (data, log):
        f.unlink(missing_ok=True)
    tmp.rmdir()
    return {"tool": "lammps", "version": version, "n": n, "seed": seed,
            "cell": "variable" if variable else "fixed", "recipe": f"cg/forcezero/iso{'+tri' if variable else ''}"
            f"/alternate/maxiter={maxiter}/vmax={vmax:g}", "wall_s": wall, "cpu_s": cpu, **totals,
            "message": stop, "marks": marks, "judge": ref.judge(x, h, diam, pressure, variable)}
