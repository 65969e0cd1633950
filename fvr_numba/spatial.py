"""``render_spatial``: the spatial-domain twin of :func:`fvr_numba.render` (a ray marcher).

Same geometry, depth cue and shading model as the frequency-domain renderer, computed the
O(n^3)-per-view way: every pixel's ray is sampled through the trilinearly interpolated volume.
It serves as the oracle for shading and depth cueing and as the comparison renderer of the
benchmarks (the paper's figures 9 and 10).
"""

from __future__ import annotations

import numpy as np

from ._jit import parallel_section
from .kernels import spatial as KSP
from .preparation import background_value
from .rendering import default_size
from .shading import channel_coefficients, check_ambient, check_lights, half_diagonal
from .validate import check_real, check_size, check_spacing, check_volume
from .view import View, as_view

#: Largest sample spacing along a ray, in voxels (two samples per voxel).
MAX_STEP = 0.5
#: Smallest accepted spacing (a guard against runaway marches).
MIN_STEP = 1e-3

_F32_DTYPES = (np.bool_, np.int8, np.uint8, np.int16, np.uint16, np.float16, np.float32)


def _coefficients(R, ambient, lights):
    """(nch, 5) weights of (f, |grad f|, gx, gy, gz) per output channel, and whether RGB.

    I_ch = amb_ch f + cgrad_ch |grad f| - 1/2 grad f . Lc_ch per sample, with the channel
    coefficients of the frequency renderer (:func:`fvr_numba.shading.channel_coefficients`).
    """
    amb, cgrad, Lc = channel_coefficients(R, ambient, lights)
    coef = np.zeros((len(amb), KSP.N_FIELDS))
    coef[:, 0] = amb
    coef[:, 1] = cgrad
    coef[:, 2:] = -0.5 * Lc
    return coef, len(amb) == 3


def render_spatial(
    volume,
    view=View(),
    size=None,
    *,
    pixel_size=None,
    depth_cue: float = 0.0,
    ambient=None,
    lights=None,
    step: float = 0.5,
    background=None,
    spacing=(1.0, 1.0, 1.0),
) -> np.ndarray:
    """Render one orthographic view by ray marching through the trilinearly interpolated volume.

    The spatial-domain counterpart of :func:`fvr_numba.render`, with the same geometry and
    shading, but working on the volume itself (no :func:`fvr_numba.prepare`).

    Parameters
    ----------
    volume : array (z, y, x)
        Any real dtype, at least 2 voxels per axis, finite.
    view : View | (azimuth, elevation, roll) | 3x3 rotation
        ``U = R[:, 0]`` along image columns, ``W = R[:, 1]`` along rows (top to bottom),
        ``V = R[:, 2]`` the viewing direction; world x = axis 2, y = axis 1, z = axis 0, centred
        (x_c = index - (n-1)/2).
    size : int | (rows, columns)
        Default :func:`fvr_numba.default_size` (the volume's diagonal).
    pixel_size : float
        Pixel spacing in voxels (default 1).  Pixel (j, i) lies at u = (i - (Mx-1)/2) p,
        v = (j - (My-1)/2) p.
    depth_cue : float in [0, 1]
        Each sample at depth t = V . x_c is weighted by 1 - c (t + R) / (2R), R half the volume
        diagonal 0.5 |(nx-1, ny-1, nz-1)|: 1 at the nearest point of the volume, 1 - c at the
        farthest.
    ambient : float | RGB triple
    lights : Light | list of up to 8 Light
        With either, the result is RGB: I_ch = ambient_ch P[d f]
        + sum_i color_i,ch (P[d |grad f|] - P[d grad f . L_i]) / 2, where P is the line integral,
        d the depth cue, L_i = ``Light.world(R)`` and grad f numpy.gradient's stencil on the
        voxel grid (|grad f| is taken on the grid and then interpolated, like every field).
    step : float in [0.001, 0.5]
        Sample spacing along each ray, in voxels.  Samples sit at t = t_0 + m * step with t_0
        the depth of voxel (0, 0, 0), for every m inside the ray's intersection with the box
        (the zero-extended volume's support, one voxel beyond the outer voxel centres).
    background : None | "edge" | number
        Render f - b instead of f (``"edge"``: b = median of the six faces), as in ``prepare``.
    spacing : (dz, dy, dx)
        Voxel spacing (e.g. mm), as in ``prepare``: positions, ``pixel_size`` (default the
        smallest spacing), ``step``, the depth cue's R and the gradients are then physical and
        the values are line integrals in value x length.

    Returns
    -------
    float32 (My, Mx) grey image, or (My, Mx, 3) RGB with ``ambient`` or ``lights``.  Each
    value is the sum over samples times ``step``, i.e. the line integral in voxel units:
    ``View(0, 0, 0)`` at size (ny, nx) is ``volume.sum(axis=0)`` (up to float32 rounding).

    Raises TypeError for arguments of the wrong type and ValueError for bad values (depth cue
    outside [0, 1], more than 8 lights, step outside its range, ...), like ``render``.
    """
    arr = check_volume(volume)
    view = as_view(view)
    sp = check_spacing(spacing)
    p = min(sp) if pixel_size is None else check_real("pixel_size", pixel_size, lo=0.0, lo_open=True)
    size = check_size(size, default_size(arr.shape, p, sp))
    c = check_real("depth_cue", depth_cue, lo=0.0, hi=1.0)
    st = check_real("step", step, lo=MIN_STEP * min(sp), hi=MAX_STEP * min(sp))
    lights = check_lights(lights)
    check_ambient(ambient)
    offset = background_value(arr, background)

    R = view.matrix
    sp_xyz = np.array([sp[2], sp[1], sp[0]], dtype=np.float64)
    # rays in voxel units: a physical direction X maps to X / spacing
    U, W, V = (np.ascontiguousarray(R[:, k] / sp_xyz) for k in range(3))
    coef, rgb = _coefficients(R, ambient, lights)
    # identical channels (white lights, grey ambient) are marched once
    rows, inverse = np.unique(coef, axis=0, return_inverse=True)
    inverse = np.asarray(inverse).reshape(-1)
    need_grad = bool(np.any(rows[:, 1:] != 0.0))

    dt = np.float32 if arr.dtype.type in _F32_DTYPES else np.float64
    vol = np.ascontiguousarray(arr, dtype=dt)
    nz, ny, nx = vol.shape
    field = np.zeros((nz + 2, ny + 2, nx + 2, len(rows)), dtype=np.float32)
    # depth cue d(t) = c0 + c1 t; R exactly as in the frequency renderer
    n_xyz = np.array([nx, ny, nz], dtype=np.float64)
    Rhalf = half_diagonal(arr.shape, sp)
    c0 = 1.0 - 0.5 * c
    c1 = -c / (2.0 * Rhalf)
    a = -float(R[:, 2] @ (0.5 * (n_xyz - 1.0) * sp_xyz))  # depth of voxel (0, 0, 0)
    My, Mx = size
    out = np.empty((My, Mx, len(rows)), dtype=np.float32)
    with parallel_section():
        KSP._shaded_field(vol, float(offset), np.ascontiguousarray(rows), need_grad, 1.0 / sp_xyz, field)
        del vol
        KSP._march(field, float(p), U, W, V, a, float(st), float(c0), float(c1), out)
    del field
    if not rgb:
        return out[:, :, 0].copy()
    if len(rows) == 1:
        return np.repeat(out, 3, axis=2)
    return np.ascontiguousarray(out[:, :, inverse])
