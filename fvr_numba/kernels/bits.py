"""Bit-level helpers: IEEE binary16 / binary32 decoding inside kernels.

Numba cannot compile float16 arrays on the CPU, so spectra are stored as ``uint16`` (or
``uint32`` for float32 storage) and decoded here, bit-exactly.  The lowest mantissa bit of each
stored value is the adaptive filter's *mark* (see ``fvr_numba.prepare``).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .._jit import JIT, njit


@intrinsic
def _u32_as_f32(typingctx, x):
    """Reinterpret the bits of a uint32 as a float32 (no conversion)."""
    if not isinstance(x, types.Integer):
        return None
    sig = types.float32(types.uint32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return sig, codegen


_TWO_POW_112 = 5.192296858534828e33  # 2**112, exact in float32


@njit(**JIT)
def f16_to_f32(h):
    """binary16 bits (as any unsigned int) -> float32 value.  Exact for normals and subnormals.

    Shifting the 15 magnitude bits into a binary32 and multiplying by 2**112 rebiases the
    exponent (15 -> 127) and normalises subnormals in one exact multiply.  Inf/NaN never occur in
    stored spectra.
    """
    u = types.uint32(h)
    bits = ((u & types.uint32(0x8000)) << types.uint32(16)) | ((u & types.uint32(0x7FFF)) << types.uint32(13))
    return _u32_as_f32(bits) * types.float32(_TWO_POW_112)


@njit(**JIT)
def f32_bits_to_f32(u):
    return _u32_as_f32(types.uint32(u))


@intrinsic
def _f16_hw(typingctx, x):
    """binary16 bits -> float32 through LLVM's ``half`` type (one vcvtph2ps with F16C)."""
    if not isinstance(x, types.Integer):
        return None
    sig = types.float32(x)

    def codegen(context, builder, signature, args):
        v = args[0]
        h = builder.trunc(v, ir.IntType(16)) if v.type.width > 16 else v
        return builder.fpext(builder.bitcast(h, ir.HalfType()), ir.FloatType())

    return sig, codegen
