"""Linear algebra with one rounding order on every CPU (issue #13, goal 5).

NumPy's ``@``, ``np.dot``, ``np.linalg.norm``, ``inv``, ``eigh`` and ``solve`` (and numba's
versions of them) call BLAS and LAPACK.  OpenBLAS picks its kernels per CPU at run time
(``DYNAMIC_ARCH``): an AVX-512, an AVX2 and an SSE kernel sum a dot product in different
orders and use FMA or not, so the same run gives other bits, and after a few thousand
iterations another packing, on another CPU type (measured with ``OPENBLAS_CORETYPE``,
docs/performance.md, "The same spec and seed on another CPU").  The functions here replace
them on every path that feeds a trajectory.  Each is a plain loop whose operations are
fixed by the source: numba compiles with ``fastmath`` off, so LLVM may vectorize but never
reorders a sum or fuses a product into an FMA unless :func:`~granular.kernels.lattice.fma`
asks for it (and ``llvm.fma`` is exactly rounded on every CPU, in hardware or in libm).

* :func:`dot`: eight partial sums by index modulo 8, combined as a fixed
  binary tree (as fast as BLAS at the optimizer's sizes).
* :func:`mm`: ``A @ B`` for an inner dimension of 3, each entry the FMA chain
  ``fma(a₂b₂, fma(a₁b₁, a₀b₀))`` that OpenBLAS's FMA kernels compute (so the bits of
  before are kept on those CPUs).
* :func:`inv3`, :func:`det3`: the adjugate over the cofactor expansion.
* :func:`eigh3`, :func:`eigvalsh3`: cyclic Jacobi for a symmetric 3×3 matrix (eigenvalues
  ascending, eigenvectors as columns; high relative accuracy).
"""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .lattice import fma


@jit
def dot(a, b):
    """``Σ_k a_k b_k`` of two 1-d float64 arrays of equal length, in a fixed order."""
    if a.shape[0] != b.shape[0]:
        raise ValueError("dot: the two vectors differ in length")
    n = a.shape[0]
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    m = n - n % 8
    for k in range(0, m, 8):
        s0 += a[k] * b[k]
        s1 += a[k + 1] * b[k + 1]
        s2 += a[k + 2] * b[k + 2]
        s3 += a[k + 3] * b[k + 3]
        s4 += a[k + 4] * b[k + 4]
        s5 += a[k + 5] * b[k + 5]
        s6 += a[k + 6] * b[k + 6]
        s7 += a[k + 7] * b[k + 7]
    for k in range(m, n):
        s0 += a[k] * b[k]
    return ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))


@jit
def mm(A, B):
    """``A @ B`` for float64 ``A`` (n, 3) and ``B`` (3, m): the FMA chain per entry."""
    if A.shape[1] != 3 or B.shape[0] != 3:
        raise ValueError("mm: A must be (n, 3) and B (3, m)")
    n = A.shape[0]
    m = B.shape[1]
    C = np.empty((n, m))
    for i in range(n):
        a0 = A[i, 0]
        a1 = A[i, 1]
        a2 = A[i, 2]
        for j in range(m):
            C[i, j] = fma(a2, B[2, j], fma(a1, B[1, j], a0 * B[0, j]))
    return C


@jit
def mv(A, x):
    """``A @ x`` for float64 ``A`` (n, 3) and ``x`` (3,): the FMA chain per entry."""
    if A.shape[1] != 3 or x.shape[0] != 3:
        raise ValueError("mv: A must be (n, 3) and x (3,)")
    n = A.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = fma(A[i, 2], x[2], fma(A[i, 1], x[1], A[i, 0] * x[0]))
    return out


@jit
def det3(a):
    """``det a`` of a 3×3 float64 matrix (cofactor expansion along the first row)."""
    c0 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c1 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c2 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    return a[0, 0] * c0 + a[0, 1] * c1 + a[0, 2] * c2


@jit
def inv3(a):
    """``a⁻¹`` of a 3×3 float64 matrix (adjugate over the determinant).

    A singular matrix gives ``inf``/``nan`` entries, where LAPACK would raise; callers that can
    meet one test the determinant first."""
    out = np.empty((3, 3))
    out[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    out[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    out[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    out[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    out[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    out[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    out[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    out[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    out[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    d = a[0, 0] * out[0, 0] + a[0, 1] * out[1, 0] + a[0, 2] * out[2, 0]
    r = 1.0 / d
    for i in range(3):
        for j in range(3):
            out[i, j] *= r
    return out


@jit
def _rotate(a, i, j, k, l, s, tau):
    g = a[i, j]
    h = a[k, l]
    a[i, j] = g - s * (h + g * tau)
    a[k, l] = h + s * (g - h * tau)


@jit
def eigh3(g):
    """Eigenvalues (ascending) and eigenvectors (columns) of a symmetric 3×3 float64 matrix.

    Reads the upper triangle (LAPACK's ``eigh`` reads the lower one: the two agree for the
    exactly symmetric matrices every caller passes).

    Cyclic Jacobi rotations (the ``jacobi`` of Numerical Recipes, ch. 11.1) on the upper
    triangle until the off-diagonal part is exactly zero or negligible against the diagonal;
    at most 50 sweeps (3×3 matrices need 4–6).  Non-finite input gives NaN eigenvalues."""
    a = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a[i, j] = g[i, j]
    v = np.eye(3)
    d = np.empty(3)
    b = np.empty(3)
    z = np.zeros(3)
    for i in range(3):
        for j in range(3):
            if not np.isfinite(a[i, j]):
                return np.full(3, np.nan), np.eye(3)
        d[i] = a[i, i]
        b[i] = a[i, i]
    for sweep in range(50):
        sm = abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2])
        if sm == 0.0:
            break
        tresh = 0.2 * sm / 9.0 if sweep < 3 else 0.0
        for p in range(2):
            for q in range(p + 1, 3):
                gg = 100.0 * abs(a[p, q])
                if sweep > 3 and abs(d[p]) + gg == abs(d[p]) and abs(d[q]) + gg == abs(d[q]):
                    a[p, q] = 0.0
                elif abs(a[p, q]) > tresh:
                    hh = d[q] - d[p]
                    if abs(hh) + gg == abs(hh):
                        t = a[p, q] / hh
                    else:
                        theta = 0.5 * hh / a[p, q]
                        t = 1.0 / (abs(theta) + np.sqrt(1.0 + theta * theta))
                        if theta < 0.0:
                            t = -t
                    c = 1.0 / np.sqrt(1.0 + t * t)
                    s = t * c
                    tau = s / (1.0 + c)
                    hh = t * a[p, q]
                    z[p] -= hh
                    z[q] += hh
                    d[p] -= hh
                    d[q] += hh
                    a[p, q] = 0.0
                    for j in range(p):
                        _rotate(a, j, p, j, q, s, tau)
                    for j in range(p + 1, q):
                        _rotate(a, p, j, j, q, s, tau)
                    for j in range(q + 1, 3):
                        _rotate(a, p, j, q, j, s, tau)
                    for j in range(3):
                        _rotate(v, j, p, j, q, s, tau)
        for i in range(3):
            b[i] += z[i]
            d[i] = b[i]
            z[i] = 0.0
    # ascending order, columns with them (a stable selection sort of three)
    order = np.argsort(d, kind="mergesort")
    w = np.empty(3)
    Q = np.empty((3, 3))
    for k in range(3):
        w[k] = d[order[k]]
        for i in range(3):
            Q[i, k] = v[i, order[k]]
    return w, Q


@jit
def eigvalsh3(g):
    """The eigenvalues (ascending) of a symmetric 3×3 float64 matrix (:func:`eigh3`)."""
    return eigh3(g)[0]
