"""The documentation site: it builds strictly, the tutorial runs, the spec guide is current.

* ``mkdocs build --strict`` into a temporary folder succeeds with no warning (skipped when
  mkdocs / mkdocstrings are not installed: ``pip install -e '.[docs]'``);
* every ```python block of docs/tutorial.md runs, in order, in one namespace, in a temporary
  working directory, and every ``granular ...`` line of its ```bash blocks runs through the
  venv's ``granular`` and exits 0 (the rendering steps are skipped when matplotlib is missing);
* docs/spec.md equals what docs/gen_spec.py generates now from ``run_spec_schema()``.
"""
from __future__ import annotations

import importlib.util
import os
import re
import runpy
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import granular_cmd

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

_FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)


def code_blocks(path: Path) -> list[tuple[str, str]]:
    """``(language, code)`` of every fenced block of a Markdown file, in order."""
    return [(m.group(1), m.group(2)) for m in _FENCE.finditer(path.read_text(encoding="utf-8"))]


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def _gen_spec():
    return runpy.run_path(str(DOCS / "gen_spec.py"), run_name="gen_spec")


# --------------------------------------------------------------------------- spec guide
def test_spec_md_is_generated_from_the_schema():
    gen = _gen_spec()
    expected = gen["render"]()
    current = (DOCS / "spec.md").read_text(encoding="utf-8")
    assert current == expected, ("docs/spec.md is out of date with granular.spec.run_spec_schema(): "
                                 "run `python docs/gen_spec.py`")


def test_spec_md_covers_every_field_and_builtin_plugin():
    from granular import registry
    from granular.spec import RunSpec, run_spec_schema

    text = (DOCS / "spec.md").read_text(encoding="utf-8")
    schema = run_spec_schema()
    for field in schema["properties"]:
        assert f"| `{field}` |" in text, field
    for role in registry.GROUPS:
        for kind in registry.available(role):
            if registry.info(role, kind).distribution == "granular":
                assert f"{{#{role}-{kind}}}" in text, (role, kind)
    gen = _gen_spec()
    import json

    RunSpec.from_data(json.loads(gen["EXAMPLE"]))  # the page's example is a valid spec


# --------------------------------------------------------------------------- tutorial
def _run_granular(line: str, cwd: Path) -> None:
    argv = shlex.split(line, comments=True)
    assert argv and argv[0] == "granular", line
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(granular_cmd(*argv[1:]), cwd=cwd, capture_output=True, text=True, timeout=120,
                          env=env)
    assert proc.returncode == 0, f"`{line}` exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"


def _needs_matplotlib(code: str) -> bool:
    return "render" in code


def test_tutorial_runs(tmp_path, monkeypatch, capsys):
    blocks = [(lang, code) for lang, code in code_blocks(DOCS / "tutorial.md")
              if lang in ("python", "bash")]
    assert any(lang == "python" for lang, _ in blocks)
    assert any(lang == "bash" for lang, _ in blocks)
    have_mpl = _has("matplotlib")
    skipped = []
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__tutorial__"}
    for i, (lang, code) in enumerate(blocks):
        if _needs_matplotlib(code) and not have_mpl:
            skipped.append(i)
            continue
        if lang == "python":
            exec(compile(code, f"docs/tutorial.md (python block {i})", "exec"), namespace)
        else:
            for line in code.splitlines():
                line = line.strip()
                if line.startswith("granular "):
                    _run_granular(line, tmp_path)
    assert (tmp_path / "tet24.h5").exists() and (tmp_path / "tet24_py.h5").exists()
    if have_mpl:
        assert (tmp_path / "tet24.png").stat().st_size > 0
        assert (tmp_path / "tet24_clusters.png").stat().st_size > 0
    if skipped:
        with capsys.disabled():
            print(f"\n[test_docs] matplotlib missing: skipped the rendering blocks {skipped}")


def test_tutorial_image_exists():
    text = (DOCS / "tutorial.md").read_text(encoding="utf-8")
    for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (DOCS / target).exists(), target


# --------------------------------------------------------------------------- site
def test_mkdocs_build_strict(tmp_path):
    if not (_has("mkdocs") and _has("mkdocstrings") and _has("mkdocstrings_handlers.python")):
        pytest.skip("mkdocs / mkdocstrings[python] not installed (pip install -e '.[docs]')")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(tmp_path / "site"), "--config-file", str(ROOT / "mkdocs.yml")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    warnings = [ln for ln in log.splitlines() if "WARNING" in ln]
    assert not warnings, "\n".join(warnings)
    site = tmp_path / "site"
    for page in ("index.html", "quickstart/index.html", "tutorial/index.html", "spec/index.html",
                 "api/index.html", "plugins/index.html", "physics/index.html", "hdf5/index.html"):
        assert (site / page).exists(), page
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    for name in ("granular.spec.RunSpec", "granular.simulation.Simulation", "granular.state.State",
                 "granular.geometry.overlap", "granular.shapes.create", "granular.shapes.base.Shape",
                 "granular.potentials.base.Potential", "granular.cells.base.Cell",
                 "granular.optimizers.base.Optimizer", "granular.optimizers.base.Problem",
                 "granular.protocols.base.Protocol", "granular.broadphase.base.BroadPhase",
                 "granular.analyses.base.Analysis", "granular.io.hdf5"):
        assert f'id="{name}"' in api, name
