"""FIRE 2.0: the fast inertial relaxation engine, with diagonal masses.

Guénolé, Nöhring, Vaid, Houllé, Xie, Prakash & Bitzek, "Assessment and
optimization of the fast inertial relaxation engine (FIRE) for energy
minimization in atomistic simulations and its implementation in LAMMPS",
Comput. Mater. Sci. 175, 109584 (2020), Algorithm 2 (semi-implicit Euler),
with the paper's default parameters.  FIRE never looks at the value, only at
the gradient, so round-off in the value cannot stall it.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from pydantic import Field, model_validator

from .base import IterationInfo, OptimizeResult, Optimizer, OptimizerParams, Problem
from .lbfgs import _evaluate, _preconditioner


class FIREParams(OptimizerParams):
    """Parameters of :class:`FIRE` (defaults: Guénolé et al. 2020, Table 1).

    Times are in the units fixed by the mass scaling (see :class:`FIRE`):
    with ``auto_scale`` the stiffest direction probed at the start has unit
    frequency, so ``dt = 0.1`` is a tenth of its period / 2π.
    """

    dt: float = Field(0.1, gt=0.0, description="Initial time step Δt.")
    dt_max: float = Field(1.0, gt=0.0, description="Largest time step (10·Δt).")
    dt_min: float = Field(0.002, gt=0.0, description="Smallest time step reached by f_dec (0.02·Δt).")
    n_delay: int = Field(20, ge=0, description="Steps with P > 0 before Δt may grow (N_delay).")
    n_negative_max: int = Field(
        2000, ge=1, description="Give up after this many consecutive steps with P ≤ 0.")
    f_inc: float = Field(1.1, gt=1.0, description="Time-step growth factor.")
    f_dec: float = Field(0.5, gt=0.0, lt=1.0, description="Time-step shrink factor.")
    alpha0: float = Field(0.25, gt=0.0, lt=1.0, description="Initial mixing parameter α_start.")
    f_alpha: float = Field(0.99, gt=0.0, le=1.0, description="Mixing decay factor f_α.")
    initial_delay: bool = Field(True, description="Do not shrink Δt during the first N_delay steps.")
    half_step_back: bool = Field(True, description="Move back by Δt·v/2 when P ≤ 0.")
    precondition: bool = Field(True, description="Use the problem's preconditioner as inverse masses.")
    precondition_every: int = Field(1, ge=1, description="Refresh the inverse masses every this many steps.")
    auto_scale: bool = Field(
        True, description="Scale the inverse masses so the probed curvature is 1 (one extra evaluation).")
    max_nonfinite: int = Field(
        30, ge=1, description="Consecutive non-finite trial points (each halves Δt) before giving up.")

    @model_validator(mode="after")
    def _ordered(self) -> "FIREParams":
        if not self.dt_min <= self.dt <= self.dt_max:
            raise ValueError(f"need dt_min ≤ dt ≤ dt_max, got {self.dt_min}, {self.dt}, {self.dt_max}")
        return self


class FIRE(Optimizer):
    """FIRE 2.0 with semi-implicit Euler and inverse masses from the preconditioner.

    Notation: ``g = ∂f/∂x`` the gradient, ``F = -g`` the force, ``D`` the
    problem's preconditioner (an inverse-Hessian diagonal) times a scalar
    ``c`` and used as the **inverse mass**, ``M⁻¹ = c·D``.  FIRE is run on
    ``u = M^{1/2}·x`` with unit masses; written in ``x`` one step is::

        P = F·v                                    (power; invariant)
        if P > 0:  after N_delay such steps: Δt ← min(f_inc·Δt, Δt_max), α ← f_α·α
        else:      (unless initial delay) Δt ← f_dec·Δt if ≥ Δt_min, α ← α_start
                   x ← x - Δt·v/2 (half step back), v ← 0
        v ← v + Δt·M⁻¹F                            (semi-implicit Euler)
        v ← (1-α)·v + α·(|M^{1/2}v| / |M^{-1/2}F|)·M⁻¹F   (FIRE mixing in u)
        x ← x + Δt·v

    The displacement of a step (half step back included), taken from the
    last evaluated point, is capped by ``problem.max_step``; when capped, the
    velocity is scaled by the same factor.  A trial point with a non-finite
    value or gradient is rejected: ``x`` stays, ``v ← 0``, ``Δt ← f_dec·Δt``
    (below ``Δt_min`` if need be), ``α ← α_start``; the next step then sees
    ``P = 0`` and follows the ``P ≤ 0`` branch.  Rejected steps are not
    iterations (no check, no callback) but count as evaluations.  As in the paper, the
    force after a half step back is not recomputed.

    ``c`` (``auto_scale``): one probe evaluation at the start measures the
    curvature ``κ = dᵀ(g(x+h·d) - g(x)) / (h·dᵀD⁻¹d)`` along ``d = -D·g``
    and sets ``c = 1/κ``; when ``κ`` is not positive (a dilute start, linear
    in the cell variables) ``c = 1/max(D)``.  ``D`` is refreshed every
    ``precondition_every`` steps with the same ``c``; the velocity is kept in
    ``x``.  Without ``precondition`` ``D`` is ones.

    Convergence is decided only by ``problem.check`` (once per step, at the
    new point).  ``problem.rebase`` returning a new vector zeroes ``v``.
    """

    Params = FIREParams

    def minimize(self, problem: Problem, x0: np.ndarray,
                 callback: Callable[[IterationInfo], bool | None] | None = None,
                 max_iterations: int | None = None, resume: dict | None = None) -> OptimizeResult:
        p = self.params
        maxit = p.max_iterations if max_iterations is None else int(max_iterations)
        x = np.array(x0, dtype=np.float64, copy=True)
        if x.ndim != 1:
            raise ValueError(f"x0 must be a flat vector, got shape {x.shape}")
        f, g, finite = _evaluate(problem, x)
        nev = 1
        if not finite:
            return OptimizeResult(x, f, g, 0, nev, False, "non-finite value or gradient at x0")
        chk = problem.check(x)
        if chk.converged and resume is None:
            return OptimizeResult(x, f, g, 0, nev, True, "converged at x0", chk)

        D = _preconditioner(problem, x, p.precondition)
        scale = 1.0 / float(D.max())
        if p.auto_scale and resume is None:
            kappa, k = self._probe(problem, x, g, D)
            nev += k
            if kappa > 0.0:
                scale = 1.0 / kappa
            # the problem's check wants the latest evaluation at the current point
            f, g, _ = _evaluate(problem, x)
            nev += 1
        Minv = scale * D

        v = np.zeros_like(x)
        dt, alpha = p.dt, p.alpha0
        n_pos = n_neg = 0
        nonfinite = 0
        since_D = 0
        it = 0
        steps = 0  # FIRE steps, rejected ones included (for the initial delay)
        message = "maximum number of iterations reached"
        if resume is not None:
            if resume["v"].shape != x.shape:
                raise ValueError("resume state does not match this problem")
            v = np.array(resume["v"], dtype=np.float64)
            Minv = np.array(resume["Minv"], dtype=np.float64)
            scale = float(resume["scale"])
            dt, alpha = float(resume["dt"]), float(resume["alpha"])
            n_pos, n_neg, nonfinite = int(resume["n_pos"]), int(resume["n_neg"]), int(resume["nonfinite"])
            since_D, it, steps, nev = (int(resume["since_D"]), int(resume["iteration"]),
                                       int(resume["steps"]), int(resume["evaluations"]))

        def snapshot() -> dict:
            return {"v": v.copy(), "Minv": Minv.copy(), "scale": scale, "dt": dt, "alpha": alpha,
                    "n_pos": n_pos, "n_neg": n_neg, "nonfinite": nonfinite, "since_D": since_D,
                    "iteration": it, "steps": steps, "evaluations": nev}

        while it < maxit:
            steps += 1
            F = -g
            P = float(F @ v)
            back = None
            if P > 0.0:
                n_pos += 1
                n_neg = 0
                if n_pos > p.n_delay:
                    dt = min(dt * p.f_inc, p.dt_max)
                    alpha *= p.f_alpha
            else:
                n_pos = 0
                n_neg += 1
                if n_neg > p.n_negative_max:
                    message = f"{p.n_negative_max} consecutive steps with P ≤ 0"
                    break
                if not (p.initial_delay and steps < p.n_delay):
                    if dt * p.f_dec >= p.dt_min:
                        dt *= p.f_dec
                    alpha = p.alpha0
                if p.half_step_back and np.any(v):
                    back = -0.5 * dt * v
                v = np.zeros_like(x)

            if since_D >= p.precondition_every:
                Minv = scale * _preconditioner(problem, x, p.precondition)
                since_D = 0
            MF = Minv * F
            v += dt * MF
            fnorm = float(np.sqrt(F @ MF))             # |M^{-1/2} F|
            if fnorm > 0.0 and alpha > 0.0:
                vnorm = float(np.sqrt(v @ (v / Minv)))  # |M^{1/2} v|
                v = (1.0 - alpha) * v + (alpha * vnorm / fnorm) * MF
            dx = dt * v
            if back is not None:
                dx += back
            amax = float(problem.max_step(x, dx))
            if not amax >= 1.0:
                if not amax > 0.0:  # zero or NaN
                    message = f"problem.max_step returned {amax}: no admissible step"
                    break
                dx *= amax
                v *= amax
            xn = x + dx
            fn, gn, finite = _evaluate(problem, xn)
            nev += 1
            if not finite:
                nonfinite += 1
                if nonfinite >= p.max_nonfinite:
                    message = f"{nonfinite} consecutive non-finite trial points"
                    break
                v = np.zeros_like(x)
                dt *= p.f_dec
                alpha = p.alpha0
                n_pos = 0
                continue
            if nonfinite:
                nonfinite = 0
            x, f, g = xn, fn, gn
            it += 1
            since_D += 1

            xr = problem.rebase(x)
            if xr is not None:
                x = np.array(xr, dtype=np.float64, copy=True)
                f, g, finite = _evaluate(problem, x)
                nev += 1
                v = np.zeros_like(x)
                since_D = p.precondition_every
                if not finite:
                    chk = problem.check(x)
                    message = "non-finite value or gradient after problem.rebase"
                    break
            chk = problem.check(x)
            stop = False
            if callback is not None:
                stop = bool(callback(IterationInfo(it, nev, x.copy(), f, g.copy(), chk, snapshot)))
            if chk.converged:
                return OptimizeResult(x, f, g, it, nev, True, "converged", chk)
            if stop:
                message = "stopped by callback"
                break
        if nonfinite:
            # the last evaluation was a rejected trial: leave the problem at x
            f, g, _ = _evaluate(problem, x)
            nev += 1
            chk = problem.check(x)
        return OptimizeResult(x, f, g, it, nev, bool(chk.converged), message, chk)

    @staticmethod
    def _probe(problem: Problem, x: np.ndarray, g: np.ndarray, D: np.ndarray) -> tuple[float, int]:
        """Curvature of ``f`` along ``d = -D·g`` in the metric ``D⁻¹``; ``(κ, evaluations)``."""
        d = -D * g
        dmax = float(np.abs(d).max())
        if dmax == 0.0:
            return 0.0, 0
        h = 1e-6 * max(1.0, float(np.abs(x).max())) / dmax
        h = min(h, 0.5 * float(problem.max_step(x, d)))
        if not h > 0.0:
            return 0.0, 0
        _, g1, finite = _evaluate(problem, x + h * d)
        if not finite:
            return 0.0, 1
        kappa = float(d @ (g1 - g)) / (h * float(d @ (d / D)))
        return (kappa if np.isfinite(kappa) else 0.0), 1
