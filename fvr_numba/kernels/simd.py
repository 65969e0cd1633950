"""Hand-written vector gathers for the slice kernel (LLVM IR through Numba intrinsics).

A large-filter sample touches W x W rows of W consecutive spectrum values along x (the storage
keeps x contiguous, see :mod:`fvr_numba.layout`).  Each row is read as one unaligned vector of
8 stored values (binary16 -> float32 with one ``vcvtph2ps`` on x86, or binary32), scaled by
its row weight and accumulated in vector registers; the x weights (zero beyond W) are applied
once at the end.  Lanes past W read finite neighbouring values with weight zero.  LLVM's own
vectorisers do not find this on their own (measured: 5x faster than the scalar loop).
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from ..layout import LANES  # the vector width: one definition

_F32 = ir.FloatType()
_I32 = ir.IntType(32)
_V8F = ir.VectorType(_F32, LANES)


def _is_f32_array(a):
    return isinstance(a, types.Array) and a.dtype == types.float32


def _is_i64_array(a):
    return isinstance(a, types.Array) and a.dtype == types.int64


def _load_row(builder, base_ptr, index, is16):
    """Vector of 8 float32 from the stored values at base_ptr[index : index + 8]."""
    if is16:
        v8i = ir.VectorType(ir.IntType(16), LANES)
        vp = builder.bitcast(builder.gep(base_ptr, [index]), v8i.as_pointer())
        hv = builder.load(vp, align=2)
        return builder.fpext(builder.bitcast(hv, ir.VectorType(ir.HalfType(), LANES)), _V8F)
    v8i = ir.VectorType(ir.IntType(32), LANES)
    vp = builder.bitcast(builder.gep(base_ptr, [index]), v8i.as_pointer())
    return builder.bitcast(builder.load(vp, align=4), _V8F)


def _splat(builder, x):
    v = builder.insert_element(ir.Constant(_V8F, ir.Undefined), x, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, ir.Constant(_V8F, ir.Undefined), ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES))


def _dot(builder, acc, wptr):
    wv = builder.load(builder.bitcast(wptr, _V8F.as_pointer()), align=4)
    prod = builder.fmul(acc, wv)
    s = builder.extract_element(prod, ir.Constant(_I32, 0))
    for lane in range(1, LANES):
        s = builder.fadd(s, builder.extract_element(prod, ir.Constant(_I32, lane)))
    return s


def _array_data(context, builder, ty, val):
    return context.make_array(ty)(context, builder, val).data


@intrinsic
def gather_rows(typingctx, spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8):
    """(A, B) = (sum_rows wz*wy * (H[rz+ry+bx : +8] . wx8), same over the mirrored rows with wxr8)."""
    if not (isinstance(spec, types.Array) and spec.dtype in (types.uint16, types.uint32)):
        return None
    if not all(_is_i64_array(a) for a in (rz, rzm, ry, rym)) or not all(_is_f32_array(a) for a in (wz, wy, wx8, wxr8)):
        return None
    is16 = spec.dtype == types.uint16
    sig = types.UniTuple(types.float32, 2)(spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)

    def codegen(context, builder, signature, args):
        t = signature.args
        d = [_array_data(context, builder, t[i], args[i]) if isinstance(t[i], types.Array) else args[i] for i in range(len(args))]
        sp, Wv, rz_p, rzm_p, ry_p, rym_p, bx_v, bxm_v, wz_p, wy_p, wx_p, wxr_p = d
        i64 = ir.IntType(64)
        Wc = builder.sext(Wv, i64) if Wv.type.width < 64 else Wv
        acc = cgutils.alloca_once_value(builder, ir.Constant(_V8F, [0.0] * LANES))
        accm = cgutils.alloca_once_value(builder, ir.Constant(_V8F, [0.0] * LANES))
        with cgutils.for_range(builder, Wc) as lz:
            tz = lz.index
            wzv = builder.load(builder.gep(wz_p, [tz]))
            z0 = builder.add(builder.load(builder.gep(rz_p, [tz])), bx_v)
            z0m = builder.add(builder.load(builder.gep(rzm_p, [tz])), bxm_v)
            with cgutils.for_range(builder, Wc) as ly:
                ty = ly.index
                s = _splat(builder, builder.fmul(wzv, builder.load(builder.gep(wy_p, [ty]))))
                p = builder.add(z0, builder.load(builder.gep(ry_p, [ty])))
                q = builder.add(z0m, builder.load(builder.gep(rym_p, [ty])))
                builder.store(builder.fadd(builder.load(acc), builder.fmul(_load_row(builder, sp, p, is16), s)), acc)
                builder.store(builder.fadd(builder.load(accm), builder.fmul(_load_row(builder, sp, q, is16), s)), accm)
        A = _dot(builder, builder.load(acc), wx_p)
        B = _dot(builder, builder.load(accm), wxr_p)
        return context.make_tuple(builder, signature.return_type, [A, B])

    return sig, codegen


@intrinsic
def gather_rows_d(typingctx, spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8):
    """As gather_rows, plus the directional derivative sums with weights v . grad phi:
    returns (A0, B0, A1, B1)."""
    if not (isinstance(spec, types.Array) and spec.dtype in (types.uint16, types.uint32)):
        return None
    if not all(_is_i64_array(a) for a in (rz, rzm, ry, rym)):
        return None
    if not all(_is_f32_array(a) for a in (wz, wy, dz, dy, wx8, wxr8, dx8, dxr8)):
        return None
    if not all(v == types.float32 for v in (vz, vy, vx)):
        return None
    is16 = spec.dtype == types.uint16
    sig = types.UniTuple(types.float32, 4)(spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8)

    def codegen(context, builder, signature, args):
        t = signature.args
        d = [_array_data(context, builder, t[i], args[i]) if isinstance(t[i], types.Array) else args[i] for i in range(len(args))]
        (sp, Wv, rz_p, rzm_p, ry_p, rym_p, bx_v, bxm_v, wz_p, wy_p, dz_p, dy_p, vz_v, vy_v, vx_v,
         wx_p, wxr_p, dx_p, dxr_p) = d
        i64 = ir.IntType(64)
        Wc = builder.sext(Wv, i64) if Wv.type.width < 64 else Wv
        zero = ir.Constant(_V8F, [0.0] * LANES)
        P = cgutils.alloca_once_value(builder, zero)
        Pm = cgutils.alloca_once_value(builder, zero)
        Q = cgutils.alloca_once_value(builder, zero)
        Qm = cgutils.alloca_once_value(builder, zero)
        with cgutils.for_range(builder, Wc) as lz:
            tz = lz.index
            wzv = builder.load(builder.gep(wz_p, [tz]))
            dzv = builder.load(builder.gep(dz_p, [tz]))
            z0 = builder.add(builder.load(builder.gep(rz_p, [tz])), bx_v)
            z0m = builder.add(builder.load(builder.gep(rzm_p, [tz])), bxm_v)
            with cgutils.for_range(builder, Wc) as ly:
                ty = ly.index
                wyv = builder.load(builder.gep(wy_p, [ty]))
                dyv = builder.load(builder.gep(dy_p, [ty]))
                w1 = _splat(builder, builder.fmul(wzv, wyv))
                w2 = _splat(builder, builder.fadd(builder.fmul(vz_v, builder.fmul(dzv, wyv)),
                                                  builder.fmul(vy_v, builder.fmul(wzv, dyv))))
                p = builder.add(z0, builder.load(builder.gep(ry_p, [ty])))
                q = builder.add(z0m, builder.load(builder.gep(rym_p, [ty])))
                h = _load_row(builder, sp, p, is16)
                hm = _load_row(builder, sp, q, is16)
                builder.store(builder.fadd(builder.load(P), builder.fmul(h, w1)), P)
                builder.store(builder.fadd(builder.load(Pm), builder.fmul(hm, w1)), Pm)
                builder.store(builder.fadd(builder.load(Q), builder.fmul(h, w2)), Q)
                builder.store(builder.fadd(builder.load(Qm), builder.fmul(hm, w2)), Qm)
        Pv, Pmv, Qv, Qmv = (builder.load(x) for x in (P, Pm, Q, Qm))
        A0 = _dot(builder, Pv, wx_p)
        B0 = _dot(builder, Pmv, wxr_p)
        A1 = builder.fadd(_dot(builder, Qv, wx_p), builder.fmul(vx_v, _dot(builder, Pv, dx_p)))
        B1 = builder.fadd(_dot(builder, Qmv, wxr_p), builder.fmul(vx_v, _dot(builder, Pmv, dxr_p)))
        return context.make_tuple(builder, signature.return_type, [A0, B0, A1, B1])

    return sig, codegen
