"""The soft-sphere reference problem shared by every tool, and the one judge of their results.

The problem (units ε = 1, d_small = 1):

* N spheres, 50:50 bidisperse, d = 1.0 for the first N/2 and 1.4 for the rest;
* the harmonic pair law E_ij = (ε/2)(1 − r/σ_ij)² for r < σ_ij, σ_ij = (d_i + d_j)/2;
* positions drawn uniformly with ``numpy.random.default_rng(seed)`` in a cubic periodic
  box whose packing fraction is φ0 = 0.05;
* minimise the enthalpy H = U + pV at p = 1e-4, in a variable (6-dof) or a cubic cell.

Every tool starts from :func:`initial_config` and every final state is judged by
:func:`judge`, a plain-NumPy evaluator that knows nothing about any tool: the largest net
force on a grain over the mean contact force, and the cell residual (max|σ − pI|/p for the
variable cell, |p_int/p − 1| for the cubic one, whose shape cannot relax shear).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

D_SMALL = 1.0
D_LARGE = 1.4
PHI0 = 0.05
PRESSURE = 1e-4
EPSILON = 1.0


def diameters(n: int) -> np.ndarray:
    """Diameters, shape (n,): 1.0 for the first n//2 grains, 1.4 for the others."""
    return np.where(np.arange(n) < n // 2, D_SMALL, D_LARGE)


def initial_config(n: int, seed: int, phi0: float = PHI0):
    """The common starting state.

    Parameters
    ----------
    n : int
        Number of spheres (even).
    seed : int
        Seed of ``numpy.random.default_rng``.
    phi0 : float
        Packing fraction of the initial cubic box.

    Returns
    -------
    positions : ndarray, shape (n, 3)
        Cartesian positions in [0, L)³.
    diam : ndarray, shape (n,)
        Diameters.
    cell : ndarray, shape (3, 3)
        Lattice vectors as rows (L·I).
    """
    if n < 2 or n % 2:
        raise ValueError(f"n must be an even number >= 2, got {n}")
    diam = diameters(n)
    side = (np.pi / 6.0 * np.sum(diam**3) / phi0) ** (1.0 / 3.0)
    positions = np.random.default_rng(seed).random((n, 3)) * side
    return positions, diam, side * np.eye(3)


def contacts(positions: np.ndarray, cell: np.ndarray, diam: np.ndarray):
    """Overlapping pairs under periodic images of a triclinic cell.

    Pairs are searched in fractional coordinates s = x h⁻¹ (h: rows = lattice vectors) by a
    periodic k-d tree with radius d_max / s_min(h), s_min the smallest singular value of h,
    since |Δs h| ≥ s_min |Δs|: no Cartesian pair closer than d_max is missed.

    Returns
    -------
    i, j : ndarray of int, shape (m,)
        Grain indices of each overlapping pair.
    sep : ndarray, shape (m, 3)
        Minimum-image separation x_j − x_i.
    sigma : ndarray, shape (m,)
        Contact distance (d_i + d_j)/2.
    """
    h = np.asarray(cell, float)
    frac = np.linalg.solve(h.T, np.asarray(positions, float).T).T
    frac -= np.floor(frac)
    frac[frac >= 1.0] = 0.0
    radius = diam.max() / np.linalg.svd(h, compute_uv=False).min()
    if radius >= 0.5:
        raise ValueError("cell too small or too skewed for the contact search (d_max/s_min >= 1/2)")
    ij = cKDTree(frac, boxsize=1.0).query_pairs(radius, output_type="ndarray")
    i, j = ij[:, 0], ij[:, 1]
    ds = frac[j] - frac[i]
    ds -= np.round(ds)
    sep = ds @ h
    sigma = 0.5 * (diam[i] + diam[j])
    r2 = np.einsum("ij,ij->i", sep, sep)
    keep = r2 < sigma * sigma
    return i[keep], j[keep], sep[keep], sigma[keep]


def evaluate(positions: np.ndarray, cell: np.ndarray, diam: np.ndarray, epsilon: float = EPSILON):
    """Energy, forces and virial pressure tensor of the harmonic spheres.

    Returns
    -------
    energy : float
        U = Σ (ε/2)(1 − r/σ)².
    forces : ndarray, shape (n, 3)
        −∂U/∂x per grain.
    pressure_tensor : ndarray, shape (3, 3)
        P = −(1/V) Σ_pairs f_ij ⊗ r_ij (positive under compression; p_int = tr P / 3).
    contact_force : ndarray, shape (m,)
        Magnitude ε(1 − r/σ)/σ of each contact force.
    """
    n = len(positions)
    i, j, sep, sigma = contacts(positions, cell, diam)
    r = np.sqrt(np.einsum("ij,ij->i", sep, sep))
    overlap = 1.0 - r / sigma
    energy = 0.5 * epsilon * float(np.sum(overlap**2))
    fmag = epsilon * overlap / sigma                 # = −dE/dr ≥ 0
    fj = (fmag / r)[:, None] * sep                   # force on j from i (repulsive)
    forces = np.zeros((n, 3))
    for k in range(3):
        forces[:, k] = np.bincount(j, fj[:, k], n) - np.bincount(i, fj[:, k], n)
    volume = abs(np.linalg.det(cell))
    ptensor = sep.T @ fj / volume
    return energy, forces, 0.5 * (ptensor + ptensor.T), fmag


def judge(positions: np.ndarray, cell: np.ndarray, diam: np.ndarray, pressure: float = PRESSURE,
          variable: bool = True) -> dict:
    """Tool-independent figures of a final state.

    Parameters
    ----------
    positions : ndarray, shape (n, 3)
        Cartesian positions.
    cell : ndarray, shape (3, 3)
        Lattice vectors as rows.
    diam : ndarray, shape (n,)
        Diameters.
    pressure : float
        Target pressure p.
    variable : bool
        True: the cell residual is max|P − pI|/p (6-dof cell); False: |p_int/p − 1|.

    Returns
    -------
    dict
        ``phi``, ``p_ratio`` (p_int/p), ``stress_residual`` (max|P − pI|/p),
        ``force_residual`` (max_i |F_i| / ⟨|f_c|⟩), ``cell_residual``, ``worst`` (the larger
        of force and cell residual), ``z`` (mean contacts of grains with ≥ 4),
        ``rattlers`` (grains with < 4 contacts), ``contacts``, ``H``.
    """
    n = len(positions)
    energy, forces, ptensor, fmag = evaluate(positions, cell, diam)
    i, j, _, _ = contacts(positions, cell, diam)
    volume = abs(np.linalg.det(cell))
    p_int = np.trace(ptensor) / 3.0
    stress_res = float(np.max(np.abs(ptensor - pressure * np.eye(3))) / pressure)
    force_res = float(np.linalg.norm(forces, axis=1).max() / fmag.mean()) if len(fmag) else float("inf")
    cell_res = stress_res if variable else abs(p_int / pressure - 1.0)
    z = np.bincount(np.r_[i, j], minlength=n)
    return {
        "phi": float(np.pi / 6.0 * np.sum(diam**3) / volume),
        "p_ratio": float(p_int / pressure),
        "stress_residual": stress_res,
        "force_residual": force_res,
        "cell_residual": float(cell_res),
        "worst": float(max(force_res, cell_res)),
        "z": float(z[z >= 4].sum() / max(1, int(np.sum(z >= 4)))),
        "rattlers": int(np.sum(z < 4)),
        "contacts": int(len(i)),
        "H": float(energy + pressure * volume),
    }
