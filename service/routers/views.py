"""The rendered views of a volume: ``GET /api/volumes/{id}/view.{png,webp,jpg,npy}``.

Each answer is cached (an LRU of encoded frames) and carries an ETag; at most
``Settings.render_threads`` renders run at once.
"""

from __future__ import annotations

import hashlib
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba.orientation import LPS, header_value

from .. import render_jobs
from ..deps import get_store
from ..params import ViewParams, VolumeId
from ..store import Store

router = APIRouter(tags=["views"])


def etag_of(salt: str, key: tuple) -> str:
    """The ETag of a rendered response: its cache key, the version and a salt for its kind."""
    return '"' + hashlib.sha1(repr((salt, fvr.__version__) + key).encode()).hexdigest()[:32] + '"'


def not_modified(inm: str | None, etag: str) -> Response | None:
    """A 304 when the request's If-None-Match header ``inm`` names ``etag``, else None."""
    if inm and etag in [t.strip().removeprefix("W/") for t in inm.split(",")]:
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": "private, max-age=3600"})
    return None


def orientation_headers(view, frame) -> dict:
    """The directions of a view's rows and columns (:mod:`fvr_numba.orientation`): always
    ``X-FVR-Axes`` (signed world axes, e.g. ``+x\\+y``), and ``X-FVR-Patient-Orientation``
    (DICOM's letters, e.g. ``L\\P``) when the volume is in the patient frame LPS."""
    out = {"X-FVR-Axes": header_value(view.patient_orientation(anatomical=False))}
    if frame == LPS:
        out["X-FVR-Patient-Orientation"] = header_value(view.patient_orientation())
    return out


#: What a view answers besides the errors every route declares.
VIEW_RESPONSES = {
    200: {
        "content": {
            "image/png": {},
            "image/webp": {},
            "image/jpeg": {},
            "application/octet-stream": {"description": "view.npy: float32 line integrals (mode=drr: I/I0)"},
        }
    },
    304: {"description": "not modified (ETag)"},
    409: {"description": "still preparing (lit views: until the shading spectrum is ready)"},
}


@router.get("/api/volumes/{vid}/view.{fmt}", response_class=Response, responses=VIEW_RESPONSES)
async def view(
    request: Request,
    vid: VolumeId,
    fmt: Literal["png", "webp", "jpg", "npy"],
    p: Annotated[ViewParams, Depends()],
    store: Annotated[Store, Depends(get_store)],
):
    """One rendered view: 8-bit grey, or RGB with ``lights``/``ambient``.  ``preview=true``
    renders half the pixels per axis (the paper's low-resolution preview).  ``view.npy``
    returns the line integrals themselves (value x length, float32, (H, W) or (H, W, 3)) as a
    NumPy file, for DRRs and measurements: the display parameters (window, gamma, invert,
    mode, jpeg_quality) do not apply to it.

    ``mode=drr`` (a volume uploaded with ``units=hu``) renders the physical radiograph: the
    transmitted fraction I/I0 = exp(-mu_water P / 1000) in (0, 1] for ``mu_water`` per mm (or
    water at ``kev``), which ``view.npy`` returns as it is and the images show as a radiograph:
    the log image -ln(I/I0), attenuation bright, over the automatic window of I/I0 (its 0.5 and
    99.8 % percentiles: the most transmitted rays black, the most attenuated white;
    ``window=lo,hi`` in I/I0 units sets it, ``invert`` shows air white).  Lights, ambient and depth cue are refused with it.

    A channel volume (uploaded with ``materials=auto``, ``labels`` or ``basis``; its names in
    ``X-FVR-Channels``) takes ``weights=bone:1,soft:0.2`` (or ``channel=bone``), a basis volume
    ``transfer=v0:t0,v1:t1,...``, and ``view.npy?channels=all`` returns the (C, H, W) channel
    images; a materials volume's ``mode=drr`` is polyenergetic with ``kvp`` (``filtration=al:2.5``,
    ``detector=energy|counting``), monoenergetic at ``kev`` otherwise.

    Every view's memory is predicted from its plan and admitted against the budget before
    anything is allocated (a 422 over the per-request limit, a 503 with ``Retry-After`` while
    the budget is in use); a magnified view costs no more than its image.  ``X-FVR-Size`` is
    ``rows x columns``."""
    inm = request.headers.get("if-none-match")
    return await render_jobs.run(request, lambda cancelled: _view(request, vid, fmt, p, store, inm, cancelled))


def _view(request, vid, fmt, p: ViewParams, store: Store, inm, cancelled):
    if p.chan.get("channels") and fmt != "npy":
        raise HTTPException(422, "channels=all returns the (C, H, W) channel images: ask for view.npy")
    rec, spec = store.spectrum(vid, lit=bool(p.lights))  # 409 while the gradient part is prepared
    key = (vid, fmt, spec.shading) + p.key  # the plain spectrum's frames are not the full one's
    # v2: views carry the orientation headers
    etag = etag_of("v2", key)
    unchanged = not_modified(inm, etag)
    if unchanged is not None:
        return unchanged
    cached = store.frames.get(key)
    hit = cached is not None
    if cached is None:
        renderer = p.renderer(spec)
        cost = renderer.cost(p.view)
        pixels = int(np.prod(renderer.shape))
        need = cost.nbytes + pixels * (4 if fmt == "npy" else 2)  # + the encoded body
        with render_jobs.Admission(store, need, "this view", cancelled), request.app.state.render_slots:
            t0 = time.perf_counter()
            img = renderer(p.view, cancelled=cancelled)
            t1 = time.perf_counter()
            if fmt == "npy":
                data, media, info = imaging.npy_bytes(img), "application/octet-stream", None
            else:
                data, media, info = imaging.render_image(
                    img,
                    fmt,
                    window=p.window,
                    gamma=p.gamma,
                    invert=p.invert,
                    mode=p.mode,
                    k=p.k,
                    jpeg_quality=p.jpeg_quality,
                    return_info=True,
                )
        t2 = time.perf_counter()
        headers = {
            "ETag": etag,
            "Cache-Control": "private, max-age=3600",
            "X-FVR-Range": f"{float(img.min()):.6g},{float(img.max()):.6g}",
            **geometry_headers(renderer, renderer.size),
            "Server-Timing": f"render;dur={1e3 * (t1 - t0):.1f}, encode;dur={1e3 * (t2 - t1):.1f}",
            **plan_headers(cost, need),
            **orientation_headers(p.view, rec.frame),
        }
        if renderer.mu_water is not None:
            headers["X-FVR-Mu-Water"] = f"{renderer.mu_water:.6g}"
        if spec.channels:  # the channels' names (of channels=all's first axis), comma-separated
            headers["X-FVR-Channels"] = ",".join(spec.channels)
        if info is not None:
            headers["X-FVR-Window"] = "{:.6g},{:.6g}".format(*info["window"])
        else:
            headers["Content-Disposition"] = f'attachment; filename="view-{vid[:8]}.npy"'
        cached = (data, media, headers)
        store.frames.put(key, cached, len(data) + 512)
    return frame_response(cached, hit)


def frame_response(cached, hit: bool) -> Response:
    """The answer of a rendered frame ``(data, media type, headers)``; one served from the frame
    cache says so (``Server-Timing: cache;desc="hit"``) instead of its first render's times."""
    data, media, headers = cached
    if hit:
        headers = dict(headers, **{"Server-Timing": 'cache;desc="hit"'})
    return Response(content=data, media_type=media, headers=headers)


def plan_headers(cost, need: int) -> dict:
    """What the plan predicted: ``X-FVR-Plan`` (the method and the periodic grid, e.g.
    ``window 123x65 of 76545x86016``) and ``X-FVR-Memory`` (the bytes admitted)."""
    return {
        "X-FVR-Plan": f"{cost.method} {cost.slice[0]}x{cost.slice[1]} of {cost.grid[0]}x{cost.grid[1]}",
        "X-FVR-Memory": str(int(need)),
    }


def geometry_headers(renderer, shape) -> dict:
    """The returned image's geometry: ``X-FVR-Size`` (rows x columns), ``X-FVR-Pixel-Size``
    (a preview's pixels are twice as large), ``X-FVR-Center`` and ``X-FVR-Spacing``."""
    return {
        "X-FVR-Size": f"{shape[0]}x{shape[1]}",
        "X-FVR-Pixel-Size": f"{renderer.pixel_size:.9g}",
        "X-FVR-Center": f"{renderer.center[0]:.9g},{renderer.center[1]:.9g}",
        "X-FVR-Spacing": ",".join(f"{v:.9g}" for v in renderer.spec.spacing),
    }
