"""One compiled L-BFGS iteration for harmonic spheres in a variable cell (issue #13, goal 2).

:func:`sphere_lbfgs_step` is :meth:`granular.optimizers.lbfgs.LBFGS.step` (diagonal
preconditioner refreshed every iteration) on :class:`granular.enthalpy.EnthalpyProblem` with
harmonic spheres, a variable cell and no deviatoric stress, written as one numba call: the
diagonal preconditioner, the two-loop direction, the step caps, the line search and every
evaluation of ``H`` and its gradient in it, the curvature pair update.  It calls the same
kernels the Python path calls (``variable_metric``, ``geometry``, ``harmonic_lattice``,
``metric_derivative``, ``variable_gradient``, ``floored_inverse_stiffness``,
``max_displacement``, ``strain_radius``, ``two_loop``, ``trial_point``, the pair update) and
writes the Python glue between them as the same IEEE operations in the same order, so an
iteration gives the Python path's bits (checked by ``tests/test_fused_step.py``).

Whatever the compiled step does not cover it leaves to Python without side effects
(status ≠ 0): a Verlet list that must be rebuilt, a non-finite value, a degenerate cell, a
non-descent direction, a line search that does not end in its usual way.  The caller then
runs the Python step from the same state, which does the same arithmetic.
"""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .cell3 import (floored_inverse_stiffness, geometry, max_displacement, max_row_norm,
                    metric_derivative, strain_radius, variable_curvature, variable_direction,
                    variable_gradient, variable_metric, variable_residuals, verlet_still_valid)
from .fixed import dot   # the fixed-order dot product (the same bits on every CPU)
from .lbfgs import line_search_advance, memory_slots, two_loop, update
from .spheres import harmonic_lattice
from .vector import all_finite, all_positive_finite, same_vector, trial_point

#: status of :func:`sphere_lbfgs_step`
DONE = 0
FALLBACK = 1

_EPS = float(np.finfo(np.float64).eps)


@jit
def no_evaluation():
    """The result of :func:`sphere_evaluate` where there is none (``ok`` False)."""
    z = np.zeros((3, 3))
    return (False, 0.0, np.empty(0), 0.0, 0, 0.0, 0.0, np.empty((0, 3)), z, np.empty(0), z, z, z, z, z,
            0.0)


@jit
def sphere_evaluate(x, n, hr, diameters, epsilon, pair_i, pair_j, pair_shift, s0, h0inv, reach, margin,
                    pressure, T):
    """``EnthalpyProblem._evaluate`` of harmonic spheres in a variable cell without deviatoric
    stress, with the current Verlet list (``ok`` False where it must be rebuilt or the cell is
    degenerate).  Returns ``(ok, H, gradient, energy, n_contacts, force_sum, bulk, forces,
    virial, stiffness, D, g, h, hinv, ginv, V)``."""
    n3 = 3 * n
    xc = x[n3:n3 + 6]
    g = variable_metric(hr, xc)
    h, hinv, ginv, V, lam, Q = geometry(g)
    if not V > 0.0:
        return no_evaluation()
    # contiguous, as the Python path hands them over (the values are the same)
    h = np.ascontiguousarray(h)
    hinv = np.ascontiguousarray(hinv)
    ginv = np.ascontiguousarray(ginv)
    Q = np.ascontiguousarray(Q)
    s = x[:n3].reshape((n, 3))
    if not verlet_still_valid(s, s0, h, h0inv, reach, margin):
        return no_evaluation()
    grad = np.empty(n3 + 6)
    gp = grad[:n3].reshape((n, 3))
    e, nc, fsum, bulk, forces, virial, stiffness = harmonic_lattice(s, diameters, h, pair_i, pair_j,
                                                                    pair_shift, epsilon, gp)
    H = e + pressure * V
    D = metric_derivative(lam, Q, hinv, virial, pressure, V, ginv, T)
    gc = variable_gradient(hr, D)
    for k in range(6):
        grad[n3 + k] = gc[k]
    return True, H, grad, e, nc, fsum, bulk, forces, virial, stiffness, D, g, h, hinv, ginv, V


@jit
def sphere_preconditioner(n, stiffness, n_contacts, bulk_x, g, ginv, hr, k0, static):
    """``EnthalpyProblem.preconditioner`` for spheres in a variable cell."""
    n3 = 3 * n
    P = np.empty(n3 + 6)
    gd = np.empty(3)
    for a in range(3):
        gd[a] = g[a, a]
    Pp = P[:n3].reshape((n, 3))
    if n_contacts > 0:
        floored_inverse_stiffness(stiffness, gd, Pp)
    else:
        for i in range(n):
            for a in range(3):
                Pp[i, a] = 1.0 / (k0 * gd[a])
    # bulk = ev.bulk_stiffness / 5.0 if ev.bulk_stiffness else 0.0; max(bulk, 1e-2 * static)
    bulk = bulk_x / 5.0 if bulk_x != 0.0 else 0.0
    lo = 1e-2 * static
    if lo > bulk:
        bulk = lo
    c = variable_curvature(hr, ginv, bulk)   # VariableCell.curvature
    for k in range(6):
        P[n3 + k] = 1.0 / c[k]
    return P


@jit
def sphere_lbfgs_step(x, f0, g0, n, hr, diameters, epsilon, pair_i, pair_j, pair_shift, s0, h0inv,
                      reach, margin, pressure, T, stiffness_x, n_contacts_x, bulk_x, g_x, ginv_x, h_x,
                      hinv_x, k0, static, disp_num, strain_limit, S, Y, rho, head, count, alpha_scale,
                      c1, c2, value_noise_ulps, max_linesearch, expand, curvature_eps):
    """One L-BFGS iteration (see the module docstring); the pair update writes slot ``head``.

    Returns ``(status, evaluations, repeats, D, xn, stored, gamma, <the evaluation at xn as
    sphere_evaluate returns it>, fmax, stress)``: ``repeats`` the trials equal to the previous
    evaluation's point (the problem's cache answers those without counting them), the last two
    the convergence check's ``max_row_norm(forces)`` and ``max(variable_residuals(...))`` at
    ``xn``.  ``status`` :data:`FALLBACK`: nothing was changed.
    """
    n3 = 3 * n
    D = sphere_preconditioner(n, stiffness_x, n_contacts_x, bulk_x, g_x, ginv_x, hr, k0, static)
    if not all_positive_finite(D) or count == 0:
        return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
    d = two_loop(S, Y, rho, memory_slots(head, count, S.shape[0]), g0, D)
    dphi0 = dot(g0, d)
    if not (np.isfinite(dphi0) and dphi0 < 0.0):
        return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
    # EnthalpyProblem.max_step: displacement and strain caps (no rotations)
    amax = np.inf
    if n:
        dmax = max_displacement(d[:n3].reshape((n, 3)), h_x)
        if dmax > 0:
            v = disp_num / dmax
            if v < amax:
                amax = v
    dg = variable_direction(hr, d[n3:n3 + 6].copy())
    emax = strain_radius(hinv_x, dg)
    if emax > 0:
        v = strain_limit / emax
        if v < amax:
            amax = v
    if not amax > 0.0:
        return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
    alpha = amax if amax < alpha_scale else alpha_scale
    # LBFGS._line_search: lo starts at (0, x, f0, dphi0); hi unset
    eps_f = value_noise_ulps * _EPS * abs(f0)
    lo_alpha, lo_x, lo_f, lo_dphi = 0.0, x, f0, dphi0
    have_hi = False
    hi_alpha, hi_f, hi_dphi = 0.0, 0.0, 0.0
    width_prev = np.inf
    nev = 0
    repeats = 0
    seen = x   # the point of the problem's latest evaluation (its cache)
    while nev < max_linesearch:
        xt, at_lo = trial_point(x, d, alpha, lo_x)
        if alpha <= lo_alpha or at_lo or (have_hi and alpha >= hi_alpha):
            break
        ev = sphere_evaluate(xt, n, hr, diameters, epsilon, pair_i, pair_j, pair_shift, s0, h0inv,
                             reach, margin, pressure, T)
        ok_eval, ft, gt = ev[0], ev[1], ev[2]
        if not ok_eval:
            return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
        nev += 1
        if same_vector(seen, xt):
            repeats += 1
        seen = xt
        if not (np.isfinite(ft) and all_finite(gt)):
            return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
        dphi = dot(gt, d)
        if not np.isfinite(dphi):
            return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
        (accept, lower, alpha, lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi,
         width_prev) = line_search_advance(alpha, ft, dphi, f0, dphi0, c1, c2, eps_f, amax, expand,
                                           lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi,
                                           width_prev)
        if lower:
            lo_x = xt
        if accept:
            stored, gamma = update(x, xt, g0, gt, D, S, Y, rho, head, curvature_eps)
            # EnthalpyProblem._core_residuals' two kernel calls, at xt
            fmax = max_row_norm(ev[7])
            cres = variable_residuals(hr, ev[10], ev[14], pressure, ev[15])
            return DONE, nev, repeats, D, xt, stored, gamma, ev, fmax, cres.max()
    return FALLBACK, 0, 0, D, x, False, 0.0, no_evaluation(), 0.0, 0.0
