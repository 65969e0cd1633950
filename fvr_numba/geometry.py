"""The geometry of a view that needs no kernel: the volume's extent, the default image size and
the outline of the volume's box on the image plane.

A low module (numpy and math only): the readers, the parsers and the service use it without
importing the renderer.
"""

from __future__ import annotations

import math

import numpy as np


def _shape_spacing(volume, spacing):
    """(shape, spacing) of a Spectrum (anything with ``shape`` and ``spacing``) or of a shape."""
    if hasattr(volume, "shape") and hasattr(volume, "spacing") and not isinstance(volume, np.ndarray):
        if spacing is not None:
            raise TypeError("default_size: a Spectrum has its own spacing; give spacing= only with a shape")
        return tuple(volume.shape), tuple(volume.spacing)
    shape = tuple(int(n) for n in volume)
    if len(shape) != 3:
        raise ValueError(f"default_size: expected a Spectrum or a (nz, ny, nx) shape, got {volume!r}")
    return shape, (1.0, 1.0, 1.0) if spacing is None else tuple(float(s) for s in spacing)


def diagonal(shape, spacing=(1.0, 1.0, 1.0)) -> float:
    """The length of the volume's box diagonal, sqrt(sum (n_k s_k)^2), in the units of ``spacing``."""
    return math.sqrt(sum((int(n) * float(s)) ** 2 for n, s in zip(shape, spacing)))


def diagonal_pixels(shape, spacing, pixel_size: float) -> int:
    """ceil(diagonal / pixel_size): the side of an image that no view of the box overflows.

    ``OverflowError``/``ValueError`` are not raised: an absurd ratio gives a ``ValueError``
    naming the numbers, so that a caller checking an upload can refuse it."""
    d = diagonal(shape, spacing) / float(pixel_size)
    if not math.isfinite(d) or d > 2.0**62:
        raise ValueError(
            f"the volume's diagonal ({diagonal(shape, spacing):.4g}) is {d:.4g} pixels of {pixel_size:.4g}: "
            "not a usable image size (check the spacing)"
        )
    return max(1, int(math.ceil(d)))


def default_size(volume, pixel_size: float | None = None, spacing=None) -> tuple[int, int]:
    """The image size :func:`fvr_numba.render` uses when none is given: the volume's (physical)
    diagonal in pixels, so that no view of it is cut off.

    Parameters
    ----------
    volume : Spectrum or (nz, ny, nx)
        A prepared volume (its shape and spacing), or a shape.
    pixel_size : float, optional
        Length per pixel in the units of the spacing; default the smallest voxel spacing, as
        ``render`` takes it.
    spacing : (dz, dy, dx), optional
        With a shape: the voxel spacing (default 1, 1, 1).

    Returns
    -------
    (int, int)
        (rows, columns), both ceil(diagonal / pixel_size).

    Raises
    ------
    ValueError
        The shape is not 3D, or the diagonal in pixels is not a usable number.
    """
    shape, sp = _shape_spacing(volume, spacing)
    p = min(sp) if pixel_size is None else float(pixel_size)
    d = diagonal_pixels(shape, sp, p)
    return d, d


def footprint_edges(shape, spacing, R, margin: float) -> np.ndarray:
    """The projection of the volume's box onto the image plane, dilated by ``margin`` (spacing
    units), as half-planes n_u u + n_v v <= c: rows (n_u, n_v, c) of a (K, 3) array.

    The projection of a box is the zonogon sum_k [-1/2, 1/2] g_k of its three edge vectors
    g_k = n_k s_k (U_k, W_k); its sides are parallel to the g_k, so with m the unit normal of
    g_k it is {x : |m . x| <= sum_l |m . g_l| / 2} over k (a rectangle when one g_k vanishes)."""
    ext = (shape[2] * spacing[2], shape[1] * spacing[1], shape[0] * spacing[0])  # x, y, z
    g = [(ext[k] * R[k, 0], ext[k] * R[k, 1]) for k in range(3)]
    rows = []
    for gu, gv in g:
        L = math.hypot(gu, gv)
        if L < 1e-9 * max(ext):
            continue
        mu, mv = -gv / L, gu / L
        c = 0.5 * sum(abs(mu * hu + mv * hv) for hu, hv in g) + margin
        rows += [(mu, mv, c), (-mu, -mv, c)]
    return np.array(rows, dtype=np.float64)


def projected_extent(shape, spacing, direction) -> float:
    """The length of the box's shadow along an image-plane ``direction`` (a unit 3-vector in
    world x, y, z): sum_k |direction_k| n_k s_k."""
    n_xyz = (shape[2] * spacing[2], shape[1] * spacing[1], shape[0] * spacing[0])
    return float(sum(abs(float(d)) * e for d, e in zip(direction, n_xyz)))
