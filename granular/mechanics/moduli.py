"""Relaxed (non-affine) elastic moduli of a jammed packing from the Hessian of the enthalpy.

Strain measure and convention
-----------------------------
The strain is the Green (Lagrangian) strain of the cell against the state itself,
``ε = ½[(h0ᵀ)⁻¹ g h0⁻¹ − I]`` — the strain the shear protocols report — written in Voigt
form with engineering shears, ``γ = (ε_xx, ε_yy, ε_zz, 2ε_yz, 2ε_xz, 2ε_xy)``.  Stress
increments are tension-positive here (``δσ = −δ(p I + τ)`` of granular's compression-positive
external stress).  The 6×6 matrix ``C`` is defined by the linear response of a stress step:

    ``δσ_I = C_IJ γ_J``, i.e. ``C = (1/V0) ∂²H/∂γ∂γ |relaxed``,

with ``H = U + pV + tr(T g)`` the enthalpy at the state's own external stress and "relaxed"
the minimum over grain positions and orientations at each strain:
``K = H_γγ − Γᵀ H_gg⁻¹ Γ`` (``Γ = ∂²H/∂g∂γ``, ``g`` the grain variables), computed with one
sparse LU factorization of ``H_gg`` and six solves, rattlers removed and one grain pinned (the
three global translations are zero modes of ``H_gg``; the affine forces sum to zero, so pinning
equals projecting them out).  The shear protocols' ``G = −∂Δτ_xy/∂ε_xy`` is ``2/S_66``
(``S = C⁻¹``, tensor shear strain, other stresses held): :attr:`Moduli.shear_modulus_protocol`.

Pre-stress
----------
``C`` is not ``(1/V0) ∂²U/∂γ²``: the pressure term adds ``p V0 [½(tr ε)² − tr ε²]`` at second
order (``sqrt det(I + 2ε)``), so ``C = C_U + p P`` with ``P_IJ = 1 − 2δ_IJ`` for ``I, J ≤ 3``,
``P_II = −1`` for the shears and 0 otherwise (:attr:`Moduli.energy`, ``C_U``, the relaxed
energy's second derivatives per volume).  Near jamming ``G/p`` is of order 1, so the difference
is not small.  The deviatoric term ``tr(T g)`` is linear in ``g`` and adds nothing; ``C`` is the
response in the reference-cell form of ``τ`` (what a shear step measures).

Moduli reported
---------------
``bulk_modulus`` ``B = 1/Σ_{I,J≤3} S_IJ`` (the response to a pressure step at fixed
deviatoric stress), ``shear_modulus_xy`` ``1/S_66`` (and ``yz``, ``xz``), the Voigt and Reuss
averages ``G_V``, ``G_R``, ``B_V``, ``B_R``.  Lengths and energies are those of the potential
(``Y`` for overlap volume, ``ε`` per length³ for harmonic spheres).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .hessian import Hessian, grain_dofs, hessian

__all__ = ["Moduli", "elastic_moduli", "reference_stress", "voigt_to_tensor", "tensor_to_voigt",
           "rotate_voigt", "prestress_matrix", "VOIGT"]

#: Voigt order of the index pairs.
VOIGT = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
_W = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])


def voigt_to_tensor(C: np.ndarray) -> np.ndarray:
    """The fourth-order stiffness ``C_abcd`` (3, 3, 3, 3) of a Voigt matrix (engineering shears)."""
    T = np.empty((3, 3, 3, 3))
    for I, (a, b) in enumerate(VOIGT):
        for J, (c, d) in enumerate(VOIGT):
            for p, q in ((a, b), (b, a)):
                for r, s in ((c, d), (d, c)):
                    T[p, q, r, s] = C[I, J]
    return T


def tensor_to_voigt(T: np.ndarray) -> np.ndarray:
    return np.array([[T[a, b, c, d] for (c, d) in VOIGT] for (a, b) in VOIGT])


def rotate_voigt(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``C`` in the frame rotated by ``R`` (``C'_abcd = R_ai R_bj R_ck R_dl C_ijkl``)."""
    T = voigt_to_tensor(C)
    return tensor_to_voigt(np.einsum("ai,bj,ck,dl,ijkl->abcd", R, R, R, R, T))


def prestress_matrix() -> np.ndarray:
    """``P`` of ``C = C_U + p P`` (module docstring)."""
    P = np.zeros((6, 6))
    P[:3, :3] = 1.0 - 2.0 * np.eye(3)
    P[3:, 3:] = -np.eye(3)
    return P


@dataclass
class Moduli:
    """Elastic tensor and moduli of a state (module docstring for the conventions).

    Attributes
    ----------
    stiffness : ndarray (6, 6)
        ``C``, relaxed stress–strain coefficients (caller frame).
    affine : ndarray (6, 6)
        The affine (unrelaxed) ``C``.
    energy : ndarray (6, 6)
        ``C_U = C − p P``: relaxed second derivatives of ``U`` per volume.
    compliance : ndarray (6, 6)
        ``S = C⁻¹``.
    pressure : float
        The pre-stress ``p`` used.
    volume : float
    n_rattlers : int
    hessian : Hessian
    """

    stiffness: np.ndarray
    affine: np.ndarray
    energy: np.ndarray
    compliance: np.ndarray
    pressure: float
    volume: float
    n_rattlers: int
    hessian: Hessian

    @property
    def bulk_modulus(self) -> float:
        return float(1.0 / np.sum(self.compliance[:3, :3]))

    @property
    def shear_modulus_xy(self) -> float:
        return float(1.0 / self.compliance[5, 5])

    @property
    def shear_modulus_yz(self) -> float:
        return float(1.0 / self.compliance[3, 3])

    @property
    def shear_modulus_xz(self) -> float:
        return float(1.0 / self.compliance[4, 4])

    @property
    def shear_modulus_protocol(self) -> float:
        """``−∂Δτ_xy/∂ε_xy`` at fixed other stresses (tensor strain): the shear protocols' ``G``."""
        return float(2.0 / self.compliance[5, 5])

    @staticmethod
    def _voigt_averages(C, S):
        a = np.trace(C[:3, :3])
        b = C[0, 1] + C[0, 2] + C[1, 2]
        c = np.trace(C[3:, 3:])
        sa = np.trace(S[:3, :3])
        sb = S[0, 1] + S[0, 2] + S[1, 2]
        sc = np.trace(S[3:, 3:])
        return dict(bulk_voigt=(a + 2 * b) / 9.0, shear_voigt=(a - b + 3 * c) / 15.0,
                    bulk_reuss=1.0 / (sa + 2 * sb), shear_reuss=15.0 / (4 * sa - 4 * sb + 3 * sc))

    def summary(self) -> dict:
        """Scalars and matrices as plain values (``…_ratio``: over ``p``)."""
        av = self._voigt_averages(self.stiffness, self.compliance)
        p = self.pressure
        out = dict(bulk_modulus=self.bulk_modulus, shear_modulus_xy=self.shear_modulus_xy,
                   shear_modulus_yz=self.shear_modulus_yz, shear_modulus_xz=self.shear_modulus_xz,
                   shear_modulus_protocol=self.shear_modulus_protocol, **av)
        for k in list(out):
            out[k + "_ratio"] = out[k] / p if p > 0 else float("nan")
        affine_av = self._voigt_averages(self.affine, np.linalg.inv(self.affine))
        out.update(affine_shear_voigt=affine_av["shear_voigt"], affine_bulk_voigt=affine_av["bulk_voigt"],
                   min_eigenvalue=float(np.linalg.eigvalsh(0.5 * (self.stiffness + self.stiffness.T))[0]),
                   pressure=p, volume=self.volume, n_rattlers=self.n_rattlers,
                   hessian_error=self.hessian.error, hessian_asymmetry=self.hessian.asymmetry,
                   hessian_step=self.hessian.step, n_colours=self.hessian.n_colours,
                   gradient_evaluations=self.hessian.evaluations,
                   stiffness=self.stiffness, affine=self.affine, energy=self.energy,
                   compliance=self.compliance)
        return out


def reference_stress(state, potential, pressure, deviatoric, reference):
    """``(p, τ)`` to build the problem with: the spec's, or the state's own internal stress."""
    if reference == "spec":
        return float(pressure), (None if deviatoric is None else np.asarray(deviatoric, dtype=float))
    if reference != "jammed":
        raise ValueError(f"reference must be 'jammed' or 'spec', got {reference!r}")
    from ..contacts import state_contacts

    c = state_contacts(state, potential)
    sigma = np.einsum("ki,kj->ij", c.force, c.branch) / state.volume if len(c.i) else np.zeros((3, 3))
    sigma = 0.5 * (sigma + sigma.T)
    p = float(np.trace(sigma) / 3.0)
    if not p > 0:
        raise ValueError("the state carries no pressure (no contacts): it has no elastic moduli")
    return p, sigma - p * np.eye(3)


def elastic_moduli(state=None, potential=None, pressure: float | None = None, deviatoric=None, *,
                   hess: Hessian | None = None, min_contacts: int | None = None,
                   reference: str = "jammed", step: float | None = None) -> Moduli:
    """The relaxed elastic tensor of a state (module docstring).

    Parameters
    ----------
    state, potential : State, Potential
    pressure, deviatoric : float, ndarray (3, 3)
        The external stress (used with ``reference="spec"``).
    hess : Hessian, optional
        A Hessian computed by :func:`~granular.mechanics.hessian.hessian` (with the variable cell).
    min_contacts : int, optional
        Rattler threshold (default :func:`granular.contacts.default_min_contacts`).
    reference : {"jammed", "spec"}
        Pre-stress: the state's own internal stress (``p_int`` and its deviatoric part, so the
        state is an equilibrium of the problem even after a fixed-shape jam) or the given one.
    step : float, optional
        Relative central-difference step of the Hessian.

    Returns
    -------
    Moduli
    """
    from scipy.sparse.linalg import splu

    from ..contacts import default_min_contacts, rattlers

    if hess is None:
        if state is None or potential is None:
            raise ValueError("give a Hessian, or a state and a potential")
        p, tau = reference_stress(state, potential, pressure, deviatoric, reference)
        kw = {} if step is None else {"step": step}
        hess = hessian(state, potential, p, tau, **kw)
    prob = hess.problem
    if prob.cell.n_variables != 6:
        raise ValueError("elastic moduli need the six strain variables (mechanics_problem)")
    H = hess.matrix.tocsr()
    st = prob.state(hess.x)
    zmin = default_min_contacts(st) if min_contacts is None else int(min_contacts)
    r = rattlers(prob.n, hess.contacts, zmin)
    alive = np.flatnonzero(r.alive)
    if len(alive) < 2:
        raise ValueError("fewer than two non-rattler grains: no elastic moduli")
    dofs = grain_dofs(prob)
    g = np.concatenate([dofs[k] for k in alive])
    g = g[~np.isin(g, dofs[alive[0]][:3])]                 # pin one grain's translations
    cell = np.arange(prob.sl_cell.start, prob.sl_cell.stop)
    Hgg = H[g][:, g].tocsc()
    Gam = H[g][:, cell].toarray()
    A = H[cell][:, cell].toarray()
    try:
        lu = splu(Hgg)
    except RuntimeError as exc:
        raise ValueError(f"the grain block of the Hessian is singular ({exc}): zero modes beyond "
                         "rattlers and translations (raise min_contacts?)") from exc
    X = lu.solve(Gam)
    K = A - Gam.T @ X
    K = 0.5 * (K + K.T)
    V0 = prob.V0
    ww = np.outer(_W, _W)
    C = K / ww / V0
    Caff = A / ww / V0
    R = prob.frame_rotation
    if not np.array_equal(R, np.eye(3)):
        C, Caff = rotate_voigt(C, R), rotate_voigt(Caff, R)
    p = prob.pressure
    return Moduli(C, Caff, C - p * prestress_matrix(), np.linalg.inv(C), p, float(V0), int(r.n_rattlers),
                  hess)
