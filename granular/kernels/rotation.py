"""Quaternion and rotation-vector helpers (numba, float64).

Conventions: quaternions are ``(w, x, y, z)``, unit, body → lab, so that a
body-frame vector ``b`` maps to ``R(q) b`` in the lab frame.  A rotation
vector ``ω`` (radians, lab frame) acts on the left: ``q(ω) = exp(ω) ⊗ q_ref``.
"""
from __future__ import annotations

import numpy as np

from .._fixedmath import cos as fcos, sin as fsin   # the same bits on every machine (not libm's)
from .._numba import jit


@jit(inline=True)
def quat_to_matrix(q):
    """Rotation matrix (3, 3) of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


@jit
def quats_to_matrices(q):
    """Rotation matrices (N, 3, 3) of quaternions (N, 4)."""
    n = q.shape[0]
    out = np.empty((n, 3, 3))
    for k in range(n):
        out[k] = quat_to_matrix(q[k])
    return out


@jit
def compose_rotvec(omega, q_ref):
    """Quaternions ``exp(ω_k) ⊗ q_ref_k``; ``omega`` (N, 3), ``q_ref`` (N, 4)."""
    n = omega.shape[0]
    out = np.empty((n, 4))
    for k in range(n):
        ox, oy, oz = omega[k, 0], omega[k, 1], omega[k, 2]
        th = np.sqrt(ox * ox + oy * oy + oz * oz)
        if th < 1e-8:
            c = 1.0 - th * th / 8.0
            s = 0.5 - th * th / 48.0
        else:
            c = fcos(0.5 * th)
            s = fsin(0.5 * th) / th
        aw, ax, ay, az = c, s * ox, s * oy, s * oz
        bw, bx, by, bz = q_ref[k, 0], q_ref[k, 1], q_ref[k, 2], q_ref[k, 3]
        w = aw * bw - ax * bx - ay * by - az * bz
        x = aw * bx + ax * bw + ay * bz - az * by
        y = aw * by - ax * bz + ay * bw + az * bx
        z = aw * bz + ax * by - ay * bx + az * bw
        nrm = np.sqrt(w * w + x * x + y * y + z * z)
        out[k, 0] = w / nrm
        out[k, 1] = x / nrm
        out[k, 2] = y / nrm
        out[k, 3] = z / nrm
    return out


@jit
def rotvec_gradient(omega, grad_theta):
    """Chain rule through the exponential map.

    Given ``∂U/∂θ`` for a small extra lab-frame rotation ``θ`` applied on the
    left of ``exp(ω) q_ref``, return ``∂U/∂ω = J_l(ω)ᵀ ∂U/∂θ`` with the left
    Jacobian of SO(3), ``J_l = I + (1-cos θ)/θ² [ω]× + (θ - sin θ)/θ³ [ω]×²``.
    Both arrays have shape (N, 3).
    """
    n = omega.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        w0, w1, w2 = omega[k, 0], omega[k, 1], omega[k, 2]
        th2 = w0 * w0 + w1 * w1 + w2 * w2
        th = np.sqrt(th2)
        if th < 1e-5:
            a = 0.5 - th2 / 24.0
            b = 1.0 / 6.0 - th2 / 120.0
        else:
            a = (1.0 - fcos(th)) / th2
            b = (th - fsin(th)) / (th2 * th)
        g0, g1, g2 = grad_theta[k, 0], grad_theta[k, 1], grad_theta[k, 2]
        # J^T g = g - a (ω × g) + b ω × (ω × g)    ([ω]×ᵀ = -[ω]×)
        c0 = w1 * g2 - w2 * g1
        c1 = w2 * g0 - w0 * g2
        c2 = w0 * g1 - w1 * g0
        d0 = w1 * c2 - w2 * c1
        d1 = w2 * c0 - w0 * c2
        d2 = w0 * c1 - w1 * c0
        out[k, 0] = g0 - a * c0 + b * d0
        out[k, 1] = g1 - a * c1 + b * d1
        out[k, 2] = g2 - a * c2 + b * d2
    return out


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """NumPy version of :func:`quat_to_matrix` for (4,) or (N, 4) input."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


@jit
def sincos_quaternions(u1, u2, u3):
    """Shoemake's uniform unit quaternions from three uniform (n,) samples, ``w ≥ 0``.

    ``sin``/``cos`` are :mod:`granular._fixedmath`'s, not NumPy's SIMD versions (whose AVX-512
    implementations round differently from the AVX2 and SSE ones) nor libm's (whose FMA and
    non-FMA versions differ in about one argument in 1 500)."""
    n = u1.shape[0]
    q = np.empty((n, 4))
    two_pi = 2 * np.pi
    for k in range(n):
        r1 = np.sqrt(1 - u1[k])
        r2 = np.sqrt(u1[k])
        a = two_pi * u2[k]
        c = two_pi * u3[k]
        q[k, 0] = r2 * fcos(c)
        q[k, 1] = r1 * fsin(a)
        q[k, 2] = r1 * fcos(a)
        q[k, 3] = r2 * fsin(c)
        if q[k, 0] < 0:
            for j in range(4):
                q[k, j] = -q[k, j]
    return q


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed unit quaternions (Shoemake), shape (n, 4), w ≥ 0."""
    u1, u2, u3 = rng.random((3, n))
    return sincos_quaternions(u1, u2, u3)
