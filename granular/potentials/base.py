"""Abstract pair potential between grains, and the evaluation it returns."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from .._plugin import Plugin


@dataclass
class Evaluation:
    """Energy and its derivatives for one configuration.

    Attributes
    ----------
    energy : float
        Total elastic energy ``U`` (energy units).
    forces : ndarray, shape (N, 3)
        Net force on each grain, ``-∂U/∂r`` (Cartesian, energy/length).
    torques : ndarray, shape (N, 3) or None
        Net torque on each grain about its centroid, ``-∂U/∂θ`` for a small
        lab-frame rotation vector ``θ``; ``None`` for grains without orientation.
    virial : ndarray, shape (3, 3)
        ``W = Σ_k F_k ⊗ l_k`` over contacts, ``F_k`` the force on grain ``j``
        from grain ``i`` and ``l_k = r_j - r_i`` (image included).  Not
        symmetric away from torque balance.  ``σ_int = W / V``, compression positive.
    n_contacts : int
        Number of interacting (overlapping) pairs.
    contact_force_sum : float
        Sum of ``|F_k|`` over contacts (for the mean contact force).
    grain_stiffness : ndarray, shape (N,) or None
        Sum over each grain's contacts of the contact's normal stiffness
        (energy/length²), for the diagonal preconditioner; ``None`` if unknown.
    bulk_stiffness : float or None
        ``Σ_k k_k |l_k|²`` over contacts (energy), for the cell's preconditioner.
    """

    energy: float
    forces: np.ndarray
    torques: np.ndarray | None
    virial: np.ndarray
    n_contacts: int
    contact_force_sum: float
    grain_stiffness: np.ndarray | None = None
    bulk_stiffness: float | None = None


@dataclass
class Contacts:
    """Per-contact data, for analyses (not computed during minimization).

    Attributes
    ----------
    i, j : ndarray of int, shape (M,)
    shift : ndarray, shape (M, 3)
        Lattice image vector ``n`` of grain ``j``.
    force : ndarray, shape (M, 3)
        Force on ``j`` from ``i``.
    branch : ndarray, shape (M, 3)
        ``r_j - r_i`` with the image.
    overlap : ndarray, shape (M,)
        Overlap measure: depth ``σ_ij - r`` for spheres, volume for polyhedra.
    depth : ndarray, shape (M,) or None
        A contact depth (length): ``σ_ij - r`` for spheres; for polyhedra the
        overlap volume over the size of its translational gradient,
        ``V / |∂V/∂t|`` — the penetration of a face–face contact, half that of
        an edge–face and a third of a vertex–face contact.  ``None``: use ``overlap``.
    """

    i: np.ndarray
    j: np.ndarray
    shift: np.ndarray
    force: np.ndarray
    branch: np.ndarray
    overlap: np.ndarray
    depth: np.ndarray | None = None


class Potential(Plugin, ABC):
    """Elastic interaction between grains, evaluated over a pair list.

    A potential is prepared once for the species of a scene (building the
    per-species tables its numba kernel reads) and then evaluated many times.
    The per-pair loop lives inside the kernel, never in Python.
    """

    @abstractmethod
    def supports(self, shape) -> bool:
        """Whether this potential can act between grains of ``shape``."""

    @abstractmethod
    def prepare(self, shapes: list, species: np.ndarray) -> None:
        """Build per-species tables for ``shapes`` (one per species id in ``species``)."""

    @abstractmethod
    def interaction_radius(self, shape) -> float:
        """Radius ``r`` such that grains ``a, b`` interact only if ``|d| < r_a + r_b``."""

    @abstractmethod
    def evaluate(self, positions: np.ndarray, orientations: np.ndarray | None, cell: np.ndarray,
                 pair_i: np.ndarray, pair_j: np.ndarray, pair_shift: np.ndarray) -> Evaluation:
        """Energy, forces, torques and virial.

        Parameters
        ----------
        positions : ndarray, shape (N, 3)
            Cartesian centroids ``r = h s`` (not wrapped between list rebuilds).
        orientations : ndarray, shape (N, 4) or None
            Unit quaternions ``(w, x, y, z)``, body → lab.
        cell : ndarray, shape (3, 3)
            Cell matrix ``h`` (columns are lattice vectors).
        pair_i, pair_j : ndarray of int64, shape (M,)
            Candidate pairs from the broad phase.
        pair_shift : ndarray of float64, shape (M, 3)
            Integer image vectors ``n``: the separation is ``r_j - r_i + h n``.
        """

    def contacts(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Contacts:
        """Per-contact forces and overlaps (for analyses); optional."""
        raise NotImplementedError(f"{type(self).__name__} does not report per-contact data")

    def stiffness_scale(self) -> float:
        """A contact stiffness, energy/length², for the preconditioner."""
        return 1.0
