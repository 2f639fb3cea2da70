"""ASE on the reference problem: LBFGS (α = 1) on a ``FrechetCellFilter`` (``pip install -e '.[peers]'``).

The calculator is :func:`problem.evaluate` (NumPy), so ASE's cost per step is that of the
judge's evaluator plus the filter's 3×3 matrix functions.  ``hydrostatic_strain=True`` gives
the cubic cell.  LBFGS's default α = 70 (tuned for eV/Å²) stalls the compression in these
units, hence α = 1.  The filter's forces are memoised for an unchanged configuration: the
optimizer asks for them more than once a step and each call redoes the filter's matrix
exponentials.  ASE's own stopping test is switched off (fmax = 1e-300); the residuals are
taken after every step from the calculator's last evaluation, which is the judge's own
evaluator on the same state.  ASE's LBFGS has no guard on y·s > 0 and may produce NaN close
to 1e-10; the run then stops and reports the last finite state.
"""
from __future__ import annotations

import time

import numpy as np

import problem as ref


def run(n: int, seed: int, variable: bool, targets=(1e-8, 1e-10), time_limit: float = 300.0,
        pressure: float = ref.PRESSURE, alpha: float = 1.0) -> dict:
    """Jam the reference problem with ASE.

    Returns
    -------
    dict
        ``tool``, ``wall_s``/``cpu_s``, ``iterations`` (optimizer steps), ``evaluations``
        (calculator calls, each E, F and stress), ``marks`` and ``judge`` as for the other
        drivers.
    """
    try:
        from ase import Atoms
        from ase.calculators.calculator import Calculator, all_changes
        from ase.filters import FrechetCellFilter
        from ase.optimize import LBFGS
        from ase.stress import full_3x3_to_voigt_6_stress
    except ImportError as exc:
        raise SystemExit(f"ase: not installed ({exc}); pip install -e '.[peers]'")

    class Spheres(Calculator):
        implemented_properties = ["energy", "free_energy", "forces", "stress"]

        def __init__(self, diam):
            super().__init__()
            self.diam = diam
            self.calls = 0
            self.last = None

        def calculate(self, atoms=None, properties=("energy",), system_changes=all_changes):
            super().calculate(atoms, properties, system_changes)
            energy, forces, ptensor, fmag = ref.evaluate(self.atoms.positions, self.atoms.cell.array, self.diam)
            self.calls += 1
            self.last = (forces, ptensor, fmag)
            self.results = {"energy": energy, "free_energy": energy, "forces": forces,
                            "stress": full_3x3_to_voigt_6_stress(-ptensor)}

    class Memo(FrechetCellFilter):
        _key = None

        def get_forces(self, **kw):
            key = (self.atoms.positions.tobytes(), self.atoms.cell.array.tobytes())
            if key != self._key:
                self._forces, self._key = super().get_forces(**kw), key
            return self._forces.copy()

    positions, diam, cell = ref.initial_config(n, seed)
    atoms = Atoms(f"H{n}", positions=positions, cell=cell, pbc=True)
    calc = Spheres(diam)
    atoms.calc = calc
    pending = sorted(targets, reverse=True)
    marks: dict[str, dict] = {}
    c0, t0 = time.process_time(), time.perf_counter()
    opt = LBFGS(Memo(atoms, scalar_pressure=pressure, hydrostatic_strain=not variable), alpha=alpha,
                logfile=None)
    last_good = (atoms.positions.copy(), atoms.cell.array.copy())
    steps, stop = 0, "time limit"
    for _ in opt.irun(fmax=1e-300, steps=100_000_000):
        forces, ptensor, fmag = calc.last
        if not (np.all(np.isfinite(atoms.positions)) and np.all(np.isfinite(atoms.cell.array))):
            stop = "NaN in the LBFGS update (y.s = 0); last finite state reported"
            break
        last_good = (atoms.positions.copy(), atoms.cell.array.copy())
        force_res = np.linalg.norm(forces, axis=1).max() / fmag.mean() if len(fmag) else np.inf
        cell_res = (np.max(np.abs(ptensor - pressure * np.eye(3))) / pressure if variable
                    else abs(np.trace(ptensor) / 3.0 / pressure - 1.0))
        worst = max(force_res, cell_res)
        wall = time.perf_counter() - t0
        while pending and worst <= pending[0]:
            level = pending.pop(0)
            marks[f"{level:.0e}"] = {"wall_s": wall, "cpu_s": time.process_time() - c0, "iterations": steps,
                                     "evaluations": calc.calls,
                                     "judge": ref.judge(*last_good, diam, pressure, variable)}
        if worst <= min(targets):
            stop = "target reached"
            break
        if wall > time_limit:
            break
        steps += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    import ase
    return {"tool": "ase", "version": ase.__version__, "n": n, "seed": seed,
            "cell": "variable" if variable else "fixed", "recipe": f"LBFGS(alpha={alpha:g}) + FrechetCellFilter",
            "wall_s": wall, "cpu_s": cpu, "iterations": steps, "evaluations": calc.calls, "message": stop,
            "marks": marks, "judge": ref.judge(*last_good, diam, pressure, variable)}
