"""Rendering views of a prepared spectrum: the :class:`Renderer` plan and the one-call forms.

A :class:`Renderer` holds a spectrum and one set of options, validated once (FINUFFT's
makeplan / execute); ``renderer(view)`` renders a view, ``renderer.many(views)`` a batch, and
``renderer.cost(view)`` predicts what a view costs before anything is allocated.  ``render``
and ``render_many`` are ``Renderer(spec, ...)(view)`` and ``Renderer(spec, ...).many(views)``.

Per view (:mod:`fvr_numba.planning`): the slice frame and coefficients (O(L)), the slice
extraction kernel :func:`fvr_numba.kernels.slice._extract` (O(L^2)), then the inverse transform
-- scipy's real 2D FFT, or, for views magnified beyond the volume's resolution, the image's own
pixels from the block of the slice inside the spectrum's box (:mod:`fvr_numba.chirpz`).
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

import numpy as np
import scipy.fft as sfft

from . import _compat, chirpz, geometry
from . import channel_render as _chan
from . import drr as _drr
from . import extraction as _ex
from . import voxel_model as _vm
from ._jit import parallel_section
from .kernels import image as KI
from .planning import RenderCost, ViewPlan, plan_cost, plan_view, sine_frequency  # noqa: F401
from .shading import MAX_LIGHTS, Light, check_ambient, check_lights, half_diagonal  # noqa: F401  (importable here)
from .spectrum import Spectrum
from .validate import check_real, check_size
from .view import View, as_view

DEPTH_CUE_MODES = ("linear", "sine")
_WORKERS = 1  # a 512^2 inverse FFT does not profit from a second thread here (measured)
_FLT_MAX = float(np.finfo(np.float32).max)
#: The largest FFT tail of a preview (a view at twice the pixel, half the frequencies): a spectrum's
#: wider tails hold its full views to the preset's bound, and change a preview by -74 to -88 dB
#: (the full CThead at high: tail 8 against 1 on three views) while they cost it 10x (114 ms
#: against 11 ms; bench/RESULTS.md "bench.worst_views").
PREVIEW_TAIL = 1.0
#: The options a Renderer (and render, render_many) takes, with their defaults.
OPTIONS = {
    "pixel_size": None,
    "center": None,
    "depth_cue": 0.0,
    "depth_cue_mode": "linear",
    "ambient": None,
    "lights": None,
    "preview": False,
    "adaptive": True,
    "clip": False,
    "drr": False,
    "mu_water": None,
    "model": "bandlimited",
    **_chan.OPTIONS,
}


class RenderCancelled(RuntimeError):
    """A render stopped because its ``cancelled()`` callable turned true (client gone, shutdown)."""


def check_depth_cue(depth_cue, mode) -> float:
    c = check_real("depth_cue", depth_cue, lo=0.0, hi=1.0)
    if mode not in DEPTH_CUE_MODES:
        raise ValueError(f"depth_cue_mode must be one of {DEPTH_CUE_MODES}, got {mode!r}")
    return c


def default_size(volume, pixel_size: float | None = None, spacing=None) -> tuple[int, int]:
    """The image size :func:`render` uses when none is given (:func:`fvr_numba.geometry.default_size`).

    Parameters
    ----------
    volume : Spectrum or (nz, ny, nx)
        A prepared volume (its shape and spacing), or a shape.
    pixel_size : float, optional
        Length per pixel; default the smallest voxel spacing, as ``render`` takes it.
    spacing : (dz, dy, dx), optional
        With a shape: the voxel spacing (default 1, 1, 1).

    Returns
    -------
    (int, int)
        (rows, columns): the volume's diagonal in pixels.
    """
    return geometry.default_size(volume, pixel_size, spacing)


def _check_center(center) -> tuple[float, float]:
    if center is None:
        return (0.0, 0.0)
    try:
        cu, cw = center
    except (TypeError, ValueError):
        raise ValueError(f"center must be a (u, v) pair, got {center!r}") from None
    return (check_real("center", cu), check_real("center", cw))


class Renderer:
    """A plan for rendering views of one spectrum with one set of options, checked once.

    ``Renderer(spec, size, **options)`` validates everything that does not depend on the view;
    ``renderer(view)`` then renders one view (exactly what :func:`render` returns with the same
    arguments), ``renderer.many(views)`` a batch, and ``renderer.cost(view)`` predicts the
    bytes and seconds of a view before anything is allocated.  Safe to call from several threads
    at once.

    Parameters
    ----------
    spec : Spectrum
        From :func:`fvr_numba.prepare` (or :meth:`Spectrum.load`).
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
        The cue's shape (see :func:`render`).
    ambient : float, optional
        The ambient term; with it (or ``lights``) the image is RGB.
    lights : list of Light, optional
        Hemispherical lights (at most :data:`fvr_numba.shading.MAX_LIGHTS`); need a spectrum
        prepared with ``shading=True``.
    preview : bool
        The paper's preview: half the frequencies, half the pixels per axis.
    adaptive : bool
        Use the adaptive filter's marks; False: the large filter everywhere.
    clip : bool
        Zero the pixels outside the box's outline (:func:`footprint_mask`).
    drr : bool
        Return the transmitted fraction I/I0 (a spectrum of CT numbers, see :mod:`fvr_numba.drr`).
    mu_water : float, optional
        With ``drr``: water's attenuation per unit length.
    kev : float, optional
        With ``drr``: the photon energy (30 .. 200 keV) of a monoenergetic DRR (instead of
        ``mu_water``; for a materials spectrum the materials' attenuation at that energy).
    channels : bool
        Return the C channel images, float32 (C, rows, columns) (:mod:`fvr_numba.channels`).
    weights : mapping or sequence, optional
        The view of sum_c w_c channel_c: channel names (str) or indices (int) to weights
        (missing channels weigh 0), or C numbers.  Default: the spectrum's default view (the
        plain sum of the channels; for a basis the volume itself).
    transfer : sequence of (value, weight), optional
        A basis spectrum's view of t(value), t piecewise linear through these knots
        (:func:`fvr_numba.channels.transfer_weights`).
    kvp, filtration, detector, beam : optional
        A materials spectrum's polyenergetic DRR (:mod:`fvr_numba.polychromatic`): a tungsten
        tube at ``kvp`` through ``filtration`` ({"Al": 2.5} mm by default) or a ``beam`` of
        (keV, fluence) rows, read by an "energy"-integrating (default) or photon-"counting"
        ``detector``; without them a materials DRR is monoenergetic at ``kev`` (60).
    model : {"bandlimited", "trilinear", "voxel"}
        The object whose line integrals the image holds (:mod:`fvr_numba.voxel_model`): the
        band-limited volume (default), the trilinearly interpolated one, or box voxels (as
        Siddon's ray sum); the last two for plain views, DRRs and every channel view (``channels``,
        ``weights``, ``transfer``, a materials DRR: each output the model's projection of its
        combination of channels), not with lights, ambient or a depth cue, at a cost
        ``cost(view)`` predicts.

    Raises
    ------
    TypeError
        A parameter of the wrong type (named).
    ValueError
        A parameter out of range (named), lights on a spectrum without shading, a DRR on one
        not of CT numbers.
    """

    def __init__(self, spec: Spectrum, size=None, **options):
        unknown = set(options) - set(OPTIONS)
        if unknown:
            raise TypeError(f"unknown render options: {', '.join(sorted(unknown))}")
        o = dict(OPTIONS, **options)
        if not isinstance(spec, Spectrum):
            raise TypeError(f"expected a Spectrum from fvr_numba.prepare, got {type(spec).__name__}")
        self.spec = spec
        p = (
            min(spec.spacing)
            if o["pixel_size"] is None
            else check_real("pixel_size", o["pixel_size"], lo=0.0, lo_open=True)
        )
        full = check_size(size, default_size(spec, p))
        self.center = _check_center(o["center"])
        self.depth_cue = check_depth_cue(o["depth_cue"], o["depth_cue_mode"])
        self.depth_cue_mode = o["depth_cue_mode"]
        self.lights = check_lights(o["lights"])
        if self.lights and not spec.shading:
            raise ValueError("lights need the |grad f| spectrum: prepare the volume with shading=True")
        check_ambient(o["ambient"])
        self.ambient = o["ambient"]
        for name in ("preview", "clip", "adaptive"):
            if o[name] not in (False, True):
                raise TypeError(f"{name} must be True or False, got {o[name]!r}")
        self.preview, self.clip, self.adaptive = bool(o["preview"]), bool(o["clip"]), bool(o["adaptive"])
        #: the voxel model (:mod:`fvr_numba.voxel_model`)
        self.model = _check_model_options(_vm.check_model(o["model"]), self)
        #: the channel views' plan (fvr_numba.channel_render), None for a plain view
        self.chplan = _chan.check(spec, o, self.lights, self.ambient)
        if o["kev"] is not None and self.chplan is None:
            o["mu_water"] = _drr.resolve_mu_water(o["mu_water"], o["kev"])
        self.mu_water = _drr.check(
            spec, o["drr"], o["mu_water"], depth_cue=self.depth_cue, ambient=self.ambient, lights=self.lights
        )
        if self.chplan is not None and self.chplan.beam is not None:
            self.mu_water = None  # the materials DRR's transmission (fvr_numba.polychromatic)
        if self.preview:  # the returned image: half the pixels per axis, each twice as large
            full = ((full[0] + 1) // 2, (full[1] + 1) // 2)
            p = 2.0 * p
        #: (rows, columns) of the returned image
        self.size = full
        #: length per pixel of the returned image (a preview's pixels are twice as large)
        self.pixel_size = p
        #: 3 (RGB) with lights or ambient, else 1
        self.channels = 3 if (self.lights or self.ambient is not None) else 1

    @property
    def shape(self) -> tuple:
        """The returned image's shape: (rows, columns), (rows, columns, 3) or (C, rows, columns)."""
        if self.chplan is not None and self.chplan.images:
            return (self.chplan.M.shape[0],) + self.size
        return self.size + ((3,) if self.channels == 3 else ())

    def __repr__(self) -> str:
        return f"Renderer({self.spec!r}, size={self.size}, pixel_size={self.pixel_size:.6g}, channels={self.channels})"

    # ------------------------------------------------------------------ planning
    def plan(self, view=View(), *, method: str = "auto") -> ViewPlan:
        """The plan of ``view`` (:class:`fvr_numba.planning.ViewPlan`): its slice, grid and
        coefficients, computed in O(L) without touching the spectrum."""
        tail = None if self.chplan is None else self.chplan.tail  # a channel view's: what its outputs show
        if self.preview:
            tail = min(PREVIEW_TAIL, self.spec.encoding.tail if tail is None else tail)
        plan = plan_view(
            self.spec,
            as_view(view).matrix,
            self.size,
            self.pixel_size,
            self.center,
            self.depth_cue,
            self.depth_cue_mode,
            self.ambient,
            self.lights,
            method,
            self.model,
            tail,
        )
        return plan if self.chplan is None else _chan.channel_view_plan(plan, self.chplan.M.shape[0])

    def cost(self, view=View()) -> RenderCost:
        """What rendering ``view`` costs (:class:`fvr_numba.planning.RenderCost`: peak bytes,
        seconds, grid), predicted before anything is allocated."""
        return self._cost(self.plan(view))

    def _cost(self, plan) -> RenderCost:
        if self.chplan is None:
            return plan_cost(plan, self.spec, self.adaptive)
        return plan_cost(plan, self.spec, False, arrays=self.chplan.arrays)

    # ------------------------------------------------------------------ rendering
    def __call__(self, view=View(), *, cancelled=None) -> np.ndarray:
        """The image of ``view`` (float32, :attr:`shape`); ``cancelled``: a callable checked
        between the stages of the render (:class:`RenderCancelled` when it turns true)."""
        return self._render(as_view(view), cancelled)[0]

    def render_with_stats(self, view=View()) -> tuple[np.ndarray, dict]:
        """(image, the filtering counts of the paper's Table 1) for ``view``."""
        return self._render(as_view(view), None)

    def _render(self, view: View, cancelled=None, *, unrolled: bool = True, method: str = "auto"):
        plan = self.plan(view, method=method)
        _check_room(self._cost(plan))
        edges = _clip_edges(self.spec, view, self.pixel_size) if self.clip else None
        if self.chplan is not None:  # a channel view, of the band-limited volume or of a voxel model
            ext = _chan.extractor(self.chplan, RenderCancelled, self.model)
        else:
            ext = None if self.model == "bandlimited" else _vm.extractor(RenderCancelled)
        img, st = _execute(
            self.spec, plan, self.adaptive, edges, self.pixel_size, self.center, unrolled, cancelled, ext
        )
        if self.chplan is not None:
            img = _chan.finish(img, self.chplan)
        if self.mu_water is not None:
            img = _drr.transmission(img, self.mu_water)
        return img, st

    def many(self, views, *, out=None, threads=None, kernel_threads=None, progress=None, cancelled=None):
        """Render a batch of views into one (N, rows, columns[, 3]) float32 array, each image bit
        for bit what ``renderer(view)`` returns (see :func:`render_many` for the arguments)."""
        return _many(self, views, out, threads, kernel_threads, progress, cancelled)


def _check_model_options(model: str, r: Renderer) -> str:
    """A voxel model other than "bandlimited" renders line integrals of the interpolated object:
    plain views, DRRs and every channel view (channels, weights, transfer, materials DRRs), whose
    outputs are linear in the stored arrays; ValueError naming ``model`` with lights, ambient or
    a depth cue (not line integrals of one object)."""
    if model == "bandlimited":
        return model
    refused = [
        name
        for name, on in (
            ("lights", bool(r.lights)),
            ("ambient", r.ambient is not None),
            ("depth_cue", bool(r.depth_cue)),
        )
        if on
    ]
    if refused:
        raise ValueError(f"model={model!r} renders line integrals: {', '.join(refused)} cannot be used with it")
    return model


def _available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (None where it cannot be read)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_room(cost: RenderCost) -> None:
    """MemoryError before allocating when the view's arrays cannot fit in the memory available."""
    avail = _available_bytes()
    if avail is not None and cost.nbytes > avail:
        raise MemoryError(
            f"this view needs about {cost.nbytes / 2**30:.1f} GiB ({cost.method} grid {cost.grid[0]} x "
            f"{cost.grid[1]}), {avail / 2**30:.1f} GiB available: ask for a smaller size"
        )


def _clip_edges(spec: Spectrum, view: View, p: float) -> np.ndarray:
    """What ``clip=True`` keeps: the box's outline dilated by one voxel or one pixel, whichever
    is larger (the band-limited edge of the volume is about a voxel wide)."""
    return geometry.footprint_edges(spec.shape, spec.spacing, view.matrix, max(p, min(spec.spacing)))


def _extract(spec: Spectrum, plan: ViewPlan, adaptive: bool, unrolled: bool, cancelled):
    """The slice (rows, cols, nch) complex64 of every term, summed, and the filtering counts."""
    has2 = bool(np.any(plan.cgrad != 0)) and spec.grad is not None
    grad = spec.grad if has2 else spec.data[:1]
    use_marks = _ex.marks_used(spec, adaptive)
    # prepare's unit (spec.encoding.exponent, 0 for ordinary values): the slice is computed in
    # units of 2^k so it cannot overflow or underflow float32, and the image rescaled exactly
    k_unit = int(spec.encoding.exponent)
    scales = (math.ldexp(1.0 / spec.scale, -k_unit), math.ldexp(1.0 / spec.grad_scale, -k_unit))
    total = None
    c = np.zeros(3, dtype=np.int64)
    for term in plan.terms:
        if cancelled is not None and cancelled():
            raise RenderCancelled("the render was cancelled")
        ea = plan.ea if term.phase == 1.0 else plan.ea * term.phase
        out = np.empty((plan.rows, plan.cols, plan.nch), dtype=np.complex64)
        coef = (plan.amb, plan.cgrad, plan.lu, plan.lw, term.l0, plan.vl)
        counts = _ex.extract(
            spec, spec.data, grad, has2, *scales, plan, term.shift, ea, plan.eb, use_marks, unrolled,
            term.c0, term.c1, coef, out,
        )  # fmt: skip
        c += counts.sum(axis=0)
        total = out if total is None else total + out
    return total, c, k_unit


def _invert(total: np.ndarray, plan: ViewPlan) -> np.ndarray:
    """The grid's image from the slice: (Ly, Lx, nch) by the real 2D FFT, or, for "window",
    the image's (My, Mx, nch) pixels from the block (grid pixels 0 .. M - 1 per axis)."""
    if plan.method == "fft":
        # channels last all the way: pocketfft batches a trailing axis well (a leading one measured
        # 4x slower for three channels), and the RGB image needs no transposition
        return sfft.irfft2(total, s=(plan.Ly, plan.Lx), axes=(0, 1), workers=_WORKERS)
    My, Mx = plan.size
    kb = plan.rows // 2
    # rows b = 0..kb, -kb..-1 -> -kb..kb, then the complex inverse DFT along y at rows 0..My-1
    block = np.concatenate([total[kb + 1 :], total[: kb + 1]]).astype(np.complex128)
    T = chirpz.window_idft(block, plan.Ly, -kb, My, axis=0)
    del block
    # the real inverse along x: the columns a >= 1 stand for a and -a (irfft's Hermitian half)
    T[:, 1:] *= 2.0
    img = np.empty((My, Mx, plan.nch), np.float32)
    rows = chirpz.rows_per_block(plan.cols, Mx, plan.nch, My)
    for y0 in range(0, My, rows):
        z = chirpz.window_idft(T[y0 : y0 + rows], plan.Lx, 0, Mx, axis=1)
        img[y0 : y0 + rows] = z.real * (1.0 / (plan.Ly * plan.Lx))
    return img


class RenderFault(RuntimeError):
    """A render whose image came out non-finite twice: an internal fault (a stored spectrum and
    every view plan are finite), raised rather than an image returned.  The first time it is
    rendered again with a RuntimeWarning.  Whole views came out NaN in ~1 of 8 bench.images runs
    and once in CI: a sample whose table fraction rounded to exactly 1 read one row past the
    filter tables, heap bytes that were NaN now and then (fixed: the tables' guard row,
    :func:`fvr_numba.filters.tables`; tests/test_kernel_bounds.py renders with every array inside
    NaN guards).  The check stays, at ~0.1 ms per 512^2 view."""


def _execute(
    spec: Spectrum, plan: ViewPlan, adaptive: bool, clip_edges, p, center, unrolled=True, cancelled=None, extract=None
):
    for attempt in range(2):
        total, c, k_unit = (_extract if extract is None else extract)(spec, plan, adaptive, unrolled, cancelled)
        if cancelled is not None and cancelled():
            raise RenderCancelled("the render was cancelled")
        imgs = _invert(total, plan)
        del total
        if np.isfinite(imgs).all():  # ~0.1 ms at 512^2: a fault is never returned as an image
            break
        if attempt:
            raise RenderFault(
                "the view came out non-finite twice: an internal fault, not the input (spectra are "
                "finite); please report it with the spectrum's file and the view"
            )
        warnings.warn(
            "a view came out non-finite (an internal fault, RenderFault's docstring): rendered again",
            RuntimeWarning,
            stacklevel=3,
        )
    if k_unit:
        peak = float(np.max(np.abs(imgs))) if imgs.size else 0.0
        if math.ldexp(peak, k_unit) > _FLT_MAX:
            raise ValueError(
                f"this view's line integrals reach {math.ldexp(peak, k_unit):.3g}, beyond float32 "
                f"(3.4e38): render a volume scaled down"
            )
        imgs = np.ldexp(imgs, np.int32(k_unit))
    My, Mx = plan.size
    if clip_edges is not None:
        # on the grid before pasting (the image beyond the grid is zero already): grid pixel
        # (j, i) is image pixel (oy + j, ox + i), so the grid's own centre is shifted by that
        Gy, Gx = imgs.shape[:2]
        gcu = center[0] + (plan.ox + 0.5 * (Gx - 1) - 0.5 * (Mx - 1)) * p
        gcv = center[1] + (plan.oy + 0.5 * (Gy - 1) - 0.5 * (My - 1)) * p
        with parallel_section():
            KI._clip_outside(imgs, clip_edges, p, gcu, gcv)
    img = _paste(imgs, plan.size, plan.oy, plan.ox)
    st = {
        # each half-plane sample yields the slice at s and at -s: counts are per full slice
        "large_samples": int(2 * c[0]),
        "small_samples": int(2 * c[1]),
        "taps": int(2 * c[2]),
        "large_fraction": float(c[0] / max(1, c[0] + c[1])),
        "fft_shape": (plan.Ly, plan.Lx),
        "method": plan.method,
        "filter": spec.filter.name,
    }
    if plan.nch == 1:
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


# ----------------------------------------------------------------------------- batches
def _as_views(views) -> list[View]:
    from . import poses as _poses

    if isinstance(views, (np.ndarray, str)) or type(views).__name__ == "Rotation" or hasattr(views, "__fspath__"):
        views = _poses.to_views(views)
    else:
        views = [as_view(v) for v in views]
    if not views:
        raise ValueError("views is empty")
    return views


def _check_count(name: str, v, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 or (hi is not None and v > hi):
        rng = "a positive integer" if hi is None else f"an integer from 1 to {hi}"
        raise ValueError(f"{name} must be {rng}, got {v!r}")
    return int(v)


def _many(r: Renderer, views, out, threads, kernel_threads, progress, cancelled):
    import numba

    views = _as_views(views)
    n = len(views)
    shape = (n,) + r.shape
    threads = min(_check_count("threads", (os.cpu_count() or 1) if threads is None else threads), n)
    if kernel_threads is not None:
        kernel_threads = _check_count("kernel_threads", kernel_threads, numba.config.NUMBA_NUM_THREADS)
    progress = _compat.progress_caller(progress, "render_many", "done_total")
    if out is None:
        out = np.empty(shape, dtype=np.float32)
    if tuple(getattr(out, "shape", ())) != shape or np.dtype(getattr(out, "dtype", None)) != np.float32:
        raise ValueError(
            f"out must be a float32 array of shape {shape}, got "
            f"{getattr(out, 'dtype', type(out).__name__)} {tuple(getattr(out, 'shape', ()))}"
        )
    # a numpy output is written view by view; a chunked one (zarr) whole chunks at a time along
    # the first axis, so that only the chunks in flight are held in memory
    direct = isinstance(out, np.ndarray)
    block = n if direct else max(1, int((getattr(out, "chunks", None) or (64,))[0]))
    lock = threading.Lock()
    done = [0]

    def one(k, buf, i):
        buf[i] = r(views[k], cancelled=cancelled)
        if progress is not None:
            with lock:
                done[0] += 1
                progress(done[0], n, "views")

    init = None if kernel_threads is None else (lambda: numba.set_num_threads(kernel_threads))  # thread-local
    if threads == 1:
        old = numba.get_num_threads()
        try:
            if init is not None:
                init()
            for c0 in range(0, n, block):
                buf = out if direct else np.empty((min(block, n - c0),) + shape[1:], np.float32)
                for k in range(c0, min(n, c0 + block)):
                    one(k, buf, k if direct else k - c0)
                if not direct:
                    out[c0 : c0 + len(buf)] = buf
        finally:
            numba.set_num_threads(old)
        return out
    with ThreadPoolExecutor(threads, thread_name_prefix="fvr-render", initializer=init) as pool:
        for c0 in range(0, n, block):
            buf = out if direct else np.empty((min(block, n - c0),) + shape[1:], np.float32)
            futs = [pool.submit(one, k, buf, k if direct else k - c0) for k in range(c0, min(n, c0 + block))]
            finished, rest = wait(futs, return_when=FIRST_EXCEPTION)
            failed = [f for f in finished if f.exception() is not None]
            if failed:
                for f in rest:
                    f.cancel()
                wait(rest)
                raise failed[0].exception()
            if not direct:
                out[c0 : c0 + len(buf)] = buf
    return out


# ----------------------------------------------------------------------------- one-call forms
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
    r = Renderer(spec, size, pixel_size=pixel_size, center=center, preview=preview)
    view = as_view(view)
    ones = np.ones((r.size[0], r.size[1], 1), dtype=np.float32)
    with parallel_section():
        KI._clip_outside(ones, _clip_edges(spec, view, r.pixel_size), r.pixel_size, r.center[0], r.center[1])
    return ones[:, :, 0] > 0


def render(spec: Spectrum, view=View(), size=None, *, stats=False, **options):
    """Render one orthographic view as line integrals through the band-limited volume.

    ``render(spec, view, size, **options)`` is ``Renderer(spec, size, **options)(view)``: build
    a :class:`Renderer` once to render many views with the same options.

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

    A view magnified beyond the volume's resolution costs no more than its image: only the
    part of the slice inside the spectrum's box is extracted and only the image's pixels are
    evaluated (:mod:`fvr_numba.planning`).  ``Renderer(...).cost(view)`` predicts the bytes
    and seconds of a view.

    Parameters
    ----------
    spec : Spectrum
        From :func:`fvr_numba.prepare` (or :meth:`Spectrum.load`).
    view : View or (3, 3) rotation
        The view's orientation (``View(azimuth, elevation, roll)`` in degrees, or R itself).
    size : int or (int, int), optional
        Output (rows, columns); an int is square.  Default: the volume's diagonal at
        ``pixel_size`` (:func:`default_size`).
    stats : bool
        Deprecated: use ``Renderer(spec, ...).render_with_stats(view)``.
    **options
        The :class:`Renderer`'s options: ``pixel_size``, ``center``, ``depth_cue``,
        ``depth_cue_mode``, ``ambient``, ``lights``, ``preview``, ``adaptive``, ``clip``,
        ``drr``, ``mu_water``, ``model`` (the object projected: "bandlimited", "trilinear" or
        "voxel", :mod:`fvr_numba.voxel_model`).

    Returns
    -------
    numpy.ndarray
        float32 (My, Mx) line integrals, (My, Mx, 3) with lights or ambient, I/I0 with ``drr``.

    Raises
    ------
    TypeError
        A parameter of the wrong type (named).
    ValueError
        A parameter out of range (named), lights on a spectrum without shading, a DRR on one
        not of CT numbers, or line integrals beyond float32.
    MemoryError
        The view's arrays would not fit in the memory available (raised before allocating).
    """
    r = Renderer(spec, size, **options)
    if stats not in (False, True):
        raise TypeError(f"stats must be True or False, got {stats!r}")
    if stats:
        _compat.warn_deprecated("render(stats=True) is deprecated: use Renderer(spec, ...).render_with_stats(view)")
        return r.render_with_stats(view)
    return r(view)


def render_many(
    spec: Spectrum, views, size=None, *, threads=None, out=None, progress=None, kernel_threads=None, **options
):
    """Render a batch of views into one (N, My, Mx) (or (N, My, Mx, 3)) float32 array, each
    image bit for bit what :func:`render` returns for that view with the same options.

    ``render_many(spec, views, size, **options)`` is ``Renderer(spec, size, **options).many(views)``.

    Parameters
    ----------
    spec : Spectrum
        From :func:`fvr_numba.prepare`.
    views : sequence of View, (N, 3) angles, (N, 3, 3) matrices, a pose file or a Rotation
        A list of Views (or of what ``render`` takes as a view), or anything
        :func:`fvr_numba.poses.as_matrices` takes.  Every view and option is checked before
        the first view is rendered.
    size : int or (int, int), optional
        As for :func:`render`.
    threads : int, optional
        How many views are rendered at once (default: one per core, at most N), on a
        ``concurrent.futures`` thread pool.  The kernels and scipy's FFT release the GIL, so one
        view's slice extraction, another's inverse FFT and a third's per-view Python work
        overlap; each view's kernel still uses Numba's threads.
    out : array-like, optional
        Where the images go, instead of a new array: an existing float32 array of the right
        shape (numpy, a ``numpy.memmap``), or a zarr array (anything with ``shape``, ``dtype``,
        ``chunks`` and slice assignment), which is written whole chunks at a time along the
        first axis as their views finish -- only the chunks in flight are held in memory, so N
        may exceed it.
    progress : callable(done, total, stage), optional
        Called from the rendering threads after each view (stage ``"views"``).
    kernel_threads : int, optional
        Numba threads per rendering thread (default: Numba's setting, all cores); 1 keeps each
        kernel on its thread's core.
    **options
        :func:`render`'s options (``drr=True, mu_water=...`` included).

    Returns
    -------
    numpy.ndarray or the given ``out``
        (N, My, Mx) or (N, My, Mx, 3) float32.

    Raises
    ------
    ValueError
        As :func:`render`, for the first bad view or option, before anything is rendered.
    """
    if options.pop("stats", False):
        raise ValueError("render_many does not return stats; use Renderer(...).render_with_stats per view")
    return Renderer(spec, size, **options).many(
        views, out=out, threads=threads, kernel_threads=kernel_threads, progress=progress
    )
