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
_I64 = ir.IntType(64)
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
    return builder.shuffle_vector(
        v, ir.Constant(_V8F, ir.Undefined), ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES)
    )


def _hsum(builder, v):
    s = builder.extract_element(v, ir.Constant(_I32, 0))
    for lane in range(1, LANES):
        s = builder.fadd(s, builder.extract_element(v, ir.Constant(_I32, lane)))
    return s


def _dot(builder, acc, wptr):
    wv = builder.load(builder.bitcast(wptr, _V8F.as_pointer()), align=4)
    return _hsum(builder, builder.fmul(acc, wv))


def _i64(builder, v):
    return builder.sext(v, _I64) if v.type.width < 64 else v


def _array_data(context, builder, ty, val):
    return context.make_array(ty)(context, builder, val).data


def _spec_args(context, builder, signature, args, at):
    """The arguments as LLVM values, the spectrum's first: its data pointer (from the array, or
    from ``base`` and ``addr`` when ``at``), then the rest (arrays as data pointers)."""
    t = signature.args
    h = 2 if at else 1
    sp = _at_ptr(context, builder, t[0], args[0], args[1]) if at else _array_data(context, builder, t[0], args[0])
    rest = [
        _array_data(context, builder, t[i], args[i]) if isinstance(t[i], types.Array) else args[i]
        for i in range(h, len(args))
    ]
    return [sp] + rest


def _at_ptr(context, builder, base_ty, base_val, addr):
    """The data pointer at address ``addr`` typed as ``base``'s elements."""
    ptr_ty = _array_data(context, builder, base_ty, base_val).type
    return builder.inttoptr(_i64(builder, addr), ptr_ty)


def _spec_ok(spec, addr):
    """A stored spectrum (uint16 / uint32 array), or with ``addr`` (an integer) its base."""
    if not (isinstance(spec, types.Array) and spec.dtype in (types.uint16, types.uint32)):
        return False
    return addr is None or isinstance(addr, types.Integer)


def _codegen_rows(at, is16):
    def codegen(context, builder, signature, args):
        d = _spec_args(context, builder, signature, args, at)
        sp, Wv, rz_p, rzm_p, ry_p, rym_p, bx_v, bxm_v, wz_p, wy_p, wx_p, wxr_p = d
        Wc = _i64(builder, Wv)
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

    return codegen


def _rows_ok(rz, rzm, ry, rym, wz, wy, wx8, wxr8):
    return all(_is_i64_array(a) for a in (rz, rzm, ry, rym)) and all(_is_f32_array(a) for a in (wz, wy, wx8, wxr8))


@intrinsic
def gather_rows(typingctx, spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8):
    """(A, B) = (sum_rows wz*wy * (H[rz+ry+bx : +8] . wx8), same over the mirrored rows with wxr8)."""
    if not _spec_ok(spec, None) or not _rows_ok(rz, rzm, ry, rym, wz, wy, wx8, wxr8):
        return None
    sig = types.UniTuple(types.float32, 2)(spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)
    return sig, _codegen_rows(False, spec.dtype == types.uint16)


@intrinsic
def gather_rows_at(typingctx, base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8):
    """:func:`gather_rows` on the spectrum at address ``addr`` (of ``base``'s dtype)."""
    if not _spec_ok(base, addr) or not _rows_ok(rz, rzm, ry, rym, wz, wy, wx8, wxr8):
        return None
    sig = types.UniTuple(types.float32, 2)(base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)
    return sig, _codegen_rows(True, base.dtype == types.uint16)


def _codegen_rows_d(at, is16):
    def codegen(context, builder, signature, args):
        d = _spec_args(context, builder, signature, args, at)
        (
            sp,
            Wv,
            rz_p,
            rzm_p,
            ry_p,
            rym_p,
            bx_v,
            bxm_v,
            wz_p,
            wy_p,
            dz_p,
            dy_p,
            vz_v,
            vy_v,
            vx_v,
            wx_p,
            wxr_p,
            dx_p,
            dxr_p,
        ) = d
        Wc = _i64(builder, Wv)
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
                w2 = _splat(
                    builder,
                    builder.fadd(
                        builder.fmul(vz_v, builder.fmul(dzv, wyv)), builder.fmul(vy_v, builder.fmul(wzv, dyv))
                    ),
                )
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

    return codegen


def _rows_d_ok(rz, rzm, ry, rym, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8):
    if not all(_is_i64_array(a) for a in (rz, rzm, ry, rym)):
        return False
    if not all(_is_f32_array(a) for a in (wz, wy, dz, dy, wx8, wxr8, dx8, dxr8)):
        return False
    return all(v == types.float32 for v in (vz, vy, vx))


@intrinsic
def gather_rows_d(typingctx, spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8):
    """As gather_rows, plus the directional derivative sums with weights v . grad phi:
    returns (A0, B0, A1, B1)."""
    if not _spec_ok(spec, None) or not _rows_d_ok(rz, rzm, ry, rym, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8):
        return None
    sig = types.UniTuple(types.float32, 4)(
        spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8
    )
    return sig, _codegen_rows_d(False, spec.dtype == types.uint16)


@intrinsic
def gather_rows_d_at(
    typingctx, base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8
):
    """:func:`gather_rows_d` on the spectrum at address ``addr`` (of ``base``'s dtype)."""
    if not _spec_ok(base, addr) or not _rows_d_ok(rz, rzm, ry, rym, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8):
        return None
    sig = types.UniTuple(types.float32, 4)(
        base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz, vy, vx, wx8, wxr8, dx8, dxr8
    )
    return sig, _codegen_rows_d(True, base.dtype == types.uint16)


# ---------------------------------------------------------------------------------------------
# Unrolled interior gathers (the fast path).  For a literal filter width W the W x W rows are
# emitted as straight-line code: the rows of a sample that does not touch the grid's Nyquist
# faces lie at p0 + tz * zmul + ty * rs (and, mirrored, q0 - tz * zmul - ty * rs), the weights
# of all three axes come from two table rows each by one vector lerp, and every z-row has its
# own accumulator (short dependency chains).  Measured 1.5x faster than the generic loops above
# on a 256^3 CT at 512^2 (bench/RESULTS.md).


def _vfma(builder, a, b, c):
    fnty = ir.FunctionType(_V8F, [_V8F, _V8F, _V8F])
    return builder.call(cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.v8f32"), [a, b, c])


def _lerp_vec(builder, tab_p, r, f):
    """The 8 weights tab[r] + f * (tab[r + 1] - tab[r]) of one axis (tab is (RES + 1, LANES))."""
    base = builder.gep(tab_p, [builder.mul(r, ir.Constant(_I64, LANES))])
    lo = builder.load(builder.bitcast(base, _V8F.as_pointer()), align=4)
    hi = builder.load(builder.bitcast(builder.gep(base, [ir.Constant(_I64, LANES)]), _V8F.as_pointer()), align=4)
    return _vfma(builder, _splat(builder, f), builder.fsub(hi, lo), lo)


def _reversed(builder, v, Wn):
    """Lanes W-1 .. 0 of v, then zeros: the x weights of the mirrored run."""
    zero = ir.Constant(_V8F, [0.0] * LANES)
    mask = [Wn - 1 - i if i < Wn else LANES for i in range(LANES)]
    return builder.shuffle_vector(v, zero, ir.Constant(ir.VectorType(_I32, LANES), mask))


def _lane(builder, v, i):
    return builder.extract_element(v, ir.Constant(_I32, i))


def _fast_rows(builder, sp, Wn, is16, p0, q0, rs, zm, wy, wz, dy=None, dz=None, vy=None, vz=None):
    """Accumulate the W x W rows around s and -s: returns (P, Pm) or, with derivative weights,
    (P, Pm, Q, Qm) where Q weights row (tz, ty) by vz dz[tz] wy[ty] + vy wz[tz] dy[ty]."""
    zero = ir.Constant(_V8F, [0.0] * LANES)
    wys = [_splat(builder, _lane(builder, wy, i)) for i in range(Wn)]
    dys = [_splat(builder, _lane(builder, dy, i)) for i in range(Wn)] if dy is not None else None
    P = Pm = Q = Qm = zero
    for tz in range(Wn):
        zoff = builder.mul(zm, ir.Constant(_I64, tz))
        pz, qz = builder.add(p0, zoff), builder.sub(q0, zoff)
        a = am = b = bm = zero
        for ty in range(Wn):
            yoff = builder.mul(rs, ir.Constant(_I64, ty))
            h = _load_row(builder, sp, builder.add(pz, yoff), is16)
            hm = _load_row(builder, sp, builder.sub(qz, yoff), is16)
            a = _vfma(builder, h, wys[ty], a)
            am = _vfma(builder, hm, wys[ty], am)
            if dys is not None:
                b = _vfma(builder, h, dys[ty], b)
                bm = _vfma(builder, hm, dys[ty], bm)
        wzs = _splat(builder, _lane(builder, wz, tz))
        P = _vfma(builder, a, wzs, P)
        Pm = _vfma(builder, am, wzs, Pm)
        if dys is not None:
            # d/dz of the z weight times the y-weighted row, plus the z weight times d/dy
            dzs = _splat(builder, builder.fmul(vz, _lane(builder, dz, tz)))
            wvy = _splat(builder, builder.fmul(vy, _lane(builder, wz, tz)))
            Q = _vfma(builder, b, wvy, _vfma(builder, a, dzs, Q))
            Qm = _vfma(builder, bm, wvy, _vfma(builder, am, dzs, Qm))
    return (P, Pm) if dys is None else (P, Pm, Q, Qm)


def _fast_args(context, builder, signature, args, at=False):
    """The arguments as LLVM values (arrays as data pointers, integers as i64); with ``at`` the
    first two (``base``, ``addr``) become one, the data pointer at ``addr``."""
    t = signature.args
    vals = [
        _array_data(context, builder, t[i], args[i])
        if isinstance(t[i], types.Array)
        else (_i64(builder, args[i]) if isinstance(t[i], types.Integer) else args[i])
        for i in range(len(args))
    ]
    if at:
        return [builder.inttoptr(vals[1], vals[0].type)] + vals[2:]
    return vals


def _fast_typing_ok(W, specs, tabs, floats=()):
    """Types the unrolled gathers accept: a literal width, uint16/uint32 spectra of one dtype,
    float32 weight tables, float32 scalars."""
    if not isinstance(W, types.IntegerLiteral) or not (1 <= W.literal_value <= LANES):
        return False
    if not all(isinstance(sp, types.Array) and sp.dtype in (types.uint16, types.uint32) for sp in specs):
        return False
    if len({sp.dtype for sp in specs}) != 1:
        return False
    return all(_is_f32_array(t) for t in tabs) and all(v == types.float32 for v in floats)


def _codegen_fast(Wn, is16, at):
    def codegen(context, builder, signature, args):
        a = _fast_args(context, builder, signature, args, at)
        sp, _, p0v, q0v, rsv, zmv, tab_p, rxv, fxv, ryv, fyv, rzv, fzv = a
        wx = _lerp_vec(builder, tab_p, rxv, fxv)
        wy = _lerp_vec(builder, tab_p, ryv, fyv)
        wz = _lerp_vec(builder, tab_p, rzv, fzv)
        P, Pm = _fast_rows(builder, sp, Wn, is16, p0v, q0v, rsv, zmv, wy, wz)
        A = _hsum(builder, builder.fmul(P, wx))
        B = _hsum(builder, builder.fmul(Pm, _reversed(builder, wx, Wn)))
        return context.make_tuple(builder, signature.return_type, [A, B])

    return codegen


@intrinsic
def gather_fast(typingctx, spec, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz):
    """(A, B): the large-filter Hartley sums around s and -s for an interior sample, W literal.
    (rx, fx) etc. are the table row and fraction of each axis; p0 / q0 the flat offsets of the
    first row of taps and of the first mirrored row."""
    if not _fast_typing_ok(W, (spec,), (tab,)):
        return None
    sig = types.UniTuple(types.float32, 2)(spec, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    return sig, _codegen_fast(int(W.literal_value), spec.dtype == types.uint16, False)


@intrinsic
def gather_fast_at(typingctx, base, addr, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz):
    """:func:`gather_fast` on the spectrum at address ``addr`` (of ``base``'s dtype)."""
    if not _spec_ok(base, addr) or not _fast_typing_ok(W, (base,), (tab,)):
        return None
    sig = types.UniTuple(types.float32, 2)(base, addr, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    return sig, _codegen_fast(int(W.literal_value), base.dtype == types.uint16, True)


def _codegen_d(nspec, Wn, is16, at=False):
    """Codegen of the depth-cued gathers over ``nspec`` spectra sharing layout and weights:
    per spectrum (A0, B0, A1, B1), the plain sums around s and -s and those with the
    directional derivative weights v . grad phi (``at``: one spectrum, at an address)."""

    def codegen(context, builder, signature, args):
        a = _fast_args(context, builder, signature, args, at)
        sps = a[:nspec]
        p0v, q0v, rsv, zmv, tab_p, dtab_p, rxv, fxv, ryv, fyv, rzv, fzv, vzv, vyv, vxv = a[nspec + 1 :]
        wx, wy, wz = (_lerp_vec(builder, tab_p, r, f) for r, f in ((rxv, fxv), (ryv, fyv), (rzv, fzv)))
        dx, dy, dz = (_lerp_vec(builder, dtab_p, r, f) for r, f in ((rxv, fxv), (ryv, fyv), (rzv, fzv)))
        wxr, dxr = _reversed(builder, wx, Wn), _reversed(builder, dx, Wn)
        outs = []
        for sp in sps:
            P, Pm, Q, Qm = _fast_rows(builder, sp, Wn, is16, p0v, q0v, rsv, zmv, wy, wz, dy, dz, vyv, vzv)
            outs += [
                _hsum(builder, builder.fmul(P, wx)),
                _hsum(builder, builder.fmul(Pm, wxr)),
                builder.fadd(
                    _hsum(builder, builder.fmul(Q, wx)), builder.fmul(vxv, _hsum(builder, builder.fmul(P, dx)))
                ),
                builder.fadd(
                    _hsum(builder, builder.fmul(Qm, wxr)), builder.fmul(vxv, _hsum(builder, builder.fmul(Pm, dxr)))
                ),
            ]
        return context.make_tuple(builder, signature.return_type, outs)

    return codegen


@intrinsic
def gather_fast_d(typingctx, spec, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    """As gather_fast, plus the sums with the directional derivative weights v . grad phi
    (the depth cue's H' = H * D): returns (A0, B0, A1, B1)."""
    if not _fast_typing_ok(W, (spec,), (tab, dtab), (vz, vy, vx)):
        return None
    sig = types.UniTuple(types.float32, 4)(spec, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    return sig, _codegen_d(1, int(W.literal_value), spec.dtype == types.uint16)


@intrinsic
def gather_fast_d2(typingctx, spec, spec2, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    """gather_fast_d on two spectra of the same layout at once (f and |grad f| of a shaded,
    depth-cued render), the weights computed once: returns (A0, B0, A1, B1, E0, F0, E1, F1)."""
    if not _fast_typing_ok(W, (spec, spec2), (tab, dtab), (vz, vy, vx)):
        return None
    sig = types.UniTuple(types.float32, 8)(
        spec, spec2, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx
    )
    return sig, _codegen_d(2, int(W.literal_value), spec.dtype == types.uint16)


@intrinsic
def gather_fast_d_at(typingctx, base, addr, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    """:func:`gather_fast_d` on the spectrum at address ``addr`` (of ``base``'s dtype)."""
    if not _spec_ok(base, addr) or not _fast_typing_ok(W, (base,), (tab, dtab), (vz, vy, vx)):
        return None
    sig = types.UniTuple(types.float32, 4)(
        base, addr, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx
    )
    return sig, _codegen_d(1, int(W.literal_value), base.dtype == types.uint16, True)


@intrinsic
def load_at(typingctx, base, addr, i):
    """The stored value (its bits, as uint32) at index ``i`` of the spectrum at address ``addr``
    (of ``base``'s dtype)."""
    if not _spec_ok(base, addr) or not isinstance(i, types.Integer):
        return None
    sig = types.uint32(base, addr, i)

    def codegen(context, builder, signature, args):
        sp = _at_ptr(context, builder, signature.args[0], args[0], args[1])
        v = builder.load(builder.gep(sp, [_i64(builder, args[2])]))
        return builder.zext(v, _I32) if v.type.width < 32 else v

    return sig, codegen


@intrinsic
def prefetch_rows_n(typingctx, base, addrs, n, W, p0, q0, rs, zmul, ly, lz):
    """Prefetch (into every cache level, for reading) the first value of rows of taps of an
    interior sample, and of its mirrored rows, in each of the n spectra at ``addrs`` (of
    ``base``'s dtype and layout; W literal): the rows (tz, ty) with ty == ly or tz == lz (-1:
    none on that axis), or all W x W rows when ly >= W."""
    if not _spec_ok(base, None) or not _is_i64_array(addrs) or not isinstance(W, types.IntegerLiteral):
        return None
    Wn = int(W.literal_value)
    sig = types.none(base, addrs, n, W, p0, q0, rs, zmul, ly, lz)

    def codegen(context, builder, signature, args):
        base_p, addrs_p, nv, _, p0v, q0v, rsv, zmv, lyv, lzv = _fast_args(context, builder, signature, args)
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, _I32, _I32, _I32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        flags = [ir.Constant(_I32, v) for v in (0, 3, 1)]  # read, keep in all levels, data
        full = builder.icmp_signed(">=", lyv, ir.Constant(_I64, Wn))
        with cgutils.for_range(builder, nv) as lp:
            sp = builder.inttoptr(builder.load(builder.gep(addrs_p, [lp.index])), base_p.type)
            for tz in range(Wn):
                zoff = builder.mul(zmv, ir.Constant(_I64, tz))
                pz, qz = builder.add(p0v, zoff), builder.sub(q0v, zoff)
                on_z = builder.or_(full, builder.icmp_signed("==", lzv, ir.Constant(_I64, tz)))
                for ty in range(Wn):
                    on = builder.or_(on_z, builder.icmp_signed("==", lyv, ir.Constant(_I64, ty)))
                    with builder.if_then(on):
                        yoff = builder.mul(rsv, ir.Constant(_I64, ty))
                        for idx in (builder.add(pz, yoff), builder.sub(qz, yoff)):
                            builder.call(fn, [builder.bitcast(builder.gep(sp, [idx]), i8p)] + flags)
        return context.get_dummy_value()

    return sig, codegen
