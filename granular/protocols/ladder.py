"""Pressure ladder: jam, then lower the pressure stepwise and extrapolate to φ_J."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from ..results import ProtocolSummary
from .base import Protocol, Stage


class LadderParams(Parameters):
    factor: float = Field(0.5, gt=0, lt=1, description="Each step multiplies the pressure by this.")
    steps: int = Field(6, ge=2, description="Number of pressures below the first.")
    fit_points: int = Field(4, ge=2, description="Lowest-pressure points used in the fit.")


class LadderSummary(ProtocolSummary):
    """The extrapolated jamming density (``None`` with fewer than two converged stages)."""

    jamming_density: float | None = Field(None, description="Intercept φ_J of φ(δ̄) at δ̄ = 0.")
    jamming_density_error: float | None = Field(None, description="Standard error of the intercept.")
    fit_slope: float | None = Field(None, description="dφ/dδ̄ of the fit.")
    fit_points: int | None = Field(None, description="Stages in the fit.")


class PressureLadder(Protocol):
    """Jam at ``p``, then re-minimize at ``p·f, p·f², …`` and extrapolate the density.

    At each stage the mean contact depth ``δ̄`` is recorded (for spheres
    ``σ_ij - r``, mean over contacts; for polyhedra the overlap volume over the
    contact area … as the potential reports it).  The jamming density is the
    intercept of a least-squares line ``φ(δ̄)`` through the ``fit_points``
    lowest-pressure stages, with its standard error.
    """

    Params = LadderParams
    Summary = LadderSummary

    def stages(self, pressure, deviatoric):
        out = [Stage("jam", pressure, deviatoric)]
        p = pressure
        for k in range(self.params.steps):
            p *= self.params.factor
            out.append(Stage(f"p{k + 1}", p, deviatoric))
        return out

    def summarize(self, stage_results):
        pts = [(r["mean_contact_depth"], r["density"]) for r in stage_results
               if r.get("converged") and np.isfinite(r.get("mean_contact_depth", np.nan))]
        pts = pts[-self.params.fit_points:]
        if len(pts) < 2:
            return LadderSummary()
        x, y = np.array(pts).T
        A = np.vstack([np.ones_like(x), x]).T
        coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
        dof = max(len(x) - 2, 1)
        resid = y - A @ coef
        s2 = float(resid @ resid) / dof
        cov = s2 * np.linalg.inv(A.T @ A)
        return LadderSummary(jamming_density=float(coef[0]),
                             jamming_density_error=float(np.sqrt(cov[0, 0])),
                             fit_slope=float(coef[1]), fit_points=len(x))
