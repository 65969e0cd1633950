"""``render``: one view of a prepared spectrum (slice extraction + inverse real FFT + crop)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from . import filters
from ._jit import parallel_section
from .kernels import slice as KS
from .preparation import smooth_len
from .spectrum import Spectrum
from .validate import check_real, check_size, check_vector3
from .view import View, as_view

MAX_LIGHTS = 8
_WORKERS = 1  # a 512^2 inverse FFT does not profit from a second thread here (measured)
_TAIL_MARGIN = 8  # pixels beyond the projected extent, for the band-limited tails


@dataclass(frozen=True)
class Light:
    """A hemispherical light (eq. 8).

    ``direction`` is in view coordinates (right, up, toward the viewer) and points toward the
    light; ``color`` is linear RGB and carries the light's strength.
    """

    direction: tuple = (1.0, 0.0, 0.0)
    color: tuple = (1.0, 1.0, 1.0)

    def __post_init__(self):
        d = check_vector3("Light.direction", self.direction, nonzero=True)
        c = check_vector3("Light.color", self.color, nonneg=True)
        object.__setattr__(self, "direction", tuple(d / np.linalg.norm(d)))
        object.__setattr__(self, "color", tuple(c))

    def world(self, R: np.ndarray) -> np.ndarray:
        """L = r U - u W - t V (unit, world x, y, z): image rows run down, V away from the eye."""
        r, u, t = self.direction
        L = r * R[:, 0] - u * R[:, 1] - t * R[:, 2]
        return L / np.linalg.norm(L)


def default_size(shape, pixel_size: float = 1.0) -> tuple[int, int]:
    """The volume's diagonal extent in pixels: no view of it is cut off."""
    d = int(math.ceil(math.sqrt(sum(n * n for n in shape)) / pixel_size))
    return d, d


def _fft_len(n: int, odd: bool) -> int:
    return smooth_len(n, odd=odd)


@dataclass
class _Plan:
    """Everything per view that the kernel needs, computed once in Python (O(L) work)."""

    Ly: int
    Lx: int
    gu: np.ndarray
    gw: np.ndarray
    ea: np.ndarray
    eb: np.ndarray
    c0: float
    c1: float
    vgrid: np.ndarray
    amb: np.ndarray
    cgrad: np.ndarray
    lu: np.ndarray
    lw: np.ndarray
    vl: np.ndarray


def _ambient(ambient, lights) -> np.ndarray | None:
    if ambient is None:
        return None
    if isinstance(ambient, (int, float, np.integer, np.floating)) and not isinstance(ambient, bool):
        a = check_real("ambient", ambient, lo=0.0)
        return np.array([a, a, a])
    return check_vector3("ambient", ambient, nonneg=True)


def _plan(spec: Spectrum, R, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights) -> _Plan:
    My, Mx = size
    p = pixel_size
    shape = spec.shape  # (nz, ny, nx)
    n_xyz = np.array([shape[2], shape[1], shape[0]], dtype=np.float64)
    N_xyz = np.array([spec.padded[2], spec.padded[1], spec.padded[0]], dtype=np.float64)
    U, W, V = R[:, 0], R[:, 1], R[:, 2]
    ext_u = float(np.sum(np.abs(U) * n_xyz)) / p
    ext_w = float(np.sum(np.abs(W) * n_xyz)) / p
    tail = filters.tail_fraction(spec.quality)
    # the FFT covers the image and the projected extent plus room for the band-limited tails
    Lx = _fft_len(max(Mx, math.ceil(ext_u + tail * max(Mx, ext_u)) + _TAIL_MARGIN), odd=False)
    Ly = _fft_len(max(My, math.ceil(ext_w + tail * max(My, ext_w)) + _TAIL_MARGIN), odd=True)
    gu = N_xyz * U / (Lx * p)
    gw = N_xyz * W / (Ly * p)
    # half-voxel offset of even sizes: centred coordinate = (index - n//2) + delta
    delta = np.floor(n_xyz / 2) - (n_xyz - 1) / 2
    cu, cw = center
    alpha = (-(Mx - 1) / 2.0 - float(U @ delta) / p + cu / p) / Lx
    beta = (-(My - 1) / 2.0 - float(W @ delta) / p + cw / p) / Ly
    a = np.arange(Lx // 2 + 1)
    bfreq = np.where(np.arange(Ly) < Ly - Ly // 2, np.arange(Ly), np.arange(Ly) - Ly)
    ea = np.exp(2j * np.pi * alpha * a) / (p * p)
    eb = np.exp(2j * np.pi * beta * bfreq)
    # depth cue d(x) = 1 - c (V.x + R)/(2R) = c0 + c1 V.x  (H' = H * D, eq. 5)
    c = depth_cue
    Rhalf = 0.5 * float(np.linalg.norm(n_xyz - 1.0))
    Rhalf = max(Rhalf, 0.5)
    c0 = 1.0 - 0.5 * c
    c1 = -c / (2.0 * Rhalf)
    c0_int = c0 + c1 * float(V @ delta)  # the spectrum is stored for integer coordinates
    vgrid = N_xyz * V
    # channels
    su = U / (Lx * p)
    sw = W / (Ly * p)
    amb = _ambient(ambient, lights)
    if lights:
        amb = np.zeros(3) if amb is None else amb
        Lc = np.zeros((3, 3))
        cg = np.zeros(3)
        for light in lights:
            Lw = light.world(R)
            col = np.asarray(light.color)
            Lc += col[:, None] * Lw[None, :]
            cg += 0.5 * col
        lu, lw, vl = Lc @ su, Lc @ sw, Lc @ V
        cgrad = cg
    elif amb is not None:
        cgrad = np.zeros(3)
        lu = lw = vl = np.zeros(3)
    else:
        amb = np.ones(1)
        cgrad = np.zeros(1)
        lu = lw = vl = np.zeros(1)
    return _Plan(Ly, Lx, gu, gw, ea, eb, c0_int, c1, vgrid, amb, cgrad, lu, lw, vl)


def _check_lights(lights, spec: Spectrum):
    if lights is None:
        return []
    if isinstance(lights, Light):
        lights = [lights]
    lights = list(lights)
    if len(lights) > MAX_LIGHTS:
        raise ValueError(f"at most {MAX_LIGHTS} lights are supported, got {len(lights)}")
    for light in lights:
        if not isinstance(light, Light):
            raise TypeError(f"lights must be fvr_numba.Light objects, got {light!r}")
    if lights and not spec.shading:
        raise ValueError("lights need the |grad f| spectrum: prepare the volume with shading=True")
    return lights


def _check_common(spec, view, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights, preview):
    if not isinstance(spec, Spectrum):
        raise TypeError(f"expected a Spectrum from fvr_numba.prepare, got {type(spec).__name__}")
    view = as_view(view)
    p = 1.0 if pixel_size is None else check_real("pixel_size", pixel_size, lo=0.0, lo_open=True)
    size = check_size(size, default_size(spec.shape, p))
    cen = check_vector3("center", (*center, 0.0) if center is not None else (0, 0, 0))[:2] if center is not None else np.zeros(2)
    c = check_real("depth_cue", depth_cue, lo=0.0, hi=1.0)
    if depth_cue_mode not in ("linear",):
        raise ValueError(f"depth_cue_mode must be 'linear', got {depth_cue_mode!r}")
    lights = _check_lights(lights, spec)
    amb = _ambient(ambient, lights)  # validates
    del amb
    if preview not in (False, True):
        raise TypeError(f"preview must be True or False, got {preview!r}")
    return view, size, p, (float(cen[0]), float(cen[1])), c, lights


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
):
    """Render one orthographic view as line integrals through the band-limited volume.

    Pixel (row j, column i) of the (My, Mx) image lies at u = (i - (Mx-1)/2) * pixel_size along
    U and v = (j - (My-1)/2) * pixel_size along W; its value is the integral, in voxel units, of
    the band-limited volume along u U + v W + t V.  ``size`` defaults to the volume's diagonal.

    With ``lights`` (needs ``prepare(shading=True)``) or ``ambient`` the result is RGB
    (My, Mx, 3): I_ch = ambient_ch P[f] + sum_i color_i,ch (P[|grad f|] - P[grad f . L_i]) / 2.
    ``depth_cue`` c in [0, 1] weights each voxel by 1 - c (V.x + R) / (2R).

    ``preview=True`` is the paper's low-resolution preview: only the central part of the slice
    (half the frequencies per axis) is extracted, and the image is returned *small*, at half
    the pixels per axis ((My+1)//2, (Mx+1)//2) with twice the pixel size, covering the same
    field of view.

    ``stats=True`` returns ``(img, stats)`` with the filtering counts of the paper's Table 1.
    """
    view, size, p, cen, c, lights = _check_common(
        spec, view, size, pixel_size, center, depth_cue, depth_cue_mode, ambient, lights, preview
    )
    if preview:
        size = ((size[0] + 1) // 2, (size[1] + 1) // 2)
        p = 2.0 * p
    R = view.matrix
    plan = _plan(spec, R, size, p, cen, c, depth_cue_mode, ambient, lights)
    img, st = _execute(spec, plan, size, adaptive)
    if stats:
        return img, st
    return img


def _execute(spec: Spectrum, plan: _Plan, size, adaptive: bool):
    nch = len(plan.amb)
    flt = spec.filter
    tab, dtab = filters.tables(flt)
    out = np.empty((nch, plan.Ly, plan.Lx // 2 + 1), dtype=np.complex64)
    is16 = spec.storage == "float16"
    grad = spec.grad if spec.grad is not None else spec.data[:1]
    has2 = bool(np.any(plan.cgrad != 0)) and spec.grad is not None
    with parallel_section():
        counts = KS._extract(
            spec.data, grad, is16, has2, 1.0 / spec.scale, 1.0 / spec.grad_scale,
            np.asarray(spec.padded, dtype=np.int64), spec.row_stride,
            plan.gu, plan.gw, plan.ea, plan.eb,
            tab, dtab, float(filters.TABLE_RES), flt.width, bool(adaptive and spec.adaptive_db is not None),
            float(spec.info.get("threshold_stored", 0.0)),
            plan.c0, plan.c1, plan.vgrid,
            plan.amb.astype(np.float64), plan.cgrad.astype(np.float64),
            np.asarray(plan.lu, np.float64), np.asarray(plan.lw, np.float64), np.asarray(plan.vl, np.float64),
            out,
        )
    My, Mx = size
    imgs = sfft.irfft2(out, s=(plan.Ly, plan.Lx), axes=(-2, -1), workers=_WORKERS)
    img = np.ascontiguousarray(imgs[:, :My, :Mx], dtype=np.float32)
    c = counts.sum(axis=0)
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
        return img[0], st
    return np.moveaxis(img, 0, -1).copy(), st


def render_many(spec: Spectrum, views, size=None, **kw) -> np.ndarray:
    """Render a batch of views (DRR-style) into one (N, My, Mx) or (N, My, Mx, 3) array."""
    views = [as_view(v) for v in views]
    if not views:
        raise ValueError("views is empty")
    if kw.get("stats"):
        raise ValueError("render_many does not return stats; call render per view")
    first = render(spec, views[0], size, **kw)
    out = np.empty((len(views),) + first.shape, dtype=np.float32)
    out[0] = first
    for k, v in enumerate(views[1:], start=1):
        out[k] = render(spec, v, size, **kw)
    return out
