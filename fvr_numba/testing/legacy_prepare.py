"""The in-memory ``prepare`` as it was before the streaming rewrite (issue 14), kept as an
oracle: the streaming implementation must give the same spectra and images (to rounding).
Only the imports were adapted and ``prepare`` split into its passes (argument checks, gradient,
transform and marks, shading, encoding: the same computations in the same order); the kernels
are private copies (compiled on first use), serial: their ``prange`` loops ran independent
iterations (no reduction across them), so one thread computes the same bits, and compiles in
half the time of ``parallel=True`` (5.4 against 10.9 s of CPU on a fresh cache)."""

from __future__ import annotations

import math
import os

import numpy as np
import scipy.fft as sfft

from fvr_numba import filters, layout
from fvr_numba._jit import JIT, njit, parallel_section, prange
from fvr_numba.kernels.bits import f16_to_f32
from fvr_numba.spectrum import Spectrum
from fvr_numba.validate import check_real, check_spacing, check_volume


@njit(**JIT)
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


@njit(**JIT)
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


@njit(**JIT)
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


@njit(**JIT)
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


@njit(**JIT)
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


@njit(**JIT)
def _below(level, thr):
    """uint8 mask: 1 where level <= thr."""
    Nz, Ny, Nx = level.shape
    out = np.empty((Nz, Ny, Nx), dtype=np.uint8)
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                out[iz, iy, ix] = 1 if np.float64(level[iz, iy, ix]) <= thr else 0
    return out


@njit(**JIT)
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


@njit(**JIT)
def _set_mark_bits32(u32, marks):
    """float32 storage: the lowest mantissa bit carries the mark (relative change < 1.2e-7)."""
    Nz, Ny, Nx = u32.shape
    for iz in prange(Nz):
        for iy in range(Ny):
            for ix in range(Nx):
                u = u32[iz, iy, ix]
                u32[iz, iy, ix] = (u & np.uint32(0xFFFFFFFE)) | np.uint32(marks[iz, iy, ix])


@njit(**JIT)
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
        faces = np.concatenate(
            [
                arr[0].ravel(),
                arr[-1].ravel(),
                arr[:, 0].ravel(),
                arr[:, -1].ravel(),
                arr[:, :, 0].ravel(),
                arr[:, :, -1].ravel(),
            ]
        )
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
        _embed_premultiplied(vol32, float(offset), pz, py, px, buf)
    G = sfft.rfftn(buf, workers=_WORKERS, overwrite_x=True)
    del buf
    H = np.empty(padded, dtype=np.float32)
    with parallel_section():
        _hartley_from_rfft(G, Nx, H)
    return H


def _local(e: np.ndarray, radius: int, take_max: bool) -> np.ndarray:
    out = e
    for axis in (2, 1, 0):
        out = _rank_filter_axis(out, radius, axis, take_max)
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
        e = _pair_energy(H)
        L = _local(e, radius, True)
        L2 = _local(L, radius, False)
        emax = float(e.max())
        if emax <= 0.0:
            return np.ones(H.shape, dtype=np.uint8), 0.0
        hi = math.log2(emax) + 1.0
        lo = hi - 160.0
        step = (hi - lo) / _NBINS
        energy = _energy_by_level(L2, e, lo, 1.0 / step, _NBINS)
        del L2
        cum = np.cumsum(energy)
        ok = np.nonzero(cum <= budget)[0]
        # bins are [lo + i step, lo + (i+1) step): the whole of bins 0..i lies below the upper edge
        thr = 0.0 if len(ok) == 0 else 2.0 ** (lo + ok[-1] * step)
        marks = _below(L, thr)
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
                _set_mark_bits16(bits, Hs, marks, thr_s, thr_s * _GUARD * _GUARD)
        return bits, scale, thr_s * _GUARD * _GUARD
    bits = np.ascontiguousarray(H).view(np.uint32).copy()
    if marks is not None:
        with parallel_section():
            _set_mark_bits32(bits, marks)
    return bits, 1.0, thr * _GUARD * _GUARD


def _check_args(volume, quality, shading, dtype, adaptive_db, spacing, progress, filter):
    """The argument checks: (volume array, large filter, tolerance in dB or None, spacing)."""
    arr = check_volume(volume)
    if not isinstance(quality, str):
        raise TypeError(f"quality must be a string, got {quality!r}")
    flt = filters.make_filter(quality) if filter is None else filter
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
    return arr, flt, tol_db, sp


def _gradient_pass(vol32, sp, padded, flt, tol_db, shading):
    """|grad f|: the shading spectrum's volume, and where the weak (high-frequency) part of the
    spectrum lives in space, which sets the 1x1x1 filter's weight.  Returns (|grad f| or None
    when not shading, the small filter's weight)."""
    gm = None
    c_small = 1.0
    if shading or tol_db is not None:
        gm = np.empty_like(vol32)
        with parallel_section():
            _grad_magnitude(vol32, *map(float, sp), gm)
        if tol_db is not None:
            c_small = filters.small_weight(np.square(gm), padded, flt)
        if not shading:
            gm = None
    return gm, c_small


def _shading_pass(gm, padded, flt, tol_db, hd, radius, marks, info, report):
    """The |grad f| spectrum and its marks; ``marks`` becomes the minimum of both (one decision
    per sample serves both spectra: a voxel is marked only if weak in both).  Returns Hg."""
    report(1.0, "gradient")
    g_energy = float(np.sum(gm.astype(np.float64) ** 2))
    Hg = _transform(gm, 0.0, padded, flt)
    del gm
    report(2.6, "marks")
    marks_g, thr_g = _marks(Hg, g_energy, tol_db, hd, radius)
    np.minimum(marks, marks_g, out=marks)
    info["grad"] = {"threshold": thr_g}
    return Hg


def _encode_pass(H, Hg, marks, thr, dtype, flt, info):
    """Scale, store and lay out as rows: (bits, scale, gradient bits or None, its scale)."""
    bits, scale, thr_stored = _encode(H, marks, thr, dtype)
    halo = layout.halo_for(flt.width)
    bits = layout.to_rows(bits, halo)
    info["threshold_stored"] = thr_stored
    del H
    grad, grad_scale = (None, 1.0)
    if Hg is not None:
        grad, grad_scale, _ = _encode(Hg, None, 0.0, dtype)
        grad = layout.to_rows(grad, halo)
    return bits, scale, grad, grad_scale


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
    filter: filters.Filter | None = None,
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
    filter : Filter or None
        Another large filter than the preset's (added after the streaming rewrite, for the
        comparisons where the streaming prepare upgraded its filter).

    Returns
    -------
    Spectrum
        The prepared spectrum.
    """
    arr, flt, tol_db, sp = _check_args(volume, quality, shading, dtype, adaptive_db, spacing, progress, filter)
    offset = background_value(arr, background)
    steps = 4.0 if shading else 2.0

    def report(done, stage):
        if progress is not None:
            progress(min(1.0, done / steps), stage)

    vol32 = np.ascontiguousarray(arr, dtype=np.float32)
    padded = tuple(_padded_len(n, flt.sigma) for n in arr.shape)
    radius = flt.width // 2  # taps of a sample lie within w//2 of its nearest voxel
    f_energy = float(np.sum((vol32.astype(np.float64) - offset) ** 2))
    gm, c_small = _gradient_pass(vol32, sp, padded, flt, tol_db, shading)
    hd = filters.hd_max_3d(arr.shape, padded, flt, c_small)
    report(0.0, "transform")
    H = _transform(vol32, offset, padded, flt)
    report(0.6, "marks")
    marks, thr = _marks(H, f_energy, tol_db, hd, radius)
    info = {"hd_max": hd, "threshold": thr, "small_weight": c_small}
    Hg = None
    if shading:
        Hg = _shading_pass(gm, padded, flt, tol_db, hd, radius, marks, info, report)
        del gm
    info["marked_fraction"] = float(marks.mean())
    report(steps - 0.4, "encode")
    bits, scale, grad, grad_scale = _encode_pass(H, Hg, marks, thr, dtype, flt, info)
    del H, Hg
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
