"""Kernels of ``render_spatial``: the shaded field on a zero-padded grid, and the ray march.

Everything the spatial renderer integrates is linear in (f, |grad f|, grad f), so each output
channel is the line integral of one field h_ch = sum_k coef[ch, k] * field_k.  The fields are
combined on the voxel grid once per call (:func:`_shaded_field`), which leaves the ray march
with one (grey) or at most three interleaved float32 values per voxel, whatever the number of
lights.  Trilinear interpolation commutes with that linear combination, so this is exactly the
march of the five separately interpolated fields.

The grid is stored with one layer of zeros on every side: the trilinear interpolant of the
zero-extended volume (every voxel a tent of half-width one voxel) is then evaluated without any
bounds test, for positions in the open box (0, n + 1) of padded index coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import JIT, njit, parallel_for, readonly

#: Columns of ``coef``: f, |grad f|, df/dx, df/dy, df/dz (x = axis 2, z = axis 0).
N_FIELDS = 5


def _shaded_field(vol, offset, coef, need_grad, inv_sp, out):
    """:func:`_field_planes` over every plane of ``vol``, in parallel."""
    parallel_for(_field_planes, vol.shape[0], readonly(vol), offset, coef, need_grad, inv_sp, out)


@njit(**JIT)
def _field_planes(k0, k1, vol, offset, coef, need_grad, inv_sp, out):
    """Planes k0 .. k1 of: out[k+1, j+1, i+1, ch] = sum of coef[ch, :] * (f - offset, |grad f|, gx, gy, gz).

    ``out`` is (nz+2, ny+2, nx+2, nch) float32 and pre-zeroed (the padding layer stays zero).
    The gradient uses numpy.gradient's stencil (central differences inside, one-sided at the
    faces), divided by the voxel spacing (``inv_sp`` = 1/(dx, dy, dz)): per unit of physical
    length; every axis has at least two voxels.
    """
    nz, ny, nx = vol.shape
    nch = out.shape[3]
    for k in range(k0, k1):
        for j in range(ny):
            for i in range(nx):
                f = np.float64(vol[k, j, i]) - offset
                gx = 0.0
                gy = 0.0
                gz = 0.0
                gm = 0.0
                if need_grad:
                    if i == 0:
                        gx = np.float64(vol[k, j, 1]) - np.float64(vol[k, j, 0])
                    elif i == nx - 1:
                        gx = np.float64(vol[k, j, i]) - np.float64(vol[k, j, i - 1])
                    else:
                        gx = 0.5 * (np.float64(vol[k, j, i + 1]) - np.float64(vol[k, j, i - 1]))
                    if j == 0:
                        gy = np.float64(vol[k, 1, i]) - np.float64(vol[k, 0, i])
                    elif j == ny - 1:
                        gy = np.float64(vol[k, j, i]) - np.float64(vol[k, j - 1, i])
                    else:
                        gy = 0.5 * (np.float64(vol[k, j + 1, i]) - np.float64(vol[k, j - 1, i]))
                    if k == 0:
                        gz = np.float64(vol[1, j, i]) - np.float64(vol[0, j, i])
                    elif k == nz - 1:
                        gz = np.float64(vol[k, j, i]) - np.float64(vol[k - 1, j, i])
                    else:
                        gz = 0.5 * (np.float64(vol[k + 1, j, i]) - np.float64(vol[k - 1, j, i]))
                    gx *= inv_sp[0]
                    gy *= inv_sp[1]
                    gz *= inv_sp[2]
                    gm = math.sqrt(gx * gx + gy * gy + gz * gz)
                for ch in range(nch):
                    out[k + 1, j + 1, i + 1, ch] = np.float32(
                        coef[ch, 0] * f + coef[ch, 1] * gm + coef[ch, 2] * gx + coef[ch, 3] * gy + coef[ch, 4] * gz
                    )


@njit(**JIT)
def _slab(o, d, h, tmin, tmax, hit, eps):
    """Narrow (tmin, tmax) to where o + t d lies in [0, h] on one axis; a ray parallel to
    the axis (|d| <= eps) hits only if o is strictly inside."""
    if abs(d) > eps:
        t1 = -o / d
        t2 = (h - o) / d
        return max(tmin, min(t1, t2)), min(tmax, max(t1, t2)), hit
    if o <= 0.0 or o >= h:
        return tmin, tmax, False
    return tmin, tmax, hit


def _march(field, p, U, W, V, a, step, c0, c1, out):
    """:func:`_march_rows` over every row of ``out``, in parallel."""
    parallel_for(_march_rows, out.shape[0], field, p, U, W, V, a, step, c0, c1, out)


@njit(**JIT)
def _march_rows(j0, j1, field, p, U, W, V, a, step, c0, c1, out):
    """Rows j0 .. j1 of the line integrals of the trilinearly interpolated ``field`` along the image's rays.

    ``field``: (nz+2, ny+2, nx+2, nch) float32, zero padded (see :func:`_shaded_field`).
    Pixel (j, i) of ``out`` (My, Mx, nch) is the ray u U + v W + t V (centred coordinates,
    world x, y, z), u = (i - (Mx-1)/2) p, v = (j - (My-1)/2) p.  Samples sit at
    t_m = a + m * step, for every m whose point lies inside the padded box (the exact ray-box
    intersection), each weighted by the depth cue c0 + c1 * t_m; the sum is times ``step``.
    """
    nz2, ny2, nx2, nch = field.shape
    My, Mx = out.shape[0], out.shape[1]
    # box of the zero-extended volume, padded index coordinates: (0, n + 1) = (0, n2 - 1)
    hx = np.float64(nx2 - 1)
    hy = np.float64(ny2 - 1)
    hz = np.float64(nz2 - 1)
    # centred coordinate 0 sits at padded index (n - 1)/2 + 1 = (n2 - 1)/2
    cx = 0.5 * hx
    cy = 0.5 * hy
    cz = 0.5 * hz
    Ux, Uy, Uz = U[0], U[1], U[2]
    Wx, Wy, Wz = W[0], W[1], W[2]
    Vx, Vy, Vz = V[0], V[1], V[2]
    ix_max = nx2 - 2
    iy_max = ny2 - 2
    iz_max = nz2 - 2
    eps = 1e-12
    for j in range(j0, j1):
        acc = np.zeros(nch)
        v = (j - 0.5 * (My - 1)) * p
        for i in range(Mx):
            u = (i - 0.5 * (Mx - 1)) * p
            ox = u * Ux + v * Wx + cx
            oy = u * Uy + v * Wy + cy
            oz = u * Uz + v * Wz + cz
            # the ray's parameter interval inside the box [0, h] on each axis (slab method)
            tmin, tmax, hit = _slab(ox, Vx, hx, -np.inf, np.inf, True, eps)
            tmin, tmax, hit = _slab(oy, Vy, hy, tmin, tmax, hit, eps)
            tmin, tmax, hit = _slab(oz, Vz, hz, tmin, tmax, hit, eps)
            for ch in range(nch):
                acc[ch] = 0.0
            if hit and tmin < tmax:
                m0 = int(math.ceil((tmin - a) / step))
                m1 = int(math.floor((tmax - a) / step))
                for m in range(m0, m1 + 1):
                    t = a + m * step
                    px = ox + t * Vx
                    py = oy + t * Vy
                    pz = oz + t * Vz
                    # inside (0, n2-1) up to rounding: clamp the cell, the fraction absorbs it
                    ix = min(max(int(px), 0), ix_max)
                    iy = min(max(int(py), 0), iy_max)
                    iz = min(max(int(pz), 0), iz_max)
                    fx = px - ix
                    fy = py - iy
                    fz = pz - iz
                    d = c0 + c1 * t
                    wz1 = d * fz
                    wz0 = d - wz1
                    w00 = wz0 * (1.0 - fy)
                    w01 = wz0 * fy
                    w10 = wz1 * (1.0 - fy)
                    w11 = wz1 * fy
                    gx = 1.0 - fx
                    for ch in range(nch):
                        s00 = gx * field[iz, iy, ix, ch] + fx * field[iz, iy, ix + 1, ch]
                        s01 = gx * field[iz, iy + 1, ix, ch] + fx * field[iz, iy + 1, ix + 1, ch]
                        s10 = gx * field[iz + 1, iy, ix, ch] + fx * field[iz + 1, iy, ix + 1, ch]
                        s11 = gx * field[iz + 1, iy + 1, ix, ch] + fx * field[iz + 1, iy + 1, ix + 1, ch]
                        acc[ch] += w00 * s00 + w01 * s01 + w10 * s10 + w11 * s11
            for ch in range(nch):
                out[j, i, ch] = np.float32(acc[ch] * step)
