"""Small 3×3 cell algebra in numba (NumPy's per-call overhead dominates at this size)."""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def geometry(g):
    """From a metric ``g``: ``h = g^(1/2)``, ``h⁻¹``, ``g⁻¹``, ``V = sqrt(det g)``,
    eigenvalues ``λ`` of ``h`` and eigenvectors ``Q`` (columns).  ``V = -1`` if
    ``g`` is not positive definite."""
    mu, Q = np.linalg.eigh(g)
    if not mu[0] > 0.0:
        return np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), -1.0, mu, Q
    lam = np.sqrt(mu)
    h = np.zeros((3, 3))
    hinv = np.zeros((3, 3))
    ginv = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            sh = 0.0
            si = 0.0
            sg = 0.0
            for k in range(3):
                qq = Q[a, k] * Q[b, k]
                sh += qq * lam[k]
                si += qq / lam[k]
                sg += qq / mu[k]
            h[a, b] = sh
            hinv[a, b] = si
            ginv[a, b] = sg
    V = lam[0] * lam[1] * lam[2]
    return h, hinv, ginv, V, lam, Q


@jit
def metric_derivative(lam, Q, hinv, virial, pressure, V, ginv, T):
    """``D = X + ½ p V g⁻¹ + T`` with ``h X + X h = sym(-h⁻¹ Wᵀ)`` (exact, any ``W``)."""
    M = -(hinv @ virial.T)
    G = 0.5 * (M + M.T)
    Gp = Q.T @ G @ Q
    for a in range(3):
        for b in range(3):
            Gp[a, b] /= lam[a] + lam[b]
    X = Q @ Gp @ Q.T
    return X + 0.5 * pressure * V * ginv + T


@jit
def max_row_norm(a):
    """``max_k |a_k|`` over the rows of an (N, 3) array (0 for N = 0)."""
    m = 0.0
    for k in range(a.shape[0]):
        v = a[k, 0] * a[k, 0] + a[k, 1] * a[k, 1] + a[k, 2] * a[k, 2]
        if v > m:
            m = v
    return np.sqrt(m)


@jit
def max_displacement(ds, h):
    """``max_k |h ds_k|`` for lattice displacements ``ds`` (N, 3)."""
    m = 0.0
    for k in range(ds.shape[0]):
        x = h[0, 0] * ds[k, 0] + h[0, 1] * ds[k, 1] + h[0, 2] * ds[k, 2]
        y = h[1, 0] * ds[k, 0] + h[1, 1] * ds[k, 1] + h[1, 2] * ds[k, 2]
        z = h[2, 0] * ds[k, 0] + h[2, 1] * ds[k, 1] + h[2, 2] * ds[k, 2]
        v = x * x + y * y + z * z
        if v > m:
            m = v
    return np.sqrt(m)


@jit
def verlet_still_valid(s, s0, h, h0inv, reach, margin):
    """The Verlet criterion of :class:`granular.broadphase.base.VerletList`."""
    A = h @ h0inv
    ev = np.linalg.eigvalsh(A.T @ A)
    stretch = np.sqrt(max(ev[0], 0.0))
    m = 0.0
    for k in range(s.shape[0]):
        d0 = s[k, 0] - s0[k, 0]
        d1 = s[k, 1] - s0[k, 1]
        d2 = s[k, 2] - s0[k, 2]
        x = h[0, 0] * d0 + h[0, 1] * d1 + h[0, 2] * d2
        y = h[1, 0] * d0 + h[1, 1] * d1 + h[1, 2] * d2
        z = h[2, 0] * d0 + h[2, 1] * d1 + h[2, 2] * d2
        v = x * x + y * y + z * z
        if v > m:
            m = v
    return stretch * (reach + margin) - 2.0 * np.sqrt(m) >= reach


@jit
def floored_inverse_stiffness(stiffness, gdiag, out):
    """``out[i, a] = 1/(k_i g_aa)`` with ``k_i`` floored at a tenth of the mean of the
    positive stiffnesses; returns the floored ``k`` (N,)."""
    n = stiffness.shape[0]
    tot = 0.0
    cnt = 0
    for i in range(n):
        if stiffness[i] > 0.0:
            tot += stiffness[i]
            cnt += 1
    floor = 0.1 * tot / cnt if cnt else 1.0
    k = np.empty(n)
    for i in range(n):
        ki = stiffness[i] if stiffness[i] > floor else floor
        k[i] = ki
        for a in range(3):
            out[i, a] = 1.0 / (ki * gdiag[a])
    return k


@jit
def spectral_radius_sym(a):
    """Largest |eigenvalue| of the symmetric part of a 3×3 matrix."""
    s = 0.5 * (a + a.T)
    ev = np.linalg.eigvalsh(s)
    return max(abs(ev[0]), abs(ev[2]))
