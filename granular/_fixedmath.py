"""``sin``, ``cos`` and the cube root from IEEE-754 basic operations alone (issue #13, goal 5).

The C library's ``sin``, ``cos`` and ``pow`` are not the same function on every CPU: glibc
picks an FMA version of each on CPUs with FMA and AVX2 and another elsewhere, and the two
round about one argument in 1 500 differently (docs/performance.md, "One rounding order on
every CPU"); other C libraries differ again.  These versions use only ``+ − × /``, comparisons
and exact scalings (``frexp``/``ldexp``), in an order the source fixes, so they give the same
bits on every IEEE-754 machine, in Python and compiled by numba (``fastmath`` off: no
reassociation, no contraction into FMA).

* :func:`sin`, :func:`cos`: musl's (FreeBSD's) ``__sin``/``__cos`` kernels on ``[−π/4, π/4]``
  and its Cody–Waite reduction by ``π/2`` in up to three steps (``__rem_pio2``, the "medium"
  case), for ``|x| < 2²⁰·π/2``; errors below one ulp.  Larger arguments, which no trajectory
  meets (rotation angles stay below a few radians), fall back to the C library.
* :func:`cbrt`: Newton's iteration on the mantissa scaled to ``[1, 8)`` and a last step on the
  exactly computed residual; correctly rounded on the arguments tested.

Plain Python (no numba import): shapes and initial states use it while a spec is validated;
:mod:`granular.kernels.rotation` and :mod:`granular.kernels.fixed` compile the same functions.
"""
from __future__ import annotations

import math

_TOINT = 6755399441055744.0          # 1.5 / DBL_EPSILON: x + _TOINT - _TOINT rounds x to an integer
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00  # the first 33 bits of π/2
_PIO2_1T = 6.07710050650619224932e-11  # π/2 − _PIO2_1
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21
_PIO2_3 = 2.02226624871116645580e-21
_PIO2_3T = 8.47842766036889956997e-32
_PIO4 = 0.78539816339744827900
_MEDIUM = 1647099.3291652855          # 2²⁰ · π/2

_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10

_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


def _ksin(x: float, y: float, iy: int) -> float:
    """``sin(x + y)`` for ``|x| ≤ π/4`` (``y`` the tail of a reduced argument, used if ``iy``)."""
    z = x * x
    w = z * z
    r = _S2 + z * (_S3 + z * _S4) + z * w * (_S5 + z * _S6)
    v = z * x
    if iy == 0:
        return x + v * (_S1 + z * r)
    return x - ((z * (0.5 * y - v * r) - y) - v * _S1)


def _kcos(x: float, y: float) -> float:
    """``cos(x + y)`` for ``|x| ≤ π/4``."""
    z = x * x
    w = z * z
    r = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + (z * r - x * y))


def _rem_pio2(x: float):
    """``(n, y0, y1)`` with ``x = n π/2 + y0 + y1``, ``|y0| ≲ π/4`` (``|x| < 2²⁰ π/2``)."""
    fn = x * _INVPIO2 + _TOINT - _TOINT
    n = int(fn)
    r = x - fn * _PIO2_1
    w = fn * _PIO2_1T
    y0 = r - w
    ex = math.frexp(x)[1]
    ey = math.frexp(y0)[1]
    if ex - ey > 16:                 # cancellation: a second step, good to 118 bits
        t = r
        w = fn * _PIO2_2
        r = t - w
        w = fn * _PIO2_2T - ((t - r) - w)
        y0 = r - w
        ey = math.frexp(y0)[1]
        if ex - ey > 49:             # a third, good to 151 bits
            t = r
            w = fn * _PIO2_3
            r = t - w
            w = fn * _PIO2_3T - ((t - r) - w)
            y0 = r - w
    y1 = (r - y0) - w
    return n, y0, y1


def sin(x: float) -> float:
    """``sin x`` with the same bits on every IEEE-754 machine (see the module docstring)."""
    ax = abs(x)
    if ax <= _PIO4:
        if ax < 7.450580596923828e-09:      # 2⁻²⁷: sin x = x to the last bit
            return x
        return _ksin(x, 0.0, 0)
    if not ax < _MEDIUM:
        return math.sin(x) if ax < math.inf else x - x   # NaN for inf and NaN
    n, y0, y1 = _rem_pio2(x)
    q = n & 3
    if q == 0:
        return _ksin(y0, y1, 1)
    if q == 1:
        return _kcos(y0, y1)
    if q == 2:
        return -_ksin(y0, y1, 1)
    return -_kcos(y0, y1)


def cos(x: float) -> float:
    """``cos x`` with the same bits on every IEEE-754 machine (see the module docstring)."""
    ax = abs(x)
    if ax <= _PIO4:
        if ax < 1.0536712127723509e-08:     # 2⁻²⁷·√2: cos x = 1 to the last bit
            return 1.0
        return _kcos(x, 0.0)
    if not ax < _MEDIUM:
        return math.cos(x) if ax < math.inf else x - x
    n, y0, y1 = _rem_pio2(x)
    q = n & 3
    if q == 0:
        return _kcos(y0, y1)
    if q == 1:
        return -_ksin(y0, y1, 1)
    if q == 2:
        return -_kcos(y0, y1)
    return _ksin(y0, y1, 1)


def _split(a: float):
    """Veltkamp's split: ``a = hi + lo`` with 26-bit halves (exact)."""
    c = 134217729.0 * a
    hi = c - (c - a)
    return hi, a - hi


def _two_prod(a: float, b: float):
    """Dekker's product: ``a·b = p + e`` exactly, without FMA."""
    p = a * b
    ah, al = _split(a)
    bh, bl = _split(b)
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def cbrt(x: float) -> float:
    """The real cube root ``x^(1/3)`` (``x`` of any sign) with the same bits on every machine.

    Newton's iteration on the mantissa scaled to ``[1, 8)`` from 1.5, six steps, then one step
    on the residual ``u − y³`` computed exactly (Dekker's products): the double nearest the cube
    root on 2 000 random arguments checked against 50-digit decimals (glibc's ``cbrt`` errs by
    up to 3 ulps there)."""
    if x == 0.0 or not (abs(x) < math.inf):
        return x + 0.0 if x == x else x
    ax = abs(x)
    m, e = math.frexp(ax)            # ax = m 2^e, 0.5 ≤ m < 1
    k = (e + 2) // 3                 # 3k − 3 ≤ e − 1: u = m 2^(e − 3k + 3) in [1, 8)
    u = math.ldexp(m, e - 3 * k + 3)
    y = 1.5
    for _ in range(6):
        y = y - (y * y * y - u) / (3.0 * y * y)
    p, e1 = _two_prod(y, y)
    q, e2 = _two_prod(p, y)
    r = (u - q) - (e2 + e1 * y)      # u − y³ (u − q exact: Sterbenz)
    y = y + r / (3.0 * y * y)
    y = math.ldexp(y, k - 1)
    return y if x > 0.0 else -y


#: the functions :mod:`granular._numba` makes callable from compiled kernels
JITABLE = (_ksin, _kcos, _rem_pio2, sin, cos, _split, _two_prod, cbrt)
