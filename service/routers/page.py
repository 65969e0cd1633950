"""The rotate page (``/`` and ``/static/...``), the API docs (``/docs``) and ``/api/health``.

The page is the package data of :data:`PAGE_PACKAGE` (the repository's ``static/`` folder),
found with :mod:`importlib.resources`; the Swagger UI is fastapi-offline's vendored copy, so
both work without a network.
"""

from __future__ import annotations

import functools
from importlib import resources
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

import fvr_numba as fvr
from fvr_numba import io as fio
from fvr_numba import parsing

from ..deps import get_store
from ..params import MAX_SIDE
from ..store import Store, mapping

#: The package whose data is the page (the repository's static/ folder).
PAGE_PACKAGE = "fvr_numba.service.static"
#: Where the Swagger UI's files are served.
DOCS_ASSETS = "/static-offline-docs"

router = APIRouter()


@functools.cache
def page_dir() -> Path | None:
    """The folder of the installed page (package data of :data:`PAGE_PACKAGE`).

    Returns
    -------
    Path | None
        The folder holding ``index.html``, or None when the page is missing (or not on a file
        system, e.g. in a zip: then ``/`` says so and the API still works).
    """
    index = resources.files(PAGE_PACKAGE).joinpath("index.html")
    return index.parent if isinstance(index, Path) and index.is_file() else None


@functools.cache
def swagger_dir() -> Path | None:
    """fastapi-offline's copy of the Swagger UI, or None (then ``/docs`` loads it from its CDN)."""
    try:
        import fastapi_offline
    except ImportError:
        return None
    assets = Path(fastapi_offline.__file__).parent / "static"
    return assets if (assets / "swagger-ui-bundle.js").is_file() else None


class PageFiles(StaticFiles):
    """The page's files; the package's own ``__init__.py`` and ``__pycache__/`` are not served."""

    def lookup_path(self, path: str):
        if any(part.startswith("__") for part in Path(path).parts):
            return "", None
        return super().lookup_path(path)


def mount_files(app: FastAPI) -> None:
    """Serve the Swagger UI's files (under :data:`DOCS_ASSETS`) and the page's (``/static``).

    Parameters
    ----------
    app : FastAPI
        The application; routers cannot carry mounts, so they are mounted on it directly.
    """
    if swagger_dir() is not None:
        app.mount(DOCS_ASSETS, StaticFiles(directory=swagger_dir()), name="static-offline-docs")
    if page_dir() is not None:
        app.mount("/static", PageFiles(directory=page_dir()), name="static")


@router.get("/docs", include_in_schema=False)
def docs(request: Request):
    kw = {}
    if swagger_dir() is not None:
        kw = dict(
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png",
        )
    return get_swagger_ui_html(openapi_url=request.app.openapi_url, title="fvr-numba API", **kw)


@router.get("/api/health", tags=["service"])
def health(request: Request, store: Annotated[Store, Depends(get_store)]):
    """The service's state: its limits (the memory budget, the voxel limit derived from it and
    the upload limit, with ``derived`` naming those not set by the environment), the caches, and
    the preparation queue with what holds the memory budget; ``state`` is ``"warming"`` while the
    kernels compile and the demo prepares behind the listening server (``warm_stage`` says which),
    then ``"ready"``."""
    s = store.settings
    warm = request.app.state.warm
    return {
        "status": "ok",
        "version": fvr.__version__,
        "demo": store.demo_id,
        # "warming" while the kernels compile and the demo prepares (the server answers meanwhile)
        "state": warm["state"],
        "warm_stage": warm["stage"],
        "warm_seconds": None if warm["total"] is None else round(warm["total"], 3),
        "threading_layer": fvr._jit.threading_layer(),
        "formats": list(fio.FORMATS),
        "limits": {
            "memory_mb": s.memory_mb,
            "max_voxels": s.max_voxels,
            "max_upload_mb": s.max_upload_mb,
            "derived": list(s.derived),
            "cache_mb": s.cache_mb,
            "cache_count": store.spectra.lru.max_items,
            "max_side": MAX_SIDE,
            "max_lights": parsing.MAX_LIGHTS,
        },
        "auth": bool(s.token),
        "cache": {
            "spectra": len(store.spectra),
            "spectra_mb": round(store.spectra.bytes / 2**20, 2),
            "frames": len(store.frames),
        },
        # file descriptors in use and the process's limit (mapped spectra hold none)
        "descriptors": {"open": mapping.open_descriptors(), "limit": mapping.descriptor_limit()},
        "preparation": store.status(),
        # what the start-up found: counts, and the records set aside with their errors
        "startup": store.startup_report,
    }


@router.get("/", include_in_schema=False)
def index():
    folder = page_dir()
    if folder is None:
        return JSONResponse({"detail": "the page (static/) is not installed; the API is at /docs"})
    return FileResponse(folder / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})
