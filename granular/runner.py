"""The stage loop of a run: minimizations, history, checkpoints, resume, summary."""
from __future__ import annotations

import sys
import time

import numpy as np

from .io import hdf5
from .simulation import HISTORY_COLUMNS, RunResult
from .state import State

SUMMARY_KEYS = ("n_grains", "density", "pressure_ext", "pressure_ratio", "max_shear_ratio",
                "iterations", "evaluations", "wall_time_s", "converged")


class ProgressDisplay:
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

    def update(self, stage: int, label: str, iteration: int, res: dict):
        if self.bar is None:
            self._open(stage, label)
        now = time.perf_counter()
        if now - self._shown < 0.2:
            return
        self._shown = now
        self.bar.set_postfix_str(
            f"φ={res['density']:.5f} p_int/p={res['pressure_ratio']:.6f} "
            f"force={res['force']:.2e} stress={res['stress']:.2e} contacts={res['n_contacts']}",
            refresh=False)
        self.bar.update(iteration - self._n)
        self._n = iteration

    def next_stage(self):
        self._shown = 0.0
        self.close()

    def close(self):
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None


def execute(sim, out=None, progress=False, resume=False) -> RunResult:
    """Run ``sim``'s protocol (see :meth:`granular.simulation.Simulation.run`)."""
    spec = sim.spec
    out = None if out is None else hdf5.check_writable(out)
    pressure = spec.stress.pressure
    tau = np.array(spec.stress.deviatoric, dtype=float)
    stages = sim.protocol.stages(pressure, tau)
    provenance = sim.provenance()
    history = {c: [] for c in HISTORY_COLUMNS}
    done: list[dict] = []
    stage_states: list[dict | None] = []
    start_stage, checkpoint = 0, None
    totals = {"iterations": 0, "evaluations": 0, "wall": 0.0}
    if resume:
        if out is None:
            raise ValueError("resume needs the run file")
        data = hdf5.read_run(out)
        if data.get("complete"):
            state = hdf5.read_state(out, shapes=sim.shapes)
            return _result_from_file(sim, data, state)
        ck = data.get("checkpoint")
        if ck is None:
            raise hdf5.RunFileError(f"{out}: has no checkpoint to resume from")
        done, stage_states = [], []
        for k in range(len(data.get("stages", {}))):
            st = dict(data["stages"][str(k)])
            stage_states.append({key: st.pop(key) for key in ("cell_matrix", "fractional", "orientations")
                                 if isinstance(st.get(key), np.ndarray)} or None)
            done.append(st)
        for c in HISTORY_COLUMNS:
            history[c] = list(np.asarray(data["history"].get(c, [])))
        start_stage = int(ck["stage"])
        totals = {"iterations": int(ck["iterations"]), "evaluations": int(ck["evaluations"]),
                  "wall": float(ck["wall_time_s"])}
        state = hdf5.read_state(out, shapes=sim.shapes)
        checkpoint = ck
    else:
        state = sim.initial_state()
    display = ProgressDisplay(len(stages)) if progress is True else None
    t_start = time.perf_counter() - totals["wall"]
    conv = spec.convergence
    last_write = [time.perf_counter()]

    def save(complete, state_now, ck=None, summary=None, analysis=None):
        if out is None:
            return
        summ = summary or _partial_summary(sim, done, totals, t_start)
        hdf5.write_run(out, spec_json=spec.model_dump_json(), state=state_now,
                       history={c: np.asarray(v) for c, v in history.items()},
                       summary=summ, provenance=provenance, stages=done, complete=complete,
                       checkpoint=ck, analysis=analysis, stage_states=stage_states)
        last_write[0] = time.perf_counter()

    stopped = [None]
    try:
        for k in range(start_stage, len(stages)):
            stage = sim.protocol.resolve(k, stages[k], done)
            problem = sim.problem(state, stage.pressure, stage.deviatoric, stage.cell)
            x0 = problem.x0
            opt_state = None
            base_iter = totals["iterations"]
            base_eval = totals["evaluations"]
            if checkpoint is not None and int(checkpoint["stage"]) == k and "x" in checkpoint:
                problem.restore(checkpoint["problem"])
                x0 = np.asarray(checkpoint["x"], dtype=float)
                opt_state = checkpoint.get("optimizer")
                base_iter = int(checkpoint["stage_base_iterations"])
                base_eval = int(checkpoint["stage_base_evaluations"])
            checkpoint = None

            def observer(info, k=k, stage=stage, problem=problem, base_iter=base_iter, base_eval=base_eval):
                it = base_iter + info.iteration
                totals["iterations"] = it
                totals["evaluations"] = base_eval + problem.evaluations
                res = info.check.residuals
                now = time.perf_counter()
                record = info.iteration % spec.output.history_interval == 0 or info.check.converged
                if record:
                    full = problem.residuals(info.x)
                    row = dict(full, stage=k, iteration=it, evaluations=totals["evaluations"],
                               wall_time_s=now - t_start)
                    for c in HISTORY_COLUMNS:
                        history[c].append(row[c])
                if display is not None:
                    display.update(k, stage.label, info.iteration, res)
                elif callable(progress):
                    progress(k, stage, info)
                if out is not None and now - last_write[0] >= spec.output.checkpoint_interval_s:
                    totals["wall"] = now - t_start
                    ck = {"stage": k, "x": np.asarray(info.x), "problem": problem.snapshot(),
                          "iterations": totals["iterations"], "evaluations": totals["evaluations"],
                          "wall_time_s": totals["wall"], "stage_base_iterations": base_iter,
                          "stage_base_evaluations": base_eval}
                    snap = getattr(info, "snapshot", None)
                    if snap is not None:
                        ck["optimizer"] = snap()
                    save(False, problem.caller_state(info.x), ck)
                if conv.max_wall_time_s is not None and now - t_start > conv.max_wall_time_s:
                    stop_reason[0] = f"wall time limit {conv.max_wall_time_s} s reached"
                    return True
                if record and full["cell_strain"] > spec.limits.max_cell_strain:
                    stop_reason[0] = (f"the cell stretched by a principal strain of {full['cell_strain']:.3g} "
                                      f"(> limits.max_cell_strain = {spec.limits.max_cell_strain}): the "
                                      "packing flows, no equilibrium at this stress")
                    return True
                return None

            stop_reason = [None]
            kwargs = {}
            if opt_state is not None:
                kwargs["resume"] = opt_state
            result = sim.optimizer.minimize(problem, x0, callback=observer,
                                            max_iterations=conv.max_iterations, **kwargs)
            totals["iterations"] = base_iter + result.iterations
            totals["evaluations"] = base_eval + problem.evaluations
            if stop_reason[0] and not result.converged:
                result.message = stop_reason[0]
            elif not result.converged and (n_coincident := problem.coincident_pairs(result.x)):
                result.message = (f"{n_coincident} pairs of grains have coincident "
                                  "centroids: a symmetric stationary point of the energy, not an "
                                  "equilibrium; perturb the initial state")
            summary_k = sim.stage_summary(problem, result.x, result)
            summary_k["label"] = stage.label
            summary_k["deviatoric_ext"] = np.asarray(stage.deviatoric, dtype=float).tolist()
            state = problem.caller_state(result.x)
            prev = stage_states[-1] if stage_states else None
            if prev is not None and "fractional" in prev:
                q_prev = prev.get("orientations")
                previous = State(np.asarray(prev["cell_matrix"], dtype=float),
                                 np.asarray(prev["fractional"], dtype=float),
                                 None if q_prev is None else np.asarray(q_prev, dtype=float),
                                 state.species, state.shapes)
                summary_k.update(sim.protocol.stage_measures(previous, state))
            if sim.protocol.analyses_every_stage and sim.analyses:
                for kind, res in run_analyses(sim, state, stage).items():
                    for key, val in res.items():
                        if isinstance(val, (bool, int, float, np.integer, np.floating)):
                            summary_k[f"{kind}.{key}"] = val
                sim.potential.prepare(state.shapes, state.species)
            done.append(summary_k)
            stage_states.append({"cell_matrix": state.cell.copy(), "fractional": state.fractional.copy(),
                                 "orientations": None if state.orientations is None
                                 else state.orientations.copy()})
            totals["wall"] = time.perf_counter() - t_start
            if display is not None:
                display.next_stage()
            reason = sim.protocol.should_stop(done)
            if reason:
                stopped[0] = reason
                break
            if k + 1 < len(stages):
                save(False, state, {"stage": k + 1, "iterations": totals["iterations"],
                                    "evaluations": totals["evaluations"], "wall_time_s": totals["wall"]})
    finally:
        if display is not None:
            display.close()
    summary = _partial_summary(sim, done, totals, t_start)
    summary.update(sim.protocol.summarize(done))
    if stopped[0]:
        summary["outcome"] = stopped[0]
        summary["converged"] = False
    else:
        summary["outcome"] = "completed" if summary["converged"] else "not converged"
    # the analyses see the stress of the stage that produced the final state
    k_last = max(len(done) - 1, 0)
    last_stage = sim.protocol.resolve(k_last, stages[k_last], done[:k_last])
    analysis = run_analyses(sim, state, last_stage) if sim.analyses else None
    save(True, state, None, summary, analysis)
    hist = {c: np.asarray(v) for c, v in history.items()}
    result = RunResult(state.wrapped(), hist, summary, done, spec)
    result.analysis = analysis or {}
    return result


def run_analyses(sim, state, stage) -> dict:
    """Run the spec's analyses on ``state``; results by analysis kind."""
    from .analyses.base import AnalysisInput

    sim.potential.prepare(state.shapes, state.species)
    data = AnalysisInput(state, sim.potential, stage.pressure, np.asarray(stage.deviatoric))
    return {a.kind: a.compute(data) for a in sim.analyses}


def _partial_summary(sim, done, totals, t_start) -> dict:
    last = done[-1] if done else {}
    s = {
        "n_grains": int(len(sim.species)),
        "density": last.get("density", float("nan")),
        "pressure_ext": last.get("pressure_ext", sim.spec.stress.pressure),
        "pressure_ratio": last.get("pressure_ratio", float("nan")),
        "max_shear_ratio": last.get("max_shear_ratio", float("nan")),
        "iterations": int(totals["iterations"]),
        "evaluations": int(totals["evaluations"]),
        "wall_time_s": float(time.perf_counter() - t_start),
        "converged": bool(done) and all(d.get("converged", False) for d in done),
    }
    for key in ("force_residual", "torque_residual", "stress_residual", "enthalpy", "energy",
                "n_contacts", "contact_number", "n_rattlers", "mean_contact_depth", "message",
                "cell_width_ratio"):
        if key in last:
            s[key] = last[key]
    if last.get("cell_width_ratio", np.inf) < 1.0:
        s["warning"] = (f"the cell's thinnest width is {last['cell_width_ratio']:.2f} × the largest "
                        "grain's interaction diameter: a grain can touch its own periodic images, so "
                        "the packing describes a periodic film, not bulk; use more grains")
    for key in ("modulus", "epsilon"):
        if key in sim.spec.potential:
            s[key] = sim.spec.potential[key]
    s["stages"] = len(done)
    return s


def _result_from_file(sim, data, state):
    keys = set(SUMMARY_KEYS) | {"force_residual", "torque_residual", "stress_residual", "enthalpy",
                                "energy", "n_contacts", "contact_number", "n_rattlers",
                                "mean_contact_depth", "message", "modulus", "epsilon", "stages",
                                "jamming_density", "jamming_density_error", "fit_slope", "fit_points",
                                "cell_width_ratio", "warning"}
    summary = {k: data[k] for k in keys if k in data}
    stages = [data["stages"][str(k)] for k in range(len(data.get("stages", {})))]
    hist = {c: np.asarray(v) for c, v in data.get("history", {}).items()}
    return RunResult(state.wrapped(), hist, summary, stages, sim.spec)
