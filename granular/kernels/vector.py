"""Small flat-vector helpers of the optimizer loop (NumPy's per-call overhead dominates there)."""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def all_finite(a):
    """Whether every entry of the 1-d array ``a`` is finite (``np.isfinite(a).all()``)."""
    for k in range(a.shape[0]):
        if not np.isfinite(a[k]):
            return False
    return True


@jit
def all_positive_finite(a):
    """Whether every entry of the 1-d array ``a`` is finite and > 0."""
    for k in range(a.shape[0]):
        if not (np.isfinite(a[k]) and a[k] > 0.0):
            return False
    return True


@jit
def same_vector(a, b):
    """``np.array_equal(a, b)`` for two 1-d float64 arrays, stopping at the first difference."""
    if a.shape[0] != b.shape[0]:
        return False
    for k in range(a.shape[0]):
        if a[k] != b[k]:
            return False
    return True


@jit
def trial_point(x, d, alpha, ref):
    """``x + alpha * d`` (the same IEEE operations as NumPy's) and whether it equals ``ref``."""
    n = x.shape[0]
    out = np.empty(n)
    same = ref.shape[0] == n
    for k in range(n):
        v = x[k] + alpha * d[k]
        out[k] = v
        if same and v != ref[k]:
            same = False
    return out, same


@jit
def max_abs(a):
    """``np.max(np.abs(a))`` of a 1-d array (0.0 when empty; NaN when any entry is NaN)."""
    m = 0.0
    for k in range(a.shape[0]):
        v = abs(a[k])
        if v != v:
            return v   # NaN propagates, as in np.max
        if v > m:
            m = v
    return m
