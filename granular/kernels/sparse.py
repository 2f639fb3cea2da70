"""Sparse LDLᵀ factorization and triangular solves with three right-hand sides (numba), for the
contact-network preconditioner (:class:`~granular.optimizers.precon.ContactPreconditioner`).

Both are serial loops whose operations are fixed by the matrix and its ordering, so a run is
the same bits for any thread count and on any CPU.  SuperLU's numeric factorization calls
BLAS kernels that OpenBLAS picks per CPU type (other rounding on another machine), and its own
``solve`` costs several times the flops of its factors at the sizes of a packing's contact
network (its supernodal dense kernels do not pay for a graph Laplacian's thin supernodes).
"""
from __future__ import annotations

import numpy as np

from .._numba import jit


# --------------------------------------------------------------------------------------
# LDLᵀ of a symmetric positive definite matrix (T. A. Davis, "Algorithm 849: a concise
# sparse Cholesky factorization package", ACM TOMS 31, 2005): the up-looking form, whose
# operations are fixed by the matrix's pattern and the ordering alone.  SuperLU's numeric
# factorization calls BLAS, whose kernels round differently per CPU type; this does not.
# --------------------------------------------------------------------------------------
@jit
def ldl_factor(ptr, idx, val):
    """``A = L D Lᵀ`` for a symmetric CSC ``A`` (n × n, both triangles or the upper one;
    entries below the diagonal are ignored).

    Returns ``(l_ptr, l_idx, l_val, d, ok)``: the strictly lower, unit-diagonal ``L`` in CSC
    (rows ascending within a column), the diagonal ``d`` and whether every pivot was
    positive and finite (``ok`` False: the matrix is not positive definite)."""
    n = ptr.shape[0] - 1
    parent = np.empty(n, np.int64)
    flag = np.empty(n, np.int64)
    lnz = np.zeros(n, np.int64)
    for k in range(n):          # symbolic: elimination tree and column counts
        parent[k] = -1
        flag[k] = k
        for p in range(ptr[k], ptr[k + 1]):
            i = idx[p]
            if i < k:
                while flag[i] != k:
                    if parent[i] == -1:
                        parent[i] = k
                    lnz[i] += 1
                    flag[i] = k
                    i = parent[i]
    l_ptr = np.empty(n + 1, np.int64)
    l_ptr[0] = 0
    for k in range(n):
        l_ptr[k + 1] = l_ptr[k] + lnz[k]
    nnz = l_ptr[n]
    l_idx = np.empty(nnz, np.int64)
    l_val = np.empty(nnz)
    d = np.empty(n)
    y = np.zeros(n)
    pattern = np.empty(n, np.int64)
    for k in range(n):
        lnz[k] = 0
    ok = True
    for k in range(n):          # numeric: row k of L from the rows above it
        top = n
        flag[k] = k
        for p in range(ptr[k], ptr[k + 1]):
            i = idx[p]
            if i <= k:
                y[i] += val[p]
                length = 0
                while flag[i] != k:
                    pattern[length] = i
                    length += 1
                    flag[i] = k
                    i = parent[i]
                while length > 0:
                    top -= 1
                    length -= 1
                    pattern[top] = pattern[length]
        dk = y[k]
        y[k] = 0.0
        while top < n:
            i = pattern[top]
            yi = y[i]
            y[i] = 0.0
            p2 = l_ptr[i] + lnz[i]
            for p in range(l_ptr[i], p2):
                y[l_idx[p]] -= l_val[p] * yi
            lki = yi / d[i]
            dk -= lki * yi
            l_idx[p2] = k
            l_val[p2] = lki
            lnz[i] += 1
            top += 1
        d[k] = dk
        if not (dk > 0.0 and np.isfinite(dk)):
            ok = False
    return l_ptr, l_idx, l_val, d, ok


@jit
def ldl_solve3(l_ptr, l_idx, l_val, d, perm, b):
    """``x = A⁻¹ b`` for ``P A Pᵀ = L D Lᵀ`` (:func:`ldl_factor` of the matrix permuted by
    ``perm``: row ``k`` of ``P A Pᵀ`` is row ``perm[k]`` of ``A``), ``b`` (n, 3): forward
    substitution by columns of ``L``, the division by ``d``, backward substitution by rows
    of ``Lᵀ``; the order of operations fixed (serial)."""
    n = b.shape[0]
    z = np.empty((n, 3))
    for k in range(n):
        r = perm[k]
        z[k, 0] = b[r, 0]
        z[k, 1] = b[r, 1]
        z[k, 2] = b[r, 2]
    for j in range(n):
        z0 = z[j, 0]
        z1 = z[j, 1]
        z2 = z[j, 2]
        for p in range(l_ptr[j], l_ptr[j + 1]):
            i = l_idx[p]
            v = l_val[p]
            z[i, 0] -= v * z0
            z[i, 1] -= v * z1
            z[i, 2] -= v * z2
    for j in range(n):
        z[j, 0] /= d[j]
        z[j, 1] /= d[j]
        z[j, 2] /= d[j]
    for j in range(n - 1, -1, -1):
        s0 = z[j, 0]
        s1 = z[j, 1]
        s2 = z[j, 2]
        for p in range(l_ptr[j], l_ptr[j + 1]):
            i = l_idx[p]
            v = l_val[p]
            s0 -= v * z[i, 0]
            s1 -= v * z[i, 1]
            s2 -= v * z[i, 2]
        z[j, 0] = s0
        z[j, 1] = s1
        z[j, 2] = s2
    x = np.empty((n, 3))
    for k in range(n):
        r = perm[k]
        x[r, 0] = z[k, 0]
        x[r, 1] = z[k, 1]
        x[r, 2] = z[k, 2]
    return x
