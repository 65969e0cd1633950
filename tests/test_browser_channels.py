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
