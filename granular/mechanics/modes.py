"""Vibrational modes of a jammed packing and the zero modes of the stiffness part of its Hessian.

Dynamical matrix
----------------
At fixed cell, the grain block ``H_gg`` of the Hessian (:mod:`granular.mechanics.hessian`;
rattlers removed) with the kinetic metric of unit-mass grains: ``m g`` (3×3) for lattice
coordinates (``½ m ṙ² = ½ m ṡᵀ g ṡ``, ``g = hᵀh``) and the lab-frame inertia tensor of the shape
per unit mass, ``R I_body Rᵀ / V_p``, for rotation vectors.  The modes solve ``H_gg v = ω² M v``
(dense generalized symmetric eigenproblem); ``frequencies`` are ``sign(λ) sqrt|λ|``.  The three
global translations are zero modes.  Participation ratio of a mode: ``w_i = v_iᵀ M_i v_i`` (its
kinetic share on grain ``i``, ``Σ w_i = 1``) and ``PR = 1 / (N Σ w_i²)`` (1: all grains move
alike; ``1/N``: one grain).

Stiffness and pre-stress parts
------------------------------
Both built-in potentials are harmonic in one coordinate per contact, ``E_c = ½ k_c u_c²``
(``u = σ − r`` for harmonic spheres, the overlap volume ``V`` for polyhedra), so the Hessian of
``U`` splits into the *stiffness* part ``S = Σ_c k_c ∇u_c ∇u_cᵀ = Σ_c ∇E_c ∇E_cᵀ / (2 E_c)``
and the *pre-stress* part ``Σ_c k_c u_c ∇²u_c = H − S`` (for spheres the familiar
``−(f/r)(I − n nᵀ)`` term).  ``∇E_c`` is the exact gradient of one contact's energy (the
potential evaluated on that pair alone).  The zero modes of ``S`` are the motions that change no
contact coordinate to first order: ``n_dof − rank J`` with ``J`` the rows ``∇E_c / sqrt(2E_c)``
(rank from the singular values above ``rank_tolerance`` × the largest); less the three
translations they are the floppy (for hypostatic packings: quartic) modes, stabilized, if at
all, by the pre-stress.  If every contact constrains independently,
``2 (n_zero − 3) / N = 12 − Z`` for polyhedra (``6 − Z`` for spheres).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .hessian import Hessian, grain_dofs

__all__ = ["Modes", "vibrational_modes", "mass_matrix", "stiffness_rows"]

#: Potentials whose pair energy is harmonic in one contact coordinate (the split above holds).
HARMONIC_IN_ONE_COORDINATE = ("harmonic", "overlap-volume")


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mass_matrix(problem, x, grains) -> np.ndarray:
    """Dense kinetic metric over the variables of ``grains`` (module docstring)."""
    s, omega, g, h = problem.unpack(x)
    q = problem.orientations(np.ascontiguousarray(omega))
    dofs = grain_dofs(problem)
    blocks = []
    for k in grains:
        b = np.zeros((len(dofs[k]), len(dofs[k])))
        b[:3, :3] = g
        if len(dofs[k]) == 6:
            shape = problem.shapes[problem.species[k]]
            R = _rotation(q[k])
            b[3:, 3:] = R @ (np.asarray(shape.inertia) / float(shape.volume)) @ R.T
        blocks.append(b)
    from scipy.linalg import block_diag

    return block_diag(*blocks) if blocks else np.zeros((0, 0))


def stiffness_rows(problem, x, contacts, columns: np.ndarray) -> np.ndarray:
    """``J`` (M, len(columns)): ``∇E_c / sqrt(2 E_c)`` of each contact over the given variables."""
    from ..kernels.rotation import rotvec_gradient

    s, omega, g, h = problem.unpack(x)
    q = problem.orientations(np.ascontiguousarray(omega))
    r = np.ascontiguousarray(s @ h.T)
    pot = problem.potential
    where = np.full(problem.size, -1, dtype=np.int64)
    where[columns] = np.arange(len(columns))
    J = np.zeros((len(contacts.i), len(columns)))
    for c in range(len(contacts.i)):
        i = np.array([contacts.i[c]], dtype=np.int64)
        j = np.array([contacts.j[c]], dtype=np.int64)
        sh = np.ascontiguousarray(np.asarray(contacts.shift[c], dtype=np.float64).reshape(1, 3))
        ev = pot.evaluate(r, q, h, i, j, sh)
        if not ev.energy > 0:
            continue
        grad = np.zeros(problem.size)
        grad[problem.sl_pos] = (-(ev.forces @ h)).ravel()
        if problem.n_rot:
            grad[problem.sl_rot] = rotvec_gradient(
                np.ascontiguousarray(omega), np.ascontiguousarray(-ev.torques[problem.oriented_index])).ravel()
        keep = where >= 0
        J[c, where[keep]] = grad[keep] / np.sqrt(2.0 * ev.energy)
    return J


@dataclass
class Modes:
    """Spectrum of the dynamical matrix and the zero modes of the stiffness part.

    Attributes
    ----------
    eigenvalues : ndarray (n,)
        ``ω²`` (energy / (mass · length²)), ascending.
    participation : ndarray (n,)
    vectors : ndarray (n_dof, k)
        The ``k`` softest non-translational modes (M-orthonormal), over :attr:`dofs`.
    dofs : ndarray of int
        The flat variables the modes live on (non-rattler grains).
    grains : ndarray of int
        The non-rattler grains.
    n_contacts : int
        Contacts among them.
    stiffness_zero_modes : int
        Zero modes of ``S``, the three translations excluded.
    stiffness_singular_values : ndarray
        Singular values of ``J``, descending.
    prestress_stabilized : int
        Of the zero modes of ``S`` (translations excluded), how many the Hessian makes stiff: the
        eigenvalues of ``Nᵀ H N`` (``N`` their basis) above ``prestress_tolerance · max |H|``.
    rank_tolerance : float
    """

    eigenvalues: np.ndarray
    participation: np.ndarray
    vectors: np.ndarray
    dofs: np.ndarray
    grains: np.ndarray
    n_contacts: int
    stiffness_zero_modes: int
    stiffness_singular_values: np.ndarray
    prestress_stabilized: int
    rank_tolerance: float
    dof_per_grain: int

    @property
    def frequencies(self) -> np.ndarray:
        return np.sign(self.eigenvalues) * np.sqrt(np.abs(self.eigenvalues))

    def summary(self, bins: int = 40) -> dict:
        n = len(self.grains)
        z = 2.0 * self.n_contacts / n if n else 0.0
        iso = 2 * self.dof_per_grain
        f = self.frequencies
        pos = f[3:] if len(f) > 3 else f
        hist, edges = np.histogram(pos, bins=bins) if len(pos) else (np.zeros(0), np.zeros(0))
        sv = self.stiffness_singular_values
        return dict(n_grains=int(n), n_modes=int(len(f)), contact_number=float(z),
                    isostatic_contact_number=int(iso), missing_contacts=float(iso - z),
                    stiffness_zero_modes=int(self.stiffness_zero_modes),
                    stiffness_zero_modes_per_grain_x2=float(2.0 * self.stiffness_zero_modes / n) if n else 0.0,
                    prestress_stabilized=int(self.prestress_stabilized),
                    negative_modes=int(np.count_nonzero(self.eigenvalues[3:] < 0)),
                    lowest_frequencies=f[:12], mean_participation=float(np.mean(self.participation[3:]))
                    if len(f) > 3 else 0.0,
                    participation=self.participation, frequencies=f, dos_counts=hist, dos_edges=edges,
                    stiffness_singular_values=sv, rank_tolerance=self.rank_tolerance)


def vibrational_modes(hess: Hessian, min_contacts: int | None = None, n_vectors: int = 6,
                      rank_tolerance: float = 1e-8, max_dofs: int = 6000,
                      prestress_tolerance: float = 1e-6) -> Modes:
    """Modes of the packing of ``hess`` (module docstring).

    Parameters
    ----------
    hess : Hessian
    min_contacts : int, optional
        Rattler threshold (default :func:`granular.contacts.default_min_contacts`).
    n_vectors : int
        How many of the softest non-translational modes to keep.
    rank_tolerance : float
        Relative singular-value threshold of the rank of ``J``.
    max_dofs : int
        Refuse dense eigenproblems beyond this many variables (memory ~ 8·n² bytes ×3).
    prestress_tolerance : float
        A floppy mode is stabilized by the pre-stress when the Hessian's curvature on it exceeds
        this × the largest Hessian entry (above the finite-difference error of the Hessian).
    """
    from scipy.linalg import eigh, svd

    from ..contacts import default_min_contacts, rattlers

    prob = hess.problem
    pot_kind = getattr(prob.potential.potential, "kind", None)
    st = prob.state(hess.x)
    zmin = default_min_contacts(st) if min_contacts is None else int(min_contacts)
    r = rattlers(prob.n, hess.contacts, zmin)
    alive = np.flatnonzero(r.alive)
    dofs = grain_dofs(prob)
    g = np.concatenate([dofs[k] for k in alive]) if len(alive) else np.zeros(0, dtype=np.int64)
    if len(g) > max_dofs:
        raise ValueError(f"modes: {len(g)} variables exceed max_dofs = {max_dofs} (a dense eigenproblem, "
                         f"~{3 * 8 * len(g) ** 2 / 1e9:.1f} GB); raise it with "
                         f"{{\"kind\": \"modes\", \"max_dofs\": {len(g)}}} in the spec's analyses")
    H = hess.matrix.tocsr()[g][:, g].toarray()
    M = mass_matrix(prob, hess.x, alive)
    lam, vec = eigh(H, M)
    w = np.zeros((len(alive), len(lam)))
    off = 0
    for a, k in enumerate(alive):
        d = len(dofs[k])
        Mi = M[off:off + d, off:off + d]
        v = vec[off:off + d]
        w[a] = np.einsum("ik,ij,jk->k", v, Mi, v)
        off += d
    pr = 1.0 / (len(alive) * np.sum(w * w, axis=0)) if len(alive) else np.zeros(0)
    c = hess.contacts
    keep = r.alive[np.asarray(c.i)] & r.alive[np.asarray(c.j)]
    from ..potentials.base import Contacts

    sub = Contacts(np.asarray(c.i)[keep], np.asarray(c.j)[keep], np.asarray(c.shift)[keep],
                   np.asarray(c.force)[keep], np.asarray(c.branch)[keep], np.asarray(c.overlap)[keep])
    if pot_kind not in HARMONIC_IN_ONE_COORDINATE:
        raise NotImplementedError(f"the stiffness/pre-stress split needs a potential harmonic in one contact "
                                  f"coordinate ({', '.join(HARMONIC_IN_ONE_COORDINATE)}), not {pot_kind!r}")
    J = stiffness_rows(prob, hess.x, sub, g)
    if len(J):
        U, sv, Vt = svd(J, full_matrices=True)
    else:
        sv, Vt = np.zeros(0), np.eye(len(g))
    rank = int(np.count_nonzero(sv > rank_tolerance * sv[0])) if len(sv) else 0
    null = Vt[rank:].T                                    # zero modes of S (translations included)
    n_zero = len(g) - rank - 3
    # the Hessian on the zero modes of S: its eigenvalues, the three translations (|λ| least)
    # dropped, are the pre-stress curvatures of the floppy modes
    hscale = float(np.abs(H).max()) if H.size else 1.0
    stabilized = 0
    if null.shape[1] > 3:
        curv = np.linalg.eigvalsh(null.T @ H @ null)
        curv = curv[np.argsort(np.abs(curv))][3:]
        stabilized = int(np.count_nonzero(curv > prestress_tolerance * hscale))
    kv = min(n_vectors, max(len(lam) - 3, 0))
    return Modes(lam, pr, vec[:, 3:3 + kv], g, alive, int(keep.sum()), int(n_zero), sv, stabilized,
                 float(rank_tolerance), 6 if prob.n_rot else 3)
