"""Densest packing of a few grains per cell: many seeded starts, each compressed and
decompressed, the best kept by its overlap-free density.

The variable cell at small N finds periodic crystals (paper, Sec. II: the cell's shape is
free, so a lattice of one grain per cell, or a crystal of a few, can take whatever shape
packs densest).  One start is one random dilute state (the spec's ``initial`` drawn with
the seed ``spec.seed + i``); each of its ``cycles`` pushes it at the spec's pressure ``p``
(deep overlaps: grains pass one another and find dense arrangements) and then relaxes it
down a ladder ``p·f, p·f², …, p·f^m`` (``f = relax_factor``, ``m = relax_steps``) to a
pressure so low that the soft grains barely overlap.  At the end of each cycle the
overlap-free density is measured (the analysis ``overlap-free-density``: the smallest affine
expansion that removes every overlap, so a hard-grain packing and a lower bound on what the
hard grains reach, with no extrapolation).  The best of all cycles of all starts is the
run's final state: the run file stores it, so ``granular analyze``, export and a resume of
the finished file see the best packing.

Soft grains at ``p_low`` still overlap: for polyhedra in vertex contact the overlap depth
goes as ``p^(1/5)``, so the overlap-free density approaches the soft one only slowly as
``p_low`` falls (docs/mechanics.md, "Densest packings at small N").
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import Field, model_validator

from .._plugin import Parameters
from ..results import Matrix3, ProtocolSummary
from .base import Protocol, Stage

#: The analysis each cycle ends with, and the figure the search keeps the best of.
OVERLAP_FREE = {"kind": "overlap-free-density"}
FREE_KEY = "overlap-free-density.density_overlap_free"

#: Relative distances below a record density within which a start counts as reaching it,
#: fixed before any data were looked at (docs/mechanics.md): 0.5 % and 2 %.
RECORD_TOLERANCES = (0.005, 0.02)

#: The lowest relax pressure, relative to the push pressure, a schedule may ask for.
MIN_RELAX_RATIO = 1e-30


class DensestParams(Parameters):
    starts: int = Field(8, ge=1, le=10_000, description="Seeded starts (start i draws the spec's "
                        "random initial state with the seed spec.seed + i).")
    cycles: int = Field(1, ge=1, le=100, description="Compression–decompression cycles per start: "
                        "a push at the spec's pressure, then the relax ladder.")
    relax_factor: float = Field(0.1, gt=0, lt=1, description="Each relax step multiplies the "
                                "pressure by this.")
    relax_steps: int = Field(10, ge=1, le=200, description="Relax steps per cycle: the cycle "
                             "ends at p·relax_factor^relax_steps.")
    record_density: float | None = Field(None, gt=0, le=1, description="A record density to "
                                         "compare with (the summary reports the fraction of starts "
                                         "within 0.5 % and 2 % of it).")

    @model_validator(mode="after")
    def _low_enough(self):
        ratio = self.relax_factor ** self.relax_steps
        if ratio < MIN_RELAX_RATIO:
            raise ValueError(f"relax_factor^relax_steps = {ratio:.3g} is below {MIN_RELAX_RATIO:g}: "
                             "the relax pressure would vanish against the push pressure")
        return self


class DensestSummary(ProtocolSummary):
    """The best packing of the search and how often the starts came near it (or the record).

    A start's density is the best overlap-free density of its cycles; ``None`` for a start
    whose overlap-free density could not be measured.  The fractions count the starts run.
    """

    best_density_overlap_free: float | None = Field(
        None, description="The largest overlap-free density φ_free over all starts and cycles.")
    best_soft_density: float | None = Field(None, description="The soft φ of that packing, at the relax "
                                            "pressure.")
    best_start: int | None = Field(None, description="The start that reached it (0-based).")
    best_seed: int | None = Field(None, description="Its seed, spec.seed + best_start: a spec with this "
                                  "seed and starts = 1 repeats it.")
    best_cycle: int | None = Field(None, description="The cycle of that start (0-based).")
    best_stage: int | None = Field(None, description="The stage index of the best packing (the run's "
                                   "final state).")
    best_cell: Matrix3 | None = Field(None, description="Cell matrix h of the best packing (columns are "
                                      "lattice vectors; the run's frame).")
    relax_pressure: float | None = Field(None, description="The pressure each cycle ends at.")
    starts_run: int | None = Field(None, description="Starts whose every cycle finished.")
    start_densities: list[float | None] | None = Field(
        None, description="Each finished start's overlap-free density (the best of its cycles).")
    converged_starts: int | None = Field(None, description="Finished starts whose last stage converged.")
    starts_within_half_percent_of_best: float | None = Field(
        None, description="Fraction of the starts run within 0.5 % of the best φ_free.")
    record_density: float | None = Field(None, description="The record compared with (the parameter).")
    best_over_record: float | None = Field(None, description="best_density_overlap_free / record_density.")
    starts_within_half_percent_of_record: float | None = Field(
        None, description="Fraction of the starts run with φ_free ≥ (1 − 0.005) × record_density.")
    starts_within_two_percent_of_record: float | None = Field(
        None, description="Fraction of the starts run with φ_free ≥ (1 − 0.02) × record_density.")


class DensestPacking(Protocol):
    """Search for the densest packing of the spec's grains in a periodic cell.

    Starts ``i = 0 … starts − 1`` each draw the spec's random initial state with the seed
    ``spec.seed + i``; each cycle of a start pushes it at the spec's pressure ``p`` and then
    relaxes it at ``p·f, p·f², …, p·f^m`` (``f = relax_factor``, ``m = relax_steps``); the
    last stage of each cycle measures the overlap-free density (``overlap-free-density``,
    a hard-grain lower bound).  The packing with the largest overlap-free density is the
    run's final state (ties: the first); the summary reports it, the seed that found it,
    its cell and every start's density, and with ``record_density`` how many starts came
    within 0.5 % and 2 % of that record.  The stages are known up front, so an interrupted
    search resumes where it stopped and keeps every finished start.

    Example (four tetrahedra per cell)::

        {"seed": 1, "grains": [{"shape": {"kind": "tetrahedron"}, "count": 4}],
         "stress": {"pressure": 1e-2},
         "protocol": {"kind": "densest-packing", "starts": 8, "record_density": 0.856347}}
    """

    self_images = True  # lattice packings touch their own images: no periodic-film warning

    Params = DensestParams
    Summary = DensestSummary

    @classmethod
    def example_params(cls) -> dict:
        return {"starts": 2, "relax_steps": 2}

    @property
    def random_starts(self) -> int:
        return self.params.starts

    @property
    def stages_per_start(self) -> int:
        return self.params.cycles * (1 + self.params.relax_steps)

    def stages(self, pressure, deviatoric):
        p = self.params
        out = []
        for i in range(p.starts):
            for j in range(p.cycles):
                out.append(Stage(f"s{i}c{j}.push", pressure, deviatoric, start=i if j == 0 else None))
                q = pressure
                for m in range(p.relax_steps):
                    q *= p.relax_factor
                    last = m == p.relax_steps - 1
                    out.append(Stage(f"s{i}c{j}.p{m + 1}", q, deviatoric,
                                     analyses=(OVERLAP_FREE,) if last else ()))
        return out

    def where(self, k: int) -> tuple[int, int, bool]:
        """``(start, cycle, ends the cycle)`` of stage ``k``."""
        per_cycle = 1 + self.params.relax_steps
        i, rest = divmod(k, self.stages_per_start)
        j, m = divmod(rest, per_cycle)
        return i, j, m == per_cycle - 1

    def _candidates(self, stage_results) -> list[tuple[int, int, int, float]]:
        """``(stage, start, cycle, φ_free)`` of every finished cycle end that has one."""
        out = []
        for k, r in enumerate(stage_results):
            i, j, end = self.where(k)
            v = r.analysis.get(FREE_KEY) if end else None
            if v is not None and math.isfinite(v):
                out.append((k, i, j, float(v)))
        return out

    def final_stage(self, stage_results):
        c = self._candidates(stage_results)
        if not c:
            return None
        return max(c, key=lambda t: (t[3], -t[0]))[0]   # the largest; the first among equals

    def summarize(self, stage_results):
        p = self.params
        n_run = len(stage_results) // self.stages_per_start
        per_start: list[float | None] = [None] * n_run
        for k, i, j, v in self._candidates(stage_results):
            if i < n_run:
                per_start[i] = v if per_start[i] is None else max(per_start[i], v)
        converged = sum(bool(stage_results[(i + 1) * self.stages_per_start - 1].converged)
                        for i in range(n_run))
        relax = None
        if len(stage_results) > p.relax_steps:  # the first cycle's end, as scheduled
            relax = float(stage_results[p.relax_steps].pressure_ext)
        out = dict(starts_run=n_run, start_densities=per_start, converged_starts=converged,
                   record_density=p.record_density, relax_pressure=relax)
        k = self.final_stage(stage_results)
        if k is not None:
            best = stage_results[k]
            i, j, _ = self.where(k)
            phi = float(best.analysis[FREE_KEY])
            vals = np.array([np.nan if v is None else v for v in per_start], dtype=float)
            out.update(best_density_overlap_free=phi, best_soft_density=float(best.density),
                       best_start=i, best_seed=None if self.seed is None else self.seed + i, best_cycle=j, best_stage=int(k),
                       best_cell=[list(map(float, row)) for row in best.cell])
            if n_run:
                out["starts_within_half_percent_of_best"] = float(
                    np.sum(vals >= (1.0 - RECORD_TOLERANCES[0]) * phi) / n_run)
                if p.record_density is not None:
                    rec = p.record_density
                    out.update(best_over_record=phi / rec,
                               starts_within_half_percent_of_record=float(
                                   np.sum(vals >= (1.0 - RECORD_TOLERANCES[0]) * rec) / n_run),
                               starts_within_two_percent_of_record=float(
                                   np.sum(vals >= (1.0 - RECORD_TOLERANCES[1]) * rec) / n_run))
        return DensestSummary(**out)
