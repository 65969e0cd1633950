"""What the service's answers carry for the page: a frame served from the cache says so, and a
raw-slice archive's 400 carries the reader's guess of its layout as data."""

import io
import tarfile

import numpy as np
import pytest

from fvr_numba.service.settings import Settings
from fvr_numba.testing import phantoms
from fvr_numba.testing.http import npy_bytes, upload, wait_status

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    from fastapi.testclient import TestClient

    from fvr_numba.service.app import create_app

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("answers"), demo=False, memory_mb=512))
    with TestClient(app) as c:
        r = upload(c, "blobs.npy", npy_bytes(phantoms.smooth_blobs((16, 18, 14), seed=2)), quality="fast")
        assert r.status_code == 202, r.text
        wait_status(c, r.json()["id"])
        yield c, r.json()["id"]


def test_a_cached_frame_says_it_was_cached(api):
    c, vid = api
    for path in ("view.png", "turntable.gif"):
        params = {"size": 48, "azimuth": 17, "n": 3} if path.startswith("turn") else {"size": 48, "azimuth": 17}
        first = c.get(f"/api/volumes/{vid}/{path}", params=params)
        again = c.get(f"/api/volumes/{vid}/{path}", params=params)
        assert first.status_code == again.status_code == 200
        assert "render;dur=" in first.headers["server-timing"]
        assert again.headers["server-timing"] == 'cache;desc="hit"' and again.content == first.content


def test_a_raw_slice_archive_answers_its_guessed_layout(api):
    c, _ = api
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        for k in range(3):
            yy, xx = np.mgrid[:16, :16]
            data = (1000 + 40 * np.sin(xx / 3.0 + k) * np.cos(yy / 4.0)).astype(">u2").tobytes()
            info = tarfile.TarInfo(f"ct/slice.{k + 1}")
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    r = upload(c, "slices.tar", buf.getvalue(), quality="fast")
    assert r.status_code == 400
    body = r.json()
    assert "raw slices need" in body["detail"]
    assert body["layout"]["shape"] == [3, 16, 16] and body["layout"]["dtype"] == "uint16"
