"""Kernels of ``prepare``: premultiply-and-embed, Hartley packing, marks and float16 encoding."""
from __future__ import annotations

import numpy as np

from .._jit import PJIT, njit, prange
from .bits import f16_to_f32


@njit(**PJIT)
def _embed_premultiplied(vol, offset, pz, py, px, out):
    """out[(k - n//2) mod N] = (vol[k] - offset) * pz[kz] * py[ky] * px[kx]  (out pre-zeroed).

    Places the voxel with index n//2 at padded index 0, so the FFT phase is that of the
    integer coordinate q = k - n//2.
    """
    nz, ny, nx = vol.shape
    Nz, Ny, Nx = out.shape
    cz, cy, cx = nz // 2, ny // 2, nx // 2
    for k in prange(nz):
        oz = k - cz
        if oz < 0:
            oz += Nz
        wz = pz[k]
        for j in range(ny):
            oy = j - cy
            if oy < 0:
                oy += Ny
            wzy = wz * py[j]
            for i in range(nx):
                ox = i - cx
                if ox < 0:
                    ox += Nx
                out[oz, oy, ox] = (np.float64(vol[k, j, i]) - offset) * wzy * px[i]


@njit(**PJIT)
def _hartley_from_rfft(G, Nx, out):
    """Full fftshifted Hartley spectrum H(k) = Re G(k) - Im G(k) from a half (rfftn) spectrum.

    ``out[kz + Nz//2, ky + Ny//2, kx + Nx//2]``; for kx < 0 the Hermitian partner G(-k) =
    conj(G(k)) is read instead.  ``out`` is float32.
    """
    Nz, Ny, Nh = G.shape
    cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
    for iz in prange(Nz):
        kz = iz - cz
        gz = kz % Nz
        mz = (-kz) % Nz
        for iy in range(Ny):
            ky = iy - cy
            gy = ky % Ny
            my = (-ky) % Ny
            for ix in range(Nx):
                kx = ix - cx
                if kx >= 0:
                    g = G[gz, gy, kx]
                    out[iz, iy, ix] = g.real - g.imag
                else:
                    g = G[mz, my, -kx]
                    out[iz, iy, ix] = g.real + g.imag


@njit(**PJIT)
def _pair_energy(H):
    """e(k) = |G(k)|^2 = (H(k)^2 + H(-k)^2) / 2 for the fftshifted Hartley array (float32).

    Symmetric in k, so the marks built from it are symmetric too.
    """
    Nz, Ny, Nx = H.shape
    cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
    out = np.empty((Nz, Ny, Nx), dtype=np.float32)
    for iz in prange(Nz):
        mz = (2 * cz - iz) % Nz
        for iy in range(Ny):
            my = (2 * cy - iy) % Ny
            for ix in range(Nx):
                mx = (2 * cx - ix) % Nx
                a = np.float64(H[iz, iy, ix])
                b = np.float64(H[mz, my, mx])
                out[iz, iy, ix] = 0.5 * (a * a + b * b)
    return out


@njit(**PJIT)
def _rank_filter_axis(m, r, axis, take_max):
    """Periodic running max (take_max) or min over a window of 2r+1 along ``axis``."""
    Nz, Ny, Nx = m.shape
    out = np.empty_like(m)
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                v = m[iz, iy, ix]
                for d in range(-r, r + 1):
                    if axis == 2:
                        u = m[iz, iy, (ix + d) % Nx]
                    elif axis == 1:
                        u = m[iz, (iy + d) % Ny, ix]
                    else:
                        u = m[(iz + d) % Nz, iy, ix]
                    if take_max:
                        if u > v:
                            v = u
                    elif u < v:
                        v = u
                out[iz, iy, ix] = v
    return out


@njit(**PJIT)
def _energy_by_level(level, e, lo, inv_step, nbins):
    """Sum of e per histogram bin of log2(level) (bins of width 1/inv_step from lo)."""
    Nz, Ny, Nx = e.shape
    acc = np.zeros((Nz, nbins), dtype=np.float64)
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                lv = np.float64(level[iz, iy, ix])
                if lv <= 0.0:
                    bi = 0
                else:
                    bi = int((np.log2(lv) - lo) * inv_step)
                    if bi < 0:
                        bi = 0
                    elif bi >= nbins:
                        bi = nbins - 1
                acc[iz, bi] += np.float64(e[iz, iy, ix])
    return acc.sum(axis=0)


@njit(**PJIT)
def _below(level, thr):
    """uint8 mask: 1 where level <= thr."""
    Nz, Ny, Nx = level.shape
    out = np.empty((Nz, Ny, Nx), dtype=np.uint8)
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                out[iz, iy, ix] = 1 if np.float64(level[iz, iy, ix]) <= thr else 0
    return out


@njit(**PJIT)
def _set_mark_bits16(h16, target, marks, thr, thr_guard):
    """Carry the adaptive marks in the lowest mantissa bit of *weak* binary16 values.

    ``h16`` holds the round-to-nearest encoding of ``target`` (float32, already scaled).  With
    e(k) = (H(k)^2 + H(-k)^2) / 2:

    * weak voxels (e <= thr): the lowest bit is made equal to the mark, taking the nearer of the
      two neighbouring magnitudes where the parity is wrong (their total energy is bounded by
      eq. 16, so the lost bit does not matter);
    * strong voxels just above the threshold (thr < e <= thr_guard): the lowest bit is cleared,
      so rounding can never make them look marked;
    * all other voxels keep their round-to-nearest value, with full precision.

    A sample is then marked iff both H(k) and H(-k) have the bit set and e <= thr_guard, which
    the slice kernel tests on the two values it reads anyway.
    """
    Nz, Ny, Nx = h16.shape
    cz, cy, cx = Nz // 2, Ny // 2, Nx // 2
    for iz in prange(Nz):
        mz = (2 * cz - iz) % Nz
        for iy in range(Ny):
            my = (2 * cy - iy) % Ny
            for ix in range(Nx):
                mx = (2 * cx - ix) % Nx
                a = np.float64(target[iz, iy, ix])
                b = np.float64(target[mz, my, mx])
                e = 0.5 * (a * a + b * b)
                if e <= thr:
                    want = np.uint32(marks[iz, iy, ix])
                elif e <= thr_guard:
                    want = np.uint32(0)
                else:
                    continue
                h = np.uint32(h16[iz, iy, ix])
                if (h & np.uint32(1)) == want:
                    continue
                sign = h & np.uint32(0x8000)
                mag = h & np.uint32(0x7FFF)
                t = abs(a)
                if mag == 0:
                    cand = np.uint32(1)
                elif mag >= np.uint32(0x7BFF):
                    cand = mag - np.uint32(1)
                else:
                    up = mag + np.uint32(1)
                    dn = mag - np.uint32(1)
                    if abs(np.float64(f16_to_f32(up)) - t) < abs(np.float64(f16_to_f32(dn)) - t):
                        cand = up
                    else:
                        cand = dn
                h16[iz, iy, ix] = np.uint16(sign | cand)


@njit(**PJIT)
def _set_mark_bits32(u32, marks):
    """float32 storage: the lowest mantissa bit carries the mark (relative change < 1.2e-7)."""
    Nz, Ny, Nx = u32.shape
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                u = u32[iz, iy, ix]
                u32[iz, iy, ix] = (u & np.uint32(0xFFFFFFFE)) | np.uint32(marks[iz, iy, ix])


@njit(**PJIT)
def _grad_magnitude(vol, sz, sy, sx, out):
    """|grad f| with numpy.gradient's stencil (central inside, one-sided at the edges), per unit
    of physical length (``s*`` are the voxel spacings)."""
    nz, ny, nx = vol.shape
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                if nx == 1:
                    gx = 0.0
                elif i == 0:
                    gx = (np.float64(vol[k, j, 1]) - np.float64(vol[k, j, 0])) / sx
                elif i == nx - 1:
                    gx = (np.float64(vol[k, j, i]) - np.float64(vol[k, j, i - 1])) / sx
                else:
                    gx = (np.float64(vol[k, j, i + 1]) - np.float64(vol[k, j, i - 1])) / (2.0 * sx)
                if j == 0:
                    gy = (np.float64(vol[k, 1, i]) - np.float64(vol[k, 0, i])) / sy
                elif j == ny - 1:
                    gy = (np.float64(vol[k, j, i]) - np.float64(vol[k, j - 1, i])) / sy
                else:
                    gy = (np.float64(vol[k, j + 1, i]) - np.float64(vol[k, j - 1, i])) / (2.0 * sy)
                if k == 0:
                    gz = (np.float64(vol[1, j, i]) - np.float64(vol[0, j, i])) / sz
                elif k == nz - 1:
                    gz = (np.float64(vol[k, j, i]) - np.float64(vol[k - 1, j, i])) / sz
                else:
                    gz = (np.float64(vol[k + 1, j, i]) - np.float64(vol[k - 1, j, i])) / (2.0 * sz)
                out[k, j, i] = np.sqrt(gx * gx + gy * gy + gz * gz)
