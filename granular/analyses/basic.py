"""Stress and contact analyses."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Analysis, AnalysisInput, contacts_of


class StressParams(Parameters):
    pass


class StressAnalysis(Analysis):
    """Density, internal stress ``σ_int = (1/V) Σ F ⊗ l``, ``p_int/p_ext`` and ``τ_max``.

    ``τ_max`` is half the spread of the principal values of the symmetric part
    of ``σ_int`` (compression positive).
    """

    Params = StressParams

    def compute(self, data: AnalysisInput) -> dict:
        c = contacts_of(data)
        st = data.state
        V = st.volume
        sigma = np.einsum("ki,kj->ij", c.force, c.branch) / V if len(c.i) else np.zeros((3, 3))
        lam = np.linalg.eigvalsh(0.5 * (sigma + sigma.T))
        p_int = float(np.trace(sigma) / 3.0)
        return {"density": st.density, "stress": sigma, "p_int": p_int,
                "pressure_ratio": p_int / data.pressure,
                "max_shear": float(0.5 * (lam[-1] - lam[0])),
                "max_shear_ratio": float(0.5 * (lam[-1] - lam[0]) / data.pressure),
                "principal_stresses": lam}


class ContactParams(Parameters):
    min_contacts: int | None = Field(None, ge=1, description="Grains with fewer contacts are rattlers "
                                     "(removed iteratively). Default: 4 (d+1) for spheres, 7 for "
                                     "grains with orientations.")


class ContactAnalysis(Analysis):
    """Contact number ``Z`` with rattlers removed iteratively.

    A grain with fewer than ``min_contacts`` contacts among non-rattlers is a
    rattler; removal repeats until stable.  Reports the mean ``Z`` of all grains,
    of the non-rattlers, and the rattler count and fraction.
    """

    Params = ContactParams

    def compute(self, data: AnalysisInput) -> dict:
        c = contacts_of(data)
        st = data.state
        n = st.n_grains
        zmin = self.params.min_contacts or (7 if st.oriented.any() else 4)
        alive = np.ones(n, dtype=bool)
        while True:
            keep = alive[c.i] & alive[c.j] & (c.i != c.j)
            z = np.bincount(np.concatenate([c.i[keep], c.j[keep]]), minlength=n)
            new = alive & (z >= zmin)
            if np.array_equal(new, alive):
                break
            alive = new
        zall = np.bincount(np.concatenate([c.i, c.j]), minlength=n)
        return {"n_contacts": int(len(c.i)), "contact_number": float(zall.mean()),
                "contact_number_nonrattler": float(z[alive].mean()) if alive.any() else 0.0,
                "n_rattlers": int(n - alive.sum()), "rattler_fraction": float(1 - alive.mean()),
                "rattler_threshold": int(zmin)}
