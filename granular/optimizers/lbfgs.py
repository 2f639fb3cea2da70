"""Preconditioned L-BFGS with a line search that survives round-off in the value.

The enthalpy ``H = U + pV`` of a jammed packing is dominated by ``pV``: near
the minimum, differences of ``H`` between two trial points are lost in
round-off (a few ulps of ``|H|``) long before the gradient is small.  A line
search that decides only on values (Armijo backtracking) then stalls.  This
one decides on the *directional derivative* wherever the values are noise:

* a trial step is accepted on the Wolfe conditions (Armijo sufficient decrease
  and the weak curvature condition), **or** on the approximate Wolfe
  conditions of Hager & Zhang (SIAM J. Optim. 16, 170 (2005)) when the value
  did not rise by more than its noise level;
* the bracket is updated from the sign of the directional derivative and the
  next trial is the secant root of the directional derivative (value-based
  quadratic interpolation only where the derivative cannot bracket);
* non-finite trial values shrink the step; ``problem.max_step`` caps every
  trial; a line search that fails resets the memory and retries along the
  preconditioned steepest descent before the run gives up.

The search direction is the two-loop recursion of Liu & Nocedal (Math.
Program. 45, 503 (1989)) with the initial inverse Hessian ``H0 = γ·D``, ``D``
the problem's diagonal preconditioner and ``γ = sᵀy / (yᵀDy)`` from the latest
stored pair; with ``precondition="contacts"``, ``H0 = γ·P⁻¹``, ``P`` the
problem's contact-network preconditioner
(:class:`~granular.optimizers.precon.ContactPreconditioner`, a graph Laplacian
of the contacts on the lattice coordinates, the diagonal elsewhere), rebuilt
and factorized every ``contacts_every`` iterations, and ``γ = sᵀy / (yᵀP⁻¹y)``
computed when the pair is stored.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from .base import (Optimizer, OptimizerParams, Point, Problem, StepOutcome, dot, evaluate, norm,
                   preconditioner)

_EPS = float(np.finfo(np.float64).eps)

# the names other modules imported before the loop moved to the base class
_evaluate = evaluate
_preconditioner = preconditioner


class LBFGSParams(OptimizerParams):
    """Parameters of :class:`LBFGS`."""

    memory: int = Field(10, ge=1, le=1000, description="Number of (s, y) pairs kept (at most 1000).")
    precondition: Literal["none", "diagonal", "contacts"] = Field(
        "diagonal",
        description="H0's preconditioner: 'diagonal' (the problem's diagonal), 'contacts' (a "
                    "sparse graph Laplacian of the contact network on the translational block, "
                    "factorized every contacts_every iterations; the diagonal elsewhere) or "
                    "'none'.  true/false (older specs) read as 'diagonal'/'none'.")
    precondition_every: int = Field(
        1, ge=1, description="Refresh the diagonal preconditioner every this many iterations.")
    contacts_every: int = Field(
        20, ge=1, description="precondition='contacts': rebuild and factorize the contact "
                              "preconditioner every this many iterations.")
    contacts_shift: float = Field(
        0.01, gt=0.0, le=1.0,
        description="precondition='contacts': shift added to each grain's diagonal, as a "
                    "fraction of the mean grain stiffness (makes the Laplacian definite).")
    c1: float = Field(1e-4, gt=0.0, lt=0.5, description="Sufficient-decrease (Armijo) constant.")
    c2: float = Field(0.9, gt=0.0, lt=1.0, description="Curvature (Wolfe) constant.")
    value_noise_ulps: float = Field(
        100.0, ge=0.0,
        description="Noise level of the value, in ulps of |f| (sets when the approximate "
                    "Wolfe conditions apply).")
    curvature_eps: float = Field(
        1e-10, ge=0.0, description="Pairs with yᵀs ≤ curvature_eps·|y|·|s| are not stored.")
    max_linesearch: int = Field(30, ge=2, description="Evaluations allowed per line search.")
    expand: float = Field(4.0, gt=1.0, description="Step growth factor while bracketing.")
    max_failures: int = Field(
        4, ge=1, description="Consecutive line-search failures before giving up.")

    @field_validator("precondition", mode="before")
    @classmethod
    def _boolean_precondition(cls, v: Any) -> Any:
        # specs written before the contacts preconditioner held a boolean
        if v is True:
            return "diagonal"
        if v is False:
            return "none"
        return v

    @model_validator(mode="after")
    def _c1_below_c2(self) -> "LBFGSParams":
        if not self.c1 < self.c2:
            raise ValueError(f"need c1 < c2, got c1={self.c1}, c2={self.c2}")
        return self


_lbfgs_kernels = None  # granular.kernels.lbfgs, imported on first use (validation stays light)
_trial = None          # granular.kernels.vector.trial_point, imported on first use


def _kernels():
    global _lbfgs_kernels
    if _lbfgs_kernels is None:
        from ..kernels import lbfgs
        _lbfgs_kernels = lbfgs
    return _lbfgs_kernels


def _trial_point(x, d, alpha, ref):
    global _trial
    if _trial is None:
        from ..kernels.vector import trial_point
        _trial = trial_point
    return _trial(x, d, float(alpha), ref)


class _Memory:
    """Circular store of the latest ``m`` curvature pairs, as ``(m, n)`` arrays."""

    def __init__(self, m: int, n: int) -> None:
        self.m = m
        self.S = np.empty((m, n))
        self.Y = np.empty((m, n))
        self.rho = np.empty(m)
        self.count = 0
        self.head = 0  # slot of the next pair

    def reset(self) -> None:
        self.count = 0
        self.head = 0

    def push(self, s: np.ndarray, y: np.ndarray, sy: float) -> None:
        self.S[self.head] = s
        self.Y[self.head] = y
        self.rho[self.head] = 1.0 / sy
        self.advance()

    def advance(self) -> None:
        """Count the pair just written into slot ``head``."""
        self.head = (self.head + 1) % self.m
        self.count = min(self.count + 1, self.m)

    def latest(self) -> int:
        return (self.head - 1) % self.m

    def direction(self, g: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``-H·g`` by the two-loop recursion with ``H0 = γ·D``."""
        return self.direction_and_slope(g, D)[0]

    def direction_and_slope(self, g: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, float]:
        """``(d, gᵀd)``, ``d = -H·g`` by the two-loop recursion with ``H0 = γ·D`` (one
        compiled call)."""
        d, slope = _kernels().direction(self.S, self.Y, self.rho, self.head, self.count, g, D)
        return d, float(slope)

    def update(self, x, xn, g, gn, D, curvature_eps: float) -> float | None:
        """Store ``s = xn - x``, ``y = gn - g`` if ``sᵀy > curvature_eps·|s|·|y|``;
        returns ``γ = sᵀy / (yᵀDy)`` when stored, else ``None`` (one compiled call)."""
        stored, gamma = _kernels().update(x, xn, g, gn, D, self.S, self.Y, self.rho, self.head,
                                          float(curvature_eps))
        if not stored:
            return None
        self.advance()
        return float(gamma)

    def direction_with(self, g: np.ndarray, H0) -> np.ndarray:
        """``-H·g`` by the two-loop recursion with ``H0`` a callable (``H0(q)`` = ``H0·q``)."""
        k = _kernels()
        slots = k.memory_slots(self.head, self.count, self.m)
        q, a = k.two_loop_first(self.S, self.Y, self.rho, slots, g)
        r = np.ascontiguousarray(H0(q), dtype=np.float64)
        return k.two_loop_second(self.S, self.Y, self.rho, slots, r, a)


class _Trial:
    __slots__ = ("alpha", "x", "f", "g", "dphi", "finite")

    def __init__(self, alpha, x, f, g, dphi, finite):
        self.alpha, self.x, self.f, self.g, self.dphi, self.finite = alpha, x, f, g, dphi, finite


@dataclass
class _State:
    """Per-run state of :class:`LBFGS` (what a snapshot holds)."""

    mem: _Memory
    gamma: float = 1.0        # scale of H0 when no pair is stored
    alpha_scale: float = 1.0  # shrinks the first trial after a failed search
    failures: int = 0
    D: np.ndarray | None = None
    since_D: int = 0
    P: object | None = None   # ContactPreconditioner, or None (no contacts yet)
    since_P: int = -1         # iterations since P was built; -1: build at the next step
    fused: object | None = None  # the compiled step where it applies (granular.optimizers.fused)


class LBFGS(Optimizer):
    """Limited-memory BFGS with diagonal preconditioning and a round-off-robust line search.

    Each iteration:

    1. ``D = problem.preconditioner(x)`` (every ``precondition_every``
       iterations; ones when ``precondition`` is ``"none"``).  With
       ``"contacts"``, also ``P = problem.contact_preconditioner(x, contacts_shift)``
       every ``contacts_every`` iterations (``None`` without contacts: ``D``
       alone), and ``H0 = γ·P⁻¹`` below in place of ``γ·D``.
    2. Direction ``d = -H·g`` by the two-loop recursion, ``H0 = γ·D``,
       ``γ = sᵀy / (yᵀDy)`` of the latest pair.  Without pairs (start, reset)
       ``d = -γ·D·g`` with the last known ``γ`` (1 at the start).  A direction
       with ``gᵀd ≥ 0`` resets the memory and falls back to ``-γ·D·g``.
    3. Line search along ``d`` from ``α = 1`` capped by
       ``problem.max_step(x, d)``; see the module docstring.  Steps are
       expanded by ``expand`` while the derivative is still steep; a step at
       the cap is accepted on sufficient decrease alone (a dilute start, where
       the value is unbounded below until grains touch, moves at the cap).
    4. The pair ``s = x₊ - x``, ``y = g₊ - g`` is stored when
       ``yᵀs > curvature_eps·|y|·|s|``.
    5. ``problem.rebase(x)`` (memory reset and re-evaluation when it returns a
       new vector), then ``problem.check(x)`` once, then the callback.

    Convergence is decided only by ``problem.check``.  Per-iteration work is
    ``O(n·memory)`` vector operations plus the line-search evaluations
    (usually one).
    """

    Params = LBFGSParams

    def start(self, problem: Problem, point: Point) -> _State:
        if self.params.precondition == "contacts" and not callable(
                getattr(problem, "contact_preconditioner", None)):
            raise ValueError("precondition='contacts' needs a problem with a contact network "
                             f"(contact_preconditioner); {type(problem).__name__} has none")
        from .fused import PolyhedronStep, SphereStep

        # the compiled step is this class's step and line search; a subclass that changes
        # either keeps the Python path
        own = type(self).step is LBFGS.step and type(self)._line_search is LBFGS._line_search
        return _State(_Memory(self.params.memory, point.x.size),
                      fused=(SphereStep.build(problem, self.params)
                             or PolyhedronStep.build(problem, self.params)) if own else None)

    def restore(self, problem: Problem, point: Point, snapshot: dict) -> _State:
        p = self.params
        n = point.x.size
        if int(snapshot["n"]) != n or int(snapshot["memory"]) != p.memory:
            raise ValueError("resume state does not match this problem or memory size")
        st = self.start(problem, point)
        mem = st.mem
        mem.S[:] = snapshot["S"]
        mem.Y[:] = snapshot["Y"]
        mem.rho[:] = snapshot["rho"]
        mem.count, mem.head = int(snapshot["count"]), int(snapshot["head"])
        st.gamma, st.alpha_scale = float(snapshot["gamma"]), float(snapshot["alpha_scale"])
        st.failures = int(snapshot["failures"])
        st.since_D = int(snapshot["since_D"])
        st.D = np.array(snapshot["D"], dtype=np.float64) if "D" in snapshot else None
        if p.precondition == "contacts":
            from .precon import ContactPreconditioner

            st.since_P = int(snapshot.get("since_P", -1))
            if "P" in snapshot:
                st.P = ContactPreconditioner.from_dict(snapshot["P"])
        return st

    def snapshot(self, st: _State) -> dict:
        mem = st.mem
        snap = {"n": mem.S.shape[1], "memory": self.params.memory, "S": mem.S.copy(),
                "Y": mem.Y.copy(), "rho": mem.rho.copy(), "count": mem.count, "head": mem.head,
                "gamma": st.gamma, "alpha_scale": st.alpha_scale, "failures": st.failures,
                "since_D": st.since_D}
        if st.D is not None:
            snap["D"] = st.D.copy()
        if self.params.precondition == "contacts":
            snap["since_P"] = st.since_P
            if st.P is not None:
                snap["P"] = st.P.to_dict()
        return snap

    def reset(self, problem: Problem, point: Point, st: _State) -> None:
        st.mem.reset()
        st.D = None

    def step(self, problem: Problem, point: Point, st: _State) -> StepOutcome:
        if st.fused is not None:
            # the same iteration as one compiled call (harmonic spheres or polyhedra, variable
            # cell), or None
            outcome = st.fused.step(point, st)
            if outcome is not None:
                return outcome
        p = self.params
        mem = st.mem
        x, f, g = point.x, point.value, point.gradient
        if st.D is None or st.since_D >= p.precondition_every:
            st.D = preconditioner(problem, x, p.precondition != "none")
            st.since_D = 0
        D = st.D
        if p.precondition == "contacts" and (st.since_P < 0 or st.since_P >= p.contacts_every):
            st.P = problem.contact_preconditioner(x, p.contacts_shift)
            st.since_P = 0
        P = st.P
        # H0·v without the scale γ: D·v, or P⁻¹·v with the contact network
        h0 = (lambda v: D * v) if P is None else (lambda v: P.solve(v, D))
        steepest = mem.count == 0
        if steepest:
            d = -st.gamma * h0(g)
            dphi0 = dot(g, d)
        elif P is None:
            d, dphi0 = mem.direction_and_slope(g, D)
        else:
            gamma = st.gamma
            d = mem.direction_with(g, lambda q: gamma * h0(q))
            dphi0 = dot(g, d)
        if not (np.isfinite(dphi0) and dphi0 < 0.0):
            mem.reset()
            steepest = True
            d = -st.gamma * h0(g)
            dphi0 = dot(g, d)
            if not (np.isfinite(dphi0) and dphi0 < 0.0):
                return StepOutcome.stop("zero gradient but the problem's check is not satisfied")
        amax = float(problem.max_step(x, d))
        if not amax > 0.0:
            return StepOutcome.stop(f"problem.max_step returned {amax}: no admissible step")
        alpha0 = min(st.alpha_scale, amax)
        ok, acc, lo, last, nls = self._line_search(problem, x, f, d, dphi0, alpha0, amax)
        point.evaluations += nls
        if ok:
            st.failures = 0
            st.alpha_scale = 1.0
        else:
            st.failures += 1
            mem.reset()
            if st.failures >= p.max_failures:
                return StepOutcome.stop(
                    f"line search failed {st.failures} times in a row (last along "
                    f"{'steepest descent' if steepest else 'L-BFGS direction'}); "
                    "the value or gradient may be too noisy for the requested tolerance")
            if lo is None:
                # no admissible progress: retry steepest descent with a shorter first trial
                st.alpha_scale = (st.alpha_scale if steepest else 1.0) * 1e-3
                return StepOutcome.retry()
            acc = lo
        xn = acc.x
        if acc is not last:
            # the problem's check expects the latest evaluation at the accepted point
            fn, gn, _ = point.evaluate(problem, xn)
            acc = _Trial(acc.alpha, xn, fn, gn, dot(gn, d), True)
        if P is None:
            gamma = mem.update(x, xn, g, acc.g, D, p.curvature_eps)
            if gamma is not None:
                st.gamma = gamma
        else:
            s = xn - x
            y = acc.g - g
            sy = dot(s, y)
            if sy > p.curvature_eps * norm(s) * norm(y):
                mem.push(s, y, sy)
                st.gamma = sy / dot(y, h0(y))
        st.since_D += 1
        if st.since_P >= 0:
            st.since_P += 1
        return StepOutcome.moved(xn, acc.f, acc.g)

    def _line_search(self, problem: Problem, x: np.ndarray, f0: float, d: np.ndarray,
                     dphi0: float, alpha: float, amax: float):
        """Search ``φ(α) = f(x + α·d)`` for an acceptable step.

        Returns ``(ok, accepted, lo, last, evaluations)``: ``accepted`` the
        accepted trial when ``ok``; otherwise ``lo`` is the furthest admissible
        trial found (negative slope, value not above the noise level) or
        ``None``; ``last`` is the latest evaluated trial.
        """
        p = self.params
        k = _kernels()
        c1, c2 = p.c1, p.c2
        eps_f = p.value_noise_ulps * _EPS * abs(f0)
        lo = _Trial(0.0, x, f0, None, dphi0, True)
        hi = None
        width_prev = np.inf
        nev = 0
        last = None
        while nev < p.max_linesearch:
            xt, at_lo = _trial_point(x, d, alpha, lo.x)   # x + alpha * d, and whether it is lo.x
            if alpha <= lo.alpha or at_lo or (hi is not None and alpha >= hi.alpha):
                break  # the step is below the resolution of x
            ft, gt, finite = evaluate(problem, xt)
            nev += 1
            dphi = dot(gt, d) if finite else np.nan   # the fixed-order dot, as the compiled step
            finite = finite and np.isfinite(dphi)
            t = _Trial(alpha, xt, ft, gt, dphi, finite)
            last = t
            if finite:
                # the verdict and the next trial are kernels the compiled sphere step shares
                verdict = k.trial_verdict(ft, dphi, alpha, f0, dphi0, c1, c2, eps_f)
                if verdict == k.ACCEPT:
                    return True, t, None, t, nev
                if verdict == k.UPPER:
                    hi = t
                else:
                    lo = t
                    if hi is None and alpha >= amax * (1.0 - 1e-12):
                        return True, t, None, t, nev  # at the cap, still descending
            else:
                hi = t
                amax = min(amax, alpha)

            # next trial
            if hi is None:
                alpha = min(amax, p.expand * alpha)
                continue
            alpha, width_prev = k.next_trial(lo.alpha, lo.f, lo.dphi, hi.alpha, hi.f,
                                             hi.dphi, hi.finite, width_prev)
        return False, None, (lo if lo.alpha > 0.0 else None), last, nev
