"""The run loop: a protocol's stages, each a minimization whose iterations observers watch.

The loop itself only does what every run needs — resolve a stage, build its problem,
minimize, record the stage's result — and yields after every optimizer iteration
(:meth:`Run.irun`, ASE's ``Dynamics.irun``).  Everything else attaches to it as an
:class:`Observer` (ASE's ``attach``): the convergence history, checkpoints, the progress
line, the wall-clock limit and the flow guard are observers, and so can be a user's own::

    run = Run(Simulation(spec), out="run.h5")
    run.attach(lambda ev: print(ev.stage, ev.iteration, ev.info.value), interval=100)
    for event in run.irun():      # or: result = run.run()
        ...
    result = run.result

An observer returns ``None`` to let the run go on, or a string — the reason to stop the
stage (the stage then ends unconverged with that message).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace
from typing import Callable, Iterator

import numpy as np

from ._interrupt import check as check_interrupt
from .io import hdf5
from .record import (RunFile, RunRecord, Totals, analysis_scalars, check_same_spec, read_record,
                     read_result, run_summary, stage_result)
from .results import HISTORY_COLUMNS, RunResult

#: Most re-basings of the reference cell per stage before ``σ_int ≠ σ_ext`` stops it
#: (:meth:`Run._balance`; each shrinks the mismatch by ~|τ|/G, so a jammed state needs 1–3).
MAX_REBASES = 8


@dataclass
class Iteration:
    """What observers see after each optimizer iteration.

    Attributes
    ----------
    stage : int
        Index of the stage in the protocol's schedule.
    label : str
    problem : EnthalpyProblem
        The stage's problem (``problem.residuals(info.x)``, ``problem.caller_state(info.x)``).
    info : IterationInfo
        The optimizer's iteration (``x``, ``value``, ``check`` …; ``info.iteration`` counts
        within the stage's minimization).
    iteration : int
        Iterations of the whole run so far.
    evaluations : int
        Evaluations of the whole run so far.
    elapsed : float
        Wall time of the run so far (s), resumed time included.
    record : RunRecord
        History and stage results so far.
    """

    stage: int
    label: str
    problem: object
    info: object
    iteration: int
    evaluations: int
    elapsed: float
    record: RunRecord
    _residuals: dict | None = None

    @property
    def residuals(self) -> dict:
        """The problem's full residuals at this iteration (computed once, shared by observers)."""
        if self._residuals is None:
            self._residuals = self.problem.residuals(self.info.x)
        return self._residuals


class Observer:
    """Watches a run; attach with :meth:`Run.attach`.

    Subclasses override what they need: :meth:`on_iteration` (return a reason to stop the
    stage, or ``None``), :meth:`on_stage` after each stage's result is recorded, and
    :meth:`close` when the run ends (normally or not).
    """

    def on_iteration(self, event: Iteration) -> str | None:
        return None

    def on_stage(self, run: "Run", k: int) -> None:
        return None

    def close(self) -> None:
        return None


class _Every(Observer):
    """A plain callable attached every ``interval`` iterations."""

    def __init__(self, fn: Callable[[Iteration], str | bool | None], interval: int):
        self.fn, self.interval = fn, int(interval)

    def on_iteration(self, event):
        if event.info.iteration % self.interval == 0:
            out = self.fn(event)
            if out is True:
                return "stopped by an observer"
            return out or None
        return None


class History(Observer):
    """Records a row of :data:`~granular.results.HISTORY_COLUMNS` every ``interval``
    iterations and at convergence."""

    def __init__(self, interval: int):
        self.interval = int(interval)

    def records(self, event: Iteration) -> bool:
        return event.info.iteration % self.interval == 0 or event.info.check.converged

    def on_iteration(self, event):
        if self.records(event):
            row = dict(event.residuals, stage=event.stage, iteration=event.iteration,
                       evaluations=event.evaluations, wall_time_s=event.elapsed)
            event.record.add_row(row)
        return None


class Progress(Observer):
    """A status line per stage on stderr (tqdm): iteration, density, p_int/p_ext,
    residuals, contacts, elapsed time and rate."""

    def __init__(self, total_stages: int):
        self.total = total_stages
        self.bar = None
        self._n = 0
        self._shown = 0.0

    def _open(self, stage: int, label: str):
        from tqdm import tqdm

        self.bar = tqdm(total=None, file=sys.stderr, unit="it", dynamic_ncols=True, mininterval=0.5,
                        desc=f"stage {stage + 1}/{self.total} {label}",
                        bar_format="{desc}: {n_fmt} it [{elapsed}, {rate_fmt}] {postfix}")
        self._n = 0

    def on_iteration(self, event):
        if self.bar is None:
            self._open(event.stage, event.label)
        now = time.perf_counter()
        if now - self._shown < 0.2:
            return None
        self._shown = now
        res = event.info.check.residuals
        self.bar.set_postfix_str(
            f"φ={res['density']:.5f} p_int/p={res['pressure_ratio']:.6f} "
            f"force={res['force']:.2e} stress={res['stress']:.2e} contacts={res['n_contacts']}",
            refresh=False)
        self.bar.update(event.info.iteration - self._n)
        self._n = event.info.iteration
        return None

    def on_stage(self, run, k):
        self._shown = 0.0
        self.close()

    def close(self):
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None


class _Callback(Observer):
    """``progress=callable``: ``fn(stage_index, stage, info)`` after every iteration."""

    def __init__(self, fn, stages):
        self.fn, self.stages = fn, stages

    def on_iteration(self, event):
        self.fn(event.stage, self.stages[event.stage], event.info)
        return None


class Checkpoints(Observer):
    """Writes a checkpoint to the run file at most every ``interval_s`` seconds of wall time."""

    def __init__(self, run: "Run", interval_s: float):
        self.run, self.interval_s = run, float(interval_s)

    def on_iteration(self, event):
        file = self.run.file
        now = time.perf_counter()
        if now - file.last_write < self.interval_s:
            return None
        rec = event.record
        rec.totals.wall = now - self.run.t_start
        rec.totals.cpu = time.process_time() - self.run.c_start
        ck = {"stage": event.stage, "x": np.asarray(event.info.x), "problem": event.problem.snapshot(),
              "iterations": rec.totals.iterations, "evaluations": rec.totals.evaluations,
              "wall_time_s": rec.totals.wall, "cpu_time_s": rec.totals.cpu,
              "stage_base_iterations": self.run.base_iterations,
              "stage_base_evaluations": self.run.base_evaluations}
        snap = getattr(event.info, "snapshot", None)
        if snap is not None:
            ck["optimizer"] = snap()
        file.save(rec, event.problem.caller_state(event.info.x), self.run.partial_summary(),
                  complete=False, checkpoint=ck)
        return None


class WallClock(Observer):
    """Stops the run once its wall time (resumed time included) passes ``limit_s``."""

    def __init__(self, limit_s: float):
        self.limit_s = float(limit_s)

    def on_iteration(self, event):
        if event.elapsed > self.limit_s:
            return f"wall time limit {self.limit_s} s reached"
        return None


class FlowGuard(Observer):
    """Stops a minimization whose cell stretched beyond ``max_cell_strain`` (a packing that
    flows has no equilibrium at the stress), checked where the history records."""

    def __init__(self, max_cell_strain: float, history: History):
        self.max_cell_strain, self.history = float(max_cell_strain), history

    def on_iteration(self, event):
        if self.history.records(event) and event.residuals["cell_strain"] > self.max_cell_strain:
            return (f"the cell stretched by a principal strain of {event.residuals['cell_strain']:.3g} "
                    f"(> limits.max_cell_strain = {self.max_cell_strain}): the "
                    "packing flows, no equilibrium at this stress")
        return None


class Run:
    """One run of a built :class:`~granular.simulation.Simulation`: its stages, observed.

    Parameters
    ----------
    sim : Simulation
        The built run (objects made once from the validated spec).
    out : path, optional
        The HDF5 run file (checkpoints and the final write).
    progress : bool or callable
        ``True``: a progress line on stderr; a callable: ``fn(stage_index, stage, info)``
        after each iteration.
    resume : bool
        Continue the unfinished run in ``out`` (a finished one is read back as it was).
    """

    def __init__(self, sim, out=None, progress: bool | Callable = False, resume: bool = False):
        self.sim = sim
        self.spec = sim.spec
        self.out = None if out is None else hdf5.check_writable(out)
        self.resume = bool(resume)
        if self.resume and self.out is None:
            raise ValueError("resume needs the run file")
        spec = self.spec
        self.stages = sim.protocol.stages(spec.stress.pressure, np.array(spec.stress.deviatoric, dtype=float))
        self.file = None if self.out is None else RunFile(self.out, spec, sim.provenance())
        self.record = RunRecord()
        self.result: RunResult | None = None
        self.observers: list[Observer] = []
        self.base_iterations = 0
        self.base_evaluations = 0
        self._started = False
        history = History(spec.output.history_interval)
        self.attach(history)
        if progress is True:
            self.attach(Progress(len(self.stages)))
        elif callable(progress):
            self.attach(_Callback(progress, self.stages))
        if self.file is not None:
            self.attach(Checkpoints(self, spec.output.checkpoint_interval_s))
        if spec.convergence.max_wall_time_s is not None:
            self.attach(WallClock(spec.convergence.max_wall_time_s))
        self.attach(FlowGuard(spec.limits.max_cell_strain, history))

    def attach(self, observer: Observer | Callable, interval: int = 1) -> "Run":
        """Add an observer (an :class:`Observer`, or a callable ``fn(event)`` run every
        ``interval`` iterations that may return a reason to stop); observers run in the
        order they were attached."""
        if not isinstance(observer, Observer):
            observer = _Every(observer, interval)
        self.observers.append(observer)
        return self

    # -- the loop ------------------------------------------------------------
    def run(self) -> RunResult:
        """Carry out every stage; the :class:`~granular.results.RunResult`."""
        for _ in self.irun():
            pass
        return self.result

    def irun(self) -> Iterator[Iteration]:
        """Carry out the stages, yielding after every optimizer iteration; the result is
        :attr:`result` once the generator is exhausted.

        The run file's lock (:func:`granular.io.atomic.locked`) is held throughout: a second
        run, or ``granular analyze``, on the same file is refused while this one writes it."""
        if self.out is None:
            yield from self._irun()
            return
        from .io.atomic import locked

        with locked(self.out, "run file"):
            yield from self._irun()

    def _irun(self) -> Iterator[Iteration]:
        if self._started:
            raise RuntimeError("a Run is carried out once; build a new Run to run again")
        self._started = True
        sim, spec = self.sim, self.spec
        rec = self.record
        if self.file is not None:
            self.file.last_write = time.perf_counter()  # the first checkpoint counts from here
        start_stage, checkpoint = 0, None
        if self.resume:
            data = hdf5.read_run(self.out)
            check_same_spec(self.out, data, spec)  # the Python API checks as the CLI does
            if data.get("complete"):
                self.result = read_result(self.out, sim, data)
                return
            ck = data.get("checkpoint")
            if ck is None:
                raise hdf5.RunFileError(f"{self.out}: has no checkpoint to resume from")
            rec = self.record = read_record(data, source=str(self.out),
                                            measures=type(sim.protocol).Measures)
            start_stage = int(ck["stage"])
            rec.totals = Totals(int(ck["iterations"]), int(ck["evaluations"]), float(ck["wall_time_s"]),
                                float(ck.get("cpu_time_s", float("nan"))))
            state = hdf5.read_state(self.out, shapes=sim.shapes)
            checkpoint = ck
        else:
            state = None  # the first stage's start (a protocol's seeded start, or the spec's)
        self.t_start = time.perf_counter() - rec.totals.wall
        self.c_start = time.process_time() - rec.totals.cpu
        stopped = None
        try:
            for k in range(start_stage, len(self.stages)):
                stage = sim.protocol.resolve(k, self.stages[k], rec.stages)
                mid_stage = checkpoint is not None and int(checkpoint["stage"]) == k and "x" in checkpoint
                if state is None or (stage.start is not None and not mid_stage):
                    state = sim.initial_state(stage.start)  # the first stage, or a search's next start
                problem = sim.problem(state, stage.pressure, stage.deviatoric, stage.cell)
                x0, opt_state = problem.x0, None
                self.base_iterations = rec.totals.iterations
                self.base_evaluations = rec.totals.evaluations
                if mid_stage:
                    problem.restore(checkpoint["problem"])
                    x0 = np.asarray(checkpoint["x"], dtype=float)
                    if x0.shape != problem.x0.shape:
                        raise hdf5.RunFileError(f"{self.out}: damaged run file: /checkpoint/x has "
                                                f"shape {x0.shape}, the run needs {problem.x0.shape}")
                    opt_state = checkpoint.get("optimizer")
                    self.base_iterations = int(checkpoint["stage_base_iterations"])
                    self.base_evaluations = int(checkpoint["stage_base_evaluations"])
                checkpoint = None
                result, reason = yield from self._minimize(k, stage, problem, x0, opt_state)
                problem, result, reason = yield from self._balance(k, stage, problem, result, reason)
                state = self._finish_stage(k, stage, problem, result, reason)
                for obs in self.observers:
                    obs.on_stage(self, k)
                stopped = sim.protocol.should_stop(rec.stages)
                if stopped:
                    break
                if self.file is not None and k + 1 < len(self.stages):
                    self.file.save(rec, state, self.partial_summary(), complete=False,
                                   checkpoint={"stage": k + 1, "iterations": rec.totals.iterations,
                                               "evaluations": rec.totals.evaluations,
                                               "wall_time_s": rec.totals.wall,
                                               "cpu_time_s": rec.totals.cpu})
        finally:
            for obs in self.observers:
                obs.close()
        self.result = self._finish_run(state, stopped)

    def _minimize(self, k, stage, problem, x0, opt_state):
        """Minimize one stage, yielding an :class:`Iteration` after each optimizer iteration
        (the observers have seen it); returns ``(OptimizeResult, stop reason or None)``."""
        rec = self.record
        reason = None
        limit = self.spec.convergence.iteration_limit(self.spec.n_grains)
        opt = self.sim.optimizer.iterate(problem, x0, max_iterations=limit, resume=opt_state)
        try:
            for info in opt:
                check_interrupt()   # a Ctrl-C the interpreter dropped (granular._interrupt)
                rec.totals.iterations = self.base_iterations + info.iteration
                rec.totals.evaluations = self.base_evaluations + problem.evaluations
                ev = Iteration(k, stage.label, problem, info, rec.totals.iterations,
                               rec.totals.evaluations, time.perf_counter() - self.t_start, rec)
                for obs in self.observers:
                    reason = obs.on_iteration(ev)
                    if reason:
                        break
                yield ev
                if reason:
                    opt.stop()
            return opt.result, reason
        finally:
            if not opt.done:
                opt.close()  # the consumer left irun(): free the optimizer (a worker thread)

    def _balance(self, k, stage, problem, result, reason):
        """σ_int = σ_ext: re-base the reference cell and minimize again until it holds.

        The deviatoric stress enters the enthalpy in reference-cell form (``T`` built from
        the cell ``h0`` at the start of the minimization), so a minimum has
        ``σ_int = p I + (V0/V) h h0⁻¹ τ h0⁻¹ h``: ``p I + τ`` only where the cell stayed near
        ``h0``.  After a stage with ``τ ≠ 0`` in a cell with all six metric variables free
        that converged — or, in the first stage (a start from the initial, possibly dilute
        state), that the flow guard stopped — the stage is minimized again from its end state
        (a new problem, so ``h0`` is the end cell), at most :data:`MAX_REBASES` times, until
        the re-based problem is converged where it starts (its stress residual, ``|σ_net|/p``
        per component with ``h0`` the current cell, within ``convergence.stress``).  Otherwise
        the stage ends unconverged with a message saying why.  A stage with ``τ = 0`` is
        exact in this form and is left as it was.  Returns ``(problem, result, reason)``.
        """
        sim = self.sim
        tau = np.asarray(stage.deviatoric, dtype=float)
        if not np.any(tau) or problem.cell.n_variables < 6:
            return problem, result, reason
        flow = reason is not None and reason.startswith("the cell stretched")
        if not (result.converged or (flow and k == 0)):
            return problem, result, reason
        base_iterations, base_evaluations = self.base_iterations, self.base_evaluations
        iterations, finished = result.iterations, 0   # finished: evaluations of earlier problems
        for rounds in range(MAX_REBASES + 1):
            # the state first: a new problem rebinds the (shared) cell strategy, after which
            # ``problem`` no longer maps its variables
            state = problem.caller_state(result.x)
            finished += problem.evaluations
            problem = sim.problem(state, stage.pressure, tau, stage.cell)
            result = replace(result, x=problem.x0)
            if problem.check(problem.x0).converged:
                if not result.converged:  # stopped while flowing, in balance where it stands
                    reason = None
                    result = replace(result, converged=True,
                                     message="converged (σ_int = σ_ext after re-basing the reference cell)")
                break
            if rounds == MAX_REBASES:
                sigma = problem.internal_stress(problem.x0)
                miss = float(np.max(np.abs(sigma - stage.pressure * np.eye(3) - tau)) / stage.pressure)
                head = (f"σ_int ≠ σ_ext after {MAX_REBASES} re-basings of the reference cell "
                        f"(max |σ_int − σ_ext|/p = {miss:.3g}, p_int/p = "
                        f"{np.trace(sigma) / 3 / stage.pressure:.3g}): ")
                ratio = float(np.trace(sigma) / 3 / stage.pressure)
                if k == 0 or abs(ratio - 1.0) > 0.1:
                    reason = head + ("a packing that is not jammed (a gas) cannot carry shear "
                                     "stress; jam first at the hydrostatic stress, then shear it "
                                     "(protocol oscillatory-shear or shear-ramp)")
                else:
                    # a shear step from the previous stage's balanced state: it strains again
                    # after every re-basing, i.e. it does not come to rest under this stress
                    reason = head + ("the packing does not come to rest under this shear stress "
                                     "(it keeps straining after each re-basing: it flows, e.g. "
                                     "crystal planes slide); a smaller stress step shows where")
                result = replace(result, converged=False, message=reason)
                break
            self.base_iterations = base_iterations + iterations
            self.base_evaluations = base_evaluations + finished
            result, reason = yield from self._minimize(k, stage, problem, problem.x0, None)
            iterations += result.iterations
            flow = reason is not None and reason.startswith("the cell stretched")
            if not (result.converged or (flow and k == 0)):
                break
        # the stage's totals over all its minimizations (_finish_stage adds the last problem's)
        self.base_iterations = base_iterations
        self.base_evaluations = base_evaluations + finished
        result = replace(result, iterations=iterations, evaluations=finished + problem.evaluations)
        return problem, result, reason

    def _finish_stage(self, k, stage, problem, result, reason):
        """Record stage ``k``'s result; the stage's final state (caller's frame)."""
        sim, rec = self.sim, self.record
        rec.totals.iterations = self.base_iterations + result.iterations
        rec.totals.evaluations = self.base_evaluations + problem.evaluations
        message = None
        if reason and not result.converged:
            message = reason
        elif not result.converged and (n_coincident := problem.coincident_pairs(result.x)):
            message = (f"{n_coincident} pairs of grains have coincident "
                       "centroids: a symmetric stationary point of the energy, not an "
                       "equilibrium; perturb the initial state")
        state = problem.caller_state(result.x)
        previous = rec.stage_state(len(rec.stages) - 1, state)
        measures = sim.protocol.stage_measures(previous, state) if previous is not None else None
        scalars = {}
        if sim.protocol.analyses_every_stage and sim.analyses:
            scalars = analysis_scalars(run_analyses(sim, state, stage)[0])  # a failing one: reported at the end
        if stage.analyses:  # the protocol's own (a search's overlap-free density); a failing one: absent
            scalars.update(analysis_scalars(run_analyses(sim, state, stage, sim.stage_analyses(stage.analyses))[0]))
        rec.add_stage(stage_result(problem, result.x, result, label=stage.label,
                                   deviatoric_ext=stage.deviatoric, measures=measures,
                                   analysis=scalars, message=message), state)
        rec.totals.wall = time.perf_counter() - self.t_start
        rec.totals.cpu = time.process_time() - self.c_start
        return state

    def partial_summary(self):
        """The summary of the stages so far (what a checkpoint stores)."""
        return run_summary(len(self.sim.species), self.spec, self.record.stages, self.record.totals,
                           time.perf_counter() - self.t_start,
                           warn_thin_cell=not self.sim.protocol.self_images,
                           cpu=time.process_time() - self.c_start)

    def _finish_run(self, state, stopped) -> RunResult:
        """The run's result.  The minimized state and the summary are stored first (a
        complete file), then the analyses run and the file is stored again with them: an
        analysis that fails is reported (``result.analysis_errors``, kind → message; the
        command line says so and exits 2) without losing the run, and a ``--resume`` of the
        file reads the finished run back instead of failing the same way again."""
        sim, rec = self.sim, self.record
        done = rec.stages
        converged = bool(done) and all(d.converged for d in done)
        outcome = stopped if stopped else ("completed" if converged else "not converged")
        # the final state: the last stage's, or the one the protocol picks (a search's best)
        k_final = sim.protocol.final_stage(done) if done else None
        if k_final is None or k_final == len(done) - 1:
            k_final = max(len(done) - 1, 0)
        else:
            state = rec.stage_state(int(k_final), state)
        summary = run_summary(len(sim.species), self.spec, done, rec.totals,
                              time.perf_counter() - self.t_start, protocol=sim.protocol.summarize(done),
                              outcome=outcome, stopped=bool(stopped), final=k_final,
                              warn_thin_cell=not sim.protocol.self_images,
                              cpu=time.process_time() - self.c_start)
        if self.file is not None:
            self.file.save(rec, state, summary, complete=True)
        # the analyses see the stress of the stage that produced the final state
        last_stage = sim.protocol.resolve(k_final, self.stages[k_final], done[:k_final])
        analysis, errors = run_analyses(sim, state, last_stage)
        if self.file is not None and analysis:
            self.file.save(rec, state, summary, complete=True, analysis=analysis)
        result = RunResult(state.wrapped(), rec.history_arrays(), summary, list(done), self.spec)
        result.analysis = analysis or {}
        result.analysis_errors = errors
        return result


def run_analyses(sim, state, stage, analyses=None) -> tuple[dict, dict]:
    """The spec's analyses (or ``analyses``) of ``state`` under ``stage``'s stress, each on
    its own: ``(results by kind, error message by kind)`` - one that raises does not stop the
    others."""
    from .analyses.base import AnalysisInput

    analyses = sim.analyses if analyses is None else analyses
    if not analyses:
        return {}, {}
    data = AnalysisInput(state, sim.evaluator, stage.pressure, np.asarray(stage.deviatoric))
    results, errors = {}, {}
    for a in analyses:
        try:
            results[a.kind] = a.compute(data)
        except (ValueError, ArithmeticError, IndexError, KeyError, NotImplementedError, MemoryError) as exc:
            errors[a.kind] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return results, errors


__all__ = ["Run", "Observer", "Iteration", "History", "Progress", "Checkpoints", "WallClock",
           "FlowGuard", "HISTORY_COLUMNS"]
