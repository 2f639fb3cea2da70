"""Typed results: every protocol's summary and stage results survive the run file whole.

The contract: a finished run file, re-read (``read_result``) or resumed (``--resume`` on a
complete file), gives back exactly the summary and stage results it was written with —
for every registered protocol, including the figures only that protocol declares.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import last_json_line, run_cli, sphere_spec, write_json

import granular
from granular import registry
from granular.record import read_result
from granular.results import (RESERVED, ProtocolSummary, RunSummary, StageMeasures, StageResult)
from granular.simulation import Simulation

#: Small, quick parameters of the built-in protocols (a third party's use example_params).
SMALL = {
    "pressure-ladder": {"steps": 2, "factor": 0.5, "fit_points": 2},
    "shear-ramp": {"steps": 3, "max_ratio": 0.02},
    "oscillatory-shear": {"periods": 0.5, "steps_per_period": 4},
}


def _spec(kind: str) -> dict:
    cls = registry.load("protocols", kind)
    params = {**cls.example_params(), **SMALL.get(kind, {})}
    return sphere_spec(8, 8, seed=3, pressure=1e-3, protocol={"kind": kind, **params},
                       convergence={"force": 1e-6, "stress": 1e-6},
                       analyses=[{"kind": "contacts"}])


@pytest.mark.parametrize("kind", registry.available("protocols"))
def test_protocol_declares_its_figures(kind):
    cls = registry.load("protocols", kind)
    assert issubclass(cls.Summary, ProtocolSummary)
    assert issubclass(cls.Measures, StageMeasures)
    clash = (set(cls.Summary.model_fields) | set(cls.Measures.model_fields)) & RESERVED
    assert not clash, f"{kind}: figures named like the common ones: {sorted(clash)}"


@pytest.mark.parametrize("kind", registry.available("protocols"))
def test_finished_file_gives_back_its_summary(kind, tmp_path):
    out = tmp_path / f"{kind}.h5"
    sim = Simulation(_spec(kind))
    first = sim.run(out=out)
    assert isinstance(first.summary, RunSummary)
    assert isinstance(first.summary.protocol, type(sim.protocol).Summary)
    assert all(isinstance(s, StageResult) for s in first.stages)
    assert first.summary["outcome"] == "completed" and first.summary["converged"]

    again = read_result(out, Simulation(_spec(kind)))
    assert again.summary.same_as(first.summary), _diff(first.summary, again.summary)
    alone = read_result(out)  # from the file alone (its stored spec)
    assert alone.summary.same_as(first.summary) and type(alone.summary.protocol) is type(first.summary.protocol)
    assert len(again.stages) == len(first.stages)
    for a, b in zip(first.stages, again.stages):
        assert b.same_as(a), _diff(a, b)

    resumed = Simulation(_spec(kind)).run(out=out, resume=True)
    assert resumed.summary.same_as(first.summary), _diff(first.summary, resumed.summary)
    assert [s.to_dict().keys() for s in resumed.stages] == [s.to_dict().keys() for s in first.stages]
    np.testing.assert_array_equal(resumed.state.fractional, first.state.fractional)


def _diff(a, b) -> str:
    da, db = a.to_dict(), b.to_dict()
    keys = sorted(set(da) | set(db))
    return "; ".join(f"{k}: {da.get(k, '<missing>')!r} vs {db.get(k, '<missing>')!r}"
                     for k in keys if not (k in da and k in db and _eq(da[k], db[k])))


def _eq(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
        return True
    return x == y


def test_resumed_shear_ramp_keeps_every_figure_on_the_command_line(tmp_path):
    """The defect of issue #12: ``--resume`` on a finished shear-ramp file dropped 15 keys
    (outcome, shear_modulus, yield_step, …) from the JSON line."""
    spec = write_json(tmp_path / "ramp.json", _spec("shear-ramp"))
    out = tmp_path / "ramp.h5"
    first = run_cli("run", spec, "--out", out, "--json", "--quiet")
    assert first.returncode in (0, 1), first.stderr
    again = run_cli("run", "--resume", out, "--json", "--quiet")
    assert again.returncode == first.returncode, again.stderr
    a, b = last_json_line(first.stdout), last_json_line(again.stdout)
    a.pop("wall_time_s")
    b.pop("wall_time_s")
    for key in ("outcome", "shear_modulus", "yield_step", "shear_strain", "stages"):
        assert key in b, key
    assert a == b


def test_results_read_by_attribute_and_by_key():
    res = granular.run(_spec("pressure-ladder"))
    s = res.summary
    assert s.density == s["density"] == dict(s)["density"]
    assert s["jamming_density"] == s.protocol.jamming_density
    assert "jamming_density" in s.keys()
    assert s.get("no-such-figure", 7) == 7
    with pytest.raises(KeyError):
        s["no-such-figure"]
    st = res.stages[0]
    assert st["label"] == st.label == "jam"
    assert st.analysis == {}  # a ladder runs its analyses on the final state only
    assert res.analysis["contacts"]["n_contacts"] == s["n_contacts"]
    with pytest.raises((TypeError, ValueError)):  # frozen: results are values
        s.density = 0.0  # type: ignore[misc]


def test_undeclared_protocol_figure_is_an_error():
    class Loose(ProtocolSummary):
        a: float = 1.0

    with pytest.raises(ValueError):
        Loose(a=1.0, b=2.0)


def test_stage_measures_and_analysis_scalars_round_trip():
    st = StageResult.model_validate(dict(
        label="t1", converged=True, message="converged", iterations=3, evaluations=4, density=0.6,
        pressure_ext=1e-3, deviatoric_ext=[[0.0] * 3] * 3, pressure_ratio=1.0, max_shear_ratio=0.0,
        force_residual=1e-9, torque_residual=0.0, stress_residual=1e-9, enthalpy=1.0, energy=0.5,
        n_contacts=10, mean_contact_depth=1e-3, contact_number=5.0, n_rattlers=1,
        cell=np.eye(3).tolist(), stress_int=np.eye(3).tolist(), cell_width_ratio=2.0,
        measures={"nonaffine_rms": float("nan")}, analysis={"nematic.S2": 0.25, "contacts.n_rattlers": 2}))
    back = StageResult.from_flat(st.to_dict())
    assert back.same_as(st)
    assert back.analysis == {"nematic.S2": 0.25, "contacts.n_rattlers": 2}
    assert math.isnan(back["nonaffine_rms"])


def test_files_of_older_versions_stay_readable(tmp_path):
    """Run files written before ``optimizer.max_iterations`` was retired hold it in their
    stored spec; reading, resuming and analysing them must still work."""
    import h5py

    out = tmp_path / "old.h5"
    first = granular.run(_spec("hydrostatic"), out=out)
    with h5py.File(out, "r+") as f:
        stored = json.loads(f.attrs["spec"])
        stored["optimizer"]["max_iterations"] = 1_000_000
        f.attrs["spec"] = json.dumps(stored)
    assert read_result(out).summary.same_as(first.summary)
    again = run_cli("run", "--resume", out, "--json", "--quiet")
    assert again.returncode == 0, again.stderr
    ana = run_cli("analyze", out, "stress", "--json")
    assert ana.returncode == 0, ana.stderr


def test_text_that_looks_like_json_reads_back_as_text(tmp_path):
    """A stop reason is free text (an observer's); one that looks like JSON must not be
    decoded (or make the file unreadable) when read back."""
    from granular.loop import Run

    for text in ("[1, 2]", '{"a": 1}', "null", '"quoted"'):
        out = tmp_path / "json-like.h5"
        run = Run(Simulation(_spec("hydrostatic")), out=out)
        run.attach(lambda ev, t=text: t if ev.info.iteration >= 3 else None)
        first = run.run()
        assert first.stages[0].message == text
        again = read_result(out)
        assert again.stages[0].message == text and again.summary["message"] == text
        assert again.summary.same_as(first.summary)


def test_mapping_view_behaves_like_the_old_dicts():
    res = granular.run(_spec("pressure-ladder"))
    s = res.summary
    assert list(s) == s.keys() and all(s[k] is not None or k in type(s.protocol).model_fields for k in s)
    json.dumps(dict(s))  # plain values
    assert {k: s[k] for k in s} == s.to_dict()
    # every declared protocol figure is a key, None where not computed (``null`` in --json)
    assert set(type(s.protocol).model_fields) <= set(s.keys())
    dumped = s.model_dump()
    assert dumped["protocol"]["jamming_density"] == s["jamming_density"]  # not dropped


def test_a_failed_fit_keeps_its_keys(tmp_path):
    from granular.protocols.ladder import LadderSummary

    summ = RunSummary(n_grains=1, density=0.5, pressure_ext=1.0, pressure_ratio=1.0, max_shear_ratio=0.0,
                      iterations=1, evaluations=1, wall_time_s=0.1, converged=False,
                      stages=1).with_protocol(LadderSummary())
    assert "jamming_density" in summ and summ["jamming_density"] is None
    back = RunSummary.from_flat(summ.to_dict(), LadderSummary)
    assert back.same_as(summ)


def test_reading_with_the_wrong_model_is_an_error():
    from granular.protocols.ladder import LadderSummary

    summ = RunSummary(n_grains=1, density=0.5, pressure_ext=1.0, pressure_ratio=1.0, max_shear_ratio=0.0,
                      iterations=1, evaluations=1, wall_time_s=0.1, converged=True,
                      stages=1).with_protocol(LadderSummary(jamming_density=0.6))
    with pytest.raises(ValueError):
        RunSummary.from_flat(summ.to_dict())  # the plain model does not declare jamming_density


def test_measures_are_validated_by_the_protocols_model():
    from granular.protocols.shear import RearrangementMeasures

    flat = {"label": "t1", "converged": True, "message": "m", "iterations": 1, "evaluations": 1,
            "density": 0.5, "pressure_ext": 1.0, "deviatoric_ext": [[0.0] * 3] * 3, "pressure_ratio": 1.0,
            "max_shear_ratio": 0.0, "force_residual": 0.0, "torque_residual": 0.0, "stress_residual": 0.0,
            "enthalpy": 0.0, "energy": 0.0, "n_contacts": 0, "mean_contact_depth": 0.0,
            "contact_number": 0.0, "n_rattlers": 0, "cell": np.eye(3).tolist(),
            "stress_int": np.eye(3).tolist(), "cell_width_ratio": 2.0,
            "nonaffine_rms": 0.1, "nonaffine_max": 0.2, "rotation_rms": 0.0}
    st = StageResult.from_flat(flat, RearrangementMeasures)
    assert st.measures == {"nonaffine_rms": 0.1, "nonaffine_max": 0.2, "rotation_rms": 0.0}
    with pytest.raises(ValueError):
        StageResult.from_flat({**flat, "undeclared": 1.0}, RearrangementMeasures)


def test_reserved_names_cover_the_file_and_the_methods():
    assert {"spec", "complete", "provenance", "keys", "values", "items", "get"} <= RESERVED
