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
    cost = "cheap"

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
    rattler; removal repeats until stable (:func:`granular.contacts.rattlers`, the
    same function the stage summary uses; a contact with a grain's own periodic
    image counts twice, once per image it touches).  Reports the mean ``Z`` of all grains,
    of the non-rattlers, and the rattler count and fraction.
    """

    Params = ContactParams
    cost = "cheap"

    def compute(self, data: AnalysisInput) -> dict:
        from ..contacts import default_min_contacts, rattlers

        c = contacts_of(data)
        st = data.state
        zmin = self.params.min_contacts or default_min_contacts(st)
        r = rattlers(st.n_grains, c, zmin)
        return {"n_contacts": int(len(c.i)), "contact_number": r.contact_number_all,
                "contact_number_nonrattler": r.contact_number,
                "n_rattlers": r.n_rattlers, "rattler_fraction": r.rattler_fraction,
                "rattler_threshold": int(zmin)}
