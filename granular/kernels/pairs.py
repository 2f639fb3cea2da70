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

from .._numba import jit, prange
from .lattice import fma


@jit(inline=True)
def _row_dot(cell, a, shift, k):
    """``(h n_k)_a`` as the FMA chain ``fma(h_a2 n_2, fma(h_a1 n_1, h_a0 n_0))``."""
    return fma(cell[a, 2], shift[k, 2], fma(cell[a, 1], shift[k, 1], cell[a, 0] * shift[k, 0]))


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
    # the virial is summed in registers (the same additions in the same order as
    # ``virial[a, b] += …`` would do, so the same bits) and stored once at the end
    w00 = virial[0, 0]
    w01 = virial[0, 1]
    w02 = virial[0, 2]
    w10 = virial[1, 0]
    w11 = virial[1, 1]
    w12 = virial[1, 2]
    w20 = virial[2, 0]
    w21 = virial[2, 1]
    w22 = virial[2, 2]
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        dx, dy, dz, sig, r2 = _separation(positions, diameters, cell, pair_shift, i, j, k)
        if r2 >= sig * sig:
            continue
        e, fmag, kc, fx, fy, fz = _contact(law, params, dx, dy, dz, sig, r2)
        energy += e
        n_contacts += 1
        fsum += fmag
        stiffness[i] += kc
        stiffness[j] += kc
        bulk += kc * r2
        forces[j, 0] += fx
        forces[j, 1] += fy
        forces[j, 2] += fz
        forces[i, 0] -= fx
        forces[i, 1] -= fy
        forces[i, 2] -= fz
        w00 += fx * dx
        w01 += fx * dy
        w02 += fx * dz
        w10 += fy * dx
        w11 += fy * dy
        w12 += fy * dz
        w20 += fz * dx
        w21 += fz * dy
        w22 += fz * dz
    virial[0, 0] = w00
    virial[0, 1] = w01
    virial[0, 2] = w02
    virial[1, 0] = w10
    virial[1, 1] = w11
    virial[1, 2] = w12
    virial[2, 0] = w20
    virial[2, 1] = w21
    virial[2, 2] = w22
    return energy, n_contacts, fsum, bulk


@jit(inline=True)
def _separation(positions, diameters, cell, pair_shift, i, j, k):
    """Branch vector ``l = r_j − r_i + h n_k``, contact distance ``σ_ij`` and ``|l|²`` of pair ``k``."""
    n0 = pair_shift[k, 0]
    n1 = pair_shift[k, 1]
    n2 = pair_shift[k, 2]
    dx = positions[j, 0] - positions[i, 0] + cell[0, 0] * n0 + cell[0, 1] * n1 + cell[0, 2] * n2
    dy = positions[j, 1] - positions[i, 1] + cell[1, 0] * n0 + cell[1, 1] * n1 + cell[1, 2] * n2
    dz = positions[j, 2] - positions[i, 2] + cell[2, 0] * n0 + cell[2, 1] * n1 + cell[2, 2] * n2
    sig = 0.5 * (diameters[i] + diameters[j])
    return dx, dy, dz, sig, dx * dx + dy * dy + dz * dz


@jit(inline=True, cache=False)
def _contact(law, params, dx, dy, dz, sig, r2):
    """Energy, ``−dE/dr``, stiffness and the force on ``j`` of a contact (``r2 < σ²``)."""
    r = np.sqrt(r2)
    e, fmag, kc = law(r, sig, params)
    if r > 0.0:
        fx = fmag * dx / r
        fy = fmag * dy / r
        fz = fmag * dz / r
    else:  # coincident centres: the force direction is undefined; take none
        fx = 0.0
        fy = 0.0
        fz = 0.0
    return e, fmag, kc, fx, fy, fz


#: Pair lists shorter than this use the serial loop even inside ``threads(n > 1)``; ``None``
#: (the default): always the serial loop.  The parallel form is bit for bit the serial loop but
#: costs about 1.4× its CPU on one thread (1600 jammed spheres), and on the shared 2-core
#: development machine (load ≈ 12) two threads were 2.7–4× slower in wall time than one at
#: 1600 and 12 800 spheres (docs/performance.md); set a pair count here where two threads
#: are measured faster (``benchmarks/bench_threads.py --parallel-spheres-from``).
PARALLEL_MIN_PAIRS: int | None = None

#: Pairs per work item of the parallel radial loop (fixed: the split does not depend on
#: the thread count).
PAIR_CHUNK = 512

#: Grains per work item of the force gather of :func:`radial_pairs_parallel` (whole cache
#: lines of ``forces`` per thread; ``threads(n)`` hands out items one at a time).
GRAIN_CHUNK = 256

#: Columns of the per-pair work array of :func:`radial_pairs_parallel`:
#: ``[F (3), d²E/dr², E, −dE/dr, l (3), |l|², contact (0/1)]`` (zeros for a pair out of contact).
RADIAL_RESULT_SIZE = 11


@jit
def incidence(pair_i, pair_j, n):
    """Each grain's pair roles in increasing pair order (CSR) for the force gather.

    Grain ``g``'s entries are ``idx[ptr[g]:ptr[g + 1]]`` (pair indices) with ``sign``
    ``+1`` where ``g`` is the pair's ``j`` (the force acts on it) and ``−1`` where it is
    ``i``.  A pair of a grain with its own image (``i == j``) gives two entries, ``+1``
    then ``−1``, the order of the serial loop's two updates.
    """
    m = pair_i.shape[0]
    ptr = np.zeros(n + 1, dtype=np.int64)
    for k in range(m):
        ptr[pair_i[k] + 1] += 1
        ptr[pair_j[k] + 1] += 1
    for g in range(n):
        ptr[g + 1] += ptr[g]
    fill = ptr[:-1].copy()
    idx = np.empty(2 * m, dtype=np.int64)
    sign = np.empty(2 * m)
    for k in range(m):
        a = pair_i[k]
        b = pair_j[k]
        if a == b:
            idx[fill[a]] = k
            sign[fill[a]] = 1.0
            fill[a] += 1
            idx[fill[a]] = k
            sign[fill[a]] = -1.0
            fill[a] += 1
            continue
        idx[fill[a]] = k
        sign[fill[a]] = -1.0
        fill[a] += 1
        idx[fill[b]] = k
        sign[fill[b]] = 1.0
        fill[b] += 1
    return ptr, idx, sign


@jit(inline=True, cache=False)
def radial_pairs_parallel(law, params, positions, diameters, cell, pair_i, pair_j, pair_shift, forces,
                          virial, stiffness, ptr, idx, sign, work):
    """:func:`radial_pairs` shared among numba's threads, with the same bits for any thread count.

    Three passes: (1) every pair's contact data into ``work`` (M, :data:`RADIAL_RESULT_SIZE`),
    in parallel over fixed chunks of :data:`PAIR_CHUNK` pairs; (2) the energy, counters and
    virial summed serially in pair order; (3) each grain's force and stiffness gathered in
    parallel over grains from its pairs in increasing pair order (``ptr, idx, sign`` from
    :func:`incidence`).  Every sum is taken in the order of the serial loop, so the result
    is bit for bit that of :func:`radial_pairs` with zeroed accumulators: a pair out of
    contact adds exact zeros (``x + 0.0 = x`` for every ``x`` but ``−0.0``, and sums that
    start at ``+0.0`` never become ``−0.0`` in round-to-nearest), and ``f + (−1)·F`` is
    ``f − F`` exactly; the passes have no data-dependent branches.  ``forces``,
    ``stiffness`` and ``virial`` are overwritten.
    """
    m = pair_i.shape[0]
    n = positions.shape[0]
    nchunk = (m + PAIR_CHUNK - 1) // PAIR_CHUNK
    for c in prange(nchunk):
        for k in range(c * PAIR_CHUNK, min(m, (c + 1) * PAIR_CHUNK)):
            i = pair_i[k]
            j = pair_j[k]
            dx, dy, dz, sig, r2 = _separation(positions, diameters, cell, pair_shift, i, j, k)
            if r2 >= sig * sig:
                for a in range(RADIAL_RESULT_SIZE):
                    work[k, a] = 0.0
                continue
            e, fmag, kc, fx, fy, fz = _contact(law, params, dx, dy, dz, sig, r2)
            work[k, 0] = fx
            work[k, 1] = fy
            work[k, 2] = fz
            work[k, 3] = kc
            work[k, 4] = e
            work[k, 5] = fmag
            work[k, 6] = dx
            work[k, 7] = dy
            work[k, 8] = dz
            work[k, 9] = r2
            work[k, 10] = 1.0
    energy = 0.0
    contacts = 0.0
    fsum = 0.0
    bulk = 0.0
    w00 = 0.0
    w01 = 0.0
    w02 = 0.0
    w10 = 0.0
    w11 = 0.0
    w12 = 0.0
    w20 = 0.0
    w21 = 0.0
    w22 = 0.0
    for k in range(m):
        fx = work[k, 0]
        fy = work[k, 1]
        fz = work[k, 2]
        dx = work[k, 6]
        dy = work[k, 7]
        dz = work[k, 8]
        energy += work[k, 4]
        contacts += work[k, 10]
        fsum += work[k, 5]
        bulk += work[k, 3] * work[k, 9]
        w00 += fx * dx
        w01 += fx * dy
        w02 += fx * dz
        w10 += fy * dx
        w11 += fy * dy
        w12 += fy * dz
        w20 += fz * dx
        w21 += fz * dy
        w22 += fz * dz
    virial[0, 0] = w00
    virial[0, 1] = w01
    virial[0, 2] = w02
    virial[1, 0] = w10
    virial[1, 1] = w11
    virial[1, 2] = w12
    virial[2, 0] = w20
    virial[2, 1] = w21
    virial[2, 2] = w22
    ngchunk = (n + GRAIN_CHUNK - 1) // GRAIN_CHUNK
    for c in prange(ngchunk):
        for g in range(c * GRAIN_CHUNK, min(n, (c + 1) * GRAIN_CHUNK)):
            f0 = 0.0
            f1 = 0.0
            f2 = 0.0
            kg = 0.0
            for q in range(ptr[g], ptr[g + 1]):
                k = idx[q]
                sg = sign[q]
                f0 += sg * work[k, 0]
                f1 += sg * work[k, 1]
                f2 += sg * work[k, 2]
                kg += work[k, 3]
            forces[g, 0] = f0
            forces[g, 1] = f1
            forces[g, 2] = f2
            stiffness[g] = kg
    return energy, int(contacts), fsum, bulk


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
        # h n as the FMA chain (numba's ``@`` is BLAS's dgemv, whose rounding depends on the CPU)
        dx = positions[j, 0] - positions[i, 0] + _row_dot(cell, 0, pair_shift, k)
        dy = positions[j, 1] - positions[i, 1] + _row_dot(cell, 1, pair_shift, k)
        dz = positions[j, 2] - positions[i, 2] + _row_dot(cell, 2, pair_shift, k)
        sig = 0.5 * (diameters[i] + diameters[j])
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        if r >= sig:
            continue
        mask[k] = True
        _, fmag, _ = law(r, sig, params)
        if r > 0.0:
            force[k, 0] = fmag * dx / r
            force[k, 1] = fmag * dy / r
            force[k, 2] = fmag * dz / r
        branch[k, 0] = dx
        branch[k, 1] = dy
        branch[k, 2] = dz
        depth[k] = sig - r
    return mask, force, branch, depth
