"""Soft-sphere reference problem side by side with the LAMMPS and ASE baselines.

Starts granular from the peers' initial configuration
(``spheres_common.initial_config``, φ0 = 0.05) and records the wall time and
evaluations at which both residuals (largest grain force over mean contact
force, and the cell residual: max|σ_int - pI|/p for the variable cell,
|p_int/p - 1| for the fixed-shape one) first fall below each decade
1e-1 … 1e-10.  The final state, and the state at the 1e-8 crossing, are
judged by the peers' own numpy evaluator (``spheres_common.analyse``).

With ``--with-lammps`` or ``--with-ase`` the peer script is started in a
subprocess *at the same time* (one process per core on a 2-core machine),
with the peers' python (``--peer-python``, the venv holding lammps/ase).

Usage::

    python benchmarks/peers_spheres.py --n 1600 --cell variable [--optimizer '{"kind":"lbfgs"}']
    python benchmarks/peers_spheres.py --n 1600 --cell variable --with-lammps \\
        --peers /tmp/peers --peer-python /tmp/peervenv/bin/python --out docs/peers_raw.jsonl

Every JSON line printed is also appended to ``--out`` when given.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

DEFAULT_PEERS = Path(__file__).resolve().parents[2] / "shared" / "peers"
LEVELS = tuple(10.0 ** -k for k in range(1, 11))
PEER_KEYS = ("phi", "p_ratio", "shear_max_over_p", "stress_residual_over_p",
             "fmax_over_mean_contact", "z_mean_nonrattler", "n_rattlers_lt4", "n_contacts", "H")


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def granular_run(peers, n, seed, cell_kind, optimizer, tol, time_limit, p=1e-4):
    sys.path.insert(0, str(peers))
    import spheres_common as sc

    from granular import registry
    from granular.enthalpy import EnthalpyProblem, StepLimits, Tolerances
    from granular.shapes.sphere import Sphere
    from granular.state import State

    pos, diam, cell_rows = sc.initial_config(n, seed)
    L = cell_rows[0, 0]
    shapes = [Sphere(diameter=sc.D_SMALL), Sphere(diameter=sc.D_LARGE)]
    species = (diam == sc.D_LARGE).astype(int)
    state = State(np.eye(3) * L, pos / L, None, species, shapes)
    pot = registry.create("potentials", {"kind": "harmonic", "epsilon": 1.0})
    bp = registry.create("broadphases", {"kind": "cell-list"})
    cell = registry.create("cells", {"kind": cell_kind})
    opt = registry.create("optimizers", optimizer)
    prob = EnthalpyProblem(state, pot, bp, cell, p, limits=StepLimits(), tolerances=Tolerances(tol, tol))
    marks = {}
    snap_x = {}
    traj_t, traj_c, traj_ev, traj_worst = [], [], [], []

    # JIT-compile / warm everything the optimizer touches outside the timed region
    x0 = prob.x0
    _, g0 = prob.value_and_gradient(x0)
    prob.preconditioner(x0)
    prob.max_step(x0, -g0)
    prob.check(x0)
    prob.evaluations = 0
    t0 = time.perf_counter()

    def cb(info):
        r = info.check.residuals
        worst = max(r["force"], r["stress"])
        t = time.perf_counter() - t0
        c = time.process_time() - c0
        traj_t.append(t)
        traj_c.append(c)
        traj_ev.append(prob.evaluations)
        traj_worst.append(worst)
        for level in LEVELS:
            if worst <= level and level not in marks:
                marks[level] = {"wall_s": t, "cpu_s": c, "evaluations": prob.evaluations, "iterations": info.iteration,
                                "force": r["force"], "cell": r["stress"]}
                if level in (1e-8, 1e-10):
                    snap_x[level] = info.x.copy()
        return t > time_limit

    load0 = os.getloadavg()
    c0 = time.process_time()
    t0 = time.perf_counter()
    res = opt.minimize(prob, prob.x0, callback=cb, max_iterations=10_000_000)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    load1 = os.getloadavg()

    def judge(x):
        st = prob.state(x)
        a = sc.analyse(st.positions, st.cell.T, diam, p)
        return {k: a[k] for k in PEER_KEYS}

    out = {"tool": "granular", "n": n, "seed": seed, "p": p, "cell": cell_kind, "optimizer": optimizer,
           "tol": tol, "time_limit": time_limit, "wall_s": wall, "cpu_s": cpu,
           "evaluations": prob.evaluations, "iterations": res.iterations, "converged": res.converged,
           "message": res.message, "final_residuals": {k: res.check.residuals[k] for k in ("force", "stress")}
           if res.check else None,
           "marks": {f"{k:.0e}": v for k, v in sorted(marks.items(), reverse=True)},
           "peer_evaluator": judge(res.x),
           "peer_evaluator_at_1e-08": judge(snap_x[1e-8]) if 1e-8 in snap_x else None,
           "loadavg_start": load0, "loadavg_end": load1}
    traj = (np.array(traj_t), np.array(traj_c), np.array(traj_ev), np.minimum.accumulate(np.array(traj_worst))
            if traj_worst else np.array([]))
    return out, traj


def first_crossing(traj, level):
    """(wall_s, evaluations) at which granular's worst residual first fell to <= level."""
    t, c, ev, best = traj
    idx = np.flatnonzero(best <= level)
    if not len(idx):
        return None
    k = int(idx[0])
    return {"wall_s": float(t[k]), "cpu_s": float(c[k]), "evaluations": int(ev[k])}


def granular_tree():
    """sha256 over granular/**/*.py (the tree may change between runs) and the newest mtime."""
    import hashlib

    root = Path(__file__).resolve().parents[1] / "granular"
    h = hashlib.sha256()
    newest = 0.0
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
        newest = max(newest, f.stat().st_mtime)
    return {"sha256": h.hexdigest()[:16], "newest_mtime": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(newest))}


def versions(peer_python):
    v = {"python": platform.python_version(), "numpy": np.__version__}
    for mod in ("scipy", "numba"):
        try:
            v[mod] = __import__(mod).__version__
        except Exception:  # pragma: no cover
            pass
    try:
        from importlib.metadata import version
        v["granular"] = version("granular")
    except Exception:  # pragma: no cover
        pass
    if peer_python:
        code = ("import importlib.metadata as m, json; print(json.dumps({k: m.version(k) for k in "
                "('lammps', 'mpich', 'ase', 'numpy', 'scipy')}))")
        try:
            v["peer"] = json.loads(subprocess.run([peer_python, "-c", code], capture_output=True,
                                                  text=True, timeout=60).stdout)
        except Exception as exc:  # pragma: no cover
            v["peer"] = f"unavailable: {exc}"
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cell", default="variable", choices=["variable", "fixed-shape"])
    ap.add_argument("--optimizer", default='{"kind": "lbfgs"}', help="optimizer spec (JSON)")
    ap.add_argument("--tol", type=float, default=1e-10)
    ap.add_argument("--time-limit", type=float, default=600)
    ap.add_argument("--peers", type=Path, default=DEFAULT_PEERS,
                    help="folder holding spheres_common.py, lammps_spheres.py, ase_spheres.py")
    ap.add_argument("--peer-python", default=sys.executable,
                    help="python of the venv holding lammps/mpich/ase")
    ap.add_argument("--with-lammps", action="store_true",
                    help="also run lammps_spheres.py at the same time (cg + forcezero recipe)")
    ap.add_argument("--with-ase", action="store_true",
                    help="also run ase_spheres.py at the same time (LBFGS alpha=1 + FrechetCellFilter)")
    ap.add_argument("--peer-tol", type=float, default=1e-8)
    ap.add_argument("--peer-time-limit", type=float, default=None,
                    help="default: 900 s for LAMMPS, 300 s for ASE")
    ap.add_argument("--out", type=Path, default=None, help="append the JSON lines to this file")
    args = ap.parse_args()
    if args.with_lammps and args.with_ase:
        ap.error("choose one peer per run (2 cores: one process per core)")

    def emit(obj):
        line = json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        print(line, flush=True)
        if args.out is not None:
            with open(args.out, "a") as f:
                f.write(line + "\n")

    tree = granular_tree()
    peer_cell = "variable" if args.cell == "variable" else "fixed"
    proc = peer = None
    if args.with_lammps or args.with_ase:
        peer = "lammps" if args.with_lammps else "ase"
        tl = args.peer_time_limit or (900.0 if peer == "lammps" else 300.0)
        cmd = [args.peer_python, str(args.peers / f"{peer}_spheres.py"), "--n", str(args.n), "--p", "1e-4",
               "--seed", str(args.seed), "--cell", peer_cell, "--tol", repr(args.peer_tol),
               "--time-limit", repr(tl)]
        if peer == "ase":
            cmd += ["--opt", "lbfgs", "--alpha", "1"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    meta = {"record": "meta", "argv": sys.argv, "peer_cmd": proc.args if proc else None,
            "nproc": os.cpu_count(), "cpu": _cpu_model(), "loadavg": os.getloadavg(),
            "versions": versions(args.peer_python if proc else None), "granular_tree": tree,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    child_cpu0 = ru.ru_utime + ru.ru_stime
    out, traj = granular_run(args.peers, args.n, args.seed, args.cell, json.loads(args.optimizer),
                             args.tol, args.time_limit)
    emit(meta)
    emit(out)
    if proc is None:
        return
    raw = proc.communicate()[0].strip().splitlines()
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    peer_cpu = ru.ru_utime + ru.ru_stime - child_cpu0
    if proc.returncode != 0 or not raw:
        emit({"tool": peer, "error": f"peer exited with {proc.returncode}", "stdout_tail": raw[-5:]})
        return
    lam = json.loads(raw[-1])
    lam["loadavg_end"] = os.getloadavg()
    lam["process_cpu_s"] = peer_cpu  # whole peer process, python start-up included
    lam["history"] = lam.get("history", [])[-3:]
    emit(lam)
    # the level the peer really reached (worst of its two residuals, peer evaluator)
    peer_level = max(lam["fmax_over_mean_contact"], lam["cell_residual"])
    cmp = {"record": "comparison", "peer": peer, "n": args.n, "cell": args.cell,
           "peer_converged_to_peer_tol": lam.get("converged"), "peer_tol": args.peer_tol,
           "peer_level_reached": peer_level, "peer_wall_s": lam["wall_s"], "peer_process_cpu_s": peer_cpu,
           "peer_evaluations": lam["evaluations"], "peer_iterations": lam["iterations"]}
    target = args.peer_tol if lam.get("converged") else peer_level
    g = first_crossing(traj, target)
    cmp["granular_at_target"] = {"target": target, **(g or {"wall_s": None, "evaluations": None})}
    if g:
        cmp["ratio_wall_peer_over_granular"] = lam["wall_s"] / g["wall_s"]
        cmp["ratio_cpu_peer_process_over_granular"] = peer_cpu / g["cpu_s"]
        cmp["ratio_evals_peer_over_granular"] = lam["evaluations"] / max(1, g["evaluations"])
    cmp["peer_us_per_eval"] = 1e6 * lam["wall_s"] / max(1, lam["evaluations"])
    cmp["granular_us_per_eval"] = 1e6 * out["wall_s"] / max(1, out["evaluations"])
    cmp["peer_cpu_us_per_eval"] = 1e6 * peer_cpu / max(1, lam["evaluations"])
    cmp["granular_cpu_us_per_eval"] = 1e6 * out["cpu_s"] / max(1, out["evaluations"])
    cmp["loadavg_start"] = meta["loadavg"]
    cmp["loadavg_end"] = lam["loadavg_end"]
    emit(cmp)


if __name__ == "__main__":
    main()
