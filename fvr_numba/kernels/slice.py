"""The slice-extraction kernel: gridding interpolation of a stored Hartley spectrum on the
half-plane of an oblique slice, with depth cueing (H' = H * D), shading moments and the
adaptive small filter, producing the half (rfft) spectra of the output channels.

Memory layout: the fftshifted Hartley spectrum is stored in 4x4x4 bricks (see
``fvr_numba.layout``), so the flat index of voxel (iz, iy, ix) is the sum of three per-axis
offsets ``oz[iz] + oy[iy] + ox[ix]``; a w^3 tap window touches at most 8 bricks and
neighbouring samples share them, which keeps the taps in cache.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .._jit import JIT, PJIT, njit, prange
from .bits import _f16_hw, f32_bits_to_f32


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
def _axis_taps(g, N, c, W, res, tab, dtab, otab, off, moff, wt, dwt):
    """Tap offsets (and those of the mirrored taps -k), weights and weight derivatives of one
    axis for a sample at g grid cells (k = 0 sits at index ``c`` of the fftshifted axis)."""
    k0 = math.floor(g - 0.5 * W) + 1
    for t in range(W):
        k = k0 + t
        x = (g - k + 0.5 * W) * res
        i = int(x)
        fr = np.float32(x - i)
        wt[t] = tab[i] + fr * (tab[i + 1] - tab[i])
        dwt[t] = dtab[i] + fr * (dtab[i + 1] - dtab[i])
        off[t] = otab[_wrap(k + c, N)]
        moff[t] = otab[_wrap(c - k, N)]


@njit(**JIT)
def _gather(spec, is16, Wl, oz, ozm, oy, oym, ox, oxm, wz, wy, wx):
    """(sum phi H(k), sum phi H(-k)) over the W^3 window (W a compile-time literal, so the
    loops are unrolled)."""
    W = numba.literally(Wl)
    a0 = np.float32(0.0)
    b0 = np.float32(0.0)
    for tz in range(W):
        for ty in range(W):
            base = oz[tz] + oy[ty]
            basem = ozm[tz] + oym[ty]
            wzy = wz[tz] * wy[ty]
            for tx in range(W):
                ww = wzy * wx[tx]
                a0 += ww * _decode(spec[base + ox[tx]], is16)
                b0 += ww * _decode(spec[basem + oxm[tx]], is16)
    return a0, b0


@njit(**JIT)
def _gather_d(spec, is16, Wl, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc):
    """As _gather, plus the directional-derivative sums with weights v . grad phi."""
    W = numba.literally(Wl)
    a0 = np.float32(0.0)
    b0 = np.float32(0.0)
    a1 = np.float32(0.0)
    b1 = np.float32(0.0)
    for tz in range(W):
        for ty in range(W):
            base = oz[tz] + oy[ty]
            basem = ozm[tz] + oym[ty]
            wzy = wz[tz] * wy[ty]
            dzy = vz * dz[tz] * wy[ty] + vy * wz[tz] * dy[ty]
            for tx in range(W):
                hk = _decode(spec[base + ox[tx]], is16)
                hm = _decode(spec[basem + oxm[tx]], is16)
                ww = wzy * wx[tx]
                dw = dzy * wx[tx] + vx * wzy * dx[tx]
                a0 += ww * hk
                b0 += ww * hm
                a1 += dw * hk
                b1 += dw * hm
    acc[0] = a0
    acc[1] = b0
    acc[2] = a1
    acc[3] = b1


@njit(**JIT)
def _gather_any(spec, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx):
    """Dispatch to a literal-width _gather (the widths the presets use)."""
    if W == 3:
        return _gather(spec, is16, 3, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
    if W == 4:
        return _gather(spec, is16, 4, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
    if W == 5:
        return _gather(spec, is16, 5, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
    if W == 6:
        return _gather(spec, is16, 6, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
    if W == 7:
        return _gather(spec, is16, 7, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
    return _gather(spec, is16, 8, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)


@njit(**JIT)
def _gather_d_any(spec, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc):
    if W == 3:
        _gather_d(spec, is16, 3, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)
    elif W == 4:
        _gather_d(spec, is16, 4, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)
    elif W == 5:
        _gather_d(spec, is16, 5, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)
    elif W == 6:
        _gather_d(spec, is16, 6, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)
    elif W == 7:
        _gather_d(spec, is16, 7, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)
    else:
        _gather_d(spec, is16, 8, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx, vz, vy, vx, acc)


@njit(**PJIT)
def _extract(
    spec, spec2, is16, has2, scale1, scale2, dims,
    otz, oty, otx,
    gu, gw, ea, eb,
    tab, dtab, res, w, adaptive, thr,
    c0, c1, vgrid,
    amb, cgrad, lu, lw, vl,
    out,
):
    """Fill ``out[ch, j, a]`` (complex64) with the half spectra of the output channels.

    Sample (a, j): frequency index b = j (j < Ly - Ly//2) or j - Ly; position in grid cells
    g = a * gu + b * gw (x, y, z order); samples outside the Nyquist cube |g_axis| <= N_axis/2
    are zero.  ea[a] * eb[j] is the phase that places the pixel centres (and the half-voxel
    shift of even sizes) times the global scale.

    Per channel: amb*Fd + cgrad*Gd - 0.5*(i 2 pi (s.Lc) Fd - c1 (V.Lc) F), with
    Fd = c0 F + c1 (i / 2 pi) V.grad F (H' = H * D); s.Lc = a*lu + b*lw, vl = V.Lc.

    Returns per-row counts: (large-filter samples, small-filter samples, taps).
    """
    W = w
    nch, Ly, Lh = out.shape
    Nz, Ny, Nx = dims[0], dims[1], dims[2]
    cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
    hz, hy, hx = 0.5 * Nz, 0.5 * Ny, 0.5 * Nx
    want_d = c1 != 0.0
    counts = np.zeros((Ly, 3), dtype=np.int64)
    two_pi = 2.0 * np.pi
    vx32, vy32, vz32 = np.float32(vgrid[0]), np.float32(vgrid[1]), np.float32(vgrid[2])
    for j in prange(Ly):
        b = j if j < Ly - Ly // 2 else j - Ly
        oz = np.empty(W, np.int64)
        ozm = np.empty(W, np.int64)
        oy = np.empty(W, np.int64)
        oym = np.empty(W, np.int64)
        ox = np.empty(W, np.int64)
        oxm = np.empty(W, np.int64)
        wz = np.empty(W, np.float32)
        wy = np.empty(W, np.float32)
        wx = np.empty(W, np.float32)
        dz = np.empty(W, np.float32)
        dy = np.empty(W, np.float32)
        dx = np.empty(W, np.float32)
        acc = np.zeros(4, np.float32)
        acc2 = np.zeros(4, np.float32)
        n_large = 0
        n_small = 0
        n_taps = 0
        for a in range(Lh):
            gx = a * gu[0] + b * gw[0]
            gy = a * gu[1] + b * gw[1]
            gz = a * gu[2] + b * gw[2]
            if abs(gx) > hx or abs(gy) > hy or abs(gz) > hz:
                for ch in range(nch):
                    out[ch, j, a] = 0.0
                continue
            small = False
            if adaptive:
                nxi = _wrap(int(math.floor(gx + 0.5)) + cx, Nx)
                nyi = _wrap(int(math.floor(gy + 0.5)) + cy, Ny)
                nzi = _wrap(int(math.floor(gz + 0.5)) + cz, Nz)
                p = otz[nzi] + oty[nyi] + otx[nxi]
                pm = otz[_wrap(2 * cz - nzi, Nz)] + oty[_wrap(2 * cy - nyi, Ny)] + otx[_wrap(2 * cx - nxi, Nx)]
                hb = np.uint32(spec[p])
                hbm = np.uint32(spec[pm])
                if (hb & hbm & np.uint32(1)) == np.uint32(1):
                    va = _decode(hb, is16)
                    vb = _decode(hbm, is16)
                    if 0.5 * (np.float64(va) * va + np.float64(vb) * vb) <= thr:
                        small = True
                        acc[0] = va
                        acc[1] = vb
                        acc[2] = 0.0
                        acc[3] = 0.0
                        if has2:
                            acc2[0] = _decode(spec2[p], is16)
                            acc2[1] = _decode(spec2[pm], is16)
                            acc2[2] = 0.0
                            acc2[3] = 0.0
                        n_small += 1
                        n_taps += 2 if has2 else 1
            if not small:
                _axis_taps(gx, Nx, cx, W, res, tab, dtab, otx, ox, oxm, wx, dx)
                _axis_taps(gy, Ny, cy, W, res, tab, dtab, oty, oy, oym, wy, dy)
                _axis_taps(gz, Nz, cz, W, res, tab, dtab, otz, oz, ozm, wz, dz)
                if want_d:
                    _gather_d_any(spec, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx,
                              vz32, vy32, vx32, acc)
                    if has2:
                        _gather_d_any(spec2, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx, dz, dy, dx,
                                  vz32, vy32, vx32, acc2)
                else:
                    acc[0], acc[1] = _gather_any(spec, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
                    acc[2] = 0.0
                    acc[3] = 0.0
                    if has2:
                        acc2[0], acc2[1] = _gather_any(spec2, is16, W, oz, ozm, oy, oym, ox, oxm, wz, wy, wx)
                        acc2[2] = 0.0
                        acc2[3] = 0.0
                n_large += 1
                n_taps += W * W * W * (2 if has2 else 1)
            # Hartley pair -> Fourier: G = (A + B)/2 - i (A - B)/2
            fr = 0.5 * (np.float64(acc[0]) + acc[1]) * scale1
            fi = -0.5 * (np.float64(acc[0]) - acc[1]) * scale1
            dr = 0.5 * (np.float64(acc[2]) + acc[3]) * scale1
            di = -0.5 * (np.float64(acc[2]) - acc[3]) * scale1
            k = c1 / two_pi
            fdr = c0 * fr - k * di
            fdi = c0 * fi + k * dr
            if has2:
                gr = 0.5 * (np.float64(acc2[0]) + acc2[1]) * scale2
                gi = -0.5 * (np.float64(acc2[0]) - acc2[1]) * scale2
                g2r = 0.5 * (np.float64(acc2[2]) + acc2[3]) * scale2
                g2i = -0.5 * (np.float64(acc2[2]) - acc2[3]) * scale2
                gdr = c0 * gr - k * g2i
                gdi = c0 * gi + k * g2r
            else:
                gdr = 0.0
                gdi = 0.0
            ph = ea[a] * eb[j]
            for ch in range(nch):
                sl = a * lu[ch] + b * lw[ch]
                mr = -two_pi * sl * fdi
                mi = two_pi * sl * fdr
                vr = amb[ch] * fdr + cgrad[ch] * gdr - 0.5 * (mr - c1 * vl[ch] * fr)
                vi = amb[ch] * fdi + cgrad[ch] * gdi - 0.5 * (mi - c1 * vl[ch] * fi)
                out[ch, j, a] = complex(vr, vi) * ph
        counts[j, 0] = n_large
        counts[j, 1] = n_small
        counts[j, 2] = n_taps
    return counts
