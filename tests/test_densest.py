"""The densest-packing search: its spec, its schedule, what it finds at one or two grains per
cell, that the best of the starts is kept (and is the run's final state), and that an
interrupted search resumes without losing a finished start."""
from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import EXAMPLES, last_json_line, run_cli, write_json

from granular import registry
from granular.analyses.overlap_free import overlap_free_expansion
from granular.loop import Run
from granular.protocols.densest import FREE_KEY, DensestPacking
from granular.record import read_result
from granular.simulation import Simulation
from granular.spec import RunSpec, SpecError

KIND = "densest-packing"
#: π/√18, the density of fcc (and hcp): the densest packing of spheres (Hales).
FCC = math.pi / math.sqrt(18.0)


@pytest.fixture(autouse=True, scope="module")
def _registered():
    """The protocol through its entry point; registered in-process where the installed
    metadata predates it (pyproject.toml names it; a reinstall makes it an entry point)."""
    ours = KIND not in registry.available("protocols")
    if ours:
        registry.register("protocols", KIND, DensestPacking)
    yield
    if ours:
        registry.unregister("protocols", KIND)


def _spec(shape, count=1, seed=1, pressure=1e-2, tol=1e-8, initial=None, **protocol):
    spec = {"seed": seed, "grains": [{"shape": shape, "count": count}], "stress": {"pressure": pressure},
            "convergence": {"force": tol, "stress": tol, "max_iterations": 20000},
            "protocol": {"kind": KIND, **protocol}}
    if initial is not None:
        spec["initial"] = initial
    return spec


TET = {"kind": "tetrahedron"}


# --------------------------------------------------------------------------- spec
@pytest.mark.parametrize("bad", [{"starts": 0}, {"cycles": 0}, {"relax_factor": 1.0}, {"relax_factor": 0.0},
                                 {"relax_steps": 0}, {"relax_factor": 1e-4, "relax_steps": 10},
                                 {"record_density": 1.5}, {"starts": "2"}, {"no_such": 1}])
def test_bad_parameters_are_refused(bad):
    with pytest.raises(SpecError):
        RunSpec.from_data(_spec(TET, **bad))


def test_a_file_start_is_refused_for_several_starts_only(tmp_path):
    start = tmp_path / "start.h5"
    Simulation(_spec(TET, starts=1, relax_steps=1)).run(out=start)
    with pytest.raises(SpecError, match="seeded starts"):
        RunSpec.from_data(_spec(TET, starts=2, initial={"kind": "file", "path": str(start)}))
    RunSpec.from_data(_spec(TET, starts=1, initial={"kind": "file", "path": str(start)}))


def test_the_schedule():
    proto = registry.create("protocols", {"kind": KIND, "starts": 3, "cycles": 2, "relax_steps": 4,
                                          "relax_factor": 0.1})
    st = proto.stages(1e-2, np.zeros((3, 3)))
    assert len(st) == 3 * 2 * 5 == 3 * proto.stages_per_start
    assert [s.start for s in st if s.start is not None] == [0, 1, 2]
    assert all(st[k].start == k // 10 for k in (0, 10, 20))
    ends = [k for k, s in enumerate(st) if s.analyses]
    assert ends == [4, 9, 14, 19, 24, 29] and all(proto.where(k)[2] for k in ends)
    assert [proto.where(k)[:2] for k in (0, 5, 9, 10, 29)] == [(0, 0), (0, 1), (0, 1), (1, 0), (2, 1)]
    np.testing.assert_allclose([s.pressure for s in st[:5]], [1e-2, 1e-3, 1e-4, 1e-5, 1e-6], rtol=1e-12)
    assert st[5].pressure == 1e-2 and st[5].label == "s0c1.push"
    assert proto.random_starts == 3


# --------------------------------------------------------------------------- what it finds
def test_cubes_tile_space():
    """One cube per cell: the search reaches the tiling, φ_free within 1e-3 of 1 (and never
    above 1, which no packing of hard cubes exceeds)."""
    res = Simulation(_spec({"kind": "cube"}, starts=2, relax_steps=7, tol=1e-6)).run()
    s = res.summary
    assert 1.0 - 1e-3 < s["best_density_overlap_free"] <= 1.0 + 1e-12
    assert all(v <= 1.0 + 1e-12 for v in s["start_densities"])


def test_one_sphere_per_cell_finds_fcc_with_a_strained_start():
    """One sphere per cell: the densest lattice is fcc, π/√18.  From a cubic cell the start is
    a symmetric stationary point (simple cubic, π/6); a strained start cell breaks it."""
    sph = {"kind": "sphere", "diameter": 1.0}
    found = Simulation(_spec(sph, starts=3, relax_steps=4,
                             initial={"kind": "random", "cell_strain": 0.3})).run().summary
    assert found.converged
    assert all(FCC - 1e-6 < v <= FCC + 1e-12 for v in found["start_densities"])
    cubic = Simulation(_spec(sph, starts=1, relax_steps=4)).run().summary
    assert cubic["best_density_overlap_free"] == pytest.approx(math.pi / 6, rel=1e-6)


def test_one_tetrahedron_per_cell_finds_the_best_lattice():
    """Hoylman (1970): the densest lattice packing of tetrahedra has φ = 18/49."""
    s = Simulation(_spec(TET, starts=2, relax_steps=8, tol=1e-6, record_density=18 / 49)).run().summary
    assert 18 / 49 * (1 - 1e-6) < s["best_density_overlap_free"] <= 18 / 49 * (1 + 1e-9)
    assert s["starts_within_half_percent_of_record"] == 1.0
    # one grain per cell touches its own images by design: no "periodic film" warning
    assert s["cell_width_ratio"] < 1.0 and "warning" not in s


# --------------------------------------------------------------------------- best of the starts
def test_the_best_start_is_the_maximum_and_the_final_state(tmp_path):
    spec = _spec(TET, count=2, starts=3, relax_steps=3, tol=1e-6, record_density=0.5)
    out = tmp_path / "d.h5"
    sim = Simulation(spec)
    res = sim.run(out=out)
    s = res.summary
    ends = [st.analysis[FREE_KEY] for st in res.stages if FREE_KEY in st.analysis]
    assert len(ends) == 3 and s["start_densities"] == ends
    assert s["best_density_overlap_free"] == max(ends)
    k = s["best_stage"]
    assert res.stages[k].analysis[FREE_KEY] == max(ends) and s["best_start"] == ends.index(max(ends))
    assert s["best_seed"] == spec["seed"] + s["best_start"]
    # the run's final state (and its figures) are the best packing's, in memory and in the file
    assert s.density == res.stages[k].density == s["best_soft_density"]
    assert s["best_cell"] == res.stages[k].cell
    lam = overlap_free_expansion(res.state, sim.evaluator)["scale"]
    assert res.state.density / lam ** 3 == pytest.approx(max(ends), rel=1e-11)
    back = read_result(out)
    np.testing.assert_array_equal(back.state.fractional, res.state.fractional)
    np.testing.assert_array_equal(back.state.cell, res.state.cell)
    assert back.summary.same_as(s)
    within = sum(v >= 0.995 * 0.5 for v in ends) / 3
    assert s["starts_within_half_percent_of_record"] == within


def test_a_start_is_repeated_by_its_seed():
    """``best_seed`` with ``starts = 1`` repeats that start bit for bit."""
    many = Simulation(_spec(TET, count=2, starts=3, relax_steps=2, tol=1e-6)).run()
    seed = many.summary["best_seed"]
    one = Simulation(_spec(TET, count=2, seed=seed, starts=1, relax_steps=2, tol=1e-6)).run()
    assert one.summary["best_density_overlap_free"] == many.summary["best_density_overlap_free"]
    np.testing.assert_array_equal(one.state.fractional, many.state.fractional)


# --------------------------------------------------------------------------- resume
def test_resume_keeps_every_finished_start(tmp_path):
    spec = _spec(TET, count=2, starts=3, relax_steps=2, tol=1e-6)
    ref = Simulation(spec).run()
    out = tmp_path / "d.h5"
    run = Run(Simulation(spec), out=out)
    per = run.sim.protocol.stages_per_start
    gen = run.irun()
    for ev in gen:  # leave in the middle of the third start, after its first stage
        if ev.stage > 2 * per:
            break
    gen.close()
    again = Run(Simulation(spec), out=out, resume=True)
    seen = []
    again.attach(lambda ev: seen.append(ev.stage))
    res = again.run()
    assert min(seen) >= 2 * per  # the two finished starts were not run again
    s = res.summary
    assert s["start_densities"] == ref.summary["start_densities"]
    assert s["best_density_overlap_free"] == ref.summary["best_density_overlap_free"]
    for a, b in zip(res.stages, ref.stages):
        assert a.iterations == b.iterations and a.analysis == b.analysis
    np.testing.assert_array_equal(res.state.fractional, ref.state.fractional)


def test_resume_inside_a_fresh_start_is_bit_identical(tmp_path):
    """Stopped during the first stage of a later start (a mid-stage checkpoint), the resumed
    search ends bit for bit where an uninterrupted one does."""
    from granular.loop import Checkpoints

    spec = _spec(TET, count=2, starts=2, relax_steps=1, tol=1e-6)
    ref = Simulation(spec).run()
    out = tmp_path / "d.h5"
    run = Run(Simulation(spec), out=out)
    per = run.sim.protocol.stages_per_start
    (ck_observer,) = [o for o in run.observers if isinstance(o, Checkpoints)]
    gen = run.irun()
    for ev in gen:
        if ev.stage == per and ev.info.iteration == 19:
            ck_observer.interval_s = 0.0  # the next iteration writes a checkpoint
        if ev.stage == per and ev.info.iteration == 20:
            break
    gen.close()
    from granular.io.hdf5 import read_run

    ck = read_run(out)["checkpoint"]
    assert int(ck["stage"]) == per and "x" in ck
    res = Run(Simulation(spec), out=out, resume=True).run()
    np.testing.assert_array_equal(res.state.fractional, ref.state.fractional)
    assert res.summary["start_densities"] == ref.summary["start_densities"]
    assert [s.iterations for s in res.stages] == [s.iterations for s in ref.stages]


# --------------------------------------------------------------------------- examples, CLI
def test_examples_are_valid_specs():
    files = sorted((EXAMPLES / "densest").glob("*.json"))
    assert len(files) >= 5
    for f in files:
        spec = RunSpec.from_file(f)
        assert spec.protocol["kind"] == KIND and spec.protocol["record_density"] is not None


def test_command_line_run_and_analyze(tmp_path):
    if registry.info("protocols", KIND).source != registry.ENTRY_POINT:
        pytest.skip("densest-packing is not an installed entry point yet (reinstall: pip install -e .)")
    spec = write_json(tmp_path / "d.json", _spec(TET, starts=2, relax_steps=4, tol=1e-6))
    out = tmp_path / "d.h5"
    run = last_json_line(run_cli("run", spec, "--out", out, "--json", "--quiet", check_rc=0).stdout)
    assert run["best_density_overlap_free"] == max(run["start_densities"])
    ana = last_json_line(run_cli("analyze", out, "overlap-free-density", "--json", check_rc=0).stdout)
    assert ana["overlap-free-density"]["density_overlap_free"] == pytest.approx(run["best_density_overlap_free"], rel=1e-11)
