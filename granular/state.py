"""The configuration of a packing: cell, lattice coordinates, orientations, species."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _fixed():
    """granular.kernels.fixed (numba), imported on first use."""
    from .kernels import fixed
    return fixed


def symmetric_sqrt(g: np.ndarray) -> np.ndarray:
    """The symmetric positive root ``h = g^(1/2)`` of a metric (3, 3)."""
    fx = _fixed()
    lam, Q = fx.eigh3(np.asarray(g, dtype=float))
    if not np.all(np.isfinite(lam)) or lam[0] <= 0:
        raise FloatingPointError(f"metric is not positive definite (eigenvalues {lam})")
    return fx.mm(Q * np.sqrt(lam), np.ascontiguousarray(Q.T))


@dataclass
class State:
    """A packing.

    Attributes
    ----------
    cell : ndarray, shape (3, 3)
        Cell matrix ``h``; columns are the lattice vectors (length units).
        granular keeps it symmetric (``h = g^(1/2)``) during minimization.
    fractional : ndarray, shape (N, 3)
        Lattice coordinates ``s`` of the centroids (``r = h s``), not wrapped.
    orientations : ndarray, shape (N, 4) or None
        Unit quaternions ``(w, x, y, z)``, body → lab, for every grain; ``None``
        when no grain has an orientation (spheres).  Grains whose shape has no
        orientation hold the identity.
    species : ndarray of int, shape (N,)
        Species index ``k`` of each grain into ``shapes``.
    shapes : list of Shape
        One shape per species.
    """

    cell: np.ndarray
    fractional: np.ndarray
    orientations: np.ndarray | None
    species: np.ndarray
    shapes: list = field(default_factory=list)

    def __post_init__(self):
        self.cell = np.ascontiguousarray(self.cell, dtype=float)
        self.fractional = np.ascontiguousarray(self.fractional, dtype=float)
        self.species = np.ascontiguousarray(self.species, dtype=np.int64)
        if self.orientations is not None:
            self.orientations = np.ascontiguousarray(self.orientations, dtype=float)

    @property
    def n_grains(self) -> int:
        return len(self.fractional)

    @property
    def volume(self) -> float:
        """Cell volume ``|det h|``."""
        return float(abs(_fixed().det3(np.asarray(self.cell, dtype=float))))

    @property
    def positions(self) -> np.ndarray:
        """Cartesian centroids ``r = h s``, shape (N, 3)."""
        return _fixed().mm(np.asarray(self.fractional, dtype=float), np.asarray(self.cell, dtype=float).T)

    @property
    def grain_volume(self) -> float:
        """Total volume of the grains."""
        vols = np.array([s.volume for s in self.shapes])
        return float(vols[self.species].sum())

    @property
    def density(self) -> float:
        """Packing fraction ``φ = Σ V_p / V``."""
        return self.grain_volume / self.volume

    @property
    def oriented(self) -> np.ndarray:
        """Boolean mask of grains whose shape has an orientation."""
        flags = np.array([s.has_orientation for s in self.shapes], dtype=bool)
        return flags[self.species]

    def wrapped(self) -> "State":
        """A copy with lattice coordinates wrapped into [0, 1)."""
        s = self.fractional - np.floor(self.fractional)
        s[s >= 1.0] = 0.0
        return State(self.cell.copy(), s, None if self.orientations is None else self.orientations.copy(),
                     self.species.copy(), list(self.shapes))

    def copy(self) -> "State":
        return State(self.cell.copy(), self.fractional.copy(),
                     None if self.orientations is None else self.orientations.copy(),
                     self.species.copy(), list(self.shapes))

    def reduced(self) -> "State":
        """The same packing in a reduced (least skewed) lattice basis ``h M``.

        ``M`` is integer and unimodular (det +1), found by greedy pairwise (Lagrange/Gauss)
        reduction of the lattice vectors; lattice coordinates become ``M⁻¹ s``, Cartesian
        positions and orientations are unchanged.  Strongly skewed cells (after a long shear
        path, or given by a user) otherwise cost precision: ``r = h s`` loses digits when
        the lattice vectors are many grain sizes long.
        """
        return self.transformed(np.eye(3), self.reduction_basis())

    def reduction_basis(self) -> np.ndarray:
        """The unimodular ``M`` (integer, det +1) of :meth:`reduced`: ``h_reduced = h M``."""
        dot = _fixed().dot
        h = np.array(self.cell, dtype=float)
        M = np.eye(3, dtype=np.int64)
        for _ in range(100):
            changed = False
            for a in range(3):
                for b in range(3):
                    if a == b:
                        continue
                    k = int(np.rint(dot(h[:, a], h[:, b]) / dot(h[:, b], h[:, b])))
                    if k != 0:
                        h[:, a] -= k * h[:, b]
                        M[:, a] -= k * M[:, b]
                        changed = True
            if not changed:
                break
        return M  # each step is a shear of the basis: det M = +1, the handedness is kept

    def transformed(self, rotation: np.ndarray, basis: np.ndarray) -> "State":
        """The same packing seen in a rotated frame and another lattice basis.

        Parameters
        ----------
        rotation : ndarray (3, 3)
            Proper rotation ``R``: Cartesian positions become ``R r`` and orientations
            ``R ∘ q``.
        basis : ndarray (3, 3) of int
            Unimodular ``M`` (det +1, keeping the handedness): the cell becomes ``R h M`` and
            lattice coordinates ``M⁻¹ s``.

        Returns
        -------
        State
            The same grains (contacts, energies and densities unchanged).
        """
        R = np.asarray(rotation, dtype=float)
        M = np.asarray(basis)
        if M.dtype.kind not in "iu" or round(np.linalg.det(M)) != 1:
            raise ValueError(f"basis must be an integer matrix of determinant +1, got {M.tolist()}")
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-10) or np.linalg.det(R) < 0:
            raise ValueError(f"rotation must be a proper rotation matrix, got {R.tolist()}")
        q = None if self.orientations is None else self.orientations.copy()
        if q is not None and not np.array_equal(R, np.eye(3)):
            from scipy.spatial.transform import Rotation
            rot = Rotation.from_matrix(R) * Rotation.from_quat(q[:, [1, 2, 3, 0]])
            q = rot.as_quat()[:, [3, 0, 1, 2]]
        identity = np.array_equal(M, np.eye(3))
        fx = _fixed()
        # M⁻¹ of a unimodular integer matrix is integer: the adjugate gives it exactly
        s = self.fractional if identity else fx.mm(np.asarray(self.fractional, dtype=float),
                                                   np.ascontiguousarray(fx.inv3(M.astype(float)).T))
        cell = self.cell.copy() if identity else fx.mm(np.asarray(self.cell, dtype=float), M.astype(float))
        return State(cell if np.array_equal(R, np.eye(3)) else fx.mm(R, cell), s.copy(), q, self.species.copy(),
                     list(self.shapes))

    def symmetrized(self) -> "State":
        """The same packing with a symmetric cell matrix ``h = (hᵀh)^(1/2)``.

        ``h = R h_sym`` (polar decomposition); Cartesian positions and
        orientations are rotated by ``Rᵀ`` so the packing is unchanged."""
        fx = _fixed()
        h = np.asarray(self.cell, dtype=float)
        g = fx.mm(h.T, h)
        hs = symmetric_sqrt(g)
        R = fx.mm(h, fx.inv3(hs))
        if np.allclose(R, np.eye(3), atol=1e-13):
            return self.copy()
        out = self.transformed(R.T, np.eye(3, dtype=np.int64))
        out.cell = hs  # Rᵀ h up to round-off; the exact symmetric root
        return out
