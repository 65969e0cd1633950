"""The installed layout: the service is ``fvr_numba.service`` (no top-level ``service`` package)
and the page is its package data, found with importlib.resources."""

import asyncio
import os
import subprocess
import sys

import httpx

CHECK = """
import sys
try:
    import service
except ImportError:
    pass
else:
    sys.exit(f"a top-level 'service' package is importable: {service.__file__}")
import fvr_numba.service
from fvr_numba.service.app import create_app
from fvr_numba.service.routers.page import page_dir
assert callable(create_app)
assert (page_dir() / "index.html").is_file(), page_dir()
print("ok")
"""


def test_service_lives_in_the_project_namespace(tmp_path):
    # outside the repository, so that its service/ folder is not on sys.path
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run(
        [sys.executable, "-c", CHECK], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr


def test_page_is_package_data_and_only_the_page_is_served(tmp_path):
    from fvr_numba.service.app import create_app
    from fvr_numba.service.store import Settings

    app = create_app(Settings(data_dir=tmp_path, demo=False))
    urls = (
        "/",
        "/static/app.js",
        "/static/__init__.py",
        "/static/__pycache__/__init__.cpython-311.pyc",
        "/static/__pycache__/",
    )

    async def fetch():  # in process, without the lifespan (the page needs no store)
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return [await client.get(u) for u in urls]

    page, script, *hidden = asyncio.run(fetch())
    assert page.status_code == 200 and "fvr-numba" in page.text
    assert script.status_code == 200
    for url, r in zip(urls[2:], hidden):
        assert r.status_code == 404 and r.json() == {"detail": "Not Found"}, url
