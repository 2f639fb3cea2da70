"""SciPy's L-BFGS-B as a reference optimizer.

Wraps :func:`scipy.optimize.minimize` with ``method="L-BFGS-B"`` (no bounds)
in preconditioned variables.  It is here to compare against, not to jam with:
its line search (Moré-Thuente ``dcsrch``) decides on values and stalls once
value differences are round-off, and it cannot honour ``problem.max_step``.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from pydantic import Field
from scipy.optimize import minimize

from .base import (Check, IterationInfo, Loop, OptimizeResult, Optimizer, OptimizerParams, Problem,
                   loop_in_thread, preconditioner)


class ScipyLBFGSBParams(OptimizerParams):
    """Parameters of :class:`ScipyLBFGSB`."""

    memory: int = Field(10, ge=1, le=1000, description="L-BFGS-B ``maxcor`` (at most 1000).")
    precondition: bool = Field(True, description="Optimize in z = x / sqrt(D0).")
    max_linesearch: int = Field(20, ge=1, description="L-BFGS-B ``maxls``.")
    max_restarts: int = Field(100, ge=0, description="Restarts allowed after problem.rebase.")


class _Stop(Exception):
    pass


class ScipyLBFGSB(Optimizer):
    """Reference wrapper of ``scipy.optimize.minimize(method="L-BFGS-B")``.

    * Variables: ``z = x / sqrt(D0)``, ``D0 = problem.preconditioner(x0)``
      (fixed for one SciPy run; ones when ``precondition`` is False).  The
      value is unchanged, the gradient is ``∂f/∂z = sqrt(D0)·∂f/∂x``.
    * SciPy's own stopping tests are disabled (``ftol = 0``, ``gtol = 0``;
      ``maxfun`` unbounded): the run stops when ``problem.check`` says
      converged, tested once per SciPy iteration in the
      ``callback(intermediate_result)``, which then raises ``StopIteration``.
      SciPy may still end by itself, typically "ABNORMAL" when its line search
      cannot make progress in round-off; the result then says
      ``converged=False`` unless the check passes at the final point.
    * ``problem.max_step`` is **not honoured**: L-BFGS-B has no hook to limit
      a step along its direction, so this wrapper must not be used from a
      dilute start where the value is unbounded below.
    * ``problem.rebase``: called in the callback; when it returns a new
      vector the SciPy run is stopped and restarted there (fresh memory and
      ``D0``), at most ``max_restarts`` times.
    * ``iterations`` counts SciPy iterations (callback calls) over all
      restarts, ``evaluations`` every call of ``value_and_gradient``.
    * What stays special: SciPy owns the loop, so this class overrides
      :meth:`run_loop` instead of writing a step; :func:`loop_in_thread`
      runs SciPy in a worker thread that alternates strictly with the
      consumer of :meth:`iterate`.  SciPy's internal state cannot be
      restored: a resumed run restarts from ``x0`` (``info.snapshot`` is
      ``None``).
    """

    Params = ScipyLBFGSBParams
    resumable = False

    def run_loop(self, problem: Problem, x: np.ndarray, max_iterations: int,
                 resume: dict | None) -> Loop:
        return loop_in_thread(lambda callback: self._minimize(problem, x, callback, max_iterations))

    def _minimize(self, problem: Problem, x: np.ndarray,
                  callback: Callable[[IterationInfo], str | None], maxit: int) -> OptimizeResult:
        """The whole SciPy run; ``callback(info)`` returns a stop message or ``None``."""
        p = self.params

        st = {"nev": 0, "it": 0, "x": None, "f": None, "g": None, "why": None,
              "chk": None, "rebased": None}

        def evaluate(xx: np.ndarray) -> tuple[float, np.ndarray]:
            f, g = problem.value_and_gradient(xx)
            st["nev"] += 1
            st["x"], st["f"], st["g"] = xx.copy(), float(f), np.asarray(g, dtype=np.float64).copy()
            return st["f"], st["g"]

        f, g = evaluate(x)
        if not (np.isfinite(f) and np.isfinite(g).all()):
            return OptimizeResult(x, f, g, 0, st["nev"], False, "non-finite value or gradient at x0")
        chk = problem.check(x)
        if chk.converged:
            return OptimizeResult(x, f, g, 0, st["nev"], True, "converged at x0", chk)
        st["chk"] = chk

        restarts = 0
        message = "maximum number of iterations reached"
        while st["it"] < maxit:
            root = np.sqrt(preconditioner(problem, x, p.precondition))

            def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
                fx, gx = evaluate(root * z)
                return fx, root * gx

            def cb(intermediate_result) -> None:
                xk = root * np.asarray(intermediate_result.x, dtype=np.float64)
                if st["x"] is None or not np.array_equal(xk, st["x"]):
                    evaluate(xk)  # the check must follow an evaluation at xk
                st["it"] += 1
                xr = problem.rebase(st["x"])
                if xr is not None:
                    st["rebased"] = np.array(xr, dtype=np.float64, copy=True)
                    evaluate(st["rebased"])
                ck = problem.check(st["x"])
                st["chk"] = ck
                stop = callback(IterationInfo(st["it"], st["nev"], st["x"].copy(),
                                              st["f"], st["g"].copy(), ck))
                if ck.converged:
                    st["why"] = "converged"
                elif stop is not None:
                    st["why"] = stop
                elif st["rebased"] is not None:
                    st["why"] = "rebase"
                elif st["it"] >= maxit:
                    st["why"] = "maximum number of iterations reached"
                if st["why"] is not None:
                    raise StopIteration

            st["why"] = None
            st["rebased"] = None
            res = minimize(fun, x / root, jac=True, method="L-BFGS-B", callback=cb,
                           options=dict(maxcor=p.memory, ftol=0.0, gtol=0.0,
                                        maxiter=max(1, maxit - st["it"]), maxfun=np.iinfo(np.int32).max,
                                        maxls=p.max_linesearch))
            if st["why"] == "rebase" and restarts < p.max_restarts:
                restarts += 1
                x = st["x"]
                continue
            if st["why"] is not None:
                message = st["why"]
                x = st["x"]
                break
            # SciPy ended by itself: report at its final point
            xf = root * np.asarray(res.x, dtype=np.float64)
            if not np.array_equal(xf, st["x"]):
                evaluate(xf)
            x = st["x"]
            if np.isfinite(st["f"]) and np.isfinite(st["g"]).all():
                st["chk"] = problem.check(x)
            message = f"scipy L-BFGS-B: {res.message}"
            break
        chk: Check = st["chk"]
        converged = bool(chk is not None and chk.converged)
        if converged and message != "converged":
            message = f"converged ({message})"
        return OptimizeResult(x, st["f"], st["g"], st["it"], st["nev"], converged, message, chk)
