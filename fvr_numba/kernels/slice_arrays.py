"""The slice kernel of channel views: the slices of several stored arrays of one spectrum (D and
its stored channels, :mod:`fvr_numba.channel_render`) in one traversal of the slice, combined
sample by sample into the output channels.

Per sample the traversal's work (its position, bounds, first taps, interior test, table
positions and the generic path's weights and row offsets) is done once for all arrays; each
array then takes its small filter (where it carries adaptive marks and its nearest voxel is
marked, as :mod:`fvr_numba.kernels.slice` decides it) or its large-filter gather, and the
Fourier value of its slice, times the array's coefficient in each output, is summed into the
outputs.  The arrays are passed as an int64 array of their data addresses with one of them as
``base`` (a typed array of their dtype): one compiled signature for any number of arrays.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import JIT, njit, parallel_for, readonly
from .simd import LANES, gather_fast_at, gather_fast_d_at, gather_rows_at, gather_rows_d_at, load_at, prefetch_rows_n
from .slice import (
    _TILE_A,
    _TILE_J,
    _decode,
    _first_tap,
    _inside,
    _lerp_row,
    _reverse,
    _row_offsets,
    _tabpos,
    _weights,
    _wrap,
)

#: prefetch the next row's leading rows of taps at every this many columns (1, 2, 3, 4 measured:
#: 3 and 4 best, 1 costs more than it saves on views whose rows the caches already hold)
_PREFETCH_EVERY = 3


@njit(**JIT)
def _fast_at(base, addr, W, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz):
    """gather_fast_at with the width as a literal (the widths of slice.FAST_WIDTHS)."""
    if W == 5:
        return gather_fast_at(base, addr, 5, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    if W == 3:
        return gather_fast_at(base, addr, 3, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    if W == 6:
        return gather_fast_at(base, addr, 6, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)
    return gather_fast_at(base, addr, 4, p0, q0, rs, zmul, tab, rx, fx, ry, fy, rz, fz)


@njit(**JIT)
def _fast_d_at(base, addr, W, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx):
    if W == 5:
        return gather_fast_d_at(base, addr, 5, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 3:
        return gather_fast_d_at(base, addr, 3, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    if W == 6:
        return gather_fast_d_at(base, addr, 6, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)
    return gather_fast_d_at(base, addr, 4, p0, q0, rs, zmul, tab, dtab, rx, fx, ry, fy, rz, fz, vz, vy, vx)


@njit(**JIT)
def _prefetch(base, addrs, n, W, p0, q0, rs, zmul, ly, lz):
    if W == 5:
        prefetch_rows_n(base, addrs, n, 5, p0, q0, rs, zmul, ly, lz)
    elif W == 3:
        prefetch_rows_n(base, addrs, n, 3, p0, q0, rs, zmul, ly, lz)
    elif W == 6:
        prefetch_rows_n(base, addrs, n, 6, p0, q0, rs, zmul, ly, lz)
    else:
        prefetch_rows_n(base, addrs, n, 4, p0, q0, rs, zmul, ly, lz)


def _extract_arrays(
    base,
    addrs,
    marked,
    cs,
    is16,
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
    thr,
    small_w,
    unrolled,
    c0,
    c1,
    vgrid,
    add,
    out,
):
    """Fill (or, with ``add``, add to) ``out[j, a, ch]`` (complex64) the half spectra of the
    outputs ch = sum_k cs[ch, k] * slice_k of the n arrays k at ``addrs`` (int64 data addresses
    of flat arrays of ``base``'s dtype and layout, kept alive by the caller; ``cs`` (nout, n)
    float64, the outputs' coefficients times the arrays' decoding scales).

    The sample positions, phases and depth cue are those of
    :func:`fvr_numba.kernels.slice._extract`: slice_k = c0 F_k + c1 (i / 2 pi) V.grad F_k, F_k
    the array's interpolated Fourier value.  Array k takes its small filter where ``marked[k]``
    (it carries adaptive marks), its nearest voxel's pair is marked and that pair's decoded
    energy is <= thr[k]; elsewhere the large filter.  The outputs being linear in each array's
    Hartley sums (A, B) = (sum at s, sum at -s), those are summed with the coefficients first
    and turned into Fourier values once per output.

    Returns counts per band of _TILE_J rows: (large-filter samples, small-filter samples,
    taps), a sample counted once per array.
    """
    Ly = out.shape[0]
    counts = np.zeros(((Ly + _TILE_J - 1) // _TILE_J, 3), dtype=np.int64)
    parallel_for(
        _arrays_tiles,
        counts.shape[0],
        readonly(base),
        addrs,
        marked,
        cs,
        is16,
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
        thr,
        small_w,
        unrolled,
        c0,
        c1,
        vgrid,
        add,
        out,
        counts,
    )
    return counts


@njit(**JIT)
def _arrays_tiles(
    t0,
    t1,
    base,
    addrs,
    marked,
    cs,
    is16,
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
    thr,
    small_w,
    unrolled,
    c0,
    c1,
    vgrid,
    add,
    out,
    counts,
):
    """Tiles t0 .. t1 (bands of _TILE_J rows) of :func:`_extract_arrays`, counts into ``counts``."""
    Ly, Lh, nout = out.shape
    n = addrs.shape[0]
    Nz, Ny, Nx = dims[0], dims[1], dims[2]
    cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
    hz, hy, hx = 0.5 * Nz, 0.5 * Ny, 0.5 * Nx
    zmul = Ny * rs
    want_d = c1 != 0.0
    k_d = c1 / (2.0 * np.pi)
    vx32, vy32, vz32 = np.float32(vgrid[0]), np.float32(vgrid[1]), np.float32(vgrid[2])
    fast_w = unrolled and (W == 3 or W == 4 or W == 5 or W == 6)  # slice.FAST_WIDTHS
    any_marks = False
    for k in range(n):
        any_marks = any_marks or marked[k]
    one = nout == 1
    # the rows that a sample of a tile's next row reads and this row's sample of its column does
    # not: those of its last (or first) taps along y and along z, as the slice's w axis runs
    lead_y = (W - 1 if gw[1] > 0 else 0) if abs(gw[1]) > 0.05 else -1
    lead_z = (W - 1 if gw[2] > 0 else 0) if abs(gw[2]) > 0.05 else -1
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
    acc = np.zeros((nout, 4), np.float64)  # per output: sum_k cs[ch, k] (A0, B0, A1, B1)_k
    for tj in range(t0, t1):
        n_large = 0
        n_small = 0
        j1 = min(Ly, (tj + 1) * _TILE_J)
        for a0_ in range(0, Lh, _TILE_A):
            for j in range(tj * _TILE_J, j1):
                b = j if j < Ly - Ly // 2 else j - Ly
                b_next = b + 1 if j + 1 < j1 and j + 1 != Ly - Ly // 2 else b
                j0 = tj * _TILE_J
                b_first = j0 if j0 < Ly - Ly // 2 else j0 - Ly
                ebj = eb[j]
                for a in range(a0_, min(Lh, a0_ + _TILE_A)):
                    if fast_w and (a % _PREFETCH_EVERY == 0 or b_next == b):
                        # prefetch the rows a later sample reads, in every array (the gathers are
                        # otherwise bound by the memory's latency): on the tile's next row, the
                        # sample of this column, its leading rows (the others it shares with this
                        # one; every _PREFETCH_EVERY columns: neighbours share most of them); on
                        # the tile's last row, the sample of the next tile's first row, all rows
                        pa, pb, ply, plz = a, b_next, lead_y, lead_z
                        if b_next == b:
                            pa, pb, ply, plz = a + _TILE_A, b_first, W, W
                        if pa < Lh:
                            hx_ = pa * gu[0] + pb * gw[0] + shift[0]
                            hy_ = pa * gu[1] + pb * gw[1] + shift[1]
                            hz_ = pa * gu[2] + pb * gw[2] + shift[2]
                            if abs(hx_) <= hx and abs(hy_) <= hy and abs(hz_) <= hz:
                                qx = _first_tap(hx_, W)
                                qy = _first_tap(hy_, W)
                                qz = _first_tap(hz_, W)
                                if _inside(qy, W, cy, Ny) and _inside(qz, W, cz, Nz):
                                    pp = (qz + cz) * zmul + (qy + cy) * rs + _wrap(qx + cx, Nx)
                                    qq = (cz - qz) * zmul + (cy - qy) * rs + _wrap(cx - qx - W + 1, Nx)
                                    _prefetch(base, addrs, n, W, pp, qq, rs, zmul, ply, plz)
                    gx = a * gu[0] + b * gw[0] + shift[0]
                    gy = a * gu[1] + b * gw[1] + shift[1]
                    gz = a * gu[2] + b * gw[2] + shift[2]
                    if abs(gx) > hx or abs(gy) > hy or abs(gz) > hz:
                        if not add:
                            for ch in range(nout):
                                out[j, a, ch] = 0.0
                        continue
                    kx = _first_tap(gx, W)
                    ky = _first_tap(gy, W)
                    kz = _first_tap(gz, W)
                    interior = fast_w and _inside(ky, W, cy, Ny) and _inside(kz, W, cz, Nz)
                    p0 = 0
                    q0 = 0
                    if interior:
                        p0 = (kz + cz) * zmul + (ky + cy) * rs + _wrap(kx + cx, Nx)
                        q0 = (cz - kz) * zmul + (cy - ky) * rs + _wrap(cx - kx - W + 1, Nx)
                    p = 0
                    pm = 0
                    if any_marks:  # the nearest voxel's pair H(k), H(-k), tested as slice._extract does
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
                            pm = _wrap(2 * cz - nzi, Nz) * zmul + _wrap(2 * cy - nyi, Ny) * rs + _wrap(2 * cx - nxi, Nx)
                    have_w = False  # the large filter's table positions (and generic weights) taken
                    rx_, fx_, ry_, fy_, rz_, fz_ = 0, np.float32(0.0), 0, np.float32(0.0), 0, np.float32(0.0)
                    sA = 0.0
                    sB = 0.0
                    sA1 = 0.0
                    sB1 = 0.0
                    if not one:
                        acc[:, :] = 0.0
                    for k in range(n):
                        addr = addrs[k]
                        a0 = np.float32(0.0)
                        b0 = np.float32(0.0)
                        a1 = np.float32(0.0)
                        b1 = np.float32(0.0)
                        small = False
                        if marked[k]:
                            hb = load_at(base, addr, p)
                            hbm = load_at(base, addr, pm)
                            if (hb & hbm & np.uint32(1)) == np.uint32(1):
                                va = _decode(hb, is16)
                                vb = _decode(hbm, is16)
                                if 0.5 * (np.float64(va) * va + np.float64(vb) * vb) <= thr[k]:
                                    small = True
                                    a0 = va * small_w
                                    b0 = vb * small_w
                                    n_small += 1
                        if not small:
                            n_large += 1
                            if not have_w:
                                have_w = True
                                if interior:
                                    rx_, fx_ = _tabpos(gx, kx, W, res)
                                    ry_, fy_ = _tabpos(gy, ky, W, res)
                                    rz_, fz_ = _tabpos(gz, kz, W, res)
                                else:
                                    rx_, fx_ = _weights(gx, kx, W, wx8.shape[0], res, tab, wx8)
                                    ry_, fy_ = _weights(gy, ky, W, W, res, tab, wy)
                                    rz_, fz_ = _weights(gz, kz, W, W, res, tab, wz)
                                    _row_offsets(ky, W, Ny, cy, rs, ry, rym)
                                    _row_offsets(kz, W, Nz, cz, zmul, rz, rzm)
                                    _reverse(wx8, W, wxr8)
                                    if want_d:
                                        _lerp_row(dtab, rx_, fx_, dx8.shape[0], dx8)
                                        _lerp_row(dtab, ry_, fy_, W, dy)
                                        _lerp_row(dtab, rz_, fz_, W, dz)
                                        _reverse(dx8, W, dxr8)
                            if interior:
                                if want_d:
                                    a0, b0, a1, b1 = _fast_d_at(
                                        base, addr, W, p0, q0, rs, zmul, tab, dtab, rx_, fx_, ry_, fy_, rz_, fz_,
                                        vz32, vy32, vx32,
                                    )  # fmt: skip
                                else:
                                    a0, b0 = _fast_at(
                                        base, addr, W, p0, q0, rs, zmul, tab, rx_, fx_, ry_, fy_, rz_, fz_
                                    )
                            else:
                                bx = _wrap(kx + cx, Nx)
                                bxm = _wrap(cx - kx - W + 1, Nx)
                                if want_d:
                                    a0, b0, a1, b1 = gather_rows_d_at(
                                        base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, dz, dy, vz32, vy32, vx32,
                                        wx8, wxr8, dx8, dxr8,
                                    )  # fmt: skip
                                else:
                                    a0, b0 = gather_rows_at(base, addr, W, rz, rzm, ry, rym, bx, bxm, wz, wy, wx8, wxr8)
                        # the outputs are linear in the arrays' Hartley sums (scales in cs)
                        if one:
                            c = cs[0, k]
                            sA += c * a0
                            sB += c * b0
                            sA1 += c * a1
                            sB1 += c * b1
                        else:
                            for ch in range(nout):
                                c = cs[ch, k]
                                acc[ch, 0] += c * a0
                                acc[ch, 1] += c * b0
                                acc[ch, 2] += c * a1
                                acc[ch, 3] += c * b1
                    ph = ea[a] * ebj
                    for ch in range(nout):
                        if not one:
                            sA, sB, sA1, sB1 = acc[ch, 0], acc[ch, 1], acc[ch, 2], acc[ch, 3]
                        # Hartley pair -> Fourier: G = (A + B)/2 - i (A - B)/2; H' = H * D (depth cue)
                        fr = 0.5 * (sA + sB)
                        fi = -0.5 * (sA - sB)
                        dr = 0.5 * (sA1 + sB1)
                        di = -0.5 * (sA1 - sB1)
                        v = complex(c0 * fr - k_d * di, c0 * fi + k_d * dr) * ph
                        if add:
                            out[j, a, ch] += np.complex64(v)
                        else:
                            out[j, a, ch] = v
        counts[tj, 0] = n_large
        counts[tj, 1] = n_small
        counts[tj, 2] = n_large * W * W * W + n_small
