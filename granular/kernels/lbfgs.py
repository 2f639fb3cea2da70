"""The L-BFGS two-loop recursion (numba; the Python version spent ~0.2 ms per call in overhead)."""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def _dot(a, b):
    return np.dot(a, b)


@jit
def two_loop_first(S, Y, rho, slots, g):
    """The first loop of :func:`two_loop` for a general ``H0``: returns ``(q, a)``.

    ``q = (I - ρ y sᵀ)…g`` over the pairs newest first and ``a`` (m,) the
    coefficients the second loop needs (:func:`two_loop_second`).
    """
    n = g.shape[0]
    m = slots.shape[0]
    q = g.copy()
    a = np.empty(m)
    for k in range(m - 1, -1, -1):
        j = slots[k]
        a[k] = rho[j] * _dot(S[j], q)
        ak = a[k]
        Yj = Y[j]
        for i in range(n):
            q[i] -= ak * Yj[i]
    return q, a


@jit
def two_loop_second(S, Y, rho, slots, r, a):
    """The second loop of the recursion from ``r = H0 q``, in place; returns ``-r``."""
    n = r.shape[0]
    m = slots.shape[0]
    for k in range(m):
        j = slots[k]
        b = rho[j] * _dot(Y[j], r)
        c = a[k] - b
        Sj = S[j]
        for i in range(n):
            r[i] += c * Sj[i]
    for i in range(n):
        r[i] = -r[i]
    return r


@jit
def two_loop(S, Y, rho, slots, g, D):
    """``-H g`` with ``H0 = γ D``, ``γ = sᵀy/(yᵀDy)`` of the latest pair.

    ``S, Y`` (m, n) hold pairs in the circular ``slots`` order (oldest first).
    Operation order matches the textbook recursion: :func:`two_loop_first`, the diagonal
    ``H0``, :func:`two_loop_second`.
    """
    n = g.shape[0]
    q, a = two_loop_first(S, Y, rho, slots, g)
    j = slots[slots.shape[0] - 1]
    Yj = Y[j]
    yDy = 0.0
    for i in range(n):
        yDy += Yj[i] * D[i] * Yj[i]
    gamma = (1.0 / rho[j]) / yDy
    for i in range(n):
        q[i] = gamma * D[i] * q[i]
    return two_loop_second(S, Y, rho, slots, q, a)


@jit
def memory_slots(head, count, m):
    """The circular store's slots, oldest first: ``(head - count + k) mod m``, k < count."""
    slots = np.empty(count, np.int64)
    for k in range(count):
        slots[k] = (head - count + k) % m
    return slots


@jit
def direction(S, Y, rho, head, count, g, D):
    """``(d, gᵀd)``: the direction ``d = -H g`` of :func:`two_loop` over the ``count``
    pairs stored before slot ``head``, and its slope (``np.dot``, as ``g @ d``)."""
    d = two_loop(S, Y, rho, memory_slots(head, count, S.shape[0]), g, D)
    return d, _dot(g, d)


@jit
def update(x, xn, g, gn, D, S, Y, rho, head, curvature_eps):
    """Store the pair ``s = xn - x``, ``y = gn - g`` in slot ``head`` if it passes the
    curvature test ``sᵀy > curvature_eps·|s|·|y|``.

    Returns ``(stored, γ)``, ``γ = sᵀy / (yᵀ D y)`` when stored.  The operations are
    the NumPy expressions ``s @ y``, ``np.linalg.norm`` (``sqrt(x @ x)``) and
    ``y @ (D * y)``, with the same dot products.
    """
    n = x.shape[0]
    s = np.empty(n)
    y = np.empty(n)
    for i in range(n):
        s[i] = xn[i] - x[i]
        y[i] = gn[i] - g[i]
    sy = _dot(s, y)
    if not sy > curvature_eps * np.sqrt(_dot(s, s)) * np.sqrt(_dot(y, y)):
        return False, 0.0
    Sh = S[head]
    Yh = Y[head]
    t = np.empty(n)
    for i in range(n):
        Sh[i] = s[i]
        Yh[i] = y[i]
        t[i] = D[i] * y[i]
    rho[head] = 1.0 / sy
    return True, sy / _dot(y, t)
