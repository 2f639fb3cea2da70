"""A sparse preconditioner from a contact network: graph Laplacian ⊗ metric, factorized once.

The diagonal preconditioner sees each grain alone: it cannot see the
long-wavelength modes of a packing, whose stiffness falls with system size.
:class:`ContactPreconditioner` is the Exp / "universal" preconditioner of
Packwood et al. (2016) written for a contact network in lattice coordinates:
on the translational block of the flat vector (``N`` grains × 3 lattice
coordinates)

    P = (L + diag(μ)) ⊗ g,    L_ij = -w_ij (i ≠ j),  L_ii = Σ_j w_ij,

``w_ij`` the stiffness of the contact (or contacts) between grains ``i`` and
``j`` (energy/length²), ``μ_i`` a positive shift (energy/length²), and ``g``
the cell metric ``hᵀh``: for a pair stiffness ``k·I`` in Cartesian frame the
Hessian in lattice coordinates is ``k·hᵀh``, so ``P`` has the units and the
diagonal of the problem's diagonal preconditioner (``1/(k_i g_aa)``).  The
other variables (orientations, cell) keep a diagonal ``D`` (an inverse
curvature, as :meth:`Problem.preconditioner` returns).  ``P⁻¹ v`` costs one
sparse triangular solve pair with three right-hand sides:
``P⁻¹ = (L + diag μ)⁻¹ ⊗ g⁻¹``.

The factorization is ``L D Lᵀ`` (:func:`granular.kernels.sparse.ldl_factor`, Davis's
up-looking LDL) in the minimum-degree order of SciPy's SuperLU (symmetric mode, on
``Aᵀ + A``; the matrix is strictly diagonally dominant, hence SPD); the triangular solves
are numba loops over the factor (:mod:`granular.kernels.sparse`).  Both are serial and
their operations are fixed by the matrix alone: the same matrix gives the same bits for any
thread count and on any CPU (SuperLU's own numeric factors call BLAS, whose kernels round
differently per CPU type, so only its ordering is used).

References
----------
D. Packwood, J. Kermode, L. Mones, N. Bernstein, J. Woolley, N. Gould,
C. Ortner, G. Csányi, J. Chem. Phys. 144, 164109 (2016) — the universal
(Exp) preconditioner; ASE's ``ase.optimize.precon``.
"""
from __future__ import annotations

import numpy as np

from ..kernels.fixed import inv3, mm   # imported only where a contact network is factorized

__all__ = ["ContactPreconditioner"]


def _ldl(A):
    """``(l_ptr, l_idx, l_val, d, perm)``: ``P A Pᵀ = L D Lᵀ`` in the minimum-degree order.

    SuperLU (symmetric mode) supplies the ordering only: its column permutation is integer
    work, the same on every CPU, while its numeric factors come from BLAS kernels that round
    differently per CPU type.  The factors are :func:`granular.kernels.sparse.ldl_factor`'s."""
    from scipy.sparse.linalg import splu

    from ..kernels.sparse import ldl_factor

    lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options=dict(SymmetricMode=True))
    perm = np.argsort(lu.perm_c).astype(np.int64)   # row k of P A Pᵀ is row perm[k] of A
    B = A[perm][:, perm].tocsc()
    B.sort_indices()
    l_ptr, l_idx, l_val, d, ok = ldl_factor(B.indptr.astype(np.int64), B.indices.astype(np.int64),
                                            np.ascontiguousarray(B.data, dtype=np.float64))
    if not ok:
        raise FloatingPointError("the contact network matrix is not positive definite")
    return l_ptr, l_idx, l_val, d, perm


def _ldl_solve(*args):
    from ..kernels.sparse import ldl_solve3

    return ldl_solve3(*args)


class ContactPreconditioner:
    """``P = blockdiag((L + diag μ) ⊗ g, diag(1/D))``, factorized; :meth:`solve` is ``P⁻¹ v``.

    It holds the translational block; ``D`` is passed to :meth:`solve`, so a
    refreshed diagonal (orientations, cell) needs no new factorization.

    Parameters
    ----------
    n_grains : int
        ``N``; the translational block is ``x[start : start + 3N]``, grain-major
        (``x[start + 3i + a]`` is coordinate ``a`` of grain ``i``).
    i, j : ndarray of int, shape (M,)
        Edges of the network, ``i ≠ j`` (an edge listed twice, e.g. two
        periodic images, adds its weights).
    weight : ndarray, shape (M,)
        ``w > 0`` per edge (energy/length²).
    diagonal : ndarray, shape (N,)
        ``L_ii + μ_i``: must exceed ``Σ_j w_ij`` (strict diagonal dominance).
    metric : ndarray, shape (3, 3)
        ``g``, symmetric positive definite.
    start : int
        Offset of the translational block in the flat vector.
    """

    def __init__(self, n_grains: int, i, j, weight, diagonal, metric, start: int = 0):
        from scipy.sparse import coo_matrix

        n = int(n_grains)
        self.n_grains = n
        self.start = int(start)
        self.i = np.ascontiguousarray(i, dtype=np.int64)
        self.j = np.ascontiguousarray(j, dtype=np.int64)
        self.weight = np.ascontiguousarray(weight, dtype=np.float64)
        self.diagonal = np.ascontiguousarray(diagonal, dtype=np.float64)
        self.metric = np.ascontiguousarray(metric, dtype=np.float64)
        if np.any(self.i == self.j):
            raise ValueError("a contact network edge joins a grain to itself")
        if not (np.all(np.isfinite(self.weight)) and np.all(self.weight > 0)):
            raise ValueError("edge weights must be finite and positive")
        row_sum = np.bincount(self.i, self.weight, n) + np.bincount(self.j, self.weight, n)
        if not np.all(self.diagonal > row_sum):
            raise ValueError("the diagonal must exceed each row's edge weights (a positive shift)")
        self._ginv = inv3(self.metric)
        self._ginv = 0.5 * (self._ginv + self._ginv.T)
        rows = np.concatenate([self.i, self.j, np.arange(n)])
        cols = np.concatenate([self.j, self.i, np.arange(n)])
        vals = np.concatenate([-self.weight, -self.weight, self.diagonal])
        A = coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsc()
        A.sum_duplicates()
        self.matrix = A
        self._factors = _ldl(A)
        self._fill = int(2 * len(self._factors[1]) + n)
        self.block = slice(self.start, self.start + 3 * n)

    @property
    def fill(self) -> int:
        """Non-zeros of ``L``, ``D`` and ``Lᵀ`` (the cost of one :meth:`solve`)."""
        return self._fill

    def solve(self, v: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``P⁻¹ v`` (a new array, shape ``(n,)``), ``D`` (n,) the inverse diagonal
        outside the translational block (the problem's latest diagonal preconditioner)."""
        out = D * v
        V = v[self.block].reshape(self.n_grains, 3)
        X = mm(_ldl_solve(*self._factors, np.ascontiguousarray(V)), self._ginv)
        out[self.block] = X.ravel()
        return out

    def matvec(self, v: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``P v`` (for tests)."""
        out = v / D
        V = v[self.block].reshape(self.n_grains, 3)
        out[self.block] = mm(np.ascontiguousarray(self.matrix @ V), self.metric).ravel()
        return out

    def dense(self, D: np.ndarray) -> np.ndarray:
        """``P`` as a dense ``(n, n)`` matrix (for tests of small problems)."""
        return np.column_stack([self.matvec(e, D) for e in np.eye(D.size)])

    # -- snapshots: the defining arrays, so that a resume refactorizes the same matrix ------
    def to_dict(self) -> dict:
        return {"n_grains": self.n_grains, "start": self.start, "i": self.i.copy(),
                "j": self.j.copy(), "weight": self.weight.copy(), "diagonal": self.diagonal.copy(),
                "metric": self.metric.copy()}

    @classmethod
    def from_dict(cls, d: dict) -> "ContactPreconditioner":
        return cls(int(d["n_grains"]), np.asarray(d["i"]), np.asarray(d["j"]),
                   np.asarray(d["weight"]), np.asarray(d["diagonal"]), np.asarray(d["metric"]),
                   int(d["start"]))
