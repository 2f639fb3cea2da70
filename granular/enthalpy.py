"""The generalized enthalpy ``H = U + p·sqrt(det g) + tr(T g)`` as a flat problem.

:class:`EnthalpyProblem` joins a state, a potential, a broad phase, a cell
strategy and an external stress into the :class:`~granular.optimizers.base.Problem`
an optimizer minimizes.  The flat vector is::

    [ s (3N lattice coordinates) | ω (3·N_rot rotation vectors) | x_c (cell variables) ]

Rotation variables exist only for grains whose shape has an orientation
(``q = exp(ω) ⊗ q_ref``, re-based when ``|ω|`` grows), and cell variables only
for what the cell strategy frees.  Gradients are exact (physics notes):

* lattice coordinates: ``∂H/∂s_i = -hᵀ F_i``;
* rotations: ``∂H/∂ω_i = J_l(ω_i)ᵀ (-τ_i)``;
* metric: ``D = X + ½ p V g⁻¹ + T`` where ``h X + X h = sym(-h⁻¹ Wᵀ)`` (``W`` the
  virial), mapped to the strategy's variables by :meth:`Cell.gradient`.

The deviatoric term uses the reference-cell form ``T = ½ V0 h0⁻¹ τ h0⁻ᵀ``
(Souza & Martins 1997), ``h0`` the cell when the problem was built: at a
minimum ``σ_int = p I + (V0/V) h h0⁻¹ τ h0⁻¹ h``, which is ``p I + τ`` at ``h = h0``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .broadphase.base import VerletList
from .kernels import fixed as fx
from .kernels.cell3 import (floored_inverse_stiffness, geometry, max_displacement, max_row_norm,
                            metric_derivative, strain_radius)
from .kernels.rotation import compose_rotvec, rotvec_gradient
from .kernels.vector import same_vector
from .optimizers.base import Check
from .potentials.base import bound
from .state import State


@dataclass
class StepLimits:
    """Bounds on one optimizer step (the dilute start must not jump into deep overlap).

    Attributes
    ----------
    displacement : float
        Largest grain displacement per step, as a fraction of the smallest
        interaction radius.
    rotation : float
        Largest rotation per step (radians).
    strain : float
        Largest principal strain of the cell per step.
    """

    displacement: float = 0.1
    rotation: float = 0.1
    strain: float = 0.05


@dataclass
class Tolerances:
    """Convergence tolerances (dimensionless, relative).

    ``force``: largest net grain force over the mean contact force (and largest
    torque over mean contact force × mean interaction radius); ``stress``:
    largest cell residual (``|σ_net,ij|/p`` for a variable cell,
    ``|p_int/p - 1|`` for a fixed-shape one)."""

    force: float = 1e-8
    stress: float = 1e-8


def metric_derivative_internal(h: np.ndarray, virial: np.ndarray) -> np.ndarray:
    """``∂U/∂g`` (symmetric, ``δU = tr(X δg)``) at fixed lattice coordinates and orientations.

    Solves the Sylvester equation ``h X + X h = sym(-h⁻¹ Wᵀ)`` in the eigenbasis
    of the symmetric ``h``.  Exact also when ``W`` is not symmetric.
    """
    h = np.ascontiguousarray(h, dtype=float)
    lam, Q = fx.eigh3(h)
    z = np.zeros((3, 3))
    # the kernel every evaluation calls, without the pressure and deviatoric terms
    return metric_derivative(lam, Q, fx.inv3(h), np.ascontiguousarray(virial, dtype=float), 0.0, 0.0, z, z)


class EnthalpyProblem:
    """Generalized enthalpy of a packing as a flat, differentiable problem.

    Parameters
    ----------
    state : State
        Starting configuration (its lattice basis is reduced and its cell made symmetric first:
        same packing, least skewed basis).
    potential : BoundPotential or Potential
        The evaluator, bound once per run for ``state``'s shapes and species
        (:meth:`~granular.potentials.base.Potential.bind`); an unbound potential
        is bound here.  Kept as ``self.potential`` (always bound).
    broad_phase : BroadPhase
    cell : Cell
        Cell strategy; bound here to the starting metric.
    pressure : float
        External pressure ``p`` (energy/length³), > 0.
    deviatoric : ndarray (3, 3), optional
        External deviatoric stress ``τ`` (traceless symmetric), reference-cell form.
    limits : StepLimits
    tolerances : Tolerances
    """

    def __init__(self, state: State, potential, broad_phase, cell, pressure: float,
                 deviatoric=None, limits: StepLimits | None = None,
                 tolerances: Tolerances | None = None):
        M = state.reduction_basis() if cell.basis_independent else np.eye(3, dtype=np.int64)
        reduced = state.transformed(np.eye(3), M)
        # the caller's lattice basis is h_caller = h_reduced · basis (integer, unimodular)
        self.basis = np.rint(np.linalg.inv(M)).astype(np.int64)
        state = reduced.symmetrized()
        # h_reduced = R h_sym: the symmetric parametrization may rotate the packing rigidly;
        # a deviatoric stress given in the caller's frame is rotated with it.
        self.frame_rotation = (np.eye(3) if np.array_equal(reduced.cell, state.cell)
                               else fx.mm(reduced.cell, fx.inv3(state.cell)))
        self.state0 = state
        potential = bound(potential, state.shapes, state.species)
        self.potential = potential
        self.cell = cell
        self.pressure = float(pressure)
        self.limits = limits or StepLimits()
        self.tolerances = tolerances or Tolerances()
        self.n = state.n_grains
        self.species = state.species
        self.shapes = state.shapes
        radii = np.array(potential.interaction_radii)
        self.radii = radii
        self.verlet = VerletList(broad_phase, radii)
        self.oriented_index = np.flatnonzero(state.oriented)
        self.n_rot = len(self.oriented_index)
        self.q_ref = None
        if self.n_rot:
            q = state.orientations if state.orientations is not None else np.tile([1.0, 0, 0, 0], (self.n, 1))
            self.q_full = np.array(q, dtype=float)
            self.q_ref = self.q_full[self.oriented_index].copy()
        else:
            self.q_full = None if state.orientations is None else state.orientations.copy()
        g0 = fx.mm(state.cell.T, state.cell)
        cell.bind(g0)
        self.h0 = state.cell.copy()
        self.V0 = float(np.sqrt(fx.det3(g0)))
        tau = np.zeros((3, 3)) if deviatoric is None else np.asarray(deviatoric, dtype=float)
        Rf = self.frame_rotation
        if not np.array_equal(Rf, np.eye(3)):
            tau = fx.mm(fx.mm(Rf.T, tau), Rf)
        h0inv = fx.inv3(self.h0)
        self.T = fx.mm(fx.mm(0.5 * self.V0 * h0inv, tau), h0inv.T)
        self._deviatoric_load = bool(np.any(self.T))
        self.deviatoric = tau
        self.size = 3 * self.n + 3 * self.n_rot + cell.n_variables
        self._slices()
        self.x0 = np.concatenate([state.fractional.ravel(), np.zeros(3 * self.n_rot),
                                  cell.variables(g0)])
        self.evaluations = 0
        self._last = None
        self._stiffness = potential.stiffness_scale()
        self._mean_radius = float(np.mean(radii))
        self._min_radius = float(np.min(radii))
        self._grain_volume = state.grain_volume

    def _slices(self):
        n3, r3 = 3 * self.n, 3 * self.n_rot
        self.sl_pos = slice(0, n3)
        self.sl_rot = slice(n3, n3 + r3)
        self.sl_cell = slice(n3 + r3, self.size)

    # -- unpacking ---------------------------------------------------------
    def unpack(self, x: np.ndarray):
        """``(s (N,3), ω (N_rot,3), g (3,3), h (3,3))`` of a flat vector."""
        s = x[self.sl_pos].reshape(self.n, 3)
        omega = x[self.sl_rot].reshape(self.n_rot, 3)
        g = self.cell.metric(x[self.sl_cell])
        return s, omega, g, self._geometry(g)[0]

    def _geometry(self, g):
        geo = geometry(np.ascontiguousarray(g))
        if not geo[3] > 0:   # not finite, or not positive definite
            raise FloatingPointError(f"cell metric is not positive definite: {g.tolist()}")
        return geo

    def orientations(self, omega: np.ndarray) -> np.ndarray | None:
        if not self.n_rot:
            return self.q_full
        q = self.q_full.copy()
        q[self.oriented_index] = compose_rotvec(np.ascontiguousarray(omega), self.q_ref)
        return q

    def state(self, x: np.ndarray) -> State:
        """The packing at ``x`` in the problem's own frame and (reduced) lattice basis,
        the one its broad phase and lattice shifts refer to."""
        s, omega, g, h = self.unpack(x)
        return State(h, s.copy(), self.orientations(omega), self.species.copy(), list(self.shapes))

    def internal_stress(self, x: np.ndarray) -> np.ndarray:
        """Internal stress ``σ_int = W / V`` (3, 3; energy/length³, compression-positive) at
        ``x``, in the caller's frame (that of :meth:`caller_state`)."""
        e = self._evaluate(x)
        sigma = e["ev"].virial / e["V"]
        sigma = 0.5 * (sigma + sigma.T)
        Rf = self.frame_rotation
        return sigma if np.array_equal(Rf, np.eye(3)) else fx.mm(fx.mm(Rf, sigma), Rf.T)

    def caller_state(self, x: np.ndarray) -> State:
        """The packing at ``x`` in the frame and lattice basis of the state the problem
        was built from (lattice reduction and the symmetric cell are internal), so that
        successive minimizations of a protocol share one frame for stresses and strains."""
        return self.state(x).transformed(self.frame_rotation, self.basis)

    # -- the Problem protocol ---------------------------------------------
    def _evaluate(self, x: np.ndarray):
        # Optimizers call preconditioner/max_step/check with the very array they had
        # evaluated (arrays handed to the problem are never mutated afterwards).
        last = self._last
        if last is not None and (last["xref"] is x or same_vector(last["x"], x)):
            return last
        s = np.ascontiguousarray(x[self.sl_pos].reshape(self.n, 3))
        omega = x[self.sl_rot].reshape(self.n_rot, 3)
        g = self.cell.metric(x[self.sl_cell])
        h, hinv, ginv, V, lam, Q = self._geometry(g)
        q = self.orientations(omega)
        pairs = self.verlet.update(s, h)
        grad = np.empty(self.size)
        ev = self.potential.evaluate_lattice(s, q, h, pairs.i, pairs.j, pairs.shift,
                                             grad[self.sl_pos].reshape(self.n, 3))
        # tr(T g); without a deviatoric stress the sum is ±0.0, and adding it to
        # U + pV > 0 changes no bit of H
        H = ev.energy + self.pressure * V + (float(np.sum(self.T * g)) if self._deviatoric_load else 0.0)
        if self.n_rot:
            grad[self.sl_rot] = rotvec_gradient(np.ascontiguousarray(omega),
                                                np.ascontiguousarray(-ev.torques[self.oriented_index])).ravel()
        D = metric_derivative(lam, Q, hinv, np.ascontiguousarray(ev.virial), self.pressure, V, ginv, self.T)
        grad[self.sl_cell] = self.cell.gradient(D)
        self.evaluations += 1
        return self.remember(x, H, grad, ev, D, g, h, hinv, ginv, V)

    def remember(self, x, H, grad, ev, D, g, h, hinv, ginv, V, core=None) -> dict:
        """Keep an evaluation at ``x`` as the latest (what :meth:`_evaluate` returns and the
        preconditioner, step cap and check read); ``core``: its :meth:`_core_residuals`,
        where they were computed with it."""
        self._last = dict(x=x.copy(), xref=x, value=H, gradient=grad, ev=ev, D=D, g=g, h=h, hinv=hinv,
                          ginv=ginv, V=V)
        if core is not None:
            self._last["core"] = core
        return self._last

    def value_and_gradient(self, x: np.ndarray):
        """``H(x)`` and ``∂H/∂x``; ``(inf, nan)`` where the cell is degenerate (the
        optimizer then shortens its step)."""
        try:
            e = self._evaluate(x)
        except FloatingPointError:
            return np.inf, np.full(self.size, np.nan)
        return e["value"], e["gradient"].copy()

    def preconditioner(self, x: np.ndarray) -> np.ndarray:
        """Diagonal inverse-curvature estimate at ``x``.

        Lattice coordinates of grain ``i``: ``1/(k_i g_aa)``, ``k_i`` the sum of
        the normal stiffnesses of the grain's contacts (floored at a tenth of
        the mean, so rattlers and newly touching grains get bounded steps);
        rotations: ``1/(k_i R_i²)``; cell variables: ``1/∂²H/∂x_c²`` from
        :meth:`Cell.curvature` with ``V·C ≈ Σ_k k_k |l_k|² / 5`` (affine
        uniaxial strain of an isotropic contact network).  Without contact
        data (or contacts) the potential's static stiffness scale is used.
        """
        e = self._evaluate(x)
        ev, g = e["ev"], e["g"]
        k0 = self._stiffness
        gd = np.diag(g)
        P = np.empty(self.size)
        if ev.grain_stiffness is not None and ev.n_contacts > 0:
            k = floored_inverse_stiffness(ev.grain_stiffness, gd, P[self.sl_pos].reshape(self.n, 3))
        else:
            k = np.full(self.n, k0)
            P[self.sl_pos] = (1.0 / (k[:, None] * gd[None, :])).ravel()
        if self.n_rot:
            R = self.radii[self.oriented_index]
            P[self.sl_rot] = np.repeat(1.0 / (k[self.oriented_index] * R * R), 3)
        if self.cell.n_variables:
            static = self.n * k0 * (2.0 * self._mean_radius) ** 2 / 5.0
            bulk = ev.bulk_stiffness / 5.0 if ev.bulk_stiffness else 0.0
            bulk = max(bulk, 1e-2 * static)
            P[self.sl_cell] = 1.0 / self.cell.curvature(g, bulk, ginv=e["ginv"])
        return P

    def contact_preconditioner(self, x: np.ndarray, shift: float = 0.01):
        """The contact-network preconditioner at ``x``
        (:class:`~granular.optimizers.precon.ContactPreconditioner`), or ``None``
        without contacts (or where the potential reports no per-contact data).

        Edge weights are the contacts' secant normal stiffnesses ``|F_k| / δ_k``
        (``δ_k`` the contact depth: ``ε/σ²`` exactly for harmonic spheres; for a
        face–face polyhedral contact ``½ Y |∂V/∂t|² / V_p``); a grain's diagonal is
        its stiffness floored at a tenth of the mean (as in :meth:`preconditioner`)
        plus ``shift`` times the mean, so the Laplacian of a packing with rattlers
        or free clusters is positive definite.  Orientations and the cell keep the
        diagonal of :meth:`preconditioner`.
        """
        from .optimizers.precon import ContactPreconditioner

        e = self._evaluate(x)
        pl = self.verlet.pairs
        if e["ev"].n_contacts == 0 or pl is None or not len(pl):
            return None
        s = x[self.sl_pos].reshape(self.n, 3)
        omega = x[self.sl_rot].reshape(self.n_rot, 3)
        try:
            c = self.potential.contacts(fx.mm(s, e["h"].T), self.orientations(omega), e["h"],
                                        pl.i, pl.j, pl.shift)
        except NotImplementedError:
            return None
        depth = c.overlap if c.depth is None else c.depth
        k = np.linalg.norm(c.force, axis=1)
        ok = (c.i != c.j) & (depth > 0) & (k > 0)
        ok &= np.isfinite(depth) & np.isfinite(k)
        if not ok.any():
            return None
        i, j = c.i[ok], c.j[ok]
        w = k[ok] / depth[ok]
        ki = np.bincount(i, w, self.n) + np.bincount(j, w, self.n)
        mean = float(np.mean(ki[ki > 0]))
        diagonal = np.maximum(ki, 0.1 * mean) + float(shift) * mean
        return ContactPreconditioner(self.n, i, j, w, diagonal, e["g"], start=self.sl_pos.start)

    def max_step(self, x: np.ndarray, direction: np.ndarray) -> float:
        e = self._evaluate(x)
        h, hinv = e["h"], e["hinv"]
        alpha = np.inf
        if self.n:
            dmax = max_displacement(np.ascontiguousarray(direction[self.sl_pos].reshape(self.n, 3)), h)
            if dmax > 0:
                alpha = min(alpha, self.limits.displacement * self._min_radius / dmax)
        if self.n_rot:
            wmax = max_row_norm(np.ascontiguousarray(direction[self.sl_rot].reshape(self.n_rot, 3)))
            if wmax > 0:
                alpha = min(alpha, self.limits.rotation / wmax)
        if self.cell.n_variables:
            dg = self.cell.direction(direction[self.sl_cell])
            emax = float(strain_radius(hinv, np.ascontiguousarray(dg)))   # ρ(sym(0.5 * hinv @ dg @ hinv))
            if emax > 0:
                alpha = min(alpha, self.limits.strain / emax)
        return alpha

    def rebase(self, x: np.ndarray):
        """Fold large rotation vectors into the reference orientations and let the
        cell strategy move its reference; ``None`` when nothing changed."""
        out = None
        if self.n_rot:
            omega = x[self.sl_rot].reshape(self.n_rot, 3)
            if np.max(np.abs(omega)) >= 1.0:
                q = self.orientations(omega)
                self.q_full = q
                self.q_ref = q[self.oriented_index].copy()
                out = x.copy()
                out[self.sl_rot] = 0.0
        if self.cell.n_variables:
            xc = self.cell.rebase(x[self.sl_cell].copy())
            if xc is not None:
                out = x.copy() if out is None else out
                out[self.sl_cell] = xc
        if out is None:
            return None
        self._last = None
        return out

    def snapshot(self) -> dict:
        """Internal references a checkpoint needs to continue bit-for-bit."""
        snap = {"g_ref": self.cell.g_ref.copy(), "h0": self.h0.copy(), "T": self.T.copy(),
                "V0": self.V0, "evaluations": self.evaluations, "verlet": self.verlet.snapshot(),
                "basis": self.basis.copy(), "frame_rotation": np.array(self.frame_rotation, dtype=float)}
        if self.n_rot:
            snap["q_ref"] = self.q_ref.copy()
            snap["q_full"] = self.q_full.copy()
        return snap

    def restore(self, snap: dict) -> None:
        """Undo :meth:`snapshot` (the problem must be built for the same grains)."""
        self.cell.bind(np.asarray(snap["g_ref"], dtype=float))
        self.h0 = np.asarray(snap["h0"], dtype=float)
        self.T = np.asarray(snap["T"], dtype=float)
        self._deviatoric_load = bool(np.any(self.T))
        self.V0 = float(snap["V0"])
        self.evaluations = int(snap["evaluations"])
        if "basis" in snap:  # checkpoints written before the caller frame was kept lack them
            self.basis = np.asarray(snap["basis"]).astype(np.int64)
            self.frame_rotation = np.asarray(snap["frame_rotation"], dtype=float)
        if self.n_rot:
            self.q_ref = np.asarray(snap["q_ref"], dtype=float)
            self.q_full = np.asarray(snap["q_full"], dtype=float)
        self.verlet.restore(snap["verlet"])
        self._last = None

    def _core_residuals(self, e) -> dict:
        """The convergence residuals and the few figures a progress line shows (cheap)."""
        core = e.get("core")
        if core is not None:   # computed with the evaluation (granular.optimizers.fused)
            return dict(core)
        ev, V = e["ev"], e["V"]
        fmax = float(max_row_norm(ev.forces))
        tmax = float(max_row_norm(ev.torques)) if self.n_rot and ev.torques is not None else None
        cres = self.cell.residuals(e["D"], e["g"], self.pressure, ginv=e["ginv"], volume=V)
        stress_res = float(cres.max()) if len(cres) else 0.0
        return self.residuals_from(ev, V, fmax, tmax, stress_res)

    def residuals_from(self, ev, V: float, fmax: float, tmax: float | None, stress_res: float) -> dict:
        """:meth:`_core_residuals` from its kernel results: the largest grain force ``fmax`` and
        torque ``tmax`` (``None`` without orientations) and the largest cell residual."""
        fc = ev.contact_force_sum / ev.n_contacts if ev.n_contacts else 0.0
        force_res = fmax / fc if fc > 0 else (0.0 if fmax == 0 else np.inf)
        torque_res = 0.0
        if tmax is not None:
            torque_res = tmax / (fc * self._mean_radius) if fc > 0 else (0.0 if tmax == 0 else np.inf)
        if ev.n_contacts == 0:
            force_res = np.inf if self.cell.n_variables else force_res
        W = ev.virial
        p_int = (W[0, 0] + W[1, 1] + W[2, 2]) / (3.0 * V)
        return dict(force=float(force_res), torque=float(torque_res), stress=stress_res,
                    density=self._grain_volume / V, pressure_ratio=float(p_int / self.pressure),
                    n_contacts=int(ev.n_contacts))

    def residuals(self, x: np.ndarray) -> dict:
        """Dimensionless residuals and state figures at ``x`` (everything the history holds)."""
        e = self._evaluate(x)
        ev, V = e["ev"], e["V"]
        res = self._core_residuals(e)
        sigma = ev.virial / V
        lam = fx.eigvalsh3(0.5 * (sigma + sigma.T))
        fc = ev.contact_force_sum / ev.n_contacts if ev.n_contacts else 0.0
        h0inv = fx.inv3(self.h0)
        green = 0.5 * (fx.mm(fx.mm(h0inv.T, e["g"]), h0inv) - np.eye(3))
        res.update(
            enthalpy=float(e["value"]), energy=float(ev.energy), volume=V,
            p_int=float(np.trace(sigma) / 3.0),
            max_shear_ratio=float(0.5 * (lam[-1] - lam[0]) / self.pressure),
            mean_contact_force=float(fc),
            asymmetry=float(np.max(np.abs(sigma - sigma.T)) / self.pressure),
            cell_strain=float(np.max(fx.eigvalsh3(0.5 * (green + green.T)))))
        return res

    def check(self, x: np.ndarray) -> Check:
        """Convergence test at ``x``: ``force``, ``torque`` and ``stress`` against the
        tolerances (``Check.residuals`` holds the cheap figures; :meth:`residuals` all)."""
        e = self._evaluate(x)
        res = self._core_residuals(e)
        tol = self.tolerances
        ok = (res["force"] <= tol.force and res["torque"] <= tol.force and res["stress"] <= tol.stress)
        if ok:
            n_coincident = self.coincident_pairs(x)
            if n_coincident:
                # A symmetric stationary point (zero force by symmetry, a maximum of the pair
                # energy), not an equilibrium: refuse to call it converged.
                res["coincident_pairs"] = n_coincident
                ok = False
        return Check(bool(ok), res)

    def coincident_pairs(self, x: np.ndarray) -> int:
        """Number of candidate pairs whose centroids coincide (to 1e-9 of the smallest radius)."""
        e = self._evaluate(x)
        pl = self.verlet.pairs
        if pl is None or not len(pl):
            return 0
        s = x[self.sl_pos].reshape(self.n, 3)
        d = fx.mm(s[pl.j] - s[pl.i] + pl.shift, e["h"].T)
        return int(np.count_nonzero(np.einsum("ij,ij->i", d, d) <= (1e-9 * self._min_radius) ** 2))
