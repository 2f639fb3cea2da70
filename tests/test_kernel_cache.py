"""The kernels' on-disk cache is stamped with the contents of every module of the package, not
only the kernel's own file (granular._numba._KernelCache): a kernel that calls another is
recompiled when the callee's file changes, instead of being loaded with the old callee compiled in."""
import json
import os
import subprocess
import sys
import textwrap

import pytest
from numba.core.caching import NullCache

from granular import _numba
from granular.kernels import clip, fused_poly

PROBE = textwrap.dedent("""
    import json, os, sys
    import granular._numba as gn
    if len(sys.argv) > 2:
        gn._SOURCES_STAMP = (("kernels/clip.py", "edited-" + sys.argv[2]),)   # as if a source changed
    sys.path.insert(0, os.path.dirname(sys.argv[1]))
    import probe_kern as mod
    mod.twice(3.0)
    print(json.dumps({"hits": sum(mod.twice.stats.cache_hits.values()),
                      "misses": sum(mod.twice.stats.cache_misses.values())}))
""")


def _probe(tmp_path, *extra):
    out = subprocess.run([sys.executable, str(tmp_path / "probe.py"), str(tmp_path / "probe_kern.py"), *extra],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_every_kernel_cache_covers_the_kernel_sources():
    names = {name for name, _ in _numba.kernel_sources_stamp()}
    assert {"kernels/clip.py", "kernels/fused_poly.py", "kernels/pairs.py", "_numba.py", "_fixedmath.py",
            "geometry.py"} <= {n.replace(os.sep, "/") for n in names}
    for kernel in (clip.overlap_pair_loop, fused_poly.poly_evaluate):
        if isinstance(kernel._cache, NullCache):
            pytest.skip("numba cannot cache here (no writable cache location)")
        assert isinstance(kernel._cache, _numba._KernelCache)
        own, sources = kernel._cache._cache_file._source_stamp
        assert sources == _numba.kernel_sources_stamp()


def test_the_stamp_follows_the_contents_of_the_sources(tmp_path, monkeypatch):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    monkeypatch.setattr(_numba, "_kernel_sources", lambda: [str(a), str(b)])

    def stamp():
        monkeypatch.setattr(_numba, "_SOURCES_STAMP", None)
        return _numba.kernel_sources_stamp()

    first = stamp()
    assert len(first) == 2
    os.utime(a, (1.0, 1.0))                 # touched, not changed: the same stamp
    assert stamp() == first
    b.write_text("y = 3\n")                # the same size, other contents
    assert stamp() != first


def test_a_changed_kernel_source_recompiles_a_kernel_of_another_file(tmp_path):
    (tmp_path / "probe_kern.py").write_text("from granular._numba import jit\n\n\n@jit\ndef twice(x):\n    return 2.0 * x\n")
    (tmp_path / "probe.py").write_text(PROBE)
    assert _probe(tmp_path) == {"hits": 0, "misses": 1}        # compiled and stored
    assert _probe(tmp_path) == {"hits": 1, "misses": 0}        # loaded: the same sources
    assert _probe(tmp_path, "1") == {"hits": 0, "misses": 1}   # another kernel source: recompiled
    assert _probe(tmp_path, "1") == {"hits": 1, "misses": 0}
