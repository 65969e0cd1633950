"""Bounds on connections, so that idle or slow clients cannot hold the server's descriptors.

uvicorn times out a keep-alive connection only between requests, and never one that has not
sent a request yet: ~20,000 idle connections ran the process out of file descriptors (and each
refused ``accept`` logged a traceback).  :func:`bounded_protocol` makes uvicorn's h11 protocol
with

* a **head deadline**: a request's line and headers must arrive within ``header_seconds`` of
  the connection (or of the first byte of a request after the previous one), or the
  connection is closed (a slowloris sending a byte at a time is bounded too);
* a **body idle bound**: a request body that sends nothing for ``read_seconds`` is dropped
  (not counted while the application itself does not read);
* a **connection limit**: beyond ``limit`` open connections a new one is answered 503 with
  ``Retry-After`` and closed at once (uvicorn's own ``limit_concurrency`` stays as a backstop),
  and after :attr:`AcceptGate.burst` such refusals the server stops accepting
  (:class:`AcceptGate`) until it is below its limit again: in a flood of ~20,000 connections
  the event loop otherwise spent all its time accepting and refusing them, and the requests of
  clients already connected waited behind them (a 64-px view 11-26 s, measured); new
  connections wait in the kernel's listen queue meanwhile, as at HAProxy's ``maxconn``;
* a **reading bound**: a client that leaves the server's buffer for it full (64 KiB) for
  ``read_seconds`` -- it reads nothing of its answer, or next to nothing -- is dropped (its
  buffered bytes freed), so a client that never reads cannot hold an answer for ever (:class:`~fvr_numba.service.middleware.SendBudget`
  counts large answers in the memory budget while they are sent).

:class:`RateLimited` is the logging filter that keeps repeated faults (refused accepts,
refused connections) to one line per interval with a count.
"""

from __future__ import annotations

import logging
import random
import threading
import time

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

#: What a connection over the limit is told before it is closed.
REFUSED = (
    b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 2\r\n"
    b"connection: close\r\ncontent-length: 68\r\n\r\n"
    b'{"detail": "the server has too many connections; try again shortly"}'
)

log = logging.getLogger("fvr.service")

#: The kernel's listen queue (uvicorn's ``backlog``), which is also how many connections the event
#: loop accepts at once when the listening socket is readable: uvicorn's 2048 made one such batch
#: of a flood's connections take ~0.4 s of the loop.
BACKLOG = 256


def derived_limit_concurrency(descriptors: int) -> int:
    """Connections at once by default: half of the descriptors left after 64 for files and
    threads, between 32 and 4096.

    Parameters
    ----------
    descriptors : int
        The process's descriptor limit (``RLIMIT_NOFILE``'s soft limit).

    Returns
    -------
    int
    """
    return int(max(32, min(4096, (descriptors - 64) // 2)))


class _BoundedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the head deadline, the body idle bound and the connection
    limit (class attributes, set by :func:`bounded_protocol`)."""

    header_seconds: float = 10.0
    read_seconds: float = 30.0
    limit: int | None = None
    gate: AcceptGate | None = None

    def __init__(self, *args, server_state, **kwargs):
        # at the limit already when accepted: refused without uvicorn's h11 state (what a
        # flood's connections cost is then this and the 503); the others are checked again
        # when made, since the connections of one accepted batch are all made after it
        self._refused = self._full(server_state.connections)
        self._bound = None  # (kind, TimerHandle) of the running bound
        if self._refused:
            self.connections = server_state.connections
            self.transport = None
            return
        super().__init__(*args, server_state=server_state, **kwargs)

    def _full(self, connections) -> bool:
        return self.limit is not None and len(connections) >= self.limit

    def connection_made(self, transport) -> None:
        self._refused = self._refused or self._full(self.connections)
        if self._refused:
            log.warning(
                "refused a connection: %d open, the limit is %d (FVR_LIMIT_CONCURRENCY)",
                len(self.connections),
                self.limit,
            )
            # never counted: while it waits for its close (a loop iteration later, many of them in
            # a flood) it would push uvicorn's own limit check over and have the requests of the
            # connections already held answered 503 too
            self.transport = transport
            transport.write(REFUSED)
            transport.close()
            if self.gate is not None:
                self.gate.refused(self.connections, self.limit)
            return
        super().connection_made(transport)
        # up to 10 % early, so that a flood's connections, opened together, are not all closed in
        # one turn of the event loop (4096 at once held the other clients' requests ~1 s)
        self._arm("head", self.header_seconds * random.uniform(0.9, 1.0))

    def data_received(self, data: bytes) -> None:
        if self._refused:  # a request sent before the answer: not read, the connection is closing
            return
        super().data_received(data)
        if self.transport.is_closing():
            self._cancel()
        elif self.conn.their_state is h11.IDLE:  # a head is on its way: its deadline runs from its first byte
            if self._bound is None or self._bound[0] != "head":
                self._arm("head", self.header_seconds)
        elif self.conn.their_state is h11.SEND_BODY:  # every chunk of a body restarts its idle bound
            self._arm("body", self.read_seconds)
        else:  # the request is whole: the application has it
            self._cancel()

    def on_response_complete(self) -> None:
        self._cancel()  # between requests uvicorn's keep-alive timeout bounds the idle time
        super().on_response_complete()

    def connection_lost(self, exc) -> None:
        if self._refused:  # never made: nothing of uvicorn's to undo
            return
        self._cancel()
        self._cancel_write()
        super().connection_lost(exc)

    def eof_received(self) -> None:
        if not self._refused:
            super().eof_received()

    def pause_writing(self) -> None:  # the buffer for the client is full: it has to read
        if self._refused:
            return
        super().pause_writing()
        self._cancel_write()
        self._write_bound = self.loop.call_later(self.read_seconds, self._unread)

    def resume_writing(self) -> None:
        self._cancel_write()
        if not self._refused:
            super().resume_writing()

    def _cancel_write(self) -> None:
        if getattr(self, "_write_bound", None) is not None:
            self._write_bound.cancel()
        self._write_bound = None

    def _unread(self) -> None:
        self._write_bound = None
        log.info("closing a connection that read nothing of its answer for %g s", self.read_seconds)
        self.transport.abort()  # not close(): that would wait for the buffer to be read

    def _arm(self, kind: str, seconds: float) -> None:
        self._cancel()
        self._bound = (kind, self.loop.call_later(seconds, self._expired, kind))

    def _cancel(self) -> None:
        if getattr(self, "_bound", None) is not None:
            self._bound[1].cancel()
            self._bound = None

    def _expired(self, kind: str) -> None:
        self._bound = None
        if self.transport.is_closing():
            return
        if kind == "body" and self.flow is not None and self.flow.read_paused:
            self._arm("body", self.read_seconds)  # the application is not reading: not the client's wait
            return
        log.info("closing a connection whose request %s did not arrive in time", "head" if kind == "head" else "body")
        self.transport.close()


class AcceptGate:
    """Stops the server accepting connections while it is at its connection limit.

    Each connection over the limit is answered 503 and closed (:class:`_BoundedH11Protocol`);
    after ``burst`` of them the listening sockets' readers are taken off the event loop and
    put back once fewer than the limit are open, checked every ``pause_seconds`` (then the
    count of refusals starts again).  Meanwhile new connections wait in the kernel's listen
    queue (:data:`BACKLOG`) and are accepted in their turn -- what asyncio itself does for
    ``EMFILE`` and HAProxy at ``maxconn``.  Works on asyncio's selector loops (the service's,
    :func:`~fvr_numba.service.serving.uvicorn_options`); on another loop it does nothing.

    Parameters
    ----------
    burst : int
        Refusals before the sockets are paused.
    pause_seconds : float
        How often a paused gate checks whether it can accept again.
    """

    def __init__(self, burst: int = 64, pause_seconds: float = 0.5):
        self.burst = int(burst)
        self.pause_seconds = float(pause_seconds)
        self.pauses = 0  # how many times it closed (for tests and logs)
        self._loop = None
        self._sockets: list = []
        self._readers: dict = {}  # fd -> (socket, the loop's accept callback, its arguments), while paused
        self._refusals = 0

    def attach(self, loop, servers) -> None:
        """The event loop and the ``asyncio.Server`` objects whose sockets it pauses."""
        self._loop = loop
        self._sockets = [sock for server in servers for sock in server.sockets]

    @property
    def paused(self) -> bool:
        """Whether the sockets are off the loop now."""
        return bool(self._readers)

    def refused(self, connections, limit: int) -> None:
        """A connection was refused (``connections``: the open ones, ``limit``: the limit)."""
        self._refusals += 1
        if self._refusals >= self.burst and not self._readers:
            self._pause(connections, limit)

    def _pause(self, connections, limit: int) -> None:
        selector = getattr(self._loop, "_selector", None)
        if selector is None:
            return
        for sock in self._sockets:
            fd = sock.fileno()
            try:
                handle = selector.get_key(fd).data[0]
            except (KeyError, ValueError):
                continue
            if handle is not None:  # (remove_reader cancels it, which clears its callback)
                self._readers[fd] = (sock, handle._callback, handle._args)
                self._loop.remove_reader(fd)
        if self._readers:
            self.pauses += 1
            log.warning("stopped accepting connections: %d open, the limit is %d", len(connections), limit)
            self._loop.call_later(self.pause_seconds, self._resume, connections, limit)

    def _resume(self, connections, limit: int) -> None:
        if len(connections) >= limit:
            self._loop.call_later(self.pause_seconds, self._resume, connections, limit)
            return
        readers, self._readers, self._refusals = self._readers, {}, 0
        for fd, (sock, callback, args) in readers.items():
            if sock.fileno() == fd:  # not closed meanwhile (a shutdown): its number may be another file's now
                self._loop.add_reader(fd, callback, *args)


def bounded_protocol(
    *, header_seconds: float, read_seconds: float, limit: int | None, gate: AcceptGate | None = None
) -> type:
    """uvicorn's h11 protocol class with these bounds (pass it as ``uvicorn.Config(http=...)``).

    Parameters
    ----------
    header_seconds : float
        A request's line and headers must arrive within this.
    read_seconds : float
        A request body that sends nothing for this long is dropped, and so is a client that
        leaves the server's buffer for its answer full for this long.
    limit : int or None
        Most connections open at once (None: no limit of its own).
    gate : AcceptGate, optional
        Told of every refused connection (it stops the server accepting after a burst).

    Returns
    -------
    type
        A subclass of ``uvicorn.protocols.http.h11_impl.H11Protocol``.
    """
    attrs = {"header_seconds": float(header_seconds), "read_seconds": float(read_seconds), "limit": limit, "gate": gate}
    return type("BoundedH11Protocol", (_BoundedH11Protocol,), attrs)


class RateLimited(logging.Filter):
    """At most one record per ``interval`` seconds for each message prefix in ``prefixes``; the
    next one let through says how many were held back, and none carries a traceback (the
    exception's text is kept on its line).  Other records pass untouched.

    Parameters
    ----------
    prefixes : sequence of str
        Messages starting with one of these are limited (each prefix on its own).
    interval : float
        Seconds between two records of one prefix.
    clock : callable, optional
        The time source (``time.monotonic``).
    """

    def __init__(self, prefixes, interval: float = 10.0, clock=time.monotonic):
        super().__init__()
        self.prefixes = tuple(prefixes)
        self.interval = float(interval)
        self.clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        prefix = next((p for p in self.prefixes if msg.startswith(p)), None)
        if prefix is None:
            return True
        now = self.clock()
        with self._lock:
            last = self._last.get(prefix)
            if last is not None and now - last < self.interval:
                self._held[prefix] = self._held.get(prefix, 0) + 1
                return False
            held, self._held[prefix] = self._held.get(prefix, 0), 0
            self._last[prefix] = now
        line = msg.splitlines()[0]
        if record.exc_info and record.exc_info[1] is not None:
            line += f" ({record.exc_info[1]})"
        if held:
            line += f" [{held} more like it in the last {now - last:.0f} s]"
        record.msg, record.args, record.exc_info, record.exc_text = line, (), None, None
        return True


#: The messages limited by :func:`install_log_limits`: asyncio's refused accept (EMFILE ...),
#: uvicorn's refused requests and bad requests, and this module's refused connections.
LIMITED = (
    "socket.accept() out of system resource",
    "Exceeded concurrency limit.",
    "Invalid HTTP request received.",
    "refused a connection",
    "stopped accepting connections",
    "closing a connection whose request",
    "closing a connection that read nothing",
)
_FILTER = RateLimited(LIMITED)
_LOGGERS = ("asyncio", "uvicorn.error", "fvr.service")


def install_log_limits(interval: float | None = None) -> RateLimited:
    """Put the one :class:`RateLimited` filter of :data:`LIMITED` on the asyncio, uvicorn and
    service loggers (again is a no-op); returns it.

    Parameters
    ----------
    interval : float, optional
        Change its interval (seconds).

    Returns
    -------
    RateLimited
    """
    if interval is not None:
        _FILTER.interval = float(interval)
    for name in _LOGGERS:
        logging.getLogger(name).addFilter(_FILTER)
    return _FILTER


def remove_log_limits() -> None:
    """Take the filter of :func:`install_log_limits` off again."""
    for name in _LOGGERS:
        logging.getLogger(name).removeFilter(_FILTER)
