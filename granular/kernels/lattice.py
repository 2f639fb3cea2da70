"""Lattice ↔ Cartesian transforms of an (N, 3) array, fused into kernels.

``r = s hᵀ`` (positions from lattice coordinates) and ``−F h`` (the lattice
gradient ``∂H/∂s = −hᵀ F`` of each grain) were NumPy matrix products, i.e. BLAS
``dgemm`` calls.  With an FMA kernel (OpenBLAS on any x86-64 with FMA3, the
machines this project measures on) ``dgemm`` computes each entry of a product
with inner dimension 3 as the chain ``fma(a₂, b₂, fma(a₁, b₁, a₀·b₀))``.  The
helpers here compute exactly that chain with LLVM's ``fma`` intrinsic (IEEE
fused multiply-add, not a fastmath contraction), so the fused kernels return
the same bits as the NumPy products they replace on such machines, and a
deterministic result everywhere (verified in ``tests/test_fused.py`` against
NumPy to rounding; bit-equality where the local BLAS uses the same chain).
"""
from __future__ import annotations

from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from .._numba import jit


@intrinsic
def fma(typingctx, a, b, c):
    """``a·b + c`` rounded once (LLVM ``llvm.fma.f64``; exact IEEE semantics)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


@jit(inline=True)
def to_cartesian(s, h, out):
    """``out = s hᵀ`` (``out[k, a] = Σ_b h[a, b] s[k, b]``) as BLAS's FMA chain."""
    for k in range(s.shape[0]):
        s0 = s[k, 0]
        s1 = s[k, 1]
        s2 = s[k, 2]
        for a in range(3):
            out[k, a] = fma(s2, h[a, 2], fma(s1, h[a, 1], s0 * h[a, 0]))


@jit(inline=True)
def lattice_gradient(forces, h, out):
    """``out = −F h`` (``out[k, b] = −Σ_a F[k, a] h[a, b]``: ``∂H/∂s_k = −hᵀ F_k``) as BLAS's FMA chain."""
    for k in range(forces.shape[0]):
        f0 = forces[k, 0]
        f1 = forces[k, 1]
        f2 = forces[k, 2]
        for b in range(3):
            out[k, b] = -fma(f2, h[2, b], fma(f1, h[1, b], f0 * h[0, b]))
