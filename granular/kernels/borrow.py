"""Borrowed array views: no reference counting inside the hot loops.

numba counts references to every array it passes around: each time an array is bound to a
new variable (an argument of an inlined helper is such a binding) it increments the array's
reference count, and it decrements it when that variable dies, each with an atomic
instruction.  Its pruning pass removes such pairs only where no loop lies between them, so a
helper with loops, inlined into a loop over pairs, pays a pair of atomic operations per array
argument per pair: in the polyhedron pair loop about 20 of them per pair that reaches the
clip, a quarter of the clip's time (1600 jammed cubes, 590 against 430 ns per clipped pair;
docs/performance.md, "Reference counts in the pair loops").

:func:`borrow` returns a view of a C-contiguous array that owns no reference (numba's
``carray`` over the array's data pointer, whose meminfo is null): the counting calls on it
return at once.  The view is valid only while something else holds the array, so the rule
is: **borrow only arrays that the calling function's caller holds (its arguments), or that
the function itself returns**; a kernel that needs scratch arrays allocates them and passes
them to a second kernel that borrows them.  The numbers are the same bytes: only the
bookkeeping changes.
"""
from __future__ import annotations

import numba
from numba import types
from numba.core.errors import TypingError
from numba.extending import intrinsic

from .._numba import jit


@intrinsic
def _data_pointer(typingctx, arr):
    """The data pointer of a C-contiguous array, typed ``CPointer(dtype)``."""
    if not isinstance(arr, types.Array) or arr.layout != "C":
        raise TypingError(f"borrow() needs a C-contiguous array, not {arr}")
    sig = types.CPointer(arr.dtype)(arr)

    def codegen(context, builder, signature, args):
        return context.make_array(signature.args[0])(context, builder, args[0]).data

    return sig, codegen


@jit(inline=True)
def borrow(a):
    """A view of the C-contiguous array ``a`` that holds no reference to it (see the module
    docstring for when that is safe): same shape, same data, writable."""
    return numba.carray(_data_pointer(a), a.shape)

