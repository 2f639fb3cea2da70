"""The Hessian of the enthalpy in the flat variables of a run, by coloured central differences.

The variables are those of :class:`~granular.enthalpy.EnthalpyProblem` with the variable cell:
``x = [s (3N) | ω (3 N_rot) | ε (6)]`` — lattice coordinates, rotation vectors about the
current orientations (``q = exp(ω) ⊗ q``, evaluated at ``ω = 0``) and the symmetric Green
strain relative to the current cell, ``g = h (I + 2ε) h``, ordered
``(ε_xx, ε_yy, ε_zz, ε_yz, ε_xz, ε_xy)`` with one shared variable per off-diagonal pair.

Method
------
The gradient ``∂H/∂x`` is exact (docs/physics.md).  Column ``k`` of the Hessian is the central
difference ``[∇H(x + δ_k e_k) − ∇H(x − δ_k e_k)] / 2δ_k``.  The rows of grain ``m`` depend
only on grain ``m`` itself and the grains it touches, so grains that neither touch nor share
a neighbour (a distance-2 colouring of the contact graph) are perturbed together: one pair of
gradient evaluations per colour and local degree of freedom gives all their columns, read off
in the rows of each perturbed grain and its contacts.  The cell columns are perturbed one by
one (they couple to every grain) and give the cell rows by symmetry.  A grain column needs only
the contacts of the perturbed grains (the others are identical at ``x ± δ`` and cancel exactly),
so each colour's gradients are evaluated on those contacts alone.  Cost: 12 full gradient
evaluations and ``2 n_colours d`` partial ones (``d`` = 3 for spheres, 6 for polyhedra), which
together evaluate every contact ``4 d`` times.

Steps: ``δ = step · R_min`` of Cartesian motion for a lattice coordinate
(``δs_a = step R_min / |h_a|``), ``step`` radians for a rotation, ``step · R_min / V^(1/3)``
for a strain (the grains then move ≈ ``step · R_min``); ``R_min`` the smallest interaction
radius.  The truncation error is ``O(δ²)``; it is stated by repeating the computation with
``2 δ`` (:attr:`Hessian.error`: the largest entry-wise difference over the largest entry).
The raw matrix is symmetrized, its asymmetry before that is kept (:attr:`Hessian.asymmetry`).
Contacts that open or close within ``±δ`` (a pair touching to within ``δ``) and changes of
the intersection topology of polyhedra make the Hessian itself discontinuous there; the
two-step comparison shows it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Hessian", "hessian", "mechanics_problem", "distance2_colouring", "grain_dofs"]

#: Default relative step (see the module docstring).
DEFAULT_STEP = 1e-7


def mechanics_problem(state, potential, pressure: float, deviatoric=None, skin: float = 0.3):
    """The enthalpy problem of ``state`` with all six cell variables free.

    Parameters
    ----------
    state : State
    potential : Potential or BoundPotential
    pressure : float
        External pressure ``p`` (energy/length³).
    deviatoric : ndarray (3, 3), optional
        External deviatoric stress (caller frame), reference-cell form.
    skin : float
        Verlet skin of the broad phase (fraction of the largest interaction diameter).

    Returns
    -------
    EnthalpyProblem
        Its ``x0`` is ``state`` (``ω = 0``, strain variables 0 relative to the current cell).
    """
    from ..broadphase.celllist import CellList
    from ..cells.metric import VariableCell
    from ..enthalpy import EnthalpyProblem

    return EnthalpyProblem(state, potential, CellList(skin=skin), VariableCell(), float(pressure),
                           deviatoric)


def grain_dofs(problem) -> list[np.ndarray]:
    """Flat indices of each grain's variables: its 3 lattice coordinates, then its 3 rotation
    variables if it has an orientation."""
    n = problem.n
    rot = np.full(n, -1, dtype=np.int64)
    rot[problem.oriented_index] = np.arange(problem.n_rot)
    out = []
    base = 3 * n
    for i in range(n):
        d = [3 * i, 3 * i + 1, 3 * i + 2]
        if rot[i] >= 0:
            k = base + 3 * rot[i]
            d += [k, k + 1, k + 2]
        out.append(np.array(d, dtype=np.int64))
    return out


def distance2_colouring(n: int, i, j) -> np.ndarray:
    """Greedy colouring in which grains that touch or share a contact get different colours.

    Parameters
    ----------
    n : int
        Number of grains.
    i, j : int arrays (M,)
        Contacts (a grain's contact with its own image, ``i == j``, is ignored).

    Returns
    -------
    ndarray of int (n,)
        Colour of each grain, ``0 … n_colours − 1`` (largest-degree-first greedy order).
    """
    from scipy.sparse import coo_matrix

    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    keep = i != j
    i, j = i[keep], j[keep]
    A = coo_matrix((np.ones(2 * len(i)), (np.concatenate([i, j]), np.concatenate([j, i]))),
                   shape=(n, n)).tocsr()
    A.data[:] = 1.0
    C = (A @ A + A).tocsr()
    colours = np.full(n, -1, dtype=np.int64)
    order = np.argsort(-np.diff(C.indptr), kind="stable")
    for v in order:
        nb = C.indices[C.indptr[v]:C.indptr[v + 1]]
        used = set(colours[nb].tolist())
        c = 0
        while c in used:
            c += 1
        colours[v] = c
    return colours


@dataclass
class Hessian:
    """The Hessian of ``H`` at the problem's ``x0`` and how it was obtained.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix (n, n)
        ``∂²H/∂x∂x`` (symmetrized), in the units of ``H`` over those of the variables.
    problem : EnthalpyProblem
        The problem it belongs to (variables, frame, cell, pressure).
    x : ndarray (n,)
        The point (``problem.x0``).
    step : float
        The relative step used.
    error : float or None
        ``max |H(δ) − H(2δ)| / max |H(δ)|`` (None when not compared).
    asymmetry : float
        ``max |H − Hᵀ| / max |H|`` before symmetrizing (grain–grain and cell–cell blocks).
    n_colours : int
    evaluations : int
        Full gradient evaluations used (the cell columns; both step sizes).
    partial_evaluations : int
        Gradient evaluations restricted to the contacts of one colour's grains.
    contacts : Contacts
        The contacts at ``x`` (problem frame), whose graph was coloured.
    colours : ndarray of int (N,)
    """

    matrix: object
    problem: object
    x: np.ndarray
    step: float
    error: float | None
    asymmetry: float
    n_colours: int
    evaluations: int
    partial_evaluations: int
    contacts: object
    colours: np.ndarray

    @property
    def dofs(self) -> list[np.ndarray]:
        return grain_dofs(self.problem)


def _steps(problem, x, step: float) -> np.ndarray:
    """Per-variable central-difference steps (module docstring)."""
    _, _, g, h = problem.unpack(x)
    rmin = float(np.min(problem.radii))
    d = np.empty(problem.size)
    lengths = np.linalg.norm(h, axis=0)
    d[problem.sl_pos] = np.tile(step * rmin / lengths, problem.n)
    d[problem.sl_rot] = step
    V = float(np.sqrt(np.linalg.det(g)))
    d[problem.sl_cell] = step * rmin / V ** (1.0 / 3.0)
    return d


def _grain_gradient(problem, x, i, j, shift) -> np.ndarray:
    """Grain rows of ``∂U/∂x`` from the pairs ``(i, j, shift)`` only (cell rows left 0):
    ``−hᵀ F`` for lattice coordinates, ``J_l(ω)ᵀ (−τ)`` for rotations (docs/physics.md)."""
    from ..kernels.rotation import rotvec_gradient

    s, omega, g, h = problem.unpack(x)
    q = problem.orientations(np.ascontiguousarray(omega))
    r = np.ascontiguousarray(s @ h.T)
    ev = problem.potential.evaluate(r, q, h, i, j, shift)
    out = np.zeros(problem.size)
    out[problem.sl_pos] = (-(ev.forces @ h)).ravel()
    if problem.n_rot:
        out[problem.sl_rot] = rotvec_gradient(np.ascontiguousarray(omega),
                                              np.ascontiguousarray(-ev.torques[problem.oriented_index])).ravel()
    return out


def _raw_hessian(problem, x, contacts, colours, dofs, step):
    from scipy.sparse import coo_matrix

    n, size = problem.n, problem.size
    delta = _steps(problem, x, step)
    rows, cols, vals = [], [], []
    evals = 0
    pair_evals = 0

    def grad(y):
        nonlocal evals
        evals += 1
        v, gr = problem.value_and_gradient(y)
        if not np.all(np.isfinite(gr)):
            raise FloatingPointError("the gradient is not finite near the state (degenerate cell?)")
        return gr

    ci = np.asarray(contacts.i, dtype=np.int64)
    cj = np.asarray(contacts.j, dtype=np.int64)
    csh = np.ascontiguousarray(contacts.shift, dtype=np.float64)

    def grain_grad(y, members):
        # the grain rows of ∇H from the contacts of the perturbed grains only: the other
        # contacts are the same at y and x and cancel exactly in the difference
        nonlocal pair_evals
        sel = np.isin(ci, members) | np.isin(cj, members)
        pair_evals += 1
        return _grain_gradient(problem, y, ci[sel], cj[sel], csh[sel])

    # row grains of each perturbed grain: itself and every grain it touches (deduplicated)
    src = np.concatenate([ci, cj, np.arange(n)])
    dst = np.concatenate([cj, ci, np.arange(n)])
    pairs = np.unique(np.stack([src, dst], axis=1), axis=0)
    ndof = np.array([len(d) for d in dofs])
    for c in range(int(colours.max()) + 1 if n else 0):
        in_c = colours == c
        for a in range(int(ndof.max())):
            members = np.flatnonzero(in_c & (ndof > a))
            if not len(members):
                continue
            col = np.array([dofs[m][a] for m in members])
            xp = x.copy()
            xm = x.copy()
            xp[col] += delta[col]
            xm[col] -= delta[col]
            diff = grain_grad(xp, members) - grain_grad(xm, members)
            sel = pairs[np.isin(pairs[:, 0], members)]
            for m, k in sel:
                r = dofs[k]
                rows.append(r)
                cols.append(np.full(len(r), dofs[m][a]))
                vals.append(diff[r] / (2.0 * delta[dofs[m][a]]))
    cell = np.arange(problem.sl_cell.start, problem.sl_cell.stop)
    grain_rows = np.arange(problem.sl_cell.start)
    for k in cell:
        xp = x.copy()
        xm = x.copy()
        xp[k] += delta[k]
        xm[k] -= delta[k]
        column = (grad(xp) - grad(xm)) / (2.0 * delta[k])
        rows.append(np.arange(size))
        cols.append(np.full(size, k))
        vals.append(column)
        rows.append(np.full(len(grain_rows), k))        # the cell rows, by symmetry
        cols.append(grain_rows)
        vals.append(column[grain_rows])
    if rows:
        H = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(size, size)).tocsr()
    else:
        H = coo_matrix((size, size)).tocsr()
    H.sum_duplicates()
    return H, evals, pair_evals


def hessian(state=None, potential=None, pressure: float | None = None, deviatoric=None, *,
            problem=None, step: float = DEFAULT_STEP, compare_steps: bool = True) -> Hessian:
    """The Hessian of the enthalpy at a state.

    Parameters
    ----------
    state, potential, pressure, deviatoric
        Build the problem with :func:`mechanics_problem` (all six cell variables free).
    problem : EnthalpyProblem, optional
        Use this problem (and its own cell strategy) at its ``x0`` instead.
    step : float
        Relative central-difference step (module docstring).
    compare_steps : bool
        Also compute with ``2·step`` and report the difference as :attr:`Hessian.error`.

    Returns
    -------
    Hessian
    """
    from ..contacts import state_contacts

    if problem is None:
        if state is None or potential is None or pressure is None:
            raise ValueError("give a problem, or a state, a potential and a pressure")
        problem = mechanics_problem(state, potential, pressure, deviatoric)
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step}")
    x = np.array(problem.x0, dtype=float)
    contacts = state_contacts(problem.state(x), problem.potential)
    colours = distance2_colouring(problem.n, contacts.i, contacts.j)
    dofs = grain_dofs(problem)
    H, evals, pevals = _raw_hessian(problem, x, contacts, colours, dofs, step)
    scale = float(abs(H).max()) if H.nnz else 0.0
    asym = float(abs(H - H.T).max()) / scale if scale > 0 else 0.0
    error = None
    if compare_steps:
        H2, e2, p2 = _raw_hessian(problem, x, contacts, colours, dofs, 2.0 * step)
        evals += e2
        pevals += p2
        error = float(abs(H - H2).max()) / scale if scale > 0 else 0.0
    H = (0.5 * (H + H.T)).tocsr()
    problem.value_and_gradient(x)          # leave the problem evaluated at its point
    return Hessian(H, problem, x, float(step), error, asym, int(colours.max()) + 1 if problem.n else 0,
                   int(evals), int(pevals), contacts, colours)
