"""Abstract pair potential between grains, its bound evaluator, and what they return.

A :class:`Potential` is parameters plus the rules of which shapes it acts
between.  ``potential.bind(shapes, species)`` prepares, once per run, the
per-species tables its kernel reads and returns an immutable
:class:`BoundPotential` that evaluates energies, forces and contacts::

    bound = potential.bind(state.shapes, state.species)
    ev = bound.evaluate(positions, orientations, cell, pair_i, pair_j, pair_shift)

What a potential needs from a shape is declared as a structural protocol
(:class:`Polyhedral`, :class:`Spherical`), not probed with ``hasattr``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._plugin import Plugin


@runtime_checkable
class Polyhedral(Protocol):
    """A convex polyhedron as the clip kernel reads it (body frame, centroid at the origin).

    Shapes satisfy it structurally (no base class needed): any object with these
    attributes is accepted by :func:`granular.geometry.overlap` and the
    overlap-volume potential.

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Vertices (length).
    faces : sequence of int arrays
        Vertex indices of each face, counter-clockwise seen from outside.
    face_normals : ndarray, shape (F, 3)
        Outward unit normals.
    face_offsets : ndarray, shape (F,)
        Plane offsets (length): the inside is ``face_normals @ x <= face_offsets``.
    """

    @property
    def vertices(self) -> np.ndarray: ...

    @property
    def faces(self) -> Any: ...

    @property
    def face_normals(self) -> np.ndarray: ...

    @property
    def face_offsets(self) -> np.ndarray: ...


@runtime_checkable
class Spherical(Protocol):
    """A sphere as a radial pair law reads it.

    Attributes
    ----------
    diameter : float
        Diameter (length).
    """

    @property
    def diameter(self) -> float: ...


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

    def __len__(self) -> int:
        return len(self.i)

    def mean_depth(self) -> float:
        """Mean contact depth (length; ``overlap`` where no ``depth`` is given), 0 without contacts."""
        if not len(self.i):
            return 0.0
        return float(np.mean(self.overlap if self.depth is None else self.depth))


class Potential(Plugin, ABC):
    """Elastic interaction between grains: parameters and the shapes it acts between.

    A potential is bound once to the shapes and species of a scene
    (:meth:`bind`), which builds the per-species tables its numba kernel reads
    and returns an immutable :class:`BoundPotential`; that evaluator is then
    called many times.  The per-pair loop lives inside the kernel, never in Python.
    """

    #: The :class:`BoundPotential` subclass :meth:`bind` builds.
    Bound: type["BoundPotential"]

    @abstractmethod
    def supports(self, shape) -> bool:
        """Whether this potential can act between grains of ``shape``."""

    @abstractmethod
    def interaction_radius(self, shape) -> float:
        """Radius ``r`` (length) such that grains ``a, b`` interact only if ``|d| < r_a + r_b``."""

    def bind(self, shapes: list, species: np.ndarray) -> "BoundPotential":
        """The evaluator of this potential for ``shapes`` and per-grain ``species``.

        Parameters
        ----------
        shapes : list of Shape
            One shape per species id.
        species : array_like of int, shape (N,)
            Species id of each grain, in ``[0, len(shapes))``.

        Returns
        -------
        BoundPotential
            Immutable; holds read-only per-species tables.

        Raises
        ------
        ValueError
            A shape the potential does not support, or species ids out of range.
        """
        return self.Bound(self, shapes, species)


class BoundPotential(ABC):
    """A potential bound to the shapes and species of one scene: immutable, evaluated many times.

    Built by :meth:`Potential.bind`.  Every array it holds is read-only and no
    attribute can be set after construction, so one evaluator can be shared by
    every stage of a run, its summaries and its analyses.

    Attributes
    ----------
    potential : Potential
        The parameters it was bound from.
    shapes : tuple of Shape
        One per species.
    species : ndarray of int64, shape (N,)
        Species id of each grain (read-only).
    interaction_radii : ndarray, shape (N,)
        ``potential.interaction_radius`` of each grain (length, read-only).
    """

    def __init__(self, potential: Potential, shapes, species):
        shapes = tuple(shapes)
        for s in shapes:
            if not potential.supports(s):
                raise ValueError(f"the {potential.kind or type(potential).__name__!r} potential cannot act "
                                 f"between grains of {getattr(s, 'kind', '') or type(s).__name__!r}")
        species = np.array(species, dtype=np.int64, copy=True)
        if species.ndim != 1:
            raise ValueError("species must be a 1-d array of species ids")
        if species.size and (species.min() < 0 or species.max() >= len(shapes)):
            raise ValueError(f"species ids must lie in [0, {len(shapes)})")
        radii = np.array([potential.interaction_radius(s) for s in shapes], dtype=float)[species]
        values = dict(potential=potential, shapes=shapes, species=species, interaction_radii=radii)
        values.update(self._tables(potential, shapes, species))
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    def _tables(self, potential, shapes, species) -> dict:
        """The per-species tables of the kernel (arrays are made read-only by the caller)."""
        return {}

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable (bind the potential again instead)")

    def __delattr__(self, name):
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.potential!r}, n_grains={self.n_grains})"

    def matches(self, shapes, species) -> bool:
        """Whether this evaluator was bound for exactly ``shapes`` and ``species``."""
        shapes = tuple(shapes)
        species = np.asarray(species)
        return (len(shapes) == len(self.shapes) and all(a is b or a == b for a, b in zip(shapes, self.shapes))
                and species.shape == self.species.shape and bool(np.array_equal(species, self.species)))

    @property
    def n_grains(self) -> int:
        return int(self.species.shape[0])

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

        Returns
        -------
        Evaluation
        """

    def evaluate_lattice(self, fractional: np.ndarray, orientations: np.ndarray | None, cell: np.ndarray,
                         pair_i: np.ndarray, pair_j: np.ndarray, pair_shift: np.ndarray,
                         gradient: np.ndarray) -> Evaluation:
        """:meth:`evaluate` at ``r = h s``, writing the lattice gradient ``∂U/∂s_k = −hᵀ F_k``.

        What :class:`~granular.enthalpy.EnthalpyProblem` calls once per evaluation.  The
        default is ``evaluate(fractional @ cell.T, …)`` and ``gradient[:] = -(forces @ cell)``;
        a potential may fuse the transforms into its kernel (the harmonic spheres do) as
        long as the numbers stay the same.

        Parameters
        ----------
        fractional : ndarray, shape (N, 3)
            Lattice coordinates ``s`` (C-contiguous).
        orientations, cell, pair_i, pair_j, pair_shift
            As for :meth:`evaluate`.
        gradient : ndarray, shape (N, 3)
            Output: ``−hᵀ F_k`` for each grain.

        Returns
        -------
        Evaluation
        """
        from ..kernels.fixed import mm
        ev = self.evaluate(mm(fractional, cell.T), orientations, cell, pair_i, pair_j, pair_shift)
        gradient[...] = -mm(np.asarray(ev.forces, dtype=float), cell)
        return ev

    def contacts(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Contacts:
        """Per-contact forces and overlaps over candidate pairs (for summaries and analyses).

        Same arguments as :meth:`evaluate`; only the pairs that interact are returned.
        Optional: raises ``NotImplementedError`` where the potential has no per-contact data.
        """
        raise NotImplementedError(f"{type(self).__name__} does not report per-contact data")

    def stiffness_scale(self) -> float:
        """A contact stiffness, energy/length², for the preconditioner."""
        return 1.0


def bound(potential, shapes, species) -> BoundPotential:
    """``potential`` bound to ``shapes`` and ``species``.

    An unbound :class:`Potential` is bound here; a :class:`BoundPotential` is
    returned as it is after checking that it was bound for the same shapes and
    species (``ValueError`` otherwise).
    """
    if isinstance(potential, BoundPotential):
        if not potential.matches(shapes, species):
            raise ValueError("the potential was bound for other shapes or species than this state's")
        return potential
    if isinstance(potential, Potential):
        return potential.bind(shapes, species)
    raise TypeError(f"expected a Potential or a BoundPotential, got {type(potential).__name__}")
