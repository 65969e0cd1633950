"""The service's parts without a server: the one error table, the token dependency, and the
settings ``fvr serve`` hands to ``create_app`` (never through ``os.environ``)."""

import asyncio
import os

import httpx
import pytest

import fvr_numba as fvr
from fvr_numba import io as fio
from fvr_numba.service.errors import status_for
from fvr_numba.service.settings import Settings
from fvr_numba.service.store import Busy, DiskFull, Failed, NotFound, NotReady


@pytest.mark.parametrize(
    "exc, status",
    [
        (NotFound("x"), 404),
        (NotReady("x"), 409),
        (Failed("x"), 409),
        (Busy("x"), 503),
        (DiskFull("x"), 507),
        (fio.UnsupportedFormatError("x"), 415),
        (fio.VolumeTooLargeError("x"), 413),
        (fio.VolumeError("x"), 400),
        (fvr.SpectrumFileError("x"), 409),
        (ValueError("x"), 422),
        (TypeError("x"), 422),
        (RuntimeError("x"), 500),
    ],
)
def test_one_table_maps_errors_to_statuses(exc, status):
    assert status_for(exc) == status


def test_token_guards_the_mutating_routes(tmp_path):
    from fvr_numba.service.app import create_app

    app = create_app(Settings(data_dir=tmp_path, demo=False, token="s3cret"))

    async def requests():  # in process, without the lifespan: the token is checked before the store is used
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            return [
                await c.post("/api/volumes", content=b"x", headers={"content-type": "application/octet-stream"}),
                await c.delete("/api/volumes/" + "0" * 24, headers={"Authorization": "Bearer wrong"}),
            ]

    for r in asyncio.run(requests()):
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert r.json() == {"detail": "missing or invalid bearer token (FVR_TOKEN is set)"}


def test_serve_passes_settings_instead_of_writing_the_environment(tmp_path, monkeypatch):
    import uvicorn

    from fvr_numba import cli

    monkeypatch.delenv("FVR_DATA_DIR", raising=False)
    monkeypatch.delenv("FVR_DEMO", raising=False)
    monkeypatch.setenv("FVR_MAX_UPLOAD_MB", "7")
    # the connection bounds reach uvicorn's configuration
    monkeypatch.setenv("FVR_KEEP_ALIVE_SECONDS", "2")
    monkeypatch.setenv("FVR_LIMIT_CONCURRENCY", "50")
    monkeypatch.setenv("FVR_MAX_HEADER_BYTES", "8192")
    monkeypatch.setenv("FVR_HEADER_SECONDS", "4")
    monkeypatch.setenv("FVR_SHUTDOWN_SECONDS", "2")
    served = {}
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: served.update(server=self))
    assert cli.main(["serve", "--data-dir", str(tmp_path / "d"), "--no-demo", "--port", "8123"]) == 0
    server = served["server"]
    config = server.config
    s = config.app.state.settings
    assert s.data_dir == tmp_path / "d" and s.demo is False and s.max_upload_mb == 7.0 and config.port == 8123
    assert "FVR_DATA_DIR" not in os.environ and "FVR_DEMO" not in os.environ
    assert (config.timeout_keep_alive, config.limit_concurrency, config.h11_max_incomplete_event_size) == (2, 51, 8192)
    assert config.timeout_graceful_shutdown == 2 and server.deadline == 2 + 1.5
    assert config.http.limit == 50 and config.http.header_seconds == 4.0 and config.http.read_seconds == 30.0
    assert server.shutting_down is config.app.state.shutting_down and not server.shutting_down.is_set()


def test_serve_help_documents_the_environment(capsys):
    from fvr_numba import cli
    from fvr_numba.service.settings import ENVIRONMENT

    with pytest.raises(SystemExit):
        cli.main(["serve", "--help"])
    out = capsys.readouterr().out
    for name in ("FVR_LIMIT_CONCURRENCY", "FVR_KEEP_ALIVE_SECONDS", "FVR_HEADER_SECONDS", "FVR_CACHE_COUNT"):
        assert name in out and name in ENVIRONMENT
