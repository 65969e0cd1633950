"""``render``: one view of a prepared spectrum (slice extraction + inverse real FFT + crop).

Everything per view that is O(L) — the slice frame, phases, depth-cue and light coefficients —
is computed here in numpy (a :class:`_Term` per slice to extract); the O(L^2) work is the
kernel :func:`fvr_numba.kernels.slice._extract`, and the inverse transform is scipy's real FFT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from . import drr as _drr
from . import filters
from ._jit import parallel_section
from .kernels import image as KI
from .kernels import slice as KS
from .preparation import smooth_len
from .shading import MAX_LIGHTS, Light, channel_coefficients, check_ambient, check_lights, half_diagonal  # noqa: F401  (the shading model's home is .shading; still importable here)
from .spectrum import Spectrum
from .validate import check_real, check_size
from .view import View, as_view

DEPTH_CUE_MODES = ("linear", "sine")
_WORKERS = 1  # a 512^2 inverse FFT does not profit from a second thread here (measured)
_TAIL_MARGIN = 8  # pixels beyond the projected extent, for the band-limited tails
_UNROLLED = True  # the slice kernel's unrolled interior path (tests switch it off to compare)
_MIN_MARKED = filters.MIN_MARKED_FRACTION  # fraction of marked spectrum voxels below which render skips the test
_FLT_MAX = float(np.finfo(np.float32).max)


def check_depth_cue(depth_cue, mode) -> float:
    c = check_real("depth_cue", depth_cue, lo=0.0, hi=1.0)
    if mode not in DEPTH_CUE_MODES:
        raise ValueError(f"depth_cue_mode must be one of {DEPTH_CUE_MODES}, got {mode!r}")
    return c


def sine_frequency(c: float, R: float) -> float:
    """f0 of the sine depth cue d(t) = cos(2 pi f0 (t + R)): d(-R) = 1 and d(R) = 1 - c."""
    return math.acos(1.0 - c) / (4.0 * math.pi * R)


def default_size(shape, pixel_size: float = 1.0, spacing=(1.0, 1.0, 1.0)) -> tuple[int, int]:
    """The volume's (physical) diagonal extent in pixels: no view of it is cut off.

    Parameters
    ----------
    shape : (nz, ny, nx)
        The volume's shape.
    pixel_size : float
        Length per pixel, in the units of ``spacing``.
    spacing : (dz, dy, dx)
        The voxel spacing.

    Returns
    -------
    (int, int)
        (rows, columns), both ceil(diagonal / pixel_size).
    """
    d = int(math.ceil(math.sqrt(sum((n * s) ** 2 for n, s in zip(shape, spacing))) / pixel_size))
    return d, d


@dataclass
class _Term:
    """One slice to extract: its offset from the origin and the per-sample coefficients."""

    shift: np.ndarray  # grid cells (x, y, z)
    ea: np.ndarray  # phase along a (includes this term's constant factor)
    c0: float
    c1: float
    l0: np.ndarray  # shift . Lc per channel (the moment at the shifted position)


@dataclass
class _Plan:
    Ly: int
    Lx: int
    gu: np.ndarray
    gw: np.ndarray
    eb: np.ndarray
    vgrid: np.ndarray
    amb: np.ndarray
    cgrad: np.ndarray
    lu: np.ndarray
    lw: np.ndarray
    vl: np.ndarray
    terms: list
    oy: int = 0  # image pixel of the FFT grid's pixel 0 (the grid may be a window of the image)
    ox: int = 0


def _window(M: int, ext: float, tail: float, centre: float, odd: bool) -> tuple[int, int]:
    """The inverse FFT's length L along one image axis and the image pixel o of its pixel 0.

    The grid must hold the projected extent plus room for the band-limited tails (and, with
    ``tail``, that fraction more), so that nothing wraps onto the volume's footprint.  When the
    image is larger than that, only a window of L pixels around the footprint's centre (image
    pixel ``centre``) is computed and the rest of the image is zero: the slice has L instead of
    M samples per axis.  Otherwise the grid covers the image from its pixel 0.
    """
    need = math.ceil(ext + tail * max(M, ext)) + _TAIL_MARGIN
    L = smooth_len(need, odd=odd)
    if L >= M:
        return smooth_len(max(M, need), odd=odd), 0
    return L, int(round(centre - (L - 1) / 2.0))


def _plan(spec: Spectrum, R, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights) -> _Plan:
    My, Mx = size
    p = pixel_size  # physical units (mm when spacing is in mm)
    shape = spec.shape  # (nz, ny, nx)
    n_xyz = np.array([shape[2], shape[1], shape[0]], dtype=np.float64)
    N_xyz = np.array([spec.padded[2], spec.padded[1], spec.padded[0]], dtype=np.float64)
    sp = np.array([spec.spacing[2], spec.spacing[1], spec.spacing[0]], dtype=np.float64)
    U, W, V = R[:, 0], R[:, 1], R[:, 2]
    ext_u = float(np.sum(np.abs(U) * n_xyz * sp)) / p
    ext_w = float(np.sum(np.abs(W) * n_xyz * sp)) / p
    tail = spec.encoding.tail
    cu, cw = center
    Lx, ox = _window(Mx, ext_u, tail, (Mx - 1) / 2.0 - cu / p, odd=False)
    Ly, oy = _window(My, ext_w, tail, (My - 1) / 2.0 - cw / p, odd=True)
    # a physical frequency sigma (cycles per unit length) is voxel frequency sp * sigma, grid
    # cell N * sp * sigma; the physical transform is the DTFT times the voxel volume
    gsc = N_xyz * sp
    gu = gsc * U / (Lx * p)
    gw = gsc * W / (Ly * p)
    # half-voxel offset of even sizes: centred coordinate = (index - n//2) + delta (physical: sp*delta)
    delta = (np.floor(n_xyz / 2) - (n_xyz - 1) / 2) * sp
    alpha = (ox - (Mx - 1) / 2.0 - float(U @ delta) / p + cu / p) / Lx
    beta = (oy - (My - 1) / 2.0 - float(W @ delta) / p + cw / p) / Ly
    a = np.arange(Lx // 2 + 1)
    bfreq = np.where(np.arange(Ly) < Ly - Ly // 2, np.arange(Ly), np.arange(Ly) - Ly)
    ea = np.exp(2j * np.pi * alpha * a) * (float(np.prod(sp)) / (p * p))
    eb = np.exp(2j * np.pi * beta * bfreq)
    amb, cgrad, Lc = channel_coefficients(R, ambient, lights)
    su = U / (Lx * p)
    sw = W / (Ly * p)
    lu, lw, vl = Lc @ su, Lc @ sw, Lc @ V
    c = depth_cue
    Rh = half_diagonal(shape, spec.spacing)
    terms = []
    if depth_cue_mode == "sine" and c > 0:
        # d(t) = cos(2 pi f0 (t + R)) = Re e^{i theta}: F{f d} = (e^{i phi} F(s - f0 V) + e^{-i phi} F(s + f0 V))/2
        f0 = sine_frequency(c, Rh)
        for sgn in (-1.0, 1.0):
            shift_s = sgn * f0 * V  # cycles per unit length
            phase = np.exp(-1j * sgn * 2 * np.pi * f0 * Rh) * np.exp(-2j * np.pi * float(shift_s @ delta))
            terms.append(_Term(gsc * shift_s, ea * (0.5 * phase), 1.0, 0.0, Lc @ shift_s))
    else:
        # d(x) = 1 - c (V.x + R)/(2R) = c0 + c1 V.x  (H' = H * D, eq. 5)
        c0 = 1.0 - 0.5 * c
        c1 = -c / (2.0 * Rh)
        c0_int = c0 + c1 * float(V @ delta)  # the spectrum is stored for integer coordinates
        terms.append(_Term(np.zeros(3), ea, c0_int, c1, np.zeros(len(amb))))
    return _Plan(Ly, Lx, gu, gw, eb, gsc * V, amb, cgrad, lu, lw, vl, terms, oy, ox)


def _footprint_edges(shape, spacing, R, margin) -> np.ndarray:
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


def _clip_edges(spec: Spectrum, view: View, p: float) -> np.ndarray:
    """What ``clip=True`` keeps: the box's outline dilated by one voxel or one pixel, whichever
    is larger (the band-limited edge of the volume is about a voxel wide)."""
    return _footprint_edges(spec.shape, spec.spacing, view.matrix, max(p, min(spec.spacing)))


def footprint_mask(
    spec: Spectrum, view=View(), size=None, *, pixel_size=None, center=None, preview: bool = False
) -> np.ndarray:
    """Boolean (My, Mx) image of the pixels that ``render(..., clip=True)`` keeps: those whose
    centre lies within one voxel (or pixel, if larger) of the projection of the volume's box.

    Parameters
    ----------
    spec : Spectrum
        The prepared volume (its shape and spacing give the box).
    view : View or (3, 3) rotation
        As for :func:`render`.
    size : int or (int, int), optional
        As for :func:`render`.
    pixel_size : float, optional
        As for :func:`render`.
    center : (float, float), optional
        As for :func:`render`.
    preview : bool
        The mask of a preview: its size and pixel size.

    Returns
    -------
    numpy.ndarray
        bool (My, Mx): True where ``render(..., clip=True)`` keeps the pixel.
    """
    view, size, p, cen, _, _ = _check_common(spec, view, size, pixel_size, center, 0.0, "linear", None, None, preview)
    ones = np.ones((size[0], size[1], 1), dtype=np.float32)
    with parallel_section():
        KI._clip_outside(ones, _clip_edges(spec, view, p), p, cen[0], cen[1])
    return ones[:, :, 0] > 0


def _check_common(spec, view, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights, preview):
    """Validated arguments; size and pixel size are the returned image's (a preview's)."""
    if not isinstance(spec, Spectrum):
        raise TypeError(f"expected a Spectrum from fvr_numba.prepare, got {type(spec).__name__}")
    view = as_view(view)
    p = min(spec.spacing) if pixel_size is None else check_real("pixel_size", pixel_size, lo=0.0, lo_open=True)
    size = check_size(size, default_size(spec.shape, p, spec.spacing))
    if center is None:
        cen = (0.0, 0.0)
    else:
        try:
            cu, cw = center
        except (TypeError, ValueError):
            raise ValueError(f"center must be a (u, v) pair, got {center!r}") from None
        cen = (check_real("center", cu), check_real("center", cw))
    c = check_depth_cue(depth_cue, depth_cue_mode)
    lights = check_lights(lights)
    if lights and not spec.shading:
        raise ValueError("lights need the |grad f| spectrum: prepare the volume with shading=True")
    check_ambient(ambient)
    if preview not in (False, True):
        raise TypeError(f"preview must be True or False, got {preview!r}")
    if preview:  # the returned image: half the pixels per axis, each twice as large
        size = ((size[0] + 1) // 2, (size[1] + 1) // 2)
        p = 2.0 * p
    return view, size, p, cen, c, lights


def render(
    spec: Spectrum,
    view=View(),
    size=None,
    *,
    pixel_size=None,
    center=None,
    depth_cue: float = 0.0,
    depth_cue_mode: str = "linear",
    ambient=None,
    lights=None,
    preview: bool = False,
    adaptive: bool = True,
    stats: bool = False,
    clip: bool = False,
    drr: bool = False,
    mu_water=None,
):
    """Render one orthographic view as line integrals through the band-limited volume.

    Pixel (row j, column i) of the (My, Mx) image lies at u = (i - (Mx-1)/2) * pixel_size along
    U and v = (j - (My-1)/2) * pixel_size along W (``center`` = (cu, cv) pans the window); its
    value is the integral of the band-limited volume along u U + v W + t V.  Lengths are in the
    units of ``prepare(spacing=...)`` (voxels by default; ``pixel_size`` defaults to the
    smallest spacing), values in value x length.  ``size`` defaults to the volume's diagonal.

    With ``lights`` (needs ``prepare(shading=True)``) or ``ambient`` the result is RGB
    (My, Mx, 3): I_ch = ambient_ch P[f] + sum_i color_i,ch (P[|grad f|] - P[grad f . L_i]) / 2.

    ``depth_cue`` c in [0, 1] weights each voxel by d(t), t = V.x its depth from the volume's
    centre and R = half the volume's diagonal (:func:`fvr_numba.shading.half_diagonal`):

    * ``depth_cue_mode="linear"``: d(t) = 1 - c (t + R) / (2R), by the composite filter
      H' = H * D (eq. 5); with lights, the reversed order plus the exact correction of eq. 14.
    * ``"sine"``: d(t) = cos(2 pi f0 (t + R)) with f0 = arccos(1 - c) / (4 pi R) (so
      d(-R) = 1, d(R) = 1 - c), by the paper's shifted H: the slice is extracted at +-f0 V; with a
      real inverse FFT both impulses are needed (the one-impulse form of the paper is its
      complex-FFT equivalent), so it costs two extractions.

    ``preview=True`` is the paper's low-resolution preview: only the central part of the slice
    (half the frequencies per axis) is extracted, and the image is returned *small*, at half
    the pixels per axis ((My+1)//2, (Mx+1)//2) with twice the pixel size, covering the same
    field of view.

    ``stats=True`` returns ``(img, stats)`` with the filtering counts of the paper's Table 1.

    ``clip=True`` sets the pixels farther than one voxel (or one pixel, if larger) outside the
    projection of the volume's box to zero (:func:`footprint_mask`).  There the line integral
    of the volume itself is zero, and what the band-limited one has is ringing from content cut
    by the box's faces (the scan's first and last slices): a display choice, off by default so
    that the image stays the band-limited line integral defined above.

    ``drr=True`` (a spectrum from ``prepare(units="hu")``) returns the physical radiograph
    I/I0 = exp(-mu_water P / 1000) as float32 in (0, 1], P the line integral of HU + 1000 and
    ``mu_water`` per unit length of the spacing (default :data:`fvr_numba.drr.DEFAULT_MU_WATER`,
    water at 60 keV per mm); lights, ambient and depth cue are refused with it (see
    :mod:`fvr_numba.drr`).

    Parameters
    ----------
    spec : Spectrum
        From :func:`fvr_numba.prepare` (or :meth:`Spectrum.load`).
    view : View or (3, 3) rotation
        The view's orientation (``View(azimuth, elevation, roll)`` in degrees, or R itself).
    size : int or (int, int), optional
        Output (rows, columns); an int is square.  Default: the volume's diagonal at
        ``pixel_size`` (:func:`default_size`).
    pixel_size : float, optional
        Length per pixel (default the smallest voxel spacing).
    center : (float, float), optional
        (cu, cv): the image window's centre in the image plane, in length units (a pan).
    depth_cue : float
        c in [0, 1], the weight lost from the nearest to the farthest point (0: none).
    depth_cue_mode : {"linear", "sine"}
        The cue's shape (above).
    ambient : float, optional
        The ambient term; with it (or ``lights``) the image is RGB.
    lights : list of Light, optional
        Hemispherical lights (at most :data:`fvr_numba.shading.MAX_LIGHTS`); need a spectrum
        prepared with ``shading=True``.
    preview : bool
        The paper's preview: half the frequencies, half the pixels per axis.
    adaptive : bool
        Use the adaptive filter's marks (the 1x1x1 filter for marked samples); False: the large
        filter everywhere.
    stats : bool
        Also return the Table 1 counts.
    clip : bool
        Zero the pixels outside the box's outline (above).
    drr : bool
        Return the transmitted fraction I/I0 (above).
    mu_water : float, optional
        With ``drr``: water's attenuation per unit length.

    Returns
    -------
    numpy.ndarray or (numpy.ndarray, dict)
        float32 (My, Mx) line integrals, (My, Mx, 3) with lights or ambient, I/I0 with ``drr``;
        with ``stats=True`` also a dict of the filtering counts.

    Raises
    ------
    TypeError
        A parameter of the wrong type (named).
    ValueError
        A parameter out of range (named), lights on a spectrum without shading, a DRR on one
        not of CT numbers, or line integrals beyond float32.
    """
    view, size, p, cen, c, lights = _check_common(
        spec, view, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights, preview
    )
    if clip not in (False, True):
        raise TypeError(f"clip must be True or False, got {clip!r}")
    mu = _drr.check(spec, drr, mu_water, depth_cue=c, ambient=ambient, lights=lights)
    plan = _plan(spec, view.matrix, size, p, cen, c, depth_cue_mode, ambient, lights)
    img, st = _execute(spec, plan, size, adaptive, _clip_edges(spec, view, p) if clip else None, p, cen)
    if mu is not None:
        img = _drr.transmission(img, mu)
    if stats:
        return img, st
    return img


def _execute(spec: Spectrum, plan: _Plan, size, adaptive: bool, clip_edges=None, p=1.0, center=(0.0, 0.0)):
    nch = len(plan.amb)
    flt = spec.filter
    tab, dtab = filters.tables(flt)
    is16 = spec.storage == "float16"
    has2 = bool(np.any(plan.cgrad != 0)) and spec.grad is not None
    grad = spec.grad if has2 else spec.data[:1]
    # the nearest-voxel test costs about a tenth of a large-filter sample: with fewer marked
    # voxels than _MIN_MARKED it costs more than the small filter can save, so it is skipped
    # (the image is then the large filter's everywhere, which is no less accurate)
    use_marks = bool(adaptive and spec.adaptive_db is not None and spec.encoding.marked_fraction > _MIN_MARKED)
    thr = float(spec.encoding.threshold_stored)
    dims = np.asarray(spec.padded, dtype=np.int64)
    # prepare's unit (spec.encoding.exponent, 0 for ordinary values): the slice is computed in
    # units of 2^k so it cannot overflow or underflow float32, and the image rescaled exactly
    k_unit = int(spec.encoding.exponent)
    total = None
    c = np.zeros(3, dtype=np.int64)
    for term in plan.terms:
        out = np.empty((plan.Ly, plan.Lx // 2 + 1, nch), dtype=np.complex64)
        with parallel_section():
            counts = KS._extract(
                spec.data,
                grad,
                is16,
                has2,
                math.ldexp(1.0 / spec.scale, -k_unit),
                math.ldexp(1.0 / spec.grad_scale, -k_unit),
                dims,
                spec.row_stride,
                plan.gu,
                plan.gw,
                term.shift,
                term.ea,
                plan.eb,
                tab,
                dtab,
                float(filters.TABLE_RES),
                flt.width,
                use_marks,
                thr,
                np.float32(spec.encoding.small_weight),
                _UNROLLED,
                term.c0,
                term.c1,
                plan.vgrid,
                plan.amb,
                plan.cgrad,
                plan.lu,
                plan.lw,
                term.l0,
                plan.vl,
                out,
            )
        c += counts.sum(axis=0)
        total = out if total is None else total + out
    # channels last all the way: pocketfft batches a trailing axis well (a leading one measured
    # 4x slower for three channels), and the RGB image needs no transposition
    imgs = sfft.irfft2(total, s=(plan.Ly, plan.Lx), axes=(0, 1), workers=_WORKERS)
    if k_unit:
        peak = float(np.max(np.abs(imgs))) if imgs.size else 0.0
        if math.ldexp(peak, k_unit) > _FLT_MAX:
            raise ValueError(
                f"this view's line integrals reach {math.ldexp(peak, k_unit):.3g}, beyond float32 "
                f"(3.4e38): render a volume scaled down"
            )
        imgs = np.ldexp(imgs, np.int32(k_unit))
    if clip_edges is not None:
        # on the FFT grid before pasting (the image beyond the grid is zero already): grid pixel
        # (j, i) is image pixel (oy + j, ox + i), so the grid's own centre is shifted by that
        My, Mx = size
        gcu = center[0] + (plan.ox + 0.5 * (plan.Lx - 1) - 0.5 * (Mx - 1)) * p
        gcv = center[1] + (plan.oy + 0.5 * (plan.Ly - 1) - 0.5 * (My - 1)) * p
        with parallel_section():
            KI._clip_outside(imgs, clip_edges, p, gcu, gcv)
    img = _paste(imgs, size, plan.oy, plan.ox)
    st = {
        # each half-plane sample yields the slice at s and at -s: counts are per full slice
        "large_samples": int(2 * c[0]),
        "small_samples": int(2 * c[1]),
        "taps": int(2 * c[2]),
        "large_fraction": float(c[0] / max(1, c[0] + c[1])),
        "fft_shape": (plan.Ly, plan.Lx),
        "filter": flt.name,
    }
    if nch == 1:
        return img[:, :, 0], st
    return img, st


def _paste(grid: np.ndarray, size, oy: int, ox: int) -> np.ndarray:
    """The (My, Mx, nch) float32 image whose pixels (oy + j, ox + i) are grid[j, i] (zero
    where the grid does not reach)."""
    My, Mx = size
    if oy == 0 and ox == 0 and grid.shape[0] >= My and grid.shape[1] >= Mx:
        return np.ascontiguousarray(grid[:My, :Mx], dtype=np.float32)
    img = np.zeros((My, Mx, grid.shape[2]), dtype=np.float32)
    y0, y1 = max(oy, 0), min(oy + grid.shape[0], My)
    x0, x1 = max(ox, 0), min(ox + grid.shape[1], Mx)
    if y1 > y0 and x1 > x0:
        img[y0:y1, x0:x1] = grid[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    return img


def render_many(spec: Spectrum, views, size=None, *, threads=None, out=None, progress=None, kernel_threads=None, **kw):
    """Render a batch of views into one (N, My, Mx) (or (N, My, Mx, 3)) float32 array, each
    image bit for bit what :func:`render` returns for that view with the same options.

    ``views``: a list of Views (or of what ``render`` takes as a view), or anything
    :func:`fvr_numba.poses.as_matrices` takes -- (N, 3) angles in degrees, (N, 3, 3) rotation
    matrices, a pose file path, a ``scipy.spatial.transform.Rotation``.  Every view and option
    is checked before the first view is rendered.  ``**kw`` are :func:`render`'s options
    (``drr=True, mu_water=...`` included; not ``stats``).

    ``threads``: how many views are rendered at once (default: one per core, at most N).  The
    kernels release the GIL and scipy's FFT does too, so one view's slice extraction, another's
    inverse FFT and a third's per-view Python work overlap; each view's kernel still uses
    Numba's threads.  On Numba's ``workqueue`` layer (not thread-safe) the kernels are
    serialised and only the rest overlaps.  ``kernel_threads``: Numba threads per rendering
    thread (default: Numba's setting, all cores); 1 keeps each kernel on its thread's core.

    ``out``: where the images go, instead of a new array: an existing array of the right shape
    and dtype float32 (numpy, a ``numpy.memmap``), or a zarr array (or anything with ``shape``,
    ``dtype``, ``chunks`` and slice assignment), which is written whole chunks at a time along
    the first axis as their views finish -- only the chunks in flight are held in memory, so N
    may exceed it.  Returns ``out`` (or the new array).

    ``progress``: ``callable(done, total)``, called from the rendering threads after each view.

    Parameters
    ----------
    spec : Spectrum
        From :func:`fvr_numba.prepare`.
    views : sequence of View, (N, 3) angles, (N, 3, 3) matrices, a pose file or a Rotation
        The views (above).
    size : int or (int, int), optional
        As for :func:`render`.
    threads : int, optional
        Views rendered at once (above).
    out : array-like, optional
        Where the images go (above).
    progress : callable(done, total), optional
        Called after each view.
    kernel_threads : int, optional
        Numba threads per rendering thread (above).
    **kw
        :func:`render`'s options.

    Returns
    -------
    numpy.ndarray or the given ``out``
        (N, My, Mx) or (N, My, Mx, 3) float32.

    Raises
    ------
    ValueError
        As :func:`render`, for the first bad view or option, before anything is rendered.
    """
    import threading

    from . import poses as _poses

    if kw.get("stats"):
        raise ValueError("render_many does not return stats; call render per view")
    kw.pop("stats", None)
    if isinstance(views, (np.ndarray, str)) or type(views).__name__ == "Rotation" or hasattr(views, "__fspath__"):
        views = _poses.to_views(views)
    else:
        views = [as_view(v) for v in views]
    if not views:
        raise ValueError("views is empty")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be callable(done, total) or None, got {progress!r}")
    one, shape = _view_renderer(spec, views[0], size, kw)
    n = len(views)
    shape = (n,) + shape
    if threads is None:
        import os

        threads = os.cpu_count() or 1
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    threads = int(min(threads, n))
    if kernel_threads is not None:
        import numba

        if (
            isinstance(kernel_threads, bool)
            or not isinstance(kernel_threads, (int, np.integer))
            or not 1 <= kernel_threads <= numba.config.NUMBA_NUM_THREADS
        ):
            raise ValueError(
                f"kernel_threads must be an integer from 1 to {numba.config.NUMBA_NUM_THREADS}, got {kernel_threads!r}"
            )
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    if tuple(getattr(out, "shape", ())) != shape or np.dtype(getattr(out, "dtype", None)) != np.float32:
        raise ValueError(
            f"out must be a float32 array of shape {shape}, got "
            f"{getattr(out, 'dtype', type(out).__name__)} {tuple(getattr(out, 'shape', ()))}"
        )
    direct = isinstance(out, np.ndarray)
    block = n if direct else max(1, int((getattr(out, "chunks", None) or (64,))[0]))
    lock = threading.Lock()
    state = {"next": 0, "done": 0, "error": None}
    pending = {}  # chunk index -> [buffer, views left] (chunked outputs only)

    def store(k, img):
        if direct:
            out[k] = img
            return
        c = k // block
        with lock:
            if c not in pending:
                pending[c] = [np.empty((min(block, n - c * block),) + shape[1:], np.float32), 0]
            buf = pending[c]
        buf[0][k - c * block] = img
        with lock:
            buf[1] += 1
            full = buf[1] == len(buf[0])
            if full:
                del pending[c]
        if full:
            out[c * block : c * block + len(buf[0])] = buf[0]

    def work():
        if kernel_threads is not None:
            numba.set_num_threads(int(kernel_threads))  # thread-local in Numba
        while True:
            with lock:
                k = state["next"]
                if k >= n or state["error"] is not None:
                    return
                state["next"] = k + 1
            try:
                store(k, one(views[k]))
            except BaseException as exc:  # reported by the caller
                with lock:
                    state["error"] = state["error"] or exc
                return
            if progress is not None:
                with lock:
                    state["done"] += 1
                    progress(state["done"], n)

    if threads == 1:
        old = numba.get_num_threads() if kernel_threads is not None else None
        try:
            work()
        finally:
            if old is not None:
                numba.set_num_threads(old)
    else:
        pool = [threading.Thread(target=work, name=f"fvr-render-{i}", daemon=True) for i in range(threads)]
        for t in pool:
            t.start()
        try:
            for t in pool:
                while t.is_alive():
                    t.join(0.2)
        except BaseException:
            with lock:
                state["error"] = state["error"] or KeyboardInterrupt()
            for t in pool:
                t.join()
            raise
    if state["error"] is not None:
        raise state["error"]
    return out


def _view_renderer(spec: Spectrum, view0, size, kw):
    """One validation of ``render``'s options for a batch: returns (render_one(view) -> image,
    the image shape), where render_one does what :func:`render` does after its checks."""
    opts = dict(
        pixel_size=None,
        center=None,
        depth_cue=0.0,
        depth_cue_mode="linear",
        ambient=None,
        lights=None,
        preview=False,
        adaptive=True,
        clip=False,
        drr=False,
        mu_water=None,
    )
    unknown = set(kw) - set(opts)
    if unknown:
        raise TypeError(f"unknown render options: {', '.join(sorted(unknown))}")
    opts.update(kw)
    _, size, p, cen, c, lights = _check_common(
        spec,
        view0,
        size,
        opts["pixel_size"],
        opts["center"],
        opts["depth_cue"],
        opts["depth_cue_mode"],
        opts["ambient"],
        opts["lights"],
        opts["preview"],
    )
    if opts["clip"] not in (False, True):
        raise TypeError(f"clip must be True or False, got {opts['clip']!r}")
    mu = _drr.check(spec, opts["drr"], opts["mu_water"], depth_cue=c, ambient=opts["ambient"], lights=lights)
    ambient, mode, adaptive, clip = opts["ambient"], opts["depth_cue_mode"], opts["adaptive"], opts["clip"]
    nch = 3 if (lights or ambient is not None) else 1

    def one(view):
        plan = _plan(spec, view.matrix, size, p, cen, c, mode, ambient, lights)
        img, _ = _execute(spec, plan, size, adaptive, _clip_edges(spec, view, p) if clip else None, p, cen)
        if mu is not None:
            img = _drr.transmission(img, mu)
        return img

    return one, (size[0], size[1]) + ((3,) if nch == 3 else ())
