"""One pair accumulation and one radial pair loop, shared by every pair kernel.

:func:`add_pair` adds one contact's force (on ``j``, and its opposite on ``i``)
and its virial ``F ⊗ l`` to the system arrays, and :func:`add_pair_torques`
its torques; the harmonic sphere kernel and the polyhedron clip loop both use
them, so the sign and frame conventions live in one place.

A central (radial) pair law is one small jitted function, lifted to a pair
list by :func:`radial_pairs` / :func:`radial_contacts` (the pattern of JAX-MD's
``soft_sphere`` → ``smap.pair``)::

    @jit(inline=True)
    def hertz_law(r, sigma, epsilon):
        ov = 1.0 - r / sigma
        s = np.sqrt(ov)
        return (epsilon * ov * ov * s,                          # energy E(r)
                2.5 * epsilon * ov * s / sigma,                 # −dE/dr (> 0: repulsive)
                3.75 * epsilon * s / (sigma * sigma))           # d²E/dr² (normal stiffness)

    energy, n_contacts, force_sum, bulk = radial_pairs(hertz_law, 1.0, positions, diameters, cell,
                                                       pair_i, pair_j, pair_shift, forces, virial, stiffness)

A law is called as ``law(r, sigma, params)`` for ``0 ≤ r < sigma`` only
(``sigma = (d_i + d_j)/2``, the contact distance; the energy is zero beyond),
``params`` being whatever the caller passes (a float, a tuple or an array), and
returns ``(E, −dE/dr, d²E/dr²)``.  The skeletons take the law as their first
argument; a cached kernel that calls them with a module-level law is cached as
usual, while calling them from Python with a new law compiles (uncached) code
for that law, as numba cannot cache functions that take functions.
"""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit(inline=True)
def add_pair(forces, virial, i, j, fx, fy, fz, dx, dy, dz):
    """Add one pair's force and virial.

    Parameters
    ----------
    forces : (N, 3) float64
        ``F`` is added to row ``j`` and subtracted from row ``i`` (Cartesian, energy/length).
    virial : (3, 3) float64
        ``F ⊗ l`` is added: ``virial[a, b] += F_a l_b``.
    i, j : int
        The pair (``j`` the grain the force acts on).
    fx, fy, fz : float
        Force on ``j`` from ``i`` (energy/length).
    dx, dy, dz : float
        Branch vector ``l = r_j − r_i + h n`` (length, image included).
    """
    forces[j, 0] += fx
    forces[j, 1] += fy
    forces[j, 2] += fz
    forces[i, 0] -= fx
    forces[i, 1] -= fy
    forces[i, 2] -= fz
    virial[0, 0] += fx * dx
    virial[0, 1] += fx * dy
    virial[0, 2] += fx * dz
    virial[1, 0] += fy * dx
    virial[1, 1] += fy * dy
    virial[1, 2] += fy * dz
    virial[2, 0] += fz * dx
    virial[2, 1] += fz * dy
    virial[2, 2] += fz * dz


@jit(inline=True)
def add_pair_torques(torques, i, j, tix, tiy, tiz, tjx, tjy, tjz):
    """Add one pair's torques (about each grain's centroid, lab frame, energy).

    Parameters
    ----------
    torques : (N, 3) float64
        ``τ_i`` is added to row ``i`` and ``τ_j`` to row ``j``.
    i, j : int
    tix, tiy, tiz, tjx, tjy, tjz : float
        ``τ_i = −∂E/∂θ_i`` and ``τ_j = −∂E/∂θ_j``, small lab-frame rotations.
    """
    torques[i, 0] += tix
    torques[i, 1] += tiy
    torques[i, 2] += tiz
    torques[j, 0] += tjx
    torques[j, 1] += tjy
    torques[j, 2] += tjz


@jit(inline=True, cache=False)
def radial_pairs(law, params, positions, diameters, cell, pair_i, pair_j, pair_shift, forces, virial,
                 stiffness):
    """Energy of a radial pair law over candidate pairs, accumulating its derivatives.

    Parameters
    ----------
    law : jitted function
        ``law(r, sigma, params) -> (E, −dE/dr, d²E/dr²)`` for ``r < sigma`` (module docstring).
    params
        Passed to ``law`` unchanged.
    positions : (N, 3) float64
        Cartesian centres (length).
    diameters : (N,) float64
        Per-grain diameters; ``sigma_ij = (d_i + d_j)/2``.
    cell : (3, 3) float64
        Cell matrix ``h`` (columns are lattice vectors).
    pair_i, pair_j : (M,) int64
    pair_shift : (M, 3) float64
        Integer image vectors ``n``; ``l = r_j − r_i + h n``.
    forces : (N, 3) float64
        ``−∂U/∂r`` is added.
    virial : (3, 3) float64
        ``Σ_k F_k ⊗ l_k`` is added (``F_k`` the force on ``j``).
    stiffness : (N,) float64
        ``d²E/dr²`` of each contact is added to both grains.

    Returns
    -------
    energy : float
    n_contacts : int
        Pairs with ``r < sigma``.
    force_sum : float
        ``Σ_k |F_k|``.
    bulk : float
        ``Σ_k (d²E/dr²) r²`` (energy), for the cell's preconditioner.
    """
    energy = 0.0
    n_contacts = 0
    fsum = 0.0
    bulk = 0.0
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        n0 = pair_shift[k, 0]
        n1 = pair_shift[k, 1]
        n2 = pair_shift[k, 2]
        dx = positions[j, 0] - positions[i, 0] + cell[0, 0] * n0 + cell[0, 1] * n1 + cell[0, 2] * n2
        dy = positions[j, 1] - positions[i, 1] + cell[1, 0] * n0 + cell[1, 1] * n1 + cell[1, 2] * n2
        dz = positions[j, 2] - positions[i, 2] + cell[2, 0] * n0 + cell[2, 1] * n1 + cell[2, 2] * n2
        sig = 0.5 * (diameters[i] + diameters[j])
        r2 = dx * dx + dy * dy + dz * dz
        if r2 >= sig * sig:
            continue
        r = np.sqrt(r2)
        e, fmag, kc = law(r, sig, params)
        energy += e
        n_contacts += 1
        fsum += fmag
        stiffness[i] += kc
        stiffness[j] += kc
        bulk += kc * r2
        if r > 0.0:
            fx = fmag * dx / r
            fy = fmag * dy / r
            fz = fmag * dz / r
        else:  # coincident centres: the force direction is undefined; take none
            fx = 0.0
            fy = 0.0
            fz = 0.0
        add_pair(forces, virial, i, j, fx, fy, fz, dx, dy, dz)
    return energy, n_contacts, fsum, bulk


@jit(inline=True, cache=False)
def radial_contacts(law, params, positions, diameters, cell, pair_i, pair_j, pair_shift):
    """Per-contact data of a radial pair law over candidate pairs.

    Arguments as :func:`radial_pairs` (without the accumulators).

    Returns
    -------
    mask : (M,) bool
        Pairs in contact (``r < sigma``).
    force : (M, 3) float64
        Force on ``j`` from ``i`` (zero outside contacts).
    branch : (M, 3) float64
        ``l = r_j − r_i + h n``.
    depth : (M,) float64
        ``sigma − r`` (length).
    """
    m = pair_i.shape[0]
    mask = np.zeros(m, dtype=np.bool_)
    force = np.zeros((m, 3))
    branch = np.zeros((m, 3))
    depth = np.zeros(m)
    for k in range(m):
        i = pair_i[k]
        j = pair_j[k]
        d = positions[j] - positions[i] + cell @ pair_shift[k]
        sig = 0.5 * (diameters[i] + diameters[j])
        r = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if r >= sig:
            continue
        mask[k] = True
        _, fmag, _ = law(r, sig, params)
        if r > 0.0:
            force[k] = fmag * d / r
        branch[k] = d
        depth[k] = sig - r
    return mask, force, branch, depth
