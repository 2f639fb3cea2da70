"""FIRE 2.0: the fast inertial relaxation engine, with diagonal masses.

Guénolé, Nöhring, Vaid, Houllé, Xie, Prakash & Bitzek, "Assessment and
optimization of the fast inertial relaxation engine (FIRE) for energy
minimization in atomistic simulations and its implementation in LAMMPS",
Comput. Mater. Sci. 175, 109584 (2020), Algorithm 2 (semi-implicit Euler),
with the paper's default parameters.  FIRE never looks at the value, only at
the gradient, so round-off in the value cannot stall it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator

from .base import (Optimizer, OptimizerParams, Point, Problem, StepOutcome, dot, evaluate,
                   preconditioner)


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


@dataclass
class _State:
    """Per-run state of :class:`FIRE` (what a snapshot holds)."""

    v: np.ndarray
    Minv: np.ndarray
    scale: float
    dt: float
    alpha: float
    n_pos: int = 0
    n_neg: int = 0
    nonfinite: int = 0
    since_D: int = 0
    steps: int = 0  # FIRE steps, rejected ones included (for the initial delay)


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

    def _masses(self, problem: Problem, point: Point, probe: bool) -> tuple[float, np.ndarray]:
        """Scale ``c`` and the preconditioner ``D`` at the start (the probe when ``probe``)."""
        p = self.params
        D = preconditioner(problem, point.x, p.precondition)
        scale = 1.0 / float(D.max())
        if p.auto_scale and probe:
            kappa, k = self._probe(problem, point.x, point.gradient, D)
            point.evaluations += k
            if kappa > 0.0:
                scale = 1.0 / kappa
            # the problem's check wants the latest evaluation at the current point
            point.value, point.gradient, _ = point.evaluate(problem, point.x)
        return scale, D

    def start(self, problem: Problem, point: Point) -> _State:
        p = self.params
        scale, D = self._masses(problem, point, probe=True)
        return _State(np.zeros_like(point.x), scale * D, scale, p.dt, p.alpha0)

    def restore(self, problem: Problem, point: Point, snapshot: dict) -> _State:
        self._masses(problem, point, probe=False)  # as a fresh start does, without the probe
        if snapshot["v"].shape != point.x.shape:
            raise ValueError("resume state does not match this problem")
        return _State(np.array(snapshot["v"], dtype=np.float64),
                      np.array(snapshot["Minv"], dtype=np.float64), float(snapshot["scale"]),
                      float(snapshot["dt"]), float(snapshot["alpha"]), int(snapshot["n_pos"]),
                      int(snapshot["n_neg"]), int(snapshot["nonfinite"]), int(snapshot["since_D"]),
                      int(snapshot["steps"]))

    def snapshot(self, st: _State) -> dict:
        return {"v": st.v.copy(), "Minv": st.Minv.copy(), "scale": st.scale, "dt": st.dt,
                "alpha": st.alpha, "n_pos": st.n_pos, "n_neg": st.n_neg,
                "nonfinite": st.nonfinite, "since_D": st.since_D, "steps": st.steps}

    def reset(self, problem: Problem, point: Point, st: _State) -> None:
        st.v = np.zeros_like(point.x)
        st.since_D = self.params.precondition_every

    def finish(self, problem: Problem, point: Point, st: _State) -> bool:
        if not st.nonfinite:
            return False
        # the last evaluation was a rejected trial: leave the problem at x
        point.value, point.gradient, _ = point.evaluate(problem, point.x)
        return True

    def step(self, problem: Problem, point: Point, st: _State) -> StepOutcome:
        p = self.params
        x, g = point.x, point.gradient
        st.steps += 1
        F = -g
        P = dot(F, st.v)
        back = None
        if P > 0.0:
            st.n_pos += 1
            st.n_neg = 0
            if st.n_pos > p.n_delay:
                st.dt = min(st.dt * p.f_inc, p.dt_max)
                st.alpha *= p.f_alpha
        else:
            st.n_pos = 0
            st.n_neg += 1
            if st.n_neg > p.n_negative_max:
                return StepOutcome.stop(f"{p.n_negative_max} consecutive steps with P ≤ 0")
            if not (p.initial_delay and st.steps < p.n_delay):
                if st.dt * p.f_dec >= p.dt_min:
                    st.dt *= p.f_dec
                st.alpha = p.alpha0
            if p.half_step_back and np.any(st.v):
                back = -0.5 * st.dt * st.v
            st.v = np.zeros_like(x)

        if st.since_D >= p.precondition_every:
            st.Minv = st.scale * preconditioner(problem, x, p.precondition)
            st.since_D = 0
        Minv, dt, alpha = st.Minv, st.dt, st.alpha
        MF = Minv * F
        v = st.v
        v += dt * MF
        fnorm = float(np.sqrt(dot(F, MF)))             # |M^{-1/2} F|
        if fnorm > 0.0 and alpha > 0.0:
            vnorm = float(np.sqrt(dot(v, v / Minv)))  # |M^{1/2} v|
            v = (1.0 - alpha) * v + (alpha * vnorm / fnorm) * MF
        dx = dt * v
        if back is not None:
            dx += back
        amax = float(problem.max_step(x, dx))
        if not amax >= 1.0:
            if not amax > 0.0:  # zero or NaN
                st.v = v
                return StepOutcome.stop(f"problem.max_step returned {amax}: no admissible step")
            dx *= amax
            v *= amax
        st.v = v
        xn = x + dx
        fn, gn, finite = point.evaluate(problem, xn)
        if not finite:
            st.nonfinite += 1
            if st.nonfinite >= p.max_nonfinite:
                return StepOutcome.stop(f"{st.nonfinite} consecutive non-finite trial points")
            st.v = np.zeros_like(x)
            st.dt *= p.f_dec
            st.alpha = p.alpha0
            st.n_pos = 0
            return StepOutcome.retry()
        if st.nonfinite:
            st.nonfinite = 0
        st.since_D += 1
        return StepOutcome.moved(xn, fn, gn)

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
        _, g1, finite = evaluate(problem, x + h * d)
        if not finite:
            return 0.0, 1
        kappa = dot(d, g1 - g) / (h * dot(d, d / D))
        return (kappa if np.isfinite(kappa) else 0.0), 1
