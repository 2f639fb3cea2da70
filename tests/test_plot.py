"""`granular plot`: figures of run files."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("matplotlib")

CLI = [sys.executable, "-m", "granular.cli"]


def _run(tmp_path, name, **extra):
    spec = {"seed": 3, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 16},
                                  {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 16}],
            "stress": {"pressure": 1e-3}, "convergence": {"force": 1e-6, "stress": 1e-6}, **extra}
    sp = tmp_path / f"{name}.json"
    sp.write_text(json.dumps(spec))
    out = tmp_path / f"{name}.h5"
    subprocess.run(CLI + ["run", str(sp), "--out", str(out), "--quiet"], check=False)
    return out


def _is_png(path):
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_history_rdf_shear_ladder_figures(tmp_path):
    run = _run(tmp_path, "plain")
    subprocess.run(CLI + ["analyze", str(run), "rdf"], check=True, capture_output=True)
    for fig in ("history", "rdf"):
        out = tmp_path / f"{fig}.png"
        p = subprocess.run(CLI + ["plot", str(run), fig, "--out", str(out)], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        assert _is_png(out)
    shear = _run(tmp_path, "shear", protocol={"kind": "oscillatory-shear", "amplitude": 2e-3, "periods": 1,
                                              "steps_per_period": 6})
    out = tmp_path / "shear.png"
    assert subprocess.run(CLI + ["plot", str(shear), "shear", "--out", str(out)]).returncode == 0
    assert _is_png(out)
    ladder = _run(tmp_path, "ladder", protocol={"kind": "pressure-ladder", "steps": 2, "fit_points": 3})
    out = tmp_path / "ladder.png"
    assert subprocess.run(CLI + ["plot", str(ladder), "ladder", "--out", str(out)]).returncode == 0
    assert _is_png(out)


def test_plot_of_the_wrong_kind_is_a_clear_error(tmp_path):
    run = _run(tmp_path, "plain")
    p = subprocess.run(CLI + ["plot", str(run), "shear", "--out", str(tmp_path / "x.png")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not a shear-protocol run" in p.stderr and "Traceback" not in p.stderr
