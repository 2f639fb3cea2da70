"""Shared fixtures and helpers of the core test suite."""
from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
#: The console script of the venv running the tests (falls back to ``python -m granular.cli``).
_SCRIPT = Path(sys.executable).with_name("granular")


def require(module: str):
    """Import ``module``, a package of granular's ``[test]`` extra.

    A missing one fails the test instead of skipping it: the README's test command installs
    the extra, so a skip would only hide a broken install.  (Only OVITO, outside the extra,
    is skipped when absent.)
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - a broken install
        pytest.fail(f"{module} is part of granular's [test] extra (pip install -e '.[test]'): {exc}",
                    pytrace=False)


def granular_cmd(*args) -> list[str]:
    """Argument vector that runs the ``granular`` command line."""
    if _SCRIPT.exists():
        return [str(_SCRIPT), *map(str, args)]
    return [sys.executable, "-m", "granular.cli", *map(str, args)]


def run_cli(*args, cwd=None, timeout=300, check_rc=None) -> subprocess.CompletedProcess:
    """Run ``granular ARGS`` in a subprocess; returns the completed process (text)."""
    env = dict(os.environ)
    env.setdefault("PYTHONHASHSEED", "0")
    proc = subprocess.run(granular_cmd(*args), capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=env)
    if check_rc is not None:
        assert proc.returncode == check_rc, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def last_json_line(stdout: str) -> dict:
    lines = [ln for ln in stdout.strip().splitlines() if ln.strip()]
    assert lines, "no output on stdout"
    return json.loads(lines[-1])


def sphere_spec(n_small: int, n_large: int, seed: int = 1, pressure: float = 1e-3, **extra) -> dict:
    """A bidisperse (1 : 1.4) sphere run spec as plain data."""
    spec = {
        "seed": seed,
        "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": n_small},
                   {"shape": {"kind": "sphere", "diameter": 1.4}, "count": n_large}],
        "stress": {"pressure": pressure},
    }
    spec.update(extra)
    return spec


def write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data, indent=2))
    return path


@pytest.fixture
def examples_dir() -> Path:
    return EXAMPLES


def rotation_matrix(rng) -> np.ndarray:
    """A uniformly random proper rotation (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q
