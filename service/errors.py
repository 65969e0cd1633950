"""Errors as HTTP answers: one table from exception types to statuses, and the handlers.

The store, the readers and the core raise plain exceptions; only this table knows what status
each one is.  Every error answer is JSON ``{"detail": "..."}`` (a sentence, never a traceback).
"""

from __future__ import annotations

import logging

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

import fvr_numba as fvr
from fvr_numba import io as fio

from .store import Busy, DiskFull, Failed, InsufficientMemory, NotFound, NotReady, Unavailable

log = logging.getLogger("fvr.service")

#: Exception types to HTTP statuses: the store's, then the core's and readers' (first match wins).
ERROR_STATUS: tuple[tuple[type, int], ...] = (
    (NotFound, 404),
    (NotReady, 409),
    (Failed, 409),
    (Busy, 503),
    (Unavailable, 503),
    (DiskFull, 507),
    (InsufficientMemory, 507),
    (fio.UnsupportedFormatError, 415),
    (fio.VolumeTooLargeError, 413),
    (fio.VolumeError, 400),
    (fvr.SpectrumFileError, 409),
    (ValueError, 422),
    (TypeError, 422),
)


class ErrorBody(BaseModel):
    """Every error answer: JSON ``{"detail": "..."}`` (a sentence, never a traceback); a 400 for
    raw slices whose layout the reader could guess adds ``layout`` (``shape``, ``dtype``,
    ``byteorder``: :attr:`fvr_numba.io.VolumeError.layout`)."""

    detail: str
    layout: dict | None = None


#: Declared on every route, so the OpenAPI description matches what the service answers.
ERROR_RESPONSES = {
    code: {"model": ErrorBody, "description": text}
    for code, text in (
        (400, "corrupt or unusable input"),
        (401, "missing or invalid bearer token"),
        (404, "unknown volume"),
        (409, "volume still preparing, or failed"),
        (413, "upload or volume too large"),
        (415, "unsupported format or content type"),
        (422, "invalid parameters"),
        (503, "too many preparations pending, or a resource of the server short for a moment (Retry-After)"),
        (507, "the preparation needs more memory than the budget, or more disk than is free"),
    )
}


def status_for(exc: BaseException) -> int:
    """The HTTP status of an exception.

    Parameters
    ----------
    exc : BaseException
        What a handler raised.

    Returns
    -------
    int
        The status of the first entry of :data:`ERROR_STATUS` that ``exc`` is an instance of;
        500 for anything else.
    """
    for typ, code in ERROR_STATUS:
        if isinstance(exc, typ):
            return code
    return 500


def install_error_handlers(app: FastAPI) -> None:
    """Answer the types of :data:`ERROR_STATUS` with their status (and ``Retry-After`` for those
    that carry ``retry_after``: the 503s), a failed validation with 422 (one line naming each bad
    parameter) and anything unexpected with a logged 500.

    Parameters
    ----------
    app : FastAPI
        The application to install the handlers on.
    """
    for typ, _code in ERROR_STATUS:

        @app.exception_handler(typ)
        async def _mapped(request, exc):
            retry = getattr(exc, "retry_after", None)
            headers = {"Retry-After": str(int(retry))} if retry else None
            body = {"detail": str(exc)}
            if getattr(exc, "layout", None):  # the reader's guess of a raw layout
                body["layout"] = exc.layout
            return JSONResponse(body, status_code=status_for(exc), headers=headers)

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
