"""Sparse triangular solves with several right-hand sides (numba), for a factorized preconditioner.

SuperLU's own ``solve`` costs several times the flops of its factors at the sizes of a
packing's contact network (its supernodal dense kernels do not pay for a graph Laplacian's
thin supernodes), so :class:`~granular.optimizers.precon.ContactPreconditioner` keeps the
factors ``L``, ``U`` (CSC) and solves with these loops: column-oriented, one pass over
each factor for all right-hand sides, the order of operations fixed (serial, bit-identical
for any thread count).
"""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def lu_solve(l_ptr, l_idx, l_val, l_diag, u_ptr, u_idx, u_val, u_diag, perm_r, perm_c, b):
    """``x = A⁻¹ b`` for ``Pr A Pc = L U`` (SuperLU's convention), ``b`` (n, k).

    ``*_ptr, *_idx, *_val`` are the CSC arrays of ``L`` (lower) and ``U`` (upper);
    ``*_diag`` the position of each column's diagonal entry in ``*_val``;
    ``(Pr b)[perm_r[i]] = b[i]`` and ``x[i] = (Pc⁻¹ x)[perm_c[i]]``.
    """
    n, k = b.shape
    z = np.empty((n, k))
    for i in range(n):
        for c in range(k):
            z[perm_r[i], c] = b[i, c]
    # L z' = z, column by column
    for j in range(n):
        d = l_val[l_diag[j]]
        for c in range(k):
            z[j, c] /= d
        for p in range(l_ptr[j], l_ptr[j + 1]):
            i = l_idx[p]
            if i > j:
                v = l_val[p]
                for c in range(k):
                    z[i, c] -= v * z[j, c]
    # U y = z', columns from the last
    for j in range(n - 1, -1, -1):
        d = u_val[u_diag[j]]
        for c in range(k):
            z[j, c] /= d
        for p in range(u_ptr[j], u_ptr[j + 1]):
            i = u_idx[p]
            if i < j:
                v = u_val[p]
                for c in range(k):
                    z[i, c] -= v * z[j, c]
    x = np.empty((n, k))
    for i in range(n):
        for c in range(k):
            x[i, c] = z[perm_c[i], c]
    return x
