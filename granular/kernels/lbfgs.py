"""The L-BFGS two-loop recursion (numba; the Python version spent ~0.2 ms per call in overhead)."""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .fixed import dot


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
        a[k] = rho[j] * dot(S[j], q)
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
        b = rho[j] * dot(Y[j], r)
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
    return d, dot(g, d)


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
    sy = dot(s, y)
    if not sy > curvature_eps * np.sqrt(dot(s, s)) * np.sqrt(dot(y, y)):
        return False, 0.0
    Sh = S[head]
    Yh = Y[head]
    t = np.empty(n)
    for i in range(n):
        Sh[i] = s[i]
        Yh[i] = y[i]
        t[i] = D[i] * y[i]
    rho[head] = 1.0 / sy
    return True, sy / dot(y, t)


#: :func:`trial_verdict`: accept the trial, make it the bracket's upper end, or its lower end
ACCEPT = 0
UPPER = 1
LOWER = 2


@jit
def trial_verdict(ft, dphi, alpha, f0, dphi0, c1, c2, eps_f):
    """What the line search makes of a finite trial ``φ(α) = ft``, ``φ'(α) = dphi``:
    :data:`ACCEPT` on the Wolfe conditions (Armijo and weak curvature) or on the approximate
    Wolfe conditions of Hager & Zhang where the value did not rise above its noise ``eps_f``;
    else :data:`UPPER` where the slope is not negative or the value rose, :data:`LOWER`
    otherwise (the caller accepts a lower end at the step cap)."""
    armijo = ft <= f0 + c1 * alpha * dphi0
    if armijo and dphi >= c2 * dphi0:
        return ACCEPT
    value_ok = armijo or ft <= f0 + eps_f
    if value_ok and (2.0 * c1 - 1.0) * dphi0 >= dphi >= c2 * dphi0:
        return ACCEPT
    if dphi >= 0.0 or not value_ok:
        return UPPER
    return LOWER


@jit
def next_trial(lo_alpha, lo_f, lo_dphi, hi_alpha, hi_f, hi_dphi, hi_finite, width_prev):
    """The next trial inside the bracket ``[lo, hi]`` and the bracket's width: bisection when
    the bracket did not shrink by a third, a fifth of the way when ``hi`` is not finite, the
    secant root of the slope when it brackets, the quadratic through ``(lo, lo', hi)``
    otherwise; kept within ``[lo + 10⁻³ w, hi − 0.1 w]``."""
    width = hi_alpha - lo_alpha
    a_new = np.nan
    if width > 0.66 * width_prev:
        a_new = lo_alpha + 0.5 * width   # bracket did not shrink enough: bisect
    elif not hi_finite:
        a_new = lo_alpha + 0.2 * width
    elif hi_dphi >= 0.0 and hi_dphi > lo_dphi:
        a_new = lo_alpha - lo_dphi * width / (hi_dphi - lo_dphi)   # secant root of φ'
    else:
        # value rose while the slope stays negative: quadratic through (lo, lo', hi)
        curv = hi_f - lo_f - lo_dphi * width
        if curv > 0.0:
            a_new = lo_alpha - lo_dphi * width * width / (2.0 * curv)
    if not np.isfinite(a_new):
        a_new = lo_alpha + 0.5 * width
    # min(max(a_new, lo + 1e-3 w), hi - 0.1 w), as Python's min and max take them
    lower = lo_alpha + 1e-3 * width
    if lower > a_new:
        a_new = lower
    upper = hi_alpha - 0.1 * width
    if upper < a_new:
        a_new = upper
    return a_new, width


@jit(inline=True)
def line_search_advance(alpha, ft, dphi, f0, dphi0, c1, c2, eps_f, amax, expand, lo_alpha, lo_f, lo_dphi,
                        have_hi, hi_alpha, hi_f, hi_dphi, width_prev):
    """One finite trial of the compiled steps' line search (``LBFGS._line_search``, the same
    operations in the same order): the trial's verdict, the bracket's update and the next trial.

    Returns ``(accept, lower, alpha, lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi,
    width_prev)``: ``accept`` ends the search at this trial (on the Wolfe conditions, or at the
    step cap ``amax`` while still descending with no upper end), ``lower`` says the trial became
    the bracket's lower end (the caller keeps its point), ``alpha`` is the next trial (this one
    where ``accept``): ``expand`` times this one up to ``amax`` while no upper end is known,
    else :func:`next_trial` inside the bracket."""
    verdict = trial_verdict(ft, dphi, alpha, f0, dphi0, c1, c2, eps_f)
    accept = verdict == ACCEPT
    lower = False
    if verdict == UPPER:
        have_hi = True
        hi_alpha, hi_f, hi_dphi = alpha, ft, dphi
    elif not accept:
        lower = True
        lo_alpha, lo_f, lo_dphi = alpha, ft, dphi
        if not have_hi and alpha >= amax * (1.0 - 1e-12):
            accept = True   # at the cap, still descending
    if not accept:
        if not have_hi:
            v = expand * alpha
            alpha = v if v < amax else amax
        else:
            alpha, width_prev = next_trial(lo_alpha, lo_f, lo_dphi, hi_alpha, hi_f, hi_dphi, True, width_prev)
    return accept, lower, alpha, lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi, width_prev
