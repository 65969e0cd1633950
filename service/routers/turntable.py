"""Turntables: ``GET /api/volumes/{id}/turntable.{gif,webp}``.

The view given by the usual view parameters, turned ``n`` times by 360/``n`` degrees about the
screen's vertical axis, rendered with :func:`fvr_numba.render_many` and encoded as an animated
GIF or WebP by :func:`fvr_numba.turntable.turntable` -- the code ``fvr turntable`` runs.
Bounded: 1 <= n <= 360, a side of at most :data:`MAX_TURNTABLE_SIDE`, at most
:data:`MAX_TURNTABLE_PIXELS` pixels in the whole film, and ``Settings.turntable_seconds`` of
rendering (checked after the first frames against the time the rest will take); cached and
ETagged like the views.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import Response

from fvr_numba.turntable import TurntableTimeout
from fvr_numba.turntable import turntable as make_turntable

from ..deps import get_store
from ..params import ViewParams, VolumeId
from ..store import Store
from .views import check_lights, etag_of, not_modified, orientation_headers

router = APIRouter(tags=["views"])

#: Largest image side of a turntable (pixels).
MAX_TURNTABLE_SIDE = 1024
#: Most pixels in one film (frames x height x width x channels): 32 frames of 1024^2 grey.
MAX_TURNTABLE_PIXELS = 1 << 25
#: The side when the query gives none.
DEFAULT_TURNTABLE_SIDE = 256
MAX_FRAMES = 360

RESPONSES = {
    200: {"content": {"image/gif": {}, "image/webp": {}}},
    304: {"description": "not modified (ETag)"},
    409: {"description": "still preparing"},
}


@router.get("/api/volumes/{vid}/turntable.{fmt}", response_class=Response, responses=RESPONSES)
def turntable(
    request: Request,
    vid: VolumeId,
    fmt: Literal["gif", "webp"],
    p: Annotated[ViewParams, Depends()],
    store: Annotated[Store, Depends(get_store)],
    n: Annotated[int, Query(ge=1, le=MAX_FRAMES, description="frames, 360/n degrees apart")] = 36,
    fps: Annotated[float, Query(ge=0.1, le=50.0, allow_inf_nan=False, description="frames per second")] = 12.0,
):
    """An animated turntable of the view: ``n`` frames turning once about the screen's vertical
    axis, one display window for the whole film (the automatic one from all its frames).  The
    view parameters are those of ``view.png``; the side is at most 1024 pixels (default 256)."""
    for name in ("size", "width", "height"):
        side = getattr(p, name)
        if side is not None and side > MAX_TURNTABLE_SIDE:
            raise HTTPException(422, f"{name}: a turntable's side is at most {MAX_TURNTABLE_SIDE} pixels, got {side}")
    if p.size is None and p.width is None and p.height is None:
        p.size = DEFAULT_TURNTABLE_SIDE  # (p.key keeps None: it always means this default here)
    rec, spec = store.spectrum(vid, lit=bool(p.lights))  # 409 while the gradient part is prepared
    size, pixel, center = p.geometry(spec.shape, spec.spacing)
    drr_kw = p.drr_kw(spec)  # mode=drr: a film of I/I0, shown as the views are
    check_lights(p, spec)
    my, mx = size if not p.preview else ((size[0] + 1) // 2, (size[1] + 1) // 2)
    channels = 3 if (p.lights or p.ambient is not None) else 1
    if n * my * mx * channels > MAX_TURNTABLE_PIXELS:
        raise HTTPException(
            422,
            f"n x width x height{' x 3' if channels == 3 else ''} = {n * my * mx * channels:,} "
            f"pixels is over a turntable's limit of {MAX_TURNTABLE_PIXELS:,}: ask for fewer "
            "frames or a smaller size",
        )
    key = ("turntable", vid, fmt, n, float(fps), spec.shading) + p.key
    etag = etag_of("t1", key)
    unchanged = not_modified(request, etag)
    if unchanged is not None:
        return unchanged
    cached = store.frames.get(key)
    if cached is None:
        t0 = time.perf_counter()
        with request.app.state.render_slots:
            try:
                data, media, info = make_turntable(
                    spec,
                    p.view,
                    n,
                    size,
                    fmt=fmt,
                    fps=fps,
                    window=p.window,
                    gamma=p.gamma,
                    invert=p.invert,
                    mode=p.mode,
                    k=p.k,
                    quality=p.quality,
                    deadline=time.monotonic() + store.settings.turntable_seconds,
                    pixel_size=pixel,
                    center=center,
                    depth_cue=p.depth_cue,
                    depth_cue_mode=p.depth_cue_mode,
                    ambient=p.ambient,
                    lights=p.lights or None,
                    preview=p.preview,
                    clip=p.clip,
                    **drr_kw,
                )
            except TurntableTimeout as exc:
                raise HTTPException(422, f"{exc} (FVR_TURNTABLE_SECONDS)") from None
        w, h = info["size"]
        headers = {
            "ETag": etag,
            "Cache-Control": "private, max-age=3600",
            "Content-Disposition": f'inline; filename="turntable-{vid[:8]}.{fmt}"',
            "X-FVR-Frames": str(info["frames"]),
            "X-FVR-Size": f"{w}x{h}",
            "X-FVR-Window": "{:.6g},{:.6g}".format(*info["window"]),
            "X-FVR-Pixel-Size": f"{pixel * (2.0 if p.preview else 1.0):.9g}",
            "X-FVR-Center": f"{center[0]:.9g},{center[1]:.9g}",
            "Server-Timing": f"render;dur={1e3 * info['render_seconds']:.1f}, "
            f"encode;dur={1e3 * info['encode_seconds']:.1f}, total;dur={1e3 * (time.perf_counter() - t0):.1f}",
            **orientation_headers(p.view, rec.frame),  # of the first frame, the given view
        }
        if drr_kw:
            headers["X-FVR-Mu-Water"] = f"{drr_kw['mu_water']:.6g}"
        cached = (data, media, headers)
        store.frames.put(key, cached, len(data) + 512)
    data, media, headers = cached
    return Response(content=data, media_type=media, headers=headers)
