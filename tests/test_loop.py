"""The run loop: a generator of iterations with observers attached (ASE's irun/attach)."""
from __future__ import annotations

import numpy as np
from conftest import sphere_spec

from granular.loop import FlowGuard, History, Iteration, Observer, Run, WallClock
from granular.simulation import Simulation


def _sim(**extra):
    extra.setdefault("convergence", {"force": 1e-6, "stress": 1e-6})
    return Simulation(sphere_spec(8, 8, seed=4, pressure=1e-3, **extra))


def test_irun_yields_every_iteration_and_matches_run():
    events = list((run := Run(_sim())).irun())
    assert events and all(isinstance(e, Iteration) for e in events)
    assert [e.info.iteration for e in events] == list(range(1, len(events) + 1))
    assert events[-1].iteration == run.result.summary["iterations"]
    plain = _sim().run()
    assert plain.summary["iterations"] == run.result.summary["iterations"]
    assert plain.summary["evaluations"] == run.result.summary["evaluations"]
    np.testing.assert_array_equal(plain.state.fractional, run.result.state.fractional)


def test_builtin_observers_are_attached_in_order():
    run = Run(_sim(convergence={"force": 1e-6, "stress": 1e-6, "max_wall_time_s": 100.0}))
    kinds = [type(o) for o in run.observers]
    assert kinds[0] is History and WallClock in kinds and FlowGuard in kinds
    assert kinds.index(WallClock) < kinds.index(FlowGuard)


def test_attached_callable_sees_every_interval_and_can_stop_the_stage():
    seen = []

    def watch(ev):
        seen.append(ev.info.iteration)
        return "enough" if ev.info.iteration >= 30 else None

    run = Run(_sim()).attach(watch, interval=10)
    result = run.run()
    assert seen == [10, 20, 30]
    assert result.summary["iterations"] == 30
    assert not result.summary["converged"]
    assert result.stages[0].message == "enough"
    assert result.summary["outcome"] == "not converged"


def test_observer_stage_hook_and_close():
    class Count(Observer):
        def __init__(self):
            self.iterations, self.stages, self.closed = 0, [], False

        def on_iteration(self, ev):
            self.iterations += 1

        def on_stage(self, run, k):
            self.stages.append((k, run.record.stages[k].label))

        def close(self):
            self.closed = True

    obs = Count()
    sim = _sim(protocol={"kind": "pressure-ladder", "steps": 2, "factor": 0.5, "fit_points": 2})
    result = Run(sim).attach(obs).run()
    assert obs.stages == [(0, "jam"), (1, "p1"), (2, "p2")]
    assert obs.iterations == result.summary["iterations"]
    assert obs.closed


def test_leaving_irun_early_closes_the_observers():
    class Closed(Observer):
        closed = False

        def close(self):
            Closed.closed = True

    run = Run(_sim()).attach(Closed())
    gen = run.irun()
    for ev in gen:
        if ev.info.iteration == 5:
            break
    gen.close()
    assert Closed.closed and run.result is None


def test_a_later_problem_leaves_an_earlier_one_intact():
    """Each stage's problem binds its own cell strategy: building the next one must not move
    the reference metric of the one before (its caller_state would silently change)."""
    sim = _sim()
    state = sim.initial_state()
    first = sim.problem(state, 1e-3, np.zeros((3, 3)))
    before = first.caller_state(first.x0).cell.copy()
    grown = type(state)(state.cell * 1.5, state.fractional, state.orientations, state.species, state.shapes)
    sim.problem(grown, 1e-3, np.zeros((3, 3)))
    np.testing.assert_array_equal(first.caller_state(first.x0).cell, before)
