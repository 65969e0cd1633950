"""The HTTP service: upload volumes, watch them prepare, fetch rendered views, and the page.

    fvr serve                       # or: uvicorn --factory fvr_numba.service.app:create_app

Endpoints (OpenAPI at ``/docs``): ``POST /api/volumes``, ``GET /api/volumes``,
``GET|DELETE /api/volumes/{id}``, ``GET /api/volumes/{id}/view.{png,webp,jpg,npy}``,
``GET /api/volumes/{id}/turntable.{gif,webp}``, ``GET /api/health``; the page at ``/``.

:func:`create_app` assembles the rooms: the routers (:mod:`.routers.page`, :mod:`.routers.volumes`,
:mod:`.routers.views`, :mod:`.routers.turntable`), the error table (:mod:`.errors`), the security headers
(:mod:`.middleware`) and, in its lifespan, the volume store (:mod:`.store`) with the demo
prepared and every kernel compiled behind the listening server (``/api/health``'s ``state`` is
``"warming"`` until then).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import threading
import time

import numpy as np
from fastapi import FastAPI

import fvr_numba as fvr
from fvr_numba import imaging
from fvr_numba import io as fio

from .connections import install_log_limits
from .errors import ERROR_RESPONSES, install_error_handlers
from .middleware import HeadAsGet, SecurityHeaders, SendBudget
from .routers import page, turntable, views, volumes
from .settings import Settings
from .store import Record, Store, StoreError, volume_id

log = logging.getLogger("fvr.service")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The FastAPI application.

    Parameters
    ----------
    settings : Settings, optional
        Limits, data directory, token and demo; by default :meth:`Settings.from_env` (the
        ``FVR_*`` environment variables), which is what ``uvicorn --factory`` gets.

    Returns
    -------
    FastAPI
        The application.  Its lifespan opens the store (taking the data directory's lock) and
        starts the warm-up in a thread: the kernels compiled (two processes filling the disk
        cache), the demo volume prepared (unless ``settings.demo`` is false), every kernel run
        once; requests are served meanwhile (``/api/health``: ``"state": "warming"``, then
        ``"ready"``).  On shutdown it sets ``app.state.shutting_down``
        (a ``threading.Event`` that long work checks between its stages; ``fvr serve`` sets it
        at the signal) and closes the store, which stops the preparation in flight.
    """
    if settings is None:
        settings = Settings.from_env()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        install_log_limits()  # repeated accept failures and refused connections: one line per 10 s
        app.state.shutting_down.clear()
        store = Store(settings)
        app.state.store = store
        app.state.render_slots = threading.BoundedSemaphore(settings.render_threads)
        n = store.load_persisted()
        # the server listens at once; the demo and the kernels warm up behind it (/api/health
        # says "warming" until then): kernel compilation in parallel processes first, then the
        # demo, then the renders, previews first
        app.state.warm = {"state": "warming", "stage": "starting", "total": None}
        threading.Thread(target=_warm_up, args=(app, store, n), name="fvr-warm-up", daemon=True).start()
        yield
        app.state.shutting_down.set()  # (fvr serve sets it at the signal already)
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
    app.state.settings = settings
    # set once the server shuts down: long work (renders, preparations) stops between its stages
    app.state.shutting_down = threading.Event()
    app.add_middleware(SendBudget)  # innermost: it sees the bodies HEAD then drops
    app.add_middleware(HeadAsGet)
    app.add_middleware(SecurityHeaders)
    install_error_handlers(app)
    page.mount_files(app)
    for router in (page.router, volumes.router, views.router, turntable.router):
        app.include_router(router)
    return app


def _warm_up(app: FastAPI, store: Store, n: int) -> None:
    """The background warm-up: the kernels compiled into the disk cache by two processes at once
    (:func:`fvr_numba.kernels.warm.warm_parallel`), the demo prepared, every kernel exercised;
    ``app.state.warm`` says where it is (``/api/health``)."""
    from fvr_numba.kernels.warm import warm_parallel

    warm = app.state.warm
    t0 = time.perf_counter()
    try:
        warm["stage"] = "compiling"
        warm["parallel"] = warm_parallel()
        if store.settings.demo and not app.state.shutting_down.is_set():
            warm["stage"] = "demo"
            _ensure_demo(store)
        if not app.state.shutting_down.is_set():
            warm["stage"] = "renders"
            warm.update(_warm(store))
    except Exception as exc:  # a warm-up that fails leaves the kernels to compile on first use
        log.warning("warm-up stopped: %s", type(exc).__name__)
        warm["error"] = type(exc).__name__
    warm["total"] = time.perf_counter() - t0
    if getattr(app.state, "freeze_heap", False):  # fvr serve: what the warm-up made, as at start-up
        from .serving import freeze_heap

        freeze_heap()
    warm["stage"] = "done"
    warm["state"] = "ready"
    log.warning(
        "fvr-numba service ready: %d stored volume(s), demo %s, warm-up %.1f s, data in %s",
        n,
        store.demo_id,
        warm["total"],
        store.dir,
    )


def _warm(store: Store) -> dict:
    """Compile and exercise every kernel (Numba caches to disk), previews first."""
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
    for preview in (True, False):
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
    rec = Record(
        id=vid,
        name=meta["name"],
        shape=list(vol.shape),
        dtype=meta["dtype"],
        format="npz",
        spacing=list(meta["spacing"]),
        quality="balanced",
        shading=True,
        source="demo",
        created=0.0,
    )
    try:
        store.submit(rec, vol, wait=True)
    except StoreError as exc:  # e.g. a memory budget too small even for the demo
        log.warning("demo volume not loaded: %s", exc)
        store.demo_id = None
