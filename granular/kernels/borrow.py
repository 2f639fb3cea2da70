"""Borrowed array views: no reference counting inside the hot loops.

numba counts references to every array it passes around: each time an array is bound to a
new variable (an argument of an inlined helper is such a binding) it increments the array's
reference count, and it decrements it when that variable dies, each with an atomic
instruction.  Its pruning passes remove many such pairs, but in the polyhedron pair loop,
whose inlined helpers have loops of their own, the assembly kept about 20 of them per pair that
reaches the clip, a quarter of the clip's time (docs/performance.md, "Reference counts in the
pair loops").

:func:`borrow` returns a view of a C-contiguous array that owns no reference (numba's
``carray`` over the array's data pointer, whose meminfo is null): the counting calls on it
return at once.  The view is valid only while something else holds the array.  The rule:

* borrow only the **arguments of a function that is not inlined** (its caller holds them until
  the call returns); a kernel that needs scratch arrays allocates them and passes them to a
  second, non-inlined kernel that borrows them;
* never return a view, nor store it anywhere that outlives the function (rebinding a local
  array to its view and returning it hands out freed memory).

The view is writable even where the array is not (a read-only table must not be written
through it).  The numbers are the same bytes: only the bookkeeping changes.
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
    docstring for when that is safe): same shape, same data, writable.  An array that is not
    C-contiguous is refused when the calling kernel is compiled."""
    return numba.carray(_data_pointer(a), a.shape)

