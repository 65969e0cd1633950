"""HTTP edges of the service (issue 23 item 9, server side): HEAD wherever GET works, a multipart
body cut short is a 400, upload errors name the upload (never the server's temporary file), and
SIGTERM ends the server within 5 s with a render in flight."""

from __future__ import annotations

import errno
import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from fvr_numba import io as fio
from fvr_numba.service.settings import Settings
from fvr_numba.testing.http import npy_bytes, upload, wait_status
from fvr_numba.testing.live import LiveServer

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


def _phantom(seed=0):
    v = np.zeros((10, 9, 8), np.float32)
    v[2:8, 2:7, 2:6] = 20 + seed
    return v


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app

    data = tmp_path_factory.mktemp("edges") / "data"
    app = create_app(Settings(data_dir=data, demo=False))
    with TestClient(app) as c:
        r = upload(c, "p.npy", npy_bytes(_phantom()), quality="fast")
        vid = wait_status(c, r.json()["id"])["id"]
        yield c, data, vid


def test_head_works_wherever_get_does(api):
    c, _, vid = api
    for url, params in (
        ("/api/health", {}),
        ("/api/volumes", {}),
        (f"/api/volumes/{vid}", {}),
        (f"/api/volumes/{vid}/view.png", {"size": 32}),
        (f"/api/volumes/{vid}/view.npy", {"size": 32, "lights": "top"}),
        (f"/api/volumes/{vid}/turntable.gif", {"n": 2, "size": 32}),
        ("/", {}),
        ("/static/app.js", {}),
    ):
        get = c.get(url, params=params)
        head = c.head(url, params=params)
        assert get.status_code == 200 and head.status_code == 200, (url, get.status_code, head.status_code)
        assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], url
        assert head.headers.get("content-length") == str(len(get.content)), url
        assert head.headers.get("etag") == get.headers.get("etag") and "x-content-type-options" in head.headers
    missing = c.head("/api/volumes/" + "0" * 24)
    assert missing.status_code == 404 and missing.content == b""
    assert c.head("/api/volumes/" + "0" * 24 + "/view.png").status_code == 404
    assert c.request("HEAD", "/api/volumes", headers={"content-type": "application/json"}).status_code == 200


def _multipart(body: bytes, boundary="b0undary", close=True) -> bytes:
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="v.npy"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head + body + (f"\r\n--{boundary}--\r\n".encode() if close else b"")


def test_a_multipart_body_cut_short_is_a_400(api):
    c, data, _ = api
    before = sorted(p.name for p in data.iterdir())
    body = npy_bytes(_phantom(seed=7))
    headers = {"content-type": "multipart/form-data; boundary=b0undary"}
    for cut in (_multipart(body, close=False), _multipart(body, close=False)[:-50], _multipart(body)[:-3]):
        r = c.post("/api/volumes", content=cut, headers=headers, params={"quality": "fast"})
        assert r.status_code == 400, (r.status_code, r.text)
        assert "closing boundary" in r.json()["detail"] and "cut short" in r.json()["detail"]
        assert sorted(p.name for p in data.iterdir()) == before and not list((data / "tmp").iterdir())
    whole = c.post("/api/volumes", content=_multipart(body), headers=headers, params={"quality": "fast"})
    assert whole.status_code == 202, whole.text


def test_upload_errors_name_the_upload_not_the_temporary_file(api, monkeypatch):
    c, data, _ = api

    def broken(path, **kw):
        raise fio.VolumeError(f"{path.name}: not a zarr store (at {path})")

    monkeypatch.setattr(fio, "read_volume", broken)
    monkeypatch.setattr(fio, "predict_read_bytes", lambda path, **kw: 1024)  # (the reader's own header check passes)
    r = upload(c, "brain scan.zip", b"PK\x05\x06" + b"\0" * 18, format="zarr", quality="fast")
    assert r.status_code == 400, r.text
    assert r.json()["detail"] == "brain scan.zip: not a zarr store (at brain scan.zip)"

    def exhausted(path, **kw):
        raise OSError(errno.EMFILE, "Too many open files", str(path))

    monkeypatch.setattr(fio, "read_volume", exhausted)
    r = upload(c, "brain.npy", npy_bytes(_phantom(seed=9)), quality="fast")
    assert r.status_code == 503 and r.headers["retry-after"] == "2", r.text
    detail = r.json()["detail"]
    assert "brain.npy" in detail and "upload-" not in detail and str(data) not in detail
    assert not [p for p in (data / "tmp").iterdir() if p.name.startswith("upload-")]


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_sigterm_ends_the_server_within_5_s_with_a_render_in_flight(tmp_path):
    with LiveServer(tmp_path / "data", demo=True) as srv:
        health = httpx.get(srv.url + "/api/health", timeout=30).json()
        vid = health["demo"]
        got = {}

        def long_render():  # a lit, magnified turntable of 360 frames: many seconds of work
            try:
                got["r"] = httpx.get(
                    f"{srv.url}/api/volumes/{vid}/turntable.gif",
                    params={"n": 360, "size": 176, "lights": "top", "ambient": 0.2, "zoom": 8},
                    timeout=60,
                )
            except httpx.HTTPError as exc:
                got["error"] = exc

        before = _cpu_seconds(srv.proc.pid)
        t = threading.Thread(target=long_render, daemon=True)
        t.start()
        # the render is running: the server has spent 0.3 s of CPU on it (instead of a fixed sleep)
        deadline = time.monotonic() + 60
        while _cpu_seconds(srv.proc.pid) - before < 0.3 and "r" not in got and "error" not in got:
            assert time.monotonic() < deadline, "the render did not start"
            time.sleep(0.02)
        assert "r" not in got and "error" not in got
        t0 = time.monotonic()
        os.kill(srv.proc.pid, signal.SIGTERM)
        srv.proc.wait(10)
        took = time.monotonic() - t0
        t.join(10)
    print(f"SIGTERM to exit: {took:.2f} s (rc {srv.proc.returncode}); the render: {got}")
    assert took < 5.0, took
    assert "r" not in got or got["r"].status_code != 200  # cut short, not waited for
