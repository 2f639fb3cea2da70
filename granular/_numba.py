"""The one place that sets numba options for granular's kernels.

Kernels import :func:`jit` from here and never pass their own flags, so that
``fastmath`` stays off in geometry (exact sign tests need IEEE semantics) and
caching is uniform.  Importing this module imports numba but changes no global
numba configuration.
"""
from __future__ import annotations

import hashlib
import os
import threading

import numba

#: numba's parallel range, for kernels compiled with ``jit(parallel=True)``.
prange = numba.prange

#: Options for every cached kernel.  ``fastmath`` is off on purpose: the
#: clipper's sign tests and the line search need strict IEEE float64.
JIT_OPTIONS = dict(cache=True, fastmath=False, nogil=True, error_model="numpy")

#: Options for small helpers inlined into kernels (no separate cache entry).
INLINE_OPTIONS = dict(cache=True, fastmath=False, nogil=True,
                      error_model="numpy", inline="always")


def jit(func=None, *, inline: bool = False, cache: bool = True, parallel: bool = False):
    """Compile ``func`` with granular's numba options.

    Parameters
    ----------
    func : callable
        A function of numeric arrays and scalars.
    inline : bool
        Inline the function into its callers (for tiny geometric helpers).
    cache : bool
        Cache the compiled code on disk.  Pass ``False`` for a function that
        takes a jitted function as an argument (a pair law lifted by
        :mod:`granular.kernels.pairs`): numba cannot cache those.
    parallel : bool
        Compile ``numba.prange`` loops for numba's thread pool.  Only for loops
        whose iterations write disjoint outputs (no reductions across
        iterations), so that the result does not depend on the thread count;
        the thread count is set per call with :func:`threads`.
    """
    opts = INLINE_OPTIONS if inline else JIT_OPTIONS
    if not cache:
        opts = {**opts, "cache": False}
    if parallel:
        opts = {**opts, "parallel": True}
    if func is None:
        return lambda f: _compile(f, opts)
    return _compile(func, opts)


def _compile(func, opts: dict):
    """``numba.njit(**opts)(func)``; where the compiled code cannot be cached (a read-only
    install and no writable home or ``NUMBA_CACHE_DIR``: numba finds no cache locator), the
    kernel is compiled without a cache instead of stopping the run (issue #17).  A cached
    kernel's cache is :class:`_KernelCache` (stale callees)."""
    try:
        disp = numba.njit(**opts)(func)
    except RuntimeError as exc:
        if not opts.get("cache") or "no locator available" not in str(exc):
            raise
        return numba.njit(**{**opts, "cache": False})(func)
    if opts.get("cache") and _KernelCache is not None and hasattr(disp, "_cache"):
        # (no dispatcher under NUMBA_DISABLE_JIT=1; and numba's private cache API may move:
        # then the kernel keeps numba's own cache)
        try:
            disp._cache = _KernelCache(disp.py_func)
        except Exception:  # noqa: BLE001 - any failure leaves numba's cache in place
            pass
    return disp


#: The directory of the ``granular`` package.
_ROOT = os.path.dirname(os.path.abspath(__file__))


def _kernel_sources() -> list[str]:
    """The sources whose compiled code a kernel may contain: every module of the ``granular``
    package (the kernels, and what they compile in, such as ``_fixedmath``'s functions)."""
    out = []
    try:
        for dirpath, dirnames, filenames in os.walk(_ROOT):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            out += [os.path.join(dirpath, f) for f in sorted(filenames) if f.endswith(".py")]
    except OSError:  # e.g. imported from a zip: numba's own per-file stamp still applies
        return []
    return out


_SOURCES_STAMP = None


def kernel_sources_stamp() -> tuple:
    """``(path relative to the package, sha256 of the contents)`` of every file of
    :func:`_kernel_sources`, read once per process (≈ 3 ms for the package's 96 modules).
    Contents, not modification times, as numba's own stamp does: a checkout that leaves a file
    as it was, or another install of the same tree, keeps the cache."""
    global _SOURCES_STAMP
    if _SOURCES_STAMP is None:
        stamp = []
        for path in _kernel_sources():
            try:
                with open(path, "rb") as fh:
                    digest = hashlib.sha256(fh.read()).hexdigest()
            except OSError:
                continue
            stamp.append((os.path.relpath(path, _ROOT), digest))
        _SOURCES_STAMP = tuple(stamp)
    return _SOURCES_STAMP


try:
    from numba.core.caching import FunctionCache as _FunctionCache
except ImportError:  # another numba layout: its own per-file cache
    _KernelCache = None
else:
    class _KernelCache(_FunctionCache):
        """numba's on-disk cache of one kernel, invalidated when any source of the package changes.

        numba stamps a cached kernel's index with its own source file only, but the code it
        stores has the kernels it calls compiled in: after an edit of ``kernels/clip.py`` alone,
        the compiled polyhedron step (``kernels/fused_poly.py``) was loaded with the old pair
        loop inside it.  Here the index's stamp is the kernel's file and the contents of every
        module of the package (:func:`kernel_sources_stamp`), so that an edit of any of them
        recompiles every kernel at its next call.  Only the stamp changes: where and how the
        code is stored stays numba's.
        """

        def __init__(self, py_func):
            super().__init__(py_func)
            cache_file = self._cache_file
            cache_file._source_stamp = (cache_file._source_stamp, kernel_sources_stamp())


#: Environment variable read by :func:`thread_count` (and so by ``granular run``).
THREADS_ENV = "GRANULAR_THREADS"


def thread_count(requested: int | None = None) -> int | None:
    """The number of threads asked for: ``requested``, else ``$GRANULAR_THREADS``, else ``None``.

    ``None`` means numba's own default (``NUMBA_NUM_THREADS``, all cores unless
    the environment says otherwise; sweep workers set it to 1).

    Raises
    ------
    ValueError
        ``requested`` or ``$GRANULAR_THREADS`` is not a positive integer.
    """
    if requested is None:
        raw = os.environ.get(THREADS_ENV, "").strip()
        if not raw:
            return None
        try:
            requested = int(raw)
        except ValueError:
            raise ValueError(f"{THREADS_ENV}={raw!r}: expected a positive integer") from None
        source = THREADS_ENV
    else:
        source = "threads"
    if isinstance(requested, bool) or int(requested) != requested or requested < 1:
        raise ValueError(f"{source}: expected a positive integer, got {requested!r}")
    return int(requested)


_local = threading.local()


def active_threads() -> int:
    """Threads granular's parallel kernels may use here: the innermost :class:`threads` block's
    count, 1 outside any (library calls stay on the calling thread unless asked)."""
    return getattr(_local, "n", 1)


def all_threads() -> int:
    """The size of numba's thread pool (``NUMBA_NUM_THREADS``: all cores unless the
    environment says otherwise; sweep workers set it to 1)."""
    return int(numba.config.NUMBA_NUM_THREADS)


class threads:
    """Context manager: granular's parallel kernels use ``n`` threads inside the block.

    ``n`` is capped at :func:`all_threads`; ``None`` leaves the current setting.
    The previous count is restored on exit.  The setting is per calling thread
    (granular's own, and numba's), so the block affects nothing outside it.
    Outside any block the kernels run on the calling thread alone (numba's pool
    is started, idle, only where a compiled optimizer step needs its symbols:
    :func:`link_parallel_kernels`); ``granular run`` wraps the run in
    ``threads(--threads or $GRANULAR_THREADS or all cores)``.  Results never
    depend on ``n``: every parallel kernel writes per-item outputs and reduces
    them serially in item order.

    Examples
    --------
    >>> from granular._numba import threads
    >>> with threads(2):
    ...     pass  # evaluations here share the pair loop among two threads
    """

    def __init__(self, n: int | None = None):
        self.n = thread_count(n) if n is not None else None
        self._prev = None

    def __enter__(self):
        if self.n is not None:
            n = min(self.n, all_threads())
            self._prev = (getattr(_local, "n", None),
                          (numba.get_num_threads(), numba.get_parallel_chunksize()) if n > 1 else None)
            _local.n = n
            if n > 1:
                numba.set_num_threads(n)
                # hand out the work items one at a time: a thread that a busy machine
                # delays takes fewer of them, instead of holding up the others
                numba.set_parallel_chunksize(1)
        return self

    def __exit__(self, *exc):
        if self._prev is not None:
            prev_n, prev_numba = self._prev
            if prev_n is None:
                del _local.n
            else:
                _local.n = prev_n
            if prev_numba is not None:
                numba.set_num_threads(prev_numba[0])
                numba.set_parallel_chunksize(prev_numba[1])
            self._prev = None
        return False


def link_parallel_kernels() -> None:
    """Start numba's thread pool (it stays idle) before a cached kernel that calls a parallel
    one is first loaded.

    numba links a kernel loaded from its cache against the symbols of its threading layer
    (``allocate_sched``, ``do_scheduling``), which exist only once the pool has started; a
    non-parallel kernel that calls a parallel one and is loaded before that gets null
    addresses and crashes when it reaches the parallel code (numba issues #4807, #8578;
    reproduced here with the compiled polyhedron step).  Idempotent and cheap.  Under the
    ``omp`` layer (GNU OpenMP, this project's usual one) it creates no thread: the process's
    thread count stays the same until a parallel loop runs, so a one-thread run is as safe to
    fork as before.
    """
    numba.get_num_threads()


def quiet_thread_wait() -> None:
    """Let idle OpenMP threads sleep instead of spinning (``OMP_WAIT_POLICY=PASSIVE``).

    For programs (``granular run`` calls it before its first evaluation), never
    on import: it sets the environment variable only where it is unset, and it
    takes effect only if numba's OpenMP pool has not started yet.  On a shared
    machine spinning threads burn the CPU that the other threads of the same
    pair loop need: measured on the 2-core development machine at load ≈ 12,
    one evaluation of 1600 jammed tetrahedra on 2 threads cost 64 ms wall and
    20 ms CPU with spinning threads, 29 ms wall and 10 ms CPU with passive ones
    (docs/performance.md).
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _register_fixed_math():
    """Make :mod:`granular._fixedmath` (plain Python, used while specs are validated) callable
    from compiled kernels too (``numba.extending.register_jitable``: the same source, with
    numba's default options, which keep ``fastmath`` off)."""
    from numba.extending import register_jitable

    from . import _fixedmath

    for f in _fixedmath.JITABLE:
        register_jitable(f)


_register_fixed_math()
