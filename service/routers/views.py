"""The rendered views of a volume: ``GET /api/volumes/{id}/view.{png,webp,jpg,npy}``.

Each answer is cached (an LRU of encoded frames) and carries an ETag; at most
``Settings.render_threads`` renders run at once.
"""

from __future__ import annotations

import hashlib
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import Response

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba.orientation import LPS, header_value

from ..deps import get_store
from ..params import ViewParams, VolumeId
from ..store import Store

router = APIRouter(tags=["views"])


def etag_of(salt: str, key: tuple) -> str:
    """The ETag of a rendered response: its cache key, the version and a salt for its kind."""
    return '"' + hashlib.sha1(repr((salt, fvr.__version__) + key).encode()).hexdigest()[:32] + '"'


def not_modified(request: Request, etag: str) -> Response | None:
    """A 304 when the request's If-None-Match names ``etag``, else None."""
    inm = request.headers.get("if-none-match")
    if inm and etag in [t.strip().removeprefix("W/") for t in inm.split(",")]:
        return Response(status_code=304, headers={"ETag": etag, "Cache-Control": "private, max-age=3600"})
    return None


def check_lights(p: ViewParams, spec) -> None:
    """Lights need the gradient spectrum: 422 for a volume prepared without shading."""
    if p.lights and not spec.shading:
        raise HTTPException(422, "lights need a volume prepared with shading=true")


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
def view(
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
    mode, quality) do not apply to it.

    ``mode=drr`` (a volume uploaded with ``units=hu``) renders the physical radiograph: the
    transmitted fraction I/I0 = exp(-mu_water P / 1000) in (0, 1] for ``mu_water`` per mm (or
    water at ``kev``), which ``view.npy`` returns as it is and the images show as a radiograph,
    attenuation bright: 1 - I/I0 over the fixed window [0, 1] (``window=lo,hi`` in I/I0 units
    stretches it, ``invert`` shows I/I0).  Lights, ambient and depth cue are refused with it."""
    rec, spec = store.spectrum(vid, lit=bool(p.lights))  # 409 while the gradient part is prepared
    key = (vid, fmt, spec.shading) + p.key  # the plain spectrum's frames are not the full one's
    # v2: views carry the orientation headers
    etag = etag_of("v2", key)
    cached = store.frames.get(key)
    unchanged = not_modified(request, etag)
    if unchanged is not None:
        return unchanged
    if cached is None:
        size, pixel, center = p.geometry(spec.shape, spec.spacing)
        drr_kw = p.drr_kw(spec)
        check_lights(p, spec)
        t0 = time.perf_counter()
        with request.app.state.render_slots:
            img = fvr.render(
                spec,
                p.view,
                size,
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
                    quality=p.quality,
                    return_info=True,
                )
        t2 = time.perf_counter()
        headers = {
            "ETag": etag,
            "Cache-Control": "private, max-age=3600",
            "X-FVR-Range": f"{float(img.min()):.6g},{float(img.max()):.6g}",
            "X-FVR-Size": f"{img.shape[1]}x{img.shape[0]}",
            # the returned image's geometry (a preview has half the pixels, each twice as large)
            "X-FVR-Pixel-Size": f"{pixel * (2.0 if p.preview else 1.0):.9g}",
            "X-FVR-Center": f"{center[0]:.9g},{center[1]:.9g}",
            "X-FVR-Spacing": ",".join(f"{v:.9g}" for v in spec.spacing),
            "Server-Timing": f"render;dur={1e3 * (t1 - t0):.1f}, encode;dur={1e3 * (t2 - t1):.1f}",
            **orientation_headers(p.view, rec.frame),
        }
        if drr_kw:
            headers["X-FVR-Mu-Water"] = f"{drr_kw['mu_water']:.6g}"
        if info is not None:
            headers["X-FVR-Window"] = "{:.6g},{:.6g}".format(*info["window"])
        else:
            headers["Content-Disposition"] = f'attachment; filename="view-{vid[:8]}.npy"'
        cached = (data, media, headers)
        store.frames.put(key, cached, len(data) + 512)
    data, media, headers = cached
    return Response(content=data, media_type=media, headers=headers)
