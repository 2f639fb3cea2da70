"""Optimizers minimize a flat problem and know nothing about cells or grains.

A :class:`Problem` offers a value (the enthalpy) and its exact gradient over
one flat float64 vector, a diagonal preconditioner, a bound on the step, a
convergence test and a hook to re-parametrize.  Cell strategies build such a
problem (see :mod:`granular.enthalpy`); an optimizer only moves the vector.

The iteration loop is written once, here (:meth:`Optimizer.iterate`, in the
spirit of ASE's ``Optimizer.irun``): the first evaluation, convergence at the
start, iteration counting, ``problem.rebase``, ``problem.check``, stopping,
resuming and the result.  An optimizer writes only its step::

    class MyOptimizer(Optimizer):
        def start(self, problem, point):          # once, on a fresh run
            return {"velocity": np.zeros_like(point.x)}
        def step(self, problem, point, state):    # one iteration
            ...
            return StepOutcome.moved(x_new, f_new, g_new)

and optionally :meth:`~Optimizer.reset` (after a rebase),
:meth:`~Optimizer.snapshot` / :meth:`~Optimizer.restore` (exact resume) and
:meth:`~Optimizer.finish`.  Optimizers that own their loop (a wrapped library)
override :meth:`~Optimizer.run_loop` instead, see
:class:`~granular.optimizers.scipy_lbfgsb.ScipyLBFGSB`.
"""
from __future__ import annotations

import math
import threading
from abc import ABC
from dataclasses import dataclass, field
from typing import Any, Callable, Generator, Iterator, Protocol, runtime_checkable

import numpy as np
from pydantic import model_validator

from .._plugin import Parameters, Plugin

#: Iteration limit of :meth:`Optimizer.minimize` / :meth:`Optimizer.iterate`
#: called from Python without one (a run takes ``convergence.max_iterations``).
DEFAULT_MAX_ITERATIONS = 1_000_000

#: Message of a run stopped by its consumer (callback or :meth:`OptimizerRun.stop`).
STOPPED = "stopped by callback"


@dataclass
class Check:
    """Result of a problem's convergence test at a point.

    Attributes
    ----------
    converged : bool
        All of the problem's residuals are below their tolerances.
    residuals : dict[str, float]
        Named, dimensionless residuals (for display and history).
    """

    converged: bool
    residuals: dict = field(default_factory=dict)


@runtime_checkable
class Problem(Protocol):
    """What an optimizer sees: a smooth function of one flat vector.

    Optional, outside the protocol: ``contact_preconditioner(x, shift)`` returns a
    :class:`~granular.optimizers.precon.ContactPreconditioner` (a sparse SPD
    matrix of the problem's contact network) or ``None``; L-BFGS with
    ``precondition="contacts"`` needs it.
    """

    def value_and_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Value ``f(x)`` and gradient ``∂f/∂x`` (same shape as ``x``)."""

    def preconditioner(self, x: np.ndarray) -> np.ndarray:
        """Positive diagonal estimate of the inverse Hessian at ``x``, shape ``(n,)``.

        Only its relative sizes matter (optimizers rescale it)."""

    def max_step(self, x: np.ndarray, direction: np.ndarray) -> float:
        """Largest ``α > 0`` such that ``x + α·direction`` is an admissible step
        (bounded strain and displacement); ``inf`` when unbounded."""

    def check(self, x: np.ndarray) -> Check:
        """Convergence test at ``x`` (at the point of the latest evaluation)."""

    def rebase(self, x: np.ndarray) -> np.ndarray | None:
        """Return a re-parametrized equivalent of ``x`` when the parametrization
        should be refreshed (optimizer memory is then reset), else ``None``."""


@dataclass
class IterationInfo:
    """What the loop yields (and passes to ``minimize``'s callback) after every iteration.

    Attributes
    ----------
    iteration : int
        Iterations done so far, counting resumed ones.
    evaluations : int
        Calls of ``problem.value_and_gradient`` so far, counting resumed ones.
    x : numpy.ndarray, shape (n,)
        The new point (a copy).
    value : float
        ``f(x)``.
    gradient : numpy.ndarray, shape (n,)
        ``∂f/∂x`` at ``x`` (a copy).
    check : Check
        ``problem.check(x)``.
    snapshot : callable or None
        Returns the optimizer's internal state (a dict of arrays and numbers)
        such that ``minimize(..., resume=snapshot())`` continues bit-for-bit;
        valid while this iteration is the latest one.  ``None`` for optimizers
        that cannot resume exactly.
    """

    iteration: int
    evaluations: int
    x: np.ndarray
    value: float
    gradient: np.ndarray
    check: Check
    snapshot: Callable[[], dict] | None = None


@dataclass
class OptimizeResult:
    """Outcome of one minimization."""

    x: np.ndarray
    value: float
    gradient: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    message: str
    check: Check | None = None


@dataclass
class Point:
    """The loop's current point and counters, handed to an optimizer's hooks.

    Attributes
    ----------
    x : numpy.ndarray, shape (n,)
        Current point; the problem's latest evaluation is at ``x`` when a hook
        is called (unless the hook's own docstring says otherwise).
    value : float
        ``f(x)``.
    gradient : numpy.ndarray, shape (n,)
        ``∂f/∂x`` at ``x``.
    iteration : int
        Accepted iterations so far.
    evaluations : int
        Calls of ``problem.value_and_gradient`` so far.  Hooks that evaluate
        use :meth:`evaluate`, which counts.
    """

    x: np.ndarray
    value: float
    gradient: np.ndarray
    iteration: int = 0
    evaluations: int = 0

    def evaluate(self, problem: Problem, x: np.ndarray) -> tuple[float, np.ndarray, bool]:
        """Evaluate ``problem`` at ``x`` (counted; the point does not move).

        Returns
        -------
        value : float
        gradient : numpy.ndarray, shape (n,)
        finite : bool
            Value and gradient are all finite.
        """
        self.evaluations += 1
        return evaluate(problem, x)


@dataclass(frozen=True)
class StepOutcome:
    """What one :meth:`Optimizer.step` did: moved, asks to be called again, or stops.

    Build it with :meth:`moved`, :meth:`retry` or :meth:`stop`.
    """

    x: np.ndarray | None = None
    value: float = float("nan")
    gradient: np.ndarray | None = None
    message: str | None = None

    @classmethod
    def moved(cls, x: np.ndarray, value: float, gradient: np.ndarray) -> "StepOutcome":
        """An accepted step to ``x`` (shape ``(n,)``), where the problem's latest
        evaluation gave ``value`` and ``gradient``; it counts as an iteration."""
        return cls(x, value, gradient)

    @classmethod
    def retry(cls) -> "StepOutcome":
        """No new point (a rejected trial): not an iteration; the loop calls
        :meth:`Optimizer.step` again."""
        return cls()

    @classmethod
    def stop(cls, message: str) -> "StepOutcome":
        """The optimizer cannot go on; the run ends unconverged with ``message``."""
        return cls(message=message)


def evaluate(problem: Problem, x: np.ndarray) -> tuple[float, np.ndarray, bool]:
    """Value, gradient (float64, checked to have ``x``'s shape) and whether both are finite."""
    f, g = problem.value_and_gradient(x)
    f = float(f)
    g = np.asarray(g, dtype=np.float64)
    if g.shape != x.shape:
        raise ValueError(f"gradient has shape {g.shape}, expected {x.shape}")
    finite = math.isfinite(f) and _all_finite(g.ravel())
    return f, g, finite


_vector_kernels = None  # granular.kernels.vector, imported on first use (validation stays light)


def _vector():
    global _vector_kernels
    if _vector_kernels is None:
        from ..kernels import vector
        _vector_kernels = vector
    return _vector_kernels


def _all_finite(a: np.ndarray) -> bool:
    return bool(_vector().all_finite(a))


_fixed_kernels = None  # granular.kernels.fixed, imported on first use


def dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a · b`` of two flat vectors in a fixed order (:func:`granular.kernels.fixed.dot`: the
    same bits on every CPU, where NumPy's ``@`` is BLAS's per-CPU kernel)."""
    global _fixed_kernels
    if _fixed_kernels is None:
        from ..kernels import fixed
        _fixed_kernels = fixed
    return _fixed_kernels.dot(a, b)


def norm(a: np.ndarray) -> float:
    """``sqrt(dot(a, a))``."""
    return float(np.sqrt(dot(a, a)))


def preconditioner(problem: Problem, x: np.ndarray, use: bool) -> np.ndarray:
    """``problem.preconditioner(x)`` checked finite and positive, shape ``(n,)``; ones if not ``use``."""
    if not use:
        return np.ones_like(x)
    D = np.asarray(problem.preconditioner(x), dtype=np.float64)
    if D.shape != x.shape or not _vector().all_positive_finite(D.ravel()):
        raise ValueError("problem.preconditioner(x) must be finite and positive, shape (n,)")
    return D


#: Optimizer parameters that are no longer accepted; run files written before
#: hold them in their stored spec (``max_iterations``: accepted and ignored until
#: issue #12, the limit was always ``convergence.max_iterations``).
RETIRED_PARAMETERS = ("max_iterations",)


def upgrade_stored_spec(data: Any) -> Any:
    """A spec stored in an older run file, without the retired optimizer parameters.

    Parameters
    ----------
    data : dict or str
        The stored spec (JSON text or its data).

    Returns
    -------
    dict or object
        A copy of the data whose ``optimizer`` entry lacks :data:`RETIRED_PARAMETERS`
        (they never had an effect, so the run is the same); anything that is not a
        spec object is returned as given, for the validator to report.
    """
    if isinstance(data, (str, bytes)):
        import json

        try:
            data = json.loads(data)
        except ValueError:
            return data
    if not isinstance(data, dict) or not isinstance(data.get("optimizer"), dict):
        return data
    optimizer = {k: v for k, v in data["optimizer"].items() if k not in RETIRED_PARAMETERS}
    return {**data, "optimizer": optimizer}


class OptimizerParams(Parameters):
    """Base of every optimizer's parameters.

    The iteration limit is not an optimizer parameter: it is the run's
    ``convergence.max_iterations``, passed to :meth:`Optimizer.minimize`.
    """

    @model_validator(mode="before")
    @classmethod
    def _no_iteration_limit(cls, data: Any) -> Any:
        if isinstance(data, dict) and "max_iterations" in data:
            raise ValueError("optimizer.max_iterations: not an optimizer parameter; "
                             "the iteration limit is convergence.max_iterations")
        return data


Loop = Generator[IterationInfo, "str | None", OptimizeResult]


class OptimizerRun(Iterator[IterationInfo]):
    """The iterations of one minimization, from :meth:`Optimizer.iterate`.

    Iterating yields an :class:`IterationInfo` after every iteration; the run
    ends when the problem's check passes, the iteration limit is reached, the
    optimizer gives up, or the consumer stops it (:meth:`stop`, or leaving the
    ``for`` loop).  :attr:`result` is then the :class:`OptimizeResult`.

    Examples
    --------
    >>> run = optimizer.iterate(problem, x0, max_iterations=1000)  # doctest: +SKIP
    >>> for info in run:                                            # doctest: +SKIP
    ...     if info.iteration >= 3:
    ...         break
    >>> run.result.message                                          # doctest: +SKIP
    'stopped by callback'
    """

    def __init__(self, loop: Loop) -> None:
        self._loop = loop
        self._started = False
        self._stop: str | None = None
        self._result: OptimizeResult | None = None

    def __iter__(self) -> "OptimizerRun":
        return self

    def __next__(self) -> IterationInfo:
        if self._result is not None:
            raise StopIteration
        try:
            info = self._loop.send(self._stop) if self._started else next(self._loop)
        except StopIteration as done:
            self._result = done.value
            raise StopIteration from None
        self._started = True
        return info

    def stop(self, message: str = STOPPED) -> None:
        """Stop after the latest iteration (the result is still ``converged``
        when that iteration's check passed)."""
        self._stop = message

    @property
    def done(self) -> bool:
        """The run has ended and :attr:`result` is set."""
        return self._result is not None

    @property
    def result(self) -> OptimizeResult:
        """The outcome.  Read before the run ended, it stops the run at the
        latest iteration (as :meth:`stop`), or runs it to its end when no
        iteration was taken yet."""
        while self._result is None:
            if self._started and self._stop is None:
                self._stop = STOPPED
            for _ in self:
                pass
        return self._result

    def close(self) -> None:
        """Abandon the run without a result (frees an optimizer's worker thread)."""
        self._loop.close()


class Optimizer(Plugin, ABC):
    """Minimizes a :class:`Problem`; subclasses write :meth:`step` (and its hooks).

    The loop (:meth:`run_loop`), for a fresh run::

        evaluate at x0                      (non-finite: stop, 0 iterations)
        check at x0                         (converged: stop, 0 iterations)
        state = start(problem, point)
        while iteration < max_iterations:
            outcome = step(problem, point, state)
            stop → end; retry → again; moved → x, f, g = outcome; iteration += 1
            x' = problem.rebase(x): if a new vector, evaluate there and reset(...)
            check at x; yield IterationInfo (the consumer may stop)
            converged → end
        finish(problem, point, state) → re-check if it re-evaluated

    With ``resume`` the start is :meth:`restore` and a converged check at
    ``x0`` does not end the run.  ``Point.iteration`` and
    ``Point.evaluations`` are totals that a snapshot carries.
    """

    Params = OptimizerParams
    #: Whether :meth:`snapshot` / :meth:`restore` continue a run bit-for-bit.
    resumable: bool = True

    # ------------------------------------------------------------------ the loop
    def minimize(self, problem: Problem, x0: np.ndarray,
                 callback: Callable[[IterationInfo], bool | None] | None = None,
                 max_iterations: int | None = None, resume: dict | None = None) -> OptimizeResult:
        """Minimize ``problem`` from ``x0``.

        Parameters
        ----------
        problem : Problem
            The flat problem.
        x0 : numpy.ndarray, shape (n,)
            Start point (the snapshot's point when resuming).
        callback : callable, optional
            ``callback(info)`` runs after each iteration; returning ``True``
            stops the run (``converged`` is then False unless the check says so).
        max_iterations : int, optional
            Iteration limit, a total counting resumed iterations; default
            :data:`DEFAULT_MAX_ITERATIONS` (a run passes its
            ``convergence.max_iterations``).
        resume : dict, optional
            A dict returned by ``info.snapshot()``: the optimizer continues
            from that state.  Optimizers that cannot resume exactly restart
            from ``x0`` and say so in their docstring.

        Returns
        -------
        OptimizeResult
        """
        run = self.iterate(problem, x0, max_iterations=max_iterations, resume=resume)
        for info in run:
            if callback is not None and callback(info):
                run.stop()
        return run.result

    def iterate(self, problem: Problem, x0: np.ndarray, max_iterations: int | None = None,
                resume: dict | None = None) -> OptimizerRun:
        """The minimization as an iterator over its iterations (see :class:`OptimizerRun`).

        Parameters are those of :meth:`minimize`; nothing is evaluated before
        the first ``next()``.
        """
        maxit = DEFAULT_MAX_ITERATIONS if max_iterations is None else int(max_iterations)
        if maxit < 0:
            raise ValueError(f"max_iterations must be ≥ 0, got {max_iterations}")
        x = np.array(x0, dtype=np.float64, copy=True)
        if x.ndim != 1:
            raise ValueError(f"x0 must be a flat vector, got shape {x.shape}")
        return OptimizerRun(self.run_loop(problem, x, maxit, resume))

    def run_loop(self, problem: Problem, x: np.ndarray, max_iterations: int,
                 resume: dict | None) -> Loop:
        """The shared loop as a generator (see the class docstring).

        It yields :class:`IterationInfo`, receives ``None`` or a stop message
        from :class:`OptimizerRun`, and returns the :class:`OptimizeResult`.
        ``x`` is a private float64 copy of the start point, shape ``(n,)``.
        """
        if not self.resumable:
            resume = None  # restarts from x0 (the optimizer says so in its docstring)
        f, g, finite = evaluate(problem, x)
        point = Point(x, f, g, 0, 1)
        if not finite:
            return OptimizeResult(x, f, g, 0, 1, False, "non-finite value or gradient at x0")
        chk = problem.check(x)
        if chk.converged and resume is None:
            return OptimizeResult(x, f, g, 0, 1, True, "converged at x0", chk)
        if resume is None:
            state = self.start(problem, point)
        else:
            state = self.restore(problem, point, resume)
            point.iteration = int(resume["iteration"])
            point.evaluations = int(resume["evaluations"])

        def snapshot() -> dict:
            return {**self.snapshot(state), "iteration": point.iteration,
                    "evaluations": point.evaluations}

        message = "maximum number of iterations reached"
        while point.iteration < max_iterations:
            outcome = self.step(problem, point, state)
            if outcome.message is not None:
                message = outcome.message
                break
            if outcome.x is None:
                continue
            point.x, point.value, point.gradient = outcome.x, outcome.value, outcome.gradient
            point.iteration += 1

            xr = problem.rebase(point.x)
            if xr is not None:
                point.x = np.array(xr, dtype=np.float64, copy=True)
                point.value, point.gradient, finite = point.evaluate(problem, point.x)
                self.reset(problem, point, state)
                if not finite:
                    message = "non-finite value or gradient after problem.rebase"
                    chk = problem.check(point.x)
                    break
            chk = problem.check(point.x)
            stop = yield IterationInfo(point.iteration, point.evaluations, point.x.copy(),
                                       point.value, point.gradient.copy(), chk,
                                       snapshot if self.resumable else None)
            if chk.converged:
                return OptimizeResult(point.x, point.value, point.gradient, point.iteration,
                                      point.evaluations, True, "converged", chk)
            if stop is not None:
                message = stop
                break
        if self.finish(problem, point, state):
            chk = problem.check(point.x)
        return OptimizeResult(point.x, point.value, point.gradient, point.iteration,
                              point.evaluations, bool(chk.converged), message, chk)

    # ------------------------------------------------------------------ hooks
    def start(self, problem: Problem, point: Point) -> Any:
        """Build the per-run state at the start point of a fresh run.

        May evaluate (through ``point.evaluate``) and update ``point``; it
        must leave the problem's latest evaluation at ``point.x``.
        """
        return None

    def step(self, problem: Problem, point: Point, state: Any) -> StepOutcome:
        """One iteration from ``point`` (do not move ``point``; return the new point)."""
        raise NotImplementedError(f"{type(self).__name__} writes neither step() nor run_loop()")

    def reset(self, problem: Problem, point: Point, state: Any) -> None:
        """``problem.rebase`` moved to the equivalent ``point.x``: forget what the
        old parametrization taught (memory, velocity)."""

    def snapshot(self, state: Any) -> dict:
        """The per-run state as a dict of arrays and numbers (the loop adds
        ``iteration`` and ``evaluations``)."""
        raise NotImplementedError(f"{type(self).__name__} cannot snapshot its state")

    def restore(self, problem: Problem, point: Point, snapshot: dict) -> Any:
        """The per-run state of ``snapshot`` (the inverse of :meth:`snapshot`);
        ``point`` is the snapshot's point, freshly evaluated."""
        raise NotImplementedError(f"{type(self).__name__} cannot resume")

    def finish(self, problem: Problem, point: Point, state: Any) -> bool:
        """Called when the run ends unconverged; return True after re-evaluating
        at ``point.x`` (the loop then checks again)."""
        return False


def loop_in_thread(body: Callable[[Callable[[IterationInfo], str | None]], OptimizeResult]) -> Loop:
    """Turn a callback-driven minimization into the generator :meth:`Optimizer.run_loop` returns.

    For optimizers whose loop belongs to a library (SciPy): ``body(callback)``
    runs the whole minimization, calling ``callback(info)`` after each
    iteration; the callback returns ``None`` to go on or a stop message.  The
    body runs in a worker thread that strictly alternates with the consumer
    (never both at once), so results are those of a plain call.
    """
    to_consumer: list = []
    to_body: list = []
    ready = threading.Semaphore(0)   # body → consumer: an item in to_consumer
    resume = threading.Semaphore(0)  # consumer → body: an item in to_body

    class _Closed(BaseException):
        pass

    def callback(info: IterationInfo) -> str | None:
        to_consumer.append(("info", info))
        ready.release()
        resume.acquire()
        answer = to_body.pop()
        if answer is _Closed:
            raise _Closed
        return answer

    def target() -> None:
        try:
            to_consumer.append(("done", body(callback)))
        except _Closed:
            to_consumer.append(("closed", None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            to_consumer.append(("error", exc))
        ready.release()

    worker = threading.Thread(target=target, name="granular-optimizer", daemon=True)
    worker.start()
    while True:
        ready.acquire()
        kind, item = to_consumer.pop()
        if kind == "done":
            return item
        if kind == "error":
            raise item
        if kind == "closed":
            raise RuntimeError("optimizer thread closed")
        try:
            answer = yield item
        except GeneratorExit:
            to_body.append(_Closed)
            resume.release()
            worker.join()
            raise
        to_body.append(answer)
        resume.release()
