"""One rounding order on every CPU (issue #13, goal 5): granular.kernels.fixed and the runs on it.

* each fixed-order function agrees with NumPy/LAPACK to rounding, on ordinary and on
  degenerate input (repeated eigenvalues, diagonal matrices, scales from 1e-150 to 1e150);
* the fixed order is the documented one (bits against a pure-Python reference of the same
  operations: numba must neither reorder the sum nor fuse a product into an FMA);
* a run is the same bits whichever BLAS kernels OpenBLAS picks: the same spec under
  ``OPENBLAS_CORETYPE`` = the CPU's own, Sandybridge (AVX, no FMA) and Prescott (SSE3), each
  in a fresh process, for spheres (compiled step) and for tetrahedra with the contact-network
  preconditioner (Python step, sparse factorization).  The test first checks that the core
  types do change BLAS's bits here; where they do not (another BLAS, another architecture)
  it skips, since it could not fail;
* the same with glibc's non-FMA ``sin``/``cos``/``pow`` (``GLIBC_TUNABLES``, as on a CPU without
  FMA): the trajectory calls none of them (granular._fixedmath).
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from granular.kernels import fixed
from granular.kernels.sparse import ldl_factor, ldl_solve3


def _python_dot(a, b):
    s = [0.0] * 8
    n = len(a)
    m = n - n % 8
    for k in range(0, m, 8):
        for r in range(8):
            s[r] += float(a[k + r]) * float(b[k + r])
    for k in range(m, n):
        s[0] += float(a[k]) * float(b[k])
    return ((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]))


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 63, 1000, 4806])
def test_dot_is_the_documented_order_and_agrees_with_blas(n):
    rng = np.random.default_rng(n)
    a, b = rng.standard_normal(n), rng.standard_normal(n)
    got = fixed.dot(a, b)
    assert np.float64(got).tobytes() == np.float64(_python_dot(a, b)).tobytes()
    assert abs(got - a @ b) <= 4 * n * np.finfo(float).eps * float(np.abs(a) @ np.abs(b)) + 1e-300
    from granular.optimizers.base import norm
    assert norm(a) == np.sqrt(fixed.dot(a, a))
    # strided views (rows and columns of a matrix) give the same numbers
    M = np.stack([a, b], axis=1)
    assert fixed.dot(M[:, 0], M[:, 1]) == got


def test_products_inverse_and_determinant_agree_with_numpy():
    rng = np.random.default_rng(4)
    for _ in range(200):
        A = rng.standard_normal((17, 3))
        B = rng.standard_normal((3, 3)) * 10.0 ** rng.uniform(-3, 3)
        np.testing.assert_allclose(fixed.mm(A, B), A @ B, rtol=1e-14, atol=1e-15 * np.abs(A).max() * np.abs(B).max())
        np.testing.assert_allclose(fixed.mm(A, B.T), A @ B.T, rtol=1e-14, atol=1e-15 * np.abs(A).max() * np.abs(B).max())
        np.testing.assert_allclose(fixed.mv(A, B[0]), A @ B[0], rtol=1e-14, atol=1e-15 * np.abs(A).max() * np.abs(B).max())
        cond = np.linalg.cond(B)
        np.testing.assert_allclose(fixed.inv3(B) @ B, np.eye(3), atol=1e-14 * cond)
        assert fixed.det3(B) == pytest.approx(np.linalg.det(B), rel=1e-12 * cond)
    # a unimodular integer matrix has an exactly integer inverse
    M = np.array([[1.0, 2.0, 0.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [4.0, 1, 0], [-1.0, 2, 1]])
    Minv = fixed.inv3(M)
    assert np.array_equal(Minv, np.rint(Minv)) and np.array_equal(Minv @ M, np.eye(3))


def _check_eigh(S):
    """Against an independent reference: the Rayleigh quotients of LAPACK's eigenvectors in
    extended precision (error quadratic in the vectors' error; LAPACK's eigenvalues themselves
    err by up to ~7 eps ‖S‖ on these matrices, Jacobi's by < 2 eps ‖S‖)."""
    w, Q = fixed.eigh3(S)
    lam, V = np.linalg.eigh(S)
    SL = S.astype(np.longdouble)
    ref = np.array([(V[:, k].astype(np.longdouble) @ SL @ V[:, k].astype(np.longdouble))
                    / (V[:, k].astype(np.longdouble) @ V[:, k].astype(np.longdouble)) for k in range(3)])
    scale = max(float(np.abs(lam).max()), np.finfo(float).tiny)
    assert np.all(np.diff(w) >= 0)
    np.testing.assert_allclose(w, np.sort(ref).astype(float), rtol=0, atol=1e-15 * scale)
    np.testing.assert_allclose(w, lam, rtol=0, atol=4e-15 * scale)
    np.testing.assert_allclose(Q.T @ Q, np.eye(3), atol=4e-15)
    np.testing.assert_allclose(S @ Q, Q * w, rtol=0, atol=4e-15 * scale)
    assert np.array_equal(fixed.eigvalsh3(S), w)


def test_jacobi_eigensolver_agrees_with_lapack_on_ordinary_and_degenerate_matrices():
    rng = np.random.default_rng(11)
    for _ in range(3000):
        M = rng.standard_normal((3, 3)) * 10.0 ** rng.uniform(-2, 2, (3, 3))
        _check_eigh(M + M.T)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    for w in ([2.0, 2.0, 2.0], [1.0, 1.0, 5.0], [-3.0, 1e-12, 1e-12], [0.0, 0.0, 0.0], [1e-150, 2e-150, 3e-150],
              [1e150, 1e150, 2e150], [-1.0, 0.0, 1.0]):
        _check_eigh((Q * np.array(w)) @ Q.T)
        _check_eigh(np.diag(w))
    _check_eigh(np.eye(3) * 7.0 + 1e-9 * np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]]))
    w, Q = fixed.eigh3(np.array([[1.0, np.nan, 0], [np.nan, 1.0, 0], [0, 0, 1.0]]))
    assert np.all(np.isnan(w))


def test_ldl_factor_solves_a_contact_laplacian_and_refuses_an_indefinite_matrix():
    from scipy.sparse import coo_matrix

    rng = np.random.default_rng(2)
    n = 300
    i = rng.integers(0, n, 900)
    j = (i + rng.integers(1, n, 900)) % n
    w = rng.random(900) + 0.1
    diag = np.bincount(i, w, n) + np.bincount(j, w, n) + 0.01
    A = coo_matrix((np.r_[-w, -w, diag], (np.r_[i, j, np.arange(n)], np.r_[j, i, np.arange(n)])), (n, n)).tocsc()
    A.sum_duplicates()
    perm = rng.permutation(n).astype(np.int64)
    B = A[perm][:, perm].tocsc()
    B.sort_indices()
    lp, li, lv, d, ok = ldl_factor(B.indptr.astype(np.int64), B.indices.astype(np.int64), B.data)
    assert ok and np.all(d > 0)
    L = coo_matrix((lv, (li, np.repeat(np.arange(n), np.diff(lp)))), (n, n)).toarray() + np.eye(n)
    np.testing.assert_allclose(L @ np.diag(d) @ L.T, B.toarray(), atol=1e-12 * diag.max())
    b = rng.standard_normal((n, 3))
    x = ldl_solve3(lp, li, lv, d, perm, b)
    np.testing.assert_allclose(A @ x, b, atol=1e-11 * np.abs(b).max())
    C = A.toarray()
    C[5, 5] = -1.0
    from scipy.sparse import csc_matrix
    C = csc_matrix(C)
    assert not ldl_factor(C.indptr.astype(np.int64), C.indices.astype(np.int64), C.data)[4]


_PROBE = textwrap.dedent("""
    import hashlib, json, sys
    import numpy as np
    import granular
    rng = np.random.default_rng(0)
    v, w = rng.standard_normal((2, 1001))
    import math
    libm = np.array([math.sin(x) for x in rng.uniform(-7, 7, 20000)])
    out = {"blas_dot": np.float64(v @ w).tobytes().hex(), "libm": hashlib.sha1(libm.tobytes()).hexdigest()}
    for name, spec in json.loads(sys.argv[1]).items():
        r = granular.run(granular.RunSpec.from_data(spec))
        st = r.state
        out[name] = hashlib.sha1(st.fractional.tobytes() + st.cell.tobytes()
                                 + (b"" if st.orientations is None else st.orientations.tobytes())).hexdigest()
        out[name + "_it"] = int(r.summary["iterations"])
    print(json.dumps(out))
""")

_SCENES = {
    "spheres": {"seed": 3, "grains": [{"shape": {"kind": "sphere", "diameter": 1.0}, "count": 60},
                                      {"shape": {"kind": "sphere", "diameter": 1.4}, "count": 60}],
                "potential": {"kind": "harmonic"}, "cell": {"kind": "variable"},
                "stress": {"pressure": 1e-4}, "initial": {"kind": "random", "density": 0.001},
                "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 1500}},
    "tetrahedra_contacts": {"seed": 2, "grains": [{"shape": {"kind": "tetrahedron", "volume": 1.0}, "count": 24}],
                            "potential": {"kind": "overlap-volume"}, "cell": {"kind": "variable"},
                            "stress": {"pressure": 1e-4}, "initial": {"kind": "random", "density": 0.001},
                            "optimizer": {"kind": "lbfgs", "precondition": "contacts", "contacts_every": 5},
                            "convergence": {"force": 1e-8, "stress": 1e-8, "max_iterations": 600}},
}


#: glibc's tunable that hides CPU features from its function selection: its sin, cos, pow and
#: exp then take their non-FMA versions, as on a CPU without FMA and AVX2
NO_FMA_LIBM = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX"


def _probe(coretype, glibc=None):
    env = dict(os.environ, GRANULAR_THREADS="1")
    env.pop("GLIBC_TUNABLES", None)
    if glibc:
        env["GLIBC_TUNABLES"] = glibc
    if coretype:
        env["OPENBLAS_CORETYPE"] = coretype
    else:
        env.pop("OPENBLAS_CORETYPE", None)
    out = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(_SCENES)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="OPENBLAS_CORETYPE names x86-64 kernels")
def test_a_run_is_the_same_bits_whichever_blas_kernels_openblas_picks():
    runs = {ct: _probe(ct) for ct in ("", "Sandybridge", "Prescott")}
    if len({r["blas_dot"] for r in runs.values()}) < 2:
        pytest.skip("OPENBLAS_CORETYPE does not change BLAS's rounding here (the test could not fail)")
    first = runs[""]
    assert first["spheres_it"] > 500 and first["tetrahedra_contacts_it"] > 200
    for ct, r in runs.items():
        for name in _SCENES:
            assert r[name] == first[name], (ct, name)


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64") or platform.libc_ver()[0] != "glibc",
                    reason="GLIBC_TUNABLES selects glibc's x86-64 function versions")
def test_a_run_is_the_same_bits_whichever_libm_versions_glibc_picks():
    own, no_fma = _probe(""), _probe("", NO_FMA_LIBM)
    if own["libm"] == no_fma["libm"]:
        pytest.skip("hiding FMA from glibc does not change its sin here (the test could not fail)")
    for name in _SCENES:
        assert no_fma[name] == own[name], name


def test_fixed_functions_refuse_wrong_shapes_and_non_finite_entries():
    with pytest.raises(ValueError, match="mm"):
        fixed.mm(np.ones((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="mv"):
        fixed.mv(np.ones((4, 3)), np.ones(2))
    with pytest.raises(ValueError, match="dot"):
        fixed.dot(np.ones(3), np.ones(4))
    # any non-finite entry, in either triangle, gives NaN eigenvalues (not a rotation of NaNs)
    for idx in [(0, 2), (2, 0), (1, 1)]:
        S = np.eye(3)
        S[idx] = np.inf
        assert np.all(np.isnan(fixed.eigh3(S)[0]))


def test_fixed_math_is_libm_to_one_ulp_and_its_cube_root_is_correctly_rounded():
    import math
    from decimal import Decimal, getcontext

    from granular import _fixedmath as fm

    rng = np.random.default_rng(8)
    xs = np.concatenate([rng.uniform(-7, 7, 20000), rng.uniform(-1, 1, 5000) * 10.0 ** rng.uniform(-12, 0, 5000),
                         rng.uniform(-1e5, 1e5, 5000), [0.0, -0.0, math.pi, math.pi / 2, math.pi / 4, 1e-300]])
    for f, ref in ((fm.sin, math.sin), (fm.cos, math.cos)):
        got = np.array([f(float(x)) for x in xs])
        want = np.array([ref(float(x)) for x in xs])
        assert np.abs(got.view(np.int64) - want.view(np.int64)).max() <= 1
    assert np.isnan(fm.sin(math.inf)) and np.isnan(fm.cos(math.nan))
    getcontext().prec = 50
    for u in np.concatenate([rng.uniform(1, 8, 500), 10.0 ** rng.uniform(-300, 300, 500), [8.0, 27.0, 1e-310]]):
        exact = float(Decimal(float(u)) ** (Decimal(1) / Decimal(3)))
        assert fm.cbrt(float(u)) == exact and fm.cbrt(-float(u)) == -exact
    assert fm.cbrt(0.0) == 0.0 and fm.cbrt(math.inf) == math.inf and math.isnan(fm.cbrt(math.nan))


def test_compiled_fixed_math_is_the_python_one():
    """The kernels call the same functions compiled (register_jitable): the same bits."""
    from granular import _fixedmath as fm
    from granular.kernels.rotation import compose_rotvec

    rng = np.random.default_rng(9)
    u = rng.random((3, 2000))
    from granular.kernels.rotation import sincos_quaternions

    q = sincos_quaternions(u[0], u[1], u[2])
    two_pi = 2 * np.pi
    for k in range(0, 2000, 97):
        w = [np.sqrt(u[0, k]) * fm.cos(two_pi * u[2, k]), np.sqrt(1 - u[0, k]) * fm.sin(two_pi * u[1, k])]
        assert q[k, 0] == (w[0] if w[0] >= 0 else -w[0]) and abs(q[k, 1]) == abs(w[1])
    omega = rng.normal(size=(50, 3))
    qr = compose_rotvec(omega, np.tile([1.0, 0, 0, 0], (50, 1)))
    for k in range(50):
        ox, oy, oz = (float(v) for v in omega[k])
        th = float(np.sqrt(ox * ox + oy * oy + oz * oz))
        c = fm.cos(0.5 * th)
        s = fm.sin(0.5 * th) / th
        # exp(ω) ⊗ identity with the kernel's operations, in Python floats: the same bits
        w = c * 1.0 - (s * ox) * 0.0 - (s * oy) * 0.0 - (s * oz) * 0.0
        x = c * 0.0 + (s * ox) * 1.0 + (s * oy) * 0.0 - (s * oz) * 0.0
        y = c * 0.0 - (s * ox) * 0.0 + (s * oy) * 1.0 + (s * oz) * 0.0
        z = c * 0.0 + (s * ox) * 0.0 - (s * oy) * 0.0 + (s * oz) * 1.0
        nrm = float(np.sqrt(w * w + x * x + y * y + z * z))
        assert qr[k].tolist() == [w / nrm, x / nrm, y / nrm, z / nrm]
