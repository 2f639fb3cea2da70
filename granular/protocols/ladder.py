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
    """The extrapolated jamming density (``None`` with fewer than two converged stages).

    ``jamming_density`` and its ``jamming_density_error`` (statistical: the standard error
    of the intercept) come from the linear fit in the mean contact depth; the other fit
    forms of :func:`jamming_density_forms` give ``jamming_density_systematic``, half the
    spread of all the forms that could be fitted (docs/physics.md, "Jamming density").
    """

    jamming_density: float | None = Field(None, description="Intercept φ_J of φ(δ̄) at δ̄ = 0.")
    jamming_density_error: float | None = Field(None, description="Standard error of the intercept.")
    fit_slope: float | None = Field(None, description="dφ/dδ̄ of the fit.")
    fit_points: int | None = Field(None, description="Stages in the fit.")
    jamming_density_two_lowest: float | None = Field(
        None, description="φ_J of the line through the two lowest-pressure stages (φ against δ̄).")
    jamming_density_quadratic: float | None = Field(
        None, description="φ_J of a quadratic in δ̄ through the fit points (≥ 3).")
    jamming_density_power: float | None = Field(
        None, description="φ_J of φ = φ_J + a·p^b through the fit points (≥ 3; b fitted).")
    power_exponent: float | None = Field(None, description="b of the power-law form.")
    jamming_density_systematic: float | None = Field(
        None, description="Half the spread (max − min)/2 of the fit forms' φ_J: the systematic "
        "error of the extrapolation, quoted beside the statistical jamming_density_error.")
    fit_forms: int | None = Field(None, description="Fit forms behind the systematic error.")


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
        pts = [(r["mean_contact_depth"], r["density"], r["pressure_ext"]) for r in stage_results
               if r.get("converged") and np.isfinite(r.get("mean_contact_depth", np.nan))]
        pts = pts[-self.params.fit_points:]
        if len(pts) < 2:
            return LadderSummary()
        x, y, p = np.array(pts).T
        A = np.vstack([np.ones_like(x), x]).T
        coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
        dof = max(len(x) - 2, 1)
        resid = y - A @ coef
        s2 = float(resid @ resid) / dof
        cov = s2 * np.linalg.inv(A.T @ A)
        forms = jamming_density_forms(x, y, p)
        vals = [v for v in (forms["linear"], forms["two_lowest"], forms["quadratic"], forms["power"])
                if v is not None]
        return LadderSummary(jamming_density=float(coef[0]),
                             jamming_density_error=float(np.sqrt(cov[0, 0])),
                             fit_slope=float(coef[1]), fit_points=len(x),
                             jamming_density_two_lowest=forms["two_lowest"],
                             jamming_density_quadratic=forms["quadratic"],
                             jamming_density_power=forms["power"], power_exponent=forms["power_exponent"],
                             jamming_density_systematic=0.5 * (max(vals) - min(vals)),
                             fit_forms=len(vals))


def _power_fit(p, y, b):
    """Least squares of ``y = φ_J + a p^b`` at fixed ``b``: ``(φ_J, a, sum of squares)``."""
    A = np.vstack([np.ones_like(p), (p / p.max()) ** b]).T
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    r = y - A @ coef
    return float(coef[0]), float(coef[1]), float(r @ r)


def jamming_density_forms(depth, density, pressure, b_range=(0.05, 3.0)) -> dict:
    """φ_J, the zero-depth (zero-pressure) limit of a ladder, by four fit forms.

    Parameters
    ----------
    depth, density, pressure : arrays (K,)
        Mean contact depth δ̄, φ and p of the stages in the fit, highest pressure first.
    b_range : (float, float)
        Exponents searched by the power-law form.

    Returns
    -------
    dict
        ``linear`` (least-squares line φ(δ̄) through all points), ``two_lowest`` (the line
        through the two lowest-pressure points), ``quadratic`` (φ(δ̄) quadratic, ≥ 3 points),
        ``power`` and ``power_exponent`` (``φ = φ_J + a·p^b``, ``b`` by least squares over
        ``b_range``, ≥ 3 points; with three points the fit is exact); ``None`` where a form
        has too few points.  Contact depth scales with p differently by contact type
        (vertex contacts: δ ~ p^0.2 for tetrahedra), so the forms differ by how they
        extrapolate: their spread is the systematic error of φ_J.
    """
    x, y, p = (np.asarray(v, dtype=float) for v in (depth, density, pressure))
    order = np.argsort(-p, kind="stable")          # highest pressure first
    x, y, p = x[order], y[order], p[order]
    out = {"linear": None, "two_lowest": None, "quadratic": None, "power": None, "power_exponent": None}
    if len(x) < 2:
        return out
    out["linear"] = float(np.polyfit(x, y, 1)[1])
    x2, y2 = x[-2:], y[-2:]
    out["two_lowest"] = float(y2[1] - (y2[1] - y2[0]) / (x2[1] - x2[0]) * x2[1]) if x2[1] != x2[0] else None
    if len(x) >= 3:
        out["quadratic"] = float(np.polyfit(x, y, 2)[2])
        from scipy.optimize import minimize_scalar

        grid = np.geomspace(b_range[0], b_range[1], 121)
        ssr = [_power_fit(p, y, b)[2] for b in grid]
        i = int(np.argmin(ssr))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        best = minimize_scalar(lambda b: _power_fit(p, y, b)[2], bounds=(lo, hi), method="bounded",
                               options={"xatol": 1e-10})
        b = float(best.x) if best.fun <= ssr[i] else float(grid[i])
        out["power"], out["power_exponent"] = _power_fit(p, y, b)[0], b
    return out
