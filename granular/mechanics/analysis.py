"""The analyses ``hessian``, ``moduli`` and ``modes`` (costly: run only when named).

``granular analyze RUN.h5 hessian moduli modes constraints`` computes them on the stored state.
The three share one Hessian per analysis input (the same step and reference stress): it is
kept on the :class:`~granular.analyses.base.AnalysisInput` for the analyses that follow.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from ..analyses.base import Analysis, AnalysisInput
from .hessian import DEFAULT_STEP

__all__ = ["HessianAnalysis", "ModuliAnalysis", "ModesAnalysis"]


class MechanicsParams(Parameters):
    step: float = Field(DEFAULT_STEP, gt=0, lt=1e-2, description="Relative central-difference step of "
                        "the Hessian (Cartesian motion over the smallest interaction radius).")
    compare_steps: bool = Field(True, description="Also compute with twice the step and report the "
                                "difference as the Hessian's error.")
    reference: Literal["jammed", "spec"] = Field("jammed", description="Pre-stress of the Hessian: the "
                                                 "state's own internal stress (jammed) or the stage's "
                                                 "external stress (spec).")
    min_contacts: int | None = Field(None, ge=1, description="Rattler threshold (default 7 for grains "
                                     "with orientations, 4 for spheres).")


def shared_hessian(data: AnalysisInput, params: MechanicsParams):
    """The Hessian of ``data`` for these parameters, computed once per analysis input."""
    from .hessian import hessian
    from .moduli import reference_stress

    key = (params.step, params.compare_steps, params.reference)
    cache = data.__dict__.setdefault("_mechanics_hessians", {})
    if key not in cache:
        p, tau = reference_stress(data.state, data.potential, data.pressure, data.deviatoric,
                                   params.reference)
        cache[key] = hessian(data.state, data.potential, p, tau, step=params.step,
                             compare_steps=params.compare_steps)
    return cache[key]


class HessianAnalysis(Analysis):
    """The Hessian of the enthalpy in ``[s | ω | ε]`` (:mod:`granular.mechanics.hessian`).

    Variables: ``[s (3N, lattice coordinates) | ω (3 N_rot, radians) | Green strain (xx, yy, zz,
    yz, xz, xy)]`` in the problem's own frame (``frame_rotation`` maps it to the state's).
    Stores the matrix in CSR form (``data``, ``indices``, ``indptr``, ``shape``) with the
    step, the two-step error, the asymmetry, the colouring, and the zero-mode checks:
    ``translation_residual`` (``max |H t| / max |H|`` over the three uniform translations
    of all lattice coordinates) and ``rattler_rows`` (grains without contacts: the largest
    entry of their rows over ``max |H|``).
    """

    Params = MechanicsParams
    cost = "costly"

    def compute(self, data: AnalysisInput) -> dict:
        hs = shared_hessian(data, self.params)
        H = hs.matrix.tocsr()
        prob = hs.problem
        scale = float(abs(H).max()) if H.nnz else 1.0
        res = 0.0
        for a in range(3):
            t = np.zeros(prob.size)
            t[a:3 * prob.n:3] = 1.0
            res = max(res, float(np.abs(H @ t).max()) / scale)
        z = np.bincount(np.concatenate([hs.contacts.i, hs.contacts.j]).astype(np.int64), minlength=prob.n)
        free = np.flatnonzero(z == 0)
        rows = 0.0
        if len(free):
            from .hessian import grain_dofs

            d = np.concatenate([grain_dofs(prob)[k] for k in free])
            rows = float(abs(H[d]).max()) / scale if H[d].nnz else 0.0
        out = {"shape": np.array(H.shape), "data": H.data, "indices": H.indices, "indptr": H.indptr,
                "nnz": int(H.nnz), "n_grains": int(prob.n), "n_rotations": int(prob.n_rot),
                "n_cell": int(prob.cell.n_variables),
                "step": hs.step, "error": hs.error, "asymmetry": hs.asymmetry, "n_colours": hs.n_colours,
                "evaluations": hs.evaluations, "partial_evaluations": hs.partial_evaluations,
                "pressure": float(prob.pressure), "translation_residual": res,
                "n_free_grains": int(len(free)), "free_grain_rows": rows,
                "frame_rotation": np.asarray(prob.frame_rotation, dtype=float)}
        if out["error"] is None:
            del out["error"]
        return out


class ModuliAnalysis(Analysis):
    """Relaxed elastic tensor, bulk and shear moduli (:mod:`granular.mechanics.moduli`)."""

    Params = MechanicsParams
    cost = "costly"

    def compute(self, data: AnalysisInput) -> dict:
        from .moduli import elastic_moduli

        hs = shared_hessian(data, self.params)
        out = elastic_moduli(hess=hs, min_contacts=self.params.min_contacts).summary()
        return {k: v for k, v in out.items() if v is not None}


class ModesParams(MechanicsParams):
    n_vectors: int = Field(6, ge=0, le=100, description="Softest modes to store (vectors).")
    bins: int = Field(40, ge=1, le=10000, description="Bins of the density of states.")
    max_dofs: int = Field(6000, ge=1, description="Largest dense eigenproblem (variables; 6000 is 1000 "
                          "polyhedra, ~1 GB and minutes).")
    rank_tolerance: float = Field(1e-8, gt=0, lt=1e-2, description="Relative singular-value threshold "
                                  "of the stiffness part's rank.")


class ModesAnalysis(Analysis):
    """Vibrational spectrum, participation ratios, zero modes of the stiffness part
    (:mod:`granular.mechanics.modes`)."""

    Params = ModesParams
    cost = "costly"

    def compute(self, data: AnalysisInput) -> dict:
        from .modes import vibrational_modes

        p = self.params
        hs = shared_hessian(data, p)
        m = vibrational_modes(hs, min_contacts=p.min_contacts, n_vectors=p.n_vectors,
                              rank_tolerance=p.rank_tolerance, max_dofs=p.max_dofs)
        out = m.summary(bins=p.bins)
        out.update(vectors=m.vectors, dofs=m.dofs, grains=m.grains)
        # the softest modes as Cartesian grain motions in the state's own frame (for figures)
        prob = hs.problem
        h = prob.unpack(hs.x)[3]
        Rf = np.asarray(prob.frame_rotation, dtype=float)
        k = m.vectors.shape[1]
        disp = np.zeros((k, len(m.grains), 3))
        off = 0
        from .hessian import grain_dofs

        dofs = grain_dofs(prob)
        for a, g in enumerate(m.grains):
            disp[:, a] = (Rf @ h @ m.vectors[off:off + 3]).T
            off += len(dofs[g])
        out["mode_displacements"] = disp
        return out
