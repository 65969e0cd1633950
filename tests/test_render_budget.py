"""Every view and turntable has a predicted cost, admitted against the memory budget before
anything is allocated: a magnified view costs no more than its image, a request over the
per-request limit is a 422 naming its cost and the limit, one that does not fit beside what is
held waits and is then a 503 with Retry-After, a film whose plan misses the time limit is
refused before its first frame, and a render stops when its client goes away."""

import threading

import anyio
import numpy as np
import pytest
from fastapi import HTTPException

import fvr_numba as fvr
from fvr_numba import turntable as tt
from fvr_numba.service import render_jobs
from fvr_numba.service.memory import MemoryLedger
from fvr_numba.service.settings import Settings
from fvr_numba.testing import phantoms
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


@pytest.fixture(scope="module")
def app_client(tmp_path_factory):
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("budget"), demo=False, memory_mb=200))
    with TestClient(app) as c:
        vol = phantoms.smooth_blobs((20, 24, 22), seed=5)
        r = upload(c, "blobs.npy", npy_bytes(vol), quality="fast", shading="false")
        assert r.status_code == 202, r.text
        vid = r.json()["id"]
        wait_status(c, vid)
        yield app, c, vid


def test_a_magnified_view_costs_its_image(app_client):
    """zoom=50 at 2048 pixels: the periodic grid would be ~10^5 pixels a side; the window path
    holds what the image needs (a 2048^2 float image and its PNG), and answers."""
    app, c, vid = app_client
    r = c.get(f"/api/volumes/{vid}/view.png", params={"size": 2048, "zoom": 50})
    assert r.status_code == 200, r.text
    method, block, _, grid = r.headers["x-fvr-plan"].split()
    assert method == "window" and int(grid.split("x")[0]) > 40_000
    assert int(r.headers["x-fvr-memory"]) < 200 << 20
    assert r.headers["x-fvr-size"] == "2048x2048"
    assert app.state.store.memory.snapshot()["used_bytes"] == 0  # released after the answer


def test_over_the_per_request_limit_is_a_422(app_client):
    app, c, vid = app_client
    limit = render_jobs.request_limit(app.state.settings)
    assert limit == 50 << 20  # a quarter of the 200 MB budget
    r = c.get(f"/api/volumes/{vid}/view.npy", params={"size": 2048, "ambient": 0.2})
    assert r.status_code == 422
    assert "over the limit of 52.4 MB per request" in r.json()["detail"] and "FVR_RENDER_MB" in r.json()["detail"]
    r = c.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 120, "size": 512})
    assert r.status_code == 422 and "a turntable of 120 frames needs about" in r.json()["detail"]


def test_no_room_in_the_budget_is_a_503_with_retry_after(app_client, monkeypatch):
    app, c, vid = app_client
    store = app.state.store
    monkeypatch.setattr(app.state.settings, "render_wait_seconds", 0.05)
    held = store.memory.reserve(store.memory.total - (64 << 10), "a preparation")
    try:
        r = c.get(f"/api/volumes/{vid}/view.png", params={"size": 256, "azimuth": 33})
        assert r.status_code == 503 and r.headers["retry-after"] == "2"
        assert "the budget is in use" in r.json()["detail"]
        r = c.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 4, "size": 64, "azimuth": 33})
        assert r.status_code == 503
    finally:
        store.memory.release(held)
    assert c.get(f"/api/volumes/{vid}/view.png", params={"size": 256, "azimuth": 33}).status_code == 200


def test_a_film_its_plan_says_is_too_slow_renders_no_frame(app_client, monkeypatch):
    app, c, vid = app_client
    monkeypatch.setattr(app.state.settings, "turntable_seconds", 1e-6)
    frames = []
    orig = fvr.Renderer.many
    monkeypatch.setattr(
        fvr.Renderer, "many", lambda self, views, **kw: frames.append(len(views)) or orig(self, views, **kw)
    )
    r = c.get(f"/api/volumes/{vid}/turntable.gif", params={"n": 30, "size": 64})
    assert r.status_code == 422 and "FVR_TURNTABLE_SECONDS" in r.json()["detail"]
    assert frames == []


def test_the_default_size_is_capped(tmp_path):
    """A volume whose diagonal is thousands of smallest spacings: its default view is 2048
    pixels a side, the diagonal fitting them (not an 8169^2 image)."""
    from fvr_numba.service.params import MAX_SIDE, ViewParams

    size, pixel, _ = ViewParams().geometry((16, 16, 16), (0.00277, 1.0, 1.0))  # the query's defaults
    assert size == (MAX_SIDE, MAX_SIDE)
    diag = np.sqrt(16 * 16 * (0.00277**2 + 2))
    assert pixel == pytest.approx(diag / MAX_SIDE, rel=1e-3)  # (the diagonal in pixels is rounded up)
    assert ViewParams(size=64).geometry((16, 16, 16), (0.00277, 1.0, 1.0))[0] == (64, 64)


class _Request:
    """What render_jobs.run reads of a request: is_disconnected() and app.state."""

    def __init__(self, gone_after: int):
        self.calls = 0
        self.gone_after = gone_after

        class State:
            shutting_down = threading.Event()

        class App:
            state = State()

        self.app = App()

    async def is_disconnected(self):
        self.calls += 1
        return self.calls > self.gone_after


def test_a_render_stops_when_its_client_goes():
    req = _Request(gone_after=1)
    seen = []

    def work(cancelled):
        for _ in range(200):  # a long render that checks between its stages
            if cancelled():
                seen.append("stopped")
                raise fvr.rendering.RenderCancelled("gone")
            threading.Event().wait(0.01)
        return "finished"

    resp = anyio.run(render_jobs.run, req, work)
    assert seen == ["stopped"] and resp.status_code == 503
    # a client that stays gets the work's answer; a shutdown cancels it too
    assert anyio.run(render_jobs.run, _Request(gone_after=10**6), lambda cancelled: "done") == "done"
    req = _Request(gone_after=10**6)
    req.app.state.shutting_down.set()
    assert anyio.run(render_jobs.run, req, lambda cancelled: cancelled()) is True


def test_admission_unit():
    class Store:
        settings = Settings.__new__(Settings)
        memory = MemoryLedger(100 << 20)

    Store.settings.memory_mb, Store.settings.render_mb, Store.settings.render_wait_seconds = 100.0, None, 0.01
    with render_jobs.Admission(Store, 10 << 20, "a view"):
        assert Store.memory.used == 10 << 20
    assert Store.memory.used == 0
    with pytest.raises(HTTPException) as e:
        render_jobs.Admission(Store, 30 << 20, "a view").__enter__()
    assert e.value.status_code == 422
    token = Store.memory.reserve(95 << 20, "held")
    with pytest.raises(HTTPException) as e:
        render_jobs.Admission(Store, 10 << 20, "a view").__enter__()
    assert e.value.status_code == 503 and e.value.headers["Retry-After"] == "2"
    Store.memory.release(token)
    assert tt.CHUNK >= 1


def test_reading_reserves_what_the_reader_will_inflate(app_client, monkeypatch):
    """An upload's read reserves the reader's own prediction of what it inflates
    (fvr_numba.io.predict_read_bytes), not a multiple of the upload: a zip of three 1 MiB
    slices of zeros is a few hundred bytes on the wire."""
    import io as _io
    import zipfile

    from PIL import Image

    app, c, _ = app_client
    store = app.state.store
    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for k in range(3):
            png = _io.BytesIO()
            Image.fromarray(np.zeros((512, 1024), np.uint16)).save(png, format="PNG")
            z.writestr(f"slice_{k:03d}.png", png.getvalue())
    data = buf.getvalue()
    seen = []
    orig = store.memory.reserve
    monkeypatch.setattr(store.memory, "reserve", lambda n, what, **kw: (seen.append((n, what)), orig(n, what, **kw))[1])
    r = upload(c, "stack.zip", data, quality="fast", shading="false")
    reads = [n for n, what in seen if what.startswith("reading")]
    assert reads and reads[0] >= 3 * 512 * 1024 * 2 > 1000 * len(data), (reads, len(data), r.text)


def test_the_ledger_hands_freed_memory_back():
    """Every trim_every bytes released the ledger trims the heap (glibc keeps freed arenas: a
    burst of answers left the RSS at 1.3 GB while the ledger held 0.25 GB, bench.attack)."""
    trims = []
    ledger = MemoryLedger(1 << 30, trim_every=100, trim=lambda: trims.append(ledger.used))
    for _ in range(5):
        ledger.release(ledger.reserve(60, "a view"))
    assert len(trims) == 2  # after 120 and 240 bytes released (300 in all: 60 carried over)
    held = ledger.reserve(500, "a preparation")
    ledger.release(ledger.reserve(40, "a view"))
    assert len(trims) == 3 and trims[-1] == 500  # also while others hold the budget
    ledger.release(held)
    from fvr_numba.service import memory

    assert memory.MemoryLedger(1).__dict__["_trim"] is memory.release_memory


def test_the_frame_cache_is_held_in_the_budget(tmp_path):
    """The frame cache's encoded answers count against FVR_MEMORY_MB for good (at most a quarter
    of it): bench.attack's clients that never read pushed the RSS 8 MB past the budget while the
    cache's 64 MB sat outside it.  What is left is what reservations may hold, and the largest
    one that fits it is still admitted at once."""
    from fvr_numba.service.store import Store

    store = Store(Settings(data_dir=tmp_path, memory_mb=100, frame_cache_mb=64))
    snap = store.memory.snapshot()
    assert snap["budget_bytes"] == 100 << 20 and store.frames.max_bytes == 25 << 20
    assert snap["fixed"] == [{"what": "the frame cache (FVR_FRAME_CACHE_MB)", "bytes": 25 << 20}]
    assert store.memory.total == snap["available_bytes"] == 75 << 20 and snap["used_bytes"] == 0
    token = store.memory.reserve(store.memory.total, "a view", timeout=0)
    assert token is not None and store.memory.reserve(1, "another", timeout=0) is None
    store.memory.release(token)
    store.close()
