"""``fvr serve``: uvicorn with the service's connection bounds and a shutdown that ends in time.

* The bounds come from :class:`~fvr_numba.service.settings.Settings`
  (:func:`uvicorn_options`): uvicorn's ``timeout_keep_alive``, ``limit_concurrency``,
  ``h11_max_incomplete_event_size`` and ``timeout_graceful_shutdown``, and the protocol of
  :mod:`.connections` (head deadline, body idle bound, connection limit).
* On SIGTERM (or SIGINT) ``app.state.shutting_down`` is set at once, so that renders and
  preparations in flight can stop between their stages; requests still running after
  ``shutdown_seconds`` are cancelled; and should anything still hold the process
  (a thread in native code) a watchdog ends it :data:`WATCHDOG_MARGIN` seconds later, the
  way SIGTERM would have (the data directory is crash-safe: a restart reports an interrupted
  preparation as such).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import os
import signal
import sys
import threading

import uvicorn

from .connections import BACKLOG, AcceptGate, bounded_protocol, derived_limit_concurrency
from .settings import Settings

log = logging.getLogger("fvr.service")

#: Seconds after ``shutdown_seconds`` at which the watchdog ends a process that did not exit.
WATCHDOG_MARGIN = 1.5


def limit_concurrency(settings: Settings) -> int:
    """``settings.limit_concurrency``, or the default from the descriptor limit."""
    if settings.limit_concurrency:
        return int(settings.limit_concurrency)
    from .store.mapping import descriptor_limit

    return derived_limit_concurrency(descriptor_limit())


def uvicorn_options(settings: Settings) -> dict:
    """The keyword arguments of ``uvicorn.Config`` that bound connections.

    Parameters
    ----------
    settings : Settings
        ``keep_alive_seconds``, ``header_seconds``, ``read_seconds``, ``limit_concurrency``,
        ``max_header_bytes``, ``shutdown_seconds``.

    Returns
    -------
    dict
    """
    limit = limit_concurrency(settings)
    gate = AcceptGate()
    return dict(
        http=bounded_protocol(
            header_seconds=settings.header_seconds, read_seconds=settings.read_seconds, limit=limit, gate=gate
        ),
        # the gate pauses the listening sockets of asyncio's selector loop (not uvloop's)
        loop="asyncio",
        backlog=BACKLOG,
        timeout_keep_alive=settings.keep_alive_seconds,
        # the protocol refuses connection limit + 1: uvicorn's own check (which counts the
        # connections too, and answers their requests 503) never cuts in below it
        limit_concurrency=limit + 1,
        h11_max_incomplete_event_size=int(settings.max_header_bytes),
        timeout_graceful_shutdown=max(1, round(settings.shutdown_seconds)),
    )


def freeze_heap() -> None:
    """Move what the process has made so far (Numba's, numpy's and FastAPI's ~150,000 objects at
    start-up) out of the cyclic collector's reach (``gc.freeze``): under a flood of ~20,000
    connections its full collections, walking them all, took 6.2 s of the event loop in 40 s, and
    1.6 s frozen (bench.attack's flood).  ``fvr serve`` calls it at start-up and after the warm-up."""
    gc.collect()
    gc.freeze()


class Server(uvicorn.Server):
    """uvicorn's server that flags the application's ``shutting_down`` event on the signal and
    arms the watchdog."""

    def __init__(self, config: uvicorn.Config, *, shutting_down: threading.Event | None, deadline: float):
        super().__init__(config)
        self.shutting_down = shutting_down
        self.deadline = deadline
        self._watchdog: threading.Timer | None = None

    async def startup(self, sockets=None) -> None:
        await super().startup(sockets)
        freeze_heap()  # what the imports made
        gate = getattr(self.config.http, "gate", None)
        if gate is not None and getattr(self, "servers", None):
            gate.attach(asyncio.get_running_loop(), self.servers)

    def handle_exit(self, sig, frame) -> None:
        if self.shutting_down is not None:
            self.shutting_down.set()
        if self._watchdog is None:
            self._watchdog = threading.Timer(self.deadline, _force_exit, args=(sig,))
            self._watchdog.daemon = True
            self._watchdog.start()
        super().handle_exit(sig, frame)


def _force_exit(sig) -> None:  # pragma: no cover - ends the process
    log.warning("shutdown took longer than its limit; ending the process now")
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    signal.signal(sig, signal.SIG_DFL)
    os.kill(os.getpid(), sig)


def serve(app, settings: Settings, *, host: str, port: int, log_level: str = "info") -> None:
    """Run ``app`` with uvicorn on ``host:port`` until a signal stops it.

    Parameters
    ----------
    app : FastAPI
        From :func:`~fvr_numba.service.app.create_app` (its ``state.shutting_down`` is set on
        the signal).
    settings : Settings
        The connection bounds (:func:`uvicorn_options`).
    host : str
        The address to listen on.
    port : int
        The port.
    log_level : str
        uvicorn's log level.
    """
    app.state.freeze_heap = True  # again after the warm-up (service.app): this process is the server's
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, **uvicorn_options(settings))
    server = Server(
        config,
        shutting_down=getattr(app.state, "shutting_down", None),
        deadline=settings.shutdown_seconds + WATCHDOG_MARGIN,
    )
    server.run()
