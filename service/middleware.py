"""Security headers on every answer: ``X-Content-Type-Options``, a Content-Security-Policy (the
page's, or a looser one for the Swagger UI at ``/docs``), ``Referrer-Policy`` and
``X-Frame-Options``; HEAD answered wherever GET is (:class:`HeadAsGet`); and large answers
counted in the memory budget while they are sent (:class:`SendBudget`)."""

from __future__ import annotations

PAGE_CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
DOCS_CSP = (
    "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
    "script-src 'self' 'unsafe-inline'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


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


class HeadAsGet:
    """Pure ASGI middleware: a HEAD request is handled as the GET of the same URL and answered
    with its status and headers (``Content-Length`` included) and no body, on every route (FastAPI
    routes declare GET only, which made HEAD a 405)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            return await self.app(scope, receive, send)

        async def send_head(message):
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return  # the body's chunks are not sent
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(dict(scope, method="GET"), receive, send_head)


#: Answers of at least this many bytes hold them in the memory budget while they are sent.
SEND_MIN_BYTES = 1 << 20
#: ... and are sent in pieces of this size: a client that does not read holds one piece in the
#: server's buffers, not a copy of the whole body.
SEND_CHUNK = 256 << 10
#: What a large answer that the budget cannot take is replaced with.
_BUSY = b'{"detail": "the server is busy sending other answers; try again in 2 s"}'


def _content_length(message) -> int:
    for k, v in message.get("headers", []):
        if k.lower() == b"content-length":
            try:
                return int(v)
            except ValueError:
                return 0
    return 0


class SendBudget:
    """Pure ASGI middleware: an answer of :data:`SEND_MIN_BYTES` or more (by its
    ``Content-Length``) holds its bytes in the store's memory ledger (``FVR_MEMORY_MB``) until it
    has been handed to the connection, and is handed over in :data:`SEND_CHUNK` pieces, each
    after the previous one left the server's buffer.

    Without it a client that never reads kept a whole copy of its answer in the server's buffers,
    outside the budget: 48 such clients of a 16 MB ``view.npy`` took the server 420 MB past
    ``FVR_MEMORY_MB`` plus its overhead (``bench.attack``).  Now they hold the budget instead: once
    it is full, a large answer is a 503 with ``Retry-After`` at once (had it waited, its body
    would have been held outside the budget meanwhile); renders wait or are refused as when the
    budget is in use; and the connections' reading bound (:mod:`.connections`) drops a client
    that reads nothing, which releases what it held."""

    def __init__(self, app, min_bytes: int = SEND_MIN_BYTES, chunk: int = SEND_CHUNK):
        self.app, self.min_bytes, self.chunk = app, int(min_bytes), int(chunk)

    async def __call__(self, scope, receive, send):
        ledger = getattr(getattr(getattr(scope.get("app"), "state", None), "store", None), "memory", None)
        if scope["type"] != "http" or ledger is None:
            return await self.app(scope, receive, send)
        held = {"token": None, "refused": False}

        async def send_budgeted(message):
            if held["refused"]:
                return  # the answer was replaced by a 503
            if message["type"] == "http.response.start":
                n = _content_length(message)
                if n >= self.min_bytes:
                    # at once or never: a body waiting here would be held outside the budget, and
                    # renders admitted meanwhile would leave more of them waiting
                    held["token"] = ledger.reserve(n, "sending an answer", timeout=0)
                    if held["token"] is None:
                        held["refused"] = True
                        return await self._busy(send)
            elif message["type"] == "http.response.body" and held["token"] is not None:
                return await self._pieces(send, message)
            await send(message)

        try:
            await self.app(scope, receive, send_budgeted)
        finally:
            ledger.release(held["token"])

    async def _pieces(self, send, message) -> None:
        body = memoryview(message.get("body", b""))
        more = message.get("more_body", False)
        if len(body) <= self.chunk:
            return await send(message)
        for i in range(0, len(body), self.chunk):
            last = i + self.chunk >= len(body)
            await send(
                {"type": "http.response.body", "body": bytes(body[i : i + self.chunk]), "more_body": more or not last}
            )

    @staticmethod
    async def _busy(send) -> None:
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(_BUSY)).encode()),
            (b"retry-after", b"2"),
        ]
        await send({"type": "http.response.start", "status": 503, "headers": headers})
        await send({"type": "http.response.body", "body": _BUSY, "more_body": False})
