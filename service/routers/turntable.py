"""Turntables: ``GET /api/volumes/{id}/turntable.{gif,webp}``.

The view given by the usual view parameters, turned ``n`` times by 360/``n`` degrees about the
screen's vertical axis, rendered with :func:`fvr_numba.render_many` and encoded as an animated
GIF or WebP by :func:`fvr_numba.turntable.turntable` -- the code ``fvr turntable`` runs.
Bounded: 1 <= n <= 360, a side of at most :data:`MAX_TURNTABLE_SIDE`, at most
:data:`MAX_TURNTABLE_PIXELS` pixels in the whole film, its predicted memory admitted against the
budget, and ``Settings.turntable_seconds`` of rendering (checked before the first frame against
the plan's prediction, then after the first frames against the time the rest will take);
cached and ETagged like the views.  A channel volume's films take the views' channel parameters
(``weights``/``channel``, ``transfer``, and with ``mode=drr`` ``kvp``, ``filtration``,
``detector``); ``channels=all`` (C images per view) is a 422.
"""

from __future__ import annotations

import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import Response

from fvr_numba.turntable import TurntableTimeout, film_cost, turntable_views
from fvr_numba.turntable import turntable as make_turntable

from .. import render_jobs
from ..deps import get_store
from ..params import ViewParams, VolumeId
from ..store import Store
from .views import etag_of, frame_response, geometry_headers, not_modified, orientation_headers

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
async def turntable(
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
    view parameters are those of ``view.png``; the side is at most 1024 pixels (default 256).
    Its memory and time are predicted from the plan of every frame before the first one is
    rendered: over the budget a 422 (memory) or a 422 naming ``FVR_TURNTABLE_SECONDS`` (time)."""
    for name in ("size", "width", "height"):
        side = getattr(p, name)
        if side is not None and side > MAX_TURNTABLE_SIDE:
            raise HTTPException(422, f"{name}: a turntable's side is at most {MAX_TURNTABLE_SIDE} pixels, got {side}")
    inm = request.headers.get("if-none-match")
    return await render_jobs.run(request, lambda cancelled: _film(request, vid, fmt, p, store, n, fps, inm, cancelled))


def _film(request, vid, fmt, p: ViewParams, store: Store, n: int, fps: float, inm, cancelled):
    rec, spec = store.spectrum(vid, lit=bool(p.lights))  # 409 while the gradient part is prepared
    size, pixel, center = p.geometry(spec.shape, spec.spacing, DEFAULT_TURNTABLE_SIDE)
    if p.chan.get("channels"):
        raise HTTPException(
            422, "channels=all returns C images per view: a turntable's frame is one image (give weights)"
        )
    renderer = p.renderer(spec, DEFAULT_TURNTABLE_SIDE)  # mode=drr: a film of I/I0, shown as the views are
    pixels = n * int(np.prod(renderer.shape))
    if pixels > MAX_TURNTABLE_PIXELS:
        raise HTTPException(
            422,
            f"n x width x height{' x 3' if renderer.channels == 3 else ''} = {pixels:,} "
            f"pixels is over a turntable's limit of {MAX_TURNTABLE_PIXELS:,}: ask for fewer "
            "frames or a smaller size",
        )
    key = ("turntable", vid, fmt, n, float(fps), spec.shading) + p.key
    etag = etag_of("t1", key)
    unchanged = not_modified(inm, etag)
    if unchanged is not None:
        return unchanged
    cached = store.frames.get(key)
    hit = cached is not None
    if cached is None:
        views = turntable_views(p.view, n)
        film_bytes, _ = film_cost(renderer, views)
        need = film_bytes + 2 * pixels  # + the uint8 frames and the encoded film
        t0 = time.perf_counter()
        with (
            render_jobs.Admission(store, need, f"a turntable of {n} frames", cancelled),
            request.app.state.render_slots,
        ):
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
                    jpeg_quality=p.jpeg_quality,
                    deadline=time.monotonic() + store.settings.turntable_seconds,
                    cancelled=cancelled,
                    **p.render_options(pixel, center, spec),  # a materials DRR: kev / kvp, not mu_water
                )
            except TurntableTimeout as exc:
                raise HTTPException(422, f"{exc} (FVR_TURNTABLE_SECONDS)") from None
        headers = {
            "ETag": etag,
            "Cache-Control": "private, max-age=3600",
            "Content-Disposition": f'inline; filename="turntable-{vid[:8]}.{fmt}"',
            "X-FVR-Frames": str(info["frames"]),
            "X-FVR-Window": "{:.6g},{:.6g}".format(*info["window"]),
            **geometry_headers(renderer, info["size"]),
            "X-FVR-Memory": str(int(need)),
            "Server-Timing": f"render;dur={1e3 * info['render_seconds']:.1f}, "
            f"encode;dur={1e3 * info['encode_seconds']:.1f}, total;dur={1e3 * (time.perf_counter() - t0):.1f}",
            **orientation_headers(p.view, rec.frame),  # of the first frame, the given view
        }
        if renderer.mu_water is not None:
            headers["X-FVR-Mu-Water"] = f"{renderer.mu_water:.6g}"
        cached = (data, media, headers)
        store.frames.put(key, cached, len(data) + 512)
    return frame_response(cached, hit)
