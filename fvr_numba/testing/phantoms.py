"""Test volumes with fixed seeds: smooth phantoms, content in the corners, a CT-like box."""

from __future__ import annotations

import functools
import tarfile

import numpy as np

from . import config

#: The real volumes of ``../shared/data`` beside the repository (``FVR_SHARED_DATA`` overrides);
#: tests that use them skip when they are absent.
SHARED_DATA = config.shared_data()


def _grid(shape):
    z, y, x = [np.arange(n, dtype=np.float64) - (n - 1) / 2.0 for n in shape]
    return np.meshgrid(z, y, x, indexing="ij")


def smooth_blobs(shape, k=6, seed=0, margin=4.0):
    """Gaussian blobs that decay to ~1e-6 well inside the box (a band-limited, smooth volume)."""
    rng = np.random.default_rng(seed)
    Z, Y, X = _grid(shape)
    half = np.array(shape) / 2.0
    v = np.zeros(shape)
    for _ in range(k):
        s = rng.uniform(1.5, 3.0)
        lim = np.maximum(half - margin * s - 1, 0)
        c = rng.uniform(-lim, lim)
        v += rng.uniform(0.5, 1.5) * np.exp(-((Z - c[0]) ** 2 + (Y - c[1]) ** 2 + (X - c[2]) ** 2) / (2 * s * s))
    return v


def corner_content(shape, seed=1, s=2.0):
    """Smooth Gaussian blobs in all eight corners, 1-2 sigma from the faces (cut by them)."""
    rng = np.random.default_rng(seed)
    Z, Y, X = _grid(shape)
    half = (np.array(shape) - 1) / 2.0
    v = 0.1 * smooth_blobs(shape, k=3, seed=seed)
    for sz in (-1, 1):
        for sy in (-1, 1):
            for sx in (-1, 1):
                c = (half - rng.uniform(s, 2 * s, 3)) * np.array([sz, sy, sx])
                v += rng.uniform(0.5, 1.0) * np.exp(
                    -((Z - c[0]) ** 2 + (Y - c[1]) ** 2 + (X - c[2]) ** 2) / (2 * s * s)
                )
    return v


def corner_cube(shape, k=4):
    """A solid k^3 block in the first corner and nothing else (for the no-wrap check)."""
    v = np.zeros(shape)
    v[:k, :k, :k] = 1.0
    return v


def ct_box(shape, seed=2, air=-1000.0):
    """A CT-like volume: air (-1000) everywhere, a soft-tissue ellipsoid with a bone shell."""
    rng = np.random.default_rng(seed)
    Z, Y, X = _grid(shape)
    a = np.array(shape) * 0.35
    r = np.sqrt((Z / a[0]) ** 2 + (Y / a[1]) ** 2 + (X / a[2]) ** 2)
    v = np.full(shape, air)
    v[r < 1.0] = 40.0
    v[(r > 0.85) & (r < 1.0)] = 1200.0
    v += rng.normal(0, 5, size=shape)
    return v


def headsq():
    """The 64x64x93 VTK headsq CT (int16) from ../shared/data, or None if absent (a new array
    each call; the archive is read once)."""
    vol = _headsq()
    return None if vol is None else vol.copy()


@functools.cache
def _headsq():
    f = SHARED_DATA / "headsq_quarter_64x64x93_int16le_slices.tar.gz"
    if not f.exists():
        return None
    with tarfile.open(f) as t:
        return (
            np.stack(
                [
                    np.frombuffer(t.extractfile(f"headsq/quarter.{i}").read(), "<i2").reshape(64, 64)
                    for i in range(1, 94)
                ]
            )
            & 0x7FFF
        )


def water_cylinder(dx=0.5, n_xz=64, n_y=40, r=12.0, sig=0.75):
    """A water cylinder (0 HU, radius ``r`` mm) along world y in air (-1000 HU), for DRRs of
    known chords.  Its surface is smoothed over ``sig`` mm (an erfc edge, nearly band-limited on
    the ``dx`` mm grid: a sharp voxelised edge rings at off-grid positions) and it ends in smooth
    caps inside the box (a plateau for |y| < 8 mm), so nothing is cut by the box's faces.

    Returns
    -------
    hu : float64 (n_xz, n_y, n_xz)
        CT numbers, z, y, x; the spacing is (dx, 1, dx) mm.
    spacing : (dx, 1.0, dx)
    water_path : callable
        ``water_path(u)``: mm of water along a ray perpendicular to the axis at offset ``u`` mm
        (the chord through the smoothed profile, by quadrature; within 0.06 mm of the sharp
        chord 2 sqrt(r^2 - u^2) for |u| <= 8 mm).
    """
    from scipy.special import erfc

    def profile(rho):
        return 0.5 * erfc((rho - r) / (sig * np.sqrt(2)))

    c = (np.arange(n_xz) - (n_xz - 1) / 2) * dx
    disc = profile(np.hypot(c[:, None], c[None, :]))  # (z, x)
    y = np.abs(np.arange(n_y) - (n_y - 1) / 2)
    cap = np.where(y < 8, 1.0, np.cos(np.clip((y - 8) / 10, 0, 1) * np.pi / 2) ** 2)
    hu = -1000.0 + 1000.0 * disc[:, None, :] * cap[None, :, None]
    t = np.arange(-40.0, 40.0, 0.005)

    def water_path(u):
        return np.array([profile(np.hypot(ui, t)).sum() * 0.005 for ui in np.atleast_1d(u)])

    return hu, (dx, 1.0, dx), water_path
