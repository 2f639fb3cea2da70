"""Harmonic soft spheres (O'Hern, Silbert, Liu & Nagel, PRE 68, 011306 (2003))."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Contacts, Evaluation, Potential


class HarmonicParams(Parameters):
    epsilon: float = Field(1.0, gt=0, description="Energy scale ε (energy units). Pressure is in ε/length³.")


class HarmonicSpheres(Potential):
    """``E_ij = (ε/2)(1 - r/σ_ij)²`` for ``r < σ_ij``, ``σ_ij = (d_i + d_j)/2``.

    Mono- and polydisperse spheres.  Units: lengths in the unit of the
    diameters, energies in ε, pressure in ε/length³.

    References
    ----------
    C. S. O'Hern, L. E. Silbert, A. J. Liu, S. R. Nagel, Phys. Rev. E 68, 011306 (2003).
    """

    Params = HarmonicParams

    def supports(self, shape) -> bool:
        return not shape.has_orientation and hasattr(shape, "diameter")

    def interaction_radius(self, shape) -> float:
        return 0.5 * shape.diameter

    def prepare(self, shapes, species):
        for s in shapes:
            if not self.supports(s):
                raise ValueError(f"the harmonic potential acts between spheres; got {s.kind!r}")
        from ..kernels.spheres import harmonic_pairs

        self._kernel = harmonic_pairs
        diam = np.array([s.diameter for s in shapes], dtype=float)
        self._diameters = np.ascontiguousarray(diam[np.asarray(species)])

    def evaluate(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Evaluation:
        harmonic_pairs = self._kernel
        n = positions.shape[0]
        forces = np.zeros((n, 3))
        virial = np.zeros((3, 3))
        stiffness = np.zeros(n)
        e, nc, fsum, bulk = harmonic_pairs(positions, self._diameters, cell, pair_i, pair_j, pair_shift,
                                           self.params.epsilon, forces, virial, stiffness)
        return Evaluation(float(e), forces, None, virial, int(nc), float(fsum), stiffness, float(bulk))

    def contacts(self, positions, orientations, cell, pair_i, pair_j, pair_shift) -> Contacts:
        from ..kernels.spheres import harmonic_contacts

        mask, f, b, d = harmonic_contacts(positions, self._diameters, cell, pair_i, pair_j,
                                          pair_shift, self.params.epsilon)
        return Contacts(pair_i[mask], pair_j[mask], pair_shift[mask], f[mask], b[mask], d[mask])

    def stiffness_scale(self) -> float:
        d = float(np.mean(self._diameters))
        return self.params.epsilon / d ** 2
