"""Borrowed views (granular.kernels.borrow): the same memory, no owner, C-contiguous only."""
import numpy as np
import pytest
from numba import njit
from numba.core.errors import TypingError

from granular.kernels.borrow import borrow


@njit(cache=False)
def _write_through(a):
    b = borrow(a)
    b[1, 2] = 7.5
    return b.shape[0], b.shape[1], b[0, 1]


@njit(cache=False)
def _sum_borrowed(a):
    b = borrow(a)
    s = 0.0
    for i in range(b.shape[0]):
        s += b[i]
    return s


def test_borrow_is_a_view_of_the_same_memory():
    a = np.arange(12.0).reshape(3, 4)
    n0, n1, x01 = _write_through(a)
    assert (n0, n1) == (3, 4)
    assert x01 == 1.0
    assert a[1, 2] == 7.5


def test_borrow_reads_every_element_in_order():
    a = np.random.default_rng(3).random(1000)
    assert _sum_borrowed(a) == float(sum(a.tolist()))


def test_borrow_refuses_an_array_that_is_not_c_contiguous():
    a = np.arange(20.0)[::2]
    with pytest.raises(TypingError, match="C-contiguous"):
        _sum_borrowed(a)
    with pytest.raises(TypingError, match="C-contiguous"):
        _write_through(np.asfortranarray(np.arange(12.0).reshape(3, 4)))
