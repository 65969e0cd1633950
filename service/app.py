"""The HTTP service: upload volumes, watch them prepare, fetch rendered views, and the page.

    fvr serve                       # or: uvicorn --factory service.app:create_app

Endpoints (OpenAPI at ``/docs``): ``POST /api/volumes``, ``GET /api/volumes``,
``GET|DELETE /api/volumes/{id}``, ``GET /api/volumes/{id}/view.{png,webp,jpg}``,
``GET /api/health``; the page at ``/``.
"""
from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from python_multipart.multipart import MultipartParser, parse_options_header

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba import io as fio

from .store import ID_PATTERN, Record, Settings, Store, StoreError, display_name, volume_id

log = logging.getLogger("fvr.service")

STATIC_DIR_CANDIDATES = (
    Path(os.environ.get("FVR_STATIC_DIR", "")) if os.environ.get("FVR_STATIC_DIR") else None,
    Path(__file__).resolve().parent.parent / "static",
    Path(__file__).resolve().parent / "static",
)

PAGE_CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
DOCS_CSP = (
    "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
    "script-src 'self' 'unsafe-inline'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)

#: One table from the core's and readers' exception types to HTTP statuses (first match wins).
ERROR_STATUS: tuple[tuple[type, int], ...] = (
    (fio.UnsupportedFormatError, 415),
    (fio.VolumeTooLargeError, 413),
    (fio.VolumeError, 400),
    (fvr.SpectrumFileError, 409),
    (ValueError, 422),
    (TypeError, 422),
)

MAX_SIDE = 2048



class ErrorBody(BaseModel):
    """Every error answer: JSON ``{"detail": "..."}`` (a sentence, never a traceback)."""

    detail: str


#: Declared on every route, so the OpenAPI description matches what the service answers.
ERROR_RESPONSES = {
    code: {"model": ErrorBody, "description": text}
    for code, text in (
        (400, "corrupt or unusable input"), (401, "missing or invalid bearer token"),
        (404, "unknown volume"), (409, "volume still preparing, or failed"),
        (413, "upload or volume too large"), (415, "unsupported format or content type"),
        (422, "invalid parameters"), (503, "too many preparations pending"),
    )
}


def status_for(exc: BaseException) -> int:
    for typ, code in ERROR_STATUS:
        if isinstance(exc, typ):
            return code
    return 500


def _find_static() -> Path | None:
    for cand in STATIC_DIR_CANDIDATES:
        if cand is not None and (cand / "index.html").is_file():
            return cand
    try:  # a non-editable install puts the page under <prefix>/share/fvr-numba/static
        import sys

        cand = Path(sys.prefix) / "share" / "fvr-numba" / "static"
        if (cand / "index.html").is_file():
            return cand
    except Exception:
        pass
    return None


# ---------------------------------------------------------------------------- middleware
class SecurityHeaders:
    """Pure ASGI middleware (does not buffer bodies, so uploads still stream)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        csp = DOCS_CSP if path.startswith(("/docs", "/redoc", "/static-offline-docs")) else PAGE_CSP

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                headers.append((b"x-content-type-options", b"nosniff"))
                if b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", csp.encode()))
                headers.append((b"referrer-policy", b"no-referrer"))
                headers.append((b"x-frame-options", b"DENY"))
                message = dict(message, headers=headers)
            await send(message)

        await self.app(scope, receive, send_wrapper)


# ---------------------------------------------------------------------------- parameters
Angle = Annotated[float, Query(ge=-3600.0, le=3600.0, allow_inf_nan=False, description="degrees")]
Side = Annotated[int | None, Query(ge=8, le=MAX_SIDE, description="pixels")]


class ViewParams:
    """Query parameters of a view; FastAPI answers 422 for anything out of bounds."""

    def __init__(
        self,
        azimuth: Angle = 0.0,
        elevation: Angle = 0.0,
        roll: Angle = 0.0,
        size: Annotated[int | None, Query(ge=8, le=MAX_SIDE, description="square image side in pixels; the volume's diagonal fits it")] = None,
        width: Side = None,
        height: Side = None,
        zoom: Annotated[float, Query(ge=0.05, le=50.0, allow_inf_nan=False, description="magnification on top of the fit (ignored when pixel_size is given)")] = 1.0,
        pixel_size: Annotated[float | None, Query(gt=0.0, le=1e9, allow_inf_nan=False, description="mm per output pixel (the volume's spacing units); overrides the fit and zoom; within 1/100 .. 1000 times the smallest voxel spacing")] = None,
        center: Annotated[str | None, Query(max_length=64, description="cu,cv: pan the image window, in mm in the image plane (u right, v down); within 10 volume diagonals")] = None,
        depth_cue: Annotated[float, Query(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0,
        depth_cue_mode: Literal["linear", "sine"] = "linear",
        ambient: Annotated[float | None, Query(ge=0.0, le=100.0, allow_inf_nan=False, description="ambient term; gives RGB")] = None,
        lights: Annotated[str | None, Query(max_length=512, description="e.g. right:ff3333,top:33ff33 (at most 8)")] = None,
        preview: bool = False,
        window: Annotated[str, Query(max_length=80, description="'auto' or 'lo,hi' in line-integral units")] = "auto",
        gamma: Annotated[float, Query(ge=0.05, le=20.0, allow_inf_nan=False)] = 1.0,
        invert: bool = False,
        clip: Annotated[bool, Query(description="zero the pixels outside the volume's outline (where the band-limited image has only ringing from content cut by the volume's faces)")] = False,
        mode: Literal["line", "xray"] = "line",
        k: Annotated[float | None, Query(gt=0.0, le=1e6, allow_inf_nan=False, description="x-ray attenuation; default from the window")] = None,
        quality: Annotated[int | None, Query(ge=1, le=100, description="JPEG/WebP quality")] = None,
    ):
        try:
            self.window = imaging.parse_window(window)
            self.lights = imaging.parse_lights(lights)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        self.view = fvr.View(azimuth, elevation, roll)
        self.center = parse_center(center)
        self.pixel_size = pixel_size
        self.size, self.width, self.height, self.zoom = size, width, height, zoom
        self.depth_cue, self.depth_cue_mode, self.ambient, self.preview = depth_cue, depth_cue_mode, ambient, preview
        self.gamma, self.invert, self.mode, self.k, self.quality = gamma, invert, mode, k, quality
        self.clip = bool(clip)
        self.key = (
            float(azimuth), float(elevation), float(roll), size, width, height, float(zoom),
            None if pixel_size is None else float(pixel_size), self.center,
            float(depth_cue), depth_cue_mode, ambient, tuple((l.direction, l.color) for l in self.lights), bool(preview),
            self.window, float(gamma), bool(invert), mode, k, quality, bool(clip),
        )

    def geometry(self, shape, spacing=(1.0, 1.0, 1.0)):
        """(size, pixel_size, center) for a volume.

        The image size is ``size`` (or ``width``/``height``), else the core's default: the
        volume's physical diagonal at one pixel per smallest voxel spacing.  The pixel size is
        ``pixel_size`` when given (mm per pixel, zoom is then ignored), else the fit: the
        diagonal spans the smaller side, divided by ``zoom``.  Out-of-range values for this
        volume raise HTTPException(422)."""
        p0 = min(spacing)
        d = fvr.default_size(shape, p0, spacing)
        if self.size is not None:
            my = mx = self.size
        elif self.width is not None or self.height is not None:
            mx = self.width or self.height
            my = self.height or self.width
        else:
            my, mx = d
        if self.pixel_size is not None:
            pixel = float(self.pixel_size)
            if not (p0 / 100.0 <= pixel <= 1000.0 * p0):
                raise HTTPException(422, f"pixel_size: {pixel:g} mm is out of range for this volume "
                                         f"({p0 / 100:.4g} .. {1000 * p0:.4g} mm: 1/100 .. 1000 times its smallest spacing)")
        else:
            pixel = p0 * max(d) / min(my, mx) / self.zoom
        diag = math.sqrt(sum((n * s) ** 2 for n, s in zip(shape, spacing)))
        if any(abs(c) > 10.0 * diag for c in self.center):
            raise HTTPException(422, f"center: ({self.center[0]:g}, {self.center[1]:g}) mm is more than 10 volume "
                                     f"diagonals ({10 * diag:.4g} mm) from the volume's centre")
        return (my, mx), pixel, self.center


def parse_center(text: str | None) -> tuple[float, float]:
    """``"cu,cv"`` (mm) -> (cu, cv); 422 unless two finite numbers."""
    if text is None or text.strip() == "":
        return (0.0, 0.0)
    parts = [p for p in text.replace(";", ",").split(",")]
    try:
        c = tuple(float(p) for p in parts)
    except ValueError:
        c = ()
    if len(c) != 2 or not all(math.isfinite(v) for v in c):
        raise HTTPException(422, f"center must be two finite numbers cu,cv in mm, got {text[:64]!r}")
    return (c[0] + 0.0, c[1] + 0.0)


# ---------------------------------------------------------------------------- uploads
class UploadTooLarge(Exception):
    pass


class _UploadSink:
    """Streams one multipart field (or a raw body) to a temporary file, hashing and counting."""

    def __init__(self, tmp_dir: Path, limit: int):
        self.limit = limit
        self.size = 0
        self.sha = hashlib.sha256()
        fd, name = tempfile.mkstemp(dir=tmp_dir, prefix="upload-")
        self.path = Path(name)
        self.fh = os.fdopen(fd, "wb")

    def write(self, data) -> None:
        self.size += len(data)
        if self.size > self.limit:
            raise UploadTooLarge()
        self.sha.update(data)
        self.fh.write(data)

    def close(self) -> None:
        if not self.fh.closed:
            self.fh.close()

    def discard(self) -> None:
        self.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


async def _receive_upload(request: Request, store: Store) -> tuple[_UploadSink, str | None]:
    """The uploaded file, streamed to disk with the size limit enforced as bytes arrive."""
    limit = store.settings.max_upload_bytes
    too_large = HTTPException(413, f"upload exceeds the limit of {store.settings.max_upload_mb:g} MB (FVR_MAX_UPLOAD_MB)")
    clen = request.headers.get("content-length")
    if clen is not None:
        try:
            if int(clen) > limit + (1 << 16):  # allow for the multipart framing
                raise too_large
        except ValueError:
            raise HTTPException(400, "invalid Content-Length") from None
    ctype = request.headers.get("content-type", "")
    mime, params = parse_options_header(ctype)
    sink = _UploadSink(store.tmp_dir, limit)
    try:
        if mime == b"multipart/form-data":
            boundary = params.get(b"boundary")
            if not boundary or len(boundary) > 200:
                raise HTTPException(400, "multipart upload without a valid boundary")
            state = {"headers": {}, "field": b"", "value": b"", "name": None, "filename": None,
                     "in_file": False, "found": False, "other": 0}

            def on_part_begin():
                state["headers"] = {}
                state["in_file"] = False

            def on_header_field(data, start, end):
                state["field"] += data[start:end]

            def on_header_value(data, start, end):
                state["value"] += data[start:end]

            def on_header_end():
                if len(state["headers"]) < 16:
                    state["headers"][state["field"].lower()[:64]] = state["value"][:4096]
                state["field"] = b""
                state["value"] = b""

            def on_headers_finished():
                disp, opts = parse_options_header(state["headers"].get(b"content-disposition", b""))
                name = opts.get(b"name", b"").decode("latin-1")
                if name == "file" and not state["found"]:
                    state["in_file"] = True
                    state["found"] = True
                    fn = opts.get(b"filename")
                    state["filename"] = fn.decode("utf-8", "replace") if fn is not None else None

            def on_part_data(data, start, end):
                if state["in_file"]:
                    sink.write(data[start:end])
                else:
                    state["other"] += end - start
                    if state["other"] > 1 << 16:
                        raise HTTPException(413, "form fields other than 'file' are limited to 64 KiB")

            parser = MultipartParser(boundary, {
                "on_part_begin": on_part_begin, "on_header_field": on_header_field,
                "on_header_value": on_header_value, "on_header_end": on_header_end,
                "on_headers_finished": on_headers_finished, "on_part_data": on_part_data,
            })
            async for chunk in request.stream():
                try:
                    parser.write(chunk)
                except (UploadTooLarge, HTTPException):
                    raise
                except Exception as exc:
                    raise HTTPException(400, f"malformed multipart body ({exc})") from None
            try:
                parser.finalize()
            except Exception as exc:
                raise HTTPException(400, f"malformed multipart body ({exc})") from None
            if not state["found"]:
                raise HTTPException(422, "the multipart form needs a field named 'file' holding the volume")
            filename = state["filename"]
        elif mime in (b"application/octet-stream", b""):
            async for chunk in request.stream():
                sink.write(chunk)
            filename = request.query_params.get("filename")
        else:
            raise HTTPException(415, f"send the volume as multipart/form-data (field 'file') or application/octet-stream, not {mime.decode('latin-1')[:60]!r}")
        sink.close()
        if sink.size == 0:
            raise HTTPException(400, "the uploaded file is empty")
        return sink, filename
    except UploadTooLarge:
        sink.discard()
        raise too_large from None
    except BaseException:
        sink.discard()
        raise


def _check_token(request: Request) -> None:
    token = request.app.state.store.settings.token
    if not token:
        return
    auth = request.headers.get("authorization", "")
    scheme, _, given = auth.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise HTTPException(401, "missing or invalid bearer token (FVR_TOKEN is set)",
                            headers={"WWW-Authenticate": "Bearer"})


VolumeId = Annotated[str, PathParam(pattern=ID_PATTERN, description="24 hex digits")]


def _upload_settings(fmt, quality, shading, physical, shape, dtype, byteorder, array, spacing):
    s = {"format": fmt, "quality": quality, "shading": bool(shading), "physical": bool(physical),
         "spacing": spacing}
    if fmt == "raw" or fmt in ("stack", "tiff", "atlas") and shape is not None:
        s.update(shape=list(shape), dtype=str(dtype), byteorder=byteorder)
    if fmt == "npz":
        s["array"] = array
    return s


def _read(path, filename, fmt, shape, dtype, byteorder, array, spacing, physical, max_voxels):
    """The volume and the spacing to render with: the query's, else the file's (``physical``),
    else cubic voxels.  A given spacing also lets a file whose header spacing is invalid in."""
    override = spacing if spacing is not None else (None if physical else (1.0, 1.0, 1.0))
    vol, meta = fio.read_volume(path, name=filename, fmt=fmt, shape=shape, dtype=dtype,
                                byteorder=byteorder, array=array, max_voxels=max_voxels, spacing=override)
    return vol, meta, tuple(float(v) for v in meta["spacing"])


# ---------------------------------------------------------------------------- the app
def _warm(store: Store) -> dict:
    """Compile and exercise every kernel before the first request (Numba caches to disk)."""
    t0 = time.perf_counter()
    timings = {}
    tiny = np.zeros((12, 10, 8), np.float32)
    tiny[3:9, 2:8, 2:6] = 1.0
    s = fvr.prepare(tiny, shading=True)
    timings["prepare_tiny"] = time.perf_counter() - t0
    spec = None
    if store.demo_id:
        try:
            _, spec = store.spectrum(store.demo_id)
        except StoreError:
            spec = None
    spec = spec or s
    t1 = time.perf_counter()
    lights = [fvr.Light((1, 1, 1), (1, 0.4, 0.4)), fvr.Light((-1, 0.5, 1), (0.4, 0.4, 1))]
    for preview in (False, True):
        img = fvr.render(spec, fvr.View(30, 20, 0), preview=preview)
        imaging.render_image(img, "png")
        imaging.render_image(img, "jpg", mode="xray")
        if spec.shading:
            rgb = fvr.render(spec, fvr.View(30, 20, 0), preview=preview, lights=lights, ambient=0.2, depth_cue=0.3)
            imaging.render_image(rgb, "webp")
    timings["render"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0
    return timings


def _ensure_demo(store: Store) -> None:
    vol, meta = fio.load_demo()
    settings = {"demo": True, "quality": "balanced", "shading": True, "physical": True}
    sha = hashlib.sha256(fio.DEMO_PATH.read_bytes()).hexdigest()
    vid = volume_id(sha, settings)
    store.demo_id = vid
    rec = store.get(vid)
    if rec is not None and rec.status == "ready":
        return
    rec = Record(id=vid, name=meta["name"], shape=list(vol.shape), dtype=meta["dtype"], format="npz",
                 spacing=list(meta["spacing"]), quality="balanced", shading=True, source="demo",
                 created=0.0)
    store.submit(rec, vol, wait=True)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings.from_env()
    static_dir = _find_static()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        store = Store(settings)
        app.state.store = store
        app.state.render_slots = threading.BoundedSemaphore(settings.render_threads)
        n = store.load_persisted()
        if settings.demo:
            await run_in_threadpool(_ensure_demo, store)
        timings = await run_in_threadpool(_warm, store)
        app.state.warm = timings
        log.warning("fvr-numba service ready: %d stored volume(s), demo %s, warm-up %.1f s, data in %s",
                    n, store.demo_id, timings["total"], store.dir)
        yield
        store.close()

    app = FastAPI(
        responses=ERROR_RESPONSES,
        title="fvr-numba",
        version=fvr.__version__,
        description="Frequency-domain volume rendering (Totsuka & Levoy 1993): upload a volume, "
                    "then fetch any view of it as an image.",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    _install_docs(app)
    app.add_middleware(SecurityHeaders)

    # ------------------------------------------------------------------ errors
    @app.exception_handler(StoreError)
    async def _store_error(request, exc: StoreError):
        return JSONResponse({"detail": exc.detail}, status_code=exc.status)

    for typ, _code in ERROR_STATUS:
        @app.exception_handler(typ)
        async def _mapped(request, exc):
            return JSONResponse({"detail": str(exc)}, status_code=status_for(exc))

    @app.exception_handler(Exception)
    async def _unexpected(request, exc):
        log.exception("unexpected error on %s", request.url.path)
        return JSONResponse({"detail": "internal server error"}, status_code=500)

    @app.exception_handler(RequestValidationError)
    async def _validation(request, exc: RequestValidationError):
        errors = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("query", "path"))
            errors.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return JSONResponse({"detail": "; ".join(errors) or "invalid request"}, status_code=422)

    def store_of(request: Request) -> Store:
        return request.app.state.store

    # ------------------------------------------------------------------ API
    @app.get("/api/health", tags=["service"])
    def health(request: Request):
        store = store_of(request)
        s = store.settings
        return {
            "status": "ok", "version": fvr.__version__, "demo": store.demo_id,
            "warm_seconds": round(request.app.state.warm["total"], 3),
            "threading_layer": fvr._jit.threading_layer(),
            "formats": list(fio.FORMATS),
            "limits": {"max_upload_mb": s.max_upload_mb, "max_voxels": s.max_voxels, "cache_mb": s.cache_mb,
                       "max_side": MAX_SIDE, "max_lights": imaging.MAX_LIGHTS},
            "auth": bool(s.token),
            "cache": {"spectra": len(store.spectra), "spectra_mb": round(store.spectra.bytes / 2**20, 2),
                      "frames": len(store.frames)},
        }

    @app.post(
        "/api/volumes", status_code=202, tags=["volumes"],
        openapi_extra={"requestBody": {"required": True, "content": {
            "multipart/form-data": {"schema": {"type": "object", "required": ["file"],
                                               "properties": {"file": {"type": "string", "format": "binary"}}}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        }}},
    )
    async def upload(
        request: Request,
        quality: Literal["fast", "balanced", "high"] = "balanced",
        shading: bool = True,
        shape: Annotated[str | None, Query(max_length=64, description=".raw, raw slices in an archive, an atlas: z,y,x")] = None,
        dtype: Annotated[str, Query(max_length=16, description=".raw and raw slices")] = "uint16",
        byteorder: Literal["little", "big"] = "little",
        array: Annotated[str | None, Query(max_length=128, description=".npz: member name (default the first)")] = None,
        format: Annotated[Literal[fio.format_names()] | None, Query(description="override detection by file name (dicom: a .zip of a series' slices; stack: a .zip/.tar(.gz) of image or raw slices or of a .nhdr and its data files; tiff: multi-page; atlas: one image tiled with the slices, needs shape)")] = None,
        spacing: Annotated[str | None, Query(max_length=64, description="dz,dy,dx voxel spacing in mm (overrides the file's; .npy/.raw have none)")] = None,
        physical: Annotated[bool, Query(description="render with the file's voxel spacing (false: cubic voxels)")] = True,
        filename: Annotated[str | None, Query(max_length=512, description="name for octet-stream uploads")] = None,
    ):
        """Upload a volume (multipart field ``file``); answers 202 with its record at once while
        the spectrum is prepared in the background.  Poll ``GET /api/volumes/{id}``."""
        _check_token(request)
        store = store_of(request)
        # parameters first: a bad query costs no upload
        try:
            raw_shape = fio.parse_shape(shape) if shape is not None else None
            if format == "raw" or raw_shape is not None:
                fio.parse_dtype(dtype, byteorder)
            sp = fio.parse_spacing(spacing) if spacing is not None else None
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        sink, fname = await _receive_upload(request, store)
        try:
            fmt = format or fio.sniff_format(sink.path, fname)
            if fmt == "raw" and raw_shape is None:
                raise HTTPException(422, "a .raw upload needs the query shape=z,y,x (and dtype, byteorder)")
            settings_key = _upload_settings(fmt, quality, shading, physical, raw_shape, dtype, byteorder, array,
                                            list(sp) if sp else None)
            vid = volume_id(sink.sha.hexdigest(), settings_key)
            existing = store.get(vid)
            if existing is not None and existing.status != "failed":
                return JSONResponse(existing.public(), status_code=202)
            vol, meta, sp0 = await run_in_threadpool(
                _read, sink.path, fname, fmt, raw_shape, dtype, byteorder, array, sp, physical,
                store.settings.max_voxels)
        finally:
            sink.discard()
        rec = Record(id=vid, name=display_name(fname or filename), shape=list(vol.shape), dtype=meta["dtype"],
                     format=fmt, spacing=[float(v) for v in sp0], quality=quality, shading=bool(shading),
                     reoriented=str(meta.get("reoriented", "")))
        rec = store.submit(rec, vol)
        return JSONResponse(rec.public(), status_code=202)

    @app.get("/api/volumes", tags=["volumes"])
    def list_volumes(request: Request):
        """Every volume, oldest first."""
        return [r.public() for r in store_of(request).list()]

    @app.get("/api/volumes/{vid}", tags=["volumes"])
    def get_volume(request: Request, vid: VolumeId):
        """A volume's record: ``status`` (preparing | ready | failed) and ``progress`` 0..1."""
        return store_of(request).require(vid).public()

    @app.delete("/api/volumes/{vid}", status_code=204, tags=["volumes"])
    def delete_volume(request: Request, vid: VolumeId):
        _check_token(request)
        store_of(request).delete(vid)
        return Response(status_code=204)

    @app.get(
        "/api/volumes/{vid}/view.{fmt}", tags=["views"],
        response_class=Response,
        responses={200: {"content": {"image/png": {}, "image/webp": {}, "image/jpeg": {},
                                     "application/octet-stream": {"description": "view.npy: float32 line integrals"}}},
                   304: {"description": "not modified (ETag)"}, 409: {"description": "still preparing"}},
    )
    def view(request: Request, vid: VolumeId, fmt: Literal["png", "webp", "jpg", "npy"],
             p: Annotated[ViewParams, Depends()]):
        """One rendered view: 8-bit grey, or RGB with ``lights``/``ambient``.  ``preview=true``
        renders half the pixels per axis (the paper's low-resolution preview).  ``view.npy``
        returns the line integrals themselves (value x length, float32, (H, W) or (H, W, 3)) as a
        NumPy file, for DRRs and measurements: the display parameters (window, gamma, invert,
        mode, quality) do not apply to it."""
        store = store_of(request)
        rec, spec = store.spectrum(vid)
        key = (vid, fmt) + p.key
        etag = '"' + hashlib.sha1(repr(("v1", fvr.__version__) + key).encode()).hexdigest()[:32] + '"'
        inm = request.headers.get("if-none-match")
        cached = store.frames.get(key)
        if inm and etag in [t.strip().removeprefix("W/") for t in inm.split(",")]:
            return Response(status_code=304, headers={"ETag": etag, "Cache-Control": "private, max-age=3600"})
        if cached is None:
            size, pixel, center = p.geometry(spec.shape, spec.spacing)
            if p.lights and not spec.shading:
                raise HTTPException(422, "lights need a volume prepared with shading=true")
            t0 = time.perf_counter()
            with request.app.state.render_slots:
                img = fvr.render(spec, p.view, size, pixel_size=pixel, center=center, depth_cue=p.depth_cue,
                                 depth_cue_mode=p.depth_cue_mode,
                                 ambient=p.ambient, lights=p.lights or None, preview=p.preview, clip=p.clip)
                t1 = time.perf_counter()
                if fmt == "npy":
                    data, media, info = imaging.npy_bytes(img), "application/octet-stream", None
                else:
                    data, media, info = imaging.render_image(img, fmt, window=p.window, gamma=p.gamma,
                                                             invert=p.invert, mode=p.mode, k=p.k,
                                                             quality=p.quality, return_info=True)
            t2 = time.perf_counter()
            headers = {
                "ETag": etag, "Cache-Control": "private, max-age=3600",
                "X-FVR-Range": f"{float(img.min()):.6g},{float(img.max()):.6g}",
                "X-FVR-Size": f"{img.shape[1]}x{img.shape[0]}",
                # the returned image's geometry (a preview has half the pixels, each twice as large)
                "X-FVR-Pixel-Size": f"{pixel * (2.0 if p.preview else 1.0):.9g}",
                "X-FVR-Center": f"{center[0]:.9g},{center[1]:.9g}",
                "X-FVR-Spacing": ",".join(f"{v:.9g}" for v in spec.spacing),
                "Server-Timing": f"render;dur={1e3 * (t1 - t0):.1f}, encode;dur={1e3 * (t2 - t1):.1f}",
            }
            if info is not None:
                headers["X-FVR-Window"] = "{:.6g},{:.6g}".format(*info["window"])
            else:
                headers["Content-Disposition"] = f'attachment; filename="view-{vid[:8]}.npy"'
            cached = (data, media, headers)
            store.frames.put(key, cached, len(data) + 512)
        data, media, headers = cached
        return Response(content=data, media_type=media, headers=headers)

    # ------------------------------------------------------------------ the page
    if static_dir is not None:
        app.mount("/static", StaticFiles(directory=static_dir), name="static")

        @app.get("/", include_in_schema=False)
        def index():
            return FileResponse(static_dir / "index.html", media_type="text/html",
                                headers={"Cache-Control": "no-cache"})
    else:
        @app.get("/", include_in_schema=False)
        def index_missing():
            return JSONResponse({"detail": "the page (static/) is not installed; the API is at /docs"})

    return app


def _install_docs(app: FastAPI) -> None:
    """Swagger UI from a vendored copy (fastapi-offline's files) when present: /docs works offline."""
    from fastapi.openapi.docs import get_swagger_ui_html

    try:
        import fastapi_offline

        assets = Path(fastapi_offline.__file__).parent / "static"
    except ImportError:
        assets = None
    if assets is not None and (assets / "swagger-ui-bundle.js").is_file():
        app.mount("/static-offline-docs", StaticFiles(directory=assets), name="static-offline-docs")
        js, css, icon = ("/static-offline-docs/swagger-ui-bundle.js", "/static-offline-docs/swagger-ui.css",
                         "/static-offline-docs/favicon.png")
    else:
        js, css, icon = (None, None, None)

    @app.get("/docs", include_in_schema=False)
    def docs():
        kw = {}
        if js:
            kw = dict(swagger_js_url=js, swagger_css_url=css, swagger_favicon_url=icon)
        return get_swagger_ui_html(openapi_url=app.openapi_url, title="fvr-numba API", **kw)
