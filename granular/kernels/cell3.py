"""Small 3×3 cell algebra in numba (NumPy's per-call overhead dominates at this size)."""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .fixed import eigh3, eigvalsh3, mm as mm3   # mm3: ``A @ B``, each entry the FMA chain


@jit
def geometry(g):
    """From a metric ``g``: ``h = g^(1/2)``, ``h⁻¹``, ``g⁻¹``, ``V = sqrt(det g)``,
    eigenvalues ``λ`` of ``h`` and eigenvectors ``Q`` (columns).  ``V = -1`` if
    ``g`` is not finite or not positive definite."""
    for a in range(3):
        for b in range(3):
            if not np.isfinite(g[a, b]):
                return np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), -1.0, np.zeros(3), np.eye(3)
    mu, Q = eigh3(g)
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
    M = -mm3(hinv, virial.T)
    G = 0.5 * (M + M.T)
    Gp = mm3(mm3(Q.T, G), Q)
    for a in range(3):
        for b in range(3):
            Gp[a, b] /= lam[a] + lam[b]
    X = mm3(mm3(Q, Gp), Q.T)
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
    A = mm3(h, h0inv)
    ev = eigvalsh3(mm3(A.T, A))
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
    ev = eigvalsh3(s)
    return max(abs(ev[0]), abs(ev[2]))


# --------------------------------------------------------------------------------------
# the variable cell's 3×3 algebra (granular.cells.metric.VariableCell), written as the
# NumPy expressions it replaces: every product ``A @ B`` is BLAS's FMA chain
# (:mod:`granular.kernels.lattice`), every elementwise step the same IEEE operation in
# the same order, so the results are NumPy's bits (checked in tests/test_fused.py)
# --------------------------------------------------------------------------------------
@jit(inline=True)
def _sym6(x, diag):
    """``diag·I + 2x`` (``x`` the six strain variables ``xx, yy, zz, yz, xz, xy``) as
    ``_EYE + 2.0 * _sym(x)``: ``1.0 + 2x`` on the diagonal, ``0.0 + 2x`` off it."""
    E = np.empty((3, 3))
    E[0, 0] = diag + 2.0 * x[0]
    E[1, 1] = diag + 2.0 * x[1]
    E[2, 2] = diag + 2.0 * x[2]
    E[1, 2] = E[2, 1] = 0.0 + 2.0 * x[3]
    E[0, 2] = E[2, 0] = 0.0 + 2.0 * x[4]
    E[0, 1] = E[1, 0] = 0.0 + 2.0 * x[5]
    return E


#: the six strain variables' entries (xx, yy, zz, yz, xz, xy) and their weights in ``tr(·)``
_ROWS6 = (0, 1, 2, 1, 0, 0)
_COLS6 = (0, 1, 2, 2, 2, 1)
_WEIGHTS6 = (1.0, 1.0, 1.0, 2.0, 2.0, 2.0)


@jit
def variable_metric(hr, xc):
    """``g = h_r (I + 2ε) h_r``, symmetrized (``0.5 (g + gᵀ)``)."""
    g = mm3(mm3(hr, _sym6(xc, 1.0)), hr)
    out = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            out[a, b] = 0.5 * (g[a, b] + g[b, a])
    return out


@jit
def variable_direction(hr, dxc):
    """``δg = 2 h_r δε h_r`` (``(2 h_r) @ δε @ h_r``)."""
    E = np.empty((3, 3))
    E[0, 0] = dxc[0]
    E[1, 1] = dxc[1]
    E[2, 2] = dxc[2]
    E[1, 2] = E[2, 1] = dxc[3]
    E[0, 2] = E[2, 0] = dxc[4]
    E[0, 1] = E[1, 0] = dxc[5]
    return mm3(mm3(2.0 * hr, E), hr)


@jit
def variable_gradient(hr, D):
    """``∂H/∂ε = w ∘ (2 h_r D h_r)`` at ``xx, yy, zz, yz, xz, xy`` (``w`` 1 on the diagonal, 2 off it)."""
    A = mm3(mm3(2.0 * hr, D), hr)
    out = np.empty(6)
    out[0] = 1.0 * A[0, 0]
    out[1] = 1.0 * A[1, 1]
    out[2] = 1.0 * A[2, 2]
    out[3] = 2.0 * A[1, 2]
    out[4] = 2.0 * A[0, 2]
    out[5] = 2.0 * A[0, 1]
    return out


@jit
def variable_residuals(hr, D, ginv, pressure, V):
    """``|(h_r D h_r)_ab| / (½ p V sqrt(B_aa B_bb))``, ``B = h_r g⁻¹ h_r``, at the six entries."""
    A = mm3(mm3(hr, D), hr)
    B = mm3(mm3(hr, ginv), hr)
    scale = 0.5 * pressure * V
    out = np.empty(6)
    for k in range(6):
        a = _ROWS6[k]
        b = _COLS6[k]
        out[k] = abs(A[a, b]) / (scale * np.sqrt(B[a, a] * B[b, b]))
    return out


@jit
def strain_radius(hinv, dg):
    """Largest principal strain rate ``ρ(sym(½ h⁻¹ δg h⁻¹))`` of a metric direction ``δg``."""
    return spectral_radius_sym(mm3(mm3(0.5 * hinv, dg), hinv))


@jit
def variable_curvature(hr, ginv, bulk):
    """``VariableCell.curvature``: ``w ∘ bulk ∘ B_aa B_bb`` at the six entries, ``B = h_r g⁻¹ h_r``
    (``((w·bulk)·B_aa)·B_bb``, the order of ``_WEIGHTS * bulk * d[_ROWS] * d[_COLS]``)."""
    B = mm3(mm3(hr, ginv), hr)
    out = np.empty(6)
    for k in range(6):
        out[k] = _WEIGHTS6[k] * bulk * B[_ROWS6[k], _ROWS6[k]] * B[_COLS6[k], _COLS6[k]]
    return out
