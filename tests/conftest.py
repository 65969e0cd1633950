"""Fixtures shared by the whole suite.  Helpers live in :mod:`fvr_numba.testing` (no test module
imports another); the one live-server fixture factory is here.

The kernels are compiled once, before any test runs: :func:`pytest_sessionstart` warms the
kernel cache (two processes, :func:`fvr_numba.testing.warm_suite.warm`: the service's render
group in one, its prepare group then the variants only the tests use in the other; nothing to
do once a warm-up filled it) in the main process -- under pytest-xdist (``make test``: ``pytest -n 2``) the
controller, in the background while the workers start and collect
(:func:`~fvr_numba.testing.warm_suite.warm_in_background`); each worker waits for it before its
first test, so that they load the kernels instead of each compiling them.
"""

from pathlib import Path

import httpx
import pytest

from fvr_numba.testing.forked import Forker
from fvr_numba.testing.live import LiveServer


def pytest_sessionstart(session):
    """Compile the kernels into the disk cache once, before the tests (and the workers) start;
    the live servers forked from one pre-imported Python (fvr_numba.testing.live.FORK)."""
    from fvr_numba.testing import live

    live.FORK = True
    if hasattr(session.config, "workerinput"):  # a pytest-xdist worker: the controller did it
        return
    from fvr_numba.testing import warm_suite

    # the service's two groups and the variants only the tests use; where the packages were installed
    # without bytecode (make test), the test modules imported meanwhile in a third process.  Under
    # pytest-xdist the workers start and collect once that third process is done, while the kernels
    # still compile; each waits for them before its first test (pytest_collection_finish)
    if session.config.getoption("numprocesses", None):
        warm_suite.warm_in_background(tests=Path(__file__).parent)
    else:
        warm_suite.warm(tests=Path(__file__).parent)


def pytest_collection_finish(session):
    """A pytest-xdist worker: wait for the controller's kernel warm-up before the first test."""
    if hasattr(session.config, "workerinput"):
        from fvr_numba.testing import warm_suite

        warm_suite.wait_done()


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


@pytest.fixture(scope="session")
def forked():
    """The session's (each worker's) :class:`~fvr_numba.testing.forked.Forker`: ``forked.run(["-m",
    "fvr_numba.cli", ...])`` runs a fresh process forked from a Python that imported fvr_numba
    already (like :func:`subprocess.run` with ``capture_output=True, text=True``)."""
    with Forker() as fk:
        yield fk


@pytest.fixture(scope="module")
def client(server):
    """An HTTP client of the module's live ``server`` fixture."""
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def pytest_sessionfinish(session):
    """The shared Chromium of the browser tests (fvr_numba.testing.browser), if one was started;
    the controller's warm-up done file."""
    from fvr_numba.testing import browser, warm_suite

    browser.close_shared()
    if not hasattr(session.config, "workerinput"):
        warm_suite.remove_done()


def pytest_runtest_setup(item):
    """The shared Chromium closes before the first test that is not a browser test (the browser
    tests' files come one after another): Playwright's sync API keeps an event loop running in
    this thread, where asyncio.run and Starlette's TestClient cannot start one."""
    if item.get_closest_marker("browser") is None:
        from fvr_numba.testing import browser

        browser.close_shared()
