"""The accept gate (issue 23 item 3, the canary during a flood): at its connection limit the
server answers a burst of new connections 503, then stops accepting until a connection it holds
is gone -- new ones wait in the kernel's listen queue, and are served in their turn.  A real
event loop, listening socket and clients; the protocol of ``fvr serve``."""

from __future__ import annotations

import asyncio

import pytest
import uvicorn
from uvicorn.server import ServerState

from fvr_numba.service.connections import REFUSED, AcceptGate, bounded_protocol
from fvr_numba.service.serving import uvicorn_options
from fvr_numba.service.settings import Settings


async def _until(cond, seconds=5.0):
    for _ in range(int(seconds / 0.01)):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


def test_the_gate_stops_accepting_at_the_limit_and_opens_when_a_connection_goes():
    async def app(scope, receive, send):
        await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
        await send({"type": "http.response.body", "body": b"ok"})

    limit = 2
    config = uvicorn.Config(app, lifespan="off", limit_concurrency=limit + 1)  # as serving.uvicorn_options
    config.load()
    gate = AcceptGate(burst=3, pause_seconds=0.05)
    protocol = bounded_protocol(header_seconds=30, read_seconds=30, limit=limit, gate=gate)

    async def main():
        loop = asyncio.get_running_loop()
        state = ServerState()
        server = await loop.create_server(
            lambda: protocol(config=config, server_state=state, app_state={}, _loop=loop), "127.0.0.1", 0, backlog=16
        )
        gate.attach(loop, [server])
        port = server.sockets[0].getsockname()[1]
        held = [await asyncio.open_connection("127.0.0.1", port) for _ in range(limit)]
        await _until(lambda: len(state.connections) == limit)
        for _ in range(3):  # the burst: each answered 503 and closed; then the gate closes
            assert not gate.paused
            r, w = await asyncio.open_connection("127.0.0.1", port)
            assert await asyncio.wait_for(r.read(), 5) == REFUSED
            w.close()
        await _until(lambda: gate.paused)
        assert gate.pauses == 1
        # a new client connects (the kernel's queue) but is not accepted while the limit is held
        r, w = await asyncio.open_connection("127.0.0.1", port)
        w.write(b"GET /waiting HTTP/1.1\r\nHost: a\r\n\r\n")
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(r.read(1), 0.3)  # six of the gate's checks
        assert gate.paused and len(state.connections) == limit
        held[0][1].close()  # one held connection goes: the gate opens, the waiting one is served
        answer = await asyncio.wait_for(r.readuntil(b"ok"), 5)
        assert answer.startswith(b"HTTP/1.1 200"), answer[:60]
        assert not gate.paused and gate.pauses == 1
        # and the refusals are counted afresh: the next connection over the limit is a 503 again
        r2, w2 = await asyncio.open_connection("127.0.0.1", port)
        assert await asyncio.wait_for(r2.read(), 5) == REFUSED
        assert not gate.paused
        for _, wr in held[1:] + [(r, w), (r2, w2)]:
            wr.close()
        server.close()
        await server.wait_closed()

    asyncio.run(main())


def test_fvr_serve_runs_the_gate_on_asyncio_with_a_short_listen_queue():
    """The gate needs asyncio's selector loop (uvloop's sockets cannot be paused this way), and
    the listen queue is also the batch the loop accepts at once."""
    opts = uvicorn_options(Settings(limit_concurrency=10))
    assert opts["loop"] == "asyncio" and opts["backlog"] <= 512
    assert isinstance(opts["http"].gate, AcceptGate) and opts["http"].limit == 10
    assert opts["limit_concurrency"] == 11


def test_a_gate_paused_at_shutdown_does_not_reopen_the_closed_socket():
    async def app(scope, receive, send):  # pragma: no cover - never reached
        raise AssertionError

    config = uvicorn.Config(app, lifespan="off", limit_concurrency=2)
    config.load()
    gate = AcceptGate(burst=1, pause_seconds=0.02)
    protocol = bounded_protocol(header_seconds=30, read_seconds=30, limit=1, gate=gate)

    async def main():
        loop = asyncio.get_running_loop()
        errors = []
        loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
        state = ServerState()
        server = await loop.create_server(
            lambda: protocol(config=config, server_state=state, app_state={}, _loop=loop), "127.0.0.1", 0
        )
        gate.attach(loop, [server])
        port = server.sockets[0].getsockname()[1]
        held = await asyncio.open_connection("127.0.0.1", port)
        await _until(lambda: len(state.connections) == 1)
        r, w = await asyncio.open_connection("127.0.0.1", port)
        assert await asyncio.wait_for(r.read(), 5) == REFUSED
        await _until(lambda: gate.paused)
        server.close()  # the shutdown closes the listening socket while the gate holds it
        held[1].close()
        await _until(lambda: not state.connections)
        await _until(lambda: not gate.paused)  # the gate's check ran: nothing to reopen
        await asyncio.sleep(0.05)
        assert not errors, errors
        w.close()

    asyncio.run(main())
