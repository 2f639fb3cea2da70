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

Yield (plastic reorganization) is one criterion, a strain jump (:func:`detect_yield`,
docs/physics.md): a step yields when its compliance ``−Δε/Δτ`` exceeds ``yield_jump`` ×
``1/G``, ``G`` the elastic modulus of the path so far (the median step modulus of the
steps before it that did not yield).  The paper's Fig. 4 marks yield where the strain
jumps.  Two diagnostics are reported beside it, not as yield: the first step whose
non-affine motion of the grains per unit stress step exceeds ``yield_factor`` × its
path median (:func:`detect_nonaffine_event`, with :func:`rearrangement`) and the
largest such event, and the onset of contraction after dilation (Fig. 6).
All stage states share the frame and lattice basis of the jammed state, so strains
and displacements compare like with like.

Each step's deviatoric stress is applied in reference-cell form against the
cell at the start of that step; the run loop then re-bases the reference cell and
minimizes again until the Cauchy stress reached is the target, σ_int = σ_ext, within
the tolerance (:meth:`granular.loop.Run._balance`).
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal

import numpy as np
from pydantic import Field

from .._fixedmath import cbrt, sin as fsin
from .._plugin import Parameters, PluginField
from ..results import ProtocolSummary, StageMeasures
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
    from ..kernels.fixed import det3, inv3, mm   # one rounding order on every CPU
    h0 = np.array(stage_results[0]["cell"], dtype=float)
    h0inv = inv3(h0)
    V0 = abs(det3(h0))
    eps, vol = [], []
    for r in stage_results[1:]:
        h = np.array(r["cell"], dtype=float)
        g = mm(h.T, h)
        e = 0.5 * (mm(mm(h0inv.T, g), h0inv) - np.eye(3))
        eps.append(e[a, b])
        vol.append(abs(det3(h)) / V0 - 1.0)
    return np.array(eps), np.array(vol)


def rearrangement(previous, current) -> dict:
    """How far the grains moved, beyond the affine deformation of the cell, between two
    stage states (the same grains, the same lattice basis).

    Grain ``i`` keeps its lattice coordinates under an affine deformation, so its
    non-affine displacement is ``u_i = h (s_i − s_i^prev)`` (minimum image, with ``h``
    the current cell) less the mean over the grains (a rigid translation is a zero mode).
    A grain that moved half a cell or more in one step is seen at its nearest image (only
    tiny cells or flow reach that).

    Parameters
    ----------
    previous, current : State

    Returns
    -------
    dict
        ``nonaffine_rms`` and ``nonaffine_max``: ``|u|`` over the grains in units of
        the length per grain ``(V/N)^(1/3)``; ``rotation_rms`` (radians, grains with
        orientations; 0 otherwise).
    """
    ds = current.fractional - previous.fractional
    ds -= np.rint(ds)
    from ..kernels.fixed import det3, mm
    cell = np.asarray(current.cell, dtype=float)
    u = mm(np.asarray(ds, dtype=float), cell.T)
    u -= u.mean(axis=0)
    n = len(u)
    length = cbrt(abs(det3(cell)) / n)
    d = np.sqrt(np.einsum("ij,ij->i", u, u)) / length
    rot = 0.0
    q0, q1 = previous.orientations, current.orientations
    if q0 is not None and q1 is not None and current.oriented.any():
        m = current.oriented
        dot = np.clip(np.abs(np.einsum("ij,ij->i", q0[m], q1[m])), 0.0, 1.0)
        rot = float(np.sqrt(np.mean((2.0 * np.arccos(dot)) ** 2)))
    return {"nonaffine_rms": float(np.sqrt(np.mean(d * d))), "nonaffine_max": float(d.max()),
            "rotation_rms": rot}


def _merged_steps(stress, moved):
    """Indices of the steps that moved the packing, with the stress increment each one
    carries (a step the minimizer did not move, within the tolerance, passes its stress
    increment on to the next step that does)."""
    ds = np.diff(np.concatenate([[0.0], np.asarray(stress, dtype=float)]))
    keep, inc, carried = [], [], 0.0
    for k in range(len(ds)):
        carried += ds[k]
        if moved is None or moved[k]:
            keep.append(k)
            inc.append(carried)
            carried = 0.0
    return np.array(keep, dtype=int), np.abs(np.array(inc, dtype=float))


def _rates(stress, measure, moved):
    """The steps that moved and their rearrangement per unit stress step."""
    keep, ds = _merged_steps(stress, moved)
    m = np.asarray(measure, dtype=float)[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        return keep, np.where(ds > 0, m / ds, np.nan)


def _strain_steps(stress, strain, moved):
    """The steps that moved, their signed stress increments and strain increments (a step
    the minimizer did not move passes its stress increment on to the next that does)."""
    s = np.asarray(stress, dtype=float)
    e = np.asarray(strain, dtype=float)
    ds = np.diff(np.concatenate([[0.0], s]))
    keep, dtau, carried = [], [], 0.0
    for k in range(len(ds)):
        carried += ds[k]
        if moved is None or moved[k]:
            keep.append(k)
            dtau.append(carried)
            carried = 0.0
    keep = np.array(keep, dtype=int)
    deps = np.diff(np.concatenate([[0.0], e[keep]])) if len(keep) else np.zeros(0)
    return keep, np.array(dtau, dtype=float), deps


#: Default strain-jump factor ``k`` of the yield criterion (docs/physics.md, "Yield").
YIELD_JUMP = 10.0


def detect_yield(stress, strain, jump=YIELD_JUMP, moved=None, min_steps=3):
    """The yield step: the first whose strain jump exceeds ``jump`` × the elastic response
    of the path so far (docs/physics.md, "Yield").

    Step ``j`` has the compliance ``c_j = −Δε_j/Δτ_j`` (stresses compression-positive,
    strains extension-positive, so ``c_j = 1/G_j > 0`` on an elastic step, on loading and
    unloading alike).  Its reference is ``1/G``, ``G`` the elastic modulus of the path so
    far: the median compliance of the steps before ``j`` (those not already flagged); while
    fewer than ``min_steps`` precede it, the median of the first ``min_steps`` other steps
    (so a plastic first step is judged too).  Step ``j`` yields when ``c_j > jump / G``.

    Parameters
    ----------
    stress : array (K,)
        Δτ after each step (any unit).
    strain : array (K,)
        The sheared strain component ε_ab after each step (against the jammed cell).
    jump : float
        ``k``, > 1 (default :data:`YIELD_JUMP`).
    moved : array of bool (K,), optional
        Whether the minimizer moved the packing at the step (a step within the tolerance
        takes zero iterations and carries its stress increment to the next step that
        moves).  Default: every step moved.
    min_steps : int
        Fewer steps that moved than ``min_steps + 1``: no verdict (``None``).

    Returns
    -------
    int or None
        0-based index of the yield step, ``None`` if the path stayed elastic.
    """
    keep, dtau, deps = _strain_steps(stress, strain, moved)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(dtau != 0, -deps / dtau, np.nan)
    ok = np.isfinite(c)
    if ok.sum() < min_steps + 1:
        return None
    idx = np.flatnonzero(ok)
    for n, j in enumerate(idx):
        ref = np.median(c[idx[:n]]) if n >= min_steps else np.median(c[[i for i in idx if i != j][:min_steps]])
        if ref > 0 and c[j] > jump * ref:
            return int(keep[j])
    return None


def detect_nonaffine_event(stress, measure, factor, moved=None, min_steps=3):
    """A diagnostic beside the yield criterion (not the yield): the first step whose
    non-affine rearrangement per unit stress step exceeds ``factor`` × its median over the
    whole path; ``None`` if none.  (Elastic steps keep that ratio within ±10 % on 100
    tetrahedra but scatter 4.4× on a 30-cube ramp, so a fixed factor fires on small
    precursors there; the yield is :func:`detect_yield`.)

    Parameters
    ----------
    stress : array (K,)
        Δτ after each step (any unit).
    measure : array (K,)
        A rearrangement per step (e.g. ``nonaffine_rms``), ≥ 0.
    factor : float
        Threshold ratio, > 1.
    moved : array of bool (K,), optional
        Whether the minimizer moved the packing at the step (a step within the tolerance
        takes zero iterations: its measure is round-off, and its stress increment is
        carried to the next step that moves).  Default: every step moved.
    min_steps : int
        Fewer steps that moved than this: no verdict (``None``).

    Returns
    -------
    int or None
        0-based index of the step.
    """
    keep, rate = _rates(stress, measure, moved)
    ok = np.isfinite(rate)
    if ok.sum() < min_steps:
        return None
    ref = np.median(rate[ok])
    if not ref > 0:
        return None
    hits = np.flatnonzero(ok & (rate > factor * ref))
    return int(keep[hits[0]]) if len(hits) else None


def largest_rearrangement(stress, measure, moved=None, min_steps=3):
    """The step whose rearrangement per unit stress step is largest, and that rate over the
    path's median (a macroscopic reorganization stands out as the largest event, while the
    first one above the threshold may be a small precursor); ``(None, nan)`` without a verdict."""
    keep, rate = _rates(stress, measure, moved)
    ok = np.isfinite(rate)
    if ok.sum() < min_steps or not np.median(rate[ok]) > 0:
        return None, float("nan")
    k = int(np.nanargmax(np.where(ok, rate, np.nan)))
    return int(keep[k]), float(rate[k] / np.median(rate[ok]))


def shear_events(data: dict) -> dict:
    """Yield, largest rearrangement, contraction onset and the differential moduli of a
    stored shear run, recomputed from its stages with the current criteria (``data`` as
    :func:`granular.io.hdf5.read_run` returns it; older files keep comparable figures)."""
    import json

    stages = [data["stages"][str(k)] for k in range(len(data.get("stages", {})))]
    n = min(len(data["shear_stress"]), len(stages) - 1)
    spec = json.loads(data["spec"]) if isinstance(data.get("spec"), str) else data.get("spec", {})
    proto = spec.get("protocol", {})
    n_load = min(n, int(proto.get("steps", n))) if proto.get("kind") == "shear-ramp" else n
    return _events_of_stages(stages[:n + 1], np.asarray(data["shear_stress"], dtype=float)[:n],
                             np.asarray(data["shear_strain"], dtype=float)[:n],
                             np.asarray(data["volumetric_strain"], dtype=float)[:n],
                             float(proto.get("yield_factor", 5.0)), n_load,
                             float(proto.get("yield_jump", YIELD_JUMP)))


def _events_of_stages(stages, dtau, eps, vol, factor, n_load, jump=YIELD_JUMP) -> dict:
    """:func:`_events` of a shear path from its stage summaries (stage 0: the jam)."""
    measure = np.array([s.get("nonaffine_rms", np.nan) for s in stages[1:]], dtype=float)
    active = np.array([int(s.get("iterations", 1)) > 0 for s in stages[1:]], dtype=bool)
    return _events(float(stages[0]["pressure_ext"]), dtau, eps, vol, measure, active, factor, n_load,
                   jump)


def _events(pressure, dtau, eps, vol, measure, active, factor, n_load, jump=YIELD_JUMP) -> dict:
    """The shear summary's event figures (1-based steps, ``-1``: none; stresses over p)."""
    nan = float("nan")
    known = len(measure) and np.all(np.isfinite(measure))
    k = detect_yield(dtau, eps, jump, moved=active)
    first = detect_nonaffine_event(dtau, measure, factor, moved=active) if known else None
    c = contraction_onset(dtau, vol, moved=active)
    # the largest event of the loading branch (a ramp's way back is not where it yields)
    big, big_ratio = (largest_rearrangement(dtau[:n_load], measure[:n_load], moved=active[:n_load])
                      if known else (None, nan))
    with np.errstate(divide="ignore", invalid="ignore"):
        # stresses are compression-positive (like the pressure) while the metric strain is
        # extension-positive, so a stable solid has dΔτ/dε < 0: G is reported positive.
        G = -np.diff(np.concatenate([[0.0], dtau])) / np.diff(np.concatenate([[0.0], eps]))
    pre = G[: k if k is not None else len(G)]
    pre = pre[np.isfinite(pre)]
    post = G[k + 1:] if k is not None else G[:0]   # regime II of the paper's Fig. 4
    post = post[np.isfinite(post)]
    step = lambda j: -1 if j is None else int(j + 1)  # noqa: E731
    ratio = lambda j: nan if j is None else float(dtau[j] / pressure)  # noqa: E731
    return {"shear_modulus": float(np.median(pre)) if len(pre) else nan,
            "shear_modulus_after_yield": float(np.median(post)) if len(post) else nan,
            "yield_step": step(k), "yield_stress_ratio": ratio(k), "yield_jump": float(jump),
            "nonaffine_event_step": step(first), "nonaffine_event_stress_ratio": ratio(first),
            "largest_rearrangement_step": step(big), "largest_rearrangement_stress_ratio": ratio(big),
            "largest_rearrangement_ratio": big_ratio,
            "contraction_step": step(c), "contraction_stress_ratio": ratio(c)}


def contraction_onset(stress, volumetric, moved=None, relative=0.01):
    """First step of the first loading branch (``|Δτ|`` growing from zero) at which the
    volume shrinks after having dilated (the paper's reading of cube yield, Fig. 6), by more
    than ``relative`` × the largest dilation so far (a flat curve's round-off is not a
    contraction); ``None`` if none (0-based step index).  ``moved`` as in
    :func:`detect_yield`: steps the minimizer did not move are skipped."""
    keep, _ = _merged_steps(stress, moved)
    s = np.abs(np.concatenate([[0.0], np.asarray(stress, dtype=float)[keep]]))
    v = np.concatenate([[0.0], np.asarray(volumetric, dtype=float)[keep]])
    for k in range(2, len(s)):
        if s[k] <= s[k - 1]:
            break
        top = np.max(v[:k])
        if v[k - 1] > 0 and top > 0 and v[k] < v[k - 1] - relative * top:
            return int(keep[k - 1])
    return None


class RearrangementMeasures(StageMeasures):
    """What a shear step measures against the previous step (see :func:`rearrangement`)."""

    nonaffine_rms: float = Field(description="RMS non-affine displacement over (V/N)^(1/3).")
    nonaffine_max: float = Field(description="Largest non-affine displacement over (V/N)^(1/3).")
    rotation_rms: float = Field(description="RMS rotation of the grains with orientations (rad).")


class ShearSummary(ProtocolSummary):
    """The figures of a shear path (stresses over p; steps 1-based, −1 for none)."""

    shear_steps: int = Field(0, description="Shear steps run after the jam.")
    shear_stress: list[float] | None = Field(None, description="Δτ after each step.")
    shear_strain: list[float] | None = Field(None, description="ε_ab after each step.")
    volumetric_strain: list[float] | None = Field(None, description="V/V0 − 1 after each step.")
    nonaffine_rms: list[float] | None = Field(None, description="Non-affine displacement of each step.")
    shear_modulus: float | None = Field(None, description="Median −dΔτ/dε before yield.")
    shear_modulus_after_yield: float | None = Field(None, description="Median −dΔτ/dε after yield.")
    yield_step: int | None = Field(None, description="Yield (strain-jump criterion, docs/physics.md).")
    yield_stress_ratio: float | None = Field(None, description="Δτ/p at the yield step.")
    yield_jump: float | None = Field(None, description="The criterion's k: a step yields when "
                                     "−Δε/Δτ > k/G, G the elastic modulus of the path so far.")
    nonaffine_event_step: int | None = Field(None, description="Diagnostic, not the yield: the first "
                                             "step whose non-affine motion per unit stress step "
                                             "exceeds yield_factor × its path median.")
    nonaffine_event_stress_ratio: float | None = None
    largest_rearrangement_step: int | None = None
    largest_rearrangement_stress_ratio: float | None = None
    largest_rearrangement_ratio: float | None = None
    contraction_step: int | None = None
    contraction_stress_ratio: float | None = None


class ShearParams(Parameters):
    component: str = Field("xy", pattern="^(xy|xz|yz)$", description="Shear component varied.")
    shear_cell: PluginField("cells") = Field(default_factory=lambda: {"kind": "variable"}, validate_default=True,
                                             description="Cell strategy during the shear steps.")
    yield_jump: float = Field(10.0, gt=1, description="Yield: the first step whose compliance "
                              "−Δε/Δτ exceeds this many times 1/G, G the elastic modulus of the path "
                              "so far (the median step modulus of the steps before it).")
    yield_factor: float = Field(5.0, gt=1, description="Diagnostic beside the yield (not the yield): "
                                "the first step whose non-affine displacement per unit stress step "
                                "exceeds this many times the median over the path's steps.")
    flow_strain: float = Field(0.3, gt=0, description="Stop ('flowed') beyond this shear strain.")
    reference: Literal["jammed", "spec"] = Field(
        "jammed", description="σ⁰, the stress the shear is added to: 'jammed' = the internal stress "
        "of the jammed state, pressure and deviatoric (the paper's 'jammed values': after a "
        "fixed-shape jam it keeps the residual shear stress the cell left; after a variable-cell "
        "jam under a hydrostatic stress it is the spec's stress to the tolerance), 'spec' = the "
        "spec's stress (a spec deviatoric is in reference-cell form, so the Cauchy stress the jam "
        "reached differs from it).")


class OscillatoryParams(ShearParams):
    amplitude: float = Field(1e-3, gt=0, description="Δτ amplitude over the pressure.")
    periods: float = Field(2.0, gt=0, le=100)
    steps_per_period: int = Field(24, ge=4, le=10_000)


class OscillatoryShear(Protocol):
    """Jam, then ``σ_ab(t) = σ⁰_ab + Δτ sin(2π t)``: strain response, Lissajous
    loop, differential shear modulus ``G = ∂Δτ/∂ε`` and yield detection (paper Fig. 4)."""

    Params = OscillatoryParams
    Summary = ShearSummary
    Measures = RearrangementMeasures
    analyses_every_stage = True
    stage_cost = 0.2  # a small stress step from an equilibrium

    def stages(self, pressure, deviatoric):
        p = self.params
        out = [Stage("jam", pressure, deviatoric)]
        n = int(round(p.periods * p.steps_per_period))
        for k in range(1, n + 1):
            t = k / p.steps_per_period
            dtau = p.amplitude * pressure * fsin(2 * math.pi * t)   # not libm's: the same on every CPU
            out.append(Stage(f"t{k}", pressure, _shear(deviatoric, p.component, dtau), p.shear_cell))
        self._dtau = [0.0] + [p.amplitude * pressure * fsin(2 * math.pi * k / p.steps_per_period)
                              for k in range(1, n + 1)]
        return out

    def summarize(self, stage_results):
        return _shear_summary(self, stage_results)

    def stage_measures(self, previous, current):
        return RearrangementMeasures(**rearrangement(previous, current))

    def resolve(self, index, stage, stage_results):
        return _refer_to_jammed(self, index, stage, stage_results)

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
    Summary = ShearSummary
    Measures = RearrangementMeasures
    analyses_every_stage = True
    stage_cost = 0.2  # a small stress step from an equilibrium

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

    def stage_measures(self, previous, current):
        return RearrangementMeasures(**rearrangement(previous, current))

    def resolve(self, index, stage, stage_results):
        return _refer_to_jammed(self, index, stage, stage_results)

    def should_stop(self, stage_results):
        return _flowed(self, stage_results)


def _refer_to_jammed(proto, index, stage, results):
    """With ``reference = 'jammed'``, a shear step holds the jammed state's internal stress
    σ⁰ (its pressure, and its deviatoric plus the step's Δτ) instead of the spec's."""
    if index == 0 or proto.params.reference != "jammed" or not results or "stress_int" not in results[0]:
        return stage
    sigma0 = np.asarray(results[0]["stress_int"], dtype=float)
    p0 = float(np.trace(sigma0)) / 3.0
    if not p0 > 0:  # no contacts at the jam: nothing to hold
        return stage
    tau0 = sigma0 - p0 * np.eye(3)
    dtau = proto._dtau[index]
    return replace(stage, pressure=p0, deviatoric=_shear(tau0, proto.params.component, dtau))


def _flowed(proto, results):
    if len(results) < 2:
        return None
    last = results[-1]
    if not last.get("converged", False):
        msg = str(last.get("message"))
        if "wall time limit" in msg:
            return f"stopped: step {len(results) - 1} ({last.get('label')}) hit the {msg}"
        return f"flowed: step {len(results) - 1} ({last.get('label')}) did not converge ({msg})"
    eps, _ = strain_path(results, proto.params.component)
    if abs(eps[-1]) > proto.params.flow_strain:
        return f"flowed: shear strain {eps[-1]:.3g} beyond flow_strain {proto.params.flow_strain}"
    return None


def _shear_summary(proto, results):
    if len(results) < 2:
        return ShearSummary(shear_steps=0)
    eps, vol = strain_path(results, proto.params.component)
    dtau = np.array(proto._dtau[1:len(results)])
    n_load = len(dtau) if not isinstance(proto, ShearRamp) else min(len(dtau), proto.params.steps)
    out = {"shear_steps": int(len(eps)), "shear_stress": dtau.tolist(), "shear_strain": eps.tolist(),
           "volumetric_strain": vol.tolist(),
           "nonaffine_rms": [r.get("nonaffine_rms", np.nan) for r in results[1:]]}
    out.update(_events_of_stages(results, dtau, eps, vol, proto.params.yield_factor, n_load,
                                 proto.params.yield_jump))
    return ShearSummary(**out)
