"""Structural order: radial distribution, translational order ``T`` and cube nematic order ``S2``.

The three analyses of the paper's Secs. III A–B (K. C. Smith, T. S. Fisher and
M. Alam; see ``/work/shared/notes/physics.md``, "Analyses named in the paper"):

* :class:`RadialDistribution` (``rdf``) — the total ``g(r)`` of the centroids
  in the triclinic periodic cell;
* :class:`TranslationalOrder` (``translational-order``) — Eq. (5),
  ``T = 1/(r_max − r_min) ∫ |g(r) − 1| dr`` with ``r_min = R_min`` and
  ``r_max = 4 R_min``;
* :class:`NematicOrder` (``nematic``) — Eq. (6), the largest uniaxial order
  ``S2 = 2 λ_max − 1`` of the three cube directors.

``R_min``
    ``2 R_min`` is the least centroid distance of two non-overlapping grains.
    For convex grains of one shape with free orientations this is exactly twice
    the *inradius* (the smallest distance from the centroid to a face plane):
    the grains lie on opposite sides of a separating plane, each centroid at
    least its support distance ``h(u) >= inradius`` from it, and the bound is
    attained by two inradius faces pressed together (the insphere touches its
    nearest face plane inside the face).  For tetrahedra this is the paper's
    "twice the inradius"; for spheres it is the diameter.  In a mixture the
    smallest inradius of the species present is used.  Override with the
    ``r_min`` parameter (a length).

Functions :func:`radial_distribution`, :func:`translational_order` and
:func:`nematic_order` do the work on plain arrays, for use outside a run.
"""
from __future__ import annotations

import functools
import itertools
from typing import Literal

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Analysis, AnalysisInput

__all__ = ["RadialDistribution", "TranslationalOrder", "NematicOrder",
           "radial_distribution", "translational_order", "nematic_order", "r_min_of"]


# --------------------------------------------------------------------------- helpers
def r_min_of(state) -> float:
    """``R_min``: half the least centroid distance of non-overlapping grains (smallest inradius)."""
    present = np.unique(state.species)
    return float(min(float(state.shapes[k].inradius) for k in present))


def radial_distribution(fractional, cell, r_max: float, bins: int = 200) -> dict:
    """Total radial distribution function of points in a periodic (triclinic) cell.

    Parameters
    ----------
    fractional : ndarray (N, 3)
        Lattice coordinates (any wrapping).
    cell : ndarray (3, 3)
        Cell matrix, columns the lattice vectors.
    r_max : float
        Largest distance (length).  Any value is allowed: the cell-list search
        visits every periodic image within ``r_max`` (including a grain's own
        images once ``r_max`` exceeds the shortest lattice vector).
    bins : int
        Number of equal bins on ``[0, r_max]``.

    Returns
    -------
    dict with ``r`` (bin centres), ``r_edges``, ``g``, ``counts`` (unordered
    pair distances per bin), ``coordination`` (mean number of neighbours
    within each upper bin edge, ``2 Σ counts / N``), ``number_density``
    ``N/V`` and ``self_images`` (number of grain–own-image distances counted).

    Notes
    -----
    ``g_k = counts_k / [N(N−1)/2 · (4π/3)(r_{k+1}³ − r_k³) / V]``: the count of
    an ideal gas of ``N`` points in the cell, so ``⟨g⟩ = 1`` exactly for
    uniform random points at every ``r`` below the shortest lattice vector
    (in particular for ``r_max`` up to half the smallest perpendicular width,
    where every pair is counted once, at its minimum image).  Beyond the
    shortest lattice vector a grain's own images are neighbours too and the
    ideal-gas mean of ``g`` becomes ``1 + O(1/N)``.
    """
    from ..broadphase.celllist import CellList

    s = np.ascontiguousarray(fractional, dtype=float)
    h = np.ascontiguousarray(cell, dtype=float)
    n = len(s)
    if not (np.isfinite(r_max) and r_max > 0):
        raise ValueError(f"r_max must be a positive length, got {r_max}")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    V = float(abs(np.linalg.det(h)))
    edges = np.linspace(0.0, r_max, bins + 1)
    counts = np.zeros(bins)
    n_self = 0
    if n >= 1:
        pl = CellList(skin=0.0).pairs(s, h, np.full(n, 0.5 * r_max), 0.0)
        if len(pl.i):
            x = s @ h.T
            d = x[pl.j] - x[pl.i] + np.asarray(pl.shift, dtype=float) @ h.T
            r = np.sqrt(np.einsum("ij,ij->i", d, d))
            n_self = int(np.count_nonzero(pl.i == pl.j))
            counts = np.histogram(r[r < r_max], bins=edges)[0].astype(float)
    shell = 4.0 * np.pi / 3.0 * (edges[1:] ** 3 - edges[:-1] ** 3)
    ideal = 0.5 * n * max(n - 1, 0) * shell / V
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(ideal > 0, counts / np.where(ideal > 0, ideal, 1.0), 0.0)
    coord = 2.0 * np.cumsum(counts) / n if n else np.zeros(bins)
    return {"r": 0.5 * (edges[1:] + edges[:-1]), "r_edges": edges, "g": g, "counts": counts,
            "coordination": coord, "number_density": n / V, "self_images": n_self}


def ideal_gas_abs_deviation(r_edges, n: int, volume: float) -> np.ndarray:
    """``1 + E|g − 1|`` per bin for an ideal gas of ``n`` points in ``volume`` (Poisson
    counts: ``E|g − 1| ≈ sqrt(2/π) / sqrt(n_k)``, ``n_k`` the bin's expected pair count,
    capped at 1): integrated by :func:`translational_order` it gives T's counting-noise floor."""
    ideal = 0.5 * n * (n - 1) * 4.0 * np.pi / 3.0 * np.diff(np.asarray(r_edges, dtype=float) ** 3) / volume
    return 1.0 + np.minimum(np.sqrt(2.0 / np.pi) / np.sqrt(np.maximum(ideal, 1e-300)), 1.0)


def translational_order(r, g, r_min: float, r_max: float) -> float:
    """``T = 1/(r_max − r_min) ∫_{r_min}^{r_max} |g(r) − 1| dr`` (paper, Eq. (5)).

    The trapezoid rule on the bin centres ``r`` inside ``[r_min, r_max]``, with
    ``g`` interpolated linearly at the two ends.
    """
    r = np.asarray(r, dtype=float)
    g = np.asarray(g, dtype=float)
    if not r_max > r_min:
        raise ValueError(f"r_max ({r_max}) must exceed r_min ({r_min})")
    inside = (r > r_min) & (r < r_max)
    x = np.concatenate([[r_min], r[inside], [r_max]])
    y = np.abs(np.interp(x, r, g) - 1.0)
    return float(np.trapezoid(y, x) / (r_max - r_min)) if hasattr(np, "trapezoid") else \
        float(np.trapz(y, x) / (r_max - r_min))


_PERMS = np.array(list(itertools.permutations(range(3))))          # (6, 3)


def nematic_order(axes: np.ndarray, starts: int = 8, max_iter: int = 100) -> dict:
    """Nematic order of grains with three equivalent orthogonal axes (cubes; paper, Eq. (6)).

    Parameters
    ----------
    axes : ndarray (N, 3, 3)
        ``axes[i, a]`` is the lab-frame unit vector of grain ``i``'s body axis ``a``.
    starts : int
        Number of starting director frames: the axis triads of ``starts``
        grains spread evenly over the index range.
    max_iter : int
        Iterations per start.

    Returns
    -------
    dict with ``S2`` (``2 λ_max − 1`` of the best director), ``lambda_max``
    (3, the dominant eigenvalue of each director's ``Q``, descending),
    ``directors`` (3, 3; row ``a`` goes with ``lambda_max[a]``), ``S2_directors``
    (``2 λ − 1`` of each), ``iterations`` (of the winning start) and ``converged``.

    Notes
    -----
    Directors are found iteratively.  From a trial frame ``n_1, n_2, n_3``,
    each grain's three axes are assigned to the three directors by the
    permutation maximizing ``Σ_a |u_{π(a)} · n_a|`` (sign-invariant), one
    ``Q_a = N⁻¹ Σ_i (3/2 u ⊗ u − 1/2 I)`` is accumulated per director from the
    assigned axes, each ``n_a`` is replaced by the dominant eigenvector of
    ``Q_a``, and the loop repeats until the assignment no longer changes.
    (The pooled ``Q`` of all three axes of a cube vanishes identically, so the
    start cannot be taken from it: the starts are grains' own triads, which
    also makes the result invariant under a global rotation.)  The start whose
    converged directors give the largest ``S2`` wins.

    Sorting each grain's axes onto the nearest director biases ``λ_max`` up:
    uniformly random orientations give ``S2 ≈ 0.14`` at N = 1600 (≈ 0.10 at
    N = 20 000), perfect alignment gives 1 (physics.md; the paper's S2 ≈ 0.2
    for 1600 cubes is therefore close to isotropic).
    """
    u = np.asarray(axes, dtype=float)
    n = len(u)
    if u.ndim != 3 or u.shape[1:] != (3, 3) or n == 0:
        raise ValueError(f"axes must have shape (N, 3, 3) with N >= 1, got {u.shape}")
    picks = np.unique(np.linspace(0, n - 1, max(1, min(starts, n))).round().astype(int))
    best = None
    for p in picks:
        dirs = u[p].copy()
        assign = None
        it = 0
        converged = False
        for it in range(1, max_iter + 1):
            # M[i, a, b] = |u_{i,a} · n_b|; score of permutation π: Σ_b M[i, π(b), b]
            M = np.abs(np.einsum("iak,bk->iab", u, dirs))
            score = M[:, _PERMS, np.arange(3)].sum(axis=2)             # (N, 6)
            new = np.argmax(score, axis=1)
            sel = u[np.arange(n)[:, None], _PERMS[new]]               # (N, 3 directors, 3)
            Q = 1.5 * np.einsum("iak,ial->akl", sel, sel) / n - 0.5 * np.eye(3)
            lam, vec = np.linalg.eigh(Q)
            dirs = vec[:, :, -1]
            lmax = lam[:, -1]
            if assign is not None and np.array_equal(new, assign):
                converged = True
                break
            assign = new
        s2 = 2.0 * lmax - 1.0
        if best is None or s2.max() > best["S2"] + 1e-14:
            order = np.argsort(-lmax, kind="stable")
            best = {"S2": float(s2.max()), "lambda_max": lmax[order], "directors": dirs[order],
                    "S2_directors": s2[order], "iterations": int(it), "converged": bool(converged)}
    return best


def _na(reason: str) -> dict:
    """Result of an analysis that does not apply (numbers only: the reason is in the docstring)."""
    return {"applicable": False, "n_grains": 0}


# --------------------------------------------------------------------------- analyses
class RDFParams(Parameters):
    r_max: float = Field(4.0, gt=0, description="Largest distance, in units of R_min (units='r_min') or "
                                                  "absolute (units='length').")
    units: Literal["r_min", "length"] = Field("r_min", description="Units of r_max.")
    bins: int = Field(200, ge=1, le=100000, description="Equal bins on [0, r_max].")
    r_min: float | None = Field(None, gt=0, description="R_min (length); default the smallest inradius of "
                                                          "the species present (2 R_min = least centroid "
                                                          "distance of non-overlapping grains).")


class RadialDistribution(Analysis):
    """Total radial distribution function ``g(r)`` of the centroids.

    Pairs come from the cell-list search (exact in any triclinic cell, every
    image within ``r_max``); ``g`` is normalized by the ideal-gas count
    ``N(N−1)/2 · shell/V`` (see :func:`radial_distribution`).  For mixtures the
    total ``g`` of all grains.  Returns ``r`` (bin centres), ``r_edges``, ``g``,
    ``counts``, ``coordination`` (mean neighbours within ``r``),
    ``r_over_r_min``, ``r_min`` (the ``R_min`` used), ``r_max``,
    ``number_density`` and ``self_images``.
    """

    Params = RDFParams
    cost = "cheap"

    def _r_min(self, state) -> float:
        return float(self.params.r_min) if self.params.r_min is not None else r_min_of(state)

    def compute(self, data: AnalysisInput) -> dict:
        st = data.state
        if st.n_grains < 2:
            return _na("fewer than two grains")
        rm = self._r_min(st)
        r_max = self.params.r_max * (rm if self.params.units == "r_min" else 1.0)
        out = radial_distribution(st.fractional, st.cell, r_max, self.params.bins)
        out.update({"applicable": True, "r_min": rm, "r_max": r_max, "r_over_r_min": out["r"] / rm})
        return out


class TranslationalParams(Parameters):
    reading: Literal["literal", "paper"] = Field(
        "literal", description="Which R_min the window is in: 'literal' = the inradius (the paper's "
        "footnote, 2 R_min the least centroid distance; T ≥ 1/3 for any packing), 'paper' = the least "
        "centroid distance itself (2 × inradius, the reading under which the paper's RDF peaks at "
        "1 ≲ r/R_min ≲ 2 are the first shell; window [2, 8] inradii).  T and T_noise_floor follow "
        "this choice; T_literal and T_paper are always reported, each with its bin width and floor.")
    r_min: float | None = Field(None, gt=0, description="R_min (length) of the literal reading; default the "
                                                          "smallest inradius (2 R_min = least centroid "
                                                          "distance); the paper reading uses twice it.")
    lower: float = Field(1.0, ge=0, description="Lower integration limit in units of R_min.")
    upper: float = Field(4.0, gt=0, description="Upper integration limit in units of R_min.")
    bins: int = Field(60, ge=2, le=100000, description="RDF bins on [0, upper·R_min] of each reading "
                                                       "(default: width R_min/15 in that reading's R_min; "
                                                       "finer bins raise the noise floor).")


class TranslationalOrder(Analysis):
    """Translational order ``T = 1/(r_max − r_min) ∫ |g(r) − 1| dr`` (paper, Eq. (5)).

    ``r_min = R_min``, ``r_max = 4 R_min`` by default.  Two readings of ``R_min``
    (``reading``): ``literal`` — ``2 R_min`` the least centroid distance of
    non-overlapping grains, so ``R_min`` = the inradius for convex grains (see the
    module docstring; the empty shell [R_min, 2 R_min] alone gives T ≥ 1/3); ``paper``
    — ``R_min`` the least centroid distance itself, 2 × inradius (the paper puts the
    fixed-cell RDF's extra peaks at ``1 ≲ r/R_min ≲ 2``, the first coordination shell
    only under this reading; docs/results.md), i.e. the window [2, 8] inradii.  Both are
    computed every time (``T_literal``, ``T_paper``, each with its ``_noise_floor``
    and ``bin_width_…``, a length: ``bins`` equal bins on ``[0, upper·R_min]`` of that
    reading); ``T``, ``T_noise_floor``, ``bin_width``, the limits, ``r_min`` and the RDF
    used (``r``, ``g``) are those of the chosen reading; ``inradius`` the literal
    ``R_min``.  The integral is the trapezoid rule on the RDF bin centres.

    ``T`` of a finite sample has a positive floor from counting noise: ``|g − 1|``
    of an ideal gas is ``≈ sqrt(2/π) / sqrt(n_k)`` per bin with ``n_k`` the
    ideal-gas count of bin ``k``.  ``T_noise_floor`` is that expectation
    integrated like ``T`` (Poisson approximation) for the same ``N``, density
    and bins; compare ``T`` with it (it falls as ``(N · bin width)^(-1/2)``).
    """

    Params = TranslationalParams
    cost = "cheap"

    def compute(self, data: AnalysisInput) -> dict:
        st = data.state
        if st.n_grains < 2:
            return _na("fewer than two grains")
        p = self.params
        if not p.upper > p.lower:
            raise ValueError(f"upper ({p.upper}) must exceed lower ({p.lower})")
        inr = float(p.r_min) if p.r_min is not None else r_min_of(st)
        out = {"applicable": True}
        for reading, rm in (("literal", inr), ("paper", 2.0 * inr)):
            lo, hi = p.lower * rm, p.upper * rm
            rdf = radial_distribution(st.fractional, st.cell, hi, p.bins)
            T = translational_order(rdf["r"], rdf["g"], lo, hi)
            noise = translational_order(
                rdf["r"], ideal_gas_abs_deviation(rdf["r_edges"], st.n_grains, st.volume), lo, hi)
            width = hi / p.bins
            out.update({f"T_{reading}": T, f"T_{reading}_noise_floor": noise,
                        f"bin_width_{reading}": width})
            if reading == p.reading:
                out.update({"T": T, "T_noise_floor": noise, "r_min": rm, "integration_lower": lo,
                            "integration_upper": hi, "bin_width": width, "r": rdf["r"], "g": rdf["g"]})
        out["inradius"] = inr
        return out


class NematicParams(Parameters):
    axes: list[list[float]] | None = Field(
        None, description="Three body-frame axes (3 × 3) that are equivalent under the grain's symmetry; "
                          "default the body x, y, z (a cube's face normals; also the {100} normals of the "
                          "octahedral family).")
    starts: int = Field(8, ge=1, le=1000, description="Starting director frames (triads of grains spread "
                                                      "over the index range); the best S2 wins.")
    max_iter: int = Field(100, ge=1, le=100000, description="Iterations per start.")


class NematicOrder(Analysis):
    """Cube nematic order ``S2 = 2 λ_max − 1`` (paper, Eq. (6)), largest over the three directors.

    Directors are refined iteratively with each grain's three axes assigned to
    them by the best permutation (see :func:`nematic_order`).  Uses the grains
    that carry an orientation; on a state with none it returns
    ``{"applicable": False, ...}``.  Returns ``S2``, ``lambda_max`` (3),
    ``S2_directors`` (3), ``directors`` (3, 3), ``iterations``, ``converged``,
    ``n_grains`` and ``S2_isotropic``.

    Random orientations do not give 0 (the best of three directors over a finite set is
    biased up): ≈ 0.21 at N = 100, 0.16 at 400, 0.12 at 1600.  ``S2_isotropic`` is that
    reference for the same N (mean over 4 sets of uniformly random orientations, fixed seeds):
    an S2 near it means no nematic order.
    """

    Params = NematicParams
    cost = "cheap"
    applies_to = "oriented"

    def compute(self, data: AnalysisInput) -> dict:
        from ..kernels.rotation import quat_to_matrix_np

        st = data.state
        if st.orientations is None or not st.oriented.any():
            return _na("no grain carries an orientation")
        mask = st.oriented
        R = quat_to_matrix_np(st.orientations[mask])
        body = np.eye(3) if self.params.axes is None else np.asarray(self.params.axes, dtype=float)
        if body.shape != (3, 3):
            raise ValueError(f"axes must be three 3-vectors, got shape {body.shape}")
        body = body / np.linalg.norm(body, axis=1, keepdims=True)
        lab = np.einsum("ikl,al->iak", R, body)                          # (N, 3, 3)
        out = nematic_order(lab, self.params.starts, self.params.max_iter)
        out.update({"applicable": True, "n_grains": int(mask.sum()),
                    "S2_isotropic": isotropic_nematic_order(int(mask.sum()), body, self.params.starts,
                                                            self.params.max_iter)})
        return out


def isotropic_nematic_order(n: int, body=None, starts: int = 8, max_iter: int = 100, sets: int = 4) -> float:
    """Mean S2 of ``sets`` sets of ``n`` uniformly random orientations (seeds 0 … sets−1):
    the finite-N value of S2 without nematic order (cached: a protocol asks at every stage)."""
    body = np.eye(3) if body is None else np.asarray(body, dtype=float)
    return _isotropic_s2(int(n), tuple(map(float, body.ravel())), int(starts), int(max_iter), int(sets))


@functools.lru_cache(maxsize=32)
def _isotropic_s2(n, body_flat, starts, max_iter, sets) -> float:
    from ..kernels.rotation import quat_to_matrix_np, random_quaternions

    body = np.array(body_flat).reshape(3, 3)
    vals = []
    for seed in range(sets):
        R = quat_to_matrix_np(random_quaternions(np.random.default_rng(seed), n))
        vals.append(nematic_order(np.einsum("ikl,al->iak", R, body), starts, max_iter)["S2"])
    return float(np.mean(vals))
