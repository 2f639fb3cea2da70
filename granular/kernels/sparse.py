"""Sparse triangular solves with three right-hand sides (numba), for a factorized preconditioner.

SuperLU's own ``solve`` costs several times the flops of its factors at the sizes of a
packing's contact network (its supernodal dense kernels do not pay for a graph Laplacian's
thin supernodes), so :class:`~granular.optimizers.precon.ContactPreconditioner` keeps the
factors ``L``, ``U`` (CSC, strict parts and diagonals apart, :func:`strict_part`) and solves
with :func:`lu_solve3`: column-oriented, one pass over each factor for the three lattice
components, the order of operations fixed (serial, bit-identical for any thread count).
"""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def strict_part(ptr, idx, val, lower):
    """The strictly lower (``lower``) or upper part of a CSC triangle and its diagonal.

    Returns ``(ptr, idx, val, diagonal)``: the CSC arrays of the strict part, entries in
    their stored order, and the diagonal values; ``diagonal[j]`` is NaN where column ``j``
    stores no diagonal entry (the caller refuses such a factor).
    """
    n = ptr.shape[0] - 1
    count = 0
    for j in range(n):
        for p in range(ptr[j], ptr[j + 1]):
            i = idx[p]
            if (lower and i > j) or (not lower and i < j):
                count += 1
    sptr = np.empty(n + 1, np.int64)
    sidx = np.empty(count, np.int64)
    sval = np.empty(count)
    diag = np.full(n, np.nan)
    q = 0
    for j in range(n):
        sptr[j] = q
        for p in range(ptr[j], ptr[j + 1]):
            i = idx[p]
            if i == j:
                diag[j] = val[p]
            elif (lower and i > j) or (not lower and i < j):
                sidx[q] = i
                sval[q] = val[p]
                q += 1
    sptr[n] = q
    return sptr, sidx, sval, diag


@jit(inline=True)
def _eliminate_column(z, j, ptr, idx, val, diag):
    """Column ``j`` of a triangular solve: ``z_j /= d_j``, then ``z_i -= v z_j`` over the
    column's strict entries in their stored order (three right-hand sides)."""
    d = diag[j]
    z0 = z[j, 0] / d
    z1 = z[j, 1] / d
    z2 = z[j, 2] / d
    z[j, 0] = z0
    z[j, 1] = z1
    z[j, 2] = z2
    for p in range(ptr[j], ptr[j + 1]):
        i = idx[p]
        v = val[p]
        z[i, 0] -= v * z0
        z[i, 1] -= v * z1
        z[i, 2] -= v * z2


@jit
def lu_solve3(l_ptr, l_idx, l_val, l_diag, u_ptr, u_idx, u_val, u_diag, perm_r, perm_c, b):
    """``x = A⁻¹ b`` for ``Pr A Pc = L U`` (SuperLU's convention), ``b`` (n, 3).

    ``*_ptr, *_idx, *_val`` are the CSC arrays of the strict parts of ``L`` (lower) and
    ``U`` (upper) (:func:`strict_part`), ``*_diag`` their diagonals;
    ``(Pr b)[perm_r[i]] = b[i]`` and ``x[i] = (Pc⁻¹ x)[perm_c[i]]``.  Each column's
    operations (``z_j /= d_j``, then ``z_i -= v z_j`` over the column's entries in order)
    are those of the textbook column-oriented substitution, for each right-hand side.
    """
    n = b.shape[0]
    z = np.empty((n, 3))
    for i in range(n):
        r = perm_r[i]
        z[r, 0] = b[i, 0]
        z[r, 1] = b[i, 1]
        z[r, 2] = b[i, 2]
    for j in range(n):   # L z' = z, column by column
        _eliminate_column(z, j, l_ptr, l_idx, l_val, l_diag)
    for j in range(n - 1, -1, -1):   # U y = z', columns from the last
        _eliminate_column(z, j, u_ptr, u_idx, u_val, u_diag)
    x = np.empty((n, 3))
    for i in range(n):
        r = perm_c[i]
        x[i, 0] = z[r, 0]
        x[i, 1] = z[r, 1]
        x[i, 2] = z[r, 2]
    return x
