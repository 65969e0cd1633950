"""The page's Channels panel in headless Chromium: a CT uploaded with "CT numbers (HU)" and
"materials" shows one slider per channel; "Bone only" asks for the bone channel's view, a slider
previews while dragged; a polyenergetic DRR at a kVp; every new control has a name."""

import io
import time
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest
from PIL import Image

from fvr_numba.testing.browser import frames, open_page, require_chromium, shot_dir, unlabeled_controls, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

playwright_api = require_chromium()


@pytest.fixture(scope="module")
def server(live_server):
    return live_server("browser_channels", demo=False)


def head_ct():
    shape = (40, 44, 48)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    r = np.sqrt(x**2 + y**2 + z**2)
    v = np.where(r < 0.85, 40, -1000) + np.where((r > 0.7) & (r < 0.85), 900, 0)
    v[(np.hypot(x + 0.1, y - 0.2) < 0.1) & (np.abs(z) < 0.5)] = 1400
    return v.astype(np.int16)


def _grey(pg):
    return np.asarray(Image.open(io.BytesIO(pg.locator("#frame").screenshot())).convert("L"), dtype=float)


def _full_after(pg, n, what):
    wait_for(lambda: frames(pg) > n and pg.locator("#frame").get_attribute("data-preview") == "0", 60, what)
    time.sleep(0.2)


def _q(url):
    return {k: v[0] for k, v in parse_qs(urlsplit(url).query).items()}


def test_channels_panel(server, tmp_path):
    ct = tmp_path / "head_mat.npy"
    np.save(ct, head_ct())
    with open_page(playwright_api, server.url + "/") as pg:
        urls = []
        pg.on("response", lambda r: urls.append((r.url, r.status)) if "/view." in r.url else None)
        assert pg.locator("#channels").is_hidden()
        pg.locator("#up-hu").check()
        pg.locator("#up-materials").check()
        pg.set_input_files("#file", str(ct))
        wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 120, "upload and preparation")
        wait_for(lambda: "head_mat.npy" in pg.locator("#vol-title").inner_text(), 30, "the volume to be shown")
        _full_after(pg, 0, "a full frame")
        assert pg.locator("#channels").is_visible()
        assert pg.locator("#ch-sliders input").count() == 3
        assert "weights" not in _q(urls[-1][0])  # all at 1: the default view
        plain = _grey(pg)
        n = frames(pg)
        pg.locator("#ch-bone").click()
        _full_after(pg, n, "the bone-only frame")
        q = _q([u for u, s in urls if "/view.png" in u][-1])
        assert q["weights"] == "air:0,soft:0,bone:1", q
        assert all(s == 200 for _, s in urls), urls
        bone = _grey(pg)
        assert np.abs(bone - plain).mean() > 3, "bone only looks like the plain view"
        pg.screenshot(path=str(shot_dir(tmp_path) / "screenshot_channels.png"))
        n = frames(pg)
        pg.locator("#ch-1").fill("0.5")  # a slider: previews while it moves, a full frame on release
        _full_after(pg, n, "the slider's frame")
        assert "soft:0.5" in _q([u for u, s in urls if "/view.png" in u][-1])["weights"]
        n = frames(pg)
        pg.locator("#drr").check()
        _full_after(pg, n, "the DRR frame")
        assert "kev" in _q(urls[-1][0]) and "weights" not in _q(urls[-1][0])
        if pytest.importorskip("spekpy") and pytest.importorskip("xraydb"):
            n = frames(pg)
            pg.fill("#drr-kvp", "120")
            pg.locator("#drr-kvp").dispatch_event("change")
            _full_after(pg, n, "the polyenergetic frame")
            q = _q([u for u, s in urls if "/view.png" in u][-1])
            assert q["kvp"] == "120" and q["filtration"] == "al:2.5" and "kev" not in q, q
            assert all(s == 200 for _, s in urls), urls
        assert not unlabeled_controls(pg)
        assert not pg.problems, pg.problems


# ----------------------------------------------------------------------------- basis volumes
def basis_vol():
    """A small float volume with two materials and a bright core over a ramp of values."""
    shape = (24, 26, 28)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    r = np.sqrt(x**2 + y**2 + z**2)
    v = np.where(r < 0.9, 100.0, 0.0) + np.where(r < 0.45, 300.0, 0.0) + 20 * (x + 1)
    return v.astype(np.float32)


@pytest.fixture(scope="module")
def client(server):
    import httpx

    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def basis_id(client):
    from fvr_numba.testing.http import npy_bytes, upload, wait_status

    r = upload(client, "tf_vol.npy", npy_bytes(basis_vol()), basis="6")
    assert r.status_code == 202, r.text
    assert "histogram" not in r.json()["channels"]  # not in the record's listing: its own route
    return wait_status(client, r.json()["id"])["id"]


def test_histogram_route(client, basis_id):
    v = basis_vol()
    r = client.get(f"/api/volumes/{basis_id}/histogram")
    assert r.status_code == 200, r.text
    h = r.json()
    knots = np.linspace(v.min(), v.max(), 6)
    assert np.allclose(h["knots"], knots, rtol=1e-6)
    counts, edges = np.histogram(v, bins=h["bins"], range=(h["knots"][0], h["knots"][-1]))
    assert h["bins"] == 256 and h["counts"] == counts.tolist()
    assert np.array_equal(np.asarray(h["edges"]), edges)
    assert h["below"] == h["above"] == 0 and h["total"] == v.size == sum(h["counts"])
    assert "histogram" not in client.get(f"/api/volumes/{basis_id}").json()["channels"]
    again = client.get(f"/api/volumes/{basis_id}/histogram", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304
    head = client.head(f"/api/volumes/{basis_id}/histogram")
    assert head.status_code == 200 and not head.content and head.headers["etag"] == r.headers["etag"]


def test_histogram_explicit_knots_count_outside(client):
    from fvr_numba.testing.http import npy_bytes, upload, wait_status

    v = basis_vol()
    r = upload(client, "tf_knots.npy", npy_bytes(v), basis="50,150,250")
    assert r.status_code == 202, r.text
    vid = wait_status(client, r.json()["id"])["id"]
    h = client.get(f"/api/volumes/{vid}/histogram").json()
    assert h["knots"] == [50.0, 150.0, 250.0]
    assert h["counts"] == np.histogram(v, bins=256, range=(50, 250))[0].tolist()
    assert h["below"] == int((v < 50).sum()) > 0 and h["above"] == int((v > 250).sum()) > 0


def test_histogram_refusals(client, basis_id):
    from fvr_numba.testing.http import npy_bytes, upload, wait_status

    assert client.get("/api/volumes/" + "0" * 24 + "/histogram").status_code == 404
    assert client.get("/api/volumes/not-an-id/histogram").status_code == 422
    r = upload(client, "plain.npy", npy_bytes(basis_vol()), shading="false")
    plain = wait_status(client, r.json()["id"])["id"]
    r = client.get(f"/api/volumes/{plain}/histogram")
    assert r.status_code == 409 and "basis" in r.json()["detail"], r.text
    # a transfer function the service refuses: 422 naming it
    bad = client.get(f"/api/volumes/{basis_id}/view.png", params={"size": 32, "transfer": "100:0,50:1"})
    assert bad.status_code == 422 and "transfer" in bad.json()["detail"], bad.text
