"""Renders as bounded jobs: every view, preview and turntable has a cost predicted from its
:class:`fvr_numba.Renderer` plan and is admitted against the memory budget before anything is
allocated; the work runs in a worker thread and stops when the client goes away or the server
shuts down.

* Over the per-request limit (:func:`request_limit`: ``FVR_RENDER_MB``, by default a quarter of
  the memory budget and at most 1 GiB) a request is a 422 that names its cost and the limit.
* Otherwise its bytes are reserved in the store's memory ledger (the budget ``FVR_MEMORY_MB``
  that preparations and uploads share); when they do not fit beside what is held now, the
  request waits up to ``render_wait_seconds`` and is then a 503 with ``Retry-After``.
* ``cancelled()`` -- true once the client has disconnected or the server is shutting down -- is
  checked by the renderer between its stages and between a film's frames.
"""

from __future__ import annotations

import threading

import anyio
from fastapi import HTTPException, Request
from fastapi.responses import Response

from fvr_numba.rendering import RenderCancelled

from .memory import gb

#: The per-request share of the budget when FVR_RENDER_MB is not set, and its cap.
REQUEST_FRACTION = 0.25
REQUEST_CAP_BYTES = 1 << 30
#: How long a render waits for room in the budget before its 503 (seconds), and the Retry-After.
WAIT_SECONDS = 5.0
RETRY_AFTER = 2
#: How often the client's connection is checked while a render runs (seconds).
POLL_SECONDS = 0.2


def request_limit(settings) -> int:
    """The most one render request may hold (bytes): ``settings.render_mb`` when set, else
    :data:`REQUEST_FRACTION` of the memory budget, at most :data:`REQUEST_CAP_BYTES`."""
    mb = getattr(settings, "render_mb", None)
    if mb:
        return int(mb * (1 << 20))
    return int(min(REQUEST_CAP_BYTES, REQUEST_FRACTION * settings.memory_bytes))


class Admission:
    """A render's hold on the memory budget (a context manager): a 422 over the per-request
    limit, a 503 with ``Retry-After`` when the bytes do not fit beside the others' in time."""

    def __init__(self, store, nbytes: int, what: str, cancelled=None):
        self.store, self.nbytes, self.what, self.cancelled = store, int(nbytes), what, cancelled
        self.token = None

    def __enter__(self):
        settings = self.store.settings
        limit = request_limit(settings)
        if self.nbytes > limit:
            raise HTTPException(
                422,
                f"{self.what} needs about {gb(self.nbytes)} of memory, over the limit of {gb(limit)} per request "
                "(FVR_RENDER_MB): ask for a smaller size, fewer frames or less zoom",
            )
        wait = float(getattr(settings, "render_wait_seconds", WAIT_SECONDS))
        self.token = self.store.memory.reserve(self.nbytes, self.what, timeout=wait, cancelled=self.cancelled)
        if self.token is None:
            if self.cancelled is not None and self.cancelled():
                raise RenderCancelled("the render was cancelled while waiting for memory")
            raise HTTPException(
                503,
                f"the server is busy: {self.what} needs {gb(self.nbytes)} of memory and the budget is in use; "
                f"try again in {RETRY_AFTER} s",
                headers={"Retry-After": str(RETRY_AFTER)},
            )
        return self

    def __exit__(self, *exc):
        self.store.memory.release(self.token)
        self.token = None


async def run(request: Request, work):
    """``work(cancelled)`` in a worker thread; ``cancelled()`` turns true when the client
    disconnects or the application's ``shutting_down`` event is set.  A cancelled render
    answers 503 (nobody may be listening)."""
    gone = threading.Event()
    shutdown = getattr(request.app.state, "shutting_down", None)

    def cancelled() -> bool:
        return gone.is_set() or (shutdown is not None and shutdown.is_set())

    async def watch():
        while not gone.is_set():
            if await request.is_disconnected():
                gone.set()
                return
            await anyio.sleep(POLL_SECONDS)

    result, error = None, None
    async with anyio.create_task_group() as tg:
        tg.start_soon(watch)
        try:
            result = await anyio.to_thread.run_sync(work, cancelled)
        except BaseException as exc:  # raised below, outside the task group (no ExceptionGroup)
            error = exc
        tg.cancel_scope.cancel()
    if isinstance(error, RenderCancelled):
        return Response(f"{error}", status_code=503, headers={"Retry-After": str(RETRY_AFTER)}, media_type="text/plain")
    if error is not None:
        raise error
    return result
