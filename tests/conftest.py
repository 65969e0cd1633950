"""Fixtures shared by the whole suite.  Helpers live in :mod:`fvr_numba.testing` (no test module
imports another); the one live-server fixture factory is here."""

import httpx
import pytest

from fvr_numba.testing.live import LiveServer


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    """A factory of real ``fvr serve`` processes for the module, stopped when it ends.

    ``live_server(name, env={...}, demo=True)`` starts one on a free port with a fresh data
    directory (``FVR_*`` settings in ``env``; ``demo=False`` skips the built-in demo volume) and
    returns its :class:`~fvr_numba.testing.live.LiveServer` (``.url``, ``.proc``, ``.data_dir``).
    """
    started = []

    def start(name: str = "server", *, env: dict | None = None, demo: bool = True) -> LiveServer:
        srv = LiveServer(tmp_path_factory.mktemp(name) / "data", env=env, demo=demo).start()
        started.append(srv)
        return srv

    yield start
    for srv in reversed(started):
        srv.stop()


@pytest.fixture(scope="module")
def client(server):
    """An HTTP client of the module's live ``server`` fixture."""
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c
