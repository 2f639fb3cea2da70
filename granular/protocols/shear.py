"""Shear-stress paths after hydrostatic jamming (paper, Sec. III A 2 and III B).

Both protocols jam first at the spec's stress and then change one shear
component of the external stress in pseudo-time, re-minimizing at each step
with all global degrees of freedom active (``shear_cell``, by default the
variable cell), the other components held at their jammed values.  Strain is
measured from the metric against the jammed cell ``h0``:
``ε = ½[(h0ᵀ)⁻¹ g h0⁻¹ - I]``; the volumetric strain is ``V/V0 - 1``.

Sign convention: stresses are compression-positive, like the pressure (so
``σ_int = (1/V) Σ F⊗l`` with repulsive forces is positive), and the metric
strain is extension-positive; a positive ``Δτ_xy`` therefore drives ``ε_xy``
negative, and the differential shear modulus is reported as
``G = -∂Δτ/∂ε`` (positive for a stable packing).

Each step's deviatoric stress is applied in reference-cell form against the
cell at the start of that step, so the Cauchy stress reached differs from the
target by O(strain increment × τ).
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Protocol, Stage

_COMPONENTS = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def _shear(deviatoric, component, value):
    a, b = _COMPONENTS[component]
    tau = np.array(deviatoric, dtype=float).copy()
    tau[a, b] += value
    tau[b, a] += value
    return tau


def strain_path(stage_results, component="xy"):
    """Strain ``ε_ab`` and volumetric strain of every stage after the first, from the cells."""
    a, b = _COMPONENTS[component]
    h0 = np.array(stage_results[0]["cell"], dtype=float)
    h0inv = np.linalg.inv(h0)
    V0 = abs(np.linalg.det(h0))
    eps, vol = [], []
    for r in stage_results[1:]:
        h = np.array(r["cell"], dtype=float)
        g = h.T @ h
        e = 0.5 * (h0inv.T @ g @ h0inv - np.eye(3))
        eps.append(e[a, b])
        vol.append(abs(np.linalg.det(h)) / V0 - 1.0)
    return np.array(eps), np.array(vol)


def detect_yield(stress, strain, factor):
    """First step whose strain increment exceeds ``factor`` × the median increment
    per unit stress increment of the loading so far (a plastic jump); ``None`` if none."""
    ds = np.diff(np.concatenate([[0.0], stress]))
    de = np.diff(np.concatenate([[0.0], strain]))
    with np.errstate(divide="ignore", invalid="ignore"):
        compliance = np.abs(de / ds)
    for k in range(3, len(compliance)):
        ref = np.median(compliance[:k][np.isfinite(compliance[:k])])
        if np.isfinite(compliance[k]) and ref > 0 and compliance[k] > factor * ref:
            return k
    return None


class ShearParams(Parameters):
    component: str = Field("xy", pattern="^(xy|xz|yz)$", description="Shear component varied.")
    shear_cell: dict = Field(default_factory=lambda: {"kind": "variable"},
                             description="Cell strategy during the shear steps.")
    yield_factor: float = Field(5.0, gt=1, description="A strain increment this many times the "
                                "running median compliance marks yield.")
    flow_strain: float = Field(0.3, gt=0, description="Stop ('flowed') beyond this shear strain.")


class OscillatoryParams(ShearParams):
    amplitude: float = Field(1e-3, gt=0, description="Δτ amplitude over the pressure.")
    periods: float = Field(2.0, gt=0, le=100)
    steps_per_period: int = Field(24, ge=4, le=10_000)


class OscillatoryShear(Protocol):
    """Jam, then ``σ_ab(t) = σ⁰_ab + Δτ sin(2π t)``: strain response, Lissajous
    loop, differential shear modulus ``G = ∂Δτ/∂ε`` and yield detection (paper Fig. 4)."""

    Params = OscillatoryParams
    analyses_every_stage = True

    def stages(self, pressure, deviatoric):
        p = self.params
        out = [Stage("jam", pressure, deviatoric)]
        n = int(round(p.periods * p.steps_per_period))
        for k in range(1, n + 1):
            t = k / p.steps_per_period
            dtau = p.amplitude * pressure * np.sin(2 * np.pi * t)
            out.append(Stage(f"t{k}", pressure, _shear(deviatoric, p.component, dtau), p.shear_cell))
        self._dtau = [0.0] + [p.amplitude * pressure * np.sin(2 * np.pi * k / p.steps_per_period)
                              for k in range(1, n + 1)]
        return out

    def summarize(self, stage_results):
        return _shear_summary(self, stage_results)

    def should_stop(self, stage_results):
        return _flowed(self, stage_results)


class RampParams(ShearParams):
    max_ratio: float = Field(0.05, gt=0, description="Largest τ/p of the ramp.")
    steps: int = Field(20, ge=2, le=10_000, description="Steps up (and as many back).")
    back: bool = Field(True, description="Ramp back to zero shear after the top.")


class ShearRamp(Protocol):
    """Jam, then ramp ``τ_ab/p`` up to ``max_ratio`` and back (paper Fig. 6).

    The schedule ends early with ``outcome = "flowed"`` when a step does not
    converge or the shear strain exceeds ``flow_strain``."""

    Params = RampParams
    analyses_every_stage = True

    def stages(self, pressure, deviatoric):
        p = self.params
        up = [p.max_ratio * k / p.steps for k in range(1, p.steps + 1)]
        path = up + (up[-2::-1] + [0.0] if p.back else [])
        self._dtau = [0.0] + [r * pressure for r in path]
        out = [Stage("jam", pressure, deviatoric)]
        for k, r in enumerate(path, 1):
            out.append(Stage(f"tau{k}", pressure, _shear(deviatoric, p.component, r * pressure), p.shear_cell))
        return out

    def summarize(self, stage_results):
        return _shear_summary(self, stage_results)

    def should_stop(self, stage_results):
        return _flowed(self, stage_results)


def _flowed(proto, results):
    if len(results) < 2:
        return None
    last = results[-1]
    if not last.get("converged", False):
        return f"flowed: step {len(results) - 1} ({last.get('label')}) did not converge ({last.get('message')})"
    eps, _ = strain_path(results, proto.params.component)
    if abs(eps[-1]) > proto.params.flow_strain:
        return f"flowed: shear strain {eps[-1]:.3g} beyond flow_strain {proto.params.flow_strain}"
    return None


def _shear_summary(proto, results):
    if len(results) < 2:
        return {"shear_steps": 0}
    pressure = results[0]["pressure_ext"]
    eps, vol = strain_path(results, proto.params.component)
    dtau = np.array(proto._dtau[1:len(results)])
    k = detect_yield(dtau, eps, proto.params.yield_factor)
    with np.errstate(divide="ignore", invalid="ignore"):
        # stresses are compression-positive (like the pressure) while the metric strain is
        # extension-positive, so a stable solid has dΔτ/dε < 0: G is reported positive.
        G = -np.diff(np.concatenate([[0.0], dtau])) / np.diff(np.concatenate([[0.0], eps]))
    pre = G[: k if k is not None else len(G)]
    pre = pre[np.isfinite(pre)]
    return {"shear_steps": int(len(eps)), "shear_stress": dtau.tolist(), "shear_strain": eps.tolist(),
            "volumetric_strain": vol.tolist(),
            "shear_modulus": float(np.median(pre)) if len(pre) else float("nan"),
            "yield_step": -1 if k is None else int(k + 1),
            "yield_stress_ratio": float("nan") if k is None else float(dtau[k] / pressure)}
