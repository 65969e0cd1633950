"""The page's Channels panel in headless Chromium: a CT uploaded with "CT numbers (HU)" and
"materials" shows one slider per channel; "Bone only" asks for the bone channel's view, a slider
previews while dragged; a polyenergetic DRR at a kVp; every new control has a name."""

from urllib.parse import parse_qs, urlsplit

import numpy as np
import pytest

from fvr_numba.testing.browser import (
    frame_grey,
    frames,
    full_frame_after,
    open_page,
    require_chromium,
    save_shot,
    unlabeled_controls,
    wait_for,
)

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
        pg.locator("#up-shading").uncheck()  # no lights here: the preparation without its shading part
        pg.set_input_files("#file", str(ct))
        wait_for(lambda: "Ready" in pg.locator("#up-status").inner_text(), 120, "upload and preparation")
        wait_for(lambda: "head_mat.npy" in pg.locator("#vol-title").inner_text(), 30, "the volume to be shown")
        full_frame_after(pg, 0, "a full frame")
        assert pg.locator("#channels").is_visible()
        assert pg.locator("#ch-sliders input").count() == 3
        assert "weights" not in _q(urls[-1][0])  # all at 1: the default view
        plain = frame_grey(pg)
        n = frames(pg)
        pg.locator("#ch-bone").click()
        full_frame_after(pg, n, "the bone-only frame")
        q = _q([u for u, s in urls if "/view.png" in u][-1])
        assert q["weights"] == "air:0,soft:0,bone:1", q
        assert all(s == 200 for _, s in urls), urls
        bone = frame_grey(pg)
        assert np.abs(bone - plain).mean() > 3, "bone only looks like the plain view"
        save_shot(pg, "screenshot_channels.png")
        n = frames(pg)
        pg.locator("#ch-1").fill("0.5")  # a slider: previews while it moves, a full frame on release
        full_frame_after(pg, n, "the slider's frame")
        assert "soft:0.5" in _q([u for u, s in urls if "/view.png" in u][-1])["weights"]
        n = frames(pg)
        pg.locator("#drr").check()
        full_frame_after(pg, n, "the DRR frame")
        assert "kev" in _q(urls[-1][0]) and "weights" not in _q(urls[-1][0])
        if pytest.importorskip("spekpy") and pytest.importorskip("xraydb"):
            n = frames(pg)
            pg.fill("#drr-kvp", "120")
            pg.locator("#drr-kvp").dispatch_event("change")
            full_frame_after(pg, n, "the polyenergetic frame")
            q = _q([u for u, s in urls if "/view.png" in u][-1])
            assert q["kvp"] == "120" and q["filtration"] == "al:2.5" and "kev" not in q, q
            assert pg.locator("#mode-badge").inner_text().lower() == "drr · 120 kvp"
            # the voxel model: a polyenergetic DRR of box voxels, then the weighted channel view of them
            poly = frame_grey(pg)
            n = frames(pg)
            pg.locator("#model").select_option("voxel")
            full_frame_after(pg, n, "the polyenergetic voxel DRR")
            q = _q([u for u, s in urls if "/view.png" in u][-1])
            assert q["kvp"] == "120" and q["model"] == "voxel", q
            assert pg.locator("#mode-badge").inner_text().lower() == "drr · 120 kvp · voxel"
            assert np.abs(frame_grey(pg) - poly).max() > 8, "the voxel model did not change the DRR"
            n = frames(pg)
            pg.locator("#drr").uncheck()
            full_frame_after(pg, n, "the weighted voxel view")
            q = _q([u for u, s in urls if "/view.png" in u][-1])
            assert q["weights"] == "air:0,soft:0.5,bone:1" and q["model"] == "voxel", q
            assert pg.locator("#mode-badge").inner_text().lower() == "line integral · voxel"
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


def _canvas_point(pg, v_frac, t):
    """Page coordinates of (value as a fraction of the basis range, t) on the editor's canvas
    (static/transfer.js: TF_PAD 8 left and right, 10 top, 22 bottom)."""
    b = pg.locator("#tf-canvas").bounding_box()
    return float(b["x"] + 8 + v_frac * (b["width"] - 16)), float(b["y"] + 10 + (1 - t) * (b["height"] - 32))


def _views(urls, ext):
    return [_q(u) for u, _ in urls if f"/view.{ext}" in u]


def test_transfer_editor(server, client, basis_id, tmp_path):
    knots = np.asarray(client.get(f"/api/volumes/{basis_id}").json()["channels"]["basis"])

    def js(v):  # a number as JavaScript's String() spells it (0, not 0.0)
        return repr(float(v)).removesuffix(".0")

    ramp = f"{js(knots[0])}:0,{js(knots[-1])}:1"
    with open_page(playwright_api, server.url + "/") as pg:
        urls = []
        pg.on("response", lambda r: urls.append((r.url, r.status)) if "/view." in r.url else None)
        wait_for(lambda: pg.locator("#volumes .vname", has_text="tf_vol.npy").count(), 30, "the volume list")
        pg.locator("#volumes .vname", has_text="tf_vol.npy").click()
        wait_for(lambda: "tf_vol.npy" in pg.locator("#vol-title").inner_text(), 30, "the basis volume shown")
        wait_for(lambda: frames(pg) and [q for q in _views(urls, "png") if q.get("transfer") == ramp], 60, "its frame")
        full_frame_after(pg, 0, "the basis volume's first frame")
        assert pg.locator("#tf").is_visible() and pg.locator("#ch-sliders input").count() == 0
        assert pg.locator("#ch-buttons").is_hidden()
        wait_for(lambda: "histogram: " in pg.locator("#tf-note").inner_text(), 30, "the histogram")
        assert _views(urls, "png")[-1]["transfer"] == ramp  # the editor's start: the ramp, exact on basis knots
        assert pg.locator("#tf-text").input_value() == ramp
        start = frame_grey(pg)
        # double-click adds a knot mid-range; dragging it down previews, the release renders in full
        n = frames(pg)
        pg.mouse.dblclick(*_canvas_point(pg, 0.5, 0.5))
        wait_for(lambda: pg.locator("#tf-canvas").get_attribute("data-knots") == "3", 10, "the added knot")
        full_frame_after(pg, n, "the frame of the added knot")
        n, before = frames(pg), len(urls)
        pg.mouse.move(*_canvas_point(pg, 0.5, 0.5))
        pg.mouse.down()
        pg.mouse.move(*_canvas_point(pg, 0.55, 0.2), steps=6)
        pg.mouse.move(*_canvas_point(pg, 0.6, 0.0), steps=6)
        pg.mouse.up()
        full_frame_after(pg, n, "the frame on release")
        previews = [q for q in _views(urls[before:], "jpg") if q.get("preview") == "true"]
        assert previews and all("transfer" in q for q in previews), urls[before:]
        full = _views(urls[before:], "png")[-1]
        tf = [tuple(map(float, p.split(":"))) for p in full["transfer"].split(",")]
        assert len(tf) == 3 and tf[1][1] == 0.0 and tf[0] == (knots[0], 0.0) and tf[2] == (knots[-1], 1.0), tf
        assert 0.55 < (tf[1][0] - knots[0]) / (knots[-1] - knots[0]) < 0.65, tf
        assert pg.locator("#tf-text").input_value() == full["transfer"]
        assert all(s == 200 for _, s in urls), urls
        dense = frame_grey(pg)
        assert np.abs(dense - start).mean() > 3, "the transfer function did not change the view"
        save_shot(pg.locator("#tf-canvas"), "tf_canvas.png")
        # right-click removes the knot; drag off removes one too; Reset is the ramp again
        n = frames(pg)
        pg.mouse.click(*_canvas_point(pg, (tf[1][0] - knots[0]) / (knots[-1] - knots[0]), 0.0), button="right")
        wait_for(lambda: pg.locator("#tf-canvas").get_attribute("data-knots") == "2", 10, "the knot removed")
        full_frame_after(pg, n, "the frame without the knot")
        assert _views(urls, "png")[-1]["transfer"] == ramp
        pg.mouse.dblclick(*_canvas_point(pg, 0.3, 0.8))
        wait_for(lambda: pg.locator("#tf-canvas").get_attribute("data-knots") == "3", 10, "a second added knot")
        pg.mouse.move(*_canvas_point(pg, 0.3, 0.8))
        pg.mouse.down()
        b = pg.locator("#tf-canvas").bounding_box()
        pg.mouse.move(b["x"] + b["width"] / 2, b["y"] - 80, steps=5)
        pg.mouse.up()
        wait_for(lambda: pg.locator("#tf-canvas").get_attribute("data-knots") == "2", 10, "the knot dragged off")
        # keys: ] chooses the next knot, ArrowDown lowers it (a preview, then the full frame on keyup)
        pg.locator("#tf-canvas").focus()
        pg.keyboard.press("End")
        n = frames(pg)
        pg.keyboard.press("ArrowDown")
        full_frame_after(pg, n, "the frame after a key")
        assert _views(urls, "png")[-1]["transfer"].endswith(":0.95")
        # the text field: a typed transfer function applies; a bad one is refused there, not sent
        n = frames(pg)
        typed = f"{js(knots[0])}:1,{js(knots[2])}:0,{js(knots[-1])}:0"
        pg.fill("#tf-text", typed)
        pg.locator("#tf-text").press("Enter")
        full_frame_after(pg, n, "the typed transfer function")
        assert _views(urls, "png")[-1]["transfer"] == typed
        sent = len(urls)
        pg.fill("#tf-text", f"{js(knots[2])}:0,{js(knots[1])}:1")
        pg.locator("#tf-text").press("Enter")
        assert pg.locator("#tf-text").get_attribute("aria-invalid") == "true"
        assert "increasing" in pg.locator("#tf-note").inner_text()
        n = frames(pg)
        pg.locator("#tf-reset").click()
        full_frame_after(pg, n, "the reset frame")
        assert _views(urls, "png")[-1]["transfer"] == ramp and len(urls) > sent
        assert pg.locator("#tf-text").input_value() == ramp
        assert not unlabeled_controls(pg)
        assert not pg.problems, pg.problems


def test_transfer_editor_touch(server, basis_id):
    """Touch: a double tap adds a knot, a one-finger drag moves it (previews, then a full frame)."""
    with open_page(playwright_api, viewport=(820, 1000), has_touch=True, is_mobile=True) as pg:
        urls = []
        pg.on("response", lambda r: urls.append(r.url) if "/view." in r.url else None)
        pg.goto(server.url + "/")
        wait_for(lambda: pg.locator("#volumes .vname", has_text="tf_vol.npy").count(), 30, "the volume list")
        pg.locator("#volumes .vname", has_text="tf_vol.npy").tap()
        wait_for(lambda: "tf_vol.npy" in pg.locator("#vol-title").inner_text(), 30, "the basis volume shown")
        full_frame_after(pg, 0, "its first frame")
        pg.locator("#tf-canvas").scroll_into_view_if_needed()
        x, y = _canvas_point(pg, 0.5, 0.5)
        pg.touchscreen.tap(x, y)
        pg.wait_for_timeout(100)
        pg.touchscreen.tap(x, y)
        wait_for(lambda: pg.locator("#tf-canvas").get_attribute("data-knots") == "3", 10, "the tapped knot")
        cdp = pg.context.new_cdp_session(pg)
        n, before, added = frames(pg), len(urls), pg.locator("#tf-text").input_value()
        cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x, "y": y}]})
        for i in range(1, 7):
            cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [{"x": x, "y": y + 8 * i}]})
            pg.wait_for_timeout(30)
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        full_frame_after(pg, n, "the frame after the touch drag")
        moved = pg.locator("#tf-text").input_value()
        assert moved != added and len(moved.split(",")) == 3, (added, moved)
        assert float(moved.split(",")[1].split(":")[1]) < 0.5, moved  # dragged down: a lower t
        assert any("preview=true" in u and "transfer=" in u for u in urls[before:]), urls[before:]
        assert _q([u for u in urls if "/view.png" in u][-1])["transfer"] == moved
