"""One compiled L-BFGS iteration for convex polyhedra in a variable cell (issue #13, goal 1).

:func:`poly_lbfgs_step` is :meth:`granular.optimizers.lbfgs.LBFGS.step` (diagonal
preconditioner refreshed every iteration) on :class:`granular.enthalpy.EnthalpyProblem` with the
overlap-volume potential, a variable cell and no deviatoric stress, as one numba call: the
preconditioner (translations, rotations, cell), the two-loop direction, the displacement,
rotation and strain caps, the line search with every evaluation of ``H`` and its gradient, and
the curvature pair update.  It calls the kernels the Python path calls (``variable_metric``,
``geometry``, ``verlet_still_valid``, ``compose_rotvec``, ``to_cartesian``, ``lattice_gradient``,
``overlap_pair_loop`` or ``overlap_pair_loop_parallel``, as Python would choose), ``rotvec_gradient``, ``metric_derivative``,
``variable_gradient``, ``floored_inverse_stiffness``, the caps, ``two_loop``, the pair update)
and writes the glue between them as the same IEEE operations in the same order, so an
iteration gives the Python path's bits (``tests/test_fused_step.py``).  It removes the Python
between the kernels: ~0.3–0.4 ms per iteration at 400 tetrahedra (docs/performance.md).

Whatever it does not cover it leaves to Python without side effects (status ≠ 0): a Verlet
list that must be rebuilt, a clip that overflowed its buffers, a non-finite value, a degenerate
cell, a non-descent direction, a line search that does not end in its usual way.
"""
from __future__ import annotations

import numpy as np

from .._numba import jit
from .cell3 import (floored_inverse_stiffness, geometry, max_displacement, max_row_norm,
                    metric_derivative, strain_radius, variable_curvature, variable_direction,
                    variable_gradient, variable_metric, variable_residuals, verlet_still_valid)
from .clip import overlap_pair_loop, overlap_pair_loop_parallel
from .fixed import dot
from .lattice import lattice_gradient, to_cartesian
from .lbfgs import line_search_advance, memory_slots, two_loop, update
from .rotation import compose_rotvec, rotvec_gradient
from .vector import all_finite, all_positive_finite, same_vector, trial_point

#: status of :func:`poly_lbfgs_step`
DONE = 0
FALLBACK = 1

_EPS = float(np.finfo(np.float64).eps)


@jit
def no_poly_evaluation():
    """The result of :func:`poly_evaluate` where there is none (``ok`` False)."""
    z = np.zeros((3, 3))
    e = np.empty((0, 3))
    return (False, 0.0, np.empty(0), 0.0, 0, 0.0, 0.0, e, e, z, np.empty(0), z, z, z, z, z, 0.0)


@jit
def poly_evaluate(x, n, oriented, q_full, q_ref, hr, voff, verts, foff, normals, offsets, goff, gvmap,
                  gnbr, gflab, sp_volume, sp_radius, species, modulus, pair_i, pair_j, pair_shift, s0,
                  h0inv, reach, margin, pressure, T, par, res, status, per_pair):
    """``EnthalpyProblem._evaluate`` of polyhedra (overlap volume) in a variable cell without
    deviatoric stress, with the current Verlet list (``ok`` False where it must be rebuilt, the
    cell is degenerate or a clip overflowed).  ``par``: the pair loop shared among numba's threads
    (:func:`~granular.kernels.clip.overlap_pair_loop_parallel`, ``res``/``status`` its work
    buffers; the same bits as the serial loop).  ``per_pair`` is ``False`` from the caller: a
    run-time value, so that numba calls the pair loops with the signature the Python path
    compiles and caches (a literal ``False`` would compile another copy of each).  Returns ``(ok, H, gradient, energy, n_contacts,
    force_sum, bulk, forces, torques, virial, stiffness, D, g, h, hinv, ginv, V)``."""
    n3 = 3 * n
    nr = oriented.shape[0]
    r3 = 3 * nr
    xc = x[n3 + r3:n3 + r3 + 6].copy()
    g = variable_metric(hr, xc)
    h, hinv, ginv, V, lam, Q = geometry(g)
    if not V > 0.0:
        return no_poly_evaluation()
    h = np.ascontiguousarray(h)
    hinv = np.ascontiguousarray(hinv)
    ginv = np.ascontiguousarray(ginv)
    Q = np.ascontiguousarray(Q)
    s = x[:n3].reshape((n, 3))
    if not verlet_still_valid(s, s0, h, h0inv, reach, margin):
        return no_poly_evaluation()
    omega = x[n3:n3 + r3].reshape((nr, 3))
    q = q_full.copy()                                  # EnthalpyProblem.orientations
    qr = compose_rotvec(omega, q_ref)
    for m in range(nr):
        for c in range(4):
            q[oriented[m], c] = qr[m, c]
    positions = np.empty((n, 3))                      # BoundPotential.evaluate_lattice: r = s hᵀ
    to_cartesian(s, h, positions)
    # BoundOverlapVolume._run's choice, made by the caller: both loops give the same bits
    if par:
        out = overlap_pair_loop_parallel(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                                         sp_volume, sp_radius, species, positions, q, h, pair_i, pair_j,
                                         pair_shift, modulus, res, status, per_pair)
    else:
        out = overlap_pair_loop(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                                sp_volume, sp_radius, species, positions, q, h, pair_i, pair_j,
                                pair_shift, modulus, per_pair)
    e, forces, torques, virial, nc, fsum, _, _, nover, stiffness, bulk = out
    if nover != 0:
        return no_poly_evaluation()
    grad = np.empty(n3 + r3 + 6)
    lattice_gradient(forces, h, grad[:n3].reshape((n, 3)))   # −F h
    tq = np.empty((nr, 3))
    for m in range(nr):
        for a in range(3):
            tq[m, a] = -torques[oriented[m], a]
    gr = rotvec_gradient(omega.copy(), tq)
    for m in range(nr):
        for a in range(3):
            grad[n3 + 3 * m + a] = gr[m, a]
    H = e + pressure * V
    D = metric_derivative(lam, Q, hinv, virial, pressure, V, ginv, T)
    gc = variable_gradient(hr, D)
    for k in range(6):
        grad[n3 + r3 + k] = gc[k]
    return True, H, grad, e, nc, fsum, bulk, forces, torques, virial, stiffness, D, g, h, hinv, ginv, V


@jit
def poly_preconditioner(n, oriented, radii, stiffness, n_contacts, bulk_x, g, ginv, hr, k0, static):
    """``EnthalpyProblem.preconditioner`` for oriented grains in a variable cell."""
    n3 = 3 * n
    nr = oriented.shape[0]
    r3 = 3 * nr
    P = np.empty(n3 + r3 + 6)
    gd = np.empty(3)
    for a in range(3):
        gd[a] = g[a, a]
    Pp = P[:n3].reshape((n, 3))
    if n_contacts > 0:
        k = floored_inverse_stiffness(stiffness, gd, Pp)
    else:
        k = np.full(n, k0)
        for i in range(n):
            for a in range(3):
                Pp[i, a] = 1.0 / (k0 * gd[a])
    for m in range(nr):                               # 1/(k_i R_i²), three times
        i = oriented[m]
        R = radii[i]
        v = 1.0 / (k[i] * R * R)
        for a in range(3):
            P[n3 + 3 * m + a] = v
    bulk = bulk_x / 5.0 if bulk_x != 0.0 else 0.0
    lo = 1e-2 * static
    if lo > bulk:
        bulk = lo
    c = variable_curvature(hr, ginv, bulk)
    for k6 in range(6):
        P[n3 + r3 + k6] = 1.0 / c[k6]
    return P


@jit
def poly_lbfgs_step(x, f0, g0, n, oriented, q_full, q_ref, radii, hr, voff, verts, foff, normals, offsets,
                    goff, gvmap, gnbr, gflab, sp_volume, sp_radius, species, modulus, pair_i, pair_j,
                    pair_shift, s0, h0inv, reach, margin, pressure, T, stiffness_x, n_contacts_x, bulk_x, g_x, ginv_x, h_x, hinv_x, k0, static, disp_num,
                    rotation_limit, strain_limit, S, Y, rho, head, count, alpha_scale, c1, c2,
                    value_noise_ulps, max_linesearch, expand, curvature_eps, par, res, status,
                    per_pair):
    """One L-BFGS iteration (see the module docstring); the pair update writes slot ``head``.

    Returns ``(status, evaluations, repeats, D, xn, stored, gamma, <the evaluation at xn as
    poly_evaluate returns it>, fmax, tmax, stress)``: ``repeats`` the trials equal to the
    previous evaluation's point, the last three the convergence check's ``max_row_norm`` of the
    forces and of the torques and ``max(variable_residuals(...))`` at ``xn``.  ``status``
    :data:`FALLBACK`: nothing was changed.
    """
    n3 = 3 * n
    nr = oriented.shape[0]
    r3 = 3 * nr
    D = poly_preconditioner(n, oriented, radii, stiffness_x, n_contacts_x, bulk_x, g_x, ginv_x, hr, k0,
                            static)
    if not all_positive_finite(D) or count == 0:
        return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
    d = two_loop(S, Y, rho, memory_slots(head, count, S.shape[0]), g0, D)
    dphi0 = dot(g0, d)
    if not (np.isfinite(dphi0) and dphi0 < 0.0):
        return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
    # EnthalpyProblem.max_step: displacement, rotation and strain caps
    amax = np.inf
    if n:
        dmax = max_displacement(d[:n3].reshape((n, 3)), h_x)
        if dmax > 0:
            v = disp_num / dmax
            if v < amax:
                amax = v
    if nr:
        wmax = max_row_norm(d[n3:n3 + r3].reshape((nr, 3)))
        if wmax > 0:
            v = rotation_limit / wmax
            if v < amax:
                amax = v
    dg = variable_direction(hr, d[n3 + r3:n3 + r3 + 6].copy())
    emax = strain_radius(hinv_x, dg)
    if emax > 0:
        v = strain_limit / emax
        if v < amax:
            amax = v
    if not amax > 0.0:
        return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
    alpha = amax if amax < alpha_scale else alpha_scale
    # LBFGS._line_search: lo starts at (0, x, f0, dphi0); hi unset
    eps_f = value_noise_ulps * _EPS * abs(f0)
    lo_alpha, lo_x, lo_f, lo_dphi = 0.0, x, f0, dphi0
    have_hi = False
    hi_alpha, hi_f, hi_dphi = 0.0, 0.0, 0.0
    width_prev = np.inf
    nev = 0
    repeats = 0
    seen = x
    while nev < max_linesearch:
        xt, at_lo = trial_point(x, d, alpha, lo_x)
        if alpha <= lo_alpha or at_lo or (have_hi and alpha >= hi_alpha):
            break
        ev = poly_evaluate(xt, n, oriented, q_full, q_ref, hr, voff, verts, foff, normals, offsets, goff,
                           gvmap, gnbr, gflab, sp_volume, sp_radius, species, modulus, pair_i, pair_j,
                           pair_shift, s0, h0inv, reach, margin, pressure, T, par, res, status,
                           per_pair)
        ok_eval, ft, gt = ev[0], ev[1], ev[2]
        if not ok_eval:
            return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
        nev += 1
        if same_vector(seen, xt):
            repeats += 1
        seen = xt
        if not (np.isfinite(ft) and all_finite(gt)):
            return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
        dphi = dot(gt, d)
        if not np.isfinite(dphi):
            return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
        (accept, lower, alpha, lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi,
         width_prev) = line_search_advance(alpha, ft, dphi, f0, dphi0, c1, c2, eps_f, amax, expand,
                                           lo_alpha, lo_f, lo_dphi, have_hi, hi_alpha, hi_f, hi_dphi,
                                           width_prev)
        if lower:
            lo_x = xt
        if accept:
            stored, gamma = update(x, xt, g0, gt, D, S, Y, rho, head, curvature_eps)
            # EnthalpyProblem._core_residuals' kernel calls, at xt
            fmax = max_row_norm(ev[7])
            tmax = max_row_norm(ev[8])
            cres = variable_residuals(hr, ev[11], ev[15], pressure, ev[16])
            return DONE, nev, repeats, D, xt, stored, gamma, ev, fmax, tmax, cres.max()
    return FALLBACK, 0, 0, D, x, False, 0.0, no_poly_evaluation(), 0.0, 0.0, 0.0
