"""Connections cannot hold the server's descriptors (issue 23 item 3): a live ``fvr serve`` with
its head deadline, body idle bound, connection limit and rate-limited logs, and a lowered
descriptor limit under a flood of idle connections that loses no volume."""

from __future__ import annotations

import logging
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from fvr_numba.testing.http import npy_bytes, upload, wait_status
from fvr_numba.testing.live import LiveServer

needs_proc = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")


def _phantom(seed, shape=(12, 11, 10)):
    v = np.zeros(shape, np.float32)
    v[3:-3, 3:-3, 3:-3] = 10 + seed + np.random.default_rng(seed).random((shape[0] - 6, shape[1] - 6, shape[2] - 6))
    return v


def _connect(port, timeout=5.0) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    s.settimeout(timeout)
    return s


def _closed_within(s: socket.socket, seconds: float) -> float:
    """Seconds until the server closes ``s`` (reading and discarding what it sends)."""
    t0 = time.monotonic()
    s.settimeout(seconds)
    try:
        while s.recv(4096):
            pass
    except (ConnectionResetError, TimeoutError):
        pass
    return time.monotonic() - t0


def _log_lines(srv: LiveServer, text: str) -> int:
    return sum(text in line for line in srv.log_path.read_text(errors="replace").splitlines())


def _volumes(c, n, shading="true"):
    ids = []
    for k in range(n):
        r = upload(c, f"c{k}.npy", npy_bytes(_phantom(k)), quality="fast", shading=shading)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    for vid in ids:
        wait_status(c, vid)
    return ids


def _intact(data: Path, ids, before=None):
    files = {vid: ((data / f"{vid}.fvr").read_bytes(), (data / f"{vid}.json").read_bytes()) for vid in ids}
    if before is not None:
        assert files == before
    assert not [p.name for p in data.iterdir() if ".corrupt-" in p.name or ".bad-" in p.name]
    return files


def test_idle_slow_and_oversized_requests_are_cut_off(tmp_path):
    env = {
        "FVR_HEADER_SECONDS": "1",
        "FVR_READ_SECONDS": "1",
        "FVR_KEEP_ALIVE_SECONDS": "1",
        "FVR_MAX_HEADER_BYTES": "4096",
    }
    with LiveServer(tmp_path / "data", demo=False, env=env) as srv:
        # a connection that never sends a byte
        assert _closed_within(_connect(srv.port), 6) < 4
        # a slowloris: a header line every 0.3 s never completes the head, and is cut off
        s = _connect(srv.port)
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")
        t0 = time.monotonic()
        with pytest.raises(OSError):
            for k in range(30):
                time.sleep(0.3)
                s.sendall(f"X-Slow-{k}: 1\r\n".encode())
                if s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b"":
                    raise ConnectionResetError
        assert time.monotonic() - t0 < 4
        # a body that stops arriving is dropped, and its upload leaves nothing behind
        s = _connect(srv.port)
        s.sendall(
            b"POST /api/volumes?filename=v.npy HTTP/1.1\r\nHost: x\r\ncontent-type: application/octet-stream\r\n"
            b"content-length: 100000\r\n\r\n" + b"\x93NUMPY" + b"\0" * 100
        )
        assert _closed_within(s, 6) < 4
        time.sleep(0.2)
        assert not list((srv.data_dir / "tmp").iterdir())
        # a head growing past FVR_MAX_HEADER_BYTES (before its end) is a 400
        s = _connect(srv.port)
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 8000 + b"\r\n")
        assert s.recv(64).startswith(b"HTTP/1.1 400")
        # a normal client is served, and its idle keep-alive connection closed after a second
        s = _connect(srv.port)
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n\r\n")
        assert s.recv(64).startswith(b"HTTP/1.1 200")
        assert _closed_within(s, 6) < 3
        assert httpx.get(srv.url + "/api/health", timeout=10).status_code == 200


@needs_proc
def test_connection_limit_under_a_flood_loses_no_volume(tmp_path):
    """At FVR_LIMIT_CONCURRENCY connections, more are answered 503 and closed at once (one log
    line for all); the held ones are dropped at their head deadline; then every volume (only 2
    stay mapped) renders, its files untouched."""
    env = {"FVR_LIMIT_CONCURRENCY": "40", "FVR_HEADER_SECONDS": "3", "FVR_CACHE_COUNT": "2"}
    with LiveServer(tmp_path / "data", demo=False, env=env, nofile=256) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            ids = _volumes(c, 6)
            before = _intact(srv.data_dir, ids)
        held = [_connect(srv.port) for _ in range(60)]
        time.sleep(0.5)
        r = httpx.get(srv.url + "/api/health", timeout=10)
        assert r.status_code == 503 and r.headers["retry-after"] == "2"
        assert "too many connections" in r.json()["detail"]
        refused = 0
        for s in held:
            try:
                refused += s.recv(64, socket.MSG_DONTWAIT).startswith(b"HTTP/1.1 503")
            except BlockingIOError:  # held: nothing sent to it
                pass
        assert refused == 20, refused  # 40 held, the rest refused
        assert _log_lines(srv, "refused a connection") == 1  # rate-limited
        time.sleep(3.5)  # the held connections' head deadline
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            for vid in ids:
                for p in ({"size": 32}, {"size": 32, "lights": "top"}):
                    assert c.get(f"/api/volumes/{vid}/view.png", params=p).status_code == 200
                assert c.get(f"/api/volumes/{vid}").json()["status"] == "ready"
            assert c.get("/api/health").json()["cache"]["spectra"] <= 2
        for s in held:
            s.close()
        _intact(srv.data_dir, ids, before)
        fds = len(list(Path(f"/proc/{srv.proc.pid}/fd").iterdir()))
        assert fds < 128, fds


@needs_proc
def test_running_out_of_descriptors_loses_no_volume(tmp_path):
    """A connection limit above the descriptor limit: idle connections exhaust the server's
    descriptors (asyncio's refused accepts are logged once per 10 s, without a traceback),
    are closed at their head deadline, and afterwards every volume is ready and renders, its
    files byte-identical."""
    env = {"FVR_LIMIT_CONCURRENCY": "4000", "FVR_HEADER_SECONDS": "2", "FVR_CACHE_COUNT": "1"}
    with LiveServer(tmp_path / "data", demo=False, env=env, nofile=128) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            ids = _volumes(c, 5)
            before = _intact(srv.data_dir, ids)
        held = [_connect(srv.port) for _ in range(300)]
        time.sleep(4.5)  # two rounds of refused accepts, and of head deadlines
        for s in held:
            s.close()
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(srv.url + "/api/health", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, srv.log()
            time.sleep(0.2)
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            for vid in ids:
                assert c.get(f"/api/volumes/{vid}/view.png", params={"size": 32, "lights": "top"}).status_code == 200
                assert c.get(f"/api/volumes/{vid}").json()["status"] == "ready"
        _intact(srv.data_dir, ids, before)
        log = srv.log_path.read_text(errors="replace")
        accepts = _log_lines(srv, "socket.accept() out of system resource")
        assert 1 <= accepts <= 2 and "Traceback" not in log, log[-3000:]
        assert len(log) < 20000


def test_repeated_log_lines_are_rate_limited():
    from fvr_numba.service.connections import RateLimited

    now = [0.0]
    f = RateLimited(["socket.accept() out of"], interval=10, clock=lambda: now[0])
    logger = logging.getLogger("fvr.test.ratelimit")
    logger.propagate = False
    seen = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append((record.getMessage(), record.exc_info))

    logger.addHandler(Keep())
    logger.addFilter(f)
    try:
        err = OSError(24, "Too many open files")
        for k in range(50):
            now[0] = k * 0.5  # 25 s of a fault twice a second
            logger.error("socket.accept() out of system resource\nsocket: <x>", exc_info=(OSError, err, None))
            logger.warning("something else %d", k)
        limited = [m for m, _ in seen if m.startswith("socket.accept()")]
        assert len(limited) == 3 and all(e is None for m, e in seen if m.startswith("socket.accept()"))
        assert limited[0] == "socket.accept() out of system resource ([Errno 24] Too many open files)"
        assert limited[1].endswith("[19 more like it in the last 10 s]")
        assert len([m for m, _ in seen if m.startswith("something else")]) == 50
    finally:
        logger.removeFilter(f)
