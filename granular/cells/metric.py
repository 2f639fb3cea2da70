"""The built-in cell strategies.

=============  ==================================  =================
kind           free variables                      paper
=============  ==================================  =================
variable       the six entries of ``g``            Sec. II
masked         a chosen subset of the six          —
fixed-shape    one scale ``c``: ``g = c·g_ref``    Sec. III A 2
fixed          none (isochoric)                    —
=============  ==================================  =================

For a cubic reference cell, ``fixed-shape`` is the paper's constrained
minimization ``δg11 = δg22 = δg33``, ``δg_ij = 0`` (i ≠ j).
"""
from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from .._plugin import Parameters
from .base import METRIC_INDEX, Cell

_NAMES = ("xx", "yy", "zz", "yz", "xz", "xy")
_ROWS = np.array([a for a, _ in METRIC_INDEX])
_COLS = np.array([b for _, b in METRIC_INDEX])
_WEIGHTS = np.array([1.0 if a == b else 2.0 for a, b in METRIC_INDEX])
_EYE = np.eye(3)


_cell3 = None  # granular.kernels.cell3, imported on first use (validation stays light)


def _kernels():
    global _cell3
    if _cell3 is None:
        from ..kernels import cell3
        _cell3 = cell3
    return _cell3


_vector_kernels = None


def _vector():
    global _vector_kernels
    if _vector_kernels is None:
        from ..kernels import vector
        _vector_kernels = vector
    return _vector_kernels


_fixed_kernels = None


def _fixed():
    global _fixed_kernels
    if _fixed_kernels is None:
        from ..kernels import fixed
        _fixed_kernels = fixed
    return _fixed_kernels


def _entry_weight(a: int, b: int) -> float:
    return 1.0 if a == b else 2.0


class MaskParams(Parameters):
    free: list[str] = Field(default_factory=lambda: list(_NAMES),
                            description="Free metric entries, a subset of xx, yy, zz, yz, xz, xy.")

    @field_validator("free")
    @classmethod
    def _check(cls, v):
        bad = [x for x in v if x not in _NAMES]
        if bad:
            raise ValueError(f"unknown metric entries {bad}; choose from {list(_NAMES)}")
        if len(set(v)) != len(v):
            raise ValueError("metric entries listed twice")
        return [x for x in _NAMES if x in v]


class MaskedCell(Cell):
    """A subset of the six metric entries is free; the others keep their reference values."""

    Params = MaskParams

    def bind(self, g_ref):
        super().bind(g_ref)
        self._index = [METRIC_INDEX[_NAMES.index(n)] for n in self.params.free]

    @property
    def n_variables(self) -> int:
        return len(self.params.free)

    def variables(self, g):
        return np.array([g[a, b] for a, b in self._index])

    def metric(self, xc):
        g = self.g_ref.copy()
        for v, (a, b) in zip(xc, self._index):
            g[a, b] = g[b, a] = v
        return g

    def gradient(self, D):
        return np.array([_entry_weight(a, b) * D[a, b] for a, b in self._index])

    def direction(self, dxc):
        dg = np.zeros((3, 3))
        for v, (a, b) in zip(dxc, self._index):
            dg[a, b] = dg[b, a] = v
        return dg

    def residuals(self, D, g, pressure, ginv=None, volume=None):
        V = np.sqrt(_fixed().det3(g)) if volume is None else volume
        ginv = _fixed().inv3(g) if ginv is None else ginv
        out = []
        for a, b in self._index:
            scale = 0.5 * pressure * V * np.sqrt(ginv[a, a] * ginv[b, b])
            out.append(abs(D[a, b]) / scale)
        return np.array(out)

    def curvature(self, g, bulk_stiffness, ginv=None):
        return np.array([_entry_weight(a, b) ** 2 * bulk_stiffness / (4.0 * g[a, a] * g[b, b])
                         for a, b in self._index])


class VariableParams(Parameters):
    rebase_strain: float = Field(0.1, gt=0, le=0.4, description="Re-base the strain variables "
                                 "when a component exceeds this (dimensionless).")


class VariableCell(Cell):
    """All six metric components free: the paper's variable cell (``h = g^(1/2)``).

    The six variables are the components of a symmetric strain ``ε`` relative
    to a reference cell ``h_r`` (symmetric): ``g = h_r (I + 2ε) h_r`` — a
    linear, invertible map of the six metric entries, so the free space is
    exactly the paper's.  In these variables the pressure term's gradient is
    isotropic, so a dilute packing with no contacts compresses without changing
    shape (in raw metric entries a diagonal preconditioner lets unresisted shear
    modes drift until the cell collapses into a slab).  The reference is moved
    to the current cell when a strain component exceeds ``rebase_strain``
    (optimizer memory is then reset).  Variables are ordered
    ``(ε_xx, ε_yy, ε_zz, ε_yz, ε_xz, ε_xy)``; an off-diagonal variable is the
    shared ``ε_ab = ε_ba``.
    """

    Params = VariableParams
    basis_independent = True

    def bind(self, g_ref):
        super().bind(g_ref)
        from ..state import symmetric_sqrt

        self._hr = symmetric_sqrt(self.g_ref)

    @property
    def n_variables(self) -> int:
        return 6

    @staticmethod
    def _sym(x):
        e = np.empty((3, 3))
        e[_ROWS, _COLS] = x
        e[_COLS, _ROWS] = x
        return e

    def variables(self, g):
        fx = _fixed()
        hinv = fx.inv3(self._hr)
        e = 0.5 * (fx.mm(fx.mm(hinv, g), hinv) - np.eye(3))
        return e[_ROWS, _COLS].copy()

    # metric, direction, gradient and residuals run once or more per iteration: they are
    # numba kernels (granular.kernels.cell3.variable_*) that compute the NumPy expressions
    # in the comments with the same bits, at a tenth of NumPy's per-call cost.
    def metric(self, xc):
        # g = hr @ (_EYE + 2.0 * self._sym(xc)) @ hr; return 0.5 * (g + g.T)
        return _kernels().variable_metric(self._hr, np.ascontiguousarray(xc, dtype=float))

    def direction(self, dxc):
        # 2.0 * self._hr @ self._sym(dxc) @ self._hr
        return _kernels().variable_direction(self._hr, np.ascontiguousarray(dxc, dtype=float))

    def gradient(self, D):
        # A = 2.0 * self._hr @ D @ self._hr; return _WEIGHTS * A[_ROWS, _COLS]
        return _kernels().variable_gradient(self._hr, np.ascontiguousarray(D, dtype=float))

    def residuals(self, D, g, pressure, ginv=None, volume=None):
        # A = hr @ D @ hr; B = hr @ ginv @ hr; d = np.diag(B)
        # np.abs(A[_ROWS, _COLS]) / (0.5 * pressure * V * np.sqrt(d[_ROWS] * d[_COLS]))
        V = np.sqrt(_fixed().det3(g)) if volume is None else volume
        ginv = _fixed().inv3(g) if ginv is None else ginv
        return _kernels().variable_residuals(self._hr, np.ascontiguousarray(D, dtype=float),
                                             np.ascontiguousarray(ginv, dtype=float), float(pressure),
                                             float(V))

    def curvature(self, g, bulk_stiffness, ginv=None):
        # B = hr @ ginv @ hr  ((I + 2ε)⁻¹); d = np.diag(B); _WEIGHTS * bulk * d[_ROWS] * d[_COLS]
        ginv = _fixed().inv3(g) if ginv is None else ginv
        return _kernels().variable_curvature(self._hr, np.ascontiguousarray(ginv, dtype=float),
                                             float(bulk_stiffness))

    def rebase(self, xc):
        # np.max(np.abs(xc)) <= rebase_strain, as one compiled call
        if _vector().max_abs(np.ascontiguousarray(xc, dtype=float)) <= self.params.rebase_strain:
            return None
        self.bind(self.metric(xc))
        return np.zeros(6)


class FixedShapeParams(Parameters):
    pass


class FixedShapeCell(Cell):
    """Volume only: ``g = c·g_ref`` with one free scale ``c`` (shape kept)."""

    Params = FixedShapeParams
    basis_independent = True

    @property
    def n_variables(self) -> int:
        return 1

    def variables(self, g):
        return np.array([np.trace(g) / np.trace(self.g_ref)])

    def metric(self, xc):
        return xc[0] * self.g_ref

    def gradient(self, D):
        return np.array([np.sum(D * self.g_ref)])

    def direction(self, dxc):
        return dxc[0] * self.g_ref

    def residuals(self, D, g, pressure, ginv=None, volume=None):
        V = np.sqrt(_fixed().det3(g)) if volume is None else volume
        c = np.trace(g) / np.trace(self.g_ref)
        return np.array([abs(np.sum(D * self.g_ref)) / (1.5 * pressure * V / c)])

    def curvature(self, g, bulk_stiffness, ginv=None):
        c = np.trace(g) / np.trace(self.g_ref)
        return np.array([9.0 * bulk_stiffness / (4.0 * c * c)])


class FixedParams(Parameters):
    pass


class FixedCell(Cell):
    """No cell variables: isochoric minimization of ``U`` in the reference cell."""

    Params = FixedParams
    basis_independent = True

    @property
    def n_variables(self) -> int:
        return 0

    def variables(self, g):
        return np.zeros(0)

    def metric(self, xc):
        return self.g_ref.copy()

    def gradient(self, D):
        return np.zeros(0)

    def direction(self, dxc):
        return np.zeros((3, 3))

    def residuals(self, D, g, pressure, ginv=None, volume=None):
        return np.zeros(0)

    def curvature(self, g, bulk_stiffness, ginv=None):
        return np.zeros(0)
