"""A connection refused over the limit is not counted while it waits for its close: in a flood
(bench.attack's ~20,000 idle connections) hundreds of them wait at once, and counted they pushed
uvicorn's own limit check over, so that the requests of the clients already connected were
answered 503 too.  The protocol is driven directly, with an in-memory transport."""

from __future__ import annotations

import asyncio

import uvicorn
from uvicorn.server import ServerState

from fvr_numba.service.connections import REFUSED, bounded_protocol


class _Transport(asyncio.Transport):
    """What the h11 protocol uses of a socket transport, in memory."""

    def __init__(self):
        super().__init__()
        self.out = bytearray()
        self.closed = False

    def get_extra_info(self, name, default=None):
        return {"peername": ("127.0.0.1", 40000), "sockname": ("127.0.0.1", 8000)}.get(name, default)

    def write(self, data):
        self.out += data

    def close(self):
        self.closed = True

    def is_closing(self):
        return self.closed

    def pause_reading(self):
        pass

    def resume_reading(self):
        pass


def test_refused_connections_do_not_make_held_ones_503():
    seen = []

    async def app(scope, receive, send):
        seen.append(scope["path"])
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
        await send({"type": "http.response.body", "body": b"ok"})

    limit = 2
    config = uvicorn.Config(app, lifespan="off", limit_concurrency=limit + 1)  # as serving.uvicorn_options
    config.load()
    protocol = bounded_protocol(header_seconds=10, read_seconds=10, limit=limit)

    async def main():
        loop = asyncio.get_running_loop()
        state = ServerState()

        def connect():
            p, t = protocol(config=config, server_state=state, app_state={}, _loop=loop), _Transport()
            p.connection_made(t)
            return p, t

        held = [connect() for _ in range(limit)]
        refused = [connect() for _ in range(5)]  # their close is still pending (no connection_lost yet)
        assert all(t.out == REFUSED and t.closed for _, t in refused)
        assert not any(t.out or t.closed for _, t in held)
        assert len(state.connections) == limit
        p, t = held[0]
        p.data_received(b"GET /held HTTP/1.1\r\nHost: a\r\n\r\n")
        for _ in range(50):
            await asyncio.sleep(0.01)
            if t.out:
                break
        assert bytes(t.out).startswith(b"HTTP/1.1 200"), bytes(t.out[:80])
        assert seen == ["/held"]
        for p, _ in held + refused:
            p.connection_lost(None)
        assert not state.connections

    asyncio.run(main())
