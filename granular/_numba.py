"""The one place that sets numba options for granular's kernels.

Kernels import :func:`jit` from here and never pass their own flags, so that
``fastmath`` stays off in geometry (exact sign tests need IEEE semantics) and
caching is uniform.  Importing this module imports numba but changes no global
numba configuration.
"""
from __future__ import annotations

import numba

#: Options for every cached kernel.  ``fastmath`` is off on purpose: the
#: clipper's sign tests and the line search need strict IEEE float64.
JIT_OPTIONS = dict(cache=True, fastmath=False, nogil=True, error_model="numpy")

#: Options for small helpers inlined into kernels (no separate cache entry).
INLINE_OPTIONS = dict(cache=True, fastmath=False, nogil=True,
                      error_model="numpy", inline="always")


def jit(func=None, *, inline: bool = False, cache: bool = True):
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
    """
    opts = INLINE_OPTIONS if inline else JIT_OPTIONS
    if not cache:
        opts = {**opts, "cache": False}
    if func is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(func)
