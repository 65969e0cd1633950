"""``prepare``: a volume's spectrum, computed once (sections 2, 4 and 5 of the paper)."""
from __future__ import annotations

import math
import os

import numpy as np
import scipy.fft as sfft

from . import drr, filters, layout
from ._jit import parallel_section
from .kernels import prep as K
from .spectrum import Spectrum
from .validate import check_real, check_spacing, check_volume

#: Default adaptive tolerance per quality (dB, relative to the volume's energy), see eq. 16.
ADAPTIVE_DB = {"fast": -22.0, "balanced": -45.0, "high": -65.0}
_STORAGE = ("float16", "float32")
#: Largest magnitude stored in float16 after scaling (binary16 max is 65504).
_F16_TARGET = 2.0**14
_NBINS = 4096
_WORKERS = max(1, min(4, os.cpu_count() or 1))


def smooth_len(n: int, *, multiple: int = 1, odd: bool = False) -> int:
    """Smallest m >= n with only prime factors 2, 3, 5, 7 (odd: 3, 5, 7), divisible by
    ``multiple``: a fast FFT length for pocketfft."""
    m = max(1, int(n))
    while True:
        if m % multiple == 0 and (not odd or m % 2 == 1):
            r = m
            for p in (2, 3, 5, 7):
                while r % p == 0:
                    r //= p
            if r == 1:
                return m
        m += 1


def _padded_len(n: int, sigma: float) -> int:
    return smooth_len(int(math.ceil(sigma * n)), multiple=2)


def background_value(arr: np.ndarray, background) -> float:
    """The b of f - b: 0 for None, the median of the six faces for "edge", or the number."""
    if background is None:
        return 0.0
    if isinstance(background, str):
        if background != "edge":
            raise ValueError(f"background must be None, 'edge' or a number, got {background!r}")
        faces = np.concatenate([
            arr[0].ravel(), arr[-1].ravel(), arr[:, 0].ravel(), arr[:, -1].ravel(),
            arr[:, :, 0].ravel(), arr[:, :, -1].ravel(),
        ])
        return float(np.median(faces.astype(np.float64)))
    return check_real("background", background)


def _transform(vol32: np.ndarray, offset: float, padded, flt: filters.Filter):
    """Premultiply by 1/h, zero-pad (voxel n//2 at index 0), FFT, repack as fftshifted Hartley."""
    nz, ny, nx = vol32.shape
    Nz, Ny, Nx = padded
    pz = filters.premultiplier(nz, Nz, flt)
    py = filters.premultiplier(ny, Ny, flt)
    px = filters.premultiplier(nx, Nx, flt)
    buf = np.zeros(padded, dtype=np.float32)
    with parallel_section():
        K._embed_premultiplied(vol32, float(offset), pz, py, px, buf)
    G = sfft.rfftn(buf, workers=_WORKERS, overwrite_x=True)
    del buf
    H = np.empty(padded, dtype=np.float32)
    with parallel_section():
        K._hartley_from_rfft(G, Nx, H)
    return H


def _local(e: np.ndarray, radius: int, take_max: bool) -> np.ndarray:
    out = e
    for axis in (2, 1, 0):
        out = K._rank_filter_axis(out, radius, axis, take_max)
    return out


def _marks(H: np.ndarray, f_energy: float, tol_db, hd: float, radius: int):
    """The conservative adaptive-filter marks (section 4).

    A voxel is marked when every voxel within the large filter's half-support ``radius`` is
    weak: marked(k) <=> L(k) = max_{|j-k|<=r} e(j) <= thr.  The samples that the small filter
    then replaces are those in the dilation of the marked set, {j : min_{|k-j|<=r} L(k) <=
    thr}; ``thr`` is the largest level at which their energy F2 keeps eq. 16's bound,
    hd^2 * sum_{F2} |G|^2 / N^3 <= tol^2 ||f||^2, below the tolerance.

    Returns (uint8 marks, thr).
    """
    if tol_db is None:
        return np.zeros(H.shape, dtype=np.uint8), 0.0
    N3 = float(H.size)
    budget = (10.0 ** (tol_db / 20.0)) ** 2 * f_energy * N3 / max(hd, 1e-12) ** 2
    with parallel_section():
        e = K._pair_energy(H)
        L = _local(e, radius, True)
        L2 = _local(L, radius, False)
        emax = float(e.max())
        if emax <= 0.0:
            return np.ones(H.shape, dtype=np.uint8), 0.0
        hi = math.log2(emax) + 1.0
        lo = hi - 160.0
        step = (hi - lo) / _NBINS
        energy = K._energy_by_level(L2, e, lo, 1.0 / step, _NBINS)
        del L2
        cum = np.cumsum(energy)
        ok = np.nonzero(cum <= budget)[0]
        # bins are [lo + i step, lo + (i+1) step): the whole of bins 0..i lies below the upper edge
        thr = 0.0 if len(ok) == 0 else 2.0 ** (lo + ok[-1] * step)
        marks = K._below(L, thr)
    return marks, thr


#: Relative energy margin between the stored threshold and rounding (binary16 rounds by < 2^-10).
_GUARD = 1.01


def _encode(H: np.ndarray, marks: np.ndarray | None, thr: float, storage: str):
    """Scale and store; returns (bits array, scale, stored threshold).

    ``marks`` None: plain round-to-nearest (the |grad f| spectrum, whose bits are never tested).
    The stored threshold is the eq. 16 energy threshold in stored units times a guard factor.
    """
    hmax = float(np.max(np.abs(H)))
    if storage == "float16":
        scale = 2.0 ** math.floor(math.log2(_F16_TARGET / hmax)) if hmax > 0 else 1.0
        Hs = H * np.float32(scale)
        bits = Hs.astype(np.float16).view(np.uint16)
        thr_s = thr * scale * scale
        if marks is not None:
            with parallel_section():
                K._set_mark_bits16(bits, Hs, marks, thr_s, thr_s * _GUARD * _GUARD)
        return bits, scale, thr_s * _GUARD * _GUARD
    bits = np.ascontiguousarray(H).view(np.uint32).copy()
    if marks is not None:
        with parallel_section():
            K._set_mark_bits32(bits, marks)
    return bits, 1.0, thr * _GUARD * _GUARD


def prepare(
    volume,
    *,
    quality: str = "balanced",
    shading: bool = False,
    dtype: str = "float16",
    background=None,
    adaptive_db="auto",
    spacing=(1.0, 1.0, 1.0),
    progress=None,
    units=None,
    bone=None,
) -> Spectrum:
    """Transform a volume to the frequency domain once, for rendering any number of views.

    Parameters
    ----------
    volume : array (z, y, x)
        Any real dtype (bool, integers, float32, float64); at least 2 voxels per axis, finite.
    quality : "fast" | "balanced" | "high"
        The (zero padding, filter width) pair, see :data:`fvr_numba.filters.PRESETS`.
    shading : bool
        Also prepare the |grad f| spectrum needed by ``lights=`` (doubles the memory).
    dtype : "float16" | "float32"
        Storage of the Hartley spectrum.  float16 (the paper's 16-bit format) is scaled by a
        power of two so nothing overflows.
    background : None | "edge" | number
        Treat the volume as f - b, so a constant background (CT air) projects to zero.
        "edge" takes b as the median of the six faces.  Default None: f as given.
    spacing : (dz, dy, dx)
        Voxel spacing (e.g. millimetres; default 1, 1, 1).  The spectrum's frequency grid is
        scaled per axis (nothing is resampled); views, pixel sizes, depth cue and gradients are
        then physical, and pixel values are line integrals in value x length.
    adaptive_db : "auto" | float | None
        Tolerance of the adaptive filter (eq. 16), in dB relative to the volume's energy:
        spectrum samples whose removal from the large filter keeps the bound below it are
        marked for the 1x1x1 filter.  None disables adaptive filtering.
    progress : callable(fraction, stage) or None
        Called with a fraction in [0, 1] and a stage name ("transform", "marks", "gradient",
        "encode", "done") as the work proceeds (from the calling thread).
    units : None | "hu"
        "hu": the volume holds CT numbers and is prepared for DRRs (``render(drr=True)``): the
        spectrum is that of max(HU + 1000, 0), ``bone=(threshold_hu, scale)`` optionally
        steepening it above the threshold; see :mod:`fvr_numba.drr`.  Recorded in ``info``.

    Returns a :class:`Spectrum`.
    """
    arr = check_volume(volume)
    if not isinstance(quality, str):
        raise TypeError(f"quality must be a string, got {quality!r}")
    flt = filters.make_filter(quality)
    if dtype not in _STORAGE:
        raise ValueError(f"dtype must be one of {_STORAGE}, got {dtype!r}")
    if not isinstance(shading, (bool, np.bool_)):
        raise TypeError(f"shading must be True or False, got {shading!r}")
    if isinstance(adaptive_db, str):
        if adaptive_db != "auto":
            raise ValueError(f"adaptive_db must be 'auto', a number of dB (< 0) or None, got {adaptive_db!r}")
        tol_db = ADAPTIVE_DB[quality]
    elif adaptive_db is None:
        tol_db = None
    else:
        tol_db = check_real("adaptive_db", adaptive_db, hi=0.0)
    sp = check_spacing(spacing)
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be callable or None, got {progress!r}")
    if units is not None or bone is not None:  # CT numbers -> HU + 1000 for DRRs (fvr_numba.drr)
        arr, background = drr.prepare_volume(arr, units, bone, background)
    offset = background_value(arr, background)
    steps = 4.0 if shading else 2.0

    def report(done, stage):
        if progress is not None:
            progress(min(1.0, done / steps), stage)

    vol32 = np.ascontiguousarray(arr, dtype=np.float32)
    padded = tuple(_padded_len(n, flt.sigma) for n in arr.shape)
    radius = flt.width // 2  # taps of a sample lie within w//2 of its nearest voxel
    f_energy = float(np.sum((vol32.astype(np.float64) - offset) ** 2))
    gm = None
    c_small = 1.0
    if shading or tol_db is not None:
        # |grad f|: the shading spectrum's volume, and where the weak (high-frequency) part of
        # the spectrum lives in space, which sets the 1x1x1 filter's weight
        gm = np.empty_like(vol32)
        with parallel_section():
            K._grad_magnitude(vol32, *map(float, sp), gm)
        if tol_db is not None:
            c_small = filters.small_weight(np.square(gm), padded, flt)
        if not shading:
            gm = None
    hd = filters.hd_max_3d(arr.shape, padded, flt, c_small)
    report(0.0, "transform")
    H = _transform(vol32, offset, padded, flt)
    report(0.6, "marks")
    marks, thr = _marks(H, f_energy, tol_db, hd, radius)
    info = {"hd_max": hd, "threshold": thr, "small_weight": c_small}
    if units is not None:
        info.update(drr.spectrum_info(units, bone))
    Hg = None
    if shading:
        report(1.0, "gradient")
        g_energy = float(np.sum(gm.astype(np.float64) ** 2))
        Hg = _transform(gm, 0.0, padded, flt)
        del gm
        report(2.6, "marks")
        marks_g, thr_g = _marks(Hg, g_energy, tol_db, hd, radius)
        # one decision per sample serves both spectra: a voxel is marked only if weak in both
        np.minimum(marks, marks_g, out=marks)
        info["grad"] = {"threshold": thr_g}
        del marks_g
    info["marked_fraction"] = float(marks.mean())
    report(steps - 0.4, "encode")
    bits, scale, thr_stored = _encode(H, marks, thr, dtype)
    halo = layout.halo_for(flt.width)
    bits = layout.to_rows(bits, halo)
    info["threshold_stored"] = thr_stored
    del H
    grad, grad_scale = (None, 1.0)
    if Hg is not None:
        grad, grad_scale, _ = _encode(Hg, None, 0.0, dtype)
        grad = layout.to_rows(grad, halo)
    report(steps, "done")
    return Spectrum(
        shape=tuple(int(n) for n in arr.shape),
        padded=padded,
        filter=flt,
        quality=quality,
        storage=dtype,
        data=bits,
        scale=scale,
        grad=grad,
        grad_scale=grad_scale,
        background=offset,
        adaptive_db=tol_db,
        spacing=sp,
        info=info,
    )
