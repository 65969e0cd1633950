"""The plan of one view: which slice samples to extract, which grid to invert, and what it costs.

Everything per view that is O(L) -- the slice frame, phases, depth-cue and light coefficients --
is computed here in numpy (a :class:`Term` per slice to extract).  The image is the inverse DFT
of the slice on a periodic grid of Ly x Lx pixels large enough that nothing wraps onto the
volume's footprint (:func:`grid_window`); two ways to get the image's pixels from it:

* ``"fft"``: the slice is extracted on the whole half grid (Ly, Lx/2 + 1) and inverted by one
  real 2D FFT -- the default, wherever that takes at most :data:`WINDOW_BYTES`;
* ``"window"``: when the view is magnified beyond the volume's resolution the grid grows as
  (zoom x size)^2 while the slice is zero outside the spectrum's Nyquist box: only the block
  of samples inside it is extracted and only the image's own pixels are evaluated from it
  (:mod:`fvr_numba.chirpz`), so the cost is bounded by the image and the volume, never by the
  zoom.  Both give the same image (to float rounding; tested).

:func:`plan_cost` predicts bytes and seconds from a plan before anything is allocated.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from . import chirpz
from . import voxel_model as _vm
from .prep_plan import smooth_len
from .shading import channel_coefficients, half_diagonal

_TAIL_MARGIN = 8  # pixels beyond the projected extent, for the band-limited tails
#: the "window" method is used where the FFT path would need more than this many bytes and the
#: window path less than half of them (:func:`_prefer_window`)
WINDOW_BYTES = 32 << 20


def sine_frequency(c: float, R: float) -> float:
    """f0 of the sine depth cue d(t) = cos(2 pi f0 (t + R)): d(-R) = 1 and d(R) = 1 - c."""
    return math.acos(1.0 - c) / (4.0 * math.pi * R)


@dataclass
class Term:
    """One slice to extract: its offset from the origin and the per-sample coefficients."""

    shift: np.ndarray  # grid cells (x, y, z)
    phase: complex  # this term's constant factor
    c0: float
    c1: float
    l0: np.ndarray  # shift . Lc per channel (the moment at the shifted position)


@dataclass
class ViewPlan:
    """One view's slice, grid and output (see the module docstring)."""

    method: str  # "fft" | "window"
    size: tuple  # (My, Mx) of the image
    nch: int
    Ly: int  # the periodic grid
    Lx: int
    oy: int  # image pixel of the grid's pixel 0 (the grid may be a window of the image)
    ox: int
    rows: int  # slice rows extracted (Ly for "fft", 2 kb + 1 for "window")
    cols: int  # slice columns extracted (Lx // 2 + 1, or ka)
    gu: np.ndarray
    gw: np.ndarray
    ea: np.ndarray  # phase per extracted column (times the global scale)
    eb: np.ndarray  # phase per extracted row
    vgrid: np.ndarray
    amb: np.ndarray
    cgrad: np.ndarray
    lu: np.ndarray
    lw: np.ndarray
    vl: np.ndarray
    terms: list = field(default_factory=list)
    model: str = "bandlimited"  # the voxel model (fvr_numba.voxel_model)
    blocks: list = field(default_factory=list)  # a voxel model's translates (voxel_model.Block)
    alpha: float = 0.0  # the pixel phase per column and per row (ea = gscale exp(2 pi i alpha a))
    beta: float = 0.0
    gscale: float = 1.0  # the global scale (voxel volume / pixel area)
    padded_xyz: tuple = ()  # the padded grid (x, y, z)


def zoom_tail(encoding, zoom: float) -> float:
    """The FFT tail of a view whose pixel is ``zoom`` times the spectrum's smallest spacing.

    Views at 1 or more take ``encoding.tail``; below it (the band limit's edge inside the
    image's band, where the periodised tails ring on every pixel: :func:`fvr_numba.aliasing.zoomed_tail_db`)
    the first entry of ``encoding.zoom_tails`` whose zoom is at most ``zoom`` -- the entry at the
    next smaller pixel, the conservative side -- and never less than ``encoding.tail``.  A
    spectrum without the table (older files, a fixed tail) gives ``encoding.tail`` everywhere.

    Parameters
    ----------
    encoding : fvr_numba.spectrum.Encoding
        The spectrum's encoding.
    zoom : float
        The view's pixel over the smallest spacing.

    Returns
    -------
    float
        The tail, a fraction of the image (:func:`grid_window`).
    """
    base = float(encoding.tail)
    table = getattr(encoding, "zoom_tails", ())
    if not table or not zoom < 1.0:
        return base
    return max(base, next((t for z, t in table if z <= zoom), table[-1][1]))


def grid_window(M: int, ext: float, tail: float, centre: float, odd: bool) -> tuple[int, int]:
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


def band_box(gu: np.ndarray, gw: np.ndarray, half: np.ndarray) -> tuple[float, float]:
    """max |a| and max |b| over the slice samples (a, b) whose grid position a gu + b gw lies in
    the box |g_k| <= half_k: the bounding box of a polygon, from its vertices."""
    lines = [(gu[k], gw[k], half[k]) for k in range(3) if abs(gu[k]) + abs(gw[k]) > 1e-300]
    amax = bmax = 0.0
    for i in range(len(lines)):
        for j in range(i + 1, len(lines)):
            (p, q, h), (r, s, t) = lines[i], lines[j]
            det = p * s - q * r
            if abs(det) < 1e-12 * (abs(p * s) + abs(q * r) + 1e-300):
                continue
            for sh in (h, -h):
                for st in (t, -t):
                    a = (sh * s - q * st) / det
                    b = (p * st - sh * r) / det
                    if all(abs(u * a + v * b) <= w * (1 + 1e-9) + 1e-9 for u, v, w in lines):
                        amax, bmax = max(amax, abs(a)), max(bmax, abs(b))
    return amax, bmax


#: The largest FFT tail of a voxel model's view (:mod:`fvr_numba.voxel_model`): its projection is
#: compact (the footprint and a voxel), so the band-limited model's long tails only cost it: the
#: full CThead at ``high`` (tail 8), voxel and trilinear views at tail 0.25 within -92.6 dB of
#: tail 8's, 0.12-0.71 s against 7-50 s (bench/RESULTS.md "bench.worst_views").
MODEL_TAIL = 0.25


def plan_view(
    spec,
    R,
    size,
    p,
    center,
    depth_cue,
    depth_cue_mode,
    ambient,
    lights,
    method="auto",
    model="bandlimited",
    tail: float | None = None,
) -> ViewPlan:
    """The plan of one view of ``spec`` (checked arguments; R the rotation, p the pixel size;
    ``tail`` the FFT tail, None: the spectrum's, ``spec.encoding.tail``; a channel view's is its
    outputs', :func:`fvr_numba.channel_render.view_tail`).  A band-limited view zoomed below the
    voxel takes at least its zoom's tail (:func:`zoom_tail`): its grid and cost follow.

    A voxel model other than "bandlimited" (:mod:`fvr_numba.voxel_model`) takes the "fft" path,
    on a grid that also holds the interpolated object's footprint (one voxel more per side), and
    lists its translates in ``blocks``."""
    My, Mx = size
    shape = spec.shape  # (nz, ny, nx)
    n_xyz = np.array([shape[2], shape[1], shape[0]], dtype=np.float64)
    N_xyz = np.array([spec.padded[2], spec.padded[1], spec.padded[0]], dtype=np.float64)
    sp = np.array([spec.spacing[2], spec.spacing[1], spec.spacing[0]], dtype=np.float64)
    U, W, V = R[:, 0], R[:, 1], R[:, 2]
    ext_u = float(np.sum(np.abs(U) * n_xyz * sp)) / p
    ext_w = float(np.sum(np.abs(W) * n_xyz * sp)) / p
    tail = spec.encoding.tail if tail is None else float(tail)
    if model == "bandlimited" and p < min(spec.spacing):  # (a channel view's own tail stands at 1 and above)
        tail = max(tail, zoom_tail(spec.encoding, p / min(spec.spacing)))
    if model != "bandlimited":  # the tent (or box) reaches a voxel (half a voxel) past the samples
        tail = min(tail, MODEL_TAIL)  # (so its projection needs no long tail)
        method = "fft"
        ext_u += 2.0 * float(np.sum(np.abs(U) * sp)) / p
        ext_w += 2.0 * float(np.sum(np.abs(W) * sp)) / p
    cu, cw = center
    Lx, ox = grid_window(Mx, ext_u, tail, (Mx - 1) / 2.0 - cu / p, odd=False)
    Ly, oy = grid_window(My, ext_w, tail, (My - 1) / 2.0 - cw / p, odd=True)
    # a physical frequency sigma (cycles per unit length) is voxel frequency sp * sigma, grid
    # cell N * sp * sigma; the physical transform is the DTFT times the voxel volume
    gsc = N_xyz * sp
    gu = gsc * U / (Lx * p)
    gw = gsc * W / (Ly * p)
    # half-voxel offset of even sizes: centred coordinate = (index - n//2) + delta (physical: sp*delta)
    delta = (np.floor(n_xyz / 2) - (n_xyz - 1) / 2) * sp
    alpha = (ox - (Mx - 1) / 2.0 - float(U @ delta) / p + cu / p) / Lx
    beta = (oy - (My - 1) / 2.0 - float(W @ delta) / p + cw / p) / Ly
    amb, cgrad, Lc = channel_coefficients(R, ambient, lights)
    su = U / (Lx * p)
    sw = W / (Ly * p)
    lu, lw, vl = Lc @ su, Lc @ sw, Lc @ V
    terms = _terms(shape, spec.spacing, V, delta, gsc, Lc, depth_cue, depth_cue_mode, len(amb))
    plan = ViewPlan(
        "fft",
        (My, Mx),
        len(amb),
        Ly,
        Lx,
        oy,
        ox,
        Ly,
        Lx // 2 + 1,
        gu,
        gw,
        None,
        None,
        gsc * V,
        amb,
        cgrad,
        lu,
        lw,
        vl,
        terms,
    )
    window = _window_block(plan, N_xyz) if method in ("auto", "window") else None
    if window is not None and (method == "window" or _prefer_window(plan, window, spec)):
        plan = window
    if plan.method == "window":
        kb = plan.rows // 2
        bfreq = np.concatenate([np.arange(kb + 1), np.arange(-kb, 0)])
    else:
        bfreq = np.where(np.arange(Ly) < Ly - Ly // 2, np.arange(Ly), np.arange(Ly) - Ly)
    plan.ea = np.exp(2j * np.pi * alpha * np.arange(plan.cols)) * (float(np.prod(sp)) / (p * p))
    plan.eb = np.exp(2j * np.pi * beta * bfreq)
    plan.alpha, plan.beta, plan.gscale = float(alpha), float(beta), float(np.prod(sp)) / (p * p)
    plan.padded_xyz = tuple(float(v) for v in N_xyz)
    if model != "bandlimited":
        plan.model = model
        plan.blocks = _vm.model_blocks(model, gu, gw, N_xyz)
    return plan


def _window_block(plan: ViewPlan, N_xyz) -> ViewPlan | None:
    """The "window" layout of ``plan``: the samples inside the spectrum's box (shifted by the sine
    cue's offsets), a block of 2 kb + 1 rows (b = 0..kb, -kb..-1) and ka columns with the Nyquist
    column out; None where the grid is a window of the image or the block is (nearly) the grid."""
    shift = np.max(np.abs([t.shift for t in plan.terms]), axis=0)
    amax, bmax = band_box(plan.gu, plan.gw, 0.5 * N_xyz + shift)
    kb, ka = int(math.floor(bmax)) + 1, int(math.floor(amax)) + 2
    if plan.oy or plan.ox or 2 * kb + 1 >= plan.Ly or ka >= plan.Lx // 2:
        return None
    return dataclasses.replace(plan, method="window", rows=2 * kb + 1, cols=ka)


def _prefer_window(fft: ViewPlan, window: ViewPlan, spec) -> bool:
    """The window path where the FFT path would hold more than :data:`WINDOW_BYTES` and the
    window path less than half of that; the FFT path otherwise (every unmagnified view, and
    magnified ones that are small anyway: there it is as cheap).  So no view costs more than
    WINDOW_BYTES beyond what its image and the volume's band need, whatever the zoom."""
    a = plan_cost(fft, spec).nbytes
    return a > WINDOW_BYTES and plan_cost(window, spec).nbytes < 0.5 * a


def _terms(shape, spacing, V, delta, gsc, Lc, c, mode, nch) -> list[Term]:
    """The slices a depth cue needs: one (linear, or none) or two (sine: the slice at +-f0 V)."""
    Rh = half_diagonal(shape, spacing)
    if mode == "sine" and c > 0:
        # d(t) = cos(2 pi f0 (t + R)) = Re e^{i theta}: F{f d} = (e^{i phi} F(s - f0 V) + e^{-i phi} F(s + f0 V))/2
        f0 = sine_frequency(c, Rh)
        out = []
        for sgn in (-1.0, 1.0):
            shift_s = sgn * f0 * V  # cycles per unit length
            phase = np.exp(-1j * sgn * 2 * np.pi * f0 * Rh) * np.exp(-2j * np.pi * float(shift_s @ delta))
            out.append(Term(gsc * shift_s, complex(0.5 * phase), 1.0, 0.0, Lc @ shift_s))
        return out
    # d(x) = 1 - c (V.x + R)/(2R) = c0 + c1 V.x  (H' = H * D, eq. 5)
    c0 = 1.0 - 0.5 * c
    c1 = -c / (2.0 * Rh)
    c0_int = c0 + c1 * float(V @ delta)  # the spectrum is stored for integer coordinates
    return [Term(np.zeros(3), 1.0 + 0j, c0_int, c1, np.zeros(nch))]


# ----------------------------------------------------------------------------- cost
#: The time model (seconds per unit), fitted on this project's 2-core machine by
#: ``python -m bench.render_cost`` (bench/RESULTS.md): per extracted slice sample inside the
#: spectrum's box, per large-filter tap, per sample outside it (a bounds test), per FFT point
#: and log2, and a fixed cost per view.
SEC_PER_SAMPLE = 2.0e-9
SEC_PER_TAP = 0.35e-9
SEC_PER_EMPTY = 0.6e-9
SEC_PER_FFT_POINT_LOG = 0.45e-9
SEC_PER_VIEW = 2e-4
#: a voxel model's fold per block sample (kernels/fold.py: its weight, phase and the two adds):
#: an estimate from the operation count (about 40 float64 operations, serial), not fitted
SEC_PER_MODEL_SAMPLE = 10e-9
#: each further output of a channel view's fold per block sample (two complex multiply-adds)
SEC_PER_MODEL_OUTPUT = 2e-9


@dataclass(frozen=True)
class RenderCost:
    """What one view costs, predicted from its plan before anything is allocated.

    ``nbytes`` is the peak of the arrays the render allocates (slices, FFT buffers, the image);
    ``seconds`` the predicted wall time on this project's 2-core machine (a model fitted to
    ``python -m bench.render_cost``; other machines scale with their speed); ``grid`` the
    periodic image grid (rows, columns); ``slice`` the slice samples extracted (rows, columns; for a voxel model (samples, 1));
    ``method`` "fft" or "window" (:mod:`fvr_numba.planning`)."""

    method: str
    grid: tuple
    slice: tuple
    nbytes: int
    seconds: float


def plan_cost(plan: ViewPlan, spec, adaptive: bool = True, arrays: int | None = None) -> RenderCost:
    """Bytes and seconds of rendering ``plan`` (see :class:`RenderCost`); ``arrays``: the
    stored arrays a channel view interpolates (those with a non-zero coefficient,
    :mod:`fvr_numba.channel_render`: one pass over the slice, positions and filter weights once
    per sample, each array's taps), None for a plain view."""
    if plan.model != "bandlimited":
        return _model_cost(plan, spec, arrays)
    My, Mx = plan.size
    nch, nt = plan.nch, len(plan.terms)
    S = plan.rows * plan.cols * nch * 8  # one slice (complex64)
    slices = S * (3 if nt > 1 else 1)  # two terms: both and their sum
    image = My * Mx * nch * 4
    if plan.method == "fft":
        grid = plan.Ly * plan.Lx * nch * 4
        peak = max(slices, 2 * S + grid) + image
        n_fft = plan.Ly * plan.Lx
        fft_s = SEC_PER_FFT_POINT_LOG * n_fft * math.log2(max(2, n_fft)) * nch
    else:
        peak = _window_peak(plan, S, slices, image)
        p1, p2 = chirpz.fft_len(plan.rows, My), chirpz.fft_len(plan.cols, Mx)
        fft_s = 3 * SEC_PER_FFT_POINT_LOG * (plan.cols * nch * p1 * math.log2(p1) + My * nch * p2 * math.log2(p2))
    inside = _band_samples(plan, spec)
    W = spec.filter.width
    taps = W**3 * (2 if spec.grad is not None and np.any(plan.cgrad != 0) else 1)
    total = plan.rows * plan.cols
    ext_s = nt * (inside * (SEC_PER_SAMPLE + SEC_PER_TAP * taps) + (total - inside) * SEC_PER_EMPTY)
    if arrays is not None:  # a channel view: one pass, each sample's taps in every array used
        taps = W**3 * max(1, arrays)
        ext_s = nt * (inside * (SEC_PER_SAMPLE + SEC_PER_TAP * taps) + (total - inside) * SEC_PER_EMPTY)
    return RenderCost(
        plan.method,
        (plan.Ly, plan.Lx),
        (plan.rows, plan.cols),
        int(peak),
        float(SEC_PER_VIEW + ext_s + fft_s),
    )


def _model_cost(plan: ViewPlan, spec, arrays: int | None = None) -> RenderCost:
    """A voxel model's view (:mod:`fvr_numba.voxel_model`): every block's samples extracted (all
    counted as inside the box: an upper bound) from each of the ``arrays`` stored arrays (a
    channel view's; None: D alone), weighted and folded into each of the plan's ``nch`` outputs'
    full complex128 spectra (:mod:`fvr_numba.kernels.fold`), then one real inverse FFT per
    output.  Peak: the folded spectra with the largest block's kernel output (complex64) or with
    their halves (complex64), then the halves with the FFT's grid and the image, then a channel
    view's finish (the image, its (C, H, W) copy and a DRR's transmission)."""
    My, Mx = plan.size
    nout = plan.nch
    n = _vm.block_samples(plan.blocks)
    big = max((b.na * b.nb for b in plan.blocks), default=0)
    fold = plan.Ly * plan.Lx * 16 * nout
    half = plan.Ly * (plan.Lx // 2 + 1) * 8 * nout
    grid = plan.Ly * plan.Lx * 4 * nout
    image = My * Mx * 4 * nout
    finish = 0 if arrays is None else 2 * image + My * Mx * 4
    # + the kernel's small arrays (64 KiB) and the largest block's phases and ones (complex128, with
    # their temporaries) and the grid's frequencies: a 375^2 grid's took 66 KiB
    side = max((b.na + b.nb for b in plan.blocks), default=0)
    small = (64 << 10) + 64 * side + 16 * (plan.Ly + plan.Lx)
    peak = max(fold + max(big * 8 * nout, half), half + grid + image, finish) + small
    taps = spec.filter.width**3 * (1 if arrays is None else max(1, arrays))
    n_fft = plan.Ly * plan.Lx
    sec = (
        SEC_PER_VIEW
        + n * (SEC_PER_SAMPLE + SEC_PER_TAP * taps + SEC_PER_MODEL_SAMPLE + SEC_PER_MODEL_OUTPUT * (nout - 1))
        + SEC_PER_FFT_POINT_LOG * n_fft * math.log2(max(2, n_fft)) * nout
    )
    return RenderCost(plan.method, (plan.Ly, plan.Lx), (n, 1), int(peak), float(sec))


def _window_peak(plan: ViewPlan, S: int, slices: int, image: int) -> int:
    """Peak bytes of the window path (rendering._invert): the slice S (complex64) stays, its
    complex128 copy 2S (with the reordered S while it is made), then the rows' transform T
    (My x cols x nch complex128) from it, then the image from T in blocks of rows."""
    My, Mx = plan.size
    nch = plan.nch
    mid = My * plan.cols * nch * 16
    stage1 = 3 * S + chirpz.window_bytes(plan.rows, My, plan.cols * nch)
    rows2 = chirpz.rows_per_block(plan.cols, Mx, nch, My)
    stage2 = mid + image + chirpz.window_bytes(plan.cols, Mx, rows2 * nch) + rows2 * Mx * nch * 8
    return max(slices, 4 * S, stage1, S + stage2)


def _band_samples(plan: ViewPlan, spec) -> int:
    """How many of the extracted samples lie inside the spectrum's box (an upper bound: the
    band's bounding box in slice samples, at most the slice)."""
    N = np.array([spec.padded[2], spec.padded[1], spec.padded[0]], dtype=np.float64)
    amax, bmax = band_box(plan.gu, plan.gw, 0.5 * N)
    a = min(plan.cols, int(amax) + 2)
    b = min(plan.rows, 2 * int(bmax) + 3)
    return a * b
