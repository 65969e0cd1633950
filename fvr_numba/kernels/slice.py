"""The slice-extraction kernel: gridding interpolation of a stored Hartley spectrum on the
half-plane of an oblique slice, with depth cueing (H' = H * D), shading moments and the
adaptive small filter, producing the half (rfft) spectra of the output channels.

Storage: fftshifted Hartley values, x-rows with a periodic halo (:mod:`fvr_numba.layout`);
each large-filter sample gathers W x W rows of W values with the vector loads of
:mod:`fvr_numba.kernels.simd`, for the taps around s and, mirrored, around -s (the Hartley
pair H(k), H(-k) gives G(k) = (H(k) + H(-k))/2 - i (H(k) - H(-k))/2).
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import JIT, njit, parallel_for, readonly
from .bits import _f16_hw, f32_bits_to_f32
from .simd import LANES, gather_fast, gather_fast_d, gather_fast_d2, gather_rows, gather_rows_d

#: filter widths with an unrolled interior path (the presets use 3, 5 and 6); the kernel's
#: ``fast_w`` test below lists the same widths
FAST_WIDTHS = (3, 4, 5, 6)
#: the traversal tile (slice rows x half-row columns)
_TILE_J = 16
_TILE_A = 32


@njit(**JIT)
def _decode(x, is16):
    if is16:
        return _f16_hw(x)
    return f32_bits_to_f32(x)


@njit(**JIT)
def _wrap(i, N):
    if i >= N:
        return i - N
    if i < 0:
        return i + N
    return i


@njit(**JIT)
def _first_tap(g, W):
    return int(math.floor(g - 0.5 * W)) + 1


@njit(**JIT)
def _tabpos(g, k0, W, res):
    """Table row and fraction of the sub-cell position of g for the taps k0 .. k0 + W - 1."""
    x = (g - k0 - (0.5 * W - 1.0)) * res
    r = int(x)
    return r, np.float32(x - r)


@njit(**JIT)
def _weights(g, k0, W, n, res, tab, wt):
    """Weights phi(g - k) of the taps k = k0 .. k0 + W - 1 into wt[0:n] (n >= W; zero past W);
    returns (row, fraction) so that derivative weights can reuse the table position."""
    r, fr = _tabpos(g, k0, W, res)
    for t in range(n):
        lo = tab[r, t]
        wt[t] = lo + fr * (tab[r + 1, t] - lo)
    return r, fr


@njit(**JIT)
def _lerp_row(tab, r, fr, n, wt):
    for t in range(n):
        lo = tab[r, t]
        wt[t] = lo + fr * (tab[r + 1, t] - lo)


@njit(**JIT)
def _reverse(src, W, dst):
    for t in range(W):
        dst[W - 1 - t] = src[t]


@njit(**JIT)
def _inside(k0, W, c, N):
    """Taps k0 .. k0 + W - 1 and their mirrors -k lie inside [0, N) (fftshifted) without wrap."""
    i0 = k0 + c
    m0 = c - k0
    return i0 >= 0 and i0 + W <= N and m0 - W + 1 >= 0 and m0 < N


@njit(**JIT)
def _row_offsets(k0, W, N, c, mult, off, moff):
    """Flat offsets of the rows of taps k0..k0+W-1 (and of the mirrored taps -k) on one axis."""
    i0 = k0 + c
    m0 = c - k0
    if _inside(k0, W, c, N):  # no wrap: the common case
        for t in range(W):
            off[t] = (i0 + t) * mult
            moff[t] = (m0 - t) * mult
        return
    for t in range(W):
        off[t] = _wrap(i0 + t, N) * mult
        moff[t] = _wrap(m0 - t, N) * mult


@njit(**JIT)
def _fast(spec, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz):
    """gather_fast with the width as a literal (one unrolled body per width in FAST_WIDTHS)."""
    if W == 5:
        return gather_fast(spec, 5, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    if W == 3:
        return gather_fast(spec, 3, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    if W == 6:
        return gather_fast(spec, 6, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    return gather_fast(spec, 4, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)


@njit(**JIT)
def _fast_d(spec, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    if W == 5:
        return gather_fast_d(spec, 5, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 3:
        return gather_fast_d(spec, 3, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 6:
        return gather_fast_d(spec, 6, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    return gather_fast_d(spec, 4, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)


@njit(**JIT)
def _fast_d2(spec, spec2, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    if W == 5:
        return gather_fast_d2(spec, spec2, 5, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 3:
        return gather_fast_d2(spec, spec2, 3, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 6:
        return gather_fast_d2(spec, spec2, 6, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    return gather_fast_d2(spec, spec2, 4, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)


def _extract(
    spec,
    spec2,
    is16,
    has2,
    scale1,
    scale2,
    dims,
    rs,
    gu,
    gw,
    shift,
    ea,
    eb,
    tab,
    dtab,
    res,
    W,
    adaptive,
    thr,
    small_w,
    unrolled,
    c0,
    c1,
    vgrid,
    amb,
    cgrad,
    lu,
    lw,
    l0,
    vl,
    out,
):
    """Fill ``out[j, a, ch]`` (complex64) with the half spectra of the output channels.

    Sample (a, j): frequency index b = j (j < Ly - Ly//2) or j - Ly; position in grid cells
    g = a * gu + b * gw + shift (x, y, z order; ``shift`` moves the slice off the origin for
    the shifted-H depth cue); samples outside the Nyquist cube |g_axis| <= N_axis/2
    are zero.  ea[a] * eb[j] is the phase that places the pixel centres (and the half-voxel
    shift of even sizes) times the global scale.

    Per channel: amb*Fd + cgrad*Gd - 0.5*(i 2 pi (s.Lc) Fd - c1 (V.Lc) F), with
    Fd = c0 F + c1 (i / 2 pi) V.grad F (H' = H * D); s.Lc = a*lu + b*lw + l0, vl = V.Lc.

    ``small_w`` is the 1x1x1 filter's weight (the nearest voxel's value times small_w).
    ``unrolled`` selects the unrolled interior path (:func:`gather_fast`) for the widths in
    FAST_WIDTHS; samples whose taps touch the grid's faces always take the generic loops
    (False forces them everywhere: the tests compare the two).

    Returns counts per band of _TILE_J rows: (large-filter samples, small-filter samples, taps).
    """
    Ly = out.shape[0]
    counts = np.zeros(((Ly + _TILE_J - 1) // _TILE_J, 3), dtype=np.int64)
    parallel_for(
        _extract_tiles_d if c1 != 0.0 else _extract_tiles,
        counts.shape[0],
        readonly(spec),
        readonly(spec2),
        is16,
        has2,
        scale1,
        scale2,
        dims,
        rs,
        gu,
        gw,
        shift,
        ea,
        eb,
        tab,
        dtab,
        res,
        W,
        adaptive,
        thr,
        small_w,
        unrolled,
        c0,
        c1,
        vgrid,
        amb,
        cgrad,
        lu,
        lw,
        l0,
        vl,
        out,
        counts,
    )
    return counts


def _make_tiles(with_d: bool):
    """The tile kernel of :func:`_extract`, with the depth cue's derivative sums (``with_d``:
    for c1 != 0) or without them (plain, shaded and lit views).  ``with_d`` is a constant of the
    closure, so Numba prunes the other branches before typing: the plain kernel does not contain
    (nor compile) the derivative gathers, the depth-cued one not the plain gathers.  Numba's
    cache keys a closure by its cell values too, so each variant is cached apart."""

    def tiles(
        t0,
        t1,
        spec,
        spec2,
        is16,
        has2,
        scale1,
        scale2,
        dims,
        rs,
        gu,
        gw,
        shift,
        ea,
        eb,
        tab,
        dtab,
        res,
        W,
        adaptive,
        thr,
        small_w,
        unrolled,
        c0,
        c1,
        vgrid,
        amb,
        cgrad,
        lu,
        lw,
        l0,
        vl,
        out,
        counts,
    ):
        """Tiles t0 .. t1 (bands of _TILE_J rows) of :func:`_extract`, their counts into ``counts``."""
        Ly, Lh, nch = out.shape
        Nz, Ny, Nx = dims[0], dims[1], dims[2]
        cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
        hz, hy, hx = 0.5 * Nz, 0.5 * Ny, 0.5 * Nx
        zmul = Ny * rs
        two_pi = 2.0 * np.pi
        vx32, vy32, vz32 = np.float32(vgrid[0]), np.float32(vgrid[1]), np.float32(vgrid[2])
        fast_w = unrolled and (W == 3 or W == 4 or W == 5 or W == 6)  # FAST_WIDTHS
        # a plain projection: one channel, no cue, no moment, no |grad f| term
        grey = nch == 1 and not has2 and c1 == 0.0 and lu[0] == 0.0 and lw[0] == 0.0 and l0[0] == 0.0
        g_amb = amb[0] * 0.5 * scale1
        # traversal in tiles of _TILE_J rows x _TILE_A columns: the samples of a tile share most
        # of their spectrum rows, which then stay in L1/L2 (5 % faster than row by row, measured)
        for tj in range(t0, t1):
            rz = np.empty(W, np.int64)
            rzm = np.empty(W, np.int64)
            ry = np.empty(W, np.int64)
            rym = np.empty(W, np.int64)
            wz = np.zeros(LANES, np.float32)
            wy = np.zeros(LANES, np.float32)
            dz = np.zeros(LANES, np.float32)
            dy = np.zeros(LANES, np.float32)
            wx8 = np.zeros(LANES, np.float32)
            wxr8 = np.zeros(LANES, np.float32)
            dx8 = np.zeros(LANES, np.float32)
            dxr8 = np.zeros(LANES, np.float32)
            n_large = 0
            n_small = 0
            n_taps = 0
            for a0_ in range(0, Lh, _TILE_A):
                for j in range(tj * _TILE_J, min(Ly, (tj + 1) * _TILE_J)):
                    b = j if j < Ly - Ly // 2 else j - Ly
                    ebj = eb[j]
                    for a in range(a0_, min(Lh, a0_ + _TILE_A)):
                        gx = a * gu[0] + b * gw[0] + shift[0]
                        gy = a * gu[1] + b * gw[1] + shift[1]
                        gz = a * gu[2] + b * gw[2] + shift[2]
                        if abs(gx) > hx or abs(gy) > hy or abs(gz) > hz:
                            for ch in range(nch):
                                out[j, a, ch] = 0.0
                            continue
                        small = False
                        a0 = np.float32(0.0)
                        b0 = np.float32(0.0)
                        a1 = np.float32(0.0)
                        b1 = np.float32(0.0)
                        e0 = np.float32(0.0)
                        f0 = np.float32(0.0)
                        e1 = np.float32(0.0)
                        f1 = np.float32(0.0)
                        kx = _first_tap(gx, W)
                        ky = _first_tap(gy, W)
                        kz = _first_tap(gz, W)
                        interior = fast_w and _inside(ky, W, cy, Ny) and _inside(kz, W, cz, Nz)
                        p0 = 0
                        q0 = 0
                        if interior:
                            # flat offsets of the first row of taps and of the first mirrored row; x runs
                            # never wrap (halo), y and z do not near the origin
                            p0 = (kz + cz) * zmul + (ky + cy) * rs + _wrap(kx + cx, Nx)
                            q0 = (cz - kz) * zmul + (cy - ky) * rs + _wrap(cx - kx - W + 1, Nx)
                        if adaptive:
                            # the nearest voxel's pair H(k), H(-k): marked iff both low bits are set and
                            # its energy is below the threshold (the marking is conservative, section 4)
                            nx_ = int(math.floor(gx + 0.5))
                            ny_ = int(math.floor(gy + 0.5))
                            nz_ = int(math.floor(gz + 0.5))
                            if interior:
                                ox = nx_ - kx
                                oy = ny_ - ky
                                oz = nz_ - kz
                                p = p0 + oz * zmul + oy * rs + ox
                                pm = q0 - oz * zmul - oy * rs + (W - 1 - ox)
                            else:
                                nxi = _wrap(nx_ + cx, Nx)
                                nyi = _wrap(ny_ + cy, Ny)
                                nzi = _wrap(nz_ + cz, Nz)
                                p = nzi * zmul + nyi * rs + nxi
                                pm = (
                                    _wrap(2 * cz - nzi, Nz) * zmul
                                    + _wrap(2 * cy - nyi, Ny) * rs
                                    + _wrap(2 * cx - nxi, Nx)
                                )
                            hb = np.uint32(spec[p])
                            hbm = np.uint32(spec[pm])
                            if (hb & hbm & np.uint32(1)) == np.uint32(1):
                                va = _decode(hb, is16)
                                vb = _decode(hbm, is16)
                                if 0.5 * (np.float64(va) * va + np.float64(vb) * vb) <= thr:
                                    small = True
                                    a0 = va * small_w
                                    b0 = vb * small_w
                                    if has2:
                                        e0 = _decode(np.uint32(spec2[p]), is16) * small_w
                                        f0 = _decode(np.uint32(spec2[pm]), is16) * small_w
                                    n_small += 1
                                    n_taps += 2 if has2 else 1
                        if not small:
                            if interior:
                                rx_, fx_ = _tabpos(gx, kx, W, res)
                                ry_, fy_ = _tabpos(gy, ky, W, res)
                                rz_, fz_ = _tabpos(gz, kz, W, res)
                                if with_d and has2:
                                    a0, b0, a1, b1, e0, f0, e1, f1 = _fast_d2(
                                        spec,
                                        spec2,
                                        W,
                                        p0,
                                        q0,
                                        rs,
                                        zmul,
                                        tab,
                                        dtab,
                                        rx_,
                                        fx_,
                                        ry_,
                                        fy_,
                                        rz_,
                                        fz_,
                                        vz32,
                                        vy32,
                                        vx32,
                                    )
                                elif with_d:
                                    a0, b0, a1, b1 = _fast_d(
                                        spec,
                                        W,
                                        p0,
                                        q0,
                                        rs,
                                        zmul,
                                        tab,
                                        dtab,
                                        rx_,
                                        fx_,
                                        ry_,
                                        fy_,
                                        rz_,
                                        fz_,
                                        vz32,
                                        vy32,
                                        vx32,
                                    )
                                else:
                                    a0, b0 = _fast(spec, W, p0, q0, rs, zmul, tab, rx_, fx_, ry_, fy_, rz_, fz_)
                                    if has2:
                                        e0, f0 = _fast(spec2, W, p0, q0, rs, zmul, tab, rx_, fx_, ry_, fy_, rz_, fz_)
                            else:
                                rx_, fx_ = _weights(gx, kx, W, wx8.shape[0], res, tab, wx8)
                                ry_, fy_ = _weights(gy, ky, W, W, res, tab, wy)
                                rz_, fz_ = _weights(gz, kz, W, W, res, tab, wz)
                                _row_offsets(ky, W, Ny, cy, rs, ry, rym)
                                _row_offsets(kz, W, Nz, cz, zmul, rz, rzm)
                                bx = _wrap(kx + cx, Nx)
                                bxm = _wrap(cx - kx - W + 1, Nx)
                                _reverse(wx8, W, wxr8)
                                if with_d:
                                    _lerp_row(dtab, rx_, fx_, dx8.shape[0], dx8)
                                    _lerp_row(dtab, ry_, fy_, W, dy)
                                    _lerp_row(dtab, rz_, fz_, W, dz)
                                    _reverse(dx8, W, dxr8)
                                if with_d:
                                    a0, b0, a1, b1 = gather_rows_d(
                                        spec,
                                        W,
                                        rz,
                                        rzm,
                                        ry,
                                        rym,
                                        bx,
                                        bxm,
                                        wz,
                                        wy,
                                        dz,
                                        dy,
                                        vz32,
                                        vy32,
                                        vx32,
                                        wx8,
                                        wxr8,
                                        dx8,
                                        dxr8,
                                    )
                                    if has2:
                                        e0, f0, e1, f1 = gather_rows_d(
                                            spec2,
                                            W,
                                            rz,
                                            rzm,
                                            ry,
                                            rym,
                                            bx,
                                            bxm,
                                            wz,
                                            wy,
                                            dz,
                                            dy,
                                            vz32,
                                            vy32,
                                            vx32,
                                            wx8,
                                            wxr8,
                                            dx8,
                                            dxr8,
                                        )
                                else:
                                    a0, b0 = gather_rows(spec, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)
                                    if has2:
                                        e0, f0 = gather_rows(spec2, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)
                            n_large += 1
                            n_taps += W * W * W * (2 if has2 else 1)
                        # Hartley pair -> Fourier: G = (A + B)/2 - i (A - B)/2
                        if grey:
                            out[j, a, 0] = complex(g_amb * (np.float64(a0) + b0), g_amb * (np.float64(b0) - a0)) * (
                                ea[a] * ebj
                            )
                            continue
                        fr = 0.5 * (np.float64(a0) + b0) * scale1
                        fi = -0.5 * (np.float64(a0) - b0) * scale1
                        dr = 0.5 * (np.float64(a1) + b1) * scale1
                        di = -0.5 * (np.float64(a1) - b1) * scale1
                        k = c1 / two_pi
                        fdr = c0 * fr - k * di
                        fdi = c0 * fi + k * dr
                        gdr = 0.0
                        gdi = 0.0
                        if has2:
                            gr = 0.5 * (np.float64(e0) + f0) * scale2
                            gi = -0.5 * (np.float64(e0) - f0) * scale2
                            g2r = 0.5 * (np.float64(e1) + f1) * scale2
                            g2i = -0.5 * (np.float64(e1) - f1) * scale2
                            gdr = c0 * gr - k * g2i
                            gdi = c0 * gi + k * g2r
                        ph = ea[a] * ebj
                        for ch in range(nch):
                            sl = a * lu[ch] + b * lw[ch] + l0[ch]
                            mr = -two_pi * sl * fdi
                            mi = two_pi * sl * fdr
                            vr = amb[ch] * fdr + cgrad[ch] * gdr - 0.5 * (mr - c1 * vl[ch] * fr)
                            vi = amb[ch] * fdi + cgrad[ch] * gdi - 0.5 * (mi - c1 * vl[ch] * fi)
                            out[j, a, ch] = complex(vr, vi) * ph
            counts[tj, 0] = n_large
            counts[tj, 1] = n_small
            counts[tj, 2] = n_taps

    tiles.__name__ = tiles.__qualname__ = "_extract_tiles_d" if with_d else "_extract_tiles"
    return njit(**JIT)(tiles)


#: The plain, shaded and lit views' tile kernel (c1 == 0: no derivative sums).
_extract_tiles = _make_tiles(False)
#: The depth-cued views' tile kernel (c1 != 0), compiled when such a view first needs it.
_extract_tiles_d = _make_tiles(True)
