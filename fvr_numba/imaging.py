"""From a rendered float image to 8-bit pixels and PNG / WebP / JPEG bytes.

The renderer returns line integrals P (float32, (My, Mx) or (My, Mx, 3) when lit).  Display is:

1. a window [lo, hi] — ``"auto"`` takes robust percentiles of the image (0.5 % and 99.8 %),
   shared by the three channels of an RGB image so colours keep their balance (and, for RGB,
   lo >= 0: reflected light is never negative, so band-limited undershoot stays black);
2. ``mode="line"``: t = (P - lo) / (hi - lo), clipped to [0, 1];
   ``mode="xray"``: the radiograph look t = exp(-k (P - lo)), the fraction of an X-ray beam
   that passes; ``k`` defaults to ln(1/0.03) / (hi - lo), so the window's top transmits 3 %;
   ``mode="drr"``: the image is a physical DRR's transmitted fraction I/I0 in (0, 1]
   (``render(drr=True)``), shown as a digital radiograph is after its log transform,
   attenuation bright (bone white, air black): t = ln(hi / I) / ln(hi / lo), clipped -- the
   attenuation -ln(I/I0) linearly between the window's ends, which are in I/I0 units
   (0 < lo < hi <= 1); ``"auto"`` takes them from the image (:func:`drr_window`: its 0.5 %
   and 99.8 % percentiles of I/I0, so the most transmitted rays are black and the most
   attenuated white); ``invert`` shows the beam (air white);
3. ``gamma``: t ** (1 / gamma) (gamma > 1 brightens mid-tones), then ``invert``: 1 - t;
4. 8-bit, and an encoder.

Encoder settings were measured on this project's 512 x 512 frames of the demo head (Pillow 13,
one core): PNG compress_level 1 costs 3 ms grey / 9 ms RGB against 10 / 29 ms at level 6 for
files only ~25 % larger, so full frames use level 1; JPEG (quality 85) takes 0.3-0.5 ms and
WebP (method 0) about 3 ms, so preview frames use JPEG.  PNG is written here (:func:`_png`:
the Up filter on every row, zlib level 1), because Pillow's per-row filter search cost as much
as the compression: 1.0 ms grey / 3.4 ms RGB against Pillow's 2.2 / 7.1 ms on a 512^2 CT
frame, for files 1.5-3.5 % larger (JPEG and WebP stay Pillow's).
"""

from __future__ import annotations

import io
import math
import struct
import zlib

import numpy as np

# the text parsers live in .parsing (shared by the CLI and the HTTP query); their old names stay here
from . import _compat
from .parsing import COLORS, DIRECTIONS, parse_color, parse_direction, parse_lights, parse_window  # noqa: F401

#: PNG zlib level for full frames (see the module docstring for the measurements).
PNG_COMPRESS_LEVEL = 1
JPEG_QUALITY = 85
WEBP_QUALITY = 80
#: Transmission at the top of the window in x-ray mode when ``k`` is automatic.
XRAY_FLOOR = 0.03
AUTO_PERCENTILES = (0.5, 99.8)
#: Pixels the automatic window looks at: a larger image is subsampled on a regular grid (the
#: percentiles of 65k pixels are as good for display, and np.percentile of a 512^2 frame took
#: 1.2 ms, a third of the display step).
AUTO_SAMPLES = 1 << 16

MEDIA_TYPES = {"png": "image/png", "webp": "image/webp", "jpg": "image/jpeg", "jpeg": "image/jpeg", "gif": "image/gif"}
MODES = ("line", "xray", "drr")
#: The automatic window of ``mode="drr"`` of an image with no spread (a constant I/I0), and the
#: smallest lo a DRR window takes (the log scale needs lo > 0).
DRR_WINDOW = (0.0, 1.0)
DRR_MIN = float(np.finfo(np.float32).tiny)


def auto_window(img: np.ndarray) -> tuple[float, float]:
    """Robust (lo, hi) of an image: its 0.5 and 99.8 percentiles (every channel together)."""
    a = np.asarray(img)
    rgb = a.ndim in (3, 4) and a.shape[-1] == 3 and (a.ndim == 4 or a.shape[0] > 3)
    ay = a.ndim - (3 if rgb else 2)  # the image rows' axis: (H, W), (H, W, 3), (N, H, W), (N, H, W, 3)
    if ay >= 0 and a.size > AUTO_SAMPLES * (3 if rgb else 1):
        s = math.ceil(math.sqrt(a.size / (3 if rgb else 1) / AUTO_SAMPLES))
        idx = [slice(None)] * a.ndim
        idx[ay] = idx[ay + 1] = slice(None, None, s)
        a = a[tuple(idx)]
    a = a[np.isfinite(a)] if not np.isfinite(a).all() else a.ravel()
    if a.size == 0:
        return 0.0, 1.0
    # numpy's "linear" percentiles from a sorted copy: np.sort is vectorised (AVX-512 on this
    # machine) and 4x faster than the partition np.percentile uses (0.2 vs 0.9 ms at 65k)
    v = np.sort(a)
    n = v.size
    lo, hi = (
        float(v[int(q)]) + (q - int(q)) * (float(v[min(int(q) + 1, n - 1)]) - float(v[int(q)]))
        for q in (pc / 100.0 * (n - 1) for pc in AUTO_PERCENTILES)
    )
    if not hi > lo:
        hi = lo + max(abs(lo) * 1e-6, 1e-12)
        if hi == lo:
            hi = lo + 1.0
    return lo, hi


def drr_window(img: np.ndarray) -> tuple[float, float]:
    """The automatic window of a DRR's I/I0 (``mode="drr"``): (lo, hi) = its 0.5 % and 99.8 %
    percentiles (:func:`auto_window`), with lo >= :data:`DRR_MIN` and hi <= 1, shown on the log
    scale (:func:`to_unit`).  A whole head's projection gets hi = 1 (the air around it, black)
    and lo its most attenuated rays (white); a crop inside the body is stretched alike."""
    lo, hi = auto_window(img)
    hi = min(max(hi, DRR_MIN), 1.0)
    lo = min(max(lo, DRR_MIN), hi)
    if not hi > lo:
        lo = max(DRR_MIN, hi * 0.5)
    return lo, hi


def to_unit(
    img, *, window="auto", gamma: float = 1.0, invert: bool = False, mode: str = "line", k: float | None = None
):
    """Float image -> display values in [0, 1] (float32) and a dict of what was used."""
    a = np.asarray(img, dtype=np.float32)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {a.shape}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    if not np.isfinite(a).all():
        a = np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0)
    win = parse_window(window)
    if win == "auto" and mode == "drr":
        lo, hi = drr_window(a)
    elif win == "auto":
        lo, hi = auto_window(a)
        if a.ndim == 3 and hi > 0.0:
            lo = max(lo, 0.0)  # lit light is never negative: band-limited undershoot stays black
    else:
        lo, hi = win
    info = {"window": (lo, hi), "mode": mode}
    if mode == "line":
        t = (a - np.float32(lo)) * np.float32(1.0 / (hi - lo))
        np.clip(t, 0.0, 1.0, out=t)
    elif mode == "drr":  # the log image, attenuation bright: full transmission (air) is black
        lo_, hi_ = max(float(lo), DRR_MIN), max(float(hi), DRR_MIN)
        if not hi_ > lo_:
            raise ValueError(f"a DRR's window is in I/I0 units, 0 < lo < hi <= 1; got {lo:g},{hi:g}")
        t = np.maximum(a, np.float32(DRR_MIN))
        np.log(t, out=t)
        t = (np.float32(math.log(hi_)) - t) * np.float32(1.0 / math.log(hi_ / lo_))
        np.clip(t, 0.0, 1.0, out=t)
    else:
        if k is None:
            k = math.log(1.0 / XRAY_FLOOR) / (hi - lo)
        elif not (math.isfinite(k) and k > 0):
            raise ValueError(f"k must be a positive number, got {k!r}")
        info["k"] = float(k)
        t = a - np.float32(lo)
        np.maximum(t, 0.0, out=t)
        t *= np.float32(-k)
        np.exp(t, out=t)
    if gamma != 1.0:
        np.power(t, np.float32(1.0 / gamma), out=t)
    if invert:
        np.subtract(np.float32(1.0), t, out=t)
    return t, info


def to_uint8(img, **kw):
    """Float image -> (uint8 image, info); keywords as :func:`to_unit`."""
    t, info = to_unit(img, **kw)
    t *= np.float32(255.0)
    t += np.float32(0.5)
    return t.astype(np.uint8), info


def _png(px: np.ndarray, level: int) -> bytes:
    """8-bit grey (H, W) or RGB (H, W, 3) -> PNG bytes, every row with the Up filter.

    Pillow's PNG writer picks a filter per row by trying them all, which cost more than the
    compression itself at level 1 (2.2 ms of a 512^2 grey frame, against 1.0 ms for numpy's
    row difference plus zlib here, for files 1.5-3.5 % larger)."""
    h, w = px.shape[:2]
    rows = px.reshape(h, -1)
    f = np.empty((h, rows.shape[1] + 1), dtype=np.uint8)
    f[:, 0] = 2  # Up: the difference to the row above (the first row's "above" is zeros)
    f[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=f[1:, 1:])  # modulo 256, as PNG defines it

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0 if px.ndim == 2 else 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(f.tobytes(), level))
        + chunk(b"IEND", b"")
    )


def encode(
    pixels: np.ndarray,
    fmt: str = "png",
    *,
    jpeg_quality: int | None = None,
    compress_level: int = PNG_COMPRESS_LEVEL,
    quality=_compat._MISSING,
) -> bytes:
    """uint8 (H, W) grey or (H, W, 3) RGB -> encoded bytes (``png``, ``webp``, ``jpg``).

    ``jpeg_quality`` (1..100) is the lossy encoders' quality (JPEG and WebP; default
    :data:`JPEG_QUALITY`, :data:`WEBP_QUALITY`); ``quality=`` is its deprecated spelling."""
    jpeg_quality = _compat.renamed("encode", "quality", "jpeg_quality", quality, jpeg_quality)
    fmt = fmt.lower()
    if fmt not in MEDIA_TYPES or fmt == "gif":
        raise ValueError(f"format must be png, webp or jpg, got {fmt!r}")
    px = np.ascontiguousarray(pixels, dtype=np.uint8)
    if fmt == "png":
        return _png(px, int(compress_level))
    from PIL import Image  # the lossy formats only (PNG is written here)

    im = Image.fromarray(px, mode="L" if px.ndim == 2 else "RGB")
    bio = io.BytesIO()
    if fmt == "webp":
        im.save(bio, format="WEBP", quality=int(jpeg_quality or WEBP_QUALITY), method=0)
    else:
        im.save(bio, format="JPEG", quality=int(jpeg_quality or JPEG_QUALITY))
    return bio.getvalue()


def render_image(
    array,
    fmt: str = "png",
    *,
    window="auto",
    gamma: float = 1.0,
    invert: bool = False,
    mode: str = "line",
    k: float | None = None,
    jpeg_quality: int | None = None,
    return_info: bool = False,
    quality=_compat._MISSING,
):
    """The pure display function: float image -> ``(bytes, media_type)``.

    With ``return_info=True`` returns ``(bytes, media_type, info)`` where ``info`` holds the
    window used (useful to show the automatic window) and ``k`` in x-ray mode.
    ``jpeg_quality``: the JPEG/WebP quality (``quality=`` is its deprecated spelling).
    """
    jpeg_quality = _compat.renamed("render_image", "quality", "jpeg_quality", quality, jpeg_quality)
    px, info = to_uint8(array, window=window, gamma=gamma, invert=invert, mode=mode, k=k)
    data = encode(px, fmt, jpeg_quality=jpeg_quality)
    media = MEDIA_TYPES[fmt.lower()]
    if return_info:
        return data, media, info
    return data, media


def npy_bytes(array) -> bytes:
    """A float image as the bytes of a ``.npy`` file (float32, C order): the line integrals for
    users who measure on them rather than look at them."""
    bio = io.BytesIO()
    np.save(bio, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
    return bio.getvalue()


def gif_bytes(frames, *, duration_ms: int = 80, loop: int = 0) -> bytes:
    """uint8 frames (grey or RGB, same shape) -> an animated GIF."""
    from PIL import Image

    ims = []
    for f in frames:
        f = np.ascontiguousarray(f, dtype=np.uint8)
        if f.ndim == 2:
            ims.append(Image.fromarray(f, mode="L"))
        else:
            ims.append(Image.fromarray(f, mode="RGB").quantize(colors=255, method=Image.Quantize.MEDIANCUT))
    if not ims:
        raise ValueError("no frames")
    bio = io.BytesIO()
    ims[0].save(
        bio,
        format="GIF",
        save_all=True,
        append_images=ims[1:],
        duration=int(duration_ms),
        loop=int(loop),
        optimize=False,
        disposal=1,
    )
    return bio.getvalue()
