"""Turntables: a view turned about the screen's vertical axis, rendered and encoded as an
animated GIF or WebP.  One implementation for ``fvr turntable`` and the HTTP service's
``turntable.gif`` / ``turntable.webp``.

    data, media_type, info = turntable(spec, View(30, 15, 0), n=36, size=(256, 256), fmt="gif")

Frame ``i`` of ``n`` is ``R0 @ Ry(360 i / n)``: the start view turned by ``360 i / n`` degrees
about its own W axis (the screen's vertical), so the film loops without a repeated frame.
Every frame is rendered by one :class:`fvr_numba.Renderer` (in chunks, so a progress callback,
a cancellation and a deadline are checked between them; the deadline is first checked against
the time the plan predicts for the whole film, before the first frame), and one display window
is used for the whole film (the automatic one from all its frames together) so it does not
flicker.
"""

from __future__ import annotations

import io
import math
import os
import time

import numpy as np
from PIL import Image

from . import _compat, imaging
from .rendering import Renderer
from .view import View, as_view

FORMATS = {"gif": "image/gif", "webp": "image/webp"}
#: Frames rendered per :meth:`Renderer.many` call between progress reports and deadline checks.
CHUNK = 6


class TurntableTimeout(ValueError):
    """Rendering the film would take (or took) longer than the time limit."""


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def check_frames(n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"n must be an integer number of frames, got {type(n).__name__}")
    if n < 1:
        raise ValueError(f"n must be at least 1 frame, got {n}")
    return int(n)


def check_fps(fps) -> float:
    fps = float(fps)
    if not (math.isfinite(fps) and 0.1 <= fps <= 50.0):
        raise ValueError(f"fps must be within 0.1 .. 50 frames per second, got {fps:g}")
    return fps


def turntable_views(view, n: int) -> list[View]:
    """The ``n`` views of the film: ``view`` turned by 360 i / n degrees about the screen's
    vertical axis (its W column)."""
    n = check_frames(n)
    R0 = as_view(view).matrix
    return [View.from_matrix(R0 @ _ry(2.0 * math.pi * i / n)) for i in range(n)]


def frames_in_flight(n: int) -> int:
    """How many frames :func:`render_turntable` renders at once: a chunk's views on one thread
    per core (``Renderer.many``'s default), at most n."""
    return max(1, min(n, CHUNK, os.cpu_count() or 1))


def film_renderer(spec, size=None, **render_kw) -> Renderer:
    """The :class:`fvr_numba.Renderer` of a film's frames: ``render_kw`` checked, and a view of
    several images (``channels=True``) refused, since a frame is one image.

    Parameters
    ----------
    spec : Spectrum
    size : int or (int, int), optional
    **render_kw
        :func:`fvr_numba.render`'s keywords; on a channel spectrum (:mod:`fvr_numba.channels`)
        ``weights``, ``transfer`` and a materials DRR's ``kvp``, ``filtration``, ``detector``.

    Returns
    -------
    Renderer

    Raises
    ------
    ValueError, TypeError
        A bad render option, or ``channels=True``.
    """
    if render_kw.get("channels") is True:
        raise ValueError(
            "channels=True renders C images per view: a turntable's frame is one image; give weights= "
            "(one channel, e.g. {'bone': 1}, or a weighted sum) instead"
        )
    return Renderer(spec, size, **render_kw)


def film_cost(renderer: Renderer, views) -> tuple[int, float]:
    """(peak bytes, seconds) the film's frames are predicted to take, from the renderer's plan of
    each view (no spectrum is touched): the frames themselves plus the largest view's buffers
    for each frame in flight (:func:`frames_in_flight`), and the sum of the views' times."""
    costs = [renderer.cost(v) for v in views]
    frames = len(views) * int(np.prod(renderer.shape)) * 4
    busy = frames_in_flight(len(views)) * max(c.nbytes for c in costs)
    return frames + busy, float(sum(c.seconds for c in costs))


def _limit(n, expected, limit):
    return TurntableTimeout(
        f"a turntable of {n} frames would take about {expected:.0f} s, over the limit of {limit:.0f} s: "
        "ask for fewer frames or a smaller size"
    )


def render_turntable(
    spec, view, n: int, size=None, *, progress=None, deadline: float | None = None, cancelled=None, **render_kw
) -> np.ndarray:
    """The film's float frames, (n, My, Mx) or (n, My, Mx, 3).

    ``progress(done, n, "frames")`` is called after every chunk of frames.  ``deadline`` (a
    ``time.monotonic()`` value) is checked before the first frame against the time the plan
    predicts for the film, after each chunk, and once the first chunk's time is known against
    the time the whole film will take: :class:`TurntableTimeout` either way, before any more
    work is done.  ``cancelled()`` is checked between frames (:class:`fvr_numba.rendering.RenderCancelled`).
    ``render_kw`` are :func:`fvr_numba.render`'s."""
    views = turntable_views(view, n)
    renderer = film_renderer(spec, size, **render_kw)
    progress = _compat.progress_caller(progress, "render_turntable", "done_total")
    t0 = time.monotonic()
    if deadline is not None:
        _, predicted = film_cost(renderer, views)
        if t0 + predicted > deadline:
            raise _limit(len(views), predicted, deadline - t0)
    out = np.empty((len(views),) + renderer.shape, np.float32)
    done = 0
    while done < len(views):
        chunk = views[done : done + CHUNK]
        renderer.many(chunk, out=out[done : done + len(chunk)], cancelled=cancelled)
        done += len(chunk)
        if progress is not None:
            progress(done, len(views), "frames")
        if deadline is not None and done < len(views):
            now = time.monotonic()
            expected = now + (now - t0) / done * (len(views) - done)
            if now > deadline or expected > deadline:
                raise _limit(len(views), expected - t0, deadline - t0)
    return out


def film_window(frames: np.ndarray, window="auto", mode: str = "line"):
    """One (lo, hi) for every frame: ``"auto"`` takes the robust percentiles of the whole film
    (and, for RGB, lo >= 0 as for single frames, :func:`imaging.to_unit`); with ``mode="drr"``
    :func:`imaging.drr_window` of the whole film, as for single frames."""
    win = imaging.parse_window(window)
    if win != "auto":
        return win
    if mode == "drr":
        return imaging.drr_window(frames)
    lo, hi = imaging.auto_window(frames)
    if frames.ndim == 4 and hi > 0.0:
        lo = max(lo, 0.0)
    return lo, hi


def encode_film(
    pixels,
    fmt: str = "gif",
    *,
    fps: float = 12.0,
    jpeg_quality: int | None = None,
    loop: int = 0,
    quality=_compat._MISSING,
) -> bytes:
    """uint8 frames (grey or RGB, same shape) -> an animated GIF or WebP (``jpeg_quality``: the
    WebP quality; ``quality=`` is its deprecated spelling)."""
    jpeg_quality = _compat.renamed("encode_film", "quality", "jpeg_quality", quality, jpeg_quality)
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ValueError(f"a turntable is written as {' or '.join(FORMATS)}, got {fmt!r}")
    duration = int(round(1000.0 / check_fps(fps)))
    if fmt == "gif":
        return imaging.gif_bytes(pixels, duration_ms=duration, loop=loop)
    ims = [Image.fromarray(np.ascontiguousarray(p, dtype=np.uint8), mode="L" if p.ndim == 2 else "RGB") for p in pixels]
    if not ims:
        raise ValueError("no frames")
    bio = io.BytesIO()
    ims[0].save(
        bio,
        format="WEBP",
        save_all=True,
        append_images=ims[1:],
        duration=duration,
        loop=int(loop),
        quality=int(jpeg_quality or imaging.WEBP_QUALITY),
        method=0,
    )
    return bio.getvalue()


def turntable(
    spec,
    view,
    n: int = 36,
    size=None,
    *,
    fmt: str = "gif",
    fps: float = 12.0,
    window="auto",
    gamma: float = 1.0,
    invert: bool = False,
    mode: str = "line",
    k: float | None = None,
    jpeg_quality: int | None = None,
    progress=None,
    deadline: float | None = None,
    cancelled=None,
    quality=_compat._MISSING,
    **render_kw,
):
    """Render and encode a turntable.

    Parameters
    ----------
    spec : Spectrum
        The prepared volume.
    view : View or array_like
        The first frame's view (a :class:`~fvr_numba.View`, angles or a rotation matrix).
    n : int
        Frames, 360/n degrees apart about the screen's vertical axis (at least 1).
    size : int or (int, int), optional
        Image size, as :func:`fvr_numba.render` takes it.
    fmt : {"gif", "webp"}
        The animation's format.
    fps : float
        Frames per second, 0.1 .. 50.
    window, gamma, invert, mode, k
        Display, as :func:`fvr_numba.imaging.to_unit`; ``window="auto"`` is one window from
        every frame of the film.
    jpeg_quality : int, optional
        WebP quality, 1 .. 100 (``quality=`` is its deprecated spelling).
    progress : callable, optional
        ``progress(done, n, "frames")`` after every chunk of frames.
    deadline : float, optional
        A ``time.monotonic()`` time the rendering must finish by (:func:`render_turntable`:
        checked first against the plan's prediction, before any frame is rendered).
    cancelled : callable, optional
        Checked between frames; when it returns True the film stops with
        :class:`fvr_numba.rendering.RenderCancelled`.
    quality : int, optional
        Deprecated spelling of ``jpeg_quality``.
    **render_kw
        :func:`fvr_numba.render`'s keywords (``pixel_size``, ``center``, ``depth_cue``,
        ``lights``, ``ambient``, ``clip``, ``preview``, ``drr``, ``mu_water``, ...), and on a
        channel spectrum ``weights``, ``transfer`` and a materials DRR's ``kvp``,
        ``filtration``, ``detector`` or ``kev`` (not ``channels=True``: a frame is one image);
        a DRR film (``drr=True``) is shown with ``mode="drr"``.

    Returns
    -------
    data : bytes
        The animated GIF or WebP.
    media_type : str
        ``image/gif`` or ``image/webp``.
    info : dict
        ``frames``, ``size`` (rows, columns), ``window`` (lo, hi), ``k`` in x-ray mode,
        ``render_seconds`` and ``encode_seconds``.

    Raises
    ------
    TurntableTimeout
        The film would take longer than ``deadline`` allows (a ValueError).
    ValueError, TypeError
        Bad ``n``, ``fps``, ``fmt`` or render and display parameters.
    """
    jpeg_quality = _compat.renamed("turntable", "quality", "jpeg_quality", quality, jpeg_quality)
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise ValueError(f"a turntable is written as {' or '.join(FORMATS)}, got {fmt!r}")
    check_fps(fps)
    n = check_frames(n)
    t0 = time.perf_counter()
    frames = render_turntable(
        spec, view, n, size, progress=progress, deadline=deadline, cancelled=cancelled, **render_kw
    )
    t1 = time.perf_counter()
    lo_hi = film_window(frames, window, mode)
    px, info = [], {}
    for f in frames:
        p, info = imaging.to_uint8(f, window=lo_hi, gamma=gamma, invert=invert, mode=mode, k=k)
        px.append(p)
    data = encode_film(px, fmt, fps=fps, jpeg_quality=jpeg_quality)
    t2 = time.perf_counter()
    out = {
        "frames": n,
        "size": (int(frames.shape[1]), int(frames.shape[2])),
        "window": tuple(lo_hi),
        "render_seconds": t1 - t0,
        "encode_seconds": t2 - t1,
    }
    if "k" in info:
        out["k"] = info["k"]
    return data, FORMATS[fmt], out
