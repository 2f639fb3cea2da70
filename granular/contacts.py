"""All contacts of a state, and the rattlers among its grains: one service for summaries and analyses.

>>> c = state_contacts(state, evaluator)                  # doctest: +SKIP
>>> r = rattlers(state.n_grains, c, default_min_contacts(state))   # doctest: +SKIP
>>> r.n_rattlers, r.contact_number                        # doctest: +SKIP

Contacts with a grain's own periodic image
------------------------------------------
In a cell thinner than a grain, grain ``i`` overlaps its own images: the pair
list then holds ``(i, i, n)`` with ``n ≠ 0`` (once; the pair ``(i, i, −n)`` is
the same contact seen from the other image).  In the infinite periodic packing
the grain at ``r_i`` touches *two* grains, the images at ``r_i + h n`` and
``r_i − h n``, and each carries the contact force; so the listed pair counts
twice for grain ``i`` — once per image it touches — exactly as a pair ``(i, j)``
counts once for ``i`` and once for ``j``.  This keeps ``Z = 2 N_c / N`` (``N_c``
contacts per cell) and the rattler test consistent with the contact count
``n_contacts``.  (Of the two functions this service replaces, the stage
summary's counted them so; the contact analysis dropped them from its rattler
test while counting them in its mean ``Z``.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .potentials.base import Contacts, bound

__all__ = ["RattlerResult", "default_min_contacts", "rattlers", "state_contacts"]


def state_contacts(state, evaluator, broad_phase=None) -> Contacts:
    """All contacts of ``state``: every pair within interaction range (zero skin), then the
    pairs the potential reports as interacting.

    Parameters
    ----------
    state : State
        The packing (Cartesian positions ``h s``, orientations, cell).
    evaluator : BoundPotential or Potential
        Bound for ``state``'s shapes and species (an unbound potential is bound here).
    broad_phase : BroadPhase, optional
        Finds the candidate pairs; default a cell list.  Any broad phase gives the
        same contacts (the order may differ).

    Returns
    -------
    Contacts
        ``i, j`` (M,), ``shift`` (M, 3) lattice image of ``j``, ``force`` (M, 3) on ``j``
        (energy/length), ``branch`` (M, 3) ``r_j − r_i + h n`` (length), ``overlap``
        and ``depth`` (M,).

    Raises
    ------
    NotImplementedError
        The potential reports no per-contact data.
    """
    ev = bound(evaluator, state.shapes, state.species)
    if broad_phase is None:
        from .broadphase.celllist import CellList

        broad_phase = CellList(skin=0.0)
    pl = broad_phase.pairs(state.fractional, state.cell, np.asarray(ev.interaction_radii), 0.0)
    return ev.contacts(state.positions, state.orientations, state.cell, pl.i, pl.j, pl.shift)


def default_min_contacts(state) -> int:
    """Fewest contacts of a mechanically stable grain: ``d + 1 = 4`` for spheres, 7 when any
    grain has an orientation (the rattler threshold of summaries and analyses)."""
    return 7 if np.asarray(state.oriented).any() else 4


@dataclass(frozen=True)
class RattlerResult:
    """Grains left after removing rattlers, and their contact numbers.

    Attributes
    ----------
    alive : ndarray of bool, shape (N,)
        Non-rattlers.
    z : ndarray of int, shape (N,)
        Contacts of each grain among non-rattlers (0 for rattlers); a contact
        with the grain's own image counts twice (module docstring).
    z_all : ndarray of int, shape (N,)
        Contacts of each grain among all grains, counted the same way.
    n_rattlers : int
    contact_number : float
        Mean ``z`` over non-rattlers (0 when every grain is a rattler).
    min_contacts : int
        The threshold used: a grain with fewer contacts is a rattler.
    """

    alive: np.ndarray
    z: np.ndarray
    z_all: np.ndarray
    n_rattlers: int
    contact_number: float
    min_contacts: int

    @property
    def n_grains(self) -> int:
        return int(self.alive.shape[0])

    @property
    def rattler_fraction(self) -> float:
        """``n_rattlers / N`` (0 for an empty state)."""
        return float(1 - self.alive.mean()) if self.n_grains else 0.0

    @property
    def contact_number_all(self) -> float:
        """Mean ``z_all`` over all grains (``2 n_contacts / N``)."""
        return float(self.z_all.mean()) if self.n_grains else 0.0


def rattlers(n_grains: int, contacts, min_contacts: int) -> RattlerResult:
    """Remove rattlers iteratively: a grain with fewer than ``min_contacts`` contacts among the
    remaining grains is a rattler; repeat until none is removed.

    Parameters
    ----------
    n_grains : int
        ``N``.
    contacts : Contacts
        Each contact once (``contacts.i``, ``contacts.j`` of shape (M,)); a contact of
        a grain with its own image (``i == j``) counts twice for it (module docstring).
    min_contacts : int
        Threshold (:func:`default_min_contacts`).

    Returns
    -------
    RattlerResult
    """
    n = int(n_grains)
    i = np.asarray(contacts.i, dtype=np.int64)
    j = np.asarray(contacts.j, dtype=np.int64)
    z_all = np.bincount(np.concatenate([i, j]), minlength=n)
    alive = np.ones(n, dtype=bool)
    while True:
        keep = alive[i] & alive[j]
        z = np.bincount(np.concatenate([i[keep], j[keep]]), minlength=n)
        new = alive & (z >= min_contacts)
        if np.array_equal(new, alive):
            break
        alive = new
    zmean = float(z[alive].mean()) if alive.any() else 0.0
    for a in (alive, z, z_all):
        a.flags.writeable = False
    return RattlerResult(alive, z, z_all, int(n - alive.sum()), zmean, int(min_contacts))
