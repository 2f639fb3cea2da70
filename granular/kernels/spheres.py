"""Pair-loop kernel for harmonic soft spheres."""
from __future__ import annotations

import numpy as np

from .._numba import jit


@jit
def harmonic_pairs(positions, diameters, cell, pair_i, pair_j, pair_shift, epsilon, forces, virial,
                   stiffness):
    """Energy of ``E = (ε/2)(1 - r/σ_ij)²`` (``r < σ_ij``) over candidate pairs.

    Accumulates into ``forces`` (N, 3) (``-∂U/∂r``) and ``virial`` (3, 3)
    (``Σ F_k ⊗ l_k``, force on ``j``) and ``stiffness`` (N,) (``Σ ε/σ_ij²``
    over each grain's contacts).  Returns ``(energy, n_contacts, Σ|F_k|,
    Σ_k (ε/σ²) r²)``.  ``σ_ij = (d_i + d_j)/2``.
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
        ov = 1.0 - r / sig
        energy += 0.5 * epsilon * ov * ov
        n_contacts += 1
        fmag = epsilon * ov / sig  # -dE/dr, repulsive
        fsum += fmag
        kc = epsilon / (sig * sig)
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
    return energy, n_contacts, fsum, bulk


@jit
def harmonic_contacts(positions, diameters, cell, pair_i, pair_j, pair_shift, epsilon):
    """Per-contact data: mask of contacts, force on j (M, 3), branch (M, 3), depth (M,)."""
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
        ov = 1.0 - r / sig
        if r > 0.0:
            force[k] = epsilon * ov / sig * d / r
        branch[k] = d
        depth[k] = sig - r
    return mask, force, branch, depth
