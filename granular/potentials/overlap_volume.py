"""Overlap-volume potential between soft convex polyhedra (Smith et al., PRE 89, 042203 (2014))."""
from __future__ import annotations

import threading

import numpy as np
from pydantic import Field

from .._fixedmath import cbrt
from .._plugin import Parameters
from .base import BoundPotential, Contacts, Evaluation, Polyhedral, Potential


class OverlapVolumeParams(Parameters):
    modulus: float = Field(1.0, gt=0, description="Modulus Y (energy/length³). Pressure is in units of Y.")


class BoundOverlapVolume(BoundPotential):
    """:class:`OverlapVolume` bound to a scene: the packed clip tables of its species.

    Attributes
    ----------
    tables : tuple of ndarray
        ``voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab``
        (:func:`granular.kernels.clip.pack_species`), read-only.
    volumes : ndarray, shape (S,)
        Volume of each species (length³).
    radii : ndarray, shape (S,)
        Bounding radius of each species used by the kernel's sphere checks
        (never below the farthest vertex).
    """

    _TABLE_KEYS = ("voff", "verts", "foff", "normals", "offsets", "goff", "gvmap", "gnbr", "gflab")

    def _tables(self, potential, shapes, species) -> dict:
        from ..kernels import clip
        from ..geometry import packed

        packs = [packed(s) for s in shapes]
        t = clip.pack_species(packs)
        tables = tuple(t[k] for k in self._TABLE_KEYS)
        for a in tables:
            a.flags.writeable = False
        volumes = np.array([float(s.volume) for s in shapes])
        radii = np.array([max(float(s.circumradius), float(np.linalg.norm(p["verts"], axis=1).max()))
                          for s, p in zip(shapes, packs)])
        # work buffers of the parallel pair loop, per calling thread (kept between evaluations)
        return {"tables": tables, "volumes": volumes, "radii": radii, "_work": threading.local()}

    def _buffers(self, m: int):
        """Per-pair work buffers of :func:`~granular.kernels.clip.overlap_pair_loop_parallel`."""
        from ..kernels.clip import PAIR_RESULT_SIZE

        work = self._work
        res = getattr(work, "res", None)
        if res is None or res.shape[0] < m:
            work.res = res = np.empty((max(m, 1024) * 5 // 4, PAIR_RESULT_SIZE))
            work.status = np.empty(res.shape[0], dtype=np.int8)
        return res, work.status

    def _run(self, positions, orientations, cell, pair_i, pair_j, pair_shift, per_pair=True):
        from .._numba import active_threads
        from ..kernels.clip import PARALLEL_MIN_PAIRS, overlap_pair_loop, overlap_pair_loop_parallel

        n = self.species.shape[0]
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        if positions.shape != (n, 3):
            raise ValueError(f"positions must have shape ({n}, 3), got {positions.shape}")
        if orientations is None:
            raise ValueError("the overlap-volume potential needs orientations (N, 4)")
        orientations = np.ascontiguousarray(orientations, dtype=np.float64)
        if orientations.shape != (n, 4):
            raise ValueError(f"orientations must have shape ({n}, 4), got {orientations.shape}")
        # the same numbers either way; the thread pool only where there is work to share
        parallel = active_threads() > 1 and len(pair_i) >= PARALLEL_MIN_PAIRS
        args = (*self.tables, self.volumes, self.radii, self.species,
                positions, orientations, np.ascontiguousarray(cell, dtype=np.float64),
                np.ascontiguousarray(pair_i, dtype=np.int64),
                np.ascontiguousarray(pair_j, dtype=np.int64),
                np.ascontiguousarray(pair_shift, dtype=np.float64),
                float(self.potential.params.modulus))
        out = (overlap_pair_loop_parallel(*args, *self._buffers(len(pair_i)), per_pair) if parallel
               else overlap_pair_loop(*args, per_pair))
        if out[8] != 0:
            raise RuntimeError(f"clip work buffers overflowed for {out[8]} pairs (please report)")
        return out

    def evaluate(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Evaluation:
        e, forces, torques, virial, nc, fsum, _, _, _, stiffness, bulk = self._run(
            positions, orientations, cell, pair_i, pair_j, pair_shift, per_pair=False)
        # stiffness: Σ over each grain's contacts of the Gauss-Newton normal stiffness
        # ½ Y |∂V/∂t|² / V_p; bulk: Σ_k k_k |d_k|² (both for the preconditioner only).
        return Evaluation(float(e), forces, torques, virial, int(nc), float(fsum), stiffness, float(bulk))

    def contacts(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Contacts:
        out = self._run(positions, orientations, cell, pair_i, pair_j, pair_shift)
        vol, force = out[6], out[7]
        mask = vol > 0.0
        pair_i = np.asarray(pair_i, dtype=np.int64)
        pair_j = np.asarray(pair_j, dtype=np.int64)
        pair_shift = np.asarray(pair_shift, dtype=np.float64)
        positions = np.asarray(positions, dtype=np.float64)
        from ..kernels.fixed import mm
        branch = positions[pair_j] - positions[pair_i] + mm(pair_shift, np.asarray(cell, dtype=np.float64).T)
        vm, fm = vol[mask], force[mask]
        vp = 0.5 * (self.volumes[self.species[pair_i[mask]]] + self.volumes[self.species[pair_j[mask]]])
        fnorm = np.sqrt(np.einsum("ij,ij->i", fm, fm))
        modulus = self.potential.params.modulus
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(fnorm > 0, modulus * vm * vm / (2.0 * vp * fnorm), 0.0)
        return Contacts(pair_i[mask], pair_j[mask], pair_shift[mask], fm, branch[mask], vm, depth)

    def stiffness_scale(self) -> float:
        """``Y V_p^{1/3} / 2``: ``d²E/dδ²`` of a face–face contact of area ``V_p^{2/3}``.

        (``V = A δ`` gives ``E = Y A² δ²/(4 V_p)``, stiffness ``Y A²/(2 V_p)``.)
        ``V_p`` is the mean species volume.
        """
        vp = float(np.mean(self.volumes))
        return 0.5 * self.potential.params.modulus * cbrt(vp)


class OverlapVolume(Potential):
    """``E_ab = 0.25 Y V_ab² / V_p``, ``V_ab`` the intersection volume of grains ``a`` and ``b``.

    Acts between shapes with orientation that are
    :class:`~granular.potentials.base.Polyhedral` (convex polyhedra).
    Forces and torques are the exact derivatives of the energy, computed from
    the faces of the clipped intersection polyhedron
    (:mod:`granular.kernels.clip`): ``F_b = −(Y V/2V_p) Σ_{faces of b} n area``,
    torques likewise from the faces' first moments about each centroid.

    For unlike species, ``V_p = (V_a + V_b)/2`` (the mean grain volume).

    Units: lengths as the shapes', energies in ``Y·length³``, pressure in ``Y``.

    References
    ----------
    K. C. Smith, I. Srivastava, T. S. Fisher, M. Alam, Phys. Rev. E 89, 042203 (2014).
    """

    Params = OverlapVolumeParams
    Bound = BoundOverlapVolume

    def supports(self, shape) -> bool:
        return bool(getattr(shape, "has_orientation", False)) and isinstance(shape, Polyhedral)

    def interaction_radius(self, shape) -> float:
        return float(shape.circumradius)
