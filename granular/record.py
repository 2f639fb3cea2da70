"""Recording a run: the typed result of each stage, the run summary, the run file.

The run loop (:mod:`granular.loop`) calls these; nothing here drives a minimization.
:class:`RunFile` writes every checkpoint and the final file through one door and reads a
finished file back as the same typed values (:func:`read_result`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .io import hdf5
from .results import HISTORY_COLUMNS, ProtocolSummary, RunResult, RunSummary, StageMeasures, StageResult
from .state import State


# --------------------------------------------------------------------------- stages
def stage_result(problem, x: np.ndarray, result, *, label: str, deviatoric_ext, measures=None,
                 analysis=None, message: str | None = None) -> StageResult:
    """The :class:`StageResult` of a minimization that ended at ``x``.

    Parameters
    ----------
    problem : EnthalpyProblem
    x : ndarray
        The final flat vector.
    result : OptimizeResult
    label : str
        The stage's name.
    deviatoric_ext : array (3, 3)
        The stage's external deviatoric stress (caller's frame).
    measures : StageMeasures, optional
        The protocol's measures against the previous stage.
    analysis : dict, optional
        Scalars of the analyses run after the stage (``"kind.figure"``).
    message : str, optional
        Overrides the optimizer's message (a stop reason).
    """
    from .contacts import default_min_contacts, rattlers, state_contacts

    res = problem.residuals(x)
    state = problem.state(x)
    depth = 0.0  # no contacts: no overlap
    z_mean = 0.0
    n_rattlers = 0
    try:
        c = state_contacts(state, problem.potential, problem.verlet.broad_phase)
        depth = c.mean_depth()
        rat = rattlers(state.n_grains, c, default_min_contacts(state))
        n_rattlers, z_mean = rat.n_rattlers, rat.contact_number
    except NotImplementedError:
        pass
    return StageResult(
        label=label, converged=bool(result.converged),
        message=str(result.message if message is None else message),
        iterations=int(result.iterations), evaluations=int(result.evaluations),
        density=res["density"], pressure_ext=problem.pressure,
        deviatoric_ext=np.asarray(deviatoric_ext, dtype=float).tolist(),
        pressure_ratio=res["pressure_ratio"], max_shear_ratio=res["max_shear_ratio"],
        force_residual=res["force"], torque_residual=res["torque"], stress_residual=res["stress"],
        enthalpy=res["enthalpy"], energy=res["energy"], n_contacts=res["n_contacts"],
        mean_contact_depth=depth, contact_number=z_mean, n_rattlers=int(n_rattlers),
        cell=state.transformed(problem.frame_rotation, problem.basis).cell.tolist(),  # caller's frame
        stress_int=problem.internal_stress(x).tolist(),  # same frame
        cell_width_ratio=cell_width_ratio(state.cell, problem.radii),
        measures={} if measures is None else measures.to_dict(),
        analysis=dict(analysis or {}))


def cell_width_ratio(h, radii) -> float:
    """The cell's thinnest width (the least distance between opposite faces) over the largest
    grain's interaction diameter; below 1 a grain can touch its own image."""
    from .broadphase.base import perpendicular_widths

    return float(perpendicular_widths(h).min() / (2.0 * float(np.max(radii))))


def analysis_scalars(results: dict) -> dict:
    """The scalar figures of analysis results, keyed ``"kind.figure"`` (for stage results)."""
    out = {}
    for kind, res in results.items():
        for key, val in res.items():
            if isinstance(val, (bool, int, float, np.integer, np.floating)):
                out[f"{kind}.{key}"] = val.item() if isinstance(val, np.generic) else val
    return out


# --------------------------------------------------------------------------- the run
@dataclass
class Totals:
    """Counts over all stages so far (a resumed run starts from the checkpoint's)."""

    iterations: int = 0
    evaluations: int = 0
    wall: float = 0.0
    #: CPU seconds of the process (every thread); NaN after resuming a checkpoint written
    #: before CPU time was recorded
    cpu: float = 0.0


#: The run summary's figures that are the last stage's own (the counts are the run's totals).
_FROM_LAST_STAGE = tuple(k for k in RunSummary.model_fields if k in StageResult.model_fields
                         and k not in ("iterations", "evaluations", "converged"))


def run_summary(n_grains: int, spec, done: list[StageResult], totals: Totals, elapsed: float,
                protocol: ProtocolSummary | None = None, outcome: str | None = None,
                stopped: bool = False, final: int | None = None,
                warn_thin_cell: bool = True, cpu: float | None = None) -> RunSummary:
    """The :class:`RunSummary` of the stages ``done`` (the figures of the stage ``final``,
    by default the last, the totals (``cpu``: the CPU seconds so far, default ``totals.cpu``),
    the protocol's figures and the outcome; a cell thinner
    than a grain's interaction diameter is warned about unless ``warn_thin_cell`` is False)."""
    last = (done[-1] if final is None else done[final]) if done else None
    if last is not None:
        s = {k: getattr(last, k) for k in _FROM_LAST_STAGE}
    else:
        nan = float("nan")
        s = dict(density=nan, pressure_ext=spec.stress.pressure, pressure_ratio=nan, max_shear_ratio=nan)
    s.update(n_grains=int(n_grains), iterations=int(totals.iterations),
             evaluations=int(totals.evaluations), wall_time_s=float(elapsed),
             cpu_time_s=float(totals.cpu if cpu is None else cpu),
             converged=bool(done) and all(d.converged for d in done) and not stopped,
             stages=len(done), outcome=outcome)
    if warn_thin_cell and last is not None and last.cell_width_ratio < 1.0:
        s["warning"] = (f"the cell's thinnest width is {last.cell_width_ratio:.2f} × the largest "
                        "grain's interaction diameter: a grain can touch its own periodic images, "
                        "so the packing describes a periodic film, not bulk; use more grains")
    for key in ("modulus", "epsilon"):
        if key in spec.potential:
            s[key] = spec.potential[key]
    summary = RunSummary.model_validate(s)
    return summary if protocol is None else summary.with_protocol(protocol)


@dataclass
class RunRecord:
    """What a run has recorded so far: history columns, stage results, stage states, totals."""

    history: dict = field(default_factory=lambda: {c: [] for c in HISTORY_COLUMNS})
    stages: list = field(default_factory=list)        # StageResult
    stage_states: list = field(default_factory=list)  # dict of arrays (or None)
    totals: Totals = field(default_factory=Totals)

    def add_row(self, row: dict) -> None:
        for c in HISTORY_COLUMNS:
            self.history[c].append(row[c])

    def history_arrays(self) -> dict:
        return {c: np.asarray(v) for c, v in self.history.items()}

    def add_stage(self, result: StageResult, state: State) -> None:
        self.stages.append(result)
        self.stage_states.append({"cell_matrix": state.cell.copy(), "fractional": state.fractional.copy(),
                                  "orientations": None if state.orientations is None
                                  else state.orientations.copy()})

    def stage_state(self, k: int, like: State) -> State | None:
        """The final state of stage ``k`` (shapes and species of ``like``), if stored."""
        st = self.stage_states[k] if 0 <= k < len(self.stage_states) else None
        if st is None or "fractional" not in st:
            return None
        q = st.get("orientations")
        return State(np.asarray(st["cell_matrix"], dtype=float), np.asarray(st["fractional"], dtype=float),
                     None if q is None else np.asarray(q, dtype=float), like.species, like.shapes)


class RunFile:
    """The run's HDF5 file: every checkpoint and the final write go through :meth:`save`."""

    def __init__(self, path, spec, provenance: dict):
        self.path = path
        self.spec_json = spec.stored_json()  # self-contained: a mesh's vertices, not only its path
        self.provenance = provenance
        self.last_write = time.perf_counter()

    def save(self, record: RunRecord, state: State, summary: RunSummary, *, complete: bool,
             checkpoint: dict | None = None, analysis: dict | None = None) -> None:
        hdf5.write_run(self.path, spec_json=self.spec_json, state=state,
                       history=record.history_arrays(), summary=summary.to_dict(),
                       provenance=self.provenance, stages=[s.to_dict() for s in record.stages],
                       complete=complete, checkpoint=checkpoint, analysis=analysis,
                       stage_states=record.stage_states)
        self.last_write = time.perf_counter()


def check_same_spec(path, data: dict, spec) -> None:
    """Refuse to resume (or read back as this run) the file ``path`` if it holds a run of
    another spec than ``spec``; ``data`` is the file's contents (:func:`hdf5.read_run`).

    Raises
    ------
    granular.io.hdf5.RunFileError
        The stored spec differs (the message names the file and the first differing field).
    """
    from .spec import same_spec

    diff = same_spec(data.get("spec"), spec, source=f"{path} (stored spec)")
    if diff is not None:
        raise hdf5.RunFileError(f"{path}: holds a run of a different spec ({diff}); resume it with "
                                "the spec it was started with, or write to another file")


def read_record(data: dict, source: str = "run file",
                measures: type[StageMeasures] | None = None) -> RunRecord:
    """The :class:`RunRecord` stored in a run file (``data`` from :func:`hdf5.read_run`;
    ``measures``: the protocol's stage-measures model); a stage whose figures are missing or
    wrong is a :class:`~granular.io.hdf5.RunFileError` naming ``source`` and the stage."""
    rec = RunRecord()
    for k in range(len(data.get("stages", {}))):
        st = dict(data["stages"][str(k)])
        arrays = {key: st.pop(key) for key in ("cell_matrix", "fractional", "orientations")
                  if isinstance(st.get(key), np.ndarray)}
        try:
            rec.stages.append(StageResult.from_flat(st, measures))
        except (ValueError, TypeError, KeyError) as exc:
            raise hdf5.RunFileError(f"{source}: damaged run file: /stages/{k} {_first_problem(exc)}") from None
        rec.stage_states.append(arrays or None)
    for c in HISTORY_COLUMNS:
        rec.history[c] = list(np.asarray(data.get("history", {}).get(c, [])))
    return rec


def _first_problem(exc: Exception) -> str:
    """One line saying what is wrong (a pydantic error's first field, or the message)."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        try:
            e = errors()[0]
            loc = ".".join(str(p) for p in e["loc"])
            return f"{loc}: {e['msg']}" if loc else e["msg"]
        except Exception:  # noqa: BLE001 - fall back to the message
            pass
    if isinstance(exc, KeyError):
        return f"lacks {exc.args[0]!r}"
    return " ".join(str(exc).split())


def read_summary(data: dict, protocol_summary: type[ProtocolSummary] = ProtocolSummary) -> RunSummary:
    """The :class:`RunSummary` stored in a run file's root attributes."""
    return RunSummary.from_flat(data, protocol_summary)


def read_result(path, sim=None, data: dict | None = None) -> RunResult:
    """A run file as the :class:`RunResult` it was written with.

    Parameters
    ----------
    path : path
        The HDF5 run file.
    sim : Simulation, optional
        The built run of its spec (its shapes and protocol are used); default: built
        from the spec stored in the file.
    data : dict, optional
        The file's contents, if already read (:func:`granular.io.hdf5.read_run`).
    """
    data = hdf5.read_run(path) if data is None else data
    if sim is None:
        from . import registry
        from .spec import RunSpec

        spec = RunSpec.from_stored(data.get("spec"), source=f"{path} (stored spec)")
        shapes, protocol = spec.shapes, registry.load("protocols", spec.protocol["kind"])
    else:
        spec, shapes, protocol = sim.spec, sim.shapes, type(sim.protocol)
    summary_model = protocol.Summary
    state = hdf5.read_state(path, shapes=shapes)
    rec = read_record(data, source=str(path), measures=protocol.Measures)
    try:
        summary = read_summary(hdf5.read_attributes(path), summary_model)
    except (ValueError, TypeError, KeyError) as exc:
        raise hdf5.RunFileError(f"{path}: damaged run file: the summary (root attributes) "
                                f"{_first_problem(exc)}") from None
    result = RunResult(state.wrapped(), rec.history_arrays(), summary, rec.stages, spec)
    result.analysis = data.get("analysis", {}) or {}
    return result

